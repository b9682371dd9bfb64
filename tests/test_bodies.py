"""Bodies that are not integrators (fast tier): schema, wire, dynamics, agent mapping, theory.

Expected values come from independent computations written here: the real unicycle
equations integrated by scipy's solve_ivp, the augmented system's dense spectrum, the
integrator closed loop from :meth:`Model.system` with rotations applied by hand.
"""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from scipy.integrate import solve_ivp

from driftswarm.agents.core import AgentController, HostController
from driftswarm.schema.codec import decode, encode
from driftswarm.schema.fault_kinds import parse_fault
from driftswarm.schema.messages import Command, State, WireError
from driftswarm.schema.scenario import parse_scenario, scenario_to_toml
from driftswarm.schema.validate import ScenarioError
from driftswarm.theory.body_loops import critical_gain, nonzero_eigenvalues
from driftswarm.theory.local import local_laws
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.world.dynamics import BodyDynamics, tracking_step, unicycle_step
from tests.procs import ROOT

PAPER = (ROOT / "scenarios" / "paper_tree9.toml").read_text()


def rot(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def with_bodies(text: str, bodies: str, agent_bodies: dict[int, str] | None = None) -> str:
    """The paper's tree with a ``[bodies]`` table and per-agent ``body`` lines."""
    for aid, body in (agent_bodies or {}).items():
        text = text.replace(f"id = {aid}\n", f"id = {aid}\nbody = {body}\n", 1)
    return text + "\n[bodies]\n" + bodies + "\n"


UNI_BIASED = with_bodies(PAPER, 'model = "unicycle"\noffset = 0.5',
                         {3: "{ heading = 0.3, heading_bias = 0.05 }",
                          7: "{ heading = -1.0, heading_bias = -0.08 }"})


# --- schema -------------------------------------------------------------------------

BAD = [
    ('model = "unicycle"\noffset = 0', "bodies.offset", "> 0"),
    ('model = "unicycle"\noffset = -1.5', "bodies.offset", "> 0"),
    ('model = "velocity_tracking"\ngain = 0', "bodies.gain", "> 0"),
    ('model = "velocity_tracking"', "bodies.gain", "required"),
    ('model = "unicycle"\nmax_speed = -2.0', "bodies.max_speed", "> 0"),
    ('model = "unicycle"\nmax_turn_rate = -3', "bodies.max_turn_rate", "> 0"),
    ('model = "velocity_tracking"\ngain = 2\nmax_accel = -1', "bodies.max_accel", "> 0"),
    ('model = "boat"', "bodies.model", "unknown body model"),
    ('model = "unicycle"\ngain = 3', "bodies.gain", "velocity_tracking bodies only"),
    ('sensing = "sideways"', "bodies.sensing", "world, body"),
    ('model = "unicycle"\noffset = 1e9', "bodies.offset", "at most"),
    ('model = "unicycle"\nheadng = 1', "bodies.headng", "did you mean 'heading'"),
]


@pytest.mark.parametrize(("table", "field", "words"), BAD)
def test_bad_bodies_name_the_field(table: str, field: str, words: str) -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_bodies(PAPER, table), "f.toml")
    assert exc.value.field == field and words in exc.value.message
    assert "\n" not in str(exc.value)


def test_per_agent_body_errors_and_unicycle_in_3d() -> None:
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_bodies(PAPER, 'model = "unicycle"', {4: "{ offset = -0.1 }"}))
    assert exc.value.field == "agents[3].body.offset"
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_bodies(PAPER, 'model = "unicycle"', {4: "{ gain = 2.0 }"}))
    assert exc.value.field == "agents[3].body.gain"
    tetra = (ROOT / "scenarios" / "tetra3d.toml").read_text()
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(tetra + '\n[bodies]\nmodel = "unicycle"\n')
    assert exc.value.field == "bodies.model" and "dim = 2" in exc.value.message
    # velocity tracking works in any dimension
    s3 = parse_scenario(tetra + '\n[bodies]\nmodel = "velocity_tracking"\ngain = 3\n')
    assert s3.agents[0].body.gain == 3.0


