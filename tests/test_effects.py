"""The output-side effects in the kernel (piezo_env/plant/effects.py): creep, thermal drift,
an extra structural mode, interferometer cyclic error and charge leakage of c_e.

Each is checked against an independent form (scipy filters, closed forms, the plain-Python
reference), the four places that run the plant (kernel, per-tick twin, open-loop runner,
reference) against each other, and the loop diagnose → effects.* → Simulator/env end to end.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from scipy.signal import lfilter

from piezo_env import Gains, Simulator, references
from piezo_env import layout as L
from piezo_env.loop.reference import reference_run
from piezo_env.params import ParameterError, TwinParams
from piezo_env.plant.effects import CREEP_TAUS_S, mode_biquad

FS = 5000.0
TS = 1.0 / FS
ALL_ON = {"effects.creep_w_50ms": 0.01, "effects.creep_w_500ms": 0.008, "effects.creep_w_5s": 0.006,
          "effects.drift_nm_per_s": 40.0, "effects.drift_nm_per_s2": -5.0,
          "effects.cyclic_error_nm": 3.0, "effects.cyclic_period_um": 0.3164, "effects.cyclic_phase_rad": 0.7,
          "effects.resonance_hz": 700.0, "effects.resonance_zeta": 0.05, "effects.resonance_gain": 0.05,
          "effects.resonance_gain_delayed": -0.02, "effects.leak_tau_s": 2.0}


def _ramp_cmd(n, seed=0):
    """A slow zigzag with steps [DAQ V] (both directions, several levels)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    u = 2.5 + 2.0 * np.abs(((t * 3.0) % 2.0) - 1.0)
    u[n // 2:] += rng.choice([-0.5, 0.5])
    return u


def test_default_twin_has_no_effects_and_effects_variant_with_zero_coefficients_is_bit_equal():
    sim = Simulator()
    assert sim.P[L.P_FX] == 0.0
    ref = references.sine(60.0, 0.3)
    a = sim.run(ref, Gains(), seed=3)
    sim.P[L.P_FX] = 1.0  # the effects variant, every coefficient 0
    b = sim.run(ref, Gains(), seed=3)
    for name in ("y0", "y1", "y0_meas", "u0", "v_e0"):
        np.testing.assert_array_equal(a.signals[name], b.signals[name])
    assert a.metrics == b.metrics


def test_kernel_with_all_effects_equals_plain_python_reference():
    sim = Simulator(TwinParams(ALL_ON))
    assert sim.P[L.P_FX] == 1.0
    ref = references.sine(30.0, 0.5)
    res = sim.run(ref, Gains(), seed=1)
    rr = reference_run(sim, ref, Gains(), seed=1, n_ticks=2000)
    for name in L.SIGNALS:
        a, b = res.signals[name][:2000], rr[name]
        scale = max(np.max(np.abs(b)), 1e-12)
        assert np.max(np.abs(a - b)) <= 1e-9 * scale, name
    # and the effects do change the closed loop
    nominal = Simulator().run(ref, Gains(), seed=1)
    assert np.max(np.abs(nominal.signals["y0"][:2000] - res.signals["y0"][:2000])) > 1e-3


def _open(params, u):
    return Simulator(TwinParams(params)).open_loop(u, np.zeros_like(u), seed=0).signals


def test_creep_is_the_kelvin_voigt_chain_of_the_position_and_about_w_per_decade():
    n = int(8 * FS)
    u = np.full(n, 4.0)
    u[:50] = np.linspace(0.0, 4.0, 50)
    nom = _open({}, u)
    w = (0.01, 0.01, 0.01)
    fx = _open({"effects.creep_per_decade": 0.01}, u)
    y = nom["y0"]
    expected = sum(wj * (lfilter([1 - math.exp(-TS / tau)], [1, -math.exp(-TS / tau)], y) - y)
                   for wj, tau in zip(w, CREEP_TAUS_S))
    np.testing.assert_allclose(fx["y0"] - y, expected, rtol=0, atol=1e-12 * np.max(np.abs(y)))
    # log-time creep: after the step the position rises by ≈ w of the step per decade (0.2 s … 2 s)
    k1, k2 = int(0.2 * FS), int(2.0 * FS)
    per_decade = (fx["y0"][k2] - fx["y0"][k1]) / (y[k2]) / math.log10(k2 / k1)
    assert 0.7 * 0.01 < per_decade < 1.3 * 0.01
    # open loop, creep leaves the plant alone: V_e and u_p are unchanged
    np.testing.assert_array_equal(fx["u_p0"], nom["u_p0"])


def test_drift_is_rate_t_plus_quadratic_t_squared_on_both_paths():
    n = 3000
    u = _ramp_cmd(n)
    nom = _open({}, u)
    fx = _open({"effects.drift_nm_per_s": 40.0, "effects.drift_nm_per_s2": -5.0}, u)
    t = np.arange(n) * TS
    d = 40e-3 * t - 5e-3 * t * t
    for ch in ("y0", "y1"):
        np.testing.assert_allclose(fx[ch] - nom[ch], d, rtol=0, atol=1e-12)


def test_extra_mode_matches_scipy_filter_of_u_p_and_has_its_frequency_and_unit_dc_gain():
    b, a = mode_biquad(700.0, 0.05, FS)
    poles = np.roots(a)
    assert np.allclose(np.abs(np.angle(poles)), 2 * math.pi * 700.0 / FS * math.sqrt(1 - 0.05 ** 2), rtol=1e-12)
    assert np.allclose(np.abs(poles), math.exp(-0.05 * 2 * math.pi * 700.0 / FS))
    assert b.sum() / a.sum() == pytest.approx(1.0, rel=1e-12)
    n = 4000
    u = _ramp_cmd(n, 1)
    nom = _open({}, u)
    fx = _open({"effects.resonance_hz": 700.0, "effects.resonance_zeta": 0.05, "effects.resonance_gain": 0.05,
                "effects.resonance_gain_delayed": -0.02}, u)
    for ax, ch in ((0, "y0"), (1, "y1")):
        upd = np.r_[0.0, nom[f"u_p{ax}"][:-1]] / 10.0
        r = lfilter(b, a, upd) - upd
        expected = 0.05 * r - 0.02 * np.r_[0.0, r[:-1]]
        np.testing.assert_allclose(fx[ch] - nom[ch], expected, rtol=0, atol=1e-12)


def test_cyclic_error_is_what_the_laser_sees_not_the_position():
    n = 3000
    u = _ramp_cmd(n, 2)
    p = {"effects.cyclic_error_nm": 3.0, "effects.cyclic_period_um": 0.3164, "effects.cyclic_phase_rad": 0.7,
         "sensing.laser_noise_nm": 0.0, "sensing.laser_resolution_nm": 1e-6}
    fx = _open(p, u)
    y = fx["y0"]
    np.testing.assert_allclose(fx["y0_meas"], y + 3e-3 * np.cos(2 * np.pi * y / 0.3164 + 0.7), rtol=0,
                               atol=0.5e-9 + 1e-12)  # half the 1e-6 nm quantum
    nom = _open({"sensing.laser_noise_nm": 0.0, "sensing.laser_resolution_nm": 1e-6}, u)
    np.testing.assert_array_equal(fx["y0"], nom["y0"])


def test_charge_leak_decays_v_e_with_tau_and_the_lost_voltage_reaches_the_piezo():
    n = int(3 * FS)
    u = np.full(n, 4.0)
    u[:50] = np.linspace(0.0, 4.0, 50)
    p = {"effects.leak_tau_s": 0.5, "charge.t_em": 1e-6}  # tiny T_em: no strain term in the charge balance
    fx = _open(p, u)
    nom = _open({"charge.t_em": 1e-6}, u)
    ve = fx["v_amp0"] - fx["u_h0"] - fx["u_p0"]  # the true V_e (the reading is quantised)
    k0, k1 = int(0.5 * FS), int(1.5 * FS)
    assert ve[k1] / ve[k0] == pytest.approx(math.exp(-1.0 / 0.5), rel=1e-6)
    # charge conservation: the voltage V_e loses appears across the piezo (the held amplifier voltage)
    np.testing.assert_allclose((fx["u_p0"] + ve)[k0:], (nom["u_p0"] + nom["v_amp0"] - nom["u_h0"] - nom["u_p0"])[k0:],
                               rtol=1e-12)
    assert fx["u_p0"][k1] > nom["u_p0"][k1] + 0.5 * (nom["v_amp0"] - nom["u_h0"] - nom["u_p0"])[k1]


def test_per_tick_twin_equals_kernel_with_effects():
    from piezo_env.hardware.sim_backend import SimPlant

    sim = Simulator(TwinParams(ALL_ON))
    ref = references.sine(45.0, 0.2)
    res = sim.run(ref, Gains(), seed=2)
    plant = SimPlant(sim, seed=2, n_ticks=ref.n)
    y0 = np.empty(ref.n)
    for k in range(ref.n):
        plant.read()
        y0[k] = plant.true_position_um[0]
        plant.write(res.signals["u0"][k], res.signals["u1"][k])
    np.testing.assert_allclose(y0, res.signals["y0"], rtol=0, atol=1e-9)


def test_effect_parameters_are_validated_by_name():
    with pytest.raises(ParameterError, match="creep_per_decade"):
        TwinParams({"effects.creep_per_decade": 0.01, "effects.creep_w_5s": 0.01})
    with pytest.raises(ParameterError, match="cyclic_period_um"):
        TwinParams({"effects.cyclic_error_nm": 2.0})
    with pytest.raises(ParameterError, match="Nyquist"):
        TwinParams({"effects.resonance_hz": 3000.0, "effects.resonance_zeta": 0.05})
    with pytest.raises(ParameterError, match="resonance_zeta"):
        TwinParams({"effects.resonance_hz": 700.0})
    TwinParams({"effects.resonance_hz": 700.0, "effects.resonance_zeta": 1.2})  # overdamped: a double pole
    with pytest.raises(ParameterError, match="resonance_hz"):
        TwinParams({"effects.resonance_gain": 0.1})
    with pytest.raises(ParameterError, match="leak_tau_s"):
        TwinParams({"effects.leak_tau_s": -1.0})


CASES = {
    "creep": ({"effects.creep_w_50ms": 0.01, "effects.creep_w_500ms": 0.01, "effects.creep_w_5s": 0.01}, "y0"),
    "thermal_drift": ({"effects.drift_nm_per_s": 60.0}, "y0"),
    "sensor_nonlinearity": ({"effects.cyclic_error_nm": 4.0, "effects.cyclic_period_um": 0.3164,
                             "effects.cyclic_phase_rad": 0.7}, "y0"),
    "charge_leakage": ({"effects.leak_tau_s": 2.0}, "ve0"),
}


@pytest.mark.parametrize("effect", sorted(CASES))
def test_diagnose_finds_a_kernel_effect_and_the_exported_twin_reproduces_the_held_out_part(effect):
    """Record from the twin with the effect on (the kernel's own model), diagnose, load the
    exported effects.* into a Simulator and predict the held-out part: the improved twin must
    fit it better than the nominal one, in the channel the effect lives in."""
    from piezo_env.diagnosis import diagnose
    from piezo_env.diagnosis.synth import excitation
    from piezo_env.recording import FORMAT, Recording

    over, channel = CASES[effect]
    rng = np.random.default_rng(5)
    u0 = excitation("zigzag", 4.0, FS, rng)
    sig = _open(over, u0)
    t = np.arange(u0.size) * TS
    rec = Recording({"t": t, "u0": u0, "y0": sig["y0_meas"], "ve0": sig["v_e0"]},
                    {"format": FORMAT, "sample_rate_hz": "5000", "source": "test", "axes": "1"})
    res = diagnose(rec)
    assert effect in res["verdict"], res["verdict"]
    improved = TwinParams({**TwinParams().as_dict(), **res["effects"]})
    key = {"y0": "y0_meas", "ve0": "v_e0"}[channel]
    test = slice(int(0.65 * u0.size), None)

    def held_out_rms(params):
        # the recording's own noise draw (seed 0): in open loop the noise only enters the
        # readings, so the difference is the model error alone, not the sensor's noise floor
        pred = Simulator(params).open_loop(u0, np.zeros_like(u0), seed=0).signals[key]
        return float(np.sqrt(np.mean((pred[test] - sig[key][test]) ** 2)))

    before, after = held_out_rms(TwinParams()), held_out_rms(improved)
    assert after < 0.2 * before, (effect, before, after, res["effects"])


def test_env_runs_the_improved_twin():
    """PiezoStage-v0 loads a twin with effects: its episode metrics are the Simulator's with them."""
    import piezo_env  # noqa: F401

    params = TwinParams({"effects.drift_nm_per_s": 200.0, "effects.creep_per_decade": 0.01})
    env = gym.make("piezo_env/PiezoStageFixedFreq-v0", params=params)
    env_nom = gym.make("piezo_env/PiezoStageFixedFreq-v0")
    obs, _ = env.reset(seed=4)
    obs_n, _ = env_nom.reset(seed=4)
    a = np.zeros(env.action_space.shape, dtype=np.float32)
    r_fx = r_nom = 0.0
    for _ in range(20):  # 20 decision periods of 100 ticks: past the unscored start
        r_fx += env.step(a)[1]
        r_nom += env_nom.step(a)[1]
    assert np.isfinite(r_fx) and r_fx != r_nom
    assert env.unwrapped.sim.P[L.P_FX] == 1.0


@pytest.mark.parametrize("effect", ["none", "creep"])
def test_closed_loop_recording_is_diagnosed(effect):
    """A recording of the thesis loop itself (the controller's u0/u1 as inputs, both laser
    paths and V_e) with creep hidden, and a null run: the diagnosis fits the plant from the
    recorded commands, so feedback does not stop it (docs/DIAGNOSIS.md, closed loop)."""
    from piezo_env.diagnosis import diagnose
    from piezo_env.recording import FORMAT, Recording

    rng = np.random.default_rng(1)
    n = 15000
    levels = rng.uniform(0.3, 2.4, n // 750 + 1)
    ref = references.from_array(levels[np.arange(n) // 750], name="random stair")
    over = {"effects.creep_per_decade": 0.01} if effect == "creep" else {}
    s = Simulator(TwinParams(over)).run(ref, Gains(), seed=0).signals
    rec = Recording({"t": np.arange(n) * TS, "u0": s["u0"], "u1": s["u1"], "y0": s["y0_meas"], "y1": s["y1_meas"],
                     "ve0": s["v_e0"]}, {"format": FORMAT, "sample_rate_hz": "5000", "source": "test", "axes": "2"})
    assert diagnose(rec)["verdict"] == [effect]
