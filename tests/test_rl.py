"""RL training (tuners/rl.py, ``piezo-lab train``): short runs only (issue 4 §5)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from baselines.policy import ThesisPolicy  # noqa: E402
from piezo_env.envs.core import GAIN_SPECS  # noqa: E402
from tuners.gaintable import GainTable  # noqa: E402
from tuners.rl import (DEFAULT_ACTION_GAINS, OUTER_RANGES, RLError, default_env_kwargs, evaluate_gains,  # noqa: E402
                       export_table, make_env, model_predictor, policy_gains, save_weights, train)

PPO_KW = {"n_steps": 64, "batch_size": 32, "n_epochs": 2}
BPS = (30.0, 100.0)


#: an untrained policy acts near its box's centre; the one gain box's centre (K_A 51, Di 0.2 V/µm
#: per tick) is nominally unstable, so these 128-step runs search a box around Table 7-1
SMALL_BOX = {"gain_ranges": {"k_a0": (2.0, 40.0), "k_a1": (2.0, 40.0), "sync_ki": (0.0, 0.12)}}


@pytest.fixture(scope="module")
def ppo_runs():
    a = train("ppo", 128, seed=3, n_envs=2, algo_kwargs=PPO_KW, env_kwargs=SMALL_BOX)
    b = train("ppo", 128, seed=3, n_envs=2, algo_kwargs=PPO_KW, env_kwargs=SMALL_BOX)
    return a, b


def test_training_runs_and_table_loads(ppo_runs, tmp_path):
    res, _ = ppo_runs
    assert res.timesteps == 128 and res.wall_s > 0
    table = export_table(model_predictor(res.model), BPS, env_kwargs=SMALL_BOX, provenance={"seed": 3})
    path = table.save(tmp_path / "rl.json")
    back = GainTable.load(path)
    assert back == table
    assert back.provenance["tuner"] == "rl" and back.provenance["seed"] == 3
    for g in back.gains:
        for name in DEFAULT_ACTION_GAINS:
            lo, hi = GAIN_SPECS[name][1]
            assert lo <= getattr(g, name) <= hi, name
        assert g.kp == 0.9 and g.ki == 0.215  # not in the action: the env's base gains


def test_same_seed_same_table(ppo_runs):
    a, b = ppo_runs
    ta = export_table(model_predictor(a.model), BPS, env_kwargs=SMALL_BOX)
    tb = export_table(model_predictor(b.model), BPS, env_kwargs=SMALL_BOX)
    assert ta.to_dict()["gains"] == tb.to_dict()["gains"]
    c = train("ppo", 128, seed=4, n_envs=2, algo_kwargs=PPO_KW, env_kwargs=SMALL_BOX)
    tc = export_table(model_predictor(c.model), BPS, env_kwargs=SMALL_BOX)
    assert tc.to_dict()["gains"] != ta.to_dict()["gains"]


def test_weights_are_a_plain_state_dict(ppo_runs, tmp_path):
    res, _ = ppo_runs
    p = save_weights(res.model, tmp_path / "policy.pt")
    sd = torch.load(p, weights_only=True)  # plain tensors: loads without unpickling classes
    ref = res.model.policy.state_dict()
    assert set(sd) == set(ref)
    assert all(torch.equal(sd[k], ref[k]) for k in ref)


def test_policy_gains_of_thesis_policy_are_table_7_1():
    """The export path on an independent policy: ThesisPolicy gives the Table 7-1 rows back."""
    env = make_env()
    pol = ThesisPolicy(env)
    for f, ka0 in ((30.0, 13.6), (60.0, 8.5), (100.0, 6.1)):
        g = policy_gains(pol, f)
        assert g.k_a0 == pytest.approx(ka0, rel=1e-12)
    # the 20 ms env: the median gains of the second half of an episode
    env20 = make_env("piezo_env/PiezoStage-v0")
    g = policy_gains(ThesisPolicy(env20), 60.0, "piezo_env/PiezoStage-v0")
    assert g.beta_f1 == pytest.approx(0.9518, rel=1e-12)


def test_evaluate_gains_matches_simulator():
    from piezo_env import Simulator, references
    from baselines.policy import thesis_gains_at

    ev = evaluate_gains(thesis_gains_at, [60.0], seeds=(0,), duration_s=0.3)
    m = Simulator().run(references.sine(60.0, 0.3), thesis_gains_at(60.0), seed=0, record=False).metrics
    assert ev[60.0]["error_std_nm"]["b"] == pytest.approx(m["error_std_nm"]["b"], rel=1e-12)


def test_bad_settings():
    with pytest.raises(RLError, match="reward_scale"):
        train("sac", 10, reward_scale=float("nan"))
    with pytest.raises(RLError, match="algo"):
        train("dqn", 10)
    with pytest.raises(RLError, match="timesteps"):
        train("ppo", 0)
    with pytest.raises(RLError, match="vec"):
        train("ppo", 10, vec="threads")


def test_cli_train(tmp_path, capsys):
    from piezo_env.cli import main

    out, w = tmp_path / "t.json", tmp_path / "p.pt"
    rc = main(["train", "--algo", "ppo", "--timesteps", "64", "--seed", "1", "--breakpoints", "30,100",
               "--out", str(out), "--weights", str(w), "--no-eval", "--quiet"])
    assert rc == 0
    t = GainTable.load(out)
    assert t.breakpoints_hz == [30.0, 100.0] and t.provenance["tuner"] == "rl-ppo"
    assert w.exists()
    with pytest.raises(SystemExit):
        main(["train", "--timesteps", "0"])
    assert "must be >= 1" in capsys.readouterr().err


def test_native_vec_env_equals_dummy():
    """The batched vector env behind SB3's VecEnv API steps exactly like DummyVecEnv of single envs."""
    from tuners.rl import make_vec_env

    env_id = "piezo_env/PiezoStage-v0"
    d = make_vec_env(env_id, 3, seed=5, vec="dummy")
    n = make_vec_env(env_id, 3, seed=5, vec="native")
    rng = np.random.default_rng(0)
    assert np.array_equal(d.reset(), n.reset())
    for _ in range(30):  # crosses the 25-step episode end (autoreset)
        a = rng.uniform(-1, 1, (3, 5)).astype(np.float32)
        od, rd, dd, infd = d.step(a)
        on, rn, dn, infn = n.step(a)
        assert np.array_equal(od, on) and np.allclose(rd, rn, rtol=1e-6) and np.array_equal(dd, dn)
        for i in np.flatnonzero(dd):
            assert np.array_equal(infd[i]["terminal_observation"], infn[i]["terminal_observation"])
            assert infd[i]["TimeLimit.truncated"] == infn[i]["TimeLimit.truncated"]
            assert infd[i]["episode"]["r"] == pytest.approx(infn[i]["episode"]["r"], rel=1e-5)
    d.close()
    n.close()


