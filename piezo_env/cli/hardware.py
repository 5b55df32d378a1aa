"""``piezo-lab run``: the controller in real time on a backend (twin, emulator, NI-DAQmx).

Registered by ``piezo_env/cli/app.py`` (EXTENSIONS). Light at import: everything heavy is
imported inside :func:`cmd_run`.
"""

from __future__ import annotations

import argparse

from .kit import CliError, check_outputs, duration, jsonable, seed
from ..logs import get_logger

log = get_logger("piezo_env.cli.hardware")


def _pair(text: str, what: str) -> tuple[str, str]:
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise argparse.ArgumentTypeError(f"{what} {text!r}: expected two channel names separated by a comma")
    return parts[0], parts[1]


def _floats2(text: str) -> tuple[float, float]:
    try:
        v = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or two numbers separated by a comma") from None
    if len(v) == 1:
        v = (v[0], v[0])
    if len(v) != 2:
        raise argparse.ArgumentTypeError(f"{text!r}: expected one or two numbers")
    return v


#: the ratings of the thesis's rig (ch. 2): a limit beyond one of them needs --i-know
RATINGS = {
    "mechanics.travel_um": (16.0, "µm", "x/y travel of the flexure stage (ch. 2.1)"),
    "sensing.daq_range_v": (10.0, "V", "±10 V span of the NI PCI-6229 (ch. 2.3)"),
    "amplifier.v_max": (120.0, "V", "E-663 output −20 … 120 V (ch. 2.3)"),
}


def beyond_ratings(params, y_limit_um=None) -> list[str]:
    """The limits (parameter file or --y-limit) that lie beyond the rig's ratings, one text each."""
    out = []
    for k, (rating, unit, why) in RATINGS.items():
        if params[k] > rating:
            out.append(f"{k} = {params[k]:g} {unit} > {rating:g} {unit}, the {why}")
    if params["amplifier.v_min"] < -20.0:
        out.append(f"amplifier.v_min = {params['amplifier.v_min']:g} V < -20 V, the E-663 output range (ch. 2.3)")
    if y_limit_um is not None and y_limit_um > RATINGS["mechanics.travel_um"][0]:
        out.append(f"--y-limit {y_limit_um:g} µm > 16 µm, the travel of the stage (ch. 2.1)")
    return out


