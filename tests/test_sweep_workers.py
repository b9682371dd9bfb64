"""``driftswarm sweep --workers``: the draws split over worker processes give exactly the
results of one process (same seed, any worker count), the progress bar counts every
draw, and the workers never outlive the command (Ctrl-C, SIGTERM, SIGKILL)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from driftswarm.analysis import robustness_map as map_mod
from driftswarm.analysis import sweep_workers as workers_mod
from driftswarm.analysis.robustness_map import evaluate_draws, make_draws
from driftswarm.analysis.sweep_workers import sweep_workers, unit_size
from driftswarm.cli.sweep import main
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.robustness import BatchModel, DrawResults
from tests.procs import ROOT
from tests.test_hurwitz import grid_tree, grid_tree_text

SCEN = ROOT / "scenarios"
FIELDS = ("stable", "speed", "shape_error", "velocity", "kappa_critical", "basis",
          "kappa_critical_upper")


def assert_same(a: DrawResults, b: DrawResults) -> None:
    """Bit for bit (NaN where NaN)."""
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and x.shape == y.shape, name
            np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize(("label", "scen", "spread", "count", "unit"), [
    ("paper tree beyond the certificate", load_scenario(SCEN / "paper_tree9.toml"), 2.0, 700,
     150),
    ("tree of 60 (aimed)", grid_tree(60, 4), 1.7, 90, 20),
    ("square moving (real, κ_critical)", load_scenario(SCEN / "square_maneuver.toml"), 1.8,
     60, 25),
    ("pyramid 3D still (real)", replace(load_scenario(SCEN / "tetra3d.toml"), maneuver=None),
     2.2, 50, 12),
], ids=lambda v: v if isinstance(v, str) else "")
def test_workers_give_the_results_of_one_process(label: str, scen: object, spread: float,
                                                 count: int, unit: int,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """The same draws evaluated in this process and by 2 and 3 workers (units of ``unit``
    draws, the last one shorter, finishing in any order), the workers started at once or
    after a first unit here: identical arrays."""
    bm = BatchModel(build_model(scen))  # type: ignore[arg-type]
    draws = make_draws(bm.n, bm.m, count, 0.1, spread, 5)
    alone, _, _ = evaluate_draws(bm, draws, None, unit=unit)
    assert len(alone.stable) == count
    assert 0 < alone.stable.sum() < count, label  # both kinds of draws in the comparison
    monkeypatch.setattr(workers_mod, "PARALLEL_MIN_SECONDS", 0.0)
    monkeypatch.setattr(workers_mod, "IDLE_MIN_CORES", -1.0)
    for workers, eager in ((2, True), (3, False)):
        with sweep_workers(bm, workers, units=99, eager=eager) as procs:
            assert procs is not None
            split, wall, cpu = evaluate_draws(bm, draws, procs, unit=unit)
            assert procs.used == workers
        assert wall > 0 and cpu > 0
        assert_same(alone, split)


def test_short_work_stays_in_process() -> None:
    """One worker or one unit: no workers; 3 units of the paper's tree (6,000 draws,
    milliseconds each): no worker is started."""
    bm = BatchModel(build_model(load_scenario(SCEN / "paper_tree9.toml")))
    for workers, units in ((1, 10), (4, 1)):
        with sweep_workers(bm, workers, units) as procs:
            assert procs is None
    draws = make_draws(bm.n, bm.m, 6000, 0.1, 2.0, 1)
    with sweep_workers(bm, 2, 3) as procs:
        assert procs is not None
        evaluate_draws(bm, draws, procs)
        assert procs.pool is None and procs.used == 1
    assert unit_size(bm) == 2000
    assert unit_size(BatchModel(build_model(grid_tree(100, 1)))) == 250


def test_workers_wait_for_an_idle_core(monkeypatch: pytest.MonkeyPatch) -> None:
    """Long enough work (threshold 0 s) on a machine whose cores were never idle: no
    workers; the same with one core's worth idle: workers from the second unit on."""
    monkeypatch.setattr(workers_mod, "PARALLEL_MIN_SECONDS", 0.0)
    bm = BatchModel(build_model(load_scenario(SCEN / "paper_tree9.toml")))
    draws = make_draws(bm.n, bm.m, 200, 0.1, 2.0, 1)
    ticks = iter(range(10**6))
    for idle_share, want in ((0.0, 1), (0.5, 2)):
        def fake(share: float = idle_share) -> tuple[float, float, int]:
            t = float(next(ticks)) * 100.0
            return share * t, t, 2
        monkeypatch.setattr(map_mod, "cpu_idle_times", fake)
        with sweep_workers(bm, 2, 4) as procs:
            assert procs is not None
            evaluate_draws(bm, draws, procs, unit=50)
            assert procs.used == want
    a, b = (10.0, 100.0, 2), (60.0, 200.0, 2)
    assert workers_mod.idle_cores(a, b) == 1.0 and workers_mod.idle_cores(None, b) is None
    now = workers_mod.cpu_idle_times()
    assert now is None or (now[2] >= 1 and 0 <= now[0] <= now[1])


