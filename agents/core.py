"""One agent's controller: the pure core of an agent (no bus, no I/O, no clock).

:class:`AgentController` is built once from the agent's :class:`LocalLaw` (its own sensor
``D_i = a_i R_i``, neighbours, references and motion parameters) and its faults. It is
handed every state the world publishes (:meth:`~AgentController.observe`) and, when a
command is due, returns it (:meth:`~AgentController.step`)::

    ẑ_ij = D_i (p_i - p_j) + b_i,   u_i = -Σ_j ω_ij (ẑ_ij - z*_ij) + Σ_j κμ_ij ẑ_ij

with whatever its active faults change: the law (sensor, bias, dropped links), noise on
the measurements, measurement or command delays, lost commands, silence, a rogue command
or garbage, a crash.

A unicycle body (``law.body``, :mod:`driftswarm.theory.body_loops`) sends its inputs
``(v, ω)`` instead of ``u``: the offset-point linearisation with its heading estimate
``θ + b`` (θ from the state's ``headings``, b its heading bias in force); with body-frame
sensing its measurements are first turned by ``R(b)``. Velocity-tracking bodies send
``u`` as integrators do (their inner loop is the world's).

The node (:mod:`driftswarm.agents.node`) decides when to step
(every state in lockstep, its own rate in realtime), publishes what comes back and acts
on :class:`CrashDue`.

:class:`TickGuard` decides whether a state's tick (or a control message's time) is one
the world could have published by now, and newer than the last one taken; the node drops
and counts the others before the controller sees them, so a forged state far ahead never
becomes the agent's clock and a replayed one is never taken again. :class:`InjectCheck`
decides which live injections an agent takes: each request once (its nonce), a fault the
scenario accepts, within the run.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.agents.fault_state import AgentFaults
from driftswarm.schema.fault_kinds import FaultSpec, live_loosening, parse_fault
from driftswarm.schema.messages import Command, Inject, State
from driftswarm.schema.scenario import Scenario, ScenarioError
from driftswarm.theory.body_law import unicycle_inputs
from driftswarm.theory.local import ControlLaw, LocalLaw, displacement_consensus, sense

FloatArray = NDArray[np.float64]

HISTORY_S = 30.0
"""Simulation seconds of states kept for measurement delays."""

ViewLog = Callable[[float, FloatArray, FloatArray], None]
"""``view(t, own, measured)``: what the agent's own sensor measured, shapes (m,), (d, m)."""


@dataclass(frozen=True)
class Garbage:
    """Malformed bytes a rogue ``malformed`` agent sends instead of a command."""

    payload: bytes


LOCKSTEP_TICKS_PER_S = 10_000.0
"""Lockstep: the most ticks per wall second a world is taken to advance (it waits for its
agents each tick; a world whose every agent is stalled runs far below this)."""
LOCKSTEP_SLACK = 50
"""Lockstep: ticks a state may be ahead of the last accepted one regardless of time
(states lost on the way)."""
REALTIME_RATE_TOL = 0.25
"""Realtime: relative tolerance on the world's schedule of ``speed / dt`` ticks per wall s."""
REALTIME_SLACK_S = 2.0
"""Realtime: wall seconds of schedule a state may be ahead regardless of time (a world
catching up after falling behind; at least ``LOCKSTEP_SLACK`` ticks)."""
TIME_TOL = 1e-6
"""Relative tolerance between a state's ``t`` and ``tick * dt``."""


