"""Watching and resuming ``piezo-lab train``: TensorBoard, checkpoints, resume, held-out evaluation
(tuners/rl_callbacks.py, tuners/rl_checkpoint.py; docs/RL.md "Watching and resuming a run"). Tiny runs only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from piezo_env.cli import main  # noqa: E402
from tuners import rl_checkpoint  # noqa: E402
from tuners.rl import RLError, train  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
#: PPO rollouts of 16 steps x 2 envs = 32 env steps
PPO = ["--algo", "ppo", "--n-envs", "2", "--n-steps", "16", "--batch-size", "32", "--n-epochs", "2"]
PPO_KW = {"n_steps": 16, "batch_size": 32, "n_epochs": 2}
TINY = ["--breakpoints", "30", "--no-eval", "--quiet"]


def _steps(folder) -> list[int]:
    return [s for s, _ in rl_checkpoint.list_checkpoints(folder)]


def _scalars(run_dir) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir))
    ea.Reload()
    return {tag: [(e.step, e.value) for e in ea.Scalars(tag)] for tag in ea.Tags()["scalars"]}


def test_tensorboard_event_files_hold_the_lab_metrics(tmp_path):
    pytest.importorskip("tensorboard")
    out, tb = tmp_path / "t.json", tmp_path / "tb"
    assert main(["train", *PPO, "--timesteps", "128", "--min-margin", "0.2", "--progress-every", "64",
                 "--tensorboard", str(tb), "--eval-every", "64", "--eval-episodes", "4", "--out", str(out), *TINY]) == 0
    runs = list(tb.iterdir())
    assert [r.name for r in runs] == ["t_1"] and any(p.name.startswith("events.out.tfevents") for p in runs[0].iterdir())
    sc = _scalars(runs[0])
    for tag in ("piezo/mean_episode_reward", "piezo/median_error_std_a_nm", "piezo/median_error_std_b_nm",
                "piezo/median_sync_std_nm", "piezo/mean_fast_margin", "piezo/below_min_margin",
                "eval/mean_reward", "eval/min_fast_margin", "eval/best_mean_reward", "rollout/ep_rew_mean", "train/loss"):
        assert tag in sc, tag
    assert [s for s, _ in sc["piezo/mean_episode_reward"]] == [64, 128]
    assert all(np.isfinite(v) and v < 0 for _, v in sc["piezo/mean_episode_reward"])   # the reward is -log10(1 + ...)
    assert all(0 < v < 1 for _, v in sc["piezo/mean_fast_margin"])
    assert [s for s, _ in sc["eval/mean_reward"]] == [64, 128]
    # a second run beside it gets its own run folder
    assert main(["train", *PPO, "--timesteps", "32", "--tensorboard", str(tb), "--out", str(out), "--overwrite", *TINY]) == 0
    assert sorted(r.name for r in tb.iterdir()) == ["t_1", "t_2"]


def test_tensorboard_missing_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "tensorboard", None)   # import tensorboard -> ModuleNotFoundError
    out = tmp_path / "t.json"
    assert main(["train", *PPO, "--timesteps", "32", "--tensorboard", str(tmp_path / "tb"), "--out", str(out), *TINY]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if "error" in ln]
    assert len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith("piezo-lab train: error:") and "tensorboard" in lines[0] and "piezo-lab[rl]" in lines[0]
    assert not out.exists() and not (tmp_path / "tb").exists()
    from piezo_env.extras import MissingExtraError

    with pytest.raises(MissingExtraError, match=r"tensorboard.*piezo-lab\[rl\]"):   # the library says the same
        train("ppo", 32, n_envs=2, algo_kwargs=PPO_KW, tensorboard_log=tmp_path / "tb")


def test_checkpoints_at_the_expected_timesteps(tmp_path):
    """At the first rollout start at or after each multiple of N (rollouts of 32 steps here), and at the end."""
    ck = tmp_path / "ck"
    res = train("ppo", 192, seed=1, n_envs=2, algo_kwargs=PPO_KW, checkpoint_every=48, checkpoint_dir=ck)
    assert _steps(ck) == [64, 96, 160, 192] == [s for s, _ in res.checkpoints]
    assert not [p for p in ck.iterdir() if p.name.startswith(".tmp-")]
    for steps, mp in rl_checkpoint.list_checkpoints(ck):
        doc = rl_checkpoint.read_checkpoint(mp)    # hashes checked
        assert doc["timesteps"] == steps and doc["settings"]["algo"] == "ppo" and doc["target_timesteps"] == 192
        assert doc["n_updates"] == steps // 32 * 2   # saved after the update on its last rollout (2 epochs each)
        assert json.loads(mp.read_text())["parts"]["model"]["file"] == f"ckpt_{steps}_steps.zip"
    from stable_baselines3 import PPO as SB3PPO

    assert SB3PPO.load(ck / "ckpt_96_steps.zip", device="cpu").num_timesteps == 96
    # with every=64 exactly on the rollout boundaries
    ck2 = tmp_path / "ck2"
    train("ppo", 192, seed=1, n_envs=2, algo_kwargs=PPO_KW, checkpoint_every=64, checkpoint_dir=ck2)
    assert _steps(ck2) == [64, 128, 192]


def test_resume_continues_to_the_total_and_does_not_restart(tmp_path):
    pytest.importorskip("tensorboard")
    ck, tb = tmp_path / "ck", tmp_path / "tb"
    kw = dict(seed=2, n_envs=2, algo_kwargs=PPO_KW, checkpoint_every=64, progress_every=64, tensorboard_log=tb,
              run_name="r")
    first = train("ppo", 128, checkpoint_dir=ck, **kw)
    assert first.trained_timesteps == 128 and first.model._n_updates == 8   # 4 rollouts x 2 epochs
    w128 = {k: v.clone() for k, v in first.model.policy.state_dict().items()}
    lines = []
    res = train("ppo", 256, resume=ck, notify=lines.append, **kw)
    assert res.start_timesteps == 128 and res.trained_timesteps == 256 and res.model.num_timesteps == 256
    assert res.model._n_updates == 16                      # went on counting: 4 more rollouts
    assert [h[0] for h in res.history] == [64, 128, 192, 256]
    assert res.history[:2] == first.history                # the checkpoint's history, then the new points
    assert [s for s, _ in res.checkpoints] == [192, 256]   # no checkpoint of steps 0..128 again
    assert res.resumed_from == [{"checkpoint": str(ck / "ckpt_128_steps.zip"), "timesteps": 128}]
    assert any("resumed from" in ln and "ckpt_128_steps.zip" in ln and "128 steps" in ln for ln in lines)
    assert any(not torch.equal(w128[k], v) for k, v in res.model.policy.state_dict().items())
    # the same TensorBoard run, continued: its steps go on past 128
    assert res.tensorboard_run == first.tensorboard_run and [p.name for p in tb.iterdir()] == ["r_1"]
    steps = [s for s, _ in _scalars(res.tensorboard_run)["piezo/mean_episode_reward"]]
    assert steps == [64, 128, 192, 256]
    # resuming a finished run to its own total trains nothing and gives the checkpoint's weights
    again = train("ppo", 128, resume=ck / "ckpt_128_steps.zip", seed=2, n_envs=2, algo_kwargs=PPO_KW)
    assert again.trained_timesteps == 128
    assert all(torch.equal(w128[k], v) for k, v in again.model.policy.state_dict().items())


def test_resume_refuses_other_settings_and_bad_paths(tmp_path, capsys):
    out, ck = tmp_path / "t.json", tmp_path / "t_checkpoints"
    assert main(["train", *PPO, "--timesteps", "64", "--checkpoint-every", "64", "--out", str(out), *TINY]) == 0
    assert _steps(ck) == [64]
    capsys.readouterr()

    def refused(*args) -> str:
        assert main(["train", *args, "--timesteps", "128", "--resume", str(ck), "--out", str(out), "--overwrite",
                     *TINY]) == 2
        err = capsys.readouterr().err
        assert err.count("error") == 1 and "Traceback" not in err
        return err

    err = refused("--algo", "sac", "--n-envs", "2")
    assert 'algo: checkpoint "ppo", this run "sac" (--algo)' in err and "ckpt_64_steps.zip (64 steps)" in err
    assert "n_envs: checkpoint 2, this run 3 (--n-envs)" in refused(*PPO[:2], "--n-envs", "3", *PPO[4:])
    assert "action_map.squash" in refused(*PPO, "--squash")
    assert "env_kwargs.action_gains" in refused(*PPO, "--action-gains", "k_a0,k_a1")
    assert main(["train", *PPO, "--resume", str(tmp_path / "nope"), "--out", str(out), "--overwrite", *TINY]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["train", *PPO, "--resume", str(tmp_path / "empty"), "--out", str(out), "--overwrite", *TINY]) == 2
    assert "no complete checkpoint" in capsys.readouterr().err
    assert main(["train", *PPO, "--resume", str(out), "--out", str(tmp_path / "u.json"), *TINY]) == 2
    assert "not a checkpoint of piezo-lab train" in capsys.readouterr().err
    # a fresh run into a folder of an earlier run's checkpoints
    assert main(["train", *PPO, "--timesteps", "64", "--checkpoint-every", "64", "--out", str(out), "--overwrite",
                 "--checkpoint-dir", str(ck), "--breakpoints", "30", "--no-eval", "--quiet"]) == 0   # --overwrite: replaced
    assert main(["train", *PPO, "--timesteps", "64", "--checkpoint-every", "64", "--out", str(tmp_path / "v.json"),
                 "--checkpoint-dir", str(ck), *TINY]) == 2
    assert "earlier run" in capsys.readouterr().err
    for bad in (["--checkpoint-every", "0"], ["--checkpoint-every", "-5"], ["--eval-every", "x"]):
        with pytest.raises(SystemExit):
            main(["train", *bad])
    assert "must be >= 1" in capsys.readouterr().err
    with pytest.raises(RLError, match="checkpoint_every"):
        train("ppo", 32, checkpoint_every=0, checkpoint_dir=tmp_path)


def test_a_killed_run_resumes_from_its_last_complete_checkpoint(tmp_path):
    """A training process killed (SIGKILL) after its checkpoints resumes from the newest complete one; a newer
    checkpoint whose model file is cut short, and a temporary file of an unfinished write, are not taken."""
    out, ck = tmp_path / "t.json", tmp_path / "t_checkpoints"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-m", "piezo_env.cli", "train", *PPO, "--timesteps", "1000000",
                             "--checkpoint-every", "32", "--out", str(out), *TINY], env=env, cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        t_end = time.monotonic() + 900    # a deadline, not a timing: the loop ends at the second checkpoint (a cold
                                          # numba compile on a busy machine can take minutes before the first)
        while len(_steps(ck)) < 2 and proc.poll() is None and time.monotonic() < t_end:
            time.sleep(0.1)
        assert proc.poll() is None, proc.stderr.read().decode()
        assert len(_steps(ck)) >= 2, "no two checkpoints within 900 s"
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL and not out.exists()
    last, mp = rl_checkpoint.list_checkpoints(ck)[-1]
    # what a kill during a write could leave: a newer manifest whose model is cut short, a temporary file
    bad = last + 32
    zip_bytes = (ck / f"ckpt_{last}_steps.zip").read_bytes()
    (ck / f"ckpt_{bad}_steps.zip").write_bytes(zip_bytes[:len(zip_bytes) // 2])
    doc = json.loads(mp.read_text())
    doc["timesteps"], doc["parts"]["model"]["file"] = bad, f"ckpt_{bad}_steps.zip"
    (ck / f"ckpt_{bad}_steps.json").write_text(json.dumps(doc))
    (ck / f".tmp-1-ckpt_{bad + 32}_steps.zip").write_bytes(b"PK")
    found, notes = rl_checkpoint.resolve(ck)
    assert found["timesteps"] == last and len(notes) == 1 and f"ckpt_{bad}_steps" in notes[0]
    # a manifest is read as data: parts outside its own checkpoint, or a bad step count, are refused
    for key, value in (("file", "../t.json"), ("file", f"ckpt_{last}_steps.zip")):
        hostile = json.loads(json.dumps(doc))
        hostile["parts"]["model"][key] = value
        (tmp_path / "h").mkdir(exist_ok=True)
        (tmp_path / "h" / f"ckpt_{bad}_steps.json").write_text(json.dumps(hostile))
        with pytest.raises(rl_checkpoint.CheckpointError, match="not this checkpoint's file"):
            rl_checkpoint.read_checkpoint(tmp_path / "h" / f"ckpt_{bad}_steps.json")
    (tmp_path / "h" / f"ckpt_{bad}_steps.json").write_text(json.dumps({**doc, "timesteps": "many"}))
    with pytest.raises(rl_checkpoint.CheckpointError, match="malformed"):
        rl_checkpoint.resolve(tmp_path / "h" / f"ckpt_{bad}_steps.json")
    target = last + 64
    assert main(["train", *PPO, "--timesteps", str(target), "--checkpoint-every", "32", "--resume", str(ck),
                 "--out", str(out), "--overwrite", "--breakpoints", "30", "--no-eval", "--quiet"]) == 0
    from tuners.gaintable import GainTable

    prov = GainTable.load(out).provenance
    assert prov["resumed_from"] == [{"checkpoint": str(ck / f"ckpt_{last}_steps.zip"), "timesteps": last}]
    # the cut-short checkpoint was replaced (--overwrite) by a complete one of the resumed run
    assert _steps(ck)[-2:] == [bad, target] and rl_checkpoint.read_checkpoint(ck / f"ckpt_{bad}_steps.json")
    assert not (ck / f".tmp-1-ckpt_{bad + 32}_steps.zip").exists()


def test_heldout_evaluation_is_validation_reward():
    """The batched held-out evaluation gives validation_reward's score for the same schedule and seeds."""
    from baselines.policy import ThesisPolicy, thesis_gains_at
    from tuners.rl import default_env_kwargs, heldout_evaluation, make_env, validation_reward

    ek = default_env_kwargs()
    pol = ThesisPolicy(make_env(env_kwargs=ek))
    r = heldout_evaluation(lambda obs: np.stack([pol(o) for o in obs]), env_kwargs=ek, n_episodes=6, seed=50)
    assert r["mean_reward"] == pytest.approx(validation_reward(thesis_gains_at, env_kwargs=ek, n_episodes=6, seed=50),
                                             rel=1e-12)
    assert r["n_episodes"] == 6 and r["diverged"] == 0 and 1 < r["median_error_std_nm"]["a"] < 30
    assert r["fast_margin"] == {"mean": None, "min": None}