def _bounded(lo, hi, what, unit, kind=float):
    def conv(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
        if not (v == v and lo <= v <= hi):
            raise argparse.ArgumentTypeError(f"{text!r}: {what} must be in [{lo:g}, {hi:g}] {unit}")
        return v
    return conv


def _safety(a, params):
    from ..hardware.safety import SafetyConfig

    try:
        return SafetyConfig.from_params(params, ramp_time_s=a.ramp_ms * 1e-3, watchdog_periods=a.watchdog,
                                        **({"y_limit_um": a.y_limit} if a.y_limit is not None else {}),
                                        slew_v_per_ms=a.slew, oscillation=not a.no_oscillation_stop)
    except ValueError as e:
        raise CliError(str(e)) from None


def _make_backend(a, sim, n_ticks):
    """The backend of ``--backend`` (a ``ConfigurationError`` names a bad ``--stage``)."""
    if a.stage is not None and a.backend not in ("emulator", "foreign"):
        raise CliError(f"--stage {a.stage}: a stage is emulated by --backend emulator or foreign, not {a.backend}")
    if a.backend == "foreign" and a.stage is None:
        raise CliError("--backend foreign needs --stage foreign:SEED[:key=value,...] (docs/FOREIGN.md)")
    if a.backend == "sim":
        from ..hardware.sim_backend import SimBackend

        return SimBackend(sim, seed=a.seed, n_ticks=n_ticks, realtime=a.realtime)
    if a.backend == "foreign":
        from ..hardware.foreign_backend import ForeignBackend

        return ForeignBackend(a.stage, seed=a.seed)
    if a.backend == "emulator":
        from ..hardware.emulator import EmulatorBackend

        return EmulatorBackend(sim.params, seed=a.seed, n_ticks=n_ticks, mode=a.clock, sim=sim,
                               rt_priority=a.rt_priority, stage=a.stage, watchdog_periods=a.watchdog)
    from ..hardware.nidaq import NidaqBackend, make_sensor

    if a.sensor == "analog":
        sensor = make_sensor("analog", channels=a.position_channels or ("ai2", "ai3"),
                             scale_um_per_v=a.sensor_scale or (1.6, 1.6))
    elif a.sensor == "encoder":
        sensor = make_sensor("encoder", counters=a.position_channels or ("ctr0", "ctr1"),
                             um_per_count=(a.sensor_scale or (3e-4, 3e-4))[0])
    else:
        sensor = make_sensor("n1231a", board=a.n1231a_board)
    return NidaqBackend(a.device, a.ao, a.ai, sensor)


def _setup(a):
    from piezo_env.params import TwinParams
    from piezo_env.simulator import Simulator

    from ..hardware.pacing import set_realtime_priority

    params = TwinParams.load(a.params) if a.params else TwinParams()
    beyond = beyond_ratings(params, a.y_limit)
    if beyond and not a.i_know:
        raise CliError("limits beyond the hardware's ratings: " + "; ".join(beyond) + ". Pass --i-know to run with them "
                   "(the recording's metadata then says so)")
    for b in beyond:
        log.warning(f"{b} (--i-know)")
    a._beyond = beyond
    if a.rt_priority is not None and not 1 <= a.rt_priority <= 99:
        raise CliError(f"--rt-priority {a.rt_priority}: must be 1..99 (SCHED_FIFO)")
    sched = set_realtime_priority(a.rt_priority)
    return params, Simulator(params), sched


def _check_out(a, *outputs):
    """The output rule (``piezo_env.cli.kit.check_outputs``: an existing file only with --overwrite, never an
    input) for ``(option, path)`` pairs; recordings are CSV."""
    from pathlib import Path

    for what, path in outputs:
        if path and what != "--json" and Path(path).suffix != ".csv":
            raise CliError(f"{what} {path}: the real-time recorder writes CSV (.csv)")
    check_outputs(a, *outputs, inputs=(a.params, getattr(a, "gains", None), getattr(a, "table", None)))


def _run_on_backend(a, sim, ref, gains, safety, record=None, drive_axis=None, meta=None):
    from ..hardware.backend import HardwareError
    from ..hardware.realtime import run

    if getattr(a, "_beyond", None):
        meta = {**(meta or {}), "limits_beyond_ratings": " | ".join(a._beyond)}
    try:
        backend = _make_backend(a, sim, ref.n)
        return run(backend, ref, gains, sim=sim, safety=safety, overrun=a.overrun, record=record,
                   overwrite=a.overwrite, close_backend=True, drive_axis=drive_axis, meta=meta, seed=a.seed)
    except (HardwareError, FileExistsError) as e:
        raise CliError(f"{type(e).__name__}: {e}") from None


def _fmt(x):
    import math

    return "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"


def _print_run(a, ref, res, sched, fs):
    m, t = res.metrics, res.timing
    f = _fmt
    print(f"backend {a.backend}{' ' + a.stage if a.stage else ''}, reference {ref.name}, {t['ticks']} ticks "
          f"({t['ticks'] / fs:.2f} s) in {t['wall_s']:.2f} s wall")
    print(f"ended: {res.reason.value} ({res.message}); loop scheduler: {sched}")
    print(f"error std [nm]: path A {f(m['error_std_nm']['a'])}, path B {f(m['error_std_nm']['b'])}; "
          f"sync std {f(m['sync_std_nm'])} nm; effort rms [V] {f(m['effort_rms_v']['u0'])}, {f(m['effort_rms_v']['u1'])}")
    print(f"counts: {m['counts']}; safety: {m['safety']}")
    print(f"timing: late {t['late']} ({t['late_per_s']:.1f}/s), missed {t['missed']}, latency max "
          f"{f(t.get('latency_max_us'))} µs (p99 {f(t.get('latency_p99_us'))} µs), period jitter std "
          f"{f(t.get('jitter_std_us'))} µs, max {f(t.get('jitter_max_us'))} µs")
    if res.recording:
        print(f"recording: {res.recording}")


def _write_json(path, obj):
    import json
    from pathlib import Path


    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(jsonable(obj), indent=2, allow_nan=True) + "\n")


