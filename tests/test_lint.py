"""ruff and mypy, as configured in pyproject.toml, pass on the tree."""

import json
import os
import subprocess
from pathlib import Path

import pytest

from tests.conftest import MYPY_RESULT, tool
from tests.procs import ROOT, wait_for


def test_ruff() -> None:
    res = subprocess.run([tool("ruff"), "check", "."], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr


@pytest.mark.timeout(660)
def test_mypy() -> None:
    """mypy's verdict: from the session's run (:func:`tests.conftest._start_mypy`), or,
    without a session that names its file (this test run some other way), one run here."""
    result = os.environ.get(MYPY_RESULT)
    if result is None:
        res = subprocess.run([tool("mypy")], cwd=ROOT, capture_output=True, text=True,
                             timeout=600)
        assert res.returncode == 0, res.stdout + res.stderr
        return
    wait_for(Path(result).exists, 600, "the session's mypy")
    verdict = json.loads(Path(result).read_text())
    assert verdict["returncode"] == 0, verdict["output"]
