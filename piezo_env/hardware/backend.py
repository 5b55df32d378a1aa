"""One backend interface for the real-time loop: the twin, NI-DAQmx hardware, the emulator.

A backend is the stage seen from the controller through one 200 µs sample clock (thesis
Fig. 2-15): at each clock edge it reads the four inputs (laser paths y0, y1 [µm] and the
charge-capacitor voltages V_e0, V_e1 [V]) and applies the latest two DAQ outputs u0, u1
[V, amplifier input]. The loop talks to it with two calls:

* :meth:`Backend.reset` brings the stage to rest, starts the clock and returns the first
  sample (tick 0);
* :meth:`Backend.exchange` writes this tick's command, waits for the next sample clock and
  returns the sample read there.

So ``exchange`` at tick k is the thesis's "write u_k, wait, read y_{k+1}"; the one-sample
read-compute-write delay is the z⁻¹ inside the twin's G (docs/MODEL.md).

Timing (clocked backends, whose clock runs whether or not the loop keeps up, like a DAQ
board in hardware-timed single-point mode): a command written after its clock edge is
*late*; the output register then holds the previous value for that period. Clock edges
that passed without the loop reading them are *missed*. After every ``exchange`` the
backend's :attr:`Backend.last_late` (bool) and :attr:`Backend.last_missed` (int) describe
that exchange; :attr:`Backend.late_count` and :attr:`Backend.missed_count` accumulate.
An unclocked backend (the twin at full speed) never reports either.

A failing backend raises (:class:`HardwareError` and subclasses); it never falls back
silently to a fake (Upkie's rule, shared/guides/STYLE.md).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from ..errors import PiezoLabError

__all__ = ["Backend", "ChannelConfig", "HardwareError", "ConfigurationError", "MissingChannelError",
           "SampleRateError", "DependencyMissingError", "VendorLibraryMissingError", "BackendClosedError",
           "BackendTimeoutError", "SAMPLE_RATE_HZ"]

SAMPLE_RATE_HZ = 5000.0
"""The thesis's loop rate [Hz] (ch. 2.3; 200 µs period)."""


class HardwareError(PiezoLabError, RuntimeError):
    """A backend failed (device, driver, emulator process, socket)."""


class ConfigurationError(HardwareError, ValueError):
    """A backend was configured wrongly; the message names the setting."""


class MissingChannelError(ConfigurationError):
    """A required channel is not configured or does not exist on the device."""


class SampleRateError(ConfigurationError):
    """The sample clock is not (or cannot be set to) the loop's rate."""


class DependencyMissingError(HardwareError, ImportError):
    """An optional driver package is not installed (e.g. ``nidaqmx``)."""


class VendorLibraryMissingError(DependencyMissingError):
    """A vendor library (e.g. Agilent/Keysight N1231A driver) is not installed."""


class BackendClosedError(HardwareError):
    """The backend was used after :meth:`Backend.close`."""


class BackendTimeoutError(HardwareError):
    """No sample arrived within the timeout (a stalled device or emulator)."""


@dataclass
class ChannelConfig:
    """Names of the channels a backend uses (physical names on hardware, labels in simulation).

    :param ao: the two analog outputs (u0, u1) [V, amplifier input], e.g. ``("Dev1/ao0", "Dev1/ao1")``.
    :param ai_ve: the two analog inputs of the charge-capacitor voltages V_e0, V_e1 [V].
    :param position: description of the position inputs y0, y1 [µm] (the sensor's channels).
    :param ao_range_v: output range of the DAQ [V] (the PCI-6229's ±10 V).
    :param ai_range_v: input range of the V_e channels [V].
    """

    ao: tuple[str, str] = ("sim/u0", "sim/u1")
    ai_ve: tuple[str, str] = ("sim/ve0", "sim/ve1")
    position: tuple[str, str] = ("sim/y0", "sim/y1")
    ao_range_v: tuple[float, float] = (-10.0, 10.0)
    ai_range_v: tuple[float, float] = (-10.0, 10.0)
    extra: dict = field(default_factory=dict)

    def validate(self) -> "ChannelConfig":
        for name in ("ao", "ai_ve", "position"):
            v = getattr(self, name)
            if len(v) != 2:
                raise MissingChannelError(f"channels.{name}: expected two channel names (axis 0, axis 1), got {v!r}")
            for i, c in enumerate(v):
                if not isinstance(c, str) or not c.strip():
                    raise MissingChannelError(f"channels.{name}[{i}] is missing (empty name); "
                                              f"every one of the 2 outputs and 4 inputs needs a channel")
        for name in ("ao_range_v", "ai_range_v"):
            lo, hi = getattr(self, name)
            if not (lo < hi):
                raise ConfigurationError(f"channels.{name} = {(lo, hi)}: need min < max [V]")
        return self


