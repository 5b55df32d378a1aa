"""Re-identification of the linear dynamics (the 2×2 G of eq. 5.14) on a recording's training part.

When the twin's G differs from the stage's (other gains, poles or cross-coupling), the
calibrated nominal (gains and Everett coefficients only) leaves a residual that a nonlinear
candidate would otherwise absorb. :func:`reidentify_g` fits G again, through the lab's own
identification (:func:`piezo_env.identify.linear.identify_path`: N4SID, then the output-error
fit of the printed structure ``k z⁻¹(1 + n z⁻¹)/((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²))``), from
the calibrated model's effective voltage ũ_p to the laser reading:

* ũ_p per actuator [DAQ-referred V] is the calibrated model's force-generating voltage, the
  charge circuit closed with the *measured* displacement (eqs. 4.9-4.11):
  ``ũ_p = ((1 − kk) w − kk T_em2 y / (2 c_p2)) / 10`` with ``w = v_amp − 10 h`` the calibrated
  front end and loss;
* the subspace step runs on one contiguous training window of at most ``N4SID_SAMPLES``
  samples (N4SID costs ~1 s per 3000 samples here); the structured parameters of every
  re-identified path of an output are then refined together (multi-input output error,
  ``scipy.optimize.least_squares``) on *all* training rows, the model simulated over the whole
  recording (so the held-out rows are never used);
* only the paths from driven actuators are re-identified (a one-axis recording: G00, and G01
  when y1 is recorded).

Units: ũ_p [DAQ-referred V], y [µm], frequencies [Hz].
"""

from __future__ import annotations

import math

import numpy as np

from ..identify.linear import identify_path, structured_response
from ..layout import INV_REF_GAIN
from ..plant.mechanics import PATHS

__all__ = ["effective_inputs", "reidentify_g", "w_scale", "path_theta", "theta_to_row", "N4SID_SAMPLES", "g_overrides"]

#: longest contiguous training window given to the subspace step [samples]
N4SID_SAMPLES = 3000
#: rows of the MISO output-error refinement (every k-th training row, whole recording simulated)
OE_ROWS = 30000


def path_theta(row) -> np.ndarray:
    """(k, n, p, a1, a2) of one row (b1, b2, b3, a1, a2, a3) of ``PlantConstants.C``."""
    b1, b2, _b3, A1, A2, A3 = (float(v) for v in row)
    # A = (1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²): p is the real root of the cubic's factorisation
    roots = np.roots([1.0, A1, A2, A3])
    real = roots[np.abs(roots.imag) < 1e-9].real
    if real.size == 3 or real.size == 0:
        r = roots[np.argmin(np.abs(roots.imag))].real
    else:
        r = float(real[0])
    p = -r
    a1 = A1 - p
    a2 = A2 - p * a1
    k = b1
    n = b2 / b1 if b1 != 0 else 0.0
    return np.array([k, n, p, a1, a2])


def theta_to_row(th) -> np.ndarray:
    k, n, p, a1, a2 = (float(v) for v in th)
    A = np.convolve([1.0, p], [1.0, a1, a2])
    return np.array([k, k * n, 0.0, A[1], A[2], A[3]])


def _stable(th) -> bool:
    _k, _n, p, a1, a2 = th
    return abs(p) < 0.999 and bool(np.all(np.abs(np.roots([1.0, a1, a2])) < 0.999))


def effective_inputs(model, fit) -> dict:
    """ũ_p per driven actuator [DAQ-referred V] of a calibrated fit (module doc)."""
    from ..hysteresis.preisach import relax_coefficient
    from ..plant.amplifier import lag_coefficient
    from .sim import front_end, preisach_basis

    spec = fit.spec
    lsb = 2.0 * model.daq_range / 2 ** spec.bits if spec.bits < 24 else 0.0
    v, x = front_end(model.u, lsb, model.daq_range, int(spec.delay), model.pc.gain,
                     lag_coefficient(spec.bw_hz, model.ts), spec.slew_v_per_ms * 1e3 * model.ts, model.v_min,
                     spec.v_max, relax_coefficient(spec.relax_tau_ms * 1e-3, model.ts))
    _Xy, _Xve, tags = model.design(spec)
    th = fit.theta[: tags.size]
    pc = model.pc
    out = {}
    for ax in model.active:
        t = th[tags == ax]
        w = t[0] * v[:, ax] + preisach_basis(x[:, ax], model.u_lo, model.u_hi) @ t[1:]
        y_own = model.ys[ax] if ax < len(model.ys) else np.zeros(model.n)
        out[ax] = ((1.0 - pc.kk) * w - pc.kk * pc.tem2 * 0.5 * y_own / pc.cp2) * INV_REF_GAIN
    return out


