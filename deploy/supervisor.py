"""The launcher's supervision: one process group for a run, stopped within 2 s.

:class:`Supervisor` starts every child in ONE new process group, so stopping the run is
one signal to one group (SIGTERM, then SIGKILL to whatever is left after ``GRACE_S``);
:class:`RestarterSession` runs the one :class:`~driftswarm.deploy.restarter.Restarter`
for the launcher's agents on its own session.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from typing import Any

from driftswarm.deploy.restarter import Restarter
from driftswarm.runtime.bus import (
    BusOptions,
    close_session,
)
from driftswarm.runtime.proc import wait_all

GRACE_S = 1.5
RESTARTER_ATTEMPT_MS = 300
"""How long one attempt of the launcher's own session to join the run's bus may take."""
RESTARTER_QUIET_S = 10.0
"""The launcher says restarts are unavailable once joining has failed this long."""


class Supervisor:
    """Starts the children in one process group and stops them all."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []
        self.pgid: int | None = None
        self._lock = threading.Lock()

    def spawn(self, argv: list[str]) -> subprocess.Popen[bytes]:
        """Start a child; the first one founds the group (may run on the restarter thread)."""
        with self._lock:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL,
                                    process_group=0 if self.pgid is None else self.pgid)
            if self.pgid is None:
                self.pgid = proc.pid
            self.procs.append(proc)
            return proc

    def alive(self) -> list[subprocess.Popen[bytes]]:
        with self._lock:
            return [p for p in self.procs if p.poll() is None]

    def signal_group(self, sig: int) -> None:
        if self.pgid is None:
            return
        try:
            os.killpg(self.pgid, sig)
        except ProcessLookupError:
            pass

    def wait_all(self, timeout: float) -> bool:
        with self._lock:
            procs = list(self.procs)
        return wait_all(procs, timeout)

    def stop(self) -> None:
        """SIGTERM the group, then SIGKILL after the grace period; reap everything."""
        if self.alive():
            self.signal_group(signal.SIGTERM)
            if not self.wait_all(GRACE_S):
                self.signal_group(signal.SIGKILL)
                self.wait_all(5.0)
        # the group may hold processes we did not reap directly (none expected)
        self.signal_group(signal.SIGKILL)


class RestarterSession:
    """The launcher's only Zenoh session: joins the run's bus in the background and
    hands the world's events to the one :class:`~driftswarm.deploy.restarter.Restarter`,
    which restarts crashed agents the way the launcher first started them.
    """

    def __init__(self, run_id: str, bus: BusOptions, spawn: Any,
                 agents: Any = ()) -> None:
        self.bus = bus
        self.restarter = Restarter(run_id, agents, spawn)
        self._session: Any = None
        self._lock = threading.Lock()
        self._closed = False
        self._thread: threading.Thread | None = None
        self._wake = threading.Event()

    def start(self) -> None:
        """Join the bus in the background: the launcher never waits for it."""
        self._thread = threading.Thread(target=self._join, name="restarter", daemon=True)
        self._thread.start()

    def _join(self) -> None:
        import zenoh

        from driftswarm.runtime.bus import zenoh_config

        # short attempts, so close() never waits long for a thread inside zenoh.open (a
        # thread still in zenoh's code when the interpreter exits aborts the process);
        # each lasts at least RESTARTER_ATTEMPT_MS, so an error that fails at once (a
        # config without endpoints) does not spin
        first_failure: float | None = None
        while True:
            with self._lock:
                if self._closed:
                    return
            t0 = time.monotonic()
            conf = zenoh_config(self.bus)
            conf.insert_json5("connect/timeout_ms", str(RESTARTER_ATTEMPT_MS))
            try:
                session = zenoh.open(conf)
                break
            except zenoh.ZError as exc:  # the world's router is not up yet, or is gone
                now = time.monotonic()
                if first_failure is None:
                    first_failure = now
                elif first_failure > 0 and now - first_failure >= RESTARTER_QUIET_S:
                    print(f"driftswarm: restarts unavailable so far: cannot join the run's "
                          f"bus: {exc} (still trying)", file=sys.stderr)
                    first_failure = -1.0  # said once
                if self._wake.wait(max(0.0, RESTARTER_ATTEMPT_MS / 1000 - (now - t0))):
                    return
        with self._lock:
            if self._closed:
                session.close()
                return
            self._session = session
            self.restarter.attach(session)

    def close(self) -> None:
        """Stop: wait for the joining thread (one short attempt at most), leave the bus."""
        with self._lock:
            self._closed = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=RESTARTER_ATTEMPT_MS / 1000 + 5.0)
        self.restarter.close(stop_children=False)  # the supervisor stops every child
        with self._lock:
            session, self._session = self._session, None
        if session is not None:
            close_session(session, None)  # no warning: the launcher reports the run itself
