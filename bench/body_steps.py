"""Benchmark: one world step of n bodies, by model, at n = 100 and 10,000.

Times the world's vectorised step (:class:`driftswarm.world.dynamics.BodyDynamics`) of
unicycles and velocity-tracking bodies beside the integrators' forward Euler step (what
the world runs without bodies), and the agents' batched offset-point mapping
(:func:`driftswarm.theory.body_law.unicycle_inputs`), on random states and commands.
Prints the median of ``--reps`` steps (after a warm-up) per model, and per body.

Run: ``python -m bench.body_steps [--sizes 100 10000] [--reps 200]``
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable

import numpy as np

from driftswarm.schema.bodies import BodySpec
from driftswarm.theory.body_law import unicycle_inputs
from driftswarm.world.dynamics import BodyDynamics, euler_single_integrator


def median_seconds(step: Callable[[], object], reps: int) -> float:
    """Median wall seconds of ``step()`` over ``reps`` calls, after ``reps // 10 + 1``
    warm-up calls."""
    for _ in range(reps // 10 + 1):
        step()
    times = np.empty(reps)
    for k in range(reps):
        t0 = time.perf_counter()
        step()
        times[k] = time.perf_counter() - t0
    return float(np.median(times))


def step_times(n: int, reps: int, seed: int = 0) -> dict[str, float]:
    """Median seconds of one step of ``n`` bodies of each kind (module docstring):
    ``integrator``, ``unicycle``, ``unicycle_limited``, ``velocity_tracking``,
    ``velocity_tracking_limited`` and ``unicycle_inputs`` (the agents' mapping)."""
    rng = np.random.default_rng(seed)
    m, dt = 2, 0.02
    p = rng.normal(0.0, 10.0, (n, m))
    u = rng.normal(0.0, 1.0, (n, m))
    kinds = {
        "unicycle": BodySpec("unicycle", offset=0.5),
        "unicycle_limited": BodySpec("unicycle", offset=0.5, max_speed=0.5, max_turn_rate=0.5),
        "velocity_tracking": BodySpec("velocity_tracking", gain=4.0),
        "velocity_tracking_limited": BodySpec("velocity_tracking", gain=4.0, max_accel=1.0),
    }
    out = {"integrator": median_seconds(lambda: euler_single_integrator(p, u, dt), reps)}
    for name, spec in kinds.items():
        dyn = BodyDynamics([spec] * n, m)
        out[name] = median_seconds(lambda dyn=dyn: dyn(p, u, dt), reps)  # type: ignore[misc]
    est = rng.uniform(-np.pi, np.pi, n)
    off = np.full(n, 0.5)
    out["unicycle_inputs"] = median_seconds(lambda: unicycle_inputs(u, est, off), reps)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 10_000])
    ap.add_argument("--reps", type=int, default=200)
    args = ap.parse_args()
    table = {n: step_times(n, args.reps) for n in args.sizes}
    print(f"# one world step by body model on {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, numpy {np.__version__}; median of "
          f"{args.reps} steps")
    print(f"# rerun: python -m bench.body_steps --sizes {' '.join(map(str, args.sizes))} "
          f"--reps {args.reps}")
    head = " | ".join(f"n = {n:,}: µs per step (ns per body)" for n in args.sizes)
    print(f"| step | {head} |")
    print("|---|" + "---|" * len(args.sizes))
    for name in table[args.sizes[0]]:
        cells = " | ".join(f"{table[n][name] * 1e6:,.1f} ({table[n][name] * 1e9 / n:,.1f})"
                           for n in args.sizes)
        print(f"| {name} | {cells} |")


if __name__ == "__main__":
    main()
