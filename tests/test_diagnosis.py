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
    assert all(v in EFFECTS + ("plant_dynamics", "none", "unexplained") for v in js["verdict"])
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

    from piezo_env.cli.kit import CliError
    from piezo_env.cli.diagnose import register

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

    from piezo_env.cli.diagnose import register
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


# ---------------------------------------------------------------- linear dynamics, split, coverage, cross-recording
def _wrong_g(scale_gain=1.3, scale_pole=1.3, scale_mode=0.7, scale_cross=0.7):
    """TwinParams whose G is wrong: DC gains × scale_gain, real-pole rate × scale_pole, mode frequency ×
    scale_mode (damping ratio kept), G10/G01 ratio × scale_cross (continuous-time conversions written here)."""
    p = TwinParams()
    ov = {}
    for g in ("g00", "g01", "g11"):
        pole, a1, a2 = p[f"mechanics.{g}_pole"], p[f"mechanics.{g}_a1"], p[f"mechanics.{g}_a2"]
        # the real pole sits at z = −pole on the negative real axis (near Nyquist): scale its distance
        # from the unit circle
        z = np.roots([1.0, a1, a2])[0]
        s = np.log(complex(z)) * 5000.0
        wn, zeta = abs(s) * scale_mode, -s.real / abs(s)
        s2 = complex(-zeta * wn, wn * math.sqrt(1 - zeta ** 2))
        z2 = np.exp(s2 / 5000.0)
        ov[f"mechanics.{g}_pole"] = math.copysign(1 - (1 - abs(pole)) * scale_pole, pole)
        ov[f"mechanics.{g}_a1"] = float(-2 * z2.real)
        ov[f"mechanics.{g}_a2"] = float(abs(z2) ** 2)
        ov[f"mechanics.{g}_gain"] = p[f"mechanics.{g}_gain"] * (scale_gain if g != "g01" else 1 / scale_gain)
    ov["mechanics.g10_ratio"] = p["mechanics.g10_ratio"] * scale_cross
    return TwinParams({**p.as_dict(), **ov})


def test_verdict_vocabulary_has_plant_dynamics():
    from piezo_env.diagnosis import VERDICTS

    assert set(VERDICTS) == set(EFFECTS) | {"plant_dynamics", "none", "unexplained"}


def test_interleaved_split_spreads_the_held_out_blocks_between_training_rows():
    from piezo_env.diagnosis.model import split_masks

    tr, te = split_masks(15000, 0.65, "interleaved")
    assert not np.any(tr & te) and np.all(tr | te)
    runs = np.flatnonzero(np.diff(np.r_[0, te.astype(int), 0]))
    starts, ends = runs[::2], runs[1::2]
    assert len(starts) == 5 and np.all(ends - starts == 1000)  # 15 blocks of 1000 rows, every third held out
    assert abs(tr.mean() - 2 / 3) < 1e-12
    assert all(tr[s - 1] for s in starts)  # every held-out block follows training rows
    tr, te = split_masks(1000, 0.65, "head")
    assert tr[:650].all() and te[650:].all()


def test_held_out_part_beyond_the_training_range_names_no_effect():
    rec, _ = make_recording("delay", excitation_kind="zigzag", duration_s=2.0, seed=3)
    d = {k: rec[k].copy() for k in rec.columns}
    n = d["u0"].size
    d["u0"][int(0.7 * n):] *= 1.6  # the last 30 % reaches amplitudes the first 65 % never saw
    r = diagnose(d, quick=True, split="head")
    assert r["coverage"]["ok"] is False
    assert r["verdict"] == ["unexplained"] and "outside the training range" in r["reason"]


def test_wrong_g_is_reported_as_plant_dynamics_not_as_a_nonlinear_effect():
    rec, _ = make_recording(None, excitation_kind="chirp", duration_s=2.5, seed=11)
    r = diagnose(rec, _wrong_g(), quick=True)
    assert r["verdict"] == ["plant_dynamics"]
    f = r["findings"][-1]
    assert f["effect"] == "plant_dynamics" and f["nrmse_test_after"] < 0.3 * f["nrmse_test_before"]
    # the exported G is the recording's (default twin), not the wrong nominal: G00's mode within 3 %
    # (the wrong nominal's is 30 % lower); its DC gain (scaled to the twin's own w) within 20 % and
    # closer than the wrong nominal's (+30 %): measured 17 % low, the gain is identified only as a
    # product with the calibrated loss
    p0 = TwinParams()

    def mode_hz(a1, a2):
        z = np.roots([1.0, a1, a2])[0]
        return abs(np.log(complex(z))) * 5000.0 / (2 * math.pi)

    def dc(k, n, p, a1, a2):
        return k * (1 + n) / ((1 + p) * (1 + a1 + a2))

    e = r["effects"]
    f_found = mode_hz(e["mechanics.g00_a1"], e["mechanics.g00_a2"])
    f_true = mode_hz(p0["mechanics.g00_a1"], p0["mechanics.g00_a2"])
    assert abs(f_found / f_true - 1) < 0.03
    g = [e[f"mechanics.g00_{k}"] for k in ("gain", "zero", "pole", "a1", "a2")]
    g_true = [p0[f"mechanics.g00_{k}"] for k in ("gain", "zero", "pole", "a1", "a2")]
    g_wrong = [_wrong_g()[f"mechanics.g00_{k}"] for k in ("gain", "zero", "pole", "a1", "a2")]
    assert abs(dc(*g) / dc(*g_true) - 1) < 0.20
    assert abs(dc(*g) / dc(*g_true) - 1) < abs(dc(*g_wrong) / dc(*g_true) - 1)
    TwinParams({**p0.as_dict(), **r["effects"]})


