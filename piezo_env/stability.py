"""Linear stability analysis of the dual-axis loop: nominal poles, margins, small-gain test.

The thesis (ch. 6.4, eqs. 6.13-6.14, Fig. 6-12) treats the hysteresis left after the
linearization as a bounded multiplicative uncertainty on each actuator and claims robust
stability by the small-gain theorem, ``‖M‖∞ = 0.847 < 1``. This module rebuilds that
analysis from the block diagram, for the exact discrete controller of
:mod:`piezo_env.control` and the twin's plant, at 5 kHz (z = e^{jωTs}).

Linear model (one 200 µs tick, the kernel's order, docs/MODEL.md)
-----------------------------------------------------------------
::

    controller  u_ctrl = C(z)·(r − F(z)·y0)            C = Kp + Ki/(1 − z⁻¹), F = (1−β)/(1−βz⁻¹)
                d      = D(z)·(y0 − y1)                D = Dp + Di/(1 − z⁻¹)
                c0 = u_ctrl − s0·d,  c1 = u_ctrl + s1·d
                  sync "off": s0 = s1 = 0 (D absent); "stage2" (Fig. 6-9): s0 = 0, s1 = 1;
                  "both" (eq. 6.13): s0 = s1 = 1
    compensator u_i = c_i + F1·K_A·(Prsh(c_k) − Prsh(c_{k−1})): the controller's model is the
                hysteretic part of the loss (no reversible slope), whose small-signal slope
                at a reversal is 0, so it adds nothing to the *linear* loop; K_A and β1 do
                not enter (what they leave is exactly the residue the uncertainty covers)
    write       a_i = z^{−d}·u_i (extra delay, 0 by default; the one-sample loop delay is
                the z⁻¹ inside G)
    actuator    ũ_p,i = ψ_i(z)·a_i − ε·y_i                               (DAQ-referred V)
    plant       y = G·ũ_p,  G = [[G00, G10], [G01, G11]],  G10 = g10_ratio·G01

Actuator ψ_i(z) in the twin's convention (default, ``psi=None``): the amplifier lag
``A(z) = a/(1 − (1−a)z⁻¹)`` (a from the load-dependent bandwidth), the relaxed input
``R(z) = a_r/(1 − (1−a_r)z⁻¹)``, the reversible loss slope q00 (× scale_1 on actuator 1)
and the charge divider of the series capacitor, κ = 1/(1 + c_p2/c_e)::

    ψ_i(z) = (gain/10)·κ·A(z)·(1 − q00·s_i·R(z)),     ψ_i(1) = κ(1 − q00·s_i) ≈ 0.331 / 0.318

and the small electromechanical back-coupling of the charge circuit, ε = T_em2·0.5/(c_p2 + c_e)/10
≈ 0.0057 V/µm (``Ĝ = (I + εG)⁻¹G``). This is the twin's exact linearization when the loss is
linear (``tests/test_stability.py`` checks it against the twin's tick, :mod:`piezo_env.loop.reference`,
which is bit-equal to the kernel, to 1e-9). With an
explicit ``psi`` (e.g. the thesis's literal 0.66) the actuator is the constant ψ of
``u_remain = ψ·u`` (ch. 6.4), without lag or back-coupling, unless ``actuator_dynamics=True``.

Uncertainty loop (Fig. 6-12, derived here)
------------------------------------------
Ch. 6.4: ``u_remain,i = (ψ + W_i Δ_i)·u_i``, ``|Δ_i| ≤ 1``, W = 0.66. Written relative to the
nominal actuator, ``ũ_p,i = ψ_i(z)·(a_i + ω_i)``, ``ω_i = Δ_i·z_i``, ``z_i = w_i·a_i`` with the
relative weight ``w_i = W_i/ψ_i``. Pull out Δ = diag(Δ0, Δ1) and close everything else. With
the loop written as ``a = −z^{−d}·K·y`` and ``y = Ĝ·Ψ·(a + ω)``, where

    K = [1; 1]·C·F·[1, 0] − [−s0; s1]·D·[1, −1]          (so that c = −K·y for r = 0)
    L_I = z^{−d}·K·Ĝ·Ψ                                   (2×2 loop broken at the actuator inputs)

one gets ``a = −L_I (a + ω)``, i.e. ``a = −(I + L_I)⁻¹ L_I ω``, and::

    M(z) = −diag(w_0, w_1)·T_I(z),    T_I = (I + L_I)⁻¹·L_I    (input complementary sensitivity)

The loop with Δ is stable for every ‖Δ‖∞ ≤ 1 if the nominal loop is stable and ‖M‖∞ < 1.
The same M follows when ω is added after ψ as in eq. 6.13 (``y = Ĝ(Ψc + ω)``, ``z = W c``):
M = −W·(I + K Ĝ Ψ)⁻¹ K Ĝ = −W Ψ⁻¹ T_I for a constant Ψ.

*Weight.* ``w_scale="relative"`` (default): ``w_i = w/psi_ref`` with psi_ref = 0.66. The thesis
read both ψ = 0.66 and W = 0.66 on its observer (eq. 6.2), which reads twice the effective
voltage (docs/MODEL.md); scaled consistently, the weight relative to the true ψ stays W/ψ =
1 (a residue as large as the whole effective voltage: "W_0Δ_0 = −ψ for a very poor
consumption", ch. 6.4). ``w_scale="absolute"``: ``w_i = w/ψ_i(1)`` (W in the units of ψ).

*A lower bound.* At z = 1 both integrators make K infinite in two independent directions
(stage2/both), so T_I(1) = I and ‖M‖∞ ≥ max w_i: with W = ψ no correct computation can give
0.847 < 1. (Physically: Δ = −1 switches the actuators off, and the integrators then sit on
the unit circle.) Without sync, K has rank 1 and M(1) = −w·[1; 1]·[G00, G10]/(G00 + G10),
σ̄ ≈ 1.09 w. The largest relative residue the small-gain test certifies is 1/‖T_I‖∞
(``max_relative_uncertainty``).

*What the printed m_ij do.* Eq. 6.13 drives both plant rows with the master command only,
``y0 = (ω0 + Ψu)(G00 + G10)``, so the sync correction ∓D·Δy never reaches the plant: the sync
loop is left open and D's integrator appears bare, e.g. ``m00 = (−D(G00+G10) − …)W0``, which
grows like Di/(1 − z⁻¹) toward DC (:func:`printed_m`). Also F is missing from the outer
denominator ``1 + C(G00+G10)Ψ``, ω0 acts through both actuators' paths, and m01, m11 carry a
C-term that eq. 6.13 does not produce (from 6.13, ∂u/∂ω1 = 0, so m01 = D(G01+G11)W0 and
m11 = −D(G01+G11)W1). In the correct M the same terms appear inside (I + L_I)⁻¹, where the
integrator is closed by the loop and T_I stays bounded.

Nominal stability: the closed-loop state matrix of the block interconnection (every
integrator, filter, lag, delay and plant state), its spectral radius; the frequency-domain
M and the loop transfer functions are computed independently by 2×2 algebra, and
:func:`simulate_linear` steps the same loop tick by tick in the kernel's order.

API: :func:`linear_loop` (the model), :func:`small_gain` (the constraint tuners call: ≈ 3 ms
without margins, ≈ 20 ms with them), :func:`small_gain_batch` (its margin for a batch of gain sets,
the same numbers, the batched tuner's constraint), :class:`FastMargin` (its margin for many gain sets at once,
≈ 0.5 ms each, the RL's penalty),
:func:`margins` (classical margins of any sampled loop), :func:`simulate_linear`,
:func:`printed_m`, :func:`thesis_table`. ``python -m piezo_env.stability`` prints the table
of docs/STABILITY.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import brentq

from .control.gains import GainError, Gains
from .layout import REF_GAIN
from .params import TwinParams, fold_effects
from .plant.amplifier import bandwidth_hz, lag_coefficient, load_capacitance_uF
from .plant.mechanics import PATHS, plant_coefficients
from .errors import PiezoLabError

__all__ = ["StabilityError", "LinearLoop", "linear_loop", "small_gain", "margins", "closed_loop_poles",
           "simulate_linear", "growth_rate", "printed_m", "ss_freqresp", "literal_params", "thesis_table",
           "THESIS_HINF", "PSI_THESIS", "uncertain_margin", "loop_curves", "margin_texts", "FastMargin",
           "small_gain_batch"]

#: the thesis's published result (ch. 6.4) and its ψ = W (ch. 6.4, 7.1)
THESIS_HINF = 0.847
PSI_THESIS = 0.66


class StabilityError(PiezoLabError, ValueError):
    """Invalid input to the stability analysis; the message names the argument."""


# ---------------------------------------------------------------------------------------
# transfer functions in z⁻¹ and their state space
# ---------------------------------------------------------------------------------------
def _tf_eval(num, den, zi):
    """num(z⁻¹)/den(z⁻¹) at the points zi = z⁻¹."""
    return np.polyval(np.asarray(num, float)[::-1], zi) / np.polyval(np.asarray(den, float)[::-1], zi)


def _tf2ss(num, den):
    """Transposed direct form II (as :func:`piezo_env.plant.mechanics.siso_update`)."""
    num = np.atleast_1d(np.asarray(num, float))
    den = np.atleast_1d(np.asarray(den, float))
    num, den = num / den[0], den / den[0]
    n = max(num.size, den.size) - 1
    if num.size < n + 1:                 # zero-padding (np.pad did this at ~4x the cost)
        num = np.concatenate([num, np.zeros(n + 1 - num.size)])
    if den.size < n + 1:
        den = np.concatenate([den, np.zeros(n + 1 - den.size)])
    b0 = num[0]
    A = np.zeros((n, n))
    if n:
        A[:, 0] = -den[1:]
        A[:-1, 1:] = np.eye(n - 1)
    B = (num[1:] - b0 * den[1:]).reshape(n, 1)
    C = np.zeros((1, n))
    if n:
        C[0, 0] = 1.0
    return A, B, C, b0


class _Diagram:
    """SISO blocks (tf in z⁻¹) whose inputs are weighted sums of block outputs and external
    inputs; :meth:`close` returns the interconnected state space (A, B, C, D)."""

    def __init__(self):
        self.blocks: list[tuple[str, np.ndarray, np.ndarray]] = []
        self.inputs: dict[str, list[tuple[float, str]]] = {}

    def add(self, name, num, den=(1.0,), inputs=()):
        self.blocks.append((name, np.atleast_1d(np.asarray(num, float)), np.atleast_1d(np.asarray(den, float))))
        self.inputs[name] = list(inputs)

    def close(self, externals, outputs):
        names = [b[0] for b in self.blocks]
        idx = {n: i for i, n in enumerate(names)}
        ext = {n: i for i, n in enumerate(externals)}
        nb = len(names)
        parts = [_tf2ss(num, den) for _, num, den in self.blocks]
        ns = [p[0].shape[0] for p in parts]
        off = np.concatenate([[0], np.cumsum(ns)])
        n = int(off[-1])
        Ab = np.zeros((n, n))
        Bb = np.zeros((n, nb))
        Cb = np.zeros((nb, n))
        Db = np.zeros(nb)
        for i, (A, B, C, d) in enumerate(parts):
            s = slice(off[i], off[i + 1])
            Ab[s, s] = A
            Bb[s, i] = B[:, 0]
            Cb[i, s] = C[0]
            Db[i] = d
        Q = np.zeros((nb, nb))
        R = np.zeros((nb, len(externals)))
        for name, srcs in self.inputs.items():
            for coef, src in srcs:
                if src in idx:
                    Q[idx[name], idx[src]] += coef
                else:
                    R[idx[name], ext[src]] += coef
        N = np.linalg.inv(np.eye(nb) - Db[:, None] * Q)   # y_b = N (C x + D R e)
        S = np.zeros((len(outputs), nb))
        for k, o in enumerate(outputs):
            S[k, idx[o]] = 1.0
        DR = Db[:, None] * R
        Acl = Ab + Bb @ Q @ N @ Cb
        Bcl = Bb @ (Q @ N @ DR + R)
        Ccl = S @ N @ Cb
        Dcl = S @ N @ DR
        return Acl, Bcl, Ccl, Dcl


def ss_freqresp(A, B, C, D, f_hz, ts):
    """C (zI − A)⁻¹ B + D at z = e^{j2πf Ts}, shape [nf, ny, nu]."""
    z = np.exp(2j * np.pi * np.atleast_1d(f_hz) * ts)
    n = A.shape[0]
    X = np.linalg.solve(z[:, None, None] * np.eye(n) - A, np.broadcast_to(B, (z.size,) + B.shape))
    return C @ X + D


# ---------------------------------------------------------------------------------------
# the linear loop
# ---------------------------------------------------------------------------------------
@dataclass
class LinearLoop:
    """The linear dual-axis loop (see the module docstring for the equations).

    :param ts: sample period [s].
    :param B, A: plant path coefficients float[4, 4] in :data:`PATHS` order (z⁻¹ powers).
    :param act_num, act_den: ψ_i(z) per axis (z⁻¹ powers).
    :param eps: back-coupling ε_i [DAQ V/µm] (ũ_p,i −= ε_i·y_i).
    :param delay: extra delay d [samples].
    :param kp, ki, beta_f, dp, di: controller gains; ``mode`` "off" / "stage2" / "both".
    :param w_rel: relative uncertainty weights w_i = W_i/ψ_i.
    :param twin: parameters of the actuator chain for :func:`simulate_linear` (None for a
        constant ψ).
    """

    ts: float
    B: np.ndarray
    A: np.ndarray
    act_num: list
    act_den: list
    eps: np.ndarray
    delay: int
    kp: float
    ki: float
    beta_f: float
    dp: float
    di: float
    mode: str
    w_rel: np.ndarray
    psi_dc: np.ndarray
    twin: dict | None = field(default=None, repr=False)

    @property
    def s0(self) -> float:
        return 1.0 if self.mode == "both" else 0.0

    @property
    def s1(self) -> float:
        return 0.0 if self.mode == "off" else 1.0

    # -- frequency responses -------------------------------------------
    def responses(self, f_hz):
        """Component responses at f: G [nf,2,2], Ĝ, Ψ [nf,2], C, F, D, z^{−d} (each [nf])."""
        f = np.atleast_1d(np.asarray(f_hz, float))
        zi = np.exp(-2j * np.pi * f * self.ts)
        g = np.stack([_tf_eval(self.B[i], self.A[i], zi) for i in range(4)])   # g00, g10, g01, g11
        G = np.empty((f.size, 2, 2), complex)
        G[:, 0, 0], G[:, 0, 1], G[:, 1, 0], G[:, 1, 1] = g
        if np.any(self.eps):
            E = np.zeros((2, 2))
            E[0, 0], E[1, 1] = self.eps
            Gh = np.linalg.solve(np.eye(2) + G @ E, G)
        else:
            Gh = G
        psi = np.stack([_tf_eval(self.act_num[i], self.act_den[i], zi) for i in range(2)], axis=1)
        C, F, D = self.controller_responses(zi)
        dl = zi ** self.delay
        return dict(G=G, Gh=Gh, psi=psi, C=C, F=F, D=D, delay=dl)

    def controller_responses(self, zi):
        """(C, F, D) at z⁻¹ = ``zi`` (each [nf]): the outer PI, the feedback filter F1, the sync PI."""
        integ = 1.0 / (1.0 - zi)
        C = self.kp + self.ki * integ
        F = (1.0 - self.beta_f) / (1.0 - self.beta_f * zi)
        D = (self.dp + self.di * integ) if self.mode != "off" else np.zeros_like(zi)
        return C, F, D

    def plant_H(self, r):
        """H = z^{−d}·Ĝ·Ψ: actuator inputs a → positions y, [nf,2,2]."""
        return r["delay"][:, None, None] * r["Gh"] * r["psi"][:, None, :]

    def controller_K(self, r):
        """K with c = −K y (r = 0), [nf,2,2]."""
        nf = r["C"].size
        K = np.zeros((nf, 2, 2), complex)
        cf = r["C"] * r["F"]
        K[:, 0, 0] = cf + self.s0 * r["D"]
        K[:, 0, 1] = -self.s0 * r["D"]
        K[:, 1, 0] = cf - self.s1 * r["D"]
        K[:, 1, 1] = self.s1 * r["D"]
        return K

    def T_input(self, f_hz):
        """Input complementary sensitivity T_I = (I + L_I)⁻¹ L_I, L_I = K·H, [nf,2,2]."""
        r = self.responses(f_hz)
        L = self.controller_K(r) @ self.plant_H(r)
        return np.linalg.solve(np.eye(2) + L, L)

    def M(self, f_hz):
        """M = −diag(w)·T_I from ω (added to the actuator inputs) to z (weighted commands)."""
        return -self.w_rel[None, :, None] * self.T_input(f_hz)

    def loop_outer(self, f_hz):
        """Outer loop broken at u_ctrl, sync loop closed: L_o = C F e0ᵀ (I − H s D lᵀ)⁻¹ H [1; 1]."""
        r = self.responses(f_hz)
        H = self.plant_H(r)
        s = np.array([-self.s0, self.s1])
        Ha = H.sum(axis=2)                                     # H [1; 1]
        Hs = H @ s                                             # H s
        lHa = Ha[:, 0] - Ha[:, 1]
        lHs = Hs[:, 0] - Hs[:, 1]
        D = r["D"]
        y0 = Ha[:, 0] + Hs[:, 0] * D * lHa / (1.0 - D * lHs)  # e0ᵀ (I − H s D lᵀ)⁻¹ H a (Sherman-Morrison)
        return r["C"] * r["F"] * y0

    def loop_sync(self, f_hz):
        """Sync loop broken at d, outer loop closed: L_s = −D lᵀ (I + H a C F e0ᵀ)⁻¹ H s."""
        if self.mode == "off":
            raise StabilityError("loop_sync: sync_mode is 'off', there is no sync loop")
        r = self.responses(f_hz)
        H = self.plant_H(r)
        s = np.array([-self.s0, self.s1])
        Ha = H.sum(axis=2)
        Hs = H @ s
        cf = r["C"] * r["F"]
        # (I + Ha cf e0ᵀ)⁻¹ Hs = Hs − Ha cf Hs[0] / (1 + cf Ha[0])
        x = Hs - Ha * (cf * Hs[:, 0] / (1.0 + cf * Ha[:, 0]))[:, None]
        return -r["D"] * (x[:, 0] - x[:, 1])

    # -- state space -----------------------------------------------------
    def diagram(self, cut: str | None = None) -> _Diagram:
        """Block diagram of the loop; ``cut="outer"`` feeds the commands from the external
        input ``v`` instead of u_ctrl, ``cut="sync"`` replaces d by ``v``."""
        dg = _Diagram()
        for i, name in enumerate(PATHS):
            src = "up0" if name in ("g00", "g01") else "up1"
            dg.add(name, self.B[i], self.A[i], [(1.0, src)])
        dg.add("y0", [1.0], inputs=[(1.0, "g00"), (1.0, "g10")])
        dg.add("y1", [1.0], inputs=[(1.0, "g01"), (1.0, "g11")])
        dg.add("F", [1.0 - self.beta_f], [1.0, -self.beta_f], [(1.0, "y0")])
        # a zero integral gain leaves the integrator state at 0 (uncontrollable): no pole at 1
        cn, cd = ([self.kp + self.ki, -self.kp], [1.0, -1.0]) if self.ki != 0.0 else ([self.kp], [1.0])
        dg.add("C", cn, cd, [(1.0, "r"), (-1.0, "F")])
        uc = "v" if cut == "outer" else "C"
        cmd0, cmd1 = [(1.0, uc)], [(1.0, uc)]
        if self.mode != "off":
            dn, dd = ([self.dp + self.di, -self.dp], [1.0, -1.0]) if self.di != 0.0 else ([self.dp], [1.0])
            dg.add("D", dn, dd, [(1.0, "y0"), (-1.0, "y1")])
            dsrc = "v" if cut == "sync" else "D"
            cmd0.append((-self.s0, dsrc))
            cmd1.append((self.s1, dsrc))
        dnum = np.zeros(self.delay + 1)
        dnum[-1] = 1.0
        for i, cmd in enumerate((cmd0, cmd1)):
            dg.add(f"c{i}", [1.0], inputs=cmd)
            dg.add(f"dl{i}", dnum, np.r_[1.0, np.zeros(self.delay)], [(1.0, f"c{i}")])
            dg.add(f"a{i}", [1.0], inputs=[(1.0, f"dl{i}"), (1.0, f"w{i}")])
            dg.add(f"z{i}", [self.w_rel[i]], inputs=[(1.0, f"dl{i}")])
            dg.add(f"psi{i}", self.act_num[i], self.act_den[i], [(1.0, f"a{i}")])
            dg.add(f"up{i}", [1.0], inputs=[(1.0, f"psi{i}"), (-self.eps[i], f"y{i}")])
        return dg

    def state_space(self, cut: str | None = None):
        """(A, B, C, D) with inputs (r, ω0, ω1, v) and outputs (y0, y1, z0, z1, u_ctrl, d)."""
        outs = ["y0", "y1", "z0", "z1", "C"] + (["D"] if self.mode != "off" else [])
        return self.diagram(cut).close(["r", "w0", "w1", "v"], outs)


def _as_gains(gains) -> Gains:
    if isinstance(gains, dict):
        return Gains.from_dict(gains)
    if not isinstance(gains, Gains):
        raise GainError(f"gains: expected a Gains or a dict, got {type(gains).__name__}")
    return Gains(**gains.as_dict())    # re-validate (a dataclass field may have been changed)


def _pair(x, name):
    try:
        v = np.broadcast_to(np.asarray(x, dtype=float), (2,)).copy()
    except (TypeError, ValueError):
        raise StabilityError(f"{name} = {x!r}: expected a number or a pair of numbers") from None
    if not np.all(np.isfinite(v)):
        raise StabilityError(f"{name} = {x!r}: must be finite")
    return v


def literal_params(base: TwinParams | None = None) -> TwinParams:
    """The thesis's plant read literally: G10 := G01 (eq. 5.23 prints G01 twice)."""
    return (base or TwinParams()).replace(mechanics__g10_ratio=1.0)


