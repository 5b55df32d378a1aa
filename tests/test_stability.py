"""Linear stability analysis (piezo_env.stability): the linear model is the twin's
linearization, the nominal verdict agrees with time-domain runs, ‖M‖∞ and the margins agree
with closed forms, and bad input fails with a named error."""

import math
from pathlib import Path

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


@pytest.mark.parametrize("mode", ["stage2", "both", "off"])
def test_fast_margin_matches_small_gain(mode):
    """FastMargin (batched, fixed grid) against the exact small_gain margin on gain sets of the BO box,
    for each sync law: never below it on a stable loop and within 0.005 of it where the margin is > 0.1."""
    rng = np.random.default_rng(1)
    n = 40
    kp, ki, bf = rng.uniform(0.4, 1.5, n), rng.uniform(0.15, 0.35, n), rng.uniform(0.6, 0.9, n)
    dp, di = rng.uniform(0, 0.3, n), rng.uniform(0, 0.4, n)
    fast = st.FastMargin(sync_mode=mode)(kp, ki, bf, dp, di)
    exact = np.array([st.small_gain(Gains(kp=a, ki=b, beta_f=c, sync_kp=d, sync_ki=e, sync_mode=mode),
                                    with_margins=False)["max_relative_uncertainty"]
                      for a, b, c, d, e in zip(kp, ki, bf, dp, di)])
    stable = exact > 0
    assert stable.sum() >= 10 and (exact > 0.1).sum() >= 5
    assert np.all(fast[stable] >= exact[stable] - 1e-12)
    sel = exact > 0.1
    assert np.max(fast[sel] - exact[sel]) < 0.005
    if mode == "stage2":    # the thesis gains: 0.236 (docs/STABILITY.md)
        assert st.FastMargin()([0.9], [0.215], [0.8], [0.21], [0.02])[0] == pytest.approx(0.236, abs=0.002)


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



# ---------------------------------------------------------------------------------------
# an independent oracle for ‖M‖∞: SLICOT's ab13dd (Bruinsma-Steinbuch) on the state space of M
# ---------------------------------------------------------------------------------------
def _slycot():
    return pytest.importorskip("slycot", reason="the H∞ oracle needs slycot (SLICOT's ab13dd): "
                                                "pip install 'piezo-lab[test]' (control>=0.10, slycot>=0.6)")


def _hinf_oracle(loop):
    """(‖M‖∞, f_peak [Hz]) by ab13dd on the block diagram's state space, inputs ω → outputs z
    (the M of small_gain, an interconnection computed apart from the 2×2 frequency algebra).
    tol = 1e-10: python-control's norm() defaults to 1e-6, whose answer lies up to ~2e-9 below
    the peak (the 'both' reading) and would fail the one-sided check below."""
    slycot = _slycot()
    A, B, C, D = loop.state_space()
    n = A.shape[0]
    gpeak, wpeak = slycot.ab13dd("D", "I", "N", "D", n, 2, 2, A, np.eye(n), B[:, 1:3], C[2:4], D[2:4, 1:3], 1e-10)
    return float(gpeak), float(wpeak) / (2.0 * math.pi * loop.ts)


