"""The agent node: one agent's control loop on the bus.

It subscribes to the world's state, takes its own and its neighbours' true positions,
applies ITS OWN sensor ``D_i`` and control law, and publishes its command under its own
key prefix. It knows nothing of the others beyond what arrives on the bus. Several
nodes may share one process and one session: a node owns no process state (a
``crash`` fault is the exception: it kills the hosting process, by design).

- lockstep: answer every state (tick k) with the command for tick k;
- realtime: a timer at the agent's own rate uses the newest state it has and reports
  how old it is (``age``, simulation seconds); data older than ``run.max_age`` counts
  as missing: no command is sent, and it is counted.

Faults (:mod:`agents.faults`) come from the scenario's ``[[faults]]`` and from live
``driftswarm inject`` requests, which are acknowledged and announced as events.
"""

from __future__ import annotations

import collections
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.control import ControlLaw, displacement_consensus, sense
from agents.faults import AgentFaults
from analysis.local import LocalLaw, local_laws
from deploy.proc import RateLimitedLog, identity, setup_logging, versions
from schema.scenario import Scenario, ScenarioError, parse_fault
from schema.wire import (
    Ack,
    Command,
    Control,
    DropCounter,
    Event,
    Info,
    Inject,
    Keys,
    State,
    WireError,
    decode,
    encode,
)

