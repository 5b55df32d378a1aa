"""One env step of n stages in one compiled call: actions → gains → the kernel's ticks → observation,
reward and episode end (``docs/ENV.md``, "Speed").

:func:`env_step` (:func:`env_step_any` with effects or recording) is the whole step of the
simulated envs (``PiezoStageEnv`` with ``backend="sim"`` and ``PiezoStageVectorEnv``): it checks
and applies the actions, advances every stage one decision period through the kernel's own stage
loop (``loop/kernel.py``, reading each stage's whole-episode reference, noise and mask in place,
no per-period copies), and then does :func:`finish_stage` for each. :func:`finish_batch` is that
last part alone, for a period the real-time backends ran.
The Python around it only converts the action and builds ``info``: at ``decision_period=1`` the
step's cost is the kernel's call plus that (``scripts/bench_env.py``).

The arithmetic is that of the NumPy implementation these functions replaced, operation for
operation (``piezo_env/envs/reference.py`` keeps it, and ``tests/test_env_speed.py`` compares both
bit for bit on fixed seeds): the observation is computed in float64, made finite, clipped to the
observation box and rounded to float32, and the reward is computed from those float32 values.

Array arguments (n stages; ``layout`` and ``envs.core`` name the columns):

* ``I`` int64[n, NI]: per stage position, reference length, decision period, ticks advanced,
  terminated, truncated, termination code (:data:`WHY`), clipped action components, margin-gains
  changed, steps of the episode;
* ``F`` float64[n, NF]: per stage amplifier-limit EMA, frequency [Hz] (0 = stair), amplitude [µm];
* ``C`` float64[NC]: the constants (tick [s], τ of the EMA [s], saturation limit, safety penalty,
  the five reward weights, the observer's c_p, c_e, T_em, the vector env's ``max_episode_steps``
  (0: none)).

:func:`env_step` itself takes these and the kernel's arrays packed (:func:`pack`, the ``SL_*``
slots of the layout table ``LAY``): unboxing an array argument costs ~50 ns, and the 33 separate
arguments it took were ~3 µs of a ~9 µs single-env step; now there are 11, and the views are
made by :func:`_view` (not ``reshape``).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from numba.core import cgutils, types
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic
from numba.np.arrayobj import make_array, populate_array

from .. import layout as L
from ..control.controller import CS_F1_0, CS_F1_1, CS_INTEG, CS_SYNC
from ..control.gains import BETA_F, KI, KP, SYNC_KI, SYNC_KP, SYNC_MODE
from .core import LOG_CAP, N_OBS_FIXED
from ..loop.kernel import run_stage, run_stage_fx_norec, run_stage_fx_rec, run_stage_norec, run_stage_rec

# ---- per-stage integer columns of I ----
I_POS, I_LEN, I_PERIOD, I_ADV, I_TERM, I_TRUNC, I_WHY, I_CLIPPED, I_MCHG, I_STEPS = range(10)
NI = 10
# ---- per-stage float columns of F ----
F_EMA, F_FREQ, F_AMP = range(3)
NF = 3
# ---- constants C ----
(C_TS, C_SAT_TAU, C_SAT_LIMIT, C_PENALTY, C_W_MAX, C_W_A, C_W_B, C_W_SYNC, C_W_EFFORT,
 C_OBS_CP, C_OBS_CE, C_OBS_TEM, C_MAX_STEPS) = range(13)
NC = 13
#: termination codes of I[:, I_WHY] → ``info["termination"]``
WHY = ("", "diverged", "travel_limit", "amplifier_saturation", "reference_end")
#: the gains the robust margin depends on (the key of ``_RobustMargins``)
MARGIN_COLS = np.array([KP, KI, BETA_F, SYNC_KP, SYNC_KI, SYNC_MODE], np.int64)
#: rows of the per-stage statistics ``S`` of a period (the vector env's info)
S_STD_A, S_STD_B, S_STD_SYNC, S_EFF0, S_EFF1 = range(5)
NS = 5

LOG10_20 = math.log10(20.0)
_SUMS = np.array([L.M_N, L.M_SA, L.M_SA2, L.M_SB, L.M_SB2, L.M_SS, L.M_SS2, L.M_U0SQ, L.M_U1SQ, L.M_AO_CLIP,
                  L.M_AMP_HIT, L.M_AI_CLIP, L.M_TRAVEL, L.M_TICKS], np.int64)
_MINS = np.array([L.M_MINA, L.M_MINB, L.M_MINS], np.int64)
_MAXS = np.array([L.M_MAXA, L.M_MAXB, L.M_MAXS], np.int64)


@nb.njit(cache=True, inline="always")
def _log_nm(x_um):
    """log10(1 + |x| / 1 nm), capped at LOG_CAP (NaN and inf: the cap, as ``np.fmin`` gives)."""
    v = np.log10(1.0 + 1e3 * abs(x_um))
    return v if v < LOG_CAP else LOG_CAP


@nb.njit(cache=True, inline="always")
def _nanmax(a, b):
    """``np.maximum`` of two floats (NaN if either is NaN)."""
    if a != a or b != b:
        return np.nan
    return a if a >= b else b


@nb.njit(cache=True, inline="always")
def _nanmin(a, b):
    """``np.minimum`` of two floats (NaN if either is NaN)."""
    if a != a or b != b:
        return np.nan
    return a if a <= b else b


@nb.njit(cache=True, inline="always")
def _pos(x):
    """``np.maximum(x, 0.0)``."""
    return x if (x != x or x > 0.0) else 0.0


@nb.njit(cache=True, inline="always")
def observe_stage(o, v, m, ticks, freq, amp, ema, progress, cs, fs, C, action, olo, ohi):
    """Write one stage's observation float32[n_obs] into ``o`` (see ``envs.core.OBS_FIXED``);
    ``v`` float64[n_obs] is scratch.

    :param m: float64[NM] the period's accumulators (empty for a fresh episode).
    :param ticks: ticks of the period; ``progress`` ticks done / ticks of the reference.
    :param cs, fs: the controller and plant state at the end of the period.
    :param action: float64[n_act] the actions in force; ``olo``, ``ohi`` float32 observation box.
    """
    stair = freq <= 0
    v[0] = -1.0 if stair else np.log10(max(freq, 1e-3) / 10.0) / LOG10_20
    v[1] = 1.0 if stair else 0.0
    v[2] = amp
    nm = m[L.M_N]
    has = nm > 0
    safe = nm if has else 1.0
    for col, s, s2 in ((3, L.M_SA, L.M_SA2), (4, L.M_SB, L.M_SB2), (7, L.M_SS, L.M_SS2)):
        mean = m[s] / safe
        var = _pos(m[s2] / safe - mean * mean)
        v[col] = _log_nm(np.sqrt(var)) if has else 0.0
    for col, lo_, hi_ in ((5, L.M_MINA, L.M_MAXA), (6, L.M_MINB, L.M_MAXB), (8, L.M_MINS, L.M_MAXS)):
        v[col] = _log_nm(_nanmax(abs(m[lo_]), abs(m[hi_]))) if has else 0.0
    v[9] = np.sqrt(m[L.M_U0SQ] / safe) if has else 0.0
    v[10] = np.sqrt(m[L.M_U1SQ] / safe) if has else 0.0
    v[11] = m[L.M_AMP_HIT] / (2.0 * max(ticks, 1)) if ticks > 0 else 0.0
    v[12] = ema
    v[13] = nm / max(ticks, 1) if ticks > 0 else 0.0
    v[14] = progress
    v[15] = cs[CS_INTEG]
    v[16] = cs[CS_SYNC]
    v[17] = cs[CS_F1_0]
    v[18] = cs[CS_F1_1]
    cp, ce, tem = C[C_OBS_CP], C[C_OBS_CE], C[C_OBS_TEM]
    for i in range(2):
        y = fs[L.FS_MECH + 6 * i] + fs[L.FS_MECH + 6 * i + 3]
        ve = fs[L.FS_VE + i]
        v[19 + i] = ((ce * ve - tem * y) / cp + ve) * L.INV_REF_GAIN
    for j in range(action.shape[0]):
        v[N_OBS_FIXED + j] = action[j]
    for j in range(o.shape[0]):
        x = v[j]
        if not np.isfinite(x):
            x = 0.0
        lo, hi = np.float64(olo[j]), np.float64(ohi[j])
        x = lo if x < lo else x
        x = hi if x > hi else x
        o[j] = np.float32(x)


@nb.njit(cache=True, inline="always")
def reward_stage(o, has_scored, safety, C):
    """−(w_max·max(e_A, e_B) + w_a·e_A + w_b·e_B + w_sync·e_sync) − w_effort·(u0_rms² + u1_rms²) − penalty,
    from the float32 observation ``o`` (``envs.core.EnvConfig.reward``)."""
    o3, o4, o7 = np.float64(o[3]), np.float64(o[4]), np.float64(o[7])
    o9, o10 = np.float64(o[9]), np.float64(o[10])
    err = C[C_W_MAX] * max(o3, o4) + C[C_W_A] * o3 + C[C_W_B] * o4 + C[C_W_SYNC] * o7
    eff = C[C_W_EFFORT] * (o9 * o9 + o10 * o10)
    return -(err + eff if has_scored else 0.0) - C[C_PENALTY] * (1.0 if safety else 0.0)


@nb.njit(cache=True, inline="always")
def finish_stage(s, v, m, ep_m, I, F, cs, fs, C, act, olo, ohi, obs, rew, S):
    """After stage ``s`` ran a period (accumulators ``m[s]``, I[s, I_ADV] ticks): add the period to
    the episode's accumulators, update the amplifier-limit EMA, decide the episode's end, and write
    the observation, the reward and the period's statistics ``S[:, s]`` (``v``: scratch float64[n_obs])."""
    ms, es = m[s], ep_m[s]
    for i in _SUMS:
        es[i] += ms[i]
    for i in _MINS:
        es[i] = _nanmin(es[i], ms[i])
    for i in _MAXS:
        es[i] = _nanmax(es[i], ms[i])
    es[L.M_STATUS] = ms[L.M_STATUS]
    es[L.M_STOP_TICK] = ms[L.M_STOP_TICK]
    t = I[s, I_ADV]
    frac = ms[L.M_AMP_HIT] / (2.0 * max(t, 1)) if t > 0 else 0.0
    a = np.exp(np.float64(-t) * C[C_TS] / C[C_SAT_TAU])
    ema = a * F[s, F_EMA] + (1.0 - a) * frac
    F[s, F_EMA] = ema
    diverged = ms[L.M_STATUS] != L.STATUS_OK
    travel = ms[L.M_TRAVEL] > 0
    saturated = ema > C[C_SAT_LIMIT]
    safety = diverged or travel or saturated
    pos, length = I[s, I_POS], I[s, I_LEN]
    ended = (length - pos <= 0) and not safety
    bandit = I[s, I_PERIOD] >= length
    term = safety or (ended and bandit)
    I[s, I_TERM] = 1 if term else 0
    I[s, I_STEPS] += 1
    # the vector env's time limit (the single env's is gymnasium's TimeLimit)
    limit = C[C_MAX_STEPS] > 0 and I[s, I_STEPS] >= C[C_MAX_STEPS]
    I[s, I_TRUNC] = 1 if ((ended and not bandit) or (limit and not term)) else 0
    I[s, I_WHY] = 1 if diverged else (2 if travel else (3 if saturated else (4 if ended else 0)))
    progress = pos / max(length, 1)
    observe_stage(obs[s], v, ms, t, F[s, F_FREQ], F[s, F_AMP], ema, progress, cs[s], fs[s], C, act[s], olo, ohi)
    rew[s] = reward_stage(obs[s], ms[L.M_N] > 0, safety, C)
    # the period's statistics (the vector env's info; NaN for a period without scored ticks)
    n_ = max(ms[L.M_N], 1.0)
    has = ms[L.M_N] > 0
    for row, i, i2 in ((S_STD_A, L.M_SA, L.M_SA2), (S_STD_B, L.M_SB, L.M_SB2), (S_STD_SYNC, L.M_SS, L.M_SS2)):
        mean = ms[i] / n_
        S[row, s] = 1e3 * np.sqrt(_pos(ms[i2] / n_ - mean * mean)) if has else np.nan
    S[S_EFF0, s] = np.sqrt(ms[L.M_U0SQ] / n_) if has else np.nan
    S[S_EFF1, s] = np.sqrt(ms[L.M_U1SQ] / n_) if has else np.nan