def _oracle_cases():
    """≥ 14 nominally stable cases: the thesis's configurations (Table 7-1's rows share one linear
    loop: K_A and β1 do not enter), every row of the tuned tables in tuners/data, seeded perturbations
    of the thesis gains in each sync mode, and two readings (unequal weights, the literal plant halved)."""
    import glob

    from baselines.thesis import thesis_gains
    from tuners.gaintable import GainTable

    cases = [(f"thesis {c} {m}", thesis_gains("sine30", c, m), {})
             for c, m in (("lin_sync", "stage2"), ("lin_sync", "both"), ("lin", "stage2"), ("none", "stage2"))]
    for path in sorted(glob.glob(str(Path(__file__).parents[1] / "tuners" / "data" / "*.json"))):
        t = GainTable.load(path, check_stability=False)
        cases += [(f"{Path(path).stem} {f:g} Hz", g, {}) for f, g in zip(t.breakpoints_hz, t.gains)]
    rng = np.random.default_rng(7)
    base = THESIS.as_dict()
    for i in range(6):
        d = {**base, **{k: base[k] * float(np.exp(rng.uniform(-0.4, 0.4)))
                        for k in ("kp", "ki", "beta_f", "sync_kp", "sync_ki")}}
        d["beta_f"] = min(d["beta_f"], 0.95)
        d["sync_mode"] = ("stage2", "both", "off")[i % 3]
        cases.append((f"perturbed {i} ({d['sync_mode']})", Gains(**d), {}))
    cases.append(("thesis, absolute weight (w_0 ≠ w_1)", THESIS, dict(w_scale="absolute")))
    cases.append(("literal plant halved (ψ = 0.33)", THESIS, dict(params=st.literal_params(), psi=0.33)))
    return cases


def test_hinf_grid_agrees_with_the_ab13dd_oracle():
    """The grid-based ‖M‖∞ of small_gain equals SLICOT's ab13dd on ≥ 14 stable gain sets to 1e-8
    relative (measured: 2.1e-10 at worst), and never exceeds it (a sampled peak can only
    underestimate the norm; 1e-12 leaves room for rounding). At the oracle's peak frequency the
    2×2 frequency algebra gives the oracle's σ̄ (the two descriptions of M are the same system)."""
    _slycot()
    rows, worst = [], 0.0
    for name, g, kw in _oracle_cases():
        res = st.small_gain(g, with_margins=False, **kw)
        if not res["stable"]:            # ‖M‖∞ is defined for the nominally stable loops only
            continue
        loop = st.linear_loop(g, **kw)
        ref, f_ref = _hinf_oracle(loop)
        rel = (res["hinf"] - ref) / ref
        worst = max(worst, abs(rel))
        rows.append((name, res["hinf"], ref, rel))
        assert res["hinf"] <= ref * (1.0 + 1e-12), f"{name}: grid {res['hinf']!r} above the oracle {ref!r}"
        assert abs(rel) <= 1e-8, f"{name}: grid {res['hinf']!r}, ab13dd {ref!r} ({rel:+.2e})"
        s_ref = float(np.max(st._sigma_max(loop.M(np.array([f_ref])))))
        assert s_ref == pytest.approx(ref, rel=1e-9), name
    assert len(rows) >= 14, f"only {len(rows)} stable cases"
    print(f"\n‖M‖∞ grid vs ab13dd: {len(rows)} gain sets, worst relative difference {worst:.2e}")


def test_a_coarse_sampled_peak_underestimates_and_the_oracle_shows_it():
    """Without the clusters around lightly damped poles (a plain 300-point log grid) the 'both'
    reading's peak of 21.6 near 2469 Hz is missed: the sample stays below the oracle, far outside
    the tolerance of the test above, which therefore catches a grid that misses a resonance."""
    loop = st.linear_loop(Gains(sync_mode="both"))
    ref, f_ref = _hinf_oracle(loop)
    coarse = float(np.max(st._sigma_max(loop.M(np.logspace(-3, math.log10(2500.0), 300)))))
    assert coarse <= ref * (1.0 + 1e-12)
    assert coarse < 0.5 * ref and f_ref == pytest.approx(2469.26, abs=0.01)


# ---------------------------------------------------------------------------------------
# the plots: margins on the Bode diagram, σ̄(M) with the small-gain bound
# ---------------------------------------------------------------------------------------
def _lines(fig, gid):
    out = [ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid() == gid]
    assert len(out) == 1, f"{gid}: {len(out)} artists"
    return out[0]


