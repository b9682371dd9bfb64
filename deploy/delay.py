"""``driftswarm delay-proxy``: a TCP relay that holds every byte for a fixed time.

The kernel here has no netem, so a link's latency is made in user space: the proxy
accepts TCP connections on ``--listen HOST:PORT``, opens one to ``--to HOST:PORT`` for
each, and forwards the bytes of both directions, each chunk released ``--delay``
seconds after it arrived (order kept, no bandwidth limit, no loss). Put it between two
routers (a host's ``connect`` endpoint in ``HOSTS.toml`` pointing at the proxy) and every
message on that link arrives ``delay`` seconds late, in each direction. TLS passes
through untouched: the proxy sees only ciphertext.

It prints one line once it listens and stops on SIGINT or SIGTERM.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal
import sys
import time
from collections import deque

from driftswarm.runtime.helptext import HelpFormatter

CHUNK = 65536


def _hostport(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]") or "0.0.0.0", int(port)


def _delay(text: str) -> float:
    val = float(text)
    if not (math.isfinite(val) and 0 <= val <= 60):
        raise argparse.ArgumentTypeError(f"must be between 0 and 60 seconds, got {text}")
    return val


CLOSE_GRACE_S = 0.5
"""Wall seconds beyond the delay that data in flight gets once one side has closed."""


async def _pump(reader: asyncio.StreamReader, writer: asyncio.StreamWriter, delay: float,
                ended: asyncio.Event) -> None:
    """Copy ``reader`` to ``writer``, each chunk ``delay`` s after it was read; ``ended``
    is set when ``reader`` ends."""
    queue: deque[tuple[float, bytes]] = deque()
    ready = asyncio.Event()
    done = False

    async def send() -> None:
        while True:
            while not queue:
                if done:
                    return
                ready.clear()
                await ready.wait()
            due, data = queue.popleft()
            wait = due - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
            writer.write(data)
            await writer.drain()

    sender = asyncio.create_task(send())
    try:
        while data := await reader.read(CHUNK):
            queue.append((time.monotonic() + delay, data))
            ready.set()
    except (ConnectionError, OSError):
        pass
    finally:
        done = True
        ready.set()
        ended.set()
    try:
        await sender
    except (ConnectionError, OSError):
        pass
    try:
        writer.close()
    except (ConnectionError, OSError):  # pragma: no cover - already gone
        pass


async def serve(listen: tuple[str, int], to: tuple[str, int], delay: float,
                stop: asyncio.Event) -> None:
    """Relay every connection to ``listen`` to ``to`` with ``delay`` seconds each way."""

    async def on_client(cr: asyncio.StreamReader, cw: asyncio.StreamWriter) -> None:
        try:
            ur, uw = await asyncio.open_connection(*to)
        except OSError:
            cw.close()
            return
        ended = asyncio.Event()
        pumps = [asyncio.create_task(_pump(cr, uw, delay, ended)),
                 asyncio.create_task(_pump(ur, cw, delay, ended))]
        await ended.wait()
        # one side is gone: what is in flight gets its delay (and a little more) to
        # arrive, then the connection ends for both sides at once, as a TCP connection
        # through a router would. Waiting for the other direction to drain could wait
        # forever: a peer that is not reading blocks our writes, and its Zenoh link
        # would outlive the far end (seen: a host's agents never saw the world leave)
        _, pending = await asyncio.wait(pumps, timeout=delay + CLOSE_GRACE_S)
        for w in (uw, cw):
            w.transport.abort()
        for t in pending:
            t.cancel()
        await asyncio.gather(*pending, return_exceptions=True)

    server = await asyncio.start_server(on_client, *listen)
    print(f"driftswarm delay-proxy: up, {listen[0]}:{listen[1]} -> {to[0]}:{to[1]}, "
          f"{delay:g} s each way", file=sys.stderr, flush=True)
    async with server:
        await stop.wait()


def main(argv: list[str]) -> int:
    """``driftswarm delay-proxy --listen HOST:PORT --to HOST:PORT --delay S``."""
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="driftswarm delay-proxy",
                                 description="TCP relay adding a fixed delay each way")
    ap.add_argument("--listen", type=_hostport, required=True, metavar="HOST:PORT",
                    help="address to accept connections on")
    ap.add_argument("--to", type=_hostport, required=True, metavar="HOST:PORT",
                    help="address each connection is relayed to")
    ap.add_argument("--delay", type=_delay, required=True, metavar="S",
                    help="seconds each chunk is held, in each direction")
    args = ap.parse_args(argv)

    async def run() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(args.listen, args.to, args.delay, stop)

    try:
        asyncio.run(run())
    except OSError as exc:
        print(f"driftswarm delay-proxy: error: {exc.strerror or exc}", file=sys.stderr)
        return 3
    return 0
