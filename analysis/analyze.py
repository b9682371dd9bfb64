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

from driftswarm.runtime.recording import RunData, load_run
from driftswarm.schema.faults import FaultSpec, parse_fault
from driftswarm.schema.scenario import ScenarioError
from driftswarm.theory.faults import predict_segment, segments
from driftswarm.theory.fit import convergence_rate, edge_vectors, error_norms, fit_velocity, settle_time
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict

EXIT_MISMATCH = 1


def _stats(x: np.ndarray) -> dict[str, float | int]:
    if x.size == 0:
        return {"count": 0}
    return {"count": int(x.size), "mean": float(np.mean(x)), "p50": float(np.median(x)),
            "p99": float(np.quantile(x, 0.99)), "max": float(np.max(x))}


def measure(t: np.ndarray, pos: np.ndarray, tails: np.ndarray, heads: np.ndarray,
            start: float, end: float, rate: float | None, z_pred: np.ndarray,
            v_pred: np.ndarray) -> dict[str, Any]:
    """Measured drift and shape over the settled tail of [start, end], beside a prediction."""
    inside = (t >= start - 1e-9) & (t <= end + 1e-9)
    ts, ps = t[inside], pos[inside]
    length = float(ts[-1] - ts[0]) if len(ts) > 1 else 0.0
    rel_settle, settled = settle_time(rate, length)
    tail = ts >= ts[0] + rel_settle
    if tail.sum() < 5:
        tail = ts >= ts[max(0, len(ts) - 5)]
        settled = False
    v, v_rms = fit_velocity(ts[tail], ps[tail])
    z_meas = edge_vectors(ps[tail], tails, heads).mean(axis=0)
    v_norm = float(np.linalg.norm(v_pred))
    v_abs = float(np.linalg.norm(v - v_pred))
    shape_abs = float(np.max(np.linalg.norm(z_meas - z_pred, axis=1)))
    z_scale = float(np.max(np.linalg.norm(z_pred, axis=1)))
    e_shape, e_vel = error_norms(ts, ps, tails, heads, z_pred, v_pred)
    return {
        "start": float(ts[0]), "end": float(ts[-1]),
        "settle_time": float(ts[0] + rel_settle), "settled": settled,
        "velocity": v.tolist(), "velocity_fit_rms": v_rms,
        "relative_positions": z_meas.tolist(),
        "velocity_error": v_abs / v_norm if v_norm > 1e-12 else v_abs,
        "velocity_error_kind": "relative" if v_norm > 1e-12 else "absolute (predicted 0)",
        "velocity_error_abs": v_abs,
        "shape_error": shape_abs,
        "shape_error_relative": shape_abs / z_scale if z_scale > 0 else shape_abs,
        "convergence_rate": convergence_rate(ts - ts[0], e_shape),
        "transient": {"shape_error_at_start": float(e_shape[0]),
                      "shape_error_at_end": float(e_shape[-1]),
                      "velocity_error_at_end": float(e_vel[-1]) if len(e_vel) else None},
    }


def fault_history(run: RunData) -> tuple[list[FaultSpec], list[tuple[float, float, int]]]:
    """Scheduled and live faults, and the intervals agents were dead, from a recording."""
    scen = run.scenario
    faults = list(scen.faults)
    for ev in run.events:
        if ev.kind == "fault" and ev.data.get("live"):
            raw = {k: v for k, v in ev.data.items() if k not in ("phase", "live")}
            try:
                faults.append(parse_fault(raw, scen, source="recording"))
            except ScenarioError:
                continue
    down: list[tuple[float, float, int]] = []
    open_: dict[int, float] = {}
    for ev in run.events:
        agent = ev.data.get("agent")
        if ev.source != "world" or not isinstance(agent, int):
            continue
        if ev.kind == "left":
            open_[agent] = ev.t
        elif ev.kind == "rejoined" and agent in open_:
            down.append((open_.pop(agent), ev.t, agent))
    down += [(t0, math.inf, a) for a, t0 in open_.items()]
    return faults, down