def cmd_run(a) -> int:

    from piezo_env import references
    from piezo_env.control.gains import GainError, Gains

    params, sim, sched = _setup(a)
    if a.table:
        return _run_table(a, params, sim, sched)
    try:
        ref = references.by_name(a.reference, a.duration)
    except ValueError as e:
        raise CliError(f"--reference {a.reference!r}: {e}") from None
    if a.gains:
        from piezo_env.files import read_json_object

        d = read_json_object(a.gains, "--gains")
        try:
            gains = Gains.from_dict(d)
        except (GainError, TypeError) as e:
            raise CliError(f"--gains {a.gains}: {e}") from None
    elif ref.kind == "position":
        from baselines.thesis import nearest_reference, thesis_gains

        row = "stair" if a.reference == "stair" else nearest_reference(ref.freq_hz) if ref.freq_hz else "sine30"
        gains = thesis_gains(row, "lin_sync")
    else:
        gains = Gains()
    _check_out(a, ("--record", a.record), ("--json", a.json))
    safety = _safety(a, params)
    res = _run_on_backend(a, sim, ref, gains, safety, record=a.record)
    _print_run(a, ref, res, sched, params["timing.sample_rate_hz"])
    if a.json:
        _write_json(a.json, {"metrics": res.metrics, "reason": res.reason.value, "message": res.message})
    return 0 if res.ok else 1


def table_references(table, names=None, duration_s: float = 1.0):
    """The references a gain table is verified on: ``names`` (``--reference``, comma separated), or one per
    row: ``stair`` for a row at ≤ 1 Hz (the shipped BO/RL tables tune their 1 Hz row on the stair),
    ``sine<f>`` for the others."""
    from piezo_env import references

    if names:
        out = []
        for n in (x.strip() for x in names.split(",") if x.strip()):
            try:
                ref = references.by_name(n, duration_s)
            except ValueError as e:
                raise CliError(f"--reference {n!r}: {e}") from None
            if ref.kind != "position":
                raise CliError(f"--reference {n}: a gain table runs closed loop; {n} is an open-loop voltage signal")
            out.append(ref)
        return out
    return [references.stair() if f <= 1.0 else references.sine(f, duration_s) for f in table.breakpoints_hz]


def _run_table(a, params, sim, sched) -> int:
    """``run --table``: every reference of the table on the backend, against the twin's prediction."""
    import math

    from tuners.gaintable import GainTable, GainTableError

    try:
        table = GainTable.load(a.table, params=params, check_stability=False)
    except GainTableError as e:
        raise CliError(str(e)) from None
    if a.gains:
        raise CliError("--table and --gains: give one of them")
    if a.record:
        raise CliError("--record records one run; with --table use --record-dir")
    refs = table_references(table, a.reference if a.reference_given else None, a.duration)
    if a.record_dir:
        from pathlib import Path

        _check_out(a, *(("--record-dir", str(Path(a.record_dir) / f"{ref.name}.csv")) for ref in refs),
                   ("--json", a.json))
    else:
        _check_out(a, ("--json", a.json))
    safety = _safety(a, params)
    rows = []
    for ref in refs:
        g = table.gains_at(ref.freq_hz)
        rec = None
        if a.record_dir:
            from pathlib import Path

            rec = str(Path(a.record_dir) / f"{ref.name}.csv")
        res = _run_on_backend(a, sim, ref, g, safety, record=rec, meta={"gain_table": str(a.table)})
        pred = sim.run(ref, g, seed=a.seed).metrics
        m = res.metrics

        def trio(mm):
            return {"a": mm["error_std_nm"]["a"], "b": mm["error_std_nm"]["b"], "sync": mm["sync_std_nm"]}

        meas, twin = trio(m), trio(pred)
        ratio = {k: (meas[k] / twin[k] if twin[k] and math.isfinite(twin[k]) and meas[k] == meas[k] else math.nan)
                 for k in meas}
        rows.append({"reference": ref.name, "freq_hz": ref.freq_hz, "gains": g.as_dict(), "reason": res.reason.value,
                     "message": res.message, "stop_tick": m["stop_tick"] if not res.ok else None,
                     "measured_std_nm": meas, "predicted_std_nm": twin, "ratio": ratio,
                     "twin_diverged": bool(pred["diverged"]), "recording": str(res.recording) if res.recording else None})
    f = _fmt
    print(f"gain table {a.table} ({table.provenance.get('tuner')}, {len(table)} rows) on backend {a.backend}"
          f"{' ' + a.stage if a.stage else ''}, seed {a.seed}; predicted = the twin ({params.digest()}), same gains "
          f"and noise seed")
    print(f"{'reference':10s} {'ended':14s} | {'measured std [nm]: A':>20s} {'B':>8s} {'sync':>8s} | "
          f"{'predicted A':>11s} {'B':>8s} {'sync':>8s} | {'ratio A':>7s} {'B':>6s} {'sync':>6s}")
    for r in rows:
        ms, ps, q = r["measured_std_nm"], r["predicted_std_nm"], r["ratio"]
        print(f"{r['reference']:10s} {r['reason']:14s} | {f(ms['a']):>20s} {f(ms['b']):>8s} {f(ms['sync']):>8s} | "
              f"{f(ps['a']):>11s} {f(ps['b']):>8s} {f(ps['sync']):>8s} | {f(q['a']):>7s} {f(q['b']):>6s} "
              f"{f(q['sync']):>6s}")
    for r in rows:
        if r["reason"] != "completed":
            print(f"  {r['reference']}: {r['message']}")
    if a.json:
        _write_json(a.json, {"table": str(a.table), "backend": a.backend, "stage": a.stage, "seed": a.seed,
                             "params_digest": params.digest(), "provenance": table.provenance, "runs": rows})
        log.info(f"verify report written to {a.json}")
    return 0 if all(r["reason"] == "completed" for r in rows) else 1


