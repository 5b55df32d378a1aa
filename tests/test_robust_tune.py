"""Tuning that must hold beyond the nominal twin: the uncertainty set of the robust-stability
constraint, the drawn ensemble, effects in the linear loop, study names from the twin's content."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

pytest.importorskip("optuna")

from piezo_env.control.gains import Gains  # noqa: E402
from piezo_env.params import TwinParams  # noqa: E402
from piezo_env.stability import StabilityError, small_gain, uncertain_margin  # noqa: E402
from tuners import bo  # noqa: E402
from tuners.ensemble import GAIN_KEYS, draw_ensemble  # noqa: E402

THESIS_30 = Gains()  # Table 7-1, 30 Hz row


def _margin(g, p=None, **kw):
    return float(small_gain(g, p, with_margins=False, **kw)["max_relative_uncertainty"])


def test_uncertain_margin_without_uncertainty_is_the_nominal_margin():
    r = uncertain_margin(THESIS_30)
    assert r["margin"] == _margin(THESIS_30)
    assert len(r["grid"]) == 1


def test_uncertain_margin_is_the_worst_plant_of_the_set():
    """Independent route: each plant of the set built by hand, as a user would, through the params
    (the delay key and G's gain keys) instead of small_gain's delay/plant arguments."""
    r = uncertain_margin(THESIS_30, delay_samples=2, gain_rel=0.2)
    assert len(r["grid"]) == 3 * 3
    by_hand = []
    for d in (0, 1, 2):
        for s in (0.8, 1.0, 1.2):
            p = TwinParams().replace(timing__extra_delay_samples=d,
                                     **{k.replace(".", "__"): TwinParams()[k] * s
                                        for k in ("mechanics.g00_gain", "mechanics.g01_gain", "mechanics.g11_gain")})
            by_hand.append(_margin(THESIS_30, p))
    assert r["margin"] == pytest.approx(min(by_hand), rel=1e-9)
    assert r["margin"] < _margin(THESIS_30)                      # more delay or gain costs margin here
    with pytest.raises(StabilityError, match="delay_samples"):
        uncertain_margin(THESIS_30, delay_samples=-1)
    with pytest.raises(StabilityError, match="gain_rel"):
        uncertain_margin(THESIS_30, gain_rel=float("nan"))


def test_the_linear_loop_includes_the_diagnosis_linear_findings():
    """A twin from ``diagnose --params-out`` (delay written as effects.delay_samples) gets the margin
    of the same twin written with the kernel's own key."""
    found = TwinParams().replace(effects__delay_samples=1)
    kernel = TwinParams().replace(timing__extra_delay_samples=1)
    assert _margin(THESIS_30, found) == pytest.approx(_margin(THESIS_30, kernel), rel=1e-12)
    assert _margin(THESIS_30, found) != pytest.approx(_margin(THESIS_30), rel=1e-3)


def test_draw_ensemble_is_seeded_and_spreads_as_asked():
    p = TwinParams()
    a, b = draw_ensemble(p, 64, gain_rel=0.1, delay_max=2, seed=5), draw_ensemble(p, 64, gain_rel=0.1, delay_max=2, seed=5)
    assert [x.digest() for x in a] == [x.digest() for x in b]
    assert draw_ensemble(p, 3, seed=6)[0].digest() != a[0].digest()
    for k in GAIN_KEYS:
        lr = np.log([x[k] / p[k] for x in a])
        assert abs(lr.mean()) < 0.04 and 0.075 < lr.std() < 0.125        # 64 draws of N(0, 0.1): ~3 standard errors
    d = [x["timing.extra_delay_samples"] for x in a]
    assert set(d) == {0, 1, 2}
    with pytest.raises(bo.TuneError, match="ensemble"):
        draw_ensemble(p, -1)
    with pytest.raises(bo.TuneError, match="ensemble-gain"):
        draw_ensemble(p, 2, gain_rel=2.0)


def test_study_name_comes_from_the_twin_content_not_its_path(tmp_path):
    p = TwinParams().replace(mechanics__g00_gain=5.9)
    (tmp_path / "a").mkdir()
    pa, pb = tmp_path / "a" / "twin.json", tmp_path / "b.json"
    p.save(pa)
    p.save(pb)
    ca, cb = bo.TuneConfig(params_path=str(pa)), bo.TuneConfig(params_path=str(pb))
    assert ca.study_name(60.0) == cb.study_name(60.0)
    other = tmp_path / "c.json"
    TwinParams().save(other)
    assert bo.TuneConfig(params_path=str(other)).study_name(60.0) != ca.study_name(60.0)
    assert bo.TuneConfig(delay_uncertainty=1).study_name(60.0) != bo.TuneConfig().study_name(60.0)


def test_ensemble_objective_scores_every_twin_and_constrains_on_the_worst(tmp_path):
    cfg = bo.TuneConfig(frequencies_hz=[60.0], seeds=[100, 101], duration_s=0.2, ensemble=2, ensemble_delay_max=2,
                        ensemble_seed=3, delay_uncertainty=1, storage=f"sqlite:///{tmp_path}/t.db",
                        study_prefix=f"t{uuid.uuid4().hex[:6]}").validate()
    obj = bo.Objective(cfg, 60.0)
    assert len(obj.sims) == 3
    g = bo.thesis_gains_at(cfg, 60.0)
    risk, stats = obj.evaluate(g)
    assert len(stats["costs"]) == 3 * 2
    assert risk == pytest.approx(bo.cvar(stats["costs"], cfg.alpha))
    m, _ = obj.margin(g)
    twins = cfg.twins()
    assert m == pytest.approx(min(uncertain_margin(g, t, delay_samples=1)["margin"] for t in twins), rel=1e-12)
    assert m <= _margin(g)
    with pytest.raises(bo.TuneError, match="delay-uncertainty"):
        bo.TuneConfig(delay_uncertainty=9).validate()


# ---------------------------------------------------------------- batched trials
def test_batched_trials_score_as_one_at_a_time(tmp_path):
    """Objective.run_batch (one kernel call for all asked trials) gives each trial the risk that
    the per-trial evaluate gives the same gains."""
    import optuna

    cfg = bo.TuneConfig(frequencies_hz=[60.0], seeds=[100, 101], duration_s=0.2, sampler="cmaes", prune=False,
                        storage=f"sqlite:///{tmp_path}/t.db", study_prefix=f"t{uuid.uuid4().hex[:6]}").validate()
    obj = bo.Objective(cfg, 60.0)
    st = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=1))
    trials = [st.ask() for _ in range(5)]
    states = obj.run_batch(st, trials)
    assert len(states) == 5
    for t in st.get_trials():
        g = bo.gains_from_params(t.params, cfg.sync_mode)
        risk, _ = obj.evaluate(g)
        assert t.user_attrs["objective_nm"] == pytest.approx(risk, rel=1e-12, abs=1e-12)
        assert t.user_attrs["margin"] == pytest.approx(obj.margin(g)[0], rel=1e-12)


