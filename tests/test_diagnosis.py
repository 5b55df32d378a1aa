"""Tests of the mismatch diagnosis (piezo_env/diagnosis, docs/DIAGNOSIS.md)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from piezo_env.diagnosis import EFFECTS, FORMAT, DiagnosisError, diagnose
from piezo_env.diagnosis.stats import benjamini_hochberg, holm, ljung_box, prewhitened_xcorr
from piezo_env.diagnosis.synth import make_recording
from piezo_env.params import TwinParams


# ---------------------------------------------------------------- statistics against closed forms
def test_ljung_box_matches_plain_formula_and_chi2():
    from scipy.stats import chi2

    rng = np.random.default_rng(1)
    x = rng.normal(size=300)
    q, p = ljung_box(x, 10)
    xm = x - x.mean()
    den = sum(v * v for v in xm)
    qq = 0.0
    for k in range(1, 11):
        rk = sum(xm[i] * xm[i + k] for i in range(len(x) - k)) / den
        qq += rk * rk / (len(x) - k)
    qq *= len(x) * (len(x) + 2)
    assert q == pytest.approx(qq, rel=1e-10)
    assert p == pytest.approx(chi2.sf(qq, 10), rel=1e-10)


def test_ljung_box_white_noise_pvalues_uniform_and_ar1_rejected():
    rng = np.random.default_rng(2)
    ps = np.array([ljung_box(rng.normal(size=400), 10)[1] for _ in range(400)])
    # under H0 the p-values are uniform: 5 % rejections (binomial sd 1.1 %), deciles ~ 10 %
    assert 0.02 < np.mean(ps < 0.05) < 0.09
    assert 0.3 < np.median(ps) < 0.7
    e = rng.normal(size=2000)
    ar = np.empty_like(e)
    ar[0] = e[0]
    for k in range(1, e.size):
        ar[k] = 0.5 * ar[k - 1] + e[k]
    assert ljung_box(ar, 10)[1] < 1e-10


def test_holm_and_bh_hand_examples():
    p = [0.01, 0.04, 0.03, 0.2]
    # Holm: sorted 0.01·4, 0.03·3, 0.04·2, 0.2·1 with running max
    assert np.allclose(holm(p), [0.04, 0.09, 0.09, 0.2])
    # BH: sorted p·m/rank with running min from the top
    assert np.allclose(benjamini_hochberg(p), [0.04, 0.0533333, 0.0533333, 0.2], atol=1e-6)


def test_prewhitened_xcorr_bound_holds_for_coloured_independent_signals():
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(40):
        u = np.cumsum(rng.normal(size=3000)) * 0.01 + np.sin(np.arange(3000) * 0.01)
        e = np.convolve(rng.normal(size=3000), np.ones(20) / 20, mode="same")  # strongly coloured residual
        _l, _r, p, _b = prewhitened_xcorr(u, e, 20)
        hits += np.min(p) * 21 < 0.05  # Bonferroni over lags
    assert hits <= 6  # ≈ 5 % expected; unprewhitened correlation of two random walks would reject most


# ---------------------------------------------------------------- simulator against the twin
def test_nominal_simulator_equals_the_twin_kernel():
    from piezo_env.diagnosis.model import RecordingModel
    from piezo_env.diagnosis.synth import excitation
    from piezo_env.simulator import Simulator

    p = TwinParams({"sensing.laser_noise_nm": 0.0, "sensing.ai_noise_v": 0.0})
    u0 = excitation("chirp", 0.6, 5000.0, np.random.default_rng(0))
    u1 = excitation("stair", 0.6, 5000.0, np.random.default_rng(1))
    sig = Simulator(p).open_loop(u0, u1, seed=0).signals
    m = RecordingModel(np.column_stack([u0, u1]), [sig["y0"], sig["y1"]], None, np.arange(u0.size) / 5000, 5000.0,
                       p, 0.65)
    pred = m.predict_nominal()
    assert np.max(np.abs(pred[0] - sig["y0"])) < 1e-9
    assert np.max(np.abs(pred[1] - sig["y1"])) < 1e-9


# ---------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def null_result():
    rec, _ = make_recording(None, excitation_kind="chirp", duration_s=2.5, seed=11)
    return diagnose(rec, quick=True)


def test_null_run_gives_none_and_the_json_schema(null_result):
    from piezo_env.diagnosis.report import to_json

    r = null_result
    assert r["verdict"] == ["none"]
    js = json.loads(json.dumps(to_json(r)))
    assert list(js) == ["format", "nominal", "localization", "findings", "verdict"]
    assert set(js["nominal"]) == {"nrmse_train", "nrmse_test"}
    assert json.loads(json.dumps(to_json(r, full=True)))["candidates"]
    assert js["format"] == FORMAT
    assert set(js["nominal"]) >= {"nrmse_train", "nrmse_test"}
    for loc in js["localization"]:
        assert loc["kind"] in ("time", "band", "region") and isinstance(loc["where"], str)
        assert 0 <= loc["residual_share"] <= 1
    assert isinstance(js["findings"], list)
    assert all(v in EFFECTS + ("none", "unexplained") for v in js["verdict"])
    # calibration removes the perturbation-free twin's misfit down to the laser noise (1.25 nm)
    assert js["nominal"]["nrmse_test"] < 0.01


@pytest.mark.parametrize("effect,exc", [("delay", "chirp"), ("creep", "stair")])
def test_hidden_effect_is_found_and_improves_the_held_out_fit(effect, exc):
    rec, truth = make_recording(effect, excitation_kind=exc, duration_s=3.0, seed=1)
    assert truth["contribution_rms"] < truth["nominal_misfit_rms"]  # concealed
    r = diagnose(rec, quick=True)
    assert r["verdict"][0] == effect
    f = r["findings"][0]
    assert f["nrmse_test_after"] < 0.5 * f["nrmse_test_before"]
    assert f["delta_bic"] < -10
    if effect == "delay":
        assert f["parameters"]["extra_delay_samples"] == truth["settings"]["timing.extra_delay_samples"]
        assert r["effects"]["effects.delay_samples"] == truth["settings"]["timing.extra_delay_samples"]
    # the effects section loads as twin parameters
    TwinParams(r["effects"])


def test_bad_input_named_errors():
    rec, _ = make_recording(None, duration_s=0.5, seed=0)
    d = {k: rec[k] for k in rec.columns if k != "y0"}
    with pytest.raises(DiagnosisError, match="y0"):
        diagnose(d)
    d = {k: rec[k].copy() for k in rec.columns}
    d["u0"][123] = np.nan
    with pytest.raises(DiagnosisError, match=r"u0.*row 124"):
        diagnose(d)
    d = {k: rec[k] for k in rec.columns}
    d["u1"] = rec["u0"]
    d.pop("y1", None)
    with pytest.raises(DiagnosisError, match="u1 and y1"):
        diagnose(d)
    with pytest.raises(DiagnosisError, match="train_frac"):
        diagnose(rec, train_frac=0.99)
    d = {k: rec[k][:100] for k in rec.columns}
    with pytest.raises(DiagnosisError, match="samples"):
        diagnose(d)


def test_cli_missing_file_is_a_cli_error(tmp_path):
    import argparse

    from piezo_env.cli import CliError
    from piezo_env.diagnosis.cli import register

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    register(sub)
    a = ap.parse_args(["diagnose", str(tmp_path / "nope.csv")])
    with pytest.raises(CliError, match="nope.csv"):
        a.func(a)


def test_effects_section_toml_round_trip(tmp_path):
    p = TwinParams({"effects.delay_samples": 2, "effects.creep_per_decade": 0.012, "effects.cyclic_period_um": 0.3164})
    assert TwinParams()["effects.g10_scale"] == 1.0 and TwinParams()["effects.delay_samples"] == 0
    path = p.save(tmp_path / "t.toml")
    q = TwinParams.load(path)
    assert q.as_dict() == p.as_dict()
    assert not math.isnan(q["effects.creep_per_decade"])


def test_structured_residual_outside_the_catalogue_is_unexplained_and_located():
    # a 37 Hz disturbance uncorrelated with the command: no candidate explains it
    rec, _ = make_recording(None, excitation_kind="zigzag", duration_s=3.0, seed=5)
    d = {k: rec[k].copy() for k in rec.columns}
    d["y0"] = d["y0"] + 0.004 * np.sin(2 * np.pi * 37.0 * d["t"])
    r = diagnose(d, quick=True)
    assert r["verdict"] == ["unexplained"]
    assert r["localization"][0]["kind"] == "band" and r["localization"][0]["where"].startswith("10 Hz")
    assert r["localization"][0]["residual_share"] > 0.5


def test_cli_end_to_end_writes_schema_json_report_and_params(tmp_path):
    import argparse

    from piezo_env.diagnosis.cli import register
    from piezo_env.recording import write_recording

    rec, truth = make_recording("delay", excitation_kind="zigzag", duration_s=2.0, seed=3)
    path = write_recording(rec, tmp_path / "rec.csv")
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    register(sub)
    a = ap.parse_args(["diagnose", str(path), "--json", str(tmp_path / "d.json"), "--report", str(tmp_path / "rep"),
                       "--params-out", str(tmp_path / "twin.toml"), "--quick"])
    assert a.func(a) == 0
    js = json.loads((tmp_path / "d.json").read_text())
    assert js["format"] == FORMAT and js["verdict"] == ["delay"]
    assert (tmp_path / "rep" / "diagnosis.md").exists() and (tmp_path / "rep" / "diagnosis_time.png").exists()
    assert TwinParams.load(tmp_path / "twin.toml")["effects.delay_samples"] == 1
