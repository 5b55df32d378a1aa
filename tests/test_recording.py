"""Recording format v1: containers, mappings, real lab files, named errors, crash-safe writing."""

import os
import signal
import subprocess
import sys
import textwrap
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

from piezo_env.recording import (FORMAT, Recording, RecordingError, RecordingWarning, RecordingWriter,
                                 parse_mapping, read_recording, write_recording, write_recording_csv)

from shared_data import REAL, require_real  # noqa: E402  (tests/shared_data.py)
SMART = REAL / "smarthysteresis" / "hysteresis_v_150_1hz.csv"
YAN = REAL / "yan9a" / "Model_Vi_Do.dat"
FS = 5000.0


def _two_axis(n=1200, seed=0):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    data = {"t": k / FS, "u0": 3 * np.sin(k / 50) + rng.normal(0, 1e-3, n), "y0": 12 * np.sin(k / 50),
            "u1": 2.5 * np.cos(k / 40), "y1": 11 * np.cos(k / 40), "ve0": rng.normal(0, 0.5, n),
            "ve1": rng.normal(0, 0.5, n), "r": 10 * np.sin(k / 50), "temp_C": 21 + rng.normal(0, 0.1, n)}
    meta = {"format": FORMAT, "sample_rate_hz": "5000", "source": "rig 2, stage B", "amplifier_gain": "10",
            "c_e_uF": "84", "axes": "2", "notes": "warm-up run: a, b", "operator": "Ana", "lab_run_id": "2024-17"}
    return Recording(data, meta)


# ---------------------------------------------------------------------------- round trips

def _needs(ext):
    """h5py and pyarrow come with the io extra (pip install -e '.[io]')."""
    if ext in (".h5", ".hdf5"):
        pytest.importorskip("h5py")
    if ext == ".parquet":
        pytest.importorskip("pyarrow")


@pytest.mark.parametrize("ext", [".csv", ".npz", ".h5", ".hdf5", ".parquet", ".mat"])
def test_round_trip_every_container(tmp_path, ext):
    _needs(ext)
    rec = _two_axis()
    p = write_recording(rec, tmp_path / f"run{ext}", float_format="%.17g")
    assert p == tmp_path / f"run{ext}" and not (tmp_path / f"run{ext}.part").exists()
    back = read_recording(p)
    assert back.meta == rec.meta  # unknown keys (operator, lab_run_id) included
    assert list(back.data) == list(rec.data)
    for k, v in rec.data.items():
        np.testing.assert_array_equal(back[k], v, err_msg=k)
    assert back.n == 1200 and back.axes == 2 and back.sample_rate_hz == 5000.0


def test_csv_default_precision_and_chunking(tmp_path):
    rec = _two_axis(n=1234)
    p = write_recording(rec, tmp_path / "run.csv", chunk_rows=100)
    lines = p.read_text().splitlines()
    assert lines[0] == f"# format: {FORMAT}" and "# operator: Ana" in lines
    back = read_recording(p)
    for k, v in rec.data.items():
        np.testing.assert_allclose(back[k], v, rtol=1e-8, atol=1e-12, err_msg=k)  # 9 significant digits
    np.testing.assert_array_equal(back["t"], rec["t"])  # t has 15


def test_one_axis_recording_and_generated_sample_rate(tmp_path):
    k = np.arange(500)
    rec = Recording({"t": k / 1000.0, "u0": np.sin(k / 9), "y0": 5 * np.sin(k / 9)}, {"source": "x"})
    back = read_recording(write_recording(rec, tmp_path / "one.csv"))
    assert back.axes == 1 and back.sample_rate_hz == 1000.0 and back.meta["sample_rate_hz"] == "1000"


def test_simulator_result_is_written_and_read_back(tmp_path):
    from piezo_env import Simulator, references
    from piezo_env.control.gains import Gains

    res = Simulator().run(references.sine(30.0, 0.15), Gains(), seed=1, record=True)
    p = write_recording_csv(res, tmp_path / "sim.csv", notes="smoke")
    rec = read_recording(p)
    assert rec.axes == 2 and rec.n == len(res.t) and rec.meta["seed"] == "1" and rec.meta["notes"] == "smoke"
    np.testing.assert_allclose(rec["y1"], res.signals["y1_meas"], rtol=1e-8, atol=1e-9)
    q = write_recording(res, tmp_path / "sim.npz")
    np.testing.assert_array_equal(read_recording(q)["u0"], res.signals["u0"])


# ---------------------------------------------------------------------------- mappings

