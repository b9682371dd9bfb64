"""Thin entry points: ``driftswarm predict``, ``world`` and ``agent``.

Each parses its arguments, builds its config and calls the role's ``run``; the world and
the agents run on a session through :func:`~driftswarm.runtime.roles.role_main`, exactly
as the launcher starts them. A bad scenario file is a :class:`ScenarioError`: the
command line prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from driftswarm.runtime.bus import endpoints_of
from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.runtime.roles import add_role_args, check_speed, role_bus, role_main, run_id_of
from driftswarm.schema.scenario import Scenario, ScenarioError, load_scenario, override_run
from driftswarm.theory.model import check_scenario


def predict(argv: list[str]) -> int:
    """``driftswarm predict SCENARIO [--json]``: what the theory says, before anything runs."""
    from driftswarm.theory.predict import predict as predict_scenario

    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="driftswarm predict",
                                 description="what the theory says about a scenario")
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    pred = predict_scenario(load_scenario(args.scenario))
    print(json.dumps(pred.to_json()) if args.json else pred.summary())
    return 0


def world(argv: list[str]) -> int:
    """``driftswarm world --scenario S [...]``: the world process, by hand."""
    from driftswarm.runtime.run_dir import run_dir_locked
    from driftswarm.world.node import WorldConfig, run

    prog = "driftswarm world"
    ap = argparse.ArgumentParser(prog=prog, formatter_class=HelpFormatter,
                                 description="run the world process")
    add_role_args(ap)
    ap.add_argument("--duration", type=float, help="override run.duration (s)")
    ap.add_argument("--max-speed", type=float, help="saturate commands at this norm")
    ap.add_argument("--out", help="run directory (default: runs/<run-id>)")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="show a progress bar (default: when stderr is a terminal)")
    ap.add_argument("--expect-viewer", action="store_true",
                    help="also wait at startup for a live viewer (driftswarm viz)")
    ap.add_argument("--insecure", action="store_true",
                    help="router without --zenoh-config: run open, without the warning")
    _per_process_arg(ap)
    args = ap.parse_args(argv)
    scen = check_scenario(override_run(load_scenario(args.scenario), duration=args.duration,
                                       max_speed=args.max_speed))
    run_id = run_id_of(args, scen)
    bus = role_bus(args, listen=True)
    out_dir = Path(args.out) if args.out else Path("runs") / run_id
    if run_dir_locked(out_dir):  # before joining; the world takes the lock itself
        print(f"{prog}: error: {out_dir} is in use by a running world; choose another "
              "--run-id or --out", file=sys.stderr)
        return 2
    cfg = WorldConfig(scenario=scen, run_id=run_id, out_dir=out_dir,
                      mode=args.mode, speed=check_speed(prog, args.speed),
                      duration=args.duration, max_speed=args.max_speed,
                      progress=args.progress, expect_viewer=args.expect_viewer,
                      endpoints=endpoints_of(bus), argv=list(argv),
                      agents_per_process=args.agents_per_process)
    if bus.mode == "router" and not bus.config_file and not args.insecure:
        print(f"{prog}: warning: no --zenoh-config: this world's router has no "
              "authentication and no access control; any local process can join, steer "
              "the agents and stop the run (driftswarm run writes per-run credentials; "
              "--insecure silences this)", file=sys.stderr)
    return role_main(prog, bus, lambda session, stop: run(cfg, session, stop))


def agent(argv: list[str]) -> int:
    """``driftswarm agent --scenario S --id I [--id J ...]``: agent process(es), by hand."""
    from driftswarm.agents.node import AgentConfig, run
    from driftswarm.theory.local import laws_for

    prog = "driftswarm agent"
    ap = argparse.ArgumentParser(prog=prog, formatter_class=HelpFormatter,
                                 description="run agent process(es)")
    add_role_args(ap)
    ap.add_argument("--id", dest="ids", type=int, action="append", required=True,
                    help="agent id from the scenario (repeatable: several agents, one process)")
    ap.add_argument("--on-world-loss", choices=("exit", "wait"), default="exit",
                    help="when the world goes away: exit, or wait for it to come back")
    ap.add_argument("--world-loss-timeout", type=float, default=30.0, metavar="S",
                    help="with --on-world-loss wait: exit if the world is not back within S s")
    ap.add_argument("--view-rrd", metavar="PATH",
                    help="log this agent's own measurements to a .rrd ({id} is replaced)")
    ap.add_argument("--view-grpc", metavar="URL",
                    help="log this agent's own measurements to a rerun viewer (gRPC URL)")
    ap.add_argument("--duration", type=float,
                    help="override run.duration (s), as the world's: a live fault must start "
                         "within it")
    _per_process_arg(ap)
    args = ap.parse_args(argv)
    scen = override_run(load_scenario(args.scenario), duration=args.duration)
    known = set(scen.ids)
    for aid in args.ids:
        if aid not in known:
            raise ScenarioError(scen.path, "agents", f"no agent with id {aid} (ids: {scen.ids})")
    cfg = AgentConfig(scenario=scen, agent_ids=tuple(args.ids),
                      laws=tuple(laws_for(scen, args.ids)), run_id=run_id_of(args, scen),
                      mode=args.mode, speed=check_speed(prog, args.speed),
                      on_world_loss=args.on_world_loss,
                      world_loss_timeout=args.world_loss_timeout,
                      agents_per_process=args.agents_per_process,
                      view=_agent_view(scen, run_id_of(args, scen), args.view_rrd,
                                       args.view_grpc))
    ids = args.ids
    who = f"{prog}[{ids[0]}]" if len(ids) == 1 else f"{prog}[{ids[0]}..{ids[-1]}]"
    # its lines on the bus name its agents: a hundred of them start at once
    return role_main(who, role_bus(args), lambda session, stop: run(cfg, session, stop))


def _per_process_arg(ap: argparse.ArgumentParser) -> None:
    """``--agents-per-process K``: the run's hosting layout (the world and its agents must
    be told the same K)."""
    def positive(text: str) -> int:
        k = int(text)
        if k < 1:
            raise argparse.ArgumentTypeError("must be >= 1")
        return k

    ap.add_argument("--agents-per-process", type=positive, default=1, metavar="K",
                    help="the run hosts K agents per process: process h hosts the scenario's "
                         "agents h*K .. h*K+K-1 and sends their commands as one batch "
                         "(default 1)")


def _agent_view(scen: Scenario, run_id: str, rrd: str | None, grpc: str | None) -> Any:
    """``view(agent_id)``: a rerun sink in the run's recording for that agent's own view
    (to ``rrd`` with ``{id}`` replaced, or to a viewer at ``grpc``), or None."""
    if not (rrd or grpc):
        return None

    def view(agent_id: int) -> Any:
        from driftswarm.viz.rerun_sink import RerunSink, SinkSpec

        spec = SinkSpec("rrd", rrd.replace("{id}", str(agent_id))) if rrd \
            else SinkSpec("grpc", grpc or "")
        return RerunSink(spec, run_id, scen.dim, scen.ids, *scen.edge_arrays(),
                         with_blueprint=False)

    return view


