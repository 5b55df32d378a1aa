"""``piezo-lab tune``, ``piezo-lab export``, ``piezo-lab compare`` (registered by piezo_env/cli/app.py).

Light at import: optuna, matplotlib and the kernel are imported inside the commands.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from .kit import CliError, check_outputs, duration, frequencies, positive_int, seed
from piezo_env.logs import get_logger

log = get_logger(__name__)

#: presets of ``tune``: defaults that explicit options override
PRESETS = {
    "demo": {"frequencies": [30.0, 60.0, 100.0], "trials": 1800, "sampler": "cmaes", "tune_outer": True,
             "paths": "rel", "w_sync": 0.1, "stair_hz": 1.0, "batch": 24,
             "help": "30, 60, 100 Hz (+ a 1 Hz stair row) x 1800 trials, cmaes, --batch 24 (0 with --workers > 1), "
                     "--tune-outer, --paths rel, --w-sync 0.1, --stair-hz 1 (about 2.5 min here with one worker)"},
    "full": {"frequencies": [float(f) for f in range(10, 201, 10)], "trials": 400, "sampler": "cmaes",
             "tune_outer": True, "paths": "rel", "w_sync": 0.1, "stair_hz": 1.0,
             "help": "10, 20, ..., 200 Hz x 400 trials, otherwise as demo"},
}
DEFAULTS = {"frequencies": [30.0, 60.0, 100.0], "trials": 100, "sampler": "tpe", "tune_outer": False,
            "paths": "max", "w_sync": 0.25, "stair_hz": None, "batch": 0}


def resolve_batch(given: int | None, preset: dict, workers: int) -> int:
    """Trials per kernel call: an explicit --batch wins; else the preset's (dropped to 0, one trial at a
    time, when several workers share the studies: a batched study has one worker); else 0."""
    if given is not None:
        return given
    n = preset.get("batch", DEFAULTS["batch"])
    if n and workers > 1:
        log.info(f"--workers {workers}: the preset's --batch {n} drops to 0 (several workers share a study one "
                 "trial at a time; a batched tune runs one worker)")
        return 0
    return n


def _ints(text: str) -> list[int]:
    try:
        out = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected integers separated by commas, e.g. 100,101,102,103") from None
    if not out:
        raise argparse.ArgumentTypeError("at least one seed")
    return out


# --------------------------------------------------------------------------- tune
def cmd_tune(a) -> int:
    from tuners.bo import TuneConfig, TuneError, tune

    if a.method is not None:
        return cmd_tune_method(a)
    a.out = a.out or "out/table.json"
    check_outputs(a, ("--out", a.out), inputs=(a.params, _sqlite_file(a.storage), a.start))
    if a.start is not None:
        if not a.schedule_trials:
            raise CliError("--start TABLE refines a table with the schedule-aware stage: give --schedule-trials N")
        return cmd_tune_schedule(a, None)
    a.sync_mode = a.sync_mode or "stage2"

    preset = PRESETS.get(a.preset, {}) if a.preset else {}
    pick = lambda k, v: v if v is not None else preset.get(k, DEFAULTS[k])  # noqa: E731
    cfg = TuneConfig(frequencies_hz=pick("frequencies", a.frequencies), n_trials=pick("trials", a.trials),
                     sampler=pick("sampler", a.sampler), seed=a.seed, seeds=a.seeds, duration_s=a.duration,
                     alpha=a.alpha, w_sync=pick("w_sync", a.w_sync), paths=pick("paths", a.paths),
                     min_margin=a.min_margin, tune_outer=pick("tune_outer", a.tune_outer), sync_mode=a.sync_mode,
                     stair_hz=(pick("stair_hz", a.stair_hz) or None), storage=a.storage, prune=not a.no_prune, enqueue_thesis=not a.no_thesis_start,
                     heartbeat_s=a.heartbeat, params_path=a.params, study_prefix=a.study_prefix,
                     ensemble=a.ensemble, ensemble_gain_rel=a.ensemble_gain, ensemble_delay_max=a.ensemble_delay,
                     ensemble_seed=a.ensemble_seed, delay_uncertainty=a.delay_uncertainty,
                     gain_uncertainty=a.gain_uncertainty, batch=resolve_batch(a.batch, preset, a.workers))
    try:
        cfg.validate()
        log.info(f"tune: {len(cfg.frequencies_hz)} frequencies {cfg.frequencies_hz} Hz x {cfg.n_trials} trials, "
                 f"sampler {cfg.sampler}, {a.workers} worker(s), batch {cfg.batch or 'off'}, storage {cfg.storage.split('@')[-1]}, "
                 f"studies {cfg.study_name(cfg.frequencies_hz[0])} ...")
        table, wall = tune(cfg, workers=a.workers, progress_bar=not a.no_progress)
    except TuneError as e:
        raise CliError(str(e)) from None
    if a.schedule_trials:
        return cmd_tune_schedule(a, table, cfg)
    out = table.save(a.out)
    n_total = sum(sum(s["trials"].values()) for s in table.provenance["study"].values())
    print(f"{'freq [Hz]':>9s} {'risk':>9s} {'std A':>6s} {'std B':>6s} {'sync':>6s} {'margin':>6s}  "
          f"{'K_A0':>6s} {'K_A1':>6s} {'beta1':>6s} {'Dp':>6s} {'Di':>6s}  trials (complete/pruned/feasible)")
    for f, g, m in zip(table.breakpoints_hz, table.gains, table.margins):
        b = table.provenance["best"][f"{f:g}"]
        s = table.provenance["study"][f"{f:g}"]
        print(f"{f:9g} {b['objective']:9.3f} {b['std_a_nm']:6.2f} {b['std_b_nm']:6.2f} {b['sync_std_nm']:6.2f} "
              f"{m:6.3f}  {g.k_a0:6.2f} {g.k_a1:6.2f} {g.beta_f1:6.3f} {g.sync_kp:6.3f} {g.sync_ki:6.4f}  "
              f"{s['trials']['COMPLETE']}/{s['trials']['PRUNED']}/{s['feasible_complete']}")
    log.info(f"{n_total} trials in the studies; this run {wall:.1f} s wall "
             f"({60 * n_total / max(wall, 1e-9):.0f} trials/min if none were done before)")
    log.info(f"gain table written to {out}")
    return 0


def cmd_tune_schedule(a, rows, row_cfg=None) -> int:
    """The schedule-aware stage (tuners/schedule.py) from the rows just tuned (``row_cfg``: their
    settings, whose sync weight and search space the stage keeps), or from ``--start``. Its risk is
    always relative to the thesis (``--paths rel``)."""
    from tuners.bo import TuneError
    from tuners.gaintable import GainTable, GainTableError
    from tuners.schedule import ScheduleConfig, tune_schedule

    preset = PRESETS.get(a.preset, {}) if a.preset else {}
    try:
        if rows is None:
            from piezo_env.params import TwinParams

            rows = GainTable.load(a.start, params=TwinParams.load(a.params) if a.params else None)
            if a.sync_mode is not None and a.sync_mode != rows.sync_mode:
                raise CliError(f"--sync-mode {a.sync_mode}: the --start table {a.start} has sync mode "
                               f"{rows.sync_mode!r}, which its rows are tuned for; leave --sync-mode out")
        if row_cfg is not None:         # the rows' own objective weight and search space
            w_sync, tune_outer = row_cfg.w_sync, row_cfg.tune_outer
        else:
            w_sync = a.w_sync if a.w_sync is not None else preset.get("w_sync", 0.1)
            tune_outer = bool(a.tune_outer if a.tune_outer is not None else preset.get("tune_outer", True))
        cfg = ScheduleConfig(block_trials=a.schedule_trials, sweeps=a.schedule_sweeps, seeds=a.seeds,
                             duration_s=a.duration, alpha=a.alpha, w_sync=w_sync, min_margin=a.min_margin,
                             knots_hz=a.knots or [], sync_mode=rows.sync_mode, seed=a.seed, storage=a.storage,
                             params_path=a.params, tune_outer=tune_outer)
        n_rows = len(set(rows.breakpoints_hz) | set(cfg.validate().knots_hz))
        log.info(f"schedule: {cfg.sweeps} sweeps over {n_rows} rows, {cfg.block_trials} trials per row in generations "
                 f"of {cfg.batch}, scored on the interpolated gains at the stair and at sines on the rows and between "
                 f"them (10-200 Hz), margin >= "
                 f"{cfg.min_margin:g} at every 1 Hz from 10 to 200 Hz")
        from piezo_env.progress import Progress

        with Progress(cfg.sweeps * n_rows * cfg.block_trials, "schedule", "trial", enabled=not a.no_progress) as bar:
            table, rep = tune_schedule(rows, cfg, progress=bar.update)
    except (TuneError, GainTableError) as e:
        raise CliError(str(e)) from None
    out = table.save(a.out)
    print(f"{'reference':>9s} {'start':>7s} {'tuned':>7s}   risk = rel(std A, std B) + w_sync*sync, thesis = "
          f"{1 + cfg.w_sync:g}, tuning seeds {cfg.seeds}")
    for k, v in rep["risk_per_hz"].items():
        print(f"{k:>9s} {rep['start_risk_per_hz'][k]:7.3f} {v:7.3f}")
    print(f"{'objective':>9s} {rep['start_objective']:7.3f} {rep['objective']:7.3f}   dense margin min "
          f"{rep['dense_margin']['min_margin']:.3f} at {rep['dense_margin']['at_hz']:g} Hz")
    if rep["repair_blend"] > 0:
        print(f"the start missed the margin {cfg.min_margin:g} between its rows: its loop gains were first blended "
              f"{rep['repair_blend']:.3f} of the way to the thesis's (score {rep['repaired_objective']:.3f})")
    log.info(f"schedule study {rep['study']}: {rep['wall_s']:.1f} s wall; gain table written to {out}")
    return 0


#: tune options that have no meaning with --method (the recipe is the same for every method)
_NOT_WITH_METHOD = (("preset", "--preset"), ("frequencies", "--frequencies"), ("stair_hz", "--stair-hz"),
                    ("tune_outer", "--tune-outer"), ("sync_mode", "--sync-mode"), ("ensemble", "--ensemble"),
                    ("delay_uncertainty", "--delay-uncertainty"), ("gain_uncertainty", "--gain-uncertainty"))


def cmd_tune_method(a) -> int:
    """``tune --method NAME|all``: each compared method's space with one recipe (tuners/method_tune.py)."""
    from tuners.bo import TuneError
    from tuners.method_tune import MethodTuneConfig, resolve_methods, save, tune_methods

    defaults = {"ensemble": 0, "delay_uncertainty": 0, "gain_uncertainty": 0.0}
    given = [opt for k, opt in _NOT_WITH_METHOD if getattr(a, k) not in (None, defaults.get(k))]
    if given:
        raise CliError(f"--method: {', '.join(given)} not with --method (every method is tuned at the stair and "
                         "30/60/100 Hz with one recipe; docs/TUNING.md)")
    if a.workers != 1:
        raise CliError("--method: one worker (--workers 1); the studies are batched with --batch instead")
    try:
        methods = resolve_methods(a.method)
    except TuneError as e:
        raise CliError(str(e)) from None
    a.out = a.out or "out/tuned_methods.json"
    check_outputs(a, ("--out", a.out), inputs=(a.params, _sqlite_file(a.storage)))
    cfg = MethodTuneConfig(methods=methods, n_trials=a.trials or DEFAULTS["trials"], sampler=a.sampler or "tpe",
                           seed=a.seed, seeds=a.seeds, duration_s=a.duration, alpha=a.alpha,
                           w_sync=a.w_sync if a.w_sync is not None else DEFAULTS["w_sync"],
                           paths=a.paths or DEFAULTS["paths"], min_margin=a.min_margin,
                           enqueue_published=not a.no_thesis_start, storage=a.storage, study_prefix=a.study_prefix,
                           params_path=a.params, batch=a.batch or 1)
    try:
        cfg.validate()
        log.info(f"tune --method: {len(methods)} method(s) x {len(cfg.references)} references x {cfg.n_trials} "
                 f"trials, sampler {cfg.sampler} seed {cfg.seed}, training seeds {cfg.seeds}, storage "
                 f"{cfg.storage.split('@')[-1]}")
        result = tune_methods(cfg, progress_bar=not a.no_progress)
    except TuneError as e:
        raise CliError(str(e)) from None
    print(format_method_result(result))
    log.info(f"{sum(cfg.n_trials for _ in methods) * len(cfg.references)} trials in {result['wall_s']:.1f} s wall")
    log.info(f"tuned points written to {save(result, a.out)}")
    return 0


