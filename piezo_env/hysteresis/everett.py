"""Everett (triangle) functions of the Preisach model.

The Everett function ``P(α, β)`` (thesis eq. 3.5) is the Preisach-weight integral over
the triangle ``T(α, β) = {(a, b) : β ≤ b ≤ a ≤ α}`` of the relay plane::

    P(α, β) = ∫∫_{T(α, β)} μ(a, b) da db,         α ≥ β,
    μ(α, β) = −∂²P / ∂α ∂β                         (Preisach density, eq. 3.3)

``α`` is the up-switching and ``β`` the down-switching threshold of a relay
``γ_αβ``; both are in input units (volts at the piezo, for this project), ``P`` is in
output units (e.g. µm).  Because the triangle ``T(α, α)`` is degenerate,
``P(α, α) = 0``; this is what makes the operator output continuous at every input
reversal, so both representations below enforce it *by construction*.

Two representations share one numba entry point :func:`everett`:

``KIND_POLY`` (thesis eq. 3.6 / 5.1)
    The thesis fits the 4th-order polynomial ``F(α, β) = Σ_{1≤i+j≤4} C_ij α^i β^j``
    subject to ``F(α, α) = 0``.  Every such polynomial is divisible by ``(α − β)``, so
    it is stored in factored form::

        P(α, β) = (α − β) · Σ_{i+j≤3} q_ij α^i β^j

    with ``coeffs = [q00, q10, q01, q20, q11, q02, q30, q21, q12, q03]`` (float64[10]).
    Units of ``q_ij``: [output] / [input]^(i+j+1).  Conversions to and from the thesis
    ``C_ij`` form: :func:`thesis_to_factored`, :func:`factored_to_thesis`,
    :func:`project_constraint`.

``KIND_TABLE``
    ``table`` is float64[n, n] with ``table[i, j] = P(u_lo + i·h, u_lo + j·h)`` for
    ``i ≥ j``; the diagonal must be zero and the upper triangle is never used.  Cells
    strictly below the diagonal are interpolated bilinearly; the half cells on the
    diagonal are interpolated linearly on the triangle
    ``(i, i), (i+1, i), (i+1, i+1)``, which keeps ``P(α, α) = 0`` exact (this equals
    bilinear interpolation with the antisymmetric extension ``P(β, α) = −P(α, β)``).
    Arguments outside the grid are clamped to the grid edge.  Build tables with
    :func:`tabulate`, check hand-made ones with :func:`validate_table`.

The numba functions take plain arrays and scalars only, so they can be called from any
other ``@njit`` kernel.  When ``kind`` is POLY, ``table`` may be a dummy (1, 1) array
(:func:`no_table`); when it is TABLE, ``coeffs`` may be a dummy length-10 array
(:func:`no_coeffs`).
"""

from __future__ import annotations

import math
from numbers import Real

import numba
import numpy as np

__all__ = [
    "KIND_POLY",
    "KIND_TABLE",
    "N_POLY",
    "POLY_EXPONENTS",
    "THESIS_EXPONENTS",
    "everett",
    "everett_poly",
    "everett_poly_run",
    "everett_run",
    "everett_table",
    "everett_py",
    "thesis_to_factored",
    "factored_to_thesis",
    "project_constraint",
    "thesis_eval",
    "tabulate",
    "validate_table",
    "no_table",
    "no_coeffs",
]

KIND_POLY = 0
"""Everett function given by the factored 4th-order polynomial (eq. 3.6/5.1)."""
KIND_TABLE = 1
"""Everett function given by a lower-triangular table on a uniform grid."""
N_POLY = 10
"""Number of factored polynomial coefficients ``q_ij``, ``i + j ≤ 3``."""

POLY_EXPONENTS: tuple[tuple[int, int], ...] = (
    (0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3),
)
"""``(i, j)`` of ``q_ij`` in storage order of ``coeffs``."""

