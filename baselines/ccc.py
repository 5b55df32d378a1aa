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
second one on y1. Rather than a new mode in the central kernel, this module runs its own
compiled whole-episode loop, :func:`_run_stage`, with the very plant calls of the kernel
(``plant/tick.py``) and the kernel's metric accumulators. ``law = 0`` runs the thesis's
``controller_core`` in that loop: it reproduces ``Simulator.run`` bit for bit (tested), which
proves the loop; ``law = 1`` runs :func:`koren_core`, tested against the plain-Python
:func:`koren_step_py`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numba as nb
import numpy as np

from piezo_env import layout as L
from piezo_env.control.compensator import compensator_output, compensator_step
from piezo_env.control.controller import CS_F1_0, CS_F1_1, CS_INTEG, CS_PREV0, CS_PREV1, CS_SYNC, CS_YF, controller_core
from piezo_env.control.gains import GainError, Gains
from piezo_env.control.observer import observe_u_remain
from piezo_env.control.tracking import feedback_filter
from piezo_env.hysteresis.preisach import preisach_step
from piezo_env.metrics import summarize
from piezo_env.plant.sensing import daq_convert
from piezo_env.plant.tick import PlantState, load_state, plant_advance, plant_constants, plant_position, plant_sense, store_state

__all__ = ["KorenGains", "koren_core", "koren_step_py", "run_batch", "NKG", "KOREN_STATE"]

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
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "compensation":
                if not isinstance(v, (bool, np.bool_)):
                    raise GainError(f"compensation = {v!r}: expected true or false")
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise GainError(f"gain {f.name} = {v!r}: expected a finite number")
        for name in ("beta_f", "beta_f1"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise GainError(f"gain {name} = {getattr(self, name)}: a filter pole must satisfy 0 <= β < 1 (eq. 6.10)")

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


@nb.njit(cache=True)
def _run_stage(p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, g_thesis, g_koren, law, mask,
               fs, cs, ks, stk, pre, meta, m, out, record, fx):
    """One stage, one whole episode: the loop of ``loop/kernel.run_stage`` with the controller
    ``law`` (0: the thesis's ``controller_core`` with ``g_thesis``; 1: :func:`koren_core` with
    ``g_koren``). Constant gains; no charge feedback. Returns the tick it stopped at."""
    pc = plant_constants(p, B, A, fs)
    lsb, daq_range, trav = p[L.P_DAQ_LSB], p[L.P_DAQ_RANGE], p[L.P_TRAVEL]
    obs_cp, obs_ce, obs_tem = p[L.P_OBS_CP], p[L.P_OBS_CE], p[L.P_OBS_TEM]
    cu_lo, cu_hi, ch = p[L.P_CU_LO], p[L.P_CU_HI], p[L.P_CH]
    ckind = int(p[L.P_CKIND])
    s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1 = load_state(fs)
    cst = (cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1])
    kst = (ks[0], ks[1], ks[2], ks[3], ks[4], ks[5], ks[6], ks[7], ks[8])
    gt = (g_thesis[0], g_thesis[1], g_thesis[2], g_thesis[3], g_thesis[4], g_thesis[5], g_thesis[6], g_thesis[7],
          g_thesis[8], g_thesis[9])
    gk = (g_koren[0], g_koren[1], g_koren[2], g_koren[3], g_koren[4], g_koren[5], g_koren[6], g_koren[7], g_koren[8])
    n_m, sa, sa2, mina, maxa = m[L.M_N], m[L.M_SA], m[L.M_SA2], m[L.M_MINA], m[L.M_MAXA]
    sb, sb2, minb, maxb = m[L.M_SB], m[L.M_SB2], m[L.M_MINB], m[L.M_MAXB]
    ss, ss2, mins, maxs = m[L.M_SS], m[L.M_SS2], m[L.M_MINS], m[L.M_MAXS]
    u0sq, u1sq, ao_clip, amp_hit, ai_clip = m[L.M_U0SQ], m[L.M_U1SQ], m[L.M_AO_CLIP], m[L.M_AMP_HIT], m[L.M_AI_CLIP]
    travel, ticks = m[L.M_TRAVEL], m[L.M_TICKS]
    stk0, pre0, meta0, hcoef0 = stk[0], pre[0], meta[0], hcoef[0]
    stk1, pre1, meta1, hcoef1 = stk[1], pre[1], meta[1], hcoef[1]
    cstk, cpre, cmeta = stk[2:4], pre[2:4], meta[2:4]
    n = r.shape[0]
    stop = n
    for k in range(n):
        st = PlantState(s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1)
        y0, y1 = plant_position(st)
        if not (np.isfinite(y0) and np.isfinite(y1)) or abs(y0) > L.DIVERGE_UM or abs(y1) > L.DIVERGE_UM:
            m[L.M_STATUS] = L.STATUS_DIVERGED
            m[L.M_STOP_TICK] = k
            stop = k
            break
        rk = r[k]
        yt0, yt1, y0m, y1m, ai0, ai1, clips = plant_sense(pc, p, fs, st, y0, y1, noise, k, fx)
        ai_clip += clips
        if law == 0:
            ctl, cst = controller_core(y0m, y1m, rk, uff[k, 0], uff[k, 1], gt, cst, cstk, cpre, cmeta, ckind, ccoef,
                                       ctable, cu_lo, cu_hi, ch)
        else:
            ctl, kst = koren_core(y0m, y1m, rk, uff[k, 0], uff[k, 1], gk, kst, cstk, cpre, cmeta, ckind, ccoef,
                                  ctable, cu_lo, cu_hi, ch)
        st, u0, u1, ao_c, amp_h, u_h0, u_h1 = plant_advance(pc, p, fs, st, y0, y1, ctl[0], ctl[1], stk0, pre0, meta0,
                                                            stk1, pre1, meta1, hkind, hcoef0, hcoef1, htable, fx)
        s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1 = st
        ao_clip += ao_c
        amp_hit += 0.0 + amp_h
        ticks += 1.0
        if abs(yt0) > trav or abs(yt1) > trav:
            travel += 1.0
        if mask[k]:
            ea = rk - y0m
            eb = rk - y1m
            es = y0m - y1m
            n_m += 1.0
            sa += ea
            sa2 += ea * ea
            mina = min(mina, ea)
            maxa = max(maxa, ea)
            sb += eb
            sb2 += eb * eb
            minb = min(minb, eb)
            maxb = max(maxb, eb)
            ss += es
            ss2 += es * es
            mins = min(mins, es)
            maxs = max(maxs, es)
            u0sq += u0 * u0
            u1sq += u1 * u1
        if record:
            ve0 = daq_convert(ai0, lsb, daq_range)[0]
            ve1 = daq_convert(ai1, lsb, daq_range)[0]
            o = out[k]
            o[L.SIG_R] = rk
            o[L.SIG_Y0] = yt0
            o[L.SIG_Y1] = yt1
            o[L.SIG_Y0_MEAS] = y0m
            o[L.SIG_Y1_MEAS] = y1m
            o[L.SIG_U_CTRL] = ctl[2]
            o[L.SIG_U0] = ctl[0]
            o[L.SIG_U1] = ctl[1]
            o[L.SIG_U_CMP0] = ctl[3]
            o[L.SIG_U_CMP1] = ctl[4]
            o[L.SIG_V_AMP0] = v_amp0
            o[L.SIG_V_AMP1] = v_amp1
            o[L.SIG_U_H0] = u_h0
            o[L.SIG_U_H1] = u_h1
            o[L.SIG_U_P0] = u_p0
            o[L.SIG_U_P1] = u_p1
            o[L.SIG_V_E0] = ve0
            o[L.SIG_V_E1] = ve1
            o[L.SIG_U_REMAIN0] = observe_u_remain(ve0, y0m, obs_ce, obs_tem, obs_cp) / L.REF_GAIN
            o[L.SIG_U_REMAIN1] = observe_u_remain(ve1, y1m, obs_ce, obs_tem, obs_cp) / L.REF_GAIN
    store_state(fs, PlantState(s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1))
    cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1] = cst
    for j in range(9):
        ks[j] = kst[j]
    m[L.M_N], m[L.M_SA], m[L.M_SA2], m[L.M_MINA], m[L.M_MAXA] = n_m, sa, sa2, mina, maxa
    m[L.M_SB], m[L.M_SB2], m[L.M_MINB], m[L.M_MAXB] = sb, sb2, minb, maxb
    m[L.M_SS], m[L.M_SS2], m[L.M_MINS], m[L.M_MAXS] = ss, ss2, mins, maxs
    m[L.M_U0SQ], m[L.M_U1SQ], m[L.M_AO_CLIP], m[L.M_AMP_HIT], m[L.M_AI_CLIP] = u0sq, u1sq, ao_clip, amp_hit, ai_clip
    m[L.M_TRAVEL], m[L.M_TICKS] = travel, ticks
    return stop


