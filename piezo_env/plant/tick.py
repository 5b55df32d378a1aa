"""The one plant tick: DAQ → amplifier → Preisach loss → charge circuit → 2×2 mechanics.

Every compiled caller advances the plant through these functions, in the order of the
thesis's loop (Fig. 2-15): the whole-episode kernel (``loop/kernel.py``), the hardware twin
one sample clock at a time (``hardware/sim_backend.py``) and, through the kernel, the
open-loop per-axis runs of :meth:`piezo_env.Simulator.open_loop` (identification, the
diagnosis's proofs). The plain-Python reference (``loop/reference.py``) restates the same
equations independently, as the oracle the tests compare against.

One tick of the plant, split where the controller runs:

* :func:`plant_position` — the true positions y0, y1 [µm], outputs of the strictly proper
  paths (the z⁻¹ of eqs. 5.20-5.22 is the loop's read-compute-write delay);
* :func:`plant_sense` — what the sensors see at this clock: output-side effects (creep,
  drift, extra mode, cyclic error), the laser (noise, quantum) and the AI on V_e (noise;
  the caller quantises the reading where it uses it);
* :func:`plant_advance` — the write: the two DAQ outputs (clip, quantise), the extra output
  delay, per actuator the amplifier (gain, lag, slew, clamp), the input relaxation and the
  Preisach loss u_h, the charge circuit (V_e, u_p, eqs. 4.6-4.11), then the four SISO paths
  of eq. 5.14 advance to the next clock.

The state lives in two named tuples, so that a caller keeps it in registers across a whole
episode (the kernel: one stage-tick is a serial dependency chain, and a value stored into
an array and loaded back adds a store-forwarding latency to it) or loads and stores it
around one tick (the hardware twin): :func:`load_state` / :func:`store_state`. The
constants of a stage, folded once (:func:`plant_constants`), are a third named tuple.

Units: positions µm, voltages V (``u``, ``x`` DAQ-referred; ``v_amp``, ``u_h``, ``u_p``,
``V_e`` piezo side), capacitances µF, charges µC.
"""

from __future__ import annotations

from collections import namedtuple

import numba as nb
import numpy as np

from ..hysteresis.preisach import preisach_step, relax_step
from ..layout import (FS_H0, FS_LEAK, FS_MECH, FS_RELAX, FS_UP, FS_VAMP, FS_VE, FS_FIFO, FS_FIFO_POS, INV_REF_GAIN,
                      N_AI0, N_AI1, N_LASER0, N_LASER1, P_ABW, P_AMP_GAIN, P_CE, P_CP2, P_DAQ_LSB, P_DAQ_RANGE,
                      P_DELAY, P_HH, P_HSCALE1, P_HU_HI, P_HU_LO, P_LASER_RES, P_RELAX_A, P_SLEW_STEP, P_TEM2,
                      P_VMAX, P_VMIN, REF_GAIN)
from .amplifier import amplifier_step
from .charge import charge_solve, charge_solve_leak
from .effects import effects_read, leak_write, mode_write
from .mechanics import folded_first_state, siso_fold
from .sensing import daq_clipped, daq_convert, laser_read

__all__ = ["PlantConstants", "PlantState", "plant_constants", "load_state", "store_state", "plant_position",
           "plant_sense", "plant_advance", "actuator_step", "delay_outputs", "path_taps"]

PlantConstants = namedtuple("PlantConstants", [
    "amp_gain", "v_min", "v_max", "a_bw", "slew_step",      # amplifier (gain [V/V], clamp [V], lag, slew [V/tick])
    "c_p2", "c_e", "t_em2",                                  # charge circuit [µF, µF, µC/µm] (n stacks folded in)
    "relax_a", "hscale1", "hu_lo", "hu_hi", "hh",            # hysteresis input relaxation, actuator-1 scale, plane
    "lsb", "daq_range", "laser_res", "delay",                # DAQ step and span [V], laser quantum [µm], extra delay
    "h00", "h01",                                            # Preisach outputs at rest (u_h(rest) = 0)
    "c00", "c10", "c01", "c11",                              # path taps (b1, b2, b3, a1, a2, a3), see path_taps
    "kw", "ky", "kh", "kl",                                  # folded first-state constants per path (4-tuples)
])
"""A stage's plant constants, folded once per call (see :func:`plant_constants`)."""

