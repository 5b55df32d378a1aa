"""Linear stability analysis (piezo_env.stability): the linear model is the twin's
linearization, the nominal verdict agrees with time-domain runs, ‖M‖∞ and the margins agree
with closed forms, and bad input fails with a named error."""

import math

import numpy as np
import pytest

from piezo_env import GainError, Gains, Simulator, TwinParams, references
from piezo_env import stability as st
from piezo_env.loop.reference import reference_run

THESIS = Gains()  # outer PI 0.9/0.215, F pole 0.8, sync PI 0.21/0.02 (stage 2), Table 7-1 30 Hz row


def _linear_twin(**kw):
    """The twin with a purely linear loss (q00 only), no noise, negligible quantisation."""
    return TwinParams({"hysteresis.coeffs": [0.655] + [0.0] * 9, "sensing.laser_noise_nm": 0.0,
                       "sensing.ai_noise_v": 0.0, "sensing.laser_resolution_nm": 1e-9, "sensing.daq_bits": 52, **kw})


def _free_response(loop, n):
    """Response to an impulse on both perturbation inputs and a reference step."""
    om = np.zeros((n, 2))
    om[0] = (0.1, -0.05)
    r = np.r_[0.0, np.full(n - 1, 0.01)]
    return st.simulate_linear(loop, n, r=r, omega=om)


# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("mode", ["stage2", "both", "off"])
def test_linear_model_is_the_twin_linearization(mode):
    """With a linear loss the twin's tick (the plain-Python restatement of the kernel, which
    tests/test_reference.py holds bit-equal to it; no numba compile here) and simulate_linear
    agree to rounding, and the state-space model gives the same trajectory."""
    p = _linear_twin()
    n = 600
    r = np.r_[np.zeros(10), np.full(n - 10, 0.5)]
    g = Gains(sync_mode=mode)
    twin = reference_run(Simulator(p), references.from_array(r, name="step"), g, seed=0)
    loop = st.linear_loop(g, p)
    lin = st.simulate_linear(loop, n, r=r)
    for k in ("y0", "y1"):
        np.testing.assert_allclose(twin[k], lin[k], rtol=0, atol=1e-9 * np.max(np.abs(lin[k])))
    A, B, C, D = loop.state_space()
    x = np.zeros(A.shape[0])
    ys = np.zeros((n, 2))
    for k in range(n):
        e = np.array([r[k], 0.0, 0.0, 0.0])
        ys[k] = (C @ x + D @ e)[:2]
        x = A @ x + B @ e
    np.testing.assert_allclose(ys[:, 0], lin["y0"], atol=1e-12)
    np.testing.assert_allclose(ys[:, 1], lin["y1"], atol=1e-12)


@pytest.mark.parametrize("mode", ["stage2", "both"])
def test_frequency_algebra_matches_state_space(mode):
    """M = −w T_I and both broken loops from 2×2 algebra equal the state-space transfers."""
    loop = st.linear_loop(Gains(sync_mode=mode), extra_delay=1)
    f = np.array([0.3, 12.0, 230.0, 941.0, 1777.0, 2499.0])
    A, B, C, D = loop.state_space()
    H = st.ss_freqresp(A, B, C, D, f, loop.ts)
    np.testing.assert_allclose(H[:, 2:4, 1:3], loop.M(f), rtol=1e-8, atol=1e-10)   # ω → z
    A, B, C, D = loop.state_space("outer")
    Lo = -st.ss_freqresp(A, B, C, D, f, loop.ts)[:, 4, 3]                        # v → u_ctrl
    np.testing.assert_allclose(Lo, loop.loop_outer(f), rtol=1e-8)
    A, B, C, D = loop.state_space("sync")
    Ls = -st.ss_freqresp(A, B, C, D, f, loop.ts)[:, 5, 3]                        # v → d
    np.testing.assert_allclose(Ls, loop.loop_sync(f), rtol=1e-8)


# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("case, kwargs, stable, rho", [
    ("twin, thesis gains", dict(), True, None),
    ("twin, sync on both axes", dict(sync_mode="both"), True, None),
    ("literal ψ = 0.66, G10 := G01, no sync", dict(params=st.literal_params(), psi=0.66, sync_mode="off"), False, 1.08),
    ("literal ψ = 0.66, G10 := G01, sync", dict(params=st.literal_params(), psi=0.66), False, None),
    ("twin, one extra sample of delay", dict(extra_delay=1), False, None),
])
def test_nominal_verdict_agrees_with_time_domain(case, kwargs, stable, rho):
    res = st.small_gain(THESIS, **{k: v for k, v in kwargs.items() if k != "sync_mode"},
                        sync_mode=kwargs.get("sync_mode"), with_margins=False)
    assert res["stable"] is stable, case
    if rho is not None:
        assert res["spectral_radius"] == pytest.approx(rho, abs=0.01), case
    loop = st.linear_loop(THESIS, **kwargs)
    n = 6000 if stable else 1500
    sim = _free_response(loop, n)
    y = np.abs(sim["y0"] - sim["y0"][-1] * stable) + np.abs(sim["y1"] - sim["y1"][-1] * stable)
    est = st.growth_rate(y, window=300 if stable else 200)
    if stable:
        dev = np.abs(sim["y0"] - 0.01)
        assert np.max(dev[-500:]) < 1e-6 * np.max(dev), case       # settled to the reference
        assert abs(sim["y1"][-1] - 0.01) < 1e-8
    else:
        assert est > 1.0 and est == pytest.approx(res["spectral_radius"], abs=2e-3), case


