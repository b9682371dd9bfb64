"""``driftswarm sweep``: the batched draws held against an independent integration of
each draw's closed loop, the draws' statistics, and the command line."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy.linalg import expm

from driftswarm.analysis.robustness_map import parse_map
from driftswarm.cli.main import main as cli
from driftswarm.cli.sweep import main
from driftswarm.schema.scenario import ManeuverSpec, Scenario, load_scenario, with_sensors
from driftswarm.theory.local import closed_loop_from_laws, local_laws
from driftswarm.theory.model import build_model
from driftswarm.theory.robustness import BatchModel, draw_sensors, wilson_interval
from driftswarm.theory.stability import kappa_critical
from tests.procs import ROOT

PAPER = ROOT / "scenarios" / "paper_tree9.toml"
SQUARE = ROOT / "scenarios" / "square_maneuver.toml"


def integrated(scen: Scenario, horizon: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions at ``horizon`` and ``horizon + 1`` s of ``p' = -A p + c``, the loop
    assembled from each agent's own law, by the matrix exponential of the affine system
    (no linear solve of the engine's)."""
    model = build_model(scen)
    system = closed_loop_from_laws(local_laws(model, scen.ids), scen.n, scen.dim)
    size = scen.n * scen.dim
    aug = np.zeros((size + 1, size + 1))
    aug[:size, :size] = -system.a.toarray()
    aug[:size, size] = system.c
    x0 = np.append(scen.initial_positions().reshape(-1), 1.0)
    at_t = expm(aug * horizon) @ x0
    at_t1 = expm(aug) @ at_t
    return at_t[:size].reshape(scen.n, -1), at_t1[:size].reshape(scen.n, -1)


@pytest.mark.slow
@pytest.mark.parametrize(("path", "spread"),
                         [(PAPER, 2.2), (ROOT / "scenarios" / "hexagon_cycles.toml", 2.0)])
def test_draws_agree_with_an_integration_of_each_draw(path: Path, spread: float) -> None:
    """150 draws per scenario, misaligned up to ``spread`` rad so that many are unstable:
    stable draws drift and settle into the shape the batch says; unstable ones grow."""
    scen = load_scenario(path)
    bm = BatchModel(build_model(scen))
    draws = draw_sensors(scen.n, scen.dim, 150, 0.2, spread, np.random.default_rng(5))
    res = bm.evaluate(draws)
    tails, heads = scen.edge_arrays()
    zstar = scen.reference()[tails] - scen.reference()[heads]
    checked = {True: 0, False: 0}
    blew_up = 0
    for b in range(len(draws)):
        drawn = with_sensors(scen, draws.scales[b], draws.params[b])
        rates = np.linalg.eigvals(-closed_loop_from_laws(
            local_laws(build_model(drawn), drawn.ids), drawn.n, drawn.dim).a.toarray())
        slow = -np.sort(rates.real)[-drawn.dim - 1]  # the slowest non-zero mode's rate
        growth = float(rates.real.max())  # of -A: > 0 when some mode grows
        if not res.stable[b]:
            assert growth > 1e-9
            if growth > 0.05:  # fast enough to watch it blow up
                p_t, _ = integrated(drawn, 15.0 / growth)
                assert np.linalg.norm(p_t[tails] - p_t[heads]) > 1e5
                blew_up += 1
        else:
            if slow < 0.02:
                continue  # would need a very long integration to settle
            p_t, p_t1 = integrated(drawn, 40.0 / slow)
            v = (p_t1 - p_t).mean(axis=0)
            np.testing.assert_allclose(np.linalg.norm(v), res.speed[b], rtol=1e-6, atol=1e-9)
            z = p_t[tails] - p_t[heads]
            err = np.linalg.norm(z - zstar, axis=1).max()
            np.testing.assert_allclose(err, res.shape_error[b], rtol=1e-6, atol=1e-8)
        checked[bool(res.stable[b])] += 1
    assert min(checked.values()) >= 20 and blew_up >= 10, (checked, blew_up)


def test_kappa_critical_per_draw_matches_the_single_system_scan() -> None:
    """The batched path (deflation, sign and draw layout) gives each draw the value of the
    single-system function; both solve the same crossing problem, so this checks the
    plumbing: the value itself is held against dense spectra in tests/test_sweep_kappa.py
    and tests/test_kappa_critical.py."""
    scen = load_scenario(ROOT / "scenarios" / "tetra3d.toml")
    model = build_model(scen)
    assert model.maneuver is not None
    draws = draw_sensors(scen.n, 3, 6, 0.1, 0.3, np.random.default_rng(2))
    batch = BatchModel(model).kappa_critical(draws.sensors)
    for b in range(len(draws)):
        one = kappa_critical(model.graph, model.p_star, model.maneuver, draws.sensors[b])
        assert one is not None and math.isclose(batch[b], one, rel_tol=1e-9)


