r"""Bodies that are not integrators: unicycles and velocity-tracking bodies (pure math).

Agent i's law (:mod:`driftswarm.theory.local`) gives a velocity ``u_i``; its body decides
how its formation point moves. Two models besides ``ṗ_i = u_i``
(:mod:`driftswarm.schema.bodies` for the scenario keys):

**Unicycle** ``(x, y, θ)``, inputs ``(v, ω)``, offset point
``q = (x, y) + ℓ (cos θ, sin θ)``, heading estimate ``θ̂ = θ + b`` (heading bias ``b``).
The agent maps ``u`` to its inputs by the offset-point linearisation with its estimate
(:func:`unicycle_inputs`)::

    v = (cos θ̂, sin θ̂) · u,   ω = (-sin θ̂, cos θ̂) · u / ℓ

and the point moves as ``q̇ = v e(θ) + ℓ ω e⊥(θ) = R(θ) [v, ℓω]ᵀ = R(θ) R(θ̂)ᵀ u``, so,
without limits, **exactly** ``q̇_i = R(-b_i) u_i``: the bias rotates the whole command.
With the law ``u_i = -Σ_j G_ij (q_i - q_j) + c_i`` (``G_ij = (ω_ij I - κμ_ij) S_i D_i``)
the offset points obey ``q̇ = -R_b A_S q + R_b c`` with ``R_b = blockdiag(R(-b_i))``:
an integrator swarm with per-agent *actuation* rotations. It is not a sensor rotation:
a sensor ``R(-b_i)`` would give ``-Σ ω (R(-b) D z - z*)``, while the actuation also
turns the reference term, ``-Σ ω R(-b)(D z - z*)``. ``S_i`` is the sensing frame's
factor:

- ``sensing = "world"``: ``S_i = I`` (the sensor works on world-frame displacements, as
  in the paper), so ``A_b = R_b A``, ``c_b = R_b L̄ p*``. With κ = 0 this is the
  integrator swarm with sensors ``R(-b_i) D_i`` and reference term ``R_b L̄ p*``.
- ``sensing = "body"``: the agent measures in its body frame and turns the reading into
  the world frame with ``θ̂``: ``R(θ̂) R(θ)ᵀ D_i z = R(b_i) D_i z`` (2D rotations commute),
  so ``S_i = R(b_i)``. In the closed loop ``R(-b) (ωI - κμ) R(b) D_i``; for scalar μ
  the rotations cancel and only the reference term stays rotated: ``A_b = A``,
  ``c_b = R_b L̄ p*``.

Either way the drift and shape follow from ``(A_b, c_b)`` by the general steady state
(:func:`driftswarm.theory.steady.steady_state`), exactly as for integrators.

**Velocity tracking** ``ṗ = v``, ``v̇ = k (u - v)``: at an equilibrium of the formation
``v = u``, so the drift ``ṽ`` and shape ``p̃`` are the integrator's. Stability changes.
With ``u = -A p + c`` and a gain k shared by all agents, the augmented system
``[ṗ; v̇] = [[0, I], [-kA, -kI]] [p; v] + [0; kc]`` has, for each eigenvalue μ of A
(eigenvector w), the eigenvectors ``[w; λw]`` with ``λ² + kλ + kμ = 0``. For μ = 0 the
roots are 0 (the drift) and -k. For μ = α + iβ ≠ 0 the roots are
``λ = (-k ± s)/2`` with ``s² = k² - 4kμ``, ``Re s ≥ 0``; both lie in the open left
half-plane iff ``x = Re s < k``. Write ``s = x + iy``: ``x² - y² = k² - 4kα`` and
``xy = -2kβ``, so ``X = x²`` solves ``f(X) = X - 4k²β²/X = k² - 4kα``. ``f`` increases on
``X > 0``, hence ``x < k ⇔ f(X) < f(k²) ⇔ k² - 4kα < k² - 4β² ⇔ kα > β²``, i.e.::

    stable  ⇔  Re μ > 0  and  k > (Im μ)² / Re μ    for every non-zero μ

(for ``Re μ ≤ 0`` no gain helps). The **critical gain** is therefore
``k_c = max_μ (Im μ)² / Re μ`` (:func:`critical_gain`): real spectra (undistorted or
equally rotated sensors) give ``k_c = 0``, misaligned sensors give complex μ and a
finite bandwidth the inner loop needs. With per-agent gains (or after a ``gain``
fault) the eigenvectors no longer pair up: ``stable`` comes from the augmented matrix's
dense spectrum (:func:`augmented_matrix`) and no single critical gain exists.

Limits (speed, turn rate, acceleration) make the bodies nonlinear: outside this theory.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.theory.body_law import BodyLaw, body_law, rot2, unicycle_inputs

if TYPE_CHECKING:
    from driftswarm.schema.bodies import BodySpec
    from driftswarm.theory.model import Model
    from driftswarm.theory.system import LinearSwarm

FloatArray = NDArray[np.float64]

DENSE_MAX = 4000
"""Largest augmented state (rows) whose spectrum is computed densely."""
ZERO_TOL = 1e-9
"""Relative tolerance (of the spectral radius) below which an eigenvalue counts as zero."""
__all__ = ["BodiesPrediction", "BodyLaw", "TrackingVerdict", "augmented_matrix", "body_law",
           "body_system", "critical_gain", "linear_trajectory", "nonzero_eigenvalues",
           "predict_bodies", "rot2", "tracking_verdict", "unicycle_inputs"]
LIMITS_NOTE = ("body limits (speed, turn rate or acceleration) are outside the linear "
               "theory: the prediction is the unlimited bodies'; analyze measures the "
               "departure")


def heading_biases(bodies: tuple[BodySpec, ...] | None, n: int) -> FloatArray:
    """Every agent's heading bias ``b_i`` (rad; 0 for bodies that are not unicycles)."""
    if bodies is None:
        return np.zeros(n)
    return np.array([b.heading_bias if b.model == "unicycle" else 0.0 for b in bodies])


