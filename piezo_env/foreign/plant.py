"""The foreign plant, one 200 µs tick at a time, and its whole-signal open-loop kernel.

Per actuator i and tick k, in this order (thesis Fig. 2-15; docs/FOREIGN.md):

1. DAQ output: u_i clipped to the converter's codes and quantised (``ao_bits``; with the
   ``quantization`` effect, fewer bits and a differential non-linearity).
2. Extra output delay of d samples (a ring buffer; the one-sample read-compute-write
   delay is the z⁻¹ of every G, docs/MODEL.md).
3. Amplifier: gain g_i, a first- or second-order low-pass (exact zero-order-hold
   discretisation of 1/(τs + 1) or of the Butterworth ω²/(s² + √2 ωs + ω²)), optional
   extra pole, slew limit, soft saturation, output clamp → v_amp [V].
4. Hysteresis as a voltage loss (eqs. 3.1-3.2): u_h = scale_i·(s_lin·v_amp + σκ·(h(v_amp)
   − h_rest)), h one of :mod:`piezo_env.foreign.hysteresis`; optionally lagging (rate
   dependence).
5. Charge circuit (eqs. 4.6, 4.9-4.12) with n stacks in parallel:
   ``c_e V_e + q_leak = n c_p u_p + n T_em Δ_p``, ``Δ_p = y_i/2`` (eq. 4.1),
   ``v_amp = u_h + u_p + V_e``, solved in closed form:
   ``V_e = (n c_p (v_amp − u_h) + n T_em y_i/2 − q_leak) / (c_e + n c_p)``.
6. Mechanics (eq. 5.14): y = G·ũ_p with ũ_p = u_p/10 (DAQ-referred, docs/MODEL.md), four
   paths, each a 3-state real modal realisation of the thesis's form (5.20-5.22):
   a first-order state for the real pole and a rotation block for the resonant pair.
7. Sensing: interferometer (resolution, white or AR(1)-coloured noise) on each path;
   V_e through the AI converter (bits, noise).

A tick is split as the twin's :class:`~piezo_env.hardware.sim_backend.SimPlant` is: ``read``
(the sample at the current clock; pure, may be called twice) and ``write`` (apply the
two DAQ outputs, advance to the next clock). All random numbers are drawn per tick from
fixed blocks (:func:`noise_rows`), so a run does not depend on how it is stepped.

The V_e row convention: the AI conversion of the state after the write of tick k is
the one ``read`` returns at tick k + 1 (one conversion per state, the same noise). A
``next_row`` recording (the twin's, the real-time loop's: V_e is read before the
write, Fig. 2-15) puts it in row k + 1; a ``same_row`` recording (a DAQ program that
samples AI after AO) puts it in row k. :meth:`ForeignPlant.record_row` and
:func:`run_open_loop` log rows in the stage's convention; :meth:`ForeignPlant.read`
(what a controller receives) is the same for both.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from scipy.linalg import expm

from . import hysteresis as H
from . import layout as F
from .stage import DMAX, TS_S, ForeignStage, ForeignStageError, _table

__all__ = ["ForeignPlant", "pack", "noise_rows", "run_open_loop", "plant_read", "plant_write", "plant_reset",
           "path_state_space", "REF_GAIN", "NOISE_BLOCK"]

REF_GAIN = 10.0
"""Piezo-side volts are referred to the DAQ side by the nominal amplifier gain (docs/MODEL.md)."""
NOISE_BLOCK = 8192
"""Ticks per block of noise; block b of seed s is ``default_rng([s, 7, b]).standard_normal``."""
WAVELENGTH_UM = 0.6328
"""HeNe wavelength of the Agilent 10705A [µm]; cyclic error periods λ/2 and λ/4."""
GOLDEN_RAD = 2.399963229728653
"""Code-to-code phase step of the DNL pattern (the golden angle: no short period)."""


# ------------------------------------------------------------------------------------------
# packing a ForeignStage into arrays


def path_state_space(k: float, n: float, p: float, a1: float, a2: float):
    """(A 3×3, B 3, C 3) of ``k z⁻¹(1 + n z⁻¹) / ((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²))``, real modal form.

    Partial fractions in z: ``k z (z + n) / ((z + p)(z² + a1 z + a2)) = r/(z + p) + (b z + c)/(z² + a1 z + a2)``
    with ``r = k p (p − n)/(p² − a1 p + a2)``, ``b = k − r``, ``c = −r a2/p``. State 0 is the real pole
    (x ← −p x + u, output r·x); states 1, 2 the pair σ ± jω (σ = −a1/2, ω = √(a2 − a1²/4)) in the
    rotation block [[σ, ω], [−ω, σ]] with input [0, 1] and output [(c + bσ)/ω, b].
    """
    disc = a2 - 0.25 * a1 * a1
    if not disc > 0:
        raise ForeignStageError(f"path with a1={a1}, a2={a2}: the quadratic has real roots, not a resonant pair")
    if p == 0:
        raise ForeignStageError("path with p = 0: the real pole must not be at the origin")
    sig, om = -0.5 * a1, math.sqrt(disc)
    r = k * p * (p - n) / (p * p - a1 * p + a2)
    b = k - r
    c = -r * a2 / p
    A = np.array([[-p, 0.0, 0.0], [0.0, sig, om], [0.0, -om, sig]])
    B = np.array([1.0, 0.0, 1.0])
    C = np.array([r, (c + b * sig) / om, b])
    return A, B, C


def _amp_filter(order: int, bw_hz: float):
    """(F 2×2, Fb 2, Fc 2) of the amplifier's low-pass (unit DC gain), zero-order hold at Ts."""
    w = 2 * math.pi * bw_hz
    if order == 1:
        Ac, Bc, Cc = np.array([[-w, 0.0], [0.0, -1.0]]), np.array([w, 0.0]), np.array([1.0, 0.0])
    else:  # Butterworth: ω²/(s² + √2 ω s + ω²) in controllable form
        Ac = np.array([[0.0, 1.0], [-w * w, -math.sqrt(2.0) * w]])
        Bc, Cc = np.array([0.0, w * w]), np.array([1.0, 0.0])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2] = Ac * TS_S, Bc * TS_S
    E = expm(M)
    Fd, Fbd = E[:2, :2], E[:2, 2]
    if order == 1:
        Fd[1, 1], Fd[0, 1], Fd[1, 0], Fbd[1] = 0.0, 0.0, 0.0, 0.0
    return Fd, Fbd, Cc


