"""Reference signals (thesis ch. 5 and 7). Positions in µm, voltages in V, time in s.

Each builder returns a :class:`Reference`: the samples at 5 kHz plus a ``mask`` of the
ticks that count in the metrics (warm-up and settling excluded, as documented per builder).

* :func:`sine` — ``1.2 + 1.2 sin(2π f t)`` µm (ch. 7). The phase starts at the bottom
  (−π/2) so the stage starts at rest; the first ``warmup_s`` are excluded.
* :func:`stair` — steps of 0.4 µm from 0 up to 2.4 µm and back (the sine's range; the
  thesis gives no step sizes), each held 0.1 s; 20 ms after each edge are excluded
  (the published stair range of about ±12 nm is the settled error).
* :func:`chirp` — the identification chirp of eq. 5.17 (0.5 → 1000 Hz in 0.5 s, 0 … 3 V),
  pre-filtered by L(s) = 2π·300/(s + 2π·300) (eq. 5.19), as a voltage.
* :func:`zigzag` — the slow identification zigzag of Fig. 5-1: rises to maxima 0.25, 0.5,
  … u_max V and falls back to 0 after each, at a constant rate (V/s); and
  :func:`triangle` for the constant-speed zigzags of Fig. 3-2.
* :func:`from_array` — any user array, validated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from .errors import PiezoLabError

FS_DEFAULT = 5000.0


class ReferenceError_(PiezoLabError, ValueError):
    """Invalid reference input; the message names the problem."""


@dataclass
class Reference:
    """A sampled reference.

    :param name: short identifier (e.g. ``sine30``).
    :param values: samples (µm for positions, V for voltages).
    :param mask: uint8, 1 where the tick counts in the metrics.
    :param kind: ``"position"`` (closed-loop reference r) or ``"voltage"`` (open-loop command).
    :param sample_rate_hz: sampling rate.
    :param freq_hz: the reference frequency if periodic, else 0 (0 also for the stair).
    """

    name: str
    values: np.ndarray
    mask: np.ndarray
    kind: str = "position"
    sample_rate_hz: float = FS_DEFAULT
    freq_hz: float = 0.0
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.values.shape[0])

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.n) / self.sample_rate_hz


def _n(duration_s: float, fs: float) -> int:
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ReferenceError_(f"duration_s = {duration_s}: must be a positive number of seconds")
    return int(round(duration_s * fs))


def sine(freq_hz: float, duration_s: float = 0.5, amplitude_um: float = 1.2, offset_um: float = 1.2,
         warmup_s: float = 0.1, fs: float = FS_DEFAULT) -> Reference:
    """``offset + amplitude·sin(2π f t − π/2)`` µm; the first ``warmup_s`` do not count."""
    if not (math.isfinite(freq_hz) and 0 < freq_hz < fs / 2):
        raise ReferenceError_(f"freq_hz = {freq_hz}: must be in (0, {fs / 2}) Hz (below Nyquist)")
    n = _n(duration_s, fs)
    t = np.arange(n) / fs
    r = offset_um + amplitude_um * np.sin(2 * np.pi * freq_hz * t - np.pi / 2)
    mask = (t >= warmup_s).astype(np.uint8)
    if not mask.any():
        raise ReferenceError_(f"warmup_s = {warmup_s} s leaves no sample of the {duration_s} s run to score")
    return Reference(f"sine{freq_hz:g}", r, mask, "position", fs, float(freq_hz),
                     {"amplitude_um": amplitude_um, "offset_um": offset_um, "warmup_s": warmup_s})


def stair(step_um: float = 0.4, n_steps: int = 6, hold_s: float = 0.1, settle_s: float = 0.02,
          fs: float = FS_DEFAULT) -> Reference:
    """Stair 0 → n_steps·step_um → 0 µm, each level held ``hold_s``; ``settle_s`` after each edge excluded."""
    if n_steps < 1 or not (step_um > 0) or not (hold_s > settle_s >= 0):
        raise ReferenceError_("stair: need n_steps >= 1, step_um > 0 and hold_s > settle_s >= 0")
    levels = np.concatenate([np.arange(n_steps + 1), np.arange(n_steps - 1, -1, -1)]) * step_um
    nh = int(round(hold_s * fs))
    ns = int(round(settle_s * fs))
    r = np.repeat(levels, nh)
    mask = np.tile(np.r_[np.zeros(ns, np.uint8), np.ones(nh - ns, np.uint8)], len(levels))
    mask[:nh] = 0  # the first level is the start at rest
    return Reference("stair", r, mask, "position", fs, 0.0,
                     {"step_um": step_um, "n_steps": n_steps, "hold_s": hold_s, "settle_s": settle_s})


def chirp(amplitude_v: float = 1.5, f0_hz: float = 0.5, f_end_hz: float = 1000.0, t_end_s: float = 0.5,
          prefilter_hz: float | None = 300.0, fs: float = FS_DEFAULT) -> Reference:
    """Eq. 5.15-5.19: ``A + A sin(2π f0 (k^t − 1)/ln k + 1.5π)``, k = (f_end/f0)^(1/t_end), V."""
    n = _n(t_end_s, fs)
    t = np.arange(n) / fs
    k = (f_end_hz / f0_hz) ** (1.0 / t_end_s)
    u = amplitude_v + amplitude_v * np.sin(2 * np.pi * f0_hz * (k**t - 1) / np.log(k) + 1.5 * np.pi)
    if prefilter_hz:
        a = math.exp(-2 * math.pi * prefilter_hz / fs)  # exact discretisation of L(s) for a held input
        out = np.empty_like(u)
        s = 0.0
        for i, x in enumerate(u):
            s = a * s + (1 - a) * x
            out[i] = s
        u = out
    return Reference("chirp", u, np.ones(n, np.uint8), "voltage", fs, 0.0,
                     {"f0_hz": f0_hz, "f_end_hz": f_end_hz, "t_end_s": t_end_s, "prefilter_hz": prefilter_hz})


def _ramp_path(points: list[float], rate_v_per_s: float, fs: float) -> np.ndarray:
    if not (rate_v_per_s > 0 and math.isfinite(rate_v_per_s)):
        raise ReferenceError_(f"rate_v_per_s = {rate_v_per_s}: must be positive")
    step = rate_v_per_s / fs
    segs = []
    for a, b in zip(points[:-1], points[1:]):
        m = max(1, int(math.ceil(abs(b - a) / step)))
        segs.append(np.linspace(a, b, m + 1)[1:])
    return np.concatenate([[points[0]], *segs])


def zigzag(u_max_v: float = 2.5, n_levels: int = 10, rate_v_per_s: float = 10.0, fs: float = FS_DEFAULT) -> Reference:
    """Fig. 5-1 identification zigzag: 0 → u_max·i/n → 0 for i = 1..n, at a constant rate [V]."""
    pts = [0.0]
    for i in range(1, n_levels + 1):
        pts += [u_max_v * i / n_levels, 0.0]
    u = _ramp_path(pts, rate_v_per_s, fs)
    return Reference("zigzag", u, np.ones(u.size, np.uint8), "voltage", fs, 0.0,
                     {"u_max_v": u_max_v, "n_levels": n_levels, "rate_v_per_s": rate_v_per_s})


def triangle(amplitude_v: float = 2.5, rate_v_per_s: float = 100.0, n_cycles: int = 3, fs: float = FS_DEFAULT) -> Reference:
    """Fig. 3-2: zigzag between 0 and ``amplitude_v`` at a constant speed [V/s]."""
    pts = [0.0] + [amplitude_v, 0.0] * n_cycles
    u = _ramp_path(pts, rate_v_per_s, fs)
    mask = np.zeros(u.size, np.uint8)
    mask[u.size // n_cycles:] = 1  # skip the first (virgin) cycle
    return Reference(f"zigzag{rate_v_per_s:g}Vps", u, mask, "voltage", fs, 0.0, {"rate_v_per_s": rate_v_per_s})


def sine_voltage(freq_hz: float, amplitude_v: float = 2.5, n_cycles: int = 4, fs: float = FS_DEFAULT) -> Reference:
    """Fig. 3-1: open-loop sine ``A + A sin(2π f t − π/2)`` V (from rest), last cycles scored."""
    n = int(round(n_cycles * fs / freq_hz))
    t = np.arange(n) / fs
    u = amplitude_v + amplitude_v * np.sin(2 * np.pi * freq_hz * t - np.pi / 2)
    mask = (t >= (n_cycles - 1) / freq_hz).astype(np.uint8)
    return Reference(f"vsine{freq_hz:g}", u, mask, "voltage", fs, float(freq_hz), {"amplitude_v": amplitude_v})


def ramp(u_max_v: float = 5.0, rate_v_per_s: float = 5.0, fs: float = FS_DEFAULT) -> Reference:
    """Slow ramp 0 → u_max → 0 V for the T_em experiment of ch. 4.3.2 (mass and damping negligible)."""
    u = _ramp_path([0.0, u_max_v, 0.0], rate_v_per_s, fs)
    return Reference("ramp", u, np.ones(u.size, np.uint8), "voltage", fs, 0.0, {"u_max_v": u_max_v, "rate_v_per_s": rate_v_per_s})


def from_array(values, kind: str = "position", mask=None, name: str = "user", fs: float = FS_DEFAULT) -> Reference:
    """Wrap a user array (µm for ``position``, V for ``voltage``); NaN/inf and wrong shapes are rejected."""
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1 or arr.size < 2:
        raise ReferenceError_(f"reference must be a 1-D array of at least 2 samples, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ReferenceError_(f"reference sample {bad[0]} is {arr[bad[0]]} (NaN/inf); {bad.size} bad samples")
    if kind not in ("position", "voltage"):
        raise ReferenceError_(f"kind = {kind!r}: must be 'position' (µm) or 'voltage' (V)")
    if kind == "position" and np.max(np.abs(arr)) > 1000:
        raise ReferenceError_(f"position reference up to {np.max(np.abs(arr)):.3g}: looks like nm, the unit is µm (travel 16 µm)")
    m = np.ones(arr.size, np.uint8) if mask is None else np.asarray(mask, np.uint8)
    if m.shape != arr.shape:
        raise ReferenceError_(f"mask shape {m.shape} differs from reference shape {arr.shape}")
    return Reference(name, arr, m, kind, fs)


def by_name(name: str, duration_s: float = 0.5) -> Reference:
    """``stair``, ``sineF`` (F in Hz, e.g. ``sine30``), ``chirp``, ``zigzag``, ``ramp``."""
    if name == "stair":
        return stair()
    if name == "chirp":
        return chirp()
    if name == "zigzag":
        return zigzag()
    if name == "ramp":
        return ramp()
    if name.startswith("sine"):
        try:
            f = float(name[4:])
        except ValueError:
            raise ReferenceError_(f"reference {name!r}: expected sine<Hz>, e.g. sine30") from None
        return sine(f, duration_s)
    raise ReferenceError_(f"unknown reference {name!r}; use stair, sine<Hz> (e.g. sine60), chirp, zigzag or ramp")
