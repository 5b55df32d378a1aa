"""Plots (matplotlib, imported lazily so that ``import piezo_env`` stays light)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:  # pragma: no cover - depends on the install
        raise ImportError("plots need matplotlib: pip install 'piezo-lab[plots]'") from e
    return plt


def _save(plt, fig, path) -> Path:
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def tracking_plot(result, path: str | Path, title: str = "") -> Path:
    """Reference and both paths (top), errors r − y in nm (bottom)."""
    plt = _plt()
    s = result.signals
    t = result.t
    fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    ax[0].plot(t, s["r"], "k", lw=1, label="r")
    ax[0].plot(t, s["y0_meas"], lw=0.8, label="y0 (path A, centre)")
    ax[0].plot(t, s["y1_meas"], lw=0.8, label="y1 (path B, edge)")
    ax[0].set_ylabel("position [µm]")
    ax[0].legend(loc="upper right", fontsize=8)
    m = result.reference.mask.astype(bool)
    for key, lab in (("y0_meas", "A"), ("y1_meas", "B")):
        e = 1e3 * (s["r"] - s[key])
        e[~m] = np.nan
        ax[1].plot(t, e, lw=0.7, label=f"e_{lab}, std {np.nanstd(e):.1f} nm")
    ax[1].set_ylabel("error r − y [nm]")
    ax[1].set_xlabel("t [s]")
    ax[1].legend(loc="upper right", fontsize=8)
    fig.suptitle(title)
    return _save(plt, fig, path)


def linearization_plot(panels, path: str | Path, title: str = "") -> Path:
    """u_ctrl against u_remain (observer, eq. 6.2) before and after linearization (Fig. 7-1…7-3).

    :param panels: list of (result, label), e.g. before and after.
    """
    plt = _plt()
    fig, ax = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 4), sharey=True, squeeze=False)
    for a, (res, lab) in zip(ax[0], panels):
        m = res.reference.mask.astype(bool)
        uc = res.signals["u_ctrl"][m]
        ur = res.signals["u_remain0"][m]
        slope, icpt = np.polyfit(uc, ur, 1)
        width = np.max(np.abs(ur - (slope * uc + icpt)))
        a.plot(uc, ur, lw=0.8)
        a.set_title(f"{lab}\nψ_obs = {slope:.2f}, max deviation from line {width:.3f} V", fontsize=9)
        a.set_xlabel("u_ctrl [V]")
    ax[0][0].set_ylabel("u_remain (eq. 6.2, DAQ-referred) [V]")
    fig.suptitle(title)
    return _save(plt, fig, path)


def hysteresis_loops_plot(results, path: str | Path, title: str = "", x="u0", y="u_remain0") -> Path:
    """Loops of u against u_remain for several open-loop runs (Fig. 3-1, 3-2)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for res in results:
        m = res.reference.mask.astype(bool)
        ax.plot(res.signals[x][m], res.signals[y][m], lw=0.8, label=res.reference.name)
    ax.set_xlabel(f"{x} [V]")
    ax.set_ylabel(f"{y} [V]")
    ax.legend(fontsize=8)
    ax.set_title(title)
    return _save(plt, fig, path)


# ---------------------------------------------------------------------------------------
# stability: Bode of the broken loops with their margins, σ̄(M) with the small-gain bound
# ---------------------------------------------------------------------------------------
#: the two broken loops of :func:`piezo_env.stability.small_gain` (key, description)
LOOPS = (("outer", "outer loop L_o, broken at u_ctrl (sync closed)"),
         ("sync", "sync loop L_s, broken at d (outer loop closed)"))


def _gm_text(m) -> str:
    from .stability import margin_texts

    return margin_texts(m)[0]


def _pm_text(m) -> str:
    from .stability import margin_texts

    return margin_texts(m)[1]


def _at(f, f0) -> int:
    """Index of the grid point f0 (loop_curves puts every margin frequency on the grid)."""
    return int(np.argmin(np.abs(f - f0)))