HISTORY_S = 30.0
"""Simulation seconds of states kept for measurement delays."""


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
    law : callable
        The control law (``agents.control.displacement_consensus`` by default).
    view_rrd, view_grpc : str or None
        Log what this agent's own sensor measured into the run's rerun recording (same
        recording id), to a file (``{id}`` in the path is replaced) or a viewer's gRPC URL.
    """

    scenario: Scenario
    agent_ids: tuple[int, ...]
    run_id: str
    mode: str = "lockstep"
    speed: float = 1.0
    on_world_loss: str = "exit"
    law: ControlLaw = field(default=displacement_consensus)
    view_rrd: str | None = None
    view_grpc: str | None = None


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
        self.m = self.scen.dim
        self.ids = tuple(self.scen.ids)
        self.log = setup_logging(f"agent[{self.id}]")
        self.rlog = RateLimitedLog(self.log)
        self.drops = DropCounter()
        self.seq = 0
        self.counts: collections.Counter[str] = collections.Counter()
        spec = self.scen.agents[local.index]
        self.faults = AgentFaults(local, spec.scale, spec.rotation,
                                  {a: i for i, a in enumerate(self.ids)},
                                  [f for f in self.scen.faults if f.agent == self.id])
        # for measurement delays: (t, the rows this agent can see: itself, then its
        # neighbours in law order), not whole states (a 1,000-agent swarm would keep
        # 30 s x 100 Hz x 16 kB = 48 MB per agent)
        self._history: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._rows = np.array([local.index, *local.neighbours], dtype=np.intp)
        self._row_of = {j: c + 1 for c, j in enumerate(local.neighbours)} | {local.index: 0}
        self._cmd_queue: collections.deque[tuple[float, np.ndarray]] = collections.deque()
        self._newest: tuple[State, float] | None = None
        self._lock = threading.RLock()
        self.rate = spec.rate or self.scen.run.agent_rate  # Hz of simulation time
        self._decls: list[Any] = []
        self._pub: Any = None
        self._token: Any = None
        self._timer: threading.Thread | None = None
        self.world_seen = threading.Event()
        self.final_seen = threading.Event()
        self._view: Any = None
        self._view_last = -np.inf
        self._neighbours = self._rows[1:]  # the base law's neighbour indices

    # --- own view ------------------------------------------------------------------------
    def _open_view(self) -> None:
        if not (self.cfg.view_rrd or self.cfg.view_grpc):
            return
        from analysis.rerun_adapter import RerunSink, SinkSpec

        spec = (SinkSpec("rrd", self.cfg.view_rrd.replace("{id}", str(self.id)))
                if self.cfg.view_rrd else SinkSpec("grpc", self.cfg.view_grpc or ""))
        scen = self.scen
        self._view = RerunSink(spec, self.keys.run, scen.dim, scen.ids, *scen.edge_arrays(),
                               with_blueprint=False)

    def _log_view(self, t: float, own: np.ndarray, measured: np.ndarray) -> None:
        if self._view is not None and t - self._view_last >= 0.05 - 1e-12:
            self._view_last = t
            self._view.agent_view(self.id, t, own, measured)

    # --- lifecycle ---------------------------------------------------------------------
    def start(self, own_subscribers: bool = True) -> None:
        """Declare subscribers, queryables and publisher, then the liveliness token.

        Parameters
        ----------
        own_subscribers : bool
            False when a host process delivers the world's state and control messages to
            several nodes from one subscriber each (see :func:`run`).
        """
        s, k = self.session, self.keys
        self._open_view()
        import zenoh

        # BLOCK, not zenoh's default DROP: several agents of one process publish in a burst
        # each tick, and a dropped command costs the lockstep world a whole bounded wait
        self._pub = s.declare_publisher(k.agent_cmd(self.id), express=True,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        subs = [s.declare_subscriber(k.world_state, self._on_state),
                s.declare_subscriber(k.world_control, self._on_control)] if own_subscribers else []
        self._decls = [
            *subs,
            s.declare_queryable(k.agent_info(self.id), self._on_info),
            s.declare_queryable(k.agent_inject(self.id), self._on_inject),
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
        if self._view is not None:
            self._view.close()
            self._view = None

    # --- control -------------------------------------------------------------------------
    def _seen_at(self, t: float) -> np.ndarray | None:
        """The rows this agent saw in the newest state no newer than ``t`` (own first,
        then neighbours in base-law order), for measurement delays."""
        for ts, rows in reversed(self._history):
            if ts <= t + 1e-12:
                return rows
        return None

    def _step(self, newest: State, age: float) -> None:
        """One control step at the newest state's simulation time."""
        t = newest.t
        f = self.faults
        f.observe(t)
        if f.crash_due(t):
            self.log.warning("crash fault at t=%.3f: SIGKILL to this process", t)
            os.kill(os.getpid(), signal.SIGKILL)
        if f.frozen(t):
            self.counts["frozen"] += 1
            return
        max_age = self.scen.run.max_age
        if max_age is not None and age > max_age:
            self.counts["stale"] += 1
            self.rlog.warning("stale", f"neighbour data {age:.3f} s old > max_age {max_age:g}")
            return
        if not f.faults and self._view is None:
            # no fault scheduled or injected: the general path below, without its checks
            law = self.local
            pos = newest.positions
            u = self.cfg.law(law, sense(law, pos[law.index], pos[self._neighbours]))
            self.seq += 1
            self._pub.put(encode(Command(self.keys.run, self.id, newest.tick, t, u, age,
                                         self.seq)))
            return
        rogue = f.rogue(t, self.m)
        if rogue is not None and rogue.mode == "malformed":
            self.counts["rogue"] += 1
            self._pub.put(f.garbage(t))
            return
        if rogue is not None:
            assert rogue.u is not None
            u = np.asarray(rogue.u, dtype=np.float64)
            self.counts["rogue"] += 1
        else:
            law = f.law(t)
            d = f.delay(t, "measurements")
            if d > 0:
                seen = self._seen_at(t - d)
                if seen is None:
                    self.counts["no-data"] += 1
                    return
                own = seen[0]
                others = seen[[self._row_of[j] for j in law.neighbours]]
            else:
                own = newest.positions[law.index]
                others = newest.positions[list(law.neighbours)]
            measured = f.noisy(t, sense(law, own, others))
            self._log_view(t, own, measured)
            u = self.cfg.law(law, measured)
            dc = f.delay(t, "commands")
            if dc > 0:
                self._cmd_queue.append((t, u))
                ready = [c for c in self._cmd_queue if c[0] <= t - dc + 1e-12]
                if not ready:
                    self.counts["no-data"] += 1
                    return
                u = ready[-1][1]
                while self._cmd_queue and self._cmd_queue[0][0] < ready[-1][0]:
                    self._cmd_queue.popleft()
        if f.lose(t):
            self.counts["lost"] += 1
            return
        self.seq += 1
        self._pub.put(encode(Command(self.keys.run, self.id, newest.tick, t, u, age, self.seq)))

    def _on_state(self, sample: Any) -> None:
        st = self.decode_state(sample)
        if st is not None:
            self.on_state(st)

    def decode_state(self, sample: Any) -> State | None:
        """The world's state in ``sample``, or None (dropped and counted)."""
        try:
            return self.parse_state(sample)
        except WireError as exc:
            self.drop(str(sample.key_expr), exc)
            return None

    def parse_state(self, sample: Any) -> State:
        """Decode and validate the world's state in ``sample`` (raises WireError)."""
        return decode(sample.payload.to_bytes(), self.keys.run, State, dim=self.m,
                      ids=self.ids)

    def drop(self, key: str, exc: WireError) -> None:
        """Count (and log, rate-limited) a malformed message from the world."""
        self.drops.add(key, "world", exc.reason)
        self.rlog.warning(f"drop:{exc.reason}", f"dropped message on {key}: {exc}")

    def on_state(self, st: State) -> None:
        """A valid state arrived: keep what this agent sees; in lockstep, answer it."""
        with self._lock:
            if st.final:
                self.final_seen.set()
            self._history.append((st.t, st.positions[self._rows]))
            while self._history and self._history[0][0] < st.t - HISTORY_S:
                self._history.popleft()
            if self.cfg.mode == "lockstep":
                if not st.final:
                    self._step(st, 0.0)
            elif self._newest is None or st.tick > self._newest[0].tick:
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
                    self._step(st, (time.monotonic() - arrived) * self.cfg.speed)
            left = nxt - time.monotonic()
            if left < -period:  # fell behind: skip, do not burst
                nxt = time.monotonic()
            elif left > 0 and self.stop.wait(left):
                return

    # --- control plane -----------------------------------------------------------------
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
                           "dropped": self.drops.as_list(), "dropped_total": self.drops.total,
                           "counts": dict(self.counts)}, **identity())
        query.reply(self.keys.agent_info(self.id), encode(info))

    def _on_inject(self, query: Any) -> None:
        """Apply a live fault and acknowledge it (or say why not)."""
        key = self.keys.agent_inject(self.id)
        with self._lock:
            now = self._history[-1][0] if self._history else 0.0
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = decode(payload, self.keys.run, Inject)
            raw = dict(req.fault)
            raw["agent"] = self.id
            raw.setdefault("at", now)
            duration = raw.pop("duration", None)
            if duration is not None:
                raw["until"] = float(raw["at"]) + float(duration)
            fault = parse_fault(raw, self.scen, source="inject", fld="fault")
        except (WireError, ScenarioError, TypeError, ValueError) as exc:
            if isinstance(exc, WireError):
                self.drops.add(key, "inject", exc.reason)
            query.reply(key, encode(Ack(self.keys.run, now, False, str(exc))))
            return
        with self._lock:
            self.faults.add(fault)
        text = f"injected: {fault.describe()}"
        self.log.info("%s", text)
        if self.stop.is_set():
            return
        self.session.put(self.keys.agent_events(self.id),
                         encode(Event(self.keys.run, f"agent/{self.id}", "fault", now, text,
                                      {**fault.to_dict(), "phase": "start", "live": True})))
        query.reply(key, encode(Ack(self.keys.run, now, True, text)))


