"""Trust the content, not only the key: the world's own checks, without a bus.

What a message claims (its source, its agent, its tick) must match the key it came on;
restarts follow what the world saw (a token gone), never what an event says; replays,
oversize and over-budget samples are dropped, counted and recorded cut; ``start.sh`` is
made of tokens. Every attack here is one row of the issue's table, played against the
world's callbacks directly (the multiprocess versions are in ``test_security.py``).
"""

from __future__ import annotations

import os
import subprocess
import threading
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from driftswarm.deploy.restarter import Restarter
from driftswarm.runtime.recorder import ORIGIN_DROPPED, ORIGIN_FOREIGN, OUTSIDE_BYTES
from driftswarm.runtime.run_data import Samples, load_run
from driftswarm.schema.codec import decode_any, decode_batch, encode
from driftswarm.schema.keys import Keys, check_run_id
from driftswarm.schema.messages import (
    Ack,
    Batch,
    Command,
    Control,
    Event,
    Info,
    Inject,
    State,
    WireError,
)
from driftswarm.schema.scenario import load_scenario
from driftswarm.world.budget import DROPS_RECORDED, Buckets, Budget
from driftswarm.world.crashes import CrashLedger
from driftswarm.world.node import World, WorldConfig

SCENARIO = """
name = "trust"
dim = 2
[[agents]]
id = 3
reference = [10.0, 0.0]
[[agents]]
id = 5
reference = [0.0, 0.0]
[[agents]]
id = 7
reference = [0.0, 5.0]
[[edges]]
tail = 3
head = 5
[[edges]]
tail = 5
head = 7
[run]
dt = 0.01
duration = 10.0
"""
RUN = "trust"
KEYS = Keys(RUN)


class FakeSample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = self
        self._bytes = payload

    def to_bytes(self) -> bytes:
        return self._bytes


class FakeSession:
    """What the world publishes goes nowhere (it is recorded all the same)."""

    def put(self, *_args: Any, **_kwargs: Any) -> None:
        return None


def _world(tmp_path: Path, mode: str = "lockstep") -> World:
    path = tmp_path / "s.toml"
    path.write_text(SCENARIO)
    cfg = WorldConfig(scenario=load_scenario(path), run_id=RUN, out_dir=tmp_path / "run",
                      mode=mode)
    return World(cfg, session=FakeSession(), stop=threading.Event())


@pytest.fixture
def world(tmp_path: Path) -> Any:
    w = _world(tmp_path)
    for a in w.ids:
        w.ingest.on_alive(KEYS.agent_alive(a), True)
    yield w
    w.recorder.close()
    os.close(w._lock_fd)


def drops(w: World) -> dict[tuple[str, str], int]:
    out: dict[tuple[str, str], int] = {}
    for (key, _src, reason), c in w.drops.counts.items():
        out[key, reason] = out.get((key, reason), 0) + c
    return out


def ev(source: str, kind: str, data: dict[str, Any], t: float = 1.0) -> bytes:
    return encode(Event(RUN, source, kind, t, "x", data))


def live(agent: int, kind: str, **fields: Any) -> dict[str, Any]:
    return {"agent": agent, "kind": kind, "at": 1.0, **fields, "phase": "start", "live": True}


def recorded(w: World) -> list[tuple[str, bytes, str]]:
    w.recorder.close()
    return [(k, d, o) for k, d, _t, o in Samples(w.cfg.out_dir / "run.mcap").records()]


# --- content bound to the key ----------------------------------------------------------------

def test_an_agent_claiming_the_world_or_another_agent_is_dropped_and_recorded_foreign(
        world: World) -> None:
    key = KEYS.agent_events(3)
    world.ingest.take(key, ev("world", "left", {"agent": 5}))  # "agent 5 left"
    world.ingest.take(key, ev("agent/3", "fault", live(7, "freeze")))  # a freeze of 7
    world.ingest.take(key, ev("agent/5", "fault", live(5, "freeze")))  # says it is 5
    assert drops(world) == {(key, "source"): 3}
    assert [e for e in world.events if e.get("live")] == []  # none taken
    own = live(3, "freeze", until=2.0)
    world.ingest.take(key, ev("agent/3", "fault", own))  # about itself: taken
    assert [e["agent"] for e in world.events if e.get("live")] == [3]
    rec = [(k, o) for k, _d, o in recorded(world) if k == key]
    assert rec == [(key, ORIGIN_FOREIGN)] * 3 + [(key, "")]


