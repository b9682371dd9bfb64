"""The sweep's stability decisions without a spectrum (``theory/cayley_powers.py``,
``theory/tree_elimination.py``) and its complex 2D form, each held against
``numpy.linalg.eigvals`` of a matrix assembled here or from the agents' own laws: random
draws within and beyond the certificate, 2D and 3D, with and without maneuvers, trees
(aimed and not) and graphs with cycles, and draws placed within 1e-2 .. 1e-12 of the
stability boundary."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from driftswarm.schema.formations import to_toml, tree
from driftswarm.schema.scenario import ManeuverSpec, Scenario, load_scenario, with_sensors
from driftswarm.theory.cayley_powers import (
    STABLE,
    UNDECIDED,
    UNSTABLE,
    decide_powers,
    gamma_3m,
    hurwitz_dense,
    square_3m,
)
from driftswarm.theory.graph import Graph
from driftswarm.theory.local import closed_loop_from_laws, local_laws
from driftswarm.theory.model import build_model
from driftswarm.theory.robustness import (
    BASIS_CAYLEY,
    BASIS_CERTIFICATE,
    BASIS_SPECTRUM,
    BatchModel,
    Draws,
    draw_sensors,
)
from driftswarm.theory.stability import kappa_critical
from driftswarm.theory.tree_elimination import AIM_MIN_NODES, TreeElimination, TreeMatrix, hurwitz_tree
from tests.procs import ROOT

SCEN = ROOT / "scenarios"


def running_matrix(scen: Scenario) -> np.ndarray:
    """The real ``A`` of ``ṗ = −A p + c``, assembled agent by agent from the agents' laws."""
    model = build_model(scen)
    return closed_loop_from_laws(local_laws(model, scen.ids), scen.n, scen.dim).a.toarray()


def slowest(a: np.ndarray, m: int) -> float:
    """``min Re λ`` over the eigenvalues of A but the m nearest 0 (its zero modes)."""
    ev = np.linalg.eigvals(a)
    return float(ev[np.argsort(np.abs(ev))][m:].real.min())


def drawn(scen: Scenario, draws: Draws, b: int, angle_factor: float = 1.0) -> Scenario:
    return with_sensors(scen, draws.scales[b], draws.params[b] * angle_factor)


def grid_tree_text(n: int, seed: int) -> str:
    """The TOML of a random tree on a 10-unit grid, ideal sensors (the draws replace them)."""
    return to_toml(tree(n, seed=seed))


def grid_tree(n: int, seed: int) -> Scenario:
    """:func:`grid_tree_text`'s tree, parsed."""
    from driftswarm.schema.scenario import parse_scenario

    return parse_scenario(grid_tree_text(n, seed))


def hexagon_maneuver() -> Scenario:
    """The hexagon with cycles, moving: every agent's references span the plane, so every
    motion parameter is a scalar (complex form with a maneuver)."""
    return replace(load_scenario(SCEN / "hexagon_cycles.toml"),
                   maneuver=ManeuverSpec(np.array([1.0, 0.5]), 0.2))


def test_complex_form_is_the_realification_of_the_running_matrix() -> None:
    """Where the sweep solves complex n × n matrices, their realification (blocks
    [[Re, −Im], [Im, Re]]) is the real matrix the agents run; a matrix μ keeps it real."""
    cases = [load_scenario(SCEN / "paper_tree9.toml"), hexagon_maneuver()]
    for scen in cases:
        bm = BatchModel(build_model(scen))
        assert bm.complex_form
        draws = draw_sensors(scen.n, 2, 3, 0.2, 2.5, np.random.default_rng(1))
        base, lam = bm.field_parts(draws.sensors)
        a_c = base if lam is None else base - scen.maneuver.kappa * lam
        assert np.iscomplexobj(a_c) and a_c.shape == (3, scen.n, scen.n)
        for b in range(3):
            real = np.zeros((2 * scen.n, 2 * scen.n))
            real[0::2, 0::2] = real[1::2, 1::2] = a_c[b].real
            real[1::2, 0::2], real[0::2, 1::2] = a_c[b].imag, -a_c[b].imag
            np.testing.assert_allclose(real, running_matrix(drawn(scen, draws, b)),
                                       atol=1e-12)
    for name in ("square_maneuver.toml", "tetra3d.toml"):
        assert not BatchModel(build_model(load_scenario(SCEN / name))).complex_form
    # a tree's loops by their entries, straight from the draws: those of the same matrices
    paper = cases[0]
    bm = BatchModel(build_model(paper))
    draws = draw_sensors(paper.n, 2, 3, 0.2, 2.5, np.random.default_rng(1))
    tm = bm.tree_loops(draws.sensors)
    assert tm is not None and bm.tree is not None
    np.testing.assert_array_equal(tm.dense(bm.tree), bm.field_parts(draws.sensors)[0])


