"""``driftswarm report RUN``: the paper's Figure 3 for this run, and a Markdown summary.

``report.png`` (1400 × 560 px): left, the trajectories with × at p(0) and ● at the end and
the final graph drawn (the predicted distorted shape dashed on the same centroid);
right, ``‖z(t) − z̃‖`` and ``‖ṗ(t) − 1 ⊗ ṽ‖`` against time on a log scale (labels in
mathtext), the time of every segment with an active fault or a dead agent shaded.
``report.md``: scenario, predicted against measured velocity and shape, relative
errors, the segment table (each segment between fault events beside its own
prediction), faults and malformed-message counts — the same numbers as
``analyze --json``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from driftswarm.analysis.analyze import Analysis
from driftswarm.runtime.run_data import RunData
from driftswarm.theory.fit import error_norms

WIDTH_IN, HEIGHT_IN, DPI = 14.0, 5.6, 100
MAX_TRAJECTORIES = 400
"""At most this many agents' trajectories are drawn (evenly spaced in scenario order);
every agent's end point and the whole final graph are drawn."""
MAX_POINTS = 400
"""At most this many time samples of each drawn trajectory (evenly spaced, the first and
the last included)."""
MAX_LABELS = 50
"""Agents are labelled with their ids up to this many agents."""


def decimate(count: int, limit: int) -> np.ndarray:
    """At most ``limit`` indices of ``range(count)``, evenly spaced, first and last kept."""
    if count <= limit:
        return np.arange(count)
    return np.unique(np.linspace(0, count - 1, limit).round().astype(np.intp))


SHAPE_LABEL = r"$\|z(t) - \tilde{z}\|$"
VELOCITY_LABEL = r"$\|\dot{p}(t) - \mathbf{1} \otimes \tilde{v}\|$"
FAULT_SHADE = "tab:red"


def figure(run: RunData, res: Analysis, path: Path) -> None:
    """Write the two-panel PNG."""
    import matplotlib.pyplot as plt

    fig = build_figure(run, res)
    fig.savefig(path, dpi=DPI)
    plt.close(fig)


