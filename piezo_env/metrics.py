"""Episode metrics (thesis ch. 7), from the kernel's accumulators.

Per laser path (A = y0 at the centre, B = y1 at the edge): the error ``e = r − y_meas``
std, RMS, mean and range in nm; the synchronisation error ``y0 − y1`` (std, range);
control effort (RMS DAQ command per axis, V); counts of DAQ output clipping, amplifier
range/slew hits, V_e input clipping and travel-limit hits.

What the thesis tables report: "Error Std." and "Error Range" of the tracking error
without naming the path. We compare them with the **edge path B**: the no-sync tables
(7-2…7-5, ranges up to +151 nm) only make sense for the edge, and with sync B is the worse
path, so B is the figure that bounds the whole stage (docs/MODEL.md). Path A is reported
beside it.

The accumulation itself is written once, here, for every compiled loop: :data:`MetricAcc` (a named
tuple of floats a loop keeps in registers), :func:`metrics_load`, :func:`metrics_tick` (every tick's
counts), :func:`metrics_add` (a scored tick) and :func:`metrics_store`, inlined into the kernel
(``loop/kernel.py``), the compared baselines' loop (``baselines/compared_loop.py``) and the foreign
closed loop (``foreign/closed_loop.py``); :func:`accumulate_rows` adds the scored rows of the real-time
loop (``hardware/realtime.py``) with the same :func:`metrics_add`, so its sums are the kernel's, in the
same order. The plain-Python reference (``loop/reference.py``) accumulates on its own, as the oracle.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numba as nb
import numpy as np

from .layout import (M_AI_CLIP, M_AMP_HIT, M_AO_CLIP, M_MAXA, M_MAXB, M_MAXS, M_MINA, M_MINB, M_MINS, M_N,
                          M_SA, M_SA2, M_SB, M_SB2, M_SS, M_SS2, M_STATUS, M_STOP_TICK, M_TICKS, M_TRAVEL, M_U0SQ,
                          M_U1SQ, NM, STATUS_OK)


def new_accumulators(n: int) -> np.ndarray:
    """float64[n, NM] accumulators in their empty state."""
    m = np.zeros((n, NM))
    for i in (M_MINA, M_MINB, M_MINS):
        m[:, i] = np.inf
    for i in (M_MAXA, M_MAXB, M_MAXS):
        m[:, i] = -np.inf
    return m


# ---- the one accumulator (numba; the kernel, baselines/compared_loop, foreign/closed_loop, hardware/realtime) ----

MetricAcc = namedtuple("MetricAcc", ["n", "sa", "sa2", "mina", "maxa", "sb", "sb2", "minb", "maxb",
                                     "ss", "ss2", "mins", "maxs", "u0sq", "u1sq",
                                     "ao_clip", "amp_hit", "ai_clip", "travel", "ticks"])
"""The accumulators of one stage carried through a compiled loop (the ``M_*`` slots of the layout except
``M_STATUS`` and ``M_STOP_TICK``, which a loop writes into the row itself when it stops): the number
of scored ticks; per error (path A ``r − y0_meas``, path B ``r − y1_meas``, sync ``y0_meas − y1_meas``,
µm) its sum [µm], sum of squares [µm²], min and max [µm]; the sums of u0², u1² [V²]; the counts of DAQ
output clips, amplifier limit hits, DAQ input clips, travel-limit ticks and ticks (as floats)."""


@nb.njit(cache=True, inline="always")
def metrics_load(m):
    """The :data:`MetricAcc` of an accumulator row ``m`` float64[NM]."""
    return MetricAcc(m[M_N], m[M_SA], m[M_SA2], m[M_MINA], m[M_MAXA], m[M_SB], m[M_SB2], m[M_MINB], m[M_MAXB],
                     m[M_SS], m[M_SS2], m[M_MINS], m[M_MAXS], m[M_U0SQ], m[M_U1SQ],
                     m[M_AO_CLIP], m[M_AMP_HIT], m[M_AI_CLIP], m[M_TRAVEL], m[M_TICKS])


@nb.njit(cache=True, inline="always")
def metrics_store(m, acc):
    """Write ``acc`` back into the row ``m`` (``M_STATUS``, ``M_STOP_TICK`` untouched)."""
    m[M_N], m[M_SA], m[M_SA2], m[M_MINA], m[M_MAXA] = acc.n, acc.sa, acc.sa2, acc.mina, acc.maxa
    m[M_SB], m[M_SB2], m[M_MINB], m[M_MAXB] = acc.sb, acc.sb2, acc.minb, acc.maxb
    m[M_SS], m[M_SS2], m[M_MINS], m[M_MAXS] = acc.ss, acc.ss2, acc.mins, acc.maxs
    m[M_U0SQ], m[M_U1SQ] = acc.u0sq, acc.u1sq
    m[M_AO_CLIP], m[M_AMP_HIT], m[M_AI_CLIP], m[M_TRAVEL], m[M_TICKS] = (acc.ao_clip, acc.amp_hit, acc.ai_clip,
                                                                         acc.travel, acc.ticks)


@nb.njit(cache=True, inline="always")
def metrics_tick(acc, ao_clip, amp_hit, ai_clip, travel_hit):
    """Count one tick: its DAQ output clips, amplifier limit hits, DAQ input clips (numbers) and
    whether the true position was beyond the travel (``travel_hit``)."""
    return MetricAcc(acc.n, acc.sa, acc.sa2, acc.mina, acc.maxa, acc.sb, acc.sb2, acc.minb, acc.maxb,
                     acc.ss, acc.ss2, acc.mins, acc.maxs, acc.u0sq, acc.u1sq,
                     acc.ao_clip + ao_clip, acc.amp_hit + (0.0 + amp_hit), acc.ai_clip + ai_clip,
                     acc.travel + 1.0 if travel_hit else acc.travel, acc.ticks + 1.0)


@nb.njit(cache=True, inline="always")
def metrics_add(acc, ea, eb, es, u0, u1):
    """Add one scored tick: the errors of path A ``ea``, path B ``eb``, the sync error ``es`` [µm] and the
    two DAQ commands ``u0``, ``u1`` [V]. Each sum in tick order, so every caller's sums are bit-equal."""
    return MetricAcc(acc.n + 1.0, acc.sa + ea, acc.sa2 + ea * ea, min(acc.mina, ea), max(acc.maxa, ea),
                     acc.sb + eb, acc.sb2 + eb * eb, min(acc.minb, eb), max(acc.maxb, eb),
                     acc.ss + es, acc.ss2 + es * es, min(acc.mins, es), max(acc.maxs, es),
                     acc.u0sq + u0 * u0, acc.u1sq + u1 * u1,
                     acc.ao_clip, acc.amp_hit, acc.ai_clip, acc.travel, acc.ticks)


