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

Pinned bodies stop the drift: with anchored agents A_PP moving at a common velocity v
(0 when pinned), the free agents settle to ``p_F = q + 1 ⊗ v t`` with
``A_FF q = c_F - A_FP p_P(0) - 1 ⊗ v`` — and pinning cures no instability: the free
block's eigenvalues decide. ``noise``, ``delay`` and ``loss`` leave the prediction as it
was (zero-mean noise; a uniform delay and forward-Euler sampling leave ṽ and p̃
unchanged while the loop stays stable);
``freeze`` or ``malformed`` under ``hold``, ``rogue`` random: no linear prediction.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from driftswarm.schema.faults import FaultSpec, Rule
from driftswarm.schema.scenario import Scenario
from driftswarm.theory.local import LocalLaw, closed_loop_from_laws, faulted_law, local_laws
from driftswarm.theory.model import Model
from driftswarm.theory.stability import analyse_stability
from driftswarm.theory.steady import SteadyState, SteadyStateError, anchored_equilibrium, steady_state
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


def sensing_groups(laws: list[LocalLaw], n: int) -> tuple[list[list[int]], list[int]]:
    """The parts of a directed sensing graph that move on their own.

    Agent i senses j when j is among ``laws[i].neighbours``; i's motion then depends on
    j's. A closed strongly connected component (agents that sense each other and nobody
    outside) drifts on its own; an agent all of whose sensing paths end in one such
    component follows it.

    Parameters
    ----------
    laws : list of LocalLaw
        ``laws[i].index == i``.
    n : int

    Returns
    -------
    groups : list of list of int
        Per closed component (ordered by its smallest index), its agents and those that
        follow it alone (indices, ascending).
    torn : list of int
        Agents whose sensing reaches several closed components: no steady motion of theirs.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    rows = [law.index for law in laws for _ in law.neighbours]
    cols = [j for law in laws for j in law.neighbours]
    adj = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    ncomp, label = connected_components(adj, directed=True, connection="strong")
    # condensation: component a -> b when some agent of a senses some agent of b
    out: list[set[int]] = [set() for _ in range(ncomp)]
    for i, j in zip(rows, cols, strict=True):
        if label[i] != label[j]:
            out[label[i]].add(int(label[j]))
    sinks = sorted({int(c) for c in range(ncomp) if not out[c]},
                   key=lambda c: int(np.flatnonzero(label == c)[0]))
    reach: dict[int, frozenset[int]] = {}

    def sinks_of(c: int) -> frozenset[int]:
        if c not in reach:
            reach[c] = frozenset([c]) if not out[c] else frozenset().union(
                *(sinks_of(d) for d in out[c]))
        return reach[c]

    import sys

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * ncomp + 100))
    try:
        per_agent = [sinks_of(int(label[i])) for i in range(n)]
    finally:
        sys.setrecursionlimit(limit)
    groups = [[i for i in range(n) if per_agent[i] == frozenset([c])] for c in sinks]
    torn = [i for i in range(n) if len(per_agent[i]) > 1]
    return groups, torn


@dataclass(frozen=True)
class GroupPrediction:
    """One part of a split sensing graph: it drifts on its own.

    Attributes
    ----------
    agents : list of int
        Its agent ids (a closed component and those that follow it alone).
    velocity : ndarray, shape (m,)
        Its drift ṽ (units / s).
    shape : ndarray, shape (len(agents), m)
        Its p̃, centred on the origin.
    stable : bool or None
        Whether it gets there (its own block's spectrum).
    """

    agents: list[int]
    velocity: FloatArray
    shape: FloatArray
    stable: bool | None

    def to_json(self) -> dict[str, Any]:
        """``{"agents", "velocity", "shape", "stable"}``."""
        return {"agents": self.agents, "velocity": self.velocity.tolist(),
                "shape": self.shape.tolist(), "stable": self.stable}


@dataclass(frozen=True)
class SegmentSpectrum:
    """Stability of a segment's closed loop (the free agents' block when some are anchored).

    Attributes
    ----------
    stable : bool or None
        None when it cannot be decided (``basis`` says why).
    slowest_rate : float or None
        ``min Re λ`` (1/s); None when there is no free mode.
    eigenvalues : ndarray of complex, shape (k,)
    delay_margin, max_euler_step : float or None
        Seconds (0 when unstable; None when only part of a large spectrum is known).
    basis : str
        How stability was decided (:class:`~driftswarm.theory.stability.Stability`).
    """

    stable: bool | None
    slowest_rate: float | None
    eigenvalues: NDArray[np.complex128]
    delay_margin: float | None
    max_euler_step: float | None
    basis: str = "full spectrum"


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
        What could not be predicted, or holds with a caveat.
    predicted : bool
        Whether there is a linear prediction.
    spectrum : SegmentSpectrum or None
        None when the segment has no linear prediction.
    velocity : ndarray, shape (m,), or None
        Common steady velocity ṽ (units / s).
    relative_positions : ndarray, shape (|E|, m), or None
        z̃ per edge, tail − head (None when the shape is decided at run time: several
        anchored bodies whose resting places only the run knows).
    shape : ndarray, shape (n, m), or None
        p̃, centred on the origin (with anchored agents: where everybody settles around
        them, centred).
    groups : list of GroupPrediction or None
        When dropouts split the sensing graph: each part's own drift and shape (then
        there is no single ``velocity``, ``relative_positions`` or ``shape``).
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
    groups: list[GroupPrediction] | None = None

    @property
    def split(self) -> bool:
        """The sensing graph is split: no one drift, one per group (:attr:`groups`)."""
        return self.groups is not None

    @property
    def stable(self) -> bool | None:
        """The segment's stability (None without a linear prediction)."""
        return None if self.spectrum is None else self.spectrum.stable

    @property
    def measurable(self) -> bool:
        """Predicted, stable and with a steady state: a run can be measured against it."""
        return self.predicted and bool(self.stable) and self.velocity is not None \
            and self.relative_positions is not None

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
                       eigenvalues=[[float(e.real), float(e.imag)] for e in sp.eigenvalues],
                       delay_margin=sp.delay_margin, max_euler_step=sp.max_euler_step,
                       stability_basis=sp.basis)
        for key in ("velocity", "relative_positions", "shape"):
            value = getattr(self, key)
            if value is not None:
                out[key] = value.tolist()
        if self.groups is not None:
            out.update(split=True, groups=[g.to_json() for g in self.groups])
        return out


