"""``driftswarm inject``: put a fault into a running agent, live, and wait for its ack.

The request goes over Zenoh as a query to ``driftswarm/<run>/agent/<id>/inject``, with
a fresh random nonce; the agent validates it against its scenario (the same rules as
``[[faults]]``, ``--at``, ``--until`` and ``--for`` within the run's duration), takes each
nonce once (a replayed request is refused), applies it from its current simulation time
(or ``--at``), announces it as an event (recorded) and replies; a refusal is printed in
one line with the agent's reason. Exit codes: 0 acknowledged, 2 refused or bad arguments, 3 no answer.

Given a run directory, the agent id and the fault are first checked against the run's
``scenario.toml`` (:func:`check_locally`): an unknown agent or an out-of-range value is
refused at once, before anything is sent. So is a run whose world has ended (its
run directory's lock file is no longer held). A router that is up but does not admit
inject's session (the credentials of another run) ends the wait after the first attempt
instead of the whole ``--connect-timeout``.

Identity: a run started by ``driftswarm run`` (secure by default) admits only its own
identities; given its run directory, ``inject`` joins as the run's ``tool`` identity,
``<run>/secrets/tool.json5``, which may query the agents' ``inject`` and nothing else.
``--zenoh-config``/``--connect`` override this.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from driftswarm.deploy.access import config_path
from driftswarm.runtime.bus import BusOptions, add_bus_args, bus_options, open_session
from driftswarm.runtime.helptext import HelpFormatter, description
from driftswarm.runtime.run_dir import LOCK_NAME, run_dir_locked
from driftswarm.schema.codec import decode, encode
from driftswarm.schema.fault_kinds import BODY_LIMITS, FAULT_KINDS
from driftswarm.schema.keys import Keys, check_run_id
from driftswarm.schema.messages import Ack, Inject, WireError


def _value(text: str) -> float | list[float]:
    """``--value``: one number, or a vector written with commas and/or spaces."""
    parts = [float(x) for x in text.replace(",", " ").split()]
    return parts[0] if len(parts) == 1 else parts


def build_parser() -> argparse.ArgumentParser:
    """The options of ``driftswarm inject``: the target, the fault's fields, the bus."""
    ap = argparse.ArgumentParser(prog="driftswarm inject", formatter_class=HelpFormatter,
                                 description=description(__doc__))
    ap.add_argument("run", nargs="?", help="run directory, or a run id under runs/ (reads the "
                                          "run id and endpoint from meta.json, the credentials "
                                          "from secrets/tool.json5); or give --run-id and "
                                          "--connect")
    ap.add_argument("--run-id", help="the run's id (without RUN; with --connect)")
    ap.add_argument("--agent", type=int, required=True, help="the agent's id")
    ap.add_argument("--kind", required=True, choices=tuple(FAULT_KINDS),
                    help="the fault's kind (as in a scenario's [[faults]])")
    ap.add_argument("--value", type=_value, help="number, or comma-separated vector")
    ap.add_argument("--std", type=float, help="noise: standard deviation")
    ap.add_argument("--seed", type=int, help="noise, loss, rogue: random stream seed")
    ap.add_argument("--neighbour", type=int, help="dropout: the neighbour's id")
    ap.add_argument("--target", choices=("measurements", "commands"),
                    help="delay: what is delayed")
    ap.add_argument("--probability", type=float,
                    help="loss: probability that each outgoing command is dropped")
    ap.add_argument("--restart-after", type=float,
                    help="crash: restart after this many simulation seconds")
    ap.add_argument("--mode", choices=("constant", "random", "malformed"),
                    help="rogue: what the agent sends")
    ap.add_argument("--limit", choices=tuple(BODY_LIMITS),
                    help="saturation: the body limit switched on (to --value)")
    ap.add_argument("--at", type=float, help="simulation time to start (default: now)")
    ap.add_argument("--until", type=float, help="simulation time to end")
    ap.add_argument("--for", dest="duration", type=float, help="duration (s) instead of --until")
    ap.add_argument("--timeout", type=float, default=10.0, help="wall seconds to wait for the ack")
    add_bus_args(ap)
    return ap