def w_scale(model, fit) -> dict:
    """Per driven actuator, the least-squares factor c of the calibrated w = v_amp − 10 h against the
    twin's nominal w (coefficient 1 on v_amp, its own Everett coefficients) on the training rows:
    G and this factor are identified as a product only."""
    from ..hysteresis.preisach import relax_coefficient
    from ..plant.amplifier import lag_coefficient
    from .sim import front_end, preisach_basis

    spec = fit.spec
    lsb = 2.0 * model.daq_range / 2 ** spec.bits if spec.bits < 24 else 0.0
    v, x = front_end(model.u, lsb, model.daq_range, int(spec.delay), model.pc.gain,
                     lag_coefficient(spec.bw_hz, model.ts), spec.slew_v_per_ms * 1e3 * model.ts, model.v_min,
                     spec.v_max, relax_coefficient(spec.relax_tau_ms * 1e-3, model.ts))
    _Xy, _Xve, tags = model.design(spec)
    th = fit.theta[: tags.size]
    th_nom = model.theta_nominal(tags)
    out = {}
    for ax in model.active:
        W = np.column_stack([v[:, ax], preisach_basis(x[:, ax], model.u_lo, model.u_hi)])[model.tr]
        w_fit, w_nom = W @ th[tags == ax], W @ th_nom[tags == ax]
        out[ax] = float(w_fit @ w_nom / max(w_nom @ w_nom, 1e-300))
    return out


