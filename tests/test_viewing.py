"""Viewing never hangs: no display, no venv on PATH, taken ports, and every viewing
command ends within 2 s of SIGINT or SIGTERM in every state it can be in."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.procs import ROOT, fresh_run_id, pids_with, reap, wait_for

SQUARE = str(ROOT / "scenarios" / "square_maneuver.toml")
DRIFTSWARM = str(Path(sys.executable).parent / "driftswarm")
"""The console script of this interpreter's environment, called by path."""
SIGNAL_DEADLINE_S = 2.0
LAST_RESORT = "most recent call first"
"""What faulthandler prints when the watchdog's last resort ends a process (every thread's
stack): a signal test's command must end by its own path, not that way."""


def headless_env(**extra: str) -> dict[str, str]:
    """The environment of a newcomer's shell: no display, the venv not on PATH."""
    env = {k: v for k, v in os.environ.items()
           if k not in ("DISPLAY", "WAYLAND_DISPLAY", "VIRTUAL_ENV")}
    env.update(PATH="/usr/bin:/bin", CI="1", PYTHONUNBUFFERED="1", **extra)
    return env


class Proc:
    """A command in its own session, its stderr collected; killed by group on exit."""

    def __init__(self, argv: list[str], env: dict[str, str], cwd: Path = ROOT) -> None:
        self.proc = subprocess.Popen(argv, cwd=cwd, env=env, text=True, start_new_session=True,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE)
        self.lines: list[str] = []
        stream = self.proc.stderr
        assert stream is not None

        def pump() -> None:
            for line in stream:
                self.lines.append(line)

        threading.Thread(target=pump, daemon=True).start()

    def wait_line(self, text: str, timeout: float) -> str:
        wait_for(lambda: any(text in ln for ln in self.lines) or self.proc.poll() is not None,
                 timeout, repr(text))
        found = [ln for ln in self.lines if text in ln]
        assert found, f"{text!r} never came; stderr: {''.join(self.lines)[-2000:]}"
        return found[0]

    def signal_and_time(self, sig: int) -> float:
        """Send ``sig`` to the command (not its group); seconds until it exited."""
        t0 = time.monotonic()
        os.kill(self.proc.pid, sig)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            return float("inf")
        return time.monotonic() - t0

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=10)


@contextlib.contextmanager
def started(argv: list[str], env: dict[str, str], token: str) -> Iterator[Proc]:
    p = Proc(argv, env)
    try:
        yield p
    finally:
        p.kill()
        reap(token, session=p.proc.pid)


@pytest.fixture
def square_run(square_run_rrd: tuple[Path, Path]) -> Path:
    """The session's recorded square run (:func:`tests.conftest.square_run_rrd`)."""
    return square_run_rrd[0]


