"""Backends, real-time loop, safety and crash-safe recordings (issue 5).

References: the whole-episode kernel (``Simulator.run``) for the per-tick plant, the loop
and the emulator (deterministic mode); a fake of the nidaqmx task API (below) for the
NI-DAQmx backend; subprocess + SIGKILL for the recordings. No assertion on timing: late
and missed samples are printed (``pytest -s``); the late-sample counter is tested with
an injected slow backend whose delays (1 ms) are five periods long.
"""

from __future__ import annotations

import enum
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
import types
import warnings
from pathlib import Path

import numpy as np
import pytest

from piezo_env import Simulator, references
from piezo_env.control.gains import Gains
from piezo_env.hardware import (Backend, BackendTimeoutError, DependencyMissingError, HardwareError,
                                MissingChannelError, SampleRateError, StopReason, VendorLibraryMissingError)
from piezo_env.hardware.realtime import FLAG_LATE, FLAG_MISSED, FLAG_OK, FLAG_RAMP, missed_clock_note, open_session, run, run_chunk
from piezo_env.hardware.safety import Guard, SafetyConfig, check_gains
from piezo_env.hardware.sim_backend import SimBackend, SimPlant
from piezo_env.recording import read_recording
from piezo_env.simulator import GainSchedule

ROOT = Path(__file__).resolve().parents[1]
NO_WD = 10**7
"""Watchdog [periods] for tests that must not depend on the machine's load (~33 min)."""


def safe(sim, **kw):
    """The default safety limits with the watchdog out of the way (tests never fail on timing)."""
    kw.setdefault("watchdog_periods", NO_WD)
    return SafetyConfig.from_params(sim.params, **kw)


@pytest.fixture(scope="module")
def sim():
    return Simulator()


@pytest.fixture(scope="module")
def sine(sim):
    ref = references.sine(30.0, 0.4)
    return ref, sim.run(ref, Gains(), seed=3)


def _ramped_to_zero(res, backend):
    s = res.signals
    ramp = s["flag"] == FLAG_RAMP
    assert ramp.sum() == 100  # 20 ms at 5 kHz
    assert s["u0"][-1] == 0.0 and s["u1"][-1] == 0.0
    assert backend.last_output == (0.0, 0.0)
    du = np.abs(np.diff(s["u0"][ramp]))
    assert du.max() <= abs(s["u0"][ramp][0]) / 99 + 1e-12  # linear, no jump to 0


# ------------------------------------------------------------------------------------------
# simulation backend


def test_per_tick_plant_matches_kernel(sim, sine):
    """Recorded commands of a kernel run, fed tick by tick: the same positions (≤ 1e-9 µm)."""
    ref, res = sine
    s = res.signals
    plant = SimPlant(sim, seed=3, n_ticks=ref.n)
    y0, y1, m0, m1, ve0 = [], [], [], [], []
    for k in range(ref.n):
        a = plant.read()
        t0, t1 = plant.true_position_um
        y0.append(t0), y1.append(t1), m0.append(a[0]), m1.append(a[1]), ve0.append(a[2])
        plant.write(s["u0"][k], s["u1"][k])
    for name, got in (("y0", y0), ("y1", y1), ("y0_meas", m0), ("y1_meas", m1), ("v_e0", ve0)):
        assert np.max(np.abs(np.array(got) - s[name])) <= 1e-9, name


def test_realtime_loop_on_sim_equals_kernel(sim, sine):
    ref, res = sine
    b = SimBackend(sim, seed=3, n_ticks=ref.n)
    out = run(b, ref, Gains(), safety=safe(sim))
    assert out.reason == StopReason.COMPLETED
    n = ref.n
    for name in ("u0", "u1", "y0_meas", "y1_meas", "v_e0", "u_ctrl"):
        assert np.max(np.abs(out.signals[name][:n] - res.signals[name])) <= 1e-9, name
    # the same laser readings, scored tick by tick with the kernel's accumulator (metrics_add):
    # the error statistics are the kernel's exactly
    for key in ("error_std_nm", "error_rms_nm", "error_mean_nm", "error_range_nm"):
        assert out.metrics[key] == res.metrics[key], key
    assert out.metrics["sync_std_nm"] == res.metrics["sync_std_nm"]
    _ramped_to_zero(out, b)  # a completed run also ends at 0 V


