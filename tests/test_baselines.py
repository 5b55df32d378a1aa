"""The compared methods as policies on the twin, and `evaluate --baseline NAME` (the methods added for the
like-for-like comparison have their closed forms in test_baselines_compared.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from baselines.evaluate import evaluate_all, evaluate_baseline, format_comparison
from baselines.inverse import inverse_feedforward
from baselines.methods import BASELINES, calibrate_charge_feedback, get
from baselines.published import PUBLISHED
from piezo_env import Gains, Simulator, references
from piezo_env.cli import main
from piezo_env.plant.mechanics import dc_gains


@pytest.fixture(scope="module")
def report():
    return evaluate_all(seeds=(0,), duration_s=0.5)


def _std_b(rep, name, ref):
    return next(e for e in rep["methods"][name]["results"] if e["reference"] == ref)["error_std_nm"]["b"]


def test_every_baseline_runs_stably_at_every_reference(report):
    assert set(report["methods"]) == set(BASELINES)
    for name, rep in report["methods"].items():
        for e in rep["results"]:
            assert not e["diverged"], (name, e["reference"])
            assert e["counts"]["amplifier_limit"] == 0, (name, e["reference"])
            assert 0.5 < e["error_std_nm"]["b"] < 1000.0, (name, e["reference"])


def _std_worse(rep, name, ref):
    e = next(e for e in rep["methods"][name]["results"] if e["reference"] == ref)["error_std_nm"]
    return max(e["a"], e["b"])


def test_thesis_beats_every_other_method_on_the_edge_path_at_the_sines_but_korens_ccc(report):
    """The thesis's claim (ch. 7.6), measured on one twin with the published gains: lowest edge
    error at 30/60/100 Hz against every method but Koren's cross-coupled controller. Koren's CCC
    closes a tracking PI on each laser, so its edge path B is lower than the thesis's at the
    three sines; it pays on the centre path A, and on the worse of the two paths the thesis is
    lower (docs/BASELINES.md)."""
    for ref in ("sine30", "sine60", "sine100"):
        th = _std_b(report, "thesis", ref)
        for name in BASELINES:
            if name not in ("thesis", "koren_ccc"):
                assert th < _std_b(report, name, ref), (name, ref)
        assert _std_b(report, "koren_ccc", ref) < th, ref
        assert _std_worse(report, "thesis", ref) < _std_worse(report, "koren_ccc", ref), ref


def test_charge_feedback_is_within_a_factor_3_of_chen_on_the_sines(report):
    pub = PUBLISHED["charge_feedback"]["std_nm"]
    for ref in ("sine30", "sine60", "sine100"):
        ratio = _std_b(report, "charge_feedback", ref) / pub[ref]
        assert 1 / 3 < ratio < 3, (ref, ratio)


def test_charge_calibration_is_linear_and_matches_the_static_charge_balance():
    """Chen's premise: the capacitor's charge is linear in displacement. The fitted slope
    equals the static closed form of the charge balance (eqs. 4.6, 4.11)."""
    (k0, c0, k1, c1), resid_nm = calibrate_charge_feedback()
    assert max(resid_nm) < 15.0         # nm RMS over a 0-6 V ramp (≈ 4.6 µm of travel): < 0.33 %
    sim = Simulator()
    p = sim.params
    g = dc_gains(sim.B, sim.A)
    # static charge balance: q = c_e V_e = c_p2 u_p + T_em2 · 0.5 y (Δ_p = y/2, eq. 4.1), y = P u_p / 10
    # (G takes the DAQ-referred u_p, docs/MODEL.md), P the centre path's DC gain under equal drive
    c_p2 = p["charge.c_p_uF"] * p["charge.n_parallel"]
    t_em2 = p["charge.t_em"] * p["charge.n_parallel"]
    c_e = p["charge.c_e_uF"]
    for k, P in ((k0, g[0] + g[1]), (k1, g[2] + g[3])):
        k_closed = c_e / (c_p2 * 10.0 / P + 0.5 * t_em2)
        assert k == pytest.approx(k_closed, rel=0.03)


def test_inverse_feedforward_removes_most_of_the_hysteresis_on_the_stair():
    """Against the same feed-forward without the inverse (r / DC gain): the inverse must be better."""
    sim = Simulator()
    ref = references.stair()
    g0 = Gains(0.0, 0.0, 0.8, 0.0, 0.0, 0.9, 0.0, 0.0, False, "off")
    ff = inverse_feedforward(sim, ref.values)
    inv = sim.run(ref, g0, u_ff=ff, record=False).metrics["error_std_nm"]["a"]
    # linear feed-forward: the static gain of the mean loop (slope q00 of the loss removed)
    lin_ff = ff.copy()
    scale = np.polyfit(ref.values, ff, 1)
    lin_ff[:] = np.polyval(scale, ref.values)
    lin = sim.run(ref, g0, u_ff=lin_ff, record=False).metrics["error_std_nm"]["a"]
    assert inv < 0.5 * lin, (inv, lin)


def test_master_slave_slave_follows_the_master():
    b = get("master_slave")
    g = b.gains("stair")
    assert g.sync_mode == "master_slave"
    res = Simulator().run(references.stair(), g, seed=0)
    s = res.signals
    m = res.reference.mask.astype(bool)
    assert np.std((s["y0_meas"] - s["y1_meas"])[m]) * 1e3 < 15.0      # nm: the slave holds the master's levels
    # the slave gets no master command: its command is the slave PI alone
    assert not np.allclose(s["u1"], s["u_ctrl"] + s["u_cmp1"])


def test_unknown_baseline_is_named():
    with pytest.raises(KeyError, match="unknown baseline 'nope'"):
        get("nope")
    assert main(["evaluate", "--baseline", "nope"]) == 2


def test_cli_evaluate_baseline_writes_json_and_plots(tmp_path, capsys):
    out = tmp_path / "cf.json"
    assert main(["evaluate", "--baseline", "charge_feedback", "--seeds", "0", "--duration", "0.3",
                 "--json", str(out), "--plots", str(tmp_path / "plots")]) == 0
    text = capsys.readouterr().out
    assert "charge feedback calibration" in text and "19.5" in text   # the published Fig. 7-23 number beside the twin
    rep = json.loads(out.read_text())
    assert rep["baseline"] == "charge_feedback" and len(rep["results"]) == 4
    assert (tmp_path / "plots" / "baselines_error_sine60.png").stat().st_size > 10_000


def test_comparison_table_names_the_thesis_figures(report):
    text = format_comparison(report)
    for fig in ("Fig. 7-23", "Fig. 7-24", "Fig. 7-29", "Fig. 7-30", "Fig. 7-35", "Fig. 7-36"):
        assert fig in text
    single = evaluate_baseline("plain_pi", seeds=(0,), duration_s=0.5)
    assert single["results"][1]["error_std_nm"] == next(
        e for e in report["methods"]["plain_pi"]["results"] if e["reference"] == "sine30")["error_std_nm"]


def test_evaluate_help_names_every_baseline():
    """`piezo-lab evaluate --help` lists every name `--baseline` accepts (the registry, not a copy)."""
    from baselines.methods import BASELINES
    from piezo_env.cli.app import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "cmd").choices["evaluate"]
    text = next(a for a in sub._actions if a.dest == "baseline").help
    missing = [n for n in BASELINES if n not in text]
    assert not missing, f"evaluate --baseline help does not name {missing}"
