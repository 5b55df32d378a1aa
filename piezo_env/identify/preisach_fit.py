"""Polynomial Preisach identification from a zigzag with nested reversals (thesis ch. 5.1).

Eqs. 5.2-5.6: on the descending branch after the i-th local maximum ``u_i0`` of the
command, the loss falls by the Everett function of the reversal::

    Δh_ij = h(u_i0) − h(u_ij) = P(u_i0, u_ij),      u_ij the j-th point after u_i0,

(eq. 3.5: ``F(u) = F(u_i0) − P(u_i0, u)`` while u stays above the minimum before
``u_i0``), one row per descending sample, solved by least squares (eq. 5.6).

The thesis writes ``P`` as the full 4th-order polynomial ``Σ_{1≤i+j≤4} C_ij α^i β^j``
(14 unknowns) and solves without constraint, so ``P(α, α) = 0`` (no jump at a reversal)
holds only approximately. Here the constraint is built in: every admissible polynomial
is ``(α − β)·Σ_{i+j≤3} q_ij α^i β^j`` (:mod:`piezo_env.hysteresis.everett`), and ``P`` is
linear in the 10 ``q_ij``, so the *constrained* least squares is an ordinary least
squares in that basis. This is the exact solution of the constrained problem, not a
projection of an unconstrained fit.

Conditioning: the input is mapped to ``[−1, 1]`` (``a = (u − c)/h`` over the range of
the rows) before the basis ``(a_α − a_β) a_α^i a_β^j`` is built; the coefficients are
mapped back to volts exactly (polynomial re-expansion). The singular values of the
scaled design matrix give its rank and condition number. A zigzag with fewer than four
distinct reversal maxima cannot determine the cubic factor from the thesis rows alone
(its ``β``-free part is a cubic in ``α``, known only on the lines ``α = u_i0``), three
with the envelope rows below: :class:`RankDeficientError`.

Envelope rows (an extension, on by default): replaying the model from rest needs
``P(α, u_lo)``, the relays with ``β`` below the zigzag's minimum that switch up on the
first rise from rest and never back. The descending rows do not contain them, and their
cubic extrapolation to ``β = u_lo`` magnifies small row errors (amplifier lag, the
one-tick alignment) into a loop error of a few percent. The rising envelope from rest
(every sample above all earlier commands) measures them directly,
``h(u) − h(u_0) = P(u, u_lo) − P(u_0, u_lo)``, and enters the same least squares.

Loss signal: by default from the recording via the observer of eqs. 4.8-4.9,
``u_h = u_amp − u_p − V_e`` with ``u_p = (c_e V_e − T_em2 Δ_p)/c_p2``, referred to the
DAQ side (÷ 10), or given directly (``u_h=``). The command is paired with the V_e
reading one tick later (the V_e read at tick k reflects the write at k − 1, Fig. 2-15;
:mod:`piezo_env.identify.common`).

Model check ("loop error"): the fitted Everett function drives
:func:`piezo_env.hysteresis.preisach.preisach_run` from negative saturation at ``u_lo``
(the twin's rest state: the relay plane's lower edge, then a rise to the first command),
offset so that it starts at the measured loss, and is compared with the measured loss
over the whole recording, as RMS and maximum in percent of the measured loss span.
Replaying needs ``P(α, β)`` for ``β < min(u)`` (the relays switched up on the first
rise from ``u_lo``), which the descending rows do not contain: the polynomial extrapolates
there, so the replay checks the extrapolation too.

Rate dependence: the twin's loss has a viscous input lag and the amplifier a
load-dependent lag (docs/MODEL.md); a slow zigzag (10 V/s) keeps both negligible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..hysteresis.everett import KIND_POLY, N_POLY, POLY_EXPONENTS, everett_py
from ..hysteresis.preisach import preisach_run
from .common import InputDataError, RankDeficientError, as_signal, voltage_loss

__all__ = ["PreisachFit", "fit_preisach", "turning_points", "reversal_rows", "envelope_rows", "replay_loss", "ROWS", "unscale_everett"]

_RCOND = 1e-9


@dataclass
class PreisachFit:
    """Result of :func:`fit_preisach`.

    :ivar coeffs: ``q00 … q03`` (order of ``POLY_EXPONENTS``), DAQ-referred volts
        (``hysteresis.coeffs`` of :class:`~piezo_env.params.TwinParams`).
    :ivar n_rows: rows of eq. 5.3 (descending samples).
    :ivar n_maxima: distinct reversal maxima used.
    :ivar singular_values: of the scaled design matrix, descending.
    :ivar condition: condition number of the scaled design matrix.
    :ivar rank: numerical rank (10 when the fit is determined).
    :ivar residual_rms: RMS of the row residuals Δh − P [DAQ-referred V].
    :ivar residual_max: largest ``|row residual|`` [DAQ-referred V].
    :ivar loss_span: measured loss span (max − min) over the recording [DAQ-referred V].
    :ivar loop_error_rms_pct, loop_error_max_pct: replayed model vs measured loss, % of span.
    :ivar scale: ``(c, h)`` of the input scaling ``a = (u − c)/h``.
    :ivar rows: the row set used (``"thesis"`` or ``"thesis+envelope"``).
    :ivar u_in, u_h, u_h_model: the aligned command [V], measured and replayed loss
        [DAQ-referred V] (for plots).
    """

    coeffs: np.ndarray
    n_rows: int
    n_maxima: int
    singular_values: np.ndarray
    condition: float
    rank: int
    residual_rms: float
    residual_max: float
    loss_span: float
    loop_error_rms_pct: float
    loop_error_max_pct: float
    scale: tuple[float, float]
    rows: str
    u_in: np.ndarray = field(repr=False)
    u_h: np.ndarray = field(repr=False)
    u_h_model: np.ndarray = field(repr=False)

    def everett(self, alpha, beta) -> float:
        """``P(α, β)`` of the fit [DAQ-referred V]."""
        return everett_py(KIND_POLY, self.coeffs, np.zeros((1, 1)), 0.0, 1.0, alpha, beta)


def turning_points(u, tol: float) -> list[tuple[int, int]]:
    """Turning points ``(index, kind)`` of ``u`` (kind +1 maximum, −1 minimum).

    A candidate extremum is confirmed when the signal has moved ``tol`` back from it, so
    jitter below ``tol`` is not a reversal. The start is not a turning point (the record
    starts from rest, below it); the last running extremum is appended unconfirmed.
    """
    u = np.asarray(u, dtype=float)
    out: list[tuple[int, int]] = []
    i_max = i_min = 0
    direction = 0
    cand = 0
    for k in range(1, u.size):
        x = u[k]
        if direction == 0:
            i_max = k if x > u[i_max] else i_max
            i_min = k if x < u[i_min] else i_min
            if x < u[i_max] - tol:
                out.append((i_max, 1))
                direction, cand = -1, k
            elif x > u[i_min] + tol and i_min > 0:
                out.append((i_min, -1))
                direction, cand = 1, k
            elif x > u[0] + tol:
                direction, cand = 1, i_max
        elif direction > 0:
            if x >= u[cand]:
                cand = k
            elif x < u[cand] - tol:
                out.append((cand, 1))
                direction, cand = -1, k
        else:
            if x <= u[cand]:
                cand = k
            elif x > u[cand] + tol:
                out.append((cand, -1))
                direction, cand = 1, k
    if direction != 0 and (not out or out[-1][0] != cand):
        out.append((cand, direction))
    return out


def reversal_rows(u, h, min_reversal: float | None = None):
    """Rows of eq. 5.3: ``(α = u_i0, β = u_ij, Δh_ij = h(u_i0) − h(u_ij))``.

    Local maxima: see :func:`turning_points`, with ``tol = min_reversal`` [V] (default
    1 % of the command span). Each descending branch runs from its maximum to the next
    minimum and is cut where it passes below the minimum that preceded the maximum (the
    form of eq. 3.5 changes there: wipe-out).

    :returns: ``alpha, beta, dh`` (float arrays) and the list of maxima used [V].
    """
    u = np.asarray(u, dtype=float)
    h = np.asarray(h, dtype=float)
    span = float(u.max() - u.min())
    tol = 0.01 * span if min_reversal is None else float(min_reversal)
    ext = turning_points(u, tol)
    alpha, beta, dh, maxima = [], [], [], []
    prev_min = -math.inf
    for e, (i, kind) in enumerate(ext):
        if kind < 0:
            prev_min = u[i]
            continue
        end = ext[e + 1][0] if e + 1 < len(ext) else u.size - 1
        seg = np.arange(i + 1, end + 1)
        if seg.size == 0:
            continue
        below = np.flatnonzero(u[seg] < prev_min)
        if below.size:
            seg = seg[: below[0]]
        seg = seg[u[seg] < u[i]]
        if seg.size == 0:
            continue
        maxima.append(float(u[i]))
        alpha.append(np.full(seg.size, u[i]))
        beta.append(u[seg])
        dh.append(h[i] - h[seg])
    if not alpha:
        return np.zeros(0), np.zeros(0), np.zeros(0), maxima
    return np.concatenate(alpha), np.concatenate(beta), np.concatenate(dh), maxima


def _basis(a, b) -> np.ndarray:
    """Design matrix [(a − b) a^i b^j] for the exponents of POLY_EXPONENTS."""
    d = a - b
    return np.column_stack([d * a**i * b**j for (i, j) in POLY_EXPONENTS])


def unscale_everett(r: np.ndarray, c: float, h: float) -> np.ndarray:
    """Coefficients in volts from those in the scaled variable ``a = (u − c)/h``.

    ``(a_α − a_β) Σ r_ij a_α^i a_β^j`` with ``a = (u − c)/h`` equals
    ``(α − β) Σ q_kl α^k β^l``: expand ``((α − c)/h)^i ((β − c)/h)^j`` binomially and
    collect; the factor ``(α − β)/h`` gives the leading ``1/h``.
    """
    q = dict.fromkeys(POLY_EXPONENTS, 0.0)
    for rij, (i, j) in zip(r, POLY_EXPONENTS):
        for k in range(i + 1):
            ck = math.comb(i, k) * (-c) ** (i - k)
            for m in range(j + 1):
                q[(k, m)] += rij * ck * math.comb(j, m) * (-c) ** (j - m) / h ** (i + j + 1)
    return np.array([q[e] for e in POLY_EXPONENTS])


def replay_loss(u_in, coeffs, u_lo: float = -2.0, u_hi: float = 12.0) -> np.ndarray:
    """Loss of a polynomial Preisach model [its output units] along ``u_in``, from rest.

    Rest = negative saturation at ``u_lo`` followed by a rise to ``u_in[0]`` (as the
    twin starts); the output is offset to 0 at the first sample.
    """
    x = np.concatenate([[float(u_in[0])], np.asarray(u_in, dtype=float)])
    out = preisach_run(x, KIND_POLY, np.asarray(coeffs, dtype=float), np.zeros((1, 1)), float(u_lo), float(u_hi), 1.0)
    return out[1:] - out[0]


def envelope_rows(u, h, u_lo: float):
    """Rows of the first ascending branch from rest: samples above every earlier command.

    From negative saturation at ``u_lo`` the loss on the rising envelope is
    ``h(u) = h(u_0) + P(u, u_lo) − P(u_0, u_lo)`` (eq. 3.5 with the single minimum
    ``u_lo``; every earlier maximum is wiped out). Returns ``alpha, alpha0, dh`` with
    ``alpha0 = u_0``.
    """
    u = np.asarray(u, dtype=float)
    h = np.asarray(h, dtype=float)
    prev_max = np.maximum.accumulate(np.r_[u[0], u[:-1]])
    k = np.flatnonzero(u > prev_max)
    return u[k], np.full(k.size, u[0]), h[k] - h[0]


#: row sets of :func:`fit_preisach`
ROWS = {"thesis": 4, "thesis+envelope": 3}


def fit_preisach(u=None, y_um=None, v_e=None, *, u_h=None, t_em: float = 4.95, c_e_uF: float = 84.0,
                 c_p_uF: float = 1.8, n_parallel: int = 2, gain: float = 10.0, lag: int = 1,
                 y_at: str = "write", u_lo: float = -2.0, u_hi: float = 12.0, rows: str = "thesis+envelope",
                 min_reversal: float | None = None) -> PreisachFit:
    """Identify the 10 factored Everett coefficients from a zigzag (eqs. 5.2-5.6, module doc).

    Either the recording (``u`` DAQ command [V], ``y_um`` laser [µm], ``v_e`` [V]; the loss
    from the observer with ``t_em``, ``c_e_uF``, ``c_p_uF``, ``n_parallel``, ``gain``,
    ``lag``, ``y_at``; :func:`piezo_env.identify.common.voltage_loss`) or ``u`` with the loss ``u_h`` [DAQ-referred V] already aligned to it.

    :param rows: ``"thesis"``: the descending-branch rows of eq. 5.3 only;
        ``"thesis+envelope"`` (default): plus the rows of the first rising branch from
        rest (:func:`envelope_rows`), which measure ``P(α, u_lo)``, the part of the
        Everett function that a replay from rest needs and that the descending rows
        leave to extrapolation (twin zigzag, 10 levels at 10 V/s, seeds 0-4: the thesis
        rows alone give a loop error of 0.5-3.2 % RMS and 1.3-6.2 % max of the span,
        varying with the noise draw; with the envelope rows 0.05-0.07 % and 0.18-0.26 %).
    :param u_lo, u_hi: relay plane of the replay and of the envelope rows (the twin's
        ``hysteresis.u_lo/u_hi``; the recording is assumed to start from rest there).
    :raises InputDataError: NaN/inf, unequal lengths, missing signals, unknown ``rows``.
    :raises RankDeficientError: too few distinct reversal maxima (4 for ``"thesis"``, 3
        with the envelope rows), or a rank-deficient design matrix (the message gives the
        singular values).
    """
    if rows not in ROWS:
        raise InputDataError(f"rows = {rows!r}: must be one of {sorted(ROWS)}")
    if u is None:
        raise InputDataError("u (the DAQ command) is required")
    u = as_signal(u, "u", min_len=3)
    if u_h is not None:
        uh = as_signal(u_h, "u_h", u.size)
        u_in = u
    else:
        if y_um is None or v_e is None:
            raise InputDataError("give either u_h, or the recording's y_um and v_e for the observer (eqs. 4.8-4.9)")
        y = as_signal(y_um, "y_um", u.size)
        ve = as_signal(v_e, "v_e", u.size)
        u_in, uh, _ = voltage_loss(u, y, ve, c_e_uF, c_p_uF, t_em, n_parallel, gain, lag, y_at)
    if not (math.isfinite(u_lo) and math.isfinite(u_hi) and u_lo < u_hi):
        raise InputDataError(f"u_lo = {u_lo!r}, u_hi = {u_hi!r}: need finite u_lo < u_hi")
    if u_in.min() < u_lo or u_in.max() > u_hi:
        raise InputDataError(f"the command spans {u_in.min():.4g} … {u_in.max():.4g} V, outside the relay plane "
                             f"[{u_lo:g}, {u_hi:g}] V")
    alpha, beta, dh, maxima = reversal_rows(u_in, uh, min_reversal)
    distinct = np.unique(np.round(maxima, 9))
    need = ROWS[rows]
    if distinct.size < need:
        raise RankDeficientError(
            f"the zigzag has {distinct.size} distinct reversal maxima ({list(np.round(distinct, 4))} V); the "
            f"10-coefficient constrained polynomial (eq. 5.1 with P(α,α)=0) needs at least {need} with rows = "
            f"{rows!r}: use references.zigzag with n_levels >= {need} (the thesis's Fig. 5-1 has ~10)")
    lo = float(min(alpha.min(), beta.min()))
    hi = float(max(alpha.max(), beta.max()))
    if rows == "thesis+envelope":
        ea, e0, edh = envelope_rows(u_in, uh, u_lo)
        lo = min(lo, float(u_lo))
        hi = max(hi, float(ea.max()) if ea.size else hi)
    c, h = 0.5 * (hi + lo), 0.5 * (hi - lo)
    M = _basis((alpha - c) / h, (beta - c) / h)
    target = dh
    if rows == "thesis+envelope" and ea.size:
        blo = np.full(ea.size, (u_lo - c) / h)
        M = np.vstack([M, _basis((ea - c) / h, blo) - _basis((e0 - c) / h, blo)])
        target = np.r_[dh, edh]
    sv = np.linalg.svd(M, compute_uv=False)
    rank = int(np.sum(sv > _RCOND * sv[0]))
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else math.inf
    if rank < N_POLY:
        raise RankDeficientError(
            f"design matrix of eq. 5.3 ({M.shape[0]} rows) has rank {rank} < {N_POLY} (singular values "
            f"{np.array2string(sv, precision=3)}, condition {cond:.3g}): the zigzag does not excite every "
            f"coefficient; use more reversal levels")
    r, *_ = np.linalg.lstsq(M, target, rcond=None)
    res = target - M @ r
    q = unscale_everett(r, c, h)
    model = replay_loss(u_in, q, u_lo, u_hi) + uh[0]
    span = float(uh.max() - uh.min())
    if not span > 0:
        raise InputDataError("the measured loss is constant: nothing to identify")
    err = model - uh
    return PreisachFit(q, int(M.shape[0]), int(distinct.size), sv, cond, rank,
                       float(np.sqrt(np.mean(res**2))), float(np.max(np.abs(res))), span,
                       100.0 * float(np.sqrt(np.mean(err**2))) / span, 100.0 * float(np.max(np.abs(err))) / span,
                       (c, h), rows, u_in, uh, model)
