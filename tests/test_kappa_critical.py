"""κ_critical without a grid (theory/crossing.py) against brute force.

For random maneuver systems (2D and 3D, trees and cycles, distorted sensors) the loop at
gain s is assembled from the agents' own laws (``closed_loop_from_laws`` with every
``κμ_ij`` rescaled to ``s·sign(κ)·μ_ij``; the loop is affine in s, so two assemblies give
all of them) and its dense spectrum scanned on a geometric grid 100× finer than the
grid ``predict`` used (ratio 1.12^(1/100)) over [10⁻³, 10⁴]·|κ| up to κ_critical. Every
grid point below κ_critical must be stable (so κ_critical lies below every unstable one),
and, where it is finite, an eigenvalue of the loop must sit on the imaginary axis there.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from driftswarm.schema.scenario import ManeuverSpec, Scenario, parse_scenario
from driftswarm.theory.crossing import BASIS_EXACT, BASIS_NONE, bialternate
from driftswarm.theory.local import closed_loop_from_laws, local_laws
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.theory.stability import kappa_critical_with_basis


def random_maneuver(rng: np.random.Generator) -> Scenario:
    """A scenario of :func:`random_maneuver_text`."""
    return parse_scenario(random_maneuver_text(rng))


def random_maneuver_text(rng: np.random.Generator) -> str:
    """3..6 agents, 2D or 3D, a tree or a graph with a cycle, sensors misaligned up to
    1.2 rad, a maneuver with a random v* and κ."""
    n = int(rng.integers(3, 7))
    m = int(rng.choice([2, 3]))
    edges = [(int(rng.integers(0, i)), i) for i in range(1, n)]
    if rng.random() < 0.5 and n > 3:
        t, h = (int(x) for x in rng.choice(n, 2, replace=False))
        if (t, h) not in edges and (h, t) not in edges:
            edges.append((t, h))
    lines = ['name = "k"', f"dim = {m}"]
    for i in range(n):
        ref = "[" + ", ".join(repr(float(x)) for x in rng.uniform(-10, 10, m)) + "]"
        if m == 2:
            rot = repr(float(rng.uniform(-1.2, 1.2)))
        else:
            ax = rng.normal(size=3)
            rot = "[" + ", ".join(repr(float(x)) for x in ax / np.linalg.norm(ax)
                                  * rng.uniform(0, 1.2)) + "]"
        lines += ["[[agents]]", f"id = {i + 1}", f"reference = {ref}",
                  f"sensor = {{ scale = {float(rng.uniform(0.7, 1.3))!r}, rotation = {rot} }}"]
    lines += [f"[[edges]]\ntail = {t + 1}\nhead = {h + 1}" for t, h in edges]
    v = "[" + ", ".join(repr(float(x)) for x in rng.uniform(-1, 1, m)) + "]"
    kappa = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 2.0))
    lines += ["[maneuver]", f"velocity = {v}", f"kappa = {kappa!r}"]
    return "\n".join(lines) + "\n[run]\ninitial_spread = 1.0\n"


def loops(scen: Scenario) -> tuple[np.ndarray, np.ndarray, float]:
    """``A(0)`` and ``A(|κ|)`` from the agents' own laws, and |κ|: ``A(s) = A(0) +
    (s / |κ|) (A(|κ|) − A(0))``."""
    model = build_model(scen)
    laws = local_laws(model, scen.ids)
    still = [replace(law, kappa_mu=np.zeros_like(law.kappa_mu)) for law in laws]
    a0 = closed_loop_from_laws(still, scen.n, scen.dim).a.toarray()
    a1 = closed_loop_from_laws(laws, scen.n, scen.dim).a.toarray()
    assert scen.maneuver is not None
    return a0, a1, abs(scen.maneuver.kappa)


def deflate(a: np.ndarray, m: int) -> np.ndarray:
    """``A_FF − (1 ⊗ I_m) A_0F`` (agent 0 as reference) of a loop with ``A (1 ⊗ I_m) = 0``
    (shape (..., nm, nm)): in the coordinates ``p_i − p_0`` the translations are gone, and
    what is left has exactly A's other eigenvalues."""
    k = a.shape[-1] // m - 1
    return np.asarray(a[..., m:, m:] - np.tile(a[..., :m, m:], (k, 1)))


