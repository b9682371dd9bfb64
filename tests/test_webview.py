"""The web viewer: what it serves, where it listens, how long, and what a browser sees."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from driftswarm.deploy.launch_plan import free_port
from tests.browser import (
    Page,
    chromium,
    chromium_path,
    screenshot_when,
    settled_screenshot,
    shows_the_swarm,
)
from tests.procs import CLI, ROOT, fresh_run_id, pids_with, reap, run_cli, started, wait_for

SQUARE = str(ROOT / "scenarios" / "square_maneuver.toml")
PAPER = str(ROOT / "scenarios" / "paper_tree9.toml")


def listen_addresses(port: int) -> set[str]:
    """IPv4/IPv6 addresses (hex, as in /proc/net/tcp*) with a socket listening on ``port``."""
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            addr, hexport = local.split(":")
            if state == "0A" and int(hexport, 16) == port:
                out.add(addr)
    return out


LOOPBACK = "0100007F"
"""127.0.0.1 as /proc/net/tcp writes it."""


class Lines:
    """The lines a process writes to stderr, collected by a thread."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stderr is not None
        self.lines: list[str] = []
        stream = proc.stderr

        def pump() -> None:
            for line in stream:
                self.lines.append(line)

        threading.Thread(target=pump, daemon=True).start()

    def find(self, text: str) -> str | None:
        return next((ln for ln in list(self.lines) if text in ln), None)

    def wait(self, text: str, timeout: float) -> str:
        wait_for(lambda: self.find(text) is not None, timeout, repr(text))
        line = self.find(text)
        assert line is not None
        return line


def url_of(line: str) -> tuple[str, list[int]]:
    url = line.split(" at ", 1)[1].split()[0]
    return url, [int(p) for p in re.findall(r":(\d{4,5})/", url)]


def test_error_series_are_log10_with_the_papers_labels(tmp_path: Path) -> None:
    from rerun import chunk

    from driftswarm.viz.rerun_sink import (
        SHAPE_ERROR_LABEL,
        VELOCITY_ERROR_LABEL,
        RerunSink,
        SinkSpec,
    )

    path = tmp_path / "e.rrd"
    sink = RerunSink(SinkSpec("rrd", str(path)), "rid", 2, [1, 2], np.array([0]), np.array([1]))
    sink.static(["1", "2"])
    sink.errors(0.0, 1e-3, 2.5e-5)
    sink.errors(1.0, 0.0, None)  # an exact zero shows at the floor, not as -inf
    sink.close()
    vals: dict[str, list[float]] = {}
    names: dict[str, list[str]] = {}
    for c in chunk.RrdReader(str(path)).stream().to_chunks():
        rb = c.to_record_batch()
        for col in rb.schema.names:
            if col.endswith("Scalars:scalars"):
                vals.setdefault(str(c.entity_path), []).extend(
                    v[0] for v in rb.column(col).to_pylist() if v)
            if col.endswith("SeriesLines:names"):
                names[str(c.entity_path)] = rb.column(col).to_pylist()[0]
    np.testing.assert_allclose(vals["/errors/shape"], [-3.0, -16.0])
    np.testing.assert_allclose(vals["/errors/velocity"], [np.log10(2.5e-5)])
    assert names["/errors/shape"] == [SHAPE_ERROR_LABEL] == ["log₁₀ ‖z(t) − z̃‖"]
    assert names["/errors/velocity"] == [VELOCITY_ERROR_LABEL] == ["log₁₀ ‖ṗ(t) − 1⊗ṽ‖"]


def test_view_for_needs_web(tmp_path: Path) -> None:
    res = run_cli(["view", str(tmp_path), "--rrd", str(tmp_path / "x.rrd"), "--for", "3"],
                  fresh_run_id("vfor"), 60)
    assert res.returncode == 2
    assert "--for" in res.stderr and "Traceback" not in res.stderr


def test_view_of_a_directory_without_a_run_exits_2(tmp_path: Path) -> None:
    res = run_cli(["view", str(tmp_path), "--web"], fresh_run_id("vnone"), 60)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "not a run directory" in res.stderr


@pytest.fixture
def square_run(square_run_rrd: tuple[Path, Path]) -> Path:
    """The session's recorded square run (:func:`tests.conftest.square_run_rrd`)."""
    return square_run_rrd[0]