def test_forged_events_do_not_reach_load_run_or_analyze(tmp_path: Path) -> None:
    """A recording holding an agent's forged ``world`` events (foreign) and a forged
    one that slipped through unmarked: load_run takes neither as the world's."""
    from driftswarm.analysis.analyze import fault_history

    w = _world(tmp_path)
    w.ingest.take(KEYS.agent_events(3), ev("world", "left", {"agent": 5}))
    # as an older world would have recorded it: no origin, on agent 3's key
    w.recorder.write(KEYS.agent_events(3), ev("world", "left", {"agent": 5}))
    w.recorder.write(KEYS.agent_events(3), ev("agent/3", "fault", live(7, "freeze")))
    w._begin_meta()
    w.recorder.close(w.meta)
    os.close(w._lock_fd)
    run = load_run(tmp_path / "run")
    assert run.events == []
    faults, down = fault_history(run)
    assert faults == [] and down == []
    assert {(r["reason"]) for r in run.undecodable.as_list()} == {ORIGIN_FOREIGN, "source"}


@pytest.mark.parametrize("at", ["1.0", [1.0], {"x": 1.0}, None, True, float("inf"), 1e308,
                                -1.0])
def test_a_live_fault_with_a_bad_field_is_dropped_not_raised(world: World, at: Any) -> None:
    world.ingest.take(KEYS.agent_events(3), ev("agent/3", "fault",
                                               live(3, "crash", restart_after=0.0) | {"at": at}))
    assert drops(world) == {(KEYS.agent_events(3), "schema"): 1}
    assert world.crashes.pending == {}


# --- restarts follow facts -------------------------------------------------------------------

def test_crash_events_about_a_live_agent_restart_nothing(world: World) -> None:
    key = KEYS.agent_events(3)
    for _ in range(3):
        world.ingest.take(key, ev("agent/3", "fault", live(3, "crash", restart_after=0.5)))
    assert list(world.crashes.pending) == [3]  # three claims, one pending crash
    assert world.crashes.due(5.0) == []  # it never went down: no restart
    world.ingest.on_alive(KEYS.agent_alive(3), False)  # now it did
    assert world.crashes.due(5.0) == [(3, 1, 1.0)]
    assert world.crashes.due(6.0) == []  # once per crash
    world.ingest.on_alive(KEYS.agent_alive(3), True)
    world.ingest.on_alive(KEYS.agent_alive(3), False)  # down again, no crash scheduled
    assert world.crashes.due(7.0) == []


def test_a_scheduled_crash_is_announced_once_after_the_agent_went_down() -> None:
    led = CrashLedger()
    led.expect(5, 2.0, 1.0)
    assert led.due(3.5) == []  # due, but the world has not seen it go down
    led.liveliness(5, False)
    led.liveliness(5, False)  # the same down, said twice
    assert led.due(2.9) == [] and led.due(3.0) == [(5, 1, 2.0)] and led.due(9.0) == []


def test_the_one_restarter_acts_once_per_crash_and_only_on_the_worlds_word() -> None:
    started: list[int] = []

    class Proc:
        def __init__(self) -> None:
            self.code: int | None = None

        def poll(self) -> int | None:
            return self.code

    procs: list[Proc] = []

    def spawn(agent: int) -> Proc:
        started.append(agent)
        procs.append(Proc())
        return procs[-1]

    r = Restarter(RUN, [3, 5], spawn, say=lambda _text: None)

    def restart(agent: Any, crash: Any, source: str = "world") -> bool:
        return r.on_event(Event(RUN, source, "restart", 1.0, "", {"agent": agent,
                                                                 "crash": crash}))

    assert not restart(3, 1, source="agent/3")  # not the world
    assert not restart(3, None) and not restart("3", 1) and not restart(9, 1)  # no crash, str, not ours
    assert restart(3, 1) and started == [3]
    assert not restart(3, 1)  # a replay of the same crash
    assert not restart(3, 2)  # its restarted process still runs
    procs[-1].code = -9
    assert restart(3, 2) and started == [3, 3]
    r.on_sample(FakeSample(KEYS.world_events, b"\xc1junk"))
    assert r.ignored == {"source": 1, "schema": 2, "replay": 1, "running": 1, "msgpack": 1}
    r.close(stop_children=False)


