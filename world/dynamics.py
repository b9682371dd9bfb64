"""Agent dynamics and integrators (pure; replaceable functions).

An :data:`Integrator` advances all bodies by one step ``dt`` (simulation seconds) given
their commands; the default is the single integrator ``ṗ_i = u_i`` stepped by forward
Euler, ``p⁺ = p + dt·u``. Forward Euler of the closed loop ``ṗ = -A p + c`` keeps ``ṽ`` and
``p̃`` exactly: with ``A(1 ⊗ ṽ) = 0`` and ``A p̃ = c - 1 ⊗ ṽ``, the drift
``p̃ + 1 ⊗ ṽ t`` solves the stepped system as it solves the continuous one. It is stable
iff ``|1 - dt·λ| < 1`` for every non-zero eigenvalue λ of A.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

Integrator = Callable[[FloatArray, FloatArray, float], FloatArray]
"""``step(p, u, dt) -> p_next``; p and u have shape (n, m)."""


def euler_single_integrator(p: FloatArray, u: FloatArray, dt: float) -> FloatArray:
    """Forward Euler of ``ṗ = u``: ``p + dt·u``.

    Parameters
    ----------
    p, u : ndarray, shape (n, m)
        Positions (units) and velocity commands (units / s).
    dt : float
        Step (s).
    """
    return np.asarray(p + dt * u, dtype=np.float64)


def saturate(u: FloatArray, max_speed: float | None) -> tuple[FloatArray, int]:
    """Clip each row of ``u`` to norm ``max_speed``.

    Returns
    -------
    u_sat : ndarray, shape (n, m)
    count : int
        How many rows were clipped.
    """
    if max_speed is None:
        return u, 0
    norms = np.linalg.norm(u, axis=1)
    over = norms > max_speed
    if not np.any(over):
        return u, 0
    out = u.copy()
    out[over] *= (max_speed / norms[over])[:, None]
    return out, int(over.sum())


INTEGRATORS: dict[str, Integrator] = {"euler": euler_single_integrator}
