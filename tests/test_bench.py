"""The benchmark's own probes run and measure something (no timing is asserted)."""

from __future__ import annotations

import pytest

from bench.pong import cpu_seconds, fan_out, pipe_ping_pong
from tests.procs import pids_with


@pytest.mark.timeout(120)
def test_fan_out_probe_measures_and_leaves_no_process() -> None:
    res = fan_out(2, count=60)
    assert 0 < res["p50"] <= res["p99"] < 2.0
    assert res["echo_cpu"] >= 0.0 and res["timeouts"] == 0
    assert not pids_with("bench.pong serve")  # every echo process was stopped


def test_pipe_ping_pong_and_cpu_seconds() -> None:
    assert 0 < pipe_ping_pong(True, count=200) < 0.1
    assert 0 < pipe_ping_pong(False, count=200) < 0.1
    import os

    before = cpu_seconds(os.getpid())
    assert before is not None and before > 0
    assert cpu_seconds(2**22 + 12345) is None  # no such process
