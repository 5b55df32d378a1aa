"""``piezo-lab diagnose``: sim-to-real mismatch diagnosis of an open-loop recording (light import)."""

from __future__ import annotations

from .kit import positive


def register(sub) -> None:
    d = sub.add_parser(
        "diagnose",
        help="locate and name the twin-recording mismatch of an open-loop recording (docs/DIAGNOSIS.md)",
        description="Calibrate the nominal twin on the first part of an open-loop recording (u0 [V] -> y0 [µm], "
                    "optionally u1/y1 and ve0 [V]), test the residual (Ljung-Box, prewhitened cross-correlation, "
                    "coherence, ARX error model, bins with Holm control), fit the catalogue of candidate physics "
                    "(creep, rate_dependent_hysteresis, delay, amplifier_bandwidth, slew_limit, resonance, "
                    "thermal_drift, charge_leakage, cross_coupling, saturation, sensor_nonlinearity, quantization) "
                    "and score each by held-out NRMSE and ΔBIC. See docs/DIAGNOSIS.md.")
    d.add_argument("recording", nargs="?", default=None,
                   help="recording file (CSV/Parquet/HDF5/NPZ/MAT in the recording format, or any table with --map); "
                        "or give --fit A --test B")
    d.add_argument("--params", default=None, help="nominal twin parameters (.toml/.json); default: the calibrated "
                                                  "defaults")
    d.add_argument("--json", default=None, help="write the piezo-lab-diagnosis/1 JSON here (exactly the schema; "
                                                "--report DIR also writes diagnosis_full.json with every test and "
                                                "candidate)")
    d.add_argument("--report", default=None, help="write the Markdown report and PNG plots into this directory")
    d.add_argument("--map", default=None, help="column mapping with scale factors, e.g. 't=col1,u0=col3*0.1,y0=col2' "
                                               "(u in DAQ volts, y in µm, t in s)")
    d.add_argument("--no-header", action="store_true", help="the text file has no header row (columns col0, col1, …)")
    d.add_argument("--overwrite", action="store_true", help="allow --json and --params-out to replace existing "
                                                            "files (never the recording or --params)")
    d.add_argument("--sample-rate", type=positive, default=None, help="sample rate [Hz] when the file has no t column "
                                                                   "or states none")
    d.add_argument("--t-rtol", type=positive, default=None, help="tolerance on each time step relative to 1/sample "
                                                              "rate (default the format's 1e-6; loosen for lab files)")
    d.add_argument("--train-frac", type=_fraction, default=0.65, help="fraction of the recording (from its start) "
                                                                  "used for fitting; the rest is held out "
                                                                  "(default 0.65)")
    d.add_argument("--params-out", default=None, help="write the nominal twin with the findings' effects.* "
                                                      "parameters set (.toml/.json), loadable by Simulator/env")
    d.add_argument("--fine", dest="quick", action="store_false",
                   help="finer candidate grids: slower (a 60 s two-axis recording takes ~75-80 s instead of ~40 s), "
                        "parameters a little more precise. Default: the coarser grids that the proof on concealed "
                        "effects (scripts/prove_diagnosis.py --quick, docs/DIAGNOSIS.md) was measured with")
    d.add_argument("--quick", dest="quick", action="store_true", help="the coarser grids (the default; kept for scripts)")
    d.set_defaults(quick=True)
    d.add_argument("--identify-from", default=None, nargs="+", metavar="DIR_OR_FILES",
                   help="identify the twin first from the stage's own identification recordings (a directory or "
                        "files: ramp, zigzag, chirp0/chirp1 by name, or one broadband recording), then diagnose "
                        "against it (replaces --params as the nominal; --params gives the known constants)")
    d.add_argument("--identified-out", default=None, help="with --identify-from: write the identified twin here "
                                                          "(.toml/.json)")
    d.add_argument("--fit", default=None, metavar="A", help="fit on all of recording A (with --test B)")
    d.add_argument("--test", default=None, metavar="B", help="explain recording B with the model fitted on the "
                                                             "recording (or --fit A): the held-out part is B")
    d.add_argument("--split", choices=("interleaved", "head"), default="interleaved",
                   help="held-out rows: interleaved blocks (default; they test inside the training coverage) or "
                        "the last part (head: the first --train-frac trains)")
    d.add_argument("--no-plant", dest="plant", action="store_false",
                   help="do not re-identify the linear dynamics (plant_dynamics) before the catalogue")
    d.set_defaults(func=cmd_diagnose)


def _fraction(text: str) -> float:
    import argparse

    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a fraction strictly between 0 and 1")
    return v


