"""Benchmark of ``driftswarm sweep``: random-sensor draws per second, stability included.

Rows for the paper's tree (n = 9) and a 100-agent grid tree, with misalignments inside
the cone certificate (R = 0.2 rad: no computation needed) and beyond it (R = 2 rad:
nearly every draw unstable; R = 1.7 rad at n = 100: about half stable, the costly case
for an exact test); and two moving formations (``square_maneuver.toml``, n = 4, and the
3D ``tetra3d.toml``, n = 5), where each draw's κ_critical is solved too (exact, by the
crossing of ``driftswarm.theory.crossing``, as ``predict``: the costly part of these
rows). Each row is timed ``--repeats`` times after a warm-up and shows the
median and the best wall-clock rate, the median rate per CPU second of this process
(single-threaded BLAS: what an otherwise idle core gives; on a machine shared with other
work the wall-clock rate is lower by the share of a core this process got), and how the
draws were decided: by the certificate, by the exact
test of ``driftswarm.theory.cayley_powers``, or by the dense spectrum. Beside them, measured in
the same run: the same draws with stability from the dense spectrum of the real
matrix, as every draw beyond the certificate was decided before the exact test, and one
draw integrated by ``scipy.integrate.odeint`` until it has settled, for scale.

Each row is also run through the command itself, ``driftswarm sweep ... --json`` in a
subprocess with its default worker count (the cores available; ``--workers`` to choose):
its ``draws_per_s`` (wall clock of the evaluation, the workers' start-up included as far
as it overlaps it), its ``draws_per_cpu_s`` (the workers' CPU and the command's own),
and the whole command's wall time (imports, model, workers' start-up, evaluation), the
median of ``--repeats`` runs. The same seed and spreads give the same draws as the rows
timed in this process. The load average (1 minute) is printed with each row.

Run: ``python -m bench.sweep_rate [--draws 20000] [--repeats 3] [--workers N]``. BLAS runs single-threaded
unless the environment says otherwise, as ``driftswarm sweep`` does
(``OPENBLAS_NUM_THREADS=2 python -m bench.sweep_rate`` to compare).
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # before numpy loads, as driftswarm sweep

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
from scipy.integrate import odeint  # noqa: E402

from driftswarm.schema.formations import write_grid_tree  # noqa: E402
from driftswarm.schema.scenario import Scenario, load_scenario  # noqa: E402
from driftswarm.theory.model import build_model  # noqa: E402
from driftswarm.theory.robustness import (  # noqa: E402
    BASIS_CAYLEY,
    BASIS_CERTIFICATE,
    BASIS_SPECTRUM,
    BatchModel,
    Draws,
    draw_sensors,
)

ROOT = Path(__file__).resolve().parents[1]
BATCH = 2000
"""Draws per ``evaluate`` call, as ``driftswarm sweep`` hands them over."""


def _draws(scen: Scenario, count: int, rotation_spread: float) -> Draws:
    return draw_sensors(scen.n, scen.dim, count, 0.1, rotation_spread, np.random.default_rng(0))


def timed(scen: Scenario, count: int, rotation_spread: float, repeats: int
          ) -> tuple[list[float], list[float], float, dict[int, float]]:
    """Draws per wall-clock second and per CPU second of each of ``repeats`` timings of
    ``count`` draws at S = 0.1 and the given R (after one warm-up batch), P(unstable),
    and the fraction decided by each basis."""
    bm = BatchModel(build_model(scen))
    draws = _draws(scen, count, rotation_spread)
    bm.evaluate(draws[:min(count, 50)])
    rates, cpu_rates = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        parts = [bm.evaluate(draws[lo:lo + BATCH]) for lo in range(0, count, BATCH)]
        rates.append(count / (time.perf_counter() - t0))
        cpu_rates.append(count / (time.process_time() - c0))
    stable = np.concatenate([p.stable for p in parts])
    basis = np.concatenate([p.basis for p in parts if p.basis is not None])
    share = {k: float(np.mean(basis == k)) for k in (BASIS_CERTIFICATE, BASIS_CAYLEY,
                                                     BASIS_SPECTRUM)}
    return rates, cpu_rates, float(1.0 - stable.mean()), share


def dense_reference(scen: Scenario, count: int, rotation_spread: float) -> tuple[float, float]:
    """Draws per wall-clock and per CPU second with every draw's stability from the dense
    spectrum of the real deflated matrix (``numpy.linalg.eigvals``, shape (n·m − m)²) and
    the drift of the stable ones in closed form: the sweep as it was before the exact
    test."""
    bm = BatchModel(build_model(scen))
    draws = _draws(scen, count, rotation_spread)
    t0, c0 = time.perf_counter(), time.process_time()
    for lo in range(0, count, 200):
        sensors = draws[lo:lo + 200].sensors
        stable = bm.rates(bm.matrices(sensors)) > 0
        if stable.any():
            bm.steady_consensus(sensors[stable])
    return count / (time.perf_counter() - t0), count / (time.process_time() - c0)


def command(path: Path, count: int, rotation_spread: float, repeats: int,
            workers: int | None) -> tuple[dict[str, Any], float]:
    """``driftswarm sweep`` run ``repeats`` times in a subprocess on ``count`` draws at
    S = 0.1, seed 0 (the draws of :func:`timed`): the run with the median ``draws_per_s``
    (its JSON) and the median wall seconds of the whole command."""
    argv = [sys.executable, "-m", "driftswarm", "sweep", str(path), "--draws", str(count),
            "--scale-spread", "0.1", "--rotation-spread", str(rotation_spread), "--seed", "0",
            "--json", "--no-progress"]
    if workers is not None:
        argv += ["--workers", str(workers)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    runs, walls = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = subprocess.run(argv, capture_output=True, text=True, check=True, env=env).stdout
        walls.append(time.perf_counter() - t0)
        runs.append(json.loads(out))
    runs.sort(key=lambda d: d["draws_per_s"])
    return runs[len(runs) // 2], statistics.median(walls)


def odeint_one_draw(scen: Scenario, horizon: float = 100.0) -> tuple[float, float]:
    """Wall and CPU seconds for odeint to integrate one draw's closed loop over
    ``horizon``."""
    model = build_model(scen)
    system = model.system()
    a, c = system.a.toarray(), system.c
    t = np.linspace(0.0, horizon, 1001)
    t0, c0 = time.perf_counter(), time.process_time()
    odeint(lambda p, _t: -a @ p + c, scen.initial_positions().reshape(-1), t)
    return time.perf_counter() - t0, time.process_time() - c0


def main() -> None:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=None,
                    help="driftswarm sweep --workers (default: its own, the cores available)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        table(args, Path(d))


def table(args: argparse.Namespace, tmp: Path) -> None:
    """Print the table (the 100-agent tree's scenario file written to ``tmp``)."""
    paper_path = ROOT / "scenarios" / "paper_tree9.toml"
    paper = load_scenario(paper_path)
    big_path = tmp / "g100.toml"
    write_grid_tree(big_path, 100)
    big = load_scenario(big_path)
    square_path = ROOT / "scenarios" / "square_maneuver.toml"
    tetra_path = ROOT / "scenarios" / "tetra3d.toml"
    square, tetra = load_scenario(square_path), load_scenario(tetra_path)
    paths = {paper.name: paper_path, big.name: big_path, square.name: square_path,
             tetra.name: tetra_path}
    threads = os.environ["OPENBLAS_NUM_THREADS"]
    print(f"# driftswarm sweep bench on {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, OPENBLAS_NUM_THREADS={threads}; "
          f"{time.strftime('%Y-%m-%d %H:%M')}, load average {os.getloadavg()[0]:.1f}")
    extra = "" if args.workers is None else f" --workers {args.workers}"
    print(f"# rerun: python -m bench.sweep_rate --draws {args.draws} --repeats {args.repeats}{extra}\n")
    print("| scenario | R (rad) | draws | in this process, 1 thread: draws/s, median (best) "
          "| per CPU second | `driftswarm sweep`: workers, draws/s | per CPU second | whole "
          "command (s) | P(unstable) | decided by certificate / exact test / dense spectrum "
          "| dense spectrum only: draws/s, per CPU second | load average | target |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    small = max(1000, args.draws // 10)
    rows = ((paper, 0.2, args.draws, ">= 20,000"), (paper, 2.0, args.draws, ">= 20,000"),
            (big, 0.2, small, ">= 1,000"), (big, 2.0, small, ">= 1,000"),
            # the costly case on a sweep's usual size (a map's cell, --check's source):
            # at 2,000 draws the workers' start-up is a third of the command's time
            (big, 1.7, max(small, args.draws // 2), ">= 1,000"),
            # moving: κ_critical of every draw
            (square, 0.5, max(500, args.draws // 20), "-"),
            (tetra, 0.5, max(500, args.draws // 20), "-"))
    for scen, r, count, target in rows:
        load0 = os.getloadavg()[0]
        rates, cpu_rates, p_un, share = timed(scen, count, r, args.repeats)
        cli, cli_wall = command(paths[scen.name], count, r, args.repeats, args.workers)
        assert abs(cli["p_unstable"] - p_un) < 1e-12, "the command drew other draws"
        ref = ""
        if r >= 1.0:
            wall, cpu = dense_reference(scen, min(count, 100 if scen.n > 50 else 4000), r)
            ref = f"{wall:,.0f}, {cpu:,.0f}"
        print(f"| {scen.name} (n = {scen.n}) | {r:g} | {count} | {statistics.median(rates):,.0f} "
              f"({max(rates):,.0f}) | {statistics.median(cpu_rates):,.0f} | {cli['workers']}, "
              f"{cli['draws_per_s']:,.0f} | {cli['draws_per_cpu_s']:,.0f} | {cli_wall:.2f} | "
              f"{p_un:.3f} | {share[BASIS_CERTIFICATE]:.0%} / {share[BASIS_CAYLEY]:.0%} / "
              f"{share[BASIS_SPECTRUM]:.1%} | {ref} | {load0:.1f} to {os.getloadavg()[0]:.1f} "
              f"| {target} |", flush=True)
    for scen in (paper, big):
        wall, cpu = odeint_one_draw(scen)
        print(f"\none draw by odeint, {scen.name} (n = {scen.n}), 100 s simulated: "
              f"{wall * 1e3:.1f} ms ({1 / wall:,.1f} draws/s; {cpu * 1e3:.1f} ms of CPU)")


if __name__ == "__main__":
    main()
