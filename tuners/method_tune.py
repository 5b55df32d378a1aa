"""``piezo-lab tune --method NAME``: every compared method tuned with the same budget (issue 17).

A method's tunable gains are its box in :data:`baselines.spaces.PARAMETER_SPACES`; ``thesis``
is the thesis's own controller with the box the existing tuner searches (``GAIN_BOUNDS``: the
compensator, the sync PI and, as with ``--tune-outer``, the outer PI and F(z)). Each method is
tuned per reference (the thesis's four: stair, 30, 60, 100 Hz) by ONE recipe, the same for all:

* the same sampler (``tuners.bo.make_sampler``, seeded per reference by ``tuners.bo.derived_seed``
  from ``--seed``: the method's name is not part of the seed), the same number of trials, the same
  training noise seeds (``--seeds``, default 100-103: distinct from the held-out seeds 0, 1, 2 that
  ``evaluate`` reports on), the same cost (``tuners.bo.episode_cost``: max(std A, std B) +
  w_sync·sync std [nm], CVaR_α over the seeds), the same episode (0.5 s sines, first 0.1 s unscored;
  the 1.3 s stair);
* trial 0 is the method's published point (``baselines.spaces.published_point``), so the tuned
  point scores at most the published one on the training seeds;
* the robust-stability constraint 1/‖T_I‖∞ ≥ ``--min-margin`` (``piezo_env.stability.small_gain``)
  wherever :data:`baselines.spaces.ROBUST_STABILITY` says it applies (and for ``thesis``); a trial
  that violates it is recorded and never picked (TPE/GP read it through Optuna's constraints API,
  CMA-ES gets the tuner's penalty). Where it does not apply, the output says so and why.
* no pruning: the compared loops (``baselines.ccc``, ``dob``, ``fuzzy``) run whole episodes, so
  every method's trials run whole episodes.

Trials run through each method's own runner (``Baseline.run``), ``--batch`` points at a time in
one call. Studies live in ``--storage`` (SQLite by default, as ``tune``): a rerun resumes them.
Output: a ``piezo-lab-tuned-methods/1`` JSON (:func:`save`), read by ``piezo-lab evaluate
--baseline all --tuned FILE`` (:mod:`baselines.tuned`).
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from types import SimpleNamespace

import numpy as np

from baselines.spaces import baseline_at
from baselines.tuned import FORMAT

from .bo import (DEFAULT_STORAGE, PENALTY_NM, TuneConfig, TuneError, add_trials_bulk, claim_run, cvar,
                 derived_seed, episode_cost, make_sampler, make_storage, redact)

#: the references each method is tuned at (the thesis's four)
REFERENCES = ("stair", "sine30", "sine60", "sine100")
THESIS = "thesis"
THESIS_CONSTRAINT = "applies: the thesis's loop, sync mode stage2 (as tune)"
_TUNE = TuneConfig()


def method_names() -> list[str]:
    """``thesis``, then every method of ``PARAMETER_SPACES`` (read when called: new entries are picked up)."""
    from baselines.spaces import PARAMETER_SPACES

    return [THESIS] + [m for m in PARAMETER_SPACES if m != THESIS]


def resolve_methods(text: str) -> list[str]:
    """``all``, one name or a comma-separated list; an unknown name is a TuneError naming the known ones."""
    known = method_names()
    names = known if text == "all" else [s.strip() for s in text.split(",") if s.strip()]
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise TuneError(f"--method {text!r}: unknown method {', '.join(map(repr, bad)) or '(none given)'}; "
                        f"known: {', '.join(known)}, or all")
    return list(dict.fromkeys(names))


def space(method: str) -> dict:
    """The method's box: ``name -> (low, high, log, unit, description)``."""
    if method == THESIS:
        from piezo_env.control.gains import GAIN_BOUNDS

        return dict(GAIN_BOUNDS)
    from baselines.spaces import PARAMETER_SPACES

    return dict(PARAMETER_SPACES[method])


def integer_params() -> frozenset:
    from baselines.spaces import INTEGER

    return INTEGER


def constraint_text(method: str) -> str:
    if method == THESIS:
        return THESIS_CONSTRAINT
    from baselines.spaces import ROBUST_STABILITY

    return ROBUST_STABILITY.get(method, "not applicable: no entry in ROBUST_STABILITY")


def constrained(method: str) -> bool:
    """Does the robust-stability constraint apply (ROBUST_STABILITY's text starts with 'applies')?"""
    return constraint_text(method).startswith("applies")


