"""``piezo-lab tune --method``: every compared method tuned with the same budget, and the second
table of ``evaluate --baseline all`` (issue 17; tuners/method_tune.py, baselines/tuned.py)."""

from __future__ import annotations

import json
import math
import re

import pytest

pytest.importorskip("optuna")

from baselines import tuned as tuned_mod  # noqa: E402
from baselines.spaces import PARAMETER_SPACES, ROBUST_STABILITY  # noqa: E402
from baselines.tuned import load  # noqa: E402
from piezo_env.cli import main  # noqa: E402
from tuners.method_tune import (MethodObjective, MethodTuneConfig, constrained, method_names,  # noqa: E402
                                published_start, result_row, space, tune_methods)


def test_every_space_is_a_method_and_the_constraint_follows_robust_stability():
    names = method_names()
    assert names[0] == "thesis" and set(names[1:]) == set(PARAMETER_SPACES)   # new spaces are picked up
    assert constrained("thesis")
    for m in PARAMETER_SPACES:
        assert constrained(m) == ROBUST_STABILITY[m].startswith("applies")


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """Every method, 4 trials at 60 Hz, short sines (0.2 s): the same recipe for all."""
    d = tmp_path_factory.mktemp("tm")
    cfg = MethodTuneConfig(methods=method_names(), n_trials=4, duration_s=0.2, seeds=[100, 101],
                           references=["sine60"], storage=f"sqlite:///{d / 't.db'}")
    return cfg, tune_methods(cfg, progress_bar=False)


def test_tiny_tune_stays_in_each_box_and_never_loses_to_the_published_point(tiny):
    cfg, res = tiny
    assert set(res["methods"]) == set(method_names())
    for m, rep in res["methods"].items():
        row = rep["references"]["sine60"]
        for k, (lo, hi, *_r) in space(m).items():
            assert lo <= row["params"][k] <= hi, (m, k)
        assert row["published_point"] == published_start(m, "sine60")
        assert row["trials"]["COMPLETE"] == 4
        if row["published_feasible"]:              # trial 0 is the published point
            assert row["objective"] <= row["published_objective"] + 1e-12, m
        assert rep["constrained"] == constrained(m)
        if rep["constrained"]:
            assert row["margin"] >= cfg.min_margin


def test_a_point_that_violates_the_constraint_is_recorded_and_never_picked(tmp_path):
    import optuna
    from piezo_env import Simulator

    cfg = MethodTuneConfig(methods=["robust_ccc"], duration_s=0.2, seeds=[100])
    obj = MethodObjective(cfg, "robust_ccc", "sine30", Simulator())
    study = optuna.create_study(direction="minimize")
    pub = published_start("robust_ccc", "sine30")
    bad = pub | {"k_i_per_s": 3000.0}            # margin 0.02 < 0.2 (measured), a strong sync integrator
    study.enqueue_trial(pub, user_attrs={"start": "published point"})
    study.enqueue_trial(bad)
    obj.run_batch(study, [study.ask(), study.ask()])
    t_pub, t_bad = study.trials
    assert t_bad.user_attrs["constraint"] > 0 and t_bad.user_attrs["margin"] < cfg.min_margin
    assert t_bad.constraints["robust_margin"] > 0         # what TPE/GP read
    assert t_pub.user_attrs["constraint"] <= 0
    row = result_row(study, obj, pub)
    assert row["trial"] == t_pub.number and row["margin"] >= cfg.min_margin
    # a method the constraint does not apply to records none
    obj2 = MethodObjective(cfg, "koren_ccc", "sine30", Simulator())
    st2 = optuna.create_study(direction="minimize")
    st2.enqueue_trial(published_start("koren_ccc", "sine30"))
    obj2.run_batch(st2, [st2.ask()])
    assert "constraint" not in st2.trials[0].user_attrs


