"""The diagnosis's named error (kept in its own module so that importing the CLI stays light)."""


class DiagnosisError(ValueError):
    """A recording or option the diagnosis cannot use; the message names the problem."""
