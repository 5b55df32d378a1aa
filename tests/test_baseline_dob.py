"""Yi et al.'s DOB hysteresis observer (baselines/dob.py): its step against a plain-Python reference,
its loop against the kernel, the observer's closed form on a linear plant equal to P_n, its stability
on the twin at all its references, and `evaluate --baseline yi_dob`."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.signal import lfilter

from baselines import compared_loop
from baselines import dob
from baselines.spaces import PARAMETER_SPACES, ROBUST_STABILITY, baseline_with, published_point
from baselines.thesis import thesis_gains
from piezo_env import Simulator, references
from piezo_env.cli import main


@pytest.fixture(scope="module")
def sim():
    return Simulator()


def test_dob_core_equals_its_plain_python_reference(sim):
    rng = np.random.default_rng(7)
    inv = dob.inverse_coefficients(sim.params)
    for g in (dob.DobGains(), dob.DobGains(0.5, 0.1, 0.6, q_hz=120.0, q_order=3),
              dob.DobGains(q_hz=800.0, q_order=1, nominal="dynamic"), dob.DobGains(observer=False)):
        inv = dob.inverse_coefficients(sim.params, g.nominal)
        gv = g.vector()
        st = np.zeros(dob.NST)
        ref_state = dob.new_state_py()
        r = 1.2 + 1.2 * np.sin(np.arange(3000) * 0.02)
        y = r + np.cumsum(rng.normal(0.0, 0.01, r.size))
        ff = rng.normal(0.0, 0.05, r.size)
        for k in range(r.size):
            o = dob.dob_core(y[k], r[k], ff[k], gv, inv[0], inv[1], st)
            o_py = dob.dob_step_py(y[k], r[k], ff[k], g, ref_state, inv)
            assert np.allclose(o, o_py, rtol=1e-12, atol=1e-12), (g, k, o, o_py)
        assert st[dob.ST_DHAT] != 0.0 or not g.observer


def test_dob_loop_with_the_thesis_law_equals_the_kernel_bit_for_bit(sim):
    ref = references.by_name("sine60", 0.3)
    g = thesis_gains("sine60")
    ff = 0.01 * np.sin(np.arange(ref.n) * 0.01)
    a = sim.run(ref, g, seed=3, u_ff=ff)
    b = compared_loop.run_dob(sim, [ref], [g], [3], record=True, u_ff=[ff])[0]
    assert a.metrics == b.metrics
    for k in a.signals:
        assert np.array_equal(a.signals[k], b.signals[k]), k


def _nominal_plant_run(g: dob.DobGains, d: np.ndarray, sim):
    """The DOB on a linear plant equal to its nominal model, y = z⁻¹P0·(c + d), u_ctrl = 0."""
    num, den = dob.nominal_model(sim.params, g.nominal)
    inv = dob.inverse_coefficients(sim.params, g.nominal)
    b = np.r_[0.0, num] / den[0]
    a = den / den[0]
    n = max(b.size, a.size)
    b, a = np.pad(b, (0, n - b.size)), np.pad(a, (0, n - a.size))
    z = np.zeros(n - 1)  # plant, transposed DF-II (strictly proper: y before this tick's input)
    gv = replace(g, kp=0.0, ki=0.0).vector()
    st = np.zeros(dob.NST)
    dhat, c_all = np.zeros(d.size), np.zeros(d.size)
    for k in range(d.size):
        y = z[0]
        c, _, dh = dob.dob_core(y, 0.0, 0.0, gv, inv[0], inv[1], st)
        x = c + d[k]
        for i in range(n - 2):
            z[i] = b[i + 1] * x - a[i + 1] * y + z[i + 1]
        z[n - 2] = b[n - 1] * x - a[n - 1] * y
        dhat[k], c_all[k] = dh, c
    return dhat, c_all


def test_on_its_nominal_plant_the_observer_returns_d_through_z1_q_exactly(sim):
    """(D3) with P = P_n: P0⁻¹y − z⁻¹c = z⁻¹d, so d̂ = z⁻¹Q·d from the first tick; in steady state a
    sine's d̂ has the closed-form gain and phase of e^{−jωTs}Q(e^{jωTs}), a constant is returned in full,
    and the plant's input c + d = (1 − z⁻¹Q)·d."""
    g = dob.DobGains(q_hz=200.0, q_order=2)
    n, f = 4000, 50.0
    k = np.arange(n)
    d = 0.2 + 0.3 * np.sin(2 * np.pi * f * k * dob.TS + 0.4)
    dhat, c = _nominal_plant_run(g, d, sim)
    a = g.a_q
    qb, qa = np.array([(1 - a) ** 2]), np.convolve([1.0, -a], [1.0, -a])
    expect = lfilter(np.r_[0.0, qb], qa, d)
    assert np.allclose(dhat, expect, rtol=0, atol=1e-9)
    qz = dob.q_response(f, g.q_hz, g.q_order) * np.exp(-2j * np.pi * f * dob.TS)
    closed = 0.2 + 0.3 * np.abs(qz) * np.sin(2 * np.pi * f * k * dob.TS + 0.4 + np.angle(qz))
    assert np.allclose(dhat[2000:], closed[2000:], rtol=0, atol=1e-9)
    resid = c + d
    closed_r = 0.3 * np.abs(1 - qz) * np.sin(2 * np.pi * f * k * dob.TS + 0.4 + np.angle(1 - qz))
    assert np.allclose(resid[2000:], closed_r[2000:], rtol=0, atol=1e-9)
    assert abs(abs(1 - qz) - 0.3) < 0.2  # a visible phase lag: the z⁻¹ of the delay counts


