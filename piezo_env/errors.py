"""The base of every error the lab raises on purpose.

Each part keeps its own named error (``ParameterError``, ``GainError``, ``RecordingError``,
``HardwareError``, ``TuneError``, ...), and each of them is a :class:`PiezoLabError`, so a
caller (the CLI above all) catches one type and prints one line. The named errors also keep
the built-in type they always had (``ValueError``, ``RuntimeError``), so existing ``except
ValueError`` code still works.
"""

from __future__ import annotations

__all__ = ["PiezoLabError"]


class PiezoLabError(Exception):
    """An error the lab raises on purpose: the message names the problem and what to change."""