class TickGuard:
    """Whether a state's tick is plausible, from what one agent knows (pure).

    The world publishes tick k at simulation time ``k * dt``. After the last accepted
    state (tick ``k0``, received at wall time ``w0``), a state received at wall time
    ``w`` may carry a tick up to ``k0 + slack + rate * (w - w0)``: in lockstep
    ``rate = LOCKSTEP_TICKS_PER_S`` and ``slack = LOCKSTEP_SLACK``; in realtime
    ``rate = (1 + REALTIME_RATE_TOL) * speed / dt`` and ``slack`` is ``REALTIME_SLACK_S``
    of that schedule (at least ``LOCKSTEP_SLACK``). A state further ahead, or whose ``t``
    is not ``tick * dt``, is refused and the anchor stays where it was, so a forged state
    with tick 10^9 is dropped and the world's next state is accepted. The first state
    is accepted as it comes (nothing is known before it). A state whose tick is not newer
    than the last accepted one is a replay (the world publishes each tick once, in
    order), in both modes: refused, and the anchor stays.

    Control messages (:meth:`check_control`) are taken once each, in order: one whose
    ``seq`` is not above the last taken is a replay.

    Parameters
    ----------
    dt : float
        The scenario's time step (s).
    mode : str
        ``lockstep`` or ``realtime``.
    speed : float
        Realtime: simulation seconds per wall second.
    """

    def __init__(self, dt: float, mode: str = "lockstep", speed: float = 1.0) -> None:
        self.dt = dt
        if mode == "lockstep":
            self.rate, self.slack = LOCKSTEP_TICKS_PER_S, float(LOCKSTEP_SLACK)
        else:
            sched = speed / dt
            self.rate = (1.0 + REALTIME_RATE_TOL) * sched
            self.slack = max(float(LOCKSTEP_SLACK), REALTIME_SLACK_S * sched)
        self.tick: int | None = None
        self.wall = 0.0
        self.control_seq = -1
        """``seq`` of the last control message taken (-1: none yet)."""

    def limit(self, wall: float) -> float:
        """The highest plausible tick at wall time ``wall`` (inf before any state)."""
        if self.tick is None:
            return np.inf
        return self.tick + self.slack + self.rate * max(0.0, wall - self.wall)

    def check(self, tick: int, t: float, wall: float) -> str | None:
        """Accept a state (None; the anchor moves to it) or say why not (``time-mismatch``:
        ``t`` is not ``tick * dt``; ``tick-jump``: too far ahead; ``replay``: not newer
        than the last state accepted)."""
        if not abs(t - tick * self.dt) <= TIME_TOL * max(1.0, abs(t)):
            return "time-mismatch"
        if tick > self.limit(wall):
            return "tick-jump"
        if self.tick is not None and tick <= self.tick:
            return "replay"
        self.tick, self.wall = tick, wall
        return None

    def check_time(self, t: float, wall: float) -> str | None:
        """A control message at simulation time ``t``: None, or ``time-jump`` when ``t``
        is beyond the highest plausible tick's time."""
        if not t <= self.limit(wall) * self.dt:
            return "time-jump"
        return None

    def check_control(self, seq: int, t: float, wall: float) -> str | None:
        """Take a control message (None) or say why not: ``time-jump``
        (:meth:`check_time`), ``replay`` (its ``seq`` is not above the last one taken)."""
        why = self.check_time(t, wall)
        if why is not None:
            return why
        if seq <= self.control_seq:
            return "replay"
        self.control_seq = seq
        return None


INJECTS_MAX = 10_000
"""Live injection requests one agent remembers (their nonces); beyond, it refuses more."""


REPLAYED = "a replayed request"
"""How an agent's refusal of a request it has taken before begins (its ack's text)."""


class InjectRefused(Exception):
    """A live injection an agent does not take: ``reason`` is a short stable label
    (``replay``, ``budget``, ``outside-run``, ``fault``), the message says why in one line."""

    def __init__(self, reason: str, text: str) -> None:
        self.reason = reason
        super().__init__(text)


def outside_run(fields: dict[str, Any], duration: float) -> tuple[str, float] | None:
    """The first of ``at``, ``until`` and ``duration`` in ``fields`` that is a number
    outside ``[0, duration]`` (the run's duration, s), with its value; None when every
    one given is inside (a field that is not a number is left to the fault's own check).
    """
    for name in ("at", "until", "duration"):
        val = fields.get(name)
        if isinstance(val, int | float) and not isinstance(val, bool):
            x = float(val)
            if not 0.0 <= x <= duration:
                return name, x
    return None


