"""Many agents hosted per process, end to end over Zenoh: 2,000 agents in 8 processes
equal a centralised forward Euler of the same system, and a crash of one hosted agent
pins that agent while the others of its process go on."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from driftswarm.runtime.run_data import load_run
from driftswarm.schema.formations import write_grid_tree
from driftswarm.theory.local import closed_loop_from_laws, local_laws
from driftswarm.theory.model import build_model
from tests.procs import CLI, ProcessGroup, pids_with, run_cli
from tests.test_runtime import euler_reference

pytestmark = pytest.mark.multiprocess


def test_2000_agents_in_8_processes_equal_the_centralised_euler(
        tmp_path: Path, run_id: str) -> None:
    scen = tmp_path / "g2000.toml"
    write_grid_tree(scen, 2000, duration=0.2)
    res = run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                   "--agents-per-process", "250"], run_id, timeout=120)
    assert res.returncode == 0, res.stderr[-3000:]
    run = load_run(tmp_path / run_id)
    assert len(run.t) == 21 and run.meta["wire_version"] == 3
    assert run.meta["missing_commands"] == 0 and run.meta["malformed"]["total"] == 0
    # the recording holds one batch per hosting process per tick, each agent's rows in it
    assert set(run.commands) == set(run.scenario.ids)
    assert all(len(log.tick) == 20 for log in run.commands.values())
    assert len({p["pid"] for k, p in run.meta["processes"].items() if k != "world"}) == 8
    # the state went out in 8 blocks; on this random tree every process senses agents of
    # every block, so each subscribed to all 8 (and counted what it received)
    assert run.meta["state_blocks"]
    hosts = [p for k, p in run.meta["processes"].items() if k.startswith("host/")]
    assert len(hosts) == 8 and all(h["state_blocks"] == list(range(8)) for h in hosts)
    assert all(h["state_bytes_per_tick"] > 8 * 250 * 16 for h in hosts)
    np.testing.assert_allclose(run.positions, euler_reference(tmp_path / run_id),
                               rtol=0, atol=1e-9)


def test_a_hosted_crash_pins_one_agent_and_its_process_goes_on(
        tmp_path: Path, run_id: str) -> None:
    scen = tmp_path / "g30.toml"
    write_grid_tree(scen, 30, duration=1.0)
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


def test_a_live_fault_injected_into_one_hosted_agent_changes_only_its_law(
        tmp_path: Path, run_id: str) -> None:
    """``driftswarm inject`` reaches agent 15 of the process hosting 11-20 (one queryable
    for the process answers it): the whole recorded run is the Euler of the intact system
    until the fault's time, then of the system where only agent 15's sensor scale is
    0.85 (every other agent, its process's included, runs its own law throughout)."""
    import os
    import signal

    from driftswarm.schema.messages import Event
    from tests.procs import CLI, started, wait_for, wait_for_recording

    scen = tmp_path / "g30.toml"
    write_grid_tree(scen, 30, duration=1000.0)
    run_dir = tmp_path / run_id
    with started([*CLI, "run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                  "--agents-per-process", "10"], run_id) as proc:
        wait_for_recording(run_dir, 120, "the run to get going", more_than=100_000)
        res = run_cli(["inject", str(run_dir), "--agent", "15", "--kind", "scale",
                       "--value", "0.85"], run_id + "-inj", timeout=60)
        assert res.returncode == 0 and "acknowledged" in res.stdout, res.stderr
        t_inj = float(res.stdout.split("t = ")[1].split(" s")[0])
        wait_for(lambda: load_run(run_dir).t[-1] > t_inj + 1.0, 120, "a second more",
                 interval=0.5)
        os.kill(proc.pid, signal.SIGINT)
        proc.communicate(timeout=30)
    run = load_run(run_dir)
    (ev,) = [e for e in run.events if isinstance(e, Event) and e.source == "agent/15"
             and e.kind == "fault"]
    at = float(ev.data["at"])
    assert abs(at - t_inj) < 1e-9
    laws = local_laws(build_model(run.scenario), run.scenario.ids)
    i15 = run.scenario.index_of(15)
    faulted = list(laws)
    faulted[i15] = laws[i15].with_sensor(scale=0.85)
    n, m = run.scenario.n, run.scenario.dim
    before, after = closed_loop_from_laws(laws, n, m), closed_loop_from_laws(faulted, n, m)
    # each recorded command against the laws, state by state: the other 29 agents run
    # their own law throughout; agent 15 its own until it took the fault, the faulted
    # one from then on (the fault is dated at the agent's newest state when the request
    # arrived; the first state stepped after that is the first faulted one)
    pos = run.positions.reshape(len(run.t), -1)
    u = run.u[:-1].reshape(len(run.t) - 1, n, m)
    law_before = np.array([before.rhs(q) for q in pos[:-1]]).reshape(u.shape)
    law_after = np.array([after.rhs(q) for q in pos[:-1]]).reshape(u.shape)
    others = [i for i in range(n) if i != i15]
    np.testing.assert_allclose(u[:, others], law_before[:, others], rtol=0, atol=1e-9)
    took = np.flatnonzero(np.abs(u[:, i15] - law_before[:, i15]).max(axis=1) > 1e-9)
    k_switch = int(took[0])
    assert at - 1e-9 <= run.t[k_switch] <= at + 0.1
    np.testing.assert_allclose(u[:k_switch, i15], law_before[:k_switch, i15], rtol=0, atol=1e-9)
    np.testing.assert_allclose(u[k_switch:, i15], law_after[k_switch:, i15], rtol=0, atol=1e-9)
    dt = run.scenario.run.dt
    q = run.scenario.initial_positions().reshape(-1)
    ref = [q]
    for k in range(len(run.t) - 1):
        q = q + dt * (before if k < k_switch else after).rhs(q)
        ref.append(q)
    assert run.t[-1] > at + 0.5
    np.testing.assert_allclose(run.positions, np.array(ref).reshape(run.positions.shape),
                               rtol=0, atol=1e-9)


def _threads(pid: int) -> int:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return 0
    return int(next(line.split()[1] for line in status.splitlines()
                    if line.startswith("Threads:")))


def test_realtime_hosting_serves_every_agent_at_its_rate_from_one_thread(
        tmp_path: Path, run_id: str, procs: ProcessGroup) -> None:
    """Realtime, 400 agents at 10 Hz in 2 processes: every agent sends at its own rate
    (never faster; with its data age), and a hosting process keeps a few dozen threads,
    not one (or three) per agent."""
    scen = tmp_path / "g400.toml"
    rate, duration = 10.0, 6.0
    write_grid_tree(scen, 400, duration=duration, rate=rate, local=True)
    launcher = procs([*CLI, "run", str(scen), "--mode", "realtime", "--run-id", run_id,
                      "--out", str(tmp_path), "--agents-per-process", "200"], run_id)
    most = 0
    while launcher.poll() is None:  # sampled while the run is on (tests only)
        hosts = [p for p in pids_with(run_id)
                 if b" agent " in Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ")]
        most = max([most, *(_threads(p) for p in hosts)])
        time.sleep(0.2)
    _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 0, err[-3000:]
    assert 0 < most < 100, most  # a thread per agent would be more than 200
    run = load_run(tmp_path / run_id)
    assert set(run.commands) == set(run.scenario.ids)
    span = run.t[-1] - run.t[0]
    for aid, log in run.commands.items():
        assert len(log.t) <= rate * span + 2, aid  # its own rate, never a burst
        assert len(log.t) >= 0.5 * rate * (span - 1.0), aid  # served all along
        assert log.age.min() >= 0 and log.age.max() > 0
    # the world's view of each agent: at most one command per period of simulation time
    gaps = np.concatenate([np.diff(log.wall) for log in run.commands.values()])
    assert np.median(gaps) == pytest.approx(1.0 / rate, rel=0.2)
