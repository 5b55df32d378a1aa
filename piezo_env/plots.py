"""Plots (matplotlib, imported lazily so that ``import piezo_env`` stays light)."""

from __future__ import annotations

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
