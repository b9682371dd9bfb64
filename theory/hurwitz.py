"""Batched exact stability decisions: is every eigenvalue of each ``Y_b`` in the open
right half-plane?

For a stack of square matrices ``Y_b`` (real or complex, shape (B, N, N)) this decides,
without computing a spectrum, whether ``ρ(T_b) < 1`` or ``ρ(T_b) > 1`` for the Cayley
transform ``T = (Y + σI)⁻¹ (Y − σI) = I − 2σ (Y + σI)⁻¹`` (σ > 0). It maps an eigenvalue
λ of Y to ``μ = (λ − σ)/(λ + σ)``, and ``|λ + σ|² (|μ|² − 1) = −4σ Re λ``, so

- every ``Re λ > 0`` (stable) exactly when ``ρ(T) < 1``;
- some ``Re λ < 0`` (unstable) exactly when ``ρ(T) > 1``.

Two facts about any N × N matrix X and integer j ≥ 1 decide it from the powers
``T^j``, ``j = 2^k``, computed by k repeated squarings:

- ``ρ(X)^j ≤ ‖X^j‖₂ ≤ ‖X^j‖_F``: ``‖T^j‖_F < e^{−c}`` proves ``ρ(T) < e^{−c/j}``;
- ``|tr X^j| = |Σ μ_i^j| ≤ N ρ(X)^j``: ``|tr T^j| > N e^{c}`` (or the same for
  ``tr T^{2j} = Σ_{il} (T^j)_{il} (T^j)_{li}``, an O(N²) sum) proves ``ρ(T) > e^{c/j}``.

Nothing is taken on trust from floating point:

- the computed ``Z ≈ (Y + σI)⁻¹`` has the residual ``R = (Y + σI) Z − I``; Z is then
  exactly ``(Ỹ + σI)⁻¹`` with ``‖Ỹ − Y‖ ≤ ‖R‖ ‖Y + σI‖ / (1 − ‖R‖)``, and a draw is decided
  here only when that backward error is below :data:`BACKWARD_TOL` ``· ‖Y‖_F``, i.e. the
  decision is exact for a matrix as close to Y as a dense eigenvalue solver's own
  backward error allows for;
- each squaring ``fl(X X) = X X + E`` with ``‖E‖_F ≤ γ ‖X‖_F²`` (γ = :data:`GAMMA_PER_ROW`
  · (N + 2) · u); the bound ``e_k`` on the error of the k-th power is carried along,
  ``e_k ≤ e_{k−1} (2 ‖X_{k−1}‖ + e_{k−1}) + γ ‖X_{k−1}‖²``, and subtracted from (or added
  to) every norm and trace a decision rests on (``|tr Δ| ≤ √N ‖Δ‖_F``);
- a decision needs the margin c = :data:`MARGIN` within :data:`MAX_LEVELS` squarings, so
  every decided matrix has ``|log ρ(T)| ≥ c / 2^MAX_LEVELS``; the rest (eigenvalues within
  that of the imaginary axis, a failed residual, a grown error bound) are returned
  undecided (0), for a dense spectrum to decide.

For a tree-structured matrix ``M = Y``'s undeflated form (one zero mode, right
eigenvector ``1``), :class:`TreeElimination` computes ``(M + σI)⁻¹`` by Gaussian
elimination leaves first (no fill-in, O(n²) per matrix for the dense inverse) instead
of a dense O(n³) inversion.

Pure numpy: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.theory.graph import Graph

Array = NDArray[np.inexact[Any]]
Int8Array = NDArray[np.int8]

MARGIN = 1.0
"""c: a decision needs ``‖T^j‖_F < e^{−c}`` or ``|tr T^j| > N e^{c}``."""

MAX_LEVELS = 20
"""Squarings tried (``j ≤ 2^20``) before a matrix is left undecided."""

BACKWARD_TOL = 1e-9
"""Largest backward error ``‖Ỹ − Y‖_F / ‖Y‖_F`` of the computed Cayley transform. The
bound is the rigorous worst case (the residual plus ``γ ‖Y + σI‖_F ‖Z‖_F`` for its own
rounding), which at N = 99 comes to about 1e-11 where the computed residual alone gives
about 3e-15."""

MAX_POWER_ERROR = 1e-2
"""Largest relative error bound of a computed power that a decision may rest on."""

GAMMA_PER_ROW = 4.0
"""γ = GAMMA_PER_ROW · (N + 2) · u bounds one product's rounding, ``‖E‖_F ≤ γ ‖A‖_F ‖B‖_F``
(the textbook bound is ``(N u)/(1 − N u)`` for real and about 2√2 times that for complex
arithmetic)."""

UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2.0

STABLE: int = 1
UNSTABLE: int = -1
UNDECIDED: int = 0


def _gamma(n: int) -> float:
    return GAMMA_PER_ROW * (n + 2) * UNIT_ROUNDOFF


def frobenius(x: Array) -> NDArray[np.float64]:
    """``‖X_b‖_F`` of each matrix of a stack (shape (B, N, N)), without the complex
    temporaries of ``numpy.linalg.norm``."""
    flat = np.ascontiguousarray(x).reshape(len(x), -1)
    if np.iscomplexobj(flat):
        flat = flat.view(np.float64)
    return np.sqrt(np.vecdot(flat, flat))


def decide_powers(t: Array, err: NDArray[np.float64], max_levels: int = MAX_LEVELS,
                  margin: float = MARGIN) -> Int8Array:
    """Decide ``ρ(T_b) < 1`` or ``> 1`` for each matrix of a stack (module docstring).

    Parameters
    ----------
    t : ndarray, shape (B, N, N), real or complex
        The matrices T (the Cayley transforms).
    err : ndarray, shape (B,)
        A bound on ``‖T_computed − T_exact‖_F`` (absolute).
    max_levels : int
        Squarings tried.
    margin : float
        c (dimensionless).

    Returns
    -------
    ndarray of int8, shape (B,)
        :data:`STABLE` (``ρ < 1``), :data:`UNSTABLE` (``ρ > 1``) or :data:`UNDECIDED`.
    """
    bsz, size, _ = t.shape
    out = np.zeros(bsz, dtype=np.int8)
    gam, gam_sum = _gamma(size), _gamma(size * size)
    log_n, sqrt_n = math.log(size), math.sqrt(size)
    finite = np.isfinite(err)
    act = np.flatnonzero(finite)
    x = t if finite.all() else t[act]
    log_scale = np.zeros(len(act))  # the power T^j is e^{log_scale} · x
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.asarray(err[act] / frobenius(x))  # ‖Δx‖_F ≤ rel ‖x‖_F
    for level in range(max_levels + 1):
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            f = frobenius(x)
            e = rel * f
            log_f = np.log(f)
            usable = np.isfinite(f) & (rel <= MAX_POWER_ERROR)
            # ‖T^j‖_F ≤ e^{log_scale} (f + e), f itself computed to (1 + γ)
            stable = usable & (log_scale + log_f + np.log1p(rel) + np.log1p(gam_sum) < -margin)
            # |tr T^j| ≥ e^{log_scale} (|tr x| − √N e − rounding of the sum), likewise for
            # tr T^{2j} = Σ x_il x_li with |tr(x + Δ)² − tr x²| ≤ 2 f e + e²
            low1 = np.abs(np.trace(x, axis1=1, axis2=2)) - sqrt_n * (e + gam_sum * f)
            # |tr x²| ≤ ‖x‖_F²: the O(N²) sum can only decide where that bound allows
            low2 = np.zeros(len(x))
            big = 2.0 * (log_scale + log_f) > log_n + margin
            if big.any():
                xb = x[big]
                low2[big] = (np.abs(np.einsum("bij,bji->b", xb, xb))
                             - (2.0 * e[big] * f[big] + e[big] ** 2 + gam_sum * f[big] ** 2))
            unstable = usable & ~stable & (
                (log_scale + np.log(np.maximum(low1, 0.0)) > log_n + margin)
                | (2.0 * log_scale + np.log(np.maximum(low2, 0.0)) > log_n + margin))
        out[act[stable]] = STABLE
        out[act[unstable]] = UNSTABLE
        keep = usable & ~stable & ~unstable & (f > 0.0)
        if level == max_levels or not keep.any():
            break
        if not keep.all():
            act, x, f, rel, log_scale = act[keep], x[keep], f[keep], rel[keep], log_scale[keep]
        log_scale = 2.0 * (log_scale + np.log(f))
        x = x @ x
        x *= (1.0 / (f * f))[:, None, None]  # the square of x / f, to 2u per entry
        with np.errstate(divide="ignore", invalid="ignore"):
            # ‖x / f‖_F = 1: the product's error is ≤ rel (2 + rel) + γ, the scaling's 2u
            rel = (rel * (2.0 + rel) + gam + 2.0 * UNIT_ROUNDOFF) / frobenius(x)
    return out


def cayley_dense(y: Array) -> tuple[Array, NDArray[np.float64]]:
    """The Cayley transforms ``T_b = I − 2σ_b (Y_b + σ_b I)⁻¹`` of a stack, with
    ``σ_b = ‖Y_b‖_F / √N``, and a bound on each one's error.

    Parameters
    ----------
    y : ndarray, shape (B, N, N), real or complex

    Returns
    -------
    t : ndarray, shape (B, N, N)
    err : ndarray, shape (B,)
        A bound on ``‖T_b − T(Ỹ_b)‖_F`` where ``T(Ỹ_b)`` is the exact transform of a
        matrix within :data:`BACKWARD_TOL` · ‖Y_b‖_F of ``Y_b``; ``inf`` where no such
        matrix was found (the residual was too large or the inversion failed).
    """
    bsz, size, _ = y.shape
    eye = np.eye(size)
    norm_y = frobenius(y)
    sigma = norm_y / math.sqrt(size)
    sigma[sigma == 0.0] = 1.0
    shifted = y + sigma[:, None, None] * eye
    try:
        z = np.linalg.inv(shifted)
    except np.linalg.LinAlgError:
        return np.zeros_like(y), np.full(bsz, np.inf)
    res = shifted @ z
    res[:, np.arange(size), np.arange(size)] -= 1.0
    norm_shift = frobenius(shifted)
    norm_z = frobenius(z)
    norm_r = frobenius(res) + _gamma(size) * (norm_shift * norm_z
                                                                 + math.sqrt(size))
    return _transform(z, sigma, norm_r, norm_shift, norm_y)


def _transform(z: Array, sigma: NDArray[np.float64], norm_r: NDArray[np.float64],
               norm_shift: NDArray[np.float64], norm_y: NDArray[np.float64]
               ) -> tuple[Array, NDArray[np.float64]]:
    """``T = I − 2σZ`` and its error bound, given ``Z ≈ (Y + σI)⁻¹`` with residual norm
    ``norm_r`` (upper bound), ``‖Y + σI‖_F ≤ norm_shift`` and ``‖Y‖_F = norm_y``."""
    size = z.shape[1]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        backward = norm_r * norm_shift / (1.0 - norm_r)
        good = np.isfinite(backward) & (norm_r < 0.5) & (backward <= BACKWARD_TOL * norm_y)
        # rounding of I − 2σZ: at most 2u per entry of |I| + 2σ|Z|
        err = 2.0 * UNIT_ROUNDOFF * (math.sqrt(size) + 2.0 * sigma * frobenius(z))
        t = z * (-2.0 * sigma)[:, None, None]
        t[:, np.arange(size), np.arange(size)] += 1.0
    return t, np.where(good, err, np.inf)


def hurwitz_dense(y: Array) -> Int8Array:
    """Decide for each ``Y_b`` (shape (B, N, N)) whether every eigenvalue has ``Re λ > 0``
    (:data:`STABLE`), some has ``Re λ < 0`` (:data:`UNSTABLE`), or leave it
    :data:`UNDECIDED` (module docstring)."""
    t, err = cayley_dense(y)
    return decide_powers(t, err)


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
    """

    n: int
    parent: NDArray[np.int64]
    order: NDArray[np.int64]
    rows: NDArray[np.int64]
    mask: NDArray[np.bool_]
    ranks: tuple[tuple[NDArray[np.int64], NDArray[np.int64]], ...]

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
        return cls(graph.n, parent, np.asarray(order, dtype=np.int64), rows, mask, ranks)

    def inverse(self, m: NDArray[np.complex128], shift: NDArray[np.float64]
                ) -> NDArray[np.complex128]:
        """``(M_b + σ_b I)⁻¹`` for each tree-structured ``M_b`` (shape (B, n, n)), node-major:
        ``out[i, b]`` is row i of draw b's inverse, shape (n, B, n).

        ``M + σI = F Π G`` (F unit lower, G unit upper in leaves-first order, no pivoting),
        then two triangular sweeps on the identity: O(n²) per matrix. Non-finite where a
        pivot vanished; the caller checks the residual.

        Parameters
        ----------
        m : ndarray, shape (B, n, n), complex
            Only the diagonal and the tree's entries are read.
        shift : ndarray, shape (B,)
            σ_b.
        """
        bsz, n = m.shape[0], self.n
        idx = np.arange(n)
        piv = m[:, idx, idx] + shift[:, None]
        down = np.zeros((n, bsz), dtype=m.dtype)  # F[p(i), i] = M[p(i), i] / π_i
        up = np.zeros((n, bsz), dtype=m.dtype)  # G[i, p(i)] = M[i, p(i)] / π_i
        kids = self.order[:0:-1].tolist()  # leaves first, the root (order[0]) last
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            for i in kids:
                p = int(self.parent[i])
                down[i] = m[:, p, i] / piv[:, i]
                up[i] = m[:, i, p] / piv[:, i]
                piv[:, p] -= down[i] * m[:, i, p]
            x = np.empty((n, bsz, n), dtype=m.dtype)
            x.fill(0.0)
            x[idx, :, idx] = 1.0
            for i in kids:  # F W = I
                p = int(self.parent[i])
                x[p] -= down[i][:, None] * x[i]
            x *= (1.0 / piv).T[:, :, None]
            for i in reversed(kids):  # G X = Π⁻¹ W, parents first
                x[i] -= up[i][:, None] * x[int(self.parent[i])]
        return x


