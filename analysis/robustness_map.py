"""Robustness to sensors drawn at random: summaries, maps and checks by real runs.

Each draw replaces every agent's sensor (scale uniform in ``[1 − S, 1 + S]``, misalignment
uniform in ``[−R, R]`` radians, about a random axis in 3D) and the theory engine says,
for all draws at once (:mod:`driftswarm.theory`), whether the formation is stable, how
fast it drifts and how far its shape is distorted (and, with a maneuver, its
κ_critical). A :class:`SweepSummary` gives ``P(unstable)`` with its 95 % Wilson interval
and the p05/p50/p95 of the drift speed and shape error over the stable draws;
:func:`sweep_map` does the same over a grid of (S, R) and :func:`map_figure` draws the
two heat maps; :func:`check_runs` runs some of the draws as real distributed lockstep
runs and puts the measured drift beside the predicted one.
"""


from __future__ import annotations

import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.analysis.sweep_workers import AnyWorkers, cpu_idle_times, idle_cores, unit_size
from driftswarm.schema.scenario import Scenario, scenario_to_toml, with_body_parameters
from driftswarm.schema.scenario import with_sensors as scenario_with_sensors
from driftswarm.theory.body_sweep import BodyDraws
from driftswarm.theory.robustness import (
    BatchModel,
    DrawResults,
    Draws,
    concatenate_results,
    draw_sensors,
    kappa_critical_basis,
    quantiles,
    wilson_interval,
)


@dataclass(frozen=True)
class SweepSummary:
    """The statistics of one set of draws (``driftswarm sweep --json``).

    Attributes
    ----------
    draws : int
    scale_spread, rotation_spread : float
        S and R (R in radians).
    seed : int
    unstable : int
        Draws with a non-zero eigenvalue of ``Re λ ≤ 0``.
    speed, shape_error : dict or None
        p05/p50/p95 over the stable draws (units / s; units).
    kappa : float or None
        The scenario's κ (with a maneuver).
    kappa_exceeds_critical : float or None
        Fraction of draws whose κ_critical is below the scenario's |κ|.
    kappa_critical : dict or None
        p05/p50/p95 of κ_critical over the draws where it is finite.
    kappa_critical_basis : str or None
        How each draw's κ_critical is found (exact, or a certified lower bound).
    kappa_exceeds_critical_bounds : list of float or None
        ``[lo, hi]``: the true fraction of draws with κ_critical below |κ| is proven to
        lie in it (draws whose upper bound is below |κ|, whose lower bound is); both
        equal ``kappa_exceeds_critical`` where κ_critical is exact.
    draws_per_s : float
        Wall-clock throughput of the evaluation.
    workers : int
        Processes that evaluated the draws (1: this one; workers are started only where
        the work is long enough to gain from them, :data:`PARALLEL_MIN_SECONDS`).
    draws_per_cpu_s : float
        Draws per CPU second of the evaluation: the workers' CPU time in their units plus
        this process's over the evaluation (dispatch, progress; all of it with one
        worker).
    check : list of dict
        ``--check``: per distributed run, the predicted and the measured drift.
    """

    draws: int
    scale_spread: float
    rotation_spread: float
    seed: int
    unstable: int
    speed: dict[str, float] | None
    shape_error: dict[str, float] | None
    kappa: float | None
    kappa_exceeds_critical: float | None
    kappa_critical: dict[str, float] | None
    draws_per_s: float
    workers: int = 1
    draws_per_cpu_s: float = math.nan
    kappa_critical_basis: str | None = None
    kappa_exceeds_critical_bounds: list[float] | None = None
    check: list[dict[str, Any]] = field(default_factory=list)

    @property
    def p_unstable(self) -> float:
        """Fraction of unstable draws."""
        return self.unstable / self.draws if self.draws else 0.0

    def to_json(self) -> dict[str, Any]:
        """The JSON of ``driftswarm sweep --json`` (``draws_per_s`` last)."""
        out: dict[str, Any] = {
            "draws": self.draws, "scale_spread": self.scale_spread,
            "rotation_spread": self.rotation_spread, "seed": self.seed,
            "p_unstable": self.p_unstable,
            "p_unstable_ci": list(wilson_interval(self.unstable, self.draws)),
            "speed": self.speed, "shape_error": self.shape_error,
        }
        if self.kappa is not None:
            out.update(kappa=self.kappa, kappa_exceeds_critical=self.kappa_exceeds_critical,
                       kappa_exceeds_critical_bounds=self.kappa_exceeds_critical_bounds,
                       kappa_critical=self.kappa_critical,
                       kappa_critical_basis=self.kappa_critical_basis)
        if self.check:
            out["check"] = self.check
        out["workers"] = self.workers
        out["draws_per_cpu_s"] = self.draws_per_cpu_s
        out["draws_per_s"] = self.draws_per_s
        return out



