"""A family of foreign stages: drawn parameters, the effect catalogue and the ``foreign:SEED`` spec.

A foreign stage has the thesis's topology (DAQ → amplifier → hysteresis as a voltage loss →
charge circuit → cross-coupled mechanics → interferometer and V_e input, Fig. 2-15 and
eqs. 3.1-3.2, 4.6-4.12, 5.14, 5.20-5.22) with every part realised differently from the twin
and every number drawn around the thesis's from a :class:`numpy.random.Generator` seeded by
the caller. :func:`draw_stage` returns a :class:`ForeignStage`; ``docs/FOREIGN.md`` lists
every range with its reason.

Two generators per seed: ``default_rng([seed, 0])`` draws the stage, ``default_rng([seed, 1])``
the hidden details of the effects (a resonance's frequency, a cyclic error's phases), so
asking for an effect, or for a family, never changes the other draws of the same seed.
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import PiezoLabError
from . import hysteresis as H

__all__ = ["ForeignStage", "ForeignStageError", "draw_stage", "parse_stage_spec", "EFFECTS", "EFFECT_NAMES",
           "FAMILIES", "VE_CONVENTIONS", "THESIS_PATHS", "SAMPLE_RATE_HZ", "DMAX", "path_poles", "path_from_poles"]

SAMPLE_RATE_HZ = 5000.0
"""The thesis's loop rate [Hz] (ch. 2.3)."""
TS_S = 1.0 / SAMPLE_RATE_HZ
DMAX = 4
"""Longest total extra output delay [samples] (drawn 0-2, plus the ``delay`` effect)."""
FAMILIES = tuple(H.FAMILIES)
VE_CONVENTIONS = ("next_row", "same_row")
SPEC_PREFIX = "foreign"


class ForeignStageError(PiezoLabError, ValueError):
    """A foreign stage was asked for wrongly (spec string, key, effect, value); the message names it."""


# ------------------------------------------------------------------------------------------
# the thesis's plant (eqs. 5.20-5.22), the centre of the draws

THESIS_PATHS = {
    "g00": {"k": 5.7512, "n": 0.058, "p": 0.8532, "a1": -0.5537, "a2": 0.739},    # eq. 5.20
    "g01": {"k": 1.263, "n": 0.6407, "p": 0.9787, "a1": -0.7255, "a2": 0.9298},   # eq. 5.21
    "g11": {"k": 4.6959, "n": 0.3285, "p": 0.8939, "a1": -0.6526, "a2": 0.7147},  # eq. 5.22
}
"""G(z) = k z⁻¹(1 + n z⁻¹) / ((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²)) of the thesis, Ts = 200 µs."""
G10_DC_CENTRE = 0.87 * 1.23
"""G10 is missing from the thesis (eq. 5.23 repeats G01); its DC gain [µm/V] is centred on
G01's 0.87 µm/V times the twin's calibrated ratio 1.23 (docs/MODEL.md) and drawn ±30 %."""


def path_poles(a1: float, a2: float, ts: float = TS_S) -> tuple[float, float]:
    """(f_n [Hz], ζ) of the lightly damped pair of 1 + a1 z⁻¹ + a2 z⁻² (z = exp(s Ts))."""
    r = math.sqrt(a2)
    theta = math.acos(-a1 / (2.0 * r))
    wn_ts = math.hypot(theta, math.log(r))
    return wn_ts / (2 * math.pi * ts), -math.log(r) / wn_ts


def path_from_poles(f_n_hz: float, zeta: float, ts: float = TS_S) -> tuple[float, float]:
    """(a1, a2) of the discrete pair with natural frequency f_n [Hz] and damping ζ."""
    wn_ts = 2 * math.pi * f_n_hz * ts
    r = math.exp(-zeta * wn_ts)
    theta = wn_ts * math.sqrt(1.0 - zeta * zeta)
    return -2.0 * r * math.cos(theta), r * r


def dc_gain(k: float, n: float, p: float, a1: float, a2: float) -> float:
    """G(1) of the thesis's path form [µm/V]."""
    return k * (1 + n) / ((1 + p) * (1 + a1 + a2))


# ------------------------------------------------------------------------------------------
# effects: what the diagnosis must find (names of piezo_env.diagnosis.synth.SYNTH_EFFECTS)