THESIS_EXPONENTS: tuple[tuple[int, int], ...] = tuple(
    (n - j, j) for n in range(1, 5) for j in range(n + 1)
)
"""The 14 exponent pairs ``(i, j)``, ``1 ≤ i + j ≤ 4``, of the thesis form (eq. 3.6)."""

_REL_TOL = 1e-9


# --------------------------------------------------------------------------------------
# numba kernels
#
# Performance notes (they matter: a 3-10x difference in callers' loops):
# * Kernels are compiled with ``inline="always"`` (numba-IR inlining into the caller),
#   so a caller's hot loop contains no calls that take arrays.  Calls with array
#   arguments that LLVM does not inline keep an atomic NRT incref/decref pair per call.
# * Array arguments are used on every path up to the single exit (see the keep-alive
#   line in :func:`everett`), so numba's refcount pruning removes all incref/decref.
# * No operation can raise (``np.divide`` instead of ``/``), so there are no exception
#   exits; an exit without the matching decref also defeats the refcount pruning.
# --------------------------------------------------------------------------------------
@numba.njit(cache=True, inline="always")
def everett_poly(coeffs, alpha, beta):
    """Factored polynomial Everett function (eq. 3.6/5.1), ``α ≥ β``.

    ``P = (α − β) · Σ_{i+j≤3} q_ij α^i β^j``, coefficient order as ``POLY_EXPONENTS``.

    Parameters
    ----------
    coeffs : float64[10]
        ``q00, q10, q01, q20, q11, q02, q30, q21, q12, q03``.
    alpha, beta : float
        Up- and down-switching thresholds [input units].

    Returns
    -------
    float
        ``P(α, β)`` [output units]; exactly 0 for ``α = β``.
    """
    a = alpha
    b = beta
    s = (
        coeffs[0]
        + a * (coeffs[1] + a * (coeffs[3] + a * coeffs[6]))
        + b * (coeffs[2] + b * (coeffs[5] + b * coeffs[9]))
        + a * b * (coeffs[4] + a * coeffs[7] + b * coeffs[8])
    )
    return (a - b) * s


@numba.njit(cache=True, inline="always")
def everett_poly_run(coeffs, u, other, ascending):
    """Signed Everett term of the running input ``u`` against the last turning point.

    ``ascending``: ``+P(u, other)``; else ``−P(other, u)``.  Both equal
    ``(u − other) · S`` with ``S`` of :func:`everett_poly` written as a cubic in ``u``
    (Horner form, the coefficients from ``other``), so that in a caller's dependency
    chain through ``u`` only 3 multiply-adds and the final product follow ``u``.  Same
    polynomial as :func:`everett_poly`; the rounding differs in the last bits.
    """
    o = other
    if ascending:
        c0 = coeffs[0] + o * (coeffs[2] + o * (coeffs[5] + o * coeffs[9]))
        c1 = coeffs[1] + o * (coeffs[4] + o * coeffs[8])
        c2 = coeffs[3] + o * coeffs[7]
        c3 = coeffs[6]
    else:
        c0 = coeffs[0] + o * (coeffs[1] + o * (coeffs[3] + o * coeffs[6]))
        c1 = coeffs[2] + o * (coeffs[4] + o * coeffs[7])
        c2 = coeffs[5] + o * coeffs[8]
        c3 = coeffs[9]
    return (u - o) * ((c0 + u * c1) + (u * u) * (c2 + u * c3))


