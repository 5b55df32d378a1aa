"""Identification (piezo_env.identify) on twin recordings with known parameters, noise on.

Must show (issue): T_em within 2 % from a slow ramp; the Preisach loop error of the
zigzag fit below 2 % of the loss span; linear fits of at least 90 % per path on chirps.
Plus the named errors for a too short zigzag and NaN inputs.
"""

import math

import numpy as np
import pytest

from piezo_env import Gains, Simulator, TwinParams, references
from piezo_env.hysteresis.everett import KIND_POLY, everett_py
from piezo_env.identify import (IdentificationError, InputDataError, RankDeficientError, TemError, estimate_t_em,
                                fit_preisach, identify, twin_equivalent_gamma)
from piezo_env.identify.preisach_fit import _basis, unscale_everett, replay_loss
from piezo_env.plant.mechanics import dc_gains, plant_coefficients

OPEN = Gains(compensation=False, sync_mode="off")
PARAMS = TwinParams()  # the defaults: noise on (1.25 nm laser, 0.3 mV on V_e)


@pytest.fixture(scope="module")
def sim():
    return Simulator(PARAMS)


@pytest.fixture(scope="module")
def zigzag_run(sim):
    """Thesis Fig. 5-1 zigzag: 10 nested levels up to 2.5 V at 10 V/s, both axes."""
    return sim.run(references.zigzag(2.5, 10, 10.0), OPEN, seed=3).signals


@pytest.fixture(scope="module")
def chirps(sim):
    from piezo_env.identify.linear import chirp_recordings

    est = chirp_recordings(sim, seed=0)  # eq. 5.17 on one axis, the other at 0 V
    val = chirp_recordings(sim, seed=10, reference=references.chirp(amplitude_v=1.0))
    return est, val


# ---- the per-axis open loop is the kernel's: equal to the voltage-reference run and to the reference ----
def single_axis(sim, ref, axis, seed):
    return sim.open_loop_axis(ref, axis, seed=seed).signals


def test_per_axis_open_loop_equals_the_kernel_and_the_plain_python_reference(sim):
    from piezo_env.loop.reference import reference_run

    ref = references.zigzag(2.0, 4, 50.0)
    a = sim.run(ref, OPEN, seed=1).signals            # one command on both actuators (a voltage reference)
    b = sim.open_loop(ref.values, ref.values, seed=1).signals
    for k in b:  # the same kernel: bit for bit
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    # different commands per actuator against the independent plain-Python tick
    u1 = 0.5 * ref.values[::-1].copy()
    c = sim.open_loop(ref.values, u1, seed=2).signals
    zero = references.from_array(np.zeros(ref.n), kind="voltage")
    want = reference_run(sim, zero, OPEN, seed=2, u_ff=np.column_stack([ref.values, u1]))
    for k in want:
        np.testing.assert_allclose(c[k], want[k], rtol=1e-9, atol=1e-12, err_msg=k)
    assert np.array_equal(c["u1"], u1) and np.array_equal(c["u0"], ref.values)  # the commands, exactly


# ---- T_em (eqs. 4.6-4.12) ----
@pytest.mark.parametrize("axis", [0, 1])
def test_t_em_recovered_from_twin_ramp(sim, axis):
    rec = single_axis(sim, references.triangle(2.5, 10.0, 1), axis, seed=5 + axis)
    gamma = twin_equivalent_gamma(PARAMS, axis)
    r = estimate_t_em(rec[f"u{axis}"], rec[f"y{axis}_meas"], rec[f"v_e{axis}"], PARAMS["charge.c_e_uF"],
                      PARAMS["charge.c_p_uF"], gamma, PARAMS["charge.n_parallel"])
    err_pct = 100 * abs(r.t_em / PARAMS["charge.t_em"] - 1)
    assert err_pct < 2.0, r
    assert r.roots[0] * r.roots[1] == pytest.approx(gamma * PARAMS["charge.c_p_uF"])
    assert r.t_em == r.roots[0] and r.rule == "conditioning"  # on the twin both roots give rising curves
    assert all(s > 0 for s in r.slopes[0])


def test_t_em_with_the_ansys_gamma_has_no_real_root_on_the_twin(sim):
    """The twin's mechanics (G00) imply Γ ≈ 35.7 N/µm, not 90.2: eq. 4.12 then has no real root."""
    assert twin_equivalent_gamma(PARAMS, 0) == pytest.approx(35.74, abs=0.05)
    rec = single_axis(sim, references.triangle(2.5, 10.0, 1), 0, seed=5)
    with pytest.raises(TemError, match="no real root"):
        estimate_t_em(rec["u0"], rec["y0_meas"], rec["v_e0"], 84.0, 1.8, 90.2)


