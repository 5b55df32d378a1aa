"""Physics the nominal twin leaves out, as parametric terms: what ``piezo-lab diagnose`` finds.

Five effects of the diagnosis's catalogue (docs/DIAGNOSIS.md) act on the plant's *outputs*
and the capacitor's charge; the ``effects.*`` keys of :class:`~piezo_env.params.TwinParams`
set them (every default 0 = off, and then the kernel runs its plain variant, so the nominal
twin is unchanged to the bit). With ``y`` the position the mechanics give (eq. 5.14), per
path i (A: 0, B: 1)::

    y_true,i  = y_i + creep(y_i) + drift(t) + mode_i                 the stage's position [µm]
    y_seen,i  = y_true,i + A cos(2π y_true,i / P + φ)                what the laser sees [µm]
    V_e,i     = (v_i − u_h,i + T_em2·y_i/(2 c_p2) − L_i/c_p2)/(1 + c_e/c_p2),
    L_i      ← L_i + K_leak·V_e,i                                    leak of c_e

* **Creep** (``effects.creep_w_50ms/500ms/5s`` or the equal-weight ``creep_per_decade``):
  a chain of Kelvin-Voigt (first-order lag) elements, τ_j = 0.05, 0.5, 5 s (one decade
  apart), ``creep = Σ_j w_j (lag_j(y) − y)`` with ``lag += (1 − e^(−Ts/τ_j))(y − lag)``.
  Zero at DC, so the static gain stays the calibration's; after a step the position
  approaches its final value by about ``w`` of the step per decade of time between 50 ms
  and 5 s (the log-time creep of piezo stacks). It acts on the position only: the charge
  circuit's ``T_em·y`` term keeps the strain of the nominal model (as in the diagnosis's fit).
* **Thermal drift** (``drift_nm_per_s``, ``drift_nm_per_s2``): ``d(t) = r₁ t + r₂ t²``, t
  from the start of the run, the same on both paths (expansion of the frame, not strain).
* **Extra structural mode** (``resonance_hz``, ``resonance_zeta``, ``resonance_gain``,
  ``resonance_gain_delayed``): a second-order mode ``M`` with unit DC gain (matched poles
  of ω²/(s² + 2ζωs + ω²)) in parallel with G on each actuator's DAQ-referred ``ũ_p``,
  ``r_k = (M(z) − 1) z⁻¹ ũ_p`` (zero at DC, one tick of delay like G), added as
  ``g_a r_k + g_b r_(k−1)``. Path i sees actuator i's mode.
* **Interferometer cyclic error** (``cyclic_error_nm``, ``cyclic_period_um``,
  ``cyclic_phase_rad``): the periodic nonlinearity of a heterodyne interferometer,
  period λ/2 or λ/4; the laser's noise and 0.3 nm quantum come after it.
* **Charge leakage of c_e** (``leak_tau_s``): a resistor R across the measuring capacitor
  carries away the charge L = ∫ V_e/R dt, so ``c_e V_e + L = c_p2 u_p + T_em2 y/2``. At a
  held actuator voltage V_e decays with τ = R (c_e + c_p2) (the piezo branch is in
  parallel with c_e as seen from R), exactly ``e^(−Ts/τ)`` per tick with
  ``K_leak = (c_e + c_p2)(1 − e^(−Ts/τ))`` [µF]. Unlike the other four it changes the
  plant: the leaked voltage appears across the piezo (u_p = v − u_h − V_e).

The numba helpers below are inlined into the one plant tick (``plant/tick.py``) with
``fx=True``, which the kernel's effects variant and the per-tick twin (``hardware/sim_backend``)
run; the plain-Python reference (``loop/reference.py``) writes the same equations out from
the parameters.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from ..layout import (FS_CREEP, FS_LEAK, FS_MODE, FS_TICK, P_CREEP_A0, P_CREEP_W0,
                           P_CYC_AMP, P_CYC_K, P_CYC_PHI, P_DRIFT1, P_DRIFT2, P_FX, P_LEAK_K,
                           P_MODE_A1, P_MODE_A2, P_MODE_G, P_MODE_GA, P_MODE_GB)

__all__ = ["CREEP_TAUS_S", "CREEP_KEYS", "mode_biquad", "pack_effects", "effects_on", "effects_read", "mode_write",
           "leak_write"]

CREEP_TAUS_S = (0.05, 0.5, 5.0)
"""Time constants [s] of the creep chain (Kelvin-Voigt elements one decade apart)."""
CREEP_KEYS = ("effects.creep_w_50ms", "effects.creep_w_500ms", "effects.creep_w_5s")


def mode_biquad(f_hz: float, zeta: float, fs_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Discrete (matched-pole) 2nd-order mode ω²/(s² + 2ζωs + ω²) with unit DC gain.

    :returns: (b, a) = ([0, g, 0], [1, a1, a2]), ``M(z) = g z⁻¹ / (1 + a1 z⁻¹ + a2 z⁻²)``,
        poles ``e^(−ζω Ts ± jω√(1−ζ²) Ts)``, ``g = 1 + a1 + a2``; for ζ ≥ 1 a double real
        pole at ``e^(−ζω Ts)`` (the form the diagnosis's candidate grid fits).
    """
    w = 2 * math.pi * f_hz / fs_hz
    r = math.exp(-zeta * w)
    a1 = -2 * r * math.cos(w * math.sqrt(max(1 - zeta * zeta, 1e-12)))
    a2 = r * r
    g = 1 + a1 + a2
    return np.array([0.0, g, 0.0]), np.array([1.0, a1, a2])


