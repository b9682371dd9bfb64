"""The agent node: one agent's control loop on the bus.

It subscribes to the world's state, takes its own and its neighbours' true positions,
applies ITS OWN sensor ``D_i`` and control law, and publishes its command under its own
key prefix. It knows nothing of the others beyond what arrives on the bus. Several
nodes may share one process and one session: a node owns no process state.

- lockstep: answer every state (tick k) with the command for tick k;
- realtime: a timer at the agent's own rate uses the newest state it has and reports
  how old it is (``age``, simulation seconds).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.control import ControlLaw, displacement_consensus, sense
from analysis.local import LocalLaw, local_laws
from deploy.proc import RateLimitedLog, identity, setup_logging, versions
from schema.scenario import Scenario
from schema.wire import (
    Command,
    Control,
    DropCounter,
    Info,
    Keys,
    State,
    WireError,
    decode,
    encode,
)


@dataclass(frozen=True)
class AgentConfig:
    """What agent processes need.

    Attributes
    ----------
    scenario : Scenario
    agent_ids : tuple of int
        Scenario ids hosted by this process (one, usually).
    run_id : str
    mode : str
        ``lockstep`` or ``realtime``.
    speed : float
        Realtime: simulation seconds per wall second.
    on_world_loss : str
        ``exit`` or ``wait`` when the world's liveliness token disappears.
    """

    scenario: Scenario
    agent_ids: tuple[int, ...]
    run_id: str
    mode: str = "lockstep"
    speed: float = 1.0
    on_world_loss: str = "exit"
    law: ControlLaw = field(default=displacement_consensus)


class AgentNode:
    """One agent on a session.

    Parameters
    ----------
    local : LocalLaw
    cfg : AgentConfig
    session : zenoh.Session
    stop : threading.Event
        Set when this node should end (shared by the nodes of a process).
    """

    def __init__(self, local: LocalLaw, cfg: AgentConfig, session: Any,
                 stop: threading.Event) -> None:
        self.local, self.cfg, self.session, self.stop = local, cfg, session, stop
        self.keys = Keys(cfg.run_id)
        self.id = local.agent
        self.scen = cfg.scenario
        self.ids = tuple(self.scen.ids)
        self.log = setup_logging(f"agent[{self.id}]")
        self.rlog = RateLimitedLog(self.log)
        self.drops = DropCounter()
        self.seq = 0
        self._newest: tuple[State, float] | None = None
        self._lock = threading.Lock()
        rate = self.scen.agents[local.index].rate or self.scen.run.agent_rate
        self.rate = rate  # Hz of simulation time
        self._decls: list[Any] = []
        self._pub: Any = None
        self._token: Any = None
        self._timer: threading.Thread | None = None
        self.world_seen = threading.Event()
        self.final_seen = threading.Event()

    # --- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        """Declare subscribers, queryable and publisher, then the liveliness token."""
        s, k = self.session, self.keys
        self._pub = s.declare_publisher(k.agent_cmd(self.id), express=True)
        self._decls = [
            s.declare_subscriber(k.world_state, self._on_state),
            s.declare_subscriber(k.world_control, self._on_control),
            s.declare_queryable(k.agent_info(self.id), self._on_info),
            s.liveliness().declare_subscriber(k.world_alive, self._on_world_alive, history=True),
        ]
        if self.cfg.mode == "realtime":
            self._timer = threading.Thread(target=self._tick_loop, name=f"agent-{self.id}",
                                           daemon=True)
            self._timer.start()
        self._token = s.liveliness().declare_token(k.agent_alive(self.id))

    def close(self) -> None:
        """Undeclare everything (token first, so the world sees us leave)."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for d in self._decls:
            d.undeclare()
        self._decls = []
        if self._timer is not None:
            self._timer.join(timeout=1.0)

    # --- control -------------------------------------------------------------------------
    def command(self, state: State) -> np.ndarray:
        """The command for a state: own sensor, own law."""
        own = state.positions[self.local.index]
        others = state.positions[list(self.local.neighbours)]
        return self.cfg.law(self.local, sense(self.local, own, others))

    def _publish(self, state: State, age: float) -> None:
        u = self.command(state)
        self.seq += 1
        self._pub.put(encode(Command(self.keys.run, self.id, state.tick, state.t, u, age,
                                     self.seq)))

    def _on_state(self, sample: Any) -> None:
        try:
            st = decode(sample.payload.to_bytes(), self.keys.run, State,
                        dim=self.scen.dim, ids=self.ids)
        except WireError as exc:
            key = str(sample.key_expr)
            self.drops.add(key, "world", exc.reason)
            self.rlog.warning(f"drop:{exc.reason}", f"dropped message on {key}: {exc}")
            return
        if st.final:
            self.final_seen.set()
        if self.cfg.mode == "lockstep":
            if not st.final:
                self._publish(st, 0.0)
        else:
            with self._lock:
                if self._newest is None or st.tick > self._newest[0].tick:
                    self._newest = (st, time.monotonic())

    def _tick_loop(self) -> None:
        period = 1.0 / (self.rate * self.cfg.speed)
        nxt = time.monotonic()
        while not self.stop.is_set():
            nxt += period
            with self._lock:
                newest = self._newest
            if newest is not None and not newest[0].final:
                st, arrived = newest
                self._publish(st, (time.monotonic() - arrived) * self.cfg.speed)
            left = nxt - time.monotonic()
            if left < -period:  # fell behind: skip, do not burst
                nxt = time.monotonic()
            elif left > 0 and self.stop.wait(left):
                return

    def _on_control(self, sample: Any) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.keys.run, Control)
        except WireError as exc:
            self.drops.add(str(sample.key_expr), "world", exc.reason)
            return
        if msg.action == "stop":
            self.log.debug("world stopped the run (%s)", msg.reason)
            self.stop.set()

    def _on_world_alive(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.world_seen.set()
        elif self.stop.is_set() or self.final_seen.is_set():
            self.stop.set()
        elif self.cfg.on_world_loss == "exit":
            self.log.warning("the world disappeared; exiting")
            self.stop.set()
        else:
            self.log.warning("the world disappeared; waiting for it to return")

    def _on_info(self, query: Any) -> None:
        info = Info(self.keys.run, "agent", self.id, version=versions()["driftswarm"],
                    extra={"mode": self.cfg.mode, "rate_hz": self.rate,
                           "dropped": self.drops.total}, **identity())
        query.reply(self.keys.agent_info(self.id), encode(info))


def run(cfg: AgentConfig, session: Any, stop: threading.Event) -> int:
    """Host the configured agents on ``session`` until stopped."""
    laws = local_laws(_model(cfg.scenario), cfg.scenario.ids)
    nodes = [AgentNode(laws[cfg.scenario.index_of(aid)], cfg, session, stop)
             for aid in cfg.agent_ids]
    try:
        for node in nodes:
            node.start()
        stop.wait()
    finally:
        for node in nodes:
            node.close()
    return 0


def _model(scen: Scenario) -> Any:
    from analysis.model import build_model

    return build_model(scen)


def main(argv: list[str] | None = None) -> int:
    """``driftswarm agent``: parse, build the config, open the session, run."""
    import argparse

    import zenoh

    from deploy.bus import DEFAULT_ENDPOINT, add_bus_args, bus_options, zenoh_config
    from deploy.proc import stop_on_signals
    from schema.scenario import load_scenario

    ap = argparse.ArgumentParser(prog="driftswarm agent", description="run agent process(es)")
    add_agent_args(ap)
    add_bus_args(ap)
    args = ap.parse_args(argv)
    cfg = agent_config(args, load_scenario(args.scenario))
    stop = stop_on_signals()
    bus = bus_options(args, default_connect=(DEFAULT_ENDPOINT,))
    with zenoh.open(zenoh_config(bus)) as session:
        return run(cfg, session, stop)


def add_agent_args(ap: Any) -> None:
    """Agent options (shared with the CLI dispatcher)."""
    ap.add_argument("--scenario", required=True, help="scenario TOML file")
    ap.add_argument("--id", dest="ids", type=int, action="append", required=True,
                    help="agent id from the scenario (repeatable: several agents, one process)")
    ap.add_argument("--run-id", help="run namespace (default: the scenario name)")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    ap.add_argument("--speed", type=float, default=1.0, help="realtime: sim seconds per wall s")
    ap.add_argument("--on-world-loss", choices=("exit", "wait"), default="exit")


def agent_config(args: Any, scen: Scenario) -> AgentConfig:
    """Build an :class:`AgentConfig`; unknown ids are a usage error (exit 2)."""
    from schema.scenario import ScenarioError
    from schema.wire import check_run_id
    from world.node import _slug

    for aid in args.ids:
        if aid not in scen.ids:
            raise ScenarioError(scen.path, "agents", f"no agent with id {aid} (ids: {scen.ids})")
    if args.speed <= 0:
        print("driftswarm agent: error: --speed must be > 0", file=sys.stderr)
        raise SystemExit(2)
    return AgentConfig(scenario=scen, agent_ids=tuple(args.ids),
                       run_id=check_run_id(args.run_id or _slug(scen.name)), mode=args.mode,
                       speed=args.speed, on_world_loss=args.on_world_loss)