@nb.njit(cache=True)
def finish_batch(m, ep_m, I, F, cs, fs, C, act, olo, ohi, obs, rew, S):
    """:func:`finish_stage` for every stage (a period run by a real-time backend)."""
    v = np.empty(obs.shape[1])
    for s in range(m.shape[0]):
        finish_stage(s, v, m, ep_m, I, F, cs, fs, C, act, olo, ohi, obs, rew, S)


@nb.njit(cache=True)
def first_obs(idx, ep_m, I, F, cs, fs, C, act, olo, ohi, obs):
    """The observations of stages ``idx`` at the start of their episode (empty accumulators)."""
    m0 = np.zeros(ep_m.shape[1])
    for i in _MINS:
        m0[i] = np.inf
    for i in _MAXS:
        m0[i] = -np.inf
    v = np.empty(obs.shape[1])
    for s in idx:
        observe_stage(obs[s], v, m0, 0, F[s, F_FREQ], F[s, F_AMP], F[s, F_EMA], 0.0, cs[s], fs[s], C, act[s], olo, ohi)


@nb.njit(cache=True, inline="always")
def _clear_chunk(row):
    """Empty a stage's period accumulators (its status and stop tick kept)."""
    for i in _SUMS:
        row[i] = 0.0
    for i in _MINS:
        row[i] = np.inf
    for i in _MAXS:
        row[i] = -np.inf


