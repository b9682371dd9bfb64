"""``driftswarm new KIND ...``: write a scenario to start from.

Kinds: ``tree N``, ``grid ROWS COLS``, ``path N``, ``cycle N``, ``graph N EXTRA`` (a
random tree plus EXTRA edges). Options add mismatched sensors, a maneuver, faults and
``[run]`` settings. The text comes from the one generator,
:func:`driftswarm.schema.formations.to_toml`, and is loaded back with the scenario's own
validation before it is written: what ``new`` writes, ``run`` and ``predict`` accept (a
bad option is one line naming it, and exit 2).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from dataclasses import replace
from pathlib import Path
from typing import Any

from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.schema import formations as fm
from driftswarm.schema.scenario import ScenarioError, parse_scenario

KINDS = ("tree", "grid", "path", "cycle", "graph")
SIZES = {"tree": ("N",), "grid": ("ROWS", "COLS"), "path": ("N",), "cycle": ("N",),
         "graph": ("N", "EXTRA")}
"""The sizes each kind takes, in order."""


def formation(kind: str, sizes: list[int], *, seed: int, attach: fm.Attach,
              spacing: float) -> fm.Formation:
    """The formation of ``kind`` with ``sizes`` (see :data:`SIZES`)."""
    if kind == "tree":
        return fm.tree(sizes[0], seed=seed, attach=attach, spacing=spacing)
    if kind == "grid":
        return fm.grid(sizes[0], sizes[1], spacing=spacing)
    if kind == "path":
        return fm.path(sizes[0], spacing=spacing)
    if kind == "cycle":
        return fm.cycle(sizes[0], spacing=spacing)
    return fm.random_graph(sizes[0], extra_edges=sizes[1], seed=seed, spacing=spacing)


def _fault(text: str) -> dict[str, Any]:
    """``--fault 'agent=2 kind="scale" at=5 value=0.9'``: TOML key = value pairs."""
    try:
        return dict(tomllib.loads("\n".join(text.split())))
    except tomllib.TOMLDecodeError as exc:
        raise argparse.ArgumentTypeError(
            f"{text!r}: write key=value pairs in TOML, e.g. 'agent=2 kind=\"scale\" at=5 "
            f"value=0.9' ({exc})") from exc


def _vector(text: str) -> list[float]:
    try:
        return [float(x) for x in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: write components as 1.0,0.5") from exc


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="driftswarm new", formatter_class=HelpFormatter,
        description="Write a scenario to start from: a formation of agents on reference "
                    "positions 'spacing' apart with its sensing graph, optionally with "
                    "mismatched sensors, a maneuver and faults. Sizes by kind: tree N, "
                    "grid ROWS COLS, path N, cycle N, graph N EXTRA (a random tree plus "
                    "EXTRA edges). The file is checked by the scenario's own rules before "
                    "it is written.",
        epilog="example: driftswarm new tree 9 --sensors --maneuver 1,0 -o tree9.toml")
    ap.add_argument("kind", choices=KINDS, help="the formation's graph")
    ap.add_argument("sizes", type=int, nargs="+", metavar="SIZE",
                    help="agents (tree, path, cycle), ROWS COLS (grid), N EXTRA (graph)")
    ap.add_argument("-o", "--out", metavar="FILE", help="write here (default: stdout)")
    ap.add_argument("--force", action="store_true", help="replace FILE if it exists")
    ap.add_argument("--name", help="the scenario's name (default: the kind and size)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the random graph (tree, graph) and the sensors")
    ap.add_argument("--attach", choices=("random", "comb", "window"), default="random",
                    help="tree: how agent i picks its parent among agents 0..i-1: random; "
                         "comb (the grid's comb: neighbours within a row); window (among "
                         "the last three rows)")
    ap.add_argument("--spacing", type=float, default=10.0,
                    help="distance between neighbouring reference positions (units)")
    ap.add_argument("--sensors", action="store_true",
                    help="mismatched sensors: each agent's scale and rotation drawn "
                         "uniformly within --scale-spread and --rotation-spread")
    ap.add_argument("--scale-spread", type=float, default=0.05,
                    help="with --sensors: scale factors in [1 - s, 1 + s]")
    ap.add_argument("--rotation-spread", type=float, default=0.1,
                    help="with --sensors: rotations in [-r, r] (rad)")
    ap.add_argument("--maneuver", type=_vector, metavar="VX,VY",
                    help="desired velocity v* (units/s, one component per dimension)")
    ap.add_argument("--kappa", type=float, help="with --maneuver: the maneuver gain kappa")
    ap.add_argument("--fault", type=_fault, action="append", default=[], metavar="'K=V ...'",
                    help="a [[faults]] entry as TOML pairs, e.g. 'agent=2 kind=\"crash\" "
                         "at=5' (repeatable)")
    ap.add_argument("--duration", type=float, help="run.duration: simulated seconds")
    ap.add_argument("--dt", type=float, help="run.dt: integration step (s)")
    ap.add_argument("--run-seed", type=int, help="run.seed: seed of the initial positions")
    return ap


def main(argv: list[str]) -> int:
    """``driftswarm new KIND SIZE... [options]``."""
    prog = "driftswarm new"
    ap = build_parser()
    args = ap.parse_args(argv)
    want = SIZES[args.kind]
    if len(args.sizes) != len(want):
        ap.error(f"{args.kind} takes {' '.join(want)}, got {len(args.sizes)} size(s)")
    if args.kappa is not None and args.maneuver is None:
        ap.error("--kappa needs --maneuver")
    try:
        f = formation(args.kind, args.sizes, seed=args.seed, attach=args.attach,
                      spacing=args.spacing)
    except ValueError as exc:
        ap.error(str(exc))
    if args.sensors:
        f = fm.with_mismatched_sensors(f, seed=args.seed, scale_spread=args.scale_spread,
                                       rotation_spread=args.rotation_spread)
    if args.name:
        f = replace(f, name=args.name)
    run = {k: v for k, v in (("duration", args.duration), ("dt", args.dt),
                             ("seed", args.run_seed)) if v is not None}
    maneuver = None
    if args.maneuver is not None:
        maneuver = {"velocity": args.maneuver}
        if args.kappa is not None:
            maneuver["kappa"] = args.kappa
    text = fm.to_toml(f, run=run, maneuver=maneuver, faults=args.fault)
    where = args.out or "<driftswarm new>"
    try:
        parse_scenario(text, where)
    except ScenarioError as exc:  # an option out of the scenario's bounds
        print(f"{prog}: error: {exc.field}: {exc.message}", file=sys.stderr)
        return 2
    if args.out is None:
        sys.stdout.write(text)
        return 0
    out = Path(args.out)
    if out.exists() and not args.force:
        print(f"{prog}: error: {out} exists (--force replaces it)", file=sys.stderr)
        return 2
    out.write_text(text)
    print(f"{prog}: wrote {out} ({f.n} agents, {len(f.edges)} edges); next: driftswarm "
          f"predict {out}", file=sys.stderr)
    return 0
