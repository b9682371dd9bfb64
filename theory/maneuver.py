"""Maneuver design: motion parameters μ_ij, the matrices M̂ and Λ̂, and the κ limits.

The design rule (the paper's eq. vs) is that every agent ``i`` gets the same
steady-state velocity::

    v* = κ Σ_{j ∈ N_i} μ_ij z*_ij ,   z*_ij = p*_i - p*_j .

``μ_ij`` is a scalar when agent i's reference vectors span R^m (minimum-norm solution of
the m × d_i system), and an m × m matrix otherwise (section musdis): the minimum
Frobenius-norm solution ``μ_ij = w z*_ijᵀ / Σ_j |z*_ij|²`` with ``w = v*/κ``.

With ``M̂`` (m·n × m·|E|) holding block ``μ_{tail,head}`` at (tail, k) and
``-μ_{head,tail}`` at (head, k) (paper eq. M), ``Λ̂ = M̂ B̄ᵀ`` and ``κ Λ̂ p* = 1_n ⊗ v*``.

Note that ``κ`` only fixes the normalisation of μ: for a given v* the closed loop
``ṗ = -D_x(L̄ - κΛ̂)p + L̄p*`` is the same whatever κ. The κ limits below are those of
Proposition 1 and of the spectrum *for the designed μ held fixed*, so
``κ_critical / κ`` is the factor by which the designed velocity could be scaled up
before the formation loses stability.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    import scipy.sparse as sp

from driftswarm.theory.graph import Graph, kron_eye

FloatArray = NDArray[np.float64]


class ManeuverError(ValueError):
    """The requested maneuver cannot be designed for this formation."""


@dataclass(frozen=True)
class Maneuver:
    """Designed motion parameters.

    Attributes
    ----------
    velocity : ndarray, shape (m,)
        Desired common velocity v*.
    kappa : float
        Gain κ (non-zero).
    mu_tail, mu_head : ndarray, shape (|E|, m, m)
        ``mu_tail[k] = μ_{tail,head}`` and ``mu_head[k] = μ_{head,tail}`` for edge k.
        A scalar μ is stored as ``μ I_m``.
    scalar : ndarray of bool, shape (n,)
        Whether agent i's parameters are scalars (its reference vectors span R^m).
    """

    velocity: FloatArray
    kappa: float
    mu_tail: FloatArray
    mu_head: FloatArray
    scalar: NDArray[np.bool_]


def design_maneuver(
    graph: Graph, p_star: NDArray[np.float64], velocity: NDArray[np.float64], kappa: float
) -> Maneuver:
    """Design μ_ij so that ``κ Σ_j μ_ij z*_ij = v*`` for every agent.

    Parameters
    ----------
    graph : Graph
    p_star : ndarray, shape (n, m)
        Reference positions.
    velocity : ndarray, shape (m,)
        Desired velocity v* (units per second).
    kappa : float
        Non-zero gain κ.

    Raises
    ------
    ManeuverError
        If κ is zero or not finite, or an agent's reference vectors are all zero while
        ``v* != 0``.
    """
    p = np.asarray(p_star, dtype=np.float64)
    n, m = p.shape
    v = np.asarray(velocity, dtype=np.float64).reshape(-1)
    if v.shape != (m,):
        raise ManeuverError(f"velocity must have {m} components")
    if not np.isfinite(kappa) or kappa == 0.0:
        raise ManeuverError("kappa must be finite and non-zero")
    w = v / kappa
    zs = p[graph.tails] - p[graph.heads]
    mu_tail = np.zeros((graph.n_edges, m, m))
    mu_head = np.zeros((graph.n_edges, m, m))
    scalar = np.zeros(n, dtype=bool)
    for i, nbrs in enumerate(graph.neighbours()):
        if not nbrs:
            raise ManeuverError(f"agent index {i} has no neighbours")
        zi = np.stack([sign * zs[k] for _, k, sign in nbrs], axis=1)  # (m, d_i)
        blocks, scalar[i] = design_agent(zi, w, i)
        for (_, k, sign), blk in zip(nbrs, blocks, strict=True):
            if sign > 0:
                mu_tail[k] = blk
            else:
                mu_head[k] = blk
    return Maneuver(velocity=v, kappa=float(kappa), mu_tail=mu_tail, mu_head=mu_head, scalar=scalar)


def design_agent(zi: NDArray[np.float64], w: NDArray[np.float64], index: int
                 ) -> tuple[list[FloatArray], bool]:
    """One agent's motion parameters: blocks ``μ_ij`` with ``Σ_j μ_ij z*_ij = w = v*/κ``.

    Parameters
    ----------
    zi : ndarray, shape (m, d_i)
        The agent's reference vectors ``z*_ij`` as columns, in neighbour order.
    w : ndarray, shape (m,)
        ``v* / κ``.
    index : int
        The agent's index (for the error message).

    Returns
    -------
    blocks : list of d_i arrays of shape (m, m)
        ``μ_ij I_m`` with the minimum-norm scalars when the ``z*_ij`` span R^m, else
        ``w z*_ijᵀ / Σ_j |z*_ij|²``.
    scalar : bool
        Whether the parameters are scalars.

    Raises
    ------
    ManeuverError
        All of the agent's reference vectors are zero while ``w != 0``.
    """
    m = zi.shape[0]
    eye = np.eye(m)
    if np.linalg.matrix_rank(zi) == m:
        return [mu * eye for mu in np.linalg.pinv(zi) @ w], True
    total = float(np.sum(zi * zi))
    if total == 0.0:
        if np.any(w != 0.0):
            raise ManeuverError(f"agent index {index}: all its reference vectors are zero, "
                                "so no velocity can be designed")
        return [np.zeros((m, m)) for _ in range(zi.shape[1])], False
    return [np.outer(w, zi[:, c]) / total for c in range(zi.shape[1])], False


def m_hat(graph: Graph, man: Maneuver) -> sp.csr_matrix:
    """``M̂`` (eq. Mhat), shape (n·m, |E|·m): block (tail,k) = μ_{tail,head}, (head,k) = -μ_{head,tail}."""
    import scipy.sparse as sp

    m = man.mu_tail.shape[1]
    ne = graph.n_edges
    k = np.arange(ne)
    rows = np.concatenate([graph.tails, graph.heads])
    cols = np.concatenate([k, k])
    data = np.concatenate([man.mu_tail, -man.mu_head])
    coo = sp.coo_matrix((np.ones(2 * ne), (rows, cols)), shape=(graph.n, ne))
    # assemble blockwise: entry (r, c) of block b goes to (r*m + a, c*m + d)
    a_idx, d_idx = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    big_rows = (coo.row[:, None, None] * m + a_idx[None]).reshape(-1)
    big_cols = (coo.col[:, None, None] * m + d_idx[None]).reshape(-1)
    return sp.csr_matrix(
        (data.reshape(-1), (big_rows, big_cols)), shape=(graph.n * m, ne * m)
    )


def lambda_hat(graph: Graph, man: Maneuver) -> sp.csr_matrix:
    """``Λ̂ = M̂ B̄ᵀ`` (eq. Lamh), shape (n·m, n·m)."""
    import scipy.sparse as sp

    m = man.mu_tail.shape[1]
    return sp.csr_matrix(m_hat(graph, man) @ kron_eye(graph.incidence(), m).T)


def designed_velocities(graph: Graph, p_star: NDArray[np.float64], man: Maneuver) -> FloatArray:
    """Per-agent designed velocity ``v*_i = κ (Λ̂ p*)_i``, shape (n, m)."""
    p = np.asarray(p_star, dtype=np.float64)
    return (man.kappa * (lambda_hat(graph, man) @ p.reshape(-1))).reshape(p.shape)


def kappa_bound(graph: Graph, man: Maneuver,
                sensors: NDArray[np.float64] | None = None) -> float | None:
    """Sufficient bound of Proposition 1: ``ω* λ_min(B̄ᵀB̄) / ||B̄ᵀ M̂||₂``.

    The proposition is proved for ideal sensors (``D_x = I``) on trees with uniform
    weights; with distorted sensors it bounds nothing (three agents with every rotation
    1.5 rad and κ = 5 are unstable under a "bound" of 7.07), so none is given.

    Parameters
    ----------
    graph : Graph
    man : Maneuver
    sensors : ndarray, shape (n, m, m), optional
        ``D_i``; identity when omitted.

    Returns
    -------
    float or None
        The bound on |κ| for the designed μ held fixed (``inf`` when ``M̂ = 0``: no bound
        needed); ``None`` when the proposition does not apply: the graph is not a tree,
        the weights are not uniform, or some sensor is not ideal.
    """
    if not graph.is_tree() or not np.allclose(graph.weights, graph.weights[0]):
        return None
    if sensors is not None and not ideal_sensors(sensors):
        return None
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    m = man.mu_tail.shape[1]
    omega = float(graph.weights[0])
    b = graph.incidence()
    btb = sp.csr_matrix(b.T @ b)
    if btb.shape[0] <= 400:
        lam_min = float(np.linalg.eigvalsh(btb.toarray())[0])
    else:
        lam_min = float(spla.eigsh(btb, k=1, sigma=0.0, which="LM", return_eigenvectors=False)[0])
    bm = sp.csr_matrix(kron_eye(b, m).T @ m_hat(graph, man))
    if bm.nnz == 0:
        return float("inf")
    if min(bm.shape) <= 800:
        norm = float(np.linalg.norm(bm.toarray(), 2))
    else:
        norm = float(spla.svds(bm, k=1, return_singular_vectors=False)[0])
    return omega * lam_min / norm


def ideal_sensors(sensors: NDArray[np.float64]) -> bool:
    """Whether every ``D_i`` (shape (n, m, m)) is the identity (to 1e-12)."""
    m = sensors.shape[1]
    return bool(np.allclose(sensors, np.eye(m)[None], rtol=0.0, atol=1e-12))
