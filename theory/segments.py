"""Predictions under faults: one linear system per segment between fault events.

A segment is a time interval with a fixed set of active faults and of dead agents.
Its closed loop is assembled agent by agent (:func:`driftswarm.theory.local.closed_loop_from_laws`)
from each agent's law as the faults change it:

- ``scale`` / ``rotation``: the agent's sensor ``D_i``;
- ``bias``: an affine term in ``c``;
- ``dropout``: agent i stops seeing j, so the graph becomes directed (A is no longer
  ``D_x`` times a symmetric matrix);
- a dead agent (a crash that stays down) or a ``freeze``/``malformed`` agent under the
  ``zero`` policy: its body stays where it is, a pinned row (``u = 0``);
- ``rogue`` constant: the agent is a leader moving at that command.

Every segment is then decided by one decomposition of its sensing digraph
(:func:`driftswarm.theory.condensation.decompose`): a pinned body or a leader is a closed
component of one agent (drift 0 or its command), those that follow it settle around it
(``A_FF q = c_F - A_FP p_P(0) - 1 ⊗ v``), a split graph gives one group per closed
component, and pinning cures no instability: every block's eigenvalues decide.
``noise``, ``delay`` and ``loss`` leave the prediction as it was (zero-mean noise; a
uniform delay and forward-Euler sampling leave ṽ and p̃ unchanged while the loop stays
stable); ``freeze`` or ``malformed`` under ``hold``, ``rogue`` random: no linear prediction.

Bodies (:mod:`driftswarm.theory.body_loops`) enter through the same laws: a unicycle's
law carries its heading bias (a ``heading_bias`` fault steps it), and its row of the
closed loop is turned by its actuation rotation ``R(-b_i)`` (and ``R(b_i)`` on the
measurement when it senses in its body frame), so its offset points' segments are the
integrator segments of that actuated law. Velocity-tracking bodies settle where
integrators do (same drift and shape per group); their stability is the augmented
system's per segment (:func:`~driftswarm.theory.body_loops.tracking_verdict`), with the
inner-loop gains a ``gain`` fault sets. A ``saturation`` fault (a limit switched on) is
outside the linear theory: no linear prediction for its segments.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.fault_kinds import BodyEffect, FaultSpec, Rule
from driftswarm.schema.scenario import Scenario
from driftswarm.theory.body_loops import LIMITS_NOTE, TrackingVerdict, tracking_verdict
from driftswarm.theory.condensation import Decomposition, decompose
from driftswarm.theory.local import LocalLaw, closed_loop_from_laws, faulted_law, local_laws
from driftswarm.theory.model import Model
from driftswarm.theory.system import LinearSwarm

FloatArray = NDArray[np.float64]

@dataclass
class Segment:
    """A time interval with fixed faults and dead agents.

    Attributes
    ----------
    start, end : float
        Simulation seconds.
    faults : list of FaultSpec
        Active during the segment.
    dead : set of int
        Agent ids whose process is down.
    """

    start: float
    end: float
    faults: list[FaultSpec] = field(default_factory=list)
    dead: set[int] = field(default_factory=set)


def segments(scen: Scenario, faults: list[FaultSpec], t_end: float,
             down: list[tuple[float, float, int]] | None = None) -> list[Segment]:
    """Split [0, t_end] at every fault start/end and every death/return.

    Parameters
    ----------
    faults : list of FaultSpec
        Scheduled and live faults.
    down : list of (t_left, t_back, agent)
        Observed (or expected) intervals during which an agent was dead; ``t_back`` may
        be ``inf``.
    """
    down = down or []
    cuts = {0.0, t_end}
    for f in faults:
        if f.info.rule is Rule.DOWN:
            continue  # crashes act through `down`
        cuts.add(min(f.at, t_end))
        if f.until is not None:
            cuts.add(min(f.until, t_end))
    for a, b, _ in down:
        cuts.add(min(a, t_end))
        if math.isfinite(b):
            cuts.add(min(b, t_end))
    times = sorted(c for c in cuts if 0.0 <= c <= t_end)
    out = []
    for a, b in itertools.pairwise(times):
        if b - a <= 1e-9:
            continue
        mid = 0.5 * (a + b)
        act = [f for f in faults if f.info.rule is not Rule.DOWN and f.active(mid)]
        dead = {ag for lo, hi, ag in down if lo <= mid < hi}
        out.append(Segment(a, b, act, dead))
    return out


def segment_gains(model: Model, scen: Scenario, seg: Segment) -> FloatArray:
    """Each agent's inner-loop gain during a segment (1/s): its body's, or the value of
    its newest active ``gain`` fault; 0 for bodies without an inner loop.

    Returns
    -------
    ndarray, shape (n,)
    """
    bodies = model.bodies
    if bodies is None:
        return np.zeros(scen.n)
    gains = np.array([b.gain for b in bodies], dtype=np.float64)
    idx = {a: i for i, a in enumerate(scen.ids)}
    for f in sorted(seg.faults, key=lambda f: f.at):
        if f.info.body is BodyEffect.GAIN and f.value is not None:
            gains[idx[f.agent]] = float(f.value)
    return gains


def expected_down(scen: Scenario, t_end: float) -> list[tuple[float, float, int]]:
    """Dead intervals a scenario's crash faults imply (restart: back after restart_after)."""
    out = []
    for f in scen.faults:
        if f.info.rule is Rule.DOWN:
            back = f.at + f.restart_after if f.restart_after is not None else math.inf
            out.append((f.at, back, f.agent))
    return out


