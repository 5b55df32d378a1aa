"""Slow relay-grid Preisach model (plain NumPy), the independent test reference.

Direct discretisation of the relay integral (thesis eq. 3.3)::

    F(t) = ∫∫_{α≥β} μ(α, β) γ_αβ[u](t) dα dβ,      γ_αβ ∈ {0, 1}

on ``[u_lo, u_hi]`` split into ``n`` intervals of width ``h = (u_hi − u_lo)/n``.  Every
cell ``(i, j)`` of the lower triangle carries one relay whose weight is the exact
Preisach measure of the cell, obtained from the Everett function by inclusion-exclusion
(``μ = −∂²P/∂α∂β``)::

    off-diagonal (i > j):  w_ij = P(a_{i+1}, a_j) − P(a_{i+1}, a_{j+1}) − P(a_i, a_j) + P(a_i, a_{j+1})
    diagonal (i = j):      w_ii = P(a_{i+1}, a_i)        (the half cell is the triangle T)

with edges ``a_k = u_lo + k·h``.  Off-diagonal relays switch at the cell centre
(``α = a_i + h/2``, ``β = a_j + h/2``), diagonal ones at the triangle centroid
(``α = a_i + 2h/3``, ``β = a_i + h/3``).  Because the weights are exact, the only error is
the state of the O(n) cells cut by the memory staircase, so the output error is
O(1/n) of the span ``P(u_hi, u_lo)``.  Cost O(n²) per sample: for tests only.

Conventions match :mod:`.preisach`: all relays down initially (output 0); a relay goes
up when ``u ≥ α`` and down when ``u ≤ β``; inputs outside ``[u_lo, u_hi]`` act like the
nearest edge because no thresholds lie outside.
"""

from __future__ import annotations

import numpy as np

__all__ = ["relay_grid_weights", "relay_grid_run"]


def relay_grid_weights(everett_fn, u_lo: float, u_hi: float, n: int):
    """Cell weights and relay thresholds of the ``n × n`` grid.

    Parameters
    ----------
    everett_fn : callable
        ``everett_fn(alpha, beta)`` evaluated on numpy arrays of equal shape (wrap a
        scalar function with ``numpy.vectorize``); only ``α ≥ β`` entries are used.
    u_lo, u_hi : float
        Relay plane [input units].
    n : int
        Number of cells per axis.

    Returns
    -------
    w, alpha, beta : float64[n, n]
        Weights [output units] and switching thresholds [input units]; entries above
        the diagonal have ``w = 0`` and thresholds ``±inf`` (never switch).
    """
    if n < 1:
        raise ValueError("n must be ≥ 1")
    edges = np.linspace(float(u_lo), float(u_hi), n + 1)
    h = edges[1] - edges[0]
    A, B = np.meshgrid(edges, edges, indexing="ij")
    Pe = np.asarray(everett_fn(A, B), dtype=np.float64)
    if Pe.shape != A.shape:
        raise ValueError(f"everett_fn returned shape {Pe.shape}, expected {A.shape}")
    w_rect = Pe[1:, :-1] - Pe[1:, 1:] - Pe[:-1, :-1] + Pe[:-1, 1:]
    idx = np.arange(n)
    lower = idx[:, None] > idx[None, :]
    w = np.where(lower, w_rect, 0.0)
    w[idx, idx] = Pe[idx + 1, idx]
    centres = edges[:-1] + 0.5 * h
    alpha = np.where(lower, centres[:, None], np.inf)
    beta = np.where(lower, centres[None, :], -np.inf)
    alpha[idx, idx] = edges[:-1] + 2.0 * h / 3.0
    beta[idx, idx] = edges[:-1] + h / 3.0
    return w, alpha, beta


def relay_grid_run(u_array, everett_fn, u_lo: float, u_hi: float, n: int) -> np.ndarray:
    """Run the relay-grid Preisach model from negative saturation.

    Parameters
    ----------
    u_array : array_like, float[N]
        Input samples [input units].
    everett_fn : callable
        Vectorised Everett function ``P(alpha, beta)`` (see :func:`relay_grid_weights`).
    u_lo, u_hi : float
        Relay plane [input units].
    n : int
        Grid cells per axis.

    Returns
    -------
    numpy.ndarray
        float64[N] outputs ``Σ w_ij γ_ij`` [output units].
    """
    w, alpha, beta = relay_grid_weights(everett_fn, u_lo, u_hi, n)
    up = np.zeros(w.shape, dtype=bool)
    u_arr = np.asarray(u_array, dtype=np.float64)
    out = np.empty(u_arr.shape[0])
    for k, u in enumerate(u_arr):
        up |= alpha <= u
        up &= beta < u
        out[k] = w[up].sum()
    return out
