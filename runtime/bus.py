"""Zenoh session configuration shared by every process.

Default: a private network on loopback with explicit endpoints and scouting off
(nothing to install, nothing to start first). The world's session runs in ``router``
mode and listens; agents, the viewer and tools connect to it as ``client``s, so every
message passes through one place that can route (and, later, enforce access control).
A Python router is a real Zenoh router (routing, ACL, TLS), without zenohd's plugins.
Peers would need gossip and a listener each to reach one another; clients do not.
``--connect`` (repeatable) and ``--zenoh-config FILE`` join an existing router or
network instead, so agents can live on other machines.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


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
    """

    mode: str = "client"
    listen: tuple[str, ...] = field(default_factory=tuple)
    connect: tuple[str, ...] = field(default_factory=tuple)
    config_file: str | None = None

    def argv(self) -> list[str]:
        """The command-line form of these options (for the launcher)."""
        out = ["--zenoh-mode", self.mode]
        for e in self.listen:
            out += ["--listen", e]
        for e in self.connect:
            out += ["--connect", e]
        if self.config_file:
            out += ["--zenoh-config", self.config_file]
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


def bus_options(args: argparse.Namespace, *, default_listen: tuple[str, ...] = (),
                default_connect: tuple[str, ...] = (), default_mode: str = "client"
                ) -> BusOptions:
    """Build :class:`BusOptions`; the defaults apply only when no endpoint and no file is given."""
    listen, connect = tuple(args.listen), tuple(args.connect)
    if not listen and not connect and not args.zenoh_config:
        listen, connect = default_listen, default_connect
    return BusOptions(args.zenoh_mode or default_mode, listen, connect, args.zenoh_config)


@contextlib.contextmanager
def open_session(opts: BusOptions, prog: str) -> Iterator[Any]:
    """A zenoh session as a context manager.

    Joining fails with one clear line and exit code 3. Closing goes through
    :func:`close_session`, so a finished run never ends in a traceback.
    """
    import sys

    import zenoh

    try:
        session = zenoh.open(zenoh_config(opts))
    except zenoh.ZError as exc:
        where = ", ".join(opts.connect or opts.listen) or "(config file)"
        print(f"{prog}: error: cannot join the zenoh network at {where} as {opts.mode}: {exc}",
              file=sys.stderr)
        raise SystemExit(3) from None
    try:
        yield session
    finally:
        close_session(session, prog)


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
    import sys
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


def zenoh_config(opts: BusOptions):  # type: ignore[no-untyped-def]
    """A ``zenoh.Config`` for these options.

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
        if opts.mode == "client":
            # the world's router may still be starting: keep trying for a minute, often
            # (a hundred agents start at once; the default back-off would cost seconds)
            conf.insert_json5("connect/timeout_ms", "60000")
            conf.insert_json5("connect/retry", json.dumps(
                {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 1.5}))
    return conf
