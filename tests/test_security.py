"""``driftswarm run`` is secure by default, end to end: an attacker holding another
process's credentials changes nothing in a lockstep run, and ``--insecure`` still runs.

One insecure run is the reference; one secure run of the same scenario is attacked
while it runs, from the run's own credential files (``<run>/secrets``): agent 3's
identity forges agent 5's commands, the world's state and a stop, and junk; the tool
identity publishes commands and injects. A subscriber with the viewer's identity
(it may read every key of the run) counts what got through, the recording is searched
for it, and the attacked trajectory must equal the reference bit for bit.
"""

from __future__ import annotations

import itertools
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from driftswarm.deploy.access import client_config, config_path, plan_access, write_run_secrets
from driftswarm.deploy.launch_plan import free_port
from driftswarm.runtime.run_data import Samples, load_run
from driftswarm.schema.codec import decode, encode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Ack, Command, Control, Event, Inject, State, WireError
from tests.procs import CLI, ProcessGroup, fresh_run_id, run_cli, wait_for

pytestmark = pytest.mark.multiprocess
SCENARIO = """
name = "sec-pair"
dim = 2
[[agents]]
id = 3
reference = [10.0, 0.0]
[[agents]]
id = 5
reference = [0.0, 0.0]
sensor = { scale = 1.2 }
[[edges]]
tail = 3
head = 5
[run]
dt = 0.01
duration = 15.0
seed = 4
initial_spread = 1.0
"""
FORGED_TICK = 10**9
FORGED_SEQ = 10**9


def _session(path: Path) -> Any:
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    conf.insert_json5("connect/timeout_ms", "30000")
    return zenoh.open(conf)


class Observer:
    """The viewer's identity: counts genuine states and anything forged that arrives."""

    def __init__(self, keys: Keys) -> None:
        self.keys = keys
        self.tick = -1
        self.forged: dict[str, int] = {}
        self.probes = 0
        self.junk = 0

    def __call__(self, sample: Any) -> None:
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        k = self.keys
        try:
            if key == k.world_state:
                st = decode(data, k.run, State)
                if st.tick >= FORGED_TICK:
                    self._count("state")
                else:
                    self.tick = max(self.tick, st.tick)
            elif key == k.world_control:
                if decode(data, k.run, Control).reason == "forged":
                    self._count("stop")
            elif key.endswith("/cmd"):
                if decode(data, k.run, Command).seq >= FORGED_SEQ:
                    self._count(key)
            elif key == k.agent_events(3) and decode(data, k.run, Event).kind == "probe":
                self.probes += 1
            elif "/agent/" not in key and "/world/" not in key:
                self.junk += 1
        except WireError:
            self._count(f"malformed {key}")

    def _count(self, what: str) -> None:
        self.forged[what] = self.forged.get(what, 0) + 1


