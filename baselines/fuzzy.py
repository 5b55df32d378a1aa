"""Adaptive fuzzy synchronisation (Shih et al., ref. [19] of the thesis; ch. 1.2, 7.5.1) on the twin.

The thesis names Shih et al.'s adaptive fuzzy synchronous control (ch. 7.5.1) and rejects it in
words ("fuzzy control rules are roughly control adjust", "performs bad in higher frequencies"),
with no equations, no rule base and no numbers; its reference list is not in the lab's copy.
This module therefore puts a *documented standard form* in the place of the thesis's sync PI
D(z): the self-tuning fuzzy PI controller of Mudi & Pal (IEEE Trans. Fuzzy Syst. 7(1), 1999,
"A robust self-tuning scheme for PI- and PD-type fuzzy controllers"), with singleton consequents
and weighted-average defuzzification (a zero-order Sugeno form, as in Mizumoto 1995, "Realization
of PID controls by fuzzy control methods", Fuzzy Sets Syst. 70), so that its surface is exactly
linear in a central region (a checkable closed form). Everything else is the thesis's loop
(ch. 6): the outer PI C(z) on r − F(z)·y0 (the master command m_i to both axes) and each axis's
Preisach-difference linearization; only the sync unit on stage 2 differs.

Sync error and its change (the thesis's Δy, eq. 6.8), normalised and clipped::

    ε_k = y0 − y1,   Δε_k = ε_k − ε_{k−1},   e = sat(G_e ε_k),   d = sat(G_Δe Δε_k),   sat = clip to [−1, 1]   (F1)

Seven triangular sets NB NM NS ZE PS PM PB per input, centres c_i = (i − 3)/3, i = 0…6, each
μ_i(x) = max(0, 1 − 3|x − c_i|) (uniform, 50 % overlap, Σ_i μ_i = 1 on [−1, 1]). Rule (i, j):
"if e is A_i and d is A_j then Δu_N is U_ij", with the anti-diagonal (MacVicar-Whelan 1976) table
of singletons U_ij = sat((i + j − 6)/3), and α*'s table A_ij of Mudi & Pal (below). Product
t-norm, weighted-average (centre-of-sets) defuzzification::

    w_ij = μ_i(e) μ_j(d),   Δu_N = Σ w_ij U_ij / Σ w_ij,   α* = Σ w_ij A_ij / Σ w_ij               (F2)

Self-tuning (Mudi & Pal's gain-updating factor α, on-line from the second rule base), through a
first-order adaptation of rate γ (γ = 1: Mudi & Pal's instantaneous α; γ = 0: α frozen at its
initial value α_0 = 1, a fixed fuzzy PI)::

    α_k = α_{k−1} + γ (α*_k − α_{k−1}),    α_0 = 1                                                  (F3)

Incremental (PI-type) output, accumulated, on stage 2 as the thesis's D (Fig. 6-9)::

    Δu_k = α_k G_u Δu_N,    u_s,k = u_s,k−1 + Δu_k,    c0 = m0,   c1 = m1 + u_s,k                    (F4)

Linear core: for |e + d| ≤ 1/3 (and |e|, |d| ≤ 1) the four active rules' singletons are
unclipped and (F2) gives Δu_N = e + d exactly (the triangles interpolate linearly), so with α
frozen at 1, u_s,k = G_u G_Δe ε_k + Σ_{j≤k} G_u G_e ε_j: the thesis's D(z) with
Dp = G_u G_Δe, Di = G_u G_e (tested against the kernel). Defaults G_e = 1/0.03 µm⁻¹ (e = 1 at a
30 nm sync error, about twice the 30 Hz sync amplitude without a sync unit), G_Δe = 10.5 G_e and
G_u = 0.0006 V, so that the linear core *at α = 1* is the thesis's (Dp, Di) = (0.21, 0.02); α ≤ 1
then only lowers it where the second rule base says so.

Mudi & Pal's α table (rows e = NB…PB, columns d = NB…PB; singletons ZE 0, VS 1/6, S 2/6,
SB 3/6, MB 4/6, B 5/6, VB 1), centrally symmetric (A_{6−i, 6−j} = A_ij), so α* is even in
(e, d) and Δu odd: large α while the error grows (e, d of one sign), small near the set point and
when the error is already returning (overshoot suppression). It is transcribed from the paper's
rule base as the lab's author recalls it; the lab holds no copy of the paper to re-check it
against (docs/BASELINES.md says so).

The loop: the kernel (``piezo_env/loop/kernel.py``) has no hook for another sync unit, so
the law runs in the compiled whole-episode loop it shares with the other compared laws
(``baselines.compared_loop.run_fuzzy``, the kernel's plant calls); its thesis
law runs ``controller_core`` in it (reproduces ``Simulator.run`` bit for bit, tested), its fuzzy law
:func:`fuzzy_core` (equals the plain-Python :func:`fuzzy_step_py` to 1e-12, tested).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as nb
import numpy as np

from piezo_env.control.compensator import compensator_output, compensator_step
from piezo_env.control.controller import CS_PREV0, CS_PREV1
from piezo_env.control.gains import GainError, check_gain_fields
from piezo_env.control.tracking import feedback_filter
from piezo_env.hysteresis.preisach import preisach_step

__all__ = ["FuzzyGains", "fuzzy_sync", "fuzzy_sync_py", "fuzzy_core", "fuzzy_step_py", "RULES_DU",
           "RULES_ALPHA", "FUZZY_STATE"]

NSETS = 7
_H = 3.0  # (NSETS − 1)/2: 1/spacing of the centres
#: MacVicar-Whelan table of Δu_N (singletons): sat((i + j − 6)/3), rows e, columns Δe
RULES_DU = np.array([[max(-3, min(3, i + j - 6)) / 3.0 for j in range(NSETS)] for i in range(NSETS)])
_ZE, _VS, _S, _SB, _MB, _B, _VB = (v / 6.0 for v in range(7))
#: Mudi & Pal's gain-updating factor α (singletons), rows e NB…PB, columns Δe NB…PB
RULES_ALPHA = np.array([
    [_VB, _VB, _VB, _B, _SB, _S, _ZE],
    [_VB, _VB, _B, _B, _MB, _S, _VS],
    [_VB, _MB, _B, _VB, _VS, _S, _VS],
    [_S, _SB, _MB, _ZE, _MB, _SB, _S],
    [_VS, _S, _VS, _VB, _B, _MB, _VB],
    [_VS, _S, _MB, _B, _B, _VB, _VB],
    [_ZE, _S, _SB, _B, _VB, _VB, _VB],
])

# gain vector layout
FG_KP, FG_KI, FG_BETA_F, FG_KA0, FG_KA1, FG_BETA_F1, FG_GE, FG_GDE, FG_GU, FG_GAMMA, FG_COMP_ON = range(11)
NFG = 11
#: controller state: the thesis's (integ, yf), the fuzzy sync (u_s, ε_{k−1}, α), the linearization
FUZZY_STATE = ("integ", "yf", "u_s", "eps_prev", "alpha", "f1_0", "f1_1", "prev0", "prev1")
NFS = len(FUZZY_STATE)
ALPHA0 = 1.0
#: the defaults: e = 1 at 30 nm, G_Δe/G_e = Dp/Di, G_u so that the linear core at α = 1 is D = (0.21, 0.02)
G_E = 1.0 / 0.03
G_DE = 10.5 * G_E
G_U = 0.02 / G_E


@dataclass
class FuzzyGains:
    """Gains of the adaptive fuzzy sync baseline (equations (F1)-(F4) in the module docstring).

    :param kp, ki, beta_f: the thesis's outer PI C(z) and F(z) [V/µm, V/µm per tick, 1].
    :param k_a0, k_a1, beta_f1: each axis's linearization (Table 7-1).
    :param g_e, g_de: input scaling of ε and Δε [1/µm] (F1).
    :param g_u: output scaling [V] (F4); the linear core at α = 1 is Dp = g_u·g_de, Di = g_u·g_e.
    :param gamma: adaptation rate of α, 0 ≤ γ ≤ 1 (F3; 1 = Mudi & Pal, 0 = frozen at α_0 = 1).
    :param compensation: the hysteresis linearization on.
    """

    kp: float = 0.9
    ki: float = 0.215
    beta_f: float = 0.8
    k_a0: float = 13.6
    k_a1: float = 13.5
    beta_f1: float = 0.963
    g_e: float = G_E
    g_de: float = G_DE
    g_u: float = G_U
    gamma: float = 1.0
    compensation: bool = True

    def __post_init__(self) -> None:
        check_gain_fields(self, flags=("compensation",), poles=("beta_f", "beta_f1"))
        if not 0.0 <= self.gamma <= 1.0:
            raise GainError(f"gamma = {self.gamma}: the adaptation rate must satisfy 0 <= γ <= 1 (F3)")
        for name in ("g_e", "g_de", "g_u"):
            if getattr(self, name) < 0.0:
                raise GainError(f"{name} = {getattr(self, name)}: a scaling gain is >= 0")

    def vector(self) -> np.ndarray:
        g = np.zeros(NFG)
        g[FG_KP], g[FG_KI], g[FG_BETA_F] = self.kp, self.ki, self.beta_f
        g[FG_KA0], g[FG_KA1], g[FG_BETA_F1] = self.k_a0, self.k_a1, self.beta_f1
        g[FG_GE], g[FG_GDE], g[FG_GU], g[FG_GAMMA] = self.g_e, self.g_de, self.g_u, self.gamma
        g[FG_COMP_ON] = 1.0 if self.compensation else 0.0
        return g

    def as_dict(self) -> dict:
        return {"structure": "shih_fuzzy", **asdict(self)}


@nb.njit(cache=True, inline="always")
def _sat(x):
    return min(1.0, max(-1.0, x))


@nb.njit(cache=True, inline="always")
def _cell(x):
    """The two active sets of x ∈ [−1, 1]: (lower index i, μ_i, μ_{i+1})."""
    s = _H * (x + 1.0)
    i = min(int(math.floor(s)), NSETS - 2)
    w = s - i
    return i, 1.0 - w, w


@nb.njit(cache=True, inline="always")
def fuzzy_sync(eps, eps_prev, alpha, g_e, g_de, g_u, gamma):
    """(F1)-(F4) for one tick: returns (Δu [V], new α, Δu_N, α*)."""
    e = _sat(g_e * eps)
    d = _sat(g_de * (eps - eps_prev))
    i, mi0, mi1 = _cell(e)
    j, mj0, mj1 = _cell(d)
    num = 0.0
    den = 0.0
    numa = 0.0
    for a in range(2):
        mi = mi0 if a == 0 else mi1
        for b in range(2):
            w = mi * (mj0 if b == 0 else mj1)
            num += w * RULES_DU[i + a, j + b]
            numa += w * RULES_ALPHA[i + a, j + b]
            den += w
    du_n = num / den
    a_star = numa / den
    alpha = alpha + gamma * (a_star - alpha)
    return alpha * g_u * du_n, alpha, du_n, a_star


def fuzzy_sync_py(eps, eps_prev, alpha, g_e, g_de, g_u, gamma):
    """Plain-Python (F1)-(F4) over all 49 rules, the reference of :func:`fuzzy_sync`."""

    def mu(x):
        return [max(0.0, 1.0 - 3.0 * abs(x - (k - 3) / 3.0)) for k in range(NSETS)]

    e = min(1.0, max(-1.0, g_e * eps))
    d = min(1.0, max(-1.0, g_de * (eps - eps_prev)))
    me, md = mu(e), mu(d)
    w = [[me[i] * md[j] for j in range(NSETS)] for i in range(NSETS)]
    den = sum(map(sum, w))
    du_n = sum(w[i][j] * float(RULES_DU[i, j]) for i in range(NSETS) for j in range(NSETS)) / den
    a_star = sum(w[i][j] * float(RULES_ALPHA[i, j]) for i in range(NSETS) for j in range(NSETS)) / den
    alpha = alpha + gamma * (a_star - alpha)
    return alpha * g_u * du_n, alpha, du_n, a_star


@nb.njit(cache=True, inline="always")
def fuzzy_core(y0, y1, r, u_ff0, u_ff1, g, st, cstk, cpre, cmeta, kind, coeffs, table, u_lo, u_hi, h):
    """One tick: the thesis's outer PI and F(z) (ch. 6.3), the fuzzy sync unit (F1)-(F4) on
    stage 2, each axis's linearization. Returns ((u0, u1, m0, u_cmp0, u_cmp1), new state)."""
    integ, yf, u_s, eps_prev, alpha, f1_0, f1_1, prev0, prev1 = st
    yf = feedback_filter(yf, y0, g[FG_BETA_F])
    e = r - yf
    integ = integ + g[FG_KI] * e
    m0 = g[FG_KP] * e + integ + u_ff0
    m1 = g[FG_KP] * e + integ + u_ff1
    eps = y0 - y1
    du, alpha, _dn, _as = fuzzy_sync(eps, eps_prev, alpha, g[FG_GE], g[FG_GDE], g[FG_GU], g[FG_GAMMA])
    u_s = u_s + du
    c0 = m0
    c1 = m1 + u_s
    p0 = preisach_step(cstk[0], cpre[0], cmeta[0], c0, kind, coeffs[0], table, u_lo, u_hi, h)
    p1 = preisach_step(cstk[1], cpre[1], cmeta[1], c1, kind, coeffs[1], table, u_lo, u_hi, h)
    on = g[FG_COMP_ON]
    u_cmp0 = compensator_output(p0, prev0, f1_0, g[FG_KA0], g[FG_BETA_F1], on)
    u_cmp1 = compensator_output(p1, prev1, f1_1, g[FG_KA1], g[FG_BETA_F1], on)
    f1_0 = compensator_step(p0, prev0, f1_0, g[FG_KA0], g[FG_BETA_F1])
    f1_1 = compensator_step(p1, prev1, f1_1, g[FG_KA1], g[FG_BETA_F1])
    return (c0 + u_cmp0, c1 + u_cmp1, m0, u_cmp0, u_cmp1), (integ, yf, u_s, eps, alpha, f1_0, f1_1, p0, p1)


