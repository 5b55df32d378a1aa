"""Benchmark: Gymnasium env steps per second (the figures of README's speed table and docs/ENV.md).

Not a test (no timing assertions anywhere). Zero actions (the thesis gains), the best of
``--repeat`` windows of ``--seconds`` each (the least disturbed on a shared machine). The
single env goes through ``gymnasium.make`` (its wrappers included), the vector env through
``gymnasium.make_vec(..., vectorization_mode="vector_entry_point")`` (the native batched env).
Usage::

    .venv/bin/python scripts/bench_env.py [--env piezo_env/PiezoStage-v0] [--n-envs 64] [--json out/bench_env.json]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _rate(step, n_per_step: int, seconds: float, repeat: int) -> float:
    best = 0.0
    for _ in range(repeat):
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            step()
            n += n_per_step
        best = max(best, n / (time.perf_counter() - t0))
    return best


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="piezo_env/PiezoStage-v0", help="a registered piezo_env id")
    ap.add_argument("--n-envs", type=int, default=64, help="stages of the native vector env (default 64)")
    ap.add_argument("--seconds", type=float, default=3.0, help="length of one measuring window [s]")
    ap.add_argument("--repeat", type=int, default=3, help="windows per figure, the best kept")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = ap.parse_args(argv)
    if a.n_envs < 1 or a.seconds <= 0 or a.repeat < 1:
        ap.error("--n-envs and --repeat must be >= 1 and --seconds > 0")
    import gymnasium as gym

    import piezo_env  # noqa: F401  (registers the ids)

    env = gym.make(a.env)
    env.reset(seed=0)
    zero = np.zeros(env.action_space.shape, np.float32)

    def single_step():
        _, _, terminated, truncated, _ = env.step(zero)
        if terminated or truncated:
            env.reset()

    single_step()  # warm-up (numba cache load)
    single = _rate(single_step, 1, a.seconds, a.repeat)
    env.close()

    venv = gym.make_vec(a.env, num_envs=a.n_envs, vectorization_mode="vector_entry_point")
    venv.reset(seed=0)
    vzero = np.zeros(venv.action_space.shape, np.float32)
    venv.step(vzero)  # warm-up; the vector env resets finished stages itself
    vector = _rate(lambda: venv.step(vzero), a.n_envs, a.seconds, a.repeat)
    venv.close()

    out = {"env": a.env, "single_steps_per_s": single, "n_envs": a.n_envs, "vector_env_steps_per_s": vector,
           "vector_over_single": vector / single, "seconds": a.seconds, "repeat": a.repeat}
    print(f"{a.env}: single {single:,.0f} steps/s; native vector n={a.n_envs} {vector:,.0f} env-steps/s "
          f"({vector / single:.1f}x the single env)")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
