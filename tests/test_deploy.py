"""``HOSTS.toml``, ``driftswarm deploy`` bundles, their certificates and policies, and the
delay proxy: everything of a multi-host deployment that needs no network namespace."""

from __future__ import annotations

import asyncio
import json
import stat
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest

from driftswarm.deploy.bundle import commands, plan_deployment, start_script, write_bundles
from driftswarm.deploy.hosts import parse_hosts
from driftswarm.schema.scenario import ScenarioError, load_scenario
from tests.procs import CLI, ROOT

SCEN = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")


def three(**extra: Any) -> dict[str, Any]:
    doc: dict[str, Any] = {"world": "a", "hosts": [
        {"name": "a", "address": "10.0.0.1"},
        {"name": "b", "address": "10.0.0.2", "agents": [1, 2, 3, 4]},
        {"name": "c", "address": "10.0.0.3", "agents": 5}]}
    doc.update(extra)
    return doc


def test_hosts_counts_take_the_next_free_ids_in_scenario_order() -> None:
    hosts = parse_hosts(three(), SCEN)
    assert [h.agents for h in hosts.hosts] == [(), (1, 2, 3, 4), (5, 6, 7, 8, 9)]
    assert hosts.world.name == "a" and hosts.host_of(7).name == "c"
    doc = three()
    doc["hosts"][2]["agents_per_process"] = 2
    assert parse_hosts(doc, SCEN).hosts[2].groups == [[5, 6], [7, 8], [9]]


@pytest.mark.parametrize(("change", "field", "says"), [
    (lambda d: d.pop("world"), "world", "must name the host"),
    (lambda d: d["hosts"][1]["agents"].append(5), "hosts[2].agents",
     "only 4 are not hosted elsewhere"),
    (lambda d: d["hosts"][1]["agents"].append(42), "hosts[1].agents[4]", "not an agent id"),
    (lambda d: d["hosts"][2].update(agents=3), "hosts", "2 agents are hosted nowhere (ids 8-9)"),
    (lambda d: d["hosts"][2].update(name="b"), "hosts[2].name", "listed twice"),
    (lambda d: d["hosts"][0].update(address="not an address!"), "hosts[0].address",
     "neither an IP address"),
    (lambda d: d.update(router_port=70000), "router_port", "1-65535"),
    (lambda d: d["hosts"][0].update(agnets=[1]), "hosts[0].agnets", "did you mean 'agents'"),
])
def test_hosts_file_errors_name_the_field_and_the_fix(change: Any, field: str, says: str
                                                      ) -> None:
    doc = three()
    change(doc)
    with pytest.raises(ScenarioError) as err:
        parse_hosts(doc, SCEN, "H.toml")
    assert err.value.path == "H.toml" and err.value.field == field, str(err.value)
    assert says in err.value.message