# --- no replays -----------------------------------------------------------------------------

def cmd(agent: int, tick: int, seq: int, u: float = 1.0, t: float | None = None) -> bytes:
    return encode(Command(RUN, agent, tick, 0.01 * tick if t is None else t,
                          np.array([u, -u]), 0.0, seq))


def test_lockstep_a_command_counts_only_for_the_current_tick_once(world: World) -> None:
    key = KEYS.agent_cmd(5)
    world.inbox.begin_tick(17)
    world.ingest.take(key, cmd(5, 17, 17, u=1.0))
    world.inbox.begin_tick(18)
    world.ingest.take(key, cmd(5, 18, 18, u=2.0))
    for _ in range(5):  # tick 17's command, captured and replayed
        world.ingest.take(key, cmd(5, 17, 17, u=1.0))
    world.ingest.take(key, cmd(5, 18, 99, u=9.0))  # a second answer to tick 18
    np.testing.assert_array_equal(world.inbox.u[1], [2.0, -2.0])
    assert drops(world) == {(key, "stale"): 5, (key, "duplicate"): 1}


def test_realtime_a_command_counts_only_if_newer(tmp_path: Path) -> None:
    w = _world(tmp_path, mode="realtime")
    try:
        key = KEYS.agent_cmd(5)
        w.ingest.on_alive(KEYS.agent_alive(5), True)
        w.ingest.take(key, cmd(5, 10, 10, u=1.0))
        w.ingest.take(key, cmd(5, 12, 12, u=2.0))
        w.ingest.take(key, cmd(5, 10, 10, u=1.0))  # replayed: older seq
        w.ingest.take(key, cmd(5, 13, 13, u=3.0, t=0.0))  # newer seq, older time
        np.testing.assert_array_equal(w.inbox.u[1], [2.0, -2.0])
        assert drops(w) == {(key, "replay"): 2}
        # a restarted agent counts from the start again
        w.ingest.on_alive(KEYS.agent_alive(5), False)
        w.ingest.on_alive(KEYS.agent_alive(5), True)
        w.ingest.take(key, cmd(5, 20, 1, u=4.0))
        np.testing.assert_array_equal(w.inbox.u[1], [4.0, -4.0])
    finally:
        w.recorder.close()
        os.close(w._lock_fd)


# --- budgets ---------------------------------------------------------------------------------

def test_oversize_and_over_budget_samples_are_recorded_cut_and_bounded(world: World) -> None:
    world.inbox.begin_tick(0)
    big = os.urandom(1 << 20)
    for _ in range(32):  # 32 x 1 MiB of random bytes on its own command key
        world.ingest.take(KEYS.agent_cmd(3), big)
    fat = ev("agent/3", "fault", live(3, "freeze", until=2.0) | {"pad": "x" * (1 << 20)})
    for _ in range(50):  # 50 fault events of 1 MiB
        world.ingest.take(KEYS.agent_events(3), fat)
    for i in range(DROPS_RECORDED + 100):  # junk beyond what is recorded of drops
        world.ingest.take(KEYS.agent_cmd(5), b"\x00" * 10 + bytes([i % 256]))
    assert drops(world)[KEYS.agent_cmd(3), "oversize"] == 32
    assert drops(world)[KEYS.agent_events(3), "oversize"] == 50
    assert drops(world)[KEYS.agent_cmd(5), "msgpack"] == DROPS_RECORDED + 100
    assert [e for e in world.events if e.get("live")] == []
    rec = recorded(world)
    mine = [r for r in rec if r[0] != KEYS.world_events]
    assert all(o == ORIGIN_DROPPED and len(d) <= OUTSIDE_BYTES for _k, d, o in mine)
    assert sum(1 for k, _d, _o in mine if k == KEYS.agent_cmd(5)) == DROPS_RECORDED
    assert (world.cfg.out_dir / "run.mcap").stat().st_size < 200_000


def test_a_token_bucket_refuses_beyond_its_burst_and_refills() -> None:
    now = [0.0]
    b = Buckets({"event": Budget(max_bytes=100, per_s=2.0, burst=3.0, bytes_per_s=1000)},
                clock=lambda: now[0])
    assert [b.charge("agent/3", "event", 10) for _ in range(4)] == [None, None, None, "budget"]
    assert b.charge("agent/5", "event", 10) is None  # per identity
    assert b.charge("agent/3", "event", 101) == "oversize"
    now[0] = 0.5  # one more sample's worth
    assert b.charge("agent/3", "event", 10) is None and b.charge("agent/3", "event", 10) == "budget"


