"""The world's pure core: what arrived, and what one tick does with it (no bus, no I/O).

:class:`Inbox` is what the node's callbacks collect from the bus (which agents are alive,
each agent's newest command and when it came, who answered the current tick), under one
condition variable, so the lockstep loop waits on it instead of sleeping.

:class:`TickPolicy` turns one tick's commands into the velocities applied and steps the
bodies::

    u_i = c_i           if agent i is alive and its command is fresh,
          u_i(k-1) or 0 if it is alive without one (``missing_command`` hold | zero),
          0             if it is dead (its body stays where it is);
    u   = sat(u, max_speed);   p(k+1) = step(p(k), u, dt)

with ``step`` an integrator of :mod:`driftswarm.world.dynamics` (forward Euler of
``ṗ_i = u_i`` by default).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.wire import Command
from driftswarm.world.dynamics import Integrator, saturate

FloatArray = NDArray[np.float64]


@dataclass
class Snapshot:
    """One tick's view of the inbox.

    Attributes
    ----------
    latest : dict of int to Command
        Each agent's newest command.
    alive : set of int
        Agents whose liveliness token is up.
    fresh : set of int
        Agents whose command counts for this tick (lockstep: answered it; realtime:
        arrived within the command timeout).
    complete : bool
        Lockstep: every live agent answered within the wait (always True in realtime).
    """

    latest: dict[int, Command]
    alive: set[int]
    fresh: set[int]
    complete: bool = True


class Inbox:
    """What the callbacks collected, shared with the loop under :attr:`cond`.

    Parameters
    ----------
    n : int
        Number of agents (the run starts when this many are alive).
    """

    def __init__(self, n: int) -> None:
        self.n = n
        self.cond = threading.Condition()
        self.alive: set[int] = set()
        self.ever_alive: set[int] = set()
        self.latest: dict[int, Command] = {}
        self.received_at: dict[int, float] = {}
        self.answered: set[int] = set()
        self.stalled: set[int] = set()
        """Agents that missed a lockstep wait: not waited for again until they answer."""
        self.current_tick = -1
        self.viewer_up = False
        self.restarts: list[tuple[float, int]] = []
        """Live crash faults with ``restart_after``: (simulation time due, agent)."""

    def schedule_restart(self, t: float, agent: int) -> None:
        """A live crash announced a restart of ``agent`` at simulation time ``t``."""
        with self.cond:
            self.restarts.append((t, agent))

    def due_restarts(self, t: float) -> list[int]:
        """The agents whose restart is due by simulation time ``t`` (removed)."""
        with self.cond:
            due = [a for tr, a in self.restarts if tr <= t]
            self.restarts = [(tr, a) for tr, a in self.restarts if tr > t]
        return due

    def command(self, cmd: Command, now: float | None = None) -> None:
        """A valid command arrived (``now``: its monotonic arrival time)."""
        with self.cond:
            self.latest[cmd.agent] = cmd
            self.received_at[cmd.agent] = time.monotonic() if now is None else now
            if cmd.tick == self.current_tick:
                self.answered.add(cmd.agent)
                self.stalled.discard(cmd.agent)
                if self.all_answered():
                    self.cond.notify_all()

    def liveliness(self, agent: int, up: bool) -> str:
        """An agent's token appeared or went; returns ``joined``, ``rejoined`` or ``left``."""
        with self.cond:
            if up:
                kind = "rejoined" if agent in self.ever_alive else "joined"
                self.alive.add(agent)
                self.ever_alive.add(agent)
                self.stalled.discard(agent)
            else:
                self.alive.discard(agent)
                kind = "left"
            self.cond.notify_all()
        return kind

    def viewer(self, up: bool) -> None:
        """The live viewer's token appeared or went."""
        with self.cond:
            self.viewer_up = up
            self.cond.notify_all()

    def all_answered(self) -> bool:
        """Every live, non-stalled agent answered the current tick (call under cond)."""
        if len(self.answered) + len(self.stalled) < len(self.alive):
            return False  # cheap necessary condition, checked on every command
        return (self.alive - self.stalled) <= self.answered

    def begin_tick(self, k: int) -> None:
        """Tick ``k`` starts: nobody has answered it yet."""
        with self.cond:
            self.current_tick = k
            self.answered = set()

    def await_startup(self, stop: threading.Event, timeout: float, viewer: bool) -> list[int]:
        """Wait until all ``n`` agents (and, with ``viewer``, the viewer) are up, ``stop``
        is set, or ``timeout`` wall seconds pass; returns the ids that are up."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while not stop.is_set() and not self.ready(viewer):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(min(left, 0.2))
            return sorted(self.alive)

    def ready(self, viewer: bool) -> bool:
        """All agents are up (and the viewer, if expected)."""
        return len(self.alive) >= self.n and (self.viewer_up or not viewer)

    def await_tick(self, stop: threading.Event, timeout: float) -> Snapshot:
        """Lockstep: wait up to ``timeout`` wall seconds for every live agent's command
        for the current tick. Those who miss it are stalled (not waited for again until
        they answer a tick)."""
        with self.cond:
            ok = self.cond.wait_for(lambda: stop.is_set() or self.all_answered(),
                                    timeout=timeout)
            snap = Snapshot(dict(self.latest), set(self.alive), set(self.answered), ok)
            if not ok:
                self.stalled |= snap.alive - snap.fresh
        return snap

    def snapshot(self, timeout: float, now: float | None = None) -> Snapshot:
        """Realtime: the newest commands; fresh = arrived within ``timeout`` wall s."""
        now = time.monotonic() if now is None else now
        with self.cond:
            fresh = {a for a, w in self.received_at.items() if now - w <= timeout}
            return Snapshot(dict(self.latest), set(self.alive), fresh)


@dataclass
class TickPolicy:
    """Commands → applied velocities → the next positions (module docstring).

    Attributes
    ----------
    ids : tuple of int
        Agent ids in scenario order (row i of p and u is ``ids[i]``).
    m : int
        Dimension.
    hold : bool
        ``missing_command = "hold"`` (else ``"zero"``).
    max_speed : float or None
        Saturation of each command's norm (units / s).
    integrator : callable
        ``step(p, u, dt) -> p_next``.
    missing, dead_ticks, saturated : int
        Counters: live agents without a fresh command, dead agent-ticks, clipped commands.
    """

    ids: tuple[int, ...]
    m: int
    hold: bool
    max_speed: float | None
    integrator: Integrator
    missing: int = 0
    dead_ticks: int = 0
    saturated: int = 0
    u_last: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        self.u_last = np.zeros((len(self.ids), self.m))
        self._index = {aid: i for i, aid in enumerate(self.ids)}

    def velocities(self, snap: Snapshot) -> FloatArray:
        """The velocities applied this tick, shape (n, m) (counters updated)."""
        n = len(self.ids)
        u = self.u_last.copy() if self.hold else np.zeros((n, self.m))
        for aid in self.ids:
            cmd = snap.latest.get(aid)
            if aid not in snap.alive:
                u[self._index[aid]] = 0.0  # a dead agent's body stays where it is
                self.dead_ticks += 1
            elif aid in snap.fresh and cmd is not None:
                u[self._index[aid]] = cmd.u
            else:
                self.missing += 1
        u, nsat = saturate(u, self.max_speed)
        self.saturated += nsat
        self.u_last = u
        return u

    def advance(self, p: FloatArray, snap: Snapshot, dt: float) -> FloatArray:
        """``p(k+1)`` from ``p(k)`` (n, m) and this tick's commands."""
        return self.integrator(p, self.velocities(snap), dt)




@dataclass
class Silence:
    """Realtime: which live agents have gone quiet (their newest command is older than the
    command timeout), and when they speak again.

    An agent is *lost* while its liveliness token is up but no command of its has
    arrived within the command timeout, after it had sent at least one (a link outage
    that has not yet cost the agent its token, a frozen process); the world applies the
    missing-command policy to it meanwhile. It is *found* again with its next fresh
    command. A dead agent is neither: its token's DELETE says more.

    Attributes
    ----------
    lost : set of int
        Agents lost now.
    """

    lost: set[int] = field(default_factory=set)

    def update(self, snap: Snapshot) -> tuple[list[int], list[int]]:
        """The agents lost and found since the last snapshot (ascending ids)."""
        quiet = {a for a in snap.alive if a in snap.latest and a not in snap.fresh}
        newly = sorted(quiet - self.lost)
        back = sorted(a for a in self.lost - quiet if a in snap.alive)
        self.lost = quiet
        return newly, back
