"""Fuzz suite: seeded generators of hostile inputs (recordings, parameter files, gain tables, gains
files, env options, output paths of the CLI). Every case ends in one of two outcomes:

* **clear error**: the lab's named error (a :class:`~piezo_env.errors.PiezoLabError`), or exit code 2
  with one ``piezo-lab <cmd>: error: ...`` line;
* **handled**: the input is accepted, and the result is checked against the input (the values are the
  ones given, the invariants of the format hold, a table's margins are the recomputed ones, no file
  that should survive was changed).

Anything else (a traceback, an accepted input whose result contradicts it, a destroyed file) is a
**failure**, and each test asserts there is none. ``pytest -s tests/test_fuzz.py`` prints the outcome
table. Every draw comes from ``np.random.default_rng(seed)`` with a fixed seed per generator.
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from piezo_env.errors import PiezoLabError

#: a pool of hostile values for any field
POOL = [None, True, False, 0, -1, 1, 2, 1.5, -0.5, 0.999, 1e300, -1e300, 10**400, 2**63, 5000, "5000", "",
        "no", "x" * 300, [], [1], ["x"], {}, {"a": 1}, float("nan"), float("inf"), -float("inf"), 1e-300, 8.0,
        "a\nb", "\u2028", 12, 0.5]


class Tally:
    """Counts the outcomes of one generator and keeps the failures' descriptions."""

    def __init__(self, name):
        self.name, self.c, self.failures = name, Counter(), []

    def run(self, case, fn, check=None, clear=(PiezoLabError,)):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out = fn()
        except clear as e:
            if not str(e).strip():
                self.fail(case, f"{type(e).__name__} without a message")
            else:
                self.c["clear error"] += 1
            return
        except SystemExit as e:                   # argparse's refusal: exit code 2 and one usage line
            if e.code == 2:
                self.c["clear error"] += 1
            else:
                self.fail(case, f"SystemExit({e.code})")
            return
        except Exception as e:  # noqa: BLE001  this is what the suite looks for
            self.fail(case, f"{type(e).__name__}: {e}"[:300])
            return
        try:
            if check is not None:
                check(out)
        except AssertionError as e:
            self.fail(case, f"silent wrong result: {e}"[:300])
            return
        self.c["handled"] += 1

    def fail(self, case, why):
        self.c["failure"] += 1
        self.failures.append(f"{case!r}: {why}")

    def report(self):
        n = sum(self.c.values())
        print(f"\nfuzz {self.name}: {n} cases: clear error {self.c['clear error']}, handled {self.c['handled']}, "
              f"failure {self.c['failure']}")
        assert not self.failures, "\n".join(self.failures[:20])
        return n


def _pick(rng, seq):
    return seq[int(rng.integers(len(seq)))]


# ------------------------------------------------------------------ recordings
def _good_csv(n=200) -> str:
    k = np.arange(n)
    rows = [f"{i / 5000:.6f},{3 + np.sin(i / 9):.6f},{5 + 2 * np.sin(i / 9):.6f}" for i in k]
    return "# format: piezo-lab-recording/1\n# sample_rate_hz: 5000\n# axes: 1\nt,u0,y0\n" + "\n".join(rows) + "\n"


