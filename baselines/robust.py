"""Robust cross-coupled control (ref. [20], S. S. Yen et al.; ch. 7.5.2, eq. 7.1, Fig. 7-17): the
thesis's argument that an integrator cannot track a sine, as a measurement on the twin.

The thesis reduces its cross-coupled loop to a SISO loop (Fig. 7-17), ε = ε_0 / (1 + C·K)
(eq. 7.1), C the sync unit (its D), and lists Yen et al.'s design conditions, the first of which
makes C contain an integrator, C(s) = Ĉ(s)/s. It then takes "the simplest controller that
satisfied all four conditions C(s) = 1/s", "equivalent to an I controller (integrator) that
cannot track sinusoidal wave", and reports that in its experiment it tracked the stair better
than its own PI but had "almost no effect" at 30 Hz.

On the twin the sync unit of the thesis's loop (``sync_mode = "stage2"``, eq. 6.8) becomes the
integrator: Dp = 0 and Di/(1 − z⁻¹) with Di = k·Ts, the backward-Euler form of k/s. Its
frequency response (closed form, tested against ``control.sync.sync_step`` fed a sine)::

    C(e^{jωTs}) = Di / (1 − e^{−jωTs}) = Di e^{jωTs/2} / (2j sin(ωTs/2)),
    |C| = Di / (2 sin(ωTs/2)) ≈ k/ω,     ∠C = −90° + ωTs/2                                  (R1)

At 30 Hz, |C| = k/188.5 s⁻¹ at −88.92°: the gain that decides how much of ε_0 the loop removes
falls as 1/f, and the −90° phase adds to the plant's lag. :func:`integrator_argument` measures
the amplitude of the 30 Hz component of the sync error y0 − y1 (and the stair's sync error
std) with no sync unit, with the integrator (the thesis's literal 1/s, and k = 100 s⁻¹, the
integral gain of the thesis's own D), and with the thesis's PI D(z).
"""

from __future__ import annotations

import cmath
import math
from dataclasses import replace

import numpy as np

from .thesis import thesis_gains

#: the robust CCC's integrator C(s) = k/s [V/µm per second]: the thesis's Di = 0.02 per tick at 5 kHz
ROBUST_CCC_K_PER_S = 100.0
#: the loop's sample period [s] (5 kHz, Fig. 2-15; the references are sampled at it)
TS = 1.0 / 5000.0

__all__ = ["integrator_response", "measured_integrator_response", "sync_amplitude_nm", "integrator_argument",
           "LITERAL_K_PER_S"]

LITERAL_K_PER_S = 1.0
"""The thesis's C(s) = 1/s read literally [V/µm per second]."""


def integrator_response(di: float, f_hz: float, ts: float) -> complex:
    """(R1): Di/(1 − e^{−jωTs}) at ``f_hz``, the discrete integrator of the sync unit."""
    w = 2.0 * math.pi * f_hz * ts
    return di / (1.0 - cmath.exp(-1j * w))


def measured_integrator_response(di: float, f_hz: float, ts: float, n_periods: int = 20) -> complex:
    """The sync unit's own code (``control.sync.sync_step``, Dp = 0, stage 2) fed Δy = sin(ωt):
    the complex gain of its correction D·Δy, fitted by least squares over the last half."""
    from piezo_env.control.gains import SYNC_STAGE2
    from piezo_env.control.sync import sync_step

    n = int(round(n_periods / (f_hz * ts)))
    t = np.arange(n) * ts
    x = np.sin(2.0 * math.pi * f_hz * t)
    d = np.empty(n)
    integ = 0.0
    for k in range(n):
        _, c1, integ = sync_step(0.0, 0.0, 0.0, float(x[k]), integ, 0.0, di, SYNC_STAGE2)
        d[k] = c1
    h = n // 2
    X = np.column_stack([np.sin(2 * math.pi * f_hz * t[h:]), np.cos(2 * math.pi * f_hz * t[h:]), np.ones(n - h)])
    (a, b, _), *_ = np.linalg.lstsq(X, d[h:], rcond=None)
    return complex(a, b)  # Im{C e^{jωt}} = Re C·sin(ωt) + Im C·cos(ωt)


def sync_amplitude_nm(result) -> float:
    """Amplitude [nm] of the reference-frequency component of y0 − y1 over the scored ticks."""
    s, ref = result.signals, result.reference
    m = ref.mask.astype(bool)
    dy = (s["y0_meas"] - s["y1_meas"])[m]
    t = ref.t[m]
    w = 2.0 * math.pi * ref.freq_hz
    X = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    (a, b, _), *_ = np.linalg.lstsq(X, dy, rcond=None)
    return 1e3 * math.hypot(a, b)


def integrator_argument(sim=None, k_per_s: float | None = None, seed: int = 0, duration_s: float = 1.0,
                        freq_hz: float = 30.0) -> dict:
    """Measure the argument of ch. 7.5.2 on the twin.

    :returns: per sync unit (``none``: no sync unit; ``integrator_literal``: C = 1/s;
        ``integrator``: C = k/s; ``pi``: the thesis's D) the amplitude of the sync error at
        ``freq_hz`` [nm] and the stair's sync error std [nm]; and the closed form (R1) at
        ``freq_hz`` for both integrators.
    """
    from piezo_env import Simulator, references

    sim = sim if sim is not None else Simulator()
    k = ROBUST_CCC_K_PER_S if k_per_s is None else float(k_per_s)
    sine = references.sine(freq_hz, duration_s)
    stair = references.stair()
    units = {"none": lambda g: replace(g, sync_mode="off"),
             "integrator_literal": lambda g: replace(g, sync_kp=0.0, sync_ki=LITERAL_K_PER_S * TS),
             "integrator": lambda g: replace(g, sync_kp=0.0, sync_ki=k * TS),
             "pi": lambda g: g}
    ref_name = f"sine{freq_hz:g}" if freq_hz in (30.0, 60.0, 100.0) else "sine30"
    out = {"k_per_s": k, "freq_hz": freq_hz, "units": {}}
    for name, rule in units.items():
        rs = sim.run(sine, rule(thesis_gains(ref_name)), seed=seed)
        rt = sim.run(stair, rule(thesis_gains("stair")), seed=seed, record=False)
        out["units"][name] = {"sync_amplitude_nm": sync_amplitude_nm(rs), "stair_sync_std_nm": rt.metrics["sync_std_nm"],
                              "sine_std_b_nm": rs.metrics["error_std_nm"]["b"]}
    for name, kk in (("integrator_literal", LITERAL_K_PER_S), ("integrator", k)):
        c = integrator_response(kk * TS, freq_hz, TS)
        out["units"][name]["gain_v_per_um"] = abs(c)
        out["units"][name]["phase_deg"] = math.degrees(cmath.phase(c))
    return out
