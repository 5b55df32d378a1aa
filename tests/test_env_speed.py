"""The compiled env step (``piezo_env/envs/step_kernel.py``) against the NumPy step it replaced
(``piezo_env/envs/reference.py``, frozen): observations, rewards, episode ends and info bit for bit
on fixed seeds, for the single env, the vector env (with its autoreset), a twin with effects,
a diverging gain set, and stages whose periods need padding. Speed itself is measured in
``scripts/bench_env.py``, not here."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils import seeding

from piezo_env import layout as L
from piezo_env.envs.episode import StageBatch
from piezo_env.envs.piezo_stage import PiezoStageEnv, PiezoStageVectorEnv
from piezo_env.envs.reference import ReferenceEnv, RefStages, reference_vector_step
from piezo_env.params import TwinParams
from piezo_env.references import sine
from piezo_env.simulator import Simulator


def _same_info(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k] == b[k], (k, a[k], b[k])


def _run_pair(env: PiezoStageEnv, seed: int, n_steps: int, scale: float, rng_seed: int = 0, options=None):
    """Step env and its reference with the same actions; returns (steps, last termination)."""
    ref = ReferenceEnv(env)
    o1, i1 = env.reset(seed=seed, options=options)
    o2, i2 = ref.reset(seed=seed, options=options)
    assert np.array_equal(o1, o2)
    _same_info(i1, i2)
    rng = np.random.default_rng(rng_seed)
    for k in range(n_steps):
        a = (scale * rng.standard_normal(env.action_space.shape)).astype(np.float32)
        o1, r1, te1, tr1, i1 = env.step(a)
        o2, r2, te2, tr2, i2 = ref.step(a)
        assert o1.dtype == np.float32 and np.array_equal(o1, o2), (k, np.flatnonzero(o1 != o2))
        assert r1 == r2 and te1 == te2 and tr1 == tr2, (k, r1, r2, te1, te2, tr1, tr2)
        _same_info(i1, i2)
        if te1 or tr1:
            return k + 1, i1["termination"]
    return n_steps, None


@pytest.mark.parametrize("kwargs, seed, n_steps, scale", [
    ({"decision_period": 1}, 0, 400, 0.0),                      # the loop-rate env, thesis gains
    ({"decision_period": 1}, 1, 300, 0.8),                      # moving gains every tick (clipped ones too)
    ({}, 3, 30, 0.5),                                           # 20 ms periods to the reference's end
    ({"decision_period": 7, "reference_dist": {"duration_s": 0.05}}, 5, 100, 0.4),  # a last short period
    ({"decision_period": "episode"}, 2, 2, 0.3),                # the bandit
])
def test_single_env_equals_reference(kwargs, seed, n_steps, scale):
    steps, why = _run_pair(PiezoStageEnv(**kwargs), seed, n_steps, scale)
    if kwargs.get("decision_period") != 1:
        assert why == "reference_end", (steps, why)   # the whole episode was compared


def test_stair_effects_and_divergence_equal_reference():
    # the stair, on a twin with the output-side effects (the kernel's effects variant)
    fx = TwinParams({"effects.drift_nm_per_s": 200.0, "effects.creep_per_decade": 0.01})
    env = PiezoStageEnv(params=fx, decision_period=13)
    assert env.sim.P[L.P_FX] == 1.0
    steps, why = _run_pair(env, 4, 1000, 0.3, options={"reference": "stair"})
    assert why == "reference_end"
    # a far too large integral gain: the loop diverges or saturates, and the safety end is the same
    env = PiezoStageEnv(action_gains=("ki",), gain_ranges={"ki": (0.02, 50.0)}, reference_dist={"stair_prob": 0})
    ref = ReferenceEnv(env)
    env.reset(seed=0)
    ref.reset(seed=0)
    for k in range(25):
        o1, r1, te1, tr1, i1 = env.step(np.array([1.0], np.float32))
        o2, r2, te2, tr2, i2 = ref.step(np.array([1.0], np.float32))
        assert np.array_equal(o1, o2) and r1 == r2 and te1 == te2 and tr1 == tr2
        _same_info(i1, i2)
        if te1:
            break
    assert te1 and i1["termination"] in ("diverged", "amplifier_saturation", "travel_limit")


def test_vector_env_equals_reference_with_autoreset():
    n = 4
    venv = PiezoStageVectorEnv(n, decision_period=50, reference_dist={"duration_s": 0.05})
    st = RefStages(venv.sim, venv.cfg, n)
    rngs = [seeding.np_random(20 + i)[0] for i in range(n)]
    obs, _ = venv.reset(seed=20)
    for i in range(n):
        st.start(i, rngs[i])
    assert np.array_equal(obs, st.first_obs(np.arange(n)))
    rng = np.random.default_rng(1)
    resets = 0
    for k in range(12):   # 5 periods per episode: two autoresets of every stage
        a = (0.6 * rng.standard_normal((n, 5))).astype(np.float32)
        o1, r1, te1, tr1, i1 = venv.step(a)
        o2, r2, te2, tr2, i2 = reference_vector_step(st, venv._margins, a)
        done = te2 | tr2
        for key in ("error_std_nm_a", "error_std_nm_b", "sync_std_nm", "effort_rms_v_u0", "amplifier_limit",
                    "diverged", "action_clipped", "robust_margin"):
            v1 = i1["final_info"][key][done] if done.any() else i1[key]
            v2 = i2[key][done] if done.any() else i2[key]
            assert np.array_equal(v1, v2, equal_nan=v1.dtype.kind == "f"), (k, key, v1, v2)
        assert np.array_equal(te1, te2) and np.array_equal(tr1, tr2)
        assert np.array_equal(r1, r2), (k, r1, r2)
        for i in range(n):
            if done[i]:
                assert np.array_equal(i1["final_obs"][i], o2[i])
                st.start(i, rngs[i])
                o2[i] = st.first_obs(np.array([i]))[0]
                resets += 1
        assert np.array_equal(o1, o2), k
    assert resets == 2 * n


def test_padded_periods_equal_reference():
    """Stages with different remaining ticks: the shorter ones are padded (held reference, no noise,
    unscored), the accumulators, ticks and states as the per-period copies gave them."""
    sim = Simulator()
    refs = [sine(60.0, 0.01, 1.0, 1.0, 0.0), sine(90.0, 0.0046, 0.8, 0.8, 0.0), sine(30.0, 0.02, 1.2, 1.2, 0.002)]
    new, old = StageBatch(sim, 3), RefStages(sim, PiezoStageEnv().cfg, 3)
    for s, r in enumerate(refs):
        new.start(s, r, 7 + s)
        old.kb.reset(s)
        old.refs[s], old.noise[s], old.pos[s], old.length[s] = r, sim.noise(r.n, 7 + s), 0, r.n
    g = np.repeat(PiezoStageEnv().cfg.base_vector()[None], 3, axis=0)
    old.gainvec[:] = g
    padded = 0
    while (old.length - old.pos).max() > 0:
        padded += int(((old.length - old.pos) < 17).sum())
        m1, adv1, _ = new.advance(g, 17)
        m2, adv2 = old._advance(17)
        assert np.array_equal(m1, m2) and np.array_equal(adv1, adv2)
        assert np.array_equal(new.pos, old.pos)
        for a, b in ((new.kb.fs, old.kb.fs), (new.kb.cs, old.kb.cs), (new.kb.stk, old.kb.stk)):
            assert np.array_equal(a, b)
    assert padded > 0


def test_nan_action_changes_nothing():
    env = PiezoStageEnv(decision_period=1)
    env.reset(seed=0)
    before = env._st.gainvec.copy(), env._st.I.copy()
    with pytest.raises(ValueError, match="NaN/inf at \\(2,\\) \\(gain beta_f1\\)"):
        env.step(np.array([0.0, 0.0, np.nan, 0.0, 0.0], np.float32))
    assert np.array_equal(env._st.gainvec, before[0]) and np.array_equal(env._st.I, before[1])
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, np.float32))


def test_scheduling_id_leaves_out_the_period_dicts_and_vectorises():
    import gymnasium as gym

    env = gym.make("piezo_env/PiezoStageScheduling-v0")
    _, info0 = env.reset(seed=0)
    assert "gains" in info0                                   # the starting gains, at reset
    keep = env.unwrapped.cfg.gains_to_action(env.unwrapped.cfg.base_gains).astype(np.float32)  # the thesis gains
    _, _, _, _, info = env.step(keep)
    assert "metrics" not in info and "gains" not in info
    assert info["tick"] == 1 and info["robust_margin"] == pytest.approx(info0["robust_margin"], rel=1e-5)
    full = PiezoStageEnv(decision_period=1, reference_dist={"duration_s": 0.1})
    full.reset(seed=0)
    _, _, _, _, info_full = full.step(keep)
    assert {k: v for k, v in info_full.items() if k not in ("metrics", "gains")} == info
    venv = gym.make_vec("piezo_env/PiezoStageScheduling-v0", num_envs=3, vectorization_mode="vector_entry_point")
    obs, vinfo = venv.reset(seed=0)
    assert obs.shape == (3, 26) and not vinfo["_tick"].flags.writeable


def test_packed_buffers_views_and_fresh_vector_info():
    """The step's persistent arrays are views of its packed buffers (step_kernel.pack); a strided
    float64 action gives the same step as its contiguous copy without compiling another variant;
    the vector env's per-step arrays stay as they were when a later step runs."""
    from piezo_env.envs import step_kernel as K

    a = [np.arange(6.0).reshape(2, 3), np.arange(24.0).reshape(2, 3, 4), np.arange(5.0)]
    buf, views, lay = K.pack(a, np.float64)
    assert buf.size == 35 and lay.tolist() == [[0, 2, 3, 1], [6, 2, 3, 4], [30, 5, 1, 1]]
    for x, v in zip(a, views):
        assert np.array_equal(x, v) and np.shares_memory(v, buf) and v.flags.c_contiguous
    env = PiezoStageEnv(decision_period=1)
    st = env._st
    assert np.shares_memory(st.I, st.IB) and np.shares_memory(st.batch.kb.fs, st.FB)
    assert np.shares_memory(st.batch.NZ, st.batch.EB)
    twin = PiezoStageEnv(decision_period=1)
    env.reset(seed=3)
    twin.reset(seed=3)
    wide = np.zeros((5, 2))
    wide[:, 0] = [0.3, -0.2, 0.1, 0.5, -0.4]
    o2, r2, *_ = twin.step(np.ascontiguousarray(wide[:, 0]))
    n_sig = len(K.env_step.signatures)
    o1, r1, *_ = env.step(wide[:, 0])                                 # strided float64
    assert np.array_equal(o1, o2) and r1 == r2 and len(K.env_step.signatures) == n_sig
    venv = PiezoStageVectorEnv(3, decision_period=1)
    venv.reset(seed=0)
    act = np.zeros((3, 5), np.float32)
    _, rew, term, trunc, info = venv.step(act)
    kept = {k: v.copy() for k, v in info.items()}
    kept_rew, kept_term = rew.copy(), term.copy()
    for _ in range(3):
        venv.step(act + 0.5)
    for k, v in info.items():
        assert np.array_equal(v, kept[k], equal_nan=v.dtype.kind == "f"), k
    assert np.array_equal(rew, kept_rew) and np.array_equal(term, kept_term)
    assert info["tick"].tolist() == [1, 1, 1] and not info["_tick"].flags.writeable
