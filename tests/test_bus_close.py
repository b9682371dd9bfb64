"""close_session: the one retry loop for closing a zenoh session held by a late callback."""

from __future__ import annotations

import pytest

from driftswarm.runtime import bus
from driftswarm.runtime.bus import close_session


class FlakySession:
    """``close()`` raises ``RuntimeError`` (as zenoh's "Already borrowed") ``busy`` times."""

    def __init__(self, busy: int) -> None:
        self.busy = busy
        self.calls = 0

    def close(self) -> None:
        self.calls += 1
        if self.calls <= self.busy:
            raise RuntimeError("Already borrowed")


@pytest.fixture(autouse=True)
def _no_backoff(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(bus, "CLOSE_RETRY_S", 0.0)


def test_closes_after_retries_without_warning(capsys: pytest.CaptureFixture[str]) -> None:
    s = FlakySession(busy=2)
    assert close_session(s, "prog") is True
    assert s.calls == 3
    assert capsys.readouterr().err == ""


def test_gives_up_after_attempts_and_warns(capsys: pytest.CaptureFixture[str]) -> None:
    s = FlakySession(busy=100)
    assert close_session(s, "driftswarm x", attempts=4) is False
    assert s.calls == 4
    assert capsys.readouterr().err == "driftswarm x: warning: the zenoh session stayed busy at close\n"


def test_default_is_twenty_attempts_and_none_is_silent(capsys: pytest.CaptureFixture[str]) -> None:
    s = FlakySession(busy=100)
    assert close_session(s, None) is False
    assert s.calls == 20
    assert capsys.readouterr().err == ""


def test_other_errors_propagate() -> None:
    class Broken:
        def close(self) -> None:
            raise OSError("gone")

    with pytest.raises(OSError):
        close_session(Broken(), "prog")
