"""The ``driftswarm`` command: thin dispatch to each role's entry point.

Every sub-command parses its arguments, builds its config and calls the role's
``run(config, ...)``. A bad scenario exits with code 2 and one line naming the file,
the field and the fix.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from schema.scenario import ScenarioError, load_scenario

EXIT_USAGE = 2


def _cmd_predict(args: argparse.Namespace) -> int:
    from analysis.predict import predict, summary

    scen = load_scenario(args.scenario)
    pred = predict(scen)
    if args.json:
        print(json.dumps(pred))
    else:
        print(summary(pred))
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every sub-command."""
    ap = argparse.ArgumentParser(prog="driftswarm", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("predict", help="what the theory says about a scenario")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_predict)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``driftswarm`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except ScenarioError as exc:
        print(f"driftswarm: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
