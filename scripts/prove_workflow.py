"""The stage-to-tuned-gains workflow on foreign stages, end to end through the CLI, per seed:

    piezo-lab calibrate --backend foreign --stage foreign:SEED --out DIR        (record, identify, verify)
    piezo-lab tune --preset demo --params DIR/twin.toml --batch 24 --trials N   (on the identified twin)
    piezo-lab run --backend foreign --stage foreign:SEED --params DIR/twin.toml --table T   (thesis, shipped BO, retuned)

Prints, per seed and reference, the measured error std of each table on the stage, the retuned
table's ratio to the thesis and to the shipped BO table, and the twin's prediction ratio
(predicted / measured) for the retuned table; writes everything to --json.

    .venv/bin/python scripts/prove_workflow.py --seeds 1,3,6,11,14 --trials 240 --json out/workflow.json
"""

from __future__ import annotations

import argparse
import json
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1,3,6,11,14")
    ap.add_argument("--trials", type=int, default=240)
    ap.add_argument("--out", default="out/workflow")
    ap.add_argument("--json", default="out/workflow.json")
    a = ap.parse_args(argv)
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
                 "--no-progress"], d / "tune.log")
        if rc != 0:
            res[seed] = {"error": f"tune exit {rc}: see {d / 'tune.log'}"}
            print(seed, res[seed], flush=True)
            continue
        runs = {}
        for name, table in (("thesis", "tuners/data/thesis_table_7_1.json"), ("shipped_bo", "tuners/data/bo_table.json"),
                            ("retuned", str(d / "table.json"))):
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
        res[seed] = {"rows": rows, "wall_s": wall}
        print(f"seed {seed}: whole workflow {wall:.0f} s", flush=True)
    Path(a.json).parent.mkdir(parents=True, exist_ok=True)
    Path(a.json).write_text(json.dumps(res, indent=2, allow_nan=True) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
