"""The benchmark's own probes run and measure something (no timing is asserted)."""

from __future__ import annotations

import os
import time

import pytest

from bench.pong import cpu_seconds, fan_out, pipe_ping_pong
from tests.procs import pids_with


@pytest.mark.timeout(120)
def test_fan_out_probe_measures_and_leaves_no_process() -> None:
    t0 = time.monotonic()
    res = fan_out(2, count=60)
    elapsed = time.monotonic() - t0
    assert 0 < res["p50"] <= res["p99"] < 2.0
    assert 60 / elapsed < res["rate"] <= 1 / res["p50"] * 1.5  # the loop's, within the call
    # echo_cpu is CPU seconds per message; /proc counts CPU in clock ticks, so 60 messages
    # may well register none. Bound it from above instead: while measuring, an echo
    # process cannot use more CPU than the call's wall time on every core it may run on,
    # plus the rounding of user and system time to whole ticks (one each).
    ceiling = len(os.sched_getaffinity(0)) * elapsed + 2 / os.sysconf("SC_CLK_TCK")
    assert 0.0 <= res["echo_cpu"] * 60 <= ceiling and res["timeouts"] == 0
    # the pinger's own CPU (every thread of this process) is counted in ns: some, and no
    # more than all cores for the whole call
    assert 0.0 < res["pinger_cpu"] * 60 <= len(os.sched_getaffinity(0)) * elapsed
    assert not pids_with("bench.pong serve")  # every echo process was stopped


def test_pipe_ping_pong_and_cpu_seconds() -> None:
    assert 0 < pipe_ping_pong(True, count=200) < 0.1
    assert 0 < pipe_ping_pong(False, count=200) < 0.1
    before = cpu_seconds(os.getpid())
    assert before is not None and before > 0
    assert cpu_seconds(2**22 + 12345) is None  # no such process


def test_body_step_probe_times_every_model() -> None:
    from bench.body_steps import step_times

    out = step_times(10, reps=3)
    assert set(out) == {"integrator", "unicycle", "unicycle_limited", "velocity_tracking",
                        "velocity_tracking_limited", "unicycle_inputs"}
    assert all(0 < v < 1.0 for v in out.values())
