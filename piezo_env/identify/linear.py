"""Cross-coupled linear stage model from chirp recordings (thesis ch. 5.2, eqs. 5.14-5.22).

The thesis identifies each path of ``[y0; y1] = [[G00, G10], [G01, G11]] [ũ_p0; ũ_p1]``
(eq. 5.14) from the effective voltage ``ũ_p`` (``u_p/10``, DAQ-referred, from the charge
observer, eqs. 4.8-4.9) to the laser reading ``y`` with MATLAB's N4SID, exciting with the
exponential chirp of eq. 5.17 (``references.chirp``). Here:

* **Subspace step**: ``nfoursid`` (PyPI, MIT; PO-MOESP/N4SID of Van Overschee & De Moor
  and Verhaegen & Verdult), SISO per path, order 3 by default (eqs. 5.20-5.22 are of
  order 4 with a cancelling ``(1 − z⁻¹)`` pair, i.e. order 3).
* **Structured form** (for :class:`~piezo_env.params.TwinParams`): the N4SID model's
  poles start an output-error least-squares fit of the printed structure
  ``k z⁻¹ (1 + n z⁻¹) / ((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²))`` (scipy ``least_squares``).
* **Fit**: MATLAB's NRMSE fit, ``100 (1 − ‖y − ŷ‖ / ‖y − mean(y)‖)``, of the model
  simulated from rest (zero state) on a validation recording; the estimation fit is
  reported beside it.

One axis is excited at a time (ch. 5.2: the other actuator at 0 V), so each run yields
one column of eq. 5.14: axis 0 driven gives G00 (→ y0) and G01 (→ y1), axis 1 gives G10
and G11. :func:`chirp_recordings` makes such runs on the twin
(:meth:`piezo_env.Simulator.open_loop_axis`).

Input noise: the observer's ũ_p carries the V_e reading noise (≈ 7·10⁻⁴ V DAQ-referred
on the twin, 0.3 % of the signal), white up to Nyquist where the chirp has almost no
energy; PO-MOESP treats the input as exact, so this biases the subspace model
(validation fits ≈ 97 % instead of 99.7 % with the twin's true u_p). The output-error
refinement of the structured form is less sensitive to it.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..references import Reference, chirp
from .common import REF_GAIN, InputDataError, aligned_effective_voltage, as_signal, signal_of

__all__ = ["PathModel", "LinearModel", "nrmse_fit", "identify_path", "identify_plant", "path_signals",
           "chirp_recordings", "structured_response", "empirical_response", "PATH_NAMES"]

#: eq. 5.14 paths: name -> (driven axis, measured axis)
PATH_NAMES = {"g00": (0, 0), "g01": (0, 1), "g10": (1, 0), "g11": (1, 1)}


def nrmse_fit(y, y_hat) -> float:
    """MATLAB ``compare`` fit [%]: ``100 (1 − ‖y − ŷ‖ / ‖y − mean(y)‖)``."""
    y = np.asarray(y, dtype=float)
    y_hat = np.asarray(y_hat, dtype=float)
    den = float(np.linalg.norm(y - y.mean()))
    if den == 0:
        raise InputDataError("the output is constant: the fit is undefined")
    if not np.all(np.isfinite(y_hat)):
        return -math.inf
    return 100.0 * (1.0 - float(np.linalg.norm(y - y_hat)) / den)


def _simulate_ss(a, b, c, d, u) -> np.ndarray:
    from scipy import signal

    num, den = signal.ss2tf(a, b, c, d)
    return signal.lfilter(num[0], den, u)


def structured_response(theta, u) -> np.ndarray:
    """Output of ``k z⁻¹ (1 + n z⁻¹)/((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²))``, ``theta = (k, n, p, a1, a2)``."""
    from scipy import signal

    k, n, p, a1, a2 = theta
    return signal.lfilter([0.0, k, k * n], np.convolve([1.0, p], [1.0, a1, a2]), u)


def _split_poles(poles: np.ndarray) -> tuple[float, float, float]:
    """(p, a1, a2) of ``(1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²)`` from three poles."""
    poles = np.asarray(poles)
    cplx = np.flatnonzero(np.abs(poles.imag) > 1e-9)
    if cplx.size >= 2:
        pair = poles[cplx[:2]]
        real = np.delete(poles, cplx[:2]).real
    else:
        r = np.sort(poles.real)
        real, pair = r[:1], r[1:]          # the most negative as the real factor
    a1 = float(-(pair[0] + pair[1]).real)
    a2 = float((pair[0] * pair[1]).real)
    return float(-real[0]), a1, a2


@dataclass
class PathModel:
    """One identified path of eq. 5.14.

    :ivar name: ``g00``, ``g01``, ``g10`` or ``g11`` (``gIJ``: from ũ_pI to yJ).
    :ivar order: state dimension of the subspace model.
    :ivar a, b, c, d: the subspace (N4SID) state-space model, ``x⁺ = a x + b u``, ``y = c x + d u``.
    :ivar poles: eigenvalues of ``a``.
    :ivar fit_est_pct, fit_val_pct: NRMSE fit of the subspace model on the estimation and
        validation recordings [%].
    :ivar structured: ``{"gain", "zero", "pole", "a1", "a2"}`` of the printed structure.
    :ivar structured_fit_est_pct, structured_fit_val_pct: NRMSE fit of the structured model [%].
    :ivar dc_gain: of the structured model [µm/V].
    :ivar hankel_sv: singular values of the subspace decomposition (order selection).
    :ivar u_est, y_est: the estimation data the model was fitted to (ũ_p [V], y [µm]), for the
        fit figure (:func:`piezo_env.plots.identification_fit_figure`).
    """

    name: str
    order: int
    a: np.ndarray = field(repr=False)
    b: np.ndarray = field(repr=False)
    c: np.ndarray = field(repr=False)
    d: np.ndarray = field(repr=False)
    poles: np.ndarray
    fit_est_pct: float
    fit_val_pct: float
    structured: dict
    structured_fit_est_pct: float
    structured_fit_val_pct: float
    dc_gain: float
    hankel_sv: np.ndarray = field(repr=False)
    u_est: np.ndarray | None = field(default=None, repr=False)
    y_est: np.ndarray | None = field(default=None, repr=False)

    def simulate(self, u) -> np.ndarray:
        """Subspace model's response to ``u`` from rest."""
        return _simulate_ss(self.a, self.b, self.c, self.d, np.asarray(u, dtype=float))

    def simulate_structured(self, u) -> np.ndarray:
        s = self.structured
        return structured_response((s["gain"], s["zero"], s["pole"], s["a1"], s["a2"]), np.asarray(u, dtype=float))

    def frequency_response(self, f_hz, ts: float) -> np.ndarray:
        """The subspace model's c (zI − a)⁻¹ b + d at z = e^{j2πf ts} (ts: sample period [s])."""
        z = np.exp(2j * np.pi * np.atleast_1d(np.asarray(f_hz, float)) * ts)
        a, b, c = np.atleast_2d(self.a), np.atleast_2d(self.b), np.atleast_2d(self.c)
        x = np.linalg.solve(z[:, None, None] * np.eye(a.shape[0]) - a, np.broadcast_to(b, (z.size,) + b.shape))
        return (c @ x)[:, 0, 0] + float(np.atleast_2d(self.d)[0, 0])

    def structured_frequency_response(self, f_hz, ts: float) -> np.ndarray:
        """The structured form's k z⁻¹ (1 + n z⁻¹)/((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²)) at z = e^{j2πf ts}."""
        s = self.structured
        zi = np.exp(-2j * np.pi * np.atleast_1d(np.asarray(f_hz, float)) * ts)
        return s["gain"] * zi * (1 + s["zero"] * zi) / ((1 + s["pole"] * zi) * (1 + s["a1"] * zi + s["a2"] * zi**2))