def test_the_run_directory_is_private(world: World) -> None:
    world._begin_meta()
    d = world.cfg.out_dir
    assert d.stat().st_mode & 0o777 == 0o700
    for name in ("run.mcap", "meta.json", "scenario.toml", "prediction.json"):
        assert (d / name).stat().st_mode & 0o077 == 0, name


# --- any field, any value: nothing raises ----------------------------------------------------

def _valid() -> dict[str, bytes]:
    """One valid payload per message kind (the dimension and ids of SCENARIO)."""
    return {
        "state": encode(State(RUN, 0, 0.0, (3, 5, 7), np.zeros((3, 2)))),
        "cmd": encode(Command(RUN, 3, 0, 0.0, np.zeros(2))),
        "control": encode(Control(RUN, "stop", 0.0, "r")),
        "info": encode(Info(RUN, "agent", 3, 1, "h", "v")),
        "event": ev("agent/3", "fault", live(3, "crash", restart_after=1.0)),
        "inject": encode(Inject(RUN, 0.0, {"kind": "crash"})),
        "ack": encode(Ack(RUN, 0.0, True, "ok")),
        "batch": encode(Batch(RUN, 0, 0.0, np.array([3]), np.array([0]), np.zeros(1),
                              np.zeros((1, 2)), np.zeros(1))),
    }


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats(allow_nan=True) | st.text(max_size=20) | st.binary(max_size=40),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                max_size=4),
    max_leaves=10)
KEYS_OF = [KEYS.agent_cmd(3), KEYS.agent_events(3), KEYS.host_cmd(0), KEYS.world_state,
           KEYS.world_control, KEYS.world_events, KEYS.world_state_block(0)]


@pytest.fixture(scope="module")
def shared_world(tmp_path_factory: pytest.TempPathFactory) -> Any:
    w = _world(tmp_path_factory.mktemp("any"))
    for a in w.ids:
        w.ingest.on_alive(KEYS.agent_alive(a), True)
    w.inbox.begin_tick(0)
    yield w
    w.recorder.close()
    os.close(w._lock_fd)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(sorted(_valid())), data=st.data(), value=msgpack_values)
def test_no_message_with_any_field_replaced_raises_out_of_a_callback(
        shared_world: World, kind: str, data: Any, value: Any) -> None:
    doc = msgpack.unpackb(_valid()[kind], raw=False)
    field = data.draw(st.sampled_from(sorted(doc)), label="field")
    doc[field] = value
    payload = msgpack.packb(doc, use_bin_type=True)
    try:
        decode_any(payload, RUN, dim=2, ids=(3, 5, 7))
    except WireError:
        pass
    try:
        decode_batch(payload, RUN, dim=2, owned=np.array([3]), dt=0.01)
    except WireError:
        pass
    before = shared_world.drops.total + len(shared_world.events)
    for key in KEYS_OF:
        shared_world.ingest.take(key, payload)  # never raises: counted or taken
    assert not any(r == "internal" for (_k, _s, r) in shared_world.drops.counts)
    assert shared_world.drops.total + len(shared_world.events) >= before
    Restarter(RUN, [3], lambda _a: None, say=lambda _t: None).on_sample(
        FakeSample(KEYS.world_events, payload))


# --- scripts from tokens, not text -----------------------------------------------------------

HOSTILE = ["a\nb", "a\rb", "$(touch PWNED)", "`touch PWNED`", "a'b", 'a"b', "x;touch PWNED",
           "a\n touch PWNED #"]


@pytest.mark.parametrize("bad", [*HOSTILE, "ok\n"])
def test_hostile_run_ids_and_host_names_are_refused(bad: str) -> None:
    from driftswarm.deploy.hosts import parse_hosts
    from driftswarm.schema.scenario import ScenarioError

    with pytest.raises(ValueError, match="run id"):
        check_run_id(bad)
    scen = load_scenario_text(SCENARIO)
    doc = {"world": bad, "hosts": [{"name": bad, "address": "10.0.0.1", "agents": 3}]}
    with pytest.raises(ScenarioError, match=r"hosts\[0\]\.name"):
        parse_hosts(doc, scen)
    if bad.strip() == bad:  # an address is taken stripped of surrounding space
        doc = {"world": "a", "hosts": [{"name": "a", "address": bad, "agents": 3}]}
        with pytest.raises(ScenarioError, match="address"):
            parse_hosts(doc, scen)


