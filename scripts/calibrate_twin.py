#!/usr/bin/env python
"""Calibrate the default digital twin against the thesis's chapter 7 (docs/CALIBRATION.md).

What is fitted: the twin's *uncertain* physical parameters, each inside a physically
plausible range (Everett coefficients of the voltage loss, the rate-dependence time
constant, laser noise, the amplifier's output resistance, the missing G10 gain and the
second actuator's loss scale). What is *not* fitted: the controller. The thesis gains of
Table 7-1, the outer PI (0.9, 0.215), F(z) (pole 0.8) and the sync PI (0.21, 0.02) are used
exactly as published (``baselines.thesis.thesis_gains``).

For every candidate the script runs the 12 experiments of chapter 7 (configurations
``none``, ``lin``, ``lin_sync`` × references ``stair``, ``sine30``, ``sine60``,
``sine100``) and scores:

* the final configuration's edge-path error std (path B, r − y1) against the published
  std (stair 3.0, 30 Hz 5.0, 60 Hz 7.1, 100 Hz 11.2 nm), in log ratio, with an extra
  penalty outside ±50 %;
* the synchronisation factor: edge error without sync (``lin``, K_A0 on both axes) over
  the edge error with sync, wanted ≥ 2.5 (secondary weight, see the report for why it
  cannot be reached on the sines);
* the centre path A leaving the ±50 % band (``--a-weight``; the fit itself is on B);
* stability, as hard constraints: no divergence, no amplifier-limit hit, no DAQ-output
  clipping and no sustained Nyquist-rate oscillation (the ``(−1)^k``-demodulated second
  difference of y0 and y1 stays below ``--nyquist-limit-nm`` in the last 10 ms of every
  stair level and in the second half of every sine; a decaying ring after a step is
  allowed, see :func:`nyquist_tail_nm`);
* the open-loop hysteresis loop (``references.sine_voltage(10, 2.5)``): its largest
  vertical width must be 5–20 % of the span of u_h, and the loop must widen from 10 to
  200 Hz (width ratio ≥ ``--min-widening``).

Search: seeded uniform random sampling of the box, then a seeded Gaussian local
refinement around the best points (shrinking steps, clipped to the box). Finally the
best point is re-evaluated on longer runs and several seeds and printed as a table.

Usage (the calibration of docs/CALIBRATION.md; each search takes 1–1.5 min on one core)::

    S=scripts/calibrate_twin.py; PY=.venv/bin/python
    $PY $S search --seed 5 --n-random 600 --n-refine 600 --a-weight 2 --fix '{"f_lin":0,"f_quad":0}'
    $PY $S search --seed 7 --n-random 600 --n-refine 700 --fix '{"f_lin":0,"f_quad":0}' --point '<best of seed 5>'
    $PY $S eval                                   # the current defaults: table of the 12 runs, loop widths
    $PY $S eval --ctrl plant                      # same twin, controller Prsh = the plant's own coefficients
    $PY $S eval --point '{"q00": 0.66, "tau_ms": 0.05}'   # any point (other variables: the defaults)
    $PY $S sensitivity --sens-step 0.08 --fix '{"f_lin":0,"f_quad":0}'

``--ctrl hysteretic`` (default) gives the controller's Preisach model the hysteretic part
of the plant's Everett function only (q00 = 0: the reversible, diagonal relays carry no
hysteresis area ΔS⁺, ch. 6.1.2; ``Simulator(params)``'s default); ``--ctrl plant`` uses the
plant's own coefficients, q00 included (the Simulator's default before this calibration; the
"other controller model" of ``--stable-other``, ``--show-other`` and the sensitivity's second
count). Runs one process (no multiprocessing).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from baselines.thesis import CONFIGS, REFERENCES, thesis_gains  # noqa: E402
from piezo_env import Gains, Simulator, TwinParams, references  # noqa: E402
from piezo_env.evaluation import evaluate  # noqa: E402

#: published edge-path error std of the final configuration (Tables 7-10…7-13), nm
THESIS_STD = {"stair": 3.0, "sine30": 5.0, "sine60": 7.1, "sine100": 11.2}
#: published error std without synchronisation (Tables 7-2…7-5), nm (stair: range only)
THESIS_NOSYNC = {"stair": None, "sine30": 13.4, "sine60": 20.8, "sine100": 81.3}
WIDTH_FREQS = (10.0, 30.0, 60.0, 100.0, 200.0)


# ---------------------------------------------------------------------------------------
# search space
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Var:
    name: str
    lo: float
    hi: float
    unit: str
    meaning: str


#: the calibrated quantities and their physically plausible ranges (the box of the search).
#: The hysteresis is sampled by its static loop width and shape, then converted to
#: Everett coefficients (:func:`design_to_point`).
SPACE = (
    Var("q00", 0.55, 0.80, "V/V", "reversible (diagonal) loss slope, u_p/u ≈ 0.96 (1 − q00)"),
    Var("w_static_pct", 4.0, 18.0, "%", "rate-independent loop width at 0…5 V, % of the u_h span"),
    Var("f_lin", 0.0, 1.0, "", "share of the width from a density rising with voltage, μ ∝ α+β"),
    Var("f_quad", 0.0, 1.0, "", "share of the width from a density μ ∝ αβ (rest: uniform, Rayleigh-like)"),
    Var("tau_ms", 0.0, 1.0, "ms", "hysteresis.relax_tau_ms (rate dependence)"),
    Var("noise_nm", 0.5, 3.0, "nm", "sensing.laser_noise_nm"),
    Var("r_out", 5.0, 50.0, "Ω", "amplifier.r_out_ohm (bandwidth 1/(2π R C_load), C_load ≈ 3.45 µF)"),
    Var("g10", 0.7, 1.6, "", "mechanics.g10_ratio (G10 = ratio · G01)"),
    Var("scale_1", 0.9, 1.1, "", "hysteresis.scale_1 (actuator 1 loss / actuator 0 loss)"),
)
NAMES = [v.name for v in SPACE]
LO = np.array([v.lo for v in SPACE])
HI = np.array([v.hi for v in SPACE])
#: coefficient-level variables (what the twin stores): q00 and the three width terms
COEF_VARS = ("q00", "b_uni", "b_lin", "b_quad")
_A = 5.0  # the open-loop test loop runs 0 … 5 V (sine_voltage amplitude 2.5 V)
_U = np.linspace(0.0, _A, 1001)


def _everett(q00, b, c, d, alpha, beta):
    """P(α, β) = (α−β)[q00 + (α−β)(b + c(α+β) + d(α+β)²)] (the search's coefficient form)."""
    dd, ss = alpha - beta, alpha + beta
    return dd * (q00 + dd * (b + c * ss + d * ss * ss))


def static_width(q00, b, c, d, amp=_A):
    """Largest vertical width and span of the rate-independent loop 0 … amp [V]."""
    u = _U * amp / _A
    w = _everett(q00, b, c, d, amp, 0.0) - _everett(q00, b, c, d, amp, u) - _everett(q00, b, c, d, u, 0.0)
    return float(np.max(w)), float(_everett(q00, b, c, d, amp, 0.0))


def coeffs_from_point(x: dict) -> list[float]:
    """Everett coefficients q00, q10, q01, q20, q11, q02, q30, q21, q12, q03 of a point:
    P(α,β) = (α−β)[q00 + b(α−β) + c(α−β)(α+β) + d(α−β)(α+β)²], i.e. Preisach density
    μ = 2b + 2c(α+β) + 8d·αβ (non-negative for α, β ≥ 0)."""
    b, c, d = x["b_uni"], x["b_lin"], x["b_quad"]
    return [x["q00"], b, -b, c, 0.0, -c, d, d, -d, -d]


def design_to_point(d: dict) -> dict:
    """Design variables (q00, width, shape, …) → coefficient-level point (q00, b_uni, b_lin, b_quad, …)."""
    x = dict(d)
    if "b_uni" in d:  # already coefficient-level
        return x
    fl, fq = d["f_lin"], d["f_quad"]
    if fl + fq > 1.0:
        fl, fq = fl / (fl + fq), fq / (fl + fq)
    fu = 1.0 - fl - fq
    # unit-width directions of the three terms, mixed by their shares
    dirs = np.array([fu / static_width(0, 1, 0, 0)[0], fl / static_width(0, 0, 1, 0)[0],
                     fq / static_width(0, 0, 0, 1)[0]])
    kw, ks = static_width(0.0, *dirs)
    wt = d["w_static_pct"] / 100.0
    scale = wt * _A * d["q00"] / (kw - wt * ks)  # width = wt · span, span = A·q00 + scale·ks
    x["b_uni"], x["b_lin"], x["b_quad"] = (float(v) for v in scale * dirs)
    return x


def point_to_design(x: dict) -> dict:
    """Inverse of :func:`design_to_point` (shares from each term's own static width)."""
    d = {k: v for k, v in x.items() if k not in ("b_uni", "b_lin", "b_quad")}
    if "b_uni" not in x:
        return d
    parts = np.array([static_width(0, x["b_uni"], 0, 0)[0], static_width(0, 0, x["b_lin"], 0)[0],
                      static_width(0, 0, 0, x["b_quad"])[0]])
    w, span = static_width(x["q00"], x["b_uni"], x["b_lin"], x["b_quad"])
    tot = parts.sum()
    d["w_static_pct"] = 100.0 * w / span
    d["f_lin"], d["f_quad"] = (float(parts[1] / tot), float(parts[2] / tot)) if tot > 0 else (0.0, 0.0)
    return d


def point_from_params(p: TwinParams) -> dict:
    """Project a parameter set onto the search variables (exact for coefficient vectors of the
    search's form; other coefficient shapes are reported but not representable)."""
    q = p["hysteresis.coeffs"]
    return {"q00": q[0], "b_uni": q[1], "b_lin": q[3], "b_quad": q[6], "tau_ms": p["hysteresis.relax_tau_ms"],
            "noise_nm": p["sensing.laser_noise_nm"], "r_out": p["amplifier.r_out_ohm"],
            "g10": p["mechanics.g10_ratio"], "scale_1": p["hysteresis.scale_1"]}


def params_from_point(x: dict, base: TwinParams | None = None) -> TwinParams:
    x = design_to_point(x)
    base = base or TwinParams()
    return base.replace(hysteresis__coeffs=coeffs_from_point(x), hysteresis__relax_tau_ms=x["tau_ms"],
                        sensing__laser_noise_nm=x["noise_nm"], amplifier__r_out_ohm=x["r_out"],
                        mechanics__g10_ratio=x["g10"], hysteresis__scale_1=x["scale_1"])


#: the controller's Preisach models of ``--ctrl``
CTRL_MODELS = ("hysteretic", "plant")


def make_simulator(p: TwinParams, ctrl: str) -> Simulator:
    """Simulator with the controller's Preisach model ``ctrl``: ``hysteretic`` (the plant's
    coefficients with the reversible slope q00 removed, the ``Simulator``'s default) or ``plant``
    (the plant's own coefficients, q00 kept: the ``Simulator``'s default before this calibration).
    Actuator 1's model is scaled by ``hysteresis.scale_1``, as the plant's loss is."""
    if ctrl not in CTRL_MODELS:
        raise ValueError(f"ctrl = {ctrl!r}: one of {CTRL_MODELS}")
    q = np.array(p["hysteresis.coeffs"], dtype=float)
    if ctrl == "hysteretic":
        q[0] = 0.0
    return Simulator(p, controller_coeffs=np.stack([q, q * p["hysteresis.scale_1"]]))


# ---------------------------------------------------------------------------------------
# measurements
# ---------------------------------------------------------------------------------------
_REF_CACHE: dict = {}


def make_reference(name: str, duration_s: float):
    key = (name, duration_s)
    if key not in _REF_CACHE:
        _REF_CACHE[key] = references.by_name(name, duration_s)
    return _REF_CACHE[key]


def nyquist_amplitude_nm(y_um: np.ndarray, mask: np.ndarray, window: int = 50) -> float:
    """Largest amplitude [nm] of a Nyquist-rate (y alternating every sample) component in
    windows of ``window`` scored samples. The second difference (gain 1 at Nyquist, ≈ 0 at
    the reference frequencies) is demodulated by (−1)^k and averaged per window."""
    d = (y_um[2:] - 2.0 * y_um[1:-1] + y_um[:-2]) / 4.0
    d = d[mask[2:].astype(bool)]
    n = d.size // window * window
    if n == 0:
        return 0.0
    s = (d[:n] * (-1.0) ** np.arange(n)).reshape(-1, window).mean(axis=1)
    return float(2e3 * np.max(np.abs(s)))


def nyquist_tail_nm(y_um: np.ndarray, ref, window: int = 50) -> float:
    """Sustained Nyquist-rate amplitude [nm]: for the stair, the last ``window`` samples of
    every level (a decaying ring after a step is allowed, a persisting one is not); for the
    other references, every window in the second half of the scored samples."""
    d = np.r_[0.0, (y_um[2:] - 2.0 * y_um[1:-1] + y_um[:-2]) / 4.0, 0.0]
    sgn = (-1.0) ** np.arange(d.size)
    if ref.name == "stair":
        nh = int(round(ref.meta["hold_s"] * ref.sample_rate_hz))
        ends = np.arange(nh, d.size + 1, nh)[1:]  # skip the first level (start at rest)
        return float(max(2e3 * abs(np.mean((d * sgn)[e - window:e - 1])) for e in ends))
    idx = np.flatnonzero(ref.mask)
    idx = idx[idx.size // 2:]
    dd = (d * sgn)[idx]
    n = dd.size // window * window
    return float(2e3 * np.max(np.abs(dd[:n].reshape(-1, window).mean(axis=1))))


def run_experiments(sim: Simulator, duration_s: float, seeds, refs=REFERENCES, configs=CONFIGS) -> dict:
    """The 12 runs (configs × references), metrics averaged over seeds, worst case for flags
    (``piezo_env.evaluation.evaluate``: one kernel batch per reference, configs × seeds)."""
    refs = list(refs)
    ref_objs = [make_reference(rn, duration_s) for rn in refs]
    gains = [[thesis_gains(rn, cfg) for cfg in configs] for rn in refs]
    out = {}
    for rn, ref, batch in zip(refs, ref_objs, evaluate(sim, ref_objs, gains, seeds, record=True)):
        for cfg, sr in zip(configs, batch):
            m, rs = sr.metrics, sr.runs
            b = [r.metrics["error_std_nm"]["b"] for r in rs]
            out[(cfg, rn)] = {
                "a": m["error_std_nm"]["a"],
                "b": m["error_std_nm"]["b"],
                "b_max": float(np.max(b)),
                "b_min": float(np.min(b)),
                "sync": m["sync_std_nm"],
                "range_b": m["error_range_nm"]["b"],
                "diverged": m["diverged"],
                "amp_hits": m["counts"]["amplifier_limit"],
                "daq_clip": m["counts"]["daq_out_clip"],
                "nyq_nm": max(max(nyquist_amplitude_nm(r.signals["y0"], ref.mask),
                                  nyquist_amplitude_nm(r.signals["y1"], ref.mask)) for r in rs),
                "nyq_tail_nm": max(max(nyquist_tail_nm(r.signals["y0"], ref),
                                       nyquist_tail_nm(r.signals["y1"], ref)) for r in rs),
            }
    return out


def loop_width(sim: Simulator, freq_hz: float, amplitude_v: float = 2.5, axis: int = 0) -> dict:
    """Open-loop loop u (DAQ command) vs u_h (DAQ-referred loss) of the last cycle of
    ``references.sine_voltage(freq_hz, amplitude_v)``: largest vertical width between the
    rising and falling branches [V], the spans of u_h and of u_remain = u − u_h [V]."""
    ref = references.sine_voltage(freq_hz, amplitude_v)
    r = sim.run(ref, Gains(compensation=False, sync_mode="off"), seed=0)
    m = ref.mask.astype(bool)
    u = r.signals[f"u{axis}"][m]
    h = r.signals[f"u_h{axis}"][m] / 10.0
    i, j = int(np.argmax(u)), int(np.argmin(u))
    uu, hh = np.r_[u, u], np.r_[h, h]
    n = u.size
    if j < i:
        up, dn = (uu[j:i + 1], hh[j:i + 1]), (uu[i:j + n + 1], hh[i:j + n + 1])
    else:
        up, dn = (uu[j:i + n + 1], hh[j:i + n + 1]), (uu[i:j + 1], hh[i:j + 1])
    grid = np.linspace(u.min() + 1e-6, u.max() - 1e-6, 400)
    ha = np.interp(grid, up[0], up[1])
    hd = np.interp(grid, dn[0][::-1], dn[1][::-1])
    w = float(np.max(np.abs(hd - ha)))
    # horizontal width: difference in u between the branches at equal u_h (branches are monotonic)
    hg = np.linspace(h.min() + 1e-6, h.max() - 1e-6, 400)
    ua = np.interp(hg, np.maximum.accumulate(up[1]), up[0])
    ud = np.interp(hg, np.maximum.accumulate(dn[1][::-1]), dn[0][::-1])
    wh = float(np.max(np.abs(ua - ud)))
    rem = u - h
    return {"width_v": w, "span_uh_v": float(h.max() - h.min()), "span_urem_v": float(rem.max() - rem.min()),
            "width_pct_uh": 100.0 * w / float(h.max() - h.min()),
            "hwidth_pct_u": 100.0 * wh / float(u.max() - u.min())}


def loop_widths(sim: Simulator, freqs=WIDTH_FREQS) -> dict:
    return {f: loop_width(sim, f) for f in freqs}


# ---------------------------------------------------------------------------------------
# objective
# ---------------------------------------------------------------------------------------
def is_unstable(r: dict, args) -> bool:
    """Divergence, an amplifier-limit hit, DAQ-output clipping or a sustained Nyquist-rate oscillation."""
    return bool(r["diverged"] or r["amp_hits"] or r["daq_clip"] or r["nyq_tail_nm"] > args.nyquist_limit_nm
                or not math.isfinite(r["b"]))


def count_unstable(res: dict, args) -> int:
    return sum(is_unstable(r, args) for r in res.values())


def score(res: dict, widths: dict, args) -> tuple[float, dict]:
    """Cost (lower is better) and its parts. Infeasible points get cost ≥ 1000."""
    parts = {"fit": 0.0, "band": 0.0, "band_a": 0.0, "sync": 0.0, "unstable": 0, "width": 0.0}
    parts["unstable"] = count_unstable(res, args)
    for rn in REFERENCES:
        b = res[("lin_sync", rn)]["b"]
        lr = math.log(max(b, 1e-6) / THESIS_STD[rn])
        parts["fit"] += lr * lr
        parts["band"] += max(0.0, abs(lr) - math.log(1.5)) ** 2
        la = math.log(max(res[("lin_sync", rn)]["a"], 1e-6) / THESIS_STD[rn])
        parts["band_a"] += max(0.0, abs(la) - math.log(1.5)) ** 2  # path A: only kept near the band
        ratio = res[("lin", rn)]["b"] / max(b, 1e-9)
        parts["sync"] += max(0.0, math.log(2.5 / ratio)) ** 2
    w10 = widths[10.0]["width_pct_uh"]
    if w10 < 5.0:
        parts["width"] += (5.0 - w10) ** 2
    elif w10 > 20.0:
        parts["width"] += (w10 - 20.0) ** 2
    widening = widths[200.0]["width_v"] / max(widths[10.0]["width_v"], 1e-12)
    if widening < args.min_widening:
        parts["width"] += (10.0 * (args.min_widening - widening)) ** 2
    cost = parts["fit"] + 10.0 * parts["band"] + args.a_weight * parts["band_a"] + args.sync_weight * parts["sync"]
    if parts["unstable"] or parts["width"] > 0:
        cost += 1000.0 + 100.0 * parts["unstable"] + 100.0 * parts["width"]
    parts["widening"] = widening
    parts["w10_pct"] = w10
    return cost, parts


def evaluate_point(x: dict, args, seeds, duration_s: float) -> dict:
    p = params_from_point(x)
    sim = make_simulator(p, args.ctrl)
    widths = loop_widths(sim, (10.0, 200.0))
    w10 = widths[10.0]["width_pct_uh"]
    widening = widths[200.0]["width_v"] / max(widths[10.0]["width_v"], 1e-12)
    if not (5.0 <= w10 <= 20.0) or widening < args.min_widening:
        # the loop-width constraint is cheap: skip the closed-loop runs of points that violate it
        return {"x": dict(x), "cost": 2000.0 + abs(w10 - 12.5), "parts": {"w10_pct": w10, "widening": widening},
                "res": None}
    res = run_experiments(sim, duration_s, seeds)
    cost, parts = score(res, widths, args)
    if args.stable_other and cost < 1000.0:
        # the same twin must also run stably with the other controller model
        other = "plant" if args.ctrl == "hysteretic" else "hysteretic"
        n_bad = count_unstable(run_experiments(make_simulator(p, other), duration_s, seeds), args)
        parts["unstable_other"] = n_bad
        if n_bad:
            cost += 500.0 + 100.0 * n_bad
    return {"x": dict(x), "cost": cost, "parts": parts, "res": res}


# ---------------------------------------------------------------------------------------
# search
# ---------------------------------------------------------------------------------------
def random_point(rng: np.random.Generator, fixed: dict) -> dict:
    v = LO + (HI - LO) * rng.random(LO.size)
    x = dict(zip(NAMES, map(float, v)))
    x.update(fixed)
    return x


def perturb(x: dict, rng: np.random.Generator, step: float, fixed: dict) -> dict:
    v = np.array([x[n] for n in NAMES])
    v = np.clip(v + step * (HI - LO) * rng.standard_normal(v.size), LO, HI)
    y = dict(zip(NAMES, map(float, v)))
    y.update(fixed)
    return y


def resolve_point(text: str | None) -> dict:
    """Design point from the current defaults, overridden by a JSON dict of design variables
    (q00, w_static_pct, f_lin, f_quad, …) or of coefficient-level ones (b_uni, b_lin, b_quad)."""
    x = point_from_params(TwinParams())
    user = json.loads(text) if text else {}
    if any(k in user for k in ("w_static_pct", "f_lin", "f_quad")):
        d = point_to_design(x)
        d.update(user)
        return d
    x.update(user)
    return point_to_design(x)


def fmt_point(x: dict) -> str:
    return " ".join(f"{n}={x[n]:.4g}" for n in NAMES)


def search(args) -> dict:
    rng = np.random.default_rng(args.seed)
    fixed = json.loads(args.fix) if args.fix else {}
    seeds = list(range(args.search_seeds))
    t0 = time.time()
    evals = []
    if args.point:
        start = resolve_point(args.point)
        start.update(fixed)
        evals.append(evaluate_point(start, args, seeds, args.duration))
    for k in range(args.n_random):
        evals.append(evaluate_point(random_point(rng, fixed), args, seeds, args.duration))
        if time.time() - t0 > args.time_budget_s * 0.5:
            print(f"# random stage stopped at {k + 1} points (time budget)", flush=True)
            break
    evals.sort(key=lambda e: e["cost"])
    print(f"# random stage: {len(evals)} points in {time.time() - t0:.0f} s; best cost {evals[0]['cost']:.3f}", flush=True)
    for e in evals[:5]:
        print(f"#   {e['cost']:8.3f}  {fmt_point(e['x'])}", flush=True)
    # local refinement: (1+λ) around the current best few, shrinking step
    elite = evals[: max(1, args.n_elite)]
    step = args.step0
    for k in range(args.n_refine):
        parent = elite[k % len(elite)]
        child = evaluate_point(perturb(parent["x"], rng, step, fixed), args, seeds, args.duration)
        evals.append(child)
        if child["cost"] < parent["cost"]:
            elite[k % len(elite)] = child
        if (k + 1) % max(1, args.n_refine // 6) == 0:
            step *= 0.6
            best = min(elite, key=lambda e: e["cost"])
            print(f"# refine {k + 1}/{args.n_refine}: step {step:.3f}, best {best['cost']:.3f}  {fmt_point(best['x'])}",
                  flush=True)
        if time.time() - t0 > args.time_budget_s:
            print(f"# refinement stopped at {k + 1} points (time budget)", flush=True)
            break
    best = min(evals, key=lambda e: e["cost"])
    print(f"# search: {len(evals)} evaluations in {time.time() - t0:.0f} s", flush=True)
    return best


# ---------------------------------------------------------------------------------------
# reporting
# ---------------------------------------------------------------------------------------
def print_table(res: dict, args, widths: dict | None = None) -> None:
    print(f"{'config':9s} {'reference':9s} {'A std':>7s} {'B std':>7s} {'sync':>7s} {'thesis':>7s} {'B/thes':>7s} "
          f"{'B min..max':>13s} {'nyq':>6s} {'tail':>5s}  flags")
    for rn in REFERENCES:
        for cfg in CONFIGS:
            r = res[(cfg, rn)]
            th = THESIS_STD[rn] if cfg == "lin_sync" else (THESIS_NOSYNC[rn] if cfg == "lin" else None)
            ths = f"{th:7.1f}" if th else "      -"
            rat = f"{r['b'] / th:7.2f}" if th else "      -"
            flags = []
            if r["diverged"]:
                flags.append("DIVERGED")
            if r["amp_hits"]:
                flags.append(f"amp-limit x{r['amp_hits']}")
            if r["daq_clip"]:
                flags.append(f"daq-clip x{r['daq_clip']}")
            if r["nyq_tail_nm"] > args.nyquist_limit_nm:
                flags.append("NYQUIST")
            print(f"{cfg:9s} {rn:9s} {r['a']:7.1f} {r['b']:7.1f} {r['sync']:7.1f} {ths} {rat} "
                  f"{r['b_min']:6.1f}..{r['b_max']:<6.1f} {r['nyq_nm']:6.1f} {r['nyq_tail_nm']:5.1f}  {' '.join(flags)}")
    print()
    print("no-sync / sync edge-path error (lin B / lin_sync B), wanted >= 2.5:")
    for rn in REFERENCES:
        print(f"  {rn:8s} {res[('lin', rn)]['b'] / res[('lin_sync', rn)]['b']:6.2f}")
    if widths:
        print()
        print("open-loop loop u vs u_h, sine_voltage(f, 2.5 V), actuator 0:")
        print(f"  {'f [Hz]':>7s} {'width [V]':>10s} {'% of u_h span':>14s} {'% of u_remain span':>19s} "
              f"{'horiz. width, % of u span':>26s}")
        for f, w in widths.items():
            print(f"  {f:7.0f} {w['width_v']:10.3f} {w['width_pct_uh']:14.1f} {100 * w['width_v'] / w['span_urem_v']:19.1f} "
                  f"{w['hwidth_pct_u']:26.1f}")


def sensitivity(x: dict, args) -> None:
    """Step every variable of ``x`` by ± sens_step of its range; print the final
    configuration's B/thesis ratios, the sync factors and the unstable runs (both models)."""
    seeds = list(range(args.search_seeds))
    fixed = json.loads(args.fix) if args.fix else {}
    head = " ".join(f"{rn:>8s}" for rn in REFERENCES)
    print(f"\nsensitivity (seeds {seeds}, sines {args.duration} s): lin_sync B / thesis; ns/s = lin B / lin_sync B; "
          "unstable runs with this / the other controller model")
    print(f"{'variable':14s} {'value':>9s}  {head}   {'ns/s stair':>10s} {'ns/s 30':>8s}  unstable")
    other = "plant" if args.ctrl == "hysteretic" else "hysteretic"

    def line(label, y):
        p = params_from_point(y)
        res = run_experiments(make_simulator(p, args.ctrl), args.duration, seeds)
        n_other = count_unstable(run_experiments(make_simulator(p, other), args.duration, seeds), args)
        rat = " ".join(f"{res[('lin_sync', rn)]['b'] / THESIS_STD[rn]:8.2f}" for rn in REFERENCES)
        ns = [res[("lin", rn)]["b"] / res[("lin_sync", rn)]["b"] for rn in ("stair", "sine30")]
        print(f"{label:24s}  {rat}   {ns[0]:10.2f} {ns[1]:8.2f}  {count_unstable(res, args):2d} / {n_other:2d}", flush=True)

    line(f"{'(point)':14s} {'':9s}", x)
    for v in SPACE:
        if v.name in fixed:
            continue
        for sgn in (-1.0, 1.0):
            y = dict(x)
            y[v.name] = float(np.clip(x[v.name] + sgn * args.sens_step * (v.hi - v.lo), v.lo, v.hi))
            if y[v.name] == x[v.name]:
                continue
            line(f"{v.name:14s} {y[v.name]:9.4g}", y)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=("search", "eval", "sensitivity"),
                    help="search the box, evaluate one point, or step each variable of a point")
    ap.add_argument("--ctrl", choices=CTRL_MODELS, default="hysteretic",
                    help="controller Preisach model: hysteretic part only (q00 = 0) or the plant's own")
    ap.add_argument("--point", default=None,
                    help="JSON dict of search variables overriding the current defaults (eval: the point; "
                         "search: an extra start point)")
    ap.add_argument("--fix", default=None, help="JSON dict of search variables held fixed during the search")
    ap.add_argument("--seed", type=int, default=0, help="seed of the search's random generator")
    ap.add_argument("--n-random", type=int, default=600, help="random points")
    ap.add_argument("--n-refine", type=int, default=300, help="local refinement points")
    ap.add_argument("--n-elite", type=int, default=4, help="parallel local searches")
    ap.add_argument("--step0", type=float, default=0.08, help="initial refinement step, fraction of each range")
    ap.add_argument("--search-seeds", type=int, default=1, help="noise seeds per evaluation while searching")
    ap.add_argument("--duration", type=float, default=0.6, help="sine length while searching [s]")
    ap.add_argument("--time-budget-s", type=float, default=1800.0, help="wall-time budget of the search")
    ap.add_argument("--final-seeds", type=int, default=5, help="seeds 0..N-1 of the final evaluation")
    ap.add_argument("--final-duration", type=float, default=1.0, help="sine length of the final evaluation [s]")
    ap.add_argument("--sync-weight", type=float, default=0.3, help="weight of the sync-factor term")
    ap.add_argument("--a-weight", type=float, default=10.0,
                    help="weight of the centre path A leaving the ±50 %% band (the fit itself is on path B)")
    ap.add_argument("--nyquist-limit-nm", type=float, default=5.0,
                    help="largest allowed sustained Nyquist-rate amplitude [nm] (see nyquist_tail_nm)")
    ap.add_argument("--min-widening", type=float, default=1.5, help="required width(200 Hz) / width(10 Hz)")
    ap.add_argument("--stable-other", type=int, default=0,
                    help="1: also require all 12 runs to be stable with the other controller model while "
                         "searching (costly in fit, see docs/CALIBRATION.md)")
    ap.add_argument("--sens-step", type=float, default=0.05,
                    help="sensitivity mode: step of each variable, fraction of its range")
    ap.add_argument("--show-other", action="store_true", help="also print the table of the other controller model")
    ap.add_argument("--json", default=None, help="write the final point and table to this JSON file")
    args = ap.parse_args(argv)

    if args.mode == "search":
        best = search(args)
        x = best["x"]
    else:
        x = resolve_point(args.point)
    if args.mode == "sensitivity":
        sensitivity(x, args)
        return 0
    xc = design_to_point(x)
    print()
    print(f"point ({args.ctrl} controller model):")
    for v in SPACE:
        flag = "" if v.lo <= x[v.name] <= v.hi else "  OUTSIDE the plausible range"
        print(f"  {v.name:12s} = {x[v.name]:<10.5g} [{v.lo:g} … {v.hi:g}] {v.unit:5s} {v.meaning}{flag}")
    print(f"  hysteresis.coeffs = {[float(f'{c:.6g}') for c in coeffs_from_point(xc)]}")
    p = params_from_point(x)
    sim = make_simulator(p, args.ctrl)
    print(f"  amplifier bandwidth at the load: {sim.amp_bandwidth_hz:.0f} Hz")
    seeds = list(range(args.final_seeds))
    res = run_experiments(sim, args.final_duration, seeds)
    widths = loop_widths(sim)
    cost, parts = score(res, widths, args)
    other = "plant" if args.ctrl == "hysteretic" else "hysteretic"
    res_other = run_experiments(make_simulator(p, other), args.final_duration, seeds)
    parts["unstable_other"] = count_unstable(res_other, args)
    print(f"\nfinal evaluation: seeds {seeds}, sines {args.final_duration} s, stair {make_reference('stair', 0).n / 5000:.1f} s;"
          f" cost {cost:.3f} (fit {parts['fit']:.3f}, band {parts['band']:.3f}, band A {parts['band_a']:.3f}, sync {parts['sync']:.3f},"
          f" unstable runs {parts['unstable']})\n")
    print_table(res, args, widths)
    print(f"\nsame twin with the {other} controller model: {parts['unstable_other']} of 12 runs unstable")
    if args.show_other:
        print_table(res_other, args)
    if args.json:
        out = {"point": x, "ctrl": args.ctrl, "coeffs": coeffs_from_point(xc), "cost": cost, "parts": parts,
               "seeds": seeds, "duration_s": args.final_duration,
               "runs": [{"config": c, "reference": r, **v} for (c, r), v in res.items()],
               "widths": {str(f): w for f, w in widths.items()},
               "runs_other_ctrl": [{"config": c, "reference": r, **v} for (c, r), v in res_other.items()]}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