def test_gain_schedule_and_run_chunk_equal_kernel(sim):
    """run_chunk with new gains per chunk (an env's decision periods) = the kernel's GainSchedule."""
    ref = references.sine(60.0, 0.3)
    g1, g2 = Gains(k_a0=8.5, k_a1=8.3, beta_f1=0.9518), Gains(kp=0.7, ki=0.15, k_a0=5.0, k_a1=5.0)
    res = sim.run(ref, GainSchedule([0, 700], [g1, g2]), seed=1)
    b = SimBackend(sim, seed=1, n_ticks=ref.n)
    st = open_session(b, gains=g1, safety=safe(sim))
    m1, s1 = run_chunk(b, st, ref.values[:700], None, 700, mask=ref.mask[:700])
    m2, s2 = run_chunk(b, st, ref.values[700:], g2, ref.n - 700, mask=ref.mask[700:])
    total = st.close()
    assert not m1["stopped"] and m2["ticks"] == ref.n - 700
    u = np.r_[s1["u0"], s2["u0"]]
    assert np.max(np.abs(u - res.signals["u0"])) <= 1e-9
    assert total["error_std_nm"]["b"] == pytest.approx(res.metrics["error_std_nm"]["b"], rel=1e-9)
    assert total["reason"] == "completed"


def test_advance_kernel_matches_the_env_batch(sim):
    """The env's ``_advance`` contract: accumulators and signals equal the batch kernel's."""
    from piezo_env import layout as L
    from piezo_env.metrics import summarize

    ref = references.sine(30.0, 0.3)
    g1, g2 = Gains(), Gains(kp=0.8, k_a0=10.0, k_a1=10.0)
    res = sim.run(ref, GainSchedule([0, 600], [g1, g2]), seed=7)
    b = SimBackend(sim, seed=7, n_ticks=ref.n)
    st = open_session(b, gains=g1, safety=safe(sim))
    m1, t1, s1 = st.advance_kernel(g1.vector()[None], ref.values[:600], ref.mask[:600], record=True)
    m2, t2, s2 = st.advance_kernel(g2.vector(), ref.values[600:], ref.mask[600:], record=True)
    assert t1.tolist() == [600] and t2.tolist() == [ref.n - 600] and m1.shape == (1, L.NM)
    assert np.max(np.abs(np.r_[s1[0, :, L.SIG["u0"]], s2[0, :, L.SIG["u0"]]] - res.signals["u0"])) <= 1e-9
    both = m1[0].copy()
    for i in (L.M_N, L.M_SB, L.M_SB2):
        both[i] += m2[0, i]
    assert summarize(both)["error_std_nm"]["b"] == pytest.approx(res.metrics["error_std_nm"]["b"], rel=1e-9)
    assert m2[0, L.M_STATUS] == L.STATUS_OK
    m3, t3, _ = st.advance_kernel(Gains(kp=2.5).vector(), ref.values[:100])  # a tuner's unstable proposal
    assert m3[0, L.M_STATUS] == L.STATUS_DIVERGED and t3[0] == 0 and st.reason == StopReason.UNSTABLE_GAINS
    st.close()


# ------------------------------------------------------------------------------------------
# injected faults: late samples, stalls, NaN, limits, unstable gains


class Faulty(Backend):
    """Delegates to another backend and injects faults at given ticks."""

    def __init__(self, inner, *, sleep_every=0, sleep_s=0.0, stall_at=None, stall_s=0.0, nan_at=None,
                 timeout_at=None):
        super().__init__(inner.sample_rate_hz)
        self.inner, self.sim = inner, getattr(inner, "sim", None)
        self.clocked = inner.clocked
        self.name = "faulty-" + inner.name
        self.sleep_every, self.sleep_s, self.stall_at, self.stall_s = sleep_every, sleep_s, stall_at, stall_s
        self.nan_at, self.timeout_at, self.slow_ticks, self.k = nan_at, timeout_at, 0, 0

    def _open(self):
        self.inner.open()

    def _reset(self):
        self.k = 0
        return self.inner.reset()

    def _exchange(self, u0, u1):
        self.k += 1
        if self.sleep_every and self.k % self.sleep_every == 0:
            time.sleep(self.sleep_s)
            self.slow_ticks += 1
        if self.stall_at is not None and self.k == self.stall_at:
            time.sleep(self.stall_s)
        if self.timeout_at is not None and self.k == self.timeout_at:
            raise BackendTimeoutError("injected: no sample")
        out = self.inner.exchange(u0, u1)
        for a in ("last_late", "last_missed", "late_count", "missed_count", "tick"):
            setattr(self, a, getattr(self.inner, a))
        if self.nan_at is not None and self.k == self.nan_at:
            return (math.nan, out[1], out[2], out[3])
        return out

    def _close(self):
        self.inner.close()


def test_an_oscillation_stop_after_missed_clocks_says_so():
    """The stop message names missed clocks in the window before it (the loop's own pauses can look like an
    oscillation on a loaded machine), and adds nothing when every clock was read."""
    assert missed_clock_note(np.array([FLAG_OK, FLAG_LATE] * 40, float)) == ""
    note = missed_clock_note(np.array([FLAG_OK] * 150 + [FLAG_MISSED] * 7 + [FLAG_LATE] * 3, float))
    assert "7 of the last 160 clocks were missed" in note and "unloaded machine" in note


