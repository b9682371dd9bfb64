"""Fault segments of unicycle and velocity-tracking bodies, against independent computations.

The scenarios here are small and written out in the test; each check computes its
expectation from the scenario's numbers by hand (not from ``closed_loop_from_laws``,
``faulted_law`` or ``augmented_matrix``):

- unicycles: solve_ivp of the real ``(x, y, θ)`` equations, each agent's law written
  from its sensor, references and the faults in force (a heading-bias step and a
  one-way dropout), the reading turned by ``R(θ + b) R(θ)ᵀ`` in the body frame;
- velocity tracking: the augmented matrix ``[[0, I], [-K A, -K]]`` built here from the
  same hand-written law, its dense spectrum, and its exact solution (``expm``).
"""

from __future__ import annotations

import math
import os
import threading
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.integrate import solve_ivp

from driftswarm.schema.scenario import load_scenario, parse_scenario
from driftswarm.theory.predict import predict
from driftswarm.theory.segments import SegmentPrediction
from driftswarm.world.node import World, WorldConfig
from tests.test_trust import KEYS, RUN, FakeSession, ev, live

REFS = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [8.0, 0.0]])
SCALES = np.array([1.0, 1.2, 0.9, 1.1])
ROTS = np.array([0.3, -0.4, 0.5, 0.1])
EDGES = [(1, 2), (2, 3), (2, 4)]


def scenario_text(bodies: str, faults: str, agent_body: dict[int, str] | None = None) -> str:
    lines = ['name = "seg"', "dim = 2"]
    for i in range(4):
        x, y = float(REFS[i, 0]), float(REFS[i, 1])
        lines += ["[[agents]]", f"id = {i + 1}", f"reference = [{x!r}, {y!r}]",
                  f"sensor = {{ scale = {float(SCALES[i])!r}, rotation = {float(ROTS[i])!r} }}"]
        if agent_body and i + 1 in agent_body:
            lines.append(f"body = {agent_body[i + 1]}")
    for t, h in EDGES:
        lines += ["[[edges]]", f"tail = {t}", f"head = {h}"]
    lines += ["[bodies]", bodies, "[run]", "duration = 60.0", 'missing_command = "zero"',
              "initial_spread = 1.0"]
    return "\n".join(lines) + "\n" + faults


def rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def hand_law(dropped: set[tuple[int, int]], pinned: frozenset[int] = frozenset()
             ) -> tuple[np.ndarray, np.ndarray]:
    """``u = -A q + c`` (world-frame reading) with ``dropped`` (i, j) links one way
    (agent i no longer hears j, indices) and ``pinned`` agents at u = 0."""
    n = 4
    a, c = np.zeros((2 * n, 2 * n)), np.zeros(2 * n)
    for t, h in EDGES:
        for i, j in ((t - 1, h - 1), (h - 1, t - 1)):
            if (i, j) in dropped or i in pinned:
                continue
            d = SCALES[i] * rot(ROTS[i])
            a[2 * i:2 * i + 2, 2 * i:2 * i + 2] += d
            a[2 * i:2 * i + 2, 2 * j:2 * j + 2] -= d
            c[2 * i:2 * i + 2] += REFS[i] - REFS[j]
    return a, c


# --- unicycles ---------------------------------------------------------------------

UNI_FAULTS = """
[[faults]]
agent = 2
kind = "heading_bias"
at = 5.0
value = 0.3
[[faults]]
agent = 2
kind = "dropout"
neighbour = 4
at = 5.0
"""


