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
from .plant import g_overrides

__all__ = ["diagnose", "EFFECTS", "VERDICTS", "FORMAT", "recording_arrays", "DiagnosisResult", "coverage"]

FORMAT = "piezo-lab-diagnosis/1"
EFFECTS = ("creep", "rate_dependent_hysteresis", "delay", "amplifier_bandwidth", "slew_limit", "resonance",
           "thermal_drift", "charge_leakage", "cross_coupling", "saturation", "sensor_nonlinearity", "quantization")
#: the verdict's words: the catalogue, the re-identified linear dynamics, and the two answers without a cause
VERDICTS = EFFECTS + ("plant_dynamics", "none", "unexplained")

#: a candidate is significant when ΔBIC (with the effective sample size) is below this ...
BIC_THRESHOLD = -10.0
#: ... and the held-out NRMSE falls by at least this fraction
MIN_TEST_GAIN = 0.03
#: the residual is "structured" when Ljung-Box rejects (Holm) and an AR(20) predicts at least this share of it
STRUCTURE_SHARE = 0.10
#: the candidates' nonlinear settings are searched on at most this many leading samples
#: (then every candidate is refitted and scored on the whole recording)
SEARCH_SAMPLES = 25000
#: the re-identified G (``plant_dynamics``) is kept when ΔBIC < BIC_THRESHOLD and the held-out NRMSE
#: falls by at least this fraction
PLANT_MIN_TEST_GAIN = 0.05
#: at most this many alternations of (G re-identified, calibration refitted); stop when the training
#: RSS falls by less than PLANT_CONVERGED (relative) in a pass
PLANT_PASSES = 8
PLANT_CONVERGED = 0.02
#: among the significant candidates, those whose held-out gain reaches this share of the best
#: held-out gain compete on ΔBIC (a candidate that explains much less of the held-out part loses)
HELD_OUT_SHARE = 0.5
#: a verdict is given only when the final model explains the held-out part: held-out NRMSE at most this
EXPLAINED_NRMSE = 0.10
#: ... and at most this multiple of the training NRMSE (plus 0.005 for noise-level fits)
EXPLAINED_RATIO = 3.0
#: coverage: share of held-out samples outside the training input range (±2 % of the span) or
#: faster than the fastest training slope (+5 %), and share of held-out input power in frequency
#: bands the training part does not excite (below 1 % of the held-out density): each at most this
COVERAGE_MAX = 0.02
SPECTRUM_MAX = 0.05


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


def _candidates(model: RecordingModel, base: Spec, nominal_fit: Fit, quick: bool, tick=None):
    """{effect: (spec or None, parameters)} of each candidate fitted on top of ``base``;
    ``tick(effect)`` (optional) after each candidate's search."""
    nom = model.nominal_spec()
    out = _Ticking(tick)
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


class _Ticking(dict):
    """The candidates found so far: a dict that calls ``tick(effect)`` when one is added."""

    def __init__(self, tick=None):
        super().__init__()
        self.tick = tick

    def __setitem__(self, key, value):
        super().__setitem__(key, value)
        if self.tick is not None:
            self.tick(key)


