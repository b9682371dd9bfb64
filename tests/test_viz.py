"""The rerun view (live and replay) and the report."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from driftswarm.analysis.analyze import analyze
from driftswarm.runtime.run_data import load_run
from tests.procs import (
    CLI,
    ROOT,
    fresh_run_id,
    pids_with,
    run_cli,
    started,
    wait_for,
    wait_for_recording,
    wait_until_gone,
)

pytestmark = pytest.mark.multiprocess
SQUARE = str(ROOT / "scenarios" / "square_maneuver.toml")
PAPER = str(ROOT / "scenarios" / "paper_tree9.toml")
PYRAMID = str(ROOT / "scenarios" / "tetra3d.toml")


def rrd_entities(path: Path) -> dict[str, list[Any]]:
    """Entity path → list of row dicts (column name → value), read with rerun's reader."""
    from rerun import chunk

    out: dict[str, list[Any]] = {}
    for c in chunk.RrdReader(str(path)).stream().to_chunks():
        rb = c.to_record_batch()
        names = [n for n in rb.schema.names if ":" in n]
        cols = {n: rb.column(n).to_pylist() for n in names}
        rows = [{n: cols[n][i] for n in names} for i in range(rb.num_rows)]
        out.setdefault(str(c.entity_path), []).extend(rows)
    return out


def column(rows: list[dict[str, Any]], name: str) -> list[Any]:
    return [r[name] for r in rows if r.get(name) is not None]


@pytest.fixture
def square_run(square_run_rrd: tuple[Path, Path]) -> tuple[Path, Path]:
    """The session's square run and its live .rrd (:func:`tests.conftest.square_run_rrd`)."""
    return square_run_rrd


