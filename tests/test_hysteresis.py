"""Tests of the Preisach hysteresis package (piezo_env/hysteresis).

References used here are independent of the code under test wherever possible:

* ``p_ref`` — the Everett function written in closed form in this file (normalised
  ``(x − y)² g(x, y)``), never through the package's coefficient machinery;
* the thesis coefficients ``C_ij`` are expanded from that closed form with the small
  polynomial algebra below, so ``thesis_to_factored`` is exercised end to end;
* the relay grid (``relay_grid_run``) integrates relays directly (eq. 3.3) and is fed with
  ``p_ref``;
* ``PreisachPy`` is a list-based python operator recomputing eq. 3.5 at every sample.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_env.hysteresis import (
    KIND_POLY,
    KIND_TABLE,
    MAXD,
    N_POLY,
    PreisachPy,
    everett,
    everett_py,
    factored_to_thesis,
    no_coeffs,
    no_table,
    preisach_output,
    preisach_reset,
    preisach_run,
    preisach_run_py,
    preisach_state,
    preisach_step,
    project_constraint,
    relax_coefficient,
    relax_step,
    relay_grid_run,
    tabulate,
    thesis_to_factored,
    validate_table,
)

# --------------------------------------------------------------------------------------
# reference Everett function (closed form), units: volts in, µm out
# --------------------------------------------------------------------------------------
U_LO, U_HI = -20.0, 120.0  # E-663 output range [V]
SPAN = U_HI - U_LO
S_UM = 12.0  # scale [µm]
G = (1.0, 0.5, -0.3, 0.2)  # g(x, y) = G0 + G1 x + G2 y + G3 x y


def p_ref(a, b):
    """Closed-form Everett function P(α, β) = S (x−y)² g(x, y), x, y normalised."""
    x = (np.asarray(a, dtype=float) - U_LO) / SPAN
    y = (np.asarray(b, dtype=float) - U_LO) / SPAN
    return S_UM * (x - y) ** 2 * (G[0] + G[1] * x + G[2] * y + G[3] * x * y)


OUT_SPAN = float(p_ref(U_HI, U_LO))  # positive saturation output [µm]


def _fd_derivatives(n=201):
    """Finite-difference bounds of |∇P|, |second derivatives| and μ on the domain."""
    hs = 1e-3 * SPAN
    g = np.linspace(U_LO, U_HI, n)
    A, B = np.meshgrid(g, g, indexing="ij")
    m = A >= B
    pa = (p_ref(A + hs, B) - p_ref(A - hs, B)) / (2 * hs)
    pb = (p_ref(A, B + hs) - p_ref(A, B - hs)) / (2 * hs)
    paa = (p_ref(A + hs, B) - 2 * p_ref(A, B) + p_ref(A - hs, B)) / hs**2
    pbb = (p_ref(A, B + hs) - 2 * p_ref(A, B) + p_ref(A, B - hs)) / hs**2
    pab = (
        p_ref(A + hs, B + hs) - p_ref(A + hs, B - hs) - p_ref(A - hs, B + hs) + p_ref(A - hs, B - hs)
    ) / (4 * hs**2)
    mu = -pab
    return dict(
        grad=max(np.abs(pa[m]).max(), np.abs(pb[m]).max()),
        paa=np.abs(paa[m]).max(),
        pbb=np.abs(pbb[m]).max(),
        pab=np.abs(pab[m]).max(),
        mu_min=mu[m].min(),
        mu_max=mu[m].max(),
    )


DER = _fd_derivatives()


# --------------------------------------------------------------------------------------
# tiny polynomial algebra: {(i, j): c} means Σ c α^i β^j
# --------------------------------------------------------------------------------------
def padd(*ps):
    out: dict = {}
    for p in ps:
        for k, v in p.items():
            out[k] = out.get(k, 0.0) + v
    return out


def pscale(p, s):
    return {k: s * v for k, v in p.items()}


def pmul(p, q):
    out: dict = {}
    for (i1, j1), c1 in p.items():
        for (i2, j2), c2 in q.items():
            k = (i1 + i2, j1 + j2)
            out[k] = out.get(k, 0.0) + c1 * c2
    return out


def peval(p, a, b):
    return sum(c * np.asarray(a, float) ** i * np.asarray(b, float) ** j for (i, j), c in p.items())


def thesis_coefficients():
    """Expand p_ref into thesis coefficients C_ij (eq. 3.6) in volts."""
    x = {(1, 0): 1.0 / SPAN, (0, 0): -U_LO / SPAN}
    y = {(0, 1): 1.0 / SPAN, (0, 0): -U_LO / SPAN}
    d = padd(x, pscale(y, -1.0))
    g = padd({(0, 0): G[0]}, pscale(x, G[1]), pscale(y, G[2]), pscale(pmul(x, y), G[3]))
    C = pscale(pmul(pmul(d, d), g), S_UM)
    assert abs(C.pop((0, 0), 0.0)) == 0.0
    return {k: v for k, v in C.items() if v != 0.0}


C_THESIS = thesis_coefficients()
Q = thesis_to_factored(C_THESIS)
T0 = no_table()


def run_poly(u, maxd=MAXD):
    return preisach_run(np.asarray(u, dtype=np.float64), KIND_POLY, Q, T0, U_LO, U_HI, 1.0, maxd)


def ramp(a, b, n=50):
    """Monotone ramp from a (excluded) to b (included)."""
    return np.linspace(a, b, n + 1)[1:]


def path(*points, n=40):
    """Piecewise-linear input through the given points, starting at U_LO."""
    segs = []
    prev = U_LO
    for p in points:
        segs.append(ramp(prev, p, n))
        prev = p
    return np.concatenate(segs)


# --------------------------------------------------------------------------------------
# preconditions of the reference (so the bounds below are valid)
# --------------------------------------------------------------------------------------
def test_reference_density_is_positive():
    assert DER["mu_min"] > 0.0
    assert OUT_SPAN == pytest.approx(S_UM * (G[0] + G[1]))


# --------------------------------------------------------------------------------------
# Everett functions and coefficient conversions
# --------------------------------------------------------------------------------------
def test_poly_everett_equals_closed_form():
    rng = np.random.default_rng(1)
    a = rng.uniform(U_LO, U_HI, 500)
    b = U_LO + (a - U_LO) * rng.uniform(0, 1, 500)
    ref = p_ref(a, b)
    got = np.array([everett(KIND_POLY, Q, T0, U_LO, 1.0, x, y) for x, y in zip(a, b)])
    got_py = np.array([everett_py(KIND_POLY, Q, T0, U_LO, 1.0, x, y) for x, y in zip(a, b)])
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12 * OUT_SPAN)
    np.testing.assert_allclose(got_py, ref, rtol=0, atol=1e-12 * OUT_SPAN)
    # the thesis form evaluated term by term is the same polynomial
    np.testing.assert_allclose(peval(C_THESIS, a, b), ref, rtol=0, atol=1e-12 * OUT_SPAN)
    # P(α, α) = 0 exactly (built into the factored form)
    assert all(everett(KIND_POLY, Q, T0, U_LO, 1.0, x, x) == 0.0 for x in a)


def test_thesis_factored_round_trip():
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.normal(size=N_POLY) * 10.0 ** rng.uniform(-3, 3)
        C = factored_to_thesis(q)
        assert len(C) == 14
        for n in range(1, 5):
            terms = [C[(i, n - i)] for i in range(n + 1)]
            assert abs(sum(terms)) <= 1e-12 * sum(abs(t) for t in terms) + 1e-300
        np.testing.assert_allclose(thesis_to_factored(C), q, rtol=1e-12, atol=1e-12 * np.abs(q).max())
        # and as polynomials: Σ C α^i β^j == (α−β) Σ q α^i β^j
        a, b = rng.uniform(-2, 2, 2)
        assert peval(C, a, b) == pytest.approx(everett_py(KIND_POLY, q, T0, 0.0, 1.0, a, b), rel=1e-10, abs=1e-12)
    # thesis -> factored -> thesis, for C from the closed form
    back = factored_to_thesis(Q)
    for k, v in back.items():
        assert v == pytest.approx(C_THESIS.get(k, 0.0), rel=1e-12, abs=1e-15 * OUT_SPAN)


def test_thesis_rejects_jump_naming_the_degree():
    bad = dict(C_THESIS)
    bad[(2, 1)] = bad.get((2, 1), 0.0) + 1e-3 * abs(bad[(2, 1)])
    with pytest.raises(ValueError, match="degree 3"):
        thesis_to_factored(bad)
    bad = dict(C_THESIS)
    bad[(1, 0)] = bad.get((1, 0), 0.0) + 0.5
    with pytest.raises(ValueError, match="degree 1"):
        thesis_to_factored(bad)
    # a violation below the relative tolerance (1e-9) is accepted
    ok = dict(C_THESIS)
    ok[(2, 2)] = ok[(2, 2)] * (1 + 1e-13)
    thesis_to_factored(ok)
    for key in [(0, 0), (5, 0), (-1, 2), (1.0, 1)]:
        with pytest.raises(ValueError):
            thesis_to_factored({**C_THESIS, key: 1.0})
    with pytest.raises(ValueError):
        thesis_to_factored({**C_THESIS, (1, 1): float("nan")})


def test_project_constraint_is_least_change_projection():
    rng = np.random.default_rng(3)
    keys = [(i, n - i) for n in range(1, 5) for i in range(n + 1)]
    C = {k: float(v) for k, v in zip(keys, rng.normal(size=len(keys)))}
    Pc = project_constraint(C)
    q = thesis_to_factored(Pc)  # accepted: constraint satisfied
    assert q.shape == (N_POLY,)
    for n in range(1, 5):
        deg = [(i, n - i) for i in range(n + 1)]
        assert abs(sum(Pc[k] for k in deg)) < 1e-12
        # the change is along the constraint normal (all-ones within a degree) ...
        diffs = [C[k] - Pc[k] for k in deg]
        assert np.ptp(diffs) < 1e-12
    # ... hence no feasible point is closer
    dist = math.sqrt(sum((C[k] - Pc[k]) ** 2 for k in keys))
    for _ in range(50):
        D = factored_to_thesis(rng.normal(size=N_POLY))
        assert math.sqrt(sum((C[k] - D[k]) ** 2 for k in keys)) >= dist - 1e-12
    # a feasible C is left unchanged
    for k, v in project_constraint(C_THESIS).items():
        assert v == pytest.approx(C_THESIS.get(k, 0.0), rel=1e-12, abs=1e-15)


def test_tabulate_nodes_and_table_everett_error_shrinks():
    rng = np.random.default_rng(4)
    a = rng.uniform(U_LO, U_HI, 400)
    b = U_LO + (a - U_LO) * rng.uniform(0, 1, 400)
    ref = p_ref(a, b)
    # per-evaluation bound: bilinear (h²/8)(Paa+Pbb), linear on the diagonal half cells
    # (R²/2)‖H‖ with R = h/√2; both ≤ h²/4 (Paa + Pbb + 2 Pab)
    hess = DER["paa"] + DER["pbb"] + 2 * DER["pab"]
    errs = []
    for n in (9, 33, 129):
        table, h = tabulate(KIND_POLY, Q, U_LO, U_HI, n)
        grid = U_LO + h * np.arange(n)
        i, j = np.tril_indices(n, -1)
        np.testing.assert_allclose(table[i, j], p_ref(grid[i], grid[j]), rtol=0, atol=1e-12 * OUT_SPAN)
        assert np.all(np.diag(table) == 0.0)
        validate_table(table)
        got = np.array([everett(KIND_TABLE, no_coeffs(), table, U_LO, h, x, y) for x, y in zip(a, b)])
        got_py = np.array([everett_py(KIND_TABLE, no_coeffs(), table, U_LO, h, x, y) for x, y in zip(a, b)])
        np.testing.assert_allclose(got, got_py, rtol=0, atol=1e-12 * OUT_SPAN)
        err = np.abs(got - ref).max()
        assert err <= 1.05 * h**2 / 4 * hess
        assert all(everett(KIND_TABLE, no_coeffs(), table, U_LO, h, x, x) == 0.0 for x in a)
        errs.append(err)
    assert errs[2] < errs[1] < errs[0]
    # clamping to the grid edge
    table, h = tabulate(KIND_POLY, Q, U_LO, U_HI, 33)
    assert everett(KIND_TABLE, no_coeffs(), table, U_LO, h, U_HI + 50, U_LO - 50) == pytest.approx(
        OUT_SPAN, rel=1e-12
    )
    assert math.isnan(everett(KIND_TABLE, no_coeffs(), table, U_LO, h, math.nan, 0.0))


def test_validate_table_rejects_bad_tables():
    table, _ = tabulate(KIND_POLY, Q, U_LO, U_HI, 9)
    bad = table.copy()
    bad[3, 3] = 1e-9
    with pytest.raises(ValueError, match="diagonal"):
        validate_table(bad)
    with pytest.raises(ValueError):
        validate_table(np.zeros((3, 4)))
    with pytest.raises(ValueError):
        tabulate(KIND_TABLE, Q, U_LO, U_HI, 9)
    with pytest.raises(ValueError):
        tabulate(KIND_POLY, Q, U_HI, U_LO, 9)


# --------------------------------------------------------------------------------------
# Preisach properties
# --------------------------------------------------------------------------------------
def test_initial_curve_and_saturation():
    u = path(U_HI, n=200)
    np.testing.assert_allclose(run_poly(u), p_ref(u, U_LO), rtol=0, atol=1e-12 * OUT_SPAN)
    # back down to u_lo: every relay switched down again -> exactly the reset state
    u2 = np.concatenate([path(60.0, 10.0, 90.0, 30.0), [U_LO - 5.0], path(50.0)])
    out = run_poly(u2)
    k = len(path(60.0, 10.0, 90.0, 30.0))
    assert out[k] == 0.0
    np.testing.assert_allclose(out[k + 1 :], run_poly(path(50.0)), rtol=0, atol=1e-12 * OUT_SPAN)


def test_wipe_out_property():
    rng = np.random.default_rng(5)
    for _ in range(10):
        # history of shrinking loops: M1 > M2 > M3 > m3 > m2 > m1 > U_LO
        M = np.sort(rng.uniform(10, 110, 3))[::-1]
        m = np.sort(rng.uniform(-15, M[-1] - 5, 3))
        hist = path(M[0], m[0], M[1], m[1], M[2], m[2])
        # exceeding every stored maximum: the state equals that of the monotone path
        # to the new maximum, so any continuation gives the same outputs
        top = rng.uniform(M[0] + 1, U_HI)
        c1 = rng.uniform(U_LO, top)
        tail = np.concatenate([ramp(top, c1), ramp(c1, rng.uniform(c1, U_HI))])
        a = np.concatenate([hist, ramp(m[2], top), tail])
        b = np.concatenate([ramp(U_LO, top), tail])
        oa, ob = run_poly(a), run_poly(b)
        np.testing.assert_allclose(oa[-len(tail) :], ob[-len(tail) :], rtol=0, atol=1e-12)
        # ... and the output at the new maximum is the closed-form initial curve
        assert oa[len(hist) + 49] == pytest.approx(float(p_ref(top, U_LO)), abs=1e-12 * OUT_SPAN)
        # exceeding only M3 (M3 < u < M2): just the innermost loop (M3, m3) is wiped
        u_mid = 0.5 * (M[2] + M[1])
        tail2 = np.concatenate([ramp(u_mid, rng.uniform(m[1], u_mid)), ramp(m[1], u_mid - 1)])
        a = np.concatenate([hist, ramp(m[2], u_mid), tail2])
        b = np.concatenate([path(M[0], m[0], M[1], m[1]), ramp(m[1], u_mid), tail2])
        np.testing.assert_allclose(
            run_poly(a)[-len(tail2) :], run_poly(b)[-len(tail2) :], rtol=0, atol=1e-12
        )
        # going below every stored minimum m1..m3 (still above U_LO): only M1 remains
        low = rng.uniform(U_LO + 1, m[0] - 0.1)
        a = np.concatenate([hist, ramp(m[2], M[2] - 1.0), ramp(M[2] - 1.0, low)])
        expected = float(p_ref(M[0], U_LO) - p_ref(M[0], low))
        assert run_poly(a)[-1] == pytest.approx(expected, abs=1e-12 * OUT_SPAN)


def test_return_point_memory():
    """Closing a minor loop returns exactly to the output of the reversal point."""
    rng = np.random.default_rng(6)
    for _ in range(20):
        pts = rng.uniform(U_LO, U_HI, 8)
        base = path(*pts, n=10)
        r = base[-1]
        # a reversal that stays inside the last branch (does not wipe its start)
        exc = r + rng.uniform(0.05, 0.95) * (pts[-2] - r)
        u = np.concatenate([base, [exc, r]])
        out = run_poly(u)
        assert abs(out[-1] - out[len(base) - 1]) <= 1e-12


def test_congruency_of_minor_loops():
    u1, u2 = 30.0, 70.0  # loop extremes [V]
    loop = np.concatenate([ramp(u2, u1, 60), ramp(u1, u2, 60)] * 3)
    histories = [
        path(110.0, u1 - 25),  # big outer loop
        path(85.0, -10.0, 80.0, u1 - 5),  # nested history
        path(U_HI, 0.0, 100.0, 5.0, 90.0, 20.0),  # deeper history
    ]
    incs = []
    levels = []
    for hist in histories:
        u = np.concatenate([hist, ramp(hist[-1], u2, 60), loop])
        out = run_poly(u)[len(hist) + 60 - 1 :]  # from the first arrival at u2
        seg = out[-121:]  # last cycle: u2 -> u1 -> u2
        levels.append(seg[0])
        desc = seg[:61] - seg[0]
        asc = seg[60:] - seg[60]
        incs.append((desc, asc))
        # independent closed form of the branch increments
        ud = np.concatenate([[u2], ramp(u2, u1, 60)])
        ua = np.concatenate([[u1], ramp(u1, u2, 60)])
        np.testing.assert_allclose(desc, -p_ref(u2, ud), rtol=0, atol=1e-12 * OUT_SPAN)
        np.testing.assert_allclose(asc, p_ref(ua, u1), rtol=0, atol=1e-12 * OUT_SPAN)
    for desc, asc in incs[1:]:
        np.testing.assert_allclose(desc, incs[0][0], rtol=0, atol=1e-12 * OUT_SPAN)
        np.testing.assert_allclose(asc, incs[0][1], rtol=0, atol=1e-12 * OUT_SPAN)
    # the loops sit at clearly different output levels (so the test is not trivial)
    assert np.ptp(levels) > 0.01 * OUT_SPAN


@pytest.mark.parametrize("kind", [KIND_POLY, KIND_TABLE])
def test_continuity_at_reversals_and_wipe_out(kind):
    table, h = tabulate(KIND_POLY, Q, U_LO, U_HI, 65) if kind == KIND_TABLE else (T0, 1.0)
    coeffs = Q if kind == KIND_POLY else no_coeffs()
    if kind == KIND_POLY:
        lip = DER["grad"]
    else:  # Lipschitz constant of the piecewise (bi)linear interpolant
        full = np.tril(table)
        lip = max(np.abs(np.diff(full, axis=0)).max(), np.abs(np.diff(full, axis=1)).max()) / h
    rng = np.random.default_rng(7)
    pts = rng.uniform(U_LO + 1, U_HI - 1, 40)
    for eps_rel in (1e-3, 1e-6, 1e-9):
        eps = eps_rel * SPAN
        u = []
        idx = []
        prev = U_LO
        for p in pts:
            u.extend(ramp(prev, p, 20))
            step_back = -eps if p > prev else eps
            idx.append(len(u) - 1)
            u.append(p + step_back)  # first sample after the reversal
            prev = p + step_back
        u = np.array(u)
        out = preisach_run(u, kind, coeffs, table, U_LO, U_HI, h)
        jumps = np.array([abs(out[k + 1] - out[k]) for k in idx])
        assert jumps.max() <= 1.01 * lip * eps + 1e-13
    # no jump at a wipe-out either: cross a stored maximum in tiny steps
    hist = path(100.0, 10.0, 80.0, 40.0)
    M = 80.0
    for eps_rel in (1e-4, 1e-8):
        eps = eps_rel * SPAN
        u = np.concatenate([hist, ramp(40.0, M - eps, 30), [M + eps]])
        out = preisach_run(u, kind, coeffs, table, U_LO, U_HI, h)
        assert abs(out[-1] - out[-2]) <= 2.02 * lip * eps + 1e-13


def test_input_outside_relay_plane_acts_like_the_edge():
    u = np.concatenate([path(100.0, 0.0), [U_HI + 30.0], ramp(U_HI, 50.0), [U_LO - 40.0], ramp(U_LO, 60.0)])
    v = np.clip(u, U_LO, U_HI)
    np.testing.assert_array_equal(run_poly(u), run_poly(v))
    assert run_poly(np.array([U_HI + 1.0]))[0] == pytest.approx(OUT_SPAN, rel=1e-12)


def test_nan_input_keeps_state_and_returns_nan():
    rng = np.random.default_rng(8)
    u = rng.uniform(U_LO, U_HI, 200)
    u_nan = np.insert(u, [10, 50, 51, 120], np.nan)
    out = run_poly(u)
    out_nan = run_poly(u_nan)
    assert np.isnan(out_nan).sum() == 4
    np.testing.assert_array_equal(out_nan[~np.isnan(u_nan)], out)
    out_py = preisach_run_py(u_nan, KIND_POLY, Q, T0, U_LO, U_HI, 1.0)
    np.testing.assert_array_equal(np.isnan(out_py), np.isnan(u_nan))


# --------------------------------------------------------------------------------------
# independent references
# --------------------------------------------------------------------------------------
def test_relay_grid_converges_to_stack_operator():
    rng = np.random.default_rng(9)
    t = np.linspace(0.0, 1.0, 300)
    u = 50.0 + 65.0 * np.sin(2 * np.pi * 3 * t) * np.exp(-1.5 * t) + 8.0 * np.sin(2 * np.pi * 23 * t)
    u += rng.normal(0, 1.0, t.size)
    ref = run_poly(u)
    # depth of the memory along the run (number of staircase corners)
    stack, prefix, meta = preisach_state(U_LO)
    depth = 0
    for x in u:
        preisach_step(stack, prefix, meta, x, KIND_POLY, Q, T0, U_LO, U_HI, 1.0)
        depth = max(depth, int(meta[0]))
    errs = {}
    for n in (100, 400):
        g = relay_grid_run(u, p_ref, U_LO, U_HI, n)
        errs[n] = np.abs(g - ref).max()
        # only cells cut by the staircase (≤ 2n + 4(depth+1)) can hold a wrong relay,
        # each carrying at most μ_max h² of weight
        hcell = SPAN / n
        assert errs[n] <= (2 * n + 4 * (depth + 1)) * 1.05 * DER["mu_max"] * hcell**2
    assert errs[400] < errs[100]
    assert errs[400] < 0.01 * OUT_SPAN  # stated bound: 1 % of the output span at N = 400


@pytest.mark.parametrize("kind", [KIND_POLY, KIND_TABLE])
def test_njit_equals_python_reference(kind):
    table, h = tabulate(KIND_POLY, Q, U_LO, U_HI, 41) if kind == KIND_TABLE else (T0, 1.0)
    coeffs = Q if kind == KIND_POLY else no_coeffs()
    rng = np.random.default_rng(10)
    walk = np.cumsum(rng.normal(0, 4.0, 3000)) + 50.0  # leaves the range sometimes
    jumps = rng.uniform(U_LO - 10, U_HI + 10, 1000)
    for u in (walk, jumps, np.concatenate([walk[:500], jumps[:300], walk[500:900]])):
        a = preisach_run(u, kind, coeffs, table, U_LO, U_HI, h)
        b = preisach_run_py(u, kind, coeffs, table, U_LO, U_HI, h)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)
        # the per-sample API gives the same as the whole-run kernel
        stack, prefix, meta = preisach_state(U_LO)
        c = np.array([preisach_step(stack, prefix, meta, x, kind, coeffs, table, U_LO, U_HI, h) for x in u])
        np.testing.assert_array_equal(a, c)
        assert preisach_output(stack, prefix, meta, kind, coeffs, table, U_LO, h) == c[-1]


def test_batch_rows_are_independent_operators():
    rng = np.random.default_rng(11)
    n_inst, n = 4, 400
    U = rng.uniform(U_LO, U_HI, (n_inst, n))
    stack, prefix, meta = preisach_state(U_LO, batch=n_inst)
    out = np.empty((n_inst, n))
    for k in range(n):
        for i in range(n_inst):
            out[i, k] = preisach_step(stack[i], prefix[i], meta[i], U[i, k], KIND_POLY, Q, T0, U_LO, U_HI, 1.0)
    for i in range(n_inst):
        np.testing.assert_array_equal(out[i], run_poly(U[i]))
    preisach_reset(stack[2], prefix[2], meta[2], U_LO)
    assert preisach_output(stack[2], prefix[2], meta[2], KIND_POLY, Q, T0, U_LO, 1.0) == 0.0


# --------------------------------------------------------------------------------------
# bounded memory
# --------------------------------------------------------------------------------------
def _overflow_bound(exact: PreisachPy, maxd: int) -> float:
    """Documented bound: Everett value of the innermost loop at the overflow depth.

    The truncated operator can differ from the exact one only on relays inside the
    triangle spanned by the exact turning points at indices maxd−3 and maxd−2.
    """
    e = exact.ext
    if len(e) < maxd - 1:
        return 0.0
    a, b = e[maxd - 3], e[maxd - 2]
    return float(p_ref(max(a, b), min(a, b)))


@pytest.mark.parametrize("maxd", [3, 4, 5, 8])
def test_stack_overflow_is_bounded_on_noise(maxd):
    rng = np.random.default_rng(12 + maxd)
    u = np.clip(50 + 30 * rng.standard_normal(3000), U_LO - 5, U_HI + 5)
    out = run_poly(u, maxd=maxd)
    assert np.all(np.isfinite(out))
    # same merge policy in the python reference
    np.testing.assert_allclose(out, preisach_run_py(u, KIND_POLY, Q, T0, U_LO, U_HI, 1.0, maxd=maxd), rtol=0, atol=1e-12)
    exact = PreisachPy(KIND_POLY, Q, T0, U_LO, U_HI, 1.0, maxd=None)
    stack, prefix, meta = preisach_state(U_LO, maxd=maxd)
    errs = []
    for k, x in enumerate(u):
        ex = exact.step(x)
        got = preisach_step(stack, prefix, meta, x, KIND_POLY, Q, T0, U_LO, U_HI, 1.0)
        assert 1 <= meta[0] <= maxd - 1
        err = abs(got - ex)
        assert err <= _overflow_bound(exact, maxd) + 1e-12, k
        errs.append(err)
    assert max(errs) > 1e-6  # truncation did happen (non-trivial test)


def test_many_nested_reversals_overflow_default_depth():
    # converging oscillation: every reversal is a new dominant extremum (no wipe-out)
    k = np.arange(400)
    u = 50.0 + 69.0 * (-0.97) ** k
    exact = PreisachPy(KIND_POLY, Q, T0, U_LO, U_HI, 1.0, maxd=None)
    ex = np.array([exact.step(x) for x in u])
    assert len(exact.ext) > MAXD  # the exact memory is deeper than the stack
    out = run_poly(u)
    assert np.all(np.isfinite(out))
    exact2 = PreisachPy(KIND_POLY, Q, T0, U_LO, U_HI, 1.0, maxd=None)
    bounds = []
    for x, o, e in zip(u, out, ex):
        exact2.step(x)
        bounds.append(_overflow_bound(exact2, MAXD))
        assert abs(o - e) <= bounds[-1] + 1e-12
    assert np.abs(out - ex).max() > 0.0  # truncation did happen
    # the loop at depth MAXD is small, so the documented bound is a small error here
    assert max(bounds) < 1e-3 * OUT_SPAN


# --------------------------------------------------------------------------------------
# rate-dependence helper and input validation
# --------------------------------------------------------------------------------------
def test_relaxation_matches_first_order_solution():
    tau, ts = 2e-3, 2e-4  # [s]
    a = relax_coefficient(tau, ts)
    assert a == pytest.approx(1 - math.exp(-ts / tau), rel=1e-14)
    x = 0.0
    for k in range(1, 50):
        x = relax_step(x, 1.0, a)
        assert x == pytest.approx(1 - math.exp(-k * ts / tau), rel=1e-12)
    assert relax_coefficient(0.0, ts) == 1.0
    assert relax_step(3.0, 7.0, 1.0) == 7.0
    assert relax_coefficient(tau, 0.0) == 0.0
    for bad in [(-1e-3, ts), (tau, -1.0), (math.inf, ts), (tau, math.nan), ("1", ts), (True, ts)]:
        with pytest.raises(ValueError):
            relax_coefficient(*bad)


def test_state_helper_validation():
    with pytest.raises(ValueError):
        preisach_state(U_LO, maxd=2)
    with pytest.raises(ValueError):
        preisach_state(U_LO, batch=0)
    with pytest.raises(ValueError):
        preisach_state(math.nan)
    stack, prefix, meta = preisach_state(U_LO, maxd=16, batch=3)
    assert stack.shape == (3, 16) and prefix.shape == (3, 16) and meta.shape == (3, 2)
    assert np.all(meta[:, 0] == 1) and np.all(meta[:, 1] == 1)
