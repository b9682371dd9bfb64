"""The one generator of formations: every kind is a valid scenario with the graph it says."""

from __future__ import annotations

import numpy as np
import pytest

from driftswarm.schema.formations import (
    cycle,
    grid,
    path,
    random_graph,
    to_toml,
    tree,
    with_mismatched_sensors,
)
from driftswarm.schema.scenario import parse_scenario


def connected(n: int, edges: tuple[tuple[int, int], ...]) -> bool:
    seen, todo = {0}, [0]
    adj: dict[int, set[int]] = {i: set() for i in range(n)}
    for a, b in edges:
        adj[a].add(b)
        adj[b].add(a)
    while todo:
        for j in adj[todo.pop()] - seen:
            seen.add(j)
            todo.append(j)
    return len(seen) == n


@pytest.mark.parametrize("attach", ["random", "comb", "window"])
def test_trees_span_the_agents(attach: str) -> None:
    f = tree(37, seed=4, attach=attach)  # type: ignore[arg-type]
    assert len(f.edges) == 36 and connected(37, f.edges)
    assert all(tail < head for tail, head in f.edges)
    if attach == "comb":  # every agent's parent is its left neighbour or the one below
        side = 7
        assert all(head - tail in (1, side) for tail, head in f.edges)


def test_kinds_have_their_edge_counts() -> None:
    assert len(grid(3, 4).edges) == 3 * 3 + 2 * 4
    assert len(path(5).edges) == 4
    c = cycle(6)
    assert len(c.edges) == 6
    # neighbours on the circle are `spacing` apart
    d = np.linalg.norm(c.references - np.roll(c.references, -1, axis=0), axis=1)
    np.testing.assert_allclose(d, 10.0)
    g = random_graph(10, extra_edges=5, seed=1)
    assert len(set(map(frozenset, g.edges))) == 9 + 5 and connected(10, g.edges)


def test_toml_round_trips_through_the_scenario_reader() -> None:
    f = with_mismatched_sensors(tree(12, seed=2), seed=2, scale_spread=0.1, rotation_spread=0.2)
    scen = parse_scenario(to_toml(f, run={"dt": 0.02, "duration": 3.0}))
    assert scen.ids == list(range(1, 13))
    np.testing.assert_array_equal([a.reference for a in scen.agents], f.references)
    assert [(scen.ids.index(e.tail), scen.ids.index(e.head)) for e in scen.edges] == list(f.edges)
    assert f.scales is not None and f.rotations is not None
    assert np.all(np.abs(f.scales - 1) <= 0.1) and np.all(np.abs(f.rotations) <= 0.2)
    np.testing.assert_array_equal([a.scale for a in scen.agents], f.scales)
    assert scen.run.dt == 0.02 and scen.run.duration == 3.0


def test_sensors_never_change_the_graph() -> None:
    assert with_mismatched_sensors(tree(20, seed=9), seed=9).edges == tree(20, seed=9).edges


def test_a_name_with_control_characters_stays_one_string() -> None:
    from dataclasses import replace

    f = replace(path(2), name='a"b\n$(touch x)\\')
    assert parse_scenario(to_toml(f)).name == 'a"b\n$(touch x)\\'
