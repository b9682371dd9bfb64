"""Benchmark: ``driftswarm predict`` on a 2D tree of n = 100,000 agents.

Prints a table of what it measured on this machine. Targets: velocity and
shape in under 2 s once the scenario is loaded; the whole command, TOML parsing
included, in under 10 s.

Run: ``python -m bench.scale_predict [--n 100000]``
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from driftswarm.schema.formations import to_toml, tree, with_mismatched_sensors


def write_tree_scenario(path: Path, n: int, seed: int = 0) -> None:
    """A random tree on the grid (each parent within the last three rows) with mildly
    mismatched sensors (±5 %, ±0.17 rad), ids from 0."""
    f = with_mismatched_sensors(tree(n, seed=seed, attach="window"), seed=seed,
                                rotation_spread=0.17)
    path.write_text(to_toml(f, first_id=0))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100_000)
    args = ap.parse_args()
    from driftswarm.schema.scenario import load_scenario
    from driftswarm.theory.predict import build_model, predict
    from driftswarm.theory.steady import steady_state

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "tree.toml"
        write_tree_scenario(path, args.n)
        t0 = time.perf_counter()
        scen = load_scenario(path)
        t_load = time.perf_counter() - t0
        t0 = time.perf_counter()
        model = build_model(scen)
        ss = steady_state(model.system())
        t_steady = time.perf_counter() - t0
        t0 = time.perf_counter()
        pred = predict(scen, model)
        t_predict = time.perf_counter() - t0
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "driftswarm", "predict", str(path), "--json"],
                              capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parents[1])
        t_cmd = time.perf_counter() - t0
        size_mb = path.stat().st_size / 1e6
    rows = [
        ("scenario", f"2D tree, n = {args.n:,}, {size_mb:.1f} MB TOML"),
        ("load + validate TOML", f"{t_load:.2f} s"),
        ("velocity + shape (model + sparse LU)", f"{t_steady:.2f} s   (target < 2 s)"),
        ("full predict() incl. spectrum", f"{t_predict:.2f} s   ({pred.stability_basis})"),
        ("whole `driftswarm predict --json`", f"{t_cmd:.2f} s   (target < 10 s)"),
        ("steady residual max|A p~ - (c - 1 v~)|", f"{ss.residual:.2e}"),
        ("json bytes", f"{len(proc.stdout):,}"),
    ]
    print(f"# predict at scale on {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}")
    print(f"# rerun: python -m bench.scale_predict --n {args.n}")
    w = max(len(r[0]) for r in rows)
    for k, v in rows:
        print(f"| {k:<{w}} | {v} |")


if __name__ == "__main__":
    main()