def _mutate_text(rng, text: str) -> bytes:
    lines = text.split("\n")
    op = int(rng.integers(9))
    if op == 0:                                    # random bytes flipped
        b = bytearray(text.encode())
        for _ in range(int(rng.integers(1, 6))):
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        return bytes(b)
    if op == 1:                                    # truncated
        return text.encode()[: int(rng.integers(len(text)))]
    if op == 2:                                    # a huge field
        j = int(rng.integers(4, len(lines) - 1))
        lines[j] = lines[j] + "," + '"' + "7" * 150_000 + '"'
        return "\n".join(lines).encode()
    if op == 3:                                    # one number replaced
        j = int(rng.integers(4, len(lines) - 1))
        f = lines[j].split(",")
        f[int(rng.integers(len(f)))] = str(_pick(rng, ["nan", "inf", "1e300", "abc", "", "-", "1e999", "0x10"]))
        lines[j] = ",".join(f)
        return "\n".join(lines).encode()
    if op == 4:                                    # header changed
        lines[3] = _pick(rng, ["t,u0,u0", "t,u0", "t,u0,y0,y1", "u0,y0,t", "", "t;u0;y0", "1,2,3"])
        return "\n".join(lines).encode()
    if op == 5:                                    # metadata changed
        lines[int(rng.integers(3))] = _pick(rng, ["# sample_rate_hz: -5", "# sample_rate_hz: nan", "# format: x",
                                                  "# axes: 7", "# sample_rate_hz: 1e308", "#:", "# axes: 2"])
        return "\n".join(lines).encode()
    if op == 6:                                    # non-UTF-8
        return b"\xff\xfe" + text.encode("utf-16-le")[:4000]
    if op == 7:                                    # rows cut short / extra fields
        j = int(rng.integers(4, len(lines) - 1))
        lines[j] = _pick(rng, ["0.1", "0.1,2,3,4", ",,", "\"", "1,\"2,3"])
        return "\n".join(lines).encode()
    return b""                                     # empty


def _check_recording(rec):
    assert rec.n >= 1, "no rows"
    lens = {len(v) for v in rec.data.values()}
    assert lens == {rec.n}, f"columns of lengths {lens}"
    for k in ("t", "u0", "y0"):
        assert k in rec.data, f"no {k}"
        assert np.all(np.isfinite(rec.data[k])), f"{k} not finite"
    if rec.n > 1:
        dt = np.diff(rec.data["t"])
        assert np.all(dt > 0), "t does not increase"
        assert np.allclose(dt, dt[0], rtol=1e-5), "t not uniform"


def test_fuzz_recordings(tmp_path):
    from piezo_env.recording import Recording, RecordingError, read_recording, write_recording

    rng = np.random.default_rng(20260101)
    t = Tally("recordings")
    base = _good_csv()
    for i in range(120):
        p = tmp_path / f"r{i}.csv"
        p.write_bytes(_mutate_text(rng, base))
        t.run(("csv", i), lambda: read_recording(p), _check_recording, (RecordingError, FileNotFoundError))
    k = np.arange(300)
    good = Recording({"t": k / 5000.0, "u0": np.sin(k / 7.0), "y0": 2 * np.sin(k / 7.0)},
                     {"format": "piezo-lab-recording/1", "sample_rate_hz": "5000", "axes": "1"})
    exts = [".npz", ".mat"]
    for mod, ext in (("h5py", ".h5"), ("pyarrow", ".parquet")):
        try:
            __import__(mod)
            exts.append(ext)
        except ImportError:
            pass
    for i in range(80):
        ext = _pick(rng, exts)
        p = tmp_path / f"b{i}{ext}"
        src = write_recording(good, tmp_path / f"src{i}{ext}").read_bytes()
        op = int(rng.integers(4))
        if op == 0:
            blob = src[: int(rng.integers(len(src)))]
        elif op == 1:
            b = bytearray(src)
            for _ in range(int(rng.integers(1, 40))):
                b[int(rng.integers(len(b)))] = int(rng.integers(256))
            blob = bytes(b)
        elif op == 2:
            blob = rng.integers(0, 256, int(rng.integers(0, 2000))).astype(np.uint8).tobytes()
        else:
            blob = src
        p.write_bytes(blob)
        t.run((ext, i, op), lambda: read_recording(p), _check_recording, (RecordingError, FileNotFoundError))
    for name in ("dir.csv", "dir.npz"):
        (tmp_path / name).mkdir()
        t.run(name, lambda: read_recording(tmp_path / name), _check_recording, (RecordingError,))
    t.report()