def _mode_coefficients(f_hz, zeta):
    a1 = -2 * math.exp(-zeta * 2 * math.pi * f_hz * TS_S) * math.cos(2 * math.pi * f_hz * TS_S * math.sqrt(1 - zeta ** 2))
    a2 = math.exp(-2 * zeta * 2 * math.pi * f_hz * TS_S)
    return a1, a2


def pack(stage: ForeignStage):
    """(par float64[NPAR], ht float64[4, MMAX]) of a stage, for the compiled functions."""
    if not isinstance(stage, ForeignStage):
        raise ForeignStageError(f"expected a ForeignStage (draw_stage / parse_stage_spec), got {type(stage).__name__}")
    P = np.zeros(F.NPAR)
    eff = stage.effects
    ep = stage.effect_params
    daq, amp, hy, ch, mech, sens = stage.daq, stage.amplifier, stage.hysteresis, stage.charge, stage.mechanics, \
        stage.sensing
    bits = int(eff.get("quantization", daq["ao_bits"]))
    rng_v = daq["ao_range_v"]
    P[F.GP_AO_LSB] = 2 * rng_v / 2 ** bits
    P[F.GP_AO_CMIN], P[F.GP_AO_CMAX] = -2.0 ** (bits - 1), 2.0 ** (bits - 1) - 1
    if "quantization" in eff:
        P[F.GP_AO_DNL] = 0.3
        P[F.GP_AO_DNL_PHI] = ep["quantization"]["dnl_phase_rad"]
    ab = daq["ai_bits"]
    P[F.GP_AI_LSB] = 2 * daq["ai_range_v"] / 2 ** ab
    P[F.GP_AI_CMIN], P[F.GP_AI_CMAX] = -2.0 ** (ab - 1), 2.0 ** (ab - 1) - 1
    P[F.GP_AI_NOISE] = daq["ai_noise_v"]
    d = stage.total_delay_samples
    if d > DMAX:
        raise ForeignStageError(f"total extra delay {d} samples: at most {DMAX}")
    P[F.GP_DELAY] = d
    P[F.GP_SAME_ROW] = 1.0 if stage.ve_convention == "same_row" else 0.0
    if "cross_coupling" in eff:
        P[F.GP_KAPPA01] = eff["cross_coupling"]
        P[F.GP_KAPPA10] = 0.6 * eff["cross_coupling"]
    if "resonance" in eff:
        r = ep["resonance"]
        a1, a2 = _mode_coefficients(r["f_hz"], r["zeta"])
        sig, om = -0.5 * a1, math.sqrt(a2 - 0.25 * a1 * a1)
        # unit DC gain, strictly proper: (1 + a1 + a2) / (z² + a1 z + a2): C = [c/ω, 0] with c = 1 + a1 + a2
        P[F.GP_MODE_ON] = 1.0
        P[F.GP_MODE_A11], P[F.GP_MODE_A12], P[F.GP_MODE_A21], P[F.GP_MODE_A22] = sig, om, -om, sig
        P[F.GP_MODE_C1], P[F.GP_MODE_C2] = (1 + a1 + a2) / om, 0.0
        scale = eff["resonance"] * mech["g00"]["dc_um_per_v"]
        P[F.GP_MODE_IN0], P[F.GP_MODE_IN1] = r["in"]
        P[F.GP_MODE_OUT0], P[F.GP_MODE_OUT1] = r["out"][0] * scale, r["out"][1] * scale
    if "thermal_drift" in eff:
        P[F.GP_DRIFT_SIGMA] = eff["thermal_drift"] * 1e-3 * math.sqrt(TS_S)
    P[F.GP_DRIFT_COMMON] = ep["thermal_drift"]["common_fraction"]
    P[F.GP_LASER_RHO] = sens["laser_rho"]
    P[F.GP_TRAVEL] = mech["travel_um"]
    if "creep" in eff:
        g = eff["creep"]
        P[F.GP_CREEP_GAMMA] = g
        P[F.GP_CREEP_2B] = 2.0 * g * ep["creep"]["b_um_per_unit"]
        P[F.GP_CREEP_DECAY] = math.exp(-TS_S / ep["creep"]["tau_final_s"])
    if "sensor_nonlinearity" in eff:
        P[F.GP_CYC_A1] = eff["sensor_nonlinearity"] * 1e-3
        P[F.GP_CYC_A2] = 0.4 * eff["sensor_nonlinearity"] * 1e-3
    P[F.GP_CYC_K1] = 2 * math.pi / (WAVELENGTH_UM / 2)
    P[F.GP_CYC_K2] = 2 * math.pi / (WAVELENGTH_UM / 4)
    kind, m, ht = _table(hy)
    P[F.GP_HKIND], P[F.GP_HM] = kind, m
    for i in range(2):
        b = F.ACT + i * F.NA
        Fd, Fb, Fc = _amp_filter(amp["order"], amp["bandwidth_hz"][i])
        P[b + F.A_GAIN] = amp["gain"][i]
        P[b + F.A_F11], P[b + F.A_F12], P[b + F.A_F21], P[b + F.A_F22] = Fd[0, 0], Fd[0, 1], Fd[1, 0], Fd[1, 1]
        P[b + F.A_FB1], P[b + F.A_FB2], P[b + F.A_FC1], P[b + F.A_FC2] = Fb[0], Fb[1], Fc[0], Fc[1]
        if "amplifier_bandwidth" in eff:
            P[b + F.A_XPOLE] = 1.0 - math.exp(-2 * math.pi * eff["amplifier_bandwidth"] * TS_S)
        slews = [s for s in (amp["slew_v_per_ms"], eff.get("slew_limit", 0.0)) if s > 0]
        P[b + F.A_SLEW] = min(slews) * 1e3 * TS_S if slews else 0.0
        P[b + F.A_VMIN], P[b + F.A_VMAX] = amp["v_min_v"], amp["v_max_v"]
        if "saturation" in eff:
            P[b + F.A_VSAT] = eff["saturation"]
            P[b + F.A_SATW] = 0.15 * eff["saturation"]
        scale = 1.0 if i == 0 else hy["scale_1"]
        P[b + F.A_SLIN], P[b + F.A_SK] = hy["s_lin"], hy["sigma"] * hy["kappa"]
        P[b + F.A_SCALE], P[b + F.A_HREST] = scale, hy["h_rest"]
        if "rate_dependent_hysteresis" in eff:
            P[b + F.A_RATE] = 1.0 - math.exp(-TS_S / (eff["rate_dependent_hysteresis"] * 1e-3))
        n = ch["n_stacks"]
        P[b + F.A_NCP] = n * ch["c_p_uF_per_stack"][i]
        P[b + F.A_NTEM] = n * ch["t_em_per_stack"][i]
        P[b + F.A_CE] = ch["c_e_uF"][i]
        if "charge_leakage" in eff:
            P[b + F.A_LEAK] = TS_S / (eff["charge_leakage"] * 1e3) * 1e6  # µC per V per tick
        P[b + F.A_LASER_RES] = sens["laser_resolution_nm"][i] * 1e-3
        P[b + F.A_LASER_SIG] = sens["laser_noise_nm"][i] * 1e-3
        ph = ep["sensor_nonlinearity"]["phase_rad"]
        P[b + F.A_CYC_PHI1], P[b + F.A_CYC_PHI2] = ph[2 * i], ph[2 * i + 1]
        P[b + F.A_CYC_OFF] = P[F.GP_CYC_A1] * math.cos(ph[2 * i]) + P[F.GP_CYC_A2] * math.cos(ph[2 * i + 1])
    for j, name in enumerate(F.PATHS):
        g = mech[name]
        A, B, C = path_state_space(g["k"], g["n"], g["p"], g["a1"], g["a2"])
        o = F.MECH + j * F.PATH
        P[o:o + 9], P[o + 9:o + 12], P[o + 12:o + 15] = A.ravel(), B, C
    return P, ht