def test_t_em_root_choice_rejects_the_root_whose_u_p_falls():
    """Thesis numbers (Γ 90.2, c_p 1.8, roots 4.95/32.81) with a charge that is not proportional to
    Δ_p near the start: the large root's u_p = (q − 2TΔ_p)/(2c_p) then falls there (Fig. 4-10)."""
    u = np.linspace(0.0, 10.0, 4001)
    y = 0.3 * u                               # µm, a slow ramp (u_amp = 10 u up to 100 V)
    dp = y / 2
    x = dp / dp.max()
    s = (4.95 + 32.81) * (0.55 + 0.9 * x)     # local q/(2Δ_p) varies along the ramp
    q = 2 * dp * s
    r = estimate_t_em(u, y, q / 84.0, 84.0, 1.8, 90.2, 2)
    assert r.admissible == (True, False) and r.rule == "unique" and r.t_em == r.roots[0]


def test_t_em_named_errors():
    u = np.linspace(0, 2, 500)
    y = 2 * u
    ve = 0.02 * u
    bad = ve.copy()
    bad[100] = np.nan
    with pytest.raises(InputDataError, match="v_e: sample 100"):
        estimate_t_em(u, y, bad, 84.0, 1.8, 30.0)
    with pytest.raises(InputDataError, match="samples"):
        estimate_t_em(u, y[:-1], ve, 84.0, 1.8, 30.0)
    with pytest.raises(InputDataError, match="gamma"):
        estimate_t_em(u, y, ve, 84.0, 1.8, -1.0)
    assert issubclass(TemError, IdentificationError)


# ---- Preisach (eqs. 5.2-5.6) ----
def test_unscaling_is_exact():
    rng = np.random.default_rng(0)
    r = rng.normal(size=10)
    c, h = 1.1, 1.7
    q = unscale_everett(r, c, h)
    for a, b in ((2.5, 0.3), (0.7, -2.0), (1.0, 1.0)):
        scaled = float(_basis(np.array([(a - c) / h]), np.array([(b - c) / h]))[0] @ r)
        assert everett_py(KIND_POLY, q, np.zeros((1, 1)), 0.0, 1.0, a, b) == pytest.approx(scaled, abs=1e-12)


def test_preisach_loop_error_below_2_percent(zigzag_run):
    s = zigzag_run
    f = fit_preisach(s["u0"], s["y0_meas"], s["v_e0"], t_em=PARAMS["charge.t_em"])
    assert f.rank == 10 and f.n_maxima == 10 and f.condition < 1e4
    assert f.loop_error_max_pct < 2.0 and f.loop_error_rms_pct < 0.5, f
    # against the twin's true loss too (the observer is not the truth)
    true = s["u_h0"][: f.u_in.size] / 10
    assert 100 * np.max(np.abs(f.u_h_model - true)) / f.loss_span < 2.0
    # the fitted Everett function equals the twin's on the identified triangle 0 <= β <= α <= 2.5
    grid = [(a, b) for a in np.linspace(0.25, 2.5, 10) for b in np.linspace(0, a, 5)]
    qt = np.asarray(PARAMS["hysteresis.coeffs"])
    errs = [f.everett(a, b) - everett_py(KIND_POLY, qt, np.zeros((1, 1)), 0.0, 1.0, a, b) for a, b in grid]
    assert np.max(np.abs(errs)) < 0.02 * f.loss_span


def test_preisach_loss_can_be_given(zigzag_run):
    u = zigzag_run["u0"]
    uh = replay_loss(u, PARAMS["hysteresis.coeffs"], -2.0, 12.0)  # noise-free model loss
    f = fit_preisach(u, u_h=uh)
    np.testing.assert_allclose(f.coeffs, PARAMS["hysteresis.coeffs"], atol=1e-8)
    assert f.loop_error_max_pct < 1e-6


def test_preisach_too_short_zigzag_is_rank_deficient(sim):
    s = sim.run(references.zigzag(2.5, 2, 10.0), OPEN, seed=0).signals
    with pytest.raises(RankDeficientError, match="2 distinct reversal maxima"):
        fit_preisach(s["u0"], s["y0_meas"], s["v_e0"])
    s3 = sim.run(references.zigzag(2.5, 3, 10.0), OPEN, seed=0).signals
    with pytest.raises(RankDeficientError, match="at least 4"):
        fit_preisach(s3["u0"], s3["y0_meas"], s3["v_e0"], rows="thesis")
    ramp = sim.run(references.triangle(2.5, 10.0, 1), OPEN, seed=0).signals
    with pytest.raises(RankDeficientError):
        fit_preisach(ramp["u0"], ramp["y0_meas"], ramp["v_e0"])


