"""The compared methods added for the like-for-like comparison: the inverse Prandtl-Ishlinskii
feed-forward (Qin), the three synchronisation structures of Lorenz and Koren, and the robust
cross-coupled control's integrator (ch. 7.5.2). Closed forms and plain-Python references;
the stability of every baseline at every reference is ``test_baselines.py``'s."""

from __future__ import annotations

import cmath
import math
from dataclasses import replace

import numpy as np
import pytest

from baselines import compared_loop
from baselines import ccc, prandtl
from baselines.methods import BASELINES, ROBUST_CCC_K_PER_S, TS, get, prandtl_model
from baselines.robust import integrator_argument, integrator_response, measured_integrator_response
from baselines.thesis import thesis_gains
from piezo_env import Gains, Simulator, references
from piezo_env.control.controller import CS_PREV0, CS_PREV1


@pytest.fixture(scope="module")
def sim():
    return Simulator()


# ---------------------------------------------------------------- play and PI operators (P1)-(P3)

def _random_walk(rng, n, scale=1.0):
    return np.cumsum(rng.normal(0.0, scale, n))


def test_play_equals_its_plain_python_reference_and_its_known_properties():
    rng = np.random.default_rng(0)
    u = rng.uniform(-3.0, 3.0, 5000)
    for r in (0.0, 0.1, 0.7, 2.5):
        z = prandtl.play(u, r, 0.0)
        assert np.array_equal(z, prandtl.play_py(u, r, 0.0))
        assert np.all(np.abs(z - u) <= r + 1e-15)               # the output stays in the band [u − r, u + r]
    assert np.array_equal(prandtl.play(u, 0.0, 0.0), u)          # F_0 is the identity
    # a rising input from a state z0 inside its first band: F = max(u − r, z0); falling: min(u + r, z0)
    up = np.linspace(0.0, 2.0, 300)
    assert np.array_equal(prandtl.play(up, 0.5, 0.2), np.maximum(up - 0.5, 0.2))
    assert np.array_equal(prandtl.play(-up, 0.5, 0.2), np.minimum(-up + 0.5, 0.2))
    # rate independence: monotone samples inserted between samples do not change the output at them
    fine = np.concatenate([np.linspace(a, b, 7)[:-1] for a, b in zip(u[:-1], u[1:])] + [u[-1:]])
    assert np.array_equal(prandtl.play(fine, 0.7, 0.0)[::6], prandtl.play(u, 0.7, 0.0))
    # Lipschitz with constant 1 in the sup norm
    v = u + rng.uniform(-0.05, 0.05, u.size)
    assert np.max(np.abs(prandtl.play(u, 0.7, 0.0) - prandtl.play(v, 0.7, 0.0))) <= np.max(np.abs(u - v)) + 1e-15
    # a periodic input that spans more than 2r gives a periodic output after its first period
    per = np.tile(np.sin(np.linspace(0, 2 * np.pi, 101)[:-1]) * 1.5, 3)
    z = prandtl.play(per, 0.4, 0.0)
    assert np.array_equal(z[100:200], z[200:300])


def _operator(rng, n=10):
    r = np.r_[0.0, np.sort(rng.uniform(0.0, 2.0, n - 1))]
    w = np.r_[1.3, rng.uniform(-0.12, 0.25, n - 1)]
    assert np.all(np.cumsum(w) > 0)
    return r, w


def test_pi_operator_equals_its_plain_python_reference():
    rng = np.random.default_rng(1)
    r, w = _operator(rng)
    u = rng.uniform(-3.0, 3.0, 3000)
    z0 = prandtl.rest_states(r, -2.0)
    assert np.allclose(prandtl.pi_operator(u, r, w, z0), prandtl.pi_operator_py(u, r, w, z0), rtol=0, atol=1e-14)


