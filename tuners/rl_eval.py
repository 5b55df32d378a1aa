"""Scores of the RL's gains and policies: :func:`evaluate_gains` (the comparison's sines, through
``piezo_env.evaluation.evaluate``), :func:`validation_reward` and :func:`heldout_evaluation` (the
training task's held-out references), and :func:`vec_throughput` (env steps/s of a VecEnv).

Imports :mod:`tuners.rl_envs` only (of the RL's modules).
"""

from __future__ import annotations

import math
import time
from typing import Callable, Sequence

import numpy as np
from .errors import RLError
from .rl_envs import DEFAULT_ENV, LAB_ENV_IDS, make_env, make_vec_env, training_kwargs


def evaluate_gains(gains_at: Callable[[float], object], freqs_hz: Sequence[float], seeds: Sequence[int] = (0, 1, 2),
                   duration_s: float = 1.0, params=None) -> dict:
    """Error std per laser path and sync std [nm], averaged over noise ``seeds``, for a sine at each frequency
    (``piezo_env.evaluation.evaluate``, one kernel batch per frequency).

    :param gains_at: ``freq_hz -> Gains`` (e.g. ``GainTable.gains_at`` or ``baselines.policy.thesis_gains_at``).
    """
    from piezo_env import Simulator, references
    from piezo_env.evaluation import evaluate

    freqs = [float(f) for f in freqs_hz]
    refs = [references.sine(f, duration_s) for f in freqs]
    out = {}
    for f, [sr] in zip(freqs, evaluate(Simulator(params), refs, [gains_at(f) for f in freqs], seeds)):
        m = sr.metrics
        out[f] = {"error_std_nm": m["error_std_nm"], "sync_std_nm": m["sync_std_nm"], "diverged": m["diverged"],
                  "gains": sr.gains.as_dict()}
    return out


def validation_reward(gains_at: Callable[[float], object], env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None,
                      n_episodes: int = 400, seed: int = 1000) -> float:
    """Mean bandit reward of a gain schedule on the env's own reference distribution (the training task).

    Episode i is ``reset(seed=seed + i)`` (reference, amplitude and noise drawn by the env; seeds apart from
    the training envs' 0..n_envs−1 and from the evaluation's noise seeds 0-2), the action is the gains
    ``gains_at(f)`` of the drawn frequency (0 for the stair). A score to pick among training seeds
    without looking at the comparison's references (docs/RL.md).
    """
    from piezo_env.control.gains import GainError

    env = make_env(env_id, env_kwargs)
    cfg = env.unwrapped.cfg
    rewards = []
    try:
        for i in range(int(n_episodes)):
            _, info = env.reset(seed=int(seed) + i)
            try:
                a = cfg.gains_to_action(gains_at(float(info["frequency_hz"])))
            except GainError as e:
                raise RLError(f"validation_reward: {e}") from None
            rewards.append(float(env.step(a)[1]))
    finally:
        env.close()
    return float(np.mean(rewards))


def heldout_evaluation(predict: Callable, env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None,
                       n_episodes: int = 400, seed: int = 1000, margins: Callable | None = None) -> dict:
    """A policy on the held-out references of :func:`validation_reward` (the training task's distribution):
    episode i is the env reset with seed ``seed + i``, here all ``n_episodes`` at once as the stages of
    the env's native vector env (its stage i reproduces the single env reset with that seed, bit for
    bit), each run to the end of its first episode.

    :param predict: batched policy, observations [n, n_obs] -> env actions [n, n_act] (deterministic).
    :param margins: env actions [n, n_act] -> :class:`~piezo_env.stability.FastMargin` margins [n] of their gains, or None.
    :returns: ``mean_reward`` (the mean episode return, the env's reward: for the bandit exactly
        :func:`validation_reward` of the policy's gains), ``median_error_std_nm`` {"a", "b"} and
        ``median_sync_std_nm`` [nm] of each episode's last decision period (NaN-free medians),
        ``fast_margin`` {"mean", "min"} of every gain set the policy chose ([1]; None without ``margins``),
        ``diverged`` (episodes), ``n_episodes``, ``seed``.
    """
    import gymnasium as gym

    import piezo_env  # noqa: F401  (registers the ids)

    if env_id not in LAB_ENV_IDS:
        raise RLError(f"heldout_evaluation: {env_id!r} is not an env of this lab ({sorted(LAB_ENV_IDS)})")
    n = int(n_episodes)
    venv = gym.make_vec(env_id, num_envs=n, vectorization_mode="vector_entry_point",
                        **training_kwargs(env_id, env_kwargs))
    ret, done = np.zeros(n), np.zeros(n, bool)
    err_a, err_b, sync = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    diverged = np.zeros(n, bool)
    ms = []
    try:
        obs, _ = venv.reset(seed=int(seed))
        while not done.all():
            a = np.asarray(predict(obs), np.float64)
            if margins is not None:
                ms.append(np.asarray(margins(a[~done]), float))
            obs, rew, term, trunc, info = venv.step(a)
            live = ~done
            ret[live] += rew[live]
            end = live & (term | trunc)
            if end.any():
                fi = info["final_info"]
                err_a[end], err_b[end] = fi["error_std_nm_a"][end], fi["error_std_nm_b"][end]
                sync[end], diverged[end] = fi["sync_std_nm"][end], fi["diverged"][end]
            done |= end
    finally:
        venv.close()

    def med(x):
        x = x[np.isfinite(x)]
        return float(np.median(x)) if x.size else math.nan

    m = np.concatenate(ms) if ms else None
    return {"mean_reward": float(np.mean(ret)), "median_error_std_nm": {"a": med(err_a), "b": med(err_b)},
            "median_sync_std_nm": med(sync),
            "fast_margin": {"mean": float(np.mean(m)), "min": float(np.min(m))} if m is not None and m.size else
            {"mean": None, "min": None},
            "diverged": int(diverged.sum()), "n_episodes": n, "seed": int(seed)}


def vec_throughput(env_id: str = DEFAULT_ENV, n_envs: int = 2, vec: str = "dummy", seconds: float = 3.0,
                   seed: int = 0) -> float:
    """Env steps per second (summed over envs) of random actions through an SB3 VecEnv (no learning)."""
    venv = make_vec_env(env_id, n_envs, seed, vec)
    try:
        venv.reset()
        rng = np.random.default_rng(seed)
        shape = (n_envs,) + venv.action_space.shape
        n = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            venv.step(rng.uniform(-1, 1, shape).astype(np.float32))
            n += n_envs
        return n / (time.perf_counter() - t0)
    finally:
        venv.close()
