"""The wire: key expressions, message types, and msgpack encode/decode.

This is the only module that knows how bytes on the bus look. Every message is a msgpack
map with string keys, carrying a schema version ``v``, its ``type``, the ``run`` id and the
simulation time ``t`` (seconds). Vectors travel as little-endian float64 bytes, so they
are exact and cheap. :func:`decode` validates everything (version, type, run, shapes,
finiteness) and raises :class:`WireError` with a short reason; callers drop and count.
Never pickle.

Key layout (everything one agent may publish is under its own prefix, the world's
under the world's, so routers can confine each with access control)::

    driftswarm/<run>/world/state        world → all: true positions at tick k
    driftswarm/<run>/world/state/<b>    world → who senses them: the positions of block b
    driftswarm/<run>/world/control      world → all: start / stop
    driftswarm/<run>/world/alive        liveliness token of the world
    driftswarm/<run>/world/info         queryable: pid, host, version
    driftswarm/<run>/world/events       world → all: joins, losses, warnings
    driftswarm/<run>/agent/<id>/cmd     agent → world: command for tick k
    driftswarm/<run>/agent/<id>/alive   liveliness token of agent <id>
    driftswarm/<run>/agent/<id>/info    queryable: pid, host, version
    driftswarm/<run>/agent/<id>/inject  queryable: live fault injection, acknowledged
    driftswarm/<run>/agent/<id>/events  agent → all: faults it applied live
    driftswarm/<run>/host/<h>/cmd       hosting process h → world: its agents' commands
    driftswarm/<run>/host/<h>/info      queryable: pid, host, version, its agents
    driftswarm/<run>/host/<h>/alive/<id>  liveliness token of agent <id>, hosted in block h
    driftswarm/<run>/viewer/alive       liveliness token of a live viewer

Schema versions: version 1 has the message types ``state``, ``cmd``, ``control``,
``info``, ``event``, ``inject`` and ``ack``; version 2 (:data:`VERSION`) adds ``batch``
(:class:`Batch`: the commands of every agent of one hosting process for one tick, as
arrays). Each message carries the version that introduced its type, so the bytes of a
version-1 type are unchanged; the decoder reads both versions.

Hosting processes: with ``K`` agents per process, process ``h`` hosts the agents of
block ``h`` of :func:`host_blocks` (the scenario's ids in order, ``K`` at a time). The
world knows the blocks, so a batch on ``host/<h>/cmd`` may only carry rows of block
``h``'s agents; other rows are dropped and counted (``not-owned``). With more than one
agent per process the world also partitions its state by the same blocks: each tick it
publishes block b's positions on ``world/state/<b>`` (a :class:`State` carrying that
block's ids), and every process subscribes only to the blocks holding the agents its own
agents sense (:class:`StateAssembler` puts them back together). Each agent of block h
keeps its own liveliness token, under ``host/<h>/alive/<id>``: Zenoh 1.10.2's router
spends time proportional to a key's siblings on each token that a wildcard liveliness
subscriber matches, so 10⁴ tokens side by side under ``agent/`` took 7.4 s to reach the
world and the same tokens in blocks of 625 took 2.1 s (measured with zenoh alone). An
agent alone in its process (or restarted alone) uses ``agent/<id>/alive``.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, NamedTuple, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

VERSION = 2
"""The wire schema version this code speaks (recorded in meta.json as ``wire_version``)."""
VERSIONS = (1, 2)
"""Versions the decoder reads."""
ROOT = "driftswarm"
_RUN_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

FloatArray = NDArray[np.float64]


class WireError(ValueError):
    """A message failed to decode or validate. ``reason`` is a short stable label."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def check_run_id(run_id: str) -> str:
    """Validate a run id (1-64 of ``[A-Za-z0-9_-]``) and return it."""
    if not _RUN_RE.match(run_id):
        raise ValueError(f"run id {run_id!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    return run_id


def run_id_from_name(name: str) -> str:
    """A run id made from a scenario name (characters outside ``[A-Za-z0-9_-]`` become
    ``-``, at most 40 of them; ``run`` if nothing is left)."""
    return re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-")[:40] or "run"


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        check_run_id(self.run)

    @property
    def prefix(self) -> str:
        """``driftswarm/<run>``."""
        return f"{ROOT}/{self.run}"

    @property
    def everything(self) -> str:
        """Every key of the run (for recording)."""
        return f"{self.prefix}/**"

    @property
    def world_state(self) -> str:
        return f"{self.prefix}/world/state"

    def world_state_block(self, block: int) -> str:
        """Key of the positions of state block ``block`` (more than one agent per process)."""
        return f"{self.prefix}/world/state/{block}"

    @property
    def world_control(self) -> str:
        return f"{self.prefix}/world/control"

    @property
    def world_alive(self) -> str:
        return f"{self.prefix}/world/alive"

    @property
    def world_info(self) -> str:
        return f"{self.prefix}/world/info"

    @property
    def world_events(self) -> str:
        return f"{self.prefix}/world/events"

    @property
    def viewer_alive(self) -> str:
        """Liveliness token of a live viewer (the world may wait for it at startup)."""
        return f"{self.prefix}/viewer/alive"

    def agent_prefix(self, agent: int) -> str:
        return f"{self.prefix}/agent/{agent}"

    def agent_cmd(self, agent: int) -> str:
        return f"{self.agent_prefix(agent)}/cmd"

    def agent_alive(self, agent: int) -> str:
        return f"{self.agent_prefix(agent)}/alive"

    def agent_info(self, agent: int) -> str:
        return f"{self.agent_prefix(agent)}/info"

    def agent_inject(self, agent: int) -> str:
        return f"{self.agent_prefix(agent)}/inject"

    def agent_events(self, agent: int) -> str:
        return f"{self.agent_prefix(agent)}/events"

    def host_info(self, host: int) -> str:
        """Queryable of hosting process ``host``: pid, host, version, its agents."""
        return f"{self.prefix}/host/{host}/info"

    def host_cmd(self, host: int) -> str:
        """Key of hosting process ``host``'s command batches."""
        return f"{self.prefix}/host/{host}/cmd"

    @property
    def all_agent_cmds(self) -> str:
        return f"{self.prefix}/agent/*/cmd"

    def host_alive(self, host: int, agent: int) -> str:
        """Liveliness token of agent ``agent`` hosted in block ``host``."""
        return f"{self.prefix}/host/{host}/alive/{agent}"

    @property
    def all_agent_alive(self) -> str:
        return f"{self.prefix}/agent/*/alive"

    @property
    def all_host_alive(self) -> str:
        return f"{self.prefix}/host/*/alive/*"

    def alive_of(self, key: str) -> tuple[int, int | None] | None:
        """(agent, hosting block or None) of a liveliness token key of this run
        (``agent/<id>/alive`` or ``host/<h>/alive/<id>``), else None."""
        rest = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else ""
        parts = rest.split("/")
        if len(parts) == 3 and parts[0] == "agent" and parts[2] == "alive" \
                and parts[1].isdigit():
            return int(parts[1]), None
        if len(parts) == 4 and parts[0] == "host" and parts[2] == "alive" \
                and parts[1].isdigit() and parts[3].isdigit():
            return int(parts[3]), int(parts[1])
        return None

    def agent_of(self, key: str) -> int | None:
        """The agent id in an ``agent/<id>/...`` key of this run, else None."""
        head = f"{self.prefix}/agent/"
        if not key.startswith(head):
            return None
        part = key[len(head):].split("/", 1)[0]
        return int(part) if part.isdigit() else None


def host_blocks(ids: Iterable[int], per_process: int) -> list[tuple[int, ...]]:
    """The agent ids each hosting process owns: ``ids`` (scenario order) ``per_process``
    at a time; block ``h`` belongs to hosting process ``h``."""
    seq = list(ids)
    k = max(1, int(per_process))
    return [tuple(seq[i:i + k]) for i in range(0, len(seq), k)]


def blocks_of_rows(rows: NDArray[np.intp], per_process: int) -> list[int]:
    """The state blocks holding scenario indices ``rows`` (block b: indices b·K … b·K+K−1)."""
    return sorted({int(r) // max(1, int(per_process)) for r in np.asarray(rows).ravel()})


ROWS_REMEMBERED = 4096
"""Distinct blocks whose rows a :class:`StateAssembler` remembers (then it starts over)."""


class StateAssembler:
    """Whole states from the world's state blocks (pure).

    Parameters
    ----------
    run : str
    ids : sequence of int, length n
        The scenario's ids in order.
    m : int
    needed : ndarray of int, optional
        The scenario indices that must be filled before a state is complete (default:
        all); rows outside it are NaN in the states returned.
    keep : int
        Incomplete ticks kept at most (the oldest is dropped first); a completed tick
        drops every older incomplete one.
    """

    def __init__(self, run: str, ids: Iterable[int], m: int,
                 needed: NDArray[np.intp] | None = None, keep: int = 4) -> None:
        self.run, self.ids, self.m = run, tuple(ids), m
        n = len(self.ids)
        arr = np.array(self.ids, dtype=np.int64)
        self._perm = np.argsort(arr, kind="stable")
        self._sorted = arr[self._perm]
        self.needed = np.zeros(n, dtype=bool)
        self.needed[np.arange(n) if needed is None else np.asarray(needed, dtype=np.intp)] = True
        self._n_needed = int(self.needed.sum())
        self.keep = keep
        self._pending: dict[int, _Pending] = {}
        self._rows: dict[tuple[int, ...], NDArray[np.intp] | slice] = {}

    def add(self, st: State) -> State | None:
        """Add one block (a :class:`State` with some of the ids); returns the whole state
        of its tick once every needed row is in, else None.

        Raises
        ------
        WireError
            ``unknown-agent``: the block names an id outside the scenario;
            ``time-mismatch``: it disagrees with its tick's other blocks on ``t``.
        """
        rows = self._rows.get(st.ids)
        if rows is None:
            rows = self._rows_of(st.ids)
        entry = self._pending.get(st.tick)
        if entry is None:
            if len(self._pending) >= self.keep:
                del self._pending[min(self._pending)]
            entry = _Pending(np.full((len(self.ids), self.m), np.nan),
                             np.zeros(len(self.ids), bool), st.t, st.final)
            self._pending[st.tick] = entry
        if st.t != entry.t:
            raise WireError("time-mismatch",
                            f"block of tick {st.tick} at t={st.t!r}, not {entry.t!r}")
        entry.pos[rows] = st.positions
        fresh = ~entry.got[rows]
        entry.filled += int(np.count_nonzero(fresh & self.needed[rows]))
        entry.got[rows] = True
        if entry.filled < self._n_needed:
            return None
        for k in [k for k in self._pending if k <= st.tick]:
            del self._pending[k]
        return State(self.run, st.tick, entry.t, self.ids, entry.pos, entry.final or st.final)

    def _rows_of(self, block: tuple[int, ...]) -> NDArray[np.intp] | slice:
        """The scenario indices of a block's ids (remembered: blocks recur every tick)."""
        ids = np.array(block, dtype=np.int64)
        at = np.searchsorted(self._sorted, ids)
        at = np.minimum(at, len(self._sorted) - 1)
        if len(ids) and not np.array_equal(self._sorted[at], ids):
            raise WireError("unknown-agent", "a state block names ids outside the scenario")
        if len(self._rows) >= ROWS_REMEMBERED:
            self._rows.clear()
        idx: NDArray[np.intp] = self._perm[at]
        rows: NDArray[np.intp] | slice = idx
        if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
            rows = slice(int(idx[0]), int(idx[0]) + len(idx))  # a run of the scenario
        self._rows[block] = rows
        return rows


@dataclass
class _Pending:
    """An incomplete tick of :class:`StateAssembler`: its positions so far, which rows
    are in, its time and ``final`` flag (of its first block), and how many needed rows
    are in."""

    pos: FloatArray
    got: NDArray[np.bool_]
    t: float
    final: bool
    filled: int = 0


class Route(NamedTuple):
    """What a key of the run carries, from :meth:`KeyRouter.route`.

    Attributes
    ----------
    kind : str
        ``state``, ``control``, ``world-events`` (the world's keys), ``cmd``,
        ``agent-events`` (an agent's), ``agent-other`` (another key under ``agent/``),
        ``batch`` (``host/<h>/cmd``), ``state-block`` (``world/state/<b>``) or
        ``unknown`` (anything else of the run).
    agent : int or None
        The agent id of an ``agent/<id>/...`` key whose id is a number; for ``batch``,
        the hosting process's index ``h``; for ``state-block``, the block ``b``.
    source : str
        Who the key says sent it, for drop counts: the id segment of an agent key,
        ``world?`` for the world's keys, ``?`` otherwise.
    """

    kind: str
    agent: int | None
    source: str


class KeyRouter:
    """The one place that maps a key of a run to what it carries.

    The run's fixed keys (the world's, and each known agent's ``cmd`` and ``events``) are
    looked up in one dict: a command costs one lookup on the world's hot path.

    Parameters
    ----------
    keys : Keys
    ids : iterable of int
        The scenario's agent ids (other numeric ids are parsed, not looked up).
    """

    def __init__(self, keys: Keys, ids: Iterable[int] = ()) -> None:
        self.keys = keys
        self._head = f"{keys.prefix}/agent/"
        self._host_head = f"{keys.prefix}/host/"
        self._block_head = f"{keys.world_state}/"
        self._exact: dict[str, Route] = {
            keys.world_state: Route("state", None, "world?"),
            keys.world_control: Route("control", None, "world?"),
            keys.world_events: Route("world-events", None, "world?"),
        }
        for a in ids:
            self._exact[keys.agent_cmd(a)] = Route("cmd", a, str(a))
            self._exact[keys.agent_events(a)] = Route("agent-events", a, str(a))

    def route(self, key: str) -> Route:
        """What ``key`` carries."""
        found = self._exact.get(key)
        if found is not None:
            return found
        if key.startswith(self._block_head):
            part = key[len(self._block_head):]
            if part.isdigit():
                return Route("state-block", int(part), "world?")
            return Route("unknown", None, "?")
        if key.startswith(self._host_head):
            parts = key[len(self._host_head):].split("/")
            if len(parts) == 2 and parts[1] == "cmd" and parts[0].isdigit():
                return Route("batch", int(parts[0]), f"host/{parts[0]}")
            return Route("unknown", None, "?")
        if not key.startswith(self._head):
            return Route("unknown", None, "?")
        rest = key[len(self._head):].split("/")
        src = rest[0]
        agent = int(src) if src.isdigit() else None
        if agent is not None and len(rest) == 2 and rest[1] in ("cmd", "events"):
            return Route("cmd" if rest[1] == "cmd" else "agent-events", agent, src)
        return Route("agent-other", agent, src)


# --- messages ------------------------------------------------------------------------

@dataclass(frozen=True)
class State:
    """True positions at tick ``tick`` (world → all).

    Attributes
    ----------
    tick : int
    t : float
        Simulation time (s).
    ids : tuple of int
        Agent ids, in scenario order.
    positions : ndarray, shape (n, m)
    final : bool
        True on the last state of the run.
    """

    run: str
    tick: int
    t: float
    ids: tuple[int, ...]
    positions: FloatArray
    final: bool = False


@dataclass(frozen=True)
class Command:
    """An agent's velocity command (agent → world).

    Attributes
    ----------
    agent : int
    tick : int
        Tick of the newest state the command was computed from.
    t : float
        Simulation time of that state (s).
    u : ndarray, shape (m,)
        Commanded velocity (units / s).
    age : float
        Age of the oldest data used, in simulation seconds (realtime mode).
    seq : int
        The agent's own command counter.
    """

    run: str
    agent: int
    tick: int
    t: float
    u: FloatArray
    age: float = 0.0
    seq: int = 0


@dataclass(frozen=True)
class Control:
    """Run control (world → all): ``action`` is ``"start"`` or ``"stop"``."""

    run: str
    action: str
    t: float
    reason: str = ""


@dataclass(frozen=True)
class Info:
    """A process's identity (reply to an ``info`` query)."""

    run: str
    role: str
    agent: int | None
    pid: int
    host: str
    version: str
    t: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Event:
    """Something that happened (agent joined or left, a warning, a fault)."""

    run: str
    source: str
    kind: str
    t: float
    text: str = ""
    data: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Inject:
    """A live fault request (``driftswarm inject`` → agent). ``fault`` holds the fields
    of a ``[[faults]]`` table; ``at`` may be absent (now), ``duration`` replaces ``until``."""

    run: str
    t: float
    fault: dict[str, Any]


@dataclass(frozen=True)
class Ack:
    """An agent's answer to :class:`Inject`: applied (with its sim time) or refused."""

    run: str
    t: float
    ok: bool
    text: str = ""


@dataclass(frozen=True)
class Batch:
    """The commands of several agents of one hosting process (hosting process → world),
    one row per agent (schema version 2).

    Attributes
    ----------
    host : int
        The hosting process's index (its block of :func:`host_blocks`).
    t : float
        Simulation time of the newest state the rows answer (s).
    ids : ndarray of int64, shape (k,)
        Agent ids, one per row.
    ticks : ndarray of int64, shape (k,)
        Tick of the state each row was computed from.
    ts : ndarray, shape (k,)
        Simulation time of that state (s).
    u : ndarray, shape (k, m)
        Commanded velocities (units / s).
    ages : ndarray, shape (k,)
        Age of the oldest data each row used (simulation s).
    seq : int
        The hosting process's own batch counter.
    """

    run: str
    host: int
    t: float
    ids: NDArray[np.int64]
    ticks: NDArray[np.int64]
    ts: FloatArray
    u: FloatArray
    ages: FloatArray
    seq: int = 0

    def __len__(self) -> int:
        return len(self.ids)


Message = State | Command | Control | Info | Event | Inject | Ack | Batch
_TYPES = {State: "state", Command: "cmd", Control: "control", Info: "info", Event: "event",
          Inject: "inject", Ack: "ack", Batch: "batch"}
_SINCE = {"batch": 2}
"""Message type → the schema version that introduced it (1 if absent)."""
_CLASSES = {name: cls for cls, name in _TYPES.items()}
_ACTIONS = ("start", "stop")


def _vec(a: NDArray[np.float64]) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _ivec(a: NDArray[np.int64]) -> bytes:
    return np.ascontiguousarray(a, dtype="<i8").tobytes()


def encode(msg: Message) -> bytes:
    """Serialize a message to msgpack bytes (``v``: the version that introduced its type)."""
    kind = _TYPES[type(msg)]
    base: dict[str, Any] = {"v": _SINCE.get(kind, 1), "type": kind, "run": msg.run,
                            "t": float(msg.t)}
    if isinstance(msg, Batch):
        u = np.asarray(msg.u, dtype=np.float64)
        base.update(host=int(msg.host), m=int(u.shape[1]), ids=_ivec(msg.ids),
                    ticks=_ivec(msg.ticks), ts=_vec(msg.ts), u=_vec(u), ages=_vec(msg.ages),
                    seq=int(msg.seq))
    elif isinstance(msg, State):
        pos = np.asarray(msg.positions, dtype=np.float64)
        base.update(tick=int(msg.tick), ids=list(msg.ids), m=int(pos.shape[1]),
                    p=_vec(pos), final=bool(msg.final))
    elif isinstance(msg, Command):
        base.update(agent=int(msg.agent), tick=int(msg.tick), u=_vec(msg.u),
                    age=float(msg.age), seq=int(msg.seq))
    elif isinstance(msg, Control):
        base.update(action=msg.action, reason=msg.reason)
    elif isinstance(msg, Event):
        base.update(source=msg.source, kind=msg.kind, text=msg.text, data=msg.data)
    elif isinstance(msg, Inject):
        base.update(fault=msg.fault)
    elif isinstance(msg, Ack):
        base.update(ok=bool(msg.ok), text=msg.text)
    else:
        base.update(role=msg.role, agent=msg.agent, pid=int(msg.pid), host=msg.host,
                    version=msg.version, extra=msg.extra)
    return bytes(msgpack.packb(base, use_bin_type=True))


_MISSING = object()


def _get(d: dict[str, Any], key: str, kind: type | tuple[type, ...]) -> Any:
    val = d.get(key, _MISSING)
    if type(val) is kind:  # the common case; a bool only passes where bool is asked for
        return val
    if val is _MISSING:
        raise WireError("schema", f"missing field {key!r}")
    if isinstance(val, bool) and kind is not bool and bool not in (
            kind if isinstance(kind, tuple) else (kind,)):
        raise WireError("schema", f"field {key!r} has type bool")
    if not isinstance(val, kind):
        raise WireError("schema", f"field {key!r} has type {type(val).__name__}")
    return val


def _finite(d: dict[str, Any], key: str) -> float:
    val = d.get(key)
    if type(val) is not float:
        val = float(_get(d, key, (int, float)))
    if not math.isfinite(val):
        raise WireError("non-finite", f"field {key!r}")
    return val


def _array(d: dict[str, Any], key: str, count: int) -> FloatArray:
    raw = _get(d, key, bytes)
    if len(raw) != 8 * count:
        raise WireError("shape", f"field {key!r} has {len(raw) // 8} values, expected {count}")
    arr = np.frombuffer(raw, dtype="<f8")
    if not np.isfinite(arr).all():
        raise WireError("non-finite", f"field {key!r}")
    return arr.astype(np.float64)  # a writable copy in native byte order


M = TypeVar("M", State, Command, Control, Info, Event, Inject, Ack, Batch)


def decode(payload: bytes, run: str, expect: type[M], *, dim: int | None = None,
           ids: tuple[int, ...] | None = None) -> M:
    """Decode and validate one message of type ``expect`` (see :func:`decode_any`)."""
    msg = decode_any(payload, run, expect, dim=dim, ids=ids)
    assert isinstance(msg, expect)
    return msg


def decode_any(payload: bytes, run: str, expect: type[Message] | None = None, *,
               dim: int | None = None, ids: tuple[int, ...] | None = None) -> Message:
    """Decode and validate one message.

    Parameters
    ----------
    payload : bytes
    run : str
        Expected run id; another run's messages are rejected.
    expect : message class, optional
        The type this key carries.
    dim : int, optional
        Expected dimension m (vectors are checked against it).
    ids : tuple of int, optional
        Known agent ids: a state must carry exactly these, a command one of them.

    Raises
    ------
    WireError
        ``reason`` is one of ``msgpack``, ``schema``, ``version``, ``type``, ``run``,
        ``non-finite``, ``shape``, ``unknown-agent``.
    """
    d, cls, t = _header(payload, run, expect)
    if cls is Batch:
        return _batch(d, run, t, dim, None, None)[0]
    return _BODIES[cls](d, run, t, dim, ids)


def _header(payload: bytes, run: str, expect: type[Message] | None
            ) -> tuple[dict[str, Any], type, float]:
    """Unpack and check the common header: (the map, the message class, ``t``)."""
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=1 << 26,
                            max_str_len=1 << 16, max_array_len=1 << 20, max_map_len=64)
    except Exception as exc:  # msgpack raises many types; this is the one boundary
        raise WireError("msgpack", type(exc).__name__) from None
    if not isinstance(d, dict):
        raise WireError("schema", "not a map")
    v = d.get("v")
    if type(v) is not int or v not in VERSIONS:
        raise WireError("version", f"got {v!r}, speak {VERSIONS}")
    kind = d.get("type")
    cls = _CLASSES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise WireError("type", f"unknown type {kind!r}")
    since = _SINCE.get(str(kind), 1)
    if v < since:
        raise WireError("version", f"type {kind!r} needs version {since}, got {v}")
    if expect is not None and cls is not expect:
        raise WireError("type", f"got {kind!r} where {_TYPES[expect]!r} belongs")
    if _get(d, "run", str) != run:
        raise WireError("run", f"message of run {d['run']!r}")
    return d, cls, _finite(d, "t")


BATCH_TIME_TOL = 1e-6
"""Relative tolerance between a batch row's time and ``tick * dt``."""


def decode_batch(payload: bytes, run: str, *, dim: int | None = None,
                 owned: NDArray[np.int64] | None = None, dt: float | None = None
                 ) -> tuple[Batch, Counter[str]]:
    """Decode a :class:`Batch`, validated as arrays: the rows that fail are dropped.

    Parameters
    ----------
    payload : bytes
    run : str
        Expected run id.
    dim : int, optional
        Expected dimension m.
    owned : ndarray of int, optional
        The agent ids the sending hosting process owns; rows of other ids are dropped
        (``not-owned``).
    dt : float, optional
        The scenario's step (s): a row whose time is not ``tick * dt`` is dropped
        (``time-mismatch``).

    Returns
    -------
    batch : Batch
        The rows that passed, in their order.
    dropped : Counter
        Dropped rows by reason: ``non-finite`` (u, time or age), ``tick`` (negative),
        ``time-mismatch``, ``not-owned``, ``duplicate`` (an id already in the batch).
        Each dropped row is counted once, under the first reason in that order.

    Raises
    ------
    WireError
        The batch as a whole is malformed (the reasons of :func:`decode_any`, and
        ``shape`` when the arrays do not agree in length); nothing of it is used.
    """
    d, _cls, t = _header(payload, run, Batch)
    return _batch(d, run, t, dim, owned, dt)


def _ints(d: dict[str, Any], key: str) -> NDArray[np.int64]:
    raw = _get(d, key, bytes)
    if len(raw) % 8:
        raise WireError("shape", f"field {key!r} is {len(raw)} bytes, not whole int64s")
    return np.frombuffer(raw, dtype="<i8").astype(np.int64)


def _floats(d: dict[str, Any], key: str, count: int) -> FloatArray:
    raw = _get(d, key, bytes)
    if len(raw) != 8 * count:
        raise WireError("shape", f"field {key!r} has {len(raw) // 8} values, expected {count}")
    return np.frombuffer(raw, dtype="<f8").astype(np.float64)


def _batch(d: dict[str, Any], run: str, t: float, dim: int | None,
           owned: NDArray[np.int64] | None, dt: float | None) -> tuple[Batch, Counter[str]]:
    host = _get(d, "host", int)
    mm = _get(d, "m", int)
    if host < 0:
        raise WireError("schema", f"host {host}")
    if mm < 1 or (dim is not None and mm != dim):
        raise WireError("shape", f"dimension {mm}, expected {dim}")
    ids = _ints(d, "ids")
    ticks = _ints(d, "ticks")
    k = len(ids)
    if len(ticks) != k:
        raise WireError("shape", f"{len(ticks)} ticks for {k} ids")
    ts = _floats(d, "ts", k)
    ages = _floats(d, "ages", k)
    u = _floats(d, "u", k * mm).reshape(k, mm)
    seq = _get(d, "seq", int)
    dropped: Counter[str] = Counter()
    bad = np.zeros(k, dtype=bool)

    def rule(reason: str, fails: NDArray[np.bool_]) -> None:
        new = fails & ~bad
        count = int(new.sum())
        if count:
            dropped[reason] += count
            bad[new] = True

    # each rule is first checked on the whole batch, cheaply: most batches pass them all
    if not (np.isfinite(u).all() and np.isfinite(ts).all() and np.isfinite(ages).all()):
        rule("non-finite", ~(np.isfinite(u).all(axis=1) & np.isfinite(ts) & np.isfinite(ages)))
    if k and int(ticks.min()) < 0:
        rule("tick", ticks < 0)
    if dt is not None:
        with np.errstate(invalid="ignore"):
            rule("time-mismatch", ~(np.abs(ts - ticks * dt)
                                    <= BATCH_TIME_TOL * np.maximum(1.0, np.abs(ts))))
    if owned is not None:
        own = np.asarray(owned, dtype=np.int64)
        if not (len(own) == k and bool((own == ids).all())):  # else: exactly its own ids
            rule("not-owned", ~_member(ids, own))
    if k > 1:
        keep = np.flatnonzero(~bad)
        kept = ids[keep]
        if not bool(np.all(kept[1:] > kept[:-1])):  # increasing ids: no duplicate
            first = np.zeros(k, dtype=bool)
            _, at = np.unique(kept, return_index=True)
            first[keep[at]] = True
            rule("duplicate", ~first)
    if dropped:
        ok = ~bad
        ids, ticks, ts, u, ages = ids[ok], ticks[ok], ts[ok], u[ok], ages[ok]
    return Batch(run, host, t, ids, ticks, ts, u, ages, seq), dropped


def _member(ids: NDArray[np.int64], owned: NDArray[np.int64]) -> NDArray[np.bool_]:
    """``numpy.isin(ids, owned)``, by a binary search in ``owned`` sorted."""
    if len(owned) == 0:
        return np.zeros(len(ids), dtype=bool)
    srt = np.sort(owned)
    at = np.minimum(np.searchsorted(srt, ids), len(srt) - 1)
    return np.asarray(srt[at] == ids)


def _state(d: dict[str, Any], run: str, t: float, dim: int | None,
           ids: tuple[int, ...] | None) -> State:
    tick = _get(d, "tick", int)
    mm = _get(d, "m", int)
    raw_ids = _get(d, "ids", list)
    if mm < 1 or (dim is not None and mm != dim):
        raise WireError("shape", f"dimension {mm}, expected {dim}")
    if not set(map(type, raw_ids)) <= {int}:  # bool is not an id
        raise WireError("schema", "ids must be integers")
    sid = tuple(raw_ids)
    if ids is not None and sid != ids:
        raise WireError("unknown-agent", "state ids differ from the scenario's")
    pos = _array(d, "p", len(sid) * mm).reshape(len(sid), mm)
    return State(run, tick, t, sid, pos, bool(_get(d, "final", bool)))


def _command(d: dict[str, Any], run: str, t: float, dim: int | None,
             ids: tuple[int, ...] | None) -> Command:
    agent = _get(d, "agent", int)
    if ids is not None and agent not in ids:
        raise WireError("unknown-agent", f"agent {agent}")
    if dim is None:
        raw = _get(d, "u", bytes)
        dim = len(raw) // 8
    u = _array(d, "u", dim)
    return Command(run, agent, _get(d, "tick", int), t, u, _finite(d, "age"),
                   _get(d, "seq", int))


def _control(d: dict[str, Any], run: str, t: float, dim: int | None,
             ids: tuple[int, ...] | None) -> Control:
    action = _get(d, "action", str)
    if action not in _ACTIONS:
        raise WireError("schema", f"unknown action {action!r}")
    return Control(run, action, t, _get(d, "reason", str))


def _event(d: dict[str, Any], run: str, t: float, dim: int | None,
           ids: tuple[int, ...] | None) -> Event:
    return Event(run, _get(d, "source", str), _get(d, "kind", str), t,
                 _get(d, "text", str), _get(d, "data", dict))


def _inject(d: dict[str, Any], run: str, t: float, dim: int | None,
            ids: tuple[int, ...] | None) -> Inject:
    return Inject(run, t, _get(d, "fault", dict))


def _ack(d: dict[str, Any], run: str, t: float, dim: int | None,
         ids: tuple[int, ...] | None) -> Ack:
    return Ack(run, t, _get(d, "ok", bool), _get(d, "text", str))


def _info(d: dict[str, Any], run: str, t: float, dim: int | None,
          ids: tuple[int, ...] | None) -> Info:
    agent_v = d.get("agent")
    if agent_v is not None and (not isinstance(agent_v, int) or isinstance(agent_v, bool)):
        raise WireError("schema", "agent must be an integer or nil")
    return Info(run, _get(d, "role", str), agent_v, _get(d, "pid", int), _get(d, "host", str),
                _get(d, "version", str), t, _get(d, "extra", dict))


_BODIES: dict[type, Callable[..., Message]] = {
    State: _state, Command: _command, Control: _control, Event: _event, Inject: _inject,
    Ack: _ack, Info: _info}
"""Message class → the decoder of its own fields (after the common header)."""


def peek(payload: bytes) -> dict[str, Any] | None:
    """Best-effort look at a payload's header (for recording): ``t``, ``type`` or None."""
    try:
        d = msgpack.unpackb(payload, raw=False, max_map_len=64)
    except Exception:
        return None
    return d if isinstance(d, dict) else None


class DropCounter:
    """Counts malformed messages per (key, source, reason). Thread-safe enough for
    counting from zenoh callbacks (``Counter`` updates under the GIL)."""

    def __init__(self) -> None:
        self.counts: Counter[tuple[str, str, str]] = Counter()

    def add(self, key: str, source: str, reason: str, count: int = 1) -> int:
        """Count ``count`` drops (one message, or rows of a batch) and return the running
        total for that (key, source, reason)."""
        k = (key, source, reason)
        self.counts[k] += count
        return self.counts[k]

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_list(self) -> list[dict[str, Any]]:
        """JSON-ready rows ``{key, source, reason, count}``."""
        return [{"key": k, "source": s, "reason": r, "count": c}
                for (k, s, r), c in sorted(self.counts.items())]