def fault_fields(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[[faults]]``-style fields of the request."""
    out: dict[str, Any] = {"kind": args.kind}
    for name in ("value", "std", "seed", "neighbour", "target", "probability",
                 "restart_after", "mode", "limit", "at", "until", "duration"):
        val = getattr(args, name)
        if val is not None:
            out[name] = val
    return out


def check_bounds(fields: dict[str, Any], duration: Any) -> str | None:
    """Why ``at``, ``until`` or ``--for`` fall outside a run of ``duration`` seconds
    (None: inside, or the duration is not known)."""
    from driftswarm.agents.core import outside_run

    if not isinstance(duration, int | float) or isinstance(duration, bool):
        return None
    out = outside_run(fields, float(duration))
    if out is None:
        return None
    name, val = out
    flag = {"duration": "--for"}.get(name, f"--{name}")
    return f"{flag} {val:g} is outside the run (0 to its duration, {float(duration):g} s)"


def check_locally(run_dir: Path, agent: int, fields: dict[str, Any]) -> str | None:
    """Why the run's agents would refuse this fault (None: no reason known here).

    The run's ``scenario.toml`` names its agents and bounds each fault's values with the
    same rules the agent applies (``at`` defaults to 0 and ``--for`` is taken from it).
    A run directory without a readable scenario is not checked.
    """
    from driftswarm.schema.fault_kinds import parse_fault
    from driftswarm.schema.scenario import ScenarioError, load_scenario

    try:
        scen = load_scenario(run_dir / "scenario.toml")
    except (OSError, ScenarioError):
        return None
    if agent not in scen.ids:
        return f"no such agent {agent} in run {run_dir} (its agents: {scen.ids})"
    raw = dict(fields, agent=agent)
    raw.setdefault("at", 0.0)
    duration = raw.pop("duration", None)
    if duration is not None:
        raw["until"] = float(raw["at"]) + float(duration)
    try:
        parse_fault(raw, scen, source="inject", fld="fault")
    except ScenarioError as exc:
        return str(exc)
    return None


RETRY_S = 0.2
"""Seconds between two asks of an agent that nothing answered at once (no route to its
``inject`` yet: a link that has just come back, an agent that is starting)."""


def ask(session: Any, keys: Keys, agent: int, req: Inject, timeout: float) -> int | None:
    """Ask ``agent`` to take ``req`` and print its answer; the exit code, or None if no
    answer came within ``timeout`` wall seconds.

    A query that finds no route ends at once with no reply; it is asked again (the same
    request: its nonce is taken once) every :data:`RETRY_S` until ``timeout``. A refusal
    as a replay after such a retry means an earlier ask reached the agent and its answer
    was lost: said so, exit 3 (whether the fault was taken is in the run's events).
    """
    from driftswarm.agents.core import REPLAYED

    deadline = time.monotonic() + timeout
    attempt = 0
    while True:
        attempt += 1
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        replies = session.get(keys.agent_inject(agent), payload=encode(req), timeout=left)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                ack = decode(reply.ok.payload.to_bytes(), keys.run, Ack)
            except WireError as exc:
                print(f"driftswarm inject: error: malformed reply: {exc}", file=sys.stderr)
                return 3
            if ack.ok:
                print(f"acknowledged at t = {ack.t:g} s: {ack.text}")
                return 0
            if attempt > 1 and ack.text.startswith(REPLAYED):
                print(f"driftswarm inject: error: agent {agent} had this request from an "
                      "earlier attempt whose answer was lost; whether it took the fault is "
                      "in the run's events", file=sys.stderr)
                return 3
            print(f"driftswarm inject: refused: {ack.text}", file=sys.stderr)
            return 2
        time.sleep(min(RETRY_S, max(0.0, deadline - time.monotonic())))


def check_bundle_grant(config_file: str | None, agent: int) -> str | None:
    """Why a deployment's host tool may not inject into ``agent`` (None: it may, or this
    is no host tool of a bundle).

    ``config_file`` is ``secrets/tool-<host>.json5`` of a bundle (its ``bundle.json`` one
    folder up): the world's host's tool is the operator's and may inject anywhere; another
    host's tool only into that host's agents (the routers' ACL enforces this; this says
    it at once, as a permission problem, instead of waiting for an answer that cannot come).
    """
    if not config_file:
        return None
    path = Path(config_file)
    if not (path.name.startswith("tool-") and path.name.endswith(".json5")):
        return None
    try:
        bundle = json.loads((path.parent.parent / "bundle.json").read_text())
        host = path.name.removeprefix("tool-").removesuffix(".json5")
        hosts = {h["name"]: h for h in bundle["hosts"]}
        if host == bundle["world"] or host not in hosts:
            return None
        mine = [int(a) for a in hosts[host]["agents"]]
        where = next((h for h, v in hosts.items() if agent in v["agents"]), None)
    except (OSError, ValueError, KeyError, TypeError):
        return None  # not a bundle we can read: the routers decide
    if agent in mine:
        return None
    other = f"agent {agent} is on host {where}" if where else f"no host runs agent {agent}"
    return (f"permission: tool-{host} may inject only into host {host}'s agents "
            f"({', '.join(map(str, mine)) or 'none'}); {other}: use the operator's tool on "
            f"host {bundle['world']}")


def main(argv: list[str] | None = None) -> int:
    """``driftswarm inject [RUN_DIR] --agent ID --kind KIND ...``: exit 0, 2 or 3 (see above).

    The run id is ``--run-id``, else ``run_id`` from ``RUN_DIR/meta.json``; the bus is the
    one given, else the endpoints in that meta.json (``0.0.0.0`` read as ``127.0.0.1``)
    with the run's tool identity ``RUN_DIR/secrets/tool.json5`` when the run has one.
    ``RUN_DIR`` that is not a directory but names one under ``runs/`` means that one.
    """
    args = build_parser().parse_args(argv)
    run_id = args.run_id
    bus: BusOptions = bus_options(args)
    if args.run:
        run_dir = Path(args.run)
        if not run_dir.is_dir() and (Path("runs") / args.run).is_dir():
            run_dir = Path("runs") / args.run
        meta_path = run_dir / "meta.json"
        try:
            meta = json.loads(meta_path.read_text())
        except PermissionError:
            print(f"driftswarm inject: error: permission denied: {meta_path} is its run "
                  "owner's (the run directory is private): inject as that user, or give "
                  "--zenoh-config with a tool identity of the run", file=sys.stderr)
            return 2
        except (OSError, ValueError) as exc:
            print(f"driftswarm inject: error: {meta_path}: {exc}", file=sys.stderr)
            return 2
        run_id = run_id or meta.get("run_id")
        lock = run_dir / LOCK_NAME
        if lock.exists() and not os.access(lock, os.R_OK | os.W_OK):
            print(f"driftswarm inject: error: permission denied: {lock} is its run owner's: "
                  "inject as that user", file=sys.stderr)
            return 2
        if (run_dir / LOCK_NAME).exists() and not run_dir_locked(run_dir):
            print(f"driftswarm inject: error: run {run_id} in {run_dir} has ended (its world "
                  f"no longer holds {LOCK_NAME}; meta.json: exit_reason "
                  f"{meta.get('exit_reason')!r}): inject reaches a running run only",
                  file=sys.stderr)
            return 2
        why = check_bounds(fault_fields(args), meta.get("duration")) \
            or check_locally(run_dir, args.agent, fault_fields(args))
        if why is not None:
            print(f"driftswarm inject: refused: {why}", file=sys.stderr)
            return 2
        if not bus.connect and not bus.config_file:
            eps = tuple(e.replace("0.0.0.0", "127.0.0.1") for e in meta.get("endpoints", []))
            tool = config_path(run_dir, "tool")
            try:
                has_tool = tool.exists()
            except PermissionError:  # there, but not ours: zenoh says so in one line
                has_tool = True
            bus = BusOptions(mode=bus.mode, connect=eps, connect_timeout=bus.connect_timeout,
                             config_file=str(tool) if has_tool else None)
    if not run_id:
        print("driftswarm inject: error: give a run directory or --run-id", file=sys.stderr)
        return 2
    why = check_bundle_grant(bus.config_file, args.agent)
    if why is not None:
        print(f"driftswarm inject: refused: {why}", file=sys.stderr)
        return 2
    keys = Keys(check_run_id(run_id))
    req = Inject(keys.run, 0.0, fault_fields(args))
    with open_session(bus, "driftswarm inject", refused_fast=True) as session:
        code = ask(session, keys, args.agent, req, args.timeout)
    if code is not None:
        return code
    print(f"driftswarm inject: error: no answer from agent {args.agent} of run {run_id} "
          f"within {args.timeout:g} s", file=sys.stderr)
    return 3