# ---------------------------------------------------------------------------------------
def _siso_plant(k):
    """G00 = k z⁻¹, all other paths 0 (path form of eqs. 5.20-5.22 with zero, poles at 0)."""
    B = np.zeros((4, 4))
    A = np.zeros((4, 4))
    A[:, 0] = 1.0
    B[0, 1] = k
    return B, A


@pytest.mark.parametrize("g", [0.3, 0.5, 0.8])
def test_hinf_equals_closed_form_siso_case(g):
    """Decoupled plant k z⁻¹ on axis 0, P controller, no filter, no sync: T0 = g/(z + g) and
    M = −w [[T0, 0], [T0, 0]], so ‖M‖∞ = √2 w g/(1 − g) (at Nyquist), pole −g."""
    psi, k, w = 0.5, 2.0, 0.4
    kp = g / (psi * k)
    res = st.small_gain(Gains(kp=kp, ki=0.0, beta_f=0.0, sync_mode="off"), psi=psi, w=w, w_scale="absolute",
                        plant=_siso_plant(k))
    assert res["stable"]
    assert res["spectral_radius"] == pytest.approx(g, abs=1e-9)
    expect = math.sqrt(2.0) * (w / psi) * g / (1.0 - g)
    assert res["hinf"] == pytest.approx(expect, rel=1e-9)
    assert res["f_peak_hz"] == pytest.approx(2500.0)
    assert res["robust"] is (expect < 1.0)


def test_loop_without_feedback_certifies_any_residue():
    """Kp = Ki = 0, sync off (an open-loop voltage run): T_I = 0, so ‖M‖∞ = 0 and the
    certified residue 1/‖T_I‖∞ is inf (it divided by zero before)."""
    res = st.small_gain(Gains(kp=0.0, ki=0.0, beta_f=0.0, sync_mode="off"), psi=0.5, w=0.4, w_scale="absolute",
                        plant=_siso_plant(2.0))
    assert res["stable"] and res["hinf"] == 0.0 and res["robust"]
    assert res["max_relative_uncertainty"] == math.inf
    twin = st.small_gain(Gains(kp=0.0, ki=0.0, sync_mode="off"), with_margins=False)
    assert twin["stable"] and twin["max_relative_uncertainty"] == math.inf
    # with feedback the figure stays finite (the same plant, a small P gain)
    fb = st.small_gain(Gains(kp=0.1, ki=0.0, beta_f=0.0, sync_mode="off"), psi=0.5, w=0.4, w_scale="absolute",
                       plant=_siso_plant(2.0))
    assert 0 < fb["max_relative_uncertainty"] < math.inf


def test_hinf_lower_bound_at_dc_with_integrators():
    """With both integrators T_I(1) = I: σ̄(M) → w/ψ_ref at DC, so with W = ψ no correct M
    can have ‖M‖∞ = 0.847 < 1."""
    res = st.small_gain(THESIS, with_margins=False)
    assert res["sigma_dc"] == pytest.approx(1.0, abs=1e-4)
    assert res["stable"] and res["hinf"] > st.THESIS_HINF and not res["robust"]
    half = st.small_gain(THESIS, w=0.33, with_margins=False)       # half the weight: M scales linearly
    assert half["hinf"] == pytest.approx(0.5 * res["hinf"], rel=1e-9)


def test_certificate_implies_stability_for_actuator_gains_in_the_box():
    """Where the small-gain test certifies w, every static actuator gain ψ_i(1 + δ_i), |δ_i| ≤ w,
    keeps the loop stable (literal plant, ψ = 0.33, sync on stage 2)."""
    kw = dict(params=st.literal_params(), sync_mode="stage2")
    base = st.small_gain(THESIS, psi=0.33, with_margins=False, **kw)
    w = 0.9 * base["max_relative_uncertainty"]
    res = st.small_gain(THESIS, psi=0.33, w=w, psi_ref=1.0, with_margins=False, **kw)
    assert res["robust"] and res["hinf"] == pytest.approx(0.9)
    rng = np.random.default_rng(0)
    deltas = [(a, b) for a in (-1, 1) for b in (-1, 1)] + list(rng.uniform(-1, 1, (12, 2)))
    for d0, d1 in deltas:
        pert = st.small_gain(THESIS, psi=(0.33 * (1 + w * d0), 0.33 * (1 + w * d1)), with_margins=False, **kw)
        assert pert["stable"], (d0, d1)


