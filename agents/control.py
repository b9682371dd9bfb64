"""The agent's control law as a pure function (no bus, no I/O).

Agent i, neighbours j, with its own measurements ``ẑ_ij = D_i z_ij`` where
``z_ij = p_i - p_j`` and ``D_i = a_i R_i`` (THEORY.md)::

    u_i = - Σ_j ω_ij (ẑ_ij - z*_ij) + κ Σ_j μ_ij ẑ_ij

:class:`LocalLaw` holds exactly what agent i may know: its neighbours, its reference
offsets, weights, motion parameters and its own sensor. A different controller is any
function with the signature of :func:`displacement_consensus`.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from analysis.local import LocalLaw, local_laws

__all__ = ["ControlLaw", "LocalLaw", "displacement_consensus", "local_laws", "sense"]

FloatArray = NDArray[np.float64]


ControlLaw = Callable[[LocalLaw, NDArray[np.float64]], FloatArray]
"""``law(local, measured) -> u``: measured has shape (d, m), u shape (m,)."""


def sense(local: LocalLaw, own: NDArray[np.float64], others: NDArray[np.float64]) -> FloatArray:
    """Agent i's distorted measurements ``ẑ_ij = D_i (p_i - p_j) + b_i``.

    Parameters
    ----------
    own : ndarray, shape (m,)
        ``p_i``.
    others : ndarray, shape (d, m)
        ``p_j`` for each neighbour, in ``local.neighbours`` order.

    Returns
    -------
    ndarray, shape (d, m)
    """
    rel = np.asarray(own, dtype=np.float64)[None, :] - np.asarray(others, dtype=np.float64)
    return np.asarray(rel @ local.sensor.T + local.bias, dtype=np.float64)


def displacement_consensus(local: LocalLaw, measured: NDArray[np.float64]) -> FloatArray:
    """``u_i = -Σ ω_ij (ẑ_ij - z*_ij) + Σ κμ_ij ẑ_ij`` (units / s).

    Parameters
    ----------
    measured : ndarray, shape (d, m)
        ``ẑ_ij`` from :func:`sense`.

    Returns
    -------
    ndarray, shape (m,)
    """
    # = -Σ ω_ij ẑ_ij + Σ κμ_ij ẑ_ij + Σ ω_ij z*_ij, as one product (LocalLaw.gain)
    return np.asarray(local.gain @ np.ravel(measured) + local.offset, dtype=np.float64)
