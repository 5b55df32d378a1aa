"""Markdown report with PNG plots of a diagnosis (matplotlib imported here only)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["write_report", "to_json"]


SCHEMA_KEYS = ("format", "nominal", "localization", "findings", "verdict")


def to_json(result, full: bool = False) -> dict:
    """The diagnosis as JSON: exactly the ``piezo-lab-diagnosis/1`` schema of the issue, or with
    ``full=True`` everything (tests, every candidate, effects overrides, timings)."""
    if not full:
        r = dict(result)
        strict = {"format": r["format"],
                  "nominal": {"nrmse_train": r["nominal"]["nrmse_train"], "nrmse_test": r["nominal"]["nrmse_test"]},
                  "localization": [{"kind": d["kind"], "where": d["where"], "residual_share": d["residual_share"]}
                                   for d in r["localization"]],
                  "findings": [{k: f[k] for k in ("effect", "parameters", "nrmse_test_before", "nrmse_test_after",
                                                  "delta_bic", "evidence")} for f in r["findings"]],
                  "verdict": list(r["verdict"])}
        return to_json(strict, full=True)
    def conv(o):  # noqa: E306
        if isinstance(o, dict):
            return {str(k): conv(v) for k, v in o.items()}
        if isinstance(o, (list, tuple)):
            return [conv(v) for v in o]
        if isinstance(o, (np.floating,)):
            return float(o)
        if isinstance(o, (np.integer,)):
            return int(o)
        if isinstance(o, np.ndarray):
            return conv(o.tolist())
        if isinstance(o, float) and not np.isfinite(o):
            return None
        return o

    return conv(dict(result))


def write_report(result, directory, name: str = "diagnosis") -> Path:
    """Write ``<directory>/<name>.md`` with time, spectrum, loop and localisation plots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.signal import welch

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    det = result.details
    model, nom, fin = det["model"], det["nominal"], det["final"]
    y = model.ys[0]
    t = model.t
    p_nom = model.predict(nom)[0]
    p_fin = model.predict(fin)[0]
    e0 = y - p_nom
    e1 = y - p_fin
    te = np.asarray(model.te, dtype=bool)
    edges = np.flatnonzero(np.diff(np.r_[0, te.astype(int), 0]))
    spans = [(t[a], t[min(b, t.size - 1)]) for a, b in zip(edges[::2], edges[1::2])]
    plots = []
    # time plot
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    ax[0].plot(t, y, lw=0.6, label="measured y0")
    ax[0].plot(t, p_fin, lw=0.6, label="model (final)")
    for a_, b_ in spans:
        ax[0].axvspan(a_, b_, color="0.85", lw=0)
    ax[0].set_ylabel("y0 [µm]")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, 1e3 * e0, lw=0.5, label="residual, calibrated nominal")
    ax[1].plot(t, 1e3 * e1, lw=0.5, label="residual, with findings")
    for i_, (a_, b_) in enumerate(spans):
        ax[1].axvspan(a_, b_, color="0.85", lw=0, label="held out" if i_ == 0 else None)
    ax[1].set_ylabel("residual [nm]")
    ax[1].set_xlabel("t [s]")
    ax[1].legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(d / f"{name}_time.png", dpi=110)
    plt.close(fig)
    plots.append(("Time: measurement, model and residuals (grey: held-out rows)", f"{name}_time.png"))
    # spectra
    fig, ax = plt.subplots(figsize=(8, 4.5))
    nper = int(min(4096, max(64, len(e0) // 8)))
    for e, lab in ((e0, "calibrated nominal"), (e1, "with findings")):
        f, P = welch(e - e.mean(), fs=model.fs, nperseg=nper)
        ax.loglog(f[1:], np.sqrt(P[1:]) * 1e3, lw=0.8, label=lab)
    ax.set_xlabel("f [Hz]")
    ax.set_ylabel("residual ASD [nm/√Hz]")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(d / f"{name}_spectrum.png", dpi=110)
    plt.close(fig)
    plots.append(("Residual amplitude spectral density before/after", f"{name}_spectrum.png"))
    # loop plot
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.5))
    u = model.u[:, 0]
    ax[0].plot(u, y, lw=0.4, label="measured")
    ax[0].plot(u, p_fin, lw=0.4, label="model")
    ax[0].set_xlabel("u0 [V]")
    ax[0].set_ylabel("y0 [µm]")
    ax[0].legend()
    ax[1].plot(u, 1e3 * e0, ",", alpha=0.5, label="nominal")
    ax[1].plot(u, 1e3 * e1, ",", alpha=0.5, label="with findings")
    ax[1].set_xlabel("u0 [V]")
    ax[1].set_ylabel("residual [nm]")
    ax[1].legend(markerscale=20)
    fig.tight_layout()
    fig.savefig(d / f"{name}_loop.png", dpi=110)
    plt.close(fig)
    plots.append(("Loop (u0 → y0) and residual against the command", f"{name}_loop.png"))
    # tests: xcorr, coherence, ARX band
    cur = det["tests"]["_curves"]
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    lags, r, bound = cur["xcorr"]
    ax[0].stem(lags, r)
    ax[0].axhline(bound, color="r", ls="--")
    ax[0].axhline(-bound, color="r", ls="--")
    ax[0].set_title("prewhitened u-e cross-correlation")
    ax[0].set_xlabel("lag [samples]")
    f, C = cur["coherence"]
    ax[1].semilogx(f[1:], C[1:])
    ax[1].set_title("coherence u-e")
    ax[1].set_xlabel("f [Hz]")
    arx = cur["arx"]
    if "freq" in arx:
        ax[2].plot(arx["freq"], arx["gain"], label="|B| of the ARX error model")
        ax[2].fill_between(arx["freq"], np.maximum(arx["gain_lo"], 0), arx["gain_hi"], alpha=0.3, label="±2σ")
        ax[2].set_xlabel("f [Hz]")
        ax[2].set_ylabel("µm/V")
        ax[2].legend()
    fig.tight_layout()
    fig.savefig(d / f"{name}_tests.png", dpi=110)
    plt.close(fig)
    plots.append(("Residual tests of the calibrated nominal", f"{name}_tests.png"))
    # markdown
    res = result
    cov = res.get("coverage", {})
    L = ["# Mismatch diagnosis", "", f"Verdict: **{', '.join(res['verdict'])}**", ""]
    if res.get("reason"):
        L += [f"Reason: {res['reason']}.", ""]
    L += [f"Held-out part: {res['recording'].get('split', '')} split, {res['recording'].get('test_samples', '')} of "
          f"{res['recording']['n']} samples; coverage {'holds' if cov.get('ok', True) else 'does NOT hold'}"
          + (f" ({cov['reason']})" if cov.get("reason") else "") + ".", ""]
    for ax_, c_ in cov.get("axes", {}).items():
        L.append(f"- {ax_}: training range {c_['train_range_v'][0]:.3g} … {c_['train_range_v'][1]:.3g} V; held-out "
                 f"outside it {100 * c_['test_outside_range_share']:.1f} %, faster than training "
                 f"{100 * c_['test_faster_than_train_share']:.1f} %, power outside the training band "
                 f"{100 * c_['test_power_outside_train_band']:.1f} %")
    L += ["",
         "| | NRMSE train | NRMSE test |", "|---|---|---|",
         f"| uncalibrated twin | {res['nominal']['uncalibrated_nrmse_train']:.4g} | {res['nominal']['uncalibrated_nrmse_test']:.4g} |",
         f"| calibrated nominal | {res['nominal']['nrmse_train']:.4g} | {res['nominal']['nrmse_test']:.4g} |",
         f"| with findings | {res['final']['nrmse_train']:.4g} | {res['final']['nrmse_test']:.4g} |", "",
         "## Findings", "", "| effect | parameters | NRMSE test before → after | ΔBIC |", "|---|---|---|---|"]
    for f_ in res["findings"]:
        L.append(f"| {f_['effect']} | `{json.dumps(to_json(f_['parameters'], full=True))}` | {f_['nrmse_test_before']:.4g} → "
                 f"{f_['nrmse_test_after']:.4g} | {f_['delta_bic']:.4g} |")
    L += ["", "## Localisation (Holm-adjusted, share of residual variance)", "",
          "| kind | where | residual share | p_adj |", "|---|---|---|---|"]
    for l_ in res["localization"]:
        L.append(f"| {l_['kind']} | {l_['where']} | {l_['residual_share']:.3f} | {l_.get('p_adj', float('nan')):.2g} |")
    tst = res["tests"]
    L += ["", "## Tests of the calibrated nominal residual", "",
          f"- Ljung-Box (20 lags): Q = {tst['ljung_box']['Q']:.4g}, p = {tst['ljung_box']['p']:.3g}",
          f"- prewhitened cross-correlation: max |r| = {tst['xcorr']['max_abs_r']:.3g} at lag {tst['xcorr']['lag_of_max']} "
          f"(95 % bound {tst['xcorr']['bound_95']:.3g}), p_adj = {tst['xcorr']['p_adj']:.3g}",
          f"- coherence: max {tst['coherence']['max']:.3g} at {tst['coherence']['f_of_max_hz']:.4g} Hz, p_adj = {tst['coherence']['p_adj']:.3g}",
          f"- ARX error model: input share {100 * tst['arx']['input_share']:.1f} %, p_adj = {tst['arx']['p_adj']:.3g}", "",
          "## All candidates (first round, on top of the calibrated nominal)", "",
          "| effect | ΔBIC | held-out gain | parameters |", "|---|---|---|---|"]
    for k, v in sorted(res["candidates"].items(), key=lambda kv: kv[1]["delta_bic"]):
        L.append(f"| {k} | {v['delta_bic']:.4g} | {100 * v['test_gain']:.1f} % | `{json.dumps(to_json(v['parameters'], full=True))}` |")
    L += [""]
    for cap, fn in plots:
        L += [f"### {cap}", "", f"![{cap}]({fn})", ""]
    L += ["## Twin parameters (`effects` section)", "", "```toml", "[effects]"]
    for k, v in res["effects"].items():
        L.append(f"{k.split('.', 1)[1]} = {v!r}")
    L += ["```", ""]
    if res.get("plant", {}).get("kept"):
        L += ["## Re-identified linear dynamics (plant_dynamics)", "", "| path | DC gain [µm/V] | f_n [Hz] | ζ | pole |",
              "|---|---|---|---|---|"]
        for k, v in res["plant"]["paths"].items():
            L.append(f"| {k} | {v['dc_gain_um_per_v']:.4g} | {v.get('f_n_hz', float('nan')):.4g} | "
                     f"{v.get('zeta', float('nan')):.3g} | {v['pole']:.4g} |")
        L += [""]
    out = d / f"{name}.md"
    out.write_text("\n".join(L))
    return out
