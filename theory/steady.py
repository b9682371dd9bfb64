"""Steady state ``p(t) → p̃ + (1_n ⊗ ṽ) t`` of ``ṗ = -A p + c``.

General form (any connected graph, sensors and maneuver combined; the paper proves the
tree case only):

- ``W`` (n·m × m) spans the left null space of ``A`` (``Wᵀ A = 0``);
- ``ṽ = (Wᵀ (1_n ⊗ I_m))⁻¹ Wᵀ c``;
- ``p̃`` solves ``A p̃ = c - 1_n ⊗ ṽ`` and is centred on the origin.

Both solves ground one agent's m coordinates and use one sparse LU of the remaining
(n-1)·m × (n-1)·m block of A, so the cost is that of a sparse factorisation, not of a
dense solve. For trees the paper's eqs. ztilde/vtilde (extended with the maneuver term)
are provided as an independent check, and for ``κ = 0`` the closed form
``ṽ = (Σ D_i⁻¹)⁻¹ Σ D_i⁻¹ (L̄ p*)_i``.

With pinned agents the left null space changes: a pinned agent is a fixed point, so the
drift is zero and ``p̃`` is the unique equilibrium with the pinned bodies where they are;
see :func:`anchored_equilibrium`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from driftswarm.theory.graph import Graph, kron_eye
from driftswarm.theory.maneuver import Maneuver, m_hat
from driftswarm.theory.sensors import block_diag
from driftswarm.theory.system import LinearSwarm

FloatArray = NDArray[np.float64]


class SteadyStateError(ArithmeticError):
    """The steady state is not defined (singular grounded system)."""


@dataclass(frozen=True)
class SteadyState:
    """Predicted steady motion.

    Attributes
    ----------
    velocity : ndarray, shape (m,)
        Common drift velocity ṽ (units / s).
    shape : ndarray, shape (n, m)
        Distorted shape p̃, centred on the origin.
    residual : float
        ``max |A p̃ - (c - 1⊗ṽ)|``: how well the consistency condition holds.
    """

    velocity: FloatArray
    shape: FloatArray
    residual: float
    left_null: FloatArray | None = None

    def asymptote_offset(self, p0: NDArray[np.float64]) -> FloatArray:
        """Common offset b of the asymptote ``p(t) → p̃ + 1 ⊗ (ṽ t + b)`` from ``p(0)``.

        ``Wᵀ p(t) = Wᵀ p(0) + Wᵀ c t`` holds exactly (continuous time and forward
        Euler alike), so ``b = (Wᵀ(1 ⊗ I))⁻¹ Wᵀ (p(0) - p̃)``.

        Parameters
        ----------
        p0 : ndarray, shape (n, m)

        Returns
        -------
        ndarray, shape (m,)
        """
        if self.left_null is None:
            raise ValueError("no left null space stored (pinned system)")
        w = self.left_null
        n, m = self.shape.shape
        ones = np.tile(np.eye(m), (n, 1))
        rhs = w.T @ (np.asarray(p0, dtype=np.float64).reshape(-1) - self.shape.reshape(-1))
        return np.asarray(np.linalg.solve(w.T @ ones, rhs), dtype=np.float64)

    def relative_positions(self, graph: Graph) -> FloatArray:
        """z̃ per edge, shape (|E|, m), as tail − head."""
        return self.shape[graph.tails] - self.shape[graph.heads]


def steady_state(system: LinearSwarm, ground: int = 0) -> SteadyState:
    """General steady state by the left-null-space formula (any connected graph).

    Parameters
    ----------
    system : LinearSwarm
        Without pinned agents (use :func:`anchored_equilibrium` for those).
    ground : int
        Agent whose coordinates are grounded in the sparse solves.

    Raises
    ------
    SteadyStateError
        If the grounded block is singular (the zero eigenvalue is not simple in each axis).
    """
    if system.pinned:
        raise ValueError("use anchored_equilibrium for a system with pinned agents")
    n, m = system.n, system.m
    a = sp.csc_matrix(system.a)
    idx = np.arange(n * m)
    pin = idx[ground * m : (ground + 1) * m]
    free = np.setdiff1d(idx, pin)
    a_ff = sp.csc_matrix(a[free][:, free])
    try:
        lu = spla.splu(a_ff, permc_spec="COLAMD")
    except RuntimeError as exc:
        raise SteadyStateError(f"grounded system is singular: {exc}") from exc
    # Left null space: Aᵀ w = 0 with w_P = e_l  =>  A_FFᵀ w_F = -(A_PF)ᵀ e_l
    a_pf = a[pin][:, free].toarray()  # (m, (n-1)m)
    w = np.zeros((n * m, m))
    w[pin, :] = np.eye(m)
    w[free, :] = lu.solve(-a_pf.T.copy(), trans="T")
    ones = np.tile(np.eye(m), (n, 1))  # 1_n ⊗ I_m
    gram = w.T @ ones
    velocity = np.asarray(np.linalg.solve(gram, w.T @ system.c), dtype=np.float64)
    rhs = system.c - ones @ velocity
    p = np.zeros(n * m)
    p[free] = lu.solve(rhs[free])
    if not np.all(np.isfinite(p)):
        raise SteadyStateError("grounded system is singular")
    residual = float(np.max(np.abs(a @ p - rhs))) if n * m else 0.0
    shape = p.reshape(n, m)
    shape = shape - shape.mean(axis=0)
    return SteadyState(velocity=velocity, shape=shape, residual=residual, left_null=w)


def anchored_equilibrium(system: LinearSwarm, anchored_positions: NDArray[np.float64],
                         velocity: NDArray[np.float64] | None = None) -> SteadyState:
    """Where the free agents settle when ``system.pinned`` agents are anchored.

    The anchored bodies (crashed, so held still, or leaders at one constant velocity v)
    move as ``p_P(t) = p_P(0) + 1 ⊗ v t``. The free agents then settle to
    ``p_F(t) = q + 1 ⊗ v t`` with

        A_FF q = c_F - A_FP p_P(0) - 1 ⊗ v,

    one sparse LU of the free block. Anchoring cures no instability: the free block's
    eigenvalues decide whether the free agents get there.

    Parameters
    ----------
    system : LinearSwarm
        With ``system.pinned`` non-empty (the anchored agents, rows zero in A).
    anchored_positions : ndarray, shape (len(pinned), m)
        Where the anchored bodies are at the segment's start.
    velocity : ndarray, shape (m,), optional
        Their common velocity v (units / s); zero when omitted.

    Returns
    -------
    SteadyState
        ``velocity = v`` and the configuration at that start, anchored bodies included
        (NOT centred: the anchors fix it).

    Raises
    ------
    SteadyStateError
        If the free block is singular (a free part of the swarm sees no anchor).
    """
    n, m = system.n, system.m
    v = np.zeros(m) if velocity is None else np.asarray(velocity, dtype=np.float64)
    pins = np.concatenate([np.arange(i * m, (i + 1) * m) for i in system.pinned])
    free = np.setdiff1d(np.arange(n * m), pins)
    a = sp.csc_matrix(system.a)
    p = np.zeros(n * m)
    p[pins] = np.asarray(anchored_positions, dtype=np.float64).reshape(-1)
    rhs = system.c[free] - a[free][:, pins] @ p[pins] - np.tile(v, len(free) // m)
    try:
        p[free] = spla.splu(sp.csc_matrix(a[free][:, free])).solve(rhs)
    except RuntimeError as exc:
        raise SteadyStateError(f"the free agents' block is singular: {exc}") from exc
    if not np.all(np.isfinite(p)):
        raise SteadyStateError("the free agents' block is singular")
    target = system.c[free] - np.tile(v, len(free) // m)
    residual = float(np.max(np.abs(a[free] @ p - target))) if len(free) else 0.0
    return SteadyState(velocity=v, shape=p.reshape(n, m), residual=residual)


def drift_velocity_closed_form(
    graph: Graph, p_star: NDArray[np.float64], sensors: NDArray[np.float64]
) -> FloatArray:
    """``ṽ = (Σ D_i⁻¹)⁻¹ Σ D_i⁻¹ (L̄ p*)_i`` (κ = 0, any connected graph).

    Parameters
    ----------
    sensors : ndarray, shape (n, m, m)
        ``D_i``.

    Returns
    -------
    ndarray, shape (m,)
    """
    p = np.asarray(p_star, dtype=np.float64)
    n, m = p.shape
    lp = (kron_eye(graph.laplacian(), m) @ p.reshape(-1)).reshape(n, m)
    dinv = np.linalg.inv(sensors)
    return np.asarray(
        np.linalg.solve(dinv.sum(axis=0), np.einsum("iab,ib->a", dinv, lp)), dtype=np.float64
    )


def steady_state_tree(
    graph: Graph,
    p_star: NDArray[np.float64],
    sensors: NDArray[np.float64],
    maneuver: Maneuver | None = None,
) -> tuple[FloatArray, FloatArray]:
    """The paper's tree formulas (eqs. ztilde and vtilde), with the maneuver term added.

    ``z̃ = (B̄ᵀ (D_x B̄ D̄_ω - κM̂_D))⁻¹ B̄ᵀ B̄ D̄_ω z*`` and
    ``1 ⊗ ṽ = -((D_x B̄ D̄_ω - κM̂_D) z̃ - B̄ D̄_ω z*)``, ``M̂_D`` with blocks ``μ_ij D_i``
    (see driftswarm.theory.system); with ``κ = 0`` these are exactly eqs. ztilde and vtilde.

    Returns
    -------
    z_tilde : ndarray, shape (|E|, m)
    v_per_agent : ndarray, shape (n, m)
        The right-hand side of eq. vtilde per agent: every row equals ṽ on a tree.

    Raises
    ------
    ValueError
        If the graph is not a tree.
    """
    if not graph.is_tree():
        raise ValueError("the tree formulas need a tree")
    p = np.asarray(p_star, dtype=np.float64)
    n, m = p.shape
    bbar = kron_eye(graph.incidence(), m)
    dw = sp.diags(np.repeat(graph.weights, m))
    dx = block_diag(sensors)
    g = dx @ bbar @ dw
    if maneuver is not None:
        man = replace(maneuver,
                      mu_tail=np.einsum("kab,kbc->kac", maneuver.mu_tail, sensors[graph.tails]),
                      mu_head=np.einsum("kab,kbc->kac", maneuver.mu_head, sensors[graph.heads]))
        g = g - maneuver.kappa * m_hat(graph, man)
    zstar = bbar.T @ p.reshape(-1)
    lhs = sp.csc_matrix(bbar.T @ g)
    z = spla.spsolve(lhs, bbar.T @ (bbar @ (dw @ zstar)))
    v = -(g @ z - bbar @ (dw @ zstar))
    return np.asarray(z, dtype=np.float64).reshape(-1, m), np.asarray(v).reshape(n, m)
