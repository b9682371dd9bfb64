"""What the world takes from the bus: every sample recorded, checked and counted.

The world's subscriber hands every sample of the run to :meth:`Ingest.on_any`, its
liveliness subscribers every token to :meth:`Ingest.on_alive`. Nothing that fails a
check is used; it is dropped and counted in meta.json's ``malformed`` per key, source
and reason, and no exception leaves a callback (one that would is counted as
``internal``).

Content is bound to the key it arrived on (the router's access control binds the key
to an identity):

- a command on ``agent/<a>/cmd`` must name agent ``a``; a batch on ``host/<h>/cmd``
  host ``h`` and rows of block ``h``'s agents only (``source``, ``not-owned``);
- an event on ``agent/<a>/events`` must say ``source = "agent/<a>"``, name no other
  agent in ``data.agent``, and, if it is a fault, be a fault of agent ``a`` that the
  scenario would accept (:func:`~driftswarm.schema.fault_kinds.parse_fault`; a live
  body fault may only tighten its body, :func:`~driftswarm.schema.fault_kinds.live_loosening`); one that
  claims to be the world or another agent is dropped (``source``) and recorded only as
  foreign, so :func:`~driftswarm.runtime.run_data.load_run` and the viewer never take it;
- anything on the world's own keys came from someone else (the world's own samples never
  loop back): recorded as foreign, counted.

No replays (:class:`~driftswarm.world.core.Inbox`): a lockstep command counts only for
the tick the world is on, once; a realtime one only if newer than the agent's last.

Budgets (:mod:`driftswarm.world.budget`): each identity's commands, batches and events
are capped in size and rate; what is dropped is recorded cut to
:data:`~driftswarm.runtime.recorder.OUTSIDE_BYTES` bytes, at most
:data:`~driftswarm.world.budget.DROPS_RECORDED` per identity.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from driftswarm.runtime.proc import RateLimitedLog
from driftswarm.runtime.recorder import ORIGIN_DROPPED, ORIGIN_FOREIGN, ORIGIN_OUTSIDE, Recorder
from driftswarm.schema.codec import DropCounter, decode, decode_batch
from driftswarm.schema.fault_kinds import FAULT_KINDS, Rule, live_loosening, parse_fault
from driftswarm.schema.keys import KeyRouter, Keys
from driftswarm.schema.messages import Command, Control, Event, State, WireError
from driftswarm.schema.scenario import Scenario, ScenarioError
from driftswarm.world.budget import BUDGETS, DROPS_RECORDED, EVENTS_KEPT, Buckets
from driftswarm.world.core import Inbox
from driftswarm.world.crashes import CrashLedger

WORLD_KEYS = {"state": State, "control": Control, "world-events": Event}
"""Route kind → message class of the world's own keys (validated when others use them)."""
LIVE_PHASES = ("start", "end")
"""Phases of an agent's live-fault event."""

Announce = Callable[[str, str, dict[str, Any]], None]
"""``announce(kind, text, data)``: publish a world event."""


