"""PI E-663 piezo amplifier (thesis ch. 2.3, Fig. 2-13).

Gain 10 ± 0.1, output −20 … 120 V. Its small-signal bandwidth falls with the load
capacitance (Fig. 2-13, missing from the extracted text): modelled as the RC corner of an
effective output resistance ``R_out`` with the load, capped at the unloaded bandwidth.
An optional slew-rate limit models the current limit on large, fast swings.
"""

from __future__ import annotations

import math

import numba as nb


def load_capacitance_uF(c_p_uF: float, n_parallel: int, c_e_uF: float) -> float:
    """Capacitance the amplifier sees [µF]: the stacks in parallel, in series with c_e (Fig. 4-4)."""
    c_stack = c_p_uF * n_parallel
    return c_stack * c_e_uF / (c_stack + c_e_uF)


def bandwidth_hz(r_out_ohm: float, c_load_uF: float, bw_max_hz: float) -> float:
    """Small-signal −3 dB bandwidth [Hz] = min(bw_max, 1 / (2π R_out C_load))."""
    return min(bw_max_hz, 1.0 / (2.0 * math.pi * r_out_ohm * c_load_uF * 1e-6))


def lag_coefficient(bw_hz: float, ts_s: float) -> float:
    """Coefficient a of the discrete first-order lag v += a (v_cmd − v), a = 1 − exp(−2π f Ts)."""
    return 1.0 - math.exp(-2.0 * math.pi * bw_hz * ts_s)


@nb.njit(cache=True, inline="always")
def amplifier_step(v_prev, u_daq, gain, a_bw, slew_step, v_min, v_max):
    """One 200 µs step of the amplifier.

    :param v_prev: output at the previous tick [V].
    :param u_daq: DAQ output voltage (amplifier input) [V].
    :param gain: voltage gain [V/V].
    :param a_bw: lag coefficient from :func:`lag_coefficient`.
    :param slew_step: largest output change per tick [V] (0 = no limit).
    :returns: (output [V], 1.0 if the output range or slew limit was hit else 0.0).
    """
    v = v_prev + a_bw * (gain * u_daq - v_prev)
    hit = 0.0
    if slew_step > 0.0:
        dv = v - v_prev
        if dv > slew_step:
            v = v_prev + slew_step
            hit = 1.0
        elif dv < -slew_step:
            v = v_prev - slew_step
            hit = 1.0
    if v > v_max:
        v = v_max
        hit = 1.0
    elif v < v_min:
        v = v_min
        hit = 1.0
    return v, hit
