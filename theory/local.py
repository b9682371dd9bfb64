"""Each agent's local view of a formation, and the closed loop assembled from them.

:class:`LocalLaw` is exactly what agent i may know: neighbours, reference offsets,
weights, motion parameters and its own sensor. The control law (``driftswarm.theory.local``)
computes::

    u_i = - Σ_j ω_ij (ẑ_ij - z*_ij) + Σ_j κμ_ij ẑ_ij,   ẑ_ij = D_i z_ij + b_i

so, per agent, ``u_i = -Σ_j G_ij (p_i - p_j) + Σ_j (ω_ij z*_ij - (ω_ij I - κμ_ij) b_i)``
with ``G_ij = (ω_ij I - κμ_ij) D_i``. :func:`closed_loop_from_laws` assembles that into
``ṗ = -A p + c`` for any set of laws: faults that change a sensor, drop a link one way
(a directed graph) or pin a crashed body give their own linear system.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from driftswarm.schema.fault_kinds import FaultSpec
    from driftswarm.schema.scenario import Scenario
    from driftswarm.theory.body_law import BodyLaw
    from driftswarm.theory.model import Model
    from driftswarm.theory.system import LinearSwarm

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
    rotation : ndarray, shape (m, m)
        ``R_i``, the sensor's misalignment.
    scale : float
        ``a_i > 0``, the sensor's scale.
    bias : ndarray, shape (m,)
        Constant offset added to every measurement (a ``bias`` fault; zeros normally).
    body : BodyLaw or None
        What the agent knows of its body when it is not an integrator
        (:mod:`driftswarm.theory.body_loops`); None: ``ṗ_i = u_i``.
    """

    agent: int
    index: int
    neighbours: tuple[int, ...]
    zstar: FloatArray
    weights: FloatArray
    kappa_mu: FloatArray
    rotation: FloatArray
    scale: float = 1.0
    bias: FloatArray = field(default_factory=lambda: np.zeros(0))
    body: BodyLaw | None = None

    def __post_init__(self) -> None:
        if self.bias.size == 0:
            object.__setattr__(self, "bias", np.zeros(self.rotation.shape[0]))

    @functools.cached_property
    def sensor(self) -> FloatArray:
        """``D_i = a_i R_i``, shape (m, m)."""
        return np.asarray(self.scale * self.rotation, dtype=np.float64)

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

    def with_sensor(self, scale: float | None = None,
                    rotation: NDArray[np.float64] | None = None) -> LocalLaw:
        """A copy with another scale ``a_i`` and/or misalignment ``R_i`` (m, m): a scale
        or rotation fault; what is not given stays as it is."""
        return replace(self, scale=self.scale if scale is None else float(scale),
                       rotation=self.rotation if rotation is None
                       else np.asarray(rotation, dtype=np.float64))

    def with_bias(self, bias: NDArray[np.float64]) -> LocalLaw:
        """A copy with a measurement bias (a bias fault)."""
        return replace(self, bias=np.asarray(bias, dtype=np.float64))

    def without(self, neighbour: int) -> LocalLaw:
        """A copy that no longer sees ``neighbour`` (an index): a one-way dropout."""
        keep = [c for c, j in enumerate(self.neighbours) if j != neighbour]
        return replace(self, neighbours=tuple(self.neighbours[c] for c in keep),
                       zstar=self.zstar[keep], weights=self.weights[keep],
                       kappa_mu=self.kappa_mu[keep])


ControlLaw = Callable[[LocalLaw, NDArray[np.float64]], FloatArray]
"""``law(local, measured) -> u``: measured has shape (d, m), u shape (m,). A different
controller is any function with the signature of :func:`displacement_consensus`."""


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



def local_laws(model: Model, ids: list[int] | None = None) -> list[LocalLaw]:
    """Every agent's :class:`LocalLaw` from a model: its sensor, neighbours, reference
    offsets, weights and motion parameters, built once here.

    Parameters
    ----------
    model : Model
    ids : list of int, optional
        Scenario ids in scenario order (default: the indices).
    """
    from driftswarm.theory.body_law import body_law

    graph, p_star, man = model.graph, model.p_star, model.maneuver
    scales, rotations = model.sensor_factors()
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
                            zstar=zstar, weights=w, kappa_mu=km,
                            rotation=np.array(rotations[i]), scale=float(scales[i]),
                            body=None if model.bodies is None
                            else body_law(model.bodies[i], model.sensing)))
    return out


