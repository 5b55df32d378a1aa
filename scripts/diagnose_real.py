"""Diagnose every real recording of ``../shared/data/real/`` with the default protocol
(interleaved held-out blocks, coverage check, plant_dynamics first, verdict only when the
held-out part is explained) and summarise verdicts, reasons and coverage.

    .venv/bin/python scripts/diagnose_real.py [--data ../shared/data/real] [--out out/diagnosis_real]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: file → (column mapping, read options); the mappings of ``shared/data/real/README.md``
FILES = {
    "smarthysteresis/hysteresis_v_150_1hz.csv": ("t=col1,u0=col3*0.1,y0=col2", {"header": False, "t_rtol": 1e-3}),
    "yan9a/Model_Vi_Do.dat": ("u0=col0,y0=col4", {"header": False, "sample_rate_hz": 200.0}),
    "yan9a/Test_Vi_Do_Di.dat": ("u0=col0,y0=col4", {"header": False, "sample_rate_hz": 200.0}),
}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, default=Path("/work/shared/data/real"))
    ap.add_argument("--out", type=Path, default=Path("out/diagnosis_real"))
    ap.add_argument("--split", default="interleaved")
    a = ap.parse_args(argv)
    from piezo_env.diagnosis import diagnose, write_report
    from piezo_env.diagnosis.report import to_json
    from piezo_env.recording import read_recording

    rows = []
    for rel, (mapping, kw) in FILES.items():
        path = a.data / rel
        if not path.exists():
            print(f"{rel}: missing")
            continue
        rec = read_recording(path, mapping=mapping, **kw)
        res = diagnose(rec, split=a.split)
        d = a.out / Path(rel).stem
        write_report(res, d)
        full = to_json(res, full=True)
        (d / "diagnosis_full.json").write_text(json.dumps(full, indent=2) + "\n")
        row = {"file": rel, "verdict": full["verdict"], "reason": full["reason"], "coverage": full["coverage"],
               "nominal": full["nominal"], "final": full["final"],
               "findings": [(f["effect"], f["nrmse_test_before"], f["nrmse_test_after"], f["delta_bic"])
                            for f in full["findings"]],
               "plant_kept": bool(full.get("plant", {}).get("kept")), "static_plant": full["recording"]["static_plant"]}
        rows.append(row)
        print(json.dumps(row, default=float))
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "summary.json").write_text(json.dumps(rows, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