def cmd_diagnose(a) -> int:
    import json
    from pathlib import Path

    from .kit import CliError, check_magnitudes, check_outputs, with_path
    from ..logs import get_logger
    from ..params import ParameterError, TwinParams
    from ..progress import Progress
    from ..recording import RecordingError, read_recording
    from ..diagnosis import DiagnosisError, diagnose
    from ..diagnosis.report import to_json, write_report

    log = get_logger("piezo_env.cli.diagnose")
    check_outputs(a, ("--json", a.json), ("--params-out", a.params_out), ("--report", a.report, True),
                  ("--identified-out", getattr(a, "identified_out", None)),
                  inputs=(a.recording, a.params, getattr(a, "fit", None), getattr(a, "test", None)))
    if a.params_out and Path(a.params_out).suffix not in (".toml", ".json"):
        raise CliError(f"--params-out {a.params_out}: use a .toml or .json file name")
    try:
        params = TwinParams.load(a.params) if a.params else None
    except ParameterError as e:
        raise CliError(with_path(f"--params {a.params}", e)) from None
    kw = {}
    if a.t_rtol is not None:
        kw["t_rtol"] = a.t_rtol
    if a.fit and a.recording and a.fit != a.recording:
        raise CliError(f"give the fitting recording once: {a.recording} and --fit {a.fit}")
    a.recording = a.recording or a.fit
    if not a.recording:
        raise CliError("diagnose needs a recording (or --fit A --test B)")
    if a.fit and not a.test:
        raise CliError("--fit A needs --test B (without --test, give the recording alone)")
    try:
        rec = read_recording(a.recording, mapping=a.map, header=not a.no_header, sample_rate_hz=a.sample_rate, **kw)
    except (RecordingError, FileNotFoundError) as e:
        raise CliError(with_path(a.recording, e)) from None
    check_magnitudes(rec, a.recording, "--map")
    test = None
    if a.test:
        try:
            test = read_recording(a.test, mapping=a.map, header=not a.no_header, sample_rate_hz=a.sample_rate, **kw)
        except (RecordingError, FileNotFoundError) as e:
            raise CliError(with_path(a.test, e)) from None
        check_magnitudes(test, a.test, "--map")
    if a.identify_from:
        from ..identify import IdentificationError
        from ..diagnosis.identified import identify_twin, load_identification

        try:
            params, id_summary = identify_twin(load_identification(a.identify_from, **kw), params)
        except (DiagnosisError, IdentificationError, ParameterError) as e:
            raise CliError(f"--identify-from: {e}") from None
        log.info("identified twin: " + "; ".join(f"{k}: {v if isinstance(v, (str, int)) else 'ok'}"
                                                 for k, v in id_summary["steps"].items()))
        if a.identified_out:
            params.save(a.identified_out, overwrite=a.overwrite)
            log.info(f"identified twin written to {a.identified_out}")
    try:
        with Progress(0, "diagnose", unit="step") as bar:
            res = diagnose(rec, params, train_frac=a.train_frac, quick=a.quick, split=a.split, test=test,
                           plant=a.plant, progress=bar.report)
    except DiagnosisError as e:
        raise CliError(with_path(a.recording, e)) from None
    js = to_json(res)
    full = to_json(res, full=True)
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(js, indent=2) + "\n")
        log.info(f"JSON written to {a.json}")
    if a.params_out:
        try:
            Path(a.params_out).parent.mkdir(parents=True, exist_ok=True)
            TwinParams({**(params or TwinParams()).as_dict(), **full["effects"]}).save(a.params_out, overwrite=a.overwrite)
        except ParameterError as e:
            raise CliError(f"--params-out: {e}") from None
        log.info(f"twin with effects written to {a.params_out}")
    if a.report:
        p = write_report(res, a.report)
        (Path(a.report) / "diagnosis_full.json").write_text(json.dumps(to_json(res, full=True), indent=2) + "\n")
        log.info(f"report written to {p}")
    n = js["nominal"]
    print(f"nominal NRMSE train {n['nrmse_train']:.4g}, test {n['nrmse_test']:.4g}; "
          f"with findings test {full['final']['nrmse_test']:.4g}")
    for f in js["findings"]:
        print(f"  {f['effect']}: {f['parameters']}  test NRMSE {f['nrmse_test_before']:.4g} -> "
              f"{f['nrmse_test_after']:.4g}, ΔBIC {f['delta_bic']:.4g}")
    cov = full.get("coverage", {})
    print(f"held-out part: {full['recording']['split']} split, {full['recording']['test_samples']} samples, coverage "
          + ("holds" if cov.get("ok", True) else f"does NOT hold ({cov.get('reason', '')})"))
    print("verdict: " + ", ".join(js["verdict"]) + (f"  ({full['reason']})" if full.get("reason") else ""))
    return 0
