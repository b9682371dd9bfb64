"""Per-run identities, credentials and the default-deny access-control policy of a run.

Pure: no zenoh import. It builds Zenoh configuration *documents* (plain dicts, written
as JSON, which is valid JSON5) and writes them under the run directory; the processes
load them with ``--zenoh-config``.

How a run is secured (``driftswarm run`` without ``--insecure``)
----------------------------------------------------------------
- Every process has its own identity: ``world``, one ``agent-<first id>`` per agent
  *process* (owning the agent ids it hosts), ``viewer``, ``tool`` (for
  ``driftswarm inject``) and ``restarter`` (the launcher's own session). Each has a fresh
  random password (:func:`secrets.token_urlsafe`, 192 bits).
- The world's session is the run's router. Its configuration (``world.json5``) holds
  its ``listen`` endpoint, a user/password dictionary (``users.txt``, ``user:password``
  lines) for Zenoh's ``transport/auth/usrpwd``, and an ``access_control`` policy with
  ``default_permission: "deny"``. Every other identity gets a client configuration
  (``<identity>.json5``: connect endpoint, its own user and password).
- All of it lives in ``<run>/secrets/`` (mode 0700), each file mode 0600. Credentials go
  to each process through its file, never through argv.

What the policy allows (``P`` = ``driftswarm/<run>``), and nothing else
---------------------------------------------------------------------
=========== ================================================================================
identity    may
=========== ================================================================================
world       put ``P/world/{state,control,events}``; token ``P/world/alive``; subscribe ``P/**``
            (delivered: the agents' ``cmd``/``events``); watch ``P/agent/*/alive``,
            ``P/host/*/alive/*``, ``P/viewer/alive``; serve ``P/world/info``; query
            ``P/agent/*/info``
agent-<i>   for each hosted agent a: put ``P/agent/a/{cmd,events}``; token
            ``P/agent/a/alive`` (and, as hosting process h, ``P/host/h/alive/a``); serve
            ``P/agent/a/{info,inject}``; subscribe ``P/world/state``, ``P/world/control``;
            watch ``P/world/alive``
viewer      subscribe ``P/**`` (delivered: every key of the layout); token
            ``P/viewer/alive``; watch ``P/world/alive``; nothing else (read-only)
tool        query ``P/agent/a/inject`` for every agent a, and receive the replies
restarter   subscribe ``P/world/events``
=========== ================================================================================

Zenoh facts this relies on (checked with eclipse-zenoh 1.10.2, Python, on loopback)
------------------------------------------------------------------------------------
- ``transport/auth/usrpwd``: a router with only ``dictionary_file`` (no user/password
  of its own) accepts a client whose ``user``/``password`` is a line of that file, and
  refuses a client without credentials, with a wrong password or with an unknown user.
  A refused client sees only "Unable to connect ... Timeout!" after its
  ``connect/timeout_ms``, the same as when no router listens.
- ``access_control`` in a router session filters only what crosses its transports:
  ``ingress`` rules are checked on what a remote session sends to the router,
  ``egress`` rules on what the router sends to a remote session, the subject being
  that remote session (here: matched by ``usernames``). The router's own local
  session (the world) is no subject: nothing it sends or receives locally is
  checked, but what it sends to a client passes that client's egress rules.
- A rule matches a message only when one of its ``key_exprs`` *includes* the message's
  key expression: a subscriber declared on ``P/**`` needs a ``declare_subscriber``
  rule on ``P/**`` (``P/world/state`` does not match it), and a query on
  ``P/agent/*/info`` reaches agent a's queryable only if a's ``egress`` ``query``
  rule includes ``P/agent/*/info``.
- What each exchange needs, by role of the remote session:
  put: ``put`` ingress at the publisher; delivered to a subscriber: ``declare_subscriber``
  ingress and ``put`` egress at the subscriber. A *declared* publisher
  (``declare_publisher``) in a client sends nothing until the router has announced a
  matching subscriber to it, so it also needs ``declare_subscriber`` egress on the
  subscriber's key expression (the world's ``P/**``): without it, 0 of its puts arrive
  (``session.put`` does not need it). Query: ``query`` ingress at the querier,
  ``reply`` egress at the querier; queryable: ``declare_queryable`` ingress, ``query``
  egress, ``reply`` ingress. Liveliness token: ``liveliness_token`` ingress at the
  declarer; seen by a liveliness subscriber (with or without ``history``):
  ``declare_liveliness_subscriber`` ingress and ``liveliness_token`` egress at it
  (no ``liveliness_query`` rule is needed for ``history=True``); the token's
  undeclaration (the subscriber's DELETE) passes the same rules.
- A refused declaration is dropped silently: the session gets no error, its subscriber
  or queryable just never receives anything through the router. But a client delivers
  what the router does send it to *every* matching subscriber of its own: a refused
  subscriber on ``P/**`` in a session whose ``P/world/state`` subscriber is allowed
  still sees those states (and nothing else).
- A subject lists ``usernames``, ``cert_common_names`` and ``interfaces``; Zenoh
  matches the Cartesian product: OR within a list, AND across lists, an omitted list
  matches anything.
- ``cert_common_names`` works with mTLS (checked with a client, not yet router to
  router): a router listening on ``tls/localhost:PORT`` with ``transport/link/tls``
  ``root_ca_certificate``, ``listen_certificate``/``listen_private_key`` and
  ``enable_mtls: true``, and clients with ``connect_certificate``/``connect_private_key``
  (certificates made with ``cryptography``, CN = the subject's name, SAN = localhost):
  a client whose CN the subject names delivered 5 of 5 puts it was granted, another
  client of the same CA 0 of 5, and a client whose certificate another CA signed was
  refused (the same "Timeout!" as a refused password).
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from driftswarm.runtime.bus import ROUTER_REACHABLE
from driftswarm.schema.keys import Keys

MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")
"""The message kinds of Zenoh 1.x ``access_control`` rules."""
FLOWS = ("ingress", "egress")
"""``ingress``: what the router accepts from the subject; ``egress``: what it delivers to it."""
SECRETS_DIR = "secrets"
"""The credentials' folder inside a run directory (mode 0700)."""
DICTIONARY = "users.txt"
"""The router's ``usrpwd`` dictionary, ``user:password`` lines (mode 0600)."""
PASSWORD_BYTES = 24
"""Random bytes in each password (192 bits; URL-safe base64 text)."""