def empirical_response(u, y, fs: float, smooth_bins: int = 5, rel_floor: float = 1e-2):
    """Empirical transfer-function estimate of y/u from one record (the ratio of the DFTs, both
    without their means, smoothed over ``smooth_bins`` neighbouring bins as Σ Y·Ū / Σ |U|²).

    :param fs: sample rate [Hz].
    :returns: ``(f [Hz], H)`` at the bins where the input carries at least ``rel_floor`` of its
        largest smoothed spectral magnitude (a chirp's band), DC excluded.
    """
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    U = np.fft.rfft(u - u.mean())
    Y = np.fft.rfft(y - y.mean())
    f = np.fft.rfftfreq(u.size, 1.0 / fs)
    k = np.ones(max(int(smooth_bins), 1))
    suu = np.convolve(np.abs(U) ** 2, k, mode="same")
    syu = np.convolve(Y * np.conj(U), k, mode="same")
    keep = (f > 0) & (np.sqrt(suu) >= rel_floor * np.sqrt(np.max(suu[1:]) if suu.size > 1 else 0.0))
    return f[keep], syu[keep] / suu[keep]


def identify_path(u, y, *, u_val=None, y_val=None, order: int = 3, num_block_rows: int = 10,
                  name: str = "g", refine: bool = True) -> PathModel:
    """N4SID (``nfoursid``) model of one SISO path from ``u`` (ũ_p [V]) to ``y`` [µm].

    :param u_val, y_val: validation recording (default: the estimation data, so the
        "validation" fit is then the estimation fit).
    :param order: model order (3: eqs. 5.20-5.22 after the ``(1 − z⁻¹)`` cancellation).
    :param num_block_rows: block rows of the Hankel matrices (``nfoursid``).
    :param refine: fit the structured form by output error (else the structured form keeps
        the subspace poles and only fits the numerator).
    :raises InputDataError: NaN/inf, unequal lengths, too short records.
    """
    import pandas as pd
    from nfoursid.nfoursid import NFourSID
    from scipy import optimize, signal

    u = as_signal(u, f"{name}: u", min_len=20 * num_block_rows)
    y = as_signal(y, f"{name}: y", u.size)
    if (u_val is None) != (y_val is None):
        raise InputDataError(f"{name}: give both u_val and y_val, or neither")
    if u_val is None:
        u_val, y_val = u, y
    else:
        u_val = as_signal(u_val, f"{name}: u_val", min_len=10)
        y_val = as_signal(y_val, f"{name}: y_val", u_val.size)
    if int(order) != order or order < 1:
        raise InputDataError(f"order = {order!r}: must be a positive integer")
    if np.std(u) == 0:
        raise InputDataError(f"{name}: the input is constant, nothing is excited")
    n4 = NFourSID(pd.DataFrame({"u": u, "y": y}), output_columns=["y"], input_columns=["u"],
                  num_block_rows=num_block_rows)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        n4.subspace_identification()
        ss, _cov = n4.system_identification(rank=order)
    a, b, c, d = ss.a, ss.b, ss.c, ss.d
    poles = np.linalg.eigvals(a)
    fit_est = nrmse_fit(y, _simulate_ss(a, b, c, d, u))
    fit_val = nrmse_fit(y_val, _simulate_ss(a, b, c, d, u_val))
    # structured form: denominator from the subspace poles, numerator by least squares
    if order == 3:
        p, a1, a2 = _split_poles(poles)
    else:  # take the three slowest-decaying poles ... not the printed structure: use a neutral start
        p, a1, a2 = _split_poles(poles[np.argsort(-np.abs(poles))][:3])
    den = np.convolve([1.0, p], [1.0, a1, a2])
    w = signal.lfilter([1.0], den, u)
    X = np.column_stack([np.r_[0.0, w[:-1]], np.r_[0.0, 0.0, w[:-2]]])
    b1, b2 = np.linalg.lstsq(X, y, rcond=None)[0]
    theta = np.array([b1, b2 / b1 if b1 != 0 else 0.0, p, a1, a2])
    if refine:
        def resid(th):
            r = structured_response(th, u) - y
            return r if np.all(np.isfinite(r)) else np.full_like(y, 1e6)

        sol = optimize.least_squares(resid, theta, method="lm", max_nfev=2000)
        th = sol.x
        stable = np.all(np.abs(np.r_[np.roots([1.0, th[3], th[4]]), -th[2]]) < 1.0)
        if stable and np.sum(resid(th) ** 2) <= np.sum(resid(theta) ** 2):
            theta = th
    k, n, p, a1, a2 = (float(v) for v in theta)
    s_est = nrmse_fit(y, structured_response(theta, u))
    s_val = nrmse_fit(y_val, structured_response(theta, u_val))
    dc = k * (1 + n) / ((1 + p) * (1 + a1 + a2))
    sv = np.diag(n4.R32_decomposition.eigenvalues).copy()
    return PathModel(name, int(order), a, b, c, d, poles, fit_est, fit_val,
                     {"gain": k, "zero": n, "pole": p, "a1": a1, "a2": a2}, s_est, s_val, float(dc), sv,
                     u_est=u, y_est=y)