@pytest.mark.parametrize("rest", [False, True])
def test_pi_inverse_composed_with_the_operator_is_the_identity(rest):
    """(P3): Γ⁻¹[Γ[u]] = u and Γ[Γ⁻¹[y]] = y to 1e-12 on a dense random input (jumps of any
    size: the play is exact on every monotone segment), from zero or from the rest states."""
    rng = np.random.default_rng(2)
    r, w = _operator(rng)
    z0 = prandtl.rest_states(r, -2.0) if rest else np.zeros(r.size)
    ri, wi, zi = prandtl.inverse_weights(r, w, z0)
    assert np.all(np.diff(ri) > 0) and wi[0] == 1.0 / w[0]
    c = float(np.dot(w, z0))  # Γ at rest
    for u in (rng.uniform(-3.0, 3.0, 20000), _random_walk(rng, 20000, 0.05)):
        y = prandtl.pi_operator(u, r, w, z0)
        assert np.max(np.abs(prandtl.pi_operator(y, ri, wi, zi) - u)) < 1e-12
        yy = c + rng.uniform(-4.0, 4.0, 20000)
        assert np.max(np.abs(prandtl.pi_operator(prandtl.pi_operator(yy, ri, wi, zi), r, w, z0) - yy)) < 1e-12


def test_pi_inverse_refuses_a_loading_curve_that_is_not_increasing():
    with pytest.raises(ValueError, match="partial sum S_2"):
        prandtl.inverse_weights([0.0, 0.5, 1.0], [1.0, -0.4, -0.7])
    with pytest.raises(ValueError, match="thresholds"):
        prandtl.inverse_weights([0.1, 0.5], [1.0, 0.1])


def test_pi_identified_on_the_zigzag_fits_and_its_feedforward_inverts_it(sim):
    m = prandtl_model(sim)
    assert m.r.size == prandtl.N_PLAYS and m.r[0] == 0.0
    assert m.rms_nm < 5.0 and m.max_nm < 20.0                  # fit on the Fig. 5-1 zigzag (1.9 / 8.0 nm)
    assert np.all(np.cumsum(m.w) > 0)                          # invertible
    ref = references.by_name("sine60", 0.3)
    ff = prandtl.pi_feedforward(m, ref.values)
    assert np.max(np.abs(m.forward(ff) - ref.values)) < 1e-12  # the model reproduces r from its command
    assert abs(m.forward(np.zeros(5))).max() < 1e-15           # 0 at rest


def test_inverse_prandtl_removes_most_of_the_hysteresis_on_the_stair(sim):
    """Against a linear feed-forward with the same mean slope (the inverse of a PI without plays)."""
    ref = references.stair()
    b = get("inverse_prandtl")
    g = b.gains("stair")
    ff = b.feedforward(sim, ref)
    inv = sim.run(ref, g, u_ff=ff, record=False).metrics["error_std_nm"]["a"]
    lin = np.polyval(np.polyfit(ref.values, ff, 1), ref.values)
    lin_e = sim.run(ref, g, u_ff=lin, record=False).metrics["error_std_nm"]["a"]
    assert inv < 0.5 * lin_e, (inv, lin_e)


# ---------------------------------------------------------------- sync structures (Lorenz, Koren)

def test_master_command_sends_the_same_command_to_both_axes(sim):
    b = get("master_command")
    g = b.gains("sine30")
    assert g.sync_mode == "off" and (g.k_a0, g.k_a1) == (13.6, 13.5)
    s = sim.run(references.by_name("sine30", 0.2), g, seed=0).signals
    assert np.allclose(s["u0"] - s["u_cmp0"], s["u_ctrl"], rtol=0, atol=1e-12)
    assert np.allclose(s["u1"] - s["u_cmp1"], s["u_ctrl"], rtol=0, atol=1e-12)


