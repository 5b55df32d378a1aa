"""System identification of the stage from recordings (thesis ch. 4.3, 5.1, 5.2).

* :mod:`.charge` — ``T_em`` from a slow ramp (eqs. 4.6-4.12, root choice of Fig. 4-9/4-10).
* :mod:`.preisach_fit` — the 10 factored Everett coefficients of the voltage loss from a
  zigzag with nested reversals (eqs. 5.2-5.6, with ``P(α, α) = 0`` built in).
* :mod:`.linear` — the cross-coupled G of eq. 5.14 from one-axis chirps (eq. 5.17) by
  subspace identification (``nfoursid``, the thesis's N4SID), MATLAB-style fit %.
* :mod:`.common` — named errors, input checks, the charge observer (eqs. 4.8-4.9).

:func:`identify` chains them and returns parameter overrides for
:class:`~piezo_env.params.TwinParams`::

    overrides = identify(ramp=rec_ramp, zigzag=rec_zigzag, chirps={0: rec_c0, 1: rec_c1})
    twin = TwinParams(overrides)

Recordings are Simulator ``Result.signals`` dicts (:meth:`piezo_env.Simulator.open_loop_axis`
makes the one-axis runs on the twin) or
:class:`piezo_env.recording.Recording` objects (:func:`.common.signal_of`).
"""

from __future__ import annotations

import numpy as np

from ..params import ParameterError, TwinParams
from .charge import TemResult, estimate_t_em, twin_equivalent_gamma
from .common import IdentificationError, InputDataError, RankDeficientError, TemError, signal_of
from .preisach_fit import PreisachFit, fit_preisach, replay_loss

__all__ = ["identify", "identify_stage", "estimate_t_em", "TemResult", "twin_equivalent_gamma", "fit_preisach", "PreisachFit",
           "identify_plant", "identify_path", "nrmse_fit", "IdentificationError", "InputDataError",
           "RankDeficientError", "TemError"]


