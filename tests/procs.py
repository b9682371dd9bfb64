"""Helpers for multi-process tests: hard timeouts, process-group kills, no orphans.

Every test uses a fresh run id and fresh ports; :func:`pids_with` finds any process whose
command line carries the run id, so nothing started by a test can outlive it.

:data:`ROOT`, the repository root, is defined here once for the whole suite.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Self

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "driftswarm"]


def fresh_run_id(tag: str) -> str:
    return f"t-{tag}-{uuid.uuid4().hex[:10]}"


def _parent_and_session(stat: str) -> tuple[int, int]:
    """(parent pid, session id) from the text of ``/proc/<pid>/stat``."""
    fields = stat.rsplit(")", 1)[1].split()
    return int(fields[1]), int(fields[3])


def pids_with(token: str, session: int | None = None) -> list[int]:
    """PIDs of live processes whose command line contains ``token``.

    With ``session`` (the session a test started its command in), only the processes of
    that session and those that left it for a session of their own (the rerun web server
    does) whose parent is gone or is in that session: another test's processes, whose
    command lines may share the token (a sweep's check runs all have run ids starting
    ``sweep-check-``), are never among them.
    """
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if token not in cmd or ") Z " in stat:
            continue
        if session is not None:
            ppid, sid = _parent_and_session(stat)
            if sid != session and not (sid == int(d.name) and _in_session(ppid, session)):
                continue
        out.append(int(d.name))
    return out


def _in_session(pid: int, session: int) -> bool:
    """Whether ``pid`` is gone, init, or a live process of ``session``."""
    if pid <= 1:
        return True
    try:
        return _parent_and_session(Path(f"/proc/{pid}/stat").read_text())[1] == session
    except OSError:
        return True


def reap(token: str, timeout: float = 5.0, session: int | None = None) -> list[int]:
    """SIGKILL every process carrying ``token`` (with ``session``: of that session only,
    as :func:`pids_with` selects); returns those that had to be killed."""
    killed = pids_with(token, session)
    for pid in killed:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + timeout
    while pids_with(token, session) and time.monotonic() < deadline:
        time.sleep(0.05)
    return killed


@contextmanager
def started(argv: list[str], token: str, **kw: object) -> Iterator[subprocess.Popen[str]]:
    """Start a process in its own session; on exit kill its group and anything with token."""
    env = dict(os.environ, CI="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, text=True, start_new_session=True,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, **kw)  # type: ignore[call-overload]
    try:
        yield proc
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired, ValueError):
            proc.communicate(timeout=10)
        reap(token, session=proc.pid)


class ProcessGroup:
    """Processes entered with :func:`started` on one ``ExitStack``: :meth:`stop` (or leaving
    the ``with`` block) kills them, the last started first, and reaps their tokens."""

    def __init__(self) -> None:
        self._stack = ExitStack()

    def __call__(self, argv: list[str], token: str, **kw: object) -> subprocess.Popen[str]:
        """Start ``argv`` as :func:`started` does; it is stopped with the group."""
        return self._stack.enter_context(started(argv, token, **kw))

    def stop(self) -> None:
        """Kill and reap everything started so far (the group can start more after)."""
        self._stack.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def run_cli(args: list[str], token: str, timeout: float) -> subprocess.CompletedProcess[str]:
    """Run ``driftswarm ARGS`` to completion with a hard timeout."""
    with started([*CLI, *args], token) as proc:
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f"driftswarm {' '.join(args)} exceeded {timeout} s") from exc
        return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def wait_for(pred, timeout: float, what: str, interval: float = 0.05) -> None:  # type: ignore[no-untyped-def]
    """Poll ``pred()`` until true (tests only; the product never coordinates this way)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def wait_until_gone(token: str, timeout: float, what: str) -> None:
    """Poll until no live process carries ``token``."""
    wait_for(lambda: not pids_with(token), timeout, what)


def wait_for_recording(run_dir: Path, timeout: float, what: str,
                       more_than: int | None = None) -> None:
    """Poll until ``run_dir/run.mcap`` exists and, given ``more_than``, holds more than that
    many bytes."""
    mcap = run_dir / "run.mcap"

    def ready() -> bool:
        try:
            size = mcap.stat().st_size
        except OSError:
            return False
        return more_than is None or size > more_than

    wait_for(ready, timeout, what)


def wait_for_processes(run_dir: Path, count: int, timeout: float, what: str) -> None:
    """Poll until ``run_dir/meta.json`` lists ``count`` processes (a file that is missing
    or being rewritten counts as not yet)."""
    meta = run_dir / "meta.json"

    def ready() -> bool:
        try:
            processes = json.loads(meta.read_text()).get("processes", {})
        except (OSError, ValueError):
            return False
        return len(processes) == count

    wait_for(ready, timeout, what)