def bode_figure(curves: dict, res: dict, title: str = ""):
    """Bode diagram (|L| [dB] and ∠L [deg] against f [Hz], log axis up to Nyquist) of the outer
    loop and, with sync, of the sync loop (:func:`piezo_env.stability.loop_curves`), with the gain
    and phase margins of ``res`` (:func:`piezo_env.stability.small_gain`) marked: GM as the
    distance from |L| to 0 dB at the phase crossover, PM as the distance from −180° (mod 360°) to
    ∠L at the gain crossover. The marker lines carry gids ``<loop>_gm`` and ``<loop>_pm`` (their
    data are the plotted margins). Returns the open figure (the caller saves or closes it)."""
    plt = _plt()
    loops = [(k, d) for k, d in LOOPS if curves.get(k) is not None and res.get(k)]
    if not loops:
        raise ValueError("bode_figure: res has no margins (small_gain(..., with_margins=True) computes them)")
    f = np.asarray(curves["f_hz"])
    fn = float(f[-1])
    fig, ax = plt.subplots(2, len(loops), figsize=(6.8 * len(loops), 7.0), sharex=True, squeeze=False)
    for j, (key, desc) in enumerate(loops):
        L, m = np.asarray(curves[key]), res[key]
        with np.errstate(divide="ignore"):      # a loop without feedback is 0: −inf dB, not drawn
            mag = 20.0 * np.log10(np.abs(L))
        ph = np.degrees(np.unwrap(np.angle(L)))
        am, ap = ax[0][j], ax[1][j]
        am.semilogx(f, mag, "C0", lw=1.0, label="|L|", gid=f"{key}_mag")
        ap.semilogx(f, ph, "C0", lw=1.0, label="∠L", gid=f"{key}_phase")
        am.axhline(0.0, color="0.4", lw=0.7, ls="--", label="0 dB")
        lo, hi = math.floor((np.min(ph) + 180.0) / 360.0), math.ceil((np.max(ph) + 180.0) / 360.0)
        lines = [-180.0 + 360.0 * n for n in range(lo, hi + 1)]
        for i, v in enumerate([v for v in lines if np.min(ph) - 30.0 <= v <= np.max(ph) + 30.0]):
            ap.axhline(v, color="0.4", lw=0.7, ls="--", label="−180° + n·360°" if i == 0 else None)   # every one in view
        gm, pm = m["gain_margin"], m["phase_margin_deg"]
        if np.isfinite(gm):
            k = _at(f, m["f_phase_crossover_hz"])
            am.plot([f[k], f[k]], [mag[k], 0.0], "C3", lw=2.0, marker="o", ms=4, gid=f"{key}_gm", label=_gm_text(m))
            ap.plot([f[k]], [ph[k]], "C3", marker="o", ms=4, ls="none")
            for a in (am, ap):
                a.axvline(f[k], color="C3", lw=0.6, ls=":")
        else:
            am.plot([], [], " ", label=_gm_text(m))
        if np.isfinite(pm):
            k = _at(f, m["f_gain_crossover_hz"])
            ref = ph[k] - pm                       # the −180° + n·360° line that PM is measured from
            ap.plot([f[k], f[k]], [ref, ph[k]], "C2", lw=2.0, marker="o", ms=4, gid=f"{key}_pm", label=_pm_text(m))
            am.plot([f[k]], [mag[k]], "C2", marker="o", ms=4, ls="none")
            for a in (am, ap):
                a.axvline(f[k], color="C2", lw=0.6, ls=":")
        else:
            ap.plot([], [], " ", label=_pm_text(m))
        note = ""
        if m.get("open_loop_unstable_poles"):
            note = f"\n(the cut loop has {m['open_loop_unstable_poles']} unstable pole(s): margins only indicative)"
        am.set_title(f"{desc}\n{_gm_text(m)},\n{_pm_text(m)}{note}", fontsize=9)
        am.set_ylabel(r"$|L(e^{j\omega T_s})|$ [dB]")
        ap.set_ylabel(r"$\angle L(e^{j\omega T_s})$ [deg]")
        ap.set_xlabel("frequency [Hz]")
        for a in (am, ap):
            a.grid(True, which="both", alpha=0.3)
            a.set_xlim(f[0], fn)
            a.legend(fontsize=7, loc="lower left")
    verdict = (f"nominal closed loop {'stable' if res['stable'] else 'UNSTABLE'} "
               f"(largest pole |z| = {res['spectral_radius']:.4f})")
    fig.suptitle(f"{title}\n{verdict}" if title else verdict, fontsize=10)
    return fig


