"""``driftswarm run``: launch and supervise a world and one OS process per agent.

Every child is started exactly as a user would start it by hand (``driftswarm world``,
``driftswarm agent``) in ONE new process group, so stopping the run is one signal to one
group. The world decides when the run ends; the launcher waits for it, then gives the
agents 2 s to leave before it signals the group. Ctrl-C or SIGTERM stops everything
within 2 s: SIGTERM to the group, SIGKILL to whatever is left after 1.5 s.

Secure by default: on its private network the launcher gives every process its own
identity and the world's router a default-deny access-control policy
(:mod:`driftswarm.deploy.access`), written to ``<run>/secrets/`` (mode 0700, files
0600) before any child starts; each child gets its own file with ``--zenoh-config``
(endpoints stay on argv, credentials never do). ``--insecure`` skips this (no
credentials, no ACL) and says so. ``--connect``/``--zenoh-config`` join your network
with your configuration instead, for every process alike; without credentials in it
(a network that admits anyone) only with ``--insecure``.

Before any process starts, the launcher refuses (one line, exit 2) a run directory
that a running world or another launcher holds locked, and a missing or invalid
``--zenoh-config``; with
``--connect`` it first joins the network itself (waiting at most ``--connect-timeout``
seconds, saying so while it waits; exit 3 when nothing answers). It suggests analysing
the run only when something was recorded.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import random
import secrets
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from driftswarm.deploy.access import (
    RunAccess,
    agent_identity_name,
    config_path,
    plan_access,
    write_run_secrets,
)
from driftswarm.deploy.restarter import Restarter
from driftswarm.runtime.bus import (
    BusOptions,
    add_connect_timeout_arg,
    anonymous,
    checked_config,
    close_session,
    join,
)
from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.runtime.proc import wait_all
from driftswarm.runtime.run_dir import run_dir_locked
from driftswarm.schema.keys import host_blocks
from driftswarm.schema.scenario import Scenario
from driftswarm.viz.display import NO_DISPLAY, has_display

GRACE_S = 1.5
RESTARTER_ATTEMPT_MS = 300
"""How long one attempt of the launcher's own session to join the run's bus may take."""
RESTARTER_QUIET_S = 10.0
"""The launcher says restarts are unavailable once joining has failed this long."""


@dataclass(frozen=True)
class LaunchConfig:
    """What ``driftswarm run`` needs.

    Attributes
    ----------
    scenario : Scenario
    mode : str
    speed : float
    out_root : Path
        Run directories go under it, one per run id.
    run_id : str
    bus : BusOptions or None
        None: private peer network on a free loopback port.
    duration : float or None
    viz : str or None
        ``native`` or ``web``: start a live viewer process. A web viewer keeps serving
        after the run until Ctrl-C (or SIGTERM).
    bind : str
        IP address a web viewer listens on.
    rrd : str or None
        Save the live view to this .rrd file (no viewer).
    agents_per_process : int or None
        Host this many agents in each agent process (1: one OS process per agent); None:
        :func:`default_agents_per_process`. A ``crash`` fault stops its own agent (its
        liveliness token and its commands); with one agent per process it kills the
        process.
    agent_views : bool
        Agents also log what their own sensors measured, into the same recording: beside
        the .rrd as ``<stem>.agent-<id>.rrd``, or to the live viewer.
    insecure : bool
        On the private network: no credentials and no access control.
    print_commands : bool
        Plan the run and write its credentials, print every process's command line (one
        per line, shell-quoted: the world first) and start nothing: to start the run by
        hand, on this host, exactly as the launcher would.
    strict : bool
        Exit 1 when the end-of-run summary lists a warning (a realtime speed missed,
        missing commands, ...) and the run itself ended well.
    """

    scenario: Scenario
    mode: str = "lockstep"
    speed: float = 1.0
    out_root: Path = Path("runs")
    run_id: str = ""
    bus: BusOptions | None = None
    duration: float | None = None
    progress: bool | None = None
    viz: str | None = None
    bind: str = "127.0.0.1"
    rrd: str | None = None
    agent_views: bool = False
    agents_per_process: int | None = 1
    insecure: bool = False
    print_commands: bool = False
    strict: bool = False


MANY_AGENTS = 200
"""Above this many agents, ``driftswarm run`` hosts several agents per process by default."""


def default_agents_per_process(n: int, cores: int | None = None) -> int:
    """Agents per process when ``--agents-per-process`` is not given: 1 (one process per
    agent) up to :data:`MANY_AGENTS` agents, else enough for about two processes per core
    (``ceil(n / (2 * cores))``)."""
    if n <= MANY_AGENTS:
        return 1
    c = cores or os.cpu_count() or 1
    return -(-n // (2 * c))


def fresh_run_id(name: str) -> str:
    """``<name>-<UTC time>-<random>``: unique across concurrent runs."""
    from driftswarm.schema.keys import run_id_from_name

    return f"{run_id_from_name(name)[:24]}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}-" \
           f"{secrets.token_hex(3)}"


PORT_RANGE = (20000, 32767)
"""Listening ports are drawn below Linux's ephemeral range (32768-60999), so an outgoing
connection can never take the port between this check and the world's bind."""