@numba.njit(cache=True, inline="always")
def everett_table(table, u_lo, h, alpha, beta):
    """Tabulated Everett function, interpolated in the lower triangle.

    Parameters
    ----------
    table : float64[n, n]
        ``table[i, j] = P(u_lo + i·h, u_lo + j·h)`` for ``i ≥ j``, zero diagonal,
        upper triangle unused, ``n ≥ 2`` (smaller tables return NaN).
    u_lo : float
        Input value of grid index 0 [input units].
    h : float
        Grid step, > 0 [input units].  (Any other value gives a meaningless but
        in-bounds result; nothing raises.)
    alpha, beta : float
        Thresholds [input units].  Clamped to the grid ``[u_lo, u_lo + (n−1)·h]``;
        ``β`` is additionally clamped to ``≤ α`` (the function is only defined for
        ``α ≥ β``).  NaN → NaN.

    Returns
    -------
    float
        Interpolated ``P(α, β)`` [output units]: bilinear in cells below the diagonal,
        linear on the half cells of the diagonal, so ``P(α, α) = 0`` exactly.
    """
    n = table.shape[0]
    # np.divide has numpy semantics (no ZeroDivisionError path, see performance notes)
    inv_h = np.divide(1.0, h)
    top = n - 1.0
    x = (alpha - u_lo) * inv_h
    y = (beta - u_lo) * inv_h
    # clamp to the grid; ``not (x >= 0)`` also maps NaN to 0 so indices stay in bounds
    if x > top:
        x = top
    if not (x >= 0.0):
        x = 0.0
    if y > x:
        y = x
    if not (y >= 0.0):
        y = 0.0
    i = int(x)
    if i > n - 2:
        i = n - 2
    j = int(y)
    if j > n - 2:
        j = n - 2
    fx = x - i
    fy = y - j
    # read the four corners unconditionally (all in bounds; for a diagonal cell p01 is
    # an unused upper-triangle entry), so that only scalars depend on the branch
    p00 = table[i, j]
    p10 = table[i + 1, j]
    p01 = table[i, j + 1]
    p11 = table[i + 1, j + 1]
    if i == j:
        # half cell on the diagonal: linear on (i,i)=0, (i+1,i), (i+1,i+1)=0
        r = p10 * (fx - fy)
    else:
        r = (p00 * (1.0 - fx) + p10 * fx) * (1.0 - fy) + (p01 * (1.0 - fx) + p11 * fx) * fy
    if n < 2 or alpha != alpha or beta != beta:
        r = np.nan
    return r


@numba.njit(cache=True, inline="always")
def everett(kind, coeffs, table, u_lo, h, alpha, beta):
    """Everett function ``P(α, β)`` for ``α ≥ β`` (eq. 3.5), either representation.

    Parameters
    ----------
    kind : int
        ``KIND_POLY`` (0) or ``KIND_TABLE`` (1).  Any other value is treated as TABLE
        (no exceptions inside numba kernels).
    coeffs : float64[10]
        Factored polynomial coefficients (used for POLY; dummy otherwise).
    table : float64[n, n]
        Lower-triangular table (used for TABLE; dummy (1, 1) otherwise).
    u_lo, h : float
        Table grid origin and step [input units] (TABLE only).
    alpha, beta : float
        Up/down thresholds [input units], ``α ≥ β``.

    Returns
    -------
    float
        ``P(α, β)`` [output units]; ``P(α, α) = 0`` exactly for both kinds.
    """
    if kind == 0:
        r = everett_poly(coeffs, alpha, beta)
    else:
        r = everett_table(table, u_lo, h, alpha, beta)
    # Keep-alive: reference both arrays after the branch (the condition is always
    # false).  Without it numba releases the array a branch does not use at the top of
    # that branch, and the unpaired incref/decref survive in every caller's hot loop.
    if coeffs.shape[0] + table.shape[0] < 0:
        r = np.nan
    return r


@numba.njit(cache=True, inline="always")
def everett_run(kind, coeffs, table, u_lo, h, u, other, ascending):
    """Signed Everett term of a running input: ``+P(u, other)`` ascending, ``−P(other, u)``
    descending (POLY: :func:`everett_poly_run`; TABLE: ``±`` :func:`everett_table`)."""
    if kind == 0:
        r = everett_poly_run(coeffs, u, other, ascending)
    elif ascending:
        r = everett_table(table, u_lo, h, u, other)
    else:
        r = -everett_table(table, u_lo, h, other, u)
    if coeffs.shape[0] + table.shape[0] < 0:  # keep-alive, see :func:`everett`
        r = np.nan
    return r


