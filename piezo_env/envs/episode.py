"""Chunk-by-chunk episodes of n stages on the batch kernel (the simulation backend of the envs).

:class:`StageBatch` holds the packed arrays of :class:`~piezo_env.simulator.Simulator`
(parameters, plant coefficients, Everett coefficients) and the state of ``n`` stages, each
with its own reference, noise and tick position. :meth:`StageBatch.advance` runs every
stage for up to ``n_ticks`` ticks with one gain vector per stage through
``run_batch(0, L, ...)`` on per-chunk copies of each stage's reference, noise and mask
(so stages may be at different ticks of different episodes), with ``seg_start = [0]``
and ``seg_gains[n, 1, NG]``. The metric accumulators are cleared before each chunk, so
the returned accumulators are the statistics of that decision period; divergence status
is kept (a diverged stage is not advanced again until it is reset).

A chunk of a continuing stage is bit-equal to the same ticks of one whole-episode run:
the kernel's state lives in the arrays and the tick index only addresses r, noise and mask.
"""

from __future__ import annotations

import numpy as np

from ..control.gains import NG
from .. import layout as L
from ..loop.kernel import batch_kernel
from ..metrics import new_accumulators
from ..references import Reference
from ..simulator import Simulator

#: accumulator columns cleared at the start of each chunk (all except status and stop tick)
_CHUNK_COLS = np.array([i for i in range(L.NM) if i not in (L.M_STATUS, L.M_STOP_TICK)])


class StageBatch:
    """n independent stages advanced chunk by chunk.

    :param sim: the twin (its packed arrays are shared by all stages).
    :param n: number of stages.
    """

    def __init__(self, sim: Simulator, n: int):
        if n < 1:
            raise ValueError(f"n = {n}: need at least one stage")
        self.sim = sim
        self.n = n
        self.P = np.repeat(sim.P[None], n, axis=0)
        self.B = np.repeat(sim.B[None], n, axis=0)
        self.A = np.repeat(sim.A[None], n, axis=0)
        self.hcoef = np.repeat(sim.plant_coeffs[None], n, axis=0)
        self.ccoef = np.repeat(sim.controller_coeffs[None], n, axis=0)
        self.ctable = np.zeros((1, 1))
        self.seg_start = np.zeros(1, np.int64)
        self.fs, self.cs, self.stk, self.pre, self.meta, self.m = sim.initial_state(n)
        # the state at rest is the same for every episode: computed once, copied at each start
        self._rest = tuple(a[0].copy() for a in sim.initial_state(1))
        self.refs: list[Reference | None] = [None] * n
        self.noise: list[np.ndarray | None] = [None] * n
        self.pos = np.zeros(n, np.int64)       # next tick of each stage's episode
        self.length = np.zeros(n, np.int64)    # ticks of each stage's reference
        self._buf_len = -1

    # -- episodes -------------------------------------------------------
    def start(self, s: int, reference: Reference, noise_seed: int) -> None:
        """Put stage ``s`` at rest at tick 0 of ``reference``; noise = ``Simulator.noise(n_t, noise_seed)``."""
        if reference.kind != "position":
            raise ValueError(f"reference {reference.name!r} is a {reference.kind} reference; the env tracks positions (µm)")
        if abs(reference.sample_rate_hz - 1.0 / self.sim.ts) > 1e-9:
            raise ValueError(f"reference {reference.name} is sampled at {reference.sample_rate_hz} Hz, the twin at {1 / self.sim.ts} Hz")
        fs, cs, stk, pre, meta, m = self._rest
        self.fs[s], self.cs[s], self.stk[s], self.pre[s], self.meta[s], self.m[s] = fs, cs, stk, pre, meta, m
        self.refs[s] = reference
        self.noise[s] = self.sim.noise(reference.n, noise_seed)
        self.pos[s] = 0
        self.length[s] = reference.n

    def remaining(self) -> np.ndarray:
        return self.length - self.pos

    def diverged(self) -> np.ndarray:
        return self.m[:, L.M_STATUS] != L.STATUS_OK

    def _buffers(self, nt: int, record: bool):
        if nt != self._buf_len:
            self._r = np.zeros((self.n, nt))
            self._uff = np.zeros((self.n, nt))
            self._nz = np.zeros((self.n, nt, L.NNOISE))
            self._mask = np.zeros((self.n, nt), np.uint8)
            self._buf_len = nt
            self._out_rec = None
        if record:
            if getattr(self, "_out_rec", None) is None or self._out_rec.shape[1] != nt:
                self._out_rec = np.zeros((self.n, nt, L.NSIG))
            return self._out_rec
        if getattr(self, "_out_dummy", None) is None:
            self._out_dummy = np.zeros((self.n, 1, L.NSIG))
        return self._out_dummy

    def advance(self, gains: np.ndarray, n_ticks: int, record: bool = False):
        """Run every stage for ``min(n_ticks, its remaining ticks)`` ticks with ``gains[s]``.

        Stages with fewer remaining ticks than the chunk get their last reference sample
        held, zero noise and an unscored mask for the padding; their position stops at
        their reference's end.

        :param gains: float64[n, NG] gain vectors (``Gains.vector()`` layout).
        :returns: (accumulators float64[n, NM] of this chunk (a copy), ticks advanced int64[n],
            signals float64[n, L, NSIG] or None).
        """
        gains = np.asarray(gains, dtype=np.float64)
        if gains.shape != (self.n, NG):
            raise ValueError(f"gains must be float64[{self.n}, {NG}], got shape {gains.shape}")
        nt = int(min(n_ticks, max(int(self.remaining().max()), 1)))
        out = self._buffers(nt, record)
        r, nz, mask = self._r, self._nz, self._mask
        steps = np.minimum(self.remaining(), nt)
        for s in range(self.n):
            ref, k, q = self.refs[s], int(self.pos[s]), int(steps[s])
            if ref is None:
                raise RuntimeError(f"stage {s} has no episode: call start() first")
            r[s, :q] = ref.values[k:k + q]
            nz[s, :q] = self.noise[s][k:k + q]
            mask[s, :q] = ref.mask[k:k + q]
            if q < nt:
                r[s, q:] = ref.values[-1]
                nz[s, q:] = 0.0
                mask[s, q:] = 0
        self.m[:, _CHUNK_COLS] = new_accumulators(self.n)[:, _CHUNK_COLS]
        seg_gains = np.ascontiguousarray(gains[:, None, :])
        was_ok = ~self.diverged()
        stop = batch_kernel(self.P)(0, nt, self.P, self.B, self.A, self.sim.hkind, self.hcoef, self.sim.htable, self.ccoef,
                         self.ctable, r, self._uff, nz, self.seg_start, seg_gains, mask, self.fs, self.cs, self.stk,
                         self.pre, self.meta, self.m, out, record)
        # the kernel's stop tick is relative to the chunk: make it the episode's tick
        newly = was_ok & self.diverged()
        self.m[newly, L.M_STOP_TICK] = self.pos[newly] + stop[newly]
        adv = np.where(was_ok, np.minimum(stop, steps), 0)
        self.pos += np.where(was_ok, steps, 0)
        return self.m.copy(), adv, (out.copy() if record else None)
