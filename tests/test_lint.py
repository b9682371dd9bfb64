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
    """mypy's verdict, from the session's run (:func:`tests.conftest._start_mypy`, started
    whenever this test is selected)."""
    result = os.environ.get(MYPY_RESULT)
    assert result, f"{MYPY_RESULT} unset: tests/conftest.py's pytest_sessionstart names it"
    wait_for(Path(result).exists, 600, "the session's mypy")
    verdict = json.loads(Path(result).read_text())
    assert verdict["returncode"] == 0, verdict["output"]
