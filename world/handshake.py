"""The world's questions to the other processes: who they are (pid, host, version and
counters), asked when every agent is up and again at the end.

Each reply is checked against the key it came on: a hosting process's reply must name
exactly the agents of its block, an agent's its own id; others are dropped and counted.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from driftswarm.schema.codec import decode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Info, WireError
from driftswarm.world.core import id_ranges

Drop = Callable[[str, str, WireError], None]
INFO_MAX_BYTES = 64 << 10
"""Largest info reply taken (bytes): a process's counters are a few hundred bytes."""


Ask = Callable[[str], list[tuple[str, Info]]]
"""``ask(selector)``: the decoded replies to one info query (key, info)."""


def check_reply(key: str, payload: bytes, run: str) -> Info:
    """One info reply, decoded; a WireError if it is malformed or oversize."""
    if len(payload) > INFO_MAX_BYTES:
        raise WireError("oversize", f"{len(payload)} bytes")
    return decode(payload, run, Info)


def query_infos(ask: Ask, keys: Keys, ids: tuple[int, ...],
                blocks: list[tuple[int, ...]], alive: set[int],
                processes: dict[str, Any], drop: Drop, log: Any) -> None:
    """Ask every process for its pid, host, version and counters (into ``processes``):
    the hosting processes of the layout first (one reply per process, ``host/<h>``,
    naming its agents), then, in ONE query, every agent that no host reply covered (the
    agents answer in parallel; a hundred one-by-one queries cost seconds)."""
    id_set = frozenset(ids)
    covered: set[int] = set()
    if len(blocks) < len(ids):
        for key, info in ask(f"{keys.prefix}/host/*/info"):
            part = key[len(f"{keys.prefix}/host/"):].split("/")[0]
            h = int(part) if part.isdigit() else -1
            agents = info.extra.get("agents")
            if not (0 <= h < len(blocks)) or agents != list(blocks[h]):
                drop(key, f"host/{part}", WireError("source", f"info of {key}"))
                continue
            processes[f"host/{h}"] = {"pid": info.pid, "host": info.host,
                                      "version": info.version, **info.extra}
            covered.update(agents)
    if alive - covered:
        for key, info in ask(f"{keys.prefix}/agent/*/info"):
            src = keys.agent_of(key)
            if src not in id_set or info.agent != src:
                drop(key, str(src), WireError("source", f"info of agent {info.agent} "
                                                        f"under {key}"))
                continue
            processes[f"agent/{src}"] = {"pid": info.pid, "host": info.host,
                                         "version": info.version, **info.extra}
    silent = np.array([a in alive and a not in covered and f"agent/{a}" not in processes
                       for a in ids], dtype=bool)
    if silent.any():
        log.warning("no info from %d agents: %s", int(silent.sum()), id_ranges(ids, silent))
