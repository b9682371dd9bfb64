"""``driftswarm router``: one Zenoh router per host (a Python session in router mode).

A Python session in ``router`` mode is a real Zenoh router: it routes, meshes with the
routers it connects to, authenticates (user/password, TLS certificates) and enforces an
``access_control`` policy. What it lacks is zenohd's plugins (REST, storage), which
driftswarm does not use. Everything comes from a JSON5 zenoh configuration file
(``driftswarm deploy`` writes one per host, ACL included), with the endpoint options on
top::

    driftswarm router --zenoh-config router.json5 [--listen EP ...] [--connect EP ...]

or by hand, piece by piece::

    driftswarm router --listen tls/10.0.0.1:7447 --listen tcp/127.0.0.1:7448 \\
        --connect tls/10.0.0.2:7447 --acl acl.json5 --users users.txt \\
        --tls-ca ca.pem --tls-cert a.pem --tls-key a.key

``--acl`` is the ``access_control`` section, ``--users`` a ``user:password`` file (one
per line, mode 0600: the identities this router admits), and the ``--tls-*`` files make
every TLS link mutual (both ends show a certificate from the same CA). A router without
users or without an ACL admits anyone: it refuses to start (one line, exit 2) unless
``--insecure`` is given. Without any
``--listen`` the router listens on nothing but what its file says (never zenoh's default
``tcp/[::]:7447``). The router prints one line once it is up and stops on SIGINT or
SIGTERM. A bad file or option is one line on stderr and exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from driftswarm.runtime.bus import BusOptions, add_connect_timeout_arg, open_parts, open_session
from driftswarm.runtime.helptext import HelpFormatter
from driftswarm.runtime.proc import stop_on_signals


def _read_json5(path: str, what: str) -> str:
    """The text of a JSON5 file given for ``what``; exit 2 with one line if unreadable."""
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        print(f"driftswarm router: error: {what} {path}: cannot read: {exc.strerror or exc}",
              file=sys.stderr)
        raise SystemExit(2) from None


def router_options(args: argparse.Namespace) -> BusOptions:
    """:class:`BusOptions` of a router from the command line."""
    extra: list[tuple[str, str]] = []
    if args.acl:
        extra.append(("access_control", _read_json5(args.acl, "--acl")))
    if args.users:
        if not Path(args.users).is_file():
            print(f"driftswarm router: error: --users {args.users}: no such file",
                  file=sys.stderr)
            raise SystemExit(2)
        extra.append(("transport/auth/usrpwd/dictionary_file", json.dumps(args.users)))
    tls = {"--tls-ca": args.tls_ca, "--tls-cert": args.tls_cert, "--tls-key": args.tls_key}
    given = [k for k, v in tls.items() if v]
    if given and len(given) != 3:
        missing = ", ".join(k for k in tls if k not in given)
        print(f"driftswarm router: error: {', '.join(given)} also needs {missing} "
              "(mutual TLS takes the CA, this router's certificate and its key)",
              file=sys.stderr)
        raise SystemExit(2)
    if given:
        for flag, path in tls.items():
            if not Path(str(path)).is_file():
                print(f"driftswarm router: error: {flag} {path}: no such file", file=sys.stderr)
                raise SystemExit(2)
        extra.append(("transport/link/tls", json.dumps({
            "root_ca_certificate": args.tls_ca,
            "listen_certificate": args.tls_cert, "listen_private_key": args.tls_key,
            "connect_certificate": args.tls_cert, "connect_private_key": args.tls_key,
            "enable_mtls": True, "verify_name_on_connect": True})))
    if not args.listen and not args.zenoh_config:
        print("driftswarm router: error: give --listen ENDPOINT or --zenoh-config FILE "
              "(a router that listens nowhere cannot be joined)", file=sys.stderr)
        raise SystemExit(2)
    return BusOptions(mode="router", listen=tuple(args.listen), connect=tuple(args.connect),
                      config_file=args.zenoh_config, connect_timeout=args.connect_timeout,
                      extra=tuple(extra))


def main(argv: list[str]) -> int:
    """``driftswarm router [--zenoh-config FILE] [--listen EP] [--connect EP] ...``."""
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="driftswarm router",
                                 description="a Zenoh router for one host of a deployment")
    ap.add_argument("--zenoh-config", metavar="FILE",
                    help="JSON5 zenoh configuration (listen, connect, ACL, auth, TLS)")
    ap.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="endpoint to listen on (repeatable), e.g. tls/10.0.0.1:7447")
    ap.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                    help="another host's router to connect to (repeatable)")
    ap.add_argument("--acl", metavar="FILE", help="JSON5 access_control section")
    ap.add_argument("--users", metavar="FILE", help="user:password lines this router admits")
    ap.add_argument("--tls-ca", metavar="PEM", help="CA certificate every TLS peer must chain to")
    ap.add_argument("--tls-cert", metavar="PEM", help="this router's certificate")
    ap.add_argument("--tls-key", metavar="PEM", help="this router's private key")
    add_connect_timeout_arg(ap)
    ap.add_argument("--insecure", action="store_true",
                    help="run without users or without an ACL (an open router)")
    args = ap.parse_args(argv)
    opts = router_options(args)
    if not args.insecure:
        missing = open_parts(opts)
        if missing:
            print(f"driftswarm router: error: no {' and no '.join(missing)}: an open router "
                  "admits anyone; give --users and --acl (or both in --zenoh-config), or "
                  "--insecure to run it open anyway", file=sys.stderr)
            return 2
    stop = stop_on_signals()
    with open_session(opts, "driftswarm router", stop=stop):
        where = ", ".join(opts.listen) or f"the endpoints of {opts.config_file}"
        print(f"driftswarm router: up, listening on {where}", file=sys.stderr, flush=True)
        stop.wait()
    return 0
