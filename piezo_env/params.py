"""The twin's parameter set: every physical constant with its unit and thesis source.

One flat table of named parameters (``section.name``), each with a default, a unit, the
place in the thesis (or the assumption) it comes from, and a validity rule. A
:class:`TwinParams` holds the values; it loads from and saves to TOML or JSON, and it
rejects unknown keys and non-physical values by name.

Voltages: the controller and the hysteresis model work in *DAQ-referred volts* (V at the
amplifier input, the thesis's ``u`` of chapters 3, 5 and 6); the charge circuit works in
piezo-side volts (amplifier output). ``docs/MODEL.md`` explains the convention.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from .errors import PiezoLabError
from .layout import DMAX

__all__ = ["ParamSpec", "SPECS", "TwinParams", "ParameterError", "fold_effects"]


class ParameterError(PiezoLabError, ValueError):
    """A parameter file or value is invalid; the message names the parameter."""


@dataclass(frozen=True)
class ParamSpec:
    """Description of one parameter.

    :param name: dotted name ``section.key``.
    :param default: default value (float, int, str or tuple of floats).
    :param unit: physical unit ("" if dimensionless).
    :param source: thesis section / equation, or the stated assumption.
    :param rule: validity rule: "positive", "nonnegative", "finite", "unit_interval"
        (0 <= x < 1), "int_nonneg", "choice:a|b", "vector:N" (N finite floats).
    :param doc: one-line meaning.
    :param maximum: the largest accepted value (sizes and counts), with ``why_max`` its reason.
    """

    name: str
    default: Any
    unit: str
    source: str
    rule: str
    doc: str
    maximum: float | None = None
    why_max: str = ""


def _g(name, k, zero, pole, a1, a2, eq):
    sec = f"mechanics.{name}"
    return [
        ParamSpec(f"{sec}_gain", k, "µm/V", eq, "finite", f"{name.upper()} numerator gain (µm per DAQ-referred volt of u_p)"),
        ParamSpec(f"{sec}_zero", zero, "", eq, "finite", f"{name.upper()} numerator factor (1 + zero·z⁻¹)"),
        ParamSpec(f"{sec}_pole", pole, "", eq, "finite", f"{name.upper()} real-pole factor (1 + pole·z⁻¹)"),
        ParamSpec(f"{sec}_a1", a1, "", eq, "finite", f"{name.upper()} resonance factor (1 + a1·z⁻¹ + a2·z⁻²), a1"),
        ParamSpec(f"{sec}_a2", a2, "", eq, "finite", f"{name.upper()} resonance factor, a2"),
    ]


SPECS: list[ParamSpec] = [
    # --- timing (Fig. 2-15) ---
    ParamSpec("timing.sample_rate_hz", 5000.0, "Hz", "ch. 2.3: 5 kHz DAQ clock (the text's '20 µs' is a typo for 200 µs)", "positive", "loop rate"),
    ParamSpec("timing.extra_delay_samples", 0, "samples", "assumption: the z⁻¹ of eqs. 5.20-5.22 is the loop's one read-compute-write delay; extra delay is an option for mismatch studies", "int_nonneg", "additional output delay beyond the one in G", DMAX, f"the kernel's delay line holds {DMAX} samples"),
    # --- amplifier (PI E-663, ch. 2.3, Fig. 2-13) ---
    ParamSpec("amplifier.gain", 10.0, "V/V", "ch. 2.3: E-663 gain 10 ± 0.1", "positive", "voltage gain"),
    ParamSpec("amplifier.v_min", -20.0, "V", "ch. 2.3: E-663 output −20 … 120 V", "finite", "lowest output voltage"),
    ParamSpec("amplifier.v_max", 120.0, "V", "ch. 2.3: E-663 output −20 … 120 V", "finite", "highest output voltage"),
    ParamSpec("amplifier.r_out_ohm", 50.0, "Ω", "calibrated (docs/CALIBRATION.md; Fig. 2-13 is missing from the text): 922 Hz small-signal bandwidth at the 3.45 µF load, the margin the published loop needs near 2.5 kHz", "positive", "effective output resistance"),
    ParamSpec("amplifier.bw_max_hz", 30000.0, "Hz", "assumption: unloaded small-signal bandwidth", "positive", "bandwidth cap at no load"),
    ParamSpec("amplifier.slew_v_per_ms", 0.0, "V/ms", "option (0 disables): current-limited slew rate", "nonnegative", "output slew-rate limit"),
    # --- charge circuit (ch. 4.2, eqs. 4.4-4.12) ---
    ParamSpec("charge.c_p_uF", 1.8, "µF", "Table 2-1 / ch. 4.3.2: 1800 nF per PSt 150/5x5/7 stack", "positive", "capacitance of one stack"),
    ParamSpec("charge.n_parallel", 2, "", "eq. 4.10-4.12: two stacks in parallel per actuator (T_em2 = 2 T_em, c_p2 = 2 c_p)", "int_pos", "stacks per actuator", 64, "a stack count beyond 64 per actuator is not a stage"),
    ParamSpec("charge.c_e_uF", 84.0, "µF", "ch. 2.3, Fig. 2-14: 8 Mylar capacitors in parallel", "positive", "external charge-measuring capacitor"),
    ParamSpec("charge.t_em", 4.95, "N/V = µC/µm", "ch. 4.3.2: root kept from eq. 4.12 (the other root 32.81 is rejected by Fig. 4-9/4-10)", "positive", "electromechanical ratio of one stack"),
    ParamSpec("charge.gamma_n_per_um", 90.2, "N/µm", "ch. 4.3.1: ANSYS, 150 N gives 1.663 µm", "positive", "stiffness Γ between F_p and Δ_p"),
    # --- hysteresis (ch. 3; twin's truth, in DAQ-referred volts) ---
    ParamSpec("hysteresis.kind", "poly", "", "eq. 3.6 polynomial or tabulated Everett function", "choice:poly|table", "Everett form"),
    ParamSpec("hysteresis.coeffs", (0.655, 0.0129, -0.0129, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "V/V^k", "calibrated (docs/CALIBRATION.md), loss slope 0.655 from the unit convention of docs/MODEL.md: P(α,β) = (α−β)·Σ q_ij α^i β^j (eq. 3.6 with P(α,α)=0)", "vector:10", "Everett coefficients q00,q10,q01,q20,q11,q02,q30,q21,q12,q03 of the voltage loss u_h"),
    ParamSpec("hysteresis.u_lo", -2.0, "V", "relay plane = amplifier range −20…120 V referred to the DAQ side", "finite", "lower edge of the Preisach plane (DAQ-referred)"),
    ParamSpec("hysteresis.u_hi", 12.0, "V", "relay plane = amplifier range referred to the DAQ side", "finite", "upper edge of the Preisach plane (DAQ-referred)"),
    ParamSpec("hysteresis.table_n", 64, "", "tabulated form: grid points per axis", "int_pos", "table size when kind = table", 1024, "the table holds n×n float64 (1024² = 8 MB); finer grids add nothing at 16-bit DAQ resolution"),
    ParamSpec("hysteresis.relax_tau_ms", 0.02, "ms", "calibrated (docs/CALIBRATION.md): the viscous Preisach input; above ~0.07 ms the published loop loses stability, the Fig. 3-1 widening then comes from the amplifier lag", "nonnegative", "rate-dependence time constant"),
    ParamSpec("hysteresis.scale_1", 1.02, "", "calibrated (docs/CALIBRATION.md): two stacks of one type differ by a few percent", "positive", "hysteresis scale of actuator 1"),
    # --- mechanics (ch. 5.2, eqs. 5.20-5.22) ---
    *_g("g00", 5.7512, 0.058, 0.8532, -0.5537, 0.739, "eq. 5.20"),
    *_g("g01", 1.263, 0.6407, 0.9787, -0.7255, 0.9298, "eq. 5.21"),
    *_g("g11", 4.6959, 0.3285, 0.8939, -0.6526, 0.7147, "eq. 5.22"),
    ParamSpec("mechanics.travel_um", 16.0, "µm", "ch. 2.1: x/y travel 16 µm", "positive", "displacement limit per path (|y| beyond it counts as a limit hit)"),
    ParamSpec("mechanics.g10_ratio", 1.23, "", "G10 is missing (eq. 5.23 repeats G01): G10 = g10_ratio·G01, ratio calibrated (docs/CALIBRATION.md)", "positive", "gain of G10 relative to G01 (same dynamics)"),
    # --- sensing (ch. 2.2-2.3) ---
    ParamSpec("sensing.daq_bits", 16, "bit", "ch. 2.3: NI PCI-6229, 16-bit", "int_pos", "DAQ resolution (AO and AI)", 53, "a float64 resolves 53 bits: more cannot be simulated (52 turns the quantiser into rounding, for linear checks)"),
    ParamSpec("sensing.daq_range_v", 10.0, "V", "ch. 2.3: ±10 V (305 µV LSB)", "positive", "DAQ full scale, symmetric"),
    ParamSpec("sensing.ai_noise_v", 3e-4, "V", "assumption: ~1 LSB rms input noise of the PCI-6229 at ±10 V", "nonnegative", "white noise on V_e readings (std)"),
    ParamSpec("sensing.laser_resolution_nm", 0.3, "nm", "Table 2-2: 10705A / N1231A", "positive", "interferometer quantum"),
    ParamSpec("sensing.laser_noise_nm", 1.25, "nm", "calibrated (docs/CALIBRATION.md): air turbulence and floor vibration of a benchtop heterodyne path, sets the stair error floor", "nonnegative", "white displacement noise per path (std)"),
    # --- effects found by the mismatch diagnosis (docs/DIAGNOSIS.md); every default = effect off ---
    ParamSpec("effects.delay_samples", 0, "samples", "diagnosis", "int_nonneg", "extra output delay found (kernel: timing.extra_delay_samples)", DMAX, f"the kernel's delay line holds {DMAX} samples"),
    ParamSpec("effects.amplifier_bandwidth_hz", 0.0, "Hz", "diagnosis", "nonnegative", "amplifier small-signal bandwidth found, 0 = as amplifier.r_out_ohm gives (kernel: set r_out)"),
    ParamSpec("effects.slew_v_per_ms", 0.0, "V/ms", "diagnosis", "nonnegative", "amplifier slew limit found, 0 = off (kernel: amplifier.slew_v_per_ms)"),
    ParamSpec("effects.v_max_v", 0.0, "V", "diagnosis", "nonnegative", "amplifier output saturation found, 0 = off (kernel: amplifier.v_max)"),
    ParamSpec("effects.relax_tau_ms", 0.0, "ms", "diagnosis", "nonnegative", "rate-dependence time constant found, 0 = as hysteresis.relax_tau_ms (kernel: that key)"),
    ParamSpec("effects.daq_bits", 0, "bit", "diagnosis", "int_nonneg", "DAQ output resolution found, 0 = as sensing.daq_bits (kernel: that key)", 53, "a float64 resolves 53 bits"),
    ParamSpec("effects.creep_per_decade", 0.0, "", "diagnosis", "finite", "creep: equal weight of the three creep elements (≈ fraction of the displacement per decade of time between 50 ms and 5 s); shorthand for the creep_w_* keys (set one or the other) (kernel: plant/effects.py)"),
    ParamSpec("effects.creep_w_50ms", 0.0, "", "diagnosis", "finite", "creep: weight of the Kelvin-Voigt element τ = 50 ms, creep = Σ w_j (lag_j(y) − y) (kernel: plant/effects.py)"),
    ParamSpec("effects.creep_w_500ms", 0.0, "", "diagnosis", "finite", "creep: weight of the element τ = 500 ms"),
    ParamSpec("effects.creep_w_5s", 0.0, "", "diagnosis", "finite", "creep: weight of the element τ = 5 s"),
    ParamSpec("effects.drift_nm_per_s", 0.0, "nm/s", "diagnosis", "finite", "thermal drift of the frame, linear rate, same on both paths, from the start of the run (kernel: plant/effects.py)"),
    ParamSpec("effects.drift_nm_per_s2", 0.0, "nm/s²", "diagnosis", "finite", "thermal drift, quadratic term: d(t) = rate·t + this·t²"),
    ParamSpec("effects.cyclic_error_nm", 0.0, "nm", "diagnosis", "nonnegative", "interferometer cyclic error amplitude A: the laser sees y + A cos(2π y / period + phase) (kernel: plant/effects.py)"),
    ParamSpec("effects.cyclic_period_um", 0.0, "µm", "diagnosis", "nonnegative", "cyclic error period (λ/2 = 0.3164 or λ/4 = 0.1582 µm for 633 nm), 0 = off"),
    ParamSpec("effects.cyclic_phase_rad", 0.0, "rad", "diagnosis", "finite", "cyclic error phase"),
    ParamSpec("effects.resonance_hz", 0.0, "Hz", "diagnosis", "nonnegative", "extra structural mode frequency (below Nyquist), 0 = off (kernel: plant/effects.py)"),
    ParamSpec("effects.resonance_zeta", 0.0, "", "diagnosis", "nonnegative", "extra mode damping ratio ζ > 0 when the mode is on (ζ ≥ 1: a double real pole at e^(−ζωTs), as the diagnosis fits it)"),
    ParamSpec("effects.resonance_gain", 0.0, "", "diagnosis", "finite", "extra mode: weight g_a of its response r_k = (M(z) − 1) z⁻¹ ũ_p (dimensionless; the position gains g_a r_k + g_b r_(k−1) per µm of G's input)"),
    ParamSpec("effects.resonance_gain_delayed", 0.0, "", "diagnosis", "finite", "extra mode: weight g_b of r_(k−1) (sets the mode's phase)"),
    ParamSpec("effects.g10_scale", 1.0, "", "diagnosis", "positive", "cross-coupling asymmetry: G10 scale found (kernel: multiply mechanics.g10_ratio)"),
    ParamSpec("effects.g01_scale", 1.0, "", "diagnosis", "positive", "cross-coupling: G01 scale found (kernel: multiply mechanics.g01_gain and divide mechanics.g10_ratio by it, since G10 = g10_ratio·G01)"),
    ParamSpec("effects.leak_tau_s", 0.0, "s", "diagnosis", "nonnegative", "charge leakage of c_e through a resistor R: time constant of V_e's decay at a held actuator voltage, τ = R (c_e + c_p2); 0 = no leak (kernel: plant/effects.py, plant/charge.py)"),
]

_SPEC = {s.name: s for s in SPECS}

#: the one loop rate of the lab [Hz] (ch. 2.3)
SAMPLE_RATE_HZ = 5000.0


def _check(spec: ParamSpec, value: Any) -> Any:
    """Return ``value`` coerced to the spec's type, or raise ParameterError naming it."""
    rule = spec.rule
    n = spec.name
    if rule.startswith("choice:"):
        choices = rule.split(":", 1)[1].split("|")
        if value not in choices:
            raise ParameterError(f"{n} = {value!r}: must be one of {choices}")
        return value
    if rule.startswith("vector:"):
        size = int(rule.split(":", 1)[1])
        try:
            arr = tuple(float(v) for v in value)
        except (TypeError, ValueError):
            raise ParameterError(f"{n}: expected a list of {size} numbers, got {value!r}") from None
        if len(arr) != size:
            raise ParameterError(f"{n}: expected {size} numbers, got {len(arr)}")
        if not all(math.isfinite(v) for v in arr):
            raise ParameterError(f"{n}: contains NaN or inf: {arr}")
        return arr
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ParameterError(f"{n} = {value!r}: expected a number [{spec.unit}]")
    try:
        float(value)
    except OverflowError:
        raise ParameterError(f"{n}: an integer of {len(str(value))} digits is too large for a float [{spec.unit}]") from None
    if rule in ("int_nonneg", "int_pos"):
        if not math.isfinite(float(value)) or float(value) != int(value):
            raise ParameterError(f"{n} = {value!r}: expected an integer")
        value = int(value)
        if value < 0 or (rule == "int_pos" and value == 0):
            raise ParameterError(f"{n} = {value}: must be {'positive' if rule == 'int_pos' else 'non-negative'}")
        if spec.maximum is not None and value > spec.maximum:
            raise ParameterError(f"{n} = {value}: at most {spec.maximum:g} [{spec.unit or '-'}] ({spec.why_max})")
        return value
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"{n} = {value}: must be finite [{spec.unit}]")
    if rule == "positive" and value <= 0:
        raise ParameterError(f"{n} = {value}: must be positive [{spec.unit}] ({spec.doc})")
    if rule == "nonnegative" and value < 0:
        raise ParameterError(f"{n} = {value}: must be non-negative [{spec.unit}] ({spec.doc})")
    if rule == "unit_interval" and not (0.0 <= value < 1.0):
        raise ParameterError(f"{n} = {value}: must satisfy 0 <= value < 1")
    return value


