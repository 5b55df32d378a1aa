"""The numba kernel against the plain-Python reference of the loop (piezo_env.loop.reference)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from piezo_env import GainSchedule, Gains, Simulator, TwinParams, references
from piezo_env.layout import SIGNALS
from piezo_env.loop.reference import quantize, reference_episode, reference_run
from piezo_env.metrics import summarize

N = 2000
RTOL = 1e-9
THESIS = Gains()  # Table 7-1, 30 Hz row, linearization + sync (stage 2)


def _rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(1e-12, float(np.max(np.abs(b)))))


def _assert_agree(sim: Simulator, ref, gains, seed: int = 0, n: int = N):
    kern = sim.run(ref, gains, seed=seed).signals
    pyref = reference_run(sim, ref, gains, seed=seed, n_ticks=n)
    assert set(pyref) == set(SIGNALS)
    errs = {name: _rel_err(kern[name][:n], pyref[name]) for name in SIGNALS}
    bad = {k: v for k, v in errs.items() if not v <= RTOL}
    assert not bad, f"kernel and reference differ (max|a-b|/max|b|): {bad}"
    return kern, pyref


def _schedule_every_100(n_total: int) -> GainSchedule:
    rng = np.random.default_rng(7)
    starts = list(range(0, min(n_total, N), 100))
    modes = ("stage2", "both", "off")
    gains = []
    for j, _ in enumerate(starts):
        gains.append(Gains(kp=0.9 * rng.uniform(0.3, 1.2), ki=0.215 * rng.uniform(0.3, 1.2),
                           beta_f=rng.uniform(0.6, 0.9), k_a0=rng.uniform(5, 15), k_a1=rng.uniform(5, 15),
                           beta_f1=rng.uniform(0.8, 0.97), sync_kp=rng.uniform(0, 0.3), sync_ki=rng.uniform(0, 0.03),
                           compensation=bool(j % 4 != 3), sync_mode=modes[j % 3]))
    return GainSchedule(starts, gains)


SINE30 = references.sine(30.0)

CASES = {
    "thesis_sine30_stage2": (None, SINE30, THESIS),
    "sync_both": (None, SINE30, dataclasses.replace(THESIS, sync_mode="both")),
    "compensation_off": (None, SINE30, dataclasses.replace(THESIS, compensation=False)),
    "stair": (None, references.stair(), THESIS),
    "extra_delay_2": ({"timing.extra_delay_samples": 2}, SINE30, THESIS),
    "slew_limit": ({"amplifier.slew_v_per_ms": 2.0}, SINE30, THESIS),
    "gain_schedule_100": (None, SINE30, _schedule_every_100(SINE30.n)),
    "low_gain_no_sync": (None, SINE30, Gains(kp=0.3, ki=0.05, sync_mode="off")),
    "table_hysteresis": ({"hysteresis.kind": "table"}, SINE30, THESIS),
    "open_loop_chirp": (None, references.chirp(), THESIS),
    "master_slave": (None, SINE30, dataclasses.replace(THESIS, sync_kp=0.3, sync_ki=0.3, sync_mode="master_slave")),
}


def test_charge_feedback_kernel_matches_reference():
    """The controller reads K·V_e + C instead of the laser (Chen et al.'s charge feedback)."""
    sim = Simulator(charge_feedback=(5.8, -0.01, 6.0, 0.01))
    _assert_agree(sim, SINE30, Gains(compensation=False, sync_mode="off"))
    _assert_agree(sim, SINE30, THESIS, seed=3, n=600)


@pytest.mark.parametrize("case", list(CASES))
def test_kernel_matches_reference(case):
    overrides, ref, gains = CASES[case]
    sim = Simulator(TwinParams(overrides) if overrides else None)
    kern, pyref = _assert_agree(sim, ref, gains)
    if case == "slew_limit":
        step = 2.0 * 1e3 * sim.ts
        dv = np.abs(np.diff(pyref["v_amp0"]))
        assert dv.max() == pytest.approx(step, rel=1e-9), "the slew limit was never reached"
        assert np.all(dv <= step * (1 + 1e-12))
    if case == "extra_delay_2":
        assert np.all(pyref["v_amp0"][:2] == 0.0)  # the FIFO starts with zeros
        assert reference_run(Simulator(), ref, gains, n_ticks=2)["v_amp0"][1] != 0.0


def test_metrics_match_reference():
    """The kernel's metric accumulators (masks, clips, hits) equal the reference's."""
    ref = dataclasses.replace(SINE30, values=SINE30.values[:N], mask=SINE30.mask[:N])
    sim = Simulator(TwinParams({"amplifier.slew_v_per_ms": 2.0}))
    for gains in (THESIS, Gains(kp=0.3, ki=0.05)):
        res = sim.run(ref, gains, seed=5)
        rr = reference_episode(sim, ref, gains, seed=5)
        assert rr.stop_tick == N
        assert summarize(rr.accumulators) == res.metrics


def test_rounding_half_even_matches_numba():
    from piezo_env.plant.sensing import quantize as quantize_nb

    xs = np.array([0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 3.5, 0.49999999999999994, 2.4999999999999996, 1e15 + 0.5])
    for x in xs:
        assert quantize(float(x), 1.0) == quantize_nb(float(x), 1.0) == float(round(float(x)))
    rng = np.random.default_rng(1)
    for x in rng.normal(0.0, 3.0, 2000):
        assert quantize(float(x), 3e-4) == quantize_nb(float(x), 3e-4)


def test_same_seed_is_bit_identical_and_seeds_differ():
    sim = Simulator()
    a = sim.run(SINE30, THESIS, seed=11)
    b = sim.run(SINE30, THESIS, seed=11)
    c = sim.run(SINE30, THESIS, seed=12)
    for name in SIGNALS:
        assert np.array_equal(a.signals[name], b.signals[name]), name
    assert a.metrics == b.metrics
    assert not np.array_equal(a.signals["y0_meas"], c.signals["y0_meas"])
    assert a.metrics["error_std_nm"] != c.metrics["error_std_nm"]
    # the reference too
    ra = reference_run(sim, SINE30, THESIS, seed=11, n_ticks=300)
    rb = reference_run(sim, SINE30, THESIS, seed=11, n_ticks=300)
    assert all(np.array_equal(ra[k], rb[k]) for k in SIGNALS)


def test_kernel_cache_is_not_older_than_its_sources():
    """Fail when numba's on-disk cache may hold a kernel compiled from older helpers: numba checks
    only the file of the jitted function, not the inlined helpers it calls (``make test`` clears
    the cache first, so this fails only on a stale local cache, with the fix in its message)."""
    from piezo_env.bench import numba_cache_stale_sources

    Simulator().run(references.sine(30.0, 0.01, warmup_s=0.0), THESIS)  # load the kernel
    stale = numba_cache_stale_sources()
    assert not stale, ("numba cache older than " + ", ".join(stale) + ": the kernel under test may be stale; "
                       "run `make clear-numba-cache` (or delete NUMBA_CACHE_DIR) and re-run")


@pytest.mark.parametrize("maxd", [3, 5, 128])
@pytest.mark.parametrize("kind", ["poly", "table"])
def test_reference_preisach_matches_numba_operator(maxd, kind):
    """The reference's list-based operator (incl. bounded-memory merges) equals preisach_run."""
    from piezo_env.hysteresis.everett import KIND_POLY, KIND_TABLE, tabulate
    from piezo_env.hysteresis.preisach import preisach_run
    from piezo_env.loop.reference import TurningPointPreisach, poly_everett, table_everett

    q = np.array([0.6, 0.02, -0.015, 0.001, -0.002, 0.0005, 0.0, 0.0, 0.0, 0.0])
    u_lo, u_hi = -2.0, 12.0
    rng = np.random.default_rng(maxd)
    u = np.concatenate([5.0 + np.cumsum(rng.normal(0.0, 0.3, 3000)), rng.uniform(-4.0, 14.0, 500)])
    if kind == "poly":
        P, k, table, h = poly_everett(q), KIND_POLY, np.zeros((1, 1)), 1.0
    else:
        table, h = tabulate(KIND_POLY, q, u_lo, u_hi, 33)
        P, k = table_everett(table, u_lo, h), KIND_TABLE
    op = TurningPointPreisach(P, u_lo, u_hi, maxd=maxd)
    got = np.array([op.step(float(x)) for x in u])
    want = preisach_run(u, k, q, table, u_lo, u_hi, h, maxd)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
