"""Twin recordings with one hidden effect, for the proof (``scripts/prove_diagnosis.py``) and tests.

The generator is the twin's own kernel driven open loop (:meth:`piezo_env.Simulator.open_loop`,
the one plant tick of ``plant/tick.py``), not the diagnosis's simulator. Effects the kernel models are set
through its parameters (delay, amplifier bandwidth via ``r_out``, slew, saturation via
``v_max``, rate dependence via ``relax_tau_ms``, quantisation via ``daq_bits``, cross-coupling
via ``g10_ratio``); the others are added to its signals with forms that differ from the
diagnosis's candidate terms (creep: a four-element log-spaced chain on the true u_p; thermal
drift: an exponential approach; resonance: a mode on u_p; cyclic error on the true position;
leakage: a leaky c_e on V_e).

The twin is also *perturbed* (loss slope, hysteresis width, G gains), so the uncalibrated
nominal twin misfits the recording; the effect is scaled until its RMS contribution to y (or
V_e) is at most ``conceal`` times that misfit.
"""

from __future__ import annotations

import math

import numpy as np

from ..layout import INV_REF_GAIN

__all__ = ["excitation", "make_recording", "SYNTH_EFFECTS"]

SYNTH_EFFECTS = ("creep", "rate_dependent_hysteresis", "delay", "amplifier_bandwidth", "slew_limit", "resonance",
                 "thermal_drift", "charge_leakage", "cross_coupling", "saturation", "sensor_nonlinearity",
                 "quantization")


def excitation(kind: str, duration_s: float, fs: float, rng: np.random.Generator) -> np.ndarray:
    """A DAQ voltage command [V] within 0.3 … 5.5 V: ``zigzag``, ``chirp`` or ``stair``.

    Each repeats its pattern so that the held-out tail sees what the training part saw.
    """
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    if kind == "zigzag":
        per = duration_s / 4
        levels = rng.uniform(2.0, 5.5, 6)
        pts_t, pts_v = [0.0], [0.3]
        k = 0
        tt = 0.0
        while tt < duration_s:
            for lv in levels:
                tt += per / 12
                pts_t.append(tt)
                pts_v.append(lv)
                tt += per / 12
                pts_t.append(tt)
                pts_v.append(0.3 + 0.3 * rng.random())
                k += 1
        u = np.interp(t, pts_t, pts_v)
    elif kind == "chirp":
        per = duration_s / 3
        tau = np.mod(t, per)
        f0, f1 = 2.0, 250.0
        ph = 2 * np.pi * (f0 * tau + 0.5 * (f1 - f0) / per * tau ** 2)
        amp = 1.8 / (1.0 + 3.0 * tau / per)  # tapered: roughly constant velocity at the top
        u = 2.6 + amp * np.sin(ph) + 0.6 * np.sin(2 * np.pi * 3.0 / per * t)
    elif kind == "stair":
        u = np.empty(n)
        k = 0
        while k < n:
            m = int(rng.uniform(0.03, 0.15) * fs)
            u[k:k + m] = rng.uniform(0.3, 5.5)
            k += m
        w = max(1, int(round(0.003 * fs)))  # 3 ms linear ramps between the levels
        u = np.convolve(np.r_[np.full(w, u[0]), u], np.ones(w) / w, mode="full")[w: w + n]
    else:
        raise ValueError(f"excitation kind {kind!r}: use zigzag, chirp or stair")
    return np.clip(u, 0.0, 6.0)


def _perturbed(rng):
    from ..params import TwinParams

    p = TwinParams()
    q = list(p["hysteresis.coeffs"])
    q[0] *= 1 + rng.normal(0, 0.03)
    w = 1 + rng.normal(0, 0.2)
    q[1] *= w
    q[2] *= w
    g = 1 + rng.normal(0, 0.03)
    ov = {"hysteresis.coeffs": q}
    for name in ("g00", "g01", "g11"):
        ov[f"mechanics.{name}_gain"] = p[f"mechanics.{name}_gain"] * g
    return ov


