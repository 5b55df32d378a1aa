"""Tuning throughput: trials/s of one trial at a time (``--batch 0``) against batched trials
(``--batch N``), the same settings, sampler and SQLite storage, in one process, interleaved.

    .venv/bin/python scripts/bench_tune.py [--trials 96] [--batch 24] [--rounds 2]

Prints trials/s of each and their ratio (batched / one at a time) per round and the median.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import uuid
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tuners import bo  # noqa: E402


def rate(batch: int, trials: int, folder: str) -> float:
    cfg = bo.TuneConfig(frequencies_hz=[60.0], n_trials=trials, sampler="cmaes", seeds=[100, 101, 102, 103],
                        duration_s=0.5, tune_outer=True, paths="max", batch=batch,
                        storage=f"sqlite:///{folder}/b{uuid.uuid4().hex[:8]}.db", study_prefix="bench").validate()
    t = time.perf_counter()
    n = bo.run_worker(cfg)[60.0]
    return n / (time.perf_counter() - t)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=96)
    ap.add_argument("--batch", type=int, default=24)
    ap.add_argument("--rounds", type=int, default=2)
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        rate(a.batch, 24, d)                       # compile and warm the caches
        ratios = []
        for r in range(a.rounds):
            one = rate(0, a.trials, d)
            bat = rate(a.batch, a.trials, d)
            ratios.append(bat / one)
            print(f"round {r}: one at a time {one:6.1f} trials/s, batch {a.batch} {bat:6.1f} trials/s, "
                  f"ratio {bat / one:5.2f}", flush=True)
    print(f"median ratio batched / one at a time: {statistics.median(ratios):.2f} ({a.trials} trials, sqlite)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
