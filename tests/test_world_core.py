"""The world's pure core without a bus: the tick policy, the inbox the lockstep loop waits
on, and the one key router."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from driftswarm.schema.keys import KeyRouter, Keys
from driftswarm.schema.messages import Batch, Command
from driftswarm.world.core import Inbox, Silence, Snapshot, TickPolicy, id_ranges, missing_report, spoken_list
from driftswarm.world.dynamics import euler_single_integrator

IDS = (4, 7, 9)


def cmd(agent: int, tick: int, u: list[float]) -> Command:
    return Command("r", agent, tick, 0.01 * tick, np.array(u), seq=tick)


@pytest.mark.parametrize("hold", [True, False])
def test_policy_fresh_missing_dead_and_the_step(hold: bool) -> None:
    pol = TickPolicy(IDS, 2, hold, None, euler_single_integrator)
    p = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    first = Snapshot.of(IDS, 2, {4: [1, 0], 7: [0, 2], 9: [3, 3]}, set(IDS), set(IDS))
    p1 = pol.advance(p, first, 0.1)
    np.testing.assert_array_equal(p1, p + 0.1 * np.array([[1, 0], [0, 2], [3, 3]]))
    # tick 1: agent 7 alive but silent, agent 9 dead
    second = Snapshot.of(IDS, 2, {4: [0, 1], 7: [0, 2]}, {4, 7}, {4})
    u = pol.velocities(second)
    np.testing.assert_array_equal(u[0], [0, 1])
    np.testing.assert_array_equal(u[1], [0, 2] if hold else [0, 0])  # the policy
    np.testing.assert_array_equal(u[2], [0, 0])  # a dead body stays put
    assert (pol.missing, pol.dead_ticks, pol.saturated) == (1, 1, 0)


def test_policy_saturates_each_row_at_max_speed() -> None:
    pol = TickPolicy(IDS, 2, False, 1.0, euler_single_integrator)
    snap = Snapshot.of(IDS, 2, {4: [3, 4], 7: [0.6, 0.0], 9: [0, -2]}, set(IDS), set(IDS))
    u = pol.velocities(snap)
    np.testing.assert_allclose(u, [[0.6, 0.8], [0.6, 0.0], [0.0, -1.0]], rtol=0, atol=1e-15)
    assert pol.saturated == 2


def test_lockstep_wait_completes_on_the_last_answer_and_stalls_the_silent() -> None:
    box = Inbox(IDS, 2)
    for a in IDS:
        assert box.liveliness(a, True) == "joined"
    stop = threading.Event()
    box.begin_tick(0)
    for a in IDS:
        box.command(cmd(a, 0, [0, 0]))
    snap = box.await_tick(stop, timeout=5.0)
    assert snap.complete and snap.fresh_ids == set(IDS)
    # tick 1: agent 9 says nothing: the bounded wait ends incomplete and stalls it
    box.begin_tick(1)
    box.command(cmd(4, 1, [0, 0]))
    box.command(cmd(7, 1, [0, 0]))
    box.command(cmd(9, 0, [0, 0]))  # an old tick answers nothing
    snap = box.await_tick(stop, timeout=0.05)
    assert not snap.complete and snap.fresh_ids == {4, 7} and box.stalled == {9}
    # tick 2: a stalled agent is not waited for; its answer un-stalls it
    box.begin_tick(2)
    box.command(cmd(4, 2, [0, 0]))
    box.command(cmd(7, 2, [0, 0]))
    assert box.await_tick(stop, timeout=5.0).complete
    box.command(cmd(9, 2, [0, 0]))
    assert box.stalled == set()
    assert box.liveliness(9, False) == "left" and box.liveliness(9, True) == "rejoined"



@pytest.mark.parametrize("silent", [(4, 7, 9), (7, 9)], ids=["all", "some"])
def test_a_stalled_agent_that_answers_late_is_waited_for_again(silent: tuple[int, ...]
                                                               ) -> None:
    """Agents miss tick 0 (a slow first step under load) and are stalled. Their late
    answers for tick 0 arrive during tick 1: the world waits for them again at tick 1,
    and they catch up, instead of the world outrunning them to the end of the run (when
    every agent is stalled, it waits for nobody, and each answer is for a tick gone)."""
    box = Inbox(IDS, 2)
    for a in IDS:
        box.liveliness(a, True)
    stop = threading.Event()
    box.begin_tick(0)
    for a in set(IDS) - set(silent):
        box.command(cmd(a, 0, [0, 0]))
    snap = box.await_tick(stop, timeout=0.05)
    assert not snap.complete and box.stalled == set(silent)
    box.begin_tick(1)
    for a in set(IDS) - set(silent):
        box.command(cmd(a, 1, [0, 0]))
    for a in silent:
        assert box.command(cmd(a, 0, [1, 1])) == "stale"  # late: not taken, but heard
    assert box.stalled == set()
    snap = box.await_tick(stop, timeout=0.05)
    assert not snap.complete and snap.fresh_ids == set(IDS) - set(silent)
    assert box.stalled == set(silent)  # missed tick 1 as well: stalled again
    box.begin_tick(2)
    for a in IDS:
        box.command(cmd(a, 2, [0, 0]))
    snap = box.await_tick(stop, timeout=5.0)
    assert snap.complete and snap.fresh_ids == set(IDS) and box.stalled == set()


def test_a_late_batch_row_un_stalls_its_agent() -> None:
    box = Inbox(IDS, 2)
    for a in IDS:
        box.liveliness(a, True)
    stop = threading.Event()
    box.begin_tick(0)
    box.await_tick(stop, timeout=0.05)
    assert box.stalled == set(IDS)
    box.begin_tick(1)
    late = Batch("r", 0, 0.0, np.array([4, 7], dtype=np.int64), np.zeros(2, dtype=np.int64),
                 np.array([0.0, 0.0]), np.zeros((2, 2)), np.zeros(2), 1)
    assert box.batch(late) == {"stale": 2}
    assert box.stalled == {9}

def test_lockstep_wait_is_woken_by_a_command_from_another_thread() -> None:
    box = Inbox((4,), 2)
    box.liveliness(4, True)
    box.begin_tick(0)
    threading.Timer(0.05, lambda: box.command(cmd(4, 0, [1, 1]))).start()
    snap = box.await_tick(threading.Event(), timeout=30.0)
    assert snap.complete and snap.fresh_ids == {4}


def test_a_lockstep_restart_waits_for_the_rejoin_and_no_longer_than_asked() -> None:
    box = Inbox((4, 7), 2)
    stop = threading.Event()
    for a in (4, 7):
        box.liveliness(a, True)
    box.liveliness(7, False)  # crashed
    threading.Timer(0.05, lambda: box.liveliness(7, True)).start()  # its new process
    t0 = time.monotonic()
    assert box.await_rejoin([7], stop, timeout=30.0) == []
    assert time.monotonic() - t0 < 10.0  # woken by the token, not by the timeout
    box.liveliness(7, False)
    assert box.await_rejoin([4, 7], stop, timeout=0.05) == [7]  # not up: said, not hung
    stop.set()
    t0 = time.monotonic()
    assert box.await_rejoin([7], stop, timeout=30.0) == [7]  # a signal ends the wait
    assert time.monotonic() - t0 < 1.0


def test_startup_wait_and_realtime_freshness() -> None:
    box = Inbox((4, 7), 2, lockstep=False)
    stop = threading.Event()
    box.liveliness(4, True)
    assert box.await_startup(stop, 0.05, viewer=False) == [4]
    box.liveliness(7, True)
    assert box.await_startup(stop, 5.0, viewer=False) == [4, 7]
    assert not box.ready(viewer=True)
    box.viewer(True)
    assert box.ready(viewer=True)
    box.command(cmd(4, 3, [0, 0]), now=100.0)
    box.command(cmd(7, 3, [0, 0]), now=101.5)
    snap = box.snapshot(timeout=1.0, now=102.0)
    assert snap.fresh_ids == {7} and snap.where(snap.has) == {4, 7}


def test_a_quiet_agent_is_lost_and_found_and_a_restarted_one_is_neither() -> None:
    box, silence = Inbox((4, 7), 2, lockstep=False), Silence()
    box.liveliness(4, True)
    box.liveliness(7, True)
    box.command(cmd(4, 1, [0, 0]), now=10.0)
    box.command(cmd(7, 1, [0, 0]), now=10.0)
    assert silence.update(box.snapshot(timeout=1.0, now=10.5)) == ([], [])
    # 7 goes quiet with its token up (a cut link): lost, then found by its next command
    box.command(cmd(4, 2, [0, 0]), now=11.0)
    assert silence.update(box.snapshot(timeout=1.0, now=11.5)) == ([7], [])
    box.command(cmd(4, 3, [0, 0]), now=12.0)
    box.command(cmd(7, 3, [0, 0]), now=12.0)
    assert silence.update(box.snapshot(timeout=1.0, now=12.1)) == ([], [7])
    # 4 crashes (its token goes) and is restarted (its token is back) long after its last
    # command: it has sent nothing since it rejoined, so it is not lost meanwhile
    assert box.liveliness(4, False) == "left"
    box.command(cmd(7, 4, [0, 0]), now=13.4)
    assert silence.update(box.snapshot(timeout=1.0, now=13.5)) == ([], [])
    assert box.liveliness(4, True) == "rejoined"
    box.command(cmd(7, 5, [0, 0]), now=20.0)
    snap = box.snapshot(timeout=1.0, now=20.1)
    assert silence.update(snap) == ([], []) and 4 not in snap.where(snap.has)
    box.command(cmd(4, 6, [0, 0]), now=20.2)
    assert silence.update(box.snapshot(timeout=1.0, now=20.3)) == ([], [])
    # and once it has spoken, going quiet again is losing it
    assert silence.update(box.snapshot(timeout=1.0, now=21.5)) == ([4, 7], [])


def test_key_router_names_every_key_of_the_run() -> None:
    keys = Keys("r")
    router = KeyRouter(keys, IDS)
    assert router.route(keys.world_state) == ("state", None, "world?")
    assert router.route(keys.world_control) == ("control", None, "world?")
    assert router.route(keys.world_events) == ("world-events", None, "world?")
    assert router.route(keys.agent_cmd(7)) == ("cmd", 7, "7")
    assert router.route(keys.agent_events(9)) == ("agent-events", 9, "9")
    # ids outside the scenario are parsed, not looked up: the caller decides
    assert router.route(keys.agent_cmd(12)) == ("cmd", 12, "12")
    assert router.route("driftswarm/r/agent/x/cmd") == ("agent-other", None, "x")
    assert router.route("driftswarm/r/agent/7/junk") == ("agent-other", 7, "7")
    assert router.route("driftswarm/r/agent/7/cmd/more") == ("agent-other", 7, "7")
    assert router.route("driftswarm/r/junk/1") == ("unknown", None, "?")
    for key in (keys.agent_cmd(7), "driftswarm/r/agent/12/events", keys.world_state):
        assert router.route(key).agent == keys.agent_of(key)


def test_liveliness_keys_name_their_agent_and_block() -> None:
    keys = Keys("r")
    assert keys.alive_of(keys.agent_alive(7)) == (7, None)
    assert keys.alive_of(keys.host_alive(3, 1250)) == (1250, 3)
    assert keys.host_alive(3, 1250) == "driftswarm/r/host/3/alive/1250"
    for bad in ("driftswarm/r/agent/x/alive", "driftswarm/r/host/3/alive", "driftswarm/r2/agent/7/alive",
                "driftswarm/r/host/x/alive/7", "driftswarm/r/agent/7/alive/8", keys.world_alive,
                "driftswarm/r/host/3/cmd/7"):
        assert keys.alive_of(bad) is None, bad


def test_a_batch_answers_its_rows_at_once_and_wakes_the_wait() -> None:
    box = Inbox(IDS, 2)
    for a in IDS:
        box.liveliness(a, True)
    box.begin_tick(3)
    box.command(cmd(9, 3, [5, 5]))
    rows = Batch("r", 0, 0.03, np.array([7, 4]), np.array([3, 2]), np.array([0.03, 0.02]),
                 np.array([[1.0, 2.0], [3.0, 4.0]]), np.zeros(2))
    # agent 4 answered an older tick: that row is not taken (no replays), only counted
    assert box.batch(rows) == {"stale": 1}
    assert not box.all_answered()
    box.batch(Batch("r", 0, 0.03, np.array([4]), np.array([3]), np.array([0.03]),
                    np.array([[6.0, 6.0]]), np.zeros(1)))
    snap = box.await_tick(threading.Event(), timeout=5.0)
    assert snap.complete and snap.fresh_ids == set(IDS)
    np.testing.assert_array_equal(snap.u, [[6, 6], [1, 2], [5, 5]])


def test_missing_agents_are_said_as_ranges_and_counts() -> None:
    ids = list(range(1, 10_001))
    up = set(range(1, 108)) | set(range(626, 767)) | set(range(1251, 10_001))
    up -= {5000}
    blocks = [tuple(ids[i:i + 625]) for i in range(0, 10_000, 625)]
    text = missing_report(ids, up, blocks)
    # 518 + 484 + 1; block 0 (1-625) has 1-107 up, block 1 (626-1250) 626-766: every
    # process has joined
    assert text == "1,003 of 10,000 not up: 108-625, 767-1250, 5000"
    gone = missing_report(ids, up - set(range(626, 767)), blocks)
    assert gone == "1,144 of 10,000 not up: 108-1250, 5000; process 1 never joined"
    none_up = missing_report(ids, set(range(626, 1251)), blocks)
    assert none_up.startswith("9,375 of 10,000 not up: 1-625, 1251-10000; processes 0, 2, 3,")
    assert none_up.endswith("... and 5 more never joined")
    # ids need not be numbered consecutively: a range is a run in scenario order
    assert id_ranges([4, 7, 9, 12, 30], [True, True, False, True, True]) == "4-7, 12-30"
    assert id_ranges(list(range(100)), [i % 2 == 0 for i in range(100)], limit=3) == \
        "0, 2, 4, ... and 47 more ranges"
    assert missing_report([1, 2], {1}) == "1 of 2 not up: 2"  # one agent per process
    assert spoken_list([1, 3, 5]) == "1, 3 and 5" and spoken_list([2]) == "2"