@nb.njit(cache=True)
def _run(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
         fs, cs, stk, pre, meta, m, out, record, fx):
    """The kernel's stage loop variant for ``record`` and ``fx`` (``loop/kernel.py``)."""
    if fx and record:
        return run_stage_fx_rec(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start,
                                 seg_gains, mask, fs, cs, stk, pre, meta, m, out)
    if fx:
        return run_stage_fx_norec(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start,
                                   seg_gains, mask, fs, cs, stk, pre, meta, m, out)
    if record:
        return run_stage_rec(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start,
                              seg_gains, mask, fs, cs, stk, pre, meta, m, out)
    return run_stage_norec(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start,
                            seg_gains, mask, fs, cs, stk, pre, meta, m, out)


#: periods up to this many ticks run the inlined stage loop, longer ones call the compiled one
INLINE_TICKS = 4


@nb.njit(cache=True, inline="always")
def _run_plain(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
               fs, cs, stk, pre, meta, m, out, record, fx):
    """:func:`_run` for a stage without effects, not recording: the compiled ``run_stage_norec``."""
    return run_stage_norec(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start,
                           seg_gains, mask, fs, cs, stk, pre, meta, m, out)


@nb.njit(cache=True, inline="always")
def _period_begin(ms, I, s, nt):
    """Start stage ``s``'s period of at most ``nt`` ticks: clear its period accumulators ``ms``; a
    diverged stage is not run (``I[s, I_ADV] = 0``, returns (-1, 0)); else (its position, the ticks
    of its episode this period runs)."""
    _clear_chunk(ms)
    if ms[L.M_STATUS] != L.STATUS_OK:
        I[s, I_ADV] = 0
        return -1, 0
    pos = I[s, I_POS]
    return pos, min(I[s, I_LEN] - pos, nt)


