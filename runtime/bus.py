"""Zenoh session configuration shared by every process.

Default: a private network on loopback with explicit endpoints and scouting off
(nothing to install, nothing to start first). The world's session runs in ``router``
mode and listens; agents, the viewer and tools connect to it as ``client``s, so every
message passes through one place that can route (and, later, enforce access control).
A Python router is a real Zenoh router (routing, ACL, TLS), without zenohd's plugins.
Peers would need gossip and a listener each to reach one another; clients do not.
``--connect`` (repeatable) and ``--zenoh-config FILE`` join an existing router or
network instead, so agents can live on other machines.

A configuration is loaded before anything joins: a missing or invalid ``--zenoh-config``
file (or endpoint) is one line on stderr and exit 2. A client that connects waits at most
``--connect-timeout`` seconds (default :data:`CONNECT_TIMEOUT_S`) for the network (its
``--connect`` endpoints, else those the configuration file lists), saying
every :data:`PROGRESS_S` seconds that it is still waiting, then fails with one line and
exit 3.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import re
import sys
import threading
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
CONNECT_TIMEOUT_S = 30.0
"""How long a client waits for the network by default (s)."""
PROGRESS_S = 5.0
"""A waiting client says so this often (s)."""
EXIT_USAGE, EXIT_UNREACHABLE = 2, 3


@dataclass(frozen=True)
class BusOptions:
    """How a process joins the bus.

    Attributes
    ----------
    mode : str
        ``router``, ``peer`` or ``client``.
    listen, connect : tuple of str
        Zenoh endpoints.
    config_file : str or None
        A JSON5 zenoh config; listed endpoints and mode still apply on top of it.
    connect_timeout : float
        A client with ``connect`` endpoints waits this long (s) for the network.
    extra : tuple of (str, str)
        Further ``(key, JSON5 value)`` settings applied last (a router's ACL, its
        user/password file, its TLS files); not part of :meth:`argv`.
    """

    mode: str = "client"
    listen: tuple[str, ...] = field(default_factory=tuple)
    connect: tuple[str, ...] = field(default_factory=tuple)
    config_file: str | None = None
    connect_timeout: float = CONNECT_TIMEOUT_S
    extra: tuple[tuple[str, str], ...] = ()

    def argv(self) -> list[str]:
        """The command-line form of these options (for the launcher)."""
        out = ["--zenoh-mode", self.mode]
        for e in self.listen:
            out += ["--listen", e]
        for e in self.connect:
            out += ["--connect", e]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
        if self.connect_timeout != CONNECT_TIMEOUT_S:
            out += ["--connect-timeout", repr(self.connect_timeout)]
        return out


def add_bus_args(ap: argparse.ArgumentParser) -> None:
    """Add ``--connect``, ``--listen``, ``--zenoh-config`` and ``--zenoh-mode``."""
    g = ap.add_argument_group("zenoh")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to connect to (repeatable)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (repeatable)")
    g.add_argument("--zenoh-config", metavar="FILE", help="JSON5 zenoh configuration file")
    g.add_argument("--zenoh-mode", choices=("router", "peer", "client"), default=None,
                   help="zenoh mode (default: router for the world, client for the others)")
    add_connect_timeout_arg(g)


def add_connect_timeout_arg(ap: Any) -> None:
    """``--connect-timeout S`` (a positive finite number of seconds)."""
    ap.add_argument("--connect-timeout", type=_timeout, default=CONNECT_TIMEOUT_S, metavar="S",
                    help=f"wait at most S seconds for the network (default {CONNECT_TIMEOUT_S:g})")


def _timeout(text: str) -> float:
    val = float(text)
    if not (math.isfinite(val) and val > 0):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return val


def bus_options(args: argparse.Namespace, *, default_listen: tuple[str, ...] = (),
                default_connect: tuple[str, ...] = (), default_mode: str = "client"
                ) -> BusOptions:
    """Build :class:`BusOptions`; the defaults apply only when no endpoint and no file is given."""
    listen, connect = tuple(args.listen), tuple(args.connect)
    if not listen and not connect and not args.zenoh_config:
        listen, connect = default_listen, default_connect
    return BusOptions(args.zenoh_mode or default_mode, listen, connect, args.zenoh_config,
                      args.connect_timeout)


def one_line(exc: BaseException) -> str:
    """A zenoh error as one line: its location and message, without the source path."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    where = next((ln[3:].strip() for ln in lines if ln.startswith("-->")), "")
    said = next((ln[1:].strip() for ln in lines if ln.startswith("=")), "")
    text = f"line:column {where}: {said}" if where and said else " ".join(lines)
    return re.sub(r" at /\S+:\d+\.?$", "", text) or type(exc).__name__