def _plotted_margins(fig, key):
    """(GM, f_phase_crossover, PM, f_gain_crossover) read off the figure's marker lines."""
    gm = _lines(fig, f"{key}_gm")
    pm = _lines(fig, f"{key}_pm")
    (fpc, fpc2), (mag, zero) = gm.get_xdata(), gm.get_ydata()
    (fgc, fgc2), (ref, ph) = pm.get_xdata(), pm.get_ydata()
    assert fpc == fpc2 and zero == 0.0 and fgc == fgc2
    assert (ref + 180.0) / 360.0 == pytest.approx(round((ref + 180.0) / 360.0), abs=1e-9)   # a −180° + n·360° line
    return 10.0 ** (-mag / 20.0), fpc, ph - ref, fgc


def _control_margins(loop, cut):
    """(GM, f_pc, PM, f_gc) by python-control: the cut loop's state space (block diagram, not the
    2×2 algebra), its frequency response evaluated by python-control, crossings found by its
    stability_margins on that response; Nyquist (z = −1, where L is real) evaluated directly."""
    control = pytest.importorskip("control", reason="the margin oracle needs python-control: "
                                                    "pip install 'piezo-lab[test]' (control>=0.10, slycot>=0.6)")
    A, B, C, D = loop.state_space(cut)
    o = 4 if cut == "outer" else 5                         # output u_ctrl or d, input v: L = −(v → o)
    sys = control.ss(A, B[:, 3:4], -C[o:o + 1], -D[o:o + 1, 3:4], dt=loop.ts)
    fn = 0.5 / loop.ts
    f = np.unique(np.r_[np.logspace(-1, math.log10(fn), 1500), np.linspace(1.0, fn, 2500)])
    f = f[f < fn]
    GM, PM, _, wpc, wgc, _ = control.stability_margins(control.frd(sys, 2 * np.pi * f, smooth=True), returnall=True)
    gms = [(float(g), float(w) / (2 * np.pi)) for g, w in zip(GM, wpc) if g > 1.0]
    ln = complex(sys(-1.0))
    if ln.real < 0 and abs(ln) < 1.0:
        gms.append((1.0 / abs(ln), fn))
    gm, fpc = min(gms)
    i = int(np.argmin(PM))
    return gm, fpc, float(PM[i]), float(wgc[i]) / (2 * np.pi)


@pytest.mark.parametrize("mode", ["stage2", "both"])
def test_plotted_margins_equal_python_control(mode):
    """The GM and PM drawn on the Bode diagram (and their frequencies) equal python-control's
    margins of the same loops, outer and sync, within 1e-6 relative and 1e-4°. 'both' has the
    outer GM at Nyquist."""
    from piezo_env.plots import bode_figure

    g = Gains(sync_mode=mode)
    res = st.small_gain(g)
    loop = st.linear_loop(g)
    fig = bode_figure(st.loop_curves(loop, res), res)
    try:
        for key in ("outer", "sync"):
            gm, fpc, pm, fgc = _plotted_margins(fig, key)
            cgm, cfpc, cpm, cfgc = _control_margins(loop, key)
            assert gm == pytest.approx(cgm, rel=1e-6), key
            assert fpc == pytest.approx(cfpc, rel=1e-6), key
            assert pm == pytest.approx(cpm, abs=1e-4), key
            assert fgc == pytest.approx(cfgc, rel=1e-6), key
            assert gm == pytest.approx(res[key]["gain_margin"], rel=1e-9) and pm == pytest.approx(
                res[key]["phase_margin_deg"], abs=1e-9)                  # the printed margins
    finally:
        import matplotlib.pyplot as plt

        plt.close(fig)