class InjectCheck:
    """Which live injections one agent takes (pure).

    A request is taken once: its ``nonce`` is remembered (at most :data:`INJECTS_MAX`),
    and a request with a nonce seen before is a replay. Its fault must be one the
    scenario accepts for this agent (the rules of ``[[faults]]``), ``at`` defaulting to
    the agent's current simulation time and ``duration`` standing for ``until - at``;
    ``at``, ``until`` and ``duration`` must lie within the run (0 to its duration), so a
    fault that would start after the run's end is refused, never kept.

    Parameters
    ----------
    scen : Scenario
    duration : float
        The run's duration (s): ``run.duration``, or the command line's override.
    """

    def __init__(self, scen: Scenario, duration: float) -> None:
        self.scen, self.duration = scen, float(duration)
        self.nonces: set[int] = set()

    def check(self, req: Inject, agent: int, now: float) -> FaultSpec:
        """The fault ``req`` asks of ``agent`` at simulation time ``now`` (s), or
        :class:`InjectRefused`."""
        if req.nonce in self.nonces:
            raise InjectRefused("replay", f"{REPLAYED} (nonce {req.nonce} was taken "
                                          "before): refused")
        if len(self.nonces) >= INJECTS_MAX:
            raise InjectRefused("budget", f"this agent has taken {INJECTS_MAX} injection "
                                          "requests: no more")
        self.nonces.add(req.nonce)
        raw = dict(req.fault)
        raw["agent"] = agent
        raw.setdefault("at", now)
        out = outside_run(raw, self.duration)
        if out is not None:
            name, val = out
            where = "after the run's end" if val > self.duration else "before the run's start"
            raise InjectRefused("outside-run", f"fault.{name} = {val:g} s is {where}: the "
                                               f"run lasts {self.duration:g} s (at, until "
                                               "and duration must lie within it)")
        duration = raw.pop("duration", None)
        try:
            if duration is not None:
                if type(duration) not in (int, float):
                    raise InjectRefused("fault", "fault.duration must be a number of seconds")
                raw["until"] = float(raw["at"]) + float(duration)
            fault = parse_fault(raw, self.scen, source="inject", fld="fault")
        except (ScenarioError, TypeError, ValueError, OverflowError) as exc:
            raise InjectRefused("fault", str(exc)) from None
        why = live_loosening(fault, self.scen)
        if why is not None:
            raise InjectRefused("fault", why)
        return fault


class CrashDue(Exception):
    """A crash fault is due: the agent stops (alone in its process: the process is killed)."""


class History:
    """The rows of the last ``HISTORY_S`` simulation seconds of states (for measurement
    delays): only the rows some agent can see, not whole states (a 1,000-agent swarm
    would keep 30 s x 100 Hz x 16 kB = 48 MB per agent).

    Parameters
    ----------
    rows : ndarray of int, shape (r,)
        Scenario indices kept, increasing (one agent's own row and its neighbours', or
        the union of those of every agent of a hosting process).
    """

    def __init__(self, rows: NDArray[np.intp]) -> None:
        self.rows = np.asarray(rows, dtype=np.intp)
        self._states: collections.deque[tuple[float, FloatArray]] = collections.deque()

    @property
    def now(self) -> float:
        """Simulation time of the newest state kept (0 before any)."""
        return self._states[-1][0] if self._states else 0.0

    def observe(self, st: State) -> None:
        """Keep the rows of ``st`` and forget those older than ``HISTORY_S``."""
        self._states.append((st.t, st.positions[self.rows]))
        while self._states and self._states[0][0] < st.t - HISTORY_S:
            self._states.popleft()

    def at(self, t: float) -> FloatArray | None:
        """The kept rows (r, m) of the newest state no newer than ``t`` (None: none)."""
        for ts, rows in reversed(self._states):
            if ts <= t + 1e-12:
                return rows
        return None


