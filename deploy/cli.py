"""The ``driftswarm`` command: thin dispatch to each role's entry point.

Every sub-command parses its arguments, builds its config and calls the role's
``run(config, ...)``. A bad scenario exits with code 2 and one line naming the file,
the field and the fix, never a traceback.
"""

from __future__ import annotations

import os
import sys

RUNTIME_COMMANDS = ("run", "world", "agent", "viz")
"""Commands whose BLAS runs single-threaded: agents and viewers do small-vector algebra,
the world one prediction at start-up (of a scenario small enough to run as processes),
and ``run`` passes the setting on to the processes it starts. OpenBLAS reads it when
numpy loads, so it is set before any import below; a value the user set wins. Measured:
a 2-core machine spent 0.25 s of CPU per agent process starting BLAS threads."""
if len(sys.argv) > 1 and sys.argv[1] in RUNTIME_COMMANDS:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402
from pathlib import Path  # noqa: E402

from schema.scenario import ScenarioError, load_scenario  # noqa: E402

EXIT_USAGE = 2


def cmd_predict(argv: Sequence[str]) -> int:
    """``driftswarm predict SCENARIO [--json]``."""
    ap = argparse.ArgumentParser(prog="driftswarm predict",
                                 description="what the theory says about a scenario")
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    from analysis.predict import predict, summary

    pred = predict(load_scenario(args.scenario))
    print(json.dumps(pred) if args.json else summary(pred))
    return 0


def cmd_run(argv: Sequence[str]) -> int:
    """``driftswarm run SCENARIO [--mode ...] [--speed X] [--out DIR]``."""
    from deploy.bus import BusOptions
    from deploy.launch import LaunchConfig, add_run_args, run

    ap = argparse.ArgumentParser(prog="driftswarm run",
                                 description="launch a world and one process per agent")
    add_run_args(ap)
    args = ap.parse_args(argv)
    if args.speed <= 0:
        ap.error("--speed must be > 0")
    if args.agents_per_process < 1:
        ap.error("--agents-per-process must be >= 1")
    scen = load_scenario(args.scenario)
    bus = None
    if args.connect or args.zenoh_config:
        bus = BusOptions(connect=tuple(args.connect), config_file=args.zenoh_config)
    return run(LaunchConfig(scenario=scen, mode=args.mode, speed=args.speed,
                            out_root=Path(args.out), run_id=args.run_id, bus=bus,
                            duration=args.duration, progress=args.progress, viz=args.viz,
                            rrd=args.rrd, agent_views=args.agent_views,
                            agents_per_process=args.agents_per_process))


def cmd_world(argv: Sequence[str]) -> int:
    from world.node import main

    return main(list(argv))


def cmd_agent(argv: Sequence[str]) -> int:
    from agents.node import main

    return main(list(argv))


def cmd_analyze(argv: Sequence[str]) -> int:
    from analysis.analyze import main

    return main(list(argv))


def cmd_viz(argv: Sequence[str]) -> int:
    from analysis.view import main_viz

    return main_viz(list(argv))


def cmd_view(argv: Sequence[str]) -> int:
    from analysis.view import main_view

    return main_view(list(argv))


def cmd_report(argv: Sequence[str]) -> int:
    from analysis.report import main

    return main(list(argv))


def cmd_inject(argv: Sequence[str]) -> int:
    from deploy.inject import main

    return main(list(argv))


COMMANDS: dict[str, tuple[Callable[[Sequence[str]], int], str]] = {
    "predict": (cmd_predict, "what the theory says about a scenario"),
    "run": (cmd_run, "launch and supervise a world and one process per agent"),
    "world": (cmd_world, "run the world process by hand"),
    "agent": (cmd_agent, "run agent process(es) by hand"),
    "analyze": (cmd_analyze, "compare a recorded run with the prediction"),
    "viz": (cmd_viz, "live rerun view of a running swarm (its own process)"),
    "view": (cmd_view, "replay a recorded run into the rerun view"),
    "report": (cmd_report, "PNG after the paper's Figure 3 and a Markdown summary"),
    "inject": (cmd_inject, "inject a fault into a running agent (acknowledged)"),
}


def usage() -> str:
    lines = ["usage: driftswarm COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<9} {helptext}" for name, (_, helptext) in COMMANDS.items()]
    lines += ["", "driftswarm COMMAND --help for a command's options"]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``driftswarm`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help"):
        print(usage())
        return 0 if args else EXIT_USAGE
    if args[0] not in COMMANDS:
        print(f"driftswarm: error: unknown command {args[0]!r}\n{usage()}", file=sys.stderr)
        return EXIT_USAGE
    func = COMMANDS[args[0]][0]
    try:
        code = int(func(args[1:]))
    except ScenarioError as exc:
        print(f"driftswarm: error: {exc}", file=sys.stderr)
        code = EXIT_USAGE
    except KeyboardInterrupt:
        code = 130
    if argv is None and args[0] in ENDS_WITHOUT_FINALIZATION:
        _exit_now(code)
    return code


ENDS_WITHOUT_FINALIZATION = ("run", "world", "agent")
"""Processes that end with ``os._exit`` once everything they opened is closed.

Zenoh's native threads may still call into Python while the interpreter finalizes;
CPython then ends such a thread with ``pthread_exit``, and that unwinding through Rust
frames aborts the whole process ("FATAL: exception not rethrown", exit -6: seen at the
end of ``driftswarm run`` in two test runs of many). These commands have closed their
sessions, recordings and files when they return, so skipping finalization loses
nothing and leaves no exit-time race. The viewer is not among them: rerun flushes at
interpreter exit."""


def _exit_now(code: int) -> None:
    import logging

    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
