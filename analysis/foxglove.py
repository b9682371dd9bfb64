"""``driftswarm export RUN --to foxglove``: a recorded run as an MCAP that Foxglove opens.

``run.mcap`` carries the bus's own msgpack bytes, which no MCAP viewer decodes. This
writes ``foxglove.mcap`` with Foxglove's well-known schemas, through ``foxglove-sdk``:

- ``/swarm`` (``foxglove.SceneUpdate``, protobuf): per logged state two entities in frame
  ``world``: ``agents`` (a sphere per agent in its own colour (:func:`agent_rgba`), a text
  label with its id above it, an arrow along the heading of each unicycle, and the graph's
  edges as a grey line list) and ``predicted`` (the predicted distorted shape p̃ on its
  asymptote ``1 ⊗ (ṽ t + b)``: spheres and edges in orange, drawn only when the
  prediction is stable);
- ``/agents/<id>`` (JSON, with a JSON schema), one topic per agent for Plot panels: ``t``
  (simulation s), ``x``, ``y``[, ``z``] (units), ``ux``, ``uy``[, ``uz``] (the command in
  effect, null before the first: :attr:`~driftswarm.runtime.run_data.RunData.u`),
  ``age`` (simulation s, null before the first command), and ``heading`` (rad) for a
  unicycle;
- ``/errors`` (JSON, with a JSON schema): ``t``, ``shape_error`` ``‖z(t) − z̃‖`` and
  ``velocity_error`` ``‖ṗ(t) − 1 ⊗ ṽ‖`` between consecutive logged states (units,
  units/s; null at the first);
- ``/events`` (JSON, with a JSON schema): ``t``, ``source``, ``kind``, ``text``.

Every message time (and every entity's timestamp) is the run's own clock: the epoch plus
the simulation time, in ns, the epoch being the wall clock of the run's tick 0
(:func:`~driftswarm.analysis.provenance.clock_epoch`), so Foxglove shows the date the run
ran and its timeline is the simulation clock. Every state is logged unless ``every`` is
given (then every ``every``-th state, and always the last). A metadata record named
``driftswarm`` carries the scenario's TOML, the prediction's JSON it was compared with
and the epoch (:func:`~driftswarm.analysis.provenance.provenance`).
"""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from driftswarm.analysis.provenance import clock_epoch, provenance, stamp_ns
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
EDGE_RGBA = (0.6, 0.6, 0.6, 1.0)
PRED_RGBA = (240 / 255, 120 / 255, 40 / 255, 1.0)
METADATA = "driftswarm"
"""The name of the metadata record with the scenario, the prediction and the epoch."""


def agent_rgba(i: int) -> tuple[float, float, float, float]:
    """The colour of the ``i``-th agent (scenario order): hues a golden angle apart, so
    that neighbours in the order differ and no two of the first hundreds coincide."""
    r, g, b = colorsys.hsv_to_rgb((0.6 + i * 0.618033988749895) % 1.0, 0.7, 0.9)
    return r, g, b, 1.0


def agent_schema(dim: int, heading: bool) -> dict[str, Any]:
    """The JSON schema of an ``/agents/<id>`` message (module docstring)."""
    axes = "xyz"[:dim]
    num = {"type": "number"}
    opt = {"type": ["number", "null"]}
    props: dict[str, Any] = {"t": num, **{a: num for a in axes},
                             **{f"u{a}": opt for a in axes}, "age": opt}
    if heading:
        props["heading"] = num
    return {"title": "driftswarm.Agent", "type": "object", "properties": props,
            "required": list(props), "additionalProperties": False}


class FoxgloveMissing(Exception):
    """``foxglove-sdk`` is not installed; the message says how to get it."""


