"""The second table of ``piezo-lab evaluate --baseline all``: every method tuned with the same budget.

Reads a ``piezo-lab-tuned-methods/1`` file (``piezo-lab tune --method all``; the shipped one is
:data:`SHIPPED`), runs each method at its tuned point per reference on the evaluation's seeds
(held out: the tune scores on 100-103, evaluate on 0, 1, 2) with the evaluation's duration, and
sets the numbers beside the method's published-gains run on the twin and beside the published
numbers of the thesis (Tables 7-10…7-13) and of the compared papers (Figs. 7-23, 7-29, 7-35).
:func:`claim` tests the issue's claim: the thesis's method, tuned, lower than every other tuned
method at 30, 60 and 100 Hz.
"""

from __future__ import annotations

import math
from pathlib import Path

from piezo_env import TwinParams

from .evaluate import COMPARISON_FIGURES, _f, run_reference, simulator_for
from .published import PUBLISHED
from .spaces import baseline_at
from .thesis import REFERENCES

#: the format tag of a tuned-methods file (written by ``tuners.method_tune.save``)
FORMAT = "piezo-lab-tuned-methods/1"


def load(path) -> dict:
    """Read a ``piezo-lab-tuned-methods/1`` file (InputError naming the file if it is not one)."""
    from piezo_env.files import InputError, read_json_object

    d = read_json_object(path, "--tuned")
    if d.get("format") != FORMAT or not isinstance(d.get("methods"), dict):
        raise InputError(f"--tuned {path}: not a {FORMAT} file (format {d.get('format')!r}); write one with "
                         "piezo-lab tune --method all")
    return d


#: the tuned file shipped with the lab (``evaluate --baseline all`` reads it unless ``--tuned`` says otherwise)
SHIPPED = Path(__file__).resolve().parent / "data" / "tuned_methods.json"
#: the references of the claim
CLAIM_REFERENCES = ("sine30", "sine60", "sine100")


def evaluate_tuned(tuned: dict, params: TwinParams | None = None, seeds=(0, 1, 2), duration_s: float = 1.0,
                   names=None, progress=None) -> dict:
    """Each method of ``tuned`` (or ``names``) at its tuned point per reference, metrics averaged over ``seeds``."""
    out = {}
    for name, rep in tuned["methods"].items():
        if names is not None and name not in names:
            continue
        sim = simulator_for(name, params)
        results = []
        for ref_name in REFERENCES:
            row = rep["references"].get(ref_name)
            if row is None:
                continue
            metrics, _g = run_reference(baseline_at(name, row["params"]), sim, ref_name, seeds, duration_s)
            entry = {"baseline": name, "reference": ref_name, **metrics, "params": row["params"]}
            results.append(entry)
            if progress:
                progress(entry)
        out[name] = {"baseline": name, "results": results, "constraint": rep.get("constraint"),
                     "constrained": rep.get("constrained")}
    s = tuned.get("settings", {})
    return {"methods": out, "tuned_settings": s,
            "settings": {"seeds": list(seeds), "duration_s": duration_s, "compared_path": "b"}}


def _cell(e) -> str:
    if e is None:
        return f"{'-':>11s}"
    if e["diverged"]:
        return f"{'DIVERGED':>11s}"
    return f"{e['error_std_nm']['b']:5.1f}({e['error_std_nm']['a']:4.1f})".rjust(11)


def worse_path(e) -> float:
    """max(std A, std B) [nm] of one result (inf if it diverged): the figure the tune minimises."""
    if e["diverged"]:
        return math.inf
    return max(e["error_std_nm"]["a"], e["error_std_nm"]["b"])