def test_sac_runs_and_exports(tmp_path):
    res = train("sac", 64, seed=0, n_envs=1, algo_kwargs={"learning_starts": 16, "batch_size": 16})
    t = export_table(model_predictor(res.model), (60.0,))
    assert GainTable.load(t.save(tmp_path / "sac.json")).breakpoints_hz == [60.0]


SAC_KW = {"learning_starts": 16, "batch_size": 16}


def test_sac_same_seed_same_table_and_settings_recorded():
    """``piezo-lab train --seed s`` must reproduce a table: SAC with the train defaults (8 native envs,
    the outer gains in the action), same seed -> same gains; another seed -> other gains."""
    ek = default_env_kwargs()
    runs = [train("sac", 96, seed=s, env_kwargs=ek, algo_kwargs=SAC_KW) for s in (7, 7, 8)]
    # policy_gains, not export_table: a barely trained policy may pick nominally unstable gains
    rows = [policy_gains(model_predictor(r.model), 30.0, env_kwargs=ek).as_dict() for r in runs]
    assert rows[0] == rows[1] and rows[0] != rows[2]
    r = runs[0]
    assert r.n_envs == 8 and r.vec == "native"
    assert r.algo_kwargs["gamma"] == 0.0 and r.algo_kwargs["learning_rate"] == 1e-3
    # the outer gains are the agent's: they leave the thesis's 0.9 / 0.215 / 0.8 and stay in their box
    g = policy_gains(model_predictor(r.model), 30.0, env_kwargs=ek)
    for name, (lo, hi) in OUTER_RANGES.items():
        assert lo <= getattr(g, name) <= hi
    assert (g.kp, g.ki, g.beta_f) != (0.9, 0.215, 0.8)