def occupied_port() -> socket.socket:
    """A socket listening on a fresh loopback port (another program's server)."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s


@pytest.fixture
def fake_rerun(tmp_path: Path) -> Path:
    """A ``rerun`` program that never reports listening and ignores SIGTERM and SIGINT:
    a server stuck in start-up, for ``RERUN_CLI_PATH``."""
    token = fresh_run_id("fakererun")
    path = tmp_path / f"{token}.sh"
    path.write_text("#!/bin/sh\ntrap '' TERM INT\nwhile :; do sleep 0.1; done\n")
    path.chmod(0o755)
    return path


# --- without a display, without the venv on PATH ----------------------------------------

@pytest.mark.multiprocess
def test_view_without_display_serves_the_web_viewer(square_run: Path) -> None:
    """``.venv/bin/driftswarm view RUN`` from a shell with no display and no venv on PATH:
    one line says so, then the web viewer serves (rerun found beside the interpreter)."""
    token = f"--web-viewer-port-{fresh_run_id('nodisp')}"
    argv = [DRIFTSWARM, "view", str(square_run), "--for", "1"]
    with started(argv, headless_env(), token) as p:
        p.proc.wait(timeout=120)
        err = "".join(p.lines)
    assert p.proc.returncode == 0, err[-2000:]
    assert "Traceback" not in err
    assert "no display (DISPLAY and WAYLAND_DISPLAY unset): serving the web viewer" in err
    assert "web viewer at http://127.0.0.1:" in err


@pytest.fixture
def fake_run(tmp_path: Path) -> Path:
    """A directory that passes for a run until its recording is read."""
    (tmp_path / "run.mcap").write_bytes(b"")
    return tmp_path


def main_of(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """``driftswarm ARGS`` in this process: (exit code, stderr)."""
    from driftswarm.cli.main import main

    try:
        code = main(list(args))
    except SystemExit as exc:
        code = int(exc.code or 0)
    return code, capsys.readouterr().err


def test_spawn_without_display_exits_2_with_the_fix(fake_run: Path,
                                                    monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    code, err = main_of(capsys, "view", str(fake_run), "--spawn")
    assert code == 2
    assert err.count("\n") == 1, err
    assert "no display" in err and "--web" in err and "--rrd" in err


@pytest.mark.multiprocess
def test_a_native_viewer_that_cannot_open_a_window_is_one_line(square_run: Path) -> None:
    """A display that is set but not there (a stale ``DISPLAY``): the viewer dies; the
    command says so and exits 2, instead of waiting on a viewer that is gone."""
    env = headless_env(DISPLAY=":97")
    res = subprocess.run([DRIFTSWARM, "view", str(square_run)], env=env, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2, res.stderr[-2000:]
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("driftswarm")]
    assert lines == [lines[0]] and "native viewer did not start" in lines[0], res.stderr


# --- taken ports ------------------------------------------------------------------------

def test_a_port_asked_for_that_is_taken_exits_2(fake_run: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    with occupied_port() as s:
        port = s.getsockname()[1]
        code, err = main_of(capsys, "view", str(fake_run), "--web", "--web-port", str(port),
                            "--for", "0")
    assert code == 2
    assert err.count("\n") == 1, err
    assert f"port {port} on 127.0.0.1 is taken" in err and "http" not in err


def test_a_taken_default_port_gives_a_free_one() -> None:
    from driftswarm.viz.display import port_taken
    from driftswarm.viz.rerun_sink import WebServerError, _pick_port

    with occupied_port() as s:
        taken = s.getsockname()[1]
        assert port_taken("127.0.0.1", taken)
        other = _pick_port("127.0.0.1", None, taken, "--web-port")
        assert other != taken and not port_taken("127.0.0.1", other)
        with pytest.raises(WebServerError, match="taken"):
            _pick_port("127.0.0.1", taken, 1, "--web-port")


def test_a_missing_rerun_program_is_one_error_with_the_fix(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    from driftswarm.viz.rerun_sink import ViewerError, WebServer, spawn_viewer

    monkeypatch.setenv("RERUN_CLI_PATH", "/nonexistent/rerun")
    with pytest.raises(ViewerError, match="RERUN_CLI_PATH"):
        WebServer(grpc_port=free_tcp_port(), web_port=free_tcp_port())
    from driftswarm.viz.display import port_taken

    if not port_taken("127.0.0.1", 9876):  # else a viewer runs there and would be used
        with pytest.raises(ViewerError, match="No such file"):
            spawn_viewer()


@pytest.mark.multiprocess
def test_a_second_viewer_gets_its_own_url_not_the_first_ones(square_run: Path) -> None:
    """Two ``view --web`` with default ports at once: each its own ports."""
    token = fresh_run_id("twoview")
    env = headless_env()
    argv = [DRIFTSWARM, "view", str(square_run), "--web", "--for", "20"]
    with started(argv, env, token) as first, started(argv, env, token) as second:
        urls = [p.wait_line("web viewer at", 120).split(" at ", 1)[1].strip()
                for p in (first, second)]
    assert urls[0] != urls[1], urls


# --- signals in every state -------------------------------------------------------------

LOST_INTERRUPT = """
import signal, sys, time, weakref
from driftswarm.runtime.proc import interrupt_on_sigint, stop_on_signals
if sys.argv[1] == "interrupt_on_sigint":
    interrupt_on_sigint()
else:
    signal.signal(signal.SIGINT, signal.default_int_handler)