def brute_rates(scen: Scenario, grid: np.ndarray) -> np.ndarray:
    """``min Re λ`` of the non-zero eigenvalues of the agents' loop at each gain (the
    dense spectrum of the loop without its m translations, :func:`deflate`)."""
    a0, a1, k0 = loops(scen)
    m = scen.dim
    ones = np.tile(np.eye(m), (scen.n, 1))
    assert np.abs(a0 @ ones).max() < 1e-12 and np.abs(a1 @ ones).max() < 1e-12
    y0, y1 = deflate(a0, m), deflate(a1, m)
    out = np.empty(len(grid))
    for lo in range(0, len(grid), 2000):
        s = grid[lo:lo + 2000]
        stack = y0[None] + (s / k0)[:, None, None] * (y1 - y0)[None]
        out[lo:lo + 2000] = np.linalg.eigvals(stack).real.min(axis=1)
    return out


def check(scen: Scenario) -> tuple[float | None, str]:
    model = build_model(scen)
    assert model.maneuver is not None
    kc, basis = kappa_critical_with_basis(model.graph, model.p_star, model.maneuver,
                                          model.sensors)
    assert kc is not None and (basis == BASIS_EXACT or basis.startswith(BASIS_NONE)), basis
    k0 = abs(model.maneuver.kappa)
    ratio = 1.12 ** (1.0 / 100.0)
    grid = k0 * np.exp(np.arange(math.log(1e-3), math.log(1e4), math.log(ratio)))
    # the gains above κ_critical decide nothing below: the first unstable one is either
    # below κ_critical (found here) or above it (nothing to assert)
    grid = grid[grid <= kc * (1 + 1e-9)]
    rates = brute_rates(scen, grid)
    bad = np.flatnonzero(rates <= 0.0)
    if len(bad):
        assert kc <= grid[bad[0]] * (1 + 1e-9), (kc, grid[bad[0]])
    below = grid < kc * (1 - 1e-7)
    # every grid gain below κ_critical is stable (no window was stepped over)
    assert np.all(rates[below] > -1e-9), (kc, grid[below][rates[below] <= 0][:3])
    if math.isfinite(kc) and kc > 0:
        a0, a1, _ = loops(scen)
        ev = np.linalg.eigvals(a0 + kc / k0 * (a1 - a0))
        ev = ev[np.argsort(np.abs(ev))][scen.dim:]
        scale = float(np.abs(ev).max())
        assert float(np.abs(ev.real).min()) <= 1e-6 * scale
    return kc, basis


def test_bialternate_product_has_the_pair_sums() -> None:
    """``2A ⊙ I`` has the eigenvalues ``λ_i + λ_j`` (i < j) of A (dense spectra)."""
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    lam = np.linalg.eigvals(a)
    want = np.array([lam[i] + lam[j] for i in range(6) for j in range(i)])
    got = np.linalg.eigvals(bialternate(a))
    cost = np.abs(got[:, None] - want[None, :])
    rows, cols = linear_sum_assignment(cost)
    assert len(rows) == 15 and float(cost[rows, cols].max()) < 1e-10


WINDOW = """name = "window"
dim = 2
[[agents]]
id = 1
reference = [7.193074374558286, 1.3919322817570734]
sensor = { scale = 1.1368007132443867, rotation = -0.25742488769640226 }
[[agents]]
id = 2
reference = [7.450420479971434, 4.383226710706145]
sensor = { scale = 0.7795513116485853, rotation = 0.24361582234956103 }
[[agents]]
id = 3
reference = [-8.710302475969202, -2.899410689517648]
sensor = { scale = 1.2718205191497143, rotation = 0.7954248102998447 }
[[agents]]
id = 4
reference = [1.2866581784331217, -6.279382863030278]
sensor = { scale = 1.1384303517352818, rotation = 0.41253582797740385 }
[[agents]]
id = 5
reference = [-2.603131989092226, -5.102884268880262]
sensor = { scale = 1.1049483377357352, rotation = -1.0522339010105333 }
[[agents]]
id = 6
reference = [-2.456544901653124, 4.212928960499125]
sensor = { scale = 0.9219123074227756, rotation = -0.21063679426741078 }
[[edges]]
tail = 1
head = 2
[[edges]]
tail = 2
head = 3
[[edges]]
tail = 2
head = 4
[[edges]]
tail = 2
head = 5
[[edges]]
tail = 4
head = 6
[maneuver]
velocity = [-0.8250872857721772, 0.9221781471004458]
kappa = 0.3348392104989438
[run]
initial_spread = 1.0
"""