def noise_rows(seed: int, k0: int, n: int) -> np.ndarray:
    """Standard normal draws float64[n, NNOISE] of ticks k0 … k0 + n − 1 (laser A, B, AI 0, 1, drift 0, 1)."""
    out = np.empty((n, F.NNOISE))
    k = k0
    i = 0
    while i < n:
        b, off = divmod(k, NOISE_BLOCK)
        blk = np.random.default_rng([int(seed), 7, b]).standard_normal((NOISE_BLOCK, F.NNOISE))
        m = min(NOISE_BLOCK - off, n - i)
        out[i:i + m] = blk[off:off + m]
        i += m
        k += m
    return out


# ------------------------------------------------------------------------------------------
# the compiled tick


@nb.njit(cache=True)
def _convert(x, lsb, cmin, cmax):
    """Nearest code of a converter (round half up), clipped to its codes; returns (code, clipped)."""
    c = np.floor(x / lsb + 0.5)
    if c < cmin:
        return cmin, 1.0
    if c > cmax:
        return cmax, 1.0
    return c, 0.0


@nb.njit(cache=True)
def ao_convert(par, u):
    """DAQ analog output [V] for the command u [V] (with the DNL of the quantization effect)."""
    lsb = par[F.GP_AO_LSB]
    c, clip = _convert(u, lsb, par[F.GP_AO_CMIN], par[F.GP_AO_CMAX])
    dnl = par[F.GP_AO_DNL]
    if dnl != 0.0:
        return (c + dnl * math.sin(GOLDEN_RAD * c + par[F.GP_AO_DNL_PHI])) * lsb, clip
    return c * lsb, clip


