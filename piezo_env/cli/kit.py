"""The command-line toolkit every subcommand shares: the user error, the output rule, the argparse
types and the JSON conversion of results.

The application (:mod:`piezo_env.cli.app`) and the modules that register their own
subcommands (``piezo_env.cli.tune``, ``.train``, ``.hardware``, ``.diagnose``) import these names
from here, never from the application. The
module is light (numpy and the lab's error base) and imports neither the application nor any
extension.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from ..errors import PiezoLabError

__all__ = ["CliError", "with_path", "check_outputs", "check_magnitudes", "MAX_SAMPLE_MAGNITUDE", "MAX_DURATION_S",
           "seed", "positive", "positive_int", "duration", "frequencies", "breakpoints", "jsonable"]


class CliError(PiezoLabError):
    """A user error: printed without a traceback, exit code 2."""


def with_path(path, err) -> str:
    """``"<path>: <message>"``, the path once: not repeated when the message names it already."""
    msg = str(err)
    return msg if str(path) in msg else f"{path}: {msg}"


def check_outputs(a, *outputs, inputs=()) -> None:
    """The output rule of every command (piezo_env/files.py): ``outputs`` are (option, path) or
    (option, path, is_directory); ``a.overwrite`` allows replacing existing files, never an input."""
    from ..files import check_outputs as _check

    _check(outputs, overwrite=bool(getattr(a, "overwrite", False)), inputs=inputs)


#: the largest |sample| the identification accepts: the least-squares fits square the samples,
#: and 1e150² is still inside float64 (1.8e308)
MAX_SAMPLE_MAGNITUDE = 1e150


def check_magnitudes(rec, path, option: str = "--mapping") -> None:
    """Refuse a recording column beyond MAX_SAMPLE_MAGNITUDE (the fits square the samples)."""
    for name, col in rec.data.items():
        col = np.asarray(col)
        big = float(np.max(np.abs(col))) if col.size and col.dtype.kind in "fiu" else 0.0
        if big > MAX_SAMPLE_MAGNITUDE:
            raise CliError(f"{path}: column {name} reaches |{big:.3g}|, beyond {MAX_SAMPLE_MAGNITUDE:g} (its squares "
                           f"overflow float64 in the fits); rescale it with {option}")


# --------------------------------------------------------------------------- argparse types
def seed(text: str) -> int:
    """argparse type of a noise seed: an integer 0 <= seed < 2**63 (NumPy's generators take no negative seed)."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"{v}: a seed must be in [0, 2**63)")
    return v


def positive(text: str) -> float:
    """argparse type: a positive finite number."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a positive finite number")
    return v


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be >= 1")
    return v


#: the longest simulated or real-time run [s]: 3e6 ticks at 5 kHz, whose recorded signals take ~200 MB
MAX_DURATION_S = 600.0


def duration(text: str) -> float:
    """argparse type of a run's duration [s]: positive, finite, at most MAX_DURATION_S."""
    v = positive(text)
    if v > MAX_DURATION_S:
        raise argparse.ArgumentTypeError(f"{text!r} s: at most {MAX_DURATION_S:g} s (3e6 ticks at 5 kHz; the "
                                         "recorded signals of a longer run do not fit in memory comfortably)")
    return v


def frequencies(text: str) -> list[float]:
    """argparse type of frequencies [Hz]: comma-separated, each in (0, 2500) Hz (below the 5 kHz loop's Nyquist)."""
    try:
        out = [float(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected frequencies in Hz separated by commas, e.g. 30,60,100") from None
    if not out or any(not (math.isfinite(f) and 0 < f < 2500) for f in out):
        raise argparse.ArgumentTypeError(f"{text!r}: frequencies must be in (0, 2500) Hz")
    return out


def breakpoints(text: str) -> list[float]:
    """argparse type of a gain table's breakpoints [Hz]: :func:`frequencies`, strictly increasing."""
    out = frequencies(text)
    if any(b <= a for a, b in zip(out, out[1:])):
        raise argparse.ArgumentTypeError(f"{text!r}: breakpoints must increase strictly")
    return out


# --------------------------------------------------------------------------- results as JSON
def jsonable(x):
    """``x`` with NumPy arrays and scalars turned into lists and Python numbers, tuples into lists and
    complex numbers into ``[real, imag]``, through dicts and lists (for ``json.dumps``)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, complex):
        return [x.real, x.imag]
    if isinstance(x, (np.floating, float)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x