def predict_segment(model: Model, scen: Scenario, seg: Segment,
                    anchored_positions: FloatArray | None = None) -> SegmentPrediction:
    """The prediction of one segment.

    Parameters
    ----------
    model : Model
    scen : Scenario
    seg : Segment
    anchored_positions : ndarray, shape (n, m), optional
        Positions at the segment start, used for pinned and leader bodies (they fix the
        absolute placement; with one anchored agent the relative positions do not
        depend on it).
    """
    n, m = scen.n, scen.dim
    laws, pinned, leaders, notes = segment_laws(model, scen, seg)
    head = dict(start=seg.start, end=seg.end, faults=[f.describe() for f in seg.faults],
                dead=sorted(seg.dead), pinned=[scen.ids[i] for i in sorted(pinned)],
                leaders=[scen.ids[i] for i in sorted(leaders)])
    shown = list(notes)
    if any(f.info.rule is Rule.UNCHANGED for f in seg.faults):
        shown.append("noise/delay/loss leave the prediction unchanged")
    if notes:
        return SegmentPrediction(**head, notes=shown, predicted=False)  # type: ignore[arg-type]
    system = closed_loop_from_laws(laws, n, m, tuple(sorted(pinned)), leaders)
    anchors = sorted(pinned | set(leaders))
    if not anchors:
        groups, torn = sensing_groups(laws, n)
        if len(groups) > 1:
            return _split_segment(scen, system, groups, torn, head, shown)
    st = analyse_stability(system)
    spectrum = SegmentSpectrum(st.stable, st.slowest_rate if math.isfinite(st.slowest_rate)
                               else None, st.spectrum.eigenvalues, st.delay_margin,
                               st.max_euler_step, st.basis)
    try:
        ss = _steady(system, anchors, leaders, anchored_positions)
    except SteadyStateError as exc:
        shown.append(str(exc))
        return SegmentPrediction(**head, notes=shown, predicted=False,  # type: ignore[arg-type]
                                 spectrum=spectrum)
    if len(anchors) > 1 and anchored_positions is None:
        shown.append("several anchored agents: the shape depends on where they stopped, so "
                     "it is decided at run time (analyze uses the recorded positions)")
        return SegmentPrediction(**head, notes=shown, predicted=True,  # type: ignore[arg-type]
                                 spectrum=spectrum, velocity=np.asarray(ss.velocity))
    tails, heads = scen.edge_arrays()
    return SegmentPrediction(**head, notes=shown, predicted=True,  # type: ignore[arg-type]
                             spectrum=spectrum, velocity=np.asarray(ss.velocity),
                             relative_positions=ss.shape[tails] - ss.shape[heads],
                             shape=ss.shape - ss.shape.mean(axis=0) if anchors else ss.shape)