def test_outer_ranges_are_the_bo_box():
    """The RL searches the outer gains in the BO's box (tuners/bo.py OUTER_SPACE), so their tables compare."""
    from tuners.bo import OUTER_SPACE

    assert set(OUTER_RANGES) == set(OUTER_SPACE)
    for k, (lo, hi) in OUTER_RANGES.items():
        assert (lo, hi) == OUTER_SPACE[k][:2]
    assert DEFAULT_ACTION_GAINS[:5] == ("k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki")


def test_reward_scale_reaches_the_learner_only():
    """reward_scale multiplies what SAC stores; the logged (Monitor) episode rewards stay unscaled.
    Bandit episodes are one step, so the replay buffer's rewards are the episode rewards x scale."""
    res = train("sac", 32, seed=2, n_envs=2, reward_scale=10.0, algo_kwargs={"learning_starts": 64})
    buf = np.sort(res.model.replay_buffer.rewards[:16].ravel())
    eps = np.sort([e["r"] for e in res.model.ep_info_buffer])
    assert len(eps) == 32
    assert np.allclose(buf, 10.0 * eps, rtol=1e-5)
    # unscaled: -(1.75 log10(1 + std/nm) + ...) ~ -1..-7, -10 more on a safety end; scaled would be < -10
    assert np.all(eps < 0) and np.median(eps) > -8


def test_cli_rejects_sac_options_for_ppo_and_bad_gains():
    from piezo_env.cli import main

    assert main(["train", "--algo", "ppo", "--timesteps", "8", "--gradient-steps", "2", "--no-eval", "--quiet"]) == 2
    assert main(["train", "--timesteps", "8", "--action-gains", "k_a0,kq", "--no-eval", "--quiet"]) == 2


def test_shipped_rl_table_reproduces_its_documented_errors():
    """tuners/data/rl_sac_table.json (docs/RL.md: the command, seed 0, 180000 steps) loads with its
    stability check and gives the error std docs/RL.md reports at 30 and 100 Hz (1 s, seeds 0-2)."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tuners" / "data" / "rl_sac_table.json"
    t = GainTable.load(path)
    p = t.provenance
    assert p["tuner"] == "rl-sac" and p["seed"] == 0 and p["timesteps"] == 180000 and p["dropped_unstable_hz"] == []
    assert p["command"].startswith("piezo-lab train --algo sac --timesteps 180000 --seed 0")
    assert t.breakpoints_hz == [10.0, 20.0, 30.0, 50.0, 70.0, 100.0, 150.0, 200.0]
    ev = evaluate_gains(t.gains_at, [30.0, 100.0])
    assert ev[30.0]["error_std_nm"]["a"] == pytest.approx(2.84, abs=0.006)
    assert ev[30.0]["error_std_nm"]["b"] == pytest.approx(3.10, abs=0.006)
    assert ev[100.0]["error_std_nm"]["a"] == pytest.approx(8.24, abs=0.006)
    assert ev[100.0]["error_std_nm"]["b"] == pytest.approx(8.09, abs=0.006)


# ---- robust-margin penalty, residual prior, export projection (docs/RL.md "constrained RL") ----

def test_action_map_prior_and_penalty():
    """prior='thesis': a zero policy action gives the Table 7-1 gains (PCHIP in ln f) at the observed
    frequency; the penalty is 0 for the thesis's margin 0.236 and positive for a low-margin Ki."""
    from tuners.gaintable import GainTable
    from tuners.rl import ActionMap, env_config

    ek = default_env_kwargs()
    ek["gain_ranges"].update({"sync_ki": [0.0, 0.4], "k_a0": [2.0, 100.0], "k_a1": [2.0, 100.0]})
    cfg = env_config("piezo_env/PiezoStageBandit-v0", ek)
    amap = ActionMap(cfg, prior="thesis", min_margin=0.2, margin_penalty=5.0)
    thesis = GainTable.from_thesis()
    env = make_env(env_kwargs=ek)
    for f in (30.0, 45.0, 100.0):
        obs, _ = env.reset(options={"frequency_hz": f})
        a = amap.env_action(obs[None], np.zeros((1, len(cfg.action_gains))))
        vals = cfg.action_to_values(a[0])
        want = thesis.gains_at(f).vector()[cfg.idx]
        assert np.allclose(vals, want, rtol=1e-6), f   # float32 observation of f
        assert amap.penalty(a)[0] == 0.0
    env.close()
    # Ki at the top of the box: margin ~0.1 -> penalised
    a = amap.env_action(obs[None], np.zeros((1, len(cfg.action_gains))))
    a[0, cfg.action_gains.index("ki")] = 1.0
    assert amap.margins(a)[0] < 0.2 and amap.penalty(a)[0] > 0.5
    with pytest.raises(RLError, match="prior"):
        ActionMap(cfg, prior="bo")


