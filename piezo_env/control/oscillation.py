"""Online detector of a sustained oscillation of the closed loop (the safety layer's ``oscillation`` stop).

A limit cycle of the loop shows as tracking-error energy far above the reference's band
(the ~750-1000 Hz limit cycles of an extra sample of loop delay, or a Nyquist oscillation),
that does not decay. A stair edge's ringing is energy above the band too, but it decays and it
follows a step of the reference. Per tick k and laser path i (A: y0, B: y1), with
``e_i = r − y_i`` [µm]:

1. ``h_i = HP(e_i)``: a 2nd-order Butterworth high-pass at ``highpass_hz`` (400 Hz by default:
   the references' band is ≤ 200 Hz, the flexure mode ~950 Hz), bilinear transform, direct
   form II transposed;
2. ``E_i(k)`` = RMS of ``h_i`` over the last ``window`` ticks, ``E_i(k − window)`` the RMS of
   the window before;
3. the reference allowance ``A(k) = max(|Δ²r_k|, λ·A(k−1))``, λ = exp(−1/memory): the
   reference's curvature (a step of h gives h, a 200 Hz sine of 1.2 µm 0.076 µm), held with
   a decay of ``memory`` ticks so that the ringing after a step is allowed to die out;
4. the condition ``C_i(k)``: ``E_i(k) > floor + allowance·A(k)`` and
   ``E_i(k) ≥ sustain·E_i(k − window)`` (the energy is not decaying), after the first
   ``window`` ticks;
5. trip when ``C_i(k)`` holds, and, while the allowance part of the threshold is above the floor
   (``allowance·A(k) > floor``: within a few windows of a stair edge), when ``C_i(k − window)``
   held as well. Right after an edge the previous window still holds the quiet before it, so
   "not decaying" is true of any ringing in the first window; the ringing must then also be
   above the threshold and not decaying one window later. Away from edges (sines, a constant
   reference) one window is enough, so a limit cycle is stopped as early as before.

Plain floats and two arrays: :func:`osc_update` is compiled (``cache=True``) and can run
inside the real-time loop (``piezo_env.hardware.safety.Guard``) or a whole-episode kernel.
The thresholds and why: docs/HARDWARE.md ("Oscillation detector").
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = ["OscillationDetector", "osc_init", "osc_update", "highpass_biquad", "NOSC"]

# state vector layout (float64[NOSC])
(S_B0, S_B1, S_B2, S_A1, S_A2, S_W, S_FLOOR, S_ALLOW, S_LAM, S_SUSTAIN,
 S_Z1A, S_Z2A, S_Z1B, S_Z2B, S_NOWA, S_PREVA, S_NOWB, S_PREVB, S_R1, S_R2, S_AREF, S_K,
 S_EA, S_EB, S_EPA, S_EPB, S_THR) = range(27)
NOSC = 27


def highpass_biquad(f_hz: float, fs_hz: float) -> tuple[float, float, float, float, float]:
    """(b0, b1, b2, a1, a2) of the 2nd-order Butterworth high-pass at ``f_hz`` [Hz] (bilinear
    transform with pre-warping, the design of ``scipy.signal.butter(2, f, 'highpass', fs=fs)``)."""
    k = math.tan(math.pi * f_hz / fs_hz)
    norm = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    return norm, -2.0 * norm, norm, 2.0 * (k * k - 1.0) * norm, (1.0 - math.sqrt(2.0) * k + k * k) * norm


def osc_init(highpass_hz: float, window: int, floor_um: float, allowance: float, memory_ticks: float,
             sustain: float, fs_hz: float):
    """(state float64[NOSC], ring float64[4, 2·window]) of a detector at rest (ring rows 0-1: the
    squared high-passed errors of paths A, B; rows 2-3: their conditions C_i, 0 or 1)."""
    st = np.zeros(NOSC)
    st[S_B0], st[S_B1], st[S_B2], st[S_A1], st[S_A2] = highpass_biquad(highpass_hz, fs_hz)
    st[S_W] = int(window)
    st[S_FLOOR] = floor_um
    st[S_ALLOW] = allowance
    st[S_LAM] = math.exp(-1.0 / memory_ticks)
    st[S_SUSTAIN] = sustain
    return st, np.zeros((4, 2 * int(window)))


@nb.njit(cache=True, inline="always")
def _hp(st, iz, x):
    y = st[S_B0] * x + st[iz]
    st[iz] = st[S_B1] * x - st[S_A1] * y + st[iz + 1]
    st[iz + 1] = st[S_B2] * x - st[S_A2] * y
    return y


@nb.njit(cache=True)
def osc_update(st, ring, r, y0, y1):
    """Feed one tick: reference r and laser readings y0, y1 [µm]. Returns 0, or 1 / 2 when
    path A / B trips (``st[S_EA]``, ``st[S_EB]``: the window RMS [µm]; ``st[S_THR]``: the
    threshold [µm]; ``st[S_EPA]``, ``st[S_EPB]``: the previous window's RMS)."""
    w = int(st[S_W])
    k = int(st[S_K])
    # reference curvature, held with a decay
    d2 = abs(r - 2.0 * st[S_R1] + st[S_R2]) if k >= 2 else 0.0
    st[S_R2] = st[S_R1]
    st[S_R1] = r
    a = st[S_LAM] * st[S_AREF]
    if d2 > a:
        a = d2
    st[S_AREF] = a
    thr = st[S_FLOOR] + st[S_ALLOW] * a
    st[S_THR] = thr
    confirm = st[S_ALLOW] * a > st[S_FLOOR]   # near an edge: C must hold one window earlier too
    j = k % (2 * w)          # ring slot of tick k (it held tick k − 2w)
    jw = (k + w) % (2 * w)   # slot of tick k − w
    trip = 0
    for p in range(2):
        e = r - (y0 if p == 0 else y1)
        h = _hp(st, S_Z1A + 2 * p, e)
        q = h * h
        old = ring[p, j]     # tick k − 2w leaves the previous window
        mid = ring[p, jw]    # tick k − w moves from the current window to the previous one
        ring[p, j] = q
        inow = S_NOWA + 2 * p
        st[inow] += q - mid
        st[inow + 1] += mid - old
        if k % (2 * w) == 2 * w - 1:  # re-sum exactly once per ring turn (no drift of the running sums)
            s_now = 0.0
            s_prev = 0.0
            for i in range(w):
                s_now += ring[p, (k - i) % (2 * w)]
                s_prev += ring[p, (k - w - i) % (2 * w)]
            st[inow] = s_now
            st[inow + 1] = s_prev
        e_now = math.sqrt(max(st[inow], 0.0) / w)
        e_prev = math.sqrt(max(st[inow + 1], 0.0) / w)
        st[S_EA + p] = e_now
        st[S_EPA + p] = e_prev
        cond = k >= w and e_now > thr and e_now >= st[S_SUSTAIN] * e_prev
        held = ring[2 + p, jw] > 0.5             # C at tick k − w
        ring[2 + p, j] = 1.0 if cond else 0.0
        if trip == 0 and cond and (held or not confirm):
            trip = p + 1
    st[S_K] = k + 1
    return trip


class OscillationDetector:
    """The detector of the module docstring with its settings (units in the names).

    :param highpass_hz: corner of the error's high-pass [Hz].
    :param window: RMS window [ticks] (40 = 8 ms at 5 kHz: 7 periods at 900 Hz).
    :param floor_um: RMS of the high-passed error [µm] that no normal run reaches.
    :param allowance: factor on the reference's held curvature |Δ²r| [µm/µm].
    :param memory_ticks: decay time of the held curvature [ticks].
    :param sustain: the window's RMS must be at least this fraction of the previous window's.
    :param fs_hz: sample rate [Hz].
    """

    def __init__(self, highpass_hz: float = 400.0, window: int = 40, floor_um: float = 0.05, allowance: float = 1.5,
                 memory_ticks: float = 80.0, sustain: float = 0.9, fs_hz: float = 5000.0):
        self.settings = dict(highpass_hz=highpass_hz, window=int(window), floor_um=floor_um, allowance=allowance,
                             memory_ticks=memory_ticks, sustain=sustain, fs_hz=fs_hz)
        self.reset()

    def reset(self) -> None:
        self.state, self.ring = osc_init(**self.settings)

    def update(self, r_um: float, y0_um: float, y1_um: float) -> int:
        """0, or the tripping path (1 = A, 2 = B)."""
        return osc_update(self.state, self.ring, float(r_um), float(y0_um), float(y1_um))

    @property
    def rms_um(self) -> tuple[float, float]:
        """The current window's RMS of the high-passed error, paths A and B [µm]."""
        return float(self.state[S_EA]), float(self.state[S_EB])

    @property
    def previous_rms_um(self) -> tuple[float, float]:
        return float(self.state[S_EPA]), float(self.state[S_EPB])

    @property
    def threshold_um(self) -> float:
        """floor + allowance·(held reference curvature) [µm] at the last tick."""
        return float(self.state[S_THR])

    def run(self, r, y0, y1) -> int | None:
        """Feed whole arrays (from rest); the first tripping tick, or None."""
        self.reset()
        for k in range(len(r)):
            if self.update(r[k], y0[k], y1[k]):
                return k
        return None
