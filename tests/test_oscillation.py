"""The oscillation stop of the safety layer, the identification recordings (`record`) and `run --table`.

The detector is checked against independent references (scipy's Butterworth design, a numpy
sliding RMS), on synthetic signals whose answer follows from their construction, on the twin's
normal runs (no trip) and on foreign stages with one sample of extra loop delay, where the
shipped BO/RL gains limit-cycle: the stop must come within 100 ticks (20 ms) of the onset.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import signal as ss

from piezo_env import Simulator, references
from piezo_env.control.gains import Gains
from piezo_env.control.oscillation import OscillationDetector, highpass_biquad
from piezo_env.foreign import parse_stage_spec
from piezo_env.hardware import ForeignBackend
from piezo_env.hardware.realtime import FLAG_RAMP, run
from piezo_env.hardware.safety import SafetyConfig, StopReason
from piezo_env.hardware.sim_backend import SimBackend
from piezo_env.recording import RecordingWriter, read_recording
from tuners.gaintable import DATA_DIR, GainTable
from baselines.thesis import thesis_gains

NO_WD = 10**7
FS = 5000.0


@pytest.fixture(scope="module")
def sim():
    return Simulator()


def envelope_um(sig):
    """Detector-independent oscillation envelope [µm]: 4th-order 500 Hz high-pass of both path errors,
    largest |value| over the last 6 ticks."""
    sos = ss.butter(4, 500.0, "highpass", fs=FS, output="sos")
    h = np.maximum(np.abs(ss.sosfilt(sos, sig["r"] - sig["y0_meas"])), np.abs(ss.sosfilt(sos, sig["r"] - sig["y1_meas"])))
    return np.array([h[max(0, k - 5):k + 1].max() for k in range(h.size)])


# ------------------------------------------------------------------------------------------
# the detector itself


def test_highpass_is_scipys_butterworth():
    for f in (100.0, 400.0, 1200.0):
        b, a = ss.butter(2, f, "highpass", fs=FS)
        b0, b1, b2, a1, a2 = highpass_biquad(f, FS)
        assert np.allclose([b0, b1, b2], b, rtol=1e-12) and np.allclose([1.0, a1, a2], a, rtol=1e-12)


def test_window_rms_equals_numpy_over_many_ring_turns():
    rng = np.random.default_rng(4)
    n, w = 1000, 40
    r = np.zeros(n)
    y0 = rng.normal(0, 0.01, n)
    y1 = rng.normal(0, 0.02, n)
    det = OscillationDetector(window=w, floor_um=1e3)  # never trips: compare the statistics only
    b, a = ss.butter(2, 400.0, "highpass", fs=FS)
    h0, h1 = ss.lfilter(b, a, r - y0), ss.lfilter(b, a, r - y1)
    for k in range(n):
        assert det.update(r[k], y0[k], y1[k]) == 0
        if k >= 2 * w and k % 37 == 0:
            for h, e, ep in ((h0, det.rms_um[0], det.previous_rms_um[0]), (h1, det.rms_um[1], det.previous_rms_um[1])):
                assert e == pytest.approx(math.sqrt(np.mean(h[k - w + 1:k + 1] ** 2)), rel=1e-9)
                assert ep == pytest.approx(math.sqrt(np.mean(h[k - 2 * w + 1:k - w + 1] ** 2)), rel=1e-9)


def test_sustained_oscillation_trips_and_decaying_ringing_does_not():
    t = np.arange(3000) / FS
    r = np.full(t.size, 1.2)
    # a 900 Hz oscillation of 0.2 µm amplitude from tick 1000: RMS 141 nm > the 50 nm floor
    osc = np.where(t >= 0.2, 0.2 * np.sin(2 * np.pi * 900 * (t - 0.2)), 0.0)
    k = OscillationDetector().run(r, r + osc, r)
    assert k is not None and 1000 < k < 1040
    # the same on path B only: path B trips
    det = OscillationDetector()
    assert det.run(r, r, r + osc) == k
    # a 0.4 µm stair edge at tick 1000 ringing at 900 Hz, 0.3 µm, decaying with τ = 5 ms: no trip
    step = np.where(t >= 0.2, 0.4, 0.0)
    ring = np.where(t >= 0.2, 0.3 * np.exp(-(t - 0.2) / 5e-3) * np.sin(2 * np.pi * 900 * (t - 0.2)), 0.0)
    assert OscillationDetector().run(step, step + ring, step) is None
    # ...but the same ringing without the step in the reference is an oscillation out of nowhere: it trips
    assert OscillationDetector().run(r, r + ring, r) is not None
    # a 200 Hz, 1.2 µm sine tracked with a 3 % gain error and noise: no trip
    rs = 1.2 + 1.2 * np.sin(2 * np.pi * 200 * t - np.pi / 2)
    noise = np.random.default_rng(1).normal(0, 0.003, t.size)
    assert OscillationDetector().run(rs, 1.03 * rs + noise, 0.97 * rs) is None


def test_ringing_after_a_stair_edge_must_persist_one_more_window():
    """Right after an edge the previous window holds the quiet before it, so any ringing in the first
    window is "not decaying". A foreign stage's retuned stair rang 419.8 nm RMS in that window against
    a 418.5 nm threshold and was stopped, though the ringing died out (3.2 nm error std unguarded;
    docs/HARDWARE.md). Near an edge the condition must hold one window later as well."""
    t = np.arange(3000) / FS
    j = np.arange(t.size) - 1000
    step = np.where(j >= 0, 0.4, 0.0)
    # 1 µm at 820 Hz decaying with τ = 10 ms: first-window RMS ≈ 0.5 µm > 50 nm + 1.5·0.4·e^(−1/2) µm
    ring = np.where(j >= 0, 1.0 * np.exp(-np.maximum(j, 0) / 50.0) * np.sin(2 * np.pi * 820 * t), 0.0)
    det = OscillationDetector()
    tripped_first_window = False
    for k in range(t.size):
        assert det.update(step[k], step[k] + ring[k], step[k]) == 0, f"tick {k}: {det.rms_um} > {det.threshold_um}"
        if 1000 + 40 <= k < 1000 + 80:
            e, ep = det.rms_um[0], det.previous_rms_um[0]
            tripped_first_window |= e > det.threshold_um and e >= 0.9 * ep
    assert tripped_first_window  # the one-window rule alone would have stopped this run
    # the same edge followed by a ringing that does not decay (212 nm RMS) is stopped one window (40 ticks)
    # after the condition first holds, once the allowance has decayed below the ringing
    ring2 = np.where(j >= 0, 0.3 * np.sin(2 * np.pi * 900 * t), 0.0)
    det, first, k = OscillationDetector(), None, None
    for i in range(t.size):
        trip = det.update(step[i], step[i] + ring2[i], step[i])
        e, ep = det.rms_um[0], det.previous_rms_um[0]
        if first is None and e > det.threshold_um and e >= 0.9 * ep:
            first = i
        if trip:
            k = i
            break
    assert first is not None and k is not None and first + 38 <= k <= first + 42, (first, k)


def test_bad_detector_settings_are_named():
    with pytest.raises(ValueError, match="osc_window"):
        SafetyConfig(osc_window=1)
    with pytest.raises(ValueError, match="osc_floor_um"):
        SafetyConfig(osc_floor_um=0.0)


# ------------------------------------------------------------------------------------------
# normal runs do not trip


def _tables():
    return {n: GainTable.load(DATA_DIR / f"{n}.json", check_stability=False)
            for n in ("bo_table", "rl_ppo_table", "rl_sac_table", "thesis_table_7_1")}


def test_no_trip_on_the_thesis_runs_and_the_shipped_tables(sim):
    safety = SafetyConfig.from_params(sim.params, watchdog_periods=NO_WD, check_gains=False)
    runs = []
    for name in ("stair", "sine30", "sine60", "sine100"):
        ref = references.stair() if name == "stair" else references.sine(float(name[4:]), 1.0)
        for cfg in ("none", "lin", "lin_sync"):
            runs.append((f"thesis {cfg}", ref, thesis_gains(name, cfg)))
    for tn, tab in _tables().items():
        for f in tab.breakpoints_hz:
            ref = references.stair() if f <= 1.0 else references.sine(f, 1.0)
            runs.append((f"{tn} row {f:g}", ref, tab.gains_at(f)))
    for label, ref, g in runs:
        out = run(SimBackend(sim, seed=0, n_ticks=ref.n), ref, g, safety=safety)
        assert out.reason == StopReason.COMPLETED, f"{label} {ref.name}: {out.message}"
    assert len(runs) >= 12 + 27


# ------------------------------------------------------------------------------------------
# foreign stages with one more sample of loop delay: the limit cycle is stopped within 20 ms


def test_limit_cycles_stopped_within_20_ms_on_foreign_stages_with_extra_delay():
    tabs = {n: GainTable.load(DATA_DIR / f"{n}.json", check_stability=False) for n in ("bo_table", "rl_ppo_table")}
    free = SafetyConfig(watchdog_periods=NO_WD, oscillation=False, growth_windows=10**6, error_limit_um=1e6,
                        trip_on_range=False, y_limit_um=1e6, check_gains=False)
    guarded = SafetyConfig(watchdog_periods=NO_WD, check_gains=False)
    cycling = 0
    stage_seeds = set()
    for seed in range(5):
        stage = parse_stage_spec(f"foreign:{seed}:extra_delay=1")
        for f in (30.0, 60.0):
            ref = references.sine(f, 0.6)
            for tn, tab in tabs.items():
                g = tab.gains_at(f)
                un = run(ForeignBackend(stage, seed=0), ref, g, safety=free)
                s_un = {k: v[un.signals["flag"] != FLAG_RAMP] for k, v in un.signals.items()}
                env_un = envelope_um(s_un)
                gd = run(ForeignBackend(stage, seed=0), ref, g, safety=guarded)
                s_gd = {k: v[gd.signals["flag"] != FLAG_RAMP] for k, v in gd.signals.items()}
                # identical up to the stop (same commands, same noise)
                m = len(s_gd["t"])
                assert np.array_equal(s_gd["y0_meas"], s_un["y0_meas"][:m])
                env = envelope_um(s_gd)
                # no episode above 100 nm lasts 100 ticks before the stop (or the end)
                above = np.r_[0, (env > 0.1).astype(int), 0]
                d = np.diff(above)
                runs_len = np.flatnonzero(d == -1) - np.flatnonzero(d == 1)
                assert runs_len.size == 0 or runs_len.max() <= 100, (stage.spec, ref.name, tn, runs_len.max())
                if np.median(env_un[-500:]) > 1.0:  # the unguarded run ends in a µm limit cycle
                    cycling += 1
                    stage_seeds.add(seed)
                    assert gd.reason == StopReason.OSCILLATION, (stage.spec, ref.name, tn, gd.message)
                    assert gd.signals["u0"][-1] == 0.0 and gd.signals["u1"][-1] == 0.0
                    assert "sustained oscillation" in gd.message
    assert cycling >= 8 and len(stage_seeds) >= 3  # the test is not vacuous


def test_oscillation_stop_reason_in_the_recording(tmp_path):
    stage = parse_stage_spec("foreign:0:extra_delay=1")
    g = GainTable.load(DATA_DIR / "bo_table.json", check_stability=False).gains_at(30.0)
    rec = tmp_path / "osc.csv"
    out = run(ForeignBackend(stage, seed=0), references.sine(30.0, 0.4), g, record=rec,
              safety=SafetyConfig(watchdog_periods=NO_WD, check_gains=False))
    assert out.reason == StopReason.OSCILLATION and out.metrics["diverged"]
    r = read_recording(rec)
    assert r.meta["stop_reason"] == "oscillation" and int(r.meta["stop_tick"]) == out.metrics["stop_tick"]
    assert r.meta["stop_message"].startswith(f"tick {out.metrics['stop_tick']}: sustained oscillation")
    assert r.data["u0"][-1] == 0.0


def test_reserved_metadata_is_pending_until_filled(tmp_path):
    p = tmp_path / "x.csv"
    w = RecordingWriter(p, ["t", "u0", "y0"], {"source": "test"}, reserve={"stop_reason": 10}, chunk_rows=2)
    w.append({"t": [0.0, 2e-4, 4e-4], "u0": [0, 1, 2], "y0": [0, 1, 2]})
    assert read_recording(w.part).meta["stop_reason"] == "pending"  # a killed run says so
    w.fill("stop_reason", "a reason longer than ten bytes")
    w.close()
    r = read_recording(p)
    assert r.meta["stop_reason"] == "a reaso..." and r.data["y0"].tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="not reserved"):
        RecordingWriter(tmp_path / "y.csv", ["t", "u0", "y0"]).fill("nope", 1)


# ------------------------------------------------------------------------------------------
# the commands


def test_record_one_axis_on_the_foreign_backend_equals_the_stage_open_loop(tmp_path, capsys):
    from piezo_env.cli import main
    from piezo_env.foreign import run_open_loop

    out = tmp_path / "chirp1.csv"
    assert main(["record", "--backend", "foreign", "--stage", "foreign:3", "--signal", "chirp", "--drive-axis", "1",
                 "--out", str(out), "--watchdog", str(NO_WD)]) == 0
    assert "ended: completed" in capsys.readouterr().out
    rec = read_recording(out)
    assert "r" not in rec.data and rec.meta["driven_axis"] == "1" and rec.meta["stop_reason"] == "completed"
    assert "c_e_uF" not in rec.meta  # the twin's constants are not the foreign stage's
    chirp = references.chirp()
    n = chirp.n
    assert np.all(rec.data["u0"] == 0.0) and np.allclose(rec.data["u1"][:n], chirp.values, atol=1e-9)
    ref = run_open_loop(parse_stage_spec("foreign:3"), np.zeros(n), chirp.values, seed=0)
    assert np.allclose(rec.data["y1"][:n], ref["y1"], atol=1e-8) and np.allclose(rec.data["y0"][:n], ref["y0"], atol=1e-8)
    assert main(["record", "--backend", "foreign", "--stage", "foreign:3", "--signal", "chirp", "--drive-axis", "1",
                 "--out", str(out)]) == 2  # exists
    assert main(["record", "--backend", "foreign", "--stage", "foreign:3:bogus=1", "--signal", "ramp",
                 "--drive-axis", "0", "--out", str(tmp_path / "x.csv")]) == 2
    assert "bogus" in capsys.readouterr().err


def test_record_on_the_twin_feeds_identify(tmp_path, sim):
    from piezo_env.cli import main
    from piezo_env.identify.common import signal_of

    out = tmp_path / "ramp0.csv"
    assert main(["record", "--backend", "sim", "--signal", "ramp", "--drive-axis", "0", "--out", str(out),
                 "--watchdog", str(NO_WD)]) == 0
    rec = read_recording(out)
    ramp = references.ramp()
    # the twin's own open-loop run of the same signal (kernel, same noise seed)
    ol = sim.open_loop_axis(ramp, 0, seed=0).signals
    assert np.allclose(signal_of(rec, "y", 0)[:ramp.n], ol["y0_meas"], atol=1e-6)
    assert np.all(signal_of(rec, "u", 1) == 0.0)


def test_emulator_runs_a_foreign_stage_for_record_and_run(tmp_path, capsys):
    from piezo_env.cli import main

    out = tmp_path / "z.csv"
    assert main(["record", "--backend", "emulator", "--stage", "foreign:5:extra_delay=1", "--clock", "wait",
                 "--signal", "chirp", "--drive-axis", "0", "--out", str(out), "--watchdog", str(NO_WD)]) == 0
    assert read_recording(out).meta["backend_stage"] == "foreign:5:extra_delay=1"
    rc = main(["run", "--backend", "emulator", "--stage", "foreign:0:extra_delay=1", "--clock", "wait",
               "--reference", "sine30", "--duration", "0.4", "--watchdog", str(NO_WD)])
    text = capsys.readouterr().out
    assert rc == 1 and "ended: oscillation" in text


def test_run_table_verifies_against_the_twin(tmp_path, capsys, sim):
    from piezo_env.cli import main

    js = tmp_path / "v.json"
    assert main(["run", "--backend", "sim", "--table", str(DATA_DIR / "bo_table.json"), "--reference", "sine30,stair",
                 "--duration", "0.4", "--watchdog", str(NO_WD), "--json", str(js)]) == 0
    text = capsys.readouterr().out
    assert "measured std [nm]" in text and "sine30" in text and "stair" in text
    rep = json.loads(js.read_text())
    tab = GainTable.load(DATA_DIR / "bo_table.json", check_stability=False)
    by = {r["reference"]: r for r in rep["runs"]}
    assert by["sine30"]["gains"] == tab.gains_at(30.0).as_dict() and by["stair"]["gains"] == tab.gains_at(0.0).as_dict()
    # on the sim backend the measurement is the twin's kernel run (same noise) unless the slew limiter acted
    pred = sim.run(references.sine(30.0, 0.4), tab.gains_at(30.0), seed=0).metrics
    r = by["sine30"]
    assert r["predicted_std_nm"]["a"] == pytest.approx(pred["error_std_nm"]["a"], rel=1e-12)
    assert r["measured_std_nm"]["a"] == pytest.approx(pred["error_std_nm"]["a"], rel=1e-6)
    assert r["ratio"]["b"] == pytest.approx(1.0, rel=1e-6)
    # the default references are the table's rows (the 1 Hz row is the stair)
    from piezo_env.cli.hardware import table_references

    assert [x.name for x in table_references(tab)] == ["stair", "sine30", "sine60", "sine100", "sine200"]
    assert main(["run", "--table", str(tmp_path / "missing.json")]) == 2