@nb.njit(cache=True)
def accumulate_rows(m, r, y0m, y1m, u0, u1):
    """Add scored ticks given as arrays (reference, laser readings [µm], DAQ commands [V], one entry a tick)
    to the row ``m`` with :func:`metrics_add`, in order: the real-time loop's scoring, equal to the kernel's."""
    acc = metrics_load(m)
    for k in range(r.shape[0]):
        acc = metrics_add(acc, r[k] - y0m[k], r[k] - y1m[k], y0m[k] - y1m[k], u0[k], u1[k])
    metrics_store(m, acc)


def _same(x):
    return x


def _none_if_nan(x):
    return None if x != x else x


def _stats(n, s, s2, lo, hi, c=_same):
    if n == 0:
        return dict(std_nm=c(math.nan), rms_nm=c(math.nan), mean_nm=c(math.nan), range_nm=[c(math.nan), c(math.nan)])
    mean = s / n
    var = max(s2 / n - mean * mean, 0.0)
    return dict(std_nm=c(1e3 * math.sqrt(var)), rms_nm=c(1e3 * math.sqrt(s2 / n)), mean_nm=c(1e3 * mean),
                range_nm=[c(1e3 * lo), c(1e3 * hi)])


def summarize(m, nan_as_none: bool = False) -> dict:
    """Metrics dict of one stage's accumulator row ``m`` (float64[NM], or its ``tolist()``: the same
    numbers as Python floats, faster to index). ``nan_as_none``: every NaN statistic (a period
    without scored ticks, a diverged sum) is None, so that dicts of such periods compare equal
    (the envs' ``info``)."""
    c = _none_if_nan if nan_as_none else _same
    n = m[M_N]
    a = _stats(n, m[M_SA], m[M_SA2], m[M_MINA], m[M_MAXA], c)
    b = _stats(n, m[M_SB], m[M_SB2], m[M_MINB], m[M_MAXB], c)
    s = _stats(n, m[M_SS], m[M_SS2], m[M_MINS], m[M_MAXS], c)
    return {
        "error_std_nm": {"a": a["std_nm"], "b": b["std_nm"]},
        "error_rms_nm": {"a": a["rms_nm"], "b": b["rms_nm"]},
        "error_mean_nm": {"a": a["mean_nm"], "b": b["mean_nm"]},
        "error_range_nm": {"a": a["range_nm"], "b": b["range_nm"]},
        "sync_std_nm": s["std_nm"],
        "sync_range_nm": s["range_nm"],
        "effort_rms_v": {"u0": c(math.sqrt(m[M_U0SQ] / n) if n else math.nan),
                         "u1": c(math.sqrt(m[M_U1SQ] / n) if n else math.nan)},
        "counts": {"daq_out_clip": int(m[M_AO_CLIP]), "amplifier_limit": int(m[M_AMP_HIT]),
                   "daq_in_clip": int(m[M_AI_CLIP]), "travel_limit": int(m[M_TRAVEL])},
        "scored_ticks": int(n),
        "ticks": int(m[M_TICKS]),
        "diverged": bool(m[M_STATUS] != STATUS_OK),
        "stop_tick": int(m[M_STOP_TICK]) if m[M_STATUS] != STATUS_OK else None,
    }