def test_export_projects_low_margin_rows():
    """export_table(min_margin=0.2) moves a row with a low margin toward the thesis gains until the exact
    margin is >= 0.2; without min_margin the row ships as the policy gave it."""
    from piezo_env.control.gains import Gains

    ek = default_env_kwargs()
    env = make_env(env_kwargs=ek)
    cfg = env.unwrapped.cfg
    env.close()
    bad = Gains(kp=0.9, ki=0.345, beta_f=0.716, sync_kp=0.19, sync_ki=0.111)  # the old RL table, 60 Hz: margin ~0.05
    act = cfg.gains_to_action(bad)
    t0 = export_table(lambda obs: act, (60.0,), env_kwargs=ek)
    assert t0.margins[0] < 0.2
    t = export_table(lambda obs: act, (60.0,), env_kwargs=ek, min_margin=0.2, projection="thesis")
    assert 0.2 <= t.margins[0] < 0.21
    pr = t.provenance["projected"]["60"]
    assert pr["method"] == "thesis" and t.provenance["projection"] == "thesis"
    assert 0 < pr["t"] < 1 and pr["margin_before"] == pytest.approx(t0.margins[0], abs=1e-5)
    assert t.gains[0].k_a0 == pytest.approx(bad.k_a0)  # K_A does not enter the margin: kept
    tn = export_table(lambda obs: act, (60.0,), env_kwargs=ek, min_margin=0.2)     # default: nearest
    pn = tn.provenance["projected"]["60"]
    assert pn["method"] == "nearest" and 0 < pn["distance"] < 2 and 0.2 <= tn.margins[0] < 0.21
    with pytest.raises(RLError, match="projection"):
        export_table(lambda obs: act, (60.0,), env_kwargs=ek, min_margin=0.2, projection="closest")


def test_cli_train_constrained_residual(tmp_path):
    """``piezo-lab train --prior thesis --residual-map stretch --min-margin 0.2``: every exported row has an
    exact margin >= 0.2 (projected if the barely trained policy asked for less), the settings are in the
    provenance, and the stair row (--stair-hz) comes first."""
    from piezo_env.cli import main
    from tuners.gaintable import compute_margins

    out = tmp_path / "c.json"
    rc = main(["train", "--timesteps", "64", "--learning-starts", "16", "--batch-size", "16", "--seed", "2",
               "--prior", "thesis", "--residual-map", "stretch", "--min-margin", "0.2", "--gain-range", "sync_ki=0:0.4",
               "--target-entropy", "-24", "--stair-hz", "1", "--breakpoints", "30,100", "--out", str(out),
               "--no-eval", "--quiet"])
    assert rc == 0
    t = GainTable.load(out)
    assert t.breakpoints_hz == [1.0, 30.0, 100.0]
    assert min(t.margins) >= 0.2
    assert min(compute_margins(t.gains)[0]) >= 0.2
    p = t.provenance
    assert p["action_map"]["prior"] == "thesis" and p["action_map"]["residual_map"] == "stretch"
    assert p["min_margin"] == 0.2 and p["env_kwargs"]["gain_ranges"]["sync_ki"] == [0.0, 0.4]
    assert p["algo_kwargs"]["target_entropy"] == -24.0
    assert main(["train", "--timesteps", "8", "--gain-range", "kq=0:1", "--no-eval", "--quiet"]) == 2


