"""Synchronisation of the two actuators (thesis ch. 6.2, eq. 6.8, Fig. 6-9, eq. 6.13).

Master command: both axes receive the outer loop's u_ctrl. A cross-coupled PI
``D(z) = Dp + Di/(1 − z⁻¹)`` acts on the position difference Δy = y0 − y1 and corrects

* ``SYNC_STAGE2`` (Fig. 6-9/6-10): stage 2 only, c1 = u_ctrl + D·Δy;
* ``SYNC_BOTH`` (eq. 6.13): c0 = u_ctrl − D·Δy, c1 = u_ctrl + D·Δy;
* ``SYNC_MASTER_SLAVE`` (master-slave, Lorenz/Koren's second approach, ch. 1.2): c0 = u_ctrl,
  c1 = D·Δy: the slave follows the master's measured position with its own PI D.
"""

from __future__ import annotations

import numba as nb

from .gains import SYNC_BOTH, SYNC_MASTER_SLAVE, SYNC_STAGE2


@nb.njit(cache=True, inline="always")
def sync_step(u_ctrl, dy, integ, dp, di, mode):
    """Returns (c0, c1, new integrator state) for Δy = y0 − y1 [µm]."""
    if mode == SYNC_STAGE2 or mode == SYNC_BOTH:
        integ = integ + di * dy
        d = dp * dy + integ
        if mode == SYNC_BOTH:
            return u_ctrl - d, u_ctrl + d, integ
        return u_ctrl, u_ctrl + d, integ
    if mode == SYNC_MASTER_SLAVE:
        integ = integ + di * dy
        return u_ctrl, dp * dy + integ, integ
    return u_ctrl, u_ctrl, integ
