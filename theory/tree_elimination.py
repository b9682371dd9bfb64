"""Trees: Gaussian elimination leaves first, and the exact stability test on it.

When Y is the deflation ``M_FF − 1 M_0F`` of a tree-structured M with ``M 1 = 0`` (a
tree's closed loop in complex form), :class:`TreeElimination` computes ``(M + s̄I)⁻¹`` by
Gaussian elimination leaves first (no fill-in: O(n²) per matrix for the dense inverse,
O(n) per solve) instead of a dense O(n³) inversion; :func:`aim` aims the Cayley shift at
an unstable eigenvalue; :func:`hurwitz_tree` decides, with the powers and error bounds of
:mod:`driftswarm.theory.cayley_powers`.

Pure numpy: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from driftswarm.theory.cayley_powers import (
    SIGMA_FACTOR,
    UNDECIDED,
    Int8Array,
    decide_powers,
    gamma_real,
    transform_error,
)
from driftswarm.theory.graph import Graph


@dataclass(frozen=True)
class TreeElimination:
    """Leaves-first Gaussian elimination on matrices whose off-diagonal pattern is a tree.

    Attributes
    ----------
    n : int
    parent : ndarray of int, shape (n,)
        Each node's parent (−1 for the root, node 0).
    order : ndarray of int, shape (n,)
        Breadth-first from the root: every parent before its children.
    rows : ndarray of int, shape (n − 1, K)
        For row i of the deflated matrix (node i + 1), the F-indices of its pattern
        columns (itself, its parent unless that is the root, its children), padded with
        its own index; ``mask`` marks the real ones.
    mask : ndarray of bool, shape (n − 1, K)
    ranks : tuple of (ndarray, ndarray)
        For k = 0, 1, ...: the nodes (other than the root) that have a k-th child, and
        those children (distinct parents within each pair of arrays).
    leaves_first : tuple of ndarray
        The non-root nodes in groups, deepest first, no two in a group sharing a parent
        (an elimination step may treat a group at once).
    parents_first : tuple of ndarray
        The non-root nodes by depth, shallowest first.
    """

    n: int
    parent: NDArray[np.int64]
    order: NDArray[np.int64]
    rows: NDArray[np.int64]
    mask: NDArray[np.bool_]
    ranks: tuple[tuple[NDArray[np.int64], NDArray[np.int64]], ...]
    leaves_first: tuple[NDArray[np.int64], ...]
    parents_first: tuple[NDArray[np.int64], ...]

    @classmethod
    def of(cls, graph: Graph) -> TreeElimination | None:
        """The elimination of a connected tree rooted at node 0; None for other graphs."""
        if graph.n < 2 or not graph.is_tree() or not graph.is_connected():
            return None
        nbrs: list[list[int]] = [[] for _ in range(graph.n)]
        for t, h in zip(graph.tails.tolist(), graph.heads.tolist(), strict=True):
            nbrs[t].append(h)
            nbrs[h].append(t)
        parent = np.full(graph.n, -1, dtype=np.int64)
        order = [0]
        seen = np.zeros(graph.n, dtype=bool)
        seen[0] = True
        for i in order:
            for j in nbrs[i]:
                if not seen[j]:
                    seen[j] = True
                    parent[j] = i
                    order.append(j)
        cols = [[i] + [j for j in nbrs[i] if j != 0] for i in range(1, graph.n)]
        width = max(len(c) for c in cols)
        rows = np.array([[c - 1 for c in r] + [r[0] - 1] * (width - len(r)) for r in cols],
                        dtype=np.int64)
        mask = np.array([[True] * len(r) + [False] * (width - len(r)) for r in cols])
        children: list[list[int]] = [[] for _ in range(graph.n)]
        for j in range(1, graph.n):
            children[int(parent[j])].append(j)
        ranks = tuple(
            (np.array([p for p in range(1, graph.n) if len(children[p]) > k], dtype=np.int64),
             np.array([children[p][k] for p in range(1, graph.n) if len(children[p]) > k],
                      dtype=np.int64))
            for k in range(max(len(c) for c in children[1:])))
        depth = np.zeros(graph.n, dtype=np.int64)
        for i in order[1:]:
            depth[i] = depth[parent[i]] + 1
        by_depth = [np.array([i for i in order if depth[i] == d], dtype=np.int64)
                    for d in range(1, int(depth.max()) + 1)]
        groups = []
        for nodes in reversed(by_depth):
            rank = np.zeros(len(nodes), dtype=np.int64)
            seen_p: dict[int, int] = {}
            for k, i in enumerate(nodes.tolist()):
                rank[k] = seen_p.get(int(parent[i]), 0)
                seen_p[int(parent[i])] = int(rank[k]) + 1
            groups += [nodes[rank == r] for r in range(int(rank.max()) + 1)]
        return cls(graph.n, parent, np.asarray(order, dtype=np.int64), rows, mask, ranks,
                   tuple(groups), tuple(by_depth))

    def factor(self, tm: TreeMatrix, shift: NDArray[np.complex128]
               ) -> tuple[NDArray[np.complex128], NDArray[np.complex128], NDArray[np.complex128]]:
        """``M_b + c_b I = F Π G`` for each matrix of a :class:`TreeMatrix`: F unit lower and
        G unit upper in leaves-first order, no pivoting (no fill-in: O(n)).

        Parameters
        ----------
        tm : TreeMatrix
        shift : ndarray, shape (B,), complex
            c_b.

        Returns
        -------
        piv, down, up : ndarray, shape (n, B)
            Π's diagonal, ``F[p(i), i]`` and ``G[i, p(i)]`` (row i for node i; non-finite
            where a pivot vanished).
        """
        piv = tm.diag + shift[None, :]
        down = np.zeros_like(piv)
        up = np.zeros_like(piv)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for kids in self.leaves_first:  # the root (no parent) last
                par = self.parent[kids]
                down[kids] = tm.down[kids] / piv[kids]
                up[kids] = tm.up[kids] / piv[kids]
                piv[par] -= down[kids] * tm.up[kids]
        return piv, down, up

    def solve(self, factors: tuple[NDArray[np.complex128], ...], rhs: NDArray[np.complex128]
              ) -> NDArray[np.complex128]:
        """``(M_b + c_b I)⁻¹ x_b`` from :meth:`factor`, for node-major right-hand sides
        (shape (n, B, ...)); overwrites ``rhs``."""
        piv, down, up = factors
        extra = (None,) * (rhs.ndim - 2)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            if rhs.ndim == 2:  # vectors: a group of rows at once
                for kids in self.leaves_first:  # F W = X
                    rhs[self.parent[kids]] -= down[kids] * rhs[kids]
                rhs *= 1.0 / piv
                for kids in self.parents_first:  # G Z = Π⁻¹ W, parents first
                    rhs[kids] -= up[kids] * rhs[self.parent[kids]]
                return rhs
            order = self.order[:0:-1].tolist()  # matrices: row by row, in place
            for i in order:
                rhs[int(self.parent[i])] -= down[i][(..., *extra)] * rhs[i]
            rhs *= (1.0 / piv)[(..., *extra)]
            for i in reversed(order):
                rhs[i] -= up[i][(..., *extra)] * rhs[int(self.parent[i])]
        return rhs

    def inverse(self, tm: TreeMatrix, shift: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """``(M_b + c_b I)⁻¹`` for each matrix of ``tm``, node-major: ``out[i, b]`` is row i
        of draw b's inverse, shape (n, B, n); O(n²) per matrix. Non-finite where a pivot
        vanished; the caller checks the residual."""
        n, bsz = tm.diag.shape
        idx = np.arange(n)
        x = np.empty((n, bsz, n), dtype=np.complex128)
        x.fill(0.0)
        x[idx, :, idx] = 1.0
        return self.solve(self.factor(tm, shift), x)

    def matvec(self, tm: TreeMatrix, x: NDArray[np.complex128]) -> NDArray[np.complex128]:
        """``M_b x_b`` for node-major x (shape (n, B)): O(n)."""
        out = tm.diag * x
        out[1:] += tm.up[1:] * x[self.parent[1:]]
        for kids in self.leaves_first:  # distinct parents within a group
            out[self.parent[kids]] += tm.down[kids] * x[kids]
        return out


@dataclass(frozen=True)
class TreeMatrix:
    """A stack of B matrices whose off-diagonal pattern is a tree (a
    :class:`TreeElimination`'s), by their entries, node-major.

    Attributes
    ----------
    diag : ndarray, shape (n, B), complex
        ``M_ii``.
    down : ndarray, shape (n, B), complex
        ``M[p(i), i]`` in row i (row 0, the root's, is zero).
    up : ndarray, shape (n, B), complex
        ``M[i, p(i)]`` in row i (row 0 is zero).
    """

    diag: NDArray[np.complex128]
    down: NDArray[np.complex128]
    up: NDArray[np.complex128]

    @classmethod
    def of_dense(cls, m: NDArray[np.complex128], tree: TreeElimination) -> TreeMatrix:
        """The tree's entries of dense matrices (shape (B, n, n)); the others are not read."""
        n, bsz = tree.n, m.shape[0]
        idx = np.arange(n)
        down = np.zeros((n, bsz), dtype=np.complex128)
        up = np.zeros((n, bsz), dtype=np.complex128)
        kids = idx[1:]
        par = tree.parent[kids]
        down[kids] = m[:, par, kids].T
        up[kids] = m[:, kids, par].T
        return cls(np.ascontiguousarray(m[:, idx, idx].T, dtype=np.complex128), down, up)

    def __len__(self) -> int:
        return int(self.diag.shape[1])

    def take(self, idx: slice | NDArray[np.intp]) -> TreeMatrix:
        """The matrices ``idx`` of the stack."""
        return TreeMatrix(np.ascontiguousarray(self.diag[:, idx]),
                          np.ascontiguousarray(self.down[:, idx]),
                          np.ascontiguousarray(self.up[:, idx]))

    def dense(self, tree: TreeElimination) -> NDArray[np.complex128]:
        """The matrices, shape (B, n, n)."""
        n, bsz = self.diag.shape
        m = np.zeros((bsz, n, n), dtype=np.complex128)
        idx = np.arange(n)
        m[:, idx, idx] = self.diag.T
        kids = idx[1:]
        par = tree.parent[kids]
        m[:, par, kids] = self.down[kids].T
        m[:, kids, par] = self.up[kids].T
        return m

    def frobenius(self) -> NDArray[np.float64]:
        """``‖M_b‖_F``, shape (B,)."""
        return np.asarray(np.sqrt((np.abs(self.diag) ** 2 + np.abs(self.down) ** 2
                                   + np.abs(self.up) ** 2).sum(axis=0)))


def _rows_norm(x: NDArray[np.complex128]) -> NDArray[np.float64]:
    """``‖X_b‖_F`` of a node-major stack (shape (N, B, N))."""
    re, im = x.real, x.imag
    return np.sqrt((np.vecdot(re, re) + np.vecdot(im, im)).sum(axis=0))


AIM_POWER_STEPS = 16
"""Power iterations on ``T_σ`` before the Rayleigh-quotient steps of :func:`aim`."""

AIM_RQI_STEPS = 3
"""Rayleigh-quotient iterations of :func:`aim`."""

AIM_MIN_NODES = 40
"""Trees smaller than this are not aimed (:func:`aim` then costs more than the squarings
it saves: measured on random trees of 16 to 100 nodes)."""

AIM_OFFSET = 1e-3
"""The aimed shift is ``s = −conj(θ) (1 + AIM_OFFSET)``: close enough to the mirror image of
θ that its eigenvalue maps to ``|μ| ≈ 2 |Re λ| / (AIM_OFFSET |λ|)``, far enough that
``Y + s̄I`` stays well conditioned (``‖(Y + s̄I)⁻¹‖ ~ 1 / (AIM_OFFSET |θ|)``, the residual
check bounds what that costs; the comparison with other offsets: docs, benchmarks)."""


def aim(tm: TreeMatrix, tree: TreeElimination,
        sigma: NDArray[np.float64]) -> NDArray[np.complex128]:
    """A shift s for each draw's Cayley transform, aimed at an unstable eigenvalue.

    Any s with ``Re s > 0`` gives an exact test (:func:`cayley_tree`); this one only
    makes the unstable eigenvalue it finds dominate, so that the trace test proves
    instability with few or no squarings. θ is sought for ``Y = M_FF − 1 M_0F`` by
    power iteration on ``T_σ`` (its dominant eigenvalue is an unstable one when it
    dominates at all) and Rayleigh-quotient iteration, each step one O(n) tree solve,
    starting from the agents whose diagonal entry points left. Where θ has
    ``Re θ < 0``, ``s = −conj(θ)(1 + AIM_OFFSET)`` (``|λ − s|`` large, ``|λ + s̄|`` small
    for λ ≈ θ); elsewhere s = σ. Nothing here is trusted: θ need not be an eigenvalue.

    Parameters
    ----------
    tm : TreeMatrix
    tree : TreeElimination
    sigma : ndarray, shape (B,)

    Returns
    -------
    ndarray of complex, shape (B,)
    """
    n, bsz = tm.diag.shape
    diag = tm.diag[1:]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        v = np.maximum(-diag.real / np.abs(diag), 0.05).astype(np.complex128)

        def normalized(u: NDArray[np.complex128]) -> NDArray[np.complex128]:
            return u / np.sqrt((u.real ** 2 + u.imag ** 2).sum(axis=0))[None, :]

        def z_y(factors: tuple[NDArray[np.complex128], ...], u: NDArray[np.complex128]
                ) -> NDArray[np.complex128]:
            full = np.zeros((n, bsz), dtype=np.complex128)
            full[1:] = u
            w = tree.solve(factors, full)
            return np.asarray(w[1:] - w[0])

        def rayleigh(u: NDArray[np.complex128]) -> NDArray[np.complex128]:
            full = np.zeros((n, bsz), dtype=np.complex128)
            full[1:] = u
            w = tree.matvec(tm, full)
            return np.asarray(np.sum(np.conj(u) * (w[1:] - w[0]), axis=0))

        v = normalized(v)
        fac = tree.factor(tm, sigma.astype(np.complex128))
        for _ in range(AIM_POWER_STEPS):
            v = normalized(v - 2.0 * sigma[None, :] * z_y(fac, v))
        theta = rayleigh(v)
        for _ in range(AIM_RQI_STEPS):
            v = normalized(z_y(tree.factor(tm, -theta), v))
            quotient = rayleigh(v)
            theta = np.where(np.isfinite(quotient), quotient, theta)
        aimed = np.isfinite(theta) & (theta.real < 0.0)
    return np.where(aimed, -np.conj(theta) * (1.0 + AIM_OFFSET), sigma.astype(np.complex128))


def hurwitz_tree(tm: TreeMatrix, tree: TreeElimination, chunk: int | None = None) -> Int8Array:
    """As :func:`hurwitz_dense` for ``Y_b = M_FF − 1 M_0F`` (the non-zero spectrum of each
    tree-structured ``M_b`` of ``tm`` with ``M_b 1 = 0``, F = nodes 1..n−1), without
    forming Y densely or inverting it densely, with the shift of each draw aimed by
    :func:`aim` from :data:`AIM_MIN_NODES` nodes on (the draws the aimed transform leaves
    undecided are tried again with s = σ).

    Parameters
    ----------
    tm : TreeMatrix
    tree : TreeElimination
    chunk : int, optional
        At most this many matrices at once in the O(n²)-per-matrix stage (all at once
        when None); the O(n) aiming treats the whole stack together.
    """
    bsz = len(tm)
    step = bsz if chunk is None else max(1, chunk)
    sigma = SIGMA_FACTOR * tm.frobenius() / math.sqrt(tree.n)
    sigma[sigma == 0.0] = 1.0
    plain = sigma.astype(np.complex128)
    shift = plain if tree.n < AIM_MIN_NODES else aim(tm, tree, sigma)

    def decide(idx: NDArray[np.intp], s: NDArray[np.complex128]) -> Int8Array:
        parts = [cayley_tree(tm.take(idx[lo:lo + step]), tree, s[idx[lo:lo + step]])
                 for lo in range(0, len(idx), step)]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int8)

    out = decide(np.arange(bsz), shift)
    again = np.flatnonzero((out == UNDECIDED) & (shift != plain))
    if len(again):
        out[again] = decide(again, plain)
    return out


def cayley_tree(tm: TreeMatrix, tree: TreeElimination,
                shift: NDArray[np.complex128]) -> Int8Array:
    """Decide, as :func:`hurwitz_dense`, ``Y_b = M_FF − 1 M_0F`` for the tree-structured
    ``M_b`` of ``tm`` with ``M_b 1 = 0`` (F = nodes 1..n−1), through the Cayley transform
    with the shift ``s_b`` (``Re s_b > 0``): ``T = (Y + s̄I)⁻¹ (Y − sI) = I − 2 Re(s)
    (Y + s̄I)⁻¹``, whose eigenvalues ``μ = (λ − s)/(λ + s̄)`` satisfy ``|λ + s̄|² (|μ|² − 1)
    = −4 Re(s) Re(λ)``, so ρ(T) < 1 exactly when Y is stable, whatever s.

    With ``Z = (M + s̄I)⁻¹`` (:meth:`TreeElimination.inverse`), ``Z_Y = Z_FF − 1 Z_0F`` is
    ``(Y + s̄I)⁻¹`` when M 1 = 0 (the change of coordinates ``p_0 = q_0``,
    ``p_F = 1 q_0 + q_F`` makes M and Z block triangular); its residual against Y is
    computed from M's tree entries, so :func:`decide_powers` starts from the same
    rigorous error bound as the dense path.

    Parameters
    ----------
    tm : TreeMatrix
    tree : TreeElimination
    shift : ndarray, shape (B,), complex
        s_b, ``Re s_b > 0``.
    """
    n, bsz = tm.diag.shape
    size = n - 1
    cshift = np.conj(shift)
    x = tree.inverse(tm, cshift)
    x[1:] -= x[0]
    z_y = x[1:, :, 1:]  # node-major rows of Z_Y = Z_FF − 1 Z_0F, shape (N, B, N)
    # Y + s̄I = P − 1 r: P = M_FF + s̄I on the tree's pattern, r = M_0F (children of 0)
    first = np.flatnonzero(tree.parent == 0)
    with np.errstate(invalid="ignore", over="ignore"):
        res = z_y * (tm.diag[1:] + cshift[None, :])[:, :, None]
        for i in range(2, n):  # the edges (i, p(i)) inside F
            p = int(tree.parent[i])
            if p > 0:
                res[i - 1] += tm.up[i][:, None] * z_y[p - 1]
                res[p - 1] += tm.down[i][:, None] * z_y[i - 1]
        row0 = np.zeros((bsz, size), dtype=np.complex128)
        for c in first.tolist():
            row0 += tm.down[c][:, None] * z_y[c - 1]
        res -= row0[None]
        res[np.arange(size), :, np.arange(size)] -= 1.0
        norm_res = _rows_norm(res)
        del res
        norm_shift = _deflated_norm(tm, tree, cshift)
        norm_z = _rows_norm(z_y)
        # each residual entry sums the pattern terms of its row, those of r and the −1
        terms = tree.rows.shape[1] + len(first) + 1
        norm_r = norm_res + gamma_real(terms) * (norm_shift * norm_z + math.sqrt(size))
    t = np.empty((bsz, size, size), dtype=np.complex128)
    scale = 2.0 * shift.real
    np.multiply(z_y.transpose(1, 0, 2), (-scale)[:, None, None], out=t)
    del z_y, x
    t[:, np.arange(size), np.arange(size)] += 1.0
    err = transform_error(0.5 * scale, norm_z, norm_r, size)
    return decide_powers(t, err)


def _deflated_norm(tm: TreeMatrix, tree: TreeElimination,
                   shift: NDArray[np.complex128]) -> NDArray[np.float64]:
    """``‖Y + cI‖_F`` for ``Y = M_FF − 1 M_0F`` (M of ``tm``), in O(n): with
    ``P = M_FF + cI`` and ``r = M_0F``, the entries on the tree's pattern are
    ``P_ij − r_j``, those off it ``−r_j``."""
    n, bsz = tm.diag.shape
    size = n - 1
    first = np.flatnonzero(tree.parent == 0)
    r = np.zeros((n, bsz), dtype=np.complex128)  # r_j in row j (node j), 0 in row 0
    r[first] = tm.down[first]
    r2 = np.abs(r) ** 2
    on = np.abs(tm.diag[1:] + shift[None, :] - r[1:]) ** 2  # the diagonal of F
    covered = r2[1:].sum(axis=0)
    kids = np.flatnonzero(tree.parent > 0)
    par = tree.parent[kids]
    # entries (i, p(i)) = up_i − r_p and (p(i), i) = down_i − r_i, for edges inside F
    on_sum = (on.sum(axis=0) + (np.abs(tm.up[kids] - r[par]) ** 2).sum(axis=0)
              + (np.abs(tm.down[kids] - r[kids]) ** 2).sum(axis=0))
    covered = covered + r2[par].sum(axis=0) + r2[kids].sum(axis=0)
    off = size * r2.sum(axis=0) - covered
    return np.asarray(np.sqrt(np.maximum(on_sum + off, 0.0)))
