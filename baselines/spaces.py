"""The tunable parameters of each added compared method, in the form of ``control.gains.GAIN_BOUNDS``.

``PARAMETER_SPACES[method][name] = (low, high, log scale, unit, description)``: a box a tuner
can sample (``piezo-lab tune --method NAME``, :mod:`tuners.method_tune`, tunes it). The gains the
thesis's loop shares keep ``GAIN_BOUNDS``'s boxes, so that every method is searched over the same
outer PI, F(z) and linearization ranges; a method's own parameters get their own. Integer
parameters are listed in :data:`INTEGER`. :func:`published_point` gives a method's default
(published) point for a reference, :func:`baseline_with` the method at any point of its box,
:func:`baseline_at` any method (``thesis`` too) at a tuned point.

:data:`ROBUST_STABILITY` says, per method, whether the small-gain constraint of
``piezo_env.stability`` (the thesis's loop, sync modes off/stage2/both) applies to it.
"""

from __future__ import annotations

from dataclasses import replace

from piezo_env.control.gains import GAIN_BOUNDS

from .methods import TS, get

__all__ = ["PARAMETER_SPACES", "INTEGER", "ROBUST_STABILITY", "published_point", "baseline_with", "baseline_at"]

_OUTER = {k: GAIN_BOUNDS[k] for k in ("kp", "ki", "beta_f")}
_LIN = {k: GAIN_BOUNDS[k] for k in ("k_a0", "k_a1", "beta_f1")}
_N_PLAYS = {"n_plays": (4, 24, False, "1", "thresholds of the PI operator r_i = i·max(u)/n, fitted on the zigzag "
                                           "(eq. P4; default 10)")}

PARAMETER_SPACES: dict[str, dict[str, tuple]] = {
    "inverse_prandtl": dict(_N_PLAYS),
    "inverse_prandtl_pi": {**_N_PLAYS, **_OUTER},
    "master_command": {**_OUTER, **_LIN},
    "koren_ccc": {**_OUTER, **_LIN,
                  "w_p": (0.0, 1.2, False, "V/µm", "sync-error compensator W(z) proportional gain (eq. K3; default "
                                                   "the thesis's Dp 0.21)"),
                  "w_i": (0.0, 0.4, False, "V/µm per tick", "W(z) integral gain (eq. K3; default the thesis's Di 0.02)")},
    "robust_ccc": {**_OUTER, **_LIN,
                   "k_i_per_s": (1.0, 3000.0, True, "V/µm per s", "the sync unit C = k/s (ch. 7.5.2; default 100, the "
                                                                  "thesis's Di; the literal 1/s is the box's low end)")},
}
INTEGER = frozenset({"n_plays"})
ROBUST_STABILITY = {
    "inverse_prandtl": "not applicable: open loop (no feedback), stable when the plant is",
    "inverse_prandtl_pi": "applies: the thesis's outer loop with sync and linearization off (the feed-forward is "
                          "outside the loop)",
    "master_command": "applies: the thesis's loop, sync mode off",
    "koren_ccc": "not applicable as it stands: a tracking loop per axis, not a loop of piezo_env.stability "
                 "(the linear model would need a second C·F path)",
    "robust_ccc": "applies: the thesis's loop, sync mode stage2 with D = k·Ts/(1 − z⁻¹)",
}

_GAIN_NAMES = {"kp", "ki", "beta_f", "k_a0", "k_a1", "beta_f1", "w_p", "w_i"}

# Yi et al.'s DOB (baselines/dob.py): the outer PI's box, and the observer's Q and nominal gain
PARAMETER_SPACES["yi_dob"] = {
    **_OUTER,
    "q_hz": (30.0, 1000.0, True, "Hz", "corner of each first-order stage of the DOB's Q (eq. D3; default 300, the "
                                       "identification band of G, eq. 5.19)"),
    "q_order": (1, 4, False, "1", "stages n of Q (eq. D3; default 2)"),
    "nominal_scale": (0.5, 2.0, True, "1", "nominal gain ρ·P_n relative to ψ(1)·G (eq. D2; default 1)"),
}
INTEGER = INTEGER | {"q_order"}
ROBUST_STABILITY["yi_dob"] = (
    "not applicable as it stands: the DOB is an inner loop (Q·P0⁻¹ on y0, z⁻¹Q on c) that the model of "
    "piezo_env.stability does not have, and it treats the hysteresis as a disturbance, not as the bounded "
    "uncertainty of ch. 6.4; its own condition is the small gain ‖z⁻¹Q·Δ_m‖∞ < 1 on the linear model error "
    "Δ_m = P/P_n − 1 (baselines.dob.model_error_margin)")
