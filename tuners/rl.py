"""Reinforcement learning of the gains with Stable-Baselines3 (issue 4 §5), exported as a gain table.

:func:`train` trains SAC or PPO on a piezo-stage env over randomised reference frequencies
(default the contextual bandit ``piezo_env/PiezoStageBandit-v0``: one set of gains per
0.5 s sine, f log-uniform in 10-200 Hz) in ``n_envs`` copies (default 8 in the env's native
batched vector env; ``DummyVecEnv``/``SubprocVecEnv`` on request, see docs/ENV.md).
``piezo-lab train`` puts the outer PI (Kp, Ki, β_f) in the action beside the env's five
gains (:func:`default_env_kwargs`). :func:`export_table` runs the deterministic policy at each
breakpoint frequency and records its gains as a :class:`tuners.gaintable.GainTable`;
:func:`evaluate_gains` scores gain sets on the twin with seeded noise, as ``piezo-lab
compare`` does (1 s sines, first 0.1 s unscored). Settings and measured results: docs/RL.md.

The policy's weights are exported as a plain ``state_dict`` (``torch.save``). An SB3 model
zip (``model.save``) contains cloudpickle data: load only zips you made yourself.

Heavy imports (torch, SB3) happen inside the functions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

DEFAULT_ENV = "piezo_env/PiezoStageBandit-v0"
DEFAULT_BREAKPOINTS = (10.0, 20.0, 30.0, 50.0, 70.0, 100.0, 150.0, 200.0)
ALGOS = ("sac", "ppo")
VEC_MODES = ("auto", "dummy", "subproc", "native")
#: envs of ``piezo-lab train`` (native batched vector env): SAC's gradient step per vector step is
#: then shared by 8 env steps (docs/RL.md, settings table)
DEFAULT_N_ENVS = 8
#: gains in the action of ``piezo-lab train``: the env's default five (K_A0, K_A1, β1, Dp, Di) plus
#: the outer PI and F(z) (Kp, Ki, β_f). On the twin the outer gains matter (at 30 Hz the BO table's
#: inner gains with the thesis's outer PI lose 14-40 % of its gain), so the RL searches them too, in
#: the Bayesian optimisation's narrow box (``tuners.bo.OUTER_SPACE``: the error has a sharp valley in Ki).
DEFAULT_ACTION_GAINS = ("k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki", "kp", "ki", "beta_f")
OUTER_RANGES = {"kp": (0.4, 1.5), "ki": (0.15, 0.35), "beta_f": (0.6, 0.9)}


def default_env_kwargs(action_gains=DEFAULT_ACTION_GAINS) -> dict:
    """``env_kwargs`` of ``piezo-lab train``: ``action_gains`` and the outer gains' ranges (:data:`OUTER_RANGES`)."""
    ag = tuple(action_gains)
    return {"action_gains": list(ag), "gain_ranges": {k: list(v) for k, v in OUTER_RANGES.items() if k in ag}}


class RLError(ValueError):
    """Bad RL settings; the message names the option."""


def make_env(env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None):
    """One env (``gymnasium.make``); importable in a subprocess (it imports ``piezo_env`` itself)."""
    import gymnasium as gym

    import piezo_env  # noqa: F401  (registers the ids)

    return gym.make(env_id, **(env_kwargs or {}))


class _EnvFactory:
    """A picklable env constructor for SubprocVecEnv (a lambda is not)."""

    def __init__(self, env_id: str, env_kwargs: dict | None):
        self.env_id, self.env_kwargs = env_id, dict(env_kwargs or {})

    def __call__(self):
        return make_env(self.env_id, self.env_kwargs)


