"""Episodes of n stages on the kernel (the simulation backend of the envs).

:class:`StageBatch` holds the packed arrays of :class:`~piezo_env.simulator.Simulator`
(parameters, plant coefficients, Everett coefficients) in a
:class:`~piezo_env.loop.batch.KernelBatch`, the state of ``n`` stages, and each stage's
whole episode: its reference ``R[s]``, noise ``NZ[s]`` and scoring mask ``MK[s]``, written once
at :meth:`StageBatch.start`. A decision period is run in place on those rows
(:func:`~piezo_env.envs.step_kernel.advance_stages`): stages may be at different ticks of different
episodes, and no per-period copy is made. The period's accumulators replace ``m`` (the
divergence status is kept: a diverged stage is not advanced again until it is reset).

A period of a continuing stage is bit-equal to the same ticks of one whole-episode run:
the kernel's state lives in the arrays and the tick index only addresses r, noise and mask.
"""

from __future__ import annotations

import numpy as np

from ..control.gains import NG
from .. import layout as L
from ..loop.batch import KernelBatch
from ..references import Reference
from ..simulator import Simulator
from .step_kernel import I_ADV, I_LEN, I_POS, NI, advance_plain, advance_stages, pack


class StageBatch:
    """n independent stages advanced period by period.

    :param sim: the twin (its packed arrays are shared by all stages).
    :param n: number of stages.
    """

    def __init__(self, sim: Simulator, n: int):
        if n < 1:
            raise ValueError(f"n = {n}: need at least one stage")
        self.sim = sim
        self.n = n
        self.kb = KernelBatch(sim, n, 1)       # the constants and the state (its per-tick inputs unused)
        #: a stage has the output-side effects on: the kernel's effects variant runs
        self.fx = bool(np.any(self.kb.P[:, L.P_FX] != 0.0))
        self.refs: list[Reference | None] = [None] * n
        #: per-stage integers (``step_kernel.I_*``): position, reference length, decision period, ...
        self.I = np.zeros((n, NI), np.int64)
        self.seg_gains = np.zeros((n, 1, NG))
        self.record = False
        self.cap = 0
        #: counts reallocations of the episode arrays (callers that keep references compare it)
        self.version = 0
        self._grow(1)

    # the state: accumulators, plant and controller state
    m = property(lambda self: self.kb.m)
    fs = property(lambda self: self.kb.fs)
    cs = property(lambda self: self.kb.cs)
    pos = property(lambda self: self.I[:, I_POS], doc="int64[n] next tick of each stage's episode (a view)")
    length = property(lambda self: self.I[:, I_LEN], doc="int64[n] ticks of each stage's reference (a view)")

    def _grow(self, cap: int) -> None:
        """Room for episodes of ``cap`` ticks (the rows written so far kept)."""
        old = self.cap
        R, NZ, MK = np.zeros((self.n, cap)), np.zeros((self.n, cap, L.NNOISE)), np.zeros((self.n, cap), np.uint8)
        if old:
            R[:, :old], NZ[:, :old], MK[:, :old] = self.R, self.NZ, self.MK
        self.R, self.NZ, self.MK = R, NZ, MK
        self.UFF = np.zeros((cap, 2))          # no feed-forward: one zero row per tick, shared by all stages
        self.cap = cap
        self._alloc_out()

    def _alloc_out(self) -> None:
        """(Re)allocate the recording and pack the episode arrays: ``R``, ``NZ``, ``UFF`` and ``OUT`` are
        views of one float64 buffer ``EB`` (layout ``elay``, rows of ``step_kernel``'s ``LAY``), so
        that the compiled env step takes one array for them."""
        self.version += 1
        OUT = np.zeros((self.n, self.cap if self.record else 1, L.NSIG))
        self.EB, (self.R, self.NZ, self.UFF, self.OUT), self.elay = pack([self.R, self.NZ, self.UFF, OUT],
                                                                          np.float64)

    def set_record(self, record: bool) -> None:
        """Record the signals of the ticks run from now on (``OUT[s, k]`` at the episode's tick k)."""
        if bool(record) != self.record:
            self.record = bool(record)
            self._alloc_out()

    # -- episodes -------------------------------------------------------
    def start(self, s: int, reference: Reference, noise_seed: int) -> None:
        """Put stage ``s`` at rest at tick 0 of ``reference``; noise = ``Simulator.noise(n_t, noise_seed)``."""
        if reference.kind != "position":
            raise ValueError(f"reference {reference.name!r} is a {reference.kind} reference; the env tracks positions (µm)")
        if abs(reference.sample_rate_hz - 1.0 / self.sim.ts) > 1e-9:
            raise ValueError(f"reference {reference.name} is sampled at {reference.sample_rate_hz} Hz, the twin at {1 / self.sim.ts} Hz")
        n_t = reference.n
        if n_t > self.cap:
            self._grow(n_t)
        self.kb.reset(s)
        self.refs[s] = reference
        self.R[s, :n_t] = reference.values
        self.NZ[s, :n_t] = self.sim.noise(n_t, noise_seed)
        self.MK[s, :n_t] = reference.mask
        self.I[s, I_POS] = 0
        self.I[s, I_LEN] = n_t

    def remaining(self) -> np.ndarray:
        return self.length - self.pos

    def diverged(self) -> np.ndarray:
        return self.kb.diverged()

    def run_period(self, n_ticks: int) -> None:
        """Advance every stage one period of up to ``n_ticks`` ticks with the gains in ``seg_gains[:, 0]``
        (:func:`~piezo_env.envs.step_kernel.advance_stages`)."""
        kb, sim = self.kb, self.sim
        if any(r is None for r in self.refs):
            raise RuntimeError(f"stage {self.refs.index(None)} has no episode: call start() first")
        run = advance_stages if (self.record or self.fx) else advance_plain
        run(kb.P, kb.B, kb.A, sim.hkind, kb.hcoef, sim.htable, kb.ccoef, kb.ctable, self.R, self.UFF, self.NZ,
            self.MK, self.OUT, self.record, self.seg_gains, kb.fs, kb.cs, kb.stk, kb.pre, kb.meta, kb.m, self.I,
            int(n_ticks))

    def advance(self, gains: np.ndarray, n_ticks: int, record: bool = False):
        """Run every stage for ``min(n_ticks, its remaining ticks)`` ticks with ``gains[s]``.

        Stages with fewer remaining ticks than the period get their last reference sample
        held, zero noise and an unscored mask for the padding; their position stops at
        their reference's end.

        :param gains: float64[n, NG] gain vectors (``Gains.vector()`` layout).
        :returns: (accumulators float64[n, NM] of this period (a copy), ticks advanced int64[n],
            signals float64[n, L, NSIG] (the ticks advanced; zeros after them), or None).
        """
        gains = np.asarray(gains, dtype=np.float64)
        if gains.shape != (self.n, NG):
            raise ValueError(f"gains must be float64[{self.n}, {NG}], got shape {gains.shape}")
        if int(n_ticks) < 1:
            raise ValueError(f"n_ticks = {n_ticks}: need at least one tick")
        self.set_record(record)
        start = self.pos.copy()
        self.seg_gains[:, 0, :] = gains
        self.run_period(n_ticks)
        adv = self.I[:, I_ADV].copy()
        sig = None
        if record:
            nt = int(min(n_ticks, max(int((self.length - start).max()), 1)))
            sig = np.zeros((self.n, nt, L.NSIG))
            for s in range(self.n):
                k, q = int(start[s]), int(adv[s])
                sig[s, :q] = self.OUT[s, k:k + q]
        return self.kb.m.copy(), adv, sig
