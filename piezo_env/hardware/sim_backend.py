"""The twin behind the backend interface, one sample clock at a time.

:func:`plant_read` and :func:`plant_write` are the plant half of the kernel's tick
(``piezo_env/loop/kernel.py``, ``run_stage``), split at the controller: the same helpers
(``actuator_step``, ``charge_solve``, ``siso_fold`` with the kernel's folded constants, the
DAQ and laser models) in the same order, so a run through :class:`SimBackend` with the
recorded commands of a kernel run reproduces that run's positions bit for bit
(``tests/test_hardware.py`` checks ≤ 1e-9 µm). The controller does not run here: the
real-time loop runs it (:mod:`piezo_env.hardware.realtime`), exactly as on hardware.

Noise: with ``n_ticks`` given, the first ``n_ticks`` samples use
``Simulator.noise(n_ticks, seed)``, the very draws of ``Simulator.run(..., seed)``; later
samples come in blocks from ``numpy.random.default_rng([seed, block])``.
"""

from __future__ import annotations

import time

import numba as nb
import numpy as np

from .. import layout as L
from ..loop.kernel import actuator_step, delay_outputs, path_coefficients
from ..plant.charge import charge_solve_leak
from ..plant.effects import effects_read, leak_write, mode_write
from ..plant.mechanics import folded_first_state, siso_fold
from ..plant.sensing import daq_convert, laser_read
from .backend import SAMPLE_RATE_HZ, Backend, ChannelConfig, SampleRateError
from .pacing import wait_until

__all__ = ["SimPlant", "SimBackend", "plant_read", "plant_write"]

# out vector of plant_read / plant_write (float64[NOUT])
O_Y0, O_Y1, O_Y0M, O_Y1M, O_VE0, O_VE1, O_AI_CLIP, O_VAMP0, O_VAMP1, O_AO_CLIP, O_AMP_HIT = range(11)
NOUT = 11


@nb.njit(cache=True)
def plant_read(p, fs, noise_row, out):
    """Read one sample clock: true positions, laser readings [µm], V_e readings [V].

    The kernel's "read" block: y = outputs of the strictly proper paths, the laser
    quantum and noise, the 16-bit AI on V_e. Writes out[O_Y0..O_AI_CLIP].
    """
    lsb, daq_range, laser_res = p[L.P_DAQ_LSB], p[L.P_DAQ_RANGE], p[L.P_LASER_RES]
    y0 = fs[L.FS_MECH + 0] + fs[L.FS_MECH + 3]
    y1 = fs[L.FS_MECH + 6] + fs[L.FS_MECH + 9]
    ys0, ys1 = y0, y1
    if p[L.P_FX] != 0.0:  # output-side effects (plant/effects.py); advances their state: one read per clock
        y0, y1, ys0, ys1 = effects_read(p, fs, y0, y1)
    out[O_Y0] = y0
    out[O_Y1] = y1
    out[O_Y0M] = laser_read(ys0, noise_row[L.N_LASER0], laser_res)
    out[O_Y1M] = laser_read(ys1, noise_row[L.N_LASER1], laser_res)
    ve0, h0 = daq_convert(fs[L.FS_VE] + noise_row[L.N_AI0], lsb, daq_range)
    ve1, h1 = daq_convert(fs[L.FS_VE + 1] + noise_row[L.N_AI1], lsb, daq_range)
    out[O_VE0] = ve0
    out[O_VE1] = ve1
    out[O_AI_CLIP] = h0 + h1


