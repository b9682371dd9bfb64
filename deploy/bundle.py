"""``driftswarm deploy SCENARIO --hosts HOSTS.toml --out DIR``: one bundle per host.

Each host of ``HOSTS.toml`` (:mod:`driftswarm.deploy.hosts`) gets ``DIR/<host>/``::

    start.sh              starts this host's router and processes (as the launcher would)
    scenario.toml         the scenario, copied
    bundle.json           run id, hosts, who runs where, the commands (no secrets)
    tls/ca.pem            the deployment's CA (public)
    tls/<host>.pem, .key  this router's certificate and key (0600)
    secrets/router.json5  this router's zenoh config: listen, connect, usrpwd, TLS, ACL
    secrets/users.txt     user:password of every identity this router admits
    secrets/<who>.json5   one client config per process of this host (its user/password)

A host with agents also runs ``driftswarm restarter`` (:mod:`driftswarm.deploy.restarter`),
which restarts its crashed agents when the world announces it (crash faults with
``restart_after``), as the launcher does in a single-host run.

Topology: a star of routers. Every host runs ``driftswarm router``, listening with mutual
TLS on ``tls/<address>:<router_port>`` for other routers and on
``tcp/127.0.0.1:<client_port>`` for its own processes, which join as clients with their
own user and password. Every other host's router connects to the world host's router
(or to that host's ``connect`` endpoints in ``HOSTS.toml``, e.g. through a
``driftswarm delay-proxy``). Each router authenticates the router dialling it twice:
its certificate must chain to the deployment's CA, and it must know the router's own
user and password.

Access control: each router enforces a default-deny policy
(:mod:`driftswarm.deploy.access`) over the sessions that reach it directly. Its own
processes are confined by user name exactly as in a single-host run (an agent process
may put only under its own agents' keys, only the world puts ``world/**``, viewers read,
the tool only queries ``inject``). A link to another router is one subject, allowed
exactly the union of what the identities behind that link may do: at the world host, a
host's link carries that host's identities; at any other host, the link to the world
host carries everyone else's. That subject is matched by the dialling router's
certificate common name: Zenoh 1.10.2 checks a router's user and password (a wrong one
is refused) but its ACL does not match router-to-router links by user name (checked:
such a subject matched nothing). So no host can speak for an identity it does not run.

Lifecycle: the world waits for every agent on every host by liveliness, as in a
single-host run. Agents are started with ``--on-world-loss wait`` (a link outage is not
the end of the run) and end with the world's stop, or on their own when the world has
not come back within 30 s (``--world-loss-timeout``: a world that ended while their
link was down cannot tell them). Routers use a
:data:`LEASE_MS` lease, so a link cut longer than that marks the agents behind it lost
(the world applies the missing-command policy; they rejoin when the link returns).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from driftswarm.deploy.access import (
    DICTIONARY,
    PASSWORD_BYTES,
    Grant,
    Identity,
    Subject,
    access_control,
    agent_grant,
    agent_identity_name,
    client_config,
    restarter_grant,
    tool_grant,
    union,
    viewer_grant,
    world_grant,
    write_private,
)
from driftswarm.deploy.certs import Authority, tls_config
from driftswarm.deploy.hosts import Host, Hosts, load_hosts
from driftswarm.runtime.bus import ROUTER_REACHABLE, reachable_listen
from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.schema.keys import Keys
from driftswarm.schema.scenario import Scenario

LEASE_MS = 3000
"""Routers' link lease (ms): a link silent this long is closed and its tokens dropped."""


