"""Recordings of foreign stages: one concealed effect for the diagnosis's proof, and the
thesis's identification signals, in the recording format (``shared/specs/recording-format.md``).

The recordings hold what a user would record (commands, laser readings, V_e readings in
the stage's row convention) and nothing else: no seed, no spec string (``foreign:SEED``
would reproduce the stage), no drawn parameter. The truth is returned beside them.
"""

from __future__ import annotations

import numpy as np

from .. import references
from ..recording import FORMAT, Recording
from .plant import run_open_loop
from .stage import EFFECTS, ForeignStage, ForeignStageError, draw_stage

__all__ = ["make_foreign_recording", "identification_set", "recording_from_signals", "EXCITATIONS"]

EXCITATIONS = ("zigzag", "chirp", "stair")
"""Excitation kinds of :func:`make_foreign_recording` (``piezo_env.diagnosis.synth.excitation``,
so that twin and foreign proofs see the same kind of commands)."""
SOURCE = "foreign stage"


def recording_from_signals(sig: dict, stage: ForeignStage, *, extra_meta: dict | None = None) -> Recording:
    """An open-loop run of :func:`~piezo_env.foreign.plant.run_open_loop` as a two-axis recording
    (columns t, u0, y0, u1, y1, ve0, ve1; metadata without any hidden parameter)."""
    data = {"t": sig["t"], "u0": sig["u0"], "y0": sig["y0"], "u1": sig["u1"], "y1": sig["y1"], "ve0": sig["ve0"],
            "ve1": sig["ve1"]}
    meta = {"format": FORMAT, "sample_rate_hz": f"{stage.sample_rate_hz:g}", "source": SOURCE, "axes": "2"}
    meta.update({k: str(v) for k, v in (extra_meta or {}).items()})
    return Recording(data, meta)


def _excitation(kind: str, duration_s: float, fs: float, rng: np.random.Generator) -> np.ndarray:
    from ..diagnosis.synth import excitation  # a signal generator only (no plant)

    if kind not in EXCITATIONS:
        raise ForeignStageError(f"excitation_kind = {kind!r}: use one of {', '.join(EXCITATIONS)}")
    return excitation(kind, duration_s, fs, rng)


def make_foreign_recording(effect: str | None, *, seed: int = 0, excitation_kind: str = "zigzag",
                           duration_s: float = 4.0, two_axis: bool = False, magnitude: float | None = None,
                           stage: ForeignStage | None = None):
    """One open-loop recording of a drawn foreign stage with one concealed effect (None = null stage).

    :param effect: a name of :data:`~piezo_env.foreign.stage.EFFECTS`, or None.
    :param seed: draws the stage (``draw_stage(seed, effects=...)``), the commands and the noise.
    :param excitation_kind: ``zigzag``, ``chirp`` or ``stair`` (DAQ commands 0.3 … 5.5 V).
    :param duration_s: length [s].
    :param two_axis: drive actuator 1 too (a scaled stair/zigzag); ``cross_coupling`` always does.
        Both lasers and both V_e channels are recorded either way (u1 = 0 V when not driven).
    :param magnitude: the effect's magnitude in its unit (default: the effect's default).
    :param stage: use this stage instead of drawing one (its effects are replaced by ``effect``).
    :returns: (Recording, truth): the truth holds the effect, its magnitude and unit, its RMS
        contribution to y0 (and to V_e0) against the same stage and noise without it, and the
        stage's full parameters (:meth:`ForeignStage.truth`).
    """
    if effect is not None and effect not in EFFECTS:
        raise ForeignStageError(f"unknown effect {effect!r}; the effects are: {', '.join(EFFECTS)}")
    if not (isinstance(duration_s, (int, float)) and duration_s > 0):
        raise ForeignStageError(f"duration_s = {duration_s!r}: must be a positive number of seconds")
    effects = {} if effect is None else {effect: True if magnitude is None else magnitude}
    if stage is None:
        stage = draw_stage(seed, effects=effects)
    else:
        stage = stage.with_effects(effects)
    null = stage.with_effects({})
    fs = stage.sample_rate_hz
    rng = np.random.default_rng([int(seed), 2])
    u0 = _excitation(excitation_kind, duration_s, fs, rng)
    two = bool(two_axis) or effect == "cross_coupling"
    other = "stair" if excitation_kind != "stair" else "zigzag"
    u1 = _excitation(other, duration_s, fs, rng) * 0.8 if two else np.zeros_like(u0)
    sig = run_open_loop(stage, u0, u1, seed)
    ref = run_open_loop(null, u0, u1, seed) if effect is not None else sig
    rec = recording_from_signals(sig, stage, extra_meta={"excitation": excitation_kind,
                                                         "driven_axes": "0,1" if two else "0"})
    truth = {"effect": effect or "none", "magnitude": stage.effects.get(effect) if effect else None,
             "unit": EFFECTS[effect].unit if effect else "",
             "contribution_rms_um": float(np.sqrt(np.mean((sig["y0"] - ref["y0"]) ** 2))),
             "contribution_rms_ve_v": float(np.sqrt(np.mean((sig["ve0"] - ref["ve0"]) ** 2))),
             "excitation": excitation_kind, "seed": int(seed), "two_axis": two, "stage": stage.truth()}
    return rec, truth


def identification_set(stage: ForeignStage, seed: int = 0, *, short: bool = False) -> dict[str, Recording]:
    """The thesis's identification recordings of a stage, open loop, as a user would record them.

    * ``ramp`` — slow ramp 0 → 5 → 0 V on both actuators (ch. 4.3.2, :func:`references.ramp`;
      5 V/s, or 25 V/s if ``short``), for T_em (eqs. 4.6-4.12);
    * ``zigzag`` — the nested zigzag of Fig. 5-1 on both actuators (:func:`references.zigzag`:
      10 levels to 2.5 V at 10 V/s, or 50 V/s if ``short``), for the Preisach fit (eqs. 5.2-5.6);
    * ``chirp0``, ``chirp1`` — the chirp of eq. 5.17 (:func:`references.chirp`) on one actuator,
      0 V on the other, for G (eqs. 5.14-5.22).

    :param seed: noise seed of the first recording; the others use seed + 1, + 2, + 3.
    """
    if not isinstance(stage, ForeignStage):
        raise ForeignStageError(f"expected a ForeignStage, got {type(stage).__name__}")
    ramp = references.ramp(5.0, 25.0 if short else 5.0)
    zig = references.zigzag(2.5, 10, 50.0 if short else 10.0)
    chirp = references.chirp()
    plan = (("ramp", ramp, ramp.values, ramp.values), ("zigzag", zig, zig.values, zig.values),
            ("chirp0", chirp, chirp.values, np.zeros(chirp.n)), ("chirp1", chirp, np.zeros(chirp.n), chirp.values))
    out = {}
    for i, (name, ref, u0, u1) in enumerate(plan):
        sig = run_open_loop(stage, u0, u1, int(seed) + i)
        out[name] = recording_from_signals(sig, stage, extra_meta={"reference": ref.name,
                                                                   "driven_axes": "0" if name == "chirp0" else
                                                                   ("1" if name == "chirp1" else "0,1")})
    return out
