"""Shared pieces of the identification: named errors, input checks, the charge observer.

Units follow ``docs/MODEL.md``: DAQ commands ``u`` in volts at the amplifier input, laser
readings ``y`` in µm, ``V_e`` in volts (the DAQ's reading across ``c_e``), capacitances in
µF, ``T_em`` in µC/µm (= N/V), charges in µC. The circuit runs in piezo-side volts
(``u_amp = gain · u``); the hysteresis model and G take DAQ-referred volts (piezo-side
volts divided by the nominal gain ``REF_GAIN`` = 10).

Time alignment (Fig. 2-15: read, compute, write): the V_e sample read at tick ``k``
reflects the command written at tick ``k − 1``. Functions that pair the command with the
measurements take ``lag`` (default 1 sample) and return arrays indexed by the write:
element ``k`` belongs to the command ``u[k]``, built from the V_e reading at ``k + lag``.
The laser sample that goes with it (``y_at``): ``"write"`` (default) takes the reading of
tick ``k``, the position at the instant of the write, which is the one the twin's circuit
solve uses (``plant.charge.charge_solve`` runs at the write with the position read in
that tick, and V_e holds until the next write); ``"read"`` takes the reading of tick
``k + lag``, simultaneous with the V_e reading, which is the physical pairing for a bench
recording. They differ only where y moves within one tick (the chirp's upper end).
"""

from __future__ import annotations

import numpy as np

from ..layout import REF_GAIN
from ..errors import PiezoLabError

__all__ = ["IdentificationError", "InputDataError", "RankDeficientError", "TemError",
           "as_signal", "effective_voltage", "aligned_effective_voltage", "voltage_loss", "signal_of", "REF_GAIN"]


class IdentificationError(PiezoLabError, ValueError):
    """Base class of the identification errors; the message says what is wrong."""


class InputDataError(IdentificationError):
    """An input array is malformed: NaN/inf, wrong shape, lengths that differ, too short."""


class RankDeficientError(IdentificationError):
    """The experiment does not excite every unknown (e.g. a zigzag with too few reversals)."""


class TemError(IdentificationError):
    """The T_em quadratic (eq. 4.12) has no admissible root for this recording."""


def as_signal(x, name: str, n: int | None = None, min_len: int = 2) -> np.ndarray:
    """``x`` as a finite 1-D float array (of length ``n`` if given), else :class:`InputDataError`."""
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise InputDataError(f"{name}: not a numeric array") from None
    if a.ndim != 1:
        raise InputDataError(f"{name}: expected a 1-D array, got shape {a.shape}")
    if n is not None and a.size != n:
        raise InputDataError(f"{name}: has {a.size} samples, the other signals {n}")
    if a.size < min_len:
        raise InputDataError(f"{name}: {a.size} samples, need at least {min_len}")
    bad = np.flatnonzero(~np.isfinite(a))
    if bad.size:
        raise InputDataError(f"{name}: sample {bad[0]} is {a[bad[0]]} (NaN/inf); {bad.size} bad samples")
    return a


def effective_voltage(v_e, y_um, c_e_uF: float, c_p_uF: float, t_em: float, n_parallel: int = 2) -> np.ndarray:
    """Force-generating voltage u_p [piezo-side V] from the charge, eqs. 4.8 and 4.11.

    ``u_p = (c_e V_e − n T_em Δ_p) / (n c_p)`` with ``Δ_p = y/2`` (eq. 4.1) and ``n``
    stacks in parallel (``T_em2 = n T_em``, ``c_p2 = n c_p``). Sample by sample, no
    alignment (V_e and y of the same tick).
    """
    v_e = np.asarray(v_e, dtype=float)
    dp = 0.5 * np.asarray(y_um, dtype=float)
    return (c_e_uF * v_e - n_parallel * t_em * dp) / (n_parallel * c_p_uF)


def aligned_effective_voltage(y_um, v_e, c_e_uF: float, c_p_uF: float, t_em: float, n_parallel: int = 2,
                              lag: int = 1, y_at: str = "write") -> np.ndarray:
    """u_p after each write [DAQ-referred V], length ``len(v_e) − lag`` (module doc, alignment)."""
    if y_at not in ("write", "read"):
        raise InputDataError(f"y_at = {y_at!r}: must be 'write' or 'read'")
    if int(lag) != lag or lag < 0:
        raise InputDataError(f"lag = {lag!r}: must be a non-negative integer")
    ve = np.asarray(v_e, dtype=float)
    y = np.asarray(y_um, dtype=float)
    n = ve.size - lag
    yy = y[:n] if y_at == "write" else y[lag:lag + n]
    return effective_voltage(ve[lag:lag + n], yy, c_e_uF, c_p_uF, t_em, n_parallel) / REF_GAIN


def voltage_loss(u, y_um, v_e, c_e_uF: float, c_p_uF: float, t_em: float, n_parallel: int = 2,
                 gain: float = 10.0, lag: int = 1, y_at: str = "write") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Observer of the hysteresis loss, eq. 4.9, aligned to the command.

    ``u_h = u_amp − u_p − V_e`` with ``u_amp = gain · u`` and u_p from
    :func:`effective_voltage`.

    :param u: DAQ command [V], one per tick.
    :param y_um, v_e: laser reading [µm] and V_e reading [V], same ticks.
    :param lag: ticks between a write and the reading that reflects it (1 in the loop of
        Fig. 2-15).
    :param y_at: which laser sample goes with the V_e reading (module doc).
    :returns: ``(u_in, u_h, u_p)``, length ``len(u) − lag``: the command ``u[k]`` [DAQ V],
        the loss and the effective voltage after it [both DAQ-referred V, i.e. piezo-side
        / REF_GAIN].
    """
    u = np.asarray(u, dtype=float)
    up = aligned_effective_voltage(y_um, v_e, c_e_uF, c_p_uF, t_em, n_parallel, lag, y_at)
    n = up.size
    u_in = u[:n]
    ve = np.asarray(v_e, dtype=float)[lag:lag + n]
    uh = (gain * u_in - ve) / REF_GAIN - up
    return u_in, uh, up


#: accepted names per signal: a Simulator/twin run's ``signals`` dict, then the recording
#: format's columns (``piezo_env.recording``); ``y{i}`` of a Simulator run is the true
#: position, so the laser reading ``y{i}_meas`` is preferred where both exist
_ALIASES = {"u": ("u{i}",), "y": ("y{i}_meas", "y{i}"), "v_e": ("v_e{i}", "ve{i}")}


def signal_of(rec, kind: str, axis: int) -> np.ndarray:
    """Signal ``kind`` (``"u"``, ``"y"`` or ``"v_e"``) of ``axis`` from a recording.

    ``rec``: a Simulator ``Result.signals`` dict (closed or open loop) or a
    :class:`piezo_env.recording.Recording` (``u0, y0, ve0, …``).
    """
    names = [n.format(i=axis) for n in _ALIASES[kind]]
    for n in names:
        try:
            if n in rec:
                return np.asarray(rec[n], dtype=float)
        except TypeError:
            break
    raise InputDataError(f"recording has none of the signals {names} (axis {axis})")
