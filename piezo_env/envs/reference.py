"""The envs' step as it was implemented before the compiled step: the reference (an oracle, as
``loop/reference.py`` is the kernel's), not used by the envs.

NumPy, one call per array operation, per-period copies of the reference, noise and mask into a
:class:`~piezo_env.loop.batch.KernelBatch`: the implementation of commit 268d43b
(``envs/core.py``'s ``EnvConfig.observe``, ``EnvConfig.reward`` and ``merge_accumulators``,
``envs/episode.py``'s ``StageBatch.advance``, ``envs/piezo_stage.py``'s ``_Stages`` and the
single env's ``info``), frozen on purpose. The reference draws and the configuration come from
the package (``EnvConfig``, ``Simulator``), which the compiled step did not change.

``tests/test_env_speed.py`` compares :mod:`piezo_env.envs.step_kernel` with it bit for bit on fixed
seeds, and ``scripts/bench_env.py`` times both in one process (:class:`ReferenceEnv`,
:func:`reference_vector_step`).
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from .. import layout as L
from ..control.controller import CS_F1_0, CS_F1_1, CS_INTEG, CS_SYNC
from ..control.gains import Gains
from .core import LOG_CAP, N_OBS_FIXED
from ..loop.batch import KernelBatch
from ..metrics import new_accumulators, summarize

_CHUNK_COLS = np.array([i for i in range(L.NM) if i not in (L.M_STATUS, L.M_STOP_TICK)])
MERGE_SUM = [L.M_N, L.M_SA, L.M_SA2, L.M_SB, L.M_SB2, L.M_SS, L.M_SS2, L.M_U0SQ, L.M_U1SQ, L.M_AO_CLIP,
             L.M_AMP_HIT, L.M_AI_CLIP, L.M_TRAVEL, L.M_TICKS]
MERGE_MIN = [L.M_MINA, L.M_MINB, L.M_MINS]
MERGE_MAX = [L.M_MAXA, L.M_MAXB, L.M_MAXS]


def _log_nm(x_um):
    with np.errstate(invalid="ignore", over="ignore"):
        return np.fmin(np.log10(1.0 + 1e3 * np.abs(x_um)), LOG_CAP)


def observe(cfg, m, ticks, freq, amp, ema, progress, cs, fs, obs_p, action):
    n = m.shape[0]
    o = np.zeros((n, cfg.n_obs))
    stair = freq <= 0
    with np.errstate(divide="ignore", invalid="ignore"):
        o[:, 0] = np.where(stair, -1.0, np.log10(np.maximum(freq, 1e-3) / 10.0) / math.log10(20.0))
        o[:, 1] = stair
        o[:, 2] = amp
        nm = m[:, L.M_N]
        has = nm > 0
        safe = np.where(has, nm, 1.0)
        for col, (s, s2) in ((3, (L.M_SA, L.M_SA2)), (4, (L.M_SB, L.M_SB2)), (7, (L.M_SS, L.M_SS2))):
            mean = m[:, s] / safe
            var = np.maximum(m[:, s2] / safe - mean * mean, 0.0)
            o[:, col] = np.where(has, _log_nm(np.sqrt(var)), 0.0)
        for col, (lo_, hi_) in ((5, (L.M_MINA, L.M_MAXA)), (6, (L.M_MINB, L.M_MAXB)), (8, (L.M_MINS, L.M_MAXS))):
            o[:, col] = np.where(has, _log_nm(np.maximum(np.abs(m[:, lo_]), np.abs(m[:, hi_]))), 0.0)
        o[:, 9] = np.where(has, np.sqrt(m[:, L.M_U0SQ] / safe), 0.0)
        o[:, 10] = np.where(has, np.sqrt(m[:, L.M_U1SQ] / safe), 0.0)
        o[:, 11] = np.where(ticks > 0, m[:, L.M_AMP_HIT] / (2.0 * np.maximum(ticks, 1)), 0.0)
        o[:, 12] = ema
        o[:, 13] = np.where(ticks > 0, nm / np.maximum(ticks, 1), 0.0)
        o[:, 14] = progress
        o[:, 15] = cs[:, CS_INTEG]
        o[:, 16] = cs[:, CS_SYNC]
        o[:, 17] = cs[:, CS_F1_0]
        o[:, 18] = cs[:, CS_F1_1]
        for i in range(2):
            y = fs[:, L.FS_MECH + 6 * i] + fs[:, L.FS_MECH + 6 * i + 3]
            ve = fs[:, L.FS_VE + i]
            o[:, 19 + i] = ((obs_p[1] * ve - obs_p[2] * y) / obs_p[0] + ve) * L.INV_REF_GAIN
    o[:, N_OBS_FIXED:] = action
    lo, hi = cfg.obs_bounds()
    o[~np.isfinite(o)] = 0.0
    return np.clip(o, lo, hi).astype(np.float32)


def reward(cfg, obs, has_scored, terminated):
    w = cfg.weights
    o = obs.astype(np.float64)
    err = w["max"] * np.maximum(o[:, 3], o[:, 4]) + w["a"] * o[:, 3] + w["b"] * o[:, 4] + w["sync"] * o[:, 7]
    eff = w["effort"] * (o[:, 9] ** 2 + o[:, 10] ** 2)
    return -np.where(has_scored, err + eff, 0.0) - cfg.safety_penalty * terminated


def merge_accumulators(total, chunk):
    total[:, MERGE_SUM] += chunk[:, MERGE_SUM]
    total[:, MERGE_MIN] = np.minimum(total[:, MERGE_MIN], chunk[:, MERGE_MIN])
    total[:, MERGE_MAX] = np.maximum(total[:, MERGE_MAX], chunk[:, MERGE_MAX])
    total[:, L.M_STATUS] = chunk[:, L.M_STATUS]
    total[:, L.M_STOP_TICK] = chunk[:, L.M_STOP_TICK]


class RefStages:
    """n stages stepped the old way: per-period copies into a KernelBatch, NumPy observation and reward."""

    def __init__(self, sim, cfg, n):
        self.sim, self.cfg, self.n = sim, cfg, n
        self.kb = KernelBatch(sim, n, 1)
        self.refs, self.noise = [None] * n, [None] * n
        self.pos, self.length = np.zeros(n, np.int64), np.zeros(n, np.int64)
        self.freq, self.amp, self.ema = np.zeros(n), np.zeros(n), np.zeros(n)
        self.gainvec = np.repeat(cfg.base_vector()[None], n, axis=0)
        self.action = np.zeros((n, len(cfg.action_gains)))
        self.episode_m = new_accumulators(n)
        self.period = np.zeros(n, np.int64)
        self.noise_seed = np.zeros(n, np.int64)
        self.obs_p = (sim.P[L.P_OBS_CP], sim.P[L.P_OBS_CE], sim.P[L.P_OBS_TEM])

    def start(self, s, rng, options=None):
        options = dict(options or {})
        ref, f, a, seed = self.cfg.draw_episode(rng, options)   # the draws did not change
        self.kb.reset(s)
        self.noise_seed[s] = seed
        self.refs[s], self.noise[s] = ref, self.sim.noise(ref.n, seed)
        self.pos[s], self.length[s] = 0, ref.n
        self.freq[s], self.amp[s], self.ema[s] = f, a, 0.0
        self.period[s] = self.cfg.period_ticks(ref.n)
        g = options.get("gains") or self.cfg.base_gains
        g = g if isinstance(g, Gains) else Gains.from_dict(dict(g))
        self.gainvec[s] = g.vector()
        self.action[s] = np.clip(self.cfg.values_to_action(self.gainvec[s, self.cfg.idx]), -1.0, 1.0)
        self.episode_m[s] = new_accumulators(1)[0]

    def first_obs(self, idx):
        m0 = new_accumulators(len(idx))
        return observe(self.cfg, m0, np.zeros(len(idx)), self.freq[idx], self.amp[idx], self.ema[idx],
                       np.zeros(len(idx)), self.kb.cs[idx], self.kb.fs[idx], self.obs_p, self.action[idx])

    def _advance(self, n_ticks):
        kb = self.kb
        remaining = self.length - self.pos
        nt = int(min(n_ticks, max(int(remaining.max()), 1)))
        kb.resize(nt)
        steps = np.minimum(remaining, nt)
        for s in range(self.n):
            ref, k, q = self.refs[s], int(self.pos[s]), int(steps[s])
            kb.r[s, :q] = ref.values[k:k + q]
            kb.noise[s, :q] = self.noise[s][k:k + q]
            kb.mask[s, :q] = ref.mask[k:k + q]
            if q < nt:
                kb.r[s, q:] = ref.values[-1]
                kb.noise[s, q:] = 0.0
                kb.mask[s, q:] = 0
        kb.m[:, _CHUNK_COLS] = new_accumulators(self.n)[:, _CHUNK_COLS]
        kb.set_gains(self.gainvec)
        was_ok = ~kb.diverged()
        stop = kb.advance(0, nt)
        newly = was_ok & kb.diverged()
        kb.m[newly, L.M_STOP_TICK] = self.pos[newly] + stop[newly]
        adv = np.where(was_ok, np.minimum(stop, steps), 0)
        self.pos += np.where(was_ok, steps, 0)
        return kb.m.copy(), adv

    def step(self, actions):
        """(obs, reward, terminated, truncated, termination reason) of one step, arrays [n]."""
        cfg = self.cfg
        a, clipped = cfg.check_action(actions, self.n)
        self.action[:] = a
        self.gainvec[:, cfg.idx] = cfg.action_to_values(a)
        m, ticks = self._advance(int(self.period.max()))
        merge_accumulators(self.episode_m, m)
        frac = np.where(ticks > 0, m[:, L.M_AMP_HIT] / (2.0 * np.maximum(ticks, 1)), 0.0)
        f = np.exp(-ticks * self.sim.ts / cfg.sat_tau_s)
        self.ema = f * self.ema + (1.0 - f) * frac
        diverged = m[:, L.M_STATUS] != L.STATUS_OK
        travel = m[:, L.M_TRAVEL] > 0
        saturated = self.ema > cfg.sat_limit
        safety = diverged | travel | saturated
        ended = (self.length - self.pos <= 0) & ~safety
        bandit = self.period >= self.length
        terminated = safety | (ended & bandit)
        truncated = ended & ~bandit
        progress = self.pos / np.maximum(self.length, 1)
        obs = observe(cfg, m, ticks, self.freq, self.amp, self.ema, progress, self.kb.cs, self.kb.fs, self.obs_p,
                      self.action)
        rew = reward(cfg, obs, m[:, L.M_N] > 0, safety)
        why = np.where(diverged, "diverged", np.where(travel, "travel_limit", np.where(
            saturated, "amplifier_saturation", np.where(ended, "reference_end", ""))))
        return obs, rew, terminated, truncated, why, m, clipped


def _nan_to_none(x):
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, float) and x != x:
        return None
    return x


class ReferenceEnv(gym.Env):
    """The single env's step as it was (``backend="sim"``, no rendering), ``info`` included; built from
    a :class:`~piezo_env.envs.piezo_stage.PiezoStageEnv`'s twin and configuration."""

    def __init__(self, like):
        from .core import GAIN_SPECS
        from .piezo_stage import _RobustMargins

        self.cfg, self.sim = like.cfg, like.sim
        self.action_space, self.observation_space = like.action_space, like.observation_space
        self._st = RefStages(self.sim, self.cfg, 1)
        self._margins = _RobustMargins(self.sim)
        self._specs = GAIN_SPECS
        self._base = self.cfg.base_gains.as_dict()

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._st.start(0, self.np_random, options)
        return self._st.first_obs(np.arange(1))[0], self._info(None, 0, "")

    def step(self, action):
        self.cfg.check_action(action, None)
        obs, rew, term, trunc, why, m, clipped = self._st.step(np.asarray(action, np.float64).reshape(1, -1))
        info = self._info(m[0], int(clipped[0]), str(why[0]))
        if term[0] or trunc[0]:
            info["episode_metrics"] = _nan_to_none(summarize(self._st.episode_m[0]))
        return obs[0], float(rew[0]), bool(term[0]), bool(trunc[0]), info

    def _info(self, m, clipped, why):
        st = self._st
        g = dict(self._base)
        for name, (i, _, _) in self._specs.items():
            g[name] = float(st.gainvec[0, i])
        return {"metrics": _nan_to_none(summarize(m)) if m is not None else None, "gains": g,
                "action_clipped": clipped, "tick": int(st.pos[0]), "reference": st.refs[0].name,
                "frequency_hz": float(st.freq[0]), "amplitude_um": float(st.amp[0]),
                "noise_seed": int(st.noise_seed[0]), "termination": why or None,
                "robust_margin": float(self._margins(st.gainvec[:1])[0])}