def _twin_actuator(p: TwinParams):
    ts = p.ts
    c_p2 = p["charge.c_p_uF"] * p["charge.n_parallel"]
    c_e = p["charge.c_e_uF"]
    kappa = 1.0 / (1.0 + c_p2 / c_e)
    bw = bandwidth_hz(p["amplifier.r_out_ohm"], load_capacitance_uF(p["charge.c_p_uF"], p["charge.n_parallel"], c_e),
                      p["amplifier.bw_max_hz"])
    a = lag_coefficient(bw, ts)
    tau = p["hysteresis.relax_tau_ms"] * 1e-3
    ar = 1.0 if tau == 0.0 else -math.expm1(-ts / tau)
    q00 = float(p["hysteresis.coeffs"][0])
    scale = (1.0, float(p["hysteresis.scale_1"]))
    g = p["amplifier.gain"] / REF_GAIN
    nums, dens, dc = [], [], []
    for s in scale:
        nums.append(g * kappa * a * np.array([1.0 - q00 * s * ar, -(1.0 - ar)]))
        dens.append(np.convolve([1.0, -(1.0 - a)], [1.0, -(1.0 - ar)]))
        dc.append(g * kappa * (1.0 - q00 * s))
    eps = p["charge.t_em"] * p["charge.n_parallel"] * 0.5 / (c_p2 + c_e) / REF_GAIN
    info = dict(a=a, ar=ar, kappa=kappa, q00=q00, scale=scale, gain=p["amplifier.gain"], eps=eps, bw_hz=bw)
    return nums, dens, np.array(dc), eps, info