@nb.njit(cache=True)
def _y_true(par, st, i):
    return st[F.SACT + i * F.NSA + F.SA_YG] + st[F.SACT + i * F.NSA + F.SA_CREEP]


@nb.njit(cache=True)
def plant_read(par, st, noise_row, out):
    """The sample at the current clock into ``out`` (float64[NRO]): laser readings [µm],
    V_e readings [V], true positions [µm], AI clip count. Does not change the state."""
    clip = 0.0
    for i in range(2):
        b = F.ACT + i * F.NA
        s = F.SACT + i * F.NSA
        y = _y_true(par, st, i)
        ys = y + st[s + F.SA_DRIFT] + par[b + F.A_LASER_SIG] * st[s + F.SA_NOISE]
        if par[F.GP_CYC_A1] != 0.0:
            ys += (par[F.GP_CYC_A1] * math.cos(par[F.GP_CYC_K1] * y + par[b + F.A_CYC_PHI1])
                   + par[F.GP_CYC_A2] * math.cos(par[F.GP_CYC_K2] * y + par[b + F.A_CYC_PHI2]) - par[b + F.A_CYC_OFF])
        res = par[b + F.A_LASER_RES]
        out[F.R_Y0M + i] = np.floor(ys / res + 0.5) * res
        lsb = par[F.GP_AI_LSB]
        c, h = _convert(st[s + F.SA_VE] + par[F.GP_AI_NOISE] * noise_row[F.N_AI0 + i], lsb, par[F.GP_AI_CMIN],
                        par[F.GP_AI_CMAX])
        out[F.R_VE0 + i] = c * lsb
        out[F.R_Y0T + i] = y
        clip += h
    out[F.R_AI_CLIP] = clip