def test_ccc_loop_with_the_thesis_law_equals_the_kernel_bit_for_bit(sim):
    """The separate loop of baselines.ccc runs the kernel's plant calls and metrics: with the
    thesis's controller in it, every metric and recorded signal equals Simulator.run exactly."""
    for name, sync_mode in (("sine60", "stage2"), ("stair", "master_slave")):
        ref = references.by_name(name, 0.3)
        g = replace(thesis_gains(name), sync_mode=sync_mode)
        ff = 0.01 * np.sin(np.arange(ref.n) * 0.01)
        a = sim.run(ref, g, seed=3, u_ff=ff)
        b = compared_loop.run_koren(sim, [ref], [g], [3], record=True, u_ff=[ff])[0]
        assert a.metrics == b.metrics
        for k in a.signals:
            assert np.array_equal(a.signals[k], b.signals[k]), k


def test_koren_core_equals_its_plain_python_reference(check_core_tick):
    kg = ccc.KorenGains(0.9, 0.215, 0.8, 13.6, 13.5, 0.963, 0.3, 0.05, True)
    check_core_tick(ccc.koren_core, ccc.koren_step_py, kg,
                    lambda cs: (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, cs[CS_PREV0], cs[CS_PREV1]), ccc.KOREN_STATE, 0.01)


def test_koren_distribution_equals_the_kernels_symmetric_sync_without_axis_loops(sim):
    """With the axis PIs off, (K2)-(K3) give c0 = u_ff − (W/2)·Δy, c1 = u_ff + (W/2)·Δy: the
    kernel's eq. 6.13 mode ("both") with D = W/2 — a closed-loop cross-check of the structure."""
    ref = references.by_name("sine30", 0.4)
    ff = np.interp(np.arange(ref.n), [0, ref.n], [0.0, 2.0]) + 0.3 * np.sin(np.arange(ref.n) * 2 * np.pi * 30 * TS)
    kg = ccc.KorenGains(0.0, 0.0, 0.8, 13.6, 13.5, 0.963, 0.4, 0.04, True)
    g = Gains(0.0, 0.0, 0.8, 13.6, 13.5, 0.963, 0.2, 0.02, True, "both")
    a = sim.run(ref, g, seed=0, u_ff=ff).signals
    b = compared_loop.run_koren(sim, [ref], [kg], [0], record=True, u_ff=[ff])[0].signals
    for k in ("y0", "y1", "u0", "u1"):
        assert np.allclose(a[k], b[k], rtol=1e-9, atol=1e-12), k
    assert np.ptp(a["y0"] - a["y1"]) > 1e-3                    # the sync unit did act


def test_koren_ccc_closes_each_axis_on_its_own_laser(sim):
    """Its axis-1 PI sees y1: with W = 0 the two axes are independent loops on the same r."""
    ref = references.by_name("sine30", 0.5)
    kg = replace(get("koren_ccc").gains("sine30"), w_p=0.0, w_i=0.0)
    res = compared_loop.run_koren(sim, [ref], [kg], [0], record=True)[0]
    assert not res.metrics["diverged"] and res.metrics["counts"]["amplifier_limit"] == 0
    assert not np.allclose(res.signals["u0"] - res.signals["u_cmp0"], res.signals["u1"] - res.signals["u_cmp1"])


# ---------------------------------------------------------------- robust CCC: an integrator and a sine

def test_integrator_gain_and_phase_at_30_hz_closed_form():
    """(R1): the sync unit's integrator Di/(1 − z⁻¹), fed a 30 Hz sine through the kernel's own
    sync_step, has the closed-form gain Di/(2 sin(ωTs/2)) and phase −90° + ωTs/2; both within
    0.1 % / 0.6° of the continuous k/s (k/ω, −90°)."""
    w = 2 * math.pi * 30.0
    for k in (1.0, ROBUST_CCC_K_PER_S):
        di = k * TS
        c = integrator_response(di, 30.0, TS)
        assert abs(c) == pytest.approx(di / (2 * math.sin(w * TS / 2)), rel=1e-12)
        assert math.degrees(cmath.phase(c)) == pytest.approx(-90.0 + math.degrees(w * TS / 2), abs=1e-9)
        assert abs(c) == pytest.approx(k / w, rel=1e-3)
        assert abs(math.degrees(cmath.phase(c)) + 90.0) < 1.1
        m = measured_integrator_response(di, 30.0, TS)
        assert abs(m - c) < 1e-9 * abs(c) + 1e-12


