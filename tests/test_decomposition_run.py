"""A leaf cut off both ways in the middle of a lockstep run: analyze measures each group
of the segment beside its own prediction, and nothing contradicts it."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from driftswarm.analysis.analyze import analyze, summary
from driftswarm.runtime.run_data import load_run
from tests.procs import ROOT, run_cli

pytestmark = pytest.mark.multiprocess


def test_cut_off_leaf_mid_run_is_measured_group_by_group(
        tmp_path: Path, run_id: str, scenario_file: Callable[..., Path]) -> None:
    """Agents 1 and 2 of the paper's tree stop hearing each other at t = 10 s until the
    end (t = 180 s). Agent 1 then hears nobody and stays where it is; agents 2..9 drift
    at their own group's velocity. The nine agents run hosted in one process (the same
    laws and wire per agent); dt = 0.04 s (a tenth of the loop's forward-Euler bound)
    changes no prediction."""
    text = (ROOT / "scenarios" / "paper_tree9.toml").read_text()
    text = text.replace("duration = 100.0", "duration = 180.0").replace("dt = 0.01\n", "dt = 0.04\n")
    text += "".join(f'\n[[faults]]\nagent = {a}\nkind = "dropout"\nat = 10.0\nneighbour = {b}\n'
                    for a, b in ((1, 2), (2, 1)))
    scen = scenario_file(text)
    res = run_cli(["run", str(scen), "--run-id", run_id, "--out", str(tmp_path),
                   "--agents-per-process", "9"], run_id, 300)
    assert res.returncode == 0, res.stderr[-3000:]
    an = analyze(load_run(tmp_path / run_id))
    out = an.to_json()
    assert out["contradictions"] == [], out["contradictions"]
    split = [s for s in out["segments"] if s["predicted"]["split"]]
    assert len(split) == 1 and split[0]["predicted"]["stable"] is True
    groups = split[0]["predicted"]["groups"]
    measured = split[0]["measured_groups"]
    assert [g["agents"] for g in groups] == [[1], [2, 3, 4, 5, 6, 7, 8, 9]]
    assert groups[0]["velocity"] == [0.0, 0.0] and np.linalg.norm(groups[1]["velocity"]) > 0.1
    for g, m in zip(groups, measured, strict=True):
        assert m is not None and m["settled"], m
        np.testing.assert_allclose(m["velocity"], g["velocity"], atol=1e-3)
        assert m["shape_error"] < 1e-3, m
    assert "contradictions none" in summary(an)
