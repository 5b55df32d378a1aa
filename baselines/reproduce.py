"""Reproduction of the thesis's chapter 7 on the twin (``piezo-lab evaluate --baseline thesis``).

Runs the three configurations (none, lin, lin_sync) at the stair and at 30, 60 and 100 Hz
with the Table 7-1 gains, over several seeds, and sets the results beside Tables
7-2…7-13. The comparison figure is the edge path B (docs/MODEL.md, "Which error the
tables report"); path A is reported beside it.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from piezo_env import Simulator, TwinParams, references
from piezo_env.evaluation import evaluate

from .thesis import CONFIGS, REFERENCES, THESIS_RESULTS, thesis_gains


def reproduce(params: TwinParams | None = None, seeds=(0, 1, 2), duration_s: float = 1.0,
              sync_mode: str = "stage2", progress=None) -> dict:
    """Run all configurations × references; metrics are averaged over ``seeds``
    (``piezo_env.evaluation.evaluate``: one kernel batch per reference, configurations × seeds).

    :returns: ``{"results": [...], "thesis": THESIS_RESULTS, "settings": {...}}``.
    """
    sim = Simulator(params)
    results = []
    refs = [references.by_name(r, duration_s) for r in REFERENCES]
    gains = [[thesis_gains(r, cfg, sync_mode) for cfg in CONFIGS] for r in REFERENCES]
    for ref_name, batch in zip(REFERENCES, evaluate(sim, refs, gains, seeds)):
        for cfg, sr in zip(CONFIGS, batch):
            entry = {"config": cfg, "reference": ref_name, **sr.metrics, "seeds": list(seeds),
                     "gains": sr.gains.as_dict()}
            pub = THESIS_RESULTS.get(cfg, {}).get(ref_name)
            if pub and pub["std_nm"]:
                entry["thesis_std_nm"] = pub["std_nm"]
                entry["ratio_b"] = entry["error_std_nm"]["b"] / pub["std_nm"]
            results.append(entry)
            if progress:
                progress(entry)
    checks = acceptance(results)
    return {"results": results, "thesis": THESIS_RESULTS, "checks": checks,
            "settings": {"seeds": list(seeds), "duration_s": duration_s, "sync_mode": sync_mode,
                         "params_digest": sim.params.digest(), "compared_path": "b"}}


def acceptance(results: list[dict]) -> dict:
    """The reproduction targets: final config within ±50 % of the published std; no-sync edge ≥ 2.5× sync."""
    by = {(r["config"], r["reference"]): r for r in results}
    out = {}
    for ref in REFERENCES:
        fin = by.get(("lin_sync", ref))
        nos = by.get(("lin", ref))
        if not fin:
            continue
        ratio = fin.get("ratio_b", math.nan)
        sync_gain = nos["error_std_nm"]["b"] / fin["error_std_nm"]["b"] if nos else math.nan
        out[ref] = {"ratio_to_thesis": ratio, "within_50pct": bool(0.5 <= ratio <= 1.5),
                    "nosync_over_sync_edge": sync_gain, "sync_factor_ok": bool(sync_gain >= 2.5)}
    return out


def format_table(report: dict) -> str:
    """Plain-text table: twin beside thesis, with the ratio column."""
    lines = [f"{'config':9s} {'reference':9s} {'std A':>8s} {'std B':>8s} {'thesis':>7s} {'B/thes':>7s} "
             f"{'sync':>7s} {'range B [nm]':>18s} {'thesis range':>16s}  flags"]
    for r in report["results"]:
        pub = THESIS_RESULTS.get(r["config"], {}).get(r["reference"])
        th = f"{pub['std_nm']:7.1f}" if pub and pub["std_nm"] else "      -"
        ratio = f"{r['ratio_b']:7.2f}" if "ratio_b" in r else "      -"
        rng = r["error_range_nm"]["b"]
        prng = f"[{pub['range_nm'][0]:.1f}, {pub['range_nm'][1]:.1f}]" if pub else "-"
        flags = []
        if r["diverged"]:
            flags.append("DIVERGED")
        if r["counts"]["amplifier_limit"]:
            flags.append(f"amp-limit x{r['counts']['amplifier_limit']}")
        if r["counts"]["daq_out_clip"]:
            flags.append(f"daq-clip x{r['counts']['daq_out_clip']}")
        lines.append(f"{r['config']:9s} {r['reference']:9s} {r['error_std_nm']['a']:8.1f} {r['error_std_nm']['b']:8.1f} "
                     f"{th} {ratio} {r['sync_std_nm']:7.1f} {f'[{rng[0]:.1f}, {rng[1]:.1f}]':>18s} {prng:>16s}  {' '.join(flags)}")
    lines.append("")
    lines.append("checks (final config lin_sync, edge path B):")
    for ref, c in report["checks"].items():
        lines.append(f"  {ref:8s} twin/thesis = {c['ratio_to_thesis']:.2f} ({'within' if c['within_50pct'] else 'OUTSIDE'} ±50 %), "
                     f"no-sync/sync edge error = {c['nosync_over_sync_edge']:.2f} ({'≥' if c['sync_factor_ok'] else '<'} 2.5)")
    return "\n".join(lines)


def write_json(report: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    return path
