"""Parameter set: defaults carry units and sources; bad values and unknown keys fail by name."""

import json
import math

import numpy as np
import pytest

from piezo_env.control.gains import GainError, Gains
from piezo_env.params import SPECS, ParameterError, TwinParams


def test_every_parameter_documents_unit_and_source():
    for s in SPECS:
        assert s.source.strip(), s.name
        assert s.doc.strip(), s.name
        assert "." in s.name


@pytest.mark.parametrize("key,value,needle", [
    ("charge.c_e_uF", -84.0, "charge.c_e_uF"),
    ("charge.c_p_uF", float("nan"), "charge.c_p_uF"),
    ("amplifier.gain", 0.0, "amplifier.gain"),
    ("sensing.laser_noise_nm", -1.0, "sensing.laser_noise_nm"),
    ("hysteresis.kind", "spline", "hysteresis.kind"),
    ("hysteresis.coeffs", [1.0, 2.0], "hysteresis.coeffs"),
    ("timing.extra_delay_samples", 1.5, "timing.extra_delay_samples"),
    ("charge.t_em", "4.95", "charge.t_em"),
])
def test_bad_values_are_rejected_by_name(key, value, needle):
    with pytest.raises(ParameterError, match=needle.replace(".", r"\.")):
        TwinParams({key: value})


def test_unknown_key_is_rejected_with_a_hint():
    with pytest.raises(ParameterError, match="c_e_uf"):
        TwinParams({"charge.c_e_uf": 84.0})
    with pytest.raises(ParameterError, match="did you mean 'charge.c_e_uF'"):
        TwinParams({"circuit.c_e_uF": 84.0})


def test_unstable_plant_poles_are_rejected():
    with pytest.raises(ParameterError, match="mechanics.g00"):
        TwinParams({"mechanics.g00_a2": 1.2})


def test_cross_checks():
    with pytest.raises(ParameterError, match="v_min"):
        TwinParams({"amplifier.v_min": 130.0})


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_save_load_round_trip(tmp_path, suffix):
    p = TwinParams({"charge.c_e_uF": 90.0, "hysteresis.relax_tau_ms": 0.2, "timing.extra_delay_samples": 1})
    path = p.save(tmp_path / f"twin{suffix}")
    q = TwinParams.load(path)
    assert q.as_dict() == p.as_dict()
    assert q.digest() == p.digest()
    with pytest.raises(FileExistsError):
        p.save(path)


def test_nested_and_flat_inputs_agree_and_file_errors_are_named(tmp_path):
    assert TwinParams({"charge": {"c_e_uF": 80.0}})["charge.c_e_uF"] == 80.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"charge": {"c_e_uF": -1}}))
    with pytest.raises(ParameterError, match="charge.c_e_uF"):
        TwinParams.load(bad)
    with pytest.raises(ParameterError, match="not found"):
        TwinParams.load(tmp_path / "missing.toml")
    with pytest.raises(ParameterError, match="unsupported"):
        TwinParams.load(bad.with_suffix(".yaml").write_text("a: 1") and bad.with_suffix(".yaml"))


@pytest.mark.parametrize("kw,needle", [({"beta_f1": 1.0}, "beta_f1"), ({"beta_f": -0.1}, "beta_f"),
                                       ({"kp": math.nan}, "kp"), ({"sync_mode": "master"}, "sync_mode")])
def test_bad_gains_are_rejected_by_name(kw, needle):
    with pytest.raises(GainError, match=needle):
        Gains(**kw)


def _gain_classes():
    from baselines.ccc import KorenGains
    from baselines.dob import DobGains
    from baselines.fuzzy import FuzzyGains
    from baselines.liu import LiuGains

    return {"Gains": Gains, "KorenGains": KorenGains, "FuzzyGains": FuzzyGains, "LiuGains": LiuGains,
            "DobGains": DobGains}


