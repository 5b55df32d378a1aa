"""Foreign stages: simulated stages that are not the twin, for measuring the lab on stages it never saw.

Same thesis topology (DAQ → amplifier → hysteresis as a voltage loss → charge circuit →
cross-coupled mechanics → sensors), every part written anew and every number drawn
around the thesis's (docs/FOREIGN.md). Nothing here imports the twin's plant code, nor the hardware
room: the stage as a backend is :class:`piezo_env.hardware.ForeignBackend`.

>>> from piezo_env.foreign import draw_stage, run_open_loop
>>> stage = draw_stage(7)
>>> sig = run_open_loop(stage, [0.0, 1.0, 2.0], seed=0)
>>> sorted(sig)[:3]
['t', 'u0', 'u1']
"""

from .stage import (EFFECT_NAMES, EFFECTS, FAMILIES, VE_CONVENTIONS, ForeignStage, ForeignStageError, draw_stage,
                    parse_stage_spec)
from .plant import ForeignPlant, run_open_loop
from .closed_loop import ClosedLoopResult, ControllerModel, default_controller_model, run_closed_loop

__all__ = ["ForeignStage", "ForeignStageError", "draw_stage", "parse_stage_spec", "EFFECTS", "EFFECT_NAMES",
           "FAMILIES", "VE_CONVENTIONS", "ForeignPlant", "run_open_loop", "run_closed_loop", "ClosedLoopResult",
           "ControllerModel", "default_controller_model", "make_foreign_recording",
           "identification_set"]


def __getattr__(name):  # the recordings load the recording module on demand
    if name in ("make_foreign_recording", "identification_set"):
        from . import synth

        return getattr(synth, name)
    raise AttributeError(name)
