"""The thesis controller against a foreign plant, one whole episode in one compiled call.

The controller is the thing under test, so it is the project's own
(:func:`piezo_env.control.controller.controller_core`, Fig. 6-1) with its Preisach model
(default: the coefficients ``Simulator().controller_coeffs``, the model a user of the lab
would bring to a new stage); the plant is :mod:`piezo_env.foreign.plant`. Per tick, as
the twin's kernel (``piezo_env/loop/kernel.py``) and the real-time loop
(``piezo_env/hardware/realtime.py``): read the sample, run the controller on the laser
readings, write the two commands, advance the plant.

Metrics: the accumulators of :mod:`piezo_env.layout` (``M_*``), added by the kernel's own
accumulator (:func:`piezo_env.metrics.metrics_add`) and summarised by
:func:`piezo_env.metrics.summarize`, with the twin kernel's semantics: on the ticks where
``reference.mask`` is set, the errors ``r − y0_meas`` (path A), ``r − y1_meas`` (path B)
and the sync error ``y0_meas − y1_meas``; a true position that is not finite or beyond
``layout.DIVERGE_UM`` (1e6 µm) stops the run (``diverged``, ``stop_tick``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numba as nb
import numpy as np

from ..control.controller import NCS, controller_core, controller_reset
from ..control.gains import NG, SYNC_MODE, SYNC_OFF, Gains
from ..layout import DIVERGE_UM, M_STATUS, M_STOP_TICK, STATUS_DIVERGED
from ..metrics import metrics_add, metrics_load, metrics_store, metrics_tick, new_accumulators, summarize
from . import hysteresis as H
from . import layout as F
from .plant import noise_rows, pack, plant_read, plant_reset, plant_write
from .stage import ForeignStage, ForeignStageError

__all__ = ["ControllerModel", "default_controller_model", "run_closed_loop", "ClosedLoopResult", "CL_SIGNALS"]

KIND_POLY = 0
"""The controller model's Everett kind (polynomial, eq. 3.6) as ``controller_reset`` expects it
(``piezo_env.hysteresis.everett.KIND_POLY``; a test checks the value)."""


@dataclass(frozen=True)
class ControllerModel:
    """The controller's own Preisach model (ch. 6.1.2): Everett coefficients per axis on
    the plane [u_lo, u_hi] V (DAQ side), and the depth of its turning-point stack."""

    coeffs: np.ndarray
    u_lo: float
    u_hi: float
    stack_depth: int


_DEFAULT_MODEL: ControllerModel | None = None


def default_controller_model() -> ControllerModel:
    """The project's default controller model: ``Simulator().controller_coeffs`` and its plane.

    Only the controller's data are taken from the Simulator (the same model the real-time
    loop's :class:`~piezo_env.loop.stepper.ControllerStepper` gets); its plant is never run.
    """
    global _DEFAULT_MODEL
    if _DEFAULT_MODEL is None:
        from ..simulator import Simulator

        sim = Simulator()
        depth = sim.initial_state(1)[2].shape[-1]
        _DEFAULT_MODEL = ControllerModel(np.ascontiguousarray(sim.controller_coeffs, dtype=float), float(sim.u_lo),
                                         float(sim.u_hi), int(depth))
    return _DEFAULT_MODEL


CL_SIGNALS = ("r", "y0_meas", "y1_meas", "y0", "y1", "v_e0", "v_e1", "u0", "u1", "u_ctrl", "u_cmp0", "u_cmp1",
              "v_amp0", "v_amp1", "u_h0", "u_h1", "u_p0", "u_p1")
"""Recorded signals of a closed-loop run: reference [µm], laser readings [µm], true positions
[µm], V_e readings as the controller received them [V], commands and controller parts [V],
amplifier voltage, loss and effective voltage [V, piezo side]."""


@nb.njit(cache=True)
def _closed_loop(par, ht, st, hs, r, uff, mask, noise, g, cstk, cpre, cmeta, ccoef, ctable, cu_lo, cu_hi, cs, m,
                 out, record):
    n = r.shape[0]
    ro = np.zeros(F.NRO)
    wo = np.zeros(F.NWO)
    cst = (cs[0], cs[1], cs[2], cs[3], cs[4], cs[5], cs[6])
    acc = metrics_load(m)
    trav = par[F.GP_TRAVEL]
    stop = n
    for k in range(n):
        plant_read(par, st, noise[k], ro)
        y0t, y1t = ro[F.R_Y0T], ro[F.R_Y1T]
        if not (np.isfinite(y0t) and np.isfinite(y1t)) or abs(y0t) > DIVERGE_UM or abs(y1t) > DIVERGE_UM:
            m[M_STATUS] = STATUS_DIVERGED
            m[M_STOP_TICK] = k
            stop = k
            break
        y0m, y1m = ro[F.R_Y0M], ro[F.R_Y1M]
        rk = r[k]
        ctl, cst = controller_core(y0m, y1m, rk, uff[k], uff[k], g, cst, cstk, cpre, cmeta, KIND_POLY, ccoef, ctable,
                                   cu_lo, cu_hi, 1.0)
        plant_write(par, ht, st, hs, ctl[0], ctl[1], noise[k + 1], wo)
        acc = metrics_tick(acc, wo[F.W_AO_CLIP], wo[F.W_AMP_HIT], ro[F.R_AI_CLIP], abs(y0t) > trav or abs(y1t) > trav)
        if mask[k]:
            acc = metrics_add(acc, rk - y0m, rk - y1m, y0m - y1m, wo[F.W_U0Q], wo[F.W_U1Q])
        if record:
            o = out[k]
            o[0], o[1], o[2], o[3], o[4] = rk, y0m, y1m, y0t, y1t
            o[5], o[6] = ro[F.R_VE0], ro[F.R_VE1]
            o[7], o[8], o[9], o[10], o[11] = ctl[0], ctl[1], ctl[2], ctl[3], ctl[4]
            o[12], o[13] = wo[F.W_VAMP0], wo[F.W_VAMP1]
            o[14], o[15] = wo[F.W_UH0], wo[F.W_UH1]
            o[16], o[17] = wo[F.W_UP0], wo[F.W_UP1]
    metrics_store(m, acc)
    for i in range(7):
        cs[i] = cst[i]
    return stop


@dataclass
class ClosedLoopResult:
    """One closed-loop episode on a foreign stage: metrics (``piezo_env.metrics.summarize``
    names) and, if recorded, the signals of :data:`CL_SIGNALS` (cut at a divergence)."""

    metrics: dict
    signals: dict | None
    stage_spec: str
    seed: int


def _gain_vector(gains, voltage: bool) -> tuple:
    if isinstance(gains, Gains):
        if voltage:  # open loop, as Simulator.run: no outer PI, no sync (the compensator stays as set)
            gains = dataclasses.replace(gains, kp=0.0, ki=0.0, sync_mode="off")
        v = gains.vector()
    else:
        v = np.asarray(gains, dtype=float).reshape(-1).copy()
        if v.size != NG:
            raise ForeignStageError(f"gains: expected a Gains or a vector of {NG} values, got {v.size} values")
        if voltage:
            v[0:2] = 0.0
            v[SYNC_MODE] = SYNC_OFF
    if not np.all(np.isfinite(v)):
        raise ForeignStageError("gains contain NaN or inf")
    return tuple(float(x) for x in v)


def run_closed_loop(stage: ForeignStage, reference, gains=None, seed: int = 0, record: bool = False,
                    controller: ControllerModel | None = None, u_ff=None) -> ClosedLoopResult:
    """Run the thesis controller on a foreign stage for one reference.

    :param stage: the foreign stage.
    :param reference: a :class:`piezo_env.references.Reference` at 5 kHz; a ``voltage``
        reference runs open loop as ``Simulator.run`` does (command = reference, no PI, no sync).
    :param gains: :class:`~piezo_env.control.gains.Gains` (default: the thesis's 30 Hz set)
        or a gain vector.
    :param seed: noise seed (the same draws as ``ForeignBackend(stage, seed)``).
    :param record: return the signals of :data:`CL_SIGNALS`.
    :param controller: the controller's Preisach model (default :func:`default_controller_model`).
    :param u_ff: optional feed-forward command per tick [V].
    """
    if not isinstance(stage, ForeignStage):
        raise ForeignStageError(f"expected a ForeignStage, got {type(stage).__name__}")
    if not all(hasattr(reference, a) for a in ("values", "mask", "kind", "sample_rate_hz")):
        raise ForeignStageError(f"reference: expected a piezo_env.references.Reference, got {type(reference).__name__}")
    fs = float(reference.sample_rate_hz)
    if abs(fs - stage.sample_rate_hz) > 1e-9:
        raise ForeignStageError(f"reference sampled at {fs:g} Hz, the foreign stage runs at {stage.sample_rate_hz:g} Hz")
    n = int(reference.n)
    voltage = reference.kind == "voltage"
    g = _gain_vector(gains if gains is not None else Gains(), voltage)
    vals = np.ascontiguousarray(np.asarray(reference.values, dtype=float))
    r = np.zeros(n) if voltage else vals
    uff = vals.copy() if voltage else np.zeros(n)
    if u_ff is not None:
        ff = np.asarray(u_ff, dtype=float).ravel()
        if ff.shape != (n,) or not np.all(np.isfinite(ff)):
            raise ForeignStageError(f"u_ff must be {n} finite voltages [V]")
        uff = uff + ff
    mask = np.ascontiguousarray(np.asarray(reference.mask, dtype=np.uint8))
    cm = controller or default_controller_model()
    coeffs = np.ascontiguousarray(np.asarray(cm.coeffs, dtype=float).reshape(2, 10))
    cstk = np.zeros((2, cm.stack_depth))
    cpre = np.zeros((2, cm.stack_depth))
    cmeta = np.zeros((2, 2), dtype=np.int64)
    ctable = np.zeros((1, 1))
    cs = np.zeros(NCS)
    controller_reset(cs, cstk, cpre, cmeta, KIND_POLY, coeffs, ctable, cm.u_lo, cm.u_hi, 1.0)
    par, ht = pack(stage)
    st = np.zeros(F.NST)
    hs = np.zeros((2, H.MMAX))
    noise = noise_rows(seed, 0, n + 1)
    plant_reset(par, ht, st, hs, noise[0])
    m = new_accumulators(1)[0]
    out = np.zeros((n if record else 1, len(CL_SIGNALS)))
    stop = _closed_loop(par, ht, st, hs, r, uff, mask, noise, g, cstk, cpre, cmeta, coeffs, ctable, cm.u_lo, cm.u_hi,
                        cs, m, out, record)
    sig = None
    if record:
        sig = {name: out[:stop, j].copy() for j, name in enumerate(CL_SIGNALS)}
        sig["t"] = np.arange(stop) / stage.sample_rate_hz
    return ClosedLoopResult(summarize(m), sig, stage.spec, int(seed))