def body_system(model: Model) -> tuple[LinearSwarm, FloatArray]:
    """The closed loop of the formation points, ``q̇ = -A_b q + c_b`` (module docstring).

    Integrator and velocity-tracking rows are the integrator's (a velocity-tracking body's
    equilibrium is the integrator's); unicycle rows carry the actuation rotation
    ``R(-b_i)`` and, with ``sensing = "body"``, the measurement rotation ``R(b_i)``.

    Parameters
    ----------
    model : Model
        With ``bodies`` (and ``sensing``).

    Returns
    -------
    system : LinearSwarm
        ``(A_b, c_b)``.
    sensors : ndarray, shape (n, m, m)
        The effective sensors ``R(-b_i) S_i D_i``: with κ = 0, ``A_b = blockdiag(them) L̄``
        (what a stability certificate may use).
    """
    from driftswarm.theory.local import closed_loop_from_laws, local_laws

    n, m = model.p_star.shape
    b = heading_biases(model.bodies, n)
    if not np.any(b):
        return model.system(), model.sensors
    sensors = model.sensors
    if model.sensing == "body":
        sensors = np.einsum("iab,ibc->iac", np.array([rot2(x) for x in b]), sensors)
    sensors = np.einsum("iab,ibc->iac", np.array([rot2(-x) for x in b]), sensors)
    return closed_loop_from_laws(local_laws(model), n, m), sensors


def nonzero_eigenvalues(a: FloatArray, m: int) -> NDArray[np.complex128]:
    """The eigenvalues of ``A`` (dense, (nm, nm)) without the ``m`` of smallest modulus
    (the drift's zero eigenvalues), by real part."""
    ev = np.asarray(np.linalg.eigvals(a), dtype=np.complex128)
    keep = np.argsort(np.abs(ev))[m:]
    out = ev[keep]
    return out[np.argsort(out.real)]


def critical_gain(mu: NDArray[np.complex128]) -> float:
    """``max (Im μ)² / Re μ`` over non-zero eigenvalues μ of A (1/s): a shared inner-loop
    gain above it is stable, below it unstable (module docstring).

    Returns
    -------
    float
        ``inf`` when some ``Re μ ≤ 0`` (no gain stabilises), 0 for an empty spectrum.
    """
    if len(mu) == 0:
        return 0.0
    if np.any(mu.real <= 0):
        return math.inf
    return float(np.max(mu.imag ** 2 / mu.real))


