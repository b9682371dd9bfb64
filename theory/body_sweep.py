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
  :func:`driftswarm.theory.body_loops.body_system` builds one prediction;
- **mixed** (velocity tracking with unicycles or integrators): ``A_b``, ``c_b`` as for
  unicycles (a tracking body's equilibrium is the integrator's), stability from the
  dense spectrum of the augmented system ``[p; v_T]`` with the shared gain on the
  tracking rows (:func:`driftswarm.theory.body_loops.augmented_matrix`), as
  :func:`driftswarm.theory.body_loops.predict_bodies` decides one scenario.

Limits (speed, turn rate, acceleration) are outside the linear theory: the sweep is of
the unlimited bodies. κ_critical is not swept for bodies (``kappa_critical`` None).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from numpy.typing import NDArray

from driftswarm.theory.body_loops import ZERO_TOL
from driftswarm.theory.model import Model
from driftswarm.theory.robustness import (
    BASIS_SPECTRUM,
    BatchModel,
    DrawResults,
    Draws,
    draw_sensors,
)

FloatArray = NDArray[np.float64]

TRACKING_BASIS = ("per draw: the integrator's verdict, drift and shape, and the critical "
                  "gain max (Im mu)^2 / Re mu from A's dense spectrum (stable iff k > k_c)")
UNICYCLE_BASIS = ("per draw: the offset points' closed loop (R_b A, R_b c), its dense "
                  "spectrum and general steady state")
MIXED_BASIS = ("per draw: the closed loop (R_b A, R_b c) for drift and shape (general steady "
               "state), and the augmented system [p; v_T]'s dense spectrum with the shared "
               "gain for stability")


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
        With ``bodies``: every one velocity tracking (``kind`` ``velocity_tracking``),
        unicycles and integrators (``unicycle``), or velocity tracking with others
        (``mixed``).

    Raises
    ------
    ValueError
        A model too large.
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
            self.kind = "mixed"
        self.unicycle = np.array([b.model == "unicycle" for b in bodies])
        self.tracking = np.array([b.model == "velocity_tracking" for b in bodies])
        self.sensing = model.sensing
        self.basis_text = {"velocity_tracking": TRACKING_BASIS, "unicycle": UNICYCLE_BASIS,
                           "mixed": MIXED_BASIS}[self.kind]

    def critical_gains(self, draws: Draws) -> FloatArray:
        """Each draw's critical gain ``max (Im μ)² / Re μ`` (1/s, shape (B,)): ``inf``
        where the integrator is unstable (no gain helps)."""
        return self._critical(draws, BatchModel.evaluate(self, draws, kappa=False).stable)

    def _critical(self, draws: Draws, stable: NDArray[np.bool_]) -> FloatArray:
        kc = np.full(len(draws), np.inf)
        ok = np.flatnonzero(stable)
        if len(ok):
            kc[ok] = critical_gains(self.matrices(draws.sensors[ok]), self.m)
        return kc

    def evaluate(self, draws: Draws, kappa: bool = False) -> DrawResults:
        """Stability, drift and shape error of every draw of bodies (module docstring);
        ``draws`` must be :class:`BodyDraws`. No κ_critical: a body sweep does not sweep
        the maneuver's gain (``kappa`` is accepted for the base class's signature)."""
        if not isinstance(draws, BodyDraws):
            raise TypeError("a body sweep evaluates BodyDraws")
        if self.kind == "velocity_tracking":
            return self._tracking(draws)
        return self._rotated(draws)

    def _tracking(self, draws: BodyDraws) -> DrawResults:
        base = BatchModel.evaluate(self, draws, kappa=False)
        stable = draws.gains > self._critical(draws, base.stable)
        v = np.where(stable[:, None], base.velocity, np.nan)
        err = np.where(stable, base.shape_error, np.nan)
        return DrawResults(stable, np.linalg.norm(v, axis=1), err, v, None,
                           np.full(len(draws), BASIS_SPECTRUM, dtype=np.int8))

    def _rotated(self, draws: BodyDraws) -> DrawResults:
        """Unicycles (and integrators), or a mix with velocity tracking: the closed loop
        with each unicycle row turned by ``R(-b_i)``; stable from its spectrum, or with
        tracking rows from the augmented system's (module docstring)."""
        import scipy.sparse as sp

        from driftswarm.theory.body_loops import augmented_matrix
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
        if self.tracking.any():  # x' = F x + g: stable iff -F's modes have Re > 0
            ev = -np.linalg.eigvals(np.stack([
                augmented_matrix(a_b[k], c_b[k], np.full(n, draws.gains[k]), self.tracking,
                                 m)[0] for k in range(bsz)]))
        else:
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