class AgentController:
    """One agent's sensing, law and faults.

    Parameters
    ----------
    law : LocalLaw
        The agent's law without faults.
    run_id : str
        Carried in every command.
    index_of : dict of int to int
        Scenario id → index (dropout faults name neighbours by id).
    faults : list of FaultSpec
        Its scheduled faults (live ones are :meth:`add`\\ ed).
    max_age : float or None
        Data older than this (simulation s) counts as missing: no command.
    control : callable
        The control law (:func:`~driftswarm.theory.local.displacement_consensus`).
    view : callable, optional
        Called with what the sensor measured (at most every 0.05 s of simulation time).
    history : History, optional
        A history shared by the agents of one hosting process (it observes each state
        once for all of them; its rows hold this agent's own and its neighbours'). None:
        this agent keeps its own.
    """

    def __init__(self, law: LocalLaw, run_id: str, index_of: dict[int, int],
                 faults: list[FaultSpec], max_age: float | None = None,
                 control: ControlLaw = displacement_consensus, view: ViewLog | None = None,
                 history: History | None = None) -> None:
        self.law, self.run_id, self.max_age = law, run_id, max_age
        self.control, self.view = control, view
        self.id = law.agent
        self.m = law.rotation.shape[0]
        self.faults = AgentFaults(law, index_of, list(faults))
        self.seq = 0
        self.counts: collections.Counter[str] = collections.Counter()
        self._rows = np.array([law.index, *law.neighbours], dtype=np.intp)
        # for measurement delays: the rows this agent can see (itself, then its
        # neighbours in law order), at self._local in the history's rows
        self._own_history = history is None
        if history is None:
            self.history = History(self._rows)
            self._local = np.arange(len(self._rows), dtype=np.intp)
        else:
            self.history = history
            self._local = np.searchsorted(history.rows, self._rows).astype(np.intp)
            if not np.array_equal(history.rows[np.minimum(self._local, len(history.rows) - 1)],
                                  self._rows):
                raise ValueError(f"agent {law.agent}: the shared history lacks its rows")
        self._row_of = {j: c + 1 for c, j in enumerate(law.neighbours)} | {law.index: 0}
        self._neighbours = self._rows[1:]  # the base law's neighbour indices
        self._cmd_queue: collections.deque[tuple[float, FloatArray]] = collections.deque()
        self._view_last = -np.inf
        self.skipped = ""
        """Why the last :meth:`step` sent nothing (``frozen``, ``stale``, ``no-data``,
        ``lost``), or empty."""
        self.on_fault: Callable[[], None] | None = None
        """Called after a live fault is added (a host then steps this agent on its own)."""

    @property
    def now(self) -> float:
        """Simulation time of the newest state observed (0 before any)."""
        return self.history.now

    def add(self, fault: FaultSpec) -> None:
        """Add a live fault."""
        self.faults.add(fault)
        if self.on_fault is not None:
            self.on_fault()

    def observe(self, st: State) -> None:
        """Keep what this agent sees of a state (for measurement delays; a shared history
        is fed by its owner, once for all its agents)."""
        if self._own_history:
            self.history.observe(st)

    def _seen_at(self, t: float) -> FloatArray | None:
        """The rows this agent saw in the newest state no newer than ``t`` (own first,
        then neighbours in base-law order)."""
        rows = self.history.at(t)
        if rows is None:
            return None
        return rows if self._own_history else rows[self._local]

    def command(self, st: State, u: FloatArray, age: float) -> Command:
        """This agent's command ``u`` for ``st`` (data ``age`` old, sim s), numbered by its
        own counter (:attr:`seq`, one more per command made)."""
        self.seq += 1
        return Command(self.run_id, self.id, st.tick, st.t, u, age, self.seq)

    def step(self, st: State, age: float) -> Command | Garbage | None:
        """The agent's output for the newest state ``st``, its data ``age`` old (sim s).

        Returns
        -------
        Command, Garbage or None
            None when nothing is sent (silent, stale, lost, or not enough history for a
            delay), each counted in :attr:`counts`.

        Raises
        ------
        CrashDue
            When a crash fault is due.
        """
        t = st.t
        f = self.faults
        self.skipped = ""
        f.observe(t)
        if f.crash_due(t):
            raise CrashDue(f"crash fault at t={t:.3f}")
        if f.silent(t):
            self._skip("frozen")
            return None
        if self.max_age is not None and age > self.max_age:
            self._skip("stale")
            return None
        if not f.faults and self.view is None:
            # no fault scheduled or injected: the general path below, without its checks
            law, pos = self.law, st.positions
            measured = sense(law, pos[law.index], pos[self._neighbours])
            if law.body is None:
                return self.command(st, self.control(law, measured), age)
            inputs = self._inputs(st, law, self.control(law, _body_frame(law, measured)))
            return None if inputs is None else self.command(st, inputs, age)
        rogue = f.rogue(t, self.m)
        if rogue is not None:
            self.counts["rogue"] += 1
            if rogue.mode == "malformed":
                return Garbage(f.garbage(t))
            assert rogue.u is not None
            u = np.asarray(rogue.u, dtype=np.float64)
        else:
            out = self._faulted_u(st)
            if out is None:
                self._skip("no-data")
                return None
            u = out
        if f.lose(t):
            self._skip("lost")
            return None
        law = f.law(t) if self.law.body is not None else self.law
        if law.body is not None:
            inputs = self._inputs(st, law, u)
            if inputs is None:
                return None
            u = inputs
        return self.command(st, u, age)

    def _inputs(self, st: State, law: LocalLaw, u: FloatArray) -> FloatArray | None:
        """What the body takes for the law's ``u``: a unicycle's ``(v, ω)`` from its
        heading estimate (None, counted ``no-heading``, when the state has no headings),
        else ``u`` itself."""
        body = law.body
        if body is None or not body.maps_inputs:
            return u
        if st.headings is None:
            self._skip("no-heading")
            return None
        est = np.array([st.headings[law.index] + body.heading_bias])
        return unicycle_inputs(u[None, :], est, np.array([body.offset]))[0]

    def _skip(self, why: str) -> None:
        self.counts[why] += 1
        self.skipped = why

    def _faulted_u(self, st: State) -> FloatArray | None:
        """The faulted law's command at ``st``, with measurement noise and delays and
        command delays (None: no data old enough yet)."""
        t, f = st.t, self.faults
        law = f.law(t)
        d = f.delay(t, "measurements")
        if d > 0:
            seen = self._seen_at(t - d)
            if seen is None:
                return None
            own = seen[0]
            others = seen[[self._row_of[j] for j in law.neighbours]]
        else:
            own = st.positions[law.index]
            others = st.positions[list(law.neighbours)]
        measured = _body_frame(law, f.noisy(t, sense(law, own, others)))
        if self.view is not None and t - self._view_last >= 0.05 - 1e-12:
            self._view_last = t
            self.view(t, own, measured)
        u = self.control(law, measured)
        dc = f.delay(t, "commands")
        if dc <= 0:
            return u
        self._cmd_queue.append((t, u))
        ready = [c for c in self._cmd_queue if c[0] <= t - dc + 1e-12]
        if not ready:
            return None
        while self._cmd_queue and self._cmd_queue[0][0] < ready[-1][0]:
            self._cmd_queue.popleft()
        return ready[-1][1]


