"""Open-loop simulator of a recording (one or two axes) with the diagnosis's effect terms.

The twin's plant chain of one tick (``docs/MODEL.md``, the order of ``loop/kernel.run_stage``)
split so that the unknown parts enter *linearly*:

    u [DAQ V] → DAQ quantiser (``bits``) → extra delay (``delay`` samples) → amplifier
    (gain, first-order lag ``a_bw``, slew limit, clamp ``v_min … v_max``) → v_amp [piezo V]
    → relaxed hysteresis input x = lag(v_amp / 10, ``relax_a``) → Preisach loss h(x)
    → w = v_amp − 10·h   → charge circuit + G (a linear MIMO system, eqs. 4.9-4.11, 5.14)
    → y [µm], V_e [V].

A Preisach output is linear in its Everett coefficients, and everything after the loss is
linear, so for a fixed front end (quantiser, delay, amplifier, relaxation) the recording's
y is ``Σ_c θ_c R_c`` with columns R_c = the linear system's response to v_amp and to each of
the ten Everett basis loops: :func:`design_columns`. The diagnosis fits θ by linear least
squares (the output-error form of the thesis's eq. 5.6) and searches the few nonlinear
front-end settings by grid + bounded scalar/least-squares refinement.

All numba hot loops use ``cache=True`` and take only arrays and floats.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from ..hysteresis.everett import KIND_POLY, N_POLY
from ..hysteresis.preisach import preisach_run, relax_step
from ..layout import INV_REF_GAIN
from ..plant.amplifier import amplifier_step
from ..plant.sensing import daq_convert
from ..plant.mechanics import plant_coefficients

__all__ = ["front_end", "linear_response", "preisach_basis", "PlantConstants", "lowpass", "highpass",
           "resonance_filter", "scaled_to_volts"]


@nb.njit(cache=True)
def front_end(u, lsb, range_v, delay, gain, a_bw, slew_step, v_min, v_max, relax_a):
    """Quantiser, delay, amplifier and input relaxation of both actuators: the twin's own
    parts (``plant.sensing.daq_convert``, ``plant.amplifier.amplifier_step``,
    ``hysteresis.preisach.relax_step``) in the order of ``plant.tick``.

    :param u: float64[n, 2] DAQ commands [V].
    :param lsb: quantiser step [V] (0 = none: clip only); ``range_v`` the clip level [V].
    :param delay: extra output delay [samples] (0 = none).
    :param a_bw: amplifier lag coefficient (``plant.amplifier.lag_coefficient``).
    :param relax_a: relaxation coefficient (``hysteresis.preisach.relax_coefficient``).
    :returns: (v_amp[n, 2] piezo-side V after each write, x[n, 2] relaxed DAQ-referred input).
    """
    n = u.shape[0]
    v = np.zeros((n, 2))
    x = np.zeros((n, 2))
    d = max(delay, 0)
    buf = np.zeros((d + 1, 2))
    for i in range(2):
        vp = 0.0
        xp = 0.0
        pos = 0
        for k in range(n):
            q = u[k, i]
            if lsb > 0.0:
                q, _ = daq_convert(q, lsb, range_v)
            elif q > range_v:
                q = range_v
            elif q < -range_v:
                q = -range_v
            if d > 0:
                o = buf[pos, i]
                buf[pos, i] = q
                pos = pos + 1 if pos + 1 < d else 0
                q = o
            vp, _ = amplifier_step(vp, q, gain, a_bw, slew_step, v_min, v_max)
            xp = relax_step(xp, vp * INV_REF_GAIN, relax_a)
            v[k, i] = vp
            x[k, i] = xp
    return v, x


@nb.njit(cache=True)
def linear_response(W, axis_in, C, cp2, kk, tem2, y0o, y1o, ve0o, ve1o):
    """Responses of the charge circuit + G to piezo-side inputs ``w`` on one actuator.

    :param W: float64[n, m], m input columns w = v_amp − u_h [piezo V] on actuator ``axis_in``
        (the other actuator's w is 0; superposition gives any combination).
    :param C: float64[4, 6] (b1, b2, b3, a1, a2, a3) of the paths G00, G10, G01, G11 (G takes
        DAQ-referred u_p = u_p/10).
    :param cp2, kk, tem2: c_p2 [µF], 1/(1 + c_e/c_p2), T_em2 [µC/µm] of ``charge_solve``.
    :returns: fills y0o, y1o [µm] (the reading of each tick, before its write) and ve0o, ve1o
        [V] (V_e from the previous write), each float64[n, m].
    """
    n, m = W.shape
    for j in range(m):
        s = np.zeros((4, 3))
        ve0 = 0.0
        ve1 = 0.0
        for k in range(n):
            y0 = s[0, 0] + s[1, 0]
            y1 = s[2, 0] + s[3, 0]
            y0o[k, j] = y0
            y1o[k, j] = y1
            ve0o[k, j] = ve0
            ve1o[k, j] = ve1
            w0 = W[k, j] if axis_in == 0 else 0.0
            w1 = W[k, j] if axis_in == 1 else 0.0
            ve0 = (w0 + tem2 * 0.5 * y0 / cp2) * kk
            ve1 = (w1 + tem2 * 0.5 * y1 / cp2) * kk
            up0 = (w0 - ve0) * INV_REF_GAIN
            up1 = (w1 - ve1) * INV_REF_GAIN
            for p in range(4):
                uin = up0 if (p == 0 or p == 2) else up1
                yp = s[p, 0]
                s0 = C[p, 0] * uin - C[p, 3] * yp + s[p, 1]
                s1 = C[p, 1] * uin - C[p, 4] * yp + s[p, 2]
                s2 = C[p, 2] * uin - C[p, 5] * yp
                s[p, 0] = s0
                s[p, 1] = s1
                s[p, 2] = s2


@nb.njit(cache=True)
def lowpass(x, a):
    """First-order lag y += a (x − y) along axis 0 of float64[n, m], from y = x[0]."""
    n, m = x.shape
    y = np.empty_like(x)
    for j in range(m):
        s = x[0, j]
        for k in range(n):
            s = s + a * (x[k, j] - s)
            y[k, j] = s
    return y


@nb.njit(cache=True)
def highpass(x, a):
    """Leaky integrator complement: y[k] = (1 − a)(y[k−1] + x[k] − x[k−1]), y[0] = x[0]."""
    n = x.shape[0]
    y = np.empty(n)
    y[0] = x[0]
    for k in range(1, n):
        y[k] = (1.0 - a) * (y[k - 1] + x[k] - x[k - 1])
    return y


@nb.njit(cache=True)
def resonance_filter(x, b0, b1, b2, a1, a2):
    """Direct-form II transposed biquad along a 1-D signal."""
    n = x.shape[0]
    y = np.empty(n)
    z1 = 0.0
    z2 = 0.0
    for k in range(n):
        yk = b0 * x[k] + z1
        z1 = b1 * x[k] - a1 * yk + z2
        z2 = b2 * x[k] - a2 * yk
        y[k] = yk
    return y


def preisach_basis(x: np.ndarray, u_lo: float, u_hi: float) -> np.ndarray:
    """Loss of the ten unit Everett coefficients along ``x`` [DAQ-referred V], from rest.

    Coordinates scaled to ``a = (x − c)/h`` over the relay plane ``[u_lo, u_hi]`` (c the
    centre, h the half width) for conditioning, as ``identify.preisach_fit`` does. Rest =
    reset at ``u_lo`` then 0 V (the kernel's ``initial_state``); the rest value is subtracted.
    :returns: float64[n, 10].
    """
    c, h = 0.5 * (u_hi + u_lo), 0.5 * (u_hi - u_lo)
    a = np.concatenate([[(0.0 - c) / h], (np.asarray(x, dtype=float) - c) / h])
    out = np.empty((x.size, N_POLY))
    tab = np.zeros((1, 1))
    for j in range(N_POLY):
        e = np.zeros(N_POLY)
        e[j] = 1.0
        r = preisach_run(a, KIND_POLY, e, tab, -1.0, 1.0, 1.0)
        out[:, j] = r[1:] - r[0]
    return out


def scaled_to_volts(r: np.ndarray, u_lo: float, u_hi: float) -> np.ndarray:
    """Everett coefficients in the scaled coordinates of :func:`preisach_basis` → volts (q_ij).

    The scaled basis is ``(a_α − a_β) a_α^i a_β^j`` with ``a = (u − c)/h``;
    ``identify.preisach_fit.unscale_everett`` re-expands it exactly.
    """
    from ..identify.preisach_fit import unscale_everett

    c, h = 0.5 * (u_hi + u_lo), 0.5 * (u_hi - u_lo)
    return unscale_everett(np.asarray(r, dtype=float), c, h)


def volts_to_scaled(q: np.ndarray, u_lo: float, u_hi: float) -> np.ndarray:
    """Inverse of :func:`scaled_to_volts` (a linear map, inverted numerically)."""
    M = np.column_stack([scaled_to_volts(np.eye(N_POLY)[j], u_lo, u_hi) for j in range(N_POLY)])
    return np.linalg.solve(M, np.asarray(q, dtype=float))


class PlantConstants:
    """The twin's linear part and nominal front end, from :class:`~piezo_env.params.TwinParams`."""

    def __init__(self, params):
        from ..plant.amplifier import bandwidth_hz, load_capacitance_uF

        p = params
        self.params = p
        self.ts = p.ts
        B, A = plant_coefficients(p)
        self.C = np.array([[B[j, 1], B[j, 2], B[j, 3], A[j, 1], A[j, 2], A[j, 3]] for j in range(4)])
        self.cp2 = p["charge.c_p_uF"] * p["charge.n_parallel"]
        self.c_e = p["charge.c_e_uF"]
        self.kk = 1.0 / (1.0 + self.c_e / self.cp2)
        self.tem2 = p["charge.t_em"] * p["charge.n_parallel"]
        c_load = load_capacitance_uF(p["charge.c_p_uF"], p["charge.n_parallel"], p["charge.c_e_uF"])
        self.bw_hz = bandwidth_hz(p["amplifier.r_out_ohm"], c_load, p["amplifier.bw_max_hz"])
        self.gain = p["amplifier.gain"]
        self.v_min, self.v_max = p["amplifier.v_min"], p["amplifier.v_max"]
        self.slew_v_per_ms = p["amplifier.slew_v_per_ms"]
        self.relax_tau_ms = p["hysteresis.relax_tau_ms"]
        self.delay = int(p["timing.extra_delay_samples"])
        self.daq_bits = int(p["sensing.daq_bits"])
        self.daq_range = p["sensing.daq_range_v"]
        self.u_lo, self.u_hi = p["hysteresis.u_lo"], p["hysteresis.u_hi"]
        self.q = np.asarray(p["hysteresis.coeffs"], dtype=float)
        # effects found by an earlier diagnosis (params "effects" section) that the front end models
        try:
            self.delay += int(p["effects.delay_samples"])
            if p["effects.amplifier_bandwidth_hz"] > 0:
                self.bw_hz = p["effects.amplifier_bandwidth_hz"]
            if p["effects.slew_v_per_ms"] > 0:
                self.slew_v_per_ms = p["effects.slew_v_per_ms"]
            if p["effects.v_max_v"] > 0:
                self.v_max = min(self.v_max, p["effects.v_max_v"])
            if p["effects.relax_tau_ms"] > 0:
                self.relax_tau_ms = p["effects.relax_tau_ms"]
            if p["effects.daq_bits"] > 0:
                self.daq_bits = int(p["effects.daq_bits"])
        except Exception:  # a parameter set without the effects section
            pass
        self.scale_1 = p["hysteresis.scale_1"]

    def impulse(self, axis_in: int, length: int = 8192):
        """Impulse responses (y0, y1, ve0, ve1) of the linear part to w on ``axis_in`` (cached)."""
        key = (axis_in, length, self.C.tobytes())
        cache = self.__dict__.setdefault("_imp", {})
        if key not in cache:
            W = np.zeros((length, 1))
            W[0, 0] = 1.0
            outs = [np.empty_like(W) for _ in range(4)]
            linear_response(W, int(axis_in), self.C, self.cp2, self.kk, self.tem2, *outs)
            cache[key] = [o[:, 0].copy() for o in outs]
        return cache[key]

    def responses(self, W: np.ndarray, axis_in: int, which=(0, 1, 2, 3)):
        """(y0, y1, ve0, ve1) responses [µm, µm, V, V] to input columns W [n, m] on ``axis_in``.

        LTI, so computed as an overlap-add FFT convolution with the impulse responses of
        :func:`linear_response` (4096 samples: the slowest pole, |p| = 0.98, has decayed
        below 1e-35 by then). ``which`` selects outputs (others are None).
        """
        from scipy.signal import oaconvolve

        W = np.ascontiguousarray(W, dtype=float)
        n = W.shape[0]
        hs = self.impulse(axis_in, 4096)
        out = []
        for i, h in enumerate(hs):
            if i not in which:
                out.append(None)
                continue
            # truncate where the response has decayed below 1e-14 of its peak (exact to rounding)
            big = np.flatnonzero(np.abs(h) > 1e-14 * max(np.abs(h).max(), 1e-300))
            m = min(int(big[-1]) + 1 if big.size else 1, n, h.size)
            out.append(oaconvolve(W, h[:m, None], axes=0)[:n])
        return out

