"""Recordings in the recording format v1 (``shared/specs/recording-format.md``): read, write, map.

A recording is a uniformly sampled multichannel time series of one stage run. Columns and units:

======== ===== ==============================================================  ===========
column   unit  meaning                                                         required
======== ===== ==============================================================  ===========
``t``    s     time of the sample, uniform spacing 1/sample_rate_hz            yes
``u0``   V     command voltage of actuator 0 at the amplifier input (DAQ)      yes
``y0``   µm    displacement at laser path A (stage centre)                     yes
``u1``   V     command voltage of actuator 1 at the amplifier input            two-axis
``y1``   µm    displacement at laser path B (stage edge)                       two-axis
``ve0``  V     voltage across the external charge-measuring capacitor, act. 0  no
``ve1``  V     the same for actuator 1                                         no
``r``    µm    reference of a closed-loop run                                  no
======== ===== ==============================================================  ===========

Other columns are kept as extra columns. Metadata are ``# key: value`` lines (CSV) or the
container's attributes; known keys are ``format`` (``piezo-lab-recording/1``),
``sample_rate_hz`` [Hz] (default 5000), ``source``, ``amplifier_gain`` (default 10),
``c_e_uF`` [µF], ``axes`` (1 or 2) and ``notes``; unknown keys are passed through unchanged.

Reading (:func:`read_recording`) accepts CSV and other text tables, Parquet, HDF5, NumPy ``.npz``
and MATLAB ``.mat``, optionally through a column mapping with scale factors
(``"t=time,u0=voltage*0.1,y0=disp"``). Every defect (missing column, NaN, non-numeric cell,
non-uniform or non-increasing ``t``, half of a second axis, an unknown format version) raises
:class:`RecordingError` naming the column and the row (the 1-based line number in a text file);
implausible magnitudes only warn (:class:`RecordingWarning`). A plainly numeric text table is
parsed by pandas' C reader (a 60 s two-axis CSV in ~1.5× the time of ``pandas.read_csv``,
``piezo-lab bench``); any other is read cell by cell, which names the first bad line and cell:
both give the same numbers and the same errors.

Writing (:func:`write_recording`, :class:`RecordingWriter`) never replaces an existing file unless
``overwrite=True``. All containers are written to ``<path>.part`` and renamed to ``<path>``
atomically when complete, so ``<path>`` is either absent or whole. CSV is also written
incrementally: rows are appended to ``<path>.part`` in chunks of ``chunk_rows``, each chunk
flushed and fsync'd before the next is started. A process killed at any moment (even by SIGKILL
or a power cut after the fsync) therefore leaves ``<path>.part`` holding the metadata, the header
and at least every completed chunk; :func:`read_recording` reads such a ``.part`` file directly
(dropping an unterminated last line, with a warning). Parquet, HDF5, ``.npz`` and ``.mat`` are
written whole at the end (their formats are not readable when cut short): a killed run leaves at
most an unreadable ``.part`` and never a damaged ``<path>``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from .errors import PiezoLabError

FORMAT = "piezo-lab-recording/1"
COLUMNS = ("t", "u0", "y0", "u1", "y1", "ve0", "ve1", "r")
REQUIRED = ("t", "u0", "y0")
UNITS = {"t": "s", "u0": "V", "y0": "µm", "u1": "V", "y1": "µm", "ve0": "V", "ve1": "V", "r": "µm"}
MEANING = {"t": "time", "u0": "command voltage of actuator 0", "y0": "displacement at laser path A",
           "u1": "command voltage of actuator 1", "y1": "displacement at laser path B",
           "ve0": "charge-capacitor voltage of actuator 0", "ve1": "charge-capacitor voltage of actuator 1",
           "r": "reference"}
DEFAULT_SAMPLE_RATE_HZ = 5000.0
DEFAULT_AMPLIFIER_GAIN = 10.0
T_RTOL = 1e-6
"""Tolerance on each step of ``t``, relative to 1/sample_rate_hz."""
DAQ_RANGE_V = 10.0
U_WARN_V = 2 * DAQ_RANGE_V
"""``|u|`` above this [V] (twice the DAQ's ±10 V) warns: it looks like the actuator voltage."""
Y_WARN_LOW_UM = 1e-3
"""A y column whose peak ``|y|`` is below this [µm] (1 nm) but not 0 warns: it looks like metres."""
Y_WARN_HIGH_UM = 1e3
"""A y column whose peak ``|y|`` is above this [µm] (1 mm, beyond any piezo stroke) warns: nm?"""
PART_SUFFIX = ".part"

_CONTAINERS = {".csv": "csv", ".txt": "text", ".dat": "text", ".tsv": "text", ".npz": "npz",
               ".h5": "hdf5", ".hdf5": "hdf5", ".parquet": "parquet", ".pq": "parquet", ".mat": "mat"}
_WRITABLE = {".csv": "csv", ".npz": "npz", ".h5": "hdf5", ".hdf5": "hdf5", ".parquet": "parquet", ".mat": "mat"}
_NA_TOKENS = {"na", "n/a", "nan", "null", "none", "-", "?"}
_T_FMT = "%.15g"


class RecordingError(PiezoLabError, ValueError):
    """A recording that breaks the format; the message names the file, the column and the row."""


class RecordingWarning(UserWarning):
    """A recording that is readable but looks wrong (units), see :func:`read_recording`."""


# --------------------------------------------------------------------------------------------
# the in-memory recording


@dataclass
class Recording:
    """One recording: columns of equal length and string metadata.

    :param data: column name -> float array [n]. ``t`` [s], ``u0``/``u1`` [V] (amplifier input),
        ``y0``/``y1`` [µm], ``ve0``/``ve1`` [V], ``r`` [µm]; other names are extra columns.
    :param meta: metadata, every ``# key: value`` line of the file (unknown keys included), values
        as strings.
    """

    data: dict[str, np.ndarray] = field(default_factory=dict)
    meta: dict[str, str] = field(default_factory=dict)

    def __post_init__(self):
        data = {}
        for k, v in dict(self.data).items():
            a = np.asarray(v, dtype=float)
            if a.ndim != 1:
                raise ValueError(f"column {k!r}: expected a 1-D array, got shape {a.shape}")
            data[str(k)] = a
        self.data = data
        self.meta = {str(k): str(v) for k, v in dict(self.meta).items()}

    @property
    def n(self) -> int:
        """Number of samples."""
        if "t" in self.data:
            return len(self.data["t"])
        return len(next(iter(self.data.values()))) if self.data else 0

    @property
    def axes(self) -> int:
        """2 if the recording has both ``u1`` and ``y1``, else 1."""
        return 2 if ("u1" in self.data and "y1" in self.data) else 1

    @property
    def sample_rate_hz(self) -> float:
        """Sampling rate [Hz]: ``meta['sample_rate_hz']`` if stated, else (n-1)/(t[-1]-t[0]),
        else the format's default 5000 Hz."""
        s = self.meta.get("sample_rate_hz")
        if s not in (None, ""):
            return float(s)
        t = self.data.get("t")
        if t is not None and len(t) >= 2 and t[-1] > t[0]:
            return (len(t) - 1) / float(t[-1] - t[0])
        return DEFAULT_SAMPLE_RATE_HZ

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(self.data)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def validate(self, *, t_rtol: float = T_RTOL) -> "Recording":
        """Check the recording as :func:`read_recording` does (rows named 1-based); returns self."""
        _validate(self, "recording", lambda i: f"row {i + 1}", stated_fs=_stated_rate(self.meta, None, "recording"),
                  t_rtol=t_rtol)
        return self

    @classmethod
    def from_result(cls, result, *, params=None, source: str = "piezo-lab twin", notes: str = "") -> "Recording":
        """A recorded simulator :class:`~piezo_env.simulator.Result` as a two-axis recording.

        u: DAQ outputs [V]; y: laser readings ``y*_meas`` [µm]; ve: V_e readings [V]; r: reference
        [µm] (for an open-loop run the command is in u and r is 0). ``params`` (TwinParams) adds
        ``amplifier_gain``, ``c_e_uF`` and ``params_digest`` to the metadata.
        """
        if result.signals is None:
            raise ValueError("the run was not recorded (record=False); nothing to write")
        return cls.from_signals(result.signals, result.reference, result.seed, params=params, source=source,
                                notes=notes)

    @classmethod
    def from_signals(cls, signals, reference, seed: int, *, params=None, source: str = "piezo-lab twin",
                     notes: str = "", extra_meta: dict | None = None) -> "Recording":
        """Twin signals (the names of :data:`piezo_env.layout.SIGNALS`) as a two-axis recording.

        Serves :meth:`from_result` and the open-loop per-axis runs of
        :meth:`piezo_env.Simulator.open_loop` (whose ``r`` is 0).
        """
        s = signals
        fs = reference.sample_rate_hz
        data = {"t": reference.t, "u0": s["u0"], "y0": s["y0_meas"], "u1": s["u1"], "y1": s["y1_meas"],
                "ve0": s["v_e0"], "ve1": s["v_e1"], "r": s["r"] if "r" in s else np.zeros(reference.n)}
        meta = {"format": FORMAT, "sample_rate_hz": f"{fs:g}", "source": source,
                "amplifier_gain": f"{params['amplifier.gain'] if params else 10:g}",
                "c_e_uF": f"{params['charge.c_e_uF'] if params else 84:g}", "axes": "2",
                "reference": str(reference.name), "seed": str(seed)}
        if params is not None:
            meta["params_digest"] = params.digest()
        if notes:
            meta["notes"] = notes
        meta.update({k: str(v) for k, v in (extra_meta or {}).items()})
        return cls(data, meta)


# --------------------------------------------------------------------------------------------
# column mapping

_FACTOR = re.compile(r"\s*([*/])\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*$")


def parse_mapping(mapping: str | Mapping[str, Any]) -> dict[str, tuple[str, float]]:
    """Parse a column mapping into ``{our name: (source column, scale)}``.

    ``"t=time,u0=voltage*0.1,y0=disp/1000"``: each entry is ``name=source`` followed by any number
    of ``*number`` or ``/number`` factors. A dict may map to ``"source*scale"`` strings, to
    ``(source, scale)`` tuples or to an int column position (``3`` is ``col3``). The recording
    then holds exactly the mapped columns, each ``source * scale``.
    """
    if isinstance(mapping, str):
        items = []
        for part in mapping.split(","):
            if not part.strip():
                continue
            if "=" not in part:
                raise RecordingError(f"mapping entry {part.strip()!r} is not of the form name=source[*scale]")
            k, v = part.split("=", 1)
            items.append((k.strip(), v))
    else:
        items = list(dict(mapping).items())
    out: dict[str, tuple[str, float]] = {}
    for k, v in items:
        k = str(k).strip()
        if not k:
            raise RecordingError(f"mapping entry for {v!r} has no name")
        if k in out:
            raise RecordingError(f"mapping names {k!r} twice")
        if isinstance(v, tuple):
            if len(v) != 2:
                raise RecordingError(f"mapping {k}: expected (source, scale), got {v!r}")
            src, scale = str(v[0]), float(v[1])
        elif isinstance(v, (int, np.integer)) and not isinstance(v, bool):
            src, scale = f"col{int(v)}", 1.0
        else:
            src, scale = _parse_source(str(v), k)
        out[k] = (src, scale)
    if not out:
        raise RecordingError("the mapping is empty")
    return out


def _parse_source(expr: str, name: str) -> tuple[str, float]:
    scale = 1.0
    rest = expr.strip()
    while True:
        m = _FACTOR.search(rest)
        if not m:
            break
        if m.start() == 0:
            raise RecordingError(f"mapping {name}={expr.strip()}: no source column before the factor")
        x = float(m.group(2))
        if m.group(1) == "*":
            scale *= x
        else:
            if x == 0:
                raise RecordingError(f"mapping {name}={expr.strip()}: division by zero")
            scale /= x
        rest = rest[: m.start()].rstrip()
    if not rest:
        raise RecordingError(f"mapping {name}={expr.strip()}: no source column")
    return rest, scale


# --------------------------------------------------------------------------------------------
# reading


@dataclass
class _Raw:
    columns: dict[str, Any]  # name -> list of str cells or np.ndarray
    meta: dict[str, str]
    where: Callable[[int], str]  # data row index -> "line 12" / "row 5"
    aliases: dict[str, str] = field(default_factory=dict)  # col0 -> header name (text files)
    n: int | None = None  # number of rows (text files)


def read_recording(path: str | Path, mapping: str | Mapping[str, Any] | None = None, *,
                   sample_rate_hz: float | None = None, header: bool | None = True, sep: str | None = None,
                   t_rtol: float = T_RTOL) -> Recording:
    """Read a recording from CSV/text, Parquet, HDF5, ``.npz`` or ``.mat``, checked against the format.

    The container follows the extension (``.csv .txt .dat .tsv`` text, ``.parquet .pq``, ``.h5
    .hdf5``, ``.npz``, ``.mat``; unknown extensions are read as text). A ``<name>.part`` file left
    by an interrupted :class:`RecordingWriter` is read as ``<name>``; its unterminated last line,
    if any, is dropped with a warning.

    :param mapping: our column names -> source columns with scale factors, e.g.
        ``"t=time,u0=voltage*0.1,y0=disp"`` (see :func:`parse_mapping`); the result then holds
        only the mapped columns. Without it the file must use our names; extra columns are kept
        (those that are not numeric are dropped). In text files ``colN`` (0-based) names the N-th
        column by position, always in a header-less file, and in a file with a header too when
        no column has that name.
    :param sample_rate_hz: the sampling rate [Hz]. Overrides ``meta['sample_rate_hz']`` and is
        stored there. If the source has no ``t``, ``t = arange(n) / sample_rate_hz`` [s] is
        generated (``meta['t_generated']`` says so). Without it the rate is the stated one, the
        default 5000 Hz for a file declaring ``format``, else inferred as (n-1)/(t[-1]-t[0]).
    :param header: text files: True (default) if the first non-``#`` line names the columns,
        False if there is no header (columns are then ``col0, col1, …``), None to guess (a first
        line of numbers is data). A numeric first line with header=True is an error.
    :param sep: text files: the separator; None sniffs the first line (comma, else semicolon, else
        runs of whitespace). ``"whitespace"`` or ``" "`` means runs of spaces and tabs.
    :param t_rtol: tolerance on each step of ``t`` relative to 1/sample_rate_hz (the format's
        1e-6). Loosen it explicitly for a lab file whose time stamps jitter.
    :raises RecordingError: the format is broken; the message names the column and the row
        (the 1-based line number in a text file, the 1-based row in other containers).
    :raises FileNotFoundError: no such file (the message mentions a ``.part`` sibling if any).
    """
    path = Path(path)
    if not path.exists():
        part = _part_path(path)
        hint = f"; {part} exists: a partial recording left by an interrupted writer, read that" if part.exists() else ""
        raise FileNotFoundError(f"{path} not found{hint}")
    if path.is_dir():
        raise RecordingError(f"{path}: is a directory, not a recording file")
    kind = _container_of(path)
    if kind in ("csv", "text"):
        try:
            raw = _load_text(path, header=header, sep=sep, partial=path.name.endswith(PART_SUFFIX))
        except csv.Error as e:
            raise RecordingError(f"{path}: not a readable text table ({e})") from None
    else:
        loader = {"npz": _load_npz, "hdf5": _load_hdf5, "parquet": _load_parquet}.get(kind, _load_mat)
        try:
            raw = loader(path)
        except (RecordingError, ImportError):
            raise
        except Exception as e:  # noqa: BLE001  the container libraries raise anything on hostile bytes
            what = {"npz": "NumPy .npz", "hdf5": "HDF5", "parquet": "Parquet"}.get(kind, "MATLAB")
            raise RecordingError(f"{path}: not a readable {what} file ({type(e).__name__}: {e})") from None
    return _assemble(raw, path, mapping, sample_rate_hz=sample_rate_hz, t_rtol=t_rtol)


def _container_of(path: Path, *, write: bool = False) -> str:
    name = path.name.lower()
    if name.endswith(PART_SUFFIX):
        name = name[: -len(PART_SUFFIX)]
    ext = os.path.splitext(name)[1]
    if write:
        if ext not in _WRITABLE:
            raise RecordingError(f"{path}: cannot tell the container from the extension {ext or '(none)'!r}; "
                             f"use one of {', '.join(sorted(_WRITABLE))}")
        return _WRITABLE[ext]
    return _CONTAINERS.get(ext, "text")


def _part_path(path: Path) -> Path:
    return path.with_name(path.name + PART_SUFFIX)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def _text_lines(text: str):
    """(0-based line index, line without its ``\\n``/``\\r\\n``, offset of the line, offset of the
    next) for each line of ``text``, lazily (as ``text.split("\\n")`` without a final empty piece)."""
    pos, k, n = 0, 0, len(text)
    while pos < n:
        end = text.find("\n", pos)
        if end < 0:
            end = n
        ln = text[pos:end]
        yield k, (ln[:-1] if ln.endswith("\r") else ln), pos, end + 1
        pos, k = end + 1, k + 1


def _splitter(sep: str):
    if sep in ("whitespace", " "):
        def split_all(ls):
            return [ln.split() for ln in ls]
    elif len(sep) == 1:
        def split_all(ls):
            return list(csv.reader(ls, delimiter=sep, quotechar='"'))
    else:
        def split_all(ls):
            return [ln.split(sep) for ln in ls]
    return split_all


@dataclass
class _Head:
    meta: dict
    names: list
    header_line: int | None  # 1-based line of the header, None without one
    start: int               # 0-based index of the first body line
    body_at: int             # offset of the first body line in the text
    sep: str


def _text_head(path: Path, text: str, *, header: bool | None, sep: str | None) -> _Head:
    """The metadata lines, the separator and the header (or the column names of a header-less
    file) at the top of a text table; reads only as far as the header."""
    meta: dict[str, str] = {}
    count = 0
    for i, line, at, nxt in _text_lines(text):
        count = i + 1
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            body = s[1:].strip()
            if ":" in body:
                k, v = body.split(":", 1)
                if k.strip():
                    meta[k.strip()] = v.strip()
            continue
        break
    else:
        raise RecordingError(f"{path}: no header row and no data (only {count} metadata/blank lines)")

    first = line
    if sep is None:
        sep = "," if "," in first else (";" if ";" in first else "whitespace")
    first_fields = _splitter(sep)([first])[0]
    nonempty = [f for f in first_fields if f.strip()]
    looks_numeric = bool(nonempty) and all(_is_number(f) for f in nonempty)
    if header is None:
        header = not looks_numeric
    elif header and looks_numeric:
        raise RecordingError(f"{path}: line {i + 1} ({first[:60]!r}) looks like data, not a header row; pass "
                             "header=False for a header-less file (its columns are then named col0, col1, …)")
    if header:
        names = []
        for j, f in enumerate(first_fields):
            nm = f.strip().strip('"').strip()
            names.append(nm if nm else f"col{j}")
        dup = sorted({nm for nm in names if names.count(nm) > 1})
        if dup:
            raise RecordingError(f"{path}: line {i + 1}: the header names column(s) {', '.join(map(repr, dup))} twice")
        return _Head(meta, names, i + 1, i + 1, nxt, sep)
    return _Head(meta, [f"col{j}" for j in range(len(first_fields))], None, i, at, sep)


def _decode(blob: bytes) -> str:
    try:
        return blob.decode("utf-8-sig")
    except UnicodeDecodeError:
        return blob.decode("latin-1")


def _load_text(path: Path, *, header: bool | None, sep: str | None, partial: bool) -> _Raw:
    blob = path.read_bytes()
    if partial and blob and not blob.endswith(b"\n"):
        cut = blob.rfind(b"\n") + 1
        dropped = _decode(blob[cut:])
        blob = blob[:cut]
        lineno = blob.count(b"\n") + 1
        warnings.warn(f"{path}: dropped the unterminated last line {lineno} "
                      f"({dropped[:40]!r}…), cut off when the writer was interrupted", RecordingWarning, stacklevel=3)
    raw = _load_text_fast(path, blob, header=header, sep=sep)
    return raw if raw is not None else _load_text_exact(path, _decode(blob), header=header, sep=sep)


def _load_text_exact(path: Path, text: str, *, header: bool | None, sep: str | None) -> _Raw:
    """Every cell kept as a string (through ``float()`` later), so that each defect is named by its
    line and cell."""
    h = _text_head(path, text, header=header, sep=sep)
    names, header_line = h.names, h.header_line
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()  # the file ends with a newline
    linenos = []
    body = []
    for k in range(h.start, len(lines)):
        ln = lines[k]
        if ln.endswith("\r"):
            ln = ln[:-1]
        if ln.strip():
            linenos.append(k + 1)
            body.append(ln)
    rows = _splitter(h.sep)(body)
    ncol = len(names)
    for r, ln in zip(rows, linenos):
        if len(r) != ncol:
            ref = f"the header (line {header_line})" if header_line else f"line {linenos[0]}"
            raise RecordingError(f"{path}: line {ln} has {len(r)} fields, {ref} has {ncol}"
                                 f"{' (missing value?)' if len(r) < ncol else ''}")
    cols = list(zip(*rows)) if rows else [() for _ in names]
    columns = {nm: list(c) for nm, c in zip(names, cols)}
    aliases = {f"col{j}": nm for j, nm in enumerate(names) if f"col{j}" not in columns}
    return _Raw(columns, h.meta, lambda r: f"line {linenos[r]}", aliases, n=len(rows))


def _load_text_fast(path: Path, blob: bytes, *, header: bool | None, sep: str | None) -> _Raw | None:
    """A plainly numeric text table parsed by pandas' C reader, or None: then
    :func:`_load_text_exact` reads it and names the bad line and cell.

    Taken only when nothing can differ from the exact path: UTF-8 (or ASCII) text, a
    one-character separator (or runs of whitespace), no blank line in the body (it would read
    as empty cells), no bare carriage return, one row per line (no quoted newlines), exactly as
    many fields in every row as the header has, and every cell a number (an empty cell, NaN,
    text or a boolean sends the whole file down the exact path). Each number is the float64
    ``float()`` gives (pandas' round-trip conversion); an integer column's ``-0`` reads as 0.
    """
    try:
        import pandas as pd
    except ImportError:  # a core dependency, but the exact path needs nothing beyond NumPy
        return None
    # the lines up to the header (or the first data line), decoded alone
    pos = 3 if blob.startswith(b"\xef\xbb\xbf") else 0
    while True:
        end = blob.find(b"\n", pos)
        if end < 0:
            return None
        s = blob[pos:end].strip()
        pos = end + 1
        if s and not s.startswith(b"#"):
            break
    try:
        head_text = blob[:pos].decode("utf-8-sig")
        h = _text_head(path, head_text, header=header, sep=sep)
    except (UnicodeDecodeError, RecordingError):
        return None  # the exact path decodes the whole file and raises its own error
    at = len(head_text[:h.body_at].encode("utf-8")) + (3 if blob.startswith(b"\xef\xbb\xbf") else 0)
    whitespace = h.sep in ("whitespace", " ")
    ncol = len(h.names)
    if (not whitespace and len(h.sep) != 1) or ncol < 1:
        return None
    body = blob[at:]
    if not body or body.isspace():
        return None
    if b"\r" in body and body.count(b"\r") != body.count(b"\r\n"):
        return None  # a bare CR: pandas would end a line there, the exact path does not
    # a blank line stays a row of empty cells (skip_blank_lines=False), which sends the file to the
    # exact path; only a quoted newline could make pandas' rows differ from the lines
    rows = (body.count(b"\n") + (0 if body.endswith(b"\n") else 1)) if b'"' in body else None
    kw = {} if int(pd.__version__.split(".")[0]) >= 3 else {"float_precision": "round_trip"}  # 3.x: exact by default
    try:
        df = pd.read_csv(io.BytesIO(body), sep=r"\s+" if whitespace else h.sep, header=None, engine="c",
                         encoding="utf-8", na_filter=False, skip_blank_lines=False, index_col=False,
                         quoting=csv.QUOTE_NONE if whitespace else csv.QUOTE_MINIMAL, low_memory=False, **kw)
    except Exception:  # any tokenising or decoding problem: the exact path says which line
        return None
    if df.shape[1] != ncol or (rows is not None and df.shape[0] != rows):
        return None
    cols = []
    for c in df.columns:
        col = df[c]
        if col.dtype.kind not in "fiu":
            return None
        a = col.to_numpy(dtype=np.float64)
        if np.isnan(a).any():
            return None
        cols.append(a)
    names = h.names
    aliases = {f"col{j}": nm for j, nm in enumerate(names) if f"col{j}" not in names}
    start = h.start
    # no blank lines: data row r is on line start + 1 + r
    return _Raw(dict(zip(names, cols)), h.meta, lambda r: f"line {start + 1 + r}", aliases, n=len(df))


def _str_of(v) -> str:
    """A container attribute or scalar as a metadata string."""
    if isinstance(v, bytes):
        return v.decode("utf-8", "replace")
    if isinstance(v, np.ndarray):
        flat = [_str_of(x) for x in v.reshape(-1)] if (v.dtype.kind in "SU" or v.dtype == object) else v.reshape(-1).tolist()
        return str(flat[0]) if len(flat) == 1 else json.dumps(flat)
    if isinstance(v, np.generic):
        return str(v.item())
    return str(v)


def _add_array(columns: dict, meta: dict, name: str, a: np.ndarray, *, size1_is_meta: bool = False) -> None:
    """Put a container's array into the columns (vectors; n×k matrices as ``name[j]``) or the meta."""
    a = np.asarray(a)
    if a.dtype.kind in "SU" or (a.dtype == object and a.size <= 1):
        meta[name] = _str_of(a)
        return
    if a.dtype.kind not in "biuf" and a.dtype != object:
        return  # complex, structs, …: not a recording column
    if a.ndim == 0 or (size1_is_meta and a.size == 1):
        meta[name] = _str_of(a)
        return
    if a.ndim == 1 or (a.ndim == 2 and min(a.shape) == 1):
        columns[name] = a.reshape(-1)
    elif a.ndim == 2:
        m = a if a.shape[0] >= a.shape[1] else a.T  # more samples than channels
        for j in range(m.shape[1]):
            columns[f"{name}[{j}]"] = m[:, j]


def _rows(i: int) -> str:
    return f"row {i + 1}"


def _load_npz(path: Path) -> _Raw:
    columns: dict[str, Any] = {}
    meta: dict[str, str] = {}
    with np.load(path, allow_pickle=False) as z:
        for k in z.files:
            a = z[k]
            if k == "__meta__":
                meta.update({str(a_): str(b) for a_, b in json.loads(str(a)).items()})
            else:
                _add_array(columns, meta, k, a)
    return _Raw(columns, meta, _rows)


def _need(module: str):
    try:
        return __import__(module)
    except ImportError:
        raise ImportError(f"reading/writing this container needs {module}: pip install 'piezo-lab[io]'") from None


def _load_hdf5(path: Path, *, matlab: bool = False) -> _Raw:
    h5py = _need("h5py")
    columns: dict[str, Any] = {}
    meta: dict[str, str] = {}
    with h5py.File(path, "r") as f:
        for k, v in f.attrs.items():
            if not k.startswith("MATLAB_"):
                meta[k] = _str_of(v)
        for k, ds in f.items():
            if not isinstance(ds, h5py.Dataset) or k.startswith("#"):
                continue
            cls = ds.attrs.get("MATLAB_class")
            a = ds[()]
            if _str_of(cls) == "char":
                meta[k] = "".join(map(chr, np.asarray(a).reshape(-1)))
            elif isinstance(a, (bytes, str)):
                meta[k] = _str_of(a)
            else:
                _add_array(columns, meta, k, a, size1_is_meta=matlab)
    return _Raw(columns, meta, _rows)


def _load_parquet(path: Path) -> _Raw:
    _need("pyarrow")
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    md = table.schema.metadata or {}
    meta: dict[str, str] = {}
    if b"piezo_lab_meta" in md:
        meta = {str(k): str(v) for k, v in json.loads(md[b"piezo_lab_meta"]).items()}
    else:
        for k, v in md.items():
            if k not in (b"pandas", b"ARROW:schema"):
                meta[k.decode("utf-8", "replace")] = v.decode("utf-8", "replace")
    columns: dict[str, Any] = {}
    for name in table.column_names:
        if name.startswith("__index_level_"):
            continue
        columns[name] = table.column(name).to_numpy(zero_copy_only=False)
    return _Raw(columns, meta, _rows)


def _load_mat(path: Path) -> _Raw:
    import scipy.io

    try:
        with open(path, "rb") as f:
            m = scipy.io.loadmat(f, squeeze_me=False, chars_as_strings=True)
    except (NotImplementedError, ValueError) as e:  # MATLAB v7.3 files are HDF5
        try:
            import h5py
        except ImportError:
            h5py = None
        if h5py is not None and h5py.is_hdf5(path):
            return _load_hdf5(path, matlab=True)
        if isinstance(e, NotImplementedError):
            _need("h5py")
        raise RecordingError(f"{path}: not a readable MATLAB file ({e})") from None
    columns: dict[str, Any] = {}
    meta: dict[str, str] = {}
    for k, a in m.items():
        if k.startswith("__"):
            continue
        a = np.asarray(a)
        if k == "meta_json" and a.dtype.kind == "U":
            meta.update({str(x): str(y) for x, y in json.loads("".join(a.reshape(-1))).items()})
        elif a.dtype.names:  # a struct: its scalar/char fields are metadata
            if a.size == 1:
                for fn in a.dtype.names:
                    meta[fn if k == "meta" else f"{k}.{fn}"] = _str_of(a.reshape(-1)[0][fn])
        elif a.dtype.kind == "U":
            meta[k] = "".join(a.reshape(-1))
        elif a.dtype.kind in "biuf":
            _add_array(columns, meta, k, a, size1_is_meta=True)
    return _Raw(columns, meta, _rows)


def _column_label(ours: str, src: str) -> str:
    return f"column {ours!r}" if ours == src else f"column {ours!r} (source column {src!r})"


def _strict_float(vals, label: str, where: Callable[[int], str], path) -> np.ndarray:
    try:
        arr = np.asarray(vals, dtype=float)
    except (ValueError, TypeError):
        for i, v in enumerate(vals):
            try:
                float(v)
            except (ValueError, TypeError):
                s = "" if v is None else str(v).strip()
                if s == "":
                    what = "empty cell (missing value)"
                elif s.lower() in _NA_TOKENS:
                    what = f"missing value {s!r}"
                else:
                    what = f"non-numeric cell {s!r}"
                raise RecordingError(f"{path}: {label}, {where(i)}: {what}") from None
        raise
    arr = arr.reshape(-1)
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argmax(bad))
        what = "NaN (missing value)" if np.isnan(arr[i]) else f"infinite value {arr[i]}"
        raise RecordingError(f"{path}: {label}, {where(i)}: {what}")
    return arr


