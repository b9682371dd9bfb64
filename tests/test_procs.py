"""The suite's own process helpers (:mod:`tests.procs`): what a test kills on its way out."""

from __future__ import annotations

import subprocess
import sys

from tests.procs import fresh_run_id, pids_with, started, wait_for

SLEEP = "import sys, time; time.sleep(60)"


def test_a_reap_spares_another_sessions_processes_that_share_its_token() -> None:
    """A sweep's check runs all have run ids starting ``sweep-check-``: one test's reap of
    that token must not kill a check run of another test running at the same time."""
    tok = fresh_run_id("reap")
    other = subprocess.Popen([sys.executable, "-c", SLEEP, f"{tok}-of-another-test"],
                             start_new_session=True)
    try:
        with started([sys.executable, "-c", SLEEP, tok], tok) as mine:
            wait_for(lambda: len(pids_with(tok)) == 2, 10, "both sleepers up")
        assert mine.poll() is not None
        assert other.poll() is None, "another session's process was killed"
    finally:
        other.kill()
        other.wait()


def test_a_reap_kills_what_left_the_session() -> None:
    """A process that left the test's session for one of its own (as the rerun web server
    does) is still the test's: it is killed with the rest."""
    tok = fresh_run_id("escape")
    spawn = ("import subprocess, sys, time; "
             f"subprocess.Popen([sys.executable, '-c', {SLEEP!r}, '{tok}-escaped'], "
             "start_new_session=True); time.sleep(60)")
    with started([sys.executable, "-c", spawn, tok], tok):
        wait_for(lambda: len(pids_with(f"{tok}-escaped")) == 1, 10, "the escaped sleeper up")
    assert pids_with(tok) == []