def make_draws(n: int, m: int, count: int, scale_spread: float, rotation_spread: float,
               seed: int) -> Draws:
    """The ``count`` draws of a seed (all made here, in one stream: the same seed gives
    the same draws whatever the workers)."""
    return draw_sensors(n, m, count, scale_spread, rotation_spread, np.random.default_rng(seed))


def evaluate_draws(bm: BatchModel, draws: Draws, workers: AnyWorkers | None = None,
                   progress: Any = None, unit: int | None = None
                   ) -> tuple[DrawResults, float, float]:
    """Evaluate draws unit by unit (:func:`unit_size`), here or by ``workers``.

    Units are evaluated in this process until ``workers`` starts its pool
    (:meth:`Workers.start`); the pool takes all the units after that.

    Parameters
    ----------
    bm : BatchModel
    draws : Draws
        B draws.
    workers : Workers or DaskWorkers, optional
        Of the same model (None: this process only).
    progress : tqdm-like, optional
        ``update(k)`` as each unit is done.
    unit : int, optional
        Draws per unit (default :func:`unit_size`).

    Returns
    -------
    results : DrawResults
        Of shape (B,) each, in the order of ``draws`` (the units' results put back in
        order: identical whatever the workers).
    wall : float
        Seconds of wall clock.
    cpu : float
        CPU seconds: the workers' in their units plus this process's.
    """
    step = unit_size(bm) if unit is None else max(1, unit)
    units = [draws[lo:lo + step] for lo in range(0, len(draws), step)]
    parts: list[DrawResults | None] = [None] * len(units)
    t0, c0 = time.perf_counter(), time.process_time()
    worker_cpu = 0.0
    k = 0
    pool = None if workers is None else workers.start()
    while k < len(units) and pool is None:
        t1, s1 = time.perf_counter(), cpu_idle_times()
        parts[k] = bm.evaluate(units[k])
        if progress is not None:
            progress.update(len(units[k]))
        k += 1
        if workers is not None:
            workers.note(time.perf_counter() - t1, idle_cores(s1, cpu_idle_times()))
            pool = workers.start()
    if pool is not None and k < len(units):
        assert workers is not None
        for j, res, cpu in pool.evaluate(units[k:]):
            parts[k + j] = res
            worker_cpu += cpu
            workers.noted_elsewhere(1)
            if progress is not None:
                progress.update(len(units[k + j]))
    wall = time.perf_counter() - t0
    cpu_total = time.process_time() - c0 + worker_cpu
    done = [p for p in parts if p is not None]
    assert len(done) == len(units)
    return concatenate_results(done), wall, cpu_total


def run_draws(bm: BatchModel, n: int, m: int, count: int, scale_spread: float,
              rotation_spread: float, seed: int, progress: Any = None,
              workers: AnyWorkers | None = None) -> tuple[Draws, DrawResults, float, float]:
    """Draw and evaluate ``count`` sensor sets (:func:`make_draws`,
    :func:`evaluate_draws`); returns the draws, the results, and the wall and CPU seconds
    the evaluation took."""
    draws = make_draws(n, m, count, scale_spread, rotation_spread, seed)
    res, wall, cpu = evaluate_draws(bm, draws, workers, progress)
    return draws, res, wall, cpu


