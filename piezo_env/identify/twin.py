"""Per-axis open-loop recordings from the twin, for identification experiments.

:class:`piezo_env.Simulator` drives both actuators with the same feed-forward command
(``uff`` is one array per stage), so a run with one axis excited and the other at 0 V
(thesis ch. 5.2: one G column at a time) cannot be made through it. This module runs the
plant part of the twin's tick (the kernel's own helpers: ``kernel.actuator_step``,
``plant.charge.charge_solve``, ``plant.mechanics.siso_step``, the DAQ and laser models)
in a short open-loop kernel with a separate DAQ command per axis, in the order of
``kernel.run_stage`` (Fig. 2-15): read the laser and V_e (with the simulator's seeded
noise), write the two quantised DAQ outputs, advance the plant. No controller runs, so
this must equal a Simulator open-loop run with compensation off whenever the two
commands are equal: ``tests/test_identify.py`` checks that, so a later change of the
kernel's plant order shows up there.

(The small change that would make this unnecessary: let ``Simulator.run_batch`` accept a
per-axis ``uff`` of shape ``[n, n_t, 2]`` and pass ``uff[k, 0]``/``uff[k, 1]`` to
``controller_tick`` in ``kernel.run_stage``.)
"""

from __future__ import annotations

import numba as nb
import numpy as np

from .. import layout as L
from ..loop.kernel import actuator_step, delay_outputs, path_coefficients
from ..plant.charge import charge_solve_leak
from ..plant.effects import effects_read, leak_write, mode_write
from ..plant.mechanics import siso_step
from ..plant.sensing import daq_convert, laser_read
from ..references import Reference

__all__ = ["open_loop", "OPEN_LOOP_SIGNALS", "single_axis"]

#: columns of the recording returned by :func:`open_loop`
OPEN_LOOP_SIGNALS = ("u0", "u1", "y0", "y1", "y0_meas", "y1_meas", "v_e0", "v_e1",
                     "v_amp0", "v_amp1", "u_h0", "u_h1", "u_p0", "u_p1")


@nb.njit(cache=True)
def _open_loop_kernel(p, B, A, hkind, hcoef, htable, cmd, noise, fs, stk, pre, meta, out):
    """The plant part of ``kernel.run_stage`` (same helpers, same order), no controller."""
    amp_gain, v_min, v_max, a_bw, slew = p[L.P_AMP_GAIN], p[L.P_VMIN], p[L.P_VMAX], p[L.P_ABW], p[L.P_SLEW_STEP]
    c_p2, c_e, t_em2 = p[L.P_CP2], p[L.P_CE], p[L.P_TEM2]
    relax_a, hscale1, hu_lo, hu_hi, hh = p[L.P_RELAX_A], p[L.P_HSCALE1], p[L.P_HU_LO], p[L.P_HU_HI], p[L.P_HH]
    lsb, daq_range, laser_res = p[L.P_DAQ_LSB], p[L.P_DAQ_RANGE], p[L.P_LASER_RES]
    delay = int(p[L.P_DELAY])
    c00, c10, c01, c11 = path_coefficients(B, A, 0), path_coefficients(B, A, 1), path_coefficients(B, A, 2), \
        path_coefficients(B, A, 3)
    h00, h01 = fs[L.FS_H0], fs[L.FS_H0 + 1]
    s00 = (fs[L.FS_MECH + 0], fs[L.FS_MECH + 1], fs[L.FS_MECH + 2])
    s10 = (fs[L.FS_MECH + 3], fs[L.FS_MECH + 4], fs[L.FS_MECH + 5])
    s01 = (fs[L.FS_MECH + 6], fs[L.FS_MECH + 7], fs[L.FS_MECH + 8])
    s11 = (fs[L.FS_MECH + 9], fs[L.FS_MECH + 10], fs[L.FS_MECH + 11])
    v_amp0, v_amp1, x0, x1 = fs[L.FS_VAMP], fs[L.FS_VAMP + 1], fs[L.FS_RELAX], fs[L.FS_RELAX + 1]
    v_e0, v_e1 = fs[L.FS_VE], fs[L.FS_VE + 1]
    fx = p[L.P_FX] != 0.0  # output-side effects (plant/effects.py)
    for k in range(cmd.shape[0]):
        # read
        y0 = s00[0] + s10[0]
        y1 = s01[0] + s11[0]
        yt0, yt1, ys0, ys1 = y0, y1, y0, y1
        if fx:
            yt0, yt1, ys0, ys1 = effects_read(p, fs, y0, y1)
        y0m = laser_read(ys0, noise[k, L.N_LASER0], laser_res)
        y1m = laser_read(ys1, noise[k, L.N_LASER1], laser_res)
        ve0, _h0 = daq_convert(v_e0 + noise[k, L.N_AI0], lsb, daq_range)
        ve1, _h1 = daq_convert(v_e1 + noise[k, L.N_AI1], lsb, daq_range)
        # write
        u0, _c0 = daq_convert(cmd[k, 0], lsb, daq_range)
        u1, _c1 = daq_convert(cmd[k, 1], lsb, daq_range)
        d0, d1 = delay_outputs(fs, u0, u1, delay)
        # plant
        v_amp0, _hit0, x0, dh0 = actuator_step(v_amp0, x0, d0, stk[0], pre[0], meta[0], hkind, hcoef[0], htable,
                                                amp_gain, a_bw, slew, v_min, v_max, relax_a, hu_lo, hu_hi, hh, h00)
        v_amp1, _hit1, x1, dh1 = actuator_step(v_amp1, x1, d1, stk[1], pre[1], meta[1], hkind, hcoef[1], htable,
                                                amp_gain, a_bw, slew, v_min, v_max, relax_a, hu_lo, hu_hi, hh, h01)
        u_h0 = L.REF_GAIN * dh0
        u_h1 = L.REF_GAIN * dh1 * hscale1
        v_e0, u_p0 = charge_solve_leak(v_amp0, u_h0, y0, c_p2, c_e, t_em2, fs[L.FS_LEAK])
        v_e1, u_p1 = charge_solve_leak(v_amp1, u_h1, y1, c_p2, c_e, t_em2, fs[L.FS_LEAK + 1])
        up0 = u_p0 * L.INV_REF_GAIN
        up1 = u_p1 * L.INV_REF_GAIN
        s00 = siso_step(s00, c00, up0)
        s10 = siso_step(s10, c10, up1)
        s01 = siso_step(s01, c01, up0)
        s11 = siso_step(s11, c11, up1)
        if fx:
            mode_write(p, fs, up0, up1)
            leak_write(p, fs, v_e0, v_e1)
        o = out[k]
        o[0] = cmd[k, 0]  # the command, as the Simulator records it (before the DAQ)
        o[1] = cmd[k, 1]
        o[2] = yt0
        o[3] = yt1
        o[4] = y0m
        o[5] = y1m
        o[6] = ve0
        o[7] = ve1
        o[8] = v_amp0
        o[9] = v_amp1
        o[10] = u_h0
        o[11] = u_h1
        o[12] = u_p0
        o[13] = u_p1
    return out


