"""Would a period comparison tell a forced response from a limit cycle? (docs/HARDWARE.md, "False stops")

On the unguarded recordings that ``scripts/prove_workflow.py --check-stops-only`` leaves in
``--out`` (``*/unguarded_*/*.csv``), replay the oscillation detector and, at the tick where it
trips, compare its 40-tick window of the 400 Hz high-passed error h with the same window one exact
reference period D earlier (D: the smallest lag ≥ 25 ticks at which the reference repeats to 1 pm
over the window):

    rho = RMS(h(k) − h(k − D)) / RMS(h(k))      (0: h repeats with the reference; ~1.4: unrelated)

A forced response to the reference repeats (rho small); a limit cycle at its own frequency does not.
Prints, per recording, the trip tick, the window's RMS and rho on the tripping path, and rho's range
over the rest of the run (every 40 ticks, windows above the 50 nm floor).

    .venv/bin/python scripts/oscillation_periodicity.py --out out/workflow
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.signal import lfilter

from piezo_env.control.oscillation import OscillationDetector, highpass_biquad
from piezo_env.recording import read_recording

W = 40          # the detector's window [ticks]
D_MIN = 25      # references up to 200 Hz
D_MAX = 1000    # 0.2 s


def period_ticks(r, k) -> int:
    """Smallest lag D in D_MIN..D_MAX at which r's window ending at k repeats to 1 pm (0: none, or r constant)."""
    seg = r[k - W + 1:k + 1]
    if seg.max() - seg.min() < 1e-3:
        return 0
    for d in range(D_MIN, min(D_MAX, k - W + 1) + 1):
        if np.all(np.abs(seg - r[k - W + 1 - d:k + 1 - d]) <= 1e-6):
            return d
    return 0


def rho(h, k, d) -> tuple[float, float]:
    now = h[k - W + 1:k + 1]
    e = float(np.sqrt(np.mean(now ** 2)))
    return e, float(np.sqrt(np.mean((now - h[k - W + 1 - d:k + 1 - d]) ** 2))) / e


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="out/workflow", help="the --out folder of scripts/prove_workflow.py")
    a = ap.parse_args(argv)
    b0, b1, b2, a1, a2 = highpass_biquad(400.0, 5000.0)
    files = sorted(Path(a.out).glob("*/unguarded_*/*.csv"))
    if not files:
        raise SystemExit(f"no unguarded recordings under {a.out}: run scripts/prove_workflow.py --check-stops-only first")
    print("| recording | trip tick | D [ticks] | RMS at trip [nm] | rho at trip | rho later (min-max, windows > 50 nm) |")
    print("|---|---|---|---|---|---|")
    for f in files:
        rec = read_recording(f)
        keep = np.asarray(rec["flag"]) != 3
        r, y0, y1 = (np.asarray(rec[c], dtype=float)[keep] for c in ("r", "y0", "y1"))
        det = OscillationDetector()
        k = det.run(r, y0, y1)
        name = f"{f.parent.parent.name}/{f.parent.name}/{f.stem}"
        if k is None:
            print(f"| {name} | no trip | | | | |")
            continue
        p = int(np.argmax(det.rms_um))
        h = lfilter([b0, b1, b2], [1.0, a1, a2], r - (y0, y1)[p])
        d = period_ticks(r, k)
        if not d:
            print(f"| {name} | {k} | none | {1e3 * det.rms_um[p]:.0f} | – | – |")
            continue
        e, q = rho(h, k, d)
        later = [rho(h, j, d) for j in range(k + W, r.size, W)]
        later = [x for en, x in later if en > 0.05]
        span = f"{min(later):.2f}-{max(later):.2f}" if later else "–"
        print(f"| {name} | {k} | {d} | {1e3 * e:.0f} | {q:.2f} | {span} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
