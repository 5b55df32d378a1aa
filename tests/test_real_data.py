"""Displacement Preisach fits of one-axis recordings without charge channel (issue 3 §3)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from piezo_env.cli import main
from piezo_env.hysteresis.everett import KIND_POLY
from piezo_env.hysteresis.preisach import preisach_run
from piezo_env.identify.common import InputDataError
from piezo_env.identify.real import fit_loop, predict, residual_breakdown
from piezo_env.recording import read_recording

from shared_data import REAL, require_real  # noqa: E402  (tests/shared_data.py: $PIEZO_LAB_SHARED or ../shared)
SMART = REAL / "smarthysteresis" / "hysteresis_v_150_1hz.csv"
YAN = REAL / "yan9a"
Q = np.array([0.655, 0.0129, -0.0129, 0, 0, 0, 0, 0, 0, 0])  # the twin's Everett coefficients


def needs_real(test):
    """The test needs the real recordings: skipped with the path when absent, failed in CI (shared_data)."""
    import functools

    @functools.wraps(test)
    def run(*a, **k):
        require_real(SMART)
        return test(*a, **k)

    return run


def _synthetic(u, q=Q, lag=0, noise=0.0, seed=0):
    """y = F(u) delayed by ``lag`` samples, plus white noise: the fit's known truth."""
    y = preisach_run(np.r_[u[0], u], KIND_POLY, q, np.zeros((1, 1)), -2.0, 12.0, 1.0)[1:]
    y = np.r_[np.full(lag, y[0]), y[: y.size - lag]] if lag else y
    return y + np.random.default_rng(seed).normal(0.0, noise, y.size)


def test_sine_loop_recovers_the_lag_and_the_loop():
    t = np.arange(20000) / 5000.0
    u = 5.0 + 4.0 * np.sin(2 * np.pi * 2.0 * t)
    y = _synthetic(u, lag=7, noise=0.002)
    fit = fit_loop(u, y, t)
    assert abs(fit.lag - 7) <= 1          # a lag widens the loop like hysteresis does: ±1 sample
    assert fit.rms_pct["test"] < 0.1 and fit.max_pct["test"] < 0.5
    # two reversal levels: P is seen on two lines of the triangle, a rank of at most 8
    assert fit.rank <= 8 and len(fit.reversal_levels) == 2
    # on the loop the model equals the true operator (up to the noise)
    truth = _synthetic(u, lag=7 - fit.lag)[: u.size - fit.lag]
    s = slice(fit.start, None)
    assert np.max(np.abs(fit.model[s] - truth[s])) < 0.01 * fit.span


def test_many_reversal_levels_identify_every_coefficient():
    """A decaying oscillation has a new pair of reversal levels every cycle: full rank, and
    the fitted Everett function equals the true one away from the data too (minor loops)."""
    t = np.arange(30000) / 5000.0
    u = 5.0 + 4.5 * np.exp(-t / 2.5) * np.cos(2 * np.pi * 3.0 * t)
    q = Q.copy()
    q[3], q[5] = 0.004, -0.002
    fit = fit_loop(u, _synthetic(u, q), t, lag=0)
    assert fit.rank == 10
    inner = 5.0 + 1.0 * np.sin(2 * np.pi * 7.0 * t[:5000])   # a minor loop the fit never saw
    x = np.r_[9.9, inner]
    pred = predict(fit, x, _synthetic(x, q))
    assert pred["rms_pct"] < 0.01 and pred["max_pct"] < 0.05


def test_residual_breakdown_matches_a_known_drift_share():
    rng = np.random.default_rng(1)
    t = np.arange(50000) / 5000.0
    u = np.sin(2 * np.pi * 1.0 * t)
    drift = 0.01 * t
    e = drift + rng.normal(0.0, 0.01, t.size)
    r = residual_breakdown(t, u, e)
    expected = np.var(drift) / (np.var(drift) + 0.01**2)
    assert r["drift_share"] == pytest.approx(expected, abs=0.02)
    assert r["drift_per_s"] == pytest.approx(0.01, rel=0.02)
    assert r["rate_share"] < 0.01 and r["period_locked_share"] < 0.02


def test_bad_input_is_named():
    u = np.linspace(0, 1, 1000)
    with pytest.raises(InputDataError, match="y"):
        fit_loop(u, np.r_[np.nan, u[1:]])
    with pytest.raises(InputDataError, match="constant"):
        fit_loop(np.ones(1000), u)
    with pytest.raises(InputDataError, match="lag"):
        fit_loop(np.sin(np.arange(1000) / 50), u, lag=-1)
    with pytest.raises(InputDataError, match="train_fraction"):
        fit_loop(np.sin(np.arange(1000) / 50), u, train_fraction=1.5)


@needs_real
def test_smarthysteresis_loop_fit_and_its_lag():
    """The real 150 V, 1 Hz recording: the command column is the ideal sine, so y lags it; the
    lag found on the training part more than halves the held-out error."""
    rec = read_recording(SMART, "t=col1,u0=col3*0.1,y0=col2", header=False, t_rtol=1e-3)
    u, y, t = rec.data["u0"], rec.data["y0"], rec.data["t"]
    fit0 = fit_loop(u, y, t, lag=0)
    fit = fit_loop(u, y, t)
    assert 20 <= fit.lag <= 80                          # samples at 5 kHz: 4-16 ms
    assert fit.rms_pct["test"] < 0.5 * fit0.rms_pct["test"]
    assert fit.rms_pct["test"] < 0.25                   # % of the 39.5 µm span
    # what is left is close to the sensor's own noise before the excitation
    assert fit.residual["remainder_rms"] < 1.5 * fit.residual["noise_floor_rms"]


@needs_real
def test_cli_loop_on_yan9a_with_validation(tmp_path, capsys):
    out = tmp_path / "yan.json"
    args = ["identify", "--loop", str(YAN / "Model_Vi_Do.dat"), "--validate", str(YAN / "Test_Vi_Do_Di.dat"),
            "--mapping", "u0=col0,y0=col4", "--no-header", "--sample-rate", "200", "--y-unit", "raw",
            "--json", str(out), "--plots", str(tmp_path)]
    assert main(args) == 0
    rep = json.loads(out.read_text())
    assert rep["rms_pct"]["test"] < 1.0 and rep["validation"]["rms_pct"] < 2.0
    assert (tmp_path / "Model_Vi_Do_loop.png").stat().st_size > 10_000
    assert main(["identify", "--loop", str(YAN / "Model_Vi_Do.dat"), "--mapping", "u0=col0,y0=col4",
                 "--no-header", "--sample-rate", "200", "--lag", "x"]) == 2
    assert "--lag 'x'" in capsys.readouterr().err
