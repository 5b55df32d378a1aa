"""Speed benchmark of the twin (``piezo-lab bench``), measured in one process.

What is measured (the shortest of at least ``repeat`` runs, default 10, continued until 1 s
of measured time, with :func:`time.perf_counter`, after warming numba up; on a shared
machine the minimum is the figure least disturbed by other tenants, as :mod:`timeit`
recommends):

* ``closed_loop_ticks_per_s`` — one stage, a 10 s episode (50,000 ticks at 5 kHz) of the
  thesis controller (Table 7-1, 30 Hz row) on sine30, ``record=False``: the kernel call
  :func:`piezo_env.loop.kernel.run_batch` on arrays packed exactly as
  :meth:`Simulator.run_batch` packs them (checked against it during the warm-up).
* ``simulator_run_ticks_per_s`` — the same episode through :meth:`Simulator.run`
  (packing, noise generation and metrics included).
* ``reference_ticks_per_s`` — the plain-Python reference
  (:mod:`piezo_env.loop.reference`) on the first 2,000 ticks of the same episode.
* ``speedup`` — closed-loop ÷ reference ticks/s.
* ``preisach_samples_per_s`` — :func:`piezo_env.hysteresis.preisach.preisach_run` on 10^6
  random-walk samples (polynomial Everett function of the twin).
* ``batch64_ticks_per_s`` — 64 stages × 10 s through :meth:`Simulator.run_batch`,
  ``record=False``: total stage-ticks per second.
* ``peak_memory_mb_10s_episode`` — :mod:`tracemalloc` peak of one recorded 10 s episode
  through :meth:`Simulator.run` (NumPy allocations; the kernel itself allocates nothing
  per tick).
* ``realtime_factor`` — closed-loop ticks/s ÷ the 5 kHz loop rate.
* ``small_gain_ms`` — one robust-stability check of the same gains,
  :func:`piezo_env.stability.small_gain` with ``with_margins=False`` (what every BO trial
  calls as its constraint), and ``small_gain_vs_episode``: that time ÷ one episode through the
  kernel (so the check's share of a trial can be read off).

* ``csv_read_s`` / ``csv_pandas_s`` / ``csv_read_vs_pandas`` — :func:`piezo_env.recording.read_recording`
  of a 60 s two-axis CSV recording (300,000 rows of t, u0, y0, u1, y1, ve0, ve1, r as the
  writer writes them) against ``pandas.read_csv(path, comment="#")`` of the same file, both in
  this process (the reader's strict checks included; the ratio is the figure, the seconds
  depend on the machine).

Targets: ``closed_loop_ticks_per_s ≥ 2e7``, ``speedup ≥ 200`` and ``csv_read_vs_pandas ≤ 2``. ``quick=True`` runs
shorter episodes (a smoke test; numbers less precise): 1 s episodes, 500 reference ticks,
10^5 Preisach samples, 8 stages in the batch, a 6 s CSV, best of 2 unless ``repeat`` is given; the keys stay the same and
``setup`` records the sizes used.
"""

from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

TARGETS = {"closed_loop_ticks_per_s": 2e7, "speedup": 200.0}
#: upper bounds (the others are lower bounds)
MAX_TARGETS = {"csv_read_vs_pandas": 2.0}


def _best_of(fn, repeat: int = 3, budget_s: float = 1.0, max_runs: int = 2000) -> float:
    """Shortest wall time [s] of at least ``repeat`` calls of ``fn()``, continued until
    ``budget_s`` of measured time have passed (at most ``max_runs`` calls), as
    :meth:`timeit.Timer.autorange` does: one 10 s episode takes ~2.5 ms, so a few calls can
    all fall into another tenant's burst on a shared machine. ``fn`` returns its own measured
    time and may prepare untimed state."""
    best = math.inf
    spent = 0.0
    runs = 0
    while runs < repeat or (spent < budget_s and runs < max_runs):
        dt = fn()
        best = min(best, dt)
        spent += dt
        runs += 1
    return best


