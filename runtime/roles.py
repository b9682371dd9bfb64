"""What every role's entry point shares: common options, the run id, and one
:func:`role_main` that stops on signals and runs the role on a session.

A role's entry point (``driftswarm world``, ``agent``, ``viz``) parses its arguments,
builds its config and calls ``role_main(prog, args, run)``; ``run(session, stop)`` is
the role's own ``run(config, session, stop)`` with the config bound.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
from collections.abc import Callable
from typing import Any

from driftswarm.runtime.bus import (
    DEFAULT_ENDPOINT,
    BusOptions,
    add_bus_args,
    bus_options,
    open_session,
)
from driftswarm.runtime.proc import stop_on_signals
from driftswarm.schema.keys import check_run_id, run_id_from_name
from driftswarm.schema.scenario import Scenario

EXIT_USAGE = 2


def add_role_args(ap: argparse.ArgumentParser, *, timing: bool = True) -> None:
    """``--scenario``, ``--run-id`` and (with ``timing``) ``--mode``/``--speed``, and the
    bus options."""
    ap.add_argument("--scenario", required=True, help="scenario TOML file")
    ap.add_argument("--run-id", help="run namespace (default: the scenario name)")
    if timing:
        ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: the world waits for every agent's command each tick; "
                             "realtime: it steps on the wall clock (every process of a run "
                             "must be told the same)")
        ap.add_argument("--speed", type=float, default=1.0,
                        help="realtime: sim seconds per wall s")
    add_bus_args(ap)


def run_id_of(args: argparse.Namespace, scen: Scenario) -> str:
    """``--run-id``, or one made from the scenario's name; validated."""
    return check_run_id(args.run_id or run_id_from_name(scen.name))


def check_speed(prog: str, speed: float) -> float:
    """``--speed`` must be finite and > 0: one line and exit 2 otherwise."""
    if not (math.isfinite(speed) and speed > 0):
        print(f"{prog}: error: --speed must be > 0", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)
    return speed


def role_bus(args: argparse.Namespace, *, listen: bool = False) -> BusOptions:
    """How a role joins the bus, from the options of :func:`add_role_args`.

    ``listen``: the role is the run's router (the world), listening on the default
    endpoint in ``router`` mode unless told otherwise; the others connect to it as
    clients.
    """
    if listen:
        return bus_options(args, default_listen=(DEFAULT_ENDPOINT,), default_mode="router")
    return bus_options(args, default_connect=(DEFAULT_ENDPOINT,))


def role_main(prog: str, bus: BusOptions, run: Callable[[Any, threading.Event], int],
              **signals: Any) -> int:
    """Stop on SIGINT/SIGTERM, join the bus, run the role, close the session.

    Parameters
    ----------
    prog : str
        For messages (``driftswarm world``).
    bus : BusOptions
        From :func:`role_bus`.
    run : callable
        ``run(session, stop) -> exit code``.
    **signals
        Passed to :func:`~driftswarm.runtime.proc.stop_on_signals` (a viewer's hard exit).
    """
    stop = stop_on_signals(**signals)
    with open_session(bus, prog, stop=stop) as session:
        return run(session, stop)
