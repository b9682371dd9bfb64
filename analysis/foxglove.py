"""``driftswarm export RUN --to foxglove``: a recorded run as an MCAP that Foxglove opens.

``run.mcap`` carries the bus's own msgpack bytes, which no MCAP viewer decodes. This
writes ``foxglove.mcap`` with Foxglove's well-known schemas, through ``foxglove-sdk``:

- ``/swarm`` (``foxglove.SceneUpdate``, protobuf): per logged step two entities in frame
  ``world``: ``agents`` (a sphere per agent, the graph's edges as a line list) and
  ``predicted`` (the predicted distorted shape p̃ on its asymptote
  ``1 ⊗ (ṽ t + b)``, drawn only when the prediction is stable);
- ``/errors`` (JSON, with a JSON schema): ``t`` (simulation s), ``shape_error``
  ``‖z(t) − z̃‖`` and ``velocity_error`` ``‖ṗ(t) − 1 ⊗ ṽ‖`` (units, units/s);
- ``/events`` (JSON, with a JSON schema): ``t``, ``source``, ``kind``, ``text``.

Message times are simulation time (ns since 0), so Foxglove's timeline is the run's
simulation clock. Steps are logged at most every ``every`` simulation seconds.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from driftswarm.runtime.run_data import RunData
from driftswarm.theory.fit import shape_error, velocity_error

ERRORS_SCHEMA: dict[str, Any] = {
    "title": "driftswarm.ErrorNorms", "type": "object",
    "properties": {"t": {"type": "number"}, "shape_error": {"type": "number"},
                   "velocity_error": {"type": ["number", "null"]}},
    "required": ["t", "shape_error", "velocity_error"], "additionalProperties": False,
}
EVENTS_SCHEMA: dict[str, Any] = {
    "title": "driftswarm.Event", "type": "object",
    "properties": {"t": {"type": "number"}, "source": {"type": "string"},
                   "kind": {"type": "string"}, "text": {"type": "string"}},
    "required": ["t", "source", "kind", "text"], "additionalProperties": False,
}
AGENT_RGBA = (66 / 255, 135 / 255, 245 / 255, 1.0)
PRED_RGBA = (240 / 255, 120 / 255, 40 / 255, 1.0)


class FoxgloveMissing(Exception):
    """``foxglove-sdk`` is not installed; the message says how to get it."""


def _ns(t: float) -> int:
    return round(t * 1e9)


def write_foxglove(run: RunData, path: Path, every: float = 0.05) -> int:
    """Write ``path`` (module docstring); returns the number of messages written.

    Raises
    ------
    FoxgloveMissing
        Without the ``foxglove-sdk`` package.
    """
    try:
        import foxglove
        from foxglove import messages as fm
        from foxglove.channels import SceneUpdateChannel
    except ImportError as exc:
        raise FoxgloveMissing("--to foxglove needs foxglove-sdk: pip install foxglove-sdk "
                              "(or pip install 'driftswarm[foxglove]')") from exc
    scen = run.scenario
    pred = run.prediction
    tails, heads = scen.edge_arrays()
    ctx = foxglove.Context()
    count = 0
    with foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx):
        swarm = SceneUpdateChannel("/swarm", context=ctx)
        errors = foxglove.Channel("/errors", schema=ERRORS_SCHEMA, message_encoding="json",
                                  context=ctx)
        events = foxglove.Channel("/events", schema=EVENTS_SCHEMA, message_encoding="json",
                                  context=ctx)
        last, prev = -np.inf, None
        axles = run.axles
        for k, t in enumerate(run.t):
            final = k == len(run.t) - 1
            if t - last < every - 1e-12 and not final:
                continue
            p = run.positions[k]
            ents = [_entity(fm, tails, heads, "agents", float(t), p, AGENT_RGBA,
                            None if run.headings is None else run.headings[k],
                            None if axles is None else axles[k])]
            if pred.stable:
                ents.append(_entity(fm, tails, heads, "predicted", float(t), pred.shape
                                    + pred.velocity * t + pred.asymptote_offset, PRED_RGBA))
            swarm.log(fm.SceneUpdate(entities=ents), log_time=_ns(float(t)))
            e_shape = float(shape_error(p[None], tails, heads, pred.relative_positions)[0])
            e_vel = None
            if prev is not None:
                e_vel = float(velocity_error(np.array([run.t[prev], t]),
                                             run.positions[[prev, k]], pred.velocity)[0])
            errors.log({"t": float(t), "shape_error": e_shape, "velocity_error": e_vel},
                       log_time=_ns(float(t)))
            last, prev, count = float(t), k, count + 2
        for ev in run.events:
            events.log({"t": float(ev.t), "source": ev.source, "kind": ev.kind,
                        "text": ev.text}, log_time=_ns(max(0.0, float(ev.t))))
            count += 1
    return count


def _xyz(p: np.ndarray) -> tuple[float, float, float]:
    """A point of dimension 1, 2 or 3 in 3D (missing coordinates 0)."""
    q = np.zeros(3)
    q[: min(3, len(p))] = p[:3]
    return float(q[0]), float(q[1]), float(q[2])


def _yaw(fm: Any, theta: float) -> Any:
    """The orientation of heading ``theta`` (rad, about z) as a quaternion."""
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _entity(fm: Any, tails: np.ndarray, heads: np.ndarray, name: str, t: float,
            p: np.ndarray, rgba: tuple[float, ...], headings: np.ndarray | None = None,
            axles: np.ndarray | None = None) -> Any:
    """One ``SceneEntity``: a sphere per agent at ``p`` (n, m), the edges as a line list;
    with ``headings`` (n,) every sphere's pose carries its heading and, with ``axles``
    (n, 2), an arrow from each axle along its heading (the unicycles' bodies)."""
    color = fm.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
    spheres = []
    arrows = []
    for i, x in enumerate(p):
        cx, cy, cz = _xyz(x)
        pose = fm.Pose(position=fm.Vector3(x=cx, y=cy, z=cz)) if headings is None else \
            fm.Pose(position=fm.Vector3(x=cx, y=cy, z=cz),
                    orientation=_yaw(fm, float(headings[i])))
        spheres.append(fm.SpherePrimitive(pose=pose, size=fm.Vector3(x=0.8, y=0.8, z=0.8),
                                          color=color))
        if headings is not None and axles is not None:
            ax, ay, _ = _xyz(axles[i])
            arrows.append(fm.ArrowPrimitive(
                pose=fm.Pose(position=fm.Vector3(x=ax, y=ay, z=0.0),
                             orientation=_yaw(fm, float(headings[i]))),
                shaft_length=0.6, shaft_diameter=0.12, head_length=0.3, head_diameter=0.3,
                color=color))
    edges = []
    for k in range(len(tails)):
        for x in (p[tails[k]], p[heads[k]]):
            cx, cy, cz = _xyz(x)
            edges.append(fm.Point3(x=cx, y=cy, z=cz))
    line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.15,
                            points=edges, color=color)
    return fm.SceneEntity(timestamp=fm.Timestamp.from_epoch_secs(t), frame_id="world", id=name,
                          spheres=spheres, lines=[line], arrows=arrows)
