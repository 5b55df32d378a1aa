"""The whole-episode kernel: plant plus controller for a batch of independent stages.

One call advances every stage from tick ``k0`` to ``k1`` (a whole episode, or one
decision period of an environment, with the state carried in arrays). Per tick, in the
order of Fig. 2-15: read the laser and V_e, compute (:func:`~piezo_env.control.controller.controller_core`), write both
DAQ outputs; the plant then advances to the next sample. No Python object enters the loop.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..control.controller import CS_F1_0, CS_F1_1, CS_INTEG, CS_PREV0, CS_PREV1, CS_SYNC, CS_YF, controller_core
from ..control.observer import observe_u_remain
from ..hysteresis.preisach import preisach_step, relax_step
from ..plant.amplifier import amplifier_step
from ..plant.charge import charge_solve, charge_solve_leak
from ..plant.effects import effects_read, leak_write, mode_write
from ..plant.mechanics import folded_first_state, siso_fold
from ..plant.sensing import daq_clipped, daq_convert, laser_read
from ..layout import *  # noqa: F403  (index constants)


@nb.njit(cache=True, inline="always")
def actuator_step(v_prev, x_prev, u, stk, pre, meta, hkind, hcoef, htable, amp_gain, a_bw, slew_step, v_min, v_max,
                  relax_a, hu_lo, hu_hi, hh, h0):
    """Amplifier, input relaxation and Preisach loss of one actuator for the DAQ output u.

    :returns: (v_amp, limit hit, relaxed input x, Preisach output minus its rest value h0;
        u_h = REF_GAIN · that, before actuator 1's output scaling).
    """
    v, hit = amplifier_step(v_prev, u, amp_gain, a_bw, slew_step, v_min, v_max)
    x = relax_step(x_prev, v * INV_REF_GAIN, relax_a)
    hv = preisach_step(stk, pre, meta, x, hkind, hcoef, htable, hu_lo, hu_hi, hh)
    return v, hit, x, hv - h0


@nb.njit(cache=True, inline="always")
def path_coefficients(B, A, j):
    """(b1, b2, b3, a1, a2, a3) of plant path j, for :func:`siso_step` (b0 = 0, a0 = 1)."""
    return (B[j, 1], B[j, 2], B[j, 3], A[j, 1], A[j, 2], A[j, 3])


@nb.njit(cache=True, inline="always")
def gain_tuple(seg_gains, seg):
    """The NG = 10 gains of segment ``seg`` as a tuple (read with the constants of control.gains).

    Read once per segment, not per tick: a row view ``seg_gains[seg]`` kept alive across
    the tick leaves an atomic incref/decref pair in the loop.
    """
    g = seg_gains[seg]
    return (g[0], g[1], g[2], g[3], g[4], g[5], g[6], g[7], g[8], g[9])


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
    accumulators live in local variables for the whole call and are written back to their
    arrays once at the end.  In arrays they cost a store and a reload (store forwarding)
    on the chain, and every store may alias every other array, so LLVM reloads them all.
    Only the Preisach stacks, the output FIFO and the recording stay in memory.
    """
    # ---- parameters ----
    amp_gain, v_min, v_max, a_bw, slew_step = p[P_AMP_GAIN], p[P_VMIN], p[P_VMAX], p[P_ABW], p[P_SLEW_STEP]
    c_p2, c_e, t_em2 = p[P_CP2], p[P_CE], p[P_TEM2]
    relax_a, hscale1, hu_lo, hu_hi, hh = p[P_RELAX_A], p[P_HSCALE1], p[P_HU_LO], p[P_HU_HI], p[P_HH]
    lsb, daq_range, laser_res, trav = p[P_DAQ_LSB], p[P_DAQ_RANGE], p[P_LASER_RES], p[P_TRAVEL]
    obs_cp, obs_ce, obs_tem = p[P_OBS_CP], p[P_OBS_CE], p[P_OBS_TEM]
    cu_lo, cu_hi, ch = p[P_CU_LO], p[P_CU_HI], p[P_CH]
    ckind = int(p[P_CKIND])
    fb_charge = p[P_FB_CHARGE] != 0.0
    fb_k0, fb_c0, fb_k1, fb_c1 = p[P_FB_K0], p[P_FB_C0], p[P_FB_K1], p[P_FB_C1]
    delay = int(p[P_DELAY])
    c00, c10, c01, c11 = path_coefficients(B, A, 0), path_coefficients(B, A, 1), path_coefficients(B, A, 2), \
        path_coefficients(B, A, 3)
    h00, h01 = fs[FS_H0], fs[FS_H0 + 1]
    # ---- folded constants of the plant's first mechanical state (see the loop) ----
    k2 = np.divide(1.0, 1.0 + np.divide(c_e, c_p2))
    kq = INV_REF_GAIN * (1.0 - k2)
    ky = INV_REF_GAIN * (k2 * np.divide(t_em2 * 0.5, c_p2))
    kw00, kw10, kw01, kw11 = c00[0] * kq, c10[0] * kq, c01[0] * kq, c11[0] * kq
    ky00, ky10, ky01, ky11 = c00[0] * ky, c10[0] * ky, c01[0] * ky, c11[0] * ky
    kh00, kh01 = kw00 * REF_GAIN, kw01 * REF_GAIN
    kh10, kh11 = kw10 * (REF_GAIN * hscale1), kw11 * (REF_GAIN * hscale1)
    # leak of c_e (fx): b1·ũ gains b1 · k2 / c_p2 / REF_GAIN · L (plant/effects.py)
    kl = INV_REF_GAIN * np.divide(k2, c_p2)
    kl00, kl10, kl01, kl11 = c00[0] * kl, c10[0] * kl, c01[0] * kl, c11[0] * kl
    # ---- state ----
    s00 = (fs[FS_MECH + 0], fs[FS_MECH + 1], fs[FS_MECH + 2])    # y0 <- u0
    s10 = (fs[FS_MECH + 3], fs[FS_MECH + 4], fs[FS_MECH + 5])    # y0 <- u1
    s01 = (fs[FS_MECH + 6], fs[FS_MECH + 7], fs[FS_MECH + 8])    # y1 <- u0
    s11 = (fs[FS_MECH + 9], fs[FS_MECH + 10], fs[FS_MECH + 11])  # y1 <- u1
    v_amp0, v_amp1, x0, x1 = fs[FS_VAMP], fs[FS_VAMP + 1], fs[FS_RELAX], fs[FS_RELAX + 1]
    v_e0, v_e1, u_p0, u_p1 = fs[FS_VE], fs[FS_VE + 1], fs[FS_UP], fs[FS_UP + 1]
    cst = (cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1])
    # ---- metric accumulators (same update order as before, so the sums are bit-equal) ----
    n_m, sa, sa2, mina, maxa = m[M_N], m[M_SA], m[M_SA2], m[M_MINA], m[M_MAXA]
    sb, sb2, minb, maxb = m[M_SB], m[M_SB2], m[M_MINB], m[M_MAXB]
    ss, ss2, mins, maxs = m[M_SS], m[M_SS2], m[M_MINS], m[M_MAXS]
    u0sq, u1sq, ao_clip, amp_hit, ai_clip = m[M_U0SQ], m[M_U1SQ], m[M_AO_CLIP], m[M_AMP_HIT], m[M_AI_CLIP]
    travel, ticks = m[M_TRAVEL], m[M_TICKS]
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
        # true positions: outputs of the strictly proper paths (siso_output = s[0])
        y0 = s00[0] + s10[0]
        y1 = s01[0] + s11[0]
        if not (np.isfinite(y0) and np.isfinite(y1)) or abs(y0) > 1e6 or abs(y1) > 1e6:
            m[M_STATUS] = STATUS_DIVERGED
            m[M_STOP_TICK] = k
            stop = k
            break
        ku = np.uint64(k)  # k >= 0: an unsigned index needs no negative-index wraparound code
        rk = r[ku]
        if fx:  # creep, drift, extra mode (the true position), cyclic error (what the laser sees)
            yt0, yt1, ys0, ys1 = effects_read(p, fs, y0, y1)
        else:
            yt0, yt1, ys0, ys1 = y0, y1, y0, y1
        y0m = laser_read(ys0, noise[ku, N_LASER0], laser_res)
        y1m = laser_read(ys1, noise[ku, N_LASER1], laser_res)
        # V_e as the AI reads it; quantised only where it is used (charge feedback, the
        # recording): the thesis loop itself only counts its clips
        ai0 = v_e0 + noise[ku, N_AI0]
        ai1 = v_e1 + noise[ku, N_AI1]
        ai_clip += daq_clipped(ai0, lsb, daq_range) + daq_clipped(ai1, lsb, daq_range)
        # ---- compute (charge feedback: the controller sees K·V_e + C instead of the laser) ----
        yc0, yc1 = y0m, y1m
        if fb_charge:
            yc0 = fb_k0 * daq_convert(ai0, lsb, daq_range)[0] + fb_c0
            yc1 = fb_k1 * daq_convert(ai1, lsb, daq_range)[0] + fb_c1
        ctl, cst = controller_core(yc0, yc1, rk, uff[ku], g, cst, cstk, cpre, cmeta, ckind, ccoef, ctable,
                                   cu_lo, cu_hi, ch)
        # ---- write (DAQmxWriteAnalogF64), then the plant runs until the next clock ----
        u0, c0 = daq_convert(ctl[0], lsb, daq_range)
        u1, c1 = daq_convert(ctl[1], lsb, daq_range)
        ao_clip += c0 + c1
        d0, d1 = delay_outputs(fs, u0, u1, delay)
        v_amp0, hit0, x0, dh0 = actuator_step(v_amp0, x0, d0, stk0, pre0, meta0, hkind, hcoef0, htable,
                                               amp_gain, a_bw, slew_step, v_min, v_max, relax_a, hu_lo, hu_hi, hh, h00)
        v_amp1, hit1, x1, dh1 = actuator_step(v_amp1, x1, d1, stk1, pre1, meta1, hkind, hcoef1, htable,
                                               amp_gain, a_bw, slew_step, v_min, v_max, relax_a, hu_lo, hu_hi, hh, h01)
        u_h0 = REF_GAIN * dh0
        u_h1 = REF_GAIN * dh1 * hscale1  # actuator 1's loss relative to actuator 0 (output scaling = Everett scaling)
        if fx:
            lk0, lk1 = fs[FS_LEAK], fs[FS_LEAK + 1]
            v_e0, u_p0 = charge_solve_leak(v_amp0, u_h0, y0, c_p2, c_e, t_em2, lk0)
            v_e1, u_p1 = charge_solve_leak(v_amp1, u_h1, y1, c_p2, c_e, t_em2, lk1)
        else:
            lk0, lk1 = 0.0, 0.0
            v_e0, u_p0 = charge_solve(v_amp0, u_h0, y0, c_p2, c_e, t_em2)
            v_e1, u_p1 = charge_solve(v_amp1, u_h1, y1, c_p2, c_e, t_em2)
        up0 = u_p0 * INV_REF_GAIN
        up1 = u_p1 * INV_REF_GAIN
        # y0 = G00 ũ0 + G10 ũ1, y1 = G01 ũ0 + G11 ũ1 (eq. 5.14); each path sees its own output.
        # The first state, next tick's output, is on the loop's dependency chain: with the
        # charge circuit substituted, b1·ũ = kw·v_amp − ky·y − kh·(hv − h0), so only one
        # multiply and one subtract follow the Preisach output (the other states use ũ).
        if fx:
            s00 = siso_fold(s00, c00, up0, folded_first_state(s00, c00, v_amp0, y0, dh0, kw00, ky00, kh00)
                            + kl00 * lk0)
            s10 = siso_fold(s10, c10, up1, folded_first_state(s10, c10, v_amp1, y1, dh1, kw10, ky10, kh10)
                            + kl10 * lk1)
            s01 = siso_fold(s01, c01, up0, folded_first_state(s01, c01, v_amp0, y0, dh0, kw01, ky01, kh01)
                            + kl01 * lk0)
            s11 = siso_fold(s11, c11, up1, folded_first_state(s11, c11, v_amp1, y1, dh1, kw11, ky11, kh11)
                            + kl11 * lk1)
            mode_write(p, fs, up0, up1)
            leak_write(p, fs, v_e0, v_e1)
        else:
            s00 = siso_fold(s00, c00, up0, folded_first_state(s00, c00, v_amp0, y0, dh0, kw00, ky00, kh00))
            s10 = siso_fold(s10, c10, up1, folded_first_state(s10, c10, v_amp1, y1, dh1, kw10, ky10, kh10))
            s01 = siso_fold(s01, c01, up0, folded_first_state(s01, c01, v_amp0, y0, dh0, kw01, ky01, kh01))
            s11 = siso_fold(s11, c11, up1, folded_first_state(s11, c11, v_amp1, y1, dh1, kw11, ky11, kh11))
        amp_hit += 0.0 + hit0 + hit1
        ticks += 1.0
        if abs(yt0) > trav or abs(yt1) > trav:
            travel += 1.0
        # ---- metrics on the measured error (what the thesis could compute) ----
        if mask[ku]:
            ea = rk - y0m
            eb = rk - y1m
            es = y0m - y1m
            n_m += 1.0
            sa += ea
            sa2 += ea * ea
            mina = min(mina, ea)
            maxa = max(maxa, ea)
            sb += eb
            sb2 += eb * eb
            minb = min(minb, eb)
            maxb = max(maxb, eb)
            ss += es
            ss2 += es * es
            mins = min(mins, es)
            maxs = max(maxs, es)
            u0sq += u0 * u0
            u1sq += u1 * u1
        if record:
            ve0 = daq_convert(ai0, lsb, daq_range)[0]
            ve1 = daq_convert(ai1, lsb, daq_range)[0]
            o = out[k]
            o[0] = rk
            o[1] = yt0
            o[2] = yt1
            o[3] = y0m
            o[4] = y1m
            o[5] = ctl[2]
            o[6] = ctl[0]
            o[7] = ctl[1]
            o[8] = ctl[3]
            o[9] = ctl[4]
            o[10] = v_amp0
            o[11] = v_amp1
            o[12] = u_h0
            o[13] = u_h1
            o[14] = u_p0
            o[15] = u_p1
            o[16] = ve0
            o[17] = ve1
            o[18] = observe_u_remain(ve0, y0m, obs_ce, obs_tem, obs_cp) / REF_GAIN
            o[19] = observe_u_remain(ve1, y1m, obs_ce, obs_tem, obs_cp) / REF_GAIN
    # ---- write the state back (also after a divergence: the state at the start of that tick) ----
    fs[FS_MECH + 0], fs[FS_MECH + 1], fs[FS_MECH + 2] = s00
    fs[FS_MECH + 3], fs[FS_MECH + 4], fs[FS_MECH + 5] = s10
    fs[FS_MECH + 6], fs[FS_MECH + 7], fs[FS_MECH + 8] = s01
    fs[FS_MECH + 9], fs[FS_MECH + 10], fs[FS_MECH + 11] = s11
    fs[FS_VAMP], fs[FS_VAMP + 1], fs[FS_RELAX], fs[FS_RELAX + 1] = v_amp0, v_amp1, x0, x1
    fs[FS_VE], fs[FS_VE + 1], fs[FS_UP], fs[FS_UP + 1] = v_e0, v_e1, u_p0, u_p1
    cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1] = cst
    m[M_N], m[M_SA], m[M_SA2], m[M_MINA], m[M_MAXA] = n_m, sa, sa2, mina, maxa
    m[M_SB], m[M_SB2], m[M_MINB], m[M_MAXB] = sb, sb2, minb, maxb
    m[M_SS], m[M_SS2], m[M_MINS], m[M_MAXS] = ss, ss2, mins, maxs
    m[M_U0SQ], m[M_U1SQ], m[M_AO_CLIP], m[M_AMP_HIT], m[M_AI_CLIP] = u0sq, u1sq, ao_clip, amp_hit, ai_clip
    m[M_TRAVEL], m[M_TICKS] = travel, ticks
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
