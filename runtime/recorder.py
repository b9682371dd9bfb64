"""The writer of ``run.mcap``, and the recording format it defines.

``run.mcap`` holds every sample that crossed the run's keys: each key is an MCAP channel
(``message_encoding = "msgpack"``, the bytes exactly as they crossed the bus, malformed
ones included), in zstd-compressed chunks (``COMPRESSION``; MCAP readers decompress
them, the ``mcap`` package with ``zstandard`` installed). ``log_time`` is the wall clock
(ns) when the world received the sample, or published it (its own states), and so is
``publish_time``: the simulation time is inside each message. Chunks are small; the
writer thread finishes the chunk in progress and flushes the file about every ``FLUSH_S``
(at most ``FLUSH_S + DRAIN_S`` plus the encoding time after a sample arrived), so a
killed writer leaves a file that reads back up to its last flush: a file without a
summary is read sequentially up to its last complete chunk and flagged ``truncated``.

Origin of a sample, as far as the world can tell: the world publishes its own states,
control messages and events so that they never loop back to its own subscriber, and
records them as it publishes them, on channels without metadata. A sample that
*arrives* at the world on one of its own keys (``world/state``, ``world/control``,
``world/events``) therefore came from another session: it is recorded on a channel of
the same topic with metadata ``{"origin": "foreign"}`` (:data:`ORIGIN_FOREIGN`). A sample
on a key outside the run's key layout (not a world key, nor a known agent's ``cmd`` or
``events``) is recorded on a channel with metadata ``{"origin": "outside-layout"}``
(:data:`ORIGIN_OUTSIDE`) and only its first :data:`OUTSIDE_BYTES` bytes are kept, so
junk cannot inflate the recording. Samples on the agents' keys that the world took are
recorded as they arrived, on channels without metadata; those it dropped (malformed, a
claim to be another identity, a replay, over its budget:
:mod:`driftswarm.world.ingest`) on a channel with metadata ``{"origin": "dropped"}``
(:data:`ORIGIN_DROPPED`), cut like junk, or, when they claim another identity, as
foreign. :func:`~driftswarm.runtime.run_data.load_run`
never takes a state, control or event from a channel with an origin: the world's own
state for each tick stands.
"""

from __future__ import annotations

import collections
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

CHUNK_BYTES = 32 * 1024
COMPRESSION = CompressionType.ZSTD
"""Chunk compression of ``run.mcap`` (each chunk compressed on its own)."""
FLUSH_S = 0.5
"""The file is flushed this often (wall s) while samples arrive."""
DRAIN_S = 0.05
"""The writer thread takes the queued samples this often (wall s)."""
ORIGIN_FOREIGN = "foreign"
"""Channel origin of samples that arrived at the world on its own keys."""
ORIGIN_OUTSIDE = "outside-layout"
"""Channel origin of samples on keys outside the run's key layout (payloads truncated)."""
ORIGIN_DROPPED = "dropped"
"""Channel origin of samples on a process's own keys that the world dropped (malformed,
a claim of another identity's, a replay, over budget): payloads truncated."""
OUTSIDE_BYTES = 64
"""Bytes kept of each sample recorded with origin :data:`ORIGIN_OUTSIDE` or
:data:`ORIGIN_DROPPED`."""



