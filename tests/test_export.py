"""Runs as data: ``driftswarm.load_run`` arrays, ``to_pandas``, ``driftswarm export``."""

from __future__ import annotations

import csv
import json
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
RID = "t-export-run"
EPOCH = 1_766_400_000.125  # the fixture's tick-0 wall clock, s since 1970 UTC


@pytest.fixture()
def run_dir(tmp_path: Path) -> Path:
    """A recorded run written with the world's own recorder: 5 states of 2 agents, agent
    1 answering every state, agent 2 from tick 2 on (older data), one fault event."""
    d = tmp_path / RID
    d.mkdir()
    shutil.copy(TWO, d / "scenario.toml")
    (d / "meta.json").write_text(json.dumps({"run_id": RID, "mode": "lockstep",
                                             "loop_started": EPOCH}))
    keys = Keys(RID)
    rec = Recorder(d / "run.mcap")
    for k in range(5):
        t = 0.01 * k
        p = np.array([[10.0 + k, 0.5 * k], [0.0, -k]])
        rec.write(keys.world_state, encode(State(RID, k, t, (1, 2), p, final=k == 4)))
        rec.write(keys.agent_cmd(1), encode(Command(RID, 1, k, t, np.array([k, 1.0]), 0.0, k)))
        if k >= 2:
            rec.write(keys.agent_cmd(2),
                      encode(Command(RID, 2, k, t, np.array([-1.0, k]), 0.25, k)))
    rec.write(keys.world_events, encode(Event(RID, "world", "fault", 0.02, "agent 2 scale x2",
                                              {"agent": 2, "kind": "scale"})))
    rec.write(keys.world_events, encode(Event(RID, "world", "joined", 0.0, "agent 1 joined")))
    rec.close({"exit_reason": "completed"})
    return d


def test_load_run_gives_arrays_on_the_states_time_base(run_dir: Path) -> None:
    run = driftswarm.load_run(run_dir)
    assert run.ids == [1, 2]
    np.testing.assert_allclose(run.times, 0.01 * np.arange(5))
    assert run.positions.shape == (5, 2, 2) and run.u.shape == (5, 2, 2)
    np.testing.assert_allclose(run.positions[3], [[13.0, 1.5], [0.0, -3.0]])
    np.testing.assert_allclose(run.u[:, 0], [[k, 1.0] for k in range(5)])
    assert np.isnan(run.u[:2, 1]).all()  # agent 2 had not answered yet
    np.testing.assert_allclose(run.u[2:, 1], [[-1.0, k] for k in range(2, 5)])
    np.testing.assert_allclose(run.ages[2:, 1], 0.25)
    assert [ev.text for ev in run.faults] == ["agent 2 scale x2"]
    assert run.meta["run_id"] == RID
    np.testing.assert_allclose(run.prediction.velocity, [10 * 0.2 / 2.2, 0.0], rtol=1e-9)


def test_to_pandas_long_format(run_dir: Path) -> None:
    states, events = driftswarm.load_run(run_dir).to_pandas()
    assert list(states.columns) == ["time", "tick", "agent", "x", "y", "ux", "uy", "age"]
    assert len(states) == 10
    row = states[(states.tick == 3) & (states.agent == 2)].iloc[0]
    assert (row.x, row.y, row.ux, row.uy, row.age) == (0.0, -3.0, -1.0, 3.0, 0.25)
    assert list(events.kind) == ["fault", "joined"] and list(events.agent) == [2, -1]


