"""No replays at the agents and the viewer: a state, a control message or an injection
request taken once is never taken again; it is dropped and counted. A live fault that
would start after the run's end is refused, in the acknowledgement.

Each test plays messages into an agent process's :class:`~driftswarm.agents.node.Host`
(without a bus: a fake session and fake samples) or into the viewer's
:class:`~driftswarm.viz.view.SwarmView` (a sink that keeps nothing)."""

from __future__ import annotations

import os
import signal
import threading
import time
from typing import Any

import numpy as np
import pytest

from driftswarm.agents.core import INJECTS_MAX, InjectCheck, InjectRefused, outside_run
from driftswarm.agents.node import AgentConfig, Host
from driftswarm.runtime.world_loss import WorldLoss
from driftswarm.schema.codec import decode, encode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Ack, Command, Control, Inject, State
from driftswarm.schema.scenario import override_run, parse_scenario
from driftswarm.theory.local import displacement_consensus, laws_for
from driftswarm.viz import view as view_module
from driftswarm.viz.view import SwarmView, _follow

SCENARIO = """
name = "replay"
dim = 2
[[agents]]
id = 3
reference = [10.0, 0.0]
[[agents]]
id = 5
reference = [0.0, 0.0]
[[edges]]
tail = 3
head = 5
[run]
dt = 0.01
duration = 10.0
"""
RUN = "replay"
KEYS = Keys(RUN)
IDS = (3, 5)


class FakeSample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload, self._bytes = key, self, payload

    def to_bytes(self) -> bytes:
        return self._bytes


class Sent:
    """A fake publisher and session: what is put, by key."""

    def __init__(self) -> None:
        self.puts: list[tuple[str, bytes]] = []

    def put(self, *args: Any, **_kwargs: Any) -> None:
        key, payload = (args[0], args[1]) if len(args) == 2 else ("pub", args[0])
        self.puts.append((str(key), bytes(payload)))


class FakeQuery:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr, self.payload = key, FakeSample(key, payload)
        self.replies: list[Ack] = []

    def reply(self, _key: str, payload: bytes) -> None:
        self.replies.append(decode(payload, RUN, Ack))


def host(mode: str = "lockstep", duration: float | None = None,
         **cfg_args: Any) -> tuple[Host, Sent]:
    scen = override_run(parse_scenario(SCENARIO), duration=duration)
    cfg = AgentConfig(scenario=scen, agent_ids=(3,), laws=tuple(laws_for(scen, [3])),
                      run_id=RUN, mode=mode, **cfg_args)
    sent = Sent()
    h = Host(cfg, list(cfg.laws), sent, threading.Event())
    h._agent_pubs = {3: sent}
    return h, sent


def state(tick: int, final: bool = False) -> FakeSample:
    pos = np.array([[10.0 + 0.1 * tick, 0.0], [0.0, 0.0]])
    return FakeSample(KEYS.world_state, encode(State(RUN, tick, tick * 0.01, IDS, pos,
                                                     final=final)))


def drops(h: Host) -> dict[tuple[str, str, str], int]:
    return dict(h.drops.counts)


def test_lockstep_agent_answers_each_state_once_and_counts_a_replay() -> None:
    h, sent = host()
    first = state(0)
    for k in range(3):
        h.feed._on_whole(first if k == 0 else state(k))
    h.feed._on_whole(first)  # tick 0 captured and replayed
    h.feed._on_whole(state(1))
    ticks = [decode(p, RUN, Command).tick for _k, p in sent.puts]
    assert ticks == [0, 1, 2]  # one command per tick, none for the replays
    assert drops(h) == {(KEYS.world_state, "world", "replay"): 2}
    h.feed._on_whole(state(3))  # the world's next state is taken
    assert [decode(p, RUN, Command).tick for _k, p in sent.puts][-1] == 3



@pytest.mark.parametrize("law", ["product", "each"])
def test_per_agent_commands_carry_each_agents_own_counter(law: str) -> None:
    """A process hosting two agents that sends per-agent commands (no hosting block):
    each agent's commands are numbered 1, 2, 3 by its own counter (``Command.seq``),
    whether the two are computed as one product (the default law) or each through its
    own controller (another law)."""
    scen = parse_scenario(SCENARIO)
    extra = {} if law == "product" else {"law": lambda lw, measured:
                                         displacement_consensus(lw, measured)}
    cfg = AgentConfig(scenario=scen, agent_ids=IDS, laws=tuple(laws_for(scen, list(IDS))),
                      run_id=RUN, **extra)
    sent = Sent()
    h = Host(cfg, list(cfg.laws), sent, threading.Event())
    h._agent_pubs = {a: sent for a in IDS}
    assert h.host is None and h.ctl.batched == (law == "product")
    for k in range(3):
        h.feed._on_whole(state(k))
    cmds = [decode(p, RUN, Command) for _k, p in sent.puts]
    assert {a: [(c.tick, c.seq) for c in cmds if c.agent == a] for a in IDS} == \
        {a: [(0, 1), (1, 2), (2, 3)] for a in IDS}