# --------------------------------------------------------------------------------------
# plain-python reference
# --------------------------------------------------------------------------------------
def everett_py(kind, coeffs, table, u_lo, h, alpha, beta) -> float:
    """Plain-python Everett function, an independent implementation for tests.

    Same arguments and semantics as :func:`everett`.  The polynomial is summed monomial
    by monomial; the table uses bilinear interpolation with the antisymmetric extension
    ``P(j, i) = −P(i, j)`` instead of the special-cased diagonal triangle of the numba
    version (both are mathematically identical).
    """
    alpha = float(alpha)
    beta = float(beta)
    if kind != KIND_POLY and (math.isnan(alpha) or math.isnan(beta) or table.shape[0] < 2):
        return math.nan
    if kind == KIND_POLY:
        s = 0.0
        for q, (i, j) in zip(coeffs, POLY_EXPONENTS):
            s += float(q) * alpha**i * beta**j
        return (alpha - beta) * s
    n = table.shape[0]

    def node(i: int, j: int) -> float:
        if i == j:
            return 0.0
        if i > j:
            return float(table[i, j])
        return -float(table[j, i])

    with np.errstate(divide="ignore", invalid="ignore"):
        inv_h = np.divide(1.0, h)
    x = min(max((alpha - u_lo) * inv_h, 0.0), n - 1.0)
    y = min(max((beta - u_lo) * inv_h, 0.0), n - 1.0)
    y = min(y, x)
    i = min(int(math.floor(x)), n - 2)
    j = min(int(math.floor(y)), n - 2)
    fx, fy = x - i, y - j
    return (
        node(i, j) * (1 - fx) * (1 - fy)
        + node(i + 1, j) * fx * (1 - fy)
        + node(i, j + 1) * (1 - fx) * fy
        + node(i + 1, j + 1) * fx * fy
    )


# --------------------------------------------------------------------------------------
# thesis form  <->  factored form
# --------------------------------------------------------------------------------------
def _check_thesis_dict(C) -> dict[tuple[int, int], float]:
    """Validate keys/values of a thesis coefficient dict; return a full 14-key copy."""
    if not isinstance(C, dict):
        raise TypeError(f"C must be a dict {{(i, j): C_ij}}, got {type(C).__name__}")
    full = {key: 0.0 for key in THESIS_EXPONENTS}
    for key, value in C.items():
        if (
            not isinstance(key, tuple)
            or len(key) != 2
            or not all(isinstance(k, (int, np.integer)) and not isinstance(k, bool) for k in key)
        ):
            raise ValueError(f"key {key!r} is not an exponent pair (i, j) of ints")
        i, j = int(key[0]), int(key[1])
        if i < 0 or j < 0 or not 1 <= i + j <= 4:
            raise ValueError(
                f"exponent pair {key!r} outside the thesis polynomial (i, j ≥ 0, 1 ≤ i+j ≤ 4)"
            )
        if not isinstance(value, (Real, np.floating, np.integer)) or isinstance(value, bool):
            raise ValueError(f"C[{key!r}] = {value!r} is not a real number")
        v = float(value)
        if not math.isfinite(v):
            raise ValueError(f"C[{key!r}] = {v!r} is not finite")
        full[(i, j)] = v
    return full