@nb.njit(cache=True, inline="always")
def _advance_short(P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, seg_gains,
                   fs, cs, stk, pre, meta, m, I, nt):
    """:func:`_advance` of stages without effects, not recording, for a period of ``nt`` ticks, at most
    :data:`INLINE_TICKS` (e.g. ``decision_period=1``): the kernel's stage loop inlined.

    A call per stage of the compiled stage loop with its 23 array arguments costs ~0.5 µs of
    argument passing and reference counting, ten times a tick, so short periods run the loop
    inlined here, on the stage's own rows; only a padded rest (a stage at its reference's end)
    calls the compiled ``run_stage_norec``. Longer periods (:func:`_advance`) call it for every
    stage: there the inlined loop's ticks are slower (~200 ns against ~90 ns with 64 stages).
    Both give the same numbers as :func:`_advance`.
    """
    seg_start = np.zeros(1, np.int64)
    for s in range(P.shape[0]):
        ms = m[s]
        pos, q = _period_begin(ms, I, s, nt)
        if pos < 0:
            continue
        stop = run_stage(pos, pos + q, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, R[s], UFF, NZ[s],
                         seg_start, seg_gains[s], MK[s], fs[s], cs[s], stk[s], pre[s], meta[s], ms, OUT[s],
                         False, False) - pos
        if stop == q and q < nt:   # the padding: held reference, no noise, unscored
            npad = nt - q
            stop += run_stage_norec(0, npad, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable,
                                    np.full(npad, R[s, I[s, I_LEN] - 1]), UFF, np.zeros((npad, L.NNOISE)),
                                    seg_start, seg_gains[s], np.zeros(npad, np.uint8), fs[s], cs[s], stk[s],
                                    pre[s], meta[s], ms, OUT[s])
        if ms[L.M_STATUS] != L.STATUS_OK:
            ms[L.M_STOP_TICK] = pos + stop
        I[s, I_ADV] = min(stop, q)
        I[s, I_POS] = pos + q


