"""identify_stage on foreign stages: alignment, topology, Γ, named errors; identify --loop on FORC-like data.

The references are the foreign stage's drawn truth (``stage.truth()``, its own internal
signals) and closed forms, never a value this test computed with the code under test.
"""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from piezo_env import references
from piezo_env.errors import PiezoLabError
from piezo_env.foreign import identification_set, parse_stage_spec
from piezo_env.foreign.plant import run_open_loop
from piezo_env.identify.common import IdentificationError, InputDataError
from piezo_env.identify.stage import (AlignmentError, TopologyError, charge_ratio, estimate_delay, estimate_ve_row,
                                      identify_stage)
from piezo_env.params import TwinParams
from piezo_env.recording import Recording

pytest.importorskip("nfoursid")


def _chirps(stage, seed=0):
    ch = references.chirp()
    z = np.zeros(ch.n)
    out = {}
    for ax in (0, 1):
        sig = run_open_loop(stage, ch.values if ax == 0 else z, z if ax == 0 else ch.values, seed + ax)
        out[ax] = {k: sig[k] for k in ("u0", "u1", "y0", "y1", "ve0", "ve1")}
    return out


@pytest.mark.parametrize("conv,expected", [("same_row", 0), ("next_row", 1)])
@pytest.mark.parametrize("n", [1, 2])
def test_ve_row_and_sigma_against_truth(conv, expected, n):
    stage = parse_stage_spec(f"foreign:3:ve_convention={conv},n_stacks={n}")
    tr = stage.truth()
    r, sigma, ev = estimate_ve_row(_chirps(stage))
    assert r == expected
    assert ev["ratio"] > 3
    for i in (0, 1):  # σ = n T/(2 (c_e + n c_p)), eq. 4.6 at a held amplifier, the drawn values
        t = tr["charge"]["t_em_per_stack"][i]
        ce = tr["charge"]["c_e_uF"][i]
        cp = tr["charge"]["c_p_uF_per_stack"][i]
        assert sigma[i] == pytest.approx(n * t / (2 * (ce + n * cp)), rel=0.02)
        # with the true constants, step 5's closed form returns the drawn T_em
        assert charge_ratio(sigma[i], n, ce, cp) == pytest.approx(t, rel=0.02)


@pytest.mark.parametrize("delay", [0, 1, 2])
@pytest.mark.parametrize("conv", ["same_row", "next_row"])
def test_extra_delay_against_truth(delay, conv):
    stage = parse_stage_spec(f"foreign:5:extra_delay={delay},ve_convention={conv}")
    ch = _chirps(stage)
    r, sigma, _ = estimate_ve_row(ch)
    d, ev = estimate_delay(ch, r, sigma)
    assert d == stage.truth()["extra_delay_samples"] == delay


@pytest.fixture(scope="module")
def one_stack_same_row():
    stage = parse_stage_spec("foreign:2:n_stacks=1,ve_convention=same_row")
    return stage, identification_set(stage, seed=0, short=True)


def test_identify_stage_one_stack_same_row(one_stack_same_row):
    stage, ids = one_stack_same_row
    tr = stage.truth()
    twin, rep = identify_stage(ids, scan=False)
    assert isinstance(twin, TwinParams)
    assert rep["alignment"]["ve_convention"] == "same_row"
    assert rep["alignment"]["extra_delay_samples"] == tr["extra_delay_samples"]
    assert rep["charge"]["n_parallel"] == 1 == twin["charge.n_parallel"]
    for name in ("g00", "g01", "g10", "g11"):
        assert rep["linear"][name]["structured_fit_pct"] > 95.0
    # the whole twin replays the chirps (y of the driven axis)
    assert rep["replay"]["chirp0"]["y0"] > 90.0
    assert rep["replay"]["chirp1"]["y1"] > 90.0
    json.dumps(rep)  # JSON-able


def test_given_topology_and_gamma_that_contradict(one_stack_same_row):
    _, ids = one_stack_same_row
    _, rep = identify_stage(ids, scan=False, replay=False)
    g = rep["charge"]["hypotheses"]["2"]["gamma_n_per_um"]
    g1 = rep["charge"]["hypotheses"]["1"]["gamma_n_per_um"]
    assert g1 / g > 2.5  # the two hypotheses' Γ differ by about (n/n')² = 4
    with pytest.raises(TopologyError, match="contradicts"):
        identify_stage(ids, n_parallel=2, gamma_n_per_um=g1, scan=False, replay=False)
    # a given Γ picks the topology
    _, rep2 = identify_stage(ids, gamma_n_per_um=g, scan=False, replay=False)
    assert rep2["charge"]["n_parallel"] == 2


def test_ve_row_forced_against_the_data(one_stack_same_row):
    _, ids = one_stack_same_row
    with pytest.raises(AlignmentError, match="contradicts"):
        identify_stage(ids, ve_row=1, scan=False, replay=False)


