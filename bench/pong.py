"""Zenoh loopback round trip between two Python processes, in the runtime's topology:
the measuring side hosts the router (like the world), the echo side is a client (like
an agent).

``python -m bench.pong serve ENDPOINT`` answers pings; :func:`round_trip` measures.
"""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np


def _conf(listen: str | None = None, connect: str | None = None):  # type: ignore[no-untyped-def]
    from deploy.bus import BusOptions, zenoh_config

    return zenoh_config(BusOptions(mode="router" if listen else "client",
                                   listen=(listen,) if listen else (),
                                   connect=(connect,) if connect else ()))


def serve(endpoint: str) -> None:
    """Echo ``bench/ping`` to ``bench/pong`` until stdin closes."""
    import zenoh

    with zenoh.open(_conf(connect=endpoint)) as s:
        pub = s.declare_publisher("bench/pong", express=True)
        s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload.to_bytes()))
        s.liveliness().declare_token("bench/ponger")
        sys.stdin.read()


def round_trip(count: int = 2000) -> dict[str, float]:
    """Median and p99 round trip (s) of a 100-byte message, measured now."""
    import zenoh

    from deploy.launch import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(_conf(listen=ep)) as s:
        got = threading.Event()
        up = threading.Event()
        s.declare_subscriber("bench/pong", lambda _smp: got.set())
        s.liveliness().declare_subscriber("bench/ponger", lambda _smp: up.set(), history=True)
        proc = subprocess.Popen([sys.executable, "-m", "bench.pong", "serve", ep],
                                stdin=subprocess.PIPE)
        try:
            if not up.wait(30):
                raise RuntimeError("pong process did not come up")
            pub = s.declare_publisher("bench/ping", express=True)
            lat = []
            payload = b"x" * 100
            for _ in range(count):
                got.clear()
                t0 = time.perf_counter()
                pub.put(payload)
                if not got.wait(2.0):
                    continue
                lat.append(time.perf_counter() - t0)
        finally:
            assert proc.stdin is not None
            proc.stdin.close()
            proc.wait(10)
    arr = np.array(lat[count // 10:])
    return {"p50": float(np.median(arr)), "p99": float(np.quantile(arr, 0.99))}


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "serve":
        serve(sys.argv[2])
    else:
        print(round_trip())
