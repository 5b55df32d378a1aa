"""The console entry point: subcommands, recordings, JSON, and clean errors."""

import json
import sys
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
    # the thesis gains: nominally stable, but ‖M‖∞ > 1 at W = ψ: not certified, exit 1
    assert main(["stability", "--json", str(tmp_path / "s.json")]) == 1
    out = capsys.readouterr().out
    assert "‖M‖∞" in out and "NOT certified" in out
    data = json.loads((tmp_path / "s.json").read_text())
    assert data["stable"] is True and data["hinf"] > 1 and data["robust"] is False
    # a smaller uncertainty weight certifies the same gains: exit 0
    assert main(["stability", "--weight", "0.1"]) == 0
    assert "robustly stable" in capsys.readouterr().out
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
                "small_gain_vs_episode", "csv_read_s", "csv_pandas_s", "csv_read_vs_pandas"):
        assert math.isfinite(out[key]) and out[key] > 0, key
    assert out["speedup"] == pytest.approx(out["closed_loop_ticks_per_s"] / out["reference_ticks_per_s"])
    assert out["csv_read_vs_pandas"] == pytest.approx(out["csv_read_s"] / out["csv_pandas_s"])
    assert out["setup"]["csv_rows"] == 30000
    for key, target in out["targets"].items():
        assert out["pass"][key] == (out[key] <= target if key == "csv_read_vs_pandas" else out[key] >= target), key
    text = capsys.readouterr().out
    assert "robust-stability check" in text and "x pandas.read_csv" in text


def test_version(capsys):
    import piezo_env

    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"piezo-lab {piezo_env.__version__}"


def test_missing_extra_is_one_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    """A command whose extra is not installed: exit 2 and one line naming the extra, no traceback
    (.ci/minimal-install.sh checks the same on a real core-only install)."""
    import builtins

    real_import = builtins.__import__

    def no_optuna(name, *args, **kw):
        if name == "optuna" or name.startswith("optuna."):
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return real_import(name, *args, **kw)

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(builtins, "__import__", no_optuna)
    for mod in [m for m in sys.modules if m == "optuna" or m.startswith("optuna.")]:
        monkeypatch.delitem(sys.modules, mod)
    assert main(["tune", "--frequencies", "30", "--trials", "2", "--out", "t.json", "--no-progress"]) == 2
    err = capsys.readouterr().err
    errors = [ln for ln in err.splitlines() if "error" in ln]
    assert len(errors) == 1 and "Traceback" not in err and not (tmp_path / "t.json").exists()
    assert errors[0].startswith("piezo-lab tune: error:") and "pip install 'piezo-lab[tune]'" in errors[0]
    assert "optuna" in errors[0]


def test_missing_extra_message_follows_a_reraised_import_error():
    from piezo_env.extras import missing_extra_message

    try:
        try:
            import torch_not_there  # noqa: F401
        except ModuleNotFoundError as e:
            e.name = "torch"
            raise ImportError("reading this needs torch") from None
    except ImportError as err:
        assert "pip install 'piezo-lab[rl]'" in missing_extra_message(err)
    assert missing_extra_message(ModuleNotFoundError("x", name="no_such_module")) is None


def test_help_names_no_issue_numbers():
    """Users do not have the issue tracker: help texts name what a target measures instead."""
    import re

    from piezo_env.cli.app import build_parser

    ap = build_parser()
    sub = next(a for a in ap._actions if isinstance(a, __import__("argparse")._SubParsersAction))
    assert {"simulate", "evaluate", "tune", "compare", "train"} <= set(sub.choices)
    for name, p in sub.choices.items():
        assert not re.search(r"issue[- ]?\d", p.format_help(), re.I), name
    assert not re.search(r"issue[- ]?\d", ap.format_help(), re.I)     # the one-line help of each command
