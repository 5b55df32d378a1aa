"""The diagnosis's named error (kept in its own module so that importing the CLI stays light)."""

from __future__ import annotations

from ..errors import PiezoLabError


class DiagnosisError(PiezoLabError, ValueError):
    """A recording or option the diagnosis cannot use; the message names the problem."""