def linear_loop(gains, params: TwinParams | None = None, psi=None, *, w: float = PSI_THESIS,
                psi_ref: float = PSI_THESIS, w_scale: str = "relative", sync_mode: str | None = None,
                extra_delay: int | None = None, plant=None, actuator_dynamics: bool | None = None) -> LinearLoop:
    """Build the :class:`LinearLoop`.

    :param gains: :class:`~piezo_env.control.gains.Gains` (or a dict); K_A, β1 and the
        compensation flag do not enter the linear loop.
    :param params: twin parameters (default :class:`TwinParams()`); :func:`literal_params`
        gives the thesis's plant with G10 := G01. The diagnosis's linear findings
        (``effects.delay_samples``, ``amplifier_bandwidth_hz``, ``relax_tau_ms``, ``g10_scale``,
        ``g01_scale``) enter as the kernel runs them (:func:`~piezo_env.params.fold_effects`);
        creep, drift, cyclic error, an extra mode and charge leakage are not in the linear loop.
    :param psi: None for the twin's actuator ψ_i(z) (amplifier lag, loss slope, charge
        divider, back-coupling), or a number / pair: the constant ψ of ch. 6.4.
    :param w: uncertainty weight W of ch. 6.4 (0.66).
    :param psi_ref: the ψ the weight refers to in ``"relative"`` mode (the thesis's 0.66).
    :param w_scale: ``"relative"`` (w_i = w/psi_ref) or ``"absolute"`` (w_i = w/ψ_i(1)).
    :param sync_mode: override ``gains.sync_mode``.
    :param extra_delay: extra delay in samples (default ``timing.extra_delay_samples``).
    :param plant: optional (B, A) float[4, 4] path coefficients replacing the params' plant.
    :param actuator_dynamics: with an explicit ``psi``, keep the twin's lag and back-coupling
        scaled to ψ_i(1) = psi (default False; ignored when ``psi`` is None).
    """
    g = _as_gains(gains)
    p = params if params is not None else TwinParams()
    if not isinstance(p, TwinParams):
        raise StabilityError(f"params: expected a TwinParams, got {type(p).__name__}")
    p = fold_effects(p)  # the diagnosis's linear findings (delay, bandwidth, τ, G scales) as the kernel runs them
    mode = g.sync_mode if sync_mode is None else sync_mode
    if mode not in ("off", "stage2", "both"):
        raise StabilityError(f"sync_mode = {mode!r}: must be 'off', 'stage2' or 'both'")
    d = p["timing.extra_delay_samples"] if extra_delay is None else extra_delay
    if isinstance(d, bool) or not isinstance(d, (int, np.integer)) or d < 0:
        raise StabilityError(f"extra_delay = {d!r}: expected a non-negative integer number of samples")
    for name, v in (("w", w), ("psi_ref", psi_ref)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
            raise StabilityError(f"{name} = {v!r}: expected a finite number")
    if w < 0 or psi_ref <= 0:
        raise StabilityError(f"w = {w}, psi_ref = {psi_ref}: need w >= 0 and psi_ref > 0")
    if w_scale not in ("relative", "absolute"):
        raise StabilityError(f"w_scale = {w_scale!r}: must be 'relative' or 'absolute'")
    if plant is None:
        B, A = plant_coefficients(p)
    else:
        B, A = (np.asarray(x, float) for x in plant)
        if B.shape != (4, 4) or A.shape != (4, 4) or not (np.all(np.isfinite(B)) and np.all(np.isfinite(A))):
            raise StabilityError("plant: expected finite (B, A), each float[4, 4] in PATHS order")
    nums, dens, dc, eps, info = _twin_actuator(p)
    twin = info
    if psi is None:
        eps_v = np.array([eps, eps])
    else:
        pv = _pair(psi, "psi")
        if np.any(pv <= 0):
            raise StabilityError(f"psi = {psi!r}: must be positive")
        if actuator_dynamics:
            k = pv / dc
            nums = [nums[i] * k[i] for i in range(2)]
            twin = dict(info, psi_scale=tuple(k))
            eps_v = np.array([eps, eps])
        else:
            nums, dens = [np.array([pv[i]]) for i in range(2)], [np.array([1.0])] * 2
            twin = None
            eps_v = np.zeros(2)
        dc = pv
    w_rel = np.full(2, w / psi_ref) if w_scale == "relative" else w / dc
    return LinearLoop(ts=p.ts, B=B, A=A, act_num=nums, act_den=dens, eps=eps_v, delay=int(d),
                      kp=float(g.kp), ki=float(g.ki), beta_f=float(g.beta_f), dp=float(g.sync_kp),
                      di=float(g.sync_ki), mode=mode, w_rel=w_rel, psi_dc=np.asarray(dc, float), twin=twin)


def closed_loop_poles(loop: LinearLoop, cut: str | None = None) -> np.ndarray:
    """Eigenvalues of the closed-loop state matrix (or of the loop cut at ``cut``)."""
    A = loop.state_space(cut)[0]
    return np.linalg.eigvals(A) if A.size else np.zeros(0)


# ---------------------------------------------------------------------------------------
# margins of a sampled loop
# ---------------------------------------------------------------------------------------
def _grid(ts, n, f_min, poles=()):
    """Log grid from f_min, linear grid up to Nyquist, and clusters around the frequencies of
    lightly damped poles (a resonance of bandwidth −ln|p|/(π Ts) Hz is resolved)."""
    fn = 0.5 / ts
    return _grid_with([np.logspace(math.log10(f_min), math.log10(fn), n // 2), np.linspace(fn / n, fn, n)],
                      ts, f_min, poles)


def margins(Lfun, ts: float, f_grid=None) -> dict:
    """Classical margins of a SISO loop L (negative feedback, closed loop 1/(1 + L)).

    :param Lfun: callable f [Hz] → L(e^{j2πf Ts}) (vectorised).
    :returns: dict with ``gain_margin`` (factor by which the gain may rise: ``1/|L|`` at the
        phase crossover with ``|L| < 1`` that is nearest, inf if none), ``gain_margin_db``,
        ``f_phase_crossover_hz``, ``gain_margin_lower`` (factor by which it may fall, from
        phase crossovers with ``|L| > 1``; 0 if none), ``phase_margin_deg`` (the smallest over
        gain crossovers), ``f_gain_crossover_hz``, and all crossings. Phase crossovers are
        the points where L is real and negative, including Nyquist (a real-coefficient L is
        real there). ``f_bandwidth_hz`` / ``phase_margin_bandwidth_deg``: the lowest gain
        crossover and its phase margin (the worst one may lie at a resonance).
    """
    fn = 0.5 / ts
    f = _grid(ts, 1000, 1e-3) if f_grid is None else np.unique(np.r_[np.asarray(f_grid, float), fn])
    L = Lfun(f)
    mag = np.abs(L)
    gcs = []
    s = np.sign(mag - 1.0)
    for i in np.flatnonzero(s[:-1] * s[1:] < 0):
        fc = brentq(lambda x: abs(Lfun(np.array([x]))[0]) - 1.0, f[i], f[i + 1], xtol=1e-10, rtol=1e-12)
        ph = math.degrees(np.angle(Lfun(np.array([fc]))[0]))
        gcs.append((float(fc), (ph + 180.0 + 180.0) % 360.0 - 180.0))
    pcs = []
    keep = f < fn * (1 - 1e-9)               # L is real at Nyquist: handled below, not twice
    f, L = f[keep], L[keep]
    im = L.imag
    si = np.sign(im)
    for i in np.flatnonzero(si[:-1] * si[1:] < 0):
        if L[i].real < 0 or L[i + 1].real < 0:
            fp = brentq(lambda x: Lfun(np.array([x]))[0].imag, f[i], f[i + 1], xtol=1e-10, rtol=1e-12)
            Lp = Lfun(np.array([fp]))[0]
            if Lp.real < 0:
                pcs.append((float(fp), float(abs(Lp))))
    if True:
        Ln = Lfun(np.array([fn]))[0]
        if Ln.real < 0:
            pcs.append((float(fn), float(abs(Ln))))
    up = [(fp, 1.0 / m) for fp, m in pcs if m < 1.0]
    down = [(fp, 1.0 / m) for fp, m in pcs if m > 1.0]
    gm = min(up, key=lambda t: t[1]) if up else (math.nan, math.inf)
    gml = max(down, key=lambda t: t[1]) if down else (math.nan, 0.0)
    pm = min(gcs, key=lambda t: t[1]) if gcs else (math.nan, math.inf)
    first = gcs[0] if gcs else (math.nan, math.inf)
    return {
        "gain_margin": gm[1], "gain_margin_db": 20 * math.log10(gm[1]) if math.isfinite(gm[1]) else math.inf,
        "f_phase_crossover_hz": gm[0], "gain_margin_lower": gml[1], "f_phase_crossover_lower_hz": gml[0],
        "phase_margin_deg": pm[1], "f_gain_crossover_hz": pm[0],
        "f_bandwidth_hz": first[0], "phase_margin_bandwidth_deg": first[1],
        "gain_crossovers": gcs, "phase_crossovers": pcs,
    }


# ---------------------------------------------------------------------------------------
# the small-gain test
# ---------------------------------------------------------------------------------------
def _sigma_max(M):
    """Largest singular value of each 2×2 matrix of M [nf, 2, 2] (closed form)."""
    fro = np.sum(np.abs(M) ** 2, axis=(1, 2))
    det = np.abs(M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0])
    return np.sqrt(0.5 * (fro + np.sqrt(np.maximum(fro * fro - 4.0 * det * det, 0.0))))


def _peak(fun, ts, n_grid, f_min, poles=()):
    f = _grid(ts, n_grid, f_min, poles)
    s = fun(f)
    k = int(np.argmax(s))
    best_f, best_s = f[k], s[k]
    lo, hi = f[max(k - 1, 0)], f[min(k + 1, f.size - 1)]
    for _ in range(3):                                   # two refinements of the bracket
        ff = np.linspace(lo, hi, 41)
        ss = fun(ff)
        j = int(np.argmax(ss))
        if ss[j] > best_s:
            best_f, best_s = ff[j], ss[j]
        lo, hi = ff[max(j - 1, 0)], ff[min(j + 1, ff.size - 1)]
    return float(best_s), float(best_f), f, s


def _certified_residue(t_peak: float) -> float:
    """1/‖T_I‖∞ of a stable loop. A loop without feedback (Kp = Ki = 0, sync off: an open-loop
    voltage run) has T_I = 0 at every frequency, so the small-gain test certifies any residue: inf."""
    return math.inf if t_peak == 0.0 else 1.0 / t_peak


def small_gain(gains, params: TwinParams | None = None, psi=None, w: float = PSI_THESIS, *,
               psi_ref: float = PSI_THESIS, w_scale: str = "relative", sync_mode: str | None = None,
               extra_delay: int | None = None, plant=None, actuator_dynamics: bool | None = None,
               n_grid: int = 600, f_min_hz: float = 1e-3, with_margins: bool = True) -> dict:
    """Nominal stability, ‖M‖∞ of the hysteresis-uncertainty loop and classical margins.

    Arguments as :func:`linear_loop`. Returns a dict:

    * ``stable`` (nominal closed loop), ``spectral_radius`` (largest ``|pole|``), ``poles``;
    * ``hinf``: ‖M‖∞ = sup σ̄(M(e^{jω})) if the nominal loop is stable, else inf;
      ``peak_sigma`` and ``f_peak_hz``: the sup over the unit circle and where it is
      (reported for unstable loops too); ``sigma_dc``: σ̄(M) at the lowest grid frequency;
    * ``robust``: stable and hinf < 1 (the small-gain certificate);
      ``max_relative_uncertainty`` = 1/‖T_I‖∞, the largest w the test certifies (inf for a
      loop without feedback, whose T_I is 0: an open-loop voltage run);
    * ``w_rel``, ``psi_dc``: the weights and DC actuator gains used;
    * ``outer`` and ``sync``: :func:`margins` of the outer loop (sync closed) and of the sync
      loop (outer closed), each with ``open_loop_unstable_poles`` (poles of the cut loop
      outside the unit circle; classical margins assume 0). ``sync`` is None without sync.

    Bad gains raise :class:`~piezo_env.control.gains.GainError`, other bad arguments
    :class:`StabilityError`.
    """
    if not (isinstance(n_grid, (int, np.integer)) and n_grid >= 50):
        raise StabilityError(f"n_grid = {n_grid!r}: expected an integer >= 50")
    if not (isinstance(f_min_hz, (int, float)) and 0 < f_min_hz < 1.0):
        raise StabilityError(f"f_min_hz = {f_min_hz!r}: expected 0 < f_min_hz < 1 Hz")
    loop = linear_loop(gains, params, psi, w=w, psi_ref=psi_ref, w_scale=w_scale, sync_mode=sync_mode,
                       extra_delay=extra_delay, plant=plant, actuator_dynamics=actuator_dynamics)
    poles = closed_loop_poles(loop)
    rho = float(np.max(np.abs(poles))) if poles.size else 0.0
    stable = rho < 1.0 - 1e-9
    t_peak, f_peak, f, s = _peak(lambda x: _sigma_max(loop.T_input(x)), loop.ts, n_grid, f_min_hz, poles)
    # σ̄(M) = σ̄(diag(w) T_I); with equal weights this is w·σ̄(T_I)
    if np.allclose(loop.w_rel, loop.w_rel[0]):
        m_peak, mf_peak, sdc = loop.w_rel[0] * t_peak, f_peak, loop.w_rel[0] * s[0]
    else:
        m_peak, mf_peak, _, sm = _peak(lambda x: _sigma_max(loop.M(x)), loop.ts, n_grid, f_min_hz, poles)
        sdc = sm[0]
    out = {
        "stable": bool(stable), "spectral_radius": rho, "poles": poles,
        "hinf": float(m_peak) if stable else math.inf, "peak_sigma": float(m_peak), "f_peak_hz": float(mf_peak),
        "sigma_dc": float(sdc), "robust": bool(stable and m_peak < 1.0),
        "max_relative_uncertainty": _certified_residue(t_peak) if stable else 0.0,
        "t_input_peak": float(t_peak), "f_t_input_peak_hz": float(f_peak),
        "w_rel": loop.w_rel.copy(), "psi_dc": loop.psi_dc.copy(), "sync_mode": loop.mode, "extra_delay": loop.delay,
        "outer": None, "sync": None,
    }
    if with_margins:
        po = closed_loop_poles(loop, "outer")
        mo = margins(loop.loop_outer, loop.ts, _grid(loop.ts, 1000, 1e-3, np.r_[po, poles]))
        mo["open_loop_unstable_poles"] = int(np.sum(np.abs(po) > 1 + 1e-9))
        out["outer"] = mo
        if loop.mode != "off":
            ps = closed_loop_poles(loop, "sync")
            ms = margins(loop.loop_sync, loop.ts, _grid(loop.ts, 1000, 1e-3, np.r_[ps, poles]))
            ms["open_loop_unstable_poles"] = int(np.sum(np.abs(ps) > 1 + 1e-9))
            out["sync"] = ms
    return out


def small_gain_batch(gains_list, params: TwinParams | None = None, *, n_grid: int = 600,
                     f_min_hz: float = 1e-3) -> dict:
    """:func:`small_gain` (``with_margins=False``, the twin's actuator, the default weight) of many gain
    sets in one batched pass: the same model, grid, peak refinement and nominal-stability test, so the
    same numbers (to the last bits of rounding: ``tests/test_stability.py`` compares it with
    :func:`small_gain` and checks that no feasibility decision at 0.2 differs), at a fraction of the
    per-call Python overhead (the tuner's constraint of a batch of trials, ``tuners.bo``).

    :param gains_list: :class:`~piezo_env.control.gains.Gains` (or dicts), any sync modes.
    :returns: ``{"margin": float[n]`` (1/‖T_I‖∞, 0 if nominally unstable, inf without feedback),
        ``"hinf": float[n]`` (‖M‖∞, inf if unstable), ``"stable": bool[n]}``.
    """
    import dataclasses

    if not (isinstance(n_grid, (int, np.integer)) and n_grid >= 50):
        raise StabilityError(f"n_grid = {n_grid!r}: expected an integer >= 50")
    if not (isinstance(f_min_hz, (int, float)) and 0 < f_min_hz < 1.0):
        raise StabilityError(f"f_min_hz = {f_min_hz!r}: expected 0 < f_min_hz < 1 Hz")
    gl = [_as_gains(g) for g in gains_list]
    n = len(gl)
    out = {"margin": np.zeros(n), "hinf": np.full(n, math.inf), "stable": np.zeros(n, bool)}
    if n == 0:
        return out
    base = linear_loop(gl[0], params)
    if not np.allclose(base.w_rel, base.w_rel[0]):   # pragma: no cover (relative weights are equal)
        raise StabilityError("small_gain_batch: unequal weights, use small_gain")
    ts, fn = base.ts, 0.5 / base.ts
    grid0 = [np.logspace(math.log10(f_min_hz), math.log10(fn), n_grid // 2), np.linspace(fn / n_grid, fn, n_grid)]
    loops = [dataclasses.replace(base, kp=float(g.kp), ki=float(g.ki), beta_f=float(g.beta_f), dp=float(g.sync_kp),
                                 di=float(g.sync_ki), mode=g.sync_mode) for g in gl]
    As = [lp.state_space()[0] for lp in loops]
    rho = np.zeros(n)
    poles = [np.zeros(0)] * n
    by_shape: dict = {}
    for i, A in enumerate(As):
        by_shape.setdefault(A.shape, []).append(i)
    for shape, idx in by_shape.items():              # one LAPACK loop per state dimension
        if shape[0] == 0:
            continue
        ev = np.linalg.eigvals(np.stack([As[i] for i in idx]))
        for j, i in enumerate(idx):
            poles[i] = ev[j]
            rho[i] = float(np.max(np.abs(ev[j])))
    grids = [_grid_with(grid0, ts, f_min_hz, poles[i]) for i in range(n)]
    for mode in sorted({lp.mode for lp in loops}):
        idx = [i for i, lp in enumerate(loops) if lp.mode == mode]

        def sig(fs, idx=idx, mode=mode, shared=False):
            """σ̄(T_I) at the frequencies fs[k] (one array per loop of idx); ``shared``: the arrays share
            most frequencies (the grids), so the gain-independent plant H is computed once per frequency."""
            lens = [f.size for f in fs]
            rep = lambda attr: np.repeat([getattr(loops[i], attr) for i in idx], lens)   # noqa: E731
            lp = dataclasses.replace(base, kp=rep("kp"), ki=rep("ki"), beta_f=rep("beta_f"), dp=rep("dp"),
                                     di=rep("di"), mode=mode)
            fa = np.concatenate(fs)
            if shared:
                uf, inv = np.unique(fa, return_inverse=True)
                H = base.plant_H(base.responses(uf))[inv]
            else:
                H = base.plant_H(base.responses(fa))
            s = _sigma_max(_t_input_with_plant(lp, fa, H))
            return np.split(s, np.cumsum(lens)[:-1])

        ss = sig([grids[i] for i in idx], shared=True)
        best_s, best_f, lo, hi = [], [], [], []
        for i, s in zip(idx, ss):
            f = grids[i]
            k = int(np.argmax(s))
            best_f.append(f[k])
            best_s.append(s[k])
            lo.append(f[max(k - 1, 0)])
            hi.append(f[min(k + 1, f.size - 1)])
        for _ in range(3):                           # the refinements of _peak
            ffs = [np.linspace(a, b, 41) for a, b in zip(lo, hi)]
            sss = sig(ffs)
            for j, (ff, s2) in enumerate(zip(ffs, sss)):
                jj = int(np.argmax(s2))
                if s2[jj] > best_s[j]:
                    best_f[j], best_s[j] = ff[jj], s2[jj]
                lo[j], hi[j] = ff[max(jj - 1, 0)], ff[min(jj + 1, ff.size - 1)]
        for j, i in enumerate(idx):
            t_peak = float(best_s[j])
            stable = rho[i] < 1.0 - 1e-9
            out["stable"][i] = stable
            out["margin"][i] = _certified_residue(t_peak) if stable else 0.0
            out["hinf"][i] = float(base.w_rel[0] * t_peak) if stable else math.inf
    return out


def _t_input_with_plant(lp: LinearLoop, f, H):
    """:meth:`LinearLoop.T_input` at f with the plant's H = z^{−d}·Ĝ·Ψ at f given (it does not depend on
    the gains): the same operations on the same numbers (``controller_responses``, then K·H)."""
    C, F, D = lp.controller_responses(np.exp(-2j * np.pi * f * lp.ts))
    L = lp.controller_K(dict(C=C, F=F, D=D)) @ H
    return np.linalg.solve(np.eye(2) + L, L)


def _grid_with(parts0, ts, f_min, poles):
    """:func:`_grid` with its log and linear parts given (``parts0``): the same frequencies."""
    fn = 0.5 / ts
    parts = list(parts0)
    for pl in np.atleast_1d(poles):
        m = abs(pl)
        if 0.8 < m < 1.25 and m != 1.0:
            fp = abs(np.angle(pl)) / (2 * math.pi * ts)
            bw = max(abs(math.log(m)) / (math.pi * ts), 1e-3)
            parts.append(fp + bw * np.linspace(-4.0, 4.0, 17))
    return np.unique(np.clip(np.concatenate(parts), f_min, fn))


class FastMargin:
    """Batched robust margin 1/‖T_I‖∞ of many gain sets [1], for the RL reward's margin penalty.

    The same quantity as :func:`small_gain`'s ``max_relative_uncertainty`` (and
    ``tuners.gaintable.compute_margins``): T_I = (I + K H)⁻¹ K H with the plant's H = z^{−d} Ĝ Ψ
    computed once (it does not depend on the gains) and K from (Kp, Ki, β_f, Dp, Di); σ̄ by the
    closed form of a 2×2 matrix, the peak over a fixed grid (``n_log`` log-spaced points from
    1 mHz plus ``n_lin`` linear ones up to Nyquist). It skips small_gain's nominal-stability
    test (closed-loop poles) and its peak refinement, so it is cheaper (~0.5 ms per gain set
    against ~4 ms) and never below the exact value on a stable loop (a sampled peak is ≤ the
    true peak): measured here, at most 0.0022 above it for margins > 0.1 (300 random gain sets
    of the BO box, ``out/rl2/fastmargin_check.py``); a nominally unstable loop can read as
    feasible (1 of 204 in that sample), which the simulation's divergence penalty and the
    RL export's exact test (``tuners.rl.export_table``) catch. ``tests/test_stability.py`` checks
    it against :func:`small_gain`. Used by ``tuners.rl`` (``ActionMap``, the held-out evaluation).

    :param params: twin parameters (None: the defaults), as :func:`linear_loop`.
    :param sync_mode: the sync law of :class:`Gains` (it sets the loop's s0, s1 and whether D acts).
    :param n_log, n_lin: grid points (log-spaced from 1 mHz, linear up to Nyquist).
    """

    def __init__(self, params=None, sync_mode: str = "stage2", n_log: int = 200, n_lin: int = 600):
        loop = linear_loop(Gains(sync_mode=sync_mode), params)
        fn = 0.5 / loop.ts
        f = np.unique(np.r_[np.logspace(-3.0, math.log10(fn), n_log), np.linspace(fn / n_lin, fn, n_lin)])
        r = loop.responses(f)
        self.H = loop.plant_H(r)                    # [nf, 2, 2], gain-independent
        self.zi = np.exp(-2j * np.pi * f * loop.ts)
        self.integ = 1.0 / (1.0 - self.zi)
        self.s0, self.s1, self.mode = loop.s0, loop.s1, loop.mode

    #: gain sets per vectorised pass: [chunk, n_freq] complex temporaries stay in cache (one pass over
    #: 4,700 sets took 4.0 s here, chunks of 256 0.45 s, with the same results)
    CHUNK = 256

    def __call__(self, kp, ki, beta_f, dp, di) -> np.ndarray:
        """Margins float[n] for gain arrays [n] (Kp, Dp V/µm; Ki, Di V/µm per tick; β_f 1)."""
        arrs = np.broadcast_arrays(*(np.atleast_1d(np.asarray(x, float)) for x in (kp, ki, beta_f, dp, di)))
        return np.concatenate([self._margins(*(a[i:i + self.CHUNK] for a in arrs))
                               for i in range(0, arrs[0].shape[0], self.CHUNK)])

    def _margins(self, kp, ki, beta_f, dp, di) -> np.ndarray:
        kp, ki, bf, dp, di = (x[:, None] for x in (kp, ki, beta_f, dp, di))
        cf = (kp + ki * self.integ) * (1.0 - bf) / (1.0 - bf * self.zi)
        D = (dp + di * self.integ) if self.mode != "off" else np.zeros_like(cf)
        H = self.H
        k00, k01, k10, k11 = cf + self.s0 * D, -self.s0 * D, cf - self.s1 * D, self.s1 * D
        l00, l01 = k00 * H[:, 0, 0] + k01 * H[:, 1, 0], k00 * H[:, 0, 1] + k01 * H[:, 1, 1]
        l10, l11 = k10 * H[:, 0, 0] + k11 * H[:, 1, 0], k10 * H[:, 0, 1] + k11 * H[:, 1, 1]
        a00, a11 = 1.0 + l00, 1.0 + l11
        det = a00 * a11 - l01 * l10
        t00, t01 = (a11 * l00 - l01 * l10) / det, (a11 * l01 - l01 * l11) / det
        t10, t11 = (a00 * l10 - l10 * l00) / det, (a00 * l11 - l10 * l01) / det
        fro = sum(t.real ** 2 + t.imag ** 2 for t in (t00, t01, t10, t11))
        dt = np.abs(t00 * t11 - t01 * t10)
        sig = np.sqrt(0.5 * (fro + np.sqrt(np.maximum(fro * fro - 4.0 * dt * dt, 0.0))))
        with np.errstate(divide="ignore", invalid="ignore"):
            out = 1.0 / np.max(sig, axis=1)
        return np.where(np.isfinite(out), out, 0.0)


def margin_texts(m: dict) -> tuple[str, str]:
    """(gain-margin text, phase-margin text) of a :func:`margins` result, each with the frequency it
    is read at (phase crossover for GM, gain crossover for PM): what ``piezo-lab stability`` prints
    and its Bode plot shows."""
    gm, pm = m["gain_margin"], m["phase_margin_deg"]
    if math.isfinite(gm):
        gt = f"GM {gm:.2f} ({m['gain_margin_db']:.1f} dB) at the phase crossover {m['f_phase_crossover_hz']:.0f} Hz"
    else:
        gt = "GM ∞ (no phase crossover with |L| < 1)"
    if math.isfinite(pm):
        fc = m["f_gain_crossover_hz"]
        pt = f"PM {pm:.1f}° at the gain crossover {fc:.1f} Hz" if fc < 100 else \
            f"PM {pm:.1f}° at the gain crossover {fc:.0f} Hz"
    else:
        pt = "PM ∞ (no gain crossover)"
    return gt, pt


def loop_curves(loop: LinearLoop, res: dict, n_points: int = 2000, f_min_hz: float = 0.1) -> dict:
    """Frequency responses behind :func:`small_gain`'s figures, for the Bode and σ̄(M) plots
    (:func:`piezo_env.plots.stability_plots`).

    :param loop: the :class:`LinearLoop` that ``res`` was computed for (:func:`linear_loop` with
        the same arguments as :func:`small_gain`).
    :param res: :func:`small_gain`'s result (with margins for the loop curves).
    :returns: ``f_hz`` (a log grid from ``f_min_hz`` to Nyquist, the clusters of :func:`small_gain`
        around lightly damped closed-loop poles, and every margin and peak frequency exactly, so that
        each marker lies on its curve), ``outer`` and ``sync`` (L(e^{j2πf Ts}) of each broken loop; sync
        None without sync) and ``sigma_m`` (σ̄(M) at each frequency).
    """
    fn = 0.5 / loop.ts
    poles = res.get("poles", ())
    extra = [res["f_peak_hz"]]
    for key in ("outer", "sync"):
        m = res.get(key)
        if m:
            extra += [f for f, _ in m["gain_crossovers"]] + [f for f, _ in m["phase_crossovers"]]
    f_min_hz = min([f_min_hz] + [f for f in extra if 0 < f < f_min_hz])   # a marker below f_min stays in view
    f = np.r_[np.logspace(math.log10(f_min_hz), math.log10(fn), n_points), _grid(loop.ts, n_points, f_min_hz, poles),
              np.asarray(extra, float)]
    f = np.unique(f[np.isfinite(f) & (f >= f_min_hz) & (f <= fn)])
    return {"f_hz": f, "outer": loop.loop_outer(f), "sync": loop.loop_sync(f) if loop.mode != "off" else None,
            "sigma_m": _sigma_max(loop.M(f))}


def uncertain_margin(gains, params: TwinParams | None = None, *, delay_samples: int = 0,
                     gain_rel: float = 0.0) -> dict:
    """The robust margin that holds for every plant of an uncertainty set: the smallest
    ``max_relative_uncertainty`` (1/‖T_I‖∞, 0 when nominally unstable) of :func:`small_gain` over

    * 0 … ``delay_samples`` extra samples of loop delay beyond the twin's own
      (``timing.extra_delay_samples``; a DAQ whose V_e/laser row convention or pacing adds a tick), and
    * the plant's gain G scaled by 1 − ``gain_rel``, 1 and 1 + ``gain_rel`` (identification error of
      G's gains; all four paths together).

    :returns: ``{"margin", "worst": {"extra_delay", "gain_scale"}, "grid": [...]}``; with
        ``delay_samples = 0`` and ``gain_rel = 0`` the margin is :func:`small_gain`'s.
    """
    if isinstance(delay_samples, bool) or not isinstance(delay_samples, (int, np.integer)) or not 0 <= delay_samples <= 8:
        raise StabilityError(f"delay_samples = {delay_samples!r}: expected an integer 0-8 (extra samples of loop delay)")
    if isinstance(gain_rel, bool) or not isinstance(gain_rel, (int, float)) or not (0.0 <= gain_rel < 1.0):
        raise StabilityError(f"gain_rel = {gain_rel!r}: expected a fraction in [0, 1) (relative plant-gain uncertainty)")
    p = fold_effects(params if params is not None else TwinParams())
    d0 = int(p["timing.extra_delay_samples"])
    B, A = plant_coefficients(p)
    scales = (1.0,) if gain_rel == 0 else (1.0 - gain_rel, 1.0, 1.0 + gain_rel)
    grid, worst = [], None
    for d in range(d0, d0 + int(delay_samples) + 1):
        for sc in scales:
            r = small_gain(gains, p, extra_delay=d, plant=(B * sc, A), with_margins=False)
            m = float(r["max_relative_uncertainty"])
            grid.append({"extra_delay": d, "gain_scale": sc, "margin": m})
            if worst is None or m < worst["margin"]:
                worst = grid[-1]
    return {"margin": worst["margin"], "worst": {"extra_delay": worst["extra_delay"], "gain_scale": worst["gain_scale"]},
            "grid": grid}


# ---------------------------------------------------------------------------------------
# the printed eq. 6.14, and the time-domain check
# ---------------------------------------------------------------------------------------
def printed_m(loop: LinearLoop, f_hz, include_f: bool = False) -> np.ndarray:
    """The m_ij of eq. 6.14 evaluated as printed, [nf, 2, 2] (W0 = W1 = w_rel·ψ, Ψ = ψ of
    axis 0, P0 = G00 + G10, P1 = G01 + G11). ``include_f`` puts the omitted F into the outer
    denominator and numerator. Its σ̄ grows like Di/(1 − z⁻¹) toward DC. D is the loop's sync
    PI (zero for a loop built with sync_mode "off"); the plant rows are lumped as printed."""
    r = loop.responses(f_hz)
    G = r["G"]
    P0 = G[:, 0, 0] + G[:, 0, 1]
    P1 = G[:, 1, 0] + G[:, 1, 1]
    psi = loop.psi_dc[0]
    W0, W1 = loop.w_rel * loop.psi_dc
    C = r["C"] * (r["F"] if include_f else 1.0)
    D = r["D"]
    den = 1.0 + C * P0 * psi
    M = np.empty((P0.size, 2, 2), complex)
    M[:, 0, 0] = (-D * P0 - C * P0 * ((P1 - P0) * psi * D + 1.0) / den) * W0
    M[:, 0, 1] = (D * P1 - C * P0 * ((P1 - P0) * psi * D + 1.0) / den) * W1
    M[:, 1, 0] = (D * P0 - C * P0 * ((P0 - P1) * psi * D + 1.0) / den) * W0
    M[:, 1, 1] = (-D * P1 - C * P0 * ((P0 - P1) * psi * D + 1.0) / den) * W1
    return M


def simulate_linear(loop: LinearLoop, n_ticks: int, r=None, omega=None) -> dict:
    """Step the linear loop tick by tick in the kernel's order (read, F, PI, sync, write,
    delay, actuator, plant), independently of the state-space and frequency algebra.

    :param r: reference [µm], array of n_ticks (default 0).
    :param omega: float[n_ticks, 2] perturbations added to the actuator inputs (default 0).
    :returns: dict of arrays y0, y1, u_ctrl, c0, c1, z0, z1 (z_i = w_i · delayed command).
    """
    n = int(n_ticks)
    r = np.zeros(n) if r is None else np.asarray(r, float)
    om = np.zeros((n, 2)) if omega is None else np.asarray(omega, float)
    mech = [[0.0, 0.0, 0.0] for _ in range(4)]
    b = [loop.B[i] / loop.A[i][0] for i in range(4)]
    a = [loop.A[i] / loop.A[i][0] for i in range(4)]
    tw = loop.twin
    v = [0.0, 0.0]
    x = [0.0, 0.0]
    fifo = [(0.0, 0.0)] * loop.delay
    pos = 0
    yf = integ = sint = 0.0
    s0, s1 = loop.s0, loop.s1
    keys = ("y0", "y1", "u_ctrl", "c0", "c1", "z0", "z1")
    rec = {k: np.zeros(n) for k in keys}
    for k in range(n):
        y0 = mech[0][0] + mech[1][0]
        y1 = mech[2][0] + mech[3][0]
        yf = loop.beta_f * yf + (1.0 - loop.beta_f) * y0
        e = r[k] - yf
        integ += loop.ki * e
        uc = loop.kp * e + integ
        c0 = c1 = uc
        if loop.mode != "off":
            dy = y0 - y1
            sint += loop.di * dy
            dd = loop.dp * dy + sint
            c0, c1 = uc - s0 * dd, uc + s1 * dd
        if loop.delay:
            w0, w1 = fifo[pos]
            fifo[pos] = (c0, c1)
            pos = (pos + 1) % loop.delay
        else:
            w0, w1 = c0, c1
        ain = (w0 + om[k, 0], w1 + om[k, 1])
        ys = (y0, y1)
        up = [0.0, 0.0]
        for i in range(2):
            if tw is None:
                up[i] = loop.act_num[i][0] * ain[i]
            else:
                ksc = tw.get("psi_scale", (1.0, 1.0))[i]
                v[i] = v[i] + tw["a"] * (tw["gain"] * ain[i] - v[i])
                x[i] = x[i] + tw["ar"] * (v[i] / REF_GAIN - x[i])
                u_h = REF_GAIN * tw["q00"] * x[i] * tw["scale"][i]
                up[i] = ksc * tw["kappa"] * (v[i] - u_h) / REF_GAIN - loop.eps[i] * ys[i]
        for j, src in enumerate((0, 1, 0, 1)):
            s, bb, aa, u = mech[j], b[j], a[j], up[src]
            yo = s[0]
            s[0] = bb[1] * u - aa[1] * yo + s[1]
            s[1] = bb[2] * u - aa[2] * yo + s[2]
            s[2] = bb[3] * u - aa[3] * yo
        for kk, val in zip(keys, (y0, y1, uc, c0, c1, loop.w_rel[0] * w0, loop.w_rel[1] * w1)):
            rec[kk][k] = val
    return rec


def growth_rate(y, window: int = 200) -> float:
    """Spectral radius estimated from a free response: (peak of the last window / peak of
    the window before)^(1/window)."""
    y = np.abs(np.asarray(y, float))
    a = np.max(y[-2 * window:-window])
    b = np.max(y[-window:])
    if a == 0.0:
        return 0.0
    return float((b / a) ** (1.0 / window))


# ---------------------------------------------------------------------------------------
# the thesis's gains
# ---------------------------------------------------------------------------------------
def thesis_table(sync_modes=("stage2", "both", "off")) -> list[dict]:
    """‖M‖∞ for the published gains (Table 7-1 rows; K_A and β1 do not enter) in the
    literal reading (ψ = 0.66 constant, G10 := G01) and in the twin's convention."""
    from .control.gains import Gains as _G
    rows = []
    table = {30.0: (0.963, 13.6, 13.5), 60.0: (0.9518, 8.5, 8.3), 100.0: (0.8, 6.1, 5.8)}
    readings = {
        "literal (ψ = 0.66, G10 := G01)": dict(params=literal_params(), psi=PSI_THESIS),
        "literal ψ = 0.66, twin plant (G10 = 1.23 G01)": dict(params=TwinParams(), psi=PSI_THESIS),
        "twin (true ψ(z), W/ψ = 1)": dict(params=TwinParams(), psi=None),
    }
    for label, kw in readings.items():
        for mode in sync_modes:
            for fr, (b1, ka0, ka1) in table.items():
                g = _G(kp=0.9, ki=0.215, beta_f=0.8, k_a0=ka0, k_a1=ka1, beta_f1=b1, sync_kp=0.21, sync_ki=0.02,
                       sync_mode=mode)
                res = small_gain(g, kw["params"], kw["psi"])
                rows.append(dict(reading=label, sync_mode=mode, row_hz=fr, **{k: res[k] for k in (
                    "stable", "spectral_radius", "hinf", "peak_sigma", "f_peak_hz", "sigma_dc", "robust",
                    "max_relative_uncertainty")}, outer=res["outer"], sync=res["sync"]))
    return rows


def _fmt(x, nd=3):
    return "∞" if x == math.inf else ("–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}")


def print_thesis_table() -> None:
    """Print the Markdown table of docs/STABILITY.md (``piezo-lab stability --thesis-table``)."""
    print("| reading | sync | Table 7-1 row | stable | max |pole| | ‖M‖∞ | peak σ̄ (at Hz) | 1/‖T_I‖∞ | "
          "outer GM / PM (f_c) | sync GM / PM (f_c) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in thesis_table():
        o, s = row["outer"], row["sync"]
        om = f"{_fmt(o['gain_margin'], 2)} / {_fmt(o['phase_margin_deg'], 1)}° ({_fmt(o['f_gain_crossover_hz'], 0)} Hz)"
        sm = "–" if s is None else (f"{_fmt(s['gain_margin'], 2)} / {_fmt(s['phase_margin_deg'], 1)}° "
                                    f"({_fmt(s['f_gain_crossover_hz'], 1)} Hz)")
        print(f"| {row['reading']} | {row['sync_mode']} | {row['row_hz']:.0f} Hz | {row['stable']} | "
              f"{row['spectral_radius']:.4f} | {_fmt(row['hinf'])} | {row['peak_sigma']:.3f} ({row['f_peak_hz']:.1f}) | "
              f"{_fmt(row['max_relative_uncertainty'])} | {om} | {sm} |")


if __name__ == "__main__":  # pragma: no cover
    print_thesis_table()
