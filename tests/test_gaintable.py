"""Gain tables: monotone log-frequency interpolation, schema round trip, bad files, exports, K_A fit."""

from __future__ import annotations

import copy
import json
import math
import shutil
import subprocess

import numpy as np
import pytest

from piezo_env import Gains
from tuners.gaintable import (FORMAT, THESIS_FILE, GainTable, GainTableError, fit_ka, pchip_eval,
                              pchip_slopes)


def _table(freqs, ka0, **kw):
    rows = [Gains(k_a0=a, k_a1=a * 0.98, beta_f1=0.9) for a in ka0]
    return GainTable(freqs, rows, "stage2", {"tuner": "test"}, None, **kw)


# ---------------------------------------------------------------- interpolation
def test_pchip_matches_scipy():
    from scipy.interpolate import PchipInterpolator

    rng = np.random.default_rng(1)
    for _ in range(20):
        x = np.sort(rng.uniform(0, 5, 6))
        y = rng.normal(size=6)
        ref = PchipInterpolator(x, y)
        m = pchip_slopes(x, y)
        for q in np.linspace(x[0], x[-1], 57):
            assert pchip_eval(x, y, m, q) == pytest.approx(float(ref(q)), abs=1e-12)


def test_linear_in_log_f_is_exact():
    # K_A = 20 - 3 ln f is linear in log f: PCHIP reproduces it exactly in between
    f = [10.0, 30.0, 60.0, 200.0]
    t = _table(f, [20 - 3 * math.log(x) for x in f])
    for q in (12.0, 25.0, 45.0, 100.0, 150.0):
        assert t.gains_at(q).k_a0 == pytest.approx(20 - 3 * math.log(q), abs=1e-12)


def test_power_law_two_points_is_log_linear():
    # two rows: straight line in ln f; K_A = a f^-b  -> ln K_A linear, K_A itself convex: value at the
    # geometric mean of the breakpoints equals the arithmetic mean of the two values
    t = _table([30.0, 120.0], [12.0, 4.0])
    assert t.gains_at(60.0).k_a0 == pytest.approx(8.0, abs=1e-12)


def test_monotone_no_overshoot_and_clamped():
    # a step-like table: a cubic spline would overshoot, PCHIP must not
    f = [10.0, 20.0, 40.0, 80.0, 160.0]
    ka = [10.0, 10.0, 4.0, 4.0, 4.0]
    t = _table(f, ka)
    q = np.geomspace(5, 400, 400)
    v = np.array([t.gains_at(x).k_a0 for x in q])
    assert np.all(np.diff(v) <= 1e-12)            # monotone non-increasing like the data
    assert v.max() <= 10.0 and v.min() >= 4.0
    assert np.all(v[q <= 20] == 10.0)             # flat parts stay flat (no overshoot beside a step)
    assert np.all(v[q >= 40] == 4.0)
    assert t.gains_at(1.0).k_a0 == 10.0 and t.gains_at(1000.0).k_a0 == 4.0
    assert t.gains_at(0.0).k_a0 == 10.0           # stair: lowest row
    with pytest.raises(GainTableError, match="NaN"):
        t.gains_at(float("nan"))


def test_beta_stays_valid_between_rows():
    rows = [Gains(beta_f1=0.0), Gains(beta_f1=0.999), Gains(beta_f1=0.0)]
    t = GainTable([10.0, 20.0, 40.0], rows, "stage2", {"tuner": "test"}, None)
    for q in np.geomspace(10, 40, 101):
        b = t.gains_at(q).beta_f1
        assert 0.0 <= b <= 0.999


def test_thesis_rows_exact():
    t = GainTable.from_thesis()
    assert t.breakpoints_hz == [30.0, 60.0, 100.0]
    g = t.gains_at(60.0)
    assert (g.k_a0, g.k_a1, g.beta_f1, g.kp, g.ki, g.sync_kp, g.sync_ki) == (8.5, 8.3, 0.9518, 0.9, 0.215, 0.21, 0.02)
    assert t.gains_at(0.0).k_a0 == 13.6          # the thesis runs the stair with the 30 Hz row
    assert t.margins[0] == pytest.approx(0.2362, abs=1e-3)   # docs/STABILITY.md: 0.236


