"""The kernel's inputs and state for n stages, packed once: :class:`KernelBatch`.

The batch kernel (``loop/kernel.py``) takes 23 flat arrays. Every caller that runs it
(:class:`piezo_env.Simulator`, the environments' chunked episodes, the Bayesian tuner's
pruned evaluation, the benchmark) holds them here:

* the stage's constants, repeated per stage: stage vector ``P``, plant path coefficients
  ``B, A``, the plant's and the controller's Everett coefficients;
* the per-tick inputs, float64[n, n_t(, …)]: reference ``r`` [µm], feed-forward ``uff`` per
  actuator [V], pre-drawn ``noise`` (laser A, B [µm], AI V_e0, V_e1 [V]), scoring ``mask``;
* the gain schedule (``seg_start``, ``seg_gains``);
* the state: plant ``fs``, controller ``cs``, the four Preisach stacks, the metric
  accumulators ``m``, and the recording ``out`` (float64[n, n_t, NSIG] when recording).

:meth:`KernelBatch.advance` runs every stage from tick k0 to k1; the state carries over, so
a run can be continued chunk by chunk (a tuner's pruning step, an env's decision period).
"""

from __future__ import annotations

import numpy as np

from .. import layout as L
from ..control.gains import NG
from .kernel import batch_kernel

__all__ = ["KernelBatch"]


class KernelBatch:
    """n stages of one :class:`~piezo_env.Simulator`, ready for the batch kernel.

    :param sim: the twin (its packed constants and rest state are shared by all stages).
    :param n: number of stages (>= 1).
    :param n_ticks: length of the per-tick input arrays [ticks] (:meth:`resize` changes it).
    :param record: keep the recording ``out`` float64[n, n_ticks, NSIG] (else a dummy).
    """

    def __init__(self, sim, n: int, n_ticks: int, *, record: bool = False):
        if int(n) < 1:
            raise ValueError(f"n = {n}: need at least one stage")
        self.sim = sim
        self.n = int(n)
        self.record = bool(record)
        self.P = np.repeat(sim.P[None], self.n, axis=0)
        self.B = np.repeat(sim.B[None], self.n, axis=0)
        self.A = np.repeat(sim.A[None], self.n, axis=0)
        self.hcoef = np.repeat(sim.plant_coeffs[None], self.n, axis=0)
        self.ccoef = np.repeat(sim.controller_coeffs[None], self.n, axis=0)
        self.ctable = np.zeros((1, 1))
        self.kernel = batch_kernel(self.P)
        self.seg_start = np.zeros(1, np.int64)
        self.seg_gains = np.zeros((self.n, 1, NG))
        self.fs, self.cs, self.stk, self.pre, self.meta, self.m = sim.initial_state(self.n)
        self._rest = tuple(a[0].copy() for a in sim.initial_state(1))
        self.n_ticks = -1
        self.resize(n_ticks)

    # -- inputs -----------------------------------------------------------
    def resize(self, n_ticks: int) -> None:
        """(Re)allocate the per-tick inputs for ``n_ticks`` ticks (zeros); the state is kept."""
        n_ticks = int(n_ticks)
        if n_ticks < 1:
            raise ValueError(f"n_ticks = {n_ticks}: need at least one tick")
        if n_ticks == self.n_ticks:
            return
        self.n_ticks = n_ticks
        self.r = np.zeros((self.n, n_ticks))
        self.uff = np.zeros((self.n, n_ticks, 2))
        self.noise = np.zeros((self.n, n_ticks, L.NNOISE))
        self.mask = np.zeros((self.n, n_ticks), np.uint8)
        self.out = np.zeros((self.n, n_ticks if self.record else 1, L.NSIG))

    def set_gains(self, vectors) -> None:
        """One constant gain vector per stage, float64[n, NG] (``Gains.vector()`` layout)."""
        v = np.asarray(vectors, dtype=np.float64)
        if v.shape != (self.n, NG):
            raise ValueError(f"gains must be float64[{self.n}, {NG}], got shape {v.shape}")
        self.seg_start = np.zeros(1, np.int64)
        if self.seg_gains.shape != (self.n, 1, NG):
            self.seg_gains = np.zeros((self.n, 1, NG))
        self.seg_gains[:, 0, :] = v

    def set_schedule(self, starts, seg_gains) -> None:
        """A gain schedule shared in time by all stages: ``starts`` int64[n_seg] (first tick of
        each segment, starting at 0), ``seg_gains`` float64[n, n_seg, NG]."""
        st = np.ascontiguousarray(starts, dtype=np.int64)
        sg = np.ascontiguousarray(seg_gains, dtype=np.float64)
        if st.ndim != 1 or st.size < 1 or st[0] != 0 or sg.shape != (self.n, st.size, NG):
            raise ValueError(f"schedule: starts {st.tolist()} and gains of shape {sg.shape} do not fit "
                             f"{self.n} stages (need starts[0] = 0 and gains [{self.n}, {st.size}, {NG}])")
        self.seg_start, self.seg_gains = st, sg

    def set_noise(self, s: int, seed) -> None:
        """Stage ``s``'s noise: ``Simulator.noise(n_ticks, seed)``, the draws of ``Simulator.run``."""
        self.noise[s] = self.sim.noise(self.n_ticks, seed)

    # -- state ------------------------------------------------------------
    def reset(self, s: int | None = None) -> None:
        """Put stage ``s`` (every stage if None) at rest, accumulators cleared."""
        fs, cs, stk, pre, meta, m = self._rest
        idx = slice(None) if s is None else s
        self.fs[idx], self.cs[idx], self.stk[idx], self.pre[idx], self.meta[idx], self.m[idx] = fs, cs, stk, pre, meta, m

    def diverged(self) -> np.ndarray:
        """bool[n]: stages the kernel stopped (|y| beyond ``layout.DIVERGE_UM`` or not finite)."""
        return self.m[:, L.M_STATUS] != L.STATUS_OK

    # -- running ------------------------------------------------------------
    def advance(self, k0: int, k1: int) -> np.ndarray:
        """Run every stage from tick k0 to k1 (indices into the per-tick inputs).

        :returns: int64[n] tick at which each stage stopped (k1 unless it diverged).
        """
        if not 0 <= k0 <= k1 <= self.n_ticks:
            raise ValueError(f"advance({k0}, {k1}): ticks must satisfy 0 <= k0 <= k1 <= {self.n_ticks}")
        return self.kernel(int(k0), int(k1), self.P, self.B, self.A, self.sim.hkind, self.hcoef, self.sim.htable,
                           self.ccoef, self.ctable, self.r, self.uff, self.noise, self.seg_start, self.seg_gains,
                           self.mask, self.fs, self.cs, self.stk, self.pre, self.meta, self.m, self.out, self.record)

    def signals(self, s: int) -> dict[str, np.ndarray]:
        """Stage ``s``'s recorded signals (names of ``layout.SIGNALS``), copies."""
        if not self.record:
            raise ValueError("this batch does not record (KernelBatch(..., record=True))")
        return {name: self.out[s, :, i].copy() for i, name in enumerate(L.SIGNALS)}
