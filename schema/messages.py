"""The messages of the bus: one frozen dataclass per message type, and :class:`WireError`.

Every message is a msgpack map (:mod:`driftswarm.schema.codec`, the only module that
knows the bytes) with string keys, carrying a schema version ``v``, its ``type``, the
``run`` id and the simulation time ``t`` (seconds).

Schema versions: version 1 has the message types ``state``, ``cmd``, ``control``,
``info``, ``event``, ``inject`` and ``ack``; version 2 adds ``batch`` (:class:`Batch`: the
commands of every agent of one hosting process for one tick, as arrays); version 3
(:data:`VERSION`) gives ``control`` a sequence number ``seq`` and ``inject`` a ``nonce``,
both required, so that a replayed control or inject is recognised (a control or inject of
an older version is refused: ``version``). Each message carries the version of its type's
current form, so the bytes of the other version-1 types are unchanged; the decoder reads
every version. A state's body fields (``headings``, ``velocities``) are optional keys of
the same version: absent when None, so a run of integrators sends the bytes it always
sent. What makes a replay detectable: a state's ``tick`` (an agent takes only a state
newer than the last it took), a command's ``tick`` and ``seq``, a batch's ticks and
``seq``, a control's ``seq`` and an inject's ``nonce``.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

VERSION = 3
"""The wire schema version this code speaks (recorded in meta.json as ``wire_version``)."""
VERSIONS = (1, 2, 3)
"""Versions the decoder reads."""

FloatArray = NDArray[np.float64]


class WireError(ValueError):
    """A message failed to decode or validate. ``reason`` is a short stable label."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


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
        Each agent's formation point (a unicycle's offset point).
    final : bool
        True on the last state of the run.
    headings : ndarray, shape (n,), or None
        Each body's heading θ (rad; 0 for bodies without one), when some body is a
        unicycle (an optional field: absent from the bytes when None).
    velocities : ndarray, shape (n, m), or None
        Each velocity-tracking body's inner-loop velocity v (units / s; zero rows for
        other bodies), when some body tracks velocity (optional, as ``headings``).
    """

    run: str
    tick: int
    t: float
    ids: tuple[int, ...]
    positions: FloatArray
    final: bool = False
    headings: FloatArray | None = None
    velocities: FloatArray | None = None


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
    """Run control (world → all): ``action`` is ``"start"`` or ``"stop"``; ``seq`` (>= 0)
    the world's own control counter (schema version 3): an agent takes a control only
    with a ``seq`` above the last it took."""

    run: str
    action: str
    t: float
    reason: str = ""
    seq: int = 0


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
    of a ``[[faults]]`` table; ``at`` may be absent (now), ``duration`` replaces ``until``.
    ``nonce`` (schema version 3; drawn at random, 63 bits, unless given) names the request:
    an agent takes a nonce once, so a replayed request is refused."""

    run: str
    t: float
    fault: dict[str, Any]
    nonce: int = field(default_factory=lambda: secrets.randbits(63))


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