def test_plotted_margins_equal_the_closed_form():
    """L = k z⁻¹/(1 − z⁻¹) through the full API (I controller, plant k/Ki z⁻¹, no sync): the
    markers show GM = 2/k at Nyquist and PM = 90° − ω_c/2 at ω_c = 2 arcsin(k/2); one Bode column."""
    import matplotlib.pyplot as plt

    from piezo_env.plots import bode_figure, sigma_figure

    k = 0.7
    g = Gains(kp=0.0, ki=0.5, beta_f=0.0, sync_mode="off")
    kw = dict(psi=1.0, plant=_siso_plant(k / 0.5))
    res = st.small_gain(g, **kw)
    loop = st.linear_loop(g, **kw)
    curves = st.loop_curves(loop, res)
    fig = bode_figure(curves, res)
    try:
        gm, fpc, pm, fgc = _plotted_margins(fig, "outer")
        wc = 2.0 * math.asin(k / 2.0)
        assert gm == pytest.approx(2.0 / k, rel=1e-9) and fpc == 2500.0
        assert pm == pytest.approx(90.0 - math.degrees(wc / 2.0), abs=1e-6)
        assert fgc == pytest.approx(wc / (2 * math.pi * loop.ts), rel=1e-7)
        assert len(fig.axes) == 2 and not any(ln.get_gid() == "sync_gm" for a in fig.axes for ln in a.get_lines())
    finally:
        plt.close(fig)
    fig = sigma_figure(curves, res)
    try:
        peak = _lines(fig, "sigma_peak")
        assert peak.get_ydata()[0] == pytest.approx(res["hinf"], rel=1e-12)
    finally:
        plt.close(fig)


def test_stability_figures_have_their_artists_and_titles():
    """Bode: 2×2 axes (|L| [dB], phase [deg] against frequency [Hz] up to Nyquist), the margins in
    titles and legends; σ̄(M): the peak ‖M‖∞ at its frequency, the bound line at 1, the verdict in
    the title (NOT certified at W = ψ, certified at W = 0.1, UNSTABLE with one extra sample)."""
    import matplotlib.pyplot as plt

    from piezo_env.plots import bode_figure, sigma_figure

    res = st.small_gain(THESIS)
    loop = st.linear_loop(THESIS)
    curves = st.loop_curves(loop, res)
    fig = bode_figure(curves, res, "thesis")
    try:
        assert len(fig.axes) == 4
        titles = [a.get_title() for a in fig.axes]
        gm_o, pm_o = st.margin_texts(res["outer"])
        gm_s, pm_s = st.margin_texts(res["sync"])
        assert "outer loop" in titles[0] and gm_o in titles[0] and pm_o in titles[0]
        assert "sync loop" in titles[1] and gm_s in titles[1] and pm_s in titles[1]
        assert "1103 Hz" in gm_o and "989 Hz" in pm_o and "2460 Hz" in gm_s and "10.2 Hz" in pm_s
        legends = [t.get_text() for a in fig.axes for t in a.get_legend().get_texts()]
        assert gm_o in legends and pm_o in legends and gm_s in legends and pm_s in legends
        for a in fig.axes:
            assert a.get_xscale() == "log" and a.get_xlim()[1] == pytest.approx(2500.0)
        assert "[dB]" in fig.axes[0].get_ylabel() and "[deg]" in fig.axes[2].get_ylabel()
        assert fig.axes[2].get_xlabel() == "frequency [Hz]"
    finally:
        plt.close(fig)
    fig = sigma_figure(curves, res)
    try:
        ax = fig.axes[0]
        assert "NOT certified" in ax.get_title() and "4.234" in ax.get_title()
        peak = _lines(fig, "sigma_peak")
        assert peak.get_xdata()[0] == pytest.approx(res["f_peak_hz"]) and peak.get_ydata()[0] == pytest.approx(res["hinf"])
        assert list(_lines(fig, "sigma_bound").get_ydata()) == [1.0, 1.0]
        assert np.max(_lines(fig, "sigma_m").get_ydata()) == pytest.approx(res["hinf"], rel=1e-12)
        assert ax.get_xlabel() == "frequency [Hz]" and "[V/V]" in ax.get_ylabel()
    finally:
        plt.close(fig)
    ok = st.small_gain(THESIS, w=0.1)
    fig = sigma_figure(st.loop_curves(st.linear_loop(THESIS, w=0.1), ok), ok)
    try:
        assert ok["robust"] and "certified (robustly stable)" in fig.axes[0].get_title()
    finally:
        plt.close(fig)
    bad = st.small_gain(THESIS, extra_delay=1)
    fig = sigma_figure(st.loop_curves(st.linear_loop(THESIS, extra_delay=1), bad), bad)
    try:
        assert "NOT certified: nominal closed loop UNSTABLE" in fig.axes[0].get_title()
    finally:
        plt.close(fig)


