"""The ``piezo-lab`` application: the parser, :func:`main` and the core subcommands (simulate,
evaluate, stability, identify, bench); the extensions of :data:`EXTENSIONS` add theirs.

It sits on top: it imports the extensions (when the parser is built) and :mod:`piezo_env.cli.kit`,
which the extensions share; nothing imports it but :mod:`piezo_env.cli` (the entry point)."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np
from ..errors import PiezoLabError
from ..logs import get_logger
from .kit import CliError, check_magnitudes, check_outputs, duration, jsonable, positive, positive_int, seed, with_path

log = get_logger("piezo_env.cli")


def _seeds(text: str) -> list[int]:
    try:
        out = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: expected integers separated by commas, e.g. 0,1,2") from None
    if not out:
        raise argparse.ArgumentTypeError("--seeds: at least one seed")
    if any(not 0 <= v < 2**63 for v in out) or len(out) > 1000:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: 1..1000 seeds, each in [0, 2**63)")
    return out


def _load_params(path):
    from ..params import TwinParams

    return TwinParams.load(path) if path else TwinParams()


def cmd_simulate(a) -> int:
    from baselines.thesis import nearest_reference, thesis_gains
    from .. import references
    from ..recording import write_recording_csv
    from ..simulator import Simulator

    check_outputs(a, ("--out", a.out), ("--json", a.json), ("--plot", a.plot),
                  inputs=(a.params, a.gains, a.reference_file))
    params = _load_params(a.params)
    if a.reference_file:
        try:
            vals = np.loadtxt(a.reference_file, delimiter=",", ndmin=1)
        except (OSError, ValueError) as e:
            raise CliError(f"--reference-file {a.reference_file}: "
                           f"{(e.strerror or e) if isinstance(e, OSError) else e}") from None
        ref = references.from_array(vals, kind=a.kind, name=Path(a.reference_file).stem)
        row = "sine30"
    else:
        ref = references.by_name(a.reference, a.duration)
        row = a.reference if a.reference == "stair" else (nearest_reference(ref.freq_hz) if ref.freq_hz else "sine30")
    if a.gains:
        gains = _load_gains(a.gains)
    else:
        gains = thesis_gains(row, a.config, a.sync_mode)
    if a.drive_axis is not None:
        return _open_loop_axis(a, params, ref)
    sim = Simulator(params)
    t0 = time.perf_counter()
    res = sim.run(ref, gains, seed=a.seed, record=True)
    wall = time.perf_counter() - t0
    m = res.metrics
    print(f"{ref.name}: {ref.n} ticks ({ref.n / 5000:.3f} s simulated) in {wall:.3f} s wall; gains {gains.as_dict()}")
    print(f"  error std  A {m['error_std_nm']['a']:.2f} nm, B {m['error_std_nm']['b']:.2f} nm; sync std {m['sync_std_nm']:.2f} nm")
    print(f"  error range A {np.round(m['error_range_nm']['a'], 1)} nm, B {np.round(m['error_range_nm']['b'], 1)} nm")
    print(f"  counts {m['counts']}{'  DIVERGED at tick %d' % m['stop_tick'] if m['diverged'] else ''}")
    verdict = _closed_loop_verdict(gains, params, m)
    if verdict:
        print(f"  {verdict}")
    if a.out:
        p = write_recording_csv(res, a.out, params=params, overwrite=a.overwrite)
        log.info(f"recording written to {p}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps({"reference": ref.name, "gains": gains.as_dict(), "seed": a.seed, **m,
                                            "verdict": verdict or "ok"}, indent=2) + "\n")
        log.info(f"metrics written to {a.json}")
    if a.plot:
        from ..plots import tracking_plot

        log.info(f"plot written to {tracking_plot(res, a.plot, f'{ref.name}, {a.config}')}")
    return 1 if (m["diverged"] or verdict) else 0


#: share of the ticks at an output or travel limit above which a closed-loop run counts as saturated
#: (a stable loop tracking a reference inside the travel never gets near it)
SATURATED_SHARE = 0.01


def _closed_loop_verdict(gains, params, m) -> str:
    """'' for a sound closed-loop run, else why its metrics mean nothing: nominally unstable gains
    (``small_gain``'s spectral radius >= 1), or outputs saturated on more than 1 % of the ticks
    (a run that diverged into the limits ends without NaN and looks calm)."""
    from ..stability import StabilityError, small_gain

    out = []
    try:
        r = small_gain(gains, params, with_margins=False)
        if not r["stable"]:
            out.append(f"UNSTABLE gains: nominal closed loop spectral radius {r['spectral_radius']:.3f} >= 1")
    except StabilityError:
        pass  # a sync law the linear analysis does not cover (master_slave)
    c, n = m["counts"], max(int(m["ticks"]), 1)
    # clip and amplifier counts are summed over the two actuators, the travel count is one per tick
    worst = max(c["daq_out_clip"] / (2 * n), c["amplifier_limit"] / (2 * n), c["travel_limit"] / n)
    if worst > SATURATED_SHARE:
        out.append(f"SATURATED: {100 * worst:.1f} % of the actuator-ticks at an output or travel limit "
                   f"(counts {c}); the error figures above do not measure tracking")
    return "; ".join(out)


def _open_loop_axis(a, params, ref):
    """``simulate --drive-axis``: one actuator driven open loop, the other at 0 V (chirps of ch. 5.2)."""
    from ..recording import Recording, write_recording
    from ..simulator import Simulator

    if ref.kind != "voltage":
        raise CliError("--drive-axis needs a voltage reference (chirp, zigzag, ramp or --kind voltage)")
    sig = Simulator(params).open_loop_axis(ref, int(a.drive_axis), seed=a.seed).signals
    print(f"{ref.name}: {ref.n} ticks open loop, actuator {a.drive_axis} driven, the other at 0 V")
    if a.out:
        rec = Recording.from_signals(sig, ref, a.seed, params=params, extra_meta={"driven_axis": a.drive_axis})
        log.info(f"recording written to {write_recording(rec, a.out, overwrite=a.overwrite)}")
    return 0


def _read_identify_input(a, path):
    """A recording named on ``identify``'s command line, read with its mapping and text options
    (None stays None); a broken file is a :class:`CliError` naming it."""
    from ..recording import RecordingError, read_recording

    if path is None:
        return None
    try:
        rec = read_recording(path, a.mapping, sample_rate_hz=a.sample_rate, header=not a.no_header, t_rtol=a.t_rtol)
    except RecordingError as e:
        raise CliError(with_path(path, e)) from None
    check_magnitudes(rec, path)
    return rec


def cmd_identify(a) -> int:
    from ..identify import identify
    from ..identify.charge import twin_equivalent_gamma
    from ..identify.common import IdentificationError
    from ..params import TwinParams
    from ..progress import Progress

    check_outputs(a, ("--out", a.out), ("--json", a.json), ("--plots", a.plots, True),
                  inputs=(a.ramp, a.zigzag, a.chirp0, a.chirp1, a.loop, a.validate, a.params))
    params = _load_params(a.params)

    def rd(path):
        return _read_identify_input(a, path)

    if a.loop:
        return _identify_loop(a)
    chirps = {ax: rd(f) for ax, f in ((0, a.chirp0), (1, a.chirp1)) if f}
    if not (a.ramp or a.zigzag or chirps):
        raise CliError("give at least one of --ramp, --zigzag, --chirp0/--chirp1 (recordings in the recording format), "
                       "or --loop for a displacement-only recording")
    gamma = twin_equivalent_gamma(params) if a.gamma == "twin" else (_gamma(a.gamma) if a.gamma else None)
    if a.ramp and a.zigzag and a.chirp0 and a.chirp1 and not a.thesis_only:
        return _identify_stage_cli(a, params, gamma, rd)
    ramp, zigzag = rd(a.ramp), rd(a.zigzag)
    try:
        with Progress(0, "identify", unit="step") as bar:
            out, det = identify(ramp, zigzag, chirps or None, params=params, gamma_n_per_um=gamma,
                                return_details=True, progress=bar.report)
    except IdentificationError as e:
        raise CliError(str(e)) from None
    if "t_em" in det:
        r = det["t_em"]
        print(f"T_em (eq. 4.12): roots {np.round(r.roots, 3)} -> {r.t_em:.4f} µC/µm ({r.rule})")
    for ax, f in det.get("preisach", {}).items():
        print(f"Preisach (eqs. 5.2-5.6, E(α,α)=0), axis {ax}: loop error {f.loop_error_max_pct:.2f} % of span (max), "
              f"condition number {f.condition:.0f}, rank {f.rank}")
    if "linear" in det:
        for name, pm in det["linear"].paths.items():
            val = pm.fit_val_pct if pm.fit_val_pct == pm.fit_val_pct else pm.fit_est_pct
            print(f"{name.upper()} (N4SID order {pm.order}): fit {val:.1f} % (structured form of eqs. 5.20-5.22: "
                  f"{pm.structured_fit_est_pct:.1f} %), DC gain {pm.dc_gain:.3f} µm/V")
    if not _all_finite(out):
        raise CliError(f"identification gave non-finite parameters {out}; check the recordings' units and ranges")
    if a.plots:
        _identify_fit_plot(a, det["linear"].paths if "linear" in det else {}, chirps, params)
    new = TwinParams({**params.as_dict(), **out})
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        log.info(f"parameter set written to {new.save(a.out, overwrite=a.overwrite)}")
    else:
        print(json.dumps(out, indent=2))
    return 0


def _identify_fit_plot(a, paths, chirps, params) -> None:
    """``identify --plots DIR``: the N4SID fit beside the chirp data, DIR/identify_fit.png."""
    if not paths:
        log.warning("plots: no chirp recording given (--chirp0/--chirp1), so there is no N4SID fit to plot")
        return
    from ..plots import identification_fit_plot

    t = next(iter(chirps.values())).data.get("t")
    dt = float(np.median(np.diff(t))) if t is not None and t.size > 1 else 0.0
    fs = 1.0 / dt if dt > 0 and math.isfinite(dt) else 1.0 / params.ts
    src = ", ".join(str(Path(f).name) for f in (a.chirp0, a.chirp1) if f)
    path = identification_fit_plot(paths, Path(a.plots) / "identify_fit.png", fs, f"piezo-lab identify: N4SID fit on {src}")
    log.info(f"plot: {path}")


def _auto_int(text, name, choices=None, what="a non-negative integer"):
    if text == "auto":
        return "auto"
    if choices and text in choices:
        return choices[text]
    try:
        v = int(text)
    except ValueError:
        opts = ", ".join(["auto", *(choices or {})])
        raise CliError(f"{name} {text!r}: expected {opts} or {what}") from None
    if v < 0:
        raise CliError(f"{name} {v}: must be >= 0")
    return v


def _identify_stage_cli(a, params, gamma, rd) -> int:
    """``identify`` with all four recordings: :func:`piezo_env.identify.stage.identify_stage`."""
    from ..identify.common import IdentificationError
    from ..identify.stage import format_report, identify_stage
    from ..progress import Progress

    recs = {"ramp": rd(a.ramp), "zigzag": rd(a.zigzag), "chirp0": rd(a.chirp0), "chirp1": rd(a.chirp1)}
    n_par = _auto_int(a.n_parallel, "--n-parallel", what="a positive integer (stacks per actuator)")
    if n_par == 0:
        raise CliError("--n-parallel 0: must be 'auto' or a positive integer (stacks per actuator)")
    ve_row = _auto_int(a.ve_row, "--ve-row", {"same": 0, "next": 1}, what="0 or 1")
    if ve_row not in ("auto", 0, 1):
        raise CliError(f"--ve-row {a.ve_row!r}: use auto, same or next")
    delay = _auto_int(a.extra_delay, "--extra-delay", what="a number of samples")
    paths: dict = {}
    try:
        with Progress(0, "identify", unit="step") as bar:
            twin, rep = identify_stage(recs, params=params, n_parallel=n_par, gamma_n_per_um=gamma, ve_row=ve_row,
                                       extra_delay=delay, paths_out=paths, progress=bar.report)
    except IdentificationError as e:
        raise CliError(f"{type(e).__name__}: {e}") from None
    print(format_report(rep))
    if a.plots:
        _identify_fit_plot(a, paths, {0: recs["chirp0"], 1: recs["chirp1"]}, params)
    if a.report:
        Path(a.report).parent.mkdir(parents=True, exist_ok=True)
        Path(a.report).write_text(json.dumps(jsonable(rep), indent=2) + "\n")
        log.info(f"report written to {a.report}")
    if a.out:
        log.info(f"parameter set written to {twin.save(a.out, overwrite=a.overwrite)}")
    else:
        print(json.dumps(jsonable(rep["overrides"]), indent=2))
    return 0


def _identify_loop(a) -> int:
    """``identify --loop``: displacement Preisach model of a one-axis recording without charge channel."""
    from ..identify.common import IdentificationError
    from ..identify.real import fit_loop, format_fit, plot_fit, predict

    def rd(path):
        return _read_identify_input(a, path)

    rec = rd(a.loop)
    lag = "auto" if a.lag == "auto" else _nonneg_int(a.lag, "--lag")
    try:
        fit = fit_loop(rec.data["u0"], rec.data["y0"], rec.data["t"], train_fraction=a.train_fraction, lag=lag)
    except IdentificationError as e:
        raise CliError(str(e)) from None
    except (OverflowError, FloatingPointError, np.linalg.LinAlgError) as e:
        raise CliError(f"{a.loop}: the fit failed numerically ({type(e).__name__}: {e}); are u0 [V] and y0 "
                       "in a sane range? rescale them with --mapping") from None
    if not _all_finite([fit.coeffs, fit.span, fit.rms_pct, fit.max_pct]):
        big = max(float(np.max(np.abs(rec.data["u0"]))), float(np.max(np.abs(rec.data["y0"]))))
        raise CliError(f"{a.loop}: the fit is not finite (inf/NaN figures) for samples up to |{big:.3g}|; "
                       "rescale u0 [V] and y0 with --mapping (e.g. 'y0=y*1e-3')")
    print(format_fit(fit, a.loop, unit=a.y_unit))
    out = {"recording": a.loop, "method": fit.method, "coeffs": fit.coeffs.tolist(), "rank": fit.rank, "lag_samples": fit.lag,
           "reversal_levels": fit.reversal_levels, "span": fit.span, "rms_pct": fit.rms_pct, "max_pct": fit.max_pct,
           "residual": fit.residual}
    if a.validate:
        v = rd(a.validate)
        pr = predict(fit, v.data["u0"], v.data["y0"])
        # the model is NaN before the replay's start (the first global maximum: its state is unknown there)
        if not (_all_finite({k: v for k, v in pr.items() if k != "model"})
                and _all_finite(pr["model"][pr["start"]:])):
            raise CliError(f"--validate {a.validate}: the prediction is not finite; rescale u0 [V] and y0 with --mapping")
        print(f"  prediction on {a.validate}: RMS {pr['rms_pct']:.2f} % (max {pr['max_pct']:.2f} %) of its "
              f"{pr['span']:.3g} {a.y_unit} span (one free offset)")
        out["validation"] = {"recording": a.validate, "rms_pct": pr["rms_pct"], "max_pct": pr["max_pct"]}
    if a.plots:
        log.info(f"plot: {plot_fit(fit, Path(a.plots) / (Path(a.loop).stem + '_loop.png'), Path(a.loop).name, unit=a.y_unit)}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(jsonable(out), indent=2, allow_nan=False) + "\n")
        log.info(f"JSON written to {a.json}")
    return 0


def _all_finite(x) -> bool:
    """True if every number in a nest of dicts, lists and arrays is finite (strings and None pass)."""
    if isinstance(x, dict):
        return all(_all_finite(v) for v in x.values())
    if isinstance(x, (list, tuple)):
        return all(_all_finite(v) for v in x)
    if isinstance(x, np.ndarray):
        return bool(np.all(np.isfinite(x))) if x.dtype.kind in "fc" else True
    if isinstance(x, (float, np.floating)):
        return math.isfinite(float(x))
    return True


def _gamma(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CliError(f"--gamma {text!r}: expected a stiffness Γ [N/µm] or 'twin'") from None
    if not (math.isfinite(v) and v > 0):
        raise CliError(f"--gamma {text!r}: must be a positive finite stiffness [N/µm]")
    return v


def _nonneg_int(text, name):
    try:
        v = int(text)
    except ValueError:
        raise CliError(f"{name} {text!r}: expected 'auto' or an integer number of samples") from None
    if v < 0:
        raise CliError(f"{name} {v}: must be >= 0")
    return v


def cmd_evaluate(a) -> int:
    from baselines.methods import BASELINES

    if a.baseline != "all" and a.baseline not in BASELINES:
        raise CliError(f"--baseline {a.baseline!r}: unknown; use one of {', '.join(BASELINES)} or all")
    check_outputs(a, ("--json", a.json), ("--plots", a.plots, True), inputs=(a.params, a.tuned))
    if a.tuned is not None and a.baseline != "all":
        raise CliError("--tuned: only with --baseline all (the second table, every method tuned with the same budget)")
    if a.baseline != "thesis":
        return _evaluate_baselines(a)
    from baselines.reproduce import format_table, reproduce, write_json
    from baselines.thesis import CONFIGS, REFERENCES

    from ..progress import Progress

    params = _load_params(a.params)
    t0 = time.perf_counter()
    # one unit per episode: every configuration at every reference, once per seed
    with Progress(len(CONFIGS) * len(REFERENCES) * len(a.seeds), "evaluate", unit="episode") as bar:
        def progress(entry):
            bar.update(len(a.seeds), note=f"{entry['config']} {entry['reference']}: std B "
                                          f"{entry['error_std_nm']['b']:.1f} nm")

        report = reproduce(params, seeds=a.seeds, duration_s=a.duration, sync_mode=a.sync_mode, progress=progress)
    report["settings"]["wall_s"] = time.perf_counter() - t0
    print(format_table(report))
    log.info(f"{len(report['results'])} runs x {len(a.seeds)} seeds in {report['settings']['wall_s']:.1f} s wall")
    if a.json:
        log.info(f"JSON written to {write_json(report, a.json)}")
    if a.plots:
        from baselines.figures import thesis_figures

        for p in thesis_figures(params, a.plots, seed=a.seeds[0], duration_s=a.duration, sync_mode=a.sync_mode):
            log.info(f"plot: {p}")
    return 0


def _evaluate_baselines(a) -> int:
    from baselines.evaluate import (comparison_plot, evaluate_all, evaluate_baseline, format_baseline,
                                    format_comparison, tracking_plots)
    from baselines.methods import BASELINES
    from baselines.reproduce import write_json
    from baselines.thesis import REFERENCES

    from ..progress import Progress

    params = _load_params(a.params)
    tuned = None
    if a.baseline == "all" and not a.no_tuned:
        from baselines.tuned import SHIPPED, load

        path = a.tuned if a.tuned is not None else (SHIPPED if SHIPPED.exists() else None)
        tuned = load(path) if path is not None else None
    t0 = time.perf_counter()
    methods = list(BASELINES) if a.baseline == "all" else [a.baseline]
    # one unit per episode: every method at every reference, once per seed
    with Progress(len(methods) * len(REFERENCES) * len(a.seeds), "evaluate", unit="episode") as bar:
        def progress(entry):
            bar.update(len(a.seeds), note=f"{entry['baseline']} {entry['reference']}: std B "
                                          f"{entry['error_std_nm']['b']:.1f} nm")

        if a.baseline == "all":
            report = evaluate_all(params, a.seeds, a.duration, names=methods, progress=progress)
        else:
            report = evaluate_baseline(a.baseline, params, a.seeds, a.duration, progress=progress)
    if a.baseline == "all":
        for rep in report["methods"].values():
            print(format_baseline(rep) + "\n")
        print(format_comparison(report))
        names = list(report["methods"])
        if tuned is not None:
            from baselines.tuned import evaluate_tuned, format_tuned

            n_tuned = sum(len(m["references"]) for m in tuned["methods"].values())
            with Progress(n_tuned * len(a.seeds), "evaluate tuned", unit="episode") as bar:
                report["tuned"] = evaluate_tuned(tuned, params, a.seeds, a.duration,
                                                 progress=lambda e: bar.update(len(a.seeds), note=f"{e['baseline']} "
                                                                                                  f"{e['reference']}"))
            report["tuned"]["file"] = str(path)
            print("\n" + format_tuned(report["tuned"], report))
    else:
        print(format_baseline(report))
        names = ["thesis", a.baseline]
    wall = time.perf_counter() - t0
    log.info(f"{len(a.seeds)} seed(s), {a.duration:g} s per sine, {wall:.1f} s wall")
    if a.json:
        report["wall_s"] = wall
        log.info(f"JSON written to {write_json(report, a.json)}")
    if a.plots:
        if a.baseline == "all":
            log.info(f"plot: {comparison_plot(report, Path(a.plots) / 'baselines_std.png')}")
        for p in tracking_plots(names, params, a.plots):
            log.info(f"plot: {p}")
    return 0


def _load_gains(path):
    from ..control.gains import Gains

    from ..control.gains import GainError
    from ..files import read_json_object

    d = read_json_object(path, "--gains")
    try:
        return Gains.from_dict(d)
    except GainError as e:
        raise CliError(f"--gains {path}: {e}") from None


def cmd_stability(a) -> int:
    from baselines.thesis import thesis_gains
    from ..stability import linear_loop, margin_texts, print_thesis_table, small_gain

    if a.thesis_table:
        print_thesis_table()
        return 0
    check_outputs(a, ("--json", a.json), ("--plots", a.plots, True), inputs=(a.gains, a.params))
    params = _load_params(a.params)
    gains = _load_gains(a.gains) if a.gains else thesis_gains("sine30", "lin_sync", a.sync_mode)
    kw = dict(w=a.weight, sync_mode=a.sync_mode if not a.gains else None)
    r = small_gain(gains, params, **kw)
    o, sy = r["outer"], r.get("sync") or {}
    print(f"gains: {gains.as_dict()}")
    print(f"nominal closed loop: {'stable' if r['stable'] else 'UNSTABLE'} (largest pole |z| = {r['spectral_radius']:.4f})")
    print(f"small-gain test (eqs. 6.13-6.14, derived from Fig. 6-12; W/ψ = {a.weight / 0.66:.2f}): "
          f"‖M‖∞ = {r['hinf']:.3f} at {r['f_peak_hz']:.1f} Hz -> {'robustly stable' if r['robust'] else 'NOT certified'}; "
          f"thesis: 0.847 (see docs/STABILITY.md)")
    print(f"largest certified hysteresis residue: {100 * r['max_relative_uncertainty']:.1f} % of ψ")
    print("outer loop: " + ", ".join(margin_texts(o)))
    if sy:
        print("sync loop:  " + ", ".join(margin_texts(sy)))
    out = {k: v for k, v in r.items() if k != "poles"}
    if a.plots:
        from ..plots import stability_plots

        loop = linear_loop(gains, params, **kw)
        src = Path(a.gains).name if a.gains else f"Table 7-1 (30 Hz row), sync {r['sync_mode']}"
        out["plots"] = [str(p) for p in stability_plots(loop, r, a.plots, f"piezo-lab stability: {src}")]
        for p in out["plots"]:
            log.info(f"plot: {p}")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(jsonable(out), indent=2) + "\n")
        log.info(f"JSON written to {a.json}")
    return 0 if r["robust"] else 1  # 1: nominally unstable, or stable but not certified robust


def cmd_bench(a) -> int:
    from ..bench import run_bench

    check_outputs(a, ("--json", a.json))
    res = run_bench(json_path=a.json, quick=a.quick, repeat=a.repeat)
    return 0 if res.get("all_targets_met", True) or a.no_fail else 1


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    ap = argparse.ArgumentParser(prog="piezo-lab", description="Digital twin, thesis controller and tuning lab for a dual-piezo stage (5 kHz).",
                                 epilog="exit codes: " + "; ".join(f"{k} {v['short']}" for k, v in EXIT_CODES.items())
                                        + " (README.md, Exit codes)")
    ap.add_argument("--version", action="version", version=f"piezo-lab {__version__}")
    _add_verbosity(ap, global_options=True)
    sub = ap.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("simulate", help="run one closed-loop (or open-loop) episode of the twin",
                       description="Run one episode of the twin at 5 kHz with the thesis controller and print its metrics.")
    s.add_argument("--reference", default="sine30", help="stair | sine<f> with f in Hz (e.g. sine45) | chirp (eq. 5.17, open loop, V) | zigzag (Fig. 5-1, open loop, V). Default sine30")
    s.add_argument("--reference-file", help="CSV file with one column of reference samples at 5 kHz (µm for --kind position, V for --kind voltage)")
    s.add_argument("--kind", choices=("position", "voltage"), default="position", help="unit of --reference-file: position [µm] (closed loop) or voltage [V] (open loop)")
    s.add_argument("--duration", type=duration, default=0.5, help="duration of a sine reference [s] (default 0.5)")
    s.add_argument("--config", choices=("none", "lin", "lin_sync"), default="lin_sync", help="thesis configuration: none (no compensation, no sync), lin (linearization), lin_sync (linearization + sync, default); gains from the Table 7-1 row nearest to the reference frequency in log scale")
    s.add_argument("--sync-mode", choices=("stage2", "both"), default="stage2", help="sync reading: stage2 (Fig. 6-9, default) or both (∓D·Δy, eq. 6.13)")
    s.add_argument("--gains", help="JSON file with gains (kp [V/µm], ki [V/µm/tick], beta_f, k_a0, k_a1, beta_f1, sync_kp [V/µm], sync_ki [V/µm/tick], compensation, sync_mode); overrides --config")
    s.add_argument("--params", help="twin parameter file (.toml or .json); default: the calibrated twin")
    s.add_argument("--seed", type=seed, default=0, help="seed of the sensor noise, 0 <= seed < 2**63 (default 0)")
    s.add_argument("--drive-axis", choices=("0", "1"), help="open loop with a voltage reference on this actuator only, the other at 0 V (the identification chirps of ch. 5.2)")
    s.add_argument("--out", help="write the run as a recording (CSV, recording format v1): t [s], u0,u1 [V], y0,y1 [µm], ve0,ve1 [V], r [µm]")
    s.add_argument("--overwrite", action="store_true", help="allow --out, --json and --plot to replace existing files (never an input)")
    s.add_argument("--json", help="write the metrics (nm, V, counts) as JSON")
    s.add_argument("--plot", help="write a tracking/error plot (PNG)")
    s.set_defaults(func=cmd_simulate)

    e = sub.add_parser("evaluate", help="reproduce the thesis's chapter 7 on the twin",
                       description="Run the thesis configurations (none, lin, lin_sync) at the stair and 30/60/100 Hz with Table 7-1 gains and compare with Tables 7-2…7-13 (edge path B; errors in nm).")
    e.add_argument("--baseline", default="thesis", help="controller to evaluate: thesis (the full chapter-7 reproduction, default), plain_pi, simple_linearization (Wu et al.), inverse_preisach (inverse-Preisach feed-forward), master_slave, charge_feedback (Chen et al.), inverse_prandtl / inverse_prandtl_pi (Qin et al.'s inverse Prandtl-Ishlinskii, without / with the outer PI), master_command (no sync unit), koren_ccc (Koren's cross-coupled controller), robust_ccc (the integrator sync C = k/s), yi_dob (Yi et al.'s DOB hysteresis observer, with its 0.5 µm sines at 1/10/100 Hz), shih_fuzzy (adaptive fuzzy sync), liu_observer (Liu et al.'s hybrid hysteresis observer + Preisach estimator), or all (every baseline side by side with the thesis's comparison figures 7-23/24, 7-29/30, 7-35/36, then a second table: every method of --tuned tuned with the same budget, and whether the thesis's method, tuned, is lowest); docs/BASELINES.md")
    e.add_argument("--params", help="twin parameter file (.toml or .json)")
    e.add_argument("--tuned", help="with --baseline all: a piezo-lab-tuned-methods/1 file (piezo-lab tune --method all) "
                                   "for the second table, every method tuned with the same budget (default: the shipped "
                                   "baselines/data/tuned_methods.json)")
    e.add_argument("--no-tuned", action="store_true", help="with --baseline all: the published-gains table only")
    e.add_argument("--seeds", type=_seeds, default=[0, 1, 2], help="noise seeds, comma separated; metrics are averaged (default 0,1,2)")
    e.add_argument("--duration", type=duration, default=1.0, help="length of each sine run [s] (the first 0.1 s are not scored; default 1.0)")
    e.add_argument("--sync-mode", choices=("stage2", "both"), default="stage2", help="sync reading (default stage2, Fig. 6-9)")
    e.add_argument("--json", help="write results and the thesis's numbers as JSON")
    e.add_argument("--plots", help="directory for PNG plots (tracking and error per reference; u_ctrl vs u_remain before/after linearization)")
    e.add_argument("--overwrite", action="store_true", help="allow --json to replace an existing file")
    e.set_defaults(func=cmd_evaluate)

    st = sub.add_parser("stability", help="nominal stability, small-gain test and margins of a gain set",
                        description="Linear analysis of the full dual-axis loop at 5 kHz: closed-loop poles, the small-gain test of eqs. 6.13-6.14 (derived from Fig. 6-12, docs/STABILITY.md) and gain/phase margins per loop.")
    st.add_argument("--gains", help="JSON file with gains (kp [V/µm], ki [V/µm/tick], beta_f, k_a0, k_a1, beta_f1, sync_kp [V/µm], sync_ki [V/µm/tick], compensation, sync_mode); default: Table 7-1 at 30 Hz")
    st.add_argument("--params", help="twin parameter file (.toml or .json)")
    st.add_argument("--sync-mode", choices=("stage2", "both", "off"), default="stage2", help="sync reading when --gains is not given")
    st.add_argument("--weight", type=positive, default=0.66, help="uncertainty weight W [V/V], on the thesis's observer scale (ψ = 0.66); default 0.66")
    st.add_argument("--thesis-table", action="store_true", help="print the full table for the thesis gains in every reading")
    st.add_argument("--json", help="write the result as JSON (margins with their frequencies: outer/sync "
                    "f_phase_crossover_hz for GM, f_gain_crossover_hz for PM, every crossover [Hz])")
    st.add_argument("--plots", help="directory for two PNG figures: stability_bode.png (|L| [dB] and phase [deg] of "
                    "the outer and sync loops against frequency [Hz] up to Nyquist, 2.5 kHz, margins marked) and "
                    "stability_sigma.png (σ̄(M) against frequency [Hz], ‖M‖∞ and the small-gain bound 1 marked)")
    st.add_argument("--overwrite", action="store_true", help="allow --json to replace an existing file")
    st.set_defaults(func=cmd_stability)

    i = sub.add_parser("identify", help="identify twin parameters from recordings (T_em, Preisach, cross-coupled plant)",
                       description="The thesis's identification on recordings in the recording format: T_em from a slow ramp (eq. 4.12), the E(α,α)=0 polynomial Preisach model from a zigzag (eqs. 5.2-5.6), the 2x2 plant from one-axis chirps by N4SID (eqs. 5.15-5.22). With all four recordings the V_e row, the extra loop delay, the amplifier bandwidth, the stacks per actuator, T_em and Γ are estimated from the data first and reported (docs/IDENTIFICATION.md). Writes a parameter set the twin loads.")
    i.add_argument("--ramp", help="slow-ramp recording (u0 [V], y0 [µm], ve0 [V])")
    i.add_argument("--zigzag", help="zigzag recording with nested reversals (Fig. 5-1)")
    i.add_argument("--chirp0", help="chirp recording with actuator 0 driven, actuator 1 at 0 V")
    i.add_argument("--chirp1", help="chirp recording with actuator 1 driven, actuator 0 at 0 V")
    i.add_argument("--mapping", help="column mapping for foreign files, e.g. 't=time,u0=voltage*0.1,y0=disp'")
    i.add_argument("--gamma", help="stiffness Γ [N/µm] for eq. 4.12, or 'twin' for the value the twin's G implies; with all four recordings Γ is estimated and a given value is checked against it (default: not checked)")
    i.add_argument("--n-parallel", default="auto", help="with all four recordings: stacks per actuator, or 'auto' (default: the T_em prior of docs/IDENTIFICATION.md)")
    i.add_argument("--ve-row", default="auto", help="with all four recordings: row of the V_e reading, 'same' (the row of its command), 'next' (one row later, the thesis's loop) or 'auto' (estimated, default)")
    i.add_argument("--extra-delay", default="auto", help="with all four recordings: loop delay beyond G's one sample [samples], or 'auto' (estimated, default)")
    i.add_argument("--report", help="with all four recordings: write the identification report (alignment, topology, Γ, fits, replay) as JSON")
    i.add_argument("--thesis-only", action="store_true", help="with all four recordings: the thesis's steps only (assumed alignment, --gamma for eq. 4.12), as before")
    i.add_argument("--params", help="known constants (c_e [µF], c_p [µF], amplifier gain) as a parameter file")
    i.add_argument("--loop", help="a one-axis recording with displacement only (u0 [V], y0 [µm], no charge channel, e.g. shared/data/real): fit the displacement Preisach model y = F(u) with E(α,α)=0, report the loop error on a held-out part and what the residual holds (drift, rate, period-locked, noise); docs/REAL_DATA.md")
    i.add_argument("--validate", help="with --loop: a second recording to predict with the fitted model")
    i.add_argument("--lag", default="auto", help="with --loop: samples by which y lags u, or 'auto' (chosen on the training part; default)")
    i.add_argument("--train-fraction", type=float, default=0.7, help="with --loop: share of the samples after the first global maximum that are fitted (default 0.7)")
    i.add_argument("--sample-rate", type=positive, help="sampling rate [Hz] of the recordings; generates t for files without a time column")
    i.add_argument("--no-header", action="store_true", help="text recordings without a header row (columns are col0, col1, …)")
    i.add_argument("--t-rtol", type=positive, default=1e-6, help="tolerance on the time step relative to 1/sample rate (default 1e-6, the format's; loosen for lab files with jittery stamps)")
    i.add_argument("--y-unit", default="µm", help="with --loop: unit of y for the report (default µm; 'raw' for an unscaled sensor)")
    i.add_argument("--plots", help="directory for PNG plots: with chirps, identify_fit.png (the N4SID fit beside the chirp "
                   "data: measured and model y [µm] against t [s], empirical and model frequency response [dB, deg] "
                   "against f [Hz], fit %% in each title); with --loop, the loop / residual plot")
    i.add_argument("--json", help="with --loop: write the fit and residual breakdown as JSON")
    i.add_argument("--out", help="write the identified parameter set (.toml or .json)")
    i.add_argument("--overwrite", action="store_true", help="allow --out and --json to replace existing files (never an input)")
    i.set_defaults(func=cmd_identify)

    b = sub.add_parser("bench", help="measure the kernel's speed against the plain-Python reference",
                       description="Closed-loop ticks/s of the kernel and of the plain-Python reference (same process), Preisach samples/s, batched 64-stage ticks/s, peak memory of a 10 s episode [MB].")
    b.add_argument("--json", help="write the measurements as JSON")
    b.add_argument("--overwrite", action="store_true", help="allow --json to replace an existing file")
    b.add_argument("--quick", action="store_true", help="short runs (smoke test), numbers less precise")
    b.add_argument("--no-fail", action="store_true", help="exit 0 even if a speed target is missed")
    b.add_argument("--repeat", type=positive_int, default=None,
                   help="runs per figure, the shortest kept (default 10; 2 with --quick)")
    b.set_defaults(func=cmd_bench)
    for modname in EXTENSIONS:
        _register_extension(modname, sub)
    for p in {id(p): p for p in sub.choices.values()}.values():
        _add_verbosity(p, global_options=False)
    return ap


#: what -v and -q set: the level of the ``piezo_env`` loggers (piezo_env/logs.py)
VERBOSITY = ((("-v", "--verbose"), logging.DEBUG, "debug lines too (what each step did, with the time)"),
             (("-q", "--quiet"), logging.WARNING, "warnings and errors only: no progress, no status lines "
                                                  "(results still go to stdout)"))


def _add_verbosity(p, global_options: bool) -> None:
    """-v/-q before the subcommand (``piezo-lab -q evaluate``) and after it (``piezo-lab evaluate -q``).
    A subcommand's parser gets them with default SUPPRESS, so that it does not reset what was given
    before it; a subcommand with an option of the same name keeps its own (``train --quiet``)."""
    for flags, level, text in VERBOSITY:
        kw = dict(dest="log_level", action="store_const", const=level, help=text)
        try:
            if global_options:
                p.add_argument(*flags, default=None, **kw)
            else:
                p.add_argument(*flags, default=argparse.SUPPRESS, **kw)
        except argparse.ArgumentError:   # the subcommand has its own -q or --quiet
            pass


#: the subcommands in their own modules of this package (the application room, above every room they
#: drive: the tuners, the hardware, the diagnosis). Each has ``register(sub)`` that adds its parsers,
#: importing nothing heavy (a command imports its dependencies when it runs, so ``tune`` without the
#: [tune] extra says which extra to install); each takes only :mod:`piezo_env.cli.kit` of the rest.
EXTENSIONS = ("piezo_env.cli.tune", "piezo_env.cli.train", "piezo_env.cli.hardware", "piezo_env.cli.diagnose")


def _register_extension(modname: str, sub) -> None:
    import importlib

    try:
        mod = importlib.import_module(modname)
    except ModuleNotFoundError as e:
        if e.name is not None and modname.startswith(e.name):
            return  # that part of the lab is not installed in this checkout
        raise
    mod.register(sub)


def error_line(err: BaseException) -> str:
    """One line for an error that ends a command: the lab's own message, or the I/O error with its
    path once (the message of a :class:`PiezoLabError` names its path already)."""
    if isinstance(err, PiezoLabError):
        return str(err)
    if isinstance(err, OSError):
        name = err.filename if err.filename is not None else ""
        what = err.strerror or str(err)
        if isinstance(err, (ConnectionError, TimeoutError)):
            what = f"connection lost ({what})"
        return f"{name}: {what}" if name else what
    if isinstance(err, UnicodeDecodeError):
        return f"not UTF-8 text ({err.reason} at byte {err.start})"
    if isinstance(err, json.JSONDecodeError):
        return f"invalid JSON: {err}"
    if isinstance(err, RecursionError):
        return "input nested too deeply (deeper than Python's recursion limit): not a file this lab writes"
    if isinstance(err, MemoryError):
        return "out of memory: an input asks for more samples or a larger table than this machine holds"
    return f"{type(err).__name__}: {err}"


#: the errors every subcommand turns into one line and exit code 2 (the lab's own, and the
#: known I/O errors of a hostile or broken input); anything else is a bug and keeps its traceback
CLEAN_ERRORS = (PiezoLabError, OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError, MemoryError)

#: the exit codes of every command (README.md's "Exit codes" tables are checked against these two
#: dicts by tests/test_progress.py)
EXIT_CODES = {
    0: {"short": "success", "meaning": "success"},
    1: {"short": "ran, but the result failed its check",
        "meaning": "the command ran, but its result failed its check (the commands below)"},
    2: {"short": "bad usage or input, or a missing extra",
        "meaning": "bad usage (argparse prints the usage and the error), bad input or a missing optional extra "
                   "(one line `piezo-lab <cmd>: error: ...` on stderr)"},
    130: {"short": "interrupted", "meaning": "interrupted (Ctrl-C): one line `piezo-lab <cmd>: interrupted` on stderr"},
}
#: the commands that exit 1, and when; every other command exits 0 whatever its output reports
#: (evaluate, compare, tune, diagnose, identify, export, calibrate, train, rl-export)
EXIT_1 = {
    "simulate": "the run diverged, or the gains are nominally unstable (`UNSTABLE`), or the outputs sat at a "
                "limit on more than 1 % of the ticks (`SATURATED`)",
    "stability": "the gains are not certified robustly stable (nominally unstable, or ‖M‖∞ ≥ 1: `NOT certified`)",
    "bench": "a speed target is missed (with `--no-fail`: 0)",
    "run": "the run did not complete (the safety layer stopped it, or refused unstable gains); with `--table`: "
           "any of its references",
    "record": "the recording did not complete (the safety layer stopped it)",
}


def exit_code_tables() -> str:
    """:data:`EXIT_CODES` and :data:`EXIT_1` as the two Markdown tables of README.md (which must
    hold them verbatim: tests/test_progress.py)."""
    rows = ["| code | meaning |", "|---|---|"] + [f"| {k} | {v['meaning']} |" for k, v in EXIT_CODES.items()]
    rows += ["", "| command | exits 1 when |", "|---|---|"] + [f"| `{k}` | {v} |" for k, v in EXIT_1.items()]
    return "\n".join(rows)


def main(argv=None) -> int:
    from ..logs import configure

    ap = build_parser()
    a = ap.parse_args(argv)
    configure(a.log_level if a.log_level is not None else logging.INFO)
    try:
        return a.func(a)
    except CLEAN_ERRORS as err:  # every error the lab raises on purpose (errors.py), and I/O errors
        print(f"piezo-lab {a.cmd}: error: {error_line(err)}", file=sys.stderr)
        return 2
    except ImportError as err:  # a module of an optional extra (tune, rl, io, ...) is not installed
        from ..extras import missing_extra_message

        msg = missing_extra_message(err)
        if msg is None:
            raise
        print(f"piezo-lab {a.cmd}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: one line, no traceback, the shell's code for SIGINT
        print(f"piezo-lab {a.cmd}: interrupted", file=sys.stderr)
        return 130

