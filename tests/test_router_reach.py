"""A deployment's TLS router under idle unauthenticated connections held to its router
port (each reopened as the router drops it): another host's router still links to it over
mutual TLS, and a message of that host's agent reaches the world's host.

The connections are held for 3 s, inside the TLS handshake timeout
(:data:`~driftswarm.runtime.bus.TLS_HANDSHAKE_TIMEOUT_MS`): Zenoh's TLS listener drops an
idle connection only when its handshake times out, not after ``accept_timeout``, and it
sleeps 100 ms after every failed handshake, so what happens once they time out takes a
minute to measure: ``DRIFTSWARM_TEST_IDLE_HOLD=65`` holds them past the timeout
(docs/security.md has the numbers). The test asserts
the link within 30 s (the issue's target is 10 s; the margin is for a loaded machine) and
prints how long it took."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from driftswarm.deploy.bundle import Deployment, plan_deployment, write_bundles
from driftswarm.deploy.hosts import parse_hosts
from driftswarm.deploy.launch_plan import free_port
from driftswarm.runtime.bus import (
    ACCEPT_TIMEOUT_MS,
    ATTEMPT_S,
    BusOptions,
    close_session,
    join,
    listening,
    zenoh_config,
)
from driftswarm.schema.codec import encode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Command
from driftswarm.schema.scenario import Scenario, load_scenario
from tests.flood import IdleConnections
from tests.procs import CLI, ROOT, ProcessGroup, fresh_run_id, wait_for

pytestmark = pytest.mark.multiprocess
IDLE = int(os.environ.get("DRIFTSWARM_TEST_IDLE", "100"))
HOLD = float(os.environ.get("DRIFTSWARM_TEST_IDLE_HOLD", "3"))
"""Seconds the idle connections are held before the other host's router starts."""


def _session(path: Path) -> Any:
    import zenoh

    conf = zenoh.Config.from_file(str(path))
    conf.insert_json5("connect/timeout_ms", "30000")
    return zenoh.open(conf)


def _router(bundle: Path, run_id: str) -> list[str]:
    """``driftswarm router`` started in its bundle directory, as start.sh starts it (the
    group is killed with the test; ``run_id`` names the shell for the record)."""
    return ["sh", "-c", 'cd "$1" && shift && exec "$@"', run_id, str(bundle), *CLI,
            "router", "--zenoh-config", "secrets/router.json5"]


def _two_hosts(tmp_path: Path, tag: str) -> tuple[Scenario, int, Deployment, dict[str, Path]]:
    """The paper tree deployed on two hosts on loopback: the world's ``a`` and ``b`` with
    every agent; (scenario, ``a``'s TLS router port, deployment, bundle directories)."""
    scen = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    ports = [free_port() for _ in range(4)]
    hosts = parse_hosts({"world": "a", "hosts": [
        {"name": "a", "address": "127.0.0.1", "router_port": ports[0], "client_port": ports[1]},
        {"name": "b", "address": "127.0.0.1", "router_port": ports[2], "client_port": ports[3],
         "agents": list(scen.ids)}]}, scen)
    dep = plan_deployment(scen, hosts, fresh_run_id(tag))
    return scen, ports[0], dep, write_bundles(dep, tmp_path / "out")


def _put_until(agent: Any, keys: Keys, scen: Scenario, got: threading.Event) -> None:
    """Put the first agent's command every 0.1 s until ``got`` is set (at most 30 s)."""
    aid = scen.ids[0]
    cmd = encode(Command(keys.run, aid, 0, 0.0, np.zeros(scen.dim)))
    deadline = time.monotonic() + 30.0
    while not got.is_set() and time.monotonic() < deadline:
        agent.put(keys.agent_cmd(aid), cmd)
        got.wait(0.1)


