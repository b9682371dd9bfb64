"""One agent's knowledge of its body, and the offset-point linearisation (pure numpy).

The agent-side half of :mod:`driftswarm.theory.body_loops` (which derives the closed loops):
a unicycle agent turns its law's ``u`` into ``(v, ω)`` with its heading estimate
``θ̂ = θ + b`` (:func:`unicycle_inputs`), so that its offset point moves as
``q̇ = R(-b) u``; with body-frame sensing its world-frame reading is ``R(b) D_i z``
(:attr:`BodyLaw.measurement_rotation`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from driftswarm.schema.bodies import BodySpec

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class BodyLaw:
    """What agent i knows of its body (beyond an integrator).

    Attributes
    ----------
    model : str
        ``unicycle`` or ``velocity_tracking``.
    offset : float
        Unicycle: ``ℓ > 0`` (units).
    heading_bias : float
        Unicycle: ``b`` (rad); its heading estimate is ``θ + b``.
    sensing : str
        ``world`` or ``body``: the frame a unicycle's sensor works in.
    """

    model: str
    offset: float = 0.5
    heading_bias: float = 0.0
    sensing: str = "world"

    @property
    def maps_inputs(self) -> bool:
        """The agent sends body inputs ``(v, ω)``, not a velocity (a unicycle)."""
        return self.model == "unicycle"

    @property
    def measurement_rotation(self) -> FloatArray | None:
        """``R(b)`` when a unicycle senses in its body frame (None: the reading is the
        world-frame one)."""
        if self.model != "unicycle" or self.sensing != "body":
            return None
        return rot2(self.heading_bias)

    @property
    def actuation_rotation(self) -> FloatArray | None:
        """``R(-b)`` for a unicycle with a heading bias: its offset point moves as
        ``q̇ = R(-b) u`` (None: ``q̇ = u``, or no heading)."""
        if self.model != "unicycle" or self.heading_bias == 0.0:
            return None
        return rot2(-self.heading_bias)


def body_law(spec: BodySpec, sensing: str = "world") -> BodyLaw | None:
    """The agent's :class:`BodyLaw` for its body (None for an integrator)."""
    if spec.model == "integrator":
        return None
    return BodyLaw(spec.model, spec.offset, spec.heading_bias, sensing)


def rot2(angle: float) -> FloatArray:
    """``R(angle)``, shape (2, 2), counter-clockwise."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s], [s, c]])


def unicycle_inputs(u: FloatArray, heading_est: FloatArray, offset: FloatArray) -> FloatArray:
    """The offset-point linearisation: ``(v, ω)`` for velocities ``u`` of the offset points.

    Parameters
    ----------
    u : ndarray, shape (k, 2)
        Desired velocities of the offset points (units / s).
    heading_est : ndarray, shape (k,)
        Heading estimates ``θ + b`` (rad).
    offset : ndarray, shape (k,)
        ``ℓ > 0`` (units).

    Returns
    -------
    ndarray, shape (k, 2)
        ``v = (cos θ̂, sin θ̂)·u`` (units / s) and ``ω = (-sin θ̂, cos θ̂)·u / ℓ`` (rad / s).
    """
    c, s = np.cos(heading_est), np.sin(heading_est)
    out = np.empty_like(u)
    out[:, 0] = c * u[:, 0] + s * u[:, 1]
    out[:, 1] = (-s * u[:, 0] + c * u[:, 1]) / offset
    return out
