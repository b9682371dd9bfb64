"""``driftswarm view`` and ``driftswarm viz``: the swarm view, replayed or live.

Which viewer: ``--rrd FILE`` (no viewer), ``--web`` (the web viewer, served on
127.0.0.1 unless ``--bind``), ``--spawn`` (the native viewer). With none of them, the
native viewer where there is a display, else the web viewer, said in one line.
Every viewing command ends within 2 s of SIGINT or SIGTERM, whatever it is doing
(:data:`HARD_EXIT_S`).
"""

from __future__ import annotations

import argparse
import sys
import threading
from typing import Any

from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.runtime.proc import say, stop_on_signals
from driftswarm.runtime.run_data import NotARunError, run_dir_of
from driftswarm.schema.scenario import load_scenario
from driftswarm.viz.view import DEFAULT_EVERY, WORLD_LOSS_TIMEOUT, live, replay

HARD_EXIT_S = 1.0
"""Wall seconds a viewing command may take to end in order after SIGINT/SIGTERM; then it
stops its rerun server and exits at once (:func:`~driftswarm.runtime.proc.stop_on_signals`)."""


def viewer_signals() -> dict[str, Any]:
    """The signal handling of every viewing command: end within 2 s in every state."""
    from driftswarm.viz.rerun_sink import kill_servers

    return {"hard_exit_after": HARD_EXIT_S, "before_hard_exit": kill_servers}


def sink_spec(prog: str, args: argparse.Namespace) -> Any:
    """A :class:`SinkSpec` from ``--rrd`` / ``--web`` / ``--spawn``.

    With none of them and no display, the web viewer, said in one line; ``--spawn``
    without a display exits 2 with the fix.
    """
    from driftswarm.viz.display import NO_DISPLAY, has_display
    from driftswarm.viz.rerun_sink import SinkSpec

    if args.rrd:
        return SinkSpec("rrd", args.rrd)
    if not args.web and not has_display():
        if args.spawn:
            print(f"{prog}: error: --spawn: {NO_DISPLAY}; use --web (the web viewer) or "
                  "--rrd FILE", file=sys.stderr)
            raise SystemExit(2)
        say(f"{prog}: {NO_DISPLAY}: serving the web viewer instead (--rrd FILE saves "
            "without a viewer)")
        args.web = True
    if args.web:
        return SinkSpec("web", web_port=args.web_port, grpc_port=args.grpc_port,
                        bind=args.bind)
    return SinkSpec("spawn")


def checked_sink_spec(prog: str, args: argparse.Namespace) -> Any:
    """:func:`sink_spec`, with the ports asked for checked free: one line and exit 2 if
    one is taken."""
    from driftswarm.viz.rerun_sink import WebServerError, check_ports

    if args.web:
        try:
            check_ports(args.bind, args.grpc_port, args.web_port)
        except WebServerError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
    return sink_spec(prog, args)


def add_sink_args(ap: argparse.ArgumentParser) -> None:
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--rrd", metavar="FILE", help="save a .rrd recording, no viewer")
    g.add_argument("--web", action="store_true",
                   help="serve the web viewer (on 127.0.0.1 unless --bind)")
    g.add_argument("--spawn", action="store_true",
                   help="open the native viewer (the default where there is a display; "
                        "without DISPLAY or WAYLAND_DISPLAY the default is --web)")
    ap.add_argument("--web-port", type=int, metavar="PORT",
                    help="web viewer port (with --web; default 9090, or a free port if 9090 "
                         "is taken; a PORT given that is taken exits 2)")
    ap.add_argument("--grpc-port", type=int, metavar="PORT",
                    help="rerun gRPC port (with --web; default 9876, or a free port if 9876 "
                         "is taken; a PORT given that is taken exits 2)")
    ap.add_argument("--bind", metavar="ADDR", default="127.0.0.1",
                    help="IP address the web viewer's ports listen on (0.0.0.0 opens them "
                         "to every host that can reach this one)")
    ap.add_argument("--every", type=float, default=DEFAULT_EVERY, metavar="S",
                    help="simulation seconds between logged steps")


def viz(argv: list[str]) -> int:
    """``driftswarm viz``: the live view as its own process."""
    from driftswarm.runtime.roles import add_role_args, role_bus, role_main, run_id_of

    prog = "driftswarm viz"
    ap = argparse.ArgumentParser(prog=prog, formatter_class=HelpFormatter,
                                 description="A live rerun view of a running swarm, as its own process "
                                             "on the run's bus. Without a display the web viewer is "
                                             "served instead.")
    add_role_args(ap, timing=False)
    add_sink_args(ap)
    ap.add_argument("--world-loss-timeout", type=float, default=WORLD_LOSS_TIMEOUT,
                    metavar="S", help="end if the world disappears before its final state "
                                      "and is not back within S s (a replacement is followed)")
    args = ap.parse_args(argv)
    scen = load_scenario(args.scenario)
    run_id, spec = run_id_of(args, scen), checked_sink_spec(prog, args)

    def follow(session: Any, stop: threading.Event) -> int:
        from driftswarm.viz.rerun_sink import Stopped, ViewerError

        try:
            return live(scen, run_id, spec, session, stop, args.every,
                        args.world_loss_timeout)
        except Stopped:  # a signal while the web server started
            return 130
        except ViewerError as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2

    return role_main(prog, role_bus(args), follow, **viewer_signals())


def view(argv: list[str]) -> int:
    """``driftswarm view RUN``: replay a recorded run into the same view."""
    prog = "driftswarm view"
    ap = argparse.ArgumentParser(prog=prog, formatter_class=HelpFormatter,
                                 description="Replay a recorded run into the rerun viewer: the swarm, the "
                                             "predicted shape, the error norms and the events. Without "
                                             "a display the web viewer is served instead.")
    ap.add_argument("run", help="run directory")
    add_sink_args(ap)
    ap.add_argument("--for", dest="serve_for", type=float, metavar="SECONDS",
                    help="with the web viewer: stop serving after SECONDS (default: "
                         "until Ctrl-C)")
    args = ap.parse_args(argv)
    from driftswarm.viz.display import has_display

    web = args.web or not (args.rrd or args.spawn or has_display())
    if args.serve_for is not None and (not web or args.serve_for < 0):
        ap.error("--for takes seconds >= 0 and needs the web viewer (--web, the default "
                 "without a display)")
    try:
        run_dir = run_dir_of(args.run)
    except NotARunError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    spec = checked_sink_spec(prog, args)
    from driftswarm.viz.rerun_sink import Stopped, ViewerError  # rerun: after the checks

    stop = stop_on_signals(**viewer_signals())
    if spec.kind == "web":
        say(f"{prog}: starting the web viewer and replaying {run_dir} ...")
    try:
        view = replay(run_dir, spec, args.every, stop)
    except Stopped:  # a signal before anything was logged
        return 130
    except ViewerError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    if stop.is_set():
        view.sink.stop_serving()
        return 130
    say(f"{prog}: replayed {view.logged} steps")
    if spec.kind == "web":
        until = "Ctrl-C" if args.serve_for is None else f"{args.serve_for:g} s pass or Ctrl-C"
        print(f"{prog}: web viewer at {view.sink.url}", file=sys.stderr)
        print(f"{prog}: serving until {until}", file=sys.stderr, flush=True)
        try:
            stop.wait(args.serve_for)
        finally:
            view.sink.stop_serving()
    return 0