@dataclass(frozen=True)
class Subject:
    """Who a :class:`Grant` is for, as Zenoh's ACL ``subjects`` entry matches it.

    Within a list any entry matches (OR); across lists all must (AND); an empty list
    matches anything, so give at least one of ``usernames`` and ``cert_common_names``.

    Attributes
    ----------
    id : str
        Unique within a policy.
    usernames : tuple of str
        ``transport/auth/usrpwd`` users.
    cert_common_names : tuple of str
        Common names of TLS client certificates (mTLS links, e.g. router to router).
    interfaces : tuple of str
        Local network interfaces the link goes through.
    """

    id: str
    usernames: tuple[str, ...] = ()
    cert_common_names: tuple[str, ...] = ()
    interfaces: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (self.usernames or self.cert_common_names):
            raise ValueError(f"subject {self.id!r} names no user and no certificate: "
                             "it would match every session")

    def to_json(self) -> dict[str, Any]:
        """The ``access_control.subjects`` entry."""
        out: dict[str, Any] = {"id": self.id}
        for name in ("usernames", "cert_common_names", "interfaces"):
            if getattr(self, name):
                out[name] = list(getattr(self, name))
        return out


KeyMap = Mapping[str, tuple[str, ...]]


@dataclass(frozen=True)
class Grant:
    """What one subject may do, per flow and message kind: the key expressions allowed.

    Attributes
    ----------
    subject : Subject
    ingress : mapping of str to tuple of str
        Message kind → key expressions the router accepts *from* the subject.
    egress : mapping of str to tuple of str
        Message kind → key expressions the router delivers *to* the subject.
    """

    subject: Subject
    ingress: KeyMap = field(default_factory=dict)
    egress: KeyMap = field(default_factory=dict)

    def __post_init__(self) -> None:
        for flow in (self.ingress, self.egress):
            bad = set(flow) - set(MESSAGES)
            if bad:
                raise ValueError(f"unknown message kinds {sorted(bad)} (known: {MESSAGES})")

    def allowed(self, flow: str, message: str) -> tuple[str, ...]:
        """The key expressions allowed for ``message`` on ``flow``."""
        return tuple((self.ingress if flow == "ingress" else self.egress).get(message, ()))