def path_signals(rec: dict, axis_in: int, axis_out: int, *, source: str = "observer", t_em: float = 4.95,
                 c_e_uF: float = 84.0, c_p_uF: float = 1.8, n_parallel: int = 2, lag: int = 1,
                 y_at: str = "write") -> tuple[np.ndarray, np.ndarray]:
    """(ũ_p of the driven axis after each write [DAQ-referred V], y of the measured axis [µm]).

    :param rec: a recording (:func:`chirp_recordings`, a Simulator run's signals or a
        :class:`piezo_env.recording.Recording`; see :func:`~piezo_env.identify.common.signal_of`),
        with ``u_p{i}`` for ``source="recorded"``.
    :param source: ``"observer"`` (eqs. 4.8-4.9 from V_e and y, what a bench gives) or
        ``"recorded"`` (the twin's true u_p, for checks).
    :returns: arrays of equal length; ``y[k + 1]`` is the first reading that responds
        to ``ũ_p[k]`` (the z⁻¹ of eqs. 5.20-5.22), so the pair is returned as
        ``(ũ_p[0 … n−1], y[0 … n−1])`` with the G's delay inside the model.
    """
    y_out = as_signal(signal_of(rec, "y", axis_out), f"y{axis_out}")
    if source == "recorded":
        if f"u_p{axis_in}" not in rec:
            raise InputDataError(f"recording has no signal 'u_p{axis_in}' (source='recorded' needs the twin's u_p)")
        up = as_signal(rec[f"u_p{axis_in}"], f"u_p{axis_in}", y_out.size) / REF_GAIN
        return up, y_out
    if source != "observer":
        raise InputDataError(f"source = {source!r}: must be 'observer' or 'recorded'")
    ve = as_signal(signal_of(rec, "v_e", axis_in), f"v_e{axis_in}", y_out.size)
    y_in = as_signal(signal_of(rec, "y", axis_in), f"y{axis_in}", y_out.size)
    up = aligned_effective_voltage(y_in, ve, c_e_uF, c_p_uF, t_em, n_parallel, lag, y_at)
    return up, y_out[: up.size]


