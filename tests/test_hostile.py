"""Hostile input: each bad input is one named line and exit code 2, never a traceback, a silent wrong
result or a destroyed file (the regression tests of the holes a fair attacker found)."""

from __future__ import annotations

import copy
import hashlib
import inspect
import json
import math
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from piezo_env import Gains
from piezo_env.cli import main
from piezo_env.control.gains import GainError
from piezo_env.params import ParameterError, TwinParams
from piezo_env.recording import FORMAT, Recording, RecordingError, read_recording, write_recording
from tuners.gaintable import THESIS_FILE, GainTable, GainTableError


def _digest(path) -> str:
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


def _one_error_line(err: str, cmd: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"piezo-lab {cmd}: error: "), err
    assert "Traceback" not in err
    return lines[0]


def _thesis_dict() -> dict:
    return json.loads(THESIS_FILE.read_text(encoding="utf-8"))


def _recording(path, n=600, seed=0, y_scale=1.0):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    u = 4 + 4 * np.sin(2 * np.pi * k / 200)
    rec = Recording({"t": k / 5000.0, "u0": u, "y0": y_scale * (1.5 * u + rng.normal(0, 1e-3, n))},
                    {"format": FORMAT, "sample_rate_hz": "5000", "source": "test", "axes": "1"})
    return write_recording(rec, path)


# ------------------------------------------------------------------ one CLI-wide rule
@pytest.mark.parametrize("content, word", [
    (None, "directory"),                              # a directory where a file is expected
    (b"\xff\xfe\x00garbage", "UTF-8"),                # non-UTF-8 bytes
    (b"[1, 2, 3]", "array"),                          # JSON of the wrong top-level type
    (b"null", "null"),                                # JSON null is not the default twin
    (b"[" * 100_000 + b"]" * 100_000, "nested"),      # RecursionError in json
    (b"{\"timing\": {\"sample_rate_hz\": 1}}", "5000"),  # passes the old rule, not the code
])
@pytest.mark.parametrize("option", ["--params", "--gains"])
def test_bad_input_file_is_one_line_with_the_path_once(tmp_path, capsys, content, word, option):
    p = tmp_path / "in.json"
    if content is None:
        p.mkdir()
    else:
        p.write_bytes(content)
    if option == "--gains" and word == "5000":
        p.write_bytes(b"{\"compensation\": \"no\"}")
        word = "compensation"
    assert main(["stability", option, str(p)]) == 2
    line = _one_error_line(capsys.readouterr().err, "stability")
    assert word in line and line.count(str(p)) == 1, line


def test_gains_booleans_and_enums_are_type_checked():
    with pytest.raises(GainError, match="compensation"):
        Gains.from_dict({"compensation": "no"})
    with pytest.raises(GainError, match="sync_mode"):
        Gains.from_dict({"sync_mode": ["x"]})
    with pytest.raises(GainError, match="object"):
        Gains.from_dict([1, 2])
    assert Gains.from_dict({"compensation": False}).vector()[8] == 0.0