def build_figure(run: RunData, res: Analysis) -> Any:
    """The two-panel figure (a matplotlib Figure, Agg backend): trajectories left, the
    error norms right with fault segments shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    scen = run.scenario
    pred = res.prediction
    tails, heads = scen.edge_arrays()
    pos = run.positions
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(WIDTH_IN, HEIGHT_IN), dpi=DPI)
    x = pos[..., 0]
    y = pos[..., 1] if scen.dim > 1 else np.zeros_like(x)
    # trajectories decimated (agents and samples), drawn as one collection
    who, when = decimate(scen.n, MAX_TRAJECTORIES), decimate(len(run.t), MAX_POINTS)
    paths = np.stack([x[np.ix_(when, who)], y[np.ix_(when, who)]], axis=-1).transpose(1, 0, 2)
    colours = plt.get_cmap("tab10")(np.arange(len(who)) % 10)
    ax1.add_collection(LineCollection(list(paths), colors=colours, linewidths=1.0))
    shown = "" if len(who) == scen.n else f" ({len(who)} of {scen.n:,} agents' paths)"
    ax1.plot(x[0], y[0], "kx", ms=7 if scen.n <= MAX_LABELS else 3, label="p(0)")
    ax1.plot(x[-1], y[-1], "ko", ms=6 if scen.n <= MAX_LABELS else 2,
             label=f"p({run.t[-1]:g}){shown}")
    ax1.add_collection(LineCollection(
        list(np.stack([np.stack([x[-1, tails], y[-1, tails]], -1),
                       np.stack([x[-1, heads], y[-1, heads]], -1)], axis=1)),
        colors="k", linewidths=1.2))
    if run.headings is not None and scen.n <= MAX_LABELS:
        # each unicycle's heading at the end: an arrow from its axle through its offset
        # point, at least 5 % of the plot's extent long (an offset is often too short)
        uni = np.array([a.body.model == "unicycle" for a in scen.agents])
        ell = np.array([a.body.offset for a in scen.agents])[uni]
        th = run.headings[-1, uni]
        span = float(max(np.ptp(x), np.ptp(y), 1e-9))
        arrow = np.maximum(ell, 0.05 * span)
        ax1.quiver(x[-1, uni] - ell * np.cos(th), y[-1, uni] - ell * np.sin(th),
                   arrow * np.cos(th), arrow * np.sin(th), angles="xy", scale_units="xy",
                   scale=1.0, color="tab:green", width=0.004, zorder=3,
                   label="final heading (from the axle)")
    shape = pred.shape
    if pred.stable and scen.dim > 1:
        c = pos[-1].mean(axis=0)
        ps = shape + c
        ax1.add_collection(LineCollection(
            list(np.stack([ps[tails, :2], ps[heads, :2]], axis=1)), colors="tab:orange",
            linestyles="--", linewidths=1.0))
        ax1.plot([], [], "--", color="tab:orange", label=r"predicted $\tilde{p}$ (same centroid)")
    if scen.n <= MAX_LABELS:
        for i, aid in enumerate(scen.ids):
            ax1.annotate(str(aid), (x[-1, i], y[-1, i]), textcoords="offset points",
                         xytext=(4, 4), fontsize=8)
    ax1.autoscale_view()
    ax1.set_title(f"{scen.name}: trajectories ({res.meta.get('mode')}"
                  + (f", {scen.dim}D shown in x-y" if scen.dim == 3 else "") + ")")
    ax1.set_xlabel("x")
    ax1.set_ylabel("y")
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.legend(loc="best", fontsize=8)
    ax1.grid(alpha=0.3)
    e_shape, e_vel = error_norms(run.t, pos, tails, heads, pred.relative_positions,
                                 pred.velocity)
    ax2.semilogy(run.t, np.maximum(e_shape, 1e-16), color="tab:blue", label=SHAPE_LABEL)
    ax2.semilogy(run.t[:-1], np.maximum(e_vel, 1e-16), color="tab:orange",
                 label=VELOCITY_LABEL)
    ax2.axvline(res.measured.settle_time, color="gray", ls=":", lw=1, label="settled tail starts")
    shaded = False
    for seg in res.segments:
        p = seg.predicted
        if p.faults or p.dead:
            ax2.axvspan(p.start, p.end, color=FAULT_SHADE, alpha=0.12, lw=0,
                        label=None if shaded else "fault active")
            shaded = True
    ax2.set_xlabel("simulation time (s)")
    ax2.set_title("error norms (paper Fig. 3, right)")
    ax2.legend(loc="best", fontsize=8)
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return fig


def markdown(res: Analysis, run: RunData) -> str:
    """The summary; numbers printed with ``repr`` of the values ``analyze --json`` holds,
    so they are equal."""
    pred, m, meta = res.prediction, res.measured, res.meta
    faults = [ev for ev in run.events if ev.kind == "fault"]
    mal = res.malformed
    lines = [
        f"# driftswarm report: {run.scenario.name}",
        "",
        f"- run: `{meta.get('run_id')}` ({meta.get('mode')}, exit reason: "
        f"{meta.get('exit_reason')})",
        f"- states: {res.states}, t_end = {res.t_end!r} s, settled tail from "
        f"{m.settle_time!r} s" + ("" if m.settled else " (run may be too short)"),
        f"- agents: {run.scenario.n}, edges: {len(run.scenario.edges)}, dim: {run.scenario.dim}",
        "",
        "| quantity | predicted | measured | error |",
        "|---|---|---|---|",
        f"| velocity | {pred.velocity.tolist()!r} | {m.velocity.tolist()!r} | "
        f"{m.velocity_error!r} ({m.velocity_error_kind}) |",
        f"| shape (max over edges of abs(z - z~)) | 0 | {m.shape_error!r} | "
        f"{m.shape_error_relative!r} (relative) |",
        f"| slowest rate (1/s) | {pred.slowest_rate!r} | {m.convergence_rate!r} | |",
        "",
        "## Relative positions z~ (tail - head)",
        "",
        "| edge | predicted | measured |",
        "|---|---|---|",
    ]
    for e, zp, zm in zip(run.scenario.edges, pred.relative_positions.tolist(),
                         m.relative_positions.tolist(), strict=True):
        lines.append(f"| {e.tail}-{e.head} | {zp!r} | {zm!r} |")
    if res.bodies is not None and pred.bodies is not None:
        bp, bm = pred.bodies, res.bodies
        lines += ["", "## Bodies", "",
                  f"- models: {bp.models!r}, sensing: {bp.sensing}",
                  f"- critical inner-loop gain: {bp.critical_gain!r}"
                  + (f" ({bp.critical_gain_note})" if bp.critical_gain_note else ""),
                  f"- departure from the unlimited bodies' model: max "
                  f"{bm.get('departure_max')!r}, final {bm.get('departure_final')!r} "
                  f"(inputs clipped by limits: {bm.get('limited_inputs')!r})"]
        if run.headings is not None:
            lines.append(f"- final headings (rad): {run.headings[-1].tolist()!r}")
        lines += [f"- note: {x}" for x in bp.notes]
    lines += ["", "## Segments", ""]
    lines += segment_table(res)
    lines += ["", "## Faults", ""]
    lines += [f"- t = {ev.t!r} s: {ev.text}" for ev in faults] or ["- none"]
    lines += ["", "## Malformed messages", "", f"- total: {mal.get('total', 0)}"]
    for row in mal.get("by_key", []):
        lines.append(f"- {row['key']} from {row['source'] or '?'}: {row['count']} "
                     f"({row['reason']})")
    lines += ["", f"missing commands: {meta.get('missing_commands')}", ""]
    return "\n".join(lines)


def segment_table(res: Analysis) -> list[str]:
    """Markdown rows: each segment between fault events, its faults, predicted against
    measured velocity and the errors (``repr`` of the ``analyze --json`` values)."""
    if not res.segments:
        return ["- one segment, the whole run: no faults"]
    rows = ["| segment (s) | faults | predicted velocity | measured velocity | "
            "velocity error | shape error |", "|---|---|---|---|---|---|"]
    for seg in res.segments:
        p, m = seg.predicted, seg.measured
        active = "; ".join(p.faults) + (f"; dead {p.dead}" if p.dead else "") or "none"
        v_pred = "not predicted" if p.velocity is None else repr(p.velocity.tolist())
        if m is None:
            why = "; ".join(p.notes) or ("unstable" if p.stable is False else "not measured")
            rows.append(f"| {p.start!r} – {p.end!r} | {active} | {v_pred} | ({why}) | | |")
        else:
            rows.append(f"| {p.start!r} – {p.end!r} | {active} | {v_pred} | "
                        f"{m.velocity.tolist()!r} | {m.velocity_error!r} | {m.shape_error!r}"
                        + ("" if m.settled else " (not settled)") + " |")
    return rows
