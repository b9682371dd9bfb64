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
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class LocalLaw:
    """Agent i's local knowledge.

    Attributes
    ----------
    agent : int
        Its scenario id.
    index : int
        Its position in scenario order.
    neighbours : tuple of int
        Neighbour indices (scenario order), in edge order.
    zstar : ndarray, shape (d, m)
        ``z*_ij = p*_i - p*_j`` per neighbour.
    weights : ndarray, shape (d,)
        ``ω_ij``.
    kappa_mu : ndarray, shape (d, m, m)
        ``κ μ_ij`` (zeros without a maneuver).
    sensor : ndarray, shape (m, m)
        ``D_i = a_i R_i``.
    """

    agent: int
    index: int
    neighbours: tuple[int, ...]
    zstar: FloatArray
    weights: FloatArray
    kappa_mu: FloatArray
    sensor: FloatArray

    def with_sensor(self, sensor: NDArray[np.float64]) -> LocalLaw:
        """A copy with another sensor matrix (a sensor fault)."""
        return LocalLaw(self.agent, self.index, self.neighbours, self.zstar, self.weights,
                        self.kappa_mu, np.asarray(sensor, dtype=np.float64))


ControlLaw = Callable[[LocalLaw, NDArray[np.float64]], FloatArray]
"""``law(local, measured) -> u``: measured has shape (d, m), u shape (m,)."""


def sense(local: LocalLaw, own: NDArray[np.float64], others: NDArray[np.float64]) -> FloatArray:
    """Agent i's distorted measurements ``ẑ_ij = D_i (p_i - p_j)``.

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
    return np.asarray(rel @ local.sensor.T, dtype=np.float64)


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
    zhat = np.asarray(measured, dtype=np.float64)
    u = -(local.weights[:, None] * (zhat - local.zstar)).sum(axis=0)
    u = u + np.einsum("kab,kb->a", local.kappa_mu, zhat)
    return np.asarray(u, dtype=np.float64)


def local_laws(model: object, ids: list[int] | None = None) -> list[LocalLaw]:
    """Every agent's :class:`LocalLaw` from an ``analysis.predict.Model``.

    Parameters
    ----------
    model : analysis.predict.Model
        (typed loosely so this module needs nothing beyond numpy.)
    ids : list of int, optional
        Scenario ids in scenario order (default: the indices).
    """
    graph = model.graph  # type: ignore[attr-defined]
    p_star = model.p_star  # type: ignore[attr-defined]
    sensors = model.sensors  # type: ignore[attr-defined]
    man = model.maneuver  # type: ignore[attr-defined]
    m = p_star.shape[1]
    out = []
    for i, nbrs in enumerate(graph.neighbours()):
        js = tuple(j for j, _, _ in nbrs)
        zstar = np.array([p_star[i] - p_star[j] for j in js]).reshape(len(js), m)
        w = np.array([graph.weights[k] for _, k, _ in nbrs])
        if man is None:
            km = np.zeros((len(js), m, m))
        else:
            km = np.array([man.kappa * (man.mu_tail[k] if s > 0 else man.mu_head[k])
                           for _, k, s in nbrs])
        out.append(LocalLaw(agent=i if ids is None else ids[i], index=i, neighbours=js,
                            zstar=zstar, weights=w, kappa_mu=km, sensor=np.array(sensors[i])))
    return out