def segment_laws(model: Model, scen: Scenario, seg: Segment
                 ) -> tuple[list[LocalLaw], set[int], dict[int, FloatArray], list[str]]:
    """Each agent's law in a segment, the pinned and leader agents (indices), and notes
    on what could not be predicted."""
    ids = scen.ids
    laws = local_laws(model, ids)
    idx = {a: i for i, a in enumerate(ids)}
    pinned = {idx[a] for a in seg.dead}
    leaders: dict[int, FloatArray] = {}
    notes: list[str] = []
    zero = scen.run.missing_command == "zero"
    for i, spec in enumerate(scen.agents):
        mine = [f for f in seg.faults if f.agent == spec.id]
        laws[i] = faulted_law(laws[i], mine, idx)
        for f in mine:
            rule = f.info.rule
            if f.info.body is BodyEffect.LIMIT:
                notes.append(f"agent {spec.id}: saturation ({f.limit}) is outside the "
                             "linear theory: no linear prediction (analyze measures the run)")
                continue
            if rule is Rule.ROGUE and f.mode == "constant" and f.value is not None:
                leaders[i] = np.asarray(f.value, dtype=np.float64)
            elif rule not in (Rule.SILENT, Rule.ROGUE):
                continue
            elif zero and not (rule is Rule.ROGUE and f.mode == "random"):
                pinned.add(i)  # u = 0: the body stays where it is
            else:
                why = f"mode {f.mode}" if rule is Rule.ROGUE else "hold policy"
                notes.append(f"agent {spec.id}: {f.kind} ({why}) has no linear prediction")
    for i, law in enumerate(laws):
        if not law.neighbours and i not in leaders:
            pinned.add(i)  # sees nobody: u = 0
    return laws, pinned, leaders, notes


@dataclass(frozen=True)
class GroupPrediction:
    """Agents that move together in a segment (:class:`~driftswarm.theory.condensation.Group`).

    Attributes
    ----------
    agents : list of int
        Its agent ids (its closed components and those that follow only them).
    velocity : ndarray, shape (m,)
        Its drift ṽ (units / s); NaN where it has none.
    shape : ndarray, shape (len(agents), m) or None
        Its p̃, centred on the origin (None: several roots whose places only the run
        knows).
    stable : bool or None
        Whether it gets there (its own blocks' spectra).
    roots : list of int
        Agent ids of its closed components (those that hear nobody outside).
    closed_parts : int
        How many closed components it has.
    """

    agents: list[int]
    velocity: FloatArray
    shape: FloatArray | None
    stable: bool | None
    roots: list[int] = field(default_factory=list)
    closed_parts: int = 1

    @classmethod
    def from_json(cls, d: dict[str, Any], m: int) -> GroupPrediction:
        """The group whose :meth:`to_json` is ``d`` (``m``: the dimension)."""
        v = np.array([np.nan if x is None else x for x in d["velocity"]], dtype=np.float64)
        shape = None if d["shape"] is None else np.array(d["shape"], dtype=np.float64).reshape(-1, m)
        return cls(list(d["agents"]), v, shape, d["stable"], list(d["roots"]),
                   int(d.get("closed_parts", 1)))

    def to_json(self) -> dict[str, Any]:
        """``{"agents", "roots", "velocity", "shape", "stable"}`` (null where unknown)."""
        return {"agents": self.agents, "roots": self.roots,
                "velocity": [float(x) if math.isfinite(x) else None for x in self.velocity],
                "shape": None if self.shape is None else self.shape.tolist(),
                "stable": self.stable}


