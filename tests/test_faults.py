"""Faults end to end: sensor step, one-way dropout, crash (pinned and restarted), live
injection, and a garbage flood that must change nothing."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from driftswarm.analysis.analyze import analyze
from driftswarm.deploy.launch_plan import free_port
from driftswarm.runtime.run_data import load_run
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from tests.procs import (
    CLI,
    ROOT,
    ProcessGroup,
    fresh_run_id,
    run_cli,
    started,
    wait_for,
    wait_for_processes,
    wait_for_recording,
)

pytestmark = pytest.mark.multiprocess

HEX = """name = "hex"
dim = 2
[[agents]]
id = 1
reference = [10.0, 0.0]
[[agents]]
id = 2
reference = [5.0, 8.66]
[[agents]]
id = 3
reference = [-5.0, 8.66]
sensor = { scale = 1.05, rotation = 0.05 }
[[agents]]
id = 4
reference = [-10.0, 0.0]
[[agents]]
id = 5
reference = [-5.0, -8.66]
sensor = { scale = 0.97 }
[[agents]]
id = 6
reference = [5.0, -8.66]
""" + "".join(f"[[edges]]\ntail = {a}\nhead = {a % 6 + 1}\n" for a in range(1, 7))
HexScenario = Callable[[str, str], Path]


@pytest.fixture
def hex_scenario(scenario_file: Callable[..., Path]) -> HexScenario:
    """``hex_scenario(extra, run)``: the hexagon, then ``extra``, then a ``[run]`` table of
    dt 0.01 and initial_spread 2.0 (unless ``run`` sets them) and ``run``; in tmp_path."""

    def build(extra: str, run: str) -> Path:
        spread = "" if "initial_spread" in run else "initial_spread = 2.0\n"
        dt = "" if "dt =" in run else "dt = 0.01\n"
        return scenario_file(HEX + extra + "\n[run]\n" + dt + spread + run)

    return build


def run_and_analyze(tmp: Path, scen: Path, *args: str, timeout: float = 240) -> dict:
    rid = fresh_run_id("flt")
    res = run_cli(["run", str(scen), "--run-id", rid, "--out", str(tmp), *args], rid, timeout)
    assert res.returncode == 0, res.stderr[-3000:]
    return analyze(load_run(tmp / rid)).to_json()


HOSTED = ("--agents-per-process", "6")
"""The six agents in one process: the same laws, faults and wire per agent, at a fraction
of the wall time of seven processes (one process per agent: the paper run, the attacks,
the crashes). With dt = 0.02 s, forward Euler drifts at the same P b and settles to the
same shape as at 0.01 s: the steady-state checks below do not depend on it."""


def test_sensor_step_gives_two_settled_segments(tmp_path: Path, hex_scenario: HexScenario) -> None:
    scen = hex_scenario('[[faults]]\nagent = 2\nkind = "scale"\nat = 15.0\nvalue = 0.9\n',
                        "dt = 0.02\nduration = 30.0\n")
    out = run_and_analyze(tmp_path, scen, *HOSTED)
    segs = out["segments"]
    assert len(segs) == 2
    v0 = np.array(segs[0]["predicted"]["velocity"])
    v1 = np.array(segs[1]["predicted"]["velocity"])
    assert np.linalg.norm(v1 - v0) > 0.05  # the step changes the prediction
    for seg in segs:
        m = seg["measured"]
        assert m["settled"]
        assert m["velocity_error"] < 1e-3, m
        assert m["shape_error_relative"] < 1e-3, m
    # the transient after the event starts away from the new prediction and decays
    tr = segs[1]["measured"]["transient"]
    assert tr["shape_error_at_start"] > 100 * tr["shape_error_at_end"]


def test_one_way_dropout_matches_the_directed_prediction(tmp_path: Path, hex_scenario: HexScenario) -> None:
    scen = hex_scenario('[[faults]]\nagent = 1\nkind = "dropout"\nat = 0.0\nneighbour = 2\n',
                        "dt = 0.02\nduration = 30.0\n")
    out = run_and_analyze(tmp_path, scen, *HOSTED)
    (seg,) = out["segments"]
    pred = seg["predicted"]
    undirected = predict(load_scenario(scen))
    assert np.linalg.norm(np.array(pred["velocity"]) - undirected.velocity) > 0.01
    m = seg["measured"]
    assert m["settled"] and m["velocity_error"] < 1e-3 and m["shape_error_relative"] < 1e-3


def test_crash_without_restart_is_noticed_and_settles_pinned(
        tmp_path: Path, run_id: str, hex_scenario: HexScenario) -> None:
    """SIGKILL from outside, mid-run (lockstep at dt = 0.02 s). The world's liveliness
    sees it within 1 s (the stated bound), and the rest settles to the pinned
    prediction."""
    scen = hex_scenario("", "dt = 0.02\nduration = 60.0\n")
    run_dir = tmp_path / run_id
    with started([*CLI, "run", str(scen), "--run-id", run_id, "--out", str(tmp_path)],
                 run_id) as proc:
        wait_for_processes(run_dir, 7, 120, "the run")
        pid = json.loads((run_dir / "meta.json").read_text())["processes"]["agent/3"]["pid"]
        # the swarm has run a little (the first flushes of the recording; in lockstep at
        # most a few seconds of simulation, so the pinned segment has time to settle)
        wait_for_recording(run_dir, 120, "the run to get going", more_than=5_000)
        killed_at = time.time()
        os.kill(pid, signal.SIGKILL)
        proc.communicate(timeout=120)
        assert proc.returncode == 0
    run = load_run(run_dir)
    left = [e for e in run.events if e.kind == "left" and e.data.get("agent") == 3]
    assert left and left[0].data["wall"] - killed_at < 1.0
    out = analyze(run).to_json()
    last = out["segments"][-1]
    assert last["predicted"]["dead"] == [3]
    assert last["predicted"]["velocity"] == [0.0, 0.0]  # pinning stops the drift
    m = last["measured"]
    assert m["settled"], m
    assert m["velocity_error_abs"] < 1e-3 and m["shape_error_relative"] < 1e-2, m
    # the body stays where it was
    i = run.scenario.index_of(3)
    k = int(np.searchsorted(run.t, left[0].t))
    still = run.positions[k + 1:, i]
    assert np.max(np.abs(still - still[0])) < 1e-12


def test_crash_with_restart_rejoins_and_drift_returns(tmp_path: Path, hex_scenario: HexScenario) -> None:
    """Lockstep: the world holds the tick at which the restart is due until the new
    process is up, so agent 3 is down for exactly [8, 14) s of simulation and answers
    every tick from 14 s on, however long its process took to start."""
    scen = hex_scenario('[[faults]]\nagent = 3\nkind = "crash"\nat = 8.0\n'
                        'restart_after = 6.0\n', "dt = 0.02\nduration = 40.0\n")
    rid = fresh_run_id("flt")
    res = run_cli(["run", str(scen), "--run-id", rid, "--out", str(tmp_path)], rid, 240)
    assert res.returncode == 0, res.stderr[-3000:]
    run = load_run(tmp_path / rid)
    out = analyze(run).to_json()
    kinds = [(e["kind"], e["text"]) for e in out["events"]]
    assert ("left", "agent 3 left") in kinds and ("rejoined", "agent 3 rejoined") in kinds
    (rejoined,) = [e for e in run.events if e.kind == "rejoined"]
    assert rejoined.t == pytest.approx(14.0, abs=1e-9)
    ticks3 = run.commands[3].tick
    assert ticks3[ticks3 < 700].max() == 399 and ticks3[ticks3 >= 400].min() == 700
    assert np.array_equal(ticks3[ticks3 >= 700], np.arange(700, len(run.t) - 1))
    # a restarted agent is not "lost" while it has said nothing since it rejoined
    assert not [k for k in kinds if k[0] in ("lost", "found")], kinds
    base = predict(load_scenario(scen))
    last = out["segments"][-1]
    assert last["predicted"]["dead"] == []
    np.testing.assert_allclose(last["predicted"]["velocity"], base.velocity, atol=1e-12)
    m = last["measured"]
    assert m["settled"] and m["velocity_error"] < 1e-2 and m["shape_error_relative"] < 1e-2, m
    assert any(s["predicted"]["dead"] == [3] for s in out["segments"])


def test_live_inject_reaches_the_agent_and_changes_its_behaviour(
        tmp_path: Path, run_id: str, hex_scenario: HexScenario) -> None:
    scen = hex_scenario("", "dt = 0.02\nduration = 1000.0\n")
    run_dir = tmp_path / run_id
    with started([*CLI, "run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                  *HOSTED], run_id) as proc:
        wait_for_recording(run_dir, 120, "the run to get going", more_than=300_000)
        res = run_cli(["inject", str(run_dir), "--agent", "2", "--kind", "scale",
                       "--value", "0.85"], run_id + "-inj", timeout=60)
        assert res.returncode == 0, res.stderr
        assert "acknowledged" in res.stdout
        bad = run_cli(["inject", str(run_dir), "--agent", "2", "--kind", "dropout",
                       "--neighbour", "5"], run_id + "-inj2", timeout=60)
        assert bad.returncode == 2 and "no neighbour 5" in bad.stderr
        t_inj = float(res.stdout.split("t = ")[1].split(" s")[0])
        # let the new segment settle (8 time constants) before stopping the run
        target = t_inj + 25.0
        wait_for(lambda: load_run(run_dir).t[-1] > target if (run_dir / "run.mcap").exists()
                 else False, 240, "the run to pass the settling time", interval=1.0)
        os.kill(proc.pid, signal.SIGINT)
        proc.communicate(timeout=30)
    run = load_run(run_dir)
    out = analyze(run).to_json()
    seg = out["segments"][-1]
    assert seg["predicted"]["faults"] and "scale" in seg["predicted"]["faults"][0]
    assert abs(seg["predicted"]["start"] - t_inj) < 1e-9
    base = predict(run.scenario)
    assert np.linalg.norm(np.array(seg["predicted"]["velocity"]) - base.velocity) > 0.05
    m = seg["measured"]
    assert m["settled"] and m["velocity_error"] < 1e-3, m
    assert any(e.kind == "fault" and e.source == "agent/2" for e in run.events)


def test_garbage_flood_changes_nothing_and_is_counted(
        tmp_path: Path, hex_scenario: HexScenario, procs: ProcessGroup) -> None:
    scen = hex_scenario("", "dt = 0.02\nduration = 25.0\ncommand_timeout = 10.0\n")
    ref_id = fresh_run_id("clean")
    assert run_cli(["run", str(scen), "--run-id", ref_id, "--out", str(tmp_path)], ref_id,
                   240).returncode == 0
    rid = fresh_run_id("flood")
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out_json = tmp_path / "sent.json"
    common = ["--scenario", str(scen), "--run-id", rid]
    count = 12_000
    # the flooded run is longer than the clean one (32 s), so that the flood, which starts
    # when the run does, is over long before the world stops listening (it took about 1 s
    # of the run's 17 s of wall time for 40 s); its first 25 s must equal the clean run
    # bit for bit (lockstep)
    world = procs([*CLI, "world", *common, "--listen", ep, "--out", str(tmp_path / rid),
                   "--duration", "32"], rid)
    flooder = procs([*CLI[:1], "-m", "tests.flood", ep, rid, "1,2,3,4,5,6", str(count),
                     str(out_json)], rid)
    agents = [procs([*CLI, "agent", *common, "--id", str(a), "--connect", ep], rid)
              for a in range(1, 7)]
    _, ferr = flooder.communicate(timeout=180)
    assert flooder.returncode == 0, ferr[-3000:]
    _, werr = world.communicate(timeout=240)
    assert world.returncode == 0, werr[-3000:]
    for p in agents:
        _, aerr = p.communicate(timeout=30)
        assert p.returncode == 0, aerr[-3000:]  # no process crashed on garbage
    procs.stop()  # everything of the run killed and reaped before the recordings are read
    report = json.loads(out_json.read_text())
    sent = report["sent"]
    assert sum(sent.values()) == count
    clean, flooded = load_run(tmp_path / ref_id), load_run(tmp_path / rid)
    assert report["finished_wall"] < flooded.meta["ended"] - 1.0, \
        "the flood outlasted the run: make the flooded run longer"
    k = len(clean.positions)
    assert k == 1251 and len(flooded.positions) == 1601
    assert np.array_equal(clean.positions, flooded.positions[:k])  # bit-identical
    mal = flooded.meta["malformed"]
    assert mal["total"] == count
    by_key: dict[str, int] = {}
    for row in mal["by_key"]:
        by_key[row["key"]] = by_key.get(row["key"], 0) + row["count"]
    assert by_key == sent
    # each agent saw (and dropped) every garbage message on the keys it listens to
    prefix = f"driftswarm/{rid}/world/"
    to_agents = sent[prefix + "state"] + sent[prefix + "control"]
    for a in range(1, 7):
        assert flooded.meta["processes"][f"agent/{a}"]["dropped_total"] == to_agents
    res = analyze(flooded)
    assert res.malformed["total"] == count


KINDS = """
[[faults]]
agent = 1
kind = "noise"
at = 1.0
until = 2.0
std = 0.2
seed = 3
[[faults]]
agent = 2
kind = "freeze"
at = 2.0
until = 2.5
[[faults]]
agent = 3
kind = "rogue"
at = 3.0
until = 3.5
mode = "constant"
value = [0.5, -0.25]
[[faults]]
agent = 4
kind = "rogue"
at = 4.0
until = 4.5
mode = "malformed"
[[faults]]
agent = 5
kind = "loss"
at = 5.0
until = 6.0
probability = 0.5
[[faults]]
agent = 6
kind = "delay"
at = 7.0
until = 8.0
value = 0.3
[[faults]]
agent = 1
kind = "bias"
at = 8.0
until = 8.5
value = [1.0, -2.0]
[[faults]]
agent = 2
kind = "rotation"
at = 9.0
until = 9.5
value = 0.4
"""


def test_every_fault_kind_has_its_effect(tmp_path: Path, hex_scenario: HexScenario) -> None:
    """Each kind leaves its signature in the recording (lockstep: exact checks)."""
    from driftswarm.theory.local import displacement_consensus, local_laws, sense
    from driftswarm.theory.sensors import rotation_matrix

    # each lost or malformed command costs the lockstep world one command_timeout
    scen_path = hex_scenario(KINDS, "dt = 0.02\nduration = 10.0\ncommand_timeout = 0.15\n")
    runs = []
    for extra in ([], ["--duration", "2.5"]):  # the second run only checks the noise
        rid = fresh_run_id("kinds")
        res = run_cli(["run", str(scen_path), "--run-id", rid, "--out", str(tmp_path), *extra],
                      rid, 240)
        assert res.returncode == 0, res.stderr[-3000:]
        runs.append(load_run(tmp_path / rid))
    run = runs[0]
    scen = run.scenario
    laws = local_laws(build_model(scen), scen.ids)
    state_at = {int(k): p for k, p in zip(run.ticks, run.positions, strict=True)}
    dt = scen.run.dt

    def cmds(agent: int, t0: float, t1: float) -> list[tuple[int, np.ndarray]]:
        log = run.commands[agent]
        return [(int(k), u) for k, t, u in zip(log.tick, log.t, log.u, strict=True)
                if t0 - 1e-9 <= t < t1 - 1e-9]

    def law_u(agent: int, tick: int, law: object = None) -> np.ndarray:
        lw = law or laws[scen.index_of(agent)]
        p = state_at[tick]
        return displacement_consensus(lw, sense(lw, p[lw.index], p[list(lw.neighbours)]))

    # noise: commands differ from the noiseless law, and reproducibly so (seeded)
    noisy = cmds(1, 1.0, 2.0)
    assert all(np.linalg.norm(u - law_u(1, k)) > 1e-6 for k, u in noisy)
    assert all(np.linalg.norm(u - law_u(1, k)) < 1e-9 for k, u in cmds(1, 0.0, 1.0))
    # reproducible: the same noise in both runs (positions agree bit for bit until the
    # first silenced agent, after which the lockstep stall policy is timing-dependent)
    k2 = round(2.0 / dt)  # the first silenced agent: the freeze at t = 2
    np.testing.assert_array_equal(runs[0].commands[1].u[:k2], runs[1].commands[1].u[:k2])
    np.testing.assert_array_equal(runs[0].positions[:k2 + 1], runs[1].positions[:k2 + 1])
    # freeze: agent 2 sends nothing while frozen, and resumes
    assert cmds(2, 2.0, 2.5) == [] and cmds(2, 2.5, 3.0)
    # rogue constant: exactly the value
    assert all(np.array_equal(u, [0.5, -0.25]) for _, u in cmds(3, 3.0, 3.5))
    # rogue malformed: dropped by the world, counted under agent 4's key
    # (rows are per key, source and reason: a late answer of another tick, ``stale``,
    # may sit beside them on the same key when the world stopped waiting for it)
    key4 = f"driftswarm/{run.meta['run_id']}/agent/4/cmd"
    rows4 = [r for r in run.meta["malformed"]["by_key"] if r["key"] == key4]
    assert sum(r["count"] for r in rows4 if r["reason"] not in ("stale", "duplicate")) \
        == round(0.5 / dt), rows4
    assert cmds(4, 4.0, 4.5) == []
    # loss: about half of agent 5's commands never arrive (seeded Bernoulli(0.5))
    got = len(cmds(5, 5.0, 6.0))
    assert 0.3 * round(1.0 / dt) < got < 0.7 * round(1.0 / dt)
    # delay: agent 6 acts on the state 0.3 s old
    lag = round(0.3 / dt)
    for k, u in cmds(6, 7.0, 8.0):
        np.testing.assert_allclose(u, law_u(6, k - lag), atol=1e-12)
    # bias: the law applied to biased measurements
    biased = laws[scen.index_of(1)].with_bias(np.array([1.0, -2.0]))
    for k, u in cmds(1, 8.0, 8.5):
        np.testing.assert_allclose(u, law_u(1, k, biased), atol=1e-12)
    # rotation: the law with the new misalignment
    rot = laws[scen.index_of(2)].with_sensor(rotation=rotation_matrix(0.4, 2))
    for k, u in cmds(2, 9.0, 9.5):
        np.testing.assert_allclose(u, law_u(2, k, rot), atol=1e-12)
    # every scheduled fault is an event with its simulation time
    starts = [(e.data.get("kind"), e.t) for e in run.events
              if e.kind == "fault" and e.data.get("phase") == "start"]
    assert len(starts) == 8 and ("delay", 7.0) in starts


def test_max_speed_saturates_and_counts(tmp_path: Path, run_id: str, hex_scenario: HexScenario) -> None:
    scen = hex_scenario("", "duration = 2.0\nmax_speed = 0.5\ninitial_spread = 6.0\n")
    assert run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path)], run_id,
                   120).returncode == 0
    run = load_run(tmp_path / run_id)
    speeds = np.linalg.norm(np.diff(run.positions, axis=0), axis=2) / run.scenario.run.dt
    assert speeds.max() <= 0.5 + 1e-9
    assert run.meta["saturated_commands"] > 0


def test_stale_data_counts_as_missing(tmp_path: Path, run_id: str, hex_scenario: HexScenario) -> None:
    scen = hex_scenario("", "duration = 3.0\nmax_age = 0.000001\n")
    assert run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path), "--mode",
                    "realtime"], run_id, 120).returncode == 0
    run = load_run(tmp_path / run_id)
    counts = [p.get("counts", {}).get("stale", 0) for k, p in run.meta["processes"].items()
              if k.startswith("agent/")]
    assert len(counts) == 6 and min(counts) > 10
    assert run.meta["missing_commands"] > 0


def paper_with(faults: str, duration: float, dt: float = 0.01) -> str:
    """The paper scenario with extra ``[[faults]]``, another duration and time step.

    A longer step changes no prediction (forward Euler of ``ṗ = -A p + b`` drifts at the
    same ``P b`` and settles to the same shape as the flow), only how a transient dies."""
    text = (ROOT / "scenarios" / "paper_tree9.toml").read_text() + faults
    assert "dt = 0.01\n" in text
    return text.replace("duration = 100.0", f"duration = {duration}").replace(
        "dt = 0.01\n", f"dt = {dt}\n")


def test_split_sensing_graph_is_measured_group_by_group(
        tmp_path: Path, run_id: str, scenario_file: Callable[..., Path]) -> None:
    """Agents 4 and 5 stop seeing each other from t = 10 to 160 s: the run's two halves
    drift apart, each as its own group's prediction says (and not as one swarm).

    The nine agents run hosted in one process (``--agents-per-process 9``): the same laws,
    faults and wire per agent (issue 12), at a third of the wall time of ten processes;
    one process per agent is covered by the paper run in test_runtime. dt = 0.04 s (a
    tenth of the paper loop's forward-Euler bound, 0.44 s) quarters the ticks (4,500)
    and changes no prediction (:func:`paper_with`)."""
    scen = scenario_file(paper_with("".join(
        f'\n[[faults]]\nagent = {a}\nkind = "dropout"\nat = 10.0\nuntil = 160.0\n'
        f"neighbour = {b}\n" for a, b in ((4, 5), (5, 4))), 180.0, dt=0.04))
    res = run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                   "--agents-per-process", "9"], run_id, 300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = analyze(load_run(tmp_path / run_id)).to_json()
    split = [s for s in out["segments"] if s["predicted"].get("split")]
    assert len(split) == 1 and "measured" not in split[0]
    groups = split[0]["predicted"]["groups"]
    measured = split[0]["measured_groups"]
    assert [g["agents"] for g in groups] == [[1, 2, 3, 4], [5, 6, 7, 8, 9]]
    assert np.linalg.norm(np.subtract(groups[0]["velocity"], groups[1]["velocity"])) > 0.5
    for g, m in zip(groups, measured, strict=True):
        assert m is not None and m["settled"], m
        np.testing.assert_allclose(m["velocity"], g["velocity"], atol=1e-3)
        assert m["shape_error"] < 1e-3, m


def test_two_crashed_bodies_settle_where_the_recorded_resting_places_say(
        tmp_path: Path, run_id: str, scenario_file: Callable[..., Path]) -> None:
    """Agents 1 and 9 crash at t = 30 and stay down: predict leaves the shape to the run;
    analyze predicts it from where the two bodies stopped, and the free agents settle
    there to 1e-3. Hosted in one process, as the split-graph run above: a hosted crash
    stops only its own agent."""
    scen = scenario_file(paper_with("".join(
        f'\n[[faults]]\nagent = {a}\nkind = "crash"\nat = 30.0\n' for a in (1, 9)), 130.0,
        dt=0.04))
    pred = predict(load_scenario(scen)).to_json()
    assert "relative_positions" not in pred["segments"][-1]
    res = run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                   "--agents-per-process", "9"], run_id, 300)
    assert res.returncode == 0, res.stderr[-3000:]
    out = analyze(load_run(tmp_path / run_id)).to_json()
    last = out["segments"][-1]
    assert last["predicted"]["dead"] == [1, 9]
    assert last["predicted"]["velocity"] == [0.0, 0.0]
    m = last["measured"]
    assert m["settled"], m
    np.testing.assert_allclose(m["relative_positions"], last["predicted"]["relative_positions"],
                               atol=1e-3)