def _rows_norm(x: NDArray[np.complex128]) -> NDArray[np.float64]:
    """``‖X_b‖_F`` of a node-major stack (shape (N, B, N))."""
    flat = x.view(np.float64)
    return np.sqrt(np.vecdot(flat, flat).sum(axis=0))


def hurwitz_tree(m: NDArray[np.complex128], tree: TreeElimination) -> Int8Array:
    """As :func:`hurwitz_dense` for ``Y_b = M_FF − 1 M_0F`` (the non-zero spectrum of a
    tree-structured ``M_b`` with ``M_b 1 = 0``, F = nodes 1..n−1), without forming Y
    densely or inverting it densely.

    With ``Z = (M + σI)⁻¹`` (:meth:`TreeElimination.inverse`), ``Z_Y = Z_FF − 1 Z_0F`` is
    ``(Y + σI)⁻¹`` when M 1 = 0 (the change of coordinates ``p_0 = q_0``,
    ``p_F = 1 q_0 + q_F`` makes M and Z block triangular); its residual against Y is
    computed from M's tree entries, so :func:`decide_powers` rests on the same backward
    error check as the dense path.

    Parameters
    ----------
    m : ndarray, shape (B, n, n), complex
    tree : TreeElimination
    """
    bsz, n = m.shape[0], tree.n
    size = n - 1
    sigma = frobenius(m) / math.sqrt(n)
    sigma[sigma == 0.0] = 1.0
    x = tree.inverse(m, sigma)
    z_y = x[1:, :, 1:] - x[:1, :, 1:]  # node-major rows of Z_Y, shape (N, B, N)
    del x
    # Y + σI = P − 1 r: P = M_FF + σI on the tree's pattern, r = M_0F (children of 0)
    idx = np.arange(1, n)
    first = np.flatnonzero(tree.parent == 0)
    with np.errstate(invalid="ignore", over="ignore"):
        res = z_y * (m[:, idx, idx] + sigma[:, None]).T[:, :, None]
        for i in range(2, n):  # the edges (i, p(i)) inside F
            p = int(tree.parent[i])
            if p > 0:
                res[i - 1] += m[:, i, p][:, None] * z_y[p - 1]
                res[p - 1] += m[:, p, i][:, None] * z_y[i - 1]
        row0 = np.zeros((bsz, size), dtype=m.dtype)
        for c in first.tolist():
            row0 += m[:, 0, c][:, None] * z_y[c - 1]
        res -= row0[None]
        res[np.arange(size), :, np.arange(size)] -= 1.0
        norm_res = _rows_norm(res)
        del res
        norm_y, norm_shift = _deflated_norms(m, tree, sigma)
        # each residual entry sums the pattern terms of its row, those of r and the −1
        terms = tree.rows.shape[1] + len(first) + 1
        norm_r = norm_res + _gamma(terms) * (norm_shift * _rows_norm(z_y) + math.sqrt(size))
    z = np.empty((bsz, size, size), dtype=m.dtype)
    z[...] = z_y.transpose(1, 0, 2)
    del z_y
    t, err = _transform(z, sigma, norm_r, norm_shift, norm_y)
    return decide_powers(t, err)