def free_port() -> int:
    """A random TCP port on 127.0.0.1, below the ephemeral range, free a moment ago."""
    rng = random.SystemRandom()
    for _ in range(200):
        port = rng.randint(*PORT_RANGE)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    raise RuntimeError("no free port found in the listening range")


def _cli() -> list[str]:
    return [sys.executable, "-m", "driftswarm"]


class Supervisor:
    """Starts the children in one process group and stops them all."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []
        self.pgid: int | None = None
        self._lock = threading.Lock()

    def spawn(self, argv: list[str]) -> subprocess.Popen[bytes]:
        """Start a child; the first one founds the group (may run on the restarter thread)."""
        with self._lock:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL,
                                    process_group=0 if self.pgid is None else self.pgid)
            if self.pgid is None:
                self.pgid = proc.pid
            self.procs.append(proc)
            return proc

    def alive(self) -> list[subprocess.Popen[bytes]]:
        with self._lock:
            return [p for p in self.procs if p.poll() is None]

    def signal_group(self, sig: int) -> None:
        if self.pgid is None:
            return
        try:
            os.killpg(self.pgid, sig)
        except ProcessLookupError:
            pass

    def wait_all(self, timeout: float) -> bool:
        with self._lock:
            procs = list(self.procs)
        return wait_all(procs, timeout)

    def stop(self) -> None:
        """SIGTERM the group, then SIGKILL after the grace period; reap everything."""
        if self.alive():
            self.signal_group(signal.SIGTERM)
            if not self.wait_all(GRACE_S):
                self.signal_group(signal.SIGKILL)
                self.wait_all(5.0)
        # the group may hold processes we did not reap directly (none expected)
        self.signal_group(signal.SIGKILL)


class RestarterSession:
    """The launcher's only Zenoh session: joins the run's bus in the background and
    hands the world's events to the one :class:`~driftswarm.deploy.restarter.Restarter`,
    which restarts crashed agents the way the launcher first started them.
    """

    def __init__(self, run_id: str, bus: BusOptions, spawn: Any,
                 agents: Any = ()) -> None:
        self.bus = bus
        self.restarter = Restarter(run_id, agents, spawn)
        self._session: Any = None
        self._lock = threading.Lock()
        self._closed = False
        self._thread: threading.Thread | None = None
        self._wake = threading.Event()

    def start(self) -> None:
        """Join the bus in the background: the launcher never waits for it."""
        self._thread = threading.Thread(target=self._join, name="restarter", daemon=True)
        self._thread.start()

    def _join(self) -> None:
        import zenoh

        from driftswarm.runtime.bus import zenoh_config

        # short attempts, so close() never waits long for a thread inside zenoh.open (a
        # thread still in zenoh's code when the interpreter exits aborts the process);
        # each lasts at least RESTARTER_ATTEMPT_MS, so an error that fails at once (a
        # config without endpoints) does not spin
        first_failure: float | None = None
        while True:
            with self._lock:
                if self._closed:
                    return
            t0 = time.monotonic()
            conf = zenoh_config(self.bus)
            conf.insert_json5("connect/timeout_ms", str(RESTARTER_ATTEMPT_MS))
            try:
                session = zenoh.open(conf)
                break
            except zenoh.ZError as exc:  # the world's router is not up yet, or is gone
                now = time.monotonic()
                if first_failure is None:
                    first_failure = now
                elif first_failure > 0 and now - first_failure >= RESTARTER_QUIET_S:
                    print(f"driftswarm: restarts unavailable so far: cannot join the run's "
                          f"bus: {exc} (still trying)", file=sys.stderr)
                    first_failure = -1.0  # said once
                if self._wake.wait(max(0.0, RESTARTER_ATTEMPT_MS / 1000 - (now - t0))):
                    return
        with self._lock:
            if self._closed:
                session.close()
                return
            self._session = session
            self.restarter.attach(session)

    def close(self) -> None:
        """Stop: wait for the joining thread (one short attempt at most), leave the bus."""
        with self._lock:
            self._closed = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=RESTARTER_ATTEMPT_MS / 1000 + 5.0)
        self.restarter.close(stop_children=False)  # the supervisor stops every child
        with self._lock:
            session, self._session = self._session, None
        if session is not None:
            close_session(session, None)  # no warning: the launcher reports the run itself


@dataclass(frozen=True)
class LaunchPlan:
    """The command lines of one run, decided before any process starts.

    Attributes
    ----------
    run_id : str
    out : Path
        The run directory the world records to.
    agent_bus : BusOptions
        How agents, the viewer and the launcher's restarter join the bus, before any
        identity's configuration file is added (see :meth:`bus_for`).
    world_argv : list of str
    viz_argv : list of str or None
        None: no viewer process.
    groups : list of list of int
        Agent ids hosted by each agent process, in scenario order.
    common : list of str
        ``--scenario``, ``--run-id``, ``--mode`` and ``--speed``, for the world and agents.
    view_args : list of str
        Where agents log their own view (``--view-rrd`` or ``--view-grpc``), or nothing.
    access : RunAccess or None
        The run's identities and policy (None: ``--insecure`` or an external network);
        :func:`run` writes them before any child starts.
    """

    run_id: str
    out: Path
    agent_bus: BusOptions
    world_argv: list[str]
    viz_argv: list[str] | None
    groups: list[list[int]]
    common: list[str]
    view_args: list[str]
    access: RunAccess | None = None

    def bus_for(self, identity: str) -> BusOptions:
        """How the identity ``identity`` (``agent-3``, ``viewer``, ``restarter``, ...)
        joins: :attr:`agent_bus` plus its own ``<run>/secrets/<identity>.json5``."""
        return _with_identity(self.agent_bus, self.out, identity, self.access)

    def agent_argv(self, ids: list[int], identity: str | None = None) -> list[str]:
        """``driftswarm agent`` hosting ``ids``, as ``identity`` (default: the identity
        of the process hosting ``ids``, ``agent-<first id>``)."""
        id_args = [x for aid in ids for x in ("--id", str(aid))]
        bus = self.bus_for(identity or agent_identity_name(ids))
        return [*_cli(), "agent", *self.common, *id_args, *bus.argv(), *self.view_args]


def _with_identity(bus: BusOptions, out: Path, identity: str, access: RunAccess | None
                   ) -> BusOptions:
    if access is None:
        return bus
    return replace(bus, config_file=str(config_path(out.resolve(), identity)))


def plan_run(cfg: LaunchConfig) -> LaunchPlan:
    """Choose the run id, the buses and every child's command line (ports are drawn here)."""
    scen = cfg.scenario
    run_id = cfg.run_id or fresh_run_id(scen.name)
    out = cfg.out_root / run_id
    k = cfg.agents_per_process or default_agents_per_process(scen.n)
    groups = [list(b) for b in host_blocks(scen.ids, k)]
    access = None
    if cfg.bus is None:
        port = free_port()
        world_bus = BusOptions(mode="router", listen=(f"tcp/127.0.0.1:{port}",))
        agent_bus = BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
        if not cfg.insecure:
            access = plan_access(run_id, groups)
            world_bus = _with_identity(world_bus, out, "world", access)
    else:
        world_bus = agent_bus = cfg.bus
    scen_path = str(Path(scen.path).resolve())
    common = ["--scenario", scen_path, "--run-id", run_id, "--mode", cfg.mode,
              "--speed", repr(cfg.speed)]
    if k > 1:  # the world checks each batch against the same blocks
        common += ["--agents-per-process", str(k)]
    world_argv = [*_cli(), "world", *common, "--out", str(out), *world_bus.argv()]
    if cfg.bus is None and cfg.insecure:
        world_argv += ["--insecure"]  # said once, by the launcher
    if cfg.duration is not None:
        world_argv += ["--duration", repr(cfg.duration)]
    if cfg.progress is not None:
        world_argv += ["--progress" if cfg.progress else "--no-progress"]
    viz_argv, view_args = _viewer_argv(cfg, scen_path, run_id,
                                       _with_identity(agent_bus, out, "viewer", access))
    if viz_argv is not None:
        world_argv += ["--expect-viewer"]
    return LaunchPlan(run_id, out, agent_bus, world_argv, viz_argv, groups, common, view_args,
                      access)


