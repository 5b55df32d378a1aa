"""NI-DAQmx backend (the thesis's NI PCI-6229, ch. 2.3) through the official ``nidaqmx`` package.

Hardware-timed single-point I/O at 5 kHz, as in Fig. 2-15:

* one AI task with the two V_e channels (and the position channels of an analog sensor),
  ``timing.cfg_samp_clk_timing(rate, sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)``;
* one AO task with the two command channels, clocked by the AI task's sample clock
  (``source="/<dev>/ai/SampleClock"``), so a command written in period k is output at the
  next clock edge;
* per tick: ``ao.write([u0, u1])``, wait for the next sample clock (``is_late``),
  ``ai.read()``, then the position sensor.

Waiting for the sample clock. The C API has ``DAQmxWaitForNextSampleClock(task, timeout,
&isLate)``; the official Python package does **not** expose it on ``nidaqmx.Task`` (checked
in ni/nidaqmx-python: its library interpreter had an unused ``wait_for_next_sample_clock``
that was removed in 2023, PR #383; only the gRPC stubs keep ``WaitForNextSampleClock``).
The backend therefore uses, in this order: ``task.wait_for_next_sample_clock(timeout)``
if the installed package (a newer release or a fork) has it; else the C function through
the package's own loaded driver library (``nidaqmx._lib.lib_importer.windll``, the object
its interpreter calls ``DAQmxStartTask`` etc. through; a private module, so this may need
adjusting for a future release); else it raises :class:`HardwareError` naming the function.

``is_late`` True is a late sample; the late-sample codes ±209800/209801/209802 (read late,
write late, missed clocks; negative as errors, positive once converted to warnings with
``task.single_point.conv_late_errors_to_warnings`` where the package has that property)
are counted as late, the missed-clock one also as missed.

Position comes from a pluggable :class:`PositionSensor`: the thesis's Agilent N1231A
board through its vendor library (:class:`N1231ASensor`, an adapter that needs that
library), an analog input (:class:`AnalogPositionSensor`), or an encoder counter
(:class:`EncoderPositionSensor`).

``nidaqmx`` is imported when the backend opens, never at import of piezo_env; a missing
package raises :class:`~piezo_env.hardware.backend.DependencyMissingError`. Tests inject a
fake module (``nidaqmx_module=``) that mimics the task API.
"""

from __future__ import annotations

import importlib
import math
import warnings
from abc import ABC, abstractmethod

from .backend import (SAMPLE_RATE_HZ, Backend, BackendTimeoutError, ChannelConfig, ConfigurationError,
                      DependencyMissingError, HardwareError, MissingChannelError, SampleRateError,
                      VendorLibraryMissingError)

__all__ = ["NidaqBackend", "PositionSensor", "AnalogPositionSensor", "EncoderPositionSensor", "N1231ASensor",
           "import_nidaqmx", "make_sensor", "SENSORS"]

LATE_CODES = {209800: "read late", 209801: "write late", 209802: "missed sample clocks"}
"""Late-sample status codes (absolute values: errors are negative, warnings positive)."""
TIMEOUT_CODES = {-200284, -200474, -200560}
RATE_RTOL = 1e-6


def import_nidaqmx(module=None):
    """The ``nidaqmx`` module (or the injected one); a clear error when it is not installed."""
    if module is not None:
        return module
    try:
        return importlib.import_module("nidaqmx")
    except ImportError as e:
        raise DependencyMissingError(
            "the NI-DAQmx backend needs the 'nidaqmx' package and the NI-DAQmx driver: "
            "pip install nidaqmx (then 'python -m nidaqmx installdriver' on a supported OS); "
            f"import failed: {e}") from None


def _daq_error_code(exc) -> int | None:
    code = getattr(exc, "error_code", None)
    if code is None:
        code = getattr(exc, "code", None)
    return int(code) if isinstance(code, (int,)) else None


# ---------------------------------------------------------------------------------------------
# position sensors


