"""The theory engine never claims what it has not proved.

Each expected value comes from an independent computation: a dense spectrum or a forward
integration of the closed loop assembled agent by agent from the agents' own laws
(``closed_loop_from_laws``), or a number stated by the issue that found the bug.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from driftswarm.schema.fault_kinds import FaultSpec
from driftswarm.schema.scenario import Scenario, load_scenario, parse_scenario
from driftswarm.theory import stability
from driftswarm.theory.graph import Graph
from driftswarm.theory.local import closed_loop_from_laws, local_laws
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.theory.segments import Segment, predict_segment, segment_laws
from driftswarm.theory.stability import analyse_stability
from driftswarm.theory.system import LinearSwarm, closed_loop
from tests.procs import ROOT

PAPER = ROOT / "scenarios" / "paper_tree9.toml"


def path_scenario(n: int, rotation: float) -> Scenario:
    """A path of n agents 10 apart, ideal sensors but agents 500 and 1000 rotated."""
    lines = [f'name = "path{n}"', "dim = 2"]
    for i in range(1, n + 1):
        lines += ["[[agents]]", f"id = {i}", f"reference = [{10.0 * (i - 1)}, 0.0]"]
        if i in (500, 1000):
            lines.append(f"sensor = {{ rotation = {rotation} }}")
    lines += [f"[[edges]]\ntail = {i}\nhead = {i + 1}" for i in range(1, n)]
    return parse_scenario("\n".join(lines) + "\n[run]\ninitial_spread = 1.0\n")


def dense_rate(a: np.ndarray, m: int) -> float:
    """min Re of the non-zero eigenvalues of a dense A (its m smallest in modulus dropped)."""
    ev = np.linalg.eigvals(a)
    return float(ev[np.argsort(np.abs(ev))][m:].real.min())


def agentwise(scen: Scenario) -> LinearSwarm:
    """The closed loop assembled from every agent's own law (not from the matrices)."""
    model = build_model(scen)
    return closed_loop_from_laws(local_laws(model, scen.ids), scen.n, scen.dim)


# --- stability of large systems -------------------------------------------------------

@pytest.mark.slow
def test_large_path_with_two_bad_sensors_is_unstable_not_guessed_stable() -> None:
    """The issue's repro: 1,501 agents, rotation 2.0 on agents 500 and 1,000. Its dense
    spectrum has eigenvalues with real part -0.107 (the same layout at 1,500 agents,
    inside the dense limit, says so too)."""
    pred = predict(path_scenario(1501, 2.0))
    assert pred.stable is False and pred.stability_basis == "rightmost eigenvalues"
    assert pred.slowest_rate is not None and abs(pred.slowest_rate + 0.107) < 1e-3
    assert pred.delay_margin == 0.0 and pred.max_euler_step == 0.0


@pytest.mark.slow
def test_large_path_with_milder_sensors_is_proved_stable_without_the_certificate() -> None:
    pred = predict(path_scenario(1501, 1.7))  # above 90 degrees: no certificate
    assert pred.stable is True and pred.stability_basis == "rightmost eigenvalues"
    # only part of the spectrum is known: the margins are not claimed
    assert pred.delay_margin is None and pred.max_euler_step is None
    assert pred.to_json()["stable"] is True and not pred.spectrum_complete


def test_rightmost_decision_equals_the_dense_spectrum() -> None:
    """Forced above a tiny dense limit, the rightmost-eigenvalue decision agrees with
    the full dense spectrum on 80 random graphs (trees and cycles, 8-30 agents) whose
    sensors are misaligned by up to 3 rad: many of them unstable."""
    rng = np.random.default_rng(20261214)
    verdicts = {True: 0, False: 0}
    for _ in range(80):
        n = int(rng.integers(8, 31))
        edges = [(i, int(rng.integers(0, i))) for i in range(1, n)]
        edges += [(i, j) for i, j in rng.integers(0, n, (3, 2)).tolist()
                  if i != j and (i, j) not in edges and (j, i) not in edges]
        g = Graph.from_edges(n, list(dict.fromkeys(edges)))
        r = rng.uniform(-3.0, 3.0, n) * (rng.random(n) < 0.3)
        c, s_ = np.cos(r), np.sin(r)
        sensors = rng.uniform(0.7, 1.3, n)[:, None, None] * np.stack(
            [np.stack([c, -s_], 1), np.stack([s_, c], 1)], 1)
        system = closed_loop(g, rng.uniform(-10, 10, (n, 2)), sensors)
        rate = dense_rate(system.a.toarray(), 2)
        if abs(rate) < 1e-6:
            continue  # marginal: a tie that no method decides robustly
        st_ = analyse_stability(system, dense_limit=4)
        assert st_.basis == "rightmost eigenvalues", st_.basis
        assert st_.stable == (rate > 0), (rate, st_.slowest_rate)
        if rate < 0:  # an unstable eigenvalue that the dense spectrum has too
            ev = np.linalg.eigvals(system.a.toarray())
            assert rate - 1e-9 <= st_.slowest_rate < 0
            assert np.min(np.abs(ev.real - st_.slowest_rate)) < 1e-6
        verdicts[bool(rate > 0)] += 1
    assert min(verdicts.values()) >= 15, verdicts