RECORD_SIGNALS = ("ramp", "zigzag", "chirp")


def cmd_record(a) -> int:
    """``piezo-lab record``: one identification recording, open loop, one actuator driven."""
    from piezo_env import references
    from piezo_env.control.gains import Gains

    params, sim, sched = _setup(a)
    if a.signal not in RECORD_SIGNALS:
        raise CliError(f"--signal {a.signal!r}: use one of {', '.join(RECORD_SIGNALS)}")
    ref = references.by_name(a.signal)
    _check_out(a, ("--out", a.out), ("--json", a.json))
    safety = _safety(a, params)
    axis = int(a.drive_axis)
    res = _run_on_backend(a, sim, ref, Gains(compensation=False), safety, record=a.out, drive_axis=axis,
                          meta={"signal": a.signal, "excitation": a.signal, "driven_axes": str(axis)})
    t = res.timing
    lim = res.metrics["safety"]
    print(f"backend {a.backend}{' ' + a.stage if a.stage else ''}: {ref.name} on actuator {axis} (the other at 0 V), "
          f"open loop, {t['ticks']} ticks ({t['ticks'] / params['timing.sample_rate_hz']:.2f} s) in {t['wall_s']:.2f} s "
          f"wall; ended: {res.reason.value} ({res.message})")
    if lim.get("slew_limited") or lim.get("range_clamped"):
        print(f"  note: the safety layer shaped the command ({lim}); the recording holds the commands applied")
    print(f"  late {t['late']}, missed {t['missed']}")
    if res.recording:
        log.info(f"recording written to {res.recording}")
    if a.json:
        _write_json(a.json, {"metrics": res.metrics, "reason": res.reason.value, "message": res.message,
                             "signal": a.signal, "drive_axis": axis})
    return 0 if res.ok else 1


#: the identification recordings of ``calibrate``: (file stem, signal, driven actuator)
CALIBRATION_SET = (("ramp", "ramp", 0), ("zigzag", "zigzag", 0), ("chirp0", "chirp", 0), ("chirp1", "chirp", 1))


