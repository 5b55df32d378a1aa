"""Turning-point (memory-stack) Preisach operator, O(1) amortised per sample (numba).

Model (thesis eq. 3.3): the output is the weighted integral of relays ``γ_αβ`` over the
relay plane ``α ≥ β``, restricted to ``[u_lo, u_hi]``.  A relay switches up (0 → 1) when
the input reaches ``α`` and down (1 → 0) when it reaches ``β``.  The output is measured
from negative saturation (all relays down), so after :func:`preisach_reset` it is 0, and
at positive saturation it is ``P(u_hi, u_lo)``.

Memory (turning points)
-----------------------
The relay state is fully described by the alternating *dominant* extrema of the input
history: ``m0 = u_lo``, maxima ``M1 > M2 > …`` and minima ``m0 < m1 < m2 < …``, stored as
``e = [m0, M1, m1, M2, m2, …]`` followed by the current (running) input.  With the
Everett function ``P`` (see :mod:`.everett`) the output is (eq. 3.5)::

    ascending after the last minimum m_n:
        F(u) = Σ_{k=1..n} [P(M_k, m_{k−1}) − P(M_k, m_k)] + P(u, m_n)
    descending after the last maximum M_n:
        F(u) = Σ_{k=1..n−1} [P(M_k, m_{k−1}) − P(M_k, m_k)] + P(M_n, m_{n−1}) − P(M_n, u)

i.e. ``F = Σ_{j=1..depth} g_j`` over consecutive pairs of ``e`` (with the running input
as the last entry), ``g_j = +P(e_j, e_{j−1})`` for odd ``j`` (``e_j`` a maximum) and
``g_j = −P(e_{j−1}, e_j)`` for even ``j``.

Wipe-out: an input above a stored maximum ``M_k`` erases ``M_k`` and every extremum
stored after it (and symmetrically for minima), so each sample pushes at most one entry
and pops what it wipes: O(1) amortised.  Because ``P(α, α) = 0``, the output is
continuous at every reversal and at every wipe-out.

State arrays (one operator)
---------------------------
``stack`` float64[MAXD]
    ``stack[0..depth−1]`` the fixed turning points ``e_0 = m0 … e_{depth−1}``;
    ``stack[depth]`` the running input (last clamped input).
``prefix`` float64[MAXD]
    ``prefix[k] = Σ_{j=1..k} g_j`` for ``k ≤ depth − 1`` (completed terms), so the output
    is ``prefix[depth−1] + g_depth``: one Everett evaluation per sample, plus one more
    at a reversal.
``meta`` int64[2]
    ``meta[0] = depth`` (number of fixed turning points, ``1 ≤ depth ≤ MAXD − 1``),
    ``meta[1] = direction`` (+1 ascending, the running input is a maximum candidate;
    −1 descending).  ``direction = +1`` iff ``depth`` is odd.

For a batch of operators use 2-D arrays ``stack[N, MAXD]``, ``prefix[N, MAXD]``,
``meta[N, 2]`` and pass the rows ``stack[i], prefix[i], meta[i]``.

Input range (physics, not error handling): the relay plane only exists on
``[u_lo, u_hi]``; an input outside it cannot switch any further relay, so it acts on the
memory exactly like the clamped value (``F`` saturates).  A NaN input leaves the state
untouched and returns NaN.

Bounded memory: when the stack is full (``depth == MAXD − 1``: MAXD − 1 turning points
plus the running input fill all MAXD slots) and the input reverses,
the innermost pair is merged instead of pushed: the last fixed turning point and the
reversal point are dropped (the excursion between them is forgotten), giving the state
the operator would have had if the input had gone directly from the previous turning
point to the current input.  The two states differ only on relays inside the
triangle of the innermost loop ``T(max(e_a, e_b), min(e_a, e_b))`` spanned by the last
two stored turning points ``e_a, e_b`` (indices MAXD − 3 and MAXD − 2), so the output
error is at most the Everett value of that loop, ``P(max, min)`` (for a non-negative
Preisach density; in general ``∫∫_T |μ|``).  Later merges happen inside the same loop,
so at any time the error is bounded by ``P`` of the loop spanned by the exact
operator's turning points at indices MAXD − 3 and MAXD − 2 (this is what the tests
check), and it vanishes as soon as the input leaves that loop (wipe-out).  Nothing
overflows and nothing raises.

Calling from another ``@njit`` kernel
-----------------------------------
:func:`preisach_step`, :func:`preisach_output` and the Everett kernels are compiled with
``inline="always"``, so they are inlined into the calling kernel and add no call or
reference-counting overhead there (see the performance notes in :mod:`.everett`).  Row
views ``stack[i]`` created inside the innermost loop cost an atomic refcount pair each;
measured here: 6.3e7 samples/s with the views hoisted out of the time loop, 4.5e7 with
``stack[i], prefix[i], meta[i]`` sliced per sample.  Numba's on-disk cache does not track
edits of an inlined callee in another file: after editing :mod:`.everett` delete the
``__pycache__`` of callers (or the ``NUMBA_CACHE_DIR``).

Rate dependence (:func:`relax_step`): the rate-dependent extension feeds the Preisach
operator with a relaxed input ``x``, ``τ dx/dt = u − x``, a single-time-constant
simplification of Bertotti's viscous-type dynamic Preisach model; discretised exactly for
piecewise-constant ``u`` with ``a = 1 − exp(−Ts/τ)`` (:func:`relax_coefficient`).
"""