def _kernel_batch(sim, ref, gains, seed: int):
    """The kernel batch Simulator.run_batch builds for one stage (record=False), ready to advance."""
    from .loop.batch import KernelBatch
    from .control.gains import GainSchedule

    sched = gains if isinstance(gains, GainSchedule) else GainSchedule.constant(gains)
    starts, gv = sched.arrays(ref.n)
    kb = KernelBatch(sim, 1, ref.n)
    kb.r[0] = ref.values
    kb.mask[0] = ref.mask
    kb.set_noise(0, seed)
    kb.set_schedule(starts, gv[None])
    return kb


def numba_cache_stale_sources() -> list[str]:
    """Sources of the kernel's callees that are newer than its on-disk numba cache.

    Numba's cache keys a compiled function on its own file only: editing an inlined or
    called helper in another file (hysteresis, plant, control, layout constants) leaves
    the cached kernel running the old code until ``kernel.py`` changes or the
    ``__pycache__`` (or ``NUMBA_CACHE_DIR``) is cleared.  Call after the kernel was loaded.
    Returns the paths (relative to the project) newer than the cache index; [] if none
    or if the cache cannot be located.
    """
    from .loop.kernel import run_batch

    try:
        index = Path(run_batch._cache._cache_file._index_path)
    except AttributeError:
        return []
    if not index.exists():
        return []
    t_cache = index.stat().st_mtime
    root = Path(__file__).resolve().parent
    deps = [root / "loop" / "kernel.py", root / "layout.py"]
    for sub in ("control", "plant", "hysteresis"):
        deps += sorted(p for p in (root / sub).glob("*.py") if p.name != "relay_grid.py")
    return [str(p.relative_to(root.parent)) for p in deps if p.exists() and p.stat().st_mtime > t_cache]


def _random_walk(n: int, u_lo: float, u_hi: float, seed: int = 0) -> np.ndarray:
    """Random walk (step std 0.05 V) folded back into [u_lo, u_hi]."""
    rng = np.random.default_rng(seed)
    span = u_hi - u_lo
    w = 0.5 * span + np.cumsum(rng.normal(0.0, 0.05, n))
    w = np.mod(w, 2 * span)
    return u_lo + np.where(w > span, 2 * span - w, w)


def _csv_bench(duration_s: float, repeat: int) -> tuple[float, float, int]:
    """(read_recording [s], pandas.read_csv [s], rows) on a two-axis CSV of ``duration_s``."""
    import tempfile

    import pandas as pd

    from .recording import Recording, read_recording, write_recording

    n = int(round(duration_s * 5000))
    rng = np.random.default_rng(0)
    k = np.arange(n)
    data = {"t": k / 5000.0, "u0": 3 * np.sin(k / 50), "y0": 12 * np.sin(k / 50) + rng.normal(0, 1e-3, n),
            "u1": 2.5 * np.cos(k / 40), "y1": 11 * np.cos(k / 40) + rng.normal(0, 1e-3, n),
            "ve0": rng.normal(0, 0.5, n), "ve1": rng.normal(0, 0.5, n), "r": 10 * np.sin(k / 50)}
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "bench.csv"
        write_recording(Recording(data, {"axes": "2", "source": "piezo-lab bench"}), path)

        def ours():
            t = time.perf_counter()
            read_recording(path)
            return time.perf_counter() - t

        def theirs():
            t = time.perf_counter()
            pd.read_csv(path, comment="#")
            return time.perf_counter() - t

        ours(), theirs()  # warm the page cache and both code paths
        return _best_of(ours, repeat, budget_s=0.0), _best_of(theirs, repeat, budget_s=0.0), n