@dataclass(frozen=True)
class EffectSpec:
    """One concealable effect: its magnitude's default, unit, accepted range and form."""

    default: float
    unit: str
    lo: float
    hi: float
    form: str
    integer: bool = False


EFFECTS = {
    "creep": EffectSpec(0.03, "fraction of the displacement", 1e-4, 0.2,
                        "thermally activated (sinh-law) relaxation of the stack toward γ·y: log-time over "
                        "~0.05-2 s, then exponential"),
    "rate_dependent_hysteresis": EffectSpec(0.1, "ms", 1e-3, 2.0,
                                            "the voltage loss relaxes toward the static operator's output with "
                                            "time constant τ (output side; the twin relaxes the input)"),
    "delay": EffectSpec(1, "samples", 1, 2, "more output delay on top of the drawn 0-2 samples", integer=True),
    "amplifier_bandwidth": EffectSpec(800.0, "Hz", 50.0, 20000.0,
                                      "an extra first-order pole (cable and load RC) at f after the amplifier"),
    "slew_limit": EffectSpec(25.0, "V/ms", 0.5, 1000.0,
                             "current-limited output: |Δv_amp| ≤ rate·Ts after the amplifier's filter"),
    "resonance": EffectSpec(0.04, "fraction of G00's DC gain", 1e-3, 0.5,
                            "one more structural mode (1.3-2.2 kHz, ζ 0.02-0.05) shared by both inputs and "
                            "both laser paths with drawn participations"),
    "thermal_drift": EffectSpec(4.0, "nm/√s", 0.01, 100.0,
                                "a random walk of the metrology loop (90 % common to both paths), seen by the "
                                "laser only"),
    "charge_leakage": EffectSpec(100.0, "kΩ", 1.0, 1e6,
                                 "a resistor across c_e (the bias resistor a DAQ needs for a floating source): "
                                 "c_e V_e + q_leak = n c_p u_p + n T_em Δ_p, q̇_leak = V_e/R"),
    "cross_coupling": EffectSpec(0.08, "V/V", 1e-3, 0.5,
                                 "static force coupling of the stacks through the flexure: the structure's "
                                 "inputs are [ũ0 + κ ũ1, ũ1 + 0.6 κ ũ0]"),
    "saturation": EffectSpec(50.0, "V", 10.0, 120.0,
                             "soft clamp of the amplifier output: a tanh knee 15 % below the level v_sat"),
    "sensor_nonlinearity": EffectSpec(2.0, "nm", 0.01, 20.0,
                                      "interferometer cyclic error: first harmonic at λ/2 = 316.4 nm of this "
                                      "amplitude plus a second at λ/4 of 0.4×, drawn phases"),
    "quantization": EffectSpec(10, "bits", 6, 18,
                               "a coarser AO converter with ±0.3 LSB differential non-linearity", integer=True),
}
"""Effect name -> :class:`EffectSpec`. Magnitudes are in each effect's own unit."""
EFFECT_NAMES = tuple(EFFECTS)


def _check_effects(effects) -> dict:
    if effects is None:
        return {}
    if not isinstance(effects, dict):
        raise ForeignStageError(f"effects must be a dict {{name: magnitude or True}}, got {type(effects).__name__}")
    out = {}
    for name, val in effects.items():
        if name not in EFFECTS:
            raise ForeignStageError(f"unknown effect {name!r}; the effects are: {', '.join(EFFECT_NAMES)}")
        e = EFFECTS[name]
        if val is None or val is False or (isinstance(val, str) and val.strip().lower() in ("off", "false", "no")):
            continue
        if val is True or (isinstance(val, str) and val.strip().lower() in ("on", "default", "true", "yes")):
            val = e.default
        try:
            x = float(val)
        except (TypeError, ValueError):
            raise ForeignStageError(f"effect {name} = {val!r}: expected a number in {e.unit} or 'on'") from None
        if not math.isfinite(x) or not (e.lo <= x <= e.hi):
            raise ForeignStageError(f"effect {name} = {val!r}: must lie in [{e.lo:g}, {e.hi:g}] {e.unit} "
                                    f"(default {e.default:g})")
        if e.integer:
            if x != int(x):
                raise ForeignStageError(f"effect {name} = {val!r}: must be a whole number of {e.unit}")
            x = int(x)
        out[name] = x
    return out