def _viewer_argv(cfg: LaunchConfig, scen_path: str, run_id: str, agent_bus: BusOptions
                 ) -> tuple[list[str] | None, list[str]]:
    """``driftswarm viz`` (None without ``--viz``/``--rrd``) and the agents' view options."""
    if not (cfg.viz or cfg.rrd):
        return None, []
    viz_argv = [*_cli(), "viz", "--scenario", scen_path, "--run-id", run_id, *agent_bus.argv()]
    if cfg.rrd:
        rrd = Path(cfg.rrd).resolve()
        viz_argv += ["--rrd", str(rrd)]
        view_args = ["--view-rrd", str(rrd.with_name(rrd.stem + ".agent-{id}.rrd"))]
    elif cfg.viz == "web" or not has_display():
        if cfg.viz != "web":
            print(f"driftswarm run: {NO_DISPLAY}: serving the web viewer instead (--rrd "
                  "FILE saves without a viewer)", file=sys.stderr)
        grpc_port = free_port()
        viz_argv += ["--web", "--web-port", str(free_port()), "--grpc-port", str(grpc_port),
                     "--bind", cfg.bind]
        host = cfg.bind if cfg.bind not in ("0.0.0.0", "::") else "127.0.0.1"
        host = f"[{host}]" if ":" in host else host
        view_args = ["--view-grpc", f"rerun+http://{host}:{grpc_port}/proxy"]
    else:
        viz_argv += ["--spawn"]
        view_args = ["--view-grpc", "rerun+http://127.0.0.1:9876/proxy"]
    return viz_argv, (view_args if cfg.agent_views else [])


