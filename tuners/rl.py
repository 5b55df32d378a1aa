"""Reinforcement learning of the gains with Stable-Baselines3, exported as a gain table.

:func:`train` trains SAC or PPO on a piezo-stage env over randomised reference frequencies
(default the contextual bandit ``piezo_env/PiezoStageBandit-v0``: one set of gains per
0.5 s sine, f log-uniform in 10-200 Hz) in ``n_envs`` copies (default 8 in the env's native
batched vector env; ``DummyVecEnv``/``SubprocVecEnv`` on request, see docs/ENV.md).
``piezo-lab train`` puts the outer PI (Kp, Ki, β_f) in the action beside the env's five
gains (:func:`default_env_kwargs`). :func:`export_table` runs the deterministic policy at each
breakpoint frequency and records its gains as a :class:`tuners.gaintable.GainTable`;
:func:`evaluate_gains` scores gain sets on the twin with seeded noise, as ``piezo-lab
compare`` does (1 s sines, first 0.1 s unscored). Settings and measured results: docs/RL.md.

Robust stability (``action_map``, ``piezo-lab train --min-margin``): :class:`ActionMap` adds a
penalty to the learner's reward when the robust margin 1/‖T_I‖∞ of the gains (batched,
:class:`piezo_env.stability.FastMargin`) is below the constraint, and can make the action a
residual around the thesis's Table 7-1 schedule (``--prior thesis``); :func:`export_table` checks every row with
the exact ``compute_margins`` and projects rows below the constraint toward the thesis gains.

The policy's weights are exported as a plain ``state_dict`` (``torch.save``). An SB3 model
zip (``model.save``) contains cloudpickle data: load only zips you made yourself.

Heavy imports (torch, SB3) happen inside the functions.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np
from piezo_env.control.gains import GAIN_BOUNDS, OUTER_GAINS
from .errors import RLError

if TYPE_CHECKING:   # the margin lives with the stability analysis; imported where used (scipy stays lazy)
    from piezo_env.stability import FastMargin

DEFAULT_ENV = "piezo_env/PiezoStageBandit-v0"
#: the env ids of this lab (piezo_env.envs.VARIANTS), the only ones a provenance may name
from piezo_env.envs import VARIANTS as _VARIANTS  # noqa: E402  (light: a dict of settings)

LAB_ENV_IDS = frozenset(_VARIANTS)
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
OUTER_RANGES = {k: GAIN_BOUNDS[k][:2] for k in OUTER_GAINS}


def default_env_kwargs(action_gains=DEFAULT_ACTION_GAINS) -> dict:
    """``env_kwargs`` of ``piezo-lab train``: ``action_gains`` and the outer gains' ranges (:data:`OUTER_RANGES`)."""
    ag = tuple(action_gains)
    return {"action_gains": list(ag), "gain_ranges": {k: list(v) for k, v in OUTER_RANGES.items() if k in ag}}



#: priors of the residual action space (``prior=``): name -> gain table file in tuners/data
PRIORS = {"thesis": "thesis_table_7_1.json"}
#: residual maps of the prior: ``add`` = clip(a0 + s·a, -1, 1); ``stretch`` = piecewise linear with
#: -1 -> -1, 0 -> a0, +1 -> +1 (the whole box, no mass piled on its edges by the clip)
RESIDUAL_MAPS = ("add", "stretch")


def _env_config(env_id: str, env_kwargs: dict | None):
    """The env's ``EnvConfig`` (action map, base gains) for ``env_kwargs``, without building a simulator."""
    env = make_env(env_id, env_kwargs)
    try:
        return env.unwrapped.cfg
    finally:
        env.close()


