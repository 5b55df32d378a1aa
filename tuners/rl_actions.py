"""The RL's action space: :class:`ActionMap` (residual prior around the thesis's schedule, the Ki
valley coordinate, the squash, the robust-margin penalty of the learner's reward) and its VecEnv wrapper.

Imports :mod:`tuners.rl_envs` only (of the RL's modules); SB3 and the margin inside the functions.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import numpy as np
from .errors import RLError
from .rl_envs import env_config

if TYPE_CHECKING:   # the margin lives with the stability analysis; imported where used (scipy stays lazy)
    from piezo_env.stability import FastMargin

#: priors of the residual action space (``prior=``): name -> gain table file in tuners/data
PRIORS = {"thesis": "thesis_table_7_1.json"}
#: residual maps of the prior: ``add`` = clip(a0 + s·a, -1, 1); ``stretch`` = piecewise linear with
#: -1 -> -1, 0 -> a0, +1 -> +1 (the whole box, no mass piled on its edges by the clip)
RESIDUAL_MAPS = ("add", "stretch")

MARGIN_GAINS = ("kp", "ki", "beta_f", "sync_kp", "sync_ki")  # the gains the robust margin depends on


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


def build_action_map(env_id: str, env_kwargs: dict | None, kwargs: dict | None) -> ActionMap | None:
    """The :class:`ActionMap` of ``kwargs`` for the env (its twin parameters loaded from
    ``env_kwargs["params"]`` if that is a path), or None when ``kwargs`` is empty or sets nothing."""
    if not kwargs:
        return None
    tp = (env_kwargs or {}).get("params")
    if isinstance(tp, str):
        from piezo_env.params import TwinParams

        tp = TwinParams.load(tp)
    amap = ActionMap(env_config(env_id, env_kwargs), params=tp, **dict(kwargs))
    return amap if amap.active else None


def action_map_wrapper(venv, amap: ActionMap):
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