def test_printed_m_grows_toward_dc_and_the_correct_m_does_not():
    """The printed m_ij of eq. 6.14 (sync PI integrator outside the loop): σ̄ ≈ 400 at 0.1 Hz
    with the plant halved (ψ = W = 0.33), ×10 per decade; the correct M stays bounded."""
    loop = st.linear_loop(Gains(sync_mode="both"), st.literal_params(), 0.33, w=0.33, psi_ref=0.33)
    s = st._sigma_max(st.printed_m(loop, np.array([0.01, 0.1, 1.0])))
    assert s[1] == pytest.approx(400.0, rel=0.01)
    assert s[0] / s[1] == pytest.approx(10.0, rel=0.01)
    correct = st._sigma_max(loop.M(np.array([0.01, 0.1, 1.0])))
    assert np.all(np.abs(correct - 1.0) < 0.02)                   # → w/ψ_ref = 1 at DC


def test_thesis_gains_rows_are_identical_and_reported():
    """K_A and β1 of Table 7-1 do not enter the linear loop: the three rows agree."""
    vals = []
    for b1, ka0, ka1 in [(0.963, 13.6, 13.5), (0.9518, 8.5, 8.3), (0.8, 6.1, 5.8)]:
        r = st.small_gain(Gains(k_a0=ka0, k_a1=ka1, beta_f1=b1), with_margins=False)
        vals.append(r["hinf"])
    assert vals[0] == vals[1] == vals[2]
    lit = st.small_gain(THESIS, st.literal_params(), psi=0.66, with_margins=False)
    assert not lit["stable"] and lit["hinf"] == math.inf and lit["peak_sigma"] > 1.0


# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("k", [0.2, 0.7, 1.5])
def test_margins_of_an_integrator_with_delay(k):
    """L = k z⁻¹/(1 − z⁻¹) = k e^{−jω/2}/(2j sin(ω/2)): GM = 2/k at Nyquist,
    ω_c = 2 arcsin(k/2), PM = 90° − ω_c/2."""
    ts = 2e-4
    wc = 2.0 * math.asin(k / 2.0)
    expect_fc, expect_pm = wc / (2 * math.pi * ts), 90.0 - math.degrees(wc / 2.0)

    def L(f):
        zi = np.exp(-2j * np.pi * f * ts)
        return k * zi / (1.0 - zi)

    m = st.margins(L, ts)
    assert m["gain_margin"] == pytest.approx(2.0 / k, rel=1e-9)
    assert m["f_phase_crossover_hz"] == pytest.approx(2500.0)
    assert m["phase_margin_deg"] == pytest.approx(expect_pm, abs=1e-6)
    assert m["f_gain_crossover_hz"] == pytest.approx(expect_fc, rel=1e-7)
    # the same loop through the full API: I controller Ki, plant G00 = k/Ki z⁻¹ (ψ = 1), no sync
    res = st.small_gain(Gains(kp=0.0, ki=0.5, beta_f=0.0, sync_mode="off"), psi=1.0, plant=_siso_plant(k / 0.5))
    o = res["outer"]
    assert o["gain_margin"] == pytest.approx(2.0 / k, rel=1e-9)
    assert o["phase_margin_deg"] == pytest.approx(expect_pm, abs=1e-6)
    assert o["f_gain_crossover_hz"] == pytest.approx(expect_fc, rel=1e-7)
    assert res["stable"] is (k < 2.0) and res["sync"] is None


def test_margins_report_both_loops_for_the_thesis_gains():
    res = st.small_gain(THESIS)
    o, s = res["outer"], res["sync"]
    assert o["open_loop_unstable_poles"] == 0 and s["open_loop_unstable_poles"] == 0
    assert 150 < o["f_bandwidth_hz"] < 300 and o["phase_margin_bandwidth_deg"] > 60
    assert 1.0 < o["gain_margin"] < 3.0 and 0 < o["phase_margin_deg"] < 60        # set by the ~990 Hz mode
    assert 1.0 < s["gain_margin"] and 5 < s["f_bandwidth_hz"] < 20


# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad, match", [
    (dict(kp=float("nan")), "kp"),
    (dict(beta_f=1.0), "beta_f"),
    (dict(beta_f=-0.1), "beta_f"),
    (dict(sync_ki=float("inf")), "sync_ki"),
])
def test_bad_gains_raise_gain_error(bad, match):
    with pytest.raises(GainError, match=match):
        st.small_gain({**THESIS.as_dict(), **bad})


def test_mutated_gains_are_revalidated():
    g = Gains()
    g.ki = float("nan")
    with pytest.raises(GainError, match="ki"):
        st.small_gain(g)


@pytest.mark.parametrize("kwargs, match", [
    (dict(psi=-0.3), "psi"),
    (dict(psi=float("nan")), "psi"),
    (dict(w=float("nan")), "w"),
    (dict(sync_mode="master"), "sync_mode"),
    (dict(extra_delay=-1), "extra_delay"),
    (dict(w_scale="dB"), "w_scale"),
])
def test_bad_arguments_raise_stability_error(kwargs, match):
    with pytest.raises(st.StabilityError, match=match):
        st.small_gain(THESIS, **kwargs)

