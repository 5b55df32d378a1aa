"""The thesis controller as a baseline: Table 7-1 gains and the published results (ch. 7).

Choices where the thesis contradicts itself (docs/MODEL.md, "Contradictions"):

* β1 at 60 Hz: Table 7-1 prints 0.9518, Tables 7-4, 7-8 and 7-12 print 0.9158. We use
  Table 7-1 (the parameter table the text points to as "the specific parameters
  selected"); 0.9158 is available as ``BETA_F1_60_ALT``.
* Sync PI: the tables say (Dp, Di) = (0.21, 0.02); the text also says (0.2, 0.002) and
  (0.21, 0.002). We use the tables' (0.21, 0.02), printed in all eight result tables.
* The stair uses the 30 Hz row (Tables 7-2, 7-6, 7-10).
* Without sync both axes get K_A0 (ch. 7.2: "the hysteresis linearization parameters are
  same in dual axes").
"""

from __future__ import annotations

import math

from piezo_env.control.gains import Gains

#: Table 7-1: reference frequency [Hz] -> (β1 of F1, K_A0, K_A1)
TABLE_7_1 = {30.0: (0.963, 13.6, 13.5), 60.0: (0.9518, 8.5, 8.3), 100.0: (0.8, 6.1, 5.8)}
BETA_F1_60_ALT = 0.9158
OUTER_PI = (0.9, 0.215)  # (Kp, Ki), ch. 7.2-7.4
BETA_F = 0.8             # feedback filter F(z), 177.6 Hz
SYNC_PI = (0.21, 0.02)   # (Dp, Di), Tables 7-6…7-13

CONFIGS = ("none", "lin", "lin_sync")
REFERENCES = ("stair", "sine30", "sine60", "sine100")

#: published tracking error (std nm, range nm) per configuration and reference.
#: "none" (no compensation) is not tabulated in the thesis for these references.
THESIS_RESULTS = {
    "lin": {  # Tables 7-2…7-5, without synchronisation
        "stair": {"std_nm": None, "range_nm": [-6.0, 151.3]},
        "sine30": {"std_nm": 13.4, "range_nm": [-4.6, 79.7]},
        "sine60": {"std_nm": 20.8, "range_nm": [-24.0, 80.0]},
        "sine100": {"std_nm": 81.3, "range_nm": [-87.8, 158.2]},
    },
    "lin_sync": {  # Tables 7-10…7-13, the final configuration
        "stair": {"std_nm": 3.0, "range_nm": [-12.4, 11.2]},
        "sine30": {"std_nm": 5.0, "range_nm": [-20.1, 16.1]},
        "sine60": {"std_nm": 7.1, "range_nm": [-19.7, 21.1]},
        "sine100": {"std_nm": 11.2, "range_nm": [-36.3, 30.9]},
    },
}


def table_row(reference: str) -> tuple[float, float, float]:
    """(β1, K_A0, K_A1) for a reference name (the stair uses the 30 Hz row)."""
    if reference == "stair":
        return TABLE_7_1[30.0]
    if not reference.startswith("sine"):
        raise ValueError(f"unknown thesis reference {reference!r}; use one of {REFERENCES}")
    f = float(reference[4:])
    if f not in TABLE_7_1:
        raise ValueError(f"Table 7-1 has rows for {sorted(TABLE_7_1)} Hz, not {f:g} Hz")
    return TABLE_7_1[f]


def nearest_row_hz(freq_hz: float) -> float:
    """The Table 7-1 row [Hz] nearest to ``freq_hz`` [Hz > 0] in log frequency (30, 60 or 100)."""
    return min(TABLE_7_1, key=lambda r: abs(math.log(r / freq_hz)))


def nearest_reference(freq_hz: float) -> str:
    """The thesis reference whose Table 7-1 row is nearest to ``freq_hz`` [Hz > 0] in log frequency:
    ``"sine30"``, ``"sine60"`` or ``"sine100"`` (the gains ``simulate`` and ``run`` pick for a sine)."""
    return f"sine{nearest_row_hz(freq_hz):g}"


def thesis_gains(reference: str, config: str = "lin_sync", sync_mode: str = "stage2") -> Gains:
    """The thesis's gains for one of its experiments.

    :param reference: ``stair``, ``sine30``, ``sine60`` or ``sine100``.
    :param config: ``none`` (no compensation, no sync), ``lin`` (linearization, no sync),
        ``lin_sync`` (linearization + synchronisation, the final configuration).
    :param sync_mode: reading of the sync law: ``stage2`` (Fig. 6-9) or ``both`` (eq. 6.13).
    """
    if config not in CONFIGS:
        raise ValueError(f"unknown config {config!r}; use one of {CONFIGS}")
    beta1, ka0, ka1 = table_row(reference)
    kp, ki = OUTER_PI
    dp, di = SYNC_PI
    if config == "lin_sync":
        return Gains(kp, ki, BETA_F, ka0, ka1, beta1, dp, di, True, sync_mode)
    return Gains(kp, ki, BETA_F, ka0, ka0, beta1, dp, di, config == "lin", "off")
