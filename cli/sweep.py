"""``driftswarm sweep SCENARIO``: how robust a formation is to sensors drawn at random.

The summary gives ``P(unstable)`` with its 95 % Wilson interval and the p05/p50/p95 of
the drift speed and shape error over the stable draws
(:mod:`driftswarm.analysis.robustness_map`); ``--map`` does the same over a grid of
(S, R) and draws the two heat maps; ``--check K`` runs K of the draws as real
distributed lockstep runs. ``--workers`` bounds the worker processes
(:mod:`driftswarm.analysis.sweep_workers`); results do not depend on it.

A scenario with bodies (:mod:`driftswarm.analysis.body_maps`) is swept the same way,
its bodies with the drawn sensors: velocity-tracking bodies at one shared inner-loop
gain (``--gain``, default the scenario's), unicycles with their heading biases drawn
``U[-B, B]`` (``--heading-bias-spread B``, default the scenario's own); ``--map`` then
spans any two of ``S``, ``R``, ``gain`` and ``B``: ``--map "gain=0.01,0.1,1 x R=0.1,0.5"``.
"""


from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from driftswarm.analysis.body_maps import (
    body_map_figure,
    body_model,
    body_text,
    check_value,
    parse_body_map,
    start_point,
    sweep_bodies,
    sweep_body_map,
)
from driftswarm.analysis.robustness_map import (
    SweepSummary,
    check_runs,
    check_spreads,
    map_figure,
    parse_map,
    run_draws,
    summarize_draws,
    sweep_map,
    text_summary,
)
from driftswarm.analysis.sweep_workers import (
    PARALLEL_MIN_SECONDS,
    SchedulerError,
    default_workers,
    sweep_workers,
    unit_size,
)
from driftswarm.runtime.helptext import HelpFormatter, description
from driftswarm.runtime.proc import interrupt_on_sigint
from driftswarm.schema.scenario import Scenario, ScenarioError, load_scenario
from driftswarm.theory.model import build_model, check_scenario
from driftswarm.theory.robustness import (
    BatchModel,
)


def build_parser() -> argparse.ArgumentParser:
    """The options of ``driftswarm sweep``."""
    ap = argparse.ArgumentParser(prog="driftswarm sweep", formatter_class=HelpFormatter,
                                 description=description(__doc__))
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--draws", type=int, default=1000, help="draws (per grid cell with --map)")
    ap.add_argument("--scale-spread", type=float, default=0.1, metavar="S",
                    help="a_i uniform in [1-S, 1+S] (default 0.1)")
    ap.add_argument("--rotation-spread", type=float, default=0.2, metavar="R",
                    help="r_i uniform in [-R, R] radians (default 0.2)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random draws")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--out", help="directory for sweep.json (and sweep.png with --map)")
    ap.add_argument("--map", metavar="S1,S2,... x R1,R2,...",
                    help="sweep a grid of (S, R) and draw the heat maps; with bodies, "
                    "name any two dimensions of S, R, gain, B: 'gain=0.1,1 x R=0.1,0.5'")
    ap.add_argument("--gain", type=float, default=None, metavar="K",
                    help="velocity-tracking bodies: the shared inner-loop gain, 1/s "
                    "(default: the scenario's)")
    ap.add_argument("--heading-bias-spread", type=float, default=None, metavar="B",
                    help="unicycles: heading biases b_i uniform in [-B, B] radians per draw "
                    "(default: the scenario's own)")
    ap.add_argument("--check", type=int, default=0, metavar="K",
                    help="run K draws (of one point, with their bodies) as real distributed "
                    "lockstep runs")
    ap.add_argument("--workers", type=int, default=None, metavar="N",
                    help="at most N processes evaluate the draws, each with single-threaded "
                    "BLAS, started once the work left would take over "
                    f"{PARALLEL_MIN_SECONDS:g} s in one (default: the cores available, "
                    "started only while a core is idle; 1: all in this process); the "
                    "results do not depend on it")
    ap.add_argument("--scheduler", metavar="ADDRESS",
                    help="send the draws' units to this Dask distributed scheduler (e.g. "
                    "tcp://10.0.0.5:8786; needs pip install 'driftswarm[dask]'); the same "
                    "seed gives the same results as here")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="progress bar (default: when stderr is a terminal)")
    return ap