def published_start(method: str, reference: str) -> dict:
    """The method's published (default) point at ``reference``, clipped into its box."""
    if method == THESIS:
        from baselines.thesis import thesis_gains

        g = thesis_gains(reference, "lin_sync").as_dict()
        pt = {k: g[k] for k in space(THESIS)}
    else:
        from baselines.spaces import published_point

        pt = published_point(method, reference)
    out = {}
    for k, (lo, hi, *_r) in space(method).items():
        v = min(max(float(pt[k]), lo), hi)
        out[k] = int(round(v)) if k in integer_params() else v
    return out


def training_reference(reference: str, duration_s: float, warmup_s: float = 0.1):
    """The reference a trial runs: the stair (1.3 s, as tune's stair row), or a sine of ``duration_s``."""
    from piezo_env import references

    if reference == "stair":
        return references.stair()
    return references.sine(float(reference[4:]), duration_s, warmup_s=warmup_s)


@dataclass
class MethodTuneConfig:
    """One recipe for every method (all fields but the run controls name the studies)."""

    methods: list = field(default_factory=lambda: [THESIS])
    n_trials: int = 100
    # the recipe fields: tune's own defaults (tuners.bo.TuneConfig), so that one recipe is the lab's
    sampler: str = _TUNE.sampler
    seed: int = _TUNE.seed
    seeds: list = field(default_factory=lambda: list(_TUNE.seeds))
    duration_s: float = _TUNE.duration_s
    warmup_s: float = _TUNE.warmup_s
    alpha: float = _TUNE.alpha
    w_sync: float = _TUNE.w_sync
    paths: str = _TUNE.paths
    min_margin: float = _TUNE.min_margin
    enqueue_published: bool = True
    storage: str = DEFAULT_STORAGE
    study_prefix: str = _TUNE.study_prefix
    params_path: str | None = None
    batch: int = 1
    references: list = field(default_factory=lambda: list(REFERENCES))

    def validate(self) -> "MethodTuneConfig":
        """The checks of ``tune`` on the shared fields (``TuneConfig.validate``), then this command's own."""
        if self.paths == "rel":
            raise TuneError("--paths rel with --method: max or mean (rel is relative to the thesis table, which "
                            "would favour the thesis's own structure)")
        TuneConfig(n_trials=self.n_trials, sampler=self.sampler, seed=self.seed, seeds=self.seeds,
                   duration_s=self.duration_s, warmup_s=self.warmup_s, alpha=self.alpha, w_sync=self.w_sync,
                   paths=self.paths, min_margin=self.min_margin).validate()
        if isinstance(self.batch, bool) or not isinstance(self.batch, int) or not 1 <= self.batch <= 256:
            raise TuneError(f"--batch {self.batch!r}: 1-256 trials per runner call with --method")
        bad = [r for r in self.references if r not in REFERENCES]
        if bad or not self.references:
            raise TuneError(f"references {bad}: use some of {REFERENCES}")
        return self

    def recipe(self) -> dict:
        """What makes the tune the same for every method (the study hash, without the method)."""
        d = asdict(self)
        for k in ("methods", "n_trials", "storage", "study_prefix", "batch", "references", "params_path"):
            d.pop(k)
        d["params_digest"] = _params(self.params_path).digest()
        return d

    def study_name(self, method: str, reference: str) -> str:
        d = self.recipe() | {"method": method, "space": {k: list(v[:3]) for k, v in space(method).items()}}
        h = hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]
        return f"{self.study_prefix}-method-{method}-{reference}-{h}"


def _params(path):
    from piezo_env.params import TwinParams

    return TwinParams.load(path) if path else TwinParams()


