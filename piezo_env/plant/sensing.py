"""Sensing and actuation quantisation: NI PCI-6229 DAQ and Agilent 10705A/N1231A laser (ch. 2.2-2.3)."""

from __future__ import annotations

import math

import numba as nb
import numpy as np


def daq_lsb(bits: int, range_v: float) -> float:
    """Step of a bipolar converter over ±range_v [V]: 2·range / 2^bits (305 µV for 16 bit, ±10 V)."""
    return 2.0 * range_v / (2**bits)


# Per-tick helpers are inlined into the kernel and avoid operations that can raise (float
# "/" raises ZeroDivisionError in numba): both keep numba from adding reference counting
# to every call, which measured 4x slower.

_ROUND_MAGIC = 6755399441055744.0  # 1.5 · 2^52
_ROUND_LIMIT = 2251799813685248.0  # 2^51


@nb.njit(cache=True, inline="always")
def round_half_even(t):
    """``np.rint(t)`` bit for bit, in two additions instead of ``roundsd``.

    For ``|t| < 2^51``, ``t + 1.5·2^52`` lies in [2^52, 2^53), where the spacing of doubles
    is 1, so the addition itself rounds to the nearest integer, ties to even (1.5·2^52
    is even), and subtracting the constant again is exact.  ``copysign`` restores the
    sign of a zero result (``rint(−0.3) = −0.0``).  Larger magnitudes, ±inf and NaN take
    ``np.rint`` (a branch that the converters' bounded inputs never take).  Measured here: rint
    ≈ 2.8 ns of latency, the two additions ≈ 1.2 ns.
    """
    if abs(t) < _ROUND_LIMIT:
        r = math.copysign((t + _ROUND_MAGIC) - _ROUND_MAGIC, t)
    else:
        r = np.rint(t)
    return r


@nb.njit(cache=True, inline="always")
def quantize(x, lsb):
    """Round to the nearest multiple of ``lsb`` (mid-tread converter, ties to even).

    Multiplies by the reciprocal instead of dividing: in the kernel ``1 / lsb`` is loop
    invariant (hoisted by LLVM) and a division on the loop's serial dependency chain
    costs ~10 cycles more than a multiplication.  ``x · (1/lsb)`` differs from ``x / lsb``
    by at most an ulp, which changes the rounded code only within an ulp of a tie.
    The plain-Python reference uses the same arithmetic.
    """
    return round_half_even(x * np.divide(1.0, lsb)) * lsb


@nb.njit(cache=True, inline="always")
def daq_convert(x, lsb, range_v):
    """Clip to the converter's span and quantise; returns (value [V], 1.0 if clipped).

    A bipolar converter's codes run from −2^(bits−1) to 2^(bits−1) − 1, so the span is
    −range_v … range_v − lsb (−10 … +9.99969 V for 16 bit).
    """
    hit = 0.0
    if x > range_v - lsb:
        x = range_v - lsb
        hit = 1.0
    elif x < -range_v:
        x = -range_v
        hit = 1.0
    return quantize(x, lsb), hit


@nb.njit(cache=True, inline="always")
def daq_clipped(x, lsb, range_v):
    """1.0 if :func:`daq_convert` would clip ``x`` [V], else 0.0 (the clip count alone, for a
    reading whose value the loop does not use)."""
    return 1.0 if (x > range_v - lsb or x < -range_v) else 0.0


@nb.njit(cache=True, inline="always")
def laser_read(y_um, noise_um, resolution_um):
    """Interferometer reading [µm]: true position plus noise, in steps of the resolution."""
    return quantize(y_um + noise_um, resolution_um)