def run(cfg: LaunchConfig) -> int:
    """Launch, supervise, and return the world's exit code (130 on Ctrl-C/SIGTERM)."""
    plan = plan_run(cfg)
    if run_dir_locked(plan.out):
        print(f"driftswarm run: error: {plan.out} is in use by a running world; choose "
              "another --run-id or --out", file=sys.stderr)
        return 2
    if cfg.bus is not None and (cfg.bus.connect or cfg.bus.config_file):
        # the config checked (one line, exit 2) and the network reachable, before any child
        close_session(join(cfg.bus, "driftswarm run"), None)
    elif cfg.bus is not None:
        checked_config(cfg.bus, "driftswarm run")
    launch_lock = None
    if plan.access is not None:
        try:
            launch_lock = _hold_launch_lock(plan.out)
            if launch_lock is None:
                print(f"driftswarm run: error: {plan.out} is in use by another driftswarm "
                      "run; choose another --run-id or --out", file=sys.stderr)
                return 2
            write_run_secrets(plan.out, plan.access, plan.agent_bus.connect[0])
        except OSError as exc:
            if launch_lock is not None:
                os.close(launch_lock)
            print(f"driftswarm run: error: cannot write the run's credentials under "
                  f"{plan.out}: {exc.strerror or exc}; choose another --out", file=sys.stderr)
            return 2
    elif cfg.bus is None:
        print("driftswarm run: warning: --insecure: the run's bus has no authentication and "
              "no access control; any local process can join it, steer the agents and stop "
              "the run", file=sys.stderr)
    if cfg.print_commands:
        if launch_lock is not None:
            os.close(launch_lock)
        for argv in (plan.world_argv, *(plan.agent_argv(g) for g in plan.groups),
                     *([plan.viz_argv] if plan.viz_argv else [])):
            print(shlex.join(argv))
        return 0
    try:
        code = _supervise(cfg, plan)
    finally:
        if launch_lock is not None:
            os.close(launch_lock)
    _point_latest(cfg.out_root, plan.run_id)
    code = _summarize(cfg, plan.out, code)
    if (plan.out / "run.mcap").is_file():
        print(f"driftswarm: run {plan.run_id} ended (exit {code}); analyse with: "
              f"driftswarm analyze {plan.out}", file=sys.stderr)
    else:
        print(f"driftswarm: run {plan.run_id} ended (exit {code}); nothing was recorded",
              file=sys.stderr)
    return code


