"""``driftswarm export RUN --to ros2bag``: a ROS 2 bag read back by two independent
readers (``rosbags`` and ``mcap-ros2-support``), its values held against ``load_run``."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

import driftswarm
from driftswarm.runtime.recorder import Recorder
from driftswarm.schema.codec import encode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Command, Event, State
from tests.procs import ROOT, run_cli

TWO = ROOT / "scenarios" / "two_agent_scale.toml"
RID = "t-ros2bag-run"
EPOCH = 1_766_000_000.25  # the fixture's tick-0 wall clock, s since 1970 UTC


@pytest.fixture()
def run_dir(tmp_path: Path) -> Path:
    """:func:`unicycle_run` in ``tmp_path``."""
    return unicycle_run(tmp_path)


def unicycle_run(tmp_path: Path) -> Path:
    """A recorded run: 4 states of 2 agents, agent 2 a unicycle (headings recorded, agent
    1's row 0 as the world records a body without one), commands, two events."""
    d = tmp_path / RID
    d.mkdir()
    text = TWO.read_text().replace('sensor = { scale = 1.2 }',
                                   'sensor = { scale = 1.2 }\nbody = { model = "unicycle", '
                                   'offset = 0.5 }')
    assert "unicycle" in text
    (d / "scenario.toml").write_text(text)
    (d / "meta.json").write_text(json.dumps({"run_id": RID, "mode": "lockstep",
                                             "loop_started": EPOCH, "started": EPOCH - 3}))
    keys = Keys(RID)
    rec = Recorder(d / "run.mcap")
    for k in range(4):
        t = 0.01 * k
        p = np.array([[10.0 + k, 0.5 * k], [0.0, -k]])
        rec.write(keys.world_state, encode(State(RID, k, t, (1, 2), p, final=k == 3,
                                                 headings=np.array([0.0, 0.4 * k - 0.3]))))
        rec.write(keys.agent_cmd(1), encode(Command(RID, 1, k, t, np.array([k, 1.0]), 0.0, k)))
    rec.write(keys.world_events, encode(Event(RID, "world", "fault", 0.02, "agent 2 scale x2",
                                              {"agent": 2, "kind": "scale"})))
    rec.write(keys.world_events, encode(Event(RID, "world", "joined", 0.0, "agent 1 joined")))
    rec.close({"exit_reason": "completed"})
    from driftswarm.schema.scenario import load_scenario
    from driftswarm.theory.predict import predict

    (d / "prediction.json").write_text(json.dumps(predict(load_scenario(d / "scenario.toml"))
                                                  .to_json()))
    return d


def _yaw(q: tuple[float, float, float, float]) -> float:
    x, y, z, w = q
    assert x == 0.0 and y == 0.0
    return 2 * math.atan2(z, w)


def _check(run: driftswarm.RunData, msgs: dict[str, list[tuple[int, object]]],
           epoch_ns: int, get: object) -> None:
    """The topics' values against ``run``; ``get(msg, field)`` reads a field either
    reader's way (both give attribute access)."""
    T, n = run.positions.shape[:2]
    stamps = [epoch_ns + round(float(t) * 1e9) for t in run.t]
    assert [t for t, _ in msgs["/clock"]] == stamps
    assert [m.clock.sec * 10**9 + m.clock.nanosec for _, m in msgs["/clock"]] == stamps
    assert len(msgs["/swarm/poses"]) == T
    for k, (t_ns, pa) in enumerate(msgs["/swarm/poses"]):
        assert t_ns == stamps[k] and pa.header.frame_id == "world"
        assert pa.header.stamp.sec * 10**9 + pa.header.stamp.nanosec == stamps[k]
        assert len(pa.poses) == n
        for i, pose in enumerate(pa.poses):
            assert (pose.position.x, pose.position.y, pose.position.z) == (
                run.positions[k, i, 0], run.positions[k, i, 1], 0.0)
            o = pose.orientation
            if i == 0:  # an integrator: identity
                assert (o.x, o.y, o.z, o.w) == (0.0, 0.0, 0.0, 1.0)
            else:
                assert _yaw((o.x, o.y, o.z, o.w)) == pytest.approx(run.headings[k, i],
                                                                   abs=1e-12)
    for i, aid in enumerate(run.ids):
        per = msgs[f"/swarm/agent_{aid}/pose"]
        assert [t for t, _ in per] == stamps
        assert [(m.pose.position.x, m.pose.position.y) for _, m in per] == [
            (run.positions[k, i, 0], run.positions[k, i, 1]) for k in range(T)]
    pred = run.prediction
    assert pred.stable is True
    for k, (_, ma) in enumerate(msgs["/swarm/markers"]):
        by = {(mk.ns, mk.id): mk for mk in ma.markers}
        assert set(by) == {("agents", 0), ("labels", 1), ("labels", 2), ("graph", 0),
                           ("predicted", 0), ("predicted", 1)}
        assert [(pt.x, pt.y) for pt in by["agents", 0].points] == [
            tuple(x) for x in run.positions[k]]
        c = [(col.r, col.g, col.b) for col in by["agents", 0].colors]
        assert len(c) == 2 and c[0] != c[1]
        for i, aid in enumerate(run.ids):
            lab = by["labels", aid]
            assert lab.text == str(aid) and lab.type == 9  # TEXT_VIEW_FACING
            assert (lab.pose.position.x, lab.pose.position.y) == tuple(run.positions[k, i])
        ends = [(pt.x, pt.y) for pt in by["graph", 0].points]
        assert ends == [tuple(run.positions[k, 0]), tuple(run.positions[k, 1])]  # 1 -> 2
        want = pred.shape + pred.velocity * run.t[k] + pred.asymptote_offset
        got = np.array([(pt.x, pt.y) for pt in by["predicted", 1].points])
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    events = [json.loads(m.data) for _, m in msgs["/swarm/events"]]
    # readers give messages in time order; the events are stamped at their own times
    assert sorted((e["t"], e["kind"], e["text"]) for e in events) == sorted(
        (ev.t, ev.kind, ev.text) for ev in run.events)
    assert [e["data"] for e in events if e["kind"] == "fault"] == [{"agent": 2, "kind": "scale"}]
    (_, scen), = msgs["/swarm/scenario"]
    assert scen.data == (run.path / "scenario.toml").read_text()
    (_, pj), = msgs["/swarm/prediction"]
    assert run.prediction_source == "recorded"
    assert json.loads(pj.data) == json.loads((run.path / "prediction.json").read_text())


def test_export_ros2bag_read_back_by_rosbags_and_mcap_ros2(run_dir: Path,
                                                          tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from driftswarm.analysis.export import export

    out = tmp_path / "out"
    run = driftswarm.load_run(run_dir)
    export(run, "ros2bag", out)
    # the command line's export replaces the first bag
    res = run_cli(["export", str(run_dir), "--to", "ros2bag", "--out", str(out)], RID, 120)
    assert res.returncode == 0, res.stderr
    bag = out / "ros2bag"
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "ros2bag.mcap"]
    epoch_ns = round(EPOCH * 1e9)
    topics = {"/clock", "/swarm/poses", "/swarm/markers", "/swarm/events", "/swarm/scenario",
              "/swarm/prediction", "/swarm/agent_1/pose", "/swarm/agent_2/pose"}

    # 1. rosbags
    msgs: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        for conn, t_ns, raw in reader.messages():
            msgs.setdefault(conn.topic, []).append((t_ns, reader.deserialize(raw, conn.msgtype)))
    assert set(msgs) == topics
    assert types["/swarm/poses"] == "geometry_msgs/msg/PoseArray"
    assert types["/swarm/agent_2/pose"] == "geometry_msgs/msg/PoseStamped"
    assert types["/swarm/markers"] == "visualization_msgs/msg/MarkerArray"
    assert types["/clock"] == "rosgraph_msgs/msg/Clock"
    assert types["/swarm/events"] == "std_msgs/msg/String"
    _check(run, msgs, epoch_ns, getattr)

    # 2. mcap-ros2-support, from the .mcap alone (its own schemas, CDR)
    msgs2: dict[str, list[tuple[int, object]]] = {}
    with open(bag / "ros2bag.mcap", "rb") as f:
        reader2 = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader2.iter_decoded_messages():
            assert channel.message_encoding == "cdr" and schema is not None
            assert schema.name == types[channel.topic] and schema.encoding == "ros2msg"
            msgs2.setdefault(channel.topic, []).append((message.log_time, decoded))
    assert set(msgs2) == topics
    _check(run, msgs2, epoch_ns, getattr)

    # the bag's metadata.yaml says what it is too
    from ruamel.yaml import YAML  # rosbags' own YAML library

    info = YAML(typ="safe").load((bag / "metadata.yaml").read_text())
    custom = info["rosbag2_bagfile_information"]["custom_data"]
    assert custom["driftswarm.scenario_toml"] == (run_dir / "scenario.toml").read_text()
    assert json.loads(custom["driftswarm.prediction_json"])["velocity"] == \
        run.prediction.velocity.tolist()
    assert custom["driftswarm.epoch_ns"] == str(epoch_ns)


def test_ros2bag_refuses_to_replace_a_folder_it_did_not_write(run_dir: Path,
                                                             tmp_path: Path) -> None:
    (tmp_path / "out" / "ros2bag").mkdir(parents=True)
    (tmp_path / "out" / "ros2bag" / "notes.txt").write_text("mine")
    from driftswarm.analysis.export import ExportError, export

    with pytest.raises(ExportError, match="is not a bag this export wrote"):
        export(driftswarm.load_run(run_dir), "ros2bag", tmp_path / "out")
    assert (tmp_path / "out" / "ros2bag" / "notes.txt").read_text() == "mine"


def test_ros2bag_without_rosbags_says_how_to_get_it(run_dir: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from driftswarm.analysis.export import ExportError, export

    monkeypatch.setitem(sys.modules, "rosbags.rosbag2", None)
    with pytest.raises(ExportError, match="pip install rosbags"):
        export(driftswarm.load_run(run_dir), "ros2bag", tmp_path / "out")
    shutil.rmtree(tmp_path / "out")