@nb.njit(cache=True, inline="always")
def _advance(run, P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, record, seg_gains,
             fs, cs, stk, pre, meta, m, I, n_ticks):
    """Run every stage for ``min(n_ticks, its remaining ticks)`` ticks of its episode with ``seg_gains[s, 0]``.

    A period is as long as the longest remaining one (at most ``n_ticks``): a stage with fewer
    remaining ticks runs the rest of the period with its last reference sample held, no noise and
    nothing scored (its position stops at its reference's end). A diverged stage is not run. The
    period's accumulators replace ``m[s]``; I[s, I_ADV] is the ticks advanced (up to a divergence),
    I[s, I_POS] moves on; a divergence's stop tick is the episode's tick.

    ``run`` is :func:`_run` (:func:`advance_stages`: any stage, recording or not) or :func:`_run_plain`
    (:func:`advance_plain`: no effects, no recording), so that the common case compiles one variant
    of the kernel's stage loop, not four.
    """
    n = P.shape[0]
    rem_max = 1
    for s in range(n):
        rem = I[s, I_LEN] - I[s, I_POS]
        if rem > rem_max:
            rem_max = rem
    nt = min(n_ticks, rem_max)
    seg_start = np.zeros(1, np.int64)
    for s in range(n):
        ms = m[s]
        pos, q = _period_begin(ms, I, s, nt)
        if pos < 0:
            continue
        fx = P[s, L.P_FX] != 0.0
        # two pieces, one call site (``run`` may be inlined: one copy of the kernel's loop): the
        # episode's own ticks, then, if the period is longer, the padding (held reference, no
        # noise, unscored, never recorded)
        r_, nz_, mk_, k0, k1, rec = R[s], NZ[s], MK[s], pos, pos + q, record
        stop = 0
        for piece in range(2):
            if piece == 1:
                if stop != q or q >= nt:
                    break
                npad = nt - q
                r_, nz_, mk_ = np.full(npad, R[s, I[s, I_LEN] - 1]), np.zeros((npad, L.NNOISE)), np.zeros(npad, np.uint8)
                k0, k1, rec = 0, npad, False
            k = run(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, r_, UFF, nz_, seg_start,
                    seg_gains[s], mk_, fs[s], cs[s], stk[s], pre[s], meta[s], ms, OUT[s], rec, fx)
            stop += k - k0
        if ms[L.M_STATUS] != L.STATUS_OK:
            ms[L.M_STOP_TICK] = pos + stop
        I[s, I_ADV] = min(stop, q)
        I[s, I_POS] = pos + q


@nb.njit(cache=True)
def advance_stages(P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, record, seg_gains,
                   fs, cs, stk, pre, meta, m, I, n_ticks):
    """:func:`_advance` for any stages (effects on or off), recording or not."""
    _advance(_run, P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, record, seg_gains,
             fs, cs, stk, pre, meta, m, I, n_ticks)


@nb.njit(cache=True)
def advance_plain(P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, record, seg_gains,
                  fs, cs, stk, pre, meta, m, I, n_ticks):
    """:func:`_advance` for stages without effects, not recording (:func:`_advance_short` for a period of
    at most :data:`INLINE_TICKS` ticks)."""
    rem_max = 1
    for s in range(P.shape[0]):
        rem = I[s, I_LEN] - I[s, I_POS]
        if rem > rem_max:
            rem_max = rem
    if min(n_ticks, rem_max) <= INLINE_TICKS:
        _advance_short(P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, seg_gains,
                       fs, cs, stk, pre, meta, m, I, min(n_ticks, rem_max))
    else:
        _advance(_run_plain, P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, record, seg_gains,
                 fs, cs, stk, pre, meta, m, I, n_ticks)


