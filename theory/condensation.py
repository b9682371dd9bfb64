"""One decomposition of the sensing digraph decides every closed loop ``ṗ = -A p + c``.

Agent i *hears* j when the m × m block ``A_ij`` (i ≠ j) is non-zero: dropouts, crashes,
pins, rogue leaders and silent agents all show up there (a body that hears nobody has a
zero block row). The strongly connected components (SCCs) of that digraph, in the order
of its condensation (upstream first), make A block lower-triangular, so its spectrum is
the union of the diagonal blocks' spectra, and each block is decided on its own:

- a *closed* component (it hears nobody outside) is a group's root: its block has the m
  structural zero modes ``1 ⊗ I_m`` of its own translation, which are deflated; it
  drifts at its own velocity (0 for a pinned body, the command of a constant rogue) with
  its own centred shape (:func:`~driftswarm.theory.steady.steady_state`);
- every other component's block counts whole (no zero mode is structural there);
- a component downstream of roots that all move at one velocity follows them: it
  settles at ``A_SS q = c_S − A_S,up p_up − 1 ⊗ v`` (the group's shape; with several
  roots only once their absolute places are known, e.g. from a recording);
- a component downstream of roots that move differently is *torn*: no steady shape,
  but its own block's modes still decide stability.

A single agent's block (m × m) is decided in closed form for m ≤ 2 (``λ = t/2 ±
sqrt(t²/4 − d)``); a larger block by its dense spectrum where the smallest real part
clears :data:`JORDAN_ORDER`-th root scatter (``(u ‖Y‖)^{1/k}``, the worst a Jordan block
of order k can be moved by rounding) or every eigenvalue near the axis is farther from
it than its condition number allows rounding to move it, else by the exact Hurwitz test
of :mod:`driftswarm.theory.cayley_powers`, else undecided (``stable = None`` with the
reason); blocks above the dense limit by :func:`~driftswarm.theory.stability.analyse_stability`
(certificate or verified rightmost eigenvalues). Pure numpy/scipy: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import connected_components

from driftswarm.theory.cayley_powers import STABLE, UNSTABLE, hurwitz_dense
from driftswarm.theory.stability import DENSE_LIMIT, Stability, analyse_stability, limits
from driftswarm.theory.steady import SteadyStateError, steady_state
from driftswarm.theory.system import LinearSwarm

FloatArray = NDArray[np.float64]
ComplexArray = NDArray[np.complex128]

JORDAN_ORDER = 8
"""A dense spectrum decides a block outright only where its smallest real part exceeds
``(u ‖Y‖_F)^{1/JORDAN_ORDER} ‖Y‖_F^{1 − 1/JORDAN_ORDER}`` (u the unit roundoff): rounding
moves a Jordan block of order k by about ``(u‖Y‖)^{1/k}``, so up to this order a sign
read from LAPACK is right. Nearer the axis every eigenvalue there must clear its own
condition-number bound, else the exact Hurwitz test decides. (A Jordan block of higher
order inside one strongly connected component is the case this does not cover; a
directed chain is one component per agent, each decided in closed form.)"""

EXACT_LIMIT = 600
"""Largest block (rows) given to the exact Hurwitz test when the spectrum is too near
the imaginary axis to be read."""

UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2.0

SAME_VELOCITY = 1e-9
"""Groups whose drifts differ by less than this (relative to the larger, or absolutely
below 1) move together: a component downstream of several of them is not torn."""


@dataclass(frozen=True)
class BlockSpectrum:
    """The spectrum of one diagonal block (one SCC).

    Attributes
    ----------
    agents : list of int
        Agent indices of the component, ascending.
    closed : bool
        It hears nobody outside (its m translation modes are structural and deflated).
    stable : bool or None
        Every counted eigenvalue has ``Re λ > 0`` (None: undecided, ``basis`` says why).
    eigenvalues : ndarray of complex, shape (k,)
        The counted eigenvalues, by real part.
    complete : bool
        Whether those are all of them.
    basis : str
        ``closed form``, ``full spectrum``, ``exact Hurwitz test``, ``certificate``,
        ``rightmost eigenvalues`` or ``undecided: <reason>``.
    slowest_rate : float
        ``min Re λ`` of the eigenvalues computed (1/s; ``inf`` when none counts).
    delay_margin, max_euler_step : float or None
        Seconds; None where only part of the spectrum is known and no bound holds.
    """

    agents: list[int]
    closed: bool
    stable: bool | None
    eigenvalues: ComplexArray
    complete: bool
    basis: str
    slowest_rate: float
    delay_margin: float | None
    max_euler_step: float | None


@dataclass(frozen=True)
class Group:
    """Agents that move together: one or more roots (closed components moving at one
    velocity) and the components that follow only them.

    Attributes
    ----------
    roots : list of int
        Indices of the closed components (into :attr:`Decomposition.blocks`).
    agents : list of int
        Agent indices, ascending.
    velocity : ndarray, shape (m,)
        The group's drift (units / s); NaN where a root has no steady drift (more zero
        modes than its translations).
    shape : ndarray, shape (len(agents), m) or None
        Where its agents settle relative to each other, centred; None when it has
        several roots whose absolute places are not given.
    stable : bool or None
        Every block of the group decided stable (None if one is undecided).
    """

    roots: list[int]
    agents: list[int]
    velocity: FloatArray
    shape: FloatArray | None
    stable: bool | None


@dataclass(frozen=True)
class Decomposition:
    """A closed loop split along its sensing digraph (module docstring).

    Attributes
    ----------
    blocks : list of BlockSpectrum
        The SCCs in condensation order (every block before those that hear it).
    groups : list of Group
        Ordered by their smallest agent index.
    torn : list of int
        Agent indices downstream of groups that move differently.
    anchored : list of int
        Agent indices with a zero block row and a constant ``c_i`` (pinned bodies and
        constant leaders): single-agent roots.
    """

    blocks: list[BlockSpectrum]
    groups: list[Group]
    torn: list[int]
    anchored: list[int] = field(default_factory=list)

    @property
    def stable(self) -> bool | None:
        """Every block stable; False if one is unstable; else None (one undecided)."""
        flags = [b.stable for b in self.blocks]
        if any(f is False for f in flags):
            return False
        return None if any(f is None for f in flags) else True

    @property
    def eigenvalues(self) -> ComplexArray:
        """The union of the blocks' counted eigenvalues, by real part."""
        ev = np.concatenate([b.eigenvalues for b in self.blocks] or [np.zeros(0, complex)])
        return np.asarray(ev[np.lexsort((ev.imag, ev.real))], dtype=np.complex128)

    @property
    def complete(self) -> bool:
        """Whether every block's spectrum is complete."""
        return all(b.complete for b in self.blocks)

    def basis(self, ids: list[int] | None = None) -> str:
        """How stability was decided: one block's basis, or ``per block: ...`` (an
        undecided block named by its agents: ``ids`` maps indices to scenario ids)."""
        kinds = sorted({b.basis for b in self.blocks if b.eigenvalues.size or not b.closed})
        undecided = [b for b in self.blocks if b.stable is None]
        if len(self.blocks) == 1:
            return self.blocks[0].basis
        text = "per block: " + ", ".join(kinds) if kinds else "per block: no mode"
        if undecided:
            who = [ids[i] for i in undecided[0].agents] if ids else undecided[0].agents
            text = f"undecided: the block of agents {who} ({undecided[0].basis})"
        return text

    def slowest_rate(self) -> tuple[float | None, str]:
        """``min Re λ`` over every block and its basis: ``computed`` (over the whole
        spectrum) or ``upper bound`` (over the eigenvalues computed of a partial
        spectrum: the true minimum is at most this)."""
        rates = [b.slowest_rate for b in self.blocks if math.isfinite(b.slowest_rate)]
        if not rates:
            return None, "no mode besides the groups' own translations"
        low = min(rates)
        if self.complete:
            return low, "computed: smallest real part over the whole spectrum"
        return low, ("upper bound: smallest real part over the eigenvalues computed "
                     "(nearest zero and rightmost) of a partial spectrum")

    def margins(self) -> tuple[float | None, float | None]:
        """The delay margin and largest Euler step: minima over the blocks (None if a
        block has none; 0 when unstable)."""
        delays = [b.delay_margin for b in self.blocks]
        eulers = [b.max_euler_step for b in self.blocks]
        if self.stable is False:
            return 0.0, 0.0
        d = None if any(x is None for x in delays) else min(
            [x for x in delays if x is not None], default=math.inf)
        e = None if any(x is None for x in eulers) else min(
            [x for x in eulers if x is not None], default=math.inf)
        return d, e

    def margins_basis(self) -> str:
        """The basis of :meth:`margins` (``delay_margin_basis``, ``max_euler_step_basis``)."""
        if self.stable is False:
            return "exact: 0, the system is unstable"
        if self.complete:
            return ("computed from the whole spectrum (the uniform-delay and forward-Euler "
                    "conditions per eigenvalue)")
        partial = [b for b in self.blocks if not b.complete]
        if all(b.basis == "certificate" for b in partial):
            return ("certified lower bound: the cone certificate bounds every eigenvalue's "
                    "angle and modulus")
        return "null: only part of a large spectrum is known and no certificate holds"

    def group_of(self) -> dict[int, int]:
        """Agent index → group index (torn agents are in none)."""
        return {i: g for g, grp in enumerate(self.groups) for i in grp.agents}


