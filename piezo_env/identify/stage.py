"""Identification of a stage the lab has never seen: alignment, charge circuit, Γ, then the twin.

:func:`identify_stage` takes the thesis's identification recordings (``ramp``, ``zigzag``,
``chirp0``, ``chirp1``; :func:`piezo_env.foreign.identification_set` makes them on a foreign
stage, ``piezo-lab simulate --drive-axis`` on the twin) and returns a
:class:`~piezo_env.params.TwinParams` and a JSON-able report. Nothing is assumed about the
DAQ's row convention, the extra loop delay, the number of stacks or Γ: each is estimated from
the data, reported with its evidence, and used. docs/IDENTIFICATION.md derives the method.

Steps (units: DAQ commands u [V], laser y [µm], V_e [V], capacitances [µF], T_em [µC/µm]):

1. **V_e row** (``ve_row`` r: 1 = V_e of the state after the write of row k is logged in row
   k + 1, as the thesis's loop of Fig. 2-15; 0 = in row k). On a one-axis chirp the undriven
   actuator's amplifier output is 0 V and its loss constant, so its charge balance (eq. 4.6)
   is static: ``(c_e + n c_p) V_e = n T_em y/2 + const`` with the y of the write. V_e[k] is
   regressed on y[k − m] for m = 0, 1: the right pairing leaves only the sensor noise, the
   wrong one the chirp's velocity. r = m.
2. **Charge ratio** σ_i = n T_em/(2 (c_e + n c_p)) [V/µm] per actuator: the slope of that
   regression (each chirp gives the undriven actuator's).
3. **Extra delay** d [samples]: on the driven actuator, ``w = V_e[k + r] − σ y[k]`` is
   ``n c_p (v_amp − u_h)/(c_e + n c_p)``, the amplifier's output minus the loss: a causal ARX
   from u[k − L] (L = 0…4) is fitted; d is the largest dead time whose residual is within 2 %
   of the best one (a shorter dead time fits as well with a leading zero tap, a longer one
   misses the amplifier's first sample).
4. **Amplifier bandwidth** [Hz]: the first-order lag (the twin's amplifier) whose output,
   delayed by d, best explains w by least squares (a log grid, then a golden-section search).
5. **Topology n and T_em, Γ**. The recordings determine σ, and for any n the pair
   ``T_em = 2σ (c_e + n c_p)/n`` reproduces every recorded signal (the loss and G of another n
   are an exact reparametrisation: docs/IDENTIFICATION.md). So n is fixed by ``n_parallel`` when
   given, else chosen by the prior that T_em per stack lies nearest ``params["charge.t_em"]``
   (the stack's datasheet value; 4.95 µC/µm in the thesis) in log scale; both hypotheses are
   reported. Γ follows from eq. 4.12 with the ramp's ``s = q/(n Δ_p)``: ``Γ = T (s − T)/c_p``;
   a Γ given by the user is checked against it (:class:`TopologyError` when no n is within a
   factor 1.5). A scan of T_em around σ's value with the chirp fits is reported as evidence.
6. **Loss and G** in that frame: the Preisach fit of the zigzag (eqs. 5.2-5.6) on the aligned
   loss, the structured G paths of the chirps (N4SID then output error, eqs. 5.14-5.22),
   each checked for stability.
7. **Noise**: laser noise [nm] from the slow ramp (residual of a local cubic fit over 41
   samples, white-noise equivalent), V_e noise likewise.
8. **Replay**: the identified twin is run open loop on every recording's commands and its
   y0, y1 compared with the laser (MATLAB fit %): the end-to-end check.

Every failure is an :class:`~piezo_env.identify.common.IdentificationError` subclass whose
message says what to try.
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from ..params import ParameterError, TwinParams
from .common import REF_GAIN, IdentificationError, InputDataError, as_signal, signal_of

__all__ = ["identify_stage", "estimate_ve_row", "estimate_delay", "estimate_bandwidth", "charge_ratio",
           "AlignmentError", "TopologyError", "UnstableModelError", "NumericalError", "REQUIRED", "format_report"]

REQUIRED = ("ramp", "zigzag", "chirp0", "chirp1")
"""The recordings :func:`identify_stage` needs (``piezo_env.foreign.identification_set`` names)."""
MAX_LAG = 4
"""Largest command → V_e dead time tried [samples] (0-2 drawn + 2 of a delay effect)."""


class AlignmentError(IdentificationError):
    """The V_e/laser/command alignment cannot be estimated from the recordings."""


class TopologyError(IdentificationError):
    """The charge circuit's topology (stacks per actuator) or Γ contradicts the recordings."""


class UnstableModelError(IdentificationError):
    """An identified model (a G path) is unstable: the recordings or the alignment are wrong."""