def augmented_matrix(a: FloatArray, c: FloatArray, gains: FloatArray, tracking: NDArray[np.bool_],
                     m: int) -> tuple[FloatArray, FloatArray]:
    """``ẋ = F x + g`` for positions of every body and inner-loop velocities of the
    velocity-tracking ones: ``x = [p; v_T]``.

    Rows: ``ṗ_i = (-A p + c)_i`` for the others, ``ṗ_T = v_T``,
    ``v̇_T = K_T ((-A p + c)_T - v_T)``.

    Parameters
    ----------
    a : ndarray, shape (nm, nm)
    c : ndarray, shape (nm,)
    gains : ndarray, shape (n,)
        Inner-loop gains (used on tracking rows).
    tracking : ndarray of bool, shape (n,)
    m : int

    Returns
    -------
    F : ndarray, shape (nm + t m, nm + t m)
    g : ndarray, shape (nm + t m,)
    """
    nm = a.shape[0]
    rows = np.flatnonzero(np.repeat(tracking, m))
    t = len(rows)
    f = np.zeros((nm + t, nm + t))
    g = np.zeros(nm + t)
    other = np.flatnonzero(~np.repeat(tracking, m))
    f[other, :nm] = -a[other]
    g[other] = c[other]
    f[rows, nm + np.arange(t)] = 1.0
    k = np.repeat(gains, m)[rows]
    f[nm:, :nm] = -k[:, None] * a[rows]
    f[nm + np.arange(t), nm + np.arange(t)] = -k
    g[nm:] = k * c[rows]
    return f, g


@dataclass(frozen=True)
class BodiesPrediction:
    """What the theory says of a scenario's bodies.

    Attributes
    ----------
    models : dict of str to int
        How many agents have each body model.
    sensing : str
        ``world`` or ``body`` (the frame unicycles sense in).
    heading_biases : list of float or None
        Per agent (rad), when some body is a unicycle.
    actuation : str or None
        How the unicycle rows enter the prediction.
    critical_gain : float or None
        ``max (Im μ)² / Re μ`` (1/s) when every body tracks velocity with one shared gain;
        None otherwise (``critical_gain_note`` says why).
    gain : float or None
        That shared gain.
    stable : bool or None
        For velocity tracking: from the augmented system's spectrum (None: too large).
    stability_basis : str or None
    notes : list of str
        What the prediction does not cover (limits, faulted segments).
    slowest_rate : float or None
        For velocity tracking: ``-max Re λ`` over the augmented system's non-zero
        eigenvalues (1/s; negative when unstable).
    """

    models: dict[str, int]
    sensing: str
    heading_biases: list[float] | None
    actuation: str | None
    critical_gain: float | None
    gain: float | None
    stable: bool | None
    stability_basis: str | None
    critical_gain_note: str | None = None
    notes: tuple[str, ...] = ()
    slowest_rate: float | None = None

    def to_json(self) -> dict[str, Any]:
        """The ``bodies`` entry of ``driftswarm predict --json``."""
        out: dict[str, Any] = {"models": self.models, "sensing": self.sensing,
                               "critical_gain": self.critical_gain}
        if self.heading_biases is not None:
            out["heading_biases"] = self.heading_biases
        if self.actuation is not None:
            out["actuation"] = self.actuation
        if self.gain is not None:
            out["gain"] = self.gain
        if self.critical_gain_note is not None:
            out["critical_gain_note"] = self.critical_gain_note
        if self.stable is not None or self.stability_basis is not None:
            out["tracking_stable"] = self.stable
            out["tracking_stability_basis"] = self.stability_basis
            out["tracking_slowest_rate"] = self.slowest_rate
        out["notes"] = list(self.notes)
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> BodiesPrediction:
        """The prediction whose :meth:`to_json` is ``d``."""
        hb = d.get("heading_biases")
        return cls(models=dict(d["models"]), sensing=str(d["sensing"]),
                   heading_biases=None if hb is None else [float(x) for x in hb],
                   actuation=d.get("actuation"), critical_gain=d.get("critical_gain"),
                   gain=d.get("gain"), stable=d.get("tracking_stable"),
                   stability_basis=d.get("tracking_stability_basis"),
                   critical_gain_note=d.get("critical_gain_note"),
                   notes=tuple(d.get("notes", ())),
                   slowest_rate=d.get("tracking_slowest_rate"))


