"""msgpack encode and decode of every message: the only module that knows the bytes on the bus.

Vectors travel as little-endian float64 (int64 for ids) bytes, so they are exact and
cheap. :func:`decode` validates everything (version, type, run, shapes, finiteness) and
raises :class:`~driftswarm.schema.messages.WireError` with a short reason; callers drop
and count. Never pickle.
"""

from __future__ import annotations

import math
import struct
from collections import Counter
from collections.abc import Callable
from typing import Any, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.messages import (
    VERSIONS,
    Ack,
    Batch,
    Command,
    Control,
    Event,
    Info,
    Inject,
    Message,
    State,
    WireError,
)

FloatArray = NDArray[np.float64]


_TYPES = {State: "state", Command: "cmd", Control: "control", Info: "info", Event: "event",
          Inject: "inject", Ack: "ack", Batch: "batch"}
_SINCE = {"batch": 2, "control": 3, "inject": 3}
"""Message type → the schema version of its current form (1 if absent): ``batch`` came
with version 2; ``control`` (``seq``) and ``inject`` (``nonce``) took their form in 3."""
_CLASSES = {name: cls for cls, name in _TYPES.items()}
_SINCE_OF = {cls: _SINCE.get(name, 1) for cls, name in _TYPES.items()}
"""Message class → the schema version of its current form."""
_ACTIONS = ("start", "stop")


def _vec(a: NDArray[np.float64]) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def _ivec(a: NDArray[np.int64]) -> bytes:
    return np.ascontiguousarray(a, dtype="<i8").tobytes()


def encode(msg: Message) -> bytes:
    """Serialize a message to msgpack bytes (``v``: the version of its type's current form)."""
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
        if msg.headings is not None:
            base["h"] = _vec(msg.headings)
        if msg.velocities is not None:
            base["vel"] = _vec(msg.velocities)
    elif isinstance(msg, Command):
        base.update(agent=int(msg.agent), tick=int(msg.tick), u=_vec(msg.u),
                    age=float(msg.age), seq=int(msg.seq))
    elif isinstance(msg, Control):
        base.update(action=msg.action, reason=msg.reason, seq=int(msg.seq))
    elif isinstance(msg, Event):
        base.update(source=msg.source, kind=msg.kind, text=msg.text, data=msg.data)
    elif isinstance(msg, Inject):
        base.update(fault=msg.fault, nonce=int(msg.nonce))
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


_FEW = 32
"""Up to this many values, :func:`_array` checks finiteness in Python, not numpy."""


def _array(d: dict[str, Any], key: str, count: int) -> FloatArray:
    raw = d.get(key)
    if type(raw) is not bytes:
        raw = _get(d, key, bytes)
    if len(raw) != 8 * count:
        raise WireError("shape", f"field {key!r} has {len(raw) // 8} values, expected {count}")
    if count <= _FEW:  # a few values (a command, a small state): checked as Python floats
        vals = struct.unpack(f"<{count}d", raw)
        if not all(map(math.isfinite, vals)):
            raise WireError("non-finite", f"field {key!r}")
        return np.array(vals, dtype=np.float64)
    arr = np.frombuffer(raw, dtype="<f8").astype(np.float64)  # writable, native order
    if not np.isfinite(arr).all():
        raise WireError("non-finite", f"field {key!r}")
    return arr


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
    since = _SINCE_OF[cls]
    if v < since:
        raise WireError("version", f"type {kind!r} needs version {since}, got {v}")
    if expect is not None and cls is not expect:
        raise WireError("type", f"got {kind!r} where {_TYPES[expect]!r} belongs")
    got = d.get("run")
    if type(got) is not str:
        got = _get(d, "run", str)
    if got != run:
        raise WireError("run", f"message of run {got!r}")
    t = d.get("t")
    if type(t) is not float or not math.isfinite(t):  # the common case first, then _finite
        t = _finite(d, "t")
    return d, cls, t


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
    heads = _array(d, "h", len(sid)) if "h" in d else None
    vel = _array(d, "vel", len(sid) * mm).reshape(len(sid), mm) if "vel" in d else None
    return State(run, tick, t, sid, pos, bool(_get(d, "final", bool)), heads, vel)


def _command(d: dict[str, Any], run: str, t: float, dim: int | None,
             ids: tuple[int, ...] | None) -> Command:
    agent, tick, seq, age = d.get("agent"), d.get("tick"), d.get("seq"), d.get("age")
    if type(agent) is not int:
        agent = _get(d, "agent", int)
    if ids is not None and agent not in ids:
        raise WireError("unknown-agent", f"agent {agent}")
    if dim is None:
        raw = _get(d, "u", bytes)
        dim = len(raw) // 8
    u = _array(d, "u", dim)
    if type(tick) is not int:
        tick = _get(d, "tick", int)
    if type(age) is not float or not math.isfinite(age):
        age = _finite(d, "age")
    if type(seq) is not int:
        seq = _get(d, "seq", int)
    return Command(run, agent, tick, t, u, age, seq)


def _control(d: dict[str, Any], run: str, t: float, dim: int | None,
             ids: tuple[int, ...] | None) -> Control:
    action = _get(d, "action", str)
    if action not in _ACTIONS:
        raise WireError("schema", f"unknown action {action!r}")
    seq = _get(d, "seq", int)
    if seq < 0:
        raise WireError("schema", f"control seq {seq}")
    return Control(run, action, t, _get(d, "reason", str), seq)


def _event(d: dict[str, Any], run: str, t: float, dim: int | None,
           ids: tuple[int, ...] | None) -> Event:
    return Event(run, _get(d, "source", str), _get(d, "kind", str), t,
                 _get(d, "text", str), _get(d, "data", dict))


def _inject(d: dict[str, Any], run: str, t: float, dim: int | None,
            ids: tuple[int, ...] | None) -> Inject:
    return Inject(run, t, _get(d, "fault", dict), _get(d, "nonce", int))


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
