"""The distributed runtime end to end: real processes over Zenoh.

Each test uses a fresh run id, a fresh port and hard timeouts, and kills what it started.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from driftswarm.analysis.analyze import analyze
from driftswarm.deploy.launch_plan import free_port
from driftswarm.runtime.run_data import load_run
from driftswarm.theory.predict import build_model
from tests.procs import (
    CLI,
    ROOT,
    ProcessGroup,
    fresh_run_id,
    pids_with,
    run_cli,
    started,
    wait_for_processes,
    wait_for_recording,
    wait_until_gone,
)

pytestmark = pytest.mark.multiprocess
PAPER = str(ROOT / "scenarios" / "paper_tree9.toml")
TWO = str(ROOT / "scenarios" / "two_agent_scale.toml")


def euler_reference(run_dir: Path) -> np.ndarray:
    """Centralised forward Euler of the same system from the same p(0)."""
    run = load_run(run_dir)
    system = build_model(run.scenario).system()
    p = run.scenario.initial_positions().reshape(-1)
    out = [p]
    for _ in range(len(run.t) - 1):
        p = p + run.scenario.run.dt * system.rhs(p)
        out.append(p)
    return np.array(out).reshape(run.positions.shape)


def test_lockstep_paper_end_to_end(paper_run: Path) -> None:
    """The session's paper run (:func:`tests.conftest.paper_run`), checked whole."""
    run_dir, run_id = paper_run, paper_run.name
    assert (run_dir.parent / "latest").resolve() == run_dir.resolve()
    stderr = (run_dir.parent.parent / "launcher.stderr").read_text()
    assert "sim" not in stderr.split("recording to")[0]  # no progress bar off a terminal
    run = load_run(run_dir)
    assert not run.truncated and len(run.t) == 10001
    # the distributed trajectory IS the centralised forward-Euler one
    np.testing.assert_allclose(run.positions, euler_reference(run_dir), rtol=0, atol=1e-9)
    out = analyze(run).to_json()
    pred = out["predicted"]
    assert out["settled"]
    assert out["velocity_error"] < 1e-4
    np.testing.assert_allclose(out["velocity"], pred["velocity"], atol=1e-4)
    np.testing.assert_allclose(out["relative_positions"], pred["relative_positions"], atol=1e-3)
    assert out["shape_error"] < 1e-3
    assert out["missing_commands"] == 0 and out["malformed"]["total"] == 0
    rate = out["convergence_rate"]
    assert rate is not None and abs(rate - pred["slowest_rate"]) < 0.1 * pred["slowest_rate"]
    meta = json.loads((run_dir / "meta.json").read_text())
    assert meta["exit_reason"] == "completed" and meta["seed"] == 0
    assert set(meta["processes"]) == {"world"} | {f"agent/{i}" for i in range(1, 10)}
    assert len({p["pid"] for p in meta["processes"].values()}) == 10
    assert (run_dir / "scenario.toml").read_text() == Path(PAPER).read_text()
    # analyze CLI: JSON with the documented keys, exit 0, and --tolerance
    res = run_cli(["analyze", str(run_dir), "--json"], run_id, timeout=120)
    assert res.returncode == 0
    js = json.loads(res.stdout)
    for key in ("velocity", "relative_positions", "predicted", "velocity_error", "shape_error"):
        assert key in js
    from driftswarm.cli.main import main  # the exit codes in-process (one console run above)

    assert main(["analyze", str(run_dir), "--tolerance", "1e-3"]) == 0
    assert main(["analyze", str(run_dir), "--tolerance", "1e-12"]) == 1


def test_two_runs_at_once_are_bit_identical_and_do_not_interfere(
        tmp_path: Path, procs: ProcessGroup) -> None:
    rids = [fresh_run_id("twin"), fresh_run_id("twin")]
    handles = [procs([*CLI, "run", PAPER, "--run-id", rid, "--out", str(tmp_path),
                      "--duration", "8", "--agents-per-process", "9"], rid) for rid in rids]
    for h in handles:
        _, err = h.communicate(timeout=180)
        assert h.returncode == 0, err[-3000:]
    procs.stop()  # both runs killed and reaped before their recordings are read
    a, b = (load_run(tmp_path / rid) for rid in rids)
    assert len(a.t) == len(b.t) == 801
    assert np.array_equal(a.positions, b.positions)  # bit-identical
    for rid, run in zip(rids, (a, b), strict=True):
        assert run.meta["run_id"] == rid
        assert run.meta["malformed"]["total"] == 0