@nb.njit(cache=True)
def _advance_sensors(par, st, noise_row):
    """The clock moved on: AR(1) laser noise and the drift random walk take this tick's draws."""
    rho = par[F.GP_LASER_RHO]
    q = math.sqrt(1.0 - rho * rho)
    for i in range(2):
        s = F.SACT + i * F.NSA
        st[s + F.SA_NOISE] = rho * st[s + F.SA_NOISE] + q * noise_row[F.N_LASER0 + i]
    sd = par[F.GP_DRIFT_SIGMA]
    if sd != 0.0:
        c = par[F.GP_DRIFT_COMMON]
        w0 = noise_row[F.N_DRIFT0]
        st[F.SACT + F.SA_DRIFT] += sd * w0
        st[F.SACT + F.NSA + F.SA_DRIFT] += sd * (c * w0 + math.sqrt(1.0 - c * c) * noise_row[F.N_DRIFT1])


@nb.njit(cache=True)
def plant_reset(par, ht, st, hs, noise_row0):
    """The stage at rest at tick 0 (outputs 0 V, every state 0, hysteresis after its reset)."""
    st[:] = 0.0
    kind, m = int(par[F.GP_HKIND]), int(par[F.GP_HM])
    for i in range(2):
        H.hyst_reset(kind, m, ht, hs[i], 0.0)
    # the stationary start of the AR(1) laser noise: n_0 = w_0
    for i in range(2):
        st[F.SACT + i * F.NSA + F.SA_NOISE] = noise_row0[F.N_LASER0 + i]


@nb.njit(cache=True)
def _delay(par, st, u0, u1):
    d = int(par[F.GP_DELAY])
    if d <= 0:
        return u0, u1
    pos = int(st[F.S_FIFO_POS])
    o0 = st[F.S_FIFO + 2 * pos]
    o1 = st[F.S_FIFO + 2 * pos + 1]
    st[F.S_FIFO + 2 * pos] = u0
    st[F.S_FIFO + 2 * pos + 1] = u1
    pos += 1
    if pos >= d:
        pos = 0
    st[F.S_FIFO_POS] = pos
    return o0, o1


@nb.njit(cache=True)
def _amplifier(par, st, i, u):
    """One tick of actuator i's amplifier for the DAQ voltage u; returns (v_amp [V], limit hit)."""
    b = F.ACT + i * F.NA
    s = F.SACT + i * F.NSA
    x1, x2 = st[s + F.SA_X1], st[s + F.SA_X2]
    w = par[b + F.A_GAIN] * u
    n1 = par[b + F.A_F11] * x1 + par[b + F.A_F12] * x2 + par[b + F.A_FB1] * w
    n2 = par[b + F.A_F21] * x1 + par[b + F.A_F22] * x2 + par[b + F.A_FB2] * w
    st[s + F.SA_X1], st[s + F.SA_X2] = n1, n2
    v = par[b + F.A_FC1] * n1 + par[b + F.A_FC2] * n2
    a = par[b + F.A_XPOLE]
    if a != 0.0:
        v = st[s + F.SA_XP] + a * (v - st[s + F.SA_XP])
        st[s + F.SA_XP] = v
    hit = 0.0
    prev = st[s + F.SA_VAMP]
    sl = par[b + F.A_SLEW]
    if sl != 0.0:
        if v - prev > sl:
            v = prev + sl
            hit = 1.0
        elif prev - v > sl:
            v = prev - sl
            hit = 1.0
    vs = par[b + F.A_VSAT]
    if vs != 0.0:
        wk = par[b + F.A_SATW]
        knee = vs - wk
        if v > knee:
            v = knee + wk * math.tanh((v - knee) / wk)
            hit = 1.0
    if v > par[b + F.A_VMAX]:
        v = par[b + F.A_VMAX]
        hit = 1.0
    elif v < par[b + F.A_VMIN]:
        v = par[b + F.A_VMIN]
        hit = 1.0
    st[s + F.SA_VAMP] = v
    return v, hit