class Held: pass
held = Held()
def on_collect(_ref):  # Python drops what a weakref callback raises, as in an import's lock
    signal.raise_signal(signal.SIGINT)
ref = weakref.ref(held, on_collect)
try:
    del held
except KeyboardInterrupt:
    print("raised", flush=True)
if sys.argv[2] == "then-sleep":  # a command that never installs stop_on_signals
    try:
        time.sleep(1.5)
        print("lost", flush=True)
    except KeyboardInterrupt:
        print("raised after the callback", flush=True)
    sys.exit(0)
stop = stop_on_signals(hard_exit_after=0.5)
print("stopped" if stop.wait(0.3) else "lost", flush=True)
time.sleep(1.5)  # three times the hard exit's 0.5 s: it comes, or it never will
"""


@pytest.mark.parametrize(("handler", "then"), [
    ("interrupt_on_sigint", "then-stop"), ("interrupt_on_sigint", "then-sleep"),
    ("default_int_handler", "then-stop"), ("default_int_handler", "then-sleep")])
def test_a_ctrl_c_python_could_not_raise_is_not_lost(handler: str, then: str) -> None:
    """Ctrl-C while Python runs a callback that cannot raise (an import's module lock
    clean-up, the lost signal of a ``view --web`` CI run): with the command's handler the
    signal is delivered again just after the callback, to a :func:`stop_on_signals`
    installed meanwhile (it stops, within 0.3 s, and the hard exit follows) or as a
    KeyboardInterrupt to a command that never installs it; with
    Python's own handler the signal is gone (the hazard is real)."""
    p = subprocess.run([sys.executable, "-c", LOST_INTERRUPT, handler, then],
                       capture_output=True, text=True, timeout=30, cwd=ROOT)
    if handler == "interrupt_on_sigint":
        want = ("stopped\n", 130) if then == "then-stop" else ("raised after the callback\n", 0)
        assert (p.stdout, p.returncode) == want, (p.stdout, p.stderr)
        assert "Exception ignored" not in p.stderr, p.stderr
    else:
        assert (p.stdout, p.returncode) == ("lost\n", 0), (p.stdout, p.stderr)
        assert "KeyboardInterrupt" in p.stderr


ENDING_AFTER_A_SIGNAL = """
import atexit, os, signal, sys, time
from driftswarm.runtime.proc import stop_on_signals
ended = []
atexit.register(lambda: (print(f"{time.monotonic() - ended[0]:.3f}", flush=True),
                         sys.argv[1] == "then-hang" and time.sleep(30)))
stop = stop_on_signals(hard_exit_after=2.0)  # its clean-up runs before the one above
os.kill(os.getpid(), signal.SIGTERM)
stop.wait(10)
if sys.argv[2] == "later":
    time.sleep(0.1)  # the watchdog counting down; else it may not have read the signal yet
ended.append(time.monotonic())
"""


HOLDING_THE_GIL = """
import ctypes, os, signal, sys, time
from driftswarm.runtime.proc import stop_on_signals
if sys.argv[1] == "no-stderr":
    os.close(2)
stop = stop_on_signals(hard_exit_after=1.0)
os.kill(os.getpid(), signal.SIGTERM)
stop.wait(10)
time.sleep(0.5)  # the watchdog wakes and counts down
ctypes.PyDLL(None).sleep(30)  # native code that keeps the GIL (PyDLL does not release it)
"""


@pytest.mark.parametrize("stderr", ["stderr", "no-stderr"])
def test_native_code_holding_the_gil_does_not_outlast_the_hard_exit(stderr: str) -> None:
    """The watchdog cannot run while native code holds the GIL: the process still ends,
    0.5 s after the hard exit was due, and says where every thread was (or, its stderr
    closed, ends all the same)."""
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", HOLDING_THE_GIL, stderr], capture_output=True,
                       text=True, timeout=60, cwd=ROOT)
    took = time.monotonic() - t0
    assert p.returncode == 1 and took < 20, (p.returncode, took, p.stderr)
    if stderr == "stderr":
        assert "Timeout" in p.stderr and LAST_RESORT in p.stderr, p.stderr