class NumericalError(IdentificationError):
    """A linear-algebra step failed (singular or ill-conditioned data)."""


def _sig(rec, kind, axis, name):
    try:
        return as_signal(signal_of(rec, kind, axis), f"{name}: {kind}{axis}", min_len=50)
    except InputDataError as e:
        raise InputDataError(f"{e} (recording {name!r})") from None


def _lstsq(A, b, what):
    try:
        x, *_ = np.linalg.lstsq(A, b, rcond=None)
    except np.linalg.LinAlgError as e:
        raise NumericalError(f"{what}: least squares failed ({e}); check that the recording is not constant") from None
    return x


# ------------------------------------------------------------------------------------------ alignment


def estimate_ve_row(chirps: dict) -> tuple[int, dict, dict]:
    """(r, σ per undriven actuator [V/µm], evidence) from one-axis chirps (module doc, steps 1-2).

    :param chirps: ``{driven_axis: recording}``.
    :raises AlignmentError: the undriven actuator does not move, or neither pairing fits.
    """
    resid = {0: [], 1: []}
    sigma = {}
    ev = {}
    for ax, rec in chirps.items():
        o = 1 - ax
        ve = _sig(rec, "v_e", o, f"chirp{ax}")
        y = _sig(rec, "y", o, f"chirp{ax}")
        if np.ptp(y) < 1e-3:
            raise AlignmentError(f"chirp{ax}: the undriven actuator {o} moves {np.ptp(y) * 1e3:.3g} nm: its V_e/laser "
                                 f"pairing cannot be estimated; record both lasers and both V_e channels")
        fits = {}
        for m in (0, 1):
            yy = y[: y.size - m] if m else y
            vv = ve[m:]
            A = np.column_stack([yy, np.ones(yy.size)])
            c = _lstsq(A, vv, f"chirp{ax}: V_e{o} against y{o}")
            rr = float(np.sqrt(np.mean((vv - A @ c) ** 2)))
            fits[m] = (float(c[0]), rr)
            resid[m].append(rr)
        best = min(fits, key=lambda m: fits[m][1])
        sigma[o] = fits[best][0]
        ev[f"chirp{ax}"] = {"undriven_actuator": o, "rms_same_row_v": fits[0][1], "rms_next_row_v": fits[1][1],
                            "slope_v_per_um": {"same_row": fits[0][0], "next_row": fits[1][0]}}
    r0, r1 = float(np.mean(resid[0])), float(np.mean(resid[1]))
    r = 0 if r0 < r1 else 1
    ratio = max(r0, r1) / max(min(r0, r1), 1e-15)
    ev["ratio"] = ratio
    if ratio < 1.2:
        raise AlignmentError(f"the V_e row convention is ambiguous: the undriven V_e fits its laser with RMS "
                             f"{r0:.3g} V in the same row and {r1:.3g} V one row later; record a faster chirp "
                             f"(the undriven actuator must move), or give ve_row= (0 same row, 1 next row)")
    # σ of the chosen pairing (a chirp's own choice could differ only when ambiguous)
    for ax, rec in chirps.items():
        sigma[1 - ax] = ev[f"chirp{ax}"]["slope_v_per_um"]["same_row" if r == 0 else "next_row"]
    for o, s in sigma.items():
        if not s > 0:
            raise AlignmentError(f"the undriven actuator {o}'s V_e falls as its laser rises (slope {s:.3g} V/µm): "
                                 f"check the sign and scale of the V_e and laser columns")
    return r, sigma, ev


def _w_signal(rec, ax, r, sigma, name):
    """(u [V], w = V_e[k + r] − σ y[k]) on the driven actuator, aligned to the write of row k."""
    u = _sig(rec, "u", ax, name)
    ve = _sig(rec, "v_e", ax, name)
    y = _sig(rec, "y", ax, name)
    n = u.size - r
    return u[:n], ve[r:r + n] - sigma * y[:n]


def estimate_delay(chirps: dict, r: int, sigma: dict, max_lag: int = MAX_LAG) -> tuple[int, dict]:
    """Extra delay d [samples] of the command before the amplifier (module doc, step 3)."""
    rms = np.zeros(max_lag + 1)
    for ax, rec in chirps.items():
        u, w = _w_signal(rec, ax, r, sigma[ax], f"chirp{ax}")
        k0 = max_lag + 3
        rows = np.arange(k0, u.size)
        for L in range(max_lag + 1):
            A = np.column_stack([w[rows - 1], w[rows - 2], u[rows - L], u[rows - L - 1], u[rows - L - 2],
                                 np.ones(rows.size)])
            c = _lstsq(A, w[rows], f"chirp{ax}: delay ARX")
            rms[L] += float(np.mean((w[rows] - A @ c) ** 2))
    rms = np.sqrt(rms / len(chirps))
    best = float(rms.min())
    ok = [L for L in range(max_lag + 1) if rms[L] <= 1.02 * best]
    L = max(ok)
    d = L
    return d, {"arx_rms_v": {int(k): float(v) for k, v in enumerate(rms)}, "dead_time_samples": L}


