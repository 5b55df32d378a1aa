"""Training: :func:`train` (SAC or PPO on the piezo-stage envs, with checkpoints, resume, held-out
evaluations and TensorBoard) and its :class:`TrainResult`.

Imports :mod:`tuners.rl_envs`, :mod:`tuners.rl_actions`, :mod:`tuners.rl_eval`, :mod:`tuners.rl_policy`,
and inside :func:`train` :mod:`tuners.rl_checkpoint` and :mod:`tuners.rl_callbacks` (with torch and SB3).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from .errors import RLError
from .rl_actions import ActionMap, action_map_wrapper, action_margins, build_action_map
from .rl_envs import DEFAULT_ENV, LAB_ENV_IDS, VEC_MODES, choose_vec, env_config, make_vec_env, scale_reward
from .rl_eval import heldout_evaluation
from .rl_policy import ALGOS, model_predictor

#: envs of ``piezo-lab train`` (native batched vector env): SAC's gradient step per vector step is
#: then shared by 8 env steps (docs/RL.md, settings table)
DEFAULT_N_ENVS = 8


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    model: object
    algo: str
    seed: int
    timesteps: int
    wall_s: float
    env_id: str
    env_kwargs: dict
    n_envs: int
    vec: str
    history: list = field(default_factory=list)  # (timesteps, mean episode reward of the last 100 episodes)
    algo_kwargs: dict = field(default_factory=dict)  # the settings used (defaults filled in)
    action_map: object = None  # the ActionMap (residual prior, margin penalty) or None
    start_timesteps: int = 0  # the resumed checkpoint's env steps (0: a fresh run)
    resumed_from: list = field(default_factory=list)  # [{"checkpoint", "timesteps"}], oldest first
    train_wall_s: float = 0.0  # training wall time of every run of the lineage [s] (wall_s: this run's)
    checkpoints: list = field(default_factory=list)  # (timesteps, zip path) written by this run
    evaluations: list = field(default_factory=list)  # the held-out evaluations of this run (heldout_evaluation)
    best: dict | None = None  # the best held-out evaluation (best_model.zip), or None
    tensorboard_run: str | None = None  # the TensorBoard run folder, or None

    def predictor(self) -> Callable:
        """``obs -> env action`` of the deterministic policy (through the action map, if any)."""
        return model_predictor(self.model, self.action_map)

    @property
    def trained_timesteps(self) -> int:
        """The model's env steps at the end (>= ``timesteps``: SB3 finishes its last rollout)."""
        return int(self.model.num_timesteps)

    @property
    def steps_per_s(self) -> float:
        """Env steps per second of this run (a resumed run: of its own steps)."""
        n = self.trained_timesteps - self.start_timesteps
        return n / self.wall_s if self.wall_s > 0 and n > 0 else math.nan


def _resume_seed(seed: int, timesteps: int) -> int:
    """The seed of a run resumed after ``timesteps`` steps: the envs and torch do not replay the
    references and exploration noise of the run's first steps (fresh envs, seeded ``seed + i``, would)."""
    return int(np.random.SeedSequence([int(seed), int(timesteps)]).generate_state(1, np.uint32)[0] % 2**31)


def _check_count(name: str, v) -> None:
    if v is not None and not (isinstance(v, (int, np.integer)) and not isinstance(v, bool) and v >= 1):
        raise RLError(f"{name} = {v!r}: a positive integer (env steps), or None for off")