def test_live_rrd_holds_the_view(square_run: tuple[Path, Path]) -> None:
    _, rrd = square_run
    ents = rrd_entities(rrd)
    for path in ("/swarm/agents", "/swarm/edges", "/swarm/reference", "/swarm/predicted",
                 "/swarm/velocity", "/errors/shape", "/errors/velocity", "/commands/norm",
                 "/commands/age", "/events"):
        assert path in ents, f"{path} missing from {sorted(ents)}"
    steps = column(ents["/swarm/agents"], "Points2D:positions")
    assert len(steps) >= 250  # 15 s at one logged step per 0.05 s, the whole run
    assert all(len(s) == 4 for s in steps)  # one point per agent per logged step
    labels = column(ents["/swarm/agents"], "Points2D:labels")
    assert labels[0] == ["1", "2", "3", "4"]
    # the predicted shape is p~ on the asymptote: at the end it sits on the agents
    pred_pts = column(ents["/swarm/predicted/points"], "Points2D:positions")
    np.testing.assert_allclose(np.array(pred_pts[-1]), np.array(steps[-1]), atol=0.05)
    for series in ("/errors/shape", "/errors/velocity"):
        logs = np.array([v[0] for v in column(ents[series], "Scalars:scalars")])
        assert np.all(logs < 3) and np.all(logs >= -16), series  # log10 of the norms
        vals = 10.0 ** logs
        assert vals[-1] < 1e-2 * vals[:5].max(), series  # decreasing on a stable run
        tail = vals[len(vals) // 4:]
        assert np.all(np.diff(tail) <= 1e-9 + 1e-6 * tail[:-1]), series
    norms = column(ents["/commands/norm"], "Scalars:scalars")
    assert all(len(v) == 4 for v in norms)


def test_view_replays_the_same_entities(square_run: tuple[Path, Path], tmp_path: Path) -> None:
    run_dir, live = square_run
    replay = tmp_path / "replay.rrd"
    res = run_cli(["view", str(run_dir), "--rrd", str(replay)], "view-" + run_dir.name, 120)
    assert res.returncode == 0, res.stderr
    a, b = rrd_entities(live), rrd_entities(replay)
    assert set(a) - {"/__properties"} == set(b) - {"/__properties"}
    sa = column(a["/swarm/agents"], "Points2D:positions")
    sb = column(b["/swarm/agents"], "Points2D:positions")
    # the live view may drop samples when it falls behind (by design); the replay reads
    # every state, so it logs at least as many steps, all with one point per agent
    assert len(sb) >= len(sa) >= 0.5 * len(sb)
    assert all(len(s) == 4 for s in sb)
    np.testing.assert_allclose(np.array(sb[0]), np.array(sa[0]))


def test_3d_scenario_is_shown_in_3d(tmp_path: Path, run_id: str) -> None:
    rrd = tmp_path / "p.rrd"
    res = run_cli(["run", PYRAMID, "--run-id", run_id, "--out", str(tmp_path), "--duration", "2",
                   "--rrd", str(rrd)], run_id, timeout=180)
    assert res.returncode == 0
    ents = rrd_entities(rrd)
    pts = column(ents["/swarm/agents"], "Points3D:positions")
    assert pts and all(len(s) == 5 and len(s[0]) == 3 for s in pts)


def test_report_png_and_summary(square_run: tuple[Path, Path], tmp_path: Path) -> None:
    run_dir, _ = square_run
    res = run_cli(["report", str(run_dir), "--out", str(tmp_path)], "rep-" + run_dir.name, 120)
    assert res.returncode == 0, res.stderr
    import matplotlib.image as mpimg

    img = mpimg.imread(tmp_path / "report.png")
    assert img.shape[:2] == (560, 1400)
    assert float(np.var(img[..., :3])) > 1e-3  # not blank
    md = (tmp_path / "report.md").read_text()
    out = json.loads(run_cli(["analyze", str(run_dir), "--json"], "an-" + run_dir.name,
                             120).stdout)
    assert repr(out["velocity"]) in md
    assert repr(out["predicted"]["velocity"]) in md
    assert repr(out["velocity_error"]) in md and repr(out["shape_error"]) in md
    assert repr(out["shape_error_relative"]) in md
    for z in out["relative_positions"]:
        assert repr(z) in md
    assert "Malformed messages" in md and "total: 0" in md
    assert analyze(load_run(run_dir)).measured.velocity.tolist() == out["velocity"]


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def test_viz_web_then_stop_leaves_nothing_behind(tmp_path: Path, run_id: str) -> None:
    lines: list[str] = []
    with started([*CLI, "run", PAPER, "--run-id", run_id, "--out", str(tmp_path),
                  "--duration", "1000", "--viz", "web"], run_id) as proc:
        assert proc.stderr is not None
        err = proc.stderr

        def pump() -> None:
            for line in err:
                lines.append(line)

        threading.Thread(target=pump, daemon=True).start()
        wait_for(lambda: any("web viewer at" in ln for ln in lines), 120, "the viewer URL")
        url = next(ln for ln in lines if "web viewer at" in ln)
        ports = [int(p) for p in re.findall(r":(\d{4,5})", url)]
        assert len(ports) == 2, url
        wait_for(lambda: all(_port_open(p) for p in ports), 30, "the viewer ports")
        wait_for_recording(tmp_path / run_id, 60, "the run")
        os.kill(proc.pid, signal.SIGINT)
        proc.wait(timeout=15)
        wait_until_gone(run_id, 3.0, "every process to exit")
    wait_for(lambda: not any(_port_open(p) for p in ports), 5.0, "the ports to close")


def test_agents_log_their_own_view_into_the_same_recording(tmp_path: Path, run_id: str) -> None:
    from rerun import chunk

    rrd = tmp_path / "live.rrd"
    res = run_cli(["run", SQUARE, "--run-id", run_id, "--out", str(tmp_path), "--duration", "3",
                   "--rrd", str(rrd), "--agent-views"], run_id, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    live_id = chunk.RrdReader(str(rrd)).recordings()[0].recording_id
    run = load_run(tmp_path / run_id)
    commands = run.commands

    def spaced(times: np.ndarray) -> int:  # type: ignore[type-arg]
        """How many views the times give: one per step at least 0.05 s after the last."""
        views, last = 0, -np.inf
        for t in np.sort(times):
            if t - last >= 0.05 - 1e-12:
                views, last = views + 1, t
        return views

    sent = spaced(run.t)  # the states the world sent: at most one view each
    for aid in (1, 2, 3, 4):
        path = tmp_path / f"live.agent-{aid}.rrd"
        assert chunk.RrdReader(str(path)).recordings()[0].recording_id == live_id == run_id
        ents = rrd_entities(path)
        arrows = column(ents[f"/swarm/sensed/{aid}"], "Arrows2D:vectors")
        n_nbrs = {1: 2, 2: 2, 3: 1, 4: 1}[aid]
        # one view per step the agent computed, at least 0.05 s of simulation after the
        # last one: at least one per command the world recorded from it, at most one per
        # state the world sent (on a loaded machine a command can miss its tick, and then
        # is not the tick's; a command still in flight at the end is the slack of 2)
        views = spaced(commands[aid].t)
        assert views >= 20, f"agent {aid}: only {views} views' worth of commands in 3 s"
        assert views - 2 <= len(arrows) <= sent + 2, (aid, len(arrows), views, sent)
        assert all(len(a) == n_nbrs for a in arrows)


def test_a_viewer_that_dies_does_not_stop_the_swarm(tmp_path: Path, run_id: str) -> None:
    rrd = tmp_path / "v.rrd"
    with started([*CLI, "run", PAPER, "--run-id", run_id, "--out", str(tmp_path),
                  "--duration", "40", "--rrd", str(rrd), "--agents-per-process", "9"],
                 run_id) as proc:
        def viewer_pid() -> int | None:
            for pid in pids_with(run_id):
                try:
                    cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                except OSError:
                    continue
                if b"viz" in cmd:
                    return pid
            return None

        wait_for_recording(tmp_path / run_id, 120, "the run", more_than=100_000)
        pid = viewer_pid()
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        _, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err[-2000:]
    run = load_run(tmp_path / run_id)
    assert len(run.t) == 4001 and run.meta["exit_reason"] == "completed"


def test_report_shades_fault_segments_and_tables_them(tmp_path: Path) -> None:
    from driftswarm.analysis.report import (
        SHAPE_LABEL,
        VELOCITY_LABEL,
        build_figure,
        markdown,
    )

    scen = tmp_path / "two_fault.toml"
    scen.write_text((ROOT / "scenarios" / "two_agent_scale.toml").read_text().replace(
        "[run]", '[[faults]]\nagent = 2\nkind = "scale"\nat = 3.0\nuntil = 6.0\nvalue = 1.1\n\n'
        "[run]"))
    rid = fresh_run_id("repf")
    res = run_cli(["run", str(scen), "--run-id", rid, "--out", str(tmp_path), "--duration", "10"],
                  rid, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    run = load_run(tmp_path / rid)
    result = analyze(run)
    starts = [s.predicted.start for s in result.segments]
    assert starts == pytest.approx([0.0, 3.0, 6.0])
    fig = build_figure(run, result)
    ax2 = fig.axes[1]
    labels = [t.get_text() for t in ax2.get_legend().get_texts()]
    assert SHAPE_LABEL in labels and VELOCITY_LABEL in labels and "fault active" in labels
    assert SHAPE_LABEL == r"$\|z(t) - \tilde{z}\|$"
    spans = [p.get_x() for p in ax2.patches]  # one shaded span: the faulty segment
    assert spans == pytest.approx([3.0])
    assert ax2.patches[0].get_width() == pytest.approx(3.0)
    fig.canvas.draw()  # the mathtext parses
    md = markdown(result, run)
    table = md.split("## Segments", 1)[1].split("## Faults", 1)[0]
    rows = [r for r in table.splitlines() if r.startswith("| ") and "segment (s)" not in r]
    assert len(rows) == 3 and "none" in rows[0] and "scale" in rows[1]
    for seg, row in zip(result.segments, rows, strict=True):
        assert seg.measured is not None
        assert repr(seg.measured.velocity_error) in row and repr(seg.measured.shape_error) in row


class _Sink:
    """Records what the view hands to its sink (no rerun); every other call is a no-op."""

    def __init__(self) -> None:
        self.names: list[str] = []
        self.logged: list[tuple[float, np.ndarray, np.ndarray]] = []

    def static(self, names: list[str]) -> None:
        self.names = names

    def commands(self, t: float, norms: np.ndarray, ages: np.ndarray) -> None:
        self.logged.append((t, np.asarray(norms), np.asarray(ages)))

    def __getattr__(self, name: str) -> Any:
        return lambda *a, **k: None


@pytest.mark.parametrize("n", [9, 400])
def test_a_big_swarm_plots_the_min_median_and_max_of_its_agents(tmp_path: Path, n: int) -> None:
    """Up to 64 agents one series per agent; beyond, three (min, median, max), the values
    computed here from the batch the view was given."""
    from driftswarm.schema.formations import write_grid_tree
    from driftswarm.schema.messages import Batch, State
    from driftswarm.schema.scenario import load_scenario
    from driftswarm.viz.view import SwarmView

    path = tmp_path / "g.toml"
    write_grid_tree(path, n, duration=1.0)
    scen = load_scenario(path)
    sink = _Sink()
    view = SwarmView(scen, "r", sink, every=0.0)
    rng = np.random.default_rng(1)
    ids = np.array(scen.ids, dtype=np.int64)
    u, ages = rng.normal(size=(n, 2)), rng.uniform(0.0, 0.1, n)
    view.on_batch(Batch("r", 0, 0.0, ids, np.zeros(n, dtype=np.int64), np.zeros(n), u, ages, 1))
    view.on_state(State("r", 0, 0.0, tuple(scen.ids), rng.normal(size=(n, 2))))
    ((_t, norms, logged_ages),) = sink.logged
    expect = np.sqrt(u[:, 0] ** 2 + u[:, 1] ** 2)
    if n <= 64:
        assert sink.names == [str(i) for i in scen.ids]
        np.testing.assert_allclose(norms, expect, rtol=1e-15)
        np.testing.assert_array_equal(logged_ages, ages)
    else:
        assert sink.names == ["min", "median", "max"]
        srt, sa = np.sort(expect), np.sort(ages)
        mid = n // 2  # n even: the median is the mean of the two middle values
        np.testing.assert_allclose(norms, [srt[0], (srt[mid - 1] + srt[mid]) / 2, srt[-1]],
                                   rtol=1e-15)
        np.testing.assert_allclose(logged_ages, [sa[0], (sa[mid - 1] + sa[mid]) / 2, sa[-1]],
                                   rtol=1e-15)