@pytest.mark.multiprocess
def test_view_web_serves_on_loopback_for_the_time_asked(square_run: Path) -> None:
    web, grpc = free_port(), free_port()
    argv = [*CLI, "view", str(square_run), "--web", "--web-port", str(web), "--grpc-port",
            str(grpc), "--for", "4"]
    with started(argv, f"--web-viewer-port {web}") as proc:  # the token finds rerun's server
        err = Lines(proc)
        url, ports = url_of(err.wait("web viewer at", 60))
        assert ports == [web, grpc], url
        assert url.startswith(f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/")
        assert err.find("until 4 s pass or Ctrl-C") is not None
        t0 = time.monotonic()
        for port in (web, grpc):  # serving after the replay ended, on loopback only
            assert listen_addresses(port) == {LOOPBACK}, port
        assert proc.wait(timeout=30) == 0
        assert time.monotonic() - t0 > 2.0  # held for --for, did not exit at once
    for port in (web, grpc):
        assert listen_addresses(port) == set(), port


@pytest.mark.multiprocess
def test_view_web_bind_opens_the_ports_on_purpose(square_run: Path) -> None:
    web, grpc = free_port(), free_port()
    token = f"--web-port {web}"
    with started([*CLI, "view", str(square_run), "--web", "--web-port", str(web),
                  "--grpc-port", str(grpc), "--bind", "0.0.0.0", "--for", "60"], token) as proc:
        err = Lines(proc)
        err.wait("web viewer at", 60)
        for port in (web, grpc):
            assert listen_addresses(port) == {"00000000"}, port
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    for port in (web, grpc):
        assert listen_addresses(port) == set(), port


@pytest.mark.multiprocess
def test_run_viz_web_keeps_serving_until_ctrl_c(tmp_path: Path) -> None:
    rid = fresh_run_id("wkeep")
    ports: list[int] = []
    with started([*CLI, "run", SQUARE, "--run-id", rid, "--out", str(tmp_path), "--duration",
                  "2", "--mode", "realtime", "--viz", "web", "--no-progress"], rid) as proc, \
            _reaping_rerun(ports):
        err = Lines(proc)
        url, found = url_of(err.wait("web viewer at", 120))
        ports += found
        assert len(ports) == 2 and url.startswith("http://127.0.0.1:")
        err.wait("keeps serving until Ctrl-C", 120)
        assert (tmp_path / rid / "meta.json").exists()  # the run itself is over
        for port in ports:
            assert listen_addresses(port) == {LOOPBACK}, port
        assert proc.poll() is None
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=15) == 0  # the run's own exit code, not 130
        wait_for(lambda: not pids_with(rid), 5.0, "every process of the run to exit")
    wait_for(lambda: all(listen_addresses(p) == set() for p in ports), 5.0, "the ports to close")


@contextlib.contextmanager
def _reaping_rerun(ports: list[int]) -> Iterator[None]:
    """On exit, kill a rerun server left on the web port in ``ports[0]`` (the launcher's
    process group holds it; a failed test may leave it behind)."""
    try:
        yield
    finally:
        if ports:
            reap(f"--web-viewer-port {ports[0]}")


# --- in a browser ----------------------------------------------------------------------

DOCS_SCREENSHOT = ROOT / "docs" / "web_view.png"
"""Where the live-run browser test saves its screenshot when ``DRIFTSWARM_DOCS_SCREENSHOT``
is set (the README shows it)."""


@pytest.fixture(scope="module")
def browser() -> Iterator[Page]:
    if chromium_path() is None:
        pytest.skip("no chromium on PATH (.ci/run installs Debian's chromium)")
    with chromium(free_port()) as page:
        yield page


def _sees_the_swarm(rgb: np.ndarray) -> bool:  # type: ignore[type-arg]
    from driftswarm.viz.rerun_sink import AGENT_COLOR, PRED_COLOR

    return shows_the_swarm(rgb, AGENT_COLOR, PRED_COLOR)


@pytest.mark.multiprocess
@pytest.mark.timeout(300)
def test_browser_shows_the_live_run(browser: Page, tmp_path: Path) -> None:
    rid = fresh_run_id("wlive")
    ports: list[int] = []
    with started([*CLI, "run", PAPER, "--run-id", rid, "--out", str(tmp_path), "--duration",
                  "10", "--mode", "realtime", "--speed", "5", "--viz", "web", "--no-progress"],
                 rid) as proc, _reaping_rerun(ports):
        err = Lines(proc)
        url, found = url_of(err.wait("web viewer at", 120))
        ports += found
        png = screenshot_when(browser, url, _sees_the_swarm, 90)
        (tmp_path / "live.png").write_bytes(png)
        err.wait("keeps serving until Ctrl-C", 60)
        if os.environ.get("DRIFTSWARM_DOCS_SCREENSHOT"):  # the whole run, once drawn
            screenshot_when(browser, url, _sees_the_swarm, 90)
            DOCS_SCREENSHOT.write_bytes(settled_screenshot(browser, 60))
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    wait_for(lambda: all(listen_addresses(p) == set() for p in ports), 5.0, "the ports to close")


@pytest.mark.multiprocess
@pytest.mark.timeout(180)
def test_browser_shows_the_replay(browser: Page, square_run: Path) -> None:
    web, grpc = free_port(), free_port()
    with started([*CLI, "view", str(square_run), "--web", "--web-port", str(web),
                  "--grpc-port", str(grpc), "--for", "150"], f"--web-viewer-port {web}") as proc:
        err = Lines(proc)
        url, _ = url_of(err.wait("web viewer at", 60))
        screenshot_when(browser, url, _sees_the_swarm, 90)
        assert proc.poll() is None  # still serving
        os.kill(proc.pid, signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    for port in (web, grpc):
        assert listen_addresses(port) == set(), port


def test_a_blank_page_and_the_welcome_page_do_not_pass() -> None:
    """The pixel check itself: white, and a page without the predicted shape, fail."""
    white = np.full((800, 1280, 3), 255, np.uint8)
    assert not _sees_the_swarm(white)
    agents_only = white.copy()
    agents_only[100:200, 100:200] = (66, 135, 245)
    assert not _sees_the_swarm(agents_only)
    both = agents_only.copy()
    both[300:320, 100:300] = (240, 120, 40)
    assert _sees_the_swarm(both)
