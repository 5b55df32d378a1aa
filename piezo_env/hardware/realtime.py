"""The real-time loop: the thesis controller against any backend at 5 kHz, safely, recorded.

Per sample clock (Fig. 2-15), in this order::

    sample (y0, y1, V_e0, V_e1) ── Guard.measurement (NaN, displacement) ──┐
    ControllerStepper.step(y0, y1, r)  (the kernel's compiled controller_tick)
    Guard.command (NaN, range, slew) ── Guard.error (growth) ── record row
    backend.exchange(u0, u1) → next sample          watchdog on the wall-clock gap
    late sample? overrun policy "hold" (count; the DAQ held the output) or "stop"

The loop does not pace itself: the clock belongs to the backend (the DAQ's sample clock on
NI hardware, the emulator's 5 kHz clock, :class:`~piezo_env.hardware.sim_backend.SimBackend`
with ``realtime=True``); an unclocked twin runs as fast as the loop goes.

Rows and flags: one row per sample clock. ``flag`` 0 = normal; 1 = this row's command
was written late (the output held the previous value for one period); 2 = a missed
clock: the loop never read this sample, the row repeats the last sample read and the
held command (excluded from the metrics); 3 = a row of the safe ramp after a stop.

Two entry points: :func:`run` (a whole reference, gain schedule allowed) and, for an
environment's decision period, :func:`open_session` + :func:`run_chunk`.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .backend import Backend, BackendTimeoutError, ConfigurationError, DependencyMissingError, HardwareError
from .safety import Guard, SafetyConfig, StopReason, check_gains

__all__ = ["RealtimeSession", "RunResult", "open_session", "run_chunk", "run", "gains_from_vector", "OVERRUN_POLICIES",
           "SIGNAL_NAMES", "FLAG_OK", "FLAG_LATE", "FLAG_MISSED", "FLAG_RAMP", "missed_clock_note"]

OVERRUN_POLICIES = ("hold", "stop")
FLAG_OK, FLAG_LATE, FLAG_MISSED, FLAG_RAMP = 0, 1, 2, 3
SIGNAL_NAMES = ("t", "r", "y0_meas", "y1_meas", "v_e0", "v_e1", "u0", "u1", "u_ctrl", "u_cmp0", "u_cmp1",
                "flag", "latency_us")
"""Columns of a run's signals: t [s], r [µm], laser readings [µm], V_e readings [V], DAQ
commands u0, u1 [V] after the safety layer, the controller's u_ctrl, u_cmp0, u_cmp1 [V],
the row flag, and the compute latency [µs] from receiving the sample to writing the command."""
_S = {n: i for i, n in enumerate(SIGNAL_NAMES)}
RECORD_COLUMNS = ("t", "u0", "y0", "u1", "y1", "ve0", "ve1", "r", "flag", "latency_us")
_REC_FROM = ("t", "u0", "y0_meas", "u1", "y1_meas", "v_e0", "v_e1", "r", "flag", "latency_us")
STOP_META = {"stop_reason": 24, "stop_tick": 12, "stop_message": 480}
"""Recording metadata filled in when the run ends (``pending`` in a killed run's ``.part``): the
:class:`~piezo_env.hardware.safety.StopReason`, the tick of the stop and its message."""


@dataclass
class RunResult:
    """A real-time run: signals (:data:`SIGNAL_NAMES`), metrics (``piezo_env.metrics`` names
    plus ``safety``), timing statistics and why it ended."""

    signals: dict
    metrics: dict
    timing: dict
    reason: StopReason
    message: str = ""
    recording: Path | None = None

    @property
    def ok(self) -> bool:
        return self.reason == StopReason.COMPLETED


def missed_clock_note(flags) -> str:
    """The note an ``oscillation`` stop gets when clocks were missed just before it ("" if none):
    the held command of missed clocks (flag 2: this process ran late) disturbs the loop, so the stop
    may come from the machine's load rather than from the gains."""
    n_miss = int(np.count_nonzero(np.asarray(flags) == FLAG_MISSED))
    if not n_miss:
        return ""
    return (f"; {n_miss} of the last {len(flags)} clocks were missed (flag 2: this process ran late and the DAQ "
            "held the command), so the loop may be disturbed by its own pauses rather than oscillating: run on "
            "an unloaded machine or raise the loop's priority")


def _accumulate(m, rows):
    """Add scored rows (float[n, len(SIGNAL_NAMES)]) to a piezo_env.metrics accumulator row, tick by
    tick with the kernel's accumulator (:func:`piezo_env.metrics.accumulate_rows`)."""
    from ..metrics import accumulate_rows

    if not len(rows):
        return
    c = [np.ascontiguousarray(rows[:, _S[k]]) for k in ("r", "y0_meas", "y1_meas", "u0", "u1")]
    accumulate_rows(m, *c)


class RealtimeSession:
    """One run of the controller on a backend, advanced chunk by chunk.

    :param backend: any :class:`~piezo_env.hardware.backend.Backend` (it is reset here).
    :param sim: a :class:`piezo_env.Simulator` for the controller's Preisach model and the
        stability check's plant (default: ``backend.sim`` if it has one, else the default twin).
    :param gains: initial gains (checked before use).
    :param safety: :class:`SafetyConfig` (default: from the twin's amplifier and travel).
    :param overrun: ``"hold"`` (a late sample is counted; the output held its last value,
        as the DAQ does) or ``"stop"`` (the first late sample ends the run, reason ``overrun``).
    :param record: path of a CSV recording (recording format v1, written chunk by chunk
        through :class:`~piezo_env.recording.RecordingWriter`), or None.
    :param overwrite: replace an existing recording.
    :param chunk_rows: rows per fsync'd chunk of the recording.
    :param meta: extra recording metadata.
    :param seed: a new noise seed for a simulated backend (ignored by hardware).
    :param open_loop: the recording has no ``r`` column (the recording format's ``r`` is the
        reference of a closed-loop run).
    """

    def __init__(self, backend: Backend, *, sim=None, gains=None, safety: SafetyConfig | None = None,
                 overrun: str = "hold", record: str | Path | None = None, overwrite: bool = False,
                 chunk_rows: int = 1000, meta: dict | None = None, seed: int | None = None,
                 open_loop: bool = False):
        from ..control.gains import Gains
        from ..loop.stepper import ControllerStepper

        if overrun not in OVERRUN_POLICIES:
            raise ValueError(f"overrun = {overrun!r}: must be one of {OVERRUN_POLICIES}")
        if sim is None:
            sim = getattr(backend, "sim", None)
        if sim is None:
            from ..simulator import Simulator

            sim = Simulator()
        self.backend = backend
        self.sim = sim
        self.params = sim.params
        self.safety = safety or SafetyConfig.from_params(self.params)
        self.guard = Guard(self.safety, backend.sample_rate_hz)
        self.overrun = overrun
        self.fs = backend.sample_rate_hz
        self._ts = 1.0 / self.fs
        self._period_ns = int(round(1e9 / self.fs))
        self._wd_ns = int(self.safety.watchdog_periods * self._period_ns)
        self.stopped = False
        self.reason = StopReason.COMPLETED
        self.message = ""
        self.tick = 0
        self._pending_miss = 0
        self._late_run = self._missed_run = 0
        self._chunk_acc = None
        self._last_row = np.zeros(len(SIGNAL_NAMES))
        self._lat = []
        self._gaps = []
        self._recorder = None
        self.recording = None
        self.gains = gains if gains is not None else Gains()
        chk = self._check(self.gains)
        self.stepper = ControllerStepper.from_simulator(sim, self.gains)
        self.stepper.step(0.0, 0.0, 0.0)  # compile (or load) the controller before the clock starts
        self.stepper.reset()
        from ..metrics import new_accumulators

        self._acc = new_accumulators(1)[0]
        _accumulate(new_accumulators(1)[0], np.zeros((1, len(SIGNAL_NAMES))))  # and the scoring, on a scratch row
        self._counts = {"daq_out_clip": 0, "daq_in_clip": 0, "travel_limit": 0}
        if record is not None:
            from ..recording import FORMAT, RecordingWriter

            md = {"format": FORMAT, "source": f"piezo-lab real-time loop, backend {backend.name}"}
            if getattr(backend, "stage", None) is None:  # the twin's constants; a foreign stage's are hidden
                md.update({"amplifier_gain": f"{self.params['amplifier.gain']:g}",
                           "c_e_uF": f"{self.params['charge.c_e_uF']:g}"})
            md.update({"axes": "2", "overrun": overrun, "gains": json.dumps(self.gains.as_dict()),
                       "params_digest": self.params.digest(), "flag": "0 ok, 1 late write, 2 missed clock, 3 safe ramp"})
            md.update({f"backend_{k}": str(v) for k, v in backend.describe().items()})
            md.update({k: str(v) for k, v in (meta or {}).items()})
            self._rec_cols = [(c, src) for c, src in zip(RECORD_COLUMNS, _REC_FROM) if not (open_loop and c == "r")]
            self._recorder = RecordingWriter(record, [c for c, _ in self._rec_cols], md, sample_rate_hz=self.fs,
                                             overwrite=overwrite, chunk_rows=chunk_rows, reserve=STOP_META)
            self.recording = Path(record)
        self._t_wall0 = time.perf_counter()
        if chk is not None and not chk.ok:
            self.stopped = True
            self.reason = StopReason.UNSTABLE_GAINS
            self.message = chk.message
            self._sample = None
            return
        try:
            self._sample = backend.reset(seed)
        except (ConfigurationError, DependencyMissingError):
            if self._recorder is not None:  # a user error before the first tick: leave no file behind
                self._recorder._abandon()
                self._recorder.part.unlink(missing_ok=True)
                self._recorder = None
            raise
        except HardwareError as e:
            self._sample = None
            self.stopped = True
            self.reason = StopReason.BACKEND_ERROR
            self.message = f"{type(e).__name__}: {e}"
            return
        self._t_recv = time.perf_counter_ns()

    # -- gains ---------------------------------------------------------------
    def _check(self, gains):
        if not self.safety.check_gains:
            return None
        return check_gains(gains, self.params, self.safety.max_spectral_radius)

    def set_gains(self, gains, _rows: list | None = None, _r: float = 0.0) -> bool:
        """Apply a gain set at the next tick if it passes the stability check; else stop
        safely (reason ``unstable_gains``): the gains never reach the actuator. Returns ok."""
        chk = self._check(gains)
        if chk is not None and not chk.ok:
            self._stop(StopReason.UNSTABLE_GAINS, chk.message, _rows, _r)
            return False
        self.gains = gains
        self.stepper.set_gains(gains)
        return True

    # -- stopping ------------------------------------------------------------
    def _stop(self, reason: StopReason, message: str = "", rows: list | None = None, r_last: float = 0.0):
        """Ramp the outputs to the safe state and end the run."""
        if self.stopped:
            return
        self.stopped = True
        self.reason = reason
        self.message = message or reason.value
        b = self.backend
        self._late_run = b.late_count
        self._missed_run = b.missed_count - self._pending_miss  # clocks missed past the last chunk have no row
        n = max(1, int(round(self.safety.ramp_time_s * self.fs)))
        u_last = b.last_output
        ramp_ok = not b.closed and reason is not StopReason.BACKEND_ERROR
        t = self.tick
        for u0, u1 in self.guard.ramp(u_last, n):
            if not ramp_ok:
                break
            try:
                s = b.exchange(u0, u1)
            except HardwareError:
                ramp_ok = False
                break
            if rows is not None:
                row = np.full(len(SIGNAL_NAMES), np.nan)
                row[_S["t"]], row[_S["r"]] = t * self._ts, r_last
                row[_S["y0_meas"]], row[_S["y1_meas"]], row[_S["v_e0"]], row[_S["v_e1"]] = s
                row[_S["u0"]], row[_S["u1"]] = u0, u1
                row[_S["u_ctrl"]] = row[_S["u_cmp0"]] = row[_S["u_cmp1"]] = 0.0
                row[_S["flag"]], row[_S["latency_us"]] = FLAG_RAMP, 0.0
                for k in ("y0_meas", "y1_meas", "v_e0", "v_e1"):  # a NaN sample must not break the file
                    if not math.isfinite(row[_S[k]]):
                        row[_S[k]] = 0.0
                rows.append(row)
            t += 1
        if not ramp_ok:
            b.safe_stop()

    # -- the loop ------------------------------------------------------------
    def run_chunk(self, reference, n_ticks: int | None = None, gains=None, mask=None, u_ff=None,
                  closed_loop: bool = True):
        """Advance ``n_ticks`` sample clocks with the reference values [µm] (one per tick).

        :param gains: a new gain set for this chunk (checked first), or None to keep.
        :param mask: uint8 per tick, 1 where the tick counts in the metrics (default all).
        :param u_ff: feed-forward command per tick [V] (added to the PI output), of both actuators, or
            float[n, 2]: one column per actuator (a per-axis open-loop drive).
        :param closed_loop: False for an open-loop voltage run (no error-growth check).
        :returns: (metrics of this chunk, signals of this chunk as ``{name: array}``).
        """
        r = np.ascontiguousarray(np.asarray(reference, dtype=float).ravel())
        n = r.size if n_ticks is None else int(n_ticks)
        if n < 0 or n > r.size:
            raise ValueError(f"n_ticks = {n_ticks}: the reference chunk has {r.size} samples")
        if not np.all(np.isfinite(r[:n])):
            raise ValueError("the reference contains NaN or inf")
        mk = np.ones(n, np.uint8) if mask is None else np.asarray(mask, dtype=np.uint8).ravel()[:n]
        ff = np.zeros(n) if u_ff is None else np.asarray(u_ff, dtype=float)
        if ff.ndim == 2:  # one column per actuator
            if ff.shape[1] != 2:
                raise ValueError(f"u_ff: expected {n} values or {n} rows of 2 (per actuator), got shape {ff.shape}")
            ff, ff1 = np.ascontiguousarray(ff[:n, 0]), np.ascontiguousarray(ff[:n, 1])
        else:
            ff = np.ascontiguousarray(ff.ravel()[:n])
            ff1 = ff
        if mk.size != n or ff.size != n or ff1.size != n:
            raise ValueError(f"mask and u_ff need {n} values")
        rows = np.zeros((n, len(SIGNAL_NAMES)))
        extra: list = []
        late0, missed0 = self.backend.late_count, self.backend.missed_count
        clamp0 = self.guard.counts["range_clamped"] + self.guard.counts["slew_limited"]
        if gains is not None and not self.stopped:
            self.set_gains(gains, extra, float(r[0]) if n else 0.0)
        i = 0
        if not self.stopped:
            i = self._loop(r, n, mk, ff, ff1, rows, extra, closed_loop)
        done = rows[:i]
        if extra:
            done = np.vstack([done, np.array(extra)])
        scored = done[(done[:, _S["flag"]] <= FLAG_LATE) & np.r_[mk[:i].astype(bool), np.zeros(len(extra), bool)]] \
            if len(done) else done
        from ..metrics import new_accumulators

        acc = new_accumulators(1)[0]
        _accumulate(acc, scored)
        _accumulate(self._acc, scored)
        counts = self._count(done)
        for k, v in counts.items():
            self._counts[k] += v
        self._chunk_acc = self._kernel_acc(acc, counts, i, clamp0)
        if self._recorder is not None and len(done):
            self._recorder.append({c: done[:, _S[s]] for c, s in self._rec_cols})
        metrics = self._metrics(acc, counts, ticks=i)
        metrics["timing"] = {"late": self.backend.late_count - late0, "missed": self.backend.missed_count - missed0}
        signals = {name: done[:, j].copy() for j, name in enumerate(SIGNAL_NAMES)}
        return metrics, signals

    def _loop(self, r, n, mk, ff, ff1, rows, extra, closed_loop):
        b, g, st = self.backend, self.guard, self.stepper
        clock = time.perf_counter_ns
        ts = self._ts
        wd = self._wd_ns
        stop_on_late = self.overrun == "stop"
        osc = g.osc is not None
        y0, y1, ve0, ve1 = self._sample
        t_recv = self._t_recv
        t_lat = clock()  # compute latency of the first tick from now (the chunk's bookkeeping is not compute)
        lat = np.zeros(n, np.int64)
        gaps = np.zeros(n, np.int64)
        reason, msg = None, ""
        i = 0
        flag_next = FLAG_OK
        miss = self._pending_miss
        while i < n:
            if miss:  # clocks the loop never read (carried over from the last chunk): held command, last sample
                row = rows[i]
                row[:] = self._last_row
                row[0] = self.tick * ts
                row[1] = r[i]
                row[11] = FLAG_MISSED
                row[12] = 0.0
                i += 1
                self.tick += 1
                miss -= 1
                continue
            rk = r[i]
            reason = g.measurement(y0, y1, ve0, ve1)
            if reason is not None:
                msg = f"tick {self.tick}: sample y0={y0}, y1={y1} µm, V_e=({ve0}, {ve1}) V"
                break
            u0, u1 = st.step(y0, y1, rk, ff[i], ff1[i])
            u0, u1, reason = g.command(u0, u1)
            if reason is not None:
                msg = f"tick {self.tick}: command ({u0:.4g}, {u1:.4g}) V"
                break
            if closed_loop:
                reason = g.error(rk - y0)
                if reason is not None:
                    msg = f"tick {self.tick}: error r - y0 = {rk - y0:.4g} µm growing or beyond {self.safety.error_limit_um} µm"
                    break
                if osc:
                    reason, msg = g.oscillation(rk, y0, y1)
                    if reason is not None:
                        msg = f"tick {self.tick}: {msg}"
                        msg += missed_clock_note(rows[max(0, i - 4 * int(self.safety.osc_window)):i, 11])
                        break
            row = rows[i]
            out = st._out
            row[0] = self.tick * ts
            row[1] = rk
            row[2], row[3], row[4], row[5] = y0, y1, ve0, ve1
            row[6], row[7] = u0, u1
            row[8], row[9], row[10] = out[2], out[3], out[4]
            row[11] = flag_next
            t_send = clock()
            row[12] = (t_send - t_lat) * 1e-3
            lat[i] = t_send - t_lat
            try:
                y0, y1, ve0, ve1 = b.exchange(u0, u1)
            except BackendTimeoutError as e:
                i += 1
                self.tick += 1
                reason, msg = StopReason.WATCHDOG_STALL, f"tick {self.tick}: {e}"
                break
            except HardwareError as e:
                i += 1
                self.tick += 1
                reason, msg = StopReason.BACKEND_ERROR, f"tick {self.tick}: {type(e).__name__}: {e}"
                break
            t_now = clock()
            gap = t_now - t_recv
            gaps[i] = gap
            t_recv = t_lat = t_now
            i += 1
            self.tick += 1
            # armed after the first exchange (a device's start-up), on clocked backends only: an unclocked
            # twin or foreign stage waits for the loop, so a wall-clock pause of this process (a loaded
            # machine) is no stall of the stage
            if gap > wd and self.tick > 1 and b.clocked:
                reason = StopReason.WATCHDOG_STALL
                msg = (f"tick {self.tick}: no sample for {gap * 1e-6:.2f} ms, more than {self.safety.watchdog_periods} "
                       f"periods ({wd * 1e-6:.2f} ms)")
                break
            flag_next = FLAG_OK
            if b.last_late:
                flag_next = FLAG_LATE
                if stop_on_late:
                    reason, msg = StopReason.OVERRUN, f"tick {self.tick}: late sample (overrun policy 'stop')"
                    break
                miss = b.last_missed
                self._last_row = rows[i - 1].copy()
        self._pending_miss = miss
        self._sample = (y0, y1, ve0, ve1)
        self._t_recv = t_recv
        self._lat.append(lat[:i][lat[:i] > 0])
        self._gaps.append(gaps[:i][gaps[:i] > 0])
        if reason is not None:
            self._stop(reason, msg, extra, float(r[min(i, n - 1)]) if n else 0.0)
        return i

    # -- the env's kernel-style interface ---------------------------------------
    def _kernel_acc(self, acc, counts, ticks, clamp0):
        """This chunk's accumulators in the kernel's layout (``piezo_env.layout`` M_*)."""
        from .. import layout as L

        m = acc.copy()
        m[L.M_AO_CLIP] = counts["daq_out_clip"]
        m[L.M_AI_CLIP] = counts["daq_in_clip"]
        m[L.M_TRAVEL] = counts["travel_limit"]
        m[L.M_AMP_HIT] = self.guard.counts["range_clamped"] + self.guard.counts["slew_limited"] - clamp0
        m[L.M_TICKS] = ticks
        if self.stopped and self.reason is not StopReason.COMPLETED:
            m[L.M_STATUS] = L.STATUS_DIVERGED
            m[L.M_STOP_TICK] = self.tick
        return m

    def advance_kernel(self, gain_vector, reference_chunk, mask_chunk=None, record: bool = False):
        """One decision period in the shape of ``piezo_env.envs.episode`` ``advance`` (n = 1 stage).

        :param gain_vector: float64[NG] or [1, NG] (``Gains.vector()`` layout; checked before use).
        :param reference_chunk: reference [µm] for this period (its length is the period).
        :returns: (accumulators float64[1, NM] of this chunk, ticks advanced int64[1], signals
            float64[1, n, NSIG] in ``layout.SIGNALS`` order or None). A safety stop sets
            ``M_STATUS`` to diverged and ``M_STOP_TICK``; :attr:`reason` says which stop.
            Hardware does not measure the plant's internal signals: y0, y1 are the laser
            readings, v_amp, u_h, u_p and u_remain are NaN.
        """
        from .. import layout as L

        g = gains_from_vector(gain_vector)
        same = np.array_equal(np.asarray(g.vector()), self.stepper.g)
        _m, sig = self.run_chunk(reference_chunk, None, gains=None if same else g, mask=mask_chunk)
        n = int(self._chunk_acc[L.M_TICKS])
        out = None
        if record:
            out = np.full((1, n, L.NSIG), np.nan)
            keep = sig["flag"] != FLAG_RAMP
            for name, src in (("r", "r"), ("y0", "y0_meas"), ("y1", "y1_meas"), ("y0_meas", "y0_meas"),
                              ("y1_meas", "y1_meas"), ("u_ctrl", "u_ctrl"), ("u0", "u0"), ("u1", "u1"),
                              ("u_cmp0", "u_cmp0"), ("u_cmp1", "u_cmp1"), ("v_e0", "v_e0"), ("v_e1", "v_e1")):
                out[0, :, L.SIG[name]] = sig[src][keep][:n]
        return self._chunk_acc[None].copy(), np.array([n], np.int64), out

    # -- metrics ---------------------------------------------------------------
    def _count(self, done) -> dict:
        if not len(done):
            return {"daq_out_clip": 0, "daq_in_clip": 0, "travel_limit": 0}
        p = self.params
        rng = p["sensing.daq_range_v"]
        lsb = 2 * rng / 2 ** p["sensing.daq_bits"]
        u = done[:, [_S["u0"], _S["u1"]]]
        ve = done[:, [_S["v_e0"], _S["v_e1"]]]
        y = done[:, [_S["y0_meas"], _S["y1_meas"]]]
        return {"daq_out_clip": int(np.sum((u > rng - lsb) | (u < -rng))),
                "daq_in_clip": int(np.sum((ve >= rng - lsb) | (ve <= -rng))),
                "travel_limit": int(np.sum(np.abs(y) > p["mechanics.travel_um"]))}

    def _metrics(self, acc, counts, ticks) -> dict:
        from ..metrics import summarize

        m = summarize(acc)
        m["counts"].update(counts)
        m["counts"]["amplifier_limit"] = self.guard.counts["range_clamped"] + self.guard.counts["slew_limited"]
        m["ticks"] = int(ticks)
        m["diverged"] = self.reason in (StopReason.ERROR_GROWTH, StopReason.DISPLACEMENT_LIMIT, StopReason.OSCILLATION)
        m["stop_tick"] = self.tick if self.stopped else None
        m["stopped"] = self.stopped
        m["reason"] = self.reason.value if self.stopped else "running"
        m["safety"] = dict(self.guard.counts)
        return m

    def timing(self) -> dict:
        """Late and missed samples and latency statistics of the whole run so far."""
        lat = np.concatenate(self._lat) if self._lat else np.zeros(0, np.int64)
        gaps = np.concatenate(self._gaps) if self._gaps else np.zeros(0, np.int64)
        wall = time.perf_counter() - self._t_wall0
        b = self.backend
        d = {"backend": b.name, "clocked": b.clocked, "ticks": int(self.tick), "late": int(b.late_count),
             "missed": int(b.missed_count), "wall_s": wall,
             "late_per_s": b.late_count / (self.tick * self._ts) if self.tick else 0.0,
             "late_in_run": int(self._late_run if self.stopped else b.late_count),
             "missed_in_run": int(self._missed_run if self.stopped else b.missed_count - self._pending_miss)}
        if lat.size:
            d.update(latency_max_us=float(lat.max() * 1e-3), latency_mean_us=float(lat.mean() * 1e-3),
                     latency_p99_us=float(np.percentile(lat, 99) * 1e-3))
        if gaps.size:
            dev = (gaps - self._period_ns) * 1e-3
            d.update(period_mean_us=float(gaps.mean() * 1e-3), jitter_std_us=float(dev.std()),
                     jitter_max_us=float(np.abs(dev).max()), gap_max_us=float(gaps.max() * 1e-3))
        return d

    def metrics(self) -> dict:
        """Metrics of the whole run so far (``piezo_env.metrics`` names, + safety, reason, timing)."""
        m = self._metrics(self._acc, dict(self._counts), self.tick)
        m["timing"] = self.timing()
        return m

    def close(self, *, close_backend: bool = False) -> dict:
        """End the run: ramp to the safe state if still running, finalise the recording
        (atomic rename), optionally close the backend. Returns :meth:`metrics`. Idempotent."""
        if not self.stopped:
            extra: list = []
            self._stop(StopReason.COMPLETED, "completed", extra, 0.0)
            if self._recorder is not None and extra:
                a = np.array(extra)
                self._recorder.append({c: a[:, _S[s]] for c, s in self._rec_cols})
        m = self.metrics()
        if self._recorder is not None:
            rec, self._recorder = self._recorder, None
            if rec.rows_appended:
                rec.fill("stop_reason", self.reason.value)
                rec.fill("stop_tick", self.tick)
                rec.fill("stop_message", self.message)
                rec.close()
            else:  # the run never ran (e.g. refused gains): no empty file
                rec._abandon()
                rec.part.unlink(missing_ok=True)
                self.recording = None
        if close_backend:
            self.backend.close()
        return m


def gains_from_vector(vec):
    """A :class:`~piezo_env.control.gains.Gains` from its kernel vector (float64[NG] or [1, NG])."""
    from ..control import gains as G

    v = np.asarray(vec, dtype=float).reshape(-1)
    if v.size != G.NG:
        raise ValueError(f"gain vector: expected {G.NG} values, got {v.size}")
    modes = {code: name for name, code in G.SYNC_MODES.items()}
    return G.Gains(kp=float(v[G.KP]), ki=float(v[G.KI]), beta_f=float(v[G.BETA_F]), k_a0=float(v[G.KA0]),
                   k_a1=float(v[G.KA1]), beta_f1=float(v[G.BETA_F1]), sync_kp=float(v[G.SYNC_KP]),
                   sync_ki=float(v[G.SYNC_KI]), compensation=bool(v[G.COMP_ON] != 0),
                   sync_mode=modes[int(v[G.SYNC_MODE])])


def open_session(backend: Backend, **kw) -> RealtimeSession:
    """A :class:`RealtimeSession` on ``backend`` (reset, first sample read); see its parameters."""
    return RealtimeSession(backend, **kw)


def run_chunk(backend: Backend, state: RealtimeSession, reference_chunk, gains=None, n_ticks: int | None = None,
              mask=None, u_ff=None):
    """Advance a session by ``n_ticks`` sample clocks: the call an environment's ``_advance`` makes.

    :param backend: the session's backend (checked).
    :param state: the :class:`RealtimeSession` from :func:`open_session`.
    :param reference_chunk: reference [µm] for these ticks.
    :param gains: :class:`~piezo_env.control.gains.Gains` for this chunk (checked before use;
        an unstable set ends the session with reason ``unstable_gains``), or None to keep.
    :returns: (metrics, signals); ``metrics["stopped"]`` and ``metrics["reason"]`` say
        whether the session ended (then the env should terminate).
    """
    if state.backend is not backend:
        raise ValueError("run_chunk: the session belongs to another backend")
    return state.run_chunk(reference_chunk, n_ticks, gains=gains, mask=mask, u_ff=u_ff)


def run(backend: Backend, reference, gains=None, *, sim=None, safety: SafetyConfig | None = None,
        overrun: str = "hold", record: str | Path | None = None, overwrite: bool = False,
        chunk_ticks: int = 1000, chunk_rows: int = 1000, close_backend: bool = False,
        meta: dict | None = None, seed: int | None = None, drive_axis: int | None = None) -> RunResult:
    """Run a whole reference (``piezo_env.references.Reference``) on a backend.

    A ``voltage`` reference runs open loop (no PI, no sync, the detector of oscillations off: no
    feedback): the reference is the command of both actuators, or with ``drive_axis`` (0 or 1)
    of that actuator only, the other at 0 V (the identification runs of ch. 4.3 and 5.2).

    :param gains: Gains or ``piezo_env.control.gains.GainSchedule`` (each segment checked).
    :param seed: a new noise seed for a simulated backend (see :meth:`Backend.reset`).
    :param chunk_ticks: ticks between two recording appends (the loop is paused for the
        write; on hardware this costs about a millisecond per 1000 rows, counted as late).
    """
    from ..control.gains import Gains, GainSchedule

    if abs(reference.sample_rate_hz - backend.sample_rate_hz) > 1e-9:
        raise ValueError(f"reference {reference.name} is sampled at {reference.sample_rate_hz:g} Hz, the backend at "
                         f"{backend.sample_rate_hz:g} Hz")
    sched = gains if isinstance(gains, GainSchedule) else GainSchedule.constant(gains or Gains())
    starts, _ = sched.arrays(reference.n)
    glist = list(sched.gains)
    closed = reference.kind != "voltage"
    if not closed:  # open loop, as Simulator.run: the reference is the command, no PI, no sync
        import dataclasses

        glist = [dataclasses.replace(g, kp=0.0, ki=0.0, sync_mode="off") for g in glist]
        r = np.zeros(reference.n)
        uff = np.asarray(reference.values, dtype=float)
        if drive_axis is not None:
            if drive_axis not in (0, 1):
                raise ValueError(f"drive_axis = {drive_axis!r}: must be 0 or 1 (or None: both actuators)")
            two = np.zeros((reference.n, 2))
            two[:, drive_axis] = uff
            uff = two
    elif drive_axis is not None:
        raise ValueError(f"drive_axis needs a voltage reference (open loop); {reference.name} is a position reference")
    else:
        r = np.asarray(reference.values, dtype=float)
        uff = np.zeros(reference.n)
    md = {"reference": reference.name, "loop": "closed" if closed else "open"}
    if drive_axis is not None:
        md["driven_axis"] = str(drive_axis)
    md.update(meta or {})
    sess = RealtimeSession(backend, sim=sim, gains=glist[0], safety=safety, overrun=overrun, record=record,
                           overwrite=overwrite, chunk_rows=chunk_rows, meta=md, seed=seed, open_loop=not closed)
    bounds = sorted(set(range(0, reference.n, max(1, int(chunk_ticks)))) | set(int(s) for s in starts))
    bounds.append(reference.n)
    parts = []
    seg = 0
    try:
        for a, bnd in zip(bounds[:-1], bounds[1:]):
            if sess.stopped:
                break
            g = None
            while seg + 1 < len(starts) and starts[seg + 1] <= a:
                seg += 1
                g = glist[seg]
            _m, s = sess.run_chunk(r[a:bnd], gains=g, mask=reference.mask[a:bnd], u_ff=uff[a:bnd],
                                   closed_loop=closed)
            parts.append(s)
        if not sess.stopped:
            extra: list = []
            sess._stop(StopReason.COMPLETED, "completed", extra, float(r[-1]) if reference.n else 0.0)
            if extra:
                a = np.array(extra)
                parts.append({name: a[:, j].copy() for j, name in enumerate(SIGNAL_NAMES)})
                if sess._recorder is not None:
                    sess._recorder.append({c: a[:, _S[s]] for c, s in sess._rec_cols})
    finally:
        metrics = sess.close(close_backend=close_backend)
    signals = {name: np.concatenate([p[name] for p in parts]) if parts else np.zeros(0) for name in SIGNAL_NAMES}
    return RunResult(signals, metrics, metrics["timing"], sess.reason, sess.message, sess.recording)
