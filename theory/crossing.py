"""κ_critical without a grid: where the spectrum of ``A(s) = B − s Λ`` first reaches the
imaginary axis, for ``s > 0``.

``B = D_x L̄`` and ``Λ = sign(κ) Λ̂_D`` both annihilate the m zero modes ``1 ⊗ I_m``, so
both are deflated the same way (:func:`~driftswarm.theory.stability.reduced_matrix`, a
linear map): ``Y(s) = Y_B − s Y_Λ`` (order N = (n − 1) m) has A(s)'s non-zero spectrum.
An eigenvalue of Y(s) is on the imaginary axis exactly when

- ``λ = 0``: ``det(Y_B − s Y_Λ) = 0``, i.e. s is a generalised eigenvalue of the pencil
  ``(Y_B, Y_Λ)``;
- ``λ = ±iω``, ω ≠ 0: the pair sums to zero, so ``2Y(s) ⊙ I`` (the bialternate product,
  order N(N − 1)/2, eigenvalues ``λ_i + λ_j``, i < j) is singular; it is linear in Y, so
  s is a generalised eigenvalue of ``(2Y_B ⊙ I, 2Y_Λ ⊙ I)``.

Every s at which an eigenvalue reaches the axis is among these finitely many real
candidates, so none is stepped over however narrow a window of instability is. A
candidate from ``λ_i + λ_j = 0`` with real ``λ_i = −λ_j ≠ 0`` needs an eigenvalue left of
the axis, so it cannot come before the first true crossing when Y(0⁺) is stable: the
smallest positive candidate whose Y(s) has an eigenvalue on the axis (checked) is
κ_critical. This is exact (to the pencils' rounding) while N(N − 1)/2 is at most
:data:`BIALTERNATE_LIMIT`.

Above that, a certified scan: at a point s₀ where Y(s₀) is stable, the Lyapunov matrix
``P ≻ 0`` with ``Y(s₀)ᵀ P + P Y(s₀) = 2I`` (its residual r and its positive definiteness
checked) proves every ``Y(s)`` with ``0 ≤ (s − s₀) λ_max(Y_Λᵀ P + P Y_Λ) < 2 − r``
stable (``Y(s)ᵀP + PY(s) ⪰ (2 − r)I − (s − s₀)(Y_Λᵀ P + P Y_Λ) ≻ 0``); steps of that
length cover ``(0, s]`` without a gap, and the scan stops, reporting the stable end it proved (a
certified lower bound), where the steps shrink below a relative :data:`CERTIFIED_TOL`.
Pure numpy/scipy: no I/O.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg as sla
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

BIALTERNATE_LIMIT = 2000
"""Largest order N(N − 1)/2 of the bialternate pencil solved densely (N ≤ 63)."""

CERTIFIED_LIMIT = 600
"""Largest N for the Lyapunov-certified scan."""

CERTIFIED_TOL = 1e-3
"""The certified scan stops where a step is below this fraction of s."""

CERTIFIED_STEPS = 200
"""Most Lyapunov steps of the certified scan."""

AXIS_TOL = 1e-6
"""A candidate s is a crossing when Y(s) has an eigenvalue within ``AXIS_TOL ‖Y(s)‖_F``
of the imaginary axis (the candidates' own error is at rounding level)."""

RESOLVABLE = 1e-6
"""Candidates s are trusted up to ``RESOLVABLE ‖Y_B‖ / (u ‖Y_Λ‖)``: there the rounding of
``s Y_Λ`` is a millionth of ``‖Y_B‖`` (generalised eigenvalues beyond it are typically
the pencils' infinite ones, moved by rounding)."""

UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2.0

BASIS_EXACT = ("exact: smallest positive generalised eigenvalue of the reduced pencil "
               "(lambda = 0) or of its bialternate product (lambda = i omega) at which an "
               "eigenvalue reaches the imaginary axis")
BASIS_NONE = ("exact: no eigenvalue reaches the imaginary axis for kappa > 0 (neither "
              "pencil has a positive real eigenvalue that is a crossing)")
BASIS_CERTIFIED = ("certified lower bound: stable on (0, kappa_critical] by Lyapunov steps "
                   "(the system is larger than the bialternate pencil allows)")


@dataclass(frozen=True)
class Crossing:
    """Where ``Y(s) = Y_B − s Y_Λ`` first reaches the imaginary axis.

    Attributes
    ----------
    value : float or None
        ``0.0``: unstable already at s → 0⁺; ``inf``: never; None: undecided.
    basis : str
        :data:`BASIS_EXACT`, :data:`BASIS_NONE`, :data:`BASIS_CERTIFIED`, or why it is
        undecided.
    exact : bool
        The value is the first crossing (not a lower bound).
    """

    value: float | None
    basis: str
    exact: bool


def bialternate(a: FloatArray) -> FloatArray:
    """``2A ⊙ I`` of an N × N matrix: order N(N − 1)/2, indexed by pairs p > q, with
    ``[(p,q),(r,s)] = a_pr δ_qs − a_ps δ_qr + a_qs δ_pr − a_qr δ_ps`` (A ⊗ I + I ⊗ A on the
    antisymmetric tensors); its eigenvalues are ``λ_i + λ_j``, i < j."""
    a = np.asarray(a)
    pp, pq, qq, qp, eq_qs, eq_qr, eq_pr, eq_ps = _pair_index(a.shape[0])
    return np.asarray(a[pp] * eq_qs - a[pq] * eq_qr + a[qq] * eq_pr - a[qp] * eq_ps)


@functools.lru_cache(maxsize=8)
def _pair_index(n: int) -> tuple[Any, ...]:
    """The gathers (``np.ix_`` of the pairs' rows and columns) and the four Kronecker
    deltas of :func:`bialternate` for order n."""
    p, q = np.tril_indices(n, -1)
    return (np.ix_(p, p), np.ix_(p, q), np.ix_(q, q), np.ix_(q, p),
            q[:, None] == q[None, :], q[:, None] == p[None, :], p[:, None] == p[None, :],
            p[:, None] == q[None, :])


def _rate(y: FloatArray) -> float:
    return float(np.linalg.eigvals(y).real.min()) if y.size else math.inf


def _candidates(num: FloatArray, den: FloatArray) -> FloatArray:
    """Positive real generalised eigenvalues s of ``num x = s den x``."""
    with np.errstate(all="ignore"):
        ev = sla.eigvals(num, den)
    ok = np.isfinite(ev) & (ev.real > 0) & (np.abs(ev.imag) <= 1e-6 * np.abs(ev))
    return np.sort(ev[ok].real)


def first_crossing(y_b: FloatArray, y_l: FloatArray) -> Crossing:
    """The smallest ``s > 0`` at which ``Y_B − s Y_Λ`` has an eigenvalue on the imaginary
    axis (module docstring).

    Parameters
    ----------
    y_b, y_l : ndarray, shape (N, N)
        The deflated base matrix and maneuver term.
    """
    n = y_b.shape[0]
    if n == 0:
        return Crossing(math.inf, BASIS_NONE, True)
    norm_b = float(np.linalg.norm(y_b)) or 1.0
    if _rate(y_b - 1e-12 * norm_b / (float(np.linalg.norm(y_l)) or 1.0) * y_l) <= 0.0:
        return Crossing(0.0, "exact: unstable already as kappa -> 0 (the sensors alone)", True)
    if n * (n - 1) // 2 <= BIALTERNATE_LIMIT:
        norm_l = float(np.linalg.norm(y_l))
        # beyond s_max, Y(s)'s eigenvalues of size ‖Y_B‖ drown in the rounding of s Y_Λ
        s_max = RESOLVABLE * norm_b / (UNIT_ROUNDOFF * norm_l) if norm_l > 0 else math.inf
        cands = np.concatenate([_candidates(y_b, y_l),
                                _candidates(bialternate(y_b), bialternate(y_l))
                                if n > 1 else np.zeros(0)])
        for s in np.sort(cands[cands <= s_max]):
            y = y_b - s * y_l
            ev = np.linalg.eigvals(y)
            if float(np.abs(ev.real).min()) <= AXIS_TOL * (float(np.linalg.norm(y)) or 1.0):
                return Crossing(float(s), BASIS_EXACT, True)
        if math.isfinite(s_max):
            return Crossing(math.inf, f"{BASIS_NONE} up to kappa = {s_max:.3g}, beyond which "
                            "the pencils' rounding cannot resolve a crossing", True)
        return Crossing(math.inf, BASIS_NONE, True)
    if n <= CERTIFIED_LIMIT:
        return _certified(y_b, y_l)
    return Crossing(None, f"undecided: the reduced system (N = {n}) is too large for the "
                    "bialternate pencil and the certified scan", False)


def _certified(y_b: FloatArray, y_l: FloatArray) -> Crossing:
    """The Lyapunov-certified scan (module docstring)."""
    s, why = certified_reach(y_b, y_l, math.inf)
    if why == "never destabilises":
        return Crossing(math.inf, "certified for every kappa > 0: the steps reach a point "
                        "from which Y_Lambda^T P + P Y_Lambda has no positive eigenvalue, so "
                        "no larger kappa can destabilise", False)
    if why == "converged":
        return Crossing(s, BASIS_CERTIFIED, False)
    if s == 0.0:
        return Crossing(None, "undecided: no Lyapunov certificate at kappa -> 0", False)
    if why == "steps":
        return Crossing(s, BASIS_CERTIFIED + f"; stopped after {CERTIFIED_STEPS} steps", False)
    return Crossing(s, BASIS_CERTIFIED, False)


def lyapunov_radius(y: FloatArray, y_l: FloatArray) -> float | None:
    """A length r such that ``Y − t Y_Λ`` is stable for every ``0 ≤ t ≤ r``, proved by the
    Lyapunov matrix of Y (module docstring); None where Y gives no certificate (the
    solve fails, its residual is not below 1, or P is not positive definite); ``inf``
    where ``Y_Λᵀ P + P Y_Λ`` has no positive eigenvalue (no t > 0 can destabilise).

    Parameters
    ----------
    y, y_l : ndarray, shape (N, N)
        The deflated matrix at the point and the maneuver term.
    """
    eye = np.eye(y.shape[0])
    try:
        p = sla.solve_continuous_lyapunov(y.T, 2.0 * eye)  # Yᵀ P + P Y = 2I
    except (np.linalg.LinAlgError, ValueError):
        return None
    p = 0.5 * (p + p.T)
    res = float(np.linalg.norm(y.T @ p + p @ y - 2.0 * eye, 2))
    try:
        np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        return None
    lam_min = float(np.linalg.eigvalsh(p)[0])
    if not (res < 1.0 and lam_min > 0.0):
        return None
    # Yᵀ P + P Y ⪰ (2 − res) I, so (Y − t Y_Λ)ᵀ P + P (Y − t Y_Λ) ⪰ (2 − res) I − t S with
    # S = Y_Λᵀ P + P Y_Λ stays positive definite while t λ_max(S) < 2 − res
    # (λ_max computed in floating point: raised by a bound on its rounding, so that a
    # value within rounding of 0 never gives an unbounded step)
    sym = y_l.T @ p + p @ y_l
    top = float(np.linalg.eigvalsh(sym)[-1]) \
        + 8.0 * float(np.finfo(np.float64).eps) * float(np.linalg.norm(sym)) * sym.shape[0]
    return 0.999 * (2.0 - res) / top if top > 0.0 else math.inf


def certified_reach(y_b: FloatArray, y_l: FloatArray, target: float,
                    steps: int = CERTIFIED_STEPS) -> tuple[float, str]:
    """How far Lyapunov steps from s = 0 prove ``Y_B − s Y_Λ`` stable: every s in
    ``(0, reach]`` is (module docstring).

    The steps go on until reach ≥ ``target``, a step is below :data:`CERTIFIED_TOL` of
    reach, no certificate is found, or after ``steps`` steps.

    Returns
    -------
    reach : float
        0.0 if Y_B itself gives no certificate; ``inf`` if a step's ``Y_Λᵀ P + P Y_Λ``
        has no positive eigenvalue (every larger s is then stable too).
    why : str
        ``"target"``, ``"converged"`` (steps below the tolerance), ``"no certificate"``,
        ``"steps"`` or ``"never destabilises"``.
    """
    s = 0.0
    for _ in range(steps):
        step = lyapunov_radius(y_b - s * y_l, y_l)
        if step is None:
            return s, "no certificate"
        if not math.isfinite(step):
            return math.inf, "never destabilises"
        s_next = s + step
        if step < CERTIFIED_TOL * s_next:
            return s_next, "converged"
        s = s_next
        if s >= target:
            return s, "target"
    return s, "steps"
