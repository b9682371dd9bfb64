"""``driftswarm restarter``: restarts one host's crashed agents in a deployed run.

A crash fault with ``restart_after`` SIGKILLs the agent (a hosted agent leaves its
process); the world announces a ``restart`` event for it at ``at + restart_after``
simulation seconds once it has seen the agent go down (:mod:`driftswarm.world.crashes`).
:class:`Restarter` is the one restarter that obeys such events, once per crash: the
launcher's (in a single-host run, on the launcher's own session) and, in a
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
from driftswarm.schema.codec import decode
from driftswarm.schema.keys import Keys, check_run_id
from driftswarm.schema.messages import Event, WireError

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


class Restarter:
    """The one restarter, of the launcher and of every deployed host: it obeys the
    world's ``restart`` events, and only as facts allow.

    The world announces a restart only for an agent it has seen go down after a crash
    that was scheduled (:mod:`driftswarm.world.crashes`), with ``crash``, the number of
    times it has seen that agent go down. This starts the agent (``spawn(agent)``) at
    most once per crash number (a repeated or replayed event does nothing), only for
    the agents it serves, only from an event whose source is the world, and never while
    a process it started for that agent still runs.

    Parameters
    ----------
    run_id : str
    agents : iterable of int
        The agents this restarter may start.
    spawn : callable
        ``spawn(agent)`` starts the agent alone and returns its process.
    say : callable, optional
        One line of news (default: stderr).
    """

    def __init__(self, run_id: str, agents: Any, spawn: Any, say: Any = None) -> None:
        self.keys = Keys(run_id)
        self.agents = frozenset(int(a) for a in agents)
        self.spawn = spawn
        self.say = say or (lambda text: print(text, file=sys.stderr, flush=True))
        self.procs: dict[int, list[subprocess.Popen[bytes]]] = {}
        self.restarted: list[int] = []
        self.crash_seen: dict[int, int] = {}
        """Agent → the newest crash number acted on."""
        self.ignored: dict[str, int] = {}
        """Events not acted on, by reason."""
        self._lock = threading.Lock()
        self._closed = False
        self._sub: Any = None

    def attach(self, session: Any) -> None:
        """Listen to the world's events on ``session``."""
        with self._lock:
            if not self._closed:
                self._sub = session.declare_subscriber(self.keys.world_events, self.on_sample)

    def on_sample(self, sample: Any) -> None:
        """One sample of the world's events (malformed ones are counted)."""
        try:
            ev = decode(sample.payload.to_bytes(), self.keys.run, Event)
        except WireError as exc:
            self._ignore(exc.reason)
            return
        except Exception:  # never out of a callback
            self._ignore("internal")
            return
        self.on_event(ev)

    def _ignore(self, reason: str) -> None:
        with self._lock:
            self.ignored[reason] = self.ignored.get(reason, 0) + 1

    def on_event(self, ev: Event) -> bool:
        """A world event: True if it started an agent."""
        if ev.kind != "restart":
            return False
        agent, crash = ev.data.get("agent"), ev.data.get("crash")
        if ev.source != "world":
            self._ignore("source")
            return False
        if type(agent) is not int or type(crash) is not int or crash < 1:
            self._ignore("schema")
            return False
        if agent not in self.agents:
            return False  # another host's business
        with self._lock:
            if self._closed:
                return False
            if crash <= self.crash_seen.get(agent, 0):
                self.ignored["replay"] = self.ignored.get("replay", 0) + 1
                return False
            if any(p.poll() is None for p in self.procs.get(agent, [])):
                self.ignored["running"] = self.ignored.get("running", 0) + 1
                return False
            self.crash_seen[agent] = crash
            self.say(f"driftswarm: restarting agent {agent} (crash {crash}, "
                     f"t = {ev.t:g} s)")
            self.restarted.append(agent)
            proc = self.spawn(agent)
            if proc is not None:
                self.procs.setdefault(agent, []).append(proc)
        return True

    def close(self, stop_children: bool = True) -> None:
        """No more restarts; with ``stop_children`` the restarted agents end
        (:data:`GRACE_S`, then signals)."""
        with self._lock:
            self._closed = True
            sub, self._sub = self._sub, None
            procs = [p for ps in self.procs.values() for p in ps]
        if sub is not None:
            sub.undeclare()
        if not stop_children or wait_all(procs, GRACE_S):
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
    def spawn(agent: int) -> subprocess.Popen[bytes]:
        return subprocess.Popen([*cfg.cli, *cfg.commands[agent]], cwd=cfg.cwd,
                                stdin=subprocess.DEVNULL)

    restarter = Restarter(cfg.run_id, cfg.commands, spawn,
                          say=lambda text: print(text.replace("driftswarm:",
                                                              "driftswarm restarter:"),
                                                 file=sys.stderr, flush=True))
    restarter.attach(session)
    print(f"driftswarm restarter: run {cfg.run_id}: restarts agents "
          f"{sorted(cfg.commands)} of this host when the world says so", file=sys.stderr,
          flush=True)
    try:
        stop.wait()
    finally:
        restarter.close()
    if restarter.ignored:
        print(f"driftswarm restarter: ignored events: {restarter.ignored}", file=sys.stderr)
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