@nb.njit(cache=True)
def _path_step(par, st, j, w):
    """Advance path j's three states with input w; returns nothing (output = C·x)."""
    o = F.MECH + j * F.PATH
    s = F.S_MECH + 3 * j
    x0, x1, x2 = st[s], st[s + 1], st[s + 2]
    st[s] = par[o] * x0 + par[o + 1] * x1 + par[o + 2] * x2 + par[o + 9] * w
    st[s + 1] = par[o + 3] * x0 + par[o + 4] * x1 + par[o + 5] * x2 + par[o + 10] * w
    st[s + 2] = par[o + 6] * x0 + par[o + 7] * x1 + par[o + 8] * x2 + par[o + 11] * w


@nb.njit(cache=True)
def _path_out(par, st, j):
    o = F.MECH + j * F.PATH + 12
    s = F.S_MECH + 3 * j
    return par[o] * st[s] + par[o + 1] * st[s + 1] + par[o + 2] * st[s + 2]


@nb.njit(cache=True)
def plant_write(par, ht, st, hs, u0_cmd, u1_cmd, noise_next, out):
    """Apply the two DAQ commands [V] and advance the plant to the next clock.

    :param noise_next: the noise row of the next tick (the sensors' AR noise and drift).
    :param out: float64[NWO] receives the tick's internal signals (W_* of the layout).
    """
    u0, c0 = ao_convert(par, u0_cmd)
    u1, c1 = ao_convert(par, u1_cmd)
    out[F.W_AO_CLIP] = c0 + c1
    out[F.W_U0Q], out[F.W_U1Q] = u0, u1
    d0, d1 = _delay(par, st, u0, u1)
    kind, m = int(par[F.GP_HKIND]), int(par[F.GP_HM])
    hits = 0.0
    for i in range(2):
        b = F.ACT + i * F.NA
        s = F.SACT + i * F.NSA
        v, hit = _amplifier(par, st, i, d0 if i == 0 else d1)
        hits += hit
        # hysteresis: the voltage loss (eqs. 3.1-3.2)
        h = H.hyst_step(kind, m, ht, hs[i], v)
        uh = par[b + F.A_SCALE] * (par[b + F.A_SLIN] * v + par[b + F.A_SK] * (h - par[b + F.A_HREST]))
        ra = par[b + F.A_RATE]
        if ra != 0.0:
            uh = st[s + F.SA_UH] + ra * (uh - st[s + F.SA_UH])
        st[s + F.SA_UH] = uh
        # charge circuit (eqs. 4.6, 4.9-4.12), closed form, with the leak's charge q
        y = _y_true(par, st, i)
        ncp, ntem, ce, q = par[b + F.A_NCP], par[b + F.A_NTEM], par[b + F.A_CE], st[s + F.SA_Q]
        ve = (ncp * (v - uh) + ntem * 0.5 * y - q) / (ce + ncp)
        up = v - uh - ve
        st[s + F.SA_VE], st[s + F.SA_UP] = ve, up
        out[F.W_VAMP0 + i], out[F.W_UH0 + i], out[F.W_UP0 + i] = v, uh, up
        out[F.W_VE0 + i], out[F.W_Q0 + i], out[F.W_YC0 + i] = ve, q, y
        st[s + F.SA_Q] = q + par[b + F.A_LEAK] * ve
    out[F.W_AMP_HIT] = hits
    # mechanics (eq. 5.14): y = G · u_p/10, the structure's inputs with the cross-coupling effect
    up0 = st[F.SACT + F.SA_UP] / REF_GAIN
    up1 = st[F.SACT + F.NSA + F.SA_UP] / REF_GAIN
    w0 = up0 + par[F.GP_KAPPA01] * up1
    w1 = up1 + par[F.GP_KAPPA10] * up0
    for j in range(4):
        _path_step(par, st, j, w0 if F.PATH_IN[j] == 0 else w1)
    yg0 = _path_out(par, st, 0) + _path_out(par, st, 1)
    yg1 = _path_out(par, st, 2) + _path_out(par, st, 3)
    if par[F.GP_MODE_ON] != 0.0:
        z1, z2 = st[F.S_MODE], st[F.S_MODE + 1]
        wm = par[F.GP_MODE_IN0] * w0 + par[F.GP_MODE_IN1] * w1
        n1 = par[F.GP_MODE_A11] * z1 + par[F.GP_MODE_A12] * z2
        n2 = par[F.GP_MODE_A21] * z1 + par[F.GP_MODE_A22] * z2 + wm
        st[F.S_MODE], st[F.S_MODE + 1] = n1, n2
        ym = par[F.GP_MODE_C1] * n1 + par[F.GP_MODE_C2] * n2
        yg0 += par[F.GP_MODE_OUT0] * ym
        yg1 += par[F.GP_MODE_OUT1] * ym
    # creep: sinh-law relaxation toward γ·y_G over this tick (exact: tanh(e/2b) decays exponentially)
    g = par[F.GP_CREEP_GAMMA]
    if g != 0.0:
        tb = par[F.GP_CREEP_2B]
        dec = par[F.GP_CREEP_DECAY]
        for i in range(2):
            s = F.SACT + i * F.NSA
            target = g * st[s + F.SA_YG]
            e = target - st[s + F.SA_CREEP]
            e = tb * math.atanh(math.tanh(e / tb) * dec)
            st[s + F.SA_CREEP] = target - e
    st[F.SACT + F.SA_YG] = yg0
    st[F.SACT + F.NSA + F.SA_YG] = yg1
    _advance_sensors(par, st, noise_next)
    st[F.S_TICK] += 1.0


