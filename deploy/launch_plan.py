"""What ``driftswarm run`` starts: its configuration, and the plan of every process.

:func:`plan_run` turns a :class:`LaunchConfig` into a :class:`LaunchPlan`: the world's and
each agent process's command line exactly as a user would type it by hand (``driftswarm
world``, ``driftswarm agent``), each process's own identity and configuration file under
``<run>/secrets/`` (:mod:`driftswarm.deploy.access`), and the viewer's, when one is asked
for. Nothing is started here (:mod:`driftswarm.deploy.launch` starts and supervises).
"""

from __future__ import annotations

import os
import random
import secrets
import socket
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from driftswarm.deploy.access import (
    RunAccess,
    agent_identity_name,
    config_path,
    plan_access,
)
from driftswarm.runtime.bus import (
    BusOptions,
)
from driftswarm.schema.keys import host_blocks
from driftswarm.schema.scenario import Scenario
from driftswarm.viz.display import NO_DISPLAY, has_display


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
    if cfg.duration is not None:  # the agents bound live faults by the same duration
        common += ["--duration", repr(cfg.duration)]
    world_argv = [*_cli(), "world", *common, "--out", str(out), *world_bus.argv()]
    if cfg.bus is None and cfg.insecure:
        world_argv += ["--insecure"]  # said once, by the launcher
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
