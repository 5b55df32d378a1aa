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
from .core import GAIN_SPECS, EnvConfig
from .episode import StageBatch
from . import step_kernel as K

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


#: ``info["termination"]`` by termination code (``step_kernel.WHY``)
_WHY = np.array(K.WHY, dtype=object)
#: the gains of ``info["gains"]`` that an action can move, and their columns in the gain vector
_GAIN_NAMES = tuple(GAIN_SPECS)
_GAIN_COLS = np.array([GAIN_SPECS[g][0] for g in _GAIN_NAMES], np.int64)


class _Stages:
    """Episodes of n stages: references, gains, safety state, observation and reward.

    The step itself is one compiled call (:func:`~piezo_env.envs.step_kernel.env_step`); the
    per-stage numbers live in the arrays it reads and writes: ``I`` (the batch's integers),
    ``F`` (EMA, frequency, amplitude), ``C`` (the constants), ``gainvec``, ``action``, ``episode_m``.
    """

    def __init__(self, sim: Simulator, cfg: EnvConfig, n: int):
        self.sim, self.cfg, self.n = sim, cfg, n
        self.batch = StageBatch(sim, n)
        self.I = self.batch.I
        self.F = np.zeros((n, K.NF))
        self.noise_seed = np.zeros(n, np.int64)
        self.names = [""] * n
        self.gainvec = np.repeat(cfg.base_vector()[None], n, axis=0)
        self.action = np.zeros((n, len(cfg.action_gains)))
        self.episode_m = new_accumulators(n)
        #: the margin gains of each stage at its last step (NaN: compare as changed)
        self.mkey = np.full((n, K.MARGIN_COLS.size), np.nan)
        P, w = sim.P, cfg.weights
        self.C = np.array([sim.ts, cfg.sat_tau_s, cfg.sat_limit, cfg.safety_penalty, w["max"], w["a"], w["b"],
                           w["sync"], w["effort"], P[L.P_OBS_CP], P[L.P_OBS_CE], P[L.P_OBS_TEM], 0.0])
        self.OB = np.stack(cfg.obs_bounds()).astype(np.float32)          # observation box: lo, hi
        self.olo, self.ohi = self.OB[0], self.OB[1]
        self.AM = np.stack([cfg.idx.astype(np.float64), cfg.lo, cfg.hi])  # action j → gain column, lo, hi
        self.RS = np.full((1 + K.NS, n), np.nan)   # the last step's rewards and statistics
        #: episodes started so far (a cache of the episodes' constants compares it)
        self.started = 0
        self.n_done = self.n_changed = 0
        self._args_key = None
        self._obs_shape, self._rs_shape = (n, cfg.n_obs), (1 + K.NS, n)
        self._vi_shape, self._vb_shape = (K.NVI, n), (K.NVB, n)
        #: the single env's scratch for the vector info (the vector env allocates it per step)
        self._vi, self._vb = np.empty(self._vi_shape, np.int64), np.empty(self._vb_shape, bool)
        na = len(cfg.action_gains)
        self._shape1, self._shape_n = (na,), (n, na)
        self._pack()

    def _pack(self) -> None:
        """Move the persistent arrays of the step (this object's and the batch's) into the two buffers
        of the compiled step, ``FB`` float64 and ``IB`` int64 (``step_kernel.pack``); the attributes
        become views of them (same shapes and values; the batch's ``kb.P`` etc. too)."""
        b, kb = self.batch, self.batch.kb
        self.FB, views, flay = K.pack([self.action, self.gainvec, self.AM, self.mkey, kb.P, kb.B, kb.A, kb.hcoef,
                                       self.sim.htable, kb.ccoef, kb.ctable, b.seg_gains, kb.fs, kb.cs, kb.stk,
                                       kb.pre, kb.m, self.episode_m, self.F, self.C], np.float64)
        (self.action, self.gainvec, self.AM, self.mkey, kb.P, kb.B, kb.A, kb.hcoef, _, kb.ccoef, kb.ctable,
         b.seg_gains, kb.fs, kb.cs, kb.stk, kb.pre, kb.m, self.episode_m, self.F, self.C) = views
        self.IB, (kb.meta, b.I), ilay = K.pack([kb.meta, b.I], np.int64)
        self.I = b.I
        self._lay_fixed = np.concatenate([flay, ilay])

    freq = property(lambda self: self.F[:, K.F_FREQ], doc="float64[n] reference frequency [Hz] (0 = stair)")
    amp = property(lambda self: self.F[:, K.F_AMP], doc="float64[n] reference amplitude [µm]")
    ema = property(lambda self: self.F[:, K.F_EMA], doc="float64[n] averaged amplifier-limit fraction")
    period = property(lambda self: self.I[:, K.I_PERIOD], doc="int64[n] ticks of a decision period")
    S = property(lambda self: self.RS[1:], doc="float64[NS, n] the last period's statistics (``step_kernel.S_*``)")

    def start(self, s: int, rng: np.random.Generator, options: dict | None) -> None:
        options = dict(options or {})
        unknown = set(options) - _OPTION_KEYS
        if unknown:
            raise EnvOptionError(f"reset options: unknown key(s) {sorted(unknown)}; known: {sorted(_OPTION_KEYS)}")
        ref, f, a, seed = self.cfg.draw_episode(rng, options)
        g = options.get("gains", self.cfg.base_gains)
        if g is None:
            g = self.cfg.base_gains
        if not isinstance(g, (Gains, dict)):
            raise EnvOptionError(f"reset options['gains'] = {g!r}: expected a Gains or a dict of gains")
        g = g if isinstance(g, Gains) else Gains.from_dict(dict(g))
        self.batch.start(s, ref, seed)
        self.F[s, K.F_FREQ], self.F[s, K.F_AMP], self.F[s, K.F_EMA] = f, a, 0.0
        self.noise_seed[s], self.names[s] = seed, ref.name
        self.I[s, K.I_PERIOD] = self.cfg.period_ticks(ref.n)
        self.I[s, K.I_STEPS] = 0
        self.started += 1
        self.gainvec[s] = g.vector()
        self.action[s] = np.clip(self.cfg.values_to_action(self.gainvec[s, self.cfg.idx]), -1.0, 1.0)
        self.episode_m[s] = new_accumulators(1)[0]
        self.mkey[s] = np.nan

    def first_obs(self, idx) -> np.ndarray:
        """float32[len(idx), n_obs]: the observations of stages ``idx`` at the start of their episode."""
        b = self.batch
        obs = np.zeros((self.n, self.cfg.n_obs), np.float32)
        idx = np.asarray(idx, np.int64)
        K.first_obs(idx, self.episode_m, self.I, self.F, b.cs, b.fs, self.C, self.action, self.olo, self.ohi, obs)
        return obs[idx]

    def actions64(self, action, n: int | None) -> np.ndarray:
        """The action(s) as C-contiguous float64[n, n_act] (shape checked as ``EnvConfig.check_action``
        does; a float64 array is not copied when it is already C-contiguous)."""
        if type(action) is np.ndarray:
            a = action if action.dtype == np.float64 else action.astype(np.float64)
        else:
            a = np.asarray(action, np.float64)
        if a.shape != (self._shape1 if n is None else self._shape_n):
            self.cfg.check_action(action, n)   # raises, naming the shape
        if n is None:
            a = a[None]
        # a strided or Fortran-ordered array would compile another variant of the step
        return a if a.flags.c_contiguous else np.ascontiguousarray(a)

    def _kernel_args(self):
        """The compiled step and its persistent arguments (rebuilt when the batch reallocates its
        episode arrays): ``fn(a, LAY, FB, IB, EB, OB, MK, obs, RS, VI, VB)``."""
        b = self.batch
        if self._args_key != b.version:   # set_record and a longer episode reallocate (and count)
            self._args_key = b.version
            self._fn = K.env_step_any if (b.record or b.fx) else K.env_step
            lay = np.concatenate([self._lay_fixed, b.elay])
            # the compiled step makes its views without bounds checks: every slot inside its buffer
            sizes = [self.FB.size] * K.SL_META + [self.IB.size] * (K.SL_R - K.SL_META) + [b.EB.size] * (K.NSL - K.SL_R)
            if lay.shape != (K.NSL, 4) or np.any(lay[:, 0] + lay[:, 1:].prod(axis=1) > sizes) or np.any(lay < 0):
                raise AssertionError(f"packed step arguments: a slot outside its buffer ({lay.tolist()})")
            lay = lay.ravel()
            self._lay = np.concatenate([lay, [self.sim.hkind, int(b.record)]]).astype(np.int64)
        return self._fn, self._lay

    def step(self, action, n: int | None, record: bool = False, vi=None, vb=None):
        """Apply the actions and run one decision period of every stage on the twin (one compiled call).

        :param vi, vb: int64[NVI, n] and bool[NVB, n] that receive the vector info's integers and flags
            (``step_kernel.VI_*``, ``VB_*``; default: a scratch of this object).
        :returns: (observations float32[n, n_obs], ``RS`` float64[1 + NS, n]: the rewards ``RS[0]``, then
            the period's statistics ``S``); the period's accumulators are in ``batch.m``, the flags in ``I``.
        """
        a = self.actions64(action, n)
        b = self.batch
        if record != b.record:
            b.set_record(record)
        fn, lay = self._kernel_args() if self._args_key != b.version else (self._fn, self._lay)
        obs = np.empty(self._obs_shape, np.float32)
        self.RS = rs = np.empty(self._rs_shape)
        bad, self.n_done, self.n_changed = fn(a, lay, self.FB, self.IB, b.EB, self.OB, b.MK, obs, rs,
                                              self._vi if vi is None else vi, self._vb if vb is None else vb)
        if bad >= 0:
            self.cfg.check_action(a if n is not None else a[0], n)   # raises, naming the component
            raise AssertionError("unreachable: env_step refused a finite action")  # pragma: no cover
        return obs, rs

    def apply(self, action, n: int | None) -> None:
        """Check the actions and write them into the gain vectors (the real-time backends' step)."""
        a = self.actions64(action, n)
        if K.check_actions(a) >= 0:
            self.cfg.check_action(a if n is not None else a[0], n)
        K.apply_actions(a, self.action, self.gainvec, self.AM, self.I, self.mkey)

    def finish(self, m: np.ndarray, ticks: np.ndarray):
        """Observation and ``RS`` (as :meth:`step`) after a period a real-time backend ran (accumulators ``m``)."""
        b = self.batch
        b.kb.m[:] = m
        self.I[:, K.I_ADV] = ticks
        obs = np.empty(self._obs_shape, np.float32)
        self.RS = rs = np.empty(self._rs_shape)
        K.finish_batch(b.kb.m, self.episode_m, self.I, self.F, b.cs, b.fs, self.C, self.action, self.olo, self.ohi,
                       obs, rs[0], rs[1:])
        return obs, rs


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
                       sat_limit=0.5, sat_tau_s=0.05, backend="sim", robust_margin=True, period_info=True)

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
    * `period_info`: put the period's `metrics` and `gains` dicts into every step's `info`
      (default True). At `decision_period=1` they describe one tick and cost most of a step
      (~6 of ~16 µs): `PiezoStageScheduling-v0` registers False; `reset` and the episode's
      end still give them (`gains`, `episode_metrics`).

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
                 robust_margin: bool = True, period_info: bool = True):
        _check_backend(backend)
        self.period_info = bool(period_info)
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
        self._margin = self._base_dict = None
        if self.backend != "sim":
            from ..hardware import make_backend

            # compile (or load) the step's compiled parts before any session's clock runs: on scratch
            # stages, so that a first step does not stall a running sample clock
            scratch = _Stages(self.sim, self.cfg, 1)
            scratch.apply(np.zeros(len(self.cfg.action_gains)), None)
            scratch.finish(new_accumulators(1), np.zeros(1, np.int64))
            # one backend for the env's lifetime (an emulator takes ~1 s to start), a session per episode
            opts = {} if self.backend == "nidaqmx" else {"sim": self.sim}
            self._hw = make_backend(self.backend, **opts, **dict(backend_options or {}))

    # -- the step -----------------------------------------------------
    def _run(self, action):
        """Apply ``action`` and run one decision period: ``(obs float32[1, n_obs], RS float64[1 + NS, 1])``
        (the reward ``RS[0, 0]``).

        ``"sim"``: one compiled call (:func:`~piezo_env.envs.step_kernel.env_step`). Other backends:
        the real-time session runs the same controller tick by tick behind the safety layer; a
        safety stop (an unstable gain set included, refused before it reaches the actuator) comes
        back as a diverged accumulator row, so the episode terminates.
        """
        st = self._st
        record = self.render_mode == "rgb_array"
        if self._session is None:
            if not record:
                return st.step(action, None, False)
            start = int(st.I[0, K.I_POS])
            obs, rs = st.step(action, None, True)
            self._signals.append(st.batch.OUT[0, start:start + int(st.I[0, K.I_ADV])].copy())
            return obs, rs
        st.apply(action, None)
        b = st.batch
        ref, k = b.refs[0], int(b.pos[0])
        q = int(min(int(st.period[0]), ref.n - k))
        m, ticks, sig = self._session.advance_kernel(st.gainvec[0], ref.values[k:k + q], ref.mask[k:k + q], record)
        b.pos[0] += q
        if record:
            self._signals.append(sig[0, :int(ticks[0])])
        return st.finish(m, ticks)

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
        self._margin = None
        return self._st.first_obs([0])[0], self._info(None, 0, "")

    def step(self, action):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        st = self._st
        obs, rs = self._run(action)
        i = st.I[0].tolist()
        term, trunc = i[K.I_TERM], i[K.I_TRUNC]
        info = self._info(st.batch.kb.m[0] if self.period_info else None, i[K.I_CLIPPED], K.WHY[i[K.I_WHY]],
                          i[K.I_MCHG], i[K.I_POS])
        if term or trunc:
            self._started = False
            info["episode_metrics"] = _metrics(st.episode_m[0])
        return obs[0], rs.item(0), term != 0, trunc != 0, info

    def _info(self, m, clipped: int, why: str, margin_changed: bool = True, tick: int | None = None) -> dict:
        """The info of a step (``tick`` given; ``m`` the period's accumulators, None without
        ``period_info``) or of ``reset`` (``tick`` and ``m`` None: the episode's constants are read
        once, here; the base gains' dict is cached)."""
        st = self._st
        reset = tick is None
        if reset:
            self._static = {"reference": st.names[0], "frequency_hz": float(st.F[0, K.F_FREQ]),
                            "amplitude_um": float(st.F[0, K.F_AMP]), "noise_seed": int(st.noise_seed[0])}
            tick = int(st.I[0, K.I_POS])
        if self.period_info or reset:
            if self._base_dict is None or self._base_dict[0] is not self.cfg.base_gains:
                self._base_dict = (self.cfg.base_gains, self.cfg.base_gains.as_dict())
            g = dict(self._base_dict[1])
            g.update(zip(_GAIN_NAMES, st.gainvec[0, _GAIN_COLS].tolist()))
            info = {"metrics": None if m is None else _metrics(m), "gains": g, "action_clipped": clipped,
                    "tick": tick, **self._static, "termination": why or None}
        else:
            info = {"action_clipped": clipped, "tick": tick, **self._static, "termination": why or None}
        if self._margins is not None:
            if margin_changed or self._margin is None:
                self._margin = float(self._margins(st.gainvec[:1])[0])
            info["robust_margin"] = self._margin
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


