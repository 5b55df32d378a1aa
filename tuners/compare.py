"""Gain tables side by side on the twin (``piezo-lab compare``).

Every table is run at the thesis's references (stair, 30, 60, 100 Hz) and at frequencies
between breakpoints (default 20, 45, 80, 150 Hz), with the same seeds as ``piezo-lab
evaluate --baseline thesis`` (0, 1, 2; 1.0 s sines, first 0.1 s unscored; the stair of
``references.stair``). A table's gains at a sine of f Hz are ``table.gains_at(f)``; the
stair gets ``gains_at(0)``, the lowest row (the thesis runs its stair with the 30 Hz row).
Metrics are the seed means of the error std per laser path (A centre, B edge) and of the
sync error std, in nm. The robust margin of the interpolated gains is reported too.

The tuning targets, checked for every table against the first one (normally the
thesis): ≥ 30 % lower error std on both paths at 30, 60 and 100 Hz, and no worse at the
stair. And for every RL table (provenance ``tuner`` rl-…) against every BO table (optuna-…)
in the same run: within 15 % (ratio ≤ 1.15) on both paths at the stair, 30, 60 and 100 Hz.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Sequence

import numpy as np

THESIS_REFS = ("stair", "sine30", "sine60", "sine100")
BETWEEN_HZ = (20.0, 45.0, 80.0, 150.0)
#: ``compare --grid``: sines from 10 to 200 Hz besides the thesis's 30/60/100, rows and between rows of the
#: shipped tables; 12, 25, 35, 70, 90, 110, 140 and 190 Hz are in no tuner's objective (held out)
GRID_HZ = (10.0, 12.0, 15.0, 20.0, 25.0, 35.0, 45.0, 50.0, 70.0, 80.0, 90.0, 110.0, 125.0, 140.0, 150.0, 175.0,
           190.0, 200.0)
TARGET_REDUCTION = 0.30
#: the RL target: "the RL table comes within 15 % of BO" (error std, both paths, the thesis's references)
RL_WITHIN = 0.15


def load_table(spec: str, params=None):
    """``thesis`` (Table 7-1, built in) or a gain-table JSON file; returns (name, GainTable)."""
    from .gaintable import GainTable

    if spec == "thesis":
        return "thesis", GainTable.from_thesis()
    t = GainTable.load(spec, params=params)
    return Path(spec).stem, t


def reference_list(between_hz: Sequence[float] = BETWEEN_HZ, duration_s: float = 1.0):
    from piezo_env import references

    refs = [references.by_name(r, duration_s) for r in THESIS_REFS]
    have = {r.freq_hz for r in refs}
    refs += [references.sine(float(f), duration_s) for f in sorted(between_hz) if float(f) not in have]
    return refs


def evaluate(tables: dict, between_hz: Sequence[float] = BETWEEN_HZ, seeds=(0, 1, 2), duration_s: float = 1.0,
             params=None, progress=None) -> dict:
    """Run every table at every reference; one kernel batch per reference (tables × seeds,
    ``piezo_env.evaluation.evaluate``), metrics the seed means.

    :returns: ``{"results": [{"reference", "freq_hz", "table", "std_a_nm", "std_b_nm", "sync_std_nm",
        "diverged", "margin", "gains"}...], "targets": {...}, "settings": {...}}``.
    """
    from piezo_env import Simulator, evaluation
    from piezo_env.stability import small_gain

    sim = Simulator(params)
    names = list(tables)
    seeds = list(seeds)
    results = []
    refs = reference_list(between_hz, duration_s)
    gains = [[tables[n].gains_at(r.freq_hz) for n in names] for r in refs]
    for ref, batch in zip(refs, evaluation.evaluate(sim, refs, gains, seeds)):
        for n, sr in zip(names, batch):
            m = sr.metrics
            sg = small_gain(sr.gains, sim.params, with_margins=False)
            row = {"reference": ref.name, "freq_hz": ref.freq_hz, "table": n,
                   "std_a_nm": m["error_std_nm"]["a"], "std_b_nm": m["error_std_nm"]["b"],
                   "sync_std_nm": m["sync_std_nm"], "diverged": m["diverged"],
                   "margin": float(sg["max_relative_uncertainty"]), "gains": sr.gains.as_dict()}
            results.append(row)
            if progress:
                progress(row)
    dense = {n: dense_margins(tables[n], sim.params) for n in names}
    return {"tables": names, "results": results, "targets": targets(results, names), "dense_margin": dense,
            "grid_targets": grid_targets(results, names),
            "rl_vs_bo": rl_vs_bo(results, {n: tables[n].provenance for n in names}),
            "settings": {"seeds": seeds, "duration_s": duration_s, "between_hz": [float(f) for f in between_hz],
                         "params_digest": sim.params.digest(),
                         "provenance": {n: tables[n].provenance for n in names}}}


#: the dense grid of the robust-margin check: every 1 Hz from 10 to 200 Hz (rows and between rows)
DENSE_HZ = tuple(float(f) for f in range(10, 201))
MIN_MARGIN = 0.2


def dense_margins(table, params=None, freqs_hz: Sequence[float] = DENSE_HZ, min_margin: float = MIN_MARGIN) -> dict:
    """The robust margin 1/‖T_I‖∞ of the gains a scheduled controller runs at every frequency of
    ``freqs_hz`` (``table.gains_at(f)``, PCHIP in ln f between the rows): a table is only as safe
    as its worst interpolated point, not its rows.

    :returns: ``{"min_margin", "at_hz", "below": [Hz with margin < min_margin], "n": len(freqs_hz)}``.
    """
    from piezo_env.stability import small_gain

    ms = [float(small_gain(table.gains_at(float(f)), params, with_margins=False)["max_relative_uncertainty"])
          for f in freqs_hz]
    i = int(np.argmin(ms))
    return {"min_margin": ms[i], "at_hz": float(freqs_hz[i]), "n": len(ms), "threshold": float(min_margin),
            "below": [float(f) for f, m in zip(freqs_hz, ms) if m < min_margin]}


def _limit(ref: str) -> float:
    """The tuning target's largest ratio to the base table at a reference: no worse at the stair,
    :data:`TARGET_REDUCTION` lower at a sine."""
    return 1.0 if ref == "stair" else 1 - TARGET_REDUCTION


def targets(results: list[dict], names: list[str]) -> dict:
    """The tuning targets for every table against the first (≥ 30 % lower error std on both paths at
    30/60/100 Hz, no worse at the stair): ratios per path and pass/fail."""
    by = {(r["table"], r["reference"]): r for r in results}
    base = names[0]
    out = {}
    for n in names[1:]:
        rows = {}
        ok = True
        for ref in THESIS_REFS:
            b, t = by[(base, ref)], by[(n, ref)]
            ra, rb = t["std_a_nm"] / b["std_a_nm"], t["std_b_nm"] / b["std_b_nm"]
            good = max(ra, rb) <= _limit(ref) and not t["diverged"]
            need = "no worse (ratio <= 1)" if ref == "stair" else \
                f">= {TARGET_REDUCTION:.0%} lower (ratio <= {1 - TARGET_REDUCTION:.2f})"
            rows[ref] = {"ratio_a": ra, "ratio_b": rb, "met": bool(good), "target": need}
            ok &= good
        out[n] = {"against": base, "per_reference": rows, "all_met": bool(ok)}
    return out


def grid_targets(results: list[dict], names: list[str]) -> dict:
    """The tuning targets at EVERY reference of the run (the thesis's and the extra sines), for every table
    against the first: ≥ 30 % lower error std on both paths at each sine, no worse at the stair. A
    schedule is run between its rows too, so it is judged there too."""
    by = {(r["table"], r["reference"]): r for r in results}
    refs = list(dict.fromkeys(r["reference"] for r in results))
    base = names[0]
    out = {}
    for n in names[1:]:
        worst, missed = {}, []
        for ref in refs:
            b, t = by[(base, ref)], by[(n, ref)]
            r = max(t["std_a_nm"] / b["std_a_nm"], t["std_b_nm"] / b["std_b_nm"])
            worst[ref] = r
            if r > _limit(ref) or t["diverged"]:
                missed.append(ref)
        out[n] = {"against": base, "worst_ratio": worst, "missed": missed, "n": len(refs), "all_met": not missed}
    return out


def rl_vs_bo(results: list[dict], provenance: dict) -> dict:
    """The RL target: every RL table (``tuner`` rl-…) against every BO table (``tuner`` optuna-…),
    ratio RL/BO per path at the thesis's references, met when ≤ 1 + :data:`RL_WITHIN` on both paths everywhere."""
    by = {(r["table"], r["reference"]): r for r in results}
    kind = {n: str((p or {}).get("tuner", "")) for n, p in provenance.items()}
    out = {}
    for rl in (n for n, k in kind.items() if k.startswith("rl")):
        for bo in (n for n, k in kind.items() if k.startswith("optuna")):
            rows, ok = {}, True
            for ref in THESIS_REFS:
                t, b = by[(rl, ref)], by[(bo, ref)]
                ra, rb = t["std_a_nm"] / b["std_a_nm"], t["std_b_nm"] / b["std_b_nm"]
                good = ra <= 1 + RL_WITHIN and rb <= 1 + RL_WITHIN and not t["diverged"]
                rows[ref] = {"ratio_a": ra, "ratio_b": rb, "met": bool(good)}
                ok &= good
            out[f"{rl} vs {bo}"] = {"rl": rl, "bo": bo, "per_reference": rows, "all_met": bool(ok)}
    return out


def format_table(report: dict) -> str:
    names = report["tables"]
    by = {(r["table"], r["reference"]): r for r in report["results"]}
    refs = list(dict.fromkeys(r["reference"] for r in report["results"]))
    w = max(10, max(len(n) for n in names) + 1)
    head = f"{'reference':10s}" + "".join(f" | {n[:w]:>{w}s} A    B  sync" for n in names)
    lines = ["error std [nm] per laser path (A centre, B edge) and sync std [nm]; "
             f"seeds {report['settings']['seeds']}, sines {report['settings']['duration_s']:g} s", head,
             "-" * len(head)]
    for ref in refs:
        cells = []
        for n in names:
            r = by[(n, ref)]
            flag = "!" if r["diverged"] else " "
            cells.append(f" | {'':{w - 10}s}{r['std_a_nm']:6.2f} {r['std_b_nm']:5.2f} {r['sync_std_nm']:5.2f}{flag}")
        lines.append(f"{ref:10s}" + "".join(cells))
    lines.append("")
    lines.append("robust margin 1/||T_I||inf of the gains each table gives at these references "
                 "(breakpoint rows are tuned to >= their own constraint; between rows it is not enforced):")
    for n in names:
        rows = [by[(n, ref)] for ref in refs]
        low = min(rows, key=lambda r: r["margin"])
        lines.append(f"  {n:{w}s} min {low['margin']:.3f} at {low['reference']}  "
                     + " ".join(f"{r['reference']}={r['margin']:.3f}" for r in rows))
    for n, t in report["targets"].items():
        lines.append("")
        lines.append(f"{n} against {t['against']} (tuning targets: >= {TARGET_REDUCTION:.0%} lower error std at 30/60/100 Hz, no worse at the stair):")
        for ref, c in t["per_reference"].items():
            lines.append(f"  {ref:8s} ratio A {c['ratio_a']:.3f}  B {c['ratio_b']:.3f}  target {c['target']}: "
                         f"{'met' if c['met'] else 'NOT met'}")
        lines.append(f"  all targets {'met' if t['all_met'] else 'NOT met'}")
    for n, t in report.get("grid_targets", {}).items():
        lines.append("")
        lines.append(f"{n} against {t['against']} at all {t['n']} references (the larger ratio of paths A and B; target "
                     f"<= {1 - TARGET_REDUCTION:.2f} at each sine, <= 1 at the stair):")
        lines.append("  " + " ".join(f"{ref.replace('sine', '')}={r:.2f}" for ref, r in t["worst_ratio"].items()))
        lines.append(f"  {'met at every reference' if t['all_met'] else 'NOT met at ' + ', '.join(t['missed'])}")
    for key, t in report.get("rl_vs_bo", {}).items():
        lines.append("")
        lines.append(f"{t['rl']} against {t['bo']} (RL target: within {RL_WITHIN:.0%} of BO, ratio <= "
                     f"{1 + RL_WITHIN:.2f} on both paths):")
        for ref, c in t["per_reference"].items():
            lines.append(f"  {ref:8s} ratio A {c['ratio_a']:.3f}  B {c['ratio_b']:.3f}: {'met' if c['met'] else 'NOT met'}")
        lines.append(f"  RL target {'met' if t['all_met'] else 'NOT met'}")
    return "\n".join(lines)


def plot(report: dict, tables: dict, out_dir: str | Path) -> list[Path]:
    """error_std_vs_frequency.png (A, B, sync against f per table) and ka_vs_frequency.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharex=True)
    for n in report["tables"]:
        rows = sorted((r for r in report["results"] if r["table"] == n and r["freq_hz"] > 0), key=lambda r: r["freq_hz"])
        f = [r["freq_hz"] for r in rows]
        for ax, key, title in zip(axes, ("std_a_nm", "std_b_nm", "sync_std_nm"),
                                  ("path A (centre)", "path B (edge)", "sync y0 - y1")):
            ax.plot(f, [r[key] for r in rows], "o-", label=n)
            ax.set_title(f"error std, {title}")
    ticks = sorted({r["freq_hz"] for r in report["results"] if r["freq_hz"] > 0})
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    for ax in axes:
        ax.set_xscale("log")
        ax.set_xticks(ticks)
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("reference frequency [Hz]")
        ax.set_ylabel("std [nm]")
        ax.grid(True, which="both", alpha=0.3)
        for fb in (30, 60, 100):
            ax.axvline(fb, color="0.8", lw=0.8, zorder=0)
    axes[0].legend()
    fig.tight_layout()
    p = out / "error_std_vs_frequency.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(6, 4))
    lo = min(min(t.breakpoints_hz) for t in tables.values())
    hi = max(max(t.breakpoints_hz) for t in tables.values())
    fq = np.geomspace(lo / 1.2, hi * 1.2, 300)
    for n, t in tables.items():
        for key, ls in (("k_a0", "-"), ("k_a1", "--")):
            line, = ax.plot(fq, [getattr(t.gains_at(x), key) for x in fq], ls, label=f"{n} {key}")
            ax.plot(t.breakpoints_hz, [getattr(g, key) for g in t.gains], "o", color=line.get_color())
        if len(t) >= 2:
            fit = t.ka_fit("power")["k_a0"]
            ax.plot(fq, fit["a"] * fq ** -fit["b"], ":", color="k", lw=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("reference frequency [Hz]")
    ax.set_ylabel("K_A")
    ax.set_title("K_A against frequency (PCHIP in log f; dotted: power fit of K_A0)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    p = out / "ka_vs_frequency.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


def write_json(report: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, default=lambda o: None if isinstance(o, float) and math.isnan(o) else str(o)) + "\n")
    return path