def predict_bodies(model: Model, system: LinearSwarm, has_faults: bool = False
                   ) -> BodiesPrediction:
    """The bodies' part of a prediction, given the formation points' closed loop.

    Parameters
    ----------
    model : Model
        With ``bodies``.
    system : LinearSwarm
        ``(A_b, c_b)`` from :func:`body_system`.
    has_faults : bool
        The scenario schedules faults (predicted per segment: a note says where).
    """
    bodies = model.bodies
    assert bodies is not None
    n, m = system.n, system.m
    names = [b.model for b in bodies]
    models = {k: names.count(k) for k in dict.fromkeys(names)}
    uni = "unicycle" in models
    notes: list[str] = []
    if any(b.limited for b in bodies):
        notes.append(LIMITS_NOTE)
    actuation = None
    if uni:
        actuation = ("offset points: q' = R(-b_i) u_i (exact without limits)"
                     + ("; body-frame sensing adds R(b_i) to the measurement"
                        if model.sensing == "body" else ""))
    tracking = np.array([x == "velocity_tracking" for x in names])
    kc: float | None = None
    gain: float | None = None
    stable: bool | None = None
    basis: str | None = None
    note: str | None = None
    slowest: float | None = None
    if tracking.any():
        gains = np.array([b.gain for b in bodies])
        if n * m + int(tracking.sum()) * m > DENSE_MAX:
            basis = f"undecided: augmented system larger than {DENSE_MAX} (dense spectrum)"
            note = "system too large for the dense spectrum"
        else:
            a = system.a.toarray()
            f, _ = augmented_matrix(a, system.c, gains, tracking, m)
            ev = np.linalg.eigvals(f)
            rho = max(float(np.max(np.abs(ev))), 1.0)
            order = np.argsort(np.abs(ev))
            rest = ev[order[m:]]
            stable = bool(np.all(rest.real < -ZERO_TOL * rho))
            basis = "augmented system's full spectrum"
            slowest = float(-np.max(rest.real)) if len(rest) else None
            notes.append("slowest_rate and time_constant are the augmented system's; "
                         "delay_margin and max_euler_step are the first-order closed "
                         "loop's (A)")
            shared = bool(tracking.all() and np.all(gains == gains[0]))
            if shared:
                kc_ = critical_gain(nonzero_eigenvalues(a, m))
                gain = float(gains[0])
                if math.isfinite(kc_):
                    kc = kc_
                else:
                    note = "unstable at every gain: A has a non-zero eigenvalue with Re <= 0"
            elif tracking.all():
                note = ("per-agent gains: no single critical gain; stable comes from the "
                        "augmented system's spectrum")
            else:
                note = ("mixed body models: no single critical gain; stable comes from the "
                        "augmented system's spectrum")
    if has_faults:
        notes.append("fault segments: predicted per segment (segments), the bodies' "
                     "verdict per segment in each segment's bodies entry")
    return BodiesPrediction(models=models, sensing=model.sensing,
                            heading_biases=heading_biases(bodies, n).tolist() if uni else None,
                            actuation=actuation, critical_gain=kc, gain=gain, stable=stable,
                            stability_basis=basis, critical_gain_note=note, notes=tuple(notes),
                            slowest_rate=slowest)


