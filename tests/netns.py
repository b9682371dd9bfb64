"""Hosts for tests: Linux network namespaces joined through one bridge.

``Hosts({"a": "10.77.0.1", "b": "10.77.0.2"})`` creates, for a test, one namespace per
host (``ds<tag>-<name>``, with ``lo`` up and one veth ``eth0`` carrying the host's
address on 10.77.0.0/24) and one more namespace holding a bridge (``br0``) that every
host's veth peer is attached to. Nothing is created in the caller's own network
namespace. Processes start inside a host with :meth:`Hosts.start` (each in its own
process group, killed as a group at the end); :meth:`Hosts.link` cuts or restores one
host's link (``ip link set ... down/up`` on its bridge port). Leaving the context kills
every process group and deletes every namespace, which removes every link made.

Needs root and ``ip`` (iproute2); :func:`unavailable` says why a machine cannot.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import subprocess
import time
from pathlib import Path
from types import TracebackType
from typing import Any

PREFIX_LEN = 24
TCP_RETRIES2 = 3
"""Each host's ``net.ipv4.tcp_retries2``: a TCP connection whose sent data stays
unacknowledged through 3 retransmissions (about 3 s) is aborted. Zenoh 1.10 does not
close a link whose writer is blocked on a full socket, even once its lease has expired
(seen here: a router sending 100 states/s over a cut link kept the link, and the tokens
behind it, for the whole 7 s cut); the kernel's abort is what ends such a link. Linux's
default (15) takes about 15 minutes."""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def unavailable() -> str | None:
    """Why this machine cannot make test namespaces, or None when it can."""
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    name = f"ds{secrets.token_hex(3)}-probe"
    try:
        _ip("netns", "add", name)
    except (subprocess.CalledProcessError, OSError) as exc:
        err = getattr(exc, "stderr", b"") or b""
        return f"cannot create a network namespace: {err.decode().strip() or exc}"
    _ip("netns", "del", name)
    return None


def namespaces() -> set[str]:
    """Names of the network namespaces that exist now."""
    out = subprocess.run(["ip", "netns", "list"], check=True, capture_output=True,
                         text=True, timeout=10).stdout
    return {line.split()[0] for line in out.splitlines() if line.strip()}


class Hosts:
    """Namespaced hosts on one bridge, torn down on exit (see the module docstring).

    Parameters
    ----------
    addresses : dict of str to str
        Host name (``[a-z0-9]``, at most 6 characters) → IPv4 address on 10.77.0.0/24.
    """

    def __init__(self, addresses: dict[str, str]) -> None:
        self.addresses = dict(addresses)
        self.tag = secrets.token_hex(2)
        self.bridge_ns = f"ds{self.tag}-br"
        self.ns = {h: f"ds{self.tag}-{h}" for h in addresses}
        self.procs: list[subprocess.Popen[bytes]] = []

    def _port(self, host: str) -> str:
        return f"p{self.tag}{host}"  # the veth end in the bridge's namespace (<= 15 chars)

    def __enter__(self) -> Hosts:
        try:
            _ip("netns", "add", self.bridge_ns)
            _ip("-n", self.bridge_ns, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.bridge_ns, "link", "set", "br0", "up")
            for host, addr in self.addresses.items():
                ns = self.ns[host]
                _ip("netns", "add", ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                subprocess.run(["ip", "netns", "exec", ns, "sysctl", "-q", "-w",
                                f"net.ipv4.tcp_retries2={TCP_RETRIES2}"], check=True,
                               capture_output=True, timeout=10)
                _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name",
                    self._port(host), "netns", self.bridge_ns)
                _ip("-n", self.bridge_ns, "link", "set", self._port(host), "master", "br0")
                _ip("-n", self.bridge_ns, "link", "set", self._port(host), "up")
                _ip("-n", ns, "addr", "add", f"{addr}/{PREFIX_LEN}", "dev", "eth0")
                _ip("-n", ns, "link", "set", "eth0", "up")
        except BaseException:
            self.close()
            raise
        return self

    def start(self, host: str, argv: list[str], *, log: Path | None = None,
              cwd: Path | None = None, env: dict[str, str] | None = None
              ) -> subprocess.Popen[bytes]:
        """Start ``argv`` inside ``host``, in a new process group; output to ``log``."""
        out: Any = open(log, "ab") if log is not None else subprocess.DEVNULL
        try:
            proc = subprocess.Popen(["ip", "netns", "exec", self.ns[host], *argv],
                                    stdin=subprocess.DEVNULL, stdout=out,
                                    stderr=subprocess.STDOUT, cwd=cwd, env=env,
                                    process_group=0)
        finally:
            if log is not None:
                out.close()
        self.procs.append(proc)
        return proc

    def link(self, host: str, up: bool) -> None:
        """Cut (``up=False``) or restore ``host``'s link to the bridge."""
        _ip("-n", self.bridge_ns, "link", "set", self._port(host), "up" if up else "down")

    def kill_all(self) -> None:
        """SIGTERM every process group started here, SIGKILL what is left after 3 s."""
        for sig, wait in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 5.0)):
            for p in self.procs:
                if p.poll() is None:
                    try:
                        os.killpg(p.pid, sig)
                    except ProcessLookupError:
                        pass
            deadline = time.monotonic() + wait
            for p in self.procs:
                try:
                    p.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        for p in self.procs:  # a group may outlive its leader
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass

    def close(self) -> None:
        """Kill every process, delete every namespace (and with them every link)."""
        self.kill_all()
        for ns in [*self.ns.values(), self.bridge_ns]:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