def test_stability_cli_writes_the_plots_and_names_the_margin_frequencies(tmp_path, capsys):
    """`piezo-lab stability --plots DIR --json F`: both PNGs written, the printed margins name their
    frequencies, the JSON holds them (and the plot paths)."""
    import json

    from piezo_env.cli import main

    assert main(["stability", "--plots", str(tmp_path / "p"), "--json", str(tmp_path / "s.json")]) == 1
    out = capsys.readouterr().out
    for name in ("stability_bode.png", "stability_sigma.png"):
        p = tmp_path / "p" / name
        assert p.stat().st_size > 10_000 and p.read_bytes()[:4] == b"\x89PNG", name
    assert "outer loop: GM 1.84 (5.3 dB) at the phase crossover 1103 Hz, PM 16.9° at the gain crossover 989 Hz" in out
    assert "sync loop:  GM 3.00 (9.6 dB) at the phase crossover 2460 Hz, PM 97.7° at the gain crossover 10.2 Hz" in out
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["outer"]["f_phase_crossover_hz"] == pytest.approx(1103.386, abs=1e-3)
    assert data["outer"]["f_gain_crossover_hz"] == pytest.approx(988.889, abs=1e-3)
    assert data["sync"]["f_phase_crossover_hz"] == pytest.approx(2459.750, abs=1e-3)
    assert data["sync"]["f_gain_crossover_hz"] == pytest.approx(10.2006, abs=1e-3)
    assert sorted(Path(p).name for p in data["plots"]) == ["stability_bode.png", "stability_sigma.png"]
    f = tmp_path / "afile"
    f.write_text("x")
    assert main(["stability", "--plots", str(f)]) == 2                   # a file is not a plot directory
    assert "not a directory" in capsys.readouterr().err


def test_small_gain_batch_matches_small_gain_around_the_tuning_boundary():
    """The tuner's batched constraint (small_gain_batch) against small_gain one gain set at a time, on
    300 random gain sets of the BO box (GAIN_BOUNDS, the three sync laws), most near the 0.2 boundary:
    the same margins and ‖M‖∞ (to 1e-12; the same computation, batched) and not one feasibility
    decision at 0.2 differs."""
    from piezo_env.control.gains import GAIN_BOUNDS

    rng = np.random.default_rng(16)
    gl = []
    near = {"kp": (0.5, 1.0), "ki": (0.15, 0.3), "beta_f": (0.7, 0.9), "sync_kp": (0.0, 0.3), "sync_ki": (0.0, 0.4)}
    for i in range(300):      # a third from the whole box, the rest from where the tuned rows' margins are ~0.2
        box = GAIN_BOUNDS if i % 3 == 0 else near
        kw = {k: float(rng.uniform(box[k][0], box[k][1])) for k in near}
        gl.append(Gains(**kw, sync_mode=("stage2", "both", "off")[i % 3]))
    b = st.small_gain_batch(gl)
    ex = [st.small_gain(g, with_margins=False) for g in gl]
    m = np.array([e["max_relative_uncertainty"] for e in ex])
    h = np.array([e["hinf"] for e in ex])
    assert np.sum(np.abs(m - 0.2) < 0.03) >= 10 and np.sum(m >= 0.2) >= 20 and np.sum(m < 0.2) >= 20
    assert np.array_equal(b["stable"], np.array([e["stable"] for e in ex]))
    assert np.array_equal(b["margin"] >= 0.2, m >= 0.2)
    fin = np.isfinite(m)
    assert np.array_equal(fin, np.isfinite(b["margin"]))
    assert np.max(np.abs(b["margin"][fin] - m[fin])) <= 1e-12
    fin = np.isfinite(h)
    assert np.array_equal(fin, np.isfinite(b["hinf"]))
    assert np.max(np.abs(b["hinf"][fin] - h[fin])) <= 1e-12 * max(1.0, np.max(h[fin]))
