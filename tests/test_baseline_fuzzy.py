"""Adaptive fuzzy synchronisation (Shih, ch. 7.5.1; Mudi & Pal's self-tuning fuzzy PI), baselines/fuzzy.py:
the compiled step against its plain-Python reference, the closed-form properties of the rule base, the
frozen fuzzy PI against the kernel's PI, and the method on the twin."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from baselines import compared_loop
from baselines import fuzzy
from baselines.methods import BASELINES, get
from piezo_env import Gains, Simulator, references
from piezo_env.control.controller import CS_PREV0, CS_PREV1


@pytest.fixture(scope="module")
def sim():
    return Simulator()


# ---------------------------------------------------------------- the fuzzy unit (F1)-(F4)

def test_fuzzy_sync_equals_its_plain_python_reference_over_random_inputs():
    rng = np.random.default_rng(17)
    for _ in range(5000):
        eps, eps_prev = rng.normal(0.0, 0.04, 2)          # inside and beyond the ±1 saturation
        alpha = rng.uniform(0.0, 1.0)
        g_e, g_de = rng.uniform(1.0, 60.0), rng.uniform(1.0, 600.0)
        g_u, gamma = rng.uniform(1e-4, 1e-2), rng.uniform(0.0, 1.0)
        a = fuzzy.fuzzy_sync(eps, eps_prev, alpha, g_e, g_de, g_u, gamma)
        b = fuzzy.fuzzy_sync_py(eps, eps_prev, alpha, g_e, g_de, g_u, gamma)
        assert np.allclose(a, b, rtol=1e-12, atol=1e-15), (eps, eps_prev, a, b)


def test_rule_tables_are_the_anti_diagonal_and_centrally_symmetric_ones():
    U, A = fuzzy.RULES_DU, fuzzy.RULES_ALPHA
    assert U.shape == A.shape == (7, 7)
    for i in range(7):
        for j in range(7):
            assert U[i, j] == U[j, i] and U[i, j] == pytest.approx(np.clip(i + j - 6, -3, 3) / 3)
            assert U[6 - i, 6 - j] == -U[i, j]              # odd: Δu_N(−e, −d) = −Δu_N(e, d)
            assert A[6 - i, 6 - j] == A[i, j]               # even: α*(−e, −d) = α*(e, d)
    assert A[3, 3] == 0.0 and A[0, 0] == A[6, 6] == 1.0 and A[0, 6] == A[6, 0] == 0.0
    assert 0.0 <= A.min() and A.max() <= 1.0


def test_fuzzy_output_is_odd_and_zero_at_zero():
    rng = np.random.default_rng(3)
    g = (33.3, 350.0, 6e-4, 1.0)
    for _ in range(2000):
        eps, eps_prev = rng.normal(0.0, 0.03, 2)
        alpha = rng.uniform(0.0, 1.0)
        du, a, dn, ast = fuzzy.fuzzy_sync(eps, eps_prev, alpha, *g)
        du2, a2, dn2, ast2 = fuzzy.fuzzy_sync(-eps, -eps_prev, alpha, *g)
        assert du2 == pytest.approx(-du, abs=1e-15) and dn2 == pytest.approx(-dn, abs=1e-15)
        assert a2 == pytest.approx(a, abs=1e-15) and ast2 == pytest.approx(ast, abs=1e-15)
    for alpha in (0.0, 0.4, 1.0):
        du, a, dn, ast = fuzzy.fuzzy_sync(0.0, 0.0, alpha, *g)
        assert du == 0.0 and dn == 0.0 and ast == 0.0


def test_surface_is_linear_in_its_central_region_and_saturates_outside():
    """For |e + d| ≤ 1/3 the four active singletons are unclipped and the weighted average of
    sat((i + j − 6)/3) interpolates e + d exactly (rounding only); its slopes are in [0, 1]
    everywhere, so |Δu_N| ≤ |e| + |d|; at the corners it saturates at ±1."""
    rng = np.random.default_rng(5)
    n_lin = 0
    for _ in range(5000):
        e, d = rng.uniform(-1.0, 1.0, 2)
        # (e, d) directly: g_e = g_de = 1, ε = e, ε_prev = e − d
        dn = fuzzy.fuzzy_sync(e, e - d, 1.0, 1.0, 1.0, 1.0, 0.0)[2]
        if abs(e + d) <= 1.0 / 3.0:
            n_lin += 1
            assert dn == pytest.approx(e + d, abs=1e-14)
        assert abs(dn) <= abs(e) + abs(d) + 1e-14
    assert n_lin > 500
    assert fuzzy.fuzzy_sync(1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0)[2] == pytest.approx(1.0)   # e = d = 1: sat, not 2
    # the slope is 0 where the table saturates: beyond the anti-diagonal i + j = 9
    assert fuzzy.fuzzy_sync(0.9, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0)[2] == pytest.approx(1.0)


def test_adaptation_rate_moves_alpha_towards_the_second_rule_base():
    """(F3): γ = 0 keeps α, γ = 1 gives Mudi & Pal's α* (at e = 1/3, d = 0: NS…PS row ZE → VB = 1)."""
    eps = 1.0 / 3.0 / fuzzy.G_E
    a_frozen = fuzzy.fuzzy_sync(eps, eps, 0.7, fuzzy.G_E, fuzzy.G_DE, fuzzy.G_U, 0.0)
    a_full = fuzzy.fuzzy_sync(eps, eps, 0.7, fuzzy.G_E, fuzzy.G_DE, fuzzy.G_U, 1.0)
    a_half = fuzzy.fuzzy_sync(eps, eps, 0.7, fuzzy.G_E, fuzzy.G_DE, fuzzy.G_U, 0.5)
    assert a_frozen[1] == 0.7 and a_full[3] == pytest.approx(1.0) and a_full[1] == pytest.approx(1.0)
    assert a_half[1] == pytest.approx(0.85)
    assert a_full[0] == pytest.approx(fuzzy.G_U * 1.0 / 3.0)


