"""The tuners' named errors (each a :class:`piezo_env.errors.PiezoLabError` and a ``ValueError``).

They live apart from the code that raises them so that the helpers of the BO (``ensemble.py``) and
of the RL (``rl_checkpoint.py``) can raise them without importing the tuner that imports them.
``tuners.bo.TuneError`` and ``tuners.rl.RLError`` are these same classes.
"""

from __future__ import annotations

from piezo_env.errors import PiezoLabError

__all__ = ["TuneError", "RLError"]


class TuneError(PiezoLabError, ValueError):
    """A bad tuning setting or an impossible result; the message names the problem."""


class RLError(PiezoLabError, ValueError):
    """Bad RL settings; the message names the option."""