def _lag_response(u, a):
    from scipy import signal

    return signal.lfilter([a], [1.0, -(1.0 - a)], u)


def estimate_bandwidth(chirps: dict, d: int, ts: float, obs: dict, coeffs, u_lo: float, u_hi: float, gain: float,
                       lo_hz: float = 100.0, hi_hz: float = 20000.0):
    """First-order amplifier bandwidth [Hz] (module doc, step 4).

    The observed ``(u_p + V_e)/10 = (v_amp − u_h)/10`` of each chirp's driven actuator (``obs[ax]``,
    DAQ-referred, in the identified frame) is compared with the model ``gain/10 · x − F(x)``,
    ``x = lag_f(u[k − d])`` and F the zigzag's Preisach loss (so the loop's own phase is not taken
    for amplifier lag); f minimises the squared error (a log grid, then a golden-section search),
    with a free offset per chirp.
    """
    from .preisach_fit import replay_loss

    data = []
    for ax, rec in chirps.items():
        u = _sig(rec, "u", ax, f"chirp{ax}")
        ud = np.r_[np.full(d, u[0]), u[: u.size - d]] if d else u
        w = obs[ax]
        data.append((ud[: w.size], w))

    def cost(f):
        a = 1.0 - math.exp(-2 * math.pi * f * ts)
        tot = 0.0
        for ud, w in data:
            x = _lag_response(ud - ud[0], a) + ud[0]
            m = gain / REF_GAIN * x - replay_loss(x, coeffs, u_lo, u_hi)
            e = w - m
            tot += float(np.mean((e - e.mean()) ** 2))
        return tot

    grid = np.geomspace(lo_hz, hi_hz, 25)
    cs = [cost(f) for f in grid]
    i = int(np.argmin(cs))
    a_, b_ = math.log(grid[max(i - 1, 0)]), math.log(grid[min(i + 1, grid.size - 1)])
    g = (math.sqrt(5) - 1) / 2
    for _ in range(20):
        c_, d_ = b_ - g * (b_ - a_), a_ + g * (b_ - a_)
        if cost(math.exp(c_)) < cost(math.exp(d_)):
            b_ = d_
        else:
            a_ = c_
    f = math.exp(0.5 * (a_ + b_))
    return f, {"grid_hz": grid.tolist(), "grid_cost": cs, "at_edge": bool(i in (0, grid.size - 1))}


def charge_ratio(sigma: float, n: int, c_e_uF: float, c_p_uF: float) -> float:
    """T_em [µC/µm] of one stack from σ = n T/(2 (c_e + n c_p)) (module doc, step 5)."""
    return 2.0 * sigma * (c_e_uF + n * c_p_uF) / n


# ------------------------------------------------------------------------------------------ observer


def observer(rec, ax, name, *, r, d, n, t_em, c_e, c_p, gain):
    """Aligned (u_in = u[k − d] [V], ũ_p [DAQ-referred V], u_h [DAQ-referred V], y of row k [µm])
    of actuator ``ax``, indexed by the write k (eqs. 4.8-4.9)."""
    u = _sig(rec, "u", ax, name)
    ve = _sig(rec, "v_e", ax, name)
    y = _sig(rec, "y", ax, name)
    m = u.size - r
    x = ve[r:r + m]
    yk = y[:m]
    up = (c_e * x - n * t_em * 0.5 * yk) / (n * c_p)
    u_in = np.r_[np.full(d, u[0]), u[: m - d]] if d else u[:m]
    uh = (gain * u_in - x) / REF_GAIN - up / REF_GAIN
    return u_in, up / REF_GAIN, uh, yk


def _to_refl(p, a1, a2, lim=0.999):
    """(p, r1, r2) with a2 = r2, a1 = r1 (1 + r2): |r1|, |r2|, |p| < 1 is exactly the stable set."""
    r2 = float(np.clip(a2, -lim, lim))
    r1 = float(np.clip(a1 / (1.0 + r2), -lim, lim))
    return float(np.clip(p, -lim, lim)), r1, r2