@nb.njit(cache=True)
def _open_loop(par, ht, st, hs, u0, u1, noise, same_row, out, internals):
    """Whole-signal open loop: rows k = 0 … n−1 of commands [V]; ``noise`` has n + 1 rows."""
    n = u0.shape[0]
    ro = np.zeros(F.NRO)
    wo = np.zeros(F.NWO)
    for k in range(n):
        plant_read(par, st, noise[k], ro)
        out[k, 0], out[k, 1] = ro[F.R_Y0M], ro[F.R_Y1M]
        out[k, 4], out[k, 5] = ro[F.R_Y0T], ro[F.R_Y1T]
        if not same_row:
            out[k, 2], out[k, 3] = ro[F.R_VE0], ro[F.R_VE1]
        plant_write(par, ht, st, hs, u0[k], u1[k], noise[k + 1], wo)
        if same_row:  # the conversion of the state after this write, logged in this row
            plant_read(par, st, noise[k + 1], ro)
            out[k, 2], out[k, 3] = ro[F.R_VE0], ro[F.R_VE1]
        for j in range(F.NWO):
            internals[k, j] = wo[j]


OPEN_LOOP_COLUMNS = ("y0", "y1", "ve0", "ve1", "y0_true", "y1_true")
INTERNAL_COLUMNS = ("ao_clip", "amp_hit", "u0_daq", "u1_daq", "v_amp0", "v_amp1", "u_h0", "u_h1", "u_p0", "u_p1",
                    "v_e0", "v_e1", "q_leak0", "q_leak1", "y_charge0", "y_charge1")
"""Internal signals per tick (the W_* outputs of plant_write): DAQ outputs [V], amplifier
voltage, loss, effective voltage, true V_e [V], leaked charge before the tick [µC] and the
position the charge circuit used [µm]."""


def _as_commands(u, name, n=None):
    a = np.ascontiguousarray(np.asarray(u, dtype=float).ravel())
    if a.ndim != 1 or a.size == 0 or (n is not None and a.size != n):
        raise ForeignStageError(f"{name}: expected a 1-D array of DAQ commands [V]" + (f" of {n} samples" if n else ""))
    if not np.all(np.isfinite(a)):
        raise ForeignStageError(f"{name}: contains NaN or inf")
    return a