def checked_config(opts: BusOptions, prog: str):  # type: ignore[no-untyped-def]
    """:func:`zenoh_config`, or one line on stderr and ``SystemExit(2)`` when the
    configuration file is missing or invalid (or an endpoint is)."""
    import zenoh

    try:
        return zenoh_config(opts)
    except (zenoh.ZError, OSError, ValueError) as exc:
        what = f"--zenoh-config {opts.config_file}" if opts.config_file else "zenoh options"
        print(f"{prog}: error: {what}: {one_line(exc)}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE) from None


@contextlib.contextmanager
def open_session(opts: BusOptions, prog: str, refused_fast: bool = False,
                 stop: threading.Event | None = None) -> Iterator[Any]:
    """A zenoh session as a context manager.

    A bad configuration is one line and exit code 2 (:func:`checked_config`); a client
    with ``connect`` endpoints tries for ``opts.connect_timeout`` seconds in attempts of
    at most :data:`ATTEMPT_S`, with a line on stderr every :data:`PROGRESS_S`; joining
    fails with one clear line and exit code 3. With ``refused_fast`` (a tool, which
    joins a router that is already up) a failed attempt while an endpoint accepts TCP
    connections ends the wait at once: a router is there and did not admit this
    session, which waiting does not change. Ctrl-C or ``stop`` (a role's stop event)
    while joining ends the process with exit code 130 (:func:`join`). Closing goes
    through :func:`close_session`, so a finished run never ends in a traceback.
    """
    session = join(opts, prog, refused_fast, stop)
    try:
        yield session
    finally:
        close_session(session, prog)


def join(opts: BusOptions, prog: str, refused_fast: bool = False,
         stop: threading.Event | None = None) -> Any:
    """Open a zenoh session as :func:`open_session` does (the caller closes it).

    Each attempt runs in a thread of its own (:func:`_attempt`), so that the process
    stays interruptible while Zenoh handshakes: Ctrl-C, or ``stop`` being set (a role's
    :func:`~driftswarm.runtime.proc.stop_on_signals`), ends the process at once with exit
    code 130, through ``os._exit``, since a thread still inside ``zenoh.open`` would abort
    the interpreter's normal exit."""
    import time

    import zenoh

    conf = checked_config(opts, prog)
    connects = opts.connect or file_endpoints(conf, "connect")
    where = ", ".join(connects or opts.listen or file_endpoints(conf, "listen")) or "(config file)"
    sliced = opts.mode == "client" and bool(connects)
    hint = ""
    if sliced and opts.config_file and _json(conf, "transport/auth/usrpwd/user"):
        hint = (f" (if it is up, its router refused the credentials in {opts.config_file}: "
                "they belong to one run only)")
    t0 = time.monotonic()
    deadline = t0 + opts.connect_timeout
    with _saying_while_waiting(f"{prog}: waiting for the zenoh network at {where}",
                               opts.connect_timeout, t0, sliced):
        while True:
            left = deadline - time.monotonic()
            try:
                return _attempt(zenoh_config(opts, min(left, ATTEMPT_S) if sliced else None),
                                stop)
            except zenoh.ZError as exc:
                waited = time.monotonic() - t0
                up = listening(connects) if sliced and refused_fast else None
                if up is not None:
                    whose = f"the credentials in {opts.config_file}" if opts.config_file \
                        else "a session without credentials"
                    error = (f"the router at {up} is up but did not admit this session "
                             f"within {waited:.0f} s: it refused {whose} (a run's credentials "
                             "belong to that run only), or its TLS settings differ")
                    break
                if not sliced or deadline - time.monotonic() < 0.05:
                    within = f" within {opts.connect_timeout:g} s" if sliced else ""
                    error = (f"cannot join the zenoh network at {where} as {opts.mode}"
                             f"{within}{hint}: {one_line(exc)}")
                    break
    print(f"{prog}: error: {error}", file=sys.stderr)
    raise SystemExit(EXIT_UNREACHABLE)


STOP_POLL_S = 0.1
"""While an attempt to join runs, a role's stop event is looked at this often (s)."""


def _attempt(conf: Any, stop: threading.Event | None) -> Any:
    """``zenoh.open(conf)`` in a thread while this one waits, interruptibly (:func:`join`);
    its session, or its exception raised here. Interrupted (Ctrl-C, ``stop``) while the
    attempt runs, the process ends at once; any other exception while waiting (a test's
    timeout) leaves the attempt to close the session it may still open."""
    import zenoh

    box: dict[str, Any] = {}
    lock = threading.Lock()
    done = threading.Event()

    def attempt() -> None:
        try:
            session = zenoh.open(conf)
        except BaseException as exc:  # handed to the waiting thread as it is
            box["error"] = exc
        else:
            with lock:
                if box.get("abandoned"):
                    session.close()
                else:
                    box["session"] = session
        finally:
            done.set()

    threading.Thread(target=attempt, name="join", daemon=True).start()
    try:
        while not done.wait(None if stop is None else STOP_POLL_S):
            if stop is not None and stop.is_set():
                _exit_interrupted()
    except BaseException as exc:
        with lock:
            box["abandoned"] = True
            session = box.pop("session", None)
        if session is not None:  # it opened just now: close it, then go on with exc
            session.close()
        elif isinstance(exc, KeyboardInterrupt):
            _exit_interrupted()  # a thread inside zenoh.open would abort a normal exit
        raise
    if "error" in box:
        raise box["error"]
    return box["session"]


def _exit_interrupted() -> None:
    """End the process now with exit code 130 (stdio flushed)."""
    from driftswarm.runtime.proc import EXIT_INTERRUPTED, exit_now

    exit_now(EXIT_INTERRUPTED)


@contextlib.contextmanager
def _saying_while_waiting(line: str, total_s: float, t0: float, enabled: bool
                          ) -> Iterator[None]:
    """While the body runs, print ``line (N s of total_s s)`` on stderr every
    :data:`PROGRESS_S` seconds after ``t0`` (monotonic s) before ``total_s``, from a
    thread of its own (an attempt to join blocks for up to :data:`ATTEMPT_S`)."""
    import time

    if not enabled:
        yield
        return
    done = threading.Event()

    def say() -> None:
        k = 1
        while k * PROGRESS_S < total_s and not done.wait(
                max(0.0, t0 + k * PROGRESS_S - time.monotonic())):
            print(f"{line} ({k * PROGRESS_S:.0f} s of {total_s:g} s)", file=sys.stderr,
                  flush=True)
            k += 1

    thread = threading.Thread(target=say, name="join-progress", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


def listening(endpoints: tuple[str, ...], timeout: float = 1.0) -> str | None:
    """The first of the zenoh ``endpoints`` (``tcp/HOST:PORT``, ``tls/HOST:PORT``) that
    accepts a TCP connection now, or None."""
    import socket

    for ep in endpoints:
        proto, _, addr = ep.partition("/")
        host, _, port = addr.split("#")[0].rpartition(":")
        if proto not in ("tcp", "tls") or not port.isdigit():
            continue
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout):
                return ep
        except OSError:
            continue
    return None


CLOSE_RETRY_S = 0.05
"""Back-off (s) between two attempts of :func:`close_session`."""


def close_session(session: Any, prog: str | None, attempts: int = 20) -> bool:
    """Close a zenoh session, retrying while a late callback still holds it.

    zenoh-python raises ``RuntimeError: Already borrowed`` from ``close()`` while one of
    the session's callbacks is still running; each such failure is followed by a
    back-off of :data:`CLOSE_RETRY_S` seconds and another attempt.

    Parameters
    ----------
    session : zenoh.Session
        The session to close.
    prog : str or None
        For the warning printed to stderr when every attempt failed
        (``<prog>: warning: the zenoh session stayed busy at close``); None: no warning.
    attempts : int, optional
        How many times ``close()`` is tried (default 20, about 1 s in all).

    Returns
    -------
    bool
        True if the session closed, False if it stayed busy through every attempt.
    """
    import time

    for attempt in range(attempts):
        try:
            session.close()
            return True
        except RuntimeError:
            if attempt == attempts - 1 and prog is not None:
                print(f"{prog}: warning: the zenoh session stayed busy at close",
                      file=sys.stderr)
            time.sleep(CLOSE_RETRY_S)
    return False


def _json(conf: Any, key: str) -> Any:
    """The value at ``key`` of a ``zenoh.Config``, as Python (None when absent)."""
    try:
        return json.loads(conf.get_json(key))
    except Exception:  # an unknown key: zenoh raises its own error type
        return None


def file_endpoints(conf: Any, which: str) -> tuple[str, ...]:
    """The ``listen`` or ``connect`` endpoints a ``zenoh.Config`` lists (a plain list;
    the per-mode form ``{router: [...], ...}`` counts as none)."""
    eps = _json(conf, f"{which}/endpoints")
    return tuple(str(e) for e in eps) if isinstance(eps, list) else ()


def endpoints_of(opts: BusOptions) -> tuple[str, ...]:
    """The endpoints a session with these options listens on and connects to: the
    options' own, else those its configuration file lists (none if it does not load;
    joining reports that)."""
    if opts.listen or opts.connect or not opts.config_file:
        return opts.listen + opts.connect
    import zenoh

    try:
        conf = zenoh.Config.from_file(str(Path(opts.config_file)))
    except (zenoh.ZError, OSError, ValueError):
        return ()
    return file_endpoints(conf, "listen") + file_endpoints(conf, "connect")


ACCEPT_TIMEOUT_MS = 10_000
"""A router drops a connection that has not completed its handshake within this many ms
(zenoh's default). The handshake is two round trips: a link with 2.5 s of latency each way,
or a machine so loaded that its processes wait seconds for a core, still joins. A shorter
timeout locks such sessions out: none ever completes, each attempt is dropped midway
(and, timed out after its last reply, leaves a session the router no longer serves)."""
ACCEPT_PENDING = 4096
"""Connections a router holds while they authenticate (zenoh's default is 100): what keeps
idle unauthenticated sockets from locking new sessions out (100 did at the default), well
above what a run opens at once (one session per process)."""
ATTEMPT_S = ACCEPT_TIMEOUT_MS / 1000
"""A client's attempt to join lasts up to this long (s), as long as a router waits for a
handshake: a slow handshake that the router would still complete is not cut short."""
MAX_SESSIONS = 16384
"""Sessions a router admits (zenoh's default is 1000)."""
ROUTER_REACHABLE = {"accept_timeout": ACCEPT_TIMEOUT_MS, "accept_pending": ACCEPT_PENDING,
                    "max_sessions": MAX_SESSIONS}
"""``transport/unicast`` settings of every router of a run (the world's own, ``driftswarm
router``, every deployment's): a router stays reachable under idle connections."""
TLS_HANDSHAKE_TIMEOUT_MS = 60_000
"""A router's TLS listener drops a connection whose TLS handshake has not completed within
this many ms (zenoh's default is 10 s). Longer, not shorter, than zenoh's: the listener
sleeps 100 ms after every failed handshake (a timed-out one included) before it accepts
anything else, so idle connections that time out at 10 or more per second keep every new
link out: n idle connections, each reopened as it is dropped, time out at n / (this
timeout) per second, and a longer timeout takes proportionally more connections to do
that (the measurements: the security page of the docs)."""


def reachable_listen(endpoints: Iterable[str]) -> list[str]:
    """Listen ``endpoints`` with :data:`TLS_HANDSHAKE_TIMEOUT_MS` on every ``tls/`` one that
    has no endpoint configuration (``#...``) of its own; the others unchanged."""
    return [f"{e}#tls_handshake_timeout_ms={TLS_HANDSHAKE_TIMEOUT_MS}"
            if e.startswith("tls/") and "#" not in e else e for e in endpoints]


def anonymous(opts: BusOptions) -> bool:
    """Whether a session with these options joins without credentials: no ``usrpwd``
    user (a client) or dictionary (a router), and no TLS certificate of its own. A
    network such a session joins admits anyone. False when the configuration does not
    load (joining says why, in one line)."""
    import zenoh

    try:
        conf = zenoh_config(opts)
    except (zenoh.ZError, OSError, ValueError):
        return False
    return not any(_json(conf, key) for key in (
        "transport/auth/usrpwd/user", "transport/auth/usrpwd/dictionary_file",
        "transport/link/tls/connect_certificate", "transport/link/tls/listen_certificate"))


def open_parts(opts: BusOptions) -> list[str]:
    """What a router with these options lacks of a closed one: ``users`` (a ``usrpwd``
    dictionary) and ``ACL`` (an enabled ``access_control`` section); empty when it has
    both (or its configuration does not load: opening it says why)."""
    import zenoh

    try:
        conf = zenoh_config(opts)
    except (zenoh.ZError, OSError, ValueError):
        return []
    missing = []
    if not _json(conf, "transport/auth/usrpwd/dictionary_file"):
        missing.append("users")
    if _json(conf, "access_control/enabled") is not True:
        missing.append("ACL")
    return missing


def zenoh_config(opts: BusOptions, attempt_s: float | None = None):  # type: ignore[no-untyped-def]
    """A ``zenoh.Config`` for these options (a router's with :data:`ROUTER_REACHABLE`).

    A client with ``connect`` endpoints (given, or listed in the configuration file)
    gives up joining after ``attempt_s`` seconds
    (default ``opts.connect_timeout``).

    ``Config.insert_json5`` takes every value as JSON5 text, so strings and lists are
    written with ``json.dumps`` (``"false"`` is the boolean, ``'"client"'`` the string).
    """
    import zenoh

    if opts.config_file:
        conf = zenoh.Config.from_file(str(Path(opts.config_file)))
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("mode", json.dumps(opts.mode))
    if opts.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(opts.listen)))
    if opts.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(opts.connect)))
    if opts.connect or file_endpoints(conf, "connect"):
        if opts.mode == "client":
            # the world's router may still be starting: keep trying, often
            # (a hundred agents start at once; the default back-off would cost seconds)
            wait = opts.connect_timeout if attempt_s is None else attempt_s
            conf.insert_json5("connect/timeout_ms", str(max(1, round(wait * 1000))))
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 1.5}))
    if opts.mode == "router":
        for name, limit in ROUTER_REACHABLE.items():
            conf.insert_json5(f"transport/unicast/{name}", str(limit))
        listen = file_endpoints(conf, "listen")
        if any(e.startswith("tls/") for e in listen):
            conf.insert_json5("listen/endpoints", json.dumps(reachable_listen(listen)))
    for key, value in opts.extra:
        conf.insert_json5(key, value)
    return conf