def _lenient_float(vals) -> np.ndarray | None:
    try:
        return np.asarray(vals, dtype=float).reshape(-1)
    except (ValueError, TypeError):
        return None


def _stated_rate(meta: dict, sample_rate_hz: float | None, path) -> float | None:
    if sample_rate_hz is not None:
        fs = float(sample_rate_hz)
        if not (math.isfinite(fs) and fs > 0):
            raise RecordingError(f"{path}: sample_rate_hz={sample_rate_hz!r} must be a positive number [Hz]")
        return fs
    s = meta.get("sample_rate_hz")
    if s not in (None, ""):
        try:
            fs = float(s)
        except ValueError:
            raise RecordingError(f"{path}: metadata sample_rate_hz: {s!r} is not a number [Hz]") from None
        if not (math.isfinite(fs) and fs > 0):
            raise RecordingError(f"{path}: metadata sample_rate_hz: {s!r} must be positive [Hz]")
        return fs
    if "format" in meta:
        return DEFAULT_SAMPLE_RATE_HZ  # the format's default
    return None


def _assemble(raw: _Raw, path: Path, mapping, *, sample_rate_hz, t_rtol) -> Recording:
    meta = dict(raw.meta)
    fmt = meta.get("format")
    if fmt is not None and fmt != FORMAT:
        raise RecordingError(f"{path}: format {fmt!r} is not supported; this reader reads {FORMAT!r}")
    stated_fs = _stated_rate(meta, sample_rate_hz, path)
    if sample_rate_hz is not None:
        meta["sample_rate_hz"] = f"{stated_fs:.12g}"

    available = list(raw.columns)
    positional = (f" (or col0…col{len(available) - 1} by position)" if raw.aliases and available else "")
    avail_text = f"available columns: {', '.join(map(repr, available)) or 'none'}{positional}"
    if mapping is None:
        sel = {nm: (nm, 1.0) for nm in available}
        strict = [nm for nm in available if nm in COLUMNS]
    else:
        sel = {}
        for ours, (src, scale) in parse_mapping(mapping).items():
            key = src if src in raw.columns else raw.aliases.get(src)
            if key is None:
                raise RecordingError(f"{path}: mapping {ours}={src}: the file has no column {src!r}; {avail_text}")
            sel[ours] = (key, scale)
        strict = list(sel)

    data: dict[str, np.ndarray] = {}
    for ours, (src, scale) in sel.items():
        label = _column_label(ours, src)
        if ours in strict:
            arr = _strict_float(raw.columns[src], label, raw.where, path)
        else:
            arr = _lenient_float(raw.columns[src])
            if arr is None:
                continue  # a non-numeric extra column: not part of the recording
        data[ours] = arr * scale if scale != 1.0 else arr

    lengths = {k: len(v) for k, v in data.items() if k in strict}
    if len(set(lengths.values())) > 1:
        raise RecordingError(f"{path}: columns differ in length: "
                             + ", ".join(f"{k} {n}" for k, n in lengths.items()))
    n = raw.n if raw.n is not None else (next(iter(lengths.values())) if lengths else
                                         (len(next(iter(data.values()))) if data else 0))
    for k in [k for k in data if k not in strict and len(data[k]) != n]:
        warnings.warn(f"{path}: extra column {k!r} has {len(data[k])} values, the recording {n}; left out",
                      RecordingWarning, stacklevel=3)
        del data[k]

    if "t" not in data and sample_rate_hz is not None:
        data = {"t": np.arange(n) / stated_fs, **data}
        meta["t_generated"] = f"t = row / sample_rate_hz ({stated_fs:.12g} Hz); the source has no time column"

    for name in REQUIRED:
        if name not in data:
            hint = ""
            if name == "t":
                hint = "; pass sample_rate_hz= to generate t for a file without a time column"
            if mapping is None:
                hint += "; map the file's columns to ours with mapping=, e.g. 't=time,u0=volt*0.1,y0=disp'"
            raise RecordingError(f"{path}: missing required column {name!r} ({MEANING[name]} [{UNITS[name]}]); "
                                 f"{avail_text}{hint}")
    rec = Recording(data, meta)
    _validate(rec, path, raw.where, stated_fs=stated_fs, t_rtol=t_rtol)
    _plausibility(rec, path)
    return rec


