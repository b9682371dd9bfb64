"""Fault predictions checked against integration, without processes."""

from __future__ import annotations

import numpy as np

from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.segments import Segment, predict_segment
from tests.procs import ROOT


def test_pinning_prediction_matches_integration() -> None:
    """Engine check without processes: a pinned agent stops the drift; the free agents
    settle where predict_segment says, from any start."""
    scen_path = ROOT / "scenarios" / "paper_tree9.toml"
    scen = load_scenario(scen_path)
    model = build_model(scen)
    seg = Segment(0.0, 1e9, [], {5})
    p0 = scen.initial_positions()
    pred = predict_segment(model, scen, seg, p0)
    from driftswarm.theory.local import closed_loop_from_laws
    from driftswarm.theory.segments import segment_laws

    laws, pinned, leaders, _ = segment_laws(model, scen, seg)
    system = closed_loop_from_laws(laws, scen.n, scen.dim, tuple(sorted(pinned)), leaders)
    p = p0.reshape(-1).copy()
    for _ in range(20000):
        p = p + 0.01 * system.rhs(p)
    assert pred.shape is not None and pred.velocity is not None
    settled = p.reshape(scen.n, 2)
    np.testing.assert_allclose(settled - settled.mean(axis=0), pred.shape, atol=1e-6)
    assert pred.velocity.tolist() == [0.0, 0.0]
