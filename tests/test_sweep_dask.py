"""``driftswarm sweep --scheduler ADDRESS``: the draws' units on a Dask distributed
cluster (a ``LocalCluster`` of worker processes on 127.0.0.1) give bit for bit the
results of a local sweep with the same seed, through the API and the command line."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from driftswarm.analysis.robustness_map import evaluate_draws, make_draws
from driftswarm.analysis.sweep_workers import sweep_workers
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.robustness import BatchModel
from tests.procs import ROOT
from tests.test_sweep_workers import assert_same

PAPER = ROOT / "scenarios" / "paper_tree9.toml"
SQUARE = ROOT / "scenarios" / "square_maneuver.toml"


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address="127.0.0.1:0",
                                  worker_dashboard_address="127.0.0.1:0") as cluster:
        yield cluster.scheduler_address


class Count:
    """A tqdm stand-in: the draws reported done."""

    def __init__(self) -> None:
        self.n = 0

    def update(self, k: int) -> None:
        self.n += k


@pytest.mark.slow
def test_dask_sweep_equals_a_local_one_bit_for_bit(scheduler: str) -> None:
    scen = load_scenario(PAPER)
    bm = BatchModel(build_model(scen))
    draws = make_draws(scen.n, scen.dim, 900, 0.1, 2.0, seed=7)  # rotations past the certificate
    local, _, _ = evaluate_draws(bm, draws, None, unit=200)
    bar = Count()
    with sweep_workers(bm, 1, 5, scheduler=scheduler) as procs:
        assert procs is not None and procs.used == 2
        remote, _, _ = evaluate_draws(bm, draws, procs, bar, unit=200)  # 5 units, any order
    assert bar.n == 900
    assert not local.stable.all() and local.stable.any()  # both outcomes are compared
    assert_same(local, remote)
    # a moving formation: each draw's κ_critical (the crossing of theory.crossing) too
    bm = BatchModel(build_model(load_scenario(SQUARE)))
    draws = make_draws(bm.n, bm.m, 60, 0.1, 1.8, seed=5)
    local, _, _ = evaluate_draws(bm, draws, None, unit=25)
    with sweep_workers(bm, 1, 3, scheduler=scheduler) as procs:
        assert procs is not None
        remote, _, _ = evaluate_draws(bm, draws, procs, unit=25)
    assert local.kappa_critical is not None and np.isfinite(local.kappa_critical).any()
    assert_same(local, remote)


@pytest.mark.slow
def test_sweep_command_on_a_scheduler(scheduler: str, tmp_path: Path,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    from driftswarm.cli.sweep import main

    args = [str(PAPER), "--draws", "2500", "--seed", "3", "--rotation-spread", "2.0", "--json",
            "--no-progress"]
    assert main([*args, "--workers", "1"]) == 0
    here = json.loads(capsys.readouterr().out)
    assert main([*args, "--scheduler", scheduler]) == 0
    there = json.loads(capsys.readouterr().out)
    timing = {"wall_s", "cpu_s", "draws_per_s", "draws_per_cpu_s", "workers"}
    assert {k: v for k, v in here.items() if k not in timing} == \
        {k: v for k, v in there.items() if k not in timing}
    assert there["workers"] == 2 and here["workers"] == 1


def test_unreachable_scheduler_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("distributed")
    import socket

    from driftswarm.analysis import sweep_workers as sw
    from driftswarm.cli.sweep import main

    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setattr(sw, "SCHEDULER_TIMEOUT", 0.5)
    assert main([str(PAPER), "--draws", "10", "--no-progress",
                 "--scheduler", f"tcp://127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "cannot reach the scheduler" in err, err
    assert err.startswith(f"driftswarm sweep: error: --scheduler tcp://127.0.0.1:{port}")
