"""The launcher's restarter session on its own, in this process: it joins Zenoh in a
background thread and starts no process."""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from driftswarm.deploy.launch_plan import free_port


def test_launcher_session_stops_promptly_when_the_world_never_listens() -> None:
    """The launcher's own session (restarts) joins in the background; closing it while it
    is still trying must end that thread at once: a thread left inside zenoh's code
    when the interpreter exits aborts the launcher ("FATAL: exception not rethrown")."""
    import threading

    from driftswarm.deploy.supervisor import RESTARTER_ATTEMPT_MS, RestarterSession
    from driftswarm.runtime.bus import BusOptions

    bus = BusOptions(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",))
    r = RestarterSession("t-restarter", bus, lambda _aid: None)
    r.start()
    time.sleep(2 * RESTARTER_ATTEMPT_MS / 1000)  # let it fail at least once (not coordination)
    t0 = time.monotonic()
    r.close()
    assert time.monotonic() - t0 < RESTARTER_ATTEMPT_MS / 1000 + 2.0
    assert not any(t.name == "restarter" and t.is_alive() for t in threading.enumerate())


def test_launcher_session_does_not_spin_on_an_error_that_fails_at_once(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A zenoh config without endpoints fails in microseconds: the joining thread must
    still take one attempt per RESTARTER_ATTEMPT_MS, not thousands per second."""
    import zenoh

    from driftswarm.deploy.supervisor import RESTARTER_ATTEMPT_MS, RestarterSession
    from driftswarm.runtime.bus import BusOptions

    conf = tmp_path / "noendpoint.json5"
    conf.write_text("{scouting:{multicast:{enabled:false}, gossip:{enabled:false}}}")
    attempts = []
    real_open = zenoh.open

    def counting_open(c: object) -> object:
        attempts.append(time.monotonic())
        return real_open(c)

    monkeypatch.setattr(zenoh, "open", counting_open)
    r = RestarterSession("t-restarter", BusOptions(mode="client", config_file=str(conf)),
                  lambda _aid: None)
    r.start()
    time.sleep(1.0)  # observe the thread for a second (measuring, not coordinating)
    r.close()
    assert 1 <= len(attempts) <= 1.0 / (RESTARTER_ATTEMPT_MS / 1000) + 2, len(attempts)
