"""Process plumbing shared by every role: stop on SIGINT/SIGTERM, identity, logging."""

from __future__ import annotations

import _thread
import atexit
import faulthandler
import functools
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any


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


EXIT_INTERRUPTED = 130
"""Exit code of a process ended by SIGINT or SIGTERM."""


def exit_now(code: int) -> None:
    """End the process at once with ``code`` (``os._exit``: no clean-up, no atexit), after
    flushing stdout and stderr (a closed stream is skipped)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


_EARLY_SIGNALS: list[float] = []
"""Monotonic times of the SIGINTs :func:`interrupt_on_sigint`'s handler turned into a
KeyboardInterrupt (one Python then drops is recognised by them)."""


def _interrupt(_signum: int, _frame: object) -> None:
    """SIGINT before the command's own handling: remembered, then KeyboardInterrupt."""
    _EARLY_SIGNALS.append(time.monotonic())
    raise KeyboardInterrupt


REDELIVER_S = 0.05
"""A SIGINT Python could not raise is delivered again this long after (s): by then the
callback that could not raise it has returned."""


_REDELIVERY = threading.Lock()
"""Held while a re-delivery is pending: one lost SIGINT is delivered again once."""


def _deliver_sigint() -> None:
    """Deliver a lost SIGINT again (:func:`_quiet_lost_interrupt`'s timer)."""
    _REDELIVERY.release()
    handler = signal.getsignal(signal.SIGINT)
    if handler is signal.SIG_DFL:  # Python's handling is gone: the default action, as asked
        os.kill(os.getpid(), signal.SIGINT)
    elif handler is not signal.SIG_IGN:
        _thread.interrupt_main(signal.SIGINT)


def _quiet_lost_interrupt(hook: Callable[[Any], None]) -> Callable[[Any], None]:
    """``sys.unraisablehook`` that takes a KeyboardInterrupt Python could not raise and
    delivers its SIGINT again, :data:`REDELIVER_S` later, to whatever handles SIGINT then
    (a KeyboardInterrupt at the next ordinary line, or the stop of
    :func:`stop_on_signals`); at most one re-delivery is pending. Other exceptions, and
    one lost while the interpreter exits (an atexit callback: delivered again, it would
    cut the next one short too), go to ``hook``."""

    def unraisable(arg: Any) -> None:
        lost = isinstance(arg.exc_value, KeyboardInterrupt) and bool(_EARLY_SIGNALS)
        exiting = sys.is_finalizing() or "atexit" in str(getattr(arg, "err_msg", "") or "")
        if not lost or exiting:
            hook(arg)
            return
        if not _REDELIVERY.acquire(blocking=False):
            return  # one is on its way
        # not from here: an interrupt raised while the callback still runs is lost again
        again = threading.Timer(REDELIVER_S, _deliver_sigint)
        again.daemon = True
        again.start()

    return unraisable


def interrupt_on_sigint(*, even_if_ignored: bool = False) -> None:
    """Make SIGINT a KeyboardInterrupt that is never lost (main thread only).

    Python drops an exception raised while it runs a callback that cannot raise: a
    KeyboardInterrupt from Ctrl-C during an import's module lock clean-up is printed as
    "Exception ignored" and the command goes on. The handler installed here also records
    the signal: such a KeyboardInterrupt is not printed but delivered again once the
    callback is over (:func:`_quiet_lost_interrupt`), to whatever handles SIGINT then
    (:func:`stop_on_signals`, if the command installs it meanwhile).

    Parameters
    ----------
    even_if_ignored : bool
        Also when SIGINT is ignored (a shell's background job); else an ignored SIGINT
        stays ignored.
    """
    if threading.current_thread() is not threading.main_thread():
        return
    if even_if_ignored or signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _interrupt)
        if not getattr(sys.unraisablehook, "_driftswarm", False):
            hook = _quiet_lost_interrupt(sys.unraisablehook)
            hook._driftswarm = True  # type: ignore[attr-defined]
            sys.unraisablehook = hook


def stop_on_signals(*, hard_exit_after: float | None = None,
                    before_hard_exit: Callable[[], None] | None = None) -> threading.Event:
    """An event set by SIGINT or SIGTERM (installed on the main thread only).

    Parameters
    ----------
    hard_exit_after : float or None
        Wall seconds after the first SIGINT/SIGTERM after which the process ends with
        ``os._exit(130)`` if it has not ended by itself. A watchdog thread learns of the
        signal through :func:`signal.set_wakeup_fd`, which the interpreter writes from
        its C-level handler: it fires even while the main thread is blocked in native
        code (a flush to a viewer that is gone), where a Python-level handler never
        runs. Native code that holds the GIL would hold the watchdog too: from its
        wake-up on, :func:`faulthandler.dump_traceback_later` (a C thread) ends the
        process ``NATIVE_EXIT_S`` later still, with exit code 1 and every thread's
        traceback on stderr. None: no watchdog.
    before_hard_exit : callable or None
        Called by the watchdog just before ``os._exit`` (end child processes here: they
        would outlive the exit).

    A SIGINT whose KeyboardInterrupt was lost before (:func:`interrupt_on_sigint`) is
    delivered again, to this handler if it is installed by then.
    """
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)
        if hard_exit_after is not None:
            _hard_exit_watchdog(stop, hard_exit_after, before_hard_exit)
    return stop


