"""Monte-Carlo robustness: a formation's drift, shape and stability under random sensors.

Each draw replaces every agent's sensor ``D_i = a_i R_i``: the scale ``a_i`` is uniform in
``[1 − S, 1 + S]`` and the misalignment ``r_i`` uniform in ``[−R, R]`` radians (in 3D, the
angle about an axis drawn uniformly on the sphere). For a batch of draws the closed
loops ``A_b = D_x,b L̄ − κ Λ̂_D,b`` (blocks ``μ_ij D_i``, the agents' own law) are stacked
as dense arrays and solved together.

In 2D, ``D_i = a_i R(r_i)`` acts on ``x + jy`` as multiplication by ``d_i = a_i e^{j r_i}``,
and so does a scalar motion parameter ``μ_ij I``; when every μ block is of the form
``[[α, −β], [β, α]]`` (no maneuver, or scalar μ everywhere), the real (2n × 2n) closed
loop is the realification of the complex n × n matrix ``A_c = diag(d) L − κ Λ̂_c`` (entries
``d_i L_ij`` and ``μ_ij d_i``), whose real spectrum is ``spec(A_c) ∪ conj(spec(A_c))``:
the same real parts, from a matrix of half the size. Otherwise (3D, 1D, matrix μ) the
real matrix of shape (B, n·m, n·m) is used.

- stability: with κ = 0 a draw whose angles are all below 90° is stable by the cone
  certificate, without computation. Otherwise the non-zero spectrum is that of
  ``Y = A_FF − (1 ⊗ I) A_0F`` (agent 0 grounded), decided exactly by
  :mod:`driftswarm.theory.cayley_powers` (Cayley transform and repeated squaring, every
  rounding error bounded; for a tree, ``(A + σI)⁻¹`` by elimination leaves first); the
  few draws it leaves undecided (eigenvalues within about 1e-6 of the imaginary axis
  in Cayley terms, or a failed residual check) are decided by the dense spectrum
  (``numpy.linalg.eigvals``), as every draw was before;
- drift and shape: one agent grounded, ``W_F = −A_FF⁻ᵀ A_PFᵀ`` spans the left null space,
  ``ṽ = (Wᵀ(1 ⊗ I))⁻¹ Wᵀ c`` and ``A_FF p̃_F = (c − 1 ⊗ ṽ)_F``; the shape error is
  ``max_k |z̃_k − z*_k|`` (without a maneuver in closed form instead);
- with a maneuver, κ_critical of each draw by ``predict``'s method,
  :func:`driftswarm.theory.crossing.first_crossing` on the draw's deflated real matrices
  ``Y_B`` and ``sign(κ) Y_Λ`` (exact: no window of instability is stepped over), while
  the bialternate order N(N − 1)/2 is at most :data:`SWEEP_BIALTERNATE_LIMIT`. Above
  it, a certified bracket per draw: a geometric scan of ``s`` over ``[10⁻³, 10⁴]·|κ|``
  (factor 1.31) and bisection to 1e-3, batched over the draws and each point decided as
  above, gives a gain at which the draw is unstable (a proven upper bound), and
  Lyapunov steps (:func:`~driftswarm.theory.crossing.certified_reach`) prove
  ``(0, lower]`` stable (:func:`kappa_critical_basis`).

Pure numpy: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.theory.cayley_powers import STABLE, UNSTABLE, hurwitz_dense
from driftswarm.theory.crossing import certified_reach, first_crossing
from driftswarm.theory.model import Model
from driftswarm.theory.tree_elimination import TreeElimination, TreeMatrix, hurwitz_tree

FloatArray = NDArray[np.float64]
Field = NDArray[np.inexact[Any]]

DENSE_LIMIT = 600
"""Largest n·m evaluated by the batched dense path."""

CHUNK_ENTRIES = 1_000_000
"""Draws are evaluated in chunks whose matrices hold at most this many entries each."""

SMALL_BISECTION = 6
"""κ_critical's bisection steps decide reduced matrices of at most this many rows by the
dense spectrum: within 1e-3 of the boundary LAPACK is then faster than the squarings
(15 µs against 17 µs for 6 × 6 real matrices; from 8 rows on the exact test is faster)."""

SWEEP_BIALTERNATE_LIMIT = 300
"""Largest order N(N − 1)/2 (N = (n − 1)m) of the bialternate pencil solved per draw for
an exact κ_critical (N ≤ 25: 13 agents in 2D, 9 in 3D); above it a certified bracket."""

SWEEP_CERTIFIED_STEPS = 200
"""Most Lyapunov steps per draw of the certified bracket (N ≤ 38; fewer above,
:data:`SWEEP_CERTIFIED_WORK`)."""

SWEEP_CERTIFIED_WORK = 200 * 38 ** 3
"""The certified bracket takes at most ``SWEEP_CERTIFIED_WORK / N³`` Lyapunov steps per
draw (each costs O(N³)), and at least 4."""

BASIS_CERTIFICATE = 0
"""``DrawResults.basis``: stable by the cone certificate (κ = 0, every angle < 90°)."""
BASIS_CAYLEY = 1
"""``DrawResults.basis``: decided by :mod:`driftswarm.theory.cayley_powers`."""
BASIS_SPECTRUM = 2
"""``DrawResults.basis``: decided by the dense spectrum of Y."""


@dataclass(frozen=True)
class Draws:
    """Random sensors for a batch of draws.

    Attributes
    ----------
    scales : ndarray, shape (B, n)
        ``a_i``.
    angles : ndarray, shape (B, n)
        Misalignment angles (radians, ≥ 0 in 3D; signed in 2D).
    rotations : ndarray, shape (B, n, m, m)
        ``R_i``.
    params : ndarray, shape (B, n) or (B, n, 3)
        The misalignments as a scenario file writes them: angles in 1D/2D, rotation
        vectors (axis × angle) in 3D.
    """

    scales: FloatArray
    angles: FloatArray
    rotations: FloatArray
    params: FloatArray

    @property
    def sensors(self) -> FloatArray:
        """``D_i = a_i R_i``, shape (B, n, m, m)."""
        return np.asarray(self.scales[:, :, None, None] * self.rotations)

    def __len__(self) -> int:
        return len(self.scales)

    def __getitem__(self, idx: slice | NDArray[np.int64]) -> Draws:
        return Draws(self.scales[idx], self.angles[idx], self.rotations[idx], self.params[idx])


def draw_sensors(n: int, m: int, count: int, scale_spread: float, rotation_spread: float,
                 rng: np.random.Generator) -> Draws:
    """``count`` draws of every agent's sensor (module docstring).

    Parameters
    ----------
    n, m : int
        Agents and dimension (1, 2 or 3).
    count : int
    scale_spread : float
        S in [0, 1): ``a_i ~ U[1 − S, 1 + S]``.
    rotation_spread : float
        R ≥ 0 (radians): ``r_i ~ U[−R, R]``.
    rng : numpy.random.Generator
        The same seed gives the same draws.
    """
    scales = rng.uniform(1.0 - scale_spread, 1.0 + scale_spread, (count, n))
    angles = rng.uniform(-rotation_spread, rotation_spread, (count, n))
    if m == 1:
        zero = np.zeros((count, n))
        return Draws(scales, zero, np.ones((count, n, 1, 1)), zero)
    if m == 2:
        c, s = np.cos(angles), np.sin(angles)
        rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
        return Draws(scales, angles, rot, angles)
    if m != 3:
        raise ValueError("random sensors are drawn in 1D, 2D and 3D only")
    axis = rng.normal(size=(count, n, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    k = np.zeros((count, n, 3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    th = angles[..., None, None]
    rot = np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)
    return Draws(scales, np.abs(angles), rot, axis * angles[..., None])


@dataclass(frozen=True)
class DrawResults:
    """What each draw does.

    Attributes
    ----------
    stable : ndarray of bool, shape (B,)
    speed : ndarray, shape (B,)
        ``|ṽ|`` (units / s); NaN where unstable.
    shape_error : ndarray, shape (B,)
        ``max_k |z̃_k − z*_k|`` (units); NaN where unstable.
    velocity : ndarray, shape (B, m)
        ṽ (NaN where unstable).
    kappa_critical : ndarray, shape (B,) or None
        With a maneuver (``|κ|`` units): exact, or a certified lower bound
        (:func:`kappa_critical_basis`); ``0``: unstable already as s → 0; ``inf``: no
        crossing found (exact up to the largest κ the pencils' rounding resolves,
        :data:`~driftswarm.theory.crossing.RESOLVABLE`; certified for every κ where the
        Lyapunov steps end unbounded).
    basis : ndarray of int8, shape (B,) or None
        How each draw's stability was decided (:data:`BASIS_CERTIFICATE`,
        :data:`BASIS_CAYLEY`, :data:`BASIS_SPECTRUM`).
    kappa_critical_upper : ndarray, shape (B,) or None
        A proven upper bound on each draw's κ_critical (equal to ``kappa_critical``
        where that is exact; ``inf`` where no instability was found).
    """

    stable: NDArray[np.bool_]
    speed: FloatArray
    shape_error: FloatArray
    velocity: FloatArray
    kappa_critical: FloatArray | None
    basis: NDArray[np.int8] | None = None
    kappa_critical_upper: FloatArray | None = None


def _complex_blocks(blocks: FloatArray) -> NDArray[np.complex128] | None:
    """``α + jβ`` for 2 × 2 blocks that are exactly ``[[α, −β], [β, α]]`` (shape (k, 2, 2)),
    i.e. that commute with the rotation by 90°; None if any block is not of that form."""
    a, b = blocks[:, 0, 0], blocks[:, 1, 0]
    if not (np.array_equal(blocks[:, 1, 1], a) and np.array_equal(blocks[:, 0, 1], -b)):
        return None
    return np.asarray(a + 1j * b)


class BatchModel:
    """A model's fixed matrices, ready to be combined with a batch of sensors.

    Parameters
    ----------
    model : Model

    Attributes
    ----------
    complex_form : bool
        Whether the draws are solved as complex n × n matrices (module docstring): 2D and
        every μ block complex-linear.
    tree : TreeElimination or None
        For a tree in complex form: ``(A + σI)⁻¹`` by elimination instead of densely.
    """

    def __init__(self, model: Model) -> None:
        g, p = model.graph, model.p_star
        self.n, self.m = p.shape
        if self.n * self.m > DENSE_LIMIT:
            raise ValueError(f"batched sweeps go up to n·m = {DENSE_LIMIT}")
        self.graph, self.p_star, self.maneuver = g, p, model.maneuver
        self.lap = g.laplacian().toarray()
        self.c = (np.kron(self.lap, np.eye(self.m)) @ p.reshape(-1))
        self.zstar = p[g.tails] - p[g.heads]
        man = self.maneuver
        self._mu_c: tuple[NDArray[np.complex128], NDArray[np.complex128]] | None = None
        self.complex_form = False
        if self.m == 2:
            if man is None:
                self.complex_form = True
            else:
                tl, hd = _complex_blocks(man.mu_tail), _complex_blocks(man.mu_head)
                if tl is not None and hd is not None:
                    self._mu_c = (tl, hd)
                    self.complex_form = True
        self.b = 1 if self.complex_form else self.m
        """Rows per agent in the matrices solved (1 in complex form, else m)."""
        self.tree = TreeElimination.of(g) if self.complex_form else None
        if self.complex_form:
            pc = p[:, 0] + 1j * p[:, 1]
            self._c_field: Field = self.lap @ pc
            self._zstar_field: Field = (pc[g.tails] - pc[g.heads])[:, None]
        else:
            self._c_field, self._zstar_field = self.c, self.zstar

    def parts(self, sensors: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        """``D_x,b L̄`` and ``Λ̂_D,b`` (blocks ``μ_ij D_i``; None without a maneuver) for
        every draw, each of shape (B, n·m, n·m), real."""
        n, m = self.n, self.m
        bsz = len(sensors)
        base = np.einsum("biac,ij->biajc", sensors, self.lap).reshape(bsz, n * m, n * m)
        man = self.maneuver
        if man is None:
            return base, None
        g = self.graph
        tl = np.einsum("kab,xkbc->xkac", man.mu_tail, sensors[:, g.tails])
        hd = np.einsum("kab,xkbc->xkac", man.mu_head, sensors[:, g.heads])
        lam = np.zeros((bsz, n, m, n, m))
        for k, (t, h) in enumerate(zip(g.tails.tolist(), g.heads.tolist(), strict=True)):
            lam[:, t, :, t, :] += tl[:, k]
            lam[:, t, :, h, :] -= tl[:, k]
            lam[:, h, :, t, :] -= hd[:, k]
            lam[:, h, :, h, :] += hd[:, k]
        return base, lam.reshape(bsz, n * m, n * m)

    def matrices(self, sensors: FloatArray, s: float | None = None) -> FloatArray:
        """``A_b = D_x,b L̄ − s Λ̂_D,b`` for every draw, shape (B, n·m, n·m), real (``s`` = κ
        when None)."""
        base, lam = self.parts(sensors)
        if lam is None:
            return base
        assert self.maneuver is not None
        return base - (self.maneuver.kappa if s is None else s) * lam

    def _gains(self, sensors: FloatArray) -> NDArray[np.complex128] | None:
        """``d_i = a_i e^{j r_i}`` of each draw (shape (B, n)) in complex form, if every
        ``D_i`` is ``[[α, −β], [β, α]]``; else None."""
        if not self.complex_form:
            return None
        flat = _complex_blocks(sensors.reshape(-1, 2, 2))
        return None if flat is None else flat.reshape(len(sensors), self.n)

    def field_parts(self, sensors: FloatArray) -> tuple[Field, Field | None]:
        """As :meth:`parts`, in the form the draws are solved in: complex, shape
        (B, n, n), when :attr:`complex_form` and the sensors are 2D rotations and scales
        (``D_i = [[α, −β], [β, α]]``); else real, shape (B, n·m, n·m)."""
        d = self._gains(sensors)
        if d is None:
            return self.parts(sensors)
        base = d[:, :, None] * self.lap[None]
        if self.maneuver is None:
            return base, None
        assert self._mu_c is not None
        g = self.graph
        tl = self._mu_c[0][None] * d[:, g.tails]
        hd = self._mu_c[1][None] * d[:, g.heads]
        lam = np.zeros_like(base)
        for k, (t, h) in enumerate(zip(g.tails.tolist(), g.heads.tolist(), strict=True)):
            lam[:, t, t] += tl[:, k]
            lam[:, t, h] -= tl[:, k]
            lam[:, h, t] -= hd[:, k]
            lam[:, h, h] += hd[:, k]
        return base, lam

    def _rows(self, a: Field) -> int:
        """Rows per agent of a stack of closed loops (1 for complex form, else m)."""
        return a.shape[1] // self.n

    def deflated(self, a: Field) -> Field:
        """``Y_b = A_FF − (1 ⊗ I) A_0F`` for each closed loop (agent 0 grounded), shape
        (B, (n−1)·r, (n−1)·r) with r rows per agent: with ``A (1 ⊗ I) = 0``, the change
        of coordinates ``p_0 = q_0``, ``p_F = 1 ⊗ q_0 + q_F`` makes A block triangular with
        a zero block for q_0, so Y has exactly the non-zero spectrum."""
        r = self._rows(a)
        return np.asarray(a[:, r:, r:] - np.tile(a[:, :r, r:], (1, self.n - 1, 1)))

    def rates(self, a: Field) -> FloatArray:
        """``min Re λ`` over the non-zero eigenvalues of each ``A_b`` (real, or complex
        form: the realification has the same real parts), shape (B,), from the dense
        spectrum of :meth:`deflated`."""
        return np.asarray(np.linalg.eigvals(self.deflated(a)).real.min(axis=1))

    def tree_loops(self, sensors: FloatArray) -> TreeMatrix | None:
        """The complex closed loops ``diag(d) L`` of a tree without a maneuver by their tree
        entries (O(n) per draw, no dense matrix), or None where the draws are not solved
        that way."""
        d = self._gains(sensors)
        if d is None or self.tree is None or self.maneuver is not None:
            return None
        tree = self.tree
        idx = np.arange(self.n)
        kids = idx[1:]
        par = tree.parent[kids]
        down = np.zeros((self.n, len(d)), dtype=np.complex128)
        up = np.zeros_like(down)
        down[kids] = (d[:, par] * self.lap[par, kids]).T  # M[p(i), i] = d_p L_pi
        up[kids] = (d[:, kids] * self.lap[kids, par]).T  # M[i, p(i)] = d_i L_ip
        return TreeMatrix(np.ascontiguousarray((d * np.diag(self.lap)).T), down, up)

    def stability(self, a: Field) -> tuple[NDArray[np.bool_], NDArray[np.int8]]:
        """Whether each closed loop ``A_b`` is stable (every non-zero eigenvalue has
        ``Re λ > 0``) and how it was decided (:data:`BASIS_CAYLEY`, or
        :data:`BASIS_SPECTRUM` where the exact test left it undecided)."""
        if self.tree is not None and np.iscomplexobj(a):
            return self.stability_tree(TreeMatrix.of_dense(np.asarray(a), self.tree))
        dec = hurwitz_dense(self.deflated(a))
        return self._settle(dec, lambda idx: a[idx])

    def stability_tree(self, tm: TreeMatrix) -> tuple[NDArray[np.bool_], NDArray[np.int8]]:
        """As :meth:`stability`, for closed loops given by their tree entries."""
        assert self.tree is not None
        tree = self.tree
        dec = hurwitz_tree(tm, tree, chunk=self.chunk())
        return self._settle(dec, lambda idx: tm.take(idx).dense(tree))

    def _settle(self, dec: NDArray[np.int8], dense: Any
                ) -> tuple[NDArray[np.bool_], NDArray[np.int8]]:
        """Decisions of the exact test, with the undecided ones taken from the dense
        spectrum of ``dense(idx)`` (the closed loops ``idx``, shape (k, n·r, n·r))."""
        stable = dec == STABLE
        basis = np.full(len(dec), BASIS_CAYLEY, dtype=np.int8)
        rest = np.flatnonzero((dec != STABLE) & (dec != UNSTABLE))
        if len(rest):
            stable[rest] = self.rates(dense(rest)) > 0
            basis[rest] = BASIS_SPECTRUM
        return stable, basis

    def chunk(self) -> int:
        """Draws per chunk (:data:`CHUNK_ENTRIES`)."""
        size = self.n * self.b
        return max(1, CHUNK_ENTRIES // (size * size))

    def steady(self, a: Field) -> tuple[FloatArray, FloatArray]:
        """Drift ṽ (B, m) and shape error (B,) of each ``A_b`` (agent 0 grounded; real
        or complex form)."""
        r = self._rows(a)
        complex_form = np.iscomplexobj(a) and r == 1 and self.m == 2
        c = self._c_field if complex_form else self.c
        zstar = self._zstar_field if complex_form else self.zstar
        a_ff = a[:, r:, r:]
        a_pf = a[:, :r, r:]
        w_f = np.linalg.solve(np.swapaxes(a_ff, 1, 2), -np.swapaxes(a_pf, 1, 2))  # (B, F, r)
        gram = np.eye(r)[None] + np.swapaxes(w_f.reshape(len(a), -1, r, r).sum(axis=1), 1, 2)
        wc = c[:r][None] + np.einsum("bfl,f->bl", w_f, c[r:])
        v = np.linalg.solve(gram, wc[..., None])[..., 0]  # (B, r)
        rhs = c[None, r:] - np.tile(v, (1, self.n - 1))
        p_f = np.linalg.solve(a_ff, rhs[..., None])[..., 0]
        p = np.concatenate([np.zeros((len(a), r), dtype=p_f.dtype), p_f], axis=1)
        p = p.reshape(len(a), self.n, r)
        z = p[:, self.graph.tails] - p[:, self.graph.heads]
        err = np.linalg.norm(z - zstar[None], axis=2).max(axis=1)
        if complex_form:
            return np.stack([v[:, 0].real, v[:, 0].imag], axis=1), err
        return np.asarray(v.real), err

    def steady_consensus(self, sensors: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Drift and shape error without a maneuver, in closed form (no solve per draw).

        ``ṽ = (Σ D_i⁻¹)⁻¹ Σ D_i⁻¹ (L̄ p*)_i``; then ``D_x L̄ p̃ = c − 1 ⊗ ṽ`` reads
        ``L̄ p̃ = y`` with ``y_i = D_i⁻¹ (c_i − ṽ)``, whose entries sum to zero, so
        ``p̃ = (L⁺ ⊗ I) y`` with the one pseudo-inverse ``L⁺`` of the draw-free Laplacian.
        """
        if not hasattr(self, "_lpinv"):
            self._lpinv = np.linalg.pinv(self.lap)
        lp = self.c.reshape(self.n, self.m)
        dinv = np.linalg.inv(sensors)  # (B, n, m, m)
        v = np.linalg.solve(dinv.sum(axis=1), np.einsum("biac,ic->ba", dinv, lp)[..., None])
        v = v[..., 0]
        y = np.einsum("biac,bic->bia", dinv, lp[None] - v[:, None, :])
        p = np.einsum("ij,bja->bia", self._lpinv, y)
        z = p[:, self.graph.tails] - p[:, self.graph.heads]
        return v, np.linalg.norm(z - self.zstar[None], axis=2).max(axis=1)

    def kappa_critical(self, sensors: FloatArray) -> FloatArray:
        """Each draw's κ_critical (``|κ|`` units): the lower end of
        :meth:`kappa_critical_bracket` (exact where the draws are small enough for the
        bialternate pencil, :data:`SWEEP_BIALTERNATE_LIMIT`; else a certified lower
        bound).

        Where the crossing is through 0, κ_critical does not depend on the sensors:
        ``A(s) = D_x (L̄ − sΛ̂)`` with ``D_x`` invertible, so A(s) gains a zero eigenvalue
        (beyond its m structural ones) exactly where ``L̄ − sΛ̂`` does, whatever D. In
        the square maneuver (``square_maneuver.toml``, κ = 0.1) that is at s = 1 = 10 κ:
        ``L̄ − sΛ̂ = (B̄ − sM̂) B̄ᵀ`` and at s = 1 the x columns of ``B̄ − sM̂`` of the
        edges (2, 3), (1, 4) (``μ = −I`` at the tail, ``diag(1, 0)`` at the head) and
        (1, 2) (μ = 0) become dependent: every draw that stays stable up to there (all
        draws up to R ≈ 1.5 rad) has κ_critical 1."""
        return self.kappa_critical_bracket(sensors)[0]

    @property
    def kappa_critical_exact(self) -> bool:
        """Whether :meth:`kappa_critical_bracket` solves each draw's pencils exactly
        (:data:`SWEEP_BIALTERNATE_LIMIT`)."""
        size = (self.n - 1) * self.m
        return size * (size - 1) // 2 <= SWEEP_BIALTERNATE_LIMIT

    def kappa_critical_bracket(self, sensors: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Each draw's κ_critical between a proven lower and upper bound (``|κ|`` units;
        both 0 if unstable already at s → 0; upper ``inf`` where no instability was
        found), by :mod:`driftswarm.theory.crossing` (module docstring).

        Exact (lower = upper): :func:`~driftswarm.theory.crossing.first_crossing` on each
        draw's deflated real matrices, as ``predict`` does. Otherwise a certified
        bracket: the grid scan and bisection of :meth:`_kappa_grid` give a gain
        ``upper`` at which the draw is unstable (decided exactly, so a crossing lies
        below it) and one below it within 1e-3 at which it is stable;
        :func:`~driftswarm.theory.crossing.certified_reach` proves by Lyapunov steps that
        every gain in ``(0, lower]`` is stable, lower being that stable point where the
        steps reach it (then ``upper − lower ≤ 10⁻³ upper``), else as far as they
        reach.

        Returns
        -------
        lower, upper : ndarray, shape (B,)
        """
        assert self.maneuver is not None
        sign = math.copysign(1.0, self.maneuver.kappa)
        step = self.chunk()
        lows, highs = [], []
        for lo in range(0, len(sensors), step):
            chunk = sensors[lo:lo + step]
            base, lam = self.parts(chunk)
            assert lam is not None
            y_b, y_l = self.deflated(base), sign * self.deflated(lam)
            if self.kappa_critical_exact:
                val = np.array([_value(first_crossing(y_b[b], y_l[b]).value)
                                for b in range(len(chunk))])
                lows.append(val)
                highs.append(val.copy())
                continue
            low, high = self._kappa_grid(chunk)
            size = y_b.shape[1]
            steps = max(4, min(SWEEP_CERTIFIED_STEPS, SWEEP_CERTIFIED_WORK // size ** 3))
            for b in np.flatnonzero(high > 0):
                reach, _ = certified_reach(y_b[b], y_l[b], low[b], steps)
                low[b] = min(low[b], reach)
            lows.append(low)
            highs.append(high)
        return np.concatenate(lows), np.concatenate(highs)

    def _kappa_grid(self, sensors: FloatArray, rel_tol: float = 1e-3
                    ) -> tuple[FloatArray, FloatArray]:
        """A geometric scan of s over ``[10⁻³, 10⁴]·|κ|`` (factor 1.31) and bisection to
        ``rel_tol``, batched over the draws, each point decided exactly (as the draws'
        stability): per draw the last gain found stable and the first found unstable
        (``(0, 0)`` if unstable at ``10⁻⁹ |κ|``; ``(10⁴ |κ|, inf)`` if no grid point is
        unstable). Only the unstable end is proven a bound (a window of instability
        between two stable points can be stepped over)."""
        assert self.maneuver is not None
        k0 = abs(self.maneuver.kappa)
        sign = math.copysign(1.0, self.maneuver.kappa)
        bsz = len(sensors)
        base, lam = self.field_parts(sensors)  # built once; A(s) = base - sign·s·lam
        assert lam is not None

        small = (self.n - 1) * self._rows(base) <= SMALL_BISECTION

        def unstable_at(idx: NDArray[np.intp], s: FloatArray | float,
                        near: bool = False) -> NDArray[np.bool_]:
            scale = sign * np.broadcast_to(np.asarray(s, dtype=np.float64), idx.shape)
            a = base[idx] - scale[:, None, None] * lam[idx]
            if near and small:
                return np.asarray(self.rates(a) <= 0)
            return ~self.stability(a)[0]

        lo = np.zeros(bsz)
        hi = np.full(bsz, np.inf)
        start = unstable_at(np.arange(bsz), 1e-9 * k0)
        hi[start] = 0.0
        open_ = ~start
        for s in k0 * np.geomspace(1e-3, 1e4, 61):
            idx = np.flatnonzero(open_)
            if not len(idx):
                break
            bad = unstable_at(idx, s)
            hi[idx[bad]] = s
            lo[idx[~bad]] = s
            open_[idx[bad]] = False
        todo = np.flatnonzero(np.isfinite(hi) & (hi > 0))
        while len(todo):
            mid = 0.5 * (lo[todo] + hi[todo])
            bad = unstable_at(todo, mid, near=True)
            lo[todo[~bad]] = mid[~bad]
            hi[todo[bad]] = mid[bad]
            todo = todo[hi[todo] - lo[todo] > rel_tol * hi[todo]]
        return lo, hi

    def evaluate(self, draws: Draws, kappa: bool = True) -> DrawResults:
        """Stability, drift, shape error (and, with a maneuver and ``kappa``, κ_critical)
        of every draw (in chunks, but for trees without a maneuver, which hold no dense
        matrix but per chunk inside the exact test)."""
        step = len(draws) if self.tree is not None and self.maneuver is None else self.chunk()
        step = max(step, 1)
        parts = [self._evaluate(draws[lo:lo + step], kappa)
                 for lo in range(0, len(draws), step)]
        if len(parts) == 1:
            return parts[0]
        return concatenate_results(parts)

    def _evaluate(self, draws: Draws, kappa: bool = True) -> DrawResults:
        sensors = draws.sensors
        bsz = len(draws)
        certified = np.zeros(bsz, dtype=bool)
        if self.maneuver is None:
            certified = np.all(np.abs(draws.angles) < np.pi / 2, axis=1)
        stable = certified.copy()
        basis = np.full(bsz, BASIS_CERTIFICATE, dtype=np.int8)
        rest = np.flatnonzero(~certified)
        a: Field | None = None
        if self.maneuver is not None:
            base, lam = self.field_parts(sensors)
            assert lam is not None
            a = base - self.maneuver.kappa * lam
            stable, basis = self.stability(a)
        elif len(rest):
            tm = self.tree_loops(sensors[rest])
            if tm is not None:
                stable[rest], basis[rest] = self.stability_tree(tm)
            else:
                stable[rest], basis[rest] = self.stability(self.field_parts(sensors[rest])[0])
        v = np.full((bsz, self.m), np.nan)
        err = np.full(bsz, np.nan)
        ok = np.flatnonzero(stable)
        if len(ok):
            v[ok], err[ok] = (self.steady_consensus(sensors[ok]) if a is None
                              else self.steady(a[ok]))
        kc = kc_up = None
        if self.maneuver is not None and kappa:
            kc, kc_up = self.kappa_critical_bracket(sensors)
        return DrawResults(stable, np.linalg.norm(v, axis=1), err, v, kc, basis, kc_up)


def concatenate_results(parts: list[DrawResults]) -> DrawResults:
    """The results of consecutive sets of draws as one (in order)."""
    def cat(name: str) -> Any:
        arrays = [getattr(p, name) for p in parts]
        return None if arrays[0] is None else np.concatenate(arrays)

    return DrawResults(cat("stable"), cat("speed"), cat("shape_error"), cat("velocity"),
                       cat("kappa_critical"), cat("basis"), cat("kappa_critical_upper"))


def _value(found: float | None) -> float:
    """A crossing's value as a per-draw entry (None, undecided, cannot occur within
    :data:`SWEEP_BIALTERNATE_LIMIT`; NaN if it did)."""
    return math.nan if found is None else found


def kappa_critical_basis(n: int, m: int) -> str:
    """How the sweep's per-draw κ_critical of n agents in dimension m is found, and how
    far it can be off (:meth:`BatchModel.kappa_critical_bracket`)."""
    size = (n - 1) * m
    if size * (size - 1) // 2 <= SWEEP_BIALTERNATE_LIMIT:
        return ("exact, per draw: the crossing of predict (driftswarm.theory.crossing: "
                "smallest positive generalised eigenvalue of the reduced pencil or of its "
                "bialternate product at which an eigenvalue reaches the imaginary axis)")
    return ("certified lower bound, per draw: every kappa in (0, kappa_critical] is proven "
            "stable by Lyapunov steps (driftswarm.theory.crossing.certified_reach), up to "
            "a kappa found stable just below one found unstable (geometric scan, factor "
            "1.31, and bisection to 1e-3, each point decided exactly), so the true value "
            "lies in [kappa_critical, kappa_critical_upper], within 1e-3 where the steps "
            f"reach that point; the bialternate pencil (order {size * (size - 1) // 2}) "
            f"is solved per draw only up to order {SWEEP_BIALTERNATE_LIMIT}. "
            "kappa_exceeds_critical_bounds bounds the fraction")


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a proportion ``k / n`` (``z`` the normal quantile)."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (0.0 if k == 0 else max(0.0, centre - half),
            1.0 if k == n else min(1.0, centre + half))


def quantiles(x: FloatArray) -> dict[str, float] | None:
    """p05, p50, p95 of a sample (numpy's default interpolation); None when empty."""
    if x.size == 0:
        return None
    q = np.quantile(x, [0.05, 0.5, 0.95])
    return {"p05": float(q[0]), "p50": float(q[1]), "p95": float(q[2])}
