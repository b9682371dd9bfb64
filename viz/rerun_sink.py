"""The one module that imports rerun: a sink for everything the swarm view shows.

Entities (batched: one entity per kind, never one per agent):

- ``swarm/agents`` points with ids; ``swarm/edges`` line strips; ``swarm/velocity``
  arrows of each agent's command; ``swarm/reference`` p* placed on the current
  centroid; ``swarm/predicted`` p̃ on the predicted asymptote ``1 ⊗ (ṽ t + b)``;
- ``errors/shape`` log10 ``‖z(t) − z̃‖`` and ``errors/velocity`` log10 ``‖ṗ(t) − 1⊗ṽ‖``
  (the paper's Figure 3, right, which has a log axis; Rerun 0.41's plots have no log
  scale, so the series hold the base-10 logarithm, norms below ``ERROR_FLOOR`` shown at
  the floor), and beside them ``error_norms/shape`` and ``error_norms/velocity``, the same
  norms as computed (units, units/s; no floor, no logarithm), to read back as values;
  ``commands/norm`` and ``commands/age`` one series per agent (above
  ``SERIES_MAX`` agents of :mod:`driftswarm.viz.view`, the swarm's min, median and max);
  points are labelled with their ids up to ``LABELS_MAX`` agents;
- ``events`` a text log of joins, losses, faults and warnings.

Everything is on the ``sim_time`` timeline (seconds of simulation time). Analytics are
off when ``CI`` is set (rerun's own rule); tests set it.

The web sink is a :class:`WebServer`: the ``rerun`` command-line program bundled with
rerun-sdk, serving the web viewer and the gRPC proxy on ``127.0.0.1`` (or the address
asked for). The SDK's own ``serve_grpc``/``serve_web_viewer`` listen on every interface
and offer no bind address, and their port closes when the recording disconnects; the
proxy process keeps every message it received for viewers that connect later, until it
is stopped.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

APP_ID = "driftswarm"
TIMELINE = "sim_time"

AGENT_COLOR = (66, 135, 245)
REF_COLOR = (160, 160, 160)
PRED_COLOR = (240, 120, 40)
SHAPE_ERROR_COLOR = (31, 119, 180)
VELOCITY_ERROR_COLOR = (214, 39, 40)

ERROR_FLOOR = 1e-16
"""Error norms below this are shown at ``log10(ERROR_FLOOR)`` (an exact zero has no log)."""
SHAPE_ERROR_LABEL = "log₁₀ ‖z(t) − z̃‖"
VELOCITY_ERROR_LABEL = "log₁₀ ‖ṗ(t) − 1⊗ṽ‖"
SHAPE_NORM_LABEL = "‖z(t) − z̃‖"
VELOCITY_NORM_LABEL = "‖ṗ(t) − 1⊗ṽ‖"

DEFAULT_BIND = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
SERVER_START_S = 30.0
"""Wall seconds the rerun server may take to report both ports listening."""
STOP_S = 1.0
"""Wall seconds a stopped rerun server gets after SIGTERM before SIGKILL."""
START_POLL_S = 0.02
"""While the rerun server starts, the stop event is looked at this often (s)."""
FLUSH_S = 10.0
"""Wall seconds :meth:`RerunSink.close` waits for logged data to leave (a viewer that
died never takes it)."""


@dataclass(frozen=True)
class SinkSpec:
    """Where the view goes.

    Attributes
    ----------
    kind : str
        ``rrd`` (save to ``target``), ``spawn`` (native viewer), ``web`` (serve the web
        viewer on ``bind`` and print its URL), or ``grpc`` (connect to ``target``).
    target : str
        File path for ``rrd``; URL for ``grpc``.
    web_port : int or None
        HTTP port of the web viewer (None: 9090).
    grpc_port : int or None
        Port of the gRPC proxy the web viewer reads from (None: 9876).
    bind : str
        IP address both web ports listen on: ``127.0.0.1`` unless asked otherwise
        (``0.0.0.0`` or ``::`` for every interface).
    """

    kind: str
    target: str = ""
    web_port: int | None = None
    grpc_port: int | None = None
    bind: str = DEFAULT_BIND


class ViewerError(RuntimeError):
    """A viewer did not start; the message says why and what to do instead."""


class WebServerError(ViewerError):
    """The rerun server did not start (a port taken, say); the message says why."""


def _popen(argv: list[str], **kw: Any) -> subprocess.Popen[Any]:
    """Start the rerun program; a missing or unusable one is a :class:`ViewerError`."""
    try:
        return subprocess.Popen(argv, **kw)
    except OSError as exc:
        raise ViewerError(f"cannot start the rerun program {argv[0]}: "
                          f"{exc.strerror or exc} (reinstall rerun-sdk, or point "
                          "RERUN_CLI_PATH at a rerun program)") from exc


class Stopped(Exception):
    """The stop event was set while the rerun server started: the server was killed and
    nothing was logged."""


class _PortRace(Exception):
    """A port found free was taken by the time rerun bound it (another server starting
    at the same moment)."""


START_ATTEMPTS = 3
"""Starts of the rerun server tried when ports found free are taken as it starts (only
for ports not asked for: each new attempt picks them again)."""

SPAWN_PORT = 9876
"""The port a spawned native viewer listens on (rerun's default)."""


def rerun_program() -> str:
    """Path of the ``rerun`` program bundled with rerun-sdk, in the running interpreter's
    own packages (``RERUN_CLI_PATH`` wins): found without ``PATH``, so
    ``.venv/bin/driftswarm view RUN`` works from outside the virtual environment."""
    if "RERUN_CLI_PATH" in os.environ:
        return os.environ["RERUN_CLI_PATH"]
    import rerun_cli

    return str(Path(rerun_cli.__file__).parent / "rerun")


_SERVERS: set[WebServer] = set()
"""Rerun server processes this process started and has not stopped."""


def kill_servers() -> None:
    """SIGKILL every rerun server this process started (for an exit that cannot wait)."""
    for server in list(_SERVERS):
        if server.proc.poll() is None:
            server.proc.kill()
        _SERVERS.discard(server)


SPAWN_START_S = 20.0
"""Wall seconds a native viewer may take to listen on :data:`SPAWN_PORT`."""


def spawn_viewer() -> None:
    """Start the native viewer (its own session: the window outlives this process) and
    wait until it listens on :data:`SPAWN_PORT`; a viewer already listening there is
    used as it is.

    Raises
    ------
    ViewerError
        The viewer exited (no window could be opened) or did not listen within
        ``SPAWN_START_S``.
    """
    from driftswarm.viz.display import port_taken

    if port_taken("127.0.0.1", SPAWN_PORT):
        return
    argv = [rerun_program(), "--port", str(SPAWN_PORT), "--expect-data-soon"]
    proc = _popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                  stderr=subprocess.DEVNULL, start_new_session=True,
                  env=dict(os.environ, RERUN_APP_ONLY="true"))
    deadline = time.monotonic() + SPAWN_START_S
    while not port_taken("127.0.0.1", SPAWN_PORT):
        if proc.poll() is not None or time.monotonic() > deadline:
            if proc.poll() is None:
                proc.kill()
            shown = ", ".join(f"{v}={os.environ.get(v, '')!r}"
                              for v in ("DISPLAY", "WAYLAND_DISPLAY"))
            raise ViewerError(f"the native viewer did not start (no window on {shown}?): "
                              "use --web (the web viewer) or --rrd FILE")
        time.sleep(0.1)