def structured_fit(u, y, theta0, lim: float = 0.999):
    """Output-error fit of ``k z⁻¹(1 + n z⁻¹)/((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²))`` constrained to
    the stable set (reflection coefficients, module doc of :mod:`.linear`); ``theta0 = (k, n, p,
    a1, a2)`` is projected into it first. Returns ``(k, n, p, a1, a2)``."""
    from scipy import optimize

    from .linear import structured_response

    k, n, p, a1, a2 = (float(v) for v in theta0)
    p, r1, r2 = _to_refl(p, a1, a2, lim)

    def theta(x):
        return (x[0], x[1], x[2], x[3] * (1.0 + x[4]), x[4])

    def resid(x):
        e = structured_response(theta(x), u) - y
        return e if np.all(np.isfinite(e)) else np.full_like(y, 1e6)

    x0 = np.array([k, float(np.clip(n, -5, 5)), p, r1, r2])
    lo = [-np.inf, -5.0, -lim, -lim, -lim]
    hi = [np.inf, 5.0, lim, lim, lim]
    x0 = np.clip(x0, np.array(lo) + 1e-9, np.array(hi) - 1e-9)
    sol = optimize.least_squares(resid, x0, bounds=(lo, hi), method="trf", max_nfev=400, x_scale="jac")
    return tuple(float(v) for v in theta(sol.x))


def _stable_start(u, y, poles):
    """Start of :func:`structured_fit`: the subspace poles projected into the stable set, the
    numerator by linear least squares with that denominator."""
    from scipy import signal

    from .linear import _split_poles

    p, a1, a2 = _split_poles(np.asarray(poles)[:3] if len(poles) >= 3 else np.r_[poles, [0.0] * (3 - len(poles))])
    p, r1, r2 = _to_refl(p, a1, a2, 0.99)
    a1, a2 = r1 * (1.0 + r2), r2
    w = signal.lfilter([1.0], np.convolve([1.0, p], [1.0, a1, a2]), u)
    X = np.column_stack([np.r_[0.0, w[:-1]], np.r_[0.0, 0.0, w[:-2]]])
    b1, b2 = _lstsq(X, y, "structured start")
    return (b1, b2 / b1 if b1 != 0 else 0.0, p, a1, a2)


def _path_fit(u, y, name, order=3):
    """(PathModel, largest |pole| of its structured form): N4SID, then the stable structured fit."""
    from .linear import identify_path, nrmse_fit, structured_response

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            pm = identify_path(u, y, order=order, name=name, refine=False)
            th = structured_fit(u, y, _stable_start(u, y, pm.poles))
    except np.linalg.LinAlgError as e:
        raise NumericalError(f"{name}: N4SID failed ({e}); the chirp may not excite the path, or the alignment is "
                             f"wrong: try ve_row= / extra_delay= explicitly") from None
    except ValueError as e:
        if isinstance(e, IdentificationError):
            raise
        raise NumericalError(f"{name}: identification failed ({e})") from None
    k, n, p, a1, a2 = th
    pm.structured = {"gain": k, "zero": n, "pole": p, "a1": a1, "a2": a2}
    pm.structured_fit_est_pct = pm.structured_fit_val_pct = nrmse_fit(y, structured_response(th, u))
    pm.dc_gain = float(k * (1 + n) / ((1 + p) * (1 + a1 + a2)))
    poles = np.r_[np.roots([1.0, a1, a2]), -p]
    return pm, float(np.max(np.abs(poles)))


def _noise_std(y, half=20):
    """Std of y minus a local cubic over 2·half + 1 samples [input unit], white-equivalent."""
    y = np.asarray(y, dtype=float)
    from scipy.signal import savgol_filter

    if y.size < 4 * half + 10:
        return float("nan")
    e = y - savgol_filter(y, 2 * half + 1, 3)
    # the filter removes (p+1)/(2 half+1) of white noise's variance
    return float(np.std(e[half:-half]) / math.sqrt(1.0 - 4.0 / (2 * half + 1)))


# ------------------------------------------------------------------------------------------ main


def _recordings(recordings):
    if not isinstance(recordings, dict):
        raise InputDataError("recordings must be a dict {name: recording} with the names "
                             f"{', '.join(REQUIRED)}")
    missing = [k for k in REQUIRED if k not in recordings or recordings[k] is None]
    if missing:
        raise InputDataError(f"missing recordings: {', '.join(missing)} (need {', '.join(REQUIRED)}: a slow ramp, "
                             f"a nested zigzag, and a chirp on each actuator with the other at 0 V)")
    for ax in (0, 1):
        rec = recordings[f"chirp{ax}"]
        other = _sig(rec, "u", 1 - ax, f"chirp{ax}")
        if np.any(other != 0):
            raise InputDataError(f"chirp{ax}: actuator {1 - ax} is driven too (u{1 - ax} ≠ 0 V); the chirps must drive "
                                 f"one actuator with the other at 0 V")
        if np.std(_sig(rec, "u", ax, f"chirp{ax}")) == 0:
            raise InputDataError(f"chirp{ax}: actuator {ax} is not driven (u{ax} constant)")
    return {k: recordings[k] for k in REQUIRED}


