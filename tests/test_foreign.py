"""Foreign stages (piezo_env/foreign, docs/FOREIGN.md): a family of stages that are not the twin.

References are independent of the code under test: slow plain-Python versions of each
hysteresis operator (and an average of ideal relays, an ODE integration, closed forms),
``scipy.signal.lfilter`` of the thesis's transfer functions, the equations of the charge
circuit evaluated on the recorded internals, the real-time loop on the backend, and the
per-tick plant against the whole-signal kernel. No assertion on timing.
"""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.signal import lfilter

from piezo_env import references
from piezo_env.errors import PiezoLabError
from piezo_env.hardware import ForeignBackend
from piezo_env.foreign import (EFFECT_NAMES, EFFECTS, ForeignPlant, ForeignStageError, draw_stage,
                               identification_set, make_foreign_recording, parse_stage_spec, run_closed_loop,
                               run_open_loop)
from piezo_env.foreign import hysteresis as H
from piezo_env.foreign.plant import INTERNAL_COLUMNS, NOISE_BLOCK, REF_GAIN, pack, path_state_space
from piezo_env.foreign.stage import _table

ROOT = Path(__file__).resolve().parents[1]
RNG = np.random.default_rng(12345)


def _walk(n, lo, hi, step, rng):
    """A random input with many reversals inside [lo, hi] [V]."""
    v = np.empty(n)
    x = 0.0
    for k in range(n):
        x = min(max(x + rng.normal(0.0, step), lo), hi)
        v[k] = x
    return v


def _op(family, seed=3):
    st = draw_stage(seed, family=family)
    kind, m, ht = _table(st.hysteresis)
    return st, kind, m, ht


def _run_op(kind, m, ht, v):
    hs = np.zeros(H.MMAX)
    r0 = H.hyst_reset(kind, m, ht, hs, 0.0)
    return H.hyst_run(kind, m, ht, hs, np.asarray(v, float)), r0


# ------------------------------------------------------------------------------------------
# hysteresis families


def slow_relay(alpha, beta, w, c, v_seq):
    """Relay grid the textbook way: a rising input switches relays up at α, a falling one down at β
    (each relay softened over one cell, thresholds α ± c/2)."""
    s = [0.0] * len(alpha)
    out = []
    prev = 0.0
    seq = [0.0] + list(v_seq)  # the reset applies 0 V to relays that start all down
    for k, v in enumerate(seq):
        for i in range(len(alpha)):
            if k == 0 or v > prev:
                s[i] = max(s[i], min(1.0, max(0.0, (v - alpha[i]) / c + 0.5)))
            if k == 0 or v < prev:
                s[i] = min(s[i], min(1.0, max(0.0, (v - beta[i]) / c + 0.5)))
        prev = v
        out.append(sum(wi * si for wi, si in zip(w, s)))
    return np.array(out[1:]), out[0]


def test_relay_grid_equals_slow_python():
    st, kind, m, ht = _op("preisach")
    v = _walk(250, -15.0, 100.0, 6.0, RNG)
    got, r0 = _run_op(kind, m, ht, v)
    want, w0 = slow_relay(ht[0, :m], ht[1, :m], ht[2, :m], 1.0 / ht[3, 0], v)
    assert abs(r0 - w0) <= 1e-12 * max(1.0, abs(w0))
    assert np.max(np.abs(got - want)) <= 1e-12 * max(1.0, np.max(np.abs(want)))