def _validate(rec: Recording, path, where: Callable[[int], str], *, stated_fs: float | None, t_rtol: float) -> None:
    data, meta = rec.data, rec.meta
    for name in REQUIRED:
        if name not in data:
            raise RecordingError(f"{path}: missing required column {name!r} ({MEANING[name]} [{UNITS[name]}]); "
                                 f"columns: {', '.join(map(repr, data)) or 'none'}")
    n = len(data["t"])
    for k, v in data.items():
        if len(v) != n:
            raise RecordingError(f"{path}: column {k!r} has {len(v)} values, t has {n}")
        bad = ~np.isfinite(v)
        if bad.any() and k in COLUMNS:
            i = int(np.argmax(bad))
            raise RecordingError(f"{path}: column {k!r}, {where(i)}: {'NaN (missing value)' if np.isnan(v[i]) else 'infinite value'}")
    has_u1, has_y1 = "u1" in data, "y1" in data
    if has_u1 != has_y1:
        have, miss = ("u1", "y1") if has_u1 else ("y1", "u1")
        raise RecordingError(f"{path}: incomplete two-axis recording: column {have!r} is present but {miss!r} "
                             f"({MEANING[miss]} [{UNITS[miss]}]) is missing; a second axis needs both u1 and y1")
    if "axes" in meta:
        try:
            axes = int(meta["axes"])
        except ValueError:
            axes = None
        if axes not in (1, 2):
            raise RecordingError(f"{path}: metadata axes: {meta['axes']!r} must be 1 or 2")
        if axes != rec.axes:
            raise RecordingError(f"{path}: metadata axes: {axes} but the columns make a {rec.axes}-axis recording"
                                 f" ({'u1 and y1 missing' if axes == 2 else 'u1 and y1 present'})")
    t = data["t"]
    if n < 2:
        return
    dt = np.diff(t)
    fs = stated_fs
    how = "stated" if stated_fs is not None else "inferred from t"
    if fs is None and t[-1] > t[0]:
        fs = (n - 1) / float(t[-1] - t[0])
    if fs is None:  # t does not increase overall
        bad = dt <= 0
    else:
        step = 1.0 / fs
        bad = np.abs(dt - step) > t_rtol * step
    if bad.any():
        j = int(np.argmax(bad))
        i = j + 1
        if dt[j] <= 0:
            raise RecordingError(f"{path}: column 't' does not increase at {where(i)}: t = {t[i]:.12g} s "
                                 f"follows t = {t[j]:.12g} s ({where(j)})")
        raise RecordingError(f"{path}: column 't' is not uniformly sampled at {where(i)}: step {dt[j]:.9g} s "
                             f"from {where(j)}, expected {step:.9g} s = 1/sample_rate_hz ({how}: {fs:.9g} Hz) "
                             f"within {t_rtol:g} relative")


