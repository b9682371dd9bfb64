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

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from driftswarm.deploy.access import client_config, config_path, plan_access, write_run_secrets
from driftswarm.deploy.launch import free_port
from driftswarm.runtime.run_data import Samples, load_run
from driftswarm.schema.codec import decode, encode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Command, Control, Event, Inject, State, WireError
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

    scen = scenario_file(SCENARIO)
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
    assert len(acks) == 1 and b"injected" in acks[0]  # the tool may inject
    assert obs.forged == {} and obs.junk == 0, obs.forged  # 0 of 1,000, and of the rest
    procs.stop()

    attacked, reference = load_run(run_dir), load_run(tmp_path / ref)
    assert attacked.meta["exit_reason"] == "completed"
    assert attacked.meta["malformed"]["total"] == 0  # nothing forged reached the world
    assert attacked.meta["missing_commands"] == reference.meta["missing_commands"] == 0
    assert len(attacked.t) == len(reference.t) == 1501
    assert np.array_equal(attacked.positions, reference.positions)  # bit-identical
    recorded = list(Samples(run_dir / "run.mcap").records())
    assert all(key.startswith(keys.prefix + "/agent/") or key.startswith(keys.prefix + "/world/")
               for key, *_ in recorded)
    assert all(origin == "" for *_, origin in recorded)  # nothing foreign, no junk
    cmds = [decode(d, rid, Command) for key, d, *_ in recorded if key.endswith("/cmd")]
    assert cmds and max(c.seq for c in cmds) < FORGED_SEQ
    probes = [key for key, d, *_ in recorded
              if key == keys.agent_events(3) and decode(d, rid, Event).kind == "probe"]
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
