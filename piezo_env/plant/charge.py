"""Charge-measuring circuit: the stacks in series with the external capacitor c_e (ch. 4.2).

Per actuator (``n`` stacks in parallel, eq. 4.10: ``c_p2 = n c_p``, ``T_em2 = n T_em``):

* amplifier voltage splits as ``v_amp = u_h + u_p + V_e`` (eq. 4.9),
* the charge through the branch is ``q = c_e V_e = c_p2 u_p + T_em2 Δ_p`` (eqs. 4.6, 4.11),
* the elongation of one side is ``Δ_p = 0.5 y`` (eq. 4.1),

so, with ``u_h`` from the hysteresis operator and ``y`` from the mechanics, the circuit
has the closed-form solution below. Units: V, µF, µC, µm, ``T_em`` in µC/µm (= C/m = N/V).
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def charge_solve(v_amp, u_h, y_um, c_p2_uF, c_e_uF, t_em2):
    """Solve the series circuit for (V_e, u_p) [V].

    ``c_e V_e = c_p2 u_p + T_em2 · 0.5 y`` and ``u_p = v_amp − u_h − V_e`` give
    ``V_e = (v_amp − u_h + T_em2 · 0.5 y / c_p2) / (1 + c_e / c_p2)``, computed with the
    reciprocal of the constant denominator (hoisted out of the kernel's loop; a division
    on the loop's dependency chain is slower, see :func:`~piezo_env.plant.sensing.quantize`).
    """
    v_e = (v_amp - u_h + np.divide(t_em2 * 0.5 * y_um, c_p2_uF)) * np.divide(1.0, 1.0 + np.divide(c_e_uF, c_p2_uF))
    u_p = v_amp - u_h - v_e
    return v_e, u_p


@nb.njit(cache=True, inline="always")
def charge_solve_leak(v_amp, u_h, y_um, c_p2_uF, c_e_uF, t_em2, leaked_uC):
    """:func:`charge_solve` with ``leaked_uC`` [µC] carried away from c_e by a leak resistor
    (``piezo_env.plant.effects``): ``c_e V_e + L = c_p2 u_p + T_em2 · 0.5 y`` gives
    ``V_e = (v_amp − u_h + T_em2 · 0.5 y / c_p2 − L / c_p2) / (1 + c_e / c_p2)``; L = 0 is
    :func:`charge_solve` to the bit."""
    v_e = (v_amp - u_h + np.divide(t_em2 * 0.5 * y_um, c_p2_uF) - np.divide(leaked_uC, c_p2_uF)) \
        * np.divide(1.0, 1.0 + np.divide(c_e_uF, c_p2_uF))
    u_p = v_amp - u_h - v_e
    return v_e, u_p
