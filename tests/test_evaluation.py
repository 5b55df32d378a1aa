"""The one evaluation routine (``piezo_env.evaluation``): one kernel batch per reference over gain
sets × seeds, and the seed average of the metrics dict."""

from __future__ import annotations

import math

import numpy as np
import pytest

from piezo_env import Gains, Simulator, references
from piezo_env.evaluation import EvaluationError, evaluate, seed_average
from baselines.thesis import thesis_gains


@pytest.fixture(scope="module")
def sim():
    return Simulator()


def test_evaluate_is_the_per_gain_seed_runs_and_their_mean(sim):
    """Each gain set's runs are bit for bit the runs of its own batch (the stages of a kernel batch
    are independent), and its metrics are the plain mean over the seeds."""
    refs = [references.sine(60.0, 0.2), references.sine(100.0, 0.15)]   # different lengths: one batch each
    gains = [[thesis_gains("sine60", "lin_sync"), thesis_gains("sine60", "none")], thesis_gains("sine100", "lin")]
    seeds = (3, 7)
    calls = []

    def runner(rs, gs, ss, record, u_ff):
        calls.append((len(rs), list(ss), record, u_ff))
        return sim.run_batch(rs, gs, ss, record=record, u_ff=u_ff)

    out = list(evaluate(runner, refs, gains, seeds))
    assert [c[:2] for c in calls] == [(4, [3, 7, 3, 7]), (2, [3, 7])]          # gains × seeds per reference
    assert [len(b) for b in out] == [2, 1]
    for ref, gs, batch in zip(refs, [gains[0], [gains[1]]], out):
        for g, sr in zip(gs, batch):
            assert sr.reference is ref and sr.gains is g
            alone = sim.run_batch([ref] * 2, [g] * 2, list(seeds))
            for r, a in zip(sr.runs, alone):
                assert r.seed == a.seed and r.metrics == a.metrics
            stds = [a.metrics["error_std_nm"]["b"] for a in alone]
            assert sr.metrics["error_std_nm"]["b"] == pytest.approx(sum(stds) / 2, rel=1e-15)
            assert sr.metrics["error_std_nm"]["b"] > 0 and stds[0] != stds[1]   # the seeds differ


def test_evaluate_takes_a_simulator_and_a_feedforward_per_reference(sim):
    ref = references.sine(30.0, 0.2)
    ff = 0.3 * np.sin(np.linspace(0.0, 6.0, ref.n))
    [[sr]] = evaluate(sim, [ref], [Gains()], (0,), u_ff=[ff], record=True)
    direct = sim.run(ref, Gains(), seed=0, record=True, u_ff=ff)
    assert sr.runs[0].metrics == direct.metrics
    assert np.array_equal(sr.runs[0].signals["u0"], direct.signals["u0"])
    [[plain]] = evaluate(sim, [ref], [Gains()], (0,))
    assert plain.runs[0].signals is None and plain.runs[0].metrics != direct.metrics  # the feed-forward acted


def test_seed_average_against_hand_computed_values():
    def m(std_b, lo, hi, clip, div):
        return {"error_std_nm": {"a": 1.0, "b": std_b}, "error_rms_nm": {"a": 2.0, "b": 2 * std_b},
                "error_range_nm": {"a": [-1.0, 1.0], "b": [lo, hi]}, "sync_std_nm": std_b / 2,
                "effort_rms_v": {"u0": 0.5, "u1": 0.25}, "diverged": div,
                "counts": {"daq_out_clip": clip, "amplifier_limit": 0}}

    avg = seed_average([m(3.0, -5.0, 4.0, 1, False), m(5.0, -2.0, 9.0, 2, True)])
    assert avg["error_std_nm"] == {"a": 1.0, "b": 4.0}
    assert avg["error_rms_nm"]["b"] == 8.0 and avg["sync_std_nm"] == 2.0
    assert avg["error_range_nm"]["b"] == [-5.0, 9.0]                      # the union of the ranges
    assert avg["counts"] == {"daq_out_clip": 3, "amplifier_limit": 0}    # summed
    assert avg["diverged"] is True
    assert seed_average([m(3.0, -5.0, 4.0, 0, False)])["diverged"] is False
    with pytest.raises(EvaluationError, match="no runs"):
        seed_average([])


def test_evaluate_names_bad_arguments(sim):
    ref = references.sine(60.0, 0.15)
    with pytest.raises(EvaluationError, match="no seeds"):
        evaluate(sim, [ref], [Gains()], ())
    with pytest.raises(EvaluationError, match="2 gain entries for 1 references"):
        evaluate(sim, [ref], [Gains(), Gains()], (0,))
    with pytest.raises(EvaluationError, match="no gain set for reference"):
        evaluate(sim, [ref], [[]], (0,))
    with pytest.raises(EvaluationError, match="feed-forwards"):
        evaluate(sim, [ref], [Gains()], (0,), u_ff=[None, None])
    with pytest.raises(EvaluationError, match="run_batch"):
        evaluate(42, [ref], [Gains()], (0,))
    assert isinstance(EvaluationError("x"), ValueError)
    assert math.isfinite(next(iter(evaluate(sim, [ref], [Gains()], (0,))))[0].metrics["sync_std_nm"])
