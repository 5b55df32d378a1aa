"""Plain-Python reference of the closed-loop tick: the readable statement of the loop equations.

This module restates, in ordinary Python (``math``, floats and lists; NumPy only to
receive the inputs and to return the recorded arrays), exactly what one stage of
:func:`piezo_env.loop.kernel.run_stage` computes.  It calls no ``@njit`` function and
does not read the packed parameter vector of the kernel: every constant is derived here
from ``sim.params`` (a :class:`~piezo_env.params.TwinParams`) with the formulas of the
physics modules.  It is used by ``tests/test_reference.py`` (the kernel must agree with it
to 1e-9 relative) and by :mod:`piezo_env.bench` (the speed-up of the kernel over it).

The arithmetic is written in the same operation order as the kernel, so the two normally
agree bit for bit, also in saturated or unstable runs where rounding differences could
grow; the test tolerance is 1e-9 relative.

Start (``Simulator.initial_state``)
    Everything at rest and zero: amplifier outputs, relaxed inputs, V_e, u_p, the 4×3
    mechanical states, the delay FIFO, the controller filters and integrators.  Each
    Preisach operator (2 plant actuators, 2 controller models) is reset to negative
    saturation at ``u_lo`` and then fed the input 0 V; the plant's output at that point,
    ``H0_i``, is subtracted from every later plant output (``u_h = 0`` at rest), the
    controller's becomes its "previous" value ``Prsh_{−1}``.

Noise
    ``sim.noise(reference.n, seed)`` — drawn for the *whole* reference, exactly as
    :meth:`Simulator.run` does (the draws are not prefix-stable in ``n``), of which the
    first ``n_ticks`` rows are used: laser A, laser B [µm], AI noise on V_e0, V_e1 [V].

One tick k (Fig. 2-15: read, compute, write, then the plant runs to the next clock)
    Units: µm for positions, V for voltages; "DAQ-referred" volts are amplifier input
    volts, ``REF_GAIN = 10`` refers piezo-side volts to the DAQ side.

    1. **Read.**  True positions from the strictly proper paths (their first state)::

           y0 = s00[0] + s10[0]        y1 = s01[0] + s11[0]

       If either is non-finite or |y| > 1e6 µm the stage stops ("diverged"): no further
       tick is recorded (the remaining rows stay 0).  Laser and DAQ input::

           y_meas = Q(y + n_laser, res)                  Q(x, q) = round(x · (1/q)) · q
           V_e,meas = Q(clip(V_e + n_ai, ±range), lsb)   lsb = 2·range / 2^bits

       ``round`` is round-half-to-even (Python's ``round``; numba's ``round`` agrees);
       each clipped input counts one ``daq_in_clip``.

    2. **Compute** (:func:`piezo_env.control.controller.controller_tick`), with the gain
       set of the schedule segment that contains k::

           yf    = β_F yf + (1 − β_F) y0_meas                       feedback filter F(z)
           e     = r_k − yf
           I     = I + Ki·e ;  u_ctrl = Kp·e + I                        PI, integrates Ki·e
           m_i   = u_ctrl + u_ff,i,k                                    per-axis feed-forward
           Δy    = y0_meas − y1_meas
           sync off:    c0 = m0, c1 = m1
           sync stage2: D = D + Di·Δy ;  c0 = m0,  c1 = m1 + (Dp·Δy + D)
           sync both:   D = D + Di·Δy ;  c0 = m0 − (Dp·Δy + D),  c1 = m1 + (Dp·Δy + D)
           master-slave: D = D + Di·Δy ; c0 = m0,  c1 = (Dp·Δy + D) + u_ff,1,k
           (with charge feedback, y0m and y1m here are K_i·V_e,i + C_i instead of the laser)
           p_i   = Prsh_i(c_i)                                       controller's Preisach model
           f1_i  = β1 f1_i + (1 − β1)·K_Ai·(p_i − p_i,prev) ;  p_i,prev = p_i
           u_cmp,i = on · f1_i ;  u_i = c_i + u_cmp,i                 on = 1 if compensation

    3. **Write.**  ``u_i,DAQ = Q(clip(u_i, ±range), lsb)`` (each clip counts one
       ``daq_out_clip``), then the optional extra delay of ``d`` samples (a FIFO that
       starts with zeros).

    4. **Plant**, per actuator i with its delayed command ``w_i``::

           v_i  = v_i + a_bw (G_amp w_i − v_i), slew-limited to ±slew_step, clipped to
                  [v_min, v_max] (each limit hit counts one ``amplifier_limit``)
           x_i  = x_i + a_relax (v_i · (1/REF_GAIN) − x_i)           input relaxation
           u_h,i = REF_GAIN · (Prsh_plant,i(x_i) − H0_i) · s_i       voltage loss

       Both plant operators use the twin's Everett function (``hysteresis.coeffs``, or
       its table); actuator 1's loss is scaled at the output, ``s_0 = 1``,
       ``s_1 = hysteresis.scale_1`` (a Preisach output is linear in its Everett function).
           V_e,i = (v_i − u_h,i + T_em2 · 0.5 y_i / c_p2) · (1 / (1 + c_e / c_p2))
           u_p,i = v_i − u_h,i − V_e,i                                charge circuit

       and the four SISO paths (transposed direct form II, b0 = 0), each with its own
       output ``s[0]`` before the update and the input ``ũ = u_p · (1/REF_GAIN)``::

           g00 ← ũ0, g10 ← ũ1 (sum: y0);   g01 ← ũ0, g11 ← ũ1 (sum: y1)
           s[0] = b1 ũ − a1 s[0] + s[1];  s[1] = b2 ũ − a2 s[0]_old + s[2];  s[2] = b3 ũ − a3 s[0]_old

    5. **Metrics.**  ``|y| > travel`` counts a travel hit; on ticks where the reference's
       mask is 1 the errors ``e_A = r − y0_meas``, ``e_B = r − y1_meas``,
       ``e_S = y0_meas − y1_meas`` enter sum, sum of squares, min and max, and
       ``u_i,DAQ²`` (before the delay) the effort.

    Recorded (names of :data:`piezo_env.layout.SIGNALS`): r, true and measured
    y, u_ctrl, u0/u1 (controller outputs before DAQ quantisation), u_cmp, v_amp, u_h,
    u_p, the measured V_e and the observer's ``u_remain = ((c_e V_e − T_em y_meas)/c_p
    + V_e) / REF_GAIN`` (eq. 6.2, one stack's c_p and T_em).

Preisach operator (:class:`TurningPointPreisach`): the turning-point stack of
:mod:`piezo_env.hysteresis.preisach`, written with Python lists: alternating dominant
extrema ``[m0 = u_lo, M1, m1, …]`` with prefix sums of the completed Everett terms, the
running input, clamping to ``[u_lo, u_hi]``, wipe-out, return to negative saturation,
and the bounded memory of ``MAXD − 1`` fixed turning points (a reversal on a full stack
merges the innermost pair).

Open-loop (``kind == "voltage"``) references are handled like :meth:`Simulator.run`:
the reference is the feed-forward ``u_ff`` of both axes, ``r = 0`` and Kp = Ki = 0, sync off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..control.gains import GainSchedule, Gains
from ..hysteresis.preisach import MAXD
from .. import layout as L

__all__ = ["reference_run", "reference_episode", "ReferenceRun", "TurningPointPreisach", "poly_everett",
           "table_everett", "quantize"]

REF_GAIN = 10.0          # piezo-side → DAQ-referred volts (docs/MODEL.md)
INV_REF_GAIN = 1.0 / REF_GAIN  # the kernel multiplies by it (no division on its dependency chain)
DIVERGE_UM = L.DIVERGE_UM   # |y| beyond this stops the stage (layout.DIVERGE_UM)


# --------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------
def quantize(x: float, q: float) -> float:
    """Nearest multiple of ``q`` (mid-tread), ties to even: ``round(x · (1/q)) · q``.

    With the reciprocal, as the kernel (``plant/sensing.py``) computes it: it differs from
    ``round(x / q)`` only when ``x / q`` is within an ulp of a tie.
    """
    t = x * (1.0 / q)
    if not math.isfinite(t):
        return t * q
    return round(t) * q


def daq(x: float, lsb: float, range_v: float) -> tuple[float, float]:
    """Clip to ±range_v, then quantise; returns (value, 1.0 if clipped)."""
    hit = 0.0
    if x > range_v - lsb:  # codes −2^(bits−1) … 2^(bits−1) − 1
        x, hit = range_v - lsb, 1.0
    elif x < -range_v:
        x, hit = -range_v, 1.0
    return quantize(x, lsb), hit


def poly_everett(q):
    """Everett function ``P(α, β) = (α − β) Σ_{i+j≤3} q_ij α^i β^j`` (coefficient order of everett.py)."""
    q0, q10, q01, q20, q11, q02, q30, q21, q12, q03 = (float(c) for c in q)

    def P(a: float, b: float) -> float:
        s = q0 + a * (q10 + a * (q20 + a * q30)) + b * (q01 + b * (q02 + b * q03)) + a * b * (q11 + a * q21 + b * q12)
        return (a - b) * s

    def R(u: float, o: float, ascending: bool) -> float:
        """+P(u, o) ascending, −P(o, u) descending, as a cubic in u (everett.everett_poly_run)."""
        if ascending:
            c0 = q0 + o * (q01 + o * (q02 + o * q03))
            c1 = q10 + o * (q11 + o * q12)
            c2 = q20 + o * q21
            c3 = q30
        else:
            c0 = q0 + o * (q10 + o * (q20 + o * q30))
            c1 = q01 + o * (q11 + o * q21)
            c2 = q02 + o * q12
            c3 = q03
        return (u - o) * ((c0 + u * c1) + (u * u) * (c2 + u * c3))

    P.run = R
    return P


def table_everett(table, u_lo: float, h: float):
    """Tabulated Everett function: bilinear in the lower triangle, linear on the diagonal half cells."""
    t = [[float(v) for v in row] for row in np.asarray(table, dtype=float)]
    n = len(t)
    top = n - 1.0
    u_lo = float(u_lo)
    h = float(h)

    def P(a: float, b: float) -> float:
        x = (a - u_lo) / h
        y = (b - u_lo) / h
        if x < 0.0:
            x = 0.0
        elif x > top:
            x = top
        if y > x:
            y = x
        if y < 0.0:
            y = 0.0
        i = min(int(x), n - 2)
        j = min(int(y), n - 2)
        fx = x - i
        fy = y - j
        if i == j:
            return t[i + 1][i] * (fx - fy)
        return (t[i][j] * (1.0 - fx) + t[i + 1][j] * fx) * (1.0 - fy) + (t[i][j + 1] * (1.0 - fx) + t[i + 1][j + 1] * fx) * fy

    return P


class TurningPointPreisach:
    """Preisach operator as a turning-point stack (semantics of hysteresis/preisach.py).

    ``ext`` holds the fixed turning points ``[m0 = u_lo, M1, m1, M2, …]``; the operator is
    ascending (the running input is a maximum candidate) when ``len(ext)`` is odd.
    ``pre[k]`` is the sum of the completed terms ``g_1 … g_k`` with ``g_j = +P(e_j, e_{j−1})``
    for a maximum ``e_j`` and ``−P(e_{j−1}, e_j)`` for a minimum, so the output is
    ``pre[-1] ± P(…)`` of the last turning point and the running input.
    """

    def __init__(self, P, u_lo: float, u_hi: float, maxd: int = MAXD):
        self.P = P
        # signed term of the running input u against the last turning point o
        self.R = getattr(P, "run", None) or (lambda u, o, asc: P(u, o) if asc else -P(o, u))
        self.u_lo = float(u_lo)
        self.u_hi = float(u_hi)
        self.cap = max(int(maxd), 3) - 1  # most fixed turning points
        self.reset()

    def reset(self) -> None:
        """Negative saturation: all relays down, output 0."""
        self.ext = [self.u_lo]
        self.pre = [0.0]
        self.run = self.u_lo

    def step(self, u: float) -> float:
        """Apply input ``u``; return the output F(u)."""
        if u != u:
            return math.nan
        u = min(max(u, self.u_lo), self.u_hi)
        ext, pre, P = self.ext, self.pre, self.P
        ascending = len(ext) % 2 == 1
        if (u < self.run) if ascending else (u > self.run):
            # reversal: the running extremum becomes a turning point (or, when the
            # stack is full, the innermost pair is forgotten)
            if len(ext) < self.cap:
                g = P(self.run, ext[-1]) if ascending else -P(ext[-1], self.run)
                pre.append(pre[-1] + g)
                ext.append(self.run)
            else:
                ext.pop()
                pre.pop()
            ascending = not ascending
        self.run = u
        if ascending:
            while len(ext) >= 3 and u >= ext[-2]:  # wipe out maxima ≤ u
                del ext[-2:]
                del pre[-2:]
            return pre[-1] + self.R(u, ext[-1], True)
        while len(ext) >= 4 and u <= ext[-2]:  # wipe out minima ≥ u
            del ext[-2:]
            del pre[-2:]
        if len(ext) == 2 and u <= ext[0]:  # back at u_lo: negative saturation
            ext.pop()
            pre.pop()
            return pre[0]
        return pre[-1] + self.R(u, ext[-1], False)


@dataclass
class ReferenceRun:
    """Result of :func:`reference_episode`.

    :param signals: recorded signals, ``{name: float64[n_ticks]}`` (layout.SIGNALS).
    :param accumulators: float64[NM] metric accumulators in the kernel's layout, so
        ``piezo_env.metrics.summarize(accumulators)`` gives the metrics dict.
    :param stop_tick: tick at which the stage stopped (n_ticks unless it diverged).
    """

    signals: dict
    accumulators: np.ndarray
    stop_tick: int


def _schedule(gains, n_ticks_total: int):
    """List of (first tick, Gains), validated like the simulator does."""
    sched = gains if isinstance(gains, GainSchedule) else GainSchedule.constant(gains)
    sched.arrays(n_ticks_total)  # same validation errors as Simulator.run
    return [(int(s), g) for s, g in zip(sched.starts, sched.gains)]


def _path(p, name: str):
    """(b1, b2, b3, a1, a2, a3) of ``k z⁻¹(1 + n z⁻¹) / ((1 + p z⁻¹)(1 + a1 z⁻¹ + a2 z⁻²))``."""
    src = "g01" if name == "g10" else name
    k = p[f"mechanics.{src}_gain"]
    if name == "g10":
        k = k * p["mechanics.g10_ratio"]
    n, pole = p[f"mechanics.{src}_zero"], p[f"mechanics.{src}_pole"]
    a1, a2 = p[f"mechanics.{src}_a1"], p[f"mechanics.{src}_a2"]
    return (k, k * n, 0.0, pole + a1, a2 + pole * a1, pole * a2)


def _effects(p, ts: float, c_p2: float, c_e: float):
    """Coefficients of the output-side effects from the ``effects.*`` parameters (the
    equations of :mod:`piezo_env.plant.effects`, written out again), or None if all are off."""
    w = [p["effects.creep_w_50ms"], p["effects.creep_w_500ms"], p["effects.creep_w_5s"]]
    if not any(w):
        w = [p["effects.creep_per_decade"]] * 3
    f, zeta = p["effects.resonance_hz"], p["effects.resonance_zeta"]
    g = a1 = a2 = 0.0
    if f > 0:   # matched poles of ω²/(s² + 2ζωs + ω²), unit DC gain
        wd = 2.0 * math.pi * f * ts
        rad = math.exp(-zeta * wd)
        a1, a2 = -2.0 * rad * math.cos(wd * math.sqrt(max(1.0 - zeta * zeta, 1e-12))), rad * rad  # ζ ≥ 1: double pole
        g = 1.0 + a1 + a2
    tau = p["effects.leak_tau_s"]
    fx = {"w": w, "a": [-math.expm1(-ts / t) for t in (0.05, 0.5, 5.0)],
          "r1": p["effects.drift_nm_per_s"] * 1e-3, "r2": p["effects.drift_nm_per_s2"] * 1e-3,
          "cyc_a": p["effects.cyclic_error_nm"] * 1e-3, "cyc_p": p["effects.cyclic_period_um"],
          "cyc_phi": p["effects.cyclic_phase_rad"], "g": g, "a1": a1, "a2": a2,
          "ga": p["effects.resonance_gain"], "gb": p["effects.resonance_gain_delayed"],
          "k_leak": (c_e + c_p2) * -math.expm1(-ts / tau) if tau > 0 else 0.0}
    on = any(w) or fx["r1"] or fx["r2"] or fx["cyc_a"] > 0 or f > 0 or tau > 0
    return fx if on else None


# --------------------------------------------------------------------------------------
# the loop
# --------------------------------------------------------------------------------------
def reference_episode(sim, reference, gains, seed=0, n_ticks=None, u_ff=None) -> ReferenceRun:
    """Run the first ``n_ticks`` ticks (default: all) of one stage in plain Python.

    :param u_ff: feed-forward [V] per tick added to each axis's command, float[n_t] (both
        actuators) or float[n_t, 2] (per actuator), as :meth:`Simulator.run`.
    """
    p = sim.params
    nt_total = reference.n
    n = nt_total if n_ticks is None else int(n_ticks)
    if not 0 <= n <= nt_total:
        raise ValueError(f"n_ticks = {n_ticks}: must be in [0, {nt_total}]")
    if abs(reference.sample_rate_hz - p["timing.sample_rate_hz"]) > 1e-9:
        raise ValueError(f"reference {reference.name} is sampled at {reference.sample_rate_hz} Hz, "
                         f"the twin at {p['timing.sample_rate_hz']} Hz")

    # ---- constants, from the physical parameters ----
    ts = 1.0 / p["timing.sample_rate_hz"]
    amp_gain, v_min, v_max = p["amplifier.gain"], p["amplifier.v_min"], p["amplifier.v_max"]
    c_p, n_par, c_e, t_em = p["charge.c_p_uF"], p["charge.n_parallel"], p["charge.c_e_uF"], p["charge.t_em"]
    c_p2, t_em2 = c_p * n_par, t_em * n_par
    c_load = c_p2 * c_e / (c_p2 + c_e)                                    # stacks in series with c_e
    bw = min(p["amplifier.bw_max_hz"], 1.0 / (2.0 * math.pi * p["amplifier.r_out_ohm"] * c_load * 1e-6))
    a_bw = 1.0 - math.exp(-2.0 * math.pi * bw * ts)
    slew_step = p["amplifier.slew_v_per_ms"] * 1e3 * ts
    tau = p["hysteresis.relax_tau_ms"] * 1e-3
    a_relax = 1.0 if tau == 0.0 else -math.expm1(-ts / tau)
    daq_range = p["sensing.daq_range_v"]
    lsb = 2.0 * daq_range / (2 ** p["sensing.daq_bits"])
    laser_res = p["sensing.laser_resolution_nm"] * 1e-3
    travel = p["mechanics.travel_um"]
    delay = int(p["timing.extra_delay_samples"])
    u_lo, u_hi = p["hysteresis.u_lo"], p["hysteresis.u_hi"]
    fb = sim.charge_feedback   # None (laser feedback) or (K0, C0, K1, C1): y_i = K_i·V_e,i + C_i
    paths = [_path(p, name) for name in ("g00", "g10", "g01", "g11")]   # y0←u0, y0←u1, y1←u0, y1←u1
    fx = _effects(p, ts, c_p2, c_e)   # output-side effects (plant/effects.py), None if all off
    # first mechanical state: b1·ũ = b1·(v − u_h − V_e)/REF_GAIN = (b1·k_q)·(v − u_h) − (b1·k_y)·y
    k_2 = 1.0 / (1.0 + c_e / c_p2)
    k_q = INV_REF_GAIN * (1.0 - k_2)
    k_y = INV_REF_GAIN * (k_2 * (t_em2 * 0.5 / c_p2))
    h_scale1 = float(p["hysteresis.scale_1"])
    folded = [(b[0] * k_q, b[0] * k_y, b[0] * k_q * (REF_GAIN if j % 2 == 0 else REF_GAIN * h_scale1))
              for j, b in enumerate(paths)]   # (kw, ky, kh) per path

    # ---- hysteresis operators ----
    # both actuators share one Everett function; actuator 1's loss is scaled at the output
    q = [float(c) for c in p["hysteresis.coeffs"]]
    plant_P = table_everett(sim.htable, u_lo, sim.h) if p["hysteresis.kind"] == "table" else poly_everett(q)
    plant = [TurningPointPreisach(plant_P, u_lo, u_hi) for i in range(2)]
    h_scale = (1.0, float(p["hysteresis.scale_1"]))
    cc = np.asarray(sim.controller_coeffs, dtype=float).reshape(2, 10)
    model = [TurningPointPreisach(poly_everett(cc[i]), u_lo, u_hi) for i in range(2)]

    # ---- start at rest ----
    H0 = [plant[i].step(0.0) for i in range(2)]
    p_prev = [model[i].step(0.0) for i in range(2)]
    mech = [[0.0, 0.0, 0.0] for _ in range(4)]
    v_amp = [0.0, 0.0]
    x_rel = [0.0, 0.0]
    v_e = [0.0, 0.0]
    u_p = [0.0, 0.0]
    fifo = [(0.0, 0.0)] * delay
    fifo_pos = 0
    lag = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]      # creep elements per path [µm]
    mode_z = [[0.0, 0.0], [0.0, 0.0]]             # extra mode: (z1, z2) per path
    r_mode = [[0.0, 0.0], [0.0, 0.0]]             # (r_k, r_(k−1)) per path
    leaked = [0.0, 0.0]                           # charge leaked from c_e [µC]
    yf = integ = sync_i = 0.0
    f1 = [0.0, 0.0]

    # ---- inputs ----
    is_voltage = reference.kind == "voltage"
    vals = [float(v) for v in np.asarray(reference.values, dtype=float)[:n]]
    r_arr = [0.0] * n if is_voltage else vals
    uff_pair = [(v, v) for v in vals] if is_voltage else [(0.0, 0.0)] * n
    if u_ff is not None:
        ff = np.asarray(u_ff, dtype=float)
        ff = np.column_stack([ff, ff]) if ff.ndim == 1 else ff
        uff_pair = [(a + float(f[0]), b + float(f[1])) for (a, b), f in zip(uff_pair, ff[:n])]
    mask = [bool(v) for v in np.asarray(reference.mask)[:n]]
    noise = sim.noise(nt_total, seed)[:n].tolist()
    sched = _schedule(gains, nt_total)
    seg = -1

    # ---- accumulators (layout.M_*) ----
    acc = [0.0] * L.NM
    for i in (L.M_MINA, L.M_MINB, L.M_MINS):
        acc[i] = math.inf
    for i in (L.M_MAXA, L.M_MAXB, L.M_MAXS):
        acc[i] = -math.inf
    rows = []
    stop = n

    for k in range(n):
        while seg + 1 < len(sched) and sched[seg + 1][0] <= k:
            seg += 1
            g: Gains = sched[seg][1]
            kp, ki = (0.0, 0.0) if is_voltage else (float(g.kp), float(g.ki))
            beta_f, beta_f1 = float(g.beta_f), float(g.beta_f1)
            k_a = (float(g.k_a0), float(g.k_a1))
            dp, di = float(g.sync_kp), float(g.sync_ki)
            on = 1.0 if g.compensation else 0.0
            mode = "off" if is_voltage else g.sync_mode
        r = r_arr[k]
        n_l0, n_l1, n_ai0, n_ai1 = noise[k]

        # 1. read
        y0 = mech[0][0] + mech[1][0]
        y1 = mech[2][0] + mech[3][0]
        if not (math.isfinite(y0) and math.isfinite(y1)) or abs(y0) > DIVERGE_UM or abs(y1) > DIVERGE_UM:
            acc[L.M_STATUS] = float(L.STATUS_DIVERGED)
            acc[L.M_STOP_TICK] = float(k)
            stop = k
            break
        yt, ys = [y0, y1], [y0, y1]
        if fx is not None:  # y_true = y + creep + drift + mode; the laser sees y_true + cyclic error
            t = k * ts
            drift = fx["r1"] * t + fx["r2"] * t * t
            for i in range(2):
                creep = 0.0
                for j in range(3):
                    lag[i][j] += fx["a"][j] * (yt[i] - lag[i][j])
                    creep += fx["w"][j] * (lag[i][j] - yt[i])
                yt[i] = yt[i] + creep + drift + (fx["ga"] * r_mode[i][0] + fx["gb"] * r_mode[i][1])
                ys[i] = yt[i] + (fx["cyc_a"] * math.cos(2.0 * math.pi * yt[i] / fx["cyc_p"] + fx["cyc_phi"])
                                 if fx["cyc_a"] > 0 else 0.0)
        y0m = quantize(ys[0] + n_l0, laser_res)
        y1m = quantize(ys[1] + n_l1, laser_res)
        ve0, hit0 = daq(v_e[0] + n_ai0, lsb, daq_range)
        ve1, hit1 = daq(v_e[1] + n_ai1, lsb, daq_range)
        acc[L.M_AI_CLIP] += hit0 + hit1

        # 2. compute
        # yf = β_F yf + (1 − β_F) y0m;  e = r − yf;  I = I + Ki·e;  u_ctrl = Kp·e + I,
        # m_i = u_ctrl + u_ff,i per axis, in the kernel's operation order (controller_core)
        yc0, yc1 = (y0m, y1m) if fb is None else (fb[0] * ve0 + fb[1], fb[2] * ve1 + fb[3])
        ff0, ff1 = uff_pair[k]
        e = (r - beta_f * yf) - (1.0 - beta_f) * yc0
        kpi = kp + ki
        m0 = (kpi * (r - beta_f * yf) + (integ + ff0)) - (kpi * (1.0 - beta_f)) * yc0
        m1 = (kpi * (r - beta_f * yf) + (integ + ff1)) - (kpi * (1.0 - beta_f)) * yc0
        u_ctrl = m0
        yf = beta_f * yf + (1.0 - beta_f) * yc0
        integ = integ + ki * e
        dy = yc0 - yc1
        if mode == "stage2" or mode == "both":
            sync_i = sync_i + di * dy
            d = dp * dy + sync_i
            c = (m0 - d, m1 + d) if mode == "both" else (m0, m1 + d)
        elif mode == "master_slave":
            sync_i = sync_i + di * dy
            c = (m0, (dp * dy + sync_i) + ff1)   # the slave: its own PI on Δy and its own feed-forward
        else:
            c = (m0, m1)
        u_cmd = [0.0, 0.0]
        u_cmp = [0.0, 0.0]
        for i in range(2):
            pi_ = model[i].step(c[i])
            kf = (1.0 - beta_f1) * k_a[i]
            u_cmp[i] = (on * kf) * pi_ + ((on * beta_f1) * f1[i] - (on * kf) * p_prev[i])
            f1[i] = beta_f1 * f1[i] + kf * (pi_ - p_prev[i])
            p_prev[i] = pi_
            u_cmd[i] = c[i] + u_cmp[i]

        # 3. write (DAQ outputs, then the optional extra delay)
        u0, clip0 = daq(u_cmd[0], lsb, daq_range)
        u1, clip1 = daq(u_cmd[1], lsb, daq_range)
        acc[L.M_AO_CLIP] += clip0 + clip1
        if delay > 0:
            w = fifo[fifo_pos]
            fifo[fifo_pos] = (u0, u1)
            fifo_pos = (fifo_pos + 1) % delay
        else:
            w = (u0, u1)

        # 4. plant: amplifier, relaxation, Preisach loss, charge circuit, mechanics
        hits = 0.0
        u_h = [0.0, 0.0]
        dh = [0.0, 0.0]
        y_mech = (y0, y1)   # the mechanics' positions (the charge circuit's strain)
        for i in range(2):
            v_prev = v_amp[i]
            v = v_prev + a_bw * (amp_gain * w[i] - v_prev)   # first-order lag
            hit = 0.0
            if slew_step > 0.0:                               # slew-rate limit
                dv = v - v_prev
                if dv > slew_step:
                    v, hit = v_prev + slew_step, 1.0
                elif dv < -slew_step:
                    v, hit = v_prev - slew_step, 1.0
            if v > v_max:                                     # output range
                v, hit = v_max, 1.0
            elif v < v_min:
                v, hit = v_min, 1.0
            hits += hit                                       # at most one hit per actuator and tick
            v_amp[i] = v
            x_rel[i] = x_rel[i] + a_relax * (v * INV_REF_GAIN - x_rel[i])
            dh[i] = plant[i].step(x_rel[i]) - H0[i]
            u_h[i] = REF_GAIN * dh[i]
            if i == 1:
                u_h[i] *= h_scale[1]
            # charge balance c_e V_e + L = c_p2 u_p + T_em2 y / 2 (L: charge leaked from c_e, 0 without a leak)
            v_e[i] = (v - u_h[i] + t_em2 * 0.5 * y_mech[i] / c_p2 - leaked[i] / c_p2) * (1.0 / (1.0 + c_e / c_p2))
            u_p[i] = v - u_h[i] - v_e[i]
        ut = (u_p[0] * INV_REF_GAIN, u_p[1] * INV_REF_GAIN)
        for j, (b1, b2, b3, a1, a2, a3) in enumerate(paths):
            s = mech[j]
            i = j % 2              # paths g00, g01 see ũ0; g10, g11 see ũ1
            u = ut[i]
            y = s[0]
            kw, kyj, k_h = folded[j]  # b1·ũ with the charge circuit substituted (kernel's order)
            s[0] = (kw * v_amp[i] + ((s[1] - a1 * y) - kyj * y_mech[i])) - k_h * dh[i]
            if fx is not None:  # −V_e's leak term: + b1 · k_2 / c_p2 / REF_GAIN · L
                s[0] += (b1 * (INV_REF_GAIN * (k_2 / c_p2))) * leaked[i]
            s[1] = b2 * u - a2 * y + s[2]
            s[2] = b3 * u - a3 * y
        if fx is not None:
            for i in range(2):
                x = ut[i]                       # the mode sees z⁻¹ũ_p: r_(k+1) = M·x − x with b0 = 0
                y_m = mode_z[i][0]
                mode_z[i] = [fx["g"] * x - fx["a1"] * y_m + mode_z[i][1], -fx["a2"] * y_m]
                r_mode[i] = [y_m - x, r_mode[i][0]]
                leaked[i] += fx["k_leak"] * v_e[i]
        acc[L.M_AMP_HIT] += hits
        acc[L.M_TICKS] += 1.0

        # 5. metrics
        if abs(yt[0]) > travel or abs(yt[1]) > travel:
            acc[L.M_TRAVEL] += 1.0
        if mask[k]:
            ea, eb, es = r - y0m, r - y1m, y0m - y1m
            acc[L.M_N] += 1.0
            for e_, s_, s2_, lo_, hi_ in ((ea, L.M_SA, L.M_SA2, L.M_MINA, L.M_MAXA),
                                          (eb, L.M_SB, L.M_SB2, L.M_MINB, L.M_MAXB),
                                          (es, L.M_SS, L.M_SS2, L.M_MINS, L.M_MAXS)):
                acc[s_] += e_
                acc[s2_] += e_ * e_
                acc[lo_] = min(acc[lo_], e_)
                acc[hi_] = max(acc[hi_], e_)
            acc[L.M_U0SQ] += u0 * u0
            acc[L.M_U1SQ] += u1 * u1

        # record
        u_rem0 = ((c_e * ve0 - t_em * y0m) / c_p + ve0) / REF_GAIN
        u_rem1 = ((c_e * ve1 - t_em * y1m) / c_p + ve1) / REF_GAIN
        rows.append((r, yt[0], yt[1], y0m, y1m, u_ctrl, u_cmd[0], u_cmd[1], u_cmp[0], u_cmp[1],
                  v_amp[0], v_amp[1], u_h[0], u_h[1], u_p[0], u_p[1], ve0, ve1, u_rem0, u_rem1))

    rec = np.zeros((n, L.NSIG))          # ticks after a divergence stay 0, as in the kernel
    if rows:
        rec[:len(rows)] = np.array(rows)
    signals = {name: rec[:, i].copy() for i, name in enumerate(L.SIGNALS)}
    return ReferenceRun(signals, np.array(acc), stop)


def reference_run(sim, reference, gains, seed=0, n_ticks=None, u_ff=None) -> dict[str, np.ndarray]:
    """Recorded signals of the first ``n_ticks`` ticks (default all), as ``Simulator.run(...).signals``.

    :param sim: a :class:`~piezo_env.simulator.Simulator` (its params, controller model
        coefficients, Everett table and :meth:`~piezo_env.simulator.Simulator.noise`).
    :param reference: a :class:`~piezo_env.references.Reference`.
    :param gains: :class:`~piezo_env.control.gains.Gains` or a
        :class:`~piezo_env.control.gains.GainSchedule`.
    :param seed: noise seed (same meaning as in :meth:`Simulator.run`).
    :param u_ff: per-tick feed-forward [V], float[n_t] or float[n_t, 2] (as :meth:`Simulator.run`).
    """
    return reference_episode(sim, reference, gains, seed, n_ticks, u_ff).signals