def test_a_tls_router_links_and_delivers_under_idle_connections(tmp_path: Path) -> None:
    scen, port, dep, dirs = _two_hosts(tmp_path, "tlsreach")
    run_id = dep.run_id
    got = threading.Event()
    keys = dep.keys
    with ProcessGroup() as group:
        group(_router(dirs["a"], run_id), run_id)
        with _session(dirs["a"] / "secrets" / "world.json5") as world:
            world.declare_subscriber(keys.agent_cmd(scen.ids[0]), lambda _s: got.set())
            idle = IdleConnections("127.0.0.1", port, IDLE)
            try:
                wait_for(lambda: idle.open >= IDLE, 30, "the idle connections")
                time.sleep(HOLD)  # held in the TLS handshake (measuring, not coordinating)
                t0 = time.monotonic()
                group(_router(dirs["b"], run_id), run_id)
                name = next(i.name for i in dep.identities["b"] if i.role == "agent")
                with _session(dirs["b"] / "secrets" / f"{name}.json5") as agent:
                    _put_until(agent, keys, scen, got)
                    delivered = time.monotonic() - t0
                reopened = idle.reopened
            finally:
                idle.close()
    print(f"{IDLE} idle connections held {HOLD:g} s to the TLS router port ({reopened} "
          f"reopened): another host's router linked and delivered in {delivered:.2f} s")
    assert got.is_set() and delivered < 30.0, delivered
    assert json.loads((dirs["a"] / "secrets" / "router.json5").read_text())["transport"][
        "unicast"]["accept_timeout"] == ACCEPT_TIMEOUT_MS


@pytest.mark.parametrize("count", [100, 300])
def test_a_tool_injects_across_a_tls_router_under_idle_connections(tmp_path: Path,
                                                                   count: int) -> None:
    """Two hosts' routers linked over mutual TLS, then ``count`` idle unauthenticated
    connections held to the world host's TLS router port for ``HOLD`` s (reopened as they
    are dropped):
    the operator's tool on the world's host injects into an agent on the other host, and
    the agent's acknowledgement is back within 10 s. The agent is a session of its own
    identity answering its ``inject`` as an agent does (:func:`driftswarm.deploy.inject.ask`
    asks it, as ``driftswarm inject`` does)."""
    from driftswarm.deploy.inject import ask
    from driftswarm.schema.messages import Ack, Inject

    scen, port, dep, dirs = _two_hosts(tmp_path, "tlsinject")
    run_id = dep.run_id
    keys, aid = dep.keys, scen.ids[0]
    name = next(i.name for i in dep.identities["b"] if i.role == "agent" and aid in i.agents)
    linked = threading.Event()
    with ProcessGroup() as group:
        group(_router(dirs["a"], run_id), run_id)
        group(_router(dirs["b"], run_id), run_id)
        with _session(dirs["a"] / "secrets" / "world.json5") as world, \
                _session(dirs["b"] / "secrets" / f"{name}.json5") as agent:
            world.declare_subscriber(keys.agent_cmd(aid), lambda _s: linked.set())
            _put_until(agent, keys, scen, linked)  # until the routers have linked
            assert linked.is_set(), "the routers did not link"

            def answer(query: Any) -> None:
                query.reply(str(query.key_expr), encode(Ack(run_id, 1.0, True, "injected")))

            queryable = agent.declare_queryable(keys.agent_inject(aid), answer)
            idle = IdleConnections("127.0.0.1", port, count)
            try:
                wait_for(lambda: idle.open >= count, 30, "the idle connections")
                time.sleep(HOLD)  # held in the TLS handshake (measuring, not coordinating)
                with _session(dirs["a"] / "secrets" / "tool-a.json5") as tool:
                    t0 = time.monotonic()
                    code = ask(tool, keys, aid, Inject(run_id, 0.0, {"kind": "scale",
                                                                     "value": 1.1}), 10.0)
                    took = time.monotonic() - t0
                held = idle.open
            finally:
                idle.close()
                queryable.undeclare()
    print(f"{count} idle connections to the TLS router port: inject acknowledged in "
          f"{took:.2f} s")
    assert code == 0 and took < 10.0, took
    assert held >= count - 5


@contextlib.contextmanager
def _delayed(to_port: int, delay: float) -> Iterator[int]:
    """A delay proxy (:func:`driftswarm.deploy.delay.serve`) in a thread of this process
    in front of ``127.0.0.1:to_port``; yields the port to connect to."""
    from driftswarm.deploy.delay import serve

    front = free_port()
    stop = asyncio.Event()
    loops: list[asyncio.AbstractEventLoop] = []

    async def proxy() -> None:
        loops.append(asyncio.get_running_loop())
        await serve(("127.0.0.1", front), ("127.0.0.1", to_port), delay, stop)

    thread = threading.Thread(target=asyncio.run, args=(proxy(),), daemon=True)
    thread.start()
    try:
        wait_for(lambda: listening((f"tcp/127.0.0.1:{front}",), 0.2) is not None, 10,
                 "the delay proxy")
        yield front
    finally:
        loops[0].call_soon_threadsafe(stop.set)
        thread.join(timeout=10)