@pytest.mark.parametrize("when", ["later", "at-once"])
@pytest.mark.parametrize("then", ["then-end", "then-hang"])
def test_an_exit_after_a_signal_does_not_wait_for_the_hard_exit(then: str, when: str) -> None:
    """A command that ends by itself after SIGTERM goes through its exit at once (the
    watchdog's countdown holds nothing up); one whose exit then hangs still ends at the
    hard exit, with 130, also when it ended before the watchdog read the signal."""
    t0 = time.monotonic()
    p = subprocess.run([sys.executable, "-c", ENDING_AFTER_A_SIGNAL, then, when],
                       capture_output=True, text=True, timeout=30, cwd=ROOT)
    took = time.monotonic() - t0
    waited = float(p.stdout.split()[0])
    assert waited < 0.25, (p.stdout, p.stderr)  # the clean-up before it took no 0.5 s join
    if then == "then-end":
        assert p.returncode == 0, p.stderr
    else:
        assert p.returncode == 130 and took < 20, (p.returncode, took, p.stderr)


def test_a_server_start_ends_as_soon_as_stop_is_set(fake_rerun: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A rerun server that never reports listening: setting the stop event ends the
    start at once with :class:`Stopped`, and the server is gone."""
    from driftswarm.viz.rerun_sink import Stopped, WebServer

    monkeypatch.setenv("RERUN_CLI_PATH", str(fake_rerun))
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(Stopped):
        WebServer(stop=stop)
    assert time.monotonic() - t0 < 1.5
    wait_for(lambda: not pids_with(str(fake_rerun)), 2.0, "the killed server to be gone")


@pytest.mark.multiprocess
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("state", ["importing", "starting", "serving"])
def test_view_web_ends_within_2_s_of_a_signal(square_run: Path, sig: int, state: str) -> None:
    token = fresh_run_id(f"vsig{state}")
    argv = [DRIFTSWARM, "view", str(square_run), "--web"]
    with started(argv, headless_env(), token) as p:
        if state == "starting":  # the rerun server starting up
            p.wait_line("starting the web viewer", 60)
        elif state == "serving":
            p.wait_line("serving until", 120)
        else:
            time.sleep(0.3)
        took = p.signal_and_time(sig)
        err = "".join(p.lines)
    assert took < SIGNAL_DEADLINE_S, (took, err[-2000:])
    assert "Traceback" not in err and LAST_RESORT not in err, err[-2000:]


@pytest.mark.multiprocess
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_server_stuck_in_startup_does_not_hold_the_viewer(square_run: Path, fake_rerun: Path,
                                                           sig: int) -> None:
    """The rerun server never comes up and ignores SIGTERM: the command still ends
    within 2 s and takes the server with it."""
    token = fake_rerun.stem
    env = headless_env(RERUN_CLI_PATH=str(fake_rerun))
    with started([DRIFTSWARM, "view", str(square_run), "--web"], env, token) as p:
        p.wait_line("starting the web viewer", 60)
        wait_for(lambda: bool(pids_with(token)), 30, "the stuck server")
        took = p.signal_and_time(sig)
        assert took < SIGNAL_DEADLINE_S, (took, "".join(p.lines)[-2000:])
        assert LAST_RESORT not in "".join(p.lines), "".join(p.lines)[-2000:]
        wait_for(lambda: not pids_with(token), 2.0, "the stuck server to be gone")


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def silent_router() -> Iterator[tuple[str, threading.Event]]:
    """A TCP listener that accepts and never answers: a process joining it is inside its
    attempt (Zenoh's handshake waits) from the moment the returned event is set, its
    first connection accepted. Yields (endpoint, that event)."""
    accepted = threading.Event()
    held: list[socket.socket] = []
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(16)

        def accept() -> None:
            with contextlib.suppress(OSError):  # the listener closed
                while True:
                    held.append(srv.accept()[0])
                    accepted.set()

        thread = threading.Thread(target=accept, daemon=True)
        thread.start()
        try:
            yield f"tcp/127.0.0.1:{srv.getsockname()[1]}", accepted
        finally:
            with contextlib.suppress(OSError):
                srv.shutdown(socket.SHUT_RDWR)  # wakes the accept
            thread.join(timeout=5)
            for conn in held:
                conn.close()


@pytest.mark.multiprocess
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
@pytest.mark.parametrize("state", ["joining", "server-starting"])
def test_live_viz_ends_within_2_s_of_a_signal(fake_rerun: Path, sig: int, state: str) -> None:
    """``driftswarm viz`` in the middle of an attempt to join a router that never answers,
    or (a peer on its own port) waiting for a web server that never starts: ends within
    2 s either way."""
    token = fake_rerun.stem
    with silent_router() as (ep, accepted):
        bus = (["--connect", ep] if state == "joining"
               else ["--zenoh-mode", "peer", "--listen", f"tcp/127.0.0.1:{free_tcp_port()}"])
        argv = [DRIFTSWARM, "viz", "--scenario", SQUARE, "--run-id", token, *bus, "--web"]
        with started(argv, headless_env(RERUN_CLI_PATH=str(fake_rerun)), token) as p:
            if state == "joining":
                wait_for(accepted.is_set, 60, "the attempt to join")
            else:
                wait_for(lambda: bool(pids_with(str(fake_rerun))), 60, "the stuck server")
            took = p.signal_and_time(sig)
            assert took < SIGNAL_DEADLINE_S, (took, "".join(p.lines)[-2000:])
            assert LAST_RESORT not in "".join(p.lines), "".join(p.lines)[-2000:]
            wait_for(lambda: not pids_with(str(fake_rerun)), 2.0, "the stuck server to be gone")


@pytest.mark.multiprocess
@pytest.mark.parametrize(("role", "sig"), [("agent", signal.SIGTERM), ("inject", signal.SIGINT)])
def test_a_process_joining_a_router_that_never_answers_ends_on_a_signal(role: str,
                                                                      sig: int) -> None:
    """An agent (a role: SIGTERM or SIGINT sets its stop event) and a tool (Ctrl-C as
    KeyboardInterrupt), each in the middle of an attempt to join (attempts last 10 s;
    Zenoh's handshake waits for an answer that never comes), end within 2 s of the
    signal with exit code 130, not at the attempt's end or the connect timeout's. (A
    tool leaves SIGTERM to its default action, which ends it at once.)"""
    token = fresh_run_id(f"join{role}")
    argv = {"agent": [DRIFTSWARM, "agent", "--scenario", SQUARE, "--id", "1"],
            "inject": [DRIFTSWARM, "inject", "--agent", "1", "--kind", "freeze"]}[role]
    with silent_router() as (ep, accepted), \
            started([*argv, "--run-id", token, "--connect", ep], headless_env(), token) as p:
        wait_for(accepted.is_set, 60, "the attempt to join")
        took = p.signal_and_time(sig)
        assert took < SIGNAL_DEADLINE_S, (took, "".join(p.lines)[-2000:])
        assert p.proc.returncode == 130, "".join(p.lines)[-2000:]


@pytest.mark.multiprocess
def test_run_viz_without_display_ends_within_2_s_of_sigterm(tmp_path: Path) -> None:
    """``run --viz`` with no display serves the web viewer; SIGTERM while it serves the
    finished run ends the launcher and every child within 2 s."""
    rid = fresh_run_id("rviz")
    argv = [DRIFTSWARM, "run", SQUARE, "--run-id", rid, "--out", str(tmp_path), "--duration",
            "1", "--viz", "--no-progress"]
    with started(argv, headless_env(), rid) as p:
        p.wait_line("no display (DISPLAY and WAYLAND_DISPLAY unset): serving the web", 60)
        p.wait_line("keeps serving until Ctrl-C", 180)
        took = p.signal_and_time(signal.SIGTERM)
        assert took < SIGNAL_DEADLINE_S, (took, "".join(p.lines)[-2000:])
        wait_for(lambda: not pids_with(rid), 2.0, "every process of the run to exit")


def test_rerun_log_lines_take_the_one_log_format() -> None:
    from driftswarm.viz.rerun_sink import _RUST_LOG

    m = _RUST_LOG.match("2026-12-22T01:03:33.692096Z  WARN re_grpc_server: slow client")
    assert m is not None and (m["level"], m["msg"]) == ("WARN", "slow client")