class PositionSensor(ABC):
    """Where y0, y1 [µm] come from. The backend calls, in order: :meth:`configure` (add
    channels to the shared AI task, or make own tasks), :meth:`start`, then per tick
    :meth:`read` with the AI sample beyond the V_e channels, and :meth:`close`."""

    name = "sensor"
    n_ai = 0
    """Number of channels this sensor adds to the AI task (after V_e0, V_e1)."""

    def configure(self, nidaqmx, ai_task, device: str, rate_hz: float) -> None:
        pass

    def start(self) -> None:
        pass

    @abstractmethod
    def read(self, ai_extra) -> tuple[float, float]:
        """(y0_um, y1_um) at this clock; ``ai_extra`` are this sensor's AI values [V]."""

    def close(self) -> None:
        pass

    def channels(self) -> tuple[str, str]:
        return (f"{self.name}/y0", f"{self.name}/y1")


class AnalogPositionSensor(PositionSensor):
    """A displacement sensor with an analog output on two AI channels: y = scale·V + offset.

    :param channels: AI channels of y0, y1 (e.g. ``("ai2", "ai3")``, device prefix optional).
    :param scale_um_per_v: sensor gain [µm/V] per axis (e.g. a capacitive sensor's 1.6 µm/V).
    :param offset_um: position at 0 V [µm] per axis.
    :param range_v: AI range [V].
    """

    name = "analog"
    n_ai = 2

    def __init__(self, channels=("ai2", "ai3"), scale_um_per_v=(1.6, 1.6), offset_um=(0.0, 0.0),
                 range_v: float = 10.0):
        self.chans = tuple(channels)
        self.scale = tuple(float(s) for s in scale_um_per_v)
        self.offset = tuple(float(s) for s in offset_um)
        self.range_v = float(range_v)
        if len(self.chans) != 2 or any(not str(c).strip() for c in self.chans):
            raise MissingChannelError(f"analog position sensor: need two AI channels, got {channels!r}")
        if len(self.scale) != 2 or not all(math.isfinite(s) and s != 0 for s in self.scale):
            raise ConfigurationError(f"analog position sensor: scale_um_per_v {scale_um_per_v!r} must be two "
                                     "finite non-zero gains [µm/V]")
        self._dev = ""

    def configure(self, nidaqmx, ai_task, device, rate_hz):
        self._dev = device
        for c in self.chans:
            _add_chan(nidaqmx, ai_task.ai_channels.add_ai_voltage_chan, _phys(device, c), "position AI",
                      min_val=-self.range_v, max_val=self.range_v)

    def read(self, ai_extra):
        return (self.scale[0] * ai_extra[0] + self.offset[0], self.scale[1] * ai_extra[1] + self.offset[1])

    def channels(self):
        return tuple(_phys(self._dev, c) for c in self.chans) if self._dev else self.chans


class EncoderPositionSensor(PositionSensor):
    """A linear encoder (or an interferometer's quadrature output) on two counter inputs.

    Each counter gets its own task (``ci_channels.add_ci_lin_encoder_chan``, X4 decoding),
    hardware-timed single point on the AI sample clock, read once per tick.

    :param counters: counter channels of y0, y1 (e.g. ``("ctr0", "ctr1")``).
    :param um_per_count: resolution [µm per count] (0.3 nm = 3e-4 µm for the thesis's laser).
    """

    name = "encoder"

    def __init__(self, counters=("ctr0", "ctr1"), um_per_count: float = 3e-4):
        self.counters = tuple(counters)
        if len(self.counters) != 2 or any(not str(c).strip() for c in self.counters):
            raise MissingChannelError(f"encoder position sensor: need two counter channels, got {counters!r}")
        if not (math.isfinite(um_per_count) and um_per_count > 0):
            raise ConfigurationError(f"encoder: um_per_count = {um_per_count}: must be a positive resolution [µm]")
        self.um_per_count = float(um_per_count)
        self.tasks = []
        self._dev = ""

    def configure(self, nidaqmx, ai_task, device, rate_hz):
        from_consts = nidaqmx.constants
        self._dev = device
        for c in self.counters:
            t = nidaqmx.Task()
            self.tasks.append(t)
            _add_chan(nidaqmx, t.ci_channels.add_ci_lin_encoder_chan, _phys(device, c), "encoder counter",
                      decoding_type=from_consts.EncoderType.X_4, units=from_consts.LengthUnits.METERS,
                      dist_per_pulse=self.um_per_count * 1e-6, initial_pos=0.0)
            t.timing.cfg_samp_clk_timing(rate_hz, source=f"/{device}/ai/SampleClock",
                                         sample_mode=from_consts.AcquisitionType.HW_TIMED_SINGLE_POINT)

    def start(self):
        for t in self.tasks:
            t.start()

    def read(self, ai_extra):
        return (float(self.tasks[0].read()) * 1e6, float(self.tasks[1].read()) * 1e6)

    def close(self):
        for t in self.tasks:
            try:
                t.close()
            except Exception:  # noqa: BLE001
                pass
        self.tasks = []

    def channels(self):
        return tuple(_phys(self._dev, c) for c in self.counters) if self._dev else self.counters


