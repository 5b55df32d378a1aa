"""Frequency-scheduled gain tables: one canonical versioned JSON schema, CSV and C-header exports.

A :class:`GainTable` holds one :class:`~piezo_env.control.gains.Gains` row per breakpoint
frequency [Hz] (the reference frequency the row was tuned for), the robust stability
margin of each row, and the provenance (tuner, seed, study, twin-parameter digest).
:meth:`GainTable.gains_at` interpolates every gain in log frequency with a monotone
piecewise-cubic Hermite interpolant (PCHIP, Fritsch-Carlson), which never leaves the range
of the two neighbouring rows (no overshoot: a filter pole β stays in [0, 1), a gain stays
positive), and clamps outside the table. A non-periodic reference (frequency 0, the stair)
gets the lowest row, as the thesis uses its 30 Hz row for the stair.

The margin of a row is the largest relative hysteresis residue W/ψ that the small-gain
test of ch. 6.4 certifies, ``1/‖T_I‖∞`` (``piezo_env.stability.small_gain``,
``max_relative_uncertainty``; 0 for a nominally unstable loop), see docs/STABILITY.md and
docs/TUNING.md. A row with margin 0 (nominally unstable) is rejected.

File format ``piezo-lab-gaintable/1`` (docs/TUNING.md)::

    {"format": "piezo-lab-gaintable/1",
     "sample_rate_hz": 5000.0,
     "sync_mode": "stage2", "compensation": true,
     "interpolation": "pchip-log-frequency, clamped",
     "breakpoints_hz": [30.0, 60.0, 100.0],
     "gains": {"kp": {"unit": "V/µm", "axis": "both", "values": [...]}, ...},
     "margins": {"quantity": "max_relative_uncertainty", "unit": "1 (W/ψ)", "definition": "...",
                 "values": [...], "hinf": [...]},
     "provenance": {"tuner": "...", "seed": ..., "study": ..., "params_digest": "...", ...}}
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

from piezo_env.control.gains import GainError, Gains
from piezo_env.errors import PiezoLabError

FORMAT = "piezo-lab-gaintable/1"
SAMPLE_RATE_HZ = 5000.0
INTERPOLATION = "pchip-log-frequency, clamped"
DATA_DIR = Path(__file__).resolve().parent / "data"
THESIS_FILE = DATA_DIR / "thesis_table_7_1.json"

#: the interpolated (float) gains, their unit, and the axis they act on
GAIN_FIELDS = {
    "kp": ("V/µm", "both", "outer PI proportional gain Kp"),
    "ki": ("V/µm per tick", "both", "outer PI integral gain Ki (integrator accumulates Ki·e)"),
    "beta_f": ("1", "both", "pole β of the feedback filter F(z) = (1-β)/(1-βz^-1)"),
    "k_a0": ("1", "axis0", "hysteresis-difference gain K_A of axis 0"),
    "k_a1": ("1", "axis1", "hysteresis-difference gain K_A of axis 1"),
    "beta_f1": ("1", "both", "pole β1 of the compensator filter F1(z)"),
    "sync_kp": ("V/µm", "both", "cross-coupled sync PI Dp"),
    "sync_ki": ("V/µm per tick", "both", "cross-coupled sync PI Di"),
}
MARGIN_QUANTITY = "max_relative_uncertainty"
MARGIN_DEFINITION = ("1/||T_I||inf of piezo_env.stability.small_gain: the largest relative hysteresis residue "
                     "W/psi the small-gain test certifies (0 = nominally unstable)")
TOP_KEYS = {"format", "sample_rate_hz", "sync_mode", "compensation", "interpolation", "breakpoints_hz", "gains",
            "margins", "provenance"}
REQUIRED_PROVENANCE = ("tuner", "seed", "study", "params_digest")
#: relative tolerance between a stated margin and the recomputed one (the same small_gain on the same
#: twin agrees to ~1e-12; this leaves room for another BLAS)
MARGIN_RTOL = 1e-6
#: largest ``|gain|`` of a table row [unit of the gain]: with more, a 1 mV (or 1 nm) difference already
#: exceeds the ±10 V DAQ range; the search spaces of the tuners stay below 100
MAX_GAIN = 1e4
#: largest magnitude a C ``float`` holds [same unit as the value]; beyond it the literal is inf in C
FLOAT32_MAX = float(np.finfo(np.float32).max)


class GainTableError(PiezoLabError, ValueError):
    """An invalid gain table (file or arguments); the message names the problem."""


def _finite(x, what: str) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError, OverflowError):
        raise GainTableError(f"{what} = {x!r}: expected a number") from None
    if isinstance(x, bool) or not math.isfinite(v):
        raise GainTableError(f"{what} = {x!r}: must be a finite number")
    return v


def pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fritsch-Carlson derivatives of the monotone cubic Hermite interpolant (as SciPy's PCHIP).

    Interior: weighted harmonic mean of the neighbouring secants, 0 where they change sign
    (a local extremum stays at the data point); ends: the one-sided three-point formula,
    limited so that the end interval stays monotone. Two points: the secant (linear).
    """
    n = x.size
    if n == 1:
        return np.zeros(1)
    h = np.diff(x)
    d = np.diff(y) / h
    if n == 2:
        return np.array([d[0], d[0]])
    m = np.zeros(n)
    for k in range(1, n - 1):
        if d[k - 1] * d[k] > 0:
            w1, w2 = 2 * h[k] + h[k - 1], h[k] + 2 * h[k - 1]
            m[k] = (w1 + w2) / (w1 / d[k - 1] + w2 / d[k])

    def end(h0, h1, d0, d1):
        s = ((2 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        if np.sign(s) != np.sign(d0):
            return 0.0
        if np.sign(d0) != np.sign(d1) and abs(s) > abs(3 * d0):
            return 3 * d0
        return s

    m[0] = end(h[0], h[1], d[0], d[1])
    m[-1] = end(h[-1], h[-2], d[-1], d[-2])
    return m


def pchip_eval(x: np.ndarray, y: np.ndarray, m: np.ndarray, xq: float) -> float:
    """Cubic Hermite value at ``xq`` (clamped to [x0, xn])."""
    if xq <= x[0]:
        return float(y[0])
    if xq >= x[-1]:
        return float(y[-1])
    k = int(np.searchsorted(x, xq, side="right") - 1)
    h = x[k + 1] - x[k]
    t = (xq - x[k]) / h
    h00 = (1 + 2 * t) * (1 - t) ** 2
    h10 = t * (1 - t) ** 2
    h01 = t * t * (3 - 2 * t)
    h11 = t * t * (t - 1)
    v = h00 * y[k] + h10 * h * m[k] + h01 * y[k + 1] + h11 * h * m[k + 1]
    lo, hi = min(y[k], y[k + 1]), max(y[k], y[k + 1])
    return float(min(max(v, lo), hi))     # rounding guard: PCHIP stays within its two neighbours


class GainTable:
    """Gains against reference frequency.

    :param breakpoints_hz: strictly increasing reference frequencies [Hz], > 0.
    :param gains: one :class:`Gains` per breakpoint; their ``sync_mode`` and
        ``compensation`` must equal the table's (they are not interpolated).
    :param sync_mode: "off", "stage2" or "both" (the table's sync law).
    :param provenance: at least ``tuner``; ``seed``, ``study`` default to None,
        ``params_digest`` (the TwinParams.digest() of the twin the table was made for) to
        ``params``'s or the default twin's digest (an explicit None is kept: not made on a twin).
    :param margins: the robust margin per row (1/‖T_I‖∞), or None to compute it with
        ``piezo_env.stability.small_gain`` on ``params`` (default twin).
    :param params: TwinParams used when margins are computed here.
    """

    def __init__(self, breakpoints_hz: Sequence[float], gains: Sequence[Gains], sync_mode: str = "stage2",
                 provenance: dict | None = None, margins: Sequence[float] | None = None, *, params=None,
                 hinf: Sequence[float] | None = None, compensation: bool | None = None):
        bp = [_finite(f, f"breakpoints_hz[{i}]") for i, f in enumerate(breakpoints_hz)]
        if not bp:
            raise GainTableError("a gain table needs at least one breakpoint")
        for i, f in enumerate(bp):
            if f <= 0:
                raise GainTableError(f"breakpoints_hz[{i}] = {f} Hz: must be > 0")
            if f >= SAMPLE_RATE_HZ / 2:
                raise GainTableError(f"breakpoints_hz[{i}] = {f} Hz: must be below Nyquist ({SAMPLE_RATE_HZ / 2} Hz)")
        for i in range(1, len(bp)):
            if not bp[i] > bp[i - 1]:
                raise GainTableError(f"breakpoints_hz must increase strictly: [{i - 1}] = {bp[i - 1]} Hz, "
                                     f"[{i}] = {bp[i]} Hz")
        gains = list(gains)
        if len(gains) != len(bp):
            raise GainTableError(f"{len(bp)} breakpoints but {len(gains)} gain rows")
        if sync_mode not in ("off", "stage2", "both"):
            raise GainTableError(f"sync_mode = {sync_mode!r}: must be off, stage2 or both")
        rows = []
        for i, g in enumerate(gains):
            if isinstance(g, dict):
                g = Gains.from_dict({**g, "sync_mode": g.get("sync_mode", sync_mode)})
            if not isinstance(g, Gains):
                raise GainTableError(f"gain row {i} ({bp[i]:g} Hz) is {type(g).__name__}, expected Gains")
            try:
                g = Gains(**g.as_dict())      # re-validate: NaN, β ∉ [0, 1)
            except GainError as e:
                raise GainTableError(f"gain row {i} ({bp[i]:g} Hz): {e}") from None
            for k in GAIN_FIELDS:
                if abs(getattr(g, k)) > MAX_GAIN:
                    raise GainTableError(f"gain row {i} ({bp[i]:g} Hz): {k} = {getattr(g, k):g}: |{k}| must be at most "
                                         f"{MAX_GAIN:g} (a larger gain turns a 1 mV difference into more than the "
                                         "±10 V DAQ range)")
            if g.sync_mode != sync_mode:
                raise GainTableError(f"gain row {i} ({bp[i]:g} Hz) has sync_mode {g.sync_mode!r}, "
                                     f"the table {sync_mode!r}")
            rows.append(g)
        comp = rows[0].compensation if compensation is None else bool(compensation)
        for i, g in enumerate(rows):
            if g.compensation != comp:
                raise GainTableError(f"gain row {i} ({bp[i]:g} Hz) has compensation={g.compensation}, "
                                     f"the table {comp}: it is one setting per table")
        self.breakpoints_hz = bp
        self.gains = rows
        self.sync_mode = sync_mode
        self.compensation = comp
        prov = dict(provenance or {})
        for k in prov:
            if not isinstance(k, str) or not k or not k.isprintable() or len(k) > 200 or "*/" in k:
                raise GainTableError(f"provenance key {k!r}: must be a printable name of 1..200 characters "
                                     "(no newline or control character, no '*/')")
        prov.setdefault("tuner", "manual")
        prov.setdefault("seed", None)
        prov.setdefault("study", None)
        if "params_digest" not in prov:     # None is kept: a table not made on a twin (the thesis)
            prov["params_digest"] = (params.digest() if params is not None else _default_digest())
        self.provenance = prov
        if margins is None:
            margins, hinf = compute_margins(rows, params)
        m = [_finite(v, f"margins[{i}]") for i, v in enumerate(margins)]
        if len(m) != len(bp):
            raise GainTableError(f"{len(bp)} breakpoints but {len(m)} margins")
        for i, v in enumerate(m):
            if not (v > 0):
                raise GainTableError(f"gain row {i} ({bp[i]:g} Hz) is nominally unstable (margin {v}); "
                                     "an unstable row cannot be in a gain table")
        self.margins = m
        self.hinf = None if hinf is None else [float(v) for v in hinf]
        self._x = np.log(np.asarray(bp))
        self._y = {k: np.array([getattr(g, k) for g in rows], float) for k in GAIN_FIELDS}
        self._m = {k: pchip_slopes(self._x, y) for k, y in self._y.items()}

    # -- lookup -------------------------------------------------------------
    def gains_at(self, freq_hz: float) -> Gains:
        """Gains for a reference frequency [Hz]: PCHIP in log f, clamped outside the table.

        ``freq_hz <= 0`` (a non-periodic reference such as the stair) gives the lowest row.
        """
        f = float(freq_hz)
        if math.isnan(f):
            raise GainTableError("gains_at: freq_hz is NaN")
        xq = -math.inf if f <= 0 else math.log(f)
        vals = {k: pchip_eval(self._x, self._y[k], self._m[k], xq) for k in GAIN_FIELDS}
        return Gains(**vals, compensation=self.compensation, sync_mode=self.sync_mode)

    def __len__(self) -> int:
        return len(self.breakpoints_hz)

    def __eq__(self, other) -> bool:
        if not isinstance(other, GainTable):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return (f"GainTable({len(self)} rows {self.breakpoints_hz[0]:g}…{self.breakpoints_hz[-1]:g} Hz, "
                f"sync {self.sync_mode}, tuner {self.provenance.get('tuner')})")

    # -- JSON ---------------------------------------------------------------
    def to_dict(self) -> dict:
        gains = {k: {"unit": u, "axis": ax, "description": desc, "values": self._y[k].tolist()}
                 for k, (u, ax, desc) in GAIN_FIELDS.items()}
        margins = {"quantity": MARGIN_QUANTITY, "unit": "1 (W/psi)", "definition": MARGIN_DEFINITION,
                   "values": list(self.margins)}
        if self.hinf is not None:
            margins["hinf"] = [v if math.isfinite(v) else None for v in self.hinf]
        return {"format": FORMAT, "sample_rate_hz": SAMPLE_RATE_HZ, "sync_mode": self.sync_mode,
                "compensation": self.compensation, "interpolation": INTERPOLATION,
                "breakpoints_hz": list(self.breakpoints_hz), "gains": gains, "margins": margins,
                "provenance": self.provenance}

    def save(self, path: str | Path) -> Path:
        """Write the canonical JSON (atomically: temp file then rename)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_text(json.dumps(self.to_dict(), indent=2, ensure_ascii=False, allow_nan=False) + "\n",
                       encoding="utf-8")
        tmp.replace(path)
        return path

    @classmethod
    def from_dict(cls, d: dict, *, params=None, check_stability: bool = True, source: str = "table") -> "GainTable":
        """Validate a parsed file (see the module docstring) and build the table.

        :param check_stability: recompute the nominal stability of every row with
            ``small_gain`` (3 ms per row) on ``params`` if given, else on the default twin
            when the file's ``params_digest`` is the default twin's or null (a table not made
            on a twin, e.g. the thesis's); a nominally unstable row is an error.
        """
        where = source
        if not isinstance(d, dict):
            raise GainTableError(f"{where}: expected a JSON object at the top level")
        fmt = d.get("format")
        if fmt != FORMAT:
            raise GainTableError(f"{where}: format {fmt!r} is not supported; expected {FORMAT!r}")
        unknown = set(d) - TOP_KEYS
        if unknown:
            raise GainTableError(f"{where}: unknown key(s) {sorted(unknown)}; allowed: {sorted(TOP_KEYS)}")
        missing = {"breakpoints_hz", "gains", "sync_mode", "provenance", "margins", "sample_rate_hz"} - set(d)
        if missing:
            raise GainTableError(f"{where}: missing key(s) {sorted(missing)}")
        fs = _finite(d["sample_rate_hz"], f"{where}: sample_rate_hz")
        if fs != SAMPLE_RATE_HZ:
            raise GainTableError(f"{where}: sample_rate_hz = {fs:g} Hz; the controller runs at {SAMPLE_RATE_HZ:g} Hz")
        if "interpolation" in d and d["interpolation"] != INTERPOLATION:
            raise GainTableError(f"{where}: interpolation {d['interpolation']!r}: only {INTERPOLATION!r} is defined")
        bp = d["breakpoints_hz"]
        if not isinstance(bp, list) or not bp:
            raise GainTableError(f"{where}: breakpoints_hz must be a non-empty list of frequencies [Hz]")
        bpv = [_finite(f, f"{where}: breakpoints_hz[{i}]") for i, f in enumerate(bp)]
        n = len(bpv)
        g = d["gains"]
        if not isinstance(g, dict):
            raise GainTableError(f"{where}: gains must be an object keyed by gain name")
        unknown = set(g) - set(GAIN_FIELDS)
        if unknown:
            raise GainTableError(f"{where}: unknown gain(s) {sorted(unknown)}; known: {sorted(GAIN_FIELDS)}")
        missing = set(GAIN_FIELDS) - set(g)
        if missing:
            raise GainTableError(f"{where}: missing gain(s) {sorted(missing)}")
        cols = {}
        for k, (unit, _, _) in GAIN_FIELDS.items():
            entry = g[k]
            if not isinstance(entry, dict) or "values" not in entry:
                raise GainTableError(f"{where}: gains.{k} must be an object with 'unit' and 'values'")
            bad = set(entry) - {"unit", "axis", "description", "values"}
            if bad:
                raise GainTableError(f"{where}: gains.{k}: unknown key(s) {sorted(bad)}")
            if entry.get("unit", unit) != unit:
                raise GainTableError(f"{where}: gains.{k} has unit {entry.get('unit')!r}, expected {unit!r}")
            vals = entry["values"]
            if not isinstance(vals, list) or len(vals) != n:
                raise GainTableError(f"{where}: gains.{k}.values must list {n} numbers (one per breakpoint)")
            cols[k] = [_finite(v, f"{where}: gains.{k}[{i}] ({bpv[i]:g} Hz)") for i, v in enumerate(vals)]
        comp = d.get("compensation", True)
        if not isinstance(comp, bool):
            raise GainTableError(f"{where}: compensation must be true or false")
        mg = d["margins"]
        if not isinstance(mg, dict) or "values" not in mg:
            raise GainTableError(f"{where}: margins must be an object with 'values'")
        bad = set(mg) - {"quantity", "unit", "definition", "values", "hinf"}
        if bad:
            raise GainTableError(f"{where}: margins: unknown key(s) {sorted(bad)}")
        if mg.get("quantity", MARGIN_QUANTITY) != MARGIN_QUANTITY:
            raise GainTableError(f"{where}: margins.quantity {mg.get('quantity')!r}, expected {MARGIN_QUANTITY!r}")
        mv = mg["values"]
        if not isinstance(mv, list) or len(mv) != n:
            raise GainTableError(f"{where}: margins.values must list {n} numbers")
        mv = [_finite(v, f"{where}: margins.values[{i}] ({bpv[i]:g} Hz)") for i, v in enumerate(mv)]
        hinf = mg.get("hinf")
        if hinf is not None:
            if not isinstance(hinf, list) or len(hinf) != n:
                raise GainTableError(f"{where}: margins.hinf must list {n} numbers")
            hinf = [_finite(v, f"{where}: margins.hinf[{i}]") if v is not None else math.inf for i, v in enumerate(hinf)]
        prov = d["provenance"]
        if not isinstance(prov, dict):
            raise GainTableError(f"{where}: provenance must be an object")
        missing = [k for k in REQUIRED_PROVENANCE if k not in prov]
        if missing:
            raise GainTableError(f"{where}: provenance lacks {missing} (required: {list(REQUIRED_PROVENANCE)})")
        rows = []
        for i in range(n):
            try:
                rows.append(Gains(**{k: cols[k][i] for k in GAIN_FIELDS}, compensation=comp,
                                  sync_mode=d["sync_mode"]))
            except GainError as e:
                raise GainTableError(f"{where}: row {i} ({bpv[i]:g} Hz): {e}") from None
        try:
            table = cls(bpv, rows, d["sync_mode"], prov, mv, hinf=hinf, compensation=comp)
        except GainTableError as e:
            raise GainTableError(f"{where}: {e}") from None
        if check_stability:
            # certification never rests on the file's word (its provenance or its margins): every row is
            # re-checked on the twin it is used with, and a stated margin above the recomputed one is refused
            fresh, _ = compute_margins(rows, params, with_hinf=False)
            dig = prov.get("params_digest")
            here = params.digest() if params is not None else _default_digest()
            hint = (f" (the table names twin {dig!r}, this check used {here!r}: pass the parameter file of "
                    "the twin it was made for)" if dig is not None and dig != here else "")
            for i, v in enumerate(fresh):
                if not v > 0:
                    raise GainTableError(f"{where}: row {i} ({bpv[i]:g} Hz) is nominally unstable on the twin "
                                         f"(small_gain), although the file says margin {mv[i]}{hint}")
                if mv[i] > v * (1 + MARGIN_RTOL) + 1e-12:
                    raise GainTableError(f"{where}: row {i} ({bpv[i]:g} Hz) states margin {mv[i]:.6g}, but the "
                                         f"small-gain test certifies {v:.6g} on the twin{hint}")
        return table

    @classmethod
    def load(cls, path: str | Path, *, params=None, check_stability: bool = True) -> "GainTable":
        """Read and validate a ``piezo-lab-gaintable/1`` JSON file (errors name the problem)."""
        from piezo_env.files import InputError, read_json_object

        path = Path(path)
        try:
            d = read_json_object(path, "gain table")
        except InputError as e:
            raise GainTableError(str(e)) from None
        return cls.from_dict(d, params=params, check_stability=check_stability, source=f"gain table {path}")

    # -- exports --------------------------------------------------------------
    def to_csv(self, path: str | Path | None = None) -> str:
        """CSV: '#' provenance lines, then a header with units and one row per breakpoint."""
        lines = [f"# {FORMAT} sync_mode={self.sync_mode} compensation={str(self.compensation).lower()} "
                 f"sample_rate_hz={SAMPLE_RATE_HZ:g} interpolation={INTERPOLATION.replace(', ', '/')}"]
        lines += [f"# provenance.{k}={_one_line(json.dumps(v, ensure_ascii=False))}" for k, v in self.provenance.items()]
        head = ["freq_hz"] + [f"{k}[{u}]" for k, (u, _, _) in GAIN_FIELDS.items()] + ["margin[W/psi]"]
        lines.append(",".join(head))
        for i, f in enumerate(self.breakpoints_hz):
            row = [repr(float(f))] + [repr(float(self._y[k][i])) for k in GAIN_FIELDS] + [repr(float(self.margins[i]))]
            lines.append(",".join(row))
        text = "\n".join(lines) + "\n"
        if path is not None:
            Path(path).write_text(text, encoding="utf-8")
        return text

    def to_c_header(self, path: str | Path | None = None, prefix: str = "PIEZO_GT") -> str:
        """C header: ``static const float`` arrays per gain plus the breakpoints and margins.

        Identifiers: ``<prefix>_N`` (rows), ``<prefix>_BREAKPOINTS_HZ``, ``<prefix>_<GAIN>``,
        ``<prefix>_MARGIN``, ``<prefix>_SYNC_MODE`` (0 off, 1 stage2, 2 both),
        ``<prefix>_COMPENSATION``. The embedded controller interpolates in log f (or picks
        the nearest row); the comment names the provenance.
        """
        if not prefix.isidentifier():
            raise GainTableError(f"C prefix {prefix!r} is not a valid identifier")
        guard = f"{prefix}_H"
        n = len(self)
        out = ["/* Generated by piezo-lab (tuners/gaintable.py), format " + FORMAT + ".",
               f" * Sample rate {SAMPLE_RATE_HZ:g} Hz; sync mode {self.sync_mode}; compensation "
               f"{'on' if self.compensation else 'off'}.",
               " * Interpolate each gain in log10(frequency) between breakpoints (monotone), clamp outside.",
               " * Provenance:"]
        for k, v in self.provenance.items():
            out.append(f" *   {k}: {json.dumps(v, ensure_ascii=True)}".replace("*/", "* /"))
        out += [" * Units: " + "; ".join(f"{k} [{u}]" for k, (u, _, _) in GAIN_FIELDS.items()).replace("µ", "u"),
                " * MARGIN: " + MARGIN_DEFINITION.replace("*/", "* /"),
                " */", f"#ifndef {guard}", f"#define {guard}", "",
                f"#define {prefix}_N {n}",
                f"#define {prefix}_SYNC_MODE {dict(off=0, stage2=1, both=2)[self.sync_mode]}",
                f"#define {prefix}_COMPENSATION {1 if self.compensation else 0}",
                f"#define {prefix}_SAMPLE_RATE_HZ {SAMPLE_RATE_HZ:.1f}f", ""]

        def arr(name, vals, unit):
            for i, v in enumerate(vals):
                if not (math.isfinite(float(v)) and abs(float(v)) <= FLOAT32_MAX):
                    raise GainTableError(f"C header: {name.lower()}[{i}] = {float(v)!r} does not fit a C float "
                                         f"(|x| <= {FLOAT32_MAX:.4g}): it would be inf on the controller")
            body = ", ".join(_c_float(v) for v in vals)
            return f"static const float {prefix}_{name}[{n}] = {{{body}}};  /* {unit} */"

        out.append(arr("BREAKPOINTS_HZ", self.breakpoints_hz, "Hz"))
        for k, (u, ax, _) in GAIN_FIELDS.items():
            out.append(arr(k.upper(), self._y[k], (u + ", " + ax).replace("µ", "u")))
        out.append(arr("MARGIN", self.margins, "W/psi certified by the small-gain test"))
        out += ["", f"#endif /* {guard} */", ""]
        text = "\n".join(out)
        if path is not None:
            Path(path).write_text(text, encoding="utf-8")
        return text

    # -- the thesis -------------------------------------------------------------
    @classmethod
    def from_thesis(cls, sync_mode: str = "stage2") -> "GainTable":
        """Table 7-1 (30, 60, 100 Hz) with the thesis's outer PI, F(z) and sync PI (lin_sync).

        Built from ``baselines.thesis``; the same table ships as
        ``tuners/data/thesis_table_7_1.json`` (a test checks they are equal).
        """
        from baselines.thesis import TABLE_7_1, thesis_gains

        freqs = sorted(TABLE_7_1)
        rows = [thesis_gains(f"sine{f:g}", "lin_sync", sync_mode) for f in freqs]
        prov = {"tuner": "thesis", "seed": None, "study": "Table 7-1 (Xu Guanghao), lin_sync", "params_digest": None,
                "source": "baselines/thesis.py: TABLE_7_1, OUTER_PI, BETA_F, SYNC_PI"}
        return cls(freqs, rows, sync_mode, prov, None)

    def ka_fit(self, form: str = "power") -> dict:
        """Least-squares closed form of K_A(f) per axis (the thesis's future work 1); see :func:`fit_ka`."""
        return fit_ka(self.breakpoints_hz, {"k_a0": self._y["k_a0"], "k_a1": self._y["k_a1"]}, form)


def _one_line(text: str) -> str:
    """JSON text with the Unicode line separators escaped too (json.dumps escapes only the ASCII ones)."""
    return text.replace("\u2028", "\\u2028").replace("\u2029", "\\u2029").replace("\x85", "\\u0085")


def _c_float(v) -> str:
    """A C float literal (always with a decimal point or exponent)."""
    t = f"{float(v):.9g}"
    if not any(c in t for c in ".en"):
        t += ".0"
    return t + "f"


def _default_digest() -> str:
    from piezo_env.params import TwinParams

    return TwinParams().digest()


def compute_margins(rows: Sequence[Gains], params=None, with_hinf: bool = True):
    """(margins, hinf) per row from ``small_gain`` (without classical margins: ~3 ms per row)."""
    from piezo_env.stability import small_gain

    ms, hs = [], []
    for g in rows:
        r = small_gain(g, params, with_margins=False)
        ms.append(float(r["max_relative_uncertainty"]))
        hs.append(float(r["hinf"]))
    return ms, (hs if with_hinf else None)


FIT_FORMS = {"power": "K_A(f) = a * f^(-b)", "hyperbolic": "K_A(f) = a + b / f"}


def fit_ka(freqs_hz, ka: dict, form: str = "power") -> dict:
    """Fit a closed form K_A(f) to table rows by least squares on the relative error.

    * ``power``: K_A = a·f^−b, linear least squares on ln K_A = ln a − b ln f (minimises
      the log error, ≈ the relative error);
    * ``hyperbolic``: K_A = a + b/f, weighted least squares with weights 1/K_A (relative).

    :returns: ``{axis: {"a", "b", "rms_rel_error", "max_rel_error", "formula"}}`` with
        errors as fractions (0.01 = 1 %) computed on K_A itself.
    """
    if form not in FIT_FORMS:
        raise GainTableError(f"fit form {form!r}: use one of {sorted(FIT_FORMS)}")
    f = np.asarray(freqs_hz, float)
    if f.size < 2:
        raise GainTableError("a K_A fit needs at least 2 breakpoints")
    out = {}
    for axis, vals in ka.items():
        y = np.asarray(vals, float)
        if form == "power":
            if np.any(y <= 0):
                raise GainTableError(f"{axis}: a power law needs K_A > 0 at every breakpoint")
            X = np.c_[np.ones_like(f), -np.log(f)]
            coef, *_ = np.linalg.lstsq(X, np.log(y), rcond=None)
            a, b = math.exp(coef[0]), float(coef[1])
            pred = a * f ** (-b)
            formula = f"K_A(f) = {a:.4g} * f^({-b:+.4g})"
        else:
            w = 1.0 / np.abs(y)
            X = np.c_[np.ones_like(f), 1.0 / f] * w[:, None]
            coef, *_ = np.linalg.lstsq(X, y * w, rcond=None)
            a, b = float(coef[0]), float(coef[1])
            pred = a + b / f
            formula = f"K_A(f) = {a:.4g} {'+' if b >= 0 else '-'} {abs(b):.4g} / f"
        rel = (pred - y) / y
        out[axis] = {"form": form, "a": a, "b": b, "formula": formula + "  (f in Hz)",
                     "rms_rel_error": float(np.sqrt(np.mean(rel ** 2))), "max_rel_error": float(np.max(np.abs(rel))),
                     "n_points": int(f.size)}
    return out


def write_thesis_file(path: str | Path = THESIS_FILE) -> Path:
    """(Re)generate ``tuners/data/thesis_table_7_1.json``."""
    return GainTable.from_thesis().save(path)


if __name__ == "__main__":   # python -m tuners.gaintable: regenerate the shipped thesis table
    print(write_thesis_file())
