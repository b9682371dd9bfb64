"""Reading a recorded run directory back (I/O; not part of the pure theory engine).

A run directory holds ``scenario.toml`` (as it ran), ``meta.json`` (run id, seed,
versions, mode, processes, start/end, exit reason, malformed-message counts),
``prediction.json`` and ``run.mcap`` (every sample that crossed the run's keys, raw
msgpack bytes, one channel per key). A file whose writer was killed has no summary;
it is read sequentially up to its last complete chunk and flagged ``truncated``.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import NonSeekingReader
from numpy.typing import NDArray

from schema.scenario import Scenario, load_scenario
from schema.wire import Command, DropCounter, Event, Keys, State, WireError, decode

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


@dataclass
class RunData:
    """A recorded run, decoded.

    Attributes
    ----------
    t : ndarray, shape (K,)
        Simulation time of each recorded state (s).
    ticks : ndarray of int, shape (K,)
    positions : ndarray, shape (K, n, m)
        True positions.
    """

    path: Path
    scenario: Scenario
    meta: dict[str, Any]
    t: FloatArray
    ticks: NDArray[np.int64]
    positions: FloatArray
    commands: dict[int, CommandLog]
    events: list[Event]
    """World events and agents' live-fault events, in arrival order."""
    messages: int
    truncated: bool
    undecodable: DropCounter = field(default_factory=DropCounter)


@dataclass
class Samples:
    """Every recorded sample of a ``run.mcap`` in file order, as ``(key, payload,
    log_time_s)``; a killed writer's partial last chunk ends the iteration and sets
    ``truncated``."""

    path: Path
    truncated: bool = False

    def __iter__(self) -> Iterator[tuple[str, bytes, float]]:
        with open(self.path, "rb") as f:
            try:
                for _s, channel, message in NonSeekingReader(f).iter_messages(
                        log_time_order=False):
                    yield channel.topic, message.data, message.log_time / 1e9
            except Exception:  # a killed writer leaves a partial last chunk
                self.truncated = True


def read_run(path: str | Path) -> RunData:
    """Read a run directory (or its ``run.mcap``)."""
    p = Path(path)
    run_dir = p.parent if p.suffix == ".mcap" else p
    scen = load_scenario(run_dir / "scenario.toml")
    meta_path = run_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    run_id = meta.get("run_id") or _guess_run_id(run_dir / "run.mcap")
    keys = Keys(run_id)
    ids = tuple(scen.ids)
    states: dict[int, State] = {}
    cmds: dict[int, list[tuple[Command, float]]] = defaultdict(list)
    events: list[Event] = []
    bad = DropCounter()
    count = 0
    samples = Samples(run_dir / "run.mcap")
    for topic, data, log_time in samples:
        count += 1
        try:
            if topic == keys.world_state:
                st = decode(data, run_id, State, dim=scen.dim, ids=ids)
                states.setdefault(st.tick, st)
            elif topic.endswith("/cmd") and keys.agent_of(topic) is not None:
                cmd = decode(data, run_id, Command, dim=scen.dim, ids=ids)
                if cmd.agent == keys.agent_of(topic):
                    cmds[cmd.agent].append((cmd, log_time))
            elif topic == keys.world_events or (
                    topic.endswith("/events") and keys.agent_of(topic) is not None):
                events.append(decode(data, run_id, Event))
        except WireError as exc:
            bad.add(topic, "", exc.reason)
    truncated = samples.truncated
    order = sorted(states)
    n, m = scen.n, scen.dim
    pos = np.array([states[k].positions for k in order]).reshape(len(order), n, m)
    return RunData(
        path=run_dir, scenario=scen, meta=meta,
        t=np.array([states[k].t for k in order], dtype=np.float64),
        ticks=np.array(order, dtype=np.int64), positions=pos,
        commands={a: CommandLog(
            tick=np.array([c.tick for c, _ in lst], dtype=np.int64),
            t=np.array([c.t for c, _ in lst]),
            u=np.array([c.u for c, _ in lst]).reshape(len(lst), m),
            age=np.array([c.age for c, _ in lst]),
            wall=np.array([w for _, w in lst])) for a, lst in cmds.items()},
        events=events, messages=count, truncated=truncated, undecodable=bad)


def _guess_run_id(mcap_path: Path) -> str:
    for topic, _data, _t in Samples(mcap_path):
        parts = topic.split("/")
        if len(parts) > 2 and parts[0] == "driftswarm":
            return parts[1]
    raise ValueError(f"{mcap_path}: no driftswarm channel found")
