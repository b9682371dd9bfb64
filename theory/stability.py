"""Stability of ``ṗ = -A p + c``: the non-zero spectrum of A and the limits it implies.

For a non-zero eigenvalue ``λ = ρ e^{iφ}`` of A:

- the formation is stable iff every ``Re λ > 0``; the slowest mode is ``min Re λ`` and
  its time constant ``1 / min Re λ`` (seconds);
- a uniform delay τ keeps it stable iff ``τ < (π/2 - |φ|)/ρ`` for all λ (delay margin);
- forward-Euler steps of length h are stable iff ``|1 - hλ| < 1``, i.e.
  ``h < 2 Re λ / |λ|²`` for all λ (largest Euler step).

For κ = 0 a certificate holds for any size: if every sensor's rotation angle
``θ_i < π/2`` then every non-zero eigenvalue of ``D_x L̄`` has
``Re λ ≥ min_i(a_i cos θ_i) λ₂(L)``, ``|arg λ| ≤ max θ_i`` and ``|λ| ≤ max a_i λ_max(L)``
(the non-zero spectrum of ``D_x L̄`` is that of ``L̄^{1/2} D_x L̄^{1/2}``, whose numerical
range lies in that cone). It gives certified lower bounds on the delay margin and on
the Euler step when the full spectrum is too large to compute.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numpy.typing import NDArray

from driftswarm.theory.graph import Graph
from driftswarm.theory.maneuver import Maneuver
from driftswarm.theory.sensors import rotation_angle
from driftswarm.theory.system import LinearSwarm, sensed_lambda_hat, sensed_laplacian

DENSE_LIMIT = 3000
"""Largest n·m for which the full spectrum is computed densely."""

ComplexArray = NDArray[np.complex128]


@dataclass(frozen=True)
class Spectrum:
    """Non-zero eigenvalues of A.

    Attributes
    ----------
    eigenvalues : ndarray of complex, shape (k,)
        Sorted by real part, ascending.
    complete : bool
        True when these are all ``n·m - m`` (or grounded-block) eigenvalues; False when
        only the extreme ones (near zero and largest magnitude) were computed.
    """

    eigenvalues: ComplexArray
    complete: bool


@dataclass(frozen=True)
class Stability:
    """Stability summary.

    Attributes
    ----------
    stable : bool or None
        None when it could not be decided (``basis`` says why): never a guess.
    basis : str
        How it was decided: ``full spectrum`` (dense, every eigenvalue), ``certificate``
        (κ = 0, no pins, every sensor misaligned by less than 90°: stable at any size),
        ``rightmost eigenvalues`` (shift-invert Arnoldi on the Cayley transform, every
        returned eigenpair's residual verified), or ``undecided: <reason>``.
    slowest_rate : float
        ``min Re λ`` over the eigenvalues computed (1/s); negative when unstable. From
        the rightmost eigenvalues of an unstable system it is an eigenvalue's real part,
        not necessarily the most negative one.
    time_constant : float
        ``1 / slowest_rate`` (s); ``inf`` when not stable.
    delay_margin : float or None
        Largest uniform delay (s) keeping stability (0 when unstable; with the
        certificate, a certified lower bound; None when only part of the spectrum is
        known and no certificate holds).
    max_euler_step : float or None
        Largest stable forward-Euler step (s), likewise.
    spectrum : Spectrum
    """

    stable: bool | None
    basis: str
    slowest_rate: float
    time_constant: float
    delay_margin: float | None
    max_euler_step: float | None
    spectrum: Spectrum


def _sort(ev: NDArray[np.complex128]) -> ComplexArray:
    ev = np.asarray(ev, dtype=np.complex128)
    return ev[np.lexsort((ev.imag, ev.real))]


def nonzero_spectrum(system: LinearSwarm, dense_limit: int = DENSE_LIMIT, k: int = 4,
                     far: bool = True) -> Spectrum:
    """The non-zero eigenvalues of A.

    Without pinned agents, A has exactly m zero eigenvalues (eigenvectors ``1_n ⊗ ê_l``)
    which are removed. With pinned agents the relevant spectrum is that of the block of
    the free agents.

    Parameters
    ----------
    system : LinearSwarm
    dense_limit : int
        Dense eigen-decomposition up to this many rows.
    k : int
        For larger systems, how many eigenvalues to take at each end (near zero by
        shift-invert, and of largest magnitude).
    far : bool
        For larger systems, whether to compute the largest-magnitude end as well.
    """
    n, m = system.n, system.m
    a = sp.csr_matrix(system.a)
    n_zero = m
    if system.pinned:
        pins = np.concatenate([np.arange(i * m, (i + 1) * m) for i in system.pinned])
        free = np.setdiff1d(np.arange(n * m), pins)
        a = sp.csr_matrix(a[free][:, free])
        n_zero = 0
    size = a.shape[0]
    if size == 0:
        return Spectrum(np.zeros(0, dtype=np.complex128), True)
    if size <= dense_limit:
        ev = np.linalg.eigvals(a.toarray())
        order = np.argsort(np.abs(ev))
        return Spectrum(_sort(ev[order[n_zero:]]), True)
    kk = min(k, size - 2)
    scale = float(abs(a).sum(axis=1).max())
    near = _near_zero_reduced(a, n, m, kk) if n_zero else None
    if near is None:
        shift = -1e-6 * scale
        near = spla.eigs(sp.csc_matrix(a), k=min(kk + n_zero, size - 2), sigma=shift,
                         which="LM", return_eigenvectors=False, tol=1e-8)
        near = near[np.argsort(np.abs(near))][n_zero:]
    if not far:
        return Spectrum(_sort(near), False)
    big = spla.eigs(a, k=kk, which="LM", return_eigenvectors=False, tol=1e-6)
    return Spectrum(_sort(np.concatenate([near, big])), False)


def reduced_matrix(a: sp.csr_matrix, n: int, m: int) -> tuple[sp.csc_matrix, int]:
    """``Y = A_FF − (1_{n−1} ⊗ I_m) A_rF`` and the reference agent r, for an ``A`` with
    ``A (1_n ⊗ I_m) = 0``; the spectrum of A is that of Y and m zeros.

    In the coordinates ``y_i = p_i − p_r`` (i ≠ r), ``ẏ = −Y y + const``: the common
    motion, A's m zero modes, is gone, and Y (shape ((n−1)m, (n−1)m)) is invertible
    exactly when A's zero eigenvalue has multiplicity m. r is the agent with the fewest
    entries in its block row (a leaf of a tree), so subtracting its row from every
    other adds only ``(n − 1)·nnz(A_rF)`` entries.

    Parameters
    ----------
    a : sparse matrix, shape (n·m, n·m)
    n, m : int
        Agents and dimension.
    """
    a = sp.csr_matrix(a)
    r = int(np.argmin(np.diff(a.indptr)[::m]))
    free = np.setdiff1d(np.arange(n * m), np.arange(r * m, (r + 1) * m))
    a_rf = a[r * m:(r + 1) * m][:, free]
    y = a[free][:, free] - sp.kron(np.ones((n - 1, 1)), a_rf, format="csr")
    return sp.csc_matrix(y), r


def _near_zero_reduced(a: sp.csr_matrix, n: int, m: int, k: int) -> ComplexArray | None:
    """The ``k`` non-zero eigenvalues of A nearest zero, by shift-invert at 0 on the
    reduced matrix (:func:`reduced_matrix`); None where that does not apply (A's rows do
    not sum to zero blockwise, Y is singular: more than m zero eigenvalues) or ARPACK
    fails, for the caller to use a shift instead.

    On the full A a shift is needed (A is singular), and the clustered slowest modes of
    a large graph then sit far closer to each other than to the shift: on a 10⁵-agent
    tree Arnoldi needed three times the solves.
    """
    ones = sp.kron(np.ones((n, 1)), sp.identity(m), format="csr")
    scale = float(abs(a).sum(axis=1).max()) or 1.0
    if abs(a @ ones).max() > 1e-12 * scale:
        return None
    y, _ = reduced_matrix(a, n, m)
    if k >= y.shape[0] - 1:
        return None
    try:
        near = spla.eigs(y, k=k, sigma=0.0, which="LM", return_eigenvectors=False, tol=1e-8)
    except (RuntimeError, spla.ArpackNoConvergence, spla.ArpackError):
        return None  # SuperLU: "Factor is exactly singular"
    return np.asarray(near[np.argsort(np.abs(near))], dtype=np.complex128)


def limits(eigenvalues: NDArray[np.complex128]) -> tuple[float, float, float]:
    """Slowest rate, delay margin and largest Euler step implied by eigenvalues.

    Returns
    -------
    slowest_rate : float
        ``min Re λ`` (1/s), ``inf`` for an empty set.
    delay_margin : float
        ``min (π/2 - |φ|)/ρ`` (s), 0 if any ``Re λ <= 0``.
    max_euler_step : float
        ``min 2 Re λ / |λ|²`` (s), 0 if any ``Re λ <= 0``.
    """
    ev = np.asarray(eigenvalues, dtype=np.complex128)
    if ev.size == 0:
        return math.inf, math.inf, math.inf
    slowest = float(ev.real.min())
    if slowest <= 0.0:
        return slowest, 0.0, 0.0
    rho = np.abs(ev)
    phi = np.abs(np.angle(ev))
    return slowest, float(np.min((np.pi / 2 - phi) / rho)), float(np.min(2 * ev.real / rho**2))


def certificate(
    graph: Graph, sensors: NDArray[np.float64]
) -> tuple[bool, float, float, float] | None:
    """The κ = 0 cone certificate (module docstring).

    Parameters
    ----------
    sensors : ndarray, shape (n, m, m)

    Returns
    -------
    (stable, rate_lower_bound, delay_margin_lower_bound, euler_step_lower_bound) or None
        ``None`` when some rotation angle is ``>= π/2`` (no conclusion).
    """
    m = sensors.shape[1]
    scales = np.abs(np.linalg.det(sensors)) ** (1.0 / m)
    rots = sensors / scales[:, None, None]
    if m == 1:
        thetas = np.zeros(len(scales))
    elif m == 2:
        thetas = np.abs(np.arctan2(rots[:, 1, 0], rots[:, 0, 0]))
    elif m == 3:
        thetas = np.arccos(np.clip((np.trace(rots, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))
    else:
        thetas = np.array([rotation_angle(r) for r in rots])
    if np.any(thetas >= np.pi / 2):
        return None
    lap = graph.laplacian()
    if graph.n <= 400:
        ev = np.linalg.eigvalsh(lap.toarray())
        lam2, lam_max = float(ev[1]), float(ev[-1])
    else:
        lam_max = float(spla.eigsh(lap, k=1, which="LA", return_eigenvectors=False)[0])
        # λ₂ via shift-invert just below 0 on the grounded-free Laplacian spectrum
        vals = spla.eigsh(sp.csc_matrix(lap), k=2, sigma=-1e-9 * lam_max, which="LM",
                          return_eigenvectors=False)
        lam2 = float(np.sort(vals)[1])
    rate = float(np.min(scales * np.cos(thetas))) * lam2
    rho_max = float(np.max(scales)) * lam_max
    th = float(np.max(thetas))
    return True, rate, (np.pi / 2 - th) / rho_max, 2 * np.cos(th) / rho_max


def analyse_stability(
    system: LinearSwarm,
    graph: Graph | None = None,
    sensors: NDArray[np.float64] | None = None,
    kappa_is_zero: bool = True,
    dense_limit: int = DENSE_LIMIT,
    left_null: NDArray[np.float64] | None = None,
) -> Stability:
    """Stability of a closed loop, decided, or ``stable = None`` with the reason.

    Up to ``dense_limit`` rows: every eigenvalue (dense). Larger: the cone certificate
    where it applies (``graph`` and ``sensors`` given, κ = 0, no pins, every angle below
    90°), else the rightmost eigenvalues (:func:`rightmost_eigenvalues`); if those cannot
    be computed and verified, the answer is None.

    Parameters
    ----------
    system : LinearSwarm
    graph, sensors : optional
        For the certificate.
    kappa_is_zero : bool
        No maneuver (the certificate needs κ = 0).
    dense_limit : int
        Largest number of rows decided densely.
    left_null : ndarray, shape (n·m, m), optional
        A basis of A's left null space, if the caller has it (a steady state's); else it
        is computed when the rightmost eigenvalues need it.
    """
    size = system.a.shape[0] - m_pinned(system)
    if size <= dense_limit:
        spec = nonzero_spectrum(system, dense_limit=dense_limit)
        slowest, delay, euler = limits(spec.eigenvalues)
        return _summary(slowest > 0.0, "full spectrum", slowest, delay, euler, spec)
    cert = None
    if graph is not None and sensors is not None and kappa_is_zero and not system.pinned:
        cert = certificate(graph, sensors)
    if cert is not None:
        # near-zero eigenvalues give the slowest mode; the certificate guarantees
        # stability and lower bounds on the delay margin and the Euler step
        spec = nonzero_spectrum(system, dense_limit=dense_limit, far=False)
        slowest, delay, euler = limits(spec.eigenvalues)
        return _summary(True, "certificate", slowest, min(delay, cert[2]) if delay > 0
                        else cert[2], min(euler, cert[3]) if euler > 0 else cert[3], spec)
    found = rightmost_eigenvalues(system, left_null=left_null)
    if isinstance(found, str):
        near = nonzero_spectrum(system, dense_limit=dense_limit, far=False)
        return _summary(None, f"undecided: {found}", limits(near.eigenvalues)[0], None, None,
                        near)
    near_ev = nonzero_spectrum(system, dense_limit=dense_limit, far=False).eigenvalues
    spec = Spectrum(_sort(np.concatenate([near_ev, found])), False)
    slowest = float(spec.eigenvalues.real.min())
    # a partial spectrum bounds the delay margin and the Euler step from above only
    return _summary(slowest > 0.0, "rightmost eigenvalues", slowest,
                    None if slowest > 0 else 0.0, None if slowest > 0 else 0.0, spec)


def m_pinned(system: LinearSwarm) -> int:
    """Rows of the pinned agents (left out of every spectrum)."""
    return len(system.pinned) * system.m


def _summary(stable: bool | None, basis: str, slowest: float, delay: float | None,
             euler: float | None, spec: Spectrum) -> Stability:
    tc = 1.0 / slowest if stable and slowest > 0 else math.inf
    return Stability(stable=None if stable is None else bool(stable), basis=basis,
                     slowest_rate=slowest, time_constant=tc,
                     delay_margin=delay if stable or delay is None else 0.0,
                     max_euler_step=euler if stable or euler is None else 0.0, spectrum=spec)


RESIDUAL_TOL = 1e-8
"""Largest relative residual ``|A v - λ v| / (|A|₁ |v|)`` accepted for a computed eigenpair."""


def rightmost_eigenvalues(system: LinearSwarm, k: int = 8,
                          left_null: NDArray[np.float64] | None = None) -> ComplexArray | str:
    """The ``k`` non-zero eigenvalues of A nearest the imaginary axis or left of it, with
    their eigenpairs verified; or a string saying why they could not be had.

    The Cayley transform ``C = (A + σI)⁻¹ (A - σI)`` (σ > 0) maps an eigenvalue λ of A to
    ``μ = (λ - σ)/(λ + σ)``, and ``|μ| > 1`` exactly when ``Re λ < 0``. So the eigenvalues of
    C of largest magnitude, which implicitly restarted Arnoldi (ARPACK) finds reliably
    with one sparse LU of ``A + σI``, are those of A nearest the imaginary axis and every
    unstable one. The m zero eigenvalues of an unpinned system (eigenvectors
    ``1_n ⊗ ê_l``) are projected out with the left null space, so they cannot hide
    others. Each returned λ is mapped back, ``λ = σ (1 + μ)/(1 - μ)``, and its eigenvector
    checked against A itself (:data:`RESIDUAL_TOL`).

    Parameters
    ----------
    system : LinearSwarm
    k : int
        How many eigenvalues to compute.
    left_null : ndarray, shape (n·m, m), optional
        A's left null space (computed by one sparse LU when not given).

    Returns
    -------
    ndarray of complex, shape (k,), or str
    """
    a, zero_proj = _deflated(system, left_null)
    size = a.shape[0]
    if size <= k + 2:
        return "system too small for Arnoldi"
    norm1 = float(abs(a).sum(axis=0).max()) or 1.0
    sigma = float(np.mean(np.abs(a.diagonal()))) or norm1
    try:
        lu = spla.splu(sp.csc_matrix(a + sigma * sp.identity(size, format="csc")))
    except RuntimeError:
        return "A + sigma I is singular (an eigenvalue at -sigma)"

    def apply(x: NDArray[np.complex128]) -> NDArray[np.complex128]:
        y = lu.solve(np.asarray(a @ x - sigma * x))
        return zero_proj(y)

    op = spla.LinearOperator((size, size), matvec=apply, dtype=np.float64)
    try:
        mu, vecs = spla.eigs(op, k=k, which="LM", tol=1e-12, ncv=min(size - 1, max(4 * k, 40)),
                             maxiter=20 * size)
    except spla.ArpackNoConvergence:
        return "the rightmost eigenvalues did not converge (ARPACK)"
    keep = np.abs(mu) > 1e-9  # the projected-out zero modes map to 0
    mu, vecs = mu[keep], vecs[:, keep]
    if not len(mu) or np.any(np.abs(1.0 - mu) < 1e-14):
        return "an eigenvalue too large to map back"
    lam = sigma * (1.0 + mu) / (1.0 - mu)
    res = np.linalg.norm(a @ vecs - vecs * lam[None, :], axis=0) / (
        norm1 * np.linalg.norm(vecs, axis=0))
    if np.any(res > RESIDUAL_TOL):
        return f"a computed eigenpair failed its residual check ({float(res.max()):.1e})"
    return _sort(lam)


def _deflated(system: LinearSwarm, w: NDArray[np.float64] | None = None
              ) -> tuple[sp.csr_matrix, Any]:
    """The matrix whose spectrum decides (the free block when agents are pinned) and the
    projector that removes A's zero modes (identity when pinned)."""
    n, m = system.n, system.m
    a = sp.csr_matrix(system.a)
    if system.pinned:
        pins = np.concatenate([np.arange(i * m, (i + 1) * m) for i in system.pinned])
        free = np.setdiff1d(np.arange(n * m), pins)
        return sp.csr_matrix(a[free][:, free]), lambda y: y
    from driftswarm.theory.steady import SteadyStateError, steady_state

    ones = np.tile(np.eye(m), (n, 1))  # right null space 1_n ⊗ I_m
    if w is None:
        try:
            w = steady_state(system).left_null
        except SteadyStateError:
            w = None
    if w is None:
        return a, lambda y: y
    g = np.linalg.inv(w.T @ ones)
    return a, lambda y: y - ones @ (g @ (w.T @ y))