def test_soft_relay_is_an_average_of_ideal_relays():
    """Each soft relay = the mean of ideal relays (α + t, β + t), t uniform over one cell: a true
    Preisach model. Reference: 401 ideal relays per grid relay, thresholds spread over the cell."""
    st, kind, m, ht = _op("preisach")
    v = _walk(200, -15.0, 90.0, 5.0, RNG)
    got, r0 = _run_op(kind, m, ht, v)
    c = 1.0 / ht[3, 0]
    t = (np.arange(401) / 400 - 0.5) * c
    a = ht[0, :m, None] + t[None, :]
    b = ht[1, :m, None] + t[None, :]
    w = ht[2, :m, None] / t.size
    up = np.zeros(a.shape, bool)  # all down, then the reset's 0 V
    ref = []
    for x in np.r_[0.0, v]:
        up = (x >= a) | (up & (x > b))  # an ideal relay: up at x ≥ α, down at x ≤ β, else as it was
        ref.append(float((w * up).sum()))
    tol = np.sum(ht[2, :m]) / 400  # the discretisation of t
    assert abs(ref[0] - r0) <= tol
    assert np.max(np.abs(np.array(ref[1:]) - got)) <= tol


def test_preisach_wipe_out_and_congruency():
    st, kind, m, ht = _op("preisach")
    # wipe-out: once the input passes the maximum 40 V, the history below is forgotten
    a, _ = _run_op(kind, m, ht, np.r_[np.linspace(0, 40, 41), np.linspace(40, 10, 31), np.linspace(10, 30, 21),
                                      np.linspace(30, 15, 16), np.linspace(15, 55, 41), np.linspace(55, 25, 31)])
    b, _ = _run_op(kind, m, ht, np.r_[np.linspace(0, 55, 56), np.linspace(55, 25, 31)])
    assert abs(a[-1] - b[-1]) <= 1e-12 * abs(b[-1])
    assert abs(a[-32] - b[-32]) <= 1e-12 * abs(b[-32])  # at 55 V
    # congruency: minor loops between 20 and 30 V after different histories differ by a constant
    cyc = np.r_[np.linspace(20, 30, 41), np.linspace(30, 20, 41)]
    h1, _ = _run_op(kind, m, ht, np.r_[np.linspace(0, 45, 91), np.linspace(45, 20, 51), cyc])
    h2, _ = _run_op(kind, m, ht, np.r_[np.linspace(0, 35, 71), np.linspace(35, 20, 31), cyc])
    l1, l2 = h1[-cyc.size:] - h1[-cyc.size - 1], h2[-cyc.size:] - h2[-cyc.size - 1]
    assert np.ptp(l1) > 1e-3  # the minor loop is not trivial
    assert np.max(np.abs(l1 - l2)) <= 1e-10 * np.ptp(l1) + 1e-12
    # but the branches themselves differ (the history matters for the level)
    assert abs(h1[-1] - h2[-1]) > 1e-3


def slow_play(r, w, v_seq):
    p = [0.0] * len(r)
    out = []
    for v in [0.0] + list(v_seq):
        for j in range(len(r)):
            p[j] = max(v - r[j], min(v + r[j], p[j]))
        out.append(sum(w[j] * (p[j] - v) for j in range(len(r))))
    return np.array(out[1:])


def test_prandtl_ishlinskii_equals_slow_python_and_closed_form():
    st, kind, m, ht = _op("pi")
    r, w = ht[0, :m], ht[1, :m]
    v = _walk(400, -10.0, 100.0, 5.0, RNG)
    got, r0 = _run_op(kind, m, ht, v)
    assert r0 == 0.0
    assert np.max(np.abs(got - slow_play(r, w, v))) <= 1e-12 * max(1.0, np.max(np.abs(got)))
    # closed form for a monotone ramp from rest: p_j = max(0, v − r_j); then down from M: min(v + r_j, p_j(M))
    up = np.linspace(0, 60, 121)
    dn = np.linspace(60, 5, 111)
    g, _ = _run_op(kind, m, ht, np.r_[up, dn])
    pu = np.maximum(0.0, up[:, None] - r[None, :])
    pd = np.minimum(dn[:, None] + r[None, :], np.maximum(0.0, 60 - r)[None, :])
    want = np.r_[((pu - up[:, None]) * w).sum(1), ((pd - dn[:, None]) * w).sum(1)]
    assert np.max(np.abs(g - want)) <= 1e-12 * np.max(np.abs(want))