def _run(over, u0, u1, seed):
    from ..params import TwinParams
    from ..simulator import Simulator

    return Simulator(TwinParams(over)).open_loop(u0, u1, seed=seed).signals


def _lp(x, a):
    y = np.empty_like(x)
    s = x[0]
    for k in range(x.size):
        s += a * (x[k] - s)
        y[k] = s
    return y


def _apply_post(effect, mag, sig, fs, t, ce_uF):
    """Return (y0_meas, y1_meas, ve0) with a post-hoc effect of magnitude ``mag`` (1 = reference size)."""
    y0, y1, ve0 = sig["y0_meas"].copy(), sig["y1_meas"].copy(), sig["v_e0"].copy()
    ts = 1.0 / fs
    if effect == "creep":
        # log-time creep as a chain of four Kelvin-Voigt elements one decade apart (zero at DC:
        # the static gain is the calibration's business), on the true position
        for ax, yy in ((0, y0), (1, y1)):
            y_true = sig[f"y{ax}"]
            c = np.zeros_like(y_true)
            for tau in (0.02, 0.2, 2.0, 20.0):
                c += _lp(y_true, 1 - math.exp(-ts / tau)) - y_true
            yy += 0.01 * mag * c
        return y0, y1, ve0
    if effect == "thermal_drift":
        T = t[-1] - t[0]
        d = 0.05 * mag * (1 - np.exp(-(t - t[0]) / (1.5 * T)))
        return y0 + d, y1 + 0.7 * d, ve0
    if effect == "resonance":
        # an extra structural mode in parallel with the plant, ω²/(s² + 2ζωs + ω²) − 1 (zero at DC),
        # Tustin-discretised (the diagnosis's candidate is matched-pole), one tick delay like G
        from scipy.signal import bilinear, lfilter

        f, z = 700.0, 0.05
        w = 2 * np.pi * f
        b, a = bilinear([w * w], [1.0, 2 * z * w, w * w], fs)
        for ax, yy in ((0, y0), (1, y1)):
            up = np.r_[0.0, sig[f"u_p{ax}"][:-1]] * INV_REF_GAIN
            yy += 0.05 * mag * (lfilter(b, a, up) - up)
        return y0, y1, ve0
    if effect == "sensor_nonlinearity":
        per = 0.6328 / 2
        y0 = y0 + 0.005 * mag * np.cos(2 * np.pi * sig["y0"] / per + 0.7)
        y1 = y1 + 0.005 * mag * np.cos(2 * np.pi * sig["y1"] / per + 0.7)
        return y0, y1, ve0
    if effect == "charge_leakage":
        tau = 4.0 / max(mag, 1e-9)
        a = 1 - math.exp(-ts / tau)
        ve = sig["v_e0"]
        out = np.empty_like(ve)
        out[0] = ve[0]
        for k in range(1, ve.size):
            out[k] = (1 - a) * (out[k - 1] + ve[k] - ve[k - 1])
        return y0, y1, out
    raise ValueError(effect)


def _kernel_override(effect, mag, base, u0):
    from ..params import TwinParams

    p = TwinParams(base)
    if effect == "delay":
        return {"timing.extra_delay_samples": max(1, int(round(mag)))}
    if effect == "amplifier_bandwidth":
        return {"amplifier.r_out_ohm": p["amplifier.r_out_ohm"] * (1 + mag)}
    if effect == "slew_limit":
        du = np.max(np.abs(np.diff(u0))) * 10 * 5000 * 1e-3  # V/ms piezo side at the command
        return {"amplifier.slew_v_per_ms": max(du / (1 + 3 * mag), 0.05)}
    if effect == "saturation":
        return {"amplifier.v_max": 10 * float(np.max(u0)) * (1 - 0.08 * mag)}
    if effect == "rate_dependent_hysteresis":
        return {"hysteresis.relax_tau_ms": 0.02 + 0.5 * mag}
    if effect == "quantization":
        return {"sensing.daq_bits": int(round(11 - 2 * (mag - 1)))}
    if effect == "cross_coupling":
        return {"mechanics.g10_ratio": p["mechanics.g10_ratio"] * (1 + 0.15 * mag)}
    raise ValueError(effect)


