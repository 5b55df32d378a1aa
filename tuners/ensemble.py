"""Twins around the identified one, for tuning that must hold on the stage as well as on its twin.

Identification leaves the plant known to a few per cent in gain and, where the DAQ's row
convention or its pacing is unknown, to a sample of loop delay. A table tuned on one twin can
lose its advantage, or its stability, on the stage (a ~900 Hz limit cycle with one more sample
of delay). :func:`draw_ensemble` draws twins from that uncertainty, seeded by the caller:

* the DC gain of each of G00, G01, G11 and the cross-coupling ratio G10/G01 scaled by
  ``exp(N(0, gain_rel))`` (independent per path; the dynamics, zeros and poles, stay), and
* the loop's extra delay raised by 0 … ``delay_max`` samples (uniform).

``piezo-lab tune --ensemble N`` evaluates every trial on the nominal twin and the N drawn ones
and scores the CVaR over (twin × noise seed); the robust-stability constraint takes the
smallest margin over them (``piezo_env.stability.uncertain_margin`` adds the worst case of a
delay and gain set to each).
"""

from __future__ import annotations

import math

import numpy as np

from piezo_env.params import TwinParams

from .errors import TuneError

__all__ = ["draw_ensemble", "check_ensemble", "GAIN_KEYS"]

#: the keys scaled per drawn twin: the paths' numerator gains [µm/V] and G10/G01 [1]
GAIN_KEYS = ("mechanics.g00_gain", "mechanics.g01_gain", "mechanics.g11_gain", "mechanics.g10_ratio")


def check_ensemble(n, gain_rel, delay_max) -> None:
    """A named error (``tuners.bo.TuneError``) for settings :func:`draw_ensemble` cannot use."""
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 64:
        raise TuneError(f"--ensemble {n!r}: an integer 0-64 (twins drawn around the nominal one)")
    if isinstance(gain_rel, bool) or not (isinstance(gain_rel, (int, float)) and math.isfinite(gain_rel)
                                          and 0 <= gain_rel <= 0.5):
        raise TuneError(f"--ensemble-gain {gain_rel!r}: a relative gain spread in [0, 0.5]")
    if isinstance(delay_max, bool) or not isinstance(delay_max, int) or not 0 <= delay_max <= 4:
        raise TuneError(f"--ensemble-delay {delay_max!r}: an integer 0-4 (extra samples of loop delay)")


def draw_ensemble(params: TwinParams, n: int, *, gain_rel: float = 0.1, delay_max: int = 1,
                  seed: int = 0) -> list[TwinParams]:
    """``n`` twins drawn around ``params`` (see the module docstring), reproducible from ``seed``.

    :param gain_rel: standard deviation of ln(gain) per path (0.1 ≈ ±10 %).
    :param delay_max: largest extra loop delay added [samples], 0-4.
    """
    check_ensemble(n, gain_rel, delay_max)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        over = {k: float(params[k]) * float(np.exp(rng.normal(0.0, gain_rel))) for k in GAIN_KEYS}
        over["timing.extra_delay_samples"] = int(params["timing.extra_delay_samples"]) + int(rng.integers(0, delay_max + 1))
        out.append(params.replace(**{k.replace(".", "__"): v for k, v in over.items()}))
    return out
