"""Many agents hosted per process, end to end over Zenoh: 2,000 agents in 8 processes
equal a centralised forward Euler of the same system, and a crash of one hosted agent
pins that agent while the others of its process go on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench.runtime import grid_tree
from driftswarm.runtime.recording import load_run
from driftswarm.theory.local import closed_loop_from_laws, local_laws
from driftswarm.theory.model import build_model
from tests.procs import run_cli
from tests.test_runtime import euler_reference

pytestmark = pytest.mark.multiprocess


def test_2000_agents_in_8_processes_equal_the_centralised_euler(
        tmp_path: Path, run_id: str) -> None:
    scen = tmp_path / "g2000.toml"
    grid_tree(scen, 2000, duration=0.2)
    res = run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                   "--agents-per-process", "250"], run_id, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    run = load_run(tmp_path / run_id)
    assert len(run.t) == 21 and run.meta["wire_version"] == 2
    assert run.meta["missing_commands"] == 0 and run.meta["malformed"]["total"] == 0
    # the recording holds one batch per hosting process per tick, each agent's rows in it
    assert set(run.commands) == set(run.scenario.ids)
    assert all(len(log.tick) == 20 for log in run.commands.values())
    assert len({p["pid"] for k, p in run.meta["processes"].items() if k != "world"}) == 8
    np.testing.assert_allclose(run.positions, euler_reference(tmp_path / run_id),
                               rtol=0, atol=1e-9)


def test_a_hosted_crash_pins_one_agent_and_its_process_goes_on(
        tmp_path: Path, run_id: str) -> None:
    scen = tmp_path / "g30.toml"
    grid_tree(scen, 30, duration=1.0)
    with scen.open("a") as f:
        f.write('\n[[faults]]\nagent = 5\nkind = "crash"\nat = 0.5\n')
    res = run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                   "--agents-per-process", "10"], run_id, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    run = load_run(tmp_path / run_id)
    t = run.t
    left = [e for e in run.events if e.kind == "left"]
    assert [e.data["agent"] for e in left] == [5]  # no other agent left
    assert run.commands[5].t.max() < 0.5
    for a in (1, 2, 3, 4, 6, 7, 8, 9, 10):  # its process's other agents answer every tick
        assert len(run.commands[a].tick) == len(t) - 1
    # the whole run against theory: forward Euler of the intact system up to the crash
    # (tick 50), then of the system with agent 5 pinned. At tick 50 agent 5 sends
    # nothing and the world waits for it until its token's DELETE arrives: from then on
    # it is dead and its body holds still.
    model = build_model(run.scenario)
    laws = local_laws(model, run.scenario.ids)
    i5 = run.scenario.index_of(5)
    full = closed_loop_from_laws(laws, run.scenario.n, run.scenario.dim)
    pinned = closed_loop_from_laws(laws, run.scenario.n, run.scenario.dim, pinned=(i5,))
    dt = run.scenario.run.dt
    p = run.scenario.initial_positions().reshape(-1)
    ref = [p]
    for k in range(len(t) - 1):
        p = p + dt * (full if k < 50 else pinned).rhs(p)
        ref.append(p)
    np.testing.assert_allclose(run.positions, np.array(ref).reshape(run.positions.shape),
                               rtol=0, atol=1e-9)
    assert np.all(run.positions[50:, i5] == run.positions[50, i5])