def native_vec_env(env_id: str = DEFAULT_ENV, n_envs: int = 1, seed: int = 0, env_kwargs: dict | None = None):
    """The env's own batched ``PiezoStageVectorEnv`` (one kernel call per step) as an SB3 VecEnv
    (``VecMonitor``-wrapped). Both use same-step autoreset, so the final observation goes to
    ``info["terminal_observation"]`` as SB3 expects; stage i is seeded ``seed + i`` like
    ``make_vec_env``'s i-th env."""
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnv, VecMonitor

    import piezo_env  # noqa: F401

    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point", **(env_kwargs or {}))

    class NativeVecEnv(VecEnv):
        def __init__(self):
            super().__init__(n_envs, venv.single_observation_space, venv.single_action_space)
            self._actions = None

        def reset(self):
            seeds = self._seeds if all(s is not None for s in self._seeds) else None
            obs, _ = venv.reset(seed=seeds)
            self._reset_seeds()
            self._reset_options()
            return obs

        def step_async(self, actions):
            self._actions = actions

        def step_wait(self):
            obs, rew, term, trunc, info = venv.step(self._actions)
            infos = [{} for _ in range(self.num_envs)]
            for i in np.flatnonzero(term | trunc):
                infos[i]["terminal_observation"] = info["final_obs"][i]
                infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
            return obs, rew.astype(np.float32), term | trunc, infos

        def close(self):
            venv.close()

        def get_attr(self, attr_name, indices=None):
            return [getattr(venv, attr_name)] * len(self._get_indices(indices))

        def set_attr(self, attr_name, value, indices=None):
            setattr(venv, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            raise NotImplementedError("the native vector env has no per-env methods")

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._get_indices(indices))

    out = NativeVecEnv()
    out.seed(seed)
    return VecMonitor(out)


def make_vec_env(env_id: str = DEFAULT_ENV, n_envs: int = 1, seed: int = 0, vec: str = "dummy",
                 env_kwargs: dict | None = None):
    """An SB3 VecEnv of ``n_envs`` Monitor-wrapped envs seeded ``seed + i``.

    :param vec: ``dummy`` (one process), ``subproc`` (one process per env, ``forkserver``) or
        ``native`` (the batched ``PiezoStageVectorEnv``, :func:`native_vec_env`).
    """
    from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if vec == "native":
        return native_vec_env(env_id, n_envs, seed, env_kwargs)
    if vec not in ("dummy", "subproc"):
        raise RLError(f"vec = {vec!r}: dummy, subproc or native")
    cls = SubprocVecEnv if vec == "subproc" and n_envs > 1 else DummyVecEnv
    return sb3_make_vec_env(_EnvFactory(env_id, env_kwargs), n_envs=n_envs, seed=seed, vec_env_cls=cls)


def choose_vec(n_envs: int, env_id: str) -> str:
    """``auto``: the env's native batched vector env for several envs of a ``piezo_env/`` id, else DummyVecEnv.

    Measured here (2 cores shared with other jobs, SB3 VecEnv, random actions; docs/ENV.md):
    SubprocVecEnv was slower than DummyVecEnv for every env and n_envs tried (an env step,
    0.3-1.5 ms, is close to the inter-process round trip and the learner needs a core too);
    the native vector env (one kernel call for all stages) was 1-10x faster than DummyVecEnv
    (20 ms env, 8 envs: 3321 vs 592 steps/s; bandit, 8 envs: 524 vs 146, under load).
    """
    if n_envs > 1 and env_id.startswith("piezo_env/"):
        return "native"
    return "dummy"


