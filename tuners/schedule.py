"""Schedule-aware tuning: the rows of a gain table tuned together, judged as the controller runs them.

A scheduled controller runs ``table.gains_at(f)`` (PCHIP in ln f between the rows), not the rows.
Rows tuned one by one (:mod:`tuners.bo`) are independent optima, and the interpolation between
two of them can land in a bad place (the shipped independent-rows table is 2.3× the thesis's error
at 150 Hz, and its margin falls to 0.187 at 42 Hz, docs/TUNING.md). This stage starts from such a
table (``--knots`` adds rows first) and tunes its rows as one schedule:

* **blocks**: sweep by sweep, row by row, one CMA-ES study (Optuna's ``CmaEsSampler``, started at
  the current row, which is trial 0) of that row's gains (:meth:`TuneConfig.space`), the other rows
  fixed. PCHIP is local: a row moves only the references of its four neighbouring intervals
  (:meth:`ScheduleObjective.support`), and a block is scored on those;
* **objective**: over the stair and sines on the rows and between them (:func:`auto_grid`), the
  mean plus a hinge above 0.65 (:meth:`ScheduleObjective.score`, a sum over references, so a block's
  terms are the whole score's change) of the BO's own row risk: CVaR_α over the noise seeds of
  ``max(std_A/std_A⁰, std_B/std_B⁰) + w_sync·sync/sync⁰`` relative to the thesis schedule on the
  same seeds (:func:`tuners.bo.episode_cost` with ``paths="rel"``), for the interpolated gains;
* **constraint**: the robust margin 1/‖T_I‖∞ of the interpolated gains ≥ ``min_margin`` +
  ``margin_slack`` at every 2 Hz from 10 to 200 Hz, at the rows and at the grid, read by the
  batched :class:`piezo_env.stability.FastMargin` (a sampled peak: never below the exact margin,
  at most ~0.002 above it, which the slack covers). The result is re-checked with the exact
  ``small_gain`` at every 1 Hz (:data:`tuners.compare.DENSE_HZ`) and refused with a named error if that fails. A
  start that misses the margin is first repaired (:meth:`ScheduleObjective.repair`).

A block's trials run a CMA-ES generation at a time: all trials × seeds of one reference in ONE
kernel batch (:class:`tuners.bo.ChunkedBatch`), told to an in-memory study whose finished trials are
written to the RDB storage after each generation (``tuners.bo.add_trials_bulk``). A study's name
holds the settings, the twin's digest, the start table and the rows the block starts from, so a
rerun finds the finished blocks and resumes the one in flight, losing at most one generation.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Sequence

import numpy as np

from .bo import (BO_OBJECTIVE, PENALTY_NM, ChunkedBatch, TuneConfig, _params, add_trials_bulk, cvar, episode_cost,
                 gains_from_params, make_storage, redact, thesis_gains_at)
from .compare import DENSE_HZ, dense_margins
from .errors import TuneError

#: the band of the objective's grid and of the dense margin check (:data:`tuners.compare.DENSE_HZ`) [Hz];
#: a row below it is the stair row
GRID_BAND_HZ = (10.0, 200.0)


@dataclass
class ScheduleConfig:
    """Settings of one joint schedule tune.

    :param block_trials: trials of each row's block study (``batch`` per CMA-ES generation).
    :param sweeps: passes over the rows (a row's best depends on its neighbours).
    :param grid_hz: sine frequencies of the objective [Hz], or None (default): :func:`auto_grid` of the
        rows (the rows in 10-200 Hz and two points inside each interval). The stair (``references.stair``)
        is added when the table has a stair row (its lowest breakpoint below 10 Hz).
    :param seeds, duration_s, warmup_s, alpha, w_sync: the row risk's settings (default: the shipped
        BO table's, :data:`tuners.bo.BO_OBJECTIVE`).
    :param target, w_hinge: the objective's hinge (:meth:`ScheduleObjective.score`): each grid risk
        above ``target`` costs ``1 + w_hinge`` times as much (0.65: a risk of 0.65 is about 0.59× the
        thesis's error std plus the sync term 0.1 × ~0.6; the target is ≤ 0.7×).
    :param knots_hz: breakpoints to add to the start table [Hz] (their rows start at the start table's
        interpolated gains): where the rows are far apart, a knot lets the search shape the schedule there.
    :param min_margin: the robust margin every interpolated point keeps (1/‖T_I‖∞, thesis 0.236).
    :param margin_slack: added to ``min_margin`` in the search (FastMargin can read up to ~0.002 high).
    :param sigma0: CMA-ES initial step in Optuna's 0-1 transformed box (the row tuner uses 0.15 from
        the thesis). A block starts at a tuned row, where the error has narrow valleys (Ki): with 0.1 the
        median trial of a block scored 1.2-11× its start, and 10 of 14 blocks found nothing better in 240
        trials; with 0.03, 19 of 21 blocks improved (docs/TUNING.md).
    :param tune_outer: the rows include Kp, Ki, β_f (as the shipped tables).
    :param batch: trials per generation (CMA-ES popsize; one kernel batch per grid frequency).
    """

    block_trials: int = 240
    sweeps: int = 2
    grid_hz: list | None = None
    seeds: list = field(default_factory=lambda: list(BO_OBJECTIVE["seeds"]))
    duration_s: float = BO_OBJECTIVE["duration_s"]
    warmup_s: float = BO_OBJECTIVE["warmup_s"]
    alpha: float = BO_OBJECTIVE["alpha"]
    w_sync: float = BO_OBJECTIVE["w_sync"]
    target: float = 0.65
    w_hinge: float = 5.0
    knots_hz: list = field(default_factory=list)
    min_margin: float = 0.2
    margin_slack: float = 0.005
    sigma0: float = 0.03
    tune_outer: bool = True
    sync_mode: str = "stage2"
    seed: int = 0
    batch: int = 24
    storage: str = "sqlite:///out/tune.db"
    params_path: str | None = None
    study_prefix: str = "schedule"

    def validate(self) -> "ScheduleConfig":
        if not (isinstance(self.block_trials, int) and self.block_trials >= 1):
            raise TuneError(f"schedule block_trials = {self.block_trials!r}: must be an integer >= 1")
        if not (isinstance(self.sweeps, int) and self.sweeps >= 1):
            raise TuneError(f"schedule sweeps = {self.sweeps!r}: must be an integer >= 1")
        if not (isinstance(self.batch, int) and self.batch >= 2):
            raise TuneError(f"schedule batch = {self.batch!r}: must be an integer >= 2 (a CMA-ES generation)")
        if self.grid_hz is not None:
            g = [float(f) for f in self.grid_hz]
            if not g or any(not (math.isfinite(f) and 0 < f < 2500.0) for f in g):
                raise TuneError(f"schedule grid_hz = {self.grid_hz!r}: needs frequencies in (0, 2500) Hz")
            self.grid_hz = sorted(set(g))
        k = [float(f) for f in self.knots_hz]
        if any(not (math.isfinite(f) and 0 < f < 2500.0) for f in k):
            raise TuneError(f"schedule knots_hz = {self.knots_hz!r}: needs frequencies in (0, 2500) Hz")
        self.knots_hz = sorted(set(k))
        if not (self.w_hinge >= 0 and math.isfinite(self.target)):
            raise TuneError(f"w_hinge = {self.w_hinge}, target = {self.target}: need w_hinge >= 0 and a finite target")
        if not self.seeds:
            raise TuneError("schedule seeds: at least one noise seed")
        if not (0.0 < self.min_margin < 1.0) or not (0.0 <= self.margin_slack < 0.1):
            raise TuneError(f"min_margin = {self.min_margin}, margin_slack = {self.margin_slack}: need 0 < min_margin < 1 "
                            "and 0 <= margin_slack < 0.1")
        if not (0.0 < self.sigma0 <= 0.5):
            raise TuneError(f"sigma0 = {self.sigma0}: must be in (0, 0.5] (Optuna's 0-1 transformed box)")
        return self

    def row_config(self) -> TuneConfig:
        """The row tuner's settings with the same objective (its search space and thesis rows)."""
        return TuneConfig(frequencies_hz=[30.0], seeds=list(self.seeds), duration_s=self.duration_s,
                          warmup_s=self.warmup_s, alpha=self.alpha, w_sync=self.w_sync, paths="rel",
                          min_margin=self.min_margin, tune_outer=self.tune_outer, sync_mode=self.sync_mode,
                          params_path=self.params_path).validate()


def auto_grid(breakpoints_hz: Sequence[float], band_hz: tuple = GRID_BAND_HZ, between: int = 2) -> list[float]:
    """The objective's sines [Hz] for a table's rows: the band's ends, every row inside the band, and
    ``between`` points inside each interval between them, equally spaced in ln f (where PCHIP
    interpolates), rounded to 0.1 Hz. With rows at grid points only, a tune would score the rows alone
    and the schedule between them not at all, so every interval gets points of its own."""
    lo, hi = band_hz
    anchors = sorted({lo, hi} | {float(f) for f in breakpoints_hz if lo <= f <= hi})
    out = set(anchors)
    for a, b in zip(anchors[:-1], anchors[1:]):
        for i in range(1, between + 1):
            out.add(round(math.exp(math.log(a) + (math.log(b) - math.log(a)) * i / (between + 1)), 1))
    return sorted(out)


def table_digest(table) -> str:
    """A digest of a table's breakpoints and gains (what the joint study starts from)."""
    d = {"bp": [float(f) for f in table.breakpoints_hz], "gains": [g.as_dict() for g in table.gains]}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()[:10]


def study_name(cfg: ScheduleConfig, start) -> str:
    d = {k: v for k, v in asdict(cfg).items() if k not in ("block_trials", "sweeps", "storage", "params_path",
                                                         "study_prefix")}
    d["params_digest"] = _params(cfg.params_path).digest()
    d["start"] = table_digest(start)
    return f"{cfg.study_prefix}-{hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]}"


def _schedule(bp, rows, sync_mode: str):
    """A GainTable of trial rows for interpolation only (its margins are computed by the caller)."""
    from .gaintable import GainTable

    return GainTable(bp, rows, sync_mode, {"tuner": "schedule-trial", "params_digest": None},
                     margins=[1.0] * len(rows))


def with_knots(table, knots_hz: Sequence[float], params=None):
    """``table`` with rows added at ``knots_hz`` [Hz] (each the table's interpolated gains there; the
    margins recomputed), or ``table`` itself when every knot is a row already."""
    from .gaintable import GainTable

    new = [float(f) for f in knots_hz if float(f) not in table.breakpoints_hz]
    if not new:
        return table
    bp = sorted(set(table.breakpoints_hz) | set(new))
    rows = [table.gains[table.breakpoints_hz.index(f)] if f in table.breakpoints_hz else table.gains_at(f) for f in bp]
    return GainTable(bp, rows, table.sync_mode, dict(table.provenance, knots_added_hz=new), None, params=params)


class ScheduleObjective:
    """Scores schedules of one set of breakpoints: interpolated gains → grid risks and dense margins."""

    def __init__(self, cfg: ScheduleConfig, breakpoints_hz: Sequence[float], sim=None):
        from piezo_env import Simulator, references
        from piezo_env.stability import FastMargin

        self.cfg = cfg
        self.rc = cfg.row_config()
        self.space = self.rc.space()
        self.bp = [float(f) for f in breakpoints_hz]
        self.sim = sim if sim is not None else Simulator(_params(cfg.params_path))
        self.fast = FastMargin(self.sim.params, cfg.sync_mode)
        self.has_stair = self.bp[0] < GRID_BAND_HZ[0]
        #: the objective's sines [Hz]
        self.grid_hz = list(cfg.grid_hz) if cfg.grid_hz is not None else auto_grid(self.bp)
        self.refs = ([references.stair()] if self.has_stair else []) + \
            [references.sine(f, cfg.duration_s, warmup_s=cfg.warmup_s) for f in self.grid_hz]
        #: the objective's references [Hz] (0 = the stair, run with ``gains_at(0)``)
        self.ref_hz = ([0.0] if self.has_stair else []) + list(self.grid_hz)
        #: the exact check's grid (every 1 Hz, and the rows); the search reads every 2 Hz, the rows and
        #: the objective's grid (the margin of PCHIP-interpolated gains is smooth in f; the slack and the
        #: exact check on :attr:`margin_hz` cover what lies between)
        self.margin_hz = sorted(set(DENSE_HZ) | set(f for f in self.bp if f >= 1.0))
        self.search_hz = sorted(set(DENSE_HZ[::2]) | set(f for f in self.bp if f >= 1.0) | set(self.grid_hz))
        ns = len(cfg.seeds)
        self.base = []                      # the thesis schedule on the same seeds, per grid reference
        for f, ref in zip(self.ref_hz, self.refs):
            g0 = thesis_gains_at(self.rc, f)
            self.base.append(ChunkedBatch(self.sim, ref, [g0] * ns, cfg.seeds).advance(ref.n))

    # -- schedules ------------------------------------------------------------
    def table(self, rows):
        return _schedule(self.bp, rows, self.cfg.sync_mode)

    def row(self, params: dict):
        return gains_from_params({k: params[k] for k in self.space}, self.cfg.sync_mode)

    def x0(self, row) -> dict:
        """A row's tuned gains, clipped into the search box (a block study's start)."""
        d = row.as_dict()
        return {k: float(min(max(d[k], lo), hi)) for k, (lo, hi, *_r) in self.space.items()}

    def interpolate(self, tables, freqs_hz=None) -> list[dict]:
        """Each table's gains at ``freqs_hz`` (default: the stair (0.0), the search's margin grid and the
        objective's grid)."""
        fs = sorted(set(self.search_hz) | set(self.ref_hz)) if freqs_hz is None else list(freqs_hz)
        return [{f: t.gains_at(f) for f in fs} for t in tables]

    def support(self, rows, k: int) -> tuple[list[int], list[float]]:
        """(indices into :attr:`ref_hz`, frequencies of :attr:`search_hz`) whose gains depend on row ``k``
        (PCHIP is local: a row moves the four intervals around it). Found by moving every gain of row k
        and seeing which interpolated gains change, so it holds for any interpolation the table uses."""
        fs = sorted(set(self.search_hz) | set(self.ref_hz))
        moved = list(rows)
        d = rows[k].as_dict()
        moved[k] = gains_from_params({key: (d[key] * 0.97 if key.startswith(("beta", "k_a")) else d[key] * 0.9 + 1e-3)
                                      for key in self.space}, self.cfg.sync_mode)
        a, b = self.interpolate([self.table(rows), self.table(moved)], fs)
        hit = {f for f in fs if a[f] != b[f]}
        return [j for j, f in enumerate(self.ref_hz) if f in hit], [f for f in self.search_hz if f in hit]

    # -- scores ---------------------------------------------------------------
    def dense_margin(self, gains: list[dict], freqs_hz=None) -> np.ndarray:
        """The smallest FastMargin of each table's interpolated gains over ``freqs_hz`` (default
        :attr:`search_hz`)."""
        fs = self.search_hz if freqs_hz is None else list(freqs_hz)
        if not fs:
            return np.full(len(gains), np.inf)
        gs = [g[f] for g in gains for f in fs]
        m = self.fast(*(np.array([getattr(g, k) for g in gs]) for k in ("kp", "ki", "beta_f", "sync_kp", "sync_ki")))
        return m.reshape(len(gains), len(fs)).min(axis=1)

    def risks(self, gains: list[dict], refs_idx=None) -> np.ndarray:
        """[n tables, n references] CVaR risk of each table's interpolated gains at the references
        ``refs_idx`` (default all of :attr:`ref_hz`), one kernel batch per reference."""
        idx = range(len(self.refs)) if refs_idx is None else list(refs_idx)
        ns, n = len(self.cfg.seeds), len(gains)
        out = np.full((n, len(idx)), np.inf)
        for col, j in enumerate(idx):
            if n == 0:
                break
            f, ref = self.ref_hz[j], self.refs[j]
            gl = [g[f] for g in gains for _ in range(ns)]
            ms = ChunkedBatch(self.sim, ref, gl, list(self.cfg.seeds) * n).advance(ref.n)
            for i in range(n):
                costs = [episode_cost(m, self.cfg.w_sync, "rel", b) for m, b in zip(ms[i * ns:(i + 1) * ns], self.base[j])]
                out[i, col] = cvar(costs, self.cfg.alpha)
        return out

    def terms(self, risks) -> np.ndarray:
        """Each reference's share of :meth:`score`: ``(r + w_hinge·max(0, r − τ)) / n_references``."""
        r = np.asarray(risks, float)
        return (r + self.cfg.w_hinge * np.maximum(r - self.cfg.target, 0.0)) / len(self.refs)

    def score(self, risks) -> float:
        """The schedule's objective from its risks r_f at all references: ``mean(r) + w_hinge·mean(max(0,
        r − τ))`` (τ = ``target``). The mean pushes every frequency down; the hinge makes each frequency
        above τ cost more, so the search neither gives up a frequency nor buys the worst one with all the
        others (a plain max did, see docs/TUNING.md). A sum over references: a row's block study
        minimises the terms of the references it moves, which is the same as the whole score."""
        return float(np.sum(self.terms(risks)))

    def run_block(self, study, trials, rows, k: int, refs_idx, mhz) -> None:
        """Evaluate asked trials of row ``k`` (the other rows fixed) and tell the study: the score terms
        of the references row k moves, plus the row tuner's penalty (:data:`tuners.bo.PENALTY_NM` ×
        (1 + violation / min_margin)) when the margin over the frequencies it moves is short."""
        from optuna.trial import TrialState

        cfg = self.cfg
        tables = []
        for t in trials:
            rk = list(rows)
            rk[k] = self.row({key: t.suggest_float(key, lo, hi, log=log)
                              for key, (lo, hi, log, _u, _d) in self.space.items()})
            tables.append(self.table(rk))
        fs = sorted(set(mhz) | {self.ref_hz[j] for j in refs_idx})
        gains = self.interpolate(tables, fs)
        dm = self.dense_margin(gains, mhz)
        need = cfg.min_margin + cfg.margin_slack
        risk = self.risks(gains, refs_idx)
        for i, t in enumerate(trials):
            c = float(need - dm[i])
            t.set_user_attr("constraint", c)
            t.set_user_attr("margin", float(dm[i]))
            t.set_user_attr("risk_per_hz", {f"{self.ref_hz[j]:g}": float(v) for j, v in zip(refs_idx, risk[i])})
            value = float(np.sum(self.terms(risk[i])))
            if c <= 0:
                t.set_user_attr("objective", value)
            else:
                value += PENALTY_NM * (1.0 + c / cfg.min_margin)
            if not math.isfinite(value):
                study.tell(t, state=TrialState.FAIL)
            else:
                study.tell(t, value)

    def repair(self, table, need: float, steps: int = 12):
        """``(rows, t)``: the table's rows with their loop gains (Kp, Ki, β_f, sync Dp, Di, the only ones the
        margin depends on) blended toward the thesis schedule's at each row, ``(1 − t)·row + t·thesis``,
        with the smallest ``t`` (bisection, ``steps`` halvings) whose search margin reaches ``need``; K_A
        and β1 are kept. ``t = 0`` when the table already keeps it. The thesis schedule keeps 0.236."""
        lin = ("kp", "ki", "beta_f", "sync_kp", "sync_ki")
        th = [thesis_gains_at(self.rc, 0.0 if f < GRID_BAND_HZ[0] else f).as_dict() for f in self.bp]

        def blend(t):
            rows = []
            for g, h in zip(table.gains, th):
                d = g.as_dict()
                rows.append(self.row({k: ((1 - t) * d[k] + t * h[k]) if k in lin else d[k] for k in self.space}))
            return rows

        def ok(t):
            return float(self.dense_margin(self.interpolate([self.table(blend(t))]))[0]) >= need

        if ok(0.0):
            return list(table.gains), 0.0
        if not ok(1.0):
            raise TuneError(f"even the thesis schedule's loop gains do not keep the margin {need:g} (min_margin + "
                            "margin_slack) on this twin: lower --min-margin")
        lo, hi = 0.0, 1.0
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            lo, hi = (lo, mid) if ok(mid) else (mid, hi)
        return blend(hi), hi


def _rows_digest(rows) -> str:
    return hashlib.sha256(json.dumps([g.as_dict() for g in rows], sort_keys=True, default=str).encode()).hexdigest()[:10]


def tune_schedule(start, cfg: ScheduleConfig, progress=None):
    """Run (or resume) the block studies from the table ``start``; returns ``(GainTable, report)``.

    Sweep by sweep, row by row (ascending frequency), one CMA-ES study of that row's gains with the
    other rows fixed, scored on the references the row moves (:meth:`ScheduleObjective.support`); its
    best feasible trial replaces the row. Trial 0 of each study is the current row, so no block makes
    the score worse. A study's name holds the settings, the twin and the rows it started from: a rerun
    finds the finished studies, resumes the one in flight (a kill loses at most one generation) and
    gives the same table. The report has the start's and the result's risks, scores and dense margins.
    """
    import warnings

    import optuna
    from optuna.storages import InMemoryStorage
    from optuna.trial import TrialState

    cfg.validate()
    t0 = time.perf_counter()
    if start.sync_mode != cfg.sync_mode:
        raise TuneError(f"the start table's sync mode is {start.sync_mode!r}, the schedule tune's {cfg.sync_mode!r}")
    params = _params(cfg.params_path)
    knotted = with_knots(start, cfg.knots_hz, params)
    obj = ScheduleObjective(cfg, knotted.breakpoints_hz)
    need = cfg.min_margin + cfg.margin_slack
    rows, t_repair = obj.repair(knotted, need)
    repaired = obj.score(obj.risks(obj.interpolate([obj.table(rows)]))[0])
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = make_storage(cfg.storage, None)
    prefix = study_name(cfg, start)
    blocks = []
    for sweep in range(cfg.sweeps):
        for k in range(len(rows)):
            refs_idx, mhz = obj.support(rows, k)
            name = f"{prefix}-s{sweep}-{obj.bp[k]:g}Hz-{_rows_digest(rows)}"
            rdb = optuna.create_study(storage=storage, study_name=name, direction="minimize", load_if_exists=True)
            done = [t for t in rdb.get_trials(deepcopy=True) if t.state.is_finished()]
            x0 = obj.x0(rows[k])
            seed = int.from_bytes(hashlib.sha256(f"{cfg.seed}/{sweep}/{k}/{len(done)}".encode()).digest()[:4], "little")
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FutureWarning)
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                sampler = optuna.samplers.CmaEsSampler(x0=x0, sigma0=cfg.sigma0, seed=seed, popsize=cfg.batch,
                                                       n_startup_trials=1, warn_independent_sampling=False)
            mem = optuna.create_study(storage=InMemoryStorage(), sampler=sampler, direction="minimize")
            mem.add_trials(done)
            if not done:
                mem.enqueue_trial(x0, user_attrs={"start": "the current row"})
            remaining = cfg.block_trials - len(done)
            if progress is not None and done:
                progress(min(len(done), cfg.block_trials))      # finished in an earlier run
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                while remaining > 0:
                    n = min(cfg.batch, remaining)
                    trials = [mem.ask() for _ in range(n)]
                    obj.run_block(mem, trials, rows, k, refs_idx, mhz)
                    told = {t.number for t in trials}
                    add_trials_bulk(rdb, [t for t in mem.get_trials(deepcopy=False) if t.number in told])
                    remaining -= n
                    if progress is not None:
                        progress(n)
            feas = [t for t in mem.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)) if "objective" in t.user_attrs]
            if not feas:
                raise TuneError(f"schedule block {name}: no trial kept the margin {need:g}; its start row did not "
                                "either (a bug: the repaired start keeps it)")
            best = min(feas, key=lambda t: t.user_attrs["objective"])
            first = next((t for t in feas if t.number == 0), None)
            blocks.append({"sweep": sweep, "row_hz": obj.bp[k], "study": name, "trial": best.number,
                           "references_hz": [obj.ref_hz[j] for j in refs_idx],
                           "terms_before": None if first is None else first.user_attrs["objective"],
                           "terms_after": best.user_attrs["objective"]})
            rows[k] = obj.row(best.params)
    table, report = _result(obj, cfg, start, rows, t_repair, blocks, prefix, time.perf_counter() - t0)
    report["repaired_objective"] = repaired
    return table, report