@nb.njit(cache=True)
def plant_write(p, B, A, hkind, hcoef, htable, fs, stk, pre, meta, u0_cmd, u1_cmd, out):
    """Write the two DAQ outputs [V] and advance the plant to the next sample clock.

    The kernel's "write" block and plant update, with its arithmetic (the folded first
    mechanical state). ``stk, pre, meta`` are the plant's two actuator Preisach states.
    """
    amp_gain, v_min, v_max, a_bw, slew_step = p[L.P_AMP_GAIN], p[L.P_VMIN], p[L.P_VMAX], p[L.P_ABW], p[L.P_SLEW_STEP]
    c_p2, c_e, t_em2 = p[L.P_CP2], p[L.P_CE], p[L.P_TEM2]
    relax_a, hscale1, hu_lo, hu_hi, hh = p[L.P_RELAX_A], p[L.P_HSCALE1], p[L.P_HU_LO], p[L.P_HU_HI], p[L.P_HH]
    lsb, daq_range = p[L.P_DAQ_LSB], p[L.P_DAQ_RANGE]
    delay = int(p[L.P_DELAY])
    c00, c10, c01, c11 = path_coefficients(B, A, 0), path_coefficients(B, A, 1), path_coefficients(B, A, 2), \
        path_coefficients(B, A, 3)
    h00, h01 = fs[L.FS_H0], fs[L.FS_H0 + 1]
    k2 = np.divide(1.0, 1.0 + np.divide(c_e, c_p2))
    kq = L.INV_REF_GAIN * (1.0 - k2)
    ky = L.INV_REF_GAIN * (k2 * np.divide(t_em2 * 0.5, c_p2))
    kw00, kw10, kw01, kw11 = c00[0] * kq, c10[0] * kq, c01[0] * kq, c11[0] * kq
    ky00, ky10, ky01, ky11 = c00[0] * ky, c10[0] * ky, c01[0] * ky, c11[0] * ky
    kh00, kh01 = kw00 * L.REF_GAIN, kw01 * L.REF_GAIN
    kh10, kh11 = kw10 * (L.REF_GAIN * hscale1), kw11 * (L.REF_GAIN * hscale1)
    s00 = (fs[L.FS_MECH + 0], fs[L.FS_MECH + 1], fs[L.FS_MECH + 2])
    s10 = (fs[L.FS_MECH + 3], fs[L.FS_MECH + 4], fs[L.FS_MECH + 5])
    s01 = (fs[L.FS_MECH + 6], fs[L.FS_MECH + 7], fs[L.FS_MECH + 8])
    s11 = (fs[L.FS_MECH + 9], fs[L.FS_MECH + 10], fs[L.FS_MECH + 11])
    v_amp0, v_amp1, x0, x1 = fs[L.FS_VAMP], fs[L.FS_VAMP + 1], fs[L.FS_RELAX], fs[L.FS_RELAX + 1]
    y0 = s00[0] + s10[0]
    y1 = s01[0] + s11[0]
    u0, c0 = daq_convert(u0_cmd, lsb, daq_range)
    u1, c1 = daq_convert(u1_cmd, lsb, daq_range)
    d0, d1 = delay_outputs(fs, u0, u1, delay)
    v_amp0, hit0, x0, dh0 = actuator_step(v_amp0, x0, d0, stk[0], pre[0], meta[0], hkind, hcoef[0], htable,
                                           amp_gain, a_bw, slew_step, v_min, v_max, relax_a, hu_lo, hu_hi, hh, h00)
    v_amp1, hit1, x1, dh1 = actuator_step(v_amp1, x1, d1, stk[1], pre[1], meta[1], hkind, hcoef[1], htable,
                                           amp_gain, a_bw, slew_step, v_min, v_max, relax_a, hu_lo, hu_hi, hh, h01)
    u_h0 = L.REF_GAIN * dh0
    u_h1 = L.REF_GAIN * dh1 * hscale1
    fx = p[L.P_FX] != 0.0
    lk0, lk1 = fs[L.FS_LEAK], fs[L.FS_LEAK + 1]  # 0 unless the leak of c_e is on (L = 0 is charge_solve)
    v_e0, u_p0 = charge_solve_leak(v_amp0, u_h0, y0, c_p2, c_e, t_em2, lk0)
    v_e1, u_p1 = charge_solve_leak(v_amp1, u_h1, y1, c_p2, c_e, t_em2, lk1)
    up0 = u_p0 * L.INV_REF_GAIN
    up1 = u_p1 * L.INV_REF_GAIN
    if fx:  # the kernel's effects variant: the leak term in the folded first state
        kl = L.INV_REF_GAIN * np.divide(k2, c_p2)
        s00 = siso_fold(s00, c00, up0, folded_first_state(s00, c00, v_amp0, y0, dh0, kw00, ky00, kh00)
                        + (c00[0] * kl) * lk0)
        s10 = siso_fold(s10, c10, up1, folded_first_state(s10, c10, v_amp1, y1, dh1, kw10, ky10, kh10)
                        + (c10[0] * kl) * lk1)
        s01 = siso_fold(s01, c01, up0, folded_first_state(s01, c01, v_amp0, y0, dh0, kw01, ky01, kh01)
                        + (c01[0] * kl) * lk0)
        s11 = siso_fold(s11, c11, up1, folded_first_state(s11, c11, v_amp1, y1, dh1, kw11, ky11, kh11)
                        + (c11[0] * kl) * lk1)
        mode_write(p, fs, up0, up1)
        leak_write(p, fs, v_e0, v_e1)
    else:
        s00 = siso_fold(s00, c00, up0, folded_first_state(s00, c00, v_amp0, y0, dh0, kw00, ky00, kh00))
        s10 = siso_fold(s10, c10, up1, folded_first_state(s10, c10, v_amp1, y1, dh1, kw10, ky10, kh10))
        s01 = siso_fold(s01, c01, up0, folded_first_state(s01, c01, v_amp0, y0, dh0, kw01, ky01, kh01))
        s11 = siso_fold(s11, c11, up1, folded_first_state(s11, c11, v_amp1, y1, dh1, kw11, ky11, kh11))
    fs[L.FS_MECH + 0], fs[L.FS_MECH + 1], fs[L.FS_MECH + 2] = s00
    fs[L.FS_MECH + 3], fs[L.FS_MECH + 4], fs[L.FS_MECH + 5] = s10
    fs[L.FS_MECH + 6], fs[L.FS_MECH + 7], fs[L.FS_MECH + 8] = s01
    fs[L.FS_MECH + 9], fs[L.FS_MECH + 10], fs[L.FS_MECH + 11] = s11
    fs[L.FS_VAMP], fs[L.FS_VAMP + 1], fs[L.FS_RELAX], fs[L.FS_RELAX + 1] = v_amp0, v_amp1, x0, x1
    fs[L.FS_VE], fs[L.FS_VE + 1], fs[L.FS_UP], fs[L.FS_UP + 1] = v_e0, v_e1, u_p0, u_p1
    out[O_VAMP0] = v_amp0
    out[O_VAMP1] = v_amp1
    out[O_AO_CLIP] = c0 + c1
    out[O_AMP_HIT] = hit0 + hit1


