"""``driftswarm export RUN --to ros2bag``: a recorded run as a ROS 2 bag, written with
``rosbags`` (no ROS installation needed).

The bag is a folder ``ros2bag/`` with ``metadata.yaml`` (rosbag2 version 8) and one
``ros2bag.mcap`` (MCAP storage, CDR serialization, the message definitions of ROS 2
Humble from ``rosbags``' type store). Frame ``world``; coordinates of 1-D and 2-D
scenarios are padded with zeros to 3-D. Topics:

- ``/swarm/poses`` (``geometry_msgs/msg/PoseArray``): one per recorded state, the agents in
  scenario order; each orientation the body's heading θ about z where the body has one
  (a unicycle: the position is then its offset point), identity otherwise;
- ``/swarm/agent_<id>/pose`` (``geometry_msgs/msg/PoseStamped``): the same pose, one topic
  per agent;
- ``/swarm/markers`` (``visualization_msgs/msg/MarkerArray``): per state, namespace
  ``agents`` (a SPHERE_LIST, id 0, a colour per agent as in the Foxglove export:
  :func:`~driftswarm.analysis.foxglove.agent_rgba`), namespace ``labels`` (each agent's
  id as a TEXT_VIEW_FACING above it, marker id = agent id), namespace
  ``graph`` (the graph's edges as a LINE_LIST, tail then head per edge, at the agents'
  positions) and, when the prediction is stable, namespace ``predicted`` (the predicted
  shape on its asymptote ``p̃ + 1 ⊗ (ṽ t + b)``: its edges as a LINE_LIST, id 0, and its
  points as a SPHERE_LIST, id 1);
- ``/swarm/events`` (``std_msgs/msg/String``): one per event, its JSON ``{"t", "source",
  "kind", "text", "data"}``;
- ``/clock`` (``rosgraph_msgs/msg/Clock``): one per recorded state;
- ``/swarm/scenario`` and ``/swarm/prediction`` (``std_msgs/msg/String``, once, at the
  first state): the scenario's TOML and the prediction's JSON (``driftswarm predict
  --json``) the run was compared with. ``metadata.yaml``'s ``custom_data`` carries the
  same text, and the clock's epoch (:func:`driftswarm.analysis.provenance.clock_epoch`).

Every time (message time, header stamps, ``/clock``) is the run's own clock: the epoch
plus the simulation time, in ns.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from driftswarm.analysis.foxglove import agent_rgba
from driftswarm.analysis.provenance import clock_epoch, provenance, stamp_ns
from driftswarm.runtime.run_data import RunData

FRAME = "world"
POSES = "/swarm/poses"
MARKERS = "/swarm/markers"
EVENTS = "/swarm/events"
SCENARIO = "/swarm/scenario"
PREDICTION = "/swarm/prediction"
CLOCK = "/clock"
GRAPH_RGBA = (66 / 255, 135 / 255, 245 / 255, 1.0)
PRED_RGBA = (240 / 255, 120 / 255, 40 / 255, 1.0)


class RosbagsMissing(Exception):
    """``rosbags`` is not installed; the message says how to get it."""


def agent_topic(agent: int) -> str:
    """The ``PoseStamped`` topic of agent ``agent`` (its id)."""
    return f"/swarm/agent_{agent}/pose"


def _yaw_xyzw(theta: float) -> tuple[float, float, float, float]:
    return 0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2)


def write_ros2bag(run: RunData, path: Path) -> int:
    """Write the bag folder ``path`` (module docstring; it must not exist yet); returns
    the number of messages written.

    Raises
    ------
    RosbagsMissing
        Without the ``rosbags`` package.
    FileExistsError
        ``path`` exists.
    """
    try:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise RosbagsMissing("--to ros2bag needs rosbags: pip install rosbags "
                             "(or pip install 'driftswarm[ros2]')") from exc
    if path.exists():
        raise FileExistsError(f"{path}: exists already (a bag is written to a new folder)")
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    Point, Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    Pose = T["geometry_msgs/msg/Pose"]
    Vec3, Color = T["geometry_msgs/msg/Vector3"], T["std_msgs/msg/ColorRGBA"]
    Marker: Any = T["visualization_msgs/msg/Marker"]
    Duration = T["builtin_interfaces/msg/Duration"]
    String = T["std_msgs/msg/String"]
    empty_image = T["sensor_msgs/msg/CompressedImage"](
        header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""), format="",
        data=np.zeros(0, dtype=np.uint8))
    empty_mesh = T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8))

    epoch_ns, basis = clock_epoch(run)
    scen, pred = run.scenario, run.prediction
    tails, heads = scen.edge_arrays()
    has_heading = np.array([a.body.model == "unicycle" for a in scen.agents])
    n, m = scen.n, scen.dim

    def stamp(t_ns: int) -> Any:
        return Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000)

    def pad(p: np.ndarray) -> np.ndarray:
        q = np.zeros((len(p), 3))
        q[:, :m] = p[:, :3]
        return q

    def marker(header: Any, ns: str, mid: int, kind: int, pts: np.ndarray,
               rgba: tuple[float, ...], size: float) -> Any:
        return Marker(
            header=header, ns=ns, id=mid, type=kind, action=Marker.ADD,
            pose=Pose(position=Point(x=0.0, y=0.0, z=0.0),
                      orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)),
            scale=Vec3(x=size, y=size, z=size), color=Color(r=rgba[0], g=rgba[1],
                                                           b=rgba[2], a=rgba[3]),
            lifetime=Duration(sec=0, nanosec=0), frame_locked=False,
            points=[Point(x=float(a), y=float(b), z=float(c)) for a, b, c in pts],
            colors=[], texture_resource="", texture=empty_image, uv_coordinates=[],
            text="", mesh_resource="", mesh_file=empty_mesh,
            mesh_use_embedded_materials=False)

    def edges_of(q: np.ndarray) -> np.ndarray:
        return np.stack([q[tails], q[heads]], axis=1).reshape(-1, 3)

    colors_rgba = [agent_rgba(i) for i in range(n)]
    colors = [Color(r=c[0], g=c[1], b=c[2], a=c[3]) for c in colors_rgba]
    count = 0
    with Writer(path, version=8, storage_plugin=StoragePlugin.MCAP) as bag:
        info = provenance(run, epoch_ns, basis)
        for key, text in info.items():
            bag.set_custom_data(key, text)
        poses_c = bag.add_connection(POSES, "geometry_msgs/msg/PoseArray", typestore=ts)
        agent_c = [bag.add_connection(agent_topic(a), "geometry_msgs/msg/PoseStamped",
                                      typestore=ts) for a in scen.ids]
        markers_c = bag.add_connection(MARKERS, "visualization_msgs/msg/MarkerArray",
                                       typestore=ts)
        clock_c = bag.add_connection(CLOCK, "rosgraph_msgs/msg/Clock", typestore=ts)
        events_c = bag.add_connection(EVENTS, "std_msgs/msg/String", typestore=ts)
        scen_c = bag.add_connection(SCENARIO, "std_msgs/msg/String", typestore=ts)
        pred_c = bag.add_connection(PREDICTION, "std_msgs/msg/String", typestore=ts)

        def put(conn: Any, t_ns: int, msg: Any) -> None:
            nonlocal count
            bag.write(conn, t_ns, ts.serialize_cdr(msg, conn.msgtype))
            count += 1

        t0 = epoch_ns + (round(float(run.t[0]) * 1e9) if len(run.t) else 0)
        put(scen_c, t0, String(data=info["driftswarm.scenario_toml"]))
        put(pred_c, t0, String(data=info["driftswarm.prediction_json"]))
        ident = Quat(x=0.0, y=0.0, z=0.0, w=1.0)
        for k, t in enumerate(run.t):
            t_ns = stamp_ns(epoch_ns, t)
            header = Header(stamp=stamp(t_ns), frame_id=FRAME)
            q = pad(run.positions[k])
            poses = []
            for i in range(n):
                if run.headings is not None and has_heading[i]:
                    x, y, z, w = _yaw_xyzw(float(run.headings[k, i]))
                    ori = Quat(x=x, y=y, z=z, w=w)
                else:
                    ori = ident
                poses.append(Pose(position=Point(x=float(q[i, 0]), y=float(q[i, 1]),
                                                 z=float(q[i, 2])), orientation=ori))
            put(clock_c, t_ns, T["rosgraph_msgs/msg/Clock"](clock=stamp(t_ns)))
            put(poses_c, t_ns, T["geometry_msgs/msg/PoseArray"](header=header, poses=poses))
            for i in range(n):
                put(agent_c[i], t_ns, T["geometry_msgs/msg/PoseStamped"](header=header,
                                                                         pose=poses[i]))
            spheres = marker(header, "agents", 0, Marker.SPHERE_LIST, q, GRAPH_RGBA, 0.5)
            spheres.colors = colors
            marks = [spheres, marker(header, "graph", 0, Marker.LINE_LIST, edges_of(q),
                                     GRAPH_RGBA, 0.1)]
            for i, aid in enumerate(scen.ids):
                label = marker(header, "labels", aid, Marker.TEXT_VIEW_FACING, q[:0],
                               colors_rgba[i], 0.4)
                label.pose = Pose(position=Point(x=float(q[i, 0]), y=float(q[i, 1]),
                                                 z=float(q[i, 2]) + 0.5), orientation=ident)
                label.text = str(aid)
                marks.append(label)
            if pred.stable:
                pq = pad(pred.shape + pred.velocity * float(t) + pred.asymptote_offset)
                marks += [marker(header, "predicted", 0, Marker.LINE_LIST, edges_of(pq),
                                 PRED_RGBA, 0.1),
                          marker(header, "predicted", 1, Marker.SPHERE_LIST, pq, PRED_RGBA, 0.5)]
            put(markers_c, t_ns, T["visualization_msgs/msg/MarkerArray"](markers=marks))
        for ev in run.events:
            doc = {"t": float(ev.t), "source": ev.source, "kind": ev.kind, "text": ev.text,
                   "data": ev.data}
            put(events_c, stamp_ns(epoch_ns, max(0.0, float(ev.t))),
                String(data=json.dumps(doc, default=str)))
    return count