def test_integrator_sync_unit_tracks_the_stair_but_not_the_30_hz_sine(sim):
    """Ch. 7.5.2 measured: with C = k/s (k = 100 s⁻¹, the thesis's Di) the sync error at 30 Hz
    keeps at least 90 % of its amplitude without a sync unit, more than with the thesis's PI;
    the same integrator removes most of the stair's sync error (the thesis: "better tracking
    result in step input", "almost no effect" at 30 Hz). The literal C = 1/s does nothing."""
    a = integrator_argument(sim, duration_s=0.6)
    u = a["units"]
    amp = {n: u[n]["sync_amplitude_nm"] for n in u}
    stair = {n: u[n]["stair_sync_std_nm"] for n in u}
    assert amp["integrator"] > 0.9 * amp["none"]
    assert amp["pi"] < amp["integrator"]
    assert stair["integrator"] < 0.5 * stair["none"]
    assert amp["integrator_literal"] > 0.99 * amp["none"] and stair["integrator_literal"] > 0.9 * stair["none"]
    assert u["integrator"]["gain_v_per_um"] == pytest.approx(ROBUST_CCC_K_PER_S / (2 * math.pi * 30), rel=1e-3)


def test_new_baselines_are_registered():
    for name in ("inverse_prandtl", "inverse_prandtl_pi", "master_command", "koren_ccc", "robust_ccc"):
        assert name in BASELINES
    g = get("robust_ccc").gains("sine60")
    assert g.sync_kp == 0.0 and g.sync_ki == pytest.approx(0.02) and g.sync_mode == "stage2"


# ---------------------------------------------------------------- parameter spaces (for a tuner)

def test_parameter_spaces_hold_the_published_points_and_reproduce_them():
    from baselines.spaces import INTEGER, PARAMETER_SPACES, ROBUST_STABILITY, baseline_with, published_point

    assert set(PARAMETER_SPACES) == set(ROBUST_STABILITY)
    for method, space in PARAMETER_SPACES.items():
        for name, (lo, hi, log, unit, desc) in space.items():
            assert lo < hi and (lo > 0 or not log) and unit and desc, (method, name)
        for ref in ("stair", "sine30", "sine60", "sine100"):
            pt = published_point(method, ref)
            assert set(pt) == set(space)
            for k, v in pt.items():
                assert space[k][0] <= v <= space[k][1], (method, ref, k, v)
                assert k not in INTEGER or int(v) == v
            assert baseline_with(method, **pt).gains(ref) == get(method).gains(ref)
    assert published_point("robust_ccc", "sine30")["k_i_per_s"] == pytest.approx(ROBUST_CCC_K_PER_S)
    b = baseline_with("koren_ccc", w_p=0.5)
    assert b.gains("sine60").w_p == 0.5 and b.runner is get("koren_ccc").runner
    with pytest.raises(ValueError, match="outside its box"):
        baseline_with("robust_ccc", k_i_per_s=1e5)
    with pytest.raises(KeyError, match="unknown parameter"):
        baseline_with("master_command", w_p=0.1)


def test_a_point_of_the_prandtl_space_changes_the_identified_operator(sim):
    from baselines.spaces import baseline_with

    ref = references.by_name("sine30", 0.2)
    ff6 = baseline_with("inverse_prandtl", n_plays=6).feedforward(sim, ref)
    ff10 = get("inverse_prandtl").feedforward(sim, ref)
    assert ff6.shape == ff10.shape and not np.allclose(ff6, ff10)
