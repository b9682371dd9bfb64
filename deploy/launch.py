"""``driftswarm run``: launch and supervise a world and one OS process per agent.

Every child is started exactly as a user would start it by hand (``driftswarm world``,
``driftswarm agent``) in ONE new process group, so stopping the run is one signal to one
group. The world decides when the run ends; the launcher waits for it, then gives the
agents 2 s to leave before it signals the group. Ctrl-C or SIGTERM stops everything
within 2 s: SIGTERM to the group, SIGKILL to whatever is left after 1.5 s.

Secure by default: on its private network the launcher gives every process its own
identity and the world's router a default-deny access-control policy
(:mod:`driftswarm.deploy.access`), written to ``<run>/secrets/`` (mode 0700, files
0600) before any child starts; each child gets its own file with ``--zenoh-config``
(endpoints stay on argv, credentials never do). ``--insecure`` skips this (no
credentials, no ACL) and says so. ``--connect``/``--zenoh-config`` join your network
with your configuration instead, for every process alike; without credentials in it
(a network that admits anyone) only with ``--insecure``.

Before any process starts, the launcher refuses (one line, exit 2) a run directory
that a running world or another launcher holds locked, and a missing or invalid
``--zenoh-config``; with
``--connect`` it first joins the network itself (waiting at most ``--connect-timeout``
seconds, saying so while it waits; exit 3 when nothing answers). It suggests analysing
the run only when something was recorded.
"""

from __future__ import annotations

import argparse
import fcntl
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from driftswarm.deploy.access import (
    agent_identity_name,
    write_run_secrets,
)
from driftswarm.deploy.launch_plan import MANY_AGENTS, LaunchConfig, LaunchPlan, plan_run
from driftswarm.deploy.supervisor import RestarterSession, Supervisor
from driftswarm.runtime.bus import (
    BusOptions,
    add_connect_timeout_arg,
    anonymous,
    checked_config,
    close_session,
    join,
)
from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.runtime.proc import say
from driftswarm.runtime.run_dir import run_dir_locked


def run(cfg: LaunchConfig) -> int:
    """Launch, supervise, and return the world's exit code (130 on Ctrl-C/SIGTERM)."""
    plan = plan_run(cfg)
    if run_dir_locked(plan.out):
        print(f"driftswarm run: error: {plan.out} is in use by a running world; choose "
              "another --run-id or --out", file=sys.stderr)
        return 2
    if cfg.bus is not None and (cfg.bus.connect or cfg.bus.config_file):
        # the config checked (one line, exit 2) and the network reachable, before any child
        close_session(join(cfg.bus, "driftswarm run"), None)
    elif cfg.bus is not None:
        checked_config(cfg.bus, "driftswarm run")
    launch_lock = None
    if plan.access is not None:
        try:
            launch_lock = _hold_launch_lock(plan.out)
            if launch_lock is None:
                print(f"driftswarm run: error: {plan.out} is in use by another driftswarm "
                      "run; choose another --run-id or --out", file=sys.stderr)
                return 2
            write_run_secrets(plan.out, plan.access, plan.agent_bus.connect[0])
        except OSError as exc:
            if launch_lock is not None:
                os.close(launch_lock)
            print(f"driftswarm run: error: cannot write the run's credentials under "
                  f"{plan.out}: {exc.strerror or exc}; choose another --out", file=sys.stderr)
            return 2
    elif cfg.bus is None:
        print("driftswarm run: warning: --insecure: the run's bus has no authentication and "
              "no access control; any local process can join it, steer the agents and stop "
              "the run", file=sys.stderr)
    if cfg.print_commands:
        if launch_lock is not None:
            os.close(launch_lock)
        for argv in (plan.world_argv, *(plan.agent_argv(g) for g in plan.groups),
                     *([plan.viz_argv] if plan.viz_argv else [])):
            print(shlex.join(argv))
        return 0
    try:
        code = _supervise(cfg, plan)
    finally:
        if launch_lock is not None:
            os.close(launch_lock)
    _point_latest(cfg.out_root, plan.run_id)
    code = _summarize(cfg, plan.out, code)
    if (plan.out / "run.mcap").is_file():
        say(f"driftswarm: run {plan.run_id} ended (exit {code}); analyse with: "
            f"driftswarm analyze {plan.out}")
    else:
        say(f"driftswarm: run {plan.run_id} ended (exit {code}); nothing was recorded")
    return code