def open_loop(sim, u0, u1, seed: int = 0) -> dict[str, np.ndarray]:
    """Run the twin open loop with DAQ commands ``u0``, ``u1`` [V] (arrays of one length).

    :param sim: a :class:`piezo_env.Simulator` (its parameters, noise and initial state).
    :returns: ``{name: array}`` for :data:`OPEN_LOOP_SIGNALS` (same units and meaning as
        the Simulator's signals: u DAQ V, y µm, v_e the V_e reading [V], v_amp, u_h, u_p
        piezo-side V after each tick's write).
    """
    u0 = np.asarray(u0, dtype=float)
    u1 = np.asarray(u1, dtype=float)
    if u0.ndim != 1 or u0.shape != u1.shape or u0.size < 2:
        raise ValueError(f"u0 and u1 must be 1-D arrays of one length >= 2, got {u0.shape} and {u1.shape}")
    if not (np.all(np.isfinite(u0)) and np.all(np.isfinite(u1))):
        raise ValueError("u0/u1 contain NaN or inf")
    n = u0.size
    fs, _cs, stk, pre, meta, _m = sim.initial_state(1)
    noise = sim.noise(n, seed)
    out = np.zeros((n, len(OPEN_LOOP_SIGNALS)))
    _open_loop_kernel(sim.P, sim.B, sim.A, sim.hkind, sim.plant_coeffs, sim.htable,
                      np.column_stack([u0, u1]), noise, fs[0], stk[0], pre[0], meta[0], out)
    return {name: out[:, i].copy() for i, name in enumerate(OPEN_LOOP_SIGNALS)}


def single_axis(sim, reference: Reference | np.ndarray, axis: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Open-loop run with ``reference`` [V] on actuator ``axis`` and 0 V on the other."""
    if axis not in (0, 1):
        raise ValueError(f"axis = {axis!r}: must be 0 or 1")
    u = np.asarray(reference.values if isinstance(reference, Reference) else reference, dtype=float)
    z = np.zeros_like(u)
    return open_loop(sim, u, z, seed) if axis == 0 else open_loop(sim, z, u, seed)
