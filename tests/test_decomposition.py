"""Segments decided by one decomposition of the sensing digraph (theory/condensation.py).

The named classes are regression tests whose true answer is derived in the docstring.
The property tests hold random fault segments (two-way cuts of leaves and inner edges,
one-way cuts, frozen and crashed agents, constant rogues, torn agents, chains; 2D and
3D) against an independent assembly of the agents' own laws: the closed loop is read off
``displacement_consensus(sense(...))`` column by column (not from
``closed_loop_from_laws``), its full dense spectrum is compared with the union of the
blocks' spectra, each group's drift with the exact velocity ``e^{−At} ṗ(0)`` at a time
where every stable mode has died out, and each group's shape with the agents' own laws
(at the predicted places every member moves at the group's velocity). The spectra are
also compared block by block (the dense spectrum of each strongly connected component's
block of the same matrix, found here with scipy) to 1e-9.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg as sla
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import connected_components

from driftswarm.schema.fault_kinds import FaultSpec
from driftswarm.schema.scenario import Scenario, load_scenario, parse_scenario
from driftswarm.theory.local import displacement_consensus, sense
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.theory.segments import Segment, SegmentPrediction, predict_segment, segment_laws
from tests.procs import ROOT

PAPER = ROOT / "scenarios" / "paper_tree9.toml"


def drop(a: int, b: int) -> FaultSpec:
    """Agent a stops hearing agent b (ids), from t = 0."""
    return FaultSpec(agent=a, kind="dropout", at=0.0, neighbour=b)


def scenario(refs: np.ndarray, edges: list[tuple[int, int]], scales: np.ndarray,
             rots: list[object], zero: bool = True) -> Scenario:
    """A scenario from reference positions (n, m), edges by index, sensors; ids 1..n."""
    n, m = refs.shape
    lines = ['name = "t"', f"dim = {m}"]
    for i in range(n):
        rot = rots[i]
        rtext = (f"{float(rot)!r}" if m == 2 else  # type: ignore[arg-type]
                 "[" + ", ".join(repr(float(x)) for x in rot) + "]")  # type: ignore[attr-defined]
        ref = "[" + ", ".join(repr(float(x)) for x in refs[i]) + "]"
        lines += ["[[agents]]", f"id = {i + 1}", f"reference = {ref}",
                  f"sensor = {{ scale = {float(scales[i])!r}, rotation = {rtext} }}"]
    lines += [f"[[edges]]\ntail = {t + 1}\nhead = {h + 1}" for t, h in edges]
    run = '[run]\ninitial_spread = 1.0\n' + ('missing_command = "zero"\n' if zero else "")
    return parse_scenario("\n".join(lines) + "\n" + run)


def own_laws(scen: Scenario, seg: Segment) -> tuple[np.ndarray, np.ndarray]:
    """``A`` (n·m, n·m) and ``c`` of ``ṗ = −A p + c``, read off the agents' own control
    laws (``sense`` then ``displacement_consensus``) one unit displacement at a time;
    pinned bodies do not move, leaders move at their command."""
    model = build_model(scen)
    laws, pinned, leaders, notes = segment_laws(model, scen, seg)
    assert not notes
    n, m = scen.n, scen.dim

    def velocity(p: np.ndarray) -> np.ndarray:
        x = p.reshape(n, m)
        out = np.zeros((n, m))
        for law in laws:
            i = law.index
            if i in pinned:
                continue
            if i in leaders:
                out[i] = leaders[i]
                continue
            nb = list(law.neighbours)
            out[i] = displacement_consensus(law, sense(law, x[i], x[nb].reshape(len(nb), m)))
        return out.reshape(-1)

    c = velocity(np.zeros(n * m))
    a = np.column_stack([-(velocity(e) - c) for e in np.eye(n * m)])
    return a, c


def components(a: np.ndarray, n: int, m: int) -> list[tuple[list[int], bool]]:
    """The strongly connected components of "i hears j" (agent indices) and whether each
    is closed (hears nobody outside)."""
    h = np.abs(a).reshape(n, m, n, m).sum(axis=(1, 3)) > 0
    np.fill_diagonal(h, False)
    k, label = connected_components(h, directed=True, connection="strong")
    hears_out = np.zeros(k, dtype=bool)
    for i, j in zip(*np.nonzero(h), strict=True):
        if label[i] != label[j]:
            hears_out[label[i]] = True
    return [([i for i in range(n) if label[i] == c], not hears_out[c]) for c in range(k)]


def closed_components(a: np.ndarray, n: int, m: int) -> int:
    """How many strongly connected components of "i hears j" hear nobody outside."""
    return sum(closed for _, closed in components(a, n, m))


def blockwise_spectrum(a: np.ndarray, n: int, m: int) -> np.ndarray:
    """The union of the dense spectra of A's diagonal blocks, one per component, less
    each closed component's m eigenvalues nearest zero (its translations)."""
    out = []
    for agents, closed in components(a, n, m):
        rows = (np.array(agents)[:, None] * m + np.arange(m)).ravel()
        ev = np.linalg.eigvals(a[np.ix_(rows, rows)])
        out.append(ev[np.argsort(np.abs(ev))][m:] if closed else ev)
    return np.concatenate(out)


