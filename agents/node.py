"""The agent node: one agent's controller on the bus.

It subscribes to the world's state, hands each one to the agent's pure controller
(:class:`~driftswarm.agents.core.AgentController`: its own sensor ``D_i``, control law and
faults) and publishes what comes back under its own key prefix. It knows nothing of the
others beyond what arrives on the bus. Several nodes may share one process and one
session: a node owns no process state (a ``crash`` fault is the exception: it kills the
hosting process, by design).

- lockstep: answer every state (tick k) with the command for tick k;
- realtime: a timer at the agent's own rate uses the newest state it has and reports
  how old it is (``age``, simulation seconds); data older than ``run.max_age`` counts
  as missing: no command is sent, and it is counted.

Faults come from the scenario's ``[[faults]]`` and from live ``driftswarm inject``
requests, which are acknowledged and announced as events.

Whoever publishes on the world's keys, a state whose tick the world could not have
reached yet, or whose time is not ``tick * dt``, and a control message from beyond
that time, are dropped and counted (:class:`~driftswarm.agents.core.TickGuard`; reasons
``tick-jump``, ``time-mismatch``, ``time-jump`` under source ``world`` in the counters
the info query reports as ``dropped``); they never become the agent's clock.
"""

from __future__ import annotations

import functools
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from driftswarm.agents.core import (
    AgentController,
    CrashDue,
    Garbage,
    HostController,
    HostStep,
    Schedule,
    TickGuard,
)
from driftswarm.runtime.proc import RateLimitedLog, identity, setup_logging, versions
from driftswarm.schema.assembly import StateAssembler
from driftswarm.schema.codec import DropCounter, decode, encode
from driftswarm.schema.fault_kinds import parse_fault
from driftswarm.schema.keys import Keys, blocks_of_rows, host_blocks
from driftswarm.schema.messages import Ack, Batch, Command, Control, Event, Info, Inject, State, WireError
from driftswarm.schema.scenario import Scenario, ScenarioError
from driftswarm.theory.local import ControlLaw, LocalLaw, displacement_consensus, local_laws
from driftswarm.theory.model import build_model


class AgentView(Protocol):
    """Where an agent logs what its own sensor measured (a viewer's recording)."""

    def agent_view(self, agent: int, t: float, own: np.ndarray, measured: np.ndarray) -> None:
        """Log the measurements ``measured`` (d, m) taken from ``own`` (m,) at time t."""

    def close(self) -> None:
        """Flush and close."""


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
    world_loss_timeout : float
        With ``wait``: exit after all if the world has not come back within this many
        wall seconds (a world that ended while the link was down can never say stop).
    law : callable
        The control law (:func:`~driftswarm.theory.local.displacement_consensus` by default).
    view : callable, optional
        ``view(agent_id) -> AgentView``: where each hosted agent logs what its own sensor
        measured (the entry point builds it; None: no such log).
    agents_per_process : int
        The run's hosting layout (:func:`~driftswarm.schema.keys.host_blocks`): a process
        whose agents are one block sends their commands as one batch.
    """

    scenario: Scenario
    agent_ids: tuple[int, ...]
    run_id: str
    mode: str = "lockstep"
    speed: float = 1.0
    on_world_loss: str = "exit"
    world_loss_timeout: float = 30.0
    law: ControlLaw = field(default=displacement_consensus)
    view: Callable[[int], AgentView] | None = None
    agents_per_process: int = 1

    @functools.cached_property
    def ids(self) -> tuple[int, ...]:
        """The scenario's ids in order (built once for every agent of the process)."""
        return tuple(self.scenario.ids)

    @functools.cached_property
    def index_of(self) -> dict[int, int]:
        """Scenario id → index (built once for every agent of the process)."""
        return {a: i for i, a in enumerate(self.ids)}


def command_congestion(mode: str) -> Any:
    """Zenoh congestion control of agent commands in ``mode``.

    Lockstep: BLOCK, not zenoh's default DROP: several agents of one process publish in a
    burst each tick, and a dropped command costs the lockstep world a whole bounded wait.
    Realtime: DROP, as the world's states: a blocked command would stall every router
    queue it shares, so one subscriber behind a cut link (a viewer on another host)
    froze the whole swarm; a dropped one is replaced by the next.
    """
    import zenoh

    return zenoh.CongestionControl.BLOCK if mode == "lockstep" \
        else zenoh.CongestionControl.DROP