def _cases() -> list[tuple[str, Scenario, float, int]]:
    paper = load_scenario(SCEN / "paper_tree9.toml")
    tetra = load_scenario(SCEN / "tetra3d.toml")
    return [
        ("paper tree, beyond", paper, 2.0, 60),
        ("paper tree, within", paper, 1.2, 20),
        ("hexagon (cycles), beyond", load_scenario(SCEN / "hexagon_cycles.toml"), 2.2, 40),
        ("hexagon moving (complex, μ scalar)", hexagon_maneuver(), 1.5, 40),
        ("square moving (real, μ matrix)", load_scenario(SCEN / "square_maneuver.toml"), 1.8,
         40),
        ("pyramid 3D moving", tetra, 1.5, 25),
        ("pyramid 3D still, beyond", replace(tetra, maneuver=None), 2.2, 40),
        (f"tree of {AIM_MIN_NODES + 4} (aimed), beyond", grid_tree(AIM_MIN_NODES + 4, 3), 2.0,
         20),
        (f"tree of {AIM_MIN_NODES + 4} (aimed), near the line", grid_tree(AIM_MIN_NODES + 4, 3),
         1.65, 20),
    ]


@pytest.mark.parametrize(("label", "scen", "spread", "count"), _cases(),
                         ids=[c[0] for c in _cases()])
def test_stability_of_every_draw_is_that_of_the_dense_real_spectrum(
        label: str, scen: Scenario, spread: float, count: int) -> None:
    """Each draw's ``stable`` equals ``min Re λ > 0`` over the non-zero eigenvalues of the
    real matrix the agents run (numpy.linalg.eigvals), and the exact test, not the
    dense spectrum, decided nearly all of those beyond the certificate."""
    bm = BatchModel(build_model(scen))
    draws = draw_sensors(scen.n, scen.dim, count, 0.2, spread, np.random.default_rng(7))
    res = bm.evaluate(draws)
    assert res.basis is not None
    rates = np.array([slowest(running_matrix(drawn(scen, draws, b)), scen.dim)
                      for b in range(count)])
    assert np.abs(rates).min() > 1e-9  # no draw on the line itself (would prove nothing)
    np.testing.assert_array_equal(res.stable, rates > 0)
    certified = res.basis == BASIS_CERTIFICATE
    assert scen.maneuver is None or not certified.any()
    assert np.all(rates[certified] > 0)
    if (~certified).any():
        assert np.mean(res.basis[~certified] == BASIS_CAYLEY) >= 0.9, label
    if spread >= 1.8:
        assert 0 < res.stable.sum() < count or not res.stable.any(), label


def _boundary(scen: Scenario, draws: Draws, b: int) -> float:
    """The factor t* on draw b's misalignments at which the dense spectrum crosses the
    imaginary axis (bisection to 1e-12 of t*, well inside the 1e-8 the test relies on),
    from stable at t = 0.05 to unstable at 1."""
    lo, hi = 0.05, 1.0
    assert slowest(running_matrix(drawn(scen, draws, b, lo)), scen.dim) > 0
    assert slowest(running_matrix(drawn(scen, draws, b, hi)), scen.dim) < 0
    while hi - lo > 1e-12 * hi:
        mid = 0.5 * (lo + hi)
        if slowest(running_matrix(drawn(scen, draws, b, mid)), scen.dim) > 0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("which", ["paper", "tree", "pyramid"])
