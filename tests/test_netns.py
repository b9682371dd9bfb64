"""Many hosts over real network stacks: three Linux network namespaces on one bridge.

Host ``a`` runs the world and a router, ``b`` a router and agents 1-4, ``c`` a router and
agents 5-9, each started from its own ``driftswarm deploy`` bundle (its ``start.sh``),
exactly as on three machines. Routers talk mutual TLS over the bridge; each host's
processes join their own router with their own user and password.

Needs root (CI runs as root); elsewhere the module is skipped with the reason. The
namespaces are made once for the module and deleted at its end; the test checks that
none is left behind (every link lived inside them). Every process is killed by process
group after each test.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.netns import Hosts, namespaces, unavailable
from tests.procs import CLI, ROOT, fresh_run_id

pytestmark = pytest.mark.multiprocess

ADDRESSES = {"a": "10.77.0.1", "b": "10.77.0.2", "c": "10.77.0.3"}
SCENARIO = ROOT / "scenarios" / "paper_tree9.toml"
RUN_TIMEOUT_S = 150.0


@pytest.fixture(scope="module")
def lan() -> Iterator[Hosts]:
    why = unavailable()
    if why is not None:
        pytest.skip(f"network namespaces unavailable here: {why}")
    before = namespaces()
    with Hosts(ADDRESSES) as hosts:
        yield hosts
    left = namespaces() - before
    assert not left, f"namespaces left behind: {sorted(left)}"


@pytest.fixture
def net(lan: Hosts) -> Iterator[Hosts]:
    """The module's hosts, with every process started by the test killed afterwards."""
    try:
        yield lan
    finally:
        lan.kill_all()
        lan.procs.clear()


def fresh_ports(k: int = 2) -> list[int]:
    return random.sample(range(20000, 32000), k)


def hosts_toml(tmp_path: Path, extra: dict[str, str] | None = None,
               ports: list[int] | None = None) -> Path:
    """HOSTS.toml for a, b, c with fresh ports (or ``ports``: router and client port;
    ``extra``: more lines per host)."""
    rp, cp = ports or fresh_ports()
    lines = ['world = "a"', f"router_port = {rp}", f"client_port = {cp}"]
    for name, addr in ADDRESSES.items():
        lines += ["[[hosts]]", f'name = "{name}"', f'address = "{addr}"']
        lines += {"a": [], "b": ["agents = [1, 2, 3, 4]"], "c": ["agents = 5"]}[name]
        lines += [(extra or {}).get(name, "")]
    path = tmp_path / "hosts.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def deploy(tmp_path: Path, run_id: str, *args: str, extra: dict[str, str] | None = None,
           ports: list[int] | None = None, scenario: Path = SCENARIO) -> Path:
    out = tmp_path / "bundles"
    hosts = hosts_toml(tmp_path, extra, ports)
    subprocess.run([*CLI, "deploy", str(scenario), "--hosts", str(hosts),
                    "--out", str(out), "--run-id", run_id, *args],
                   check=True, cwd=ROOT, capture_output=True, timeout=60)
    return out


def start(net: Hosts, out: Path, host: str) -> subprocess.Popen[bytes]:
    env = dict(os.environ, DS=f"{sys.executable} -m driftswarm", PYTHONUNBUFFERED="1")
    return net.start(host, ["sh", str(out / host / "start.sh")], log=out / f"{host}.log",
                     env=env)


def wait_all(procs: dict[str, subprocess.Popen[bytes]], out: Path) -> dict[str, int]:
    deadline = time.monotonic() + RUN_TIMEOUT_S
    codes = {}
    for host, p in procs.items():
        try:
            codes[host] = p.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            logs = {h: (out / f"{h}.log").read_text()[-2000:] for h in procs}
            pytest.fail(f"host {host} still running after {RUN_TIMEOUT_S:g} s; logs: {logs}")
    return codes


