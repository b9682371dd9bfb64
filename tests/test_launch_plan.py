"""plan_run: the command lines ``driftswarm run`` starts, built without starting anything."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from driftswarm.deploy.launch_plan import LaunchConfig, plan_run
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
              "--speed", "2.0", "--agents-per-process", "4",  # the world checks the blocks
              "--duration", "3.0"]  # and the agents bound live faults by it
    assert plan.common == common
    (listen,) = [plan.world_argv[i + 1] for i, a in enumerate(plan.world_argv) if a == "--listen"]
    port = listen.rsplit(":", 1)[1]
    secrets = (tmp_path / "r1" / "secrets").resolve()  # secure by default
    assert plan.world_argv == [*CLI, "world", *common, "--out", str(tmp_path / "r1"),
                               "--zenoh-mode", "router", "--listen", f"tcp/127.0.0.1:{port}",
                               "--zenoh-config", str(secrets / "world.json5"),
                               "--no-progress"]
    assert plan.agent_bus == BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    assert plan.viz_argv is None and plan.view_args == []
    ids = scen.ids
    assert plan.groups == [ids[0:4], ids[4:8], ids[8:9]]
    assert plan.agent_argv(ids[0:4]) == [
        *CLI, "agent", *common, *(x for i in ids[0:4] for x in ("--id", str(i))),
        "--zenoh-mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
        "--zenoh-config", str(secrets / f"agent-{ids[0]}.json5")]
    insecure = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r1",
                                     insecure=True))
    assert insecure.agent_argv([ids[0]]) == [
        *CLI, "agent", *insecure.common, "--id", str(ids[0]), "--zenoh-mode", "client",
        "--connect", insecure.agent_bus.connect[0]]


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
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    scen = load_scenario(PAPER)
    plan = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r3", viz="native"))
    assert plan.viz_argv is not None and "--web" in plan.viz_argv
    assert plan.view_args == []
    assert "no display (DISPLAY and WAYLAND_DISPLAY unset)" in capsys.readouterr().err
    assert plan.world_argv[-1] == "--expect-viewer"


def test_fresh_run_id_when_none_given(tmp_path: Path) -> None:
    plan = plan_run(LaunchConfig(scenario=load_scenario(PAPER), out_root=tmp_path))
    assert plan.run_id and plan.out == tmp_path / plan.run_id
    assert plan.common[plan.common.index("--run-id") + 1] == plan.run_id


def test_launch_plan_passes_credentials_by_file_only(tmp_path: Path) -> None:
    scen = load_scenario(PAPER)
    plan = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r-sec",
                                 agents_per_process=4, viz="web"))
    assert plan.access is not None
    run_dir = (tmp_path / "r-sec").resolve()
    argvs = [plan.world_argv, plan.viz_argv or [], *(plan.agent_argv(g) for g in plan.groups)]
    for argv in argvs:
        text = " ".join(argv)
        assert not any(i.password in text for i in plan.access.identities)
    def conf_of(argv: list[str]) -> str:
        return argv[argv.index("--zenoh-config") + 1]
    assert conf_of(plan.world_argv) == str(run_dir / "secrets" / "world.json5")
    assert conf_of(plan.viz_argv or []) == str(run_dir / "secrets" / "viewer.json5")
    assert [conf_of(plan.agent_argv(g)) for g in plan.groups] == [
        str(run_dir / "secrets" / f"agent-{g[0]}.json5") for g in plan.groups]
    assert plan.bus_for("restarter").config_file == str(run_dir / "secrets" / "restarter.json5")
    assert not (tmp_path / "r-sec").exists()  # planning writes nothing
    insecure = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r-ins",
                                     insecure=True))
    assert insecure.access is None and "--zenoh-config" not in insecure.world_argv


def test_many_agents_get_a_default_hosting_layout(tmp_path: Path) -> None:
    """Up to 200 agents one process each; beyond, about two processes per core, unless
    --agents-per-process says otherwise."""
    from driftswarm.deploy.launch_plan import default_agents_per_process

    assert default_agents_per_process(9, cores=2) == 1
    assert default_agents_per_process(200, cores=2) == 1
    assert default_agents_per_process(10_000, cores=2) == 2500
    assert default_agents_per_process(10_000, cores=8) == 625
    assert default_agents_per_process(201, cores=2) == 51
    scen = load_scenario(PAPER)
    plan = plan_run(LaunchConfig(scenario=scen, out_root=tmp_path, run_id="r2",
                                 agents_per_process=None))
    assert len(plan.groups) == 9 and "--agents-per-process" not in plan.common