def hears(system: LinearSwarm) -> sp.csr_matrix:
    """The sensing digraph: ``H[i, j] = 1`` when agent i's velocity depends on agent j's
    position (block ``A_ij`` non-zero, i ≠ j), shape (n, n)."""
    a = sp.coo_matrix(system.a)
    m = system.m
    keep = a.data != 0.0
    r, c = a.row[keep] // m, a.col[keep] // m
    off = r != c
    h = sp.csr_matrix((np.ones(int(off.sum())), (r[off], c[off])), shape=(system.n, system.n))
    h.data[:] = 1.0
    return h


def _block(system: LinearSwarm, agents: list[int]) -> tuple[sp.csr_matrix, FloatArray]:
    m = system.m
    rows = (np.asarray(agents)[:, None] * m + np.arange(m)[None]).ravel()
    return sp.csr_matrix(system.a[rows][:, rows]), system.c[rows]


def closed_form_eigenvalues(block: FloatArray) -> ComplexArray:
    """The eigenvalues of one agent's m × m block (m ≤ 2) in closed form: ``a`` for m = 1,
    ``t/2 ± sqrt(t²/4 − d)`` (t the trace, d the determinant) for m = 2."""
    b = np.asarray(block, dtype=np.float64)
    if b.shape == (1, 1):
        return np.array([complex(b[0, 0])])
    t = 0.5 * (b[0, 0] + b[1, 1])
    # t² − d = ((b00 − b11)/2)² + b01 b10, without cancellation in t² − d
    disc = (0.5 * (b[0, 0] - b[1, 1])) ** 2 + b[0, 1] * b[1, 0]
    root = np.sqrt(complex(disc))
    return np.array([t - root, t + root], dtype=np.complex128)