# ------------------------------------------------------------------ parameter files
def _random_params(rng):
    from piezo_env.params import SPECS

    names = [s.name for s in SPECS] + ["timing.nope", "charge", "x.y.z"]
    d = {}
    for _ in range(int(rng.integers(1, 4))):
        d[_pick(rng, names)] = _pick(rng, POOL + [float(rng.normal()), int(rng.integers(-5, 300))])
    return d


def _toml_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return '"?"'


def test_fuzz_parameter_files(tmp_path):
    from piezo_env.params import _SPEC, ParameterError, TwinParams, _check

    rng = np.random.default_rng(20260102)
    t = Tally("parameter files")
    for i in range(200):
        d = _random_params(rng)
        kind = int(rng.integers(4))
        if kind == 0:
            p = tmp_path / f"p{i}.json"
            p.write_text(json.dumps(d))
        elif kind == 1:
            p = tmp_path / f"p{i}.toml"
            lines = []
            for k, v in d.items():
                if v is None or isinstance(v, dict):
                    continue
                sec, _, key = k.partition(".")
                lines += [f"[{sec}]", f"{key or 'x'} = {_toml_value(v)}"]
            p.write_text("\n".join(lines) + "\n")
        elif kind == 2:
            p = tmp_path / f"p{i}.json"
            p.write_bytes(_pick(rng, [b"null", b"[]", b"3", b"\"x\"", b"{", b"\xff\xfe{}", b"[" * 50_000,
                                      json.dumps({"timing": d}).encode()]))
        else:
            p = tmp_path / f"p{i}.json"
            p.write_text(json.dumps({k.split(".")[0]: {k.partition(".")[2] or "x": v} for k, v in d.items()}))
        text = p.read_bytes()

        def check(tp, text=text, p=p):
            data = json.loads(text) if p.suffix == ".json" else None
            for name, v in tp.as_dict().items():
                assert _check(_SPEC[name], v) == v, f"{name} = {v!r} fails its own rule"
                mx = _SPEC[name].maximum
                assert mx is None or v <= mx, f"{name} = {v} above its bound"
            assert tp["timing.sample_rate_hz"] == 5000.0
            if isinstance(data, dict):       # what the file sets is what the twin holds
                flat = {}
                for k, v in data.items():
                    if isinstance(v, dict):
                        flat.update({f"{k}.{kk}": vv for kk, vv in v.items()})
                    else:
                        flat[k] = v
                for k, v in flat.items():
                    spec = _SPEC[k]
                    if isinstance(v, (int, float)) and not isinstance(v, bool):
                        assert tp[k] == _check(spec, v), f"{k}: file {v!r}, twin {tp[k]!r}"

        t.run((p.name, d), lambda: TwinParams.load(p), check, (ParameterError,))
    t.report()


# ------------------------------------------------------------------ gain tables
def _set_path(d, rng, value):
    """Replace a random leaf (or node) of a nested dict/list by ``value``."""
    node = d
    for _ in range(6):
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        if not keys:
            return
        k = _pick(rng, keys)
        child = node[k]
        if not isinstance(child, (dict, list)) or not child or rng.random() < 0.3:
            node[k] = value
            return
        node = child


