"""plan_run: the command lines ``driftswarm run`` starts, built without starting anything."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from driftswarm.deploy.launch import LaunchConfig, plan_run
from driftswarm.runtime.bus import BusOptions
from driftswarm.schema.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper_tree9.toml"
CLI = [sys.executable, "-m", "driftswarm"]


def test_private_bus_world_and_agents(tmp_path: Path) -> None:
    scen = load_scenario(PAPER)
    plan = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r1", speed=2.0,
                                 mode="realtime", duration=3.0, progress=False,
                                 agents_per_process=4))
    assert plan.run_id == "r1" and plan.out == tmp_path / "r1"
    common = ["--scenario", str(PAPER.resolve()), "--run-id", "r1", "--mode", "realtime",
              "--speed", "2.0", "--agents-per-process", "4"]  # the world checks the blocks
    assert plan.common == common
    (listen,) = [plan.world_argv[i + 1] for i, a in enumerate(plan.world_argv) if a == "--listen"]
    port = listen.rsplit(":", 1)[1]
    assert plan.world_argv == [*CLI, "world", *common, "--out", str(tmp_path / "r1"),
                               "--zenoh-mode", "router", "--listen", f"tcp/127.0.0.1:{port}",
                               "--duration", "3.0", "--no-progress"]
    assert plan.agent_bus == BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    assert plan.viz_argv is None and plan.view_args == []
    ids = scen.ids
    assert plan.groups == [ids[0:4], ids[4:8], ids[8:9]]
    assert plan.agent_argv([ids[0], ids[1]]) == [
        *CLI, "agent", *common, "--id", str(ids[0]), "--id", str(ids[1]),
        "--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{port}"]


def test_given_bus_and_rrd_viewer_with_agent_views(tmp_path: Path) -> None:
    scen = load_scenario(PAPER)
    bus = BusOptions(connect=("tcp/10.0.0.1:7447",))
    rrd = tmp_path / "v.rrd"
    plan = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r2", bus=bus,
                                 rrd=str(rrd), agent_views=True))
    assert plan.world_argv[-1] == "--expect-viewer"
    assert "--duration" not in plan.world_argv and "--progress" not in plan.world_argv
    assert plan.agent_bus == bus
    assert plan.viz_argv == [*CLI, "viz", "--scenario", str(PAPER.resolve()), "--run-id", "r2",
                             *bus.argv(), "--rrd", str(rrd.resolve())]
    assert plan.view_args == ["--view-rrd", str(rrd.resolve().with_name("v.agent-{id}.rrd"))]
    assert plan.groups == [[i] for i in scen.ids]
    assert plan.agent_argv([scen.ids[0]])[-2:] == plan.view_args


def test_viewer_without_display_serves_web_and_drops_views_unless_asked(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    scen = load_scenario(PAPER)
    plan = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r3", viz="native"))
    assert plan.viz_argv is not None and "--web" in plan.viz_argv
    assert plan.view_args == []
    assert "no display for the native viewer" in capsys.readouterr().err
    assert plan.world_argv[-1] == "--expect-viewer"


def test_fresh_run_id_when_none_given(tmp_path: Path) -> None:
    plan = plan_run(LaunchConfig(scenario=load_scenario(PAPER), out_root=tmp_path))
    assert plan.run_id and plan.out == tmp_path / plan.run_id
    assert plan.common[plan.common.index("--run-id") + 1] == plan.run_id


def test_many_agents_get_a_default_hosting_layout(tmp_path: Path) -> None:
    """Up to 200 agents one process each; beyond, about two processes per core, unless
    --agents-per-process says otherwise."""
    from driftswarm.deploy.launch import default_agents_per_process

    assert default_agents_per_process(9, cores=2) == 1
    assert default_agents_per_process(200, cores=2) == 1
    assert default_agents_per_process(10_000, cores=2) == 2500
    assert default_agents_per_process(10_000, cores=8) == 625
    assert default_agents_per_process(201, cores=2) == 51
    scen = load_scenario(PAPER)
    plan = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r2",
                                 agents_per_process=None))
    assert len(plan.groups) == 9 and "--agents-per-process" not in plan.common
