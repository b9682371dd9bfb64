"""Benchmark of ``driftswarm sweep``: random-sensor draws per second, stability included.

Rows for the paper's tree (n = 9) and a 100-agent grid tree, with misalignments inside
the cone certificate (R = 0.2 rad: no eigenvalue computation needed) and beyond it
(R = 2 rad: every draw's spectrum is computed), and, measured in the same run, one draw
integrated by ``scipy.integrate.odeint`` until it has settled, for scale.

Run: ``python -m bench.sweep [--draws 20000]``
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.integrate import odeint

from bench.runtime import grid_tree
from driftswarm.schema.scenario import Scenario, load_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.sweep import BatchModel, draw_sensors

ROOT = Path(__file__).resolve().parents[1]


def draws_per_s(scen: Scenario, count: int, rotation_spread: float) -> tuple[float, float]:
    """(draws/s, P(unstable)) of ``count`` draws at S = 0.1 and the given R."""
    bm = BatchModel(build_model(scen))
    draws = draw_sensors(scen.n, scen.dim, count, 0.1, rotation_spread,
                         np.random.default_rng(0))
    t0 = time.perf_counter()
    stable = np.concatenate([bm.evaluate(draws[lo:lo + 2000]).stable
                             for lo in range(0, count, 2000)])
    return count / (time.perf_counter() - t0), float(1.0 - stable.mean())


def odeint_one_draw(scen: Scenario, horizon: float = 100.0) -> float:
    """Wall seconds for odeint to integrate one draw's closed loop over ``horizon``."""
    model = build_model(scen)
    system = model.system()
    a, c = system.a.toarray(), system.c
    t = np.linspace(0.0, horizon, 1001)
    t0 = time.perf_counter()
    odeint(lambda p, _t: -a @ p + c, scen.initial_positions().reshape(-1), t)
    return time.perf_counter() - t0


def main() -> None:
    """Print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--draws", type=int, default=20000)
    args = ap.parse_args()
    paper = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    with tempfile.TemporaryDirectory() as d:
        grid_tree(Path(d) / "g100.toml", 100)
        big = load_scenario(Path(d) / "g100.toml")
    print(f"# driftswarm sweep bench on {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}; {time.strftime('%Y-%m-%d')}")
    print(f"# rerun: python -m bench.sweep --draws {args.draws}\n")
    print("| scenario | R (rad) | draws | draws/s | P(unstable) | target |")
    print("|---|---|---|---|---|---|")
    rows = ((paper, 0.2, args.draws, ">= 20,000"), (paper, 2.0, args.draws, ""),
            (big, 0.2, max(1000, args.draws // 10), ">= 1,000"), (big, 2.0, 200, ""))
    for scen, r, count, target in rows:
        rate, p_un = draws_per_s(scen, count, r)
        print(f"| {scen.name} (n = {scen.n}) | {r:g} | {count} | {rate:,.0f} | {p_un:.3f} | "
              f"{target} |", flush=True)
    for scen in (paper, big):
        wall = odeint_one_draw(scen)
        print(f"\none draw by odeint, {scen.name} (n = {scen.n}), 100 s simulated: "
              f"{wall * 1e3:.1f} ms ({1 / wall:,.1f} draws/s)")


if __name__ == "__main__":
    main()
