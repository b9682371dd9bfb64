"""ruff and mypy, as configured in pyproject.toml, pass on the tree."""

import subprocess

import pytest

from tests.conftest import MYPY, tool
from tests.procs import ROOT


def test_ruff() -> None:
    res = subprocess.run([tool("ruff"), "check", "."], cwd=ROOT, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr


def test_mypy(request: pytest.FixtureRequest) -> None:
    """mypy's verdict: from the run :func:`tests.conftest.pytest_collection_finish`
    started at collection, or (the test run on its own some other way) one run here."""
    proc = request.config.stash.get(MYPY, None)
    if proc is None:
        res = subprocess.run([tool("mypy")], cwd=ROOT, capture_output=True, text=True,
                             timeout=600)
        assert res.returncode == 0, res.stdout + res.stderr
        return
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out
