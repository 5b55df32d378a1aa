"""The Gymnasium envs (piezo_env/envs) and the thesis policy through them (issue 4 §1, §2)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import piezo_env
from baselines.policy import ThesisPolicy, observed_frequency, thesis_gains_at
from baselines.reproduce import reproduce
from baselines.thesis import REFERENCES, thesis_gains
from piezo_env import Simulator, references
from piezo_env.envs import VARIANTS
from piezo_env.envs.core import GAIN_SPECS
from piezo_env.envs.episode import StageBatch
from piezo_env.envs.piezo_stage import PiezoStageEnv, PiezoStageVectorEnv
from piezo_env import layout as L


def test_registered_on_import():
    for env_id in VARIANTS:
        assert env_id in gym.envs.registry
    env = gym.make("piezo_env/PiezoStage-v0")
    assert env.spec.max_episode_steps == 25
    assert isinstance(env.unwrapped, PiezoStageEnv)
    env.close()
    env.close()  # safe twice


@pytest.mark.parametrize("env_id", list(VARIANTS))
def test_gymnasium_check_env(env_id):
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, disable_env_checker=True).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any checker warning fails the test
        check_env(env, skip_render_check=True)


def test_gymnasium_check_env_with_render():
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(gym.make("piezo_env/PiezoStage-v0", render_mode="rgb_array", disable_env_checker=True).unwrapped)


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(PiezoStageEnv(), warn=True)
        check_env(PiezoStageEnv(decision_period="episode"), warn=True)


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append(obs)
        out.append(np.float32(r))
        if te or tr:
            break
    return np.concatenate([np.ravel(x) for x in out]), info


def test_seed_reproduces_episode():
    env = gym.make("piezo_env/PiezoStage-v0")
    acts = [np.full(5, 0.3 * np.sin(i), np.float32) for i in range(10)]
    a, ia = _rollout(env, 123, acts)
    b, ib = _rollout(env, 123, acts)
    c, _ = _rollout(env, 124, acts)
    assert np.array_equal(a, b)
    assert ia["noise_seed"] == ib["noise_seed"]
    assert not np.array_equal(a, c)


def test_chunks_equal_one_whole_run():
    """A run advanced in 7-tick chunks records the same signals as Simulator.run (bit for bit)."""
    sim = Simulator()
    ref = references.sine(60.0, 0.05, warmup_s=0.01)
    g = thesis_gains("sine60")
    whole = sim.run(ref, g, seed=5, record=True)
    b = StageBatch(sim, 1)
    b.start(0, ref, 5)
    sig = []
    while b.remaining()[0] > 0:
        _, _, s = b.advance(g.vector()[None], 7, record=True)
        sig.append(s[0, : min(7, s.shape[1])])
    rec = np.concatenate(sig)[: ref.n]
    for i, name in enumerate(L.SIGNALS):
        assert np.array_equal(rec[:, i], whole.signals[name]), name


def test_thesis_policy_equals_reproduce():
    """ThesisPolicy through the bandit env gives reproduce()'s lin_sync error std (seed 0, 1 s)."""
    rep = reproduce(seeds=(0,), duration_s=1.0)
    by = {(r["config"], r["reference"]): r for r in rep["results"]}
    env = gym.make("piezo_env/PiezoStageBandit-v0")
    pol = ThesisPolicy(env)
    for ref in REFERENCES:
        obs, _ = env.reset(options={"reference": ref, "duration_s": 1.0, "noise_seed": 0})
        obs, r, te, tr, info = env.step(pol(obs))
        assert te and not tr and info["termination"] == "reference_end"
        assert info["gains"]["k_a0"] == pytest.approx(thesis_gains(ref).k_a0, rel=1e-12)
        for p in "ab":
            want = by[("lin_sync", ref)]["error_std_nm"][p]
            assert info["metrics"]["error_std_nm"][p] == pytest.approx(want, rel=1e-6), (ref, p)
        assert info["metrics"]["sync_std_nm"] == pytest.approx(by[("lin_sync", ref)]["sync_std_nm"], rel=1e-6)