def sigma_figure(curves: dict, res: dict, title: str = ""):
    """σ̄(M(e^{jωTs})) against f [Hz] (:func:`piezo_env.stability.loop_curves`) with the peak
    (‖M‖∞ and its frequency, gid ``sigma_peak``) and the small-gain bound 1 (gid ``sigma_bound``:
    the weight W/ψ is inside M, so the test is ‖M‖∞ < 1), and the verdict of ``res`` in the title.
    Returns the open figure."""
    plt = _plt()
    f = np.asarray(curves["f_hz"])
    s = np.asarray(curves["sigma_m"])
    fig, ax = plt.subplots(figsize=(8, 4.8))
    positive = bool(np.any(s > 0))           # σ̄ ≡ 0 without feedback: no log axis for it
    (ax.loglog if positive else ax.semilogx)(f, s, "C0", lw=1.0, label="σ̄(M)", gid="sigma_m")
    ax.axhline(1.0, color="C3", lw=1.0, ls="--", gid="sigma_bound", label="small-gain bound ‖M‖∞ < 1")
    k = _at(f, res["f_peak_hz"])
    peak = "‖M‖∞" if res["stable"] else "peak σ̄ (no ‖M‖∞: nominally unstable)"
    ax.plot([f[k]], [s[k]], "C3", marker="o", ms=6, ls="none", gid="sigma_peak",
            label=f"{peak} = {res['peak_sigma']:.3f} at {res['f_peak_hz']:.1f} Hz")
    ax.plot([], [], " ", label=f"σ̄(M) at {f[0]:.3g} Hz: {s[0]:.3f}")
    if res["stable"]:
        verdict = "certified (robustly stable)" if res["robust"] else "NOT certified"
        cert = (f"‖M‖∞ = {res['hinf']:.3f} {'<' if res['robust'] else '≥'} 1: {verdict}; certified residue "
                f"1/‖T_I‖∞ = {100 * res['max_relative_uncertainty']:.1f} % of ψ")
    else:
        cert = f"NOT certified: nominal closed loop UNSTABLE (largest pole |z| = {res['spectral_radius']:.4f})"
    ax.set_title(f"{title}\n" + r"$\bar\sigma(M(e^{j\omega T_s}))$" + f", W/ψ = {float(np.max(res['w_rel'])):.2f}: {cert}", fontsize=9)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel(r"$\bar\sigma(M(e^{j\omega T_s}))$ [V/V]")
    ax.set_xlim(f[0], f[-1])
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    if positive:
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    return fig


def stability_plots(loop, res: dict, outdir: str | Path, title: str = "", prefix: str = "stability") -> list[Path]:
    """Write ``<prefix>_bode.png`` (:func:`bode_figure`) and ``<prefix>_sigma.png``
    (:func:`sigma_figure`) for a :func:`piezo_env.stability.small_gain` result ``res`` of ``loop``."""
    from .stability import loop_curves

    plt = _plt()
    curves = loop_curves(loop, res)
    outdir = Path(outdir)
    return [_save(plt, bode_figure(curves, res, title), outdir / f"{prefix}_bode.png"),
            _save(plt, sigma_figure(curves, res, title), outdir / f"{prefix}_sigma.png")]


