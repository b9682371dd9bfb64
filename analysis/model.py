"""A scenario as matrices: graph, reference, sensor blocks and the designed maneuver.

Importing this module loads numpy only (scipy is imported where sparse matrices are
built), so an agent process can build its local law without paying for scipy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from analysis.graph import Graph
from analysis.maneuver import Maneuver, design_maneuver
from analysis.sensors import rotation_matrix, sensor_blocks
from schema.scenario import Scenario

if TYPE_CHECKING:
    from analysis.system import LinearSwarm

FloatArray = NDArray[np.float64]

DEFAULT_KAPPA = 1.0
"""κ when the scenario gives none. κ only normalises μ (see analysis.maneuver)."""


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
    """

    graph: Graph
    p_star: FloatArray
    sensors: FloatArray
    maneuver: Maneuver | None

    def system(self, pinned: tuple[int, ...] = ()) -> LinearSwarm:
        """The closed loop ``ṗ = -A p + c``."""
        from analysis.system import closed_loop

        return closed_loop(self.graph, self.p_star, self.sensors, self.maneuver, pinned)


def build_model(scen: Scenario) -> Model:
    """Build the matrices of a scenario (graph, p*, D_i, designed μ)."""
    graph = Graph.from_edges(scen.n, scen.edge_indices(), [e.weight for e in scen.edges])
    p_star = scen.reference()
    m = scen.dim
    if m == 2:
        r = np.array([float(a.rotation) for a in scen.agents])
        c, s = np.cos(r), np.sin(r)
        rots: Any = np.stack([np.stack([c, -s], axis=1), np.stack([s, c], axis=1)], axis=1)
    else:
        rots = [rotation_matrix(a.rotation, m) for a in scen.agents]
    sensors = sensor_blocks(np.array([a.scale for a in scen.agents]), rots)
    man = None
    if scen.maneuver is not None:
        kappa = scen.maneuver.kappa if scen.maneuver.kappa is not None else DEFAULT_KAPPA
        man = design_maneuver(graph, p_star, scen.maneuver.velocity, kappa)
    return Model(graph, p_star, sensors, man)


