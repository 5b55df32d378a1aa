"""optuna-dashboard opens the studies of a tune (docs/TUNING.md, "Watching a tune").

A tiny tune through the CLI with the demo preset (its study names: ``piezo-1Hz-<hash>`` for the
stair row, ``piezo-30Hz-<hash>``) into a SQLite file, then optuna-dashboard's WSGI app, called
in-process, lists the studies and their trials. Needs the ``[docs]`` extra (optuna-dashboard).
"""

from __future__ import annotations

import io
import json
from wsgiref.util import setup_testing_defaults

import pytest

pytest.importorskip("optuna", reason="optuna is not installed: install the [tune] extra (make install)")
optuna_dashboard = pytest.importorskip("optuna_dashboard",
                                       reason="optuna-dashboard is not installed: install the [docs] extra (make install)")

import optuna  # noqa: E402

from piezo_env.cli import main  # noqa: E402
from tuners.gaintable import GainTable  # noqa: E402


def _get(app, path: str):
    environ = {"PATH_INFO": path, "REQUEST_METHOD": "GET", "QUERY_STRING": ""}
    setup_testing_defaults(environ)
    environ["wsgi.input"] = io.BytesIO(b"")
    status = []
    body = b"".join(app(environ, lambda s, headers, exc_info=None: status.append(s)))
    return status[0], body


def test_dashboard_lists_the_demo_tunes_studies(tmp_path):
    url = f"sqlite:///{tmp_path}/tune.db"
    n = 5
    assert main(["tune", "--preset", "demo", "--frequencies", "30", "--trials", str(n), "--storage", url,
                 "--out", str(tmp_path / "table.json"), "--no-progress"]) == 0
    table = GainTable.load(tmp_path / "table.json")
    names = {s["name"] for s in table.provenance["study"].values()}
    assert len(names) == 2 and all(nm.startswith("piezo-") for nm in names)
    assert {nm.split("-")[1] for nm in names} == {"1Hz", "30Hz"}

    app = optuna_dashboard.wsgi(url)
    status, body = _get(app, "/api/studies")
    assert status.startswith("200"), status
    listed = {s["study_name"]: s["study_id"] for s in json.loads(body)["study_summaries"]}
    assert set(listed) == names
    for name, sid in listed.items():
        status, body = _get(app, f"/api/studies/{sid}")
        assert status.startswith("200"), status
        detail = json.loads(body)
        expected = optuna.load_study(study_name=name, storage=url).trials
        assert len(detail["trials"]) == len(expected) == n
        assert detail["directions"] == ["minimize"]
    status, body = _get(app, "/dashboard")
    assert status.startswith("200") and b"<html" in body.lower()
