"""The ``driftswarm`` command: thin dispatch to each role's entry point.

Every sub-command parses its arguments, builds its config and calls the role's
``run(config, ...)``. A bad scenario exits with code 2 and one line naming the file,
the field and the fix, never a traceback.
"""

from __future__ import annotations

import os
import sys

SINGLE_THREAD_COMMANDS = ("run", "world", "agent", "viz", "sweep")
"""Commands whose BLAS runs single-threaded: agents and viewers do small-vector algebra,
the world one prediction at start-up (of a scenario small enough to run as processes),
and ``run`` passes the setting on to the processes it starts; ``sweep`` multiplies and
inverts stacks of matrices of at most a few hundred rows. OpenBLAS reads it when numpy
loads, so it is set before any import below; a value the user set wins (why, measured:
docs, benchmarks)."""
if len(sys.argv) > 1 and sys.argv[1] in SINGLE_THREAD_COMMANDS:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import importlib  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402

from driftswarm.schema.scenario import ScenarioError  # noqa: E402

EXIT_USAGE = 2

COMMANDS: dict[str, tuple[str, str]] = {
    "predict": ("driftswarm.cli.roles:predict", "what the theory says about a scenario"),
    "run": ("driftswarm.deploy.launch:main",
            "launch and supervise a world and one process per agent"),
    "world": ("driftswarm.cli.roles:world", "run the world process by hand"),
    "agent": ("driftswarm.cli.roles:agent", "run agent process(es) by hand"),
    "analyze": ("driftswarm.analysis.analyze:main", "compare a recorded run with the prediction"),
    "viz": ("driftswarm.viz.view:main_viz", "live rerun view of a running swarm (its own process)"),
    "view": ("driftswarm.viz.view:main_view", "replay a recorded run into the rerun view"),
    "sweep": ("driftswarm.cli.sweep:main",
              "Monte-Carlo robustness: random sensors, P(unstable), drift, maps"),
    "report": ("driftswarm.analysis.report:main",
               "PNG after the paper's Figure 3 and a Markdown summary"),
    "inject": ("driftswarm.deploy.inject:main", "inject a fault into a running agent (acknowledged)"),
    "router": ("driftswarm.deploy.router:main", "a Zenoh router for one host of a deployment"),
    "restarter": ("driftswarm.deploy.restarter:main",
                  "restarts one host's crashed agents in a deployed run"),
    "deploy": ("driftswarm.deploy.bundle:main",
               "one bundle per host: router config, ACL, credentials, certificates, start.sh"),
    "delay-proxy": ("driftswarm.deploy.delay:main",
                    "a TCP relay that adds a fixed delay each way (a slow link)"),
    "export": ("driftswarm.analysis.export:main",
               "a recorded run as tables: csv, parquet or npz"),
}
"""Sub-command → (``module:function`` of its entry point, help line). Each entry point
takes the sub-command's arguments and returns the exit code; its module is imported only
when the sub-command runs."""


def entry_point(name: str) -> Callable[[list[str]], int]:
    """The entry point of sub-command ``name``."""
    module, func = COMMANDS[name][0].split(":")
    fn: Callable[[list[str]], int] = getattr(importlib.import_module(module), func)
    return fn


def usage() -> str:
    lines = ["usage: driftswarm COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<12} {helptext}" for name, (_, helptext) in COMMANDS.items()]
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
    try:
        code = int(entry_point(args[0])(args[1:]))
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
frames aborts the whole process ("FATAL: exception not rethrown", exit -6). These
commands have closed their sessions, recordings and files when they return, so skipping
finalization loses nothing and leaves no exit-time race. The viewer is not among them: rerun flushes at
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
