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
"""

from __future__ import annotations

import math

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


def _stats(n, s, s2, lo, hi):
    if n == 0:
        return dict(std_nm=math.nan, rms_nm=math.nan, mean_nm=math.nan, range_nm=[math.nan, math.nan])
    mean = s / n
    var = max(s2 / n - mean * mean, 0.0)
    return dict(std_nm=1e3 * math.sqrt(var), rms_nm=1e3 * math.sqrt(s2 / n), mean_nm=1e3 * mean,
                range_nm=[1e3 * lo, 1e3 * hi])


def summarize(m: np.ndarray) -> dict:
    """Metrics dict of one stage's accumulator row."""
    n = m[M_N]
    a = _stats(n, m[M_SA], m[M_SA2], m[M_MINA], m[M_MAXA])
    b = _stats(n, m[M_SB], m[M_SB2], m[M_MINB], m[M_MAXB])
    s = _stats(n, m[M_SS], m[M_SS2], m[M_MINS], m[M_MAXS])
    return {
        "error_std_nm": {"a": a["std_nm"], "b": b["std_nm"]},
        "error_rms_nm": {"a": a["rms_nm"], "b": b["rms_nm"]},
        "error_mean_nm": {"a": a["mean_nm"], "b": b["mean_nm"]},
        "error_range_nm": {"a": a["range_nm"], "b": b["range_nm"]},
        "sync_std_nm": s["std_nm"],
        "sync_range_nm": s["range_nm"],
        "effort_rms_v": {"u0": math.sqrt(m[M_U0SQ] / n) if n else math.nan,
                         "u1": math.sqrt(m[M_U1SQ] / n) if n else math.nan},
        "counts": {"daq_out_clip": int(m[M_AO_CLIP]), "amplifier_limit": int(m[M_AMP_HIT]),
                   "daq_in_clip": int(m[M_AI_CLIP]), "travel_limit": int(m[M_TRAVEL])},
        "scored_ticks": int(n),
        "ticks": int(m[M_TICKS]),
        "diverged": bool(m[M_STATUS] != STATUS_OK),
        "stop_tick": int(m[M_STOP_TICK]) if m[M_STATUS] != STATUS_OK else None,
    }

