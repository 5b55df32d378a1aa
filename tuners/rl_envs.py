"""The RL's envs: one env, SB3 vector envs of several (Dummy, Subproc, the env's native batched one) and
the env settings of ``piezo-lab train``. The bottom of the RL's modules (:mod:`tuners.rl` is their face).

Heavy imports (Gymnasium's envs, SB3) happen inside the functions.
"""

from __future__ import annotations

import math

import numpy as np
from piezo_env.control.gains import GAIN_BOUNDS, OUTER_GAINS
from piezo_env.envs import VARIANTS as _VARIANTS  # light: a dict of settings
from .errors import RLError

DEFAULT_ENV = "piezo_env/PiezoStageBandit-v0"
#: the env ids of this lab (piezo_env.envs.VARIANTS), the only ones a provenance may name
LAB_ENV_IDS = frozenset(_VARIANTS)

VEC_MODES = ("auto", "dummy", "subproc", "native")

#: gains in the action of ``piezo-lab train``: the env's default five (K_A0, K_A1, β1, Dp, Di) plus
#: the outer PI and F(z) (Kp, Ki, β_f). On the twin the outer gains matter (at 30 Hz the BO table's
#: inner gains with the thesis's outer PI lose 14-40 % of its gain), so the RL searches them too, in
#: the Bayesian optimisation's narrow box (``tuners.bo.OUTER_SPACE``: the error has a sharp valley in Ki).
DEFAULT_ACTION_GAINS = ("k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki", "kp", "ki", "beta_f")
OUTER_RANGES = {k: GAIN_BOUNDS[k][:2] for k in OUTER_GAINS}


def default_env_kwargs(action_gains=DEFAULT_ACTION_GAINS) -> dict:
    """``env_kwargs`` of ``piezo-lab train``: ``action_gains`` and the outer gains' ranges (:data:`OUTER_RANGES`)."""
    ag = tuple(action_gains)
    return {"action_gains": list(ag), "gain_ranges": {k: list(v) for k, v in OUTER_RANGES.items() if k in ag}}


def env_config(env_id: str, env_kwargs: dict | None):
    """The env's ``EnvConfig`` (action map, base gains) for ``env_kwargs``, without building a simulator."""
    env = make_env(env_id, env_kwargs)
    try:
        return env.unwrapped.cfg
    finally:
        env.close()


def make_env(env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None):
    """One env (``gymnasium.make``); importable in a subprocess (it imports ``piezo_env`` itself)."""
    import gymnasium as gym

    import piezo_env  # noqa: F401  (registers the ids)

    return gym.make(env_id, **training_kwargs(env_id, env_kwargs))


def training_kwargs(env_id: str, env_kwargs: dict | None) -> dict:
    """``env_kwargs`` for a learner's env: the lab's envs without ``info["robust_margin"]`` unless
    asked for (the exact margin costs ~4 ms for each new gain set, i.e. every step of a learner;
    the margin penalty uses :class:`~piezo_env.stability.FastMargin` instead)."""
    from piezo_env.envs import VARIANTS

    kw = dict(env_kwargs or {})
    if env_id in VARIANTS:
        kw.setdefault("robust_margin", False)
    return kw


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

    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="vector_entry_point",
                        **training_kwargs(env_id, env_kwargs))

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
                infos[i]["metrics"] = _final_metrics(info["final_info"], i)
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


def _final_metrics(final_info: dict, i: int) -> dict:
    """The metrics of stage ``i``'s last decision period from the vector env's ``final_info``, in the
    single env's ``info["metrics"]`` layout (error and sync std [nm], NaN as None)."""
    def num(key):
        v = float(final_info[key][i])
        return v if math.isfinite(v) else None

    return {"error_std_nm": {"a": num("error_std_nm_a"), "b": num("error_std_nm_b")},
            "sync_std_nm": num("sync_std_nm"), "diverged": bool(final_info["diverged"][i])}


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


def scale_reward(venv, scale: float):
    """``VecEnvWrapper`` multiplying rewards by ``scale`` (above the VecMonitor: logs stay unscaled)."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class ScaleReward(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            return obs, (rew * scale).astype(np.float32), done, infos

    return ScaleReward(venv)
