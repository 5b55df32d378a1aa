"""The methods the thesis compares against, as policies on the same twin (ch. 1.2, 7.6).

Each baseline says, for one of the thesis's references, which gains the controller runs,
which feedback it reads and which feed-forward it adds. ``piezo-lab evaluate --baseline
NAME`` runs it exactly like the thesis reproduction (same references, seeds, scoring mask,
edge path B as the compared figure) and sets it beside the published numbers.

========================  ==================================================================
name                      what runs on the twin
========================  ==================================================================
``thesis``                the final configuration: linearization + master command + sync PI
``plain_pi``              the outer PI C(z) with F(z) only: no linearization, no sync
``simple_linearization``  Wu et al.: the Preisach-difference linearization on both axes,
                          no synchronisation (the thesis's "lin" configuration, Table 7-1 K_A)
``inverse_preisach``      the classical direct inverse compensation: the inverse-Preisach
                          feed-forward of r alone, no feedback, no sync (:mod:`baselines.inverse`)
``master_slave``          linearization on both axes; axis 0 tracks r with the outer PI, axis 1
                          (the slave) gets no master command and tracks y0 with its own PI
``charge_feedback``       Chen et al.: the outer PI closes on the charge estimate K·V_e + C
                          (calibrated on a slow open-loop ramp) instead of the laser; no
                          linearization, no sync
========================  ==================================================================

The gains of the compared papers are not published for this stage; each baseline uses the
thesis's outer PI (Kp, Ki, β_F) = (0.9, 0.215, 0.8), so that the comparison isolates the
structure. Two exceptions, both measured on the twin (docs/BASELINES.md):

* the slave PI of master-slave: the outer PI's (0.9, 0.215) on y0 − y1 (no F(z) in that
  path) oscillates at the amplifier limits; (Kp, Ki) = (0.3, 0.3) is the grid point of
  {0.3…0.8} × {0.2…0.7} with the lowest worst-case edge error whose stair stays clean;
* the inverse feed-forward runs alone: adding the thesis PI, which closes on F(z)·y0, makes
  the 30 Hz error 4× larger (120 nm instead of 29 nm), because F's phase lag at the
  reference frequency looks like an error to the PI.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from piezo_env.control.gains import Gains

from .thesis import BETA_F, OUTER_PI, thesis_gains

#: slave PI of the master-slave baseline [V/µm, V/µm per tick]: the thesis's outer PI
MASTER_SLAVE_PI = (0.3, 0.3)


@dataclass(frozen=True)
class Baseline:
    """One compared method: a gain rule, and optionally charge feedback and a feed-forward.

    :param name: the ``--baseline`` name.
    :param title: one line for tables and plots.
    :param source: where the thesis discusses it (and the published figure, if any).
    :param gains: reference name (``stair``, ``sine30``…) → :class:`Gains`.
    :param charge_feedback: the controller reads the charge estimate instead of the laser.
    :param feedforward: ``(simulator, reference) -> u_ff [V]`` or ``None``.
    :param published: key into :data:`baselines.published.PUBLISHED`, or ``None``.
    """

    name: str
    title: str
    source: str
    gains: Callable[[str], Gains]
    charge_feedback: bool = False
    feedforward: Callable | None = None
    published: str | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)


def _plain_pi(ref: str) -> Gains:
    return thesis_gains(ref, "none")


def _wu(ref: str) -> Gains:
    return thesis_gains(ref, "lin")


def _inverse(ref: str) -> Gains:
    return Gains(0.0, 0.0, BETA_F, 0.0, 0.0, 0.963, 0.0, 0.0, False, "off")  # u = u_ff alone


def _inverse_ff(sim, reference) -> np.ndarray:
    from .inverse import inverse_feedforward

    return inverse_feedforward(sim, reference.values)


def _master_slave(ref: str) -> Gains:
    g = thesis_gains(ref, "lin_sync")
    return replace(g, sync_kp=MASTER_SLAVE_PI[0], sync_ki=MASTER_SLAVE_PI[1], sync_mode="master_slave")


def _charge(ref: str) -> Gains:
    kp, ki = OUTER_PI
    return Gains(kp, ki, BETA_F, 0.0, 0.0, 0.963, 0.0, 0.0, False, "off")


BASELINES: dict[str, Baseline] = {b.name: b for b in (
    Baseline("thesis", "linearization + sync (thesis, final)", "Tables 7-10…7-13",
             lambda ref: thesis_gains(ref, "lin_sync"), published="thesis"),
    Baseline("plain_pi", "plain PI, no linearization, no sync", "ch. 6.3 (C(z), F(z) alone)", _plain_pi),
    Baseline("simple_linearization", "linearization without sync (Wu et al.)", "Fig. 7-35, 7-36",
             _wu, published="simple_linearization",
             notes=("Wu et al. report a single-axis stage; the twin runs both axes with the master command.",)),
    Baseline("inverse_preisach", "inverse-Preisach feed-forward (open loop)", "ch. 1.2, 7.6.2", _inverse,
             feedforward=_inverse_ff,
             notes=("The inverse uses the twin's own rate-independent Preisach model (a perfect identification).",)),
    Baseline("master_slave", "master-slave sync + linearization", "ch. 1.2 (Lorenz, Koren)", _master_slave),
    Baseline("charge_feedback", "charge feedback (Chen et al.)", "Fig. 7-23, 7-24", _charge, charge_feedback=True,
             published="charge_feedback",
             notes=("The twin's charge capacitor does not leak, so the drift Chen et al. show on the stair "
                    "cannot appear here (a leakage term is a diagnosis candidate, docs/DIAGNOSIS.md).",)),
)}


def get(name: str) -> Baseline:
    """The baseline called ``name``; the error lists the known names."""
    try:
        return BASELINES[name]
    except KeyError:
        raise KeyError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}") from None


def calibrate_charge_feedback(params=None, u_max_v: float = 6.0, rate_v_per_s: float = 20.0, seed: int = 0):
    """Chen et al.'s calibration: drive both actuators with a slow open-loop ramp and fit
    the laser position against the capacitor voltage, ``y_i ≈ K_i·V_e,i + C_i``, per axis.

    :returns: ``(K0 [µm/V], C0 [µm], K1 [µm/V], C1 [µm])`` and the fit's RMS residual [nm] per axis.
    """
    from piezo_env import Simulator, references

    sim = Simulator(params)
    ref = references.ramp(u_max_v, rate_v_per_s)
    res = sim.run(ref, Gains(compensation=False, sync_mode="off"), seed=seed)
    out, resid = [], []
    for i in (0, 1):
        ve, y = res.signals[f"v_e{i}"], res.signals[f"y{i}_meas"]
        A = np.column_stack([ve, np.ones_like(ve)])
        (k, c), *_ = np.linalg.lstsq(A, y, rcond=None)
        out += [float(k), float(c)]
        resid.append(float(1e3 * np.sqrt(np.mean((A @ np.array([k, c]) - y) ** 2))))
    return tuple(out), resid