class SimPlant:
    """The twin's plant state, advanced one sample clock at a time (no controller).

    :param sim: a :class:`piezo_env.Simulator` (parameters, packed arrays, rest state, noise).
    :param seed: noise seed [int].
    :param n_ticks: expected run length; the first n_ticks noise samples are then exactly
        ``sim.noise(n_ticks, seed)`` (the draws of ``sim.run(ref, gains, seed)``).
    :param noise: an explicit noise array float[n, 4] (laser A, B [µm], V_e0, V_e1 [V]) instead.
    """

    BLOCK = 50_000

    def __init__(self, sim, seed: int = 0, n_ticks: int | None = None, noise: np.ndarray | None = None):
        self.sim = sim
        self.seed = int(seed)
        self.n_ticks = n_ticks
        self._given_noise = None if noise is None else np.ascontiguousarray(noise, dtype=float)
        self.out = np.zeros(NOUT)
        self.reset()

    def reset(self) -> None:
        fs, _cs, stk, pre, meta, _m = self.sim.initial_state(1)
        self.fs, self.stk, self.pre, self.meta = fs[0], stk[0, :2].copy(), pre[0, :2].copy(), meta[0, :2].copy()
        self.k = 0
        self._block = -1
        if self._given_noise is not None:
            self._noise = self._given_noise
        elif self.n_ticks:
            self._noise = self.sim.noise(int(self.n_ticks), self.seed)
        else:
            self._noise = np.zeros((0, L.NNOISE))
        self._noise_k0 = 0

    def _noise_row(self, k: int) -> np.ndarray:
        i = k - self._noise_k0
        if 0 <= i < self._noise.shape[0]:
            return self._noise[i]
        # past the first block: further seeded blocks
        base = self._noise_k0 + self._noise.shape[0] if self._block < 0 else self._noise_k0 + self.BLOCK
        self._block += 1
        rng = np.random.default_rng([self.seed, self._block + 1])
        p = self.sim.params
        blk = np.empty((self.BLOCK, L.NNOISE))
        blk[:, :2] = rng.normal(0.0, p["sensing.laser_noise_nm"] * 1e-3, (self.BLOCK, 2))
        blk[:, 2:] = rng.normal(0.0, p["sensing.ai_noise_v"], (self.BLOCK, 2))
        self._noise, self._noise_k0 = blk, base
        return self._noise[k - base]

    def read(self) -> tuple[float, float, float, float]:
        """The sample at the current clock: (y0_um, y1_um, v_e0_v, v_e1_v) as the sensors read them."""
        plant_read(self.sim.P, self.fs, self._noise_row(self.k), self.out)
        o = self.out
        return float(o[O_Y0M]), float(o[O_Y1M]), float(o[O_VE0]), float(o[O_VE1])

    def write(self, u0_v: float, u1_v: float) -> None:
        """Apply the DAQ outputs [V] and advance to the next clock."""
        s = self.sim
        plant_write(s.P, s.B, s.A, s.hkind, s.plant_coeffs, s.htable, self.fs, self.stk, self.pre, self.meta,
                    float(u0_v), float(u1_v), self.out)
        self.k += 1

    @property
    def true_position_um(self) -> tuple[float, float]:
        """True (noise-free) y0, y1 [µm] at the last read."""
        return float(self.out[O_Y0]), float(self.out[O_Y1])


