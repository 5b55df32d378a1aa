"""Benchmark: diagnose a 60 s, 5 kHz one- or two-axis twin recording (target: under a minute).

Reports wall and process CPU time (on a shared machine the CPU time is the comparable one).

Not a test (no timing assertions anywhere). Usage::

    .venv/bin/python scripts/bench_diagnosis.py [--duration 60] [--effect delay] [--seed 0] [--json out/bench_diagnosis.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="recording length [s] (default 60)")
    ap.add_argument("--effect", default="delay", help="hidden effect of the benchmark recording, or 'none'")
    ap.add_argument("--excitation", default="zigzag", help="zigzag | chirp | stair")
    ap.add_argument("--seed", type=int, default=0, help="seed of the recording")
    ap.add_argument("--two-axis", action="store_true", help="drive both axes (the 60 s two-axis target)")
    ap.add_argument("--quick", action="store_true", default=True, help="coarser candidate grids (the diagnosis's default)")
    ap.add_argument("--fine", dest="quick", action="store_false", help="finer candidate grids (diagnose --fine)")
    ap.add_argument("--json", type=Path, default=None, help="write the timings here")
    a = ap.parse_args(argv)
    from piezo_env.diagnosis import diagnose
    from piezo_env.diagnosis.synth import make_recording

    # warm-up (numba compile / cache load) on a short recording, not timed
    r0, _ = make_recording(None, duration_s=1.0, seed=a.seed)
    diagnose(r0, quick=True)
    t0 = time.perf_counter()
    rec, truth = make_recording(None if a.effect == "none" else a.effect, excitation_kind=a.excitation,
                                duration_s=a.duration, seed=a.seed, two_axis=a.two_axis)
    t_gen = time.perf_counter() - t0
    t1 = time.perf_counter()
    c1 = time.process_time()
    res = diagnose(rec, quick=a.quick)
    t_diag = time.perf_counter() - t1
    c_diag = time.process_time() - c1
    out = {"duration_s": a.duration, "samples": rec.n, "effect": truth["effect"], "verdict": res["verdict"],
           "generate_s": t_gen, "diagnose_s": t_diag, "diagnose_cpu_s": c_diag, "quick": a.quick,
           "plant_dynamics_kept": bool(res.get("plant", {}).get("kept")), "split": res["recording"]["split"]}
    print(json.dumps(out, indent=2))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