def test_export_csv_npz_parquet(run_dir: Path, tmp_path: Path) -> None:
    from driftswarm.cli.main import main

    out = tmp_path / "out"
    res = run_cli(["export", str(run_dir), "--to", "csv", "--out", str(out)], str(out), 60)
    assert res.returncode == 0, res.stderr  # the console command; the others in-process
    for fmt in ("npz", "parquet"):
        assert main(["export", str(run_dir), "--to", fmt, "--out", str(out)]) == 0
    with open(out / "states.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 10 and list(rows[0]) == ["time", "tick", "agent", "x", "y", "ux",
                                                 "uy", "age"]
    r = next(r for r in rows if r["tick"] == "1" and r["agent"] == "2")
    assert (float(r["x"]), float(r["y"]), r["ux"]) == (0.0, -1.0, "")  # NaN: no command yet
    with open(out / "events.csv") as f:
        assert [e["kind"] for e in csv.DictReader(f)] == ["fault", "joined"]
    z = np.load(out / "run.npz")
    run = driftswarm.load_run(run_dir)
    np.testing.assert_array_equal(z["positions"], run.positions)
    np.testing.assert_array_equal(z["u"], run.u)
    assert z["events_kind"].tolist() == ["fault", "joined"]
    import pyarrow.parquet as pq

    table = pq.read_table(out / "states.parquet")
    np.testing.assert_array_equal(table.column("y").to_numpy(), run.positions[:, :, 1].ravel())
    assert pq.read_table(out / "events.parquet").column("agent").to_pylist() == [2, -1]
    # each file says what it is: the scenario and the prediction it was compared with
    scenario = (run_dir / "scenario.toml").read_text()
    pred = json.loads(json.dumps(run.prediction.to_json()))
    for name in ("states.parquet", "events.parquet"):
        meta = pq.read_schema(out / name).metadata
        assert meta[b"driftswarm.scenario_toml"].decode() == scenario
        assert json.loads(meta[b"driftswarm.prediction_json"])["velocity"] == pred["velocity"]
    assert str(z["driftswarm.scenario_toml"]) == scenario
    assert json.loads(str(z["driftswarm.prediction_json"]))["shape"] == pred["shape"]
    assert (out / "scenario.toml").read_text() == scenario  # beside the CSV tables
    assert json.loads((out / "prediction.json").read_text())["edges"] == pred["edges"]


def test_export_in_pieces_writes_the_whole_table(run_dir: Path, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Written a state (2 rows) at a time, the CSV and the Parquet file hold exactly the
    rows of the whole table, in order (the Parquet file in 5 row groups)."""
    import pyarrow.parquet as pq

    from driftswarm.analysis import export

    run = driftswarm.load_run(run_dir)
    whole = run.states_table()
    monkeypatch.setattr(export, "CHUNK_ROWS", 3)
    export.export(run, "csv", tmp_path / "csv")
    export.export(run, "parquet", tmp_path / "pq")
    with open(tmp_path / "csv" / "states.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(whole["time"]) == 10
    for name, col in whole.items():
        got = np.array([float(r[name]) if r[name] else np.nan for r in rows])
        np.testing.assert_array_equal(got, col.astype(np.float64), err_msg=name)
    pf = pq.ParquetFile(tmp_path / "pq" / "states.parquet")
    assert pf.metadata.num_row_groups == 5
    table = pf.read()
    for name, col in whole.items():
        np.testing.assert_array_equal(table.column(name).to_numpy(), col, err_msg=name)


def test_export_bad_input_exits_2_with_one_line(tmp_path: Path) -> None:
    res = run_cli(["export", str(tmp_path), "--to", "csv"], "t-export-bad", 60)
    assert res.returncode == 2 and res.stderr.count("\n") == 1
    assert "not a run directory (no meta.json / run.mcap)" in res.stderr


def test_parquet_without_pyarrow_says_how_to_get_it(run_dir: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from driftswarm.analysis import export

    monkeypatch.setitem(sys.modules, "pyarrow", None)  # import pyarrow raises ImportError
    with pytest.raises(export.ExportError, match="pip install"):
        export.export(driftswarm.load_run(run_dir), "parquet", run_dir / "x")


def _read_foxglove(path: Path) -> tuple[dict[str, list[tuple[int, object]]], dict[str, str]]:
    """Every message of a Foxglove export decoded against the schema the file carries
    (protobuf through mcap-protobuf-support; JSON validated against its JSON schema), by
    topic as ``(log_time, message)``, and the ``driftswarm`` metadata record."""
    import jsonschema
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    msgs: dict[str, list[tuple[int, object]]] = {}
    decoder = DecoderFactory()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            if channel.message_encoding == "protobuf":
                assert schema.name == "foxglove.SceneUpdate"
                decode = decoder.decoder_for(channel.message_encoding, schema)
                assert decode is not None
                value: object = decode(message.data)
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                value = json.loads(message.data)
                jsonschema.validate(value, json.loads(schema.data))
            msgs.setdefault(channel.topic, []).append((message.log_time, value))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return msgs, meta["driftswarm"]


def test_export_foxglove_every_message_decodes_against_its_schema(run_dir: Path,
                                                                   tmp_path: Path) -> None:
    """``--to foxglove``: every state, on the run's own clock (epoch: tick 0's wall
    clock); labelled agents in colours of their own, the graph's edges and the predicted
    shape as lines; per-agent numeric topics held against ``load_run``; the scenario and
    the prediction in the file's metadata."""
    out = tmp_path / "fox"
    res = run_cli(["export", str(run_dir), "--to", "foxglove", "--out", str(out)], str(out), 120)
    assert res.returncode == 0, res.stderr
    run = driftswarm.load_run(run_dir)
    msgs, meta = _read_foxglove(out / "foxglove.mcap")
    stamps = [round(EPOCH * 1e9) + round(t * 1e9) for t in run.t]
    assert set(msgs) == {"/swarm", "/errors", "/events", "/agents/1", "/agents/2"}
    assert [t for t, _ in msgs["/swarm"]] == stamps == [t for t, _ in msgs["/errors"]]
    for k, (_, update) in enumerate(msgs["/swarm"]):
        ents = {e.id: e for e in update.entities}  # type: ignore[attr-defined]
        assert set(ents) == {"agents", "predicted"}  # this prediction is stable
        agents = ents["agents"]
        assert agents.timestamp.seconds * 10**9 + agents.timestamp.nanos == stamps[k]
        assert [tx.text for tx in agents.texts] == ["1", "2"]
        assert [(s.pose.position.x, s.pose.position.y) for s in agents.spheres] == [
            tuple(x) for x in run.positions[k]]
        c = [(s.color.r, s.color.g, s.color.b) for s in agents.spheres]
        assert c[0] != c[1]
        assert [(q.x, q.y) for q in agents.lines[0].points] == [
            tuple(run.positions[k, 0]), tuple(run.positions[k, 1])]  # edge 1 -> 2
        pred = run.prediction
        want = pred.shape + pred.velocity * run.t[k] + pred.asymptote_offset
        got = [(s.pose.position.x, s.pose.position.y) for s in ents["predicted"].spheres]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
        assert len(ents["predicted"].lines[0].points) == 2
    for i, aid in enumerate(run.ids):
        rows = msgs[f"/agents/{aid}"]
        assert [t for t, _ in rows] == stamps
        for k, (_, r) in enumerate(rows):
            assert isinstance(r, dict)
            assert (r["t"], r["x"], r["y"]) == (run.t[k], *run.positions[k, i])
            if np.isnan(run.ages[k, i]):
                assert r["ux"] is None and r["age"] is None  # agent 2 before it answered
            else:
                assert (r["ux"], r["uy"], r["age"]) == (*run.u[k, i], run.ages[k, i])
    assert len(msgs["/events"]) == len(run.events) >= 1
    assert meta["driftswarm.scenario_toml"] == (run_dir / "scenario.toml").read_text()
    assert json.loads(meta["driftswarm.prediction_json"])["velocity"] == \
        run.prediction.velocity.tolist()
    assert meta["driftswarm.epoch_ns"] == str(round(EPOCH * 1e9))
    # --every 3: states 0 and 3, and the last (4)
    from driftswarm.analysis.export import export

    export(run, "foxglove", out, every=3)
    msgs, _ = _read_foxglove(out / "foxglove.mcap")
    assert [t for t, _ in msgs["/swarm"]] == [stamps[0], stamps[3], stamps[4]]