@dataclass(frozen=True)
class Deployment:
    """Who runs where, with credentials, before anything is written.

    Attributes
    ----------
    scenario : Scenario
    hosts : Hosts
    run_id : str
    mode : str
    speed : float
    duration : float or None
    identities : dict of str to tuple of Identity
        Host name → the identities of the processes it runs (``world``,
        ``agent-<first id>`` per agent process, ``restarter-<host>`` where it runs
        agents, ``viewer-<host>``, ``tool-<host>``).
    routers : dict of str to Identity
        Host name → the identity its router shows to the router it dials.
    """

    scenario: Scenario
    hosts: Hosts
    run_id: str
    mode: str
    speed: float
    duration: float | None
    identities: dict[str, tuple[Identity, ...]]
    routers: dict[str, Identity]

    @property
    def keys(self) -> Keys:
        return Keys(self.run_id)

    def grant(self, ident: Identity) -> Grant:
        """What ``ident`` may do (as a subject matched by its user name)."""
        k, ids = self.keys, self.scenario.ids
        if ident.role == "world":
            return world_grant(k, ids, ident.subject)
        if ident.role == "agent":
            return agent_grant(k, ident.agents, ident.subject)
        if ident.role == "viewer":
            return viewer_grant(k, ids, ident.subject)
        if ident.role == "restarter":
            return restarter_grant(k, ident.subject)
        return tool_grant(k, self.tool_reach(ident), ident.subject)

    def tool_reach(self, ident: Identity) -> tuple[int, ...]:
        """The agents a ``tool-<host>`` identity may inject into: every agent for the
        world host's (the operator's), else that host's own agents."""
        for h in self.hosts.hosts:
            if ident.name == f"tool-{h.name}":
                return tuple(self.scenario.ids) if h.world else h.agents
        return ()

    def router_subject(self, host: Host) -> Subject:
        """``host``'s router, as the router it dials sees it: by its certificate's common
        name (its user and password are checked too, but Zenoh 1.10's ACL does not match
        a router-to-router link by user name)."""
        return Subject(f"router-{host.name}", cert_common_names=(host.name,))

    def policy(self, host: Host) -> dict[str, Any]:
        """The ``access_control`` section of ``host``'s router (module docstring)."""
        grants = [self.grant(i) for i in self.identities[host.name]]
        links = [o for o in self.hosts.hosts if o is not host] if host.world \
            else [self.hosts.world]
        for peer in links:
            # behind a link to a host: that host's identities, except that the world
            # host's link carries everyone but this host's
            behind = {peer.name} if host.world else {h.name for h in self.hosts.hosts} - {
                host.name}
            grants.append(link_grant(
                self.router_subject(peer),
                [self.grant(i) for h in self.hosts.hosts if h.name in behind
                 for i in self.identities[h.name]],
                [self.grant(i) for h in self.hosts.hosts if h.name not in behind
                 for i in self.identities[h.name]]))
        return access_control(grants)


DECLARATIONS = ("declare_subscriber", "declare_queryable", "liveliness_token",
                "declare_liveliness_subscriber")
"""What a router passes on to the routers it is linked to about its own side."""


def link_grant(subject: Subject, behind: list[Grant], here: list[Grant]) -> Grant:
    """A router-to-router link: everything the identities ``behind`` it may do, and the
    declarations (subscribers, queryables, liveliness) of the identities on this side
    (``here``) passed on to it, so that their publications, queries and tokens reach
    the other side."""
    u = union(subject, behind)
    egress = {m: tuple(k) for m, k in u.egress.items()}
    for g in here:
        for m in DECLARATIONS:
            extra = g.ingress.get(m, ())
            if extra:
                egress[m] = tuple(dict.fromkeys((*egress.get(m, ()), *extra)))
    return Grant(subject, u.ingress, egress)


def plan_deployment(scen: Scenario, hosts: Hosts, run_id: str, mode: str = "lockstep",
                    speed: float = 1.0, duration: float | None = None) -> Deployment:
    """Fresh identities for every process of every host, and for every router."""
    import secrets

    def pw() -> str:
        return secrets.token_urlsafe(PASSWORD_BYTES)

    idents: dict[str, tuple[Identity, ...]] = {}
    for h in hosts.hosts:
        mine = [Identity("world", "world", pw())] if h.world else []
        mine += [Identity(agent_identity_name(g), "agent", pw(), tuple(g)) for g in h.groups]
        if h.groups:
            mine.append(Identity(f"restarter-{h.name}", "restarter", pw()))
        mine += [Identity(f"viewer-{h.name}", "viewer", pw()),
                 Identity(f"tool-{h.name}", "tool", pw())]
        idents[h.name] = tuple(mine)
    routers = {h.name: Identity(f"router-{h.name}", "router", pw()) for h in hosts.hosts}
    return Deployment(scen, hosts, run_id, mode, speed, duration, idents, routers)


