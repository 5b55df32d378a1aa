"""The twin behind the backend interface, one sample clock at a time.

:func:`plant_read` and :func:`plant_write` run the one plant tick of ``plant/tick.py``
(:func:`~piezo_env.plant.tick.plant_sense` and :func:`~piezo_env.plant.tick.plant_advance`),
split at the controller, with the state loaded from and stored into the state vector around
each call: the code the kernel runs, so a run through :class:`SimBackend` with the recorded
commands of a kernel run reproduces that run's positions bit for bit
(``tests/test_hardware.py``). The controller does not run here: the real-time loop runs it
(:mod:`piezo_env.hardware.realtime`), exactly as on hardware.

Noise: with ``n_ticks`` given, the first ``n_ticks`` samples use
``Simulator.noise(n_ticks, seed)``, the very draws of ``Simulator.run(..., seed)``; later
samples come in blocks from ``numpy.random.default_rng([seed, block])``.
"""

from __future__ import annotations

import time

import numba as nb
import numpy as np

from .. import layout as L
from ..plant.sensing import daq_convert
from ..plant.tick import load_state, plant_advance, plant_constants, plant_position, plant_sense, store_state
from .backend import SAMPLE_RATE_HZ, Backend, ChannelConfig, SampleRateError
from .pacing import wait_until

__all__ = ["SimPlant", "SimBackend", "plant_read", "plant_write"]

# out vector of plant_read / plant_write (float64[NOUT])
O_Y0, O_Y1, O_Y0M, O_Y1M, O_VE0, O_VE1, O_AI_CLIP, O_VAMP0, O_VAMP1, O_AO_CLIP, O_AMP_HIT = range(11)
NOUT = 11


@nb.njit(cache=True, inline="always")
def _sense(p, B, A, fs, noise, k, fx, out):
    pc = plant_constants(p, B, A, fs)
    st = load_state(fs)
    y0, y1 = plant_position(st)
    yt0, yt1, y0m, y1m, ai0, ai1, _clips = plant_sense(pc, p, fs, st, y0, y1, noise, k, fx)
    ve0, h0 = daq_convert(ai0, pc.lsb, pc.daq_range)
    ve1, h1 = daq_convert(ai1, pc.lsb, pc.daq_range)
    out[O_Y0] = yt0
    out[O_Y1] = yt1
    out[O_Y0M] = y0m
    out[O_Y1M] = y1m
    out[O_VE0] = ve0
    out[O_VE1] = ve1
    out[O_AI_CLIP] = h0 + h1


@nb.njit(cache=True)
def plant_read(p, B, A, fs, noise, k, out):
    """Read one sample clock: true positions, laser readings [µm], V_e readings [V] into
    out[O_Y0..O_AI_CLIP] (``noise`` float64[m, 4], row ``k``). With the effects on, this
    advances their state: one read per clock."""
    if p[L.P_FX] != 0.0:
        _sense(p, B, A, fs, noise, k, True, out)
    else:
        _sense(p, B, A, fs, noise, k, False, out)


@nb.njit(cache=True, inline="always")
def _advance(p, B, A, hkind, hcoef, htable, fs, stk, pre, meta, u0_cmd, u1_cmd, fx, out):
    pc = plant_constants(p, B, A, fs)
    st = load_state(fs)
    y0, y1 = plant_position(st)
    st, _u0, _u1, ao_c, amp_h, _uh0, _uh1 = plant_advance(pc, p, fs, st, y0, y1, u0_cmd, u1_cmd, stk[0], pre[0],
                                                          meta[0], stk[1], pre[1], meta[1], hkind, hcoef[0], hcoef[1],
                                                          htable, fx)
    store_state(fs, st)
    out[O_VAMP0] = st.v_amp0
    out[O_VAMP1] = st.v_amp1
    out[O_AO_CLIP] = ao_c
    out[O_AMP_HIT] = amp_h


@nb.njit(cache=True)
def plant_write(p, B, A, hkind, hcoef, htable, fs, stk, pre, meta, u0_cmd, u1_cmd, out):
    """Write the two DAQ outputs [V] and advance the plant to the next sample clock
    (``stk, pre, meta``: the plant's two actuator Preisach states)."""
    if p[L.P_FX] != 0.0:
        _advance(p, B, A, hkind, hcoef, htable, fs, stk, pre, meta, u0_cmd, u1_cmd, True, out)
    else:
        _advance(p, B, A, hkind, hcoef, htable, fs, stk, pre, meta, u0_cmd, u1_cmd, False, out)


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
        row = self._noise_row(self.k)
        s = self.sim
        plant_read(s.P, s.B, s.A, self.fs, row[None], 0, self.out)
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