# ---------------------------------------------------------------------------------------
# identification: the N4SID fit beside the chirp data
# ---------------------------------------------------------------------------------------
def identification_fit_figure(paths: dict, fs: float, title: str = ""):
    """The identified paths of eq. 5.14 beside their chirp data, one row per path
    (:class:`piezo_env.identify.linear.PathModel` with its estimation data ``u_est``, ``y_est``):
    measured y and the models' outputs from rest against time, and the empirical frequency
    response (:func:`~piezo_env.identify.linear.empirical_response`) against the models' (|G| [dB],
    ∠G [deg], log axis up to Nyquist). The row's title carries the N4SID fit % that
    ``piezo-lab identify`` prints. Returns the open figure.

    :param fs: sample rate of the recordings [Hz].
    """
    from .identify.linear import PATH_NAMES, empirical_response

    plt = _plt()
    names = [n for n in PATH_NAMES if n in paths and paths[n].u_est is not None]
    if not names:
        raise ValueError("identification_fit_figure: no path with its estimation data (u_est, y_est)")
    fig, ax = plt.subplots(len(names), 3, figsize=(15, 2.9 * len(names) + 0.9), squeeze=False,
                           gridspec_kw={"width_ratios": [1.6, 1.0, 1.0]})
    for i, name in enumerate(names):
        pm = paths[name]
        ai, ao = PATH_NAMES[name]
        u, y = np.asarray(pm.u_est, float), np.asarray(pm.y_est, float)
        fit = pm.fit_val_pct if pm.fit_val_pct == pm.fit_val_pct else pm.fit_est_pct
        t = np.arange(y.size) / fs
        at, am, ap = ax[i]
        at.plot(t, y, "k", lw=0.9, label="measured", gid=f"{name}_measured")
        at.plot(t, pm.simulate(u), "C1", lw=0.9, ls="--", gid=f"{name}_n4sid",
                label=f"N4SID model (order {pm.order}), fit {pm.fit_est_pct:.1f} %")
        at.plot(t, pm.simulate_structured(u), "C2", lw=0.9, ls=":", gid=f"{name}_structured",
                label=f"structured form (eqs. 5.20-5.22), fit {pm.structured_fit_est_pct:.1f} %")
        at.set_title(f"{name.upper()}: ũ_p{ai} → y{ao}, N4SID fit {fit:.1f} %", fontsize=9)
        at.set_ylabel(f"y{ao} [µm]")
        at.legend(fontsize=7, loc="best")
        fe, he = empirical_response(u, y, fs)
        fm = np.logspace(math.log10(fe[0] if fe.size else fs / u.size), math.log10(fs / 2.0), 800)
        hn = pm.frequency_response(fm, 1.0 / fs)
        hs = pm.structured_frequency_response(fm, 1.0 / fs)
        am.semilogx(fe, 20 * np.log10(np.abs(he)), "k.", ms=2.5, label="empirical (chirp DFT ratio)", gid=f"{name}_etfe")
        am.semilogx(fm, 20 * np.log10(np.abs(hn)), "C1", lw=1.0, label="N4SID model")
        am.semilogx(fm, 20 * np.log10(np.abs(hs)), "C2", lw=1.0, ls=":", label="structured form")
        ap.semilogx(fe, np.degrees(np.angle(he)), "k.", ms=2.5, label="empirical")
        ap.semilogx(fm, np.degrees(np.angle(hn)), "C1", lw=1.0, label="N4SID model")
        ap.semilogx(fm, np.degrees(np.angle(hs)), "C2", lw=1.0, ls=":", label="structured form")
        am.set_title(f"{name.upper()}: frequency response", fontsize=9)
        am.set_ylabel(f"|{name.upper()}| [dB re 1 µm/V]")
        ap.set_ylabel("phase [deg]")
        ap.set_ylim(-185, 185)
        am.legend(fontsize=7, loc="lower left")
        for a in (am, ap):
            a.set_xlim(fm[0], fs / 2.0)
        for a in (at, am, ap):
            a.grid(True, which="both", alpha=0.3)
    ax[-1][0].set_xlabel("t [s] (from the first aligned sample)")
    ax[-1][1].set_xlabel("frequency [Hz]")
    ax[-1][2].set_xlabel("frequency [Hz]")
    fig.suptitle(title, fontsize=10)
    return fig


def identification_fit_plot(paths: dict, path: str | Path, fs: float, title: str = "") -> Path:
    """Write :func:`identification_fit_figure` as a PNG."""
    plt = _plt()
    return _save(plt, identification_fit_figure(paths, fs, title), path)
