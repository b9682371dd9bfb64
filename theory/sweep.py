"""Monte-Carlo robustness: a formation's drift, shape and stability under random sensors.

Each draw replaces every agent's sensor ``D_i = a_i R_i``: the scale ``a_i`` is uniform in
``[1 − S, 1 + S]`` and the misalignment ``r_i`` uniform in ``[−R, R]`` radians (in 3D, the
angle about an axis drawn uniformly on the sphere). For a batch of draws the closed
loops ``A_b = D_x,b L̄ − κ Λ̂_D,b`` (blocks ``μ_ij D_i``, the agents' own law) are stacked
as dense arrays of shape (B, n·m, n·m) and solved together:

- stability: every non-zero eigenvalue of ``A_b`` has positive real part (the m smallest
  in modulus are the zero modes); with κ = 0 a draw whose angles are all below 90° is
  stable by the cone certificate without an eigenvalue computation;
- drift and shape: one agent grounded, ``W_F = −A_FF⁻ᵀ A_PFᵀ`` spans the left null space,
  ``ṽ = (Wᵀ(1 ⊗ I))⁻¹ Wᵀ c`` and ``A_FF p̃_F = (c − 1 ⊗ ṽ)_F``; the shape error is
  ``max_k |z̃_k − z*_k|``;
- with a maneuver, κ_critical of each draw: a geometric scan of ``s`` over
  ``[10⁻³, 10⁴]·|κ|`` and bisection to 1e-3 relative, batched over the draws.

Pure numpy: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from driftswarm.theory.model import Model

FloatArray = NDArray[np.float64]

DENSE_LIMIT = 600
"""Largest n·m evaluated by the batched dense path."""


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
        With a maneuver (``inf``: no crossing up to 10⁴ |κ|).
    """

    stable: NDArray[np.bool_]
    speed: FloatArray
    shape_error: FloatArray
    velocity: FloatArray
    kappa_critical: FloatArray | None


class BatchModel:
    """A model's fixed matrices, ready to be combined with a batch of sensors.

    Parameters
    ----------
    model : Model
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

    def parts(self, sensors: FloatArray) -> tuple[FloatArray, FloatArray | None]:
        """``D_x,b L̄`` and ``Λ̂_D,b`` (blocks ``μ_ij D_i``; None without a maneuver) for
        every draw, each of shape (B, n·m, n·m)."""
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
        """``A_b = D_x,b L̄ − s Λ̂_D,b`` for every draw, shape (B, n·m, n·m) (``s`` = κ
        when None)."""
        base, lam = self.parts(sensors)
        if lam is None:
            return base
        assert self.maneuver is not None
        return base - (self.maneuver.kappa if s is None else s) * lam

    def rates(self, a: FloatArray) -> FloatArray:
        """``min Re λ`` over the non-zero eigenvalues of each ``A_b``, shape (B,).

        With ``A (1 ⊗ I) = 0``, the change of coordinates ``p_0 = q_0``,
        ``p_F = 1 ⊗ q_0 + q_F`` makes A block triangular with a zero block for q_0, so the
        non-zero spectrum is that of ``Y = A_FF − (1 ⊗ I) A_0F``, of size (n−1)·m: no
        zero modes to single out."""
        m = self.m
        y = a[:, m:, m:] - np.tile(a[:, :m, m:], (1, self.n - 1, 1))
        return np.asarray(np.linalg.eigvals(y).real.min(axis=1))

    def steady(self, a: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Drift ṽ (B, m) and shape error (B,) of each ``A_b`` (agent 0 grounded)."""
        m = self.m
        a_ff = a[:, m:, m:]
        a_pf = a[:, :m, m:]
        w_f = np.linalg.solve(np.swapaxes(a_ff, 1, 2), -np.swapaxes(a_pf, 1, 2))  # (B, F, m)
        gram = np.eye(m)[None] + np.swapaxes(w_f.reshape(len(a), -1, m, m).sum(axis=1), 1, 2)
        wc = self.c[:m][None] + np.einsum("bfl,f->bl", w_f, self.c[m:])
        v = np.linalg.solve(gram, wc[..., None])[..., 0]  # (B, m)
        rhs = self.c[None, m:] - np.tile(v, (1, self.n - 1))
        p_f = np.linalg.solve(a_ff, rhs[..., None])[..., 0]
        p = np.concatenate([np.zeros((len(a), m)), p_f], axis=1).reshape(len(a), self.n, m)
        z = p[:, self.graph.tails] - p[:, self.graph.heads]
        err = np.linalg.norm(z - self.zstar[None], axis=2).max(axis=1)
        return v, err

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

    def kappa_critical(self, sensors: FloatArray, rel_tol: float = 1e-3) -> FloatArray:
        """Each draw's κ_critical (``|κ|`` units; 0 if unstable at s → 0, inf if no
        crossing up to 10⁴ |κ|), batched over the draws."""
        assert self.maneuver is not None
        k0 = abs(self.maneuver.kappa)
        sign = math.copysign(1.0, self.maneuver.kappa)
        bsz = len(sensors)
        base, lam = self.parts(sensors)  # built once; A(s) = base - sign·s·lam
        assert lam is not None

        def rates_at(idx: NDArray[np.intp], s: FloatArray | float) -> FloatArray:
            scale = sign * np.broadcast_to(np.asarray(s, dtype=np.float64), idx.shape)
            return self.rates(base[idx] - scale[:, None, None] * lam[idx])

        out = np.full(bsz, np.inf)
        lo = np.zeros(bsz)
        hi = np.full(bsz, np.nan)
        start = rates_at(np.arange(bsz), 1e-9 * k0) <= 0
        out[start] = 0.0
        open_ = ~start
        for s in k0 * np.geomspace(1e-3, 1e4, 61):
            idx = np.flatnonzero(open_)
            if not len(idx):
                break
            bad = rates_at(idx, s) <= 0
            hi[idx[bad]] = s
            lo[idx[~bad]] = s
            open_[idx[bad]] = False
        todo = np.flatnonzero(np.isfinite(hi))
        while len(todo):
            mid = 0.5 * (lo[todo] + hi[todo])
            rates = rates_at(todo, mid)
            lo[todo[rates > 0]] = mid[rates > 0]
            hi[todo[rates <= 0]] = mid[rates <= 0]
            todo = todo[hi[todo] - lo[todo] > rel_tol * hi[todo]]
        done = np.isfinite(hi)
        out[done] = 0.5 * (lo[done] + hi[done])
        return out

    def evaluate(self, draws: Draws) -> DrawResults:
        """Stability, drift, shape error (and κ_critical) of every draw."""
        sensors = draws.sensors
        certified = np.zeros(len(draws), dtype=bool)
        if self.maneuver is None:
            certified = np.all(np.abs(draws.angles) < np.pi / 2, axis=1)
        stable = certified.copy()
        rest = np.flatnonzero(~certified)
        a = self.matrices(sensors) if self.maneuver is not None or len(rest) else None
        if len(rest):
            assert a is not None
            stable[rest] = self.rates(a[rest]) > 0
        v = np.full((len(draws), self.m), np.nan)
        err = np.full(len(draws), np.nan)
        ok = np.flatnonzero(stable)
        if len(ok):
            v[ok], err[ok] = (self.steady_consensus(sensors[ok]) if a is None or
                              self.maneuver is None else self.steady(a[ok]))
        kc = self.kappa_critical(sensors) if self.maneuver is not None else None
        return DrawResults(stable, np.linalg.norm(v, axis=1), err, v, kc)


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
