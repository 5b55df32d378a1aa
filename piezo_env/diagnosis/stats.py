"""Residual test battery: whiteness, input correlation, coherence, model-error model, binning.

Every test returns p-values; :func:`holm` and :func:`benjamini_hochberg` control the
family-wise error / false-discovery rate over a family. Statistics and their null
distributions:

* Ljung-Box: ``Q = n(n+2) Σ_{k=1..h} ρ_k²/(n−k) ~ χ²_h`` for a white series (scipy.stats.chi2).
* Input-residual cross-correlation: the input is prewhitened by an AR(p) fit (least
  squares) and the same filter is applied to the residual; with a white input the sample
  cross-correlation of independent series has variance 1/n whatever the residual's colour
  (Box-Jenkins), so ``z = r·√n`` is standard normal at each lag.
* Coherence: Welch's magnitude-squared coherence over L non-overlapping Hann segments; under
  independence ``P(C > c) = (1 − c)^(L−1)``.
* Model-error model: an ARX model ``e_t = Σ a_i e_{t−i} + Σ b_j u_{t−j} + v_t`` by least squares;
  the AR part whitens v, so the OLS covariance ``σ²(XᵀX)⁻¹`` is valid; Wald test of b = 0
  (χ²), the FIR part's frequency response with ±2σ bands (delta method).
* Bins (time since the last reversal/step, position, velocity, direction): the mean
  residual of each bin against 0 with the variance inflated by the residual's integrated
  autocorrelation time (Bartlett), and the bin's share of residual variance.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["ljung_box", "acf", "holm", "benjamini_hochberg", "prewhitened_xcorr", "coherence_test",
           "arx_error_model", "band_shares", "binned", "integrated_time", "localize"]


def acf(x, nlags: int) -> np.ndarray:
    """Sample autocorrelation ρ_1 … ρ_nlags (biased estimator, FFT)."""
    x = np.asarray(x, dtype=float) - np.mean(x)
    n = x.size
    m = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, m)
    r = np.fft.irfft(f * np.conj(f), m)[: nlags + 1]
    return r[1:] / r[0] if r[0] > 0 else np.zeros(nlags)


def ljung_box(x, lags: int = 20) -> tuple[float, float]:
    """Ljung-Box Q and its p-value (χ² with ``lags`` degrees of freedom)."""
    from scipy.stats import chi2

    x = np.asarray(x, dtype=float)
    n = x.size
    if n <= lags + 1:
        raise ValueError(f"Ljung-Box: {n} samples, need more than lags + 1 = {lags + 1}")
    r = acf(x, lags)
    k = np.arange(1, lags + 1)
    q = float(n * (n + 2) * np.sum(r * r / (n - k)))
    return q, float(chi2.sf(q, lags))


def integrated_time(x, max_lag: int = 200) -> float:
    """Integrated autocorrelation time 1 + 2 Σ ρ_k (summed until ρ first drops below 0.05), ≥ 1."""
    r = acf(x, min(max_lag, max(1, len(x) // 4)))
    s = 1.0
    for v in r:
        if v < 0.05:
            break
        s += 2.0 * v
    return float(max(1.0, s))


def holm(p) -> np.ndarray:
    """Holm step-down adjusted p-values (family-wise error control)."""
    p = np.asarray(p, dtype=float)
    m = p.size
    o = np.argsort(p)
    adj = np.empty(m)
    run = 0.0
    for i, j in enumerate(o):
        run = max(run, min(1.0, (m - i) * p[j]))
        adj[j] = run
    return adj


def benjamini_hochberg(p) -> np.ndarray:
    """Benjamini-Hochberg adjusted p-values (false-discovery-rate control)."""
    p = np.asarray(p, dtype=float)
    m = p.size
    o = np.argsort(p)
    adj = np.empty(m)
    run = 1.0
    for i in range(m - 1, -1, -1):
        j = o[i]
        run = min(run, p[j] * m / (i + 1))
        adj[j] = run
    return adj


def _ar_fit(x, p):
    X = np.column_stack([x[p - i - 1: x.size - i - 1] for i in range(p)])
    a = np.linalg.lstsq(X, x[p:], rcond=None)[0]
    return a


def _ar_filter(x, a):
    p = a.size
    X = np.column_stack([x[p - i - 1: x.size - i - 1] for i in range(p)])
    return x[p:] - X @ a


def prewhitened_xcorr(u, e, max_lag: int = 50, ar_order: int = 20):
    """Cross-correlation of the prewhitened input with the filtered residual, lags 0…max_lag.

    :returns: (lags, r, p-values two-sided under independence, bound 1.96/√n).
    """
    from scipy.stats import norm

    u = np.asarray(u, dtype=float) - np.mean(u)
    e = np.asarray(e, dtype=float) - np.mean(e)
    if np.std(u) == 0:
        lags = np.arange(max_lag + 1)
        return lags, np.zeros(lags.size), np.ones(lags.size), 0.0
    a = _ar_fit(u, ar_order)
    uw = _ar_filter(u, a)
    ew = _ar_filter(e, a)
    n = uw.size
    su, se = np.std(uw), np.std(ew)
    lags = np.arange(max_lag + 1)
    r = np.array([np.dot(uw[: n - k], ew[k:]) / (n * su * se) if se > 0 else 0.0 for k in lags])
    p = 2 * norm.sf(np.abs(r) * math.sqrt(n))
    return lags, r, p, 1.96 / math.sqrt(n)


def coherence_test(u, e, fs: float, nperseg: int = 1024):
    """(f, C, p) of the magnitude-squared coherence between input and residual (module doc)."""
    from scipy.signal import coherence

    nperseg = int(min(nperseg, max(16, len(u) // 8)))
    f, c = coherence(u, e, fs=fs, nperseg=nperseg, noverlap=0, window="hann")
    L = len(u) // nperseg
    p = np.clip((1.0 - c) ** max(L - 1, 1), 0.0, 1.0)
    return f, c, p


def arx_error_model(u, e, na: int = 10, nb: int = 40, fs: float = 5000.0):
    """ARX model of the residual from the input (module doc).

    :returns: dict with ``p`` (Wald test of the input part), ``share`` (fraction of residual
        variance the input part explains, train-free: in-sample), ``freq``, ``gain`` |B(e^jω)|
        [residual units per input unit], ``gain_lo``, ``gain_hi`` (±2σ).
    """
    from scipy.stats import chi2

    u = np.asarray(u, dtype=float) - np.mean(u)
    e = np.asarray(e, dtype=float) - np.mean(e)
    m = max(na, nb)
    n = e.size - m
    cols = [e[m - i: e.size - i] for i in range(1, na + 1)] + [u[m - j: u.size - j] for j in range(1, nb + 1)]
    X = np.column_stack(cols)
    y = e[m:]
    XtX = X.T @ X
    try:
        Xi = np.linalg.inv(XtX + 1e-12 * np.trace(XtX) / X.shape[1] * np.eye(X.shape[1]))
    except np.linalg.LinAlgError:
        return {"p": 1.0, "share": 0.0}
    th = Xi @ (X.T @ y)
    v = y - X @ th
    s2 = float(v @ v) / max(n - X.shape[1], 1)
    b = th[na:]
    Cb = s2 * Xi[na:, na:]
    try:
        wald = float(b @ np.linalg.solve(Cb, b))
    except np.linalg.LinAlgError:
        wald = 0.0
    p = float(chi2.sf(wald, nb))
    # share explained by the input part alone (FIR fit without the AR part)
    Xb = X[:, na:]
    bb = np.linalg.lstsq(Xb, y, rcond=None)[0]
    share = float(1.0 - np.var(y - Xb @ bb) / max(np.var(y), 1e-300))
    freq = np.linspace(0, fs / 2, 128)
    z = np.exp(-1j * np.outer(2 * np.pi * freq / fs, np.arange(1, nb + 1)))
    Bf = z @ b
    # delta method for |B|: grad = Re(conj(B)/|B| * dB/db)
    g = np.real(np.conj(Bf)[:, None] * z) / np.maximum(np.abs(Bf), 1e-300)[:, None]
    sd = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", g, Cb, g), 0))
    return {"p": p, "share": max(share, 0.0), "freq": freq, "gain": np.abs(Bf), "gain_lo": np.abs(Bf) - 2 * sd,
            "gain_hi": np.abs(Bf) + 2 * sd, "wald": wald}


BANDS_HZ = (0.0, 1.0, 10.0, 100.0, 500.0, 1500.0, math.inf)


def band_shares(e, fs: float, noise_floor_share: bool = True):
    """Share of residual variance per frequency band, and the excess over a white floor.

    :returns: list of (band label, share, white-noise share = bandwidth fraction, p-value of
        the band's power against the floor estimated from the top band).
    """
    from scipy.signal import welch
    from scipy.stats import chi2

    nper = int(min(4096, max(64, len(e) // 8)))
    f, P = welch(e - np.mean(e), fs=fs, nperseg=nper, noverlap=0)
    df = f[1] - f[0]
    tot = float(np.sum(P) * df)
    L = max(len(e) // nper, 1)
    # floor: median PSD of the upper half (robust to a few peaks)
    floor = float(np.median(P[f > 0.25 * fs])) if np.any(f > 0.25 * fs) else float(np.median(P))
    out = []
    for lo, hi in zip(BANDS_HZ[:-1], BANDS_HZ[1:]):
        m = (f >= lo) & (f < min(hi, fs / 2 + 1e-9))
        if not np.any(m):
            continue
        share = float(np.sum(P[m]) * df / tot) if tot > 0 else 0.0
        white = float(np.sum(m) / f.size)
        # sum of PSD bins ~ floor·χ²_{2L·k}/(2L) under a white floor
        k = int(np.sum(m))
        stat = 2 * L * float(np.sum(P[m])) / max(floor, 1e-300)
        p = float(chi2.sf(stat, 2 * L * k))
        hi_s = "Nyquist" if not math.isfinite(hi) or hi >= fs / 2 else f"{hi:g} Hz"
        out.append((f"{lo:g} Hz - {hi_s}", share, white, p))
    return out


def binned(e, labels: np.ndarray, names: list[str], tau_int: float):
    """Per bin: (name, share of Σe², share of samples, mean, p of mean = 0)."""
    from scipy.stats import norm

    e = np.asarray(e, dtype=float)
    tot = float(e @ e)
    sd = float(np.std(e))
    out = []
    for b, name in enumerate(names):
        m = labels == b
        k = int(np.sum(m))
        if k < 10:
            continue
        mean = float(np.mean(e[m]))
        se = sd * math.sqrt(tau_int / k)
        p = float(2 * norm.sf(abs(mean) / se)) if se > 0 else 1.0
        out.append((name, float(e[m] @ e[m]) / tot if tot > 0 else 0.0, k / e.size, mean, p))
    return out


def _time_since_reversal(u, fs, tol):
    """Samples since the last reversal or step of the command (a change of sign of du beyond tol)."""
    du = np.diff(u, prepend=u[0])
    s = np.sign(np.where(np.abs(du) > tol, du, 0.0))
    out = np.empty(u.size)
    last = 0
    prev = 0.0
    big = np.abs(du) > 50 * max(tol, 1e-12)
    for k in range(u.size):
        if (s[k] != 0 and prev != 0 and s[k] != prev) or big[k]:
            last = k
        if s[k] != 0:
            prev = s[k]
        out[k] = (k - last) / fs
    return out


def localize(e, u, y, fs: float, *, alpha: float = 0.01):
    """Where the residual ``e`` lives (module doc).

    :param e: residual [µm] (measured − model) of the primary output, whole recording.
    :param u: the command of the primary actuator [V]; ``y`` the measured position [µm].
    :returns: (tests dict, localization list of {kind, where, residual_share, p_adj}).
    """
    e = np.asarray(e, dtype=float)
    n = e.size
    lb_q, lb_p = ljung_box(e, 20)
    tau = integrated_time(e)
    lags, r, pr, bound = prewhitened_xcorr(u, e, 50)
    f, C, pc = coherence_test(u, e, fs)
    arx = arx_error_model(u, e, fs=fs)
    bands = band_shares(e, fs)
    # bins
    tsr = _time_since_reversal(u, fs, 1e-3 * max(np.ptp(u), 1e-9))
    edges_t = [0, 0.002, 0.01, 0.05, 0.2, math.inf]
    lab_t = np.digitize(tsr, edges_t[1:-1])
    names_t = [f"{edges_t[i] * 1e3:g}-{edges_t[i + 1] * 1e3:g} ms after a reversal/step"
               if math.isfinite(edges_t[i + 1]) else f">{edges_t[i] * 1e3:g} ms after a reversal/step"
               for i in range(len(edges_t) - 1)]
    q = np.quantile(y, [0.2, 0.4, 0.6, 0.8])
    lab_p = np.digitize(y, q)
    yq = np.r_[y.min(), q, y.max()]
    names_p = [f"position {yq[i]:.3g}-{yq[i + 1]:.3g} µm" for i in range(5)]
    vel = np.gradient(y) * fs
    vs = float(np.std(vel))
    lab_v = np.where(vel > 0.2 * vs, 0, np.where(vel < -0.2 * vs, 1, 2))
    names_v = ["moving up", "moving down", "holding (|v| < 0.2 σ_v)"]
    sp = np.abs(vel)
    qs = np.quantile(sp, [0.5, 0.9])
    lab_s = np.digitize(sp, qs)
    names_s = [f"speed < {qs[0]:.3g} µm/s", f"speed {qs[0]:.3g}-{qs[1]:.3g} µm/s", f"speed > {qs[1]:.3g} µm/s"]
    bins = []
    for kind, lab, nm in (("time", lab_t, names_t), ("region", lab_p, names_p), ("region", lab_v, names_v),
                          ("region", lab_s, names_s)):
        for name, share, nshare, mean, p in binned(e, lab, nm, tau):
            bins.append((kind, name, share, nshare, mean, p))
    # the family: bins, bands, xcorr lags, coherence bins, whiteness, ARX -> Holm
    fam_p = [b[5] for b in bins] + [b[3] for b in bands] + [float(np.min(pr) * len(pr)), float(np.min(pc) * len(pc)),
                                                           lb_p, arx["p"]]
    fam_p = np.minimum(np.asarray(fam_p), 1.0)
    adj = holm(fam_p)
    loc = []
    for i, b in enumerate(bins):
        # a bin is a location when its mean is significant or it holds a disproportionate share
        excess = b[2] - b[3]
        if adj[i] < alpha and excess > 0:
            loc.append({"kind": b[0], "where": b[1], "residual_share": round(b[2], 4), "sample_share": round(b[3], 4),
                        "mean_um": b[4], "p_adj": float(adj[i])})
    nb_ = len(bins)
    for j, b in enumerate(bands):
        if adj[nb_ + j] < alpha and b[1] > b[2]:
            loc.append({"kind": "band", "where": b[0], "residual_share": round(b[1], 4), "white_share": round(b[2], 4),
                        "p_adj": float(adj[nb_ + j])})
    loc.sort(key=lambda d: -d["residual_share"])
    k0 = nb_ + len(bands)
    tests = {"ljung_box": {"Q": lb_q, "lags": 20, "p": lb_p, "p_adj": float(adj[k0 + 2])},
             "xcorr": {"max_abs_r": float(np.max(np.abs(r))), "bound_95": bound, "lag_of_max": int(lags[np.argmax(np.abs(r))]),
                       "p_adj": float(adj[k0])},
             "coherence": {"max": float(np.max(C)), "f_of_max_hz": float(f[np.argmax(C)]), "p_adj": float(adj[k0 + 1])},
             "arx": {"p": arx["p"], "p_adj": float(adj[k0 + 3]), "input_share": arx["share"]},
             "tau_int_samples": tau, "n": n,
             "_curves": {"xcorr": (lags, r, bound), "coherence": (f, C), "arx": arx, "bands": bands, "bins": bins}}
    return tests, loc