def _window(mask: np.ndarray, length: int, score: np.ndarray) -> slice:
    """The contiguous run of ``mask`` rows (at most ``length``) with the largest ``score`` sum."""
    idx = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    best, best_s = None, -1.0
    cs = np.r_[0.0, np.cumsum(score)]
    for a, b in zip(idx[::2], idx[1::2]):
        if b - a <= length:
            cands = [(a, b)]
        else:
            cands = [(s, s + length) for s in range(a, b - length + 1, max(length // 4, 1))]
        for s, e in cands:
            v = cs[e] - cs[s]
            if v > best_s:
                best, best_s = slice(int(s), int(e)), v
    return best


def reidentify_g(model, fit):
    """Re-identified ``PlantConstants.C`` [4, 6] and a summary, from a calibrated fit.

    :returns: (C, info) with info ``{"paths": {name: {gain, zero, pole, a1, a2, dc_gain_um_per_v,
        f_n_hz, zeta}}, "n_params": k, "fit_pct": {output: %}}``; (None, reason) when the data do
        not allow it (too short a training window, an unstable result).
    """
    from scipy.optimize import least_squares

    ups = effective_inputs(model, fit)
    mask = np.zeros(model.n, dtype=bool)
    mask[model.tr] = True
    C = model.pc.C.copy()
    info = {"paths": {}, "n_params": 0, "fit_pct": {}}
    nch = len(model.ys)
    rows = np.flatnonzero(mask)
    step = max(1, rows.size // OE_ROWS)
    rows = rows[::step]
    for c in range(nch):
        # paths into output c from the driven actuators: row index of C for (input ax → output c)
        prs = [(ax, PATHS.index(f"g{ax}{c}")) for ax in model.active]
        y = model.ys[c]
        if getattr(fit, "_E", None) is not None and fit._E[c].shape[1]:
            # the fit's additive terms (creep, drift, cyclic error, mode, coupling) are not G's
            y = y - fit._E[c] @ fit.theta[fit._p + nch:]
        nominal_parts = {ax: structured_response(path_theta(C[r]), ups[ax]) for ax, r in prs}
        pred_lin = sum(nominal_parts.values())
        off = float(np.mean((y - pred_lin)[mask]))
        ths = []
        for ax, r in prs:
            # N4SID + structured OE (identify_path) on the best window, the other paths' nominal
            # contribution removed
            other = sum(v for a2, v in nominal_parts.items() if a2 != ax) if len(prs) > 1 else 0.0
            target = y - off - other
            hp = np.abs(np.diff(np.r_[ups[ax][0], ups[ax]]))
            win = _window(mask, N4SID_SAMPLES, hp)
            th0 = path_theta(C[r])
            if win is None or win.stop - win.start < 400:
                ths.append(th0)
                continue
            try:
                pm = identify_path(ups[ax][win], target[win], name=PATHS[r])
                s = pm.structured
                th = np.array([s["gain"], s["zero"], s["pole"], s["a1"], s["a2"]])
                ths.append(th if _stable(th) and np.all(np.isfinite(th)) else th0)
            except (ValueError, np.linalg.LinAlgError, FloatingPointError):
                ths.append(th0)
        # multi-input output error over all training rows (offset included)
        x0 = np.r_[np.concatenate(ths), off]

        def resid(x, prs=prs, y=y):
            yh = np.full(model.n, x[-1])
            for j, (ax, _r) in enumerate(prs):
                th = x[5 * j: 5 * j + 5]
                yh = yh + structured_response(th, ups[ax])
            e = (y - yh)[rows]
            return e if np.all(np.isfinite(e)) else np.full(rows.size, 1e3)

        try:
            sol = least_squares(resid, x0, method="trf", x_scale="jac", max_nfev=60)
            x = sol.x
        except (ValueError, np.linalg.LinAlgError):
            x = x0
        r0 = float(np.sum(resid(x0) ** 2))
        if not (all(_stable(x[5 * j: 5 * j + 5]) for j in range(len(prs))) and float(np.sum(resid(x) ** 2)) <= r0):
            x = x0
        for j, (ax, r) in enumerate(prs):
            th = x[5 * j: 5 * j + 5]
            C[r] = theta_to_row(th)
            info["paths"][PATHS[r]] = _describe(th, model.fs)
            info["n_params"] += 5
        den = float(np.linalg.norm(y[mask] - y[mask].mean()))
        info["fit_pct"][f"y{c}"] = 100.0 * (1 - math.sqrt(float(np.sum(resid(x) ** 2)) * step) / max(den, 1e-300))
    return C, info


def _describe(th, fs) -> dict:
    k, n, p, a1, a2 = (float(v) for v in th)
    dc = k * (1 + n) / ((1 + p) * (1 + a1 + a2))
    r = np.roots([1.0, a1, a2])
    z = r[0]
    d = {"gain": k, "zero": n, "pole": p, "a1": a1, "a2": a2, "dc_gain_um_per_v": dc}
    if abs(z.imag) > 1e-9:
        s = np.log(complex(z)) * fs
        wn = abs(s)
        d["f_n_hz"] = float(wn / (2 * math.pi))
        d["zeta"] = float(-s.real / wn)
    return d


def g_overrides(info: dict, base_params) -> dict:
    """``mechanics.*`` overrides of :class:`~piezo_env.params.TwinParams` for the re-identified paths
    (the twin's G10 is ``g10_ratio``·G01: a re-identified G10 is exported as that ratio of DC gains)."""
    out = {}
    for name in ("g00", "g01", "g11"):
        if name in info["paths"]:
            d = info["paths"][name]
            for key in ("gain", "zero", "pole", "a1", "a2"):
                out[f"mechanics.{name}_{key}"] = float(d[key])
    if "g10" in info["paths"]:
        g01 = info["paths"].get("g01", {}).get("dc_gain_um_per_v")
        if g01 is None:
            p = base_params
            g01 = p["mechanics.g01_gain"] * (1 + p["mechanics.g01_zero"]) / (
                (1 + p["mechanics.g01_pole"]) * (1 + p["mechanics.g01_a1"] + p["mechanics.g01_a2"]))
        out["mechanics.g10_ratio"] = float(info["paths"]["g10"]["dc_gain_um_per_v"] / g01)
    return out