def identify_stage(recordings: dict, *, params: TwinParams | None = None, n_parallel="auto", gamma_n_per_um=None,
                   ve_row="auto", extra_delay="auto", order: int = 3, replay: bool = True,
                   scan: bool = True, paths_out: dict | None = None, progress=None) -> tuple[TwinParams, dict]:
    """Identify a twin of a stage from its identification recordings (module doc).

    :param recordings: ``{"ramp", "zigzag", "chirp0", "chirp1"}`` → recording
        (:class:`~piezo_env.recording.Recording` or a Simulator ``signals`` dict).
    :param params: the known constants (``charge.c_e_uF``, ``charge.c_p_uF`` per stack,
        ``amplifier.gain``, ``charge.t_em`` as the prior of step 5, the relay plane) and
        everything the recordings do not identify; default ``TwinParams()``.
    :param n_parallel: stacks per actuator: ``"auto"`` or 1, 2, … (asked for).
    :param gamma_n_per_um: Γ [N/µm] to check against the data (None: not checked, reported).
    :param ve_row: ``"auto"``, 0 (V_e in the row of its command) or 1 (one row later).
    :param extra_delay: ``"auto"`` or the extra loop delay [samples] beyond G's z⁻¹.
    :param replay: run the identified twin on the recordings (end-to-end fit %).
    :param scan: report the chirp fits over a T_em scan (evidence for step 5).
    :param paths_out: a dict that receives the four :class:`~piezo_env.identify.linear.PathModel`
        (with their chirp data, for the fit figure; the report keeps only their numbers).
    :param progress: ``progress(done, total, what)``, called after each step (or None).
    :returns: ``(TwinParams, report)``; the report is JSON-able (see :func:`format_report`).
    :raises IdentificationError: subclasses (InputDataError, AlignmentError, TopologyError,
        UnstableModelError, NumericalError, RankDeficientError), each saying what to try.
    """
    from ..progress import step_counter
    from .preisach_fit import fit_preisach, replay_loss

    # V_e row, delay, topology, loss, bandwidth, 4 paths of G, noise (+ the T_em scan, the replay)
    step = step_counter(progress, 10 + bool(scan) + bool(replay))
    p = params if params is not None else TwinParams()
    recs = _recordings(recordings)
    ts = p.ts
    c_e, c_p, gain = p["charge.c_e_uF"], p["charge.c_p_uF"], p["amplifier.gain"]
    chirps = {0: recs["chirp0"], 1: recs["chirp1"]}
    rep: dict = {"inputs": {"c_e_uF": c_e, "c_p_uF_per_stack": c_p, "amplifier_gain": gain,
                            "t_em_prior": p["charge.t_em"]}}
    # 1-2: V_e row and σ
    r_est, sigma, ev = estimate_ve_row(chirps)
    if ve_row == "auto":
        r = r_est
    elif ve_row in (0, 1):
        r = int(ve_row)
        if r != r_est and ev["ratio"] > 3:
            raise AlignmentError(f"ve_row = {r} contradicts the recordings: the undriven V_e fits its laser "
                                 f"{ev['ratio']:.3g}x better with ve_row = {r_est}; drop the option to use the "
                                 f"estimate")
        if r != r_est:
            key = "same_row" if r == 0 else "next_row"
            for ax in (0, 1):
                sigma[1 - ax] = ev[f"chirp{ax}"]["slope_v_per_um"][key]
    else:
        raise InputDataError(f"ve_row = {ve_row!r}: use 'auto', 0 (same row) or 1 (next row)")
    rep["alignment"] = {"ve_row": r, "ve_convention": "same_row" if r == 0 else "next_row", "estimated": ve_row == "auto",
                        "evidence": ev}
    step("V_e row")
    # 3: extra delay
    d_est, dev = estimate_delay(chirps, r, sigma)
    if extra_delay == "auto":
        d = d_est
    else:
        if isinstance(extra_delay, bool) or not isinstance(extra_delay, (int, np.integer)) or not 0 <= extra_delay <= 10:
            raise InputDataError(f"extra_delay = {extra_delay!r}: use 'auto' or an integer 0…10 [samples]")
        d = int(extra_delay)
    rep["alignment"].update({"extra_delay_samples": d, "delay_estimated": extra_delay == "auto", "delay_evidence": dev})
    step("extra delay")
    # 5: topology, T_em, Γ
    ramp = recs["ramp"]
    hyps = {}
    for n in (1, 2):
        t_act = [charge_ratio(sigma[i], n, c_e, c_p) for i in (0, 1)]
        t = float(np.mean(t_act))
        # eq. 4.12's s = q/(nΔ_p) on the ramp's rise, axis 0, aligned
        _, up, _, yk = observer(ramp, 0, "ramp", r=r, d=d, n=n, t_em=t, c_e=c_e, c_p=c_p, gain=gain)
        ve = _sig(ramp, "v_e", 0, "ramp")[r:r + yk.size]
        top = int(np.argmax(yk))
        if top < 50:
            raise InputDataError("ramp: the displacement peaks in its first 50 samples; record a slow ramp from rest "
                                 "(references.ramp)")
        x = n * 0.5 * yk[:top]
        s = float(np.dot(c_e * ve[:top], x) / np.dot(x, x))
        g = t * (s - t) / c_p
        hyps[n] = {"t_em_per_actuator": t_act, "t_em": t, "s_uC_per_um": s, "gamma_n_per_um": g,
                   "prior_distance": abs(math.log(t / p["charge.t_em"])) if t > 0 else math.inf}
    if n_parallel == "auto":
        n_sel = min(hyps, key=lambda k: hyps[k]["prior_distance"])
        rule = "T_em prior"
        if gamma_n_per_um is not None:
            n_sel = min(hyps, key=lambda k: abs(math.log(max(hyps[k]["gamma_n_per_um"], 1e-12) / gamma_n_per_um)))
            rule = "given Γ"
    else:
        if isinstance(n_parallel, bool) or not isinstance(n_parallel, (int, np.integer)) or n_parallel < 1:
            raise InputDataError(f"n_parallel = {n_parallel!r}: use 'auto' or a positive integer (stacks per actuator)")
        n_sel = int(n_parallel)
        rule = "given"
        if n_sel not in hyps:
            t_act = [charge_ratio(sigma[i], n_sel, c_e, c_p) for i in (0, 1)]
            hyps[n_sel] = {"t_em_per_actuator": t_act, "t_em": float(np.mean(t_act)), "s_uC_per_um": math.nan,
                           "gamma_n_per_um": math.nan, "prior_distance": math.nan}
    if gamma_n_per_um is not None:
        gg = hyps[n_sel]["gamma_n_per_um"]
        if not (gg > 0 and abs(math.log(gg / gamma_n_per_um)) <= math.log(1.5)):
            others = ", ".join(f"n = {k}: Γ = {h['gamma_n_per_um']:.3g}" for k, h in hyps.items())
            raise TopologyError(f"Γ = {gamma_n_per_um:g} N/µm contradicts the recordings with n_parallel = {n_sel}: "
                                f"they imply Γ = {gg:.3g} N/µm ({others}); drop --gamma to use the recordings' value, "
                                f"or check c_e, c_p and the stack count")
    t_em = hyps[n_sel]["t_em"]
    if not t_em > 0:
        raise TopologyError(f"T_em = {t_em:.3g} µC/µm for n_parallel = {n_sel}: not physical; check the V_e column")
    rep["charge"] = {"n_parallel": n_sel, "rule": rule, "t_em": t_em, "gamma_n_per_um": hyps[n_sel]["gamma_n_per_um"],
                     "sigma_v_per_um": {str(k): v for k, v in sigma.items()},
                     "hypotheses": {str(k): v for k, v in hyps.items()},
                     "note": "the recordings fix σ = n T_em/(2(c_e + n c_p)); every n with its T_em reproduces "
                             "them, n is chosen by the rule"}
    step("stacks per actuator, T_em, Γ")
    kw = dict(r=r, d=d, n=n_sel, t_em=t_em, c_e=c_e, c_p=c_p, gain=gain)
    # 6: the loss (zigzag) and G (chirps)
    zz = recs["zigzag"]
    pfits = {}
    zz_axes = [ax for ax in (0, 1) if np.ptp(_sig(zz, "u", ax, "zigzag")) > 0]
    if 0 not in zz_axes:
        raise InputDataError("zigzag: actuator 0 is not driven (u0 constant); the loss model is fitted on actuator 0")
    for ax in zz_axes:
        u_in, _, uh, _ = observer(zz, ax, "zigzag", **kw)
        try:
            pfits[ax] = fit_preisach(u_in, u_h=uh, u_lo=p["hysteresis.u_lo"], u_hi=p["hysteresis.u_hi"])
        except np.linalg.LinAlgError as e:
            raise NumericalError(f"zigzag axis {ax}: Preisach least squares failed ({e}); record a zigzag with "
                                 f"more reversal levels (references.zigzag)") from None
    coeffs = pfits[0].coeffs
    if 1 in pfits:
        m0 = replay_loss(pfits[1].u_in, coeffs, p["hysteresis.u_lo"], p["hysteresis.u_hi"])
        m1 = replay_loss(pfits[1].u_in, pfits[1].coeffs, p["hysteresis.u_lo"], p["hysteresis.u_hi"])
        scale_1 = float(np.dot(m1, m0) / np.dot(m0, m0))
    else:  # actuator 1 not in the zigzag: its scale stays as given
        scale_1 = float(p["hysteresis.scale_1"])
    rep["hysteresis"] = {str(ax): {"loop_error_rms_pct": f.loop_error_rms_pct, "loop_error_max_pct": f.loop_error_max_pct,
                                   "condition": f.condition, "rank": f.rank} for ax, f in pfits.items()}
    rep["hysteresis"]["scale_1"] = scale_1
    rep["hysteresis"]["scale_1_identified"] = 1 in pfits
    step("Preisach loss")
    # 4: amplifier bandwidth, with the loss model of the zigzag
    obs = {}
    for ax in (0, 1):
        _, up, _, _ = observer(chirps[ax], ax, f"chirp{ax}", **kw)
        x = _sig(chirps[ax], "v_e", ax, f"chirp{ax}")[r:r + up.size]
        obs[ax] = up + x / REF_GAIN
    f_amp, fev = estimate_bandwidth(chirps, d, ts, obs, coeffs, p["hysteresis.u_lo"], p["hysteresis.u_hi"], gain)
    rep["amplifier"] = {"bandwidth_hz": f_amp, "model": "first-order lag", "at_grid_edge": fev["at_edge"],
                        "evidence": fev}
    step("amplifier bandwidth")
    paths = {}
    for name, (ai, ao) in {"g00": (0, 0), "g01": (0, 1), "g10": (1, 0), "g11": (1, 1)}.items():
        _, up, _, _ = observer(chirps[ai], ai, f"chirp{ai}", **kw)
        y = _sig(chirps[ai], "y", ao, f"chirp{ai}")[: up.size]
        pm, pmax = _path_fit(up, y, name, order)
        if not pm.structured_fit_est_pct >= 50.0:
            raise UnstableModelError(
                f"{name.upper()}: the best stable model of eqs. 5.20-5.22 fits the chirp {pm.structured_fit_est_pct:.1f} % "
                f"only (ve_row = {r}, extra delay {d}, n_parallel = {n_sel}); check the chirp (both lasers, other "
                f"actuator at 0 V) or give ve_row= / extra_delay= explicitly")
        if pmax >= 1.0:
            raise UnstableModelError(
                f"{name.upper()} is unstable (|pole| {pmax:.4g}) with ve_row = {r}, extra delay {d}, n_parallel = "
                f"{n_sel}: the recordings do not fit a stable model of eqs. 5.20-5.22; check the chirp (both lasers, "
                f"other actuator at 0 V) or give ve_row= / extra_delay= / n_parallel= explicitly")
        paths[name] = pm
        step(name.upper())
    if paths_out is not None:
        paths_out.update(paths)
    rep["linear"] = {k: {"n4sid_fit_pct": m.fit_est_pct if m.fit_est_pct > -1e3 else -1e3, "fit_pct": m.structured_fit_est_pct, "structured_fit_pct": m.structured_fit_est_pct,
                         "dc_gain_um_per_v": m.dc_gain, "structured": m.structured} for k, m in paths.items()}
    # 7: noise
    yr = [_noise_std(_sig(ramp, "y", i, "ramp")) for i in (0, 1)]
    ver = [_noise_std(_sig(ramp, "v_e", i, "ramp")) for i in (0, 1)]
    laser_nm = float(np.nanmean(yr)) * 1e3
    ai_v = float(np.nanmean(ver))
    rep["noise"] = {"laser_nm": [v * 1e3 for v in yr], "ai_v": ver}
    step("noise")
    over = {"timing.extra_delay_samples": d, "charge.n_parallel": n_sel, "charge.t_em": t_em,
            "hysteresis.coeffs": tuple(float(c) for c in coeffs), "hysteresis.scale_1": scale_1,
            "hysteresis.relax_tau_ms": 0.0}
    from ..plant.amplifier import load_capacitance_uF

    c_load = load_capacitance_uF(c_p, n_sel, c_e)
    over["amplifier.r_out_ohm"] = 1.0 / (2.0 * math.pi * f_amp * c_load * 1e-6)
    over["amplifier.bw_max_hz"] = max(p["amplifier.bw_max_hz"], 2 * f_amp)
    if math.isfinite(laser_nm) and laser_nm > 0:
        over["sensing.laser_noise_nm"] = laser_nm
    if math.isfinite(ai_v) and ai_v > 0:
        over["sensing.ai_noise_v"] = ai_v
    for name in ("g00", "g01", "g11"):
        for key, v in paths[name].structured.items():
            over[f"mechanics.{name}_{key}"] = float(v)
    over["mechanics.g10_ratio"] = float(paths["g10"].dc_gain / paths["g01"].dc_gain)
    if gamma_n_per_um is None and hyps[n_sel]["gamma_n_per_um"] > 0:
        over["charge.gamma_n_per_um"] = float(hyps[n_sel]["gamma_n_per_um"])
    try:
        twin = TwinParams({**p.as_dict(), **over})
    except ParameterError as e:
        raise IdentificationError(f"the identified values are not a valid twin: {e}") from None
    rep["overrides"] = {k: (list(v) if isinstance(v, tuple) else v) for k, v in over.items()}
    if scan:
        rep["t_em_scan"] = _t_em_scan(chirps, kw, order)
        step("T_em scan")
    if replay:
        rep["replay"] = replay_fit(twin, recs)
        step("replay")
    return twin, rep


