"""Key expressions of a run: the layout, run ids, hosting blocks and the router of keys.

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

Hosting processes: with ``K`` agents per process, process ``h`` hosts the agents of
block ``h`` of :func:`host_blocks` (the scenario's ids in order, ``K`` at a time). The
world knows the blocks, so a batch on ``host/<h>/cmd`` may only carry rows of block
``h``'s agents; other rows are dropped and counted (``not-owned``). With more than one
agent per process the world also partitions its state by the same blocks: each tick it
publishes block b's positions on ``world/state/<b>`` (a
:class:`~driftswarm.schema.messages.State` carrying that block's ids), and every process
subscribes only to the blocks holding the agents its own agents sense
(:class:`~driftswarm.schema.assembly.StateAssembler` puts them back together). Each agent
of block h keeps its own liveliness token, under ``host/<h>/alive/<id>`` (a wildcard
liveliness subscriber's cost in the router grows with a key's siblings, so the tokens are
grouped by block); an agent alone in its process (or restarted alone) uses
``agent/<id>/alive``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

ROOT = "driftswarm"
_RUN_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def check_run_id(run_id: str) -> str:
    """Validate a run id (1-64 of ``[A-Za-z0-9_-]``, the whole string: no trailing
    newline) and return it."""
    if not isinstance(run_id, str) or not _RUN_RE.fullmatch(run_id):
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