_GAIN_NAMES |= {"q_hz", "q_order", "nominal_scale"}

# shih_fuzzy (baselines/fuzzy.py, eqs. F1-F4): the scaling gains and the adaptation rate of α
PARAMETER_SPACES["shih_fuzzy"] = {
    **_OUTER, **_LIN,
    "g_e": (1.0, 1000.0, True, "1/µm", "input scaling of ε = y0 − y1 (F1; default 1/0.03: e = 1 at 30 nm)"),
    "g_de": (1.0, 10000.0, True, "1/µm", "input scaling of Δε (F1; default 10.5·g_e, the thesis's Dp/Di)"),
    "g_u": (1e-5, 0.1, True, "V", "output scaling (F4; default 0.0006: the linear core at α = 1 is D = (0.21, 0.02))"),
    "gamma": (0.0, 1.0, False, "1", "adaptation rate of Mudi & Pal's α (F3; default 1, their instantaneous α; "
                                    "0 freezes α = 1)"),
}
ROBUST_STABILITY["shih_fuzzy"] = (
    "not applicable as a certificate: piezo_env.stability checks a linear D(z), the fuzzy unit is nonlinear and "
    "time-varying (α). Its surface's slopes are in [0, 1] and α in [0, 1], so each increment is bounded by the "
    "linear core's, |Δu| ≤ g_u·(g_e|ε| + g_de|Δε|); the constraint on that core (Dp = g_u·g_de, Di = g_u·g_e, sync "
    "mode stage2) is a check of the core only, not a certificate of the fuzzy loop")
_GAIN_NAMES |= {"g_e", "g_de", "g_u", "gamma"}


# liu_observer (baselines/liu.py, eqs. L1-L6): the outer PI's box, the blend corner and the compensation gain;
# the observer's constants (circuit, amplifier, κ) are measured quantities of the stage, not gains to search
PARAMETER_SPACES["liu_observer"] = {
    **_OUTER,
    "f_blend_hz": (1.0, 2000.0, True, "Hz", "corner f_b of the observer/Preisach-estimator blend (eq. L4; default 100: "
                                           "the observer below, the model's increments above)"),
    "k_h": (0.0, 1.5, False, "1", "compensation gain of the hysteresis estimate (eq. L5; default 1, the estimate "
                                  "compensated in full)"),
}
ROBUST_STABILITY["liu_observer"] = (
    "applies: the thesis's loop with sync mode off and the linearization off. With the loss linear (slope κ) the "
    "observer reads ĥ_obs = 0 and the Preisach estimator's slope at a reversal is 0, so the compensation adds "
    "nothing to the linear loop of piezo_env.stability, whose actuator ψ_i(z) is exactly the plant that an exact "
    "estimate leaves (loss slope q00 = κ); what the estimate misses is the residue that ch. 6.4's uncertainty "
    "covers. Outside the model: a mismatch of κ closes a loop through the blend of gain |Δκ|/(1 − κ), and the "
    "hysteretic loop u_cmp → h(u) → ĥ of gain k_h·h′/(1 − κ), < 1 where the loss's slope κ + h′ < 1 (eq. L5)")
_GAIN_NAMES |= {"f_blend_hz", "k_h"}