def test_cli_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One process for the exit code and the stream; the other cases in-process."""
    from driftswarm.cli.main import main

    tables = ['model = "unicycle"\noffset = 0', 'model = "car"',
              'model = "velocity_tracking"\ngain = -1', 'model = "unicycle"\nmax_turn_rate = -1']
    paths = []
    for k, table in enumerate(tables):
        paths.append(tmp_path / f"bad{k}.toml")
        paths[-1].write_text(with_bodies(PAPER, table))
    res = subprocess.run([sys.executable, "-m", "driftswarm", "predict", str(paths[0])],
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and str(paths[0]) in lines[0] and "bodies.offset" in lines[0]
    for path in paths[1:]:
        assert main(["predict", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(path) in err[0] and "bodies." in err[0]
    # a sweep shares one gain among velocity-tracking bodies (mixed with unicycles here)
    mixed = tmp_path / "mixed.toml"
    mixed.write_text(with_bodies(PAPER, 'model = "unicycle"',
                                 {3: '{ model = "velocity_tracking", gain = 1.0 }',
                                  4: '{ model = "velocity_tracking", gain = 2.0 }'}))
    with pytest.raises(SystemExit) as exc:
        main(["sweep", str(mixed), "--draws", "4"])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert "per-agent gains: give one shared gain with --gain" in err[-1], err
    assert main(["sweep", str(mixed), "--draws", "4", "--gain", "1"]) == 0


@pytest.mark.parametrize(("raw", "field", "words"), [
    ({"kind": "heading_bias", "value": 0.1}, "faults[0].kind",
     "a heading_bias fault needs a unicycle body (agent 1's is velocity_tracking)"),
    ({"kind": "gain", "value": 2.0}, "faults[0].kind",
     "a gain fault needs a velocity_tracking body (agent 1's is unicycle)"),
    ({"kind": "saturation", "limit": "max_accel", "value": 2.0}, "faults[0].limit",
     "the max_accel limit needs a velocity_tracking body (agent 1's is unicycle)"),
    ({"kind": "saturation", "limit": "max_speed", "value": 2.0}, "faults[0].limit",
     "the max_speed limit needs a unicycle body (agent 1's is velocity_tracking)"),
])
def test_body_faults_need_their_body(raw: dict[str, object], field: str, words: str) -> None:
    """Each body fault on the wrong body is one line naming the field and both models."""
    uni = "heading_bias" not in str(raw) and "max_speed" not in str(raw)
    body = 'model = "unicycle"' if uni else 'model = "velocity_tracking"\ngain = 1.0'
    fault = "\n[[faults]]\nagent = 1\nat = 1.0\n" + "\n".join(
        f"{k} = {v!r}".replace("'", '"') for k, v in raw.items()) + "\n"
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(with_bodies(PAPER, body) + fault)
    assert f"{field}: {words}" in str(exc.value)


def test_defaults_overrides_and_round_trip() -> None:
    text = with_bodies(PAPER, 'model = "unicycle"\noffset = 0.4\nmax_speed = 2.0\n'
                              'sensing = "body"',
                       {2: '{ model = "velocity_tracking", gain = 4.0 }',
                        3: "{ heading = 0.3, heading_bias = 0.05 }"})
    scen = parse_scenario(text)
    b1, b2, b3 = (a.body for a in scen.agents[:3])
    assert (b1.model, b1.offset, b1.max_speed) == ("unicycle", 0.4, 2.0)
    assert (b2.model, b2.gain, b2.max_speed) == ("velocity_tracking", 4.0, None)
    assert (b3.heading, b3.heading_bias, b3.offset) == (0.3, 0.05, 0.4)
    assert scen.sensing == "body" and scen.has_bodies
    again = parse_scenario(scenario_to_toml(scen))
    assert [a.body for a in again.agents] == [a.body for a in scen.agents]
    assert again.sensing == "body"


def test_without_bodies_nothing_changes() -> None:
    """An explicit integrator [bodies] is today's scenario: the same prediction, bit for
    bit, and no body state anywhere."""
    plain, explicit = parse_scenario(PAPER), parse_scenario(
        with_bodies(PAPER, 'model = "integrator"'))
    assert not plain.has_bodies and not explicit.has_bodies
    assert build_model(plain).bodies is None
    a, b = predict(plain).to_json(), predict(explicit).to_json()
    a.pop("timing"), b.pop("timing")
    assert a == b and "bodies" not in a
    assert all(law.body is None for law in local_laws(build_model(plain)))


# --- wire ---------------------------------------------------------------------------

def test_state_body_fields_round_trip_and_are_validated() -> None:
    import msgpack

    pos = np.arange(6.0).reshape(3, 2)
    plain = encode(State("r", 1, 0.01, (1, 2, 3), pos))
    assert set(msgpack.unpackb(plain)) >= {"p"} and "h" not in msgpack.unpackb(plain)
    st = State("r", 1, 0.01, (1, 2, 3), pos, headings=np.array([0.1, -0.2, 3.0]),
               velocities=np.ones((3, 2)))
    back = decode(encode(st), "r", State, dim=2, ids=(1, 2, 3))
    assert np.array_equal(back.headings, st.headings)
    assert np.array_equal(back.velocities, st.velocities)
    d = msgpack.unpackb(encode(st))
    for key, val, reason in (("h", np.zeros(2).tobytes(), "shape"),
                             ("h", np.array([0.0, np.nan, 1.0]).tobytes(), "non-finite"),
                             ("vel", np.zeros(5).tobytes(), "shape"),
                             ("h", [1, 2, 3], "schema")):
        bad = dict(d, **{key: val})
        with pytest.raises(WireError) as exc:
            decode(msgpack.packb(bad), "r", State, dim=2, ids=(1, 2, 3))
        assert exc.value.reason == reason


# --- dynamics -----------------------------------------------------------------------

def unicycle_rhs(ell: float, v: float, w: float) -> Callable[[float, np.ndarray], list[float]]:
    def f(_t: float, s: np.ndarray) -> list[float]:
        return [v * math.cos(s[2]), v * math.sin(s[2]), w]
    return f


@pytest.mark.parametrize(("v", "w"), [(1.3, 0.0), (1.3, 2.5), (-0.7, -4.0), (0.0, 1.0),
                                      (2.0, 1e-9)])
def test_unicycle_step_is_the_exact_solution(v: float, w: float) -> None:
    ell, th, dt = 0.4, 0.7, 0.3
    axle = np.array([1.0, -2.0])
    q = axle + ell * np.array([math.cos(th), math.sin(th)])
    q1, th1 = unicycle_step(q[None], np.array([th]), np.array([v]), np.array([w]),
                            np.array([ell]), dt)
    sol = solve_ivp(unicycle_rhs(ell, v, w), (0, dt), [*axle, th], rtol=1e-12, atol=1e-12)
    x, y, t_end = sol.y[:, -1]
    want = np.array([x, y]) + ell * np.array([math.cos(t_end), math.sin(t_end)])
    np.testing.assert_allclose(q1[0], want, atol=1e-10)
    assert abs(math.remainder(th1[0] - t_end, 2 * math.pi)) < 1e-12


@pytest.mark.parametrize("max_accel", [math.inf, 3.0, 0.5])
def test_tracking_step_is_the_exact_solution(max_accel: float) -> None:
    k, dt = 4.0, 0.7
    p, v, u = np.array([0.5, -1.0]), np.array([1.0, 0.2]), np.array([-1.0, 2.0])

    def f(_t: float, s: np.ndarray) -> np.ndarray:
        acc = k * (u - s[2:])
        nrm = np.linalg.norm(acc)
        if nrm > max_accel:
            acc = acc * max_accel / nrm
        return np.concatenate([s[2:], acc])

    sol = solve_ivp(f, (0, dt), [*p, *v], rtol=1e-12, atol=1e-12, max_step=1e-3)
    p1, v1 = tracking_step(p[None], v[None], u[None], np.array([k]), np.array([max_accel]), dt)
    np.testing.assert_allclose(p1[0], sol.y[:2, -1], atol=1e-8)
    np.testing.assert_allclose(v1[0], sol.y[2:, -1], atol=1e-8)


def test_body_faults_switch_limits_and_gains_in_the_world() -> None:
    text = with_bodies(PAPER, 'model = "unicycle"', {1: '{ model = "velocity_tracking", gain = 2.0 }'})
    text += ('\n[[faults]]\nagent = 2\nkind = "saturation"\nlimit = "max_speed"\nvalue = 0.5\n'
             'at = 1.0\nuntil = 2.0\n'
             '\n[[faults]]\nagent = 1\nkind = "gain"\nvalue = 8.0\nat = 1.0\n')
    scen = parse_scenario(text)
    dyn = BodyDynamics([a.body for a in scen.agents], 2, scen.faults, scen._index)
    assert dyn.params(0.5)["max_speed"][1] == math.inf and dyn.params(0.5)["gain"][0] == 2.0
    assert dyn.params(1.5)["max_speed"][1] == 0.5 and dyn.params(1.5)["gain"][0] == 8.0
    assert dyn.params(2.5)["max_speed"][1] == math.inf and dyn.params(2.5)["gain"][0] == 8.0
    # wrong bodies for the kinds: one line naming the field
    for raw, field in (({"agent": 2, "kind": "gain", "value": 1.0, "at": 0}, "fault.kind"),
                       ({"agent": 1, "kind": "heading_bias", "value": 0.1, "at": 0}, "fault.kind"),
                       ({"agent": 2, "kind": "saturation", "limit": "max_accel", "value": 1.0,
                         "at": 0}, "fault.limit"),
                       ({"agent": 2, "kind": "saturation", "limit": "max_speed", "value": -1.0,
                         "at": 0}, "fault.value")):
        with pytest.raises(ScenarioError) as exc:
            parse_fault(raw, scen)
        assert exc.value.field == field
    # a live one (validated as an injection is) acts from when the world is given it,
    # exactly as the same fault scheduled: the same trajectory, not the unfaulted one
    live = parse_fault({"agent": 1, "kind": "gain", "value": 3.0, "at": 0.2}, scen,
                       source="inject")
    bodies = [a.body for a in scen.agents]
    runs = []
    for faults in ((), (live,), ()):
        d = BodyDynamics(bodies, 2, faults, scen._index)
        p = scen.initial_positions()
        u = np.ones_like(p)
        for k in range(40):
            if k == 3 and len(runs) == 2:  # before its time (t = 0.15 < 0.2)
                assert d.add(0, live)
            p = d(p, u, 0.05)
        runs.append(p)
    np.testing.assert_array_equal(runs[2], runs[1])
    assert not np.allclose(runs[0][0], runs[1][0])
    assert not BodyDynamics(bodies, 2).add(0, parse_fault(
        {"agent": 1, "kind": "freeze", "at": 0.0}, scen))  # no body effect: not taken


# --- the agent's mapping ------------------------------------------------------------

@pytest.mark.parametrize("sensing", ["world", "body"])
def test_agent_sends_offset_point_inputs(sensing: str) -> None:
    """Each unicycle's command is (v, ω) from the law's u by the offset-point
    linearisation with θ + b; its point then moves as R(-b) u. With body-frame sensing the
    law sees R(θ+b) D_i R(θ)ᵀ z (computed here as the body-frame reading turned back)."""
    scen = parse_scenario(UNI_BIASED.replace('offset = 0.5', f'offset = 0.5\nsensing = "{sensing}"'))
    model = build_model(scen)
    laws = local_laws(model, scen.ids)
    plain = local_laws(build_model(parse_scenario(PAPER)), scen.ids)
    rng = np.random.default_rng(3)
    pos, theta = rng.normal(size=(9, 2)) * 5, rng.normal(size=9)
    st = State("r", 0, 0.0, tuple(scen.ids), pos, headings=theta)
    host = HostController(laws, "r", scen._index, [])
    batched = host.step(st)
    for i, (law, law0) in enumerate(zip(laws, plain, strict=True)):
        b, ell = scen.agents[i].body.heading_bias, 0.5
        z = pos[i] - pos[list(law0.neighbours)]
        meas = z @ law0.sensor.T
        if sensing == "body":
            meas = np.array([rot(theta[i] + b) @ law0.sensor @ rot(theta[i]).T @ zz for zz in z])
        u = law0.gain @ meas.ravel() + law0.offset
        cmd = AgentController(law, "r", scen._index, []).step(st, 0.0)
        assert isinstance(cmd, Command)
        v, w = cmd.u
        qdot = v * np.array([math.cos(theta[i]), math.sin(theta[i])]) \
            + ell * w * np.array([-math.sin(theta[i]), math.cos(theta[i])])
        np.testing.assert_allclose(qdot, rot(-b) @ u, atol=1e-12)
        np.testing.assert_allclose(batched.u[i], cmd.u, atol=1e-12)


def test_heading_bias_fault_changes_the_estimate() -> None:
    scen = parse_scenario(UNI_BIASED)
    law = local_laws(build_model(scen), scen.ids)[0]
    fault = parse_fault({"agent": 1, "kind": "heading_bias", "value": 0.3, "at": 1.0}, scen)
    ctl = AgentController(law, "r", scen._index, [fault])
    pos, theta = np.random.default_rng(1).normal(size=(9, 2)), np.zeros(9)
    before = ctl.step(State("r", 0, 0.0, tuple(scen.ids), pos, headings=theta), 0.0)
    after = ctl.step(State("r", 100, 1.0, tuple(scen.ids), pos, headings=theta), 0.0)
    ref = AgentController(law, "r", scen._index, []).step(
        State("r", 0, 0.0, tuple(scen.ids), pos, headings=theta + 0.3), 0.0)
    assert isinstance(before, Command) and isinstance(after, Command)
    assert isinstance(ref, Command)
    assert not np.allclose(before.u, after.u)
    np.testing.assert_allclose(after.u, ref.u, atol=1e-12)  # estimate θ + 0.3 either way


# --- theory: unicycles ----------------------------------------------------------------

def _real_unicycles(scen_text: str, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    """solve_ivp of the real unicycle equations with the offset-point law; returns the
    offset points and their velocities at ``t_end``, (n, 2) each. Independent of the
    body code: the law is ``u = -A q + c`` of the integrator model (sensor and
    reference as the paper's), with the body-frame reading built by hand."""
    scen = parse_scenario(scen_text)
    sys0 = build_model(parse_scenario(PAPER)).system()
    a, c = sys0.a.toarray(), sys0.c
    n = scen.n
    b = np.array([ag.body.heading_bias for ag in scen.agents])
    ell = np.array([ag.body.offset for ag in scen.agents])
    body = scen.sensing == "body"

    def q_of(s: np.ndarray) -> np.ndarray:
        x, th = s[:2 * n].reshape(n, 2), s[2 * n:]
        return x + ell[:, None] * np.stack([np.cos(th), np.sin(th)], axis=1)

    model0 = build_model(parse_scenario(PAPER))
    lbar = np.kron(model0.graph.laplacian().toarray(), np.eye(2))
    sensors = model0.sensors

    def law(q: np.ndarray, th: np.ndarray) -> np.ndarray:
        if not body:
            return (-(a @ q.ravel()) + c).reshape(n, 2)
        # no maneuver: u_i = -M_i (L̄ q)_i + (L̄ p*)_i with the body-frame reading turned
        # back, M_i = R(θ_i + b_i) D_i R(θ_i)ᵀ
        cs, sn, ce, se = np.cos(th), np.sin(th), np.cos(th + b), np.sin(th + b)
        r_t = np.stack([np.stack([cs, sn], -1), np.stack([-sn, cs], -1)], -2)  # R(θ)ᵀ
        r_e = np.stack([np.stack([ce, -se], -1), np.stack([se, ce], -1)], -2)  # R(θ+b)
        mats = r_e @ sensors @ r_t
        lq = (lbar @ q.ravel()).reshape(n, 2)
        return -np.einsum("iab,ib->ia", mats, lq) + c.reshape(n, 2)

    def rhs(_t: float, s: np.ndarray) -> np.ndarray:
        th = s[2 * n:]
        u = law(q_of(s), th)
        est = th + b
        v = np.cos(est) * u[:, 0] + np.sin(est) * u[:, 1]
        w = (-np.sin(est) * u[:, 0] + np.cos(est) * u[:, 1]) / ell
        return np.concatenate([np.stack([v * np.cos(th), v * np.sin(th)], axis=1).ravel(), w])

    q0 = scen.initial_positions()
    th0 = np.array([ag.body.heading for ag in scen.agents])
    s0 = np.concatenate([(q0 - ell[:, None] * np.stack([np.cos(th0), np.sin(th0)], 1)).ravel(),
                         th0])
    sol = solve_ivp(rhs, (0, t_end), s0, rtol=1e-11, atol=1e-11, method="DOP853")
    s1 = sol.y[:, -1]
    d = rhs(t_end, s1)
    th = s1[2 * n:]
    qdot = d[:2 * n].reshape(n, 2) + ell[:, None] * d[2 * n:, None] * np.stack(
        [-np.sin(th), np.cos(th)], axis=1)
    return q_of(s1), qdot


@pytest.mark.parametrize("sensing", ["world", "body"])
def test_unicycle_drift_with_heading_biases_equals_the_prediction(sensing: str) -> None:
    text = UNI_BIASED.replace('offset = 0.5', f'offset = 0.5\nsensing = "{sensing}"')
    pred = predict(parse_scenario(text))
    assert pred.stable and pred.bodies is not None and pred.bodies.sensing == sensing
    q, qdot = _real_unicycles(text, 160.0)
    for i in range(9):
        np.testing.assert_allclose(qdot[i], pred.velocity, atol=1e-6)
    scen = parse_scenario(text)
    tails, heads = scen.edge_arrays()
    np.testing.assert_allclose(q[tails] - q[heads], pred.relative_positions, atol=1e-6)
    plain = predict(parse_scenario(PAPER))
    assert np.linalg.norm(pred.velocity - plain.velocity) > 1e-3  # the biases matter


def test_actuation_rotation_is_not_a_sensor_rotation() -> None:
    """κ = 0: the unicycle prediction equals an integrator swarm with sensors R(-b_i) D_i
    **and** the reference term rotated; with the reference term unrotated (a sensor
    rotation) the drift differs."""
    scen = parse_scenario(UNI_BIASED)
    pred = predict(scen)
    b = np.array([a.body.heading_bias for a in scen.agents])
    paper = parse_scenario(PAPER)
    from driftswarm.schema.scenario import with_sensors

    sens = with_sensors(paper, np.array([a.scale for a in paper.agents]),
                        np.array([float(a.rotation) for a in paper.agents]) - b)
    as_sensor = predict(sens)
    assert np.linalg.norm(as_sensor.velocity - pred.velocity) > 1e-4
    sys_s = build_model(sens).system()
    from driftswarm.theory.steady import steady_state
    from driftswarm.theory.system import LinearSwarm

    rb = np.kron(np.eye(9), np.eye(2))
    for i in range(9):
        rb[2 * i:2 * i + 2, 2 * i:2 * i + 2] = rot(-b[i])
    import scipy.sparse as sp

    ss = steady_state(LinearSwarm(sp.csr_matrix(sys_s.a), rb @ build_model(paper).system().c,
                                  9, 2))
    np.testing.assert_allclose(ss.velocity, pred.velocity, atol=1e-12)


# --- theory: velocity tracking ------------------------------------------------------

def _augmented(a: np.ndarray, k: np.ndarray) -> np.ndarray:
    nm = a.shape[0]
    kk = np.repeat(k, nm // len(k))
    return np.block([[np.zeros((nm, nm)), np.eye(nm)], [-kk[:, None] * a, -np.diag(kk)]])


def _max_re(a: np.ndarray, k: np.ndarray, m: int) -> float:
    ev = np.linalg.eigvals(_augmented(a, k))
    return float(np.sort_complex(ev[np.argsort(np.abs(ev))[m:]]).real.max())


@settings(max_examples=25, deadline=None)
@given(n=hs.integers(2, 5), seed=hs.integers(0, 2**31 - 1),
       spread=hs.floats(0.2, 1.3))
def test_critical_gain_matches_the_augmented_spectrum(n: int, seed: int, spread: float) -> None:
    from driftswarm.theory.graph import Graph
    from driftswarm.theory.sensors import sensor_blocks
    from driftswarm.theory.system import closed_loop

    rng = np.random.default_rng(seed)
    edges = [(i, int(rng.integers(0, i))) for i in range(1, n)]  # a random tree
    g = Graph.from_edges(n, edges, list(rng.uniform(0.5, 2.0, n - 1)))
    ang = rng.uniform(-spread, spread, n)
    rots = np.array([rot(x) for x in ang])
    a = closed_loop(g, rng.normal(size=(n, 2)) * 5,
                    sensor_blocks(rng.uniform(0.7, 1.4, n), rots)).a.toarray()
    mu = nonzero_eigenvalues(a, 2)
    if np.any(mu.real <= 0):
        assert critical_gain(mu) == math.inf
        return
    kc = critical_gain(mu)
    if kc < 1e-6:
        return  # (nearly) real spectrum: every gain is stable
    rho = float(np.abs(np.linalg.eigvals(_augmented(a, np.full(n, kc)))).max())
    assert _max_re(a, np.full(n, 1.02 * kc), 2) < 0
    assert _max_re(a, np.full(n, 0.98 * kc), 2) > 0
    assert abs(_max_re(a, np.full(n, kc), 2)) < 1e-6 * rho


def test_tracking_prediction_per_agent_gains_and_limits() -> None:
    vt = with_bodies(PAPER, 'model = "velocity_tracking"\ngain = 1.0')
    pred = predict(parse_scenario(vt))
    plain = predict(parse_scenario(PAPER))
    assert pred.bodies is not None and pred.bodies.critical_gain is not None
    np.testing.assert_array_equal(pred.velocity, plain.velocity)  # same drift
    a = build_model(parse_scenario(PAPER)).system().a.toarray()
    kc = pred.bodies.critical_gain
    assert pred.stable is (1.0 > kc) is (_max_re(a, np.ones(9), 2) < 0)
    below = predict(parse_scenario(vt.replace("gain = 1.0", f"gain = {0.9 * kc}")))
    assert below.stable is False and _max_re(a, np.full(9, 0.9 * kc), 2) > 0
    gains = {i: f'{{ gain = {g} }}' for i, g in zip(range(1, 10), np.linspace(0.005, 0.05, 9),
                                                    strict=True)}
    mixed = predict(parse_scenario(with_bodies(PAPER, 'model = "velocity_tracking"\ngain = 1.0',
                                               gains)))
    assert mixed.bodies is not None and mixed.bodies.critical_gain is None
    assert "per-agent gains" in (mixed.bodies.critical_gain_note or "")
    k = np.linspace(0.005, 0.05, 9)
    assert mixed.stable is (_max_re(a, k, 2) < 0)
    limited = predict(parse_scenario(with_bodies(PAPER, 'model = "unicycle"\nmax_speed = 1.0')))
    assert limited.bodies is not None and any("outside the linear theory" in x
                                              for x in limited.bodies.notes)
    js = limited.to_json()
    assert js["bodies"]["notes"] and js["bodies"]["models"] == {"unicycle": 9}


def test_gain_map_verdicts_equal_the_augmented_spectrum() -> None:
    """Every draw's verdict at every gain, from its critical gain, equals the sign of its
    augmented system's spectrum; the heading-bias map's speeds equal body_system's."""
    from driftswarm.theory.body_sweep import gain_map, heading_bias_map
    from driftswarm.theory.robustness import draw_sensors
    from driftswarm.theory.system import closed_loop

    model = build_model(parse_scenario((ROOT / "scenarios" / "two_agent_scale.toml")
                                       .read_text()))
    gains, spreads = np.array([0.05, 0.3, 2.0]), np.array([0.3, 1.2])
    gm = gain_map(model, gains, spreads, 6, 0.2, seed=5)
    rng = np.random.default_rng(5)
    for r, spread in enumerate(spreads):
        ds = draw_sensors(2, 2, 6, 0.2, float(spread), rng)
        for d in range(6):
            a = closed_loop(model.graph, model.p_star, ds.sensors[d]).a.toarray()
            for k in gains:
                unstable = _max_re(a, np.full(2, k), 2) >= 0
                assert unstable == (k <= gm.critical_gain[r, d])
        for g in range(len(gains)):
            assert gm.p_unstable[r, g] == np.mean(gains[g] <= gm.critical_gain[r])
    hb = heading_bias_map(build_model(parse_scenario(PAPER)), np.array([0.0, 0.3]), 3)
    plain = predict(parse_scenario(PAPER))
    np.testing.assert_allclose(hb.speed[0], plain.speed, rtol=1e-12)
    assert hb.p_unstable.tolist() == [0.0, 0.0] and np.all(hb.speed[1] != plain.speed)