@pytest.mark.xfail(strict=True, reason="not met yet: the catalogue is searched on the wrong G first, and the "
                                       "term that absorbed the G error (resonance, rate dependence) survives the "
                                       "re-test (docs/DIAGNOSIS.md, limits)")
@pytest.mark.parametrize("scale", [1.3, 0.7])
def test_hidden_effect_survives_a_g_wrong_by_30_percent(scale):
    rec, truth = make_recording("delay", excitation_kind="chirp", duration_s=2.5, seed=1)
    r = diagnose(rec, _wrong_g(scale, scale, 2 - scale, 2 - scale), quick=True)
    assert r["verdict"][0] == "delay" and "plant_dynamics" in r["verdict"]
    assert r["findings"][0]["parameters"]["extra_delay_samples"] == truth["settings"]["timing.extra_delay_samples"]


def test_fit_on_one_recording_and_test_on_another():
    from piezo_env.diagnosis.synth import excitation
    from piezo_env.simulator import Simulator

    # A and B: the same twin and command, other noise; then B twice as fast (outside A's coverage)
    u0 = excitation("zigzag", 2.0, 5000.0, np.random.default_rng(4))
    sim = Simulator(TwinParams())

    def rec(u, seed):
        s = sim.open_loop(u, np.zeros_like(u), seed=seed).signals
        return {"t": np.arange(u.size) / 5000.0, "u0": u, "y0": s["y0_meas"]}

    a, b = rec(u0, 1), rec(u0, 2)
    r = diagnose(a, test=b, quick=True)
    assert r["recording"]["train_samples"] == u0.size and r["recording"]["test_samples"] == u0.size
    # B is explained by the model fitted on A, and nothing of the catalogue is named (the verdict is
    # `none`, or `unexplained` when B's start from rest leaves a structured residual)
    assert r["coverage"]["ok"] and r["verdict"] in (["none"], ["unexplained"]), r["reason"]
    assert r["final"]["nrmse_test"] < 2 * r["final"]["nrmse_train"] + 0.005
    fast = rec(u0[::2].copy(), 3)
    r = diagnose(a, test=fast, quick=True)
    assert not r["coverage"]["ok"] and r["verdict"] == ["unexplained"] and "faster" in r["reason"]
    c = {"u0": u0, "y0": b["y0"], "u1": u0, "y1": b["y0"]}
    with pytest.raises(DiagnosisError, match="laser channels"):
        diagnose(a, test=c)


def test_identify_twin_from_a_foreign_stage_recovers_its_extra_delay():
    from piezo_env.diagnosis.identified import identify_twin
    from piezo_env.foreign import identification_set, parse_stage_spec

    stage = parse_stage_spec("foreign:4:extra_delay=2")
    twin, summary = identify_twin(identification_set(stage, 0, short=True))
    assert stage.truth()["extra_delay_samples"] == 2
    assert twin["timing.extra_delay_samples"] == 2
    assert summary["steps"]["G"]["ve_lag_samples"] in (0, 1)


def test_cli_new_options_named_errors(tmp_path):
    import argparse

    from piezo_env.cli.kit import CliError
    from piezo_env.cli.diagnose import register
    from piezo_env.recording import write_recording

    rec, _ = make_recording(None, duration_s=0.5, seed=0)
    path = write_recording(rec, tmp_path / "a.csv")
    ap = argparse.ArgumentParser()
    register(ap.add_subparsers())
    for argv, msg in ((["diagnose"], "needs a recording"),
                      (["diagnose", "--fit", str(path)], "--fit A needs --test B"),
                      (["diagnose", str(path), "--test", str(tmp_path / "nope.csv")], "nope.csv"),
                      (["diagnose", str(path), "--identify-from", str(tmp_path / "iddir")], "iddir")):
        a = ap.parse_args(argv)
        with pytest.raises(CliError, match=msg):
            a.func(a)
