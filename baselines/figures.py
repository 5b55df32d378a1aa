"""Figures of the thesis reproduction (Fig. 3-1, 3-2, 7-1…7-3, 7-10…7-16 on the twin)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from piezo_env import Simulator, references
from piezo_env.control.gains import Gains
from piezo_env.plots import hysteresis_loops_plot, linearization_plot, tracking_plot

from .thesis import REFERENCES, TABLE_7_1, thesis_gains


def thesis_figures(params, out_dir, seed: int = 0, duration_s: float = 1.0, sync_mode: str = "stage2") -> list[Path]:
    """Write the reproduction's PNGs into ``out_dir`` and return their paths."""
    out = Path(out_dir)
    sim = Simulator(params)
    q = sim.plant_coeffs[0]  # compensator model with the reversible part q00 kept (the non-default)
    full = Simulator(params, controller_coeffs=np.stack([q, q * sim.params["hysteresis.scale_1"]]))
    paths = []
    for ref_name in REFERENCES:
        ref = references.by_name(ref_name, min(duration_s, 0.5))  # the stair ignores the duration
        for cfg in ("lin", "lin_sync"):
            res = sim.run(ref, thesis_gains(ref_name, cfg, sync_mode), seed=seed)
            paths.append(tracking_plot(res, out / f"tracking_{ref_name}_{cfg}.png", f"{ref_name}, {cfg} (Table 7-1 gains)"))
    # Fig. 7-1…7-3: open loop, u_ctrl against u_remain before and after linearization
    for f, (beta1, ka0, ka1) in TABLE_7_1.items():
        ref = references.sine_voltage(f, amplitude_v=1.0, n_cycles=6)
        off = sim.run(ref, Gains(compensation=False, sync_mode="off"), seed=seed)
        g_on = Gains(k_a0=ka0, k_a1=ka1, beta_f1=beta1, compensation=True, sync_mode="off")
        on = sim.run(ref, g_on, seed=seed)
        on_full = full.run(ref, g_on, seed=seed)
        paths.append(linearization_plot([(off, "before linearization"), (on, "after (hysteretic model, default)"),
                                         (on_full, "after (full model incl. reversible q00)")],
                                        out / f"linearization_{f:g}Hz.png", f"{f:g} Hz open loop, K_A0 = {ka0}, β1 = {beta1}"))
    # Fig. 3-1 and 3-2: the loss widens with frequency and with zigzag speed
    off = Gains(compensation=False, sync_mode="off")
    sines = [sim.run(references.sine_voltage(f, 1.25, n_cycles=4), off, seed=seed) for f in (10, 30, 60, 100, 200)]
    paths.append(hysteresis_loops_plot(sines, out / "loops_vs_frequency.png", "u vs u_remain, 2.5 V sines (Fig. 3-1)", y="u_remain0"))
    zz = [sim.run(references.triangle(2.5, v, n_cycles=2), off, seed=seed) for v in (10, 50, 100, 200)]
    paths.append(hysteresis_loops_plot(zz, out / "loops_vs_speed.png", "u vs u_remain, zigzags (Fig. 3-2)", y="u_remain0"))
    return paths