def _hard_exit_watchdog(stop: threading.Event, after: float,
                        before: Callable[[], None] | None) -> None:
    """Start the watchdog of :func:`stop_on_signals` (main thread only)."""
    rfd, wfd = socket.socketpair()
    wfd.setblocking(False)
    signal.set_wakeup_fd(wfd.fileno(), warn_on_full_buffer=False)
    wanted = {int(signal.SIGINT), int(signal.SIGTERM)}
    fault_fd = _fault_fd()

    def watch() -> None:
        while True:
            data = rfd.recv(64)
            if not data:
                return
            if wanted & set(data):  # before _QUIT: a signal just before the exit counts
                break
            if _QUIT in data:
                return  # the process is ending by itself
        stop.set()
        try:
            faulthandler.dump_traceback_later(after + NATIVE_EXIT_S, exit=True, file=fault_fd)
        except (OSError, ValueError, RuntimeError):
            pass  # without the last resort, the hard exit below still comes
        time.sleep(after)
        try:
            if before is not None:
                before()
        finally:
            exit_now(EXIT_INTERRUPTED)

    thread = threading.Thread(target=watch, name="hard-exit", daemon=True)
    thread.start()
    _WATCHDOG_SOCKETS.append((rfd, wfd))

    def disarm() -> None:
        """At a normal exit: end the watchdog thread before the interpreter finalizes (a
        thread still blocked in ``recv`` then kept a viewer from exiting). After a
        signal (``stop`` is set by its handler before any exit), the watchdog counts
        down, or will once it reads the signal: the exit goes on without waiting for it,
        and the hard exit still comes if the rest of the exit hangs."""
        try:
            signal.set_wakeup_fd(-1)
            wfd.send(bytes([_QUIT]))
        except (OSError, ValueError):
            return
        if not stop.is_set():
            thread.join(timeout=0.5)

    atexit.register(disarm)


def _fault_fd() -> int:
    """A descriptor of this process's stderr for faulthandler, duplicated now (it needs a
    real descriptor, and ``sys.stderr`` may be replaced, closed or have none); one on
    the null device if there is no stderr."""
    try:
        return os.dup(2)
    except OSError:
        return os.open(os.devnull, os.O_WRONLY)


NATIVE_EXIT_S = 0.5
"""The GIL-free last resort of the hard exit comes this long after it (s)."""
_QUIT = 0
"""Byte that tells the watchdog thread to end (no signal is numbered 0)."""
_WATCHDOG_SOCKETS: list[tuple[socket.socket, socket.socket]] = []
"""Keeps the watchdog's socket pair open for the life of the process."""


LOG_LEVEL_ENV = "DRIFTSWARM_LOG_LEVEL"
"""Environment variable with the log level (``WARNING`` for ``driftswarm -q``, ``DEBUG``
for ``-v``): set by the command line, inherited by every process a command starts."""


class _Formatter(logging.Formatter):
    """The command line's one format: ``driftswarm NAME: message``, with ``warning: ``
    or ``error: `` before the message of those levels (as the commands print them)."""

    def format(self, record: logging.LogRecord) -> str:
        level = "" if record.levelno < logging.WARNING else f"{record.levelname.lower()}: "
        return f"driftswarm {record.name}: {level}{record.getMessage()}"


def log_level() -> int:
    """The level from :data:`LOG_LEVEL_ENV` (INFO if unset or unknown)."""
    level = getattr(logging, os.environ.get(LOG_LEVEL_ENV, "INFO").upper(), logging.INFO)
    return level if isinstance(level, int) else logging.INFO


def say(text: str) -> None:
    """A progress or info line on stderr, left out under ``driftswarm -q`` (the level of
    :func:`log_level` above INFO)."""
    if log_level() <= logging.INFO:
        print(text, file=sys.stderr, flush=True)


def setup_logging(name: str, level: str | None = None) -> logging.Logger:
    """Log lines on stderr in the command line's one format, at ``level`` (default: the
    level of :func:`log_level`)."""
    if not logging.getLogger().handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_Formatter())
        logging.getLogger().addHandler(handler)
    logging.getLogger().setLevel(log_level() if level is None
                                 else getattr(logging, level.upper(), logging.INFO))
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