def thesis_to_factored(C: dict) -> np.ndarray:
    """Convert thesis coefficients ``C_ij`` (eq. 3.6) to the factored ``q`` (float64[10]).

    ``F(α, β) = Σ_{1≤i+j≤4} C_ij α^i β^j`` must satisfy ``F(α, α) = 0``, i.e. for every
    degree ``n = 1..4``: ``Σ_{i+j=n} C_ij = 0``.  Then ``F = (α − β)·Σ_{i+j≤3} q_ij α^i β^j``
    exactly, with (per degree, by synthetic division of the homogeneous part)::

        q_{k, n−1−k} = −Σ_{l=0..k} C_{l, n−l},      k = 0..n−1.

    Parameters
    ----------
    C : dict[(i, j) -> float]
        Missing keys are zero.  Units: [output]/[input]^(i+j).

    Returns
    -------
    numpy.ndarray
        float64[10], order ``q00, q10, q01, q20, q11, q02, q30, q21, q12, q03``.

    Raises
    ------
    ValueError
        If a key is not a valid exponent pair, a value is not finite, or the constraint is
        violated for some degree ``n`` beyond a relative tolerance of 1e-9 (relative to
        ``Σ_{i+j=n} |C_ij|``); the message names the degree.  Use
        :func:`project_constraint` first for an unconstrained fit.
    """
    full = _check_thesis_dict(C)
    q = {}
    for n in range(1, 5):
        # homogeneous degree-n part, ordered by rising power of alpha: C_{0,n}, C_{1,n-1}, ...
        terms = [full[(k, n - k)] for k in range(n + 1)]
        total = math.fsum(terms)
        scale = math.fsum(abs(t) for t in terms)
        if abs(total) > _REL_TOL * scale:
            raise ValueError(
                f"F(α, α) = 0 violated at degree {n}: Σ_{{i+j={n}}} C_ij = {total!r} "
                f"(must be 0; use project_constraint() to enforce it)"
            )
        acc = 0.0
        for k in range(n):
            acc += terms[k]
            q[(k, n - 1 - k)] = -acc
    return np.array([q[key] for key in POLY_EXPONENTS], dtype=np.float64)


def factored_to_thesis(q) -> dict[tuple[int, int], float]:
    """Expand factored coefficients ``q`` (float64[10]) to thesis ``C_ij`` (eq. 3.6).

    ``C_{k, n−k} = q_{k−1, n−k} − q_{k, n−1−k}`` (terms with a negative index are zero).

    Returns
    -------
    dict[(i, j) -> float]
        All 14 keys ``1 ≤ i + j ≤ 4``; satisfies ``Σ_{i+j=n} C_ij = 0`` for every ``n``.
    """
    qa = np.asarray(q, dtype=np.float64)
    if qa.shape != (N_POLY,):
        raise ValueError(f"q must have shape ({N_POLY},), got {qa.shape}")
    if not np.all(np.isfinite(qa)):
        raise ValueError("q must be finite")
    qd = {key: float(v) for key, v in zip(POLY_EXPONENTS, qa)}
    C = {}
    for n in range(1, 5):
        for k in range(n + 1):
            left = qd.get((k - 1, n - k), 0.0) if k >= 1 else 0.0
            right = qd.get((k, n - 1 - k), 0.0) if k <= n - 1 else 0.0
            C[(k, n - k)] = left - right
    return {key: C[key] for key in THESIS_EXPONENTS}


def project_constraint(C: dict) -> dict[tuple[int, int], float]:
    """Least-change projection of arbitrary ``C_ij`` onto ``F(α, α) = 0``.

    The constraint is one linear equation per degree ``n``: ``Σ_{i+j=n} C_ij = 0``.  The
    Euclidean (coefficient-space) orthogonal projection subtracts the degree mean::

        C'_ij = C_ij − (1/(n+1)) Σ_{i'+j'=n} C_i'j',      n = i + j.

    All coefficients of one degree share one unit, so the projection is unit-consistent.
    Use it to make an unconstrained least-squares fit of eq. 3.6 jump-free; note that a
    fit done directly in the ``q`` parameters (``P`` is linear in ``q``) is the better
    constrained fit, this projection only gives the nearest admissible coefficients.

    Returns
    -------
    dict[(i, j) -> float]
        All 14 keys; accepted by :func:`thesis_to_factored`.
    """
    full = _check_thesis_dict(C)
    out = {}
    for n in range(1, 5):
        keys = [(k, n - k) for k in range(n + 1)]
        mean = math.fsum(full[k] for k in keys) / (n + 1)
        for k in keys:
            out[k] = full[k] - mean
    return {key: out[key] for key in THESIS_EXPONENTS}


