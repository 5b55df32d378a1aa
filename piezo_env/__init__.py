"""piezo_env: digital twin of the hysteretic dual-piezo stage and the thesis controller at 5 kHz.

Importing this package loads NumPy and numba only (no torch, no SB3, no matplotlib).
"""

from . import references
from .control.gains import Gains, GainError
from .params import ParameterError, TwinParams
from .simulator import GainSchedule, Result, Simulator

__all__ = ["Simulator", "TwinParams", "Gains", "GainSchedule", "Result", "references", "ParameterError", "GainError"]
__version__ = "0.1.0"
