"""Zenoh loopback round trips between Python processes, in the runtime's topology: the
measuring side hosts the router (like the world), the echo sides are clients (like
agents), with the runtime's settings (express publishers, callback subscribers).

- :func:`round_trip`: one echo process, one message there and back;
- :func:`fan_out`: ``n`` echo processes answer one message each, and the measuring side
  waits for all ``n`` answers: a lockstep tick with agents that do no work at all, i.e.
  the floor that Zenoh and Python set for a tick on this machine; given a scenario, each
  echo process first does one agent's own work of a tick (:func:`agent_work`), so the
  floor plus what the agents' computation costs in the same conditions.

``python -m bench.pong serve ENDPOINT INDEX`` answers pings; ``python -m bench.pong [N]``
measures.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from driftswarm.runtime.stats import summarize


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time (s) a process has used so far (None once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _conf(listen: str | None = None, connect: str | None = None):  # type: ignore[no-untyped-def]
    from driftswarm.runtime.bus import BusOptions, zenoh_config

    return zenoh_config(BusOptions(mode="router" if listen else "client",
                                   listen=(listen,) if listen else (),
                                   connect=(connect,) if connect else ()))


def agent_work(scenario: str, index: int) -> Callable[[], None]:
    """What one agent computes per lockstep tick, without its node: decode and validate
    a state of the scenario's n agents, check its tick, observe it, step the agent's
    law, encode the command (agent ``index mod n``, random positions)."""
    from driftswarm.agents.core import AgentController, TickGuard
    from driftswarm.schema.codec import decode, encode
    from driftswarm.schema.messages import State
    from driftswarm.schema.scenario import load_scenario
    from driftswarm.theory.local import local_laws
    from driftswarm.theory.model import build_model

    scen = load_scenario(scenario)
    ids = tuple(scen.ids)
    laws = local_laws(build_model(scen), list(ids))
    ctl = AgentController(laws[index % len(ids)], "bench", {a: i for i, a in enumerate(ids)},
                          [])
    guard = TickGuard(scen.run.dt)
    state = encode(State("bench", 0, 0.0, ids,
                         np.random.default_rng(index).normal(size=(len(ids), scen.dim))))

    def work() -> None:
        st = decode(state, "bench", State, dim=scen.dim, ids=ids)
        guard.check(st.tick, st.t, time.monotonic())
        ctl.observe(st)
        out = ctl.step(st, 0.0)
        assert out is not None
        encode(out)  # type: ignore[arg-type]

    return work


def serve(endpoint: str, index: int, scenario: str | None = None) -> None:
    """Echo ``bench/ping`` to ``bench/pong/<index>`` until stdin closes; with
    ``scenario``, do one agent's work (:func:`agent_work`) before each echo."""
    import zenoh

    work = agent_work(scenario, index) if scenario else None
    with zenoh.open(_conf(connect=endpoint)) as s:
        pub = s.declare_publisher(f"bench/pong/{index}", express=True)

        def echo(smp: object) -> None:
            payload = smp.payload.to_bytes()  # type: ignore[attr-defined]
            if work is not None:
                work()
            pub.put(payload)

        s.declare_subscriber("bench/ping", echo)
        s.liveliness().declare_token(f"bench/ponger/{index}")
        sys.stdin.read()


