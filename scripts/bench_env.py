"""Benchmark: Gymnasium env steps per second, the compiled step against the NumPy step it replaced,
in one process (the figures of README's speed table and docs/ENV.md).

Not a test (no timing assertions anywhere). The actions that keep the thesis gains, the best of
``--repeat`` windows of ``--seconds`` each (the least disturbed on a shared machine), at each
``--decision-periods`` value. The single env goes through ``gymnasium.make`` (its wrappers
included); the vector env is the native batched env with ``--n-envs`` stages. "reference" is
``piezo_env.envs.reference`` (the step of commit 268d43b, frozen: NumPy, per-period copies):
``ReferenceEnv`` for the single env, ``reference_vector_step`` for the vector env, on the same
twin and configuration. Usage::

    .venv/bin/python scripts/bench_env.py [--n-envs 64] [--decision-periods 1 100] [--json out/bench_env.json]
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


def _thesis_action(cfg, n: int | None = None) -> np.ndarray:
    """The action that keeps the thesis gains (the env's base gains), float32 (batched for n stages)."""
    a = cfg.gains_to_action(cfg.base_gains).astype(np.float32)
    return a if n is None else np.repeat(a[None], n, axis=0)


def _single(env, seconds, repeat):
    env.reset(seed=0)
    zero = _thesis_action(env.unwrapped.cfg)

    def step():
        _, _, terminated, truncated, _ = env.step(zero)
        if terminated or truncated:
            env.reset()

    step()  # warm-up (numba cache load)
    return _rate(step, 1, seconds, repeat)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n-envs", type=int, default=64, help="stages of the native vector env (default 64)")
    ap.add_argument("--decision-periods", type=int, nargs="+", default=[1, 100],
                    help="ticks per step to measure (default 1 and 100)")
    ap.add_argument("--seconds", type=float, default=2.0, help="length of one measuring window [s]")
    ap.add_argument("--repeat", type=int, default=3, help="windows per figure, the best kept")
    ap.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = ap.parse_args(argv)
    if a.n_envs < 1 or a.seconds <= 0 or a.repeat < 1 or min(a.decision_periods) < 1:
        ap.error("--n-envs, --repeat and --decision-periods must be >= 1 and --seconds > 0")
    import gymnasium as gym
    from gymnasium.utils import seeding

    import piezo_env  # noqa: F401  (registers the ids)
    from piezo_env.envs.piezo_stage import PiezoStageVectorEnv
    from piezo_env.envs.reference import ReferenceEnv, RefStages, reference_vector_step

    rows = []
    for dp in a.decision_periods:
        # v0 at this decision period, its 0.5 s episode whole (a reset every 2500 ticks)
        env = gym.make("piezo_env/PiezoStage-v0", decision_period=dp, max_episode_steps=-(-2500 // dp))
        single = _single(env, a.seconds, a.repeat)
        ref_env = gym.wrappers.OrderEnforcing(ReferenceEnv(env.unwrapped))
        single_ref = _single(ref_env, a.seconds, a.repeat)
        env.close()

        venv = PiezoStageVectorEnv(a.n_envs, decision_period=dp)
        venv.reset(seed=0)
        vzero = _thesis_action(venv.cfg, a.n_envs)
        venv.step(vzero)  # warm-up; the vector env resets finished stages itself
        vector = _rate(lambda: venv.step(vzero), a.n_envs, a.seconds, a.repeat)
        st = RefStages(venv.sim, venv.cfg, a.n_envs)
        rngs = [seeding.np_random(i)[0] for i in range(a.n_envs)]
        for i in range(a.n_envs):
            st.start(i, rngs[i])

        def ref_vstep():
            _, _, te, tr, _ = reference_vector_step(st, venv._margins, vzero)
            for i in np.flatnonzero(te | tr):
                st.start(int(i), rngs[i])

        vector_ref = _rate(ref_vstep, a.n_envs, a.seconds, a.repeat)
        venv.close()
        sched = None
        if dp == 1:   # the registered loop-rate env (period_info=False: no per-tick metrics/gains dicts)
            env = gym.make("piezo_env/PiezoStageScheduling-v0")
            sched = _single(env, a.seconds, a.repeat)
            env.close()
        row = {"decision_period": dp, "single_steps_per_s": single, "scheduling_v0_steps_per_s": sched, "single_reference_steps_per_s": single_ref,
               "single_speedup": single / single_ref, "n_envs": a.n_envs, "vector_env_steps_per_s": vector,
               "vector_reference_env_steps_per_s": vector_ref, "vector_speedup": vector / vector_ref}
        rows.append(row)
        extra = "" if sched is None else f"; PiezoStageScheduling-v0 {sched:,.0f} steps/s ({sched / single_ref:.1f}x)"
        print(f"decision_period={dp}: single {single:,.0f} steps/s (reference {single_ref:,.0f}, "
              f"{single / single_ref:.1f}x){extra}; vector n={a.n_envs} {vector:,.0f} env-steps/s "
              f"(reference {vector_ref:,.0f}, {vector / vector_ref:.1f}x)", flush=True)
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({"rows": rows, "seconds": a.seconds, "repeat": a.repeat}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