def test_mapping_with_scale_factors_on_a_headerless_file(tmp_path):
    k = np.arange(40)
    t_ms, disp_nm, volts = k * 0.5, 1000 * np.sin(k / 5), 60 + 50 * np.sin(k / 5)  # ms, nm, actuator V
    p = tmp_path / "lab.txt"
    p.write_text("".join(f"{a:.6f}   {b:.6f}\t{c:.6f}\n" for a, b, c in zip(t_ms, disp_nm, volts)))
    rec = read_recording(p, "t=col0*1e-3,u0=col2*0.1,y0=col1/1000", header=False)
    assert rec.columns == ("t", "u0", "y0") and rec.n == 40
    np.testing.assert_allclose(rec["t"], k * 5e-4)
    np.testing.assert_allclose(rec["u0"], volts / 10, rtol=1e-6)
    np.testing.assert_allclose(rec["y0"], disp_nm / 1000, rtol=1e-6, atol=1e-9)
    assert rec.sample_rate_hz == pytest.approx(2000.0)
    # the same through a dict, a comma-separated copy, and by header name
    q = tmp_path / "lab.csv"
    q.write_text("# rig: old\ntime_ms,disp_nm,volt\n" + p.read_text().replace("   ", ",").replace("\t", ","))
    rec2 = read_recording(q, {"t": ("time_ms", 1e-3), "u0": "volt*0.1", "y0": "col1 / 1000"})
    np.testing.assert_allclose(rec2["y0"], rec["y0"])
    assert rec2.meta == {"rig": "old"}


def test_parse_mapping():
    assert parse_mapping("t=time, u0=voltage*0.1 ,y0=disp*-2/4") == {
        "t": ("time", 1.0), "u0": ("voltage", 0.1), "y0": ("disp", -0.5)}
    assert parse_mapping({"u0": 3}) == {"u0": ("col3", 1.0)}
    for bad in ("t=time,t=x", "u0", "y0=*3", "u0=v/0"):
        with pytest.raises(RecordingError):
            parse_mapping(bad)


def test_mapping_names_a_missing_source_column(tmp_path):
    p = tmp_path / "lab.csv"
    p.write_text("time,volt,disp\n0,1,2\n0.001,1,2\n")
    with pytest.raises(RecordingError, match=r"y0=position.*'position'.*'time', 'volt', 'disp'"):
        read_recording(p, "t=time,u0=volt,y0=position")


# ---------------------------------------------------------------------------- real lab files

def test_real_smarthysteresis_file():
    require_real(SMART)
    # columns: empty index, time [s], displacement [µm], voltage [V, actuator side: ×0.1 to the DAQ side]
    mapping = "t=col1,u0=col3*0.1,y0=col2"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RecordingWarning)
        rec = read_recording(SMART, mapping, header=False, t_rtol=1e-3)
    assert rec.n == 50_001 and rec.sample_rate_hz == pytest.approx(5000.0, rel=1e-9)
    assert rec["t"][0] == 0 and rec["t"][-1] == pytest.approx(10.0)
    assert np.abs(rec["y0"]).max() == pytest.approx(19.73, abs=0.01)
    assert rec["u0"].max() == pytest.approx(15.0)
    # its time stamps jitter by ±20 ns (1e-4 of a step): the format's 1e-6 rejects them, naming the row
    with pytest.raises(RecordingError, match=r"line 2: step 0.000200010001 s.*expected 0.0002 s"):
        read_recording(SMART, mapping, header=False)
    # and without a mapping nothing silently passes
    with pytest.raises(RecordingError, match="looks like data"):
        read_recording(SMART)


def test_real_yan9a_file_with_generated_time():
    require_real(YAN)
    rec = read_recording(YAN, "u0=col0,y0=col4", header=False, sample_rate_hz=200)
    assert rec.n == 8027 and rec.columns == ("t", "u0", "y0") and rec.sample_rate_hz == 200
    np.testing.assert_allclose(rec["t"], np.arange(8027) / 200)
    assert 0 <= rec["u0"].min() and rec["u0"].max() <= 3.61
    assert -124 < rec["y0"].min() < rec["y0"].max() < -73
    assert "t_generated" in rec.meta
    with pytest.raises(RecordingError, match="missing required column 't'.*sample_rate_hz"):
        read_recording(YAN, "u0=col0,y0=col4", header=False)


# ---------------------------------------------------------------------------- malformed files

GOOD = ["# format: piezo-lab-recording/1", "# sample_rate_hz: 1000", "t,u0,y0",
        "0,0.1,1.0", "0.001,0.2,1.1", "0.002,0.3,1.2", "0.003,0.4,1.3", "0.004,0.5,1.4"]