class MethodObjective:
    """Scores points of one method at one reference on the training seeds."""

    def __init__(self, cfg: MethodTuneConfig, method: str, reference: str, sim):
        self.cfg, self.method, self.reference, self.sim = cfg, method, reference, sim
        self.ref = training_reference(reference, cfg.duration_s, cfg.warmup_s)
        self.space = space(method)
        self.ints = integer_params()
        self.constrained = constrained(method)
        self.penalise = cfg.sampler == "cmaes"
        from baselines.methods import get

        self.runner = get(method)          # baseline_with keeps the runner; one call for many points

    def suggest(self, trial) -> dict:
        out = {}
        for k, (lo, hi, log, _u, _d) in self.space.items():
            if k in self.ints:
                out[k] = trial.suggest_int(k, int(lo), int(hi), log=log)
            else:
                out[k] = trial.suggest_float(k, lo, hi, log=log)
        return out

    def margin(self, gains) -> float:
        from piezo_env.stability import small_gain

        # a method with its own gains type names the thesis gains of its certified linear loop
        if hasattr(gains, "linear_model_gains"):
            gains = gains.linear_model_gains()
        return float(small_gain(gains, self.sim.params, with_margins=False)["max_relative_uncertainty"])

    def score(self, points: list[dict]) -> list[dict]:
        """Risk [nm] and mean metrics of each point, all points × seeds in one runner call."""
        ns = len(self.cfg.seeds)
        gains, ffs, out = [], [], []
        for p in points:
            b = baseline_at(self.method, p)
            g = b.gains(self.reference)
            ff = b.feedforward(self.sim, self.ref) if b.feedforward else None
            gains += [g] * ns
            ffs += [ff] * ns
            out.append({"gains": g})
        any_ff = any(f is not None for f in ffs)
        runs = self.runner.run(self.sim, [self.ref] * len(gains), gains, list(self.cfg.seeds) * len(points),
                               record=False, u_ff=ffs if any_ff else None)
        for i, o in enumerate(out):
            ms = [r.metrics for r in runs[i * ns:(i + 1) * ns]]
            costs = [episode_cost(m, self.cfg.w_sync, self.cfg.paths) for m in ms]
            o.update(risk=cvar(costs, self.cfg.alpha),
                     std_a_nm=float(np.mean([m["error_std_nm"]["a"] for m in ms])),
                     std_b_nm=float(np.mean([m["error_std_nm"]["b"] for m in ms])),
                     sync_std_nm=float(np.mean([m["sync_std_nm"] for m in ms])),
                     diverged=any(m["diverged"] for m in ms))
        return out

    def run_batch(self, study, trials) -> None:
        """Suggest, constrain, score and tell ``trials`` (asked from ``study``)."""
        from optuna.trial import TrialState

        points = [self.suggest(t) for t in trials]
        scores = self.score(points)
        for t, p, s in zip(trials, points, scores):
            c = None
            if self.constrained:
                m = self.margin(s["gains"])
                c = self.cfg.min_margin - m if m > 0 else self.cfg.min_margin + 1.0
                t.set_user_attr("constraint", c)
                t.set_user_attr("margin", m if math.isfinite(m) else None)
                t.set_constraint("robust_margin", c)
            t.set_user_attr("eval", {k: s[k] for k in ("std_a_nm", "std_b_nm", "sync_std_nm", "diverged")})
            t.set_user_attr("objective_nm", s["risk"])
            value = s["risk"] + (PENALTY_NM * (1.0 + c / max(self.cfg.min_margin, 1e-3))
                                 if self.penalise and c is not None and c > 0 else 0.0)
            if not math.isfinite(value):
                study.tell(t, state=TrialState.FAIL)
            else:
                study.tell(t, value)


def feasible(trial, is_constrained: bool) -> bool:
    """A COMPLETE trial that did not diverge and, where the constraint applies, satisfies it."""
    if (trial.user_attrs.get("eval") or {}).get("diverged"):
        return False
    if not is_constrained:
        return True
    c = trial.user_attrs.get("constraint")
    return c is not None and math.isfinite(c) and c <= 0.0


