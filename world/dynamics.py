"""Agent dynamics and integrators (pure; replaceable functions).

An :data:`Integrator` advances all bodies by one step ``dt`` (simulation seconds) given
their commands; the default is the single integrator ``ṗ_i = u_i`` stepped by forward
Euler, ``p⁺ = p + dt·u``. Forward Euler of the closed loop ``ṗ = -A p + c`` keeps ``ṽ`` and
``p̃`` exactly: with ``A(1 ⊗ ṽ) = 0`` and ``A p̃ = c - 1 ⊗ ṽ``, the drift
``p̃ + 1 ⊗ ṽ t`` solves the stepped system as it solves the continuous one. It is stable
iff ``|1 - dt·λ| < 1`` for every non-zero eigenvalue λ of A.

Bodies other than integrators (:mod:`driftswarm.schema.bodies`) are stepped by
:class:`BodyDynamics`: unicycles and velocity-tracking bodies integrated exactly over a
tick at a constant command (:func:`unicycle_step`, :func:`tracking_step`).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.bodies import BodySpec
from driftswarm.schema.fault_kinds import BodyEffect, FaultSpec

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

Integrator = Callable[[FloatArray, FloatArray, float], FloatArray]
"""``step(p, u, dt) -> p_next``; p and u have shape (n, m)."""


def euler_single_integrator(p: FloatArray, u: FloatArray, dt: float) -> FloatArray:
    """Forward Euler of ``ṗ = u``: ``p + dt·u``.

    Parameters
    ----------
    p, u : ndarray, shape (n, m)
        Positions (units) and velocity commands (units / s).
    dt : float
        Step (s).
    """
    return np.asarray(p + dt * u, dtype=np.float64)


def saturate(u: FloatArray, max_speed: float | None) -> tuple[FloatArray, int]:
    """Clip each row of ``u`` to norm ``max_speed``.

    Returns
    -------
    u_sat : ndarray, shape (n, m)
    count : int
        How many rows were clipped.
    """
    if max_speed is None:
        return u, 0
    norms = np.linalg.norm(u, axis=1)
    over = norms > max_speed
    if not np.any(over):
        return u, 0
    out = u.copy()
    out[over] *= (max_speed / norms[over])[:, None]
    return out, int(over.sum())


INTEGRATORS: dict[str, Integrator] = {"euler": euler_single_integrator}


def unicycle_step(q: FloatArray, theta: FloatArray, v: FloatArray, omega: FloatArray,
                  offset: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact step of unicycles at constant ``(v, ω)`` over ``dt``, by their offset points.

    The axle ``x = q - ℓ (cos θ, sin θ)`` moves as ``ẋ = v (cos θ, sin θ)``, ``θ̇ = ω``, so
    over ``h = dt``: ``θ⁺ = θ + ω h`` and ``x⁺ = x + v h sinc(ω h / 2) (cos, sin)(θ + ω h/2)``
    (``sinc(s) = sin s / s``, 1 at 0: one formula for turning and straight bodies).

    Parameters
    ----------
    q : ndarray, shape (k, 2)
        Offset points (units).
    theta : ndarray, shape (k,)
        Headings (rad).
    v, omega : ndarray, shape (k,)
        Forward speed (units / s) and turn rate (rad / s).
    offset : ndarray, shape (k,)
        ``ℓ > 0`` (units).
    dt : float
        Step (s).

    Returns
    -------
    q_next : ndarray, shape (k, 2)
    theta_next : ndarray, shape (k,)
        Wrapped to [-π, π).
    """
    half = 0.5 * omega * dt
    mid = theta + half
    run = v * dt * np.sinc(half / np.pi)
    theta1 = theta + omega * dt
    q1 = np.empty_like(q)
    q1[:, 0] = q[:, 0] - offset * np.cos(theta) + run * np.cos(mid) + offset * np.cos(theta1)
    q1[:, 1] = q[:, 1] - offset * np.sin(theta) + run * np.sin(mid) + offset * np.sin(theta1)
    return q1, np.mod(theta1 + np.pi, 2.0 * np.pi) - np.pi