def run_bench(json_path: str | os.PathLike | None = None, quick: bool = False, repeat: int | None = None) -> dict:
    """Measure the speed figures (see the module docstring); print a table; optionally write JSON."""
    import numba

    from . import references
    from .control.gains import Gains
    from .hysteresis.everett import KIND_POLY
    from .hysteresis.preisach import preisach_run
    from .loop.reference import reference_run
    from .metrics import summarize
    from .simulator import Simulator
    from .stability import small_gain

    episode_s = 1.0 if quick else 10.0
    n_ref = 500 if quick else 2000
    n_preisach = 100_000 if quick else 1_000_000
    n_batch = 8 if quick else 64
    if repeat is None:
        repeat = 2 if quick else 10
    if not (isinstance(repeat, int) and repeat >= 1):
        raise ValueError(f"repeat = {repeat!r}: a positive integer (runs per figure, the shortest is kept)")

    sim = Simulator()
    gains = Gains()  # thesis Table 7-1, 30 Hz row, linearization + sync
    ref = references.sine(30.0, duration_s=episode_s)
    fs_hz = 1.0 / sim.ts
    nt = ref.n

    # ---- warm-up (compile or load every kernel) and check of the kernel packing ----
    t0 = time.perf_counter()
    short = references.sine(30.0, duration_s=0.05, warmup_s=0.0)
    sim.run(short, gains, seed=0, record=True)
    sim.run_batch([short, short], [gains, gains], [0, 1])
    warm = _kernel_batch(sim, short, gains, 0)
    warm.advance(0, short.n)
    if summarize(warm.m[0]) != sim.run(short, gains, seed=0, record=False).metrics:
        raise RuntimeError("bench: the kernel batch no longer matches Simulator.run_batch; update bench._kernel_batch")
    u_walk = _random_walk(n_preisach, sim.u_lo, sim.u_hi)
    coeffs = np.ascontiguousarray(sim.plant_coeffs[0])
    no_table = np.zeros((1, 1))
    preisach_run(u_walk[:100], KIND_POLY, coeffs, no_table, sim.u_lo, sim.u_hi, 1.0)
    reference_run(sim, short, gains, seed=0, n_ticks=50)
    small_gain(gains, sim.params, with_margins=False)
    warmup_s = time.perf_counter() - t0
    stale = numba_cache_stale_sources()

    # ---- closed loop, one stage, kernel call ----
    def kernel_once():
        kb = _kernel_batch(sim, ref, gains, 0)
        t = time.perf_counter()
        kb.advance(0, nt)
        return time.perf_counter() - t

    closed = nt / _best_of(kernel_once, repeat)

    def sim_once():
        t = time.perf_counter()
        sim.run(ref, gains, seed=0, record=False)
        return time.perf_counter() - t

    sim_run = nt / _best_of(sim_once, repeat)

    # ---- plain-Python reference ----
    def ref_once():
        t = time.perf_counter()
        reference_run(sim, ref, gains, seed=0, n_ticks=n_ref)
        return time.perf_counter() - t

    ref_rate = n_ref / _best_of(ref_once, repeat)

    # ---- Preisach operator alone ----
    def preisach_once():
        t = time.perf_counter()
        preisach_run(u_walk, KIND_POLY, coeffs, no_table, sim.u_lo, sim.u_hi, 1.0)
        return time.perf_counter() - t

    preisach_rate = n_preisach / _best_of(preisach_once, repeat)

    # ---- batch of stages ----
    refs = [ref] * n_batch
    gl = [gains] * n_batch
    seeds = list(range(n_batch))

    def batch_once():
        t = time.perf_counter()
        sim.run_batch(refs, gl, seeds, record=False)
        return time.perf_counter() - t

    batch_rate = n_batch * nt / _best_of(batch_once, repeat)

    # ---- the robust-stability constraint of a BO trial ----
    def small_gain_once():
        t = time.perf_counter()
        small_gain(gains, sim.params, with_margins=False)
        return time.perf_counter() - t

    small_gain_s = _best_of(small_gain_once, repeat)

    # ---- reading a recording: ours against pandas.read_csv on the same file ----
    csv_s, pandas_s, csv_rows = _csv_bench(6.0 if quick else 60.0, min(repeat, 5))

    # ---- memory of one recorded episode ----
    tracemalloc.start()
    tracemalloc.reset_peak()
    res = sim.run(ref, gains, seed=0, record=True)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    del res

    speedup = closed / ref_rate
    out = {
        "closed_loop_ticks_per_s": closed,
        "simulator_run_ticks_per_s": sim_run,
        "reference_ticks_per_s": ref_rate,
        "speedup": speedup,
        "preisach_samples_per_s": preisach_rate,
        "batch64_ticks_per_s": batch_rate,          # quick: 8 stages × 1 s (see setup)
        "peak_memory_mb_10s_episode": peak / 1e6,   # quick: a 1 s episode (see setup)
        "realtime_factor": closed / fs_hz,
        "small_gain_ms": small_gain_s * 1e3,
        "small_gain_vs_episode": small_gain_s / (nt / closed),
        "csv_read_s": csv_s,
        "csv_pandas_s": pandas_s,
        "csv_read_vs_pandas": csv_s / pandas_s,
        "targets": {**TARGETS, **MAX_TARGETS},
        "pass": {"closed_loop_ticks_per_s": bool(closed >= TARGETS["closed_loop_ticks_per_s"]),
                 "speedup": bool(speedup >= TARGETS["speedup"]),
                 "csv_read_vs_pandas": bool(csv_s / pandas_s <= MAX_TARGETS["csv_read_vs_pandas"])},
        "setup": {
            "quick": quick, "episode_s": episode_s, "episode_ticks": nt, "reference_ticks": n_ref,
            "preisach_samples": n_preisach, "batch_stages": n_batch, "csv_rows": csv_rows, "best_of": repeat, "warmup_s": warmup_s,
            "reference": ref.name, "gains": gains.as_dict(), "python": sys.version.split()[0],
            "numpy": np.__version__, "numba": numba.__version__, "machine": platform.machine(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
        },
    }
    out["numba_cache_stale_sources"] = stale
    out["all_targets_met"] = all(out["pass"].values())
    _print_table(out, n_batch, quick)
    if json_path is not None:
        path = Path(json_path)
        if path.parent and not path.parent.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2) + "\n")
    return out


