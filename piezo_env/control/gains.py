"""Controller gains: the layout of one gain vector and its validation.

Every gain can change between any two ticks: the kernel reads a schedule of gain vectors
(``seg_start[j]`` = first tick of segment j). The PI integrators accumulate ``Ki·e``
(not ``e``), so a gain change is bumpless; for constant gains this equals the thesis's
``Kp + Ki/(1 − z⁻¹)`` exactly.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Sequence

import numpy as np
from ..errors import PiezoLabError

# indices into a gain vector
KP, KI, BETA_F, KA0, KA1, BETA_F1, SYNC_KP, SYNC_KI, COMP_ON, SYNC_MODE = range(10)
NG = 10

SYNC_OFF, SYNC_STAGE2, SYNC_BOTH, SYNC_MASTER_SLAVE = 0, 1, 2, 3
SYNC_MODES = {"off": SYNC_OFF, "stage2": SYNC_STAGE2, "both": SYNC_BOTH, "master_slave": SYNC_MASTER_SLAVE}


#: The one box of every tunable gain, read by the envs' action space (``envs.core.GAIN_SPECS``),
#: the Bayesian optimisation (``tuners.bo.SEARCH_SPACE`` / ``OUTER_SPACE``) and the RL
#: (``tuners.rl.OUTER_RANGES``): name -> (low, high, log scale, unit, description with the
#: thesis value). The outer PI's box is narrow on purpose: on the twin the error has a sharp
#: valley in Ki around the thesis's 0.215 (at 30 Hz the edge error doubles from Ki = 0.215 to 0.19
#: or 0.24; docs/TUNING.md).
GAIN_BOUNDS = {
    "k_a0": (2.0, 100.0, True, "1", "K_A of axis 0 (thesis 6.1-13.6, Table 7-1)"),
    "k_a1": (2.0, 100.0, True, "1", "K_A of axis 1 (thesis 5.8-13.5, Table 7-1)"),
    "beta_f1": (0.5, 0.995, False, "1", "pole of F1 (thesis 0.8-0.963, Table 7-1)"),
    "sync_kp": (0.0, 1.2, False, "V/µm", "sync Dp (thesis 0.21; nominally unstable from ≈ 0.9)"),
    "sync_ki": (0.0, 0.4, False, "V/µm per tick", "sync Di (thesis 0.02)"),
    "kp": (0.4, 1.5, False, "V/µm", "outer Kp (thesis 0.9)"),
    "ki": (0.15, 0.35, False, "V/µm per tick", "outer Ki (thesis 0.215)"),
    "beta_f": (0.6, 0.9, False, "1", "pole of the feedback filter F(z) (thesis 0.8, eq. 6.9)"),
}
#: the gain vector index of each name of :data:`GAIN_BOUNDS`
GAIN_INDEX = {"k_a0": KA0, "k_a1": KA1, "beta_f1": BETA_F1, "sync_kp": SYNC_KP, "sync_ki": SYNC_KI, "kp": KP,
              "ki": KI, "beta_f": BETA_F}
#: the compensator and sync gains (the default search); the outer PI and F(z) are :data:`OUTER_GAINS`
INNER_GAINS = ("k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki")
OUTER_GAINS = ("kp", "ki", "beta_f")


class GainError(PiezoLabError, ValueError):
    """A gain set is invalid; the message names the gain."""


_NUMBER_TYPES = (int, float, np.floating, np.integer)


def check_gain_fields(obj, *, poles: tuple = (), flags: tuple = (), skip: tuple = (), detailed: bool = False) -> None:
    """Check the fields of a gain dataclass (:class:`Gains`, the baselines' ``KorenGains``, ``FuzzyGains``,
    ``LiuGains``, ``DobGains``); raise :class:`GainError` naming the first bad field.

    In field order: a field of ``flags`` must be a boolean (``"NAME = V: expected true or false"``), a
    field of ``skip`` is left to the caller, any other must be a finite real number, not a bool
    (``"gain NAME = V: expected a finite number"``; ``detailed=True``, :class:`Gains`'s texts: ``expected a
    number``, ``an integer of N digits is too large``, ``must be finite``). Then every field of ``poles``
    must be a filter pole 0 <= β < 1 (eq. 6.10). Range checks of the other fields stay with their class.
    """
    for f in fields(obj):
        name, v = f.name, getattr(obj, f.name)
        if name in flags:
            if not isinstance(v, (bool, np.bool_)):
                raise GainError(f"{name} = {v!r}: expected true or false")
        elif name in skip:
            continue
        else:
            if isinstance(v, bool) or not isinstance(v, _NUMBER_TYPES):
                raise GainError(f"gain {name} = {v!r}: expected a {'number' if detailed else 'finite number'}")
            try:
                fv = float(v)
            except OverflowError:  # an int beyond float range
                raise GainError(f"gain {name}: an integer of {len(str(v))} digits is too large") from None
            if not math.isfinite(fv):
                raise GainError(f"gain {name} = {v}: must be finite" if detailed else
                                f"gain {name} = {v!r}: expected a finite number")
    for name in poles:
        v = getattr(obj, name)
        if not (0.0 <= v < 1.0):
            raise GainError(f"gain {name} = {v}: a filter pole must satisfy 0 <= β < 1 (eq. 6.10)")


@dataclass
class Gains:
    """One set of controller gains (thesis ch. 6-7).

    :param kp: outer PI proportional gain Kp [V/µm] (eq. 6.9ff, thesis 0.9).
    :param ki: outer PI integral gain Ki [V/µm per tick] (thesis 0.215).
    :param beta_f: pole of the feedback filter F(z) = (1−β)/(1−βz⁻¹) (eq. 6.9, 0.8 = 177.6 Hz).
    :param k_a0: hysteresis-difference gain K_A of axis 0 (Fig. 6-5, Table 7-1).
    :param k_a1: hysteresis-difference gain K_A of axis 1.
    :param beta_f1: pole of the compensator filter F1(z) (Table 7-1).
    :param sync_kp: cross-coupled PI Dp [V/µm] (eq. 6.8).
    :param sync_ki: cross-coupled PI Di [V/µm per tick].
    :param compensation: hysteresis linearization on (True) or off.
    :param sync_mode: "off", "stage2" (Fig. 6-9: D·Δy added to stage 2 only),
        "both" (eq. 6.13: −D·Δy on axis 0, +D·Δy on axis 1) or "master_slave" (the
        classical alternative of ch. 1.2: axis 1 gets no master command, only D·Δy, so
        (Dp, Di) act as the slave's own PI on y0 − y1; ``baselines.master_slave``).
    """

    kp: float = 0.9
    ki: float = 0.215
    beta_f: float = 0.8
    k_a0: float = 13.6
    k_a1: float = 13.5
    beta_f1: float = 0.963
    sync_kp: float = 0.21
    sync_ki: float = 0.02
    compensation: bool = True
    sync_mode: str = "stage2"

    def __post_init__(self) -> None:
        check_gain_fields(self, poles=("beta_f", "beta_f1"), skip=("compensation", "sync_mode"), detailed=True)
        if not isinstance(self.compensation, (bool, np.bool_)):
            raise GainError(f"compensation = {self.compensation!r}: expected true or false (a string such as "
                            "'no' is not a boolean)")
        self.compensation = bool(self.compensation)
        if not isinstance(self.sync_mode, str) or self.sync_mode not in SYNC_MODES:
            raise GainError(f"sync_mode = {self.sync_mode!r}: must be one of {sorted(SYNC_MODES)}")

    def vector(self) -> np.ndarray:
        """The float64[NG] vector the kernel reads."""
        g = np.zeros(NG)
        g[KP], g[KI], g[BETA_F] = self.kp, self.ki, self.beta_f
        g[KA0], g[KA1], g[BETA_F1] = self.k_a0, self.k_a1, self.beta_f1
        g[SYNC_KP], g[SYNC_KI] = self.sync_kp, self.sync_ki
        g[COMP_ON] = 1.0 if self.compensation else 0.0
        g[SYNC_MODE] = SYNC_MODES[self.sync_mode]
        return g

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Gains":
        if not isinstance(d, dict):
            raise GainError(f"gains: expected an object of named gains, got {type(d).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise GainError(f"unknown gain(s) {sorted(unknown)}; known: {sorted(known)}")
        return cls(**d)


def corner_hz(beta: float, ts: float) -> float:
    """Corner frequency of (1−β)/(1−βz⁻¹): ln(1/β)/(2π Ts) Hz (ch. 6.3.2)."""
    return math.inf if beta == 0 else math.log(1.0 / beta) / (2.0 * math.pi * ts)


@dataclass
class GainSchedule:
    """Gains that change during an episode: ``starts[j]`` is the first tick of ``gains[j]``."""

    starts: Sequence[int]
    gains: Sequence[Gains]

    def arrays(self, n_ticks: int) -> tuple[np.ndarray, np.ndarray]:
        st = np.asarray(self.starts, dtype=np.int64)
        if st.size == 0 or st[0] != 0 or np.any(np.diff(st) <= 0) or st[-1] >= max(n_ticks, 1):
            raise GainError(f"schedule starts {list(st)}: must begin at 0, increase, and stay below {n_ticks}")
        if len(self.gains) != st.size:
            raise GainError(f"schedule has {st.size} starts but {len(self.gains)} gain sets")
        return st, np.stack([g.vector() for g in self.gains])

    @classmethod
    def constant(cls, gains: Gains) -> "GainSchedule":
        return cls([0], [gains])