def _body_frame(law: LocalLaw, measured: FloatArray) -> FloatArray:
    """The measurements as the agent turns them into the world frame: ``R(b) ẑ`` for a
    unicycle sensing in its body frame (heading bias b), else as they are."""
    rot = None if law.body is None else law.body.measurement_rotation
    return measured if rot is None else np.asarray(measured @ rot.T, dtype=np.float64)


@dataclass
class HostStep:
    """What the agents of one hosting process send for one state.

    Attributes
    ----------
    rows : ndarray of int, shape (r,)
        Which hosted agents (positions in the host's order) send a command.
    garbage : list of (int, bytes)
        Agent id and the malformed bytes a rogue ``malformed`` agent sends instead.
    crashed : list of int
        Ids of the agents whose crash fault came due now (they stop for good).
    commands : list of Command or None
        Set when every hosted agent stepped through its own controller (the host's
        agents are not computed as one product): the commands those controllers made,
        one per row, each with its agent's own ``seq``.
    product : ndarray, shape (r, m), or None
        Set when the rows were computed as one product: their commands. Exactly one of
        ``commands`` and ``product`` is set.
    m : int
        Dimension of a command.

    A command is the body's input: a velocity (units / s), or a unicycle's ``(v, ω)``
    (units / s, rad / s).
    """

    rows: NDArray[np.intp]
    garbage: list[tuple[int, bytes]]
    crashed: list[int]
    commands: list[Command] | None
    product: FloatArray | None
    m: int

    @functools.cached_property
    def u(self) -> FloatArray:
        """The rows' commands, shape (r, m): the product, or the agents' own commands
        stacked on first use (a process of per-agent commands publishes them as they
        are and never asks)."""
        if self.product is not None:
            return self.product
        u = np.empty((len(self.commands or ()), self.m))
        for i, cmd in enumerate(self.commands or ()):
            u[i] = cmd.u
        return u