@dataclass(frozen=True)
class GainMap:
    """P(unstable) of velocity-tracking bodies over inner-loop gain × misalignment spread.

    Attributes
    ----------
    gains : ndarray, shape (G,)
        Shared inner-loop gains (1 / s).
    rotation_spreads : ndarray, shape (R,)
        Misalignment spreads (rad): ``r_i ~ U[-R, R]``.
    p_unstable : ndarray, shape (R, G)
        Fraction of draws unstable at each gain.
    critical_gain : ndarray, shape (R, D)
        Every draw's critical gain (``inf``: unstable at every gain).
    scale_spread : float
    draws : int
    basis : str
    """

    gains: FloatArray
    rotation_spreads: FloatArray
    p_unstable: FloatArray
    critical_gain: FloatArray
    scale_spread: float
    draws: int
    basis: str = ("per draw, the critical gain from A's dense spectrum (exact): a shared "
                  "gain k is unstable iff k <= k_c")

    def needed_gain(self, q: float = 0.95) -> FloatArray:
        """The gain that makes a fraction ``q`` of the draws stable, per spread (1 / s;
        ``inf`` when more than ``1 - q`` of them are unstable at every gain)."""
        return np.asarray(np.quantile(self.critical_gain, q, axis=1))


def gain_map(model: Model, gains: FloatArray, rotation_spreads: FloatArray, draws: int,
             scale_spread: float = 0.0, seed: int = 0) -> GainMap:
    """Monte-Carlo map of the inner-loop gain a formation needs (random sensors as
    :func:`driftswarm.theory.robustness.draw_sensors` draws them): one dense spectrum per draw
    gives its critical gain, hence its verdict at every gain at once.

    Parameters
    ----------
    model : Model
        The formation (graph, references, maneuver); its sensors are replaced.
    gains : ndarray, shape (G,)
    rotation_spreads : ndarray, shape (R,)
    draws : int
        Per spread.
    scale_spread : float
        ``a_i ~ U[1 - S, 1 + S]``.
    seed : int

    Returns
    -------
    GainMap
    """
    from driftswarm.schema.bodies import BodySpec

    n, m = model.p_star.shape
    bm = BodyBatchModel(replace(model, bodies=tuple(
        BodySpec("velocity_tracking", gain=1.0) for _ in range(n))))
    rng = np.random.default_rng(seed)
    spreads = np.asarray(rotation_spreads, dtype=np.float64)
    gains = np.asarray(gains, dtype=np.float64)
    kc = np.empty((len(spreads), draws))
    for r, spread in enumerate(spreads):
        ds = draw_sensors(n, m, draws, scale_spread, float(spread), rng)
        kc[r] = bm.critical_gains(with_bodies(ds, np.zeros(draws), np.zeros((draws, n))))
    p = (gains[None, None, :] <= kc[:, :, None]).mean(axis=1)
    return GainMap(gains, spreads, p, kc, scale_spread, draws)


@dataclass(frozen=True)
class HeadingBiasMap:
    """Unicycles with random heading biases ``b_i ~ U[-B, B]``: stability and drift.

    Attributes
    ----------
    spreads : ndarray, shape (R,)
        ``B`` (rad).
    p_unstable : ndarray, shape (R,)
    speed : ndarray, shape (R, D)
        ``|ṽ|`` of each draw (units / s; NaN where unstable).
    basis : str
    """

    spreads: FloatArray
    p_unstable: FloatArray
    speed: FloatArray
    basis: str = ("per draw, the offset points' closed loop (R_b A, R_b c): dense spectrum "
                  "and general steady state")


def heading_bias_map(model: Model, spreads: FloatArray, draws: int, seed: int = 0,
                     sensing: str = "world") -> HeadingBiasMap:
    """Monte-Carlo map of unicycles' heading biases on the model's own sensors (every
    agent a unicycle without limits; :func:`body_system` per draw).

    Parameters
    ----------
    model : Model
    spreads : ndarray, shape (R,)
        Heading-bias spreads ``B`` (rad).
    draws : int
        Per spread.
    seed : int
    sensing : str
        ``world`` or ``body``.
    """
    from driftswarm.schema.bodies import BodySpec

    n, m = model.p_star.shape
    if m != 2:
        raise ValueError("unicycles move in the plane: the model must be 2D")
    bm = BodyBatchModel(replace(model, bodies=tuple(BodySpec("unicycle") for _ in range(n)),
                                sensing=sensing))
    rng = np.random.default_rng(seed)
    spreads = np.asarray(spreads, dtype=np.float64)
    unstable = np.zeros(len(spreads))
    speed = np.full((len(spreads), draws), np.nan)
    own = own_draws(model, draws)
    for r, spread in enumerate(spreads):
        b = rng.uniform(-spread, spread, (draws, n))
        res = bm.evaluate(with_bodies(own, np.zeros(draws), b))
        unstable[r] = float((~res.stable).sum())
        speed[r] = res.speed
    return HeadingBiasMap(spreads, unstable / draws, speed)


__all__ = ["BodyBatchModel", "BodyDraws", "GainMap", "HeadingBiasMap", "critical_gains",
           "gain_map", "heading_bias_map", "own_draws", "with_bodies"]