def _result(obj: ScheduleObjective, cfg: ScheduleConfig, start, rows, t_repair: float, blocks, prefix: str,
            wall_s: float):
    """The tuned rows as a GainTable, re-checked with the exact margin at every 1 Hz from 10 to 200 Hz."""
    import optuna

    from .gaintable import GainTable

    params = obj.sim.params
    table = GainTable(obj.bp, rows, cfg.sync_mode, {"tuner": "schedule"}, None, params=params)
    dm = dense_margins(table, params, obj.margin_hz, cfg.min_margin)
    if dm["below"]:
        raise TuneError(f"schedule {prefix}: the exact margin falls to {dm['min_margin']:.4f} at {dm['at_hz']:g} Hz, "
                        f"below {cfg.min_margin:g}, where the search read at least {cfg.min_margin + cfg.margin_slack:g}: "
                        "raise margin_slack")
    start_risk = obj.risks(obj.interpolate([start]))[0]
    risk = obj.risks(obj.interpolate([table]))[0]
    hz = [f"{f:g}" if f > 0 else "stair" for f in obj.ref_hz]
    prov = {"tuner": "optuna-cmaes-schedule", "seed": cfg.seed, "params_digest": params.digest(),
            "study": {"prefix": prefix, "blocks": blocks}, "storage": redact(cfg.storage),
            "settings": {k: v for k, v in asdict(cfg).items() if k != "storage"},
            "start": {"tuner": start.provenance.get("tuner"), "params_digest": start.provenance.get("params_digest"),
                      "table_digest": table_digest(start), "repair_blend": t_repair, "table": start.to_dict()},
            "objective": (f"mean + {cfg.w_hinge:g} x mean(max(0, r - {cfg.target:g})) of r = CVaR_{cfg.alpha:g} over seeds "
                          f"{cfg.seeds} of rel(std_A, std_B) + {cfg.w_sync:g}*sync_std at the stair and {len(obj.grid_hz)} "
                          f"sines {obj.grid_hz} Hz ({cfg.duration_s:g} s), the interpolated gains"),
            "constraint": f"1/||T_I||inf >= {cfg.min_margin:g} (small_gain) at every 1 Hz from 10 to 200 Hz and at the rows",
            "risk_per_hz": dict(zip(hz, map(float, risk))),
            "dense_margin": {"min": dm["min_margin"], "at_hz": dm["at_hz"]},
            "optuna_version": optuna.__version__, "wall_s": round(float(wall_s), 2),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    table = GainTable(obj.bp, rows, cfg.sync_mode, prov, table.margins, params=params, hinf=table.hinf)
    report = {"study": prefix, "wall_s": wall_s, "objective": obj.score(risk), "start_objective": obj.score(start_risk),
              "risk_per_hz": dict(zip(hz, map(float, risk))), "start_risk_per_hz": dict(zip(hz, map(float, start_risk))),
              "dense_margin": dm, "repair_blend": t_repair, "blocks": blocks}
    return table, report