def test_batched_tune_stores_every_trial_and_resumes(tmp_path):
    cfg = bo.TuneConfig(frequencies_hz=[60.0], n_trials=20, seeds=[100], duration_s=0.15, sampler="cmaes", batch=8,
                        storage=f"sqlite:///{tmp_path}/t.db", study_prefix=f"t{uuid.uuid4().hex[:6]}").validate()
    ran = bo.run_worker(cfg)
    assert ran[60.0] == 20                                  # 8 + 8 + 4
    import optuna

    st = optuna.load_study(study_name=cfg.study_name(60.0), storage=cfg.storage)
    assert bo.n_finished(st) == 20
    first = st.get_trials()[0]
    assert first.user_attrs.get("start", "").startswith("thesis")   # trial 0 is the thesis, as one at a time
    cfg.n_trials = 30
    assert bo.run_worker(cfg)[60.0] == 10                   # resumes: only what is missing
    assert bo.n_finished(optuna.load_study(study_name=cfg.study_name(60.0), storage=cfg.storage)) == 30
    table = bo.build_table(cfg)
    assert table.provenance["study"]["60"]["trials"]
    with pytest.raises(bo.TuneError, match="one worker"):
        bo.tune(cfg, workers=2)


def test_linear_cmaes_sampler_samples_as_optunas():
    """make_sampler('cmaes') lists the study's trials without deep-copying every pruned trial at
    every ask; a study of 60 trials (a third pruned, so the pruned trials' values feed CMA-ES)
    asks exactly the points that Optuna's own CmaEsSampler asks with the same settings."""
    import warnings

    import optuna

    def run(sampler):
        st = optuna.create_study(sampler=sampler)
        for i in range(60):
            t = st.ask()
            x, y = t.suggest_float("x", -2.0, 2.0), t.suggest_float("y", 0.1, 10.0, log=True)
            v = (x - 0.3) ** 2 + (y - 2.0) ** 2
            t.report(v * 1.5, 0)
            st.tell(t, state=optuna.trial.TrialState.PRUNED) if i % 3 == 1 else st.tell(t, v)
        return [t.params for t in st.get_trials()]

    kw = dict(seed=7, n_startup_trials=1, x0={"x": 0.0, "y": 1.0}, sigma0=0.15, popsize=6,
              consider_pruned_trials=True, warn_independent_sampling=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ours, stock = run(bo._cmaes_sampler_class()(**kw)), run(optuna.samplers.CmaEsSampler(**kw))
    assert bo._cmaes_sampler_class() is not optuna.samplers.CmaEsSampler
    assert ours == stock
    assert len({(p["x"], p["y"]) for p in ours}) == 60        # CMA-ES moved: not one point repeated


@pytest.mark.parametrize("batch", [6, 4, 9])
def test_linear_cmaes_sampler_asks_batches_as_optunas(batch):
    """Batches asked before they are told (optimize_batched): the sampler reuses the optimizer told at
    the first ask of a generation instead of re-telling it at every ask; the points are exactly the
    stock CmaEsSampler's, for a batch of one generation (6), smaller (4) and spanning two (9)."""
    import warnings

    import optuna

    def run(sampler):
        st = optuna.create_study(sampler=sampler)
        for b in range(0, 72, batch):
            ts = [st.ask() for _ in range(batch)]
            xy = [(t.suggest_float("x", -2.0, 2.0), t.suggest_float("y", 0.1, 10.0, log=True)) for t in ts]
            for i, (t, (x, y)) in enumerate(zip(ts, xy)):      # all suggested, then all told (as run_batch)
                v = (x - 0.3) ** 2 + (y - 2.0) ** 2
                t.report(v * 1.5, 0)
                st.tell(t, state=optuna.trial.TrialState.PRUNED) if (b + i) % 3 == 1 else st.tell(t, v)
        stored = sum(any(k.startswith("cma:optimizer") for k in t.system_attrs) for t in st.get_trials())
        return [t.params for t in st.get_trials()], stored

    kw = dict(seed=7, n_startup_trials=1, x0={"x": 0.0, "y": 1.0}, sigma0=0.15, popsize=6,
              consider_pruned_trials=True, warn_independent_sampling=False)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        (ours, n_ours), (stock, n_stock) = run(bo._cmaes_sampler_class()(**kw)), run(optuna.samplers.CmaEsSampler(**kw))
    assert ours == stock
    assert 0 < n_ours < n_stock         # the reuse ran: fewer trials store a re-told optimizer
    assert len({(p["x"], p["y"]) for p in ours}) == len(ours)   # CMA-ES moved: not one point repeated


def test_bulk_written_trials_read_back_as_added_one_by_one(tmp_path):
    """add_trials_bulk (one transaction, Optuna's ORM rows) against Study.add_trials (the public
    API, one trial at a time): the same trials come back through load_study."""
    import optuna

    src = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    for i in range(6):
        t = src.ask()
        x = t.suggest_float("x", 0.0, 1.0)
        t.suggest_float("k", 2.0, 100.0, log=True)
        t.set_user_attr("eval", {"costs": [x, float(i)], "ok": True})
        t.report(x * 2, 0)
        t.report(float("inf") if i == 3 else x, 1)
        if i == 4:
            src.tell(t, state=optuna.trial.TrialState.PRUNED)
        else:
            src.tell(t, float("inf") if i == 5 else x)
    frozen = src.get_trials()
    a = optuna.create_study(storage=f"sqlite:///{tmp_path}/a.db", study_name="a")
    b = optuna.create_study(storage=f"sqlite:///{tmp_path}/b.db", study_name="b")
    a.add_trial(frozen[0])                                   # existing trials: the bulk ones are numbered after
    b.add_trial(frozen[0])
    a.add_trials(frozen[1:])
    bo.add_trials_bulk(b, frozen[1:])
    ta = optuna.load_study(study_name="a", storage=f"sqlite:///{tmp_path}/a.db").get_trials()
    tb = optuna.load_study(study_name="b", storage=f"sqlite:///{tmp_path}/b.db").get_trials()
    assert len(ta) == len(tb) == 6
    for x, y in zip(ta, tb):
        assert (x.number, x.state, x.values, x.params, x.distributions, x.user_attrs, x.system_attrs,
                x.intermediate_values) == (y.number, y.state, y.values, y.params, y.distributions, y.user_attrs,
                                           y.system_attrs, y.intermediate_values)


def test_dense_grid_margin_sees_what_the_rows_hide():
    """The check of ``piezo-lab compare``: the thesis's schedule keeps its 0.236 everywhere (its outer
    and sync gains do not change with f, and only they enter T_I); the shipped BO table's rows
    all keep 0.2, yet between them the PCHIP-interpolated gains fall below it."""
    from tuners.compare import dense_margins
    from tuners.gaintable import GainTable

    th = dense_margins(GainTable.from_thesis())
    assert th["n"] == 191 and th["below"] == [] and th["min_margin"] == pytest.approx(0.236, abs=5e-4)
    bo_t = GainTable.load("tuners/data/bo_table.json")
    rows = [_margin(g) for g in bo_t.gains]
    d = dense_margins(bo_t)
    assert min(rows) >= 0.2 - 1e-9
    assert d["min_margin"] < 0.2 and d["below"]
    assert all(f not in d["below"] for f in bo_t.breakpoints_hz)
