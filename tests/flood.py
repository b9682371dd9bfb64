"""A garbage flooder for tests: malformed messages on every key of a run; and
:class:`IdleConnections`, unauthenticated TCP connections held open to a router.

``python -m tests.flood ENDPOINT RUN_ID IDS COUNT OUT_JSON`` waits for the world's and
every agent's liveliness token, publishes COUNT malformed messages spread over every key of the run,
and writes what it sent (per key) and when it finished (wall clock) to OUT_JSON.
"""

from __future__ import annotations

import json
import math
import sys
import threading
import time
from collections import Counter

import msgpack
import numpy as np


def garbage(kind: int, run: str, rng: np.random.Generator, dim: int) -> bytes:
    """One malformed payload of a given flavour."""
    good_vec = np.zeros(dim).tobytes()
    flavours = [
        lambda: bytes(rng.integers(0, 256, int(rng.integers(1, 40)), dtype=np.uint8)),  # not msgpack
        lambda: b"\xc1",
        lambda: msgpack.packb({"v": 99, "type": "cmd", "run": run, "t": 0.0}),  # version
        lambda: msgpack.packb({"v": 1, "type": "cmd", "run": "other-run", "t": 0.0, "agent": 1,
                               "tick": 0, "u": good_vec, "age": 0.0, "seq": 0}),  # another run
        lambda: msgpack.packb({"v": 1, "type": "cmd", "run": run, "t": math.nan, "agent": 1,
                               "tick": 0, "u": good_vec, "age": 0.0, "seq": 0}),  # NaN
        lambda: msgpack.packb({"v": 1, "type": "cmd", "run": run, "t": 0.0, "agent": 1,
                               "tick": 0, "u": np.array([np.inf] * dim).tobytes(), "age": 0.0,
                               "seq": 0}),  # inf
        lambda: msgpack.packb({"v": 1, "type": "cmd", "run": run, "t": 0.0, "agent": 1,
                               "tick": 0, "u": np.zeros(dim + 1).tobytes(), "age": 0.0,
                               "seq": 0}),  # wrong length
        lambda: msgpack.packb({"v": 1, "type": "cmd", "run": run, "t": 0.0, "agent": 999,
                               "tick": 0, "u": good_vec, "age": 0.0, "seq": 0}),  # unknown id
        lambda: msgpack.packb({"v": 1, "type": "state", "run": run, "t": 0.0, "tick": 0,
                               "ids": [1], "m": dim, "p": b"", "final": False}),  # bad state
        lambda: msgpack.packb([1, 2, 3]),  # wrong schema
    ]
    return bytes(flavours[kind % len(flavours)]())


class IdleConnections:
    """``count`` TCP connections to ``host:port`` that never say anything (no zenoh
    handshake, no credentials), each reopened as soon as the router drops it: what an
    attacker without credentials can hold against a router.

    A thread keeps them open until :meth:`close`; :attr:`reopened` counts the
    connections the router dropped (and that were opened again).
    """

    def __init__(self, host: str, port: int, count: int) -> None:
        import selectors
        import socket

        self.addr, self.count = (host, port), count
        self.reopened = 0
        self.refused = 0
        self._socket = socket
        self._sel = selectors.DefaultSelector()
        self._stop = threading.Event()
        for _ in range(count):
            self._open()
        self._thread = threading.Thread(target=self._hold, name="idle-conns", daemon=True)
        self._thread.start()

    def _open(self) -> None:
        import selectors

        s = self._socket.socket(self._socket.AF_INET, self._socket.SOCK_STREAM)
        try:
            s.connect(self.addr)
        except OSError:
            self.refused += 1
            s.close()
            return
        s.setblocking(False)
        self._sel.register(s, selectors.EVENT_READ)

    @property
    def open(self) -> int:
        return len(self._sel.get_map())

    def _hold(self) -> None:
        while not self._stop.is_set():
            for key, _ in self._sel.select(timeout=0.05):
                sock = key.fileobj
                try:
                    data = sock.recv(4096)  # type: ignore[union-attr]
                except OSError:
                    data = b""
                if not data:  # dropped by the router: open another one
                    self._sel.unregister(sock)
                    sock.close()  # type: ignore[union-attr]
                    self.reopened += 1
            while self.open < self.count and not self._stop.is_set():
                self._open()
                if self.refused > 10 * self.count:
                    return

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        for key in list(self._sel.get_map().values()):
            key.fileobj.close()  # type: ignore[union-attr]
        self._sel.close()


def main() -> None:
    import zenoh

    from driftswarm.runtime.bus import BusOptions, zenoh_config
    from driftswarm.schema.keys import Keys

    endpoint, run, ids_s, count_s, out = sys.argv[1:6]
    ids = [int(x) for x in ids_s.split(",")]
    count = int(count_s)
    keys = Keys(run)
    targets = [keys.world_state, keys.world_control, keys.world_events,
               f"{keys.prefix}/agent/999/cmd", f"{keys.prefix}/agent/x/cmd",
               f"{keys.prefix}/nowhere/at/all"]
    for a in ids:
        targets += [keys.agent_cmd(a), keys.agent_events(a)]
    rng = np.random.default_rng(7)
    sent: Counter[str] = Counter()
    with zenoh.open(zenoh_config(BusOptions(connect=(endpoint,)))) as s:
        up = threading.Event()
        alive: set[str] = set()

        def on_token(smp: zenoh.Sample) -> None:
            key = str(smp.key_expr)
            found = keys.alive_of(key)
            alive.add(key if found is None else str(found[0]))
            if keys.world_alive in alive and all(str(a) in alive for a in ids):
                up.set()

        # flood once the world and every agent are up, so every listener sees it all
        s.liveliness().declare_subscriber(keys.world_alive, on_token, history=True)
        s.liveliness().declare_subscriber(keys.all_agent_alive, on_token, history=True)
        s.liveliness().declare_subscriber(keys.all_host_alive, on_token, history=True)
        if not up.wait(120):
            raise SystemExit("the run never came up")
        pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                for k in targets}
        for i in range(count):
            key = targets[i % len(targets)]
            pubs[key].put(garbage(i // len(targets), run, rng, 2))
            sent[key] += 1
        # put() only queues (thousands fit in a batch); closing the session right away
        # discards what is still queued. A query to the world travels behind the puts
        # on the same link, so its reply means every garbage message has left this
        # process and reached the world's router
        if not any(r.ok is not None for r in s.get(keys.world_info, timeout=60,
                                                   priority=zenoh.Priority.DATA)):
            raise SystemExit("the world did not answer after the flood")
        finished = time.time()  # wall clock when the last garbage message had arrived
    with open(out, "w") as f:
        json.dump({"sent": dict(sent), "finished_wall": finished}, f)


if __name__ == "__main__":
    main()
