"""Writing runs in the recording format (``shared/specs/recording-format.md``, CSV form).

The reader, the other containers and chunked crash-safe writing belong to the
recordings issue; this module writes a finished run atomically (temporary file, then
rename) and never overwrites an existing file unless asked.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np

COLUMNS = ("t", "u0", "y0", "u1", "y1", "ve0", "ve1", "r")


def write_recording_csv(result, path: str | Path, *, params=None, source: str = "piezo-lab twin",
                        overwrite: bool = False, notes: str = "") -> Path:
    """Write a recorded :class:`~piezo_env.simulator.Result` as ``t, u0, y0, u1, y1, ve0, ve1, r``.

    u: DAQ outputs [V]; y: laser readings [µm]; ve: V_e readings [V]; r: reference [µm]
    (for an open-loop run the command is in u and r is 0).
    """
    path = Path(path)
    if result.signals is None:
        raise ValueError("the run was not recorded (record=False); nothing to write")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass overwrite=True (CLI: --overwrite) to replace it")
    s = result.signals
    fs = result.reference.sample_rate_hz
    data = np.column_stack([result.t, s["u0"], s["y0_meas"], s["u1"], s["y1_meas"], s["v_e0"], s["v_e1"], s["r"]])
    header = ["format: piezo-lab-recording/1", f"sample_rate_hz: {fs:g}", f"source: {source}",
              f"amplifier_gain: {params['amplifier.gain'] if params else 10:g}",
              f"c_e_uF: {params['charge.c_e_uF'] if params else 84:g}", "axes: 2",
              f"reference: {result.reference.name}", f"seed: {result.seed}"]
    if params is not None:
        header.append(f"params_digest: {params.digest()}")
    if notes:
        header.append(f"notes: {notes}")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".part")
    try:
        with os.fdopen(fd, "w") as f:
            for h in header:
                f.write(f"# {h}\n")
            f.write(",".join(COLUMNS) + "\n")
            np.savetxt(f, data, delimiter=",", fmt="%.9g")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