def summarize_draws(scen: Scenario, res: DrawResults, scale_spread: float,
                    rotation_spread: float, seed: int, wall: float, cpu: float = math.nan,
                    workers: int = 1) -> SweepSummary:
    """The statistics of a set of evaluated draws (``wall`` and ``cpu`` seconds of the
    evaluation by ``workers`` processes)."""
    ok = res.stable
    kappa = kexc = kcq = kbasis = kbounds = None
    if res.kappa_critical is not None and scen.maneuver is not None:
        kappa = scen.maneuver.kappa if scen.maneuver.kappa is not None else 1.0
        kexc = float(np.mean(res.kappa_critical < abs(kappa)))
        upper = res.kappa_critical if res.kappa_critical_upper is None \
            else res.kappa_critical_upper
        kbounds = [float(np.mean(upper < abs(kappa))), kexc]
        finite = res.kappa_critical[np.isfinite(res.kappa_critical)]
        kcq = quantiles(finite)
        kbasis = kappa_critical_basis(scen.n, scen.dim)
    return SweepSummary(
        draws=len(ok), scale_spread=scale_spread, rotation_spread=rotation_spread,
        seed=seed, unstable=int((~ok).sum()), speed=quantiles(res.speed[ok]),
        shape_error=quantiles(res.shape_error[ok]), kappa=kappa,
        kappa_exceeds_critical=kexc, kappa_critical=kcq, kappa_critical_basis=kbasis,
        kappa_exceeds_critical_bounds=kbounds,
        draws_per_s=len(ok) / wall if wall > 0 else math.inf, workers=workers,
        draws_per_cpu_s=len(ok) / cpu if cpu > 0 else math.nan)


def check_runs(scen: Scenario, draws: Draws, res: DrawResults, count: int,
               timeout: float = 600.0) -> list[dict[str, Any]]:
    """Run the first ``count`` draws as distributed lockstep runs (``driftswarm run``, one
    process per agent; each draw's scenario is :func:`draw_scenario`) and measure their
    drift (``analyze``)."""
    from driftswarm.analysis.analyze import analyze
    from driftswarm.runtime.run_data import load_run

    out = []
    with tempfile.TemporaryDirectory(prefix="driftswarm-check-") as tmp:
        for b in range(min(count, len(draws))):
            path = Path(tmp) / f"draw{b}.toml"
            path.write_text(scenario_to_toml(draw_scenario(scen, draws, b)))
            run_id = f"sweep-check-{b}-{int(time.time() * 1e3) % 10**9}"
            proc = subprocess.run(
                [sys.executable, "-m", "driftswarm", "run", str(path), "--out", tmp,
                 "--run-id", run_id, "--no-progress"], capture_output=True, text=True,
                timeout=timeout)
            row: dict[str, Any] = {"draw": b, "stable": bool(res.stable[b]),
                                   "predicted_velocity": res.velocity[b].tolist(),
                                   "exit_code": proc.returncode}
            if proc.returncode != 0:  # what the run said last: the reason, in one line
                row["error"] = (proc.stderr.strip().splitlines() or [""])[-1]
            else:
                a = analyze(load_run(Path(tmp) / run_id))
                row.update(measured_velocity=a.measured.velocity.tolist(),
                           velocity_error=a.measured.velocity_error,
                           velocity_error_kind=a.measured.velocity_error_kind,
                           settled=a.measured.settled)
            out.append(row)
    return out