def test_three_hosts_lockstep_is_bit_identical_to_one_host(net: Hosts, tmp_path: Path) -> None:
    from driftswarm import load_run

    run_id = fresh_run_id("netns")
    out = deploy(tmp_path, run_id, "--duration", "5")
    procs = {h: start(net, out, h) for h in ("a", "b", "c")}
    codes = wait_all(procs, out)
    assert codes == {"a": 0, "b": 0, "c": 0}, {h: (out / f"{h}.log").read_text()[-1500:]
                                               for h in procs}
    single = tmp_path / "single"
    ran = subprocess.run([*CLI, "run", str(SCENARIO), "--duration", "5", "--run-id", run_id,
                          "--out", str(single)], cwd=ROOT, capture_output=True, text=True,
                         timeout=RUN_TIMEOUT_S)
    assert ran.returncode == 0, ran.stderr[-3000:]
    many, one = load_run(out / "a" / "runs" / run_id), load_run(single / run_id)
    assert many.positions.shape == one.positions.shape == (501, 9, 2)
    assert one.meta["dead_agent_ticks"] == 0, ran.stderr[-3000:]
    assert np.array_equal(many.positions, one.positions)  # bit-identical
    assert many.meta["malformed"]["total"] == 0
    assert sorted(many.commands) == list(range(1, 10))
    # nothing but the bundles' own processes: no namespace process outlives its host
    for h in ("a", "b", "c"):
        assert procs[h].poll() is not None
    # analyze works on another host given the run directory (copied there from a's bundle)
    copy = out / "b" / "runs" / run_id
    shutil.copytree(out / "a" / "runs" / run_id, copy)
    there = subprocess.run(["ip", "netns", "exec", net.ns["b"], *CLI, "analyze", str(copy),
                            "--json"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    here = subprocess.run([*CLI, "analyze", str(single / run_id), "--json"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert there.returncode == here.returncode == 0, there.stderr + here.stderr
    a, b = json.loads(there.stdout), json.loads(here.stdout)
    for key in ("velocity", "relative_positions", "shape_error", "convergence_rate"):
        assert a[key] == b[key], key  # bit-identical runs, the same numbers


def _probe(net: Hosts, host: str, *args: str, log: Path) -> subprocess.Popen[bytes]:
    return net.start(host, [sys.executable, "-m", "tests.zprobe", *args], log=log, cwd=ROOT)


class Sub:
    """``tests.zprobe sub`` inside a namespace, with a pipe to ask for its counts."""

    def __init__(self, net: Hosts, host: str, config: Path, key: str, *more: str) -> None:
        self.proc = subprocess.Popen(
            ["ip", "netns", "exec", net.ns[host], sys.executable, "-m", "tests.zprobe", "sub",
             str(config), key, *more], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True, process_group=0)
        net.procs.append(self.proc)  # type: ignore[arg-type]
        assert self.proc.stdout is not None and self.proc.stdin is not None
        self.out, self.inp = self.proc.stdout, self.proc.stdin
        assert self.out.readline().strip() == "ready"

    def counts(self) -> dict[str, Any]:
        self.inp.write("count\n")
        self.inp.flush()
        result: dict[str, Any] = json.loads(self.out.readline())
        return result


def test_a_router_with_a_certificate_from_another_ca_is_refused(net: Hosts, tmp_path: Path
                                                                 ) -> None:
    """Host b's router replaced by one whose certificate has the right name (``b``) but
    comes from another CA, carrying agent 1's real credentials: nothing it sends reaches
    host a. The real router b, started next with the same client, delivers."""
    from driftswarm.deploy.certs import Authority

    run_id = fresh_run_id("ca")
    out = deploy(tmp_path, run_id)
    a, b = out / "a", out / "b"
    net.start("a", [*CLI, "router", "--zenoh-config", "secrets/router.json5"],
              log=tmp_path / "router-a.log", cwd=a)
    key = f"driftswarm/{run_id}/agent/1/cmd"
    sub = Sub(net, "a", a / "secrets" / "world.json5", key)  # may receive agent commands
    # the rogue: same bundle, same name, certificate from another CA
    rogue = tmp_path / "rogue"
    subprocess.run(["cp", "-r", str(b), str(rogue)], check=True)
    other = Authority("another CA").write_host(rogue / "tls", "b", (ADDRESSES["b"],))
    assert other.ca == rogue / "tls" / "ca.pem"
    rogue_router = net.start("b", [*CLI, "router", "--zenoh-config", "secrets/router.json5"],
                             log=tmp_path / "router-rogue.log", cwd=rogue)
    pub = _probe(net, "b", "pub", str(rogue / "secrets" / "agent-1.json5"), key, "300", "rogue",
                 log=tmp_path / "pub-rogue.log")
    assert pub.wait(timeout=60) == 0 and "sent 300" in (tmp_path / "pub-rogue.log").read_text()
    os.killpg(rogue_router.pid, signal.SIGKILL)
    rogue_router.wait(timeout=10)
    net.start("b", [*CLI, "router", "--zenoh-config", "secrets/router.json5"],
              log=tmp_path / "router-b.log", cwd=b)
    pub = _probe(net, "b", "pub", str(b / "secrets" / "agent-1.json5"), key, "300", "real",
                 log=tmp_path / "pub-real.log")
    assert pub.wait(timeout=60) == 0
    deadline = time.monotonic() + 20
    while sub.counts().get("real", 0) == 0 and time.monotonic() < deadline:
        time.sleep(0.2)
    seen = sub.counts()
    assert seen.get("real", 0) > 0, "the real router b delivered nothing: no control"
    assert "rogue" not in seen, seen  # 0 of 300 from the router with the wrong CA


CUT_RUN = 18.0
"""The cut-link run's duration (s): the 5 s cut from about 3 s, then the agents' return and
two injects, with room on a loaded machine."""


def test_a_cut_link_is_an_outage_segment_and_the_run_goes_on(net: Hosts, tmp_path: Path
                                                             ) -> None:
    """Realtime: host c's link goes down for 5 s, then comes back. The world marks agents
    5-9 lost and applies the missing-command policy, they come back; then the operator's
    tool injects into agent 7 on host c and host b's tool may not; host c's viewer
    records what reaches it, every host ends with exit 0, the recording has every tick,
    and ``analyze`` shows the outage as a segment."""
    from driftswarm import load_run

    run_id = fresh_run_id("cut")
    out = deploy(tmp_path, run_id, "--mode", "realtime", "--duration", str(CUT_RUN))
    procs = {h: start(net, out, h) for h in ("a", "b", "c")}
    # host c's tool bundle watches the run live (read-only viewer identity), into a .rrd
    viz = json.loads((out / "c" / "bundle.json").read_text())["tool"]["viz"]
    viewer = net.start("c", [*CLI, *viz[1:], "--rrd", str(out / "c-view.rrd")],
                       log=out / "viz.log", cwd=out / "c")
    states = f"driftswarm/{run_id}/world/state"
    sub = Sub(net, "a", out / "a" / "secrets" / "viewer-a.json5", states, "bykey")
    deadline = time.monotonic() + 90
    while sub.counts().get(states, 0) < 300:  # 3 s of the run at 100 Hz
        assert time.monotonic() < deadline, "the run did not start"
        assert all(p.poll() is None for p in procs.values())
        time.sleep(0.2)
    net.link("c", up=False)
    time.sleep(5.0)  # the outage itself
    net.link("c", up=True)
    # then the operator's tool bundle (the world host's) reaches agent 7 on host c again,
    # through both routers (inject asks until the route is back); host b's tool may inject
    # only into host b's own agents: refused at once, as a permission problem
    tool = json.loads((out / "a" / "bundle.json").read_text())["tool"]["inject"]
    inj = net.start("a", [*CLI, *tool[1:], "--agent", "7", "--kind", "scale", "--value", "1",
                          "--for", "1", "--timeout", "10"], log=out / "inject.log",
                    cwd=out / "a")
    tool = json.loads((out / "b" / "bundle.json").read_text())["tool"]["inject"]
    inj_b = net.start("b", [*CLI, *tool[1:], "--agent", "7", "--kind", "scale", "--value", "1",
                            "--for", "1", "--timeout", "5"], log=out / "inject-b.log",
                      cwd=out / "b")
    assert inj.wait(timeout=60) == 0, (out / "inject.log").read_text()
    refused = (inj_b.wait(timeout=60), (out / "inject-b.log").read_text())
    assert refused[0] == 2 and "permission: tool-b may inject only" in refused[1], refused
    codes = wait_all(procs, out)
    logs = {h: (out / f"{h}.log").read_text()[-1500:] for h in procs}
    assert codes == {"a": 0, "b": 0, "c": 0}, logs
    assert viewer.wait(timeout=60) == 0, (out / "viz.log").read_text()[-1500:]
    from tests.test_viz import rrd_entities

    seen = rrd_entities(out / "c-view.rrd")["/swarm/agents"]
    # the run as seen from c (a viewer starts late and misses the cut: a few dozen steps)
    assert sum(1 for r in seen if r.get("Points2D:positions")) > 10
    run = load_run(out / "a" / "runs" / run_id)
    assert np.all(np.diff(run.ticks) == 1) and run.t[-1] == pytest.approx(CUT_RUN), "lost ticks"
    events = [(e.kind, e.data.get("agent")) for e in run.events]
    for aid in range(5, 10):  # lost while the link was down (token or commands), back after
        assert ("lost", aid) in events or ("left", aid) in events, events
        assert ("found", aid) in events or ("rejoined", aid) in events, events
    for aid in range(1, 5):
        assert ("lost", aid) not in events and ("left", aid) not in events, events
    res = subprocess.run([*CLI, "analyze", str(out / "a" / "runs" / run_id), "--json"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    segs = [s["predicted"] for s in json.loads(res.stdout)["segments"]]

    def out_of_touch(seg: dict[str, Any]) -> set[int]:
        frozen = {int(m) for f in seg["faults"] for m in re.findall(r"agent (\d+): freeze", f)}
        return set(seg["dead"]) | frozen

    outage = [s for s in segs if out_of_touch(s) & set(range(5, 10))]
    assert any(out_of_touch(s) >= set(range(5, 10)) for s in outage), segs
    t_on, t_off = min(s["start"] for s in outage), max(s["end"] for s in outage)
    # lost once silent for the command timeout, back once heard from: the 5 s cut less it
    timeout = run.scenario.run.command_timeout
    assert 5.0 - timeout - 0.5 < t_off - t_on < 12.0, segs
    for aid in range(5, 10):  # and nothing arrived from behind the cut link meanwhile
        gap = float(np.max(np.diff(run.commands[aid].t)))
        assert 4.5 < gap < 12.0 and t_on < t_off, (aid, gap)
    assert all(not out_of_touch(s) & set(range(1, 5)) for s in segs), segs


def test_crashed_agents_are_restarted_on_their_own_hosts(net: Hosts, tmp_path: Path) -> None:
    """Realtime: agent 2 (hosted with 1-4 in one process on b) and agent 7 (a process of
    its own on c) crash at t = 2 s with ``restart_after = 3``. Each host's restarter
    (its start.sh runs one) starts its own agent again, alone, and both rejoin; the run
    ends with exit 0 everywhere and its last segment has no dead agent."""
    from driftswarm import load_run

    faults = "".join(f'\n[[faults]]\nagent = {a}\nkind = "crash"\nat = 2.0\nrestart_after = 3.0\n'
                     for a in (2, 7))
    scen = tmp_path / "crashes.toml"
    scen.write_text(SCENARIO.read_text() + faults)
    run_id = fresh_run_id("restart")
    out = deploy(tmp_path, run_id, "--mode", "realtime", "--duration", "14",
                 extra={"b": "agents_per_process = 4"}, scenario=scen)
    procs = {h: start(net, out, h) for h in ("a", "b", "c")}
    codes = wait_all(procs, out)
    logs = {h: (out / f"{h}.log").read_text() for h in procs}
    assert codes == {"a": 0, "b": 0, "c": 0}, {h: t[-1500:] for h, t in logs.items()}
    assert "restarter: restarting agent 2" in logs["b"], logs["b"][-1500:]
    assert "restarter: restarting agent 7" in logs["c"], logs["c"][-1500:]
    assert "restarting agent 7" not in logs["b"] and "restarting agent 2" not in logs["c"]
    run = load_run(out / "a" / "runs" / run_id)
    assert np.all(np.diff(run.ticks) == 1) and run.t[-1] == pytest.approx(14.0), "lost ticks"
    events = [(e.kind, e.data.get("agent")) for e in run.events]
    for aid in (2, 7):
        assert ("left", aid) in events and ("rejoined", aid) in events, "\n".join(
            [repr(events), *(f"--- {h}.log\n{t[-4000:]}" for h, t in logs.items())])
        t = run.commands[aid].t
        assert t.min() < 2.0 and t.max() > 13.0, (aid, t.min(), t.max())  # back after
        assert np.max(np.diff(np.sort(t))) > 2.5, aid  # and silent while it was down
    assert not [e for e in events if e[1] in (1, 3, 4, 5, 6, 8, 9) and e[0] == "left"], events
    res = subprocess.run([*CLI, "analyze", str(out / "a" / "runs" / run_id), "--json"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    segs = json.loads(res.stdout)["segments"]
    assert any(set(s["predicted"]["dead"]) == {2, 7} for s in segs), segs
    assert segs[-1]["predicted"]["dead"] == [], segs[-1]


SPEED = 2.0
"""The delay runs' realtime speed: a wall delay d is a simulated delay SPEED * d."""


@pytest.mark.parametrize("one_way", [0.01, 0.3])
def test_a_slow_link_below_and_above_the_delay_margin(net: Hosts, tmp_path: Path,
                                                      one_way: float) -> None:
    """Realtime, every agent behind a ``delay-proxy``: the loop's delay is about twice the
    proxy's (state out, command back). Below ``predict``'s ``delay_margin`` the shape
    error decays; above it, it grows. ``one_way`` is in simulated seconds (the proxy
    holds ``one_way / SPEED`` wall seconds; the run goes at ``SPEED``)."""
    from driftswarm import load_run
    from driftswarm.theory.fit import shape_error
    from driftswarm.theory.predict import predict

    pred = predict(load_scenario_file())
    margin = pred.delay_margin
    assert margin is not None and 2 * 0.01 + 0.05 < margin < 2 * 0.3
    router, client, proxy = fresh_ports(3)
    world = ADDRESSES["a"]
    via = {h: f'connect = ["tls/{world}:{proxy}"]' for h in ("b", "c")}
    run_id = fresh_run_id("delay")
    out = deploy(tmp_path, run_id, "--mode", "realtime", "--speed", repr(SPEED), "--duration",
                 "20", extra=via, ports=[router, client])
    net.start("a", [*CLI, "delay-proxy", "--listen", f"{world}:{proxy}", "--to",
                    f"{world}:{router}", "--delay", repr(one_way / SPEED)],
              log=out / "proxy.log", cwd=ROOT)
    procs = {h: start(net, out, h) for h in ("a", "b", "c")}
    codes = wait_all(procs, out)
    assert codes == {"a": 0, "b": 0, "c": 0}, {h: (out / f"{h}.log").read_text()[-1500:]
                                               for h in procs}
    run = load_run(out / "a" / "runs" / run_id)
    tails, heads = run.scenario.edge_arrays()
    err = shape_error(run.positions, tails, heads, pred.relative_positions)
    np.savez(tmp_path / "shape_error.npz", t=run.t, err=err, one_way=one_way, margin=margin)
    early = float(err[(run.t >= 2.0) & (run.t <= 4.0)].mean())
    late = float(err[run.t >= 18.0].mean())
    print(f"one-way delay {one_way} s (margin {margin:.3f} s): error {early:.3g} -> {late:.3g}")
    if 2 * one_way < margin:
        assert late < 0.3 * early, (early, late)  # about exp(-0.16 * 15) = 0.09
    else:
        assert late > 10 * early, (early, late)


def load_scenario_file() -> Any:
    from driftswarm.schema.scenario import load_scenario

    return load_scenario(SCENARIO)