@pytest.mark.parametrize("cls_name", ["Gains", "KorenGains", "FuzzyGains", "LiuGains", "DobGains"])
def test_every_gain_class_checks_numbers_poles_and_flags_alike(cls_name):
    """check_gain_fields serves the gain classes of the twin and the baselines: a non-number, a
    non-finite number and a filter pole outside [0, 1) raise GainError naming the field (Gains keeps
    its finer texts), the on/off flag must be a boolean, and the defaults pass."""
    cls = _gain_classes()[cls_name]
    cls()
    fine = cls_name == "Gains"
    with pytest.raises(GainError, match=r"^gain ki = 'a': expected a number$" if fine else
                       r"^gain ki = 'a': expected a finite number$"):
        cls(ki="a")
    with pytest.raises(GainError, match=r"^gain kp = nan: must be finite$" if fine else
                       r"^gain kp = nan: expected a finite number$"):
        cls(kp=math.nan)
    with pytest.raises(GainError, match=r"^gain kp = True: expected a"):
        cls(kp=True)
    for v in (1.0, -0.1):
        with pytest.raises(GainError, match=rf"^gain beta_f = {v}: a filter pole must satisfy 0 <= β < 1 \(eq. 6.10\)$"):
            cls(beta_f=v)
    flag = "observer" if cls_name == "DobGains" else "compensation"
    with pytest.raises(GainError, match=rf"^{flag} = 'no': expected true or false"):
        cls(**{flag: "no"})
    assert cls(kp=np.float32(0.5), ki=np.int64(0)).kp == np.float32(0.5)
    with pytest.raises(GainError, match=r"^gain kp: an integer of 401 digits is too large$"):
        cls(kp=10**400)  # beyond float range: named, not an OverflowError from math


@pytest.mark.parametrize("q_order", [math.nan, math.inf, "x", 2.5, 0, 5, 10**400, True])
def test_dob_q_order_must_be_a_whole_number_in_range(q_order):
    from baselines.dob import NQ_MAX, DobGains

    with pytest.raises(GainError, match=rf"^q_order = .*: an integer 1…{NQ_MAX}$"):
        DobGains(q_order=q_order)
    assert DobGains(q_order=2.0).q_order == 2.0 and DobGains(q_order=np.int64(3)).q_order == 3


def test_gain_dict_rejects_unknown_keys():
    with pytest.raises(GainError, match="k_a"):
        Gains.from_dict({"k_a": 3.0})


def test_diagnosis_effects_fold_into_the_kernel_twin():
    """An improved twin from `diagnose --params-out` runs in the Simulator (and so the env):
    the effects with a kernel key land in it (the output-side ones: tests/test_effects.py)."""
    import warnings

    from piezo_env import Gains, Simulator, references

    ref = references.sine(60.0, 0.2)
    found = Simulator(TwinParams({"effects.delay_samples": 1, "effects.g10_scale": 1.1,
                                  "effects.amplifier_bandwidth_hz": 700.0}))
    direct = Simulator(TwinParams({"timing.extra_delay_samples": 1, "mechanics.g10_ratio": 1.23 * 1.1}))
    assert found.params["timing.extra_delay_samples"] == 1 and found.params["effects.delay_samples"] == 0
    assert found.amp_bandwidth_hz == pytest.approx(700.0, rel=1e-9)
    g = Gains(kp=0.3, ki=0.05)  # stable with the extra sample of delay
    a = found.run(ref, g, seed=0, record=False).metrics
    b = Simulator(TwinParams({**direct.params.as_dict(), "amplifier.r_out_ohm": found.params["amplifier.r_out_ohm"]})
                  ).run(ref, g, seed=0, record=False).metrics
    assert a == b
    # G01 scaled by the diagnosis: G01's gain moves, G10 (= g10_ratio·G01) stays as found
    both = Simulator(TwinParams({"effects.g01_scale": 0.9, "effects.g10_scale": 1.1}))
    assert both.params["mechanics.g01_gain"] == pytest.approx(0.9 * TwinParams()["mechanics.g01_gain"], rel=1e-12)
    B0 = Simulator().B
    np.testing.assert_allclose(both.B[2], 0.9 * B0[2], rtol=1e-12)   # G01: y1 <- u0
    np.testing.assert_allclose(both.B[1], 1.1 * B0[1], rtol=1e-12)   # G10: y0 <- u1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        Simulator(TwinParams())  # the default twin folds nothing and warns nothing