class Backend(ABC):
    """The stage behind one sample clock (see the module docstring for the timing model).

    Subclasses set :attr:`name`, :attr:`sample_rate_hz`, :attr:`channels` and :attr:`clocked`
    and implement :meth:`_reset`, :meth:`_exchange`, :meth:`_close` (and optionally
    :meth:`_open`, :meth:`_safe_stop`).
    """

    name: str = "backend"
    clocked: bool = False
    """True if :meth:`exchange` blocks on a sample clock that runs on its own (NI, emulator)."""

    def __init__(self, sample_rate_hz: float = SAMPLE_RATE_HZ, channels: ChannelConfig | None = None):
        sample_rate_hz = float(sample_rate_hz)
        if not (sample_rate_hz > 0 and sample_rate_hz < 1e6):
            raise SampleRateError(f"sample_rate_hz = {sample_rate_hz}: expected 0 < rate < 1 MHz (the loop runs at "
                                  f"{SAMPLE_RATE_HZ:g} Hz)")
        self.sample_rate_hz = sample_rate_hz
        self.channels = (channels or ChannelConfig()).validate()
        self.late_count = 0
        self.missed_count = 0
        self.last_late = False
        self.last_missed = 0
        self.last_output = (0.0, 0.0)
        """The last command written [V] (u0, u1)."""
        self.tick = 0
        """Index of the sample clock edge of the last returned sample."""
        self._opened = False
        self._closed = False

    @property
    def period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    # -- API ---------------------------------------------------------------
    def open(self) -> "Backend":
        """Acquire the device / start the emulator. Idempotent; :meth:`reset` calls it."""
        if self._closed:
            raise BackendClosedError(f"{self.name}: closed; make a new backend")
        if not self._opened:
            self._open()
            self._opened = True
        return self

    def reset(self, seed: int | None = None) -> tuple[float, float, float, float]:
        """Outputs to 0 V, stage at rest, clock (re)started; returns the sample of tick 0:
        ``(y0_um, y1_um, v_e0_v, v_e1_v)``.

        :param seed: a new noise seed for a simulated stage (twin, emulator); real hardware
            has no noise seed and ignores it.
        """
        self.open()
        if seed is not None:
            self._reseed(int(seed))
        self.late_count = self.missed_count = 0
        self.last_late, self.last_missed = False, 0
        self.last_output = (0.0, 0.0)
        self.tick = 0
        return self._reset()

    def exchange(self, u0_v: float, u1_v: float) -> tuple[float, float, float, float]:
        """Write (u0, u1) [V], wait for the next sample clock, return ``(y0_um, y1_um, v_e0_v, v_e1_v)``."""
        if self._closed:
            raise BackendClosedError(f"{self.name}: exchange after close")
        if not self._opened:
            raise HardwareError(f"{self.name}: call reset() before exchange()")
        self.last_output = (u0_v, u1_v)
        return self._exchange(u0_v, u1_v)

    def safe_stop(self) -> None:
        """Put both outputs at 0 V at once (the last resort after a failed ramp). Never raises."""
        try:
            if self._opened and not self._closed:
                self._safe_stop()
                self.last_output = (0.0, 0.0)
        except Exception:  # noqa: BLE001 - the last resort must not raise
            pass

    def close(self) -> None:
        """Release the device; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._opened:
            self._close()

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "Backend":
        return self.open()

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

    # -- to implement ------------------------------------------------------
    def _open(self) -> None:
        pass

    @abstractmethod
    def _reset(self) -> tuple[float, float, float, float]:
        ...

    @abstractmethod
    def _exchange(self, u0_v: float, u1_v: float) -> tuple[float, float, float, float]:
        ...

    def _safe_stop(self) -> None:
        self._exchange(0.0, 0.0)

    def _reseed(self, seed: int) -> None:
        pass

    @abstractmethod
    def _close(self) -> None:
        ...

    def describe(self) -> dict:
        """Name, rate and channels, for the recording's metadata and the CLI."""
        return {"backend": self.name, "sample_rate_hz": self.sample_rate_hz, "clocked": self.clocked,
                "ao": ",".join(self.channels.ao), "ai_ve": ",".join(self.channels.ai_ve),
                "position": ",".join(self.channels.position)}