def cmd_calibrate(a) -> int:
    """``piezo-lab calibrate``: record the identification set on the backend, identify a twin of the stage
    (``identify_stage``), then run the thesis gains on the backend and on the twin (the verify report)."""
    import json
    from pathlib import Path

    from piezo_env import references
    from piezo_env.control.gains import Gains
    from piezo_env.identify.common import IdentificationError
    from piezo_env.identify.stage import format_report, identify_stage
    from piezo_env.recording import read_recording
    from piezo_env.simulator import Simulator

    params, sim, _ = _setup(a)
    out = Path(a.out)
    files = {stem: out / f"{stem}.csv" for stem, _, _ in CALIBRATION_SET}
    _check_out(a, *((f"--out {stem}", str(f)) for stem, f in files.items()))
    check_outputs(a, ("--out twin", str(out / "twin.toml")), ("--out report", str(out / "calibration.json")))
    safety = _safety(a, params)
    a.no_oscillation_stop = True        # open loop: no feedback to oscillate (the detector is off there anyway)
    for stem, signal, axis in CALIBRATION_SET:
        ref = references.by_name(signal)
        res = _run_on_backend(a, sim, ref, Gains(compensation=False), safety, record=str(files[stem]), drive_axis=axis,
                              meta={"signal": signal, "excitation": signal, "driven_axes": str(axis)})
        log.info(f"[{stem}] {ref.name} on actuator {axis}: {res.reason.value} ({res.timing['ticks']} ticks) -> "
                 f"{files[stem]}")
        if not res.ok:
            raise CliError(f"recording {stem} ended {res.reason.value}: {res.message}; nothing identified")
    recs = {stem: read_recording(f) for stem, f in files.items()}
    log.info("identifying the stage (alignment, topology, T_em and Γ, Preisach, 2x2 G) ...")
    from piezo_env.progress import Progress

    try:
        with Progress(0, "identify", unit="step") as bar:
            twin, rep = identify_stage(recs, params=params, progress=bar.report)
    except IdentificationError as e:
        raise CliError(f"{type(e).__name__}: {e}") from None
    print(format_report(rep))
    twin_path = twin.save(out / "twin.toml", overwrite=a.overwrite)
    log.info(f"twin written to {twin_path}")
    report = {"backend": a.backend, "stage": a.stage, "seed": a.seed, "recordings": {k: str(v) for k, v in files.items()},
              "identification": rep, "twin": str(twin_path), "twin_digest": twin.digest(), "verify": []}
    if not a.no_verify:
        # the thesis gains on the stage and on the identified twin, with the controller model the loop runs
        # (the nominal one of --params: the stage's controller is not re-identified here)
        twin_sim = Simulator(twin, controller_coeffs=sim.controller_coeffs)
        from baselines.thesis import thesis_gains

        sa = _safety(argparse.Namespace(**{**vars(a), "no_oscillation_stop": False}), params)
        print(f"{'reference':10s} {'measured std A/B [nm]':>22s} {'twin A/B [nm]':>16s} {'ratio A/B':>11s}")
        for name, row in (("stair", "stair"), ("sine30", "sine30"), ("sine60", "sine60"), ("sine100", "sine100")):
            ref = references.by_name(name, 1.0)
            g = thesis_gains(row, "lin_sync")
            m = _run_on_backend(a, sim, ref, g, sa).metrics
            p = twin_sim.run(ref, g, seed=a.seed).metrics
            ma, mb, pa, pb = m["error_std_nm"]["a"], m["error_std_nm"]["b"], p["error_std_nm"]["a"], p["error_std_nm"]["b"]
            ra, rb = (pa / ma if ma else float("nan")), (pb / mb if mb else float("nan"))
            report["verify"].append({"reference": name, "measured_std_nm": {"a": ma, "b": mb},
                                     "predicted_std_nm": {"a": pa, "b": pb}, "ratio_predicted_measured": {"a": ra, "b": rb},
                                     "within_25pct": bool(abs(ra - 1) <= 0.25 and abs(rb - 1) <= 0.25)})
            print(f"{name:10s} {ma:10.2f} {mb:10.2f} {pa:8.2f} {pb:7.2f} {ra:5.2f} {rb:5.2f}", flush=True)
    (out / "calibration.json").write_text(json.dumps(jsonable(report), indent=2, allow_nan=True) + "\n")
    log.info(f"report written to {out / 'calibration.json'}")
    log.info(f"next: piezo-lab tune --params {twin_path} --batch 24 --delay-uncertainty 1 --min-margin 0.1 "
             f"--out {out / 'table.json'}; then piezo-lab run --backend {a.backend}"
             f"{' --stage ' + a.stage if a.stage else ''} --table {out / 'table.json'}")
    return 0


