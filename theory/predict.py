"""Everything the theory says about a scenario, before anything runs.

:func:`predict` builds a scenario's matrices (:func:`~driftswarm.theory.model.build_model`)
and returns a :class:`Prediction`, whose ``to_json()`` is ``driftswarm predict --json``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.scenario import Scenario
from driftswarm.theory.condensation import Decomposition, decompose
from driftswarm.theory.maneuver import Maneuver, designed_velocities, ideal_sensors, kappa_bound
from driftswarm.theory.model import Model, build_model
from driftswarm.theory.stability import Spectrum, Stability, kappa_critical_with_basis
from driftswarm.theory.steady import SteadyState, steady_state, steady_state_tree

if TYPE_CHECKING:
    from driftswarm.theory.body_loops import BodiesPrediction
    from driftswarm.theory.segments import SegmentPrediction

FloatArray = NDArray[np.float64]

THEORY_VERSION = 4
"""Revision of what :func:`predict` computes: raised whenever a prediction's numbers or
keys change, so that a run's recorded prediction is used only by the theory that made it
(``prediction.json``'s ``theory_version``)."""

def _arr(x: Any, m: int | None = None) -> FloatArray:
    """A JSON list as a float array (shape (k, m) with ``m``, even when empty)."""
    a = np.array(x, dtype=np.float64)
    return a.reshape(-1, m) if m is not None else a


def _f(x: float | None) -> float | None:
    """Finite float, or None (JSON has no infinity)."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


@dataclass(frozen=True)
class ManeuverPrediction:
    """What the theory says of a scenario's maneuver.

    Attributes
    ----------
    velocity : ndarray, shape (m,)
        The designed v* (units / s).
    designed_velocity_gap : float
        ``max_i |κ (Λ̂ p*)_i - v*|``: how exactly the design rule holds.
    scalar_mu_agents, matrix_mu_agents : list of int
        Agent ids whose μ_ij are scalars (their reference vectors span R^m) or matrices.
    kappa : float
    kappa_bound : float or None
        Proposition 1's sufficient bound on |κ| (None where it does not apply:
        ``kappa_bound_note`` says why).
    kappa_critical : float or None
        Where the spectrum first reaches the imaginary axis (None: never, or undecided;
        ``kappa_critical_note`` says which).
    kappa_critical_note : str or None
    kappa_critical_basis : str or None
        How it was found: ``exact: ...`` (the pencils of
        :mod:`~driftswarm.theory.crossing`), ``certified lower bound: ...`` or
        ``undecided: ...``.
    """

    velocity: FloatArray
    designed_velocity_gap: float
    scalar_mu_agents: list[int]
    matrix_mu_agents: list[int]
    kappa: float
    kappa_bound: float | None
    kappa_critical: float | None
    kappa_critical_note: str | None = None
    kappa_bound_note: str | None = None
    kappa_critical_basis: str | None = None


@dataclass(frozen=True)
class Prediction:
    """Everything the theory says about a scenario, before anything runs.

    Attributes
    ----------
    scenario : str
    n, dim : int
    ids : list of int
        Agent ids, file order (row i of every array is ``ids[i]``).
    edges : list of [tail, head]
        By id, file order.
    velocity : ndarray, shape (m,)
        Drift velocity ṽ (units / s).
    relative_positions : ndarray, shape (|E|, m)
        z̃ per edge, tail − head.
    reference_relative_positions : ndarray, shape (|E|, m)
        z* per edge.
    shape : ndarray, shape (n, m)
        p̃, centred on the origin.
    shape_error : float
        ``max_k |z̃_k - z*_k|`` (units).
    steady_residual : float
        ``max |A p̃ - (c - 1 ⊗ ṽ)|``.
    stable : bool or None
        None when it cannot be decided (``stability_basis`` says why): never a guess.
    stability_basis : str
        ``full spectrum``, ``certificate``, ``rightmost eigenvalues`` or
        ``undecided: <reason>`` (see :class:`~driftswarm.theory.stability.Stability`).
    eigenvalues : ndarray of complex, shape (k,)
        Non-zero eigenvalues of A, by real part.
    spectrum_complete : bool
    slowest_rate, time_constant, delay_margin, max_euler_step : float or None
        1/s, s, s, s (None where infinite).
    slowest_rate_basis : str
        ``computed: ...`` (the smallest real part over the whole spectrum) or
        ``upper bound: ...`` (over the eigenvalues computed of a partial spectrum).
    margins_basis : str
        The basis of ``delay_margin`` and ``max_euler_step`` (JSON
        ``delay_margin_basis``, ``max_euler_step_basis``).
    is_tree : bool
    initial : ndarray, shape (n, m)
        p(0).
    asymptote_offset : ndarray, shape (m,)
        b with ``p(t) → p̃ + 1 ⊗ (ṽ t + b)`` from p(0).
    tree_formula_gap : float or None
        On trees (n ≤ 5000), how closely the paper's tree formulas agree.
    maneuver : ManeuverPrediction or None
    segments : list of SegmentPrediction or None
        With scheduled faults: one prediction per segment between fault events.
    bodies : BodiesPrediction or None
        When some body is not an integrator (:mod:`driftswarm.theory.body_loops`): every
        other field is then about the formation points' closed loop ``(A_b, c_b)``, and
        ``stable`` of velocity-tracking bodies is the augmented system's.
    timing : dict of str to float
        ``steady_s`` and ``total_s``: wall seconds spent.
    """

    scenario: str
    n: int
    dim: int
    ids: list[int]
    edges: list[list[int]]
    velocity: FloatArray
    relative_positions: FloatArray
    reference_relative_positions: FloatArray
    shape: FloatArray
    shape_error: float
    steady_residual: float
    stable: bool | None
    stability_basis: str
    eigenvalues: NDArray[np.complex128]
    spectrum_complete: bool
    slowest_rate: float | None
    slowest_rate_basis: str
    margins_basis: str
    time_constant: float | None
    delay_margin: float | None
    max_euler_step: float | None
    is_tree: bool
    initial: FloatArray
    asymptote_offset: FloatArray
    tree_formula_gap: float | None = None
    maneuver: ManeuverPrediction | None = None
    segments: list[SegmentPrediction] | None = None
    timing: dict[str, float] = field(default_factory=dict)
    bodies: BodiesPrediction | None = None

    @property
    def speed(self) -> float:
        """``|ṽ|`` (units / s)."""
        return float(np.linalg.norm(self.velocity))

    def _summary_rows(self) -> tuple[str, list[tuple[str, str]]]:
        from driftswarm.schema.notebook import num

        title = (f"Prediction for {self.scenario!r}: {self.n} agents, {self.dim}D, "
                 f"{len(self.edges)} edges{' (a tree)' if self.is_tree else ''}")
        stable = {True: "yes", False: "NO", None: "undecided"}[self.stable]
        rows = [("drift velocity ṽ (units/s)", f"{num(self.velocity)} (|ṽ| = {num(self.speed)})"),
                ("stable", f"{stable} ({self.stability_basis})"),
                ("slowest rate (1/s)", num(self.slowest_rate)),
                ("time constant (s)", num(self.time_constant)),
                ("shape error max|z̃ − z*| (units)", num(self.shape_error))]
        if self.segments:
            rows.append(("fault segments", str(len(self.segments))))
        return title, rows

    def __repr__(self) -> str:
        """A few lines: the scenario, ṽ, stability and rates (never the arrays)."""
        from driftswarm.schema.notebook import text

        return text(*self._summary_rows())

    def _repr_html_(self) -> str:
        from driftswarm.schema.notebook import html

        return html(*self._summary_rows())

    def to_json(self) -> dict[str, Any]:
        """The JSON of ``driftswarm predict --json`` (and the run's ``prediction.json``),
        with the :data:`THEORY_VERSION` that made it."""
        out: dict[str, Any] = {
            "theory_version": THEORY_VERSION,
            "scenario": self.scenario, "n": self.n, "dim": self.dim, "ids": self.ids,
            "edges": self.edges, "velocity": self.velocity.tolist(), "speed": self.speed,
            "relative_positions": self.relative_positions.tolist(),
            "reference_relative_positions": self.reference_relative_positions.tolist(),
            "shape": self.shape.tolist(), "shape_error": self.shape_error,
            "steady_residual": self.steady_residual, "stable": self.stable,
            "stability_basis": self.stability_basis,
            "eigenvalues": [[float(e.real), float(e.imag)] for e in self.eigenvalues],
            "spectrum_complete": self.spectrum_complete, "slowest_rate": self.slowest_rate,
            "slowest_rate_basis": self.slowest_rate_basis,
            "delay_margin_basis": self.margins_basis,
            "max_euler_step_basis": self.margins_basis,
            "time_constant": self.time_constant, "delay_margin": self.delay_margin,
            "max_euler_step": self.max_euler_step, "is_tree": self.is_tree,
            "initial": self.initial.tolist(), "asymptote_offset": self.asymptote_offset.tolist(),
        }
        if self.tree_formula_gap is not None:
            out["tree_formula_gap"] = self.tree_formula_gap
        if (man := self.maneuver) is not None:
            out["maneuver"] = {"velocity": man.velocity.tolist(),
                               "designed_velocity_gap": man.designed_velocity_gap,
                               "scalar_mu_agents": man.scalar_mu_agents,
                               "matrix_mu_agents": man.matrix_mu_agents}
            out.update(kappa=man.kappa, kappa_bound=man.kappa_bound,
                       kappa_critical=man.kappa_critical,
                       kappa_critical_basis=man.kappa_critical_basis)
            if man.kappa_critical_note is not None:
                out["kappa_critical_note"] = man.kappa_critical_note
            if man.kappa_bound_note is not None:
                out["kappa_bound_note"] = man.kappa_bound_note
        if self.segments is not None:
            out["segments"] = [seg.to_json() for seg in self.segments]
        if self.bodies is not None:
            out["bodies"] = self.bodies.to_json()
        out["timing"] = self.timing
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Prediction:
        """The prediction whose :meth:`to_json` is ``d`` (a run's ``prediction.json``)."""
        from driftswarm.theory.segments import SegmentPrediction, complex_array

        man = None
        if "maneuver" in d:
            md = d["maneuver"]
            man = ManeuverPrediction(
                _arr(md["velocity"]), md["designed_velocity_gap"], list(md["scalar_mu_agents"]),
                list(md["matrix_mu_agents"]), d["kappa"], d["kappa_bound"], d["kappa_critical"],
                d.get("kappa_critical_note"), d.get("kappa_bound_note"),
                d.get("kappa_critical_basis"))
        m = int(d["dim"])
        return cls(
            scenario=d["scenario"], n=int(d["n"]), dim=m, ids=list(d["ids"]),
            edges=[list(e) for e in d["edges"]], velocity=_arr(d["velocity"]),
            relative_positions=_arr(d["relative_positions"], m),
            reference_relative_positions=_arr(d["reference_relative_positions"], m),
            shape=_arr(d["shape"], m), shape_error=d["shape_error"],
            steady_residual=d["steady_residual"], stable=d["stable"],
            stability_basis=d["stability_basis"], eigenvalues=complex_array(d["eigenvalues"]),
            spectrum_complete=d["spectrum_complete"], slowest_rate=d["slowest_rate"],
            slowest_rate_basis=d["slowest_rate_basis"], margins_basis=d["delay_margin_basis"],
            time_constant=d["time_constant"], delay_margin=d["delay_margin"],
            max_euler_step=d["max_euler_step"], is_tree=d["is_tree"],
            initial=_arr(d["initial"], m), asymptote_offset=_arr(d["asymptote_offset"]),
            tree_formula_gap=d.get("tree_formula_gap"), maneuver=man,
            segments=None if "segments" not in d
            else [SegmentPrediction.from_json(x, m) for x in d["segments"]],
            timing=dict(d.get("timing", {})),
            bodies=None if "bodies" not in d else _bodies_from_json(d["bodies"]))

    def summary(self) -> str:
        """A readable multi-line summary (``driftswarm predict``)."""
        return summary(self)


def _bodies_from_json(d: dict[str, Any]) -> BodiesPrediction:
    from driftswarm.theory.body_loops import BodiesPrediction

    return BodiesPrediction.from_json(d)


def predict(scen: Scenario, model: Model | None = None) -> Prediction:
    """The prediction of a scenario (see :class:`Prediction`)."""
    t0 = time.perf_counter()
    model = model or build_model(scen)
    system, sensors, bodies = model.system(), model.sensors, None
    if model.bodies is not None:
        from driftswarm.theory.body_loops import body_system, predict_bodies

        system, sensors = body_system(model)
        bodies = predict_bodies(model, system, bool(scen.faults))
    ss: SteadyState = steady_state(system)
    t_steady = time.perf_counter() - t0
    z = ss.relative_positions(model.graph)
    zstar = model.p_star[model.graph.tails] - model.p_star[model.graph.heads]
    dec = decompose(system, whole=dict(graph=model.graph, sensors=sensors,
                                       kappa_is_zero=model.maneuver is None,
                                       left_null=ss.left_null), steady=ss)
    st = _stability_of(dec, scen.ids)
    rate_basis = dec.slowest_rate()[1]
    gap = None
    if model.graph.is_tree() and scen.n <= 5000 and sensors is model.sensors:
        zt, vt = steady_state_tree(model.graph, model.p_star, model.sensors, model.maneuver)
        gap = float(max(np.max(np.abs(zt - z)), np.max(np.abs(vt - ss.velocity))))
    stable, basis = st.stable, st.basis
    rate, tau = _f(st.slowest_rate), _f(st.time_constant)
    if bodies is not None and bodies.stability_basis is not None:  # velocity tracking
        stable, basis = bodies.stable, bodies.stability_basis
        rate = bodies.slowest_rate
        tau = 1.0 / rate if rate is not None and rate > 0 else None
    segs = None
    if scen.faults:
        from driftswarm.theory.segments import predict_faults

        segs = predict_faults(model, scen)
    return Prediction(
        scenario=scen.name, n=scen.n, dim=scen.dim, ids=scen.ids,
        edges=[[e.tail, e.head] for e in scen.edges], velocity=ss.velocity,
        relative_positions=z, reference_relative_positions=zstar, shape=ss.shape,
        shape_error=float(np.max(np.linalg.norm(z - zstar, axis=1))),
        steady_residual=ss.residual, stable=stable, stability_basis=basis,
        eigenvalues=st.spectrum.eigenvalues, spectrum_complete=st.spectrum.complete,
        slowest_rate=rate, slowest_rate_basis=rate_basis if bodies is None
        or bodies.stability_basis is None else "augmented system's full spectrum",
        margins_basis=dec.margins_basis() if bodies is None or bodies.stability_basis is None
        else dec.margins_basis() + "; of the first-order closed loop A, not of the "
        "augmented system (velocity tracking)",
        time_constant=tau,
        delay_margin=_f(st.delay_margin), max_euler_step=_f(st.max_euler_step),
        is_tree=model.graph.is_tree(), initial=scen.initial_positions(),
        asymptote_offset=ss.asymptote_offset(scen.initial_positions()),
        tree_formula_gap=gap, maneuver=_maneuver(scen, model, st.stable), segments=segs,
        timing={"steady_s": t_steady, "total_s": time.perf_counter() - t0}, bodies=bodies)


def _stability_of(dec: Decomposition, ids: list[int]) -> Stability:
    """The whole system's stability from its decomposition: a connected swarm is one
    block (decided as any closed component); otherwise the union of the blocks."""
    if len(dec.blocks) == 1:
        b = dec.blocks[0]
        slowest = b.slowest_rate
        spectrum = Spectrum(b.eigenvalues, b.complete)
        return Stability(b.stable, b.basis, slowest,
                         1.0 / slowest if b.stable and slowest > 0 else math.inf,
                         b.delay_margin, b.max_euler_step, spectrum)
    rate, _ = dec.slowest_rate()
    delay, euler = dec.margins()
    slowest = math.inf if rate is None else rate
    return Stability(dec.stable, dec.basis(ids), slowest,
                     1.0 / slowest if dec.stable and slowest > 0 else math.inf,
                     delay, euler, Spectrum(dec.eigenvalues, dec.complete))


def _maneuver(scen: Scenario, model: Model, stable: bool | None) -> ManeuverPrediction | None:
    man = model.maneuver
    if man is None:
        return None
    vi = designed_velocities(model.graph, model.p_star, man)
    kc, kc_basis = kappa_critical_with_basis(model.graph, model.p_star, man, model.sensors)
    note = None
    k0 = abs(man.kappa)
    if kc is not None and stable is False and kc > k0:
        note = (f"the crossing found ({kc:.6g}) is above |kappa| = {k0:g}, at which the "
                "system is unstable: no kappa_critical is claimed")
        kc, kc_basis = None, f"undecided: {note}"
    elif kc is not None and stable is True and kc < k0 and "exact" in kc_basis:
        note = (f"the crossing found ({kc:.6g}) is below |kappa| = {k0:g}, at which the "
                "system is stable: no kappa_critical is claimed")
        kc, kc_basis = None, f"undecided: {note}"
    elif kc is not None and not math.isfinite(kc):
        note = "no eigenvalue reaches the imaginary axis for any kappa > 0"
    elif kc is None:
        note = kc_basis
    kb = kappa_bound(model.graph, man, model.sensors)
    bound_note = _bound_note(model, man)
    if kb is not None and not math.isfinite(kb):
        bound_note = ("Proposition 1 needs no bound here: B^T M_hat = 0 (the maneuver term "
                      "does not act on the relative positions), so its condition holds for "
                      "every kappa")
    return ManeuverPrediction(
        velocity=man.velocity, designed_velocity_gap=float(np.max(np.abs(vi - man.velocity))),
        scalar_mu_agents=[scen.ids[i] for i in np.flatnonzero(man.scalar)],
        matrix_mu_agents=[scen.ids[i] for i in np.flatnonzero(~man.scalar)],
        kappa=man.kappa, kappa_bound=_f(kb),
        kappa_critical=_f(kc), kappa_critical_note=note,
        kappa_bound_note=bound_note, kappa_critical_basis=kc_basis)


def _bound_note(model: Model, man: Maneuver) -> str | None:
    """Why Proposition 1 gives no bound here (None when it gives one)."""
    g = model.graph
    if not g.is_tree():
        return "Proposition 1 is for trees; this graph has cycles"
    if not np.allclose(g.weights, g.weights[0]):
        return "Proposition 1 is for uniform weights"
    if not ideal_sensors(model.sensors):
        return ("Proposition 1 assumes ideal sensors (D_x = I); with distorted sensors it "
                "bounds nothing: kappa_critical is the exact limit")
    return None


def _yes_no(stable: bool | None) -> str:
    return "undecided" if stable is None else "yes" if stable else "NO"


def summary(pred: Prediction) -> str:
    """A readable multi-line summary of a :class:`Prediction`."""

    def vec(v: NDArray[np.float64] | list[float]) -> str:
        return "[" + ", ".join(f"{x:+.6g}" for x in v) + "]"

    lines = [
        f"scenario      {pred.scenario}  (n = {pred.n}, dim = {pred.dim}, "
        f"{'tree' if pred.is_tree else 'graph with cycles'}, {len(pred.edges)} edges)",
        f"velocity      {vec(pred.velocity)}  (speed {pred.speed:.6g} units/s)",
        f"shape error   {pred.shape_error:.6g}  (max over edges of |z~ - z*|)",
        f"stable        {_yes_no(pred.stable)}  ({pred.stability_basis})",
    ]
    if pred.slowest_rate is not None:
        lines.append(f"slowest mode  Re = {pred.slowest_rate:.6g} 1/s"
                     + (f"  (time constant {pred.time_constant:.6g} s)"
                        if pred.time_constant else ""))
    lines.append(f"delay margin  {pred.delay_margin or 0.0:.6g} s (uniform delay)")
    lines.append(f"Euler step    < {pred.max_euler_step or 0.0:.6g} s")
    if (man := pred.maneuver) is not None:
        kb, kc = man.kappa_bound, man.kappa_critical
        lines.append(f"maneuver      v* = {vec(man.velocity)}, kappa = "
                     f"{man.kappa:.6g}, Prop. 1 bound = "
                     f"{'n/a' if kb is None else f'{kb:.6g}'}, critical = "
                     f"{'n/a' if kc is None else f'{kc:.6g}'}")
    if (bd := pred.bodies) is not None:
        kct = "n/a" if bd.critical_gain is None else f"{bd.critical_gain:.6g} 1/s"
        lines.append(f"bodies        {bd.models} (sensing {bd.sensing}), critical gain {kct}")
        lines += [f"  note: {x}" for x in bd.notes]
    if pred.tree_formula_gap is not None:
        lines.append(f"tree check    paper eqs. ztilde/vtilde agree to {pred.tree_formula_gap:.2e}")
    lines.append("relative positions z~ (tail - head):")
    for (t, h), z, zs in zip(pred.edges[:20], pred.relative_positions,
                             pred.reference_relative_positions, strict=False):
        lines.append(f"  {t:>4} - {h:<4} {vec(z)}   (reference {vec(zs)})")
    if len(pred.edges) > 20:
        lines.append(f"  ... {len(pred.edges) - 20} more (use --json)")
    return "\n".join(lines)
