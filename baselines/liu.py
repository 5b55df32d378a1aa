"""Liu et al.'s hybrid hysteresis compensation, a measurement-based hysteresis observer blended
with a Preisach model estimator (ref. [35] of the thesis; ch. 4.1, 7.6.4, Figs. 7-25…7-30).

The thesis gives one sentence: "using measurement-based hysteresis observer, with voltage feedback,
the hysteresis phenomenon can be reduced and eliminated by the tracking controller" (ch. 7.6.4), the
section's title ("Hybrid Hysteresis Compensation of Hysteresis Observer and Preisach Model
Estimator"), and that the method has "no synchronization control" (one tracking loop). Ch. 4 takes
the stage's structure from [35] (Fig. 4-1) and states the observer's equations (4.6-4.11) for the
same capacitor-connected circuit. No block diagram, gains or filter of the hybrid are printed, so
a textbook form is derived here:

Observer (eqs. 4.1, 4.8, 4.9 with the two stacks of eqs. 4.10-4.11, c_p2 = 2c_p, T_em2 = 2T_em,
Δ_p = y/2), per actuator i, from the V_e reading at clock k (the charge after the write k−1), the
laser reading y_i of clock k−1 (the elongation the circuit saw at that write) and the amplifier
output v̂_i of write k−1::

    û_p = (c_e V_e − T_em2·y_i/2)/c_p2,     û_h = v̂_i − û_p − V_e                      (L1)

"Voltage feedback": the DAQ of Fig. 2-15 reads V_e, not the amplifier's output, so v̂_i is the
amplifier's nominal model driven by the written command: gain G = 10 and the first-order lag of its
small-signal bandwidth with the stage's load (ch. 2.3, Fig. 2-13; ``plant.amplifier``)::

    v̂_i,k = v̂_i,k−1 + a·(G·u_i,k − v̂_i,k−1),    a = 1 − exp(−2π f_amp Ts)                  (L2)

With v̂ = v_amp, (L1) is the circuit's identity u_h = v_amp − u_p − V_e: exact, whatever the
hysteresis (tested). The loss u_h has a reversible part, a linear gain κ_i v_amp (the diagonal
relays of the Preisach plane, q00 of eq. 3.6), and the hysteresis proper; as in the thesis's own
compensator (ch. 6.1.2: only "the variation of the integrating area" is compensated, the linear part
stays in the plant gain ψ, docs/MODEL.md), the observed hysteresis is, DAQ-referred::

    ĥ_obs,i = (û_h − κ_i·v̂_i)/G                                                          (L3)

Preisach estimator and blend: the Preisach model Prsh_i (the controller's identified hysteretic
model, the same one the thesis's linearization uses) predicts the hysteresis at this tick's applied
input, estimated by the command with the last compensation held, ũ_i,k = c_i,k + u_cmp,i,k−1. It
has no delay but a model error; the observer has no model error but a one-tick delay and the V_e
noise. The hybrid estimate is the model's prediction corrected by the low-passed mismatch between
the observer and the model at the last tick (a complementary filter of pole λ: the observer below
f_b, the model's increments above)::

    d̂_i,k = λ·d̂_i,k−1 + (1 − λ)·(ĥ_obs,i,k − Prsh_i(ũ_i,k−1)),     ĥ_i,k = Prsh_i(ũ_i,k) + d̂_i,k   (L4)

λ = exp(−2π f_b Ts); d̂ starts at −Prsh_i(rest), so ĥ = 0 at rest; λ = 1 is the Preisach model
estimator alone (an inverse-model feed-forward), λ = 0 the observer advanced by the model's
increment Prsh(ũ_k) − Prsh(ũ_k−1).

Compensation: with u = c + u_cmp and the plant's loss κ·G·u + G·h(u), the input to the transducer
is (1 − κ)·G·u − G·h = (1 − κ)·G·c when u_cmp = h/(1 − κ); so the estimate is compensated as::

    u_cmp,i = k_h·ĥ_i/(1 − κ_i),     u_i = c_i + u_cmp,i                                  (L5)

(k_h = 1: the hysteresis "eliminated", u_p linear in c with the slope (1 − κ) of the thesis's ψ).
This is a feedback u_cmp → h(u) → ĥ_obs → u_cmp of loop gain k_h·h′(u)/(1 − κ) < 1 wherever the
total loss's slope κ + h′ < 1 (u_p increases with v_amp): a contraction.

Tracking controller: the thesis's outer PI C(z) on r − F(z)·y0 (eqs. 6.9-6.12), its output the
same command to both actuators, no sync unit (ch. 7.6.4)::

    c_0 = c_1 = C(z)·(r − F(z)·y0) + u_ff                                                (L6)

The loop: :func:`liu_core` runs in the compared baselines' compiled loop
(``baselines.compared_loop``, law ``LAW_LIU``), which hands it the quantised V_e readings of
that clock; its state folds the observer's known terms of the last tick into one number per axis
(``LIU_STATE``); :func:`liu_step_py` states (L1)-(L6) as written and is the test's reference.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as nb
import numpy as np

from piezo_env import layout as L
from piezo_env.control.controller import CS_PREV0, CS_PREV1
from piezo_env.control.gains import GainError, check_gain_fields
from piezo_env.control.tracking import feedback_filter
from piezo_env.hysteresis.preisach import preisach_step

__all__ = ["LiuGains", "liu_core", "liu_step_py", "initial_state", "initial_state_py",
           "published_gains", "LIU_STATE", "NHG", "NHS"]

TS = 1.0 / 5000.0
# gain vector layout
(HG_KP, HG_KI, HG_BETA_F, HG_KAPPA0, HG_KAPPA1, HG_LAM, HG_KH, HG_AMP_GAIN, HG_AMP_A, HG_RE, HG_RY,
 HG_ON) = range(12)
NHG = 12
#: compiled state: the outer PI (integ, yf), per axis the amplifier model v̂, the folded observer
#: term s = λ d̂ − (1 − λ)(Prsh(ũ) − r_y·y/G) of the last tick, the last compensation; one spare
LIU_STATE = ("integ", "yf", "v_hat0", "v_hat1", "s0", "s1", "u_cmp0", "u_cmp1", "spare")
NHS = len(LIU_STATE)
#: the plain-Python state (:func:`liu_step_py`): (L1)-(L6) as written
LIU_STATE_PY = ("integ", "yf", "v_hat0", "v_hat1", "y_prev0", "y_prev1", "d_hat0", "d_hat1", "p_prev0", "p_prev1",
                "u_cmp0", "u_cmp1")
#: default blend corner f_b [Hz] (docs/BASELINES.md)
F_BLEND_HZ = 100.0


@dataclass
class LiuGains:
    """Gains and observer constants of Liu et al.'s hybrid compensation ((L1)-(L6), module docstring).

    :param kp, ki, beta_f: the outer PI C(z) and F(z) (L6); default the thesis's (0.9, 0.215, 0.8).
    :param kappa0, kappa1: the reversible loss slope κ_i of each actuator (L3, L5) [1].
    :param f_blend_hz: corner f_b of the observer/model blend (L4) [Hz]; λ = exp(−2π f_b Ts).
    :param k_h: compensation gain (L5) [1]; 1 = the estimate compensated in full.
    :param amp_gain, amp_hz: the observer's amplifier model (L2) [V/V, Hz].
    :param c_e_uF, c_p_uF, t_em, n_parallel: the circuit constants of (L1) (eqs. 4.6-4.11) [µF, µF
        per stack, µC/µm per stack, stacks per actuator].
    :param compensation: the hybrid compensation on (off: the outer PI alone, the master command).
    """

    kp: float = 0.9
    ki: float = 0.215
    beta_f: float = 0.8
    kappa0: float = 0.655
    kappa1: float = 0.6681
    f_blend_hz: float = F_BLEND_HZ
    k_h: float = 1.0
    amp_gain: float = 10.0
    amp_hz: float = 922.0
    c_e_uF: float = 84.0
    c_p_uF: float = 1.8
    t_em: float = 4.95
    n_parallel: int = 2
    compensation: bool = True

    def __post_init__(self) -> None:
        check_gain_fields(self, flags=("compensation",), poles=("beta_f",))
        for name in ("kappa0", "kappa1"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise GainError(f"{name} = {getattr(self, name)}: the reversible loss slope must satisfy 0 <= κ < 1 "
                                "(the transducer keeps 1 − κ of the voltage, eq. L5)")
        if not 0.0 <= self.f_blend_hz < 2500.0:
            raise GainError(f"f_blend_hz = {self.f_blend_hz}: the blend corner must be in [0, 2500) Hz (0 = the "
                            "Preisach estimator alone)")
        if not 0.0 <= self.k_h <= 2.0:
            raise GainError(f"k_h = {self.k_h}: the compensation gain must be in [0, 2] (eq. L5)")
        for name in ("amp_gain", "amp_hz", "c_e_uF", "c_p_uF", "t_em"):
            if not getattr(self, name) > 0.0:
                raise GainError(f"{name} = {getattr(self, name)}: must be positive")
        if int(self.n_parallel) != self.n_parallel or self.n_parallel < 1:
            raise GainError(f"n_parallel = {self.n_parallel!r}: a positive integer (stacks per actuator, eq. 4.10)")

    @property
    def lam(self) -> float:
        return math.exp(-2.0 * math.pi * self.f_blend_hz * TS)

    @property
    def amp_a(self) -> float:
        return 1.0 - math.exp(-2.0 * math.pi * self.amp_hz * TS)

    def vector(self) -> np.ndarray:
        c_p2, t_em2 = self.n_parallel * self.c_p_uF, self.n_parallel * self.t_em
        g = np.zeros(NHG)
        g[HG_KP], g[HG_KI], g[HG_BETA_F] = self.kp, self.ki, self.beta_f
        g[HG_KAPPA0], g[HG_KAPPA1], g[HG_LAM], g[HG_KH] = self.kappa0, self.kappa1, self.lam, self.k_h
        g[HG_AMP_GAIN], g[HG_AMP_A] = self.amp_gain, self.amp_a
        g[HG_RE], g[HG_RY] = self.c_e_uF / c_p2, t_em2 * 0.5 / c_p2
        g[HG_ON] = 1.0 if self.compensation else 0.0
        return g

    def as_dict(self) -> dict:
        return {"structure": "liu_observer", **asdict(self)}

    def linear_model_gains(self):
        """The thesis gains whose linear loop ``piezo_env.stability`` certifies for this method: the
        outer PI and F(z), linearization and sync off (with an exact estimate, (L5) cancels the
        hysteresis and the loop is that linear model; ``spaces.ROBUST_STABILITY``)."""
        from piezo_env.control.gains import Gains

        return Gains(kp=self.kp, ki=self.ki, beta_f=self.beta_f, compensation=False, sync_mode="off")


@nb.njit(cache=True, inline="always")
def _axis(m, v_hat, s, u_cmp, ve, y, kappa, lam, kh, on, amp_gain, amp_a, re, ry, stk, pre, meta, kind, coeffs, table,
          u_lo, u_hi, h):
    """(L1)-(L5) for one actuator: returns (u, u_cmp, v̂, s) of this tick."""
    # (L1), (L3) with the last tick's terms folded into s: d̂_k = s + (1 − λ)((1 − κ)v̂ − (1 + r_e)V_e)/G
    d = s + (1.0 - lam) * ((1.0 - kappa) * v_hat - (1.0 + re) * ve) * L.INV_REF_GAIN
    p = preisach_step(stk, pre, meta, m + u_cmp, kind, coeffs, table, u_lo, u_hi, h)   # Prsh(ũ_k), (L4)
    u_cmp = on * kh * (p + d) / (1.0 - kappa)                                          # (L5)
    u = m + u_cmp
    v_hat = v_hat + amp_a * (amp_gain * u - v_hat)                                     # (L2)
    s = lam * d - (1.0 - lam) * (p - ry * y * L.INV_REF_GAIN)
    return u, u_cmp, v_hat, s


@nb.njit(cache=True, inline="always")
def liu_core(y0, y1, r, u_ff0, u_ff1, g, st, cstk, cpre, cmeta, kind, coeffs, table, u_lo, u_hi, h, ve0, ve1):
    """One tick of (L1)-(L6), on scalars: the signature of ``koren_core`` plus this clock's V_e
    readings ``ve0, ve1`` [V]. Returns ((u0, u1, m0, u_cmp0, u_cmp1), new state (:data:`LIU_STATE`))."""
    integ, yf, v0, v1, s0, s1, uc0, uc1, spare = st
    yf = feedback_filter(yf, y0, g[HG_BETA_F])
    e = r - yf
    integ = integ + g[HG_KI] * e
    m0 = g[HG_KP] * e + integ + u_ff0
    m1 = g[HG_KP] * e + integ + u_ff1
    lam, kh, on = g[HG_LAM], g[HG_KH], g[HG_ON]
    ag, aa, re, ry = g[HG_AMP_GAIN], g[HG_AMP_A], g[HG_RE], g[HG_RY]
    u0, uc0, v0, s0 = _axis(m0, v0, s0, uc0, ve0, y0, g[HG_KAPPA0], lam, kh, on, ag, aa, re, ry, cstk[0], cpre[0],
                            cmeta[0], kind, coeffs[0], table, u_lo, u_hi, h)
    u1, uc1, v1, s1 = _axis(m1, v1, s1, uc1, ve1, y1, g[HG_KAPPA1], lam, kh, on, ag, aa, re, ry, cstk[1], cpre[1],
                            cmeta[1], kind, coeffs[1], table, u_lo, u_hi, h)
    return (u0, u1, m0, uc0, uc1), (integ, yf, v0, v1, s0, s1, uc0, uc1, spare)


def liu_step_py(y0, y1, r, u_ff0, u_ff1, gains: LiuGains, state: dict, models, ve0, ve1) -> tuple:
    """Plain-Python (L1)-(L6) as written, the reference of :func:`liu_core`.

    :param state: dict of :data:`LIU_STATE_PY` (:func:`initial_state_py`), updated in place.
    :param models: the two controller Preisach models, callables input [V] → output.
    :param ve0, ve1: this clock's V_e readings [V].
    :returns: (u0, u1, m0, u_cmp0, u_cmp1).
    """
    s = state
    b = gains.beta_f
    s["yf"] = b * s["yf"] + (1.0 - b) * y0
    e = r - s["yf"]
    s["integ"] += gains.ki * e
    m = (gains.kp * e + s["integ"] + u_ff0, gains.kp * e + s["integ"] + u_ff1)
    c_p2, t_em2 = gains.n_parallel * gains.c_p_uF, gains.n_parallel * gains.t_em
    lam, G = gains.lam, gains.amp_gain
    out = []
    for i, (ve, y, kappa) in enumerate(((ve0, y0, gains.kappa0), (ve1, y1, gains.kappa1))):
        v_hat = s[f"v_hat{i}"]
        u_p = (gains.c_e_uF * ve - t_em2 * 0.5 * s[f"y_prev{i}"]) / c_p2                 # (L1)
        u_h = v_hat - u_p - ve
        h_obs = (u_h - kappa * v_hat) / L.REF_GAIN                                      # (L3)
        d = lam * s[f"d_hat{i}"] + (1.0 - lam) * (h_obs - s[f"p_prev{i}"])              # (L4)
        p = models[i](m[i] + s[f"u_cmp{i}"])
        u_cmp = (1.0 if gains.compensation else 0.0) * gains.k_h * (p + d) / (1.0 - kappa)   # (L5)
        u = m[i] + u_cmp
        s[f"v_hat{i}"] = v_hat + gains.amp_a * (G * u - v_hat)                          # (L2)
        s[f"y_prev{i}"], s[f"d_hat{i}"], s[f"p_prev{i}"], s[f"u_cmp{i}"] = y, d, p, u_cmp
        out.append((u, u_cmp))
    return out[0][0], out[1][0], m[0], out[0][1], out[1][1]


def initial_state(cs) -> np.ndarray:
    """The compiled rest state: zeros, s_i = −Prsh_i(rest) (so d̂ = −Prsh(rest), ĥ = 0 at rest)."""
    ks = np.zeros(NHS)
    ks[4], ks[5] = -cs[CS_PREV0], -cs[CS_PREV1]
    return ks


def initial_state_py(cs) -> dict:
    """The plain-Python rest state of :func:`liu_step_py`."""
    st = dict.fromkeys(LIU_STATE_PY, 0.0)
    st["p_prev0"], st["p_prev1"] = float(cs[CS_PREV0]), float(cs[CS_PREV1])
    st["d_hat0"], st["d_hat1"] = -float(cs[CS_PREV0]), -float(cs[CS_PREV1])
    return st


def nominal_constants(params=None) -> dict:
    """The observer's constants from the twin's nominal (data-sheet and identified) parameters: the
    circuit (ch. 2.3, 4.3: c_e, c_p, T_em, two stacks), the amplifier (gain, small-signal bandwidth at
    the stage's load, ``plant.amplifier``) and the reversible loss slope κ_i = q00 (× scale_1 for
    actuator 1) of the identified loss model (``hysteresis.coeffs``)."""
    from piezo_env.params import TwinParams
    from piezo_env.plant.amplifier import bandwidth_hz, load_capacitance_uF

    p = params or TwinParams()
    c_load = load_capacitance_uF(p["charge.c_p_uF"], p["charge.n_parallel"], p["charge.c_e_uF"])
    q00 = float(p["hysteresis.coeffs"][0])
    return dict(kappa0=q00, kappa1=q00 * float(p["hysteresis.scale_1"]), amp_gain=float(p["amplifier.gain"]),
                amp_hz=bandwidth_hz(p["amplifier.r_out_ohm"], c_load, p["amplifier.bw_max_hz"]),
                c_e_uF=float(p["charge.c_e_uF"]), c_p_uF=float(p["charge.c_p_uF"]), t_em=float(p["charge.t_em"]),
                n_parallel=int(p["charge.n_parallel"]))


_NOMINAL: dict = {}


def published_gains(reference: str) -> LiuGains:
    """The default point (the same at every reference: Liu's method has no per-frequency gain): the
    thesis's outer PI and F(z), the nominal observer constants, f_b = 100 Hz, k_h = 1."""
    from .published import REFS
    from .thesis import BETA_F, OUTER_PI

    if reference not in REFS:
        raise KeyError(f"unknown reference {reference!r}; known: {', '.join(REFS)}")
    if not _NOMINAL:
        _NOMINAL.update(nominal_constants())
    return LiuGains(OUTER_PI[0], OUTER_PI[1], BETA_F, **_NOMINAL)