def test_realtime_agent_keeps_its_newest_state_and_clock_under_a_replay() -> None:
    h, _sent = host("realtime")
    for k in (0, 1, 2):
        h.feed._on_whole(state(k))
    assert h._newest is not None and h._newest[0].tick == 2
    now = h.ctl.ctls[0].now
    h.feed._on_whole(state(0))
    assert h._newest[0].tick == 2 and h.ctl.ctls[0].now == now  # the old state is not observed
    assert drops(h) == {(KEYS.world_state, "world", "replay"): 1}


def test_a_control_message_is_taken_once() -> None:
    h, _sent = host()
    h.feed._on_whole(state(0))
    start = FakeSample(KEYS.world_control, encode(Control(RUN, "start", 0.0, "", 1)))
    h._on_control(start)
    h._on_control(start)  # replayed
    # a stop numbered as the start (a replay of a stop's bytes with an old seq): not taken
    h._on_control(FakeSample(KEYS.world_control, encode(Control(RUN, "stop", 0.0, "x", 1))))
    assert not h.stop.is_set()
    assert drops(h) == {(KEYS.world_control, "world", "replay"): 2}
    h._on_control(FakeSample(KEYS.world_control, encode(Control(RUN, "stop", 0.0, "end", 2))))
    assert h.stop.is_set()


def test_a_world_that_replaces_a_lost_one_starts_the_clock_over() -> None:
    """--on-world-loss wait: the new world's ticks and controls start from the beginning;
    only its token's appearance (which only a world may declare) forgets the old ones."""
    h, sent = host()
    for k in range(3):
        h.feed._on_whole(state(k))
    h._on_control(FakeSample(KEYS.world_control, encode(Control(RUN, "start", 0.0, "", 1))))
    h.feed._on_whole(state(0))
    assert drops(h) == {(KEYS.world_state, "world", "replay"): 1}
    h.world_came()
    h.feed._on_whole(state(0))
    h._on_control(FakeSample(KEYS.world_control, encode(Control(RUN, "start", 0.0, "", 1))))
    assert [decode(p, RUN, Command).tick for _k, p in sent.puts] == [0, 1, 2, 0]
    assert drops(h) == {(KEYS.world_state, "world", "replay"): 1}  # nothing more dropped


def token(up: bool) -> Any:
    """The world's liveliness token appearing (``up``) or going away, as zenoh says it."""
    import zenoh

    return type("Token", (), {"kind": zenoh.SampleKind.PUT if up else
                              zenoh.SampleKind.DELETE})()


def test_a_world_lost_again_gets_the_whole_timeout_again() -> None:
    """--on-world-loss wait, 1 s: the world goes, is back 0.1 s later and goes again; the
    agent leaves 1 s after the second loss, not when the first loss's second is up."""
    h, _sent = host(on_world_loss="wait", world_loss_timeout=1.0)
    h._on_world_alive(token(False))
    time.sleep(0.1)
    h._on_world_alive(token(True))
    time.sleep(0.1)
    second = time.monotonic()
    h._on_world_alive(token(False))
    assert h.stop.wait(5)
    assert time.monotonic() - second >= 1.0 - 0.01  # a timer fires no earlier than asked


def test_world_loss_counts_from_the_latest_loss() -> None:
    loss = WorldLoss(2.0)
    assert not loss.gone(100.0)  # never lost
    first = loss.lost(10.0)
    assert loss.goes_on(first) and not loss.gone(12.0) and loss.gone(12.5)
    loss.back()
    assert not loss.goes_on(first) and not loss.gone(20.0)
    second = loss.lost(13.0)
    assert not loss.goes_on(first) and loss.goes_on(second)
    assert not loss.gone(14.5) and loss.gone(15.5)


def inject(h: Host, payload: bytes) -> Ack:
    q = FakeQuery(KEYS.agent_inject(3), payload)
    h.agents[0].on_inject(q)
    assert len(q.replies) == 1
    return q.replies[0]