def _deflated_norms(m: NDArray[np.complex128], tree: TreeElimination,
                    sigma: NDArray[np.float64]
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``‖Y‖_F`` and ``‖Y + σI‖_F`` for ``Y = M_FF − 1 M_0F`` (M tree-structured, shape
    (B, n, n)), in O(n): the pattern entries are ``P_ij − r_j``, the others ``−r_j``."""
    n, size = tree.n, tree.n - 1
    rows, mask = tree.rows, tree.mask
    src = np.broadcast_to(np.arange(1, n)[:, None], rows.shape)
    pvals = np.where(mask, m[:, src, rows + 1], 0.0)  # (B, n − 1, K)
    first = np.flatnonzero(tree.parent == 0)
    r = np.zeros((m.shape[0], size), dtype=m.dtype)
    r[:, first - 1] = m[:, 0, first]
    r_cols = r[:, rows]
    off = size * np.sum(np.abs(r) ** 2, axis=1) - np.sum(np.where(mask, np.abs(r_cols) ** 2, 0.0),
                                                         axis=(1, 2))
    y2 = np.sum(np.where(mask, np.abs(pvals - r_cols) ** 2, 0.0), axis=(1, 2))
    pvals[:, :, 0] += sigma[:, None]
    s2 = np.sum(np.where(mask, np.abs(pvals - r_cols) ** 2, 0.0), axis=(1, 2))
    return np.sqrt(np.maximum(y2 + off, 0.0)), np.sqrt(np.maximum(s2 + off, 0.0))
