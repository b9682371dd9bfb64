"""A deployment's host tool may inject only into its own host's agents: ``driftswarm
inject`` with another host's agent is refused at once, as a permission problem, before
it joins the bus (the routers' ACL would drop the query; no answer could come). The
operator's tool (the world's host's) may inject anywhere."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from driftswarm.deploy.bundle import plan_deployment, write_bundles
from driftswarm.deploy.hosts import parse_hosts
from driftswarm.deploy.inject import check_bundle_grant, main
from driftswarm.schema.scenario import load_scenario
from tests.procs import ROOT, fresh_run_id


@pytest.fixture
def bundles(tmp_path: Path) -> dict[str, Path]:
    scen = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    hosts = parse_hosts({"world": "a", "hosts": [
        {"name": "a", "address": "127.0.0.1", "router_port": 21001, "client_port": 21002},
        {"name": "b", "address": "127.0.0.1", "router_port": 21003, "client_port": 21004,
         "agents": [1, 2, 3, 4]},
        {"name": "c", "address": "127.0.0.1", "router_port": 21005, "client_port": 21006,
         "agents": [5, 6, 7, 8, 9]}]}, scen)
    return write_bundles(plan_deployment(scen, hosts, fresh_run_id("grant")), tmp_path / "out")


def test_a_host_tool_is_refused_another_hosts_agent_at_once(
        bundles: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    tool_b = bundles["b"] / "secrets" / "tool-b.json5"
    why = check_bundle_grant(str(tool_b), 7)
    assert why == ("permission: tool-b may inject only into host b's agents (1, 2, 3, 4); "
                   "agent 7 is on host c: use the operator's tool on host a")
    assert check_bundle_grant(str(tool_b), 3) is None  # its own host's agent
    assert check_bundle_grant(str(bundles["a"] / "secrets" / "tool-a.json5"), 7) is None
    assert check_bundle_grant(str(bundles["c"] / "secrets" / "viewer-c.json5"), 1) is None
    assert check_bundle_grant(None, 7) is None
    # as the bundle's command runs it, from the bundle directory: one line, exit 2, and
    # nothing joins (the router it names is not running: a join would wait and fail 3)
    cwd = os.getcwd()
    os.chdir(bundles["b"])
    try:
        code = main(["--run-id", "grant-run", "--connect", "tcp/127.0.0.1:21004",
                     "--zenoh-config", "secrets/tool-b.json5", "--agent", "7",
                     "--kind", "scale", "--value", "1.1"])
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "permission: tool-b may inject only" in err[0], err