@nb.njit(cache=True)
def check_actions(a):
    """-1 if every action is finite, else the flat index of the first NaN/inf."""
    flat = a.ravel()
    for i in range(flat.shape[0]):
        if not np.isfinite(flat[i]):
            return i
    return -1


@nb.njit(cache=True)
def apply_actions(a, act, gainvec, AM, I, mkey):
    """Clip the actions ``a`` float64[n, n_act] to [-1, 1] (I[s, I_CLIPPED] counts the clipped
    components), keep them in ``act``, map them linearly onto [lo, hi] into the gain vectors (``AM``
    float64[3, n_act]: each action's column in the gain vector, lo, hi), and
    flag in I[s, I_MCHG] the stages whose margin gains (:data:`MARGIN_COLS`) differ from ``mkey[s]``
    (then updated)."""
    n, na = a.shape
    for s in range(n):
        c = 0
        for j in range(na):
            x = a[s, j]
            if x < -1.0 or x > 1.0:
                c += 1
            x = -1.0 if x < -1.0 else (1.0 if x > 1.0 else x)
            act[s, j] = x
            gainvec[s, int(AM[0, j])] = AM[1, j] + (x + 1.0) * 0.5 * (AM[2, j] - AM[1, j])
        I[s, I_CLIPPED] = c
        chg = 0
        for j in range(MARGIN_COLS.shape[0]):
            g = gainvec[s, MARGIN_COLS[j]]
            if g != mkey[s, j]:
                chg = 1
                mkey[s, j] = g
        I[s, I_MCHG] = chg


@nb.njit(cache=True)
def step_counts(I):
    """(-1, stages whose episode ended (terminated or truncated), stages whose margin gains changed)."""
    done = chg = 0
    for s in range(I.shape[0]):
        if I[s, I_TERM] or I[s, I_TRUNC]:
            done += 1
        if I[s, I_MCHG]:
            chg += 1
    return -1, done, chg


@nb.njit(cache=True)
def step_begin(a, act, gainvec, AM, mkey, seg_gains, I):
    """The start of a step: :func:`check_actions`, :func:`apply_actions`, the gains into ``seg_gains``.

    :returns: (-1 or the flat index of the first non-finite action (then nothing was changed),
        the longest decision period [ticks]).
    """
    bad = check_actions(a)
    if bad >= 0:
        return bad, 0
    apply_actions(a, act, gainvec, AM, I, mkey)
    period = 1
    for s in range(a.shape[0]):
        seg_gains[s, 0, :] = gainvec[s]
        if I[s, I_PERIOD] > period:
            period = I[s, I_PERIOD]
    return -1, period


# ---- the packed arguments of env_step / env_step_any (docs/ENV.md, "Speed") ----
# Passing an array to a compiled function costs ~50 ns of unboxing, and the step had 33 of them
# (~3 µs of a ~9 µs single-env step). The persistent arrays therefore live in four contiguous
# buffers that Python allocates once (``pack``); their public attributes are views into them, and
# the step takes the buffers and a layout table ``LAY`` (int64: per slot offset, up to three
# dimensions; then the Preisach kind and the recording flag) and makes the same views inside.
#: slots of the float64 buffer ``FB`` (_Stages: fixed for the env's lifetime)
(SL_ACT, SL_GAINVEC, SL_AM, SL_MKEY, SL_P, SL_B, SL_A, SL_HCOEF, SL_HTABLE, SL_CCOEF, SL_CTABLE, SL_SEG_GAINS,
 SL_FS, SL_CS, SL_STK, SL_PRE, SL_M, SL_EPM, SL_F, SL_C) = range(20)