def match_spectra(got: np.ndarray, want: np.ndarray) -> float:
    """Largest relative distance of the best one-to-one matching of two multisets."""
    assert len(got) == len(want)
    cost = np.abs(got[:, None] - want[None, :])
    r, c = linear_sum_assignment(cost)
    return float(np.max(cost[r, c] / np.maximum(1.0, np.abs(want[c])))) if len(r) else 0.0


def check_against_own_laws(scen: Scenario, seg: Segment, pred: SegmentPrediction,
                           tol: float = 1e-9) -> None:
    """The union of the blocks' spectra is the dense spectrum of the agents' own loop
    (less each closed component's m translations), and each group of a stable segment
    moves and settles as an exact solution does."""
    n, m = scen.n, scen.dim
    a, c = own_laws(scen, seg)
    assert pred.spectrum is not None
    k = closed_components(a, n, m)
    want = np.linalg.eigvals(a)
    got = np.concatenate([pred.spectrum.eigenvalues, np.zeros(k * m)])
    assert match_spectra(got, want) < 1e-7  # LAPACK's own error on the full A
    blocks = blockwise_spectrum(a, n, m)
    assert match_spectra(pred.spectrum.eigenvalues, blocks) < tol
    truth = [float(x) for x in blocks.real]
    if truth and min(truth) < -1e-6:
        assert pred.stable is False
    if not pred.stable:
        return
    rate = pred.spectrum.slowest_rate
    assert rate is not None and rate > 0
    assert math.isclose(rate, min(truth), rel_tol=1e-7, abs_tol=1e-9)
    t_end = 40.0 / rate
    p0 = np.random.default_rng(0).uniform(-5, 5, n * m)
    # the velocity w = ṗ obeys ẇ = −A w exactly: its value at t_end, where every stable
    # mode has decayed by e^-40, is each agent's drift (no growing positions involved)
    vel = (sla.expm(-a * t_end) @ (-(a @ p0) + c)).reshape(n, m)
    for g in pred.groups:
        idx = [scen.index_of(x) for x in g.agents]
        scale = max(1.0, float(np.abs(g.velocity).max()))
        np.testing.assert_allclose(vel[idx], np.tile(g.velocity, (len(idx), 1)),
                                   rtol=0, atol=tol * scale)
        if g.shape is not None:
            # the group's agents hear only each other: at the predicted places they all
            # move at the group's velocity, by their own laws
            rows = (np.array(idx)[:, None] * m + np.arange(m)).ravel()
            moved = (-(a[np.ix_(rows, rows)] @ g.shape.reshape(-1)) + c[rows]).reshape(-1, m)
            size = max(1.0, float(np.abs(a[np.ix_(rows, rows)]).sum(axis=1).max())
                       * float(np.abs(g.shape).max()))
            np.testing.assert_allclose(moved, np.tile(g.velocity, (len(idx), 1)), rtol=0,
                                       atol=tol * size)
            np.testing.assert_allclose(g.shape.mean(axis=0), 0.0, atol=1e-9 * size)


# --- the named classes -----------------------------------------------------------------

