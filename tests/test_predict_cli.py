"""``driftswarm predict --json``: the documented keys, full float64 precision."""

from __future__ import annotations

import json

import numpy as np
import pytest

from driftswarm.cli.main import main
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.predict import build_model, predict
from driftswarm.theory.steady import steady_state
from tests.procs import ROOT


def run_json(capsys: pytest.CaptureFixture[str], name: str) -> dict:
    assert main(["predict", str(ROOT / "scenarios" / name), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_paper_keys_and_consistency(capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "paper_tree9.toml")
    for key in ("velocity", "relative_positions", "shape", "stable", "eigenvalues",
                "delay_margin", "max_euler_step"):
        assert key in out
    assert "kappa" not in out
    assert len(out["velocity"]) == 2 and len(out["relative_positions"]) == 8
    assert len(out["shape"]) == 9 and len(out["eigenvalues"]) == 16
    shape = np.array(out["shape"])
    np.testing.assert_allclose(shape.mean(axis=0), 0.0, atol=1e-12)
    scen = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    z = shape[[scen.index_of(e.tail) for e in scen.edges]] - \
        shape[[scen.index_of(e.head) for e in scen.edges]]
    np.testing.assert_allclose(z, out["relative_positions"], atol=1e-12)
    # full precision: the JSON round-trips the engine's float64 exactly
    ss = steady_state(build_model(scen).system())
    assert out["velocity"] == ss.velocity.tolist()
    assert out["tree_formula_gap"] < 1e-12
    assert out["stable"] is True


def test_maneuver_keys(capsys: pytest.CaptureFixture[str]) -> None:
    out = run_json(capsys, "square_maneuver.toml")
    assert out["kappa"] == 0.1
    assert 0 < out["kappa_bound"] <= out["kappa_critical"]
    np.testing.assert_allclose(out["velocity"], [1.0, 0.0], atol=1e-12)
    assert out["maneuver"]["matrix_mu_agents"] == [3, 4]


def test_text_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["predict", str(ROOT / "scenarios" / "two_agent_scale.toml")]) == 0
    text = capsys.readouterr().out
    assert "velocity" in text and "stable" in text and "delay margin" in text


def test_every_shipped_scenario_predicts() -> None:
    for path in sorted((ROOT / "scenarios").glob("*.toml")):
        out = predict(load_scenario(path)).to_json()
        assert out["steady_residual"] < 1e-9
        json.dumps(out, allow_nan=False)