from __future__ import annotations

import math
from numbers import Real

import numba
import numpy as np

from .everett import everett, everett_py, everett_run

__all__ = [
    "MAXD",
    "preisach_state",
    "preisach_reset",
    "preisach_step",
    "preisach_output",
    "preisach_run",
    "preisach_run_py",
    "PreisachPy",
    "relax_step",
    "relax_coefficient",
]

MAXD = 128
"""Default stack length (turning points + running input).  Minimum usable value: 3."""


# --------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------
@numba.njit(cache=True)
def preisach_reset(stack, prefix, meta, u_lo):
    """Reset one operator to negative saturation (all relays down, output 0).

    Parameters
    ----------
    stack, prefix : float64[MAXD]
        State arrays of this operator (rows of 2-D batch arrays are fine), length
        MAXD ≥ 3 (not checked here; :func:`preisach_state` checks).
    meta : int64[2]
        ``[depth, direction]``; set to ``[1, +1]``.
    u_lo : float
        Lower end of the relay plane [input units]; becomes ``m0`` and the running input.
    """
    stack[0] = u_lo
    stack[1] = u_lo
    prefix[0] = 0.0
    meta[0] = 1
    meta[1] = 1


@numba.njit(cache=True, inline="always")
def preisach_output(stack, prefix, meta, kind, coeffs, table, u_lo, h):
    """Current output ``F`` (eq. 3.5) of one operator, without applying an input.

    ``F = prefix[depth−1] + g_depth`` with the running input ``stack[depth]``.
    Arguments as in :func:`preisach_step`.  Returns the output [output units].
    """
    d = meta[0]
    if meta[1] > 0:
        hi = stack[d]
        lo = stack[d - 1]
        sgn = 1.0
    else:
        hi = stack[d - 1]
        lo = stack[d]
        sgn = -1.0
    return prefix[d - 1] + sgn * everett(kind, coeffs, table, u_lo, h, hi, lo)