def test_near_the_boundary_the_fast_path_is_right_or_defers(which: str) -> None:
    """Draws placed at t*(1 ± δ), δ = 1e-2 .. 1e-12, of a crossing: wherever the exact
    test decides, it agrees with the dense real spectrum; down to δ = 1e-8 the final
    answer is the dense one; from δ = 1e-10 on the exact test leaves it to the dense
    spectrum."""
    scen = {"paper": lambda: load_scenario(SCEN / "paper_tree9.toml"),
            "tree": lambda: grid_tree(AIM_MIN_NODES + 4, 3),
            "pyramid": lambda: replace(load_scenario(SCEN / "tetra3d.toml"), maneuver=None),
            }[which]()
    bm = BatchModel(build_model(scen))
    pool = draw_sensors(scen.n, scen.dim, 40, 0.1, 2.5, np.random.default_rng(11))
    b = next(i for i in range(40)
             if slowest(running_matrix(drawn(scen, pool, i)), scen.dim) < -1e-3)
    t_star = _boundary(scen, pool, b)
    deltas = [1e-2, 1e-4, 1e-6, 1e-8, 1e-10, 1e-12]
    factors = [t_star * (1 + sgn * d) for d in deltas for sgn in (-1, 1)]
    sensors = np.stack([build_model(drawn(scen, pool, b, f)).sensors for f in factors])
    rates = np.array([slowest(running_matrix(drawn(scen, pool, b, f)), scen.dim)
                      for f in factors])
    assert np.all(rates[0:8:2] > 0) and np.all(rates[1:8:2] < 0)  # δ ≥ 1e-8: a clean crossing
    a = bm.field_parts(sensors)[0]
    fast = (hurwitz_tree(TreeMatrix.of_dense(a, bm.tree), bm.tree) if bm.tree is not None
            else hurwitz_dense(bm.deflated(a)))
    decided = fast != UNDECIDED
    np.testing.assert_array_equal((fast == STABLE)[decided], rates[decided] > 0)
    assert decided[:4].all()  # δ = 1e-2 and 1e-4, both sides, are decided fast
    assert not decided[8:].any()  # δ ≤ 1e-10 is left to the dense spectrum
    stable, basis = bm.stability(a)
    np.testing.assert_array_equal(stable[:8], rates[:8] > 0)
    assert np.all(basis[8:] == BASIS_SPECTRUM)


def test_decide_powers_on_constructed_spectra() -> None:
    """T = V diag(μ) V⁻¹ with ρ(T) chosen: 0.9 stable, 1.1 unstable, 1 ± 1e-9 undecided;
    non-normal triangular T (distinct diagonal, ‖T‖ ≈ 5 ≫ ρ): decided; a defective
    Jordan block (powers cancel, the rounding bound explodes): never decided wrongly,
    here left undecided; an infinite error bound: undecided."""
    rng = np.random.default_rng(3)
    n = 12
    v = np.eye(n) + 0.3 * rng.normal(size=(n, n))
    phases = np.exp(2j * np.pi * rng.uniform(size=n))
    mats, expect = [], []
    for rho, want in ((0.9, STABLE), (1.1, UNSTABLE), (1 - 1e-9, UNDECIDED),
                      (1 + 1e-9, UNDECIDED)):
        mu = phases * rng.uniform(0.2, 0.8, n)
        mu[0] = rho * phases[0]
        mats.append(v @ np.diag(mu) @ np.linalg.inv(v))
        expect.append(want)
    for rho, want in ((0.9, STABLE), (1.1, UNSTABLE)):
        mats.append(np.diag(np.linspace(0.2, rho, n) * phases) + 0.5 * np.triu(np.ones((n, n)), 1))
        expect.append(want)
    mats.append(np.diag(np.full(n, 0.9 + 0j)) + np.diag(np.full(n - 1, 0.5 + 0j), 1))
    expect.append(UNDECIDED)
    t = np.stack(mats)
    err = np.full(len(t), 1e-14)
    np.testing.assert_array_equal(decide_powers(t, err), expect)
    err[0] = np.inf
    assert decide_powers(t, err)[0] == UNDECIDED


def test_a_decision_needs_no_more_than_norm_below_one_or_trace_above_n() -> None:
    """T = Q diag(μ) Qᴴ (Q unitary) with known spectra: ρ = 0.99 and the other eleven
    |μ| = 0.5 is proved stable at j = 4, where ‖T⁴‖_F ≈ 0.98 (< 1, not < e⁻¹: that
    needed j = 128); ρ = 1.01 (μ real, the others 0.5) unstable from T¹²⁸ on, whose
    square has the trace ≈ 12.7 (> N = 12, not > N e: that needed one squaring more)."""
    rng = np.random.default_rng(6)
    n = 12
    q, _ = np.linalg.qr(rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n)))
    others = 0.5 * np.exp(2j * np.pi * rng.uniform(size=n - 1))
    stable = q @ np.diag(np.append(0.99, others)) @ q.conj().T
    unstable = q @ np.diag(np.append(1.01, others)) @ q.conj().T
    err = np.full(1, 1e-14)
    assert np.linalg.norm(np.linalg.matrix_power(stable, 4)) < 1.0
    assert decide_powers(stable[None], err, max_levels=2)[0] == STABLE
    assert decide_powers(stable[None], err, max_levels=1)[0] == UNDECIDED
    assert n < abs(np.trace(np.linalg.matrix_power(unstable, 256))) < n * np.e
    assert decide_powers(unstable[None], err, max_levels=7)[0] == UNSTABLE
    assert decide_powers(unstable[None], err, max_levels=6)[0] == UNDECIDED