def _metrics(m: np.ndarray) -> dict:
    """``piezo_env.metrics.summarize`` of one accumulator row, NaN as None (from the row's ``tolist()``:
    Python floats, the per-step info of a ``decision_period=1`` env)."""
    return summarize(m.tolist(), nan_as_none=True)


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
    that ended. The masks of ``info`` are one read-only array shared by all steps, ``reference``,
    ``frequency_hz``, ``amplitude_um`` and ``noise_seed`` are read-only arrays shared by the steps
    of an episode, and ``termination`` of a step where no stage ended is one read-only array of
    "" shared by such steps (copy them to change them); the other arrays are each step's own. ``period_info`` is accepted (the registered ids
    pass it) and has nothing to leave out: this ``info`` has no per-period dicts. No rendering.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, *, max_episode_steps: int | None = None, render_mode: str | None = None,
                 params: TwinParams | str | None = None, decision_period: int | str = 100, action_gains=None,
                 gain_ranges: dict | None = None, base_gains: Gains | dict | None = None,
                 reference_dist: dict | None = None, reward_weights: dict | None = None,
                 safety_penalty: float = 10.0, sat_limit: float = 0.5, sat_tau_s: float = 0.05, backend: str = "sim",
                 robust_margin: bool = True, period_info: bool = True):
        _check_backend(backend, vector=True)
        self.period_info = bool(period_info)   # the single env's option (its registered ids pass it); no dicts here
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
        if max_episode_steps is not None:
            if isinstance(max_episode_steps, bool) or not isinstance(max_episode_steps, (int, np.integer)) \
                    or max_episode_steps < 1:
                raise ValueError(f"max_episode_steps = {max_episode_steps!r}: an integer >= 1 or None")
            self._st.C[K.C_MAX_STEPS] = float(max_episode_steps)
        self._all = np.ones(self.num_envs, bool)
        self._all.flags.writeable = False
        self._no_why = np.full(self.num_envs, "", dtype=object)
        self._no_why.flags.writeable = False
        self._mval = None
        self._started = False

    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        if seed is not None:
            seeds = list(seed) if isinstance(seed, (list, tuple)) else [int(seed) + i for i in range(self.num_envs)]
            if len(seeds) != self.num_envs:
                raise ValueError(f"{len(seeds)} seeds for {self.num_envs} envs")
            self._rngs = [seeding.np_random(s)[0] for s in seeds]
        for s in range(self.num_envs):
            self._st.start(s, self._rngs[s], options)
        self._started = True
        n = self.num_envs
        if self._margins is not None:
            self._mval = self._margins(self._st.gainvec)
        info = self._fresh_info()
        return self._st.first_obs(np.arange(n)), info

    def _constants(self) -> tuple:
        """The episodes' constants of ``info`` (reference, frequency, amplitude, noise seed), read-only
        arrays rebuilt only after an episode started."""
        st = self._st
        if getattr(self, "_const_at", None) != st.started:
            self._const_at = st.started
            arrs = (np.array(st.names, dtype=object), st.F[:, K.F_FREQ].copy(), st.F[:, K.F_AMP].copy(),
                    st.noise_seed.copy())
            for x in arrs:
                x.flags.writeable = False
            self._const = arrs
        return self._const

    def _info(self, S, VI, VB, margins, why_none: bool = False) -> dict[str, Any]:
        """The batched info of a period (statistics ``S``, the step's integers ``VI`` and flags ``VB``,
        ``step_kernel.VI_*``, ``VB_*``), each key with its ``_key`` mask (one read-only array shared by
        all steps). The episodes' constants (reference, frequency, amplitude, noise seed) are read-only
        arrays shared by the steps of an episode, and ``termination`` of a step where no stage ended
        (``why_none``) is one read-only array of "" shared by such steps; every other array is this
        step's own."""
        names, freq, amp, seeds = self._constants()
        mask = self._all   # read-only, shared by the steps
        # no stage ended: every termination code is 0 (a code is set only with terminated or truncated)
        why = self._no_why if why_none else _WHY[VI[K.VI_WHY]]
        info = {
            "error_std_nm_a": S[K.S_STD_A], "_error_std_nm_a": mask,
            "error_std_nm_b": S[K.S_STD_B], "_error_std_nm_b": mask,
            "sync_std_nm": S[K.S_STD_SYNC], "_sync_std_nm": mask,
            "effort_rms_v_u0": S[K.S_EFF0], "_effort_rms_v_u0": mask,
            "effort_rms_v_u1": S[K.S_EFF1], "_effort_rms_v_u1": mask,
            "amplifier_limit": VI[K.VI_AMP], "_amplifier_limit": mask,
            "diverged": VB[K.VB_DIVERGED], "_diverged": mask,
            "action_clipped": VI[K.VI_CLIPPED], "_action_clipped": mask,
            "frequency_hz": freq, "_frequency_hz": mask,
            "amplitude_um": amp, "_amplitude_um": mask,
            "noise_seed": seeds, "_noise_seed": mask,
            "tick": VI[K.VI_TICK], "_tick": mask,
            "reference": names, "_reference": mask,
            "termination": why, "_termination": mask,
        }
        if margins is not None:
            info["robust_margin"] = margins
            info["_robust_margin"] = mask
        return info

    def _fresh_info(self) -> dict[str, Any]:
        """The info of stages at the start of their episode (after ``reset``)."""
        n = self.num_envs
        VI = np.zeros((K.NVI, n), np.int64)
        VI[K.VI_TICK] = self._st.I[:, K.I_POS]
        return self._info(np.full((K.NS, n), np.nan), VI, np.zeros((K.NVB, n), bool),
                          None if self._mval is None else self._mval.copy())

    def step(self, actions):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        st = self._st
        VI, VB = np.empty(st._vi_shape, np.int64), np.empty(st._vb_shape, bool)
        obs, rs = st.step(actions, self.num_envs, False, VI, VB)
        rew = rs[0]
        term, trunc = VB[K.VB_TERM], VB[K.VB_TRUNC]
        margins = None
        if self._margins is not None:
            if st.n_changed:
                chg = st.I[:, K.I_MCHG] != 0
                self._mval[chg] = self._margins(st.gainvec[chg])
            margins = self._mval.copy()
        info = self._info(st.S, VI, VB, margins, st.n_done == 0)
        if st.n_done:
            done = term | trunc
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
            obs[idx] = st.first_obs(idx)
            # same-step autoreset: the reset stages' entries are their reset info (Gymnasium's rule)
            if self._margins is not None:
                self._mval[idx] = self._margins(st.gainvec[idx])
            fresh = self._fresh_info()
            for k, v in fresh.items():
                if not k.startswith("_"):
                    if not info[k].flags.writeable:
                        info[k] = info[k].copy()
                    info[k][idx] = v[idx]
        return obs, rew, term, trunc, info

    def close_extras(self, **kwargs):
        pass


def _with_masks(info: dict, mask: np.ndarray) -> dict:
    """``info`` with a boolean mask ``_key`` after each key: one read-only copy of ``mask``, shared."""
    mask = mask.copy()
    mask.flags.writeable = False
    out = {}
    for k, v in info.items():
        out[k] = v
        out["_" + k] = mask
    return out