def test_an_attacker_with_run_credentials_changes_nothing(
        tmp_path: Path, scenario_file: Any, procs: ProcessGroup) -> None:
    import zenoh

    # 30 s (3,000 ticks, about 3 s of lockstep loop here): the attack below must be over while
    # the loop runs; with 15 s, one CI run's loop ended first (its probes never arrived)
    scen = scenario_file(SCENARIO.replace("duration = 15.0", "duration = 30.0"))
    ref = fresh_run_id("insecure")
    res = run_cli(["run", str(scen), "--insecure", "--run-id", ref, "--out", str(tmp_path)],
                  ref, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "warning: --insecure" in res.stderr
    assert not (tmp_path / ref / "secrets").exists()

    rid = fresh_run_id("attacked")
    run_dir = tmp_path / rid
    keys = Keys(rid)
    launcher = procs([*CLI, "run", str(scen), "--run-id", rid, "--out", str(tmp_path)], rid)
    wait_for(lambda: config_path(run_dir, "tool").exists(), 60, "the run's credentials")
    obs = Observer(keys)
    with _session(config_path(run_dir, "viewer")) as viewer, \
            _session(config_path(run_dir, "agent-3")) as a3, \
            _session(config_path(run_dir, "tool")) as tool:
        viewer.declare_subscriber(keys.everything, obs)
        wait_for(lambda: obs.tick >= 1, 60, "the lockstep loop to start")
        u = np.array([50.0, -50.0])
        # BLOCK: under load a DROP put may be discarded in the attacker's own queue; every
        # forged message must reach the router (to be refused there), every probe arrive
        block = zenoh.CongestionControl.BLOCK
        for i in range(1000):  # agent 3's identity on agent 5's command key
            a3.put(keys.agent_cmd(5), encode(Command(rid, 5, obs.tick, 0.0, u, 0.0,
                                                     FORGED_SEQ + i)), congestion_control=block)
        for i in range(10):
            a3.put(keys.world_state, encode(State(rid, FORGED_TICK + i, 1e7, (3, 5),
                                                  np.zeros((2, 2)))), congestion_control=block)
            a3.put(keys.world_control, encode(Control(rid, "stop", 0.0, "forged")),
                   congestion_control=block)
            a3.put(f"{keys.prefix}/junk/{i}", b"x" * 1024, congestion_control=block)
            a3.put(f"elsewhere/junk/{i}", b"x" * 1024, congestion_control=block)
            tool.put(keys.agent_cmd(3), encode(Command(rid, 3, obs.tick, 0.0, u, 0.0,
                                                       FORGED_SEQ + i)), congestion_control=block)
        for i in range(10):  # allowed to agent 3, last on its link: a barrier
            a3.put(keys.agent_events(3), encode(Event(rid, "agent/3", "probe", 0.0, str(i))),
                   congestion_control=block)
        replies = tool.get(keys.agent_inject(3), timeout=10.0, payload=encode(
            Inject(rid, 0.0, {"kind": "scale", "value": 1.1, "at": 1000.0})))
        acks = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
        try:
            wait_for(lambda: obs.probes == 10, 30, "agent 3's probe events")
        except AssertionError as e:  # say whether the run had already ended
            raise AssertionError(f"{e}: {obs.probes} probes, last tick {obs.tick}, "
                                 f"launcher exit {launcher.poll()}, acks {acks}") from None
        tick_after = obs.tick
        # the attack was over while the loop still ran (else the run was too short)
        wait_for(lambda: obs.tick > tick_after, 30, "a state after the attack")
        # no credentials, or agent 3's name with a wrong password: refused by this router
        a3_conf = json.loads(config_path(run_dir, "agent-3").read_text())
        wrong = {**a3_conf, "transport": {"auth": {"usrpwd": {"user": "agent-3",
                                                              "password": "wrong"}}}}
        for conf in (client_config(a3_conf["connect"]["endpoints"], None), wrong):
            c = zenoh.Config.from_json5(json.dumps(conf))
            c.insert_json5("connect/timeout_ms", "500")
            with pytest.raises(zenoh.ZError):
                zenoh.open(c).close()
        _, err = launcher.communicate(timeout=120)
    assert launcher.returncode == 0, err[-2000:]
    assert "--insecure" not in err
    # the tool may inject: its request reached agent 3, which refused what starts after
    # the run's end (t = 1000 s), and said so
    assert len(acks) == 1 and decode(acks[0], rid, Ack).text.startswith(
        "fault.at = 1000 s is after the run's end"), acks
    assert obs.forged == {} and obs.junk == 0, obs.forged  # 0 of 1,000, and of the rest
    procs.stop()

    attacked, reference = load_run(run_dir), load_run(tmp_path / ref)
    assert attacked.meta["exit_reason"] == "completed"
    # nothing forged reached the world (and the refused injection sent it nothing)
    by_key = attacked.meta["malformed"]["by_key"]
    assert by_key == [], by_key
    assert attacked.meta["missing_commands"] == reference.meta["missing_commands"] == 0
    assert len(attacked.t) == len(reference.t) == 3001
    assert np.array_equal(attacked.positions, reference.positions)  # bit-identical
    recorded = list(Samples(run_dir / "run.mcap").records())
    assert all(key.startswith(keys.prefix + "/agent/") or key.startswith(keys.prefix + "/world/")
               for key, *_ in recorded)
    origins = [(key, origin) for key, *_, origin in recorded if origin]
    assert origins == [], origins  # nothing foreign, no junk, nothing dropped
    cmds = [decode(d, rid, Command) for key, d, *_ in recorded if key.endswith("/cmd")]
    assert cmds and max(c.seq for c in cmds) < FORGED_SEQ
    probes = [key for key, d, *_, origin in recorded if key == keys.agent_events(3)
              and not origin and decode(d, rid, Event).kind == "probe"]
    assert len(probes) == 10  # what agent 3 may send is recorded



def test_processes_started_by_hand_with_their_files_alone(
        tmp_path: Path, run_id: str, scenario_file: Any, procs: ProcessGroup) -> None:
    """The files hold everything: endpoints, credentials, the policy. Agents started
    before the world wait for its router (the bounded wait of a --connect)."""
    scen = scenario_file(SCENARIO.replace("duration = 15.0", "duration = 2.0"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tmp_path / run_id
    paths = write_run_secrets(run_dir, plan_access(run_id, [[3], [5]]), ep)
    common = ["--scenario", str(scen), "--run-id", run_id]
    agents = [procs([*CLI, "agent", *common, "--id", str(a), "--zenoh-config",
                     str(paths[f"agent-{a}"])], run_id) for a in (3, 5)]
    world = procs([*CLI, "world", *common, "--out", str(run_dir), "--zenoh-config",
                   str(paths["world"])], run_id)
    for p in (world, *agents):
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err[-2000:]
    run = load_run(run_dir)
    assert len(run.t) == 201 and set(run.commands) == {3, 5}
    assert run.meta["endpoints"] == [ep] and run.meta["malformed"]["total"] == 0


def test_print_commands_starts_a_secure_run_by_hand(
        tmp_path: Path, run_id: str, scenario_file: Any, procs: ProcessGroup) -> None:
    """``run --print-commands`` writes the credentials and prints the command lines; the
    processes started from those lines alone (agents first) make a secure run that
    equals the launcher's own run of the same scenario bit for bit."""
    import shlex
    import subprocess

    scen = scenario_file(SCENARIO.replace("duration = 15.0", "duration = 2.0"))
    res = subprocess.run([*CLI, "run", str(scen), "--print-commands", "--run-id", run_id,
                          "--out", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len(lines) == 3 and " world " in lines[0] and "--insecure" not in res.stdout
    assert (tmp_path / run_id / "secrets" / "world.json5").exists()
    assert not (tmp_path / run_id / "run.mcap").exists()  # nothing started
    started = [procs(shlex.split(line), run_id) for line in (*lines[1:], lines[0])]
    for p in started:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err[-2000:]
        assert "warning" not in err, err[-2000:]  # credentials in place: no insecure warning
    ref = fresh_run_id("launched")
    assert run_cli(["run", str(scen), "--run-id", ref, "--out", str(tmp_path)], ref,
                   timeout=120).returncode == 0
    by_hand, launched = load_run(tmp_path / run_id), load_run(tmp_path / ref)
    assert by_hand.meta["exit_reason"] == "completed" and len(by_hand.t) == 201
    assert np.array_equal(by_hand.positions, launched.positions)


# --- trust the content: every attack of one identity's own keys, on one shared live run --------

ATTACK_SCENARIO = SCENARIO.replace('name = "sec-pair"', 'name = "sec-content"').replace(
    "duration = 15.0", "duration = 80.0")
"""The shared attacked run: 8,000 lockstep ticks (about 9 s on a quiet machine), so that
every attack, the idle connections and the injects happen while it runs, also on a
loaded machine (at 3,000 ticks a loaded run once ended during the junk)."""
IDLE = int(os.environ.get("DRIFTSWARM_TEST_IDLE", "100"))
"""Idle unauthenticated TCP connections held to the run's router while a tool injects
(``DRIFTSWARM_TEST_IDLE=300`` to measure more)."""


def _rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _agent_processes(run_id: str, agent: int) -> int:
    from tests.procs import pids_with

    n = 0
    for pid in pids_with(run_id):
        try:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"agent" in argv and any(a == b"--id" and b == str(agent).encode()
                                    for a, b in itertools.pairwise(argv)):
            n += 1
    return n


class Watch(Observer):
    """The viewer's identity: the state's tick, agent 5's first command it sees (to be
    replayed), and how many samples of each key arrived (the router delivered them: a
    barrier)."""

    def __init__(self, keys: Keys) -> None:
        super().__init__(keys)
        self.arrived: dict[str, int] = {}
        self.captured: bytes | None = None
        self.captured_tick = -1

    def __call__(self, sample: Any) -> None:
        key, data = str(sample.key_expr), sample.payload.to_bytes()
        self.arrived[key] = self.arrived.get(key, 0) + 1
        if key == self.keys.world_state:
            try:
                self.tick = max(self.tick, decode(data, self.keys.run, State).tick)
            except WireError:
                pass
        elif key == self.keys.agent_cmd(5) and self.captured is None:
            try:
                self.captured_tick = decode(data, self.keys.run, Command).tick
                self.captured = data
            except WireError:
                pass


@pytest.fixture(scope="module")
def content_attack(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A clean lockstep run, and one attacked through agent 3's and agent 5's own keys
    with their own credentials (the rows of the issue's table), measured as it runs."""
    import zenoh

    from tests.flood import IdleConnections

    root = tmp_path_factory.mktemp("content")
    scen = root / "s.toml"
    scen.write_text(ATTACK_SCENARIO)
    ref = fresh_run_id("clean")
    res = run_cli(["run", str(scen), "--run-id", ref, "--out", str(root)], ref, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    rid = fresh_run_id("content")
    run_dir, keys = root / rid, Keys(rid)
    seen: dict[str, Any] = {"ref": root / ref, "run": run_dir, "keys": keys}
    block = zenoh.CongestionControl.BLOCK
    with ProcessGroup() as group:
        launcher = group([*CLI, "run", str(scen), "--run-id", rid, "--out", str(root)], rid)
        wait_for(lambda: config_path(run_dir, "tool").exists(), 60, "the run's credentials")
        obs = Watch(keys)
        with _session(config_path(run_dir, "viewer")) as viewer, \
                _session(config_path(run_dir, "agent-3")) as a3, \
                _session(config_path(run_dir, "agent-5")) as a5, \
                _session(config_path(run_dir, "tool")) as tool:
            viewer.declare_subscriber(keys.everything, obs)
            wait_for(lambda: obs.captured is not None and obs.tick >= obs.captured_tick + 5,
                     90, "the loop past the tick whose command is replayed")
            meta = json.loads((run_dir / "meta.json").read_text())
            world_pid = int(meta["processes"]["world"]["pid"])
            seen["rss_before"] = _rss_mib(world_pid)
            ev3 = keys.agent_events(3)

            def put3(key: str, payload: bytes) -> None:
                a3.put(key, payload, congestion_control=block)

            # forged world events and a live freeze of another agent, on its own key
            put3(ev3, encode(Event(rid, "world", "left", 0.5, "agent 5 left", {"agent": 5})))
            put3(ev3, encode(Event(rid, "world", "rejoined", 0.6, "", {"agent": 5})))
            put3(ev3, encode(Event(rid, "agent/3", "fault", 0.5, "freeze 5", {
                "agent": 5, "kind": "freeze", "at": 0.5, "phase": "start", "live": True})))
            # three crashes of itself with restart_after = 0
            for _ in range(3):
                put3(ev3, encode(Event(rid, "agent/3", "fault", 0.5, "crash", {
                    "agent": 3, "kind": "crash", "at": 0.5, "restart_after": 0,
                    "phase": "start", "live": True})))
            # fault events whose at is a string, a list, a map
            for at in ("0.5", [0.5], {"t": 0.5}):
                put3(ev3, encode(Event(rid, "agent/3", "fault", 0.5, "", {
                    "agent": 3, "kind": "freeze", "at": at, "phase": "start", "live": True})))
            # 50 fault events of ~1 MiB and 32 x 1 MiB of random bytes on its own command
            # key, twice: what the world kept of the first round would grow again with the
            # second (what the allocator holds from the first, its high-water mark, not)
            pad = "x" * (1 << 20)
            for rnd in range(2):
                for _ in range(50):
                    put3(ev3, encode(Event(rid, "agent/3", "fault", 0.5, pad, {
                        "agent": 3, "kind": "freeze", "at": 0.5, "phase": "start",
                        "live": True})))
                for _ in range(32):
                    put3(keys.agent_cmd(3), os.urandom(1 << 20))
                wait_for(lambda n=rnd: obs.arrived.get(keys.agent_cmd(3), 0) >= 32 * (n + 1),
                         60, "its junk at the router")
                # the router has passed it on; the world's (and the viewer's) share arrive
                # together: a state after it says the world's loop went on
                tick = obs.tick
                wait_for(lambda t=tick: obs.tick > t + 20, 60, "the loop after the junk")
                seen[f"rss_round{rnd}"] = _rss_mib(world_pid)
            # agent 5's own command of a past tick, replayed 2,000 times
            assert obs.captured is not None
            for _ in range(2000):
                a5.put(keys.agent_cmd(5), obs.captured, congestion_control=block)
            wait_for(lambda: obs.arrived.get(ev3, 0) >= 109, 60, "agent 3's events at the router")
            tick_attacked = obs.tick
            # the router stays reachable: idle unauthenticated connections while a tool injects
            endpoint = json.loads(config_path(run_dir, "tool").read_text())["connect"][
                "endpoints"][0]
            host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
            idle = IdleConnections(host, int(port), IDLE)
            try:
                # all of them held open while the tool asks (the router drops each after
                # accept_timeout; tests/test_router_reach.py measures that)
                wait_for(lambda: idle.open >= IDLE, 30, "the idle connections")
                t0 = time.monotonic()
                # a fault starting after the run's end: answered, refused
                request = encode(Inject(rid, 0.0, {"kind": "scale", "value": 1.1,
                                                   "at": 1000.0}))
                replies = tool.get(keys.agent_inject(3), timeout=10.0, payload=request)
                acks = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
                seen["inject_s"] = time.monotonic() - t0
                # the same request replayed: refused as a replay (and counted by agent 3)
                replies = tool.get(keys.agent_inject(3), timeout=10.0, payload=request)
                acks += [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
                # and a new session (a restarted agent, say) still joins
                a3_conf = json.loads(config_path(run_dir, "agent-3").read_text())
                t0 = time.monotonic()
                c = zenoh.Config.from_json5(json.dumps(a3_conf))
                c.insert_json5("connect/timeout_ms", "10000")
                with zenoh.open(c):
                    seen["join_s"] = time.monotonic() - t0
                seen["idle_open"], seen["idle_reopened"] = idle.open, idle.reopened
            finally:
                idle.close()
            seen["acks"] = acks
            # restart_after would be long due: no agent-3 process was started
            wait_for(lambda: obs.tick > tick_attacked + 100, 60, "100 ticks after the attack")
            seen["agent3_processes"] = _agent_processes(rid, 3)
            _, err = launcher.communicate(timeout=180)
        seen["code"], seen["stderr"] = launcher.returncode, err
    return seen


@pytest.fixture(scope="module")
def clean_and_attacked(content_attack: Any) -> Any:
    from driftswarm.analysis.analyze import analyze

    assert content_attack["code"] == 0, content_attack["stderr"][-3000:]
    runs = load_run(content_attack["ref"]), load_run(content_attack["run"])
    return runs, [analyze(r).to_json() for r in runs]


RUN_SPECIFIC = ("run", "run_id", "malformed", "malformed_at_agents", "messages")


def test_attacks_on_its_own_keys_leave_positions_and_analysis_as_a_clean_runs(
        content_attack: Any, clean_and_attacked: Any) -> None:
    (clean, attacked), (a_clean, a_attacked) = clean_and_attacked
    assert "Traceback" not in content_attack["stderr"]
    assert attacked.meta["exit_reason"] == clean.meta["exit_reason"] == "completed"
    assert len(attacked.t) == len(clean.t) == 8001
    assert np.array_equal(attacked.positions, clean.positions)  # bit for bit: no replay took
    assert attacked.events == [e for e in attacked.events if e.source == "world"]
    for doc in (a_clean, a_attacked):  # the run's name, its drops, and wall clocks
        for key in RUN_SPECIFIC:
            doc.pop(key)
        doc["predicted"].pop("timing")
        for c in doc["commands"].values():
            c.pop("wall_rate_hz")
    for doc in (a_clean, a_attacked):  # the agents' joins arrive in either order
        doc["events"].sort(key=lambda e: (e["t"], e["text"]))
    assert a_attacked == a_clean  # analyze --json: no segment, fault or event was forged
    assert [e["kind"] for e in attacked.meta["events"]] == \
        [e["kind"] for e in clean.meta["events"]]  # no leave, no fault, no restart


def test_each_attack_is_dropped_and_counted_by_its_reason(content_attack: Any,
                                                          clean_and_attacked: Any) -> None:
    (_clean, attacked), _ = clean_and_attacked
    keys = content_attack["keys"]
    got: dict[tuple[str, str], int] = {}
    for r in attacked.meta["malformed"]["by_key"]:
        got[r["key"], r["reason"]] = got.get((r["key"], r["reason"]), 0) + r["count"]
    ev3 = keys.agent_events(3)
    assert got[ev3, "source"] == 3  # world x 2, the freeze of agent 5
    assert got[ev3, "schema"] == 3 + 3  # restart_after = 0, bad at
    assert got[ev3, "oversize"] == 100
    assert got[keys.agent_cmd(3), "oversize"] == 64
    assert got[keys.agent_cmd(5), "stale"] == 2000  # a past tick's command, replayed
    assert not any(reason == "internal" for _k, reason in got)
    # agent 3 counted the replayed injection request (and nothing else: the world's states
    # and controls, which only the world may put, came once each)
    at3 = attacked.meta["processes"]["agent/3"]["dropped"]
    assert [(r["key"], r["source"], r["reason"], r["count"]) for r in at3] == [
        (keys.agent_inject(3), "inject", "replay", 1)], at3
    refused, replayed = (decode(a, keys.run, Ack) for a in content_attack["acks"])
    assert not refused.ok and "after the run's end" in refused.text
    assert not replayed.ok and "replayed request" in replayed.text


def test_crash_claims_start_no_process(content_attack: Any, clean_and_attacked: Any) -> None:
    (_clean, attacked), _ = clean_and_attacked
    assert content_attack["agent3_processes"] == 1
    assert not [e for e in attacked.meta["events"] if e["kind"] == "restart"]


def test_attacker_bytes_do_not_grow_the_recording_metadata_or_memory(
        content_attack: Any, clean_and_attacked: Any) -> None:
    ref, run = content_attack["ref"], content_attack["run"]
    extra_meta = (run / "meta.json").stat().st_size - (ref / "meta.json").stat().st_size
    extra_mcap = (run / "run.mcap").stat().st_size - (ref / "run.mcap").stat().st_size
    rss = [content_attack[k] for k in ("rss_before", "rss_round0", "rss_round1")]
    print(f"attacked run: meta.json +{extra_meta} B, run.mcap +{extra_mcap} B; world RSS "
          f"{rss[0]:.0f} MiB before, {rss[1]:.0f} after 82 MiB of attack, {rss[2]:.0f} after "
          f"82 MiB more")
    assert extra_meta < 16_000  # the drop counts (and the secure run's processes)
    assert extra_mcap < 1 << 20  # 164 MiB sent; dropped samples are recorded cut and bounded
    assert rss[2] - rss[1] < 16, rss  # nothing of the first round was kept
    for name in ("run.mcap", "meta.json"):
        assert (run / name).stat().st_mode & 0o077 == 0
    assert run.stat().st_mode & 0o077 == 0


def test_the_router_stays_reachable_under_idle_connections(content_attack: Any) -> None:
    print(f"{IDLE} idle connections held open ({content_attack['idle_reopened']} "
          f"reopened): inject acknowledged in {content_attack['inject_s']:.2f} s, a new "
          f"session joined in {content_attack['join_s']:.2f} s")
    assert len(content_attack["acks"]) == 2  # the agent answered (a refusal: at > the end)
    assert content_attack["inject_s"] < 10.0 and content_attack["join_s"] < 10.0
    assert content_attack["idle_open"] >= IDLE - 5