def main(argv: list[str]) -> int:
    """``driftswarm sweep SCENARIO --draws N [...]``."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.draws < 1:
        ap.error("--draws must be >= 1")
    if args.check < 0:
        ap.error("--check must be >= 0")
    if args.check and args.map:
        ap.error("--check runs draws of one point; it does not combine with --map")
    if args.workers is not None and args.workers < 1:
        ap.error("--workers must be >= 1")
    workers = default_workers() if args.workers is None else args.workers
    # Ctrl-C is KeyboardInterrupt even when this process was started with SIGINT ignored
    # (a background job of a shell script, nohup ... &: Python then keeps the ignore, and
    # the sweep could not be interrupted), as every role's entry point does
    interrupt_on_sigint(even_if_ignored=True)
    try:
        check_spreads([args.scale_spread], [args.rotation_spread])
    except ValueError as exc:
        ap.error(str(exc))
    scen = check_scenario(load_scenario(args.scenario))
    if scen.has_bodies:
        return _bodies(ap, args, scen, workers)
    if args.gain is not None or args.heading_bias_spread is not None:
        ap.error("--gain and --heading-bias-spread need a scenario with bodies "
                 "([bodies], docs/bodies.md)")
    try:
        grid = parse_map(args.map) if args.map else None
    except ValueError as exc:
        ap.error(str(exc))
    try:
        bm = BatchModel(build_model(scen))
    except ValueError as exc:
        raise ScenarioError(scen.path, "agents", f"too large for a sweep: {exc}") from None
    if grid is not None:
        ran_map = _on_workers(args, bm, workers, len(grid[0]) * len(grid[1]), lambda bar, procs:
                              sweep_map(scen, bm, grid[0], grid[1], args.draws, args.seed, bar,
                                        procs))
        if ran_map is None:
            return 2
        maps = ran_map[0]
        doc: dict[str, Any] = {"scenario": scen.name, "grid": [c.to_json() for c in maps],
                               "scale_spreads": grid[0], "rotation_spreads": grid[1]}
        return _report(args, doc, lambda: "\n\n".join(text_summary(scen, c) for c in maps),
                       lambda png: map_figure(scen, grid[0], grid[1], maps, png))
    ran = _on_workers(args, bm, workers, 1, lambda bar, procs: run_draws(
        bm, scen.n, scen.dim, args.draws, args.scale_spread, args.rotation_spread, args.seed,
        bar, procs))
    if ran is None:
        return 2
    (draws, res, wall, cpu), used = ran
    summ = summarize_draws(scen, res, args.scale_spread, args.rotation_spread, args.seed, wall,
                           cpu, used)
    if args.check:
        summ = SweepSummary(**{**vars(summ), "check": check_runs(scen, draws, res, args.check)})
    return _report(args, summ.to_json(), lambda: text_summary(scen, summ))


T = TypeVar("T")


def _on_workers(args: argparse.Namespace, bm: Any, workers: int, cells: int,
                work: Callable[[Any, Any], T]) -> tuple[T, int] | None:
    """``work(bar, procs)`` on the sweep's workers (``procs`` None: in this process), with a
    progress bar over ``args.draws`` draws in each of ``cells`` cells: (its result, the
    processes used), or None after a scheduler error (said in one line)."""
    units = cells * math.ceil(args.draws / unit_size(bm))
    bar = _progress(args.progress, args.draws * cells)
    try:
        with sweep_workers(bm, workers, units, wait_idle=args.workers is None,
                           scheduler=args.scheduler) as procs:
            return work(bar, procs), 1 if procs is None else procs.used
    except SchedulerError as exc:
        print(f"driftswarm sweep: error: {exc}", file=sys.stderr)
        return None
    finally:
        if bar is not None:
            bar.close()


def _report(args: argparse.Namespace, doc: dict[str, Any], text: Callable[[], str],
            figure: Callable[[Path], None] | None = None) -> int:
    """Print the result (``doc`` with ``--json``, else ``text()``); write ``sweep.json`` to
    ``--out``, and for a map also ``sweep.png`` (``figure``), to ``--out`` or here."""
    out = Path(args.out or ".") if figure is not None or args.out else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(doc, indent=1))
        if figure is not None:
            figure(out / "sweep.png")
    print(json.dumps(doc) if args.json else text())
    if out is not None and figure is not None:
        print(f"driftswarm sweep: wrote {out / 'sweep.json'} and {out / 'sweep.png'}",
              file=sys.stderr)
    return 0


def _bodies(ap: argparse.ArgumentParser, args: argparse.Namespace, scen: Scenario,
            workers: int) -> int:
    """``sweep`` of a scenario with bodies: one point, or a map over two of S, R, gain, B
    (:mod:`driftswarm.analysis.body_maps`), through the same workers."""
    bm = body_model(scen)
    try:
        for name, value in (("gain", args.gain), ("B", args.heading_bias_spread)):
            if value is not None:
                check_value(name, [value])
        start = start_point(scen, bm, args.scale_spread, args.rotation_spread, args.gain,
                            args.heading_bias_spread)
        grid = parse_body_map(args.map) if args.map else None
        if grid is not None:
            bad = {"unicycle": {"gain"}, "velocity_tracking": {"B"}}.get(bm.kind, set())
            used = bad & {grid[0], grid[2]}
            if used:
                ap.error(f"--map dimension {used.pop()} does not apply to {bm.kind} bodies")
    except ValueError as exc:
        ap.error(str(exc))
    if grid is not None:
        ran_map = _on_workers(args, bm, workers, len(grid[1]) * len(grid[3]), lambda bar, procs:
                              sweep_body_map(scen, bm, start, grid[0], grid[1], grid[2],
                                             grid[3], args.draws, args.seed, bar, procs))
        if ran_map is None:
            return 2
        bmap = ran_map[0]
        return _report(args, bmap.to_json(),
                       lambda: "\n\n".join(body_text(scen, c) for c in bmap.cells),
                       lambda png: body_map_figure(bmap, png))
    ran = _on_workers(args, bm, workers, 1, lambda bar, procs:
                      sweep_bodies(scen, bm, start, args.draws, args.seed, bar, procs,
                                   args.check))
    if ran is None:
        return 2
    one = ran[0]
    return _report(args, one.to_json(), lambda: body_text(scen, one))


def _progress(enabled: bool | None, total: int) -> Any:
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="draw", file=sys.stderr, dynamic_ncols=True, desc="sweep")
