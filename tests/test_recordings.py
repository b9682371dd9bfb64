"""Recordings of schema version 1 (one command per agent and message) and version 2
(one batch per hosting process and tick) read back alike, analyse alike, and a
2,000-agent report draws decimated trajectories."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from driftswarm.analysis.analyze import analyze
from driftswarm.analysis.report import MAX_POINTS, MAX_TRAJECTORIES, build_figure
from driftswarm.runtime.recorder import Recorder
from driftswarm.runtime.run_data import load_run
from driftswarm.schema.codec import encode
from driftswarm.schema.formations import write_grid_tree
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Batch, Command, State
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.model import build_model

RID = "t-rec"


def record(tmp_path: Path, name: str, n: int, ticks: int, per_process: int | None) -> Path:
    """A lockstep run of ``write_grid_tree(n)`` integrated here (forward Euler of the agents'
    own closed loop), recorded as the world records it: version-1 commands
    (``per_process`` None) or version-2 batches of ``per_process`` agents."""
    d = tmp_path / name
    d.mkdir()
    write_grid_tree(d / "scenario.toml", n, duration=ticks * 0.01)
    scen = load_scenario(d / "scenario.toml")
    meta = {"run_id": RID, "mode": "lockstep"}
    if per_process is not None:
        meta |= {"wire_version": 2, "agents_per_process": per_process}
    (d / "meta.json").write_text(json.dumps(meta))
    system = build_model(scen).system()
    keys = Keys(RID)
    ids = np.array(scen.ids)
    rec = Recorder(d / "run.mcap")
    p = scen.initial_positions()
    for k in range(ticks + 1):
        t = 0.01 * k
        rec.write(keys.world_state, encode(State(RID, k, t, tuple(scen.ids), p, k == ticks)))
        if k == ticks:
            break
        u = system.rhs(p.reshape(-1)).reshape(p.shape)
        if per_process is None:
            for i, a in enumerate(scen.ids):
                rec.write(keys.agent_cmd(a), encode(Command(RID, a, k, t, u[i], 0.0, k)))
        else:
            for h in range(0, n, per_process):
                sl = slice(h, h + per_process)
                c = len(ids[sl])
                rec.write(keys.host_cmd(h // per_process),
                          encode(Batch(RID, h // per_process, t, ids[sl], np.full(c, k),
                                       np.full(c, t), u[sl], np.zeros(c), k)))
        p = p + 0.01 * u
    rec.close({"exit_reason": "completed"})
    return d


def test_version_1_and_version_2_recordings_read_and_analyse_alike(tmp_path: Path) -> None:
    v1 = load_run(record(tmp_path, "v1", 12, 40, None))
    v2 = load_run(record(tmp_path, "v2", 12, 40, 5))
    assert v1.messages == 41 + 40 * 12 and v2.messages == 41 + 40 * 3
    np.testing.assert_array_equal(v1.positions, v2.positions)
    np.testing.assert_array_equal(v1.u, v2.u)  # every agent's commands, bit for bit
    assert not np.isnan(v2.u[:-1]).any()
    assert set(v1.commands) == set(v2.commands) == set(v1.scenario.ids)
    for a in v1.commands:
        np.testing.assert_array_equal(v1.commands[a].tick, v2.commands[a].tick)
    a1, a2 = analyze(v1).to_json(), analyze(v2).to_json()
    assert a1["velocity"] == a2["velocity"] and a1["shape_error"] == a2["shape_error"]
    assert a1["malformed"]["total"] == a2["malformed"]["total"] == 0


def test_a_2000_agent_report_draws_decimated_paths(tmp_path: Path) -> None:
    run = load_run(record(tmp_path, "big", 2_000, 12, 500))
    assert run.u.shape == (13, 2_000, 2) and not np.isnan(run.u[:-1]).any()
    fig = build_figure(run, analyze(run))
    ax = fig.axes[0]
    paths = ax.collections[0].get_segments()
    assert len(paths) == MAX_TRAJECTORIES and all(len(s) <= MAX_POINTS for s in paths)
    assert len(ax.collections[1].get_segments()) == 1_999  # the whole final graph
    assert len(ax.texts) == 0  # no 2,000 labels
