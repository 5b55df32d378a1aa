"""Identification first: the twin of a stage from its own identification recordings.

``diagnose REC --identify-from DIR_OR_FILES`` identifies the twin with the lab's public API
(:mod:`piezo_env.identify`) and then diagnoses ``REC`` against it. :func:`identify_twin`:

1. **G** from the one-axis chirps (``identify.linear.identify_plant``: N4SID + structured
   output error, eqs. 5.14-5.22). The alignment of V_e to the command is not assumed: both
   conventions (V_e in the row after the command, ``lag = 1``, or in the same row,
   ``lag = 0``) are identified and the one with the better mean fit is kept.
2. **T_em** from the ramp (``identify.estimate_t_em``, eq. 4.12) and the **Preisach loss**
   from the zigzag (``identify.fit_preisach``), each kept only when the identification
   succeeds (a refusal, e.g. eq. 4.12 without a real root, keeps the default and is reported).
3. **Front end and G on all recordings together**: the identification recordings are joined
   (0.2 s rests between them) and fitted with the diagnosis's calibrated model; the extra
   delay (0-3 samples) with the lowest training misfit is kept, and G is refined on them by
   :func:`piezo_env.diagnosis.plant.reidentify_g` (kept when it lowers the misfit).

Recordings are recognised by their names (``ramp``, ``zigzag``, ``chirp``) or, for a chirp,
by the driven axis; a single broadband recording (any other name) is used for step 3 only.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DiagnosisError

__all__ = ["identify_twin", "load_identification"]


def load_identification(spec, **read_kw) -> dict:
    """``{name: Recording}`` from a directory (every recording file in it) or a list of files."""
    from ..recording import RecordingError, read_recording

    items = spec if isinstance(spec, (list, tuple)) else [spec]
    files = []
    for it in items:
        p = Path(it)
        if p.is_dir():
            files += sorted(q for q in p.iterdir() if q.suffix.lower() in (".csv", ".parquet", ".h5", ".hdf5",
                                                                          ".npz", ".mat"))
        elif p.exists():
            files.append(p)
        else:
            raise DiagnosisError(f"identification recording {it}: no such file or directory")
    if not files:
        raise DiagnosisError(f"no identification recordings in {spec}")
    out = {}
    for f in files:
        try:
            out[f.stem] = read_recording(f, **read_kw)
        except RecordingError as e:
            raise DiagnosisError(f"identification recording {f}: {e}") from None
    return out


def _driven(rec, ax):
    try:
        return bool(np.any(np.asarray(rec[f"u{ax}"]) != 0))
    except (KeyError, TypeError):
        return False


def _classify(recs: dict):
    ramp = zig = None
    chirps, other = {}, []
    for name, r in recs.items():
        low = name.lower()
        if "ramp" in low:
            ramp = r
        elif "zigzag" in low or "zig" in low:
            zig = r
        elif "chirp" in low and _driven(r, 0) != _driven(r, 1):
            chirps[0 if _driven(r, 0) else 1] = r
        else:
            other.append(r)
    return ramp, zig, chirps, other


def _arrays(rec, recording_arrays):
    """recording_arrays, also for a recording that drives actuator 1 only (u0 = 0)."""
    if _driven(rec, 0):
        return recording_arrays(rec)
    d = {k: np.asarray(rec[k], dtype=float) for k in ("u0", "y0", "u1", "y1", "ve0") if k in rec.columns}
    swap = dict(d)
    swap["u0"] = d["u1"] + 0.0
    u, ys, ve, t, fs = recording_arrays(type("R", (), {"sample_rate_hz": getattr(rec, "sample_rate_hz", None),
                                                          "__contains__": lambda s, k: k in swap,
                                                          "__getitem__": lambda s, k: swap[k]})())
    u[:, 0] = 0.0
    u[:, 1] = d["u1"]
    return u, ys, ve, t, fs


def identify_twin(recs: dict, params=None):
    """(TwinParams, summary) identified from ``{name: Recording}`` (module doc)."""
    from dataclasses import replace

    from ..identify import IdentificationError, estimate_t_em, fit_preisach, signal_of
    from ..params import ParameterError, TwinParams
    from .core import _join, recording_arrays
    from .model import RecordingModel
    from .plant import g_overrides, reidentify_g

    base = params if params is not None else TwinParams()
    ramp, zig, chirps, other = _classify(recs)
    summary = {"recordings": sorted(recs), "steps": {}}
    ov: dict = {}
    p = base
    c_e, c_p, n_par = p["charge.c_e_uF"], p["charge.c_p_uF"], p["charge.n_parallel"]
    lag = 1
    if chirps:
        from ..identify.linear import identify_plant

        best = None
        for L in (1, 0):
            try:
                lm = identify_plant(chirps, lag=L, t_em=p["charge.t_em"], c_e_uF=c_e, c_p_uF=c_p, n_parallel=n_par)
            except (IdentificationError, ValueError, np.linalg.LinAlgError) as e:
                summary["steps"][f"G lag {L}"] = f"refused: {e}"
                continue
            score = float(np.mean([m.structured_fit_est_pct for m in lm.paths.values()]))
            if best is None or score > best[0]:
                best = (score, L, lm)
        if best is not None:
            score, lag, lm = best
            g = {}
            for name in ("g00", "g01", "g11"):
                if name in lm.paths:
                    for key, v in lm.paths[name].structured.items():
                        g[f"mechanics.{name}_{key}"] = float(v)
            if "g10" in lm.paths and "g01" in lm.paths:
                g["mechanics.g10_ratio"] = float(lm.paths["g10"].dc_gain / lm.paths["g01"].dc_gain)
            try:
                TwinParams({**p.as_dict(), **ov, **g})
                ov.update(g)
                summary["steps"]["G"] = {"ve_lag_samples": lag, "structured_fit_pct": {k: m.structured_fit_est_pct
                                                                                      for k, m in lm.paths.items()}}
            except ParameterError as e:
                summary["steps"]["G"] = f"refused: {e}"
    if ramp is not None:
        try:
            r = estimate_t_em(signal_of(ramp, "u", 0), signal_of(ramp, "y", 0), signal_of(ramp, "v_e", 0), c_e, c_p,
                              p["charge.gamma_n_per_um"], n_par, gain=p["amplifier.gain"], lag=lag)
            TwinParams({**p.as_dict(), **ov, "charge.t_em": float(r.t_em)})
            ov["charge.t_em"] = float(r.t_em)
            summary["steps"]["T_em"] = float(r.t_em)
        except (IdentificationError, ParameterError, ValueError) as e:
            summary["steps"]["T_em"] = f"refused (default kept): {e}"
    if zig is not None:
        try:
            f = fit_preisach(signal_of(zig, "u", 0), signal_of(zig, "y", 0), signal_of(zig, "v_e", 0),
                             t_em=ov.get("charge.t_em", p["charge.t_em"]), c_e_uF=c_e, c_p_uF=c_p, n_parallel=n_par,
                             gain=p["amplifier.gain"], lag=lag, u_lo=p["hysteresis.u_lo"], u_hi=p["hysteresis.u_hi"])
            q = tuple(float(c) for c in f.coeffs)
            TwinParams({**p.as_dict(), **ov, "hysteresis.coeffs": q})
            ov["hysteresis.coeffs"] = q
            summary["steps"]["preisach"] = "identified"
        except (IdentificationError, ParameterError, ValueError) as e:
            summary["steps"]["preisach"] = f"refused (default kept): {e}"
    twin = TwinParams({**p.as_dict(), **ov})
    # step 3: front end (delay) and G on all the recordings joined
    joined = [r for r in (chirps.get(0), chirps.get(1), zig) if r is not None] + other
    if joined:
        arrs = [_arrays(r, recording_arrays) for r in joined]
        n_ch = max(len(a[1]) for a in arrs)
        arrs = [a for a in arrs if len(a[1]) == n_ch]
        u, ys, ve, t, fs = arrs[0]
        for a in arrs[1:]:
            u, ys, ve, t, _masks = _join(u, ys, ve, t, fs, a)
        m = RecordingModel(u, ys, ve, t, fs, twin, 0.8, split="interleaved")
        nom = m.nominal_spec()
        fits = [(m.fit(replace(nom, delay=nom.delay + d)), d) for d in range(4)]
        fbest, d = min(fits, key=lambda x: x[0].rss_train)
        summary["steps"]["extra_delay_samples"] = int(d)
        if d:
            twin = TwinParams({**twin.as_dict(), "timing.extra_delay_samples":
                               int(twin["timing.extra_delay_samples"]) + int(d)})
        try:
            f2, info = fbest, None
            for _pass in range(8):  # alternate G and the calibration (diagnosis.core.PLANT_PASSES)
                C, info_k = reidentify_g(m, f2)
                m.set_plant(C)
                f3 = m.fit(fbest.spec)
                if f3.rss_train >= f2.rss_train:
                    break
                done = f3.rss_train > 0.98 * f2.rss_train
                f2, info = f3, info_k
                if done:
                    break
            if info is not None and f2.rss_train < fbest.rss_train:
                g = g_overrides(info, twin)
                TwinParams({**twin.as_dict(), **g})
                twin = TwinParams({**twin.as_dict(), **g})
                summary["steps"]["G_refined"] = {"nrmse_before": fbest.nrmse_train, "nrmse_after": f2.nrmse_train}
        except (ValueError, np.linalg.LinAlgError, ParameterError) as e:
            summary["steps"]["G_refined"] = f"refused: {e}"
    return twin, summary