# ------------------------------------------------------------------------------------------
# the stage


@dataclass(frozen=True, repr=False)
class ForeignStage:
    """Every drawn parameter of one foreign stage (units in the key names).

    Per-actuator values are lists ``[actuator 0, actuator 1]``; per-path values are dicts
    over ``g00, g10, g01, g11`` (y0 ← u0, y0 ← u1, y1 ← u0, y1 ← u1, eq. 5.14). Build it
    with :func:`draw_stage` or :func:`parse_stage_spec`, not by hand.
    """

    seed: int
    spec: str
    family: str
    n_stacks: int
    extra_delay_samples: int
    ve_convention: str
    effects: dict = field(default_factory=dict)
    overrides: dict = field(default_factory=dict)
    daq: dict = field(default_factory=dict)
    amplifier: dict = field(default_factory=dict)
    hysteresis: dict = field(default_factory=dict)
    charge: dict = field(default_factory=dict)
    mechanics: dict = field(default_factory=dict)
    sensing: dict = field(default_factory=dict)
    effect_params: dict = field(default_factory=dict)
    sample_rate_hz: float = SAMPLE_RATE_HZ

    def __repr__(self) -> str:  # short: the parameters are hidden truth (``truth()`` shows them)
        return f"ForeignStage({self.spec!r}, family={self.family!r}, n_stacks={self.n_stacks})"

    def __hash__(self) -> int:  # the dict fields are not hashable; equal stages have equal specs
        return hash(self.spec)

    def describe(self) -> dict:
        """The public description (what a lab would tell a visitor): no hidden parameter."""
        return {"stage": self.spec, "kind": "foreign stage", "family": self.family, "n_stacks": self.n_stacks,
                "sample_rate_hz": self.sample_rate_hz}

    def truth(self) -> dict:
        """Every parameter as a JSON-able dict (for proofs; never written into recordings)."""
        d = {k: copy.deepcopy(getattr(self, k)) for k in (
            "seed", "spec", "family", "n_stacks", "extra_delay_samples", "ve_convention", "effects", "overrides", "daq",
            "amplifier", "hysteresis", "charge", "mechanics", "sensing", "effect_params", "sample_rate_hz")}
        json.dumps(d)  # fails loudly if anything is not JSON-able
        return d

    def with_effects(self, effects: dict | None) -> "ForeignStage":
        """The same stage (same seed, same overrides) with other effects."""
        return draw_stage(self.seed, effects=effects, **self.overrides)

    @property
    def total_delay_samples(self) -> int:
        """Extra output delay [samples] beyond the plant's own z⁻¹: drawn + the delay effect."""
        return int(self.extra_delay_samples + self.effects.get("delay", 0))


def _spec_string(seed, overrides, effects) -> str:
    parts = [f"{k}={overrides[k]}" for k in ("family", "n_stacks", "extra_delay", "ve_convention") if k in overrides]
    parts += [f"{k}={v:g}" for k, v in sorted(effects.items())]
    return f"{SPEC_PREFIX}:{int(seed)}" + (":" + ",".join(parts) if parts else "")


def _u(rng, lo, hi):
    return float(rng.uniform(lo, hi))


