"""Incidence and Laplacian matrices built from ONE edge list.

Conventions
-----------
Agents are indexed ``0 .. n-1`` in scenario order. Edge ``k`` is the pair
``(tail, head)`` of agent indices. The incidence matrix ``B`` (n × |E|) has
``B[tail, k] = +1`` and ``B[head, k] = -1``, so the stacked relative positions are
``z = B̄ᵀ p`` with ``z_k = p_tail - p_head`` and ``B̄ = B ⊗ I_m``. The weighted Laplacian is
``L = B D_ω Bᵀ``. Every matrix here is a ``scipy.sparse`` CSR matrix so that the same code
serves 9 agents and 100,000.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


@dataclass(frozen=True)
class Graph:
    """An undirected weighted graph with an explicit edge orientation and order.

    Parameters
    ----------
    n : int
        Number of agents.
    tails, heads : ndarray of int, shape (|E|,)
        Agent indices (0-based) of each edge's tail and head, in edge order.
    weights : ndarray of float, shape (|E|,)
        ω_k > 0 for each edge.
    """

    n: int
    tails: IntArray
    heads: IntArray
    weights: FloatArray

    @classmethod
    def from_edges(
        cls, n: int, edges: Sequence[tuple[int, int]], weights: Sequence[float] | None = None
    ) -> Graph:
        """Build a graph from a list of ``(tail, head)`` index pairs.

        Raises
        ------
        ValueError
            On an index out of range, a self-loop, a duplicate edge or a weight ``<= 0``.
        """
        e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
        w = np.ones(len(e)) if weights is None else np.asarray(weights, dtype=np.float64)
        if w.shape != (len(e),):
            raise ValueError("weights must have one entry per edge")
        if n < 1:
            raise ValueError("a graph needs at least one agent")
        if len(e) and (e.min() < 0 or e.max() >= n):
            raise ValueError("edge endpoint out of range")
        if np.any(e[:, 0] == e[:, 1]):
            raise ValueError("self-loop")
        key = np.sort(e, axis=1)
        if len(np.unique(key, axis=0)) != len(key):
            raise ValueError("duplicate edge")
        if not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise ValueError("weights must be finite and > 0")
        return cls(n=n, tails=e[:, 0].copy(), heads=e[:, 1].copy(), weights=w)

    @property
    def n_edges(self) -> int:
        """Number of edges |E|."""
        return len(self.tails)

    def incidence(self) -> sp.csr_matrix:
        """Incidence matrix ``B``, shape (n, |E|): +1 at the tail, -1 at the head."""
        import scipy.sparse as sp

        k = np.arange(self.n_edges)
        rows = np.concatenate([self.tails, self.heads])
        cols = np.concatenate([k, k])
        vals = np.concatenate([np.ones(self.n_edges), -np.ones(self.n_edges)])
        return sp.csr_matrix((vals, (rows, cols)), shape=(self.n, self.n_edges))

    def laplacian(self) -> sp.csr_matrix:
        """Weighted Laplacian ``L = B D_ω Bᵀ``, shape (n, n)."""
        import scipy.sparse as sp

        b = self.incidence()
        return sp.csr_matrix(b @ sp.diags(self.weights) @ b.T)

    def is_connected(self) -> bool:
        """Whether the undirected graph is connected (``n == 1`` counts as connected)."""
        if self.n <= 1:
            return True
        import scipy.sparse as sp

        adj = sp.csr_matrix(
            (np.ones(self.n_edges), (self.tails, self.heads)), shape=(self.n, self.n)
        )
        ncomp, _ = sp.csgraph.connected_components(adj, directed=False)
        return bool(ncomp == 1)

    def is_tree(self) -> bool:
        """Whether the graph is connected and has exactly ``n - 1`` edges."""
        return self.n_edges == self.n - 1 and self.is_connected()

    def neighbours(self) -> list[list[tuple[int, int, int]]]:
        """Per-agent neighbour list.

        Returns
        -------
        list of list of (j, k, sign)
            For agent ``i``: neighbour index ``j``, edge index ``k`` and ``sign = +1`` if
            ``i`` is the tail of edge ``k`` (so ``z_ij = z_k``), ``-1`` if it is the head
            (so ``z_ij = -z_k``). Ordered by edge index.
        """
        out: list[list[tuple[int, int, int]]] = [[] for _ in range(self.n)]
        for k, (t, h) in enumerate(zip(self.tails.tolist(), self.heads.tolist(), strict=True)):
            out[t].append((h, k, +1))
            out[h].append((t, k, -1))
        return out


def kron_eye(mat: sp.spmatrix | NDArray[np.float64], m: int) -> sp.csr_matrix:
    """Return ``X̄ = X ⊗ I_m`` as a CSR matrix."""
    import scipy.sparse as sp

    return sp.csr_matrix(sp.kron(sp.csr_matrix(mat), sp.identity(m, format="csr")))


def stack(points: NDArray[np.float64]) -> FloatArray:
    """Stack an (n, m) array of points agent-major into a vector of length n·m."""
    return np.ascontiguousarray(points, dtype=np.float64).reshape(-1)


def unstack(vec: NDArray[np.float64], m: int) -> FloatArray:
    """Inverse of :func:`stack`: a vector of length n·m into an (n, m) array."""
    return np.asarray(vec, dtype=np.float64).reshape(-1, m)


def relative_positions(graph: Graph, points: NDArray[np.float64]) -> FloatArray:
    """Relative positions ``z_k = p_tail - p_head`` per edge.

    Parameters
    ----------
    points : ndarray, shape (n, m)

    Returns
    -------
    ndarray, shape (|E|, m)
    """
    p = np.asarray(points, dtype=np.float64)
    return p[graph.tails] - p[graph.heads]