def tracking_step(p: FloatArray, vel: FloatArray, u: FloatArray, gain: FloatArray,
                  max_accel: FloatArray, dt: float) -> tuple[FloatArray, FloatArray]:
    """Exact step of ``ṗ = v``, ``v̇ = k (u - v)`` at constant ``u`` over ``dt``, with
    ``|v̇| ≤ a`` (``max_accel``; ``inf``: no limit).

    While ``k |u - v| > a`` the acceleration is ``a`` towards ``u`` (a straight line: the
    direction of ``u - v`` does not change), for ``t_s = (|u - v| - a/k) / a``; then the
    linear ODE's exact solution ``v = u - w e^{-k s}``, ``p += u s - w (1 - e^{-k s}) / k``
    (``w = u - v`` at the switch). Both phases are exact, so the step is.

    Parameters
    ----------
    p, vel, u : ndarray, shape (k, m)
        Positions (units), inner-loop velocities and commands (units / s).
    gain, max_accel : ndarray, shape (k,)
        ``k > 0`` (1 / s) and ``a > 0`` (units / s², ``inf`` for none).
    dt : float

    Returns
    -------
    p_next, vel_next : ndarray, shape (k, m)
    """
    p, vel = p.copy(), vel.copy()
    w = u - vel
    d = np.linalg.norm(w, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        t_sat = np.where(np.isfinite(max_accel) & (gain * d > max_accel),
                         (d - max_accel / gain) / max_accel, 0.0)
    tau1 = np.minimum(t_sat, dt)
    sat = tau1 > 0
    if sat.any():
        a, t1 = max_accel[sat][:, None], tau1[sat][:, None]
        e = w[sat] / d[sat][:, None]
        p[sat] += vel[sat] * t1 + 0.5 * a * t1 ** 2 * e
        vel[sat] += a * t1 * e
        w = u - vel
    tau2 = (dt - tau1)[:, None]
    k = gain[:, None]
    decay = np.exp(-k * tau2)
    p += u * tau2 - w * (-np.expm1(-k * tau2)) / k
    vel = u - w * decay
    return p, vel


def _rows(mask: BoolArray) -> slice | NDArray[np.intp] | None:
    """The rows where ``mask`` holds: a slice when they are one run (no gather), an index
    array otherwise, None when there are none."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return None
    if idx[-1] - idx[0] + 1 == len(idx):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class BodyDynamics:
    """The world's bodies: an :data:`Integrator` with state (headings, inner-loop
    velocities), stepping every body of each model at once (array operations).

    Row i is agent i (scenario order). Its command ``u_i`` is, by model:

    - integrator: the velocity, ``p⁺ = p + dt u`` (exact for a constant command);
    - unicycle: its inputs ``(v, ω)``, clipped to ``max_speed`` and ``max_turn_rate``,
      integrated exactly by :func:`unicycle_step`; ``p`` is the offset point;
    - velocity_tracking: the velocity reference, integrated exactly by
      :func:`tracking_step` (``max_accel`` saturation included).

    ``saturation`` faults switch a limit on (or change it) and ``gain`` faults step the
    inner loop's gain, for the time they are on (the kinds'
    :class:`~driftswarm.schema.fault_kinds.BodyEffect`): the scheduled ones from the
    start, live ones from when :meth:`add` is given them (any thread).

    Parameters
    ----------
    bodies : sequence of BodySpec
        One per agent, scenario order.
    m : int
        Dimension.
    faults : sequence of FaultSpec, optional
        The scenario's faults (those without a body effect are ignored).
    index_of : dict of int to int, optional
        Scenario id → row (for the faults).

    Attributes
    ----------
    theta : ndarray, shape (n,)
        Headings (rad; 0 for bodies without one).
    vel : ndarray, shape (n, m)
        Inner-loop velocities (zero rows for bodies without an inner loop).
    t : float
        Simulation time of the current state (s), advanced by each step.
    saturated : int
        Inputs clipped by a limit (unicycle speed or turn rate; tracking acceleration
        counted per body-step while it is limited).
    """

    def __init__(self, bodies: Sequence[BodySpec], m: int,
                 faults: Sequence[FaultSpec] = (), index_of: dict[int, int] | None = None
                 ) -> None:
        n = len(bodies)
        self.n, self.m = n, m
        models = np.array([b.model for b in bodies])
        self.uni = models == "unicycle"
        self.track = models == "velocity_tracking"
        self.offset = np.array([b.offset for b in bodies], dtype=np.float64)
        self.theta = np.array([b.heading if b.model == "unicycle" else 0.0 for b in bodies],
                              dtype=np.float64)
        self.vel = np.zeros((n, m))
        inf = np.inf

        def arr(key: str) -> FloatArray:
            return np.array([inf if getattr(b, key) is None else getattr(b, key)
                             for b in bodies], dtype=np.float64)

        self._base = {"max_speed": arr("max_speed"), "max_turn_rate": arr("max_turn_rate"),
                      "max_accel": arr("max_accel"),
                      "gain": np.array([b.gain for b in bodies], dtype=np.float64)}
        index_of = index_of or {}
        self._faults = [(index_of.get(f.agent, f.agent), f) for f in faults
                        if f.info.body in (BodyEffect.LIMIT, BodyEffect.GAIN)]
        self._live: list[tuple[int, FaultSpec]] = []
        self._live_lock = threading.Lock()
        self._active: tuple[int, ...] | None = None
        self._now = dict(self._base)
        self.t = 0.0
        self.saturated = 0
        self._uni_rows = _rows(self.uni)
        self._track_rows = _rows(self.track)
        self._int_rows = _rows(~(self.uni | self.track))

    @property
    def raw_rows(self) -> BoolArray:
        """Rows whose command is a body's inputs, not a velocity (unicycles)."""
        return self.uni

    def headings(self) -> FloatArray | None:
        """A copy of the headings, or None when no body is a unicycle."""
        return self.theta.copy() if self.uni.any() else None

    def velocities(self) -> FloatArray | None:
        """A copy of the inner-loop velocities, or None when no body tracks velocity."""
        return self.vel.copy() if self.track.any() else None

    def add(self, row: int, fault: FaultSpec) -> bool:
        """A live fault on the body of row ``row`` (thread-safe; it acts from the next
        step on whose time it covers). False, and nothing changes, for a fault without a
        body effect."""
        if fault.info.body is BodyEffect.NONE:
            return False
        with self._live_lock:
            self._live.append((row, fault))
        return True

    def params(self, t: float) -> dict[str, FloatArray]:
        """Limits and gains in force at ``t`` (arrays of shape (n,); ``inf``: no limit)."""
        if self._live:
            with self._live_lock:
                self._faults += self._live
                self._live = []
            self._active = None
        active = tuple(k for k, (_, f) in enumerate(self._faults) if f.active(t))
        if active != self._active:
            self._active = active
            now = {k: v.copy() for k, v in self._base.items()}
            # overlapping faults of one kind on one body: the latest ``at`` wins, as in
            # the theory's segments (a live one may arrive after a later scheduled one)
            for k in sorted(active, key=lambda k: self._faults[k][1].at):
                row, f = self._faults[k]
                assert f.value is not None
                now["gain" if f.info.body is BodyEffect.GAIN else f.limit][row] = float(f.value)
            self._now = now
        return self._now

    def __call__(self, p: FloatArray, u: FloatArray, dt: float) -> FloatArray:
        """``p(k+1)`` from ``p(k)`` (n, m) and this tick's commands (n, m)."""
        prm = self.params(self.t)
        out = np.empty_like(p)
        r = self._int_rows
        if r is not None:
            out[r] = p[r] + dt * u[r]
        r = self._uni_rows
        if r is not None:
            lim_v, lim_w = prm["max_speed"][r], prm["max_turn_rate"][r]
            v, w = u[r, 0], u[r, 1]
            self.saturated += int(np.count_nonzero(np.abs(v) > lim_v)
                                  + np.count_nonzero(np.abs(w) > lim_w))
            v, w = np.clip(v, -lim_v, lim_v), np.clip(w, -lim_w, lim_w)
            out[r], self.theta[r] = unicycle_step(p[r], self.theta[r], v, w,
                                                  self.offset[r], dt)
        r = self._track_rows
        if r is not None:
            gain, acc = prm["gain"][r], prm["max_accel"][r]
            over = gain * np.linalg.norm(u[r] - self.vel[r], axis=1) > acc
            self.saturated += int(np.count_nonzero(over))
            out[r], self.vel[r] = tracking_step(p[r], self.vel[r], u[r], gain, acc, dt)
        self.t += dt
        return out
