"""``piezo-lab evaluate --baseline NAME``: a compared method on the twin, beside the thesis.

Every baseline runs at the thesis's four references (stair, 30/60/100 Hz sines of
1.2 + 1.2 sin µm) with the same seeds, duration and scoring mask as the reproduction, and
the same compared figure (the edge path B, docs/MODEL.md). The comparison tables follow
the thesis's: error std (Fig. 7-23, 7-29, 7-35) and error range (Fig. 7-24, 7-30, 7-36),
each method's published number beside the twin's.
"""

from __future__ import annotations

import math
from functools import partial

from piezo_env import Simulator, TwinParams, references
from piezo_env.evaluation import evaluate

from .methods import BASELINES, calibrate_charge_feedback, get
from .published import PUBLISHED
from .thesis import REFERENCES

#: the thesis's comparison figures: (published key, std figure, range figure)
COMPARISON_FIGURES = (
    ("charge_feedback", "Fig. 7-23", "Fig. 7-24"),
    ("hybrid_observer", "Fig. 7-29", "Fig. 7-30"),
    ("simple_linearization", "Fig. 7-35", "Fig. 7-36"),
)


def simulator_for(name: str, params: TwinParams | None = None) -> Simulator:
    """The twin set up for a baseline (charge feedback calibrates its K·V_e + C first)."""
    b = get(name)
    if b.charge_feedback:
        cf, _ = calibrate_charge_feedback(params)
        return Simulator(params, charge_feedback=cf)
    return Simulator(params)


def evaluate_baseline(name: str, params: TwinParams | None = None, seeds=(0, 1, 2), duration_s: float = 1.0,
                      progress=None) -> dict:
    """Run one baseline at the thesis's references; metrics averaged over ``seeds``.

    :returns: ``{"baseline", "title", "results": [per reference], "published", "settings"}``.
    """
    b = get(name)
    sim = simulator_for(name, params)
    results = []
    for ref_name in REFERENCES:
        metrics, g = run_reference(b, sim, ref_name, seeds, duration_s)
        entry = {"baseline": name, "reference": ref_name, **metrics, "gains": g.as_dict()}
        pub = PUBLISHED.get(b.published or "", {})
        if pub:
            entry["published_std_nm"] = pub["std_nm"].get(ref_name)
            entry["published_range_nm"] = pub["range_nm"].get(ref_name)
        results.append(entry)
        if progress:
            progress(entry)
    extra = _extra_results(b, sim, params, seeds, duration_s) if b.extra_references else []
    return {"baseline": name, "title": b.title, "source": b.source, "notes": list(b.notes), "extra_results": extra,
            "charge_feedback": list(sim.charge_feedback) if sim.charge_feedback else None,
            "details": b.details(sim) if b.details else {},
            "results": results,
            "settings": {"seeds": list(seeds), "duration_s": duration_s, "params_digest": sim.params.digest(),
                         "compared_path": "b"}}


def run_reference(b, sim, ref_name: str, seeds, duration_s: float):
    """Run baseline ``b`` (its gains, feed-forward and runner) at one of the thesis's references on
    ``seeds``: ``(seed-averaged metrics, gains)``."""
    ref = references.by_name(ref_name, duration_s)
    g = b.gains(ref_name)
    ff = b.feedforward(sim, ref) if b.feedforward else None
    [[sr]] = evaluate(partial(b.run, sim), [ref], [g], seeds, u_ff=[ff])
    return sr.metrics, g


def _extra_results(b, sim, params, seeds, duration_s) -> list:
    """The method's own comparison signals (``Baseline.extra_references``), with the thesis's final
    configuration on the same signals (its Table 7-1 row nearest in log frequency)."""
    from .policy import thesis_gains_at

    th_sim = Simulator(params)
    refs = list(b.extra_references(duration_s))
    own = evaluate(partial(b.run, sim), refs, [b.gains(r.name) for r in refs], seeds)
    thesis = evaluate(th_sim, refs, [thesis_gains_at(r.freq_hz) for r in refs], seeds)
    # not reported to ``progress``: its bar counts the thesis's four references
    return [{"baseline": b.name, "reference": ref.name, **sr.metrics, "gains": sr.gains.as_dict(),
             "thesis": th.metrics} for ref, [sr], [th] in zip(refs, own, thesis)]


