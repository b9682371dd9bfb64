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


@pytest.fixture()
def run_dir(tmp_path: Path) -> Path:
    """A recorded run written with the world's own recorder: 5 states of 2 agents, agent
    1 answering every state, agent 2 from tick 2 on (older data), one fault event."""
    d = tmp_path / RID
    d.mkdir()
    shutil.copy(TWO, d / "scenario.toml")
    (d / "meta.json").write_text(json.dumps({"run_id": RID, "mode": "lockstep"}))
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
    out = tmp_path / "out"
    for fmt in ("csv", "npz", "parquet"):
        res = run_cli(["export", str(run_dir), "--to", fmt, "--out", str(out)], RID, 60)
        assert res.returncode == 0, res.stderr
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


def test_export_foxglove_every_message_decodes_against_its_schema(run_dir: Path,
                                                                   tmp_path: Path) -> None:
    """``--to foxglove``: the swarm as foxglove.SceneUpdate (protobuf, decoded with the
    schema the file carries), the error norms and events as JSON validated against the
    JSON schemas the file carries; the agents and the predicted shape as two entities."""
    import jsonschema
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    out = tmp_path / "fox"
    assert run_cli(["export", str(run_dir), "--to", "foxglove", "--out", str(out)],
                   RID, 120).returncode == 0
    counts: dict[str, int] = {}
    decoder = DecoderFactory()
    with open(out / "foxglove.mcap", "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding == "protobuf":
                assert schema is not None and schema.name == "foxglove.SceneUpdate"
                decode = decoder.decoder_for(channel.message_encoding, schema)
                assert decode is not None
                update = decode(message.data)
                ids = [e.id for e in update.entities]
                assert ids[0] == "agents" and len(update.entities[0].spheres) == 2
                assert len(update.entities[0].lines[0].points) == 2  # one edge, two ends
                assert ids[1:] in ([], ["predicted"])
            else:
                assert channel.message_encoding == "json" and schema is not None
                assert schema.encoding == "jsonschema"
                jsonschema.validate(json.loads(message.data), json.loads(schema.data))
    # states every 0.01 s for 0.04 s, logged at most every 0.05 s: the first and the last
    events = len(driftswarm.load_run(run_dir).events)
    assert counts == {"/swarm": 2, "/errors": 2, "/events": events} and events >= 1


def test_foxglove_without_the_sdk_says_how_to_get_it(run_dir: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    from driftswarm.analysis.export import ExportError, export

    monkeypatch.setitem(sys.modules, "foxglove", None)  # an import of it now fails
    with pytest.raises(ExportError, match="pip install foxglove-sdk"):
        export(driftswarm.load_run(run_dir), "foxglove", tmp_path / "out")