def reference_vector_step(st: RefStages, margins, actions):
    """One step of n reference stages with the vector env's ``info`` as it was (no autoreset):
    (obs, reward, terminated, truncated, info)."""
    obs, rew, term, trunc, why, m, clipped = st.step(actions)
    n = np.maximum(m[:, L.M_N], 1.0)
    has = m[:, L.M_N] > 0

    def std(s, s2):
        mean = m[:, s] / n
        return np.where(has, 1e3 * np.sqrt(np.maximum(m[:, s2] / n - mean * mean, 0.0)), np.nan)

    info = {"error_std_nm_a": std(L.M_SA, L.M_SA2), "error_std_nm_b": std(L.M_SB, L.M_SB2),
            "sync_std_nm": std(L.M_SS, L.M_SS2),
            "effort_rms_v_u0": np.where(has, np.sqrt(m[:, L.M_U0SQ] / n), np.nan),
            "effort_rms_v_u1": np.where(has, np.sqrt(m[:, L.M_U1SQ] / n), np.nan),
            "amplifier_limit": m[:, L.M_AMP_HIT].astype(np.int64), "diverged": m[:, L.M_STATUS] != L.STATUS_OK,
            "action_clipped": np.asarray(clipped, np.int64), "frequency_hz": st.freq.copy(),
            "amplitude_um": st.amp.copy(), "noise_seed": st.noise_seed.copy(), "tick": st.pos.copy(),
            "reference": np.array([r.name for r in st.refs], dtype=object), "termination": why.astype(object),
            "robust_margin": margins(st.gainvec)}
    mask = np.ones(st.n, bool)
    out = {}
    for k, v in info.items():
        out[k] = v
        out[f"_{k}"] = mask.copy()
    return obs, rew.astype(np.float64), term, trunc, out