def train(algo: str = "sac", timesteps: int = 5000, seed: int = 0, n_envs: int = DEFAULT_N_ENVS, vec: str = "auto",
          env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None, algo_kwargs: dict | None = None,
          progress: Callable[[dict], None] | None = None, progress_every: int = 500,
          torch_threads: int = 1, reward_scale: float = 1.0, action_map: dict | None = None,
          policy_kwargs: dict | None = None, *, tensorboard_log=None, run_name: str | None = None,
          checkpoint_every: int | None = None, checkpoint_dir=None, eval_every: int | None = None,
          eval_episodes: int = 400, eval_seed: int = 1000, resume=None, overwrite: bool = False,
          notify: Callable[[str], None] | None = None, extra: dict | None = None) -> TrainResult:
    """Train an SB3 agent on the piezo-stage env.

    :param algo: ``sac`` (default; off-policy, sample-efficient on the bandit) or ``ppo``.
    :param timesteps: env steps in total (over all ``n_envs``); one bandit step = one 0.5 s reference.
        A resumed run trains until the model has this many (counting the checkpoint's).
    :param seed: seeds SB3/torch (``set_random_seed``) and the envs (``seed + i``): the same seed,
        settings and machine give the same policy (with ``torch_threads=1``).
    :param n_envs: parallel env copies (default :data:`DEFAULT_N_ENVS`, as `piezo-lab train`).
    :param vec: ``dummy``, ``subproc``, ``native`` (the batched vector env) or ``auto`` (:func:`~tuners.rl.choose_vec`).
    :param algo_kwargs: overrides of the algorithm's defaults (e.g. ``learning_starts``, ``batch_size``,
        ``n_steps``).
    :param progress: called with a dict every ``progress_every`` timesteps (:class:`tuners.rl_callbacks.TrainingMonitor`).
    :param torch_threads: ``torch.set_num_threads`` (1: deterministic and fastest for these small nets).
    :param reward_scale: the learner sees ``reward_scale · r`` (the logged episode rewards stay unscaled).
    :param action_map: keyword arguments of :class:`~tuners.rl.ActionMap` (``prior``, ``residual_scale``,
        ``min_margin``, ``margin_penalty``, ``margin_slack``): a residual action space around a prior
        schedule and/or the robust-margin penalty in the learner's reward. None: neither (as before).
    :param policy_kwargs: SB3 ``policy_kwargs`` (e.g. ``{"net_arch": [256, 256]}``).
    :param tensorboard_log: folder of TensorBoard runs (needs the ``tensorboard`` package): SB3's values
        and the lab's metrics (:mod:`tuners.rl_callbacks`) every ``progress_every`` steps go to the run
        folder ``<tensorboard_log>/<run_name>_<k>`` (a resume continues its checkpoint's run there).
    :param run_name: the TensorBoard run's name (default: ``algo``).
    :param checkpoint_every: write a checkpoint (:mod:`tuners.rl_checkpoint`) into ``checkpoint_dir``
        at the first rollout start at or after each multiple of this many env steps (PPO: rollouts of
        ``n_steps·n_envs`` steps; SAC: of ``n_envs``), and one at the end. None: off.
    :param checkpoint_dir: the folder of checkpoints and ``best_model.zip`` (default with ``resume``:
        the resumed checkpoint's folder). Files of an earlier run there are refused unless ``overwrite``.
    :param eval_every: every this many env steps (as ``checkpoint_every``) and at the end, the
        deterministic policy on ``eval_episodes`` held-out references (:func:`~tuners.rl.heldout_evaluation`, seeds
        ``eval_seed`` + i, those of :func:`~tuners.rl.validation_reward`); the best mean reward's model is kept as
        ``checkpoint_dir/best_model.zip``. None: off. It does not change the training.
    :param resume: a checkpoint (zip or manifest) or a checkpoint folder (its newest valid checkpoint):
        load its model (and SAC's replay buffer) and train on to ``timesteps``. The settings must be
        the checkpoint's (:func:`tuners.rl_checkpoint.check_resumable`); the resumed envs and torch are
        seeded afresh (:func:`_resume_seed`), so a resumed run is not bit-identical to an uninterrupted one.
    :param overwrite: replace the checkpoint files of an earlier run in ``checkpoint_dir`` (a resume:
        those of steps after the resumed checkpoint).
    :param notify: called with one line per event: resume, files removed, checkpoints skipped and, when
        ``progress`` is given too, each checkpoint and evaluation. None: silent.
    :param extra: recorded in each checkpoint's manifest as it is (e.g. the command line).
    """
    if algo not in ALGOS:
        raise RLError(f"algo = {algo!r}: one of {ALGOS}")
    if not (isinstance(timesteps, (int, np.integer)) and timesteps >= 1):
        raise RLError(f"timesteps = {timesteps!r}: a positive integer")
    if not (isinstance(n_envs, (int, np.integer)) and n_envs >= 1):
        raise RLError(f"n_envs = {n_envs!r}: a positive integer")
    if vec not in VEC_MODES:
        raise RLError(f"vec = {vec!r}: one of {VEC_MODES}")
    for name, v in (("checkpoint_every", checkpoint_every), ("eval_every", eval_every),
                    ("eval_episodes", eval_episodes), ("progress_every", progress_every)):
        _check_count(name, v)
    if eval_every is not None and env_id not in LAB_ENV_IDS:
        raise RLError(f"eval_every: the held-out evaluation runs the lab's envs only ({sorted(LAB_ENV_IDS)}), not {env_id!r}")
    if not (math.isfinite(reward_scale) and reward_scale > 0):
        raise RLError(f"reward_scale = {reward_scale!r}: a finite number > 0")
    if tensorboard_log is not None:
        from piezo_env.extras import require

        require("tensorboard")
    from pathlib import Path

    from . import rl_checkpoint as ckpt

    say = notify or (lambda line: None)
    kw = dict(algo_kwargs or {})
    settings = (ckpt.training_settings(algo, seed, n_envs, env_id, env_kwargs, kw, reward_scale, action_map,
                                       policy_kwargs) if (checkpoint_every or resume is not None) else None)
    manifest = None
    if resume is not None:
        manifest, notes = ckpt.resolve(resume)
        for line in notes:
            say(line)
        ckpt.check_resumable(manifest, settings)
    folder = Path(checkpoint_dir) if checkpoint_dir is not None else (
        Path(manifest["path"]).parent if manifest is not None else None)
    if folder is None and (checkpoint_every or eval_every):
        raise RLError("checkpoint_every/eval_every need a checkpoint_dir (where checkpoints and best_model.zip go)")
    if folder is not None and (checkpoint_every or eval_every):
        if folder.exists() and not folder.is_dir():
            raise RLError(f"checkpoint folder {folder}: exists and is not a folder")
        same = manifest is not None and folder.resolve() == Path(manifest["path"]).parent.resolve()
        in_way = ckpt.newer_than(folder, manifest["timesteps"]) if same else ckpt.our_files(folder)
        if in_way and not overwrite:
            what = (f"checkpoints after the resumed one ({manifest['timesteps']} steps)" if same
                    else "the checkpoints or best model of an earlier run")
            raise RLError(f"checkpoint folder {folder}: holds {what}, e.g. {in_way[-1].name}; resume the newest "
                          f"(--resume {folder}), pass --overwrite to replace them, or choose another --checkpoint-dir")
        for p in in_way:
            p.unlink(missing_ok=True)
        if in_way:
            say(f"removed {len(in_way)} earlier checkpoint file(s) from {folder}")
        ckpt.remove_temporaries(folder)   # unfinished writes of a killed run (one run writes a folder at a time)

    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.utils import set_random_seed

    from .rl_callbacks import (HeldOutEval, PeriodicCheckpoint, TrainingMonitor, silent_logger, tensorboard_logger,
                               tensorboard_run_dir)

    start = int(manifest["timesteps"]) if manifest is not None else 0
    run_seed = _resume_seed(seed, start) if manifest is not None else seed
    torch.set_num_threads(int(torch_threads))
    set_random_seed(run_seed)
    mode = choose_vec(n_envs, env_id) if vec == "auto" else vec
    amap = build_action_map(env_id, env_kwargs, action_map)
    venv = make_vec_env(env_id, n_envs, run_seed, mode, env_kwargs)
    if amap is not None:
        venv = action_map_wrapper(venv, amap)
    if reward_scale != 1.0:
        venv = scale_reward(venv, reward_scale)
    if policy_kwargs:
        kw["policy_kwargs"] = dict(policy_kwargs)
    if algo == "sac":
        # measured settings (docs/RL.md): SB3's lr 3e-4 barely moved the policy in 20k bandit steps;
        # one gradient step per vector step of n_envs envs; gamma 0 = the bandit's one-step episodes
        kw.setdefault("learning_starts", min(1000, max(timesteps // 5, 10)))
        kw.setdefault("learning_rate", 1e-3)
        kw.setdefault("batch_size", 256)
        kw.setdefault("gamma", 0.0 if "Bandit" in env_id else 0.9)
    else:
        kw.setdefault("n_steps", max(8, min(256, timesteps // max(n_envs, 1))))
        kw.setdefault("batch_size", max(min(64, kw["n_steps"] * n_envs), kw["n_steps"] * n_envs // 16))
        kw.setdefault("gamma", 0.0 if "Bandit" in env_id else 0.9)
    cls = SAC if algo == "sac" else PPO
    history: list = []
    resumed_from: list = []
    prev_wall = 0.0
    if manifest is None:
        model = cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kw)
    else:
        try:
            model = cls.load(manifest["path"], env=venv, device="cpu", verbose=0, tensorboard_log=None)
        except (ValueError, KeyError, RuntimeError) as e:
            venv.close()
            raise ckpt.CheckpointError(f"{manifest['path']}: cannot be loaded as a {algo.upper()} model of this env "
                                       f"({type(e).__name__}: {e})") from None
        if manifest.get("replay_path") and getattr(model, "replay_buffer", None) is not None:
            ckpt.load_replay_buffer(model.replay_buffer, manifest["replay_path"])
        kw = dict(manifest.get("algo_kwargs_resolved") or kw)
        history = [tuple(h) for h in manifest.get("history") or []]
        resumed_from = list(manifest.get("resumed_from") or []) + [{"checkpoint": manifest["path"], "timesteps": start}]
        prev_wall = float(manifest.get("train_wall_s") or 0.0)
        say(f"resumed from {manifest['path']} at {start} steps (of {timesteps})")
    run_dir = None
    if tensorboard_log is not None:
        tb = Path(tensorboard_log)
        old = manifest.get("tensorboard_run") if manifest is not None else None
        if old and Path(old).parent.resolve() == tb.resolve():
            run_dir, purge = Path(old), start + 1   # hides the killed run's events after the checkpoint
        else:
            run_dir, purge = tensorboard_run_dir(tb, run_name or algo), None
        model.set_logger(tensorboard_logger(run_dir, purge))
    else:
        # SB3's default logger creates an empty SB3-<date> folder in the system's temp directory on every
        # learn() even when it writes nothing: a silent logger without a folder leaves nothing behind
        model.set_logger(silent_logger())

    monitor = TrainingMonitor(progress_every, history, progress)
    periodic = notify if progress is not None else None   # checkpoint and evaluation lines: as progress lines
    callbacks = [monitor]
    evaluator = None
    if eval_every:
        evaluator = HeldOutEval(eval_every, _evaluator(env_id, env_kwargs, amap, eval_episodes, eval_seed), folder,
                                best=manifest.get("best") if manifest is not None else None, notify=periodic)
        callbacks.append(evaluator)
    t0 = time.perf_counter()
    saver = None
    if checkpoint_every:
        resolved = {k: v for k, v in kw.items() if _json_serialisable(v)}

        def fields() -> dict:
            return {"settings": settings, "target_timesteps": int(timesteps), "algo_kwargs_resolved": resolved,
                    "history": [list(h) for h in history], "train_wall_s": prev_wall + time.perf_counter() - t0,
                    "n_updates": int(getattr(model, "_n_updates", 0)), "resumed_from": resumed_from,
                    "tensorboard_run": str(run_dir.resolve()) if run_dir is not None else None,
                    "best": evaluator.best if evaluator is not None else None, "extra": extra,
                    "written_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}

        saver = PeriodicCheckpoint(checkpoint_every, folder, fields, periodic)
        callbacks.append(saver)
    try:
        left = int(timesteps) - int(model.num_timesteps)
        if left > 0:
            model.learn(total_timesteps=left, callback=CallbackList(callbacks), log_interval=None,
                        reset_num_timesteps=manifest is None, tb_log_name=run_name or algo)
        else:
            say(f"the checkpoint has {model.num_timesteps} steps >= timesteps {timesteps}: nothing left to train")
    finally:
        venv.close()
        if run_dir is not None:
            model.logger.close()
    wall = time.perf_counter() - t0
    return TrainResult(model, algo, seed, int(timesteps), wall, env_id, dict(env_kwargs or {}), n_envs, mode, history,
                       {k: v for k, v in kw.items() if _json_serialisable(v)}, amap, start_timesteps=start,
                       resumed_from=resumed_from, train_wall_s=prev_wall + wall,
                       checkpoints=saver.saved if saver is not None else [],
                       evaluations=evaluator.results if evaluator is not None else [],
                       best=evaluator.best if evaluator is not None else None,
                       tensorboard_run=str(run_dir) if run_dir is not None else None)


def _evaluator(env_id: str, env_kwargs: dict | None, amap: ActionMap | None, n_episodes: int, seed: int):
    """``model -> heldout_evaluation(...)`` of the model's deterministic policy through ``amap``, with
    the :class:`~piezo_env.stability.FastMargin` of its gains (the action map's, or one built at the first call)."""
    cfg = env_config(env_id, env_kwargs)
    fast = [amap.fast if amap is not None and amap.fast is not None else None]

    def margins(a):
        if fast[0] is None:
            tp = (env_kwargs or {}).get("params")
            if isinstance(tp, str):
                from piezo_env.params import TwinParams

                tp = TwinParams.load(tp)
            from piezo_env.stability import FastMargin

            fast[0] = FastMargin(tp, cfg.base_gains.sync_mode)
        return action_margins(cfg, fast[0], a)

    def evaluate(model) -> dict:
        def predict(obs):
            a = model.predict(obs, deterministic=True)[0]
            return amap.env_action(obs, a) if amap is not None else a

        return heldout_evaluation(predict, env_id, env_kwargs, n_episodes, seed, margins=margins)

    return evaluate


def _json_serialisable(v) -> bool:
    """Does ``json.dumps`` take ``v`` as it is? (a test; :func:`piezo_env.cli.kit.jsonable` converts)"""
    import json

    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False