def draw_stage(seed: int, *, family: str | None = None, n_stacks: int | None = None, extra_delay: int | None = None,
               ve_convention: str | None = None, effects: dict | None = None) -> ForeignStage:
    """Draw one foreign stage.

    :param seed: the stage's seed (an int ≥ 0): the same seed gives the same stage.
    :param family: force the hysteresis family (``preisach``, ``pi``, ``bouc_wen``), else drawn.
    :param n_stacks: force the stacks in parallel per actuator (1 or 2), else drawn.
    :param extra_delay: force the extra output delay [samples] (0, 1, 2), else drawn.
    :param ve_convention: force ``next_row`` or ``same_row``, else drawn.
    :param effects: ``{effect name: magnitude in its unit, or True for the default}``
        (names of :data:`EFFECTS`); None or {} is a null stage.
    :raises ForeignStageError: a bad seed, family, value or effect (the message names it).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ForeignStageError(f"stage seed = {seed!r}: must be an integer >= 0")
    seed = int(seed)
    if family is not None and family not in FAMILIES:
        raise ForeignStageError(f"family = {family!r}: must be one of {', '.join(FAMILIES)}")
    if n_stacks is not None and n_stacks not in (1, 2):
        raise ForeignStageError(f"n_stacks = {n_stacks!r}: must be 1 or 2 (stacks in parallel per actuator)")
    if extra_delay is not None and extra_delay not in (0, 1, 2):
        raise ForeignStageError(f"extra_delay = {extra_delay!r}: must be 0, 1 or 2 samples")
    if ve_convention is not None and ve_convention not in VE_CONVENTIONS:
        raise ForeignStageError(f"ve_convention = {ve_convention!r}: must be one of {', '.join(VE_CONVENTIONS)}")
    eff = _check_effects(effects)
    overrides = {k: v for k, v in (("family", family), ("n_stacks", n_stacks), ("extra_delay", extra_delay),
                                   ("ve_convention", ve_convention)) if v is not None}
    rng = np.random.default_rng([seed, 0])
    # every draw is made whatever is forced, in a fixed order, so a forced value changes nothing else

    # -- structure ---------------------------------------------------------------
    fam = FAMILIES[int(rng.integers(0, 3))]
    ns = int(rng.choice([1, 2]))
    dly = int(rng.choice([0, 1, 2], p=[0.5, 0.3, 0.2]))
    vec = VE_CONVENTIONS[int(rng.integers(0, 2))]
    fam, ns, dly, vec = family or fam, n_stacks or ns, dly if extra_delay is None else extra_delay, ve_convention or vec

    # -- DAQ (ch. 2.3: NI PCI-6229, 16 bit, ±10 V) -----------------------------------------
    daq = {"ao_bits": int(rng.integers(12, 19)), "ao_range_v": 10.0, "ai_bits": int(rng.integers(14, 19)),
           "ai_range_v": 10.0, "ai_noise_v": _u(rng, 1e-4, 6e-4)}

    # -- amplifier (ch. 2.3: PI E-663, gain 10 ± 0.1, −20…120 V, Fig. 2-13) -------------------
    order = int(rng.choice([1, 2]))
    bw = float(np.exp(rng.uniform(np.log(600.0), np.log(4000.0))))
    amp = {"gain": [_u(rng, 9.7, 10.3), _u(rng, 9.7, 10.3)], "order": order,
           "bandwidth_hz": [bw * _u(rng, 0.95, 1.05), bw * _u(rng, 0.95, 1.05)]}
    has_slew = rng.random() < 0.3
    slew = _u(rng, 60.0, 200.0)
    amp["slew_v_per_ms"] = slew if has_slew else 0.0
    amp["v_min_v"] = _u(rng, -20.0, -10.0)
    amp["v_max_v"] = _u(rng, 100.0, 120.0)

    # -- hysteresis (ch. 3; the loss scale of docs/MODEL.md's unit convention) -------------
    hy = {"family": fam, "orientation": "ccw" if rng.random() < 0.7 else "cw",
          "loss_slope": _u(rng, 0.66, 0.70), "width_v": _u(rng, 1.2, 3.0), "scale_1": _u(rng, 0.96, 1.04),
          "relay": {"density": "gaussian" if rng.random() < 0.5 else "lorentzian", "r0_v": _u(rng, 0.0, 10.0),
                    "sigma_r_v": _u(rng, 3.0, 15.0), "m0_v": _u(rng, 10.0, 50.0), "sigma_m_v": _u(rng, 15.0, 60.0)},
          "play": {}, "bouc_wen": {}}
    n_play = int(rng.integers(8, 13))
    r_max = _u(rng, 12.0, 30.0)
    q = _u(rng, 0.8, 1.4)
    ell = _u(rng, 6.0, 20.0)
    r = r_max * ((np.arange(n_play) + 1.0) / n_play) ** q
    w = np.exp(-r / ell) * rng.uniform(0.5, 1.5, n_play)
    hy["play"] = {"thresholds_v": [float(x) for x in r], "weights": [float(x) for x in w]}
    beta = 1.0 / _u(rng, 5.0, 20.0)
    hy["bouc_wen"] = {"a": 1.0, "beta_per_v": beta, "gamma_per_v": beta * _u(rng, -0.6, 0.6)}
    for other in ("relay", "play", "bouc_wen"):  # drawn for every family (stable seeds), kept for the one used
        if other != {"preisach": "relay", "pi": "play", "bouc_wen": "bouc_wen"}[fam]:
            del hy[other]
    kind, m, ht = _table(hy)
    cal = H.calibrate(kind, m, ht)
    sigma = -cal["native_sign"] if hy["orientation"] == "ccw" else cal["native_sign"]
    kappa = hy["width_v"] / cal["width_v"]
    hy.update({"kind": kind, "sigma": sigma, "kappa": kappa, "h_rest": cal["h_rest"],
               "s_lin": hy["loss_slope"] - sigma * kappa * cal["slope"]})

    # -- charge circuit (eqs. 4.6-4.12; ch. 2: c_p 1.8 µF, c_e 84 µF, T_em 4.95) ----------
    cp = _u(rng, 1.5, 2.2)
    tem = _u(rng, 3.0, 7.0)
    ce = _u(rng, 60.0, 100.0)
    ch = {"n_stacks": ns, "c_p_uF_per_stack": [cp * _u(rng, 0.97, 1.03), cp * _u(rng, 0.97, 1.03)],
          "t_em_per_stack": [tem * _u(rng, 0.97, 1.03), tem * _u(rng, 0.97, 1.03)],
          "c_e_uF": [ce * _u(rng, 0.98, 1.02), ce * _u(rng, 0.98, 1.02)]}

    # -- mechanics (eqs. 5.14, 5.20-5.22) ---------------------------------------------------
    # one flexure: every path goes through the same ~950 Hz mode (989/943/935 Hz in 5.20-5.22),
    # so the mode's frequency, damping and the real pole move together, each path a little apart
    f_stage = _u(rng, 0.8, 1.2)
    zeta_stage = float(np.exp(rng.uniform(np.log(0.6), np.log(1.6))))
    p_stage = _u(rng, -0.06, 0.01)
    mech = {"mode_factor": f_stage, "damping_factor": zeta_stage, "real_pole_shift": p_stage}
    for name, centre in (("g00", "g00"), ("g10", "g01"), ("g01", "g01"), ("g11", "g11")):
        c = THESIS_PATHS[centre]
        f_n, zeta = path_poles(c["a1"], c["a2"])
        f_n *= f_stage * _u(rng, 0.97, 1.03)
        zeta *= zeta_stage * _u(rng, 0.85, 1.15)
        p = min(c["p"] + p_stage + _u(rng, -0.01, 0.01), 0.985)
        nz = min(max(c["n"] + _u(rng, -0.15, 0.15), -0.9), 0.95)
        dc_centre = G10_DC_CENTRE if name == "g10" else dc_gain(**c)
        dc = dc_centre * _u(rng, 0.7, 1.3)
        a1, a2 = path_from_poles(f_n, zeta)
        k = dc * (1 + p) * (1 + a1 + a2) / (1 + nz)
        mech[name] = {"k": k, "n": nz, "p": p, "a1": a1, "a2": a2, "f_n_hz": f_n, "zeta": zeta, "dc_um_per_v": dc}
        if not (abs(p) < 1 and a2 < 1 and abs(a1) < 1 + a2):
            raise ForeignStageError(f"drawn path {name} is unstable (p={p}, a1={a1}, a2={a2}): a bug in the ranges")
    mech["travel_um"] = 16.0

    # -- sensing (ch. 2.2: Agilent 10705A, 0.3 nm) -----------------------------------------
    sens = {"laser_resolution_nm": [_u(rng, 0.15, 1.2), _u(rng, 0.15, 1.2)],
            "laser_noise_nm": [_u(rng, 0.5, 3.0), _u(rng, 0.5, 3.0)], "laser_rho": _u(rng, 0.0, 0.6)}

    # -- hidden details of the effects (their own generator) -------------------------------
    erng = np.random.default_rng([seed, 1])
    ep = {"resonance": {"f_hz": _u(erng, 1300.0, 2200.0), "zeta": _u(erng, 0.02, 0.05),
                        "in": [_u(erng, 0.6, 1.0), _u(erng, 0.6, 1.0)], "out": [_u(erng, 0.6, 1.0), _u(erng, -1.0, 1.0)]},
          "sensor_nonlinearity": {"phase_rad": [_u(erng, 0, 2 * np.pi) for _ in range(4)]},
          "quantization": {"dnl_phase_rad": _u(erng, 0, 2 * np.pi)},
          "thermal_drift": {"common_fraction": 0.9},
          "creep": {"b_um_per_unit": 0.5, "tau_final_s": 2.0}}

    return ForeignStage(seed=seed, spec=_spec_string(seed, overrides, eff), family=fam, n_stacks=ns,
                        extra_delay_samples=dly, ve_convention=vec, effects=eff, overrides=overrides, daq=daq, amplifier=amp,
                        hysteresis=hy, charge=ch, mechanics=mech, sensing=sens, effect_params=ep)


def _table(hy: dict):
    """(kind, m, ht) of a stage's hysteresis operator from its drawn shape parameters."""
    fam = hy["family"]
    if fam == "preisach":
        d = hy["relay"]
        ht, m = H.relay_table(d["density"], d["r0_v"], d["sigma_r_v"], d["m0_v"], d["sigma_m_v"])
    elif fam == "pi":
        ht, m = H.play_table(hy["play"]["thresholds_v"], hy["play"]["weights"])
    else:
        b = hy["bouc_wen"]
        ht, m = H.bouc_wen_table(b["a"], b["beta_per_v"], b["gamma_per_v"])
    return H.FAMILIES[fam], m, ht