def test_named_errors_never_a_traceback(one_stack_same_row):
    _, ids = one_stack_same_row
    with pytest.raises(InputDataError, match="missing recordings: chirp1"):
        identify_stage({k: v for k, v in ids.items() if k != "chirp1"})
    both = Recording(dict(ids["chirp0"].data, u1=ids["chirp0"].data["u0"]), ids["chirp0"].meta)
    with pytest.raises(InputDataError, match="driven too"):
        identify_stage(dict(ids, chirp0=both))
    still = dict(ids["chirp0"].data)
    still["y1"] = np.zeros_like(still["y1"])
    with pytest.raises(AlignmentError, match="undriven actuator 1 moves"):
        identify_stage(dict(ids, chirp0=Recording(still, ids["chirp0"].meta)))
    rng = np.random.default_rng(0)
    noise = {k: Recording({c: (rng.standard_normal(v.data[c].size) if c not in ("t", "u1" if k == "chirp0" else "u0")
                              else v.data[c]) for c in v.data}, v.meta) for k, v in ids.items()}
    for k in ("chirp0", "chirp1"):
        off = "u1" if k == "chirp0" else "u0"
        noise[k].data[off] = np.zeros_like(noise[k].data[off])
    with pytest.raises(IdentificationError):
        identify_stage(noise, scan=False, replay=False)
    for bad in ({"n_parallel": 0}, {"ve_row": 3}, {"extra_delay": -1}):
        with pytest.raises(PiezoLabError):
            identify_stage(ids, scan=False, replay=False, **bad)


def test_cli_identify_stage_and_error(one_stack_same_row, tmp_path):
    from piezo_env.recording import write_recording

    _, ids = one_stack_same_row
    paths = {k: str(write_recording(v, tmp_path / f"{k}.csv")) for k, v in ids.items()}
    cmd = [sys.executable, "-m", "piezo_env.cli", "identify", "--ramp", paths["ramp"], "--zigzag", paths["zigzag"],
           "--chirp0", paths["chirp0"], "--chirp1", paths["chirp1"], "--out", str(tmp_path / "twin.toml"),
           "--report", str(tmp_path / "rep.json")]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert "V_e same_row" in p.stdout and "n_parallel = 1" in p.stdout
    assert TwinParams.load(tmp_path / "twin.toml")["charge.n_parallel"] == 1
    assert json.loads((tmp_path / "rep.json").read_text())["alignment"]["ve_row"] == 0
    p = subprocess.run(cmd[:-4] + ["--ve-row", "next"], capture_output=True, text=True, timeout=600)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and "AlignmentError" in p.stderr


@pytest.mark.parametrize("shape", ["rising", "decaying"])
def test_loop_fit_rising_and_decaying_amplitude(shape):
    """First-order reversal curves from a plain-Python Preisach operator (preisach_run_py)."""
    from piezo_env.hysteresis.everett import KIND_POLY
    from piezo_env.hysteresis.preisach import preisach_run_py
    from piezo_env.identify.real import fit_loop

    q = np.array([0.655, 0.0129, -0.0129, 0.002, 0.0, -0.001, 0, 0, 0, 0])
    t = np.arange(6000) / 1000.0
    env = t / t[-1] if shape == "rising" else 1.0 - 0.9 * t / t[-1]
    u = 3.0 + 3.0 * env * np.sin(2 * np.pi * 2.0 * t)
    y = preisach_run_py(np.r_[-1.0, u], KIND_POLY, q, np.zeros((1, 1)), -1.0, 8.0, 1.0)[1:]
    y = y + np.random.default_rng(1).normal(0.0, 1e-3, y.size)
    fit = fit_loop(u, y, t, lag=0)
    if shape == "rising":
        assert fit.method.startswith("replay")
    assert fit.rms_pct["train"] < 0.1
    span = float(np.ptp(y))
    assert fit.rms_pct["train"] > 100 * 0.5e-3 / span  # not below the noise: an honest fit


def test_thesis_path_on_a_one_stack_stage_is_a_named_error(one_stack_same_row):
    """The thesis's assumptions (two stacks, V_e one row later, Γ given) on a one-stack same-row
    stage: a named error that points to identify_stage, not a LinAlgError traceback."""
    from piezo_env.identify import identify
    from piezo_env.identify.charge import twin_equivalent_gamma

    _, ids = one_stack_same_row
    for gamma in (None, twin_equivalent_gamma(TwinParams())):
        with pytest.raises(IdentificationError):
            identify(ids["ramp"], ids["zigzag"], {0: ids["chirp0"], 1: ids["chirp1"]}, gamma_n_per_um=gamma)


def test_cli_loop_accepts_rising_amplitude(tmp_path, capsys):
    """`identify --loop` on a rising-amplitude recording (the global maximum at its end)."""
    from piezo_env.cli import main
    from piezo_env.hysteresis.everett import KIND_POLY
    from piezo_env.hysteresis.preisach import preisach_run_py
    from piezo_env.recording import write_recording

    q = np.array([0.655, 0.0129, -0.0129, 0.002, 0.0, -0.001, 0, 0, 0, 0])
    t = np.arange(5000) / 1000.0
    u = 3.0 + 3.0 * (t / t[-1]) * np.sin(2 * np.pi * 2.0 * t)
    y = preisach_run_py(np.r_[-1.0, u], KIND_POLY, q, np.zeros((1, 1)), -1.0, 8.0, 1.0)[1:]
    path = write_recording(Recording({"t": t, "u0": u, "y0": y}, {"sample_rate_hz": "1000"}), tmp_path / "forc.csv")
    assert main(["identify", "--loop", str(path), "--lag", "0", "--json", str(tmp_path / "f.json")]) == 0
    assert "replay from the first sample" in capsys.readouterr().out
    out = json.loads((tmp_path / "f.json").read_text())
    assert out["method"].startswith("replay") and out["rms_pct"]["train"] < 0.05