def _all_references(duration_s):
    return [references.by_name(n, duration_s) for n in ("stair", "sine30", "sine60", "sine100")] + \
        dob.yi_references(duration_s)


def test_yi_references_are_the_thesis_signals():
    refs = dob.yi_references(1.0)
    assert [r.freq_hz for r in refs] == [1.0, 10.0, 100.0]
    for r in refs:
        v = r.values[r.mask.astype(bool)]
        assert abs(v.max() - 1.0) < 1e-3 and abs(v.min()) < 1e-3  # 0.5 + 0.5 sin: 0.5 µm amplitude
        assert r.values[0] == pytest.approx(0.0, abs=1e-12)  # from rest
        assert r.mask.sum() / r.sample_rate_hz * r.freq_hz >= 1.9  # two scored periods at 1 Hz


def test_dob_is_stable_on_the_twin_at_all_its_references_with_its_defaults(sim):
    refs = _all_references(0.6)
    res = compared_loop.run_dob(sim, refs, [dob.DobGains()] * len(refs), [0] * len(refs))
    for r in res:
        m = r.metrics
        assert not m["diverged"], r.reference.name
        assert m["counts"]["amplifier_limit"] == 0, r.reference.name
        assert m["counts"]["daq_out_clip"] == 0, r.reference.name
        assert 0.5 < m["error_std_nm"]["b"] < 100.0, (r.reference.name, m["error_std_nm"])
    assert dob.model_error_margin(sim.params)["peak"] < 1.0


def test_what_the_dob_leaves_at_the_sines_is_the_outer_pis_linear_error_on_p_n(sim):
    """With the hysteresis removed the outer loop sees P_n: the centre error at the 1.2 µm sines is within
    25 % of the closed form of C, F on P_n (docs/BASELINES.md: why the DOB is worse than plain PI here)."""
    refs = [references.by_name(n, 0.6) for n in ("sine30", "sine60", "sine100")]
    res = compared_loop.run_dob(sim, refs, [dob.DobGains()] * 3, [0] * 3)
    for r in res:
        pred = dob.linear_tracking_error_nm(r.reference.freq_hz, 1.2, params=sim.params)
        assert 0.75 < r.metrics["error_std_nm"]["a"] / pred < 1.25, (r.reference.name, r.metrics["error_std_nm"], pred)


def test_parameter_space_and_published_point():
    sp = PARAMETER_SPACES["yi_dob"]
    assert {"kp", "ki", "beta_f", "q_hz", "q_order", "nominal_scale"} == set(sp)
    pt = published_point("yi_dob", "sine30")
    assert pt == {"kp": 0.9, "ki": 0.215, "beta_f": 0.8, "q_hz": 300.0, "q_order": 2, "nominal_scale": 1.0}
    b = baseline_with("yi_dob", q_hz=100.0, q_order=3)
    g = b.gains("sine60")
    assert (g.q_hz, g.q_order, g.kp) == (100.0, 3, 0.9)
    with pytest.raises(ValueError):
        baseline_with("yi_dob", q_order=2.5)
    assert ROBUST_STABILITY["yi_dob"].startswith("not applicable")


def test_cli_evaluate_baseline_yi_dob(tmp_path, capsys):
    out = tmp_path / "dob.json"
    assert main(["evaluate", "--baseline", "yi_dob", "--seeds", "0", "--duration", "0.3", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "Figs. 7-18" in text and "sine10_0.5um" in text and "thesis B" in text
    rep = json.loads(out.read_text())
    assert [e["reference"] for e in rep["extra_results"]] == ["sine1_0.5um", "sine10_0.5um", "sine100_0.5um"]
    for e in rep["results"] + rep["extra_results"]:
        assert not e["diverged"] and math.isfinite(e["error_std_nm"]["b"])
        if "thesis" in e:
            assert not e["thesis"]["diverged"]