@dataclass(frozen=True)
class SegmentSpectrum:
    """Stability of a segment's closed loop: the union of its diagonal blocks' spectra
    (:mod:`driftswarm.theory.condensation`), the groups' own translations left out.

    Attributes
    ----------
    stable : bool or None
        None when it cannot be decided (``basis`` says why).
    slowest_rate : float or None
        ``min Re λ`` (1/s); None when there is no mode besides the groups' translations.
    eigenvalues : ndarray of complex, shape (k,)
    delay_margin, max_euler_step : float or None
        Seconds (0 when unstable; None when only part of a large spectrum is known).
    basis : str
        How stability was decided.
    slowest_rate_basis : str
        ``computed: ...`` (over the whole spectrum) or ``upper bound: ...``.
    complete : bool
        Every block's spectrum is complete.
    margins_basis : str
        The basis of ``delay_margin`` and ``max_euler_step``.
    """

    stable: bool | None
    slowest_rate: float | None
    eigenvalues: NDArray[np.complex128]
    delay_margin: float | None
    max_euler_step: float | None
    basis: str = "full spectrum"
    slowest_rate_basis: str = "computed: smallest real part over the whole spectrum"
    complete: bool = True
    margins_basis: str = "computed from the whole spectrum"

    @classmethod
    def of(cls, dec: Decomposition, ids: list[int] | None = None) -> SegmentSpectrum:
        """The spectrum a decomposition gives (``ids``: scenario ids by index)."""
        rate, rate_basis = dec.slowest_rate()
        delay, euler = dec.margins()
        return cls(dec.stable, rate, dec.eigenvalues, _finite(delay), _finite(euler),
                   dec.basis(ids), rate_basis, dec.complete, dec.margins_basis())


def complex_array(pairs: Any) -> NDArray[np.complex128]:
    """``[[re, im], ...]`` (the JSON form of eigenvalues) as a complex array."""
    a = np.array(pairs, dtype=np.float64).reshape(-1, 2)
    return a[:, 0] + 1j * a[:, 1]


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