class TwinParams:
    """A validated set of twin parameters.

    ``TwinParams()`` gives the calibrated defaults; ``TwinParams(overrides)`` or
    ``TwinParams.load(path)`` merge user values (flat ``{"section.key": v}`` or nested
    ``{"section": {"key": v}}``) over them. Unknown keys raise :class:`ParameterError`.

    >>> p = TwinParams({"charge.c_e_uF": 90.0})
    >>> p["charge.c_e_uF"]
    90.0
    """

    def __init__(self, values: dict[str, Any] | None = None):
        self._v: dict[str, Any] = {s.name: s.default for s in SPECS}
        if values:
            self.update(values)

    # -- mapping access -------------------------------------------------
    def __getitem__(self, name: str) -> Any:
        if name not in self._v:
            raise ParameterError(f"unknown parameter {name!r}; known: {sorted(self._v)}")
        return self._v[name]

    def update(self, values: dict[str, Any]) -> "TwinParams":
        """Merge ``values`` (flat or nested) and re-validate the whole set."""
        flat = _flatten(values)
        unknown = [k for k in flat if k not in _SPEC]
        if unknown:
            hint = []
            for k in unknown:
                close = [s for s in _SPEC if s.split(".")[-1] == k.split(".")[-1]]
                hint.append(f"{k!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
            raise ParameterError("unknown parameter(s): " + ", ".join(hint))
        for k, v in flat.items():
            self._v[k] = _check(_SPEC[k], v)
        self._cross_check()
        return self

    def replace(self, **kw: Any) -> "TwinParams":
        """A copy with ``section__key=value`` overrides (``__`` stands for the dot)."""
        new = TwinParams(self.as_dict())
        new.update({k.replace("__", "."): v for k, v in kw.items()})
        return new

    def _cross_check(self) -> None:
        v = self._v
        if v["timing.sample_rate_hz"] != SAMPLE_RATE_HZ:
            raise ParameterError(f"timing.sample_rate_hz = {v['timing.sample_rate_hz']:g} Hz: the lab runs at "
                                 f"{SAMPLE_RATE_HZ:g} Hz only (its references, gain tables and the identified "
                                 "G(z) of eqs. 5.20-5.22 are sampled at that rate)")
        d = v["timing.extra_delay_samples"] + v["effects.delay_samples"]
        if d > DMAX:
            raise ParameterError(f"timing.extra_delay_samples + effects.delay_samples = {d}: at most {DMAX} "
                                 f"samples (the kernel's delay line)")
        if v["amplifier.v_min"] >= v["amplifier.v_max"]:
            raise ParameterError(f"amplifier.v_min ({v['amplifier.v_min']}) must be below amplifier.v_max ({v['amplifier.v_max']})")
        if v["hysteresis.u_lo"] >= v["hysteresis.u_hi"]:
            raise ParameterError("hysteresis.u_lo must be below hysteresis.u_hi")
        if v["effects.creep_per_decade"] != 0 and any(v[f"effects.creep_w_{t}"] != 0 for t in ("50ms", "500ms", "5s")):
            raise ParameterError("effects.creep_per_decade and effects.creep_w_*: set either the equal weight or the "
                                 "three element weights, not both")
        if v["effects.cyclic_error_nm"] > 0 and v["effects.cyclic_period_um"] <= 0:
            raise ParameterError(f"effects.cyclic_error_nm = {v['effects.cyclic_error_nm']} nm needs "
                                 "effects.cyclic_period_um > 0 (λ/2 = 0.3164 or λ/4 = 0.1582 µm)")
        f_res, z_res = v["effects.resonance_hz"], v["effects.resonance_zeta"]
        if f_res > 0:
            if f_res >= 0.5 * v["timing.sample_rate_hz"]:
                raise ParameterError(f"effects.resonance_hz = {f_res}: must be below the Nyquist frequency "
                                     f"{0.5 * v['timing.sample_rate_hz']:g} Hz")
            if not z_res > 0.0:
                raise ParameterError(f"effects.resonance_zeta = {z_res}: an extra mode needs a damping ratio ζ > 0")
        elif v["effects.resonance_gain"] != 0 or v["effects.resonance_gain_delayed"] != 0:
            raise ParameterError("effects.resonance_gain(_delayed) set but effects.resonance_hz = 0: give the mode's "
                                 "frequency [Hz]")
        for g in ("g00", "g01", "g11"):
            a1, a2, p = v[f"mechanics.{g}_a1"], v[f"mechanics.{g}_a2"], v[f"mechanics.{g}_pole"]
            poles = np.concatenate([np.roots([1.0, a1, a2]), [-p]])
            if np.max(np.abs(poles)) >= 1.0:
                raise ParameterError(f"mechanics.{g}: poles {np.round(poles, 4)} are not inside the unit circle (unstable plant)")

    # -- derived quantities ---------------------------------------------
    @property
    def ts(self) -> float:
        """Sample period in s."""
        return 1.0 / self._v["timing.sample_rate_hz"]

    def as_dict(self) -> dict[str, Any]:
        """Flat copy ``{"section.key": value}``."""
        return dict(self._v)

    def nested(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for k, val in self._v.items():
            sec, key = k.split(".", 1)
            out.setdefault(sec, {})[key] = list(val) if isinstance(val, tuple) else val
        return out

    def digest(self) -> str:
        """SHA-256 (first 16 hex digits) of the canonical JSON, for provenance."""
        import hashlib

        text = json.dumps(self.nested(), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    # -- files ------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path) -> "TwinParams":
        """Load a ``.toml`` or ``.json`` parameter file (missing keys keep defaults)."""
        from .files import InputError, parse_json_object, read_text

        path = Path(path)
        if path.suffix not in (".toml", ".json"):
            raise ParameterError(f"{path}: unsupported extension {path.suffix!r} (use .toml or .json)")
        try:
            text = read_text(path, "parameter file")
            if path.suffix == ".toml":
                try:
                    data = tomllib.loads(text)
                except tomllib.TOMLDecodeError as e:
                    raise ParameterError(f"parameter file {path}: invalid TOML: {e}") from None
                except RecursionError:
                    raise ParameterError(f"parameter file {path}: TOML nested too deeply") from None
            else:
                data = parse_json_object(text, f"parameter file {path}")
        except InputError as e:
            raise ParameterError(str(e)) from None
        try:
            return cls(data)
        except ParameterError as e:
            raise ParameterError(f"parameter file {path}: {e}") from None

    def save(self, path: str | Path, *, overwrite: bool = False) -> Path:
        """Write all parameters, with units and sources as comments (TOML) or plain (JSON)."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise FileExistsError(f"{path} exists; pass overwrite=True to replace it")
        if path.suffix == ".json":
            path.write_text(json.dumps(self.nested(), indent=2) + "\n")
            return path
        if path.suffix != ".toml":
            raise ParameterError(f"{path}: unsupported extension {path.suffix!r} (use .toml or .json)")
        lines = ["# piezo-lab twin parameters. Units and thesis sources in the comments.", ""]
        section = None
        for s in SPECS:
            sec, key = s.name.split(".", 1)
            if sec != section:
                lines += ([""] if section else []) + [f"[{sec}]"]
                section = sec
            val = self._v[s.name]
            lines.append(f"# {s.doc} [{s.unit or '-'}]; {s.source}")
            lines.append(f"{key} = {_toml_value(val)}")
        path.write_text("\n".join(lines) + "\n")
        return path


def _toml_value(val: Any) -> str:
    if isinstance(val, str):
        return json.dumps(val)
    if isinstance(val, tuple):
        return "[" + ", ".join(repr(float(x)) for x in val) + "]"
    if isinstance(val, float):
        return repr(val)
    return str(val)


def _flatten(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for k, v in values.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            flat.update(_flatten(v, key + "."))
        else:
            flat[key] = v
    return flat


def fold_effects(p: TwinParams) -> TwinParams:
    """The twin the kernel runs: the diagnosis's ``effects.*`` findings that the closed-loop
    kernel models, written into its own keys (and reset to "off"), so that an improved twin
    from ``piezo-lab diagnose --params-out`` loads into the Simulator and the env:

    delay → ``timing.extra_delay_samples`` (added), amplifier bandwidth → ``amplifier.r_out_ohm``
    (1/(2π f C_load); ``bw_max_hz`` raised if needed), slew → ``amplifier.slew_v_per_ms``,
    saturation → ``amplifier.v_max``, rate dependence → ``hysteresis.relax_tau_ms``, DAQ bits →
    ``sensing.daq_bits``, cross-coupling → ``mechanics.g01_gain`` × g01 scale and
    ``mechanics.g10_ratio`` × g10 scale / g01 scale (G10 = g10_ratio·G01).

    Creep, thermal drift, an extra structural mode, cyclic error and charge leakage keep
    their ``effects.*`` keys: the kernel's effects variant reads them directly
    (:mod:`piezo_env.plant.effects`, packed by :meth:`Simulator._stage_vector`).
    """
    from .plant.amplifier import load_capacitance_uF  # a formula of the plant room, no numba state

    over = {}
    if p["effects.delay_samples"]:
        over["timing.extra_delay_samples"] = p["timing.extra_delay_samples"] + p["effects.delay_samples"]
    f = p["effects.amplifier_bandwidth_hz"]
    if f > 0:
        c_load = load_capacitance_uF(p["charge.c_p_uF"], p["charge.n_parallel"], p["charge.c_e_uF"])
        over["amplifier.r_out_ohm"] = 1.0 / (2.0 * math.pi * f * c_load * 1e-6)
        over["amplifier.bw_max_hz"] = max(p["amplifier.bw_max_hz"], f)
    for eff, key in (("effects.slew_v_per_ms", "amplifier.slew_v_per_ms"), ("effects.v_max_v", "amplifier.v_max"),
                     ("effects.relax_tau_ms", "hysteresis.relax_tau_ms"), ("effects.daq_bits", "sensing.daq_bits")):
        if p[eff] > 0:
            over[key] = p[eff]
    s10, s01 = p["effects.g10_scale"], p["effects.g01_scale"]
    if s10 != 1.0 or s01 != 1.0:  # G10 = g10_ratio·G01: scaling G01 alone must leave G10 as found
        over["mechanics.g01_gain"] = p["mechanics.g01_gain"] * s01
        over["mechanics.g10_ratio"] = p["mechanics.g10_ratio"] * s10 / s01
    if not over:
        return p
    defaults = TwinParams()
    reset = {k: defaults[k] for k in ("effects.delay_samples", "effects.amplifier_bandwidth_hz", "effects.slew_v_per_ms",
                                       "effects.v_max_v", "effects.relax_tau_ms", "effects.daq_bits", "effects.g10_scale",
                                       "effects.g01_scale")}
    return TwinParams({**p.as_dict(), **over, **reset})
