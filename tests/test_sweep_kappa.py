"""The sweep's per-draw κ_critical: the crossing ``predict`` finds, draw by draw.

Each draw's value is held against ``predict`` run on that draw's scenario (the sensors
written into the scenario, an independent path: scenario → model → the stability module's
own deflation), and against the dense spectrum of the loop assembled from the agents'
own laws at gains below it (``tests.test_kappa_critical.brute_rates``). Above the size
the sweep solves the bialternate pencil for (:data:`SWEEP_BIALTERNATE_LIMIT`, switched
off here to reach it on small systems) the value is a certified lower bound, with a
proven upper bound beside it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import driftswarm.theory.robustness as robustness
from driftswarm.analysis.robustness_map import summarize_draws
from driftswarm.schema.scenario import ManeuverSpec, Scenario, load_scenario, parse_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.theory.robustness import BatchModel, Draws, draw_sensors
from tests.procs import ROOT
from tests.test_hurwitz import drawn, hexagon_maneuver
from tests.test_kappa_critical import WINDOW, brute_rates

SCEN = ROOT / "scenarios"


def predicted(scen: Scenario) -> float | None:
    """``predict``'s κ_critical of a scenario."""
    pred = predict(scen)
    assert pred.maneuver is not None
    return pred.maneuver.kappa_critical


def assert_never_above_an_unstable_gain(scen: Scenario, kc: float) -> None:
    """No gain in ``[10⁻³ |κ|, kc)`` (200 geometric points) makes the agents' loop
    unstable (dense spectrum)."""
    assert scen.maneuver is not None
    k0 = abs(scen.maneuver.kappa)
    top = kc if math.isfinite(kc) else 1e4 * k0
    if top <= 1e-3 * k0:
        return
    grid = np.geomspace(1e-3 * k0, top * (1 - 1e-7), 200)
    assert np.all(brute_rates(scen, grid) > -1e-9), kc


def own_sensors(scen: Scenario) -> Draws:
    """One 2D draw holding the scenario's own sensors."""
    scales = np.array([[a.scale for a in scen.agents]])
    angles = np.array([[float(a.rotation) for a in scen.agents]])
    c, s = np.cos(angles), np.sin(angles)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    return Draws(scales, angles, rot, angles)


def test_per_draw_kappa_critical_is_predicts_on_the_draws_scenario() -> None:
    """2D complex form (hexagon), 2D matrix μ (square, the sensor-free crossing at 10 κ)
    and 3D (pyramid): each draw's κ_critical is predict's on the scenario with that
    draw's sensors written in (to 1e-9 relative), is exact (lower = upper), and no gain
    below it is unstable."""
    tetra = load_scenario(SCEN / "tetra3d.toml")
    man = build_model(tetra).maneuver
    assert tetra.maneuver is not None and man is not None
    tetra = replace(tetra, maneuver=ManeuverSpec(tetra.maneuver.velocity, man.kappa))
    cases = [(hexagon_maneuver(), 0.6, 3), (load_scenario(SCEN / "square_maneuver.toml"), 1.0, 2),
             (tetra, 0.4, 2)]
    finite = 0
    for scen, spread, count in cases:
        bm = BatchModel(build_model(scen))
        assert bm.kappa_critical_exact
        draws = draw_sensors(scen.n, scen.dim, count, 0.2, spread, np.random.default_rng(8))
        low, high = bm.kappa_critical_bracket(draws.sensors)
        np.testing.assert_array_equal(low, high)
        for b in range(count):
            one = drawn(scen, draws, b)
            want = predicted(one)
            assert want is not None
            assert math.isclose(low[b], want, rel_tol=1e-9), (scen.name, b, low[b], want)
            assert_never_above_an_unstable_gain(one, float(low[b]))
            finite += math.isfinite(want) and want > 0
    assert finite >= 5


def window_draw() -> tuple[Scenario, float]:
    """The 6-agent tree of ``tests.test_kappa_critical.WINDOW`` with v* scaled by f so that
    its narrow window of instability falls between two points of the sweep's geometric
    grid (the scan its certified bracket still uses).

    Unscaled, the loop is unstable on about [3.0725, 3.3415] and again from 3.4287. v*
    scaled by f scales every μ by f, so every crossing by 1/f. The grid points are
    ``|κ| 10^(−3 + 7j/60)``; f = 3.385 / (|κ| 10^(−3 + 34·7/60)) puts point 34 at
    3.385 / f, inside the stable gap (3.3415, 3.4287)/f, and point 33 (a factor 1.31
    lower) at 2.588 / f, below the window: both stable, the window in between. Returns
    the scenario and f."""
    scen = parse_scenario(WINDOW)
    assert scen.maneuver is not None
    k0 = abs(scen.maneuver.kappa)
    f = 3.385 / (k0 * 10 ** (-3 + 34 * 7 / 60))
    return replace(scen, maneuver=ManeuverSpec(scen.maneuver.velocity * f,
                                               scen.maneuver.kappa)), f