def _upstream(dep: Deployment, host: Host) -> list[str]:
    """The endpoints ``host``'s router dials: none for the world host."""
    if host.world:
        return []
    return list(host.connect) or [dep.hosts.world.router_endpoint]


def router_document(dep: Deployment, host: Host) -> dict[str, Any]:
    """``host``'s router configuration (paths relative to its bundle directory)."""
    usrpwd: dict[str, Any] = {"dictionary_file": f"secrets/{DICTIONARY}"}
    upstream = _upstream(dep, host)
    if upstream:
        me = dep.routers[host.name]
        usrpwd.update(user=me.name, password=me.password)
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": reachable_listen([host.router_endpoint,
                                                  host.client_endpoint])},
        "connect": {"endpoints": upstream},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "unicast": dict(ROUTER_REACHABLE),
            "auth": {"usrpwd": usrpwd},
            "link": {"tls": tls_config_relative(host), "tx": {"lease": LEASE_MS}},
        },
        "access_control": dep.policy(host),
    }
    return conf


def tls_config_relative(host: Host) -> dict[str, object]:
    """:func:`~driftswarm.deploy.certs.tls_config` with bundle-relative paths."""
    from driftswarm.deploy.certs import CertFiles

    return tls_config(CertFiles(Path("tls/ca.pem"), Path(f"tls/{host.name}.pem"),
                                Path(f"tls/{host.name}.key")))


def dictionary(dep: Deployment, host: Host) -> str:
    """``user:password`` lines of everyone ``host``'s router admits directly."""
    lines = [f"{i.name}:{i.password}" for i in dep.identities[host.name]]
    if host.world:
        lines += [f"{r.name}:{r.password}" for n, r in dep.routers.items() if n != host.name]
    return "".join(f"{ln}\n" for ln in lines)


def commands(dep: Deployment, host: Host) -> dict[str, list[str]]:
    """Every command ``start.sh`` runs on ``host`` (``driftswarm`` as ``$DS``), by name:
    ``router``, then ``world`` (world host), then ``agent-<first id>`` per process, then
    ``restarter`` (a host with agents)."""
    common = ["--scenario", "scenario.toml", "--run-id", dep.run_id, "--mode", dep.mode,
              "--speed", repr(dep.speed)]
    if dep.duration is not None:  # the world's, and the agents' bound on live faults
        common += ["--duration", repr(dep.duration)]
    client = ["--zenoh-mode", "client", "--connect", host.client_endpoint]
    out: dict[str, list[str]] = {"router": ["router", "--zenoh-config", "secrets/router.json5"]}
    if host.world:
        world = ["world", *common, "--out", f"runs/{dep.run_id}", *client,
                 "--zenoh-config", "secrets/world.json5", "--no-progress"]
        out["world"] = world
    for g in host.groups:
        name = agent_identity_name(g)
        out[name] = ["agent", *common, *(x for a in g for x in ("--id", str(a))), *client,
                     "--zenoh-config", f"secrets/{name}.json5", "--on-world-loss", "wait"]
    if host.groups:
        out["restarter"] = ["restarter", "--bundle", "bundle.json", "--run-id", dep.run_id,
                            *client, "--zenoh-config", f"secrets/restarter-{host.name}.json5"]
    return out


SCRIPT_TOKEN = re.compile(r"[A-Za-z0-9_@%+=:,./\[\]-]{1,512}")
"""The grammar of every value ``start.sh`` holds: run ids, host names, paths, numbers and
endpoints match it whole (``re.fullmatch``), so no value carries a space, a quote, a
``$``, a backtick or a control character; each is quoted besides."""


class ScriptTokenError(ValueError):
    """A value that would enter ``start.sh`` is not a token of :data:`SCRIPT_TOKEN`."""