# ---------------------------------------------------------------- files
def test_shipped_thesis_file_equals_from_thesis():
    """The shipped file is from_thesis(): gains, units and provenance exactly; the margins
    to 1e-12: the file stores those computed when it was written, from_thesis() computes them
    again (an SVD over a frequency grid), and LAPACK's last bit depends on the CPU kernel
    OpenBLAS picks (the file holds 0.23615682644231317, another machine computes ...132)."""
    shipped, built = GainTable.load(THESIS_FILE).to_dict(), GainTable.from_thesis().to_dict()
    m_shipped, m_built = shipped.pop("margins"), built.pop("margins")
    assert shipped == built
    assert m_shipped.keys() == m_built.keys()
    for k in m_shipped:
        if k in ("values", "hinf"):
            assert m_shipped[k] == pytest.approx(m_built[k], rel=1e-12, abs=0), k
        else:
            assert m_shipped[k] == m_built[k], k


def test_round_trip(tmp_path):
    t = _table([10.0, 50.0, 200.0], [15.0, 8.0, 5.0])
    t.provenance.update(seed=3, study="s")
    p = t.save(tmp_path / "t.json")
    d = json.loads(p.read_text())
    assert d["format"] == FORMAT and d["sample_rate_hz"] == 5000.0
    assert d["gains"]["kp"]["unit"] == "V/µm" and d["gains"]["k_a1"]["axis"] == "axis1"
    assert len(d["margins"]["values"]) == 3
    u = GainTable.load(p)
    assert u == t
    for q in (7.0, 33.0, 120.0):
        assert u.gains_at(q) == t.gains_at(q)


def _bad(tmp_path, mutate):
    d = GainTable.from_thesis().to_dict()
    d = copy.deepcopy(d)
    mutate(d)
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d, allow_nan=True))
    return p


@pytest.mark.parametrize("mutate, match", [
    (lambda d: d.update(extra=1), r"unknown key\(s\) \['extra'\]"),
    (lambda d: d.update(format="piezo-lab-gaintable/2"), "format 'piezo-lab-gaintable/2' is not supported"),
    (lambda d: d.pop("provenance"), r"missing key\(s\) \['provenance'\]"),
    (lambda d: d.update(breakpoints_hz=[30.0, 30.0, 100.0]), "increase strictly"),
    (lambda d: d.update(breakpoints_hz=[60.0, 30.0, 100.0]), "increase strictly"),
    (lambda d: d["gains"]["k_a0"]["values"].__setitem__(1, float("nan")), r"gains.k_a0\[1\] \(60 Hz\)"),
    (lambda d: d["gains"]["beta_f1"]["values"].__setitem__(2, 1.0), r"row 2 \(100 Hz\).*beta_f1"),
    (lambda d: d["gains"]["beta_f"]["values"].__setitem__(0, -0.1), r"row 0 \(30 Hz\).*beta_f"),
    (lambda d: d["gains"].update(k_a2={"unit": "1", "values": [1, 2, 3]}), r"unknown gain\(s\) \['k_a2'\]"),
    (lambda d: d["gains"]["kp"].update(unit="V/nm"), "unit 'V/nm'"),
    (lambda d: d["gains"]["kp"]["values"].pop(), "must list 3 numbers"),
    (lambda d: d.update(sample_rate_hz=10000), "5000 Hz"),
    (lambda d: d["provenance"].pop("params_digest"), "provenance lacks"),
    (lambda d: d["margins"]["values"].__setitem__(1, 0.0), r"60 Hz\) is nominally unstable"),
])
def test_bad_files(tmp_path, mutate, match):
    with pytest.raises(GainTableError, match=match):
        GainTable.load(_bad(tmp_path, mutate))


def test_unstable_row_detected_even_if_file_lies(tmp_path):
    # Dp = 1.0 makes the twin's loop nominally unstable (docs/STABILITY.md); the file claims a margin
    p = _bad(tmp_path, lambda d: d["gains"]["sync_kp"]["values"].__setitem__(1, 1.0))
    with pytest.raises(GainTableError, match=r"row 1 \(60 Hz\) is nominally unstable"):
        GainTable.load(p)
    with pytest.raises(GainTableError, match="nominally unstable"):
        GainTable([30.0], [Gains(sync_kp=1.0)], "stage2", {"tuner": "t"}, None)