def test_fuzz_gain_tables(tmp_path):
    from piezo_env.stability import small_gain
    from tuners.gaintable import THESIS_FILE, GainTable, GainTableError

    base = json.loads(THESIS_FILE.read_text(encoding="utf-8"))
    rng = np.random.default_rng(20260103)
    t = Tally("gain tables")
    for i in range(100):
        d = json.loads(json.dumps(base))
        op = int(rng.integers(4))
        if op == 0:
            _set_path(d, rng, _pick(rng, POOL))
        elif op == 1:                              # a gain scaled (may make it unstable)
            k = _pick(rng, list(d["gains"]))
            d["gains"][k]["values"] = [v * float(_pick(rng, [0.5, 2.0, 8.0, 1e6, -1.0])) for v in d["gains"][k]["values"]]
            d["provenance"]["params_digest"] = _pick(rng, [None, "0123456789abcdef", "x"])
        elif op == 2:                              # provenance keys and values
            d["provenance"][_pick(rng, ["ok", "a\nb", "x*/y", "", "line\u2028sep", "k" * 300])] = _pick(rng, POOL[:20])
        else:                                      # margins claimed larger
            d["margins"]["values"] = [v * float(_pick(rng, [1.0, 1.5, 10.0])) for v in d["margins"]["values"]]

        def check(tab):
            for g, m in zip(tab.gains, tab.margins):
                assert all(abs(v) <= 1e4 for v in g.vector()[:8]), f"an absurd gain was accepted: {g}"
                fresh = small_gain(g, None, with_margins=False)["max_relative_uncertainty"]
                assert fresh > 0, "an unstable row was accepted"
                assert m <= fresh * (1 + 1e-6) + 1e-12, f"stated margin {m} above the certified {fresh}"
            csv = tab.to_csv()
            assert len(csv.splitlines()) == 1 + len(tab.provenance) + 1 + len(tab), "CSV rows injected"
            try:
                hdr = tab.to_c_header()
            except GainTableError:
                return                              # a value a C float cannot hold: refused, fine
            body = hdr.split("#define", 1)[1]
            assert "inf" not in body.lower() and "nan" not in body.lower(), "inf/nan in the C arrays"

        t.run((i, op), lambda: GainTable.from_dict(d), check, (GainTableError,))
    for i in range(10):                            # broken files
        p = tmp_path / f"t{i}.json"
        p.write_bytes(_pick(rng, [b"", b"[]", b"null", b"\xff", b"{" * 10, b"[" * 100_000]))
        t.run(("file", i), lambda: GainTable.load(p), None, (GainTableError,))
    t.report()


# ------------------------------------------------------------------ gains files
def test_fuzz_gains(tmp_path):
    from piezo_env.control.gains import SYNC_MODES, GainError, Gains
    from piezo_env.files import InputError, read_json_object

    names = ["kp", "ki", "beta_f", "k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki", "compensation", "sync_mode",
             "bogus"]
    rng = np.random.default_rng(20260104)
    t = Tally("gains files")
    for i in range(250):
        d = {_pick(rng, names): _pick(rng, POOL + ["stage2", "both", "off", "master_slave"])
             for _ in range(int(rng.integers(1, 4)))}
        p = tmp_path / f"g{i}.json"
        p.write_text(json.dumps(d)) if rng.random() < 0.9 else p.write_bytes(_pick(rng, [b"[1]", b"null", b"\xfe"]))

        def load(p=p):
            return Gains.from_dict(read_json_object(p, "--gains"))

        def check(g, d=d):
            assert isinstance(g.compensation, bool)
            assert isinstance(g.sync_mode, str) and g.sync_mode in SYNC_MODES
            for k, v in d.items():
                if k in ("compensation", "sync_mode"):
                    assert getattr(g, k) == v and type(v) in (bool, str), f"{k}: file {v!r}, gains {getattr(g, k)!r}"
                else:
                    assert math.isfinite(getattr(g, k)) and getattr(g, k) == v, f"{k}: file {v!r}"
        t.run((i, d), load, check, (GainError, InputError))
    t.report()


