"""The one module that imports rerun: a sink for everything the swarm view shows.

Entities (batched: one entity per kind, never one per agent):

- ``swarm/agents`` points with ids; ``swarm/edges`` line strips; ``swarm/velocity``
  arrows of each agent's command; ``swarm/reference`` p* placed on the current
  centroid; ``swarm/predicted`` p̃ on the predicted asymptote ``1 ⊗ (ṽ t + b)``;
- ``errors/shape`` ``||z(t) − z̃||`` and ``errors/velocity`` ``||ṗ(t) − 1⊗ṽ||`` (the paper's
  Figure 3, right); ``commands/norm`` and ``commands/age`` one series per agent;
- ``events`` a text log of joins, losses, faults and warnings.

Everything is on the ``sim_time`` timeline (seconds of simulation time). Analytics are
off when ``CI`` is set (rerun's own rule); tests set it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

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


@dataclass(frozen=True)
class SinkSpec:
    """Where the view goes.

    Attributes
    ----------
    kind : str
        ``rrd`` (save to ``target``), ``spawn`` (native viewer), ``web`` (serve the web
        viewer on localhost and print its URL), or ``grpc`` (connect to ``target``).
    target : str
        File path for ``rrd``; URL for ``grpc``.
    web_port : int or None
    grpc_port : int or None
    """

    kind: str
    target: str = ""
    web_port: int | None = None
    grpc_port: int | None = None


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
    """

    def __init__(self, spec: SinkSpec, recording_id: str, dim: int, ids: list[int],
                 tails: NDArray[np.int64], heads: NDArray[np.int64],
                 with_blueprint: bool = True) -> None:
        self.dim = 3 if dim == 3 else 2
        self.m = dim
        self.ids = ids
        self.tails, self.heads = tails, heads
        self.rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
        self.url: str | None = None
        bp = self.blueprint() if with_blueprint else None
        if spec.kind == "rrd":
            self.rec.save(spec.target, default_blueprint=bp)
        elif spec.kind == "spawn":
            self.rec.spawn(default_blueprint=bp)
        elif spec.kind == "web":
            grpc_url = self.rec.serve_grpc(grpc_port=spec.grpc_port, default_blueprint=bp)
            rr.serve_web_viewer(web_port=spec.web_port, open_browser=False, connect_to=grpc_url)
            port = spec.web_port or 9090
            self.url = f"http://localhost:{port}/?url={grpc_url}"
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
                    rrb.TimeSeriesView(origin="errors", name="errors (paper Fig. 3, right)"),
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
        self.rec.log("errors/shape", rr.SeriesLines(names=["||z - z~||"]), static=True)
        self.rec.log("errors/velocity", rr.SeriesLines(names=["||p' - 1 (x) v~||"]),
                     static=True)
        self.rec.log("commands/norm", rr.SeriesLines(names=names), static=True)
        self.rec.log("commands/age", rr.SeriesLines(names=names), static=True)

    def swarm(self, t: float, p: FloatArray, u: FloatArray, reference: FloatArray,
              predicted: FloatArray | None) -> None:
        """One logged step of the spatial view (positions (n, m), commands (n, m))."""
        self.time(t)
        labels = [str(i) for i in self.ids]
        self.rec.log("swarm/agents", self._points(p, labels=labels, colors=AGENT_COLOR,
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

    def errors(self, t: float, shape_err: float, vel_err: float | None) -> None:
        self.time(t)
        self.rec.log("errors/shape", rr.Scalars([shape_err]))
        if vel_err is not None:
            self.rec.log("errors/velocity", rr.Scalars([vel_err]))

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

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