def creep_weights(p) -> tuple[float, float, float]:
    """The three creep weights of a parameter set (``creep_per_decade`` = all three equal)."""
    w = tuple(float(p[k]) for k in CREEP_KEYS)
    if any(w):
        return w
    g = float(p["effects.creep_per_decade"])
    return (g, g, g)


def effects_on(p) -> bool:
    """True if a parameter set switches on any of the five effects of this module."""
    return (any(creep_weights(p)) or p["effects.drift_nm_per_s"] != 0 or p["effects.drift_nm_per_s2"] != 0
            or p["effects.cyclic_error_nm"] > 0 or p["effects.resonance_hz"] > 0 or p["effects.leak_tau_s"] > 0)


def pack_effects(p, ts: float, c_p2_uF: float, c_e_uF: float, P: np.ndarray) -> None:
    """Write the kernel coefficients of the effects of ``p`` (a TwinParams) into the stage vector P."""
    P[P_FX] = 1.0 if effects_on(p) else 0.0
    w = creep_weights(p)
    for j, (wj, tau) in enumerate(zip(w, CREEP_TAUS_S)):
        P[P_CREEP_W0 + j] = wj
        P[P_CREEP_A0 + j] = -math.expm1(-ts / tau) if wj != 0 else 0.0
    P[P_DRIFT1] = p["effects.drift_nm_per_s"] * 1e-3 * ts
    P[P_DRIFT2] = p["effects.drift_nm_per_s2"] * 1e-3 * ts * ts
    if p["effects.cyclic_error_nm"] > 0:
        P[P_CYC_AMP] = p["effects.cyclic_error_nm"] * 1e-3
        P[P_CYC_K] = 2.0 * math.pi / p["effects.cyclic_period_um"]
        P[P_CYC_PHI] = p["effects.cyclic_phase_rad"]
    if p["effects.resonance_hz"] > 0:
        b, a = mode_biquad(p["effects.resonance_hz"], p["effects.resonance_zeta"], 1.0 / ts)
        P[P_MODE_G], P[P_MODE_A1], P[P_MODE_A2] = b[1], a[1], a[2]
        P[P_MODE_GA], P[P_MODE_GB] = p["effects.resonance_gain"], p["effects.resonance_gain_delayed"]
    tau = p["effects.leak_tau_s"]
    P[P_LEAK_K] = (c_e_uF + c_p2_uF) * -math.expm1(-ts / tau) if tau > 0 else 0.0


# ------------------------------------------------------------------------------ numba helpers
@nb.njit(cache=True, inline="always")
def _creep_axis(p, fs, base, y):
    """Advance the three lag states of one path and return Σ w_j (lag_j − y) [µm]."""
    c = 0.0
    for j in range(3):
        s = fs[base + j]
        s = s + p[P_CREEP_A0 + j] * (y - s)
        fs[base + j] = s
        c += p[P_CREEP_W0 + j] * (s - y)
    return c


@nb.njit(cache=True, inline="always")
def effects_read(p, fs, y0, y1):
    """Read-side effects of one tick for the mechanics' positions y0, y1 [µm].

    Advances the creep lags and the drift clock in ``fs``.

    :returns: (y0_true, y1_true, y0_seen, y1_seen) [µm]: the stage's position and what the
        laser sees before its noise and quantum.
    """
    t = fs[FS_TICK]
    fs[FS_TICK] = t + 1.0
    d = p[P_DRIFT1] * t + p[P_DRIFT2] * (t * t)
    c0 = _creep_axis(p, fs, FS_CREEP, y0)
    c1 = _creep_axis(p, fs, FS_CREEP + 3, y1)
    ga, gb = p[P_MODE_GA], p[P_MODE_GB]
    m0 = ga * fs[FS_MODE + 2] + gb * fs[FS_MODE + 3]
    m1 = ga * fs[FS_MODE + 6] + gb * fs[FS_MODE + 7]
    yt0 = y0 + c0 + d + m0
    yt1 = y1 + c1 + d + m1
    amp, kk, phi = p[P_CYC_AMP], p[P_CYC_K], p[P_CYC_PHI]
    ys0, ys1 = yt0, yt1
    if amp != 0.0:
        ys0 = yt0 + amp * math.cos(kk * yt0 + phi)
        ys1 = yt1 + amp * math.cos(kk * yt1 + phi)
    return yt0, yt1, ys0, ys1


@nb.njit(cache=True, inline="always")
def _mode_axis(p, fs, base, x):
    z1, z2 = fs[base], fs[base + 1]
    yk = z1  # b0 = 0
    fs[base] = p[P_MODE_G] * x - p[P_MODE_A1] * yk + z2
    fs[base + 1] = -p[P_MODE_A2] * yk
    fs[base + 3] = fs[base + 2]
    fs[base + 2] = yk - x


@nb.njit(cache=True, inline="always")
def mode_write(p, fs, up0, up1):
    """Feed this tick's DAQ-referred u_p (ũ_p = u_p / 10) [V] to the extra mode of each path."""
    _mode_axis(p, fs, FS_MODE, up0)
    _mode_axis(p, fs, FS_MODE + 4, up1)


@nb.njit(cache=True, inline="always")
def leak_write(p, fs, v_e0, v_e1):
    """Charge carried away by the leak during this tick [µC], for this tick's V_e [V]."""
    k = p[P_LEAK_K]
    fs[FS_LEAK] += k * v_e0
    fs[FS_LEAK + 1] += k * v_e1