def fan_out(n: int, count: int = 2000, scenario: str | None = None) -> dict[str, float]:
    """Median and p99 (s) of: publish one 100-byte message, receive all ``n`` echoes;
    ``echo_cpu``: CPU time (s) one echo process spends per message, mean over them;
    ``pinger_cpu``: CPU time (s) this process (the router, as the world is) spends per
    round, every thread;
    ``rate``: rounds per second over the whole timed loop (every round, timed-out ones
    included, and the loop's own time between rounds), as a run's ticks per second are;
    ``timeouts``: rounds not complete within 2 s (left out of the quantiles).

    The first tenth of the samples is discarded (warm-up). Every echo process is
    stopped (stdin closed, then killed after 10 s) before this returns.

    It is one function of ~70 lines on purpose: the two callbacks, the echo processes
    and the timing loop share one session, one condition and the round's tag, and the
    ``finally`` that stops the processes must cover all of them.
    """
    import zenoh

    from driftswarm.deploy.launch_plan import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(_conf(listen=ep)) as s:
        cond = threading.Condition()
        got = [0]
        current = [b""]
        up: set[str] = set()

        def on_pong(smp: object) -> None:
            tag = smp.payload.to_bytes()[:8]  # type: ignore[attr-defined]
            with cond:
                if tag == current[0]:  # a late echo of an earlier round does not count
                    got[0] += 1
                    if got[0] >= n:
                        cond.notify()

        def on_up(smp: object) -> None:
            with cond:
                up.add(str(smp.key_expr))  # type: ignore[attr-defined]
                cond.notify()

        s.declare_subscriber("bench/pong/*", on_pong)
        s.liveliness().declare_subscriber("bench/ponger/*", on_up, history=True)
        procs = [subprocess.Popen([sys.executable, "-m", "bench.pong", "serve", ep, str(i),
                                   *([scenario] if scenario else [])],
                                  stdin=subprocess.PIPE) for i in range(n)]
        lat: list[float] = []
        timeouts = 0
        try:
            with cond:
                if not cond.wait_for(lambda: len(up) >= n, timeout=60):
                    raise RuntimeError(f"only {len(up)} of {n} echo processes came up")
            pub = s.declare_publisher("bench/ping", express=True)
            cpu0 = [cpu_seconds(p.pid) or 0.0 for p in procs]
            own0 = time.process_time()
            loop0 = time.perf_counter()
            for seq in range(count):
                tag = seq.to_bytes(8, "little")
                with cond:
                    got[0] = 0
                    current[0] = tag
                t0 = time.perf_counter()
                pub.put(tag + b"x" * 92)  # 100 bytes
                with cond:
                    if not cond.wait_for(lambda: got[0] >= n, timeout=2.0):
                        timeouts += 1
                        continue
                lat.append(time.perf_counter() - t0)
            loop_s = time.perf_counter() - loop0
            own1 = time.process_time()
            cpu1 = [cpu_seconds(p.pid) or 0.0 for p in procs]
        finally:
            for p in procs:
                assert p.stdin is not None
                p.stdin.close()
            for p in procs:
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    st = summarize(lat[count // 10:])
    return {"p50": st["p50"], "p99": st["p99"], "rate": count / loop_s,
            "echo_cpu": float(np.mean(np.subtract(cpu1, cpu0))) / count,
            "pinger_cpu": (own1 - own0) / count, "timeouts": timeouts}


def pipe_ping_pong(same_core: bool, count: int = 5000) -> float:
    """Round trip (s) of one byte between two processes over pipes, both on one core or
    on two: what waking a sleeping process costs on this machine, Zenoh aside."""
    cores = sorted(os.sched_getaffinity(0))
    r1, w1 = os.pipe()
    r2, w2 = os.pipe()
    pid = os.fork()
    if pid == 0:  # the echo side
        os.sched_setaffinity(0, {cores[0]})
        for _ in range(count):
            os.read(r1, 1)
            os.write(w2, b"x")
        os._exit(0)
    old = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {cores[0] if same_core or len(cores) == 1 else cores[1]})
    try:
        t0 = time.perf_counter()
        for _ in range(count):
            os.write(w1, b"x")
            os.read(r2, 1)
        return (time.perf_counter() - t0) / count
    finally:
        os.waitpid(pid, 0)
        os.sched_setaffinity(0, old)
        for fd in (r1, w1, r2, w2):
            os.close(fd)


def round_trip(count: int = 2000) -> dict[str, float]:
    """Median and p99 round trip (s) of a 100-byte message to one echo process."""
    return fan_out(1, count)


if __name__ == "__main__":
    if len(sys.argv) in (4, 5) and sys.argv[1] == "serve":
        serve(sys.argv[2], int(sys.argv[3]), *sys.argv[4:])
    else:
        print(fan_out(int(sys.argv[1]) if len(sys.argv) > 1 else 1))