def run_open_loop(stage: ForeignStage, u0, u1=None, seed: int = 0, *, internals: bool = False) -> dict:
    """Open-loop run of a foreign stage: DAQ commands [V] per tick → sensor signals.

    :param u0, u1: commands of actuator 0 and 1 [V] (u1 None = 0 V).
    :param seed: noise seed (the same draws as :class:`ForeignPlant` with this seed).
    :param internals: also return :data:`INTERNAL_COLUMNS` (true V_e, u_h, u_p, ...).
    :returns: ``t`` [s], ``u0``, ``u1`` [V], ``y0``, ``y1`` (laser readings, µm), ``ve0``,
        ``ve1`` (V_e readings [V] in the stage's row convention), ``y0_true``, ``y1_true`` [µm].
    """
    a0 = _as_commands(u0, "u0")
    a1 = np.zeros_like(a0) if u1 is None else _as_commands(u1, "u1", a0.size)
    n = a0.size
    par, ht = pack(stage)
    st = np.zeros(F.NST)
    hs = np.zeros((2, H.MMAX))
    noise = noise_rows(seed, 0, n + 1)
    plant_reset(par, ht, st, hs, noise[0])
    out = np.zeros((n, len(OPEN_LOOP_COLUMNS)))
    inter = np.zeros((n, F.NWO))
    _open_loop(par, ht, st, hs, a0, a1, noise, stage.ve_convention == "same_row", out, inter)
    res = {"t": np.arange(n) * (1.0 / stage.sample_rate_hz), "u0": a0, "u1": a1}
    res.update({name: out[:, j].copy() for j, name in enumerate(OPEN_LOOP_COLUMNS)})
    if internals:
        res.update({name: inter[:, j].copy() for j, name in enumerate(INTERNAL_COLUMNS)})
    return res


# ------------------------------------------------------------------------------------------
# the per-tick plant


class ForeignPlant:
    """A foreign stage advanced one sample clock at a time (the semantics of ``SimPlant``).

    :param stage: a :class:`~piezo_env.foreign.stage.ForeignStage`.
    :param seed: noise seed [int ≥ 0]; may be changed before :meth:`reset` (the emulator does).
    """

    def __init__(self, stage: ForeignStage, seed: int = 0):
        self.stage = stage
        self.par, self.ht = pack(stage)
        self.seed = int(seed)
        self.same_row = stage.ve_convention == "same_row"
        self.st = np.zeros(F.NST)
        self.hs = np.zeros((2, H.MMAX))
        self.ro = np.zeros(F.NRO)
        self.wo = np.zeros(F.NWO)
        self.reset()

    def reset(self) -> None:
        """The stage at rest, clock at tick 0, noise from the current seed."""
        if isinstance(self.seed, bool) or int(self.seed) < 0:
            raise ForeignStageError(f"noise seed = {self.seed!r}: must be an integer >= 0")
        self.k = 0
        self._blk_index = -1
        self._blk = None
        plant_reset(self.par, self.ht, self.st, self.hs, self._row(0))

    def _row(self, k: int) -> np.ndarray:
        b, off = divmod(k, NOISE_BLOCK)
        if b != self._blk_index:
            self._blk = np.random.default_rng([int(self.seed), 7, b]).standard_normal((NOISE_BLOCK, F.NNOISE))
            self._blk_index = b
        return self._blk[off]

    def read(self) -> tuple[float, float, float, float]:
        """The sample at the current clock: (y0_um, y1_um, v_e0_v, v_e1_v) as the sensors read them."""
        plant_read(self.par, self.st, self._row(self.k), self.ro)
        o = self.ro
        return float(o[F.R_Y0M]), float(o[F.R_Y1M]), float(o[F.R_VE0]), float(o[F.R_VE1])

    def write(self, u0_v: float, u1_v: float) -> None:
        """Apply the DAQ outputs [V] and advance to the next clock."""
        nxt = self._row(self.k + 1).copy()
        plant_write(self.par, self.ht, self.st, self.hs, float(u0_v), float(u1_v), nxt, self.wo)
        self.k += 1

    def record_row(self, u0_v: float, u1_v: float) -> tuple[float, float, float, float]:
        """One row of an open-loop recording in the stage's V_e convention: read, write u,
        return (y0_um, y1_um, v_e0_v, v_e1_v) with V_e before the write (``next_row``) or
        after it (``same_row``)."""
        y0, y1, ve0, ve1 = self.read()
        self.write(u0_v, u1_v)
        if self.same_row:
            _, _, ve0, ve1 = self.read()
        return y0, y1, ve0, ve1

    @property
    def true_position_um(self) -> tuple[float, float]:
        """True (noise-free) y0, y1 [µm] at the current clock."""
        return float(_y_true(self.par, self.st, 0)), float(_y_true(self.par, self.st, 1))

    @property
    def last_write(self) -> dict:
        """The last write's internal signals (:data:`INTERNAL_COLUMNS`)."""
        return dict(zip(INTERNAL_COLUMNS, map(float, self.wo)))