def _plausibility(rec: Recording, path) -> None:
    if rec.n == 0:
        return
    try:
        gain = float(rec.meta.get("amplifier_gain", DEFAULT_AMPLIFIER_GAIN))
    except ValueError:
        gain = DEFAULT_AMPLIFIER_GAIN
    for name in ("y0", "y1", "r"):
        if name in rec.data:
            peak = float(np.max(np.abs(rec.data[name])))
            if 0 < peak < Y_WARN_LOW_UM:
                warnings.warn(f"{path}: column {name!r} peaks at {peak:.3g} µm, below 1 nm: it looks like metres, "
                              f"not µm (scale it, e.g. mapping {name}=<column>*1e6)", RecordingWarning, stacklevel=3)
            elif peak > Y_WARN_HIGH_UM:
                warnings.warn(f"{path}: column {name!r} reaches {peak:.4g} µm = {peak / 1000:.3g} mm, beyond any "
                              f"piezo stroke: it looks like nm, not µm (scale it, e.g. mapping {name}=<column>*1e-3)",
                              RecordingWarning, stacklevel=3)
    for name in ("u0", "u1"):
        if name in rec.data:
            peak = float(np.max(np.abs(rec.data[name])))
            if peak > U_WARN_V:
                warnings.warn(f"{path}: column {name!r} reaches {peak:.4g} V, far outside the DAQ's ±{DAQ_RANGE_V:g} V: "
                              f"it looks like the actuator voltage after the amplifier, not its input (scale it by "
                              f"1/amplifier_gain, e.g. mapping {name}=<column>*{1 / gain:g})", RecordingWarning,
                              stacklevel=3)