def check_ports(bind: str, grpc_port: int | None, web_port: int | None) -> None:
    """Raise :class:`WebServerError` if a port asked for is taken on ``bind`` (before
    anything starts; :class:`WebServer` checks again)."""
    _pick_port(bind, grpc_port, DEFAULT_GRPC_PORT, "--grpc-port")
    _pick_port(bind, web_port, DEFAULT_WEB_PORT, "--web-port")


def _pick_port(bind: str, asked: int | None, default: int, option: str,
               avoid: int | None = None) -> int:
    """``asked`` if free on ``bind``; with nothing asked, ``default`` if free, else a
    free port. A taken port that was asked for is a :class:`WebServerError`."""
    from driftswarm.viz.display import free_port, port_taken

    if asked is not None:
        if port_taken(bind, asked):
            raise WebServerError(f"port {asked} on {bind} is taken by another program "
                                 f"(another viewer?): choose another {option}, or leave it "
                                 "out for a free one")
        return asked
    if default != avoid and not port_taken(bind, default):
        return default
    port = free_port(bind)
    while port == avoid:
        port = free_port(bind)
    return port


class WebServer:
    """The web viewer and the gRPC proxy it reads from, served by a ``rerun`` process.

    The process keeps serving, and keeps what it received, until :meth:`stop` (or until
    its process group is signalled: it shares its parent's). The constructor returns once
    the program reported both ports listening.

    Parameters
    ----------
    bind : str
        IP address both ports listen on.
    grpc_port, web_port : int or None
        None: rerun's defaults, 9876 and 9090, or a free port where those are taken.
        A port asked for that is taken is an error: never another server's URL.
    stop : threading.Event or None
        Set (by SIGINT or SIGTERM) while the server starts: the server is killed at once
        and :class:`Stopped` raised.

    Attributes
    ----------
    url : str
        What to open in a browser: the web viewer, told where the data is.
    grpc_url : str
        Where a recording (or an agent's own view) connects to log into it.

    Raises
    ------
    WebServerError
        A port asked for is taken, or the program exited, reported a taken port or stayed
        silent for ``SERVER_START_S``; the message says why.
    Stopped
        ``stop`` was set before the server was up.
    """

    def __init__(self, bind: str = DEFAULT_BIND, grpc_port: int | None = None,
                 web_port: int | None = None, stop: threading.Event | None = None) -> None:
        for attempt in range(START_ATTEMPTS):
            try:
                self._start(bind, grpc_port, web_port, stop)
                return
            except _PortRace:
                if (grpc_port is not None and web_port is not None) or \
                        attempt == START_ATTEMPTS - 1:
                    raise WebServerError(
                        f"the rerun web server ({bind}, ports {self.grpc_port} and "
                        f"{self.web_port}) did not start: a port was taken by another "
                        "program as it started (choose others with --web-port/--grpc-port)"
                    ) from None

    def _start(self, bind: str, grpc_port: int | None, web_port: int | None,
               stop: threading.Event | None) -> None:
        """One attempt; :class:`_PortRace` if rerun found a port taken as it started."""
        self.bind = bind
        self.grpc_port = _pick_port(bind, grpc_port, DEFAULT_GRPC_PORT, "--grpc-port")
        self.web_port = _pick_port(bind, web_port, DEFAULT_WEB_PORT, "--web-port",
                                   avoid=self.grpc_port)
        wildcard = bind in ("0.0.0.0", "::", "")
        local = "127.0.0.1" if wildcard or bind.startswith("127.") else bind
        host = _url_host(_public_host() if wildcard else local)
        self.grpc_url = f"rerun+http://{_url_host(local)}:{self.grpc_port}/proxy"
        public_grpc = f"rerun+http://{host}:{self.grpc_port}/proxy"
        self.url = f"http://{host}:{self.web_port}/?url={quote(public_grpc, safe=':/[]')}"
        argv = [rerun_program(), "--serve-web", "--bind", bind, "--port", str(self.grpc_port),
                "--web-viewer-port", str(self.web_port)]
        if not (bind.startswith("127.") or bind == "::1"):
            # a browser on another host loads the viewer from an origin that is not localhost
            argv += ["--cors-allow-origin", f"http://*:{self.web_port}"]
        env = dict(os.environ, NO_COLOR="1", RUST_LOG_STYLE="never")
        self.proc = _popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True, env=env)
        _SERVERS.add(self)
        self._up = threading.Event()
        self._last = ""
        self._taken = False
        threading.Thread(target=self._watch, name="rerun-server", daemon=True).start()
        if not self._wait_up(stop) or self.proc.poll() is not None or self._taken:
            self.stop()
            if self._taken:
                raise _PortRace
            raise WebServerError(f"the rerun web server ({bind}, ports {self.grpc_port} and "
                                 f"{self.web_port}) did not start: {self._last or 'no output'}")

    def _wait_up(self, stop: threading.Event | None) -> bool:
        """Wait up to ``SERVER_START_S`` for :meth:`_watch`'s verdict; :class:`Stopped`
        (the server killed) as soon as ``stop`` is set."""
        deadline = time.monotonic() + SERVER_START_S
        while not self._up.wait(START_POLL_S if stop is not None else SERVER_START_S):
            if stop is not None and stop.is_set():
                self.proc.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    self.proc.wait(STOP_S)  # reaped
                _SERVERS.discard(self)
                raise Stopped
            if time.monotonic() > deadline:
                return False
        return True

    def _watch(self) -> None:
        """Wait for both "listening" lines, then pass on rerun's warnings and errors."""
        assert self.proc.stderr is not None
        seen: set[str] = set()
        for line in self.proc.stderr:
            text = line.strip()
            self._last = text or self._last
            if "already in use" in text.lower():
                # rerun then points at whoever holds the port: that is not our server
                self._taken = True
                self._up.set()
                continue
            for mark in ("Listening for gRPC", "Hosting a web-viewer"):
                if mark in text:
                    seen.add(mark)
            if len(seen) == 2:
                self._up.set()
            m = _RUST_LOG.match(text)
            if m and m["level"] in ("WARN", "ERROR"):
                level = "warning" if m["level"] == "WARN" else "error"
                print(f"driftswarm rerun: {level}: {m['msg']}", file=sys.stderr, flush=True)
        self._up.set()  # the program ended: the constructor looks at its exit

    def stop(self) -> None:
        """End the server process (SIGTERM, then SIGKILL after ``STOP_S``); both ports
        close."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=STOP_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=STOP_S)
        _SERVERS.discard(self)


_RUST_LOG = re.compile(r"^\S+\s+(?P<level>TRACE|DEBUG|INFO|WARN|ERROR)\s+(?:\S+:\s+)?(?P<msg>.*)$")
"""A line of the rerun program's log: ``<time> <LEVEL> <target>: <message>``."""


