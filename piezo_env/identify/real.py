"""A displacement Preisach model from a real one-axis recording (issue 3 §3).

Published piezo data (``shared/data/real``) has a command ``u`` and a displacement ``y``
but no charge channel, so the thesis's loss observer (eqs. 4.8-4.9) cannot run. The model
fitted here is the classical displacement form of the same operator,

    y(t) = y_ref + F(u(t)),    F the Preisach operator of the factored Everett function
                               P(α, β) = (α − β)·Σ_{i+j≤3} q_ij α^i β^j  (P(α, α) = 0),

with the rows of eqs. 5.2-5.3 on every branch: after a maximum ``M`` the descending branch
gives ``y(M) − y(u) = P(M, u)``, after a minimum ``m`` the ascending branch gives
``y(u) − y(m) = P(u, m)`` (the mirror rows). Both are linear in ``q``.

Identifiability. A periodic excitation between two fixed levels (a sine, as both real data
sets are) has only two reversal values, so the rows sample ``P`` on the two lines α = M and
β = m of the Preisach triangle. There ``P`` is a quartic in one variable, 5 numbers per
line, one shared at the corner (M, m): the 10 coefficients have a rank of at most 8 (the
SVD below says how many the data carries). The fit is the minimum-norm least-squares
solution in the scaled variables (truncated SVD) and reproduces the measured loop; minor
loops inside it are *not* determined by such data, and the report says so.

Replay. After the first sample at the global maximum every relay with α ≤ M is up and
every other one down, whatever came before (wipe-out), the same state a rise from the
lower edge of the relay plane leaves. The model is therefore replayed from that sample
on, exactly, with no guess about the unknown history before the recording.

Split: the first ``train_fraction`` of the samples after that start are fitted, the rest
is held out. The residual is then taken apart: a linear drift in time, a part that follows
the velocity du/dt (rate dependence, which a rate-independent Preisach model leaves out),
the part locked to the excitation's period that neither explains (structure the
polynomial cannot follow), and what remains (noise, compared with the recording's own
noise floor when it has a quiet start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..hysteresis.everett import KIND_POLY, N_POLY
from ..hysteresis.preisach import preisach_run
from .common import InputDataError, as_signal
from .preisach_fit import _basis, unscale_everett, reversal_rows

_RCOND = 1e-8


@dataclass
class LoopFit:
    """A displacement Preisach fit of a one-axis recording.

    Units: ``u`` in the recording's command unit (V), ``y`` in its displacement unit (µm,
    or the sensor's raw unit when the file does not give a scale; percentages of the span
    are unit-free).
    """

    coeffs: np.ndarray             # q00 … q03 in the units of u and y
    rank: int                      # numerical rank of the scaled design matrix (of 10)
    singular_values: np.ndarray
    n_rows: int
    reversal_levels: list          # distinct maxima and minima used [u]
    start: int                     # first sample of the replay (the first global maximum)
    split: int                     # first held-out sample
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    model: np.ndarray              # y_ref + F(u) from ``start`` on (NaN before)
    span: float                    # measured displacement span (peak to peak)
    rms_pct: dict = field(default_factory=dict)    # {"train", "test"}: RMS error, % of span
    max_pct: dict = field(default_factory=dict)    # {"train", "test"}: max |error|, % of span
    residual: dict = field(default_factory=dict)   # shares of the residual variance and noise floor
    lag: int = 0                   # samples by which y lags u in the fit
    lag_candidates: dict = field(default_factory=dict)  # lag -> training RMS [% of span] tried by "auto"
    method: str = "rows after the first global maximum"  # or "replay from the first sample (least squares)"

    @property
    def error(self) -> np.ndarray:
        return self.y - self.model


def _cycle_locked(e: np.ndarray, period: int) -> np.ndarray:
    """The part of ``e`` that repeats with ``period`` samples (mean over cycles per phase)."""
    n = e.size - e.size % period
    if period < 2 or n < 2 * period:
        return np.zeros_like(e)
    mean = e[:n].reshape(-1, period).mean(axis=0)
    return np.resize(mean, e.size)


def _period_samples(u: np.ndarray) -> int:
    """Dominant period of the excitation [samples] from its spectrum."""
    x = u - u.mean()
    spec = np.abs(np.fft.rfft(x))
    spec[0] = 0.0
    k = int(np.argmax(spec))
    return int(round(x.size / k)) if k > 0 else 0


def residual_breakdown(t, u, e, quiet_noise=None) -> dict:
    """Shares of the residual variance: drift (linear in t), rate (in du/dt and its sign),
    period-locked structure beyond those, and the rest. Each share is the variance
    explained by that stage of a sequential least-squares decomposition."""
    var = float(np.var(e))
    out = {"rms": float(np.sqrt(np.mean(e**2))), "variance": var}
    if var == 0.0:
        return out
    r = e - e.mean()
    A = np.column_stack([t - t.mean()])
    c, *_ = np.linalg.lstsq(A, r, rcond=None)
    drift = A @ c
    r1 = r - drift
    du = np.gradient(u, t)
    B = np.column_stack([du, np.sign(du)])
    c2, *_ = np.linalg.lstsq(B, r1, rcond=None)
    rate = B @ c2
    r2 = r1 - rate
    period = _period_samples(u)
    locked = _cycle_locked(r2, period) if period else np.zeros_like(r2)
    r3 = r2 - locked
    out.update({
        "drift_share": float(np.var(drift) / var), "drift_per_s": float(c[0]),
        "rate_share": float(np.var(rate) / var),
        "period_locked_share": float(np.var(locked) / var), "period_samples": int(period),
        "remainder_share": float(np.var(r3) / var), "remainder_rms": float(np.std(r3)),
    })
    if quiet_noise is not None:
        out["noise_floor_rms"] = float(quiet_noise)
    return out


def fit_loop(u, y, t=None, *, train_fraction: float = 0.7, min_reversal: float | None = None,
             quiet_until: int | None = None, lag="auto", max_lag: int | None = None, start: str = "auto") -> LoopFit:
    """Fit ``y = y_ref + F(u)`` (module doc) and measure the loop error on train and held-out parts.

    :param u: command [V] (or the file's unit), one axis.
    :param y: displacement [µm] (or raw sensor units).
    :param t: time [s]; default ``arange(n)``.
    :param train_fraction: share of the samples after the replay start that are fitted (0.2…0.95).
    :param min_reversal: smallest command move that counts as a reversal (default 1 % of the span).
    :param quiet_until: samples before the excitation starts, whose std is the noise floor
        (default: the samples before |u| first exceeds 1 % of its span, if there are ≥ 100).
    :param lag: samples by which y lags u (a transport lag: amplifier, sensor, or a file whose
        u is the commanded rather than the measured voltage), an int ≥ 0 or ``"auto"``: the lag
        in 0…``max_lag`` with the lowest *training* RMS (coarse grid, then every sample around
        the best). The held-out part never informs it.
    :param max_lag: largest lag tried by ``"auto"`` [samples] (default 1/20 of the excitation period).
    :param start: where the replay starts and how the model is fitted. ``"global_max"``: at
        the first global maximum, rows of eqs. 5.2-5.3 (a periodic excitation); ``"first"``:
        at the first sample, from the state of a rise from below the recording's minimum (a
        recording from rest), by least squares of the replayed operator, which is linear in the
        Everett coefficients: any excitation, including rising or decaying amplitude (first-order
        reversal curves); ``"auto"`` (default): ``"global_max"`` when the first global maximum
        lies in the first half of the recording and its training part has maxima and minima,
        else ``"first"``.
    :raises InputDataError: NaN, unequal lengths, a constant signal, too few reversals.
    """
    if start not in ("auto", "global_max", "first"):
        raise InputDataError(f"start = {start!r}: use 'auto', 'global_max' or 'first'")
    if start == "auto":
        start = _auto_start(np.asarray(u, dtype=float), train_fraction, min_reversal)
    u = as_signal(u, "u", min_len=10)
    y = as_signal(y, "y", u.size)
    t = np.arange(u.size, dtype=float) if t is None else as_signal(t, "t", u.size)
    if quiet_until is None:
        moving = np.flatnonzero(np.abs(u - u[0]) > 0.01 * float(u.max() - u.min()))
        quiet_until = int(moving[0]) if moving.size and moving[0] >= 100 else 0
    noise = float(np.std(y[:quiet_until])) if quiet_until >= 100 else None
    if lag == "auto":
        hi = max(1, _period_samples(u) // 20) if max_lag is None else int(max_lag)
        if hi < 0:
            raise InputDataError(f"max_lag = {max_lag}: must be >= 0")
        step = max(1, hi // 10)
        fits = {}

        def trial(d):
            if d not in fits:
                fits[d] = _fit(u, y, t, d, train_fraction, min_reversal, noise, start)
            return fits[d].rms_pct["train"]

        best = min(range(0, hi + 1, step), key=trial)
        best = min(range(max(0, best - step + 1), min(hi, best + step - 1) + 1), key=trial)
        fit = fits[best]
        fit.lag_candidates = {d: f.rms_pct["train"] for d, f in sorted(fits.items())}
        return fit
    if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
        raise InputDataError(f"lag = {lag!r}: must be 'auto' or an integer number of samples >= 0")
    return _fit(u, y, t, int(lag), train_fraction, min_reversal, noise, start)


def _auto_start(u: np.ndarray, train_fraction: float, min_reversal) -> str:
    """``"global_max"`` for a periodic excitation, ``"first"`` for a rising/decaying one (fit_loop doc)."""
    if u.ndim != 1 or u.size < 10 or not np.all(np.isfinite(u)):
        return "global_max"  # the checks of _fit name the problem
    span = float(u.max() - u.min())
    if not span > 0:
        return "global_max"
    tol = 0.01 * span if min_reversal is None else float(min_reversal)
    first = int(np.flatnonzero(u >= u.max() - tol)[0])
    if first > u.size // 2:
        return "first"
    split = first + int(train_fraction * (u.size - first))
    from .preisach_fit import turning_points

    kinds = [k for _, k in turning_points(u[first:split], tol)]
    return "global_max" if (1 in kinds and -1 in kinds) else "first"


def _fit(u, y, t, lag: int, train_fraction, min_reversal, noise, start="global_max") -> LoopFit:
    """:func:`fit_loop` for one lag: y[k + lag] is paired with u[k]."""
    if start == "first":
        return _fit_replay(u, y, t, lag, train_fraction, min_reversal, noise)
    if lag:
        if lag >= u.size // 2:
            raise InputDataError(f"lag = {lag} samples: longer than half the recording")
        u, y, t = u[:-lag], y[lag:], t[:-lag]
    if not (0.2 <= train_fraction <= 0.95):
        raise InputDataError(f"train_fraction = {train_fraction}: must be in [0.2, 0.95]")
    span_u = float(u.max() - u.min())
    if not span_u > 0:
        raise InputDataError("the command u is constant: no hysteresis loop to fit")
    tol = 0.01 * span_u if min_reversal is None else float(min_reversal)
    # the replay starts at the first sample within tol of the global maximum
    start = int(np.flatnonzero(u >= u.max() - tol)[0])
    n_after = u.size - start
    split = start + int(train_fraction * n_after)
    if split - start < 10 or u.size - split < 10:
        raise InputDataError("too few samples after the first global maximum to fit and hold out")
    us, ys = u[start:split], y[start:split]
    a1, b1, d1, maxima = reversal_rows(us, ys, tol)            # descending rows: P(M, u)
    a2n, b2n, d2, minima = reversal_rows(-us, -ys, tol)       # ascending rows, mirrored
    alpha = np.r_[a1, -b2n]
    beta = np.r_[b1, -a2n]
    target = np.r_[d1, d2]
    levels = sorted({float(v) for v in np.round(maxima, 6)} | {float(-m) for m in np.round(minima, 6)})
    if alpha.size < N_POLY or len(maxima) == 0 or len(minima) == 0:
        raise InputDataError(f"the training part has {len(maxima)} maxima and {len(minima)} minima "
                             f"({alpha.size} rows): need at least one of each and {N_POLY} rows")
    lo, hi = float(u.min()), float(u.max())
    c, h = 0.5 * (hi + lo), 0.5 * (hi - lo)
    M = _basis((alpha - c) / h, (beta - c) / h)
    Uu, sv, Vt = np.linalg.svd(M, full_matrices=False)
    rank = int(np.sum(sv > _RCOND * sv[0]))
    r = Vt[:rank].T @ ((Uu[:, :rank].T @ target) / sv[:rank])   # minimum-norm least squares
    q = unscale_everett(r, c, h)
    # replay from the first global maximum: the state a rise from the plane's lower edge leaves
    pad = 0.05 * span_u
    u_lo, u_hi = lo - pad, hi + pad
    x = u[start:]
    out = preisach_run(np.r_[x[0], x], KIND_POLY, q, np.zeros((1, 1)), u_lo, u_hi, 1.0)[1:]
    model = np.full(u.size, np.nan)
    model[start:] = out - out[0] + y[start]
    # anchor the offset on the training part (least squares; the start sample is one noisy point)
    model[start:] += float(np.mean(y[start:split] - model[start:split]))
    span = float(y[start:].max() - y[start:].min())
    err = y - model
    parts = {"train": slice(start, split), "test": slice(split, u.size)}
    rms = {k: 100.0 * float(np.sqrt(np.mean(err[s] ** 2))) / span for k, s in parts.items()}
    mx = {k: 100.0 * float(np.max(np.abs(err[s]))) / span for k, s in parts.items()}
    resid = residual_breakdown(t[start:], u[start:], err[start:], noise)
    return LoopFit(q, rank, sv, int(M.shape[0]), levels, start, split, t, u, y, model, span, rms, mx, resid, lag)


def _fit_replay(u, y, t, lag: int, train_fraction, min_reversal, noise) -> LoopFit:
    """:func:`fit_loop` with ``start="first"``: the replay from the first sample, fitted by least
    squares. ``F(u) = Σ r_j F_j(u)``: the operator is linear in its Everett function, so each scaled
    basis function ``(a_α − a_β) a_α^i a_β^j`` is replayed once (a rise from below the minimum,
    then the recording) and the training part fixes ``r`` (and the offset) by a truncated-SVD
    least squares."""
    from .preisach_fit import turning_points

    if lag:
        if lag >= u.size // 2:
            raise InputDataError(f"lag = {lag} samples: longer than half the recording")
        u, y, t = u[:-lag], y[lag:], t[:-lag]
    if not (0.2 <= train_fraction <= 0.95):
        raise InputDataError(f"train_fraction = {train_fraction}: must be in [0.2, 0.95]")
    lo, hi = float(u.min()), float(u.max())
    span_u = hi - lo
    if not span_u > 0:
        raise InputDataError("the command u is constant: no hysteresis loop to fit")
    tol = 0.01 * span_u if min_reversal is None else float(min_reversal)
    split = int(train_fraction * u.size)
    tp = turning_points(u[:split], tol)
    n_max = sum(1 for _, k in tp if k == 1)
    n_min = sum(1 for _, k in tp if k == -1)
    if n_max + n_min < 2 or split < 10 or u.size - split < 10:
        raise InputDataError(f"the training part has {n_max} maxima and {n_min} minima: need at least two "
                             f"reversals (raise train_fraction, or record more cycles)")
    c, h = 0.5 * (hi + lo), 0.5 * span_u
    pad = 0.05 * span_u
    u_lo, u_hi = lo - pad, hi + pad
    x = np.r_[u_lo, u]                     # a rise from below the minimum, then the recording
    cols = []
    for j in range(N_POLY):
        e = np.zeros(N_POLY)
        e[j] = 1.0
        cols.append(preisach_run(x, KIND_POLY, unscale_everett(e, c, h), np.zeros((1, 1)), u_lo, u_hi, 1.0)[1:])
    B = np.column_stack(cols + [np.ones(u.size)])
    Uu, sv, Vt = np.linalg.svd(B[:split], full_matrices=False)
    rank = int(np.sum(sv > _RCOND * sv[0]))
    coef = Vt[:rank].T @ ((Uu[:, :rank].T @ y[:split]) / sv[:rank])
    q = unscale_everett(coef[:N_POLY], c, h)
    model = B @ coef
    span = float(y.max() - y.min())
    err = y - model
    parts = {"train": slice(0, split), "test": slice(split, u.size)}
    rms = {k: 100.0 * float(np.sqrt(np.mean(err[s] ** 2))) / span for k, s in parts.items()}
    mx = {k: 100.0 * float(np.max(np.abs(err[s]))) / span for k, s in parts.items()}
    resid = residual_breakdown(t, u, err, noise)
    levels = sorted(float(round(u[i], 6)) for i, _ in tp)
    fit = LoopFit(q, min(rank, N_POLY), sv, int(split), levels, 0, split, t, u, y, model, span, rms, mx, resid, lag)
    fit.method = "replay from the first sample (least squares)"
    return fit


def format_fit(fit: LoopFit, name: str = "", unit: str = "µm") -> str:
    """A short text report of the fit and what is left in the residual."""
    r = fit.residual
    dt = float(np.median(np.diff(fit.t))) if fit.t.size > 1 else math.nan
    lines = [f"{name}: displacement Preisach fit, E(α,α)=0 ({fit.method}), {fit.n_rows} rows, reversal levels "
             f"{[round(v, 3) for v in fit.reversal_levels]}",
             f"  lag of y behind u: {fit.lag} samples ({fit.lag * dt:.4g} s)"
             + (f", chosen on the training part from {len(fit.lag_candidates)} candidates "
                f"(lag 0: train RMS {fit.lag_candidates.get(0, math.nan):.2f} % of span)" if fit.lag_candidates else ""),
             f"  design rank {fit.rank} of {N_POLY} (singular values {np.array2string(fit.singular_values, precision=2)});"
             + (" minor loops are not determined by this data" if fit.rank < N_POLY else ""),
             f"  loop error, % of the {fit.span:.3g} {unit} span: train RMS {fit.rms_pct['train']:.2f} "
             f"(max {fit.max_pct['train']:.2f}), held-out RMS {fit.rms_pct['test']:.2f} (max {fit.max_pct['test']:.2f})",
             f"  residual {r['rms']:.4g} {unit} RMS: drift {100 * r.get('drift_share', 0):.1f} % "
             f"({r.get('drift_per_s', 0):.3g} {unit}/s), rate (du/dt) {100 * r.get('rate_share', 0):.1f} %, "
             f"period-locked structure {100 * r.get('period_locked_share', 0):.1f} %, "
             f"rest {100 * r.get('remainder_share', 0):.1f} % ({r.get('remainder_rms', math.nan):.3g} {unit} RMS)",
             "  (a single excitation frequency cannot separate rate dependence from a static shape error "
             "that follows the branch direction)"]
    if "noise_floor_rms" in r:
        lines.append(f"  noise floor before the excitation: {r['noise_floor_rms']:.3g} {unit} RMS")
    return "\n".join(lines)


def plot_fit(fit: LoopFit, path, title: str = "", unit: str = "µm", u_unit: str = "V") -> str:
    """Loop (measured and model), error against time, and error against u (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from pathlib import Path

    s = slice(fit.start, None)
    e = fit.error
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    ax[0].plot(fit.u[s], fit.y[s], lw=0.6, label="measured")
    ax[0].plot(fit.u[s], fit.model[s], lw=0.6, ls="--", label="Preisach model")
    ax[0].set_xlabel(f"u [{u_unit}]")
    ax[0].set_ylabel(f"y [{unit}]")
    ax[0].legend(fontsize=8)
    ax[0].set_title("loop")
    tt = fit.t
    ax[1].plot(tt[fit.start:fit.split], e[fit.start:fit.split], lw=0.5, label="train")
    ax[1].plot(tt[fit.split:], e[fit.split:], lw=0.5, label="held out")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylabel(f"y − model [{unit}]")
    ax[1].legend(fontsize=8)
    ax[1].set_title(f"error: RMS {fit.rms_pct['test']:.2f} % of span held out")
    ax[2].plot(fit.u[s], e[s], ",", alpha=0.5)
    ax[2].set_xlabel(f"u [{u_unit}]")
    ax[2].set_ylabel(f"y − model [{unit}]")
    ax[2].set_title("residual along the loop")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def predict(fit: LoopFit, u, y=None) -> dict:
    """Replay a fitted model on another command ``u`` (same units), with the fit's lag.

    The replay starts at the first global maximum of ``u`` (exact state, module doc). The
    output offset is a free constant: with ``y`` given it is the mean difference, and the
    result holds the RMS/max error in % of the measured span.
    """
    u = as_signal(u, "u", min_len=10)
    lo, hi = float(u.min()), float(u.max())
    pad = 0.05 * (hi - lo)
    start = int(np.flatnonzero(u >= hi - 0.01 * (hi - lo))[0])
    x = u[start:]
    lo_p, hi_p = min(lo, float(fit.u.min())) - pad, max(hi, float(fit.u.max())) + pad
    out = preisach_run(np.r_[x[0], x], KIND_POLY, fit.coeffs, np.zeros((1, 1)), lo_p, hi_p, 1.0)[1:]
    model = np.full(u.size, np.nan)
    model[start:] = out - out[0]
    res = {"start": start, "lag": fit.lag}
    if y is not None:
        y = as_signal(y, "y", u.size)
        d = fit.lag
        ym = y[start + d:]
        mm = model[start:u.size - d] if d else model[start:]
        mm = mm + float(np.mean(ym - mm))
        e = ym - mm
        span = float(ym.max() - ym.min())
        res.update(rms_pct=100.0 * float(np.sqrt(np.mean(e**2))) / span, max_pct=100.0 * float(np.max(np.abs(e))) / span,
                   span=span, error=e)
    res["model"] = model
    return res
