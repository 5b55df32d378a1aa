"""Bayesian optimisation: risk measure, chunked batch, constraint never best, pruning, workers, resume.

The PostgreSQL test needs PIEZO_LAB_PG_URL (``eval "$(.ci/postgres.sh start)"``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from dataclasses import asdict
from pathlib import Path

import pytest

optuna = pytest.importorskip("optuna")

from optuna.trial import TrialState  # noqa: E402

from piezo_env import Simulator, references  # noqa: E402
from baselines.thesis import thesis_gains  # noqa: E402
from tuners import bo  # noqa: E402
from tuners.gaintable import GainTable  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def _cfg(tmp_path, **kw):
    base = dict(frequencies_hz=[60.0], n_trials=12, seeds=[100, 101], duration_s=0.2, storage=f"sqlite:///{tmp_path}/t.db",
                heartbeat_s=1, study_prefix=f"t{uuid.uuid4().hex[:6]}")
    base.update(kw)
    return bo.TuneConfig(**base).validate()


# ---------------------------------------------------------------- risk measure
def test_cvar_closed_forms():
    x = [3.0, 1.0, 4.0, 2.0]
    assert bo.cvar(x, 0.25) == 4.0                    # worst of 4
    assert bo.cvar(x, 1.0) == 2.5                     # mean
    assert bo.cvar(x, 0.5) == 3.5                     # mean of the worst two
    assert bo.cvar(x, 0.375) == pytest.approx((4 + 0.5 * 3) / 1.5)   # fractional tail weight
    assert bo.cvar(x, 0.1) == 4.0
    assert bo.cvar([1.0, float("nan")], 0.5) == float("inf")


def test_episode_cost():
    m = {"diverged": False, "error_std_nm": {"a": 3.0, "b": 5.0}, "sync_std_nm": 4.0}
    assert bo.episode_cost(m, 0.25) == 5.0 + 1.0
    assert bo.episode_cost(m, 0.5, "mean") == 4.0 + 2.0
    assert bo.episode_cost({**m, "diverged": True}, 0.25) == bo.FAILED_COST_NM
    base = {"error_std_nm": {"a": 6.0, "b": 5.0}, "sync_std_nm": 8.0}
    assert bo.episode_cost(m, 0.5, "rel", base) == pytest.approx(max(3 / 6, 5 / 5) + 0.5 * 4 / 8)


# ---------------------------------------------------------------- chunked batch = Simulator.run_batch
def test_chunked_batch_equals_run_batch():
    sim = Simulator()
    ref = references.sine(45.0, 0.2)
    gains = [thesis_gains("sine30"), thesis_gains("sine60")]
    want = [r.metrics for r in sim.run_batch([ref, ref], gains, [3, 4])]
    cb = bo.ChunkedBatch(sim, ref, gains, [3, 4])
    cb.advance(1)
    cb.advance(517)
    half = cb.advance(700)
    got = cb.advance(ref.n)
    for w, g in zip(want, got):
        for p in "ab":
            assert g["error_std_nm"][p] == w["error_std_nm"][p]
        assert g["sync_std_nm"] == w["sync_std_nm"]
    assert half[0]["scored_ticks"] < got[0]["scored_ticks"]


def test_chunked_batch_repeated_seeds_give_the_runs_of_those_seeds():
    """A batch repeats each noise seed once per gain set and draws it once: every stage still equals
    ``Simulator.run_batch`` with that seed (the draw of stage 2 is the copy of stage 0's)."""
    sim = Simulator()
    ref = references.sine(60.0, 0.2)
    gains = [thesis_gains("sine30"), thesis_gains("sine60"), thesis_gains("sine60"), thesis_gains("sine30")]
    seeds = [5, 6, 5, 6]
    want = [r.metrics for r in sim.run_batch([ref] * 4, gains, seeds)]
    got = bo.ChunkedBatch(sim, ref, gains, seeds).advance(ref.n)
    for w, g in zip(want, got):
        assert (g["error_std_nm"]["a"], g["error_std_nm"]["b"], g["sync_std_nm"]) == \
            (w["error_std_nm"]["a"], w["error_std_nm"]["b"], w["sync_std_nm"])
    assert got[1]["error_std_nm"]["a"] != got[2]["error_std_nm"]["a"]     # same gains, other seed


# ---------------------------------------------------------------- constraint never best
def _inverted(monkeypatch):
    """Objective whose value favours a high sync Dp: the best values are the (nominally) unstable sets."""
    def fake_eval(self, gains, trial=None):
        v = 10.0 - 5.0 * gains.sync_kp
        if trial is not None:
            trial.report(v, 0)
        return v, {"std_a_nm": v, "std_b_nm": v, "sync_std_nm": 0.0, "diverged": False, "costs_nm": [v]}

    monkeypatch.setattr(bo.Objective, "evaluate", fake_eval)


@pytest.mark.parametrize("sampler", ["tpe", "cmaes"])
def test_infeasible_never_best(tmp_path, monkeypatch, sampler):
    _inverted(monkeypatch)
    cfg = _cfg(tmp_path, sampler=sampler, n_trials=25, prune=False, min_margin=0.2, enqueue_thesis=False)
    study = bo.open_study(cfg, 60.0)
    bo.optimize_until(study, bo.Objective(cfg, 60.0), cfg.n_trials)
    done = study.get_trials(states=(TrialState.COMPLETE,))
    infeasible = [t for t in done if not bo.is_feasible(t)]
    assert infeasible, "the test needs infeasible trials"
    # by the raw objective the best trial is infeasible: the selection must not follow it
    raw_best = min(done, key=lambda t: t.user_attrs["objective_nm"])
    assert not bo.is_feasible(raw_best)
    best = bo.best_feasible(study)
    assert bo.is_feasible(best) and best.user_attrs["margin"] >= 0.2
    assert best.user_attrs["objective_nm"] == min(t.user_attrs["objective_nm"] for t in done if bo.is_feasible(t))
    # the recorded constraint agrees with an independent small_gain call
    from piezo_env.stability import small_gain

    g = bo.gains_from_params(best.params, "stage2")
    assert small_gain(g, with_margins=False)["max_relative_uncertainty"] >= 0.2
    # and the table built from the study carries that margin
    table = bo.build_table(cfg)
    assert table.margins[0] >= 0.2 and table.gains[0].sync_kp == pytest.approx(best.params["sync_kp"])
    if sampler == "cmaes":   # no constraints API: infeasible trials got a penalty on top
        t = infeasible[0]
        assert t.value > t.user_attrs["objective_nm"] + bo.PENALTY_NM - 1e-9
    else:                    # constraints API: the constraint is recorded where the sampler reads it
        assert all(t.constraints for t in done)


def test_no_feasible_trial_is_an_error(tmp_path, monkeypatch):
    _inverted(monkeypatch)
    cfg = _cfg(tmp_path, n_trials=4, prune=False, min_margin=0.99, enqueue_thesis=False)
    study = bo.open_study(cfg, 60.0)
    bo.optimize_until(study, bo.Objective(cfg, 60.0), cfg.n_trials)
    with pytest.raises(bo.TuneError, match="none of the 4 complete trials satisfies"):
        bo.best_feasible(study)


# ---------------------------------------------------------------- the real objective, pruning, reproducibility
def test_real_tune_prunes_reproduces_and_builds_table(tmp_path):
    cfg = _cfg(tmp_path, frequencies_hz=[30.0, 100.0], n_trials=14, seed=5)
    table, wall = bo.tune(cfg, progress_bar=False)
    st = optuna.load_study(study_name=cfg.study_name(30.0), storage=bo.make_storage(cfg.storage, None))
    trials = st.get_trials()
    assert bo.n_finished(st) == 14
    assert trials[0].user_attrs.get("start", "").startswith("thesis")           # trial 0 = thesis gains
    assert trials[0].params["k_a0"] == pytest.approx(13.6)
    assert any(t.state == TrialState.PRUNED for t in trials)
    for t in trials:
        if t.state == TrialState.COMPLETE:
            assert set(t.intermediate_values) == {0, 1}                         # half episode, full episode
    assert len(table) == 2 and all(m >= cfg.min_margin for m in table.margins)
    assert table.provenance["tuner"] == "optuna-tpe" and table.provenance["seed"] == 5
    p = table.save(tmp_path / "table.json")
    assert GainTable.load(p) == table
    # the same settings and seed in a fresh storage give the same trials
    cfg2 = bo.TuneConfig(**{**asdict(cfg), "storage": f"sqlite:///{tmp_path}/t2.db"}).validate()
    table2, _ = bo.tune(cfg2, progress_bar=False)
    st2 = optuna.load_study(study_name=cfg2.study_name(30.0), storage=bo.make_storage(cfg2.storage, None))
    assert [t.params for t in st2.get_trials()] == [t.params for t in trials]
    assert table2.gains == table.gains


def test_rerun_resumes_only_missing_trials(tmp_path):
    cfg = _cfg(tmp_path, n_trials=5)
    assert bo.run_worker(cfg)[60.0] == 5
    assert bo.run_worker(cfg)[60.0] == 0                       # nothing missing
    cfg.n_trials = 8
    assert bo.run_worker(cfg)[60.0] == 3
    st = optuna.load_study(study_name=cfg.study_name(60.0), storage=bo.make_storage(cfg.storage, None))
    assert bo.n_finished(st) == 8


def test_bad_settings():
    with pytest.raises(bo.TuneError, match="sampler"):
        bo.TuneConfig(sampler="random").validate()
    with pytest.raises(bo.TuneError, match="2500"):
        bo.TuneConfig(frequencies_hz=[3000.0]).validate()
    with pytest.raises(bo.TuneError, match="min-margin"):
        bo.TuneConfig(min_margin=1.5).validate()
    with pytest.raises(bo.TuneError, match="storage"):
        bo.make_storage("nosuchdb://x")
    with pytest.raises(bo.TuneError, match="stair-hz"):
        bo.TuneConfig(frequencies_hz=[30.0], stair_hz=50.0).validate()


def test_stair_row(tmp_path):
    cfg = _cfg(tmp_path, frequencies_hz=[30.0], stair_hz=1.0, paths="rel")
    assert cfg.breakpoints() == [1.0, 30.0]
    obj = bo.Objective(cfg, 1.0)
    assert obj.ref.name == "stair"
    # the thesis on its own seeds scores exactly 1 + w_sync (ratios to itself)
    risk, _ = obj.evaluate(bo.thesis_gains_at(cfg, 0.0))
    assert risk == pytest.approx(1.0 + cfg.w_sync, abs=1e-12)
    assert bo.thesis_start(cfg, 1.0)["k_a0"] == 13.6          # the stair's thesis row is the 30 Hz row


# ---------------------------------------------------------------- several workers on one study
def _two_workers(cfg) -> list[dict]:
    bo.make_storage(cfg.storage, None)     # as bo.tune does: the tables exist before the workers start
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    payload = json.dumps(asdict(cfg))
    procs = [subprocess.Popen([sys.executable, "-m", "tuners.bo", "worker", payload, str(w)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for w in range(2)]
    outs = []
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err[-2000:]
        outs.append(json.loads([ln for ln in out.splitlines() if ln.startswith("{")][-1]))
    return outs


def _check_shared(cfg, outs):
    st = optuna.load_study(study_name=cfg.study_name(60.0), storage=bo.make_storage(cfg.storage, None))
    trials = st.get_trials()
    ran = [o["ran"]["60"] for o in outs]
    assert sum(ran) == len(trials)                            # every trial either worker ran is in the study
    assert not [t for t in trials if t.state in (TrialState.FAIL, TrialState.RUNNING)]
    assert bo.n_finished(st) >= cfg.n_trials                  # at most one extra per other worker in flight
    assert bo.n_finished(st) <= cfg.n_trials + 1
    workers = {t.user_attrs["info"]["worker"] for t in trials}
    assert workers == {0, 1}                                  # both contributed
    assert len({t.number for t in trials}) == len(trials)


# The workers' heartbeat is 5 s here (grace 10 s): a fresh worker loads the numba kernel with
# the GIL held, and on a loaded 2-core machine that can starve a 1 s heartbeat past its 2 s
# grace, so that the other worker fails a live trial as stale (seen once in CI).
def test_two_workers_sqlite(tmp_path):
    cfg = _cfg(tmp_path, n_trials=16, heartbeat_s=5)
    _check_shared(cfg, _two_workers(cfg))


@pytest.mark.skipif(not os.environ.get("PIEZO_LAB_PG_URL"),
                    reason="PIEZO_LAB_PG_URL not set: start a server with eval \"$(.ci/postgres.sh start)\"")
def test_two_workers_postgres(tmp_path):
    cfg = _cfg(tmp_path, n_trials=16, storage=os.environ["PIEZO_LAB_PG_URL"], heartbeat_s=5)
    _check_shared(cfg, _two_workers(cfg))
    table = bo.build_table(cfg)
    assert table.margins[0] >= cfg.min_margin


# ---------------------------------------------------------------- a waiting trial is popped once
# Optuna pops an enqueued trial by reading its state and then writing WAITING -> RUNNING; on
# SQLite that is atomic only because make_storage's storage opens that state-change transaction
# with BEGIN IMMEDIATE (bo._sqlite_storage_class; SQLite ignores SELECT ... FOR UPDATE). Without
# it two workers popped the same trial: one ran it twice or crashed with "Trial#N has already
# finished" (CI, test_two_workers_sqlite).
POP_WORKER = textwrap.dedent("""
    import sys, json
    from tuners import bo
    import optuna
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    url, name, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    study = optuna.load_study(study_name=name, storage=bo.make_storage(url, None))
    seen = []
    def obj(trial):
        seen.append(trial.number)
        return trial.suggest_float("x", 0, 1000)
    study.optimize(obj, n_trials=n)
    print(json.dumps(seen), flush=True)
""")


def test_sqlite_enqueued_trial_is_popped_once(tmp_path):
    script = tmp_path / "pop.py"
    script.write_text(POP_WORKER)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    n_enqueued, per_worker = 60, 30
    for rnd in range(3):                  # unguarded, this test failed 3 of 3 runs
        url = f"sqlite:///{tmp_path}/pop{rnd}.db"
        study = optuna.create_study(storage=bo.make_storage(url, None), study_name="pop")
        for i in range(n_enqueued):
            study.enqueue_trial({"x": float(i)})
        procs = [subprocess.Popen([sys.executable, str(script), url, "pop", str(per_worker)], cwd=ROOT, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
        seen = []
        for p in procs:
            out, err = p.communicate(timeout=300)
            assert p.returncode == 0, err[-2000:]
            seen += json.loads(out.splitlines()[-1])
        assert sorted(seen) == list(range(n_enqueued))           # each enqueued trial ran once, by one worker
        trials = study.get_trials()
        assert len(trials) == n_enqueued
        assert all(t.state == TrialState.COMPLETE for t in trials)
        assert sorted(t.params["x"] for t in trials) == [float(i) for i in range(n_enqueued)]


# ---------------------------------------------------------------- a killed worker, restarted, resumes
# The kill is placed by the worker itself, not by polling the study: in trial BLOCK_AT the
# worker writes the trial's parameters, waits until its heartbeat thread has stored a first
# heartbeat, prints IN-TRIAL and then waits until it is killed. A polled kill depended on
# timing and failed on a loaded machine: the trial was seen RUNNING before its parameters were
# written, and the retried copy sampled new ones ({'x': 0.417} != {}). And Optuna never calls a
# trial stale that has no heartbeat at all (a kill in the first milliseconds of a trial, before
# the heartbeat thread's first beat): that trial stays RUNNING for good, and it did once here.
SLOW_WORKER = textwrap.dedent("""
    import sqlite3, sys, time
    from tuners import bo
    url, name, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
    block_at = int(sys.argv[4]) if len(sys.argv) > 4 else -1
    import optuna
    storage = bo.make_storage(url, heartbeat_s=1)
    study = optuna.create_study(storage=storage, study_name=name, load_if_exists=True,
                                sampler=optuna.samplers.RandomSampler(seed=1))
    def obj(trial):
        x = trial.suggest_float("x", 0, 1)          # the parameter is in the storage from here on
        if trial.number == block_at:
            con = sqlite3.connect(url[len("sqlite:///"):])
            q = "select count(*) from trial_heartbeats where trial_id = ?"
            while con.execute(q, (trial._trial_id,)).fetchone()[0] == 0:
                time.sleep(0.05)                     # the heartbeat thread's first beat
            con.close()
            print("IN-TRIAL", trial.number, flush=True)
            while True:                              # until SIGKILL
                time.sleep(1)
        return x
    print(bo.optimize_until(study, obj, n), flush=True)
""")


def _kill_mid_trial(url, script, env, storage, block_at=2):
    """Start the worker, SIGKILL it inside trial ``block_at`` (parameters written); return that trial."""
    p = subprocess.Popen([sys.executable, str(script), url, "s", "6", str(block_at)], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()                                 # blocks until the worker is inside the trial
    assert line.split() == ["IN-TRIAL", str(block_at)], (line, p.stderr.read()[-2000:] if p.poll() else "")
    os.kill(p.pid, signal.SIGKILL)                             # killed mid-trial
    p.communicate()
    ts = optuna.load_study(study_name="s", storage=storage).get_trials()
    running = [t for t in ts if t.state == TrialState.RUNNING]
    assert [t.number for t in running] == [block_at]
    assert sum(t.state == TrialState.COMPLETE for t in ts) == block_at
    return running[0]


def test_killed_worker_resumes(tmp_path):
    url = f"sqlite:///{tmp_path}/kill.db"
    script = tmp_path / "slow.py"
    script.write_text(SLOW_WORKER)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    storage = bo.make_storage(url, None)
    running = _kill_mid_trial(url, script, env, storage)      # RUNNING, and nobody will finish it
    assert set(running.params) == {"x"}
    # Wait until the storage itself calls the trial stale (its last heartbeat older than the grace
    # period of 2 heartbeats): SQLite's timestamps have a resolution of one second, so a fixed
    # sleep of 2.5 s was stale or not depending on where in the second the heartbeat fell, and
    # the restarted worker's trials can all start within that margin.
    hb_storage = bo.make_storage(url, heartbeat_s=1)
    study_id = optuna.load_study(study_name="s", storage=hb_storage)._study_id
    deadline = time.monotonic() + 120
    while running._trial_id not in hb_storage._get_stale_trial_ids(study_id):
        assert time.monotonic() < deadline, "the killed trial never became stale"
        time.sleep(0.2)
    r = subprocess.run([sys.executable, str(script), url, "s", "6"], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    st = optuna.load_study(study_name="s", storage=storage)
    ts = st.get_trials()
    assert ts[running.number].state == TrialState.FAIL         # the killed trial was failed by the heartbeat
    assert sum(t.state == TrialState.COMPLETE for t in ts) == 6
    retried = [t for t in ts if optuna.storages.RetryHeartbeatStaleTrialCallback.retried_trial_number(t)
               == running.number]
    assert retried and retried[0].state == TrialState.COMPLETE
    assert retried[0].params == running.params                 # re-queued with the same gains


# ---------------------------------------------------------------- the BO objective as a score
def test_bo_objective_score_is_the_bos_objective():
    """bo_objective_score uses the shipped BO run's settings and gives back the objective that run stored for its
    best 30 Hz trial; the thesis scores 1 + w_sync (it is its own reference)."""
    table = GainTable.load(ROOT / "tuners" / "data" / "bo_table.json")
    st = table.provenance["settings"]
    assert {k: st[k] for k in bo.BO_OBJECTIVE} == bo.BO_OBJECTIVE
    r = bo.bo_objective_score(table.gains_at, frequencies_hz=(30.0,), stair_hz=None)
    assert r["per_frequency"][30.0] == pytest.approx(table.provenance["best"]["30"]["objective"], rel=1e-9)
    th = bo.bo_objective_score(GainTable.from_thesis().gains_at, frequencies_hz=(60.0,), stair_hz=None)
    assert th["mean"] == pytest.approx(1.0 + bo.BO_OBJECTIVE["w_sync"], rel=1e-12)


# ---------------------------------------------------------------- compare
def test_compare_thesis_matches_reproduce_and_targets():
    from baselines.reproduce import reproduce
    from tuners import compare

    rep = reproduce(seeds=(0, 1, 2), duration_s=1.0)
    want = {r["reference"]: r for r in rep["results"] if r["config"] == "lin_sync"}
    th = GainTable.from_thesis()
    report = compare.evaluate({"thesis": th, "copy": GainTable.from_thesis()}, between_hz=[45.0])
    got = {r["reference"]: r for r in report["results"] if r["table"] == "thesis"}
    assert set(got) == {"stair", "sine30", "sine60", "sine100", "sine45"}
    for ref in ("stair", "sine30", "sine60", "sine100"):        # same gains, seeds, references -> same numbers
        for p in "ab":
            assert got[ref][f"std_{p}_nm"] == pytest.approx(want[ref]["error_std_nm"][p], rel=1e-12)
    t = report["targets"]["copy"]
    assert all(c["ratio_a"] == 1.0 and c["ratio_b"] == 1.0 for c in t["per_reference"].values())
    assert t["per_reference"]["stair"]["met"] and not t["per_reference"]["sine30"]["met"] and not t["all_met"]
    text = compare.format_table(report)
    assert "sine45" in text
    # the margin line: the thesis's interpolated 45 Hz gains, certified by small_gain directly
    from piezo_env.stability import small_gain
    m45 = small_gain(th.gains_at(45.0), with_margins=False)["max_relative_uncertainty"]
    assert f"sine45={m45:.3f}" in text


def test_compare_plots(tmp_path):
    pytest.importorskip("matplotlib")
    from tuners import compare

    tables = {"thesis": GainTable.from_thesis()}
    report = compare.evaluate(tables, between_hz=[45.0], seeds=[0], duration_s=0.3)
    paths = compare.plot(report, tables, tmp_path)
    assert [p.name for p in paths] == ["error_std_vs_frequency.png", "ka_vs_frequency.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_progress_in_a_log_file_is_one_summary_line(capsys):
    """tune's progress when stderr is not a terminal (the lab's one convention, piezo_env/progress.py):
    no carriage returns, no line per trial, one summary line at the end; a resumed count shows."""
    from piezo_env.logs import configure
    from piezo_env.progress import Progress
    from tuners.bo import progress_bar_of

    configure()
    bar = progress_bar_of(2400, "tune")
    assert isinstance(bar, Progress) and not bar.live     # pytest's captured stderr is no terminal
    with bar:
        for _ in range(2400):
            bar.update(1)
    err = capsys.readouterr().err
    assert "\r" not in err and len(err.splitlines()) == 1
    assert err.startswith("tune: 2400/2400 trials in ")
    with progress_bar_of(100, "tune") as resumed:
        resumed.n = 57                  # a resumed study: spawn_workers sets n from the storage
        resumed.refresh()
    assert capsys.readouterr().err.startswith("tune: 57/100 trials in ")


# ---------------------------------------------------------------- the demo preset's batch
class _Stop(Exception):
    """Raised by the stand-in of bo.tune once it has seen the resolved config."""


@pytest.mark.parametrize("extra, workers, want", [([], 1, 24), (["--batch", "0"], 1, 0), (["--batch", "8"], 1, 8),
                                                  ([], 2, 0), (["--batch", "0"], 2, 0)])
def test_demo_preset_resolves_batch(tmp_path, monkeypatch, extra, workers, want):
    """--preset demo runs batched (24 trials = one CMA-ES generation per kernel call); an explicit
    --batch wins (--batch 0: one trial at a time); with --workers > 1 the preset's batch drops to 0."""
    from piezo_env.cli import main
    from piezo_env.cli.tune import PRESETS

    seen = {}

    def fake_tune(cfg, workers=1, progress_bar=True):
        seen.update(batch=cfg.batch, trials=cfg.n_trials, sampler=cfg.sampler, workers=workers)
        raise _Stop

    monkeypatch.setattr(bo, "tune", fake_tune)
    with pytest.raises(_Stop):
        main(["tune", "--preset", "demo", "--workers", str(workers), "--storage", f"sqlite:///{tmp_path}/t.db",
              "--out", str(tmp_path / "t.json"), "--no-progress", *extra])
    assert seen == {"batch": want, "trials": PRESETS["demo"]["trials"], "sampler": "cmaes", "workers": workers}


def test_batch_defaults_to_zero_and_is_refused_with_workers(tmp_path, monkeypatch, capsys):
    from piezo_env.cli import main

    seen = {}
    real_tune = bo.tune

    def fake_tune(cfg, workers=1, progress_bar=True):
        seen["batch"] = cfg.batch
        if workers > 1:
            return real_tune(cfg, workers, progress_bar)    # refuses before it runs anything
        raise _Stop

    monkeypatch.setattr(bo, "tune", fake_tune)
    args = ["tune", "--storage", f"sqlite:///{tmp_path}/t.db", "--out", str(tmp_path / "t.json"), "--no-progress"]
    with pytest.raises(_Stop):
        main(args)                                          # no preset: one trial at a time
    assert seen["batch"] == 0
    assert main([*args, "--preset", "demo", "--workers", "2", "--batch", "24"]) == 2
    assert seen["batch"] == 24 and "one worker" in capsys.readouterr().err