def test_when_arnoldi_cannot_decide_stable_is_null_with_the_reason(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def no_convergence(*_a: object, **_k: object) -> None:
        raise spla.ArpackNoConvergence("no", np.zeros(0), np.zeros((0, 0)))

    real_eigs = spla.eigs
    calls = {"n": 0}

    def first_fails(*a: object, **k: object) -> object:
        calls["n"] += 1
        if calls["n"] == 1:  # the rightmost search; the near-zero one may run
            no_convergence()
        return real_eigs(*a, **k)  # type: ignore[arg-type]

    monkeypatch.setattr(stability.spla, "eigs", first_fails)
    st_ = analyse_stability(agentwise(path_scenario(40, 2.0)), dense_limit=10)
    assert st_.stable is None and st_.basis.startswith("undecided: ")
    assert st_.delay_margin is None and st_.max_euler_step is None


# --- kappa_critical and Proposition 1 ------------------------------------------------

THREE = """name = "k3"
dim = 2
[[agents]]
id = 1
reference = [0.0, 0.0]
sensor = {{ rotation = {r1} }}
[[agents]]
id = 2
reference = [10.0, 0.0]
sensor = {{ rotation = {r2} }}
[[agents]]
id = 3
reference = [10.0, 10.0]
sensor = {{ rotation = {r3} }}
[[edges]]
tail = 1
head = 2
[[edges]]
tail = 2
head = 3
[maneuver]
velocity = [{v}, 0.0]
kappa = {kappa}
"""


def three(r1: float, r2: float, r3: float, v: float, kappa: float) -> Scenario:
    return parse_scenario(THREE.format(r1=r1, r2=r2, r3=r3, v=v, kappa=kappa))


def test_kappa_critical_is_where_the_running_system_loses_stability() -> None:
    """The issue's repro (rotations 0.5, 0, -0.5; v* = [30, 0]; kappa = 30): about 38.3,
    not 24.2. Holding mu fixed and scaling kappa is scaling v*: the loop the agents run,
    assembled from their own laws, is stable just below kappa_critical and unstable just
    above it."""
    pred = predict(three(0.5, 0.0, -0.5, 30.0, 30.0))
    assert pred.maneuver is not None
    kc = pred.maneuver.kappa_critical
    assert kc is not None and abs(kc - 38.3) < 0.05
    for factor, stable in ((1 - 1e-3, True), (1 + 1e-3, False)):
        scaled = three(0.5, 0.0, -0.5, 30.0 * kc / 30.0 * factor, 30.0)
        assert (dense_rate(agentwise(scaled).a.toarray(), 2) > 0) == stable, factor
    # and it agrees with `stable` at the scenario's own kappa
    assert pred.stable is (30.0 < kc)
    assert (dense_rate(agentwise(three(0.5, 0.0, -0.5, 30.0, 30.0)).a.toarray(), 2) > 0)


def test_proposition_1_gives_no_bound_with_distorted_sensors() -> None:
    """The issue's counter-example: every rotation 1.5, kappa = 5; Proposition 1's
    formula gives 7.07, yet the loop is unstable."""
    scen = three(1.5, 1.5, 1.5, 5.0, 5.0)
    assert dense_rate(agentwise(scen).a.toarray(), 2) < 0
    pred = predict(scen)
    assert pred.stable is False
    assert pred.maneuver is not None and pred.maneuver.kappa_bound is None
    assert "ideal sensors" in (pred.maneuver.kappa_bound_note or "")
    js = pred.to_json()
    assert js["kappa_bound"] is None and "kappa_bound_note" in js


# --- split sensing graphs -----------------------------------------------------------

def euler(system: LinearSwarm, p0: np.ndarray, dt: float, steps: int) -> np.ndarray:
    """Forward Euler of p' = -A p + c: the trajectory, shape (steps + 1, n·m)."""
    out = np.empty((steps + 1, p0.size))
    p = p0.reshape(-1).copy()
    out[0] = p
    for k in range(steps):
        p = p + dt * system.rhs(p)
        out[k + 1] = p
    return out


def test_split_sensing_graph_is_predicted_per_group() -> None:
    """Paper tree, agent 4 drops 5 and 5 drops 4: {1,2,3,4} and {5..9} drift apart
    (the issue's numbers: about [-0.0028, 0.0419] and [0.832, -0.277]); an integration
    of the faulted loop agrees with each group's drift and shape."""
    scen = load_scenario(PAPER)
    model = build_model(scen)
    drops = [FaultSpec(agent=4, kind="dropout", at=0.0, neighbour=5),
             FaultSpec(agent=5, kind="dropout", at=0.0, neighbour=4)]
    seg = Segment(0.0, 1e9, drops, set())
    pred = predict_segment(model, scen, seg)
    assert pred.split and pred.groups is not None and pred.velocity is None
    assert [g.agents for g in pred.groups] == [[1, 2, 3, 4], [5, 6, 7, 8, 9]]
    np.testing.assert_allclose(pred.groups[0].velocity, [-0.0028, 0.0419], atol=1e-3)
    np.testing.assert_allclose(pred.groups[1].velocity, [0.832, -0.277], atol=1e-3)
    assert pred.to_json()["split"] is True
    laws, pinned, leaders, _ = segment_laws(model, scen, seg)
    system = closed_loop_from_laws(laws, scen.n, scen.dim, tuple(sorted(pinned)), leaders)
    traj = euler(system, scen.initial_positions(), 0.01, 60000).reshape(-1, scen.n, 2)
    for g in pred.groups:
        idx = [scen.index_of(a) for a in g.agents]
        part = traj[:, idx]
        v = (part[-1].mean(axis=0) - part[-1001].mean(axis=0)) / 10.0
        np.testing.assert_allclose(v, g.velocity, atol=1e-6)
        end = part[-1] - part[-1].mean(axis=0)
        np.testing.assert_allclose(end, g.shape, atol=1e-5)


def test_scheduled_split_shows_in_predict_json(tmp_path: Path) -> None:
    text = PAPER.read_text() + "".join(
        f'\n[[faults]]\nagent = {a}\nkind = "dropout"\nat = 100.0\nuntil = 400.0\n'
        f"neighbour = {b}\n" for a, b in ((4, 5), (5, 4)))
    path = tmp_path / "split.toml"
    path.write_text(text.replace("duration = 100.0", "duration = 500.0"))
    segs = predict(load_scenario(path)).to_json()["segments"]
    assert [s.get("split", False) for s in segs] == [False, True, False]
    assert "velocity" not in segs[1] and len(segs[1]["groups"]) == 2


# --- several pinned bodies ----------------------------------------------------------

def test_two_crashed_bodies_leave_the_shape_to_the_run() -> None:
    """Agents 1 and 9 down: predict gives the drift (0) and says the shape is decided at
    run time; from given resting positions it is where the integration settles."""
    scen = load_scenario(PAPER)
    model = build_model(scen)
    seg = Segment(30.0, 1e9, [], {1, 9})
    a_priori = predict_segment(model, scen, seg)
    assert a_priori.velocity is not None and a_priori.velocity.tolist() == [0.0, 0.0]
    assert a_priori.relative_positions is None and a_priori.shape is None
    assert any("decided at run time" in n for n in a_priori.notes)
    assert "relative_positions" not in a_priori.to_json()
    rest = scen.initial_positions()
    given = predict_segment(model, scen, seg, rest)
    laws, pinned, leaders, _ = segment_laws(model, scen, seg)
    system = closed_loop_from_laws(laws, scen.n, scen.dim, tuple(sorted(pinned)), leaders)
    end = euler(system, rest, 0.01, 40000)[-1].reshape(scen.n, 2)
    tails, heads = scen.edge_arrays()
    assert given.relative_positions is not None and given.shape is not None
    np.testing.assert_allclose(given.relative_positions, end[tails] - end[heads], atol=1e-6)
    np.testing.assert_allclose(given.shape, end - end.mean(axis=0), atol=1e-6)
