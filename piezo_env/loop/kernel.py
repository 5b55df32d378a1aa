"""The whole-episode kernel: plant plus controller for a batch of independent stages.

One call advances every stage from tick ``k0`` to ``k1`` (a whole episode, or one
decision period of an environment, with the state carried in arrays). Per tick, in the
order of Fig. 2-15: read the laser and V_e (:func:`~piezo_env.plant.tick.plant_sense`),
compute (:func:`~piezo_env.control.controller.controller_core`), write both DAQ outputs and
advance the plant to the next sample (:func:`~piezo_env.plant.tick.plant_advance`), score.
The plant tick is the one of ``plant/tick.py``; this file adds the controller, the metrics
and the recording. No Python object enters the loop.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..control.controller import CS_F1_0, CS_F1_1, CS_INTEG, CS_PREV0, CS_PREV1, CS_SYNC, CS_YF, controller_core
from ..control.observer import observe_u_remain
from ..metrics import metrics_add, metrics_load, metrics_store, metrics_tick
from ..plant.sensing import daq_convert
from ..plant.tick import (PlantState, load_state, plant_advance, plant_constants, plant_position, plant_sense,
                          store_state)
from ..layout import *  # noqa: F403  (index constants)


@nb.njit(cache=True, inline="always")
def gain_tuple(seg_gains, seg):
    """The NG = 10 gains of segment ``seg`` as a tuple (read with the constants of control.gains).

    Read once per segment, not per tick: a row view ``seg_gains[seg]`` kept alive across
    the tick leaves an atomic incref/decref pair in the loop.
    """
    g = seg_gains[seg]
    return (g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9])


@nb.njit(cache=True, inline="always")
def run_stage(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
              fs, cs, stk, pre, meta, m, out, record, fx):
    """Advance one stage from tick k0 to k1 (see :func:`run_batch` for the arguments).

    ``record`` and ``fx`` are compile-time constants of the four compiled variants: ``fx``
    adds the output-side effects of :mod:`piezo_env.plant.effects` (creep, drift, extra
    mode, cyclic error, leak of c_e); without it that code is not in the loop at all.

    Why it is written this way (one stage-tick is a serial dependency chain, y → laser →
    controller → DAQ → amplifier → Preisach → charge circuit → mechanics → next y, so its
    latency is the speed): parameters, gains, plant and controller state and the metric
    accumulators (:data:`piezo_env.metrics.MetricAcc`) live in local variables for the whole
    call and are written back to their arrays once at the end.  In arrays they cost a store and a reload (store forwarding)
    on the chain, and every store may alias every other array, so LLVM reloads them all.
    Only the Preisach stacks, the output FIFO and the recording stay in memory.
    """
    # ---- parameters: the plant's folded once (plant/tick.py), the loop's own ----
    pc = plant_constants(p, B, A, fs)
    lsb, daq_range, trav = p[P_DAQ_LSB], p[P_DAQ_RANGE], p[P_TRAVEL]
    obs_cp, obs_ce, obs_tem = p[P_OBS_CP], p[P_OBS_CE], p[P_OBS_TEM]
    cu_lo, cu_hi, ch = p[P_CU_LO], p[P_CU_HI], p[P_CH]
    ckind = int(p[P_CKIND])
    fb_charge = p[P_FB_CHARGE] != 0.0
    fb_k0, fb_c0, fb_k1, fb_c1 = p[P_FB_K0], p[P_FB_C0], p[P_FB_K1], p[P_FB_C1]
    # ---- state (unpacked: LLVM keeps loop-carried scalars in registers, not a loop-carried
    # aggregate of the whole PlantState; measured 4-5 % faster) ----
    s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1 = load_state(fs)
    cst = (cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1])
    # ---- metric accumulators: the one accumulator of piezo_env/metrics.py, in registers ----
    acc = metrics_load(m)
    # ---- gain schedule: the segment's gains are re-read only at a segment start ----
    seg = 0
    nseg = seg_start.shape[0]
    while seg + 1 < nseg and seg_start[seg + 1] <= k0:
        seg += 1
    g = gain_tuple(seg_gains, seg)
    next_start = seg_start[seg + 1] if seg + 1 < nseg else k1
    stop = k1
    # views of the Preisach states, made once (not per tick)
    stk0, pre0, meta0, hcoef0 = stk[0], pre[0], meta[0], hcoef[0]
    stk1, pre1, meta1, hcoef1 = stk[1], pre[1], meta[1], hcoef[1]
    cstk, cpre, cmeta = stk[2:4], pre[2:4], meta[2:4]
    for k in range(k0, k1):
        if k >= next_start:
            while seg + 1 < nseg and seg_start[seg + 1] <= k:
                seg += 1
            g = gain_tuple(seg_gains, seg)
            next_start = seg_start[seg + 1] if seg + 1 < nseg else k1
        # ---- read (Fig. 2-15: DAQmxReadAnalogF64, N1231AGetRawPosVel) ----
        st = PlantState(s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1)
        y0, y1 = plant_position(st)
        if not (np.isfinite(y0) and np.isfinite(y1)) or abs(y0) > DIVERGE_UM or abs(y1) > DIVERGE_UM:
            m[M_STATUS] = STATUS_DIVERGED
            m[M_STOP_TICK] = k
            stop = k
            break
        ku = np.uint64(k)  # k >= 0: an unsigned index needs no negative-index wraparound code
        rk = r[ku]
        # V_e as the AI reads it is quantised only where it is used (charge feedback, the
        # recording): the thesis loop itself only counts its clips
        yt0, yt1, y0m, y1m, ai0, ai1, clips = plant_sense(pc, p, fs, st, y0, y1, noise, ku, fx)
        # ---- compute (charge feedback: the controller sees K·V_e + C instead of the laser) ----
        yc0, yc1 = y0m, y1m
        if fb_charge:
            yc0 = fb_k0 * daq_convert(ai0, lsb, daq_range)[0] + fb_c0
            yc1 = fb_k1 * daq_convert(ai1, lsb, daq_range)[0] + fb_c1
        ctl, cst = controller_core(yc0, yc1, rk, uff[ku, 0], uff[ku, 1], g, cst, cstk, cpre, cmeta, ckind, ccoef,
                                   ctable, cu_lo, cu_hi, ch)
        # ---- write (DAQmxWriteAnalogF64), then the plant runs until the next clock ----
        st, u0, u1, ao_c, amp_h, u_h0, u_h1 = plant_advance(pc, p, fs, st, y0, y1, ctl[0], ctl[1], stk0, pre0, meta0,
                                                            stk1, pre1, meta1, hkind, hcoef0, hcoef1, htable, fx)
        s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1 = st
        acc = metrics_tick(acc, ao_c, amp_h, clips, abs(yt0) > trav or abs(yt1) > trav)
        # ---- metrics on the measured error (what the thesis could compute) ----
        if mask[ku]:
            acc = metrics_add(acc, rk - y0m, rk - y1m, y0m - y1m, u0, u1)
        if record:
            ve0 = daq_convert(ai0, lsb, daq_range)[0]
            ve1 = daq_convert(ai1, lsb, daq_range)[0]
            o = out[k]
            o[SIG_R] = rk
            o[SIG_Y0] = yt0
            o[SIG_Y1] = yt1
            o[SIG_Y0_MEAS] = y0m
            o[SIG_Y1_MEAS] = y1m
            o[SIG_U_CTRL] = ctl[2]
            o[SIG_U0] = ctl[0]
            o[SIG_U1] = ctl[1]
            o[SIG_U_CMP0] = ctl[3]
            o[SIG_U_CMP1] = ctl[4]
            o[SIG_V_AMP0] = v_amp0
            o[SIG_V_AMP1] = v_amp1
            o[SIG_U_H0] = u_h0
            o[SIG_U_H1] = u_h1
            o[SIG_U_P0] = u_p0
            o[SIG_U_P1] = u_p1
            o[SIG_V_E0] = ve0
            o[SIG_V_E1] = ve1
            o[SIG_U_REMAIN0] = observe_u_remain(ve0, y0m, obs_ce, obs_tem, obs_cp) / REF_GAIN
            o[SIG_U_REMAIN1] = observe_u_remain(ve1, y1m, obs_ce, obs_tem, obs_cp) / REF_GAIN
    # ---- write the state back (also after a divergence: the state at the start of that tick) ----
    store_state(fs, PlantState(s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1))
    cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1] = cst
    metrics_store(m, acc)
    return stop


@nb.njit(cache=True)
def _run_stage_rec(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                   fs, cs, stk, pre, meta, m, out):
    """:func:`run_stage` compiled with ``record=True``."""
    return run_stage(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                     fs, cs, stk, pre, meta, m, out, True, False)


@nb.njit(cache=True)
def _run_stage_norec(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                     fs, cs, stk, pre, meta, m, out):
    """:func:`run_stage` compiled with ``record=False``: without the recording block
    (fewer live values in the loop, fewer register spills)."""
    return run_stage(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                     fs, cs, stk, pre, meta, m, out, False, False)


@nb.njit(cache=True)
def _run_stage_fx_rec(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                      fs, cs, stk, pre, meta, m, out):
    """:func:`run_stage` with the effects of :mod:`piezo_env.plant.effects`, recording."""
    return run_stage(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                     fs, cs, stk, pre, meta, m, out, True, True)


@nb.njit(cache=True)
def _run_stage_fx_norec(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains,
                        mask, fs, cs, stk, pre, meta, m, out):
    """:func:`run_stage` with the effects, not recording."""
    return run_stage(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                     fs, cs, stk, pre, meta, m, out, False, True)


@nb.njit(cache=True)
def run_batch(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
              fs, cs, stk, pre, meta, m, out, record):
    """Advance ``n`` independent stages from tick k0 to k1 in one call.

    :param P: float64[n, NP] stage parameters (see :mod:`.layout`).
    :param B, A: float64[n, 4, 4] plant path coefficients.
    :param hkind: Everett kind of the plant's hysteresis (0 poly, 1 table).
    :param hcoef: float64[n, 2, 10] plant Everett coefficients per actuator.
    :param htable: float64[m, m] plant Everett table (kind 1) or a dummy.
    :param ccoef, ctable: the controller's Preisach model, same layout.
    :param r: float64[n, n_t] reference [µm].
    :param uff: float64[n, n_t, 2] feed-forward command per actuator [V], added to each axis's
        command before its compensator (``control.controller``; open loop: the whole command).
    :param noise: float64[n, n_t, 4] pre-drawn noise (seeded by the caller).
    :param seg_start: int64[n_seg] first tick of each gain segment (seg_start[0] = 0).
    :param seg_gains: float64[n, n_seg, NG] gain vectors.
    :param mask: uint8[n, n_t] ticks that count in the metrics.
    :param fs, cs: plant and controller state, float64[n, NFS] and [n, NCS].
    :param stk, pre, meta: Preisach states [n, 4, MAXD], [n, 4, MAXD], int64[n, 4, 2]
        (0, 1: plant actuators; 2, 3: controller models).
    :param m: float64[n, NM] metric accumulators.
    :param out: float64[n, n_t, NSIG] recorded signals (used only if ``record``).
    :returns: int64[n] tick at which each stage stopped (k1 unless it diverged).
    """
    n = P.shape[0]
    stop = np.empty(n, np.int64)
    for s in range(n):
        if m[s, M_STATUS] != STATUS_OK:
            stop[s] = int(m[s, M_STOP_TICK])
            continue
        if P[s, P_FX] != 0.0:
            raise ValueError("run_batch: a stage has effects on (P_FX = 1): run it with run_batch_fx (batch_kernel(P))")
        if record:
            stop[s] = _run_stage_rec(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, r[s], uff[s],
                                     noise[s], seg_start, seg_gains[s], mask[s], fs[s], cs[s], stk[s], pre[s], meta[s],
                                     m[s], out[s])
        else:
            stop[s] = _run_stage_norec(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, r[s],
                                       uff[s], noise[s], seg_start, seg_gains[s], mask[s], fs[s], cs[s], stk[s], pre[s],
                                       meta[s], m[s], out[s])
    return stop


@nb.njit(cache=True)
def run_batch_fx(k0, k1, P, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
                 fs, cs, stk, pre, meta, m, out, record):
    """:func:`run_batch` for batches with the effects of :mod:`piezo_env.plant.effects` on some
    stages (``P[s, P_FX] = 1``): those run the kernel's effects variant, the others the plain
    one. A separate entry point so that the plain kernel does not compile the effects variants."""
    n = P.shape[0]
    stop = np.empty(n, np.int64)
    for s in range(n):
        if m[s, M_STATUS] != STATUS_OK:
            stop[s] = int(m[s, M_STOP_TICK])
            continue
        fx = P[s, P_FX] != 0.0
        if fx and record:
            stop[s] = _run_stage_fx_rec(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, r[s],
                                        uff[s], noise[s], seg_start, seg_gains[s], mask[s], fs[s], cs[s], stk[s],
                                        pre[s], meta[s], m[s], out[s])
        elif fx:
            stop[s] = _run_stage_fx_norec(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable,
                                          r[s], uff[s], noise[s], seg_start, seg_gains[s], mask[s], fs[s], cs[s],
                                          stk[s], pre[s], meta[s], m[s], out[s])
        elif record:
            stop[s] = _run_stage_rec(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, r[s], uff[s],
                                     noise[s], seg_start, seg_gains[s], mask[s], fs[s], cs[s], stk[s], pre[s], meta[s],
                                     m[s], out[s])
        else:
            stop[s] = _run_stage_norec(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, r[s],
                                       uff[s], noise[s], seg_start, seg_gains[s], mask[s], fs[s], cs[s], stk[s], pre[s],
                                       meta[s], m[s], out[s])
    return stop


def batch_kernel(P):
    """The batch entry point for stage vectors ``P`` float64[n, NP]: :func:`run_batch_fx` if any
    stage has effects on, else :func:`run_batch` (a Python-level choice, outside the loop)."""
    return run_batch_fx if np.any(np.asarray(P)[..., P_FX] != 0.0) else run_batch


#: the four compiled variants of :func:`run_stage` under public names: the envs' step
#: (``envs/step_kernel.py``) calls them stage by stage on the episodes' own arrays
run_stage_rec, run_stage_norec, run_stage_fx_rec, run_stage_fx_norec = (_run_stage_rec, _run_stage_norec,
                                                                        _run_stage_fx_rec, _run_stage_fx_norec)