def _bo_box_env_config(ki_range=(0.05, 0.7)):
    from tuners.rl import env_config

    ek = default_env_kwargs()
    ek["gain_ranges"].update({"sync_ki": [0.0, 0.4], "k_a0": [2.0, 100.0], "k_a1": [2.0, 100.0], "ki": list(ki_range)})
    return env_config("piezo_env/PiezoStageBandit-v0", ek), ek


def test_ki_gamma_coordinate_and_squash():
    """ki_gamma=(lo, hi): the policy's Ki slot is γ = Ki·β_f/(1 − β_f), so the env gets Ki = γ(1 − β_f)/β_f
    (checked by hand for a few actions); with the thesis prior a zero action is still Table 7-1 (γ = 0.86);
    squash: the learner acts in Box(−3, 3) and tanh maps it; a too-narrow ki range is refused by name."""
    from tuners.rl import ActionMap

    cfg, ek = _bo_box_env_config()
    amap = ActionMap(cfg, ki_gamma=(0.75, 0.95))
    ki_j, bf_j = cfg.action_gains.index("ki"), cfg.action_gains.index("beta_f")
    rng = np.random.default_rng(4)
    p = rng.uniform(-1, 1, (5, len(cfg.action_gains)))
    v = cfg.action_to_values(amap.env_action(None, p))
    bf = 0.6 + (p[:, bf_j] + 1) / 2 * 0.3                 # beta_f in [0.6, 0.9]
    gam = 0.75 + (p[:, ki_j] + 1) / 2 * 0.2
    assert np.allclose(v[:, bf_j], bf) and np.allclose(v[:, ki_j], gam * (1 - bf) / bf)
    others = [j for j in range(len(cfg.action_gains)) if j != ki_j]
    assert np.allclose(amap.env_action(None, p)[:, others], p[:, others])
    assert np.allclose(amap.values_to_policy(v), p)        # the inverse map
    # thesis prior in the gamma coordinate: zero action -> the thesis's gains
    th = ActionMap(cfg, prior="thesis", residual_map="stretch", ki_gamma=(0.75, 0.95), squash=True)
    env = make_env(env_kwargs=ek)
    obs, _ = env.reset(options={"frequency_hz": 30.0})
    env.close()
    g = cfg.action_to_values(th.env_action(obs[None], np.zeros((1, len(cfg.action_gains))))[0])
    want = GainTable.from_thesis().gains_at(30.0).vector()[cfg.idx]
    assert np.allclose(g, want, rtol=1e-6)
    assert want[ki_j] * want[bf_j] / (1 - want[bf_j]) == pytest.approx(0.86)
    # squash: the learner's box and tanh
    box = th.learner_action_space(env.action_space)
    assert box.low.min() == -3.0 and box.high.max() == 3.0
    big = th.env_action(obs[None], np.full((1, len(cfg.action_gains)), 3.0))
    assert np.all(big <= 1.0) and np.all(big[0, others] > 0.99)    # Ki: from γ = 0.95 at β_f = 0.9
    assert cfg.action_to_values(big[0])[ki_j] == pytest.approx(0.95 * (1 - 0.9) / 0.9, rel=0.02)
    assert th.settings()["ki_gamma"] == [0.75, 0.95] and th.settings()["squash"] is True
    narrow, _ = _bo_box_env_config((0.15, 0.35))
    with pytest.raises(RLError, match="widen"):
        ActionMap(narrow, ki_gamma=(0.75, 0.95))
    with pytest.raises(RLError, match="lo < hi"):
        ActionMap(cfg, ki_gamma=(0.9, 0.8))