class HostController:
    """The agents of one hosting process, computed as one (pure).

    Every hosted agent keeps its own :class:`AgentController` (sensor, law, faults,
    counters). With several agents, those with no fault scheduled or injected, no view
    and the default law are evaluated together as one sparse product over the rows the
    host's agents sense (an agent alone steps through its own controller)::

        u = G p[rows] + c,   G_ki = Σ_j H_kj,  G_kj = -H_kj,  H_kj = (κμ_kj - ω_kj I) D_k

    (block rows k of the hosted agents, ``c_k = Σ_j ω_kj z*_kj``), which is each agent's
    own law ``u_k = Σ_j (κμ_kj - ω_kj I) D_k (p_k - p_j) + c_k`` (``D_k`` turned by
    ``R(b_k)`` for a unicycle sensing in its body frame); the unicycles' rows are then
    mapped to their inputs ``(v, ω)`` at once. An agent with faults
    steps through its own controller, so a fault changes that agent's commands only; a
    crash stops that agent and no other.

    Parameters
    ----------
    laws : list of LocalLaw
        The hosted agents' laws without faults, in host order.
    run_id : str
    index_of : dict of int to int
        Scenario id → index.
    faults : list of FaultSpec
        The scenario's faults (each agent takes its own).
    max_age : float or None
    control : callable
        The control law; only :func:`~driftswarm.theory.local.displacement_consensus` is
        evaluated as one product (another law steps each agent on its own).
    """

    def __init__(self, laws: list[LocalLaw], run_id: str, index_of: dict[int, int],
                 faults: list[FaultSpec], max_age: float | None = None,
                 control: ControlLaw = displacement_consensus) -> None:
        self.m = laws[0].rotation.shape[0]
        self.max_age = max_age
        rows = np.unique(np.concatenate([[law.index, *law.neighbours] for law in laws]))
        self.rows = rows.astype(np.intp)
        self.history = History(self.rows)
        self.ctls = [AgentController(law, run_id, index_of,
                                     [f for f in faults if f.agent == law.agent], max_age,
                                     control, history=self.history) for law in laws]
        self.ids = np.array([law.agent for law in laws], dtype=np.int64)
        self.batched = control is displacement_consensus and len(laws) > 1
        m, k = self.m, len(laws)
        r_idx: list[NDArray[np.intp]] = []
        c_idx: list[NDArray[np.intp]] = []
        vals: list[FloatArray] = []
        a_idx, b_idx = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
        self.offset = np.zeros((k, m))
        for h, law in enumerate(laws):
            ci = int(np.searchsorted(rows, law.index))
            diag = np.zeros((m, m))
            mrot = None if law.body is None else law.body.measurement_rotation
            sensor = law.sensor if mrot is None else mrot @ law.sensor
            for c, j in enumerate(law.neighbours):
                blk = (law.kappa_mu[c] - law.weights[c] * np.eye(m)) @ sensor
                diag += blk
                r_idx.append((h * m + a_idx).ravel())
                c_idx.append((int(np.searchsorted(rows, j)) * m + b_idx).ravel())
                vals.append(-blk.ravel())
            r_idx.append((h * m + a_idx).ravel())
            c_idx.append((ci * m + b_idx).ravel())
            vals.append(diag.ravel())
            self.offset[h] = law.offset
        # G in coordinate form, summed by np.bincount: a few lines where scipy.sparse
        # would cost every hosting process half a second of imports at startup
        self._g_rows = np.concatenate(r_idx).astype(np.intp)
        self._g_cols = np.concatenate(c_idx).astype(np.intp)
        self._g_vals = np.concatenate(vals)
        self._g_len = k * m
        self.crashed = np.zeros(k, dtype=bool)
        self._every = np.arange(k, dtype=np.intp)
        """Every hosted agent's row (a step's ``rows`` when they all send; read-only)."""
        self._every.flags.writeable = False
        self._uni = np.array([law.body is not None and law.body.maps_inputs for law in laws],
                             dtype=bool)
        """Hosted unicycles: their batched commands are mapped to ``(v, ω)``."""
        self._uni_index = np.array([law.index for law in laws], dtype=np.intp)[self._uni]
        self._uni_bias = np.array([law.body.heading_bias for law in laws
                                   if law.body is not None and law.body.maps_inputs])
        self._uni_offset = np.array([law.body.offset for law in laws
                                     if law.body is not None and law.body.maps_inputs])
        self.counts: collections.Counter[str] = collections.Counter()
        self._started = False
        self._own: set[int] = set()
        """Hosted agents stepped through their own controllers (faults, a view, another
        law), found at the first step and grown by live faults; not a loop per tick."""
        for h, ctl in enumerate(self.ctls):
            ctl.on_fault = functools.partial(self._own.add, h)

    def observe(self, st: State) -> None:
        """Keep what the hosted agents see of a state (once for all of them)."""
        self.history.observe(st)

    def law_u(self, st: State) -> FloatArray:
        """Every hosted agent's fault-free command at ``st``, shape (K, m), one product."""
        p = st.positions[self.rows].ravel()
        u = np.bincount(self._g_rows, weights=self._g_vals * p[self._g_cols],
                        minlength=self._g_len)
        return u.reshape(-1, self.m) + self.offset

    def step(self, st: State, age: float = 0.0, due: NDArray[np.bool_] | None = None
             ) -> HostStep:
        """The hosted agents' outputs for the newest state ``st``, data ``age`` old (sim s).

        ``due`` (shape (K,), realtime): only these agents compute now; the others are not
        stepped at all (their faults, counters and delay queues stay as they are).
        Default: every hosted agent (lockstep)."""
        t = st.t
        if not self._started:  # the first time each agent saw (a crash is never replayed)
            self._started = True
            for h, ctl in enumerate(self.ctls):
                ctl.faults.observe(t)
                if ctl.faults.faults or ctl.view is not None:
                    self._own.add(h)
        if not self.batched:
            return self._step_each(st, age, due)
        send = ~self.crashed if due is None else due & ~self.crashed
        own = sorted(h for h in self._own if send[h])
        u = self.law_u(st)
        if self._uni.any():
            if st.headings is None:
                send = send & ~self._uni
                self.counts["no-heading"] += 1
            else:
                u[self._uni] = unicycle_inputs(
                    u[self._uni], st.headings[self._uni_index] + self._uni_bias,
                    self._uni_offset)
        if self.max_age is not None and age > self.max_age and send.any():
            send = np.zeros_like(send)  # every agent's data is this old
            self.counts["stale"] += 1
        garbage: list[tuple[int, bytes]] = []
        crashed: list[int] = []
        for h in own:
            ctl = self.ctls[h]
            try:
                out = ctl.step(st, age)
            except CrashDue:
                self.crashed[h] = True
                send[h] = False
                crashed.append(ctl.id)
                continue
            if isinstance(out, Command):
                u[h] = out.u
                send[h] = True
            else:
                send[h] = False
                if isinstance(out, Garbage):
                    garbage.append((ctl.id, out.payload))
        rows = np.flatnonzero(send).astype(np.intp)
        return HostStep(rows, garbage, crashed, None, u[rows], self.m)

    def _step_each(self, st: State, age: float, due: NDArray[np.bool_] | None) -> HostStep:
        """:meth:`step` without the product: every sending agent through its own
        controller (one hosted agent, or a law other than displacement consensus)."""
        rows: list[int] = []
        commands: list[Command] = []
        garbage: list[tuple[int, bytes]] = []
        crashed: list[int] = []
        for h, ctl in enumerate(self.ctls):
            if self.crashed[h] or (due is not None and not due[h]):
                continue
            try:
                out = ctl.step(st, age)
            except CrashDue:
                self.crashed[h] = True
                crashed.append(ctl.id)
                continue
            if isinstance(out, Command):
                rows.append(h)
                commands.append(out)
            elif isinstance(out, Garbage):
                garbage.append((ctl.id, out.payload))
        every = len(rows) == len(self.ctls)
        return HostStep(self._every if every else np.array(rows, dtype=np.intp), garbage,
                        crashed, commands, None, self.m)


