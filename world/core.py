"""The world's pure core: what arrived, and what one tick does with it (no bus, no I/O).

:class:`Inbox` is what the node's callbacks collect from the bus (which agents are alive,
each agent's newest command and when it came, who answered the current tick), under one
condition variable, so the lockstep loop waits on it instead of sleeping.

:class:`TickPolicy` turns one tick's commands into the velocities applied and steps the
bodies::

    u_i = c_i           if agent i is alive and its command is fresh,
          u_i(k-1) or 0 if it is alive without one (``missing_command`` hold | zero),
          0             if it is dead (an integrator stays where it is; a velocity-
                        tracking body brakes through its inner loop);
    u   = sat(u, max_speed);   p(k+1) = step(p(k), u, dt)

with ``step`` an integrator of :mod:`driftswarm.world.dynamics` (forward Euler of
``ṗ_i = u_i`` by default).

Both work on whole arrays, row i being agent ``ids[i]``: a batch of commands from a
hosting process is written into the inbox's arrays at once, and the policy and the
saturation are array operations, so a tick costs no Python loop over the agents.

:func:`id_ranges` and :func:`missing_report` say which agents are missing as ranges and
counts (a 10,000-agent run's startup error is one short line, not 8,750 numbers).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.messages import Batch, Command
from driftswarm.world.dynamics import Integrator, saturate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """Maximal runs of True in ``mask`` as (first, last) indices."""
    m = np.concatenate(([False], np.asarray(mask, dtype=bool), [False]))
    edges = np.flatnonzero(m[1:] != m[:-1])
    return [(int(a), int(b) - 1) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def id_ranges(ids: Sequence[int], mask: BoolArray | Sequence[bool], limit: int = 10) -> str:
    """The ids where ``mask`` holds, as ranges of consecutive entries of ``ids``.

    Parameters
    ----------
    ids : sequence of int, length n
        Agent ids in scenario order (a range is a run of consecutive entries).
    mask : array of bool, shape (n,)
    limit : int
        At most this many ranges are written; the rest are counted.

    Returns
    -------
    str
        e.g. ``"108-625, 767-1250, 3001"``, or ``"108-625, ... and 37 more ranges"``.
    """
    runs = _runs(np.asarray(mask, dtype=bool))
    parts = [f"{ids[a]}" if a == b else f"{ids[a]}-{ids[b]}" for a, b in runs[:limit]]
    if len(runs) > limit:
        rest = len(runs) - limit
        parts.append(f"... and {rest:,} more range{'s' if rest > 1 else ''}")
    return ", ".join(parts)


def spoken_list(items: Sequence[int], limit: int = 10) -> str:
    """``"1"``, ``"1 and 3"``, ``"1, 3 and 5"``; past ``limit``: ``"1, 3, ... and 12 more"``."""
    words = [str(x) for x in items]
    if len(words) > limit:
        return ", ".join(words[:limit]) + f", ... and {len(words) - limit:,} more"
    if len(words) <= 1:
        return "".join(words)
    return ", ".join(words[:-1]) + " and " + words[-1]


def missing_report(ids: Sequence[int], up: set[int] | Sequence[int],
                   blocks: Sequence[Sequence[int]] | None = None) -> str:
    """Which agents are not up, as counts and ranges, and which hosting processes have
    none of their agents up.

    Parameters
    ----------
    ids : sequence of int
        Agent ids in scenario order.
    up : set of int
        The ids that are up.
    blocks : sequence of sequence of int, optional
        The agents of each hosting process (process h hosts ``blocks[h]``); only
        reported when some process hosts more than one agent.

    Returns
    -------
    str
        e.g. ``"8,750 of 10,000 not up: 108-625, 767-1250; processes 1, 3 and 5 never
        joined"``.
    """
    upset = set(up)
    missing = np.array([a not in upset for a in ids], dtype=bool)
    text = f"{int(missing.sum()):,} of {len(ids):,} not up: {id_ranges(ids, missing)}"
    if blocks is not None and any(len(b) > 1 for b in blocks):
        never = [h for h, b in enumerate(blocks) if not any(a in upset for a in b)]
        if never:
            text += (f"; process{'es' if len(never) > 1 else ''} {spoken_list(never)} "
                     f"never joined")
    return text


@dataclass
class Snapshot:
    """One tick's view of the inbox, as arrays (row i is agent ``ids[i]``).

    Attributes
    ----------
    ids : tuple of int
        Agent ids in scenario order.
    u : ndarray, shape (n, m)
        Each agent's newest command (units / s; rows without one are zero).
    has : ndarray of bool, shape (n,)
        The agent has sent a command.
    alive : ndarray of bool, shape (n,)
        Its liveliness token is up.
    fresh : ndarray of bool, shape (n,)
        Its command counts for this tick (lockstep: answered it; realtime: arrived
        within the command timeout).
    complete : bool
        Lockstep: every live agent answered within the wait (always True in realtime).
    """

    ids: tuple[int, ...]
    u: FloatArray
    has: BoolArray
    alive: BoolArray
    fresh: BoolArray
    complete: bool = True

    @classmethod
    def of(cls, ids: Sequence[int], m: int, latest: dict[int, Sequence[float]],
           alive: set[int], fresh: set[int], complete: bool = True) -> Snapshot:
        """A snapshot from per-agent values (tests and tools): ``latest`` id → command."""
        u = np.zeros((len(ids), m))
        for i, a in enumerate(ids):
            if a in latest:
                u[i] = latest[a]
        return cls(tuple(ids), u, np.array([a in latest for a in ids], dtype=bool),
                   np.array([a in alive for a in ids], dtype=bool),
                   np.array([a in fresh for a in ids], dtype=bool), complete)

    def where(self, mask: BoolArray) -> set[int]:
        """The ids of the rows where ``mask`` holds."""
        return {self.ids[i] for i in np.flatnonzero(mask)}

    @property
    def fresh_ids(self) -> set[int]:
        return self.where(self.fresh)


class Inbox:
    """What the callbacks collected, shared with the loop under :attr:`cond`, as arrays.

    Parameters
    ----------
    ids : sequence of int
        Agent ids in scenario order (the run starts when all are alive).
    m : int
        Dimension of a command.
    """

    def __init__(self, ids: Sequence[int], m: int, lockstep: bool = True) -> None:
        self.ids = tuple(ids)
        self.lockstep = lockstep
        self.n, self.m = len(self.ids), m
        self.row_of = {a: i for i, a in enumerate(self.ids)}
        arr = np.array(self.ids, dtype=np.int64)
        self._perm = np.argsort(arr, kind="stable")
        self._sorted = arr[self._perm]
        self.cond = threading.Condition()
        self.u = np.zeros((self.n, m))
        self.has = np.zeros(self.n, dtype=bool)
        self.received_at = np.full(self.n, -np.inf)
        self.alive_rows = np.zeros(self.n, dtype=bool)
        self.ever_alive = np.zeros(self.n, dtype=bool)
        self.answered = np.zeros(self.n, dtype=bool)
        self.stalled_rows = np.zeros(self.n, dtype=bool)
        """Agents that missed a lockstep wait: not waited for again until a command of
        theirs arrives, for any tick."""
        self._n_alive = self._n_answered = self._n_stalled = 0
        self.current_tick = -1
        self.viewer_up = False
        self.last_seq = np.full(self.n, -1, dtype=np.int64)
        """Realtime: the newest command sequence number applied per agent."""
        self.last_t = np.full(self.n, -np.inf)
        """Realtime: the simulation time of the newest command applied per agent."""
        self.host_seq: dict[int, int] = {}
        """Realtime: the newest batch sequence number applied per hosting process."""

    @property
    def alive(self) -> set[int]:
        """Ids whose liveliness token is up."""
        with self.cond:
            return {self.ids[i] for i in np.flatnonzero(self.alive_rows)}

    @property
    def n_alive(self) -> int:
        return self._n_alive

    @property
    def stalled(self) -> set[int]:
        """Ids not waited for until they answer a tick."""
        with self.cond:
            return {self.ids[i] for i in np.flatnonzero(self.stalled_rows)}

    def rows(self, ids: NDArray[np.int64]) -> NDArray[np.intp]:
        """Rows of ``ids`` (every one a scenario id)."""
        return self._perm[np.searchsorted(self._sorted, ids)]

    def _unstall(self, rows: NDArray[np.intp]) -> None:
        hit = rows[self.stalled_rows[rows]]
        if len(hit):
            self.stalled_rows[hit] = False
            self._n_stalled = int(self.stalled_rows.sum())

    def command(self, cmd: Command, now: float | None = None) -> str | None:
        """A valid command arrived (``now``: its monotonic arrival time); None if it was
        taken, else why not (it is then dropped and counted).

        No replays: in lockstep a command counts only for the tick the world is on, and
        only its first answer to that tick (``stale``, ``duplicate``); in realtime only
        a command newer than the last one taken from that agent, by sequence number and
        by time (``replay``).

        A stalled agent is waited for again from any command of its own, a late one
        included: a world that waits for nobody would otherwise outrun every stalled
        agent for good (each answer would be for a tick already gone).
        """
        i = self.row_of[cmd.agent]
        with self.cond:
            if self.stalled_rows[i]:
                self.stalled_rows[i] = False
                self._n_stalled -= 1
            if self.lockstep:
                if cmd.tick != self.current_tick:
                    return "stale"
                if self.answered[i]:
                    return "duplicate"
            elif cmd.seq <= self.last_seq[i] or cmd.t < self.last_t[i]:
                return "replay"
            self.last_seq[i], self.last_t[i] = cmd.seq, cmd.t
            self.u[i] = cmd.u
            self.has[i] = True
            self.received_at[i] = time.monotonic() if now is None else now
            if cmd.tick == self.current_tick:
                if not self.answered[i]:
                    self.answered[i] = True
                    self._n_answered += 1
                if self.all_answered():
                    self.cond.notify_all()
        return None

    def batch(self, b: Batch, now: float | None = None) -> dict[str, int]:
        """A valid batch arrived (its rows already checked: scenario ids, each once).

        Returns the rows not taken, by reason (the rules of :meth:`command`: lockstep
        rows for another tick, ``stale``, or answering it again, ``duplicate``;
        realtime: a batch whose sequence number is not newer than the host's last, or
        rows older than the agent's last command, ``replay``).
        """
        if len(b) == 0:
            return {}
        rows = self.rows(b.ids)
        dropped: dict[str, int] = {}
        with self.cond:
            self._unstall(rows)  # heard from, late or not (:meth:`command`)
            if self.lockstep:
                ok = b.ticks == self.current_tick
                if not ok.all():
                    dropped["stale"] = int((~ok).sum())
                again = ok & self.answered[rows]
                if again.any():
                    dropped["duplicate"] = int(again.sum())
                    ok &= ~again
            else:
                if b.seq <= self.host_seq.get(b.host, -1):
                    return {"replay": len(b)}
                self.host_seq[b.host] = b.seq
                ok = b.ts >= self.last_t[rows]
                if not ok.all():
                    dropped["replay"] = int((~ok).sum())
            if not ok.all():
                rows, b_u, ticks, ts = rows[ok], b.u[ok], b.ticks[ok], b.ts[ok]
            else:
                b_u, ticks, ts = b.u, b.ticks, b.ts
            if not len(rows):
                return dropped
            self.last_t[rows] = ts
            self.u[rows] = b_u
            self.has[rows] = True
            self.received_at[rows] = time.monotonic() if now is None else now
            cur = rows[ticks == self.current_tick]
            if len(cur):
                new = cur[~self.answered[cur]]
                self.answered[new] = True
                self._n_answered += len(new)
                if self.all_answered():
                    self.cond.notify_all()
        return dropped

    def liveliness(self, agent: int, up: bool) -> str:
        """An agent's token appeared or went; returns ``joined``, ``rejoined`` or ``left``."""
        i = self.row_of[agent]
        with self.cond:
            if up:
                kind = "rejoined" if self.ever_alive[i] else "joined"
                if self.ever_alive[i]:
                    # a restarted agent has said nothing yet: its command from before
                    # is no longer its own (the policy's hold keeps the applied one)
                    self.has[i] = False
                    # and it counts its commands from the start again
                    self.last_seq[i], self.last_t[i] = -1, -np.inf
                self.alive_rows[i] = self.ever_alive[i] = True
                if self.stalled_rows[i]:
                    self.stalled_rows[i] = False
                    self._n_stalled -= 1
            else:
                self.alive_rows[i] = False
                # whatever comes next under its key is a new process's: it counts its
                # commands from the start (its first may arrive before its token does)
                self.last_seq[i], self.last_t[i] = -1, -np.inf
                kind = "left"
            self._n_alive = int(self.alive_rows.sum())
            self.cond.notify_all()
        return kind

    def viewer(self, up: bool) -> None:
        """The live viewer's token appeared or went."""
        with self.cond:
            self.viewer_up = up
            self.cond.notify_all()

    def all_answered(self) -> bool:
        """Every live, non-stalled agent answered the current tick (call under cond)."""
        if self._n_answered + self._n_stalled < self._n_alive:
            return False  # cheap necessary condition, checked on every arrival
        return not bool(np.any(self.alive_rows & ~self.stalled_rows & ~self.answered))

    def begin_tick(self, k: int) -> None:
        """Tick ``k`` starts: nobody has answered it yet."""
        with self.cond:
            self.current_tick = k
            self.answered[:] = False
            self._n_answered = 0

    def await_startup(self, stop: threading.Event, timeout: float, viewer: bool,
                      progress: Callable[[int], None] | None = None,
                      every: float = 1.0) -> list[int]:
        """Wait until all agents (and, with ``viewer``, the viewer) are up, ``stop``
        is set, or ``timeout`` wall seconds pass; returns the ids that are up.

        ``progress(up)`` is called with the number of agents up every ``every`` wall
        seconds while the wait lasts (first after ``every`` s), when that number changed.
        """
        t0 = time.monotonic()
        deadline = t0 + timeout
        said, next_say = -1, t0 + every
        with self.cond:
            while not stop.is_set() and not self.ready(viewer):
                now = time.monotonic()
                left = deadline - now
                if left <= 0:
                    break
                if progress is not None and now >= next_say:
                    next_say = now + every
                    if self._n_alive != said:
                        said = self._n_alive
                        progress(said)
                self.cond.wait(min(left, 0.2, max(next_say - now, 0.01)))
            return [self.ids[i] for i in np.flatnonzero(self.alive_rows)]

    def await_rejoin(self, agents: list[int], stop: threading.Event, timeout: float
                     ) -> list[int]:
        """Lockstep restarts: wait up to ``timeout`` wall seconds until every agent in
        ``agents`` is up again (or ``stop`` is set); returns those still down."""
        rows = [self.row_of[a] for a in agents]
        deadline = time.monotonic() + timeout
        with self.cond:
            while not stop.is_set() and not all(self.alive_rows[r] for r in rows):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self.cond.wait(min(left, 0.2))  # a token's arrival notifies at once
            return [a for a, r in zip(agents, rows, strict=True) if not self.alive_rows[r]]

    def ready(self, viewer: bool) -> bool:
        """All agents are up (and the viewer, if expected)."""
        return self._n_alive >= self.n and (self.viewer_up or not viewer)

    def _snap(self, fresh: BoolArray, complete: bool = True) -> Snapshot:
        return Snapshot(self.ids, self.u.copy(), self.has.copy(), self.alive_rows.copy(),
                        fresh, complete)

    def await_tick(self, stop: threading.Event, timeout: float) -> Snapshot:
        """Lockstep: wait up to ``timeout`` wall seconds for every live agent's command
        for the current tick. Those who miss it are stalled: not waited for again until a
        command of theirs arrives (:meth:`command`), so an agent slower than ``timeout``
        at every tick is waited for at every tick it is heard from."""
        with self.cond:
            ok = self.cond.wait_for(lambda: stop.is_set() or self.all_answered(),
                                    timeout=timeout)
            snap = self._snap(self.answered.copy(), ok)
            if not ok:
                self.stalled_rows |= snap.alive & ~snap.fresh
                self._n_stalled = int(self.stalled_rows.sum())
        return snap

    def snapshot(self, timeout: float, now: float | None = None) -> Snapshot:
        """Realtime: the newest commands; fresh = arrived within ``timeout`` wall s."""
        now = time.monotonic() if now is None else now
        with self.cond:
            return self._snap(self.has & (now - self.received_at <= timeout))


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
    raw_rows : ndarray of bool, shape (n,), or None
        Rows whose command is a body's inputs, not a velocity (unicycles' ``(v, ω)``):
        ``max_speed`` does not clip them (their bodies' own limits do).
    """

    ids: tuple[int, ...]
    m: int
    hold: bool
    max_speed: float | None
    integrator: Integrator
    missing: int = 0
    dead_ticks: int = 0
    saturated: int = 0
    raw_rows: BoolArray | None = None
    u_last: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        self.u_last = np.zeros((len(self.ids), self.m))

    def velocities(self, snap: Snapshot) -> FloatArray:
        """The velocities applied this tick, shape (n, m) (counters updated)."""
        u = self.u_last.copy() if self.hold else np.zeros((len(self.ids), self.m))
        use = snap.alive & snap.fresh & snap.has
        np.copyto(u, snap.u, where=use[:, None])
        dead = ~snap.alive
        n_dead = int(np.count_nonzero(dead))
        if n_dead:
            u[dead] = 0.0  # a dead agent commands nothing (a tracking body brakes to rest)
            self.dead_ticks += n_dead
        self.missing += int(np.count_nonzero(snap.alive & ~use))
        if self.raw_rows is None:
            u, nsat = saturate(u, self.max_speed)
        else:
            vel = ~self.raw_rows
            u[vel], nsat = saturate(u[vel], self.max_speed)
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
    arrived within the command timeout, after it had sent at least one since its token
    last appeared (a restarted agent is not lost before it speaks; a link outage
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
        quiet = snap.where(snap.alive & snap.has & ~snap.fresh)
        if not quiet and not self.lost:
            return [], []  # the usual tick: one array expression, no Python loop
        alive = snap.where(snap.alive)
        newly = sorted(quiet - self.lost)
        back = sorted(a for a in self.lost - quiet if a in alive)
        self.lost = quiet
        return newly, back