def test_episode_metrics_of_20ms_steps_equal_whole_run():
    """Constant thesis gains every 20 ms: the merged episode metrics equal one whole run."""
    env = gym.make("piezo_env/PiezoStage-v0", max_episode_steps=-1)
    pol = ThesisPolicy(env)
    obs, _ = env.reset(options={"reference": "sine30", "duration_s": 1.0, "noise_seed": 0})
    steps = 0
    while True:
        obs, r, te, tr, info = env.step(pol(obs))
        steps += 1
        if te or tr:
            break
    assert steps == 50
    whole = Simulator().run(references.by_name("sine30", 1.0), thesis_gains("sine30"), seed=0, record=False).metrics
    em = info["episode_metrics"]
    for p in "ab":
        assert em["error_std_nm"][p] == pytest.approx(whole["error_std_nm"][p], rel=1e-9)
        assert em["error_range_nm"][p] == whole["error_range_nm"][p]
    assert em["scored_ticks"] == whole["scored_ticks"]


def test_policy_frequency_and_rows():
    env = PiezoStageEnv()
    for f in (10.0, 30.0, 47.0, 200.0):
        obs, _ = env.reset(options={"frequency_hz": f})
        assert observed_frequency(obs) == pytest.approx(f, rel=1e-5)
    obs, _ = env.reset(options={"reference": "stair"})
    assert observed_frequency(obs) == 0.0
    assert thesis_gains_at(0.0).k_a0 == 13.6 and thesis_gains_at(45.0).k_a0 == 8.5  # log-nearest: 45 → 60 Hz
    assert thesis_gains_at(40.0).k_a0 == 13.6
    mid = thesis_gains_at(np.sqrt(30 * 60), mode="interpolate")
    assert mid.k_a0 == pytest.approx((13.6 + 8.5) / 2)


def test_action_mapping_and_ranges_contain_thesis():
    env = PiezoStageEnv(action_gains=("k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki", "kp", "ki"))
    cfg = env.cfg
    for ref in REFERENCES:
        g = thesis_gains(ref)
        a = cfg.gains_to_action(g)
        assert np.all(np.abs(a) <= 1)
        back = cfg.action_to_values(a)
        assert np.allclose(back, g.vector()[cfg.idx], rtol=1e-12)
    # the documented linear map: −1 → lo, +1 → hi
    assert np.allclose(cfg.action_to_values(-np.ones(7)), [GAIN_SPECS[n][1][0] for n in cfg.action_gains])
    assert np.allclose(cfg.action_to_values(np.ones(7)), [GAIN_SPECS[n][1][1] for n in cfg.action_gains])


def test_bad_actions():
    env = PiezoStageEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0, 0, np.nan, 0, 0], np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    _, _, _, _, info = env.step(np.array([2.0, -3.0, 0.5, 0.0, 1.0]))
    assert info["action_clipped"] == 2
    # clipped to the box edges (the one box of control.gains: K_A in 2-100)
    assert info["gains"]["k_a0"] == pytest.approx(100.0) and info["gains"]["k_a1"] == pytest.approx(2.0)
    _, _, _, _, info = env.step(np.zeros(5))
    assert info["action_clipped"] == 0


def test_bad_config():
    with pytest.raises(ValueError, match="unknown"):
        PiezoStageEnv(action_gains=("k_a0", "foo"))
    with pytest.raises(ValueError, match="filter pole"):
        PiezoStageEnv(gain_ranges={"beta_f1": (0.5, 1.2)})
    with pytest.raises(ValueError, match="reference_dist"):
        PiezoStageEnv(reference_dist={"freq": (1, 2)})
    with pytest.raises(ValueError, match="decision_period"):
        PiezoStageEnv(decision_period=0)
    with pytest.raises(ValueError, match="backend = 'flux'"):
        PiezoStageEnv(backend="flux")
    with pytest.raises(NotImplementedError, match="vector env"):
        PiezoStageVectorEnv(4, backend="emulator")
    env = PiezoStageEnv()
    with pytest.raises(ValueError, match="unknown key"):
        env.reset(options={"refrence": "sine30"})