def fuzzy_step_py(y0, y1, r, u_ff0, u_ff1, gains: FuzzyGains, state: dict, models) -> tuple:
    """Plain-Python tick of :func:`fuzzy_core` (state: dict of :data:`FUZZY_STATE`, in place;
    models: the two controller Preisach models as callables). Returns (u0, u1, m0, u_cmp0, u_cmp1)."""
    s = state
    b = gains.beta_f
    s["yf"] = b * s["yf"] + (1.0 - b) * y0
    e = r - s["yf"]
    s["integ"] += gains.ki * e
    m0 = gains.kp * e + s["integ"] + u_ff0
    m1 = gains.kp * e + s["integ"] + u_ff1
    eps = y0 - y1
    du, s["alpha"], _, _ = fuzzy_sync_py(eps, s["eps_prev"], s["alpha"], gains.g_e, gains.g_de, gains.g_u, gains.gamma)
    s["eps_prev"] = eps
    s["u_s"] += du
    c = (m0, m1 + s["u_s"])
    on = 1.0 if gains.compensation else 0.0
    out = []
    for i, ka in ((0, gains.k_a0), (1, gains.k_a1)):
        p = models[i](c[i])
        f1 = gains.beta_f1 * s[f"f1_{i}"] + (1.0 - gains.beta_f1) * ka * (p - s[f"prev{i}"])
        s[f"f1_{i}"], s[f"prev{i}"] = f1, p
        out.append(on * f1)
    return c[0] + out[0], c[1] + out[1], m0, out[0], out[1]


def initial_state(cs) -> np.ndarray:
    """The fuzzy controller's rest state: zeros, α = α_0, the models' rest outputs (controller_reset)."""
    ks = np.zeros(NFS)
    ks[4] = ALPHA0
    ks[7], ks[8] = cs[CS_PREV0], cs[CS_PREV1]
    return ks




def published_gains(reference: str) -> FuzzyGains:
    """The default point at one of the thesis's references: its outer PI, its Table 7-1 row, the
    fuzzy defaults (linear core at α = 1 = the thesis's D)."""
    from .thesis import BETA_F, OUTER_PI, table_row

    beta1, ka0, ka1 = table_row(reference)
    return FuzzyGains(OUTER_PI[0], OUTER_PI[1], BETA_F, ka0, ka1, beta1)