def tune_one(cfg: MethodTuneConfig, method: str, reference: str, sim, storage, progress=None) -> dict:
    """Run (or resume) one study until it holds ``cfg.n_trials`` finished trials; its result row."""
    import warnings

    import optuna
    from optuna.storages import InMemoryStorage
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    obj = MethodObjective(cfg, method, reference, sim)
    name = cfg.study_name(method, reference)
    rdb = optuna.create_study(storage=storage, study_name=name, direction="minimize", load_if_exists=True)
    done = [t for t in rdb.get_trials(deepcopy=True) if t.state.is_finished()]
    n_done = sum(1 for t in done if t.state in (TrialState.COMPLETE, TrialState.PRUNED))
    start = published_start(method, reference)
    n_startup = max(3, min(10, cfg.n_trials // 3))
    # the same seed for every method: derived from --seed and the reference only
    sampler = make_sampler(cfg.sampler, derived_seed(cfg.seed, _ref_hz(reference), 0) + len(done), n_startup,
                           start if cfg.enqueue_published else None)
    mem = optuna.create_study(storage=InMemoryStorage(), sampler=sampler, direction="minimize")
    mem.add_trials(done)
    if not done and cfg.enqueue_published:
        mem.enqueue_trial(start, user_attrs={"start": "published point"})
    remaining = cfg.n_trials - n_done
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        warnings.filterwarnings("ignore", message="Constraints have been set, but CmaEsSampler")
        warnings.simplefilter("ignore", FutureWarning)
        while remaining > 0:
            k = min(cfg.batch, remaining)
            trials = [mem.ask() for _ in range(k)]
            obj.run_batch(mem, trials)
            told = {t.number for t in trials}
            add_trials_bulk(rdb, [t for t in mem.get_trials(deepcopy=False) if t.number in told])
            remaining -= k
            if progress is not None:
                progress(k, f"{method} {reference}")
    return result_row(rdb, obj, start)


def _ref_hz(reference: str) -> float:
    return 0.0 if reference == "stair" else float(reference[4:])


def result_row(study, obj: MethodObjective, start: dict) -> dict:
    from optuna.trial import TrialState

    ts = study.get_trials(deepcopy=False)
    comp = [t for t in ts if t.state == TrialState.COMPLETE]
    feas = [t for t in comp if feasible(t, obj.constrained)]
    if not feas:
        raise TuneError(f"study {study.study_name}: none of its {len(comp)} complete trials is usable (every one "
                        "diverged" + (" or violates the robust-stability constraint" if obj.constrained else "") + ")")
    best = min(feas, key=lambda t: t.user_attrs["objective_nm"])
    pub = next((t for t in comp if t.user_attrs.get("start") == "published point"), None)
    pt = {k: (int(v) if k in obj.ints else float(v)) for k, v in best.params.items()}
    row = {"params": pt, "objective": best.user_attrs["objective_nm"], "trial": best.number,
           "train": best.user_attrs.get("eval"), "margin": best.user_attrs.get("margin"),
           "published_point": start,
           "published_objective": pub.user_attrs.get("objective_nm") if pub else None,
           "published_feasible": feasible(pub, obj.constrained) if pub else None,
           "study": study.study_name,
           "trials": {s.name: sum(1 for t in ts if t.state == s) for s in TrialState if
                      any(t.state == s for t in ts)},
           "usable_complete": len(feas)}
    return row


def tune_methods(cfg: MethodTuneConfig, progress_bar: bool = True) -> dict:
    """Tune every method of ``cfg.methods`` at every reference; the ``piezo-lab-tuned-methods/1`` dict."""
    import optuna

    from baselines.evaluate import simulator_for
    from piezo_env.progress import Progress

    cfg.validate()
    params = _params(cfg.params_path)
    lock = claim_run(SimpleNamespace(storage=cfg.storage, study_prefix=cfg.study_prefix + "-method"))
    t0 = time.perf_counter()
    out = {}
    try:
        storage = make_storage(cfg.storage, None)
        total = cfg.n_trials * len(cfg.methods) * len(cfg.references)
        with Progress(total, "tune --method", unit="trial", enabled=progress_bar) as bar:
            for m in cfg.methods:
                sim = simulator_for(m, params)
                tm = time.perf_counter()
                rows = {}
                for r in cfg.references:
                    rows[r] = tune_one(cfg, m, r, sim, storage, lambda k, note: bar.update(k, note=note))
                out[m] = {"space": {k: {"low": v[0], "high": v[1], "log": bool(v[2]), "unit": v[3],
                                        "integer": k in integer_params()} for k, v in space(m).items()},
                          "constraint": constraint_text(m), "constrained": constrained(m),
                          "references": rows, "wall_s": round(time.perf_counter() - tm, 2)}
    finally:
        if lock is not None:
            lock.close()
    wall = time.perf_counter() - t0
    settings = cfg.recipe() | {"n_trials": cfg.n_trials, "batch": cfg.batch, "references": list(cfg.references),
                               "storage": redact(cfg.storage), "study_prefix": cfg.study_prefix,
                               "pruning": False}
    return {"format": FORMAT, "settings": settings, "methods": out,
            "objective": (f"CVaR_{cfg.alpha:g} over training seeds {cfg.seeds} of {cfg.paths}(std_A, std_B) + "
                          f"{cfg.w_sync:g}*sync_std [nm]; sines {cfg.duration_s:g} s (first {cfg.warmup_s:g} s "
                          "unscored), the 1.3 s stair; whole episodes (no pruning)"),
            "constraint": f"1/||T_I||inf >= {cfg.min_margin:g} (small_gain) where ROBUST_STABILITY says it applies",
            "optuna_version": optuna.__version__, "wall_s": round(wall, 2),
            "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def save(result: dict, path) -> str:
    """Write the result as JSON, atomically (the command checks the output rule first)."""
    from piezo_env.files import write_json_atomic

    return str(write_json_atomic(path, result))