def load_scenario_text(text: str) -> Any:
    from driftswarm.schema.scenario import parse_scenario

    return parse_scenario(text, "s.toml")


@pytest.mark.parametrize("name", HOSTILE)
def test_every_start_sh_of_a_hostile_scenario_name_runs_nothing_else(
        tmp_path: Path, name: str) -> None:
    """A scenario name with a newline, a carriage return, ``$(...)``, backticks or
    quotes: every host's start.sh, run with a stand-in for driftswarm that only logs
    its arguments, runs the stand-in and nothing else."""
    import json

    from driftswarm.deploy.bundle import plan_deployment, write_bundles
    from driftswarm.deploy.hosts import parse_hosts

    path = tmp_path / "s.toml"
    path.write_text(SCENARIO.replace('name = "trust"', f"name = {json.dumps(name)}"))
    scen = load_scenario(path)
    assert scen.name == name
    hosts = parse_hosts({"world": "a", "hosts": [
        {"name": "a", "address": "10.0.0.1", "agents": [3]},
        {"name": "b", "address": "10.0.0.2", "agents": [5, 7], "agents_per_process": 2}]}, scen)
    dep = plan_deployment(scen, hosts, "r-1")
    dirs = write_bundles(dep, tmp_path / "out")
    stand_in = tmp_path / "ds"
    log = tmp_path / "calls.log"
    stand_in.write_text(f"#!/bin/sh\necho \"$1\" >> {log}\nexit 0\n")
    stand_in.chmod(0o755)
    for host, d in dirs.items():
        res = subprocess.run(["sh", str(d / "start.sh")], cwd=tmp_path, capture_output=True,
                             text=True, timeout=60, env={"DS": str(stand_in), "PATH": "/usr/bin:/bin"})
        assert res.returncode == 0, (host, res.stderr)
        assert "not found" not in res.stderr, res.stderr
        text = (d / "start.sh").read_text()
        assert all(c == "\n" or c.isprintable() for c in text)  # no \r, no control character
        assert name.isprintable() or name not in text
    assert not list(tmp_path.rglob("PWNED"))
    calls = log.read_text().split()
    # every call is one of the bundle's commands (router and restarter may be stopped
    # by start.sh before they log: it kills them once the world and agents are done)
    assert set(calls) <= {"router", "world", "agent", "restarter"}, calls
    assert calls.count("world") == 1 and calls.count("agent") == 2, calls


# --- insecure only on purpose ------------------------------------------------------------

def test_an_open_router_and_a_run_on_an_anonymous_network_refuse_without_insecure(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from driftswarm.deploy import launch, router
    from driftswarm.deploy.launch_plan import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    assert router.main(["--listen", ep]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no users and no ACL" in err[0] and "--insecure" in err[0], err
    users = tmp_path / "users.txt"
    users.write_text("a:b\n")
    assert router.main(["--listen", ep, "--users", str(users)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no ACL" in err[0] and "users" not in err[0].split(":")[2], err
    scen = tmp_path / "s.toml"
    scen.write_text(SCENARIO)
    assert launch.main([str(scen), "--connect", ep, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "without credentials" in err[0] and "--insecure" in err[0], err
    assert not list(tmp_path.glob("trust*"))  # nothing started, nothing written


def test_leaves_after_the_final_state_are_the_shutdown_not_the_runs(world: World) -> None:
    """An agent that exits on the final state drops its token while the world is still
    closing: whether that reaches the world first is a race, so it is not recorded."""
    joins = [e["kind"] for e in world.events]
    assert joins == ["joined"] * len(world.ids)
    world.ingest.on_alive(KEYS.agent_alive(5), False)  # during the run: a leave
    assert [e["kind"] for e in world.events] == [*joins, "left"]
    world.ended = True  # as _loop sets it with the final state
    world.ingest.on_alive(KEYS.agent_alive(7), False)
    assert [e["kind"] for e in world.events] == [*joins, "left"]
    assert [k for k, _d, _o in recorded(world)].count(KEYS.world_events) == len(joins) + 1
