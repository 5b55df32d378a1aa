"""The thesis as a policy of the piezo-stage env: Table 7-1 looked up by the observed frequency.

:class:`ThesisPolicy` reads the reference frequency from the observation (index 0,
log10(f / 10 Hz) / log10(20); index 1 = stair flag), picks the Table 7-1 row the way
``piezo-lab simulate``/``evaluate`` do (the row nearest in log frequency; the stair uses
the 30 Hz row) and returns the action that encodes those gains under the env's action
mapping (``EnvConfig.gains_to_action``, the inverse of the env's linear map). Gains that are
not in the env's action keep the env's ``base_gains`` (thesis defaults), so for an exact
thesis run the env's base gains must be the thesis's outer PI, F(z) and sync mode (the
default ``Gains()``).

``mode="interpolate"`` instead interpolates K_A0, K_A1 and β1 linearly in log frequency
between the rows (clamped outside 30-100 Hz); the thesis itself gives only the three rows.

>>> import gymnasium as gym, piezo_env
>>> env = gym.make("piezo_env/PiezoStageBandit-v0")
>>> pol = ThesisPolicy(env)
>>> obs, _ = env.reset(options={"reference": "sine60", "duration_s": 1.0, "noise_seed": 0})
>>> action, _ = pol.predict(obs)
"""

from __future__ import annotations

import math

import numpy as np

from piezo_env.control.gains import Gains

from .thesis import BETA_F, OUTER_PI, SYNC_PI, TABLE_7_1, nearest_row_hz

_ROWS = sorted(TABLE_7_1)


def observed_frequency(obs) -> float:
    """Reference frequency [Hz] from an env observation; 0.0 for the stair."""
    o = np.asarray(obs, dtype=np.float64)
    if o[1] >= 0.5:
        return 0.0
    return 10.0 * 20.0 ** float(o[0])


def thesis_row(freq_hz: float, mode: str = "nearest") -> tuple[float, float, float]:
    """(β1, K_A0, K_A1) for a frequency [Hz] (0 = the stair → the 30 Hz row)."""
    if not math.isfinite(freq_hz) or freq_hz < 0:
        raise ValueError(f"freq_hz = {freq_hz}: need a finite frequency >= 0 Hz (0 = stair)")
    if freq_hz == 0:
        return TABLE_7_1[30.0]
    if mode == "nearest":
        return TABLE_7_1[nearest_row_hz(freq_hz)]
    if mode == "interpolate":
        x = math.log(min(max(freq_hz, _ROWS[0]), _ROWS[-1]))
        xs = [math.log(r) for r in _ROWS]
        rows = np.array([TABLE_7_1[r] for r in _ROWS])
        return tuple(float(np.interp(x, xs, rows[:, j])) for j in range(3))
    raise ValueError(f"mode = {mode!r}: 'nearest' or 'interpolate'")


def thesis_gains_at(freq_hz: float, mode: str = "nearest", sync_mode: str = "stage2") -> Gains:
    """The thesis's final configuration (lin + sync) at a frequency [Hz] (0 = stair)."""
    beta1, ka0, ka1 = thesis_row(freq_hz, mode)
    return Gains(OUTER_PI[0], OUTER_PI[1], BETA_F, ka0, ka1, beta1, SYNC_PI[0], SYNC_PI[1], True, sync_mode)


class ThesisPolicy:
    """Table 7-1 as a policy for ``PiezoStageEnv`` / ``PiezoStageVectorEnv``.

    :param env: the env (any wrapper; its ``unwrapped.cfg`` gives the action mapping).
    :param mode: ``"nearest"`` (the rule of ``piezo-lab evaluate``) or ``"interpolate"``.
    """

    def __init__(self, env, mode: str = "nearest"):
        self.cfg = env.unwrapped.cfg if hasattr(env, "unwrapped") else env.cfg
        thesis_row(30.0, mode)  # validates mode
        self.mode = mode

    def gains(self, obs) -> Gains:
        return thesis_gains_at(observed_frequency(obs), self.mode, self.cfg.base_gains.sync_mode)

    def __call__(self, obs) -> np.ndarray:
        """float64 action(s) for one observation [n_obs] or a batch [n, n_obs]."""
        o = np.asarray(obs)
        if o.ndim == 2:
            return np.stack([self.cfg.gains_to_action(self.gains(x)) for x in o])
        return self.cfg.gains_to_action(self.gains(o))

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3-style: ``(action, None)``."""
        return self(obs), None
