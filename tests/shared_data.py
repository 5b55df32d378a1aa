"""Where the tests find the project's shared data (the thesis's folder ``shared/``: real recordings).

``$PIEZO_LAB_SHARED`` if set, else ``../shared`` beside the checkout. A test that needs the data
skips with the path in its reason when it is absent, except under ``PIEZO_LAB_REQUIRE_SHARED=1``
(``.ci/run`` sets it): then it fails, so that CI never passes by skipping in silence.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHARED = Path(os.environ["PIEZO_LAB_SHARED"]) if os.environ.get("PIEZO_LAB_SHARED") else ROOT.parent / "shared"
REAL = SHARED / "data" / "real"
REQUIRED = os.environ.get("PIEZO_LAB_REQUIRE_SHARED") == "1"


def require_real(path: Path) -> None:
    """Skip (or, in CI, fail) the calling test when ``path`` of the shared data is missing."""
    if Path(path).exists():
        return
    msg = (f"{path} not present: the shared data are looked for at $PIEZO_LAB_SHARED or ../shared beside the "
           f"checkout ({SHARED})")
    if REQUIRED:
        pytest.fail(msg + "; PIEZO_LAB_REQUIRE_SHARED=1 makes this an error", pytrace=False)
    pytest.skip(msg)