# ------------------------------------------------------------------------------------------
# the spec string of the CLI: foreign:SEED[:key=value,...]

_SPEC_KEYS = {"family": str, "n_stacks": int, "extra_delay": int, "ve_convention": str}


def parse_stage_spec(spec: str) -> ForeignStage:
    """``"foreign:SEED"`` or ``"foreign:SEED:key=value,..."`` → :class:`ForeignStage`.

    Keys: ``family`` (preisach, pi, bouc_wen), ``n_stacks`` (1, 2), ``extra_delay`` (0, 1, 2),
    ``ve_convention`` (next_row, same_row), and any effect name of :data:`EFFECTS` with a
    magnitude in its unit or ``on`` for the default, e.g. ``foreign:7:n_stacks=1,creep=on``.

    :raises ForeignStageError: the message names the part of the string that is wrong.
    """
    if not isinstance(spec, str):
        raise ForeignStageError(f"stage spec must be a string like 'foreign:7', got {type(spec).__name__}")
    s = spec.strip()
    parts = s.split(":", 2)
    if len(parts) < 2 or parts[0] != SPEC_PREFIX:
        raise ForeignStageError(f"stage spec {spec!r}: expected 'foreign:SEED' or 'foreign:SEED:key=value,...'")
    try:
        seed = int(parts[1])
    except ValueError:
        raise ForeignStageError(f"stage spec {spec!r}: the seed {parts[1]!r} is not an integer") from None
    if seed < 0:
        raise ForeignStageError(f"stage spec {spec!r}: the seed must be >= 0")
    kw: dict = {}
    effects: dict = {}
    if len(parts) == 3:
        for item in parts[2].split(","):
            item = item.strip()
            if not item:
                continue
            if "=" not in item:
                raise ForeignStageError(f"stage spec {spec!r}: {item!r} is not of the form key=value")
            key, val = (x.strip() for x in item.split("=", 1))
            if key in kw or key in effects:
                raise ForeignStageError(f"stage spec {spec!r}: key {key!r} is given twice")
            if key in _SPEC_KEYS:
                if _SPEC_KEYS[key] is int:
                    try:
                        kw[key] = int(val)
                    except ValueError:
                        raise ForeignStageError(f"stage spec {spec!r}: {key}={val!r} is not an integer") from None
                else:
                    kw[key] = val
            elif key in EFFECTS:
                effects[key] = val
            else:
                raise ForeignStageError(f"stage spec {spec!r}: unknown key {key!r}; keys are "
                                        f"{', '.join(_SPEC_KEYS)} and the effects {', '.join(EFFECT_NAMES)}")
    return draw_stage(seed, effects=effects, **kw)
