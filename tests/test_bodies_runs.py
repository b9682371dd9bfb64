"""Bodies in the distributed runtime: lockstep runs over Zenoh beside independent
centralised integrations of the same body models and beside the theory.

The centralised integrations here are written from the equations, not from the world's
code: the law ``u = -A q + c`` of the integrator model (:meth:`Model.system`), the
offset-point mapping with the heading estimate, and the exact one-tick solutions of
the unicycle (``ω ≠ 0`` and straight cases apart) and of ``v̇ = k (u - v)``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from driftswarm.analysis.analyze import analyze
from driftswarm.runtime.run_data import RunData, load_run
from driftswarm.schema.scenario import Scenario, parse_scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from tests.procs import ROOT, run_cli

pytestmark = pytest.mark.multiprocess
UNI = ROOT / "scenarios" / "paper_tree9_unicycles.toml"


def integrator_law(scen: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """``(A, c)`` of the scenario's law without bodies (dense)."""
    sys0 = build_model(scen).system()
    return sys0.a.toarray(), sys0.c


def central_unicycles(scen: Scenario, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Offset points (steps+1, n, 2) and headings (steps+1, n) of the lockstep run's
    model, integrated here: each tick, u from the offset points, (v, ω) with θ + b,
    then the unicycle's exact motion at constant inputs."""
    a, c = integrator_law(scen)
    n, dt = scen.n, scen.run.dt
    ell = np.array([ag.body.offset for ag in scen.agents])
    b = np.array([ag.body.heading_bias for ag in scen.agents])
    q = scen.initial_positions().copy()
    th = np.array([ag.body.heading for ag in scen.agents])
    qs, ths = [q.copy()], [th.copy()]
    for _ in range(steps):
        u = (-(a @ q.ravel()) + c).reshape(n, 2)
        est = th + b
        v = np.cos(est) * u[:, 0] + np.sin(est) * u[:, 1]
        w = (-np.sin(est) * u[:, 0] + np.cos(est) * u[:, 1]) / ell
        x = q - ell[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
        th1 = th + w * dt
        turning = np.abs(w) > 1e-12
        wt = np.where(turning, w, 1.0)
        dx = np.where(turning, v / wt * (np.sin(th1) - np.sin(th)), v * dt * np.cos(th))
        dy = np.where(turning, v / wt * (np.cos(th) - np.cos(th1)), v * dt * np.sin(th))
        x = x + np.stack([dx, dy], axis=1)
        th = th1
        q = x + ell[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)
        qs.append(q.copy())
        ths.append(th.copy())
    return np.array(qs), np.array(ths)


def central_tracking(scen: Scenario, steps: int) -> np.ndarray:
    """Positions (steps+1, n, m) of velocity-tracking bodies, integrated here: u from
    the positions each tick, then ``p += u h + (v - u)(1 - e^{-kh})/k``,
    ``v = u + (v - u) e^{-kh}``."""
    a, c = integrator_law(scen)
    n, m, dt = scen.n, scen.dim, scen.run.dt
    k = np.array([ag.body.gain for ag in scen.agents])[:, None]
    p, v = scen.initial_positions().copy(), np.zeros((n, m))
    out = [p.copy()]
    for _ in range(steps):
        u = (-(a @ p.ravel()) + c).reshape(n, m)
        e = np.exp(-k * dt)
        p = p + u * dt + (v - u) * (1 - e) / k
        v = u + (v - u) * e
        out.append(p.copy())
    return np.array(out)


def lockstep(tmp_path: Path, run_id: str, scen_path: Path, *extra: str) -> RunData:
    res = run_cli(["run", str(scen_path), "--run-id", run_id, "--out", str(tmp_path), *extra],
                  run_id, timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    run = load_run(tmp_path / run_id)
    assert run.meta["missing_commands"] == 0 and run.meta["malformed"]["total"] == 0
    return run


def test_unicycle_lockstep_equals_central_bodies_within_the_sampling_bound(
        tmp_path: Path, run_id: str) -> None:
    """The paper's tree on unicycles, agent 3 with a heading bias, three agents per
    process (the batched path): positions and headings equal the centralised
    integration (1e-9), and the offset points stay within the stated bound of an
    integrator run with the actuation rotations q̇ = R(-b) u.

    The bound: from the same state, a unicycle tick moves q by ``∫₀ʰ R(ω s) ds R(-b) u``
    and the Euler step of the rotated integrator by ``h R(-b) u``; their gap is at most
    ``|ω| h² |u| / 2`` per agent (``|R(ωs) - I| ≤ |ω| s``). The error obeys
    ``e⁺ = Φ e + δ_k`` with ``Φ = I - h R_b A`` (the law is linear), so
    ``|e_N| ≤ max_j ‖Φ^j‖ · Σ_k |δ_k|``.
    """
    run = lockstep(tmp_path, run_id, UNI, "--duration", "6", "--agents-per-process", "3")
    scen = run.scenario
    steps = len(run.t) - 1
    q, th = central_unicycles(scen, steps)
    np.testing.assert_allclose(run.positions, q, rtol=0, atol=1e-9)
    assert run.headings is not None
    d = np.abs(np.remainder(run.headings - th + math.pi, 2 * math.pi) - math.pi)
    assert d.max() < 1e-9
    # the integrator run with actuation rotations, and the bound
    a, c = integrator_law(scen)
    n, h = scen.n, scen.run.dt
    b = np.array([ag.body.heading_bias for ag in scen.agents])
    rb = np.zeros((2 * n, 2 * n))
    for i in range(n):
        rb[2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[math.cos(-b[i]), -math.sin(-b[i])],
                                                 [math.sin(-b[i]), math.cos(-b[i])]]
    p = scen.initial_positions().ravel()
    phi = np.eye(2 * n) - h * rb @ a
    gap, norm_pow, power, local = [0.0], 1.0, np.eye(2 * n), 0.0
    for k in range(steps):
        u = (-(a @ q[k].ravel()) + c).reshape(n, 2)
        ell = np.array([ag.body.offset for ag in scen.agents])
        est = th[k] + b
        w = (-np.sin(est) * u[:, 0] + np.cos(est) * u[:, 1]) / ell
        local += float(np.linalg.norm(np.abs(w) * h * h * np.linalg.norm(u, axis=1) / 2))
        p = p + h * (rb @ (-(a @ p) + c))
        gap.append(float(np.linalg.norm(run.positions[k + 1].ravel() - p)))
        power = phi @ power
        norm_pow = max(norm_pow, float(np.linalg.norm(power, 2)))
    bound = norm_pow * local
    assert max(gap) <= bound, (max(gap), bound)
    assert max(gap) > 1e-3 * bound  # the bound is not vacuous here
    # the recording and the analysis carry the bodies
    js = analyze(run).to_json()
    assert js["bodies"]["limited_inputs"] == 0 and js["bodies"]["departure_max"] is not None
    pred = json.loads((tmp_path / run_id / "prediction.json").read_text())
    assert pred["bodies"]["heading_biases"][2] == 0.05
    # the view draws each heading: an arrow from the axle to the offset point
    from tests.test_viz import column, rrd_entities

    rrd = tmp_path / "replay.rrd"
    res = run_cli(["view", str(tmp_path / run_id), "--rrd", str(rrd)], "view-" + run_id, 120)
    assert res.returncode == 0, res.stderr[-2000:]
    ents = rrd_entities(rrd)
    origins = column(ents["/swarm/bodies/heading"], "Arrows2D:origins")
    vectors = column(ents["/swarm/bodies/heading"], "Arrows2D:vectors")
    agents = column(ents["/swarm/agents"], "Points2D:positions")
    assert len(origins) == len(agents) and all(len(o) == 9 for o in origins)
    np.testing.assert_allclose(np.array(origins[-1]) + np.array(vectors[-1]),
                               np.array(agents[-1]), atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(np.array(vectors[-1]), axis=1), 0.5, atol=1e-5)
    # the exports carry the headings: a CSV column, Foxglove orientations and arrows
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from driftswarm.analysis.export import export

    csv_path = export(run, "csv", tmp_path / "csv")[0]  # states.csv, then events.csv ...
    header = csv_path.read_text().splitlines()[0].split(",")
    assert "heading" in header
    row = csv_path.read_text().splitlines()[-1].split(",")
    assert float(row[header.index("heading")]) == pytest.approx(run.headings[-1, -1], abs=1e-12)
    (fox,) = export(run, "foxglove", tmp_path / "fox")
    with open(fox, "rb") as f:
        msgs = [(s_, m) for s_, ch, m in make_reader(f).iter_messages() if ch.topic == "/swarm"]
    schema, msg = msgs[-1]
    update = DecoderFactory().decoder_for("protobuf", schema)(msg.data)  # type: ignore[misc]
    agents = update.entities[0]
    assert len(agents.arrows) == 9
    q = agents.spheres[-1].pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(run.headings[-1, -1], abs=1e-9)


TRACK2 = """name = "tracking-pair"
dim = 2
[[agents]]
id = 1
reference = [0.0, 0.0]
sensor = {{ scale = 1.0, rotation = 1.0 }}
[[agents]]
id = 2
reference = [4.0, 0.0]
sensor = {{ scale = 1.5, rotation = 1.0 }}
[[edges]]
tail = 1
head = 2
weight = 1.5
[bodies]
model = "velocity_tracking"
gain = {gain!r}
[run]
dt = 0.02
duration = 40.0
initial_spread = 0.5
"""


@pytest.mark.parametrize("factor", [0.8, 1.25])
def test_velocity_tracking_around_the_critical_gain(tmp_path: Path, run_id: str,
                                                    factor: float) -> None:
    """Two misaligned agents whose closed loop has complex eigenvalues: their critical
    inner-loop gain is ~4.9 1/s. At 0.8× it the lockstep run diverges (the relative
    position's error grows); at 1.25× it converges to the predicted drift. Either way
    the run equals the centralised integration of the same bodies (1e-9).

    Sampling (commands held for dt = 0.02 s) shifts the rates a little but not the
    verdict here: the exact sampled-data rates are +0.20 1/s and -0.11 1/s."""
    kc = predict(parse_scenario(TRACK2.format(gain=1.0))).bodies.critical_gain  # type: ignore[union-attr]
    assert kc is not None and 4.0 < kc < 6.0
    path = tmp_path / "pair.toml"
    path.write_text(TRACK2.format(gain=factor * kc))
    run = lockstep(tmp_path, run_id, path)
    scen = run.scenario
    np.testing.assert_allclose(run.positions, central_tracking(scen, len(run.t) - 1),
                               rtol=0, atol=1e-9)
    assert run.body_velocities is not None
    pred = predict(scen)
    assert pred.stable is (factor > 1)
    z = run.positions[:, 0] - run.positions[:, 1]
    err = np.linalg.norm(z - pred.relative_positions[0], axis=1)
    if factor < 1:
        assert err[-1] > 20 * err[0]
        return
    assert err[-1] < 0.05 * err[0]
    k = int(5.0 / scen.run.dt)
    v = (run.positions[-1] - run.positions[-1 - k]) / 5.0
    for i in range(2):
        np.testing.assert_allclose(v[i], pred.velocity, atol=0.02 * np.linalg.norm(pred.velocity))


def test_limits_carry_the_note_and_analyze_reports_the_departure(
        tmp_path: Path, run_id: str) -> None:
    """A turn-rate limit that binds while the agents turn towards their places: the
    prediction says it is outside the linear theory, and analyze measures the departure
    from the unlimited bodies' model, larger than without the limit.

    The run without the limit also steps agent 5's heading bias to 0.3 rad at t = 3 s
    (a live-law fault in the agent): its recording follows each segment's model (the
    departure from them is the commands' sampling, as without faults), while the model
    blind to the fault departs from it many times more."""
    text = UNI.read_text().replace('offset = 0.5\n', 'offset = 0.5\nmax_turn_rate = 1.0\n')
    path = tmp_path / "limited.toml"
    path.write_text(text.replace("duration = 100.0", "duration = 6.0"))
    run = lockstep(tmp_path, run_id, path, "--agents-per-process", "3")
    js = analyze(run).to_json()
    notes = js["predicted"]["bodies"]["notes"]
    assert any("outside the linear theory" in x for x in notes)
    assert js["bodies"]["limited_inputs"] > 0
    free_run = load_run_unlimited(tmp_path, run_id)
    free = analyze(free_run).to_json()
    assert js["bodies"]["departure_max"] > 2 * free["bodies"]["departure_max"]
    # the heading-bias step: two predicted segments, the recording on each one's model
    from driftswarm.analysis.analyze import departure

    segs = free["segments"]
    assert [s["predicted"]["start"] for s in segs] == [0.0, 3.0]
    assert all(s["predicted"]["predicted"] and s["predicted"]["stable"] for s in segs)
    assert segs[0]["predicted"]["velocity"] != segs[1]["predicted"]["velocity"]
    scen = free_run.scenario
    model = build_model(scen)
    dist, basis, note = departure(model, scen, free_run.t, free_run.positions, None,
                                  list(scen.faults), [])
    blind, _, _ = departure(model, scen, free_run.t, free_run.positions, None, [], [])
    assert note is None and "each fault segment" in basis
    assert free["bodies"]["departure_max"] == pytest.approx(float(np.max(dist)), rel=1e-12)
    after = free_run.t > 3.0 + 1.0
    assert np.max(blind[after]) > 5 * np.max(dist[after])


HEADING_STEP = """
[[faults]]
agent = 5
kind = "heading_bias"
at = 3.0
value = 0.3
"""


def load_run_unlimited(tmp_path: Path, run_id: str) -> RunData:
    """The same run without the limit, with agent 5's heading bias stepped to 0.3 rad at
    t = 3 s (a second lockstep run)."""
    path = tmp_path / "free.toml"
    path.write_text(UNI.read_text() + HEADING_STEP)
    return lockstep(tmp_path / "free", run_id + "-free", path, "--duration", "6",
                    "--agents-per-process", "3")


def test_two_crashed_tracking_bodies_settle_where_analyze_predicts(tmp_path: Path,
                                                                   run_id: str) -> None:
    """Agents 1 and 4 of a velocity-tracking swarm crash at t = 10 s: two pinned roots,
    carried on by their inner loops for a while. A priori the segment after the crash
    has no shape; analyze, from the recorded positions and inner-loop velocities at the
    crash, predicts the one the run settles into. (Measured here 8e-6 relative; 1e-3
    leaves room for the commands held over each tick, which the continuous-time rest
    places do not model.)"""
    from tests.test_body_segments import scenario_text

    faults = "".join(f'[[faults]]\nagent = {a}\nkind = "crash"\nat = 10.0\n' for a in (1, 4))
    path = tmp_path / "crash2.toml"
    path.write_text(scenario_text('model = "velocity_tracking"\ngain = 5.0', faults)
                    .replace("duration = 60.0", "duration = 40.0"))
    a_priori = predict(parse_scenario(path.read_text())).segments
    assert a_priori is not None and a_priori[1].relative_positions is None
    res = run_cli(["run", str(path), "--run-id", run_id, "--out", str(tmp_path)], run_id,
                  timeout=240)
    assert res.returncode == 0, res.stderr[-2000:]
    run = load_run(tmp_path / run_id)
    assert run.body_velocities is not None
    after = analyze(run).to_json()["segments"][1]
    assert after["predicted"]["start"] == 10.0
    assert after["predicted"].get("relative_positions") is not None, after["predicted"]
    assert after["measured"]["settled"], after["measured"]
    assert after["measured"]["shape_error_relative"] < 1e-3, after["measured"]