def test_deploy_cli_bad_hosts_file_is_one_line_and_exit_2(tmp_path: Path) -> None:
    bad = tmp_path / "hosts.toml"
    bad.write_text('world = "z"\n[[hosts]]\nname = "a"\naddress = "10.0.0.1"\nagents = 9\n')
    res = subprocess.run([*CLI, "deploy", str(ROOT / "scenarios" / "paper_tree9.toml"),
                          "--hosts", str(bad), "--out", str(tmp_path / "o")], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and f"{bad}: world:" in res.stderr, res.stderr
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def bundles(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    out = tmp_path_factory.mktemp("bundles")
    dep = plan_deployment(SCEN, parse_hosts(three(), SCEN), "t-deploy", "lockstep", 1.0, 5.0)
    write_bundles(dep, out)
    return dep, out


def test_bundle_secrets_are_private_and_never_on_a_command_line(bundles: tuple[Any, Path]
                                                                 ) -> None:
    dep, out = bundles
    for host in ("a", "b", "c"):
        d = out / host
        assert stat.S_IMODE((d / "secrets").stat().st_mode) == 0o700
        for f in [*(d / "secrets").iterdir(), d / "tls" / f"{host}.key"]:
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
        script = (d / "start.sh").read_text()
        for ident in dep.identities[host]:
            assert ident.password not in script
            assert ident.password not in (d / "bundle.json").read_text()
            conf = json.loads((d / "secrets" / f"{ident.name}.json5").read_text())
            assert conf["transport"]["auth"]["usrpwd"] == {"user": ident.name,
                                                           "password": ident.password}
    users = (out / "a" / "secrets" / "users.txt").read_text().split()
    assert {u.split(":")[0] for u in users} == {"world", "viewer-a", "tool-a", "router-b",
                                                "router-c"}


def test_bundle_commands_are_the_launchers(bundles: tuple[Any, Path]) -> None:
    """Each agent is started with the launcher's options (scenario, run id, mode, speed,
    ids, client mode) plus its own credentials file."""
    from driftswarm.deploy.launch_plan import LaunchConfig, plan_run

    dep, _ = bundles
    plan = plan_run(LaunchConfig(scenario=SCEN, run_id="t-deploy", mode="lockstep"))
    launcher = plan.agent_argv([5])
    mine = commands(dep, dep.hosts.hosts[2])["agent-5"]
    opts = launcher[launcher.index("agent"):]
    for flag in ("--run-id", "--mode", "--speed", "--id", "--zenoh-mode"):
        assert mine[mine.index(flag) + 1] == opts[opts.index(flag) + 1], flag
    assert mine[mine.index("--zenoh-config") + 1] == "secrets/agent-5.json5"


def test_a_hosts_restarter_starts_a_crashed_agent_alone_as_its_process_started_it(
        tmp_path: Path) -> None:
    """``restarter`` restarts agent 6 of the process hosting 5-9 with that process's
    command and credentials and ``--id 6`` only; start.sh runs it, stops it before the
    router, and a host without agents has none."""
    from driftswarm.deploy.restarter import restart_commands

    doc = three()
    doc["hosts"][2]["agents_per_process"] = 5
    dep = plan_deployment(SCEN, parse_hosts(doc, SCEN), "t-restart", "realtime", 1.0, 5.0)
    c = dep.hosts.hosts[2]
    cmds = commands(dep, c)
    group = cmds["agent-5"]
    assert [group[i + 1] for i, a in enumerate(group) if a == "--id"] == ["5", "6", "7", "8", "9"]
    again = restart_commands({k: ["driftswarm", *v] for k, v in cmds.items()})
    assert sorted(again) == [5, 6, 7, 8, 9]
    six = again[6]
    assert [six[i + 1] for i, a in enumerate(six) if a == "--id"] == ["6"]
    def without_ids(argv: list[str]) -> list[str]:
        return [a for i, a in enumerate(argv) if a != "--id" and argv[i - 1] != "--id"]

    assert without_ids(six) == without_ids(group) and six.index("--id") == group.index("--id")
    assert six[six.index("--zenoh-config") + 1] == "secrets/agent-5.json5"
    r = cmds["restarter"]
    assert r[:3] == ["restarter", "--bundle", "bundle.json"]
    assert r[r.index("--zenoh-config") + 1] == "secrets/restarter-c.json5"
    assert "restarter" not in commands(dep, dep.hosts.hosts[0])  # a: the world only
    script = start_script(dep, c).splitlines()
    at = {name: next(i for i, ln in enumerate(script) if ln.startswith(f"$DS {name} "))
          for name in ("router", "agent", "restarter")}
    assert at["router"] < at["agent"] < at["restarter"]
    assert script.index('kill "$router" 2>/dev/null') > next(
        i for i, ln in enumerate(script) if 'kill "$restarter"' in ln and "wait" in ln)
    # what it runs is what restart_commands derives from the bundle it is given
    write_bundles(dep, tmp_path)
    bundle = json.loads((tmp_path / "c" / "bundle.json").read_text())
    assert restart_commands(bundle["commands"]) == again
    assert "restarter-c" in bundle["identities"]


def rules(policy: dict[str, Any], subject: str, flow: str, message: str) -> set[str]:
    out: set[str] = set()
    mine = next(p for p in policy["policies"] if subject in p["subjects"])["rules"]
    for r in policy["rules"]:
        if r["id"] in mine and flow in r["flows"] and message in r["messages"]:
            out |= set(r["key_exprs"])
    return out


def test_no_host_can_speak_for_an_identity_it_does_not_run(bundles: tuple[Any, Path]) -> None:
    _, out = bundles
    p = "driftswarm/t-deploy"
    pa = json.loads((out / "a" / "secrets" / "router.json5").read_text())["access_control"]
    pb = json.loads((out / "b" / "secrets" / "router.json5").read_text())["access_control"]
    assert pa["default_permission"] == pb["default_permission"] == "deny"
    subj = {s["id"]: s for s in pa["subjects"]}
    assert subj["router-b"] == {"id": "router-b", "cert_common_names": ["b"]}
    # at a: host b's link may put agents 1-4's commands, not 5's, and no world key
    from_b = rules(pa, "router-b", "ingress", "put")
    assert {f"{p}/agent/{i}/cmd" for i in range(1, 5)} <= from_b
    assert not any("/agent/5/" in k or "/world/" in k for k in from_b), from_b
    # at b: the world host's link carries the world and c's agents, never b's own
    from_a = rules(pb, "router-a", "ingress", "put")
    assert f"{p}/world/state" in from_a and f"{p}/agent/5/cmd" in from_a
    assert not any(f"/agent/{i}/" in k for i in range(1, 5) for k in from_a), from_a
    # b's agent processes only under their own keys
    assert rules(pb, "agent-3", "ingress", "put") == {f"{p}/agent/3/cmd", f"{p}/agent/3/events"}
    # b's restarter reads the world's events and does nothing else
    assert rules(pb, "restarter-b", "egress", "put") == {f"{p}/world/events"}
    assert rules(pb, "restarter-b", "ingress", "put") == set()
    assert rules(pb, "restarter-b", "ingress", "query") == set()
    assert f"{p}/world/events" in rules(pa, "router-b", "egress", "put")


def test_certificates_chain_to_their_own_ca_only(tmp_path: Path) -> None:
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    from driftswarm.deploy.certs import Authority

    ca, other = Authority("one"), Authority("two")
    files = ca.write_host(tmp_path, "b", ("10.0.0.2",))
    cert = x509.load_pem_x509_certificate(files.cert.read_bytes())
    root = x509.load_pem_x509_certificate(files.ca.read_bytes())
    cert.verify_directly_issued_by(root)
    with pytest.raises(ValueError):  # issuer name differs
        cert.verify_directly_issued_by(x509.load_pem_x509_certificate(other.ca_pem()))
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "b"
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == ["10.0.0.2"]


@pytest.mark.slow
def test_delay_proxy_holds_each_direction_for_the_delay() -> None:
    from driftswarm.deploy.delay import serve
    from driftswarm.deploy.launch_plan import free_port

    delay = 0.15

    async def scenario() -> list[float]:
        async def echo(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            while data := await r.read(100):
                w.write(data)
                await w.drain()

        up, front = free_port(), free_port()
        server = await asyncio.start_server(echo, "127.0.0.1", up)
        stop = asyncio.Event()
        task = asyncio.create_task(serve(("127.0.0.1", front), ("127.0.0.1", up), delay, stop))
        for _ in range(100):
            try:
                r, w = await asyncio.open_connection("127.0.0.1", front)
                break
            except OSError:
                await asyncio.sleep(0.02)
        rtts = []
        for i in range(3):
            t0 = time.monotonic()
            w.write(b"ping%d" % i)
            await w.drain()
            assert await r.readexactly(5) == b"ping%d" % i
            rtts.append(time.monotonic() - t0)
        w.close()
        stop.set()
        await task
        server.close()
        return rtts

    rtts = asyncio.run(scenario())
    assert all(2 * delay <= x < 2 * delay + 0.5 for x in rtts), rtts


@pytest.mark.slow
def test_delay_proxy_closes_both_sides_when_one_goes_even_if_the_other_is_not_reading() -> None:
    """The far end sends 16 MB and is gone; the client reads nothing for 2 s. By then the
    proxy has closed the client's side too (after the delay and its grace), dropping
    what was still queued, instead of holding the connection until the client drains
    all of it: so a Zenoh peer behind the proxy sees its link to a vanished router end."""
    import socket

    from driftswarm.deploy.delay import CLOSE_GRACE_S, serve
    from driftswarm.deploy.launch_plan import free_port

    delay, total = 0.05, 16 << 20
    assert delay + CLOSE_GRACE_S < 2.0

    async def scenario() -> tuple[int, bool]:
        async def flood(r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
            w.write(b"x" * total)
            await w.drain()
            w.close()

        up, front = free_port(), free_port()
        server = await asyncio.start_server(flood, "127.0.0.1", up)
        stop = asyncio.Event()
        task = asyncio.create_task(serve(("127.0.0.1", front), ("127.0.0.1", up), delay, stop))
        sock = socket.socket()
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        for _ in range(100):
            try:
                sock.connect(("127.0.0.1", front))
                break
            except OSError:
                await asyncio.sleep(0.02)
        await asyncio.sleep(2.0)  # not reading
        sock.settimeout(0.5)
        got, ended = 0, False
        try:
            while data := sock.recv(1 << 16):
                got += len(data)
            ended = True
        except ConnectionResetError:
            ended = True
        except TimeoutError:
            ended = False  # still open: the proxy is still draining
        sock.close()
        stop.set()
        await task
        server.close()
        return got, ended

    got, ended = asyncio.run(scenario())
    assert ended and got < total // 2, (got, ended)
