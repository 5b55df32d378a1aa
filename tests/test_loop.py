"""The loop: batch = single, the stepper runs the kernel's controller, bad inputs fail clearly."""

import numpy as np
import pytest

from piezo_env import GainError, GainSchedule, Gains, Simulator, references
from piezo_env.loop.stepper import ControllerStepper
from piezo_env.references import ReferenceError_


@pytest.fixture(scope="module")
def sim():
    return Simulator()


def test_batch_equals_single_runs(sim):
    refs = [references.sine(30, 0.2), references.sine(100, 0.2)]
    gains = [Gains(), Gains(k_a0=6.1, k_a1=5.8, beta_f1=0.8)]
    batch = sim.run_batch(refs, gains, [3, 4], record=True)
    for ref, g, sd, b in zip(refs, gains, [3, 4], batch):
        single = sim.run(ref, g, seed=sd)
        for k in single.signals:
            np.testing.assert_array_equal(single.signals[k], b.signals[k])
        assert single.metrics == b.metrics


def test_stepper_reproduces_the_kernel_commands(sim):
    """Feeding the kernel's own measurements to the per-tick API gives the kernel's commands exactly."""
    ref = references.sine(60, 0.15)
    g = Gains(k_a0=8.5, k_a1=8.3, beta_f1=0.9518)
    res = sim.run(ref, g, seed=2)
    st = ControllerStepper.from_simulator(sim, g)
    s = res.signals
    for k in range(ref.n):
        u0, u1 = st.step(s["y0_meas"][k], s["y1_meas"][k], s["r"][k])
        assert u0 == s["u0"][k] and u1 == s["u1"][k], k


def test_stepper_rejects_nan_measurement(sim):
    st = ControllerStepper.from_simulator(sim)
    with pytest.raises(ValueError, match="y0_um"):
        st.step(float("nan"), 0.0, 0.0)


def test_gain_schedule_changes_gains_between_ticks(sim):
    ref = references.sine(30, 0.2)
    sched = GainSchedule([0, 500], [Gains(), Gains(kp=0.5, ki=0.1)])
    a = sim.run(ref, sched, seed=0).signals["u_ctrl"]
    b = sim.run(ref, Gains(), seed=0).signals["u_ctrl"]
    np.testing.assert_array_equal(a[:500], b[:500])
    assert np.max(np.abs(a[500:] - b[500:])) > 1e-4
    with pytest.raises(GainError, match="starts"):
        sim.run(ref, GainSchedule([5], [Gains()]))


def test_bad_references_fail_with_a_named_error():
    with pytest.raises(ReferenceError_, match="sample 3"):
        references.from_array([0.0, 0.1, 0.2, np.nan, 0.3])
    with pytest.raises(ReferenceError_, match="nm"):
        references.from_array(np.linspace(0, 2400, 100))
    with pytest.raises(ReferenceError_, match="Nyquist"):
        references.sine(3000.0)
    with pytest.raises(ReferenceError_, match="unknown reference"):
        references.by_name("square")


def test_chirp_follows_eq_5_17():
    ref = references.chirp(prefilter_hz=None)
    t = ref.t
    k = (1000 / 0.5) ** (1 / 0.5)
    expected = 1.5 + 1.5 * np.sin(2 * np.pi * 0.5 * (k**t - 1) / np.log(k) + 1.5 * np.pi)
    np.testing.assert_allclose(ref.values, expected, atol=1e-12)
    assert ref.values.min() >= 0 and ref.values.max() <= 3.0
    filt = references.chirp()
    # the 300 Hz pre-filter (eq. 5.19) attenuates the 1 kHz end of the sweep, not the slow start
    assert np.ptp(filt.values[-50:]) < 0.5 * np.ptp(ref.values[-50:])
    assert np.allclose(filt.values[1000:1100], ref.values[1000:1100], atol=0.05)


def test_stair_levels_and_mask():
    ref = references.stair()
    assert ref.values.max() == pytest.approx(2.4) and ref.values[0] == 0
    edges = np.flatnonzero(np.diff(ref.values)) + 1
    for e in edges:
        assert ref.mask[e:e + 100].sum() == 0      # 20 ms settling excluded
        assert ref.mask[e + 100] == 1


def test_seeds_reproduce_and_differ(sim):
    ref = references.sine(30, 0.15)
    a = sim.run(ref, Gains(), seed=7).signals["y0_meas"]
    b = sim.run(ref, Gains(), seed=7).signals["y0_meas"]
    c = sim.run(ref, Gains(), seed=8).signals["y0_meas"]
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def test_open_loop_loss_is_a_hysteresis_loop_that_widens_with_frequency(sim):
    """Fig. 3-1: loops of u against u_remain widen from 10 to 200 Hz."""
    areas = []
    for f in (10.0, 200.0):
        res = sim.run(references.sine_voltage(f, 1.25, n_cycles=4), Gains(compensation=False, sync_mode="off"))
        m = res.reference.mask.astype(bool)
        u, up = res.signals["u0"][m], res.signals["u_remain0"][m]
        # loop area |∮ u_remain du| over the last (scored) cycle, by the trapezoid rule
        areas.append(float(np.sum(0.5 * (up[1:] + up[:-1]) * np.diff(u))))
    assert abs(areas[1]) > 1.5 * abs(areas[0])