PlantState = namedtuple("PlantState", ["s00", "s10", "s01", "s11", "v_amp0", "v_amp1", "x0", "x1",
                                       "v_e0", "v_e1", "u_p0", "u_p1"])
"""The plant's state between two clocks: the four SISO path states (3-tuples; y0 ← u0, y0 ← u1,
y1 ← u0, y1 ← u1), the amplifier outputs [V], the relaxed hysteresis inputs [DAQ V], V_e and u_p
after the last write [V]. The Preisach stacks, the delay FIFO and the effects' states stay in
their arrays."""


@nb.njit(cache=True, inline="always")
def path_taps(B, A, j):
    """(b1, b2, b3, a1, a2, a3) of plant path j (b0 = 0, a0 = 1), the taps of :func:`siso_fold`."""
    return (B[j, 1], B[j, 2], B[j, 3], A[j, 1], A[j, 2], A[j, 3])


@nb.njit(cache=True, inline="always")
def plant_constants(p, B, A, fs):
    """Fold a stage's constants once: the stage vector ``p`` (``layout.P_*``), the path
    coefficients ``B, A`` float64[4, 4], and the rest outputs of the Preisach operators (in ``fs``).

    The first mechanical state of each path is the next tick's output, on the loop's
    dependency chain. With the charge circuit substituted (``plant.charge``),
    ``b1·ũ = kw·v_amp − ky·y − kh·(h − h0) [+ kl·L]`` (``plant.mechanics.folded_first_state``):
    ``k2 = 1/(1 + c_e/c_p2)``, ``kq = (1 − k2)/REF_GAIN``, ``ky = k2·(T_em2/2)/c_p2/REF_GAIN``,
    ``kw = b1·kq``, ``kh = kw·REF_GAIN·s`` (s = 1, or actuator 1's scale), ``kl = b1·k2/c_p2/REF_GAIN``
    (the leak of c_e, ``plant.effects``).
    """
    c_p2, c_e, t_em2 = p[P_CP2], p[P_CE], p[P_TEM2]
    hscale1 = p[P_HSCALE1]
    c00, c10, c01, c11 = path_taps(B, A, 0), path_taps(B, A, 1), path_taps(B, A, 2), path_taps(B, A, 3)
    k2 = np.divide(1.0, 1.0 + np.divide(c_e, c_p2))
    kq = INV_REF_GAIN * (1.0 - k2)
    ky = INV_REF_GAIN * (k2 * np.divide(t_em2 * 0.5, c_p2))
    kw00, kw10, kw01, kw11 = c00[0] * kq, c10[0] * kq, c01[0] * kq, c11[0] * kq
    kl = INV_REF_GAIN * np.divide(k2, c_p2)
    return PlantConstants(
        p[P_AMP_GAIN], p[P_VMIN], p[P_VMAX], p[P_ABW], p[P_SLEW_STEP],
        c_p2, c_e, t_em2,
        p[P_RELAX_A], hscale1, p[P_HU_LO], p[P_HU_HI], p[P_HH],
        p[P_DAQ_LSB], p[P_DAQ_RANGE], p[P_LASER_RES], int(p[P_DELAY]),
        fs[FS_H0], fs[FS_H0 + 1],
        c00, c10, c01, c11,
        (kw00, kw10, kw01, kw11),
        (c00[0] * ky, c10[0] * ky, c01[0] * ky, c11[0] * ky),
        (kw00 * REF_GAIN, kw10 * (REF_GAIN * hscale1), kw01 * REF_GAIN, kw11 * (REF_GAIN * hscale1)),
        (c00[0] * kl, c10[0] * kl, c01[0] * kl, c11[0] * kl))


@nb.njit(cache=True, inline="always")
def load_state(fs):
    """The :data:`PlantState` stored in the state vector ``fs`` (``layout.FS_*``)."""
    m = FS_MECH
    return PlantState((fs[m + 0], fs[m + 1], fs[m + 2]), (fs[m + 3], fs[m + 4], fs[m + 5]),
                      (fs[m + 6], fs[m + 7], fs[m + 8]), (fs[m + 9], fs[m + 10], fs[m + 11]),
                      fs[FS_VAMP], fs[FS_VAMP + 1], fs[FS_RELAX], fs[FS_RELAX + 1],
                      fs[FS_VE], fs[FS_VE + 1], fs[FS_UP], fs[FS_UP + 1])


