"""The one metric accumulator of piezo_env/metrics.py (``metrics_add`` and friends), against
plain Python and NumPy."""

from __future__ import annotations

import math

import numpy as np

from piezo_env import layout as L
from piezo_env.metrics import accumulate_rows, new_accumulators, summarize


def _rows(seed, n):
    rng = np.random.default_rng(seed)
    r = 1.2 + 1.2 * np.sin(np.arange(n) * 0.013)
    y0 = r + rng.normal(0.0, 0.004, n)
    y1 = y0 + rng.normal(0.0, 0.003, n)
    u0, u1 = rng.normal(1.0, 0.5, n), rng.normal(1.0, 0.5, n)
    return r, y0, y1, u0, u1


def _plain(m, r, y0, y1, u0, u1):
    """The accumulation written out in plain Python floats, tick by tick."""
    m = [float(x) for x in m]
    for k in range(len(r)):
        ea, eb, es = float(r[k]) - float(y0[k]), float(r[k]) - float(y1[k]), float(y0[k]) - float(y1[k])
        m[L.M_N] += 1.0
        for e, s, s2, lo, hi in ((ea, L.M_SA, L.M_SA2, L.M_MINA, L.M_MAXA), (eb, L.M_SB, L.M_SB2, L.M_MINB, L.M_MAXB),
                                 (es, L.M_SS, L.M_SS2, L.M_MINS, L.M_MAXS)):
            m[s] += e
            m[s2] += e * e
            m[lo] = min(m[lo], e)
            m[hi] = max(m[hi], e)
        m[L.M_U0SQ] += float(u0[k]) * float(u0[k])
        m[L.M_U1SQ] += float(u1[k]) * float(u1[k])
    return np.array(m)


def test_accumulate_rows_equals_plain_python_bit_for_bit_and_continues_a_row():
    r, y0, y1, u0, u1 = _rows(0, 3001)
    m = new_accumulators(1)[0]
    accumulate_rows(m, r[:1000], y0[:1000], y1[:1000], u0[:1000], u1[:1000])   # two chunks on one row
    accumulate_rows(m, r[1000:], y0[1000:], y1[1000:], u0[1000:], u1[1000:])
    ref = _plain(new_accumulators(1)[0], r, y0, y1, u0, u1)
    assert np.array_equal(m, ref)
    # the counts and the stop slots are not the scoring's
    for i in (L.M_AO_CLIP, L.M_AMP_HIT, L.M_AI_CLIP, L.M_TRAVEL, L.M_TICKS, L.M_STATUS, L.M_STOP_TICK):
        assert m[i] == 0.0


def test_accumulated_statistics_equal_numpy():
    r, y0, y1, u0, u1 = _rows(1, 2000)
    m = new_accumulators(1)[0]
    accumulate_rows(m, r, y0, y1, u0, u1)
    s = summarize(m)
    eb = r - y1
    assert s["scored_ticks"] == 2000
    assert math.isclose(s["error_std_nm"]["b"], 1e3 * np.std(eb), rel_tol=1e-7)
    assert math.isclose(s["error_mean_nm"]["a"], 1e3 * np.mean(r - y0), rel_tol=1e-9)
    assert s["error_range_nm"]["b"] == [1e3 * eb.min(), 1e3 * eb.max()]
    assert math.isclose(s["sync_std_nm"], 1e3 * np.std(y0 - y1), rel_tol=1e-7)
    assert math.isclose(s["effort_rms_v"]["u1"], math.sqrt(np.mean(u1 ** 2)), rel_tol=1e-12)


def test_no_scored_rows_leave_the_row_empty():
    m = new_accumulators(1)[0]
    e = np.zeros(0)
    accumulate_rows(m, e, e, e, e, e)
    assert np.array_equal(m, new_accumulators(1)[0])
    assert math.isnan(summarize(m)["error_std_nm"]["a"])