# --------------------------------------------------------------------------------------------
# writing


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _refuse_existing(path: Path, overwrite: bool) -> None:
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite) to replace it")


def _claim_part(path: Path, overwrite: bool) -> int:
    """Create ``<path>.part`` (refusing a leftover one unless overwrite) and return its fd."""
    part = _part_path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    try:
        return os.open(part, flags, 0o644)
    except FileExistsError:
        raise FileExistsError(f"{part} exists: a partial recording of an interrupted (or a concurrent) writer; read "
                              "it with read_recording, or remove it or pass overwrite=True to replace it") from None


def _finalise(path: Path, overwrite: bool) -> None:
    """Rename ``<path>.part`` to ``<path>`` atomically; without overwrite, never replace a file."""
    part = _part_path(path)
    if overwrite:
        os.replace(part, path)
    else:
        try:
            os.link(part, path)  # atomic, fails if path exists
        except FileExistsError:
            raise FileExistsError(f"{path} appeared while it was being written; the recording is kept in {part}") from None
        except OSError:  # a filesystem without hard links
            if path.exists():
                raise FileExistsError(f"{path} appeared while it was being written; the recording is kept in {part}") from None
            os.replace(part, path)
        else:
            os.unlink(part)
    _fsync_dir(path.parent)


def _writer_meta(meta: Mapping[str, Any] | None, sample_rate_hz: float | None = None) -> dict[str, str]:
    meta = dict(meta or {})
    out = {"format": FORMAT}
    if "sample_rate_hz" not in meta:
        out["sample_rate_hz"] = f"{sample_rate_hz if sample_rate_hz is not None else DEFAULT_SAMPLE_RATE_HZ:.12g}"
    for k, v in meta.items():
        k, v = str(k), str(v)
        if not k.strip() or ":" in k or "\n" in k or "\r" in k or k != k.strip():
            raise ValueError(f"metadata key {k!r}: must be non-empty, without ':', newlines or surrounding blanks")
        if "\n" in v or "\r" in v:
            raise ValueError(f"metadata {k}: the value must be one line")
        if k != "format":
            out[k] = v.strip()
    return out


