"""The agent's plausibility check of the world's clock (pure): a forged state far ahead is
refused and never becomes the clock; the world's next states are still accepted; a state or
control message taken before is a replay."""

from __future__ import annotations

import math

import pytest

from driftswarm.agents.core import LOCKSTEP_SLACK, TickGuard


def test_lockstep_refuses_a_far_jump_and_keeps_its_anchor() -> None:
    g = TickGuard(0.01, "lockstep")
    for k in range(5):
        assert g.check(k, 0.01 * k, 100.0 + 0.001 * k) is None
    assert g.check(10**9, 0.01 * 10**9, 100.01) == "tick-jump"
    assert g.tick == 4  # the forged tick is not the clock
    assert g.check(5, 0.05, 100.011) is None and g.tick == 5
    # a small gap (states lost on the way) is fine; beyond the slack at the same instant is not
    assert g.check(5 + LOCKSTEP_SLACK, 0.01 * (5 + LOCKSTEP_SLACK), 100.011) is None
    assert g.check(5 + 3 * LOCKSTEP_SLACK, 0.01 * (5 + 3 * LOCKSTEP_SLACK), 100.011) \
        == "tick-jump"


def test_time_must_match_the_tick() -> None:
    g = TickGuard(0.01, "lockstep")
    assert g.check(0, 0.0, 0.0) is None
    assert g.check(1, 5.0, 0.001) == "time-mismatch"
    assert g.check(1, math.nan, 0.001) == "time-mismatch"
    assert g.tick == 0


@pytest.mark.parametrize("speed", [0.5, 1.0, 4.0])
def test_realtime_follows_the_wall_clock_schedule(speed: float) -> None:
    dt = 0.01
    g = TickGuard(dt, "realtime", speed)
    assert g.check(100, 1.0, 50.0) is None
    # ten wall seconds later the world is at most ~10 * speed / dt ticks further
    ahead = 100 + round(10 * speed / dt)
    assert g.check(ahead, ahead * dt, 60.0) is None
    far = ahead + round(20 * speed / dt)
    assert g.check(far, far * dt, 60.0) == "tick-jump"
    assert g.tick == ahead
    # an older or repeated tick is a replay, and moves nothing
    assert g.check(ahead - 3, (ahead - 3) * dt, 60.1) == "replay" and g.tick == ahead
    assert g.check(ahead, ahead * dt, 60.1) == "replay" and g.tick == ahead
    assert g.check(ahead + 1, (ahead + 1) * dt, 60.1) is None and g.tick == ahead + 1


def test_lockstep_takes_each_tick_once() -> None:
    g = TickGuard(0.01, "lockstep")
    for k in range(3):
        assert g.check(k, 0.01 * k, 1.0) is None
    assert g.check(2, 0.02, 1.0) == "replay"  # the state it just took, again
    assert g.check(0, 0.0, 1.0) == "replay"  # an old one
    assert g.tick == 2
    assert g.check(4, 0.04, 1.0) is None  # a lost state is no replay


def test_each_control_message_is_taken_once_in_order() -> None:
    g = TickGuard(0.01, "lockstep")
    assert g.check_control(1, 0.0, 0.0) is None  # start
    assert g.check_control(1, 0.0, 0.1) == "replay"  # start, replayed
    g.check(5, 0.05, 0.1)
    assert g.check_control(2, 0.05, 0.1) is None  # stop
    assert g.check_control(2, 0.05, 0.2) == "replay"
    assert g.check_control(1, 0.0, 0.2) == "replay"
    assert g.check_control(3, 1e9, 0.2) == "time-jump" and g.control_seq == 2


def test_control_time_beyond_the_plausible_clock_is_refused() -> None:
    g = TickGuard(0.01, "lockstep")
    assert g.check_time(1e300, 0.0) is None  # nothing known yet
    g.check(0, 0.0, 0.0)
    assert g.check_time(0.0, 0.0) is None
    assert g.check_time(1e9, 1.0) == "time-jump"
    assert g.check_time(math.nan, 1.0) == "time-jump"