def _t_em_scan(chirps, kw, order, factors=(0.5, 0.7, 0.85, 1.0, 1.2, 1.4, 2.0)):
    """N4SID fits of G00 and G01 over T_em × factor (the observer's y term; evidence of step 5)."""
    out = []
    for f in factors:
        k2 = dict(kw, t_em=kw["t_em"] * f)
        row = {"factor": f, "t_em": k2["t_em"]}
        for name, (ai, ao) in {"g00": (0, 0), "g01": (0, 1)}.items():
            _, up, _, _ = observer(chirps[ai], ai, f"chirp{ai}", **k2)
            y = _sig(chirps[ai], "y", ao, f"chirp{ai}")[: up.size]
            try:
                pm, pmax = _path_fit(up, y, name, order)
                row[name] = {"fit_pct": pm.structured_fit_est_pct, "max_pole": pmax}
            except IdentificationError as e:
                row[name] = {"error": str(e)}
        out.append(row)
    return out


def replay_fit(twin: TwinParams, recs: dict) -> dict:
    """Fit % (MATLAB NRMSE) of the twin's open-loop laser readings against every recording's."""
    from ..simulator import Simulator
    from .linear import nrmse_fit

    sim = Simulator(twin)
    out = {}
    for name, rec in recs.items():
        u0 = signal_of(rec, "u", 0)
        u1 = signal_of(rec, "u", 1)
        sig = sim.open_loop(u0, u1, seed=0).signals
        row = {}
        for ax in (0, 1):
            y = signal_of(rec, "y", ax)
            try:
                row[f"y{ax}"] = nrmse_fit(y, sig[f"y{ax}_meas"][: y.size])
            except InputDataError:
                row[f"y{ax}"] = math.nan
        out[name] = row
    return out