def test_realtime_drift_matches_prediction(tmp_path: Path, run_id: str) -> None:
    """Realtime at --speed 5, shortened to 60 s of simulated time, with dt = 0.04 s (a tenth
    of the loop's forward-Euler bound, 0.44 s; 1,500 ticks instead of 6,000: the paper's
    own dt is the lockstep paper run's) and the agents at 25 Hz, one command per world
    tick. (At the default 50 Hz the nine agents send 2,250 commands per wall second; with
    the suite's other worker busy, one CI run's data ages reached 0.17 s at p99 and
    0.32 s at most, at the delay margin, and the shape error was 5 %.)

    Tolerance: theory says sampling and delays leave ṽ unchanged while the run is
    stable (the paper run's delay margin is 0.33 s, far above the ~20 ms data age
    here). What remains is the settled-tail fit: the tail starts at 36 s (60 % cap),
    where the slowest mode (σ = 0.161 1/s) has decayed by e^{-5.8}; with initial
    errors of ~10 units this bounds the transient's contribution to the centroid
    velocity by ~2 %, and the asynchronous sampling adds jitter well below that. We
    assert 3 %, which holds on a loaded 2-core machine; the 100 s run at --speed 5 is
    measured in bench/ against the issue's 2 % target.
    """
    scen = tmp_path / "paper_dt04.toml"
    scen.write_text(Path(PAPER).read_text().replace("dt = 0.01\n",
                                                    "dt = 0.04\nagent_rate = 25.0\n"))
    res = run_cli(["run", str(scen), "--mode", "realtime", "--speed", "5", "--duration", "60",
                   "--run-id", run_id, "--out", str(tmp_path)], run_id, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    run = load_run(tmp_path / run_id)
    out = analyze(run).to_json()
    assert out["velocity_error"] < 0.03, out["velocity"]
    assert out["shape_error_relative"] < 0.03
    ages = np.concatenate([c.age for c in run.commands.values()])
    assert ages.max() > 0  # ages are tracked, not faked
    assert run.scenario.agents[0].rate is None and run.scenario.run.agent_rate == 25.0
    assert run.meta["mode"] == "realtime"
    rt = out["realtime"]  # what the world actually held against the wall clock
    n_ticks = round(60 / run.scenario.run.dt)  # the world's ticks (--duration 60)
    assert rt["speed"] == 5.0 and 0 <= rt["late_ticks"] <= n_ticks  # at most one per tick
    assert 0.5 < rt["achieved_speed"] <= 5.0 * 1.01, rt


def test_processes_start_standalone(tmp_path: Path, run_id: str) -> None:
    """World and agents started by hand, exactly as the launcher starts them."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / "hand"
    common = ["--scenario", TWO, "--run-id", run_id]
    with started([*CLI, "world", *common, "--listen", ep, "--out", str(out), "--duration", "3"],
                 run_id) as world, \
            started([*CLI, "agent", *common, "--id", "1", "--connect", ep], run_id) as a1, \
            started([*CLI, "agent", *common, "--id", "2", "--connect", ep], run_id) as a2:
        for p in (world, a1, a2):
            p.communicate(timeout=120)
            assert p.returncode == 0, p.stderr
    run = load_run(out)
    assert len(run.t) == 301 and set(run.commands) == {1, 2}
    for role in ("world", "agent"):
        res = subprocess.run([*CLI, role, "--help"], capture_output=True, text=True, timeout=60,
                             cwd=ROOT)
        assert res.returncode == 0 and "--connect" in res.stdout


def test_several_agents_in_one_process(tmp_path: Path, run_id: str) -> None:
    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--scenario", TWO, "--run-id", run_id]
    with started([*CLI, "world", *common, "--listen", ep, "--out", str(tmp_path / "m"),
                  "--duration", "2"], run_id) as world, \
            started([*CLI, "agent", *common, "--id", "1", "--id", "2", "--connect", ep],
                    run_id) as agents:
        world.communicate(timeout=120)
        agents.communicate(timeout=60)
        assert world.returncode == 0 and agents.returncode == 0
    np.testing.assert_allclose(load_run(tmp_path / "m").positions,
                               euler_reference(tmp_path / "m"), atol=1e-9)


def test_agent_that_never_comes_up_is_named(
        tmp_path: Path, run_id: str, scenario_file: Callable[..., Path]) -> None:
    scen = scenario_file(Path(TWO).read_text().replace("[run]", "[run]\nstartup_timeout = 2.0"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--scenario", str(scen), "--run-id", run_id]
    with started([*CLI, "world", *common, "--listen", ep, "--out", str(tmp_path / "r")],
                 run_id) as world, \
            started([*CLI, "agent", *common, "--id", "1", "--connect", ep], run_id):
        _, err = world.communicate(timeout=60)
    assert world.returncode == 3
    assert "1 of 2 not up: 2, 2 s after the world started waiting" in err
    meta = json.loads((tmp_path / "r" / "meta.json").read_text())
    assert meta["missing_agents"] == [2] and meta["exit_reason"].startswith("agents not up")


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_everything_and_recording_opens(tmp_path: Path, sig: int, run_id: str) -> None:
    run_dir = tmp_path / run_id
    with started([*CLI, "run", PAPER, "--run-id", run_id, "--out", str(tmp_path),
                  "--duration", "1000"], run_id) as proc:
        wait_for_processes(run_dir, 10, 120, "the run to start")
        wait_for_recording(run_dir, 60, "data", more_than=50_000)
        assert len(pids_with(run_id)) == 11
        t0 = time.monotonic()
        os.kill(proc.pid, sig)
        proc.communicate(timeout=10)
        wait_until_gone(run_id, 3.0, "every child to exit")
        elapsed = time.monotonic() - t0
    assert elapsed < 2.5, f"stopping took {elapsed:.2f} s"
    assert proc.returncode == 130
    run = load_run(run_dir)
    assert not run.truncated and len(run.t) > 10
    assert run.meta["exit_reason"] == "signal" and run.meta["ended"] is not None


def test_killed_world_leaves_a_readable_recording(tmp_path: Path, run_id: str) -> None:
    run_dir = tmp_path / run_id
    with started([*CLI, "run", PAPER, "--run-id", run_id, "--out", str(tmp_path),
                  "--duration", "1000"], run_id) as proc:
        wait_for_recording(run_dir, 120, "data", more_than=200_000)
        world_pid = json.loads((run_dir / "meta.json").read_text())["processes"]["world"]["pid"]
        os.kill(world_pid, signal.SIGKILL)
        proc.communicate(timeout=15)
        wait_until_gone(run_id, 5.0, "every child to exit")
    run = load_run(run_dir)
    assert run.truncated
    assert len(run.t) > 100
    assert np.all(np.diff(run.ticks) == 1)


def test_3d_maneuver_with_matrix_mu_and_sensors_equals_the_engine(tmp_path: Path, run_id: str) -> None:
    """Matrix μ (agents with too few neighbours in 3D), distorted sensors and a maneuver:
    the agents' own law and the engine's A agree, tick for tick."""
    res = run_cli(["run", str(ROOT / "scenarios" / "tetra3d.toml"), "--run-id", run_id,
                   "--out", str(tmp_path), "--duration", "5"], run_id, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    np.testing.assert_allclose(load_run(tmp_path / run_id).positions,
                               euler_reference(tmp_path / run_id), atol=1e-9)


def test_agents_wait_for_a_lost_world_when_told_to(tmp_path: Path, run_id: str) -> None:
    """--on-world-loss wait: agents outlive a killed world and serve its replacement."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    common = ["--scenario", TWO, "--run-id", run_id]
    agent_cmds = [[*CLI, "agent", *common, "--id", str(a), "--connect", ep,
                   "--on-world-loss", "wait"] for a in (1, 2)]
    with started([*CLI, "world", *common, "--listen", ep, "--out", str(tmp_path / "w1"),
                  "--duration", "10000"], run_id) as w1, \
            started(agent_cmds[0], run_id) as a1, started(agent_cmds[1], run_id) as a2:
        wait_for_recording(tmp_path / "w1", 60, "run 1", more_than=20_000)
        os.kill(w1.pid, signal.SIGKILL)
        w1.communicate(timeout=10)
        with pytest.raises(subprocess.TimeoutExpired):
            a1.wait(timeout=2.0)  # still there, waiting
        assert a2.poll() is None
        with started([*CLI, "world", *common, "--listen", ep, "--out", str(tmp_path / "w2"),
                      "--duration", "2"], run_id) as w2:
            _, err = w2.communicate(timeout=120)
            assert w2.returncode == 0, err[-2000:]
            for a in (a1, a2):  # (inside: leaving `started` reaps everything of the run)
                a.communicate(timeout=30)
                assert a.returncode == 0
    run = load_run(tmp_path / "w2")
    assert len(run.t) == 201 and set(run.commands) == {1, 2}


def test_many_agents_per_process_lose_no_command(tmp_path: Path, run_id: str) -> None:
    """30 agents in 3 processes: every command of every tick arrives (no congestion
    drops), so lockstep still equals the centralised Euler integration."""
    from driftswarm.schema.formations import write_grid_tree

    scen = tmp_path / "g30.toml"
    write_grid_tree(scen, 30, duration=2.0)
    res = run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                   "--agents-per-process", "10"], run_id, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    run = load_run(tmp_path / run_id)
    assert run.meta["missing_commands"] == 0
    assert len({p["pid"] for k, p in run.meta["processes"].items() if k != "world"}) == 3
    np.testing.assert_allclose(run.positions, euler_reference(tmp_path / run_id), atol=1e-9)


def test_sweep_check_runs_a_draw_for_real_and_measures_its_drift(tmp_path: Path) -> None:
    """``sweep --check 2``: two of the random draws run as distributed lockstep runs; the
    drift each run shows is the drift the batch predicted for its draw."""
    res = run_cli(["sweep", TWO, "--draws", "50", "--scale-spread", "0.2",
                   "--rotation-spread", "0.5", "--check", "2", "--json"], "sweep-check", 300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = json.loads(res.stdout)
    assert len(out["check"]) == 2
    for row in out["check"]:
        assert row["exit_code"] == 0 and row["stable"] and row["settled"]
        np.testing.assert_allclose(row["measured_velocity"], row["predicted_velocity"],
                                   rtol=1e-4, atol=1e-6)