def test_bouc_wen_exact_solution_against_ode_integration():
    st, kind, m, ht = _op("bouc_wen")
    A, beta, gamma = ht[0, 0], ht[0, 1], ht[0, 2]
    v = np.r_[np.linspace(0, 50, 26), np.linspace(50, 10, 9), 35.0, -5.0, 20.0, 19.0, 60.0]
    got, _ = _run_op(kind, m, ht, v)

    def f(z, dv):  # dz/dv along a direction sign(dv)
        return A - beta * math.copysign(1.0, dv) * z - gamma * abs(z)

    z, prev, want = 0.0, 0.0, []
    for x in v:  # RK4 in steps of ≤ 0.002 V
        n = max(1, int(math.ceil(abs(x - prev) / 0.002)))
        h = (x - prev) / n
        for _ in range(n):
            k1 = f(z, h)
            k2 = f(z + 0.5 * h * k1, h)
            k3 = f(z + 0.5 * h * k2, h)
            k4 = f(z + h * k3, h)
            z += h * (k1 + 2 * k2 + 2 * k3 + k4) / 6
        prev = x
        want.append(z)
    assert np.max(np.abs(got - np.array(want))) <= 1e-6 * max(1.0, np.max(np.abs(want)))
    # bounded by the envelope A/(β − |γ|)
    assert np.max(np.abs(got)) <= A / (beta - abs(gamma)) + 1e-9


