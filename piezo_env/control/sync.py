"""Synchronisation of the two actuators (thesis ch. 6.2, eq. 6.8, Fig. 6-9, eq. 6.13).

Master command: both axes receive the outer loop's u_ctrl. A cross-coupled PI
``D(z) = Dp + Di/(1 − z⁻¹)`` acts on the position difference Δy = y0 − y1 and corrects

* ``SYNC_STAGE2`` (Fig. 6-9/6-10): stage 2 only, c1 = m1 + D·Δy;
* ``SYNC_BOTH`` (eq. 6.13): c0 = m0 − D·Δy, c1 = m1 + D·Δy;
* ``SYNC_MASTER_SLAVE`` (master-slave, Lorenz/Koren's second approach, ch. 1.2): c0 = m0,
  c1 = D·Δy + u_ff1: the slave follows the master's measured position with its own PI D.

m_i = u_ctrl + u_ff,i is axis i's master command (u_ff,i = 0 in the thesis loop).
"""

from __future__ import annotations

import numba as nb

from .gains import SYNC_BOTH, SYNC_MASTER_SLAVE, SYNC_STAGE2


@nb.njit(cache=True, inline="always")
def sync_step(m0, m1, u_ff1, dy, integ, dp, di, mode):
    """Returns (c0, c1, new integrator state) for Δy = y0 − y1 [µm].

    :param m0, m1: the master command of each axis, u_ctrl + u_ff,i [V] (equal unless a
        per-axis feed-forward drives the axes apart, e.g. a one-axis open-loop run).
    :param u_ff1: feed-forward of axis 1 [V]: the master-slave slave adds it to its own PI.
    """
    if mode == SYNC_STAGE2 or mode == SYNC_BOTH:
        integ = integ + di * dy
        d = dp * dy + integ
        if mode == SYNC_BOTH:
            return m0 - d, m1 + d, integ
        return m0, m1 + d, integ
    if mode == SYNC_MASTER_SLAVE:
        integ = integ + di * dy
        return m0, (dp * dy + integ) + u_ff1, integ
    return m0, m1, integ
