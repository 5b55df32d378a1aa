"""Pacing a loop on ``time.perf_counter_ns``: sleep while far from the deadline, spin close to it.

``time.sleep`` on Linux wakes 50-100 µs late (more on a loaded machine), a fifth to a half
of the 200 µs period, so a sleep alone cannot hold 5 kHz; spinning alone burns a core for
nothing. :func:`wait_until` sleeps until ``spin_ns`` before the deadline and spins the rest.
"""

from __future__ import annotations

import time

__all__ = ["wait_until", "SPIN_NS", "set_realtime_priority"]

SPIN_NS = 300_000
"""Spin (busy-wait) for the last 300 µs before a deadline; sleep before that."""


def wait_until(deadline_ns: int, spin_ns: int = SPIN_NS) -> int:
    """Return at (or just after) ``deadline_ns`` of ``perf_counter_ns``; returns the time then [ns]."""
    clock = time.perf_counter_ns
    now = clock()
    rest = deadline_ns - now
    if rest > spin_ns:
        time.sleep((rest - spin_ns) * 1e-9)
    while True:
        now = clock()
        if now >= deadline_ns:
            return now


def set_realtime_priority(priority: int | None) -> str:
    """Run this process under ``SCHED_FIFO`` at ``priority`` (1-99; None: leave it alone).

    Opt-in: on a shared machine a real-time process preempts everyone else (Linux still
    leaves them 5 % of each core by RT throttling). Needs root or CAP_SYS_NICE; returns a
    one-line description of what happened (never raises).
    """
    import os

    if priority is None:
        return "default scheduler"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (AttributeError, OSError, ValueError) as e:
        return f"SCHED_FIFO {priority} refused ({e}); default scheduler"
    return f"SCHED_FIFO {priority}"