class _Steps:
    """The diagnosis's progress, ``progress(done, total, what)`` after each step. The total is
    planned for every round of the catalogue and re-planned when the rounds end early, so that a
    bar drawn from it never goes back."""

    def __init__(self, progress, total: int):
        self.progress, self.done, self.total = progress, 0, total

    def __call__(self, what: str) -> None:
        self.done += 1
        self._report(what)

    def reach(self, done: int, what: str) -> None:
        """The block of steps up to ``done`` is over (steps it skipped count as done)."""
        self.done = max(self.done, done)
        self._report(what)

    def plan(self, remaining: int) -> None:
        """``remaining`` more steps after those done."""
        self.total = self.done + remaining

    def _report(self, what):
        self.total = max(self.total, self.done)
        if self.progress is not None:
            self.progress(self.done, self.total, what)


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
             progress=None, split: str = "interleaved", test=None, plant: bool = True) -> DiagnosisResult:
    """Diagnose the model mismatch of an open-loop recording (``docs/DIAGNOSIS.md``).

    :param rec: a :class:`piezo_env.recording.Recording` (t, u0 [V], y0 [µm]; u1, y1, ve0
        optional) or a dict of those columns.
    :param params: the nominal twin (:class:`~piezo_env.params.TwinParams`), default the
        calibrated defaults.
    :param train_frac: fraction of the recording used for fitting; the rest is held out.
    :param split: ``"interleaved"`` (default: equal blocks, the held-out ones spread between
        training ones, so that they test inside the covered range) or ``"head"`` (the first
        ``train_frac`` trains).
    :param test: a second recording (same columns and sample rate) to explain with the model
        fitted on all of ``rec`` (``diagnose --fit A --test B``); ``train_frac``/``split`` are then unused.
    :param plant: re-identify the linear dynamics (finding ``plant_dynamics``) before the catalogue.
    :param quick: coarser candidate grids (default: the setting the proof on concealed effects
        was measured with, and the one that diagnoses a 60 s two-axis recording in under a
        minute); ``False`` for the finer grids (``diagnose --fine``).
    :param progress: ``progress(done, total, what)`` after each step (a candidate effect searched, a
        re-identification of G), or None; ``total`` may shrink when the rounds end early.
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
    masks = None
    if test is not None:
        u, ys, ve, t, masks = _join(u, ys, ve, t, fs, recording_arrays(test))
    model = RecordingModel(u, ys, ve, t, fs, params, train_frac, split=split, masks=masks)
    cover = coverage(model)
    # --- uncalibrated twin, then calibration (LS over gain + Everett coefficients, then OE refinement)
    pred0 = model.predict_nominal()
    _, _, nr0_tr, nr0_te = model.scores(pred0)
    nom_spec = model.nominal_spec()
    search = model
    if model.n_train > SEARCH_SAMPLES:
        m = int(SEARCH_SAMPLES / 0.9)
        search = RecordingModel(u[:m], [y[:m] for y in ys], None if ve is None else ve[:m], t[:m], fs, params, 0.9)
    nominal = model.fit(nom_spec, want_ve=True)
    calibrated = nominal
    # --- linear dynamics first: re-identify G on the training part (plant_dynamics)
    plant_finding, plant_info, dropped = None, None, []
    # --- locate
    e_nom = model.ys[0] - model.predict(nominal)[0]
    used = model.tr | model.te  # (--fit/--test: not the rest between the recordings)
    tests, loc = localize(e_nom[used], u[used, 0], ys[0][used], fs)
    # --- name
    current = nominal
    chosen = []
    findings = []
    considered = {}
    ve_base = nominal.ve
    round_cands = None
    plant_on = plant and not model.static_plant
    # steps: the calibration, the catalogue once per round, G re-identified (nominal, each found term,
    # final), the gain
    steps = _Steps(progress, 1 + max_effects * len(EFFECTS) + (2 + max_effects if plant_on else 0) + 1)
    steps("nominal calibrated, residual tested")
    for _round in range(max_effects):
        n_eff = _n_eff(model, current)
        round_start = steps.done
        cands = _candidates(search, current.spec, nominal, quick, tick=steps)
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
        steps.reach(round_start + len(EFFECTS), f"round {_round + 1} of the catalogue")
        sig = [s for s in scored if s[0] < BIC_THRESHOLD and s[3] >= MIN_TEST_GAIN]
        if not sig:
            break
        best_gain = max(s[3] for s in sig)
        sig_rank = [s for s in sig if s[3] >= HELD_OUT_SHARE * best_gain]
        sig_rank.sort(key=lambda s: s[0])
        dbic, eff, f, gain = sig_rank[0]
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
    # the linear dynamics: G re-identified on the training part with the found terms in place; each
    # found term must still hold on top of the new G (else it only stood for a wrong G)
    steps.plan((2 + len(chosen) if plant_on else 0) + 1)
    if plant_on:
        plant_start = steps.done
        current, plant_finding, plant_info, dropped = _plant_confirm(model, search, current, chosen, findings,
                                                                     tick=steps)
        steps.reach(plant_start + 2 + len(chosen), "G re-identified")
        chosen = [c for c in chosen if c not in dropped]
        findings = [f for f in findings if f["effect"] not in dropped]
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
    steps.plan(1)
    steps("amplifier gain")
    structured = (tests["ljung_box"]["p_adj"] < 0.01 and _ar_share(e_nom[used]) >= STRUCTURE_SHARE)
    if plant_finding is not None:
        findings.append(plant_finding)
    named = chosen + (["plant_dynamics"] if plant_finding is not None else [])
    reason = ""
    explained = (current.nrmse_test <= EXPLAINED_NRMSE
                 and current.nrmse_test <= EXPLAINED_RATIO * current.nrmse_train + 0.005)
    if not cover["ok"]:
        verdict = ["unexplained"]
        reason = "the held-out part is outside the training part's coverage: " + cover["reason"] + \
            "; no effect is named from an extrapolation"
    elif named and not explained:
        verdict = ["unexplained"]
        reason = (f"the calibrated model with {', '.join(named)} leaves a held-out NRMSE of {current.nrmse_test:.3g} "
                  f"(training {current.nrmse_train:.3g}); a verdict needs at most {EXPLAINED_NRMSE:g} and at most "
                  f"{EXPLAINED_RATIO:g} × training + 0.005")
    elif named:
        verdict = named
    elif structured:
        verdict = ["unexplained"]
        reason = "the residual is structured (Ljung-Box and AR share) but no candidate is significant"
    else:
        verdict = ["none"]
    result = DiagnosisResult({
        "format": FORMAT,
        "nominal": {"nrmse_train": calibrated.nrmse_train, "nrmse_test": calibrated.nrmse_test,
                    "uncalibrated_nrmse_train": nr0_tr, "uncalibrated_nrmse_test": nr0_te},
        "localization": [{k: v for k, v in d.items()} for d in loc],
        "findings": findings,
        "verdict": verdict,
        "reason": reason,
        "coverage": cover,
        "final": {"nrmse_train": current.nrmse_train, "nrmse_test": current.nrmse_test},
        "tests": {k: v for k, v in tests.items() if not k.startswith("_")},
        "candidates": considered,
        "effects": {**effects_section(findings, model), **(g_overrides(plant_info, params) if plant_info else {})},
        "plant": {**(plant_info or {}), "dropped_effects": dropped},
        "calibration": {"amplifier_gain_factor": float(g), "train_samples": model.n_train,
                        "search_samples": search.n},
        "recording": {"n": model.n, "sample_rate_hz": fs, "axes": len(ys), "charge_channel": ve is not None,
                      "train_samples": model.n_train, "test_samples": model.n_test, "split": model.split,
                      "static_plant": model.static_plant},
        "elapsed_s": time.perf_counter() - t0,
    })
    if ve is not None and calibrated.ve is not None:
        result["nominal"]["ve_nrmse_test"] = calibrated.ve["nrmse_test"]
    result.details = {"model": model, "nominal": nominal, "final": current, "uncalibrated": pred0, "tests": tests}
    return result


_TERM_FIELDS = {"delay": ("delay",), "amplifier_bandwidth": ("bw_hz",), "slew_limit": ("slew_v_per_ms",),
                "saturation": ("v_max",), "rate_dependent_hysteresis": ("relax_tau_ms",), "quantization": ("bits",),
                "creep": ("creep",), "thermal_drift": ("drift",), "sensor_nonlinearity": ("sensor_period_um",),
                "resonance": ("resonance",), "cross_coupling": ("cross",), "charge_leakage": ("leak_tau_s",)}


def _with_terms(base: Spec, source: Spec, effects) -> Spec:
    """``base`` with the settings of ``effects`` taken from ``source``."""
    kw = {f: getattr(source, f) for e in effects for f in _TERM_FIELDS.get(e, ())}
    return replace(base, **kw)


def _reidentify(model, src, spec, C_start, f_start):
    """Alternate G (:func:`.plant.reidentify_g` on ``src``) and the calibration (on ``model``), from
    ``C_start``: at most PLANT_PASSES passes. Returns (C, info or None, fit on ``model``)."""
    from .plant import reidentify_g

    src.set_plant(C_start)
    model.set_plant(C_start)
    C1, info, f1 = C_start, None, f_start
    for _pass in range(PLANT_PASSES):
        C2, info2 = reidentify_g(src, src.fit(spec))
        src.set_plant(C2)
        model.set_plant(C2)
        f2 = model.fit(spec, want_ve=True)
        if info is not None and f2.rss_train >= f1.rss_train:
            break
        done = info is not None and f2.rss_train > (1 - PLANT_CONVERGED) * f1.rss_train
        C1, info, f1 = C2, info2, f2
        if done:
            break
    src.set_plant(C1)
    model.set_plant(C1)
    return C1, info, f1


def _plant_confirm(model, search, current, chosen, findings, tick=None):
    """The linear dynamics (docs/DIAGNOSIS.md, 1a). G_0 is re-identified on the calibrated nominal
    (no catalogue term); it is kept when it explains the residual (ΔBIC < threshold with 5
    parameters per path, held-out gain ≥ PLANT_MIN_TEST_GAIN). Each term the catalogue found is then
    re-tested alone on top of G_0 (ΔBIC < threshold and ≥ MIN_TEST_GAIN held-out gain against the
    nominal with G_0) and dropped if it no longer holds: it only stood for a wrong G. Finally G is
    re-identified with the kept terms in place. Returns (fit, plant finding or None, info, dropped);
    ``tick(what)`` (optional) after each re-identification of G."""
    tick = tick or (lambda what: None)
    C0 = model.pc.C.copy()
    nom = model.nominal_spec()
    src = search  # G is re-identified on the search part (the first SEARCH_SAMPLES) of long recordings
    try:
        f_nom = model.fit(nom, want_ve=True)
        G0, info0, f_g0 = _reidentify(model, src, nom, C0, f_nom)
    except (ValueError, np.linalg.LinAlgError, FloatingPointError):
        model.set_plant(C0)
        src.set_plant(C0)
        return current, None, {"kept": False, "paths": {}}, []
    tick("G re-identified on the nominal")
    n_eff = _n_eff(model, f_nom)
    dbic = _bic(n_eff, f_nom.rss_train, f_g0.rss_train, info0["n_params"] if info0 else 1)
    gain = 1 - f_g0.nrmse_test / f_nom.nrmse_test if f_nom.nrmse_test > 0 else 0.0
    info = {"delta_bic": dbic, "test_gain": gain, "nrmse_test_nominal": f_nom.nrmse_test,
            "nrmse_test_g0": f_g0.nrmse_test, "kept": False, "paths": {}}
    if info0 is None or not (dbic < BIC_THRESHOLD and gain >= PLANT_MIN_TEST_GAIN):
        model.set_plant(C0)
        src.set_plant(C0)
        return current, None, info, []
    info["kept"] = True
    n_eff0 = _n_eff(model, f_g0)
    kept, dropped = [], []
    for eff in chosen:
        if eff == "charge_leakage":
            kept.append(eff)
            continue
        # the term with G re-identified around it, against G_0 without it (both get a new G)
        s_e = _with_terms(nom, current.spec, [eff])
        try:
            _Ce, _ie, f_e = _reidentify(model, src, s_e, G0, model.fit(s_e))
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            model.set_plant(G0)
            src.set_plant(G0)
            f_e = model.fit(s_e)
        model.set_plant(G0)
        src.set_plant(G0)
        dk = max(f_e.n_params - f_g0.n_params, 1)
        d = _bic(n_eff0, f_g0.rss_train, f_e.rss_train, dk)
        g = 1 - f_e.nrmse_test / f_g0.nrmse_test if f_g0.nrmse_test > 0 else 0.0
        info.setdefault("recheck", {})[eff] = {"delta_bic": d, "test_gain": g}
        (kept if (d < BIC_THRESHOLD and g >= MIN_TEST_GAIN) else dropped).append(eff)
        tick(f"{eff} re-tested on the new G")
    spec = _with_terms(nom, current.spec, kept)
    try:
        C1, info1, f1 = _reidentify(model, src, spec, G0, model.fit(spec, want_ve=True))
    except (ValueError, np.linalg.LinAlgError, FloatingPointError):
        C1, info1, f1 = G0, None, model.fit(spec, want_ve=True)
    tick("G re-identified with the kept terms")
    info1 = info1 or info0
    # the kept terms with the twin's G: if the re-identified G does not beat it, G is not claimed
    model.set_plant(C0)
    src.set_plant(C0)
    f_c = model.fit(spec, want_ve=True)
    d_c = _bic(_n_eff(model, f_c), f_c.rss_train, f1.rss_train, info1["n_params"])
    info["delta_bic_with_terms"] = d_c
    if not (d_c < BIC_THRESHOLD and f1.nrmse_test <= (1 - PLANT_MIN_TEST_GAIN) * f_c.nrmse_test):
        info["kept"] = False
        return f_c, None, info, dropped
    # the whole alternative against the catalogue's own result (twin's G, every found term): the new
    # G with the kept terms must also beat that, on the held-out part and by ΔBIC
    if dropped:
        d_a = _bic(_n_eff(model, current), current.rss_train, f1.rss_train,
                   max(info1["n_params"] + f1.n_params - current.n_params, 1))
        info["delta_bic_against_catalogue"] = d_a
        if not (d_a < BIC_THRESHOLD and f1.nrmse_test <= (1 - PLANT_MIN_TEST_GAIN) * current.nrmse_test):
            info["kept"] = False
            info["recheck_overruled"] = dropped
            return current, None, info, []
    model.set_plant(C1)
    src.set_plant(C1)
    # G and the calibrated scale of w (gain on v_amp and loss) are identified as a product: export G
    # with the DC response it has with the twin's own w
    from .plant import w_scale

    cs = w_scale(model, f1)
    pc = model.pc
    a_w = (1.0 - pc.kk) / 10.0                       # ũ_p per piezo-side V of w
    b_y = pc.kk * pc.tem2 / (2.0 * pc.cp2 * 10.0)    # ũ_p per µm of the actuator's own y
    for name, d in info1["paths"].items():
        ax = int(name[1])
        if ax in model.active:
            # same DC response y/w = c·G a/(1 + G b) with the coefficient 1 on v_amp: G' = c·G/(1 + G b (1 − c))
            c = cs[ax]
            g_dc = d["dc_gain_um_per_v"]
            own = name[1] == name[2]
            scale = c / (1.0 + g_dc * b_y * (1.0 - c)) if own else c
            d["gain"] *= scale
            d["dc_gain_um_per_v"] *= scale
    del a_w
    info.update({"paths": info1["paths"], "fit_pct": info1["fit_pct"], "n_params": info1["n_params"],
                 "nrmse_test_after": f1.nrmse_test})
    params = {k: {q: v[q] for q in ("dc_gain_um_per_v", "f_n_hz", "zeta", "gain", "zero", "pole", "a1", "a2")
                  if q in v} for k, v in info["paths"].items()}
    finding = {"effect": "plant_dynamics", "parameters": {"paths": params, "fit_pct": info["fit_pct"]},
               "nrmse_test_before": float(f_nom.nrmse_test), "nrmse_test_after": float(f_g0.nrmse_test),
               "delta_bic": float(dbic),
               "evidence": (f"G re-identified on the training part (N4SID + output error, {len(info['paths'])} "
                            f"paths, {info['n_params']} parameters): held-out NRMSE of the calibrated nominal "
                            f"{f_nom.nrmse_test:.4g} → {f_g0.nrmse_test:.4g}"
                            + (f"; no longer significant on top of it: {', '.join(dropped)}" if dropped else ""))}
    return f1, finding, info, dropped


def _join(u, ys, ve, t, fs, other):
    """Concatenate a fitting and a test recording, with a 0.4 s rest in neither part between them
    (0.1 s to the relay plane's lower edge and back, then 0 V): (u, ys, ve, t, (train_mask, test_mask))."""
    u2, ys2, ve2, _t2, fs2 = other
    if abs(fs2 - fs) > 1e-6 * fs:
        raise DiagnosisError(f"--test recording is sampled at {fs2:g} Hz, the fitting one at {fs:g} Hz")
    if len(ys2) != len(ys):
        raise DiagnosisError(f"--test recording has {len(ys2)} laser channels, the fitting one {len(ys)}")
    # the rest between them returns the hysteresis to the twin's rest state (down to the relay
    # plane's lower edge and back to 0 V, the kernel's initial_state), then holds 0 V
    from ..params import TwinParams

    u_lo = float(TwinParams()["hysteresis.u_lo"])
    k = int(round(0.05 * fs))
    wipe = np.r_[np.linspace(0.0, u_lo, k), np.linspace(u_lo, 0.0, k), np.zeros(int(round(0.3 * fs)))]
    gap = wipe.size
    n1, n2 = u.shape[0], u2.shape[0]
    U = np.vstack([u, np.column_stack([wipe if np.any(u[:, 0] != 0) else 0 * wipe,
                                       wipe if np.any(u[:, 1] != 0) else 0 * wipe]), u2])
    Y = [np.r_[a, np.full(gap, a[-1]), b] for a, b in zip(ys, ys2)]
    V = None if (ve is None or ve2 is None) else np.r_[ve, np.full(gap, ve[-1]), ve2]
    n = n1 + gap + n2
    T = np.arange(n) / fs
    tr = np.zeros(n, dtype=bool)
    te = np.zeros(n, dtype=bool)
    tr[:n1] = True
    te[n1 + gap:] = True
    return U, Y, V, T, (tr, te)


def coverage(model) -> dict:
    """Does the held-out part stay inside what the training part covered? (amplitude, slope, spectrum
    of the commands of each driven axis; thresholds COVERAGE_MAX, SPECTRUM_MAX)."""
    from scipy.signal import welch

    out = {"ok": True, "reason": "", "axes": {}}
    reasons = []
    for ax in model.active:
        u = model.u[:, ax]
        utr, ute = u[model.tr], u[model.te]
        lo, hi = float(utr.min()), float(utr.max())
        span = max(hi - lo, 1e-12)
        amp_out = float(np.mean((ute < lo - 0.02 * span) | (ute > hi + 0.02 * span)))
        du = np.abs(np.diff(u))
        dtr = du[model.tr[1:] & model.tr[:-1]]
        dte = du[model.te[1:] & model.te[:-1]]
        smax = float(dtr.max()) if dtr.size else 0.0
        slope_out = float(np.mean(dte > 1.05 * smax + 1e-12)) if dte.size else 0.0
        nper = int(min(1024, max(64, model.n_test // 8)))
        _f, ptr = welch(utr - utr.mean(), nperseg=min(nper, utr.size))
        _f, pte = welch(ute - ute.mean(), nperseg=min(nper, ute.size))
        m = min(ptr.size, pte.size)
        ptr, pte = ptr[:m] / max(ptr[:m].sum(), 1e-300), pte[:m] / max(pte[:m].sum(), 1e-300)
        spec_out = float(np.sum(pte[ptr < 0.01 * pte]))
        out["axes"][f"u{ax}"] = {"train_range_v": [lo, hi], "test_outside_range_share": amp_out,
                                 "test_faster_than_train_share": slope_out, "test_power_outside_train_band": spec_out}
        if amp_out > COVERAGE_MAX:
            reasons.append(f"{100 * amp_out:.0f} % of the held-out u{ax} lies outside the training range "
                           f"{lo:.3g} … {hi:.3g} V")
        if slope_out > COVERAGE_MAX:
            reasons.append(f"{100 * slope_out:.0f} % of the held-out u{ax} moves faster than any training sample")
        if spec_out > SPECTRUM_MAX:
            reasons.append(f"{100 * spec_out:.0f} % of the held-out u{ax} power lies in bands the training part "
                           f"does not excite")
    if reasons:
        out["ok"] = False
        out["reason"] = "; ".join(reasons)
    return out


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
