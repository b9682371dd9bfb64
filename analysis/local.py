"""Each agent's local view of a formation, and the closed loop assembled from them.

:class:`LocalLaw` is exactly what agent i may know: neighbours, reference offsets,
weights, motion parameters and its own sensor. The control law (``agents.control``)
computes::

    u_i = - Σ_j ω_ij (ẑ_ij - z*_ij) + Σ_j κμ_ij ẑ_ij,   ẑ_ij = D_i z_ij + b_i

so, per agent, ``u_i = -Σ_j G_ij (p_i - p_j) + Σ_j (ω_ij z*_ij - (ω_ij I - κμ_ij) b_i)``
with ``G_ij = (ω_ij I - κμ_ij) D_i``. :func:`closed_loop_from_laws` assembles that into
``ṗ = -A p + c`` for any set of laws: faults that change a sensor, drop a link one way
(a directed graph) or pin a crashed body give their own linear system.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from analysis.system import LinearSwarm
    from schema.scenario import FaultSpec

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
    bias : ndarray, shape (m,)
        Constant offset added to every measurement (a ``bias`` fault; zeros normally).
    """

    agent: int
    index: int
    neighbours: tuple[int, ...]
    zstar: FloatArray
    weights: FloatArray
    kappa_mu: FloatArray
    sensor: FloatArray
    bias: FloatArray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.bias.size == 0:
            object.__setattr__(self, "bias", np.zeros(self.sensor.shape[0]))

    @functools.cached_property
    def gain(self) -> FloatArray:
        """``[κμ_ij - ω_ij I]`` for each neighbour j, side by side: shape (m, d·m).

        The law is ``u_i = gain @ ẑ.ravel() + offset`` with ẑ of shape (d, m) (computed
        once per law; a faulted law is a new object with its own).
        """
        m, d = self.sensor.shape[0], len(self.neighbours)
        blocks = self.kappa_mu - self.weights[:, None, None] * np.eye(m)  # (d, m, m)
        return np.ascontiguousarray(blocks.transpose(1, 0, 2).reshape(m, d * m))

    @functools.cached_property
    def offset(self) -> FloatArray:
        """``Σ_j ω_ij z*_ij``, shape (m,)."""
        return np.asarray((self.weights[:, None] * self.zstar).sum(axis=0), dtype=np.float64)

    def with_sensor(self, sensor: NDArray[np.float64]) -> LocalLaw:
        """A copy with another sensor matrix (a scale or rotation fault)."""
        return replace(self, sensor=np.asarray(sensor, dtype=np.float64))

    def with_bias(self, bias: NDArray[np.float64]) -> LocalLaw:
        """A copy with a measurement bias (a bias fault)."""
        return replace(self, bias=np.asarray(bias, dtype=np.float64))

    def without(self, neighbour: int) -> LocalLaw:
        """A copy that no longer sees ``neighbour`` (an index): a one-way dropout."""
        keep = [c for c, j in enumerate(self.neighbours) if j != neighbour]
        return replace(self, neighbours=tuple(self.neighbours[c] for c in keep),
                       zstar=self.zstar[keep], weights=self.weights[keep],
                       kappa_mu=self.kappa_mu[keep])



def local_laws(model: object, ids: list[int] | None = None) -> list[LocalLaw]:
    """Every agent's :class:`LocalLaw` from an ``analysis.predict.Model``.

    Parameters
    ----------
    model : analysis.model.Model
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


def faulted_law(base: LocalLaw, active: list[FaultSpec], scale: float,
                rotation: NDArray[np.float64], index_of: dict[int, int]) -> LocalLaw:
    """The law an agent runs while ``active`` faults are on (the one place this is decided,
    used by the agent itself and by the per-segment predictions).

    ``scale`` / ``rotation`` replace the nominal a_i / misalignment (the newest of each kind
    wins), ``bias`` adds an offset to every measurement, ``dropout`` removes a neighbour.
    Other kinds do not change the law.

    Parameters
    ----------
    base : LocalLaw
        The law without faults.
    active : list of FaultSpec
        This agent's active faults, oldest first.
    scale, rotation
        The agent's nominal sensor (scenario form).
    index_of : dict of int to int
        Scenario id → index (for dropout neighbours).
    """
    from analysis.sensors import rotation_matrix

    law = base
    sc = [f for f in active if f.kind == "scale" and f.value is not None]
    rot = [f for f in active if f.kind == "rotation" and f.value is not None]
    if sc or rot:
        a = float(sc[-1].value) if sc else scale  # type: ignore[arg-type]
        r = rot[-1].value if rot else rotation
        law = law.with_sensor(a * rotation_matrix(r, law.sensor.shape[0]))  # type: ignore[arg-type]
    bias = [f for f in active if f.kind == "bias" and f.value is not None]
    if bias:
        law = law.with_bias(bias[-1].value)  # type: ignore[arg-type]
    for f in active:
        if f.kind == "dropout" and f.neighbour is not None:
            law = law.without(index_of[f.neighbour])
    return law


def closed_loop_from_laws(laws: list[LocalLaw], n: int, m: int,
                          pinned: tuple[int, ...] = (),
                          leaders: dict[int, NDArray[np.float64]] | None = None) -> LinearSwarm:
    """``ṗ = -A p + c`` assembled agent by agent from local laws.

    Parameters
    ----------
    laws : list of LocalLaw
        One per agent, ``laws[i].index == i``.
    n, m : int
    pinned : tuple of int
        Agents held still (zero rows).
    leaders : dict of int to ndarray (m,), optional
        Agents that move at a constant commanded velocity (zero rows in A, c_i = it).

    Returns
    -------
    LinearSwarm
    """
    import scipy.sparse as sp

    from analysis.system import LinearSwarm

    leaders = leaders or {}
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    c = np.zeros(n * m)
    eye = np.eye(m)
    a_idx, b_idx = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    for law in laws:
        i = law.index
        if i in pinned:
            continue
        if i in leaders:
            c[i * m:(i + 1) * m] = leaders[i]
            continue
        diag = np.zeros((m, m))
        ci = np.zeros(m)
        for c_, j in enumerate(law.neighbours):
            pre = law.weights[c_] * eye - law.kappa_mu[c_]
            g = pre @ law.sensor
            diag += g
            rows.extend((i * m + a_idx).ravel())
            cols.extend((j * m + b_idx).ravel())
            vals.extend((-g).ravel())
            ci += law.weights[c_] * law.zstar[c_] - pre @ law.bias
        rows.extend((i * m + a_idx).ravel())
        cols.extend((i * m + b_idx).ravel())
        vals.extend(diag.ravel())
        c[i * m:(i + 1) * m] = ci
    a = sp.csr_matrix((vals, (rows, cols)), shape=(n * m, n * m))
    a.sum_duplicates()
    return LinearSwarm(a=a, c=c, n=n, m=m, pinned=tuple(sorted(set(pinned) | set(leaders))))