def test_a_window_narrower_than_the_old_grid_step_is_found() -> None:
    """Class 4: this 6-agent tree (found by a random search) is unstable for gains in
    about [3.0725, 3.3415] (ratio 1.088, narrower than the factor 1.12 of the old
    geometric scan, which stepped over it and reported 3.4287, where a second crossing
    is). The dense spectrum of the agents' own loop at 3.2 has an eigenvalue left of
    the axis, and predict, run with v* scaled to that gain, says unstable."""
    scen = parse_scenario(WINDOW)
    kc, _ = check(scen)
    assert kc is not None and 3.072 < kc < 3.0728
    assert brute_rates(scen, np.array([3.2]))[0] < 0
    assert scen.maneuver is not None
    f = 3.2 / abs(scen.maneuver.kappa)
    moved = replace(scen, maneuver=ManeuverSpec(scen.maneuver.velocity * f, scen.maneuver.kappa))
    assert predict(moved).stable is False


def test_kappa_critical_against_a_scan_100_times_finer() -> None:
    """A few random maneuver systems (the fast tier's share)."""
    rng = np.random.default_rng(11)
    check(random_maneuver(rng))


@pytest.mark.slow
def test_kappa_critical_against_a_scan_100_times_finer_many() -> None:
    """60 random maneuver systems, 2D and 3D."""
    rng = np.random.default_rng(1911)
    finite = 0
    for _ in range(60):
        kc, _ = check(random_maneuver(rng))
        finite += kc is not None and math.isfinite(kc)
    assert finite >= 10


def test_predict_never_claims_kappa_critical_above_an_unstable_kappa() -> None:
    """Scaling v* by f runs the loop at gain f·|κ| (μ scaled by f). Wherever predict says
    that loop is unstable, the original's κ_critical is at most f·|κ|, and wherever it
    says stable, at least (the issue's case: unstable at 94 |κ| with 110.3 reported)."""
    rng = np.random.default_rng(5)
    seen = 0
    for _ in range(3):
        scen = random_maneuver(rng)
        pred = predict(scen)
        assert pred.maneuver is not None
        kc = pred.maneuver.kappa_critical
        if kc is None:
            continue
        assert scen.maneuver is not None
        k0 = abs(scen.maneuver.kappa)
        for f in np.geomspace(0.05, 3.0, 9) * kc / k0:
            moved = replace(scen, maneuver=ManeuverSpec(scen.maneuver.velocity * f,
                                                        scen.maneuver.kappa))
            st = predict(moved).stable
            if st is False:
                assert kc <= f * k0 * (1 + 1e-9)
            elif st is True:
                assert kc >= f * k0 * (1 - 1e-9)
            seen += 1
    assert seen >= 5


def test_certified_scan_is_a_lower_bound_close_to_the_exact_crossing(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With the bialternate pencil switched off, the Lyapunov-certified scan proves
    stability on (0, κ] for a κ below the exact crossing and within 2 % of it."""
    import driftswarm.theory.crossing as crossing

    rng = np.random.default_rng(11)
    cases = [random_maneuver(rng) for _ in range(3)][1:]  # the first never crosses
    exact = []
    for scen in cases:
        model = build_model(scen)
        assert model.maneuver is not None
        exact.append(kappa_critical_with_basis(model.graph, model.p_star, model.maneuver,
                                               model.sensors)[0])
    monkeypatch.setattr(crossing, "BIALTERNATE_LIMIT", 0)
    for scen, ex in zip(cases, exact, strict=True):
        model = build_model(scen)
        assert model.maneuver is not None and ex is not None
        low, basis = kappa_critical_with_basis(model.graph, model.p_star, model.maneuver,
                                               model.sensors)
        assert low is not None and basis.startswith("certified lower bound")
        assert low <= ex
        if math.isfinite(ex):
            assert low >= 0.98 * ex