def _split_segment(scen: Scenario, system: LinearSwarm, groups: list[list[int]],
                   torn: list[int], head: dict[str, Any], notes: list[str]
                   ) -> SegmentPrediction:
    """A segment whose sensing graph fell apart: each group's own drift and shape."""
    m = system.m
    preds, stabs = [], []
    for members in groups:
        rows = np.concatenate([np.arange(i * m, (i + 1) * m) for i in members])
        sub = LinearSwarm(a=sp.csr_matrix(system.a[rows][:, rows]), c=system.c[rows],
                          n=len(members), m=m)
        st = analyse_stability(sub)
        ss = steady_state(sub)
        stabs.append(st)
        preds.append(GroupPrediction([scen.ids[i] for i in members], ss.velocity, ss.shape,
                                     st.stable))
    notes = [*notes, f"the sensing graph is split into {len(groups)} groups, each with its "
             "own drift"]
    if torn:
        notes.append(f"agents {[scen.ids[i] for i in torn]} follow several groups: no "
                     "steady motion of theirs")
    flags = [st.stable for st in stabs]
    stable = None if None in flags else all(flags)
    rates = [st.slowest_rate for st in stabs]
    delays = [st.delay_margin for st in stabs]
    eulers = [st.max_euler_step for st in stabs]
    spectrum = SegmentSpectrum(
        stable, min(rates) if math.isfinite(min(rates)) else None,
        np.concatenate([st.spectrum.eigenvalues for st in stabs]),
        None if None in delays else min(delays),  # type: ignore[type-var]
        None if None in eulers else min(eulers),  # type: ignore[type-var]
        "per group: " + ", ".join(sorted({st.basis for st in stabs})))
    return SegmentPrediction(**head, notes=notes, predicted=True,
                             spectrum=spectrum, groups=preds)


def _steady(system: LinearSwarm, anchors: list[int], leaders: dict[int, FloatArray],
            anchored_positions: FloatArray | None) -> SteadyState:
    """The segment's steady motion: the free swarm's drift, or where the free agents
    settle around anchored bodies (that must all move at one velocity)."""
    if not anchors:
        return steady_state(system)
    m = system.m
    vels = {tuple(np.round(leaders.get(i, np.zeros(m)), 12)) for i in anchors}
    if len(vels) > 1:
        raise SteadyStateError("anchored agents move at different velocities: no common "
                               "steady motion")
    p0 = (np.zeros((system.n, m)) if anchored_positions is None
          else np.asarray(anchored_positions, dtype=np.float64))
    return anchored_equilibrium(system, p0[anchors], np.array(next(iter(vels))))


def predict_faults(model: Model, scen: Scenario) -> list[SegmentPrediction]:
    """A priori per-segment predictions from the scheduled faults."""
    t_end = scen.run.duration
    return [predict_segment(model, scen, seg)
            for seg in segments(scen, list(scen.faults), t_end, expected_down(scen, t_end))]
