"""Shared fixtures: a fresh run id, a process group stopped at teardown, and scenario
files written into the test's ``tmp_path``.

The repository root is :data:`tests.procs.ROOT` (defined there once; modules that need it
at import time import it from there).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from tests.procs import ProcessGroup, fresh_run_id


@pytest.fixture
def run_id(request: pytest.FixtureRequest) -> str:
    """A fresh run id tagged with (the start of) the test's name."""
    name = request.node.name.removeprefix("test_")
    return fresh_run_id(re.sub(r"[^A-Za-z0-9]+", "-", name)[:24].strip("-"))


@pytest.fixture
def procs() -> Iterator[ProcessGroup]:
    """Starts processes (``procs(argv, token)``, as :func:`tests.procs.started` does) and
    kills them all at teardown, or earlier at ``procs.stop()``."""
    with ProcessGroup() as group:
        yield group


@pytest.fixture
def scenario_file(tmp_path: Path) -> Callable[..., Path]:
    """``scenario_file(text, name="s.toml")``: write scenario TOML into ``tmp_path``."""

    def write(text: str, name: str = "s.toml") -> Path:
        path = tmp_path / name
        path.write_text(text)
        return path

    return write