class ActionMap:
    """Policy action → env action, and the robust-margin penalty of the resulting gains.

    * **Residual prior** (``prior="thesis"``): the env action is
      ``clip(a₀(f) + residual_scale · a, −1, 1)`` (``residual_map="add"``) or the piecewise-linear
      map −1 → −1, 0 → a₀(f), +1 → +1 (``"stretch"``: the whole box, and no probability mass piled
      up on the box's edges by the clip, which the ``add`` map puts there: measured, it drove the
      policy to K_A1 = 2, β1 = 0.995, Dp = 0, the edges nearest the thesis's values), a₀(f) the env action of the thesis's Table 7-1
      gains at the observed frequency (``tuners/data/thesis_table_7_1.json``, PCHIP in ln f,
      clamped outside 30-100 Hz; the stair: its lowest row, the 30 Hz row, as the thesis runs
      it). A zero policy output is then the hand-tuned schedule, and SAC's exploration starts
      around a stable, good policy ("RL refines the thesis's schedule"). ``prior=None``: the
      env action is the policy's.
    * **Margin penalty** (``min_margin > 0``): the reward is lowered by
      ``margin_penalty · max(0, 1 − m / (min_margin + margin_slack))`` with m the
      :class:`~piezo_env.stability.FastMargin` of the env action's gains (the margin depends on Kp, Ki, β_f, Dp, Di
      only). ``margin_slack`` keeps the soft optimum above ``min_margin`` itself.
    * **Valley coordinate of the outer integrator** (``ki_gamma=(lo, hi)``): the policy's Ki
      slot holds γ = Ki·β_f/(1 − β_f) [V/µm per tick] in [lo, hi] instead of Ki; the env gets
      Ki = γ(1 − β_f)/β_f. γ is the low-frequency gain of C(z)(1 − F(z)), the part of the
      controller that sees the reference but not the filtered feedback: the first-order
      tracking error at a reference frequency f ≪ (1 − β_f)·5 kHz/2π vanishes when γ·P₀ = 1
      (P₀ the loop's DC gain), so the error has a narrow V-shaped valley along γ ≈ const
      that is diagonal in (Ki, β_f) (measured on the twin: γ* = 0.835-0.87 at 30-100 Hz for
      any β_f, K_A, β1, Kp; docs/RL.md "The valley"). In γ the valley is one axis and moving
      β_f no longer leaves it. The prior's a₀ is mapped into the same coordinate.
    """

    def __init__(self, cfg, prior: str | None = None, residual_scale: float = 1.0, min_margin: float = 0.0,
                 margin_penalty: float = 5.0, margin_slack: float = 0.01, params=None, residual_map: str = "add",
                 ki_gamma: Sequence[float] | None = None, squash: bool = False):
        if prior is not None and prior not in PRIORS:
            raise RLError(f"prior = {prior!r}: one of {sorted(PRIORS)} or None")
        if residual_map not in RESIDUAL_MAPS:
            raise RLError(f"residual_map = {residual_map!r}: one of {RESIDUAL_MAPS}")
        self.residual_map = residual_map
        for name, v, ok in (("residual_scale", residual_scale, lambda x: x > 0),
                            ("min_margin", min_margin, lambda x: 0 <= x < 1),
                            ("margin_penalty", margin_penalty, lambda x: x >= 0),
                            ("margin_slack", margin_slack, lambda x: 0 <= x < 1)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and ok(v)):
                raise RLError(f"{name} = {v!r}: out of range (residual_scale > 0, 0 <= min_margin < 1, "
                              "margin_penalty >= 0, 0 <= margin_slack < 1)")
        self.cfg, self.prior, self.scale = cfg, prior, float(residual_scale)
        self.min_margin, self.penalty_w, self.slack = float(min_margin), float(margin_penalty), float(margin_slack)
        self.base = cfg.base_vector()
        names = ("kp", "ki", "beta_f", "sync_kp", "sync_ki")
        from piezo_env.envs.core import GAIN_SPECS
        from piezo_env.stability import FastMargin

        self._m_idx = [GAIN_SPECS[n][0] for n in names]
        self.fast = FastMargin(params, cfg.base_gains.sync_mode) if self.min_margin > 0 else None
        self.squash = bool(squash)
        self.ki_gamma = None
        if ki_gamma is not None:
            self._init_ki_gamma(ki_gamma)
        if prior is not None:
            self.prior_table = self.prior_gaintable(prior)
            self._a0_stair = np.clip(self.values_to_policy(self.prior_table.gains_at(0.0).vector()[cfg.idx]), -1, 1)

    def _init_ki_gamma(self, ki_gamma) -> None:
        cfg = self.cfg
        try:
            lo, hi = (float(v) for v in ki_gamma)
        except (TypeError, ValueError):
            raise RLError(f"ki_gamma = {ki_gamma!r}: a pair (lo, hi) of γ = Ki·β_f/(1 − β_f) [V/µm per tick]") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise RLError(f"ki_gamma = ({lo}, {hi}): need finite 0 < lo < hi [V/µm per tick]")
        missing = [g for g in ("ki", "beta_f") if g not in cfg.action_gains]
        if missing:
            raise RLError(f"ki_gamma needs ki and beta_f in the action gains; missing {missing}")
        self._ki_j, self._bf_j = cfg.action_gains.index("ki"), cfg.action_gains.index("beta_f")
        b_lo, b_hi = cfg.ranges["beta_f"]
        if b_lo <= 0:
            raise RLError(f"ki_gamma: the beta_f range {cfg.ranges['beta_f']} must be > 0 (Ki = γ(1 − β_f)/β_f)")
        need = (lo * (1 - b_hi) / b_hi, hi * (1 - b_lo) / b_lo)
        k_lo, k_hi = cfg.ranges["ki"]
        if need[0] < k_lo - 1e-12 or need[1] > k_hi + 1e-12:
            raise RLError(f"ki_gamma = ({lo}, {hi}) with beta_f in {cfg.ranges['beta_f']} gives Ki in "
                          f"[{need[0]:.4g}, {need[1]:.4g}] V/µm per tick, outside the env's ki range "
                          f"{cfg.ranges['ki']}: widen it (gain_ranges['ki'], --gain-range ki=LO:HI)")
        self.ki_gamma = (lo, hi)

    def values_to_policy(self, values: np.ndarray) -> np.ndarray:
        """Policy coordinates (before the prior) of gain values [.., n_act]: the env's linear map, with
        the Ki slot as γ (``ki_gamma``)."""
        a = self.cfg.values_to_action(values)
        if self.ki_gamma is not None:
            v = np.asarray(values, np.float64)
            lo, hi = self.ki_gamma
            gam = v[..., self._ki_j] * v[..., self._bf_j] / (1.0 - v[..., self._bf_j])
            a[..., self._ki_j] = 2.0 * (gam - lo) / (hi - lo) - 1.0
        return a

    def policy_to_env(self, p: np.ndarray) -> np.ndarray:
        """Env action of policy coordinates ``p`` [n, n_act] in [-1, 1] (identity without ``ki_gamma``)."""
        if self.ki_gamma is None:
            return p
        cfg, (lo, hi) = self.cfg, self.ki_gamma
        v = cfg.action_to_values(p)
        bf = v[:, self._bf_j]
        v[:, self._ki_j] = (lo + (p[:, self._ki_j] + 1.0) * 0.5 * (hi - lo)) * (1.0 - bf) / bf
        return np.clip(cfg.values_to_action(v), -1.0, 1.0)   # inside by construction (checked ranges)

    @staticmethod
    def prior_gaintable(name: str):
        from pathlib import Path

        from tuners.gaintable import GainTable

        return GainTable.load(Path(__file__).resolve().parent / "data" / PRIORS[name])

    def prior_action(self, obs: np.ndarray) -> np.ndarray:
        """a₀ for observations [n, n_obs] (float64 [n, n_act])."""
        o = np.atleast_2d(np.asarray(obs, np.float64))
        a0 = np.empty((o.shape[0], len(self.cfg.action_gains)))
        for i, x in enumerate(o):
            if x[1] > 0.5:          # the stair flag
                a0[i] = self._a0_stair
            else:                   # obs[0] = log10(f / 10 Hz) / log10(20)
                g = self.prior_table.gains_at(10.0 * 20.0 ** float(x[0])).vector()[self.cfg.idx]
                a0[i] = np.clip(self.values_to_policy(g), -1.0, 1.0)
        return a0

    #: half-width of the learner's action box with ``squash`` (tanh(3) = 0.995)
    SQUASH_BOUND = 3.0

    def learner_action_space(self, env_space):
        """The action space the learner sees: the env's, or Box(−3, 3) with ``squash``."""
        if not self.squash:
            return env_space
        from gymnasium import spaces

        return spaces.Box(-self.SQUASH_BOUND, self.SQUASH_BOUND, env_space.shape, np.float32)

    def env_action(self, obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        a = np.atleast_2d(np.asarray(action, np.float64))
        a = np.tanh(a) if self.squash else a
        if self.prior is None:
            return self.policy_to_env(np.clip(a, -1.0, 1.0)) if (self.ki_gamma is not None or self.squash) else a
        a0, a = self.prior_action(obs), np.clip(a, -1.0, 1.0)
        if self.residual_map == "stretch":    # piecewise linear: -1 -> -1, 0 -> a0, +1 -> +1 (no clipping)
            return self.policy_to_env(np.where(a >= 0, a0 + a * (1.0 - a0), a0 + a * (1.0 + a0)))
        return self.policy_to_env(np.clip(a0 + self.scale * a, -1.0, 1.0))

    def margins(self, env_action: np.ndarray) -> np.ndarray:
        return action_margins(self.cfg, self.fast, env_action)

    def penalty(self, env_action: np.ndarray) -> np.ndarray:
        if self.fast is None or self.penalty_w == 0:
            return np.zeros(np.atleast_2d(env_action).shape[0])
        return self.penalty_of_margins(self.margins(env_action))

    def penalty_of_margins(self, m: np.ndarray) -> np.ndarray:
        """The reward penalty of :class:`~piezo_env.stability.FastMargin` margins ``m`` [n]."""
        return self.penalty_w * np.maximum(0.0, 1.0 - m / (self.min_margin + self.slack))

    @property
    def active(self) -> bool:
        return self.prior is not None or self.ki_gamma is not None or self.squash or (self.fast is not None and self.penalty_w > 0)

    def settings(self) -> dict:
        return {"prior": self.prior, "prior_file": PRIORS.get(self.prior) if self.prior else None,
                "residual_map": self.residual_map if self.prior else None,
                "residual_scale": self.scale if self.prior and self.residual_map == "add" else None,
                "min_margin": self.min_margin,
                "margin_penalty": self.penalty_w if self.min_margin > 0 else None,
                "margin_slack": self.slack if self.min_margin > 0 else None,
                "ki_gamma": list(self.ki_gamma) if self.ki_gamma is not None else None,
                "squash": self.squash}


def action_margins(cfg, fast: FastMargin, env_action: np.ndarray) -> np.ndarray:
    """:class:`~piezo_env.stability.FastMargin` margins [n] of the gains of env actions [n, n_act] (the env's ``cfg`` maps
    them onto its base gains)."""
    from piezo_env.envs.core import GAIN_SPECS

    a = np.clip(np.atleast_2d(env_action), -1.0, 1.0)
    v = np.repeat(cfg.base_vector()[None], a.shape[0], axis=0)
    v[:, cfg.idx] = cfg.action_to_values(a)
    return fast(*(v[:, GAIN_SPECS[n][0]] for n in MARGIN_GAINS))


def _action_map(env_id: str, env_kwargs: dict | None, kwargs: dict | None) -> ActionMap | None:
    """The :class:`ActionMap` of ``kwargs`` for the env (its twin parameters loaded from
    ``env_kwargs["params"]`` if that is a path), or None when ``kwargs`` is empty or sets nothing."""
    if not kwargs:
        return None
    tp = (env_kwargs or {}).get("params")
    if isinstance(tp, str):
        from piezo_env.params import TwinParams

        tp = TwinParams.load(tp)
    amap = ActionMap(_env_config(env_id, env_kwargs), params=tp, **dict(kwargs))
    return amap if amap.active else None


def _ActionMapWrapper(venv, amap: ActionMap):
    """``VecEnvWrapper``: the env gets ``amap.env_action(obs, a)``; the learner's reward is lowered by
    ``amap.penalty``. It sits above the VecMonitor, so the logged episode rewards are the env's own.
    With the margin penalty each env's info gets the :class:`~piezo_env.stability.FastMargin` of the gains it was given
    (``fast_margin``) and the constraint (``min_margin``), for the training metrics."""
    from stable_baselines3.common.vec_env import VecEnvWrapper

    penalised = amap.fast is not None and amap.penalty_w > 0

    class ActionMapWrapper(VecEnvWrapper):
        def __init__(self):
            super().__init__(venv, action_space=amap.learner_action_space(venv.action_space))

        def reset(self):
            self._obs = self.venv.reset()
            return self._obs

        def step_async(self, actions):
            a = amap.env_action(self._obs, actions)
            if penalised:
                self._m = amap.margins(a)
                self._pen = amap.penalty_of_margins(self._m)
            else:
                self._m, self._pen = None, np.zeros(a.shape[0])
            self.venv.step_async(a.astype(np.float32))

        def step_wait(self):
            obs, rew, done, infos = self.venv.step_wait()
            self._obs = obs
            if self._m is not None:
                for i, info in enumerate(infos):
                    info["fast_margin"], info["min_margin"] = float(self._m[i]), amap.min_margin
            return obs, (rew - self._pen).astype(np.float32), done, infos

    return ActionMapWrapper()


def make_env(env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None):
    """One env (``gymnasium.make``); importable in a subprocess (it imports ``piezo_env`` itself)."""
    import gymnasium as gym

    import piezo_env  # noqa: F401  (registers the ids)

    return gym.make(env_id, **_training_kwargs(env_id, env_kwargs))


def _training_kwargs(env_id: str, env_kwargs: dict | None) -> dict:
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
                        **_training_kwargs(env_id, env_kwargs))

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
    :param vec: ``dummy``, ``subproc``, ``native`` (the batched vector env) or ``auto`` (:func:`choose_vec`).
    :param algo_kwargs: overrides of the algorithm's defaults (e.g. ``learning_starts``, ``batch_size``,
        ``n_steps``).
    :param progress: called with a dict every ``progress_every`` timesteps (:class:`tuners.rl_callbacks.TrainingMonitor`).
    :param torch_threads: ``torch.set_num_threads`` (1: deterministic and fastest for these small nets).
    :param reward_scale: the learner sees ``reward_scale · r`` (the logged episode rewards stay unscaled).
    :param action_map: keyword arguments of :class:`ActionMap` (``prior``, ``residual_scale``,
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
        deterministic policy on ``eval_episodes`` held-out references (:func:`heldout_evaluation`, seeds
        ``eval_seed`` + i, those of :func:`validation_reward`); the best mean reward's model is kept as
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

    from .rl_callbacks import (HeldOutEval, PeriodicCheckpoint, TrainingMonitor, tensorboard_logger,
                               tensorboard_run_dir)

    start = int(manifest["timesteps"]) if manifest is not None else 0
    run_seed = _resume_seed(seed, start) if manifest is not None else seed
    torch.set_num_threads(int(torch_threads))
    set_random_seed(run_seed)
    mode = choose_vec(n_envs, env_id) if vec == "auto" else vec
    amap = _action_map(env_id, env_kwargs, action_map)
    venv = make_vec_env(env_id, n_envs, run_seed, mode, env_kwargs)
    if amap is not None:
        venv = _ActionMapWrapper(venv, amap)
    if reward_scale != 1.0:
        venv = _ScaleReward(venv, reward_scale)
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
    cfg = _env_config(env_id, env_kwargs)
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


#: keys of ``ActionMap.settings()`` that are not constructor arguments
_SETTINGS_ONLY = ("prior_file",)


def load_policy(weights, provenance: dict):
    """Rebuild a trained policy from its ``state_dict`` (``--weights``) and the ``provenance`` of the table
    ``piezo-lab train`` wrote with it (``tuner`` rl-sac/rl-ppo, ``env``, ``env_kwargs``, ``algo_kwargs``,
    ``action_map``, ``n_envs``): the same network in a fresh SB3 model, the weights loaded with
    ``torch.load(weights_only=True)`` (no pickle). Returns ``(predict, action_map)`` with ``predict`` =
    ``obs -> deterministic env action`` (as :meth:`TrainResult.predictor`), e.g. to export the policy at
    other breakpoints (``piezo-lab rl-export``).
    """
    import pickle

    import torch
    from stable_baselines3 import PPO, SAC

    tuner = str(provenance.get("tuner", ""))
    algo = tuner.removeprefix("rl-")
    if algo not in ALGOS:
        raise RLError(f"provenance tuner = {tuner!r}: not a table of piezo-lab train (rl-sac or rl-ppo)")
    env_id = provenance.get("env") or DEFAULT_ENV
    # an id from a file is checked against the lab's registry before anything is imported: Gymnasium
    # imports the module of a "module:Env" id on its own
    if not isinstance(env_id, str) or env_id not in LAB_ENV_IDS:
        raise RLError(f"provenance env = {env_id!r}: not an env of this lab (known: {sorted(LAB_ENV_IDS)})")
    if not isinstance(provenance.get("env_kwargs") or {}, dict):
        raise RLError("provenance env_kwargs: expected an object")
    env_kwargs = dict(provenance.get("env_kwargs") or {})
    am = {k: v for k, v in (provenance.get("action_map") or {}).items() if k not in _SETTINGS_ONLY and v is not None}
    amap = _action_map(env_id, env_kwargs, am)
    venv = make_vec_env(env_id, 1, 0, "dummy", env_kwargs)
    if amap is not None:
        venv = _ActionMapWrapper(venv, amap)
    kw = {k: v for k, v in (provenance.get("algo_kwargs") or {}).items() if k == "policy_kwargs"}
    cls = SAC if algo == "sac" else PPO
    try:
        model = cls("MlpPolicy", venv, device="cpu", verbose=0, **kw)
        state = torch.load(weights, map_location="cpu", weights_only=True)
        model.policy.load_state_dict(state)
    except (RuntimeError, KeyError) as e:
        raise RLError(f"{weights}: these weights do not fit the network the provenance describes ({e})") from None
    except (pickle.UnpicklingError, EOFError, ValueError, AttributeError, TypeError) as e:
        raise RLError(f"{weights}: not a plain state_dict of tensors (torch.load weights_only refuses it: "
                      f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    finally:
        venv.close()
    return model_predictor(model, amap), amap


def _json_serialisable(v) -> bool:
    """Does ``json.dumps`` take ``v`` as it is? (a test; :func:`piezo_env.cli.kit.jsonable` converts)"""
    import json

    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


def policy_gains(predict: Callable, freq_hz: float, env_id: str = DEFAULT_ENV, env_kwargs: dict | None = None,
                 amplitude_um: float = 1.2, noise_seed: int = 0, reference: str | None = None):
    """Gains the deterministic policy chooses for a sine of ``freq_hz`` [Hz] (or for ``reference``,
    e.g. ``"stair"``: the observation then carries the stair flag).

    ``predict(obs) -> action``. In a multi-step env the policy runs one episode and the
    gains are the per-gain median over the second half of its steps.
    """
    from piezo_env.control.gains import Gains

    env = make_env(env_id, env_kwargs)
    try:
        opts = ({"reference": reference, "noise_seed": noise_seed} if reference is not None else
                {"frequency_hz": float(freq_hz), "amplitude_um": amplitude_um, "noise_seed": noise_seed})
        obs, info = env.reset(seed=noise_seed, options=opts)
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


def model_predictor(model, action_map: ActionMap | None = None) -> Callable:
    """``obs -> deterministic env action`` of an SB3 model (mapped by ``action_map``'s residual prior, if any)."""
    if action_map is None:
        return lambda obs: model.predict(obs, deterministic=True)[0]
    return lambda obs: action_map.env_action(obs, model.predict(obs, deterministic=True)[0])[0]


MARGIN_GAINS = ("kp", "ki", "beta_f", "sync_kp", "sync_ki")  # the gains the robust margin depends on


def project_to_margin(row, toward, min_margin: float, params=None, iters: int = 14):
    """The point nearest ``row`` on the segment row → ``toward`` (in the margin's gains Kp, Ki, β_f,
    Dp, Di; K_A and β1 kept) whose exact margin (``compute_margins``) is ≥ ``min_margin``.

    :returns: (gains, t, margin) with t ∈ [0, 1] the fraction of the way to ``toward``
        (bisection to 2⁻¹⁴, rounded up, so the result is feasible).
    """
    from piezo_env.control.gains import Gains
    from tuners.gaintable import compute_margins

    a, b = row.as_dict(), toward.as_dict()

    def at(t):
        d = dict(a)
        for k in MARGIN_GAINS:
            d[k] = (1.0 - t) * a[k] + t * b[k]
        return Gains.from_dict(d)

    def m(t):
        return compute_margins([at(t)], params, with_hinf=False)[0][0]

    if m(1.0) < min_margin:
        raise RLError(f"cannot project: the fallback gains {toward} have margin {m(1.0):.4f} < {min_margin}")
    lo, hi = 0.0, 1.0
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        if m(mid) >= min_margin:
            hi = mid
        else:
            lo = mid
    return at(hi), hi, m(hi)


PROJECTIONS = ("nearest", "thesis")


def project_nearest(row, min_margin: float, ranges: dict, params=None, max_rounds: int = 4, iters: int = 14,
                    ki_gamma: Sequence[float] | None = None):
    """The smallest move of ``row`` (in normalised coordinates of the margin's gains) that reaches the
    exact margin ``min_margin``: along the gradient of the margin (central differences of
    ``compute_margins``), the step found by bisection, repeated from the new point if the margin is
    curved (at most ``max_rounds``). K_A and β1 are kept; each gain stays inside ``ranges``.

    This is a safety layer's projection (the nearest feasible gains; it knows nothing of the
    tracking error), the first-order solution of min ‖x − x₀‖ s.t. m(x) ≥ min_margin, with x a
    gain's position in its box scaled to [−1, 1] (``ranges`` = {gain: (lo, hi)}; gains not in
    ``ranges`` are not moved). With ``ki_gamma=(lo, hi)`` the Ki coordinate is γ = Ki·β_f/(1 − β_f) in
    [lo, hi], as the policy of ``ActionMap(ki_gamma=...)`` sees it: the move is then the smallest in the
    agent's own action coordinates.

    :returns: (gains, distance moved in normalised units, margin), or None if no step up to the box's
        size reaches the constraint (the caller falls back to :func:`project_to_margin`).
    """
    from piezo_env.control.gains import Gains
    from tuners.gaintable import compute_margins

    names = [k for k in MARGIN_GAINS if k in ranges]
    gam = ki_gamma is not None and "ki" in names
    rng = {k: (tuple(ki_gamma) if (gam and k == "ki") else tuple(ranges[k])) for k in names}
    lo = np.array([rng[k][0] for k in names], float)
    hi = np.array([rng[k][1] for k in names], float)
    base = row.as_dict()
    coord = dict(base)
    if gam:
        coord["ki"] = base["ki"] * base["beta_f"] / (1.0 - base["beta_f"])

    def gains(x):
        d = dict(base)
        d.update({k: float(v) for k, v in zip(names, lo + (np.clip(x, -1.0, 1.0) + 1.0) * 0.5 * (hi - lo))})
        if gam:                                  # the Ki slot holds γ
            d["ki"] = d["ki"] * (1.0 - d["beta_f"]) / d["beta_f"]
        return Gains.from_dict(d)

    def m(x):
        return compute_margins([gains(x)], params, with_hinf=False)[0][0]

    x0 = 2.0 * (np.array([coord[k] for k in names], float) - lo) / (hi - lo) - 1.0
    x, h = x0.copy(), 1e-3
    for _ in range(max_rounds):
        mx = m(x)
        if mx >= min_margin:
            break
        grad = np.array([(m(x + h * e) - m(x - h * e)) / (2 * h) for e in np.eye(len(names))])
        if not np.all(np.isfinite(grad)) or np.linalg.norm(grad) == 0:
            return None
        d = grad / np.linalg.norm(grad)
        step = 0.05                       # expand until feasible, then bisect
        while m(x + step * d) < min_margin:
            step *= 2.0
            if step > 4.0:
                return None
        a, b = 0.0, step
        for _ in range(iters):
            mid = 0.5 * (a + b)
            if m(x + mid * d) >= min_margin:
                b = mid
            else:
                a = mid
        x = np.clip(x + b * d, -1.0, 1.0)
    if m(x) < min_margin:
        return None
    return gains(x), float(np.linalg.norm(x - x0)), m(x)


def export_table(predict: Callable, breakpoints_hz: Sequence[float] = DEFAULT_BREAKPOINTS, env_id: str = DEFAULT_ENV,
                 env_kwargs: dict | None = None, provenance: dict | None = None, params=None,
                 min_margin: float = 0.0, fallback: Callable[[float], object] | None = None,
                 stair_hz: float | None = None, projection: str = "nearest", ki_gamma: Sequence[float] | None = None):
    """The policy's gains at each breakpoint as a ``GainTable``.

    Rows that the small-gain test finds nominally unstable (margin 0) cannot be in a gain
    table (``tuners.gaintable``); they are left out and listed in
    ``provenance["dropped_unstable_hz"]``. If every row is unstable, :class:`RLError`.

    With ``min_margin > 0`` a row whose exact margin is below it is **projected** (before the
    stability filter) onto the constraint and listed in ``provenance["projected"]`` with its
    margin before: ``projection="nearest"`` (default) takes the smallest move in the policy's
    normalised action coordinates (:func:`project_nearest`, ``distance``), ``"thesis"`` the
    segment to ``fallback(f)`` (default: the thesis's Table 7-1 gains at f, margin 0.236;
    :func:`project_to_margin`, the fraction ``t`` moved), which is also the fallback when the
    nearest step fails. ``ki_gamma``: the policy's γ coordinate of Ki (``ActionMap``), in which the
    nearest move is measured.

    ``stair_hz`` (e.g. 1.0, below the lowest breakpoint): an extra row at that frequency holds the
    gains the policy picks for the thesis stair (stair flag in the observation), as the BO's
    ``--stair-hz`` row; ``gains_at(0)``, which ``piezo-lab compare`` uses for the stair, is then that row.
    """
    from tuners.gaintable import GainTable, compute_margins

    bps = [float(f) for f in breakpoints_hz]
    rows = [policy_gains(predict, f, env_id, env_kwargs) for f in bps]
    prov = dict(provenance or {})
    if stair_hz is not None:
        if not (0 < stair_hz < bps[0]):
            raise RLError(f"stair_hz = {stair_hz}: must be in (0, {bps[0]}) Hz, below the lowest breakpoint")
        bps = [float(stair_hz)] + bps
        rows = [policy_gains(predict, 0.0, env_id, env_kwargs, reference="stair")] + rows
        prov["stair_row"] = f"the {stair_hz:g} Hz row is the policy's gains for the thesis stair (stair flag set)"
    margins, hinf = compute_margins(rows, params)
    prov.setdefault("tuner", "rl")
    if min_margin > 0:
        if projection not in PROJECTIONS:
            raise RLError(f"projection = {projection!r}: one of {PROJECTIONS}")
        if fallback is None:
            fallback = ActionMap.prior_gaintable("thesis").gains_at
        ranges = _env_config(env_id, env_kwargs).ranges if projection == "nearest" else None
        projected = {}
        for i, f in enumerate(bps):
            if margins[i] < min_margin:
                near = (project_nearest(rows[i], min_margin, ranges, params, ki_gamma=ki_gamma)
                        if ranges is not None else None)
                if near is not None:
                    g, dist, m = near
                    projected[f"{f:g}"] = {"margin_before": round(margins[i], 5), "method": "nearest",
                                           "distance": round(dist, 5), "margin_after": round(m, 5)}
                else:
                    g, t, m = project_to_margin(rows[i], fallback(f), min_margin, params)
                    projected[f"{f:g}"] = {"margin_before": round(margins[i], 5), "method": "thesis", "t": t,
                                           "margin_after": round(m, 5)}
                rows[i] = g
        if projected:
            margins, hinf = compute_margins(rows, params)
        prov["min_margin"] = min_margin
        prov["projection"] = projection
        prov["projected"] = projected
    keep = [i for i, m in enumerate(margins) if m > 0]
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
                        **_training_kwargs(env_id, env_kwargs))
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