def test_a_window_the_grid_steps_over_is_found() -> None:
    """The geometric grid and bisection (the bracket's scan) alone would report a
    crossing above the window, at a gain past a proven unstable one; the per-draw value
    is the window's start 3.0725 / f (predict's), and the loop at 3.2 / f is unstable
    (dense spectrum of the agents' own loop)."""
    scen, f = window_draw()
    bm = BatchModel(build_model(scen))
    draw = own_sensors(scen)
    np.testing.assert_allclose(draw.sensors[0], build_model(scen).sensors, atol=1e-15)
    grid_low, grid_high = bm._kappa_grid(draw.sensors)
    assert brute_rates(scen, np.array([3.2 / f]))[0] < 0
    assert grid_low[0] > 3.35 / f  # the grid alone stepped over the window
    grid_only = 0.5 * (grid_low[0] + grid_high[0])  # the grid's own answer
    assert grid_only > 3.35 / f
    kc = bm.kappa_critical(draw.sensors)[0]
    assert 3.072 / f < kc < 3.0728 / f
    want = predicted(scen)
    assert want is not None and math.isclose(kc, want, rel_tol=1e-9)
    assert_never_above_an_unstable_gain(scen, float(kc))


def test_certified_bracket_above_the_pencil_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    """With the per-draw pencil switched off (as above :data:`SWEEP_BIALTERNATE_LIMIT`):
    each draw's value is a lower bound of predict's exact κ_critical and its upper bound
    above it; on the window draw the bracket holds the window's start, not the grid's
    value above it; the summary's fraction bounds hold the exact fraction."""
    monkeypatch.setattr(robustness, "SWEEP_BIALTERNATE_LIMIT", 0)
    scen, f = window_draw()
    bm = BatchModel(build_model(scen))
    assert not bm.kappa_critical_exact
    low, high = bm.kappa_critical_bracket(own_sensors(scen).sensors)
    assert low[0] <= 3.0725 / f <= high[0]
    scen = hexagon_maneuver()
    bm = BatchModel(build_model(scen))
    draws = draw_sensors(scen.n, 2, 4, 0.2, 0.6, np.random.default_rng(8))
    res = bm.evaluate(draws)
    assert res.kappa_critical is not None and res.kappa_critical_upper is not None
    exact = []
    for b in range(len(draws)):
        want = predicted(drawn(scen, draws, b))
        assert want is not None
        exact.append(want)
        assert res.kappa_critical[b] <= want * (1 + 1e-9) <= res.kappa_critical_upper[b] * (
            1 + 2e-9)
        assert res.kappa_critical[b] > 0.2 * want  # a bound worth stating
    summ = summarize_draws(scen, res, 0.2, 0.6, 8, 1.0)
    assert summ.kappa_exceeds_critical_bounds is not None
    lo, hi = summ.kappa_exceeds_critical_bounds
    true = float(np.mean(np.array(exact) < abs(scen.maneuver.kappa)))  # type: ignore[union-attr]
    assert lo <= true <= hi
    assert summ.kappa_critical_basis is not None
    assert summ.kappa_critical_basis.startswith("certified lower bound")


def test_lyapunov_radius_holds_on_random_matrices() -> None:
    """The certified step of :func:`~driftswarm.theory.crossing.lyapunov_radius`: for
    random stable Y (6 × 6, some far from normal) and random directions Y_Λ, every
    ``Y − t Y_Λ`` with ``0 ≤ t ≤ r`` is stable (dense spectrum at 60 points), and r is
    not vacuous (the first t at which it is not stable, along a scan, is at most 200
    times r)."""
    from driftswarm.theory.crossing import lyapunov_radius

    rng = np.random.default_rng(19)
    seen = 0
    for k in range(30):
        m = rng.normal(size=(6, 6)) * (1.0 if k % 2 else 4.0)
        y = m - (np.linalg.eigvals(m).real.min() - rng.uniform(0.05, 1.0)) * np.eye(6)
        y_l = rng.normal(size=(6, 6))
        r = lyapunov_radius(y, y_l)
        if r is None:
            continue
        ts = np.linspace(0.0, r, 60)
        rates = np.linalg.eigvals(y[None] - ts[:, None, None] * y_l[None]).real.min(axis=1)
        assert np.all(rates > 0), (k, r)
        scan = r * np.geomspace(1.0, 1e3, 200)
        bad = np.linalg.eigvals(y[None] - scan[:, None, None] * y_l[None]).real.min(axis=1) <= 0
        if bad.any():
            assert scan[np.argmax(bad)] <= 200 * r
            seen += 1
    assert seen >= 10
