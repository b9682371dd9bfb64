"""The agent process: its agents' controllers on the bus, one or many, by one path.

A :class:`Host` holds the agents of one process (one, usually; a block of the hosting
layout with ``--agents-per-process``). It subscribes once to the world's state, hands
each one to its agents' pure controllers
(:class:`~driftswarm.agents.core.HostController`: each agent's own sensor ``D_i``, control
law and faults) and publishes what comes back under their own keys. Each agent keeps its
own presence (:class:`HostedAgent`: liveliness token, info and inject answers). The
agents know nothing of the others beyond what arrives on the bus.

- lockstep: answer every state (tick k) with the commands for tick k;
- realtime: one thread serves every agent at its own rate
  (:class:`~driftswarm.agents.core.Schedule`), each due agent computing from the newest
  state and reporting how old it is (``age``, simulation seconds); data older than
  ``run.max_age`` counts as missing: no command is sent, and it is counted.

An agent alone in its process sends :class:`~driftswarm.schema.messages.Command` on
``agent/<id>/cmd``, keeps its token on ``agent/<id>/alive`` and answers on its own
``agent/<id>/info`` and ``/inject``; a block of several sends one
:class:`~driftswarm.schema.messages.Batch` per step on ``host/<h>/cmd``, keeps the tokens
under ``host/<h>/alive/`` and answers on ``agent/*/info`` and ``agent/*/inject`` (what
the run's access control allows each: :mod:`driftswarm.deploy.access`). A crash fault
kills an agent alone in its process with SIGKILL; in a block, that agent leaves and the
others go on.

Faults come from the scenario's ``[[faults]]`` and from live ``driftswarm inject``
requests, which are acknowledged and announced as events.

Whoever publishes on the world's keys, a state whose tick the world could not have
reached yet, or whose time is not ``tick * dt``, and a control message from beyond
that time, are dropped and counted (:class:`~driftswarm.agents.core.TickGuard`; reasons
``tick-jump``, ``time-mismatch``, ``time-jump`` under source ``world`` in the counters
the info query reports as ``dropped``); they never become the agent's clock. So are
replays: a state (or a state block) not newer than the last one taken, a control
message whose ``seq`` is not above the last one taken (reason ``replay``, source
``world``), and an injection request whose nonce was seen before (``replay``, source
``inject``; :class:`~driftswarm.agents.core.InjectCheck`, which also refuses a fault
starting after the run's end, in the acknowledgement).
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
    HostController,
    HostStep,
    InjectCheck,
    InjectRefused,
    Schedule,
    TickGuard,
)
from driftswarm.runtime.proc import RateLimitedLog, identity, setup_logging, versions
from driftswarm.runtime.world_loss import WorldLoss
from driftswarm.schema.assembly import StateAssembler
from driftswarm.schema.codec import DropCounter, decode, encode
from driftswarm.schema.keys import Keys, blocks_of_rows, host_blocks
from driftswarm.schema.messages import Ack, Batch, Control, Event, Info, Inject, State, WireError
from driftswarm.schema.scenario import Scenario
from driftswarm.theory.local import ControlLaw, LocalLaw, displacement_consensus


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
    laws : tuple of LocalLaw
        Their laws, in ``agent_ids`` order (built for them alone:
        :func:`~driftswarm.theory.local.laws_for`).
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
    laws: tuple[LocalLaw, ...]
    run_id: str
    mode: str = "lockstep"
    speed: float = 1.0
    on_world_loss: str = "exit"
    world_loss_timeout: float = 30.0
    law: ControlLaw = field(default=displacement_consensus)
    view: Callable[[int], AgentView] | None = None
    agents_per_process: int = 1

    def __post_init__(self) -> None:
        if tuple(law.agent for law in self.laws) != tuple(self.agent_ids):
            raise ValueError("laws must be the hosted agents' own, in agent_ids order")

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
        self._rows = rows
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

    def restart(self) -> None:
        """Forget the blocks put together so far (a new world's ticks start over)."""
        with self._lock:
            if self._assembler is not None:
                self._assembler = StateAssembler(self.cfg.run_id, self.cfg.ids,
                                                 self.cfg.scenario.dim, self._rows)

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


class HostedAgent:
    """One hosted agent's own presence on the bus: its liveliness token, its rate, and
    its answers to info and inject queries (the :class:`Host` holds the subscribers,
    publishers and the lock).

    Parameters
    ----------
    host : Host
    ctl : AgentController
        The agent's controller (one of the host's :class:`HostController`).
    alive_key : str
        Its liveliness token's key.
    """

    def __init__(self, host: Host, ctl: AgentController, alive_key: str) -> None:
        self.host, self.ctl, self.alive_key = host, ctl, alive_key
        self.id = ctl.id
        scen = host.cfg.scenario
        spec = scen.agents[scen.index_of(self.id)]
        self.rate = spec.rate or scen.run.agent_rate  # Hz of simulation time
        self.log = setup_logging(f"agent[{self.id}]")
        self.crashed = False
        self.injects = InjectCheck(scen, scen.run.duration)
        self._token: Any = None
        self._view: AgentView | None = None

    def start(self) -> None:
        """Open its view (if the run logs agents' views), then declare its token."""
        cfg = self.host.cfg
        if cfg.view is not None:
            view = self._view = cfg.view(self.id)
            self.ctl.view = lambda t, own, measured: view.agent_view(self.id, t, own, measured)
        self._token = self.host.session.liveliness().declare_token(self.alive_key)

    def leave(self, why: str | None = None) -> None:
        """Undeclare its token (the world sees it leave); with ``why``, it crashed: it
        sends nothing more, and the process's other agents go on."""
        if why is not None:
            self.log.warning("%s: agent %d stops (its process goes on)", why, self.id)
            self.crashed = True
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def close(self) -> None:
        self.leave()
        if self._view is not None:
            self._view.close()
            self._view = None

    def on_info(self, query: Any) -> None:
        host = self.host
        info = Info(host.keys.run, "agent", self.id, version=versions()["driftswarm"],
                    extra={"mode": host.cfg.mode, "rate_hz": self.rate,
                           "dropped": host.drops.as_list(), "dropped_total": host.drops.total,
                           "counts": dict(self.ctl.counts)}, **identity())
        query.reply(host.keys.agent_info(self.id), encode(info))

    def on_inject(self, query: Any) -> None:
        """Apply a live fault and acknowledge it (or say why not, in the ack: a malformed
        or replayed request is also counted)."""
        host = self.host
        keys = host.keys
        key = keys.agent_inject(self.id)
        with host.lock:
            now = self.ctl.now
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            req = decode(payload, keys.run, Inject)
            with host.lock:
                fault = self.injects.check(req, self.id, now)
        except (WireError, InjectRefused) as exc:
            if isinstance(exc, WireError) or exc.reason in ("replay", "budget"):
                host.drops.add(key, "inject", exc.reason)
            query.reply(key, encode(Ack(keys.run, now, False, str(exc))))
            return
        text = f"injected: {fault.describe()}"
        # taken, announced and acknowledged under the lock that every step holds: no step
        # acts on the fault (a crash kills this process) before its answer is out, so
        # inject never asks again for a fault the agent took (a restarted process would
        # not know the request's nonce and take it a second time)
        with host.lock:
            self.ctl.add(fault)
            self.log.info("%s", text)
            if host.stop.is_set():
                return
            host.session.put(keys.agent_events(self.id),
                             encode(Event(keys.run, f"agent/{self.id}", "fault", now, text,
                                          {**fault.to_dict(), "phase": "start", "live": True})))
            query.reply(key, encode(Ack(keys.run, now, True, text)))
            host.acked_at = time.monotonic()


ACK_FLUSH_S = 0.05
"""A process that kills itself for a crash fault waits until this long (s) after its last
acknowledged live fault: ``query.reply`` only queues the ack, which a SIGKILL right after
can lose (inject would then ask again, and a restarted process take the fault twice)."""


class Host:
    """The agents of one process on a session (module docstring): one subscriber each
    for the world's state, control and liveliness, one
    :class:`~driftswarm.agents.core.TickGuard`, one lock, one drop counter; per agent a
    :class:`HostedAgent`.

    Parameters
    ----------
    cfg : AgentConfig
    laws : list of LocalLaw
        The hosted agents' laws, in ``cfg.agent_ids`` order.
    session : zenoh.Session
    stop : threading.Event
        Set when the process should end.
    """

    def __init__(self, cfg: AgentConfig, laws: list[LocalLaw], session: Any,
                 stop: threading.Event) -> None:
        scen = cfg.scenario
        self.cfg, self.session, self.stop = cfg, session, stop
        self.keys = Keys(cfg.run_id)
        self.ctl = HostController(laws, cfg.run_id, cfg.index_of,
                                  list(scen.faults), scen.run.max_age, cfg.law)
        self.guard = TickGuard(scen.run.dt, cfg.mode, cfg.speed)
        self.lock = threading.RLock()
        self.drops = DropCounter()
        self.log = setup_logging(f"agent[{laws[0].agent}]" if len(laws) == 1
                                 else f"host[{laws[0].agent}..{laws[-1].agent}]")
        self.rlog = RateLimitedLog(self.log)
        ids = tuple(cfg.agent_ids)
        blocks = host_blocks(cfg.ids, cfg.agents_per_process)
        self.host = blocks.index(ids) if cfg.agents_per_process > 1 and ids in blocks else None
        """This process's block of the hosting layout (None: it sends per-agent commands)."""
        self.agents = [HostedAgent(self, c, self.keys.agent_alive(c.id) if self.host is None
                                   else self.keys.host_alive(self.host, c.id))
                       for c in self.ctl.ctls]
        self._by_inject = {self.keys.agent_inject(a.id): a for a in self.agents}
        self.seq = 0
        """Batches sent (a batch's ``seq``; a command carries its agent's own counter)."""
        self.feed = StateFeed(cfg, self.ctl.rows, self._on_state, self.drop)
        self.world_loss = WorldLoss(cfg.world_loss_timeout)
        self.final_seen = threading.Event()
        self._pub: Any = None
        self._agent_pubs: dict[int, Any] = {}
        self._decls: list[Any] = []
        self._newest: tuple[State, float] | None = None
        self._timer: threading.Thread | None = None
        self.acked_at = -float("inf")
        """Monotonic time of the last live fault acknowledged (a crash waits for its ack
        to leave: :data:`ACK_FLUSH_S`)."""

    # --- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        """Publisher(s), subscribers and queryables, then every agent's token."""
        versions()  # read once now, not by hundreds of info queries answered at once
        s, k = self.session, self.keys
        cc = command_congestion(self.cfg.mode)
        if self.host is not None:
            self._pub = s.declare_publisher(k.host_cmd(self.host), express=True,
                                            congestion_control=cc)
            self._decls.append(s.declare_queryable(k.host_info(self.host), self._on_info))
        else:
            self._agent_pubs = {a.id: s.declare_publisher(k.agent_cmd(a.id), express=True,
                                                          congestion_control=cc)
                                for a in self.agents}
        # one agent answers on its own keys; a block on the wildcards its grant allows
        # (zenoh's Python binding gives every queryable callback a thread of its own)
        single = len(self.agents) == 1
        info_keys = [k.agent_info(self.agents[0].id)] if single else [f"{k.prefix}/agent/*/info"]
        inject_keys = [k.agent_inject(self.agents[0].id)] if single \
            else [f"{k.prefix}/agent/*/inject"]
        self._decls += [*self.feed.declare(s),
                        s.declare_subscriber(k.world_control, self._on_control),
                        s.liveliness().declare_subscriber(k.world_alive, self._on_world_alive,
                                                          history=True),
                        *(s.declare_queryable(q, self._on_agent_info) for q in info_keys),
                        *(s.declare_queryable(q, self._on_inject) for q in inject_keys)]
        if self.cfg.mode == "realtime":
            self._timer = threading.Thread(target=self._tick_loop, name="host-agents",
                                           daemon=True)
            self._timer.start()
        for agent in self.agents:
            agent.start()

    def close(self) -> None:
        """Every agent's token first (the world sees them leave), then everything else."""
        for agent in self.agents:
            agent.close()
        for d in self._decls:
            d.undeclare()
        self._decls = []
        if self._timer is not None:
            self._timer.join(timeout=1.0)

    # --- control -------------------------------------------------------------------------
    def _on_state(self, st: State) -> None:
        """A valid state arrived: unless its tick is implausible (dropped and counted),
        keep what the agents see; in lockstep, answer it."""
        with self.lock:
            if not self.admit(st):
                return
            if st.final:
                self.final_seen.set()
            self.ctl.observe(st)
            if self.cfg.mode != "lockstep":
                self._newest = (st, time.monotonic())  # admitted: newer than any before
            elif not st.final:
                self._send(st, self.ctl.step(st, 0.0))

    def _tick_loop(self) -> None:
        """Realtime: every hosted agent at its own rate, served by this one thread."""
        speed = self.cfg.speed
        sched = Schedule(np.array([1.0 / (a.rate * speed) for a in self.agents]),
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

    def _send(self, st: State, out: HostStep, age: float = 0.0) -> None:
        """Publish one step's commands (computed from ``st``, data ``age`` old, sim s): one
        batch, or one command per agent. An agent alone in its process that reached its
        crash fault is killed with the process."""
        max_age = self.ctl.max_age
        if max_age is not None and age > max_age:
            self.warn_stale(age)
        for agent in self.agents if out.crashed else ():
            if agent.id in out.crashed:
                why = f"crash fault at t={st.t:.3f}"
                if len(self.agents) == 1:
                    self.log.warning("%s: SIGKILL to this process", why)
                    # an ack is queued, not sent, when reply() returns: let it leave
                    time.sleep(max(0.0, self.acked_at + ACK_FLUSH_S - time.monotonic()))
                    os.kill(os.getpid(), signal.SIGKILL)
                    return
                agent.leave(why)
        for aid, payload in out.garbage:
            pub = self._agent_pubs.get(aid)
            if pub is not None:
                pub.put(payload)
            else:
                self.session.put(self.keys.agent_cmd(aid), payload)
        if self.host is not None:
            self.seq += 1
            ids = self.ctl.ids[out.rows]
            k = len(ids)
            if k:
                self._pub.put(encode(Batch(self.keys.run, self.host, st.t, ids,
                                           np.full(k, st.tick, dtype=np.int64),
                                           np.full(k, st.t), out.u, np.full(k, age),
                                           self.seq)))
            return
        # per agent: as each agent's controller made it, or numbered by that controller
        # from the product's row (either way the agent's own seq)
        ctls = self.ctl.ctls
        commands = out.commands if out.commands is not None else [
            ctls[h].command(st, u, age) for h, u in zip(out.rows.tolist(), out.u, strict=True)]
        for cmd in commands:
            self._agent_pubs[cmd.agent].put(encode(cmd))

    def warn_stale(self, age: float) -> None:
        """Say (rate-limited) that a step's neighbour data was older than ``max_age``."""
        self.rlog.warning("stale", f"neighbour data {age:.3f} s old > max_age "
                                   f"{self.cfg.scenario.run.max_age:g}")

    def drop(self, key: str, exc: WireError) -> None:
        """Count (and log, rate-limited) a malformed message from the world."""
        self.drops.add(key, "world", exc.reason)
        self.rlog.warning(f"drop:{exc.reason}", f"dropped message on {key}: {exc}")

    def admit(self, st: State) -> bool:
        """Whether the guard finds the state's tick plausible now; an implausible state
        is dropped, counted and logged (rate-limited) here."""
        why = self.guard.check(st.tick, st.t, time.monotonic())
        if why is None:
            return True
        self._implausible(self.keys.world_state, why,
                          f"tick {st.tick} at t={st.t:g} after tick {self.guard.tick}")
        return False

    def _implausible(self, key: str, why: str, text: str) -> None:
        self.drops.add(key, "world", why)
        self.rlog.warning(f"drop:{why}", f"dropped message on {key}: {why}: {text}")

    # --- control plane -----------------------------------------------------------------
    def _on_control(self, sample: Any) -> None:
        try:
            msg = decode(sample.payload.to_bytes(), self.keys.run, Control)
        except WireError as exc:
            self.drops.add(str(sample.key_expr), "world", exc.reason)
            return
        with self.lock:
            why = self.guard.check_control(msg.seq, msg.t, time.monotonic())
        if why is not None:
            self._implausible(str(sample.key_expr), why, f"{msg.action} at t={msg.t:g}")
            return
        if msg.action == "stop":
            self.log.debug("world stopped the run (%s)", msg.reason)
            self.stop.set()

    def _on_world_alive(self, sample: Any) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.PUT:
            self.world_came()
            self.world_loss.back()
        elif self.stop.is_set() or self.final_seen.is_set():
            self.stop.set()
        elif self.cfg.on_world_loss == "exit":
            self.log.warning("the world disappeared; exiting")
            self.stop.set()
        else:
            since = self.world_loss.lost(time.monotonic())
            wait = self.world_loss.timeout
            self.log.warning("the world disappeared; waiting up to %g s for it to return", wait)
            timer = threading.Timer(wait, self._world_gone, args=(since,))
            timer.daemon = True
            timer.start()

    def world_came(self) -> None:
        """The world's token appeared: a world (the first, or one that replaces a lost one)
        numbers its ticks and controls from the start, so what was taken of any world
        before is forgotten (the guard's anchor, the newest state, the blocks put
        together)."""
        with self.lock:
            self.guard = TickGuard(self.cfg.scenario.run.dt, self.cfg.mode, self.cfg.speed)
            self._newest = None
            self.feed.restart()

    def _world_gone(self, since: float) -> None:
        """``wait``: the loss that began at ``since`` lasted the timeout; leave (a world
        that came back, or was lost again since, is not this loss)."""
        if self.world_loss.goes_on(since) and not self.stop.is_set():
            self.log.warning("the world did not return within %g s; exiting",
                             self.world_loss.timeout)
            self.stop.set()

    def _on_agent_info(self, query: Any) -> None:
        """An info query on ``agent/<id>/info`` (or a wildcard): each hosted agent it
        names answers for itself."""
        import zenoh

        asked = zenoh.KeyExpr(str(query.key_expr))
        for agent in self.agents:
            if not agent.crashed and asked.intersects(zenoh.KeyExpr(self.keys.agent_info(agent.id))):
                agent.on_info(query)

    def _on_inject(self, query: Any) -> None:
        """A live fault for one hosted agent (``agent/<id>/inject``; other agents' and
        wildcard queries are not this process's to answer)."""
        agent = self._by_inject.get(str(query.key_expr))
        if agent is not None and not agent.crashed:
            agent.on_inject(query)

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


def run(cfg: AgentConfig, session: Any, stop: threading.Event) -> int:
    """Host the configured agents on ``session`` until stopped."""
    host = Host(cfg, list(cfg.laws), session, stop)
    try:
        host.start()
        stop.wait()
    finally:
        host.close()
    return 0