def test_freeze_and_add_gains():
    env = PiezoStageEnv(action_gains=("kp", "ki"), decision_period="episode")
    assert env.action_space.shape == (2,)
    obs, info = env.reset(seed=1)
    assert env.observation_space.shape == (21 + 2,)
    _, _, _, _, info = env.step(np.array([-1.0, 1.0]))
    assert info["gains"]["kp"] == pytest.approx(0.4) and info["gains"]["ki"] == pytest.approx(0.35)  # box edges
    assert info["gains"]["k_a0"] == 13.6  # frozen at base_gains


def test_safety_termination_on_divergence():
    """A far too large integral gain makes the loop unstable: terminated, with the penalty."""
    env = PiezoStageEnv(action_gains=("ki",), gain_ranges={"ki": (0.02, 50.0)}, reference_dist={"stair_prob": 0})
    env.reset(seed=0)
    for _ in range(25):
        obs, r, te, tr, info = env.step(np.array([1.0]))
        if te or tr:
            break
    assert te and not tr
    assert info["termination"] in ("diverged", "amplifier_saturation", "travel_limit"), info["termination"]
    assert r <= -env.cfg.safety_penalty
    assert env.observation_space.contains(obs)


def test_reference_distribution():
    env = PiezoStageEnv(reference_dist={"stair_prob": 0.3})
    fs, stairs = [], 0
    for s in range(200):
        _, info = env.reset(seed=s)
        if info["frequency_hz"] == 0:
            stairs += 1
        else:
            fs.append(info["frequency_hz"])
    fs = np.log(fs)
    assert 30 < stairs < 90
    assert fs.min() >= np.log(10) and fs.max() <= np.log(200)
    # log-uniform: the median near the geometric mean of 10 and 200 Hz (44.7 Hz)
    assert abs(np.median(fs) - np.log(np.sqrt(2000))) < 0.4


def test_vector_env_matches_single():
    venv = gym.make_vec("piezo_env/PiezoStage-v0", num_envs=3)
    assert isinstance(venv.unwrapped, PiezoStageVectorEnv)
    single = gym.make("piezo_env/PiezoStage-v0")
    acts = [np.full((3, 5), 0.1 * i, np.float32) for i in range(30)]
    obs_v, _ = venv.reset(seed=10)
    traj = [[obs_v[i]] for i in range(3)]
    ended = np.zeros(3, bool)
    for a in acts:
        obs_v, r, te, tr, info = venv.step(a)
        for i in range(3):
            if not ended[i]:
                traj[i].append(info["final_obs"][i] if (te[i] or tr[i]) else obs_v[i])
                traj[i].append(np.array([r[i]], np.float32))
        ended |= te | tr
    assert ended.all()  # 25-step episodes
    for i in range(3):
        obs, _ = single.reset(seed=10 + i)
        ref = [obs]
        for a in acts:
            obs, r, te, tr, _ = single.step(a[i])
            ref += [obs, np.array([r], np.float32)]
            if te or tr:
                break
        assert np.array_equal(np.concatenate([np.ravel(x) for x in traj[i]]),
                              np.concatenate([np.ravel(x) for x in ref])), i


def test_render_rgb_array():
    env = gym.make("piezo_env/PiezoStage-v0", render_mode="rgb_array")
    env.reset(seed=0)
    for _ in range(3):
        env.step(np.zeros(5, np.float32))
    img = env.render()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert img.std() > 0  # something was drawn
    env.close()


def test_import_stays_light():
    import subprocess
    import sys

    code = "import sys, piezo_env; print(any(m in sys.modules for m in ('torch', 'matplotlib', 'stable_baselines3', 'optuna')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"


def test_env_runs_unchanged_on_the_emulator_backend():
    """Issue 5 §5: the same env on the twin in another process at 5 kHz over a socket. In the
    emulator's deterministic clock mode ("wait") the episode equals the kernel's to 1e-9; an
    unstable proposal ends the episode safely (terminated) instead of reaching the actuator."""
    opts = {"reference": "sine60", "duration_s": 0.3, "noise_seed": 0}
    sim_env = PiezoStageEnv(decision_period=250)
    hw_env = PiezoStageEnv(decision_period=250, backend="emulator",
                           backend_options={"mode": "wait", "n_ticks": 1500})  # noise drawn as Simulator.run draws it
    try:
        a = ThesisPolicy(sim_env)
        results = []
        for env in (sim_env, hw_env):
            obs, _ = env.reset(seed=1, options=opts)
            done, info = False, {}
            while not done:
                obs, r, term, trunc, info = env.step(a(obs))
                done = term or trunc
            results.append(info["episode_metrics"])
        for p in "ab":
            assert results[1]["error_std_nm"][p] == pytest.approx(results[0]["error_std_nm"][p], rel=1e-9)
        hw_env.reset(seed=2, options=opts)
        bad = np.ones(hw_env.action_space.shape, np.float32)            # every gain at its upper limit
        _, _, term, _, info = hw_env.step(bad)
        assert term and info["termination"]
    finally:
        hw_env.close()
        hw_env.close()          # safe twice
        sim_env.close()


