"""``driftswarm analyze RUN``: what emerged, beside what the theory predicted.

The drift velocity is a least-squares fit of the centroid over the settled tail; the
tail starts ``SETTLE_DECADES / σ`` seconds in, σ the predicted slowest rate (capped at
60 % of the run). The relative positions are the tail's mean; the convergence rate a
log-linear fit of ``||z(t) - z̃||``. Exit code 0 means the run was analysed; whether the
numbers agree is reported, and only encoded in the exit code with ``--tolerance``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

from analysis.fit import convergence_rate, edge_vectors, error_norms, fit_velocity, settle_time
from analysis.predict import predict
from analysis.runlog import RunData, read_run

EXIT_MISMATCH = 1


def _stats(x: np.ndarray) -> dict[str, float | int]:
    if x.size == 0:
        return {"count": 0}
    return {"count": int(x.size), "mean": float(np.mean(x)), "p50": float(np.median(x)),
            "p99": float(np.quantile(x, 0.99)), "max": float(np.max(x))}


def analyze(run: RunData) -> dict[str, Any]:
    """Measurements of a recorded run and their errors against the prediction."""
    scen = run.scenario
    pred = predict(scen)
    if len(run.t) < 10:
        raise ValueError(f"{run.path}: only {len(run.t)} states recorded; nothing to analyse")
    tails = np.array([scen.index_of(e.tail) for e in scen.edges])
    heads = np.array([scen.index_of(e.head) for e in scen.edges])
    t, pos = run.t, run.positions
    t_settle, settled = settle_time(pred["slowest_rate"], float(t[-1]))
    tail = t >= t_settle
    v, v_rms = fit_velocity(t[tail], pos[tail])
    z_meas = edge_vectors(pos[tail], tails, heads).mean(axis=0)
    z_pred = np.array(pred["relative_positions"])
    v_pred = np.array(pred["velocity"])
    v_norm = float(np.linalg.norm(v_pred))
    v_abs = float(np.linalg.norm(v - v_pred))
    shape_abs = float(np.max(np.linalg.norm(z_meas - z_pred, axis=1)))
    z_scale = float(np.max(np.linalg.norm(z_pred, axis=1)))
    e_shape, e_vel = error_norms(t, pos, tails, heads, z_pred, v_pred)
    rate = convergence_rate(t, e_shape)
    shape_now = pos[-1] - pos[-1].mean(axis=0)
    cmd_stats: dict[str, dict[str, Any]] = {}
    for aid in scen.ids:
        log = run.commands.get(aid)
        if log is None:
            cmd_stats[str(aid)] = {"count": 0}
            continue
        norms = np.linalg.norm(log.u, axis=1)
        wall_rate = (len(log.wall) - 1) / (log.wall[-1] - log.wall[0]) \
            if len(log.wall) > 1 and log.wall[-1] > log.wall[0] else None
        cmd_stats[str(aid)] = {"count": len(norms), "norm": _stats(norms),
                               "age": _stats(log.age), "wall_rate_hz": wall_rate}
    out: dict[str, Any] = {
        "run": str(run.path),
        "run_id": run.meta.get("run_id"),
        "mode": run.meta.get("mode"),
        "exit_reason": run.meta.get("exit_reason"),
        "states": len(t),
        "t_end": float(t[-1]),
        "truncated": run.truncated,
        "settle_time": t_settle,
        "settled": settled,
        "velocity": v.tolist(),
        "velocity_fit_rms": v_rms,
        "relative_positions": z_meas.tolist(),
        "shape": shape_now.tolist(),
        "velocity_error": v_abs / v_norm if v_norm > 1e-12 else v_abs,
        "velocity_error_kind": "relative" if v_norm > 1e-12 else "absolute (predicted 0)",
        "velocity_error_abs": v_abs,
        "shape_error": shape_abs,
        "shape_error_relative": shape_abs / z_scale if z_scale > 0 else shape_abs,
        "convergence_rate": rate,
        "predicted_rate": pred["slowest_rate"],
        "final_shape_error_norm": float(e_shape[-1]),
        "final_velocity_error_norm": float(e_vel[-1]),
        "commands": cmd_stats,
        "missing_commands": run.meta.get("missing_commands"),
        "malformed": run.meta.get("malformed", {"total": 0}),
        "messages": run.messages,
        "predicted": pred,
    }
    return out


def summary(res: dict[str, Any]) -> str:
    """A readable side-by-side table."""
    pred = res["predicted"]

    def vec(v: list[float]) -> str:
        return "[" + ", ".join(f"{x:+.6f}" for x in v) + "]"

    rate = res["convergence_rate"]
    lines = [
        f"run           {res['run']}  ({res['mode']}, {res['states']} states, "
        f"t_end = {res['t_end']:g} s, {res['exit_reason']})",
        f"settled tail  t >= {res['settle_time']:.3g} s"
        + ("" if res["settled"] else "  (WARNING: run may be too short to have settled)"),
        f"{'':14}{'measured':<40}{'predicted':<40}error",
        f"{'velocity':<14}{vec(res['velocity']):<40}{vec(pred['velocity']):<40}"
        f"{res['velocity_error']:.3e} ({res['velocity_error_kind']})",
        f"{'shape':<14}{'max |z - z~| over edges':<40}{'':<40}{res['shape_error']:.3e} "
        f"({res['shape_error_relative']:.2e} relative)",
        f"{'rate':<14}{('n/a' if rate is None else f'{rate:.6g} 1/s'):<40}"
        f"{(pred['slowest_rate'] or float('nan')):.6g} 1/s",
        f"missing commands {res['missing_commands']}, malformed messages "
        f"{res['malformed'].get('total', 0)}, recorded messages {res['messages']}"
        + (", file TRUNCATED" if res["truncated"] else ""),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``driftswarm analyze RUN [--json] [--tolerance X]``."""
    ap = argparse.ArgumentParser(prog="driftswarm analyze", description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run directory (or its run.mcap)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--tolerance", type=float,
                    help="exit 1 if the relative velocity or shape error exceeds this")
    args = ap.parse_args(argv)
    try:
        res = analyze(read_run(args.run))
    except (OSError, ValueError) as exc:
        print(f"driftswarm analyze: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(res, default=_json_default) if args.json else summary(res))
    if args.tolerance is not None:
        worst = max(res["velocity_error"], res["shape_error_relative"])
        if not math.isfinite(worst) or worst > args.tolerance:
            print(f"driftswarm analyze: mismatch: error {worst:.3e} > tolerance "
                  f"{args.tolerance:g}", file=sys.stderr)
            return EXIT_MISMATCH
    return 0


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    raise TypeError(type(o).__name__)
