r"""Batched sweeps of bodies: random sensors with a shared inner-loop gain, or with
random heading biases (pure numpy/scipy).

:class:`BodyBatchModel` is a :class:`~driftswarm.theory.robustness.BatchModel` whose
draws (:class:`BodyDraws`) also carry each draw's shared inner-loop gain and its
heading biases, so the sweep's units, workers and summaries are those of sensor sweeps
(:mod:`driftswarm.analysis.robustness_map`); only :meth:`BodyBatchModel.evaluate`
differs:

- **velocity tracking** (every body, one shared gain k): the drift and shape are the
  integrator's (:meth:`BatchModel.evaluate`); a draw is stable iff the integrator is
  and ``k > k_c`` with ``k_c = max (Im μ)² / Re μ`` over the non-zero eigenvalues μ of
  its ``A`` (dense; :func:`driftswarm.theory.body_loops.critical_gain`);
- **unicycles** (with integrators, any mix): a draw's heading biases ``b_i`` turn its
  unicycle rows, ``A_b = R_b A(S D)``, ``c_b = R_b L̄ p*`` with ``R_b =
  blockdiag(R(-b_i))`` and ``S = blockdiag(R(b_i))`` when they sense in their body frame
  (identity otherwise); stability from ``A_b``'s dense spectrum, drift and shape from its
  general steady state (:func:`driftswarm.theory.steady.steady_state`), exactly as
  :func:`driftswarm.theory.body_loops.body_system` builds one prediction.

Limits (speed, turn rate, acceleration) are outside the linear theory: the sweep is of
the unlimited bodies. κ_critical is not swept for bodies (``kappa_critical`` None).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from driftswarm.theory.body_loops import ZERO_TOL
from driftswarm.theory.model import Model
from driftswarm.theory.robustness import BASIS_SPECTRUM, BatchModel, DrawResults, Draws

FloatArray = NDArray[np.float64]

TRACKING_BASIS = ("per draw: the integrator's verdict, drift and shape, and the critical "
                  "gain max (Im mu)^2 / Re mu from A's dense spectrum (stable iff k > k_c)")
UNICYCLE_BASIS = ("per draw: the offset points' closed loop (R_b A, R_b c), its dense "
                  "spectrum and general steady state")


@dataclass(frozen=True)
class BodyDraws(Draws):
    """Random sensors with each draw's body parameters.

    Attributes
    ----------
    gains : ndarray, shape (B,)
        The shared inner-loop gain of velocity-tracking bodies (1/s; unused otherwise).
    biases : ndarray, shape (B, n)
        Heading biases (rad; 0 for agents that are not unicycles).
    """

    gains: FloatArray = field(default_factory=lambda: np.zeros(0))
    biases: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))

    def __getitem__(self, idx: slice | NDArray[np.int64]) -> BodyDraws:
        return BodyDraws(self.scales[idx], self.angles[idx], self.rotations[idx],
                         self.params[idx], self.gains[idx], self.biases[idx])


def with_bodies(draws: Draws, gains: FloatArray, biases: FloatArray) -> BodyDraws:
    """``draws`` with each draw's gain (B,) and heading biases (B, n)."""
    return BodyDraws(draws.scales, draws.angles, draws.rotations, draws.params,
                     np.asarray(gains, dtype=np.float64), np.asarray(biases, dtype=np.float64))


def own_draws(model: Model, count: int) -> Draws:
    """The model's own sensors as ``count`` identical draws (2D: angles from ``R_i``)."""
    scales, rots = model.sensor_factors()
    n, m = model.p_star.shape
    angles = np.arctan2(rots[:, 1, 0], rots[:, 0, 0]) if m == 2 else np.zeros(n)
    tile = np.broadcast_to
    return Draws(np.array(tile(scales, (count, n))), np.array(tile(angles, (count, n))),
                 np.array(tile(rots, (count, n, m, m))), np.array(tile(angles, (count, n))))


