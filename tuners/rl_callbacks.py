"""The SB3 callbacks of :func:`tuners.rl.train`: progress and the lab's episode metrics (stdout and
TensorBoard), periodic checkpoints, and the held-out evaluation that keeps the best model.

* :class:`TrainingMonitor`: every ``progress_every`` env steps a point of the history, a progress
  dict for the caller's printer and, in the logger (TensorBoard with ``--tensorboard``), the
  episodes ended since the last point: ``piezo/mean_episode_reward`` (the env's own reward, without
  the learner's reward scale and margin penalty), ``piezo/median_error_std_a_nm`` and ``_b_nm``,
  ``piezo/median_sync_std_nm`` [nm, of each episode's last decision period: the bandit's whole
  0.5 s reference], ``piezo/episodes``, and with the margin penalty (``min_margin > 0``)
  ``piezo/mean_fast_margin`` and ``piezo/below_min_margin`` (share of the sampled gain sets below
  the constraint; :class:`piezo_env.stability.FastMargin`, [1]). SB3's own ``rollout/``, ``time/`` and
  ``train/`` values are written at the same points.
* :class:`PeriodicCheckpoint`: a checkpoint (:mod:`tuners.rl_checkpoint`) at the first rollout
  start at or after each multiple of ``every`` env steps, and one when training ends.
* :class:`HeldOutEval`: the deterministic policy on held-out references
  (:func:`tuners.rl.heldout_evaluation`) at the same kind of points; ``eval/`` values in the logger,
  ``best_model.zip`` when the mean reward is the best so far.

Checkpoints and evaluations happen at a rollout start, after the previous update: PPO's
rollout buffer is then empty and SAC's gradient steps of the last env step are done, so a
checkpoint holds everything the learner has learnt from its steps. Imports SB3 (heavy): import it
inside functions.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

from . import rl_checkpoint


def _median(xs) -> float:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.median(xs)) if xs else math.nan


def _next_multiple(steps: int, every: int) -> int:
    return (int(steps) // every + 1) * every


class TrainingMonitor(BaseCallback):
    """History, progress lines and the lab's episode metrics every ``every`` env steps (module docstring).

    :param every: env steps (summed over the envs) between points.
    :param history: list to append ``(timesteps, mean episode reward of the last 100 episodes)`` to.
    :param progress: called with a dict at each point (None: silent).
    """

    def __init__(self, every: int, history: list, progress: Callable[[dict], None] | None = None):
        super().__init__()
        self.every, self.history, self.progress = int(every), history, progress
        self._t0 = time.perf_counter()
        self._reset_interval()

    def _reset_interval(self) -> None:
        self._rewards, self._err_a, self._err_b, self._sync, self._margins = [], [], [], [], []
        self._min_margin = None

    def _on_training_start(self) -> None:
        self._next = _next_multiple(self.model.num_timesteps, self.every)

    def _on_step(self) -> bool:
        infos, dones = self.locals.get("infos") or [], self.locals.get("dones")
        for i, info in enumerate(infos):
            if "fast_margin" in info:
                self._margins.append(info["fast_margin"])
                self._min_margin = info.get("min_margin")
            if dones is None or not dones[i]:
                continue
            if "episode" in info:
                self._rewards.append(float(info["episode"]["r"]))
            m = info.get("metrics")
            if m:
                self._err_a.append(m["error_std_nm"]["a"])
                self._err_b.append(m["error_std_nm"]["b"])
                self._sync.append(m["sync_std_nm"])
        if self.num_timesteps >= self._next:
            self._next = _next_multiple(self.num_timesteps, self.every)
            self._point()
        return True

    def _on_training_end(self) -> None:
        # the episodes since the last point, and SB3's values of the last update
        if self._rewards or self._margins:
            self._record()
        self.model.dump_logs()

    def _record(self) -> dict:
        """Record the interval's metrics in the logger and start a new interval; returns them."""
        out = {"episodes": len(self._rewards),
               "interval_mean_episode_reward": float(np.mean(self._rewards)) if self._rewards else math.nan,
               "median_error_std_nm": {"a": _median(self._err_a), "b": _median(self._err_b)},
               "median_sync_std_nm": _median(self._sync),
               "mean_fast_margin": float(np.mean(self._margins)) if self._margins else None}
        lg = self.logger
        lg.record("piezo/episodes", out["episodes"])
        for key, v in (("piezo/mean_episode_reward", out["interval_mean_episode_reward"]),
                       ("piezo/median_error_std_a_nm", out["median_error_std_nm"]["a"]),
                       ("piezo/median_error_std_b_nm", out["median_error_std_nm"]["b"]),
                       ("piezo/median_sync_std_nm", out["median_sync_std_nm"])):
            if math.isfinite(v):
                lg.record(key, v)
        if self._margins:
            lg.record("piezo/mean_fast_margin", out["mean_fast_margin"])
            if self._min_margin is not None:
                lg.record("piezo/below_min_margin", float(np.mean(np.asarray(self._margins) < self._min_margin)))
        self._reset_interval()
        return out

    def _point(self) -> None:
        buf = self.model.ep_info_buffer
        mean_r = float(np.mean([e["r"] for e in buf])) if buf else math.nan
        self.history.append((int(self.num_timesteps), mean_r))
        d = self._record()
        self.model.dump_logs()
        if self.progress:
            self.progress({"timesteps": int(self.num_timesteps), "mean_episode_reward": mean_r,
                           "wall_s": time.perf_counter() - self._t0, **d})


