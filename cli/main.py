"""The ``driftswarm`` command: thin dispatch to each role's entry point.

Every sub-command parses its arguments, builds its config and calls the role's
``run(config, ...)``. A bad scenario exits with code 2 and one line naming the file,
the field and the fix, never a traceback.
"""

from __future__ import annotations

import os
import signal
import sys

AS_COMMAND = os.path.basename(sys.argv[0]) in ("driftswarm", "__main__.py")
"""Imported by the ``driftswarm`` console script or ``python -m driftswarm`` (not by a
test or a notebook)."""
if AS_COMMAND and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
    # Ctrl-C while the modules load (a second or two, the command's module included): a
    # quiet exit, not a traceback; _dispatch() gives SIGINT to the command
    signal.signal(signal.SIGINT, lambda *_: os._exit(130))

SINGLE_THREAD_COMMANDS = ("run", "world", "agent", "viz", "sweep")
"""Commands whose BLAS runs single-threaded: agents and viewers do small-vector algebra,
the world one prediction at start-up (of a scenario small enough to run as processes),
and ``run`` passes the setting on to the processes it starts; ``sweep`` multiplies and
inverts stacks of matrices of at most a few hundred rows. OpenBLAS reads it when numpy
loads, so it is set before any import below; a value the user set wins (why, measured:
docs, benchmarks)."""
if next((a for a in sys.argv[1:] if not a.startswith("-")), "") in SINGLE_THREAD_COMMANDS:
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, "1")

import importlib  # noqa: E402
from collections.abc import Callable, Sequence  # noqa: E402

from driftswarm.runtime.proc import interrupt_on_sigint  # noqa: E402
from driftswarm.schema.scenario import ScenarioError  # noqa: E402

EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 141
"""Exit code when the reader of stdout went away (``| head``): 128 + SIGPIPE, as a
program killed by SIGPIPE reports it, but without the signal (a child process would
inherit SIGPIPE's default action and die of a closed socket)."""

COMMANDS: dict[str, tuple[str, str]] = {
    "new": ("driftswarm.cli.new:main",
            "write a scenario to start from: tree, grid, path, cycle or random graph"),
    "predict": ("driftswarm.cli.processes:predict", "what the theory says about a scenario"),
    "run": ("driftswarm.deploy.launch:main",
            "launch and supervise a world and one process per agent"),
    "analyze": ("driftswarm.cli.analysis:analyze", "compare a recorded run with the prediction"),
    "report": ("driftswarm.cli.analysis:report",
               "PNG after the paper's Figure 3 and a Markdown summary"),
    "export": ("driftswarm.cli.analysis:export",
               "a recorded run as tables (csv, parquet, npz) or as an MCAP for Foxglove "
               "(--to foxglove)"),
    "view": ("driftswarm.cli.viewing:view", "replay a recorded run into the rerun viewer"),
    "viz": ("driftswarm.cli.viewing:viz", "live rerun view of a running swarm (its own process)"),
    "sweep": ("driftswarm.cli.sweep:main",
              "Monte-Carlo robustness: random sensors, P(unstable), drift, maps"),
    "world": ("driftswarm.cli.processes:world", "run the world process by hand"),
    "agent": ("driftswarm.cli.processes:agent", "run agent process(es) by hand"),
    "inject": ("driftswarm.deploy.inject:main", "inject a fault into a running agent (acknowledged)"),
    "router": ("driftswarm.deploy.router:main", "a Zenoh router for one host of a deployment"),
    "restarter": ("driftswarm.deploy.restarter:main",
                  "restarts one host's crashed agents in a deployed run"),
    "deploy": ("driftswarm.deploy.bundle:main",
               "one bundle per host: router config, ACL, credentials, certificates, start.sh"),
    "delay-proxy": ("driftswarm.deploy.delay:main",
                    "a TCP relay that adds a fixed delay each way (a slow link)"),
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
    """The top-level help: global options and every command."""
    lines = ["usage: driftswarm [-q | -v] COMMAND [options]", "       driftswarm --version",
             "", "Displacement-consensus formation control: one OS process per agent over "
             "Zenoh,", "checked against closed-form theory.", "", "commands:"]
    lines += [f"  {name:<12} {helptext}" for name, (_, helptext) in COMMANDS.items()]
    lines += ["", "options (before COMMAND):",
              "  -h, --help     show this help and exit",
              "  --version      show the version and exit",
              "  -q, --quiet    log warnings and errors only (every process the command starts)",
              "  -v, --verbose  log debug messages too", "",
              "driftswarm COMMAND --help for a command's options"]
    return "\n".join(lines)


def _global_options(args: list[str]) -> tuple[list[str], int | None]:
    """Consume the options before COMMAND; (the rest, an exit code if already done)."""
    from driftswarm.runtime.proc import LOG_LEVEL_ENV, package_version

    while args and args[0].startswith("-"):
        opt = args.pop(0)
        if opt in ("-h", "--help"):
            print(usage())
            return args, 0
        if opt == "--version":
            print(f"driftswarm {package_version()}")
            return args, 0
        if opt in ("-q", "--quiet"):
            os.environ[LOG_LEVEL_ENV] = "WARNING"
        elif opt in ("-v", "--verbose"):
            os.environ[LOG_LEVEL_ENV] = "DEBUG"
        else:
            print(f"driftswarm: error: unknown option {opt!r} (driftswarm --help)",
                  file=sys.stderr)
            return args, EXIT_USAGE
    if not args:
        print(usage(), file=sys.stderr)
        return args, EXIT_USAGE
    return args, None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``driftswarm`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    exiting = False  # argparse's --help or usage error: SystemExit, raised again below
    try:
        try:
            code = _dispatch(args)
        except SystemExit as exc:
            code, exiting = _exit_code(exc), True
        sys.stdout.flush()  # a closed pipe shows here, not at interpreter exit
    except BrokenPipeError:
        _stdout_to_devnull()
        code = EXIT_BROKEN_PIPE
    if argv is None and args and args[0] in ENDS_WITHOUT_FINALIZATION:
        _exit_now(code)
    if exiting:
        raise SystemExit(code)
    return code


def _dispatch(args: list[str]) -> int:
    """Run the command in ``args`` (global options first); its exit code."""
    args, done = _global_options(args)
    if done is not None:
        return done
    if args[0] not in COMMANDS:
        print(f"driftswarm: error: unknown command {args[0]!r}\n{usage()}", file=sys.stderr)
        return EXIT_USAGE
    fn = entry_point(args[0])
    interrupt_on_sigint()
    try:
        return int(fn(args[1:]))
    except ScenarioError as exc:
        print(f"driftswarm: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


def _exit_code(exc: SystemExit) -> int:
    """The exit code a :class:`SystemExit` asks for (a message is printed, then 1)."""
    if exc.code is None or isinstance(exc.code, int):
        return int(exc.code or 0)
    print(exc.code, file=sys.stderr)
    return 1


def _stdout_to_devnull() -> None:
    """Point stdout at /dev/null: what is still buffered for a reader that left is
    dropped, not reported again at exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass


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

    from driftswarm.runtime.proc import exit_now

    logging.shutdown()
    exit_now(code)


if __name__ == "__main__":
    sys.exit(main())
