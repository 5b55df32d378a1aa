"""The outer loop's valley on the twin (docs/RL.md, "The outer loop's valley and the γ coordinate").

Prints (1) the tracking error max(std_A, std_B) [nm] on a Ki × β_f grid around a gain table's row
at one frequency (a 0.6 s sine, noise seed 0: the diagonal V-shaped valley), and (2) the best
γ = Ki·β_f/(1 − β_f) [V/µm per tick] when one other gain is moved over its range (γ* barely moves).

    .venv/bin/python scripts/rl_valley_scan.py --frequency 30 --table tuners/data/bo_table.json
"""

from __future__ import annotations

import argparse

import numpy as np

from piezo_env import Simulator, references
from piezo_env.control.gains import Gains
from tuners.gaintable import GainTable

MOVES = {"k_a0": [5, 20, 40, 65, 100], "k_a1": [5, 20, 43, 80], "beta_f1": [0.6, 0.8, 0.9, 0.956, 0.99],
         "kp": [0.4, 0.55, 0.8, 1.2], "beta_f": [0.65, 0.72, 0.77, 0.82, 0.87], "sync_ki": [0.05, 0.15, 0.29, 0.4],
         "sync_kp": [0.0, 0.1, 0.3]}


def worst_path_nm(sim, ref, gains) -> np.ndarray:
    runs = sim.run_batch([ref] * len(gains), gains, [0] * len(gains))
    return np.array([max(r.metrics["error_std_nm"]["a"], r.metrics["error_std_nm"]["b"]) for r in runs])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frequency", type=float, default=30.0, help="sine frequency [Hz] (default 30)")
    ap.add_argument("--table", default="tuners/data/bo_table.json", help="gain table whose row is the base")
    ap.add_argument("--n", type=int, default=15, help="grid points per axis (default 15)")
    a = ap.parse_args()
    base = GainTable.load(a.table).gains_at(a.frequency).as_dict()
    sim, ref = Simulator(), references.sine(a.frequency, 0.6)
    kis, bfs = np.linspace(0.15, 0.35, a.n), np.linspace(0.6, 0.9, a.n)
    e = worst_path_nm(sim, ref, [Gains.from_dict({**base, "ki": k, "beta_f": b}) for b in bfs for k in kis])
    e = e.reshape(len(bfs), len(kis))
    print(f"max(std_A, std_B) [nm] at {a.frequency:g} Hz, other gains from {a.table}")
    print("beta_f \\ Ki " + " ".join(f"{k:6.3f}" for k in kis))
    for b, row in zip(bfs, e):
        i = int(np.argmin(row))
        print(f"{b:10.3f}  " + " ".join(f"{v:6.1f}" for v in row)
              + f"   best Ki {kis[i]:.3f}, gamma {kis[i] * b / (1 - b):.3f}")
    gam = np.linspace(0.70, 1.0, 61)

    def best_gamma(d):
        bf = d["beta_f"]
        err = worst_path_nm(sim, ref, [Gains.from_dict({**d, "ki": g * (1 - bf) / bf}) for g in gam])
        i = int(np.argmin(err))
        return gam[i], err[i]

    g0, e0 = best_gamma(base)
    print(f"\nbest gamma at the table's row: {g0:.3f} ({e0:.2f} nm); moving one gain:")
    for k, vals in MOVES.items():
        print(f"  {k:8s} " + "  ".join(f"{v:g}: {best_gamma({**base, k: v})[0]:.3f}" for v in vals))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
