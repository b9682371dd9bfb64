"""Robustness of bodies: ``driftswarm sweep`` on a scenario with bodies, and the gain map
figure.

A scenario with bodies (velocity tracking at one shared gain, unicycles, integrators, in
any mix) is swept by the draw/evaluate/worker path of sensor sweeps
(:func:`driftswarm.analysis.robustness_map.evaluate_draws`,
:func:`~driftswarm.analysis.robustness_map.summarize_draws`) with a
:class:`~driftswarm.theory.body_sweep.BodyBatchModel`: each draw's sensors are drawn as
for integrators (same seed, same sensors) and carry the inner-loop gain ``k`` and the
heading biases ``b_i ~ U[-B, B]`` (a stream of their own). The dimensions of a map are
any two of ``S`` (scale spread), ``R`` (rotation spread, rad), ``gain`` (1/s) and ``B``
(heading-bias spread, rad): ``--map "gain=0.01,0.1,1 x R=0.1,0.5"``.

``python -m driftswarm.analysis.body_maps SCENARIO OUT.png [--draws D] [--seed S]``
draws the probability that velocity-tracking bodies are unstable over the shared
inner-loop gain × the sensors' misalignment spread, with the gain 95 % of the draws need
(:func:`driftswarm.theory.body_sweep.gain_map`).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from driftswarm.analysis.robustness_map import (
    SweepSummary,
    check_runs,
    check_spreads,
    evaluate_draws,
    gain_map_figure,
    make_draws,
    summarize_draws,
    text_summary,
)
from driftswarm.analysis.sweep_workers import AnyWorkers
from driftswarm.schema.bodies import ANGLE_MAX, PARAM_MAX
from driftswarm.schema.scenario import Scenario, ScenarioError, load_scenario
from driftswarm.theory.body_loops import LIMITS_NOTE, heading_biases
from driftswarm.theory.body_sweep import BodyBatchModel, BodyDraws, gain_map, with_bodies
from driftswarm.theory.model import build_model

AXES = ("S", "R", "gain", "B")
"""The dimensions a body map may span (scale spread, rotation spread in rad, shared
inner-loop gain in 1/s, heading-bias spread in rad)."""


@dataclass(frozen=True)
class BodyPoint:
    """Where in the space of dimensions a set of draws is.

    Attributes
    ----------
    scale_spread, rotation_spread : float
        S and R (rad).
    gain : float or None
        The shared inner-loop gain (1/s; velocity tracking).
    heading_bias_spread : float or None
        B (rad; unicycles). None: every draw has the scenario's own heading biases.
    """

    scale_spread: float
    rotation_spread: float
    gain: float | None = None
    heading_bias_spread: float | None = None

    def value(self, axis: str) -> float | None:
        """The coordinate named ``axis`` (one of :data:`AXES`)."""
        return {"S": self.scale_spread, "R": self.rotation_spread, "gain": self.gain,
                "B": self.heading_bias_spread}[axis]

    def moved(self, axis: str, value: float) -> BodyPoint:
        """This point with one coordinate changed."""
        key = {"S": "scale_spread", "R": "rotation_spread", "gain": "gain",
               "B": "heading_bias_spread"}[axis]
        return BodyPoint(**{**vars(self), key: value})


@dataclass(frozen=True)
class BodySweep:
    """A sweep of bodies at one point (``driftswarm sweep --json`` on a scenario with
    bodies): the sensor sweep's statistics and the bodies' part.

    Attributes
    ----------
    summary : SweepSummary
        Stability, drift and shape of the draws (of the bodies, not of integrators).
    model : str
        ``velocity_tracking`` or ``unicycle``.
    point : BodyPoint
    sensing : str
    basis : str
        How each draw was decided.
    notes : tuple of str
    """

    summary: SweepSummary
    model: str
    point: BodyPoint
    sensing: str
    basis: str
    notes: tuple[str, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The summary's JSON with a ``bodies`` entry."""
        out = self.summary.to_json()
        out["bodies"] = {"model": self.model, "gain": self.point.gain,
                         "heading_bias_spread": self.point.heading_bias_spread,
                         "heading_biases": "drawn U[-B, B]"
                         if self.point.heading_bias_spread is not None else "the scenario's",
                         "sensing": self.sensing, "basis": self.basis,
                         "notes": list(self.notes)}
        return out


@dataclass(frozen=True)
class BodyMap:
    """A grid of :class:`BodySweep` over two dimensions (``sweep --map`` with bodies).

    Attributes
    ----------
    scenario : str
    x_axis, y_axis : str
        Names from :data:`AXES`; cells are row-major over ``y`` then ``x``.
    x, y : list of float
    cells : list of BodySweep
    """

    scenario: str
    x_axis: str
    x: list[float]
    y_axis: str
    y: list[float]
    cells: list[BodySweep]

    def p_unstable(self) -> np.ndarray:
        """P(unstable), shape (len(y), len(x))."""
        return np.array([c.summary.p_unstable for c in self.cells]).reshape(len(self.y),
                                                                              len(self.x))

    def to_json(self) -> dict[str, Any]:
        """``{"scenario", "axes", "grid"}`` (``sweep.json`` of a body map)."""
        return {"scenario": self.scenario,
                "axes": {"x": {"name": self.x_axis, "values": self.x},
                         "y": {"name": self.y_axis, "values": self.y}},
                "grid": [c.to_json() for c in self.cells]}


