"""scripts/calibrate_twin.py: its two controller models (``--ctrl``) and its evaluation.

docs/CALIBRATION.md, finding 3: with the plant's own coefficients (q00 kept) in the controller's
Preisach model, ``lin`` at 100 Hz oscillates at Nyquist (534 nm with seeds 0-4); the hysteretic
model (q00 = 0, the Simulator's default) runs it cleanly.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from piezo_env import Simulator, TwinParams

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "calibrate_twin.py"


@pytest.fixture(scope="module")
def ct():
    spec = importlib.util.spec_from_file_location("calibrate_twin", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod   # its dataclasses look their module up
    try:
        spec.loader.exec_module(mod)
        yield mod
    finally:
        sys.modules.pop(spec.name, None)


def test_the_two_controller_models_differ_by_the_reversible_slope(ct):
    p = TwinParams()
    q = np.asarray(p["hysteresis.coeffs"], float)
    s1 = p["hysteresis.scale_1"]
    hyst, plant = ct.make_simulator(p, "hysteretic"), ct.make_simulator(p, "plant")
    assert np.array_equal(hyst.controller_coeffs, Simulator(p).controller_coeffs)   # the Simulator's default
    assert np.array_equal(plant.controller_coeffs, np.stack([q, q * s1]))            # the plant's own, q00 kept
    assert plant.controller_coeffs[0, 0] == q[0] > 0.5 and hyst.controller_coeffs[0, 0] == 0.0
    assert np.array_equal(plant.controller_coeffs[:, 1:], hyst.controller_coeffs[:, 1:])
    with pytest.raises(ValueError, match="ctrl = 'own'"):
        ct.make_simulator(p, "own")
    with pytest.raises(SystemExit):
        ct.main(["eval", "--ctrl", "own"])


def test_plant_model_oscillates_at_nyquist_at_100_hz_and_the_hysteretic_does_not(ct):
    p = TwinParams()
    args = SimpleNamespace(nyquist_limit_nm=5.0)
    out = {c: ct.run_experiments(ct.make_simulator(p, c), 1.0, [0], refs=("sine100",), configs=("lin",))
           for c in ct.CTRL_MODELS}
    plant, hyst = out["plant"][("lin", "sine100")], out["hysteretic"][("lin", "sine100")]
    assert plant["nyq_tail_nm"] > 100.0 and ct.is_unstable(plant, args)
    assert hyst["nyq_tail_nm"] < 5.0 and not ct.is_unstable(hyst, args)
    assert hyst["b"] < 20.0 < plant["b"]
