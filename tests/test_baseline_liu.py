"""Liu et al.'s hybrid hysteresis observer + Preisach estimator (ch. 7.6.4, Figs. 7-25…7-30),
baselines/liu.py: the compiled tick against its plain-Python reference, the observer's closed forms
on the twin, the method's stability at the four references, and its errors."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from baselines import compared_loop
from baselines import liu
from baselines.methods import BASELINES, get
from piezo_env import Simulator, references
from piezo_env.control.controller import CS_PREV0, CS_PREV1, NCS, controller_reset
from piezo_env.control.gains import GainError
from piezo_env.params import TwinParams

from conftest import controller_at_rest

#: a twin without noise, with 52-bit converters (rounding) and a 1e-6 nm laser quantum: the
#: observer's inputs are then the circuit's own values to ~1e-12
EXACT = {"sensing.ai_noise_v": 0.0, "sensing.laser_noise_nm": 0.0, "sensing.daq_bits": 52,
         "sensing.laser_resolution_nm": 1e-6}


@pytest.fixture(scope="module")
def sim():
    return Simulator()


def _random_walk(rng, n, step):
    return np.cumsum(rng.normal(0.0, step, n))


# ---------------------------------------------------------------- the controller tick

@pytest.mark.parametrize("f_blend, k_h", [(100.0, 1.0), (7.0, 0.6), (1500.0, 1.3), (0.0, 1.0)])
def test_liu_core_equals_its_plain_python_reference(sim, f_blend, k_h):
    """The compiled tick folds the observer's known terms of the last tick into one state per axis;
    the reference states (L1)-(L6) as written: equal to 1e-12 over 3000 ticks."""
    rng = np.random.default_rng(35)
    lg = replace(liu.published_gains("sine30"), f_blend_hz=f_blend, k_h=k_h, c_e_uF=80.0, t_em=5.2)
    gv = tuple(lg.vector())
    coeffs, stk, pre, meta, cs, models = controller_at_rest(sim)
    st = tuple(liu.initial_state(cs))
    assert st[4] == -cs[CS_PREV0] and st[5] == -cs[CS_PREV1] and len(st) == liu.NHS == 9
    ref_state = liu.initial_state_py(cs)
    r = 1.2 + 1.2 * np.sin(np.arange(3000) * 0.02)
    y0 = r + _random_walk(rng, r.size, 0.01)
    y1 = y0 + _random_walk(rng, r.size, 0.003)
    ve = 0.05 * (r[:, None] + rng.normal(0.0, 0.01, (r.size, 2)))
    ff = rng.normal(0.0, 0.05, (r.size, 2))
    for k in range(r.size):
        o, st = liu.liu_core(y0[k], y1[k], r[k], ff[k, 0], ff[k, 1], gv, st, stk, pre, meta, 0, coeffs,
                             np.zeros((1, 1)), sim.u_lo, sim.u_hi, 1.0, ve[k, 0], ve[k, 1])
        o_py = liu.liu_step_py(y0[k], y1[k], r[k], ff[k, 0], ff[k, 1], lg, ref_state, models, ve[k, 0], ve[k, 1])
        assert np.allclose(o, o_py, rtol=1e-12, atol=1e-12), k
    assert np.allclose(st[2:4], [ref_state["v_hat0"], ref_state["v_hat1"]], rtol=1e-12, atol=1e-12)
    assert np.allclose(st[6:8], [ref_state["u_cmp0"], ref_state["u_cmp1"]], rtol=1e-12, atol=1e-12)
    assert abs(ref_state["u_cmp0"]) > 1e-3                     # the compensation acted


def test_compensation_off_is_the_master_command_alone(sim):
    lg = replace(liu.published_gains("stair"), compensation=False)
    cs = np.zeros(NCS)
    stk, pre, meta = np.zeros((2, 128)), np.zeros((2, 128)), np.zeros((2, 2), np.int64)
    controller_reset(cs, stk, pre, meta, 0, sim.controller_coeffs, np.zeros((1, 1)), sim.u_lo, sim.u_hi, 1.0)
    o, _ = liu.liu_core(0.3, 0.2, 1.0, 0.0, 0.0, tuple(lg.vector()), tuple(liu.initial_state(cs)), stk, pre, meta,
                        0, sim.controller_coeffs, np.zeros((1, 1)), sim.u_lo, sim.u_hi, 1.0, 0.04, 0.05)
    assert o[0] == o[1] == o[2] and o[3] == o[4] == 0.0


# ---------------------------------------------------------------- closed forms on the twin

def test_observer_reads_the_circuits_hysteresis_term_exactly():
    """(L1)-(L3) with the amplifier model (L2) equal to the twin's amplifier: the observed term at
    clock k is the twin's own (u_h − κ·v_amp)/10 of the write k−1, whatever the hysteresis. With the
    Preisach estimator zero, ĥ = d̂ is the observer's low-pass (L4), so obs_k = (ĥ_k − λ ĥ_k−1)/(1 − λ)
    and ĥ_k = (1 − κ)·u_cmp,k/k_h (L5); on the exact twin it holds to 1e-9 V (the inputs to ~1e-12,
    1/(1 − λ) ≈ 10 and a V_e weight of 1 + c_e/c_p2 ≈ 24 bound the amplification)."""
    sim = Simulator(TwinParams(EXACT), controller_coeffs=np.zeros((2, 10)))
    lg = liu.published_gains("sine60")
    s = compared_loop.run_liu(sim, [references.by_name("sine60", 0.2)], [lg], [0], record=True)[0].signals
    lam = lg.lam
    for i, kappa in ((0, lg.kappa0), (1, lg.kappa1)):
        h_true = (s[f"u_h{i}"] - kappa * s[f"v_amp{i}"]) / 10.0
        h_hat = (1.0 - kappa) * s[f"u_cmp{i}"] / lg.k_h
        obs = (h_hat[1:] - lam * h_hat[:-1]) / (1.0 - lam)
        assert np.ptp(h_true) > 0.05                            # a real hysteresis to read (≈ 0.1 V)
        assert np.max(np.abs(obs - h_true[:-1])) < 1e-9, i


def test_hysteresis_free_plant_gives_a_zero_estimate_and_the_plain_master_command():
    """A plant whose loss is linear with slope κ (no hysteretic terms, no input relaxation) and a zero
    Preisach model: ĥ_obs = 0 to rounding (measured ≤ 1e-10 V: the 52-bit V_e times 1 + c_e/c_p2 ≈ 24),
    so u = c and the loop is the outer PI's master command (the kernel with sync and linearization off).
    That residue enters u every tick and the PI's integrator carries it (measured 1.1e-9 µm on y,
    4.6e-10 V on u): tolerance 1e-8. A κ off by 0.01 leaves ĥ_obs = 0.01·v̂/10 ≈ 1e-3 V: not zero."""
    from piezo_env import Gains

    p = TwinParams({**EXACT, "hysteresis.coeffs": (0.655,) + (0.0,) * 9, "hysteresis.relax_tau_ms": 0.0})
    sim = Simulator(p, controller_coeffs=np.zeros((2, 10)))
    ref = references.by_name("sine100", 0.2)
    lg = liu.published_gains("sine100")
    a = compared_loop.run_liu(sim, [ref], [lg], [0], record=True)[0].signals
    assert np.max(np.abs(a["u_cmp0"])) < 1e-9 and np.max(np.abs(a["u_cmp1"])) < 1e-9
    b = sim.run(ref, Gains(lg.kp, lg.ki, lg.beta_f, 0.0, 0.0, 0.963, 0.0, 0.0, False, "off"), seed=0).signals
    for k in ("y0", "y1", "u0", "u1"):
        assert np.allclose(a[k], b[k], rtol=0.0, atol=1e-8), (k, np.max(np.abs(a[k] - b[k])))
    c = compared_loop.run_liu(sim, [ref], [replace(lg, kappa0=0.645)], [0], record=True)[0].signals
    assert np.max(np.abs(c["u_cmp0"])) > 1e-3


def test_hybrid_estimate_follows_the_true_hysteresis_on_the_twin(sim):
    """The default twin (noise, 16-bit V_e, relaxation): the hybrid ĥ_k (L4) tracks the hysteresis of
    the write it compensates within a few % of its span, and the linearized plant keeps (1 − κ) of c."""
    lg = liu.published_gains("sine30")
    s = compared_loop.run_liu(sim, [references.by_name("sine30", 0.3)], [lg], [0], record=True)[0].signals
    h_true = (s["u_h0"] - lg.kappa0 * s["v_amp0"]) / 10.0
    h_hat = (1.0 - lg.kappa0) * s["u_cmp0"]
    n0 = 500
    err = h_hat[n0:] - h_true[n0:]
    assert np.ptp(h_true) > 0.1 and np.sqrt(np.mean(err ** 2)) < 0.03 * np.ptp(h_true)
    # the transducer's input against the command: the line u_p/10 = (1 − κ)·c_e/(c_e + c_p2)·c (L5 and the
    # charge divider of eq. 4.6), to the amplifier's lag at 30 Hz
    A = np.column_stack([s["u_ctrl"][n0:], np.ones(s["u_ctrl"].size - n0)])
    coef = np.linalg.lstsq(A, s["u_p0"][n0:] / 10.0, rcond=None)[0]
    assert coef[0] == pytest.approx((1 - lg.kappa0) * lg.c_e_uF / (lg.c_e_uF + 2 * lg.c_p_uF), rel=0.05)


def test_loop_with_the_thesis_law_equals_the_kernel_bit_for_bit(sim):
    from baselines.thesis import thesis_gains

    ref = references.by_name("sine30", 0.2)
    g = thesis_gains("sine30", "lin_sync")
    a = sim.run(ref, g, seed=2)
    b = compared_loop.run_liu(sim, [ref], [g], [2], record=True)[0]
    assert a.metrics == b.metrics
    for k in a.signals:
        assert np.array_equal(a.signals[k], b.signals[k]), k


# ---------------------------------------------------------------- the method on the twin

def test_liu_observer_is_registered_with_its_own_loop():
    b = get("liu_observer")
    assert "liu_observer" in BASELINES and b.runner is not None and b.published == "hybrid_observer"
    g = b.gains("sine100")
    assert isinstance(g, liu.LiuGains) and (g.kp, g.ki, g.beta_f) == (0.9, 0.215, 0.8)
    assert g.kappa0 == 0.655 and g.kappa1 == pytest.approx(0.655 * 1.02) and g.amp_hz == pytest.approx(922, abs=1)
    assert b.gains("stair") == g                                  # no per-frequency gain


def test_liu_observer_is_stable_at_the_four_references_and_compensates(sim):
    from baselines.evaluate import evaluate_baseline

    rep = evaluate_baseline("liu_observer", seeds=(0,), duration_s=0.5)
    assert [e["reference"] for e in rep["results"]] == ["stair", "sine30", "sine60", "sine100"]
    for e in rep["results"]:
        assert not e["diverged"] and e["counts"]["amplifier_limit"] == 0, e["reference"]
        assert 0.5 < e["error_std_nm"]["b"] < 60.0, (e["reference"], e["error_std_nm"])
        assert max(abs(v) for v in e["error_range_nm"]["b"]) < 200.0, e["reference"]
        assert e["published_std_nm"] is not None
    for name in ("stair", "sine100"):
        s = compared_loop.run_liu(sim, [references.by_name(name, 0.3)], [liu.published_gains(name)], [0], record=True)[0]
        assert np.max(np.abs(s.signals["u_cmp0"])) > 0.05 and np.all(np.isfinite(s.signals["u0"]))


def test_cli_evaluate_liu_observer(tmp_path, capsys):
    from piezo_env.cli import main

    out = tmp_path / "liu.json"
    assert main(["evaluate", "--baseline", "liu_observer", "--seeds", "0", "--duration", "0.2", "--json",
                 str(out)]) == 0
    assert "liu_observer" in capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert rep["baseline"] == "liu_observer" and len(rep["results"]) == 4
    assert rep["results"][0]["gains"]["structure"] == "liu_observer"
    assert rep["results"][1]["published_std_nm"] == 12.5


def test_parameter_space_holds_the_default_point_and_moves_the_gains():
    from baselines.spaces import PARAMETER_SPACES, ROBUST_STABILITY, baseline_with, published_point

    space = PARAMETER_SPACES["liu_observer"]
    assert {"kp", "ki", "beta_f", "f_blend_hz", "k_h"} == set(space)
    assert ROBUST_STABILITY["liu_observer"].startswith("applies")
    for ref in ("stair", "sine30", "sine60", "sine100"):
        pt = published_point("liu_observer", ref)
        assert all(space[k][0] <= v <= space[k][1] for k, v in pt.items())
        assert baseline_with("liu_observer", **pt).gains(ref) == get("liu_observer").gains(ref)
    b = baseline_with("liu_observer", k_h=0.5, f_blend_hz=30.0)
    assert b.gains("stair").k_h == 0.5 and b.gains("stair").f_blend_hz == 30.0
    with pytest.raises(ValueError, match="outside its box"):
        baseline_with("liu_observer", k_h=3.0)


# ---------------------------------------------------------------- bad input

@pytest.mark.parametrize("over, match", [
    ({"kappa0": 1.0}, "reversible loss slope"), ({"kappa1": -0.1}, "reversible loss slope"),
    ({"beta_f": 1.0}, "filter pole"), ({"f_blend_hz": -1.0}, "blend corner"), ({"f_blend_hz": 3000.0}, "blend"),
    ({"k_h": 2.5}, "compensation gain"), ({"amp_hz": 0.0}, "positive"), ({"c_p_uF": -1.8}, "positive"),
    ({"n_parallel": 0}, "positive integer"), ({"n_parallel": 1.5}, "positive integer"),
    ({"kp": float("nan")}, "finite"), ({"ki": "0.2"}, "finite"), ({"compensation": 1}, "true or false"),
])
def test_bad_gains_are_refused_with_a_clear_error(over, match):
    with pytest.raises(GainError, match=match):
        replace(liu.LiuGains(), **over)


def test_bad_runs_are_refused(sim):
    ref = references.by_name("sine30", 0.2)
    g = liu.published_gains("sine30")
    with pytest.raises(ValueError, match="as many gains"):
        compared_loop.run_liu(sim, [ref, ref], [g], [0])
    with pytest.raises(GainError, match="expected LiuGains or Gains"):
        compared_loop.run_liu(sim, [ref], [object()], [0])
    with pytest.raises(ValueError, match="finite voltages"):
        compared_loop.run_liu(sim, [ref], [g], [0], u_ff=[np.full(3, np.nan)])
    with pytest.raises(KeyError, match="unknown reference"):
        liu.published_gains("sine45")
    from baselines.compared_loop import law_gains, run_stage

    with pytest.raises(ValueError, match="expected 0"):
        run_stage(sim, ref.values, np.zeros((ref.n, 2)), sim.noise(ref.n, 0), g.vector(), law_gains(g.vector()), 7,
                  ref.mask, liu.initial_state, False)
