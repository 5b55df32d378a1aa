"""The stage-to-tuned-gains workflow on foreign stages, end to end through the CLI, per seed:

    piezo-lab calibrate --backend foreign --stage foreign:SEED --out DIR        (record, identify, verify)
    piezo-lab tune --preset demo --params DIR/twin.toml --batch 24 --trials N   (on the identified twin)
    piezo-lab run --backend foreign --stage foreign:SEED --params DIR/twin.toml --table T   (thesis, shipped BO, retuned)

Prints, per seed and reference, the measured error std of each table on the stage, the retuned
table's ratio to the thesis and to the shipped BO table, and the twin's prediction ratio
(predicted / measured) for the retuned table; writes everything to --json.

Every run that the safety layer's oscillation stop ended is run again with
``--no-oscillation-stop``: its unguarded error std tells a true stop (the loop goes on into a
limit cycle of more than 1 µm) from a false one (the run would have completed at a small error).
``--check-stops-only`` does only that, on the verify_*.json files an earlier run left in --out.

    .venv/bin/python scripts/prove_workflow.py --seeds 1,3,6,11,14 --trials 240 --json out/workflow.json
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "piezo_env.cli"]
REFS = "stair,sine30,sine60,sine100"


def sh(args, log):
    with open(log, "w") as fh:
        r = subprocess.run(CLI + args, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)
    return r.returncode


TABLES = (("thesis", "tuners/data/thesis_table_7_1.json"), ("shipped_bo", "tuners/data/bo_table.json"),
          ("retuned", None))


def hf_content(csv: Path, f_ref_hz: float | None, highpass_hz: float = 400.0) -> tuple[float, float, bool]:
    """Of a recorded run's second half, the worse path: RMS [nm] of the tracking error above
    ``highpass_hz`` (4th-order Butterworth, zero phase; 20 ms after each stair edge left out), the
    frequency [Hz] of its spectral peak above ``highpass_hz``, and whether that peak is a harmonic of
    the reference (within 1.5 frequency bins, about 3.7 Hz, of a multiple of ``f_ref_hz``; never when the bins
    are wider than 5 Hz or the peak is above 0.45 fs): a forced response to the reference, not an oscillation of
    the loop's own."""
    import numpy as np
    from scipy.signal import butter, sosfiltfilt, welch

    from piezo_env.recording import read_recording

    rec = read_recording(csv)
    keep = np.asarray(rec["flag"]) == 0
    r = np.asarray(rec["r"])[keep]
    edge = np.zeros(r.size, bool)
    for k in np.flatnonzero(np.abs(np.diff(r, 2)) > 0.05):      # a stair edge: |Δ²r| > 50 nm
        edge[k:k + 100] = True
    sos = butter(4, highpass_hz, "highpass", fs=5000.0, output="sos")
    worst = (0.0, float("nan"), False)
    for y in ("y0", "y1"):
        e = r - np.asarray(rec[y])[keep]
        h = sosfiltfilt(sos, e)
        half = np.arange(e.size) >= e.size // 2
        rms = float(np.sqrt(np.mean(h[half & ~edge] ** 2))) * 1e3
        seg = e[e.size // 2:]
        f, p = welch(seg, fs=5000.0, nperseg=min(2048, seg.size))
        f_pk = float(f[np.argmax(np.where(f > highpass_hz, p, 0.0))])
        tol = 1.5 * (f[1] - f[0])                                  # 1.5 frequency bins
        # a harmonic only where the bins can tell one (<= 5 Hz apart) and below 0.45 fs: an alternation at
        # Nyquist (2.5 kHz) divides by every reference frequency that divides 2500 Hz, but it is the loop's own
        harmonic = bool(f_ref_hz and f[1] - f[0] <= 5.0 and f_pk < 0.45 * 5000.0
                        and abs(f_pk - f_ref_hz * round(f_pk / f_ref_hz)) <= tol)
        if rms > worst[0]:
            worst = (rms, f_pk, harmonic)
    return worst


def check_stops(d: Path, stage: str) -> list[dict]:
    """Re-run each run of ``d/verify_*.json`` that ended by the oscillation stop, without it; one entry per
    stop: the guarded stop's message, the unguarded run's end, error std [nm] and high-passed error
    RMS over its second half [nm], and whether the stop was true: the unguarded run did not complete,
    or its error above 400 Hz stayed above the detector's 50 nm floor at a frequency that is not a
    harmonic of the reference (an oscillation of the loop's own, not a forced response)."""
    out = []
    for name, table in TABLES:
        js = d / f"verify_{name}.json"
        if not js.exists():
            continue
        for r in json.loads(js.read_text())["runs"]:
            if r["reason"] != "oscillation":
                continue
            ref = r["reference"]
            ujs, rdir = d / f"unguarded_{name}_{ref}.json", d / f"unguarded_{name}"
            sh(["run", "--backend", "foreign", "--stage", stage, "--params", str(d / "twin.toml"),
                "--table", table or str(d / "table.json"), "--reference", ref, "--no-oscillation-stop",
                "--json", str(ujs), "--record-dir", str(rdir), "--overwrite"], d / f"unguarded_{name}_{ref}.log")
            u = json.loads(ujs.read_text())["runs"][0] if ujs.exists() else None
            std = u["measured_std_nm"] if u else None
            csv = rdir / f"{ref}.csv"
            f_ref = float(ref[4:]) if ref.startswith("sine") else None
            hf, f_pk, harmonic = hf_content(csv, f_ref) if csv.exists() else (None, None, None)
            # true: the loop did not complete, or it oscillates above 400 Hz by itself (not at a harmonic)
            true_stop = None if u is None else (u["reason"] != "completed" or (hf is not None and hf > 50.0
                                                                              and not harmonic))
            out.append({"table": name, "reference": ref, "message": r.get("message"),
                        "unguarded_reason": u and u["reason"], "unguarded_std_nm": std,
                        "unguarded_hf_rms_nm": hf, "hf_peak_hz": f_pk, "hf_peak_is_harmonic": harmonic,
                        "true_stop": true_stop})
            print(f"{stage} {name:10s} {ref:8s} stopped; unguarded: {u and u['reason']}, error std "
                  f"{std and round(std['a'], 1)} / {std and round(std['b'], 1)} nm, > 400 Hz {hf and round(hf, 1)} nm "
                  f"peak {f_pk and round(f_pk)} Hz{' (a harmonic)' if harmonic else ''} "
                  f"-> {'true stop' if true_stop else 'FALSE stop'}", flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,3,6,11,14")
    ap.add_argument("--trials", type=int, default=240)
    ap.add_argument("--out", default="out/workflow")
    ap.add_argument("--json", default="out/workflow.json")
    ap.add_argument("--tune-args", default="",
                    help="extra arguments of the tune step, e.g. \"--ensemble 4 --delay-uncertainty 1 --gain-uncertainty 0.15\"")
    ap.add_argument("--check-stops-only", action="store_true",
                    help="only re-run, without the oscillation stop, the runs it ended in an earlier run's --out")
    a = ap.parse_args(argv)
    if a.check_stops_only:
        stops = {}
        for seed in [int(s) for s in a.seeds.split(",")]:
            stops[seed] = check_stops(Path(a.out) / f"foreign{seed}", f"foreign:{seed}")
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        Path(a.json).write_text(json.dumps(stops, indent=2, allow_nan=True) + "\n")
        return 0
    res = {}
    for seed in [int(s) for s in a.seeds.split(",")]:
        d = Path(a.out) / f"foreign{seed}"
        d.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        stage = f"foreign:{seed}"
        rc = sh(["calibrate", "--backend", "foreign", "--stage", stage, "--out", str(d), "--overwrite"], d / "calibrate.log")
        if rc != 0:
            res[seed] = {"error": f"calibrate exit {rc}: see {d / 'calibrate.log'}"}
            print(seed, res[seed], flush=True)
            continue
        rc = sh(["tune", "--preset", "demo", "--params", str(d / "twin.toml"), "--trials", str(a.trials), "--batch", "24",
                 "--storage", f"sqlite:///{d / 'tune.db'}", "--out", str(d / "table.json"), "--overwrite",
                 "--no-progress"] + shlex.split(a.tune_args), d / "tune.log")
        if rc != 0:
            res[seed] = {"error": f"tune exit {rc}: see {d / 'tune.log'}"}
            print(seed, res[seed], flush=True)
            continue
        runs = {}
        for name, table in TABLES:
            table = table or str(d / "table.json")
            js = d / f"verify_{name}.json"
            sh(["run", "--backend", "foreign", "--stage", stage, "--params", str(d / "twin.toml"), "--table", table,
                "--reference", REFS, "--json", str(js), "--overwrite"], d / f"run_{name}.log")
            runs[name] = {r["reference"]: r for r in json.loads(js.read_text())["runs"]} if js.exists() else {}
        wall = time.perf_counter() - t0
        rows = {}
        for ref in REFS.split(","):
            def std(n, p):
                r = runs.get(n, {}).get(ref)
                return None if r is None or r["reason"] != "completed" else r["measured_std_nm"][p]
            row = {}
            for p in ("a", "b"):
                th, bo, rt = std("thesis", p), std("shipped_bo", p), std("retuned", p)
                pred = runs["retuned"].get(ref, {}).get("ratio", {}).get(p) if runs.get("retuned") else None
                row[p] = {"thesis": th, "shipped_bo": bo, "retuned": rt,
                          "retuned_vs_thesis": (rt / th) if rt and th else None,
                          "retuned_vs_bo": (rt / bo) if rt and bo else None,
                          "measured_over_predicted": pred}
            rows[ref] = row
            fmt = lambda x: "  -  " if x is None else f"{x:5.2f}"  # noqa: E731
            print(f"seed {seed:3d} {ref:8s} A: thesis {fmt(row['a']['thesis'])} bo {fmt(row['a']['shipped_bo'])} "
                  f"retuned {fmt(row['a']['retuned'])} (x{fmt(row['a']['retuned_vs_thesis'])} thesis, "
                  f"x{fmt(row['a']['retuned_vs_bo'])} bo, meas/pred {fmt(row['a']['measured_over_predicted'])}) | "
                  f"B: thesis {fmt(row['b']['thesis'])} bo {fmt(row['b']['shipped_bo'])} retuned {fmt(row['b']['retuned'])} "
                  f"(x{fmt(row['b']['retuned_vs_thesis'])}, x{fmt(row['b']['retuned_vs_bo'])}, "
                  f"{fmt(row['b']['measured_over_predicted'])})", flush=True)
        res[seed] = {"rows": rows, "wall_s": wall, "oscillation_stops": check_stops(d, stage)}
        print(f"seed {seed}: whole workflow {wall:.0f} s", flush=True)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(res, indent=2, allow_nan=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
