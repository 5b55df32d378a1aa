"""piezo_env: digital twin of the hysteretic dual-piezo stage and the thesis controller at 5 kHz.

Importing this package loads NumPy, numba and gymnasium's registry, where it registers the
environment ids ``piezo_env/PiezoStage-v0`` and its variants (docs/ENV.md); no torch, no
SB3, no Optuna, no matplotlib.
"""

from . import references
from .control.gains import GainError, Gains, GainSchedule
from .params import ParameterError, TwinParams
from .simulator import Result, Simulator

__all__ = ["Simulator", "TwinParams", "Gains", "GainSchedule", "Result", "references", "ParameterError", "GainError"]
__version__ = "0.1.0"

# Gymnasium ids "piezo_env/PiezoStage-v0" etc. (docs/ENV.md): imports gymnasium's registry only (~25 ms)
from .envs import register_envs as _register_envs

_register_envs()