def test_late_sample_counter_with_slow_backend(sim):
    """A backend that sleeps 1 ms (5 periods) every 50th tick: each of those ticks is late and
    its passed clocks are missed; the flags in the signals agree with the counters."""
    ref = references.sine(30.0, 0.3)
    b = Faulty(SimBackend(sim, seed=0, n_ticks=ref.n, realtime=True), sleep_every=50, sleep_s=1e-3)
    out = run(b, ref, Gains(), safety=safe(sim))
    t = out.timing
    print(f"\nslow backend: {b.slow_ticks} slow ticks, late {t['late']}, missed {t['missed']}, "
          f"latency max {t.get('latency_max_us', 0):.0f} µs")
    assert out.reason == StopReason.COMPLETED
    assert t["late"] >= b.slow_ticks >= 10
    assert t["missed"] >= 3 * b.slow_ticks
    flags = out.signals["flag"][out.signals["flag"] != FLAG_RAMP]
    assert int((flags == FLAG_MISSED).sum()) == t["missed_in_run"] <= t["missed"]  # the ramp may miss some too
    assert len(flags) == ref.n


def test_overrun_stop_policy(sim):
    ref = references.sine(30.0, 0.3)
    b = Faulty(SimBackend(sim, seed=0, n_ticks=ref.n, realtime=True), sleep_every=200, sleep_s=2e-3)
    out = run(b, ref, Gains(), overrun="stop", safety=safe(sim))
    assert out.reason == StopReason.OVERRUN
    _ramped_to_zero(out, b)


def test_watchdog_stall(sim):
    ref = references.sine(30.0, 0.3)
    b = Faulty(SimBackend(sim, seed=0, n_ticks=ref.n, realtime=True), stall_at=300, stall_s=0.05)
    out = run(b, ref, Gains(), safety=safe(sim, watchdog_periods=100))
    assert out.reason == StopReason.WATCHDOG_STALL and "no sample for" in out.message
    _ramped_to_zero(out, b)
    # an unclocked twin waits for the loop: the same 50 ms pause of this process is no stall
    b1 = Faulty(SimBackend(sim, seed=0, n_ticks=ref.n), stall_at=300, stall_s=0.05)
    assert run(b1, ref, Gains(), safety=safe(sim, watchdog_periods=100)).reason == StopReason.COMPLETED
    b2 = Faulty(SimBackend(sim, seed=0, n_ticks=ref.n), timeout_at=300)  # watchdog off: only the timeout
    out2 = run(b2, ref, Gains(), safety=safe(sim))
    assert out2.reason == StopReason.WATCHDOG_STALL and "injected" in out2.message
    _ramped_to_zero(out2, b2)


def test_nan_measurement_stops_and_recording_stays_valid(sim, tmp_path):
    ref = references.sine(30.0, 0.3)
    b = Faulty(SimBackend(sim, seed=0, n_ticks=ref.n), nan_at=400)
    out = run(b, ref, Gains(), record=tmp_path / "nan.csv", safety=safe(sim))
    assert out.reason == StopReason.NAN_MEASUREMENT and "y0=nan" in out.message
    _ramped_to_zero(out, b)
    rec = read_recording(tmp_path / "nan.csv")  # finite everywhere: the NaN never reaches the file
    assert rec.n == len(out.signals["t"]) and rec["u0"][-1] == 0.0


def test_displacement_limit(sim):
    ref = references.sine(30.0, 0.3)  # 0 … 2.4 µm
    b = SimBackend(sim, seed=0, n_ticks=ref.n)
    out = run(b, ref, Gains(), safety=safe(sim, y_limit_um=1.5))
    assert out.reason == StopReason.DISPLACEMENT_LIMIT
    assert np.abs(out.signals["y0_meas"][out.signals["flag"] != FLAG_RAMP]).max() <= 1.5
    _ramped_to_zero(out, b)


def test_unstable_gains_never_reach_the_actuator(sim):
    ref = references.sine(30.0, 0.3)
    bad = Gains(kp=2.5)
    chk = check_gains(bad, sim.params)
    assert not chk.ok and chk.spectral_radius > 1 and "unstable" in chk.message
    assert check_gains(Gains(), sim.params).ok
    # proposed at the start: the backend is never driven
    b = SimBackend(sim, seed=0, n_ticks=ref.n)
    out = run(b, ref, bad, safety=safe(sim))
    assert out.reason == StopReason.UNSTABLE_GAINS and out.metrics["ticks"] == 0
    assert b.last_output == (0.0, 0.0)
    # proposed between two chunks (a tuner's step): refused, the run ramps down with the old gains
    b = SimBackend(sim, seed=0, n_ticks=ref.n)
    st = open_session(b, gains=Gains(), safety=safe(sim))
    run_chunk(b, st, ref.values[:500], None, 500)
    g_before = st.stepper.g.copy()
    m, s = run_chunk(b, st, ref.values[500:], bad, ref.n - 500)
    assert m["stopped"] and m["reason"] == "unstable_gains" and m["ticks"] == 0
    assert np.array_equal(st.stepper.g, g_before)
    assert s["u0"][-1] == 0.0 and (s["flag"] == FLAG_RAMP).all()
    st.close()


