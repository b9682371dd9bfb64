"""Every router's TLS listener gets the handshake timeout of
:data:`~driftswarm.runtime.bus.TLS_HANDSHAKE_TIMEOUT_MS` (configuration only, no bus: the
measurements under idle connections are in docs/security.md)."""

from __future__ import annotations

import json
from pathlib import Path

from driftswarm.deploy.bundle import plan_deployment, router_document
from driftswarm.deploy.hosts import parse_hosts
from driftswarm.runtime.bus import (
    TLS_HANDSHAKE_TIMEOUT_MS,
    BusOptions,
    file_endpoints,
    reachable_listen,
    zenoh_config,
)
from driftswarm.schema.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SUFFIX = f"#tls_handshake_timeout_ms={TLS_HANDSHAKE_TIMEOUT_MS}"


def test_tls_listen_endpoints_get_the_handshake_timeout_and_nothing_else_changes() -> None:
    assert TLS_HANDSHAKE_TIMEOUT_MS > 10_000  # longer than zenoh's default, not shorter
    assert reachable_listen(["tls/10.0.0.1:7447", "tcp/127.0.0.1:7448",
                             "tls/[::1]:7449#tls_handshake_timeout_ms=5"]) == [
        "tls/10.0.0.1:7447" + SUFFIX, "tcp/127.0.0.1:7448",
        "tls/[::1]:7449#tls_handshake_timeout_ms=5"]  # its own configuration is kept


def test_driftswarm_router_and_a_deployments_router_config_carry_it(tmp_path: Path) -> None:
    conf = zenoh_config(BusOptions(mode="router", listen=("tls/127.0.0.1:7447",
                                                          "tcp/127.0.0.1:7448")))
    assert file_endpoints(conf, "listen") == ("tls/127.0.0.1:7447" + SUFFIX,
                                              "tcp/127.0.0.1:7448")
    client = zenoh_config(BusOptions(mode="client", connect=("tls/127.0.0.1:7447",)))
    assert file_endpoints(client, "connect") == ("tls/127.0.0.1:7447",)  # a dialer: as given
    scen = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    hosts = parse_hosts({"world": "a", "hosts": [
        {"name": "a", "address": "10.0.0.1"},
        {"name": "b", "address": "10.0.0.2", "agents": list(scen.ids)}]}, scen)
    dep = plan_deployment(scen, hosts, "tlsconf")
    for host in hosts.hosts:
        doc = router_document(dep, host)
        assert doc["listen"]["endpoints"] == [host.router_endpoint + SUFFIX,
                                              host.client_endpoint]
        assert all("#" not in e for e in doc["connect"]["endpoints"])
        # a router started from that file (start.sh) keeps it as it is
        path = tmp_path / f"{host.name}.json5"
        path.write_text(json.dumps(doc))
        loaded = zenoh_config(BusOptions(mode="router", config_file=str(path)))
        assert file_endpoints(loaded, "listen") == tuple(doc["listen"]["endpoints"])