class Ingest:
    """The world's callbacks and what they check (module docstring).

    Parameters
    ----------
    scen : Scenario
    keys : Keys
    blocks : list of tuple of int
        The agents of each hosting process.
    inbox : Inbox
        Where valid commands and liveliness go.
    crashes : CrashLedger
        Scheduled crashes and downs (restarts follow them).
    recorder : Recorder
    log : logging.Logger
    announce : callable
        Publishes a world event (joins and leaves).
    duration : float
        The run's duration (s): a live fault must start within it.
    """

    def __init__(self, scen: Scenario, keys: Keys, blocks: list[tuple[int, ...]],
                 inbox: Inbox, crashes: CrashLedger, recorder: Recorder, log: Any,
                 announce: Announce, duration: float, join_events_max: int) -> None:
        self.scen, self.keys, self.blocks = scen, keys, blocks
        self.ids = tuple(scen.ids)
        self.id_set = frozenset(self.ids)
        self.m, self.n = scen.dim, scen.n
        self.router = KeyRouter(keys, self.ids)
        self.inbox, self.crashes, self.recorder = inbox, crashes, recorder
        self.log, self.rlog = log, RateLimitedLog(log)
        self.announce = announce
        self.duration = duration
        self.join_events_max = join_events_max
        self.drops = DropCounter()
        self.buckets = Buckets()
        self.owned = [np.array(b, dtype=np.int64) for b in blocks]
        self.state_blocks = blocks if any(len(b) > 1 for b in blocks) else None
        self.events: list[dict[str, Any]] = []
        """Every event of the run (the world's and the agents' accepted ones)."""
        self._events_of: Counter[int] = Counter()
        self._recorded_drops: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.started = False
        """The startup wait is over (joins are announced one by one from then on)."""
        self.bodies: Any = None
        """The world's :class:`~driftswarm.world.dynamics.BodyDynamics` (None without
        bodies): a live body fault an agent announces is handed to it."""

    # --- samples -----------------------------------------------------------------------
    def on_any(self, sample: Any) -> None:
        """Every sample of the run (a zenoh sample): :meth:`take`; one larger than any
        message of the run could be is dropped before its bytes are copied."""
        key = str(sample.key_expr)
        try:
            zbytes = sample.payload
            size = len(zbytes)
            if size > self.sample_cap:
                self._too_big(key, size)
                return
            payload = zbytes.to_bytes()
        except Exception:  # a payload zenoh cannot hand over: nothing to record
            self.drops.add(key, "?", "internal")
            return
        self.take(key, payload)

    @functools.cached_property
    def sample_cap(self) -> int:
        """The largest sample of this run's layout (bytes): a batch of the largest block,
        a state of every agent, or the largest single message (the layout is fixed for
        the run: computed once)."""
        rows = max((len(b) for b in self.blocks), default=1)
        return max(BUDGETS["batch"].cap(rows), BUDGETS["event"].cap(),
                   BUDGETS["cmd"].cap(), 1024 + 8 * (self.m + 2) * self.n)

    def _too_big(self, key: str, size: int) -> None:
        """A sample too big for any message of the run: counted as ``oversize`` against
        the identity its key names; what is recorded of it is nothing but its key."""
        _kind, _agent, src = self.router.route(key)
        self._refuse(key, src, b"", WireError("oversize", f"{size} bytes"))

    def take(self, key: str, payload: bytes) -> None:
        """One sample of the run: checked, recorded, commands taken (module docstring)."""
        try:
            self._route(key, payload)
        except Exception as exc:  # a bug must not cost the callback: counted, said
            self._drop(key, "?", WireError("internal", f"{type(exc).__name__}: {exc}"))

    def _route(self, key: str, payload: bytes) -> None:
        kind, agent, src = self.router.route(key)
        if kind in ("cmd", "agent-events", "agent-other") and agent not in self.id_set:
            self.recorder.write(key, payload, origin=ORIGIN_OUTSIDE)
            self._drop(key, src, WireError("unknown-agent", f"no agent {src!r}"))
        elif kind == "cmd":
            assert agent is not None
            self._on_cmd(key, agent, payload)
        elif kind == "batch":
            assert agent is not None  # the host index
            if agent >= len(self.blocks):
                self.recorder.write(key, payload, origin=ORIGIN_OUTSIDE)
                self._drop(key, src, WireError("unknown-host", f"no hosting process {agent}"))
            else:
                self._on_batch(key, agent, src, payload)
        elif kind == "agent-events":
            assert agent is not None
            self._on_agent_event(key, agent, payload)
        elif kind == "state-block":
            self.recorder.write(key, payload, origin=ORIGIN_FOREIGN)
            blocks = self.state_blocks or []
            if agent is not None and agent < len(blocks):
                self._check(key, src, payload, State, tuple(blocks[agent]))
            else:
                self._drop(key, src, WireError("unknown-key", key))
        elif kind in WORLD_KEYS:
            # the world's own samples never loop back: this one is someone else's
            self.recorder.write(key, payload, origin=ORIGIN_FOREIGN)
            self._check(key, src, payload, WORLD_KEYS[kind])
        else:
            self.recorder.write(key, payload, origin=ORIGIN_OUTSIDE)
            self._drop(key, src, WireError("unknown-key", key))

    def _refuse(self, key: str, src: str, payload: bytes, exc: WireError,
                origin: str = ORIGIN_DROPPED) -> None:
        """Drop a sample of an identity's own key: counted; recorded cut, a bounded
        number of times per identity."""
        with self._lock:
            self._recorded_drops[src] += 1
            keep = self._recorded_drops[src] <= DROPS_RECORDED
        if keep:
            self.recorder.write(key, payload, origin=origin)
        self._drop(key, src, exc)

    def _on_cmd(self, key: str, src: int, payload: bytes) -> None:
        over = self.buckets.charge(f"agent/{src}", "cmd", len(payload))
        if over is not None:
            self._refuse(key, str(src), payload, WireError(over, f"{len(payload)} bytes"))
            return
        try:
            # the key's agent is a scenario id (checked by the caller) and must be the sender
            cmd = decode(payload, self.keys.run, Command, dim=self.m)
            if cmd.agent != src:
                raise WireError("source", f"agent {cmd.agent} published under {src}")
        except WireError as exc:
            self._refuse(key, str(src), payload, exc)
            return
        why = self.inbox.command(cmd)
        if why is not None:
            self._refuse(key, str(src), payload,
                         WireError(why, f"tick {cmd.tick}, seq {cmd.seq}"))
            return
        self.recorder.write(key, payload)

    def _on_batch(self, key: str, host: int, src: str, payload: bytes) -> None:
        """A hosting process's batch: its good rows go to the inbox at once; rows of
        agents it does not host, and otherwise bad rows, are dropped and counted."""
        over = self.buckets.charge(src, "batch", len(payload), rows=len(self.blocks[host]))
        if over is not None:
            self._refuse(key, src, payload, WireError(over, f"{len(payload)} bytes"))
            return
        try:
            batch, dropped = decode_batch(payload, self.keys.run, dim=self.m,
                                          owned=self.owned[host], dt=self.scen.run.dt)
            if batch.host != host:
                raise WireError("source", f"batch of host {batch.host} published under {host}")
        except WireError as exc:
            self._refuse(key, src, payload, exc)
            return
        late = self.inbox.batch(batch)
        if len(batch) and sum(late.values()) >= len(batch):  # nothing of it was taken
            self._refuse(key, src, payload, WireError(next(iter(late)), "every row"))
            return
        self.recorder.write(key, payload)
        for reason, count in (dropped + Counter(late)).items():
            self.drops.add(key, src, reason, count)
            self.rlog.warning(f"drop:{key}:{reason}", f"dropped {count} row(s) of a batch on "
                                                      f"{key}: {reason}")

    def _on_agent_event(self, key: str, src: int, payload: bytes) -> None:
        """An agent's event: about itself only; a live fault is checked as the scenario
        would check it, and a live crash with ``restart_after`` is expected."""
        who = str(src)
        over = self.buckets.charge(f"agent/{src}", "event", len(payload))
        if over is not None:
            self._refuse(key, who, payload, WireError(over, f"{len(payload)} bytes"))
            return
        try:
            ev = decode(payload, self.keys.run, Event)
            fault = self._agent_event_fault(ev, src)
        except WireError as exc:
            origin = ORIGIN_FOREIGN if exc.reason == "source" else ORIGIN_DROPPED
            self._refuse(key, who, payload, exc, origin)
            return
        with self._lock:
            self._events_of[src] += 1
            keep = self._events_of[src] <= EVENTS_KEPT
        if not keep:
            self._refuse(key, who, payload, WireError("budget", "events kept"))
            return
        self.recorder.write(key, payload)
        if fault is None:
            return
        self.events.append({"t": ev.t, "kind": "fault", "text": ev.text[:200],
                            **fault.to_dict(), "phase": ev.data["phase"], "live": True})
        if fault.info.rule is Rule.DOWN and fault.restart_after is not None \
                and ev.data["phase"] == "start":
            self.crashes.expect(src, fault.at, fault.restart_after)
        if self.bodies is not None and ev.data["phase"] == "start":
            self.bodies.add(self.scen.index_of(src), fault)  # saturation, gain; else no-op

    def _agent_event_fault(self, ev: Event, src: int) -> Any:
        """The fault an agent's event announces (None if it is not a fault), or a
        WireError: ``source`` if it claims another identity, ``schema`` if a field is
        not what the scenario accepts."""
        if ev.source != f"agent/{src}":
            raise WireError("source", f"source {ev.source[:40]!r} on agent {src}'s key")
        d = ev.data
        if "agent" in d and (type(d["agent"]) is not int or d["agent"] != src):
            raise WireError("source", f"data.agent {str(d['agent'])[:40]!r} on agent "
                                      f"{src}'s key")
        if ev.kind != "fault":
            return None
        if d.get("phase") not in LIVE_PHASES or d.get("live") is not True:
            raise WireError("schema", "a live fault event needs phase start|end and live")
        raw = {k: v for k, v in d.items() if k not in ("phase", "live")}
        if FAULT_KINDS.get(str(raw.get("kind"))) is None:
            raise WireError("schema", "unknown fault kind")
        try:
            fault = parse_fault(raw, self.scen, source="event", fld="data")
        except (ScenarioError, TypeError, ValueError, OverflowError) as exc:
            raise WireError("schema", str(exc)[:200]) from None
        if not (math.isfinite(fault.at) and 0.0 <= fault.at <= self.duration):
            raise WireError("schema", f"data.at {fault.at!r} outside the run")
        why = live_loosening(fault, self.scen)
        if why is not None:
            raise WireError("schema", why)
        return fault

    def _check(self, key: str, src: str, payload: bytes, cls: Any,
               ids: tuple[int, ...] | None = None) -> None:
        """A sample on one of the world's keys from another session: counted once, by
        the decode's reason, or as ``foreign`` when it decodes."""
        try:
            decode(payload, self.keys.run, cls, dim=self.m, ids=ids or self.ids)
        except WireError as exc:
            self._drop(key, src, exc)
            return
        self._drop(key, src, WireError(ORIGIN_FOREIGN, "a valid message on the world's key "
                                                       "from another session"))

    def _drop(self, key: str, src: str, exc: WireError) -> None:
        self.drops.add(key, src, exc.reason)
        self.rlog.warning(f"drop:{key}:{exc.reason}", f"dropped message on {key}: {exc}")

    # --- liveliness ----------------------------------------------------------------------
    def on_alive(self, key: str, up: bool) -> None:
        """An agent's liveliness token appeared (``up``) or went."""
        try:
            self._alive(key, up)
        except Exception as exc:
            self._drop(key, "?", WireError("internal", repr(exc)[:200]))

    def _alive(self, key: str, up: bool) -> None:
        found = self.keys.alive_of(key)
        if found is None or found[0] not in self.id_set:
            return
        agent, host = found
        if host is not None and (host >= len(self.blocks) or agent not in self.blocks[host]):
            # the router's ACL confines a process to its own agents' tokens; this is the
            # world's own check (an insecure run, a hand-made configuration)
            self.rlog.warning(f"alive:{key}", f"ignored token {key}: agent {agent} is not "
                                              f"in hosting block {host}")
            return
        self.crashes.liveliness(agent, up)
        kind = self.inbox.liveliness(agent, up)
        if kind == "joined" and self.n > self.join_events_max and not self.started:
            # before the start a big swarm's joins are one summary event (a put per join
            # from this callback held ten thousand agents to ~300 joins per second)
            return
        self.announce(kind, f"agent {agent} {kind}", {"agent": agent, "wall": time.time()})