@dataclass
class LinearModel:
    """The four paths of eq. 5.14 (``paths[name]``), with the settings used."""

    paths: dict
    source: str
    order: int

    def fits(self) -> dict:
        """``{path: validation fit [%]}`` of the subspace models (the thesis's 93/95/90/94 %)."""
        return {k: m.fit_val_pct for k, m in self.paths.items()}


def identify_plant(est: dict, val: dict | None = None, *, source: str = "observer", order: int = 3,
                   num_block_rows: int = 10, t_em: float = 4.95, c_e_uF: float = 84.0, c_p_uF: float = 1.8,
                   n_parallel: int = 2, lag: int = 1, y_at: str = "write", refine: bool = True) -> LinearModel:
    """Identify every path for which a one-axis recording is given.

    :param est: ``{driven_axis: recording}`` (0 and/or 1), one axis excited, the other at 0 V.
    :param val: the same for validation (default: the estimation recordings).
    """
    if not isinstance(est, dict) or not est or any(k not in (0, 1) for k in est):
        raise InputDataError("est must be {driven_axis (0 or 1): recording}")
    val = val or {}
    kw = dict(source=source, t_em=t_em, c_e_uF=c_e_uF, c_p_uF=c_p_uF, n_parallel=n_parallel, lag=lag, y_at=y_at)
    paths = {}
    for name, (ai, ao) in PATH_NAMES.items():
        if ai not in est:
            continue
        u, y = path_signals(est[ai], ai, ao, **kw)
        uv = yv = None
        if ai in val:
            uv, yv = path_signals(val[ai], ai, ao, **kw)
        paths[name] = identify_path(u, y, u_val=uv, y_val=yv, order=order, num_block_rows=num_block_rows,
                                    name=name, refine=refine)
    return LinearModel(paths, source, order)


def chirp_recordings(sim, seed: int = 0, reference: Reference | None = None,
                     axes=(0, 1)) -> dict[int, dict[str, np.ndarray]]:
    """Twin recordings for :func:`identify_plant`: ``{axis: recording}``, chirp of eq. 5.17 on
    that axis and 0 V on the other (default ``references.chirp()``), seeded noise."""

    ref = reference if reference is not None else chirp()
    return {ax: sim.open_loop_axis(ref, ax, seed=seed + ax).signals for ax in axes}
