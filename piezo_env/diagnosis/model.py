"""The calibrated open-loop model of one recording, with the catalogue's terms switched in.

:class:`RecordingModel` holds the recording's arrays, the train/test split and the twin's
constants; :meth:`RecordingModel.fit` fits a :class:`Spec` (front-end settings + additive
terms) on the training part by linear least squares over the columns of
:func:`piezo_env.diagnosis.sim` and returns a :class:`Fit` with the train/test residuals.

Units: u [DAQ V], y [µm], ve [V], time [s], frequencies [Hz], delays [samples].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..hysteresis.preisach import relax_coefficient
from ..layout import INV_REF_GAIN, REF_GAIN
from ..plant.amplifier import lag_coefficient
from ..plant.effects import CREEP_TAUS_S, mode_biquad  # the kernel's creep chain and extra mode
from .sim import (PlantConstants, front_end, highpass, lowpass, preisach_basis,
                  resonance_filter, volts_to_scaled)

__all__ = ["DiagnosisError", "Spec", "Fit", "RecordingModel", "CREEP_TAUS_S", "LAMBDA_NM", "split_masks"]

LAMBDA_NM = 632.8
"""HeNe wavelength [nm]: interferometer cyclic error periods λ/2 and λ/4 (0.3164 / 0.1582 µm)."""


from .errors import DiagnosisError  # noqa: E402  (re-exported)


@dataclass(frozen=True)
class Spec:
    """What the model contains. Front end: ``delay`` [samples, extra], ``bw_hz`` amplifier
    bandwidth [Hz], ``slew_v_per_ms`` [V/ms piezo side, 0 = off], ``v_max`` [V piezo side],
    ``relax_tau_ms`` [ms], ``bits`` DAQ output resolution [bit]. Additive terms (their
    coefficients are fitted linearly): ``creep``, ``drift``, ``sensor_period_um`` (0 = off),
    ``resonance`` (f [Hz], ζ) or None, ``cross``, ``leak_tau_s`` (0 = off, ve only)."""

    delay: int
    bw_hz: float
    slew_v_per_ms: float
    v_max: float
    relax_tau_ms: float
    bits: int
    creep: bool = False
    drift: bool = False
    sensor_period_um: float = 0.0
    resonance: tuple | None = None
    cross: bool = False
    leak_tau_s: float = 0.0

    def front_key(self):
        return (self.delay, round(self.bw_hz, 9), round(self.slew_v_per_ms, 9), round(self.v_max, 9),
                round(self.relax_tau_ms, 9), self.bits)


@dataclass
class Fit:
    """A fitted :class:`Spec`: coefficients, residuals (train/test, weighted rows), scores."""

    spec: Spec
    theta: np.ndarray
    n_params: int
    rss_train: float
    rss_test: float
    nrmse_train: float
    nrmse_test: float
    pred: np.ndarray = field(repr=False)          # [n_ch, n] prediction per output channel [µm]
    extra_coef: dict = field(default_factory=dict)
    ve: dict | None = None                        # ve channel fit (nrmse, pred, leak)
    _E: object = field(default=None, repr=False)  # extra columns per channel (additive terms)
    _p: int = 0                                   # number of front-end columns


class RecordingModel:
    """One recording, its split and the twin constants (see module doc).

    :param u: float64[n, 2] DAQ commands [V] (axis 1 zeros for a one-axis recording).
    :param ys: list of output channels (y0, and y1 for two axes) [µm], each float64[n].
    :param ve: V_e of actuator 0 [V] or None.
    :param fs: sample rate [Hz]. ``train_frac``: fraction of samples for training.
    """

    def __init__(self, u, ys, ve, t, fs, params, train_frac=0.65, split="interleaved", masks=None):
        self.u = np.ascontiguousarray(u, dtype=float)
        self.ys = [np.asarray(y, dtype=float) for y in ys]
        self.ve = None if ve is None else np.asarray(ve, dtype=float)
        self.t = np.asarray(t, dtype=float)
        self.n = self.u.shape[0]
        self.fs = float(fs)
        self.ts = 1.0 / self.fs
        self.pc = PlantConstants(params)
        self.static_plant = abs(self.fs - 1.0 / self.pc.ts) > 0.01 * self.fs
        if self.static_plant:
            # the thesis's G is discrete at 5 kHz: at another rate keep its DC gain, one tick delay
            from ..plant.mechanics import dc_gains, plant_coefficients

            B, A = plant_coefficients(params)
            g = dc_gains(B, A)
            self.pc.C = np.zeros((4, 6))
            self.pc.C[:, 0] = g
        self.active = [0] + ([1] if np.any(self.u[:, 1] != 0) else [])
        self.split = split if masks is None else "given"
        if masks is not None:
            tr, te = (np.asarray(m, dtype=bool) for m in masks)
            if tr.shape != (self.n,) or te.shape != (self.n,) or np.any(tr & te):
                raise DiagnosisError("the train/test masks must be disjoint boolean arrays of the recording's length")
        else:
            tr, te = split_masks(self.n, train_frac, split)
        self.tr, self.te = tr, te
        self.n_train = int(tr.sum())
        self.n_test = int(te.sum())
        if self.n_train < 200 or self.n_test < 100:
            raise DiagnosisError(f"recording too short for a train/test split: {self.n} samples")
        umin, umax = float(self.u.min()), float(self.u.max())
        span = max(umax - umin, 1e-3)
        g = self.pc.gain
        self.u_lo = min(self.pc.u_lo, g * umin / 10 - 0.05 * g * span / 10)
        self.u_hi = max(self.pc.u_hi, g * umax / 10 + 0.05 * g * span / 10)
        self.daq_range = max(self.pc.daq_range, 1.001 * float(np.abs(self.u).max()) + 1e-6)
        self.v_min = min(self.pc.v_min, 1.02 * g * umin - 1.0)
        self.v_max_nom = (self.pc.v_max if params["effects.v_max_v"] > 0
                          else max(self.pc.v_max, 1.02 * g * umax + 1.0))
        self.wstd = [max(float(np.std(y[self.tr])), 1e-9) for y in self.ys]
        self.ymean = [float(np.mean(y[self.tr])) for y in self.ys]
        self.ystd_tr = [max(float(np.std(y[self.tr])), 1e-12) for y in self.ys]
        self.ystd_te = [max(float(np.std(y[self.te])), 1e-12) for y in self.ys]
        self._cache: dict = {}
        self.r_nom = volts_to_scaled(self.pc.q, self.u_lo, self.u_hi)

    def set_plant(self, C) -> None:
        """Replace the linear part's path coefficients (``PlantConstants.C``, [4, 6]); drops the caches."""
        self.pc.C = np.array(C, dtype=float)
        self._cache.clear()

    # ------------------------------------------------------------------ specs
    def nominal_spec(self) -> Spec:
        pc = self.pc
        return Spec(delay=pc.delay, bw_hz=pc.bw_hz, slew_v_per_ms=pc.slew_v_per_ms, v_max=self.v_max_nom,
                    relax_tau_ms=pc.relax_tau_ms, bits=pc.daq_bits)

    # ------------------------------------------------------------------ design
    def design(self, spec: Spec):
        """Columns [n_ch, n, p] of y per output channel, [n, p] of ve0, and the column axis tags."""
        key = (self.pc.gain,) + spec.front_key()
        if key in self._cache:
            return self._cache[key]
        lsb = 2.0 * self.daq_range / 2 ** spec.bits if spec.bits < 24 else 0.0
        v, x = front_end(self.u, lsb, self.daq_range, int(spec.delay), self.pc.gain, lag_coefficient(spec.bw_hz, self.ts),
                         spec.slew_v_per_ms * 1e3 * self.ts, self.v_min, spec.v_max,
                         relax_coefficient(spec.relax_tau_ms * 1e-3, self.ts))
        cols_y = [[] for _ in self.ys]
        cols_ve = []
        tags = []
        for ax in self.active:
            H = preisach_basis(x[:, ax], self.u_lo, self.u_hi)
            W = np.column_stack([v[:, ax], H])
            which = (0,) + ((1,) if len(self.ys) > 1 else ()) + ((2,) if self.ve is not None else ())
            y0, y1, ve0, _ve1 = self.pc.responses(W, ax, which)
            outs = [y0, y1]
            for c in range(len(self.ys)):
                cols_y[c].append(outs[c])
            cols_ve.append(ve0 if ve0 is not None else np.zeros((self.n, 1)))
            tags += [ax] * W.shape[1]
        Xy = np.stack([np.hstack(c) for c in cols_y])  # [n_ch, n, p]
        Xve = np.hstack(cols_ve)
        out = (Xy, Xve, np.array(tags))
        while len(self._cache) > 48:
            self._cache.pop(next(iter(self._cache)))
        self._cache[key] = out
        return out

    def theta_nominal(self, tags) -> np.ndarray:
        """Coefficients of the uncalibrated twin: 1 on v_amp, −10·r (×scale_1 on axis 1) on the loss."""
        th = []
        for ax in self.active:
            s = 1.0 if ax == 0 else self.pc.scale_1
            th += [1.0] + list(-REF_GAIN * s * self.r_nom)
        return np.array(th)

    def predict_nominal(self) -> np.ndarray:
        """The uncalibrated twin's prediction per channel [n_ch, n] (no offset fitted)."""
        Xy, _, tags = self.design(self.nominal_spec())
        th = self.theta_nominal(tags)
        return np.stack([Xy[c] @ th for c in range(len(self.ys))])

    # ------------------------------------------------------------------ additive terms
    def _extra_columns(self, spec: Spec, base_pred, Xy, theta_base, tags, phase_y=None):
        """Extra columns per channel: list over channels of [n, k] arrays and their names."""
        nch = len(self.ys)
        blocks = [[] for _ in range(nch)]
        names = []
        tn = (self.t - self.t[0]) / max(self.t[-1] - self.t[0], 1e-9)
        for c in range(nch):
            yb = base_pred[c] - base_pred[c][self.tr].mean()
            if spec.creep:
                cr = np.column_stack([lowpass(yb[:, None].copy(), 1.0 - math.exp(-self.ts / tau))[:, 0] - yb
                                      for tau in CREEP_TAUS_S])
                blocks[c].append(cr)
                if c == 0:
                    names += [f"creep_w_{tau:g}s" for tau in CREEP_TAUS_S]
            if spec.drift:
                blocks[c].append(np.column_stack([tn, tn ** 2]))
                if c == 0:
                    names += ["drift_lin", "drift_quad"]
            if spec.sensor_period_um > 0:
                ph = 2 * math.pi * (self.ys[c] if phase_y is None else phase_y[c]) / spec.sensor_period_um
                blocks[c].append(np.column_stack([np.cos(ph), np.sin(ph)]))
                if c == 0:
                    names += ["cyclic_cos_um", "cyclic_sin_um"]
            if spec.resonance is not None:
                # an extra structural mode in parallel with G: (M(z) − 1)·z⁻¹ on the actuator's u_p
                f, z = spec.resonance
                b, a = mode_biquad(f, z, self.fs)
                ax = c if c in self.active else 0
                up = self._up_hat(spec, theta_base, tags)[ax]
                upd = np.r_[0.0, up[:-1]]
                r = resonance_filter(upd, b[0], b[1], b[2], a[1], a[2]) - upd
                blocks[c].append(np.column_stack([r, np.r_[0.0, r[:-1]]]))
                if c == 0:
                    names += ["mode_a", "mode_b"]
        if spec.cross and len(self.active) == 2 and nch == 2:
            m1 = tags == 1
            m0 = tags == 0
            c10 = Xy[0][:, m1] @ theta_base[m1]
            c01 = Xy[1][:, m0] @ theta_base[m0]
            z = np.zeros(self.n)
            blocks[0].append(np.column_stack([c10, z]))
            blocks[1].append(np.column_stack([z, c01]))
            names += ["g10_scale_minus_1", "g01_scale_minus_1"]
        return [np.hstack(b) if b else np.zeros((self.n, 0)) for b in blocks], names

    def _up_hat(self, spec: Spec, theta_base, tags):
        """Predicted DAQ-referred u_p per active actuator [V] (cached per front end)."""
        key = ("up", self.pc.gain) + spec.front_key()
        if key not in self._cache:
            lsb = 2.0 * self.daq_range / 2 ** spec.bits if spec.bits < 24 else 0.0
            v, x = front_end(self.u, lsb, self.daq_range, int(spec.delay), self.pc.gain,
                             lag_coefficient(spec.bw_hz, self.ts), spec.slew_v_per_ms * 1e3 * self.ts, self.v_min,
                             spec.v_max, relax_coefficient(spec.relax_tau_ms * 1e-3, self.ts))
            out = {}
            for ax in self.active:
                th = theta_base[tags == ax]
                w = th[0] * v[:, ax] + preisach_basis(x[:, ax], self.u_lo, self.u_hi) @ th[1:]
                out[ax] = (1.0 - self.pc.kk) * w * INV_REF_GAIN
            self._cache[key] = out
        return self._cache[key]

    # ------------------------------------------------------------------ fitting
    def _grams(self, spec: Spec):
        """Normal-equation blocks of the front end's columns (+ offsets), per channel, train/test."""
        key = ("gram", self.pc.gain) + spec.front_key()
        if key in self._cache:
            return self._cache[key]
        Xy, _Xve, _tags = self.design(spec)
        nch = len(self.ys)
        out = []
        for c in range(nch):
            w = self.wstd[c]
            yc = (self.ys[c] - self.ymean[c]) / w
            Xa = np.empty((self.n, Xy.shape[2] + nch))
            Xa[:, : Xy.shape[2]] = Xy[c] / w
            Xa[:, Xy.shape[2]:] = 0.0
            Xa[:, Xy.shape[2] + c] = 1.0 / w
            blk = {}
            for part, sl in (("tr", self.tr), ("te", self.te)):
                X = Xa[sl]
                blk[part] = (X.T @ X, X.T @ yc[sl], float(yc[sl] @ yc[sl]))
            blk["Xa"] = Xa
            blk["y"] = yc
            out.append(blk)
        self._cache[key] = out
        return out

    def fit(self, spec: Spec, *, want_ve: bool = False) -> Fit:
        """Fit ``spec`` on the training part (weighted LS through the normal equations); scores
        on both parts from the same quadratic forms."""
        Xy, Xve, tags = self.design(spec)
        nch = len(self.ys)
        p = Xy.shape[2]
        grams = self._grams(spec)
        th_nom = self.theta_nominal(tags)
        prior = np.r_[th_nom, np.zeros(nch)]
        G = sum(g["tr"][0] for g in grams)
        bb = sum(g["tr"][1] for g in grams)
        th = _ridge_solve(G, bb, prior)
        extra_coef = {}
        E = None
        has_extra = spec.creep or spec.drift or spec.sensor_period_um > 0 or spec.resonance is not None or spec.cross
        th_base = th
        phase_y = None
        for _it in range(3 if (has_extra and spec.sensor_period_um > 0) else 1 if has_extra else 0):
            # (cyclic error: the phase uses the measured position corrected by the last estimate)
            th = th_base
            bkey = ("base", self.pc.gain) + spec.front_key()
            if bkey not in self._cache:
                self._cache[bkey] = np.stack([grams[c]["Xa"][:, :p] @ th[:p] * self.wstd[c] for c in range(nch)])
            base = self._cache[bkey]
            E, names = self._extra_columns(spec, base, Xy, th[:p], tags, phase_y)
            k = E[0].shape[1]
            blocks = []
            for c in range(nch):
                Ec = E[c] / self.wstd[c]
                Xa, yc = grams[c]["Xa"], grams[c]["y"]
                blk = {}
                for part, sl in (("tr", self.tr), ("te", self.te)):
                    Gxx, bx, yy = grams[c][part]
                    Xe = Xa[sl].T @ Ec[sl]
                    Ee = Ec[sl].T @ Ec[sl]
                    Gf = np.block([[Gxx, Xe], [Xe.T, Ee]])
                    bf = np.r_[bx, Ec[sl].T @ yc[sl]]
                    blk[part] = (Gf, bf, yy)
                blocks.append(blk)
            grams_f = blocks
            G = sum(g["tr"][0] for g in grams_f)
            bb = sum(g["tr"][1] for g in grams_f)
            th = _ridge_solve(G, bb, np.r_[prior, np.zeros(k)])
            extra_coef = dict(zip(names, th[p + nch:]))
            if spec.sensor_period_um > 0:
                j = names.index("cyclic_cos_um")
                phase_y = [self.ys[c] - E[c][:, j:j + 2] @ th[p + nch + j:p + nch + j + 2] for c in range(nch)]
        if not has_extra:
            grams_f = [{"tr": g["tr"], "te": g["te"]} for g in grams]
        rss_tr = rss_te = 0.0
        nr_tr, nr_te = [], []
        for c in range(nch):
            r_tr = _quad(grams_f[c]["tr"], th)
            r_te = _quad(grams_f[c]["te"], th)
            rss_tr += r_tr
            rss_te += r_te
            # weighted residual / weighted std: nrmse = sqrt(rss/n) / (std/w) with std = w
            nr_tr.append(math.sqrt(r_tr / self.n_train) * self.wstd[c] / self.ystd_tr[c])
            nr_te.append(math.sqrt(r_te / self.n_test) * self.wstd[c] / self.ystd_te[c])
        k = th.size + _front_params(spec, self.nominal_spec())
        f = Fit(spec, th, k, rss_tr, rss_te, float(np.sqrt(np.mean(np.square(nr_tr)))),
                float(np.sqrt(np.mean(np.square(nr_te)))), None, extra_coef, None)
        f._E = E
        f._p = p
        if want_ve and self.ve is not None:
            f.ve = self.fit_ve(Xve @ th[: Xve.shape[1]], spec.leak_tau_s)
        return f

    def predict(self, fit: Fit) -> np.ndarray:
        """Prediction per channel [n_ch, n] [µm] of a :class:`Fit`."""
        if fit.pred is not None:
            return fit.pred
        grams = self._grams(fit.spec)
        nch = len(self.ys)
        p, th = fit._p, fit.theta
        out = []
        for c in range(nch):
            yh = grams[c]["Xa"] @ th[: p + nch] * self.wstd[c]
            if fit._E is not None:
                yh = yh + fit._E[c] @ th[p + nch:]
            out.append(yh + self.ymean[c])
        fit.pred = np.stack(out)
        return fit.pred

    def scores(self, pred):
        rss_tr = rss_te = 0.0
        nr_tr, nr_te = [], []
        for c, y in enumerate(self.ys):
            e = (y - pred[c]) / self.wstd[c]
            rss_tr += float(e[self.tr] @ e[self.tr])
            rss_te += float(e[self.te] @ e[self.te])
            nr_tr.append(_nrmse(y[self.tr], pred[c][self.tr]))
            nr_te.append(_nrmse(y[self.te], pred[c][self.te]))
        return rss_tr, rss_te, float(np.sqrt(np.mean(np.square(nr_tr)))), float(np.sqrt(np.mean(np.square(nr_te))))

    def fit_ve(self, ve_model, leak_tau_s=0.0):
        """ve ≈ α·HP(ve_model) + β on the training part (HP = leak of c_e, τ = R·c_e; 0 = none)."""
        x = ve_model if leak_tau_s <= 0 else highpass(np.ascontiguousarray(ve_model), 1.0 - math.exp(-self.ts / leak_tau_s))
        A = np.column_stack([x, np.ones(self.n)])
        coef = np.linalg.lstsq(A[self.tr], self.ve[self.tr], rcond=None)[0]
        pred = A @ coef
        e = self.ve - pred
        return {"pred": pred, "coef": coef, "rss_train": float(e[self.tr] @ e[self.tr]),
                "rss_test": float(e[self.te] @ e[self.te]), "nrmse_train": _nrmse(self.ve[self.tr], pred[self.tr]),
                "nrmse_test": _nrmse(self.ve[self.te], pred[self.te]), "leak_tau_s": leak_tau_s}


