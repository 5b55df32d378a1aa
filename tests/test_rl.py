"""RL training (tuners/rl.py, ``piezo-lab train``): short runs only (issue 4 §5)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from baselines.policy import ThesisPolicy  # noqa: E402
from piezo_env.envs.core import GAIN_SPECS, DEFAULT_ACTION_GAINS  # noqa: E402
from tuners.gaintable import GainTable  # noqa: E402
from tuners.rl import (DEFAULT_ACTION_GAINS, OUTER_RANGES, RLError, default_env_kwargs, evaluate_gains,  # noqa: E402
                       export_table, make_env, model_predictor, policy_gains, save_weights, train)

PPO_KW = {"n_steps": 64, "batch_size": 32, "n_epochs": 2}
BPS = (30.0, 100.0)


@pytest.fixture(scope="module")
def ppo_runs():
    a = train("ppo", 128, seed=3, n_envs=2, algo_kwargs=PPO_KW)
    b = train("ppo", 128, seed=3, n_envs=2, algo_kwargs=PPO_KW)
    return a, b


def test_training_runs_and_table_loads(ppo_runs, tmp_path):
    res, _ = ppo_runs
    assert res.timesteps == 128 and res.wall_s > 0
    table = export_table(model_predictor(res.model), BPS, provenance={"seed": 3})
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
    ta = export_table(model_predictor(a.model), BPS)
    tb = export_table(model_predictor(b.model), BPS)
    assert ta.to_dict()["gains"] == tb.to_dict()["gains"]
    c = train("ppo", 128, seed=4, n_envs=2, algo_kwargs=PPO_KW)
    tc = export_table(model_predictor(c.model), BPS)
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
