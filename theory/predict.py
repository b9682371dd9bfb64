"""Everything the theory says about a scenario, before anything runs.

:func:`build_model` turns a validated scenario into matrices; :func:`predict` returns
the prediction as a JSON-ready dict (the contract of ``driftswarm predict --json``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.scenario import Scenario
from driftswarm.theory.maneuver import designed_velocities, kappa_bound
from driftswarm.theory.model import Model, build_model
from driftswarm.theory.stability import Stability, analyse_stability, kappa_critical
from driftswarm.theory.steady import SteadyState, steady_state, steady_state_tree

FloatArray = NDArray[np.float64]

def _f(x: float | None) -> float | None:
    """Finite float, or None (JSON has no infinity)."""
    if x is None or not math.isfinite(x):
        return None
    return float(x)


def predict(scen: Scenario, model: Model | None = None) -> dict[str, Any]:
    """The prediction of a scenario as a JSON-ready dict.

    Keys: ``velocity`` (m floats), ``relative_positions`` (z̃ per edge, file order,
    tail − head), ``shape`` (p̃ per agent, file order, centred), ``asymptote_offset``
    (b with ``p(t) → p̃ + 1 ⊗ (ṽ t + b)`` from the scenario's p(0)), ``stable``,
    ``eigenvalues`` (non-zero, [re, im]), ``kappa``/``kappa_bound``/``kappa_critical``
    (with a maneuver), ``delay_margin``, ``max_euler_step`` and more (see README).
    """
    t0 = time.perf_counter()
    model = model or build_model(scen)
    system = model.system()
    ss: SteadyState = steady_state(system)
    t_steady = time.perf_counter() - t0
    z = ss.relative_positions(model.graph)
    zstar = model.p_star[model.graph.tails] - model.p_star[model.graph.heads]
    st: Stability = analyse_stability(system, model.graph, model.sensors,
                                      kappa_is_zero=model.maneuver is None)
    out: dict[str, Any] = {
        "scenario": scen.name,
        "n": scen.n,
        "dim": scen.dim,
        "ids": scen.ids,
        "edges": [[e.tail, e.head] for e in scen.edges],
        "velocity": ss.velocity.tolist(),
        "speed": float(np.linalg.norm(ss.velocity)),
        "relative_positions": z.tolist(),
        "reference_relative_positions": zstar.tolist(),
        "shape": ss.shape.tolist(),
        "shape_error": float(np.max(np.linalg.norm(z - zstar, axis=1))),
        "steady_residual": ss.residual,
        "stable": st.stable,
        "stability_basis": st.basis,
        "eigenvalues": [[float(e.real), float(e.imag)] for e in st.spectrum.eigenvalues],
        "spectrum_complete": st.spectrum.complete,
        "slowest_rate": _f(st.slowest_rate),
        "time_constant": _f(st.time_constant),
        "delay_margin": _f(st.delay_margin),
        "max_euler_step": _f(st.max_euler_step),
        "is_tree": model.graph.is_tree(),
        "initial": scen.initial_positions().tolist(),
        "asymptote_offset": ss.asymptote_offset(scen.initial_positions()).tolist(),
    }
    if model.graph.is_tree() and scen.n <= 5000:
        zt, vt = steady_state_tree(model.graph, model.p_star, model.sensors, model.maneuver)
        out["tree_formula_gap"] = float(max(np.max(np.abs(zt - z)),
                                            np.max(np.abs(vt - ss.velocity))))
    if model.maneuver is not None:
        man = model.maneuver
        vi = designed_velocities(model.graph, model.p_star, man)
        out["maneuver"] = {
            "velocity": man.velocity.tolist(),
            "designed_velocity_gap": float(np.max(np.abs(vi - man.velocity))),
            "scalar_mu_agents": [scen.ids[i] for i in np.flatnonzero(man.scalar)],
            "matrix_mu_agents": [scen.ids[i] for i in np.flatnonzero(~man.scalar)],
        }
        out["kappa"] = man.kappa
        out["kappa_bound"] = _f(kappa_bound(model.graph, man))
        kc = kappa_critical(model.graph, model.p_star, man, model.sensors)
        out["kappa_critical"] = _f(kc)
        if kc is not None and not math.isfinite(kc):
            out["kappa_critical_note"] = "no crossing found up to 1e4*|kappa|"
        elif kc is None:
            out["kappa_critical_note"] = "system too large for the dense scan"
    if scen.faults:
        from driftswarm.theory.faults import predict_faults

        out["segments"] = predict_faults(model, scen)
    out["timing"] = {"steady_s": t_steady, "total_s": time.perf_counter() - t0}
    return out


def summary(pred: dict[str, Any]) -> str:
    """A readable multi-line summary of :func:`predict`'s output."""

    def vec(v: list[float]) -> str:
        return "[" + ", ".join(f"{x:+.6g}" for x in v) + "]"

    lines = [
        f"scenario      {pred['scenario']}  (n = {pred['n']}, dim = {pred['dim']}, "
        f"{'tree' if pred['is_tree'] else 'graph with cycles'}, {len(pred['edges'])} edges)",
        f"velocity      {vec(pred['velocity'])}  (speed {pred['speed']:.6g} units/s)",
        f"shape error   {pred['shape_error']:.6g}  (max over edges of |z~ - z*|)",
        f"stable        {'yes' if pred['stable'] else 'NO'}  ({pred['stability_basis']})",
    ]
    if pred["slowest_rate"] is not None:
        lines.append(f"slowest mode  Re = {pred['slowest_rate']:.6g} 1/s"
                     + (f"  (time constant {pred['time_constant']:.6g} s)"
                        if pred["time_constant"] else ""))
    lines.append(f"delay margin  {pred['delay_margin'] or 0.0:.6g} s (uniform delay)")
    lines.append(f"Euler step    < {pred['max_euler_step'] or 0.0:.6g} s")
    if "kappa" in pred:
        kb = pred["kappa_bound"]
        kc = pred["kappa_critical"]
        lines.append(f"maneuver      v* = {vec(pred['maneuver']['velocity'])}, kappa = "
                     f"{pred['kappa']:.6g}, Prop. 1 bound = "
                     f"{'n/a' if kb is None else f'{kb:.6g}'}, critical = "
                     f"{'n/a' if kc is None else f'{kc:.6g}'}")
    if "tree_formula_gap" in pred:
        lines.append(f"tree check    paper eqs. ztilde/vtilde agree to {pred['tree_formula_gap']:.2e}")
    lines.append("relative positions z~ (tail - head):")
    for (t, h), z, zs in zip(pred["edges"][:20], pred["relative_positions"],
                             pred["reference_relative_positions"], strict=False):
        lines.append(f"  {t:>4} - {h:<4} {vec(z)}   (reference {vec(zs)})")
    if len(pred["edges"]) > 20:
        lines.append(f"  ... {len(pred['edges']) - 20} more (use --json)")
    return "\n".join(lines)
