"""A scenario as matrices: graph, reference, sensor blocks and the designed maneuver.

Importing this module loads numpy only (scipy is imported where sparse matrices are
built), so an agent process can build its local law without paying for scipy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.bodies import BodySpec
from driftswarm.schema.fields import MANEUVER
from driftswarm.schema.scenario import Scenario, ScenarioError
from driftswarm.theory.graph import Graph
from driftswarm.theory.maneuver import Maneuver, ManeuverError, design_maneuver
from driftswarm.theory.sensors import rotation_matrix, sensor_blocks

if TYPE_CHECKING:
    from driftswarm.theory.system import LinearSwarm

FloatArray = NDArray[np.float64]

DEFAULT_KAPPA: float = MANEUVER["kappa"].default
"""κ when the scenario gives none (the key's default). κ only normalises μ (see
driftswarm.theory.maneuver)."""


@dataclass(frozen=True)
class Model:
    """A scenario as matrices.

    Attributes
    ----------
    graph : Graph
    p_star : ndarray, shape (n, m)
    sensors : ndarray, shape (n, m, m)
        ``D_i = a_i R_i``.
    maneuver : Maneuver or None
    scales : ndarray, shape (n,), optional
        ``a_i``; recovered from ``sensors`` as ``|det D_i|^(1/m)`` when not given.
    rotations : ndarray, shape (n, m, m), optional
        ``R_i``; ``D_i / a_i`` when not given.
    bodies : tuple of BodySpec, optional
        Every agent's body when some body is not an integrator (None: all integrators).
    sensing : str
        The frame unicycles sense in (``world`` or ``body``).
    """

    graph: Graph
    p_star: FloatArray
    sensors: FloatArray
    maneuver: Maneuver | None
    scales: FloatArray | None = None
    rotations: FloatArray | None = None
    bodies: tuple[BodySpec, ...] | None = None
    sensing: str = "world"

    def system(self, pinned: tuple[int, ...] = ()) -> LinearSwarm:
        """The closed loop ``ṗ = -A p + c``."""
        from driftswarm.theory.system import closed_loop

        return closed_loop(self.graph, self.p_star, self.sensors, self.maneuver, pinned)

    def sensor_factors(self) -> tuple[FloatArray, FloatArray]:
        """``(a, R)``: scales, shape (n,), and rotations, shape (n, m, m), with D = a R."""
        if self.scales is not None and self.rotations is not None:
            return self.scales, self.rotations
        m = self.sensors.shape[1]
        scales = np.abs(np.linalg.det(self.sensors)) ** (1.0 / m)
        return scales, self.sensors / scales[:, None, None]


def _kappa(scen: Scenario) -> float:
    assert scen.maneuver is not None
    return scen.maneuver.kappa if scen.maneuver.kappa is not None else DEFAULT_KAPPA


def _design(scen: Scenario, graph: Graph, p_star: FloatArray) -> Maneuver | None:
    """The designed μ, or a :class:`ScenarioError` naming ``maneuver.velocity``."""
    if scen.maneuver is None:
        return None
    try:
        return design_maneuver(graph, p_star, scen.maneuver.velocity, _kappa(scen))
    except ManeuverError as exc:
        raise ScenarioError(scen.path, "maneuver.velocity", f"cannot be designed: {exc}") from exc


def _graph(scen: Scenario) -> Graph:
    return Graph.from_edges(scen.n, scen.edge_indices(), [e.weight for e in scen.edges])


def check_scenario(scen: Scenario) -> Scenario:
    """The checks of a scenario that need the mathematics; returns it unchanged.

    Raises
    ------
    ScenarioError
        ``maneuver.velocity`` when the maneuver cannot be designed for this formation
        (an agent whose reference vectors are all zero, say).
    """
    _design(scen, _graph(scen), scen.reference())
    return scen


def build_model(scen: Scenario) -> Model:
    """Build the matrices of a scenario (graph, p*, D_i = a_i R_i, designed μ).

    Raises
    ------
    ScenarioError
        As :func:`check_scenario`.
    """
    graph = _graph(scen)
    p_star = scen.reference()
    scales, rots = sensor_factors_of(scen)
    sensors = sensor_blocks(scales, rots)
    return Model(graph, p_star, sensors, _design(scen, graph, p_star), scales, rots,
                 tuple(a.body for a in scen.agents) if scen.has_bodies else None,
                 scen.sensing)


def sensor_factors_of(scen: Scenario) -> tuple[FloatArray, FloatArray]:
    """Every agent's sensor factors: scales ``a_i``, shape (n,), and rotations ``R_i``,
    shape (n, m, m)."""
    m = scen.dim
    if m == 2:
        r = np.array([float(a.rotation) for a in scen.agents])
        c, s = np.cos(r), np.sin(r)
        rots: Any = np.stack([np.stack([c, -s], axis=1), np.stack([s, c], axis=1)], axis=1)
    else:
        rots = np.array([rotation_matrix(a.rotation, m) for a in scen.agents]).reshape(-1, m, m)
    scales = np.array([a.scale for a in scen.agents], dtype=np.float64)
    return scales, np.asarray(rots, dtype=np.float64)
