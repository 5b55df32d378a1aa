"""Inverse-Preisach feed-forward, the classical compensation the thesis compares against
(ch. 1.2, 7.6.2: "derive the inverse model and apply it in a feed-forward compensator").

For a known reference r(t) [µm] the desired effective voltage is ũ_p* = r / P(1), with
P(1) the DC gain of the centre path under the master command, (G00 + G10)(1) [µm/V]. The
feed-forward command u_ff(t) [V] solves, sample by sample and with the model's memory,

    u − H(u) = ũ_p* / κ,      κ = 1 / (1 + c_p2 / c_e)   (charge divider, eqs. 4.6, 4.9)

where H is the identified (full, rate-independent) Preisach loss. ``u − H(u)`` increases
with u when the loss slope is below one, so bisection finds the unique root; the
operator's turning-point memory is advanced with the root, exactly as the plant's will
be. The feedback PI of the thesis then handles what the inverse misses (rate dependence,
dynamics, mismatch).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from piezo_env.hysteresis.everett import KIND_POLY
from piezo_env.hysteresis.preisach import preisach_reset, preisach_step
from piezo_env import layout as L
from piezo_env.plant.mechanics import dc_gains


@nb.njit(cache=True)
def _invert(target, coeffs, u_lo, u_hi, tol):
    n = target.shape[0]
    out = np.empty(n)
    stk = np.zeros(128)
    pre = np.zeros(128)
    meta = np.zeros(2, np.int64)
    table = np.zeros((1, 1))
    preisach_reset(stk, pre, meta, u_lo)
    h0 = preisach_step(stk, pre, meta, 0.0, KIND_POLY, coeffs, table, u_lo, u_hi, 1.0)
    ts = np.empty(128)
    tp = np.empty(128)
    tm = np.empty(2, np.int64)
    for k in range(n):
        lo, hi = u_lo, u_hi
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            ts[:] = stk
            tp[:] = pre
            tm[:] = meta
            f = mid - (preisach_step(ts, tp, tm, mid, KIND_POLY, coeffs, table, u_lo, u_hi, 1.0) - h0) - target[k]
            if f > 0.0:
                hi = mid
            else:
                lo = mid
            if hi - lo < tol:
                break
        u = 0.5 * (lo + hi)
        preisach_step(stk, pre, meta, u, KIND_POLY, coeffs, table, u_lo, u_hi, 1.0)
        out[k] = u
    return out


def inverse_feedforward(sim, r_um: np.ndarray, coeffs: np.ndarray | None = None, tol_v: float = 1e-7) -> np.ndarray:
    """Feed-forward command [V] for the reference ``r_um`` from the inverse Preisach model.

    :param sim: a :class:`piezo_env.Simulator` (its plant DC gain and charge divider are
        the model's; ``coeffs`` default to its actuator-0 Everett coefficients, i.e. an
        identification of the full static loss).
    :param r_um: reference [µm].
    """
    r = np.asarray(r_um, dtype=float)
    if r.ndim != 1 or not np.all(np.isfinite(r)):
        raise ValueError("r_um must be a 1-D array of finite positions [µm]")
    q = np.asarray(sim.plant_coeffs[0] if coeffs is None else coeffs, dtype=float)
    if q[0] >= 1.0:
        raise ValueError(f"loss slope q00 = {q[0]} ≥ 1: u − H(u) is not invertible")
    g = dc_gains(sim.B, sim.A)
    p_dc = g[0] + g[1]  # y0 under the master command: (G00 + G10)(1)
    kappa = 1.0 / (1.0 + sim.P[L.P_CP2] / sim.P[L.P_CE])
    return _invert(r / p_dc / kappa, q, sim.u_lo, sim.u_hi, tol_v)
