"""Hypothesis strategies: random trees, connected graphs, sensors and maneuvers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from hypothesis import strategies as st

from driftswarm.theory.graph import Graph
from driftswarm.theory.sensors import rotation_matrix, sensor_blocks


@dataclass
class Case:
    graph: Graph
    p_star: np.ndarray
    sensors: np.ndarray
    m: int


@st.composite
def trees(draw: st.DrawFn, n_max: int = 8) -> tuple[int, list[tuple[int, int]]]:
    n = draw(st.integers(2, n_max))
    edges = []
    for i in range(1, n):
        j = draw(st.integers(0, i - 1))
        edges.append((i, j) if draw(st.booleans()) else (j, i))
    perm = draw(st.permutations(range(len(edges))))
    return n, [edges[k] for k in perm]


@st.composite
def connected_graphs(draw: st.DrawFn, n_max: int = 8) -> tuple[int, list[tuple[int, int]]]:
    n, edges = draw(trees(n_max))
    have = {frozenset(e) for e in edges}
    extra = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)), max_size=6))
    for t, h in extra:
        if t != h and frozenset((t, h)) not in have:
            have.add(frozenset((t, h)))
            edges.append((t, h))
    return n, edges


@st.composite
def cases(draw: st.DrawFn, tree: bool = True, dims: tuple[int, ...] = (1, 2, 3),
          max_rot: float = 0.3, perfect: bool = False) -> Case:
    n, edges = draw(trees() if tree else connected_graphs())
    m = draw(st.sampled_from(dims))
    weights = draw(st.lists(st.floats(0.5, 2.0), min_size=len(edges), max_size=len(edges)))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    p_star = rng.uniform(-10, 10, size=(n, m))
    if perfect:
        scales = np.ones(n)
        rots = [np.eye(m)] * n
    else:
        scales = rng.uniform(0.8, 1.2, size=n)
        if m == 2:
            rots = [rotation_matrix(rng.uniform(-max_rot, max_rot), 2) for _ in range(n)]
        elif m == 3:
            rots = [rotation_matrix(rng.uniform(-max_rot, max_rot, 3) / np.sqrt(3), 3)
                    for _ in range(n)]
        else:
            rots = [np.eye(1)] * n
    return Case(Graph.from_edges(n, edges, weights), p_star, sensor_blocks(scales, rots), m)