def format_method_result(result: dict) -> str:
    """The tuned points: training risk published -> tuned, the metrics and the constraint per method."""
    s = result["settings"]
    lines = [f"each method tuned with the same budget: {s['n_trials']} trials per reference, sampler {s['sampler']} "
             f"seed {s['seed']}, training seeds {s['seeds']} (evaluate reports on held-out seeds); "
             f"cost {result['objective']}"]
    for m, rep in result["methods"].items():
        lines.append(f"{m}: constraint {'1/||T_I||inf >= ' + str(s['min_margin']) if rep['constrained'] else 'none'}"
                     f" ({rep['constraint']})")
        lines.append(f"  {'reference':9s} {'risk pub.':>9s} {'tuned':>8s} {'std A':>6s} {'std B':>6s} {'sync':>6s} "
                     f"{'margin':>6s}  point")
        for r, row in rep["references"].items():
            tr = row["train"] or {}
            pub = row["published_objective"]
            pt = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row["params"].items())
            mg = row["margin"]
            lines.append(f"  {r:9s} {('-' if pub is None else f'{pub:.2f}'):>9s} {row['objective']:8.2f} "
                         f"{tr.get('std_a_nm', math.nan):6.2f} {tr.get('std_b_nm', math.nan):6.2f} "
                         f"{tr.get('sync_std_nm', math.nan):6.2f} {('-' if mg is None else f'{mg:.3f}'):>6s}  {pt}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- export
def _sqlite_file(url):
    """The file of a ``sqlite:///`` storage URL (an input of tune), else None."""
    return url[len("sqlite:///"):] if isinstance(url, str) and url.startswith("sqlite:///") else None


def cmd_export(a) -> int:
    from tuners.gaintable import GainTableError, fit_ka

    check_outputs(a, ("--out", a.out), inputs=(None if a.table == "thesis" else a.table,))

    try:
        from tuners.compare import load_table

        name, table = load_table(a.table)
        if a.fit_ka:
            stair_hz = (table.provenance.get("settings") or {}).get("stair_hz") if "stair_row" in table.provenance else None
            rows = [(f, g) for f, g in zip(table.breakpoints_hz, table.gains) if f != stair_hz]
            if stair_hz:
                log.info(f"the {stair_hz:g} Hz row is tuned on the stair: left out of the fit")
            fits = fit_ka([f for f, _ in rows], {"k_a0": [g.k_a0 for _, g in rows],
                                                 "k_a1": [g.k_a1 for _, g in rows]}, a.fit_ka)
            for axis, r in fits.items():
                print(f"{axis}: {r['formula']}; relative fit error RMS {100 * r['rms_rel_error']:.2f} %, "
                      f"max {100 * r['max_rel_error']:.2f} % over {r['n_points']} breakpoints")
        if a.out:
            Path(a.out).parent.mkdir(parents=True, exist_ok=True)
            if a.format == "json":
                table.save(a.out)
            elif a.format == "csv":
                table.to_csv(a.out)
            else:
                table.to_c_header(a.out, prefix=a.prefix)
            log.info(f"{name}: {len(table)} rows written as {a.format} to {a.out}")
        elif not a.fit_ka:
            text = (json.dumps(table.to_dict(), indent=2, ensure_ascii=False) if a.format == "json"
                    else table.to_csv() if a.format == "csv" else table.to_c_header(prefix=a.prefix))
            sys.stdout.write(text if text.endswith("\n") else text + "\n")
    except GainTableError as e:
        raise CliError(str(e)) from None
    return 0


# --------------------------------------------------------------------------- compare
def cmd_compare(a) -> int:
    from piezo_env.progress import Progress

    from tuners.compare import evaluate, format_table, load_table, plot, reference_list, write_json
    from tuners.gaintable import GainTableError

    check_outputs(a, ("--json", a.json), ("--plots", a.plots, True),
                  inputs=(a.params, *[t for t in a.tables if t != "thesis"]))
    params = None
    if a.params:
        from piezo_env.params import TwinParams

        params = TwinParams.load(a.params)
    tables = {}
    try:
        for spec in a.tables:
            name, t = load_table(spec, params)
            while name in tables:
                name += "'"
            tables[name] = t
    except GainTableError as e:
        raise CliError(str(e)) from None
    if a.grid:
        from tuners.compare import GRID_HZ

        a.frequencies = sorted(set(a.frequencies) | set(GRID_HZ))
    t0 = time.perf_counter()
    # one unit per table at each reference (a kernel batch of every table x seed runs each reference)
    n_refs = len(reference_list(a.frequencies, a.duration))
    with Progress(len(tables) * n_refs, "compare", unit="evaluation") as bar:
        report = evaluate(tables, a.frequencies, a.seeds, a.duration, params,
                          progress=lambda row: bar.update(note=f"{row['table']} {row['reference']}"))
    report["settings"]["wall_s"] = time.perf_counter() - t0
    print(format_table(report))
    print(f"\nrobust margin of the scheduled gains every 1 Hz from 10 to 200 Hz (rows and between rows; "
          f"target >= {next(iter(report['dense_margin'].values()))['threshold']:g}):")
    for n, d in report["dense_margin"].items():
        below = d["below"]
        where = (f"below at {len(below)} of {d['n']} frequencies ({below[0]:g}-{below[-1]:g} Hz)" if below
                 else f"held at all {d['n']} frequencies")
        print(f"  {n:24s} min {d['min_margin']:.3f} at {d['at_hz']:g} Hz: {where}")
    log.info(f"{len(report['results'])} evaluations x {len(a.seeds)} seeds in {report['settings']['wall_s']:.1f} s wall")
    if a.json:
        log.info(f"JSON written to {write_json(report, a.json)}")
    if a.plots:
        for p in plot(report, tables, a.plots):
            log.info(f"plot written to {p}")
    return 0


def register(sub) -> None:
    from tuners.bo import DEFAULT_STORAGE, SEARCH_SPACE, OUTER_SPACE

    space = "; ".join(f"{k} [{lo:g}, {hi:g}]{' log' if lg else ''} {u}" for k, (lo, hi, lg, u, _) in
                      {**SEARCH_SPACE, **OUTER_SPACE}.items())
    t = sub.add_parser(
        "tune", help="Bayesian optimisation (Optuna) of the gains per frequency -> gain table",
        description="One Optuna study per frequency: minimise CVaR over noise seeds of max(error std A, B) + "
                    "w_sync * sync std [nm] on a sine of that frequency, subject to the robust-stability "
                    "constraint 1/||T_I||inf >= --min-margin (small-gain test, piezo_env.stability), with "
                    f"pruning on the half-episode value. Search space: {space}. Rerunning the same command "
                    "resumes the studies (same storage and settings); several workers, also on other "
                    "machines with a PostgreSQL URL, share them. Output: a piezo-lab-gaintable/1 JSON. "
                    "See docs/TUNING.md.")
    t.add_argument("--preset", choices=sorted(PRESETS),
                   help="defaults for --frequencies/--trials/--sampler/--batch etc. (explicit options win): " +
                        "; ".join(f"{k}: {v['help']}" for k, v in PRESETS.items()))
    t.add_argument("--frequencies", type=frequencies, help="breakpoints [Hz], comma-separated (default 30,60,100)")
    t.add_argument("--trials", type=positive_int, help="finished trials per frequency (complete + pruned; default 100)")
    t.add_argument("--sampler", choices=("tpe", "gp", "cmaes"),
                   help="tpe (default) and gp use Optuna's constraints API; cmaes gets a penalty instead")
    t.add_argument("--storage", default=DEFAULT_STORAGE,
                   help=f"Optuna storage URL (default {DEFAULT_STORAGE}; e.g. postgresql://user:pw@host:5432/db)")
    t.add_argument("--workers", type=positive_int, default=1,
                   help="worker processes on the same studies (default 1: in this process)")
    t.add_argument("--seed", type=seed, default=0, help="sampler seed, 0 <= seed < 2**63 (reproducible with one worker; default 0)")
    t.add_argument("--seeds", type=_ints, default=[100, 101, 102, 103],
                   help="noise seeds of the repetitions per trial, one kernel batch (default 100,101,102,103; "
                        "compare uses 0,1,2, so tuning and evaluation noise differ)")
    t.add_argument("--duration", type=duration, default=0.5, help="simulated sine per trial [s] (default 0.5; first 0.1 s unscored)")
    t.add_argument("--alpha", type=float, default=0.25,
                   help="CVaR level: mean of the worst alpha fraction of seeds (default 0.25 = worst of 4; 1 = mean)")
    t.add_argument("--w-sync", type=float, help="weight of the sync error std y0-y1 in the cost (default 0.25)")
    t.add_argument("--paths", choices=("max", "mean", "rel"),
                   help="cost of a run: max = max(std A, std B) + w_sync*sync [nm] (default); mean = their mean; "
                        "rel = max(std A/thesis, std B/thesis) + w_sync*sync/thesis, ratios to the thesis table's "
                        "gains on the same seed (the tuning target, 30 %% lower on both paths, is <= 0.7)")
    t.add_argument("--min-margin", type=float, default=0.2,
                   help="constraint: certified relative hysteresis residue 1/||T_I||inf >= this (W/psi, "
                        "default 0.2; the thesis gains reach 0.236)")
    t.add_argument("--tune-outer", action=argparse.BooleanOptionalAction, default=None, help="also tune the outer PI Kp [V/µm], Ki [V/µm per tick] and the F(z) pole beta_f "
                        "(narrow ranges, see above; default off)")
    t.add_argument("--sync-mode", choices=("stage2", "both", "off"), default=None,
                   help="sync law of the table (default stage2, Fig. 6-9)")
    t.add_argument("--stair-hz", type=float,
                   help="add a breakpoint at this frequency [Hz] (below the others) tuned on the stair, "
                        "which gains_at(0) uses for step references (presets: 1; 0 = none; default none)")
    t.add_argument("--no-prune", action="store_true", help="disable the MedianPruner")
    t.add_argument("--no-thesis-start", action="store_true",
                   help="do not enqueue the thesis table's gains at f as trial 0 of each new study")
    t.add_argument("--heartbeat", type=int, default=10,
                   help="trial heartbeat [s]; a worker silent for 2x this is failed and its trial re-queued (default 10)")
    t.add_argument("--params", help="twin parameter file (.toml/.json; default: the embedded twin)")
    t.add_argument("--study-prefix", default="piezo", help="prefix of the study names (default piezo)")
    t.add_argument("--batch", type=int, default=None, metavar="N",
                   help="ask N trials at a time (cmaes: 24 = one generation), evaluate them in one kernel call and "
                        "write them to the storage after each batch (one worker; a killed run loses at most one "
                        "batch); 0: one trial at a time, workers can share a study (default 0; --preset demo: 24, "
                        "which drops to 0 with --workers > 1 unless --batch is given)")
    t.add_argument("--ensemble", type=int, default=0, metavar="N",
                   help="also score every trial on N twins drawn around --params (path gains x exp(N(0, "
                        "--ensemble-gain)), 0..--ensemble-delay extra samples of loop delay): CVaR over twins x seeds, "
                        "the constraint on the smallest margin (default 0: the nominal twin only)")
    t.add_argument("--ensemble-gain", type=float, default=0.1, metavar="REL",
                   help="spread of ln(gain) per path of the drawn twins (default 0.1, about +-10 %%)")
    t.add_argument("--ensemble-delay", type=int, default=1, metavar="SAMPLES",
                   help="largest extra loop delay of a drawn twin [samples] (default 1)")
    t.add_argument("--ensemble-seed", type=int, default=0, help="seed of the drawn twins (default 0)")
    t.add_argument("--delay-uncertainty", type=int, default=0, metavar="SAMPLES",
                   help="the robust-stability constraint must hold with up to this many extra samples of loop "
                        "delay (default 0)")
    t.add_argument("--gain-uncertainty", type=float, default=0.0, metavar="REL",
                   help="... and with the plant gain scaled by 1 +- this fraction (default 0)")
    t.add_argument("--no-progress", action="store_true", help="no progress output (default: a live bar when stderr is a terminal; else one summary line at the end)")
    t.add_argument("--method", metavar="NAME",
                   help="tune a compared method instead of the gain table: thesis (the thesis's controller, the "
                        "box of GAIN_BOUNDS), a method of baselines.spaces.PARAMETER_SPACES, a comma-separated list, "
                        "or all; each at the stair and 30/60/100 Hz with the same sampler, --trials, --seed, "
                        "--seeds and cost, under the robust-stability constraint where ROBUST_STABILITY says it "
                        "applies; trial 0 is the published point; no pruning. Output: a piezo-lab-tuned-methods/1 "
                        "JSON for evaluate --tuned (default out/tuned_methods.json; docs/TUNING.md)")
    t.add_argument("--schedule-trials", type=positive_int, default=None, metavar="N",
                   help="then tune the schedule as the controller runs it: row by row, N trials each, with the other "
                        "rows fixed, scored on the interpolated gains at the stair and at sines from 10 to 200 Hz "
                        "(every row and two points inside each interval between rows), the margin held at every 1 Hz "
                        "from 10 to 200 Hz (tuners/schedule.py; docs/TUNING.md 'Schedule-aware tuning'); --out is the "
                        "tuned schedule")
    t.add_argument("--schedule-sweeps", type=positive_int, default=2, metavar="K",
                   help="with --schedule-trials: passes over the rows (default 2)")
    t.add_argument("--start", metavar="TABLE",
                   help="with --schedule-trials: refine this gain table instead of tuning rows first")
    t.add_argument("--knots", type=frequencies, default=None,
                   help="with --schedule-trials: rows to add to the table before the joint study [Hz], e.g. 45,150")
    t.add_argument("--out", default=None, help="gain table to write (default out/table.json; with --method "
                                               "out/tuned_methods.json)")
    t.add_argument("--overwrite", action="store_true",
                   help="replace an existing --out file (a rerun that resumes the studies needs it)")
    t.set_defaults(func=cmd_tune)

    e = sub.add_parser("export", help="export a gain table as JSON, CSV or a C header; fit K_A(f)",
                       description="TABLE is a piezo-lab-gaintable/1 JSON file or 'thesis' (Table 7-1). Without "
                                   "--out the export goes to stdout.")
    e.add_argument("table", help="gain table JSON, or 'thesis'")
    e.add_argument("--format", choices=("json", "csv", "c-header"), default="json",
                   help="json (canonical), csv (one row per breakpoint, units in the header), c-header "
                        "(static const float arrays for an embedded controller)")
    e.add_argument("--out", help="output file (never the input table)")
    e.add_argument("--overwrite", action="store_true", help="replace an existing --out file")
    e.add_argument("--prefix", default="PIEZO_GT", help="identifier prefix in the C header (default PIEZO_GT)")
    e.add_argument("--fit-ka", nargs="?", const="power", choices=("power", "hyperbolic"),
                   help="print a least-squares closed form K_A(f) per axis and its relative fit error: "
                        "power K_A = a f^-b (default) or hyperbolic K_A = a + b/f (f in Hz)")
    e.set_defaults(func=cmd_export)

    c = sub.add_parser("compare", help="evaluate gain tables side by side on the twin",
                       description="Runs each table at the thesis's references (stair, 30, 60, 100 Hz) and at "
                                   "--frequencies between the breakpoints; prints error std per laser path and "
                                   "the sync std [nm], and the tuning targets of every table against the first "
                                   "(>= 30 % lower error std on both paths at 30/60/100 Hz, no worse at the stair; "
                                   "the same at every reference run; an RL table within 15 % of a BO table), and "
                                   "the robust margin of the scheduled gains at every 1 Hz from 10 to 200 Hz.")
    c.add_argument("tables", nargs="+", help="gain table JSON files, or 'thesis' (put the baseline first)")
    c.add_argument("--frequencies", type=frequencies, default=[20.0, 45.0, 80.0, 150.0],
                   help="extra sine frequencies [Hz] between breakpoints (default 20,45,80,150)")
    c.add_argument("--grid", action="store_true",
                   help="also run the 10-200 Hz grid of tuners.compare.GRID_HZ (18 sines besides 30/60/100 Hz, some in "
                        "no tuner's objective) and check the targets at every reference")
    c.add_argument("--seeds", type=_ints, default=[0, 1, 2], help="noise seeds, results averaged (default 0,1,2)")
    c.add_argument("--duration", type=duration, default=1.0, help="sine duration [s] (default 1.0; first 0.1 s unscored)")
    c.add_argument("--params", help="twin parameter file (default: the embedded twin)")
    c.add_argument("--json", help="write the results as JSON")
    c.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    c.add_argument("--plots", help="directory for error_std_vs_frequency.png and ka_vs_frequency.png")
    c.set_defaults(func=cmd_compare)