def __getattr__(name):  # the linear step needs pandas/nfoursid (extra "ident"): import on use
    if name == "identify_stage":
        from .stage import identify_stage

        return identify_stage
    if name in ("identify_plant", "identify_path", "nrmse_fit", "chirp_recordings", "LinearModel", "PathModel"):
        from . import linear

        return getattr(linear, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _has_axis(rec, axis: int) -> bool:
    try:
        for kind in ("u", "y", "v_e"):
            signal_of(rec, kind, axis)
    except InputDataError:
        return False
    return bool(np.any(signal_of(rec, "u", axis) != 0))


def identify(ramp=None, zigzag=None, chirps=None, *, chirps_val=None, params: TwinParams | None = None,
             gamma_n_per_um: float | None = None, ramp_axis: int = 0, zigzag_axis: int = 0,
             preisach_rows: str = "thesis+envelope", linear_source: str = "observer", order: int = 3,
             return_details: bool = False, progress=None):
    """Identify what the recordings allow and return ``TwinParams`` overrides (flat dict).

    :param ramp: slow-ramp recording → ``charge.t_em`` (:func:`.charge.estimate_t_em`, on
        ``ramp_axis``).
    :param zigzag: zigzag recording → ``hysteresis.coeffs`` (axis ``zigzag_axis``) and, if
        the other axis is in the recording too, ``hysteresis.scale_1`` (the other axis's
        loss relative to this one, least squares of the two fitted models replayed on the
        same input; ``zigzag_axis`` must then be 0, the twin's reference actuator).
    :param chirps: ``{driven_axis: recording}`` one-axis chirps → ``mechanics.gIJ_*`` of the
        structured fits (eqs. 5.20-5.22 form) for g00, g01, g11, and
        ``mechanics.g10_ratio = G10(1)/G01(1)`` when both axes were driven (the twin models
        G10 as a multiple of G01).
    :param chirps_val: validation recordings for the fit % (same layout as ``chirps``).
    :param params: the known constants (``c_e``, ``c_p``, ``n_parallel``, amplifier gain,
        relay plane, and T_em when no ramp is given); default ``TwinParams()``.
    :param gamma_n_per_um: stiffness Γ for eq. 4.12; default ``params["charge.gamma_n_per_um"]``
        (90.2 N/µm, which the twin's mechanics do not match: for a twin recording pass
        :func:`twin_equivalent_gamma`).
    :param return_details: also return ``{"t_em": TemResult, "preisach": {axis: PreisachFit},
        "linear": LinearModel}``.
    :param progress: ``progress(done, total, what)``, called after each identification step
        (T_em, Preisach, plant: those the recordings allow), or None.
    :raises IdentificationError: (subclasses) bad data, rank deficiency, no T_em root, or
        identified values that ``TwinParams`` rejects (the message names them).
    """
    from ..progress import step_counter

    step = step_counter(progress, (ramp is not None) + (zigzag is not None) + (chirps is not None))
    p = params if params is not None else TwinParams()
    c_e, c_p, n_par = p["charge.c_e_uF"], p["charge.c_p_uF"], p["charge.n_parallel"]
    gain, u_lo, u_hi = p["amplifier.gain"], p["hysteresis.u_lo"], p["hysteresis.u_hi"]
    out: dict = {}
    details: dict = {}
    t_em = p["charge.t_em"]
    if ramp is not None:
        g = p["charge.gamma_n_per_um"] if gamma_n_per_um is None else gamma_n_per_um
        r = estimate_t_em(signal_of(ramp, "u", ramp_axis), signal_of(ramp, "y", ramp_axis),
                          signal_of(ramp, "v_e", ramp_axis), c_e, c_p, g, n_par, gain=gain)
        t_em = r.t_em
        out["charge.t_em"] = float(t_em)
        details["t_em"] = r
        step("T_em (ramp)")
    if zigzag is not None:
        kw = dict(t_em=t_em, c_e_uF=c_e, c_p_uF=c_p, n_parallel=n_par, gain=gain, u_lo=u_lo, u_hi=u_hi,
                  rows=preisach_rows)
        fits = {zigzag_axis: fit_preisach(signal_of(zigzag, "u", zigzag_axis), signal_of(zigzag, "y", zigzag_axis),
                                          signal_of(zigzag, "v_e", zigzag_axis), **kw)}
        out["hysteresis.coeffs"] = tuple(float(c) for c in fits[zigzag_axis].coeffs)
        other = 1 - zigzag_axis
        if zigzag_axis == 0 and _has_axis(zigzag, other):
            f1 = fit_preisach(signal_of(zigzag, "u", other), signal_of(zigzag, "y", other),
                              signal_of(zigzag, "v_e", other), **kw)
            fits[other] = f1
            m0 = replay_loss(f1.u_in, fits[0].coeffs, u_lo, u_hi)
            m1 = replay_loss(f1.u_in, f1.coeffs, u_lo, u_hi)
            out["hysteresis.scale_1"] = float(np.dot(m1, m0) / np.dot(m0, m0))
        details["preisach"] = fits
        step("Preisach (zigzag)")
    if chirps is not None:
        from .linear import identify_plant

        try:
            lm = identify_plant(chirps, chirps_val, source=linear_source, order=order, t_em=t_em, c_e_uF=c_e,
                                c_p_uF=c_p, n_parallel=n_par)
        except np.linalg.LinAlgError as e:
            from .stage import NumericalError

            raise NumericalError(f"the chirp identification failed ({e}): the observer's u_p does not explain the "
                                 f"laser; give all four recordings (ramp, zigzag, chirp0, chirp1) so that the "
                                 f"alignment, topology and Γ are estimated (identify_stage)") from None
        for name, pm in lm.paths.items():
            st = pm.structured
            pmax = float(np.max(np.abs(np.r_[np.roots([1.0, st["a1"], st["a2"]]), -st["pole"]])))
            if not pmax < 1.0:
                from .stage import UnstableModelError

                raise UnstableModelError(
                    f"{name.upper()} identified unstable (|pole| {pmax:.4g}) with the thesis's assumptions (V_e one "
                    f"row after its command, n_parallel = {n_par}, T_em = {t_em:.4g}): give all four recordings "
                    f"(ramp, zigzag, chirp0, chirp1) so that the alignment, topology and Γ are estimated "
                    f"(identify_stage, docs/IDENTIFICATION.md)")
        for name in ("g00", "g01", "g11"):
            if name in lm.paths:
                for key, v in lm.paths[name].structured.items():
                    out[f"mechanics.{name}_{key}"] = float(v)
        if "g10" in lm.paths and "g01" in lm.paths:
            out["mechanics.g10_ratio"] = float(lm.paths["g10"].dc_gain / lm.paths["g01"].dc_gain)
        details["linear"] = lm
        step("2x2 plant (chirps)")
    try:
        TwinParams({**p.as_dict(), **out})
    except ParameterError as e:
        raise IdentificationError(f"the identified values are not a valid twin: {e}") from None
    return (out, details) if return_details else out
