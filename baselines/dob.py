"""Yi et al.'s disturbance-observer (DOB) hysteresis observer on the twin (ref. [11] of the thesis;
ch. 1.2, 7.6.1, Figs. 7-18…7-20).

The thesis describes it in two sentences: the hysteresis is "regarded as disturbance", and "an
observer based on system inversion is implemented to estimate the voltage lost" (ch. 7.6.1; ch. 1.2:
"the system inversion is necessary in order to calculate the hysteresis ... the hysteresis model is
not required to be formulated"). It gives no equations, gains or filter; Fig. 7-20 is the block
diagram. The textbook discrete DOB (Ohnishi; Umeno and Hori; the form Yi et al. use) is built here:

Plant with the hysteresis as an input disturbance (the thesis's u_remain = u − u_h, eq. 3.2, with
the nominal actuator slope in P_n)::

    y0 = z⁻¹·P0(z)·(c + d),      d = u_eff − c                                          (D1)

with the nominal model ``P_n = z⁻¹·P0`` of the linear path from the common command c (both
actuators, as the master command) to the centre laser y0: the twin's identified G (eqs. 5.20, 5.21)
times the actuator's DC slope ψ_i(1) (``piezo_env.stability``: amplifier gain, charge divider,
reversible loss slope; no amplifier lag)::

    P_n(z) = ψ_0(1)·G00(z) + ψ_1(1)·G10(z),   P0 = z·P_n biproper, minimum phase           (D2)

(``nominal="static"``: P0 = P_n(1), the DC gain alone; ``"dynamic"``: ψ_i(z) with the amplifier lag
and relaxation instead of ψ_i(1); measured in docs/BASELINES.md). The one-sample loop delay z⁻¹ of G (docs/MODEL.md)
is not inverted; the observer estimates the delayed disturbance, the standard form for a plant
with delay::

    d̂ = Q(z)·[P0⁻¹(z)·y0 − z⁻¹·c],     Q(z) = ((1 − a)/(1 − a z⁻¹))^n,  a = e^{−2π f_Q Ts}   (D3)

Q(1) = 1, so a constant d is removed exactly; Q·P0⁻¹ is causal for every n ≥ 1 (P0 is biproper).
The command of both actuators (no Preisach linearization, no sync unit)::

    u_ctrl = C(z)·(r − F(z)·y0) + u_ff,     c = u_ctrl − d̂                                 (D4)

with the thesis's outer PI C, F (eqs. 6.9-6.12). With the plant equal to P_n the effective input is
c + d = u_ctrl + (1 − z⁻¹Q)·d: the hysteresis is suppressed by 1 − z⁻¹Q below f_Q, and the outer loop sees
P_n (tested, closed form).

Defaults (the thesis gives none): n = 2 (Q rolls off faster than P0⁻¹'s 960 Hz peak rises) and
f_Q = 300 Hz, the band over which G was identified (the chirp's pre-filter corner, eq. 5.19), i.e.
where the nominal model is trusted; above the 100 Hz reference and below the ~950 Hz resonance.

Like :mod:`baselines.ccc`, this module runs its own compiled whole-episode loop with the kernel's
plant calls (``plant/tick.py``) and metric accumulators; ``law = 0`` runs the thesis's
``controller_core`` in it (bit-equal to ``Simulator.run``, tested), ``law = 1`` :func:`dob_core`,
tested against the plain-Python :func:`dob_step_py`.

Yi et al. compare on a single-actuator stage with 0.5 µm sines at 1, 10 and 100 Hz (Fig. 7-18; the
thesis's method on the same signals, Fig. 7-19): :func:`yi_references`. The thesis prints only the
figures (no numbers); its text: at 1 Hz the DOB's error is "much higher", at 10 and 100 Hz the two are
"close".
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numba as nb
import numpy as np

from piezo_env import layout as L
from piezo_env.control.controller import CS_F1_0, CS_F1_1, CS_INTEG, CS_PREV0, CS_PREV1, CS_SYNC, CS_YF, controller_core
from piezo_env.control.gains import GainError, Gains
from piezo_env.control.observer import observe_u_remain
from piezo_env.metrics import summarize
from piezo_env.plant.sensing import daq_convert
from piezo_env.plant.tick import PlantState, load_state, plant_advance, plant_constants, plant_position, plant_sense, store_state

__all__ = ["DobGains", "dob_core", "dob_step_py", "nominal_model", "q_response", "run_batch", "yi_references",
           "YI_FREQS_HZ", "YI_AMPLITUDE_UM", "NQ_MAX", "NINV"]

# gain vector layout
DG_KP, DG_KI, DG_BETA_F, DG_AQ, DG_NQ, DG_ON = range(6)
NDG = 6
#: largest Q order, largest order of P0⁻¹ (+1: coefficient count)
NQ_MAX = 4
NINV = 12
# state layout: integ, yf, c_prev, dhat, Q stages [NQ_MAX], P0⁻¹ transposed-DF-II states [NINV − 1]
ST_INTEG, ST_YF, ST_CPREV, ST_DHAT, ST_Q = 0, 1, 2, 3, 4
ST_INV = ST_Q + NQ_MAX
NST = ST_INV + NINV - 1

#: Yi et al.'s comparison signals (ch. 7.6.1, Figs. 7-18/7-19): 0.5 µm sines at 1, 10, 100 Hz
YI_FREQS_HZ = (1.0, 10.0, 100.0)
YI_AMPLITUDE_UM = 0.5


@dataclass
class DobGains:
    """Gains of the DOB controller (equations in the module docstring).

    :param kp, ki, beta_f: the outer PI C(z) and F(z) (D4); default the thesis's (0.9, 0.215, 0.8).
    :param q_hz: corner f_Q of each first-order stage of Q (D3) [Hz]; default 300.
    :param q_order: n, stages of Q (1…4); default 2.
    :param nominal: ``"full"`` (D2, ψ(1)·G), ``"dynamic"`` (ψ_i(z)·G with the amplifier lag and
        relaxation of ``piezo_env.stability``) or ``"static"`` (the DC gain of D2).
    :param nominal_scale: ρ, P_n → ρ·P_n (the nominal gain relative to D2; default 1).
    :param observer: the DOB on (off: the outer PI alone, ``plain_pi`` without linearization).
    """

    kp: float = 0.9
    ki: float = 0.215
    beta_f: float = 0.8
    q_hz: float = 300.0
    q_order: int = 2
    nominal: str = "full"
    nominal_scale: float = 1.0
    observer: bool = True

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "observer":
                if not isinstance(v, (bool, np.bool_)):
                    raise GainError(f"observer = {v!r}: expected true or false")
            elif f.name == "nominal":
                if v not in ("full", "dynamic", "static"):
                    raise GainError(f"nominal = {v!r}: 'full' (ψ(1)·G, eq. D2) or 'static' (its DC gain)")
            elif f.name == "q_order":
                if isinstance(v, bool) or int(v) != v or not 1 <= v <= NQ_MAX:
                    raise GainError(f"q_order = {v!r}: an integer 1…{NQ_MAX}")
            elif isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise GainError(f"gain {f.name} = {v!r}: expected a finite number")
        if not 0.0 <= self.beta_f < 1.0:
            raise GainError(f"gain beta_f = {self.beta_f}: a filter pole must satisfy 0 <= β < 1 (eq. 6.10)")
        if not self.nominal_scale > 0.0:
            raise GainError(f"nominal_scale = {self.nominal_scale}: must be positive")
        if not 0.0 < self.q_hz < 2500.0:
            raise GainError(f"q_hz = {self.q_hz}: the Q corner must be in (0, 2500) Hz (below Nyquist)")

    @property
    def a_q(self) -> float:
        return math.exp(-2.0 * math.pi * self.q_hz * TS)

    def vector(self) -> np.ndarray:
        g = np.zeros(NDG)
        g[DG_KP], g[DG_KI], g[DG_BETA_F] = self.kp, self.ki, self.beta_f
        g[DG_AQ], g[DG_NQ] = self.a_q, float(self.q_order)
        g[DG_ON] = 1.0 if self.observer else 0.0
        return g

    def as_dict(self) -> dict:
        return {"structure": "yi_dob", **asdict(self)}


TS = 1.0 / 5000.0


def nominal_model(params=None, kind: str = "full") -> tuple[np.ndarray, np.ndarray]:
    """(num, den) of P0(z⁻¹) (D2) in z⁻¹ powers, for a :class:`TwinParams`.

    ``full``: ψ_0(1)·G00 + ψ_1(1)·G10 with the leading z⁻¹ removed; ``static``: its DC gain.
    """
    from piezo_env import TwinParams
    from piezo_env.stability import linear_loop

    lp = linear_loop(Gains(sync_mode="off"), params if params is not None else TwinParams())
    B, A, psi = lp.B, lp.A, lp.psi_dc
    if kind == "dynamic":
        n0, n1 = (np.asarray(x, float) for x in lp.act_num)
        d0, d1 = (np.asarray(x, float) for x in lp.act_den)
        num = (np.convolve(np.convolve(n0, d1), np.convolve(B[0], A[1]))
               + np.convolve(np.convolve(n1, d0), np.convolve(B[1], A[0])))
        den = np.convolve(np.convolve(d0, d1), np.convolve(A[0], A[1]))
    else:
        num = psi[0] * np.convolve(B[0], A[1]) + psi[1] * np.convolve(B[1], A[0])
        den = np.convolve(A[0], A[1])
    if abs(num[0]) > 1e-12 * np.max(np.abs(num)):
        raise ValueError("nominal model: G is expected strictly proper (the loop's one-sample delay)")
    num = np.trim_zeros(num[1:], "b")
    den = np.trim_zeros(den, "b")
    if kind == "static":
        return np.array([num.sum() / den.sum()]), np.array([1.0])
    if kind not in ("full", "dynamic"):
        raise ValueError(f"kind = {kind!r}: 'full', 'dynamic' or 'static'")
    zeros = np.roots(num)
    if np.any(np.abs(zeros) >= 1.0):
        raise ValueError(f"nominal model is not minimum phase (zeros {zeros}): P0⁻¹ would be unstable")
    return num, den


def inverse_coefficients(params=None, kind: str = "full") -> tuple[np.ndarray, np.ndarray]:
    """P0⁻¹ = den/num as padded, normalised arrays (b, a) of length :data:`NINV` (a[0] = 1)."""
    num, den = nominal_model(params, kind)
    b, a = den / num[0], num / num[0]
    n = max(b.size, a.size)
    if n > NINV:
        raise ValueError(f"P0⁻¹ of order {n - 1} > {NINV - 1}")
    return np.pad(b, (0, NINV - b.size)), np.pad(a, (0, NINV - a.size))


def q_response(f_hz, q_hz: float, order: int, ts: float = TS) -> np.ndarray:
    """Q(e^{jωTs}) of (D3)."""
    a = math.exp(-2.0 * math.pi * q_hz * ts)
    zi = np.exp(-2j * np.pi * np.asarray(f_hz, float) * ts)
    return ((1.0 - a) / (1.0 - a * zi)) ** order


@nb.njit(cache=True)
def dob_core(y0, r, u_ff, g, inv_b, inv_a, st):
    """One tick of (D3)-(D4) on the measured centre position y0 [µm] and r [µm].

    :param g: gain vector (``DG_*`` layout); ``inv_b``, ``inv_a``: P0⁻¹ (:func:`inverse_coefficients`).
    :param st: float64[NST] state, updated in place.
    :returns: (c, u_ctrl, d̂) [V].
    """
    beta = g[DG_BETA_F]
    yf = beta * st[ST_YF] + (1.0 - beta) * y0
    e = r - yf
    integ = st[ST_INTEG] + g[DG_KI] * e
    u_ctrl = g[DG_KP] * e + integ + u_ff
    # P0⁻¹ y0, transposed direct form II
    v = inv_b[0] * y0 + st[ST_INV]
    for i in range(NINV - 2):
        st[ST_INV + i] = inv_b[i + 1] * y0 - inv_a[i + 1] * v + st[ST_INV + i + 1]
    st[ST_INV + NINV - 2] = inv_b[NINV - 1] * y0 - inv_a[NINV - 1] * v
    x = v - st[ST_CPREV]
    aq = g[DG_AQ]
    for j in range(int(g[DG_NQ])):
        x = aq * st[ST_Q + j] + (1.0 - aq) * x
        st[ST_Q + j] = x
    dhat = g[DG_ON] * x
    c = u_ctrl - dhat
    st[ST_YF], st[ST_INTEG], st[ST_CPREV], st[ST_DHAT] = yf, integ, c, dhat
    return c, u_ctrl, dhat


def dob_step_py(y0, r, u_ff, gains: DobGains, state: dict, inv: tuple) -> tuple:
    """Plain-Python (D3)-(D4), the reference of :func:`dob_core`: the inverse as a direct-form-I
    difference equation on the histories (a different realisation from the core's).

    :param state: ``{"integ", "yf", "c_prev", "y_hist", "v_hist", "q"}``, updated in place
        (start with zeros and empty lists).
    :param inv: (b, a) of P0⁻¹.
    :returns: (c, u_ctrl, d̂).
    """
    s = state
    b, a = (list(map(float, x)) for x in inv)
    s["yf"] = gains.beta_f * s["yf"] + (1.0 - gains.beta_f) * y0
    e = r - s["yf"]
    s["integ"] += gains.ki * e
    u_ctrl = gains.kp * e + s["integ"] + u_ff
    s["y_hist"].insert(0, y0)
    acc = sum(b[i] * s["y_hist"][i] for i in range(min(len(b), len(s["y_hist"]))))
    acc -= sum(a[i] * s["v_hist"][i - 1] for i in range(1, min(len(a), len(s["v_hist"]) + 1)))
    v = acc / a[0]
    s["v_hist"].insert(0, v)
    del s["y_hist"][len(b):], s["v_hist"][len(a):]
    x = v - s["c_prev"]
    aq = gains.a_q
    for j in range(gains.q_order):
        s["q"][j] = aq * s["q"][j] + (1.0 - aq) * x
        x = s["q"][j]
    dhat = x if gains.observer else 0.0
    c = u_ctrl - dhat
    s["c_prev"] = c
    return c, u_ctrl, dhat


def new_state_py() -> dict:
    return {"integ": 0.0, "yf": 0.0, "c_prev": 0.0, "y_hist": [], "v_hist": [], "q": [0.0] * NQ_MAX}


@nb.njit(cache=True)
def _run_stage(p, B, A, hkind, hcoef, htable, ccoef, ctable, r, uff, noise, g_thesis, g_dob, inv_b, inv_a, law,
               mask, fs, cs, ds, stk, pre, meta, m, out, record, fx):
    """One stage, one whole episode: the loop of ``loop/kernel.run_stage`` (as ``baselines.ccc``)
    with the controller ``law`` (0: the thesis's ``controller_core``; 1: :func:`dob_core`, both
    actuators get c). Constant gains; no charge feedback. Returns the tick it stopped at."""
    pc = plant_constants(p, B, A, fs)
    lsb, daq_range, trav = p[L.P_DAQ_LSB], p[L.P_DAQ_RANGE], p[L.P_TRAVEL]
    obs_cp, obs_ce, obs_tem = p[L.P_OBS_CP], p[L.P_OBS_CE], p[L.P_OBS_TEM]
    cu_lo, cu_hi, ch = p[L.P_CU_LO], p[L.P_CU_HI], p[L.P_CH]
    ckind = int(p[L.P_CKIND])
    s00, s10, s01, s11, v_amp0, v_amp1, x0, x1, v_e0, v_e1, u_p0, u_p1 = load_state(fs)
    cst = (cs[CS_INTEG], cs[CS_YF], cs[CS_SYNC], cs[CS_F1_0], cs[CS_F1_1], cs[CS_PREV0], cs[CS_PREV1])
    gt = (g_thesis[0], g_thesis[1], g_thesis[2], g_thesis[3], g_thesis[4], g_thesis[5], g_thesis[6], g_thesis[7],
          g_thesis[8], g_thesis[9])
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
            c, u_ctrl, dhat = dob_core(y0m, rk, uff[k, 0], g_dob, inv_b, inv_a, ds)
            ctl = (c, c + (uff[k, 1] - uff[k, 0]), u_ctrl, -dhat, -dhat)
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
    m[L.M_N], m[L.M_SA], m[L.M_SA2], m[L.M_MINA], m[L.M_MAXA] = n_m, sa, sa2, mina, maxa
    m[L.M_SB], m[L.M_SB2], m[L.M_MINB], m[L.M_MAXB] = sb, sb2, minb, maxb
    m[L.M_SS], m[L.M_SS2], m[L.M_MINS], m[L.M_MAXS] = ss, ss2, mins, maxs
    m[L.M_U0SQ], m[L.M_U1SQ], m[L.M_AO_CLIP], m[L.M_AMP_HIT], m[L.M_AI_CLIP] = u0sq, u1sq, ao_clip, amp_hit, ai_clip
    m[L.M_TRAVEL], m[L.M_TICKS] = travel, ticks
    return stop


def run_batch(sim, references, gains, seeds, record: bool = False, u_ff=None) -> list:
    """Run stages through :func:`_run_stage`, with the arguments of ``Simulator.run_batch``.

    :param gains: per stage a :class:`DobGains` (law 1) or a constant thesis
        :class:`~piezo_env.control.gains.Gains` (law 0: the thesis's controller in this loop).
    :returns: ``piezo_env.simulator.Result`` per stage.
    """
    from piezo_env.simulator import GainSchedule, Result

    n = len(references)
    if not (len(gains) == len(seeds) == n) or n == 0:
        raise ValueError(f"need as many gains ({len(gains)}) and seeds ({len(seeds)}) as references ({n}), n > 0")
    if sim.charge_feedback is not None:
        raise ValueError("the DOB loop does not read the charge (charge_feedback is for the kernel)")
    fx = bool(sim.P[L.P_FX] != 0.0)
    inv_cache: dict = {}
    results = []
    for s, (ref, g) in enumerate(zip(references, gains)):
        if ref.kind != "position":
            raise ValueError(f"reference {ref.name}: the DOB loop tracks a position reference (µm)")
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
        if isinstance(g, DobGains):
            law, gt, gd = 1, Gains().vector(), g.vector()
            if g.nominal not in inv_cache:
                inv_cache[g.nominal] = inverse_coefficients(sim.params, g.nominal)
            ib, ia = inv_cache[g.nominal]
            ib = ib / g.nominal_scale
        elif isinstance(g, Gains):
            law, gt, gd = 0, g.vector(), DobGains().vector()
            ib, ia = np.zeros(NINV), np.r_[1.0, np.zeros(NINV - 1)]
        else:
            raise GainError(f"gains[{s}]: expected DobGains or Gains, got {type(g).__name__}")
        fs, cs, stk, pre, meta, m = (a[0] for a in sim.initial_state(1))
        ds = np.zeros(NST)
        out = np.zeros((nt if record else 1, L.NSIG))
        _run_stage(sim.P, sim.B, sim.A, sim.hkind, sim.plant_coeffs, sim.htable, sim.controller_coeffs,
                   np.zeros((1, 1)), np.ascontiguousarray(ref.values, dtype=float), uff, sim.noise(nt, seeds[s]), gt, gd,
                   ib, ia, law, np.ascontiguousarray(ref.mask, dtype=np.uint8), fs, cs, ds, stk, pre, meta, m, out,
                   record, fx)
        sig = {name: out[:, i].copy() for i, name in enumerate(L.SIGNALS)} if record else None
        results.append(Result(summarize(m), sig, ref, GainSchedule([0], [g]), int(seeds[s])))
    return results


def yi_references(duration_s: float = 1.0) -> list:
    """Yi et al.'s signals (Figs. 7-18, 7-19): 0.5 + 0.5 sin(2π f t − π/2) µm at 1, 10, 100 Hz, from rest.

    Each runs ``max(duration_s, 0.1 s + 2 periods)`` (the 1 Hz sine: 2.1 s, two scored periods); the first
    0.1 s are unscored as for the thesis's sines. Names ``sine1_0.5um`` ….
    """
    from piezo_env import references

    out = []
    for f in YI_FREQS_HZ:
        ref = references.sine(f, max(duration_s, 0.1 + 2.0 / f), amplitude_um=YI_AMPLITUDE_UM,
                              offset_um=YI_AMPLITUDE_UM)
        ref.name = f"sine{f:g}_0.5um"
        out.append(ref)
    return out


def nominal_response(f_hz, params=None, kind: str = "full") -> np.ndarray:
    """P_n(e^{jωTs}) = e^{−jωTs}·P0 (D2) [µm/V]."""
    num, den = nominal_model(params, kind)
    zi = np.exp(-2j * np.pi * np.asarray(f_hz, float) * TS)
    return zi * np.polyval(num[::-1], zi) / np.polyval(den[::-1], zi)


def linear_tracking_error_nm(freq_hz: float, amplitude_um: float, gains: DobGains | None = None, params=None) -> float:
    """Closed form of what the DOB leaves when it removes the disturbance entirely: the outer loop on P_n,
    y0 = C·P_n/(1 + C·F·P_n)·r; the error std of r − y0 for a sine of ``amplitude_um`` [nm]."""
    g = gains or DobGains()
    zi = np.exp(-2j * np.pi * freq_hz * TS)
    P = nominal_response(freq_hz, params, g.nominal) * g.nominal_scale
    C = g.kp + g.ki / (1.0 - zi)
    F = (1.0 - g.beta_f) / (1.0 - g.beta_f * zi)
    return float(1e3 * amplitude_um * abs(1.0 - C * P / (1.0 + C * F * P)) / math.sqrt(2.0))


def model_error_margin(params=None, gains: DobGains | None = None, n: int = 4000) -> dict:
    """The DOB's robust-stability figure: with the true linear path P (the twin's ψ_i(z), back-coupling and
    G, ``piezo_env.stability``) and Δ_m = P/P_n − 1, the inner loop is stable for ‖z⁻¹Q·Δ_m‖∞ < 1
    (small gain on the loop c → d̂, the standard DOB condition). The hysteresis itself enters as the
    disturbance d, not as Δ_m."""
    from piezo_env import TwinParams
    from piezo_env.stability import linear_loop

    g = gains or DobGains()
    lp = linear_loop(Gains(sync_mode="off"), params if params is not None else TwinParams())
    f = np.linspace(0.1, 2499.0, n)
    H = lp.plant_H(lp.responses(f))
    P = H[:, 0, 0] + H[:, 0, 1]
    Pn = nominal_response(f, params, g.nominal) * g.nominal_scale
    qd = np.abs(q_response(f, g.q_hz, g.q_order) * (P / Pn - 1.0))
    i = int(np.argmax(qd))
    return {"peak": float(qd[i]), "at_hz": float(f[i]), "dc_model_error": float(abs(P[0] / Pn[0] - 1.0))}


def details(sim) -> dict:
    """Printed with ``evaluate --baseline yi_dob``: the nominal model and the DOB's margin."""
    num, den = nominal_model(sim.params)
    zeros = np.abs(np.roots(num))
    m = model_error_margin(sim.params)
    pred = ", ".join(f"{f:g} Hz {linear_tracking_error_nm(f, 1.2, params=sim.params):.1f}" for f in (30.0, 60.0, 100.0))
    return {"nominal P_n (eq. D2)": f"DC {float(num.sum() / den.sum()):.4f} µm/V, zeros of P0 |z| ≤ {zeros.max():.3f} "
                                     f"(minimum phase)",
            "‖z⁻¹Q·Δ_m‖∞ (DOB robust stability, < 1)": f"{m['peak']:.3f} at {m['at_hz']:.0f} Hz",
            "outer PI on P_n, linear error std [nm] (1.2 µm sines)": pred}
