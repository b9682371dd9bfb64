"""``driftswarm restarter``: restarts one host's crashed agents in a deployed run.

A crash fault with ``restart_after`` SIGKILLs the agent (a hosted agent leaves its
process); the world announces a ``restart`` event for it at ``at + restart_after``
simulation seconds. In a single-host run the launcher restarts the agent. In a
deployment (``driftswarm deploy``) every host with agents runs one restarter from its
``start.sh``::

    driftswarm restarter --bundle bundle.json --run-id RUN \\
        --connect tcp/127.0.0.1:7448 --zenoh-config secrets/restarter-b.json5

It joins its host's router as the host's ``restarter-<host>`` identity, which may read
the world's events and nothing else, and starts an agent of *this* host, hosted alone,
exactly as ``start.sh`` started the process that hosted it (the same command with that
agent's ``--id`` only, and that process's credentials), the way the launcher restarts
one. Events about other hosts' agents are not its business. It stops on SIGINT/SIGTERM:
its restarted agents get :data:`GRACE_S` to end by themselves (they end with the world's
stop), then SIGTERM, then SIGKILL.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from driftswarm.runtime.bus import add_bus_args, bus_options
from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.runtime.proc import wait_all
from driftswarm.runtime.roles import role_main
from driftswarm.schema.keys import check_run_id

GRACE_S = 2.0
"""Seconds restarted agents get to end on their own once the restarter is stopped."""
KILL_S = 5.0
"""Seconds between SIGTERM and SIGKILL of a restarted agent that does not end."""


def restart_commands(commands: dict[str, list[str]]) -> dict[int, list[str]]:
    """Agent id → the command that starts it alone, from a bundle's ``commands``.

    Every ``agent-*`` command hosts the agents of its ``--id`` options; an agent's
    restart is that command with its own ``--id`` only (same options, same credentials).

    Parameters
    ----------
    commands : dict of str to list of str
        ``bundle.json``'s ``commands`` (name → argv, ``driftswarm`` first).

    Returns
    -------
    dict of int to list of str
        The argv without the leading ``driftswarm``.
    """
    out: dict[int, list[str]] = {}
    for name, argv in commands.items():
        if not name.startswith("agent-"):
            continue
        rest = argv[1:]
        ids = [int(rest[i + 1]) for i, a in enumerate(rest) if a == "--id"]
        at = rest.index("--id")
        keep = [a for i, a in enumerate(rest)
                if a != "--id" and (i == 0 or rest[i - 1] != "--id")]
        for aid in ids:
            out[aid] = [*keep[:at], "--id", str(aid), *keep[at:]]
    return out


@dataclass
class RestarterConfig:
    """What one host's restarter needs.

    Attributes
    ----------
    run_id : str
    commands : dict of int to list of str
        This host's agents → the argv (after ``driftswarm``) that starts each alone.
    cwd : Path
        Where those commands run (the bundle directory: their paths are relative).
    cli : list of str
        How to call driftswarm (default: this interpreter, ``-m driftswarm``).
    """

    run_id: str
    commands: dict[int, list[str]]
    cwd: Path
    cli: list[str] = field(default_factory=lambda: [sys.executable, "-m", "driftswarm"])


class Restarts:
    """The agents restarted so far and their processes (the restarter's state)."""

    def __init__(self, cfg: RestarterConfig) -> None:
        self.cfg = cfg
        self.procs: list[subprocess.Popen[bytes]] = []
        self.restarted: list[int] = []
        self._lock = threading.Lock()
        self._closed = False

    def on_event(self, kind: str, agent: Any, t: float) -> None:
        """A world event: start the agent if it is a restart of one of this host's."""
        if kind != "restart" or not isinstance(agent, int) or agent not in self.cfg.commands:
            return
        with self._lock:
            if self._closed:
                return
            print(f"driftswarm restarter: restarting agent {agent} (t = {t:g} s)",
                  file=sys.stderr, flush=True)
            self.restarted.append(agent)
            self.procs.append(subprocess.Popen([*self.cfg.cli, *self.cfg.commands[agent]],
                                               cwd=self.cfg.cwd, stdin=subprocess.DEVNULL))

    def close(self) -> None:
        """No more restarts; the restarted agents end (:data:`GRACE_S`, then signals)."""
        with self._lock:
            self._closed = True
            procs = list(self.procs)
        if wait_all(procs, GRACE_S):
            return
        for p in procs:
            if p.poll() is None:
                p.terminate()
        if wait_all(procs, KILL_S):
            return
        for p in procs:
            if p.poll() is None:
                p.kill()
        wait_all(procs, KILL_S)


def run(cfg: RestarterConfig, session: Any, stop: threading.Event) -> int:
    """Restart this host's agents when the world says so, until ``stop``; exit code 0."""
    from driftswarm.schema.codec import decode
    from driftswarm.schema.keys import Keys
    from driftswarm.schema.messages import Event, WireError

    keys = Keys(cfg.run_id)
    restarts = Restarts(cfg)
    dropped = 0

    def on_sample(sample: Any) -> None:
        nonlocal dropped
        try:
            ev = decode(sample.payload.to_bytes(), keys.run, Event)
        except WireError:
            dropped += 1  # the world's router admits only the world here; counted anyway
            return
        restarts.on_event(ev.kind, ev.data.get("agent"), ev.t)

    sub = session.declare_subscriber(keys.world_events, on_sample)
    print(f"driftswarm restarter: run {cfg.run_id}: restarts agents "
          f"{sorted(cfg.commands)} of this host when the world says so", file=sys.stderr,
          flush=True)
    try:
        stop.wait()
    finally:
        sub.undeclare()
        restarts.close()
    if dropped:
        print(f"driftswarm restarter: dropped {dropped} malformed event(s)", file=sys.stderr)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``driftswarm restarter --bundle bundle.json [--run-id R] [bus options]``."""
    prog = "driftswarm restarter"
    ap = argparse.ArgumentParser(prog=prog, formatter_class=HelpFormatter,
                                 description="restart this host's crashed agents "
                                             "in a deployed run")
    ap.add_argument("--bundle", required=True, metavar="bundle.json",
                    help="this host's bundle.json (its agents' commands)")
    ap.add_argument("--run-id", help="run id (default: the bundle's)")
    add_bus_args(ap)
    args = ap.parse_args(argv)
    path = Path(args.bundle)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        commands = restart_commands(doc["commands"])
        run_id = check_run_id(args.run_id or doc["run_id"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        print(f"{prog}: error: --bundle {path}: {exc}: give the bundle.json that "
              "driftswarm deploy wrote", file=sys.stderr)
        return 2
    cfg = RestarterConfig(run_id, commands, path.resolve().parent)
    return role_main(prog, bus_options(args), lambda session, stop: run(cfg, session, stop))