def grant(subject: Subject, *, put: Iterable[str] = (), subscribe: Iterable[str] = (),
          receive: Iterable[str] | None = None, serve: Iterable[str] = (),
          queried_on: Iterable[str] | None = None, query: Iterable[str] = (),
          replies: Iterable[str] | None = None, token: Iterable[str] = (),
          watch: Iterable[str] = (), subscribers: Iterable[str] | None = None) -> Grant:
    """A :class:`Grant` from what a session does, with the rules each action needs.

    Parameters
    ----------
    subject : Subject
    put : iterable of str
        Keys it may publish on (``put`` ingress).
    subscribe : iterable of str
        Key expressions it may declare subscribers on (``declare_subscriber`` ingress).
    receive : iterable of str, optional
        Keys the router may deliver publications on (``put`` egress); default
        ``subscribe``.
    serve : iterable of str
        Key expressions of its queryables (``declare_queryable`` and ``reply``
        ingress).
    queried_on : iterable of str, optional
        Key expressions of the queries the router may forward to those queryables
        (``query`` egress); default ``serve``.
    query : iterable of str
        Key expressions it may query (``query`` ingress).
    replies : iterable of str, optional
        Keys of the replies the router may deliver to it (``reply`` egress); default
        ``query``.
    token : iterable of str
        Liveliness tokens it may declare (``liveliness_token`` ingress).
    watch : iterable of str
        Liveliness key expressions it may subscribe to (``declare_liveliness_subscriber``
        ingress) and see tokens on (``liveliness_token`` egress).
    subscribers : iterable of str, optional
        Key expressions of other sessions' subscribers the router may announce to it
        (``declare_subscriber`` egress); a declared publisher sends only once it knows
        of one. Default ``put``.
    """
    def keys(it: Iterable[str]) -> tuple[str, ...]:
        return tuple(dict.fromkeys(it))

    put, serve, query = keys(put), keys(serve), keys(query)
    subscribe, watch = keys(subscribe), keys(watch)
    ingress = {"put": put, "declare_subscriber": subscribe, "declare_queryable": serve,
               "reply": serve, "query": query, "liveliness_token": keys(token),
               "declare_liveliness_subscriber": watch}
    egress = {"put": keys(subscribe if receive is None else receive),
              "query": keys(serve if queried_on is None else queried_on),
              "reply": keys(query if replies is None else replies), "liveliness_token": watch,
              "declare_subscriber": keys(put if subscribers is None else subscribers)}
    return Grant(subject, {k: v for k, v in ingress.items() if v},
                 {k: v for k, v in egress.items() if v})


def union(subject: Subject, grants: Iterable[Grant]) -> Grant:
    """One grant for ``subject`` allowing everything the given grants allow (e.g. a
    router's link that carries several agent processes)."""
    flows: dict[str, dict[str, dict[str, None]]] = {"ingress": {}, "egress": {}}
    for g in grants:
        for flow, km in (("ingress", g.ingress), ("egress", g.egress)):
            for msg, exprs in km.items():
                flows[flow].setdefault(msg, {}).update(dict.fromkeys(exprs))
    return Grant(subject, {m: tuple(k) for m, k in flows["ingress"].items()},
                 {m: tuple(k) for m, k in flows["egress"].items()})