def test_cut_off_leaf_stays_put_and_the_rest_drift_on_their_own() -> None:
    """Class 1: a two-way dropout 1 ↔ 2 on the paper's tree. Agent 1 then hears nobody:
    ``u_1 = 0``, it stays put (a group of its own, velocity 0). Agents 2..9 hear only
    each other: a connected tree with κ = 0, so their drift is the closed form
    ``ṽ = (Σ_i D_i⁻¹)⁻¹ Σ_i D_i⁻¹ (L̄ p*)_i`` over that subtree, and every angle is below
    90°, so the cone certificate proves them stable. The segment is stable, with a
    positive delay margin, and every number is finite (it was reported unstable, delay
    margin 0, velocity [0, 0], relative positions of order 1e15)."""
    scen = load_scenario(PAPER)
    seg = Segment(0.0, 1e9, [drop(1, 2), drop(2, 1)], set())
    pred = predict_segment(build_model(scen), scen, seg)
    assert pred.stable is True and pred.split
    assert pred.spectrum is not None and (pred.spectrum.delay_margin or 0.0) > 0.0
    assert [g.agents for g in pred.groups] == [[1], [2, 3, 4, 5, 6, 7, 8, 9]]
    assert [g.roots for g in pred.groups] == [[1], [2, 3, 4, 5, 6, 7, 8, 9]]
    lone, rest = pred.groups
    assert lone.velocity.tolist() == [0.0, 0.0] and lone.stable is True
    model = build_model(scen)
    d = model.sensors[1:]
    sub = [(t - 1, h - 1) for t, h in ((e.tail, e.head) for e in scen.edges) if 1 not in (t, h)]
    lap = np.zeros((8, 8))
    for t, h in sub:
        t, h = t - 1, h - 1
        lap[t, t] += 1
        lap[h, h] += 1
        lap[t, h] -= 1
        lap[h, t] -= 1
    lp = lap @ model.p_star[1:]
    dinv = np.linalg.inv(d)
    v = np.linalg.solve(dinv.sum(axis=0), np.einsum("iab,ib->a", dinv, lp))
    np.testing.assert_allclose(rest.velocity, v, atol=1e-12)
    assert rest.shape is not None and np.abs(rest.shape).max() < 100
    check_against_own_laws(scen, seg, pred)


@pytest.mark.slow
def test_cut_off_leaf_through_the_large_system_path() -> None:
    """Class 1 above the dense limit: a path of 1,600 agents (3,200 rows) whose end leaf
    is cut off both ways. The leaf stays put; agents 2..1600 are a path with ideal
    sensors (κ = 0, ``L̄ p* = ... `` consistent with p*): drift exactly 0, shape p*
    centred, stable (a path Laplacian's non-zero eigenvalues ``2 − 2 cos(kπ/1599)`` are
    positive)."""
    n = 1600
    refs = np.column_stack([10.0 * np.arange(n), np.zeros(n)])
    scen = scenario(refs, [(i, i + 1) for i in range(n - 1)], np.ones(n), [0.0] * n)
    seg = Segment(0.0, 1e9, [drop(1, 2), drop(2, 1)], set())
    pred = predict_segment(build_model(scen), scen, seg)
    assert pred.stable is True
    lone, rest = pred.groups
    assert lone.agents == [1] and rest.agents == list(range(2, n + 1))
    np.testing.assert_allclose(rest.velocity, [0.0, 0.0], atol=1e-9)
    assert rest.shape is not None
    np.testing.assert_allclose(rest.shape, refs[1:] - refs[1:].mean(axis=0), atol=1e-6)
    assert pred.spectrum is not None and pred.spectrum.slowest_rate is not None
    lam2 = 2.0 - 2.0 * math.cos(math.pi / (n - 1))
    assert math.isclose(pred.spectrum.slowest_rate, lam2, rel_tol=1e-6)


@pytest.mark.parametrize("angle, stable", [(1.8, False), (0.3, True)])
def test_torn_agent_decides_stability_with_its_own_modes(angle: float, stable: bool) -> None:
    """Class 2: a path 1-2-3-4-5 where agents 2 and 4 stop hearing 3 (one way). {1, 2}
    and {4, 5} are closed groups; agent 3 hears both and neither hears it: torn.
    Agent 2 has scale a = 1.5, so {1, 2} drifts at the two-agent rate
    ``(a−1)/(a+1) z*_12`` (eq. dynsf2 with agent 2's z*_21 = −z*_12: agent 2 is the
    distorted one) while {4, 5} (ideal) stays still: they move differently, so 3 has no
    steady motion. Its own block is ``A_33 = (ω_32 + ω_34) D_3 = 2 R(θ)``, eigenvalues
    ``2 (cos θ ± i sin θ)``: at θ = 1.8 rad the real part ``2 cos 1.8 = −0.454`` makes the
    segment unstable (it was reported stable); at θ = 0.3 it is stable and its slowest
    rate is ``min(2 cos 0.3, the groups' own)``."""
    refs = np.column_stack([10.0 * np.arange(5), np.zeros(5)])
    scales = np.array([1.0, 1.5, 1.0, 1.0, 1.0])
    scen = scenario(refs, [(i, i + 1) for i in range(4)], scales, [0.0, 0.0, angle, 0.0, 0.0])
    seg = Segment(0.0, 1e9, [drop(2, 3), drop(4, 3)], set())
    pred = predict_segment(build_model(scen), scen, seg)
    assert pred.torn == [3] and pred.stable is stable
    assert [g.agents for g in pred.groups] == [[1, 2], [4, 5]]
    assert [g.roots for g in pred.groups] == [[1, 2], [4, 5]]
    a = 1.5
    np.testing.assert_allclose(pred.groups[0].velocity, (a - 1) / (a + 1) * np.array([-10.0, 0.0]),
                               atol=1e-12)
    np.testing.assert_allclose(pred.groups[1].velocity, [0.0, 0.0], atol=1e-12)
    ev = pred.spectrum.eigenvalues if pred.spectrum else np.zeros(0)
    own = 2.0 * np.exp(1j * np.array([-angle, angle]))
    assert min(np.abs(ev - own[0]).min(), 1.0) < 1e-12 and np.abs(ev - own[1]).min() < 1e-12
    assert pred.to_json()["torn"] == [3] and "velocity" not in pred.to_json()
    if not stable:
        assert pred.spectrum is not None and pred.spectrum.delay_margin == 0.0
    check_against_own_laws(scen, seg, pred)