# ---------------------------------------------------------------- the controller tick and the loop

def test_fuzzy_core_equals_its_plain_python_reference(check_core_tick):
    fg = fuzzy.FuzzyGains(0.9, 0.215, 0.8, 13.6, 13.5, 0.963, 40.0, 300.0, 1e-3, 0.3, True)
    cs, ref_state = check_core_tick(fuzzy.fuzzy_core, fuzzy.fuzzy_step_py, fg, fuzzy.initial_state,
                                    fuzzy.FUZZY_STATE, 0.003)
    st = fuzzy.initial_state(cs)
    assert st[4] == 1.0 and st[7] == cs[CS_PREV0] and st[8] == cs[CS_PREV1]
    assert 0.0 < ref_state["alpha"] < 1.0 and ref_state["u_s"] != 0.0


def test_fuzzy_loop_with_the_thesis_law_equals_the_kernel_bit_for_bit(sim):
    from baselines.thesis import thesis_gains

    ref = references.by_name("sine60", 0.2)
    g = thesis_gains("sine60", "lin_sync")
    a = sim.run(ref, g, seed=1)
    b = compared_loop.run_fuzzy(sim, [ref], [g], [1], record=True)[0]
    assert a.metrics == b.metrics
    for k in a.signals:
        assert np.array_equal(a.signals[k], b.signals[k]), k


def test_frozen_fuzzy_pi_in_its_linear_region_equals_the_thesis_pi(sim):
    """γ = 0 (α = 1) and |e + d| ≤ 1/3 throughout: u_s,k = g_u·g_de·ε_k + Σ g_u·g_e·ε_j, the
    kernel's stage-2 PI with Dp = g_u·g_de = 0.21, Di = g_u·g_e = 0.02 (F4). Both loops compute
    the same real recursion; they differ by rounding only (the weighted average, a few ulp of Δu,
    and the kernel's re-associated PI, a few ulp of m): δ ≲ 1e-15 V a tick, accumulated by the
    integrators over n = 1500 ticks to ≲ n·δ ≈ 2e-12 V, ×1.2 µm/V at DC: ≲ 3e-12 µm. Tolerance
    1e-9 µm (300× that bound); a wrong sign, gain or order of Δε moves y by > 1e-4 µm."""
    ref = references.by_name("sine30", 0.3)
    fg = replace(fuzzy.published_gains("sine30"), g_e=1.0, g_de=10.5, g_u=0.02, gamma=0.0)
    g = Gains(fg.kp, fg.ki, fg.beta_f, fg.k_a0, fg.k_a1, fg.beta_f1, 0.21, 0.02, True, "stage2")
    a = sim.run(ref, g, seed=0).signals
    fin = []
    b = compared_loop.run_fuzzy(sim, [ref], [fg], [0], record=True, final_state=fin)[0].signals
    eps = b["y0_meas"] - b["y1_meas"]
    e, d = fg.g_e * eps, fg.g_de * np.diff(eps, prepend=0.0)
    assert np.max(np.abs(e + d)) <= 1.0 / 3.0                 # the linear region held
    assert fin[0]["alpha"] == 1.0
    for k in ("y0", "y1", "u0", "u1"):
        assert np.allclose(a[k], b[k], rtol=0.0, atol=1e-9), (k, np.max(np.abs(a[k] - b[k])))
    assert np.ptp(eps) > 1e-3                                  # the sync unit had work to do
    # and the fuzzy surface's saturation matters at the default scaling: not the same run
    c = compared_loop.run_fuzzy(sim, [ref], [replace(fg, g_e=fuzzy.G_E, g_de=fuzzy.G_DE, g_u=fuzzy.G_U)], [0],
                        record=True)[0].signals
    assert np.max(np.abs(a["y1"] - c["y1"])) > 1e-4