def evaluate_all(params: TwinParams | None = None, seeds=(0, 1, 2), duration_s: float = 1.0, names=None,
                 progress=None) -> dict:
    """Every baseline (or ``names``) on the same twin: ``{"methods": {name: report}}``."""
    names = list(BASELINES) if names is None else list(names)
    return {"methods": {n: evaluate_baseline(n, params, seeds, duration_s, progress) for n in names},
            "published": PUBLISHED}


def _f(x, nd=1, w=7):
    return f"{'-':>{w}s}" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:{w}.{nd}f}"


def _rng(r):
    return "-" if r is None else f"[{r[0]:.1f}, {r[1]:.1f}]"


def format_baseline(report: dict) -> str:
    """One baseline: twin (paths A, B, sync) beside its published numbers."""
    lines = [f"{report['baseline']}: {report['title']} ({report['source']})",
             f"{'reference':9s} {'std A':>7s} {'std B':>7s} {'pub.':>7s} {'sync':>7s} {'range B [nm]':>18s} "
             f"{'published range':>16s}  flags"]
    for r in report["results"]:
        flags = []
        if r["diverged"]:
            flags.append("DIVERGED")
        for k, v in r["counts"].items():
            if v:
                flags.append(f"{k} x{v}")
        lines.append(f"{r['reference']:9s} {_f(r['error_std_nm']['a'])} {_f(r['error_std_nm']['b'])} "
                     f"{_f(r.get('published_std_nm'))} {_f(r['sync_std_nm'])} {_rng(r['error_range_nm']['b']):>18s} "
                     f"{_rng(r.get('published_range_nm')):>16s}  {' '.join(flags)}")
    if report.get("extra_results"):
        lines.append("its own comparison signals, beside the thesis's controller on them (path A = centre, B = edge):")
        lines.append(f"{'reference':13s} {'std A':>7s} {'std B':>7s} {'thesis A':>8s} {'thesis B':>8s} {'range B [nm]':>18s} "
                     f"{'thesis range B':>18s}")
        for r in report["extra_results"]:
            t = r["thesis"]
            lines.append(f"{r['reference']:13s} {_f(r['error_std_nm']['a'])} {_f(r['error_std_nm']['b'])} "
                         f"{_f(t['error_std_nm']['a'], 1, 8)} {_f(t['error_std_nm']['b'], 1, 8)} "
                         f"{_rng(r['error_range_nm']['b']):>18s} {_rng(t['error_range_nm']['b']):>18s}"
                         + ("  DIVERGED" if r["diverged"] or t["diverged"] else ""))
    for n in report["notes"]:
        lines.append(f"note: {n}")
    for k, v in report.get("details", {}).items():
        lines.append(f"{k}: {v}")
    if report.get("charge_feedback"):
        k0, c0, k1, c1 = report["charge_feedback"]
        lines.append(f"charge feedback calibration: y0 = {k0:.4f}·V_e0 + {c0 * 1e3:.1f} nm, "
                     f"y1 = {k1:.4f}·V_e1 + {c1 * 1e3:.1f} nm (µm/V)")
    return "\n".join(lines)


