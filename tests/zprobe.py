"""A tiny Zenoh client for tests that run inside network namespaces (a separate process).

``python -m tests.zprobe sub CONFIG KEY [bykey]``: subscribe to ``KEY``, print ``ready``,
then answer each ``count`` line on stdin with one JSON line ``{payload: count}`` (with
``bykey``: ``{key: count}``).

``python -m tests.zprobe pub CONFIG KEY N TAG``: put ``TAG`` on ``KEY`` ``N`` times,
100 per second, then print ``sent N``.

CONFIG is a client configuration file (``secrets/<identity>.json5`` of a bundle). Both
end with ``os._exit`` once done, so no Zenoh thread outlives the interpreter.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections import Counter


def main(argv: list[str]) -> None:
    import zenoh

    cmd, config, key = argv[:3]
    conf = zenoh.Config.from_file(config)
    conf.insert_json5("connect/timeout_ms", "20000")
    session = zenoh.open(conf)
    if cmd == "sub":
        seen: Counter[str] = Counter()
        bykey = argv[3:4] == ["bykey"]
        lock = threading.Lock()

        def on_sample(sample: zenoh.Sample) -> None:
            with lock:
                seen[str(sample.key_expr) if bykey
                     else sample.payload.to_bytes().decode(errors="replace")] += 1

        session.declare_subscriber(key, on_sample)
        print("ready", flush=True)
        for line in sys.stdin:
            if line.strip() == "count":
                with lock:
                    print(json.dumps(dict(seen)), flush=True)
    else:
        n, tag = int(argv[3]), argv[4].encode()
        for _ in range(n):
            session.put(key, tag)
            time.sleep(0.01)
        print(f"sent {n}", flush=True)
    os._exit(0)


if __name__ == "__main__":
    main(sys.argv[1:])