class PeriodicCheckpoint(BaseCallback):
    """A checkpoint every ``every`` env steps (at the first rollout start at or after each multiple)
    and at the end of training, in ``folder``.

    :param manifest: returns the manifest's other fields (settings, history, ...) at save time.
    :param notify: called with a line for each checkpoint written (None: silent).
    """

    def __init__(self, every: int, folder, manifest: Callable[[], dict], notify: Callable[[str], None] | None = None):
        super().__init__()
        self.every, self.folder, self.manifest, self.notify = int(every), Path(folder), manifest, notify
        self.saved: list[tuple[int, str]] = []

    def _on_training_start(self) -> None:
        self._last = int(self.model.num_timesteps)
        self._next = _next_multiple(self._last, self.every)

    def _save(self) -> None:
        steps = int(self.model.num_timesteps)
        path = rl_checkpoint.write_checkpoint(self.model, self.folder, self.manifest())
        self.saved.append((steps, str(path)))
        self._last = steps
        if self.notify:
            self.notify(f"checkpoint {path} ({steps} steps)")

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps >= self._next:
            self._next = _next_multiple(self.model.num_timesteps, self.every)
            self._save()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self.model.num_timesteps > self._last:
            self._save()


class HeldOutEval(BaseCallback):
    """Evaluate the deterministic policy every ``every`` env steps (at rollout starts, and when training
    ends) with ``evaluate(model) -> dict`` (:func:`tuners.rl.heldout_evaluation`'s result); keeps
    ``best_model.zip`` of the highest mean reward in ``folder``.

    :param best: the best evaluation so far (``best_model.json`` of a resumed run) or None.
    """

    def __init__(self, every: int, evaluate: Callable[[object], dict], folder, best: dict | None = None,
                 notify: Callable[[str], None] | None = None):
        super().__init__()
        self.every, self.evaluate, self.folder, self.notify = int(every), evaluate, Path(folder), notify
        self.best = best
        self.results: list[dict] = []

    def _on_training_start(self) -> None:
        self._last = -1
        self._next = _next_multiple(self.model.num_timesteps, self.every)

    def _run(self) -> None:
        steps = int(self.model.num_timesteps)
        t0 = time.perf_counter()
        r = dict(self.evaluate(self.model))
        r["timesteps"], r["eval_s"] = steps, round(time.perf_counter() - t0, 3)
        self.results.append(r)
        self._last = steps
        lg = self.logger
        lg.record("eval/mean_reward", r["mean_reward"])
        for key, v in (("eval/median_error_std_a_nm", r["median_error_std_nm"]["a"]),
                       ("eval/median_error_std_b_nm", r["median_error_std_nm"]["b"]),
                       ("eval/median_sync_std_nm", r["median_sync_std_nm"]),
                       ("eval/min_fast_margin", r["fast_margin"]["min"]),
                       ("eval/mean_fast_margin", r["fast_margin"]["mean"])):
            if v is not None and math.isfinite(v):
                lg.record(key, v)
        new_best = self.best is None or r["mean_reward"] > self.best["mean_reward"]
        if new_best:
            self.best = {k: r[k] for k in ("timesteps", "mean_reward", "median_error_std_nm", "fast_margin",
                                           "n_episodes", "seed")}
            rl_checkpoint.write_best(self.model, self.folder, self.best)
        lg.record("eval/best_mean_reward", self.best["mean_reward"])
        lg.dump(steps)
        if self.notify:
            e, fm = r["median_error_std_nm"], r["fast_margin"]["min"]
            self.notify(f"eval at {steps} steps: mean reward {r['mean_reward']:.4f} on {r['n_episodes']} held-out "
                        f"references (median error std A/B {e['a']:.2f}/{e['b']:.2f} nm"
                        + (f", min fast margin {fm:.3f}" if fm is not None else "") + ")"
                        + ("  new best" if new_best else "") + f"  [{r['eval_s']:.1f} s]")

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps >= self._next:
            self._next = _next_multiple(self.model.num_timesteps, self.every)
            self._run()

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self.model.num_timesteps != self._last:
            self._run()


class _TensorBoard(TensorBoardOutputFormat):
    """SB3's TensorBoard output with ``purge_step``: a resumed run hides the events its killed
    predecessor wrote after the checkpoint it resumes from (``SummaryWriter(purge_step=...)``)."""

    def __init__(self, folder: str, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=folder, purge_step=purge_step)
        self._is_closed = False


def tensorboard_run_dir(log_dir, run_name: str) -> Path:
    """A new run folder ``log_dir/<run_name>_<k>``, k one above the highest there (SB3's naming)."""
    log_dir = Path(log_dir)
    ks = [int(p.name.rsplit("_", 1)[1]) for p in log_dir.glob(f"{run_name}_*")
          if p.is_dir() and p.name.rsplit("_", 1)[1].isdigit() and p.name.rsplit("_", 1)[0] == run_name]
    return log_dir / f"{run_name}_{max(ks, default=0) + 1}"


def silent_logger() -> Logger:
    """An SB3 ``Logger`` with no output and no folder (SB3's default makes a temp folder per ``learn``)."""
    return Logger(folder=None, output_formats=[])


def tensorboard_logger(run_dir, purge_step: int | None = None) -> Logger:
    """An SB3 ``Logger`` that writes TensorBoard event files into ``run_dir`` (and nothing to stdout)."""
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    return Logger(folder=str(run_dir), output_formats=[_TensorBoard(str(run_dir), purge_step)])
