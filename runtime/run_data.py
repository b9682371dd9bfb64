"""A recorded run read back: :func:`load_run` and the :class:`RunData` model.

Reads ``scenario.toml``, ``meta.json`` and ``run.mcap`` of a run directory in one pass
(positions into growing arrays, commands as per-agent summaries; the full command logs
on first use). Samples on channels with an origin (foreign, or outside the layout: see
:mod:`driftswarm.runtime.recorder`) are never taken as truth: the world's own state for
each tick stands.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from driftswarm.runtime.mcap_reader import read_mcap
from driftswarm.runtime.stats import summarize_by
from driftswarm.schema.assembly import StateAssembler
from driftswarm.schema.codec import DropCounter, decode, decode_batch
from driftswarm.schema.keys import KeyRouter, Keys, host_blocks
from driftswarm.schema.messages import Batch, Command, Event, State, WireError
from driftswarm.schema.scenario import Scenario, load_scenario

FloatArray = NDArray[np.float64]



@dataclass
class CommandLog:
    """One agent's commands, in arrival order.

    Attributes
    ----------
    tick : ndarray of int, shape (k,)
    t : ndarray, shape (k,)
        Simulation time of the state each command answered (s).
    u : ndarray, shape (k, m)
    age : ndarray, shape (k,)
        Data age reported by the agent (simulation s).
    wall : ndarray, shape (k,)
        Reception wall time (s since the epoch).
    """

    tick: NDArray[np.int64]
    t: FloatArray
    u: FloatArray
    age: FloatArray
    wall: FloatArray


@dataclass(frozen=True)
class CommandSummary:
    """One agent's commands, summarized (exactly what its :class:`CommandLog` gives).

    Attributes
    ----------
    count : int
        Commands received.
    norm : dict
        :func:`~driftswarm.runtime.stats.summarize` of ``|u|`` (units / s).
    age : dict
        :func:`~driftswarm.runtime.stats.summarize` of the data ages (simulation s).
    wall_first, wall_last : float
        Reception wall time of the first and of the last command, in arrival order (s
        since the epoch).
    """

    count: int
    norm: dict[str, float | int]
    age: dict[str, float | int]
    wall_first: float
    wall_last: float

    @property
    def wall_rate_hz(self) -> float | None:
        """``(count - 1) / (wall_last - wall_first)``, commands per wall second (None
        with fewer than two commands or no wall time between them)."""
        if self.count > 1 and self.wall_last > self.wall_first:
            return (self.count - 1) / (self.wall_last - self.wall_first)
        return None

    def to_json(self) -> dict[str, Any]:
        """``{"count", "norm", "age", "wall_rate_hz"}`` (``analyze --json`` ``commands``)."""
        return {"count": self.count, "norm": self.norm, "age": self.age,
                "wall_rate_hz": self.wall_rate_hz}


class LazyCommands(Mapping[int, CommandLog]):
    """Agent id → :class:`CommandLog`, read from the recording on first use.

    ``load`` is called once, at the first look inside (a key, the length, iteration);
    until then nothing of the commands is held.
    """

    def __init__(self, load: Callable[[], dict[int, CommandLog]]) -> None:
        self._load: Callable[[], dict[int, CommandLog]] | None = load
        self._logs: dict[int, CommandLog] | None = None

    @property
    def loaded(self) -> bool:
        """Whether the commands have been read."""
        return self._logs is not None

    def _get(self) -> dict[int, CommandLog]:
        if self._logs is None:
            assert self._load is not None
            self._logs, self._load = self._load(), None
        return self._logs

    def __getitem__(self, agent: int) -> CommandLog:
        return self._get()[agent]

    def __iter__(self) -> Iterator[int]:
        return iter(self._get())

    def __len__(self) -> int:
        return len(self._get())

    def __repr__(self) -> str:
        return f"LazyCommands({len(self)} agents)" if self.loaded else "LazyCommands(not read)"


@dataclass
class RunData:
    """A recorded run, decoded: what :func:`driftswarm.load_run` returns.

    Attributes
    ----------
    path : Path
        The run directory.
    scenario : Scenario
        The scenario as it ran (``scenario.toml``).
    meta : dict
        ``meta.json`` (run id, seed, mode, processes, exit reason, counts, timing).
    t : ndarray, shape (T,)
        Simulation time of each recorded state (s); also :attr:`times`.
    ticks : ndarray of int, shape (T,)
    positions : ndarray, shape (T, n, m)
        True positions (units), agents in scenario order (:attr:`ids`).
    commands : mapping of int to CommandLog
        Each agent's commands in arrival order; :attr:`u` and :attr:`ages` put them on
        the states' time base. From :func:`load_run` a :class:`LazyCommands`: read from
        the file (the samples :func:`load_run` read) on first use.
    events : list of Event
        World events and agents' live-fault events, in arrival order (:attr:`faults`
        holds the fault events; :meth:`events_table` all of them as columns).
    messages : int
        Samples in ``run.mcap``.
    truncated : bool
        The file ended in a partial chunk (its writer was killed).
    undecodable : DropCounter
        Samples (and rows of batches) the reader refused, by key, origin and reason.
    command_summary : dict of int to CommandSummary, optional
        Per agent id with commands, their count, norm and age summaries and wall times,
        gathered while reading (:func:`load_run`), so that they need no
        :attr:`commands`; None when the RunData was made otherwise.
    headings : ndarray, shape (T, n), or None
        Each body's heading θ (rad; 0 for bodies without one) when some body is a
        unicycle; :attr:`positions` are then the unicycles' offset points and
        :attr:`axles` their axles.
    body_velocities : ndarray, shape (T, n, m), or None
        Inner-loop velocities (units / s) when some body tracks velocity.

    Examples
    --------
    >>> import driftswarm
    >>> run = driftswarm.load_run("runs/latest")           # doctest: +SKIP
    >>> run.times.shape, run.positions.shape, run.u.shape  # doctest: +SKIP
    ((10001,), (10001, 9, 2), (10001, 9, 2))
    """

    path: Path
    scenario: Scenario
    meta: dict[str, Any]
    t: FloatArray
    ticks: NDArray[np.int64]
    positions: FloatArray
    commands: Mapping[int, CommandLog]
    events: list[Event]
    """World events and agents' live-fault events, in arrival order."""
    messages: int
    truncated: bool
    undecodable: DropCounter = field(default_factory=DropCounter)
    command_summary: dict[int, CommandSummary] | None = None
    headings: FloatArray | None = None
    body_velocities: FloatArray | None = None

    @property
    def axles(self) -> FloatArray | None:
        """Each unicycle's axle position ``q - ℓ (cos θ, sin θ)``, shape (T, n, 2) (other
        bodies' rows are their positions); None without headings."""
        if self.headings is None:
            return None
        ell = np.array([a.body.offset if a.body.model == "unicycle" else 0.0
                        for a in self.scenario.agents])
        e = np.stack([np.cos(self.headings), np.sin(self.headings)], axis=-1)
        return np.asarray(self.positions - ell[None, :, None] * e, dtype=np.float64)

    @property
    def times(self) -> FloatArray:
        """Simulation time of each recorded state, shape (T,), s (the same array as ``t``)."""
        return self.t

    @property
    def ids(self) -> list[int]:
        """Agent ids in the order of the ``n`` axis of every array."""
        return list(self.scenario.ids)

    @functools.cached_property
    def _on_states(self) -> tuple[FloatArray, FloatArray]:
        """(u, ages) on the states' ticks: the newest command computed from state k or
        an earlier one, NaN before an agent's first command."""
        n, m = self.scenario.n, self.scenario.dim
        u = np.full((len(self.ticks), n, m), np.nan)
        ages = np.full((len(self.ticks), n), np.nan)
        for i, aid in enumerate(self.scenario.ids):
            log = self.commands.get(aid)
            if log is None or len(log.tick) == 0:
                continue
            order = np.argsort(log.tick, kind="stable")
            ticks = log.tick[order]
            k = np.searchsorted(ticks, self.ticks, side="right") - 1
            ok = k >= 0
            u[ok, i] = log.u[order][k[ok]]
            ages[ok, i] = log.age[order][k[ok]]
        return u, ages

    @property
    def u(self) -> FloatArray:
        """Each agent's command in effect at each state, shape (T, n, m), units/s: the
        newest one computed from that state or an earlier one (NaN before the first)."""
        return self._on_states[0]

    @property
    def ages(self) -> FloatArray:
        """Age of the oldest neighbour data behind :attr:`u`, shape (T, n), simulation s."""
        return self._on_states[1]

    @property
    def faults(self) -> list[Event]:
        """The fault events (starts and ends, scenario and live), in arrival order."""
        return [ev for ev in self.events if ev.kind == "fault"]

    @property
    def prediction(self) -> Any:
        """What the theory predicts for the scenario (a
        :class:`driftswarm.theory.predict.Prediction`): the one the run recorded
        (``prediction.json``) when the installed theory made it, else computed now
        (:attr:`prediction_source` says which)."""
        return self._prediction[0]

    @property
    def prediction_source(self) -> str:
        """``recorded`` (the run's own ``prediction.json``), or ``recomputed: <why>``."""
        return self._prediction[1]

    @functools.cached_property
    def _prediction(self) -> tuple[Any, str]:
        return recorded_prediction(self.path, self.scenario)

    def states_table(self, states: slice = slice(None)) -> dict[str, NDArray[Any]]:
        """One row per (state, agent), long format, as columns of equal length T·n.

        Columns: ``time`` (s), ``tick``, ``agent`` (id), ``x``, ``y``, ``z`` (as many as
        the scenario has dimensions, units), ``ux``, ``uy``, ``uz`` (the command in effect,
        units/s, NaN before the first) and ``age`` (simulation s); with unicycles
        ``heading`` (rad), with velocity-tracking bodies ``vx``, ``vy``, ``vz`` (the
        inner loop's velocity, units/s).

        Parameters
        ----------
        states : slice
            Only these states (rows of :attr:`positions`), e.g. to write a long run's
            table in pieces (:meth:`states_tables`).
        """
        pos, u, ages = self.positions[states], self.u[states], self.ages[states]
        T, n, m = pos.shape
        cols: dict[str, NDArray[Any]] = {
            "time": np.repeat(self.t[states], n),
            "tick": np.repeat(self.ticks[states], n),
            "agent": np.tile(np.array(self.ids, dtype=np.int64), T),
        }
        for j, axis in enumerate("xyz"[:m]):
            cols[axis] = pos[:, :, j].reshape(-1)
        for j, axis in enumerate("xyz"[:m]):
            cols[f"u{axis}"] = u[:, :, j].reshape(-1)
        cols["age"] = ages.reshape(-1)
        if self.headings is not None:
            cols["heading"] = self.headings[states].reshape(-1)
        if self.body_velocities is not None:
            vel = self.body_velocities[states]
            for j, axis in enumerate("xyz"[:m]):
                cols[f"v{axis}"] = vel[:, :, j].reshape(-1)
        return cols

    def states_tables(self, rows: int = 1 << 20) -> Iterator[dict[str, NDArray[Any]]]:
        """:meth:`states_table` in consecutive pieces of about ``rows`` rows (whole
        states each, at least one), in order; their concatenation is the whole table."""
        T, n = self.positions.shape[:2]
        step = max(1, rows // max(n, 1))
        for k in range(0, max(T, 1), step):  # a run without states: one empty table
            yield self.states_table(slice(k, k + step))

    def events_table(self) -> dict[str, NDArray[Any]]:
        """One row per event: ``time`` (simulation s), ``source``, ``kind``, ``agent``
        (the agent it concerns, -1 if none) and ``text``."""
        def agent_of(ev: Event) -> int:
            a = ev.data.get("agent")
            return a if isinstance(a, int) and not isinstance(a, bool) else -1

        return {
            "time": np.array([ev.t for ev in self.events], dtype=np.float64),
            "source": np.array([ev.source for ev in self.events], dtype=str),
            "kind": np.array([ev.kind for ev in self.events], dtype=str),
            "agent": np.array([agent_of(ev) for ev in self.events], dtype=np.int64),
            "text": np.array([ev.text for ev in self.events], dtype=str),
        }

    def _summary_rows(self) -> tuple[str, list[tuple[str, str]]]:
        from driftswarm.schema.notebook import num

        scen, meta = self.scenario, self.meta
        title = (f"RunData {meta.get('run_id', self.path.name)!r} of {scen.name!r}: "
                 f"{scen.n} agents, {scen.dim}D, {meta.get('mode', 'mode unknown')}")
        span = f"{num(self.t[0])} .. {num(self.t[-1])}" if len(self.t) else "none"
        rows = [("path", str(self.path)),
                ("states", f"{len(self.t):,} (simulation time {span} s)"),
                ("messages", f"{self.messages:,}"
                 f"{', truncated' if self.truncated else ''}"),
                ("events", f"{len(self.events):,}"),
                ("exit", str(meta.get("exit_reason", "unknown (no meta.json)")))]
        return title, rows

    def __repr__(self) -> str:
        """A few lines: run, scenario, counts and time span (never the arrays)."""
        from driftswarm.schema.notebook import text

        return text(*self._summary_rows())

    def _repr_html_(self) -> str:
        from driftswarm.schema.notebook import html

        return html(*self._summary_rows())

    def to_pandas(self) -> RunTables:
        """``states`` and ``events`` as pandas DataFrames (:meth:`states_table`,
        :meth:`events_table`), by name (``.states``) or unpacked
        (``states, events = run.to_pandas()``).

        Raises
        ------
        ImportError
            pandas is not installed (``pip install 'driftswarm[data]'``).
        """
        try:
            import pandas as pd
        except ImportError as exc:
            raise ImportError("RunData.to_pandas needs pandas: pip install pandas "
                              "(or 'driftswarm[data]')") from exc
        return RunTables(pd.DataFrame(self.states_table()), pd.DataFrame(self.events_table()))


class RunTables(NamedTuple):
    """A run as tables (:meth:`RunData.to_pandas`).

    Attributes
    ----------
    states : pandas.DataFrame
        One row per (state, agent): time, tick, agent, position, command, age.
    events : pandas.DataFrame
        One row per event: time, source, kind, agent, text.
    """

    states: Any
    events: Any


@dataclass
class Samples:
    """The recorded samples of a ``run.mcap`` in file order; a killed writer's partial last
    chunk ends the iteration and sets ``truncated``.

    Iterating gives the run's own samples, ``(key, payload, log_time_s)``: the world's
    and those on the agents' keys, never one recorded with an origin (foreign, or outside
    the key layout), so a replay shows the world's truth as :func:`load_run` reads it;
    :meth:`records` gives every sample with its origin."""

    path: Path
    truncated: bool = False

    def __iter__(self) -> Iterator[tuple[str, bytes, float]]:
        for topic, data, log_time, origin in self.records():
            if not origin:
                yield topic, data, log_time

    def records(self) -> Iterator[tuple[str, bytes, float, str]]:
        """``(key, payload, log_time_s, origin)``: the channel's ``origin`` metadata
        (empty for the world's own samples and the agents' keys)."""
        with open(self.path, "rb") as f:
            try:
                for topic, data, log_ns, origin in read_mcap(f):
                    yield topic, data, log_ns / 1e9, origin
            except Exception:  # a killed writer leaves a partial last chunk
                self.truncated = True


class _Commands:
    """Commands gathered as arrays (one per sample: a version-1 command is one row, a
    batch many), split per agent at the end."""

    def __init__(self, m: int) -> None:
        self.m = m
        self.parts: list[tuple[NDArray[np.int64], NDArray[np.int64], FloatArray, FloatArray,
                               FloatArray, FloatArray]] = []

    def command(self, cmd: Command, wall: float) -> None:
        self.parts.append((np.array([cmd.agent]), np.array([cmd.tick]), np.array([cmd.t]),
                           cmd.u.reshape(1, self.m), np.array([cmd.age]), np.array([wall])))

    def batch(self, b: Batch, wall: float, host: int = 0) -> None:
        if len(b):
            self.parts.append((b.ids, b.ticks, b.ts, b.u, b.ages, np.full(len(b), wall)))

    def logs(self) -> dict[int, CommandLog]:
        """Each agent's commands in arrival order."""
        if not self.parts:
            return {}
        ids, ticks, ts, u, ages, wall = (np.concatenate(c) for c in zip(*self.parts,
                                                                       strict=True))
        order = np.argsort(ids, kind="stable")  # arrival order kept within an agent
        ids = ids[order]
        cuts = np.flatnonzero(np.diff(ids)) + 1
        out = {}
        for sl in np.split(np.arange(len(ids)), cuts):
            rows = order[sl]
            out[int(ids[sl[0]])] = CommandLog(tick=ticks[rows], t=ts[rows],
                                              u=u[rows].reshape(len(rows), self.m),
                                              age=ages[rows], wall=wall[rows])
        return out


class _States:
    """The first state of each tick, in arrival order, in arrays that grow in place."""

    def __init__(self, n: int, m: int, capacity: int) -> None:
        cap = max(1, min(capacity, STATES_INITIAL_BYTES // max(1, 8 * n * m)))
        self.pos = np.empty((cap, n, m))
        self.t = np.empty(cap)
        self.tick = np.empty(cap, dtype=np.int64)
        self.size = 0
        self._seen: set[int] = set()
        self.heads: FloatArray | None = None
        """Headings (cap, n), from the first state that carries them (NaN before)."""
        self.vels: FloatArray | None = None
        """Inner-loop velocities (cap, n, m), likewise."""

    def _grown(self) -> list[Any]:
        return [a for a in (self.pos, self.t, self.tick, self.heads, self.vels)
                if a is not None]

    def add(self, st: State) -> None:
        if st.tick in self._seen:
            return
        self._seen.add(st.tick)
        k = self.size
        if k == len(self.t):
            cap = 2 * k
            for a in self._grown():
                a.resize((cap, *a.shape[1:]), refcheck=False)
        self.pos[k] = st.positions
        self.t[k], self.tick[k] = st.t, st.tick
        if st.headings is not None:
            if self.heads is None:
                self.heads = np.full(self.t.shape + st.headings.shape, np.nan)
            self.heads[k] = st.headings
        if st.velocities is not None:
            if self.vels is None:
                self.vels = np.full(self.t.shape + st.velocities.shape, np.nan)
            self.vels[k] = st.velocities
        self.size = k + 1

    def arrays(self) -> tuple[FloatArray, NDArray[np.int64], FloatArray]:
        """``(t, ticks, positions)`` in tick order (the buffers themselves, trimmed);
        :attr:`heads` and :attr:`vels` are put in the same order."""
        k = self.size
        for a in self._grown():
            a.resize((k, *a.shape[1:]), refcheck=False)
        if k > 1 and bool(np.any(self.tick[1:] < self.tick[:-1])):
            order = np.argsort(self.tick, kind="stable")
            if self.heads is not None:
                self.heads = self.heads[order]
            if self.vels is not None:
                self.vels = self.vels[order]
            return self.t[order], self.tick[order], self.pos[order]
        return self.t, self.tick, self.pos


class _CommandRows:
    """What :class:`CommandSummary` needs of each command row (its agent, ``|u|``, age)
    in arrays that grow in place, and per agent the count and the first and last
    reception wall times; nothing else of a command is kept."""

    def __init__(self, ids: tuple[int, ...], capacity: int) -> None:
        self.ids = ids
        n = len(ids)
        arr = np.array(ids, dtype=np.int64)
        self._perm = np.argsort(arr, kind="stable")
        self._sorted = arr[self._perm]
        self._index = {a: i for i, a in enumerate(ids)}
        cap = max(16, min(capacity, ROWS_INITIAL))
        self.agent = np.empty(cap, dtype=np.uint16 if n <= 1 << 16 else np.int64)
        self.norm = np.empty(cap)
        self.age = np.empty(cap)
        self.size = 0
        self.seen = np.zeros(n, dtype=bool)
        self.first = np.zeros(n)
        self.last = np.zeros(n)
        self._hosts: dict[int, tuple[NDArray[np.int64], NDArray[np.intp]]] = {}
        """Hosting process → the ids of its newest batch and their scenario indices."""

    def _room(self, k: int) -> int:
        j = self.size
        if j + k > len(self.norm):
            cap = max(j + k, 2 * len(self.norm))
            for a in (self.agent, self.norm, self.age):
                a.resize(cap, refcheck=False)
        self.size = j + k
        return j

    def command(self, cmd: Command, wall: float) -> None:
        i = self._index[cmd.agent]
        j = self._room(1)
        self.agent[j] = i
        self.norm[j] = np.linalg.norm(cmd.u.reshape(1, -1), axis=1)[0]
        self.age[j] = cmd.age
        if not self.seen[i]:
            self.seen[i] = True
            self.first[i] = wall
        self.last[i] = wall

    def batch(self, b: Batch, wall: float, host: int) -> None:
        """A batch of hosting process ``host`` (each row a scenario id, once)."""
        k = len(b)
        if not k:
            return
        known = self._hosts.get(host)
        if known is not None and len(known[0]) == k and bool((known[0] == b.ids).all()):
            rows, fresh = known[1], False  # the same agents as its previous batch
        else:
            rows = self._perm[np.searchsorted(self._sorted, b.ids)]
            self._hosts[host] = (b.ids, rows)
            fresh = True
        j = self._room(k)
        self.agent[j:j + k] = rows
        self.norm[j:j + k] = np.sqrt(np.add.reduce(b.u * b.u, axis=1))  # numpy.linalg.norm's
        self.age[j:j + k] = b.ages
        if fresh:
            new = rows[~self.seen[rows]]
            self.seen[new] = True
            self.first[new] = wall
        self.last[rows] = wall

    def summaries(self) -> dict[int, CommandSummary]:
        """Per agent id with commands, its summary (scenario order)."""
        k = self.size
        agent = self.agent[:k]
        count = np.bincount(agent, minlength=len(self.ids))
        norms, ages = summarize_by(agent, len(self.ids), self.norm[:k], self.age[:k])
        return {self.ids[i]: CommandSummary(int(count[i]), norms[i], ages[i],
                                            float(self.first[i]), float(self.last[i]))
                for i in np.flatnonzero(count).tolist()}


STATES_INITIAL_BYTES = 1 << 31
"""At most this much is set aside for positions before the first state (the arrays
grow, in place, beyond it)."""
ROWS_INITIAL = 1 << 27
"""At most this many command rows are set aside before the first command."""


class _CommandSink(Protocol):
    def command(self, cmd: Command, wall: float) -> None: ...

    def batch(self, b: Batch, wall: float, host: int) -> None: ...


@dataclass(frozen=True)
class _Layout:
    """What reading a run's samples needs of it."""

    mcap: Path
    run_id: str
    ids: tuple[int, ...]
    dim: int
    blocks: list[tuple[int, ...]]

    @functools.cached_property
    def owned(self) -> list[NDArray[np.int64]]:
        return [np.array(b, dtype=np.int64) for b in self.blocks]


def _scan(lay: _Layout, commands: _CommandSink, states: _States | None = None,
          events: list[Event] | None = None, bad: DropCounter | None = None,
          limit: int | None = None) -> tuple[int, bool]:
    """Read the run's samples in file order (the first ``limit``), handing each valid
    state, command, batch and event on; skip the kinds without a sink. Returns the
    samples read and whether the file was truncated."""
    ids, dim, run_id, blocks, owned = lay.ids, lay.dim, lay.run_id, lay.blocks, lay.owned
    bad = DropCounter() if bad is None else bad
    assembler = StateAssembler(run_id, ids, dim, keep=8)
    router = KeyRouter(Keys(run_id), ids)
    samples = Samples(lay.mcap)
    count = 0
    for topic, data, log_time, origin in samples.records():
        if limit is not None and count >= limit:
            break
        count += 1
        kind, agent, _src = router.route(topic)
        if origin:  # foreign, dropped by the world, or junk: never part of the run
            bad.add(topic, origin, "foreign" if kind in _WORLD_KINDS else origin)
            continue
        try:
            if kind == "state":
                if states is not None:
                    states.add(decode(data, run_id, State, dim=dim, ids=ids))
            elif kind == "state-block" and agent is not None and agent < len(blocks):
                if states is not None:
                    whole = assembler.add(decode(data, run_id, State, dim=dim,
                                                 ids=blocks[agent]))
                    if whole is not None:
                        states.add(whole)
            elif kind == "cmd":
                cmd = decode(data, run_id, Command, dim=dim, ids=ids)
                if cmd.agent == agent:
                    commands.command(cmd, log_time)
            elif kind == "batch" and agent is not None and agent < len(owned) and not origin:
                batch, dropped = decode_batch(data, run_id, dim=dim, owned=owned[agent])
                if batch.host == agent:
                    commands.batch(batch, log_time, agent)
                for reason, c in dropped.items():
                    bad.add(topic, "", reason, c)
            elif kind in ("world-events", "agent-events"):
                if events is not None:
                    ev = decode(data, run_id, Event)
                    if not _event_of_its_key(ev, kind, agent):
                        raise WireError("source", f"{ev.source[:40]!r} on {topic}")
                    events.append(ev)
        except WireError as exc:
            bad.add(topic, "", exc.reason)
    return count, samples.truncated


_WORLD_KINDS = ("state", "state-block", "control", "world-events")
"""Route kinds of the world's own keys."""


def _event_of_its_key(ev: Event, kind: str, agent: int | None) -> bool:
    """Whether an event says what its key may: the world's events are the world's; an
    agent's are its own (``source = "agent/<id>"``, about no other agent)."""
    if kind == "world-events":
        return ev.source == "world"
    claimed = ev.data.get("agent", agent)
    return ev.source == f"agent/{agent}" and type(claimed) is int and claimed == agent


def _read_commands(lay: _Layout, limit: int) -> dict[int, CommandLog]:
    """Every agent's commands among the first ``limit`` samples (:attr:`RunData.commands`)."""
    cmds = _Commands(lay.dim)
    _scan(lay, cmds, limit=limit)
    return cmds.logs()


def recorded_prediction(run_dir: Path, scen: Scenario) -> tuple[Any, str]:
    """A run's prediction and where it came from: the run's own ``prediction.json`` when
    the installed theory made it (``recorded``), else computed now from ``scen``
    (``recomputed: <why>``)."""
    from driftswarm.theory.predict import THEORY_VERSION, Prediction, predict

    path = run_dir / "prediction.json"
    if not path.exists():
        return predict(scen), "recomputed: the run recorded no prediction"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        return predict(scen), f"recomputed: prediction.json unreadable ({exc})"
    version = doc.get("theory_version") if isinstance(doc, dict) else None
    if version != THEORY_VERSION:
        return predict(scen), (f"recomputed: recorded by theory version {version}, "
                               f"installed {THEORY_VERSION}")
    try:
        return Prediction.from_json(doc), "recorded"
    except (KeyError, TypeError, ValueError) as exc:
        return predict(scen), f"recomputed: prediction.json malformed ({exc!r})"


def recorded_blocks(meta: dict[str, Any], ids: tuple[int, ...]) -> list[tuple[int, ...]]:
    """The run's hosting layout as its ``meta.json`` records it (``blocks``: the agent ids
    of each hosting process's batch); a recording made before ``blocks`` was written
    gives its ``agents_per_process`` to :func:`~driftswarm.schema.keys.host_blocks`."""
    if "blocks" in meta:
        return [tuple(int(a) for a in b) for b in meta["blocks"]]
    return host_blocks(ids, int(meta.get("agents_per_process", 1)))


def _ticks_expected(scen: Scenario, meta: dict[str, Any]) -> int:
    """States a run of this duration records (``duration / dt + 1``; 1 if unknown)."""
    try:
        duration = float(meta.get("duration") or scen.run.duration)
        ticks = round(duration / scen.run.dt) + 1
    except (TypeError, ValueError, ZeroDivisionError, OverflowError):
        return 1
    return max(1, ticks) if math.isfinite(ticks) else 1


class NotARunError(ValueError):
    """A path that is not a run directory (nor a run's ``run.mcap``)."""


def run_dir_of(path: str | Path) -> Path:
    """The run directory of ``path`` (a run directory or its ``run.mcap``).

    Raises
    ------
    NotARunError
        ``path`` holds no ``run.mcap`` (a run without ``meta.json`` still reads: a world
        killed mid-run leaves one behind).
    """
    p = Path(path)
    run_dir = p.parent if p.suffix == ".mcap" else p
    if not (run_dir / "run.mcap").is_file():
        raise NotARunError(f"{path}: not a run directory (no meta.json / run.mcap)")
    return run_dir


def load_run(path: str | Path) -> RunData:
    """Read a run directory (or its ``run.mcap``): version-1 and version-2 recordings
    alike (a batch's rows are each agent's commands, the state blocks of a tick one
    state; both are checked against the hosting layout the run recorded:
    :func:`recorded_blocks`).

    One pass over the file, which keeps the positions (growing arrays, filled state by
    state) and, of the commands, what :attr:`RunData.command_summary` needs (an agent
    index, ``|u|`` and the age per row: 18 bytes); :attr:`RunData.commands` reads the
    commands in a second pass, on first use.

    Raises
    ------
    NotARunError
        ``path`` is not a run (:func:`run_dir_of`).
    """
    run_dir = run_dir_of(path)
    scen = load_scenario(run_dir / "scenario.toml")
    meta_path = run_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    run_id = meta.get("run_id") or _guess_run_id(run_dir / "run.mcap")
    ids = tuple(scen.ids)
    lay = _Layout(run_dir / "run.mcap", run_id, ids, scen.dim, recorded_blocks(meta, ids))
    ticks = _ticks_expected(scen, meta)
    states = _States(scen.n, scen.dim, ticks)
    rows = _CommandRows(ids, ticks * scen.n)
    events: list[Event] = []
    bad = DropCounter()
    count, truncated = _scan(lay, rows, states, events, bad)
    t, tick, pos = states.arrays()
    summary = rows.summaries()
    del rows
    return RunData(
        path=run_dir, scenario=scen, meta=meta, t=t, ticks=tick, positions=pos,
        commands=LazyCommands(functools.partial(_read_commands, lay, count)),
        events=events, messages=count, truncated=truncated, undecodable=bad,
        command_summary=summary, headings=states.heads, body_velocities=states.vels)


def _guess_run_id(mcap_path: Path) -> str:
    for topic, _data, _t in Samples(mcap_path):
        parts = topic.split("/")
        if len(parts) > 2 and parts[0] == "driftswarm":
            return parts[1]
    raise ValueError(f"{mcap_path}: no driftswarm channel found")
