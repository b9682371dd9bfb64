"""``driftswarm sweep`` on scenarios with bodies, in-process through the CLI's main():
each draw's verdict held against an independent computation made here from the same
draws (the sensors of a sensor sweep with the seed, the heading biases from the stream
``[seed, 1]``): the augmented system ``[[0, I], [-k A, -k I]]``'s dense spectrum for
velocity tracking, and for unicycles the rotated loop ``R_b A``'s spectrum and the drift
from its left null space."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

from driftswarm.cli.sweep import main
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.robustness import draw_sensors
from driftswarm.theory.system import closed_loop
from tests.procs import ROOT, run_cli

TRACKING = ROOT / "scenarios" / "paper_tree9_tracking_above.toml"
UNICYCLES = ROOT / "scenarios" / "paper_tree9_unicycles.toml"


def loops(path: Path, count: int, s: float, r: float, seed: int
          ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(A, c)`` (dense) of each draw's integrator closed loop."""
    scen = load_scenario(path)
    model = build_model(scen)
    ds = draw_sensors(scen.n, scen.dim, count, s, r, np.random.default_rng(seed))
    out = []
    for d in range(count):
        sysd = closed_loop(model.graph, model.p_star, ds.sensors[d], model.maneuver)
        out.append((sysd.a.toarray(), np.asarray(sysd.c)))
    return out