class N1231ASensor(PositionSensor):
    """The thesis's Agilent (Keysight) N1231A PCI three-axis laser board (ch. 2.2, Fig. 2-15:
    ``N1231AGetRawPosVel``), through an adapter to its vendor library.

    The vendor library is not redistributable and not installed here; this adapter looks
    for a Python binding module (``library``, default ``"n1231a"``) exposing
    ``open(board) -> handle``, ``get_raw_position(handle, axis) -> counts`` and
    ``close(handle)``, and raises :class:`VendorLibraryMissingError` otherwise.

    :param axes: board axes of y0 (path A) and y1 (path B).
    :param um_per_count: position resolution [µm per count]: λ/1024 for a plane-mirror
        interferometer on the N1231A, 0.3 nm (Table 2-2).
    """

    name = "n1231a"

    def __init__(self, board: int = 0, axes=(1, 2), um_per_count: float = 3e-4, library: str = "n1231a"):
        self.board, self.axes, self.um_per_count, self.library = int(board), tuple(axes), float(um_per_count), library
        self.lib = None
        self.handle = None

    def configure(self, nidaqmx, ai_task, device, rate_hz):
        try:
            self.lib = importlib.import_module(self.library)
        except ImportError:
            raise VendorLibraryMissingError(
                f"N1231A laser board: vendor library not installed (no Python module {self.library!r} wrapping "
                "Keysight's N1231A driver; write a binding with open/get_raw_position/close, or choose "
                "--sensor analog|encoder)") from None
        self.handle = self.lib.open(self.board)

    def read(self, ai_extra):
        g = self.lib.get_raw_position
        return (g(self.handle, self.axes[0]) * self.um_per_count, g(self.handle, self.axes[1]) * self.um_per_count)

    def close(self):
        if self.lib is not None and self.handle is not None:
            try:
                self.lib.close(self.handle)
            finally:
                self.handle = None

    def channels(self):
        return (f"n1231a{self.board}/axis{self.axes[0]}", f"n1231a{self.board}/axis{self.axes[1]}")


SENSORS = {"analog": AnalogPositionSensor, "encoder": EncoderPositionSensor, "n1231a": N1231ASensor}


def make_sensor(kind: str, **kw) -> PositionSensor:
    if kind not in SENSORS:
        raise ConfigurationError(f"position sensor {kind!r}: must be one of {sorted(SENSORS)}")
    return SENSORS[kind](**kw)


def _phys(device: str, chan: str) -> str:
    chan = str(chan).strip()
    return chan if "/" in chan or not device else f"{device}/{chan}"


def _add_chan(nidaqmx, fn, phys: str, what: str, **kw):
    try:
        return fn(phys, **kw)
    except Exception as e:  # noqa: BLE001 - nidaqmx.errors.DaqError and friends
        if isinstance(e, getattr(nidaqmx.errors, "DaqError", ())):
            raise MissingChannelError(f"{what} channel {phys!r} cannot be created (missing on the device, or "
                                      f"misspelt): {e}") from None
        raise


# ---------------------------------------------------------------------------------------------
# the backend


