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
``inverse_prandtl``       Qin et al.: the analytic inverse of a Prandtl-Ishlinskii operator
                          identified on the Fig. 5-1 zigzag, as feed-forward alone
                          (:mod:`baselines.prandtl`)
``inverse_prandtl_pi``    the same feed-forward with the thesis's outer PI (master command, no
                          linearization, no sync)
``master_command``        Lorenz/Koren's first structure (Fig. 6-6): the thesis's loop without
                          its sync unit, both axes get u_ctrl (+ each axis's linearization)
``koren_ccc``             Koren's cross-coupled controller (Fig. 6-8): a tracking PI per axis on
                          its own laser, a PI sync-error compensator on the contour error
                          (y1 − y0)/√2 distributed to both axes (:mod:`baselines.ccc`)
``robust_ccc``            the thesis's structure with the sync unit C = k/s (ch. 7.5.2,
                          Fig. 7-17: the simplest C of Yen et al.'s conditions), k = 100 s⁻¹
``yi_dob``                Yi et al.: a disturbance observer estimates the hysteresis as an input
                          disturbance through the inverse of the nominal plant ψ(1)·G and
                          subtracts it; the outer PI, no linearization, no sync (:mod:`baselines.dob`)
``shih_fuzzy``            the thesis's structure with the sync PI replaced by a self-tuning
                          fuzzy PI (Shih, ch. 7.5.1; Mudi & Pal's form, :mod:`baselines.fuzzy`)
``liu_observer``          Liu et al.: a measurement-based hysteresis observer (V_e, y and the
                          amplifier model, eqs. 4.8-4.9) blended with a Preisach estimator, the
                          estimate compensated in the command; the outer PI, no sync
                          (:mod:`baselines.liu`)
========================  ==================================================================

The gains of the compared papers are not published for this stage; each baseline uses the
thesis's outer PI (Kp, Ki, β_F) = (0.9, 0.215, 0.8), so that the comparison isolates the
structure. Two exceptions, both measured on the twin (docs/BASELINES.md):

* the slave PI of master-slave: the outer PI's (0.9, 0.215) on y0 − y1 (no F(z) in that
  path) oscillates at the amplifier limits; (Kp, Ki) = (0.3, 0.3) is the grid point of
  {0.3…0.8} × {0.2…0.7} with the lowest worst-case edge error whose stair stays clean;
* the inverse feed-forward runs alone: adding the thesis PI, which closes on F(z)·y0, makes
  the 30 Hz error 4× larger (120 nm instead of 29 nm), because F's phase lag at the
  reference frequency looks like an error to the PI (``inverse_prandtl_pi`` measures the
  same for the Prandtl-Ishlinskii inverse).

The sync structures keep the thesis's outer PI and Table 7-1 linearization, so that only the
structure differs; Koren's W(z) is the thesis's D(z) = (0.21, 0.02), which gives the same
differential command (``baselines.ccc``). The robust CCC's integrator gain: the thesis's
C(s) = 1/s read literally (1 V/µm per second, Di = Ts per tick) has no measurable effect on any
reference, against the thesis's own remark that it tracked the stair better; with the integral
gain of the thesis's D, Di = 0.02 per tick = 100 s⁻¹ (the P part removed), both of its remarks
(better on the stair, almost no effect at 30 Hz) are reproduced (docs/BASELINES.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from piezo_env.control.gains import Gains

from .robust import ROBUST_CCC_K_PER_S, TS
from .thesis import BETA_F, OUTER_PI, SYNC_PI, table_row, thesis_gains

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
    :param runner: ``(simulator, references, gains, seeds, record=, u_ff=) -> results`` for a
        structure the kernel does not have (``baselines.compared_loop.run_koren``), or ``None``: the
        kernel (``Simulator.run_batch``).
    :param details: ``simulator -> {name: value}`` printed with the results (an identified
        model's fit), or ``None``.
    :param extra_references: ``duration_s -> [Reference]``: the method's own comparison signals,
        run beside the thesis's four with the thesis's controller on them too (Yi's 0.5 µm sines).
    """

    name: str
    title: str
    source: str
    gains: Callable[[str], Gains]
    charge_feedback: bool = False
    feedforward: Callable | None = None
    published: str | None = None
    notes: tuple[str, ...] = field(default_factory=tuple)
    runner: Callable | None = None
    details: Callable | None = None
    extra_references: Callable | None = None

    def run(self, sim, references, gains, seeds, record: bool = False, u_ff=None):
        """Run stages of this method (its runner, or the kernel)."""
        run = self.runner or (lambda s, *a, **k: s.run_batch(*a, **k))
        return run(sim, references, gains, seeds, record=record, u_ff=u_ff)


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


_PI_MODELS: dict = {}


def prandtl_model(sim):
    """The PI operator identified on ``sim``'s zigzag (:func:`baselines.prandtl.identify_pi`), once per twin."""
    from .prandtl import identify_pi

    key = sim.params.digest()
    if key not in _PI_MODELS:
        _PI_MODELS[key] = identify_pi(sim)
    return _PI_MODELS[key]


def _prandtl_ff(sim, reference) -> np.ndarray:
    from .prandtl import pi_feedforward

    return pi_feedforward(prandtl_model(sim), reference.values)


def _prandtl_details(sim) -> dict:
    m = prandtl_model(sim)
    return {"PI operator (zigzag fit)": f"{m.r.size} plays up to {m.r[-1]:.2f} V, lag {m.lag} ticks, "
                                        f"residual {m.rms_nm:.1f} nm RMS / {m.max_nm:.1f} nm max"}


def _master_command(ref: str) -> Gains:
    return replace(thesis_gains(ref, "lin_sync"), sync_mode="off")


def _koren(ref: str):
    from .ccc import KorenGains

    beta1, ka0, ka1 = table_row(ref)
    kp, ki = OUTER_PI
    return KorenGains(kp, ki, BETA_F, ka0, ka1, beta1, SYNC_PI[0], SYNC_PI[1], True)


def _koren_run(sim, references, gains, seeds, record=False, u_ff=None):
    from .compared_loop import run_koren

    return run_koren(sim, references, gains, seeds, record=record, u_ff=u_ff)


def _fuzzy_run(sim, references, gains, seeds, record=False, u_ff=None):
    from .compared_loop import run_fuzzy

    return run_fuzzy(sim, references, gains, seeds, record=record, u_ff=u_ff)


def _liu_run(sim, references, gains, seeds, record=False, u_ff=None):
    from .compared_loop import run_liu

    return run_liu(sim, references, gains, seeds, record=record, u_ff=u_ff)


def _robust_ccc(ref: str) -> Gains:
    return replace(thesis_gains(ref, "lin_sync"), sync_kp=0.0, sync_ki=ROBUST_CCC_K_PER_S * TS)


def _robust_details(sim) -> dict:
    from .robust import integrator_argument

    a = integrator_argument(sim)
    u = a["units"]
    amp = ", ".join(f"{n} {u[n]['sync_amplitude_nm']:.1f}" for n in u)
    stair = ", ".join(f"{n} {u[n]['stair_sync_std_nm']:.1f}" for n in u)
    return {"30 Hz sync error y0 − y1, amplitude [nm] (seed 0)": amp,
            "stair sync error std [nm] (seed 0)": stair,
            "|C|, ∠C at 30 Hz (eq. R1)": f"1/s: {u['integrator_literal']['gain_v_per_um']:.4f} V/µm, "
                                          f"{a['k_per_s']:g}/s: {u['integrator']['gain_v_per_um']:.3f} V/µm, "
                                          f"{u['integrator']['phase_deg']:.2f}°"}


def _yi_dob(ref: str):
    from .dob import DobGains

    return DobGains(OUTER_PI[0], OUTER_PI[1], BETA_F)


def _dob_run(sim, references, gains, seeds, record=False, u_ff=None):
    from .compared_loop import run_dob

    return run_dob(sim, references, gains, seeds, record=record, u_ff=u_ff)


def _yi_references(duration_s: float):
    from .dob import yi_references

    return yi_references(duration_s)


def _dob_details(sim) -> dict:
    from .dob import details

    return details(sim)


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
    Baseline("inverse_prandtl", "inverse Prandtl-Ishlinskii feed-forward (Qin et al., open loop)",
             "ch. 1.2, 7.6.2, Fig. 7-21", _inverse, feedforward=_prandtl_ff, details=_prandtl_details,
             notes=("The PI operator is fitted to the twin's Fig. 5-1 zigzag (both actuators, laser A); its "
                    "analytic inverse is the feed-forward.",)),
    Baseline("inverse_prandtl_pi", "inverse Prandtl-Ishlinskii feed-forward + outer PI",
             "ch. 1.2, 7.6.2, Fig. 7-21", _charge, feedforward=_prandtl_ff, details=_prandtl_details,
             notes=("The thesis's outer PI (0.9, 0.215, F 0.8) on r − F·y0 beside the feed-forward; no "
                    "linearization, no sync.",)),
    Baseline("master_command", "master command alone (Lorenz/Koren, Fig. 6-6)", "ch. 6.2.1, Fig. 6-6",
             _master_command,
             notes=("The thesis's loop without its sync unit: u_ctrl to both axes, each axis's Table 7-1 "
                    "linearization.",)),
    Baseline("koren_ccc", "cross-coupled controller (Koren, Fig. 6-8)", "ch. 1.2, 6.2.1, Fig. 6-8", _koren,
             runner=_koren_run,
             notes=("A tracking PI per axis on its own laser; W(z) = (0.21, 0.02) on the contour error "
                    "(y1 − y0)/√2, distributed ±W/√2; each axis's linearization.",)),
    Baseline("robust_ccc", "robust cross-coupled control, C = k/s (Yen et al.)", "ch. 7.5.2, Fig. 7-17",
             _robust_ccc, details=_robust_details,
             notes=(f"The thesis's structure with the sync unit an integrator k/s, k = {ROBUST_CCC_K_PER_S:g} s⁻¹ "
                    "(Di = 0.02 per tick, Dp = 0).",)),
    Baseline("yi_dob", "DOB hysteresis observer (Yi et al.)", "ch. 1.2, 7.6.1, Figs. 7-18…7-20", _yi_dob,
             runner=_dob_run, details=_dob_details, extra_references=_yi_references,
             notes=("d̂ = Q·(P0⁻¹·y0 − z⁻¹c), P_n = z⁻¹P0 = ψ(1)·(G00 + G10), Q 2nd order at 300 Hz; c = u_ctrl − d̂ "
                    "to both axes; the thesis's outer PI, no linearization, no sync.",
                    "Figs. 7-18/7-19 print no numbers: the thesis says the DOB is 'much higher' at 1 Hz and "
                    "'close' at 10 and 100 Hz.")),
    Baseline("shih_fuzzy", "adaptive fuzzy sync (Shih; Mudi & Pal's self-tuning fuzzy PI)", "ch. 1.2, 7.5.1",
             lambda ref: __import__("baselines.fuzzy").fuzzy.published_gains(ref),
             runner=_fuzzy_run,
             notes=("The thesis's loop with its sync PI replaced by a 7×7 MacVicar-Whelan fuzzy PI on y0 − y1 "
                    "(weighted average) and Mudi & Pal's gain-updating factor α; linear core at α = 1 = D.",)),
    Baseline("liu_observer", "hybrid hysteresis observer + Preisach estimator (Liu et al.)",
             "ch. 4.1, 7.6.4, Figs. 7-25…7-30",
             lambda ref: __import__("baselines.liu").liu.published_gains(ref),
             runner=_liu_run, published="hybrid_observer",
             notes=("ĥ = Prsh(c + u_cmp,k−1) + d̂, d̂ the 100 Hz low-pass of the observer's (û_h − κ·v̂)/10 minus the "
                    "model (eqs. 4.8-4.9, both stacks); u = c + ĥ/(1 − κ) on each axis; the thesis's outer PI on y0 "
                    "as the master command, no sync.",)),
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