def test_growing_error_caught_online(sim):
    """With the pre-check off (a model that misjudged the gains), the detector ends the run."""
    ref = references.sine(30.0, 0.5)
    b = SimBackend(sim, seed=0, n_ticks=ref.n)
    out = run(b, ref, Gains(kp=2.5), safety=safe(sim, check_gains=False, oscillation=False))
    assert out.reason == StopReason.ERROR_GROWTH
    assert out.metrics["ticks"] < ref.n
    _ramped_to_zero(out, b)
    # the oscillation detector (on by default) sees the same instability earlier
    b = SimBackend(sim, seed=0, n_ticks=ref.n)
    osc = run(b, ref, Gains(kp=2.5), safety=safe(sim, check_gains=False))
    assert osc.reason == StopReason.OSCILLATION and osc.metrics["stop_tick"] < out.metrics["stop_tick"]
    _ramped_to_zero(osc, b)


def test_guard_command_limits():
    cfg = SafetyConfig(u_min_v=-2, u_max_v=10, slew_v_per_ms=5.0)
    g = Guard(cfg, 5000.0)
    assert g.command(math.nan, 0.0)[2] == StopReason.NAN_COMMAND
    u0, u1, r = g.command(0.5, 0.5)
    assert (u0, u1, r) == (0.5, 0.5, None)
    u0, u1, r = g.command(5.0, 0.5)  # slew: at most 1 V per 200 µs
    assert u0 == pytest.approx(1.5) and r is None and g.counts["slew_limited"] == 1
    assert g.command(11.0, 0.5)[2] == StopReason.AMPLIFIER_RANGE
    with pytest.raises(ValueError, match="u_min_v"):
        SafetyConfig(u_min_v=3, u_max_v=1)


# ------------------------------------------------------------------------------------------
# NI-DAQmx against a fake of the nidaqmx task API


class FakeDaqError(Exception):
    def __init__(self, message, error_code):
        super().__init__(message)
        self.error_code = error_code


class AcquisitionType(enum.Enum):
    CONTINUOUS = 10123
    FINITE = 10178
    HW_TIMED_SINGLE_POINT = 12522


class FakeBoard:
    """One board: channels, a 20 MHz timebase, and the twin behind the pins."""

    def __init__(self, sim, seed, n_ticks, *, name="Dev1", max_rate_hz=250e3, late_edges=(), scale=(1.6, 1.6)):
        self.name = name
        self.ai = {f"{name}/ai{i}" for i in range(8)}
        self.ao = {f"{name}/ao{i}" for i in range(2)}
        self.ctr = {f"{name}/ctr{i}" for i in range(2)}
        self.max_rate_hz = max_rate_hz
        self.plant = SimPlant(sim, seed, n_ticks)
        self.late_edges = set(late_edges)
        self.scale = scale
        self.pending = (0.0, 0.0)
        self.edge = -1
        self.sample = None
        self.tasks = []
        self.writes = 0

    def coerce(self, rate):
        rate = min(rate, self.max_rate_hz)
        return 20e6 / round(20e6 / rate)

    def clock(self):
        if self.edge >= 0:
            self.plant.write(*self.pending)
        self.edge += 1
        self.sample = self.plant.read()
        return self.edge in self.late_edges


