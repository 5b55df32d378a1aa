"""Schedule-aware tuning (tuners/schedule.py): the joint study of all rows, judged on interpolated gains."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

optuna = pytest.importorskip("optuna")

from tuners import bo  # noqa: E402
from tuners.compare import dense_margins  # noqa: E402
from tuners.errors import TuneError  # noqa: E402
from tuners.gaintable import GainTable  # noqa: E402
from tuners.schedule import ScheduleConfig, ScheduleObjective, tune_schedule  # noqa: E402
from piezo_env.stability import FastMargin, small_gain  # noqa: E402

BO_TABLE = "tuners/data/bo_table.json"


def _cfg(tmp_path, **kw):
    base = dict(block_trials=4, sweeps=1, batch=4, grid_hz=[45.0, 100.0], seeds=[100, 101], duration_s=0.2, warmup_s=0.05,
                min_margin=0.15, storage=f"sqlite:///{tmp_path}/s.db", study_prefix=f"s{uuid.uuid4().hex[:6]}")
    base.update(kw)
    return ScheduleConfig(**base).validate()


@pytest.fixture(scope="module")
def start():
    from pathlib import Path

    return GainTable.load(Path(__file__).resolve().parent.parent / BO_TABLE)


def test_grid_risk_is_the_row_tuners_risk(tmp_path, start):
    """At a grid frequency the joint objective's risk of a table is the row tuner's Objective of the
    table's interpolated gains there (same seeds, same thesis base, CVaR): an independent path through
    tuners/bo.py (its own batches in two chunks)."""
    cfg = _cfg(tmp_path)
    obj = ScheduleObjective(cfg, start.breakpoints_hz)
    risks = obj.risks(obj.interpolate([start]))[0]
    for j, f in enumerate(obj.ref_hz):
        rc = bo.TuneConfig(frequencies_hz=[45.0, 100.0], seeds=cfg.seeds, duration_s=cfg.duration_s,
                           warmup_s=cfg.warmup_s, alpha=cfg.alpha, w_sync=cfg.w_sync, paths="rel", tune_outer=True,
                           stair_hz=1.0).validate()
        row = bo.Objective(rc, 1.0 if f == 0 else f)
        want = row.evaluate(start.gains_at(f))[0]
        assert risks[j] == pytest.approx(want, rel=1e-12), f
    assert obj.ref_hz[0] == 0.0 and len(risks) == 3        # the stair, then the two sines


def test_search_margin_reads_fastmargin_of_the_interpolated_gains(tmp_path, start):
    """The search's dense margin is the FastMargin minimum over its grid: never below the exact
    small_gain minimum on that grid, and at most 0.003 above it (the slack's size)."""
    obj = ScheduleObjective(_cfg(tmp_path), start.breakpoints_hz)
    fast = float(obj.dense_margin(obj.interpolate([start]))[0])
    exact = dense_margins(start, None, obj.search_hz)["min_margin"]
    assert exact - 1e-9 <= fast <= exact + 0.003
    # the shipped independent-rows table dips below 0.2 between its rows: what this stage is for
    assert exact < 0.2 < min(start.margins)


def test_fastmargin_in_chunks_equals_one_set_at_a_time():
    fm = FastMargin()
    rng = np.random.default_rng(3)
    n = FastMargin.CHUNK * 2 + 17
    a = [rng.uniform(lo, hi, n) for lo, hi in ((0.4, 1.5), (0.15, 0.35), (0.6, 0.9), (0.0, 0.8), (0.0, 0.3))]
    got = fm(*a)
    one = np.array([fm(*(x[i] for x in a))[0] for i in range(0, n, 37)])
    np.testing.assert_array_equal(got[::37], one)
    g = dict(kp=0.9, ki=0.215, beta_f=0.8, sync_kp=0.21, sync_ki=0.02)
    exact = small_gain(bo.gains_from_params(g, "stage2"), None, with_margins=False)["max_relative_uncertainty"]
    assert exact - 1e-9 <= fm(0.9, 0.215, 0.8, 0.21, 0.02)[0] <= exact + 0.003


def test_a_row_moves_only_the_references_of_its_four_intervals(tmp_path, start):
    obj = ScheduleObjective(_cfg(tmp_path, grid_hz=[15.0, 45.0, 80.0, 150.0, 200.0]), start.breakpoints_hz)
    bp = start.breakpoints_hz                                # 1 (stair), 30, 60, 100, 200
    refs, mhz = obj.support(start.gains, 2)                 # the 60 Hz row
    assert [obj.ref_hz[j] for j in refs] == [15.0, 45.0, 80.0, 150.0] and min(mhz) > bp[0] and max(mhz) < bp[4]
    refs, mhz = obj.support(start.gains, 0)                 # the stair row: the stair and the sines below 60 Hz
    assert [obj.ref_hz[j] for j in refs] == [0.0, 15.0, 45.0] and max(mhz) < bp[2]
    refs, _ = obj.support(start.gains, 4)                   # the last row: 60 Hz up, and beyond it (clamped)
    assert [obj.ref_hz[j] for j in refs] == [80.0, 150.0, 200.0]


def test_short_schedule_tune_keeps_the_exact_margin_everywhere_and_resumes(tmp_path, start):
    cfg = _cfg(tmp_path)
    table1, rep1 = tune_schedule(start, cfg)
    cfg2 = _cfg(tmp_path, sweeps=2, study_prefix=cfg.study_prefix)
    table, rep = tune_schedule(start, cfg2)
    names = optuna.get_all_study_names(cfg.storage)
    assert len(names) == 2 * len(start)                     # a study per row per sweep
    for n in names:                                         # sweep 0 was found finished, not run again
        assert len(optuna.load_study(study_name=n, storage=cfg.storage).trials) == cfg.block_trials
    assert rep["blocks"][:len(start)] == rep1["blocks"]
    b0 = optuna.load_study(study_name=rep["blocks"][0]["study"], storage=cfg.storage)
    d = start.gains[0].as_dict()
    assert b0.trials[0].params == {k: pytest.approx(min(max(d[k], lo), hi))     # trial 0 = the current row
                                   for k, (lo, hi, *_r) in cfg.row_config().space().items()}
    # the result keeps the exact margin at every 1 Hz from 10 to 200 Hz (checked again here)
    dm = dense_margins(table, None, [float(f) for f in range(10, 201)], 0.15)
    assert dm["below"] == [] and dm["min_margin"] >= 0.15
    # a block's score terms are the whole score's change: the blocks' gains add up to the result's
    gain = sum(b["terms_after"] - b["terms_before"] for b in rep["blocks"])
    assert rep["objective"] - rep["start_objective"] == pytest.approx(gain, rel=1e-9, abs=1e-12)
    assert all(b["terms_after"] <= b["terms_before"] for b in rep["blocks"])   # trial 0 is the row itself
    r = np.array(list(rep["risk_per_hz"].values()))
    assert np.mean(r) + cfg.w_hinge * np.mean(np.maximum(r - cfg.target, 0)) == pytest.approx(rep["objective"],
                                                                                             rel=1e-12)
    assert table.provenance["tuner"] == "optuna-cmaes-schedule"
    assert table.provenance["start"]["params_digest"] == start.provenance["params_digest"]
    assert GainTable.from_dict(table.provenance["start"]["table"]) == start        # the rows table is kept


def test_no_feasible_trial_is_a_named_error(tmp_path, start):
    with pytest.raises(TuneError, match=r"do not keep the margin 0.905 \(min_margin"):
        tune_schedule(start, _cfg(tmp_path, block_trials=2, batch=2, min_margin=0.9))


def test_knots_add_rows_at_the_interpolated_gains(start):
    from tuners.schedule import with_knots

    t = with_knots(start, [45.0, 150.0, 60.0])
    assert t.breakpoints_hz == [1.0, 30.0, 45.0, 60.0, 100.0, 150.0, 200.0]
    assert t.gains[2] == start.gains_at(45.0) and t.gains[3] == start.gains[2]
    assert t.provenance["knots_added_hz"] == [45.0, 150.0]
    assert with_knots(start, [30.0]) is start


@pytest.mark.parametrize("kw, msg", [({"knots_hz": [-3.0]}, "knots_hz"), ({"w_hinge": -1.0}, "w_hinge"),
                                     ({"block_trials": 0}, "block_trials"), ({"sweeps": 0}, "sweeps"), ({"batch": 1}, "batch"),
                                     ({"grid_hz": [float("nan")]}, "grid_hz"), ({"min_margin": 1.5}, "min_margin"),
                                     ({"sigma0": 0.0}, "sigma0"), ({"seeds": []}, "seeds")])
def test_bad_settings_are_named(kw, msg):
    with pytest.raises(TuneError, match=msg):
        ScheduleConfig(**kw).validate()


def test_cli_refines_a_table_and_names_misuse(tmp_path, capsys):
    from pathlib import Path

    from piezo_env.cli import main

    bo_table = str(Path(__file__).resolve().parent.parent / BO_TABLE)
    out = tmp_path / "joint.json"
    assert main(["tune", "--start", bo_table, "--schedule-trials", "4", "--seeds", "100", "--duration", "0.2",
                 "--min-margin", "0.15", "--knots", "150", "--storage", f"sqlite:///{tmp_path}/c.db",
                 "--out", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "objective" in text and "dense margin min" in text and "stair" in text
    t = GainTable.load(out)
    assert t.breakpoints_hz == [1.0, 30.0, 60.0, 100.0, 150.0, 200.0]
    assert t.provenance["tuner"] == "optuna-cmaes-schedule" and t.provenance["dense_margin"]["min"] >= 0.15
    assert main(["tune", "--start", bo_table, "--out", str(tmp_path / "x.json")]) == 2
    assert "--schedule-trials" in capsys.readouterr().err


def test_auto_grid_scores_every_interval_between_rows():
    from tuners.schedule import auto_grid

    g = auto_grid([1.0, 30.0, 60.0, 100.0, 200.0])
    assert g[0] == 10.0 and g[-1] == 200.0 and {30.0, 60.0, 100.0} <= set(g)
    anchors = [10.0, 30.0, 60.0, 100.0, 200.0]
    for a, b in zip(anchors[:-1], anchors[1:]):
        inside = [f for f in g if a < f < b]
        assert len(inside) == 2                               # two points strictly inside each interval
        exact = [a * (b / a) ** (i / 3) for i in (1, 2)]       # equal steps in ln f, rounded to 0.1 Hz
        np.testing.assert_allclose(inside, exact, atol=0.05 + 1e-9)


def test_grid_targets_judge_every_reference():
    from tuners.compare import grid_targets

    def row(table, ref, a, b, diverged=False):
        return {"table": table, "reference": ref, "std_a_nm": a, "std_b_nm": b, "diverged": diverged}

    res = [row("thesis", "stair", 2.0, 2.0), row("thesis", "sine30", 10.0, 10.0), row("thesis", "sine45", 10.0, 10.0),
           row("x", "stair", 2.02, 1.0), row("x", "sine30", 6.9, 7.0), row("x", "sine45", 5.0, 7.1),
           row("y", "stair", 1.0, 1.0), row("y", "sine30", 1.0, 1.0), row("y", "sine45", 1.0, 1.0, diverged=True)]
    t = grid_targets(res, ["thesis", "x", "y"])
    assert t["x"]["missed"] == ["stair", "sine45"] and t["x"]["worst_ratio"]["sine30"] == pytest.approx(0.70)
    assert t["y"]["missed"] == ["sine45"] and not t["y"]["all_met"] and t["x"]["n"] == 3


def test_compare_grid_finds_the_shipped_rows_table_worse_between_rows(tmp_path):
    """``compare --grid`` runs the 10-200 Hz grid and judges every reference: the independent-rows BO
    table misses the target between its 100 and 200 Hz rows (docs/TUNING.md), the thesis is the base."""
    import json
    from pathlib import Path

    from piezo_env.cli import main
    from tuners.compare import GRID_HZ

    bo_table = str(Path(__file__).resolve().parent.parent / BO_TABLE)
    assert main(["compare", "thesis", bo_table, "--grid", "--seeds", "0", "--duration", "0.4",
                 "--json", str(tmp_path / "c.json")]) == 0
    rep = json.loads((tmp_path / "c.json").read_text())
    g = rep["grid_targets"]["bo_table"]
    assert g["n"] == 1 + 3 + len(GRID_HZ) and "sine150" in g["missed"] and g["worst_ratio"]["sine150"] > 1.5


def test_two_fresh_runs_give_the_same_table(tmp_path, start):
    a, ra = tune_schedule(start, _cfg(tmp_path / "a", block_trials=12))
    b, _ = tune_schedule(start, _cfg(tmp_path / "b", block_trials=12))
    assert a.to_dict()["gains"] == b.to_dict()["gains"] and a.margins == b.margins
    assert any(x["trial"] != 0 for x in ra["blocks"])                 # rows moved: not trivially equal


def test_cli_schedule_after_rows_keeps_their_weight_and_search_space(tmp_path):
    """``tune --schedule-trials`` after a row tune tunes the same gains with the same sync weight as the
    rows (here the defaults: no outer PI, w_sync 0.25), not the --start defaults (outer PI, 0.1)."""
    from piezo_env.cli import main

    out = tmp_path / "t.json"
    assert main(["tune", "--frequencies", "60", "--trials", "3", "--seeds", "100", "--duration", "0.2",
                 "--schedule-trials", "2", "--schedule-sweeps", "1", "--storage", f"sqlite:///{tmp_path}/r.db",
                 "--out", str(out), "--no-progress"]) == 0
    st = GainTable.load(out).provenance["settings"]
    assert st["tune_outer"] is False and st["w_sync"] == 0.25
