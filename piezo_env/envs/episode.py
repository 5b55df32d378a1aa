"""Chunk-by-chunk episodes of n stages on the batch kernel (the simulation backend of the envs).

:class:`StageBatch` holds the packed arrays of :class:`~piezo_env.simulator.Simulator`
(parameters, plant coefficients, Everett coefficients) and the state of ``n`` stages, each
with its own reference, noise and tick position. :meth:`StageBatch.advance` runs every
stage for up to ``n_ticks`` ticks with one gain vector per stage through a
:class:`~piezo_env.loop.batch.KernelBatch` (ticks 0…L) on per-chunk copies of each stage's reference, noise and mask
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
from ..loop.batch import KernelBatch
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
        self._kb = {False: KernelBatch(sim, n, 1), True: None}   # the recording batch is made on first use
        self.kb = self._kb[False]
        self.refs: list[Reference | None] = [None] * n
        self.noise: list[np.ndarray | None] = [None] * n
        self.pos = np.zeros(n, np.int64)       # next tick of each stage's episode
        self.length = np.zeros(n, np.int64)    # ticks of each stage's reference

    # the state (shared by the recording batch): accumulators, plant and controller state
    m = property(lambda self: self.kb.m)
    fs = property(lambda self: self.kb.fs)
    cs = property(lambda self: self.kb.cs)

    # -- episodes -------------------------------------------------------
    def start(self, s: int, reference: Reference, noise_seed: int) -> None:
        """Put stage ``s`` at rest at tick 0 of ``reference``; noise = ``Simulator.noise(n_t, noise_seed)``."""
        if reference.kind != "position":
            raise ValueError(f"reference {reference.name!r} is a {reference.kind} reference; the env tracks positions (µm)")
        if abs(reference.sample_rate_hz - 1.0 / self.sim.ts) > 1e-9:
            raise ValueError(f"reference {reference.name} is sampled at {reference.sample_rate_hz} Hz, the twin at {1 / self.sim.ts} Hz")
        self.kb.reset(s)
        self.refs[s] = reference
        self.noise[s] = self.sim.noise(reference.n, noise_seed)
        self.pos[s] = 0
        self.length[s] = reference.n

    def remaining(self) -> np.ndarray:
        return self.length - self.pos

    def diverged(self) -> np.ndarray:
        return self.kb.diverged()

    def _batch(self, nt: int, record: bool) -> KernelBatch:
        """The kernel batch of this chunk (the recording one shares the state arrays)."""
        kb = self._kb[record]
        if kb is None:
            kb = self._kb[True] = KernelBatch(self.sim, self.n, nt, record=True)
            plain = self._kb[False]
            kb.fs, kb.cs, kb.stk, kb.pre, kb.meta, kb.m = plain.fs, plain.cs, plain.stk, plain.pre, plain.meta, plain.m
        kb.resize(nt)
        self.kb = kb
        return kb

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
        kb = self._batch(nt, record)
        r, nz, mask = kb.r, kb.noise, kb.mask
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
        kb.m[:, _CHUNK_COLS] = new_accumulators(self.n)[:, _CHUNK_COLS]
        kb.set_gains(gains)
        was_ok = ~self.diverged()
        stop = kb.advance(0, nt)
        # the kernel's stop tick is relative to the chunk: make it the episode's tick
        newly = was_ok & self.diverged()
        kb.m[newly, L.M_STOP_TICK] = self.pos[newly] + stop[newly]
        adv = np.where(was_ok, np.minimum(stop, steps), 0)
        self.pos += np.where(was_ok, steps, 0)
        return kb.m.copy(), adv, (kb.out.copy() if record else None)
