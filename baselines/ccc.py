"""Koren's cross-coupled controller on the twin (refs. [17], [18] of the thesis; ch. 1.2, 6.2.1, Fig. 6-8).

The thesis names three synchronisation structures after Lorenz and Koren (ch. 6.2.1, Figs. 6-6…6-8)
and builds its own from two of them: the master command (both axes get the outer PI's u_ctrl)
plus a PI on y0 − y1 added to stage 2, "designed with Master-slave approach's method" (ch. 6.2.2).
The third, Koren's cross-coupled controller, is a different structure: each axis keeps its own
tracking loop on its own sensor, and a "synchronized error compensator" (Fig. 6-8) acts on the
contour error and corrects both axes. The thesis gives no equations for it; the textbook form
(Koren 1980, "Cross-coupled biaxial computer control for manufacturing systems") is used:

Axis loops (the thesis's outer loop, eqs. 6.9-6.12, once per axis, each on its own laser)::

    e_i = r − F(z) y_i,      m_i = C(z) e_i + u_ff,i,      i = 0, 1                     (K1)

Contour error: the desired motion of the two actuators is the line y0 = y1 in the (y0, y1)
plane (both follow r), at θ = 45°; Koren's contour error of a line, ε = C_x E_x − C_y E_y with
C_x = sin θ, C_y = cos θ, on the raw position errors E_i = r − y_i, is the signed distance from
that line::

    ε = (E_0 − E_1)/√2 = (y1 − y0)/√2                                                  (K2)

Sync-error compensator, a PI as the thesis's D(z) (eq. 6.8), its output distributed back with
the same direction gains::

    W(z) = Wp + Wi/(1 − z⁻¹),    c0 = m0 + W(ε)/√2,    c1 = m1 − W(ε)/√2              (K3)

so the differential command c1 − c0 = m1 − m0 + W(z)·(y0 − y1): with W = D the same
differential authority as the thesis's D(z) on Δy. Then each axis's hysteresis linearization
(ch. 6.1.2) adds u_cmp,i = F1(K_Ai·Prsh_diff(c_i)) exactly as in the thesis loop, so that only
the synchronisation structure differs from the thesis's. The PI integrators accumulate Ki·e
(Wi·ε), as ``controller_core`` does.

The twin's kernel (``piezo_env/loop/kernel.py``) has one tracking loop (on y0); (K1) needs a
second one on y1. Rather than a new mode in the central kernel, Koren's law runs in the
compared baselines' compiled whole-episode loop (``baselines.compared_loop.run_koren``, shared
with the fuzzy sync, the DOB and Liu's observer), with the very plant calls of the kernel (``plant/tick.py``) and the
kernel's metric accumulators. Its thesis law runs ``controller_core`` in that loop: it
reproduces ``Simulator.run`` bit for bit (tested), which proves the loop; its Koren law runs
:func:`koren_core`, tested against the plain-Python :func:`koren_step_py`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as nb
import numpy as np

from piezo_env.control.compensator import compensator_output, compensator_step
from piezo_env.control.controller import CS_PREV0, CS_PREV1
from piezo_env.control.gains import check_gain_fields
from piezo_env.control.tracking import feedback_filter
from piezo_env.hysteresis.preisach import preisach_step

__all__ = ["KorenGains", "koren_core", "koren_step_py", "NKG", "KOREN_STATE"]

# Koren gain vector layout
KG_KP, KG_KI, KG_BETA_F, KG_KA0, KG_KA1, KG_BETA_F1, KG_WP, KG_WI, KG_COMP_ON = range(9)
NKG = 9
#: Koren controller state: (I0, yf0, I1, yf1, W integrator, f1_0, f1_1, prev0, prev1)
KOREN_STATE = ("integ0", "yf0", "integ1", "yf1", "w_integ", "f1_0", "f1_1", "prev0", "prev1")
NKS = len(KOREN_STATE)
INV_SQRT2 = 1.0 / math.sqrt(2.0)


@dataclass
class KorenGains:
    """Gains of Koren's cross-coupled controller on the twin (equations in the module docstring).

    :param kp, ki, beta_f: each axis's tracking PI C(z) and feedback filter F(z) (K1) [V/µm, V/µm
        per tick, 1]; default the thesis's (0.9, 0.215, 0.8).
    :param k_a0, k_a1, beta_f1: each axis's linearization (Table 7-1).
    :param w_p, w_i: the sync-error compensator W(z) (K3) [V/µm, V/µm per tick]; default the
        thesis's D = (0.21, 0.02), which gives the same differential authority.
    :param compensation: the hysteresis linearization on.
    """

    kp: float = 0.9
    ki: float = 0.215
    beta_f: float = 0.8
    k_a0: float = 13.6
    k_a1: float = 13.5
    beta_f1: float = 0.963
    w_p: float = 0.21
    w_i: float = 0.02
    compensation: bool = True

    def __post_init__(self) -> None:
        check_gain_fields(self, flags=("compensation",), poles=("beta_f", "beta_f1"))

    def vector(self) -> np.ndarray:
        g = np.zeros(NKG)
        g[KG_KP], g[KG_KI], g[KG_BETA_F] = self.kp, self.ki, self.beta_f
        g[KG_KA0], g[KG_KA1], g[KG_BETA_F1] = self.k_a0, self.k_a1, self.beta_f1
        g[KG_WP], g[KG_WI] = self.w_p, self.w_i
        g[KG_COMP_ON] = 1.0 if self.compensation else 0.0
        return g

    def as_dict(self) -> dict:
        return {"structure": "koren_ccc", **asdict(self)}


@nb.njit(cache=True, inline="always")
def koren_core(y0, y1, r, u_ff0, u_ff1, g, st, cstk, cpre, cmeta, kind, coeffs, table, u_lo, u_hi, h):
    """One tick of (K1)-(K3) and the per-axis linearization, on scalars.

    :param g: Koren gain vector (``KG_*`` layout, a tuple or array).
    :param st: the state, in the order of :data:`KOREN_STATE`.
    :returns: ((u0, u1, m0, u_cmp0, u_cmp1), new state).
    """
    i0, yf0, i1, yf1, w, f1_0, f1_1, prev0, prev1 = st
    beta = g[KG_BETA_F]
    kp = g[KG_KP]
    ki = g[KG_KI]
    yf0 = feedback_filter(yf0, y0, beta)
    yf1 = feedback_filter(yf1, y1, beta)
    e0 = r - yf0
    e1 = r - yf1
    i0 = i0 + ki * e0
    i1 = i1 + ki * e1
    m0 = kp * e0 + i0 + u_ff0
    m1 = kp * e1 + i1 + u_ff1
    eps = (y1 - y0) * INV_SQRT2
    w = w + g[KG_WI] * eps
    wc = (g[KG_WP] * eps + w) * INV_SQRT2
    c0 = m0 + wc
    c1 = m1 - wc
    p0 = preisach_step(cstk[0], cpre[0], cmeta[0], c0, kind, coeffs[0], table, u_lo, u_hi, h)
    p1 = preisach_step(cstk[1], cpre[1], cmeta[1], c1, kind, coeffs[1], table, u_lo, u_hi, h)
    on = g[KG_COMP_ON]
    u_cmp0 = compensator_output(p0, prev0, f1_0, g[KG_KA0], g[KG_BETA_F1], on)
    u_cmp1 = compensator_output(p1, prev1, f1_1, g[KG_KA1], g[KG_BETA_F1], on)
    f1_0 = compensator_step(p0, prev0, f1_0, g[KG_KA0], g[KG_BETA_F1])
    f1_1 = compensator_step(p1, prev1, f1_1, g[KG_KA1], g[KG_BETA_F1])
    return (c0 + u_cmp0, c1 + u_cmp1, m0, u_cmp0, u_cmp1), (i0, yf0, i1, yf1, w, f1_0, f1_1, p0, p1)


def koren_step_py(y0, y1, r, u_ff0, u_ff1, gains: KorenGains, state: dict, models) -> tuple:
    """Plain-Python (K1)-(K3) and linearization, the reference of :func:`koren_core`.

    :param state: dict of :data:`KOREN_STATE`, updated in place.
    :param models: the two controller Preisach models, each a callable input [V] → output
        (e.g. ``piezo_env.loop.reference.TurningPointPreisach(...).step``).
    :returns: (u0, u1, m0, u_cmp0, u_cmp1).
    """
    s = state
    b = gains.beta_f
    s["yf0"] = b * s["yf0"] + (1.0 - b) * y0
    s["yf1"] = b * s["yf1"] + (1.0 - b) * y1
    e0, e1 = r - s["yf0"], r - s["yf1"]
    s["integ0"] += gains.ki * e0
    s["integ1"] += gains.ki * e1
    m0 = gains.kp * e0 + s["integ0"] + u_ff0
    m1 = gains.kp * e1 + s["integ1"] + u_ff1
    eps = (y1 - y0) / math.sqrt(2.0)
    s["w_integ"] += gains.w_i * eps
    wc = (gains.w_p * eps + s["w_integ"]) / math.sqrt(2.0)
    c = (m0 + wc, m1 - wc)
    on = 1.0 if gains.compensation else 0.0
    out = []
    for i, ka in ((0, gains.k_a0), (1, gains.k_a1)):
        p = models[i](c[i])
        f1 = gains.beta_f1 * s[f"f1_{i}"] + (1.0 - gains.beta_f1) * ka * (p - s[f"prev{i}"])
        s[f"f1_{i}"], s[f"prev{i}"] = f1, p
        out.append(on * f1)
    return c[0] + out[0], c[1] + out[1], m0, out[0], out[1]


def initial_state(cs) -> np.ndarray:
    """Koren's controller rest state: zeros, the models' rest outputs (controller_reset)."""
    ks = np.zeros(NKS)
    ks[7], ks[8] = cs[CS_PREV0], cs[CS_PREV1]
    return ks