def _print_table(out: dict, n_batch: int, quick: bool) -> None:
    s = out["setup"]
    rows = [
        ("closed loop, 1 stage (kernel)", f"{out['closed_loop_ticks_per_s']:.3e} ticks/s",
         f"target {TARGETS['closed_loop_ticks_per_s']:.0e}: {'PASS' if out['pass']['closed_loop_ticks_per_s'] else 'FAIL'}"),
        ("closed loop via Simulator.run", f"{out['simulator_run_ticks_per_s']:.3e} ticks/s", "packing + noise incl."),
        ("plain-Python reference", f"{out['reference_ticks_per_s']:.3e} ticks/s", f"{s['reference_ticks']} ticks"),
        ("speed-up kernel / reference", f"{out['speedup']:.1f} x",
         f"target {TARGETS['speedup']:.0f}: {'PASS' if out['pass']['speedup'] else 'FAIL'}"),
        ("Preisach operator (poly)", f"{out['preisach_samples_per_s']:.3e} samples/s", f"{s['preisach_samples']} random-walk samples"),
        (f"batch of {n_batch} stages", f"{out['batch64_ticks_per_s']:.3e} ticks/s", "stage-ticks, Simulator.run_batch"),
        (f"peak memory, {s['episode_s']:g} s recorded", f"{out['peak_memory_mb_10s_episode']:.1f} MB", "tracemalloc"),
        ("real-time factor", f"{out['realtime_factor']:.0f} x", "vs the 5 kHz loop"),
        ("robust-stability check", f"{out['small_gain_ms']:.2f} ms/call",
         f"small_gain(with_margins=False), = {out['small_gain_vs_episode']:.2f} x one {s['episode_s']:g} s episode"),
        (f"read_recording, {s['csv_rows']} CSV rows", f"{out['csv_read_s']:.3f} s",
         f"= {out['csv_read_vs_pandas']:.2f} x pandas.read_csv ({out['csv_pandas_s']:.3f} s); target <= "
         f"{MAX_TARGETS['csv_read_vs_pandas']:g}: {'PASS' if out['pass']['csv_read_vs_pandas'] else 'FAIL'}"),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    title = f"piezo-lab bench ({'quick' if quick else 'full'}; {s['episode_ticks']} ticks per episode, best of {s['best_of']})"
    print(title)
    print("-" * len(title))
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:>{w1}}  {c}")
    print(f"all targets met: {out['all_targets_met']}")
    if out["numba_cache_stale_sources"]:
        from .logs import get_logger

        get_logger("piezo_env.bench").warning(
            "the cached kernel is older than " + ", ".join(out["numba_cache_stale_sources"])
            + ": numba may be running stale code; delete piezo_env/**/__pycache__ (or NUMBA_CACHE_DIR) and re-run")


if __name__ == "__main__":  # pragma: no cover
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args()
    run_bench(a.json, a.quick)
