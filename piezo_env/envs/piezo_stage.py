"""Gymnasium environments of the dual-piezo stage: tune the thesis controller's gains.

:class:`PiezoStageEnv` (one stage) and :class:`PiezoStageVectorEnv` (n stages in one
batch-kernel call, registered as the ``vector_entry_point``). Both share
:class:`_Stages`, which holds the episodes and builds observations and rewards;
the simulation of one decision period is the env's :meth:`_advance`.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv

from ..control.gains import BETA_F, KI, KP, SYNC_KI, SYNC_KP, SYNC_MODE, SYNC_MODES, Gains
from .core import EnvOptionError
from .. import layout as L
from ..metrics import new_accumulators, summarize
from ..params import TwinParams
from ..simulator import Simulator
from .core import GAIN_SPECS, EnvConfig, merge_accumulators
from .episode import StageBatch

#: "sim": the numba twin, whole chunks in one kernel call (the default; the vector env's only one);
#: the others run the same controller tick by tick through piezo_env.hardware's real-time loop
#: and safety layer: "sim-realtime" (the twin paced at 5 kHz in this process), "emulator" (the
#: twin in a separate process behind a local socket, paced at 5 kHz), "nidaqmx" (an NI board).
BACKENDS = ("sim", "sim-realtime", "emulator", "nidaqmx")
_OPTION_KEYS = {"reference", "frequency_hz", "amplitude_um", "duration_s", "warmup_s", "noise_seed", "gains"}


def _check_backend(backend, vector: bool = False) -> None:
    if vector and backend != "sim":
        raise NotImplementedError(f"backend = {backend!r}: the native vector env runs the batch kernel only ('sim'); "
                                  "use gymnasium.make_vec(..., vectorization_mode='sync') over single envs for hardware")
    if backend not in BACKENDS:
        raise ValueError(f"backend = {backend!r}: must be one of {BACKENDS}")


class _RobustMargins:
    """``info["robust_margin"]``: the robust margin 1/‖T_I‖∞ of the gains in force, as
    :func:`piezo_env.stability.small_gain` computes it (``max_relative_uncertainty``, with
    ``with_margins=False``: the constraint of the Bayesian optimisation, ``piezo-lab stability``'s
    "largest certified hysteresis residue"); 0 for a nominally unstable loop, NaN for
    ``sync_mode="master_slave"`` (outside the linear analysis). The margin depends on Kp, Ki,
    β_f, Dp, Di and the sync mode only (K_A and β1 do not enter the linear loop), so each
    distinct set is computed once (~4 ms) and kept (up to ``maxsize`` sets per env).
    """

    _MODE_NAMES = {v: k for k, v in SYNC_MODES.items()}

    def __init__(self, sim: Simulator, maxsize: int = 4096):
        self.params = sim.params
        self.maxsize = maxsize
        self._cache: dict[tuple, float] = {}

    def __call__(self, gainvecs: np.ndarray) -> np.ndarray:
        """Margins float64[n] of gain vectors float64[n, NG]."""
        from ..stability import small_gain

        out = np.empty(len(gainvecs))
        for s, vec in enumerate(gainvecs):
            key = (float(vec[KP]), float(vec[KI]), float(vec[BETA_F]), float(vec[SYNC_KP]), float(vec[SYNC_KI]),
                   int(vec[SYNC_MODE]))
            m = self._cache.get(key)
            if m is None:
                mode = self._MODE_NAMES.get(key[5], "")
                if mode not in ("off", "stage2", "both"):
                    m = math.nan
                else:
                    g = Gains(kp=key[0], ki=key[1], beta_f=key[2], sync_kp=key[3], sync_ki=key[4], sync_mode=mode)
                    m = float(small_gain(g, self.params, with_margins=False)["max_relative_uncertainty"])
                if len(self._cache) >= self.maxsize:
                    self._cache.pop(next(iter(self._cache)))
                self._cache[key] = m
            out[s] = m
        return out


class _Stages:
    """Episodes of n stages: references, gains, safety state, observation and reward."""

    def __init__(self, sim: Simulator, cfg: EnvConfig, n: int):
        self.sim, self.cfg, self.n = sim, cfg, n
        self.batch = StageBatch(sim, n)
        self.freq = np.zeros(n)
        self.amp = np.zeros(n)
        self.ema = np.zeros(n)
        self.noise_seed = np.zeros(n, np.int64)
        self.names = [""] * n
        self.gainvec = np.repeat(cfg.base_vector()[None], n, axis=0)
        self.action = np.zeros((n, len(cfg.action_gains)))
        self.episode_m = new_accumulators(n)
        self.period = np.zeros(n, np.int64)
        self.obs_p = (sim.P[L.P_OBS_CP], sim.P[L.P_OBS_CE], sim.P[L.P_OBS_TEM])

    def start(self, s: int, rng: np.random.Generator, options: dict | None) -> None:
        options = dict(options or {})
        unknown = set(options) - _OPTION_KEYS
        if unknown:
            raise EnvOptionError(f"reset options: unknown key(s) {sorted(unknown)}; known: {sorted(_OPTION_KEYS)}")
        # draw order is fixed (reference, then noise seed) so that a seed reproduces the episode
        if options.get("reference") is not None or options.get("frequency_hz") is not None:
            ref, f, a = self.cfg.fixed_reference(options)
        else:
            ref, f, a = self.cfg.draw_reference(rng, options)
        seed = int(rng.integers(0, 2**63 - 1))
        if options.get("noise_seed") is not None:
            seed = int(options["noise_seed"])
        self.batch.start(s, ref, seed)
        self.freq[s], self.amp[s], self.noise_seed[s], self.names[s] = f, a, seed, ref.name
        self.ema[s] = 0.0
        self.period[s] = self.cfg.period_ticks(ref.n)
        g = options.get("gains", self.cfg.base_gains)
        if g is None:
            g = self.cfg.base_gains
        if not isinstance(g, (Gains, dict)):
            raise EnvOptionError(f"reset options['gains'] = {g!r}: expected a Gains or a dict of gains")
        g = g if isinstance(g, Gains) else Gains.from_dict(dict(g))
        self.gainvec[s] = g.vector()
        self.action[s] = np.clip(self.cfg.values_to_action(self.gainvec[s, self.cfg.idx]), -1.0, 1.0)
        self.episode_m[s] = new_accumulators(1)[0]

    def first_obs(self, idx) -> np.ndarray:
        b = self.batch
        m0 = new_accumulators(len(idx))
        return self.cfg.observe(m0, np.zeros(len(idx)), self.freq[idx], self.amp[idx], self.ema[idx],
                                np.zeros(len(idx)), b.cs[idx], b.fs[idx], self.obs_p, self.action[idx])

    def apply(self, actions: np.ndarray) -> np.ndarray:
        """Clip-check actions [n, n_act] and write them into the gain vectors; returns clipped counts."""
        a, clipped = self.cfg.check_action(actions, self.n)
        self.action[:] = a
        self.gainvec[:, self.cfg.idx] = self.cfg.action_to_values(a)
        return clipped

    def finish_chunk(self, m: np.ndarray, ticks: np.ndarray):
        """Observation, reward, terminated, truncated and termination reasons after a chunk."""
        cfg, b = self.cfg, self.batch
        merge_accumulators(self.episode_m, m)
        frac = np.where(ticks > 0, m[:, L.M_AMP_HIT] / (2.0 * np.maximum(ticks, 1)), 0.0)
        a = np.exp(-ticks * self.sim.ts / cfg.sat_tau_s)
        self.ema = a * self.ema + (1.0 - a) * frac
        diverged = m[:, L.M_STATUS] != L.STATUS_OK
        travel = m[:, L.M_TRAVEL] > 0
        saturated = self.ema > cfg.sat_limit
        safety = diverged | travel | saturated
        ended = (b.remaining() <= 0) & ~safety
        # a whole-reference decision (the bandit) is the task's only step: its end is a true end
        bandit = self.period >= b.length
        terminated = safety | (ended & bandit)
        truncated = ended & ~bandit
        progress = b.pos / np.maximum(b.length, 1)
        obs = cfg.observe(m, ticks, self.freq, self.amp, self.ema, progress, b.cs, b.fs, self.obs_p, self.action)
        reward = cfg.reward(obs, m[:, L.M_N] > 0, safety)
        reasons = np.where(diverged, "diverged", np.where(travel, "travel_limit", np.where(
            saturated, "amplifier_saturation", np.where(ended, "reference_end", ""))))
        return obs, reward, terminated, truncated, reasons


def _spaces(cfg: EnvConfig):
    lo, hi = cfg.obs_bounds()
    return (spaces.Box(-1.0, 1.0, (len(cfg.action_gains),), np.float32), spaces.Box(lo, hi, dtype=np.float32))


class PiezoStageEnv(gym.Env):
    r"""The dual-piezo stage as a Gymnasium env: the action is the thesis controller's gains.

    The sections follow Gymnasium's env documentation (description, action and observation
    spaces, rewards, starting state, episode end, arguments, version history), in reST.

    .. rubric:: Description

    The dual-actuator piezo stage of Xu Guanghao's thesis (twin: `piezo_env.Simulator`) tracks a
    reference with the thesis controller at 5 kHz (outer PI with F(z), Preisach-based hysteresis
    linearization K_A·Prsh_diff → F1(z), cross-coupled sync PI). The agent sets the controller's
    gains once per decision period; the twin then runs that period in the numba kernel. With
    `decision_period="episode"` it is a contextual bandit (one set of gains per reference: gain
    tuning); with 1 tick it schedules the gains at 5 kHz.

    .. rubric:: Action Space

    `Box(-1, 1, (n_act,), float32)`, mapped linearly inside the env: −1 → lo, +1 → hi.
    Default `action_gains = ("k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki")`, in the one gain
    box `piezo_env.control.gains.GAIN_BOUNDS`:

    =====  =======  =================  ====  =====  =============  ==========================
    index  gain     thesis name        lo    hi     unit           Table 7-1 / thesis values
    =====  =======  =================  ====  =====  =============  ==========================
    0      k_a0     K_A axis 0         2.0   100.0  1              13.6, 8.5, 6.1
    1      k_a1     K_A axis 1         2.0   100.0  1              13.5, 8.3, 5.8
    2      beta_f1  β1, pole of F1(z)  0.5   0.995  1              0.963, 0.9518, 0.8
    3      sync_kp  Dp                 0.0   1.2    V/µm           0.21
    4      sync_ki  Di                 0.0   0.4    V/µm per tick  0.02
    =====  =======  =================  ====  =====  =============  ==========================

    (the box of the Bayesian optimisation, `tuners/bo.py`; there K_A is searched in log scale,
    here the map is linear for every gain)

    Optional (add to `action_gains`): `kp` [0.4, 1.5] V/µm (0.9), `ki` [0.15, 0.35] V/µm per
    tick (0.215), `beta_f` [0.6, 0.9] (0.8). Ranges can be changed with `gain_ranges`.
    Gains not in the action stay at `base_gains` (default `Gains()`: the thesis's outer PI,
    F(z), the 30 Hz row, sync (0.21, 0.02), `sync_mode="stage2"`).

    Bad actions: NaN or ±inf → `ValueError` naming the component. Components outside
    [-1, 1] are **clipped** and counted in `info["action_clipped"]`.

    .. rubric:: Observation Space

    `Box(low, high, (21 + n_act,), float32)`; values are clipped into the bounds. Statistics are
    over the scored ticks of the last decision period (all 0 after `reset`).

    .. list-table::
       :header-rows: 1

       * - index
         - meaning
         - min
         - max
         - unit
       * - 0
         - reference frequency: log10(f / 10 Hz) / log10(20) (0 at 10 Hz, 1 at 200 Hz); −1 for the stair
         - −1
         - 2
         - 1
       * - 1
         - 1 if the reference is a stair
         - 0
         - 1
         - 1
       * - 2
         - amplitude A of the sine `A + A sin(2πft − π/2)` (stair: half its height)
         - 0
         - 8
         - µm
       * - 3, 4
         - log10(1 + error std / 1 nm), path A (centre, y0), path B (edge, y1)
         - 0
         - 8
         - log10 nm
       * - 5, 6
         - log10(1 + max abs error / 1 nm), path A, B
         - 0
         - 8
         - log10 nm
       * - 7
         - log10(1 + std of y0 − y1 / 1 nm) (sync error)
         - 0
         - 8
         - log10 nm
       * - 8
         - log10(1 + max abs y0 − y1 / 1 nm)
         - 0
         - 8
         - log10 nm
       * - 9, 10
         - RMS DAQ command u0, u1
         - 0
         - 10
         - V
       * - 11
         - fraction of actuator-ticks at the amplifier range or slew limit
         - 0
         - 1
         - 1
       * - 12
         - the same, exponentially averaged over τ = `sat_tau_s`
         - 0
         - 1
         - 1
       * - 13
         - fraction of the period's ticks that are scored (reference mask)
         - 0
         - 1
         - 1
       * - 14
         - progress: ticks done / ticks of the reference
         - 0
         - 1
         - 1
       * - 15
         - outer PI integrator at the end of the period
         - −10
         - 10
         - V
       * - 16
         - sync PI integrator at the end of the period
         - −10
         - 10
         - V
       * - 17, 18
         - compensator F1 output state, axis 0, 1
         - −10
         - 10
         - V
       * - 19, 20
         - observer eq. 6.2 (u_remain / 10) at the end of the period, axis 0, 1 (noise-free state)
         - −20
         - 20
         - V (DAQ side)
       * - 21…
         - the current gains as actions (their normalised value in [−1, 1])
         - −1
         - 1
         - 1

    .. rubric:: Rewards

    Per decision period, with e = log10(1 + x / 1 nm) of the period's statistics:
    `r = −(w_max·max(e_A, e_B) + w_a·e_A + w_b·e_B + w_sync·e_sync) − w_effort·(u0_rms² + u1_rms²)/V²`
    with e_A = e(error std A), e_B = e(error std B), e_sync = e(sync std) (obs[3], obs[4], obs[7]);
    default `reward_weights` `max = 1, a = b = 0.25, sync = 0.25, effort = 0.001` (the max makes
    both paths count, as the Bayesian optimisation's cost does); the error terms are 0 for a
    period without scored ticks; `−safety_penalty` (default 10) more on a safety end.

    .. rubric:: Starting State

    The stage at rest (all states 0, Preisach memories wiped), the gains `base_gains`
    (or `options["gains"]`), the reference drawn from `reference_dist` with `self.np_random`:
    with probability `stair_prob` (0.1) the thesis stair (height 2A, tiled to the duration),
    else a sine with f log-uniform in `freq_hz` (10–200 Hz) and A uniform in `amplitude_um`
    (0.6–1.8 µm), `duration_s` 0.5 s, the first `warmup_s` (0.02 s) unscored. The measurement
    noise is seeded from `self.np_random` (or `options["noise_seed"]`, the `Simulator.noise` seed).

    `reset(options=...)` keys: `reference` (a name for `references.by_name`, e.g. `"sine30"`,
    `"stair"`, or a `Reference`), `frequency_hz` / `amplitude_um` / `warmup_s` (a sine),
    `duration_s`, `noise_seed`, `gains` (`Gains` or dict). Unknown keys raise `ValueError`.

    .. rubric:: Episode End

    * Termination (safety): the kernel reports divergence (`metrics["diverged"]`), any
      travel-limit hit (`|y| > 16 µm`), or sustained amplifier saturation (the averaged
      fraction of obs[12] above `sat_limit` = 0.5). `info["termination"]` names the reason.
    * With `decision_period="episode"` (the bandit) the one step ends the task: `terminated`
      (`info["termination"] = "reference_end"`, no safety penalty), so that no value is
      bootstrapped past it.
    * Truncation: at the end of the reference for shorter decision periods
      (`info["termination"] = "reference_end"`), and by `TimeLimit` (`max_episode_steps` of the
      registered id: the reference's duration over the decision period).

    .. rubric:: Arguments

    .. code-block:: python

        gymnasium.make("piezo_env/PiezoStage-v0", render_mode=None, params=None, decision_period=100,
                       action_gains=("k_a0", "k_a1", "beta_f1", "sync_kp", "sync_ki"), gain_ranges=None,
                       base_gains=None, reference_dist=None, reward_weights=None, safety_penalty=10.0,
                       sat_limit=0.5, sat_tau_s=0.05, backend="sim", robust_margin=True)

    * `params`: `TwinParams` (or a path to a TOML/JSON file) of the twin; default the calibrated twin.
    * `decision_period`: ticks per step (1 tick = 0.2 ms; default 100 = 20 ms) or `"episode"`.
    * `reference_dist`: overrides of `freq_hz`, `amplitude_um`, `stair_prob`, `duration_s`, `warmup_s`.
    * `render_mode="rgb_array"`: `render()` returns the tracking plot of the episode so far
      (reference, both laser paths, both errors in nm), matplotlib Agg imported lazily;
      only then are signals recorded.
    * `backend`: `"sim"` (default, the batch kernel), `"sim-realtime"`, `"emulator"` (the twin in
      another process, paced at 5 kHz over a local socket) or `"nidaqmx"` (an NI board): the
      same controller through `piezo_env.hardware`'s real-time loop and safety layer. A
      real-time episode takes its real duration. The vector env supports `"sim"` only.
    * `backend_options`: keyword options of that backend (`piezo_env.hardware.make_backend`),
      e.g. `{"mode": "wait"}` for a deterministic emulator, NI channel names.
    * `robust_margin`: put the robust margin of the gains in force into `info` (default True;
      ~4 ms for each new set of Kp, Ki, β_f, Dp, Di, so an agent that moves Dp/Di every step
      pays that per step: False leaves the key out).

    `info` (a fresh dict every step): `metrics` (the `piezo_env.metrics.summarize` dict of the
    period; statistics are `None` instead of NaN for a period without scored ticks), `episode_metrics` (of the episode so far, at its end), `gains` (dict), `action_clipped`,
    `tick`, `reference`, `frequency_hz`, `amplitude_um`, `noise_seed`, `termination`, and
    `robust_margin`: 1/‖T_I‖∞ of the gains in force (after `reset`: the starting gains; after a
    step: the gains of that period), the small-gain margin of `piezo_env.stability.small_gain`
    (`max_relative_uncertainty`; > 0 certifies robust stability against that relative
    hysteresis residue, 0 for a nominally unstable loop), the quantity the tuners constrain
    (`--min-margin`), exposed as safe-RL envs expose their constraints.

    .. rubric:: Version History

    * v0: initial version.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, render_mode: str | None = None, *, params: TwinParams | str | None = None,
                 decision_period: int | str = 100, action_gains=None, gain_ranges: dict | None = None,
                 base_gains: Gains | dict | None = None, reference_dist: dict | None = None,
                 reward_weights: dict | None = None, safety_penalty: float = 10.0, sat_limit: float = 0.5,
                 sat_tau_s: float = 0.05, backend: str = "sim", backend_options: dict | None = None,
                 robust_margin: bool = True):
        _check_backend(backend)
        self.backend = backend if isinstance(backend, str) else "custom"
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode = {render_mode!r}: supported {self.metadata['render_modes']} or None")
        self.render_mode = render_mode
        self.cfg = _make_config(decision_period, action_gains, gain_ranges, base_gains, reference_dist,
                                reward_weights, safety_penalty, sat_limit, sat_tau_s)
        self.sim = _make_sim(params)
        self.action_space, self.observation_space = _spaces(self.cfg)
        self._st = _Stages(self.sim, self.cfg, 1)
        self._margins = _RobustMargins(self.sim) if robust_margin else None
        self._started = False
        self._signals: list[np.ndarray] = []
        self._hw = self._session = None
        if self.backend != "sim":
            from ..hardware import make_backend

            # one backend for the env's lifetime (an emulator takes ~1 s to start), a session per episode
            opts = {} if self.backend == "nidaqmx" else {"sim": self.sim}
            self._hw = make_backend(self.backend, **opts, **dict(backend_options or {}))

    # -- the backend step -----------------------------------------------
    def _advance(self, gains: np.ndarray, n_ticks: int, record: bool):
        """Advance the stage ``n_ticks`` ticks with the gain vector(s) float64[1, NG].

        ``"sim"``: one call of the batch kernel. Other backends: the real-time session runs
        the same controller tick by tick behind the safety layer; a safety stop (an unstable
        gain set included, refused before it reaches the actuator) comes back as a diverged
        accumulator row, so the episode terminates.

        :returns: (chunk accumulators float64[1, NM], ticks advanced int64[1],
            signals float64[1, n_ticks, NSIG] or None).
        """
        if self._session is None:
            return self._st.batch.advance(gains, n_ticks, record)
        b = self._st.batch
        ref, k = b.refs[0], int(b.pos[0])
        q = int(min(n_ticks, ref.n - k))
        m, ticks, sig = self._session.advance_kernel(gains[0], ref.values[k:k + q], ref.mask[k:k + q], record)
        b.pos[0] += q
        return m, ticks, sig

    # -- gymnasium API -------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._st.start(0, self.np_random, options)
        if self._hw is not None:
            from ..hardware.realtime import open_session

            if self._session is not None:
                self._session.close()
            self._session = open_session(self._hw, sim=self.sim, gains=self.cfg.base_gains,
                                         seed=int(self._st.noise_seed[0]))
        self._started = True
        self._signals = []
        return self._st.first_obs([0])[0], self._info(None, 0, "")

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        st = self._st
        self.cfg.check_action(action, None)  # validate first: errors name the single env's shape
        clipped = st.apply(np.asarray(action, np.float64).reshape(1, -1))
        record = self.render_mode == "rgb_array"
        m, ticks, sig = self._advance(st.gainvec, int(st.period[0]), record)
        if record:
            self._signals.append(sig[0, :int(ticks[0])])
        obs, rew, term, trunc, why = st.finish_chunk(m, ticks)
        done = bool(term[0] or trunc[0])
        if done:
            self._started = False
        info = self._info(m[0], int(clipped[0]), str(why[0]))
        if done:
            info["episode_metrics"] = _metrics(st.episode_m[0])
        return obs[0], float(rew[0]), bool(term[0]), bool(trunc[0]), info

    def _info(self, m, clipped: int, why: str) -> dict:
        st = self._st
        if getattr(self, "_base_dict", None) is None:
            self._base_dict = self.cfg.base_gains.as_dict()
        g = dict(self._base_dict)
        vec = st.gainvec[0]
        for name, (i, _, _) in GAIN_SPECS.items():
            g[name] = float(vec[i])
        info = {"metrics": _metrics(m) if m is not None else None, "gains": g, "action_clipped": clipped,
                "tick": int(st.batch.pos[0]), "reference": st.names[0], "frequency_hz": float(st.freq[0]),
                "amplitude_um": float(st.amp[0]), "noise_seed": int(st.noise_seed[0]),
                "termination": why or None}
        if self._margins is not None:
            info["robust_margin"] = float(self._margins(st.gainvec[:1])[0])
        return info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return _render_tracking(self._signals, self.sim.ts, self._st.names[0])

    def close(self):
        """Ends a running hardware session (outputs ramped to 0 V) and releases the backend; safe twice."""
        self._signals = []
        if getattr(self, "_session", None) is not None:
            self._session.close()
            self._session = None
        if getattr(self, "_hw", None) is not None:
            self._hw.close()
            self._hw = None


def _nan_to_none(x):
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    if isinstance(x, float) and x != x:
        return None
    return x


def _metrics(m: np.ndarray) -> dict:
    """``summarize`` with NaN (a period without scored ticks) as None, so that infos compare equal."""
    return _nan_to_none(summarize(m))


def _make_config(decision_period, action_gains, gain_ranges, base_gains, reference_dist, reward_weights,
                 safety_penalty, sat_limit, sat_tau_s) -> EnvConfig:
    from .core import DEFAULT_ACTION_GAINS

    return EnvConfig(action_gains=tuple(action_gains) if action_gains is not None else DEFAULT_ACTION_GAINS,
                     gain_ranges=dict(gain_ranges or {}), base_gains=base_gains if base_gains is not None else Gains(),
                     decision_period=decision_period, reference_dist=dict(reference_dist or {}),
                     reward_weights=dict(reward_weights or {}), safety_penalty=float(safety_penalty),
                     sat_limit=float(sat_limit), sat_tau_s=float(sat_tau_s))


def _make_sim(params) -> Simulator:
    if params is None or isinstance(params, TwinParams):
        return Simulator(params)
    return Simulator(TwinParams.load(params))


def _render_tracking(chunks: list[np.ndarray], ts: float, name: str) -> np.ndarray:
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:  # pragma: no cover
        raise gym.error.DependencyNotInstalled("render_mode='rgb_array' needs matplotlib: pip install 'piezo-lab[plots]'") from e
    sig = np.concatenate(chunks, axis=0) if chunks else np.zeros((0, L.NSIG))
    t = np.arange(sig.shape[0]) * ts * 1e3
    fig = Figure(figsize=(6.4, 4.0), dpi=80)
    canvas = FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    S = L.SIG
    if sig.shape[0]:
        ax1.plot(t, sig[:, S["r"]], "k", lw=1, label="r")
        ax1.plot(t, sig[:, S["y0_meas"]], lw=0.8, label="y0 (A)")
        ax1.plot(t, sig[:, S["y1_meas"]], lw=0.8, label="y1 (B)")
        ax2.plot(t, 1e3 * (sig[:, S["r"]] - sig[:, S["y0_meas"]]), lw=0.8, label="e A")
        ax2.plot(t, 1e3 * (sig[:, S["r"]] - sig[:, S["y1_meas"]]), lw=0.8, label="e B")
        ax1.legend(loc="upper right", fontsize=7)
        ax2.legend(loc="upper right", fontsize=7)
    ax1.set_ylabel("position [µm]")
    ax1.set_title(f"tracking, {name}")
    ax2.set_ylabel("error [nm]")
    ax2.set_xlabel("t [ms]")
    fig.tight_layout()
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[:, :, :3].copy()
    return img


class PiezoStageVectorEnv(VectorEnv):
    """``num_envs`` stages of :class:`PiezoStageEnv` advanced in one batch-kernel call per step.

    Same arguments, spaces (batched), observation and reward as :class:`PiezoStageEnv`, plus
    ``num_envs`` and ``max_episode_steps`` (truncation, as ``TimeLimit`` does for the single
    env). Autoreset is ``AutoresetMode.SAME_STEP``: a stage that ends is reset within the same
    ``step``; its last observation is in ``info["final_obs"]`` and its info in
    ``info["final_info"]`` (masks ``info["_final_obs"]``, ``info["_final_info"]``), while its
    entries of ``info`` are those of its reset. ``reset(seed=s)`` seeds stage i with
    ``s + i``, so stage i reproduces ``PiezoStageEnv`` reset with seed ``s + i`` bit for bit.

    ``info`` (from ``reset`` and from ``step``, the same keys) holds arrays [num_envs], each with
    its boolean mask ``_key`` (Gymnasium's vector convention; every stage has every key, so the
    masks are all True): ``error_std_nm_a``, ``error_std_nm_b``, ``sync_std_nm`` [nm],
    ``effort_rms_v_u0``, ``effort_rms_v_u1`` [V] (NaN for a period without scored ticks, and
    after ``reset``), ``amplifier_limit``, ``diverged``, ``action_clipped``, ``frequency_hz``
    [Hz], ``amplitude_um`` [µm], ``noise_seed``, ``tick``, ``reference``, ``termination`` (""
    while running) and ``robust_margin`` (as :class:`PiezoStageEnv`'s; left out with
    ``robust_margin=False``). ``final_info`` holds the same keys with masks True for the stages
    that ended. No rendering.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, *, max_episode_steps: int | None = None, render_mode: str | None = None,
                 params: TwinParams | str | None = None, decision_period: int | str = 100, action_gains=None,
                 gain_ranges: dict | None = None, base_gains: Gains | dict | None = None,
                 reference_dist: dict | None = None, reward_weights: dict | None = None,
                 safety_penalty: float = 10.0, sat_limit: float = 0.5, sat_tau_s: float = 0.05, backend: str = "sim",
                 robust_margin: bool = True):
        _check_backend(backend, vector=True)
        if render_mode is not None:
            raise ValueError("PiezoStageVectorEnv does not render; use PiezoStageEnv(render_mode='rgb_array')")
        if int(num_envs) < 1:
            raise ValueError(f"num_envs = {num_envs}: need >= 1")
        self.num_envs = int(num_envs)
        self.render_mode = None
        self.cfg = _make_config(decision_period, action_gains, gain_ranges, base_gains, reference_dist,
                                reward_weights, safety_penalty, sat_limit, sat_tau_s)
        self.sim = _make_sim(params)
        self.single_action_space, self.single_observation_space = _spaces(self.cfg)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.max_episode_steps = max_episode_steps
        self._st = _Stages(self.sim, self.cfg, self.num_envs)
        self._margins = _RobustMargins(self.sim) if robust_margin else None
        self._rngs = [seeding.np_random(None)[0] for _ in range(self.num_envs)]
        self._steps = np.zeros(self.num_envs, np.int64)
        self._started = False

    def _advance(self, gains: np.ndarray, n_ticks: int, record: bool):
        """Advance every stage ``n_ticks`` ticks with gains float64[n, NG] (see :meth:`PiezoStageEnv._advance`)."""
        return self._st.batch.advance(gains, n_ticks, record)

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        if seed is not None:
            seeds = list(seed) if isinstance(seed, (list, tuple)) else [int(seed) + i for i in range(self.num_envs)]
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        for s in range(self.num_envs):
            self._st.start(s, self._rngs[s], options)
        self._steps[:] = 0
        self._started = True
        n = self.num_envs
        info = self._info(new_accumulators(n), np.zeros(n, np.int64), np.full(n, "", dtype=object))
        return self._st.first_obs(np.arange(n)), info

    def _info(self, m: np.ndarray, clipped: np.ndarray, why: np.ndarray) -> dict[str, Any]:
        """The batched info of a period's accumulators, each key with its ``_key`` mask."""
        info = _batch_info(m, clipped, self._st)
        info["termination"] = why
        if self._margins is not None:
            info["robust_margin"] = self._margins(self._st.gainvec)
        return _with_masks(info, np.ones(self.num_envs, bool))

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        st = self._st
        clipped = st.apply(actions)
        period = int(st.period.max())
        m, ticks, _ = self._advance(st.gainvec, period, False)
        obs, rew, term, trunc, why = st.finish_chunk(m, ticks)
        self._steps += 1
        if self.max_episode_steps is not None:
            trunc = trunc | ((self._steps >= self.max_episode_steps) & ~term)
        info = self._info(m, clipped, why.astype(object))
        done = term | trunc
        if done.any():
            idx = np.flatnonzero(done)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in idx:
                final_obs[i] = obs[i].copy()
            info["final_info"] = _with_masks({k: v.copy() for k, v in info.items() if not k.startswith("_")}, done)
            info["_final_info"] = done.copy()
            info["final_obs"] = final_obs
            info["_final_obs"] = done.copy()
            for i in idx:
                st.start(int(i), self._rngs[i], None)
                self._steps[i] = 0
            obs[idx] = st.first_obs(idx)
            # same-step autoreset: the reset stages' entries are their reset info (Gymnasium's rule)
            fresh = self._info(new_accumulators(self.num_envs), np.zeros(self.num_envs, np.int64),
                               np.full(self.num_envs, "", dtype=object))
            for k, v in fresh.items():
                if not k.startswith("_"):
                    info[k][idx] = v[idx]
        return obs, rew.astype(np.float64), term, trunc, info

    def close_extras(self, **kwargs):
        pass


def _with_masks(info: dict, mask: np.ndarray) -> dict:
    """``info`` with a boolean mask ``_key`` (a copy of ``mask``) after each key."""
    out = {}
    for k, v in info.items():
        out[k] = v
        out[f"_{k}"] = mask.copy()
    return out


def _batch_info(m: np.ndarray, clipped: np.ndarray, st: _Stages) -> dict[str, Any]:
    n = np.maximum(m[:, L.M_N], 1.0)
    has = m[:, L.M_N] > 0

    def std(s, s2):
        mean = m[:, s] / n
        return np.where(has, 1e3 * np.sqrt(np.maximum(m[:, s2] / n - mean * mean, 0.0)), np.nan)

    return {
        "error_std_nm_a": std(L.M_SA, L.M_SA2),
        "error_std_nm_b": std(L.M_SB, L.M_SB2),
        "sync_std_nm": std(L.M_SS, L.M_SS2),
        "effort_rms_v_u0": np.where(has, np.sqrt(m[:, L.M_U0SQ] / n), np.nan),
        "effort_rms_v_u1": np.where(has, np.sqrt(m[:, L.M_U1SQ] / n), np.nan),
        "amplifier_limit": m[:, L.M_AMP_HIT].astype(np.int64),
        "diverged": m[:, L.M_STATUS] != L.STATUS_OK,
        "action_clipped": np.asarray(clipped, np.int64),
        "frequency_hz": st.freq.copy(),
        "amplitude_um": st.amp.copy(),
        "noise_seed": st.noise_seed.copy(),
        "tick": st.batch.pos.copy(),
        "reference": np.array(st.names, dtype=object),
    }
