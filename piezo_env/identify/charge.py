"""Electromechanical ratio T_em from a slow ramp (thesis ch. 4.2.2 and 4.3.2, eqs. 4.4-4.12).

Derivation for ``n`` identical stacks in parallel (eq. 4.10: ``T_em2 = n T_em``,
``c_p2 = n c_p``; the thesis has n = 2). Each stack generates the force
``F = T_em u_p`` against its stiffness Γ (eq. 4.4), so ``T_em u_p = Γ Δ_p`` and
``u_p = Γ Δ_p / T_em``. The charge through the branch (eqs. 4.6, 4.11) is::

    q = c_e V_e = n c_p u_p + n T_em Δ_p = n c_p Γ Δ_p / T_em + n T_em Δ_p.

Divide by ``n Δ_p`` and multiply by ``T_em``::

    T_em² − (q / (n Δ_p)) · T_em + Γ c_p = 0                      (eq. 4.12 for n = 2)

On a slow ramp (no inertia or damping, ch. 4.3.2) ``q / (n Δ_p)`` is a constant ``s``,
estimated by least squares through the origin, ``s = Σ q·nΔ_p / Σ (nΔ_p)²``, with
``Δ_p = y/2`` (eq. 4.1) from the laser. The two roots ``T = (s ± √(s² − 4Γc_p))/2``
multiply to ``Γ c_p``: the thesis finds 4.95 and 32.81 (Γ = 90.2 N/µm, c_p = 1.8 µF).

Root choice (Fig. 4-9/4-10). Each root gives an effective voltage
``u_p = (c_e V_e − n T Δ_p)/(n c_p)`` (eq. 4.8 with eq. 4.11) and a loss
``u_h = u_amp − u_p − V_e`` (eq. 4.9, ``u_amp = gain · u`` the amplifier's output). A
root is *admissible* when both increase with the command on the rising ramp: a positive
least-squares slope against u **and** a positive local slope in at least
``monotone_threshold`` (95 %) of ``n_blocks`` consecutive blocks, which is how the curves
of Fig. 4-9/4-10 are judged by eye. Exactly one admissible root is kept (the thesis's
case: 32.81 fails). If both are admissible, the one whose u_p is better conditioned is
kept: ``u_p ∝ s − T`` is the difference of the charge term and ``T Δ_p``, so a charge
error is amplified by ``s/(s − T)`` (1.15 for 4.95, 7.6 for 32.81 in the thesis); this is
always the smaller root, and it is the mechanism that makes the larger root's u_p bend
the wrong way on real data. ``TemResult.rule`` says which case applied. No admissible
root, or no real root, raises :class:`TemError`.

Note on the twin: its statics come from G (eq. 5.20: ``y = G(1) u_p/10``), so it
implies ``Γ = T_em · 2·10 / G(1)`` = 35.7 N/µm with one axis driven
(:func:`twin_equivalent_gamma`), not the ANSYS 90.2 N/µm; with Γ = 90.2 a twin ramp has
``s ≈ 18 < 2√(Γ c_p) = 25.5`` and eq. 4.12 has no real root (the thesis's stage has
s = 37.8). Identify the twin with the Γ it implies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..layout import REF_GAIN
from ..plant.mechanics import dc_gains, plant_coefficients
from .common import InputDataError, TemError, as_signal

__all__ = ["TemResult", "estimate_t_em", "twin_equivalent_gamma", "tem_roots"]


@dataclass
class TemResult:
    """Result of :func:`estimate_t_em`.

    :ivar t_em: the kept root [µC/µm = N/V] (one stack).
    :ivar roots: both roots of eq. 4.12, ascending.
    :ivar q_over_n_dp: least-squares ``s = q/(n Δ_p)`` [µC/µm].
    :ivar fit_rms_uC: RMS residual of ``q ≈ s · nΔ_p`` [µC].
    :ivar slopes: per root, (du_p/du, du_h/du) on the rising ramp [piezo-side V per DAQ V].
    :ivar monotone: per root, (fraction of blocks where u_p rises, same for u_h).
    :ivar admissible: per root, whether both curves increase (the Fig. 4-9/4-10 test).
    :ivar amplification: per root, the charge-error amplification ``s/(s − T)`` of u_p.
    :ivar rule: ``"unique"`` (one admissible root) or ``"conditioning"`` (both admissible,
        the smaller root kept).
    :ivar n_samples: samples of the rising ramp used.
    """

    t_em: float
    roots: tuple[float, float]
    q_over_n_dp: float
    fit_rms_uC: float
    slopes: tuple[tuple[float, float], tuple[float, float]]
    monotone: tuple[tuple[float, float], tuple[float, float]]
    admissible: tuple[bool, bool]
    amplification: tuple[float, float]
    rule: str
    n_samples: int
    notes: list[str] = field(default_factory=list)


def tem_roots(s: float, gamma_n_per_um: float, c_p_uF: float) -> tuple[float, float]:
    """Roots of ``T² − s T + Γ c_p = 0`` (eq. 4.12), ascending; :class:`TemError` if complex."""
    disc = s * s - 4.0 * gamma_n_per_um * c_p_uF
    if not disc >= 0.0:
        raise TemError(
            f"eq. 4.12 has no real root: (q/(nΔ_p))² = {s * s:.4g} < 4Γc_p = {4 * gamma_n_per_um * c_p_uF:.4g} "
            f"(q/(nΔ_p) = {s:.4g} µC/µm, Γ = {gamma_n_per_um:g} N/µm, c_p = {c_p_uF:g} µF). Γ is inconsistent "
            f"with this recording: it needs Γ <= {s * s / (4 * c_p_uF):.4g} N/µm (for the twin use "
            f"twin_equivalent_gamma(params))")
    r = math.sqrt(disc)
    return (0.5 * (s - r), 0.5 * (s + r))


def _slope(x: np.ndarray, y: np.ndarray) -> float:
    xc = x - x.mean()
    d = float(np.dot(xc, xc))
    return float(np.dot(xc, y - y.mean()) / d) if d > 0 else 0.0


def estimate_t_em(u_v, y_um, v_e, c_e_uF: float, c_p_uF: float, gamma_n_per_um: float, n_parallel: int = 2,
                  *, gain: float = 10.0, lag: int = 1, n_blocks: int = 20,
                  monotone_threshold: float = 0.95) -> TemResult:
    """T_em from a slow-ramp recording (eq. 4.12, root choice of Fig. 4-9/4-10; module doc).

    :param u_v: DAQ command [V] per tick (a slow ramp from rest; only the part up to its
        first maximum is used).
    :param y_um: laser reading of the same axis [µm].
    :param v_e: V_e reading of the same axis [V].
    :param c_e_uF, c_p_uF: external capacitor and one stack's capacitance [µF].
    :param gamma_n_per_um: stiffness Γ between the stack force and Δ_p [N/µm].
    :param n_parallel: stacks in parallel per actuator (eq. 4.10).
    :param gain: amplifier gain; ``u_amp = gain · u`` [piezo-side V].
    :param lag: ticks between a write and the reading that reflects it (Fig. 2-15: 1).
    :raises InputDataError: NaN/inf, unequal lengths, non-positive constants, no ramp.
    :raises TemError: no real root, or neither root passes the monotonicity test.
    """
    u = as_signal(u_v, "u_v", min_len=lag + 10)
    y = as_signal(y_um, "y_um", u.size)
    ve = as_signal(v_e, "v_e", u.size)
    for name, v in (("c_e_uF", c_e_uF), ("c_p_uF", c_p_uF), ("gamma_n_per_um", gamma_n_per_um), ("gain", gain)):
        if not (isinstance(v, (int, float, np.floating, np.integer)) and math.isfinite(v) and v > 0):
            raise InputDataError(f"{name} = {v!r}: must be a positive number")
    if int(n_parallel) != n_parallel or n_parallel < 1:
        raise InputDataError(f"n_parallel = {n_parallel!r}: must be a positive integer")
    n = u.size - lag
    u_in, ve, y = u[:n], ve[lag:lag + n], y[lag:lag + n]
    top = int(np.argmax(u_in))
    if top < max(2 * n_blocks, 10) or u_in[top] - u_in[0] <= 0:
        raise InputDataError(f"no rising ramp: the command peaks at sample {top} "
                             f"(need at least {max(2 * n_blocks, 10)} rising samples)")
    u_in, ve, y = u_in[: top + 1], ve[: top + 1], y[: top + 1]
    q = c_e_uF * ve                      # µC
    x = n_parallel * 0.5 * y             # n Δ_p [µm]
    xx = float(np.dot(x, x))
    if not xx > 0:
        raise InputDataError("the displacement is zero over the ramp: nothing to fit")
    s = float(np.dot(q, x) / xx)         # q/(nΔ_p) by least squares
    fit_rms = float(np.sqrt(np.mean((q - s * x) ** 2)))
    roots = tem_roots(s, gamma_n_per_um, c_p_uF)
    u_amp = gain * u_in
    blocks = np.array_split(np.arange(u_in.size), n_blocks)
    slopes, mono, adm, amp = [], [], [], []
    for t in roots:
        up = (q - t * x) / (n_parallel * c_p_uF)
        uh = u_amp - up - ve
        sp, sh = _slope(u_in, up), _slope(u_in, uh)
        fp = float(np.mean([_slope(u_in[b], up[b]) > 0 for b in blocks]))
        fh = float(np.mean([_slope(u_in[b], uh[b]) > 0 for b in blocks]))
        slopes.append((sp, sh))
        mono.append((fp, fh))
        adm.append(bool(sp > 0 and sh > 0 and fp >= monotone_threshold and fh >= monotone_threshold))
        amp.append(s / (s - t) if s != t else math.inf)
    notes = []
    if adm[0] and adm[1]:
        k, rule = 0, "conditioning"
        notes.append(f"both roots give rising u_p and u_h; kept the smaller root, whose u_p amplifies charge "
                     f"errors {amp[0]:.3g}x instead of {amp[1]:.3g}x")
    elif adm[0] or adm[1]:
        k, rule = (0 if adm[0] else 1), "unique"
    else:
        raise TemError(f"neither root of eq. 4.12 ({roots[0]:.4g}, {roots[1]:.4g}) gives an increasing u_p and u_h "
                       f"(slopes {slopes}, monotone fractions {mono}): check Γ, c_p, c_e and the ramp")
    return TemResult(roots[k], roots, s, fit_rms, tuple(slopes), tuple(mono), tuple(adm), tuple(amp), rule,
                     int(u_in.size), notes)


def twin_equivalent_gamma(params, axis: int = 0) -> float:
    """The stiffness Γ [N/µm] that the twin's statics imply with only ``axis`` driven.

    The twin's mechanics give ``y = G_ii(1) · u_p / REF_GAIN`` at DC (eq. 5.14, other
    actuator at 0 V), so ``u_p / Δ_p = 2 REF_GAIN / G_ii(1)`` and, with ``T_em u_p = Γ Δ_p``
    (eq. 4.4), ``Γ = T_em · 2 REF_GAIN / G_ii(1)``. For the default twin: 35.7 N/µm on
    axis 0, against 90.2 N/µm from ANSYS (ch. 4.3.1): the twin's G and Γ are not
    mutually consistent (module doc).
    """
    if axis not in (0, 1):
        raise ValueError(f"axis = {axis!r}: must be 0 or 1")
    B, A = plant_coefficients(params)
    g = dc_gains(B, A)[0 if axis == 0 else 3]
    return float(params["charge.t_em"] * 2.0 * REF_GAIN / g)