def _router_session(port: int, accept_timeout_ms: int | None = None) -> Any:
    """A router of a run's settings (:data:`~driftswarm.runtime.bus.ROUTER_REACHABLE`) on
    ``127.0.0.1:port``, in this process; ``accept_timeout_ms`` overrides its timeout."""
    import zenoh

    extra = () if accept_timeout_ms is None else (
        ("transport/unicast/accept_timeout", str(accept_timeout_ms)),)
    return zenoh.open(zenoh_config(BusOptions(mode="router", listen=(f"tcp/127.0.0.1:{port}",),
                                              extra=extra)))


@pytest.mark.multiprocess
@pytest.mark.timeout(120)
@pytest.mark.parametrize(("delay", "accept_timeout_ms"), [(0.75, None), (1.5, None), (0.75, 2000)],
                         ids=["3-s-handshake", "6-s-handshake", "2-s-timeout"])
def test_a_session_whose_handshake_takes_seconds_joins(delay: float,
                                                        accept_timeout_ms: int | None) -> None:
    """A client ``delay`` s away each way (its handshake, two round trips, takes 4 x delay
    s, as it can on a slow link or a machine where every process waits for a core) joins a
    run's router the way every process joins (:func:`~driftswarm.runtime.bus.join`), and
    its token reaches the router: 3 s, and 6 s, longer than a client's progress interval
    (an attempt lasts as long as the router waits, :data:`~driftswarm.runtime.bus.ATTEMPT_S`;
    with 5 s attempts the 6 s one never joined). With a 2 s accept timeout (this project's
    before) the 3 s client never joins: every attempt is dropped midway."""
    port = free_port()
    seen = threading.Event()
    with _router_session(port, accept_timeout_ms) as router, _delayed(port, delay) as front:
        router.liveliness().declare_subscriber("slow/*", lambda _s: seen.set(), history=True)
        opts = BusOptions(connect=(f"tcp/127.0.0.1:{front}",),
                          connect_timeout=30.0 if accept_timeout_ms is None else 6.0)
        t0 = time.monotonic()
        if accept_timeout_ms is not None:
            with pytest.raises(SystemExit):
                join(opts, "driftswarm test")
            assert not seen.is_set()
            return
        session = join(opts, "driftswarm test")
        try:
            joined = time.monotonic() - t0
            token = session.liveliness().declare_token("slow/client")
            assert seen.wait(10.0), "the client's token never reached the router"
            token.undeclare()
        finally:
            close_session(session, None)
    print(f"joined through {delay:g} s each way in {joined:.1f} s")
    assert 4 * delay <= joined < ATTEMPT_S, joined


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_router_drops_idle_connections_after_its_accept_timeout() -> None:
    """``IDLE`` unauthenticated connections to a run's router: each dropped after
    :data:`~driftswarm.runtime.bus.ACCEPT_TIMEOUT_MS` (and reopened), and while they are
    held a new session joins at once (``accept_pending`` is far above them)."""
    import zenoh

    port = free_port()
    with _router_session(port):
        idle = IdleConnections("127.0.0.1", port, IDLE)
        try:
            wait_for(lambda: idle.open >= IDLE, 30, "the idle connections")
            t_open = time.monotonic()
            t0 = time.monotonic()
            with zenoh.open(zenoh_config(BusOptions(connect=(f"tcp/127.0.0.1:{port}",)))):
                join_s = time.monotonic() - t0
            wait_for(lambda: idle.reopened >= IDLE, 60, "the router to drop them")
            dropped = time.monotonic() - t_open
        finally:
            idle.close()
    print(f"{IDLE} idle connections dropped after {dropped:.1f} s; a new session joined "
          f"in {join_s:.2f} s while they were held")
    assert join_s < 5.0, join_s
    assert ACCEPT_TIMEOUT_MS / 1000 - 1.0 <= dropped < ACCEPT_TIMEOUT_MS / 1000 + 5.0, dropped
