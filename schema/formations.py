"""Formations to start from: trees, grids, paths, cycles and random graphs, as scenarios.

One generator for the test suite, the benchmarks and ``driftswarm new``. A
:class:`Formation` is a graph on reference positions (agents on a square grid of
``spacing`` units, row by row, unless the kind places them otherwise), optionally with
mismatched sensors; :func:`to_toml` writes it as a scenario file that
:func:`~driftswarm.schema.scenario.load_scenario` accepts.

Random choices are reproducible: the graph's from ``numpy.random.default_rng(seed)``,
the sensors' from their own stream ``default_rng([seed, 1])``, so adding sensors never
changes the graph.

This module is pure (numpy) and imports nothing else of the project.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

Attach = Literal["random", "comb", "window"]
"""How :func:`tree` picks agent i's parent among agents 0 … i − 1: ``random`` uniformly;
``comb`` the grid's comb spanning tree in row order (the left neighbour; a row's first
agent the one below it), so neighbours are within one grid row in scenario order;
``window`` uniformly among the last three rows' worth of agents."""


@dataclass(frozen=True)
class Formation:
    """A sensing graph on reference positions.

    Attributes
    ----------
    name : str
        The scenario's name.
    references : ndarray, shape (n, m)
        Reference positions p*_i (length units).
    edges : tuple of (int, int)
        Edges as (tail, head) indices into ``references`` (0-based).
    scales : ndarray, shape (n,), optional
        Sensor scale factors a_i (> 0); ideal sensors if absent.
    rotations : ndarray, shape (n,), optional
        2D sensor misalignments r_i (rad); ideal sensors if absent.
    """

    name: str
    references: NDArray[np.float64]
    edges: tuple[tuple[int, int], ...]
    scales: NDArray[np.float64] | None = None
    rotations: NDArray[np.float64] | None = None

    @property
    def n(self) -> int:
        """Number of agents."""
        return int(self.references.shape[0])