def access_control(grants: Sequence[Grant]) -> dict[str, Any]:
    """Zenoh's ``access_control`` section: default deny, one ``allow`` rule per
    (subject, flow, message kind), one policy per subject.

    Raises
    ------
    ValueError
        Two grants with the same subject id.
    """
    ids = [g.subject.id for g in grants]
    if len(set(ids)) != len(ids):
        raise ValueError(f"subject ids must be unique: {ids}")
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for g in grants:
        mine = []
        for flow in FLOWS:
            for msg in MESSAGES:
                exprs = g.allowed(flow, msg)
                if exprs:
                    rid = f"{g.subject.id}/{flow}/{msg}"
                    rules.append({"id": rid, "permission": "allow", "flows": [flow],
                                  "messages": [msg], "key_exprs": sorted(exprs)})
                    mine.append(rid)
        if mine:
            policies.append({"id": g.subject.id, "rules": mine, "subjects": [g.subject.id]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": [g.subject.to_json() for g in grants], "policies": policies}


# --- the run's roles ------------------------------------------------------------------------

def world_grant(keys: Keys, ids: Sequence[int], subject: Subject) -> Grant:
    """The world (needed when it joins a router as a client; as the router it is exempt)."""
    p = keys.prefix
    put = [keys.world_state, f"{keys.world_state}/*", keys.world_control, keys.world_events]
    return grant(subject, put=put, subscribers=[*put, keys.everything],
                 token=[keys.world_alive], subscribe=[keys.everything],
                 receive=[*(k for a in ids for k in (keys.agent_cmd(a), keys.agent_events(a))),
                          f"{p}/host/*/cmd"],
                 watch=[keys.all_agent_alive, keys.all_host_alive, keys.viewer_alive],
                 serve=[keys.world_info],
                 query=[f"{p}/agent/*/info", f"{p}/host/*/info"])


def agent_grant(keys: Keys, hosted: Sequence[int], subject: Subject,
                host: int | None = None) -> Grant:
    """An agent process hosting ``hosted``: its own agents' keys, and the world's.

    ``host``: the process's index among the run's hosting processes, whose
    ``host/<h>/cmd`` batches and ``host/<h>/info`` are its own too. A process hosting
    several agents serves one queryable on ``agent/*/info`` and one on ``agent/*/inject``
    (one callback thread each instead of two per agent): it may declare those, but the
    router forwards to it only the queries on its own agents' keys, and takes from it
    only replies on those keys, so it can neither read nor answer another agent's.
    """
    p = keys.prefix
    world = [keys.world_state, f"{keys.world_state}/*", keys.world_control]
    own = [k for a in hosted for k in (keys.agent_info(a), keys.agent_inject(a))]
    put = [k for a in hosted for k in (keys.agent_cmd(a), keys.agent_events(a))]
    if host is not None:
        put.append(keys.host_cmd(host))
        own.append(keys.host_info(host))
    declared = [*own, f"{p}/agent/*/info", f"{p}/agent/*/inject"] if len(hosted) > 1 else own
    g = grant(subject, put=put, subscribers=[*put, keys.everything],  # the world's P/**
              token=[*(keys.agent_alive(a) for a in hosted),  # alone, or restarted alone
                     *(keys.host_alive(host, a) for a in hosted if host is not None)],
              subscribe=world,
              watch=[keys.world_alive], serve=declared,
              queried_on=[*own, f"{p}/agent/*/info", f"{p}/host/*/info"])  # the world asks all
    return Grant(g.subject, {**g.ingress, "reply": tuple(own)}, g.egress)


def viewer_grant(keys: Keys, ids: Sequence[int], subject: Subject) -> Grant:
    """A live viewer: reads every key of the layout, announces itself, sends nothing."""
    layout = [keys.world_state, f"{keys.world_state}/*", keys.world_control,
              keys.world_events, f"{keys.prefix}/host/*/cmd",
              *(k for a in ids for k in (keys.agent_cmd(a), keys.agent_events(a)))]
    return grant(subject, subscribe=[keys.everything], receive=layout, token=[keys.viewer_alive],
                 watch=[keys.world_alive])


def tool_grant(keys: Keys, ids: Sequence[int], subject: Subject) -> Grant:
    """``driftswarm inject``: may query each agent's ``inject``, nothing else."""
    return grant(subject, query=[keys.agent_inject(a) for a in ids])


def restarter_grant(keys: Keys, subject: Subject) -> Grant:
    """The launcher's restarter: reads the world's events, nothing else."""
    return grant(subject, subscribe=[keys.world_events])


@dataclass(frozen=True)
class Identity:
    """One process's credentials.

    Attributes
    ----------
    name : str
        Its user name, and the stem of its configuration file.
    role : str
        ``world``, ``agent``, ``viewer``, ``tool`` or ``restarter``.
    password : str
    agents : tuple of int
        The agent ids an ``agent`` identity hosts.
    """

    name: str
    role: str
    password: str = field(repr=False)
    agents: tuple[int, ...] = ()

    @property
    def subject(self) -> Subject:
        """The ACL subject matching this user."""
        return Subject(self.name, usernames=(self.name,))


@dataclass(frozen=True)
class RunAccess:
    """Every identity of one run and the policy that confines them.

    Attributes
    ----------
    keys : Keys
    ids : tuple of int
        The scenario's agent ids.
    identities : tuple of Identity
        ``world``, one ``agent-<first id>`` per agent process (in the order of the
        groups), ``viewer``, ``tool``, ``restarter``.
    """

    keys: Keys
    ids: tuple[int, ...]
    identities: tuple[Identity, ...]

    def get(self, name: str) -> Identity:
        """The identity called ``name``."""
        for ident in self.identities:
            if ident.name == name:
                return ident
        raise KeyError(name)

    def of_agent(self, agent: int) -> Identity:
        """The identity of the process hosting ``agent``."""
        for ident in self.identities:
            if agent in ident.agents:
                return ident
        raise KeyError(agent)

    def host_of(self, ident: Identity) -> int | None:
        """The hosting-process index of an ``agent`` identity (its group's position)."""
        agents = [i for i in self.identities if i.role == "agent"]
        return agents.index(ident) if ident in agents else None

    def grants(self) -> list[Grant]:
        """One grant per identity, in :attr:`identities` order."""
        out = []
        for ident in self.identities:
            subj = ident.subject
            if ident.role == "world":
                out.append(world_grant(self.keys, self.ids, subj))
            elif ident.role == "agent":
                out.append(agent_grant(self.keys, ident.agents, subj, self.host_of(ident)))
            elif ident.role == "viewer":
                out.append(viewer_grant(self.keys, self.ids, subj))
            elif ident.role == "tool":
                out.append(tool_grant(self.keys, self.ids, subj))
            else:
                out.append(restarter_grant(self.keys, subj))
        return out

    def policy(self) -> dict[str, Any]:
        """The router's ``access_control`` section."""
        return access_control(self.grants())

    def dictionary(self) -> str:
        """The ``usrpwd`` dictionary: one ``user:password`` line per identity."""
        return "".join(f"{i.name}:{i.password}\n" for i in self.identities)


def agent_identity_name(hosted: Sequence[int]) -> str:
    """``agent-<first hosted id>``."""
    return f"agent-{hosted[0]}"


def plan_access(run_id: str, groups: Sequence[Sequence[int]],
                password: Callable[[], str] | None = None) -> RunAccess:
    """Fresh identities for a run whose agent processes host ``groups``.

    Parameters
    ----------
    run_id : str
    groups : sequence of sequence of int
        The agent ids of each agent process (every scenario id exactly once).
    password : callable, optional
        Makes one password (default: :func:`secrets.token_urlsafe` of
        :data:`PASSWORD_BYTES` bytes).
    """
    make = password or (lambda: secrets.token_urlsafe(PASSWORD_BYTES))
    ids = tuple(a for g in groups for a in g)
    if len(set(ids)) != len(ids) or any(not g for g in groups):
        raise ValueError(f"each agent must be in exactly one non-empty group: {groups}")
    idents = [Identity("world", "world", make())]
    idents += [Identity(agent_identity_name(g), "agent", make(), tuple(g)) for g in groups]
    idents += [Identity(name, name, make()) for name in ("viewer", "tool", "restarter")]
    return RunAccess(Keys(run_id), ids, tuple(idents))


# --- configuration documents and files ---------------------------------------------------

def _no_scouting() -> dict[str, Any]:
    return {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config(listen: Sequence[str], dictionary_file: Path | None,
                  policy: Mapping[str, Any] | None) -> dict[str, Any]:
    """A router's zenoh configuration: ``listen``, scouting off, the ``usrpwd``
    dictionary and the ACL (either may be None: not enforced), and
    :data:`~driftswarm.runtime.bus.ROUTER_REACHABLE`."""
    conf: dict[str, Any] = {"mode": "router", "listen": {"endpoints": list(listen)},
                            "scouting": _no_scouting(),
                            "transport": {"unicast": dict(ROUTER_REACHABLE)}}
    if dictionary_file is not None:
        conf["transport"]["auth"] = {"usrpwd": {"dictionary_file": str(dictionary_file)}}
    if policy is not None:
        conf["access_control"] = dict(policy)
    return conf


def client_config(connect: Sequence[str], identity: Identity | None) -> dict[str, Any]:
    """A client's zenoh configuration: ``connect``, scouting off, its user and password."""
    conf: dict[str, Any] = {"mode": "client", "connect": {"endpoints": list(connect)},
                            "scouting": _no_scouting()}
    if identity is not None:
        conf["transport"] = {"auth": {"usrpwd": {"user": identity.name,
                                                 "password": identity.password}}}
    return conf


def secrets_dir(run_dir: Path) -> Path:
    """``<run_dir>/secrets``."""
    return Path(run_dir) / SECRETS_DIR


def config_path(run_dir: Path, name: str) -> Path:
    """``<run_dir>/secrets/<name>.json5``: the zenoh configuration of identity ``name``."""
    return secrets_dir(run_dir) / f"{name}.json5"


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` with mode 0600, replacing it atomically."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def write_run_secrets(run_dir: Path, access: RunAccess, endpoint: str) -> dict[str, Path]:
    """Write the run's credentials and configurations under ``<run_dir>/secrets``.

    The folder is created (or reset to) mode 0700, every file mode 0600: the router's
    dictionary ``users.txt``, the world's router configuration ``world.json5`` (listening
    on ``endpoint``, with the dictionary and :meth:`RunAccess.policy`), and one client
    configuration ``<name>.json5`` per other identity, connecting to ``endpoint``.

    Returns
    -------
    dict of str to Path
        Identity name → its configuration file (absolute).
    """
    d = secrets_dir(Path(run_dir).resolve())
    d.mkdir(mode=0o700, parents=True, exist_ok=True)
    if d.is_symlink() or not d.is_dir():
        raise OSError(f"{d} is not a directory")
    os.chmod(d, 0o700)
    dictionary = d / DICTIONARY
    write_private(dictionary, access.dictionary())
    policy = access.policy()
    out: dict[str, Path] = {}
    for ident in access.identities:
        conf = router_config([endpoint], dictionary, policy) if ident.role == "world" \
            else client_config([endpoint], ident)
        path = config_path(d.parent, ident.name)
        write_private(path, json.dumps(conf, indent=1) + "\n")
        out[ident.name] = path
    return out