class Recorder:
    """Thread-safe MCAP writer for raw bus samples.

    :meth:`write` only queues (it runs on zenoh's callback threads, on the lockstep
    tick's critical path); a writer thread of its own encodes the queue into MCAP every
    ``DRAIN_S`` and flushes the file at least every ``FLUSH_S``, in arrival order, and
    :meth:`drain` encodes it at once on the caller's thread.

    Parameters
    ----------
    path : str or Path
        The ``.mcap`` file to create.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        # not world-readable: the recording holds every message of the run
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
        os.fchmod(fd, 0o600)
        self._file = os.fdopen(fd, "wb")
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=COMPRESSION)
        self._writer.start(profile="driftswarm", library="driftswarm")
        self._channels: dict[tuple[str, str], int] = {}
        self._queue: collections.deque[tuple[str, bytes, int, str]] = collections.deque()
        self._lock = threading.Lock()
        self._closed = False
        self._stop = threading.Event()
        self._last_flush = time.monotonic()
        self._unflushed = False
        self.count = 0
        self.error: str | None = None
        """Why recording stopped early (None while all is well)."""
        self._thread = threading.Thread(target=self._drain_loop, name="recorder", daemon=True)
        self._thread.start()

    def write(self, key: str, payload: bytes, wall_ns: int | None = None,
              origin: str = "") -> None:
        """Queue one sample; its ``log_time`` is now (or ``wall_ns``), ns since the epoch.

        ``origin`` (empty, :data:`ORIGIN_FOREIGN`, :data:`ORIGIN_OUTSIDE` or
        :data:`ORIGIN_DROPPED`) selects a channel of the topic with that ``origin``
        metadata; an ``ORIGIN_OUTSIDE`` or ``ORIGIN_DROPPED`` payload is cut to
        :data:`OUTSIDE_BYTES` bytes.
        """
        if not self._closed:
            if origin in (ORIGIN_OUTSIDE, ORIGIN_DROPPED):
                payload = payload[:OUTSIDE_BYTES]
            self._queue.append((key, payload, wall_ns or time.time_ns(), origin))

    def drain(self) -> None:
        """Encode what is queued now, on the caller's thread, unless the writer thread is
        at it. The lockstep world calls this right after it publishes a tick's state,
        while the agents compute: the encoding then runs in the world's idle gap instead
        of holding the interpreter while the tick's commands arrive."""
        if not self._lock.acquire(blocking=False):
            return
        try:
            self._drain_locked()
        except Exception as exc:  # as in the writer thread: say so once, stop recording
            self._lock.release()
            self._fail(exc)
            return
        self._lock.release()

    def _drain_loop(self) -> None:
        while not self._stop.wait(DRAIN_S):
            try:
                with self._lock:
                    self._drain_locked()
            except Exception as exc:  # a full disk, say: say so once, stop recording
                self._fail(exc)
                return

    def _fail(self, exc: Exception) -> None:
        with self._lock:
            if self.error is None:
                self.error = f"{type(exc).__name__}: {exc}"
                print(f"driftswarm world: error: recording to {self.path} stopped: "
                      f"{self.error}", file=sys.stderr)
            self._closed = True
            self._queue.clear()

    def _drain_locked(self) -> None:
        """Encode every queued sample, in arrival order; flush when ``FLUSH_S`` is due."""
        if self._closed:
            return
        q = self._queue
        while q:
            key, payload, wall, origin = q.popleft()
            ch = self._channels.get((key, origin))
            if ch is None:
                ch = self._writer.register_channel(
                    key, "msgpack", 0, metadata={"origin": origin} if origin else {})
                self._channels[key, origin] = ch
            self._writer.add_message(ch, wall, payload, wall, self.count)
            self.count += 1
            self._unflushed = True
        now = time.monotonic()
        if self._unflushed and now - self._last_flush >= FLUSH_S:
            self._writer.flush()
            self._last_flush = now
            self._unflushed = False

    def close(self, metadata: dict[str, Any] | None = None) -> None:
        """Write what is queued, the metadata record and the summary; close the file.

        Safe to call twice; after a recording error it only closes the file.
        """
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        try:
            with self._lock:
                if self._closed:
                    if self.error is not None and not self._file.closed:
                        self._file.close()
                    return
                self._drain_locked()  # under the same lock that ends writing
                self._closed = True
                if metadata is not None:
                    self._writer.add_metadata(
                        "run", {k: v if isinstance(v, str) else json.dumps(v)
                                for k, v in metadata.items()})
                self._writer.finish()
                self._file.close()
        except Exception as exc:
            self._fail(exc)
            if not self._file.closed:
                self._file.close()