def format_comparison(all_report: dict) -> str:
    """All methods on the twin (edge path B std, nm), then the thesis's comparison figures
    with the twin's numbers for the same pair of methods."""
    methods = all_report["methods"]
    head = f"{'method':22s} " + " ".join(f"{r:>9s}" for r in REFERENCES)
    lines = ["error std on the twin, edge path B [nm] (path A in parentheses)", head]
    for name, rep in methods.items():
        cells = []
        for r in rep["results"]:
            cells.append(f"{r['error_std_nm']['b']:5.1f}({r['error_std_nm']['a']:4.1f})" if not r["diverged"]
                         else f"{'DIVERGED':>9s}")
        lines.append(f"{name:22s} " + " ".join(f"{c:>9s}" for c in cells))
    th = methods.get("thesis")
    for key, fig_std, fig_rng in COMPARISON_FIGURES:
        pub, pub_th = PUBLISHED[key], PUBLISHED["thesis"]
        lines += ["", f"{fig_std} / {fig_rng}: {pub['source']} vs the thesis", head]
        lines.append(f"{'published ' + key[:12]:22s} " + " ".join(f"{_f(pub['std_nm'][r], 2, 9)}" for r in REFERENCES))
        lines.append(f"{'published thesis':22s} " + " ".join(f"{_f(pub_th['std_nm'][r], 2, 9)}" for r in REFERENCES))
        tw = methods.get(key) or next((rep for n, rep in methods.items() if n in BASELINES
                                        and BASELINES[n].published == key), None)
        if tw:
            lines.append(f"{'twin ' + key[:17]:22s} " + " ".join(f"{_f(e['error_std_nm']['b'], 2, 9)}" for e in tw["results"]))
        else:
            lines.append(f"{'twin ' + key[:17]:22s} (not implemented on the twin: published numbers only)")
        if th:
            lines.append(f"{'twin thesis':22s} " + " ".join(f"{_f(e['error_std_nm']['b'], 2, 9)}" for e in th["results"]))
        lines.append("ranges [nm]: published " + key + ": " + ", ".join(f"{r} {_rng(pub['range_nm'][r])}" for r in REFERENCES))
        if tw:
            lines.append("             twin " + key + ": " + ", ".join(f"{e['reference']} {_rng(e['error_range_nm']['b'])}"
                                                               for e in tw["results"]))
    return "\n".join(lines)


def comparison_plot(all_report: dict, path) -> str:
    """Grouped bars: error std (edge path B, log scale) per reference and method, twin vs published."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pathlib import Path

    methods = all_report["methods"]
    names = list(methods)
    fig, ax = plt.subplots(figsize=(10, 4.5))
    w = 0.8 / len(names)
    cmap = plt.get_cmap("tab20")  # more than the 10 default colours: the dark hues first, then the light ones
    for j, name in enumerate(names):
        vals = [e["error_std_nm"]["b"] if not e["diverged"] else math.nan for e in methods[name]["results"]]
        xs = [i + (j - len(names) / 2 + 0.5) * w for i in range(len(REFERENCES))]
        ax.bar(xs, vals, w, label=name, color=cmap((2 * j) % 20 + (2 * j) // 20))
        key = get(name).published
        if key:
            pub = [PUBLISHED[key]["std_nm"][r] for r in REFERENCES]
            ax.scatter([x for x, p in zip(xs, pub) if p], [p for p in pub if p], marker="_", s=200, color="k",
                       zorder=3, label="published" if j == 0 else None)
    ax.set_xticks(range(len(REFERENCES)), REFERENCES)
    ax.set_yscale("log")
    ax.set_ylabel("tracking error std, edge path B [nm]")
    ax.set_title("baselines on the twin (bars) and their published numbers (black ticks)")
    ax.legend(fontsize=8, ncol=2)
    ax.grid(True, axis="y", which="both", alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def tracking_plots(names, params, out_dir, ref_name: str = "sine60", duration_s: float = 0.3, seed: int = 0) -> list[str]:
    """Error of path B against time for each baseline at one reference (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pathlib import Path

    ref = references.by_name(ref_name, duration_s)
    fig, ax = plt.subplots(figsize=(10, 4))
    for name in names:
        b = get(name)
        sim = simulator_for(name, params)
        ff = b.feedforward(sim, ref) if b.feedforward else None
        res = b.run(sim, [ref], [b.gains(ref_name)], [seed], record=True, u_ff=None if ff is None else [ff])[0]
        e = 1e3 * (res.signals["r"] - res.signals["y1_meas"])
        ax.plot(ref.t, e, lw=0.8, label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error r − y1 (edge path B) [nm]")
    ax.set_title(f"baselines on the twin, {ref_name}")
    ax.legend(fontsize=8, ncol=3)
    ax.grid(True, alpha=0.3)
    out = Path(out_dir) / f"baselines_error_{ref_name}.png"
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return [str(out)]