def test_dense_decisions_against_eigvals_of_random_matrices() -> None:
    """300 random real and complex matrices shifted across the axis: every decision is
    that of numpy.linalg.eigvals; only those within 1e-6 of it may stay undecided."""
    rng = np.random.default_rng(4)
    for dtype in (np.float64, np.complex128):
        g = rng.normal(size=(150, 10, 10)).astype(dtype)
        if dtype == np.complex128:
            g = g + 1j * rng.normal(size=g.shape)
        ev = np.linalg.eigvals(g)
        shift = -ev.real.min(axis=1) + rng.uniform(-1.0, 1.0, 150)
        y = g + shift[:, None, None] * np.eye(10)
        rate = np.linalg.eigvals(y).real.min(axis=1)
        dec = hurwitz_dense(y)
        decided = dec != UNDECIDED
        np.testing.assert_array_equal((dec == STABLE)[decided], rate[decided] > 0)
        assert np.all(np.abs(rate[~decided]) < 1e-3 * np.abs(np.linalg.eigvals(y)).max(1)[~decided])
        assert decided.mean() > 0.9


def _tree_matrices(n: int, count: int, seed: int) -> tuple[Graph, np.ndarray]:
    """Random tree-structured complex matrices with zero row sums (M 1 = 0), not
    symmetric in pattern values (as a maneuver makes them)."""
    rng = np.random.default_rng(seed)
    parent = [int(rng.integers(0, i)) for i in range(1, n)]
    graph = Graph.from_edges(n, [(p, i + 1) for i, p in enumerate(parent)])
    m = np.zeros((count, n, n), dtype=np.complex128)
    spread = np.linspace(0.2, 2.2, count)  # from nearly real (stable) to far off (unstable)
    for i, p in enumerate(parent, start=1):
        for a, b in ((i, p), (p, i)):
            m[:, a, b] = -rng.uniform(0.5, 1.5, count) * np.exp(
                1j * spread * rng.uniform(-1.0, 1.0, count))
    m[:, np.arange(n), np.arange(n)] = -m.sum(axis=2)
    return graph, m


def test_tree_elimination_is_the_inverse() -> None:
    graph, m = _tree_matrices(30, 5, 1)
    tree = TreeElimination.of(graph)
    assert tree is not None and TreeElimination.of(Graph.from_edges(3, [(0, 1), (1, 2), (2, 0)])) is None
    tm = TreeMatrix.of_dense(m, tree)
    np.testing.assert_array_equal(tm.dense(tree), m)
    shift = np.array([0.7, 1.1 + 0.3j, 2.0, 0.2 - 1.0j, 5.0])
    inv = np.asarray(tree.inverse(tm, shift)).transpose(1, 0, 2)
    np.testing.assert_allclose(inv, np.linalg.inv(m + shift[:, None, None] * np.eye(30)),
                               atol=1e-9)
    x = np.random.default_rng(2).normal(size=(30, 5)) + 0j
    np.testing.assert_allclose(tree.matvec(tm, x).T, np.einsum("bij,jb->bi", m, x), atol=1e-12)
    np.testing.assert_allclose(tm.frobenius(), np.linalg.norm(m, axis=(1, 2)), rtol=1e-12)


@pytest.mark.parametrize("n", [12, AIM_MIN_NODES + 10])
def test_tree_decisions_against_eigvals(n: int) -> None:
    """Tree-structured matrices (not from a sweep): the decision on the non-zero spectrum
    is that of numpy.linalg.eigvals of M with its zero eigenvalue removed."""
    graph, m = _tree_matrices(n, 60, 5)
    tree = TreeElimination.of(graph)
    assert tree is not None
    ev = np.linalg.eigvals(m)
    rate = np.array([e[np.argsort(np.abs(e))][1:].real.min() for e in ev])
    dec = hurwitz_tree(TreeMatrix.of_dense(m, tree), tree, chunk=25)
    decided = dec != UNDECIDED
    assert decided.mean() > 0.9 and (dec == STABLE).any() and (dec == UNSTABLE).any()
    np.testing.assert_array_equal((dec == STABLE)[decided], rate[decided] > 0)


def test_kappa_critical_per_draw_in_complex_form() -> None:
    """The hexagon moving (complex form, scalar μ): each draw's κ_critical is that of the
    single-system function on the real matrix. Both solve the same crossing problem, so
    this checks the complex form's plumbing; the value itself is held against dense
    spectra in tests/test_sweep_kappa.py."""
    scen = hexagon_maneuver()
    model = build_model(scen)
    assert model.maneuver is not None
    draws = draw_sensors(scen.n, 2, 5, 0.1, 0.6, np.random.default_rng(8))
    bm = BatchModel(model)
    assert bm.complex_form
    batch = bm.kappa_critical(draws.sensors)
    for b in range(len(draws)):
        one = kappa_critical(model.graph, model.p_star, model.maneuver, draws.sensors[b])
        assert one is not None and np.isclose(batch[b], one, rtol=1e-9), (batch[b], one)


