"""The bodies' robustness map as a command (:func:`driftswarm.theory.body_loops.gain_map`,
drawn by :func:`driftswarm.analysis.robustness_map.gain_map_figure`).

``python -m driftswarm.analysis.body_maps SCENARIO OUT.png [--draws D] [--seed S]``
draws the probability that velocity-tracking bodies are unstable over the shared
inner-loop gain × the sensors' misalignment spread, with the gain 95 % of the draws need.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from driftswarm.analysis.robustness_map import gain_map_figure
from driftswarm.schema.scenario import ScenarioError, load_scenario
from driftswarm.theory.body_loops import gain_map
from driftswarm.theory.model import build_model


def main(argv: list[str] | None = None) -> int:
    """The command line (module docstring); exit 2 with one line on a bad scenario."""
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