def parse_body_map(text: str) -> tuple[str, list[float], str, list[float]]:
    """``"X=v1,v2,... x Y=w1,w2,..."`` (names from :data:`AXES`; unnamed: ``S`` then ``R``)
    → (y name, y values, x name, x values): the first part is the rows.

    Raises
    ------
    ValueError
        With what is wrong.
    """
    parts = [p.strip() for p in text.split("x")]
    if len(parts) != 2:
        raise ValueError("write the grid as NAME=v1,v2,... x NAME=w1,w2,... "
                         f"(names: {', '.join(AXES)})")
    out: list[tuple[str, list[float]]] = []
    for k, part in enumerate(parts):
        name, _, vals = part.partition("=") if "=" in part else (("S", "R")[k], "", part)
        name = name.strip()
        if name not in AXES:
            raise ValueError(f"unknown map dimension {name!r}: use {', '.join(AXES)}")
        try:
            values = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError as exc:
            raise ValueError(f"not a number in the grid: {exc}") from None
        if not values:
            raise ValueError(f"the grid needs at least one value of {name}")
        out.append((name, values))
    (yn, ys), (xn, xs) = out
    if yn == xn:
        raise ValueError(f"the two dimensions of a map must differ (both are {yn})")
    for name, values in out:
        check_value(name, values)
    return yn, ys, xn, xs


def check_value(axis: str, values: list[float]) -> None:
    """Every value valid for its dimension (:class:`ValueError` naming it otherwise)."""
    if axis == "S":
        check_spreads(values, [])
    elif axis == "R":
        check_spreads([], values)
    elif axis == "gain":
        for v in values:
            if not (math.isfinite(v) and 0 < v <= PARAM_MAX):
                raise ValueError(f"gain {v:g} must be within (0, {PARAM_MAX:g}] (1/s)")
    else:
        for v in values:
            if not (math.isfinite(v) and 0 <= v <= ANGLE_MAX):
                raise ValueError(f"heading-bias spread {v:g} must be within [0, "
                                 f"{ANGLE_MAX:g}] (rad)")


def body_model(scen: Scenario) -> BodyBatchModel:
    """The batched model of a scenario's bodies.

    Raises
    ------
    ScenarioError
        ``bodies``: too large.
    """
    try:
        return BodyBatchModel(build_model(scen))
    except ValueError as exc:
        raise ScenarioError(scen.path, "bodies", f"cannot be swept: {exc}") from None


def start_point(scen: Scenario, bm: BodyBatchModel, scale_spread: float,
                rotation_spread: float, gain: float | None,
                heading_bias_spread: float | None) -> BodyPoint:
    """The point the options name, with the scenario's shared gain by default.

    Raises
    ------
    ValueError
        An option that does not fit the bodies (the message names it).
    """
    if bm.kind == "velocity_tracking" and heading_bias_spread is not None:
        raise ValueError("--heading-bias-spread is for unicycles; these bodies track "
                         "velocity")
    if bm.kind == "unicycle" and gain is not None:
        raise ValueError("--gain is for velocity_tracking bodies; these are unicycles")
    if bm.kind != "unicycle" and gain is None:
        gains = {a.body.gain for a in scen.agents if a.body.model == "velocity_tracking"}
        if len(gains) != 1:
            raise ValueError("the velocity_tracking bodies have per-agent gains: give one "
                             "shared gain with --gain")
        gain = gains.pop()
    return BodyPoint(scale_spread, rotation_spread, gain, heading_bias_spread)


def body_draws(scen: Scenario, point: BodyPoint, count: int, seed: int) -> BodyDraws:
    """``count`` draws at ``point``: the sensors of a sensor sweep with this seed
    (:func:`~driftswarm.analysis.robustness_map.make_draws`), the shared gain, and the
    heading biases (``U[-B, B]`` from the stream ``[seed, 1]``, else the scenario's)."""
    draws = make_draws(scen.n, scen.dim, count, point.scale_spread, point.rotation_spread,
                       seed)
    gains = np.full(count, 0.0 if point.gain is None else point.gain)
    if point.heading_bias_spread is None:
        own = heading_biases(tuple(a.body for a in scen.agents), scen.n)
        biases = np.broadcast_to(own, (count, scen.n)).copy()
    else:
        b = point.heading_bias_spread
        biases = np.random.default_rng([seed, 1]).uniform(-b, b, (count, scen.n))
    return with_bodies(draws, gains, biases)


