"""The calibrated default twin against the thesis's published chapter-7 numbers.

These compare with the thesis (an independent reference), not with numbers the twin
produced: the final configuration within ±50 % of Tables 7-10…7-13 on the edge path,
every run stable, and an extra sample of delay destabilising the loop (DIGEST, ch. 6.3).
"""

import pytest

from baselines.reproduce import acceptance, reproduce
from baselines.thesis import THESIS_RESULTS, thesis_gains
from piezo_env import Simulator, TwinParams, references


@pytest.fixture(scope="module")
def report():
    return reproduce(seeds=(0,), duration_s=0.6)


@pytest.mark.parametrize("ref", ["stair", "sine30", "sine60", "sine100"])
def test_final_configuration_within_50_percent_of_the_thesis(report, ref):
    c = report["checks"][ref]
    published = THESIS_RESULTS["lin_sync"][ref]["std_nm"]
    assert 0.5 <= c["ratio_to_thesis"] <= 1.5, (ref, c, published)


def test_every_thesis_run_is_stable_and_within_limits(report):
    for r in report["results"]:
        assert not r["diverged"], r
        assert r["counts"]["amplifier_limit"] == 0 and r["counts"]["daq_out_clip"] == 0, r
        assert r["error_std_nm"]["a"] < 50 and r["error_std_nm"]["b"] < 50, r


def test_sync_shrinks_the_edge_error_on_the_stair(report):
    assert report["checks"]["stair"]["nosync_over_sync_edge"] >= 2.5
    # on the sines the published sync PI attenuates a mismatch at the reference frequency
    # only ~1.2x (docs/CALIBRATION.md); still, sync must not make the edge worse
    for ref in ("sine30", "sine60", "sine100"):
        assert report["checks"][ref]["nosync_over_sync_edge"] > 1.0


def test_json_shape_matches_the_issue(report):
    r = report["results"][0]
    assert set(r["error_std_nm"]) == {"a", "b"} and len(r["error_range_nm"]["b"]) == 2
    assert r["config"] in ("none", "lin", "lin_sync") and r["reference"] in ("stair", "sine30", "sine60", "sine100")
    assert "sync_std_nm" in r and "thesis" in report


def test_one_extra_sample_of_delay_destabilises_the_thesis_loop():
    """The identified G already contains the loop's delay; one more sample breaks the outer loop."""
    ref = references.sine(30, 0.6)
    g = thesis_gains("sine30", "lin_sync")
    ok = Simulator().run(ref, g, seed=0, record=False).metrics
    bad = Simulator(TwinParams({"timing.extra_delay_samples": 1})).run(ref, g, seed=0, record=False).metrics
    assert ok["counts"]["amplifier_limit"] == 0
    assert bad["counts"]["amplifier_limit"] > 0 or bad["diverged"]
    assert bad["error_std_nm"]["b"] > 100 * ok["error_std_nm"]["b"]


def test_acceptance_flags_a_bad_result():
    fake = [{"config": "lin_sync", "reference": "sine30", "ratio_b": 2.0, "error_std_nm": {"a": 10, "b": 10}},
            {"config": "lin", "reference": "sine30", "error_std_nm": {"a": 10, "b": 11}}]
    c = acceptance(fake)["sine30"]
    assert not c["within_50pct"] and not c["sync_factor_ok"]