def test_preisach_nan_is_named(zigzag_run):
    ve = zigzag_run["v_e0"].copy()
    ve[1234] = np.nan
    with pytest.raises(InputDataError, match="v_e: sample 1234"):
        fit_preisach(zigzag_run["u0"], zigzag_run["y0_meas"], ve)
    with pytest.raises(InputDataError, match="rows"):
        fit_preisach(zigzag_run["u0"], zigzag_run["y0_meas"], zigzag_run["v_e0"], rows="all")


# ---- linear model (eqs. 5.14-5.22) ----
def test_linear_fits_at_least_90_percent(chirps):
    pytest.importorskip("nfoursid")
    from piezo_env.identify.linear import identify_plant

    est, val = chirps
    lm = identify_plant(est, val, source="observer", t_em=PARAMS["charge.t_em"])
    assert set(lm.paths) == {"g00", "g01", "g10", "g11"}
    B, A = plant_coefficients(PARAMS)
    true_dc = dict(zip(("g00", "g10", "g01", "g11"), dc_gains(B, A)))
    for name, m in lm.paths.items():
        assert m.fit_val_pct >= 90.0, (name, m.fit_val_pct)            # the N4SID model
        assert m.structured_fit_val_pct >= 90.0, (name, m.structured_fit_val_pct)
        assert m.dc_gain == pytest.approx(true_dc[name], rel=0.05), name
        assert np.all(np.abs(m.poles) < 1)