def _small_gain_margin(gains: dict) -> float:
    from piezo_env.control.gains import Gains
    from piezo_env.stability import small_gain

    return small_gain(Gains.from_dict(gains), with_margins=False)["max_relative_uncertainty"]


def test_info_robust_margin_is_the_small_gain_margin_of_the_gains_in_force():
    env = PiezoStageEnv(action_gains=("sync_kp", "sync_ki", "kp", "ki"), gain_ranges={"kp": (0.2, 6.0)})
    _, info = env.reset(seed=0, options={"reference": "sine30", "duration_s": 0.2})
    m0 = info["robust_margin"]
    assert m0 == pytest.approx(_small_gain_margin(info["gains"]), rel=1e-12) and m0 > 0
    _, _, _, _, info = env.step(np.array([0.9, 0.9, -0.5, -0.5], np.float32))
    m1 = info["robust_margin"]
    assert m1 == pytest.approx(_small_gain_margin(info["gains"]), rel=1e-12)
    assert m1 != pytest.approx(m0, rel=1e-3)  # the step's gains, not the starting ones
    # a nominally unstable loop (Kp = 6 V/µm) has no margin
    _, _, _, _, info = env.step(np.array([0.0, 0.0, 1.0, 1.0], np.float32))
    assert info["gains"]["kp"] == pytest.approx(6.0) and info["robust_margin"] == 0.0
    assert "robust_margin" not in PiezoStageEnv(robust_margin=False).reset(seed=0)[1]


def test_vector_info_has_masks_and_reset_gives_the_step_keys():
    n = 3
    venv = gym.make_vec("piezo_env/PiezoStage-v0", num_envs=n, vectorization_mode="vector_entry_point",
                        max_episode_steps=2)
    single = gym.make("piezo_env/PiezoStage-v0")
    _, rinfo = venv.reset(seed=4)
    _, sinfo = single.reset(seed=4 + 1)
    assert rinfo["robust_margin"][1] == pytest.approx(sinfo["robust_margin"], rel=1e-12)
    assert rinfo["frequency_hz"][1] == sinfo["frequency_hz"] and rinfo["reference"][1] == sinfo["reference"]
    assert np.isnan(rinfo["error_std_nm_a"]).all() and (rinfo["termination"] == "").all()
    a = np.linspace(-0.8, 0.8, 5 * n).reshape(n, 5).astype(np.float32)
    _, _, _, _, info = venv.step(a)
    _, _, _, _, s_info = single.step(a[1])
    assert set(info) == set(rinfo)                     # no episode ended yet: the same keys
    for k in (k for k in info if not k.startswith("_")):
        assert info[f"_{k}"].dtype == bool and info[f"_{k}"].shape == (n,) and info[f"_{k}"].all(), k
        assert len(info[k]) == n, k
    assert info["robust_margin"][1] == pytest.approx(s_info["robust_margin"], rel=1e-12)
    assert info["tick"][1] == s_info["tick"] == 100 and info["noise_seed"][1] == s_info["noise_seed"]
    assert info["robust_margin"][0] != pytest.approx(info["robust_margin"][2], rel=1e-3)  # per stage
    _, _, te, tr, info = venv.step(a)                  # the 2-step limit: every stage ends
    assert (tr & ~te).all()
    fin = info["final_info"]
    assert info["_final_info"].all() and all(fin[f"_{k}"].all() for k in fin if not k.startswith("_"))
    assert (info["tick"] == 0).all() and (fin["tick"] == 200).all()   # reset entries vs the ended episode's
    venv.close()
    single.close()