def _backend_args(p, stage_help):
    p.add_argument("--backend", choices=("sim", "emulator", "foreign", "nidaqmx"), default="sim",
                   help="sim: the twin in this process; emulator: the twin (or --stage) in a separate process behind "
                        "a local socket, paced at 5 kHz; foreign: a foreign stage (--stage) in this process; nidaqmx: "
                        "an NI board (needs the nidaqmx package)")
    p.add_argument("--stage", help=stage_help)
    p.add_argument("--params", help="TwinParams TOML/JSON of the twin (sim/emulator) and of the model used by the "
                                    "stability check and the controller's Preisach model")
    p.add_argument("--seed", type=seed, default=0,
                   help="noise seed of the simulated stage (sim/emulator/foreign), 0 <= seed < 2**63")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file (never an input)")
    p.add_argument("--overrun", choices=("hold", "stop"), default="hold",
                   help="late sample: hold (count it; the output held its last value) or stop (end the run safely)")
    p.add_argument("--realtime", action="store_true", help="sim backend: pace at 5 kHz on the wall clock")
    p.add_argument("--clock", choices=("hold", "wait"), default="hold",
                   help="emulator clock: hold (hardware behaviour) or wait (the plant waits for each command)")
    p.add_argument("--ramp-ms", type=_bounded(0.2, 1000.0, "the ramp", "ms"), default=20.0,
                   help="ramp time to 0 V after a stop [ms], 0.2 … 1000 (after a stop the outputs must reach 0 V "
                        "within a second)")
    p.add_argument("--watchdog", type=_bounded(1, 2**62, "the watchdog", "periods", int), default=250,
                   help="watchdog: longest gap between samples [periods of 200 µs], >= 1 (a huge value switches it off)")
    p.add_argument("--y-limit", type=_bounded(1e-3, 1e6, "--y-limit", "µm"), default=None,
                   help="displacement limit |y| [µm] (default: the travel, 16 µm; above 16 µm needs --i-know)")
    p.add_argument("--slew", type=_bounded(0.0, 1e4, "--slew", "V/ms"), default=5.0,
                   help="command slew-rate limit [V/ms, DAQ side] (0: off)")
    p.add_argument("--i-know", action="store_true",
                   help="accept limits beyond the rig's ratings (--y-limit or a parameter file's travel_um above "
                        "16 µm, daq_range_v above 10 V, amplifier v_max above 120 V or v_min below -20 V); the "
                        "recording's metadata names them")
    p.add_argument("--no-oscillation-stop", action="store_true",
                   help="disarm the oscillation detector (a sustained oscillation then runs on; docs/HARDWARE.md)")
    p.add_argument("--rt-priority", type=int, default=None,
                   help="run the loop (and the emulator process) under SCHED_FIFO at this priority 1..99 "
                        "(needs root/CAP_SYS_NICE; preempts other work on the machine)")
    p.add_argument("--json", help="write metrics and timing to this JSON file")
    g = p.add_argument_group("NI-DAQmx (--backend nidaqmx)")
    g.add_argument("--device", default="Dev1", help="board name in NI MAX")
    g.add_argument("--ao", type=lambda s: _pair(s, "--ao"), default=("ao0", "ao1"),
                   help="AO channels of u0,u1 [V, amplifier input], e.g. ao0,ao1")
    g.add_argument("--ai", type=lambda s: _pair(s, "--ai"), default=("ai0", "ai1"),
                   help="AI channels of V_e0,V_e1 [V], e.g. ai0,ai1")
    g.add_argument("--sensor", choices=("analog", "encoder", "n1231a"), default="analog",
                   help="position sensor: analog (AI, µm = scale·V), encoder (counters), n1231a (laser board, "
                        "vendor library)")
    g.add_argument("--position-channels", type=lambda s: _pair(s, "--position-channels"),
                   help="sensor channels of y0,y1 (analog: ai2,ai3; encoder: ctr0,ctr1)")
    g.add_argument("--sensor-scale", type=_floats2,
                   help="analog: gains [µm/V] per axis (default 1.6); encoder: resolution [µm/count] (default 3e-4)")
    g.add_argument("--n1231a-board", type=int, default=0, help="N1231A board index")