class StateFeed:
    """Where a process gets the world's state: the whole state on ``world/state`` when the
    run hosts one agent per process, else only the state blocks holding the rows its
    agents sense (``world/state/<b>``), put back together
    (:class:`~driftswarm.schema.assembly.StateAssembler`; rows nobody here senses are NaN).

    Parameters
    ----------
    cfg : AgentConfig
    rows : ndarray of int
        The scenario indices this process's agents sense (their own included).
    on_state : callable
        Called with each whole (or assembled) valid state.
    on_drop : callable
        ``on_drop(key, error)`` for a message that failed to decode or assemble.
    """

    def __init__(self, cfg: AgentConfig, rows: NDArray[np.intp],
                 on_state: Callable[[State], None],
                 on_drop: Callable[[str, WireError], None]) -> None:
        self.cfg, self.on_state, self.on_drop = cfg, on_state, on_drop
        self.keys = Keys(cfg.run_id)
        k = cfg.agents_per_process
        self.blocks = host_blocks(cfg.ids, k) if k > 1 else None
        self.needed = blocks_of_rows(rows, k) if self.blocks is not None else []
        self._assembler = StateAssembler(cfg.run_id, cfg.ids, cfg.scenario.dim, rows) \
            if self.blocks is not None else None
        self._lock = threading.Lock()
        self.bytes = 0
        """Bytes of state messages received (the bench reports them per tick)."""
        self.states = 0
        """Whole states delivered."""

    def declare(self, session: Any) -> list[Any]:
        """The subscriber(s): one for the whole state, or one per needed block."""
        if self.blocks is None:
            return [session.declare_subscriber(self.keys.world_state, self._on_whole)]
        return [session.declare_subscriber(self.keys.world_state_block(b),
                                           functools.partial(self._on_block, b))
                for b in self.needed]

    def _on_whole(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        try:
            st = decode(payload, self.keys.run, State, dim=self.cfg.scenario.dim,
                        ids=self.cfg.ids)
        except WireError as exc:
            self.on_drop(str(sample.key_expr), exc)
            return
        self.bytes += len(payload)
        self.states += 1
        self.on_state(st)

    def _on_block(self, block: int, sample: Any) -> None:
        assert self.blocks is not None and self._assembler is not None
        payload = sample.payload.to_bytes()
        try:
            part = decode(payload, self.keys.run, State, dim=self.cfg.scenario.dim,
                          ids=self.blocks[block])
            with self._lock:
                self.bytes += len(payload)
                st = self._assembler.add(part)
                if st is not None:
                    self.states += 1
        except WireError as exc:
            self.on_drop(str(sample.key_expr), exc)
            return
        if st is not None:
            self.on_state(st)

    def stats(self) -> dict[str, Any]:
        """``state_blocks`` subscribed (None: the whole state) and bytes per state."""
        return {"state_blocks": None if self.blocks is None else self.needed,
                "state_bytes_per_tick": self.bytes / self.states if self.states else None}


class AgentNode:
    """One agent on a session.

    Parameters
    ----------
    local : LocalLaw
    cfg : AgentConfig
    session : zenoh.Session
    stop : threading.Event
        Set when this node should end (shared by the nodes of a process).
    ctl : AgentController, optional
        The agent's controller, when a host built it (default: its own).
    hosted : bool
        Other agents share the process: a crash stops this agent only.
    """

    def __init__(self, local: LocalLaw, cfg: AgentConfig, session: Any,
                 stop: threading.Event, ctl: AgentController | None = None,
                 hosted: bool = False) -> None:
        self.cfg, self.session, self.stop = cfg, session, stop
        self.keys = Keys(cfg.run_id)
        self.id = local.agent
        self.scen = cfg.scenario
        self.m = self.scen.dim
        self.ids = cfg.ids
        self.log = setup_logging(f"agent[{self.id}]")
        self.rlog = RateLimitedLog(self.log)
        self.drops = DropCounter()
        self._view: AgentView | None = None
        self.ctl = ctl if ctl is not None else AgentController(
            local, cfg.run_id, cfg.index_of,
            [f for f in self.scen.faults if f.agent == self.id], self.scen.run.max_age,
            cfg.law)
        self.hosted = hosted
        self.crashed = False
        self._newest: tuple[State, float] | None = None
        self.guard = TickGuard(self.scen.run.dt, cfg.mode, cfg.speed)
        self._lock = threading.RLock()
        spec = self.scen.agents[local.index]
        self.rate = spec.rate or self.scen.run.agent_rate  # Hz of simulation time
        self._decls: list[Any] = []
        self._pub: Any = None
        self._token: Any = None
        self.alive_key = self.keys.agent_alive(self.id)
        """Its liveliness token's key (a host puts a hosted agent's under its block)."""
        self._timer: threading.Thread | None = None
        self.feed: StateFeed | None = None
        self.world_seen = threading.Event()
        self.final_seen = threading.Event()

    # --- lifecycle ---------------------------------------------------------------------
    def start(self, own_subscribers: bool = True, publisher: bool = True,
              queryables: bool = True, timer: bool = True) -> None:
        """Declare subscribers, queryables and publisher, then the liveliness token.

        Parameters
        ----------
        own_subscribers : bool
            False when a host process delivers the world's state and control messages
            (and the world's liveliness) to several nodes from one subscriber each (see
            :func:`run`).
        publisher : bool
            False when the host publishes this agent's commands.
        queryables : bool
            False when the host answers this agent's info and inject queries (zenoh's
            Python binding gives every callback a thread of its own: 625 agents with two
            queryables each were 1,250 threads in one process).
        timer : bool
            Realtime: False when the host's one thread computes this agent at its rate.
        """
        s, k = self.session, self.keys
        if self.cfg.view is not None:
            view = self._view = self.cfg.view(self.id)
            self.ctl.view = lambda t, own, measured: view.agent_view(self.id, t, own, measured)

        cc = command_congestion(self.cfg.mode)
        if publisher:
            self._pub = s.declare_publisher(k.agent_cmd(self.id), express=True,
                                            congestion_control=cc)
        self.feed = StateFeed(self.cfg, self.ctl._rows, self.on_state, self.drop) \
            if own_subscribers else None
        subs = [*(self.feed.declare(s) if self.feed is not None else []),
                s.declare_subscriber(k.world_control, self._on_control),
                s.liveliness().declare_subscriber(k.world_alive, self._on_world_alive,
                                                  history=True)] if own_subscribers else []
        self._decls = [
            *subs,
            *([s.declare_queryable(k.agent_info(self.id), self._on_info),
               s.declare_queryable(k.agent_inject(self.id), self._on_inject)]
              if queryables else []),
        ]
        if self.cfg.mode == "realtime" and timer:
            self._timer = threading.Thread(target=self._tick_loop, name=f"agent-{self.id}",
                                           daemon=True)
            self._timer.start()
        self._token = s.liveliness().declare_token(self.alive_key)

    def crash(self, why: str) -> None:
        """A hosted agent's crash: it leaves (token first) and sends nothing more; the
        process and its other agents go on."""
        self.log.warning("%s: agent %d stops (its process goes on)", why, self.id)
        self.crashed = True
        self._leave()

    def _leave(self) -> None:
        """Undeclare the token first (the world sees us leave), then everything else."""
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for d in self._decls:
            d.undeclare()
        self._decls = []

    def close(self) -> None:
        """Undeclare everything (token first, so the world sees us leave)."""
        self._leave()
        if self._timer is not None:
            self._timer.join(timeout=1.0)
        if self._view is not None:
            self._view.close()
            self._view = None

    # --- control -------------------------------------------------------------------------
    def _step(self, newest: State, age: float) -> None:
        """One control step at the newest state's simulation time: publish its output."""
        if self.crashed:
            return
        try:
            out = self.ctl.step(newest, age)
        except CrashDue as exc:
            if self.hosted:
                self.crash(str(exc))
                return
            self.log.warning("%s: SIGKILL to this process", exc)
            os.kill(os.getpid(), signal.SIGKILL)
            return
        if isinstance(out, Command):
            self._pub.put(encode(out))
        elif isinstance(out, Garbage):
            self._pub.put(out.payload)
        elif self.ctl.skipped == "stale":
            self.warn_stale(age)

    def warn_stale(self, age: float) -> None:
        """Say (rate-limited) that a step's neighbour data was older than ``max_age``."""
        self.rlog.warning("stale", f"neighbour data {age:.3f} s old > max_age "
                                   f"{self.scen.run.max_age:g}")

    def drop(self, key: str, exc: WireError) -> None:
        """Count (and log, rate-limited) a malformed message from the world."""
        self.drops.add(key, "world", exc.reason)
        self.rlog.warning(f"drop:{exc.reason}", f"dropped message on {key}: {exc}")

    def admit(self, guard: TickGuard, st: State) -> bool:
        """Whether ``guard`` finds the state's tick plausible now; an implausible state is
        dropped, counted and logged (rate-limited) here."""
        why = guard.check(st.tick, st.t, time.monotonic())
        if why is None:
            return True
        self._implausible(self.keys.world_state, why,
                          f"tick {st.tick} at t={st.t:g} after tick {guard.tick}")
        return False

    def _implausible(self, key: str, why: str, text: str) -> None:
        self.drops.add(key, "world", why)
        self.rlog.warning(f"drop:{why}", f"dropped message on {key}: {why}: {text}")

    def on_state(self, st: State) -> None:
        """A valid state arrived: unless its tick is implausible (dropped and counted),
        keep what this agent sees; in lockstep, answer it."""
        with self._lock:
            if not self.admit(self.guard, st):
                return
            if st.final:
                self.final_seen.set()
            self.ctl.observe(st)
            if self.cfg.mode == "lockstep":
                if not st.final:
                    self._step(st, 0.0)
            elif self._newest is None or st.tick > self._newest[0].tick:
                self._newest = (st, time.monotonic())

    def _tick_loop(self) -> None:
        period = 1.0 / (self.rate * self.cfg.speed)
        nxt = time.monotonic()
        while not self.stop.is_set() and not self.crashed:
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
        with self._lock:
            why = self.guard.check_time(msg.t, time.monotonic())
        if why is not None:
            self._implausible(str(sample.key_expr), why, f"{msg.action} at t={msg.t:g}")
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
            self.world_seen.clear()
            wait = self.cfg.world_loss_timeout
            self.log.warning("the world disappeared; waiting up to %g s for it to return", wait)
            timer = threading.Timer(wait, self._world_gone)
            timer.daemon = True
            timer.start()

    def _world_gone(self) -> None:
        """``wait``: the world did not come back in time; leave."""
        if not self.world_seen.is_set() and not self.stop.is_set():
            self.log.warning("the world did not return within %g s; exiting",
                             self.cfg.world_loss_timeout)
            self.stop.set()

    def _on_info(self, query: Any) -> None:
        info = Info(self.keys.run, "agent", self.id, version=versions()["driftswarm"],
                    extra={"mode": self.cfg.mode, "rate_hz": self.rate,
                           "dropped": self.drops.as_list(), "dropped_total": self.drops.total,
                           "counts": dict(self.ctl.counts)}, **identity())
        query.reply(self.keys.agent_info(self.id), encode(info))

    def _on_inject(self, query: Any) -> None:
        """Apply a live fault and acknowledge it (or say why not)."""
        key = self.keys.agent_inject(self.id)
        with self._lock:
            now = self.ctl.now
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
            self.ctl.add(fault)
        text = f"injected: {fault.describe()}"
        self.log.info("%s", text)
        if self.stop.is_set():
            return
        self.session.put(self.keys.agent_events(self.id),
                         encode(Event(self.keys.run, f"agent/{self.id}", "fault", now, text,
                                      {**fault.to_dict(), "phase": "start", "live": True})))
        query.reply(key, encode(Ack(self.keys.run, now, True, text)))


class Host:
    """A process hosting several agents, computed as one (module docstring).

    One subscriber each for the world's state, control and liveliness; one
    :class:`~driftswarm.agents.core.TickGuard`; per agent an :class:`AgentNode` for its
    token, info and inject queryables (sharing the host's lock, guard and drop counter).
    Lockstep: every state is answered at once. Realtime: one thread serves every
    agent's own rate (:class:`~driftswarm.agents.core.Schedule`), each due agent
    computing from the newest state, and the due agents' commands leave as one batch
    (with their data age); no thread per agent.
    """

    def __init__(self, cfg: AgentConfig, laws: list[LocalLaw], session: Any,
                 stop: threading.Event) -> None:
        scen = cfg.scenario
        self.cfg, self.session, self.stop = cfg, session, stop
        self.keys = Keys(cfg.run_id)
        self.ctl = HostController(laws, cfg.run_id, cfg.index_of,
                                  list(scen.faults), scen.run.max_age, cfg.law)
        self.nodes = [AgentNode(law, cfg, session, stop, ctl=c, hosted=True)
                      for law, c in zip(laws, self.ctl.ctls, strict=True)]
        self.guard = TickGuard(scen.run.dt, cfg.mode, cfg.speed)
        self.lock = threading.RLock()
        first = self.nodes[0]
        self.drops = first.drops
        for node in self.nodes:
            node.guard, node._lock, node.drops = self.guard, self.lock, self.drops
        blocks = host_blocks(cfg.ids, cfg.agents_per_process)
        ids = tuple(cfg.agent_ids)
        self.host = blocks.index(ids) if ids in blocks else None
        """This process's block of the hosting layout (None: it sends per-agent commands)."""
        self.seq = 0
        self._by_inject = {self.keys.agent_inject(n.id): n for n in self.nodes}
        self.feed: StateFeed
        self._pub: Any = None
        self._agent_pubs: dict[int, Any] = {}
        self._decls: list[Any] = []
        self._newest: tuple[State, float] | None = None
        self._timer: threading.Thread | None = None

    def start(self) -> None:
        """Subscribers and publisher(s), then every agent's queryables and token."""

        versions()  # read once now, not by hundreds of info queries answered at once

        s, k = self.session, self.keys
        block = command_congestion(self.cfg.mode)
        if self.host is not None:
            self._pub = s.declare_publisher(k.host_cmd(self.host), express=True,
                                            congestion_control=block)
            self._decls.append(s.declare_queryable(k.host_info(self.host), self._on_info))
        else:
            self._agent_pubs = {n.id: s.declare_publisher(k.agent_cmd(n.id), express=True,
                                                          congestion_control=block)
                                for n in self.nodes}
        first = self.nodes[0]
        self.feed = StateFeed(self.cfg, self.ctl.rows, self._on_state, first.drop)
        self._decls += [*self.feed.declare(s),
                        s.declare_subscriber(k.world_control, first._on_control),
                        s.liveliness().declare_subscriber(k.world_alive,
                                                          first._on_world_alive, history=True),
                        s.declare_queryable(f"{k.prefix}/agent/*/info", self._on_agent_info),
                        s.declare_queryable(f"{k.prefix}/agent/*/inject", self._on_inject)]
        for node in self.nodes:
            if self.host is not None:  # one key per block: see the wire's key layout
                node.alive_key = k.host_alive(self.host, node.id)
            node.start(own_subscribers=False, publisher=False, queryables=False, timer=False)
        if self.cfg.mode == "realtime":
            self._timer = threading.Thread(target=self._tick_loop, name="host-agents",
                                           daemon=True)
            self._timer.start()

    def _tick_loop(self) -> None:
        """Realtime: every hosted agent at its own rate, served by this one thread."""
        speed = self.cfg.speed
        sched = Schedule(np.array([1.0 / (n.rate * speed) for n in self.nodes]),
                         time.monotonic())
        while not self.stop.is_set():
            with self.lock:
                now = time.monotonic()  # inside: no state arrives after it before the step
                sched.active = ~self.ctl.crashed
                due = sched.due(now)
                newest = self._newest
                if newest is not None and not newest[0].final and due.any():
                    st, arrived = newest
                    age = (now - arrived) * speed
                    self._send(st, self.ctl.step(st, age, due), age)
            left = sched.wake() - time.monotonic()
            if left > 0 and self.stop.wait(min(left, 1.0)):
                return

    def _on_agent_info(self, query: Any) -> None:
        """An info query on ``agent/<id>/info`` (or a wildcard): each hosted agent it
        names answers for itself."""
        import zenoh

        asked = zenoh.KeyExpr(str(query.key_expr))
        for node in self.nodes:
            if not node.crashed and asked.intersects(zenoh.KeyExpr(self.keys.agent_info(node.id))):
                node._on_info(query)

    def _on_inject(self, query: Any) -> None:
        """A live fault for one hosted agent (``agent/<id>/inject``; other agents' and
        wildcard queries are not this process's to answer)."""
        node = self._by_inject.get(str(query.key_expr))
        if node is not None and not node.crashed:
            node._on_inject(query)

    def close(self) -> None:
        for node in self.nodes:
            node.close()
        for d in self._decls:
            d.undeclare()
        self._decls = []
        if self._timer is not None:
            self._timer.join(timeout=1.0)

    def _on_info(self, query: Any) -> None:
        """The process's identity and its agents' counters, in one reply."""
        assert self.host is not None
        counts: dict[str, int] = {}
        for c in self.ctl.ctls:
            for key, val in c.counts.items():
                counts[key] = counts.get(key, 0) + val
        info = Info(self.keys.run, "host", None, version=versions()["driftswarm"],
                    extra={"mode": self.cfg.mode, "agents": list(self.cfg.agent_ids),
                           "crashed": self.ctl.ids[self.ctl.crashed].tolist(),
                           "dropped": self.drops.as_list(), "dropped_total": self.drops.total,
                           "counts": counts, **self.feed.stats()}, **identity())
        query.reply(self.keys.host_info(self.host), encode(info))

    def _on_state(self, st: State) -> None:
        first = self.nodes[0]
        with self.lock:
            if not first.admit(self.guard, st):
                return
            if st.final:
                first.final_seen.set()
            self.ctl.observe(st)
            if self.cfg.mode != "lockstep":
                if self._newest is None or st.tick > self._newest[0].tick:
                    self._newest = (st, time.monotonic())
            elif not st.final:
                self._send(st, self.ctl.step(st, 0.0))

    def _send(self, st: State, out: HostStep, age: float = 0.0) -> None:
        """Publish one step's commands (computed from ``st``, data ``age`` old, sim s): one
        batch, or one command per agent."""
        max_age = self.cfg.scenario.run.max_age
        if max_age is not None and age > max_age:
            self.nodes[0].warn_stale(age)
        for node in self.nodes:
            if node.id in out.crashed:
                node.crash(f"crash fault at t={st.t:.3f}")
        for aid, payload in out.garbage:
            self.session.put(self.keys.agent_cmd(aid), payload)
        ids = self.ctl.ids[out.rows]
        if self.host is not None:
            self.seq += 1
            k = len(ids)
            if k:
                self._pub.put(encode(Batch(self.keys.run, self.host, st.t, ids,
                                           np.full(k, st.tick, dtype=np.int64),
                                           np.full(k, st.t), out.u, np.full(k, age),
                                           self.seq)))
            return
        for aid, u in zip(ids.tolist(), out.u, strict=True):
            self.seq += 1
            self._agent_pubs[aid].put(encode(Command(self.keys.run, aid, st.tick, st.t, u,
                                                     age, self.seq)))


def run(cfg: AgentConfig, session: Any, stop: threading.Event) -> int:
    """Host the configured agents on ``session`` until stopped: one agent as an
    :class:`AgentNode`, several as one :class:`Host`."""
    laws = local_laws(build_model(cfg.scenario), list(cfg.ids))
    hosted_laws = [laws[cfg.index_of[aid]] for aid in cfg.agent_ids]
    if len(hosted_laws) > 1:
        host = Host(cfg, hosted_laws, session, stop)
        try:
            host.start()
            stop.wait()
        finally:
            host.close()
        return 0
    node = AgentNode(hosted_laws[0], cfg, session, stop)
    try:
        node.start()
        stop.wait()
    finally:
        node.close()
    return 0