def test_square_3m_within_its_rounding_bound() -> None:
    """The 3M square of complex matrices against the square in extended precision
    (numpy.longdouble, 64-bit significand): its error stays within ``gamma_3m(N) ‖X‖_F²``
    for random matrices, for parts of very different size (where 3M's imaginary part is
    least accurate: its error scales with ``|A + B|²``) and for ``X = (1 + i) Z``."""
    rng = np.random.default_rng(12)
    n = 40
    cases = [rng.normal(size=(6, n, n)) + 1j * rng.normal(size=(6, n, n)),
             1e8 * rng.normal(size=(3, n, n)) + 1j * rng.normal(size=(3, n, n)),
             (1 + 1j) * rng.normal(size=(3, n, n))]
    for x in cases:
        re, im = square_3m(np.ascontiguousarray(x.real), np.ascontiguousarray(x.imag))
        a, b = x.real.astype(np.longdouble), x.imag.astype(np.longdouble)
        exact_re, exact_im = a @ a - b @ b, a @ b + b @ a
        err = np.sqrt(((re - exact_re) ** 2 + (im - exact_im) ** 2).sum(axis=(1, 2)))
        bound = gamma_3m(n) * np.linalg.norm(x, axis=(1, 2)) ** 2
        assert np.all(err.astype(np.float64) <= bound)
        np.testing.assert_allclose(re + 1j * im, x @ x, rtol=0,
                                   atol=float(bound.max()))


@pytest.mark.slow
def test_complex_decisions_near_the_boundary_against_eigvals() -> None:
    """Decisions on complex matrices (the powers squared by 3M) whose rightmost eigenvalue
    is within 1e-6 .. 1e-2 of the largest one's modulus from the imaginary axis, either
    side, and 200 draws of a 100-agent tree at R = 1.7 rad (half stable, many with a slow
    mode or eigenvalues near the imaginary axis): wherever the exact test decides, it
    says what numpy.linalg.eigvals says; from 1e-4 on nearly all are decided (closer, a
    random non-normal 30 × 30 matrix needs more squarings than allowed: 18 % are decided
    at 1e-6, 67 % at 1e-5, the same with the complex product before 3M)."""
    rng = np.random.default_rng(21)
    count, n = 240, 30
    g = rng.normal(size=(count, n, n)) + 1j * rng.normal(size=(count, n, n))
    ev = np.linalg.eigvals(g)
    scale = np.abs(ev).max(axis=1)
    side = rng.choice([-1.0, 1.0], count)
    decade = rng.uniform(-6.0, -2.0, count)
    delta = side * 10.0 ** decade * scale
    y = g + (delta - ev.real.min(axis=1))[:, None, None] * np.eye(n)
    rate = np.linalg.eigvals(y).real.min(axis=1)
    assert np.all(np.sign(rate) == side)  # the spectra where they were placed
    dec = hurwitz_dense(y)
    decided = dec != UNDECIDED
    np.testing.assert_array_equal((dec == STABLE)[decided], rate[decided] > 0)
    assert decided[decade >= -4].mean() > 0.9 and decided[decade >= -3].all()
    for want in (STABLE, UNSTABLE):
        assert (dec[decade < -4] == want).sum() >= 5  # decisions close to the line, both ways
    # a 100-agent tree's draws as the sweep makes them (complex, aimed shifts)
    scen = grid_tree(100, 1)
    bm = BatchModel(build_model(scen))
    assert bm.tree is not None
    draws = draw_sensors(scen.n, 2, 200, 0.1, 1.7, np.random.default_rng(5))
    tm = bm.tree_loops(draws.sensors)
    assert tm is not None
    dec = hurwitz_tree(tm, bm.tree, chunk=bm.chunk())
    ev = np.linalg.eigvals(tm.dense(bm.tree))
    rate = np.array([e[np.argsort(np.abs(e))][1:].real.min() for e in ev])
    decided = dec != UNDECIDED
    np.testing.assert_array_equal((dec == STABLE)[decided], rate[decided] > 0)
    assert decided.mean() > 0.95 and 0.2 < (dec == STABLE).mean() < 0.8
    assert np.abs(rate).min() < 1e-3  # some draws near the boundary