def draw_scenario(scen: Scenario, draws: Draws, b: int) -> Scenario:
    """The scenario of draw ``b``: its sensors, and for a sweep of bodies
    (:class:`~driftswarm.theory.body_sweep.BodyDraws`) the draw's shared inner-loop gain
    (velocity tracking) and heading biases (unicycles)."""
    out = scenario_with_sensors(scen, draws.scales[b], draws.params[b])
    if isinstance(draws, BodyDraws):
        gain = float(draws.gains[b])
        out = with_body_parameters(out, gain if gain > 0 else None, draws.biases[b])
    return out


def parse_map(text: str) -> tuple[list[float], list[float]]:
    """``"S1,S2,... x R1,R2,..."`` → (scale spreads, rotation spreads).

    Raises
    ------
    ValueError
        With what is wrong.
    """
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise ValueError("write the grid as S1,S2,... x R1,R2,...")
    try:
        ss = [float(v) for v in parts[0].split(",") if v.strip()]
        rs = [float(v) for v in parts[1].split(",") if v.strip()]
    except ValueError as exc:
        raise ValueError(f"not a number in the grid: {exc}") from None
    if not ss or not rs:
        raise ValueError("the grid needs at least one S and one R")
    check_spreads(ss, rs)
    return ss, rs


def check_spreads(ss: list[float], rs: list[float]) -> None:
    for s in ss:
        if not (math.isfinite(s) and 0.0 <= s < 1.0):
            raise ValueError(f"scale spread {s:g} must be within [0, 1)")
    for r in rs:
        if not (math.isfinite(r) and r >= 0.0):
            raise ValueError(f"rotation spread {r:g} must be >= 0 (radians)")


def sweep_map(scen: Scenario, bm: BatchModel, ss: list[float], rs: list[float], count: int,
              seed: int, progress: Any = None, workers: AnyWorkers | None = None
              ) -> list[SweepSummary]:
    """One summary per grid cell, row-major over S then R (cell k uses seed + k)."""
    out = []
    for i, s in enumerate(ss):
        for j, r in enumerate(rs):
            k = i * len(rs) + j
            _, res, wall, cpu = run_draws(bm, scen.n, scen.dim, count, s, r, seed + k,
                                          progress, workers)
            used = 1 if workers is None else workers.used
            out.append(summarize_draws(scen, res, s, r, seed + k, wall, cpu, used))
    return out