def write_foxglove(run: RunData, path: Path, every: int = 1) -> int:
    """Write ``path`` (module docstring), every ``every``-th state (and the last); returns
    the number of messages written.

    Raises
    ------
    FoxgloveMissing
        Without the ``foxglove-sdk`` package.
    ValueError
        ``every`` < 1.
    """
    try:
        import foxglove
        from foxglove import messages as fm
        from foxglove.channels import SceneUpdateChannel
    except ImportError as exc:
        raise FoxgloveMissing("--to foxglove needs foxglove-sdk: pip install foxglove-sdk "
                              "(or pip install 'driftswarm[foxglove]')") from exc
    if every < 1:
        raise ValueError(f"--every must be a whole number >= 1, not {every}")
    scen = run.scenario
    pred = run.prediction
    tails, heads = scen.edge_arrays()
    epoch_ns, basis = clock_epoch(run)
    uni = np.array([a.body.model == "unicycle" for a in scen.agents])
    colors = [agent_rgba(i) for i in range(scen.n)]
    axes = "xyz"[:scen.dim]
    ctx = foxglove.Context()
    count = 0
    with foxglove.open_mcap(str(path), allow_overwrite=True, context=ctx) as writer:
        writer.write_metadata(METADATA, provenance(run, epoch_ns, basis))
        swarm = SceneUpdateChannel("/swarm", context=ctx)
        errors = foxglove.Channel("/errors", schema=ERRORS_SCHEMA, message_encoding="json",
                                  context=ctx)
        events = foxglove.Channel("/events", schema=EVENTS_SCHEMA, message_encoding="json",
                                  context=ctx)
        agents = [foxglove.Channel(f"/agents/{aid}", message_encoding="json", context=ctx,
                                   schema=agent_schema(scen.dim, bool(uni[i])))
                  for i, aid in enumerate(scen.ids)]
        u, ages = run.u, run.ages
        prev = None
        axles = run.axles
        last = len(run.t) - 1
        for k, t in enumerate(run.t):
            if k % every and k != last:
                continue
            t_ns = stamp_ns(epoch_ns, float(t))
            p = run.positions[k]
            headings = None if run.headings is None else np.where(uni, run.headings[k], np.nan)
            ents = [_entity(fm, tails, heads, "agents", t_ns, p, colors, EDGE_RGBA,
                            headings, None if axles is None else axles[k], scen.ids)]
            if pred.stable:
                ents.append(_entity(fm, tails, heads, "predicted", t_ns, pred.shape
                                    + pred.velocity * t + pred.asymptote_offset,
                                    [PRED_RGBA] * scen.n, PRED_RGBA))
            swarm.log(fm.SceneUpdate(entities=ents), log_time=t_ns)
            e_shape = float(shape_error(p[None], tails, heads, pred.relative_positions)[0])
            e_vel = None
            if prev is not None:
                e_vel = float(velocity_error(np.array([run.t[prev], t]),
                                             run.positions[[prev, k]], pred.velocity)[0])
            errors.log({"t": float(t), "shape_error": e_shape, "velocity_error": e_vel},
                       log_time=t_ns)
            for i, ch in enumerate(agents):
                msg: dict[str, float | None] = {"t": float(t)}
                msg.update({a: float(p[i, j]) for j, a in enumerate(axes)})
                msg.update({f"u{a}": _num(u[k, i, j]) for j, a in enumerate(axes)})
                msg["age"] = _num(ages[k, i])
                if uni[i] and run.headings is not None:
                    msg["heading"] = float(run.headings[k, i])
                ch.log(msg, log_time=t_ns)
            prev, count = k, count + 2 + len(agents)
        for ev in run.events:
            events.log({"t": float(ev.t), "source": ev.source, "kind": ev.kind,
                        "text": ev.text}, log_time=stamp_ns(epoch_ns, max(0.0, float(ev.t))))
            count += 1
    return count


def _num(x: float) -> float | None:
    """A JSON number, or null for NaN (no value yet)."""
    return None if math.isnan(x) else float(x)


def _xyz(p: np.ndarray) -> tuple[float, float, float]:
    """A point of dimension 1, 2 or 3 in 3D (missing coordinates 0)."""
    q = np.zeros(3)
    q[: min(3, len(p))] = p[:3]
    return float(q[0]), float(q[1]), float(q[2])


def _yaw(fm: Any, theta: float) -> Any:
    """The orientation of heading ``theta`` (rad, about z) as a quaternion."""
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def _entity(fm: Any, tails: np.ndarray, heads: np.ndarray, name: str, t_ns: int,
            p: np.ndarray, colors: Sequence[tuple[float, ...]], edge_rgba: tuple[float, ...],
            headings: np.ndarray | None = None, axles: np.ndarray | None = None,
            labels: Sequence[int] | None = None) -> Any:
    """One ``SceneEntity`` at ``t_ns`` (ns since 1970): a sphere per agent at ``p`` (n, m)
    in ``colors[i]``, the edges as a line list in ``edge_rgba``; with ``labels`` a text
    label per agent above its sphere; with ``headings`` (n,; NaN for bodies without one)
    a sphere's pose carries its heading and, with ``axles`` (n, 2), an arrow from the axle
    along the heading (the unicycles' bodies)."""
    def rgba(c: tuple[float, ...]) -> Any:
        return fm.Color(r=c[0], g=c[1], b=c[2], a=c[3])

    spheres, arrows, texts = [], [], []
    for i, x in enumerate(p):
        cx, cy, cz = _xyz(x)
        color = rgba(colors[i])
        th = None if headings is None or math.isnan(headings[i]) else float(headings[i])
        pose = fm.Pose(position=fm.Vector3(x=cx, y=cy, z=cz)) if th is None else \
            fm.Pose(position=fm.Vector3(x=cx, y=cy, z=cz), orientation=_yaw(fm, th))
        spheres.append(fm.SpherePrimitive(pose=pose, size=fm.Vector3(x=0.8, y=0.8, z=0.8),
                                          color=color))
        if labels is not None:
            texts.append(fm.TextPrimitive(
                pose=fm.Pose(position=fm.Vector3(x=cx, y=cy, z=cz + 0.9)), billboard=True,
                font_size=14.0, scale_invariant=True, color=color, text=str(labels[i])))
        if th is not None and axles is not None:
            ax, ay, _ = _xyz(axles[i])
            arrows.append(fm.ArrowPrimitive(
                pose=fm.Pose(position=fm.Vector3(x=ax, y=ay, z=0.0), orientation=_yaw(fm, th)),
                shaft_length=0.6, shaft_diameter=0.12, head_length=0.3, head_diameter=0.3,
                color=color))
    edges = []
    for k in range(len(tails)):
        for x in (p[tails[k]], p[heads[k]]):
            cx, cy, cz = _xyz(x)
            edges.append(fm.Point3(x=cx, y=cy, z=cz))
    line = fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, thickness=0.15,
                            points=edges, color=rgba(edge_rgba))
    stamp = fm.Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)
    return fm.SceneEntity(timestamp=stamp, frame_id="world", id=name, spheres=spheres,
                          lines=[line], arrows=arrows, texts=texts)
