"""Proof of the mismatch diagnosis on twin recordings with one concealed effect each, and null runs.

For every (effect, seed) the generator (``piezo_env.diagnosis.synth``: the twin's own
open-loop runner, a randomly perturbed twin, the effect scaled until its RMS contribution is
at most ``--conceal`` × the uncalibrated nominal twin's misfit) writes a recording file
(CSV, recording format) into ``out/prove/recordings/``; the diagnosis then reads that file
through the public API (``read_recording`` + ``piezo_env.diagnosis.diagnose``) and never sees
the generator's settings. Reports the confusion matrix (true effect × top-1 verdict),
parameter recovery, held-out NRMSE improvement and the false-discovery rate on null runs, as
JSON and Markdown in ``--out`` (default out/prove/).

    .venv/bin/python scripts/prove_diagnosis.py --seeds 3 --nulls 12 --quick

``--generator foreign`` (or ``both``) runs the same effects and null runs on foreign stages
(``piezo_env.foreign``: simulated stages written independently of the twin, ``docs/FOREIGN.md``)
with the identification-first protocol: the stage's own identification recordings (ramp,
zigzag, two chirps; ``identification_set``, written as CSV files) identify the twin
(``piezo_env.diagnosis.identified.identify_twin``, as ``diagnose --identify-from DIR``), then
the recording with the concealed effect (``make_foreign_recording`` on the same stage) is
diagnosed against it. Foreign seeds from ``--holdout-seed0`` on are marked held out (never
looked at while the thresholds were set) and summarised apart.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

EXCITATIONS = ("zigzag", "chirp", "stair")
NONLINEAR = None  # the catalogue (set in main)


def recovered(effect, truth, finding):
    """(true value, estimated value, name) of the main parameter, where comparable."""
    s = truth["settings"]
    p = finding["parameters"] if finding else {}
    if effect == "delay":
        return s.get("timing.extra_delay_samples"), p.get("extra_delay_samples"), "extra delay [samples]"
    if effect == "rate_dependent_hysteresis":
        return s.get("hysteresis.relax_tau_ms"), p.get("relax_tau_ms"), "relax τ [ms]"
    if effect == "slew_limit":
        return s.get("amplifier.slew_v_per_ms"), p.get("slew_v_per_ms"), "slew [V/ms]"
    if effect == "saturation":
        return s.get("amplifier.v_max"), p.get("v_max_v"), "v_max [V]"
    if effect == "quantization":
        return s.get("sensing.daq_bits"), p.get("daq_bits"), "DAQ bits"
    if effect == "amplifier_bandwidth":
        from piezo_env.plant.amplifier import bandwidth_hz, load_capacitance_uF

        c = load_capacitance_uF(1.8, 2, 84.0)
        r = s.get("amplifier.r_out_ohm")
        return (bandwidth_hz(r, c, 30000.0) if r else None), p.get("amplifier_bandwidth_hz"), "bandwidth [Hz]"
    if effect == "cross_coupling":
        return (s.get("mechanics.g10_ratio", 1.23) / 1.23 if s else None), p.get("g10_scale"), "G10 scale"
    if effect == "charge_leakage":
        return (4.0 / s["magnitude"] if s else None), p.get("leak_tau_s"), "leak τ [s]"
    if effect == "sensor_nonlinearity":
        return (5.0 * s["magnitude"] if s else None), p.get("amplitude_nm"), "cyclic amplitude [nm]"
    if effect == "resonance":
        # the generator's 700 Hz mode is Tustin-discretised: in discrete time it sits at (fs/π)·atan(π f/fs)
        import math

        return 5000.0 / math.pi * math.atan(math.pi * 700.0 / 5000.0), p.get("f_hz"), "mode f [Hz]"
    return None, None, ""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3, help="seeds per effect (each uses the next excitation)")
    ap.add_argument("--nulls", type=int, default=12, help="null runs (no hidden effect)")
    ap.add_argument("--seed0", type=int, default=0, help="first seed (effects: seed0…; nulls: 100 + seed0…)")
    ap.add_argument("--duration", type=float, default=4.0, help="recording length [s] (5 kHz)")
    ap.add_argument("--conceal", type=float, default=0.5,
                    help="effect RMS contribution at most this × the uncalibrated twin's misfit")
    ap.add_argument("--effects", default="all", help="comma list of effects, or all")
    ap.add_argument("--quick", action="store_true", help="coarser candidate grids in the diagnosis")
    ap.add_argument("--out", type=Path, default=Path("out/prove"), help="output directory")
    ap.add_argument("--render-only", action="store_true", help="re-render prove.md/json from the runs in --out/prove.json")
    ap.add_argument("--generator", choices=("twin", "foreign", "both"), default="twin",
                    help="twin: the twin's generator; foreign: foreign stages, identification first; both")
    ap.add_argument("--holdout-seeds", type=int, default=0,
                    help="foreign only: this many more seeds per effect (and as many nulls) from --holdout-seed0")
    ap.add_argument("--holdout-seed0", type=int, default=500, help="first held-out foreign seed")
    a = ap.parse_args(argv)
    from piezo_env.diagnosis import EFFECTS, diagnose
    from piezo_env.diagnosis.synth import make_recording
    from piezo_env.recording import read_recording, write_recording

    effects = EFFECTS if a.effects == "all" else tuple(a.effects.split(","))
    if a.render_only:
        jl = a.out / "prove_runs.jsonl"
        runs = ([json.loads(x) for x in jl.read_text().splitlines() if x.strip()] if jl.exists() else
                json.loads((a.out / "prove.json").read_text())["runs"])
        effects = tuple(e for e in effects if any(r["effect"] == e for r in runs))
        render(runs, effects, a)
        return 0
    recdir = a.out / "recordings"
    recdir.mkdir(parents=True, exist_ok=True)
    def plan(gen, seed0, n_seeds, n_nulls):
        # seed-major, the null runs spread among the effect runs (a partial run still covers every effect)
        eff = [(gen, e, seed0 + s) for s in range(n_seeds) for e in effects]
        nul = [(gen, None, 100 + seed0 + s) for s in range(n_nulls)]
        out, k = [], max(1, len(eff) // max(len(nul), 1))
        for i, j in enumerate(eff):
            out.append(j)
            if nul and (i + 1) % k == 0:
                out.append(nul.pop(0))
        return out + nul

    jobs = []
    if a.generator in ("twin", "both"):
        jobs += plan("twin", a.seed0, a.seeds, a.nulls)
    if a.generator in ("foreign", "both"):
        jobs += plan("foreign", a.seed0, a.seeds, a.nulls)
        jobs += plan("foreign", a.holdout_seed0, a.holdout_seeds, a.holdout_seeds * 2)
    runs = []
    (a.out / "prove_runs.jsonl").unlink(missing_ok=True)
    for i, (gen, eff, seed) in enumerate(jobs):
        exc = EXCITATIONS[seed % 3]
        # variants: every third run two-axis, every third (other) run without the charge channel
        two = seed % 3 == 1
        no_ve = seed % 3 == 2 and eff != "charge_leakage"
        t0 = time.perf_counter()
        params, id_summary = None, None
        if gen == "twin":
            rec, truth = make_recording(eff, excitation_kind=exc, seed=seed, duration_s=a.duration, conceal=a.conceal,
                                        two_axis=two)
        else:
            rec, truth, params, id_summary = foreign_case(eff, seed, exc, two, a, recdir)
        if no_ve:
            rec.data.pop("ve0", None)
        path = recdir / f"{gen}_{eff or 'none'}_s{seed}_{exc}.csv"
        write_recording(rec, path, overwrite=True)
        t1 = time.perf_counter()
        res = diagnose(read_recording(path), params, quick=a.quick)  # the file only: no generator settings
        dt = time.perf_counter() - t1
        top = res["verdict"][0]
        f0 = next((f for f in res["findings"] if f["effect"] != "plant_dynamics"), None)
        imp = (1 - f0["nrmse_test_after"] / f0["nrmse_test_before"]) if f0 else 0.0
        if gen == "twin":
            tv, ev, pname = recovered(eff, truth, f0 if (f0 and f0["effect"] == eff) else None)
            ratio = truth["contribution_rms"] / max(truth["nominal_misfit_rms"], 1e-300)
            contrib, misfit = truth["contribution_rms"], truth["nominal_misfit_rms"]
        else:
            tv = ev = None
            pname = ""
            contrib = truth["contribution_rms_um"]
            misfit = float("nan")
            ratio = float("nan")
        run = {"generator": gen, "held_out_seed": gen == "foreign" and seed >= a.holdout_seed0,
               "effect": eff or "none", "seed": seed, "excitation": exc, "axes": 2 if truth["two_axis"] else 1,
               "charge_channel": not no_ve, "verdict": res["verdict"], "top1": top, "reason": res.get("reason", ""),
               "correct": top == (eff or "none") or (eff is None and top == "plant_dynamics"),
               "improvement": imp,
               "concealment_ratio": ratio, "contribution_rms": contrib, "nominal_misfit_rms": misfit,
               "param_name": pname, "param_true": tv, "param_est": ev, "seconds": dt,
               "seconds_total": time.perf_counter() - t0,
               "nominal_nrmse_test": res["nominal"]["nrmse_test"], "final_nrmse_test": res["final"]["nrmse_test"],
               "uncalibrated_nrmse_test": res["nominal"]["uncalibrated_nrmse_test"],
               "identification": id_summary}
        runs.append(run)
        print(f"[{i + 1}/{len(jobs)}] {gen:7s} {run['effect']:26s} s{seed} {exc:6s} -> {res['verdict']} "
              f"imp {imp:.2f} final {res['final']['nrmse_test']:.4f} {pname} {tv} -> {ev} ({dt:.1f} s)", flush=True)
        (a.out / "prove_runs.jsonl").open("a").write(json.dumps(run, default=float) + "\n")
    render(runs, effects, a)
    return 0


def foreign_case(eff, seed, exc, two, a, recdir):
    """Identification first on a drawn foreign stage: its identification recordings as CSV files,
    the identified twin, then the recording with the concealed effect on the same stage."""
    from piezo_env.diagnosis.identified import identify_twin, load_identification
    from piezo_env.foreign import draw_stage, identification_set, make_foreign_recording
    from piezo_env.recording import write_recording

    stage = draw_stage(seed)
    iddir = recdir / f"foreign_id_s{seed}"
    iddir.mkdir(parents=True, exist_ok=True)
    for name, r in identification_set(stage, seed, short=True).items():
        write_recording(r, iddir / f"{name}.csv", overwrite=True)
    params, summary = identify_twin(load_identification(iddir))
    rec, truth = make_foreign_recording(eff, seed=seed, excitation_kind=exc, duration_s=a.duration, two_axis=two,
                                        stage=stage)
    return rec, truth, params, summary


def render(runs, effects, a):
    """One section per generator (and per tuning / held-out foreign seeds): prove.json and prove.md."""
    from piezo_env.diagnosis import EFFECTS

    groups = []
    for gen in ("twin", "foreign"):
        rr = [r for r in runs if r.get("generator", "twin") == gen]
        if not rr:
            continue
        if gen == "foreign":
            tune = [r for r in rr if not r.get("held_out_seed")]
            held = [r for r in rr if r.get("held_out_seed")]
            groups += [("foreign, tuning seeds", tune)] if tune else []
            groups += [("foreign, held-out seeds", held)] if held else []
            groups += [("foreign, all seeds", rr)] if (tune and held) else []
        else:
            groups.append(("twin", rr))
    L = ["# Diagnosis proof on concealed effects", ""]
    summaries = {}
    for name, rr in groups:
        sub = type(a)(**vars(a))
        md, summ = render_group(rr, effects, sub, EFFECTS)
        summaries[name] = summ
        L += [f"# Generator: {name}", ""] + md[2:]
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "prove.json").write_text(json.dumps({"summary": summaries, "runs": runs}, indent=2, default=float) + "\n")
    (a.out / "prove.md").write_text("\n".join(L) + "\n")
    print(json.dumps(summaries, indent=2, default=float))


def render_group(runs, effects, a, catalogue):
    """Confusion matrix, recovery, improvement and FDR: prove.json and prove.md in ``a.out``."""
    for r in runs:  # (true values recomputed, so --render-only picks up corrections of `recovered`)
        if r["effect"] == "resonance":
            r["param_true"] = recovered("resonance", {"settings": {}}, None)[0]
    labels = list(effects) + ["plant_dynamics", "none", "unexplained"]
    conf = {t: {p: 0 for p in labels} for t in list(effects) + ["none"]}
    for r in runs:
        conf[r["effect"]][r["top1"] if r["top1"] in labels else "unexplained"] += 1
    eff_runs = [r for r in runs if r["effect"] != "none"]
    null_runs = [r for r in runs if r["effect"] == "none"]
    top1 = float(np.mean([r["correct"] for r in eff_runs])) if eff_runs else float("nan")
    # a false discovery: a null run whose verdict names an effect of the catalogue (plant_dynamics,
    # the re-identified linear part, is an allowed answer on a stage that is not the twin)
    fdr = float(np.mean([any(v in catalogue for v in r["verdict"]) for r in null_runs])) if null_runs else float("nan")
    n_plant = sum(r["verdict"] == ["plant_dynamics"] for r in null_runs)
    n_unexpl = sum(r["verdict"] == ["unexplained"] for r in null_runs)
    med_imp = float(np.median([r["improvement"] for r in eff_runs])) if eff_runs else float("nan")
    conc = [r for r in eff_runs if r["concealment_ratio"] < 1.0]
    extra = float(np.mean([len(r["verdict"]) > 1 for r in eff_runs])) if eff_runs else float("nan")
    summary = {"top1_single_effect": top1,
               "top1_concealed_only": float(np.mean([r["correct"] for r in conc])) if conc else float("nan"),
               "n_concealed": len(conc), "share_with_extra_findings": extra, "false_discovery_rate_null": fdr, "median_heldout_improvement": med_imp,
               "n_effect_runs": len(eff_runs), "n_null_runs": len(null_runs),
               "null_plant_dynamics_only": n_plant, "null_unexplained": n_unexpl,
               "targets": {"top1": 0.9, "fdr": 0.05, "median_improvement": 0.5},
               "settings": {"duration_s": a.duration, "conceal": a.conceal, "quick": a.quick, "seeds": a.seeds},
               "max_concealment_ratio": float(max([r["concealment_ratio"] for r in eff_runs], default=0.0))}
    L = ["# Diagnosis proof on concealed effects", "",
         f"- top-1 on single hidden effects: **{100 * top1:.1f} %** ({len(eff_runs)} runs; target ≥ 90 %)",
         f"- false discoveries on null runs (a catalogue effect named): **{100 * fdr:.1f} %** ({len(null_runs)} runs; "
         f"target ≤ 5 %); nulls answered `plant_dynamics` only: {n_plant}, `unexplained`: {n_unexpl}",
         f"- median held-out NRMSE improvement where an effect is present: **{100 * med_imp:.1f} %** (target ≥ 50 %)",
         f"- runs where the effect was truly concealed (ratio < 1): {len(conc)} of {len(eff_runs)}; top-1 among them "
         f"{100 * summary['top1_concealed_only']:.1f} %",
         f"- effect runs whose verdict adds a second (spurious) effect: {100 * extra:.0f} %",
         f"- recordings {a.duration:g} s at 5 kHz, excitations zigzag/chirp/stair by seed, effect scaled to RMS ≤ "
         f"{a.conceal:g} × the uncalibrated twin's misfit where the effect can be scaled (largest ratio reached "
         f"{summary['max_concealment_ratio']:.2f}: the kernel's smallest delay is one sample)", "",
         "## Confusion matrix (rows: hidden effect, columns: top-1 verdict)", "",
         "| hidden \\ found | " + " | ".join(labels) + " |", "|---" * (len(labels) + 1) + "|"]
    for t, row in conf.items():
        L.append(f"| {t} | " + " | ".join(str(row[p]) if row[p] else "·" for p in labels) + " |")
    L += ["", "## Runs", "", "| effect | seed | excitation | axes | ve | verdict | concealment | held-out gain | "
          "parameter | true | estimated | s |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs:
        fmt = lambda v: "" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
        L.append(f"| {r['effect']} | {r['seed']} | {r['excitation']} | {r.get('axes', '')} | {'yes' if r.get('charge_channel', True) else 'no'} | "
                 f"{', '.join(r['verdict'])} | {r['concealment_ratio']:.2f} | {100 * r['improvement']:.0f} % | "
                 f"{r['param_name']} | {fmt(r['param_true'])} | {fmt(r['param_est'])} | {r['seconds']:.1f} |")
    # parameter recovery: median relative error of the main parameter per effect (correct top-1 only)
    rec_rows = []
    for e in effects:
        rr = [r for r in runs if r["effect"] == e and r["correct"] and r["param_true"] not in (None, 0)
              and r["param_est"] is not None]
        if rr:
            rel = [abs(r["param_est"] - r["param_true"]) / abs(r["param_true"]) for r in rr]
            rec_rows.append((e, rr[0]["param_name"], len(rr), float(np.median(rel)), float(np.max(rel))))
    summary["parameter_recovery"] = {e: {"parameter": n, "runs": k, "median_rel_error": m, "max_rel_error": x}
                                     for e, n, k, m, x in rec_rows}
    summary["confusion"] = conf
    i = L.index("## Runs")
    L[i:i] = ["## Parameter recovery (runs with a correct top-1)", "",
              "| effect | parameter | runs | median relative error | max relative error |", "|---|---|---|---|---|"]
    L[i + 4:i + 4] = [f"| {e} | {n} | {k} | {100 * m:.2f} % | {100 * x:.2f} % |" for e, n, k, m, x in rec_rows] + \
        ["", "creep, thermal drift: generator forms differ from the candidate terms (no common parameter); "
         "resonance: the generator's 700 Hz continuous mode, Tustin-discretised, is at 659.9 Hz in discrete time.", ""]
    return L, summary


if __name__ == "__main__":
    raise SystemExit(main())