@numba.njit(cache=True, inline="always")
def preisach_step(stack, prefix, meta, u, kind, coeffs, table, u_lo, u_hi, h):
    """Apply one input sample ``u`` and return the new output ``F(u)`` (eq. 3.3/3.5).

    Parameters
    ----------
    stack, prefix : float64[MAXD]
        Turning points and prefix sums of this operator (see module docstring); updated
        in place.  ``MAXD = stack.shape[0] ≥ 3``; the state must come from
        :func:`preisach_reset` (not re-validated here: this is the inner loop).
    meta : int64[2]
        ``[depth, direction]``, updated in place.
    u : float
        Input [input units].  Clamped to ``[u_lo, u_hi]`` (no relay exists outside).
        NaN: state unchanged, returns NaN.
    kind, coeffs, table : int, float64[10], float64[n, n]
        Everett function, see :func:`piezo_env.hysteresis.everett.everett`.
    u_lo, u_hi : float
        Relay plane ``[u_lo, u_hi]`` [input units]; ``u_lo`` is also the table origin.
    h : float
        Table grid step [input units] (ignored for POLY).

    Returns
    -------
    float
        Output ``F(u)`` [output units], 0 at negative saturation.

    Cost: one Everett evaluation, plus one at a reversal; the wipe-out loops pop what
    earlier samples pushed (O(1) amortised).  Written with a single exit and with the
    arrays used on every path (see the performance notes in :mod:`.everett`).
    """
    cap = stack.shape[0] - 1  # maximum number of fixed turning points
    d = meta[0]
    direction = meta[1]
    ok = u == u
    if not ok:
        u = stack[d]  # NaN: replay the running input (a no-op), return NaN below
    if u < u_lo:
        u = u_lo
    elif u > u_hi:
        u = u_hi
    if direction > 0:
        # ascending: stack[d] is the running maximum, stack[d-1] the last minimum
        if u < stack[d]:
            # reversal: the running maximum becomes a fixed turning point
            if d < cap:
                prefix[d] = prefix[d - 1] + everett(
                    kind, coeffs, table, u_lo, h, stack[d], stack[d - 1]
                )
                d += 1
            else:
                # full (d == cap, odd): merge the innermost pair, i.e. forget the last
                # minimum and the reversal point (bounded error, see module docstring)
                d -= 1
            direction = -1
    else:
        # descending: stack[d] is the running minimum, stack[d-1] the last maximum
        if u > stack[d]:
            if d < cap:
                prefix[d] = prefix[d - 1] - everett(
                    kind, coeffs, table, u_lo, h, stack[d - 1], stack[d]
                )
                d += 1
            else:
                d -= 1  # full (d == cap, even): forget the last maximum + reversal
            direction = 1
    if direction > 0:
        # wipe-out: every stored maximum M_k <= u goes, with the minimum after it
        while d >= 3 and u >= stack[d - 2]:
            d -= 2
    else:
        # wipe-out: every stored minimum m_k >= u (k >= 1) goes, with its maximum
        while d >= 4 and u <= stack[d - 2]:
            d -= 2
        if d == 2 and u <= stack[0]:
            # back at u_lo = m0: negative saturation, i.e. the reset state
            d = 1
            direction = 1
    stack[d] = u
    meta[0] = d
    meta[1] = direction
    # F = prefix + P(u, e) ascending, prefix − P(e, u) descending (e = last turning point),
    # evaluated as a polynomial in u (the caller's dependency chain runs through u)
    out = prefix[d - 1] + everett_run(kind, coeffs, table, u_lo, h, u, stack[d - 1], direction > 0)
    if not ok:
        out = np.nan
    return out


@numba.njit(cache=True)
def preisach_run(u_array, kind, coeffs, table, u_lo, u_hi, h, maxd=MAXD):
    """Run a whole input sequence from the reset state; return the outputs.

    Parameters
    ----------
    u_array : float64[N]
        Input samples [input units].
    kind, coeffs, table, u_lo, u_hi, h
        As in :func:`preisach_step`.
    maxd : int
        Stack length (default ``MAXD``); values below 3 are raised to 3.

    Returns
    -------
    float64[N]
        Output after each sample [output units].
    """
    if maxd < 3:
        maxd = 3
    stack = np.empty(maxd)
    prefix = np.empty(maxd)
    meta = np.empty(2, dtype=np.int64)
    preisach_reset(stack, prefix, meta, u_lo)
    n = u_array.shape[0]
    out = np.empty(n)
    for k in range(n):
        out[k] = preisach_step(
            stack, prefix, meta, u_array[k], kind, coeffs, table, u_lo, u_hi, h
        )
    return out


@numba.njit(cache=True)
def relax_step(x, u, a):
    """One step of the input relaxation ``τ dx/dt = u − x``: returns ``x + a·(u − x)``.

    The rate-dependent extension feeds the Preisach operator with the relaxed input
    ``x`` instead of ``u`` (single-time-constant simplification of Bertotti's
    viscous-type dynamic Preisach model).  ``a = 1 − exp(−Ts/τ)`` (exact for ``u`` held
    over the sample period ``Ts``), see :func:`relax_coefficient`; ``a = 1`` gives the
    rate-independent model.  ``x, u`` in input units, ``a`` dimensionless in [0, 1].
    """
    return x + a * (u - x)


# --------------------------------------------------------------------------------------
# Python helpers
# --------------------------------------------------------------------------------------
def relax_coefficient(tau_s: float, ts_s: float) -> float:
    """Relaxation coefficient ``a = 1 − exp(−Ts/τ)`` for :func:`relax_step`.

    Parameters
    ----------
    tau_s : float
        Relaxation time constant τ [s], finite, ≥ 0.  ``τ = 0`` → ``a = 1`` (no lag).
    ts_s : float
        Sample period Ts [s], finite, ≥ 0.

    Returns
    -------
    float
        ``a`` in [0, 1].
    """
    vals = []
    for name, v in (("tau_s", tau_s), ("ts_s", ts_s)):
        if isinstance(v, bool) or not isinstance(v, (Real, np.floating, np.integer)):
            raise ValueError(f"{name} must be a real number, got {v!r}")
        fv = float(v)
        if not math.isfinite(fv) or fv < 0.0:
            raise ValueError(f"{name} must be finite and ≥ 0, got {fv!r}")
        vals.append(fv)
    tau, ts = vals
    if tau == 0.0:
        return 1.0
    return float(-math.expm1(-ts / tau))


