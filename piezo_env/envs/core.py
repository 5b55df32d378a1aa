"""Configuration, action mapping, reference distribution and observation layout of the
piezo-stage envs (shared by the single and the vector env).

The step itself (actions → gains → the period's ticks → observation, reward, episode end) is
compiled: :mod:`piezo_env.envs.step_kernel`; the episodes' arrays are
:class:`~piezo_env.envs.episode.StageBatch`'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .. import references as R
from ..control.gains import (GAIN_BOUNDS, GAIN_INDEX, INNER_GAINS, Gains, GainError)
from ..errors import PiezoLabError

#: the longest episode [s]: 300 000 ticks at 5 kHz; an episode is one reference run, and the batch
#: holds its per-tick state for every stage
MAX_DURATION_S = 60.0
#: the largest sine amplitude A [µm]: the sine A + A sin(...) then spans 15 µm of the 16 µm travel (ch. 2.1)
MAX_AMPLITUDE_UM = 7.5
#: the highest reference frequency [Hz]: below the Nyquist frequency of the 5 kHz loop
MAX_FREQ_HZ = 2500.0


class EnvOptionError(PiezoLabError, ValueError):
    """An invalid ``reset(options=...)`` value; the message names the option and its unit."""


def _opt_number(options: dict, key: str, unit: str) -> float | None:
    if key not in options or options[key] is None:
        return None
    v = options[key]
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise EnvOptionError(f"reset options[{key!r}] = {v!r}: expected a number [{unit}]")
    try:
        v = float(v)
    except OverflowError:
        raise EnvOptionError(f"reset options[{key!r}]: too large [{unit}]") from None
    if not math.isfinite(v):
        raise EnvOptionError(f"reset options[{key!r}] = {v}: must be finite [{unit}]")
    return v


def check_options(options: dict, dist: dict) -> dict:
    """The reference options of ``reset(options=...)``, each checked on its own (whichever others are
    given): ``duration_s`` in (0, 60] s, ``amplitude_um`` in (0, 7.5] µm, ``frequency_hz`` in (0, 2500) Hz,
    ``warmup_s`` in [0, duration_s), ``noise_seed`` a non-negative integer. Returns the numbers (None = not
    given)."""
    out = {k: _opt_number(options, k, u) for k, u in
           (("duration_s", "s"), ("amplitude_um", "µm"), ("frequency_hz", "Hz"), ("warmup_s", "s"))}
    d = out["duration_s"]
    if d is not None and not 0 < d <= MAX_DURATION_S:
        raise EnvOptionError(f"reset options['duration_s'] = {d} s: must be in (0, {MAX_DURATION_S:g}] s "
                             f"(an episode holds at most {MAX_DURATION_S:g} s of 5 kHz ticks)")
    a = out["amplitude_um"]
    if a is not None and not 0 < a <= MAX_AMPLITUDE_UM:
        raise EnvOptionError(f"reset options['amplitude_um'] = {a} µm: must be in (0, {MAX_AMPLITUDE_UM:g}] µm "
                             "(the sine A + A sin(...) must stay inside the 16 µm travel)")
    f = out["frequency_hz"]
    if f is not None and not 0 < f < MAX_FREQ_HZ:
        raise EnvOptionError(f"reset options['frequency_hz'] = {f} Hz: must be in (0, {MAX_FREQ_HZ:g}) Hz (Nyquist)")
    w = out["warmup_s"]
    dur = d if d is not None else dist["duration_s"]
    if w is not None and not 0 <= w < dur:
        raise EnvOptionError(f"reset options['warmup_s'] = {w} s: must be in [0, duration_s = {dur:g}) s")
    if "reference" in options and options["reference"] is not None and (f is not None or a is not None):
        raise EnvOptionError("reset options: give either 'reference' or 'frequency_hz'/'amplitude_um', not both")
    seed = options.get("noise_seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**63):
        raise EnvOptionError(f"reset options['noise_seed'] = {seed!r}: expected an integer in [0, 2**63)")
    return out

#: gain name -> (index in the gain vector, default range (lo, hi), unit): the one box of
#: ``control.gains.GAIN_BOUNDS`` (the optimisers search the same one)
GAIN_SPECS = {name: (GAIN_INDEX[name], (b[0], b[1]), b[3]) for name, b in GAIN_BOUNDS.items()}
DEFAULT_ACTION_GAINS = INNER_GAINS

#: default reference distribution (each key may be overridden with ``reference_dist={...}``)
DEFAULT_REFERENCE_DIST = {
    "freq_hz": (10.0, 200.0),      # log-uniform [Hz]
    "amplitude_um": (0.6, 1.8),    # uniform; sine = A + A sin(2πft − π/2) µm, stair height 2A µm
    "stair_prob": 0.1,             # probability of a stair episode
    "duration_s": 0.5,             # episode length [s]
    "warmup_s": 0.02,              # unscored start of a sine [s]
}

# ---- observation layout (fixed part; the normalised gains follow) ----
OBS_FIXED = (
    # name, min, max, unit / meaning
    ("freq", -1.0, 2.0, "log10(f / 10 Hz) / log10(20): 0 at 10 Hz, 1 at 200 Hz; −1 for the stair"),
    ("is_stair", 0.0, 1.0, "1 if the reference is a stair"),
    ("amplitude_um", 0.0, 8.0, "sine amplitude A [µm] (stair: half its height)"),
    ("std_a", 0.0, 8.0, "log10(1 + error std of path A / nm), last period"),
    ("std_b", 0.0, 8.0, "log10(1 + error std of path B / nm), last period"),
    ("maxabs_a", 0.0, 8.0, "log10(1 + max |error A| / nm), last period"),
    ("maxabs_b", 0.0, 8.0, "log10(1 + max |error B| / nm), last period"),
    ("sync_std", 0.0, 8.0, "log10(1 + std of y0 − y1 / nm), last period"),
    ("sync_maxabs", 0.0, 8.0, "log10(1 + max |y0 − y1| / nm), last period"),
    ("u0_rms", 0.0, 10.0, "RMS DAQ command axis 0 [V], last period"),
    ("u1_rms", 0.0, 10.0, "RMS DAQ command axis 1 [V], last period"),
    ("amp_limit_frac", 0.0, 1.0, "fraction of actuator-ticks at the amplifier's range/slew limit, last period"),
    ("amp_limit_ema", 0.0, 1.0, "the same, exponentially averaged (τ = sat_tau_s)"),
    ("scored_frac", 0.0, 1.0, "fraction of the period's ticks that count (mask)"),
    ("progress", 0.0, 1.0, "ticks done / ticks of the reference"),
    ("integ_v", -10.0, 10.0, "outer PI integrator at the end of the period [V]"),
    ("sync_integ_v", -10.0, 10.0, "sync PI integrator at the end of the period [V]"),
    ("u_cmp0_v", -10.0, 10.0, "compensator output F1 state, axis 0 [V]"),
    ("u_cmp1_v", -10.0, 10.0, "compensator output F1 state, axis 1 [V]"),
    ("u_remain0_v", -20.0, 20.0, "observer eq. 6.2 / 10 at the end of the period, axis 0 [DAQ-side V] (noise-free state)"),
    ("u_remain1_v", -20.0, 20.0, "observer eq. 6.2 / 10 at the end of the period, axis 1 [DAQ-side V] (noise-free state)"),
)
N_OBS_FIXED = len(OBS_FIXED)
LOG_CAP = 8.0


@dataclass
class EnvConfig:
    """Validated configuration shared by the single and the vector env (see the env docstring)."""

    action_gains: tuple = DEFAULT_ACTION_GAINS
    gain_ranges: dict = field(default_factory=dict)
    base_gains: Gains = field(default_factory=Gains)
    decision_period: int | str = 100
    reference_dist: dict = field(default_factory=dict)
    reward_weights: dict = field(default_factory=dict)
    safety_penalty: float = 10.0
    sat_limit: float = 0.5
    sat_tau_s: float = 0.05

    def __post_init__(self):
        self.action_gains = tuple(self.action_gains)
        if not self.action_gains:
            raise ValueError("action_gains is empty: choose at least one of " + ", ".join(GAIN_SPECS))
        bad = [g for g in self.action_gains if g not in GAIN_SPECS]
        if bad or len(set(self.action_gains)) != len(self.action_gains):
            raise ValueError(f"action_gains {list(self.action_gains)}: unknown or repeated {bad}; known: {list(GAIN_SPECS)}")
        unknown = set(self.gain_ranges) - set(GAIN_SPECS)
        if unknown:
            raise ValueError(f"gain_ranges: unknown gain(s) {sorted(unknown)}; known: {list(GAIN_SPECS)}")
        self.ranges = {}
        for g in self.action_gains:
            lo, hi = (float(v) for v in self.gain_ranges.get(g, GAIN_SPECS[g][1]))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"gain_ranges[{g!r}] = ({lo}, {hi}): need finite lo < hi")
            if g.startswith("beta") and not (0.0 <= lo and hi < 1.0):
                raise ValueError(f"gain_ranges[{g!r}] = ({lo}, {hi}): a filter pole must stay in [0, 1) (eq. 6.10)")
            self.ranges[g] = (lo, hi)
        if not isinstance(self.base_gains, Gains):
            self.base_gains = Gains.from_dict(dict(self.base_gains))
        self.idx = np.array([GAIN_SPECS[g][0] for g in self.action_gains], np.int64)
        self.lo = np.array([self.ranges[g][0] for g in self.action_gains])
        self.hi = np.array([self.ranges[g][1] for g in self.action_gains])
        unknown = set(self.reference_dist) - set(DEFAULT_REFERENCE_DIST)
        if unknown:
            raise ValueError(f"reference_dist: unknown key(s) {sorted(unknown)}; known: {list(DEFAULT_REFERENCE_DIST)}")
        d = {**DEFAULT_REFERENCE_DIST, **self.reference_dist}
        f_lo, f_hi = (float(v) for v in d["freq_hz"])
        if not (0 < f_lo <= f_hi < 2500):
            raise ValueError(f"reference_dist freq_hz = ({f_lo}, {f_hi}): need 0 < lo <= hi < 2500 Hz (Nyquist)")
        a_lo, a_hi = (float(v) for v in d["amplitude_um"])
        if not (0 < a_lo <= a_hi <= 7.5):
            raise ValueError(f"reference_dist amplitude_um = ({a_lo}, {a_hi}): need 0 < lo <= hi <= 7.5 µm (travel 16 µm)")
        if not (0.0 <= float(d["stair_prob"]) <= 1.0):
            raise ValueError(f"reference_dist stair_prob = {d['stair_prob']}: must be in [0, 1]")
        if not (0 < float(d["duration_s"]) <= MAX_DURATION_S and 0 <= float(d["warmup_s"]) < float(d["duration_s"])):
            raise ValueError(f"reference_dist: need 0 < duration_s <= {MAX_DURATION_S:g} s and 0 <= warmup_s < duration_s, got {d}")
        self.dist = {"freq_hz": (f_lo, f_hi), "amplitude_um": (a_lo, a_hi), "stair_prob": float(d["stair_prob"]),
                     "duration_s": float(d["duration_s"]), "warmup_s": float(d["warmup_s"])}
        w = {"max": 1.0, "a": 0.25, "b": 0.25, "sync": 0.25, "effort": 0.001}
        unknown = set(self.reward_weights) - set(w)
        if unknown:
            raise ValueError(f"reward_weights: unknown key(s) {sorted(unknown)}; known: {list(w)}")
        w.update({k: float(v) for k, v in self.reward_weights.items()})
        if any(not (math.isfinite(v) and v >= 0) for v in w.values()):
            raise ValueError(f"reward_weights {w}: must be finite and >= 0")
        self.weights = w
        if self.decision_period != "episode":
            if isinstance(self.decision_period, bool) or not isinstance(self.decision_period, (int, np.integer)) \
                    or self.decision_period < 1:
                raise ValueError(f"decision_period = {self.decision_period!r}: an integer number of ticks >= 1 "
                                 "(1 tick = 0.2 ms) or 'episode' (the whole reference)")
            self.decision_period = int(self.decision_period)

    # -- actions <-> gains ------------------------------------------------
    def base_vector(self) -> np.ndarray:
        return self.base_gains.vector()

    def action_to_values(self, action: np.ndarray) -> np.ndarray:
        """Gain values [.., n_act] for actions in [-1, 1] (linear: −1 → lo, +1 → hi)."""
        return self.lo + (np.asarray(action, np.float64) + 1.0) * 0.5 * (self.hi - self.lo)

    def values_to_action(self, values: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`action_to_values` (float64; values outside the ranges map outside [-1, 1])."""
        return 2.0 * (np.asarray(values, np.float64) - self.lo) / (self.hi - self.lo) - 1.0

    def gains_to_action(self, gains: Gains) -> np.ndarray:
        v = gains.vector()[self.idx]
        a = self.values_to_action(v)
        out = [g for g, x in zip(self.action_gains, a) if not (-1.0 - 1e-12 <= x <= 1.0 + 1e-12)]
        if out:
            raise GainError(f"gain(s) {out} of {gains} lie outside the env's ranges "
                            f"{ {g: self.ranges[g] for g in out} }")
        return np.clip(a, -1.0, 1.0)

    def check_action(self, action, n: int | None) -> tuple[np.ndarray, np.ndarray]:
        """Validate a (batch of) action(s): NaN/inf raise ValueError; outside [-1, 1] is clipped.

        :returns: (clipped float64 actions, number of clipped components per stage).
        """
        a = np.asarray(action, dtype=np.float64)
        shape = (len(self.action_gains),) if n is None else (n, len(self.action_gains))
        if a.shape != shape:
            try:
                a = a.reshape(shape)
            except ValueError:
                raise ValueError(f"action has shape {np.shape(action)}, expected {shape} "
                                 f"(gains {list(self.action_gains)})") from None
        bad = ~np.isfinite(a)
        if bad.any():
            where = np.argwhere(bad)[0]
            raise ValueError(f"action contains NaN/inf at {tuple(int(i) for i in where)} "
                             f"(gain {self.action_gains[int(where[-1])]}): actions must be finite numbers in [-1, 1]")
        clipped = np.sum((a < -1.0) | (a > 1.0), axis=-1)
        return np.clip(a, -1.0, 1.0), clipped

    # -- references ---------------------------------------------------------
    def draw_reference(self, rng: np.random.Generator, options: dict | None = None) -> tuple[R.Reference, float, float]:
        """One episode's reference from the distribution: (reference, frequency [Hz] (0 = stair), amplitude [µm]).

        ``options`` (checked by :func:`check_options`) may fix ``duration_s``, ``amplitude_um`` and
        ``warmup_s`` of the drawn reference; the draws are the same with or without them."""
        d = dict(self.dist)
        o = check_options(options or {}, d)
        if o["duration_s"] is not None:
            d["duration_s"] = o["duration_s"]
        if o["warmup_s"] is not None:
            d["warmup_s"] = o["warmup_s"]
        elif d["warmup_s"] >= d["duration_s"]:
            d["warmup_s"] = 0.0
        if o["amplitude_um"] is not None:
            d["amplitude_um"] = (o["amplitude_um"], o["amplitude_um"])
        stair = rng.random() < d["stair_prob"]
        f_lo, f_hi = d["freq_hz"]
        f = float(math.exp(rng.uniform(math.log(f_lo), math.log(f_hi)))) if f_hi > f_lo else f_lo
        a_lo, a_hi = d["amplitude_um"]
        amp = float(rng.uniform(a_lo, a_hi)) if a_hi > a_lo else a_lo
        if stair:
            return stair_reference(amp, d["duration_s"]), 0.0, amp
        return R.sine(f, d["duration_s"], amp, amp, d["warmup_s"]), f, amp

    def fixed_reference(self, options: dict) -> tuple[R.Reference, float, float]:
        """The reference of ``reset(options=...)``: ``reference`` = a name (``by_name``) or a
        :class:`Reference`, or ``frequency_hz`` [Hz] with optional ``amplitude_um``."""
        d = self.dist
        o = check_options(options, d)
        ref = options.get("reference")
        dur = o["duration_s"] if o["duration_s"] is not None else d["duration_s"]
        if ref is None:
            f = o["frequency_hz"]
            amp = o["amplitude_um"] if o["amplitude_um"] is not None else 1.2
            w = o["warmup_s"] if o["warmup_s"] is not None else min(d["warmup_s"], 0.5 * dur)
            return R.sine(f, dur, amp, amp, w), f, amp
        if isinstance(ref, str):
            try:
                ref = R.by_name(ref, dur)
            except ValueError as e:
                raise EnvOptionError(f"options['reference'] = {ref!r}: {e}") from None
        if not isinstance(ref, R.Reference):
            raise EnvOptionError(f"options['reference'] = {ref!r}: a name such as 'sine30' or 'stair', or a Reference")
        if ref.name == "stair" or ref.name.startswith("stair"):
            amp = float(ref.meta.get("step_um", 0.4) * ref.meta.get("n_steps", 6) / 2)
            return ref, 0.0, amp
        return ref, float(ref.freq_hz), float(ref.meta.get("amplitude_um", (ref.values.max() - ref.values.min()) / 2))

    def draw_episode(self, rng: np.random.Generator, options: dict) -> tuple[R.Reference, float, float, int]:
        """An episode's reference and noise seed: (reference, frequency [Hz] (0 = stair), amplitude [µm],
        noise seed). The draw order is fixed (reference, then noise seed) so that a seed reproduces
        the episode; ``options`` may fix the reference (:meth:`fixed_reference`) and ``noise_seed``."""
        if options.get("reference") is not None or options.get("frequency_hz") is not None:
            ref, f, a = self.fixed_reference(options)
        else:
            ref, f, a = self.draw_reference(rng, options)
        seed = int(rng.integers(0, 2**63 - 1))
        if options.get("noise_seed") is not None:
            seed = int(options["noise_seed"])
        return ref, f, a, seed

    def period_ticks(self, ref_ticks: int) -> int:
        return ref_ticks if self.decision_period == "episode" else int(self.decision_period)

    # -- observation layout -------------------------------------------------
    @property
    def n_obs(self) -> int:
        return N_OBS_FIXED + len(self.action_gains)

    def obs_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if getattr(self, "_obs_bounds", None) is not None:
            return self._obs_bounds
        lo = np.array([o[1] for o in OBS_FIXED] + [-1.0] * len(self.action_gains), np.float32)
        hi = np.array([o[2] for o in OBS_FIXED] + [1.0] * len(self.action_gains), np.float32)
        self._obs_bounds = (lo, hi)
        return lo, hi


def stair_reference(amplitude_um: float, duration_s: float, fs: float = R.FS_DEFAULT) -> R.Reference:
    """The thesis stair (6 steps up and down, 0.1 s each) with height 2·amplitude, tiled or cut to ``duration_s``."""
    base = R.stair(step_um=2.0 * amplitude_um / 6.0)
    n = int(round(duration_s * fs))
    reps = -(-n // base.n)
    vals = np.tile(base.values, reps)[:n]
    mask = np.tile(base.mask, reps)[:n]
    return R.Reference("stair", vals, mask, "position", fs, 0.0, dict(base.meta))