def script_token(value: str) -> str:
    """``value``, quoted for ``sh``, if it is a token of :data:`SCRIPT_TOKEN`; else
    :class:`ScriptTokenError`."""
    if not isinstance(value, str) or not SCRIPT_TOKEN.fullmatch(value):
        raise ScriptTokenError(f"{value!r} may not enter start.sh: only letters, digits "
                               "and _@%+=:,./[]- are allowed")
    return shlex.quote(value)


def comment_text(text: str, limit: int = 80) -> str:
    """Free text (a scenario's name) for a ``#`` comment of a script: printable ASCII
    only (anything else, a newline or a carriage return above all, becomes ``?``)."""
    return "".join(c if " " <= c <= "~" else "?" for c in str(text)[:limit])


def start_script(dep: Deployment, host: Host) -> str:
    """``start.sh``: the router, then this host's processes; ends with them (exit code
    of the world on the world host; elsewhere the first agent process that failed, where
    SIGKILL, a crash fault's way of ending its agent, is not a failure), stopping the
    restarter and then the router last. SIGINT/SIGTERM stop all."""
    cmds = commands(dep, host)

    def q(argv: list[str]) -> str:
        return " ".join(script_token(a) for a in argv)

    lines = [
        "#!/bin/sh",
        f"# driftswarm deploy: host {script_token(host.name)} of run "
        f"{script_token(dep.run_id)} (scenario {comment_text(dep.scenario.name)}); "
        "written by driftswarm deploy",
        "# DS: how to call driftswarm (default: driftswarm on PATH)",
        "cd \"$(dirname \"$0\")\" || exit 2",
        'DS="${DS:-driftswarm}"',
        "pids=''",
        "restarter=''",
        "stop() { for p in $pids $restarter $router; do kill \"$p\" 2>/dev/null; done; }",
        "trap 'stop; wait; exit 130' INT TERM",
        f"$DS {q(cmds['router'])} &",
        "router=$!",
    ]
    for name, argv in cmds.items():
        if name == "router":
            continue
        var = {"world": "world=$!", "restarter": "restarter=$!"}.get(name, "pids=\"$pids $!\"")
        lines += [f"$DS {q(argv)} &", var]
    if host.world:
        lines += ["wait \"$world\"", "code=$?", "for p in $pids; do wait \"$p\"; done"]
    else:
        # a crash fault SIGKILLs its agent's process (137): planned, and in the world's
        # events; any other failure is this host's exit code
        lines += ["code=0", "for p in $pids; do",
                  "  wait \"$p\"; c=$?",
                  "  if [ \"$c\" -eq 137 ]; then",
                  "    echo \"driftswarm start.sh: agent process $p ended by SIGKILL (what a crash "
                  "fault does; the world's events say which agent)\" >&2",
                  "  elif [ \"$c\" -ne 0 ]; then code=$c; fi",
                  "done"]
    # the restarter last but the router: the agents it restarted end with the world's stop
    lines += ["[ -n \"$restarter\" ] && kill \"$restarter\" 2>/dev/null && wait \"$restarter\"",
              "kill \"$router\" 2>/dev/null", "wait \"$router\"", "exit $code", ""]
    return "\n".join(lines)


def write_bundles(dep: Deployment, out: Path) -> dict[str, Path]:
    """Write every host's bundle under ``out`` (see the module docstring).

    Returns
    -------
    dict of str to Path
        Host name → its bundle directory.
    """
    ca = Authority(f"driftswarm {dep.run_id} CA")
    dirs: dict[str, Path] = {}
    for host in dep.hosts.hosts:
        d = out / host.name
        d.mkdir(parents=True, exist_ok=True)
        ca.write_host(d / "tls", host.name, (host.address,))
        sec = d / "secrets"
        sec.mkdir(mode=0o700, exist_ok=True)
        os.chmod(sec, 0o700)
        write_private(sec / DICTIONARY, dictionary(dep, host))
        write_private(sec / "router.json5", json.dumps(router_document(dep, host), indent=1))
        for ident in dep.identities[host.name]:
            write_private(sec / f"{ident.name}.json5",
                           json.dumps(client_config([host.client_endpoint], ident), indent=1))
        shutil.copyfile(dep.scenario.path, d / "scenario.toml")
        script = d / "start.sh"
        script.write_text(start_script(dep, host))
        script.chmod(0o755)
        (d / "bundle.json").write_text(json.dumps(summary(dep, host), indent=1) + "\n")
        dirs[host.name] = d
    return dirs


