"""Process plumbing shared by every role: stop on SIGINT/SIGTERM, identity, logging."""

from __future__ import annotations

import functools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def package_version() -> str:
    """The installed driftswarm version (or ``0+unknown`` from a source tree)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("driftswarm")
    except PackageNotFoundError:
        return "0+unknown"


def versions() -> dict[str, str]:
    """Versions of driftswarm, Python and the bus/serialization stack (read once; the
    metadata import is deferred to the first call, off every process's start-up path)."""
    return dict(_versions())


@functools.cache
def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"driftswarm": package_version(), "python": sys.version.split()[0]}
    for pkg in ("eclipse-zenoh", "numpy", "scipy", "msgpack", "mcap"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "missing"
    return out


def identity() -> dict[str, Any]:
    """pid and host of this process."""
    return {"pid": os.getpid(), "host": socket.gethostname()}


def wait_all(procs: Sequence[subprocess.Popen[Any]], timeout: float) -> bool:
    """Wait up to ``timeout`` seconds in all for ``procs`` to end; whether they all did."""
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            return False
    return True


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM (installed on the main thread only)."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
    return stop


def setup_logging(name: str, level: str = "INFO") -> logging.Logger:
    """Standard log lines on stderr."""
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), format=LOG_FORMAT,
                        stream=sys.stderr)
    return logging.getLogger(name)


class RateLimitedLog:
    """Logs at most one line per key per ``interval`` seconds, with the count suppressed."""

    def __init__(self, log: logging.Logger, interval: float = 5.0) -> None:
        self.log, self.interval = log, interval
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warning(self, key: str, msg: str) -> None:
        import time

        now = time.monotonic()
        with self._lock:
            if now - self._last.get(key, -1e9) < self.interval:
                self._suppressed[key] = self._suppressed.get(key, 0) + 1
                return
            n = self._suppressed.pop(key, 0)
            self._last[key] = now
        self.log.warning("%s%s", msg, f" (+{n} suppressed)" if n else "")
