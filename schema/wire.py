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
    driftswarm/<run>/world/control      world → all: start / stop
    driftswarm/<run>/world/alive        liveliness token of the world
    driftswarm/<run>/world/info         queryable: pid, host, version
    driftswarm/<run>/world/events       world → all: joins, losses, warnings
    driftswarm/<run>/agent/<id>/cmd     agent → world: command for tick k
    driftswarm/<run>/agent/<id>/alive   liveliness token of agent <id>
    driftswarm/<run>/agent/<id>/info    queryable: pid, host, version
    driftswarm/<run>/agent/<id>/inject  queryable: live fault injection, acknowledged
    driftswarm/<run>/agent/<id>/events  agent → all: faults it applied live
    driftswarm/<run>/viewer/alive       liveliness token of a live viewer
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

VERSION = 1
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

    @property
    def all_agent_cmds(self) -> str:
        return f"{self.prefix}/agent/*/cmd"

    @property
    def all_agent_alive(self) -> str:
        return f"{self.prefix}/agent/*/alive"

    def agent_of(self, key: str) -> int | None:
        """The agent id in an ``agent/<id>/...`` key of this run, else None."""
        head = f"{self.prefix}/agent/"
        if not key.startswith(head):
            return None
        part = key[len(head):].split("/", 1)[0]
        return int(part) if part.isdigit() else None


class Route(NamedTuple):
    """What a key of the run carries, from :meth:`KeyRouter.route`.

    Attributes
    ----------
    kind : str
        ``state``, ``control``, ``world-events`` (the world's keys), ``cmd``,
        ``agent-events`` (an agent's), ``agent-other`` (another key under ``agent/``) or
        ``unknown`` (anything else of the run).
    agent : int or None
        The agent id of an ``agent/<id>/...`` key whose id is a number.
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


Message = State | Command | Control | Info | Event | Inject | Ack
_TYPES = {State: "state", Command: "cmd", Control: "control", Info: "info", Event: "event",
          Inject: "inject", Ack: "ack"}
_CLASSES = {name: cls for cls, name in _TYPES.items()}
_ACTIONS = ("start", "stop")


def _vec(a: NDArray[np.float64]) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def encode(msg: Message) -> bytes:
    """Serialize a message to msgpack bytes."""
    base: dict[str, Any] = {"v": VERSION, "type": _TYPES[type(msg)], "run": msg.run,
                            "t": float(msg.t)}
    if isinstance(msg, State):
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


M = TypeVar("M", State, Command, Control, Info, Event, Inject, Ack)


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
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=1 << 26,
                            max_str_len=1 << 16, max_array_len=1 << 20, max_map_len=64)
    except Exception as exc:  # msgpack raises many types; this is the one boundary
        raise WireError("msgpack", type(exc).__name__) from None
    if not isinstance(d, dict):
        raise WireError("schema", "not a map")
    if d.get("v") != VERSION:
        raise WireError("version", f"got {d.get('v')!r}, speak {VERSION}")
    kind = d.get("type")
    cls = _CLASSES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise WireError("type", f"unknown type {kind!r}")
    if expect is not None and cls is not expect:
        raise WireError("type", f"got {kind!r} where {_TYPES[expect]!r} belongs")
    if _get(d, "run", str) != run:
        raise WireError("run", f"message of run {d['run']!r}")
    t = _finite(d, "t")
    return _BODIES[cls](d, run, t, dim, ids)


def _state(d: dict[str, Any], run: str, t: float, dim: int | None,
           ids: tuple[int, ...] | None) -> State:
    tick = _get(d, "tick", int)
    mm = _get(d, "m", int)
    raw_ids = _get(d, "ids", list)
    if mm < 1 or (dim is not None and mm != dim):
        raise WireError("shape", f"dimension {mm}, expected {dim}")
    if not all(type(i) is int for i in raw_ids):  # bool is not an id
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

    def add(self, key: str, source: str, reason: str) -> int:
        """Count one drop and return the running total for that (key, source, reason)."""
        k = (key, source, reason)
        self.counts[k] += 1
        return self.counts[k]

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_list(self) -> list[dict[str, Any]]:
        """JSON-ready rows ``{key, source, reason, count}``."""
        return [{"key": k, "source": s, "reason": r, "count": c}
                for (k, s, r), c in sorted(self.counts.items())]