class SimBackend(Backend):
    """The twin as a backend, in the same process.

    :param sim: a :class:`piezo_env.Simulator` (default: the calibrated twin).
    :param seed, n_ticks, noise: see :class:`SimPlant`.
    :param realtime: False (default): every :meth:`exchange` advances the twin one tick at
        once (unclocked, deterministic, as fast as the loop runs). True: a 5 kHz clock on
        ``perf_counter_ns`` (sleep/spin pacing): an exchange waits for the next clock edge; a
        command that comes after its edge is late, the plant runs the passed periods with the
        held output, exactly as a DAQ board in hardware-timed single-point mode.
    :param spin_us: realtime: spin this long before each edge [µs], sleep before that
        (less spinning, fewer preemptions on a shared machine; see docs/HARDWARE.md).
    """

    name = "sim"

    def __init__(self, sim=None, seed: int = 0, n_ticks: int | None = None, noise=None, *, realtime: bool = False,
                 spin_us: int = 50, sample_rate_hz: float = SAMPLE_RATE_HZ, channels: ChannelConfig | None = None):
        super().__init__(sample_rate_hz, channels)
        self.spin_ns = int(spin_us) * 1000
        if sim is None:
            from ..simulator import Simulator

            sim = Simulator()
        if abs(1.0 / sim.ts - self.sample_rate_hz) > 1e-9:
            raise SampleRateError(f"sample_rate_hz = {self.sample_rate_hz:g} Hz, but the twin runs at {1 / sim.ts:g} Hz "
                                  "(timing.sample_rate_hz)")
        self.sim = sim
        self.plant = SimPlant(sim, seed, n_ticks, noise)
        self.realtime = bool(realtime)
        self.clocked = self.realtime
        self._period_ns = int(round(1e9 / self.sample_rate_hz))
        self._t0 = 0
        self._held = (0.0, 0.0)

    def _open(self):
        # compile (or load from the numba cache) the two plant functions before any clock runs
        self.plant.read()
        self.plant.write(0.0, 0.0)

    def _reset(self):
        self.plant.reset()
        self._held = (0.0, 0.0)
        self._t0 = time.perf_counter_ns()
        return self.plant.read()

    def _exchange(self, u0_v, u1_v):
        plant = self.plant
        if not self.realtime:
            plant.write(u0_v, u1_v)
            self.tick += 1
            return plant.read()
        t_next = self._t0 + (self.tick + 1) * self._period_ns
        now = time.perf_counter_ns()
        if now <= t_next:
            wait_until(t_next, self.spin_ns)
            plant.write(u0_v, u1_v)
            self.tick += 1
            self.last_late, self.last_missed = False, 0
        else:
            # the edges up to now passed with the held output; this command goes out at the next edge
            passed = (now - self._t0) // self._period_ns - self.tick
            h0, h1 = self._held
            for _ in range(passed):
                plant.write(h0, h1)
            self.tick += passed
            self.last_late, self.last_missed = True, passed - 1
            self.late_count += 1
            self.missed_count += passed - 1
        self._held = (u0_v, u1_v)
        return plant.read()

    def _reseed(self, seed):
        self.plant.seed = seed

    def _safe_stop(self):
        self._held = (0.0, 0.0)

    def _close(self):
        pass

    def describe(self) -> dict:
        d = super().describe()
        d.update({"seed": self.plant.seed, "realtime": self.realtime, "params_digest": self.sim.params.digest()})
        return d
