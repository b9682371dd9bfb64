"""Checks of the theory: closed forms, centralised integration, maneuvers and stability.

Closed forms are checked against each other and against residuals of the defining
equations, and a centralised integration of ṗ = -A p + c is checked against the
predicted p̃ + (1 ⊗ ṽ) t. No stored numbers.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from scipy.integrate import solve_ivp

from driftswarm.theory.graph import Graph, kron_eye
from driftswarm.theory.maneuver import (
    ManeuverError,
    design_maneuver,
    designed_velocities,
    kappa_bound,
    lambda_hat,
)
from driftswarm.theory.sensors import rotation_matrix, sensor_blocks
from driftswarm.theory.stability import analyse_stability, kappa_critical, nonzero_spectrum
from driftswarm.theory.steady import (
    drift_velocity_closed_form,
    steady_state,
    steady_state_tree,
)
from driftswarm.theory.system import LinearSwarm, closed_loop
from tests.strategies import Case, cases

SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


def integrate(system: LinearSwarm, p0: np.ndarray, t_end: float) -> tuple[np.ndarray, np.ndarray]:
    """Centralised integration; returns p(t_end) and ṗ(t_end)."""
    sol = solve_ivp(lambda _t, p: system.rhs(p), (0.0, t_end), p0.reshape(-1),
                    method="DOP853", rtol=1e-11, atol=1e-11)
    assert sol.success
    p_end = sol.y[:, -1]
    return p_end, system.rhs(p_end)


def assert_converges(graph: Graph, system: LinearSwarm, seed: int = 0) -> None:
    ss = steady_state(system)
    st = analyse_stability(system)
    assert st.stable
    rng = np.random.default_rng(seed)
    p0 = rng.normal(0, 5, size=(system.n, system.m))
    t_end = 30.0 / st.slowest_rate
    p_end, v_end = integrate(system, p0, t_end)
    pe = p_end.reshape(system.n, system.m)
    z = pe[graph.tails] - pe[graph.heads]
    scale = 1.0 + np.abs(ss.shape).max()
    np.testing.assert_allclose(z, ss.relative_positions(graph), atol=1e-6 * scale)
    np.testing.assert_allclose(v_end.reshape(system.n, system.m),
                               np.tile(ss.velocity, (system.n, 1)), atol=1e-6 * scale)


# --- closed forms of the drift velocity and the steady shape ------------------------

@pytest.mark.parametrize("a", [0.5, 0.9, 1.2, 3.0])
@pytest.mark.parametrize("m", [1, 2, 3])
def test_two_agent_drift(a: float, m: int) -> None:
    rng = np.random.default_rng(int(a * 10) + m)
    p_star = rng.normal(0, 5, size=(2, m))
    g = Graph.from_edges(2, [(0, 1)])
    d = sensor_blocks(np.array([1.0, a]), [np.eye(m), np.eye(m)])
    ss = steady_state(closed_loop(g, p_star, d))
    zstar = p_star[0] - p_star[1]
    np.testing.assert_allclose(ss.velocity, (a - 1) / (a + 1) * zstar, atol=1e-12)
    np.testing.assert_allclose(ss.relative_positions(g)[0], 2 * zstar / (a + 1), atol=1e-12)


@given(cases(tree=False, dims=(2, 3)))
@SETTINGS
def test_equal_sensors_no_drift(case: Case) -> None:
    rng = np.random.default_rng(0)
    a_star = float(rng.uniform(0.7, 1.3))
    r_star = rotation_matrix(0.4 if case.m == 2 else np.array([0.1, -0.2, 0.3]), case.m)
    n = case.graph.n
    d = sensor_blocks(np.full(n, a_star), [r_star] * n)
    ss = steady_state(closed_loop(case.graph, case.p_star, d))
    np.testing.assert_allclose(ss.velocity, 0.0, atol=1e-10)
    expected = (case.p_star @ r_star) / a_star  # rows are (R*ᵀ p*_i)ᵀ / a*
    expected -= expected.mean(axis=0)
    np.testing.assert_allclose(ss.shape, expected, atol=1e-9)


@given(cases(tree=True))
@SETTINGS
def test_tree_formulas_agree_with_general(case: Case) -> None:
    ss = steady_state(closed_loop(case.graph, case.p_star, case.sensors))
    z_tree, v_tree = steady_state_tree(case.graph, case.p_star, case.sensors)
    np.testing.assert_allclose(z_tree, ss.relative_positions(case.graph), atol=1e-9)
    np.testing.assert_allclose(v_tree, np.tile(ss.velocity, (case.graph.n, 1)), atol=1e-9)


@given(cases(tree=False))
@SETTINGS
def test_closed_form_drift_any_graph(case: Case) -> None:
    ss = steady_state(closed_loop(case.graph, case.p_star, case.sensors))
    np.testing.assert_allclose(
        drift_velocity_closed_form(case.graph, case.p_star, case.sensors), ss.velocity,
        atol=1e-9)


@given(cases(tree=False))
@SETTINGS
def test_steady_state_satisfies_its_defining_equation(case: Case) -> None:
    system = closed_loop(case.graph, case.p_star, case.sensors)
    ss = steady_state(system)
    n, m = system.n, system.m
    lhs = system.a @ ss.shape.reshape(-1)
    np.testing.assert_allclose(lhs, system.c - np.tile(ss.velocity, n), atol=1e-9)
    np.testing.assert_allclose(ss.shape.mean(axis=0), 0.0, atol=1e-9)
    assert ss.shape.shape == (n, m)


# --- centralised integration converges to the prediction -----------------------------

@given(cases(tree=True))
@SETTINGS
def test_integration_converges_on_random_trees(case: Case) -> None:
    assert_converges(case.graph, closed_loop(case.graph, case.p_star, case.sensors))


@given(cases(tree=False))
@SETTINGS
def test_integration_converges_on_random_graphs(case: Case) -> None:
    assert_converges(case.graph, closed_loop(case.graph, case.p_star, case.sensors))


@given(cases(tree=False, dims=(2, 3)))
@SETTINGS
def test_integration_converges_with_maneuver_and_sensors(case: Case) -> None:
    v = np.linspace(0.2, -0.3, case.m)
    man = design_maneuver(case.graph, case.p_star, v, kappa=0.5)
    system = closed_loop(case.graph, case.p_star, case.sensors, man)
    assume(analyse_stability(system).stable)
    assert_converges(case.graph, system)


# --- maneuvers -------------------------------------------------------------------

@given(cases(tree=False, dims=(1, 2, 3), perfect=True))
@SETTINGS
def test_designed_maneuver_every_agent_gets_v_star(case: Case) -> None:
    v = np.arange(1, case.m + 1) * 0.25
    man = design_maneuver(case.graph, case.p_star, v, kappa=0.3)
    np.testing.assert_allclose(designed_velocities(case.graph, case.p_star, man),
                               np.tile(v, (case.graph.n, 1)), atol=1e-10)
    lam = lambda_hat(case.graph, man)
    np.testing.assert_allclose(man.kappa * lam @ case.p_star.reshape(-1),
                               np.tile(v, case.graph.n), atol=1e-10)


@given(cases(tree=True, dims=(2, 3), perfect=True))
@SETTINGS
def test_designed_maneuver_perfect_sensors_moves_at_exactly_v_star(case: Case) -> None:
    v = np.linspace(0.3, -0.1, case.m)
    man = design_maneuver(case.graph, case.p_star, v, kappa=0.1)
    system = closed_loop(case.graph, case.p_star, None, man)
    assume(analyse_stability(system).stable)
    ss = steady_state(system)
    np.testing.assert_allclose(ss.velocity, v, atol=1e-10)
    ref = case.p_star - case.p_star.mean(axis=0)
    np.testing.assert_allclose(ss.shape, ref, atol=1e-8)
    assert_converges(case.graph, system)


def test_square_agent_with_one_neighbour_gets_matrix_mu() -> None:
    p = np.array([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0], [10.0, 0.0]])
    g = Graph.from_edges(4, [(0, 1), (1, 2), (0, 3)])
    man = design_maneuver(g, p, np.array([1.0, 0.0]), 0.1)
    assert man.scalar.tolist() == [True, True, False, False]
    np.testing.assert_allclose(designed_velocities(g, p, man), [[1.0, 0.0]] * 4, atol=1e-12)


def test_maneuver_that_cannot_be_designed() -> None:
    p = np.array([[0.0, 0.0], [0.0, 0.0]])
    g = Graph.from_edges(2, [(0, 1)])
    with pytest.raises(ManeuverError, match="reference vectors are zero"):
        design_maneuver(g, p, np.array([1.0, 0.0]), 0.1)
    with pytest.raises(ManeuverError, match="non-zero"):
        design_maneuver(g, p + np.array([[1.0, 0.0], [0.0, 0.0]]), np.array([1.0, 0.0]), 0.0)


@given(cases(tree=True, dims=(2,), perfect=True))
@SETTINGS
def test_kappa_bound_is_sufficient_and_critical_is_exact(case: Case) -> None:
    g = Graph.from_edges(case.graph.n, list(zip(case.graph.tails, case.graph.heads,
                                                strict=True)))  # uniform weights
    man = design_maneuver(g, case.p_star, np.array([0.7, -0.4]), kappa=0.2)
    kb = kappa_bound(g, man)
    kc = kappa_critical(g, case.p_star, man)
    assert kb is not None and kc is not None
    assert kb <= kc * (1 + 1e-9)
    if np.isfinite(kc):
        lbar = kron_eye(g.laplacian(), 2).toarray()
        lam = lambda_hat(g, man).toarray()
        for s, sign in ((kc * 0.999, 1), (kc * 1.001, -1)):
            ev = np.linalg.eigvals(lbar - s * lam)
            ev = ev[np.argsort(np.abs(ev))][2:]
            assert np.sign(ev.real.min()) == sign


# --- stability --------------------------------------------------------------------

def far_from_perfect() -> tuple[Graph, np.ndarray, np.ndarray]:
    p = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    g = Graph.from_edges(4, [(0, 1), (1, 2), (2, 3)])
    rots = [rotation_matrix(r, 2) for r in (2.1, -2.1, 2.1, 0.0)]  # about ±120°
    return g, p, sensor_blocks(np.ones(4), rots)


def test_far_from_perfect_sensors_predicted_unstable_and_integration_blows_up() -> None:
    g, p, d = far_from_perfect()
    system = closed_loop(g, p, d)
    st = analyse_stability(system)
    assert not st.stable
    assert st.slowest_rate < 0 and st.delay_margin == 0.0 and st.max_euler_step == 0.0
    rng = np.random.default_rng(1)
    p0 = p + rng.normal(0, 1.0, p.shape)
    t_end = 20.0 / abs(st.slowest_rate)
    p_end, _ = integrate(system, p0, t_end)
    pe = p_end.reshape(4, 2)
    z0 = np.linalg.norm(p0[g.tails] - p0[g.heads])
    z1 = np.linalg.norm(pe[g.tails] - pe[g.heads])
    # growth at the predicted exponential rate (within a factor for the transient)
    assert z1 > z0 * np.exp(0.5 * 20.0)


def test_pinning_stops_drift_but_not_instability() -> None:
    g, p, d = far_from_perfect()
    assert not analyse_stability(closed_loop(g, p, d, pinned=(3,))).stable


@given(cases(tree=False, dims=(2,)))
@SETTINGS
def test_euler_step_limit_is_sharp(case: Case) -> None:
    system = closed_loop(case.graph, case.p_star, case.sensors)
    st = analyse_stability(system)
    ev = st.spectrum.eigenvalues
    for factor, inside in ((0.999, True), (1.001, False)):
        h = st.max_euler_step * factor
        assert (np.max(np.abs(1 - h * ev)) < 1) == inside


@given(cases(tree=False, dims=(2,)))
@SETTINGS
def test_delay_margin_matches_characteristic_root(case: Case) -> None:
    st = analyse_stability(closed_loop(case.graph, case.p_star, case.sensors))
    tau = st.delay_margin
    ev = st.spectrum.eigenvalues
    # at τ = margin some eigen-mode of s + λ e^{-sτ} = 0 sits on the imaginary axis:
    # s = iω with ω = ρ and φ + ωτ = π/2
    rho, phi = np.abs(ev), np.abs(np.angle(ev))
    assert np.min(np.abs(phi + rho * tau - np.pi / 2)) < 1e-9


def test_certificate_agrees_with_full_spectrum() -> None:
    from driftswarm.theory.stability import certificate

    rng = np.random.default_rng(5)
    n = 30
    edges = [(i, int(rng.integers(0, i))) for i in range(1, n)]
    g = Graph.from_edges(n, edges)
    d = sensor_blocks(rng.uniform(0.8, 1.2, n),
                      [rotation_matrix(r, 2) for r in rng.uniform(-1.2, 1.2, n)])
    cert = certificate(g, d)
    assert cert is not None
    ok, rate, delay, step = cert
    spec = nonzero_spectrum(closed_loop(g, rng.normal(size=(n, 2)), d))
    assert ok and spec.eigenvalues.real.min() >= rate * (1 - 1e-9)
    st = analyse_stability(closed_loop(g, rng.normal(size=(n, 2)), d))
    assert st.delay_margin >= delay * (1 - 1e-9)
    assert st.max_euler_step >= step * (1 - 1e-9)


@given(cases(tree=False, dims=(1, 2, 3)))
@SETTINGS
def test_the_reduced_matrix_has_the_nonzero_spectrum(case: Case) -> None:
    """``Y = A_FF − 1 A_rF`` has A's eigenvalues less its m zeros (numpy eigvals of both,
    with a maneuver so that Λ̂_D is in A too)."""
    from driftswarm.theory.stability import reduced_matrix

    v = np.linspace(0.2, -0.3, case.m)
    man = design_maneuver(case.graph, case.p_star, v, kappa=0.5)
    system = closed_loop(case.graph, case.p_star, case.sensors, man)
    n, m = case.graph.n, case.m
    y, r = reduced_matrix(system.a, n, m)
    assert y.shape == ((n - 1) * m, (n - 1) * m) and 0 <= r < n
    full = np.linalg.eigvals(system.a.toarray())
    full = full[np.argsort(np.abs(full))][m:]
    red = np.linalg.eigvals(y.toarray())
    scale = max(1.0, float(np.abs(full).max()))
    np.testing.assert_allclose(np.sort_complex(red), np.sort_complex(full), atol=1e-8 * scale)


@pytest.mark.slow
def test_large_systems_find_their_slowest_modes_on_the_reduced_matrix() -> None:
    """Above the dense limit (set low here) the near-zero end comes from shift-invert at 0
    on the reduced matrix: the 4 slowest non-zero eigenvalues of a 300-agent 2D tree
    with distorted sensors, as numpy's dense eigvals of A give them; a split sensing
    graph (more than m zero eigenvalues, Y singular) falls back to the shifted full A."""
    from driftswarm.theory.stability import _near_zero_reduced

    rng = np.random.default_rng(11)
    n = 300
    g = Graph.from_edges(n, [(int(rng.integers(0, i)), i) for i in range(1, n)])
    d = sensor_blocks(rng.uniform(0.8, 1.2, n),
                      [rotation_matrix(r, 2) for r in rng.uniform(-1.0, 1.0, n)])
    system = closed_loop(g, rng.normal(size=(n, 2)) * 10, d)
    dense = np.linalg.eigvals(system.a.toarray())
    dense = dense[np.argsort(np.abs(dense))][2:]
    got = nonzero_spectrum(system, dense_limit=100, far=False).eigenvalues
    assert len(got) == 4
    want = dense[:4]
    np.testing.assert_allclose(np.sort_complex(got), np.sort_complex(want),
                               rtol=1e-6, atol=1e-10)
    # two components: 0 has multiplicity 2m, the reduced matrix is singular
    split = Graph.from_edges(6, [(0, 1), (1, 2), (3, 4), (4, 5)])
    two = closed_loop(split, rng.normal(size=(6, 2)))
    assert _near_zero_reduced(two.a, 6, 2, 2) is None


def test_forward_euler_keeps_the_steady_state_exactly() -> None:
    g = Graph.from_edges(3, [(0, 1), (1, 2)])
    p = np.array([[0.0, 0.0], [5.0, 0.0], [5.0, 5.0]])
    d = sensor_blocks(np.array([1.0, 1.1, 0.9]), [rotation_matrix(r, 2) for r in (0, .1, -.1)])
    system = closed_loop(g, p, d)
    ss = steady_state(system)
    h = 0.5 * analyse_stability(system).max_euler_step
    q = ss.shape.reshape(-1).copy()
    for _ in range(50):
        q = q + h * system.rhs(q)
    np.testing.assert_allclose(q.reshape(3, 2) - ss.shape, np.tile(ss.velocity * 50 * h, (3, 1)),
                               atol=1e-10)


@given(cases(tree=False, dims=(2, 3)))
@SETTINGS
def test_asymptote_offset_predicts_where_the_swarm_goes(case: Case) -> None:
    system = closed_loop(case.graph, case.p_star, case.sensors)
    ss = steady_state(system)
    st = analyse_stability(system)
    p0 = np.random.default_rng(3).normal(0, 5, size=(system.n, system.m))
    b = ss.asymptote_offset(p0)
    t_end = 30.0 / st.slowest_rate
    p_end, _ = integrate(system, p0, t_end)
    expected = ss.shape + ss.velocity * t_end + b
    np.testing.assert_allclose(p_end.reshape(system.n, system.m), expected,
                               atol=1e-6 * (1 + np.abs(expected).max()))


@given(cases(tree=False, dims=(1, 2, 3)))
@SETTINGS
def test_matrix_and_agent_by_agent_assembly_agree(case: Case) -> None:
    """closed_loop (sparse, for scale) equals the loop built from each agent's law."""
    from driftswarm.theory.local import closed_loop_from_laws, local_laws
    from driftswarm.theory.model import Model

    v = np.linspace(0.3, -0.2, case.m)
    man = design_maneuver(case.graph, case.p_star, v, kappa=0.4)
    model = Model(case.graph, case.p_star, case.sensors, man)
    a = closed_loop(case.graph, case.p_star, case.sensors, man)
    b = closed_loop_from_laws(local_laws(model), case.graph.n, case.m)
    np.testing.assert_allclose(a.a.toarray(), b.a.toarray(), atol=1e-12)
    np.testing.assert_allclose(a.c, b.c, atol=1e-12)


@given(cases(tree=True, dims=(2, 3)))
@SETTINGS
def test_tree_formulas_with_maneuver_and_sensors(case: Case) -> None:
    v = np.linspace(0.2, -0.3, case.m)
    man = design_maneuver(case.graph, case.p_star, v, kappa=0.5)
    system = closed_loop(case.graph, case.p_star, case.sensors, man)
    ss = steady_state(system)
    z_tree, v_tree = steady_state_tree(case.graph, case.p_star, case.sensors, man)
    np.testing.assert_allclose(z_tree, ss.relative_positions(case.graph), atol=1e-8)
    np.testing.assert_allclose(v_tree, np.tile(ss.velocity, (case.graph.n, 1)), atol=1e-8)