def _bad(tmp_path, replace: dict[int, str], drop=()) -> Path:
    lines = [replace.get(i + 1, ln) for i, ln in enumerate(GOOD) if i + 1 not in drop]
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.mark.parametrize("replace, pattern", [
    ({3: "t,u0,disp"}, r"missing required column 'y0'.*available columns: 't', 'u0', 'disp'"),
    ({6: "0.002,0.3,nan"}, r"column 'y0', line 6: NaN"),
    ({5: "0.001,,1.1"}, r"column 'u0', line 5: empty cell"),
    ({7: "0.003,0.4,1.3e"}, r"column 'y0', line 7: non-numeric cell '1.3e'"),
    ({7: "0.003,0.4,n/a"}, r"column 'y0', line 7: missing value 'n/a'"),
    ({6: "0.0025,0.3,1.2"}, r"'t' is not uniformly sampled at line 6: step 0.0015 s from line 5, expected 0.001 s"),
    ({6: "0.0005,0.3,1.2"}, r"'t' does not increase at line 6: t = 0.0005 s follows t = 0.001 s \(line 5\)"),
    ({7: "0.003,0.4"}, r"line 7 has 2 fields, the header \(line 3\) has 3"),
    ({1: "# format: piezo-lab-recording/2"}, r"format 'piezo-lab-recording/2' is not supported"),
    ({2: "# sample_rate_hz: 2000"}, r"line 5: step 0.001 s .*expected 0.0005 s"),
    ({3: "t,u0,y0,u1"} | {i: GOOD[i - 1] + ",0" for i in range(4, 9)}, r"'u1' is present but 'y1'.*missing"),
    ({2: "# axes: 2"}, r"axes: 2 but the columns make a 1-axis recording"),
])
def test_malformed_file_is_a_named_error(tmp_path, replace, pattern):
    with pytest.raises(RecordingError, match=pattern):
        read_recording(_bad(tmp_path, replace))


def test_good_reference_file_reads(tmp_path):
    rec = read_recording(_bad(tmp_path, {}))
    assert rec.n == 5 and rec.sample_rate_hz == 1000


def test_default_rate_applies_to_format_files(tmp_path):
    # a format file without sample_rate_hz means 5000 Hz; these steps are 1 ms
    with pytest.raises(RecordingError, match=r"expected 0.0002 s .*stated: 5000 Hz"):
        read_recording(_bad(tmp_path, {}, drop=(2,)))


def test_malformed_binary_containers_name_row_and_column(tmp_path):
    k = np.arange(10)
    y = np.sin(k)
    y[6] = np.nan
    p = tmp_path / "nan.npz"
    np.savez(p, t=k / FS, u0=k * 0.1, y0=y)
    with pytest.raises(RecordingError, match=r"column 'y0', row 7: NaN"):
        read_recording(p)
    h5py = pytest.importorskip("h5py")
    q = tmp_path / "gap.h5"
    with h5py.File(q, "w") as f:
        f["t"] = np.r_[0:4, 5:11] / FS
        f["u0"] = k * 0.1
        f["y0"] = k * 1.0
        f.attrs["sample_rate_hz"] = 5000
    with pytest.raises(RecordingError, match=r"'t' is not uniformly sampled at row 5"):
        read_recording(q)
    with pytest.raises(RecordingError, match=r"missing required column 'y0'.*'t', 'u0', 'x'"):
        rp = tmp_path / "x.npz"
        np.savez(rp, t=k / FS, u0=k * 0.1, x=k)
        read_recording(rp)


def test_implausible_magnitudes_warn(tmp_path):
    k = np.arange(100)
    base = {"t": k / FS, "u0": np.sin(k / 7), "y0": 10 * np.sin(k / 7)}
    cases = [({"y0": 1e-5 * np.sin(k / 7)}, "looks like metres"), ({"y0": 2e4 * np.sin(k / 7)}, "looks like nm"),
             ({"u0": 150 * np.sin(k / 7)}, r"far outside the DAQ's ±10 V")]
    for i, (change, msg) in enumerate(cases):
        p = write_recording(Recording({**base, **change}, {}), tmp_path / f"w{i}.npz")
        with pytest.warns(RecordingWarning, match=msg):
            read_recording(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RecordingWarning)
        read_recording(write_recording(Recording(base, {}), tmp_path / "fine.npz"))


# ---------------------------------------------------------------------------- crash safety

CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    from piezo_env.recording import RecordingWriter
    fs = 5000.0
    with RecordingWriter(sys.argv[1], ["t", "u0", "y0"], {"source": "kill test"}, sample_rate_hz=fs,
                         chunk_rows=200) as w:
        i = 0
        while True:
            k = np.arange(i, i + 50)
            w.append({"t": k / fs, "u0": k * 1e-3, "y0": np.sin(k)})
            i += 50
            if i % 200 == 0:
                print(w.rows_written, flush=True)   # these rows are fsync'd
            if i >= 400_000:
                time.sleep(60)                      # never finishes: the parent kills it
