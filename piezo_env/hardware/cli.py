"""``piezo-lab run``: the controller in real time on a backend (twin, emulator, NI-DAQmx).

Registered by ``piezo_env/cli.py`` (EXTENSIONS). Light at import: everything heavy is
imported inside :func:`cmd_run`.
"""

from __future__ import annotations

import argparse
import sys


def _err(msg):
    from piezo_env.cli import CliError

    return CliError(msg)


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


def cmd_run(a) -> int:
    import json
    import math
    from pathlib import Path

    from piezo_env import references
    from piezo_env.control.gains import GainError, Gains
    from piezo_env.params import TwinParams
    from piezo_env.simulator import Simulator

    from .backend import HardwareError
    from .realtime import run
    from .safety import SafetyConfig

    from .pacing import set_realtime_priority

    from piezo_env.cli import check_outputs

    if a.record and Path(a.record).suffix != ".csv":
        raise _err(f"--record {a.record}: the real-time recorder writes CSV (.csv)")
    check_outputs(a, ("--record", a.record), ("--json", a.json), inputs=(a.params, a.gains))
    params = TwinParams.load(a.params) if a.params else TwinParams()
    beyond = beyond_ratings(params, a.y_limit)
    if beyond and not a.i_know:
        raise _err("limits beyond the hardware's ratings: " + "; ".join(beyond) + ". Pass --i-know to run with them "
                   "(the recording's metadata then says so)")
    for b in beyond:
        print(f"warning: {b} (--i-know)", file=sys.stderr)
    if a.rt_priority is not None and not 1 <= a.rt_priority <= 99:
        raise _err(f"--rt-priority {a.rt_priority}: must be 1..99 (SCHED_FIFO)")
    sched = set_realtime_priority(a.rt_priority)
    sim = Simulator(params)
    try:
        ref = references.by_name(a.reference, a.duration)
    except ValueError as e:
        raise _err(f"--reference {a.reference!r}: {e}") from None
    if a.gains:
        from piezo_env.files import read_json_object

        d = read_json_object(a.gains, "--gains")
        try:
            gains = Gains.from_dict(d)
        except (GainError, TypeError) as e:
            raise _err(f"--gains {a.gains}: {e}") from None
    elif ref.kind == "position":
        from baselines.thesis import thesis_gains
        from piezo_env.cli import _nearest_row

        row = "stair" if a.reference == "stair" else _nearest_row(ref.freq_hz) if ref.freq_hz else "sine30"
        gains = thesis_gains(row, "lin_sync")
    else:
        gains = Gains()
    try:
        safety = SafetyConfig.from_params(params, ramp_time_s=a.ramp_ms * 1e-3, watchdog_periods=a.watchdog,
                                          **({"y_limit_um": a.y_limit} if a.y_limit is not None else {}),
                                          slew_v_per_ms=a.slew)
    except ValueError as e:
        raise _err(str(e)) from None
    try:
        if a.backend == "sim":
            from .sim_backend import SimBackend

            backend = SimBackend(sim, seed=a.seed, n_ticks=ref.n, realtime=a.realtime)
        elif a.backend == "emulator":
            from .emulator import EmulatorBackend

            backend = EmulatorBackend(params, seed=a.seed, n_ticks=ref.n, mode=a.clock, sim=sim,
                                      rt_priority=a.rt_priority, watchdog_periods=a.watchdog)
        else:
            from .nidaq import NidaqBackend, make_sensor

            if a.sensor == "analog":
                sensor = make_sensor("analog", channels=a.position_channels or ("ai2", "ai3"),
                                     scale_um_per_v=a.sensor_scale or (1.6, 1.6))
            elif a.sensor == "encoder":
                sensor = make_sensor("encoder", counters=a.position_channels or ("ctr0", "ctr1"),
                                     um_per_count=(a.sensor_scale or (3e-4, 3e-4))[0])
            else:
                sensor = make_sensor("n1231a", board=a.n1231a_board)
            backend = NidaqBackend(a.device, a.ao, a.ai, sensor)
        meta = {"limits_beyond_ratings": " | ".join(beyond)} if beyond else None
        res = run(backend, ref, gains, sim=sim, safety=safety, overrun=a.overrun, record=a.record,
                  overwrite=a.overwrite, close_backend=True, meta=meta)
    except (HardwareError, FileExistsError) as e:
        raise _err(f"{type(e).__name__}: {e}") from None
    m, t = res.metrics, res.timing
    f = lambda x: "nan" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.2f}"  # noqa: E731
    print(f"backend {a.backend}, reference {ref.name}, {t['ticks']} ticks ({t['ticks'] / sim.params['timing.sample_rate_hz']:.2f} s) "
          f"in {t['wall_s']:.2f} s wall")
    print(f"ended: {res.reason.value} ({res.message}); loop scheduler: {sched}")
    print(f"error std [nm]: path A {f(m['error_std_nm']['a'])}, path B {f(m['error_std_nm']['b'])}; "
          f"sync std {f(m['sync_std_nm'])} nm; effort rms [V] {f(m['effort_rms_v']['u0'])}, {f(m['effort_rms_v']['u1'])}")
    print(f"counts: {m['counts']}; safety: {m['safety']}")
    print(f"timing: late {t['late']} ({t['late_per_s']:.1f}/s), missed {t['missed']}, latency max "
          f"{f(t.get('latency_max_us'))} µs (p99 {f(t.get('latency_p99_us'))} µs), period jitter std "
          f"{f(t.get('jitter_std_us'))} µs, max {f(t.get('jitter_max_us'))} µs")
    if res.recording:
        print(f"recording: {res.recording}")
    if a.json:
        from piezo_env.cli import _jsonable

        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(_jsonable({"metrics": m, "reason": res.reason.value,
                                                      "message": res.message}), indent=2) + "\n")
    return 0 if res.ok else 1


def _duration(text):
    from piezo_env.cli import _duration as d

    return d(text)


def _seed(text):
    from piezo_env.cli import _seed as s

    return s(text)


def register(sub) -> None:
    p = sub.add_parser("run", help="run the controller in real time on a backend (twin, emulator, NI-DAQmx)",
                       description="Run the thesis controller at 5 kHz on a backend with the safety layer; print "
                                   "metrics (error std in nm) and timing (late/missed samples, latency in µs).")
    p.add_argument("--backend", choices=("sim", "emulator", "nidaqmx"), default="sim",
                   help="sim: the twin in this process; emulator: the twin in a separate process behind a local "
                        "socket, paced at 5 kHz; nidaqmx: an NI board (needs the nidaqmx package)")
    p.add_argument("--reference", default="sine30", help="reference: sineF (F in Hz, e.g. sine30) or stair (µm)")
    p.add_argument("--duration", type=_duration, default=1.0, help="duration of a sine reference [s] (at most 600)")
    p.add_argument("--gains", help="JSON file of Gains (kp, ki, beta_f, k_a0, k_a1, beta_f1, sync_kp, sync_ki, ...); "
                                   "default: the thesis's Table 7-1 gains for the reference")
    p.add_argument("--params", help="TwinParams TOML/JSON of the twin (sim/emulator) and of the model used by the "
                                    "stability check and the controller's Preisach model")
    p.add_argument("--seed", type=_seed, default=0, help="noise seed of the twin (sim/emulator), 0 <= seed < 2**63")
    p.add_argument("--record", help="write the run to this CSV (recording format v1, chunked, fsync'd, renamed "
                                    "atomically at the end; a killed run leaves <file>.part)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --record or --json file (never an input)")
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
    p.set_defaults(func=cmd_run)
