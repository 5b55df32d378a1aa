"""Identification on foreign stages: found vs truth, and the identified twin's closed-loop prediction.

    PYTHONPATH=. python scripts/prove_identify_foreign.py --seeds 0,2,6,11 --held-out 8,9 [--json out.json]

Per seed: ``identification_set(stage)`` → :func:`piezo_env.identify.stage.identify_stage` → the
twin; then the thesis gains on the stair and 30/60/100 Hz sines, measured on the stage
(``run_closed_loop``) and predicted by the twin (``Simulator(twin, controller_coeffs=...)`` with
the controller model the stage's loop runs), error std per path and their ratio.
"""
import argparse
import json
import math
import sys
import time

import numpy as np


def measure(seed, refs):
    from baselines.thesis import thesis_gains
    from piezo_env.foreign import draw_stage, identification_set, run_closed_loop, default_controller_model
    from piezo_env.foreign.plant import run_open_loop
    from piezo_env.identify.stage import identify_stage
    from piezo_env.simulator import Simulator
    from piezo_env import references

    stage = draw_stage(seed)
    tr = stage.truth()
    ids = identification_set(stage, seed=0)
    t0 = time.perf_counter()
    twin, rep = identify_stage(ids)
    wall = time.perf_counter() - t0
    # truth of Γ: the stage's own internals on the ramp (2 T u_p / y, least squares on the rise)
    ramp = references.ramp(5.0, 5.0)
    sig = run_open_loop(stage, ramp.values, ramp.values, 0, internals=True)
    top = int(np.argmax(sig["y0_true"]))
    up, yt = sig["u_p0"][:top], sig["y_charge0"][:top]
    t_true = tr["charge"]["t_em_per_stack"][0]
    gamma_true = 2 * t_true * float(np.dot(up, yt) / np.dot(yt, yt))
    cm = default_controller_model()
    sim = Simulator(twin, controller_coeffs=np.asarray(cm.coeffs).reshape(2, 10))
    rows = []
    for rname in refs:
        ref = references.by_name(rname, 0.5) if rname != "stair" else references.by_name("stair")
        g = thesis_gains(rname)
        meas = run_closed_loop(stage, ref, g, seed=1).metrics
        pred = sim.run(ref, g, seed=1, record=False).metrics
        row = {"reference": rname}
        for pth in ("a", "b"):
            m = meas["error_std_nm"][pth] if not meas["diverged"] else math.inf
            q = pred["error_std_nm"][pth] if not pred["diverged"] else math.inf
            row[pth] = {"measured_nm": m, "predicted_nm": q, "ratio": q / m if math.isfinite(m) and m > 0 else math.nan}
        rows.append(row)
    c = rep["charge"]
    found = {"n_parallel": (c["n_parallel"], tr["n_stacks"]),
             "ve_convention": (rep["alignment"]["ve_convention"], tr["ve_convention"]),
             "extra_delay": (rep["alignment"]["extra_delay_samples"], tr["extra_delay_samples"]),
             "t_em": (c["t_em"], float(np.mean(tr["charge"]["t_em_per_stack"]))),
             "gamma": (c["gamma_n_per_um"], gamma_true),
             "amp_bw_hz": (rep["amplifier"]["bandwidth_hz"], float(np.mean(tr["amplifier"]["bandwidth_hz"])),
                           tr["amplifier"]["order"])}
    return {"seed": seed, "family": tr["family"], "wall_s": wall, "found_vs_truth": found,
            "fits": {k: v["fit_pct"] for k, v in rep["linear"].items()},
            "structured_fits": {k: v["structured_fit_pct"] for k, v in rep["linear"].items()},
            "replay": rep.get("replay"), "closed_loop": rows}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0,2,6,11")
    ap.add_argument("--held-out", default="")
    ap.add_argument("--refs", default="stair,sine30,sine60,sine100")
    ap.add_argument("--json")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s] + [int(s) for s in a.held_out.split(",") if s]
    held = {int(s) for s in a.held_out.split(",") if s}
    out = []
    for s in seeds:
        try:
            r = measure(s, a.refs.split(","))
        except Exception as e:  # report, keep going
            print(f"seed {s}: {type(e).__name__}: {e}")
            out.append({"seed": s, "error": f"{type(e).__name__}: {e}"})
            continue
        r["held_out"] = s in held
        out.append(r)
        f = r["found_vs_truth"]
        print(f"seed {s}{' (held out)' if s in held else ''} {r['family']}: " + ", ".join(
            f"{k} {v[0]:.4g}/{v[1]:.4g}" if isinstance(v[0], float) else f"{k} {v[0]}/{v[1]}" for k, v in f.items())
              + f"  [{r['wall_s']:.1f} s]")
        print("   fits %: " + ", ".join(f"{k} {v:.1f}/{r['structured_fits'][k]:.1f}" for k, v in r["fits"].items()))
        if r["replay"]:
            print("   replay %: " + "; ".join(f"{k} {v['y0']:.1f}/{v['y1']:.1f}" for k, v in r["replay"].items()))
        for row in r["closed_loop"]:
            print(f"   {row['reference']:8s} " + "  ".join(
                f"{p}: meas {row[p]['measured_nm']:.2f} pred {row[p]['predicted_nm']:.2f} ({row[p]['ratio']:.2f})"
                for p in ("a", "b")))
        sys.stdout.flush()
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=float)


if __name__ == "__main__":
    main()
