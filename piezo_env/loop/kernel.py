"""The whole-episode kernel: plant plus controller for a batch of independent stages.

One call advances every stage from tick ``k0`` to ``k1`` (a whole episode, or one
decision period of an environment, with the state carried in arrays). Per tick, in the
order of Fig. 2-15: read the laser and V_e, compute (:func:`controller_tick`), write both
DAQ outputs; the plant then advances to the next sample. No Python object enters the loop.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..control.controller import controller_tick
from ..control.observer import observe_u_remain
from ..hysteresis.preisach import preisach_step, relax_step
from ..plant.amplifier import amplifier_step
from ..plant.charge import charge_solve
from ..plant.mechanics import siso_output, siso_update
from ..plant.sensing import daq_convert, laser_read
from .layout import *  # noqa: F403  (index constants)


@nb.njit(cache=True, inline="always")
def plant_write(p, fs, B, A, stk, pre, meta, hkind, hcoef, htable, u0, u1, y0, y1, res):
    """Apply this tick's DAQ outputs to the plant and advance it one sample.

    ``res`` (float64[8]) receives v_amp0, v_amp1, u_h0, u_h1, u_p0, u_p1, amp_hits, 0.
    """
    hits = 0.0
    ys = (y0, y1)
    for i in range(2):
        u = u0 if i == 0 else u1
        v, hit = amplifier_step(fs[FS_VAMP + i], u, p[P_AMP_GAIN], p[P_ABW], p[P_SLEW_STEP], p[P_VMIN], p[P_VMAX])
        hits += hit
        fs[FS_VAMP + i] = v
        x = relax_step(fs[FS_RELAX + i], v / REF_GAIN, p[P_RELAX_A])
        fs[FS_RELAX + i] = x
        hv = preisach_step(stk[i], pre[i], meta[i], x, hkind, hcoef[i], htable, p[P_HU_LO], p[P_HU_HI], p[P_HH])
        u_h = REF_GAIN * (hv - fs[FS_H0 + i])
        if i == 1:
            u_h *= p[P_HSCALE1]  # actuator 1's loss relative to actuator 0 (output scaling = Everett scaling)
        v_e, u_p = charge_solve(v, u_h, ys[i], p[P_CP2], p[P_CE], p[P_TEM2])
        fs[FS_VE + i] = v_e
        fs[FS_UP + i] = u_p
        res[i] = v
        res[2 + i] = u_h
        res[4 + i] = u_p
    up0 = fs[FS_UP] / REF_GAIN
    up1 = fs[FS_UP + 1] / REF_GAIN
    # y0 = G00 ũ0 + G10 ũ1, y1 = G01 ũ0 + G11 ũ1 (eq. 5.14); each path sees its own output
    siso_update(fs[FS_MECH + 0:FS_MECH + 3], B[0], A[0], up0, siso_output(fs[FS_MECH + 0:FS_MECH + 3]))
    siso_update(fs[FS_MECH + 3:FS_MECH + 6], B[1], A[1], up1, siso_output(fs[FS_MECH + 3:FS_MECH + 6]))
    siso_update(fs[FS_MECH + 6:FS_MECH + 9], B[2], A[2], up0, siso_output(fs[FS_MECH + 6:FS_MECH + 9]))
    siso_update(fs[FS_MECH + 9:FS_MECH + 12], B[3], A[3], up1, siso_output(fs[FS_MECH + 9:FS_MECH + 12]))
    res[6] = hits


@nb.njit(cache=True, inline="always")
def plant_positions(fs):
    """True positions (y0, y1) [µm] at this tick (outputs of the strictly proper paths)."""
    y0 = siso_output(fs[FS_MECH + 0:FS_MECH + 3]) + siso_output(fs[FS_MECH + 3:FS_MECH + 6])
    y1 = siso_output(fs[FS_MECH + 6:FS_MECH + 9]) + siso_output(fs[FS_MECH + 9:FS_MECH + 12])
    return y0, y1


@nb.njit(cache=True, inline="always")
def delay_outputs(fs, u0, u1, d):
    """Extra output delay of d samples (0 = none) through a ring buffer in the state."""
    if d <= 0:
        return u0, u1
    pos = int(fs[FS_FIFO_POS])
    o0 = fs[FS_FIFO + 2 * pos]
    o1 = fs[FS_FIFO + 2 * pos + 1]
    fs[FS_FIFO + 2 * pos] = u0
    fs[FS_FIFO + 2 * pos + 1] = u1
    fs[FS_FIFO_POS] = pos + 1 if pos + 1 < d else 0
    return o0, o1


@nb.njit(cache=True)
def run_stage(k0, k1, p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, seg_start, seg_gains, mask,
              fs, cs, stk, pre, meta, m, out, record):
    """Advance one stage from tick k0 to k1 (see :func:`run_batch` for the arguments)."""
    ctl = np.zeros(5)
    res = np.zeros(8)
    seg = 0
    nseg = seg_start.shape[0]
    while seg + 1 < nseg and seg_start[seg + 1] <= k0:
        seg += 1
    ckind = int(p[P_CKIND])
    delay = int(p[P_DELAY])
    trav = p[P_TRAVEL]
    for k in range(k0, k1):
        while seg + 1 < nseg and seg_start[seg + 1] <= k:
            seg += 1
        g = seg_gains[seg]
        # ---- read (Fig. 2-15: DAQmxReadAnalogF64, N1231AGetRawPosVel) ----
        y0, y1 = plant_positions(fs)
        if not (np.isfinite(y0) and np.isfinite(y1)) or abs(y0) > 1e6 or abs(y1) > 1e6:
            m[M_STATUS] = STATUS_DIVERGED
            m[M_STOP_TICK] = k
            return k
        y0m = laser_read(y0, noise[k, N_LASER0], p[P_LASER_RES])
        y1m = laser_read(y1, noise[k, N_LASER1], p[P_LASER_RES])
        ve0, h0 = daq_convert(fs[FS_VE] + noise[k, N_AI0], p[P_DAQ_LSB], p[P_DAQ_RANGE])
        ve1, h1 = daq_convert(fs[FS_VE + 1] + noise[k, N_AI1], p[P_DAQ_LSB], p[P_DAQ_RANGE])
        m[M_AI_CLIP] += h0 + h1
        # ---- compute ----
        controller_tick(y0m, y1m, r[k], uff[k], g, cs, stk[2:4], pre[2:4], meta[2:4], ckind, ccoef, ctable,
                        p[P_CU_LO], p[P_CU_HI], p[P_CH], ctl)
        # ---- write (DAQmxWriteAnalogF64), then the plant runs until the next clock ----
        u0, c0 = daq_convert(ctl[0], p[P_DAQ_LSB], p[P_DAQ_RANGE])
        u1, c1 = daq_convert(ctl[1], p[P_DAQ_LSB], p[P_DAQ_RANGE])
        m[M_AO_CLIP] += c0 + c1
        d0, d1 = delay_outputs(fs, u0, u1, delay)
        plant_write(p, fs, B, A, stk, pre, meta, hkind, hcoef, htable, d0, d1, y0, y1, res)
        m[M_AMP_HIT] += res[6]
        m[M_TICKS] += 1.0
        if abs(y0) > trav or abs(y1) > trav:
            m[M_TRAVEL] += 1.0
        # ---- metrics on the measured error (what the thesis could compute) ----
        if mask[k]:
            ea = r[k] - y0m
            eb = r[k] - y1m
            es = y0m - y1m
            m[M_N] += 1.0
            m[M_SA] += ea
            m[M_SA2] += ea * ea
            m[M_MINA] = min(m[M_MINA], ea)
            m[M_MAXA] = max(m[M_MAXA], ea)
            m[M_SB] += eb
            m[M_SB2] += eb * eb
            m[M_MINB] = min(m[M_MINB], eb)
            m[M_MAXB] = max(m[M_MAXB], eb)
            m[M_SS] += es
            m[M_SS2] += es * es
            m[M_MINS] = min(m[M_MINS], es)
            m[M_MAXS] = max(m[M_MAXS], es)
            m[M_U0SQ] += u0 * u0
            m[M_U1SQ] += u1 * u1
        if record:
            o = out[k]
            o[0] = r[k]
            o[1] = y0
            o[2] = y1
            o[3] = y0m
            o[4] = y1m
            o[5] = ctl[2]
            o[6] = ctl[0]
            o[7] = ctl[1]
            o[8] = ctl[3]
            o[9] = ctl[4]
            o[10] = res[0]
            o[11] = res[1]
            o[12] = res[2]
            o[13] = res[3]
            o[14] = res[4]
            o[15] = res[5]
            o[16] = ve0
            o[17] = ve1
            o[18] = observe_u_remain(ve0, y0m, p[P_OBS_CE], p[P_OBS_TEM], p[P_OBS_CP]) / REF_GAIN
            o[19] = observe_u_remain(ve1, y1m, p[P_OBS_CE], p[P_OBS_TEM], p[P_OBS_CP]) / REF_GAIN
    return k1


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
    :param uff: float64[n, n_t] feed-forward command added to u_ctrl [V].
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
        stop[s] = run_stage(k0, k1, P[s], B[s], A[s], hkind, hcoef[s], htable, ccoef[s], ctable, r[s], uff[s], noise[s],
                            seg_start, seg_gains[s], mask[s], fs[s], cs[s], stk[s], pre[s], meta[s], m[s],
                            out[s], record)
    return stop
