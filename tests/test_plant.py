"""Plant parts against closed forms and the thesis's printed transfer functions."""

import math

import numpy as np
import pytest

from piezo_env import TwinParams
from piezo_env.plant.amplifier import amplifier_step, bandwidth_hz, lag_coefficient, load_capacitance_uF
from piezo_env.plant.charge import charge_solve
from piezo_env.plant.mechanics import dc_gains, frequency_response, plant_coefficients, siso_output, siso_update
from piezo_env.plant.sensing import daq_convert, daq_lsb, laser_read

TS = 2e-4
# eqs. 5.20-5.22 as printed: (gain, zero, real pole, a1, a2)
PRINTED = {"g00": (5.7512, 0.058, 0.8532, -0.5537, 0.739), "g01": (1.263, 0.6407, 0.9787, -0.7255, 0.9298),
           "g11": (4.6959, 0.3285, 0.8939, -0.6526, 0.7147)}


def printed_response(name, f):
    """G(z) evaluated directly from the printed factors, independent of the coefficient builder."""
    k, n, p, a1, a2 = PRINTED[name]
    zi = np.exp(-2j * np.pi * f * TS)
    # the printed form keeps (1 − z⁻¹) in numerator and denominator; it cancels except at DC
    return k * zi * (1 - zi) * (1 + n * zi) / ((1 + p * zi) * (1 - zi) * (1 + a1 * zi + a2 * zi**2))


def test_dc_gains_match_the_thesis():
    B, A = plant_coefficients(TwinParams())
    g = dc_gains(B, A)
    assert g[0] == pytest.approx(2.77, abs=0.005)   # G00 (DIGEST: 2.77)
    assert g[2] == pytest.approx(0.87, abs=0.005)   # G01
    assert g[3] == pytest.approx(3.10, abs=0.005)   # G11
    assert g[1] == pytest.approx(g[2] * TwinParams()["mechanics.g10_ratio"])


def test_frequency_response_equals_printed_factors():
    B, A = plant_coefficients(TwinParams())
    f = np.array([1.0, 30.0, 100.0, 500.0, 900.0, 1500.0, 2400.0])
    H = frequency_response(B, A, f, TS)
    for row, name in ((0, "g00"), (2, "g01"), (3, "g11")):
        np.testing.assert_allclose(H[row], printed_response(name, f), rtol=1e-12)


@pytest.mark.parametrize("row,f_expected", [(0, 989.0), (2, 943.0), (3, 935.0)])
def test_resonances_near_the_stage_mode(row, f_expected):
    """The lightly damped pole pair of each path sits near 989/943/935 Hz (DIGEST, ~900 Hz stage mode)."""
    B, A = plant_coefficients(TwinParams())
    poles = np.roots(A[row])
    pair = poles[np.abs(poles.imag) > 1e-9]
    f = np.abs(np.angle(pair[0])) / (2 * np.pi * TS)
    assert f == pytest.approx(f_expected, abs=2.0)


def test_siso_filter_step_response_settles_to_dc_gain():
    B, A = plant_coefficients(TwinParams())
    s = np.zeros(3)
    y = []
    for _ in range(400):
        out = siso_output(s)
        y.append(out)
        siso_update(s, B[0], A[0], 1.0, out)
    assert y[0] == 0.0                       # the z⁻¹: no response in the tick the input is written
    assert y[1] == pytest.approx(5.7512)     # first Markov parameter = printed gain
    assert y[-1] == pytest.approx(dc_gains(B, A)[0], rel=1e-6)


def test_amplifier_bandwidth_falls_with_load():
    c1 = load_capacitance_uF(1.8, 2, 84.0)
    assert c1 == pytest.approx(3.6 * 84 / 87.6)
    assert bandwidth_hz(10.0, 2 * c1, 1e5) == pytest.approx(bandwidth_hz(10.0, c1, 1e5) / 2)
    assert bandwidth_hz(10.0, 1e-6, 3e4) == 3e4


def test_amplifier_gain_clip_and_slew():
    v, hit = amplifier_step(0.0, 2.0, 10.0, 1.0, 0.0, -20.0, 120.0)
    assert (v, hit) == (20.0, 0.0)
    v, hit = amplifier_step(0.0, 13.0, 10.0, 1.0, 0.0, -20.0, 120.0)
    assert (v, hit) == (120.0, 1.0)
    v, hit = amplifier_step(0.0, -3.0, 10.0, 1.0, 0.0, -20.0, 120.0)
    assert (v, hit) == (-20.0, 1.0)
    v, hit = amplifier_step(10.0, 5.0, 10.0, 1.0, 4.0, -20.0, 120.0)
    assert (v, hit) == (14.0, 1.0)
    a = lag_coefficient(1000.0, TS)
    v, _ = amplifier_step(0.0, 1.0, 10.0, a, 0.0, -20.0, 120.0)
    assert v == pytest.approx(10.0 * (1 - math.exp(-2 * math.pi * 1000 * TS)))


def test_charge_circuit_satisfies_eqs_4_6_and_4_9():
    c_p2, c_e, t_em2 = 3.6, 84.0, 9.9
    v_amp, u_h, y = 40.0, 12.0, 2.0
    v_e, u_p = charge_solve(v_amp, u_h, y, c_p2, c_e, t_em2)
    assert v_amp == pytest.approx(u_h + u_p + v_e)                       # eq. 4.9
    assert c_e * v_e == pytest.approx(c_p2 * u_p + t_em2 * 0.5 * y)      # eqs. 4.6, 4.11 with Δ_p = y/2


def test_daq_and_laser_quantisation():
    lsb = daq_lsb(16, 10.0)
    assert lsb == pytest.approx(305.18e-6, rel=1e-4)
    v, hit = daq_convert(1.0001, lsb, 10.0)
    assert abs(v - 1.0001) <= lsb / 2 and hit == 0.0
    assert daq_convert(12.0, lsb, 10.0) == (pytest.approx(10.0, abs=lsb), 1.0)
    y = laser_read(1.23456, 0.0, 0.3e-3)
    assert abs(y - 1.23456) <= 0.15e-3 and abs(y / 0.3e-3 - round(y / 0.3e-3)) < 1e-9