def _sorted(ev: NDArray[Any]) -> ComplexArray:
    ev = np.asarray(ev, dtype=np.complex128)
    return np.asarray(ev[np.lexsort((ev.imag, ev.real))], dtype=np.complex128)


def _from_spectrum(agents: list[int], closed: bool, ev: ComplexArray, basis: str,
                   stable: bool | None = None) -> BlockSpectrum:
    ev = _sorted(ev)
    slowest, delay, euler = limits(ev)
    flag = bool(slowest > 0.0) if stable is None else stable
    if not flag:
        delay, euler = 0.0, 0.0
    return BlockSpectrum(agents, closed, flag, ev, True, basis, slowest, delay, euler)


def _decided(y: FloatArray, ev: ComplexArray) -> tuple[bool | None, str]:
    """The sign of the smallest real part of ``ev`` (the dense spectrum of ``y``) where it
    can be trusted (:data:`JORDAN_ORDER`), else the exact test's answer."""
    if ev.size == 0:
        return True, "full spectrum"
    norm = float(np.linalg.norm(y)) or 1.0
    u = UNIT_ROUNDOFF
    scatter = (u * norm) ** (1.0 / JORDAN_ORDER) * norm ** (1.0 - 1.0 / JORDAN_ORDER)
    low = float(ev.real.min())
    if abs(low) > scatter:
        return low > 0.0, "full spectrum"
    conditioned = _well_conditioned(y, scatter)
    if conditioned is not None:
        return conditioned, "full spectrum"
    if y.shape[0] > EXACT_LIMIT:
        return None, (f"undecided: the smallest real part {low:.3g} is within the rounding "
                      f"scatter {scatter:.2g} of a possibly defective spectrum, and the block "
                      "is too large for the exact Hurwitz test")
    dec = int(hurwitz_dense(y[None])[0])
    if dec == STABLE:
        return True, "exact Hurwitz test"
    if dec == UNSTABLE:
        return False, "exact Hurwitz test"
    return None, (f"undecided: eigenvalues within {scatter:.2g} of the imaginary axis "
                  "(the exact Hurwitz test cannot tell)")


