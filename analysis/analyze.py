"""``driftswarm analyze RUN``: what emerged, beside what the theory predicted.

The drift velocity is a least-squares fit of the centroid over the settled tail; the
tail starts ``SETTLE_DECADES / σ`` seconds in, σ the predicted slowest rate (capped at
60 % of the run). The relative positions are the tail's mean; the convergence rate a
log-linear fit of ``||z(t) - z̃||``. Exit code 0 means the run was analysed; whether the
numbers agree is reported, and only encoded in the exit code with ``--tolerance``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from driftswarm.runtime.run_data import RunData
from driftswarm.runtime.stats import summarize
from driftswarm.schema.fault_kinds import FaultSpec, parse_fault
from driftswarm.schema.scenario import ScenarioError
from driftswarm.theory.fit import (
    convergence_rate,
    fit_velocity,
    mean_edge_vectors,
    settle_time,
    shape_error,
    velocity_error,
)
from driftswarm.theory.model import Model, build_model
from driftswarm.theory.predict import Prediction
from driftswarm.theory.segments import SegmentPrediction, predict_segment, segments

EXIT_MISMATCH = 1


@dataclass(frozen=True)
class Transient:
    """The paper's two error norms at the ends of a measured interval."""

    shape_error_at_start: float
    shape_error_at_end: float
    velocity_error_at_end: float | None


