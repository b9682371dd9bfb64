"""Figures of the bodies' robustness maps (:func:`driftswarm.theory.bodies.gain_map`).

``python -m driftswarm.analysis.body_maps SCENARIO OUT.png [--draws D] [--seed S]``
draws the probability that velocity-tracking bodies are unstable over the shared
inner-loop gain × the sensors' misalignment spread, with the gain 95 % of the draws need.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from driftswarm.schema.scenario import ScenarioError, load_scenario
from driftswarm.theory.bodies import GainMap, gain_map
from driftswarm.theory.model import build_model


def gain_map_figure(gm: GainMap, path: Path, title: str) -> None:
    """Write the map as a PNG: P(unstable) in colour (log gain axis), the 95 % gain as a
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
