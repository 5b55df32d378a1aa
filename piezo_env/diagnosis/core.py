"""Diagnosis driver: calibrate, locate, name (catalogue + greedy), verdict, JSON.

See ``docs/DIAGNOSIS.md`` for the method and the thresholds.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..plant.effects import CREEP_KEYS, CREEP_TAUS_S
from .model import LAMBDA_NM, DiagnosisError, Fit, RecordingModel, Spec

__all__ = ["diagnose", "EFFECTS", "FORMAT", "recording_arrays", "DiagnosisResult"]

FORMAT = "piezo-lab-diagnosis/1"
EFFECTS = ("creep", "rate_dependent_hysteresis", "delay", "amplifier_bandwidth", "slew_limit", "resonance",
           "thermal_drift", "charge_leakage", "cross_coupling", "saturation", "sensor_nonlinearity", "quantization")

#: a candidate is significant when ΔBIC (with the effective sample size) is below this ...
BIC_THRESHOLD = -10.0
#: ... and the held-out NRMSE falls by at least this fraction
MIN_TEST_GAIN = 0.03
#: the residual is "structured" when Ljung-Box rejects (Holm) and an AR(20) predicts at least this share of it
STRUCTURE_SHARE = 0.10
#: the candidates' nonlinear settings are searched on at most this many leading samples
#: (then every candidate is refitted and scored on the whole recording)
SEARCH_SAMPLES = 25000


class DiagnosisResult(dict):
    """The JSON dict (``format`` piezo-lab-diagnosis/1), plus ``.details`` for plots (not serialised)."""

    details: dict


def recording_arrays(rec):
    """(u[n,2], ys, ve0 or None, t, fs) from a :class:`piezo_env.recording.Recording` or dict."""
    def get(name):
        try:
            return np.asarray(rec[name], dtype=float) if name in rec else None
        except TypeError:
            return None

    for need in ("u0", "y0"):
        if get(need) is None:
            raise DiagnosisError(f"the recording has no column {need!r} (need t, u0, y0; u1, y1, ve0 optional)")
    u0, y0 = get("u0"), get("y0")
    n = u0.size
    if n < 500:
        raise DiagnosisError(f"the recording has {n} samples; the diagnosis needs at least 500")
    cols = {"u0": u0, "y0": y0}
    for nm in ("u1", "y1", "ve0", "t"):
        a = get(nm)
        if a is not None:
            cols[nm] = a
    for nm, a in cols.items():
        if a.shape != (n,):
            raise DiagnosisError(f"column {nm!r} has shape {a.shape}, expected ({n},)")
        bad = np.flatnonzero(~np.isfinite(a))
        if bad.size:
            raise DiagnosisError(f"column {nm!r}: row {bad[0] + 1} is {a[bad[0]]} (NaN/inf), {bad.size} bad values")
    if ("u1" in cols) != ("y1" in cols):
        raise DiagnosisError("a two-axis recording needs both u1 and y1 (got only one of them)")
    fs = float(getattr(rec, "sample_rate_hz", None) or 5000.0)
    t = cols.get("t", np.arange(n) / fs)
    u = np.zeros((n, 2))
    u[:, 0] = u0
    ys = [y0]
    if "u1" in cols:
        u[:, 1] = cols["u1"]
        ys.append(cols["y1"])
    if np.ptp(u0) == 0:
        raise DiagnosisError("u0 is constant: nothing excites the stage")
    ve = cols.get("ve0")
    if ve is not None and np.ptp(ve) == 0:
        ve = None
    return u, ys, ve, t, fs


# ---------------------------------------------------------------------------------- search
def _bic(n_eff, rss0, rss1, dk):
    return float(n_eff * math.log(max(rss1, 1e-300) / max(rss0, 1e-300)) + dk * math.log(n_eff))


def _scalar_search(model: RecordingModel, make, grid, refine: bool):
    """Best ``make(v)`` over the grid by training RSS, then bounded refinement in log space."""
    from scipy.optimize import minimize_scalar

    fits = []
    for v in grid:
        try:
            fits.append((model.fit(make(v)).rss_train, v))
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            continue
    if not fits:
        return None
    fits.sort()
    best_v = fits[0][1]
    if refine and len(grid) > 2:
        g = np.sort(np.asarray(grid, dtype=float))
        i = int(np.searchsorted(g, best_v))
        lo = g[max(i - 1, 0)]
        hi = g[min(i + 1, len(g) - 1)]
        if lo > 0 and hi > lo:
            res = minimize_scalar(lambda lv: model.fit(make(math.exp(lv))).rss_train,
                                  bounds=(math.log(lo), math.log(hi)), method="bounded",
                                  options={"maxiter": 10, "xatol": 0.02})
            if res.fun < fits[0][0]:
                best_v = math.exp(res.x)
    return make(best_v)


def _candidates(model: RecordingModel, base: Spec, nominal_fit: Fit, quick: bool):
    """{effect: (spec or None, parameters)} of each candidate fitted on top of ``base``."""
    nom = model.nominal_spec()
    out = {}
    ng = 7 if quick else 11
    # delay: integer extra samples
    best = None
    for d in range(1, 7):
        s = replace(base, delay=base.delay + d)
        f = model.fit(s)
        if best is None or f.rss_train < best[0]:
            best = (f.rss_train, s)
    out["delay"] = (best[1], lambda s: {"extra_delay_samples": int(s.delay - nom.delay)})
    # amplifier bandwidth
    grid = [base.bw_hz * x for x in np.geomspace(0.2, 5.0, ng) if abs(x - 1) > 1e-6]
    grid = [g for g in grid if g < 0.45 * model.fs * 4]
    s = _scalar_search(model, lambda v: replace(base, bw_hz=v), grid, True)
    out["amplifier_bandwidth"] = (s, lambda s: {"amplifier_bandwidth_hz": float(s.bw_hz)})
    # slew limit [V/ms piezo side]: below the fastest slope of the nominal amplifier output
    v, _x = _front_end_of(model, base)
    smax = float(np.max(np.abs(np.diff(v[:, 0])))) * model.fs * 1e-3
    if smax > 0:
        grid = list(smax * np.geomspace(0.1, 0.97, ng))
        s = _scalar_search(model, lambda v: replace(base, slew_v_per_ms=v), grid, True)
        out["slew_limit"] = (s, lambda s: {"slew_v_per_ms": float(s.slew_v_per_ms)})
    # saturation: upper clamp of the amplifier output [V]
    vpk = float(np.max(v[:, 0]))
    if vpk > 0:
        grid = list(vpk * (1 - np.geomspace(0.003, 0.3, ng)))
        s = _scalar_search(model, lambda v: replace(base, v_max=v), grid, True)
        out["saturation"] = (s, lambda s: {"v_max_v": float(s.v_max)})
    # rate-dependent hysteresis: relaxation time of the Preisach input [ms]
    grid = list(np.geomspace(0.05, 20.0, ng))
    s = _scalar_search(model, lambda v: replace(base, relax_tau_ms=v), grid, True)
    out["rate_dependent_hysteresis"] = (s, lambda s: {"relax_tau_ms": float(s.relax_tau_ms)})
    # quantization of the DAQ output
    best = None
    for b in range(8, min(base.bits, 15)):
        s = replace(base, bits=b)
        f = model.fit(s)
        if best is None or f.rss_train < best[0]:
            best = (f.rss_train, s)
    if best:
        out["quantization"] = (best[1], lambda s: {"daq_bits": int(s.bits)})
    # additive terms
    if not base.creep:
        out["creep"] = (replace(base, creep=True), None)
    if not base.drift:
        out["thermal_drift"] = (replace(base, drift=True), None)
    if base.sensor_period_um == 0:
        best = None
        for per in (LAMBDA_NM / 2e3, LAMBDA_NM / 4e3):
            s = replace(base, sensor_period_um=per)
            f = model.fit(s)
            if best is None or f.rss_train < best[0]:
                best = (f.rss_train, s)
        out["sensor_nonlinearity"] = (best[1], None)
    if base.resonance is None:
        fgrid = np.geomspace(20.0, 0.45 * model.fs, 18 if quick else 30)
        best = None
        for fr in fgrid:
            for z in (0.02, 0.1):
                s = replace(base, resonance=(float(fr), z))
                rss = model.fit(s).rss_train
                if best is None or rss < best[0]:
                    best = (rss, s)
        s = best[1]
        from scipy.optimize import minimize

        f0, z0 = s.resonance
        res = minimize(lambda p: model.fit(replace(base, resonance=(math.exp(p[0]), math.exp(p[1])))).rss_train,
                       [math.log(f0), math.log(z0)], method="Nelder-Mead",
                       options={"maxfev": 30 if quick else 50, "xatol": 0.005, "fatol": 1e-12})
        if res.fun < best[0]:
            s = replace(base, resonance=(float(math.exp(res.x[0])), float(math.exp(res.x[1]))))
        out["resonance"] = (s, None)
    if not base.cross and len(model.active) == 2 and len(model.ys) == 2:
        out["cross_coupling"] = (replace(base, cross=True), None)
    return out


def _front_end_of(model, spec):
    from ..hysteresis.preisach import relax_coefficient
    from ..plant.amplifier import lag_coefficient
    from .sim import front_end

    lsb = 2.0 * model.daq_range / 2 ** spec.bits
    return front_end(model.u, lsb, model.daq_range, int(spec.delay), model.pc.gain, lag_coefficient(spec.bw_hz, model.ts),
                     spec.slew_v_per_ms * 1e3 * model.ts, model.v_min, spec.v_max, relax_coefficient(spec.relax_tau_ms * 1e-3, model.ts))


def _effect_parameters(effect, fit: Fit, model: RecordingModel):
    s = fit.spec
    nom = model.nominal_spec()
    if effect == "delay":
        return {"extra_delay_samples": int(s.delay - nom.delay)}
    if effect == "amplifier_bandwidth":
        return {"amplifier_bandwidth_hz": float(s.bw_hz)}
    if effect == "slew_limit":
        return {"slew_v_per_ms": float(s.slew_v_per_ms)}
    if effect == "saturation":
        return {"v_max_v": float(s.v_max)}
    if effect == "rate_dependent_hysteresis":
        return {"relax_tau_ms": float(s.relax_tau_ms)}
    if effect == "quantization":
        return {"daq_bits": int(s.bits)}
    if effect == "creep":
        w = {k: float(v) for k, v in fit.extra_coef.items() if k.startswith("creep")}
        return {"creep_weights": w, "creep_per_decade": float(np.mean(list(w.values())))} if w else {}
    if effect == "thermal_drift":
        T = float(model.t[-1] - model.t[0])
        a = fit.extra_coef.get("drift_lin", 0.0)
        b = fit.extra_coef.get("drift_quad", 0.0)
        return {"drift_um_per_s": float(a / T), "drift_quad_um_per_s2": float(b / T ** 2)}
    if effect == "sensor_nonlinearity":
        c, d = fit.extra_coef.get("cyclic_cos_um", 0.0), fit.extra_coef.get("cyclic_sin_um", 0.0)
        return {"period_um": float(s.sensor_period_um), "amplitude_nm": float(1e3 * math.hypot(c, d)),
                "phase_rad": float(math.atan2(-d, c))}
    if effect == "resonance":
        ga, gb = fit.extra_coef.get("mode_a", 0.0), fit.extra_coef.get("mode_b", 0.0)
        return {"f_hz": float(s.resonance[0]), "zeta": float(s.resonance[1]), "gain": float(math.hypot(ga, gb)),
                "gain_a": float(ga), "gain_b": float(gb)}
    if effect == "cross_coupling":
        return {"g10_scale": float(1 + fit.extra_coef.get("g10_scale_minus_1", 0.0)),
                "g01_scale": float(1 + fit.extra_coef.get("g01_scale_minus_1", 0.0))}
    if effect == "charge_leakage":
        return {"leak_tau_s": float(fit.ve["leak_tau_s"])}
    return {}


def _n_eff(model: RecordingModel, fit: Fit) -> float:
    from .stats import integrated_time

    e = (model.ys[0] - model.predict(fit)[0])[model.tr]
    return model.n_train * len(model.ys) / integrated_time(e)


# ---------------------------------------------------------------------------------- main
def diagnose(rec, params=None, *, train_frac: float = 0.65, quick: bool = True, max_effects: int = 3,
             progress=None) -> DiagnosisResult:
    """Diagnose the model mismatch of an open-loop recording (``docs/DIAGNOSIS.md``).

    :param rec: a :class:`piezo_env.recording.Recording` (t, u0 [V], y0 [µm]; u1, y1, ve0
        optional) or a dict of those columns.
    :param params: the nominal twin (:class:`~piezo_env.params.TwinParams`), default the
        calibrated defaults.
    :param train_frac: fraction of the recording (from its start) used for fitting; the rest
        is held out.
    :param quick: coarser candidate grids (default: the setting the proof on concealed effects
        was measured with, and the one that diagnoses a 60 s two-axis recording in under a
        minute); ``False`` for the finer grids (``diagnose --fine``).
    :returns: :class:`DiagnosisResult`, the JSON dict of the issue.
    :raises DiagnosisError: missing columns, NaN, too short, constant input.
    """
    from ..params import TwinParams
    from .stats import localize

    t0 = time.perf_counter()
    if not (0.3 <= train_frac <= 0.9):
        raise DiagnosisError(f"train_frac = {train_frac!r}: must be within 0.3 … 0.9")
    params = params if params is not None else TwinParams()
    u, ys, ve, t, fs = recording_arrays(rec)
    model = RecordingModel(u, ys, ve, t, fs, params, train_frac)
    # --- uncalibrated twin, then calibration (LS over gain + Everett coefficients, then OE refinement)
    pred0 = model.predict_nominal()
    _, _, nr0_tr, nr0_te = model.scores(pred0)
    nom_spec = model.nominal_spec()
    search = model
    if model.n_train > SEARCH_SAMPLES:
        m = int(SEARCH_SAMPLES / 0.9)
        search = RecordingModel(u[:m], [y[:m] for y in ys], None if ve is None else ve[:m], t[:m], fs, params, 0.9)
    nominal = model.fit(nom_spec, want_ve=True)
    # --- locate
    e_nom = model.ys[0] - model.predict(nominal)[0]
    tests, loc = localize(e_nom, u[:, 0], ys[0], fs)
    # --- name
    current = nominal
    chosen = []
    findings = []
    considered = {}
    ve_base = nominal.ve
    round_cands = None
    for _round in range(max_effects):
        n_eff = _n_eff(model, current)
        cands = _candidates(search, current.spec, nominal, quick)
        if round_cands is not None:
            cands = {k: v for k, v in cands.items() if k in round_cands}
        scored = []
        for eff, (spec, _pfun) in cands.items():
            if spec is None or eff in chosen:
                continue
            f = model.fit(spec)
            dk = f.n_params - current.n_params
            dbic = _bic(n_eff, current.rss_train, f.rss_train, max(dk, 1))
            gain = 1 - f.nrmse_test / current.nrmse_test if current.nrmse_test > 0 else 0.0
            scored.append((dbic, eff, f, gain))
            if _round == 0:
                considered[eff] = {"delta_bic": dbic, "nrmse_test_after": f.nrmse_test, "test_gain": gain,
                                   "parameters": _effect_parameters(eff, f, model)}
        # charge leakage on the ve channel
        if ve_base is not None and "charge_leakage" not in chosen:
            fl = _leak_search(model, current, quick)
            if fl is not None:
                nv = model.n_train / _tau_ve(model, current)
                dbic = float(nv * math.log(fl.ve["rss_train"] / max(current.ve["rss_train"], 1e-300)) + math.log(nv))
                gain = 1 - fl.ve["nrmse_test"] / current.ve["nrmse_test"] if current.ve["nrmse_test"] > 0 else 0.0
                scored.append((dbic, "charge_leakage", fl, gain))
                if _round == 0:
                    considered["charge_leakage"] = {"delta_bic": dbic, "nrmse_test_after": fl.ve["nrmse_test"],
                                                    "test_gain": gain,
                                                    "parameters": _effect_parameters("charge_leakage", fl, model)}
        sig = [s for s in scored if s[0] < BIC_THRESHOLD and s[3] >= MIN_TEST_GAIN]
        if not sig:
            break
        sig.sort(key=lambda s: s[0])
        dbic, eff, f, gain = sig[0]
        if eff == "charge_leakage":
            before, after = current.ve["nrmse_test"], f.ve["nrmse_test"]
            ev = (f"ve channel: held-out NRMSE {before:.4g} → {after:.4g}; a high-pass of the predicted V_e "
                  f"(leak of c_e, τ = {f.ve['leak_tau_s']:.3g} s)")
            new_current = replace(current, spec=replace(current.spec, leak_tau_s=f.ve["leak_tau_s"]), ve=f.ve)
        else:
            before, after = current.nrmse_test, f.nrmse_test
            ev = _evidence(eff, tests, loc)
            new_current = model.fit(f.spec, want_ve=True) if model.ve is not None else f
            if model.ve is not None and current.spec.leak_tau_s > 0:
                new_current = model.fit(replace(f.spec, leak_tau_s=current.spec.leak_tau_s), want_ve=True)
        findings.append({"effect": eff, "parameters": _effect_parameters(eff, f, model),
                         "nrmse_test_before": float(before), "nrmse_test_after": float(after),
                         "delta_bic": float(dbic), "evidence": ev})
        chosen.append(eff)
        current = new_current
        ve_base = current.ve
        round_cands = {s[1] for s in sig}
        if len(round_cands) <= 1:
            break
    # output-error refinement of the amplifier gain on the final model (after the catalogue, so
    # that it cannot absorb a candidate's physics); kept only when ΔBIC < threshold
    g = _refine_gain(search, current.spec)
    if g != 1.0:
        g0 = model.pc.gain
        model.pc.gain = g0 * g
        f = model.fit(current.spec, want_ve=True)
        if (_bic(_n_eff(model, current), current.rss_train, f.rss_train, 1) < BIC_THRESHOLD
                and f.nrmse_test <= current.nrmse_test):
            current = f
            search.pc.gain = model.pc.gain
        else:
            model.pc.gain = g0
            g = 1.0
    structured = (tests["ljung_box"]["p_adj"] < 0.01 and _ar_share(e_nom) >= STRUCTURE_SHARE)
    if chosen:
        verdict = chosen
    elif structured:
        verdict = ["unexplained"]
    else:
        verdict = ["none"]
    result = DiagnosisResult({
        "format": FORMAT,
        "nominal": {"nrmse_train": nominal.nrmse_train, "nrmse_test": nominal.nrmse_test,
                    "uncalibrated_nrmse_train": nr0_tr, "uncalibrated_nrmse_test": nr0_te},
        "localization": [{k: v for k, v in d.items()} for d in loc],
        "findings": findings,
        "verdict": verdict,
        "final": {"nrmse_train": current.nrmse_train, "nrmse_test": current.nrmse_test},
        "tests": {k: v for k, v in tests.items() if not k.startswith("_")},
        "candidates": considered,
        "effects": effects_section(findings, model),
        "calibration": {"amplifier_gain_factor": float(g), "train_samples": model.n_train,
                        "search_samples": search.n},
        "recording": {"n": model.n, "sample_rate_hz": fs, "axes": len(ys), "charge_channel": ve is not None,
                      "train_samples": model.n_train, "static_plant": model.static_plant},
        "elapsed_s": time.perf_counter() - t0,
    })
    if ve is not None and nominal.ve is not None:
        result["nominal"]["ve_nrmse_test"] = nominal.ve["nrmse_test"]
    result.details = {"model": model, "nominal": nominal, "final": current, "uncalibrated": pred0, "tests": tests}
    return result


def _refine_gain(model: RecordingModel, spec: Spec) -> float:
    """Output-error refinement of the amplifier gain (the one nominal parameter that enters
    nonlinearly, through the hysteresis input): ``scipy.optimize.least_squares`` over the
    factor (bounded 0.9 … 1.1) on the variable-projection residual (the linear θ refitted
    at each evaluation). Returns the factor (1 = no change); ``model.pc.gain`` is restored."""
    from scipy.optimize import least_squares

    g0 = model.pc.gain
    f0 = model.fit(spec)

    def resid(p):
        model.pc.gain = g0 * float(p[0])
        try:
            f = model.fit(spec)
            pr = model.predict(f)
        finally:
            model.pc.gain = g0
        e = [(model.ys[c] - pr[c])[model.tr] / model.wstd[c] for c in range(len(model.ys))]
        return np.concatenate(e)[::3]

    try:
        sol = least_squares(resid, [1.0], bounds=([0.9], [1.1]), diff_step=[1e-3], max_nfev=10)
        g = float(sol.x[0])
    except ValueError:
        return 1.0
    model.pc.gain = g0 * g
    better = model.fit(spec).rss_train < f0.rss_train
    model.pc.gain = g0
    return g if better else 1.0


def _leak_search(model, current: Fit, quick):
    from scipy.optimize import minimize_scalar

    Xy, Xve, _tags = model.design(current.spec)
    vm = Xve @ current.theta[: Xve.shape[1]]
    T = float(model.t[-1] - model.t[0])
    grid = np.geomspace(0.02 * T, 200 * T, 8 if quick else 14)
    best = min(((model.fit_ve(vm, tau)["rss_train"], tau) for tau in grid))
    g = np.sort(grid)
    i = int(np.searchsorted(g, best[1]))
    lo, hi = g[max(i - 1, 0)], g[min(i + 1, len(g) - 1)]
    tau = best[1]
    if hi > lo:
        r = minimize_scalar(lambda lt: model.fit_ve(vm, math.exp(lt))["rss_train"], bounds=(math.log(lo), math.log(hi)),
                            method="bounded", options={"maxiter": 12})
        if r.fun < best[0]:
            tau = math.exp(r.x)
    v = model.fit_ve(vm, tau)
    return replace(current, ve=v)


def _tau_ve(model, fit):
    from .stats import integrated_time

    return integrated_time((model.ve - fit.ve["pred"])[model.tr])


def _ar_share(e, p=20):
    """Fraction of the residual variance an AR(p) predicts (0 for white noise)."""
    e = np.asarray(e, dtype=float) - np.mean(e)
    X = np.column_stack([e[p - i - 1: e.size - i - 1] for i in range(p)])
    a = np.linalg.lstsq(X, e[p:], rcond=None)[0]
    return float(1 - np.var(e[p:] - X @ a) / max(np.var(e[p:]), 1e-300))


def _evidence(eff, tests, loc):
    top = "; ".join(f"{d['kind']} '{d['where']}' holds {100 * d['residual_share']:.0f} %" for d in loc[:3])
    lb = tests["ljung_box"]
    return (f"nominal residual: Ljung-Box Q = {lb['Q']:.4g} (p_adj = {lb['p_adj']:.2g}), input-residual "
            f"xcorr max {tests['xcorr']['max_abs_r']:.3g} (95 % bound {tests['xcorr']['bound_95']:.2g}), ARX input "
            f"share {100 * tests['arx']['input_share']:.0f} %" + (f"; {top}" if top else ""))


def effects_section(findings, model) -> dict:
    """The chosen terms as ``effects.*`` overrides of :class:`~piezo_env.params.TwinParams`."""
    out = {}
    for f in findings:
        p = f["parameters"]
        e = f["effect"]
        if e == "delay":
            out["effects.delay_samples"] = p["extra_delay_samples"]
        elif e == "amplifier_bandwidth":
            out["effects.amplifier_bandwidth_hz"] = p["amplifier_bandwidth_hz"]
        elif e == "slew_limit":
            out["effects.slew_v_per_ms"] = p["slew_v_per_ms"]
        elif e == "saturation":
            out["effects.v_max_v"] = p["v_max_v"]
        elif e == "rate_dependent_hysteresis":
            out["effects.relax_tau_ms"] = p["relax_tau_ms"]
        elif e == "quantization":
            out["effects.daq_bits"] = p["daq_bits"]
        elif e == "creep":
            w = p.get("creep_weights", {})
            for key, tau in zip(CREEP_KEYS, CREEP_TAUS_S):
                out[key] = float(w.get(f"creep_w_{tau:g}s", 0.0))
        elif e == "thermal_drift":
            out["effects.drift_nm_per_s"] = 1e3 * p["drift_um_per_s"]
            out["effects.drift_nm_per_s2"] = 1e3 * p.get("drift_quad_um_per_s2", 0.0)
        elif e == "sensor_nonlinearity":
            out["effects.cyclic_error_nm"] = p["amplitude_nm"]
            out["effects.cyclic_period_um"] = p["period_um"]
            out["effects.cyclic_phase_rad"] = p.get("phase_rad", 0.0)
        elif e == "resonance":
            out["effects.resonance_hz"] = p["f_hz"]
            out["effects.resonance_zeta"] = p["zeta"]
            out["effects.resonance_gain"] = p.get("gain_a", p["gain"])
            out["effects.resonance_gain_delayed"] = p.get("gain_b", 0.0)
        elif e == "cross_coupling":
            out["effects.g10_scale"] = p["g10_scale"]
            out["effects.g01_scale"] = p.get("g01_scale", 1.0)
        elif e == "charge_leakage":
            out["effects.leak_tau_s"] = p["leak_tau_s"]
    return out
