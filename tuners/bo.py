"""Bayesian optimisation of the gains per reference frequency (Optuna), with a robust-stability constraint.

One Optuna study per breakpoint frequency f [Hz]. A trial:

1. samples the gains of :data:`SEARCH_SPACE` (K_A0, K_A1, β1, Dp, Di; optionally Kp, Ki);
2. computes the robust margin m = 1/‖T_I‖∞ with ``piezo_env.stability.small_gain`` (3 ms; a batch of
   trials: ``small_gain_batch``, the same numbers)
   and the constraint ``c = min_margin − m`` (feasible iff c ≤ 0), stored in
   ``trial.user_attrs`` *before* anything can fail or be pruned;
3. simulates the sine reference at f for all seeds in ONE batch, in two chunks of the
   episode: after the first chunk the partial risk is reported to the pruner
   (MedianPruner), after the second the final one;
4. returns the risk: CVaR_α over the seeds (α = 0.25: the mean of the worst quarter) of
   ``J = max(std_A, std_B) + w_sync·sync_std`` [nm] (``paths="mean"``: their mean).

Samplers: ``tpe`` and ``gp`` get the constraint through ``constraints_func`` (Optuna's
constraints API, which reads ``user_attrs["constraint"]``); ``cmaes`` has no constraints
API, so it gets ``J + penalty·(1 + c/min_margin)`` for an infeasible trial and the
constraint is still recorded. In every case :func:`best_feasible` picks the best row
itself, among COMPLETE trials whose recorded constraint holds: an infeasible trial is never
reported as best, whatever its value.

Storage: any Optuna RDB URL (default ``sqlite:///out/tune.db``; ``postgresql://…`` with
psycopg2), with a heartbeat so that a killed worker's RUNNING trial is marked FAIL after
the grace period and re-queued (``RetryHeartbeatStaleTrialCallback``); a restarted worker
picks it up. Several workers (processes, possibly on other machines) share one study by
name (``load_if_exists=True``); each stops when the study has ``n_trials`` finished
(COMPLETE or PRUNED) trials.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
from piezo_env.control.gains import GAIN_BOUNDS, INNER_GAINS, OUTER_GAINS
from .errors import TuneError

#: name -> (low, high, log scale, unit, description): the one gain box
#: (``piezo_env.control.gains.GAIN_BOUNDS``), compensator and sync gains
SEARCH_SPACE = {k: GAIN_BOUNDS[k] for k in INNER_GAINS}
#: added with ``tune_outer=True`` (narrow: the error has a sharp valley in Ki, see GAIN_BOUNDS)
OUTER_SPACE = {k: GAIN_BOUNDS[k] for k in OUTER_GAINS}
SAMPLERS = ("tpe", "gp", "cmaes")
DEFAULT_STORAGE = "sqlite:///out/tune.db"
FAILED_COST_NM = 1e4           # cost of a diverged run [nm]
PENALTY_NM = 1e3               # penalty scale for samplers without a constraints API [nm]


@dataclass
class TuneConfig:
    """Settings of one tune (every field is part of the study name's hash except the run controls).

    :param frequencies_hz: breakpoints [Hz].
    :param n_trials: finished trials (COMPLETE + PRUNED) per frequency.
    :param sampler: tpe, gp or cmaes.
    :param seed: sampler seed (worker w of frequency f uses a seed derived from it).
    :param seeds: noise seeds of the repetitions (one batch per trial).
    :param duration_s: simulated episode [s] (first ``warmup_s`` not scored).
    :param alpha: CVaR level (fraction of worst seeds averaged); 1.0 = mean.
    :param w_sync: weight of the sync error std in J.
    :param min_margin: constraint: certified relative residue 1/‖T_I‖∞ ≥ this (thesis gains 0.236).
    :param tune_outer: also tune Kp, Ki and β_f (:data:`OUTER_SPACE`).
    :param sync_mode: sync law of the table.
    :param storage: Optuna storage URL.
    :param prune: use the MedianPruner on the half-episode value.
    :param enqueue_thesis: trial 0 of a new study is the thesis table's gains at f, so the
        tuned row is never worse than the thesis on the tuning objective (if those are feasible).
    :param stair_hz: if set (> 0, below the lowest frequency), an extra breakpoint at this
        frequency [Hz] whose study tunes on the stair (``references.stair()``, 1.3 s) instead of
        a sine: ``gains_at(0)`` (the stair, any step-like reference) then gets stair-tuned gains,
        while the sine rows are free to trade stair behaviour for tracking (the thesis runs its
        stair with its 30 Hz row; a 30 Hz row tuned on the sine alone was 3.2x worse on the stair).
    :param ensemble: twins drawn around the nominal one (``tuners.ensemble.draw_ensemble``:
        path gains × exp(N(0, ``ensemble_gain_rel``)), 0 … ``ensemble_delay_max`` extra samples of
        delay, seeded by ``ensemble_seed``); each trial is scored by the CVaR over (twin × noise
        seed) and constrained by the smallest margin over the twins (0 = the nominal twin alone).
    :param delay_uncertainty: the constraint holds with up to this many extra samples of loop
        delay on every twin (``piezo_env.stability.uncertain_margin``).
    :param gain_uncertainty: ... and with the plant gain scaled by 1 ± this fraction.
    :param batch: 0 = one trial at a time on the RDB study (several workers can share it); N > 0
        = one worker asks N trials (for CMA-ES, 24 = one generation), evaluates them in ONE kernel
        call and tells them to an in-memory study whose finished trials are written to the RDB
        storage after each batch (:func:`optimize_batched`; a killed run resumes and loses at most
        the batch in flight). A run control: not part of the study name.
    :param warm_start: frequencies run in ascending order; when the best feasible gains of the
        previous (lower) sine breakpoint score better at f than the thesis's, a new study also
        gets them as trial 1 and CMA-ES starts there, else it starts at the thesis.
    """

    frequencies_hz: list = field(default_factory=lambda: [30.0, 60.0, 100.0])
    n_trials: int = 30
    sampler: str = "tpe"
    seed: int = 0
    seeds: list = field(default_factory=lambda: [100, 101, 102, 103])
    duration_s: float = 0.5
    warmup_s: float = 0.1
    alpha: float = 0.25
    w_sync: float = 0.25
    paths: str = "max"
    min_margin: float = 0.2
    tune_outer: bool = False
    sync_mode: str = "stage2"
    storage: str = DEFAULT_STORAGE
    prune: bool = True
    enqueue_thesis: bool = True
    warm_start: bool = True
    stair_hz: float | None = None
    heartbeat_s: int = 10
    params_path: str | None = None
    study_prefix: str = "piezo"
    ensemble: int = 0
    ensemble_gain_rel: float = 0.1
    ensemble_delay_max: int = 1
    ensemble_seed: int = 0
    delay_uncertainty: int = 0
    gain_uncertainty: float = 0.0
    batch: int = 0

    def validate(self) -> "TuneConfig":
        fr = [float(f) for f in self.frequencies_hz]
        if not fr:
            raise TuneError("--frequencies: at least one frequency [Hz]")
        for f in fr:
            if not (math.isfinite(f) and 0 < f < 2500):
                raise TuneError(f"--frequencies: {f} Hz must be in (0, 2500) Hz")
        if any(b <= a for a, b in zip(sorted(fr), sorted(fr)[1:])):
            raise TuneError(f"--frequencies {fr}: each frequency once")
        self.frequencies_hz = sorted(fr)
        if self.stair_hz is not None:
            if not (math.isfinite(self.stair_hz) and 0 < self.stair_hz < min(fr)):
                raise TuneError(f"--stair-hz {self.stair_hz}: must be > 0 and below the lowest frequency "
                                f"{min(fr):g} Hz (0/none to disable)")
            self.stair_hz = float(self.stair_hz)
        if self.sampler not in SAMPLERS:
            raise TuneError(f"--sampler {self.sampler!r}: use one of {SAMPLERS}")
        if not (isinstance(self.n_trials, int) and self.n_trials >= 1):
            raise TuneError(f"--trials {self.n_trials}: at least 1")
        if not self.seeds:
            raise TuneError("--seeds: at least one noise seed")
        if not (0 < self.alpha <= 1):
            raise TuneError(f"--alpha {self.alpha}: must be in (0, 1]")
        if not (self.w_sync >= 0 and math.isfinite(self.w_sync)):
            raise TuneError(f"--w-sync {self.w_sync}: must be >= 0")
        if self.paths not in ("max", "mean", "rel"):
            raise TuneError(f"--paths {self.paths!r}: max, mean or rel")
        if not (0 <= self.min_margin < 1):
            raise TuneError(f"--min-margin {self.min_margin}: must be in [0, 1)")
        if not (self.duration_s > self.warmup_s + 0.02):
            raise TuneError(f"--duration {self.duration_s} s: must exceed the warm-up {self.warmup_s} s by > 20 ms")
        if self.sync_mode not in ("off", "stage2", "both"):
            raise TuneError(f"sync mode {self.sync_mode!r}: off, stage2 or both")
        if isinstance(self.batch, bool) or not isinstance(self.batch, int) or not 0 <= self.batch <= 256:
            raise TuneError(f"--batch {self.batch!r}: an integer 0-256 (trials per kernel call; 0 = one at a time)")
        if isinstance(self.delay_uncertainty, bool) or not isinstance(self.delay_uncertainty, int) \
                or not 0 <= self.delay_uncertainty <= 4:
            raise TuneError(f"--delay-uncertainty {self.delay_uncertainty!r}: an integer 0-4 (extra samples of delay)")
        if isinstance(self.gain_uncertainty, bool) or not (isinstance(self.gain_uncertainty, (int, float))
                                                            and 0 <= self.gain_uncertainty <= 0.5):
            raise TuneError(f"--gain-uncertainty {self.gain_uncertainty!r}: a fraction in [0, 0.5]")
        from .ensemble import check_ensemble

        check_ensemble(self.ensemble, self.ensemble_gain_rel, self.ensemble_delay_max)
        return self

    def twins(self) -> list:
        """The twins a trial is scored on: the nominal one (``params_path``), then the drawn ensemble."""
        from .ensemble import draw_ensemble

        p = _params(self.params_path)
        return [p] + draw_ensemble(p, self.ensemble, gain_rel=self.ensemble_gain_rel,
                                   delay_max=self.ensemble_delay_max, seed=self.ensemble_seed)

    def space(self) -> dict:
        sp = dict(SEARCH_SPACE)
        if self.sync_mode == "off":
            sp.pop("sync_kp")
            sp.pop("sync_ki")
        if self.tune_outer:
            sp.update(OUTER_SPACE)
        return sp

    def settings_hash(self) -> str:
        """Hash of everything that defines the objective and the search (not storage/run controls)."""
        d = asdict(self)
        for k in ("n_trials", "storage", "heartbeat_s", "frequencies_hz", "study_prefix", "batch"):
            d.pop(k)
        if d["params_path"] is not None:
            d.pop("params_path")        # the twin's content (params_digest) names the study, not its path
        for k, v in _ROBUST_DEFAULTS.items():
            if d[k] == v:
                d.pop(k)                # absent at their defaults: the studies of earlier versions resume
        d["space"] = {k: v[:3] for k, v in self.space().items()}
        d["params_digest"] = _params(self.params_path).digest()
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]

    def breakpoints(self) -> list[float]:
        """The table's breakpoints: the stair row (if any), then the sine frequencies [Hz]."""
        return ([self.stair_hz] if self.stair_hz else []) + list(self.frequencies_hz)

    def is_stair(self, freq_hz: float) -> bool:
        return bool(self.stair_hz) and float(freq_hz) == self.stair_hz

    def study_name(self, freq_hz: float) -> str:
        return f"{self.study_prefix}-{freq_hz:g}Hz-{self.settings_hash()}"


_ROBUST_DEFAULTS = {"ensemble": 0, "ensemble_gain_rel": 0.1, "ensemble_delay_max": 1, "ensemble_seed": 0,
                    "delay_uncertainty": 0, "gain_uncertainty": 0.0}


def _params(path):
    from piezo_env.params import TwinParams

    return TwinParams.load(path) if path else TwinParams()


# --------------------------------------------------------------------------- risk
def cvar(values: Sequence[float], alpha: float) -> float:
    """Upper-tail CVaR_α of costs: the mean of the worst α fraction (fractional weight at the edge).

    α = 1 is the mean, α ≤ 1/n is the maximum. NaN costs count as +inf.
    """
    x = np.sort(np.nan_to_num(np.asarray(values, float), nan=np.inf))[::-1]
    n = x.size
    if n == 0:
        raise TuneError("cvar of no values")
    k = alpha * n                      # number of worst samples, possibly fractional
    if k <= 1.0:
        return float(x[0])
    full = int(math.floor(k + 1e-12))
    frac = k - full
    tot = float(np.sum(x[:full])) + (frac * float(x[full]) if full < n and frac > 1e-12 else 0.0)
    return tot / k


def episode_cost(metrics: dict, w_sync: float, paths: str = "max", base: dict | None = None) -> float:
    """Cost of one run.

    * ``max`` (default): J = max(std_A, std_B) + w_sync·sync_std [nm];
    * ``mean``: J = (std_A + std_B)/2 + w_sync·sync_std [nm];
    * ``rel``: J = max(std_A/std_A⁰, std_B/std_B⁰) + w_sync·sync_std/sync_std⁰ [1], relative to
      ``base`` = the thesis gains' metrics on the same seed (common random numbers): the
      tuning target "≥ 30 % lower on both paths" is J ≤ 0.7 (+ the sync term).

    A diverged or NaN run costs FAILED_COST_NM.
    """
    if metrics["diverged"]:
        return FAILED_COST_NM
    a, b, s = metrics["error_std_nm"]["a"], metrics["error_std_nm"]["b"], metrics["sync_std_nm"]
    if paths == "rel":
        if base is None:
            raise TuneError("paths='rel' needs the baseline metrics")
        j = max(a / base["error_std_nm"]["a"], b / base["error_std_nm"]["b"]) + w_sync * s / base["sync_std_nm"]
    else:
        j = (max(a, b) if paths == "max" else 0.5 * (a + b)) + w_sync * s
    return float(j) if math.isfinite(j) else FAILED_COST_NM


# --------------------------------------------------------------------------- chunked batch
class ChunkedBatch:
    """Several stages of one Simulator advanced chunk by chunk (the kernel batch of ``Simulator.run_batch``).

    Position references only, one constant gain set per stage. ``advance(k1)`` runs to tick
    k1 and returns the metrics so far (accumulated over the scored ticks up to k1).
    """

    def __init__(self, sim, reference, gains_list, seeds):
        from piezo_env.loop.batch import KernelBatch

        if reference.kind != "position":
            raise TuneError("ChunkedBatch runs closed-loop position references only")
        n = len(gains_list)
        if n != len(seeds) or n == 0:
            raise TuneError("need one seed per gain set")
        self.n, self.nt, self.k = n, reference.n, 0
        self.kb = KernelBatch(sim, n, self.nt)
        self.kb.r[:] = reference.values[None]
        self.kb.mask[:] = reference.mask[None]
        self.kb.set_gains(np.stack([g.vector() for g in gains_list]))
        first = {}                  # one draw per integer seed (a batch repeats each seed per gain set)
        for s, sd in enumerate(seeds):
            key = int(sd) if isinstance(sd, (int, np.integer)) else None
            if key is not None and key in first:
                self.kb.noise[s] = self.kb.noise[first[key]]
            else:
                self.kb.set_noise(s, sd)
                if key is not None:
                    first[key] = s

    def advance(self, k1: int) -> list[dict]:
        from piezo_env.metrics import summarize

        k1 = min(int(k1), self.nt)
        if k1 > self.k:
            self.kb.advance(self.k, k1)
            self.k = k1
        return [summarize(self.kb.m[i]) for i in range(self.n)]


# --------------------------------------------------------------------------- objective
def base_gains(sync_mode: str = "stage2"):
    """The fixed part of a tuned row: the thesis's outer PI, F(z), sync PI, compensation on."""
    from baselines.thesis import thesis_gains

    return thesis_gains("sine30", "lin_sync", "stage2" if sync_mode == "off" else sync_mode).as_dict() | {
        "sync_mode": sync_mode}


def gains_from_params(trial_params: dict, sync_mode: str):
    from piezo_env.control.gains import Gains

    return Gains(**(base_gains(sync_mode) | {k: float(v) for k, v in trial_params.items()}))


def constraints_func(trial) -> list[float]:
    """Optuna constraints API: c ≤ 0 is feasible. A trial without a recorded constraint is infeasible."""
    c = trial.user_attrs.get("constraint")
    return [float(c)] if c is not None else [1.0]


def is_feasible(trial) -> bool:
    """Feasible iff a constraint was recorded and every recorded value is ≤ 0."""
    vals = list(getattr(trial, "constraints", {}) .values()) if getattr(trial, "constraints", None) else []
    c = trial.user_attrs.get("constraint")
    if c is not None:
        vals.append(c)
    return bool(vals) and all(math.isfinite(v) and v <= 0.0 for v in vals)


def _native_constraints() -> bool:
    import optuna

    return hasattr(optuna.trial.Trial, "set_constraint")


class Objective:
    """The trial function for one frequency (see the module docstring)."""

    def __init__(self, cfg: TuneConfig, freq_hz: float, sim=None, worker: int = 0):
        """:param sim: the Simulator of the nominal twin, or the list of Simulators of
        :meth:`TuneConfig.twins` (built here when None)."""
        from piezo_env import Simulator, references

        self.cfg, self.freq_hz, self.worker = cfg, float(freq_hz), int(worker)
        if sim is None:
            sims = [Simulator(p) for p in cfg.twins()]
        elif isinstance(sim, (list, tuple)):
            sims = list(sim)
        else:
            sims = [sim] + [Simulator(p) for p in cfg.twins()[1:]]
        self.sims = sims
        self.sim = sims[0]
        self.is_stair = cfg.is_stair(self.freq_hz)
        self.ref = references.stair() if self.is_stair else references.sine(self.freq_hz, cfg.duration_s,
                                                                             warmup_s=cfg.warmup_s)
        first = int(np.argmax(self.ref.mask > 0))
        self.k_half = first + (self.ref.n - first) // 2       # half of the scored part
        self.space = cfg.space()
        self.penalise = cfg.sampler == "cmaes"                 # no constraints API
        n = len(cfg.seeds) * len(sims)
        self.base_half = self.base_full = [None] * n
        if cfg.paths == "rel":                                 # the thesis on the same seeds and twins
            g0 = thesis_gains_at(cfg, 0.0 if self.is_stair else self.freq_hz)
            self.base_half, self.base_full = [], []
            for sm in sims:
                b = ChunkedBatch(sm, self.ref, [g0] * len(cfg.seeds), cfg.seeds)
                self.base_half += b.advance(self.k_half)
                self.base_full += b.advance(self.ref.n)

    def suggest(self, trial) -> dict:
        return {k: trial.suggest_float(k, lo, hi, log=log) for k, (lo, hi, log, _, _) in self.space.items()}

    @property
    def uncertain(self) -> bool:
        """The margin is taken over more plants than the nominal twin (an ensemble, delay or gain uncertainty)."""
        return len(self.sims) > 1 or bool(self.cfg.delay_uncertainty) or bool(self.cfg.gain_uncertainty)

    def margin(self, gains) -> tuple[float, float]:
        """(robust margin, ‖M‖∞ of the nominal twin): the smallest margin over the twins, each with
        the configured delay and gain uncertainty (``stability.uncertain_margin``)."""
        from piezo_env.stability import small_gain, uncertain_margin

        r = small_gain(gains, self.sim.params, with_margins=False)
        m = float(r["max_relative_uncertainty"])
        if self.uncertain:
            for sm in self.sims:
                m = min(m, uncertain_margin(gains, sm.params, delay_samples=self.cfg.delay_uncertainty,
                                            gain_rel=self.cfg.gain_uncertainty)["margin"])
        return m, float(r["hinf"])

    def evaluate(self, gains, trial=None) -> tuple[float, dict]:
        """Risk [nm] of one gain set over the twins and seeds; reports the half-episode value to ``trial``."""
        import optuna

        ns = len(self.cfg.seeds)
        batches = [ChunkedBatch(sm, self.ref, [gains] * ns, self.cfg.seeds) for sm in self.sims]
        half = [m for b in batches for m in b.advance(self.k_half)]
        r_half = cvar([episode_cost(m, self.cfg.w_sync, self.cfg.paths, b0) for m, b0 in zip(half, self.base_half)],
                      self.cfg.alpha)
        if trial is not None:
            trial.report(r_half, 0)
            if self.cfg.prune and trial.should_prune():
                trial.set_user_attr("objective_half_nm", r_half)
                raise optuna.TrialPruned(f"half-episode risk {r_half:.2f} nm")
        full = [m for b in batches for m in b.advance(self.ref.n)]
        costs = [episode_cost(m, self.cfg.w_sync, self.cfg.paths, b0) for m, b0 in zip(full, self.base_full)]
        nominal = full[:ns]
        stats = {"std_a_nm": float(np.mean([m["error_std_nm"]["a"] for m in nominal])),
                 "std_b_nm": float(np.mean([m["error_std_nm"]["b"] for m in nominal])),
                 "sync_std_nm": float(np.mean([m["sync_std_nm"] for m in nominal])),
                 "diverged": any(m["diverged"] for m in full)}
        risk = cvar(costs, self.cfg.alpha)
        stats["costs"] = costs
        if trial is not None:
            trial.report(risk, 1)
        return risk, stats

    def margins_batch(self, gains_list) -> list[tuple[float, float]]:
        """:meth:`margin` of several gain sets: on the nominal twin alone (no ensemble, no delay or gain
        uncertainty) in one batched pass (``stability.small_gain_batch``, the same numbers as
        ``small_gain``), else one at a time."""
        if self.uncertain:
            return [self.margin(g) for g in gains_list]
        from piezo_env.stability import small_gain_batch

        r = small_gain_batch(gains_list, self.sim.params)
        return [(float(m), float(h)) for m, h in zip(r["margin"], r["hinf"])]

    def constrain(self, trial, gains, margin: tuple[float, float] | None = None) -> float:
        """Record the robust-stability constraint of ``gains`` on ``trial`` (before anything can fail);
        ``margin``: its (margin, ‖M‖∞) if already computed (:meth:`margins_batch`)."""
        m, h = self.margin(gains) if margin is None else margin
        c = self.cfg.min_margin - m if m > 0 else self.cfg.min_margin + 1.0   # unstable: clearly infeasible
        trial.set_user_attr("constraint", c)
        trial.set_user_attr("margin", m)
        trial.set_user_attr("info", {"worker": self.worker, "hinf": h if math.isfinite(h) else None})
        if hasattr(trial, "set_constraint"):        # optuna >= 5: the constraints API samplers read
            trial.set_constraint("robust_margin", c)
        return c

    def run_batch(self, study, trials) -> list:
        """Evaluate several asked trials in ONE kernel call per twin (all their gain sets × seeds),
        report their half-episode risks to the pruner, and tell the study each result.

        The per-trial equivalent is :meth:`__call__` (the same risk, to rounding: the stages of one
        batch are independent). Returns the told trials' states.
        """
        from optuna.trial import TrialState

        ns, cfg = len(self.cfg.seeds), self.cfg
        gains = [gains_from_params(self.suggest(t), cfg.sync_mode) for t in trials]
        cons = [self.constrain(t, g, mh) for t, g, mh in zip(trials, gains, self.margins_batch(gains))]
        batches = [ChunkedBatch(sm, self.ref, [g for g in gains for _ in range(ns)], list(cfg.seeds) * len(gains))
                   for sm in self.sims]
        half = [b.advance(self.k_half) for b in batches]
        full = [b.advance(self.ref.n) for b in batches]
        states = []
        for i, (t, g, c) in enumerate(zip(trials, gains, cons)):
            h_i = [m for tw in half for m in tw[i * ns:(i + 1) * ns]]
            f_i = [m for tw in full for m in tw[i * ns:(i + 1) * ns]]
            r_half = cvar([episode_cost(m, cfg.w_sync, cfg.paths, b0) for m, b0 in zip(h_i, self.base_half)], cfg.alpha)
            t.report(r_half, 0)
            if cfg.prune and t.should_prune():
                t.set_user_attr("objective_half_nm", r_half)
                study.tell(t, state=TrialState.PRUNED)
                states.append(TrialState.PRUNED)
                continue
            costs = [episode_cost(m, cfg.w_sync, cfg.paths, b0) for m, b0 in zip(f_i, self.base_full)]
            nominal = f_i[:ns]
            stats = {"std_a_nm": float(np.mean([m["error_std_nm"]["a"] for m in nominal])),
                     "std_b_nm": float(np.mean([m["error_std_nm"]["b"] for m in nominal])),
                     "sync_std_nm": float(np.mean([m["sync_std_nm"] for m in nominal])),
                     "diverged": any(m["diverged"] for m in f_i), "costs": costs}
            risk = cvar(costs, cfg.alpha)
            t.report(risk, 1)
            t.set_user_attr("eval", stats)
            t.set_user_attr("objective_nm", risk)
            value = risk + (PENALTY_NM * (1.0 + c / max(cfg.min_margin, 1e-3)) if self.penalise and c > 0 else 0.0)
            if not math.isfinite(value):
                study.tell(t, state=TrialState.FAIL)
                states.append(TrialState.FAIL)
                continue
            study.tell(t, value)
            states.append(TrialState.COMPLETE)
        return states

    def __call__(self, trial) -> float:
        gains = gains_from_params(self.suggest(trial), self.cfg.sync_mode)
        c = self.constrain(trial, gains)
        risk, stats = self.evaluate(gains, trial)
        trial.set_user_attr("eval", stats)          # one write (each attribute is a DB transaction)
        trial.set_user_attr("objective_nm", risk)
        value = risk
        if self.penalise and c > 0:
            value += PENALTY_NM * (1.0 + c / max(self.cfg.min_margin, 1e-3))
        return value


#: the shipped BO table's objective settings (tuners/data/bo_table.json provenance): what :func:`bo_objective_score` uses
BO_OBJECTIVE = {"seeds": [100, 101, 102, 103], "duration_s": 0.5, "warmup_s": 0.1, "alpha": 0.25, "w_sync": 0.1,
                "paths": "rel"}


def bo_objective_score(gains_at: Callable[[float], object], frequencies_hz: Sequence[float] = (30.0, 60.0, 100.0),
                       stair_hz: float | None = 1.0, params_path: str | None = None) -> dict:
    """The BO's own tuning objective (:class:`Objective` with :data:`BO_OBJECTIVE`: CVaR_0.25 over noise
    seeds 100-103 of max(std_A/std_A⁰, std_B/std_B⁰) + 0.1·sync/sync⁰, relative to the thesis on the same
    seeds, 0.5 s sines; the stair on ``references.stair``) for the gains ``gains_at`` gives at the stair
    (``gains_at(0)``) and at ``frequencies_hz``. Lower is better; 1 + 0.1 = the thesis.

    The score that picks among RL training seeds the way the BO picks among its trials (same objective,
    frequencies and noise seeds; not the comparison's noise seeds 0-2): any schedule (RL, BO, thesis)
    scored by the BO's own :class:`Objective`, which is why it lives here.

    :returns: ``{"per_frequency": {f: risk}, "mean": mean risk}`` (the stair under key 0.0).
    """
    from piezo_env import Simulator

    cfg = TuneConfig(frequencies_hz=[float(f) for f in frequencies_hz], stair_hz=stair_hz, tune_outer=True,
                     params_path=params_path, **BO_OBJECTIVE).validate()
    sim = Simulator(_params(params_path))
    out = {}
    for f in cfg.breakpoints():
        obj = Objective(cfg, f, sim=sim)
        key = 0.0 if cfg.is_stair(f) else float(f)
        out[key] = float(obj.evaluate(gains_at(key))[0])
    return {"per_frequency": out, "mean": float(np.mean(list(out.values())))}


# --------------------------------------------------------------------------- studies
def make_storage(url: str, heartbeat_s: int | None = 10):
    """RDBStorage with a heartbeat and re-queueing of stale trials (SQLite: a long lock timeout)."""
    import optuna

    if url.startswith("sqlite:///"):
        p = url[len("sqlite:///"):]
        if p and p != ":memory:":
            Path(p).parent.mkdir(parents=True, exist_ok=True)
    kw = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else {"pool_pre_ping": True}
    retry_cls = getattr(optuna.storages, "RetryHeartbeatStaleTrialCallback", None) or \
        optuna.storages.RetryFailedTrialCallback
    import warnings

    hb = {}
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    if heartbeat_s:
        cb_kw = "heartbeat_stale_trial_callback" if hasattr(optuna.storages, "RetryHeartbeatStaleTrialCallback") \
            else "failed_trial_callback"
        hb = {"heartbeat_interval": int(heartbeat_s), "grace_period": int(2 * heartbeat_s),
              cb_kw: retry_cls(max_retry=3)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        try:
            file_db = url.startswith("sqlite:///") and ":memory:" not in url
            cls = _sqlite_storage_class() if file_db else optuna.storages.RDBStorage
            for attempt in range(6):
                try:
                    st = cls(url, engine_kwargs=kw, **hb)
                    break
                except Exception as e:  # two processes creating the tables at once: one loses the race
                    race = any(k in type(e).__name__ + str(e) for k in ("IntegrityError", "already exists", "locked"))
                    if not race or attempt == 5:
                        raise
                    time.sleep(0.5 * (attempt + 1))
            if file_db:
                _sqlite_wal(st)
            return st
        except ImportError as e:
            raise TuneError(f"storage {redact(url)}: the database driver is missing ({e}); "
                            "for postgresql:// URLs install psycopg[binary] (SQLAlchemy 2's default driver), "
                            "or use postgresql+psycopg2:// with psycopg2-binary") from None
        except Exception as e:  # sqlalchemy errors: bad URL, server down
            raise TuneError(f"storage {redact(url)}: {type(e).__name__}: {str(e).splitlines()[0]}") from None


def _sqlite_wal(storage) -> None:
    """WAL journal + synchronous=NORMAL on every connection: ~3x fewer ms per trial than the
    default rollback journal with a full fsync per commit (measured 290 -> 105 ms/trial here);
    a crash can lose the last commits but not corrupt the file. Plus ``BEGIN IMMEDIATE`` for the
    transactions that :class:`_SQLiteStorage` marks."""
    from sqlalchemy import event

    @event.listens_for(storage.engine, "connect")
    def _pragmas(dbapi_conn, _record):
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    @event.listens_for(storage.engine, "begin")
    def _begin(conn):
        if getattr(_IMMEDIATE, "on", False):
            conn.exec_driver_sql("BEGIN IMMEDIATE")

    storage.engine.dispose()     # connections opened before the listeners get replaced


#: per thread (Optuna's heartbeat runs in its own): the next transaction begins IMMEDIATE
_IMMEDIATE = threading.local()


@functools.cache
def _sqlite_storage_class():
    """RDBStorage whose trial state changes are atomic on SQLite.

    Optuna pops a waiting (enqueued or re-queued) trial with ``set_trial_state_values(RUNNING)``:
    a read of the state, then a write ``WAITING -> RUNNING``, made atomic by
    ``SELECT ... FOR UPDATE``. SQLite ignores FOR UPDATE and Python's sqlite3 runs the read
    outside any transaction, so two workers could both pop the same trial: both ran it and the
    second crashed with "Trial#N has already finished" (CI, test_two_workers_sqlite; reproduced
    as 2 crashes and 1 double run in 5 rounds of two workers over 40 enqueued trials). Here that
    one transaction begins with ``BEGIN IMMEDIATE`` (the write lock first, the other worker
    waits up to the 60 s timeout). Only that one: the same for every transaction halved the
    throughput of a two-worker demo tune (54 s against 30 s). Built once (optuna is imported
    lazily).
    """
    import optuna

    class _SQLiteStorage(optuna.storages.RDBStorage):
        def set_trial_state_values(self, trial_id, state, values=None):
            _IMMEDIATE.on = True
            try:
                return super().set_trial_state_values(trial_id, state, values)
            finally:
                _IMMEDIATE.on = False

    return _SQLiteStorage


def redact(url: str) -> str:
    """The URL without its password."""
    if "://" in url and "@" in url:
        scheme, rest = url.split("://", 1)
        cred, host = rest.rsplit("@", 1)
        user = cred.split(":", 1)[0]
        return f"{scheme}://{user}:***@{host}"
    return url


def make_sampler(name: str, seed: int | None, n_startup: int = 10, x0: dict | None = None):
    import optuna

    # optuna 5 reads the constraint the objective sets with trial.set_constraint; older
    # versions need constraints_func (deprecated in 5.0), which reads the same user attribute
    cf = {} if _native_constraints() else {"constraints_func": constraints_func}
    if name == "tpe":
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=n_startup, multivariate=True, **cf)
    if name == "gp":
        return optuna.samplers.GPSampler(seed=seed, n_startup_trials=n_startup, **cf)
    if name == "cmaes":
        try:
            import cmaes  # noqa: F401  (optuna's CmaEsSampler needs it)
        except ImportError:
            raise TuneError("--sampler cmaes needs the 'cmaes' package (pip install cmaes)") from None
        import warnings

        with warnings.catch_warnings():     # x0/sigma0 are deprecated in optuna 4.9 but work in 5.x
            warnings.simplefilter("ignore", FutureWarning)
            # start at the thesis (x0, in the 0-1 transformed space sigma0 = 0.15); pruned trials
            # count with their half-episode value, so pruning does not starve the generations
            return _cmaes_sampler_class()(seed=seed, n_startup_trials=1, x0=x0, sigma0=0.15 if x0 else None,
                                          popsize=24, consider_pruned_trials=True, warn_independent_sampling=False)
    raise TuneError(f"sampler {name!r}: use one of {SAMPLERS}")


@functools.cache
def _cmaes_sampler_class():
    """Optuna's CmaEsSampler, with its list of the study's trials built in linear time.

    With ``consider_pruned_trials`` the stock sampler deep-copies every pruned trial at every ask
    (to give it its last intermediate value), system attributes (the pickled CMA state) and all:
    O(pruned trials) per ask, O(n^2) per study, 24 of the 37 s of a 480-trial batched study here.
    A shallow copy is enough: the sampler only reads the copy, and ``FrozenTrial.value = v`` binds a
    new list. Same trials, same order, same values, so the same samples (tests/test_tune.py
    checks it against the stock sampler). Falls back to the stock class if a future Optuna drops
    the private ``_get_trials``.
    """
    import copy

    import optuna
    from optuna.trial import TrialState

    base = optuna.samplers.CmaEsSampler
    if not callable(getattr(base, "_get_trials", None)):
        return base

    class LinearCmaEsSampler(base):
        # A batch asks all its trials before any is told, so the stock sampler restores the previous
        # generation's optimizer at every ask of it (hex-decode, unpickle), tells it the same finished
        # generation again and pickles the result into each trial's system attributes: ~4 ms an ask.
        # Here the optimizer told at the batch's first ask is kept and reused while that same stored
        # state is the newest one (the same tell of the same trials gives the same optimizer; its ask
        # is reseeded per trial as before), so the other asks skip the tell and the pickling. The
        # samples are the same (tests/test_robust_tune.py); only the first trial of a generation
        # then stores the optimizer, which is the state a resumed study restores either way.
        _piezo_told = None
        _piezo_restored = None
        _piezo_key = None

        def sample_relative(self, study, trial, search_space):
            self._piezo_key, self._piezo_restored = (id(study._storage), study._study_id), None
            out = super().sample_relative(study, trial, search_space)
            r = self._piezo_restored
            if r is not None and r[1].generation != r[2]:     # this ask told a generation: keep the result
                self._piezo_told = (r[0], r[1])
            return out

        def _restore_optimizer(self, completed_trials):
            pre = self._attr_key_optimizer
            for t in reversed(completed_trials):
                if not any(k.startswith(pre) for k in t.system_attrs):
                    continue
                key = (self._piezo_key, t._trial_id)
                if self._piezo_told is not None and self._piezo_told[0] == key:
                    return self._piezo_told[1]
                opt = super()._restore_optimizer([t])
                if opt is not None:
                    self._piezo_restored = (key, opt, opt.generation)
                return opt
            return None

        def _get_trials(self, study):
            out = []
            for t in study._get_trials(deepcopy=False, use_cache=True):
                if t.state == TrialState.COMPLETE:
                    out.append(t)
                elif t.state == TrialState.PRUNED and t.intermediate_values and self._consider_pruned_trials:
                    _, value = max(t.intermediate_values.items())
                    if value is None:
                        continue
                    c = copy.copy(t)
                    c.value = value
                    out.append(c)
            return out

    return LinearCmaEsSampler


def thesis_start(cfg: TuneConfig, freq_hz: float) -> dict:
    """The thesis table's gains at f (PCHIP in log f, clamped), clipped into the search space: trial 0."""
    g = thesis_gains_at(cfg, 0.0 if cfg.is_stair(freq_hz) else freq_hz).as_dict()
    return {k: float(min(max(g[k], lo), hi)) for k, (lo, hi, *_rest) in cfg.space().items()}


def thesis_gains_at(cfg: TuneConfig, freq_hz: float):
    """The thesis table's gains at f (0 = the stair: its 30 Hz row), in the tune's sync mode."""
    from .gaintable import GainTable

    th = GainTable.from_thesis(cfg.sync_mode if cfg.sync_mode != "off" else "stage2")
    return gains_from_params({k: v for k, v in th.gains_at(freq_hz).as_dict().items()
                              if k not in ("sync_mode", "compensation")}, cfg.sync_mode)


def derived_seed(seed: int, freq_hz: float, worker: int, salt: str = "") -> int:
    """The sampler seed of one worker at one frequency; ``salt`` (host and pid of a worker on a
    server storage) keeps copies of one command on several machines apart."""
    h = hashlib.sha256(f"{seed}/{freq_hz:g}/{worker}{'/' + salt if salt else ''}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def open_study(cfg: TuneConfig, freq_hz: float, storage=None, worker: int = 0, prev: dict | None = None,
               enqueue: bool = True):
    """Create or load the study of one frequency; ``prev``: warm-start gains (a lower breakpoint's best)."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = storage if storage is not None else make_storage(cfg.storage, cfg.heartbeat_s)
    n_startup = max(3, min(10, cfg.n_trials // 3))
    x0 = prev if prev is not None else (thesis_start(cfg, freq_hz) if cfg.enqueue_thesis else None)
    salt = "" if cfg.storage.startswith(("sqlite:", "memory")) or "://" not in cfg.storage else \
        f"{socket.gethostname()}/{os.getpid()}"
    sampler = make_sampler(cfg.sampler, derived_seed(cfg.seed, freq_hz, worker, salt), n_startup, x0)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=max(5, n_startup), n_warmup_steps=0) if cfg.prune \
        else optuna.pruners.NopPruner()
    study = optuna.create_study(storage=storage, sampler=sampler, pruner=pruner, study_name=cfg.study_name(freq_hz),
                                direction="minimize", load_if_exists=True)
    if enqueue and not study.get_trials(deepcopy=False):
        if cfg.enqueue_thesis:
            study.enqueue_trial(thesis_start(cfg, freq_hz), user_attrs={"start": "thesis Table 7-1, PCHIP in log f"})
        if prev is not None:
            study.enqueue_trial(prev, user_attrs={"start": "best of the previous breakpoint"})
    study.set_user_attr("frequency_hz", float(freq_hz))
    study.set_user_attr("settings", {k: v for k, v in asdict(cfg).items() if k != "storage"})
    return study


def n_finished(study) -> int:
    from optuna.trial import TrialState

    return len(study.get_trials(deepcopy=False, states=(TrialState.COMPLETE, TrialState.PRUNED)))


def optimize_until(study, objective: Callable, n_total: int, progress=None) -> int:
    """Run trials until the study holds ``n_total`` finished ones (other workers' count too).

    Resumes: a rerun after a kill only runs what is missing (re-queued stale trials first).
    Returns the number of trials this call ran.
    """
    import optuna
    from optuna.study import MaxTrialsCallback
    from optuna.trial import TrialState

    remaining = n_total - n_finished(study)
    if remaining <= 0:
        return 0
    ran = [0]

    def cb(st, tr):
        ran[0] += 1
        if progress is not None:
            progress(tr)

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        # CmaEsSampler warns that it ignores constraints: it gets the penalty instead
        warnings.filterwarnings("ignore", message="Constraints have been set, but CmaEsSampler")
        study.optimize(objective, n_trials=remaining, catch=(FloatingPointError,),
                       callbacks=[MaxTrialsCallback(n_total, states=(TrialState.COMPLETE, TrialState.PRUNED)), cb])
    return ran[0]


def add_trials_bulk(study, trials) -> None:
    """Write finished ``FrozenTrial`` objects into ``study``'s RDB storage in ONE transaction.

    ``Study.add_trials`` writes each trial with a query per parameter and attribute (about 40
    statements and a commit per trial: 80-105 ms on SQLite here, the whole cost of a trial). This
    inserts the same rows (Optuna's own ORM models and their tables, ``optuna.storages._rdb.models``:
    the trial rows through the ORM, their parameters, values and attributes as one ``executemany``
    per table) for a whole batch at once, numbered after the study's existing trials under the study's row lock, as
    ``RDBStorage`` numbers them. The models are Optuna's internals: on any storage or Optuna
    version this does not recognise, it falls back to ``Study.add_trials`` (same result, slower);
    ``tests/test_robust_tune.py`` reads the trials back through the public API.
    """
    import json as _json

    try:
        from optuna.distributions import distribution_to_json
        from optuna.storages import RDBStorage
        from optuna.storages._rdb import models
        from optuna.storages._rdb.storage import _create_scoped_session
        from sqlalchemy import func, insert

        backend = getattr(study._storage, "_backend", study._storage)
        if not isinstance(backend, RDBStorage):
            raise TypeError("not an RDB storage")
    except (ImportError, AttributeError, TypeError):
        study.add_trials(trials)
        return
    trials = list(trials)
    if not trials:
        return
    for t in trials:
        if not t.state.is_finished():
            raise TuneError(f"trial {t.number} is {t.state.name}: only finished trials are written in bulk")
    V, IV = models.TrialValueModel, models.TrialIntermediateValueModel
    with _create_scoped_session(backend.scoped_session) as session:
        models.StudyModel.find_or_raise_by_id(study._study_id, session, for_update=True)
        base = session.query(func.count(models.TrialModel.trial_id)).filter(
            models.TrialModel.study_id == study._study_id).scalar()
        # the trial rows through the ORM (its datetime conversion), one flush for their ids; the
        # rest (~20 rows a trial) as one executemany per table: the ORM's unit of work for those
        # child rows was ~7 ms a trial, the whole storage cost of a batched trial
        rows = [models.TrialModel(study_id=study._study_id, number=int(base) + i, state=t.state,
                                  datetime_start=t.datetime_start, datetime_complete=t.datetime_complete)
                for i, t in enumerate(trials)]
        session.add_all(rows)
        session.flush()
        params, values, uattrs, sattrs, ivals = [], [], [], [], []
        for m, t in zip(rows, trials):
            tid = m.trial_id
            params += [{"trial_id": tid, "param_name": k, "param_value": t.distributions[k].to_internal_repr(v),
                        "distribution_json": distribution_to_json(t.distributions[k])} for k, v in t.params.items()]
            for j, v in enumerate(t.values or ()):
                sv, ty = V.value_to_stored_repr(float(v))
                values.append({"trial_id": tid, "objective": j, "value": sv, "value_type": ty})
            uattrs += [{"trial_id": tid, "key": k, "value_json": _json.dumps(v)} for k, v in t.user_attrs.items()]
            sattrs += [{"trial_id": tid, "key": k, "value_json": _json.dumps(v)} for k, v in t.system_attrs.items()]
            for step, v in t.intermediate_values.items():
                sv, ty = IV.intermediate_value_to_stored_repr(float(v))
                ivals.append({"trial_id": tid, "step": int(step), "intermediate_value": sv,
                              "intermediate_value_type": ty})
        for model, data in ((models.TrialParamModel, params), (V, values), (models.TrialUserAttributeModel, uattrs),
                            (models.TrialSystemAttributeModel, sattrs), (IV, ivals)):
            if data:
                session.execute(insert(model.__table__), data)


def optimize_batched(cfg: TuneConfig, freq_hz: float, objective: "Objective", storage, worker: int = 0,
                     prev: dict | None = None, progress=None, out: dict | None = None) -> int:
    """Run the study of one frequency in batches of ``cfg.batch`` trials until the RDB study holds
    ``cfg.n_trials`` finished ones; returns the number of trials this call ran. ``out``: a dict whose
    ``"study"`` is then a study with the RDB study's trials (the in-memory copy if this call ran any, so
    that the caller does not load the whole study back from the RDB storage: 0.8 s of a 480-trial run).

    The sampler works on an in-memory copy of the study (its finished trials loaded from the RDB
    storage, so CMA-ES resumes its generations from their system attributes); each batch is
    asked there, evaluated in one kernel call (:meth:`Objective.run_batch`) and its finished
    trials are then added to the RDB study in one pass. Storage costs a few transactions per
    trial instead of a dozen. One worker per study (the in-memory copy does not see other
    workers' trials); ``batch = 0`` is the shared-study path.
    """
    import warnings

    import optuna
    from optuna.storages import InMemoryStorage

    rdb = open_study(cfg, freq_hz, storage, worker, prev, enqueue=False)
    done = [t for t in rdb.get_trials(deepcopy=True) if t.state.is_finished()]
    remaining = cfg.n_trials - n_finished(rdb)
    if out is not None:
        out["study"] = rdb
    if remaining <= 0:
        return 0
    n_startup = max(3, min(10, cfg.n_trials // 3))
    x0 = prev if prev is not None else (thesis_start(cfg, freq_hz) if cfg.enqueue_thesis else None)
    sampler = make_sampler(cfg.sampler, derived_seed(cfg.seed, freq_hz, worker) + len(done), n_startup, x0)
    mem = optuna.create_study(storage=InMemoryStorage(), sampler=sampler, pruner=rdb.pruner, direction="minimize")
    mem.add_trials(done)
    if out is not None:
        out["study"] = mem
    if not done:
        if cfg.enqueue_thesis:
            mem.enqueue_trial(thesis_start(cfg, freq_hz), user_attrs={"start": "thesis Table 7-1, PCHIP in log f"})
        if prev is not None:
            mem.enqueue_trial(prev, user_attrs={"start": "best of the previous breakpoint"})
    ran = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.filterwarnings("ignore", message="Constraints have been set, but CmaEsSampler")
        while remaining > 0:
            k = min(cfg.batch, remaining)
            trials = [mem.ask() for _ in range(k)]
            states = objective.run_batch(mem, trials)
            told = {t.number for t in trials}
            add_trials_bulk(rdb, [t for t in mem.get_trials(deepcopy=False) if t.number in told])
            ran += k
            remaining -= sum(1 for st in states if st != optuna.trial.TrialState.FAIL)
            if progress is not None:
                for t in trials:
                    progress(t)
    return ran


def best_feasible(study):
    """The COMPLETE trial with the lowest recorded risk among those that satisfy the constraint.

    Uses ``user_attrs["objective_nm"]`` (the raw risk, without a sampler penalty) when
    present. Raises TuneError when no trial is feasible.
    """
    from optuna.trial import TrialState

    trials = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))]
    feas = [t for t in trials if is_feasible(t)]
    if not feas:
        margins = [t.user_attrs["margin"] for t in trials if isinstance(t.user_attrs.get("margin"), (int, float))]
        best = f" (the largest margin reached: {max(margins):.3f})" if margins else ""
        raise TuneError(f"study {study.study_name}: none of the {len(trials)} complete trials satisfies the "
                        f"robust-stability constraint{best}; lower --min-margin or run more trials; with "
                        "--delay-uncertainty or --gain-uncertainty, lower them (one extra sample of delay can need the "
                        "outer PI at a half to a fifth of the thesis's gains: docs/TUNING.md)")
    return min(feas, key=lambda t: t.user_attrs.get("objective_nm", t.value))


# --------------------------------------------------------------------------- workers & table
def run_worker(cfg: TuneConfig, worker: int = 0, progress=None) -> dict:
    """One worker: every frequency's study in turn, until each holds cfg.n_trials finished trials."""
    cfg.validate()
    storage = make_storage(cfg.storage, cfg.heartbeat_s)
    from piezo_env import Simulator

    sims = [Simulator(p) for p in cfg.twins()]   # the nominal twin, then the ensemble
    ran = {}
    prev = None
    for f in cfg.breakpoints():             # the stair row, then the sines ascending
        obj = Objective(cfg, f, sims, worker)
        start = prev if cfg.warm_start and prev is not None and _better_start(obj, prev, cfg, f) else None
        if cfg.batch > 0:
            got = {}
            ran[f] = optimize_batched(cfg, f, obj, storage, worker, start, progress, got)
            study = got["study"]            # its best: the in-memory copy, not a reload of the RDB study
        else:
            study = open_study(cfg, f, storage, worker, start)
            ran[f] = optimize_until(study, obj, cfg.n_trials, progress)
        if cfg.is_stair(f):
            continue                        # the sines do not start from the stair's gains
        try:
            best = best_feasible(study)
            prev = {k: best.params[k] for k in cfg.space() if k in best.params}
        except TuneError:
            prev = None
    return ran


def _better_start(obj: Objective, prev: dict, cfg: TuneConfig, freq_hz: float) -> bool:
    """Is the previous breakpoint's best a better (feasible) start at f than the thesis?

    Two evaluations without a trial (~10 ms): a neighbour's optimum can be far worse than the
    thesis at f, and CMA-ES started in a bad or infeasible region may not recover.
    """
    g_prev = gains_from_params(prev, cfg.sync_mode)
    if obj.margin(g_prev)[0] < cfg.min_margin:
        return False
    g_th = gains_from_params(thesis_start(cfg, freq_hz), cfg.sync_mode)
    return obj.evaluate(g_prev)[0] < obj.evaluate(g_th)[0]


#: environment variable that carries a worker's configuration (the storage URL may hold a password:
#: the environment of a process is readable by its user only, its argv by every local user)
CONFIG_ENV = "PIEZO_LAB_TUNE_CONFIG"
#: environment variable with the pid of the ``tune`` process that started a worker
PARENT_ENV = "PIEZO_LAB_TUNE_PARENT"


def die_with_parent(parent_pid: int | None) -> None:
    """Make this worker die with the process that started it: ``PR_SET_PDEATHSIG`` (Linux) plus a
    check that the parent is still the one that started us (it may have died before the prctl), and a
    watcher thread that polls the parent elsewhere (0.5 s)."""
    import signal
    import threading

    if parent_pid is None:
        return
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)          # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:
        os._exit(3)

    def watch():
        while True:
            time.sleep(0.5)
            if os.getppid() != parent_pid:
                os._exit(3)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _worker_main(argv) -> int:
    text = os.environ.pop(CONFIG_ENV, None) if argv and argv[0] == "-" else argv[0]
    if text is None:
        print(f"tuners.bo worker -: no configuration in ${CONFIG_ENV}", file=sys.stderr)
        return 2
    parent = os.environ.pop(PARENT_ENV, None)
    die_with_parent(int(parent) if parent else None)
    cfg = TuneConfig(**json.loads(text))
    worker = int(argv[1]) if len(argv) > 1 else 0
    ran = run_worker(cfg, worker)
    print(json.dumps({"worker": worker, "ran": {f"{f:g}": n for f, n in ran.items()}}), flush=True)
    return 0


def progress_bar_of(total: int, desc: str, unit: str = "trial"):
    """The tune's progress (:class:`piezo_env.progress.Progress`, the lab's one convention): a live
    bar when stderr is a terminal, else one summary line at the end (a log file gets no per-trial
    lines); nothing with ``piezo-lab -q``."""
    from piezo_env.progress import Progress

    return Progress(total, desc, unit)


def spawn_workers(cfg: TuneConfig, k: int, progress_bar: bool = True, poll_s: float = 1.0) -> list[tuple[int, dict]]:
    """Start k worker processes (``python -m tuners.bo worker CONFIG W``) and wait; the progress bar polls the storage.

    Returns ``(exit code, {"worker", "ran": {freq: trials run}})`` per worker.
    """
    env = dict(os.environ)
    env[CONFIG_ENV] = json.dumps(asdict(cfg))      # not in argv: the storage URL may hold a password
    env[PARENT_ENV] = str(os.getpid())
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    procs = [subprocess.Popen([sys.executable, "-m", "tuners.bo", "worker", "-", str(w)], env=env,
                              stdout=subprocess.PIPE, text=True) for w in range(k)]
    total = cfg.n_trials * len(cfg.breakpoints())
    bar = progress_bar_of(total, f"tune ({k} workers)") if progress_bar else None
    storage = make_storage(cfg.storage, None)
    error = None
    try:
        while any(p.poll() is None for p in procs):
            time.sleep(poll_s)
            if bar is not None:
                bar.n = min(total, _count_all(cfg, storage))
                bar.refresh()
    except BaseException as e:  # an interrupt: the bar says how far the workers got
        error = type(e)
        raise
    finally:
        for p in procs:
            if p.poll() is None:
                p.wait()
        if bar is not None:
            bar.n = min(total, _count_all(cfg, storage))
            bar.close(error=error)
    out = []
    for p in procs:
        text = p.stdout.read() if p.stdout else ""
        info = {}
        for line in text.splitlines():
            if line.startswith("{"):
                try:
                    info = json.loads(line)
                except json.JSONDecodeError:
                    pass
        out.append((p.returncode, info))
    return out


def _count_all(cfg, storage) -> int:
    import optuna

    n = 0
    for f in cfg.breakpoints():
        try:
            st = optuna.load_study(study_name=cfg.study_name(f), storage=storage)
        except KeyError:
            continue
        n += n_finished(st)
    return n


def study_summary(study) -> dict:
    from optuna.trial import TrialState

    ts = study.get_trials(deepcopy=False)
    by = {s.name: sum(1 for t in ts if t.state == s) for s in TrialState}
    feas = sum(1 for t in ts if t.state == TrialState.COMPLETE and is_feasible(t))
    return {"trials": by, "feasible_complete": feas}


def build_table(cfg: TuneConfig, wall_s: float | None = None, storage=None):
    """The GainTable of the best feasible trial per frequency, with margins and provenance."""
    import optuna

    from .gaintable import GainTable

    storage = storage if storage is not None else make_storage(cfg.storage, None)
    rows, studies, best = [], {}, {}
    for f in cfg.breakpoints():
        try:
            st = optuna.load_study(study_name=cfg.study_name(f), storage=storage)
        except KeyError:
            raise TuneError(f"no study {cfg.study_name(f)} in {redact(cfg.storage)}: run the tune first") from None
        t = best_feasible(st)
        rows.append(gains_from_params(t.params, cfg.sync_mode))
        studies[f"{f:g}"] = {"name": st.study_name, **study_summary(st)}
        ev = t.user_attrs.get("eval", {})
        best[f"{f:g}"] = {"trial": t.number, "objective": t.user_attrs.get("objective_nm", t.value),
                          "std_a_nm": ev.get("std_a_nm"), "std_b_nm": ev.get("std_b_nm"),
                          "sync_std_nm": ev.get("sync_std_nm"), "margin": t.user_attrs.get("margin")}
    params = _params(cfg.params_path)
    settings = {k: v for k, v in asdict(cfg).items() if k != "storage"}
    prov = {"tuner": f"optuna-{cfg.sampler}", "seed": cfg.seed, "study": studies,
            "params_digest": params.digest(), "storage": redact(cfg.storage), "settings": settings,
            "settings_hash": cfg.settings_hash(), "objective": (
                f"CVaR_{cfg.alpha:g} over seeds {cfg.seeds} of {cfg.paths}(std_A, std_B) + {cfg.w_sync:g}*sync_std [nm], "
                f"sine f, {cfg.duration_s:g} s, first {cfg.warmup_s:g} s unscored"),
            "constraint": (f"1/||T_I||inf >= {cfg.min_margin:g} (small_gain) and nominally stable"
                           + (f", on the nominal twin and {cfg.ensemble} drawn ones" if cfg.ensemble else "")
                           + (f", with up to {cfg.delay_uncertainty} extra samples of delay" if cfg.delay_uncertainty
                              else "")
                           + (f", with the plant gain x (1 +- {cfg.gain_uncertainty:g})" if cfg.gain_uncertainty
                              else "")),
            "best": best, "optuna_version": optuna.__version__,
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    if wall_s is not None:
        prov["wall_s"] = round(float(wall_s), 2)
    if cfg.stair_hz:
        prov["stair_row"] = f"the {cfg.stair_hz:g} Hz row is tuned on the stair (references.stair), the others on sines"
    return GainTable(cfg.breakpoints(), rows, cfg.sync_mode, prov, None, params=params)


def claim_run(cfg: TuneConfig):
    """Refuse a second copy of one tune on one SQLite file: both would run the same sampler seeds
    and so trials with identical parameters. Returns the open lock file (keep it until the end), or
    None for a server storage (PostgreSQL: copies on several machines are meant to share the studies;
    their workers then mix the host and pid into the sampler seed, see :func:`derived_seed`)."""
    import fcntl

    url = cfg.storage
    if not url.startswith("sqlite:///"):
        return None
    db = Path(url[len("sqlite:///"):])
    lock = db.with_name(db.name + f".{cfg.study_prefix}.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    fh = open(lock, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.seek(0)
        who = fh.read().strip() or "another process"
        fh.close()
        raise TuneError(f"storage {db}: another tune with study prefix {cfg.study_prefix!r} is running on it ({who}); "
                        "wait for it, or add workers to it with --workers, or use another --study-prefix") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"pid {os.getpid()}\n")
    fh.flush()
    return fh


def tune(cfg: TuneConfig, workers: int = 1, progress_bar: bool = True):
    """Run (or resume) the tune and return ``(GainTable, wall_s)``."""
    cfg.validate()
    if cfg.batch > 0 and workers > 1:
        raise TuneError(f"--batch {cfg.batch} with --workers {workers}: a batched tune runs one worker per study "
                        "(use --batch 0 for several workers sharing a study)")
    lock = claim_run(cfg)
    try:
        return _tune(cfg, workers, progress_bar)
    finally:
        if lock is not None:
            lock.close()


def _tune(cfg: TuneConfig, workers: int, progress_bar: bool):
    t0 = time.perf_counter()
    if workers <= 1:
        if progress_bar:
            with progress_bar_of(cfg.n_trials * len(cfg.breakpoints()), "tune") as bar:
                bar.n = _count_all(cfg, make_storage(cfg.storage, None))   # a resumed tune starts there
                bar.refresh()
                run_worker(cfg, 0, lambda tr: bar.update(1))
        else:
            run_worker(cfg, 0, None)
    else:
        make_storage(cfg.storage, None)       # create the tables once, before the workers race for it
        res = spawn_workers(cfg, workers, progress_bar)
        if any(c != 0 for c, _ in res):
            raise TuneError(f"worker exit codes {[c for c, _ in res]}: see the messages above")
    wall = time.perf_counter() - t0
    return build_table(cfg, wall), wall


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "worker":
        sys.exit(_worker_main(sys.argv[2:]))
    print("usage: python -m tuners.bo worker CONFIG_JSON [WORKER_INDEX]  (normally started by piezo-lab tune)")
    sys.exit(2)