def test_eval_keeps_the_best_model_and_watching_does_not_change_the_training(tmp_path):
    """Evaluation, checkpoints and TensorBoard leave the trained weights as they are without them (the
    seeded runs of docs/RL.md reproduce with them); best_model.zip is the best evaluation's model."""
    pytest.importorskip("tensorboard")
    kw = dict(seed=4, n_envs=2, algo_kwargs=PPO_KW, action_map={"prior": "thesis", "min_margin": 0.2})
    plain = train("ppo", 128, **kw)
    ev = train("ppo", 128, eval_every=64, eval_episodes=4, checkpoint_every=32, checkpoint_dir=tmp_path,
               tensorboard_log=tmp_path / "tb", progress_every=32, **kw)
    sd0, sd1 = plain.model.policy.state_dict(), ev.model.policy.state_dict()
    assert all(torch.equal(sd0[k], sd1[k]) for k in sd0)
    assert [r["timesteps"] for r in ev.evaluations] == [64, 128]
    best = max(ev.evaluations, key=lambda r: r["mean_reward"])
    info = rl_checkpoint.read_best(tmp_path)
    assert info["mean_reward"] == best["mean_reward"] == ev.best["mean_reward"] and info["timesteps"] == best["timesteps"]
    from stable_baselines3 import PPO as SB3PPO

    assert SB3PPO.load(tmp_path / "best_model.zip", device="cpu").num_timesteps == best["timesteps"]


def test_train_status_goes_through_the_loggers(tmp_path, capsys):
    """`train`'s status lines (training…, trained in…, table written…) are log lines on stderr, like every
    other command's; `piezo-lab -q train` keeps stderr empty, and the results table stays on stdout."""
    from piezo_env.cli import main

    args = ["train", "--algo", "ppo", "--timesteps", "64", "--seed", "1", "--breakpoints", "30",
            "--n-envs", "1", "--progress-every", "32"]
    assert main(args + ["--out", str(tmp_path / "a.json"), "--no-eval"]) == 0
    cap = capsys.readouterr()
    assert "training PPO on" in cap.err and "trained in" in cap.err and "written to" in cap.err
    assert "steps  mean episode reward" in cap.err and cap.out == ""
    assert main(["-q"] + args + ["--out", str(tmp_path / "b.json"), "--no-eval"]) == 0
    cap = capsys.readouterr()
    assert cap.err == "" and cap.out == ""
