"""Shared fixtures: a fresh run id, a process group stopped at teardown, scenario files
written into the test's ``tmp_path``, and recorded runs shared by the whole session where
the run itself is not what a test checks (:func:`paper_run`, :func:`square_run_rrd`).

The repository root is :data:`tests.procs.ROOT` (defined there once; modules that need it
at import time import it from there).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.procs import ROOT, ProcessGroup, fresh_run_id, run_cli

MYPY_RESULT = "DRIFTSWARM_TEST_MYPY_RESULT"
"""Environment variable naming the file where the session's mypy leaves its verdict (set
by :func:`pytest_sessionstart`; xdist workers inherit it)."""
MYPY = pytest.StashKey[tuple["subprocess.Popen[str]", threading.Thread]]()
"""The session's mypy process and the thread that leaves its verdict (:func:`_start_mypy`)."""


def tool(name: str) -> str:
    """The console script ``name`` beside this interpreter (else on PATH)."""
    found = Path(sys.executable).parent / name
    return str(found) if found.exists() else (shutil.which(name) or name)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests that share a fixture of this suite scoped wider than one test (a session's
    recorded run, a module's live run) run on one xdist worker, so that the fixture is made
    once: each such test gets the ``xdist_group`` of its connected component (tests joined
    by the shared fixtures they use), for ``--dist loadgroup``. Other tests go wherever a
    worker is free.

    The order is longest first, as a scheduler of indivisible jobs on two machines wants
    it: these groups, then the other ``multiprocess`` tests, then the rest (hundreds of
    short tests, which fill whichever worker ends first)."""
    parent: dict[str, str] = {}

    def find(key: str) -> str:
        while parent.setdefault(key, key) != key:
            key = parent[key]
        return key

    shared: dict[str, list[str]] = {}
    for item in items:
        info = getattr(item, "_fixtureinfo", None)
        keys = []
        for name in (info.names_closure if info is not None else ()):
            defs = info.name2fixturedefs.get(name, ())
            last = defs[-1] if defs else None
            if last is not None and last.scope != "function" \
                    and getattr(last.func, "__module__", "").startswith("tests"):
                keys.append(f"{last.baseid}::{name}")
        shared[item.nodeid] = keys
        for key in keys[1:]:
            parent[find(key)] = find(keys[0])
    for item in items:
        keys = shared[item.nodeid]
        if keys:
            item.add_marker(pytest.mark.xdist_group(find(keys[0])))
    items.sort(key=lambda it: 0 if shared[it.nodeid] else
               1 if it.get_closest_marker("multiprocess") else 2)


MYPY_TEST = "tests/test_lint.py::test_mypy"


def pytest_sessionstart(session: pytest.Session) -> None:
    """In the controller of an xdist run (or a run without xdist): name the file where
    the session's mypy will leave its verdict, in :data:`MYPY_RESULT` (the workers
    inherit it)."""
    if "PYTEST_XDIST_WORKER" not in os.environ:
        os.environ[MYPY_RESULT] = str(Path(tempfile.mkdtemp(prefix="driftswarm-mypy-"))
                                      / "verdict.json")


def pytest_collection_finish(session: pytest.Session) -> None:
    """Without xdist: start mypy once the tests are collected, if ``test_mypy`` is among
    them (xdist workers collect too; their controller starts it)."""
    if "PYTEST_XDIST_WORKER" not in os.environ and \
            any(item.nodeid == MYPY_TEST for item in session.items):
        _start_mypy(session.config)


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node: Any, ids: list[str]) -> None:
    """In the xdist controller: start mypy when a worker's selection holds ``test_mypy``
    (before any test is handed out)."""
    if MYPY_TEST in ids:
        _start_mypy(node.config)


def _start_mypy(config: pytest.Config) -> None:
    """Start the session's mypy (once): it checks the tree on whatever core is idle while
    the tests run, and ``test_mypy``, in whichever worker, reads the verdict it leaves
    whole in the file :data:`MYPY_RESULT` names (a mypy that cannot start leaves that
    as its verdict)."""
    if MYPY in config.stash or config.option.collectonly:
        return
    result = Path(os.environ[MYPY_RESULT])

    def leave(returncode: int, output: str) -> None:
        part = result.with_suffix(".part")
        part.write_text(json.dumps({"returncode": returncode, "output": output}))
        os.replace(part, result)  # whole, or not there

    try:
        proc = subprocess.Popen([tool("mypy")], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, start_new_session=True)
    except OSError as exc:
        leave(-1, f"mypy did not start: {exc}")
        return

    def verdict() -> None:
        out, _ = proc.communicate()
        leave(proc.returncode, out)

    thread = threading.Thread(target=verdict, name="mypy", daemon=True)
    thread.start()
    config.stash[MYPY] = (proc, thread)


def pytest_sessionfinish(session: pytest.Session) -> None:
    """The session's mypy, still running (its test deselected, say), is killed with its
    group; the directory of its verdict is removed."""
    if "PYTEST_XDIST_WORKER" in os.environ:
        return
    started = session.config.stash.get(MYPY, None)
    if started is not None:
        proc, thread = started
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        thread.join(timeout=30)
    result = os.environ.pop(MYPY_RESULT, None)
    if result is not None:
        shutil.rmtree(Path(result).parent, ignore_errors=True)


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


@pytest.fixture(scope="session")
def paper_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One lockstep run of the paper's scenario (100 s, 10,001 states), made once for the
    session: ``runs/<run-id>`` under a temporary directory, with ``runs/latest`` pointing
    at it as ``driftswarm run`` leaves it, and the launcher's stderr beside them in
    ``launcher.stderr``. Tests read it; none may change it."""
    out = tmp_path_factory.mktemp("paper") / "runs"
    rid = fresh_run_id("paper")
    res = run_cli(["run", str(ROOT / "scenarios" / "paper_tree9.toml"), "--run-id", rid,
                   "--out", str(out)], rid, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    (out.parent / "launcher.stderr").write_text(res.stderr)
    return out / rid


@pytest.fixture(scope="session")
def square_run_rrd(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """One lockstep run of the square maneuver (15 s, 1,501 states) with its live view
    saved to a ``.rrd``, made once for the session: (run directory, ``.rrd`` file). The
    viewing, web-view and viz tests replay, serve and read it; none may change it."""
    tmp = tmp_path_factory.mktemp("square")
    rid = fresh_run_id("square")
    rrd = tmp / "live.rrd"
    res = run_cli(["run", str(ROOT / "scenarios" / "square_maneuver.toml"), "--run-id", rid,
                   "--out", str(tmp), "--duration", "15", "--rrd", str(rrd), "--no-progress"],
                  rid, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    return tmp / rid, rrd
