"""The closed loop of every run: ``ṗ = -A p + c``.

With sensors ``D_x = blockdiag(a_i R_i)`` and an optional maneuver ``κΛ̂``::

    A = D_x L̄ - κ Λ̂_D,   c = L̄ p*,

where ``Λ̂_D = M̂_D B̄ᵀ`` takes the blocks ``μ_ij D_i``: agent i applies μ_ij to its own
measurement ``D_i z_ij``, as its control law
``u_i = -Σ_j ω_ij (D_i z_ij - z*_ij) + κ Σ_j μ_ij D_i z_ij`` says. For scalar μ this is
exactly the compact ``D_x (L̄ - κΛ̂)``; for matrix μ with distorted sensors the compact
formula would apply D_i after μ_ij, which is not what the control law does.

``κ = 0`` with ``D_x = I`` is eq. uLcon; ``D_x = I`` is eq. Lwtil3; ``κ = 0`` is eq. cldx.
A pinned (crashed) agent contributes zero rows: its body does not move.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from driftswarm.theory.graph import Graph, kron_eye
from driftswarm.theory.maneuver import Maneuver, lambda_hat
from driftswarm.theory.sensors import block_diag

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LinearSwarm:
    """``ṗ = -A p + c`` for n agents in dimension m.

    Attributes
    ----------
    a : scipy.sparse.csr_matrix, shape (n·m, n·m)
    c : ndarray, shape (n·m,)
    n, m : int
    pinned : tuple of int
        Agent indices held still (zero rows in A and c).
    """

    a: sp.csr_matrix
    c: FloatArray
    n: int
    m: int
    pinned: tuple[int, ...] = field(default_factory=tuple)

    def rhs(self, p: NDArray[np.float64]) -> FloatArray:
        """Velocity ``-A p + c`` for a stacked configuration p of length n·m."""
        return np.asarray(-(self.a @ p) + self.c, dtype=np.float64)


def sensed_laplacian(graph: Graph, m: int,
                     sensors: NDArray[np.float64] | None = None) -> sp.csr_matrix:
    """``D_x L̄``, shape (n·m, n·m): every agent's consensus term through its own sensor
    (``L̄`` when ``sensors`` is None)."""
    lbar = kron_eye(graph.laplacian(), m)
    return lbar if sensors is None else sp.csr_matrix(block_diag(sensors) @ lbar)


def sensed_lambda_hat(graph: Graph, maneuver: Maneuver,
                      sensors: NDArray[np.float64] | None = None) -> sp.csr_matrix:
    """``Λ̂_D = M̂_D B̄ᵀ``, shape (n·m, n·m), with blocks ``μ_ij D_i``: agent i applies its
    motion parameters to its own measurement ``D_i z_ij`` (``Λ̂`` when ``sensors`` is None)."""
    man = maneuver
    if sensors is not None:
        man = replace(man, mu_tail=np.einsum("kab,kbc->kac", man.mu_tail, sensors[graph.tails]),
                      mu_head=np.einsum("kab,kbc->kac", man.mu_head, sensors[graph.heads]))
    return lambda_hat(graph, man)


def closed_loop(
    graph: Graph,
    p_star: NDArray[np.float64],
    sensors: NDArray[np.float64] | None = None,
    maneuver: Maneuver | None = None,
    pinned: tuple[int, ...] = (),
) -> LinearSwarm:
    """Assemble ``A = D_x L̄ - κΛ̂_D`` and ``c = L̄ p*``.

    Parameters
    ----------
    graph : Graph
    p_star : ndarray, shape (n, m)
    sensors : ndarray, shape (n, m, m), optional
        Blocks ``D_i = a_i R_i``; identity when omitted.
    maneuver : Maneuver, optional
    pinned : tuple of int
        Agents whose rows are zeroed (a body that stays where it is).
    """
    p = np.asarray(p_star, dtype=np.float64)
    n, m = p.shape
    lbar = kron_eye(graph.laplacian(), m)
    a = sensed_laplacian(graph, m, sensors)
    if maneuver is not None:
        a = sp.csr_matrix(a - maneuver.kappa * sensed_lambda_hat(graph, maneuver, sensors))
    c = np.asarray(lbar @ p.reshape(-1), dtype=np.float64)
    if pinned:
        keep = np.ones(n * m)
        for i in pinned:
            keep[i * m : (i + 1) * m] = 0.0
        a = sp.csr_matrix(sp.diags(keep) @ a)
        c = c * keep
    a.eliminate_zeros()
    return LinearSwarm(a=a, c=c, n=n, m=m, pinned=tuple(sorted(pinned)))