def test_outer_valley_lies_along_gamma():
    """The claim behind ki_gamma (docs/RL.md): on the twin at 30 Hz the Ki that minimises the error moves with
    β_f so that γ = Ki·β_f/(1 − β_f) stays put. Two β_f 0.10 apart: the best Ki differ by > 30 %, their γ by < 3 %,
    and 5 % off γ* the error is more than twice the valley's."""
    from piezo_env import Simulator, references
    from piezo_env.control.gains import Gains

    bo = GainTable.load("tuners/data/bo_table.json").gains_at(30.0).as_dict()
    sim, ref = Simulator(), references.sine(30.0, 0.6)
    best = {}
    for bf in (0.72, 0.82):
        kis = np.linspace(0.10, 0.40, 61)
        gs = [Gains.from_dict({**bo, "beta_f": bf, "ki": k}) for k in kis]
        e = np.array([max(r.metrics["error_std_nm"].values()) for r in sim.run_batch([ref] * len(gs), gs, [0] * len(gs))])
        i = int(np.argmin(e))
        assert 0 < i < len(kis) - 1
        best[bf] = (kis[i], kis[i] * bf / (1 - bf), e[i])
    (k1, g1, e1), (k2, g2, _) = best[0.72], best[0.82]
    assert abs(k1 - k2) / min(k1, k2) > 0.3
    assert abs(g1 - g2) / min(g1, g2) < 0.03
    g_off = [Gains.from_dict({**bo, "beta_f": 0.72, "ki": f * g1 * 0.28 / 0.72}) for f in (0.95, 1.05)]
    e_off = [max(r.metrics["error_std_nm"].values()) for r in sim.run_batch([ref] * 2, g_off, [0, 0])]
    assert min(e_off) > 2 * e1


def test_cli_ppo_options(tmp_path):
    """--ki-gamma widens the ki range to hold its image; PPO's --n-steps/--log-std-init and the task options
    reach the provenance; SAC refuses PPO options and unknown reward weights exit 2."""
    from piezo_env.cli import main

    out = tmp_path / "p.json"
    rc = main(["train", "--algo", "ppo", "--timesteps", "128", "--n-envs", "4", "--n-steps", "16", "--batch-size", "32",
               "--n-epochs", "2", "--log-std-init", "-0.5", "--squash", "--ki-gamma", "0.75:0.95", "--amplitude",
               "1.2:1.2", "--reward-weight", "sync=0.1", "--stair-prob", "0", "--breakpoints", "30,100",
               "--out", str(out), "--no-eval", "--quiet"])
    assert rc == 0
    p = GainTable.load(out).provenance
    assert p["env_kwargs"]["gain_ranges"]["ki"] == pytest.approx([0.75 * 0.1 / 0.9, 0.95 * 0.4 / 0.6])
    assert p["env_kwargs"]["reference_dist"] == {"amplitude_um": [1.2, 1.2], "stair_prob": 0.0}
    assert p["env_kwargs"]["reward_weights"] == {"sync": 0.1}
    assert p["algo_kwargs"]["n_steps"] == 16 and p["algo_kwargs"]["policy_kwargs"]["log_std_init"] == -0.5
    assert p["action_map"]["ki_gamma"] == [0.75, 0.95] and p["action_map"]["squash"] is True
    for bad in (["--n-steps", "8"], ["--log-std-init", "-1"], ["--reward-weight", "speed=1"]):
        assert main(["train", "--timesteps", "8", "--no-eval", "--quiet", *bad]) == 2