def fake_nidaqmx(board: FakeBoard, wait_api: str = "task", status_at=None):
    """A module with the nidaqmx task API over ``board``. ``wait_api``: "task" (a
    ``Task.wait_for_next_sample_clock`` method, as a fork or a future release may have),
    "c" (only the C function through ``nidaqmx._lib.lib_importer.windll``, as the official
    package), or "none"."""
    mod = types.ModuleType("nidaqmx")
    mod.constants = types.SimpleNamespace(AcquisitionType=AcquisitionType,
                                          EncoderType=enum.Enum("EncoderType", "X_1 X_2 X_4"),
                                          LengthUnits=enum.Enum("LengthUnits", "METERS INCHES TICKS"))
    mod.errors = types.SimpleNamespace(DaqError=FakeDaqError)

    class Coll:
        def __init__(self, task, kind):
            self.task, self.kind = task, kind

        def _add(self, phys, valid, **kw):
            if phys not in valid:
                raise FakeDaqError(f"Physical channel specified does not exist on this device: {phys}", -200170)
            self.task.chans.append((self.kind, phys, kw))

        def add_ai_voltage_chan(self, physical_channel, name_to_assign_to_channel="", terminal_config=None,
                                min_val=-5.0, max_val=5.0, **kw):
            self._add(physical_channel, board.ai, min_val=min_val, max_val=max_val)

        def add_ao_voltage_chan(self, physical_channel, name_to_assign_to_channel="", min_val=-10.0, max_val=10.0,
                                **kw):
            self._add(physical_channel, board.ao, min_val=min_val, max_val=max_val)

        def add_ci_lin_encoder_chan(self, counter, name_to_assign_to_channel="", decoding_type=None, units=None,
                                    dist_per_pulse=0.001, initial_pos=0.0, **kw):
            self._add(counter, board.ctr, dist_per_pulse=dist_per_pulse)

    class Timing:
        def __init__(self):
            self.cfg = None
            self.samp_clk_rate = None

        def cfg_samp_clk_timing(self, rate, source="", active_edge=None, sample_mode=AcquisitionType.FINITE,
                                samps_per_chan=1000):
            self.cfg = dict(rate=rate, source=source, sample_mode=sample_mode)
            self.samp_clk_rate = board.coerce(rate)

    class Task:
        def __init__(self, new_task_name=""):
            self.chans, self.started, self.closed = [], False, False
            self.ai_channels, self.ao_channels, self.ci_channels = Coll(self, "ai"), Coll(self, "ao"), Coll(self, "ci")
            self.timing = Timing()
            self.realtime = types.SimpleNamespace(conv_late_errors_to_warnings=False)
            board.tasks.append(self)

        def _kind(self):
            return self.chans[0][0] if self.chans else None

        def start(self):
            assert self.timing.cfg is not None and self.timing.cfg["sample_mode"] is AcquisitionType.HW_TIMED_SINGLE_POINT
            self.started = True

        def stop(self):
            self.started = False

        def close(self):
            if self.closed:
                warnings.warn("task already closed")
            self.closed = True

        def write(self, data, auto_start=True, timeout=10.0):
            assert self._kind() == "ao" and len(data) == len(self.chans) == 2
            board.pending = (float(data[0]), float(data[1]))
            board.writes += 1
            return 1

        def _wait(self, timeout=10.0):
            assert self.started and self._kind() == "ai"
            return board.clock()

        def read(self, number_of_samples_per_channel=None, timeout=10.0):
            y0, y1, ve0, ve1 = board.sample
            if self._kind() == "ci":
                return (y0 if self.chans[0][1].endswith("0") else y1) * 1e-6  # metres
            vals = [ve0, ve1]
            if len(self.chans) == 4:
                vals += [y0 / board.scale[0], y1 / board.scale[1]]
            return vals

    if wait_api == "task":
        Task.wait_for_next_sample_clock = Task._wait
    elif wait_api == "c":
        tasks_by_handle = {}
        orig_init = Task.__init__

        def init(self, new_task_name=""):
            orig_init(self, new_task_name)
            self._handle = len(tasks_by_handle) + 1
            tasks_by_handle[self._handle] = self

        Task.__init__ = init

        def DAQmxWaitForNextSampleClock(handle, timeout, is_late_ref):  # noqa: N802 - the C name
            late = tasks_by_handle[handle]._wait(timeout)
            is_late_ref._obj.value = int(late)
            return (status_at or {}).get(board.edge, 0)

        mod._lib = types.SimpleNamespace(lib_importer=types.SimpleNamespace(
            windll=types.SimpleNamespace(DAQmxWaitForNextSampleClock=DAQmxWaitForNextSampleClock)))
    mod.Task = Task
    return mod


def test_nidaq_backend_against_fake_equals_kernel(sim, sine):
    from piezo_env.hardware.nidaq import AnalogPositionSensor, NidaqBackend

    ref, res = sine
    board = FakeBoard(sim, 3, ref.n)
    b = NidaqBackend("Dev1", sensor=AnalogPositionSensor(("ai2", "ai3"), (1.6, 1.6)), nidaqmx_module=fake_nidaqmx(board))
    out = run(b, ref, Gains(), safety=safe(sim), close_backend=True)
    assert out.reason == StopReason.COMPLETED
    n = ref.n
    assert np.max(np.abs(out.signals["u0"][:n] - res.signals["u0"])) <= 1e-9
    assert np.max(np.abs(out.signals["y1_meas"][:n] - res.signals["y1_meas"])) <= 1e-9
    ai, ao = board.tasks
    assert ai.timing.cfg["sample_mode"] is AcquisitionType.HW_TIMED_SINGLE_POINT and ai.timing.cfg["rate"] == 5000
    assert ao.timing.cfg["source"] == "/Dev1/ai/SampleClock"
    assert [c[1] for c in ai.chans] == ["Dev1/ai0", "Dev1/ai1", "Dev1/ai2", "Dev1/ai3"]
    assert board.pending == (0.0, 0.0) and ai.closed and ao.closed
    b.close()  # twice: no error, no "already closed" warning from the driver
    assert out.timing["late"] == 0