@dataclass(frozen=True)
class Measurement:
    """What a recorded interval shows, beside a prediction.

    Attributes
    ----------
    start, end : float
        The interval's first and last recorded times (simulation s).
    settle_time : float
        Where the settled tail starts (s).
    settled : bool
        False when the tail had to be cut short (the run may not have settled).
    velocity : ndarray, shape (m,)
        Least-squares drift of the centroid over the tail (units / s).
    velocity_fit_rms : float
        RMS residual of that fit (units).
    relative_positions : ndarray, shape (|E|, m)
        The tail's mean z per edge.
    velocity_error : float
        ``|v - ṽ| / |ṽ|``, or ``|v - ṽ|`` when ṽ = 0 (``velocity_error_kind`` says which).
    velocity_error_kind : str
    velocity_error_abs : float
    shape_error : float
        ``max_k |z_k - z̃_k|`` (units).
    shape_error_relative : float
        ``shape_error / max_k |z̃_k|``.
    convergence_rate : float or None
        Log-linear fit of ``||z(t) - z̃||`` (1/s).
    transient : Transient
    """

    start: float
    end: float
    settle_time: float
    settled: bool
    velocity: np.ndarray
    velocity_fit_rms: float
    relative_positions: np.ndarray
    velocity_error: float
    velocity_error_kind: str
    velocity_error_abs: float
    shape_error: float
    shape_error_relative: float
    convergence_rate: float | None
    transient: Transient

    def to_json(self) -> dict[str, Any]:
        """The JSON form (``analyze --json`` ``segments[].measured``)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out.update(velocity=self.velocity.tolist(),
                   relative_positions=self.relative_positions.tolist(),
                   transient=asdict(self.transient))
        return out


def measure(t: np.ndarray, pos: np.ndarray, tails: np.ndarray, heads: np.ndarray,
            start: float, end: float, rate: float | None, z_pred: np.ndarray,
            v_pred: np.ndarray) -> Measurement:
    """Measured drift and shape over the settled tail of [start, end], beside a prediction.

    Parameters
    ----------
    t : ndarray, shape (K,)
        Simulation times (s).
    pos : ndarray, shape (K, n, m)
    tails, heads : ndarray of int, shape (|E|,)
    start, end : float
        The interval (s).
    rate : float or None
        The predicted slowest rate (1/s): the tail starts ``SETTLE_DECADES / rate`` in.
    z_pred : ndarray, shape (|E|, m)
    v_pred : ndarray, shape (m,)
    """
    inside = _rows((t >= start - 1e-9) & (t <= end + 1e-9))
    ts, ps = t[inside], pos[inside]
    length = float(ts[-1] - ts[0]) if len(ts) > 1 else 0.0
    rel_settle, settled = settle_time(rate, length)
    tail = ts >= ts[0] + rel_settle
    if tail.sum() < 5:
        tail = ts >= ts[max(0, len(ts) - 5)]
        settled = False
    tail = _rows(tail)
    v, v_rms = fit_velocity(ts[tail], ps[tail])
    v_norm = float(np.linalg.norm(v_pred))
    v_abs = float(np.linalg.norm(v - v_pred))
    if len(tails):
        z_meas = mean_edge_vectors(ps[tail], tails, heads)
        shape_abs = float(np.max(np.linalg.norm(z_meas - z_pred, axis=1)))
        z_scale = float(np.max(np.linalg.norm(z_pred, axis=1)))
        e_shape = shape_error(ps, tails, heads, z_pred)
    else:  # a group of one body (or without an edge inside): its drift only
        z_meas = np.zeros((0, ps.shape[2]))
        shape_abs = z_scale = 0.0
        e_shape = np.zeros(len(ts))
    e_vel = velocity_error(ts[-2:], ps[-2:], v_pred)  # only its last value is reported
    return Measurement(
        start=float(ts[0]), end=float(ts[-1]), settle_time=float(ts[0] + rel_settle),
        settled=settled, velocity=v, velocity_fit_rms=v_rms, relative_positions=z_meas,
        velocity_error=v_abs / v_norm if v_norm > 1e-12 else v_abs,
        velocity_error_kind="relative" if v_norm > 1e-12 else "absolute (predicted 0)",
        velocity_error_abs=v_abs, shape_error=shape_abs,
        shape_error_relative=shape_abs / z_scale if z_scale > 0 else shape_abs,
        convergence_rate=convergence_rate(ts - ts[0], e_shape),
        transient=Transient(float(e_shape[0]), float(e_shape[-1]),
                            float(e_vel[-1]) if len(e_vel) else None))


def _rows(mask: np.ndarray) -> slice | np.ndarray:
    """The rows ``mask`` selects: a slice when they are consecutive (the times are in
    order), so that the positions are viewed, not copied; else the mask itself."""
    idx = np.flatnonzero(mask)
    if len(idx) and int(idx[-1]) - int(idx[0]) + 1 == len(idx):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return mask


CONTRADICTION_TOL = 0.05
"""A settled measurement contradicts its prediction when its relative velocity error
(absolute, units / s, where the predicted drift is 0: then against
:data:`CONTRADICTION_ABS_VELOCITY`) or its relative shape error exceeds this."""

CONTRADICTION_ABS_VELOCITY = 1e-3
"""Units / s: the largest drift measured where none is predicted that is no contradiction."""

DIVERGING = 10.0
"""A predicted-stable interval is diverging when ``||z(t) − z̃||`` ends more than this many
times above both its start and the largest ``|z̃_k|``."""


def contradictions_of(what: str, m: Measurement, z_scale: float) -> list[str]:
    """Where a settled measurement contradicts its prediction (:data:`CONTRADICTION_TOL`).

    Parameters
    ----------
    what : str
        What was measured (``segment 10 .. 20 s``, ``group [1, 2]``), for the text.
    m : Measurement
    z_scale : float
        ``max_k |z̃_k|`` of the prediction (units).
    """
    out = []
    tr = m.transient
    if tr.shape_error_at_end > DIVERGING * max(tr.shape_error_at_start, z_scale, 1e-9):
        out.append(f"{what}: predicted stable, but ||z - z~|| grew from "
                   f"{tr.shape_error_at_start:.3g} to {tr.shape_error_at_end:.3g}")
    if not m.settled:
        return out
    limit = CONTRADICTION_TOL if m.velocity_error_kind == "relative" \
        else CONTRADICTION_ABS_VELOCITY
    if not m.velocity_error <= limit:
        out.append(f"{what}: velocity error {m.velocity_error:.3g} "
                   f"({m.velocity_error_kind}) exceeds {limit:g}")
    if z_scale > 0 and not m.shape_error_relative <= CONTRADICTION_TOL:
        out.append(f"{what}: relative shape error {m.shape_error_relative:.3g} exceeds "
                   f"{CONTRADICTION_TOL:g}")
    return out


@dataclass(frozen=True)
class SegmentResult:
    """One segment between fault events: its prediction and, where it can be compared
    (predicted and stable), what the recording shows."""

    predicted: SegmentPrediction
    measured: Measurement | None = None
    groups: list[Measurement | None] | None = None
    """A split segment: each group measured beside its own prediction (same order as
    ``predicted.groups``; None for a group that cannot be measured)."""
    not_compared: list[str] = field(default_factory=list)
    """Why the segment (or a group of it) was not measured: never skipped silently."""
    contradictions: list[str] = field(default_factory=list)
    """Where what was measured contradicts the prediction (:func:`contradictions_of`)."""

    def to_json(self) -> dict[str, Any]:
        """``{"predicted": ..., "measured": ...}`` (``measured`` only where measured;
        ``measured_groups`` for a split segment; ``not_compared`` and
        ``contradictions`` always)."""
        out: dict[str, Any] = {"predicted": self.predicted.to_json()}
        if self.measured is not None:
            out["measured"] = self.measured.to_json()
        if self.groups is not None:
            out["measured_groups"] = [None if g is None else g.to_json() for g in self.groups]
        out["not_compared"] = self.not_compared
        out["contradictions"] = self.contradictions
        return out


@dataclass(frozen=True)
class Analysis:
    """A recorded run beside the theory: the result of ``driftswarm analyze``.

    Attributes
    ----------
    run : str
        The run directory.
    meta : dict
        The run's ``meta.json``.
    states : int
        Recorded states.
    t_end : float
        Simulation time of the last one (s).
    truncated : bool
        The recording ends in a partial chunk (its writer was killed).
    compared_with : str
        ``whole run`` or the segment the top-level numbers compare with.
    compared_velocity, compared_relative_positions : ndarray
        That prediction's ṽ (m,) and z̃ (|E|, m).
    measured : Measurement
        The top-level comparison.
    shape : ndarray, shape (n, m)
        The last recorded positions, centred.
    prediction : Prediction
    prediction_source : str
        ``recorded`` (the run's own prediction) or ``recomputed: <why>``
        (:attr:`~driftswarm.runtime.run_data.RunData.prediction_source`).
    segments : list of SegmentResult
    faults : list of str
        Scheduled and live faults, described.
    events : list of dict
        ``t``, ``source``, ``kind``, ``text`` of every recorded event.
    commands : dict of str to dict
        Per agent id: count, norm and age statistics, wall rate.
    messages : int
        Recorded samples.
    cut_short : bool
        meta.json is missing, or still says ``exit_reason = "running"`` with no
        ``ended``: the world was killed (or is still running).
    nonfinite : list of str
        The top-level results that came out non-finite (data too large to measure),
        reported as null in the JSON; and ``states-dropped:<reason>`` for states the
        reader refused (non-finite positions, say).
    contradictions : list of str
        Every place where a measurement contradicts its prediction (the segments', each
        group's, or the whole run's; :func:`contradictions_of`).
    """

    run: str
    meta: dict[str, Any]
    states: int
    t_end: float
    truncated: bool
    compared_with: str
    compared_velocity: np.ndarray
    compared_relative_positions: np.ndarray
    measured: Measurement
    shape: np.ndarray
    prediction: Prediction
    segments: list[SegmentResult]
    faults: list[str]
    events: list[dict[str, Any]]
    commands: dict[str, dict[str, Any]]
    messages: int
    cut_short: bool = False
    nonfinite: list[str] = field(default_factory=list)
    contradictions: list[str] = field(default_factory=list)
    prediction_source: str = "recorded"
    bodies: dict[str, Any] | None = None
    """With bodies that are not integrators: how far the run departs from the unlimited
    bodies' linear model (:func:`body_departure`)."""

    @property
    def malformed(self) -> dict[str, Any]:
        """The world's malformed-message counts (``total``, ``by_key``)."""
        return dict(self.meta.get("malformed", {"total": 0}))

    @property
    def worst_error(self) -> float:
        """The larger of the relative velocity and shape errors (for ``--tolerance``)."""
        return max(self.measured.velocity_error, self.measured.shape_error_relative)

    def _summary_rows(self) -> tuple[str, list[tuple[str, str]]]:
        from driftswarm.schema.notebook import num

        m, meta = self.measured, self.meta
        title = (f"Analysis of {self.run} (run {meta.get('run_id', '?')}, "
                 f"{meta.get('mode', '?')}): {self.states:,} states to t = {num(self.t_end)} s")
        rows = [("compared with", self.compared_with),
                ("velocity (units/s)", f"measured {num(m.velocity)}, predicted "
                 f"{num(self.compared_velocity)}: error {num(m.velocity_error, 3)} "
                 f"({m.velocity_error_kind})"),
                ("shape error (units)", f"{num(m.shape_error, 3)} (relative "
                 f"{num(m.shape_error_relative, 3)})"),
                ("convergence rate (1/s)", f"measured {num(m.convergence_rate)}, predicted "
                 f"{num(self.prediction.slowest_rate)}"),
                ("settled", "yes" if m.settled else "no (tail cut short)")]
        if self.faults:
            rows.append(("faults", f"{len(self.faults)}, {len(self.segments)} segments"))
        if self.cut_short or self.truncated:
            rows.append(("recording", "cut short" if self.cut_short else "truncated"))
        return title, rows

    def __repr__(self) -> str:
        """A few lines: measured beside predicted (never the arrays)."""
        from driftswarm.schema.notebook import text

        return text(*self._summary_rows())

    def _repr_html_(self) -> str:
        from driftswarm.schema.notebook import html

        return html(*self._summary_rows())

    def to_json(self) -> dict[str, Any]:
        """The JSON of ``driftswarm analyze --json``."""
        meta, m = self.meta, self.measured.to_json()
        return _finite_or_none({
            "run": self.run, "run_id": meta.get("run_id"), "mode": meta.get("mode"),
            "exit_reason": meta.get("exit_reason"), "states": self.states,
            "t_end": self.t_end, "truncated": self.truncated,
            "compared_with": self.compared_with,
            "compared_prediction": {"velocity": self.compared_velocity.tolist(),
                                    "relative_positions":
                                        self.compared_relative_positions.tolist()},
            **{k: m[k] for k in ("settle_time", "settled", "velocity", "velocity_fit_rms",
                                 "relative_positions", "velocity_error", "velocity_error_kind",
                                 "velocity_error_abs", "shape_error", "shape_error_relative",
                                 "convergence_rate")},
            "shape": self.shape.tolist(),
            "predicted_rate": self.prediction.slowest_rate,
            "final_shape_error_norm": self.measured.transient.shape_error_at_end,
            "final_velocity_error_norm": self.measured.transient.velocity_error_at_end,
            "segments": [s.to_json() for s in self.segments],
            "faults": self.faults, "events": self.events, "commands": self.commands,
            "missing_commands": meta.get("missing_commands"),
            "realtime": meta.get("realtime"),
            "malformed": meta.get("malformed", {"total": 0}),
            "malformed_at_agents": {k: v.get("dropped_total", 0) for k, v in
                                    meta.get("processes", {}).items()
                                    if k.startswith("agent/")},
            "messages": self.messages,
            "cut_short": self.cut_short, "nonfinite": self.nonfinite,
            "contradictions": self.contradictions,
            **({"bodies": self.bodies} if self.bodies is not None else {}),
            "predicted": self.prediction.to_json(),
            "prediction_source": self.prediction_source,
        })


def _finite_or_none(obj: Any) -> Any:
    """``obj`` as plain JSON values: numpy scalars as Python numbers, every non-finite
    float replaced by None (strict JSON has no NaN)."""
    if isinstance(obj, dict):
        return {k: _finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite_or_none(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _nonfinite(main: Measurement, run: RunData) -> list[str]:
    """Names of the top-level results that are not finite, and refused states."""
    out = [name for name, val in (
        ("velocity", main.velocity), ("velocity_error", main.velocity_error),
        ("shape_error", main.shape_error), ("positions", run.positions))
        if not np.isfinite(np.asarray(val, dtype=np.float64)).all()]
    state_key = f"/{run.meta.get('run_id', '')}/world/state"
    for row in run.undecodable.as_list():
        if row["key"].endswith(state_key) and row["reason"] != "foreign":
            out.append(f"states-dropped:{row['reason']}:{row['count']}")
    return out


def cut_short(meta: dict[str, Any]) -> bool:
    """Whether meta.json says the run never ended (missing, or ``running`` without
    ``ended``: its world was killed)."""
    return not meta or (meta.get("exit_reason") == "running" and meta.get("ended") is None)


def _outages(run: RunData) -> list[FaultSpec]:
    """Realtime intervals during which a live agent was not heard from (the world's
    ``lost`` .. ``found`` events), as ``freeze`` faults: the world applied the
    missing-command policy to the agent, exactly as it does for a frozen one."""
    out: list[FaultSpec] = []
    since: dict[int, float] = {}
    for ev in run.events:
        agent = ev.data.get("agent")
        if ev.source != "world" or not isinstance(agent, int):
            continue
        if ev.kind == "lost":
            since.setdefault(agent, ev.t)
        elif ev.kind in ("found", "left") and agent in since:
            t0 = since.pop(agent)
            if ev.t > t0:
                out.append(parse_fault({"kind": "freeze", "agent": agent, "at": t0,
                                        "until": ev.t}, run.scenario, source="recording"))
    for agent, t0 in since.items():
        out.append(parse_fault({"kind": "freeze", "agent": agent, "at": t0}, run.scenario,
                               source="recording"))
    return out


def fault_history(run: RunData) -> tuple[list[FaultSpec], list[tuple[float, float, int]]]:
    """Scheduled and live faults, and the intervals agents were dead, from a recording."""
    scen = run.scenario
    faults = list(scen.faults)
    for ev in run.events:
        if ev.kind == "fault" and ev.data.get("live"):
            raw = {k: v for k, v in ev.data.items() if k not in ("phase", "live")}
            try:
                faults.append(parse_fault(raw, scen, source="recording"))
            except ScenarioError:
                continue
    faults += _outages(run)
    down: list[tuple[float, float, int]] = []
    open_: dict[int, float] = {}
    for ev in run.events:
        agent = ev.data.get("agent")
        if ev.source != "world" or not isinstance(agent, int):
            continue
        if ev.kind == "left":
            open_[agent] = ev.t
        elif ev.kind == "rejoined" and agent in open_:
            down.append((open_.pop(agent), ev.t, agent))
    down += [(t0, math.inf, a) for a, t0 in open_.items()]
    return faults, down


def analyze(run: RunData) -> Analysis:
    """Measurements of a recorded run and their errors against the prediction.

    With faults (scheduled, live, or agents that died), each segment between fault
    events is measured beside its own prediction (``segments``), and the top-level
    numbers compare the last measured segment with its prediction.

    Raises
    ------
    ValueError
        With fewer than 10 recorded states.
    """
    with np.errstate(all="ignore"):  # huge data is reported (``nonfinite``), not warned of
        return _analyze(run)


def _analyze(run: RunData) -> Analysis:
    scen = run.scenario
    model = build_model(scen)
    pred = run.prediction
    if len(run.t) < 10:
        raise ValueError(f"{run.path}: only {len(run.t)} states recorded; nothing to analyse")
    tails, heads = scen.edge_arrays()
    t, pos = run.t, run.positions
    faults, down = fault_history(run)
    results: list[SegmentResult] = []
    if faults or down:
        for seg in segments(scen, faults, float(t[-1]), down):
            k0 = min(int(np.searchsorted(t, seg.start - 1e-9)), len(t) - 1)
            vel = None if run.body_velocities is None else run.body_velocities[k0]
            sp = predict_segment(model, scen, seg, pos[k0], vel)
            results.append(compare_segment(run, sp))
    last = next((s for s in reversed(results) if s.measured is not None), None)
    if last is not None:
        assert last.measured is not None and last.predicted.velocity is not None
        main, ref_v = last.measured, last.predicted.velocity
        ref_z = last.predicted.relative_positions
        compared = f"last segment from t = {last.predicted.start:g} s"
    else:
        ref_v, ref_z = pred.velocity, pred.relative_positions
        main = measure(t, pos, tails, heads, 0.0, float(t[-1]), pred.slowest_rate, ref_z, ref_v)
        compared = "whole run"
    contra = [c for r in results for c in r.contradictions]
    if not results and pred.stable:
        contra = contradictions_of("whole run", main,
                                   float(np.max(np.linalg.norm(np.asarray(ref_z), axis=1))))
    return Analysis(
        run=str(run.path), meta=run.meta, states=len(t), t_end=float(t[-1]),
        truncated=run.truncated, prediction_source=run.prediction_source,
        compared_with=compared, compared_velocity=ref_v,
        compared_relative_positions=ref_z, measured=main,  # type: ignore[arg-type]
        shape=pos[-1] - pos[-1].mean(axis=0), prediction=pred, segments=results,
        faults=[f.describe() for f in faults],
        events=[{"t": ev.t, "source": ev.source, "kind": ev.kind, "text": ev.text}
                for ev in run.events],
        commands=command_stats(run), messages=run.messages, cut_short=cut_short(run.meta),
        nonfinite=_nonfinite(main, run), contradictions=contra,
        bodies=body_departure(run, model) if scen.has_bodies else None)


def body_departure(run: RunData, model: Model) -> dict[str, Any]:
    """How far a run's formation points depart from the unlimited bodies' linear model
    (:func:`driftswarm.theory.body_loops.linear_trajectory`): ``departure_max`` and
    ``departure_final`` (units, the largest distance of one agent from its modelled
    point), the inputs the world clipped (``limited_inputs``), and the basis. With faults
    (scheduled, live, or agents that died) the model is each segment's closed loop
    (:func:`driftswarm.theory.segments.segment_laws`, the gains a ``gain`` fault sets; a
    ``saturation`` left out: it is what is measured), started at the recorded state at
    the segment's start (inner-loop velocities included); a segment without a linear
    model is not measured (``departure_note``). With limits that bind this is the price
    of the limits; without, it is the sampling of the commands (one tick of constant
    inputs), first order in ``dt``."""
    faults, down = fault_history(run)
    out: dict[str, Any] = {"limited_inputs": run.meta.get("body_limited")}
    dist, basis, note = departure(model, run.scenario, run.t, run.positions,
                                  run.body_velocities, faults, down)
    out["departure_basis"] = basis
    if dist is None or not np.any(np.isfinite(dist)):
        out.update(departure_max=None, departure_final=None,
                   departure_note=note or "not computed")
        return out
    out.update(departure_max=float(np.nanmax(dist)),
               departure_final=float(dist[-1]) if math.isfinite(dist[-1]) else None)
    if note:
        out["departure_note"] = note
    return out


def departure(model: Model, scen: Any, t: Any, pos: Any, vel: Any, faults: list[FaultSpec],
              down: list[tuple[float, float, int]]) -> tuple[Any, str, str | None]:
    """Per recorded state, the largest distance of one agent from the unlimited bodies'
    linear model (:func:`body_departure`).

    Parameters
    ----------
    model : Model
    scen : Scenario
    t : ndarray, shape (T,)
    pos : ndarray, shape (T, n, m)
    vel : ndarray, shape (T, n, m), or None
        Recorded inner-loop velocities.
    faults, down
        As :func:`fault_history` gives them.

    Returns
    -------
    dist : ndarray, shape (T,), or None
        NaN for states of segments not measured; None when nothing could be.
    basis : str
    note : str or None
        What was not measured, and why.
    """
    from dataclasses import replace

    from driftswarm.schema.fault_kinds import BodyEffect
    from driftswarm.theory.body_loops import body_system, linear_trajectory
    from driftswarm.theory.local import closed_loop_from_laws
    from driftswarm.theory.segments import segment_gains, segment_laws

    dt = float(scen.run.dt)
    n, m = scen.n, scen.dim
    if not (len(t) > 1 and bool(np.allclose(np.diff(t), dt, rtol=1e-6, atol=1e-9))):
        return None, "not computed", "states not evenly spaced"
    if not (faults or down):
        system, _ = body_system(model)
        ref = linear_trajectory(model, system, pos[0], dt, len(t) - 1)
        if ref is None:
            return None, "not computed", "system too large for the dense model"
        return (np.linalg.norm(pos - ref, axis=2).max(axis=1),
                "exact solution of the unlimited bodies' linear model from the first "
                "recorded state", None)
    dist = np.full(len(t), np.nan)
    skipped: list[str] = []
    for seg in segments(scen, faults, float(t[-1]), down):
        k0 = int(np.searchsorted(t, seg.start - 1e-9))
        k1 = int(np.searchsorted(t, seg.end + 1e-9, side="right")) - 1
        if k1 <= k0:
            continue
        free = replace(seg, faults=[f for f in seg.faults if f.info.body is not BodyEffect.LIMIT])
        laws, pinned, leaders, notes = segment_laws(model, scen, free)
        if notes:
            skipped.append(f"{seg.start:g} .. {seg.end:g} s ({'; '.join(notes)})")
            continue
        system = closed_loop_from_laws(laws, n, m, tuple(sorted(pinned)), leaders)
        ref = linear_trajectory(model, system, pos[k0], dt, k1 - k0,
                                gains=segment_gains(model, scen, seg),
                                v0=None if vel is None else vel[k0])
        if ref is None:
            return None, "not computed", "system too large for the dense model"
        dist[k0:k1 + 1] = np.fmax(dist[k0:k1 + 1],
                                  np.linalg.norm(pos[k0:k1 + 1] - ref, axis=2).max(axis=1))
    note = ("segments without a linear model, not measured: " + "; ".join(skipped)) \
        if skipped else None
    return (dist, "exact solution of each fault segment's unlimited linear model from the "
                  "recorded state at its start (inner-loop velocities included)", note)


def compare_segment(run: RunData, sp: SegmentPrediction) -> SegmentResult:
    """A segment measured beside its prediction: as a whole when everybody is in one
    group, else each group beside its own drift and shape; every part not measured
    says why, and every measured part is checked for contradictions."""
    tails, heads = run.scenario.edge_arrays()
    t, pos = run.t, run.positions
    inside = int(np.sum((t >= sp.start - 1e-9) & (t <= sp.end + 1e-9)))
    span = f"segment {sp.start:g} .. {sp.end:g} s"
    if inside < 2:
        return SegmentResult(sp, not_compared=[f"{span}: fewer than 2 recorded states"])
    if not sp.predicted:
        return SegmentResult(sp, not_compared=[f"{span}: no linear prediction: "
                                               + "; ".join(sp.notes)])
    if sp.stable is None:
        return SegmentResult(sp, not_compared=[f"{span}: stability undecided "
                                               f"({sp.spectrum.basis if sp.spectrum else ''})"])
    if sp.measurable:
        assert sp.spectrum is not None and sp.velocity is not None
        assert sp.relative_positions is not None
        m = measure(t, pos, tails, heads, sp.start, sp.end, sp.spectrum.slowest_rate,
                    sp.relative_positions, sp.velocity)
        z_scale = float(np.max(np.linalg.norm(sp.relative_positions, axis=1))) \
            if len(sp.relative_positions) else 0.0
        return SegmentResult(sp, m, contradictions=contradictions_of(span, m, z_scale))
    if not sp.split:
        why = "predicted unstable: no steady state to compare" if sp.stable is False else \
            "; ".join(sp.notes) or "no steady shape predicted"
        return SegmentResult(sp, not_compared=[f"{span}: {why}"])
    groups, why_not, contra = measure_groups(run, sp)
    if sp.torn:
        why_not.append(f"{span}: torn agents {sp.torn}: no steady motion predicted")
    return SegmentResult(sp, None, groups, why_not, contra)


def measure_groups(run: RunData, sp: SegmentPrediction
                   ) -> tuple[list[Measurement | None], list[str], list[str]]:
    """Each group of a split segment measured beside its own drift and shape: its
    agents' centroid velocity and the relative positions of the edges inside it.

    Returns
    -------
    measured : list of Measurement or None
        Per group (None where it cannot be measured).
    not_compared : list of str
        Why each unmeasured group was not.
    contradictions : list of str
    """
    scen = run.scenario
    tails, heads = scen.edge_arrays()
    rate = sp.spectrum.slowest_rate if sp.spectrum is not None else None
    out: list[Measurement | None] = []
    why_not: list[str] = []
    contra: list[str] = []
    for g in sp.groups:
        what = f"segment {sp.start:g} .. {sp.end:g} s, group {g.agents}"
        members = np.array([scen.index_of(a) for a in g.agents])
        local = {int(i): c for c, i in enumerate(members)}
        inside = [k for k in range(len(tails)) if int(tails[k]) in local
                  and int(heads[k]) in local]
        if g.stable is not True or g.shape is None or not np.all(np.isfinite(g.velocity)):
            out.append(None)
            why_not.append(f"{what}: " + ("predicted unstable" if g.stable is False else
                                          "stability undecided" if g.stable is None else
                                          "no steady shape or drift predicted"))
            continue
        lt = np.array([local[int(tails[k])] for k in inside], dtype=np.int64)
        lh = np.array([local[int(heads[k])] for k in inside], dtype=np.int64)
        z_pred = g.shape[lt] - g.shape[lh] if inside else np.zeros((0, scen.dim))
        m = measure(run.t, run.positions[:, members], lt, lh, sp.start, sp.end, rate,
                    z_pred, g.velocity)
        out.append(m)
        z_scale = float(np.max(np.linalg.norm(z_pred, axis=1))) if inside else 0.0
        contra += contradictions_of(what, m, z_scale)
    return out, why_not, contra


def command_stats(run: RunData) -> dict[str, dict[str, Any]]:
    """Per agent id: how many commands, their norms and data ages, and the wall rate
    (from :attr:`RunData.command_summary` when the reader gathered it, else from
    :attr:`RunData.commands`)."""
    out: dict[str, dict[str, Any]] = {}
    if run.command_summary is not None:
        for aid in run.scenario.ids:
            s = run.command_summary.get(aid)
            out[str(aid)] = {"count": 0} if s is None else s.to_json()
        return out
    for aid in run.scenario.ids:
        log = run.commands.get(aid)
        if log is None:
            out[str(aid)] = {"count": 0}
            continue
        norms = np.linalg.norm(log.u, axis=1)
        wall_rate = (len(log.wall) - 1) / (log.wall[-1] - log.wall[0]) \
            if len(log.wall) > 1 and log.wall[-1] > log.wall[0] else None
        out[str(aid)] = {"count": len(norms), "norm": summarize(norms), "age": summarize(log.age),
                         "wall_rate_hz": wall_rate}
    return out


def summary(res: Analysis) -> str:
    """A readable side-by-side table."""

    def vec(v: np.ndarray | list[float]) -> str:
        return "[" + ", ".join(f"{x:+.6f}" for x in v) + "]"

    m = res.measured
    rate = m.convergence_rate
    rt = res.meta.get("realtime")
    lines = [
        f"run           {res.run}  ({res.meta.get('mode')}, {res.states} states, "
        f"t_end = {res.t_end:g} s, {res.meta.get('exit_reason')})",
        f"settled tail  t >= {m.settle_time:.3g} s"
        + ("" if m.settled else "  (WARNING: run may be too short to have settled)"),
        f"compared with {res.compared_with}"
        + ("" if res.prediction_source == "recorded" else f"  (prediction {res.prediction_source})"),
        f"{'':14}{'measured':<40}{'predicted':<40}error",
        f"{'velocity':<14}{vec(m.velocity):<40}{vec(res.compared_velocity):<40}"
        f"{m.velocity_error:.3e} ({m.velocity_error_kind})",
        f"{'shape':<14}{'max |z - z~| over edges':<40}{'':<40}{m.shape_error:.3e} "
        f"({m.shape_error_relative:.2e} relative)",
        f"{'rate':<14}{('n/a' if rate is None else f'{rate:.6g} 1/s'):<40}"
        f"{(res.prediction.slowest_rate or float('nan')):.6g} 1/s",
        *[_segment_line(s) for s in res.segments],
        *([f"realtime      asked speed {rt['speed']:g}, achieved {rt['achieved_speed']:.4g}, "
           f"{rt['late_ticks']} ticks late"] if rt else []),
        f"missing commands {res.meta.get('missing_commands')}, malformed messages "
        f"{res.malformed.get('total', 0)}, recorded messages {res.messages}"
        + (", file TRUNCATED" if res.truncated else ""),
        *(["WARNING: the run was cut short: meta.json still says 'running' and has no end "
           "(the world was killed, or is still running)"] if res.cut_short else []),
        *([f"WARNING: non-finite data: {', '.join(res.nonfinite)}"] if res.nonfinite else []),
        *(["CONTRADICTIONS with the prediction:", *(f"  {c}" for c in res.contradictions)]
          if res.contradictions else ["contradictions none"]),
    ]
    return "\n".join(lines)


def _segment_line(s: SegmentResult) -> str:
    p = s.predicted
    head = f"segment {p.start:8.3f} .. {p.end:8.3f} s  " + (
        "; ".join(p.faults) or "no faults") + (f"; dead {p.dead}" if p.dead else "")
    lines = [head]
    if s.groups is not None:
        lines += [
            f"    group {g.agents}: velocity measured {np.round(m.velocity, 6).tolist()} "
            f"predicted {np.round(g.velocity, 6).tolist()}  error {m.velocity_error:.2e}; "
            f"shape error {m.shape_error:.2e}" + ("" if m.settled else "  (not settled)")
            for g, m in zip(p.groups, s.groups, strict=True) if m is not None]
    elif s.measured is not None:
        m = s.measured
        lines.append(
            f"    velocity measured {np.round(m.velocity, 6).tolist()} predicted "
            f"{np.round(p.velocity, 6).tolist()}  error {m.velocity_error:.2e}; shape "  # type: ignore[arg-type]
            f"error {m.shape_error:.2e}" + ("" if m.settled else "  (not settled)"))
    lines += [f"    no comparison: {why}" for why in s.not_compared]
    lines += [f"    CONTRADICTION: {c}" for c in s.contradictions]
    return "\n".join(lines)
