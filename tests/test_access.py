"""The run's identities, credentials and access-control policy (deploy.access), pure: no
Zenoh session is opened here (tests/test_acl.py puts the policy in a real router)."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest

from driftswarm.deploy.access import (
    DICTIONARY,
    FLOWS,
    MESSAGES,
    Grant,
    Subject,
    access_control,
    config_path,
    grant,
    plan_access,
    union,
    write_run_secrets,
)

RUN = "r-acl"
P = f"driftswarm/{RUN}"


def _includes(expr: str, key: str) -> bool:
    """Whether key expression ``expr`` includes the concrete key ``key`` (``*`` one chunk,
    ``**`` any number of chunks)."""
    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])

    return match(expr.split("/"), key.split("/"))


def _rules_of(policy: dict, user: str) -> dict[tuple[str, str], list[str]]:
    """(flow, message) → key expressions allowed to the subject whose usernames hold ``user``."""
    subjects = {s["id"] for s in policy["subjects"] if user in s.get("usernames", [])}
    rule_ids = {r for p in policy["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    out: dict[tuple[str, str], list[str]] = {}
    for r in policy["rules"]:
        if r["id"] in rule_ids:
            assert r["permission"] == "allow"
            for flow in r["flows"]:
                for msg in r["messages"]:
                    out.setdefault((flow, msg), []).extend(r["key_exprs"])
    return out


def _allowed(policy: dict, user: str, flow: str, msg: str, key: str) -> bool:
    return any(_includes(e, key) for e in _rules_of(policy, user).get((flow, msg), []))


@pytest.fixture
def access():  # type: ignore[no-untyped-def]
    return plan_access(RUN, [[1, 2], [3], [5]])


def test_identities_per_process_with_fresh_distinct_passwords(access) -> None:  # type: ignore[no-untyped-def]
    names = [i.name for i in access.identities]
    assert names == ["world", "agent-1", "agent-3", "agent-5", "viewer", "tool", "restarter"]
    assert access.of_agent(2).name == "agent-1" and access.of_agent(2).agents == (1, 2)
    pws = [i.password for i in access.identities]
    assert len(set(pws)) == len(pws) and all(len(p) >= 32 for p in pws)
    again = plan_access(RUN, [[1, 2], [3], [5]])
    assert not set(pws) & {i.password for i in again.identities}
    assert all(i.password not in repr(i) for i in access.identities)
    lines = access.dictionary().splitlines()
    assert lines == [f"{i.name}:{i.password}" for i in access.identities]
    with pytest.raises(ValueError):
        plan_access(RUN, [[1], [1]])


def test_default_deny_and_nothing_outside_the_run(access) -> None:  # type: ignore[no-untyped-def]
    pol = access.policy()
    assert pol["enabled"] is True and pol["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in pol["rules"])
    for r in pol["rules"]:
        assert set(r["flows"]) <= set(FLOWS) and set(r["messages"]) <= set(MESSAGES)
        for e in r["key_exprs"]:
            assert e == f"{P}/**" or e.startswith(f"{P}/"), e
    for user in [i.name for i in access.identities]:
        for msg in MESSAGES:
            for key in ("elsewhere/x", "driftswarm/other-run/agent/1/cmd"):
                assert not _allowed(pol, user, "ingress", msg, key), (user, msg, key)
            # inside the run, outside its layout: nobody sends (the world and the viewer
            # subscribe to P/**, which includes it, but nothing can arrive there)
            if msg not in ("declare_subscriber", "declare_liveliness_subscriber"):
                assert not _allowed(pol, user, "ingress", msg, f"{P}/junk/x"), (user, msg)
            if msg != "declare_subscriber":  # announcing P/** subscribers to publishers
                assert not _allowed(pol, user, "egress", msg, f"{P}/junk/x"), (user, msg)


def test_an_agent_process_puts_only_its_own_agents_keys(access) -> None:  # type: ignore[no-untyped-def]
    pol = access.policy()
    for a in (1, 2):
        for k in ("cmd", "events"):
            assert _allowed(pol, "agent-1", "ingress", "put", f"{P}/agent/{a}/{k}")
        assert _allowed(pol, "agent-1", "ingress", "liveliness_token", f"{P}/agent/{a}/alive")
        # as hosting process 0 its agents' tokens go under its block, not another's
        assert _allowed(pol, "agent-1", "ingress", "liveliness_token", f"{P}/host/0/alive/{a}")
        assert not _allowed(pol, "agent-1", "ingress", "liveliness_token", f"{P}/host/1/alive/{a}")
        assert _allowed(pol, "world", "ingress", "declare_liveliness_subscriber",
                        f"{P}/host/*/alive/*")
        assert _allowed(pol, "agent-1", "ingress", "declare_queryable", f"{P}/agent/{a}/inject")
    assert not _allowed(pol, "agent-1", "ingress", "liveliness_token", f"{P}/host/0/alive/3")
    assert not _allowed(pol, "agent-1", "ingress", "liveliness_token", f"{P}/agent/3/alive")
    for k in ("cmd", "events", "alive", "info"):
        assert not _allowed(pol, "agent-3", "ingress", "put", f"{P}/agent/5/{k}")
    puts = _rules_of(pol, "agent-3")[("ingress", "put")]
    # its agent's keys and its own process's batches (it is hosting process 1)
    assert sorted(puts) == [f"{P}/agent/3/cmd", f"{P}/agent/3/events", f"{P}/host/1/cmd"]
    assert not _allowed(pol, "agent-3", "ingress", "put", f"{P}/host/0/cmd")
    # it subscribes to the world's keys only: not to other agents' commands
    subs = _rules_of(pol, "agent-3")[("ingress", "declare_subscriber")]
    assert sorted(subs) == [f"{P}/world/control", f"{P}/world/state", f"{P}/world/state/*"]
    # agent-1 hosts 1 and 2 behind one wildcard queryable: the router forwards it only
    # their queries, and takes only their replies
    assert _allowed(pol, "agent-1", "ingress", "declare_queryable", f"{P}/agent/*/inject")
    assert _allowed(pol, "agent-1", "egress", "query", f"{P}/agent/2/inject")
    assert not _allowed(pol, "agent-1", "egress", "query", f"{P}/agent/3/inject")
    assert _allowed(pol, "agent-1", "ingress", "reply", f"{P}/agent/2/inject")
    assert not _allowed(pol, "agent-1", "ingress", "reply", f"{P}/agent/3/inject")
    assert not _allowed(pol, "agent-3", "ingress", "declare_queryable", f"{P}/agent/*/inject")
    assert not _allowed(pol, "agent-3", "egress", "put", f"{P}/agent/5/cmd")
    # nor may it query anyone
    assert ("ingress", "query") not in _rules_of(pol, "agent-3")


def test_only_the_world_puts_world_keys(access) -> None:  # type: ignore[no-untyped-def]
    pol = access.policy()
    for k in ("state", "control", "events"):
        key = f"{P}/world/{k}"
        who = [i.name for i in access.identities if _allowed(pol, i.name, "ingress", "put", key)]
        assert who == ["world"], (key, who)
    who = [i.name for i in access.identities
           if _allowed(pol, i.name, "ingress", "liveliness_token", f"{P}/world/alive")]
    assert who == ["world"]


def test_viewer_reads_everything_and_sends_nothing(access) -> None:  # type: ignore[no-untyped-def]
    rules = _rules_of(access.policy(), "viewer")
    ingress = {m for (f, m) in rules if f == "ingress"}
    assert ingress == {"declare_subscriber", "liveliness_token", "declare_liveliness_subscriber"}
    assert rules[("ingress", "liveliness_token")] == [f"{P}/viewer/alive"]
    # it watches the world's token only (a replacement world starts its ticks over)
    assert rules[("ingress", "declare_liveliness_subscriber")] == [f"{P}/world/alive"]
    assert rules[("egress", "liveliness_token")] == [f"{P}/world/alive"]
    for key in (f"{P}/world/state", f"{P}/agent/5/cmd", f"{P}/agent/1/events"):
        assert _allowed(access.policy(), "viewer", "egress", "put", key)


def test_tool_may_query_inject_only_and_restarter_reads_world_events_only(access) -> None:  # type: ignore[no-untyped-def]
    tool = _rules_of(access.policy(), "tool")
    assert set(tool) == {("ingress", "query"), ("egress", "reply")}
    assert sorted(tool[("ingress", "query")]) == [f"{P}/agent/{a}/inject" for a in (1, 2, 3, 5)]
    assert not _allowed(access.policy(), "tool", "ingress", "query", f"{P}/agent/3/info")
    rst = _rules_of(access.policy(), "restarter")
    assert rst == {("ingress", "declare_subscriber"): [f"{P}/world/events"],
                   ("egress", "put"): [f"{P}/world/events"]}


def test_generic_grants_by_certificate_and_union() -> None:
    a = grant(Subject("a", usernames=("ua",)), put=["x/a"])
    b = grant(Subject("b", usernames=("ub",)), put=["x/b"], subscribe=["x/s"])
    host = union(Subject("host-b", cert_common_names=("host-b.example",)), [a, b])
    assert host.allowed("ingress", "put") == ("x/a", "x/b")
    assert host.allowed("egress", "put") == ("x/s",)
    pol = access_control([host])
    assert pol["subjects"] == [{"id": "host-b", "cert_common_names": ["host-b.example"]}]
    assert {r["id"] for r in pol["rules"]} == set(pol["policies"][0]["rules"])
    with pytest.raises(ValueError, match="unique"):
        access_control([a, a])
    with pytest.raises(ValueError, match="every session"):
        Subject("anyone")
    with pytest.raises(ValueError, match="unknown message"):
        Grant(Subject("a", usernames=("ua",)), {"publish": ("x",)})


def test_secrets_are_private_files_and_valid_configs(access, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    import zenoh

    run_dir = tmp_path / "run"
    paths = write_run_secrets(run_dir, access, "tcp/127.0.0.1:20001")
    d = run_dir / "secrets"
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    files = sorted(p.name for p in d.iterdir())
    assert files == sorted([DICTIONARY, *(f"{i.name}.json5" for i in access.identities)])
    for p in d.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600, p
    assert (d / DICTIONARY).read_text() == access.dictionary()
    world = json.loads(paths["world"].read_text())
    assert world["mode"] == "router" and world["listen"]["endpoints"] == ["tcp/127.0.0.1:20001"]
    assert world["access_control"] == access.policy()
    assert world["transport"]["auth"]["usrpwd"] == {"dictionary_file": str(d / DICTIONARY)}
    agent = json.loads(config_path(run_dir, "agent-3").read_text())
    ident = access.get("agent-3")
    assert agent["transport"]["auth"]["usrpwd"] == {"user": "agent-3", "password": ident.password}
    assert agent["mode"] == "client" and agent["connect"]["endpoints"] == ["tcp/127.0.0.1:20001"]
    for p in paths.values():  # zenoh takes every file as it is
        zenoh.Config.from_file(str(p))
    # written again (a second run in the same directory): fresh secrets, same modes
    other = plan_access(RUN, [[1, 2], [3], [5]])
    write_run_secrets(run_dir, other, "tcp/127.0.0.1:20002")
    assert (d / DICTIONARY).read_text() == other.dictionary()
    assert sorted(p.name for p in d.iterdir()) == files
