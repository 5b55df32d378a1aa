"""The rules for the files a command reads and writes (light at import).

Reading (:func:`read_json_object`, :func:`read_text`): a missing file, a directory, bytes that
are not UTF-8, invalid or too deeply nested JSON, and JSON whose top level is not an object each
give one :class:`InputError` that names the file once.

Writing: one rule for every output option of every command:

* an existing file is refused unless ``--overwrite`` is given;
* an output is never one of the command's inputs (compared by inode when both exist, else by
  resolved path), whatever ``--overwrite`` says;
* two outputs of one command are never the same file;
* a directory is not a file, and a file is not a directory;
* the parent folder of a new file is created when the file is written (not by the check).

The commands check all their outputs with :func:`check_outputs` *before* they compute
anything, so a refused output never costs a run and never leaves a half-written file.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable

from .errors import PiezoLabError

__all__ = ["InputError", "OutputError", "check_output", "check_outputs", "read_json_object", "read_text", "same_file",
           "write_json_atomic"]


#: the largest text/JSON input file read whole [bytes]: parameter files, gains and gain tables are
#: a few kB; anything this large is not one of them (and would be held in memory twice)
MAX_TEXT_BYTES = 64 * 2**20


class InputError(PiezoLabError, ValueError):
    """An input file that cannot be read as what it should be; the message names the file."""


def read_text(path, what: str = "file") -> str:
    """The UTF-8 text of ``path`` (a BOM is dropped), or :class:`InputError` naming it."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"{what} {p}: not found (No such file)")
    if p.is_dir():
        raise InputError(f"{what} {p}: is a directory, not a file")
    try:
        size = p.stat().st_size
        if size > MAX_TEXT_BYTES:
            raise InputError(f"{what} {p}: {size} bytes, more than the {MAX_TEXT_BYTES} a text input of the lab may "
                             "have (parameter files, gains and gain tables are a few kB)")
        blob = p.read_bytes()
    except OSError as e:
        raise InputError(f"{what} {p}: {e.strerror or e}") from None
    try:
        return blob.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"{what} {p}: not UTF-8 text (byte {e.start}: {e.reason})") from None


def parse_json_object(text: str, where: str):
    """Parse JSON text whose top level must be an object (dict); errors name ``where``."""
    import json

    try:
        d = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: not valid JSON ({e})") from None
    except RecursionError:
        raise InputError(f"{where}: JSON nested too deeply (deeper than Python's recursion limit)") from None
    if not isinstance(d, dict):
        raise InputError(f"{where}: the top level is JSON {_json_type(d)}, expected an object {{...}}")
    return d


def read_json_object(path, what: str = "file"):
    """A JSON file whose top level is an object, read by the input rule above."""
    return parse_json_object(read_text(path, what), f"{what} {path}")


def _json_type(v) -> str:
    return {dict: "object", list: "array", str: "string", bool: "true/false", type(None): "null",
            int: "number", float: "number"}.get(type(v), type(v).__name__)


class OutputError(PiezoLabError, FileExistsError):
    """An output path that the rule refuses; the message names the option and the path."""


def same_file(a, b) -> bool:
    """True if paths ``a`` and ``b`` name one file (same inode, or the same resolved path)."""
    pa, pb = Path(a), Path(b)
    try:
        if pa.exists() and pb.exists():
            return os.path.samefile(pa, pb)
    except OSError:
        pass
    return pa.resolve() == pb.resolve()


def check_output(path, option: str, *, overwrite: bool = False, inputs: Iterable = (), directory: bool = False) -> Path:
    """Check one output path of a command (see the module docstring); returns it as a Path.

    :param option: the option's name for the message, e.g. ``"--json"``.
    :param inputs: the files the command reads (None entries are skipped).
    :param directory: the option names a folder (plots, reports): it may exist, but not as a file.
    """
    p = Path(path)
    if str(path) == "":
        raise OutputError(f"{option}: empty path")
    for inp in inputs:
        if inp is not None and str(inp) != "" and same_file(p, inp):
            raise OutputError(f"{option} {p}: is an input of this command ({inp}); write the output elsewhere")
    if directory:
        if p.exists() and not p.is_dir():
            raise OutputError(f"{option} {p}: exists and is not a directory")
        return p
    if p.is_dir():
        raise OutputError(f"{option} {p}: is a directory; give a file name")
    if (p.exists() or p.is_symlink()) and not overwrite:
        raise OutputError(f"{option} {p} exists; pass --overwrite to replace it")
    for parent in p.parents:                  # the first existing ancestor must be a folder
        if parent.exists():
            if not parent.is_dir():
                raise OutputError(f"{option} {p}: {parent} is not a directory")
            break
    return p


def check_outputs(outputs: Iterable, *, overwrite: bool = False, inputs: Iterable = ()) -> None:
    """Check several outputs ``[(option, path), ...]`` or ``[(option, path, is_directory), ...]``
    (None paths are skipped): each as :func:`check_output`, and no two the same file."""
    inputs = [i for i in inputs if i is not None]
    seen: list[tuple[str, str]] = []
    for entry in outputs:
        option, path = entry[0], entry[1]
        directory = bool(entry[2]) if len(entry) > 2 else False
        if path is None:
            continue
        for o2, p2 in seen:
            if same_file(path, p2):
                raise OutputError(f"{option} {path}: is also the file of {o2}; give each output its own file")
        check_output(path, option, overwrite=overwrite, inputs=inputs, directory=directory)
        seen.append((option, str(path)))


def write_json_atomic(path, obj) -> Path:
    """Write ``obj`` as UTF-8 JSON to ``path`` atomically: a temporary file beside it, then a rename,
    so ``path`` is either its old content or the whole new one (check it with :func:`check_outputs`
    first). NaN is refused (JSON has none)."""
    import json

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + f".{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2, ensure_ascii=False, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p
