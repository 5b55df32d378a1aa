"""Hysteresis operators of the foreign stages, written anew (not the twin's Everett/Preisach code).

Each operator maps the amplifier voltage v [V, piezo side] to a raw hysteretic output h
[V]; :mod:`piezo_env.foreign.plant` turns it into the voltage loss of the thesis's model
(eqs. 3.1-3.2, 4.9: ``v_amp = u_h + u_p + V_e``)::

    u_h = scale · (s_lin · v + σ · κ · (h(v) − h_rest))

Three families, one compiled entry point :func:`hyst_step` (``kind`` selects):

* ``KIND_RELAY`` — a relay-grid Preisach model (thesis ch. 3.3) on an N×N grid of
  thresholds (α_i ≥ β_j) with its own weight density (Gaussian or Lorentzian in the
  half-width r = (α − β)/2 and the centre m = (α + β)/2). Every relay is *softened*
  along the diagonal: it is the average of the ideal relays (α + t, β + t),
  t uniform in [−c/2, c/2] (c = the grid spacing), whose state is one number
  s ∈ [0, 1] updated exactly by ``s ← min(max(s, ramp(v − α)), ramp(v − β))`` for any
  input step (no rising/falling branch needed: ramp(v − α) ≤ ramp(v − β) always). An
  average of ideal relays with non-negative weights is a Preisach operator, so wipe-out
  and congruency hold exactly, and the output is continuous in v (an ideal-relay grid
  jumps by one row's weight at each threshold: nanometre steps in y).
* ``KIND_PLAY`` — Prandtl-Ishlinskii: play operators with thresholds r_j and weights w_j,
  ``p_j ← max(v − r_j, min(v + r_j, p_j))``, output ``Σ_j w_j (p_j − v)`` (the linear
  term is the s_lin·v of the loss above).
* ``KIND_BOUC_WEN`` — Bouc-Wen, ``ż = A v̇ − β |v̇| z − γ v̇ |z|`` (exponent 1), advanced
  with its exact solution: for a monotone input step of length w in direction d the
  equation is linear in z on each side of z = 0 (``dz/dw = d·A − (β + γ d sgn z) z``),
  so z relaxes exponentially toward d·A/(β + γ d sgn z), crossing zero at most once.

Arrays (no Python objects, for numba): ``ht`` float64[4, MMAX] holds the operator's
constants (relay: α, β, weight, row 3 [0] = 1/c; play: r, w; Bouc-Wen: ht[0, 0:3] =
A, β, γ), ``hs`` float64[MMAX] its state (relay: s; play: p; Bouc-Wen: hs[0] = z,
hs[1] = the previous input).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["KIND_RELAY", "KIND_PLAY", "KIND_BOUC_WEN", "FAMILIES", "MMAX", "RELAY_N", "RELAY_V_LO", "RELAY_V_HI",
           "hyst_step", "hyst_run", "hyst_reset", "relay_grid", "relay_weights", "play_table", "bouc_wen_table",
           "calibrate"]

KIND_RELAY, KIND_PLAY, KIND_BOUC_WEN = 0, 1, 2
FAMILIES = {"preisach": KIND_RELAY, "pi": KIND_PLAY, "bouc_wen": KIND_BOUC_WEN}
"""Family name -> kind code."""

RELAY_N = 48
"""Grid size N of the relay Preisach model (N(N+1)/2 = 1176 relays with α ≥ β)."""
RELAY_V_LO, RELAY_V_HI = -20.0, 120.0
"""Relay plane [V, piezo side]: the amplifier's nominal output range (thesis ch. 2.3)."""
MMAX = RELAY_N * (RELAY_N + 1) // 2


@nb.njit(cache=True)
def _ramp(x):
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return x


@nb.njit(cache=True)
def _bw_piece(z, w, dA, beta, gamma_d):
    """Exact Bouc-Wen on a monotone input step of length w ≥ 0 (direction folded into dA, gamma_d)."""
    # on the side sgn of z = 0: dz/dw = dA − (β + γ_d·sgn)·z, so z → z_eq = dA/k exponentially
    sgn = 1.0 if z > 0.0 else (-1.0 if z < 0.0 else (1.0 if dA > 0.0 else -1.0))
    k = beta + gamma_d * sgn
    z_eq = dA / k
    if z != 0.0 and sgn * z_eq < 0.0:
        # z heads for z_eq on the other side: it reaches 0 after the input length w0
        w0 = math.log(1.0 - z / z_eq) / k
        if w0 < w:
            z, w, sgn = 0.0, w - w0, -sgn
            k = beta + gamma_d * sgn
            z_eq = dA / k
    return z_eq + (z - z_eq) * math.exp(-k * w)


@nb.njit(cache=True)
def hyst_step(kind, m, ht, hs, v):
    """Advance one operator to input v [V]; returns its raw output h [V]."""
    out = 0.0
    if kind == KIND_RELAY:
        inv_c = ht[3, 0]
        for i in range(m):
            ra = _ramp((v - ht[0, i]) * inv_c + 0.5)
            rb = _ramp((v - ht[1, i]) * inv_c + 0.5)
            s = hs[i]
            if ra > s:
                s = ra
            if rb < s:
                s = rb
            hs[i] = s
            out += ht[2, i] * s
    elif kind == KIND_PLAY:
        for j in range(m):
            r = ht[0, j]
            p = hs[j]
            lo = v - r
            hi = v + r
            if p < lo:
                p = lo
            elif p > hi:
                p = hi
            hs[j] = p
            out += ht[1, j] * (p - v)
    else:
        dv = v - hs[1]
        z = hs[0]
        if dv != 0.0:
            a, beta, gamma = ht[0, 0], ht[0, 1], ht[0, 2]
            d = 1.0 if dv > 0.0 else -1.0
            z = _bw_piece(z, abs(dv), d * a, beta, gamma * d)
        hs[0] = z
        hs[1] = v
        out = z
    return out