def grid_positions(n: int, spacing: float = 10.0) -> NDArray[np.float64]:
    """``n`` positions on a square grid, row by row: shape (n, 2), ``spacing`` apart."""
    side = int(np.ceil(np.sqrt(n)))
    i = np.arange(n)
    return np.stack([i % side, i // side], axis=1).astype(np.float64) * float(spacing)


def tree(n: int, *, seed: int = 0, attach: Attach = "random", spacing: float = 10.0) -> Formation:
    """A spanning tree of ``n`` agents on the grid; agent i's parent is drawn by ``attach``."""
    _check_n(n, 1)
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    edges = []
    for i in range(1, n):
        if attach == "comb":
            parent = i - 1 if i % side else i - side
        elif attach == "window":
            parent = int(rng.integers(max(0, i - 3 * side), i))
        elif attach == "random":
            parent = int(rng.integers(0, i))
        else:
            raise ValueError(f"attach must be random, comb or window, not {attach!r}")
        edges.append((parent, i))
    return Formation(f"tree-{n}", grid_positions(n, spacing), tuple(edges))


def grid(rows: int, cols: int, *, spacing: float = 10.0) -> Formation:
    """A ``rows`` × ``cols`` grid graph (every agent to its right and upper neighbour)."""
    _check_n(rows, 1)
    _check_n(cols, 1)
    ref = np.array([[c * spacing, r * spacing] for r in range(rows) for c in range(cols)],
                   dtype=float)
    edges = [(r * cols + c, r * cols + c + 1) for r in range(rows) for c in range(cols - 1)]
    edges += [(r * cols + c, (r + 1) * cols + c) for r in range(rows - 1) for c in range(cols)]
    return Formation(f"grid-{rows}x{cols}", ref, tuple(edges))


def path(n: int, *, spacing: float = 10.0) -> Formation:
    """``n`` agents on a line, each sensing the next."""
    _check_n(n, 2)
    ref = np.stack([np.arange(n) * float(spacing), np.zeros(n)], axis=1)
    return Formation(f"path-{n}", ref, tuple((i, i + 1) for i in range(n - 1)))


def cycle(n: int, *, spacing: float = 10.0) -> Formation:
    """``n`` agents on a circle, ``spacing`` apart along it, each sensing the next."""
    _check_n(n, 3)
    radius = spacing / (2.0 * np.sin(np.pi / n))
    ang = 2.0 * np.pi * np.arange(n) / n
    ref = np.stack([radius * np.cos(ang), radius * np.sin(ang)], axis=1)
    return Formation(f"cycle-{n}", ref, tuple((i, (i + 1) % n) for i in range(n)))


def random_graph(n: int, *, extra_edges: int, seed: int = 0, spacing: float = 10.0) -> Formation:
    """A connected random graph: :func:`tree` (``random``) plus ``extra_edges`` distinct
    edges drawn uniformly among the pairs it lacks."""
    base = tree(n, seed=seed, spacing=spacing)
    have = {frozenset(e) for e in base.edges}
    free = [(i, j) for i in range(n) for j in range(i + 1, n) if frozenset((i, j)) not in have]
    if not 0 <= extra_edges <= len(free):
        raise ValueError(f"extra_edges must be in [0, {len(free)}] for {n} agents")
    rng = np.random.default_rng([seed, 2])
    pick = sorted(int(k) for k in rng.choice(len(free), size=extra_edges, replace=False))
    edges = base.edges + tuple(free[k] for k in pick)
    return replace(base, name=f"graph-{n}", edges=edges)


def with_mismatched_sensors(f: Formation, *, seed: int = 0, scale_spread: float = 0.05,
                            rotation_spread: float = 0.1) -> Formation:
    """``f`` with every sensor drawn: scale uniform in [1 − s, 1 + s], rotation uniform in
    [−r, r] rad, drawn agent by agent (scale, then rotation)."""
    rng = np.random.default_rng([seed, 1])
    draws = rng.uniform(size=(f.n, 2))
    scales = 1.0 - scale_spread + 2.0 * scale_spread * draws[:, 0]
    rots = -rotation_spread + 2.0 * rotation_spread * draws[:, 1]
    return replace(f, scales=scales, rotations=rots)


def to_toml(f: Formation, *, run: dict[str, Any] | None = None, first_id: int = 1,
            description: str | None = None, maneuver: dict[str, Any] | None = None,
            faults: Sequence[dict[str, Any]] = ()) -> str:
    """The scenario file of ``f``: agent ids ``first_id`` … in order, the ``[run]`` table
    from ``run``, the ``[maneuver]`` table from ``maneuver`` and one ``[[faults]]`` entry
    per dict of ``faults`` (keys as in a scenario file; agents by their ids)."""
    m = f.references.shape[1]
    lines = [f"name = {_toml(f.name)}", f"dim = {m}"]
    if description is not None:
        lines.append(f"description = {_toml(description)}")
    lines.append("")
    for i in range(f.n):
        ref = ", ".join(repr(float(x)) for x in f.references[i])
        lines += ["[[agents]]", f"id = {first_id + i}", f"reference = [{ref}]"]
        if f.scales is not None or f.rotations is not None:
            parts = []
            if f.scales is not None:
                parts.append(f"scale = {float(f.scales[i])!r}")
            if f.rotations is not None:
                parts.append(f"rotation = {float(f.rotations[i])!r}")
            lines.append(f"sensor = {{ {', '.join(parts)} }}")
        lines.append("")
    for tail, head in f.edges:
        lines += ["[[edges]]", f"tail = {first_id + tail}", f"head = {first_id + head}", ""]
    for title, table in (("[maneuver]", maneuver), ("[run]", run)):
        if table:
            lines.append(title)
            lines += [f"{key} = {_toml(value)}" for key, value in table.items()]
            lines.append("")
    for fault in faults:
        lines.append("[[faults]]")
        lines += [f"{key} = {_toml(value)}" for key, value in fault.items()]
        lines.append("")
    return "\n".join(lines).rstrip("\n") + "\n"


def write_grid_tree(path: str | Path, n: int, *, seed: int = 0, local: bool = False,
                    duration: float = 5.0, rate: float = 50.0, dt: float = 0.01) -> None:
    """Write the suite's and benchmarks' standard scenario: a :func:`tree` of ``n`` agents
    (``comb`` if ``local``, else ``random``) with mildly mismatched sensors (±5 %, ±0.1 rad),
    agents at ``rate`` Hz, ``duration`` s of simulation at step ``dt``."""
    f = with_mismatched_sensors(tree(n, seed=seed, attach="comb" if local else "random"),
                                seed=seed)
    run = {"dt": dt, "duration": duration, "startup_timeout": 120.0, "agent_rate": rate,
           "initial_spread": 2.0}
    Path(path).write_text(to_toml(replace(f, name=f"bench-{n}"), run=run))


def _toml(value: Any) -> str:
    """A TOML value: strings with every control character escaped."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return repr(int(value))
    if isinstance(value, float):
        return repr(float(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, str):
        out = value.replace("\\", "\\\\").replace('"', '\\"')
        out = "".join(c if c.isprintable() else f"\\u{ord(c):04x}" for c in out)
        return f'"{out}"'
    raise TypeError(f"no TOML form for {type(value).__name__}")


def _check_n(n: int, least: int) -> None:
    if int(n) != n or n < least:
        raise ValueError(f"need an integer of at least {least} agents, got {n!r}")