@dataclass(frozen=True)
class SegmentPrediction:
    """The prediction of one segment between fault events.

    Attributes
    ----------
    start, end : float
        Simulation seconds.
    faults : list of str
        The active faults, described.
    dead, pinned, leaders : list of int
        Agent ids: down, held still (u = 0), moving at a constant rogue command.
    notes : list of str
        What could not be predicted, or holds with a caveat (one wherever a field is
        null).
    predicted : bool
        Whether there is a linear prediction.
    spectrum : SegmentSpectrum or None
        None when the segment has no linear prediction.
    velocity : ndarray, shape (m,), or None
        Common steady velocity ṽ (units / s): only when everybody is in one group.
    relative_positions : ndarray, shape (|E|, m), or None
        z̃ per edge, tail − head (one group whose shape is known).
    shape : ndarray, shape (n, m), or None
        p̃, centred on the origin.
    groups : list of GroupPrediction
        Every group (a closed component and its followers), with its own drift,
        shape and stability.
    torn : list of int
        Agent ids that hear groups moving differently: no steady motion of theirs.
    bodies : TrackingVerdict or None
        With velocity-tracking bodies: the augmented system's verdict (``spectrum``'s
        stability, rate and eigenvalues are then its own; its margins the first-order
        loop's), the gains in force and the critical gain.
    """

    start: float
    end: float
    faults: list[str]
    dead: list[int]
    pinned: list[int]
    leaders: list[int]
    notes: list[str]
    predicted: bool
    spectrum: SegmentSpectrum | None = None
    velocity: FloatArray | None = None
    relative_positions: FloatArray | None = None
    shape: FloatArray | None = None
    groups: list[GroupPrediction] = field(default_factory=list)
    torn: list[int] = field(default_factory=list)
    bodies: TrackingVerdict | None = None

    @property
    def split(self) -> bool:
        """The swarm does not move as one: several groups, or torn agents."""
        return len(self.groups) > 1 or bool(self.torn)

    @property
    def stable(self) -> bool | None:
        """The segment's stability (None without a linear prediction)."""
        return None if self.spectrum is None else self.spectrum.stable

    @property
    def measurable(self) -> bool:
        """Predicted, stable and with a steady state: a run can be measured against it."""
        return self.predicted and bool(self.stable) and self.velocity is not None \
            and self.relative_positions is not None

    @classmethod
    def from_json(cls, d: dict[str, Any], m: int) -> SegmentPrediction:
        """The segment whose :meth:`to_json` is ``d`` (``m``: the dimension)."""
        spectrum = None
        if "stable" in d:
            spectrum = SegmentSpectrum(
                d["stable"], d["slowest_rate"], complex_array(d["eigenvalues"]),
                d["delay_margin"], d["max_euler_step"], d["stability_basis"],
                d["slowest_rate_basis"], d["spectrum_complete"], d["delay_margin_basis"])

        def arr(key: str) -> FloatArray | None:
            return None if key not in d else np.array(d[key], dtype=np.float64).reshape(-1, m)

        v = None if "velocity" not in d else np.array(d["velocity"], dtype=np.float64)
        return cls(d["start"], d["end"], list(d["faults"]), list(d["dead"]), list(d["pinned"]),
                   list(d["leaders"]), list(d["notes"]), d["predicted"], spectrum, v,
                   arr("relative_positions"), arr("shape"),
                   [GroupPrediction.from_json(g, m) for g in d.get("groups", [])],
                   list(d.get("torn", [])),
                   None if "bodies" not in d else TrackingVerdict.from_json(d["bodies"]))

    def to_json(self) -> dict[str, Any]:
        """The JSON form (``predict --json`` ``segments``, ``analyze --json``)."""
        out: dict[str, Any] = {
            "start": self.start, "end": self.end, "faults": self.faults, "dead": self.dead,
            "pinned": self.pinned, "leaders": self.leaders, "notes": self.notes,
            "predicted": self.predicted,
        }
        if self.spectrum is not None:
            sp = self.spectrum
            out.update(stable=sp.stable, slowest_rate=sp.slowest_rate,
                       slowest_rate_basis=sp.slowest_rate_basis,
                       eigenvalues=[[float(e.real), float(e.imag)] for e in sp.eigenvalues],
                       spectrum_complete=sp.complete,
                       delay_margin=sp.delay_margin, max_euler_step=sp.max_euler_step,
                       delay_margin_basis=sp.margins_basis,
                       max_euler_step_basis=sp.margins_basis, stability_basis=sp.basis)
        for key in ("velocity", "relative_positions", "shape"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value.tolist()
        out.update(split=self.split, groups=[g.to_json() for g in self.groups],
                   torn=self.torn)
        if self.bodies is not None:
            out["bodies"] = self.bodies.to_json()
        return out


def predict_segment(model: Model, scen: Scenario, seg: Segment,
                    anchored_positions: FloatArray | None = None,
                    body_velocities: FloatArray | None = None) -> SegmentPrediction:
    """The prediction of one segment, by one decomposition of its sensing digraph
    (:func:`~driftswarm.theory.condensation.decompose`).

    Parameters
    ----------
    model : Model
    scen : Scenario
    seg : Segment
    anchored_positions : ndarray, shape (n, m), optional
        Positions at the segment start (a recording's). They fix where each group's
        roots are (an anchored body's position, a drifting root's asymptote), so that a
        group with several roots (several pinned bodies, say) has a known shape; one
        root's group does not depend on them.
    body_velocities : ndarray, shape (n, m), optional
        Inner-loop velocities at the segment start (units / s; a recording's; rows of
        bodies without an inner loop are ignored). With velocity-tracking bodies the
        roots keep moving after the start, and the places that fix the shape are
        :func:`tracking_rest_positions`; without these velocities a group with several
        roots has no predicted shape.
    """
    n, m = scen.n, scen.dim
    laws, pinned, leaders, notes = segment_laws(model, scen, seg)
    head = dict(start=seg.start, end=seg.end, faults=[f.describe() for f in seg.faults],
                dead=sorted(seg.dead), pinned=[scen.ids[i] for i in sorted(pinned)],
                leaders=[scen.ids[i] for i in sorted(leaders)])
    shown = list(notes)
    if any(f.info.rule is Rule.UNCHANGED for f in seg.faults):
        shown.append("noise/delay/loss leave the prediction unchanged")
    bodies = model.bodies
    if bodies is not None and any(b.limited for b in bodies):
        shown.append(LIMITS_NOTE)
    if notes:
        return SegmentPrediction(**head, notes=shown, predicted=False)  # type: ignore[arg-type]
    system = closed_loop_from_laws(laws, n, m, tuple(sorted(pinned)), leaders)
    tracking = np.array([b.model == "velocity_tracking" for b in bodies]) \
        if bodies is not None else np.zeros(n, dtype=bool)
    if tracking.any() and anchored_positions is not None:
        # inner loops keep moving the bodies after the segment starts: where several
        # roots come to rest is not where they were, but where their velocities take them
        # (one root's group does not depend on where it is)
        dec = decompose(system)
        if any(len(g.roots) > 1 for g in dec.groups):
            rest = None if body_velocities is None else tracking_rest_positions(
                system, dec, anchored_positions, body_velocities,
                segment_gains(model, scen, seg), tracking)
            if rest is None:
                shown.append("velocity-tracking bodies keep moving after the segment start "
                             "and their inner-loop velocities then are not known: a group "
                             "with several roots has no predicted shape")
            else:
                dec = decompose(system, rest)
    else:
        dec = decompose(system, anchored_positions)
    ids = scen.ids
    spectrum = SegmentSpectrum.of(dec, ids)
    verdict = None
    group_stable = [g.stable for g in dec.groups]
    if tracking.any():
        verdict = tracking_verdict(system, dec, segment_gains(model, scen, seg), tracking)
        spectrum = replace(spectrum, stable=verdict.stable, slowest_rate=verdict.slowest_rate,
                           eigenvalues=verdict.eigenvalues, basis=verdict.basis,
                           slowest_rate_basis="computed: the augmented system's slowest mode",
                           complete=verdict.stable is not None)
        group_stable = verdict.group_stable
        shown.append("stability, slowest_rate and eigenvalues are the augmented "
                     "system's (velocity tracking); delay_margin and max_euler_step the "
                     "first-order closed loop's (A)")
        if verdict.note is not None:
            shown.append(f"critical_gain is null: {verdict.note}")
    groups = [GroupPrediction([ids[i] for i in g.agents], g.velocity, g.shape, st,
                              sorted(ids[i] for r in g.roots for i in dec.blocks[r].agents),
                              len(g.roots))
              for g, st in zip(dec.groups, group_stable, strict=True)]
    torn = [ids[i] for i in dec.torn]
    shown += _notes(groups, torn, spectrum)
    head["bodies"] = verdict
    if len(dec.groups) == 1 and not dec.torn:
        g = dec.groups[0]
        v = np.asarray(g.velocity)
        if g.shape is None or not np.all(np.isfinite(v)):
            return SegmentPrediction(**head, notes=shown, predicted=True,  # type: ignore[arg-type]
                                     spectrum=spectrum,
                                     velocity=v if np.all(np.isfinite(v)) else None,
                                     groups=groups)
        tails, heads = scen.edge_arrays()
        return SegmentPrediction(**head, notes=shown, predicted=True,  # type: ignore[arg-type]
                                 spectrum=spectrum, velocity=v,
                                 relative_positions=g.shape[tails] - g.shape[heads],
                                 shape=g.shape, groups=groups)
    return SegmentPrediction(**head, notes=shown, predicted=True,  # type: ignore[arg-type]
                             spectrum=spectrum, groups=groups, torn=torn)


def tracking_rest_positions(system: LinearSwarm, dec: Decomposition, positions: FloatArray,
                            velocities: FloatArray, gains: FloatArray,
                            tracking: NDArray[np.bool_]) -> FloatArray | None:
    """The positions a first-order closed loop would start from to end where the
    velocity-tracking one does: ``p_i + (v_i - v̄_i) / k_i`` on the rows of tracking
    roots, ``p_i`` elsewhere.

    With ``ṗ = v`` and ``v̇ = K (-A p + c - v)`` (``K`` the inner-loop gains), a closed
    component's left null vectors ``w`` of ``A`` keep ``w (p + K⁻¹ v) - (w c) t``
    constant, as the first-order loop keeps ``w p - (w c) t``. Once the inner loops
    have settled, ``v`` is the component's drift ``v̄``; so the tracking loop's asymptote
    is the first-order one from ``p + K⁻¹ (v - v̄)``. A pinned body (``v̄ = 0``) comes to
    rest at ``p + v / k``. Only the roots' places are moved: they alone fix where a
    group settles.

    Parameters
    ----------
    system : LinearSwarm
        The segment's first-order closed loop (n agents, dimension m).
    dec : Decomposition
        Its decomposition without positions (its groups, their roots and drifts).
    positions, velocities : ndarray, shape (n, m)
        Positions (units) and inner-loop velocities (units / s) at the segment start.
    gains : ndarray, shape (n,)
        Inner-loop gains (1/s).
    tracking : ndarray of bool, shape (n,)
        Rows of velocity-tracking bodies.

    Returns
    -------
    ndarray, shape (n, m), or None
        None where a tracking root has no finite velocity, no positive gain or no
        steady drift (more zero modes than its translations).
    """
    n, m = system.n, system.m
    p = np.asarray(positions, dtype=np.float64).reshape(n, m)
    v = np.asarray(velocities, dtype=np.float64).reshape(n, m)
    drift = np.full((n, m), np.nan)
    is_root = np.zeros(n, dtype=bool)
    for g in dec.groups:
        for r in g.roots:
            members = dec.blocks[r].agents
            drift[members] = np.asarray(g.velocity, dtype=np.float64)
            is_root[members] = True
    k = np.asarray(gains, dtype=np.float64)
    rows = np.flatnonzero(tracking & is_root)
    if not (np.all(np.isfinite(v[rows])) and np.all(np.isfinite(drift[rows]))
            and np.all(k[rows] > 0)):
        return None
    out = p.copy()
    out[rows] += (v[rows] - drift[rows]) / k[rows, None]
    return out


def _notes(groups: list[GroupPrediction], torn: list[int],
           spectrum: SegmentSpectrum) -> list[str]:
    """A note for every field a segment leaves null, and for the decomposition itself."""
    out = []
    if len(groups) > 1:
        out.append(f"the sensing graph is split into {len(groups)} groups, each with its "
                   "own drift")
    if torn:
        out.append(f"agents {torn} hear groups that move differently: no steady motion of "
                   "theirs (their own modes still decide stability)")
    for g in groups:
        if g.shape is None and g.closed_parts > 1:
            out.append(f"group {g.agents}: several anchored roots {g.roots}: the shape "
                       "depends on where they stopped, so it is decided at run time "
                       "(analyze uses the recorded positions)")
        elif g.shape is None:
            out.append(f"group {g.agents}: no settled shape (its followers' block is "
                       "singular, or its root has no steady drift)")
        if not np.all(np.isfinite(g.velocity)):
            out.append(f"group {g.agents}: a closed component with more zero modes than "
                       "its translations: no steady drift")
    if spectrum.stable is None:
        out.append(f"stability undecided: {spectrum.basis}")
    if spectrum.slowest_rate is None:
        out.append("slowest_rate is null: no mode besides the groups' own translations")
    if spectrum.delay_margin is None or spectrum.max_euler_step is None:
        out.append("delay_margin / max_euler_step null: no mode to limit them, or only "
                   "part of a large spectrum is known")
    return out


def predict_faults(model: Model, scen: Scenario) -> list[SegmentPrediction]:
    """A priori per-segment predictions from the scheduled faults."""
    t_end = scen.run.duration
    return [predict_segment(model, scen, seg)
            for seg in segments(scen, list(scen.faults), t_end, expected_down(scen, t_end))]