def unicycle_drift(a: np.ndarray, c: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """The drift (2,) of the offset points' loop ``R_b A``, ``R_b c`` (heading biases
    ``b`` (n,), rad) from its left null space; None if that loop is not stable."""
    n = len(b)
    rb = sla.block_diag(*[np.array([[math.cos(-x), -math.sin(-x)],
                                    [math.sin(-x), math.cos(-x)]]) for x in b])
    ab, cb = rb @ a, rb @ c
    ev = np.linalg.eigvals(ab)
    if ev[np.argsort(np.abs(ev))[2:]].real.min() <= 0:
        return None
    w = sla.null_space(ab.T)  # (2n, 2): left null vectors
    ones = np.kron(np.ones((n, 1)), np.eye(2))
    return np.linalg.solve(w.T @ ones, w.T @ cb)


def run(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    assert main([*args, "--json", "--workers", "1", "--no-progress"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize("gain", [0.03, 0.3])
def test_tracking_sweep_equals_the_augmented_spectra(gain: float,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = run(capsys, str(TRACKING), "--draws", "40", "--rotation-spread", "0.4",
              "--gain", str(gain))
    assert out["bodies"]["model"] == "velocity_tracking" and out["bodies"]["gain"] == gain
    unstable = 0
    for a, _ in loops(TRACKING, 40, 0.1, 0.4, 0):
        nm = a.shape[0]
        f = np.block([[np.zeros((nm, nm)), np.eye(nm)], [-gain * a, -gain * np.eye(nm)]])
        ev = np.linalg.eigvals(f)
        unstable += int(ev[np.argsort(np.abs(ev))[2:]].real.max() >= 0)
    assert 0 < unstable < 40 or gain == 0.3
    assert out["p_unstable"] == unstable / 40


def test_unicycle_sweep_with_heading_biases(capsys: pytest.CaptureFixture[str]) -> None:
    """Biases ``U[-0.8, 0.8]``: stable draws and their median drift speed as the rotated
    loop's left null space gives them."""
    out = run(capsys, str(UNICYCLES), "--draws", "20", "--heading-bias-spread", "0.8")
    assert out["bodies"]["heading_bias_spread"] == 0.8
    b = np.random.default_rng([0, 1]).uniform(-0.8, 0.8, (20, 9))
    speeds, unstable = [], 0
    for d, (a, c) in enumerate(loops(UNICYCLES, 20, 0.1, 0.2, 0)):
        v = unicycle_drift(a, c, b[d])
        if v is None:
            unstable += 1
            continue
        speeds.append(float(np.linalg.norm(v)))
    assert out["p_unstable"] == unstable / 20
    assert out["speed"]["p50"] == pytest.approx(float(np.percentile(speeds, 50)), rel=1e-9)
    # the biases matter: the scenario's own (one agent biased) drift differently
    own = run(capsys, str(UNICYCLES), "--draws", "20")
    assert own["bodies"]["heading_biases"] == "the scenario's"
    assert abs(own["speed"]["p50"] - out["speed"]["p50"]) > 1e-3


def test_mixed_sweep_equals_the_augmented_spectra(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """Unicycles (odd ids) with velocity-tracking bodies (even ids) at a shared gain 0.1:
    each draw is stable iff the system of positions and the tracking bodies' velocities,
    ``p' = R_b(-A p + c)`` on the other rows, ``p_T' = v``, ``v' = k((-A_b p + c_b)_T - v)``,
    built here, has only the drift's two zero modes on the imaginary axis; its drift is the
    rotated loop's (a tracking body's equilibrium is the integrator's)."""
    from dataclasses import replace

    from driftswarm.schema.bodies import BodySpec
    from driftswarm.schema.scenario import scenario_to_toml

    base = load_scenario(UNICYCLES)
    path = tmp_path / "mixed.toml"
    path.write_text(scenario_to_toml(replace(base, agents=tuple(
        replace(a, body=BodySpec("velocity_tracking", gain=1.0)) if a.id % 2 == 0 else a
        for a in base.agents))))
    out = run(capsys, str(path), "--draws", "40", "--rotation-spread", "0.6",
              "--heading-bias-spread", "0.5", "--gain", "0.1")
    assert out["bodies"]["model"] == "mixed" and out["bodies"]["gain"] == 0.1
    k, n = 0.1, 9
    tracking = np.array([a.id % 2 == 0 for a in base.agents])
    rows = np.flatnonzero(np.repeat(tracking, 2))
    b = np.random.default_rng([0, 1]).uniform(-0.5, 0.5, (40, n)) * ~tracking
    speeds, unstable = [], 0
    for d, (a, c) in enumerate(loops(path, 40, 0.1, 0.6, 0)):
        rb = sla.block_diag(*[np.array([[math.cos(-x), -math.sin(-x)],
                                        [math.sin(-x), math.cos(-x)]]) for x in b[d]])
        ab = rb @ a  # the stability of x' = F x + g does not depend on g
        f = np.zeros((18 + len(rows), 18 + len(rows)))
        f[:18, :18] = -ab
        f[rows, :] = 0.0
        for j, r in enumerate(rows):
            f[r, 18 + j] = 1.0  # p_T' = v
            f[18 + j, :18] = -k * ab[r]  # v' = k(-A_b p + c_b - v)_T
            f[18 + j, 18 + j] = -k
        ev = np.linalg.eigvals(f)
        if ev[np.argsort(np.abs(ev))[2:]].real.max() >= 0:
            unstable += 1
            continue
        v = unicycle_drift(a, c, b[d])
        assert v is not None
        speeds.append(float(np.linalg.norm(v)))
    assert 0 < unstable < 40
    assert out["p_unstable"] == unstable / 40
    assert out["speed"]["p50"] == pytest.approx(float(np.percentile(speeds, 50)), rel=1e-9)


def test_body_map_over_gain_and_rotation(tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = run(capsys, str(TRACKING), "--draws", "10", "--map", "gain=0.005,2 x R=0.3",
              "--out", str(tmp_path))
    assert out["axes"]["y"] == {"name": "gain", "values": [0.005, 2.0]}
    assert [c["bodies"]["gain"] for c in out["grid"]] == [0.005, 2.0]
    assert out["grid"][0]["p_unstable"] > out["grid"][1]["p_unstable"]
    assert (tmp_path / "sweep.png").stat().st_size > 0
    assert json.loads((tmp_path / "sweep.json").read_text()) == out


@pytest.mark.parametrize(("path", "args", "words"), [
    (UNICYCLES, ["--gain", "2"], "--gain is for velocity_tracking"),
    (TRACKING, ["--heading-bias-spread", "0.1"], "for unicycles"),
    (TRACKING, ["--map", "B=0,1 x R=0.1"], "does not apply"),
    (TRACKING, ["--map", "gain=0,1 x R=0.1"], "must be within (0, 1e+06]"),
    (TRACKING, ["--gain", "2e6"], "must be within (0, 1e+06]"),  # what a run would refuse
    (UNICYCLES, ["--heading-bias-spread", "101"], "must be within [0, 100]"),
    (TRACKING, ["--map", "speed=1 x R=0.1"], "unknown map dimension"),
    (ROOT / "scenarios" / "paper_tree9.toml", ["--gain", "1"], "need a scenario with bodies"),
    (TRACKING, ["--map", "gain=0.1,1 x R=0.1", "--check", "1"], "does not combine with --map"),
    (ROOT / "scenarios" / "paper_tree9.toml", ["--map", "0.1 x 0.1", "--check", "1"],
     "does not combine with --map"),
])
def test_bad_body_options_exit_2_with_one_line(path: Path, args: list[str], words: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main([str(path), *args, "--workers", "1"])
    assert exc.value.code == 2
    assert words in capsys.readouterr().err.strip().splitlines()[-1]


def test_body_model_travels_to_workers() -> None:
    """Workers get the model pickled (spawn, Dask): the copy evaluates a unit alike."""
    import pickle

    from driftswarm.analysis.body_maps import BodyPoint, body_draws, body_model

    for path, point in ((TRACKING, BodyPoint(0.1, 0.4, gain=0.03)),
                        (UNICYCLES, BodyPoint(0.1, 0.2, heading_bias_spread=0.8))):
        scen = load_scenario(path)
        bm = body_model(scen)
        draws = body_draws(scen, point, 12, 3)
        a, b = bm.evaluate(draws), pickle.loads(pickle.dumps(bm)).evaluate(draws)
        np.testing.assert_array_equal(a.stable, b.stable)
        np.testing.assert_array_equal(a.speed, b.speed)
        assert b.kappa_critical is None
        piece = draws[3:7]
        np.testing.assert_array_equal(bm.evaluate(piece).stable, a.stable[3:7])


TWO_BODIES = """name = "two-bodies"
dim = 2

[[agents]]
id = 1
reference = [10.0, 0.0]
body = BODY

[[agents]]
id = 2
reference = [0.0, 0.0]
sensor = { scale = 1.2 }
body = BODY

[[edges]]
tail = 1
head = 2

[run]
dt = 0.01
duration = 30.0
seed = 2
initial_spread = 1.0
"""


@pytest.mark.multiprocess
@pytest.mark.timeout(300)
@pytest.mark.parametrize(("body", "args"), [
    ('{ model = "velocity_tracking", gain = 4.0 }', ["--gain", "2"]),
    ('{ model = "unicycle", heading = 0.2 }', ["--heading-bias-spread", "0.3"]),
], ids=["tracking", "unicycles"])
def test_sweep_check_runs_a_body_draw_for_real(tmp_path: Path, body: str,
                                                args: list[str]) -> None:
    """``sweep --check 1`` on bodies: draw 0 runs as a distributed lockstep run with the
    draw's sensors and body parameters, and the drift it shows is the drift computed here
    for that draw: the integrator's for velocity tracking, the rotated loop's for
    unicycles with the draw's heading biases (far from the unbiased drift)."""
    path = tmp_path / "two.toml"
    path.write_text(TWO_BODIES.replace("BODY", body))
    res = run_cli(["sweep", str(path), "--draws", "20", *args, "--check", "1", "--json",
                   "--workers", "1"], "sweep-check-bodies", 240)
    assert res.returncode == 0, res.stderr[-3000:]
    (row,) = json.loads(res.stdout)["check"]
    assert row["exit_code"] == 0 and row["stable"] and row["settled"], row
    a, c = loops(path, 20, 0.1, 0.2, 0)[0]  # draw 0 of the 20 (drawn together)
    if "unicycle" in body:
        biases = np.random.default_rng([0, 1]).uniform(-0.3, 0.3, (20, 2))[0]
        expected = unicycle_drift(a, c, biases)
        plain = unicycle_drift(a, c, np.zeros(2))
        assert expected is not None and plain is not None
        assert np.linalg.norm(expected - plain) > 1e-2, (expected, plain)
    else:
        expected = unicycle_drift(a, c, np.zeros(2))  # no rotation: the integrator's drift
        assert expected is not None
    np.testing.assert_allclose(row["predicted_velocity"], expected, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(row["measured_velocity"], expected, rtol=1e-4, atol=1e-6)