def test_nidaq_encoder_sensor_and_late_flags(sim):
    from piezo_env.hardware.nidaq import EncoderPositionSensor, NidaqBackend

    ref = references.sine(30.0, 0.2)
    res = sim.run(ref, Gains(), seed=2)
    board = FakeBoard(sim, 2, ref.n, late_edges={100, 200, 300})
    b = NidaqBackend("Dev1", sensor=EncoderPositionSensor(("ctr0", "ctr1"), 3e-4), nidaqmx_module=fake_nidaqmx(board))
    out = run(b, ref, Gains(), safety=safe(sim), close_backend=True)
    assert out.reason == StopReason.COMPLETED
    assert out.timing["late"] == 3  # wait_for_next_sample_clock's is_late result, counted
    assert np.max(np.abs(out.signals["u0"][:ref.n] - res.signals["u0"])) <= 1e-9
    assert [f for f in out.signals["flag"][:ref.n].nonzero()[0]] == [100, 200, 300]
    board2 = FakeBoard(sim, 2, ref.n, late_edges={150})
    b2 = NidaqBackend("Dev1", sensor=EncoderPositionSensor(), nidaqmx_module=fake_nidaqmx(board2))
    out2 = run(b2, ref, Gains(), overrun="stop", safety=safe(sim), close_backend=True)
    assert out2.reason == StopReason.OVERRUN and board2.pending == (0.0, 0.0)


def test_nidaq_wait_through_the_c_function(sim):
    """The official package has no Task.wait_for_next_sample_clock: the backend calls
    DAQmxWaitForNextSampleClock through the package's driver library; status codes count."""
    from piezo_env.hardware.nidaq import NidaqBackend

    ref = references.sine(30.0, 0.2)
    res = sim.run(ref, Gains(), seed=2)
    board = FakeBoard(sim, 2, ref.n, late_edges={50})
    mod = fake_nidaqmx(board, "c", status_at={120: 209801, 300: -209802})
    b = NidaqBackend("Dev1", nidaqmx_module=mod)
    out = run(b, ref, Gains(), safety=safe(sim), close_backend=True)
    assert out.reason == StopReason.COMPLETED
    assert out.timing["late"] == 3 and out.timing["missed"] == 1  # is_late, a late-write warning, missed clocks
    assert np.max(np.abs(out.signals["u0"][:50] - res.signals["u0"][:50])) <= 1e-9
    with pytest.raises(HardwareError, match="DAQmxWaitForNextSampleClock"):
        NidaqBackend("Dev1", nidaqmx_module=fake_nidaqmx(FakeBoard(sim, 0, 10), "none")).reset()


def test_nidaq_bad_configuration_named_errors(sim):
    from piezo_env.hardware.nidaq import AnalogPositionSensor, N1231ASensor, NidaqBackend

    board = FakeBoard(sim, 0, 10)
    with pytest.raises(MissingChannelError, match="Dev1/ai9"):
        NidaqBackend("Dev1", ai_ve=("ai0", "ai9"), nidaqmx_module=fake_nidaqmx(board)).reset()
    with pytest.raises(MissingChannelError, match="ai_ve"):
        NidaqBackend("Dev1", ai_ve=("ai0", ""), nidaqmx_module=fake_nidaqmx(board))
    with pytest.raises(MissingChannelError, match="Dev1/ao5"):
        NidaqBackend("Dev1", ao=("ao0", "ao5"), nidaqmx_module=fake_nidaqmx(board)).reset()
    with pytest.raises(MissingChannelError, match="ai12"):
        NidaqBackend("Dev1", sensor=AnalogPositionSensor(("ai2", "ai12")), nidaqmx_module=fake_nidaqmx(board)).reset()
    slow = FakeBoard(sim, 0, 10, max_rate_hz=4000)
    with pytest.raises(SampleRateError, match="4000 Hz"):
        NidaqBackend("Dev1", nidaqmx_module=fake_nidaqmx(slow)).reset()
    with pytest.raises(SampleRateError, match="4998.75"):  # 4999.3 Hz is not reachable from a 20 MHz timebase
        NidaqBackend("Dev1", sample_rate_hz=4999.3, nidaqmx_module=fake_nidaqmx(board)).reset()
    assert all(t.closed for t in board.tasks)  # every failed open released its tasks
    with pytest.raises(VendorLibraryMissingError, match="vendor library not installed"):
        NidaqBackend("Dev1", sensor=N1231ASensor(library="no_such_n1231a_binding"),
                     nidaqmx_module=fake_nidaqmx(board)).reset()
    try:
        import nidaqmx  # noqa: F401
    except ImportError:
        with pytest.raises(DependencyMissingError, match="pip install nidaqmx"):
            NidaqBackend("Dev1").reset()