class Schedule:
    """When each agent of a realtime hosting process computes next (pure; wall seconds
    of a monotonic clock handed in).

    Agent k computes every ``period[k]`` wall seconds, its own rate, from a phase of
    ``k / K`` of its period after ``start`` (the hosted agents spread over the period,
    as independent processes would be). One thread serves them all: it wakes at the
    earliest due time, but at most once per ``resolution`` (default a tenth of the
    shortest period), and every agent due by then computes, so an agent computes at most
    ``resolution`` late and never more often than its rate. An agent that fell a whole
    period behind (a stalled process) skips to ``now + period`` instead of bursting.

    Parameters
    ----------
    period : ndarray, shape (K,)
        Each agent's wall period (s), > 0.
    start : float
        Monotonic wall time (s) of the schedule's origin.
    resolution : float, optional
        Shortest wall time between two wakes (s).
    """

    def __init__(self, period: FloatArray, start: float, resolution: float | None = None
                 ) -> None:
        self.period = np.asarray(period, dtype=np.float64)
        k = len(self.period)
        self.next = start + self.period * (np.arange(k) / max(k, 1))
        self.resolution = float(self.period.min()) / 10.0 if resolution is None \
            else resolution
        self.active = np.ones(k, dtype=bool)
        self._last = -np.inf

    def due(self, now: float) -> NDArray[np.bool_]:
        """The active agents due at ``now`` (shape (K,)); their next times move on."""
        self._last = now
        d = self.active & (self.next <= now)
        self.next[d] += self.period[d]
        behind = d & (self.next <= now)
        self.next[behind] = now + self.period[behind]
        return d

    def wake(self) -> float:
        """When to wake next (monotonic s; inf when no agent is active)."""
        if not self.active.any():
            return np.inf
        return max(float(self.next[self.active].min()), self._last + self.resolution)