def summary(dep: Deployment, host: Host) -> dict[str, Any]:
    """``bundle.json``: what this bundle runs, and where everything else runs (no secrets)."""
    return {
        "run_id": dep.run_id, "scenario": dep.scenario.name, "host": host.name,
        "mode": dep.mode, "speed": dep.speed,
        "world": dep.hosts.world.name,
        "hosts": [{"name": h.name, "address": h.address, "agents": list(h.agents),
                   "router": h.router_endpoint} for h in dep.hosts.hosts],
        "identities": [i.name for i in dep.identities[host.name]],
        "commands": {k: ["driftswarm", *v] for k, v in commands(dep, host).items()},
        "tool": {"inject": ["driftswarm", "inject", "--run-id", dep.run_id, "--connect",
                            host.client_endpoint, "--zenoh-config",
                            f"secrets/tool-{host.name}.json5"],
                 "viz": ["driftswarm", "viz", "--scenario", "scenario.toml", "--run-id",
                         dep.run_id, "--connect", host.client_endpoint, "--zenoh-config",
                         f"secrets/viewer-{host.name}.json5"]},
    }


def main(argv: list[str]) -> int:
    """``driftswarm deploy SCENARIO --hosts HOSTS.toml --out DIR [--mode ...]``."""
    from driftswarm.deploy.launch_plan import fresh_run_id
    from driftswarm.schema.keys import check_run_id
    from driftswarm.schema.scenario import load_scenario, override_run
    from driftswarm.theory.model import check_scenario

    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="driftswarm deploy",
                                 description="write one bundle per host of a deployment")
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--hosts", required=True, metavar="HOSTS.toml",
                    help="which host runs the world and which agents")
    ap.add_argument("--out", required=True, metavar="DIR", help="bundles go to DIR/<host>/")
    ap.add_argument("--run-id", default="", help="run id (default: fresh)")
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                    help="lockstep: the world waits for every agent's command each tick; "
                         "realtime: it steps on the wall clock")
    ap.add_argument("--speed", type=float, default=1.0,
                    help="realtime: simulation seconds per wall second")
    ap.add_argument("--duration", type=float, help="override run.duration (s)")
    args = ap.parse_args(argv)
    if not args.speed > 0:
        ap.error("--speed must be > 0")
    scen = check_scenario(override_run(load_scenario(args.scenario), duration=args.duration))
    hosts = load_hosts(args.hosts, scen)
    try:
        run_id = check_run_id(args.run_id) if args.run_id else fresh_run_id(scen.name)
    except ValueError as exc:
        ap.error(str(exc))
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        print(f"driftswarm deploy: error: --out {out} is not empty; choose a new directory "
              "(bundles hold fresh credentials and must not mix with old ones)",
              file=sys.stderr)
        return 2
    dep = plan_deployment(scen, hosts, run_id, args.mode, args.speed, args.duration)
    try:
        for h in hosts.hosts:  # every start.sh is made of tokens: checked before writing
            start_script(dep, h)
    except ScriptTokenError as exc:
        print(f"driftswarm deploy: error: {exc}", file=sys.stderr)
        return 2
    dirs = write_bundles(dep, out)
    for name, d in dirs.items():
        h = next(x for x in hosts.hosts if x.name == name)
        what = ["world"] if h.world else []
        if h.agents:
            what.append(f"agents {_ids(h.agents)}")
        print(f"{d}: host {name} ({h.address}): router + {', '.join(what) or 'tools only'}")
    print(f"run {run_id}: copy each directory to its host and run its start.sh there "
          "(world host last or first: everyone waits for everyone)")
    return 0


def _ids(ids: tuple[int, ...]) -> str:
    from driftswarm.deploy.hosts import _ranges

    return _ranges(list(ids))
