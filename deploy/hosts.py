"""``HOSTS.toml``: which machine runs what, for ``driftswarm deploy``.

A hosts file names each host, its address, which agents it hosts, and where the world
runs::

    world = "a"                  # the host that runs the world (and records)

    [[hosts]]
    name = "a"
    address = "10.77.0.1"        # where the other hosts' routers reach this one

    [[hosts]]
    name = "b"
    address = "10.77.0.2"
    agents = [1, 2, 3, 4]        # agent ids ...

    [[hosts]]
    name = "c"
    address = "10.77.0.3"
    agents = 5                   # ... or a count: the next 5 unassigned ids, in scenario order
    agents_per_process = 5       # optional (default 1: one OS process per agent)

Optional top-level keys: ``router_port`` (TLS port every router listens on for the
other routers, default :data:`ROUTER_PORT`) and ``client_port`` (loopback port on which
a host's router serves its own processes, default :data:`CLIENT_PORT`); a host may
override either, and may list ``connect`` endpoints its router dials instead of the world
host's router (e.g. a ``driftswarm delay-proxy``). Every agent of the scenario is hosted
exactly once. Any problem is a :class:`~driftswarm.schema.validate.ScenarioError` naming
the file, the field and the fix (one line and exit code 2 on the command line).
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from driftswarm.schema.scenario import Scenario
from driftswarm.schema.validate import Reader, ScenarioError

ROUTER_PORT = 7447
"""Default TLS port of the router-to-router links."""
CLIENT_PORT = 7448
"""Default loopback port on which a host's router serves that host's processes."""

_NAME = re.compile(r"[a-z][a-z0-9-]{0,30}")
_TOP = ("world", "router_port", "client_port", "hosts")
_HOST = ("name", "address", "agents", "agents_per_process", "router_port", "client_port",
         "connect")


@dataclass(frozen=True)
class Host:
    """One machine of a deployment.

    Attributes
    ----------
    name : str
        Lower-case name (``[a-z][a-z0-9-]*``): the router's TLS certificate common name.
    address : str
        IP address (or DNS name) at which the other routers reach this one.
    agents : tuple of int
        The agent ids this host runs, in scenario order.
    agents_per_process : int
        How many of them each OS process hosts.
    router_port, client_port : int
        TLS port for routers; loopback port for this host's own processes.
    world : bool
        This host runs the world.
    connect : tuple of str
        Endpoints this host's router dials instead of the world host's router (e.g. a
        ``driftswarm delay-proxy`` in front of it); empty: the world host's router.
    """

    name: str
    address: str
    agents: tuple[int, ...]
    agents_per_process: int
    router_port: int
    client_port: int
    world: bool
    connect: tuple[str, ...] = ()

    @property
    def groups(self) -> list[list[int]]:
        """The agent ids of each agent process of this host."""
        k = self.agents_per_process
        ids = list(self.agents)
        return [ids[i:i + k] for i in range(0, len(ids), k)]

    @property
    def router_endpoint(self) -> str:
        """``tls/<address>:<router_port>`` (IPv6 addresses bracketed)."""
        addr = f"[{self.address}]" if ":" in self.address else self.address
        return f"tls/{addr}:{self.router_port}"

    @property
    def client_endpoint(self) -> str:
        """``tcp/127.0.0.1:<client_port>``."""
        return f"tcp/127.0.0.1:{self.client_port}"


@dataclass(frozen=True)
class Hosts:
    """A validated hosts file.

    Attributes
    ----------
    path : str
    hosts : tuple of Host
        In file order.
    """

    path: str
    hosts: tuple[Host, ...]

    @property
    def world(self) -> Host:
        """The host that runs the world."""
        return next(h for h in self.hosts if h.world)

    def host_of(self, agent: int) -> Host:
        """The host that runs ``agent``."""
        return next(h for h in self.hosts if agent in h.agents)


def _port(r: Reader, obj: Any, fld: str) -> int:
    port = r.integer(obj, fld, minimum=1)
    if port > 65535:
        raise r.fail(fld, f"must be a TCP port (1-65535), got {port}")
    return port


def _address(r: Reader, obj: Any, fld: str) -> str:
    if not isinstance(obj, str) or not obj.strip():
        raise r.fail(fld, 'must be an IP address or host name string, e.g. "10.0.0.2"')
    text = obj.strip()
    try:
        ip = ipaddress.ip_address(text)
    except ValueError:
        if not re.fullmatch(r"[A-Za-z0-9.-]{1,253}", text):
            raise r.fail(fld, f"{text!r} is neither an IP address nor a host name") from None
        return text
    if not re.fullmatch(r"[0-9A-Fa-f.:]{2,45}", text):  # no IPv6 scope (free text)
        raise r.fail(fld, f"{text!r}: give the address without a scope ({ip.compressed})")
    return text


def _endpoints(r: Reader, obj: Any, fld: str) -> tuple[str, ...]:
    if not isinstance(obj, list) or not all(isinstance(e, str) and re.fullmatch(
            r"tls/(\[[0-9A-Fa-f:.]{2,45}\]|[A-Za-z0-9.-]{1,253}):\d{1,5}", e) for e in obj):
        raise r.fail(fld, 'must be a list of TLS endpoints, e.g. ["tls/10.0.0.1:7449"]')
    return tuple(obj)


def parse_hosts(doc: Any, scen: Scenario, path: str = "HOSTS.toml") -> Hosts:
    """Validate a parsed hosts document against a scenario.

    Parameters
    ----------
    doc : dict
        The parsed TOML.
    scen : Scenario
        Supplies the agent ids that must each be hosted once.
    path : str
        The file, for error messages.

    Raises
    ------
    ScenarioError
        Naming the file, the field and the fix.
    """
    r = Reader(path)
    top = r.table(doc, "(file)", _TOP)
    default_router = _port(r, top.get("router_port", ROUTER_PORT), "router_port")
    default_client = _port(r, top.get("client_port", CLIENT_PORT), "client_port")
    raw = top.get("hosts")
    if not isinstance(raw, list) or not raw:
        raise r.fail("hosts", "add at least one [[hosts]] table with name and address")
    names: list[str] = []
    entries: list[tuple[dict[str, Any], str]] = []
    for i, item in enumerate(raw):
        fld = f"hosts[{i}]"
        h = r.table(item, fld, _HOST)
        for need in ("name", "address"):
            if need not in h:
                raise r.fail(f"{fld}.{need}", f"missing; every host needs a {need}")
        name = h["name"]
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise r.fail(f"{fld}.name", "must be lower-case letters, digits and '-', "
                                        f"starting with a letter (at most 31), got {name!r}")
        if name in names:
            raise r.fail(f"{fld}.name", f"host {name!r} is listed twice; names must be unique")
        names.append(name)
        entries.append((h, fld))
    world = top.get("world")
    if world not in names:
        raise r.fail("world", f"must name the host that runs the world, one of "
                              f"{', '.join(repr(n) for n in names)}; got {world!r}")
    assigned = _assign(r, entries, scen)
    hosts = []
    for (h, fld), ids in zip(entries, assigned, strict=True):
        k = r.integer(h.get("agents_per_process", 1), f"{fld}.agents_per_process", minimum=1)
        hosts.append(Host(
            name=h["name"], address=_address(r, h["address"], f"{fld}.address"),
            agents=ids, agents_per_process=k,
            router_port=_port(r, h.get("router_port", default_router), f"{fld}.router_port"),
            client_port=_port(r, h.get("client_port", default_client), f"{fld}.client_port"),
            world=h["name"] == world, connect=_endpoints(r, h.get("connect", []),
                                                          f"{fld}.connect")))
    return Hosts(path, tuple(hosts))


def _assign(r: Reader, entries: list[tuple[dict[str, Any], str]], scen: Scenario
            ) -> list[tuple[int, ...]]:
    """Every host's agent ids: explicit lists first, then counts take the next free ids."""
    known = set(scen.ids)
    owner: dict[int, str] = {}
    out: list[tuple[int, ...] | int] = []
    for h, fld in entries:
        spec = h.get("agents", [])
        if isinstance(spec, bool) or not isinstance(spec, int | list):
            raise r.fail(f"{fld}.agents", "must be a list of agent ids or a count")
        if isinstance(spec, int):
            if spec < 0:
                raise r.fail(f"{fld}.agents", f"a count must be >= 0, got {spec}")
            out.append(spec)
            continue
        for j, aid in enumerate(spec):
            if isinstance(aid, bool) or not isinstance(aid, int) or aid not in known:
                raise r.fail(f"{fld}.agents[{j}]", f"{aid!r} is not an agent id of scenario "
                                                   f"{scen.name!r}")
            if aid in owner:
                raise r.fail(f"{fld}.agents[{j}]", f"agent {aid} is already hosted by "
                                                   f"{owner[aid]!r}; host each agent once")
            owner[aid] = h["name"]
        out.append(tuple(sorted(spec, key=scen.ids.index)))
    free = [aid for aid in scen.ids if aid not in owner]
    result: list[tuple[int, ...]] = []
    for (_h, fld), spec in zip(entries, out, strict=True):
        if isinstance(spec, int):
            if spec > len(free):
                raise r.fail(f"{fld}.agents", f"asks for {spec} agents but only {len(free)} "
                                              "are not hosted elsewhere")
            result.append(tuple(free[:spec]))
            free = free[spec:]
        else:
            result.append(spec)
    if free:
        raise r.fail("hosts", f"{len(free)} agents are hosted nowhere (ids "
                              f"{_ranges(free)}); add them to a host's agents")
    return result


def _ranges(ids: list[int]) -> str:
    """``1-4, 7, 9-12``: sorted ids as ranges."""
    ids = sorted(ids)
    parts: list[str] = []
    start = prev = ids[0]
    for x in [*ids[1:], None]:
        if x is not None and x == prev + 1:
            prev = x
            continue
        parts.append(str(start) if start == prev else f"{start}-{prev}")
        if x is not None:
            start = prev = x
    return ", ".join(parts)


def load_hosts(path: str | Path, scen: Scenario) -> Hosts:
    """Read and validate a hosts file (:func:`parse_hosts`); unreadable files and TOML
    syntax errors are :class:`ScenarioError` too."""
    import tomllib

    p = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(p, "(file)", f"cannot read: {exc.strerror or exc}") from exc
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(p, "(file)", f"invalid TOML: {exc}") from exc
    return parse_hosts(doc, scen, p)