def laws_for(scen: Scenario, ids: Sequence[int]) -> list[LocalLaw]:
    """The :class:`LocalLaw` of the agents ``ids`` only, from the scenario: what
    :func:`local_laws` gives for them (the same numbers, bit for bit), without building the
    whole formation's matrices or designing every other agent's maneuver.

    Parameters
    ----------
    scen : Scenario
    ids : sequence of int
        Scenario ids of the agents wanted, in the order wanted.

    Raises
    ------
    ScenarioError
        ``maneuver.velocity`` when one of these agents' maneuver cannot be designed.
    """
    from driftswarm.schema.validate import ScenarioError
    from driftswarm.theory.body_law import body_law
    from driftswarm.theory.maneuver import ManeuverError, design_agent
    from driftswarm.theory.model import _kappa, sensor_factors_of

    want = [scen.index_of(a) for a in ids]
    wanted = set(want)
    p_star = scen.reference()
    tails, heads = scen.edge_arrays()
    nbrs: dict[int, list[tuple[int, int, int]]] = {i: [] for i in wanted}
    for k, (t, h) in enumerate(zip(tails.tolist(), heads.tolist(), strict=True)):
        if t in wanted:
            nbrs[t].append((h, k, +1))
        if h in wanted:
            nbrs[h].append((t, k, -1))
    scales, rotations = sensor_factors_of(scen)
    m = scen.dim
    weights = [e.weight for e in scen.edges]
    w = None if scen.maneuver is None else scen.maneuver.velocity / _kappa(scen)
    zs = p_star[tails] - p_star[heads] if w is not None else None
    out = []
    for aid, i in zip(ids, want, strict=True):
        js = tuple(j for j, _, _ in nbrs[i])
        zstar = np.array([p_star[i] - p_star[j] for j in js]).reshape(len(js), m)
        wts = np.array([weights[k] for _, k, _ in nbrs[i]], dtype=np.float64)
        if w is None:
            km = np.zeros((len(js), m, m))
        else:
            try:
                if not js:
                    raise ManeuverError(f"agent index {i} has no neighbours")
                assert zs is not None
                zi = np.stack([sign * zs[k] for _, k, sign in nbrs[i]], axis=1)
                blocks, _ = design_agent(zi, w, i)
            except ManeuverError as exc:
                raise ScenarioError(scen.path, "maneuver.velocity",
                                    f"cannot be designed: {exc}") from exc
            km = np.array([_kappa(scen) * blk for blk in blocks])
        out.append(LocalLaw(agent=aid, index=i, neighbours=js, zstar=zstar, weights=wts,
                            kappa_mu=km, rotation=np.array(rotations[i]),
                            scale=float(scales[i]),
                            body=body_law(scen.agents[i].body, scen.sensing)))
    return out


def faulted_law(base: LocalLaw, active: list[FaultSpec], index_of: dict[int, int]) -> LocalLaw:
    """The law an agent runs while ``active`` faults are on (the one place this is decided,
    used by the agent itself and by the per-segment predictions).

    Each fault acts through its kind's :class:`~driftswarm.schema.fault_kinds.LawEffect`: a new
    scale ``a_i`` or misalignment ``R_i`` (the newest of each wins; the other part of the
    sensor stays nominal), a measurement bias, a neighbour no longer seen (one-way
    dropout), or a unicycle's heading bias. Other kinds do not change the law.

    Parameters
    ----------
    base : LocalLaw
        The law without faults.
    active : list of FaultSpec
        This agent's active faults, oldest first.
    index_of : dict of int to int
        Scenario id → index (for dropout neighbours).
    """
    from driftswarm.schema.fault_kinds import LawEffect
    from driftswarm.theory.sensors import rotation_matrix

    law = base
    by_effect: dict[LawEffect, list[FaultSpec]] = {}
    for f in active:
        by_effect.setdefault(f.info.law, []).append(f)
    sc = [f for f in by_effect.get(LawEffect.SCALE, []) if f.value is not None]
    rot = [f for f in by_effect.get(LawEffect.ROTATION, []) if f.value is not None]
    if sc or rot:
        law = law.with_sensor(
            scale=float(sc[-1].value) if sc else None,  # type: ignore[arg-type]
            rotation=rotation_matrix(rot[-1].value, law.rotation.shape[0]) if rot  # type: ignore[arg-type]
            else None)
    bias = [f for f in by_effect.get(LawEffect.BIAS, []) if f.value is not None]
    if bias:
        law = law.with_bias(bias[-1].value)  # type: ignore[arg-type]
    for f in by_effect.get(LawEffect.DROP_LINK, []):
        if f.neighbour is not None:
            law = law.without(index_of[f.neighbour])
    hb = [f for f in by_effect.get(LawEffect.HEADING_BIAS, []) if f.value is not None]
    if hb and law.body is not None:
        law = replace(law, body=replace(law.body, heading_bias=float(hb[-1].value)))  # type: ignore[arg-type]
    return law


def closed_loop_from_laws(laws: list[LocalLaw], n: int, m: int,
                          pinned: tuple[int, ...] = (),
                          leaders: dict[int, NDArray[np.float64]] | None = None) -> LinearSwarm:
    """``ṗ = -A p + c`` assembled agent by agent from local laws.

    A law's body (:class:`~driftswarm.theory.body_law.BodyLaw`) enters its row: a
    unicycle sensing in its body frame reads ``R(b) ẑ`` (sensor ``R(b) D_i``, bias
    ``R(b) b_i``), and a unicycle's offset point moves as ``R(-b) u`` (the whole row,
    and a leader's command, turned by its actuation rotation); other bodies' rows are
    the integrator's (the formation points' equilibrium).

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

    from driftswarm.theory.system import LinearSwarm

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
        act = None if law.body is None else law.body.actuation_rotation
        if i in leaders:
            lead = np.asarray(leaders[i], dtype=np.float64)
            c[i * m:(i + 1) * m] = lead if act is None else act @ lead
            continue
        mrot = None if law.body is None else law.body.measurement_rotation
        sensor = law.sensor if mrot is None else mrot @ law.sensor
        bias = law.bias if mrot is None else mrot @ law.bias
        diag = np.zeros((m, m))
        ci = np.zeros(m)
        for c_, j in enumerate(law.neighbours):
            pre = law.weights[c_] * eye - law.kappa_mu[c_]
            g = pre @ sensor if act is None else act @ pre @ sensor
            diag += g
            rows.extend((i * m + a_idx).ravel())
            cols.extend((j * m + b_idx).ravel())
            vals.extend((-g).ravel())
            ci += law.weights[c_] * law.zstar[c_] - pre @ bias
        rows.extend((i * m + a_idx).ravel())
        cols.extend((i * m + b_idx).ravel())
        vals.extend(diag.ravel())
        c[i * m:(i + 1) * m] = ci if act is None else act @ ci
    a = sp.csr_matrix((vals, (rows, cols)), shape=(n * m, n * m))
    a.sum_duplicates()
    return LinearSwarm(a=a, c=c, n=n, m=m, pinned=tuple(sorted(set(pinned) | set(leaders))))