@nb.njit(cache=True, inline="always")
def store_state(fs, st):
    """Write a :data:`PlantState` back into ``fs``."""
    m = FS_MECH
    fs[m + 0], fs[m + 1], fs[m + 2] = st.s00
    fs[m + 3], fs[m + 4], fs[m + 5] = st.s10
    fs[m + 6], fs[m + 7], fs[m + 8] = st.s01
    fs[m + 9], fs[m + 10], fs[m + 11] = st.s11
    fs[FS_VAMP], fs[FS_VAMP + 1], fs[FS_RELAX], fs[FS_RELAX + 1] = st.v_amp0, st.v_amp1, st.x0, st.x1
    fs[FS_VE], fs[FS_VE + 1], fs[FS_UP], fs[FS_UP + 1] = st.v_e0, st.v_e1, st.u_p0, st.u_p1


@nb.njit(cache=True, inline="always")
def plant_position(st):
    """True positions (y0, y1) [µm] at this clock: y0 = G00 ũ0 + G10 ũ1, y1 = G01 ũ0 + G11 ũ1
    (eq. 5.14), the outputs of the strictly proper paths before this tick's input."""
    return st.s00[0] + st.s10[0], st.s01[0] + st.s11[0]


@nb.njit(cache=True, inline="always")
def plant_sense(pc, p, fs, st, y0, y1, noise, k, fx):
    """What the sensors read at clock k (Fig. 2-15: DAQmxReadAnalogF64, N1231AGetRawPosVel).

    :param y0, y1: :func:`plant_position` [µm].
    :param noise: float64[n_t, 4] pre-drawn noise (``layout.N_*``); row ``k`` is used.
    :param fx: compile-time switch of the output-side effects (``plant.effects``; they
        advance their state here: one sense per clock).
    :returns: (yt0, yt1 true positions with the effects [µm], y0m, y1m laser readings [µm],
        ai0, ai1 = V_e + AI noise [V] before the converter (:func:`daq_convert` where used),
        the number of AI channels that clip).
    """
    if fx:
        yt0, yt1, ys0, ys1 = effects_read(p, fs, y0, y1)
    else:
        yt0, yt1, ys0, ys1 = y0, y1, y0, y1
    y0m = laser_read(ys0, noise[k, N_LASER0], pc.laser_res)
    y1m = laser_read(ys1, noise[k, N_LASER1], pc.laser_res)
    ai0 = st.v_e0 + noise[k, N_AI0]
    ai1 = st.v_e1 + noise[k, N_AI1]
    clips = daq_clipped(ai0, pc.lsb, pc.daq_range) + daq_clipped(ai1, pc.lsb, pc.daq_range)
    return yt0, yt1, y0m, y1m, ai0, ai1, clips


@nb.njit(cache=True, inline="always")
def actuator_step(v_prev, x_prev, u, stk, pre, meta, hkind, hcoef, htable, pc, h0):
    """Amplifier, input relaxation and Preisach loss of one actuator for the DAQ output u [V].

    :returns: (v_amp [V], limit hit, relaxed input x [DAQ V], Preisach output minus its rest
        value h0; u_h = REF_GAIN · that, times actuator 1's scale).
    """
    v, hit = amplifier_step(v_prev, u, pc.amp_gain, pc.a_bw, pc.slew_step, pc.v_min, pc.v_max)
    x = relax_step(x_prev, v * INV_REF_GAIN, pc.relax_a)
    hv = preisach_step(stk, pre, meta, x, hkind, hcoef, htable, pc.hu_lo, pc.hu_hi, pc.hh)
    return v, hit, x, hv - h0