def test_foxglove_headings_as_orientation_and_labels(tmp_path: Path) -> None:
    """A unicycle's sphere carries its heading and an arrow from its axle; an integrator's
    none; ``/agents/<id>`` of the unicycle has its ``heading``."""
    from driftswarm.analysis.export import export
    from tests.test_ros2bag import unicycle_run

    d = unicycle_run(tmp_path)
    run = driftswarm.load_run(d)
    export(run, "foxglove", tmp_path / "fox")
    msgs, _ = _read_foxglove(tmp_path / "fox" / "foxglove.mcap")
    for k, (_, update) in enumerate(msgs["/swarm"]):
        agents = next(e for e in update.entities if e.id == "agents")  # type: ignore[attr-defined]
        o0, o1 = (s.pose.orientation for s in agents.spheres)
        assert (o0.z, o0.w) in ((0.0, 1.0), (0.0, 0.0))  # identity (or unset)
        assert 2 * np.arctan2(o1.z, o1.w) == pytest.approx(run.headings[k, 1], abs=1e-12)
        assert len(agents.arrows) == 1
    assert [r["heading"] for _, r in msgs["/agents/2"]] == list(run.headings[:, 1])  # type: ignore[index]
    assert all("heading" not in r for _, r in msgs["/agents/1"])  # type: ignore[operator]


def test_foxglove_without_the_sdk_says_how_to_get_it(run_dir: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from driftswarm.analysis.export import ExportError, export

    monkeypatch.setitem(sys.modules, "foxglove", None)  # an import of it now fails
    with pytest.raises(ExportError, match="pip install foxglove-sdk"):
        export(driftswarm.load_run(run_dir), "foxglove", tmp_path / "out")
