"""Sensing and actuation quantisation: NI PCI-6229 DAQ and Agilent 10705A/N1231A laser (ch. 2.2-2.3)."""

from __future__ import annotations

import numba as nb


def daq_lsb(bits: int, range_v: float) -> float:
    """Step of a bipolar converter over ±range_v [V]: 2·range / 2^bits (305 µV for 16 bit, ±10 V)."""
    return 2.0 * range_v / (2**bits)


@nb.njit(cache=True)
def quantize(x, lsb):
    """Round to the nearest multiple of ``lsb`` (mid-tread converter)."""
    return round(x / lsb) * lsb


@nb.njit(cache=True)
def daq_convert(x, lsb, range_v):
    """Quantise and clip to ±range_v; returns (value [V], 1.0 if clipped)."""
    hit = 0.0
    if x > range_v:
        x = range_v
        hit = 1.0
    elif x < -range_v:
        x = -range_v
        hit = 1.0
    return quantize(x, lsb), hit


@nb.njit(cache=True)
def laser_read(y_um, noise_um, resolution_um):
    """Interferometer reading [µm]: true position plus noise, in steps of the resolution."""
    return quantize(y_um + noise_um, resolution_um)
