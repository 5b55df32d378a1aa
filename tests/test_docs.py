"""The API reference (docs/api, Sphinx autodoc from the docstrings) builds without a warning.

``make docs`` builds the same into out/docs. Needs the ``[docs]`` extra (sphinx).
"""

from __future__ import annotations

from pathlib import Path

import pytest

pytest.importorskip("sphinx", reason="sphinx is not installed: install the [docs] extra (make install)")

from sphinx.cmd.build import build_main  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
API = ROOT / "docs" / "api"


def test_api_reference_builds_with_warnings_as_errors(tmp_path, capsys):
    out = tmp_path / "html"
    rc = build_main(["-b", "html", "-W", "--keep-going", "-q", "-d", str(tmp_path / "doctrees"), str(API), str(out)])
    err = capsys.readouterr().err
    assert rc == 0, f"sphinx-build -W failed (the warnings name the docstrings):\n{err[-6000:]}"
    pages = {p.name: p.read_text(encoding="utf-8") for p in out.glob("*.html")}
    assert {"index.html", "piezo_env.html", "tuners.html", "baselines.html"} <= set(pages)
    # the main entry points of each package are documented from their docstrings
    for page, ids in {"piezo_env.html": ("piezo_env.simulator.Simulator.run", "piezo_env.params.TwinParams",
                                         "piezo_env.control.gains.Gains", "piezo_env.envs.piezo_stage.PiezoStageEnv",
                                         "piezo_env.diagnosis.core.diagnose", "piezo_env.stability.small_gain"),
                      "tuners.html": ("tuners.gaintable.GainTable.to_c_header", "tuners.bo.TuneConfig", "tuners.bo.tune",
                                      "tuners.rl.train"),
                      "baselines.html": ("baselines.thesis.thesis_gains", "baselines.reproduce.reproduce",
                                         "baselines.evaluate.evaluate_baseline")}.items():
        for i in ids:
            assert f'id="{i}"' in pages[page], (page, i)