@pytest.mark.slow
def test_cli_same_summary_whatever_the_workers(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """``--workers 1`` and ``--workers 2`` (started after the first unit) print the same
    summary (but for the rates and the worker count); the progress bar, forced on,
    counts every draw."""
    monkeypatch.setattr(workers_mod, "PARALLEL_MIN_SECONDS", 0.0)
    monkeypatch.setattr(workers_mod, "IDLE_MIN_CORES", -1.0)
    path = tmp_path / "tree100.toml"
    path.write_text(grid_tree_text(100, 1))
    docs = []
    for workers in ("1", "2"):
        assert main([str(path), "--draws", "600", "--rotation-spread", "1.7", "--seed", "3",
                     "--workers", workers, "--json", "--progress"]) == 0
        captured = capsys.readouterr()
        docs.append(json.loads(captured.out))
        assert "600/600" in captured.err
    assert [d.pop("workers") for d in docs] == [1, 2]
    for d in docs:
        assert d.pop("draws_per_s") > 0 and d.pop("draws_per_cpu_s") > 0
    assert docs[0] == docs[1]
    assert 0.2 < docs[0]["p_unstable"] < 0.8


def cpu_s(pid: int) -> float:
    """CPU seconds process ``pid`` has used (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid``."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        if fields[0] != "Z" and int(fields[1]) == pid:
            out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2] != "Z"


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGKILL],
                         ids=["SIGINT", "SIGTERM", "SIGKILL"])
def test_workers_die_with_the_command(tmp_path: Path, sig: signal.Signals) -> None:
    """A long sweep by 2 workers; the signal goes to the parent alone: the parent ends
    (with SIGINT and SIGTERM without the workers' tracebacks) and every process it
    started is gone within seconds."""
    path = tmp_path / "tree100.toml"
    path.write_text(grid_tree_text(100, 1))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "driftswarm", "sweep", str(path), "--draws", "200000",
         "--rotation-spread", "1.7", "--workers", "2", "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    kids: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            kids = children(proc.pid)
            busy = [k for k in kids if "multiprocessing-fork" in
                    Path(f"/proc/{k}/cmdline").read_bytes().decode(errors="replace")]
            if len(busy) >= 2:
                break
            time.sleep(0.1)
        assert len(busy) >= 2, kids
        # the workers have the model and are evaluating: past their start-up (imports and
        # the model, ~0.5 s of CPU), whatever the machine's load
        while time.monotonic() < deadline and min(cpu_s(k) for k in busy[:2]) < 1.0:
            time.sleep(0.1)
        assert min(cpu_s(k) for k in busy[:2]) >= 1.0, "the workers never got going"
        assert proc.poll() is None
        masks = {ln.split(":")[0]: ln.split()[1] for ln in
                 Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                 if ln.startswith(("SigBlk", "SigIgn", "SigCgt"))}
        proc.send_signal(sig)
        try:
            _, err = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the command outlived {sig.name} by 30 s; its signal masks "
                                 f"then: {masks}") from None
        assert proc.returncode != 0
        deadline = time.monotonic() + 15
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [k for k in kids if alive(k)]
        if sig != signal.SIGKILL:
            assert err.count("Traceback") <= 1, err  # the parent's own, if any
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for k in kids:
            if alive(k):
                os.kill(k, signal.SIGKILL)