#: slots of the int64 buffer ``IB``
SL_META, SL_I = 20, 21
#: slots of the float64 episode buffer ``EB`` (StageBatch: reallocated with a longer episode or recording)
SL_R, SL_NZ, SL_UFF, SL_OUT = 22, 23, 24, 25
NSL = 26
LAY_HKIND, LAY_RECORD = 4 * NSL, 4 * NSL + 1
NLAY = 4 * NSL + 2
#: rows of the vector info's integers ``VI`` int64[NVI, n] and flags ``VB`` bool[NVB, n] (written by the step)
VI_TICK, VI_CLIPPED, VI_WHY, VI_AMP = range(4)
NVI = 4
VB_TERM, VB_TRUNC, VB_DIVERGED = range(3)
NVB = 3


def pack(arrays, dtype):
    """One contiguous buffer holding copies of ``arrays`` (each 1-3 dimensional), and C-contiguous
    views of it in their shapes.

    :returns: (buffer dtype[total], the views, layout int64[len(arrays), 4]: offset and dimensions
        (unused dimensions 1) of each, the rows of ``LAY``).
    """
    sizes = [int(np.prod(a.shape)) for a in arrays]
    buf = np.empty(sum(sizes), dtype)
    lay = np.ones((len(arrays), 4), np.int64)
    views, o = [], 0
    for j, (a, size) in enumerate(zip(arrays, sizes)):
        if not 1 <= a.ndim <= 3:
            raise ValueError(f"pack: array {j} has {a.ndim} dimensions; 1 to 3 supported")
        v = buf[o:o + size].reshape(a.shape)
        v[...] = a
        lay[j, 0] = o
        lay[j, 1:1 + a.ndim] = a.shape
        views.append(v)
        o += size
    return buf, views, lay


@intrinsic
def _view(typingctx, buf, offset, shape):
    """A C-contiguous view ``buf[offset:offset + prod(shape)]`` in ``shape`` (a tuple of ints) of a
    1-D C-contiguous array, sharing its memory and keeping it alive, as ``reshape`` of that slice
    gives it, but built in place: numba's ``reshape`` calls a C helper (~14 ns a view, ~1.3 µs of
    a step's 28 views, measured). No bounds check: the offsets and shapes come from :func:`pack`
    (``_Stages._kernel_args`` checks that every slot fits its buffer)."""
    if not (isinstance(buf, types.Array) and buf.ndim == 1 and buf.layout == "C"
            and isinstance(offset, types.Integer) and isinstance(shape, types.UniTuple)
            and isinstance(shape.dtype, types.Integer)):
        return None
    retty = types.Array(buf.dtype, len(shape), "C")

    def codegen(context, builder, sig, args):
        src = make_array(sig.args[0])(context, builder, args[0])
        dims = [context.cast(builder, d, shape.dtype, types.intp) for d in cgutils.unpack_tuple(builder, args[2])]
        strides, step = [], src.itemsize
        for d in reversed(dims):
            strides.insert(0, step)
            step = builder.mul(step, d)
        off = context.cast(builder, args[1], sig.args[1], types.intp)
        dst = make_array(retty)(context, builder)
        populate_array(dst, data=builder.gep(src.data, [off]), shape=dims, strides=strides, itemsize=src.itemsize,
                       meminfo=src.meminfo, parent=src.parent)
        return impl_ret_borrowed(context, builder, retty, dst._getvalue())

    return retty(buf, offset, shape), codegen


@nb.njit(cache=True, inline="always")
def _v1(buf, lay, j):
    return _view(buf, lay[4 * j], (lay[4 * j + 1],))


@nb.njit(cache=True, inline="always")
def _v2(buf, lay, j):
    return _view(buf, lay[4 * j], (lay[4 * j + 1], lay[4 * j + 2]))


@nb.njit(cache=True, inline="always")
def _v3(buf, lay, j):
    return _view(buf, lay[4 * j], (lay[4 * j + 1], lay[4 * j + 2], lay[4 * j + 3]))


@nb.njit(cache=True, inline="always")
def _vector_info(I, m, VI, VB):
    """The vector env's per-stage integers and flags of ``info`` (fresh arrays of the caller)."""
    for s in range(I.shape[0]):
        VI[VI_TICK, s] = I[s, I_POS]
        VI[VI_CLIPPED, s] = I[s, I_CLIPPED]
        VI[VI_WHY, s] = I[s, I_WHY]
        VI[VI_AMP, s] = np.int64(m[s, L.M_AMP_HIT])
        VB[VB_TERM, s] = I[s, I_TERM] != 0
        VB[VB_TRUNC, s] = I[s, I_TRUNC] != 0
        VB[VB_DIVERGED, s] = m[s, L.M_STATUS] != L.STATUS_OK


