"""Hysteresis linearization compensator (thesis ch. 6.1.2, Fig. 6-5, eqs. 6.3-6.7, 8.4).

Per axis: the rate-independent Preisach model Prsh of the voltage loss, its one-sample
difference ``Prsh_diff(c) = Prsh(c_k) − Prsh(c_{k−1})`` (eq. 8.4), times the
frequency-dependent gain K_A (eq. 6.7), low-pass filtered by
``F1(z) = (1 − β1)/(1 − β1 z⁻¹)``; the result u_cmp is added to the command,
``u = c + u_cmp`` (eq. 6.3). The aim is ``u_remain = ψ·u_ctrl`` (linearization), not
cancellation of the loss.
"""

from __future__ import annotations

import numba as nb


@nb.njit(cache=True, inline="always")
def compensator_step(prsh_now, prsh_prev, f1_prev, k_a, beta_f1):
    """One tick of F1(K_A · Prsh_diff): returns the new filter output u_cmp [V]."""
    return beta_f1 * f1_prev + (1.0 - beta_f1) * k_a * (prsh_now - prsh_prev)


@nb.njit(cache=True, inline="always")
def compensator_output(prsh_now, prsh_prev, f1_prev, k_a, beta_f1, on):
    """``on · compensator_step(...)``, the term added to the command [V] (``on`` = 1 or 0).

    Same value, re-associated for the loop's dependency chain: the new Preisach output
    ``prsh_now`` is followed by one multiply and one add, ``(on·k)·P_now + (on·β1·f1 −
    on·k·P_prev)`` with ``k = (1 − β1)·K_A``, instead of a subtract, two multiplies and an
    add (equal up to the last bits; the reference in ``loop/reference.py`` does the same).
    """
    kf = (1.0 - beta_f1) * k_a
    return (on * kf) * prsh_now + ((on * beta_f1) * f1_prev - (on * kf) * prsh_prev)