class NidaqBackend(Backend):
    """Two AO (u0, u1), two AI (V_e0, V_e1) and a position sensor on an NI board at 5 kHz.

    :param device: the board's name in NI MAX (e.g. ``"Dev1"``).
    :param ao: AO channels of u0, u1 (``"ao0"`` or ``"Dev1/ao0"``).
    :param ai_ve: AI channels of V_e0, V_e1.
    :param sensor: a :class:`PositionSensor` (default: analog on ai2, ai3).
    :param sample_rate_hz: the loop rate [Hz]; the board's actual rate must match to 1e-6.
    :param ao_range_v, ai_range_v: ±range of the outputs and the V_e inputs [V].
    :param timeout_s: longest wait for a sample clock [s].
    :param nidaqmx_module: inject a module with the nidaqmx API (tests: a fake); default imports nidaqmx.
    """

    name = "nidaqmx"
    clocked = True

    def __init__(self, device: str = "Dev1", ao=("ao0", "ao1"), ai_ve=("ai0", "ai1"),
                 sensor: PositionSensor | None = None, *, sample_rate_hz: float = SAMPLE_RATE_HZ,
                 ao_range_v: float = 10.0, ai_range_v: float = 10.0, timeout_s: float = 1.0, nidaqmx_module=None):
        self.sensor = sensor if sensor is not None else AnalogPositionSensor()
        if not isinstance(self.sensor, PositionSensor):
            raise ConfigurationError(f"sensor must be a PositionSensor, got {type(sensor).__name__}")
        ao, ai_ve = tuple(ao or ()), tuple(ai_ve or ())
        for what, chans in (("ao", ao), ("ai_ve", ai_ve)):
            if len(chans) != 2 or any(c is None or not str(c).strip() for c in chans):
                raise MissingChannelError(f"NI-DAQmx {what}: need two channels (axis 0, axis 1), got {chans!r}")
        if not str(device).strip():
            raise ConfigurationError("NI-DAQmx: device name is empty (e.g. 'Dev1' from NI MAX)")
        self.device = str(device).strip()
        super().__init__(sample_rate_hz, ChannelConfig(tuple(_phys(self.device, c) for c in ao),
                                                       tuple(_phys(self.device, c) for c in ai_ve),
                                                       self.sensor.channels(), (-ao_range_v, ao_range_v),
                                                       (-ai_range_v, ai_range_v)))
        self.timeout_s = float(timeout_s)
        self._mod = nidaqmx_module
        self.nidaqmx = None
        self.ai = self.ao = None
        self._started = False

    def _open(self):
        nd = import_nidaqmx(self._mod)
        self.nidaqmx = nd
        HWTSP = nd.constants.AcquisitionType.HW_TIMED_SINGLE_POINT
        rate = self.sample_rate_hz
        try:
            self.ai = nd.Task()
            self.ao = nd.Task()
            lo, hi = self.channels.ai_range_v
            for c in self.channels.ai_ve:
                _add_chan(nd, self.ai.ai_channels.add_ai_voltage_chan, c, "V_e AI", min_val=lo, max_val=hi)
            self.sensor.configure(nd, self.ai, self.device, rate)
            lo, hi = self.channels.ao_range_v
            for c in self.channels.ao:
                _add_chan(nd, self.ao.ao_channels.add_ao_voltage_chan, c, "command AO", min_val=lo, max_val=hi)
            self.ai.timing.cfg_samp_clk_timing(rate, sample_mode=HWTSP)
            self.ao.timing.cfg_samp_clk_timing(rate, source=f"/{self.device}/ai/SampleClock", sample_mode=HWTSP)
            for t in (self.ai, self.ao):
                actual = float(t.timing.samp_clk_rate)
                if not math.isclose(actual, rate, rel_tol=RATE_RTOL):
                    raise SampleRateError(f"NI-DAQmx: the board runs the sample clock at {actual:g} Hz, not the "
                                          f"loop's {rate:g} Hz (the rate is not reachable from its timebase)")
                for attr in ("single_point", "realtime"):  # late errors -> warnings, where the package has it
                    rt = getattr(t, attr, None)
                    if rt is not None:
                        try:
                            rt.conv_late_errors_to_warnings = True
                        except Exception:  # noqa: BLE001 - not every device/driver has the property
                            pass
            self.channels.position = tuple(self.sensor.channels())
            self._wait_clock = self._resolve_wait()
        except BaseException:
            self._release()
            raise

    def _release(self):
        for t in (self.ao, self.ai):
            if t is not None:
                try:
                    t.close()
                except Exception:  # noqa: BLE001
                    pass
        self.ai = self.ao = None
        try:
            self.sensor.close()
        except Exception:  # noqa: BLE001
            pass
        self._started = False

    def _call(self, fn, *a, **kw):
        """Call the driver, mapping its errors: late codes counted, timeouts → BackendTimeoutError."""
        nd = self.nidaqmx
        try:
            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always")
                out = fn(*a, **kw)
            for x in w:
                code = getattr(x.message, "error_code", None)
                if isinstance(code, int) and abs(code) in LATE_CODES:
                    self._note_late(code)
            return out
        except Exception as e:  # noqa: BLE001
            if not isinstance(e, getattr(nd.errors, "DaqError", ())):
                raise
            code = _daq_error_code(e)
            if code is not None and abs(code) in LATE_CODES:
                self._note_late(code)
                return None
            if code in TIMEOUT_CODES:
                raise BackendTimeoutError(f"NI-DAQmx: no sample clock within {self.timeout_s} s ({e})") from None
            raise HardwareError(f"NI-DAQmx error {code}: {e}") from None

    def _note_late(self, code: int) -> None:
        self._late_flag = True
        if abs(code) == 209802:
            self._missed_flag = True

    def _resolve_wait(self):
        """A callable timeout_s -> is_late for the AI task (see the module docstring)."""
        fn = getattr(self.ai, "wait_for_next_sample_clock", None)
        if callable(fn):
            return lambda timeout: self._call(fn, timeout=timeout)
        try:
            lib_mod = getattr(self.nidaqmx, "_lib", None) or importlib.import_module(self.nidaqmx.__name__ + "._lib")
            lib = lib_mod.lib_importer
            c_func = lib.windll.DAQmxWaitForNextSampleClock
        except (ImportError, AttributeError) as e:
            raise HardwareError("NI-DAQmx: this nidaqmx package has no Task.wait_for_next_sample_clock and its "
                                f"driver library does not give DAQmxWaitForNextSampleClock ({e}); hardware-timed "
                                "single-point control needs it") from None
        import ctypes

        handle = getattr(self.ai, "_handle", None)
        th = getattr(lib, "task_handle", ctypes.c_void_p)
        if getattr(c_func, "argtypes", None) is None:
            try:
                c_func.argtypes = [th, ctypes.c_double, ctypes.POINTER(ctypes.c_uint32)]
            except (AttributeError, TypeError):
                pass
        flag = ctypes.c_uint32(0)
        ref = ctypes.byref(flag)

        def wait(timeout):
            flag.value = 0
            code = int(c_func(handle, float(timeout), ref))
            if code != 0 and abs(code) in LATE_CODES:
                self._note_late(code)
            elif code in TIMEOUT_CODES:
                raise BackendTimeoutError(f"NI-DAQmx: no sample clock within {self.timeout_s} s (status {code})")
            elif code < 0:
                raise HardwareError(f"NI-DAQmx: DAQmxWaitForNextSampleClock failed with status {code}")
            return bool(flag.value)

        return wait

    def _sample(self):
        data = self._call(self.ai.read)
        if data is None:
            raise HardwareError("NI-DAQmx: read failed after a late sample")
        data = list(data)
        n = 2 + self.sensor.n_ai
        if len(data) != n:
            raise HardwareError(f"NI-DAQmx: read {len(data)} AI values, expected {n}")
        y0, y1 = self.sensor.read(data[2:])
        return float(y0), float(y1), float(data[0]), float(data[1])

    def _wait(self):
        self._late_flag = self._missed_flag = False
        is_late = self._wait_clock(self.timeout_s)
        late = bool(is_late) or self._late_flag
        self.last_late = late
        self.last_missed = 1 if self._missed_flag else 0
        self.late_count += int(late)
        self.missed_count += self.last_missed

    def _reset(self):
        if not self._started:
            self._call(self.ao.write, [0.0, 0.0], auto_start=False)
            self.ao.start()
            self.sensor.start()
            self.ai.start()
            self._started = True
        else:
            self._call(self.ao.write, [0.0, 0.0])
        self._wait()
        self.late_count = self.missed_count = 0
        return self._sample()

    def _exchange(self, u0_v, u1_v):
        self._call(self.ao.write, [float(u0_v), float(u1_v)])
        self._wait()
        self.tick += 1 + self.last_missed
        return self._sample()

    def _safe_stop(self):
        try:
            self._call(self.ao.write, [0.0, 0.0])
        except HardwareError:
            pass

    def _close(self):
        if self.ao is not None and self._started:
            self._safe_stop()
        for t in (self.ai, self.ao):
            if t is not None and self._started:
                try:
                    t.stop()
                except Exception:  # noqa: BLE001
                    pass
        self._release()

    def describe(self) -> dict:
        d = super().describe()
        d.update({"device": self.device, "sensor": self.sensor.name})
        return d
