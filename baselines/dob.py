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

Like :mod:`baselines.ccc`, the law runs in the compared baselines' compiled whole-episode
loop, ``baselines.compared_loop.run_dob`` (the kernel's plant calls, ``plant/tick.py``, and metric
accumulators); its thesis law runs ``controller_core`` in it (bit-equal to ``Simulator.run``,
tested), its DOB law (``LAW_DOB``) :func:`dob_core`, tested against the plain-Python
:func:`dob_step_py`.

Yi et al. compare on a single-actuator stage with 0.5 µm sines at 1, 10 and 100 Hz (Fig. 7-18; the
thesis's method on the same signals, Fig. 7-19): :func:`yi_references`. The thesis prints only the
figures (no numbers); its text: at 1 Hz the DOB's error is "much higher", at 10 and 100 Hz the two are
"close".
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as nb
import numpy as np

from piezo_env.control.gains import GainError, Gains, check_gain_fields

__all__ = ["DobGains", "dob_core", "dob_step_py", "nominal_model", "q_response", "yi_references",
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
        check_gain_fields(self, flags=("observer",), poles=("beta_f",), skip=("nominal", "q_order"))
        if self.nominal not in ("full", "dynamic", "static"):
            raise GainError(f"nominal = {self.nominal!r}: 'full' (ψ(1)·G, eq. D2) or 'static' (its DC gain)")
        v = self.q_order
        whole = isinstance(v, (int, np.integer)) or (isinstance(v, (float, np.floating)) and float(v).is_integer())
        if isinstance(v, bool) or not whole or not 1 <= v <= NQ_MAX:
            raise GainError(f"q_order = {v!r}: an integer 1…{NQ_MAX}")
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


def initial_state(cs) -> np.ndarray:
    """The DOB's rest state: zeros (``NST`` floats; the thesis's controller state ``cs`` is unread)."""
    return np.zeros(NST)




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
