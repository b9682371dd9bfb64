"""Headless Chromium driven over the DevTools protocol, for tests of the web viewer.

Debian's ``chromium`` (``.ci/run`` installs it when missing) renders the Rerun web viewer
with software WebGL 2 (SwiftShader). The browser runs in its own session with a fresh
profile and without background networking (this machine refuses outside connections);
:func:`chromium` kills its whole process group on exit, renderer and GPU processes
included.
"""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import tempfile
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from tests.procs import wait_for

WIDTH, HEIGHT = 1280, 800


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


class Page:
    """One browser tab over its DevTools websocket."""

    def __init__(self, ws_url: str) -> None:
        import websocket

        self.ws = websocket.create_connection(ws_url, timeout=120, suppress_origin=True)
        self._id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise AssertionError(f"{method}: {msg['error']}")
                result: dict[str, Any] = msg.get("result", {})
                return result

    def navigate(self, url: str) -> None:
        self.call("Page.enable")
        self.call("Page.navigate", url=url)

    def screenshot(self) -> bytes:
        """The page as PNG bytes."""
        data = self.call("Page.captureScreenshot", format="png")["data"]
        return base64.b64decode(data)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.ws.close()


@contextmanager
def chromium(port: int) -> Iterator[Page]:
    """A headless Chromium with DevTools on ``port``, one blank tab open."""
    exe = chromium_path()
    assert exe is not None, "no chromium (apt-get install -y chromium)"
    profile = tempfile.mkdtemp(prefix="driftswarm-chromium-")
    argv = [exe, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
            "--enable-unsafe-swiftshader", f"--remote-debugging-port={port}",
            "--remote-debugging-address=127.0.0.1", "--no-first-run",
            "--no-default-browser-check", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--disable-extensions",
            f"--window-size={WIDTH},{HEIGHT}", f"--user-data-dir={profile}", "about:blank"]
    proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    page: Page | None = None
    try:
        base = f"http://127.0.0.1:{port}"

        def targets() -> list[dict[str, Any]]:
            try:
                with urllib.request.urlopen(f"{base}/json/list", timeout=2) as r:
                    out: list[dict[str, Any]] = json.load(r)
                    return out
            except OSError:
                return []

        wait_for(lambda: any(t.get("type") == "page" for t in targets()), 60,
                 "chromium's DevTools endpoint")
        tab = next(t for t in targets() if t.get("type") == "page")
        page = Page(tab["webSocketDebuggerUrl"])
        page.call("Emulation.setDeviceMetricsOverride", width=WIDTH, height=HEIGHT,
                  deviceScaleFactor=1, mobile=False)
        yield page
    finally:
        if page is not None:
            page.close()
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=10)
        shutil.rmtree(profile, ignore_errors=True)


def decode_png(png: bytes) -> np.ndarray[Any, np.dtype[np.uint8]]:
    """PNG bytes → (H, W, 3) uint8 RGB."""
    import matplotlib.image as mpimg

    img = mpimg.imread(io.BytesIO(png), format="png")
    rgb = np.asarray(img[..., :3])
    if rgb.dtype != np.uint8:
        rgb = np.round(rgb * 255).astype(np.uint8)
    return rgb


def colour_pixels(rgb: np.ndarray[Any, Any], colour: tuple[int, int, int], tol: int = 16) -> int:
    """How many pixels are within ``tol`` of ``colour`` in every channel."""
    diff = np.abs(rgb.astype(np.int16) - np.array(colour, dtype=np.int16))
    return int(np.count_nonzero(np.all(diff <= tol, axis=-1)))


def shows_the_swarm(rgb: np.ndarray[Any, Any], agent: tuple[int, int, int],
                    predicted: tuple[int, int, int], min_pixels: int = 100) -> bool:
    """The 2D view (the left half of the viewer's layout) holds agents in ``agent``
    colour and the predicted shape in ``predicted`` colour: neither a blank page, a
    loading screen nor Rerun's welcome page has both."""
    left = rgb[:, : rgb.shape[1] // 2]
    return (colour_pixels(left, agent) >= min_pixels
            and colour_pixels(left, predicted) >= min_pixels // 4)


def screenshot_when(page: Page, url: str, ok: Any, timeout: float) -> bytes:
    """Load ``url`` and take screenshots until ``ok(rgb)`` (software rendering is slow);
    returns the PNG that passed, or raises with the last one's colour counts."""
    page.navigate(url)
    deadline = time.monotonic() + timeout
    png = b""
    while time.monotonic() < deadline:
        time.sleep(2.0)  # tests only: let the viewer draw a few frames
        png = page.screenshot()
        if ok(decode_png(png)):
            return png
    rgb = decode_png(png) if png else np.zeros((1, 1, 3), np.uint8)
    raise AssertionError(f"the page never showed the swarm in {timeout} s "
                         f"(pixel variance {float(np.var(rgb)):.1f})")


def settled_screenshot(page: Page, timeout: float, every: float = 3.0) -> bytes:
    """Screenshots until the 2D view (left half, below the top bar) stops changing between
    two of them, i.e. the viewer has drawn everything it received; the last one."""
    deadline = time.monotonic() + timeout
    prev: np.ndarray[Any, Any] | None = None
    png = page.screenshot()
    while time.monotonic() < deadline:
        time.sleep(every)  # tests only
        png = page.screenshot()
        rgb = decode_png(png)
        view = rgb[40:-40, : rgb.shape[1] // 2 - 10]
        if prev is not None and np.array_equal(view, prev):
            break
        prev = view
    return png