def test_project_nearest_moves_less_than_the_thesis_segment():
    """project_nearest: the exact margin reaches the constraint, K_A and β1 stay, every gain stays in its box,
    and the move (normalised coordinates) is no longer than the thesis-segment projection's in the same
    coordinates; with ki_gamma the distance is measured with Ki as γ."""
    from piezo_env.control.gains import Gains
    from tuners.gaintable import compute_margins
    from tuners.rl import MARGIN_GAINS, project_nearest, project_to_margin

    cfg, _ = _bo_box_env_config()
    bad = Gains(kp=0.60, ki=0.294, beta_f=0.7414, k_a0=98.3, k_a1=74.0, beta_f1=0.9714, sync_kp=0.001,
                sync_ki=0.213)                            # an RL row at 30 Hz: margin 0.189
    assert compute_margins([bad])[0][0] < 0.195
    thesis = GainTable.from_thesis().gains_at(30.0)

    def dist(g, gamma=None):
        x = []
        for k in MARGIN_GAINS:
            lo, hi = gamma if (gamma and k == "ki") else cfg.ranges[k]
            v, v0 = getattr(g, k), getattr(bad, k)
            if gamma and k == "ki":
                v, v0 = v * g.beta_f / (1 - g.beta_f), v0 * bad.beta_f / (1 - bad.beta_f)
            x.append(2 * (v - v0) / (hi - lo))
        return float(np.linalg.norm(x))

    seg, _, _ = project_to_margin(bad, thesis, 0.2)
    for gamma in (None, (0.75, 0.95)):
        g, d, m = project_nearest(bad, 0.2, cfg.ranges, ki_gamma=gamma)
        assert 0.2 <= compute_margins([g])[0][0] < 0.2005 and m >= 0.2
        assert (g.k_a0, g.k_a1, g.beta_f1) == (bad.k_a0, bad.k_a1, bad.beta_f1)
        for k in MARGIN_GAINS:
            lo, hi = cfg.ranges[k]
            assert lo - 1e-12 <= getattr(g, k) <= hi + 1e-12
        assert d == pytest.approx(dist(g, gamma), rel=1e-6)
        assert d < dist(seg, gamma)


def test_load_policy_and_rl_export_reproduce_the_table(tmp_path):
    """A PPO policy with squash + ki_gamma + the thesis prior, saved as a state_dict, rebuilt by load_policy from its
    table's provenance, gives the same rows; ``piezo-lab rl-export`` writes them at other breakpoints and the
    validation reward of a schedule equals the mean of the env's own rewards for the same seeds."""
    from piezo_env.cli import main
    from baselines.policy import thesis_gains_at
    from tuners.rl import load_policy, validation_reward

    out, w = tmp_path / "t.json", tmp_path / "w.pt"
    rc = main(["train", "--algo", "ppo", "--timesteps", "128", "--n-envs", "4", "--n-steps", "16", "--batch-size", "32",
               "--n-epochs", "2", "--squash", "--ki-gamma", "0.75:0.95", "--prior", "thesis", "--residual-map", "stretch",
               "--min-margin", "0.2", "--breakpoints", "30,100", "--out", str(out), "--weights", str(w),
               "--no-eval", "--quiet"])
    assert rc == 0
    t = GainTable.load(out)
    predict, amap = load_policy(w, t.provenance)
    assert amap.ki_gamma == (0.75, 0.95) and amap.squash
    back = export_table(predict, (30.0, 100.0), env_kwargs=t.provenance["env_kwargs"], min_margin=0.2,
                        ki_gamma=amap.ki_gamma)
    for g0, g1 in zip(t.gains, back.gains):
        assert np.allclose(g0.vector(), g1.vector(), rtol=1e-6)
    out2 = tmp_path / "t2.json"
    assert main(["rl-export", str(w), "--like", str(out), "--breakpoints", "20,30,60,100", "--out", str(out2),
                 "--no-eval"]) == 0
    t2 = GainTable.load(out2)
    assert t2.breakpoints_hz == [20.0, 30.0, 60.0, 100.0] and min(t2.margins) >= 0.2
    assert np.allclose(t2.gains_at(30.0).vector(), t.gains_at(30.0).vector(), rtol=1e-6)
    assert main(["rl-export", str(w), "--like", "tuners/data/bo_table.json", "--out", str(out2), "--overwrite"]) == 2
    # validation_reward against the env stepped by hand
    ek = t.provenance["env_kwargs"]
    env = make_env(env_kwargs=ek)
    pol = ThesisPolicy(env)
    rs = []
    for i in range(6):
        obs, _ = env.reset(seed=50 + i)
        rs.append(env.step(pol(obs))[1])
    env.close()
    assert validation_reward(thesis_gains_at, env_kwargs=ek, n_episodes=6, seed=50) == pytest.approx(np.mean(rs), rel=1e-9)