class _RefAction(argparse.Action):
    def __call__(self, parser, ns, values, option_string=None):
        ns.reference = values
        ns.reference_given = True


def register(sub) -> None:
    stage_help = ("a foreign stage for --backend emulator or foreign: foreign:SEED or foreign:SEED:key=value,... "
                  "(family, n_stacks, extra_delay, ve_convention, effects; docs/FOREIGN.md)")
    p = sub.add_parser("run", help="run the controller in real time on a backend (twin, emulator, foreign stage, NI-DAQmx)",
                       description="Run the thesis controller at 5 kHz on a backend with the safety layer; print "
                                   "metrics (error std in nm) and timing (late/missed samples, latency in µs). With "
                                   "--table: run a gain table's references with its scheduled gains and report the "
                                   "measured error std against the twin's prediction.")
    _backend_args(p, stage_help)
    p.add_argument("--reference", default="sine30", action=_RefAction,
                   help="reference: sineF (F in Hz, e.g. sine30) or stair (µm); chirp, zigzag, ramp run open loop "
                        "(V, both actuators; `record` drives one). With --table: comma-separated references "
                        "(default: one per table row, stair for a row at <= 1 Hz)")
    p.set_defaults(reference_given=False)
    p.add_argument("--duration", type=duration, default=1.0, help="duration of a sine reference [s] (at most 600)")
    p.add_argument("--gains", help="JSON file of Gains (kp, ki, beta_f, k_a0, k_a1, beta_f1, sync_kp, sync_ki, ...); "
                                   "default: the thesis's Table 7-1 gains for the reference")
    p.add_argument("--table", help="a gain table (piezo-lab-gaintable/1 JSON, e.g. tuners/data/bo_table.json): run "
                                   "each reference with the table's scheduled gains and print measured against "
                                   "predicted (the twin of --params) error std per reference")
    p.add_argument("--record", help="write the run to this CSV (recording format v1, chunked, fsync'd, renamed "
                                    "atomically at the end; a killed run leaves <file>.part)")
    p.add_argument("--record-dir", help="with --table: write each reference's run to DIR/<reference>.csv")
    p.set_defaults(func=cmd_run)

    r = sub.add_parser("record", help="record an identification signal open loop on a backend, one actuator driven",
                       description="Drive one actuator open loop with an identification signal (ramp: T_em, eq. 4.12; "
                                   "zigzag: the Preisach model, Fig. 5-1; chirp: the plant, eq. 5.17), the other at "
                                   "0 V, under the safety layer, and write the recording `piezo-lab identify` reads "
                                   "(recording format v1: t, u0, y0, u1, y1, ve0, ve1).")
    _backend_args(r, stage_help)
    r.add_argument("--signal", required=True, choices=RECORD_SIGNALS,
                   help="ramp (0 -> 5 -> 0 V at 5 V/s), zigzag (maxima 0.25..2.5 V at 10 V/s) or chirp (0.5 -> 1000 Hz "
                        "in 0.5 s, 0..3 V, 300 Hz pre-filter)")
    r.add_argument("--drive-axis", required=True, choices=("0", "1"), help="the actuator driven; the other stays at 0 V")
    r.add_argument("--out", required=True, help="the recording (.csv); refused if it exists unless --overwrite")
    r.set_defaults(func=cmd_record)

    c = sub.add_parser("calibrate", help="record the identification set on a backend, identify a twin of the stage, verify it",
                       description="Record ramp, zigzag (actuator 0) and a chirp on each actuator open loop on the "
                                   "backend, identify a twin of the stage from them (V_e alignment, extra delay, "
                                   "topology, T_em and Γ, Preisach, 2x2 G: piezo_env.identify.stage), write "
                                   "DIR/twin.toml and DIR/calibration.json, and run the thesis gains at the stair and "
                                   "30/60/100 Hz on the backend and on the twin (measured against predicted error std). "
                                   "docs/IDENTIFICATION.md.")
    _backend_args(c, stage_help)
    c.add_argument("--out", required=True, help="folder of the recordings, the twin and the report")
    c.add_argument("--no-verify", action="store_true", help="skip the thesis-gain runs that compare stage and twin")
    c.set_defaults(func=cmd_calibrate)
