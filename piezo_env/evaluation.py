"""Run these gains on these references and seeds, then average: the one evaluation routine.

Every place that scores gain sets on the twin with seeded noise calls :func:`evaluate`
(``piezo-lab evaluate --baseline``, its tuned table, ``piezo-lab compare``, the RL's
``evaluate_gains`` and ``scripts/calibrate_twin.py``): one kernel batch per reference, over
every gain set × every seed, and the seed average of the metrics dict in one place,
:func:`seed_average`.

>>> from piezo_env import Simulator, references
>>> from piezo_env.control.gains import Gains
>>> ref = references.sine(60.0, 0.2)
>>> [[sr]] = evaluate(Simulator(), [ref], [Gains()], seeds=(0, 1))
>>> len(sr.runs), sr.metrics["error_std_nm"]["b"] > 0
(2, True)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable, Iterator, Sequence

import numpy as np

from .control.gains import Gains, GainSchedule
from .errors import PiezoLabError
from .references import Reference
from .simulator import Result

__all__ = ["EvaluationError", "SeedRuns", "evaluate", "seed_average"]


class EvaluationError(PiezoLabError, ValueError):
    """The arguments of :func:`evaluate` do not fit together (lengths, empty seeds, no runner)."""


def seed_average(ms: Sequence[dict]) -> dict:
    """Metrics (``metrics.summarize`` dicts) of runs that differ only in the noise seed: the error
    std and RMS per path [nm], the sync std [nm] and the RMS effort per axis [V] averaged, the error
    ranges per path [nm] the union (lowest low, highest high), the counts summed, ``diverged`` if any
    run diverged."""
    if not ms:
        raise EvaluationError("seed_average: no runs to average")
    return {
        "error_std_nm": {p: float(np.mean([m["error_std_nm"][p] for m in ms])) for p in "ab"},
        "error_rms_nm": {p: float(np.mean([m["error_rms_nm"][p] for m in ms])) for p in "ab"},
        "error_range_nm": {p: [float(min(m["error_range_nm"][p][0] for m in ms)),
                               float(max(m["error_range_nm"][p][1] for m in ms))] for p in "ab"},
        "sync_std_nm": float(np.mean([m["sync_std_nm"] for m in ms])),
        "effort_rms_v": {k: float(np.mean([m["effort_rms_v"][k] for m in ms])) for k in ("u0", "u1")},
        "counts": {k: int(sum(m["counts"][k] for m in ms)) for k in ms[0]["counts"]},
        "diverged": any(m["diverged"] for m in ms),
    }


@dataclass
class SeedRuns:
    """One gain set at one reference on every seed: ``runs[i]`` is the run with ``seeds[i]``."""

    reference: Reference
    gains: Gains | GainSchedule
    runs: list[Result] = field(repr=False)

    @cached_property
    def metrics(self) -> dict:
        """The seed average of the runs' metrics (:func:`seed_average`)."""
        return seed_average([r.metrics for r in self.runs])


def _batch_runner(runner) -> Callable:
    if hasattr(runner, "run_batch"):
        return runner.run_batch
    if callable(runner):
        return runner
    raise EvaluationError(f"runner {runner!r}: needs a run_batch method (a Simulator) or to be a callable "
                          "(references, gains, seeds, record=, u_ff=) -> results")


def evaluate(runner, references: Sequence[Reference], gains: Sequence, seeds: Sequence[int], *,
             record: bool = False, u_ff: Sequence | None = None) -> Iterator[list[SeedRuns]]:
    """Run gain sets at references on noise seeds, one kernel batch per reference (gain sets × seeds).

    :param runner: a :class:`~piezo_env.simulator.Simulator` (anything with ``run_batch``) or a
        run-batch callable ``(references, gains, seeds, record=, u_ff=) -> [Result]``, e.g. a compared
        method's own loop, ``functools.partial(baseline.run, sim)``.
    :param references: the references; all stages of one batch share a reference, so they need not
        have the same length.
    :param gains: one entry per reference: a gain set (``Gains`` or ``GainSchedule``) or a list/tuple
        of them, all run at that reference.
    :param seeds: the noise seeds, the same for every reference and gain set.
    :param record: keep the signals of every run (``Result.signals``).
    :param u_ff: ``None``, or one feed-forward per reference [V] (``None`` or float[n_t] / float[n_t, 2],
        as ``Simulator.run``), shared by that reference's gain sets and seeds.
    :returns: an iterator that runs one reference's batch per step and yields its
        :class:`SeedRuns`, one per gain set in the order given (the arguments are checked at once).
    """
    run = _batch_runner(runner)
    references = list(references)
    gains = list(gains)
    seeds = [int(s) for s in seeds]
    if not seeds:
        raise EvaluationError("evaluate: no seeds (need at least one noise seed)")
    if len(gains) != len(references):
        raise EvaluationError(f"evaluate: {len(gains)} gain entries for {len(references)} references "
                              "(one gain set, or a list of them, per reference)")
    if u_ff is not None:
        u_ff = list(u_ff)
        if len(u_ff) != len(references):
            raise EvaluationError(f"evaluate: {len(u_ff)} feed-forwards for {len(references)} references")
    sets = [list(g) if isinstance(g, (list, tuple)) else [g] for g in gains]
    for ref, gs in zip(references, sets):
        if not gs:
            raise EvaluationError(f"evaluate: no gain set for reference {ref.name!r}")
    return _batches(run, references, sets, seeds, record, u_ff)


def _batches(run, references, sets, seeds, record, u_ff) -> Iterator[list[SeedRuns]]:
    n = len(seeds)
    for i, (ref, gs) in enumerate(zip(references, sets)):
        ff = None if u_ff is None or u_ff[i] is None else [u_ff[i]] * (len(gs) * n)
        runs = run([ref] * (len(gs) * n), [g for g in gs for _ in seeds], seeds * len(gs), record=record, u_ff=ff)
        yield [SeedRuns(ref, g, list(runs[j * n:(j + 1) * n])) for j, g in enumerate(gs)]