@nb.njit(cache=True, inline="always")
def _unpack(LAY, FB, IB, EB):
    """The views of the packed buffers, in the order of the kernel's stage loop's arguments."""
    return (_v2(FB, LAY, SL_ACT), _v2(FB, LAY, SL_GAINVEC), _v2(FB, LAY, SL_AM), _v2(FB, LAY, SL_MKEY),
            _v2(FB, LAY, SL_P), _v3(FB, LAY, SL_B), _v3(FB, LAY, SL_A), LAY[LAY_HKIND], _v3(FB, LAY, SL_HCOEF),
            _v2(FB, LAY, SL_HTABLE), _v3(FB, LAY, SL_CCOEF), _v2(FB, LAY, SL_CTABLE), _v2(EB, LAY, SL_R),
            _v2(EB, LAY, SL_UFF), _v3(EB, LAY, SL_NZ), _v3(EB, LAY, SL_OUT), LAY[LAY_RECORD] != 0,
            _v3(FB, LAY, SL_SEG_GAINS), _v2(FB, LAY, SL_FS), _v2(FB, LAY, SL_CS), _v3(FB, LAY, SL_STK),
            _v3(FB, LAY, SL_PRE), _v3(IB, LAY, SL_META), _v2(FB, LAY, SL_M), _v2(FB, LAY, SL_EPM),
            _v2(IB, LAY, SL_I), _v2(FB, LAY, SL_F), _v1(FB, LAY, SL_C))


@nb.njit(cache=True, inline="always")
def _step(advance, a, LAY, FB, IB, EB, OB, MK, obs, RS, VI, VB):
    """The body of :func:`env_step` and :func:`env_step_any`; ``advance`` is :func:`advance_plain` or
    :func:`advance_stages` (inlined, so each compiles its own variant, as :func:`_advance` does with ``run``)."""
    (act, gainvec, AM, mkey, P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, OUT, record, seg_gains,
     fs, cs, stk, pre, meta, m, ep_m, I, F, C) = _unpack(LAY, FB, IB, EB)
    bad, period = step_begin(a, act, gainvec, AM, mkey, seg_gains, I)
    if bad >= 0:
        return bad, 0, 0
    advance(P, B, A, hkind, hcoef, htable, ccoef, ctable, R, UFF, NZ, MK, OUT, record, seg_gains,
            fs, cs, stk, pre, meta, m, I, period)
    finish_batch(m, ep_m, I, F, cs, fs, C, act, OB[0], OB[1], obs, RS[0], RS[1:])
    _vector_info(I, m, VI, VB)
    return step_counts(I)


@nb.njit(cache=True)
def env_step(a, LAY, FB, IB, EB, OB, MK, obs, RS, VI, VB):
    """One step of n stages without effects, not recording: :func:`step_begin`, :func:`advance_plain`
    for the longest decision period, :func:`finish_batch`, the vector info's ``VI``, ``VB``.

    The persistent arrays are the packed buffers ``FB``, ``IB``, ``EB`` with their layout ``LAY``
    (:func:`pack`, the ``SL_*`` slots); ``OB`` float32[2, n_obs] the observation box; ``MK`` the
    scoring masks; the outputs are ``obs`` float32[n, n_obs], ``RS`` float64[1 + NS, n] (the rewards,
    then the statistics ``S``), ``VI`` int64[NVI, n] and ``VB`` bool[NVB, n].

    :returns: (-1, or the flat index of the first non-finite action (then nothing was changed);
        stages whose episode ended; stages whose margin gains changed).
    """
    return _step(advance_plain, a, LAY, FB, IB, EB, OB, MK, obs, RS, VI, VB)


@nb.njit(cache=True)
def env_step_any(a, LAY, FB, IB, EB, OB, MK, obs, RS, VI, VB):
    """:func:`env_step` for any stages (effects on or off), recording or not (:func:`advance_stages`)."""
    return _step(advance_stages, a, LAY, FB, IB, EB, OB, MK, obs, RS, VI, VB)