def test_square_maneuver_kappa_critical_is_the_sensor_free_zero_crossing() -> None:
    """The square maneuver's κ_critical is the same 10 κ for every draw (not a bug): the
    loop the agents run with v* scaled by 10 (μ scaled by 10, the same as κ → 10 κ with μ
    held) has a third zero eigenvalue whatever the sensors, is stable at 9.9 and unstable
    at 10.1 (numpy.linalg.eigvals of the matrix assembled from the agents' laws)."""
    scen = load_scenario(SQUARE)
    assert scen.maneuver is not None and scen.maneuver.kappa == 0.1
    draws = draw_sensors(scen.n, 2, 8, 0.2, 1.0, np.random.default_rng(4))
    batch = BatchModel(build_model(scen)).kappa_critical(draws.sensors)
    np.testing.assert_allclose(batch, 1.0, rtol=1e-9)
    for b in range(len(draws)):
        rates = {}
        for factor in (9.9, 10.0, 10.1):
            moved = replace(with_sensors(scen, draws.scales[b], draws.params[b]),
                            maneuver=ManeuverSpec(scen.maneuver.velocity * factor, 0.1))
            ev = np.linalg.eigvals(closed_loop_from_laws(
                local_laws(build_model(moved), moved.ids), moved.n, moved.dim).a.toarray())
            ev = ev[np.argsort(np.abs(ev))]
            rates[factor] = ev[2:].real.min()
            if factor == 10.0:
                assert np.abs(ev[:3]).max() < 1e-9  # the third zero, any sensors
        assert rates[9.9] > 1e-4 and rates[10.1] < -1e-4, rates


def test_draws_are_seeded_and_within_their_spreads() -> None:
    a = draw_sensors(5, 3, 400, 0.2, 0.7, np.random.default_rng(9))
    b = draw_sensors(5, 3, 400, 0.2, 0.7, np.random.default_rng(9))
    c = draw_sensors(5, 3, 400, 0.2, 0.7, np.random.default_rng(10))
    assert np.array_equal(a.sensors, b.sensors) and not np.array_equal(a.sensors, c.sensors)
    assert a.scales.min() >= 0.8 and a.scales.max() <= 1.2
    rot = a.rotations.reshape(-1, 3, 3)
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    angle = np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1) / 2, -1, 1))
    np.testing.assert_allclose(angle, a.angles.reshape(-1), atol=1e-9)
    assert a.angles.max() <= 0.7
    # the axis is uniform on the sphere: its mean is near 0
    axes = a.params.reshape(-1, 3) / np.maximum(a.angles.reshape(-1, 1), 1e-300)
    assert np.linalg.norm(axes.mean(axis=0)) < 0.15


def test_wilson_interval_known_values() -> None:
    """Values of the 95 % Wilson score interval (z = 1.96) worked out by hand."""
    lo, hi = wilson_interval(5, 10)
    assert math.isclose(lo, 0.2365931, abs_tol=1e-6) and math.isclose(hi, 0.7634069, abs_tol=1e-6)
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and math.isclose(hi, 0.2775328, abs_tol=1e-6)
    assert wilson_interval(10, 10)[1] == 1.0


def test_sweep_json_summary(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli(["sweep", str(SQUARE), "--draws", "300", "--rotation-spread", "0.4",
                "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["draws"] == 300 and 0.0 <= out["p_unstable"] <= 1.0
    lo, hi = out["p_unstable_ci"]
    assert lo <= out["p_unstable"] <= hi
    assert set(out["speed"]) == {"p05", "p50", "p95"}
    assert out["speed"]["p05"] <= out["speed"]["p50"] <= out["speed"]["p95"]
    assert "kappa_exceeds_critical" in out and list(out)[-1] == "draws_per_s"
    assert out["draws_per_s"] > 0


def test_sweep_map_writes_the_grid_and_the_figure(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(PAPER), "--draws", "200", "--map", "0,0.2 x 0.5,1.6,2.4",
                 "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "sweep.json").read_text())
    assert len(doc["grid"]) == 6
    by_r = {c["rotation_spread"]: c["p_unstable"] for c in doc["grid"] if c["scale_spread"] == 0}
    assert by_r[0.5] == 0.0 and by_r[2.4] > 0.2  # certified vs far from it
    png = (tmp_path / "sweep.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000


@pytest.mark.parametrize("grid", ["0.1,0.2", "a x 1", "0.1 x", "1.5 x 0.2", "0.1 x -1"])
def test_bad_map_is_one_line_and_exit_2(grid: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError):
        parse_map(grid)
    with pytest.raises(SystemExit) as info:
        main([str(PAPER), "--map", grid])
    assert info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("driftswarm sweep: error:")