def _check_columns(names) -> list[str]:
    names = [str(c) for c in names]
    for c in names:
        if not c or c != c.strip() or any(ch in c for ch in ',"\n\r') or c.startswith("#"):
            raise ValueError(f"column name {c!r}: must be non-empty, without commas, quotes, newlines, a leading '#' "
                             "or surrounding blanks")
    dup = sorted({c for c in names if names.count(c) > 1})
    if dup:
        raise ValueError(f"column(s) {', '.join(dup)} named twice")
    missing = [c for c in REQUIRED if c not in names]
    if missing:
        raise ValueError(f"missing required column(s) {', '.join(missing)} (t [s], u0 [V], y0 [µm] are required)")
    if ("u1" in names) != ("y1" in names):
        raise ValueError("a two-axis recording needs both u1 [V] and y1 [µm]; only "
                         f"{'u1' if 'u1' in names else 'y1'} given")
    return names


class RecordingWriter:
    """Write a CSV recording incrementally and crash-safely.

    Rows go to ``<path>.part``: the metadata lines and the header at once, then the appended rows
    in chunks of ``chunk_rows``, each written, flushed and fsync'd before :meth:`append` returns.
    :meth:`close` (or leaving the ``with`` block normally) writes the rest and renames
    ``<path>.part`` to ``<path>`` atomically. If the process dies (SIGKILL included),
    ``<path>.part`` stays behind holding every completed chunk, and :func:`read_recording` reads
    it; rows appended but not yet in a complete chunk are lost. Leaving the ``with`` block by an
    exception writes the buffered rows and keeps ``<path>.part`` without renaming it.

    >>> with RecordingWriter("run.csv", ["t", "u0", "y0"], {"source": "rig 2"}, sample_rate_hz=5000) as w:  # doctest: +SKIP
    ...     w.append({"t": t, "u0": u, "y0": y})

    :param path: the final ``.csv`` path.
    :param columns: column names in file order (``t, u0, y0`` required; ``u1`` with ``y1``);
        None takes them from the first :meth:`append`.
    :param meta: metadata; ``format`` is always written first, unknown keys are kept.
    :param sample_rate_hz: [Hz] written as ``sample_rate_hz`` unless ``meta`` has it (default 5000).
    :param overwrite: replace an existing ``<path>`` (and a leftover ``<path>.part``).
    :param chunk_rows: rows per flushed chunk.
    :param float_format: printf format of every column but ``t`` (``t`` uses ``%.15g``); the
        default ``%.9g`` keeps 9 significant digits (µm data: far below any sensor's resolution),
        ``%.17g`` round-trips float64 exactly.
    :param reserve: ``{key: width}``: metadata lines written now with the value ``pending`` padded
        to ``width`` bytes (UTF-8), filled in later by :meth:`fill` (in place: a value known only at
        the end of a run, such as why it stopped, while a killed run's ``.part`` still says
        ``pending``).
    :raises FileExistsError: ``<path>`` or ``<path>.part`` exists and overwrite is False.
    """

    def __init__(self, path: str | Path, columns=None, meta: Mapping[str, Any] | None = None, *,
                 sample_rate_hz: float | None = None, overwrite: bool = False, chunk_rows: int = 5000,
                 float_format: str = "%.9g", reserve: Mapping[str, int] | None = None):
        self.path = Path(path)
        if _container_of(self.path, write=True) != "csv":
            raise ValueError(f"{self.path}: RecordingWriter writes CSV (.csv) only; write other containers whole "
                             "with write_recording")
        if int(chunk_rows) < 1:
            raise ValueError(f"chunk_rows={chunk_rows} must be >= 1")
        self.part = _part_path(self.path)
        self.meta = _writer_meta(meta, sample_rate_hz)
        self.chunk_rows = int(chunk_rows)
        self.float_format = float_format
        float_format % 1.0  # fail early on a bad format
        self.overwrite = overwrite
        self.columns: list[str] | None = None
        self.rows_written = 0
        """Rows on disk (flushed and fsync'd)."""
        self.rows_appended = 0
        self._buf: list[np.ndarray] = []
        self._nbuf = 0
        self._closed = False
        _refuse_existing(self.path, overwrite)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._reserved: dict[str, tuple[int, int]] = {}
        res = dict(reserve or {})
        for k, w in res.items():
            if k in self.meta:
                raise ValueError(f"reserved metadata key {k!r} is also in meta")
            _writer_meta({k: "pending"})  # the key's rules
            if not (isinstance(w, int) and 7 <= w <= 4096):
                raise ValueError(f"reserve[{k!r}] = {w!r}: width must be an integer in 7..4096 characters")
        self._fd: int | None = _claim_part(self.path, overwrite)
        try:
            head = "".join(f"# {k}: {v}\n" for k, v in self.meta.items())
            pos = len(head.encode("utf-8"))
            for k, w in res.items():
                line = f"# {k}: "
                self._reserved[k] = (pos + len(line.encode("utf-8")), w)
                line += "pending".ljust(w) + "\n"
                head += line
                pos += len(line.encode("utf-8"))
            self._write(head)
            if columns is not None:
                self._set_columns(columns)
            os.fsync(self._fd)
        except BaseException:
            self._abandon()
            self.part.unlink(missing_ok=True)
            raise

    # -- internals
    def _write(self, text: str) -> None:
        b = memoryview(text.encode("utf-8"))
        while b:
            k = os.write(self._fd, b)
            b = b[k:]

    def _set_columns(self, columns) -> None:
        self.columns = _check_columns(columns)
        self._fmts = [_T_FMT if c == "t" else self.float_format for c in self.columns]
        self._write(",".join(self.columns) + "\n")

    def _write_rows(self, block: np.ndarray) -> None:
        s = io.StringIO()
        np.savetxt(s, block, delimiter=",", fmt=self._fmts)
        self._write(s.getvalue())
        os.fsync(self._fd)
        self.rows_written += len(block)

    def _drain(self, everything: bool) -> None:
        if not self._nbuf:
            return
        block = np.concatenate(self._buf, axis=0) if len(self._buf) > 1 else self._buf[0]
        k = len(block) if everything else (len(block) // self.chunk_rows) * self.chunk_rows
        for s in range(0, k, self.chunk_rows):
            self._write_rows(block[s:min(s + self.chunk_rows, k)])
        rest = block[k:]
        self._buf = [rest] if len(rest) else []
        self._nbuf = len(rest)

    def _abandon(self) -> None:
        if self._fd is not None:
            try:
                os.close(self._fd)
            finally:
                self._fd = None
        self._closed = True

    # -- API
    def append(self, rows: Mapping[str, Any]) -> None:
        """Append rows: ``{column: values}`` with every column, arrays of equal length (or scalars
        for one row). Complete chunks are on disk when this returns."""
        if self._closed:
            raise ValueError(f"{self.path}: the writer is closed")
        if self.columns is None:
            self._set_columns(list(rows))
            os.fsync(self._fd)
        missing = [c for c in self.columns if c not in rows]
        extra = [c for c in rows if c not in self.columns]
        if missing or extra:
            raise ValueError(f"{self.path}: append: " + "; ".join(
                p for p in (f"missing column(s) {', '.join(missing)}" if missing else "",
                            f"unknown column(s) {', '.join(map(str, extra))}" if extra else "") if p)
                + f" (columns are {', '.join(self.columns)})")
        arrs = [np.atleast_1d(np.asarray(rows[c], dtype=float)) for c in self.columns]
        lens = {c: a.shape for c, a in zip(self.columns, arrs)}
        if any(a.ndim != 1 for a in arrs) or len({len(a) for a in arrs}) != 1:
            raise ValueError(f"{self.path}: append: columns need equal 1-D lengths, got "
                             + ", ".join(f"{c} {s}" for c, s in lens.items()))
        block = np.column_stack(arrs)
        if not len(block):
            return
        self._buf.append(block)
        self._nbuf += len(block)
        self.rows_appended += len(block)
        if self._nbuf >= self.chunk_rows:
            self._drain(everything=False)

    def fill(self, key: str, value: Any) -> None:
        """Set a reserved metadata value (one line; longer than its width: cut, ending in '...')."""
        if self._closed:
            raise ValueError(f"{self.path}: the writer is closed")
        if key not in self._reserved:
            raise ValueError(f"metadata {key!r} was not reserved (reserved: {', '.join(self._reserved) or 'none'})")
        off, w = self._reserved[key]
        v = " ".join(str(value).split())
        b = v.encode("utf-8")
        if len(b) > w:
            b = b[:w - 3].decode("utf-8", "ignore").encode("utf-8") + b"..."
        os.pwrite(self._fd, b.ljust(w), off)

    def flush(self) -> None:
        """Write all buffered rows now (a short chunk) and fsync."""
        if self._closed:
            raise ValueError(f"{self.path}: the writer is closed")
        self._drain(everything=True)

    def close(self) -> Path:
        """Write the remaining rows, fsync and rename ``<path>.part`` to ``<path>``; returns ``path``."""
        if self._closed:
            return self.path
        if self.columns is None:
            self._abandon()
            os.unlink(self.part)
            raise ValueError(f"{self.path}: nothing was appended and no columns were given; nothing written")
        try:
            self._drain(everything=True)
            os.fsync(self._fd)
        finally:
            self._abandon()
        _finalise(self.path, self.overwrite)
        return self.path

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            self.close()
        elif not self._closed:
            try:
                if self.columns is not None:
                    self._drain(everything=True)
            finally:
                self._abandon()
        return False

    def __del__(self):
        if getattr(self, "_fd", None) is not None:
            try:
                os.close(self._fd)
            except OSError:
                pass


def _as_recording(obj) -> Recording:
    if isinstance(obj, Recording):
        return obj
    if hasattr(obj, "signals") and hasattr(obj, "reference"):
        return Recording.from_result(obj)
    if isinstance(obj, Mapping):
        return Recording(dict(obj), {})
    raise TypeError(f"expected a Recording, a simulator Result or a dict of columns, got {type(obj).__name__}")


def write_recording(rec_or_result, path: str | Path, *, overwrite: bool = False, chunk_rows: int = 5000,
                    float_format: str = "%.9g") -> Path:
    """Write a :class:`Recording` (or a recorded simulator Result, or a dict of columns) to ``path``.

    The container follows the extension: ``.csv`` (metadata lines, header, rows; written in chunks
    of ``chunk_rows`` through :class:`RecordingWriter`), ``.npz`` (one array per column, metadata
    as JSON in ``__meta__``), ``.h5``/``.hdf5`` (one dataset per column at the root, metadata as
    file attributes), ``.parquet`` (one column each, metadata as JSON under the schema key
    ``piezo_lab_meta``), ``.mat`` (one column vector per variable, metadata as JSON in the char
    variable ``meta_json``). Everything goes to ``<path>.part`` first and is renamed atomically;
    if writing fails the ``.part`` is removed. ``format`` is set to ``piezo-lab-recording/1``,
    ``sample_rate_hz`` [Hz] is added when missing; values are written as given (no NaN check).

    :param float_format: CSV only, see :class:`RecordingWriter` (binary containers are exact).
    :raises FileExistsError: ``path`` (or a leftover ``<path>.part``) exists and overwrite is False.
    """
    path = Path(path)
    rec = _as_recording(rec_or_result)
    kind = _container_of(path, write=True)
    names = _check_columns(rec.data)
    n = rec.n
    for k, v in rec.data.items():
        if len(v) != n:
            raise ValueError(f"column {k!r} has {len(v)} values, t has {n}")
    if kind == "csv":
        return _write_csv(rec, path, overwrite=overwrite, chunk_rows=chunk_rows, float_format=float_format)
    meta = _writer_meta(rec.meta, rec.sample_rate_hz)
    _refuse_existing(path, overwrite)
    path.parent.mkdir(parents=True, exist_ok=True)
    os.close(_claim_part(path, overwrite))
    part = _part_path(path)
    try:
        if kind == "npz":
            if "__meta__" in rec.data:
                raise ValueError("column name '__meta__' is reserved in .npz")
            with open(part, "wb") as f:
                np.savez(f, **rec.data, __meta__=np.array(json.dumps(meta)))
        elif kind == "hdf5":
            h5py = _need("h5py")
            with h5py.File(part, "w", track_order=True) as f:  # keeps column and metadata order
                for k in names:
                    if "/" in k:
                        raise ValueError(f"column name {k!r}: '/' is not allowed in HDF5")
                    f.create_dataset(k, data=rec.data[k])
                for k, v in meta.items():
                    f.attrs[k] = v
        elif kind == "parquet":
            pa = _need("pyarrow")
            import pyarrow.parquet as pq

            table = pa.table({k: rec.data[k] for k in names})
            table = table.replace_schema_metadata({"piezo_lab_meta": json.dumps(meta)})
            pq.write_table(table, part)
        else:
            import scipy.io

            for k in names:
                if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]{0,62}", k) or k == "meta_json":
                    raise ValueError(f"column name {k!r} is not a MATLAB variable name (or is reserved)")
            with open(part, "wb") as f:
                scipy.io.savemat(f, {**{k: rec.data[k] for k in names}, "meta_json": json.dumps(meta)},
                                 oned_as="column")
        fd = os.open(part, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        _finalise(path, overwrite)
    except BaseException:
        if part.exists():
            part.unlink()
        raise
    return path


def _write_csv(rec: Recording, path: Path, *, overwrite: bool, chunk_rows: int = 5000,
               float_format: str = "%.9g") -> Path:
    w = RecordingWriter(path, list(rec.data), rec.meta, sample_rate_hz=rec.sample_rate_hz, overwrite=overwrite,
                        chunk_rows=chunk_rows, float_format=float_format)
    try:
        n = rec.n
        step = max(1, int(chunk_rows))
        for s in range(0, n, step):
            w.append({k: v[s:s + step] for k, v in rec.data.items()})
        return w.close()
    except BaseException:
        w._abandon()
        if w.part.exists():
            w.part.unlink()
        raise


def write_recording_csv(result, path: str | Path, *, params=None, source: str = "piezo-lab twin",
                        overwrite: bool = False, notes: str = "") -> Path:
    """Write a recorded :class:`~piezo_env.simulator.Result` as CSV ``t, u0, y0, u1, y1, ve0, ve1, r``.

    u: DAQ outputs [V]; y: laser readings [µm]; ve: V_e readings [V]; r: reference [µm]
    (for an open-loop run the command is in u and r is 0). Metadata: format, sample_rate_hz,
    source, amplifier_gain, c_e_uF, axes, reference, seed (+ params_digest, notes). Written through
    ``<path>.part`` and renamed atomically; an existing ``path`` is kept unless overwrite=True.
    """
    rec = Recording.from_result(result, params=params, source=source, notes=notes)
    return _write_csv(rec, Path(path), overwrite=overwrite)