@pytest.mark.parametrize("dim", [2, 3])
def test_directed_chain_has_the_closed_form_slowest_rate(dim: int) -> None:
    """Class 3: 30 agents in a line, each hearing only the one before it (agent i drops
    i+1), every sensor misaligned by 1.35 rad (3D: about the z axis). Agent 1 hears
    nobody and stays put; the matrix is block-triangular and each agent i ≥ 2 has the
    block ``ω D_i = R(1.35)``, eigenvalues ``e^{±1.35 i}`` (3D: also 1, about the axis)
    repeated 29 times: a defective spectrum that LAPACK scatters (the whole A reported
    unstable). The slowest rate is ``cos 1.35 ≈ 0.2190`` at any length, and the chain
    settles at ``p_i − p_{i−1} = D_i⁻¹ z*_{i,i−1}``."""
    n = 30
    refs = np.zeros((n, dim))
    refs[:, 0] = 10.0 * np.arange(n)
    refs[:, 1] = 3.0 * np.sin(np.arange(n))
    rots: list[object] = [1.35] * n if dim == 2 else [np.array([0.0, 0.0, 1.35])] * n
    scen = scenario(refs, [(i, i + 1) for i in range(n - 1)], np.ones(n), rots)
    seg = Segment(0.0, 1e9, [drop(i, i + 1) for i in range(1, n)], set())
    pred = predict_segment(build_model(scen), scen, seg)
    assert pred.stable is True and not pred.split
    assert pred.groups[0].roots == [1] and pred.groups[0].agents == list(range(1, n + 1))
    assert pred.spectrum is not None and pred.spectrum.slowest_rate is not None
    want = math.cos(1.35)  # 3D: the axis mode (1) is slower than none of these
    assert abs(pred.spectrum.slowest_rate - want) < 1e-12
    assert pred.velocity is not None and np.abs(pred.velocity).max() == 0.0
    d = build_model(scen).sensors
    steps = np.array([np.linalg.solve(d[i], refs[i] - refs[i - 1]) for i in range(1, n)])
    p = np.vstack([np.zeros(dim), np.cumsum(steps, axis=0)])
    assert pred.shape is not None
    np.testing.assert_allclose(pred.shape, p - p.mean(axis=0), atol=1e-9)


def test_two_agents_with_a_maneuver_say_why_kappa_bound_is_null() -> None:
    """Class 5: two ideal agents with a maneuver. ``μ_12 = w z*ᵀ/|z*|²`` and
    ``μ_21 = −w z*ᵀ/|z*|²`` make ``B̄ᵀM̂ = μ_12 + μ_21 = 0``: Proposition 1 holds for every
    κ, so there is no finite bound (null), and a note says so; the reduced loop
    ``Y(s) = 2 I`` never moves, so κ_critical is null (never), with a note too."""
    text = (ROOT / "scenarios" / "two_agent_scale.toml").read_text()
    text = text.replace("sensor = { scale = 1.2 }", "")
    text = text.replace("[run]", "[maneuver]\nvelocity = [1.0, 0.0]\nkappa = 0.1\n\n[run]")
    out = predict(parse_scenario(text)).to_json()
    assert out["kappa_bound"] is None and "every kappa" in out["kappa_bound_note"]
    assert out["kappa_critical"] is None and out["kappa_critical_note"]
    assert out["kappa_critical_basis"].startswith("exact")


# --- random fault segments against the agents' own laws -------------------------------

