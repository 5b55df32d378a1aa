"""Time from the onset of a limit cycle to the safety stop, on foreign stages with extra loop delay.

For each foreign seed and extra delay (``foreign:SEED:extra_delay=D``), reference (30/60 Hz
sines, 1 s) and gain set (the shipped BO and RL-PPO tables, the thesis's Table 7-1), two runs
through the real-time loop on :class:`~piezo_env.hardware.ForeignBackend` with the same noise:

* *unguarded*: the oscillation detector, the growth detector and the range trip off (the
  range is still clamped, the slew still limited), the watchdog off: what the stage does;
* *guarded*: the default safety layer (watchdog off: the machine's load must not decide).

The two runs are identical up to the stop (same commands, same noise). A run *limit-cycles*
when the unguarded run's oscillation envelope over its last 0.2 s exceeds 1 µm. The envelope
is independent of the detector: a 4th-order Butterworth high-pass at 500 Hz of both path
errors r − y0, r − y1 (causal), the largest |value| over the last 6 ticks (one period at
830 Hz). The *onset* is the first tick of the episode in which the envelope stays above a
level L (100 nm, and 50 nm) up to the stop; ``trip − onset`` is the time the guarded run
oscillated above L before the stop.

    PYTHONPATH=. python scripts/oscillation_stop.py --seeds 0-9 --json osc.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
from scipy import signal as ss

from piezo_env import references
from piezo_env.foreign import parse_stage_spec
from piezo_env.hardware import ForeignBackend
from piezo_env.hardware.realtime import run
from piezo_env.hardware.safety import SafetyConfig
from tuners.gaintable import DATA_DIR, GainTable
from baselines.thesis import thesis_gains

NO_WD = 10**7
FS = 5000.0


def envelope_um(sig) -> np.ndarray:
    """The detector-independent oscillation envelope [µm] of a run's signals (see the module)."""
    sos = ss.butter(4, 500.0, "highpass", fs=FS, output="sos")
    h = np.maximum(np.abs(ss.sosfilt(sos, sig["r"] - sig["y0_meas"])), np.abs(ss.sosfilt(sos, sig["r"] - sig["y1_meas"])))
    return np.array([h[max(0, k - 5):k + 1].max() for k in range(h.size)])


def onset(env: np.ndarray, level: float, until: int) -> int | None:
    """First tick of the episode above ``level`` that lasts up to ``until`` (None: below at ``until``)."""
    if until >= env.size or env[until] <= level:
        return None
    below = np.flatnonzero(env[:until + 1] <= level)
    return int(below[-1] + 1) if below.size else 0


def measure(seed: int, delay: int, freq: float, name: str, gains) -> dict:
    stage = parse_stage_spec(f"foreign:{seed}:extra_delay={delay}")
    ref = references.sine(freq, 1.0)
    free = SafetyConfig(watchdog_periods=NO_WD, oscillation=False, growth_windows=10**6, error_limit_um=1e6,
                        trip_on_range=False, y_limit_um=1e6, check_gains=False)
    un = run(ForeignBackend(stage, seed=0), ref, gains, safety=free)
    s = {k: v[un.signals["flag"] != 3] for k, v in un.signals.items()}
    env = envelope_um(s)
    cycling = bool(np.median(env[-1000:]) > 1.0)
    gd = run(ForeignBackend(stage, seed=0), ref, gains, safety=SafetyConfig(watchdog_periods=NO_WD, check_gains=False))
    trip = gd.metrics["stop_tick"] if gd.reason.value != "completed" else None
    out = {"stage": stage.spec, "reference": ref.name, "gains": name, "limit_cycle": cycling,
           "final_envelope_um": float(np.median(env[-1000:])), "reason": gd.reason.value, "stop_tick": trip,
           "message": gd.message}
    if trip is not None:
        tk = min(trip, env.size - 1)
        for lv in (0.05, 0.1):
            o = onset(env, lv, tk)
            out[f"onset_{int(lv * 1e3)}nm"] = o
            out[f"trip_minus_onset_{int(lv * 1e3)}nm_ticks"] = None if o is None else int(trip - o)
        out["envelope_at_stop_um"] = float(env[tk])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0-9", help="foreign seeds, e.g. 0-9 or 0,3,5")
    ap.add_argument("--delays", default="1,2", help="extra delays [samples]")
    ap.add_argument("--json", help="write the per-run results as JSON")
    a = ap.parse_args(argv)
    seeds = (list(range(int(a.seeds.split("-")[0]), int(a.seeds.split("-")[1]) + 1)) if "-" in a.seeds
             else [int(x) for x in a.seeds.split(",")])
    tabs = {n: GainTable.load(DATA_DIR / f"{n}.json", check_stability=False) for n in ("bo_table", "rl_ppo_table")}
    rows = []
    t0 = time.time()
    for sd in seeds:
        for dl in (int(x) for x in a.delays.split(",")):
            for f in (30.0, 60.0):
                sets = [(n, t.gains_at(f)) for n, t in tabs.items()] + [("thesis", thesis_gains(f"sine{f:g}"))]
                for name, g in sets:
                    r = measure(sd, dl, f, name, g)
                    rows.append(r)
                    print(f"{r['stage']:26s} {r['reference']:7s} {name:12s} limit cycle {str(r['limit_cycle']):5s} "
                          f"stop {r['reason']:16s} at {r['stop_tick']}  trip-onset(100 nm) "
                          f"{r.get('trip_minus_onset_100nm_ticks')}  (50 nm) {r.get('trip_minus_onset_50nm_ticks')}",
                          flush=True)
    lc = [r for r in rows if r["limit_cycle"]]
    print(f"\n{len(rows)} runs, {len(lc)} limit-cycle when unguarded; {time.time() - t0:.0f} s")
    for lv in (100, 50):
        d = [r[f"trip_minus_onset_{lv}nm_ticks"] for r in lc if r.get(f"trip_minus_onset_{lv}nm_ticks") is not None]
        if d:
            print(f"trip - onset ({lv} nm) over the limit-cycling runs [ticks of 200 µs]: min {min(d)}, median "
                  f"{np.median(d):.0f}, p90 {np.percentile(d, 90):.0f}, max {max(d)}; n = {len(d)}")
    print("stop reasons of the limit-cycling runs:", {k: sum(r["reason"] == k for r in lc) for k in
                                                      sorted({r["reason"] for r in lc})})
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