def kappa_critical(
    graph: Graph,
    p_star: NDArray[np.float64],
    maneuver: Maneuver,
    sensors: NDArray[np.float64] | None = None,
) -> float | None:
    """The critical gain of the system that runs (:func:`kappa_critical_with_basis`):
    ``0.0`` if unstable already at s → 0 (sensors alone), ``inf`` if no eigenvalue ever
    reaches the imaginary axis, None if undecided."""
    return kappa_critical_with_basis(graph, p_star, maneuver, sensors)[0]


def kappa_critical_with_basis(
    graph: Graph,
    p_star: NDArray[np.float64],
    maneuver: Maneuver,
    sensors: NDArray[np.float64] | None = None,
) -> tuple[float | None, str]:
    """The smallest ``s > 0`` at which ``D_x L̄ − s·sign(κ)·Λ̂_D`` has a non-zero eigenvalue
    reaching the imaginary axis, for the designed μ held fixed (``Λ̂_D`` has the blocks
    ``μ_ij D_i`` of the agents' law), and how it was found.

    Both matrices are deflated of their m zero modes (:func:`reduced_matrix`, the same
    reference agent for both) and the crossing found without a grid
    (:func:`driftswarm.theory.crossing.first_crossing`: generalised eigenvalues of the
    reduced pencil and of its bialternate product, or a Lyapunov-certified lower bound).

    Returns
    -------
    value : float or None
        ``|κ|`` units; ``0.0``, ``inf`` or None as :func:`kappa_critical`.
    basis : str
    """
    from driftswarm.theory.crossing import CERTIFIED_LIMIT, first_crossing

    p = np.asarray(p_star, dtype=np.float64)
    n, m = p.shape
    if (n - 1) * m > CERTIFIED_LIMIT:
        return None, (f"undecided: the reduced system ((n - 1) m = {(n - 1) * m}) is too "
                      "large for the bialternate pencil and the certified scan")
    base = sp.csr_matrix(sensed_laplacian(graph, m, sensors))
    lam = sp.csr_matrix(np.sign(maneuver.kappa) * sensed_lambda_hat(graph, maneuver, sensors))
    r = int(np.argmin(np.diff(base.indptr)[::m]))
    y_b = _reduced_at(base, n, m, r)
    y_l = _reduced_at(lam, n, m, r)
    found = first_crossing(y_b, y_l)
    return found.value, found.basis


def _reduced_at(a: sp.csr_matrix, n: int, m: int, r: int) -> NDArray[np.float64]:
    """``A_FF − (1 ⊗ I_m) A_rF`` for the reference agent r, dense."""
    free = np.setdiff1d(np.arange(n * m), np.arange(r * m, (r + 1) * m))
    dense = a.toarray()
    return np.asarray(dense[np.ix_(free, free)]
                      - np.tile(dense[r * m:(r + 1) * m][:, free], (n - 1, 1)))
