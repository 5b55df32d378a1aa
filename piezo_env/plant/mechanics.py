"""Cross-coupled stage dynamics at 5 kHz (thesis ch. 5.2, eqs. 5.14, 5.20-5.22).

``[y0; y1] = [[G00, G10], [G01, G11]] [ũ_p0; ũ_p1]`` (eq. 5.14), y in µm, ũ_p the effective
voltage of each actuator referred to the DAQ side (u_p / 10, V). Every G has the form of
eqs. 5.20-5.22 after the (1 − z⁻¹) factors cancel::

    G(z) = k z⁻¹ (1 + n z⁻¹) / ((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²))

The z⁻¹ is the loop's one-sample read-compute-write delay (Fig. 2-15): the output read at
tick k depends on inputs up to tick k−1 only, so the kernel models no other delay.

G10 is missing in the thesis (eq. 5.23 prints G01 again, with its gain rounded to 1.2634):
the twin takes G10 = g10_ratio · G01, i.e. the same coupling dynamics (docs/MODEL.md).
"""

from __future__ import annotations

import numba as nb
import numpy as np

#: order of the four paths in the coefficient arrays: y0←u0, y0←u1, y1←u0, y1←u1
PATHS = ("g00", "g10", "g01", "g11")


def path_coefficients(k, n, p, a1, a2):
    """Numerator b[0..3] and denominator a[0..3] (a[0] = 1) in powers of z⁻¹."""
    b = np.array([0.0, k, k * n, 0.0])
    a = np.convolve([1.0, p], [1.0, a1, a2])
    return b, a


def plant_coefficients(params) -> tuple[np.ndarray, np.ndarray]:
    """(B, A), each float64[4, 4], rows in :data:`PATHS` order, from a :class:`TwinParams`."""
    B = np.zeros((4, 4))
    A = np.zeros((4, 4))
    for row, name in enumerate(PATHS):
        src = "g01" if name == "g10" else name
        k = params[f"mechanics.{src}_gain"]
        if name == "g10":
            k = k * params["mechanics.g10_ratio"]
        B[row], A[row] = path_coefficients(k, params[f"mechanics.{src}_zero"], params[f"mechanics.{src}_pole"],
                                           params[f"mechanics.{src}_a1"], params[f"mechanics.{src}_a2"])
    return B, A


def frequency_response(B: np.ndarray, A: np.ndarray, f_hz, ts: float) -> np.ndarray:
    """Complex response of each path at frequencies ``f_hz`` (shape [4, len(f)])."""
    zi = np.exp(-2j * np.pi * np.atleast_1d(f_hz) * ts)
    powers = zi[None, :] ** np.arange(4)[:, None]
    return (B @ powers) / (A @ powers)


def dc_gains(B: np.ndarray, A: np.ndarray) -> np.ndarray:
    """DC gain of each path [µm/V]."""
    return B.sum(axis=1) / A.sum(axis=1)


@nb.njit(cache=True, inline="always")
def siso_output(s):
    """Output of a strictly proper path (b0 = 0) before this tick's input: y = s[0]."""
    return s[0]


@nb.njit(cache=True, inline="always")
def siso_update(s, b, a, u, y):
    """Advance one path's transposed direct-form-II state with input u and output y."""
    s[0] = b[1] * u - a[1] * y + s[1]
    s[1] = b[2] * u - a[2] * y + s[2]
    s[2] = b[3] * u - a[3] * y


@nb.njit(cache=True, inline="always")
def siso_step(s, c, u):
    """:func:`siso_update` on scalars (the kernel keeps the state in registers).

    :param s: state (s0, s1, s2); its output before this tick's input is s0.
    :param c: coefficients (b1, b2, b3, a1, a2, a3).
    :returns: the new state tuple (same arithmetic, same order as :func:`siso_update`).
    """
    y = s[0]
    return (c[0] * u - c[3] * y + s[1], c[1] * u - c[4] * y + s[2], c[2] * u - c[5] * y)


@nb.njit(cache=True, inline="always")
def folded_first_state(s, c, v_amp, y, dh, kw, ky, kh):
    """New first state of a path with the charge circuit substituted (the kernel's folded form):
    ``b1·ũ + s1 − a1·s0 = kw·v_amp + ((s1 − a1·s0) − ky·y) − kh·dh`` with ``kw = b1·k_q``,
    ``ky = b1·k_y``, ``kh = kw·REF_GAIN·scale`` (``loop/kernel.py``) and ``dh`` the Preisach
    output minus its rest value; only one multiply and one subtract follow ``dh``."""
    return (kw * v_amp + ((s[1] - c[3] * s[0]) - ky * y)) - kh * dh


@nb.njit(cache=True, inline="always")
def siso_fold(s, c, u, s0):
    """:func:`siso_step` with the new first state ``s0`` computed by the caller (the
    kernel folds the charge circuit's constants into it, see ``loop/kernel.py``)."""
    y = s[0]
    return (s0, c[1] * u - c[4] * y + s[2], c[2] * u - c[5] * y)