@pytest.mark.parametrize("family", ["preisach", "pi", "bouc_wen"])
def test_loop_orientation(family):
    """ccw: the displacement lags (y descending above y ascending); cw the mirror."""
    tri = references.triangle(5.0, 20.0, 2).values
    half = tri.size // 2
    found = {}
    for seed in range(40):
        st = draw_stage(seed, family=family, extra_delay=0)
        o = st.hysteresis["orientation"]
        if o in found:
            continue
        s = run_open_loop(st, tri, None, seed=0)
        k = np.arange(half, tri.size)
        asc = k[: k.size // 2][np.argmin(np.abs(tri[k[: k.size // 2]] - 2.5))]
        dsc = k[k.size // 2:][np.argmin(np.abs(tri[k[k.size // 2:]] - 2.5))]
        found[o] = s["y0_true"][dsc] - s["y0_true"][asc]
        if len(found) == 2:
            break
    assert found["ccw"] > 0.01 and found["cw"] < -0.01, found


def test_hysteresis_width_and_operating_slope_as_drawn():
    """The drawn loop width (0→60→0 V) and mean loss slope (0→20→0 V) come out of the operator."""
    for seed in range(6):
        st = draw_stage(seed)
        h = st.hysteresis
        kind, m, ht = _table(h)

        def loss(v):
            raw, r0 = _run_op(kind, m, ht, v)
            return h["s_lin"] * v + h["sigma"] * h["kappa"] * (raw - r0)

        up = np.linspace(0, 60, 3001)
        lu = loss(np.r_[up, up[::-1]])
        width = np.max(np.abs(lu[3001:][::-1] - lu[:3001]))
        assert width == pytest.approx(h["width_v"], rel=1e-6)
        up2 = np.linspace(0, 20, 3001)
        v2 = np.r_[up2, up2[::-1]]
        assert np.polyfit(v2, loss(v2), 1)[0] == pytest.approx(h["loss_slope"], abs=1e-9)


# ------------------------------------------------------------------------------------------
# charge circuit and mechanics


@pytest.mark.parametrize("n_stacks", [1, 2])
def test_charge_circuit_equations_every_tick(n_stacks):
    st = draw_stage(4, n_stacks=n_stacks, effects={"charge_leakage": 20.0, "creep": True})
    u = np.r_[references.zigzag(4.0, 4, 40.0).values, references.chirp().values]
    s = run_open_loop(st, u, 0.7 * u[::-1], seed=1, internals=True)
    ch = st.charge
    for i in range(2):
        ncp, ntem, ce = n_stacks * ch["c_p_uF_per_stack"][i], n_stacks * ch["t_em_per_stack"][i], ch["c_e_uF"][i]
        ve, up, uh, va, q, y = (s[f"{k}{i}"] for k in ("v_e", "u_p", "u_h", "v_amp", "q_leak", "y_charge"))
        scale = np.max(np.abs(va))
        assert np.max(np.abs(va - (uh + up + ve))) <= 1e-12 * scale                       # eq. 4.9
        lhs, rhs = ce * ve + q, ncp * up + ntem * 0.5 * y                                 # eq. 4.6, Δ_p = y/2
        assert np.max(np.abs(lhs - rhs)) <= 1e-12 * np.max(np.abs(rhs))
        assert np.max(np.abs(q)) > 0  # the leak is on
        # the charge circuit saw the true position of its path at that tick
        assert np.max(np.abs(y - s[f"y{i}_true"])) == 0.0


def test_each_path_equals_lfilter_of_its_transfer_function():
    st = draw_stage(6)
    u = RNG.normal(0.0, 1.0, 3000)
    for name, g in st.mechanics.items():
        if not name.startswith("g"):
            continue
        A, B, C = path_state_space(g["k"], g["n"], g["p"], g["a1"], g["a2"])
        x = np.zeros(3)
        y = np.empty(u.size)
        for k in range(u.size):
            y[k] = C @ x
            x = A @ x + B * u[k]
        want = lfilter([0.0, g["k"], g["k"] * g["n"]], np.convolve([1.0, g["p"]], [1.0, g["a1"], g["a2"]]), u)
        assert np.max(np.abs(y - want)) <= 1e-10 * np.max(np.abs(want)), name
        # every drawn path is stable
        assert np.all(np.abs(np.linalg.eigvals(A)) < 1), name


def test_the_plant_is_G_times_the_effective_voltage():
    """y_true = G·(u_p/10) through the whole plant (eq. 5.14), against lfilter on the recorded u_p."""
    st = draw_stage(8)
    u = _walk(2500, 0.0, 5.0, 0.2, RNG)
    s = run_open_loop(st, u, 0.5 + 0.5 * u[::-1], seed=0, internals=True)
    up = [s["u_p0"] / REF_GAIN, s["u_p1"] / REF_GAIN]

    def G(name, x):
        g = st.mechanics[name]
        return lfilter([0.0, g["k"], g["k"] * g["n"]], np.convolve([1.0, g["p"]], [1.0, g["a1"], g["a2"]]), x)

    y0 = G("g00", up[0]) + G("g10", up[1])
    y1 = G("g01", up[0]) + G("g11", up[1])
    assert np.max(np.abs(s["y0_true"] - y0)) <= 1e-10 * np.max(np.abs(y0))
    assert np.max(np.abs(s["y1_true"] - y1)) <= 1e-10 * np.max(np.abs(y1))


def test_g10_has_its_own_dynamics():
    u = RNG.normal(0.0, 1.0, 4000)
    for seed in range(5):
        m = draw_stage(seed).mechanics

        def G(name):
            g = m[name]
            return lfilter([0.0, g["k"], g["k"] * g["n"]], np.convolve([1.0, g["p"]], [1.0, g["a1"], g["a2"]]), u)

        y10, y01 = G("g10"), G("g01")
        c = np.dot(y10, y01) / np.dot(y01, y01)  # the best multiple of G01
        assert np.linalg.norm(y10 - c * y01) / np.linalg.norm(y10) > 0.05, seed


# ------------------------------------------------------------------------------------------
# reproducibility, conventions, effects


def test_same_seed_same_stage_and_signals_different_seeds_differ():
    a, b, c = draw_stage(11), draw_stage(11), draw_stage(12)
    assert a.truth() == b.truth()
    assert a.truth() != c.truth()
    u = references.zigzag(3.0, 3, 30.0).values
    s1, s2, s3 = run_open_loop(a, u, None, seed=5), run_open_loop(b, u, None, seed=5), run_open_loop(a, u, None, seed=6)
    for k in s1:
        assert np.array_equal(s1[k], s2[k]), k
    assert not np.array_equal(s1["y0"], s3["y0"])  # another noise seed
    assert np.array_equal(s1["y0_true"], s3["y0_true"])  # the same stage
    # forcing a choice or asking for an effect changes no other draw
    f = draw_stage(11, family="pi", n_stacks=1, effects={"creep": True})
    assert f.mechanics == a.mechanics and f.amplifier == a.amplifier and f.sensing == a.sensing
    assert json.loads(json.dumps(a.truth())) == a.truth()


def test_spec_strings_round_trip_and_errors_are_named():
    st = parse_stage_spec("foreign:7:family=bouc_wen,n_stacks=1,creep=0.05,delay=on")
    assert (st.family, st.n_stacks, st.effects) == ("bouc_wen", 1, {"creep": 0.05, "delay": 1})
    assert parse_stage_spec(st.spec).truth() == st.truth()
    assert parse_stage_spec("foreign:7").truth() == draw_stage(7).truth()
    bad = {"foreign": "expected", "foreign:x": "not an integer", "twin:3": "expected", "foreign:-1": ">= 0",
           "foreign:3:bogus=1": "unknown key 'bogus'", "foreign:3:creep=abc": "creep", "foreign:3:family=lin": "family",
           "foreign:3:creep": "key=value", "foreign:3:n_stacks=3": "n_stacks", "foreign:3:creep=5": "[0.0001, 0.2]",
           "foreign:3:delay=1,delay=2": "twice"}
    for spec, words in bad.items():
        with pytest.raises(ForeignStageError) as e:
            parse_stage_spec(spec)
        assert words in str(e.value), (spec, str(e.value))
        assert isinstance(e.value, PiezoLabError)
    with pytest.raises(ForeignStageError, match="unknown effect 'creeep'"):
        draw_stage(1, effects={"creeep": True})
    with pytest.raises(ForeignStageError, match="unknown effect"):
        make_foreign_recording("warp")


def test_effect_names_are_the_diagnosis_catalogue():
    from piezo_env.diagnosis.synth import SYNTH_EFFECTS

    assert EFFECT_NAMES == tuple(SYNTH_EFFECTS)


def test_ve_convention_shifts_ve_by_one_sample():
    nxt = draw_stage(9, ve_convention="next_row")
    same = draw_stage(9, ve_convention="same_row")
    u = references.zigzag(3.0, 3, 30.0).values
    a, b = run_open_loop(nxt, u, 0.5 * u, seed=2), run_open_loop(same, u, 0.5 * u, seed=2)
    assert np.array_equal(a["y0"], b["y0"]) and np.array_equal(a["y1_true"], b["y1_true"])
    for i in (0, 1):
        assert np.array_equal(b[f"ve{i}"][:-1], a[f"ve{i}"][1:])
        assert np.max(np.abs(b[f"ve{i}"] - a[f"ve{i}"])) > 1e-3  # not the same rows
    # V_e responds to the command in the same row only in same_row (no delay), one row later in next_row
    step = np.r_[np.zeros(50), np.full(50, 2.0)]
    ra, rb = run_open_loop(nxt, step, None, seed=0), run_open_loop(same, step, None, seed=0)
    assert abs(ra["ve0"][50] - ra["ve0"][49]) < 5e-3 < abs(rb["ve0"][50] - rb["ve0"][49])


def _rich_command(n_stair=2000):
    """A stair up to 5.5 V, then a 400 Hz sine (fast enough for a slew limit)."""
    t = np.arange(3000) / 5000
    return np.r_[np.repeat([0.5, 2.0, 5.5, 3.0], n_stair // 4), 2.5 + 1.5 * np.sin(2 * np.pi * 400 * t)]


def test_every_effect_changes_the_output_and_is_off_unless_asked():
    u0 = _rich_command()
    u1 = 0.8 * u0[::-1]
    base = draw_stage(2, extra_delay=0)
    ref = run_open_loop(base, u0, u1, seed=4)
    for empty in ({}, None, {"creep": None, "delay": False}):
        again = run_open_loop(draw_stage(2, extra_delay=0, effects=empty), u0, u1, seed=4)
        assert all(np.array_equal(ref[k], again[k]) for k in ref)
    par0, _ = pack(base)
    for name in EFFECT_NAMES:
        st = base.with_effects({name: True})
        assert st.effects == {name: EFFECTS[name].default}
        par, _ = pack(st)
        assert not np.array_equal(par, par0), name
        s = run_open_loop(st, u0, u1, seed=4)
        d = max(np.max(np.abs(s[k] - ref[k])) for k in ("y0", "y1", "ve0", "ve1"))
        assert d > 1e-3, (name, d)  # µm or V


def test_per_tick_plant_equals_the_open_loop_kernel():
    """Across a noise-block boundary, with effects that carry state, in both V_e conventions."""
    n = NOISE_BLOCK + 300
    u0 = np.resize(_rich_command(), n)
    u1 = np.resize(references.zigzag(3.0, 3, 40.0).values, n)
    fx = {"creep": True, "thermal_drift": True, "charge_leakage": True, "rate_dependent_hysteresis": True,
          "resonance": True, "sensor_nonlinearity": True, "delay": 1}
    for conv in ("next_row", "same_row"):
        st = draw_stage(5, ve_convention=conv, effects=fx)
        k = run_open_loop(st, u0, u1, seed=9)
        p = ForeignPlant(st, seed=9)
        rows = np.array([p.true_position_um + p.record_row(u0[i], u1[i]) for i in range(n)])
        for j, name in enumerate(("y0_true", "y1_true", "y0", "y1", "ve0", "ve1")):
            assert np.max(np.abs(rows[:, j] - k[name])) <= 1e-12, (conv, name)
        p.reset()  # reset gives the same run again
        assert p.record_row(u0[0], u1[0]) == tuple(rows[0, 2:])


def test_recording_reads_back(tmp_path):
    from piezo_env.recording import read_recording, write_recording

    rec, truth = make_foreign_recording("charge_leakage", seed=3, excitation_kind="chirp", duration_s=0.6)
    assert rec.columns == ("t", "u0", "y0", "u1", "y1", "ve0", "ve1")
    assert rec.meta["source"] == "foreign stage"
    leaked = {str(truth["stage"]["seed"]), truth["stage"]["spec"]}
    assert not any(v in leaked for v in rec.meta.values()) and "seed" not in rec.meta
    assert truth["effect"] == "charge_leakage" and truth["contribution_rms_ve_v"] > 0
    json.dumps(truth)
    back = read_recording(write_recording(rec, tmp_path / "f.csv"))
    for c in rec.columns:
        assert np.allclose(back[c], rec[c], rtol=1e-8, atol=1e-12), c
    assert back.axes == 2 and back.meta["source"] == "foreign stage"
    null, t0 = make_foreign_recording(None, seed=3, duration_s=0.2, two_axis=True)
    assert t0["effect"] == "none" and t0["contribution_rms_um"] == 0.0 and np.any(null["u1"] != 0)


def test_identification_set_is_what_a_user_records():
    st = draw_stage(1)
    ids = identification_set(st, 0, short=True)
    assert set(ids) == {"ramp", "zigzag", "chirp0", "chirp1"}
    c0, c1 = ids["chirp0"], ids["chirp1"]
    assert np.all(c0["u1"] == 0) and np.all(c1["u0"] == 0) and np.ptp(c0["u0"]) > 2.5
    assert np.array_equal(c0["u0"], references.chirp().values)
    assert np.array_equal(ids["zigzag"]["u0"], ids["zigzag"]["u1"])
    assert np.max(ids["ramp"]["u0"]) == pytest.approx(5.0)
    for r in ids.values():
        r.validate()
        assert "seed" not in r.meta


# ------------------------------------------------------------------------------------------
# closed loop: kernel, backend, emulator, the thesis gains


def _wide_safety(**kw):
    from piezo_env.hardware.safety import SafetyConfig

    d = dict(u_min_v=-10.0, u_max_v=10.0, slew_v_per_ms=0.0, y_limit_um=1e3, watchdog_periods=10 ** 7,
             error_limit_um=1e3, growth_floor_um=1e3, check_gains=False)
    d.update(kw)
    return SafetyConfig(**d)


def test_closed_loop_kernel_equals_realtime_on_the_backend():
    from baselines.thesis import thesis_gains
    from piezo_env.hardware import StopReason
    from piezo_env.hardware.realtime import run

    st = draw_stage(1, extra_delay=0, effects={"creep": True, "sensor_nonlinearity": True})
    ref = references.sine(60.0, 0.3)
    g = thesis_gains("sine60")
    k = run_closed_loop(st, ref, g, seed=3, record=True)
    b = ForeignBackend(st, seed=0)
    out = run(b, ref, g, safety=_wide_safety(), seed=3)  # reseeded through reset(seed)
    assert out.reason == StopReason.COMPLETED
    n = ref.n
    for a, c in (("u0", "u0"), ("u1", "u1"), ("y0_meas", "y0_meas"), ("y1_meas", "y1_meas"), ("v_e0", "v_e0"),
                 ("v_e1", "v_e1"), ("u_ctrl", "u_ctrl"), ("u_cmp1", "u_cmp1")):
        assert np.max(np.abs(out.signals[a][:n] - k.signals[c])) <= 1e-9, a
    for p in ("a", "b"):
        assert out.metrics["error_std_nm"][p] == pytest.approx(k.metrics["error_std_nm"][p], rel=1e-9)
    assert out.metrics["sync_std_nm"] == pytest.approx(k.metrics["sync_std_nm"], rel=1e-9)
    assert k.metrics["scored_ticks"] == int(ref.mask.sum())
    # the backend tells only the public description
    d = b.describe()
    assert d["backend"] == "foreign" and d["stage"] == st.spec and d["family"] == st.family
    text = json.dumps(d)
    for hidden in ("ve_convention", "loss_slope", "orientation", "c_e", st.ve_convention):
        assert hidden not in text


def test_make_backend_builds_the_foreign_backend_from_a_spec():
    from piezo_env.hardware import ConfigurationError, make_backend

    b = make_backend("foreign", stage="foreign:1", seed=2)
    assert isinstance(b, ForeignBackend) and b.describe()["stage"] == draw_stage(1).spec and b.plant.seed == 2
    with pytest.raises(ConfigurationError, match="foreign:x"):
        make_backend("foreign", stage="foreign:x")


def test_closed_loop_saturation_and_divergence():
    """Unstable gains hit the amplifier's clamp (counted, the plant stays bounded, as the twin's);
    a non-finite value that reaches the plant stops the run at the next tick (``diverged``)."""
    from piezo_env.control.gains import Gains
    from piezo_env.references import Reference

    st = draw_stage(1, extra_delay=0)
    ref = references.sine(30.0, 0.4)
    m = run_closed_loop(st, ref, Gains(kp=40.0, ki=5.0), seed=0).metrics
    assert not m["diverged"] and m["counts"]["amplifier_limit"] > 100 and m["error_std_nm"]["a"] > 1000
    vals = ref.values.copy()
    vals[500] = np.nan
    r = run_closed_loop(st, Reference("nan", vals, ref.mask, "position"), Gains(), seed=0, record=True)
    assert r.metrics["diverged"] and r.metrics["stop_tick"] == 501
    assert len(r.signals["y0"]) == 501 and np.all(np.isfinite(r.signals["y0"]))


def test_thesis_gains_on_a_handful_of_stages():
    """The published gains (30 Hz) on six drawn stages without extra delay: printed; most are stable.

    Not a target: about a quarter of the family is unstable with these gains (docs/FOREIGN.md,
    "What the thesis gains do on foreign stages"), which is the point of the family.
    """
    from baselines.thesis import thesis_gains

    g = thesis_gains("sine30")
    ref = references.sine(30.0, 0.4)
    ok = 0
    print()
    for seed in range(6):
        st = draw_stage(seed, extra_delay=0)
        m = run_closed_loop(st, ref, g, seed=0).metrics
        e = m["error_std_nm"]
        assert math.isfinite(e["a"]) and math.isfinite(e["b"])
        stable = not m["diverged"] and e["a"] < 1000.0
        ok += stable
        print(f"  {st.spec:12s} {st.family:9s} n_stacks {st.n_stacks} amp order {st.amplifier['order']} "
              f"{st.amplifier['bandwidth_hz'][0]:5.0f} Hz: error std A {e['a']:8.1f} nm, B {e['b']:8.1f} nm"
              f"{'' if stable else '  (unstable)'}")
    assert ok >= 4


def test_controller_model_kind_is_the_polynomial():
    from piezo_env.foreign.closed_loop import KIND_POLY, default_controller_model
    from piezo_env.hysteresis.everett import KIND_POLY as TWIN_KIND_POLY
    from piezo_env.simulator import Simulator

    assert KIND_POLY == TWIN_KIND_POLY
    cm = default_controller_model()
    assert np.array_equal(cm.coeffs, Simulator().controller_coeffs)


def test_emulator_serves_a_foreign_stage():
    """The emulator process with config "stage": in wait mode it equals the kernel to 1e-9."""
    from baselines.thesis import thesis_gains
    from piezo_env.hardware import ConfigurationError, StopReason
    from piezo_env.hardware.emulator import EmulatorBackend
    from piezo_env.hardware.realtime import run

    with pytest.raises(ConfigurationError, match="unknown key"):
        EmulatorBackend(stage="foreign:3:warp=1")
    st = draw_stage(4, extra_delay=0)
    ref = references.sine(30.0, 0.2, warmup_s=0.05)
    g = thesis_gains("sine30")
    k = run_closed_loop(st, ref, g, seed=2, record=True)
    b = EmulatorBackend(seed=2, mode="wait", watchdog_periods=10 ** 7, timeout_s=60, stage=st.spec)
    out = run(b, ref, g, safety=_wide_safety(), close_backend=True)
    assert out.reason == StopReason.COMPLETED
    assert np.max(np.abs(out.signals["y0_meas"][:ref.n] - k.signals["y0_meas"])) <= 1e-9
    assert np.max(np.abs(out.signals["u1"][:ref.n] - k.signals["u1"])) <= 1e-9


# ------------------------------------------------------------------------------------------
# the independence rule


FORBIDDEN = ("piezo_env.plant", "piezo_env.hysteresis", "piezo_env.loop", "piezo_env.simulator",
             "piezo_env.diagnosis")
ALLOWED = {("closed_loop.py", "piezo_env.simulator"): "default controller coefficients only",
           ("synth.py", "piezo_env.diagnosis.synth"): "the excitation signal generator only"}


def test_foreign_package_does_not_import_the_twin_plant():
    pkg = ROOT / "piezo_env" / "foreign"
    for f in sorted(pkg.glob("*.py")):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                if node.level:
                    base = ["piezo_env", "foreign"][: 2 - node.level + 1]
                    mod = ".".join(base + ([mod] if mod else []))
                names = [mod]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            for mod in names:
                if mod.startswith(FORBIDDEN):
                    assert (f.name, mod) in ALLOWED, f"{f.name} imports {mod}"