def test_an_injected_crash_is_answered_before_a_step_acts_on_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A crash injected live kills the agent's process at its next step. A state that
    arrives while the agent answers waits until the ack is handed over (both hold the
    host's lock), and the kill waits until :data:`~driftswarm.agents.node.ACK_FLUSH_S`
    after it, so that the ack leaves: the tool never has to ask again for a fault the
    agent took (a restarted process would not know the request's nonce, and would take
    it a second time)."""
    from driftswarm.agents.node import ACK_FLUSH_S

    h, _sent = host()
    h.feed._on_whole(state(0))
    killed: list[tuple[int, float]] = []
    monkeypatch.setattr(os, "kill", lambda _pid, sig: killed.append((sig, time.monotonic())))
    order: list[str] = []

    def step() -> None:
        h.feed._on_whole(state(1))
        order.append("step")

    stepper = threading.Thread(target=step)

    class Answering(FakeQuery):
        def reply(self, key: str, payload: bytes) -> None:
            stepper.start()  # the next state arrives while the agent answers
            stepper.join(0.3)
            order.append("reply")
            super().reply(key, payload)

    q = Answering(KEYS.agent_inject(3), encode(Inject(RUN, 0.0, {"kind": "crash", "at": 0.005})))
    h.agents[0].on_inject(q)
    stepper.join(5.0)
    assert order == ["reply", "step"] and q.replies[0].ok, (order, q.replies)
    # the step did act on it, after the answer, and gave the answer time to leave
    assert [sig for sig, _t in killed] == [signal.SIGKILL]
    assert killed[0][1] - h.acked_at >= ACK_FLUSH_S


def test_a_replayed_inject_is_refused_and_counted() -> None:
    h, sent = host()
    payload = encode(Inject(RUN, 0.0, {"kind": "scale", "value": 1.1, "at": 2.0}))
    assert inject(h, payload).ok
    faults = len(h.ctl.ctls[0].faults.faults)
    again = inject(h, payload)
    assert not again.ok and "replayed" in again.text
    assert len(h.ctl.ctls[0].faults.faults) == faults  # nothing more was applied
    assert drops(h) == {(KEYS.agent_inject(3), "inject", "replay"): 1}
    events = [k for k, _p in sent.puts if k == KEYS.agent_events(3)]
    assert len(events) == 1  # announced once
    # the same fault in a new request (a new nonce) is a request of its own
    assert inject(h, encode(Inject(RUN, 0.0, {"kind": "scale", "value": 1.1, "at": 3.0}))).ok


@pytest.mark.parametrize(("fault", "says"), [
    ({"kind": "scale", "value": 1.1, "at": 1000.0}, "fault.at = 1000 s is after the run's end"),
    ({"kind": "scale", "value": 1.1, "at": 1e308}, "is after the run's end"),
    ({"kind": "scale", "value": 1.1, "at": 1.0, "until": 11.0}, "fault.until = 11 s"),
    ({"kind": "scale", "value": 1.1, "duration": 1e308}, "fault.duration = 1e+308 s"),
])
def test_a_fault_outside_the_run_is_refused_in_the_ack(fault: dict[str, Any], says: str) -> None:
    h, sent = host()
    ack = inject(h, encode(Inject(RUN, 0.0, fault)))
    assert not ack.ok and says in ack.text and "the run lasts 10 s" in ack.text, ack.text
    assert "\n" not in ack.text
    assert not sent.puts and not h.ctl.ctls[0].faults.faults
    assert not drops(h)  # a refusal, not a malformed message


def test_the_bound_is_the_runs_duration_as_overridden() -> None:
    h, _sent = host(duration=2000.0)
    assert inject(h, encode(Inject(RUN, 0.0, {"kind": "scale", "value": 1.1,
                                              "at": 1000.0}))).ok


def test_inject_check_remembers_a_bounded_number_of_nonces() -> None:
    scen = parse_scenario(SCENARIO)
    chk = InjectCheck(scen, 10.0)
    chk.nonces = set(range(INJECTS_MAX - 1))
    chk.check(Inject(RUN, 0.0, {"kind": "scale", "value": 1.1, "at": 1.0}, -1), 3, 0.0)
    with pytest.raises(InjectRefused) as info:
        chk.check(Inject(RUN, 0.0, {"kind": "scale", "value": 1.1, "at": 1.0}, -2), 3, 0.0)
    assert info.value.reason == "budget"
    assert outside_run({"at": True, "until": "x"}, 1.0) is None  # not numbers: the fault's check
    assert outside_run({"at": -0.5}, 1.0) == ("at", -0.5)


class NullSink:
    def __getattr__(self, _name: str) -> Any:
        return lambda *a, **k: None


def test_the_viewer_shows_each_state_once_and_counts_replays_and_junk() -> None:
    view = SwarmView(parse_scenario(SCENARIO), RUN, NullSink(), every=0.0)
    for k in (0, 1, 2):
        view.dispatch(KEYS.world_state, state(k).to_bytes())
    view.dispatch(KEYS.world_state, state(1).to_bytes())
    view.dispatch(KEYS.world_state, b"\xc1junk")
    assert view.logged == 3 and view.prev is not None and view.prev.tick == 2
    assert view.dropped == {"replay": 1, "msgpack": 1}


def test_the_viewer_follows_a_world_that_replaces_a_lost_one() -> None:
    """A replacement world numbers its ticks from 0 again: once its liveliness token has
    appeared (only the world's identity can declare it), its states are shown, not
    dropped as replays of the lost world's."""
    view = SwarmView(parse_scenario(SCENARIO), RUN, NullSink(), every=0.0)
    for k in (0, 1, 2, 3):
        view.dispatch(KEYS.world_state, state(k).to_bytes())
    view.dispatch(KEYS.world_state, state(1).to_bytes())  # the lost world's, replayed
    assert view.dropped == {"replay": 1}
    view.world_up()
    for k in (0, 1):
        view.dispatch(KEYS.world_state, state(k).to_bytes())
    assert view.logged == 6 and view.prev is not None and view.prev.tick == 1
    assert view.dropped == {"replay": 1}


class LiveBus:
    """A fake session for the live viewer: it keeps the callbacks the viewer declares (on
    the run's keys, on the world's liveliness token), for the test to call."""

    def __init__(self) -> None:
        self.on_sample: Any = None
        self.on_world: Any = None
        bus = self

        class Liveliness:
            def declare_subscriber(self, _key: str, cb: Any, history: bool = False) -> Any:
                bus.on_world = cb
                return NullSink()

            def declare_token(self, _key: str) -> Any:
                return NullSink()

        self._liveliness = Liveliness()

    def declare_subscriber(self, _key: str, cb: Any) -> Any:
        self.on_sample = cb
        return NullSink()

    def liveliness(self) -> Any:
        return self._liveliness

    def world(self, up: bool) -> None:
        import zenoh

        kind = zenoh.SampleKind.PUT if up else zenoh.SampleKind.DELETE
        self.on_world(type("Token", (), {"kind": kind})())


def _live_viewer(bus: LiveBus, timeout: float, sink: Any = None
                 ) -> tuple[threading.Thread, dict[str, Any]]:
    """The live viewer's loop (:func:`~driftswarm.viz.view._follow`) on ``bus``, logging
    into ``sink`` (None: nothing), in a thread, once it has declared its subscribers;
    ``out`` gets its view and the time it ended."""
    out: dict[str, Any] = {}

    def follow() -> None:
        out["view"] = _follow(parse_scenario(SCENARIO), KEYS, sink or NullSink(), bus,
                              threading.Event(), 0.0, world_loss_timeout=timeout)
        out["ended"] = time.monotonic()

    t = threading.Thread(target=follow, daemon=True)
    t.start()
    deadline = time.monotonic() + 10
    while (bus.on_sample is None or bus.on_world is None) and time.monotonic() < deadline:
        time.sleep(0.01)
    return t, out


@pytest.mark.parametrize("final", [False, True])
def test_a_live_viewer_ends_when_its_world_is_gone(final: bool,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """The world's token goes away. After the final state the viewer ends at once; before
    it (the world's stop lost behind a cut link, say) it waits ``world_loss_timeout`` for
    a world to return, then ends and says so, instead of hanging."""
    bus = LiveBus()
    t, out = _live_viewer(bus, timeout=0.6)
    bus.world(up=True)
    for k in range(3):
        bus.on_sample(state(k, final=final and k == 2))
    gone = time.monotonic()
    bus.world(up=False)
    t.join(timeout=10)
    assert not t.is_alive() and out["view"].logged == 3
    waited = out["ended"] - gone
    err = capsys.readouterr().err
    if final:
        assert waited < 0.5 and "did not return" not in err
    else:
        assert 0.6 <= waited < 3.0 and "did not return within 0.6 s; ending" in err


def test_a_live_viewer_follows_a_world_that_returns_in_time() -> None:
    """The world's token goes and comes back within the timeout: the viewer goes on, and
    shows the new world's states (ticks from 0 again) until its stop."""
    bus = LiveBus()
    t, out = _live_viewer(bus, timeout=0.5)
    bus.world(up=True)
    bus.on_sample(state(0))
    bus.world(up=False)
    time.sleep(0.2)
    bus.world(up=True)
    time.sleep(0.6)  # past the timeout since the loss: the return cancelled it
    assert t.is_alive()
    bus.on_sample(state(0))
    bus.on_sample(FakeSample(KEYS.world_control, encode(Control(RUN, "stop", 0.01, "done",
                                                                seq=1))))
    t.join(timeout=10)
    assert not t.is_alive() and out["view"].logged == 2


class HeldSink(NullSink):
    """A sink whose first swarm step waits for ``release``: a viewer's logging thread
    falling behind."""

    def __init__(self) -> None:
        self.entered, self.release = threading.Event(), threading.Event()

    def swarm(self, *_a: Any, **_k: Any) -> None:
        self.entered.set()
        self.release.wait(30)


@pytest.mark.parametrize("end", ["token", "control"])
def test_an_overloaded_live_viewer_keeps_the_runs_end(end: str,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """The logging thread falls behind: the samples past the queue's bound are dropped and
    counted, and the run's end still ends the viewer: the world's token going away after
    the final state, queued before a flood (a marker pushed out of the queue left it
    waiting), or the world's stop after the flood (a control dropped as it came would)."""
    monkeypatch.setattr(view_module, "QUEUE_MAX", 50)
    bus, sink = LiveBus(), HeldSink()
    t, out = _live_viewer(bus, 60.0, sink)
    bus.world(up=True)
    bus.on_sample(state(0))
    assert sink.entered.wait(10)  # the logging thread holds on to state 0: the queue is empty
    for k in (1, 2):
        bus.on_sample(state(k, final=end == "token" and k == 2))
    if end == "token":
        bus.world(up=False)  # the run's end
    for _ in range(200):  # a flood
        bus.on_sample(state(1))
    if end == "control":
        bus.on_sample(FakeSample(KEYS.world_control, encode(Control(RUN, "stop", 0.02, "done",
                                                                    seq=1))))
    sink.release.set()
    t.join(timeout=10)
    assert not t.is_alive(), "the viewer missed the run's end"
    view = out["view"]
    assert view.logged == 3
    queued = 50 - (3 if end == "token" else 2)  # of the flood: the bound, less what came first
    assert view.dropped["overload"] == 200 - queued, view.dropped
    assert view.dropped["replay"] == queued  # the flood's states that were taken


class AskBus:
    """A fake tool session: each ``get`` answers with the next of ``answers`` (a list of
    acks, empty: no route to the agent, the query ends at once with no reply)."""

    def __init__(self, answers: list[list[Ack]]) -> None:
        self.answers, self.asked = answers, []

    def get(self, key: str, payload: bytes, timeout: float) -> list[Any]:
        self.asked.append((key, decode(payload, RUN, Inject).nonce, timeout))
        acks = self.answers.pop(0) if self.answers else []
        return [type("Reply", (), {"ok": FakeSample(key, encode(a))})() for a in acks]


def test_inject_asks_again_while_nothing_answers(capsys: pytest.CaptureFixture[str]) -> None:
    """No route to the agent yet (a link that just came back): the query ends at once with
    no reply, and ``inject`` asks again, the same request, until an answer or the timeout;
    a replay refusal after a retry is an earlier ask's lost answer, said as such."""
    from driftswarm.deploy.inject import RETRY_S, ask

    req = Inject(RUN, 0.0, {"kind": "scale", "value": 1.1})
    bus = AskBus([[], [], [Ack(RUN, 2.5, True, "injected: agent 3: scale")]])
    assert ask(bus, KEYS, 3, req, timeout=10.0) == 0
    assert len(bus.asked) == 3 and len({n for _, n, _ in bus.asked}) == 1  # one nonce
    assert all(t <= 10.0 for _, _, t in bus.asked)
    assert "acknowledged at t = 2.5 s" in capsys.readouterr().out
    chk = InjectCheck(parse_scenario(SCENARIO), 10.0)  # the agent's own refusal of a replay
    chk.check(req, 3, 0.0)
    with pytest.raises(InjectRefused) as info:
        chk.check(req, 3, 0.0)
    refusal = Ack(RUN, 2.5, False, str(info.value))
    assert ask(AskBus([[], [refusal]]), KEYS, 3, req, timeout=10.0) == 3
    assert "earlier attempt whose answer was lost" in capsys.readouterr().err
    assert ask(AskBus([[refusal]]), KEYS, 3, req, timeout=10.0) == 2  # asked once: a replay
    t0 = time.monotonic()
    never = AskBus([])
    assert ask(never, KEYS, 3, req, timeout=0.5) is None
    assert 0.5 <= time.monotonic() - t0 < 0.5 + 2 * RETRY_S + 0.5
    assert len(never.asked) >= 2