KERNEL_EFFECTS = ("delay", "amplifier_bandwidth", "slew_limit", "saturation", "rate_dependent_hysteresis",
                  "quantization", "cross_coupling")


def make_recording(effect: str | None, *, excitation_kind: str = "zigzag", duration_s: float = 4.0, seed: int = 0,
                   two_axis: bool = False, conceal: float = 0.5, fs: float = 5000.0):
    """One twin recording with ``effect`` hidden (None = null run).

    :returns: (Recording, truth dict: effect, magnitude, settings, rms contribution, nominal misfit).
    """
    from ..params import TwinParams
    from ..recording import FORMAT, Recording

    rng = np.random.default_rng(seed)
    u0 = excitation(excitation_kind, duration_s, fs, rng)
    two = two_axis or effect == "cross_coupling"
    u1 = excitation("stair" if excitation_kind != "stair" else "zigzag", duration_s, fs, rng) * 0.8 if two \
        else np.zeros_like(u0)
    base = _perturbed(rng)
    t = np.arange(u0.size) / fs
    sig0 = _run(base, u0, u1, seed)
    nominal = _run({}, u0, u1, seed)
    misfit = float(np.sqrt(np.mean((sig0["y0_meas"] - nominal["y0_meas"]) ** 2)))
    misfit_ve = float(np.sqrt(np.mean((sig0["v_e0"] - nominal["v_e0"]) ** 2)))
    mag = 1.0
    settings = {}
    contrib = 0.0
    sig = sig0
    y0, y1, ve0 = sig0["y0_meas"], sig0["y1_meas"], sig0["v_e0"]
    if effect is not None:
        for _try in range(8):
            if effect in KERNEL_EFFECTS:
                settings = _kernel_override(effect, mag, base, u0)
                sig = _run({**base, **settings}, u0, u1, seed)
                y0, y1, ve0 = sig["y0_meas"], sig["y1_meas"], sig["v_e0"]
            else:
                settings = {"magnitude": mag}
                y0, y1, ve0 = _apply_post(effect, mag, sig0, fs, t, 84.0)
            if effect == "charge_leakage":
                contrib = float(np.sqrt(np.mean((ve0 - sig0["v_e0"]) ** 2)))
                ref = misfit_ve
            else:
                contrib = float(np.sqrt(np.mean((y0 - sig0["y0_meas"]) ** 2)))
                ref = misfit
            if effect not in KERNEL_EFFECTS and effect != "charge_leakage" and _try == 0 and contrib > 0:
                # linear in the magnitude: aim at 0.8 × the concealment limit directly
                # (cyclic error capped at 10 nm, the upper end quoted for heterodyne interferometers)
                mag = min(0.8 * conceal * ref / contrib, 2.0 if effect == "sensor_nonlinearity" else 50.0)
                continue
            if contrib <= conceal * ref or effect in ("delay",) and mag <= 1:
                break
            if effect == "quantization":
                mag -= 0.5
                if mag < -1.5:
                    break
            else:
                mag *= max(0.3, min(0.8, conceal * ref / max(contrib, 1e-12)))
    data = {"t": t, "u0": u0, "y0": y0, "ve0": ve0}
    if two:
        data.update({"u1": u1, "y1": y1})
    meta = {"format": FORMAT, "sample_rate_hz": f"{fs:g}", "source": "piezo-lab twin (diagnosis proof)",
            "axes": "2" if two else "1"}
    truth = {"effect": effect or "none", "magnitude": mag, "settings": settings, "contribution_rms": contrib,
             "nominal_misfit_rms": misfit if effect != "charge_leakage" else misfit_ve,
             "excitation": excitation_kind, "seed": seed, "two_axis": two,
             "perturbation": {k: (list(v) if isinstance(v, (list, tuple)) else v) for k, v in base.items()}}
    _ = TwinParams
    return Recording(data, meta), truth