def _summarize(cfg: LaunchConfig, run_dir: Path, code: int) -> int:
    """Say the speed the run held and its warnings; with ``cfg.strict`` a run that ended
    well but has warnings exits 1."""
    from driftswarm.runtime.run_summary import summarize_run_dir

    summary = summarize_run_dir(run_dir)
    if summary is None:
        return code
    print(f"driftswarm run: {summary.speed}", file=sys.stderr)
    for warning in summary.warnings:
        print(f"driftswarm run: warning: {warning}", file=sys.stderr)
    if cfg.strict and summary.warnings and code == 0:
        print("driftswarm run: --strict: exit 1 for the warning(s) above", file=sys.stderr)
        return 1
    return code


LAUNCH_LOCK = ".launch.lock"
"""Held (``flock``) by the launcher that writes a run directory's credentials, for as
long as it runs: a second launcher on the same directory refuses to start instead of
replacing credentials that the first run's processes are reading."""


def _hold_launch_lock(run_dir: Path) -> int | None:
    """Create ``run_dir`` and lock its :data:`LAUNCH_LOCK`: the descriptor, or None when
    another launcher holds it."""
    run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    fd = os.open(run_dir / LAUNCH_LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def _supervise(cfg: LaunchConfig, plan: LaunchPlan) -> int:
    """Start every child, wait for the world, stop them all; 130 on Ctrl-C/SIGTERM."""
    sup = Supervisor()
    group_of = {aid: g for g in plan.groups for aid in g}
    # a crash stops one agent, hosted or not: its restart hosts that agent alone, with the
    # credentials of the process that hosted it
    restarter = RestarterSession(plan.run_id, plan.bus_for("restarter"),
                                 lambda aid: sup.spawn(plan.agent_argv(
                                     [aid], agent_identity_name(group_of[aid]))),
                                 agents=group_of)
    interrupted = False

    def on_signal(signum: int, _frame: object) -> None:
        nonlocal interrupted
        interrupted = True
        raise KeyboardInterrupt

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    ended: list[int] = []  # the world's exit code, once the world has ended
    try:
        code = _start_and_wait(cfg, plan, sup, restarter, ended)
    except KeyboardInterrupt:
        code = 130
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        restarter.close()  # a no-op if it was never started
        sup.stop()
    if ended:  # Ctrl-C while the web viewer served a finished run: the run's own code
        return ended[0]
    if interrupted:
        code = 130
    return code


def _start_and_wait(cfg: LaunchConfig, plan: LaunchPlan, sup: Supervisor,
                    restarter: RestarterSession, ended: list[int]) -> int:
    """World, viewer, agents, then the restarter; wait for the world, give the agents 2 s
    to leave, then wait for a web viewer (it serves until Ctrl-C). Returns the world's
    exit code, also put in ``ended`` when the world ends."""
    world = sup.spawn(plan.world_argv)
    viewer = sup.spawn(plan.viz_argv) if plan.viz_argv else None
    for group in plan.groups:
        sup.spawn(plan.agent_argv(group))
    restarter.start()
    say(f"driftswarm: run {plan.run_id}: world + {cfg.scenario.n} agents in "
        f"{len(plan.groups)} processes ({cfg.mode}); recording to {plan.out}")
    code = world.wait()
    ended.append(code)
    web = viewer is not None and "--web" in (plan.viz_argv or [])  # asked, or no display
    deadline = time.monotonic() + 2.0
    for p in [p for p in sup.alive() if not (web and p is viewer)]:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            say("driftswarm: agents still up 2 s after the world ended; stopping them")
            break
    if web and viewer is not None and viewer.poll() is None:
        print(f"driftswarm: run {plan.run_id} finished (exit {code}); the web viewer keeps "
              "serving until Ctrl-C", file=sys.stderr, flush=True)
        viewer.wait()
    return code


def _point_latest(root: Path, run_id: str) -> None:
    """Make ``<root>/latest`` a symlink to the newest run (best effort)."""
    link = root / "latest"
    if not (root / run_id).is_dir():
        return
    tmp = root / f".latest-{run_id}"
    try:
        tmp.symlink_to(run_id)
        tmp.replace(link)
    except OSError:
        tmp.unlink(missing_ok=True)


def add_run_args(ap: argparse.ArgumentParser) -> None:
    """Options of ``driftswarm run``."""
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep: the world waits for every agent's command each tick "
                         "(deterministic); realtime: it steps on the wall clock with the "
                         "newest commands")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="realtime: simulation seconds per wall second")
    ap.add_argument("--out", default="runs", help="directory for run directories (runs/)")
    ap.add_argument("--run-id", default="", help="run id (default: fresh)")
    ap.add_argument("--duration", type=float, help="override run.duration (s)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="show a progress bar (default: when stderr is a terminal)")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="join an existing zenoh network instead of a private one")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="JSON5 zenoh configuration for every process of the run")
    add_connect_timeout_arg(ap)
    ap.add_argument("--insecure", action="store_true",
                    help="private network without credentials or access control, or "
                         "--connect to a network without credentials (debugging)")
    ap.add_argument("--viz", nargs="?", const="native", choices=("native", "web"),
                    help="live rerun view: the native viewer (default) or 'web' (served on "
                         "127.0.0.1, and after the run until Ctrl-C)")
    ap.add_argument("--bind", metavar="ADDR", default="127.0.0.1",
                    help="with --viz web: IP address the viewer listens on (0.0.0.0: every "
                         "interface)")
    ap.add_argument("--rrd", metavar="FILE", help="save the live view to a .rrd file, no viewer")
    ap.add_argument("--agents-per-process", type=int, default=None, metavar="K",
                    help="host K agents per OS process (default: 1, one process per agent, "
                         f"up to {MANY_AGENTS} agents; beyond, about 2 processes per core)")
    ap.add_argument("--agent-views", action="store_true",
                    help="agents log their own sensor's view into the same recording")
    ap.add_argument("--strict", action="store_true",
                    help="exit 1 if the end-of-run summary lists a warning (a realtime "
                         "speed missed, missing commands, malformed messages, ...)")
    ap.add_argument("--print-commands", action="store_true",
                    help="write the run's credentials, print each process's command line "
                         "(the world first) and start nothing: to start the run by hand")


def main(argv: list[str]) -> int:
    """``driftswarm run SCENARIO [--mode ...] [--speed X] [--out DIR]``."""
    from driftswarm.schema.scenario import load_scenario, override_run
    from driftswarm.theory.model import check_scenario

    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="driftswarm run",
                                 description="launch a world and one process per agent")
    add_run_args(ap)
    args = ap.parse_args(argv)
    if args.speed <= 0:
        ap.error("--speed must be > 0")
    if args.agents_per_process is not None and args.agents_per_process < 1:
        ap.error("--agents-per-process must be >= 1")
    if args.run_id:
        from driftswarm.schema.keys import check_run_id

        try:
            check_run_id(args.run_id)
        except ValueError as exc:
            ap.error(str(exc))
    scen = check_scenario(override_run(load_scenario(args.scenario), duration=args.duration))
    bus = None
    if args.connect or args.zenoh_config:
        bus = BusOptions(connect=tuple(args.connect), config_file=args.zenoh_config,
                         connect_timeout=args.connect_timeout)  # checked by run()
        if anonymous(bus):
            if not args.insecure:
                print("driftswarm run: error: --connect/--zenoh-config joins without "
                      "credentials (no transport/auth/usrpwd user, no TLS certificate), so "
                      "that network admits anyone: give credentials in --zenoh-config, or "
                      "--insecure to run on it anyway", file=sys.stderr)
                return 2
            print("driftswarm run: warning: --insecure: joining a network without "
                  "credentials; any process on it can steer the agents and stop the run",
                  file=sys.stderr)
    return run(LaunchConfig(scenario=scen, mode=args.mode, speed=args.speed,
                            out_root=Path(args.out), run_id=args.run_id, bus=bus,
                            duration=args.duration, progress=args.progress, viz=args.viz,
                            bind=args.bind, rrd=args.rrd, agent_views=args.agent_views,
                            agents_per_process=args.agents_per_process,
                            insecure=args.insecure, print_commands=args.print_commands,
                            strict=args.strict))