def run_batch(sim, references, gains, seeds, record: bool = False, u_ff=None) -> list:
    """Run stages through :func:`_run_stage`, with the arguments of ``Simulator.run_batch``.

    :param gains: per stage a :class:`KorenGains` (law 1) or a constant thesis
        :class:`~piezo_env.control.gains.Gains` (law 0: the thesis's controller in this loop).
    :returns: ``piezo_env.simulator.Result`` per stage (the same metrics and signals).
    """
    from piezo_env.simulator import GainSchedule, Result

    n = len(references)
    if not (len(gains) == len(seeds) == n) or n == 0:
        raise ValueError(f"need as many gains ({len(gains)}) and seeds ({len(seeds)}) as references ({n}), n > 0")
    if sim.charge_feedback is not None:
        raise ValueError("the cross-coupled loop does not read the charge (charge_feedback is for the kernel)")
    fx = bool(sim.P[L.P_FX] != 0.0)
    results = []
    for s, (ref, g) in enumerate(zip(references, gains)):
        if ref.kind != "position":
            raise ValueError(f"reference {ref.name}: the cross-coupled loop tracks a position reference (µm)")
        if abs(ref.sample_rate_hz - 1.0 / sim.ts) > 1e-9:
            raise ValueError(f"reference {ref.name} is sampled at {ref.sample_rate_hz} Hz, the twin at {1 / sim.ts} Hz")
        nt = ref.n
        uff = np.zeros((nt, 2))
        if u_ff is not None and u_ff[s] is not None:
            ff = np.asarray(u_ff[s], dtype=float)
            ff = np.column_stack([ff, ff]) if ff.shape == (nt,) else ff
            if ff.shape != (nt, 2) or not np.all(np.isfinite(ff)):
                raise ValueError(f"u_ff[{s}] must be {nt} finite voltages [V] or [{nt}, 2]")
            uff += ff
        if isinstance(g, KorenGains):
            law, gt, gk = 1, Gains().vector(), g.vector()
        elif isinstance(g, Gains):
            law, gt, gk = 0, g.vector(), KorenGains().vector()
        else:
            raise GainError(f"gains[{s}]: expected KorenGains or Gains, got {type(g).__name__}")
        fs, cs, stk, pre, meta, m = (a[0] for a in sim.initial_state(1))
        ks = np.zeros(NKS)
        ks[7], ks[8] = cs[CS_PREV0], cs[CS_PREV1]  # the models' rest outputs (controller_reset)
        out = np.zeros((nt if record else 1, L.NSIG))
        _run_stage(sim.P, sim.B, sim.A, sim.hkind, sim.plant_coeffs, sim.htable, sim.controller_coeffs,
                   np.zeros((1, 1)), np.ascontiguousarray(ref.values, dtype=float), uff, sim.noise(nt, seeds[s]), gt, gk,
                   law, np.ascontiguousarray(ref.mask, dtype=np.uint8), fs, cs, ks, stk, pre, meta, m, out, record, fx)
        sig = {name: out[:, i].copy() for i, name in enumerate(L.SIGNALS)} if record else None
        results.append(Result(summarize(m), sig, ref, GainSchedule([0], [g]), int(seeds[s])))
    return results
