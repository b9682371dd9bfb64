"""``driftswarm analyze``, ``report`` and ``export``: a recorded run, read back.

Each takes a run directory; one that is not a run (no ``run.mcap``) is one line, "not a
run directory (no meta.json / run.mcap)", and exit 2. Steps that take more than a moment
(reading a long recording, drawing, writing) say so on stderr as they start.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.runtime.proc import say
from driftswarm.runtime.run_data import NotARunError, RunData, load_run, run_dir_of


def _load(prog: str, run: str) -> RunData | None:
    """The run at ``run``, said as it is read; None (after one line) if it is not one."""
    try:
        run_dir = run_dir_of(run)
    except NotARunError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return None
    say(f"{prog}: reading {run_dir / 'run.mcap'} ...")
    return load_run(run_dir)


def analyze(argv: list[str]) -> int:
    """``driftswarm analyze RUN [--json] [--tolerance X]``."""
    from driftswarm.analysis.analyze import EXIT_MISMATCH, summary
    from driftswarm.analysis.analyze import analyze as analyze_run

    prog = "driftswarm analyze"
    ap = argparse.ArgumentParser(
        prog=prog, formatter_class=HelpFormatter,
        description="What emerged in a recorded run, beside what the theory predicted: the "
                    "drift velocity, the shape and the convergence rate, each with its "
                    "relative error. Exit 0 means the run was analysed; whether the numbers "
                    "agree is encoded in the exit code only with --tolerance.")
    ap.add_argument("run", help="run directory (or its run.mcap)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--tolerance", type=float,
                    help="exit 1 if the relative velocity or shape error exceeds this")
    args = ap.parse_args(argv)
    try:
        run = _load(prog, args.run)
        if run is None:
            return 2
        res = analyze_run(run)
    except (OSError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(res.to_json()) if args.json else summary(res))
    if args.tolerance is not None:
        worst = res.worst_error
        if not math.isfinite(worst) or worst > args.tolerance:
            print(f"{prog}: mismatch: error {worst:.3e} > tolerance {args.tolerance:g}",
                  file=sys.stderr)
            return EXIT_MISMATCH
    return 0


def report(argv: list[str]) -> int:
    """``driftswarm report RUN [--out DIR]``."""
    from driftswarm.analysis.analyze import analyze as analyze_run
    from driftswarm.analysis.report import figure, markdown

    prog = "driftswarm report"
    ap = argparse.ArgumentParser(
        prog=prog, formatter_class=HelpFormatter,
        description="The paper's Figure 3 for a recorded run (report.png: trajectories, "
                    "and the shape and velocity errors on a log scale) and a Markdown "
                    "summary (report.md: the same numbers as analyze --json).")
    ap.add_argument("run", help="run directory")
    ap.add_argument("--out", metavar="DIR",
                    help="directory for report.png and report.md (default: RUN)")
    args = ap.parse_args(argv)
    try:
        run = _load(prog, args.run)
        if run is None:
            return 2
        res = analyze_run(run)
    except (OSError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else run.path
    out.mkdir(parents=True, exist_ok=True)
    say(f"{prog}: drawing {out / 'report.png'} ...")
    figure(run, res, out / "report.png")
    (out / "report.md").write_text(markdown(res, run))
    print(f"{prog}: wrote {out / 'report.png'} and {out / 'report.md'}", file=sys.stderr)
    return 0


def export(argv: list[str]) -> int:
    """``driftswarm export RUN --to FORMAT [--out DIR]``."""
    from driftswarm.analysis.export import FORMATS, ExportError
    from driftswarm.analysis.export import export as export_run

    prog = "driftswarm export"
    ap = argparse.ArgumentParser(
        prog=prog, formatter_class=HelpFormatter,
        description="A recorded run as plain tables or as an MCAP for Foxglove. csv: "
                    "states.csv and events.csv; parquet: states.parquet and events.parquet "
                    "(needs pyarrow: pip install 'driftswarm[data]'); npz: one run.npz with "
                    "the arrays on the states' time base; foxglove: foxglove.mcap with "
                    "Foxglove's own schemas (needs foxglove-sdk: pip install "
                    "'driftswarm[foxglove]'); ros2bag: a ROS 2 bag folder ros2bag/ (MCAP storage, "
                    "CDR: poses, markers, events, /clock; needs rosbags: pip install "
                    "'driftswarm[ros2]'). The states table has one row per state and "
                    "agent (time, tick, agent, position, command, data age); the events "
                    "table one row per event.")
    ap.add_argument("run", help="run directory")
    ap.add_argument("--to", required=True, choices=FORMATS, help="output format")
    ap.add_argument("--out", metavar="DIR", help="directory for the files (default: RUN)")
    ap.add_argument("--every", metavar="K", type=int, default=1,
                    help="foxglove: every K-th state (and the last)")
    args = ap.parse_args(argv)
    if args.every < 1:
        ap.error(f"--every must be >= 1, not {args.every}")
    try:
        run = _load(prog, args.run)
        if run is None:
            return 2
        out = Path(args.out) if args.out else run.path
        say(f"{prog}: writing {args.to} to {out} ...")
        paths = export_run(run, args.to, out, args.every)
    except (OSError, ValueError, ExportError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    print(f"{prog}: wrote {', '.join(str(p) for p in paths)}", file=sys.stderr)
    return 0