def format_report(rep: dict) -> str:
    """The report as a few text lines."""
    a, c = rep["alignment"], rep["charge"]
    lines = [f"alignment: V_e {a['ve_convention']} ({'estimated' if a['estimated'] else 'given'}; undriven V_e vs "
             f"laser, RMS ratio of the two pairings {a['evidence']['ratio']:.3g}), extra delay "
             f"{a['extra_delay_samples']} samples ({'estimated' if a['delay_estimated'] else 'given'})",
             f"amplifier: first-order lag, {rep['amplifier']['bandwidth_hz']:.0f} Hz",
             f"charge: n_parallel = {c['n_parallel']} ({c['rule']}), T_em = {c['t_em']:.4g} µC/µm, Γ (eq. 4.12) = "
             f"{c['gamma_n_per_um']:.4g} N/µm; σ = "
             + ", ".join(f"{float(v):.4g}" for v in c["sigma_v_per_um"].values()) + " V/µm; hypotheses: "
             + "; ".join(f"n = {k}: T_em {h['t_em']:.3g}, Γ {h['gamma_n_per_um']:.3g}" for k, h in c["hypotheses"].items())]
    for ax in [a for a in ("0", "1") if a in rep["hysteresis"]]:
        h = rep["hysteresis"][ax]
        lines.append(f"Preisach axis {ax}: loop error {h['loop_error_rms_pct']:.2f} % RMS, "
                     f"{h['loop_error_max_pct']:.2f} % max of span; scale_1 {rep['hysteresis']['scale_1']:.4f}")
    for k, m in rep["linear"].items():
        lines.append(f"{k.upper()}: fit {m['fit_pct']:.1f} % (structured form of eqs. 5.20-5.22, stable; N4SID start "
                     f"{m['n4sid_fit_pct']:.1f} %), "
                     f"DC gain {m['dc_gain_um_per_v']:.3f} µm/V")
    lines.append("noise: laser " + ", ".join(f"{v:.3g}" for v in rep["noise"]["laser_nm"]) + " nm")
    if "replay" in rep:
        lines.append("twin replay fit %: " + "; ".join(f"{k} y0 {v['y0']:.1f} y1 {v['y1']:.1f}"
                                                      for k, v in rep["replay"].items()))
    return "\n".join(lines)