def run(cfg: AgentConfig, session: Any, stop: threading.Event) -> int:
    """Host the configured agents on ``session`` until stopped."""
    laws = local_laws(_model(cfg.scenario), cfg.scenario.ids)
    nodes = [AgentNode(laws[cfg.scenario.index_of(aid)], cfg, session, stop)
             for aid in cfg.agent_ids]
    keys = Keys(cfg.run_id)
    hosted: list[Any] = []
    if len(nodes) > 1:
        # one subscriber per process for the world's broadcasts, handed to every node in
        # turn (zenoh delivered to several same-key subscribers of one session unevenly)
        def on_state(sample: Any) -> None:
            # decoded and validated once for the process; each agent counts a drop
            try:
                st = nodes[0].parse_state(sample)
            except WireError as exc:
                for node in nodes:
                    node.drop(str(sample.key_expr), exc)
                return
            for node in nodes:
                node.on_state(st)

        def on_control(sample: Any) -> None:
            for node in nodes:
                node._on_control(sample)

        hosted = [session.declare_subscriber(keys.world_state, on_state),
                  session.declare_subscriber(keys.world_control, on_control)]
    try:
        for node in nodes:
            node.start(own_subscribers=len(nodes) == 1)
        stop.wait()
    finally:
        for node in nodes:
            node.close()
        for sub in hosted:
            sub.undeclare()
    return 0


def _model(scen: Scenario) -> Any:
    from analysis.model import build_model

    return build_model(scen)


def main(argv: list[str] | None = None) -> int:
    """``driftswarm agent``: parse, build the config, open the session, run."""
    import argparse

    from deploy.bus import DEFAULT_ENDPOINT, add_bus_args, bus_options, open_session
    from deploy.proc import stop_on_signals
    from schema.scenario import load_scenario

    ap = argparse.ArgumentParser(prog="driftswarm agent", description="run agent process(es)")
    add_agent_args(ap)
    add_bus_args(ap)
    args = ap.parse_args(argv)
    cfg = agent_config(args, load_scenario(args.scenario))
    stop = stop_on_signals()
    bus = bus_options(args, default_connect=(DEFAULT_ENDPOINT,))
    with open_session(bus, "driftswarm agent") as session:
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
    ap.add_argument("--view-rrd", metavar="PATH",
                    help="log this agent's own measurements to a .rrd ({id} is replaced)")
    ap.add_argument("--view-grpc", metavar="URL",
                    help="log this agent's own measurements to a rerun viewer (gRPC URL)")


def agent_config(args: Any, scen: Scenario) -> AgentConfig:
    """Build an :class:`AgentConfig`; unknown ids are a usage error (exit 2)."""
    from schema.wire import check_run_id, run_id_from_name

    for aid in args.ids:
        if aid not in scen.ids:
            raise ScenarioError(scen.path, "agents", f"no agent with id {aid} (ids: {scen.ids})")
    if args.speed <= 0:
        print("driftswarm agent: error: --speed must be > 0", file=sys.stderr)
        raise SystemExit(2)
    return AgentConfig(scenario=scen, agent_ids=tuple(args.ids),
                       run_id=check_run_id(args.run_id or run_id_from_name(scen.name)), mode=args.mode,
                       speed=args.speed, on_world_loss=args.on_world_loss,
                       view_rrd=args.view_rrd, view_grpc=args.view_grpc)