def _public_host() -> str:
    import socket

    return socket.gethostname()


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


LABELS_MAX = 200
"""Points are labelled with their agent ids up to this many agents (beyond, labels are
unreadable, and would be ten thousand strings per logged step)."""


class RerunSink:
    """A rerun recording for one run.

    Parameters
    ----------
    spec : SinkSpec
    recording_id : str
        Shared by every process that logs into this run's recording.
    dim : int
        2 or 3 (3D scenarios are shown in 3D; 1D is drawn on the x axis).
    ids : sequence of int
    tails, heads : ndarray of int
        Edge endpoints (agent indices).
    with_blueprint : bool
        Send the default layout (the view process does; agents logging their own view
        into the same recording do not).
    stop : threading.Event or None
        A web sink's server start ends with :class:`Stopped` once this is set.
    """

    def __init__(self, spec: SinkSpec, recording_id: str, dim: int, ids: list[int],
                 tails: NDArray[np.int64], heads: NDArray[np.int64],
                 with_blueprint: bool = True, stop: threading.Event | None = None) -> None:
        self.dim = 3 if dim == 3 else 2
        self.m = dim
        self.ids = ids
        self._labels = [str(a) for a in ids] if len(ids) <= LABELS_MAX else None
        self.tails, self.heads = tails, heads
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self.url: str | None = None
        self.server: WebServer | None = None
        bp = self.blueprint() if with_blueprint else None
        if spec.kind == "rrd":
            self.rec.save(spec.target, default_blueprint=bp)
        elif spec.kind == "spawn":
            spawn_viewer()
            self.rec.connect_grpc(f"rerun+http://127.0.0.1:{SPAWN_PORT}/proxy",
                                  default_blueprint=bp)
        elif spec.kind == "web":
            self.server = WebServer(spec.bind, spec.grpc_port, spec.web_port, stop)
            self.rec.connect_grpc(self.server.grpc_url, default_blueprint=bp)
            self.url = self.server.url
        elif spec.kind == "grpc":
            self.rec.connect_grpc(spec.target, default_blueprint=bp)
        else:
            raise ValueError(f"unknown sink kind {spec.kind!r}")

    # --- layout --------------------------------------------------------------------------
    def blueprint(self) -> rrb.Blueprint:
        """The default layout: swarm view left, error and command series right."""
        spatial: Any = rrb.Spatial3DView if self.dim == 3 else rrb.Spatial2DView
        return rrb.Blueprint(
            rrb.Horizontal(
                spatial(origin="swarm", name="swarm"),
                rrb.Vertical(
                    rrb.TimeSeriesView(origin="errors",
                                       name="log₁₀ error norms (paper Fig. 3, right)"),
                    rrb.TimeSeriesView(origin="commands/norm", name="command norms"),
                    rrb.TimeSeriesView(origin="commands/age", name="neighbour data age"),
                    rrb.TextLogView(origin="events", name="events"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    # --- helpers ----------------------------------------------------------------------
    def _pts(self, p: FloatArray) -> FloatArray:
        p = np.asarray(p, dtype=np.float64).reshape(-1, self.m)
        if self.m == 1:
            return np.concatenate([p, np.zeros_like(p)], axis=1)
        return p

    def _points(self, p: FloatArray, **kw: Any) -> Any:
        return (rr.Points3D if self.dim == 3 else rr.Points2D)(self._pts(p), **kw)

    def _strips(self, p: FloatArray, **kw: Any) -> Any:
        q = self._pts(p)
        strips: Any = np.stack([q[self.tails], q[self.heads]], axis=1).astype(np.float32)
        return (rr.LineStrips3D if self.dim == 3 else rr.LineStrips2D)(strips, **kw)

    def time(self, t: float) -> None:
        self.rec.set_time(TIMELINE, duration=float(t))

    # --- content ----------------------------------------------------------------------
    def static(self, names: list[str]) -> None:
        """Series names and styles that never change."""
        self.rec.log("errors/shape", rr.SeriesLines(names=[SHAPE_ERROR_LABEL],
                                                    colors=[SHAPE_ERROR_COLOR]), static=True)
        self.rec.log("errors/velocity", rr.SeriesLines(names=[VELOCITY_ERROR_LABEL],
                                                       colors=[VELOCITY_ERROR_COLOR]),
                     static=True)
        self.rec.log("error_norms/shape", rr.SeriesLines(names=[SHAPE_NORM_LABEL],
                                                         colors=[SHAPE_ERROR_COLOR]), static=True)
        self.rec.log("error_norms/velocity", rr.SeriesLines(names=[VELOCITY_NORM_LABEL],
                                                            colors=[VELOCITY_ERROR_COLOR]),
                     static=True)
        self.rec.log("commands/norm", rr.SeriesLines(names=names), static=True)
        self.rec.log("commands/age", rr.SeriesLines(names=names), static=True)

    def swarm(self, t: float, p: FloatArray, u: FloatArray, reference: FloatArray,
              predicted: FloatArray | None) -> None:
        """One logged step of the spatial view (positions (n, m), commands (n, m))."""
        self.time(t)
        self.rec.log("swarm/agents", self._points(p, labels=self._labels, colors=AGENT_COLOR,
                                                   radii=0.6))
        self.rec.log("swarm/edges", self._strips(p, colors=AGENT_COLOR, radii=0.1))
        arrows: Any = rr.Arrows3D if self.dim == 3 else rr.Arrows2D
        self.rec.log("swarm/velocity", arrows(origins=self._pts(p), vectors=self._pts(u)))
        self.rec.log("swarm/reference", self._strips(reference, colors=REF_COLOR, radii=0.08))
        self.rec.log("swarm/reference/points", self._points(reference, colors=REF_COLOR,
                                                             radii=0.3))
        if predicted is not None:
            self.rec.log("swarm/predicted", self._strips(predicted, colors=PRED_COLOR,
                                                         radii=0.08))
            self.rec.log("swarm/predicted/points", self._points(predicted, colors=PRED_COLOR,
                                                                 radii=0.3))

    def headings(self, t: float, p: FloatArray, u: FloatArray, headings: FloatArray,
                 offsets: FloatArray) -> None:
        """The unicycles' bodies at ``t``: an arrow from each axle along its heading to its
        offset point (the agent's dot), a small dot at the axle, and the velocity arrows
        redrawn as the offset points' velocities (a unicycle's command is ``(v, ω)``).

        Parameters
        ----------
        p : ndarray, shape (n, 2)
            Offset points (units).
        u : ndarray, shape (n, 2)
            Commands: ``(v, ω)`` on unicycle rows (units/s, rad/s), velocities elsewhere.
        headings : ndarray, shape (n,)
            θ (rad).
        offsets : ndarray, shape (n,)
            ``ℓ`` of each unicycle, 0 for other bodies (drawn without a heading).
        """
        uni = offsets > 0
        if self.m != 2 or not uni.any():
            return
        self.time(t)
        e = np.stack([np.cos(headings), np.sin(headings)], axis=1)
        axle = p[uni] - offsets[uni, None] * e[uni]
        self.rec.log("swarm/bodies/heading", rr.Arrows2D(
            origins=axle, vectors=offsets[uni, None] * e[uni], colors=AGENT_COLOR, radii=0.08))
        self.rec.log("swarm/bodies/axle", rr.Points2D(axle, colors=AGENT_COLOR, radii=0.25))
        vel = np.array(u, dtype=np.float64)
        perp = np.stack([-e[:, 1], e[:, 0]], axis=1)
        vel[uni] = u[uni, :1] * e[uni] + offsets[uni, None] * u[uni, 1:2] * perp[uni]
        self.rec.log("swarm/velocity", rr.Arrows2D(origins=p, vectors=vel))

    def errors(self, t: float, shape_err: float, vel_err: float | None) -> None:
        """The two error norms at ``t`` (s), logged as log10 (floored at ``ERROR_FLOOR``),
        for the plot, and as they are (``error_norms/*``)."""
        self.time(t)
        self.rec.log("errors/shape", rr.Scalars([log10_error(shape_err)]))
        self.rec.log("error_norms/shape", rr.Scalars([float(shape_err)]))
        if vel_err is not None:
            self.rec.log("errors/velocity", rr.Scalars([log10_error(vel_err)]))
            self.rec.log("error_norms/velocity", rr.Scalars([float(vel_err)]))

    def commands(self, t: float, norms: FloatArray, ages: FloatArray) -> None:
        self.time(t)
        self.rec.log("commands/norm", rr.Scalars(np.asarray(norms, dtype=np.float64)))
        self.rec.log("commands/age", rr.Scalars(np.asarray(ages, dtype=np.float64)))

    def event(self, t: float, text: str, level: str = "INFO") -> None:
        self.time(t)
        self.rec.log("events", rr.TextLog(text, level=level))

    def agent_view(self, agent: int, t: float, own: FloatArray, measured: FloatArray) -> None:
        """What agent ``agent``'s distorted sensor measured: arrows from its true position
        to where it believes each neighbour is (``p_i - ẑ_ij``)."""
        self.time(t)
        arrows: Any = rr.Arrows3D if self.dim == 3 else rr.Arrows2D
        origin = np.repeat(self._pts(own), len(measured), axis=0)
        self.rec.log(f"swarm/sensed/{agent}", arrows(origins=origin,
                                                     vectors=-self._pts(measured)))

    def flush(self) -> None:
        """Block until everything logged so far has left for the sink (at most
        ``FLUSH_S``)."""
        self.rec.flush(timeout_sec=FLUSH_S)

    def close(self) -> None:
        """Flush (at most ``FLUSH_S``) and disconnect. A web sink's server keeps serving
        until :meth:`stop_serving`."""
        self.rec.flush(timeout_sec=FLUSH_S)
        self.rec.disconnect()

    def stop_serving(self) -> None:
        """Stop the web server, if this sink has one (both ports close)."""
        if self.server is not None:
            self.server.stop()


def log10_error(norm: float) -> float:
    """``log10(max(norm, ERROR_FLOOR))``: what the error series show for a norm."""
    return float(np.log10(max(float(norm), ERROR_FLOOR)))