def test_not_json_and_missing(tmp_path):
    p = tmp_path / "x.json"
    p.write_text("{nope")
    with pytest.raises(GainTableError, match="not valid JSON"):
        GainTable.load(p)
    with pytest.raises(GainTableError, match="No such file"):
        GainTable.load(tmp_path / "missing.json")


def test_constructor_errors():
    with pytest.raises(GainTableError, match="2 breakpoints but 1 gain rows"):
        GainTable([10.0, 20.0], [Gains()], "stage2", {}, None)
    with pytest.raises(GainTableError, match="sync_mode"):
        GainTable([10.0], [Gains(sync_mode="both")], "stage2", {}, None)
    with pytest.raises(GainTableError, match="must be > 0"):
        GainTable([0.0], [Gains()], "stage2", {}, None)


# ---------------------------------------------------------------- exports
def test_csv_export(tmp_path):
    t = GainTable.from_thesis()
    text = t.to_csv(tmp_path / "t.csv")
    rows = [r for r in text.splitlines() if not r.startswith("#")]
    assert rows[0].split(",")[0] == "freq_hz" and "k_a0[1]" in rows[0]
    vals = np.array([[float(x) for x in r.split(",")] for r in rows[1:]])
    assert vals[:, 0].tolist() == [30.0, 60.0, 100.0]
    assert vals[:, rows[0].split(",").index("k_a1[1]")].tolist() == [13.5, 8.3, 5.8]
    assert "provenance.tuner=\"thesis\"" in text


@pytest.mark.skipif(shutil.which("gcc") is None, reason="no C compiler (gcc) on this machine")
def test_c_header_compiles_and_holds_values(tmp_path):
    t = GainTable.from_thesis()
    (tmp_path / "gt.h").write_text(t.to_c_header())
    (tmp_path / "m.c").write_text('#include <stdio.h>\n#include "gt.h"\nint main(void){for(int i=0;i<PIEZO_GT_N;i++)'
                                  'printf("%g %g %g\\n",PIEZO_GT_BREAKPOINTS_HZ[i],PIEZO_GT_K_A0[i],PIEZO_GT_BETA_F1[i]);'
                                  'return PIEZO_GT_SYNC_MODE;}\n')
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Werror", "-o", str(tmp_path / "m"), str(tmp_path / "m.c")], check=True)
    r = subprocess.run([str(tmp_path / "m")], capture_output=True, text=True)
    assert r.returncode == 1                           # stage2
    got = np.array([[float(x) for x in ln.split()] for ln in r.stdout.splitlines()])
    np.testing.assert_allclose(got, [[30, 13.6, 0.963], [60, 8.5, 0.9518], [100, 6.1, 0.8]], rtol=1e-6)


# ---------------------------------------------------------------- K_A fit
def test_fit_recovers_closed_forms():
    f = np.array([10.0, 30.0, 60.0, 100.0, 200.0])
    r = fit_ka(f, {"k_a0": 120.0 * f ** -0.7}, "power")["k_a0"]
    assert r["a"] == pytest.approx(120.0, rel=1e-10) and r["b"] == pytest.approx(0.7, rel=1e-10)
    assert r["max_rel_error"] < 1e-12
    r = fit_ka(f, {"k_a0": 3.0 + 300.0 / f}, "hyperbolic")["k_a0"]
    assert r["a"] == pytest.approx(3.0, rel=1e-10) and r["b"] == pytest.approx(300.0, rel=1e-10)


def test_fit_thesis_table():
    fit = GainTable.from_thesis().ka_fit("power")
    # by hand: b = ln(13.6/6.1)/ln(100/30) = 0.666 through the end points; LS over 3 points is close
    assert fit["k_a0"]["b"] == pytest.approx(math.log(13.6 / 6.1) / math.log(100 / 30), abs=0.01)
    assert fit["k_a0"]["rms_rel_error"] < 0.01 and fit["k_a1"]["max_rel_error"] < 0.01
    with pytest.raises(GainTableError, match="fit form"):
        GainTable.from_thesis().ka_fit("cubic")
