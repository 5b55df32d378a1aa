"""Measurement-based hysteresis observer (thesis eq. 6.2).

``u_remain = (c_e V_e − T_em y) / c_p + V_e``, evaluated exactly as printed: one stack's
c_p and the measured displacement y. For the two stacks in parallel (eqs. 4.10-4.11) this
reads ``2 u_p + V_e``, i.e. about twice the effective voltage; ``docs/MODEL.md`` shows that
this is how the thesis's ψ = 0.66 is consistent with the plant gains. The controller
does not feed the observer back; it serves the linearization plots (Fig. 7-1…7-3) and
the environment's observation.
"""

from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, inline="always")
def observe_u_remain(v_e, y_um, c_e_uF, t_em, c_p_uF):
    """Eq. 6.2 [piezo-side V]: (c_e V_e − T_em y)/c_p + V_e."""
    return np.divide(c_e_uF * v_e - t_em * y_um, c_p_uF) + v_e
