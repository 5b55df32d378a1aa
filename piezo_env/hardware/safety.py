"""Safety for every backend: limits, NaN guard, watchdog, gain check, error growth, safe ramp.

Every command passes :meth:`Guard.command` and every sample :meth:`Guard.measurement`
before the real-time loop uses it. A violation ends the run: the loop ramps the outputs
from their last value to the safe state (0 V) over ``ramp_time_s`` and reports a
:class:`StopReason`. The checks:

============================ ======================================================= ===========
check                        rule                                                    on violation
============================ ======================================================= ===========
NaN/inf measurement          y0, y1 [µm], V_e0, V_e1 [V] finite                      trip ``nan_measurement``
NaN/inf command              u0, u1 [V] finite                                       trip ``nan_command``
amplifier range              ``u_min_v ≤ u ≤ u_max_v`` (default −2…10 V: the E-663's  clamp, trip ``amplifier_range``
                             −20…120 V over its gain 10, inside the DAQ's ±10 V)     (``trip_on_range``)
slew rate                    ``|u_k − u_{k−1}| ≤ slew_v_per_ms·Ts``                   limit and count (trip if
                                                                                     ``trip_on_slew``)
displacement                 ``|y0|, |y1| ≤ y_limit_um`` (default the 16 µm travel)  trip ``displacement_limit``
watchdog                     a sample within ``watchdog_periods`` periods of the     trip ``watchdog_stall``
                             previous one (wall clock)
error growth                 RMS of r − y0 over windows of ``growth_window`` ticks   trip ``error_growth``
                             grows ``growth_factor``× for ``growth_windows`` windows
                             in a row above ``growth_floor_um``, or ``|r − y0| >
                             error_limit_um``
oscillation                  closed loop: RMS of the 400 Hz high-passed error r − y   trip ``oscillation``
                             (either path) over ``osc_window`` ticks above
                             ``osc_floor_um`` + ``osc_allowance``·(held reference
                             curvature) and not decaying (≥ ``osc_sustain``× the
                             window before), near a stair edge for two windows:
                             :mod:`piezo_env.control.oscillation`
gains                        nominal closed-loop poles inside the unit circle         the gains never reach the
                             (:func:`piezo_env.stability.small_gain`), before use    actuator; trip ``unstable_gains``
============================ ======================================================= ===========

The oscillation detector stops a limit cycle within a few milliseconds of its onset, where
the range, slew and growth checks do not (a slew-limited limit cycle stays inside the range;
its error does not grow once it saturates). Thresholds and their reasons: docs/HARDWARE.md.

The slew limit is a limiter by default, not a trip: the stair reference's edges ask for
steps that a limiter should shape, and the twin's amplifier has a slew limit of its own.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from enum import Enum
from ..errors import PiezoLabError

__all__ = ["StopReason", "SafetyConfig", "Guard", "GainCheck", "UnstableGainsError", "check_gains"]


class StopReason(str, Enum):
    """Why a real-time run ended (``RunResult.reason``)."""

    COMPLETED = "completed"
    NAN_MEASUREMENT = "nan_measurement"
    NAN_COMMAND = "nan_command"
    AMPLIFIER_RANGE = "amplifier_range"
    SLEW_RATE = "slew_rate"
    DISPLACEMENT_LIMIT = "displacement_limit"
    WATCHDOG_STALL = "watchdog_stall"
    UNSTABLE_GAINS = "unstable_gains"
    ERROR_GROWTH = "error_growth"
    OSCILLATION = "oscillation"
    OVERRUN = "overrun"
    BACKEND_ERROR = "backend_error"

    def __str__(self) -> str:
        return self.value


#: the longest safe ramp to 0 V after a stop [s]
MAX_RAMP_TIME_S = 1.0


class UnstableGainsError(PiezoLabError, ValueError):
    """A gain set whose nominal closed loop is unstable (the message gives the spectral radius)."""


@dataclass
class SafetyConfig:
    """Limits of the safety layer (units in the names; DAQ-side volts).

    :param u_min_v, u_max_v: command range [V at the amplifier input].
    :param slew_v_per_ms: largest command change [V/ms] (0 disables).
    :param y_limit_um: displacement limit on |y0|, |y1| [µm].
    :param watchdog_periods: the longest gap between two samples [sample periods].
    :param ramp_time_s: ramp from the last output to the safe state [s].
    :param safe_v: the safe output [V] (0 V: the stage at rest).
    :param check_gains: check every gain set with :func:`check_gains` before it is applied.
    :param max_spectral_radius: largest accepted |closed-loop pole| (< 1).
    :param growth_window, growth_windows, growth_factor, growth_floor_um: online error-growth detector.
    :param error_limit_um: largest |r − y0| [µm] at any tick.
    :param trip_on_range, trip_on_slew: end the run on a range / slew violation (else clamp and count).
    :param oscillation: arm the oscillation detector in closed-loop runs (open loop has no feedback
        to oscillate: the detector is off there).
    :param osc_highpass_hz, osc_window, osc_floor_um, osc_allowance, osc_memory_ticks, osc_sustain: the
        detector's settings (:class:`piezo_env.control.oscillation.OscillationDetector`).
    """

    u_min_v: float = -2.0
    u_max_v: float = 10.0
    slew_v_per_ms: float = 5.0
    y_limit_um: float = 16.0
    watchdog_periods: int = 250
    ramp_time_s: float = 0.02
    safe_v: float = 0.0
    check_gains: bool = True
    max_spectral_radius: float = 1.0 - 1e-6
    growth_window: int = 50
    growth_windows: int = 4
    growth_factor: float = 1.5
    growth_floor_um: float = 0.05
    error_limit_um: float = 8.0
    trip_on_range: bool = True
    trip_on_slew: bool = False
    oscillation: bool = True
    osc_highpass_hz: float = 400.0
    osc_window: int = 40
    osc_floor_um: float = 0.05
    osc_allowance: float = 1.5
    osc_memory_ticks: float = 80.0
    osc_sustain: float = 0.9

    def __post_init__(self):
        for k, v in asdict(self).items():
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"safety.{k} = {v}: must be finite")
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"safety: u_min_v ({self.u_min_v}) must be below u_max_v ({self.u_max_v}) [V]")
        if not self.u_min_v <= self.safe_v <= self.u_max_v:
            raise ValueError(f"safety.safe_v = {self.safe_v} V lies outside the range [{self.u_min_v}, {self.u_max_v}] V")
        for k in ("y_limit_um", "ramp_time_s", "growth_factor", "growth_floor_um", "error_limit_um"):
            if getattr(self, k) <= 0:
                raise ValueError(f"safety.{k} = {getattr(self, k)}: must be positive")
        if self.ramp_time_s > MAX_RAMP_TIME_S:
            raise ValueError(f"safety.ramp_time_s = {self.ramp_time_s} s: at most {MAX_RAMP_TIME_S:g} s (after a "
                             "stop the outputs must reach the safe state promptly)")
        if self.slew_v_per_ms < 0:
            raise ValueError(f"safety.slew_v_per_ms = {self.slew_v_per_ms}: must be >= 0 (0 disables)")
        for k in ("osc_highpass_hz", "osc_floor_um", "osc_memory_ticks", "osc_sustain"):
            if getattr(self, k) <= 0:
                raise ValueError(f"safety.{k} = {getattr(self, k)}: must be positive")
        if self.osc_allowance < 0:
            raise ValueError(f"safety.osc_allowance = {self.osc_allowance}: must be >= 0")
        if not 2 <= int(self.osc_window) <= 5000:
            raise ValueError(f"safety.osc_window = {self.osc_window}: must be an integer number of ticks in 2..5000")
        for k in ("watchdog_periods", "growth_window", "growth_windows"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"safety.{k} = {getattr(self, k)}: must be an integer >= 1")
        if not 0 < self.max_spectral_radius <= 1:
            raise ValueError(f"safety.max_spectral_radius = {self.max_spectral_radius}: must be in (0, 1]")

    @classmethod
    def from_params(cls, params, **kw) -> "SafetyConfig":
        """Range from the amplifier (v_min, v_max over the gain, inside the DAQ span), the
        displacement limit from the travel (TwinParams)."""
        g = params["amplifier.gain"]
        rng = params["sensing.daq_range_v"]
        d = dict(u_min_v=max(params["amplifier.v_min"] / g, -rng), u_max_v=min(params["amplifier.v_max"] / g, rng),
                 y_limit_um=params["mechanics.travel_um"])
        d.update(kw)
        return cls(**d)


class Guard:
    """Per-tick checks of one run (plain floats; a few hundred ns per tick).

    :meth:`measurement` and :meth:`command` return a :class:`StopReason` or None; the
    command check also returns the limited command.
    """

    def __init__(self, cfg: SafetyConfig, sample_rate_hz: float):
        self.cfg = cfg
        self.slew_step_v = cfg.slew_v_per_ms * 1e3 / sample_rate_hz if cfg.slew_v_per_ms > 0 else math.inf
        self.prev = (cfg.safe_v, cfg.safe_v)
        self.counts = {"range_clamped": 0, "slew_limited": 0}
        # error growth: RMS per window
        self._n = 0
        self._s2 = 0.0
        self._last_rms = math.inf
        self._rising = 0
        self.osc = None
        if cfg.oscillation:
            from ..control.oscillation import OscillationDetector

            if not cfg.osc_highpass_hz < sample_rate_hz / 2:
                raise ValueError(f"safety.osc_highpass_hz = {cfg.osc_highpass_hz} Hz: must be below Nyquist "
                                 f"({sample_rate_hz / 2:g} Hz)")
            self.osc = OscillationDetector(cfg.osc_highpass_hz, cfg.osc_window, cfg.osc_floor_um, cfg.osc_allowance,
                                           cfg.osc_memory_ticks, cfg.osc_sustain, sample_rate_hz)
            # compile (or load) the detector now, before a session's clock runs: its first compile inside the
            # loop stalled an emulator run for seconds (its watchdog then ramped the outputs and the episode changed)
            self.osc.update(0.0, 0.0, 0.0)
            self.osc.reset()

    def reset(self) -> None:
        self.prev = (self.cfg.safe_v, self.cfg.safe_v)
        self._n, self._s2, self._last_rms, self._rising = 0, 0.0, math.inf, 0
        if self.osc is not None:
            self.osc.reset()

    def oscillation(self, r_um: float, y0_um: float, y1_um: float):
        """Feed a closed-loop tick (reference, laser readings [µm]); returns (OSCILLATION, message) when a
        sustained oscillation is detected, else (None, "")."""
        d = self.osc
        if d is None:
            return None, ""
        path = d.update(r_um, y0_um, y1_um)
        if not path:
            return None, ""
        c = self.cfg
        e = d.rms_um[path - 1]
        ep = d.previous_rms_um[path - 1]
        return StopReason.OSCILLATION, (
            f"sustained oscillation on path {'AB'[path - 1]}: RMS of the {c.osc_highpass_hz:g} Hz high-passed error over "
            f"{c.osc_window} ticks {1e3 * e:.1f} nm > {1e3 * d.threshold_um:.1f} nm (floor {1e3 * c.osc_floor_um:g} nm "
            f"+ reference allowance), {e / ep if ep > 0 else math.inf:.2f}x the window before (not decaying)")

    def measurement(self, y0, y1, ve0, ve1):
        if not (math.isfinite(y0) and math.isfinite(y1) and math.isfinite(ve0) and math.isfinite(ve1)):
            return StopReason.NAN_MEASUREMENT
        lim = self.cfg.y_limit_um
        if abs(y0) > lim or abs(y1) > lim:
            return StopReason.DISPLACEMENT_LIMIT
        return None

    def error(self, e_um: float):
        """Feed r − y0 [µm] of a closed-loop tick; returns ERROR_GROWTH when the error grows."""
        c = self.cfg
        if abs(e_um) > c.error_limit_um:
            return StopReason.ERROR_GROWTH
        self._s2 += e_um * e_um
        self._n += 1
        if self._n >= c.growth_window:
            rms = math.sqrt(self._s2 / self._n)
            self._n, self._s2 = 0, 0.0
            if rms > c.growth_floor_um and rms > c.growth_factor * self._last_rms:
                self._rising += 1
            else:
                self._rising = 0
            self._last_rms = rms
            if self._rising >= c.growth_windows:
                return StopReason.ERROR_GROWTH
        return None

    def command(self, u0, u1):
        """(u0, u1, reason): the command clamped to the range and slew-limited."""
        if not (math.isfinite(u0) and math.isfinite(u1)):
            return self.prev[0], self.prev[1], StopReason.NAN_COMMAND
        c = self.cfg
        reason = None
        if u0 < c.u_min_v or u0 > c.u_max_v or u1 < c.u_min_v or u1 > c.u_max_v:
            self.counts["range_clamped"] += 1
            u0 = min(max(u0, c.u_min_v), c.u_max_v)
            u1 = min(max(u1, c.u_min_v), c.u_max_v)
            if c.trip_on_range:
                reason = StopReason.AMPLIFIER_RANGE
        s = self.slew_step_v
        p0, p1 = self.prev
        if abs(u0 - p0) > s or abs(u1 - p1) > s:
            self.counts["slew_limited"] += 1
            u0 = min(max(u0, p0 - s), p0 + s)
            u1 = min(max(u1, p1 - s), p1 + s)
            if c.trip_on_slew and reason is None:
                reason = StopReason.SLEW_RATE
        self.prev = (u0, u1)
        return u0, u1, reason

    def ramp(self, u_from, n_ticks: int):
        """The safe ramp: n_ticks commands from ``u_from`` (exclusive) to safe_v (inclusive), linear.

        A generator (one command per tick, nothing held): the ramp is bounded by
        ``MAX_RAMP_TIME_S`` anyway, and a caller that stops early allocates nothing."""
        safe = self.cfg.safe_v
        n_ticks = max(int(n_ticks), 1)
        for i in range(1, n_ticks + 1):
            a = i / n_ticks
            yield (u_from[0] + a * (safe - u_from[0]), u_from[1] + a * (safe - u_from[1]))


@dataclass
class GainCheck:
    """Result of :func:`check_gains`."""

    ok: bool
    spectral_radius: float
    hinf: float
    robust: bool
    message: str


_CACHE: dict = {}


def check_gains(gains, params=None, max_spectral_radius: float = 1.0 - 1e-6) -> GainCheck:
    """Nominal stability of the linearised loop with these gains (``piezo_env.stability.small_gain``).

    A gain set passes if every closed-loop pole lies inside ``|z| < max_spectral_radius``.
    The small-gain figure ‖M‖∞ is reported (``robust``), not required: the published thesis
    gains have ‖M‖∞ ≥ 1 by the lower bound of docs/STABILITY.md. Results are cached per
    (gains, params digest).
    """
    from ..stability import small_gain

    key = (tuple(float(x) for x in gains.vector()), params.digest() if params is not None else None,
           float(max_spectral_radius))
    hit = _CACHE.get(key)
    if hit is not None:
        return hit
    sg = small_gain(gains, params, with_margins=False, n_grid=200)
    rho = float(sg["spectral_radius"])
    ok = bool(sg["stable"]) and rho < max_spectral_radius
    msg = (f"nominal closed loop stable, spectral radius {rho:.4f}, ‖M‖∞ = {sg['hinf']:.3g}" if ok else
           f"unstable gain set: closed-loop spectral radius {rho:.4f} >= {max_spectral_radius:g} "
           f"(gains {gains.as_dict()})")
    res = GainCheck(ok, rho, float(sg["hinf"]), bool(sg["robust"]), msg)
    if len(_CACHE) > 4096:
        _CACHE.clear()
    _CACHE[key] = res
    return res