def claim(tuned_report: dict, by: str = "b") -> dict:
    """Is the thesis, tuned, lower than every other tuned method at 30, 60 and 100 Hz?

    :param by: ``"b"`` (the edge path B, the thesis's compared figure) or ``"worse"`` (max of the
        two paths, what the tune minimises).
    :returns: ``{reference: {"holds", "thesis_nm", "lower": {method: nm}}}`` and ``"holds"`` overall.
    """
    val = (lambda e: math.inf if e["diverged"] else e["error_std_nm"]["b"]) if by == "b" else worse_path
    methods = tuned_report["methods"]
    if "thesis" not in methods:
        raise KeyError("the tuned file has no 'thesis' entry: tune it with piezo-lab tune --method thesis")
    by_ref = {n: {e["reference"]: e for e in rep["results"]} for n, rep in methods.items()}
    out = {}
    for r in CLAIM_REFERENCES:
        if r not in by_ref["thesis"]:
            out[r] = {"holds": None, "thesis_nm": None, "lower": {}}     # not in the tuned file
            continue
        th = val(by_ref["thesis"][r])
        lower = {n: val(d[r]) for n, d in by_ref.items() if n != "thesis" and r in d and val(d[r]) <= th}
        out[r] = {"holds": not lower, "thesis_nm": th, "lower": lower}
    known = [out[r]["holds"] for r in CLAIM_REFERENCES if out[r]["holds"] is not None]
    out["holds"] = bool(known) and all(known) and len(known) == len(CLAIM_REFERENCES)
    return out


def format_tuned(tuned_report: dict, published_report: dict | None = None) -> str:
    """The tuned table beside each method's published-gains run and the published numbers."""
    s = tuned_report["tuned_settings"]
    ev = tuned_report["settings"]
    head = f"{'method':26s} " + " ".join(f"{r:>11s}" for r in REFERENCES)
    lines = [f"tuned with the same budget ({s.get('n_trials')} trials each per reference; sampler {s.get('sampler')} "
             f"seed {s.get('seed')}, training seeds {s.get('seeds')}, reported on held-out seeds {ev['seeds']}): "
             "error std, edge path B [nm] (path A in parentheses); 'as published' = the same method with its "
             "published gains on the twin (the first table)", head]
    pub_methods = (published_report or {}).get("methods", {})
    for name, rep in tuned_report["methods"].items():
        by = {e["reference"]: e for e in rep["results"]}
        lines.append(f"{name + ' tuned':26s} " + " ".join(_cell(by.get(r)) for r in REFERENCES)
                     + ("" if rep.get("constrained") else "  (no robust-stability constraint)"))
        if name in pub_methods:
            pb = {e["reference"]: e for e in pub_methods[name]["results"]}
            lines.append(f"{'  as published':26s} " + " ".join(_cell(pb.get(r)) for r in REFERENCES))
    lines += ["", "published numbers (the thesis's tables and comparison figures; not on this twin's seeds):", head]
    lines.append(f"{'thesis (Tables 7-10…7-13)':26s} " + " ".join(f"{_f(PUBLISHED['thesis']['std_nm'][r], 2, 11)}"
                                                         for r in REFERENCES))
    for key, fig_std, fig_rng in COMPARISON_FIGURES:
        pub = PUBLISHED[key]
        lines.append(f"{(key[:16] + ' ' + fig_std):26s} " + " ".join(f"{_f(pub['std_nm'][r], 2, 11)}" for r in REFERENCES)
                     + f"  ({pub['source']}; ranges {fig_rng})")
    if "thesis" in tuned_report["methods"]:
        for by, what in (("b", "edge path B"), ("worse", "worse of paths A, B")):
            c = claim(tuned_report, by)
            parts = []
            for r in CLAIM_REFERENCES:
                cr = c[r]
                if cr["holds"] is None:
                    parts.append(f"{r} not in the tuned file")
                    continue
                parts.append(f"{r} {'holds' if cr['holds'] else 'fails'} (thesis {cr['thesis_nm']:.1f}"
                             + ("" if cr["holds"] else "; lower or equal: " + ", ".join(
                                 f"{n} {v:.1f}" for n, v in sorted(cr["lower"].items(), key=lambda kv: kv[1])))
                             + ")")
            lines.append(f"claim, the thesis tuned lowest at 30/60/100 Hz ({what}): "
                         f"{'HOLDS' if c['holds'] else 'UNDETERMINED' if any(c[r]['holds'] is None for r in CLAIM_REFERENCES) else 'DOES NOT HOLD'}: " + "; ".join(parts))
    return "\n".join(lines)
