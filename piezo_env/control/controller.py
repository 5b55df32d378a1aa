"""One tick of the full thesis controller (Fig. 6-1), shared by the episode kernel and
the per-tick stepper (the hardware path): both call :func:`controller_tick`.

Order inside the tick: feedback filter F on y0, outer PI on r − F y0 → u_ctrl (the
master command), cross-coupled PI on Δy = y0 − y1 → per-axis commands c0, c1 (or the
master-slave law, :mod:`.sync`), then the
hysteresis linearization of each axis adds u_cmp = F1(K_A · Prsh_diff(c)).
"""

from __future__ import annotations

import numba as nb

from ..hysteresis.preisach import preisach_reset, preisach_step
from .compensator import compensator_output, compensator_step
from .gains import BETA_F, BETA_F1, COMP_ON, KA0, KA1, KI, KP, SYNC_KI, SYNC_KP, SYNC_MODE
from .sync import sync_step
from .tracking import feedback_filter

# controller state vector
CS_INTEG, CS_YF, CS_SYNC, CS_F1_0, CS_F1_1, CS_PREV0, CS_PREV1 = range(7)
NCS = 8


@nb.njit(cache=True)
def controller_reset(cs, cstk, cpre, cmeta, kind, coeffs, table, u_lo, u_hi, h):
    """Zero the controller and start both Preisach models at rest (input 0 V)."""
    cs[:] = 0.0
    for i in range(2):
        preisach_reset(cstk[i], cpre[i], cmeta[i], u_lo)
        cs[CS_PREV0 + i] = preisach_step(cstk[i], cpre[i], cmeta[i], 0.0, kind, coeffs[i], table, u_lo, u_hi, h)


@nb.njit(cache=True, inline="always")
def controller_core(y0, y1, r, u_ff0, u_ff1, g, st, cstk, cpre, cmeta, kind, coeffs, table, u_lo, u_hi, h):
    """One controller tick on scalars: the equations, shared by :func:`controller_tick`
    (state in an array, the stepper) and the episode kernel (state in local variables,
    which LLVM keeps in registers: a value stored into an array and loaded back adds a
    store-forwarding latency to the loop's serial dependency chain).

    :param g: gain vector, indexed with the constants of :mod:`.gains` (an array or a tuple).
    :param u_ff0, u_ff1: feed-forward of each axis [V], added to the outer PI's output.
    :param st: (integ, yf, sync, f1_0, f1_1, prev0, prev1), the CS_* entries in order.
    :returns: ((u0, u1, u_ctrl, u_cmp0, u_cmp1), new st).
    """
    integ, yf, sync, f1_0, f1_1, prev0, prev1 = st
    # The equations of feedback_filter and the PI C(z) (tracking.py), re-associated so that fewer operations
    # follow the measurement y0 on the loop's dependency chain (same values up to the last
    # bits): e = r − (β yf + (1 − β) y0) = (r − β yf) − (1 − β) y0, and
    # u_ctrl = Kp e + (I + Ki e) + u_ff = (Kp + Ki) e + (I + u_ff)
    #        = ((Kp + Ki)(r − β yf) + (I + u_ff)) − ((Kp + Ki)(1 − β)) y0: one multiply and
    # one subtract after y0 (e itself only feeds the integrator, off the chain).
    beta = g[BETA_F]
    kpi = g[KP] + g[KI]
    e = (r - beta * yf) - (1.0 - beta) * y0
    # m_i = u_ctrl + u_ff,i: the master command of axis i (u_ctrl itself is m0 − u_ff0)
    m0 = (kpi * (r - beta * yf) + (integ + u_ff0)) - (kpi * (1.0 - beta)) * y0
    m1 = (kpi * (r - beta * yf) + (integ + u_ff1)) - (kpi * (1.0 - beta)) * y0
    yf = feedback_filter(yf, y0, beta)
    integ = integ + g[KI] * e
    c0, c1, sync = sync_step(m0, m1, u_ff1, y0 - y1, sync, g[SYNC_KP], g[SYNC_KI], int(g[SYNC_MODE]))
    p0 = preisach_step(cstk[0], cpre[0], cmeta[0], c0, kind, coeffs[0], table, u_lo, u_hi, h)
    p1 = preisach_step(cstk[1], cpre[1], cmeta[1], c1, kind, coeffs[1], table, u_lo, u_hi, h)
    on = g[COMP_ON]
    u_cmp0 = compensator_output(p0, prev0, f1_0, g[KA0], g[BETA_F1], on)
    u_cmp1 = compensator_output(p1, prev1, f1_1, g[KA1], g[BETA_F1], on)
    f1_0 = compensator_step(p0, prev0, f1_0, g[KA0], g[BETA_F1])
    f1_1 = compensator_step(p1, prev1, f1_1, g[KA1], g[BETA_F1])
    return (c0 + u_cmp0, c1 + u_cmp1, m0, u_cmp0, u_cmp1), (integ, yf, sync, f1_0, f1_1, p0, p1)


@nb.njit(cache=True, inline="always")
def controller_tick(y0, y1, r, u_ff0, u_ff1, g, cs, cstk, cpre, cmeta, kind, coeffs, table, u_lo, u_hi, h, out):
    """Compute this tick's DAQ commands from the measured y0, y1 [µm] and reference r [µm].

    :param u_ff0, u_ff1: feed-forward voltage of each axis added to the PI output [V] (0 in
        the thesis loop; the whole command in open-loop runs with Kp = Ki = 0).
    :param g: gain vector (see :mod:`piezo_env.control.gains`).
    :param cs: controller state (float64[NCS]), updated in place.
    :param cstk, cpre, cmeta: the two Preisach model states (axis 0, 1).
    :param coeffs: float64[2, 10] Everett coefficients of the controller's model per axis.
    :param out: float64[5] receives (u0, u1, u_ctrl + u_ff0, u_cmp0, u_cmp1) [V].
    """
    st = (cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1])
    o, st = controller_core(y0, y1, r, u_ff0, u_ff1, g, st, cstk, cpre, cmeta, kind, coeffs, table, u_lo, u_hi, h)
    cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1] = st
    for j in range(5):
        out[j] = o[j]
