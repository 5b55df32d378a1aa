"""The console entry point: subcommands, recordings, JSON, and clean errors."""

import json
import math

import numpy as np
import pytest

from piezo_env.cli import main


def test_simulate_writes_a_recording_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "rec.csv"
    assert main(["simulate", "--reference", "sine45", "--duration", "0.15", "--out", str(out), "--json", str(tmp_path / "m.json")]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == "# format: piezo-lab-recording/1"
    header = next(l for l in lines if not l.startswith("#"))
    assert header.split(",") == ["t", "u0", "y0", "u1", "y1", "ve0", "ve1", "r"]
    data = np.loadtxt(out, delimiter=",", skiprows=lines.index(header) + 1)
    assert data.shape == (750, 8)
    np.testing.assert_allclose(np.diff(data[:, 0]), 2e-4, rtol=1e-6)
    m = json.loads((tmp_path / "m.json").read_text())
    assert set(m["error_std_nm"]) == {"a", "b"}
    assert main(["simulate", "--reference", "sine45", "--duration", "0.15", "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err


def test_bad_parameter_file_is_a_named_error(tmp_path, capsys):
    p = tmp_path / "twin.toml"
    p.write_text("[charge]\nc_e_uF = -3.0\n")
    assert main(["simulate", "--params", str(p), "--duration", "0.15"]) == 2
    err = capsys.readouterr().err
    assert "charge.c_e_uF" in err and "Traceback" not in err


def test_unknown_reference_and_bad_option(capsys):
    assert main(["simulate", "--reference", "square"]) == 2
    assert "unknown reference" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["evaluate", "--seeds", "a,b"])


def test_help_names_units(capsys):
    for cmd in ("simulate", "evaluate", "bench"):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
    text = capsys.readouterr().out
    for unit in ("µm", "[s]", "Hz", "[V]", "nm", "MB"):
        assert unit in text, unit


def test_stability_command(tmp_path, capsys):
    assert main(["stability", "--json", str(tmp_path / "s.json")]) == 0
    out = capsys.readouterr().out
    assert "‖M‖∞" in out and "stable" in out
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["stable"] is True and data["hinf"] > 0
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"kp": 0.9, "ki": 0.215, "beta_f1": 1.2}))
    assert main(["stability", "--gains", str(g)]) == 2
    assert "beta_f1" in capsys.readouterr().err


def test_simulate_identify_simulate_round_trip(tmp_path, capsys):
    """Twin recordings → piezo-lab identify → a parameter set the twin loads, close to the truth."""
    from piezo_env import TwinParams

    d = tmp_path
    for ref, axis, name in (("ramp", "0", "ramp"), ("zigzag", "0", "zz"), ("chirp", "0", "c0"), ("chirp", "1", "c1")):
        assert main(["simulate", "--reference", ref, "--drive-axis", axis, "--out", str(d / f"{name}.csv")]) == 0
    assert main(["identify", "--ramp", str(d / "ramp.csv"), "--zigzag", str(d / "zz.csv"), "--chirp0", str(d / "c0.csv"),
                 "--chirp1", str(d / "c1.csv"), "--gamma", "twin", "--out", str(d / "id.toml")]) == 0
    p = TwinParams.load(d / "id.toml")
    truth = TwinParams()
    assert p["charge.t_em"] == pytest.approx(truth["charge.t_em"], rel=0.02)
    assert p["mechanics.g10_ratio"] == pytest.approx(truth["mechanics.g10_ratio"], rel=0.05)
    assert p["hysteresis.coeffs"][0] == pytest.approx(truth["hysteresis.coeffs"][0], abs=0.02)
    assert main(["identify"]) == 2
    assert "at least one" in capsys.readouterr().err


def test_bench_quick_reports_every_figure(tmp_path, capsys):
    """A smoke run of `piezo-lab bench --quick`: every figure is measured and written (speed
    itself is not asserted here: these machines are shared; the figures are in README)."""
    assert main(["bench", "--quick", "--repeat", "1", "--no-fail", "--json", str(tmp_path / "b.json")]) == 0
    out = json.loads((tmp_path / "b.json").read_text())
    for key in ("closed_loop_ticks_per_s", "simulator_run_ticks_per_s", "reference_ticks_per_s", "speedup",
                "preisach_samples_per_s", "batch64_ticks_per_s", "peak_memory_mb_10s_episode", "small_gain_ms",
                "small_gain_vs_episode"):
        assert math.isfinite(out[key]) and out[key] > 0, key
    assert out["speedup"] == pytest.approx(out["closed_loop_ticks_per_s"] / out["reference_ticks_per_s"])
    for key, target in out["targets"].items():
        assert out["pass"][key] == (out[key] >= target)
    assert "robust-stability check" in capsys.readouterr().out