def test_linear_named_errors(chirps):
    pytest.importorskip("nfoursid")
    from piezo_env.identify.linear import identify_path, nrmse_fit

    est, _ = chirps
    u = est[0]["u_p0"] / 10
    y = est[0]["y0_meas"].copy()
    y[7] = math.nan
    with pytest.raises(InputDataError, match="y: sample 7"):
        identify_path(u, y, name="g00")
    with pytest.raises(InputDataError, match="at least"):
        identify_path(u[:50], y[:50], name="g00")
    assert nrmse_fit([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 100.0


# ---- everything together: overrides TwinParams accepts ----
def test_identify_returns_accepted_overrides(sim, zigzag_run, chirps):
    pytest.importorskip("nfoursid")
    ramp = single_axis(sim, references.triangle(2.5, 10.0, 1), 0, seed=5)
    est, val = chirps
    ov, det = identify(ramp, zigzag_run, est, chirps_val=val, gamma_n_per_um=twin_equivalent_gamma(PARAMS),
                       return_details=True)
    twin = TwinParams(ov)  # accepted as is
    assert ov["charge.t_em"] == pytest.approx(4.95, rel=0.02)
    assert len(ov["hysteresis.coeffs"]) == 10
    assert ov["hysteresis.scale_1"] == pytest.approx(PARAMS["hysteresis.scale_1"], rel=0.02)
    assert ov["mechanics.g10_ratio"] == pytest.approx(PARAMS["mechanics.g10_ratio"], rel=0.05)
    assert {f"mechanics.{g}_{k}" for g in ("g00", "g01", "g11") for k in ("gain", "zero", "pole", "a1", "a2")} <= set(ov)
    B, A = plant_coefficients(twin)
    np.testing.assert_allclose(dc_gains(B, A), dc_gains(*plant_coefficients(PARAMS)), rtol=0.05)
    assert det["preisach"][0].loop_error_max_pct < 2.0


def test_identify_then_simulate_reproduces_the_recordings(sim, zigzag_run, chirps):
    """identify → simulate (the issue's stated NRMSE): the identified twin, run with other
    noise seeds, reproduces the held-out chirps with NRMSE ≤ 2 % on the direct paths and
    ≤ 6 % on the cross paths (measured 0.6/0.9 % and 3.3/3.5 %), the zigzag ≤ 3 % (0.9/1.2 %).
    NRMSE = ‖y − ŷ‖ / ‖y − mean(y)‖."""
    pytest.importorskip("nfoursid")
    ramp = single_axis(sim, references.triangle(2.5, 10.0, 1), 0, seed=5)
    est, val = chirps
    ov = identify(ramp, zigzag_run, est, chirps_val=val, gamma_n_per_um=twin_equivalent_gamma(PARAMS))
    twin = Simulator(TwinParams(ov))

    def nrmse(y, yh):
        return float(np.linalg.norm(y - yh) / np.linalg.norm(y - y.mean()))

    for ax in (0, 1):
        rep = single_axis(twin, references.chirp(amplitude_v=1.0), ax, seed=99)
        assert nrmse(val[ax][f"y{ax}"], rep[f"y{ax}"]) < 0.02
        assert nrmse(val[ax][f"y{1 - ax}"], rep[f"y{1 - ax}"]) < 0.06
    zz = twin.run(references.zigzag(2.5, 10, 10.0), OPEN, seed=4).signals
    for i in (0, 1):
        assert nrmse(zigzag_run[f"y{i}_meas"], zz[f"y{i}_meas"]) < 0.03


# ---- the N4SID fit beside the chirp data: identify --plots without --loop ----
def test_empirical_response_recovers_a_known_filter():
    """The DFT-ratio estimate behind the fit figure's empirical curve: y = (0.5 z⁻¹ + 0.25 z⁻²) u
    on 4 s of white input is recovered within 2 % (99th percentile; median 0.6 %) over the band."""
    from piezo_env.identify.linear import empirical_response

    u = np.random.default_rng(1).standard_normal(20000)
    y = np.r_[0.0, 0.5 * u[:-1]] + np.r_[0.0, 0.0, 0.25 * u[:-2]]
    f, h = empirical_response(u, y, 5000.0)
    zi = np.exp(-2j * np.pi * f / 5000.0)
    err = np.abs(h - (0.5 * zi + 0.25 * zi**2)) / np.abs(0.5 * zi + 0.25 * zi**2)
    assert f.size > 5000 and f[0] > 0 and f[-1] <= 2500.0
    assert np.median(err) < 0.006 and np.percentile(err, 99) < 0.02


def test_identify_plots_the_n4sid_fit_without_loop(tmp_path, capsys):
    """`identify --chirp0 --chirp1 --plots DIR` (no --loop) writes DIR/identify_fit.png; the figure
    holds one row per path with the measured chirp response, the N4SID model's output and the
    empirical frequency response, and each row's title carries the fit % the command prints,
    which is the fit of the two plotted curves."""
    import re

    import matplotlib.pyplot as plt

    from piezo_env.cli import main
    from piezo_env.identify.linear import nrmse_fit, path_signals
    from piezo_env.plots import identification_fit_figure
    from piezo_env.recording import read_recording

    pytest.importorskip("nfoursid")
    for ax in (0, 1):
        assert main(["simulate", "--reference", "chirp", "--drive-axis", str(ax), "--out", str(tmp_path / f"c{ax}.csv")]) == 0
    capsys.readouterr()
    assert main(["identify", "--chirp0", str(tmp_path / "c0.csv"), "--chirp1", str(tmp_path / "c1.csv"),
                 "--plots", str(tmp_path / "plots")]) == 0
    cap = capsys.readouterr()
    out = cap.out
    png = tmp_path / "plots" / "identify_fit.png"
    assert f"plot: {png}" in cap.err and png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 50_000
    printed = {m[0].lower(): float(m[1]) for m in re.findall(r"^(G\d\d) \(N4SID order 3\): fit (-?[\d.]+) %", out, re.M)}
    assert set(printed) == {"g00", "g01", "g10", "g11"}
    recs = {ax: read_recording(tmp_path / f"c{ax}.csv") for ax in (0, 1)}
    _, det = identify(chirps=recs, return_details=True)                   # what the command ran
    fig = identification_fit_figure(det["linear"].paths, 5000.0)
    try:
        assert len(fig.axes) == 12
        for i, name in enumerate(("g00", "g01", "g10", "g11")):
            title = fig.axes[3 * i].get_title()
            assert title.startswith(name.upper()) and f"N4SID fit {printed[name]:.1f} %" in title, title
            lines = {ln.get_gid(): ln for ln in fig.axes[3 * i].get_lines()}
            y_meas, y_model = lines[f"{name}_measured"].get_ydata(), lines[f"{name}_n4sid"].get_ydata()
            ai, ao = {"g00": (0, 0), "g01": (0, 1), "g10": (1, 0), "g11": (1, 1)}[name]
            _, y_rec = path_signals(recs[ai], ai, ao, t_em=PARAMS["charge.t_em"])
            np.testing.assert_array_equal(y_meas, y_rec)                # the chirp data as recorded
            assert round(nrmse_fit(y_meas, y_model), 1) == printed[name]
            etfe = [ln for ln in fig.axes[3 * i + 1].get_lines() if ln.get_gid() == f"{name}_etfe"]
            assert len(etfe) == 1 and etfe[0].get_xdata().size > 100 and etfe[0].get_xdata().max() <= 2500.0
    finally:
        plt.close(fig)