def _summarize(cfg: LaunchConfig, run_dir: Path, code: int) -> int:
    """Say the speed the run held and its warnings; with ``cfg.strict`` a run that ended
    well but has warnings exits 1."""
    from driftswarm.runtime.run_summary import summarize_run_dir

    summary = summarize_run_dir(run_dir)
    if summary is None:
        return code
    print(f"driftswarm run: {summary.speed}", file=sys.stderr)
    for warning in summary.warnings:
        print(f"driftswarm run: warning: {warning}", file=sys.stderr)
    if cfg.strict and summary.warnings and code == 0:
        print("driftswarm run: --strict: exit 1 for the warning(s) above", file=sys.stderr)
        return 1
    return code


LAUNCH_LOCK = ".launch.lock"
"""Held (``flock``) by the launcher that writes a run directory's credentials, for as
long as it runs: a second launcher on the same directory refuses to start instead of
replacing credentials that the first run's processes are reading."""


def _hold_launch_lock(run_dir: Path) -> int | None:
    """Create ``run_dir`` and lock its :data:`LAUNCH_LOCK`: the descriptor, or None when
    another launcher holds it."""
    run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(run_dir / LAUNCH_LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _supervise(cfg: LaunchConfig, plan: LaunchPlan) -> int:
    """Start every child, wait for the world, stop them all; 130 on Ctrl-C/SIGTERM."""
    sup = Supervisor()
    group_of = {aid: g for g in plan.groups for aid in g}
    # a crash stops one agent, hosted or not: its restart hosts that agent alone, with the
    # credentials of the process that hosted it
    restarter = RestarterSession(plan.run_id, plan.bus_for("restarter"),
                                 lambda aid: sup.spawn(plan.agent_argv(
                                     [aid], agent_identity_name(group_of[aid]))),
                                 agents=group_of)
    interrupted = False

    def on_signal(signum: int, _frame: object) -> None:
        nonlocal interrupted
        interrupted = True
        raise KeyboardInterrupt

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    ended: list[int] = []  # the world's exit code, once the world has ended
    try:
        code = _start_and_wait(cfg, plan, sup, restarter, ended)
    except KeyboardInterrupt:
        code = 130
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        restarter.close()  # a no-op if it was never started
        sup.stop()
    if ended:  # Ctrl-C while the web viewer served a finished run: the run's own code
        return ended[0]
    if interrupted:
        code = 130
    return code


def _start_and_wait(cfg: LaunchConfig, plan: LaunchPlan, sup: Supervisor,
                    restarter: RestarterSession, ended: list[int]) -> int:
    """World, viewer, agents, then the restarter; wait for the world, give the agents 2 s
    to leave, then wait for a web viewer (it serves until Ctrl-C). Returns the world's
    exit code, also put in ``ended`` when the world ends."""
    world = sup.spawn(plan.world_argv)
    viewer = sup.spawn(plan.viz_argv) if plan.viz_argv else None
    for group in plan.groups:
        sup.spawn(plan.agent_argv(group))
    restarter.start()
    print(f"driftswarm: run {plan.run_id}: world + {cfg.scenario.n} agents in "
          f"{len(plan.groups)} processes ({cfg.mode}); "
          f"recording to {plan.out}", file=sys.stderr)
    code = world.wait()
    ended.append(code)
    web = viewer is not None and "--web" in (plan.viz_argv or [])  # asked, or no display
    deadline = time.monotonic() + 2.0
    for p in [p for p in sup.alive() if not (web and p is viewer)]:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print("driftswarm: agents still up 2 s after the world ended; stopping them",
                  file=sys.stderr)
            break
    if web and viewer is not None and viewer.poll() is None:
        print(f"driftswarm: run {plan.run_id} finished (exit {code}); the web viewer keeps "
              "serving until Ctrl-C", file=sys.stderr, flush=True)
        viewer.wait()
    return code


def _point_latest(root: Path, run_id: str) -> None:
    """Make ``<root>/latest`` a symlink to the newest run (best effort)."""
    link = root / "latest"
    if not (root / run_id).is_dir():
        return
    tmp = root / f".latest-{run_id}"
    try:
        tmp.symlink_to(run_id)
        tmp.replace(link)
    except OSError:
        tmp.unlink(missing_ok=True)


def add_run_args(ap: argparse.ArgumentParser) -> None:
    """Options of ``driftswarm run``."""
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep: the world waits for every agent's command each tick "
                         "(deterministic); realtime: it steps on the wall clock with the "
                         "newest commands")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="realtime: simulation seconds per wall second")
    ap.add_argument("--out", default="runs", help="directory for run directories (runs/)")
    ap.add_argument("--run-id", default="", help="run id (default: fresh)")
    ap.add_argument("--duration", type=float, help="override run.duration (s)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="show a progress bar (default: when stderr is a terminal)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="join an existing zenoh network instead of a private one")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="JSON5 zenoh configuration for every process of the run")
    add_connect_timeout_arg(ap)
    ap.add_argument("--insecure", action="store_true",
                    help="private network without credentials or access control, or "
                         "--connect to a network without credentials (debugging)")
    ap.add_argument("--viz", nargs="?", const="native", choices=("native", "web"),
                    help="live rerun view: the native viewer (default) or 'web' (served on "
                         "127.0.0.1, and after the run until Ctrl-C)")
    ap.add_argument("--bind", metavar="ADDR", default="127.0.0.1",
                    help="with --viz web: IP address the viewer listens on (0.0.0.0: every "
                         "interface)")
    ap.add_argument("--rrd", metavar="FILE", help="save the live view to a .rrd file, no viewer")
    ap.add_argument("--agents-per-process", type=int, default=None, metavar="K",
                    help="host K agents per OS process (default: 1, one process per agent, "
                         f"up to {MANY_AGENTS} agents; beyond, about 2 processes per core)")
    ap.add_argument("--agent-views", action="store_true",
                    help="agents log their own sensor's view into the same recording")
    ap.add_argument("--strict", action="store_true",
                    help="exit 1 if the end-of-run summary lists a warning (a realtime "
                         "speed missed, missing commands, malformed messages, ...)")
    ap.add_argument("--print-commands", action="store_true",
                    help="write the run's credentials, print each process's command line "
                         "(the world first) and start nothing: to start the run by hand")