# ---- the shipped constrained PPO table (docs/RL.md "The shipped table") ----
DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / "tuners" / "data"


def test_shipped_ppo_table_meets_the_rl_target():
    """tuners/data/rl_ppo_table.json against tuners/data/bo_table.json, run here (1 s, seeds 0-2, as `piezo-lab
    compare`): within 15 % of BO on both paths at the stair, 30, 60 and 100 Hz; >= 30 % below the thesis at
    30/60/100 Hz and no worse at the stair; robust margin >= 0.2 at the references and between rows."""
    from tuners import compare

    rl, bo = GainTable.load(DATA / "rl_ppo_table.json"), GainTable.load(DATA / "bo_table.json")
    p = rl.provenance
    assert p["tuner"] == "rl-ppo" and p["seed"] == 2 and p["timesteps"] == 1800000 and p["min_margin"] == 0.2
    assert p["command"].startswith("piezo-lab train --algo ppo --timesteps 1800000")
    rep = compare.evaluate({"thesis": GainTable.from_thesis(), "bo": bo, "rl": rl}, between_hz=[45.0, 150.0])
    by = {(r["table"], r["reference"]): r for r in rep["results"]}
    for ref in compare.THESIS_REFS:
        for path in ("a", "b"):
            ratio = by[("rl", ref)][f"std_{path}_nm"] / by[("bo", ref)][f"std_{path}_nm"]
            assert ratio <= 1.15, (ref, path, ratio)
    assert rep["rl_vs_bo"]["rl vs bo"]["all_met"] and rep["targets"]["rl"]["all_met"]
    assert min(r["margin"] for r in rep["results"] if r["table"] == "rl") >= 0.2
    # the BO table between its rows (150 Hz) is far worse than the thesis; the RL table is not
    assert by[("bo", "sine150")]["std_a_nm"] > by[("thesis", "sine150")]["std_a_nm"] > by[("rl", "sine150")]["std_a_nm"]


def test_shipped_ppo_weights_reproduce_the_table():
    """tuners/data/rl_ppo_policy.pt is the policy behind the shipped table: rebuilt from the table's provenance
    (load_policy), its deterministic gains at the table's breakpoints and for the stair are the rows."""
    from tuners.rl import load_policy

    t = GainTable.load(DATA / "rl_ppo_table.json")
    predict, amap = load_policy(DATA / "rl_ppo_policy.pt", t.provenance)
    assert amap.ki_gamma == (0.75, 0.95) and amap.squash and amap.prior == "thesis"
    back = export_table(predict, t.breakpoints_hz[1:], env_kwargs=t.provenance["env_kwargs"], min_margin=0.2,
                        ki_gamma=amap.ki_gamma, stair_hz=t.breakpoints_hz[0])
    assert back.breakpoints_hz == t.breakpoints_hz and back.provenance["projected"] == {}
    for g0, g1 in zip(t.gains, back.gains):
        assert np.allclose(g0.vector(), g1.vector(), rtol=1e-6)


def test_training_leaves_nothing_in_the_temp_dir(tmp_path, monkeypatch):
    """SB3's default logger makes an empty ``SB3-<date>`` folder in the temp directory on every
    ``learn()``; training without TensorBoard must not (torch may keep its own caches there)."""
    import tempfile

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    monkeypatch.delenv("SB3_LOGDIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", None)   # re-read TMPDIR
    assert tempfile.gettempdir() == str(tmp_path)
    res = train("ppo", 64, seed=3, n_envs=2, algo_kwargs=PPO_KW, env_kwargs=SMALL_BOX)
    assert res.timesteps == 64
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("SB3-")] == []
