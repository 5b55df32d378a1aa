"""Backends, the real-time loop, safety and recordings for running the controller on a stage.

* :mod:`.backend`: the :class:`Backend` interface (reset, exchange, close) and its errors;
* :mod:`.sim_backend`: the twin one tick at a time (:class:`SimBackend`);
* :mod:`.nidaq`: NI-DAQmx hardware (``nidaqmx``, imported lazily) with pluggable position sensors;
* :mod:`.foreign_backend`: a foreign stage (:mod:`piezo_env.foreign`) one tick at a time (:class:`ForeignBackend`);
* :mod:`.emulator`: the twin in a separate process behind a local socket, paced at 5 kHz;
* :mod:`.realtime`: the 5 kHz loop (:func:`run`, :func:`open_session`, :func:`run_chunk`);
* :mod:`.safety`: limits, NaN guard, watchdog, gain check, safe ramp (:class:`StopReason`).

See docs/HARDWARE.md. Importing this package imports no driver and compiles nothing.
"""

from .backend import (Backend, BackendClosedError, BackendTimeoutError, ChannelConfig, ConfigurationError,
                      DependencyMissingError, HardwareError, MissingChannelError, SampleRateError,
                      VendorLibraryMissingError)
from .safety import SafetyConfig, StopReason

__all__ = ["Backend", "ChannelConfig", "HardwareError", "ConfigurationError", "MissingChannelError",
           "SampleRateError", "DependencyMissingError", "VendorLibraryMissingError", "BackendClosedError",
           "BackendTimeoutError", "SafetyConfig", "StopReason", "ForeignBackend", "make_backend"]


def make_backend(kind: str, **kw) -> Backend:
    """``"sim"``, ``"sim-realtime"``, ``"foreign"``, ``"emulator"`` or ``"nidaqmx"`` → a backend (keyword options passed on)."""
    if kind == "sim":
        from .sim_backend import SimBackend

        return SimBackend(**kw)
    if kind == "sim-realtime":
        from .sim_backend import SimBackend

        return SimBackend(realtime=True, **kw)
    if kind == "foreign":
        from .foreign_backend import ForeignBackend

        return ForeignBackend(**kw)
    if kind == "emulator":
        from .emulator import EmulatorBackend

        return EmulatorBackend(**kw)
    if kind == "nidaqmx":
        from .nidaq import NidaqBackend

        return NidaqBackend(**kw)
    raise ConfigurationError(f"backend {kind!r}: must be one of sim, sim-realtime, foreign, emulator, nidaqmx")


def __getattr__(name):  # the foreign backend compiles the foreign plant: load it on demand
    if name == "ForeignBackend":
        from .foreign_backend import ForeignBackend

        return ForeignBackend
    raise AttributeError(name)