""")


def test_sigkill_leaves_a_readable_part_file(tmp_path):
    path = tmp_path / "killed.csv"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    flushed = 0
    deadline = time.monotonic() + 300  # left as soon as 2000 rows are flushed; long for a loaded machine
    try:
        while flushed < 2000 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            flushed = int(line)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert flushed >= 2000, proc.stderr.read()
    assert proc.returncode == -signal.SIGKILL
    assert not path.exists()
    part = path.with_name(path.name + ".part")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)  # an unterminated last line is dropped
        rec = read_recording(part)
    assert rec.n >= flushed and rec.meta["source"] == "kill test"
    k = np.arange(rec.n)
    np.testing.assert_allclose(rec["t"], k / FS, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(rec["u0"], k * 1e-3, rtol=1e-8)
    np.testing.assert_allclose(rec["y0"], np.sin(k), rtol=1e-8, atol=1e-9)
    with pytest.raises(FileNotFoundError, match=r"killed.csv.part exists"):
        read_recording(path)
    with pytest.raises(FileExistsError, match=r"killed.csv.part exists"):
        RecordingWriter(path, ["t", "u0", "y0"])


def test_part_file_with_a_cut_last_line(tmp_path):
    p = tmp_path / "cut.csv.part"
    p.write_text("\n".join(GOOD) + "\n0.005,0.6,1.")
    with pytest.warns(RecordingWarning, match="unterminated last line 9"):
        rec = read_recording(p)
    assert rec.n == 5
    q = tmp_path / "cut.csv"  # a finished file is not repaired: the short row is data
    q.write_text("\n".join(GOOD) + "\n0.005,0.6")
    with pytest.raises(RecordingError, match="line 9 has 2 fields"):
        read_recording(q)


def test_writer_chunks_are_on_disk_before_close(tmp_path):
    path = tmp_path / "live.csv"
    w = RecordingWriter(path, ["t", "u0", "y0"], sample_rate_hz=FS, chunk_rows=100)
    k = np.arange(250)
    w.append({"t": k / FS, "u0": k * 0.01, "y0": k * 0.1})
    assert w.rows_written == 200 and w.rows_appended == 250
    assert read_recording(w.part).n == 200
    w.flush()
    assert read_recording(w.part).n == 250
    assert w.close() == path and not w.part.exists() and read_recording(path).n == 250


def test_writer_leaves_the_part_file_on_an_exception(tmp_path):
    path = tmp_path / "err.csv"
    with pytest.raises(RuntimeError):
        with RecordingWriter(path, None, {"rig": "B"}, chunk_rows=1000) as w:
            w.append({"t": np.arange(10) / FS, "u0": np.zeros(10), "y0": np.ones(10)})
            raise RuntimeError("sensor lost")
    assert not path.exists()
    rec = read_recording(w.part)
    assert rec.n == 10 and rec.meta["rig"] == "B"
    with pytest.raises(ValueError, match="missing column.*y0"):
        with RecordingWriter(tmp_path / "e2.csv", ["t", "u0", "y0"]) as w2:
            w2.append({"t": [0.0], "u0": [0.0]})


def test_no_overwrite(tmp_path):
    rec = _two_axis(n=50)
    for ext in (".csv", ".npz", ".h5", ".parquet", ".mat"):
        _needs(ext)
        p = tmp_path / f"keep{ext}"
        p.write_bytes(b"precious")
        with pytest.raises(FileExistsError, match=f"keep{ext} exists"):
            write_recording(rec, p)
        assert p.read_bytes() == b"precious" and not (tmp_path / f"keep{ext}.part").exists()
        write_recording(rec, p, overwrite=True)
        assert read_recording(p).n == 50
    with pytest.raises(FileExistsError, match="keep.csv exists"):
        RecordingWriter(tmp_path / "keep.csv", ["t", "u0", "y0"])
    with pytest.raises(ValueError, match="extension"):
        write_recording(rec, tmp_path / "x.xlsx")


def test_mat_matrix_and_v73_files_from_other_labs(tmp_path):
    import scipy.io

    k = np.arange(100)
    m = np.column_stack([k / 1000, 50 * np.sin(k / 9), 5 * np.sin(k / 9)])  # s, actuator V, µm
    p = tmp_path / "lab.mat"
    scipy.io.savemat(p, {"data": m, "fs": 1000.0, "who": "Bob"})
    rec = read_recording(p, "t=data[0],u0=data[1]*0.1,y0=data[2]")
    assert rec.n == 100 and rec.meta == {"fs": "1000.0", "who": "Bob"}
    np.testing.assert_allclose(rec["u0"], m[:, 1] / 10)
    h5py = pytest.importorskip("h5py")
    q = tmp_path / "v73.mat"  # MATLAB -v7.3: HDF5 behind a 512-byte MATLAB header, arrays transposed
    with h5py.File(q, "w", userblock_size=512) as f:
        for name, col in zip(("t", "u0", "y0"), m.T):
            f[name] = col[None, :]
        f.create_dataset("rig", data=np.array([ord(c) for c in "B2"], dtype="uint16")[:, None]).attrs["MATLAB_class"] = "char"
    with open(q, "r+b") as f:
        f.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 .".ljust(116) + b"\0" * 8 + b"\0\x02IM")
    rec = read_recording(q, "t=t,u0=u0*0.1,y0=y0")
    assert rec.n == 100 and rec.meta == {"rig": "B2"}


# ---------------------------------------------------------------------------- the fast CSV parse

def _exact(monkeypatch, path, **kw):
    """read_recording through the exact (cell by cell) text path only."""
    import piezo_env.recording as R

    with monkeypatch.context() as m:
        m.setattr(R, "_load_text_fast", lambda *a, **k: None)
        return read_recording(path, **kw)


def _fast_calls(monkeypatch):
    """Count the text reads that the fast (pandas) path answered."""
    import piezo_env.recording as R

    calls, real = [], R._load_text_fast

    def spy(*a, **k):
        out = real(*a, **k)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(R, "_load_text_fast", spy)
    return calls


@pytest.mark.parametrize("name, text, kw, fast", [
    ("format.csv", None, {}, True),
    ("crlf_bom.csv", "\ufeff# sample_rate_hz: 1000\r\nt,u0,y0\r\n0,1,2\r\n0.001,-0,3e-3\r\n0.002,5e0,.5\r\n", {}, True),
    ("semicolon.csv", "t;u0;y0\n0;1.5;2\n0.001;\"2.5\";3\n", {"sample_rate_hz": 1000}, True),
    ("spaces.dat", "  0   0.1 1\n0.001\t0.2  2 \n", {"header": False, "mapping": "t=col0,u0=col1,y0=col2"}, True),
    ("text_column.csv", "t,u0,y0,label\n0,1,2,a\n0.001,1,2,b\n", {"sample_rate_hz": 1000}, False),
    ("blank_line.csv", "t,u0,y0\n0,1,2\n\n0.001,1,2\n", {"sample_rate_hz": 1000}, False),
    ("nan_extra.csv", "t,u0,y0,x\n0,1,2,nan\n0.001,1,2,1\n", {"sample_rate_hz": 1000}, False),
    ("no_newline.csv", "t,u0,y0\n0,1,2\n0.001,1,2", {"sample_rate_hz": 1000}, True),
])
def test_fast_and_exact_text_paths_read_the_same(tmp_path, monkeypatch, name, text, kw, fast):
    p = tmp_path / name
    if text is None:
        write_recording(_two_axis(), p, float_format="%.17g")
    else:
        p.write_bytes(text.encode("utf-8"))
    want = _exact(monkeypatch, p, **kw)
    calls = _fast_calls(monkeypatch)
    got = read_recording(p, **kw)
    assert calls == [fast]
    assert got.meta == want.meta and list(got.data) == list(want.data)
    for k in want.data:
        assert np.array_equal(got[k], want[k], equal_nan=True) and got[k].dtype == np.float64, k
    if text is None:  # %.17g: the fast path's numbers are float()'s, bit for bit
        assert all(np.array_equal(got[k], _two_axis()[k]) for k in _two_axis().data)


@pytest.mark.parametrize("replace, pattern", [
    ({5: ""}, r"'t' is not uniformly sampled at line 6: step 0.002 s from line 4"),   # a blank line counts
    ({8: "0.004,0.5,1.4,9"}, r"line 8 has 4 fields, the header \(line 3\) has 3"),
    ({8: "0.004,0.5,inf"}, r"column 'y0', line 8: infinite value"),
    ({4: "0,True,1.0"}, r"column 'u0', line 4: non-numeric cell 'True'"),
])
def test_fast_path_errors_name_the_same_line(tmp_path, monkeypatch, replace, pattern):
    p = _bad(tmp_path, replace)
    with pytest.raises(RecordingError, match=pattern):
        _exact(monkeypatch, p)
    with pytest.raises(RecordingError, match=pattern):
        read_recording(p)