def sweep_bodies(scen: Scenario, bm: BodyBatchModel, point: BodyPoint, count: int, seed: int,
                 progress: Any = None, workers: AnyWorkers | None = None,
                 check: int = 0) -> BodySweep:
    """Draw and evaluate ``count`` draws at ``point`` (the sensor sweep's units, workers
    and statistics); with ``check``, run that many of them for real
    (:func:`~driftswarm.analysis.robustness_map.check_runs`)."""
    draws = body_draws(scen, point, count, seed)
    res, wall, cpu = evaluate_draws(bm, draws, workers, progress)
    used = 1 if workers is None else workers.used
    summ = summarize_draws(scen, res, point.scale_spread, point.rotation_spread, seed, wall,
                           cpu, used)
    if check:
        summ = replace(summ, check=check_runs(scen, draws, res, check))
    notes = ["kappa_critical is not swept for bodies"] if scen.maneuver is not None else []
    if any(a.body.limited for a in scen.agents):
        notes.append(LIMITS_NOTE)
    return BodySweep(summ, bm.kind, point, scen.sensing, bm.basis_text, tuple(notes))


def sweep_body_map(scen: Scenario, bm: BodyBatchModel, start: BodyPoint, y_axis: str,
                   ys: list[float], x_axis: str, xs: list[float], count: int, seed: int,
                   progress: Any = None, workers: AnyWorkers | None = None) -> BodyMap:
    """One :class:`BodySweep` per grid cell, row-major over ``y`` then ``x`` (cell k uses
    seed + k, as a sensor map does)."""
    cells = []
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            point = start.moved(y_axis, y).moved(x_axis, x)
            cells.append(sweep_bodies(scen, bm, point, count, seed + i * len(xs) + j,
                                      progress, workers))
    return BodyMap(scen.name, x_axis, xs, y_axis, ys, cells)


LABELS = {"S": "scale spread S", "R": "rotation spread R (rad)",
          "gain": "inner-loop gain k (1/s)", "B": "heading-bias spread B (rad)"}


def body_map_figure(bmap: BodyMap, path: Path) -> None:
    """``sweep.png`` of a body map: P(unstable) and the median drift speed over the grid
    (a log axis for the gain)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from driftswarm.analysis.robustness_map import _edges

    p = bmap.p_unstable()
    v = np.array([np.nan if c.summary.speed is None else c.summary.speed["p50"]
                  for c in bmap.cells]).reshape(p.shape)
    fig, axes = plt.subplots(1, 2, figsize=(12.0, 4.8), dpi=100)
    panels = ((p, "P(unstable)", "magma", (0.0, 1.0)),
              (v, "median drift speed |ṽ| (units/s), stable draws", "viridis", (None, None)))
    def edges(axis: str, values: list[float]) -> np.ndarray:
        if axis == "gain" and len(values) > 1:  # geometric midpoints on a log axis
            return np.exp(_edges(list(np.log(values))))
        return _edges(values)

    for ax, (data, title, cmap, (vmin, vmax)) in zip(axes, panels, strict=True):
        mesh = ax.pcolormesh(edges(bmap.x_axis, bmap.x), edges(bmap.y_axis, bmap.y), data,
                             cmap=cmap, vmin=vmin, vmax=vmax)
        if bmap.x_axis == "gain":
            ax.set_xscale("log")
        if bmap.y_axis == "gain":
            ax.set_yscale("log")
        fig.colorbar(mesh, ax=ax)
        ax.set_xlabel(LABELS[bmap.x_axis])
        ax.set_ylabel(LABELS[bmap.y_axis])
        ax.set_title(title, fontsize=10)
    fig.suptitle(f"{bmap.scenario} ({bmap.cells[0].model} bodies): "
                 f"{bmap.cells[0].summary.draws} draws per cell")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def body_text(scen: Scenario, s: BodySweep) -> str:
    """A readable summary of a sweep of bodies."""
    pt = s.point
    biases = "heading biases " + ("the scenario's" if pt.heading_bias_spread is None
                                  else f"U[-{pt.heading_bias_spread:g}, "
                                       f"{pt.heading_bias_spread:g}] rad")
    what = {"velocity_tracking": f"gain {pt.gain:g} 1/s", "unicycle": biases,
            "mixed": f"gain {pt.gain:g} 1/s, {biases}"}[s.model]
    lines = [text_summary(scen, s.summary), f"bodies        {s.model}, {what} "
             f"(sensing {s.sensing})"]
    lines += [f"  note: {x}" for x in s.notes]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """The gain-map figure command (module docstring); exit 2 with one line on a bad
    scenario."""
    ap = argparse.ArgumentParser(prog="python -m driftswarm.analysis.body_maps")
    ap.add_argument("scenario")
    ap.add_argument("out")
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scale-spread", type=float, default=0.05)
    args = ap.parse_args(argv)
    try:
        scen = load_scenario(args.scenario)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    gm = gain_map(build_model(scen), np.geomspace(1e-3, 30.0, 41),
                  np.radians(np.linspace(2.0, 60.0, 15)), args.draws, args.scale_spread,
                  args.seed)
    gain_map_figure(gm, Path(args.out), f"{scen.name} on velocity-tracking bodies: "
                                        "P(unstable) over gain × misalignment")
    return 0


if __name__ == "__main__":
    sys.exit(main())