# ------------------------------------------------------------------ env options
def test_fuzz_env_options():
    from piezo_env.envs.piezo_stage import PiezoStageEnv

    keys = ["duration_s", "amplitude_um", "frequency_hz", "warmup_s", "noise_seed", "reference", "gains", "bogus"]
    pool = POOL + [0.2, 0.05, 30.0, 7.5, 7.6, 2499.0, 2500.0, "sine30", "stair", "square", {"kp": 0.9}, {"kp": "x"}]
    rng = np.random.default_rng(20260105)
    t = Tally("env options")
    env = PiezoStageEnv()
    try:
        for i in range(150):
            o = {_pick(rng, keys): _pick(rng, pool) for _ in range(int(rng.integers(1, 4)))}

            def check(res, o=o):
                obs, info = res
                assert np.all(np.isfinite(obs)), "observation not finite"
                n = int(env._st.batch.length[0])
                d = o.get("duration_s")
                if d is not None and o.get("reference") is None:
                    assert n == round(d * 5000), f"duration {d} s gave {n} ticks"
                assert 0 < info["amplitude_um"] <= 7.5 or info["frequency_hz"] == 0.0, f"amplitude {info['amplitude_um']}"
                if o.get("amplitude_um") is not None and o.get("reference") is None:
                    assert info["amplitude_um"] == o["amplitude_um"], "amplitude option ignored"
                if o.get("frequency_hz") is not None and o.get("reference") is None:
                    assert info["frequency_hz"] == o["frequency_hz"], "frequency option ignored"

            t.run((i, o), lambda o=o: env.reset(seed=i, options=o), check)
    finally:
        env.close()
    t.report()


# ------------------------------------------------------------------ output paths of the CLI
class Refused(PiezoLabError):
    """A command that ended with exit code 2 and its one error line (a clear error)."""


def _sha(p: Path):
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else None


def test_fuzz_cli_output_paths(tmp_path, capsys):
    from piezo_env.cli import main
    from tuners.gaintable import THESIS_FILE

    rng = np.random.default_rng(20260106)
    t = Tally("CLI output paths")
    gains = tmp_path / "g.json"
    gains.write_text(json.dumps({"kp": 0.9}))
    table = tmp_path / "table.json"
    table.write_bytes(THESIS_FILE.read_bytes())
    keep = tmp_path / "keep.txt"
    (tmp_path / "adir").mkdir()
    for i in range(40):
        keep.write_text(f"keep {i}\n")
        targets = [gains, table, keep, tmp_path / "adir", tmp_path / f"new{i}" / "deep" / "o.json",
                   tmp_path / f"n{i}.json"]
        out, out2 = _pick(rng, targets), _pick(rng, targets)
        over = ["--overwrite"] if rng.random() < 0.5 else []
        cmd = int(rng.integers(3))
        if cmd == 0:
            argv = ["stability", "--gains", str(gains), "--json", str(out)] + over
            inputs = [gains]
        elif cmd == 1:
            argv = ["export", str(table), "--format", _pick(rng, ["json", "csv", "c-header"]), "--out", str(out)] + over
            inputs = [table]
        else:
            argv = ["identify", "--loop", str(table), "--json", str(out), "--plots", str(out2)] + over
            inputs = [table]
        before = {p: _sha(p) for p in (gains, table, keep)}
        existed = {p: p.exists() for p in targets}

        def call(argv=argv, out=out, inputs=inputs, before=before, existed=existed, over=over):
            rc = main(argv)
            check(rc, capsys.readouterr().err, out, inputs, before, existed, over)
            if rc == 2:
                raise Refused("exit code 2")
            return rc

        def check(rc, err, out, inputs, before, existed, over):
            assert rc in (0, 1, 2), f"exit code {rc}"
            assert "Traceback" not in err
            if rc == 2:
                lines = [ln for ln in err.splitlines() if ln.startswith("piezo-lab ")]
                assert len(lines) == 1, err
            for p in inputs:
                assert _sha(p) == before[p], f"input {p.name} changed"
            if not over or out != keep:
                assert _sha(keep) == before[keep], "an existing file was replaced without --overwrite"
            if existed[out] and out.is_file() and not over and out not in inputs:
                assert _sha(out) == before.get(out, _sha(out)), "overwritten without --overwrite"

        try:
            t.run((i, argv[0], out.name, bool(over)), call, None, (Refused,))
        except AssertionError as e:
            t.fail((i, argv), f"silent wrong result: {e}")
    capsys.readouterr()
    t.report()