# ---------------------------------------------------------------- the method on the twin

def test_shih_fuzzy_is_registered_with_its_own_loop():
    b = get("shih_fuzzy")
    assert "shih_fuzzy" in BASELINES and b.runner is not None
    g = b.gains("sine60")
    assert isinstance(g, fuzzy.FuzzyGains) and (g.k_a0, g.k_a1, g.beta_f1) == (8.5, 8.3, 0.9518)
    assert g.g_u * g.g_de == pytest.approx(0.21) and g.g_u * g.g_e == pytest.approx(0.02)


def test_shih_fuzzy_is_stable_at_the_four_references_and_its_sync_unit_acts(sim):
    from baselines.evaluate import evaluate_baseline

    rep = evaluate_baseline("shih_fuzzy", seeds=(0,), duration_s=0.5)
    assert [e["reference"] for e in rep["results"]] == ["stair", "sine30", "sine60", "sine100"]
    for e in rep["results"]:
        assert not e["diverged"] and e["counts"]["amplifier_limit"] == 0, e["reference"]
        assert 0.5 < e["error_std_nm"]["b"] < 30.0, (e["reference"], e["error_std_nm"])
    off = evaluate_baseline("master_command", seeds=(0,), duration_s=0.5)
    for e, o in zip(rep["results"], off["results"]):
        assert e["sync_std_nm"] < o["sync_std_nm"], e["reference"]  # the fuzzy unit reduces y0 − y1


def test_cli_evaluate_shih_fuzzy_and_all_include_it(tmp_path, capsys):
    from piezo_env.cli import main

    out = tmp_path / "fz.json"
    assert main(["evaluate", "--baseline", "shih_fuzzy", "--seeds", "0", "--duration", "0.2", "--json", str(out)]) == 0
    assert "shih_fuzzy" in capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert rep["baseline"] == "shih_fuzzy" and len(rep["results"]) == 4
    assert rep["results"][0]["gains"]["structure"] == "shih_fuzzy"
    out_all = tmp_path / "all.json"
    assert main(["evaluate", "--baseline", "all", "--seeds", "0", "--duration", "0.2", "--json", str(out_all)]) == 0
    text = capsys.readouterr().out
    assert any(line.startswith("shih_fuzzy ") for line in text.splitlines())
    assert "shih_fuzzy" in json.loads(out_all.read_text())["methods"]


def test_parameter_space_holds_the_default_point_and_moves_the_gains():
    from baselines.spaces import PARAMETER_SPACES, ROBUST_STABILITY, baseline_with, published_point

    space = PARAMETER_SPACES["shih_fuzzy"]
    assert {"g_e", "g_de", "g_u", "gamma", "kp", "ki", "beta_f", "k_a0", "k_a1", "beta_f1"} == set(space)
    assert ROBUST_STABILITY["shih_fuzzy"].startswith("not applicable")
    for ref in ("stair", "sine30", "sine60", "sine100"):
        pt = published_point("shih_fuzzy", ref)
        assert all(space[k][0] <= v <= space[k][1] for k, v in pt.items())
        assert baseline_with("shih_fuzzy", **pt).gains(ref) == get("shih_fuzzy").gains(ref)
    b = baseline_with("shih_fuzzy", gamma=0.0, g_u=0.001)
    assert b.gains("stair").gamma == 0.0 and b.gains("stair").g_u == 0.001 and b.runner is get("shih_fuzzy").runner
    with pytest.raises(ValueError, match="outside its box"):
        baseline_with("shih_fuzzy", gamma=2.0)