def test_negative_seed_and_nan_tolerances_are_refused(capsys):
    for argv in (["simulate", "--seed", "-1"], ["diagnose", "x.csv", "--t-rtol", "nan"],
                 ["identify", "--t-rtol", "nan"], ["run", "--y-limit", "0"], ["run", "--ramp-ms", "1e12"],
                 ["simulate", "--duration", "1e9"], ["run", "--duration", "1e9"], ["tune", "--seed", "-3"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == 2, argv
    assert "Traceback" not in capsys.readouterr().err


def test_identify_gamma_abc_is_a_named_error(tmp_path, capsys):
    rec = _recording(tmp_path / "ramp.csv")
    assert main(["identify", "--ramp", str(rec), "--gamma", "abc"]) == 2
    assert "--gamma" in _one_error_line(capsys.readouterr().err, "identify")


def test_identify_loop_refuses_non_finite_results(tmp_path, capsys):
    rec = _recording(tmp_path / "loop.csv", n=3000, y_scale=1e300)
    assert main(["identify", "--loop", str(rec)]) == 2
    line = _one_error_line(capsys.readouterr().err, "identify")
    assert "rescale" in line and "y0" in line


# ------------------------------------------------------------------ gain tables
def test_unstable_table_is_not_certified_whatever_its_digest():
    d = _thesis_dict()
    d["gains"]["kp"]["values"] = [8.0] * len(d["breakpoints_hz"])
    d["provenance"]["params_digest"] = "0123456789abcdef"
    with pytest.raises(GainTableError, match="unstable"):
        GainTable.from_dict(d)


def test_a_stated_margin_above_the_recomputed_one_is_refused():
    d = _thesis_dict()
    d["margins"]["values"] = [v * 2 for v in d["margins"]["values"]]
    d["provenance"]["params_digest"] = "0123456789abcdef"
    with pytest.raises(GainTableError, match="certifies"):
        GainTable.from_dict(d)
    GainTable.from_dict(_thesis_dict())      # the shipped table itself passes


def test_absurd_k_a_never_reaches_the_c_header():
    t = GainTable.from_thesis()
    rows = [Gains(**{**g.as_dict(), "k_a0": 1e300}) for g in t.gains]
    with pytest.raises(GainTableError, match="at most"):
        GainTable(t.breakpoints_hz, rows, t.sync_mode, dict(t.provenance), t.margins)
    d = _thesis_dict()
    d["gains"]["k_a0"]["values"] = [1e300] * len(d["breakpoints_hz"])
    with pytest.raises(GainTableError, match="k_a0"):
        GainTable.from_dict(d)
    big = GainTable.from_thesis()
    big._y["k_a0"] = np.full(len(big), 1e300)           # past every check: the header still refuses it
    with pytest.raises(GainTableError, match="C float"):
        big.to_c_header()


def test_provenance_cannot_inject_csv_rows():
    d = _thesis_dict()
    d["provenance"]["x\nfreq_hz,1,2"] = "y"
    with pytest.raises(GainTableError, match="provenance key"):
        GainTable.from_dict(d)
    d = _thesis_dict()
    d["provenance"]["note"] = "a\u2028b\nc\rd"
    text = GainTable.from_dict(d).to_csv()
    plain = GainTable.from_dict(_thesis_dict()).to_csv()
    assert len(text.splitlines()) == len(plain.splitlines()) + 1


# ------------------------------------------------------------------ parameters and bounds
@pytest.mark.parametrize("key, value, word", [
    ("timing.extra_delay_samples", 10**8, "at most"),
    ("hysteresis.table_n", 200_000, "at most"),
    ("timing.sample_rate_hz", 1.0, "5000"),
    ("sensing.daq_bits", 10**9, "at most"),
    ("charge.c_e_uF", 10**400, "too large"),
])
def test_every_size_has_a_bound_with_its_reason(key, value, word):
    with pytest.raises(ParameterError, match=word):
        TwinParams({key: value})


def test_safe_ramp_is_a_generator_and_bounded():
    from piezo_env.hardware.safety import Guard, SafetyConfig

    g = Guard(SafetyConfig(), 5000.0)
    r = g.ramp((1.0, 2.0), 4)
    assert inspect.isgenerator(r)
    assert list(r) == [(0.75, 1.5), (0.5, 1.0), (0.25, 0.5), (0.0, 0.0)]
    with pytest.raises(ValueError, match="ramp_time_s"):
        SafetyConfig(ramp_time_s=1e9)


def test_limits_beyond_the_ratings_need_i_know(tmp_path, capsys):
    p = tmp_path / "wide.json"
    p.write_text(json.dumps({"mechanics": {"travel_um": 1e6}}))
    assert main(["run", "--params", str(p), "--duration", "0.2"]) == 2
    assert "--i-know" in _one_error_line(capsys.readouterr().err, "run")
    assert main(["run", "--y-limit", "1000", "--duration", "0.2"]) == 2
    assert "--i-know" in _one_error_line(capsys.readouterr().err, "run")


# ------------------------------------------------------------------ recordings
@pytest.mark.parametrize("ext", [".npz", ".h5", ".parquet", ".mat"])
@pytest.mark.parametrize("blob", [b"", b"\x00" * 64, b"PAR1garbagePAR1", b"PK\x03\x04broken zip"])
def test_corrupt_or_empty_binary_containers_are_named_errors(tmp_path, ext, blob):
    if ext == ".h5":
        pytest.importorskip("h5py")
    if ext == ".parquet":
        pytest.importorskip("pyarrow")
    p = tmp_path / f"bad{ext}"
    p.write_bytes(blob)
    with pytest.raises(RecordingError, match="bad"):
        read_recording(p)


def test_directory_and_huge_csv_field_are_named_errors(tmp_path):
    (tmp_path / "d.csv").mkdir()
    with pytest.raises(RecordingError, match="directory"):
        read_recording(tmp_path / "d.csv")
    p = tmp_path / "big.csv"
    p.write_text("t,u0,y0\n" + "0,1," + '"' + "9" * 200_000 + '"' + "\n")
    with pytest.raises(RecordingError, match="big.csv"):
        read_recording(p)


# ------------------------------------------------------------------ files destroyed
def test_no_command_writes_onto_its_input(tmp_path, capsys):
    rec = _recording(tmp_path / "rec.csv")
    before = _digest(rec)
    for argv in (["diagnose", str(rec), "--json", str(rec), "--overwrite"],
                 ["identify", "--loop", str(rec), "--json", str(rec), "--overwrite"],
                 ["stability", "--gains", str(rec), "--json", str(rec), "--overwrite"]):
        assert main(argv) == 2, argv
        assert "input" in _one_error_line(capsys.readouterr().err, argv[0])
        assert _digest(rec) == before
    t = tmp_path / "T.json"
    t.write_bytes(THESIS_FILE.read_bytes())
    assert main(["export", str(t), "--out", str(t), "--overwrite"]) == 2
    assert _digest(t) == _digest(THESIS_FILE)
    capsys.readouterr()


def test_existing_outputs_need_overwrite_and_two_outputs_differ(tmp_path, capsys):
    x = tmp_path / "x.json"
    assert main(["simulate", "--duration", "0.15", "--out", str(x), "--json", str(x)]) == 2
    assert "also the file" in _one_error_line(capsys.readouterr().err, "simulate")
    existing = tmp_path / "old.toml"
    existing.write_text("# keep me\n")
    for argv in (["diagnose", "nothere.csv", "--params-out", str(existing)],
                 ["export", "thesis", "--out", str(existing)],
                 ["stability", "--json", str(existing)]):
        assert main(argv) == 2, argv
        assert "exists" in _one_error_line(capsys.readouterr().err, argv[0])
        assert existing.read_text() == "# keep me\n"


def test_export_into_a_missing_folder_and_xlsx_out(tmp_path, capsys):
    out = tmp_path / "a" / "b" / "t.csv"
    assert main(["export", "thesis", "--format", "csv", "--out", str(out)]) == 0
    assert out.read_text().startswith("# piezo-lab-gaintable/1")
    assert f"3 rows written as csv to {out}" in capsys.readouterr().err     # a status line: stderr
    assert main(["simulate", "--duration", "0.15", "--out", str(tmp_path / "x.xlsx")]) == 2
    assert "xlsx" in _one_error_line(capsys.readouterr().err, "simulate")


# ------------------------------------------------------------------ the twin and the env
def test_simulate_with_unstable_gains_says_so_and_fails(tmp_path, capsys):
    g = tmp_path / "g.json"
    g.write_text(json.dumps({"kp": 8.0}))
    assert main(["simulate", "--duration", "0.15", "--gains", str(g)]) == 1
    out = capsys.readouterr().out
    assert "UNSTABLE" in out or "DIVERGED" in out or "SATURATED" in out


@pytest.fixture(scope="module")
def env():
    from piezo_env.envs.piezo_stage import PiezoStageEnv

    e = PiezoStageEnv()
    yield e
    e.close()


@pytest.mark.parametrize("opts, word", [
    ({"duration_s": -1}, "duration_s"), ({"duration_s": 1e9}, "duration_s"),
    ({"amplitude_um": 100}, "amplitude_um"), ({"amplitude_um": 100, "frequency_hz": 30}, "amplitude_um"),
    ({"frequency_hz": float("nan")}, "frequency_hz"), ({"noise_seed": -1}, "noise_seed"),
    ({"duration_s": "1"}, "duration_s"), ({"warmup_s": 5.0}, "warmup_s"),
])
def test_env_reset_options_are_checked_on_their_own(env, opts, word):
    from piezo_env.envs.core import EnvOptionError

    with pytest.raises(EnvOptionError, match=word):
        env.reset(seed=0, options=opts)


def test_env_duration_without_frequency_is_honoured(env):
    env.reset(seed=0, options={"duration_s": 0.2})
    assert int(env._st.batch.length[0]) == 1000          # 0.2 s at 5 kHz (the default would be 0.5 s)
    _, info = env.reset(seed=0, options={"amplitude_um": 2.5})
    assert info["amplitude_um"] == 2.5                  # the default draws A in (0.6, 1.8) µm


def test_rl_export_checks_the_env_id_before_importing(tmp_path):
    pytest.importorskip("torch")
    from tuners.rl import RLError, load_policy

    sys.modules.pop("this", None)
    with pytest.raises(RLError, match="not an env of this lab"):
        load_policy(tmp_path / "w.pt", {"tuner": "rl-sac", "env": "this:Foo-v0"})
    assert "this" not in sys.modules


# ------------------------------------------------------------------ processes and concurrency
def test_two_copies_of_one_tune_on_one_sqlite_file_are_detected(tmp_path):
    pytest.importorskip("optuna")
    from tuners.bo import TuneConfig, TuneError, claim_run

    cfg = TuneConfig(storage=f"sqlite:///{tmp_path / 'tune.db'}")
    first = claim_run(cfg)
    try:
        with pytest.raises(TuneError, match="another tune"):
            claim_run(cfg)
        other = claim_run(TuneConfig(storage=cfg.storage, study_prefix="other"))   # another prefix is fine
        other.close()
    finally:
        first.close()
    claim_run(cfg).close()                     # released with the first


def test_worker_argv_holds_no_storage_password(monkeypatch):
    from tuners import bo

    seen = []

    class FakeProc:
        returncode = 0
        stdout = None

        def __init__(self, args, env=None, **kw):
            seen.append((args, env))

        def poll(self):
            return 0

        def wait(self, timeout=None):
            return 0

    monkeypatch.setattr(bo.subprocess, "Popen", FakeProc)
    monkeypatch.setattr(bo, "make_storage", lambda *a, **k: None)
    monkeypatch.setattr(bo, "_count_all", lambda *a, **k: 0)
    cfg = bo.TuneConfig(storage="postgresql://lab:s3cret-pw@db.example:5432/tune")
    bo.spawn_workers(cfg, 2, progress_bar=False, poll_s=0.0)
    assert len(seen) == 2
    for args, env in seen:
        assert not any("s3cret-pw" in str(x) for x in args), args
        assert "s3cret-pw" in env[bo.CONFIG_ENV] and env[bo.PARENT_ENV] == str(os.getpid())


def test_two_machines_on_one_server_storage_get_different_sampler_seeds():
    from tuners.bo import derived_seed

    assert derived_seed(0, 30.0, 0) == derived_seed(0, 30.0, 0, "")
    assert derived_seed(0, 30.0, 0, "hostA/11") != derived_seed(0, 30.0, 0, "hostB/11")


GRANDCHILD = """
import os, subprocess, sys, time
if sys.argv[1] == "middle":
    child = subprocess.Popen([sys.executable, __file__, "worker", str(os.getpid())])
    print(child.pid, flush=True)
    time.sleep(600)
else:
    from tuners.bo import die_with_parent
    die_with_parent(int(sys.argv[2]))
    time.sleep(600)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] not in "ZX"
    except OSError:
        return False


def test_a_worker_dies_with_its_parent(tmp_path):
    import signal
    import subprocess
    import time

    script = tmp_path / "gc.py"
    script.write_text(GRANDCHILD)
    root = str(Path(__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": root}
    middle = subprocess.Popen([sys.executable, str(script), "middle"], stdout=subprocess.PIPE, text=True, env=env)
    worker = int(middle.stdout.readline())
    assert _alive(worker)
    os.kill(middle.pid, signal.SIGKILL)
    middle.wait()
    deadline = time.monotonic() + 30.0          # the worker's death is certain; this only bounds the wait
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    alive = _alive(worker)
    if alive:
        os.kill(worker, signal.SIGKILL)
    assert not alive


def test_emulator_leaves_no_temp_folder_and_times_out_at_the_watchdog():
    import signal

    from piezo_env.hardware.backend import BackendTimeoutError
    from piezo_env.hardware.emulator import EmulatorBackend

    b = EmulatorBackend(seed=0, mode="hold")
    assert b.timeout_s == pytest.approx(250 / 5000.0)         # the 50 ms watchdog, not 1 s
    try:
        b.reset()
        assert b._dir is None                                 # removed as soon as the server connected
        b.exchange(0.0, 0.0)
        os.kill(b.proc.pid, signal.SIGSTOP)
        with pytest.raises(BackendTimeoutError):
            for _ in range(100):                             # samples already queued are read first
                b.exchange(0.0, 0.0)
    finally:
        proc = b.proc
        b.close()
    assert proc.poll() is not None                            # the stopped server was killed


class _NotATensor:
    pass


def test_rl_export_of_a_pickle_is_a_named_error(tmp_path):
    pytest.importorskip("stable_baselines3")
    import pickle

    from tuners.rl import RLError, load_policy

    w = tmp_path / "evil.pt"
    w.write_bytes(pickle.dumps({"policy": _NotATensor()}))
    prov = GainTable.load("tuners/data/rl_ppo_table.json").provenance
    with pytest.raises(RLError, match="state_dict"):
        load_policy(w, prov)


def test_i_know_names_the_widened_limits_in_the_recording(tmp_path, capsys):
    p = tmp_path / "wide.json"
    p.write_text(json.dumps({"mechanics": {"travel_um": 20.0}}))
    rec = tmp_path / "run.csv"
    assert main(["run", "--params", str(p), "--duration", "0.2", "--record", str(rec), "--i-know"]) in (0, 1)
    assert "travel_um = 20 µm > 16 µm" in capsys.readouterr().err
    meta = read_recording(rec).meta
    assert "mechanics.travel_um = 20 µm > 16 µm" in meta["limits_beyond_ratings"]