def real_unicycles(b: np.ndarray, body_frame: bool, t_end: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Offset points and their velocities (4, 2) at ``t_end`` of the real unicycles under
    the faulted segment's laws (agent 2 does not hear 4; heading biases ``b``)."""
    n, ell = 4, 0.5
    a, _ = hand_law({(1, 3)})
    hears = [[j for j in range(n) if i != j and np.any(a[2 * i:2 * i + 2, 2 * j:2 * j + 2])]
             for i in range(n)]

    def rhs(_t: float, s: np.ndarray) -> np.ndarray:
        x, th = s[:2 * n].reshape(n, 2), s[2 * n:]
        q = x + ell * np.stack([np.cos(th), np.sin(th)], axis=1)
        out = np.zeros(3 * n)
        for i in range(n):
            d = SCALES[i] * rot(ROTS[i])
            turn = rot(th[i] + b[i]) @ rot(th[i]).T if body_frame else np.eye(2)
            u = np.zeros(2)
            for j in hears[i]:
                u -= turn @ d @ (q[i] - q[j]) - (REFS[i] - REFS[j])
            est = th[i] + b[i]
            v = math.cos(est) * u[0] + math.sin(est) * u[1]
            w = (-math.sin(est) * u[0] + math.cos(est) * u[1]) / ell
            out[2 * i:2 * i + 2] = v * math.cos(th[i]), v * math.sin(th[i])
            out[2 * n + i] = w
        return out

    rng = np.random.default_rng(3)
    s0 = np.concatenate([(REFS + rng.normal(0, 1, REFS.shape)).ravel(), rng.uniform(-1, 1, n)])
    sol = solve_ivp(rhs, (0, t_end), s0, rtol=1e-11, atol=1e-11, method="DOP853")
    s1 = sol.y[:, -1]
    d = rhs(t_end, s1)
    th = s1[2 * n:]
    q = s1[:2 * n].reshape(n, 2) + ell * np.stack([np.cos(th), np.sin(th)], axis=1)
    qdot = d[:2 * n].reshape(n, 2) + ell * d[2 * n:, None] * np.stack(
        [-np.sin(th), np.cos(th)], axis=1)
    return q, qdot


@pytest.mark.parametrize("sensing", ["world", "body"])
def test_faulted_unicycle_segment_equals_the_real_unicycles(sensing: str) -> None:
    """A heading-bias step on agent 2 (0 → 0.3 rad) together with a one-way dropout (2
    no longer hears 4), agent 1 biased from the start: the segment's predicted drift and
    shape equal the real unicycles' under those laws (1e-6), and differ from the
    segment before (the step and the dropout matter)."""
    text = scenario_text(f'model = "unicycle"\noffset = 0.5\nsensing = "{sensing}"',
                         UNI_FAULTS, {1: "{ heading_bias = -0.1 }"})
    pred = predict(parse_scenario(text))
    assert pred.segments is not None and len(pred.segments) == 2
    before, seg = pred.segments
    assert seg.start == 5.0 and seg.stable and seg.velocity is not None
    assert seg.bodies is None and seg.relative_positions is not None
    q, qdot = real_unicycles(np.array([-0.1, 0.3, 0.0, 0.0]), sensing == "body", 120.0)
    for i in range(4):
        np.testing.assert_allclose(qdot[i], seg.velocity, atol=1e-6)
    tails = np.array([t - 1 for t, _ in EDGES])
    heads = np.array([h - 1 for _, h in EDGES])
    np.testing.assert_allclose(q[tails] - q[heads], seg.relative_positions, atol=1e-6)
    assert before.velocity is not None
    assert np.linalg.norm(before.velocity - seg.velocity) > 1e-2
    # the JSON round trip keeps the segment
    again = SegmentPrediction.from_json(seg.to_json(), 2)
    np.testing.assert_array_equal(again.velocity, seg.velocity)  # type: ignore[arg-type]


def test_saturation_segment_has_no_linear_prediction() -> None:
    """A limit switched on is outside the linear theory: the segment says so and is not
    predicted; the segments around it are."""
    faults = ('[[faults]]\nagent = 3\nkind = "saturation"\nlimit = "max_turn_rate"\n'
              'value = 0.5\nat = 10.0\nuntil = 20.0\n')
    pred = predict(parse_scenario(scenario_text('model = "unicycle"', faults)))
    assert pred.segments is not None
    flags = [s.predicted for s in pred.segments]
    assert flags == [True, False, True]
    assert any("outside the linear theory" in x for x in pred.segments[1].notes)


# --- velocity tracking -------------------------------------------------------------

def augmented(a: np.ndarray, gains: np.ndarray) -> np.ndarray:
    k = np.repeat(gains, 2)
    nm = a.shape[0]
    return np.block([[np.zeros((nm, nm)), np.eye(nm)], [-k[:, None] * a, -np.diag(k)]])


def max_re(a: np.ndarray, gains: np.ndarray, zeros: int) -> float:
    """The largest real part of the augmented spectrum without ``zeros`` modes nearest 0."""
    ev = np.linalg.eigvals(augmented(a, gains))
    return float(ev[np.argsort(np.abs(ev))[zeros:]].real.max())


def test_tracking_critical_gain_per_segment_and_after_a_crash() -> None:
    """With one shared gain every segment carries its own critical gain: the whole
    swarm's, and, once agent 3 has crashed (a pinned body), the pinned system's. Each
    is where the hand-built augmented spectrum crosses the axis."""
    faults = '[[faults]]\nagent = 3\nkind = "crash"\nat = 10.0\n'
    pred = predict(parse_scenario(scenario_text('model = "velocity_tracking"\ngain = 5.0',
                                                faults)))
    assert pred.segments is not None and len(pred.segments) == 2
    cases = [(pred.segments[0], hand_law(set()), 2),          # one closed component
             (pred.segments[1], hand_law(set(), frozenset({2})), 2)]  # 3 pinned: the root
    kcs = []
    for seg, (a, _), zeros in cases:
        assert seg.bodies is not None and seg.bodies.critical_gain is not None
        kc = seg.bodies.critical_gain
        kcs.append(kc)
        assert max_re(a, np.full(4, 0.98 * kc), zeros) > 0
        assert max_re(a, np.full(4, 1.02 * kc), zeros) < 0
        assert seg.stable is (5.0 > kc) is (max_re(a, np.full(4, 5.0), zeros) < 0)
    assert abs(kcs[0] - kcs[1]) > 1e-3 * kcs[0]  # the crash changes it


@pytest.mark.parametrize("new", [0.1, 3.0])
def test_a_gain_fault_decides_the_segments_after_it(new: float) -> None:
    """All gains 0.3 1/s, below the critical gain (unstable); agent 1's steps to ``new``
    at t = 10: the segment after it has per-agent gains, so critical_gain is null (with
    the note) and ``stable`` is the augmented system's, held against the hand-built
    spectrum (0.1: still unstable; 3.0: stable). Where stable, the exact solution of the
    augmented system reaches the predicted drift and shape (1e-6)."""
    faults = f'[[faults]]\nagent = 1\nkind = "gain"\nat = 10.0\nvalue = {new!r}\n'
    pred = predict(parse_scenario(scenario_text('model = "velocity_tracking"\ngain = 0.3',
                                                faults)))
    assert pred.segments is not None and len(pred.segments) == 2
    first, seg = pred.segments
    assert first.bodies is not None and first.bodies.critical_gain is not None
    assert first.bodies.critical_gain > 0.3 and first.stable is False
    assert seg.bodies is not None and seg.bodies.critical_gain is None
    assert seg.bodies.gains == [new, 0.3, 0.3, 0.3]
    assert any("per-agent gains" in x for x in seg.notes)
    a, c = hand_law(set())
    gains = np.array([new, 0.3, 0.3, 0.3])
    mine = max_re(a, gains, 2) < 0
    assert seg.stable is mine
    assert mine is (new > 1.0)  # the two cases differ (the test can tell them apart)
    if not mine:
        return
    assert seg.velocity is not None and seg.relative_positions is not None
    f = augmented(a, gains)
    g = np.concatenate([np.zeros(8), np.repeat(gains, 2) * c])
    big = np.zeros((17, 17))
    big[:16, :16], big[:16, 16] = f, g
    x0 = np.concatenate([REFS.ravel() + 0.5, np.zeros(8), [1.0]])
    x = sla.expm(big * 600.0) @ x0
    v = x[8:16].reshape(4, 2)
    p = x[:8].reshape(4, 2)
    for i in range(4):
        np.testing.assert_allclose(v[i], seg.velocity, atol=1e-6)
    tails = np.array([t - 1 for t, _ in EDGES])
    heads = np.array([h - 1 for _, h in EDGES])
    np.testing.assert_allclose(p[tails] - p[heads], seg.relative_positions, atol=1e-6)


def test_two_crashed_tracking_bodies_rest_where_their_velocities_take_them() -> None:
    """Agents 1 and 4 crash (``missing_command = "zero"``): two pinned roots, whose inner
    loops go on carrying them for a while. Given the positions and the inner-loop
    velocities at the crash, the segment's shape is where the exact solution of the
    hand-built augmented system from that state settles (1e-6), whatever the followers'
    velocities; given the positions alone it is null, with the note."""
    from driftswarm.theory.model import build_model
    from driftswarm.theory.segments import Segment, predict_segment

    gains = np.array([5.0, 5.0, 5.0, 5.0])
    scen = parse_scenario(scenario_text('model = "velocity_tracking"\ngain = 5.0', ""))
    seg = Segment(10.0, 1e9, [], {1, 4})
    rng = np.random.default_rng(7)
    p0 = REFS + rng.normal(0, 1.0, (4, 2))
    v0 = rng.normal(0, 2.0, (4, 2))
    pred = predict_segment(build_model(scen), scen, seg, p0, v0)
    a, c = hand_law(set(), frozenset({0, 3}))
    f = augmented(a, gains)
    g = np.concatenate([np.zeros(8), np.repeat(gains, 2) * c])
    big = np.zeros((17, 17))
    big[:16, :16], big[:16, 16] = f, g
    x = sla.expm(big * 600.0) @ np.concatenate([p0.ravel(), v0.ravel(), [1.0]])
    p, v = x[:8].reshape(4, 2), x[8:16].reshape(4, 2)
    np.testing.assert_allclose(v, 0.0, atol=1e-9)  # it has settled
    tails = np.array([t - 1 for t, _ in EDGES])
    heads = np.array([h - 1 for _, h in EDGES])
    assert pred.velocity is not None and pred.relative_positions is not None, pred.notes
    np.testing.assert_allclose(pred.velocity, [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pred.relative_positions, p[tails] - p[heads], atol=1e-6)
    np.testing.assert_allclose(p[[0, 3]], p0[[0, 3]] + v0[[0, 3]] / 5.0, atol=1e-9)
    followers_unknown = v0.copy()
    followers_unknown[[1, 2]] = np.nan  # agents 2 and 3 follow: their velocities fix nothing
    again = predict_segment(build_model(scen), scen, seg, p0, followers_unknown)
    assert again.relative_positions is not None
    np.testing.assert_allclose(again.relative_positions, pred.relative_positions, atol=1e-12)
    blind = predict_segment(build_model(scen), scen, seg, p0)
    assert blind.relative_positions is None
    assert any("inner-loop velocities then are not known" in x for x in blind.notes)


# --- live body faults reach the world's bodies --------------------------------------

def test_a_live_gain_fault_reaches_the_worlds_bodies(tmp_path: Path) -> None:
    """An agent's announcement of a live ``gain`` fault on itself (what ``driftswarm
    inject`` makes it send) is handed to the world's bodies; one on another agent's key
    is dropped and changes nothing."""
    path = tmp_path / "s.toml"
    text = scenario_text('model = "velocity_tracking"\ngain = 5.0', "")
    path.write_text(text)
    world = World(WorldConfig(scenario=load_scenario(path), run_id=RUN,
                              out_dir=tmp_path / "run", mode="lockstep"),
                  session=FakeSession(), stop=threading.Event())
    try:
        assert world.bodies is not None
        world.ingest.take(KEYS.agent_events(2), ev("agent/2", "fault",
                                                   live(1, "gain", value=0.5)))
        assert world.bodies.params(2.0)["gain"].tolist() == [5.0] * 4  # not its own
        world.ingest.take(KEYS.agent_events(1), ev("agent/1", "fault",
                                                   live(1, "gain", value=0.5)))
        assert world.bodies.params(0.5)["gain"].tolist() == [5.0] * 4  # at = 1.0
        assert world.bodies.params(2.0)["gain"].tolist() == [0.5, 5.0, 5.0, 5.0]
    finally:
        world.recorder.close()
        os.close(world._lock_fd)


@pytest.mark.parametrize("model, fault, ok", [
    ('model = "velocity_tracking"\ngain = 5.0', {"kind": "gain", "value": 0.5}, True),
    ('model = "velocity_tracking"\ngain = 5.0', {"kind": "gain", "value": 50.0}, False),
    ('model = "unicycle"\nmax_speed = 1.0',
     {"kind": "saturation", "limit": "max_speed", "value": 1e6}, False),
    ('model = "unicycle"\nmax_speed = 1.0',
     {"kind": "saturation", "limit": "max_speed", "value": 0.5}, True),
    ('model = "unicycle"', {"kind": "saturation", "limit": "max_turn_rate", "value": 1e6},
     True),  # a body without the limit: any limit tightens it
])
def test_a_live_body_fault_may_only_tighten_the_body(tmp_path: Path, model: str,
                                                     fault: dict, ok: bool) -> None:
    """A body's limits and gain are the world's: an injection may tighten them, never
    loosen them. The agent refuses a loosening one in its acknowledgement, and the world
    drops a loosening announcement (counted, its bodies unchanged); a tightening one is
    taken by both."""
    from driftswarm.agents.core import InjectCheck, InjectRefused
    from driftswarm.schema.messages import Inject

    path = tmp_path / "s.toml"
    path.write_text(scenario_text(model, ""))
    scen = load_scenario(path)
    gate = InjectCheck(scen, scen.run.duration)
    req = Inject(RUN, 0.0, {**fault, "at": 1.0}, nonce=7)
    if ok:
        assert gate.check(req, 1, 0.0).kind == fault["kind"]
    else:
        with pytest.raises(InjectRefused, match="may only tighten"):
            gate.check(req, 1, 0.0)
    world = World(WorldConfig(scenario=scen, run_id=RUN, out_dir=tmp_path / "run",
                              mode="lockstep"), session=FakeSession(), stop=threading.Event())
    try:
        assert world.bodies is not None
        before = {k: v.copy() for k, v in world.bodies.params(2.0).items()}
        world.ingest.take(KEYS.agent_events(1), ev("agent/1", "fault",
                                                   live(1, fault["kind"], **{
                                                       k: v for k, v in fault.items()
                                                       if k != "kind"})))
        after = world.bodies.params(2.0)
        name = fault.get("limit", "gain")
        assert bool(after[name][0] == fault["value"]) is ok
        assert after[name][0] == (fault["value"] if ok else before[name][0])
        assert (world.drops.total == 0) is ok
    finally:
        world.recorder.close()
        os.close(world._lock_fd)


def test_overlapping_gain_faults_the_latest_at_wins_in_world_and_theory(tmp_path: Path
                                                                        ) -> None:
    """A scheduled gain fault at t = 10 and a live one announced later but for t = 8:
    from t = 10 on both are active, and the world takes the one with the latest ``at``
    (the scheduled 2.0), as the theory's segments do, not the one that arrived last."""
    path = tmp_path / "s.toml"
    path.write_text(scenario_text('model = "velocity_tracking"\ngain = 5.0',
                                  '[[faults]]\nagent = 1\nkind = "gain"\nat = 10.0\n'
                                  'value = 2.0\n'))
    scen = load_scenario(path)
    world = World(WorldConfig(scenario=scen, run_id=RUN, out_dir=tmp_path / "run",
                              mode="lockstep"), session=FakeSession(), stop=threading.Event())
    try:
        assert world.bodies is not None
        world.ingest.take(KEYS.agent_events(1), ev("agent/1", "fault",
                                                   {**live(1, "gain", value=0.5), "at": 8.0}))
        assert world.bodies.params(9.0)["gain"][0] == 0.5
        assert world.bodies.params(12.0)["gain"][0] == 2.0
    finally:
        world.recorder.close()
        os.close(world._lock_fd)
    seg = predict(scen).segments
    assert seg is not None and seg[-1].bodies is not None
    assert seg[-1].bodies.gains[0] == 2.0  # the theory's rule, for the scheduled ones


def test_inject_sends_body_faults_and_checks_them_against_the_run(tmp_path: Path) -> None:
    """``driftswarm inject --kind saturation --limit ... --value ...`` carries the limit;
    the run's scenario accepts it on a unicycle and refuses a gain fault there."""
    from driftswarm.deploy.inject import build_parser, check_locally, fault_fields

    (tmp_path / "scenario.toml").write_text(scenario_text('model = "unicycle"', ""))
    args = build_parser().parse_args([str(tmp_path), "--agent", "2", "--kind", "saturation",
                                      "--limit", "max_turn_rate", "--value", "0.5"])
    fields = fault_fields(args)
    assert fields == {"kind": "saturation", "limit": "max_turn_rate", "value": 0.5}
    assert check_locally(tmp_path, 2, fields) is None
    why = check_locally(tmp_path, 2, {"kind": "gain", "value": 0.5})
    assert why is not None and "needs a velocity_tracking body" in why


# --- analyze: the departure from each segment's linear model -----------------------

def stepped_run(model_table: str, faults: str, dt: float, t_end: float
                ) -> tuple[object, np.ndarray, np.ndarray, np.ndarray | None]:
    """A run made here tick by tick as the runtime makes it: each agent's command from
    the hand-written law at the tick's positions (a unicycle's ``(v, ω)`` from its heading
    estimate, the heading-bias fault in force), the world's exact body step."""
    from driftswarm.theory.body_law import unicycle_inputs
    from driftswarm.world.dynamics import BodyDynamics

    scen = parse_scenario(scenario_text(model_table, faults).replace("[run]",
                                                                      f"[run]\ndt = {dt!r}"))
    a, c = hand_law(set())
    dyn = BodyDynamics([ag.body for ag in scen.agents], 2, scen.faults, scen._index)
    p = REFS + np.array([[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2], [0.4, 0.4]])
    steps = round(t_end / dt)
    ps, vs = [p.copy()], [dyn.vel.copy()]
    for k in range(steps):
        u = (-(a @ p.ravel()) + c).reshape(4, 2)
        if dyn.uni.any():
            b = np.array([0.4 if (i == 1 and k * dt >= 1.0 - 1e-9) else 0.0 for i in range(4)])
            u = unicycle_inputs(u, dyn.theta + b, np.full(4, 0.5))
        p = dyn(p, u, dt)
        ps.append(p.copy())
        vs.append(dyn.vel.copy())
    vel = np.array(vs) if dyn.track.any() else None
    return scen, np.arange(steps + 1) * dt, np.array(ps), vel


@pytest.mark.parametrize(("table", "faults"), [
    ('model = "velocity_tracking"\ngain = 3.0',
     '[[faults]]\nagent = 2\nkind = "gain"\nat = 1.0\nvalue = 0.7\n'),
    ('model = "unicycle"\noffset = 0.5',
     '[[faults]]\nagent = 2\nkind = "heading_bias"\nat = 1.0\nvalue = 0.4\n'),
])
def test_departure_is_from_each_segments_model(table: str, faults: str) -> None:
    """A gain step (tracking) or a heading-bias step (unicycles) at t = 1: the departure
    from each segment's model, started at the recorded state (inner-loop velocities
    included), is the commands' sampling only: it halves with dt (first order); the
    model of the whole run, blind to the fault, departs far more."""
    from driftswarm.analysis.analyze import departure
    from driftswarm.theory.model import build_model

    out = {}
    for dt in (0.02, 0.01):
        scen, t, pos, vel = stepped_run(table, faults, dt, 3.0)
        model = build_model(scen)  # type: ignore[arg-type]
        dist, basis, note = departure(model, scen, t, pos, vel, list(scen.faults), [])  # type: ignore[attr-defined]
        assert note is None and "each fault segment" in basis and dist is not None
        blind, _, _ = departure(model, scen, t, pos, vel, [], [])
        assert blind is not None
        out[dt] = (float(np.max(dist)), float(np.max(blind)))
    ratio = out[0.02][0] / out[0.01][0]
    assert 1.6 < ratio < 2.4, out
    assert out[0.01][1] > 10 * out[0.01][0], out