def _ScaleReward(venv, scale: float):
    """``VecEnvWrapper`` multiplying rewards by ``scale`` (above the VecMonitor: logs stay unscaled)."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ScaleReward(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            return obs, (rew * scale).astype(np.float32), done, infos

    return ScaleReward(venv)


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

    @property
    def steps_per_s(self) -> float:
        return self.timesteps / self.wall_s if self.wall_s > 0 else math.nan


def _progress_callback(progress: Callable[[dict], None] | None, every: int, history: list):
    from stable_baselines3.common.callbacks import BaseCallback

    class Progress(BaseCallback):
        def __init__(self):
            super().__init__()
            self._next = every
            self._t0 = time.perf_counter()

        def _on_step(self) -> bool:
            if self.num_timesteps >= self._next:
                self._next += every
                buf = self.model.ep_info_buffer
                mean_r = float(np.mean([e["r"] for e in buf])) if buf else math.nan
                history.append((int(self.num_timesteps), mean_r))
                if progress:
                    progress({"timesteps": int(self.num_timesteps), "mean_episode_reward": mean_r,
                              "wall_s": time.perf_counter() - self._t0})
            return True

    return Progress()


def train(algo: str = "sac", timesteps: int = 5000, seed: int = 0, n_envs: int = DEFAULT_N_ENVS, vec: str = "auto",
          env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None, algo_kwargs: dict | None = None,
          progress: Callable[[dict], None] | None = None, progress_every: int = 500,
          torch_threads: int = 1, reward_scale: float = 1.0) -> TrainResult:
    """Train an SB3 agent on the piezo-stage env.

    :param algo: ``sac`` (default; off-policy, sample-efficient on the bandit) or ``ppo``.
    :param timesteps: env steps in total (over all ``n_envs``); one bandit step = one 0.5 s reference.
    :param seed: seeds SB3/torch (``set_random_seed``) and the envs (``seed + i``): the same seed,
        settings and machine give the same policy (with ``torch_threads=1``).
    :param n_envs: parallel env copies (default :data:`DEFAULT_N_ENVS`, as `piezo-lab train`).
    :param vec: ``dummy``, ``subproc``, ``native`` (the batched vector env) or ``auto`` (:func:`choose_vec`).
    :param algo_kwargs: overrides of the algorithm's defaults (e.g. ``learning_starts``, ``batch_size``,
        ``n_steps``).
    :param progress: called with a dict every ``progress_every`` timesteps.
    :param torch_threads: ``torch.set_num_threads`` (1: deterministic and fastest for these small nets).
    :param reward_scale: the learner sees ``reward_scale · r`` (the logged episode rewards stay unscaled).
    """
    if algo not in ALGOS:
        raise RLError(f"algo = {algo!r}: one of {ALGOS}")
    if not (isinstance(timesteps, (int, np.integer)) and timesteps >= 1):
        raise RLError(f"timesteps = {timesteps!r}: a positive integer")
    if not (isinstance(n_envs, (int, np.integer)) and n_envs >= 1):
        raise RLError(f"n_envs = {n_envs!r}: a positive integer")
    if vec not in VEC_MODES:
        raise RLError(f"vec = {vec!r}: one of {VEC_MODES}")
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.utils import set_random_seed

    torch.set_num_threads(int(torch_threads))
    set_random_seed(seed)
    mode = choose_vec(n_envs, env_id) if vec == "auto" else vec
    if not (math.isfinite(reward_scale) and reward_scale > 0):
        raise RLError(f"reward_scale = {reward_scale!r}: a finite number > 0")
    venv = make_vec_env(env_id, n_envs, seed, mode, env_kwargs)
    if reward_scale != 1.0:
        venv = _ScaleReward(venv, reward_scale)
    kw = dict(algo_kwargs or {})
    if algo == "sac":
        # measured settings (docs/RL.md): SB3's lr 3e-4 barely moved the policy in 20k bandit steps;
        # one gradient step per vector step of n_envs envs; gamma 0 = the bandit's one-step episodes
        kw.setdefault("learning_starts", min(1000, max(timesteps // 5, 10)))
        kw.setdefault("learning_rate", 1e-3)
        kw.setdefault("batch_size", 256)
        kw.setdefault("gamma", 0.0 if "Bandit" in env_id else 0.9)
        model = SAC("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kw)
    else:
        kw.setdefault("n_steps", max(8, min(256, timesteps // max(n_envs, 1))))
        kw.setdefault("batch_size", max(min(64, kw["n_steps"] * n_envs), kw["n_steps"] * n_envs // 16))
        kw.setdefault("gamma", 0.0 if "Bandit" in env_id else 0.9)
        model = PPO("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kw)
    history: list = []
    t0 = time.perf_counter()
    try:
        model.learn(total_timesteps=int(timesteps), callback=_progress_callback(progress, progress_every, history))
    finally:
        venv.close()
    wall = time.perf_counter() - t0
    return TrainResult(model, algo, seed, int(timesteps), wall, env_id, dict(env_kwargs or {}), n_envs, mode, history,
                       {k: v for k, v in kw.items() if _jsonable(v)})


def _jsonable(v) -> bool:
    import json

    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


def policy_gains(predict: Callable, freq_hz: float, env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None,
                 amplitude_um: float = 1.2, noise_seed: int = 0):
    """Gains the deterministic policy chooses for a sine of ``freq_hz`` [Hz].

    ``predict(obs) -> action``. In a multi-step env the policy runs one episode and the
    gains are the per-gain median over the second half of its steps.
    """
    from piezo_env.control.gains import Gains

    env = make_env(env_id, env_kwargs)
    try:
        obs, info = env.reset(seed=noise_seed, options={"frequency_hz": float(freq_hz), "amplitude_um": amplitude_um,
                                                        "noise_seed": noise_seed})
        rows = []
        while True:
            obs, _, te, tr, info = env.step(predict(obs))
            rows.append(info["gains"])
            if te or tr:
                break
    finally:
        env.close()
    half = rows[len(rows) // 2:]
    out = dict(half[-1])
    for k in ("kp", "ki", "beta_f", "k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki"):
        out[k] = float(np.median([r[k] for r in half]))
    return Gains.from_dict(out)


def model_predictor(model) -> Callable:
    """``obs -> deterministic action`` of an SB3 model."""
    return lambda obs: model.predict(obs, deterministic=True)[0]


def export_table(predict: Callable, breakpoints_hz: Sequence[float] = DEFAULT_BREAKPOINTS, env_id: str = DEFAULT_ENV,
                 env_kwargs: dict | None = None, provenance: dict | None = None, params=None):
    """The policy's gains at each breakpoint as a ``GainTable``.

    Rows that the small-gain test finds nominally unstable (margin 0) cannot be in a gain
    table (``tuners.gaintable``); they are left out and listed in
    ``provenance["dropped_unstable_hz"]``. If every row is unstable, :class:`RLError`.
    """
    from tuners.gaintable import GainTable, compute_margins

    bps = [float(f) for f in breakpoints_hz]
    rows = [policy_gains(predict, f, env_id, env_kwargs) for f in bps]
    margins, hinf = compute_margins(rows, params)
    keep = [i for i, m in enumerate(margins) if m > 0]
    prov = dict(provenance or {})
    prov.setdefault("tuner", "rl")
    prov["dropped_unstable_hz"] = [bps[i] for i in range(len(bps)) if i not in keep]
    if params is not None:
        prov.setdefault("params_digest", params.digest())
    if not keep:
        raise RLError(f"every breakpoint's gains are nominally unstable (small-gain test): {bps} Hz")
    sync_mode = rows[0].sync_mode
    return GainTable([bps[i] for i in keep], [rows[i] for i in keep], sync_mode, prov,
                     [margins[i] for i in keep], hinf=[hinf[i] for i in keep])


def evaluate_gains(gains_at: Callable[[float], object], freqs_hz: Sequence[float], seeds: Sequence[int] = (0, 1, 2),
                   duration_s: float = 1.0, params=None) -> dict:
    """Error std per laser path and sync std [nm], averaged over noise ``seeds``, for a sine at each frequency.

    :param gains_at: ``freq_hz -> Gains`` (e.g. ``GainTable.gains_at`` or ``baselines.policy.thesis_gains_at``).
    """
    from piezo_env import Simulator, references

    sim = Simulator(params)
    out = {}
    for f in freqs_hz:
        ref = references.sine(float(f), duration_s)
        g = gains_at(float(f))
        ms = [r.metrics for r in sim.run_batch([ref] * len(seeds), [g] * len(seeds), list(seeds))]
        out[float(f)] = {"error_std_nm": {p: float(np.mean([m["error_std_nm"][p] for m in ms])) for p in "ab"},
                         "sync_std_nm": float(np.mean([m["sync_std_nm"] for m in ms])),
                         "diverged": any(m["diverged"] for m in ms), "gains": g.as_dict()}
    return out


def save_weights(model, path) -> str:
    """``torch.save(model.policy.state_dict(), path)``: plain tensors, no pickled classes."""
    import torch
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save(model.policy.state_dict(), p)
    return str(p)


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
