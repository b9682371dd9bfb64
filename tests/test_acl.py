"""The run's access-control policy in a real Zenoh router (in this process, on loopback):
what each identity's messages reach, counted at a probe that may read everything.

The router is configured exactly as ``driftswarm run`` configures the world's
(:func:`~driftswarm.deploy.access.write_run_secrets`), with one more subject, ``probe``,
allowed to subscribe to ``**``: it sees whatever the router lets through from anyone,
inside the run's prefix or outside it. Every negative count is closed by a barrier: a
message the same sender may send, sent last on the same link (Zenoh keeps a link's
order), so once the probe holds it, everything sent before it has been decided.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from driftswarm.deploy.access import (
    Subject,
    access_control,
    client_config,
    grant,
    plan_access,
    router_config,
    write_run_secrets,
)
from driftswarm.deploy.launch_plan import free_port
from driftswarm.schema.keys import Keys
from tests.procs import fresh_run_id, wait_for

pytestmark = pytest.mark.multiprocess
REFUSE_MS = 500


def _open(conf: dict[str, Any] | Path, timeout_ms: int = 10_000) -> Any:
    import zenoh

    c = zenoh.Config.from_file(str(conf)) if isinstance(conf, Path) \
        else zenoh.Config.from_json5(json.dumps(conf))
    c.insert_json5("connect/timeout_ms", str(timeout_ms))
    return zenoh.open(c)


class Seen:
    """Counts of samples per key, as a subscriber callback."""

    def __init__(self) -> None:
        self.keys: Counter[str] = Counter()

    def __call__(self, sample: Any) -> None:
        self.keys[str(sample.key_expr)] += 1


@pytest.fixture
def net(tmp_path: Path) -> Iterator[dict[str, Any]]:
    """A router with the run's policy plus a probe; the run's agents are 3 and 5."""
    run = fresh_run_id("acl")
    ep = f"tcp/127.0.0.1:{free_port()}"
    access = plan_access(run, [[3], [5]])
    paths = write_run_secrets(tmp_path / run, access, ep)
    probe = Subject("probe", usernames=("probe",))
    dictionary = tmp_path / "users-with-probe.txt"
    dictionary.write_text(access.dictionary() + "probe:probe-pw\n")
    policy = access_control([*access.grants(), grant(probe, subscribe=["**"])])
    router = _open(router_config([ep], dictionary, policy))
    sessions = [router]
    try:
        world_view, probe_view = Seen(), Seen()
        router.declare_subscriber(Keys(run).everything, world_view)  # as the world does
        probe_s = _open({**client_config([ep], None),
                         "transport": {"auth": {"usrpwd": {"user": "probe",
                                                           "password": "probe-pw"}}}})
        sessions.append(probe_s)
        probe_s.declare_subscriber("**", probe_view)

        def session(name: str) -> Any:
            s = _open(paths[name])
            sessions.append(s)
            return s

        yield {"keys": Keys(run), "ep": ep, "paths": paths, "access": access, "router": router,
               "session": session, "world": world_view, "probe": probe_view}
    finally:
        for s in reversed(sessions):
            s.close()


def _subscribed(net: dict[str, Any], session: Any) -> Seen:
    """Subscribe ``session`` to the world's state (every identity but the tool and the
    restarter may) and wait until a state the router publishes arrives: the declarations
    ``session`` made before this one have then been decided by the router (one link, in
    order)."""
    k: Keys = net["keys"]
    seen = Seen()
    session.declare_subscriber(k.world_state, seen)
    router = net["router"]

    def arrived() -> bool:
        router.put(k.world_state, b"state")
        return seen.keys[k.world_state] > 0

    wait_for(arrived, 10, "the subscription to take effect")
    return seen


def _barrier(net: dict[str, Any], sender: Any, key: str) -> None:
    """Put a barrier on ``key`` (allowed to ``sender``) and wait until the probe holds it."""
    before = net["probe"].keys[key]
    sender.put(key, b"barrier")
    wait_for(lambda: net["probe"].keys[key] > before, 10, f"the barrier on {key}")


def test_sessions_without_valid_credentials_are_refused(net: dict[str, Any]) -> None:
    import zenoh

    ep = net["ep"]
    ident = net["access"].get("agent-3")
    wrong = {**client_config([ep], ident),
             "transport": {"auth": {"usrpwd": {"user": ident.name, "password": "wrong"}}}}
    unknown = {**client_config([ep], ident),
               "transport": {"auth": {"usrpwd": {"user": "mallory", "password": ident.password}}}}
    for conf in (client_config([ep], None), wrong, unknown):
        with pytest.raises(zenoh.ZError):
            _open(conf, REFUSE_MS).close()
    net["session"]("agent-3")  # the right credentials join the same router


def test_an_agent_puts_on_its_own_keys_only(net: dict[str, Any]) -> None:
    k: Keys = net["keys"]
    a3 = net["session"]("agent-3")
    outside = ["elsewhere/x", f"driftswarm/{k.run}-other/agent/3/cmd"]
    forged = {k.agent_cmd(5): 1000, k.agent_events(5): 10, k.world_state: 10,
              k.world_control: 10, k.world_events: 10, f"{k.prefix}/junk/x": 10,
              f"{k.prefix}/agent/999/cmd": 10, **dict.fromkeys(outside, 10)}
    for key, n in forged.items():
        for i in range(n):
            a3.put(key, b"forged %d" % i)
    for i in range(5):
        a3.put(k.agent_cmd(3), b"own %d" % i)
    _barrier(net, a3, k.agent_events(3))
    for view in ("probe", "world"):
        seen = net[view].keys
        assert {key: seen[key] for key in forged} == dict.fromkeys(forged, 0), view
        assert seen[k.agent_cmd(3)] == 5, view  # its own keys get through, to both


def test_an_agent_cannot_read_another_agents_keys(net: dict[str, Any]) -> None:
    k: Keys = net["keys"]
    a3, a5 = net["session"]("agent-3"), net["session"]("agent-5")
    viewer = net["session"]("viewer")
    spy, viewed = Seen(), Seen()
    for expr in (k.agent_cmd(5), f"{k.prefix}/agent/*/cmd", k.everything):
        a3.declare_subscriber(expr, spy)
    _subscribed(net, a3)
    viewer.declare_subscriber(k.everything, viewed)
    _subscribed(net, viewer)
    for i in range(20):
        a5.put(k.agent_cmd(5), b"cmd %d" % i)
    _barrier(net, a5, k.agent_events(5))
    assert net["probe"].keys[k.agent_cmd(5)] == 20
    wait_for(lambda: viewed.keys[k.agent_events(5)] >= 1, 10, "the viewer to see the barrier")
    assert viewed.keys[k.agent_cmd(5)] == 20  # the read-only viewer reads it all
    # agent 3's subscriptions were refused: only the world's state, which its allowed
    # subscription brings into its session, reaches its other subscribers there
    assert set(spy.keys) <= {k.world_state}
    assert viewed.keys[k.world_state] > 0 and viewed.keys[k.agent_events(5)] == 1


def test_the_tool_can_inject_but_cannot_publish(net: dict[str, Any]) -> None:
    k: Keys = net["keys"]
    a3 = net["session"]("agent-3")
    a3.declare_queryable(k.agent_inject(3), lambda q: q.reply(k.agent_inject(3), b"ack"))
    a3.declare_queryable(k.agent_info(3), lambda q: q.reply(k.agent_info(3), b"info"))
    tool, a5 = net["session"]("tool"), net["session"]("agent-5")
    for i in range(100):
        tool.put(k.agent_cmd(3), b"tool cmd %d" % i)
        tool.put(k.world_control, b"tool stop %d" % i)

    def answers(s: Any, key: str, timeout: float) -> list[bytes]:
        return [r.ok.payload.to_bytes() for r in s.get(key, timeout=timeout) if r.ok]

    # the router decides the tool's puts before its query (one link, in order), so
    # after the reply a barrier from agent 3 reaches the probe behind any of them
    assert answers(tool, k.agent_inject(3), 10.0) == [b"ack"]
    _barrier(net, a3, k.agent_events(3))
    assert net["probe"].keys[k.agent_cmd(3)] == 0 and net["probe"].keys[k.world_control] == 0
    assert answers(tool, k.agent_info(3), 0.5) == []  # inject and nothing else
    assert answers(a5, k.agent_inject(3), 0.5) == []  # agents do not inject each other