# ------------------------------------------------------------------------------------------
# the emulator: a separate process at 5 kHz over a Unix socket


def test_emulator_wait_mode_equals_kernel(sim):
    """The deterministic clock: sockets, process, pacing for real, and the kernel's numbers."""
    from piezo_env.hardware.emulator import EmulatorBackend

    ref = references.sine(30.0, 1.0)
    res = sim.run(ref, Gains(), seed=4)
    b = EmulatorBackend(sim.params, seed=0, n_ticks=ref.n, mode="wait", watchdog_periods=NO_WD, timeout_s=60)
    out = run(b, ref, Gains(), safety=safe(sim), close_backend=True, seed=4)  # reseeded through the socket
    t = out.timing
    print(f"\nemulator (wait): {t['ticks']} ticks in {t['wall_s']:.2f} s, late {t['late']} "
          f"({t['late_per_s']:.0f}/s), jitter std {t.get('jitter_std_us', 0):.0f} µs, "
          f"latency p99 {t.get('latency_p99_us', 0):.0f} µs")
    assert out.reason == StopReason.COMPLETED
    assert np.max(np.abs(out.signals["u0"][:ref.n] - res.signals["u0"])) <= 1e-9
    assert np.max(np.abs(out.signals["y0_meas"][:ref.n] - res.signals["y0_meas"])) <= 1e-9
    assert out.metrics["error_std_nm"]["b"] == pytest.approx(res.metrics["error_std_nm"]["b"], rel=1e-9)
    assert b.proc is None and b.closed
    b.close()  # twice


def test_emulator_hold_mode_real_time(sim):
    """The hardware clock: late commands hold the output, unread samples are missed. Asserts
    the bookkeeping; the error against the kernel is printed with the late counts."""
    from piezo_env.hardware.emulator import EmulatorBackend

    ref = references.sine(30.0, 1.0)
    res = sim.run(ref, Gains(), seed=5)
    b = EmulatorBackend(sim.params, seed=5, n_ticks=ref.n, mode="hold", timeout_s=60, watchdog_periods=NO_WD)
    out = run(b, ref, Gains(), safety=safe(sim), close_backend=True)
    t, m = out.timing, out.metrics
    ratio = m["error_std_nm"]["b"] / res.metrics["error_std_nm"]["b"]
    print(f"\nemulator (hold): {out.reason.value} after {t['ticks']} ticks ({out.message}); "
          f"late {t['late']} ({t['late_per_s']:.0f}/s), missed {t['missed']}, "
          f"jitter std {t.get('jitter_std_us', 0):.0f} µs, max {t.get('jitter_max_us', 0):.0f} µs; "
          f"edge error {m['error_std_nm']['b']:.1f} nm vs kernel {res.metrics['error_std_nm']['b']:.1f} nm "
          f"(x{ratio:.2f})")
    # a loaded machine may degrade control enough for a safety stop; never a backend failure
    assert out.reason in (StopReason.COMPLETED, StopReason.ERROR_GROWTH, StopReason.AMPLIFIER_RANGE,
                          StopReason.DISPLACEMENT_LIMIT, StopReason.OSCILLATION), out.message
    flags = out.signals["flag"][out.signals["flag"] != FLAG_RAMP]
    assert len(flags) == t["ticks"] and int((flags == FLAG_MISSED).sum()) == t["missed_in_run"]
    assert int((flags == 1).sum()) <= t["late_in_run"]
    assert np.all(np.isfinite(out.signals["y0_meas"])) and out.signals["u0"][-1] == 0.0
    if t["late"] == 0:  # an idle machine: the loop is the kernel's
        assert ratio == pytest.approx(1.0, rel=1e-9)


def test_emulator_server_watchdog_ramps_a_silent_client_to_zero():
    """A client that stops sending commands (hung, not dead): the server ramps the stage to 0 V."""
    from piezo_env.hardware.emulator import EmulatorBackend

    b = EmulatorBackend(seed=0, mode="hold", watchdog_periods=50)
    try:
        b.reset()
        ys = [b.exchange(2.0, 2.0)[0] for _ in range(750)]
        # the largest of the last samples: a client starved for a moment on a loaded machine lets
        # the server's watchdog ramp for a few ticks, and the next command ends that ramp
        y_driven = max(ys[-100:])
        t_end = time.monotonic() + 0.3
        n_read = 0
        while time.monotonic() < t_end or n_read < 500:  # read samples, send nothing (>= 100 ms of clock)
            m = b._recv(10.0)
            n_read += 1
        assert y_driven > 1.0 and abs(m[2]) < 0.2 * y_driven
    finally:
        b.close()