def _rot(angles: FloatArray) -> FloatArray:
    """``R(angle)`` for every entry, shape angles.shape + (2, 2)."""
    c, s = np.cos(angles), np.sin(angles)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def critical_gains(a: FloatArray, m: int) -> FloatArray:
    """``max (Im μ)² / Re μ`` over the non-zero eigenvalues of each ``A`` (B, nm, nm):
    shape (B,), ``inf`` where some ``Re μ ≤ 0``."""
    ev = np.linalg.eigvals(a)
    order = np.argsort(np.abs(ev), axis=1)[:, m:]
    mu = np.take_along_axis(ev, order, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(mu.real > 0, mu.imag ** 2 / np.where(mu.real > 0, mu.real, 1.0),
                         np.inf)
    return np.asarray(ratio.max(axis=1) if mu.shape[1] else np.zeros(len(a)))


class BodyBatchModel(BatchModel):
    """A model's fixed matrices and its bodies, for batches of :class:`BodyDraws`
    (module docstring).

    Parameters
    ----------
    model : Model
        With ``bodies``: every one velocity tracking, or unicycles and integrators.

    Raises
    ------
    ValueError
        For another mix of bodies (no batched verdict), or a model too large.
    """

    def __init__(self, model: Model) -> None:
        super().__init__(model)
        bodies = model.bodies
        if bodies is None:
            raise ValueError("the model has no bodies")
        names = {b.model for b in bodies}
        if names == {"velocity_tracking"}:
            self.kind = "velocity_tracking"
        elif "velocity_tracking" not in names:
            self.kind = "unicycle"
        else:
            raise ValueError("a body sweep needs every body velocity_tracking (one shared "
                             "gain), or unicycles and integrators")
        self.unicycle = np.array([b.model == "unicycle" for b in bodies])
        self.sensing = model.sensing
        self.basis_text = TRACKING_BASIS if self.kind == "velocity_tracking" else UNICYCLE_BASIS

    def critical_gains(self, draws: Draws) -> FloatArray:
        """Each draw's critical gain ``max (Im μ)² / Re μ`` (1/s, shape (B,)): ``inf``
        where the integrator is unstable (no gain helps)."""
        return self._critical(draws, BatchModel.evaluate(self, draws).stable)

    def _critical(self, draws: Draws, stable: NDArray[np.bool_]) -> FloatArray:
        kc = np.full(len(draws), np.inf)
        ok = np.flatnonzero(stable)
        if len(ok):
            kc[ok] = critical_gains(self.matrices(draws.sensors[ok]), self.m)
        return kc

    def evaluate(self, draws: Draws) -> DrawResults:
        """Stability, drift and shape error of every draw of bodies (module docstring);
        ``draws`` must be :class:`BodyDraws`."""
        if not isinstance(draws, BodyDraws):
            raise TypeError("a body sweep evaluates BodyDraws")
        if self.kind == "velocity_tracking":
            return self._tracking(draws)
        return self._unicycles(draws)

    def _tracking(self, draws: BodyDraws) -> DrawResults:
        base = BatchModel.evaluate(self, draws)
        stable = draws.gains > self._critical(draws, base.stable)
        v = np.where(stable[:, None], base.velocity, np.nan)
        err = np.where(stable, base.shape_error, np.nan)
        return DrawResults(stable, np.linalg.norm(v, axis=1), err, v, None,
                           np.full(len(draws), BASIS_SPECTRUM, dtype=np.int8))

    def _unicycles(self, draws: BodyDraws) -> DrawResults:
        import scipy.sparse as sp

        from driftswarm.theory.steady import SteadyStateError, steady_state
        from driftswarm.theory.system import LinearSwarm

        n, m, bsz = self.n, self.m, len(draws)
        b = np.where(self.unicycle[None, :], draws.biases, 0.0)
        sensors = draws.sensors
        if self.sensing == "body":
            sensors = np.einsum("biac,bicd->biad", _rot(b), sensors)
        a = self.matrices(sensors).reshape(bsz, n, m, n * m)
        rb = _rot(-b)
        a_b = np.einsum("biac,bicj->biaj", rb, a).reshape(bsz, n * m, n * m)
        c_b = np.einsum("biac,ic->bia", rb, self.c.reshape(n, m)).reshape(bsz, n * m)
        ev = np.linalg.eigvals(a_b)
        order = np.argsort(np.abs(ev), axis=1)
        mu = np.take_along_axis(ev, order[:, m:], axis=1)
        rho = np.maximum(np.abs(ev).max(axis=1), 1.0)
        stable = np.all(mu.real > ZERO_TOL * rho[:, None], axis=1)
        v = np.full((bsz, m), np.nan)
        err = np.full(bsz, np.nan)
        g = self.graph
        for k in np.flatnonzero(stable):
            try:
                ss = steady_state(LinearSwarm(a=sp.csr_matrix(a_b[k]), c=c_b[k], n=n, m=m))
            except SteadyStateError:
                stable[k] = False
                continue
            v[k] = ss.velocity
            z = ss.shape[g.tails] - ss.shape[g.heads]
            err[k] = float(np.max(np.linalg.norm(z - self.zstar, axis=1))) if len(z) else 0.0
        return DrawResults(stable, np.linalg.norm(v, axis=1), err, v, None,
                           np.full(bsz, BASIS_SPECTRUM, dtype=np.int8))


__all__ = ["BodyBatchModel", "BodyDraws", "critical_gains", "own_draws", "with_bodies"]
