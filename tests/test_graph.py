"""Incidence and Laplacian conventions: B has +1 at an edge's tail and -1 at its head, so
``(B ⊗ I)ᵀ p`` gives ``z_e = p_tail - p_head``; ``L = B diag(w) Bᵀ`` has the ones vector in
its kernel."""

import numpy as np
import pytest

from driftswarm.theory.graph import Graph, kron_eye, relative_positions


def test_incidence_sign_convention() -> None:
    g = Graph.from_edges(3, [(0, 1), (2, 1)])
    b = g.incidence().toarray()
    assert b[0, 0] == 1 and b[1, 0] == -1 and b[2, 1] == 1 and b[1, 1] == -1
    p = np.array([[1.0, 2.0], [3.0, 5.0], [-1.0, 0.0]])
    z = (kron_eye(g.incidence(), 2).T @ p.reshape(-1)).reshape(-1, 2)
    np.testing.assert_array_equal(z, relative_positions(g, p))
    np.testing.assert_array_equal(z[0], p[0] - p[1])


def test_laplacian_is_b_dw_bt_with_ones_in_kernel() -> None:
    g = Graph.from_edges(4, [(0, 1), (1, 2), (2, 0), (2, 3)], [1.0, 2.0, 0.5, 3.0])
    lap = g.laplacian().toarray()
    b = g.incidence().toarray()
    np.testing.assert_allclose(lap, b @ np.diag(g.weights) @ b.T)
    np.testing.assert_allclose(lap @ np.ones(4), 0.0, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(lap)[1:] > 0)


@pytest.mark.parametrize(
    ("edges", "weights", "msg"),
    [([(0, 0)], None, "self-loop"), ([(0, 1), (1, 0)], None, "duplicate"),
     ([(0, 5)], None, "range"), ([(0, 1)], [0.0], "weights")],
)
def test_bad_graphs_raise(edges: list[tuple[int, int]], weights: list[float] | None,
                          msg: str) -> None:
    with pytest.raises(ValueError, match=msg):
        Graph.from_edges(2, edges, weights)


def test_tree_and_connectivity() -> None:
    assert Graph.from_edges(3, [(0, 1), (1, 2)]).is_tree()
    assert not Graph.from_edges(3, [(0, 1), (1, 2), (2, 0)]).is_tree()
    assert not Graph.from_edges(4, [(0, 1), (2, 3)]).is_connected()
