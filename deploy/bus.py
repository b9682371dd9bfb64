"""Zenoh session configuration shared by every process.

Default: peer mode on loopback with explicit endpoints and multicast scouting off
(nothing to install, nothing to start first). The world listens, agents connect.
``--connect`` (repeatable) and ``--zenoh-config FILE`` join an existing router or
network instead, so agents can live on other machines.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class BusOptions:
    """How a process joins the bus.

    Attributes
    ----------
    mode : str
        ``peer`` or ``client``.
    listen, connect : tuple of str
        Zenoh endpoints.
    config_file : str or None
        A JSON5 zenoh config; listed endpoints and mode still apply on top of it.
    """

    mode: str = "peer"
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
    g.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer")


def bus_options(args: argparse.Namespace, *, default_listen: tuple[str, ...] = (),
                default_connect: tuple[str, ...] = ()) -> BusOptions:
    """Build :class:`BusOptions`; the defaults apply only when no endpoint and no file is given."""
    listen, connect = tuple(args.listen), tuple(args.connect)
    if not listen and not connect and not args.zenoh_config:
        listen, connect = default_listen, default_connect
    return BusOptions(args.zenoh_mode, listen, connect, args.zenoh_config)


def zenoh_config(opts: BusOptions):  # type: ignore[no-untyped-def]
    """A ``zenoh.Config`` for these options (values are JSON5 strings, see ECOSYSTEM.md)."""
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
            conf.insert_json5("connect/timeout_ms", "10000")
    return conf