def analyze(run: RunData) -> dict[str, Any]:
    """Measurements of a recorded run and their errors against the prediction.

    With faults (scheduled, live, or agents that died), each segment between fault
    events is measured beside its own prediction (``segments``), and the top-level
    numbers compare the last segment with its prediction.
    """
    scen = run.scenario
    model = build_model(scen)
    pred = predict(scen, model)
    if len(run.t) < 10:
        raise ValueError(f"{run.path}: only {len(run.t)} states recorded; nothing to analyse")
    tails, heads = scen.edge_arrays()
    t, pos = run.t, run.positions
    faults, down = fault_history(run)
    seg_out: list[dict[str, Any]] = []
    if faults or down:
        for seg in segments(scen, faults, float(t[-1]), down):
            k0 = int(np.searchsorted(t, seg.start - 1e-9))
            sp = predict_segment(model, scen, seg, pos[min(k0, len(t) - 1)])
            entry: dict[str, Any] = {"predicted": sp}
            if sp.get("predicted") and sp.get("stable"):
                entry["measured"] = measure(t, pos, tails, heads, seg.start, seg.end,
                                            sp.get("slowest_rate"),
                                            np.array(sp["relative_positions"]),
                                            np.array(sp["velocity"]))
            seg_out.append(entry)
    last = next((s for s in reversed(seg_out) if "measured" in s), None)
    ref_v, ref_z = pred["velocity"], pred["relative_positions"]
    if last is not None:
        main = last["measured"]
        compared = f"last segment from t = {last['predicted']['start']:g} s"
        ref_v, ref_z = last["predicted"]["velocity"], last["predicted"]["relative_positions"]
    else:
        main = measure(t, pos, tails, heads, 0.0, float(t[-1]), pred["slowest_rate"],
                       np.array(pred["relative_positions"]), np.array(pred["velocity"]))
        compared = "whole run"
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
    agent_drops = {k: v.get("dropped_total", 0) for k, v in
                   run.meta.get("processes", {}).items() if k.startswith("agent/")}
    out: dict[str, Any] = {
        "run": str(run.path),
        "run_id": run.meta.get("run_id"),
        "mode": run.meta.get("mode"),
        "exit_reason": run.meta.get("exit_reason"),
        "states": len(t),
        "t_end": float(t[-1]),
        "truncated": run.truncated,
        "compared_with": compared,
        "compared_prediction": {"velocity": ref_v, "relative_positions": ref_z},
        **{k: main[k] for k in ("settle_time", "settled", "velocity", "velocity_fit_rms",
                                "relative_positions", "velocity_error", "velocity_error_kind",
                                "velocity_error_abs", "shape_error", "shape_error_relative",
                                "convergence_rate")},
        "shape": (pos[-1] - pos[-1].mean(axis=0)).tolist(),
        "predicted_rate": pred["slowest_rate"],
        "final_shape_error_norm": main["transient"]["shape_error_at_end"],
        "final_velocity_error_norm": main["transient"]["velocity_error_at_end"],
        "segments": seg_out,
        "faults": [f.describe() for f in faults],
        "events": [{"t": ev.t, "source": ev.source, "kind": ev.kind, "text": ev.text}
                   for ev in run.events],
        "commands": cmd_stats,
        "missing_commands": run.meta.get("missing_commands"),
        "realtime": run.meta.get("realtime"),
        "malformed": run.meta.get("malformed", {"total": 0}),
        "malformed_at_agents": agent_drops,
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
        f"compared with {res['compared_with']}",
        f"{'':14}{'measured':<40}{'predicted':<40}error",
        f"{'velocity':<14}{vec(res['velocity']):<40}"
        f"{vec(res['compared_prediction']['velocity']):<40}"
        f"{res['velocity_error']:.3e} ({res['velocity_error_kind']})",
        f"{'shape':<14}{'max |z - z~| over edges':<40}{'':<40}{res['shape_error']:.3e} "
        f"({res['shape_error_relative']:.2e} relative)",
        f"{'rate':<14}{('n/a' if rate is None else f'{rate:.6g} 1/s'):<40}"
        f"{(pred['slowest_rate'] or float('nan')):.6g} 1/s",
        *[_segment_line(s) for s in res["segments"]],
        *([f"realtime      asked speed {rt['speed']:g}, achieved {rt['achieved_speed']:.4g}, "
           f"{rt['late_ticks']} ticks late"] if (rt := res.get("realtime")) else []),
        f"missing commands {res['missing_commands']}, malformed messages "
        f"{res['malformed'].get('total', 0)}, recorded messages {res['messages']}"
        + (", file TRUNCATED" if res["truncated"] else ""),
    ]
    return "\n".join(lines)


def _segment_line(s: dict[str, Any]) -> str:
    p = s["predicted"]
    head = f"segment {p['start']:8.3f} .. {p['end']:8.3f} s  " + (
        "; ".join(p["faults"]) or "no faults") + (f"; dead {p['dead']}" if p["dead"] else "")
    if "measured" not in s:
        why = "; ".join(p.get("notes", [])) or ("unstable" if not p.get("stable") else "")
        return f"{head}\n    no comparison: {why}"
    m = s["measured"]
    return (f"{head}\n    velocity measured {np.round(m['velocity'], 6).tolist()} predicted "
            f"{np.round(p['velocity'], 6).tolist()}  error {m['velocity_error']:.2e}; shape "
            f"error {m['shape_error']:.2e}" + ("" if m["settled"] else "  (not settled)"))


def main(argv: list[str] | None = None) -> int:
    """``driftswarm analyze RUN [--json] [--tolerance X]``."""
    ap = argparse.ArgumentParser(prog="driftswarm analyze", description=__doc__.splitlines()[0])
    ap.add_argument("run", help="run directory (or its run.mcap)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--tolerance", type=float,
                    help="exit 1 if the relative velocity or shape error exceeds this")
    args = ap.parse_args(argv)
    try:
        res = analyze(load_run(args.run))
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