def thesis_eval(C: dict, alpha, beta):
    """Evaluate the thesis polynomial ``F(α, β) = Σ C_ij α^i β^j`` (eq. 3.6) directly.

    Vectorised over numpy arrays; no constraint check (useful for reference values).
    """
    full = _check_thesis_dict(C)
    a = np.asarray(alpha, dtype=np.float64)
    b = np.asarray(beta, dtype=np.float64)
    out = np.zeros(np.broadcast(a, b).shape)
    for (i, j), c in full.items():
        if c != 0.0:
            out = out + c * a**i * b**j
    return out


# --------------------------------------------------------------------------------------
# tables
# --------------------------------------------------------------------------------------
def tabulate(kind: int, coeffs, u_lo: float, u_hi: float, n: int) -> tuple[np.ndarray, float]:
    """Tabulate a polynomial Everett function on a uniform ``n × n`` grid.

    Parameters
    ----------
    kind : int
        Must be ``KIND_POLY`` (the source of the table).
    coeffs : array_like, float[10]
        Factored polynomial coefficients.
    u_lo, u_hi : float
        Grid range [input units], ``u_lo < u_hi``, both finite.
    n : int
        Number of grid nodes per axis, ``n ≥ 2``.

    Returns
    -------
    table : numpy.ndarray
        float64[n, n], ``table[i, j] = P(u_lo + i·h, u_lo + j·h)`` for ``i > j``; zero on
        and above the diagonal.
    h : float
        Grid step ``(u_hi − u_lo)/(n − 1)`` [input units].
    """
    if kind != KIND_POLY:
        raise ValueError(f"tabulate() builds tables from KIND_POLY only, got kind={kind!r}")
    q = np.asarray(coeffs, dtype=np.float64)
    if q.shape != (N_POLY,) or not np.all(np.isfinite(q)):
        raise ValueError(f"coeffs must be {N_POLY} finite numbers")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ValueError(f"n must be an int ≥ 2, got {n!r}")
    u_lo = float(u_lo)
    u_hi = float(u_hi)
    if not (math.isfinite(u_lo) and math.isfinite(u_hi) and u_lo < u_hi):
        raise ValueError(f"need finite u_lo < u_hi, got {u_lo!r}, {u_hi!r}")
    n = int(n)
    h = (u_hi - u_lo) / (n - 1)
    grid = u_lo + h * np.arange(n)
    grid[-1] = u_hi
    a = grid[:, None]
    b = grid[None, :]
    s = np.zeros((n, n))
    for qij, (i, j) in zip(q, POLY_EXPONENTS):
        s += qij * a**i * b**j
    table = np.tril((a - b) * s, k=-1)
    return np.ascontiguousarray(table), h


def validate_table(table) -> np.ndarray:
    """Check a hand-made Everett table; return it as contiguous float64[n, n].

    Requires a square 2-D array with ``n ≥ 2``, finite lower triangle and an exactly
    zero diagonal (``P(α, α) = 0``; otherwise the output would jump at reversals).
    """
    t = np.ascontiguousarray(table, dtype=np.float64)
    if t.ndim != 2 or t.shape[0] != t.shape[1] or t.shape[0] < 2:
        raise ValueError(f"table must be square (n, n) with n ≥ 2, got shape {t.shape}")
    if not np.all(np.isfinite(np.tril(t))):
        raise ValueError("table lower triangle must be finite")
    if np.any(np.diag(t) != 0.0):
        raise ValueError("table diagonal must be exactly zero (P(α, α) = 0)")
    return t


def no_table() -> np.ndarray:
    """Dummy (1, 1) table to pass with ``KIND_POLY``."""
    return np.zeros((1, 1), dtype=np.float64)


def no_coeffs() -> np.ndarray:
    """Dummy float64[10] coefficient array to pass with ``KIND_TABLE``."""
    return np.zeros(N_POLY, dtype=np.float64)