def random_case(rng: np.random.Generator) -> tuple[Scenario, Segment]:
    """A random connected graph of 3..7 agents in 2D or 3D, random sensors (angles up
    to 2 rad), and a random set of faults from every class."""
    n = int(rng.integers(3, 8))
    m = int(rng.choice([2, 3]))
    edges = [(int(rng.integers(0, i)), i) for i in range(1, n)]
    for _ in range(int(rng.integers(0, 3))):
        t, h = (int(x) for x in rng.choice(n, 2, replace=False))
        if (t, h) not in edges and (h, t) not in edges:
            edges.append((t, h))
    refs = rng.uniform(-10, 10, (n, m))
    scales = rng.uniform(0.6, 1.4, n)
    if m == 2:
        rots: list[object] = list(rng.uniform(-2.0, 2.0, n))
    else:
        axes = rng.normal(size=(n, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        rots = list(axes * rng.uniform(0, 2.0, n)[:, None])
    scen = scenario(refs, edges, scales, rots)
    faults: list[FaultSpec] = []
    dead: set[int] = set()
    kind = rng.choice(["leaf", "inner", "oneway", "silent", "rogue", "torn", "chain", "mix"])
    ids = scen.ids
    pick = list(rng.permutation(len(edges)))
    if kind in ("leaf", "inner", "mix"):
        t, h = edges[pick[0]]
        faults += [drop(ids[t], ids[h]), drop(ids[h], ids[t])]
    if kind == "torn":  # every neighbour of an inner agent stops hearing it
        deg = np.bincount(np.array(edges).ravel(), minlength=n)
        x = int(rng.choice(np.flatnonzero(deg >= 2))) if (deg >= 2).any() else 0
        faults += [drop(ids[b if a == x else a], ids[x]) for a, b in edges if x in (a, b)]
    if kind in ("oneway", "mix"):
        for k in pick[: int(rng.integers(1, len(edges) + 1))]:
            t, h = edges[k]
            a, b = (t, h) if rng.random() < 0.5 else (h, t)
            faults.append(drop(ids[a], ids[b]))
    if kind in ("silent", "mix"):
        who = ids[int(rng.integers(0, n))]
        if rng.random() < 0.5:
            dead.add(who)
        else:
            faults.append(FaultSpec(agent=who, kind="freeze", at=0.0))
    if kind == "rogue":
        who = ids[int(rng.integers(0, n))]
        faults.append(FaultSpec(agent=who, kind="rogue", at=0.0, mode="constant",
                                value=rng.uniform(-1, 1, m)))
    if kind == "chain":
        for t, h in edges:
            faults.append(drop(ids[min(t, h)], ids[max(t, h)]))
    seen: set[tuple[int, int | None]] = set()
    unique = []
    for f in faults:
        if f.kind == "dropout" and (f.agent, f.neighbour) in seen:
            continue
        seen.add((f.agent, f.neighbour))
        unique.append(f)
    return scen, Segment(0.0, 1e9, unique, dead)


def _random_segments(count: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    for _ in range(count):
        scen, seg = random_case(rng)
        pred = predict_segment(build_model(scen), scen, seg)
        assert pred.predicted, pred.notes
        check_against_own_laws(scen, seg, pred)


def test_random_fault_segments_agree_with_the_agents_own_laws() -> None:
    """A few random segments of every class (the fast tier's share)."""
    _random_segments(25, 19)


@pytest.mark.slow
def test_many_random_fault_segments_agree_with_the_agents_own_laws() -> None:
    """240 random segments of every class, 2D and 3D."""
    _random_segments(240, 2019)


@pytest.mark.parametrize("a", [0.02, 0.005, -0.005])
def test_a_defective_block_is_never_read_off_scattered_eigenvalues(a: float) -> None:
    """A block with one Jordan block of order 8 for the pair ``a ± i`` (2 × 2 rotation
    blocks coupled by −I below the diagonal, hidden by an orthogonal similarity): its
    true slowest rate is ``a``, but rounding scatters the eigenvalues by about
    ``u^{1/8} ≈ 0.01``, so LAPACK's smallest real part can have the wrong sign (a =
    0.005). The block is decided unstable only when it is (a < 0, by the exact test) and
    is otherwise stable or undecided, never unstable."""
    from driftswarm.theory.condensation import _decided

    k = 8
    y = np.zeros((2 * k, 2 * k))
    for i in range(k):
        y[2 * i:2 * i + 2, 2 * i:2 * i + 2] = [[a, -1.0], [1.0, a]]
        if i:
            y[2 * i:2 * i + 2, 2 * i - 2:2 * i] = -np.eye(2)
    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(2 * k, 2 * k)))
    z = q @ y @ q.T
    stable, basis = _decided(z, np.linalg.eigvals(z))
    if a < 0:
        assert stable is False and basis == "exact Hurwitz test"
    else:
        assert stable is not False, basis
        assert stable is True or basis.startswith("undecided")