#: blocks of the interleaved split (every block is train or test; test blocks spread evenly)
SPLIT_BLOCKS = 15


def split_masks(n: int, train_frac: float, split: str = "interleaved"):
    """(train, test) boolean masks over ``n`` rows.

    ``"head"``: the first ``train_frac`` of the rows train, the rest test (extrapolates in time
    and often in amplitude or frequency). ``"interleaved"``: :data:`SPLIT_BLOCKS` equal blocks,
    a share ``1 − train_frac`` of them held out, spread evenly (block i is held out when
    ``floor((i + 1)(1 − f)) > floor(i (1 − f))``), so the held-out rows lie between training rows.
    """
    tr = np.zeros(n, dtype=bool)
    if split == "head":
        tr[: int(round(train_frac * n))] = True
    elif split == "interleaved":
        edges = np.linspace(0, n, SPLIT_BLOCKS + 1).round().astype(int)
        q = 1.0 - train_frac
        for i in range(SPLIT_BLOCKS):
            if not math.floor((i + 1) * q + 1e-9) > math.floor(i * q + 1e-9):
                tr[edges[i]:edges[i + 1]] = True
    else:
        raise DiagnosisError(f"split = {split!r}: use 'interleaved' or 'head'")
    return tr, ~tr


def _ridge_solve(G, b, prior, lam_rel=1e-10):
    """Solve (G + λD) θ = b + λD·prior with D = diag(G) (scale-free tiny ridge toward the prior)."""
    d = np.diag(G).copy()
    d[d <= 0] = 1.0
    s = 1.0 / np.sqrt(d)
    Gs = G * s[:, None] * s[None, :]
    lam = lam_rel * Gs.shape[0]
    th_s = np.linalg.solve(Gs + lam * np.eye(Gs.shape[0]), b * s + lam * prior / s)
    return th_s * s


def _quad(blk, th):
    G, b, yy = blk
    return float(max(yy - 2 * th @ b + th @ G @ th, 0.0))


def _front_params(spec: Spec, nom: Spec) -> int:
    """Number of nonlinear front-end parameters moved away from the nominal (for the BIC)."""
    k = 0
    k += spec.delay != nom.delay
    k += not math.isclose(spec.bw_hz, nom.bw_hz, rel_tol=1e-9)
    k += not math.isclose(spec.slew_v_per_ms, nom.slew_v_per_ms, rel_tol=1e-9)
    k += not math.isclose(spec.v_max, nom.v_max, rel_tol=1e-9)
    k += not math.isclose(spec.relax_tau_ms, nom.relax_tau_ms, rel_tol=1e-9)
    k += spec.bits != nom.bits
    k += spec.sensor_period_um > 0
    k += 2 * (spec.resonance is not None)
    return int(k)


def _nrmse(y, yhat) -> float:
    """RMS(y − ŷ) / std(y) (0 = perfect)."""
    s = float(np.std(y))
    return float(np.sqrt(np.mean((y - yhat) ** 2)) / (s if s > 0 else 1.0))


_ = replace