# the lab's own earlier baselines (baselines/methods.py): the gains they run, in the same boxes
PARAMETER_SPACES["plain_pi"] = dict(_OUTER)
PARAMETER_SPACES["simple_linearization"] = {**_OUTER, **_LIN}
PARAMETER_SPACES["master_slave"] = {
    **_OUTER, **_LIN,
    "sync_kp": (0.0, 1.2, False, "V/µm", "the slave's PI on y0 − y1, proportional (default 0.3, docs/BASELINES.md)"),
    "sync_ki": (0.0, 0.4, False, "V/µm per tick", "the slave's PI, integral (default 0.3)"),
}
ROBUST_STABILITY["plain_pi"] = "applies: the thesis's outer loop with sync and linearization off"
ROBUST_STABILITY["simple_linearization"] = "applies: the thesis's loop, sync mode off"
ROBUST_STABILITY["master_slave"] = (
    "not applicable as it stands: the slave axis gets no master command and tracks y0 through its own PI, a "
    "loop structure (sync mode master_slave) that the model of piezo_env.stability does not have")
_GAIN_NAMES |= {"sync_kp", "sync_ki"}
PARAMETER_SPACES["charge_feedback"] = dict(_OUTER)
ROBUST_STABILITY["charge_feedback"] = (
    "not applicable as it stands: the outer PI closes on the charge estimate K·V_e + C, not on the laser, a "
    "feedback path (through the charge circuit of eq. 4.6) that the model of piezo_env.stability does not have")


def _check(method: str, params: dict) -> dict:
    try:
        space = PARAMETER_SPACES[method]
    except KeyError:
        raise KeyError(f"no parameter space for {method!r}; known: {', '.join(PARAMETER_SPACES)}") from None
    unknown = set(params) - set(space)
    if unknown:
        raise KeyError(f"{method}: unknown parameter(s) {sorted(unknown)}; its space: {sorted(space)}")
    for k, v in params.items():
        lo, hi = space[k][:2]
        if not lo <= v <= hi:
            raise ValueError(f"{method}: {k} = {v} outside its box [{lo}, {hi}] {space[k][3]}")
        if k in INTEGER and int(v) != v:
            raise ValueError(f"{method}: {k} = {v} must be an integer")
    return params


def published_point(method: str, reference: str) -> dict:
    """The method's default (published) values of its space's parameters at ``reference``."""
    _check(method, {})
    space = PARAMETER_SPACES[method]
    g = get(method).gains(reference)
    out = {}
    for k in space:
        if k == "n_plays":
            from .prandtl import N_PLAYS

            out[k] = N_PLAYS
        elif k == "k_i_per_s":
            out[k] = g.sync_ki / TS
        else:
            out[k] = getattr(g, k)
    return out


#: the PI operators identified for ``baseline_with``: (twin digest, n_plays) -> model
_PI_MODELS_N: dict = {}


def baseline_with(method: str, **params):
    """The method with ``params`` (a point of its space) instead of its defaults, for every
    reference: a :class:`baselines.methods.Baseline` that ``evaluate`` can run."""
    _check(method, params)
    b = get(method)
    over = {k: v for k, v in params.items() if k in _GAIN_NAMES}
    if "k_i_per_s" in params:
        over["sync_ki"] = float(params["k_i_per_s"]) * TS
    rule = (lambda ref: replace(b.gains(ref), **over)) if over else b.gains
    ff = b.feedforward
    if "n_plays" in params:
        n = int(params["n_plays"])

        def ff(sim, reference, _n=n):
            from .prandtl import identify_pi, pi_feedforward

            key = (sim.params.digest(), _n)
            if key not in _PI_MODELS_N:          # once per twin and n (a tuner asks for many points)
                _PI_MODELS_N[key] = identify_pi(sim, n=_n)
            return pi_feedforward(_PI_MODELS_N[key], reference.values)

    return replace(b, gains=rule, feedforward=ff)


def baseline_at(method: str, point: dict):
    """A :class:`baselines.methods.Baseline` that runs ``method`` at ``point`` (every reference): for
    ``thesis`` the thesis's controller with ``point``'s gains over each reference's Table 7-1 gains (the box
    ``GAIN_BOUNDS``), for another method :func:`baseline_with` (its box in :data:`PARAMETER_SPACES`)."""
    if method == "thesis":
        b = get("thesis")
        over = {k: float(v) for k, v in point.items()}
        return replace(b, gains=lambda ref, _b=b.gains: replace(_b(ref), **over))
    return baseline_with(method, **point)