def main(argv: list[str]) -> int:
    """``driftswarm run SCENARIO [--mode ...] [--speed X] [--out DIR]``."""
    from driftswarm.schema.scenario import load_scenario, override_run
    from driftswarm.theory.model import check_scenario

    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="driftswarm run",
                                 description="launch a world and one process per agent")
    add_run_args(ap)
    args = ap.parse_args(argv)
    if args.speed <= 0:
        ap.error("--speed must be > 0")
    if args.agents_per_process is not None and args.agents_per_process < 1:
        ap.error("--agents-per-process must be >= 1")
    if args.run_id:
        from driftswarm.schema.keys import check_run_id

        try:
            check_run_id(args.run_id)
        except ValueError as exc:
            ap.error(str(exc))
    scen = check_scenario(override_run(load_scenario(args.scenario), duration=args.duration))
    bus = None
    if args.connect or args.zenoh_config:
        bus = BusOptions(connect=tuple(args.connect), config_file=args.zenoh_config,
                         connect_timeout=args.connect_timeout)  # checked by run()
        if anonymous(bus):
            if not args.insecure:
                print("driftswarm run: error: --connect/--zenoh-config joins without "
                      "credentials (no transport/auth/usrpwd user, no TLS certificate), so "
                      "that network admits anyone: give credentials in --zenoh-config, or "
                      "--insecure to run on it anyway", file=sys.stderr)
                return 2
            print("driftswarm run: warning: --insecure: joining a network without "
                  "credentials; any process on it can steer the agents and stop the run",
                  file=sys.stderr)
    return run(LaunchConfig(scenario=scen, mode=args.mode, speed=args.speed,
                            out_root=Path(args.out), run_id=args.run_id, bus=bus,
                            duration=args.duration, progress=args.progress, viz=args.viz,
                            bind=args.bind, rrd=args.rrd, agent_views=args.agent_views,
                            agents_per_process=args.agents_per_process,
                            insecure=args.insecure, print_commands=args.print_commands,
                            strict=args.strict))