def _well_conditioned(y: FloatArray, scatter: float) -> bool | None:
    """Stability read from the eigenvalues where each one near the axis (``|Re λ| ≤
    scatter``) is farther from it than its first-order error bound ``10 N u ‖Y‖_F κ_i``
    (κ_i the eigenvalue's condition number ``‖x_i‖ ‖y_i‖ / |y_iᴴ x_i|``, from its left and
    right eigenvectors); None where one is not (a defective or clustered eigenvalue)."""
    n = y.shape[0]
    w, vl, vr = sla.eig(y, left=True, right=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        cond = (np.linalg.norm(vl, axis=0) * np.linalg.norm(vr, axis=0)
                / np.abs(np.einsum("ij,ij->j", np.conj(vl), vr)))
    bound = 10.0 * n * UNIT_ROUNDOFF * float(np.linalg.norm(y)) * cond
    near = np.abs(w.real) <= scatter
    if not np.all(np.isfinite(bound[near])) or np.any(np.abs(w.real[near]) <= bound[near]):
        return None
    return bool(w.real.min() > 0.0)


def block_spectrum(system: LinearSwarm, agents: list[int], closed: bool,
                   anchored: bool = False, dense_limit: int = DENSE_LIMIT,
                   whole: dict[str, Any] | None = None) -> BlockSpectrum:
    """One SCC's block decided (module docstring).

    Parameters
    ----------
    system : LinearSwarm
    agents : list of int
        The component's agent indices.
    closed : bool
        It hears nobody outside.
    anchored : bool
        A single agent with a zero row (pinned or constant leader): no mode of its own.
    dense_limit : int
    whole : dict, optional
        When the component is the whole (unpinned) system: keyword arguments for
        :func:`~driftswarm.theory.stability.analyse_stability` (graph, sensors,
        kappa_is_zero, left_null), which then decides it as for any connected swarm.
    """
    m = system.m
    if anchored:
        return _from_spectrum(agents, True, np.zeros(0, np.complex128), "closed form")
    blk, c = _block(system, agents)
    size = blk.shape[0]
    if len(agents) == 1 and not closed and m <= 2:
        return _from_spectrum(agents, False, closed_form_eigenvalues(blk.toarray()),
                              "closed form")
    if closed:
        sub = system if whole is not None else LinearSwarm(a=blk, c=c, n=len(agents), m=m)
        st = analyse_stability(sub, dense_limit=dense_limit, **(whole or {}))
        if st.spectrum.complete and st.stable is not None and len(agents) > 1:
            from driftswarm.theory.stability import reduced_matrix

            y = reduced_matrix(sp.csr_matrix(sub.a), sub.n, m)[0].toarray()
            stable, basis = _decided(y, st.spectrum.eigenvalues)
            if basis != "full spectrum":
                st = _restate(st, stable, basis)
        return _of_stability(agents, True, st)
    if size <= dense_limit:
        y = blk.toarray()
        ev = np.linalg.eigvals(y)
        stable, basis = _decided(y, ev)
        return _from_spectrum(agents, False, ev, basis, stable)
    # a large open block: decided as the free block of a swarm with one pinned agent
    big = sp.block_diag([blk, sp.csr_matrix((m, m))], format="csr")
    sub = LinearSwarm(a=big, c=np.concatenate([c, np.zeros(m)]), n=len(agents) + 1, m=m,
                      pinned=(len(agents),))
    return _of_stability(agents, False, analyse_stability(sub, dense_limit=dense_limit))


def _restate(st: Stability, stable: bool | None, basis: str) -> Stability:
    from dataclasses import replace

    return replace(st, stable=stable, basis=basis,
                   delay_margin=st.delay_margin if stable else (None if stable is None else 0.0),
                   max_euler_step=st.max_euler_step if stable
                   else (None if stable is None else 0.0))


def _of_stability(agents: list[int], closed: bool, st: Stability) -> BlockSpectrum:
    return BlockSpectrum(agents, closed, st.stable, st.spectrum.eigenvalues,
                         st.spectrum.complete, st.basis, st.slowest_rate, st.delay_margin,
                         st.max_euler_step)


def decompose(system: LinearSwarm, positions: FloatArray | None = None,
              dense_limit: int = DENSE_LIMIT, whole: dict[str, Any] | None = None,
              steady: Any = None) -> Decomposition:
    """Split a closed loop along its sensing digraph and decide every block.

    Parameters
    ----------
    system : LinearSwarm
        Pinned and leader agents have zero rows in A (``c_i`` their velocity).
    positions : ndarray, shape (n, m), optional
        Where everybody is at the start (a recording's): it fixes the absolute place of
        each root (an anchored body's position; a drifting root's asymptote, from its
        left null space), so that the shape of a group with several roots is known.
    dense_limit : int
    whole : dict, optional
        Keyword arguments for :func:`~driftswarm.theory.stability.analyse_stability` when
        the system is one component (the fault-free case: certificate, left null space).
    steady : SteadyState, optional
        The whole system's steady state when it is one component (not computed again).
    """
    n, m = system.n, system.m
    h = hears(system)
    ncomp, label = connected_components(h, directed=True, connection="strong")
    members: list[list[int]] = [[] for _ in range(ncomp)]
    for i in range(n):
        members[int(label[i])].append(i)
    hc = sp.coo_matrix(h)
    up: list[set[int]] = [set() for _ in range(ncomp)]  # components each one hears
    for i, j in zip(hc.row.tolist(), hc.col.tolist(), strict=True):
        if label[i] != label[j]:
            up[int(label[i])].add(int(label[j]))
    order = _topological(up)
    zero_rows = np.asarray(abs(system.a).sum(axis=1)).ravel().reshape(n, m).sum(axis=1) == 0.0
    anchored = [i for i in range(n) if zero_rows[i]]
    blocks: dict[int, BlockSpectrum] = {}
    for comp in order:
        ag = members[comp]
        blocks[comp] = block_spectrum(
            system, ag, closed=not up[comp], anchored=len(ag) == 1 and bool(zero_rows[ag[0]]),
            dense_limit=dense_limit, whole=whole if ncomp == 1 else None)
    # each root's drift, centred shape and (with positions) absolute asymptote now
    roots = [c for c in order if not up[c]]
    vel: dict[int, FloatArray] = {}
    place: dict[int, FloatArray | None] = {}  # (len, m): the root's asymptote at the start
    p0 = None if positions is None else np.asarray(positions, dtype=np.float64)
    for r in roots:
        ag = members[r]
        if len(ag) == 1 and zero_rows[ag[0]]:
            vel[r] = np.asarray(system.c[ag[0] * m:(ag[0] + 1) * m], dtype=np.float64)
            place[r] = p0[ag] if p0 is not None else np.zeros((1, m))
            continue
        blk, c = _block(system, ag)
        try:
            ss = steady if (steady is not None and ncomp == 1) else steady_state(
                LinearSwarm(a=blk, c=c, n=len(ag), m=m))
        except SteadyStateError:  # more zero modes than its translations: no drift
            vel[r], place[r] = np.full(m, np.nan), None
            continue
        vel[r] = np.asarray(ss.velocity)
        place[r] = ss.shape + (ss.asymptote_offset(p0[ag]) if p0 is not None else 0.0)
    # which roots each component ends in
    sinks: dict[int, frozenset[int]] = {}
    for comp in order:  # the components heard come first
        sinks[comp] = frozenset([comp]) if not up[comp] else frozenset().union(
            *(sinks[d] for d in up[comp]))
    torn_comps = {c for c in order if len(sinks[c]) > 1
                  and not _same([vel[r] for r in sinks[c]])}
    # roots tied together by a common follower form one group
    parent = {r: r for r in roots}

    def find(r: int) -> int:
        while parent[r] != r:
            parent[r] = parent[parent[r]]
            r = parent[r]
        return r

    for comp in order:
        if comp not in torn_comps and len(sinks[comp]) > 1:
            first, *rest = sorted(sinks[comp])
            for r in rest:
                parent[find(r)] = find(first)
    clusters: dict[int, list[int]] = {}
    for r in roots:
        clusters.setdefault(find(r), []).append(r)
    position = {c: k for k, c in enumerate(order)}  # component -> index in blocks
    groups: list[Group] = []
    for rs in clusters.values():
        comps = [c for c in order if c not in torn_comps and sinks[c] <= set(rs)]
        agents = sorted(i for c in comps for i in members[c])
        v = vel[rs[0]]
        shape = _group_shape(system, agents, [members[r] for r in rs],
                             [place[r] if (len(rs) == 1 or p0 is not None) else None
                              for r in rs], v)
        flags = [blocks[c].stable for c in comps]
        stable = False if any(f is False for f in flags) else (
            None if any(f is None for f in flags) else True)
        groups.append(Group(sorted(position[r] for r in rs), agents, v, shape, stable))
    groups.sort(key=lambda g: g.agents[0])
    torn = sorted(i for c in torn_comps for i in members[c])
    return Decomposition([blocks[c] for c in order], groups, torn, anchored)


def _same(vs: list[FloatArray]) -> bool:
    if not all(np.all(np.isfinite(v)) for v in vs):
        return False
    ref = vs[0]
    for v in vs[1:]:
        scale = max(1.0, float(np.linalg.norm(ref)), float(np.linalg.norm(v)))
        if float(np.linalg.norm(v - ref)) > SAME_VELOCITY * scale:
            return False
    return True


def _topological(up: list[set[int]]) -> list[int]:
    """Components ordered so that every one comes after those it hears (Kahn)."""
    k = len(up)
    down: list[list[int]] = [[] for _ in range(k)]
    pending = [len(u) for u in up]
    for c, us in enumerate(up):
        for d in us:
            down[d].append(c)
    ready = [c for c in range(k) if pending[c] == 0]
    out: list[int] = []
    while ready:
        c = ready.pop()
        out.append(c)
        for d in down[c]:
            pending[d] -= 1
            if pending[d] == 0:
                ready.append(d)
    return out


def _group_shape(system: LinearSwarm, agents: list[int], root_members: list[list[int]],
                 root_places: list[FloatArray | None], v: FloatArray) -> FloatArray | None:
    """The group's settled relative places, centred: roots where they go, followers at
    ``A_FF q = c_F − A_FR p_R − 1 ⊗ v``; None when a root's place is unknown (several
    roots and no positions)."""
    if any(p is None for p in root_places):
        return None
    m = system.m
    rooted = [i for ms in root_members for i in ms]
    follow = [i for i in agents if i not in set(rooted)]
    pos = np.zeros((system.n, m))
    for ms, pl in zip(root_members, root_places, strict=True):
        assert pl is not None
        pos[ms] = pl
    if follow:
        fr = (np.asarray(follow)[:, None] * m + np.arange(m)[None]).ravel()
        rr = (np.asarray(rooted)[:, None] * m + np.arange(m)[None]).ravel()
        a = sp.csc_matrix(system.a)
        rhs = system.c[fr] - a[fr][:, rr] @ pos[rooted].reshape(-1) - np.tile(v, len(follow))
        import scipy.sparse.linalg as spla

        try:
            q = spla.splu(sp.csc_matrix(a[fr][:, fr])).solve(rhs)
        except RuntimeError:
            return None
        pos[follow] = q.reshape(-1, m)
    out = pos[agents]
    if not np.all(np.isfinite(out)):
        return None
    if len(root_members) == 1 and len(root_members[0]) > 1 and not follow:
        return out  # a root's shape from steady_state is centred already
    return out - out.mean(axis=0)