@nb.njit(cache=True)
def hyst_reset(kind, m, ht, hs, v_start):
    """State of a fresh operator: relays all down, plays at 0, z = 0, then the input v_start."""
    hs[:] = 0.0
    if kind == KIND_BOUC_WEN:
        hs[1] = 0.0
    return hyst_step(kind, m, ht, hs, v_start)


@nb.njit(cache=True)
def hyst_run(kind, m, ht, hs, v):
    """The operator's raw output for an input sequence v [V] (state hs advanced in place)."""
    out = np.empty(v.shape[0])
    for k in range(v.shape[0]):
        out[k] = hyst_step(kind, m, ht, hs, v[k])
    return out


# ------------------------------------------------------------------------------------------
# tables (plain numpy, at draw time)


def relay_grid(n: int = RELAY_N, v_lo: float = RELAY_V_LO, v_hi: float = RELAY_V_HI):
    """Cell centres α_i ≥ β_j of the N×N relay grid [V] and the spacing c [V]."""
    c = (v_hi - v_lo) / n
    centres = v_lo + (np.arange(n) + 0.5) * c
    ii, jj = np.tril_indices(n)
    return centres[ii], centres[jj], c


def relay_weights(alpha, beta, density: str, r0_v: float, sigma_r_v: float, m0_v: float, sigma_m_v: float):
    """Weight of each relay from the density μ(r, m), r = (α − β)/2, m = (α + β)/2.

    ``gaussian``: exp(−½((r − r0)/σ_r)²)·exp(−½((m − m0)/σ_m)²); ``lorentzian``:
    1/(1 + ((r − r0)/σ_r)²)·1/(1 + ((m − m0)/σ_m)²). Unnormalised (κ scales the output).
    """
    r = 0.5 * (alpha - beta)
    mm = 0.5 * (alpha + beta)
    xr = (r - r0_v) / sigma_r_v
    xm = (mm - m0_v) / sigma_m_v
    if density == "gaussian":
        w = np.exp(-0.5 * xr * xr) * np.exp(-0.5 * xm * xm)
    elif density == "lorentzian":
        w = 1.0 / (1.0 + xr * xr) / (1.0 + xm * xm)
    else:
        raise ValueError(f"relay density {density!r}: use gaussian or lorentzian")
    return w


def relay_table(density, r0_v, sigma_r_v, m0_v, sigma_m_v):
    """(ht, m) of a relay-grid Preisach operator."""
    a, b, c = relay_grid()
    w = relay_weights(a, b, density, r0_v, sigma_r_v, m0_v, sigma_m_v)
    ht = np.zeros((4, MMAX))
    ht[0, :a.size], ht[1, :a.size], ht[2, :a.size] = a, b, w
    ht[3, 0] = 1.0 / c
    return ht, a.size


def play_table(thresholds_v, weights):
    """(ht, m) of a Prandtl-Ishlinskii operator."""
    r = np.asarray(thresholds_v, float)
    ht = np.zeros((4, MMAX))
    ht[0, :r.size], ht[1, :r.size] = r, np.asarray(weights, float)
    return ht, r.size


def bouc_wen_table(a, beta_per_v, gamma_per_v):
    """(ht, m) of a Bouc-Wen operator (exponent 1; needs β > |γ| for a bounded z)."""
    if not beta_per_v > abs(gamma_per_v):
        raise ValueError(f"Bouc-Wen: need beta > |gamma| for a bounded loop, got {beta_per_v}, {gamma_per_v}")
    ht = np.zeros((4, MMAX))
    ht[0, 0:3] = a, beta_per_v, gamma_per_v
    return ht, 1


CAL_WIDTH_V_MAX = 60.0
"""The width is measured on the loop 0 → 60 → 0 V [piezo side]: the thesis's 0…6 V DAQ swing."""
CAL_SLOPE_V_MAX = 20.0
"""The mean loss slope is measured on the operating loop 0 → 20 → 0 V [piezo side]: the 0…2 V DAQ
that the thesis's 1.2 ± 1.2 µm references need (docs/FOREIGN.md)."""


def _loop(kind, m, ht, v_max, n):
    hs = np.zeros(MMAX)
    h_rest = hyst_reset(kind, m, ht, hs, 0.0)
    v_up = np.linspace(0.0, v_max, n)
    up = hyst_run(kind, m, ht, hs, v_up) - h_rest
    down = hyst_run(kind, m, ht, hs, v_up[::-1])[::-1] - h_rest
    return h_rest, v_up, up, down


def calibrate(kind: int, m: int, ht: np.ndarray, n: int = 3001):
    """Shape numbers of an operator, from rest.

    :returns: dict with ``h_rest`` (output at 0 V after reset), ``width_v`` (largest
        |h_descending − h_ascending| at equal v on the loop 0 → 60 → 0 V), ``native_sign``
        (+1 if the descending branch lies above there) and ``slope`` (least-squares slope
        of both branches of the loop 0 → 20 → 0 V against v).
    """
    h_rest, v, up, down = _loop(kind, m, ht, CAL_WIDTH_V_MAX, n)
    diff = down - up
    i = int(np.argmax(np.abs(diff)))
    _, v2, up2, down2 = _loop(kind, m, ht, CAL_SLOPE_V_MAX, n)
    slope = float(np.polyfit(np.r_[v2, v2], np.r_[up2, down2], 1)[0])
    return {"h_rest": float(h_rest), "width_v": float(abs(diff[i])), "slope": slope,
            "native_sign": 1.0 if diff[i] > 0 else -1.0}