def preisach_state(u_lo: float, maxd: int = MAXD, batch: int | None = None):
    """Allocate and reset operator state arrays.

    Returns ``(stack, prefix, meta)``: shapes ``(maxd,), (maxd,), (2,)`` or, with
    ``batch=N``, ``(N, maxd), (N, maxd), (N, 2)`` (every row reset).
    """
    if isinstance(maxd, bool) or not isinstance(maxd, (int, np.integer)) or maxd < 3:
        raise ValueError(f"maxd must be an int ≥ 3, got {maxd!r}")
    u_lo = float(u_lo)
    if not math.isfinite(u_lo):
        raise ValueError("u_lo must be finite")
    if batch is None:
        stack = np.empty(maxd)
        prefix = np.empty(maxd)
        meta = np.empty(2, dtype=np.int64)
        preisach_reset(stack, prefix, meta, u_lo)
        return stack, prefix, meta
    if isinstance(batch, bool) or not isinstance(batch, (int, np.integer)) or batch < 1:
        raise ValueError(f"batch must be an int ≥ 1, got {batch!r}")
    stack = np.empty((batch, maxd))
    prefix = np.empty((batch, maxd))
    meta = np.empty((batch, 2), dtype=np.int64)
    for i in range(batch):
        preisach_reset(stack[i], prefix[i], meta[i], u_lo)
    return stack, prefix, meta


class PreisachPy:
    """Plain-python turning-point Preisach operator (test reference).

    Same semantics as :func:`preisach_step` (clamping, wipe-out, bounded memory), but
    written with a python list of turning points and recomputing the full sum of eq. 3.5
    at every sample (no prefix sums).

    Parameters
    ----------
    kind, coeffs, table, u_lo, u_hi, h
        As in :func:`preisach_step`.
    maxd : int or None
        Stack length as in the numba version (at most ``maxd − 1`` fixed turning points);
        ``None`` for unbounded memory (the exact operator).

    Attributes
    ----------
    ext : list[float]
        Fixed turning points ``[m0, M1, m1, …]``.
    run : float
        Running (last clamped) input.
    """

    def __init__(self, kind, coeffs, table, u_lo, u_hi, h, maxd=MAXD):
        if maxd is not None and (
            isinstance(maxd, bool) or not isinstance(maxd, (int, np.integer)) or maxd < 3
        ):
            raise ValueError(f"maxd must be None or an int ≥ 3, got {maxd!r}")
        self.kind, self.coeffs, self.table = kind, coeffs, table
        self.u_lo, self.u_hi, self.h = float(u_lo), float(u_hi), float(h)
        self.maxd = maxd
        self.ext = [self.u_lo]
        self.run = self.u_lo

    def P(self, alpha, beta):
        return everett_py(self.kind, self.coeffs, self.table, self.u_lo, self.h, alpha, beta)

    def output(self) -> float:
        chain = self.ext + [self.run]
        total = 0.0
        for j in range(1, len(chain)):
            if j % 2 == 1:
                total += self.P(chain[j], chain[j - 1])
            else:
                total -= self.P(chain[j - 1], chain[j])
        return total

    def step(self, u) -> float:
        u = float(u)
        if math.isnan(u):
            return math.nan
        u = min(max(u, self.u_lo), self.u_hi)
        ext = self.ext
        ascending = len(ext) % 2 == 1
        continues = u >= self.run if ascending else u <= self.run
        if not continues:
            if self.maxd is not None and len(ext) >= self.maxd - 1:
                ext.pop()  # merge innermost pair: forget last turning point + reversal
            else:
                ext.append(self.run)
        self.run = u
        while True:
            ascending = len(ext) % 2 == 1
            if ascending and len(ext) >= 3 and u >= ext[-2]:
                del ext[-2:]
            elif not ascending and len(ext) >= 4 and u <= ext[-2]:
                del ext[-2:]
            elif not ascending and len(ext) == 2 and u <= ext[0]:
                del ext[-1]
            else:
                break
        return self.output()


def preisach_run_py(u_array, kind, coeffs, table, u_lo, u_hi, h, maxd=MAXD) -> np.ndarray:
    """Plain-python reference of :func:`preisach_run` (uses :class:`PreisachPy`)."""
    op = PreisachPy(kind, coeffs, table, u_lo, u_hi, h, maxd=maxd)
    return np.array([op.step(u) for u in np.asarray(u_array, dtype=np.float64)])

