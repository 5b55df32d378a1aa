"""Outer tracking loop (thesis ch. 6.3): PI C(z) on r − F(z) y0 (eqs. 6.9-6.12).

``C(z) = Kp + Ki/(1 − z⁻¹)`` (thesis 0.9, 0.215), ``F(z) = (1 − β)/(1 − β z⁻¹)``
(β = 0.8, corner ln(1/β)/(2π Ts) = 177.6 Hz). The integrator accumulates Ki·e so that
gain changes between ticks are bumpless; the PI's own step, ``u = Kp·e + (I + Ki·e)``, is written
inline in ``controller.controller_core`` (re-associated there for the kernel's dependency chain).
"""

from __future__ import annotations

import numba as nb


@nb.njit(cache=True, inline="always")
def feedback_filter(yf_prev, y, beta):
    """F(z): yf_k = β yf_{k−1} + (1 − β) y_k."""
    return beta * yf_prev + (1.0 - beta) * y