@dataclass(frozen=True)
class TrackingVerdict:
    """Velocity-tracking bodies in one segment (or the whole run): the augmented
    system's verdict beside the first-order closed loop's decomposition.

    Attributes
    ----------
    stable : bool or None
        Every mode of the augmented system but the groups' translations decays (None:
        too large for the dense spectrum, or its zero modes are not where the
        decomposition puts them).
    basis : str
    slowest_rate : float or None
        ``-max Re λ`` over those modes (1/s; negative when unstable).
    eigenvalues : ndarray of complex, shape (k,)
        ``-λ`` for those modes (so that stable means ``Re > 0``, as for A), by real part.
    gains : list of float
        Each agent's inner-loop gain in force (1/s; 0 for other bodies).
    critical_gain : float or None
        ``max (Im μ)² / Re μ`` over the decomposition's counted eigenvalues μ of A, when
        every body tracks velocity with one shared gain (None otherwise: ``note``).
    gain : float or None
        That shared gain.
    note : str or None
        Why ``critical_gain`` is null.
    group_stable : list of bool or None
        Per group of the decomposition, from its own augmented sub-system.
    """

    stable: bool | None
    basis: str
    slowest_rate: float | None
    eigenvalues: NDArray[np.complex128]
    gains: list[float]
    critical_gain: float | None
    gain: float | None
    note: str | None
    group_stable: list[bool | None]

    def to_json(self) -> dict[str, Any]:
        """The ``bodies`` entry of a segment's JSON."""
        return {"tracking_stable": self.stable, "tracking_stability_basis": self.basis,
                "tracking_slowest_rate": self.slowest_rate, "gains": self.gains,
                "critical_gain": self.critical_gain, "gain": self.gain,
                "critical_gain_note": self.note, "group_stable": self.group_stable,
                "eigenvalues": [[float(e.real), float(e.imag)] for e in self.eigenvalues]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrackingVerdict:
        """The verdict whose :meth:`to_json` is ``d``."""
        ev = np.array(d["eigenvalues"], dtype=np.float64).reshape(-1, 2)
        return cls(d["tracking_stable"], d["tracking_stability_basis"],
                   d["tracking_slowest_rate"], ev[:, 0] + 1j * ev[:, 1],
                   [float(x) for x in d["gains"]], d["critical_gain"], d["gain"],
                   d["critical_gain_note"], list(d["group_stable"]))


def _augmented_modes(f: FloatArray, zeros: int
                     ) -> tuple[bool | None, NDArray[np.complex128], str]:
    """The dense spectrum of ``F`` without its ``zeros`` structural zero modes: whether
    the rest decays, the rest (as ``-λ``), and the basis."""
    ev = np.asarray(np.linalg.eigvals(f), dtype=np.complex128) if f.size else \
        np.zeros(0, np.complex128)
    if ev.size == 0:
        return True, ev, "augmented system's full spectrum"
    rho = max(float(np.max(np.abs(ev))), 1.0)
    order = np.argsort(np.abs(ev))
    gone, rest = ev[order[:zeros]], ev[order[zeros:]]
    out = (0.0 - rest[np.lexsort((rest.imag, rest.real))]) if rest.size else rest
    if gone.size and float(np.max(np.abs(gone))) > 1e-6 * rho:
        return None, out, ("undecided: the augmented system has fewer zero modes than the "
                           "groups' translations")
    return bool(np.all(rest.real < -ZERO_TOL * rho)), out, "augmented system's full spectrum"


def tracking_verdict(system: LinearSwarm, dec: Any, gains: FloatArray,
                     tracking: NDArray[np.bool_]) -> TrackingVerdict:
    """The augmented system's verdict for a closed loop with velocity-tracking bodies,
    given its decomposition (:func:`driftswarm.theory.condensation.decompose`).

    Every closed component of ``A`` (pinned bodies and leaders included) contributes its
    m translation modes to the kernel of ``F`` (:func:`augmented_matrix`; a tracking
    body's inner loop adds ``-k`` for each); the rest of ``F``'s dense spectrum decides.
    A group's agents hear only each other, so its own rows of ``F`` are an invariant
    sub-system: its verdict is that sub-system's. With one shared gain the critical
    gain comes from the decomposition's eigenvalues μ (module docstring).

    Parameters
    ----------
    system : LinearSwarm
        The first-order closed loop ``(A, c)`` (pinned and leader rows zero).
    dec : Decomposition
    gains : ndarray, shape (n,)
        Inner-loop gains in force (1/s).
    tracking : ndarray of bool, shape (n,)

    Returns
    -------
    TrackingVerdict
    """
    n, m = system.n, system.m
    gains = np.asarray(gains, dtype=np.float64)
    shown = [float(g) if t else 0.0 for g, t in zip(gains, tracking, strict=True)]
    shared = bool(tracking.all() and np.all(gains == gains[0]))
    kc: float | None = None
    note: str | None = None
    if not tracking.all():
        note = ("mixed body models: no single critical gain; stable comes from the "
                "augmented system's spectrum")
    elif not shared:
        note = ("per-agent gains: no single critical gain; stable comes from the "
                "augmented system's spectrum")
    elif not dec.complete:
        note = "only part of A's spectrum is known: no critical gain"
    else:
        kc_ = critical_gain(dec.eigenvalues)
        if math.isfinite(kc_):
            kc = kc_
        else:
            note = "unstable at every gain: A has a non-zero eigenvalue with Re <= 0"
    gain = float(gains[0]) if shared else None
    size = n * m + int(tracking.sum()) * m
    if size > DENSE_MAX:
        why = f"undecided: augmented system larger than {DENSE_MAX} (dense spectrum)"
        return TrackingVerdict(None, why, None, np.zeros(0, np.complex128), shown, kc, gain,
                               note, [None] * len(dec.groups))
    a = system.a.toarray()
    closed = sum(1 for b in dec.blocks if b.closed)
    f, _ = augmented_matrix(a, system.c, gains, tracking, m)
    stable, ev, basis = _augmented_modes(f, m * closed)
    rate = float(ev.real.min()) if ev.size else None
    per_group: list[bool | None] = []
    for g in dec.groups:
        rows = (np.asarray(g.agents)[:, None] * m + np.arange(m)[None]).ravel()
        fg, _ = augmented_matrix(a[np.ix_(rows, rows)], system.c[rows], gains[g.agents],
                                 tracking[g.agents], m)
        per_group.append(_augmented_modes(fg, m * len(g.roots))[0])
    return TrackingVerdict(stable, basis, rate, ev, shown, kc, gain, note, per_group)


def linear_trajectory(model: Model, system: LinearSwarm, p0: FloatArray, dt: float,
                      steps: int, gains: FloatArray | None = None,
                      v0: FloatArray | None = None) -> FloatArray | None:
    """The unlimited bodies' formation points from ``p0``, sampled every ``dt``: the
    exact solution of the linear model (``q̇ = -A_b q + c_b``; velocity-tracking rows
    with their inner loop, from ``v0``), continuous in time.

    Parameters
    ----------
    model : Model
    system : LinearSwarm
        ``(A_b, c_b)`` (:func:`body_system`).
    p0 : ndarray, shape (n, m)
    dt : float
        Sampling step (s).
    steps : int
        Samples after ``p0``.
    gains : ndarray, shape (n,), optional
        Inner-loop gains (1/s; default the bodies').
    v0 : ndarray, shape (n, m), optional
        Inner-loop velocities at the start (default 0; rows of other bodies unused).

    Returns
    -------
    ndarray, shape (steps + 1, n, m), or None
        None when the augmented state is larger than :data:`DENSE_MAX`.
    """
    import scipy.linalg as sla

    n, m = system.n, system.m
    tracking = np.array([b.model == "velocity_tracking" for b in model.bodies]) \
        if model.bodies is not None else np.zeros(n, dtype=bool)
    if gains is None:
        gains = np.array([b.gain for b in model.bodies]) if model.bodies is not None \
            else np.zeros(n)
    size = n * m + int(tracking.sum()) * m
    if size + 1 > DENSE_MAX:
        return None
    f, g = augmented_matrix(system.a.toarray(), system.c, gains, tracking, m)
    big = np.zeros((size + 1, size + 1))
    big[:size, :size], big[:size, size] = f, g
    phi = sla.expm(big * dt)
    x = np.zeros(size + 1)
    x[:n * m], x[size] = np.ravel(p0), 1.0
    if v0 is not None:
        x[n * m:size] = np.asarray(v0, dtype=np.float64)[tracking].ravel()
    out = np.empty((steps + 1, n * m))
    out[0] = x[:n * m]
    for k in range(steps):
        x = phi @ x
        out[k + 1] = x[:n * m]
    return out.reshape(steps + 1, n, m)