@nb.njit(cache=True, inline="always")
def delay_outputs(fs, u0, u1, d):
    """Extra output delay of d samples (0 = none) through a ring buffer in the state ``fs``."""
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
def plant_advance(pc, p, fs, st, y0, y1, cmd0, cmd1, stk0, pre0, meta0, stk1, pre1, meta1, hkind, hcoef0, hcoef1,
                  htable, fx):
    """Write the two DAQ commands [V] and advance the plant to the next clock.

    :param y0, y1: this clock's true positions (:func:`plant_position`) [µm]: the charge
        circuit's Δ_p = y/2 (eq. 4.1) and the mechanics' feedback.
    :param stk0, pre0, meta0, stk1, pre1, meta1: the two actuators' Preisach states.
    :param hcoef0, hcoef1: their Everett coefficients (``hkind``, ``htable``: ``hysteresis.preisach``).
    :param fx: compile-time switch of the effects (leak of c_e, extra mode).
    :returns: (new :data:`PlantState`, u0, u1 the DAQ outputs [V] (before the extra delay),
        the number of clipped outputs, the number of amplifier limit hits, u_h0, u_h1 [V]).
    """
    u0, c0 = daq_convert(cmd0, pc.lsb, pc.daq_range)
    u1, c1 = daq_convert(cmd1, pc.lsb, pc.daq_range)
    d0, d1 = delay_outputs(fs, u0, u1, pc.delay)
    v_amp0, hit0, x0, dh0 = actuator_step(st.v_amp0, st.x0, d0, stk0, pre0, meta0, hkind, hcoef0, htable, pc, pc.h00)
    v_amp1, hit1, x1, dh1 = actuator_step(st.v_amp1, st.x1, d1, stk1, pre1, meta1, hkind, hcoef1, htable, pc, pc.h01)
    u_h0 = REF_GAIN * dh0
    u_h1 = REF_GAIN * dh1 * pc.hscale1  # actuator 1's loss relative to actuator 0 (output scaling = Everett scaling)
    kw, ky, kh, kl = pc.kw, pc.ky, pc.kh, pc.kl
    s00, s10, s01, s11 = st.s00, st.s10, st.s01, st.s11
    if fx:
        lk0, lk1 = fs[FS_LEAK], fs[FS_LEAK + 1]
        v_e0, u_p0 = charge_solve_leak(v_amp0, u_h0, y0, pc.c_p2, pc.c_e, pc.t_em2, lk0)
        v_e1, u_p1 = charge_solve_leak(v_amp1, u_h1, y1, pc.c_p2, pc.c_e, pc.t_em2, lk1)
    else:
        v_e0, u_p0 = charge_solve(v_amp0, u_h0, y0, pc.c_p2, pc.c_e, pc.t_em2)
        v_e1, u_p1 = charge_solve(v_amp1, u_h1, y1, pc.c_p2, pc.c_e, pc.t_em2)
    up0 = u_p0 * INV_REF_GAIN
    up1 = u_p1 * INV_REF_GAIN
    # y0 = G00 ũ0 + G10 ũ1, y1 = G01 ũ0 + G11 ũ1 (eq. 5.14); each path sees its own output.
    # The first state, next tick's output, is on the loop's dependency chain: with the
    # charge circuit substituted, only one multiply and one subtract follow the Preisach
    # output (plant_constants); the other states use ũ.
    if fx:
        s00 = siso_fold(s00, pc.c00, up0, folded_first_state(s00, pc.c00, v_amp0, y0, dh0, kw[0], ky[0], kh[0])
                        + kl[0] * lk0)
        s10 = siso_fold(s10, pc.c10, up1, folded_first_state(s10, pc.c10, v_amp1, y1, dh1, kw[1], ky[1], kh[1])
                        + kl[1] * lk1)
        s01 = siso_fold(s01, pc.c01, up0, folded_first_state(s01, pc.c01, v_amp0, y0, dh0, kw[2], ky[2], kh[2])
                        + kl[2] * lk0)
        s11 = siso_fold(s11, pc.c11, up1, folded_first_state(s11, pc.c11, v_amp1, y1, dh1, kw[3], ky[3], kh[3])
                        + kl[3] * lk1)
        mode_write(p, fs, up0, up1)
        leak_write(p, fs, v_e0, v_e1)
    else:
        s00 = siso_fold(s00, pc.c00, up0, folded_first_state(s00, pc.c00, v_amp0, y0, dh0, kw[0], ky[0], kh[0]))
        s10 = siso_fold(s10, pc.c10, up1, folded_first_state(s10, pc.c10, v_amp1, y1, dh1, kw[1], ky[1], kh[1]))
        s01 = siso_fold(s01, pc.c01, up0, folded_first_state(s01, pc.c01, v_amp0, y0, dh0, kw[2], ky[2], kh[2]))
        s11 = siso_fold(s11, pc.c11, up1, folded_first_state(s11, pc.c11, v_amp1, y1, dh1, kw[3], ky[3], kh[3]))
    st = PlantState(s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1)
    return st, u0, u1, c0 + c1, hit0 + hit1, u_h0, u_h1