def test_unknown_method_names_the_known_ones(capsys, tmp_path):
    rc = main(["tune", "--method", "no_such", "--out", str(tmp_path / "x.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "no_such" in err and "known: thesis" in err and "koren_ccc" in err
    rc = main(["tune", "--method", "thesis", "--frequencies", "30", "--out", str(tmp_path / "x.json")])
    assert rc == 2 and "--frequencies" in capsys.readouterr().err


def test_cli_writes_the_file_and_respects_overwrite(capsys, tmp_path):
    out = tmp_path / "t.json"
    args = ["tune", "--method", "thesis", "--trials", "2", "--duration", "0.2", "--seeds", "100",
            "--storage", f"sqlite:///{tmp_path / 't.db'}", "--out", str(out), "--no-progress"]
    assert main(args) == 0
    assert "thesis" in capsys.readouterr().out
    d = load(out)
    assert set(d["methods"]) == {"thesis"} and set(d["methods"]["thesis"]["references"]) == set(tuned_mod.REFERENCES)
    assert main(args) == 2 and "--overwrite" in capsys.readouterr().err       # an existing file is refused
    assert main(args + ["--overwrite"]) == 0                                   # resumes: the studies are full


def test_evaluate_all_prints_both_tables(tiny, tmp_path, capsys, monkeypatch):
    import baselines.evaluate as be

    cfg, res = tiny
    f = tmp_path / "tuned.json"
    f.write_text(json.dumps(res))
    # two baselines in the published-gains table (the whole table is tested in test_baselines.py)
    full = be.evaluate_all
    monkeypatch.setattr(be, "evaluate_all", lambda *a, names=None, **k: full(*a, names=("thesis", "koren_ccc"), **k))
    assert main(["evaluate", "--baseline", "all", "--tuned", str(f), "--duration", "0.2", "--seeds", "0"]) == 0
    out = capsys.readouterr().out
    first, second = out.split("tuned with the same budget (4 trials each per reference", 1)
    assert "Fig. 7-23" in first and "twin thesis" in first
    rows = {}
    for line in second.splitlines():
        m = re.match(r"^(\S+) tuned\s+(.*)$", line)
        if m:
            rows[m.group(1)] = m.group(2)
    assert set(rows) == set(method_names())
    for cells in rows.values():      # stair, 30, 60 missing (tuned at 60 Hz only), then 60 Hz as B(A)
        assert re.search(r"\d+\.\d\(\s*\d+\.\d\)", cells)
    assert "Tables 7-10…7-13" in second and "Fig. 7-29" in second and "Fig. 7-35" in second
    assert "claim, the thesis tuned lowest at 30/60/100 Hz (edge path B)" in second
    assert main(["evaluate", "--baseline", "thesis", "--tuned", str(f)]) == 2


#: what docs/BASELINES.md ("Tuned with the same budget") states of the shipped file, held-out seeds 0-2, 1 s
DOCUMENTED_CLAIM = {"b": {"sine30": False, "sine60": False, "sine100": False},
                    "worse": {"sine30": False, "sine60": False, "sine100": False}}
#: ... and which methods are lower than the tuned thesis there (edge path B)
DOCUMENTED_LOWER_B = {"sine30": {"koren_ccc"}, "sine60": {"shih_fuzzy", "koren_ccc", "robust_ccc"},
                      "sine100": {"koren_ccc", "shih_fuzzy"}}


@pytest.mark.skipif(not tuned_mod.SHIPPED.exists(), reason="no shipped tuned file")
def test_the_claim_on_the_shipped_file_is_what_the_docs_say():
    d = load(tuned_mod.SHIPPED)
    assert "thesis" in d["methods"]
    rep = tuned_mod.evaluate_tuned(d, seeds=(0, 1, 2), duration_s=1.0)
    for by, want in DOCUMENTED_CLAIM.items():
        c = tuned_mod.claim(rep, by)
        for r, holds in want.items():
            assert c[r]["holds"] == holds, (by, r, c[r])
    c = tuned_mod.claim(rep, "b")
    for r, names in DOCUMENTED_LOWER_B.items():
        assert set(c[r]["lower"]) == names, (r, c[r])
    # the tuned points beat or equal the published ones on the training seeds (trial 0 is the published point)
    for m, mr in d["methods"].items():
        for r, row in mr["references"].items():
            if row["published_feasible"]:
                assert row["objective"] <= row["published_objective"] + 1e-12, (m, r)
    assert all(math.isfinite(tuned_mod.worse_path(e)) for m in rep["methods"].values() for e in m["results"])
    # every tuned point stays stable on the twin on the held-out seeds: no divergence, and no DAQ clip,
    # amplifier limit or travel limit in any of the 12 methods x 4 references
    for m in rep["methods"].values():
        for e in m["results"]:
            assert not e["diverged"], (e["baseline"], e["reference"])
            assert not any(e["counts"].values()), (e["baseline"], e["reference"], e["counts"])