# ------------------------------------------------------------------------------------------
# recordings


KILL_SCRIPT = textwrap.dedent("""
    import sys
    from piezo_env import references
    from piezo_env.control.gains import Gains
    from piezo_env.hardware.emulator import EmulatorBackend
    from piezo_env.hardware.realtime import run
    from piezo_env.hardware.safety import SafetyConfig
    from piezo_env.params import TwinParams
    ref = references.sine(30.0, 30.0)
    b = EmulatorBackend(seed=0, n_ticks=ref.n, mode="hold", timeout_s=60)
    b.open()
    print("server", b.proc.pid, flush=True)
    # the error-based stops off: on a loaded machine missed clocks can end the run early (the oscillation
    # detector sees the held command's transients), and this test is about the recording, not the safety
    out = run(b, ref, Gains(), record=sys.argv[1], chunk_ticks=500, chunk_rows=500,
              safety=SafetyConfig.from_params(TwinParams(), watchdog_periods=10**7, oscillation=False,
                                              growth_floor_um=1e6, error_limit_um=1e6))
    print("ended", out.reason, out.message, flush=True)
""")


def test_sigkill_leaves_every_completed_chunk(tmp_path):
    path = tmp_path / "killed.csv"
    part = Path(str(path) + ".part")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(path)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                         text=True)
    server = int(p.stdout.readline().split()[1])
    t_end = time.monotonic() + 120
    while time.monotonic() < t_end:  # wait for three fsync'd chunks
        if part.exists() and part.read_bytes().count(b"\n") >= 20 + 1500:
            break
        time.sleep(0.05)
    assert p.poll() is None, f"the run ended before it was killed: {p.stdout.read()}"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert p.returncode == -signal.SIGKILL
    assert not path.exists() and part.exists()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rec = read_recording(part)
    assert rec.n >= 1500 and rec.n % 500 == 0  # whole chunks only
    assert np.all(np.isfinite(rec["y0"])) and rec.meta["backend_backend"] == "emulator"
    assert np.allclose(np.diff(rec["t"]), 2e-4)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end:  # the emulator process ends when its client dies
        try:
            os.kill(server, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(server, signal.SIGKILL)
        pytest.fail("the emulator server outlived its killed client")


def test_recording_never_overwritten_and_atomic(sim, tmp_path):
    ref = references.sine(30.0, 0.2)
    path = tmp_path / "run.csv"
    out = run(SimBackend(sim, seed=0, n_ticks=ref.n), ref, Gains(), record=path, safety=safe(sim))
    assert out.recording == path and path.exists() and not Path(str(path) + ".part").exists()
    rec = read_recording(path)
    assert rec.n == len(out.signals["t"]) and rec.meta["reason"] if "reason" in rec.meta else True
    np.testing.assert_allclose(rec["u0"], out.signals["u0"], rtol=1e-8, atol=1e-12)
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite"):
        run(SimBackend(sim, seed=0, n_ticks=ref.n), ref, Gains(), record=path)
    assert path.read_bytes() == before
    run(SimBackend(sim, seed=1, n_ticks=ref.n), ref, Gains(), record=path, overwrite=True, safety=safe(sim))
    assert path.read_bytes() != before


# ------------------------------------------------------------------------------------------
# CLI


def test_cli_run(tmp_path, capsys):
    from piezo_env.cli import main

    g = tmp_path / "g.json"
    g.write_text(json.dumps({"kp": 0.9, "ki": 0.215}))
    rec = tmp_path / "r.csv"
    assert main(["run", "--backend", "sim", "--reference", "sine30", "--duration", "0.2", "--gains", str(g),
                 "--record", str(rec), "--watchdog", str(NO_WD)]) == 0
    out = capsys.readouterr().out
    assert "error std [nm]" in out and "late 0" in out and rec.exists()
    assert main(["run", "--backend", "sim", "--duration", "0.2", "--record", str(rec)]) == 2  # exists
    g.write_text(json.dumps({"kp": 2.5}))
    assert main(["run", "--backend", "sim", "--duration", "0.2", "--gains", str(g), "--watchdog", str(NO_WD)]) == 1  # unstable: refused
    assert "unstable_gains" in capsys.readouterr().out


def test_cli_run_open_loop_identification_signals(capsys):
    """``run --reference chirp|zigzag|ramp`` is an open-loop voltage run: the gain pre-check
    passes (Kp = Ki = 0 has nothing to destabilise) and the run completes."""
    from piezo_env.cli import main

    assert main(["run", "--backend", "sim", "--reference", "chirp", "--watchdog", str(NO_WD)]) == 0
    out = capsys.readouterr().out
    assert "ended: completed" in out