def map_figure(scen: Scenario, ss: list[float], rs: list[float], cells: list[SweepSummary],
               path: Path) -> None:
    """``sweep.png``: P(unstable) and the median drift speed over the (S, R) grid, with
    the certificate's line R = π/2 (below it, κ = 0: every draw is stable)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = np.array([c.p_unstable for c in cells]).reshape(len(ss), len(rs))
    v = np.array([np.nan if c.speed is None else c.speed["p50"] for c in cells]).reshape(
        len(ss), len(rs))
    fig, axes = plt.subplots(1, 2, figsize=(12.0, 4.8), dpi=100)
    panels = ((p, "P(unstable)", "magma", (0.0, 1.0)),
              (v, "median drift speed |ṽ| (units/s), stable draws", "viridis", (None, None)))
    for ax, (data, title, cmap, (vmin, vmax)) in zip(axes, panels, strict=True):
        mesh = ax.pcolormesh(_edges(rs), _edges(ss), data, cmap=cmap, vmin=vmin, vmax=vmax)
        fig.colorbar(mesh, ax=ax)
        for i, s in enumerate(ss):
            for j, r in enumerate(rs):
                if np.isfinite(data[i, j]):
                    shade = mesh.cmap(mesh.norm(data[i, j]))
                    dark = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] < 0.5
                    ax.text(r, s, f"{data[i, j]:.2g}", ha="center", va="center", fontsize=7,
                            color="white" if dark else "black")
        if scen.maneuver is None and rs[0] <= math.pi / 2 <= rs[-1]:
            ax.axvline(math.pi / 2, color="cyan", ls="--", lw=1.2,
                       label="certificate: all angles < 90° left of this line")
            ax.legend(loc="upper left", fontsize=7)
        ax.set_xlabel("rotation spread R (rad)")
        ax.set_ylabel("scale spread S")
        ax.set_title(title, fontsize=10)
    fig.suptitle(f"{scen.name}: {cells[0].draws} random sensor draws per cell")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _edges(v: list[float]) -> NDArray[np.float64]:
    """Cell edges around grid values (midpoints; half a step beyond the ends)."""
    x = np.asarray(v, dtype=np.float64)
    if len(x) == 1:
        half = 0.5 * (abs(x[0]) or 1.0)
        return np.array([x[0] - half, x[0] + half])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.concatenate([[x[0] - (mid[0] - x[0])], mid, [x[-1] + (x[-1] - mid[-1])]])


def text_summary(scen: Scenario, s: SweepSummary) -> str:
    """A readable summary of one sweep."""
    lo, hi = wilson_interval(s.unstable, s.draws)

    def q(d: dict[str, float] | None, unit: str) -> str:
        return "n/a" if d is None else (f"p05 {d['p05']:.4g}  p50 {d['p50']:.4g}  "
                                        f"p95 {d['p95']:.4g} {unit}")

    lines = [f"scenario      {scen.name}  (n = {scen.n}, dim = {scen.dim})",
             f"draws         {s.draws}  (S = {s.scale_spread:g}, R = {s.rotation_spread:g} rad, "
             f"seed {s.seed}; {s.draws_per_s:,.0f} draws/s, {s.draws_per_cpu_s:,.0f} per CPU "
             f"second, {s.workers} worker{'s' if s.workers != 1 else ''})",
             f"P(unstable)   {s.p_unstable:.4f}  (95 % Wilson interval {lo:.4f} .. {hi:.4f})",
             f"drift speed   {q(s.speed, 'units/s')}  (stable draws)",
             f"shape error   {q(s.shape_error, 'units')}  (max over edges of |z~ - z*|)"]
    if s.kappa is not None:
        lines.append(f"kappa         {s.kappa:g} exceeds kappa_critical in "
                     f"{s.kappa_exceeds_critical:.4f} of the draws")
        bounds = s.kappa_exceeds_critical_bounds
        if bounds is not None and bounds[0] != bounds[1]:
            lines[-1] += (f" (at least {bounds[0]:.4f}: kappa_critical is a certified lower "
                          "bound)")
    for row in s.check:
        meas = row.get("measured_velocity")
        lines.append(f"check draw {row['draw']}: predicted {np.round(row['predicted_velocity'], 6)}"
                     f", measured {'n/a' if meas is None else np.round(meas, 6)}"
                     + (f" (error {row['velocity_error']:.2e})" if meas is not None else
                        f" (the run exited {row['exit_code']}: {row.get('error', '')})"))
    return "\n".join(lines)


def gain_map_figure(gm: Any, path: Path, title: str) -> None:
    """Write a :class:`driftswarm.theory.body_sweep.GainMap` (velocity-tracking bodies) as a
    PNG: P(unstable) in colour (log gain axis), the 95 % gain as a
    line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.2), dpi=110)
    mesh = ax.pcolormesh(gm.gains, np.degrees(gm.rotation_spreads), gm.p_unstable,
                         shading="nearest", cmap="magma_r", vmin=0.0, vmax=1.0)
    need = gm.needed_gain(0.95)
    ok = np.isfinite(need)
    ax.plot(need[ok], np.degrees(gm.rotation_spreads[ok]), "c.-",
            label="gain 95 % of draws need")
    ax.set_xscale("log")
    ax.set_xlabel("inner-loop gain k (1/s)")
    ax.set_ylabel("misalignment spread R (degrees)")
    ax.set_title(title, fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    fig.colorbar(mesh, ax=ax, label="P(unstable)")
    fig.text(0.01, 0.01, f"{gm.draws} draws per spread, scales U[1±{gm.scale_spread:g}]; "
             + gm.basis, fontsize=6)
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path)
    plt.close(fig)
