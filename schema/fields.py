"""Every key of a scenario file, as data: type, unit, default, limits and meaning.

One table owns these facts. The scenario reader (:mod:`driftswarm.schema.scenario`) and
the fault registry (:mod:`driftswarm.schema.faults`) take the allowed keys, the defaults
and the bounds from it (:meth:`driftswarm.schema.validate.Reader.read`), and the
documentation's scenario reference is generated from it, so what the docs say a key
accepts is what the reader checks. Checks that are not a bound (an id that must exist,
an edge that must not repeat) are done in code and stated here in words (:attr:`Key.also`).

This module is pure: it imports nothing else of the project.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

REQUIRED: Any = type("Required", (), {"__repr__": lambda self: "REQUIRED"})()
"""The default of a key that must be given."""

TYPE_DOCS = {
    "number": "an integer or a float, finite (a boolean is not a number)",
    "integer": "an integer (a float such as `1.0` is not one)",
    "string": "a string",
    "choice": "one of the strings listed",
    "vector": "a list of `dim` numbers",
    "rotation": "one angle in 2D (radians, counter-clockwise positive), a rotation vector "
                "`[rx, ry, rz]` (axis × angle, radians) in 3D, 0 in 1D",
    "table": "a TOML table",
    "array of tables": "TOML's `[[name]]` entries",
}
"""What each type of value is, as the reader checks it."""

TYPES = tuple(TYPE_DOCS)
"""The types a key may have (:data:`TYPE_DOCS`)."""


@dataclass(frozen=True)
class Key:
    """One key of one table of a scenario file.

    Attributes
    ----------
    name : str
        As written in the file.
    type : str
        One of :data:`TYPES`.
    doc : str
        What it means (one sentence or two).
    unit : str
        Its unit (``""``: none, a pure number or a name).
    default : Any
        The value when it is absent; :data:`REQUIRED` if it must be given; ``None`` if
        absence has a meaning of its own (``doc`` says which).
    low : float or None
        Lower bound of a number, an integer or (for ``high``) a vector's components.
    low_open : bool
        ``low`` itself excluded (``> low``) rather than allowed (``>= low``).
    high : float or None
        Upper bound (allowed): of a number; of every component's magnitude for a vector;
        of the angle's magnitude, or the rotation vector's norm, for a rotation.
    choices : tuple of str
        The allowed values of a ``choice``.
    also : str
        Further checks the reader makes in code, in words.
    """

    name: str
    type: str
    doc: str
    unit: str = ""
    default: Any = None
    low: float | None = None
    low_open: bool = False
    high: float | None = None
    choices: tuple[str, ...] = ()
    also: str = ""

    def __post_init__(self) -> None:
        if self.type not in TYPES:
            raise ValueError(f"{self.name}: unknown key type {self.type!r}")

    @property
    def required(self) -> bool:
        """Whether the key must be given."""
        return self.default is REQUIRED

    def limits(self) -> str:
        """The bounds and choices in words, e.g. ``> 0``, ``[0, 30]``, ``hold, zero``.

        Returns
        -------
        str
            ``""`` when the key has neither.
        """
        if self.choices:
            return ", ".join(self.choices)
        if self.type in ("vector", "rotation") and self.high is not None:
            what = "each component" if self.type == "vector" else "magnitude (norm in 3D)"
            return f"{what} ≤ {self.high:g}"
        lo, hi = self.low, self.high
        if lo is not None and hi is not None:
            return f"{'(' if self.low_open else '['}{lo:g}, {hi:g}]"
        if lo is not None:
            return f"{'>' if self.low_open else '≥'} {lo:g}"
        if hi is not None:
            return f"≤ {hi:g}"
        return ""

    def admits(self, values: NDArray[np.float64]) -> bool:
        """Whether every number of ``values`` is within this key's bounds (finite too).

        The bulk form of the bound checks of :meth:`~driftswarm.schema.validate.Reader.read`,
        for the readers' fast paths over whole lists.

        Parameters
        ----------
        values : ndarray of float64, any shape

        Returns
        -------
        bool
        """
        ok = bool(np.isfinite(values).all())
        if self.low is not None:
            ok = ok and bool((values > self.low).all() if self.low_open
                             else (values >= self.low).all())
        if self.high is not None:
            ok = ok and bool((np.abs(values) <= self.high).all())
        return ok


def _table(*keys: Key) -> dict[str, Key]:
    return {k.name: k for k in keys}


TOP = _table(
    Key("name", "string", "The scenario's name.", default=REQUIRED, also="non-empty"),
    Key("dim", "integer", "The dimension m of every position, velocity and command "
        "(sensor rotations exist in 2D and 3D only).", default=REQUIRED, low=1),
    Key("description", "string", "Free text.", default=""),
    Key("agents", "array of tables", "The agents, `[[agents]]` (below).", default=REQUIRED,
        also="at least 2"),
    Key("edges", "array of tables", "The sensing graph's edges, `[[edges]]` (below).",
        default=REQUIRED, also="at least 1; the graph must connect every agent"),
    Key("maneuver", "table", "A desired velocity for the whole formation (below); absent: "
        "none, the formation holds its shape."),
    Key("run", "table", "How the run is integrated and timed (below).", default={}),
    Key("faults", "array of tables", "Scheduled faults, `[[faults]]` (below).", default=[]),
    Key("bodies", "table", "What every agent's command drives (below); absent: the ideal "
        "integrator ṗ = u of the paper.", default={}),
)
"""The top level of a scenario file."""

AGENT = _table(
    Key("id", "integer", "The agent's id; edges and faults refer to it.", default=REQUIRED,
        low=0, also="unique"),
    Key("reference", "vector", "p*_i: the agent's place in the desired shape.",
        unit="units", default=REQUIRED),
    Key("sensor", "table", "The agent's own sensor (below); absent: an ideal one.",
        default={}),
    Key("initial", "vector", "p_i(0); absent: p*_i plus a seeded normal offset of "
        "standard deviation `run.initial_spread`.", unit="units"),
    Key("rate", "number", "The agent's control rate in realtime mode; absent: "
        "`run.agent_rate`.", unit="Hz (simulation time)", low=0.0, low_open=True),
    Key("body", "table", "The agent's own body: the keys of `[bodies]` but `sensing`, over "
        "the scenario's (a different `model` starts from that model's defaults)."),
)
"""One ``[[agents]]`` entry."""

SENSOR = _table(
    Key("scale", "number", "a_i: the agent measures every relative position scaled by it.",
        default=1.0, low=0.0, low_open=True),
    Key("rotation", "rotation", "The misalignment R_i of the agent's measurements.",
        unit="rad", default=0.0),
)
"""An agent's ``sensor = { ... }`` table: it measures ``a_i R_i (p_j - p_i)``."""

EDGE = _table(
    Key("tail", "integer", "One end, by agent id (z_k = p_tail - p_head).", default=REQUIRED,
        also="a known agent id, not the head"),
    Key("head", "integer", "The other end, by agent id.", default=REQUIRED,
        also="a known agent id; no edge twice, either way round"),
    Key("weight", "number", "ω_k.", default=1.0, low=0.0, low_open=True),
)
"""One ``[[edges]]`` entry: both ends sense each other."""

MANEUVER = _table(
    Key("velocity", "vector", "v*: the velocity the formation should move at.",
        unit="units/s", default=REQUIRED),
    Key("kappa", "number", "κ: normalises the motion parameters μ (for a given v* the "
        "closed loop is the same for every κ, so κ_critical / κ is the factor by which v* "
        "could grow before the formation loses stability).", default=1.0,
        also="non-zero"),
)
"""The ``[maneuver]`` table."""

MISSING_POLICIES = ("hold", "zero")

RUN = _table(
    Key("dt", "number", "Integration step.", unit="s (simulation)", default=0.01, low=0.0,
        low_open=True, also="at most run.duration"),
    Key("duration", "number", "Simulated time.", unit="s (simulation)", default=100.0,
        low=0.0, low_open=True),
    Key("seed", "integer", "Seed of the random initial offsets (`initial_spread`).", default=0,
        low=0),
    Key("initial_spread", "number", "Standard deviation of p(0) - p* for agents without "
        "`initial`.", unit="units", default=5.0, low=0.0),
    Key("agent_rate", "number", "Default control rate of the agents in realtime mode.",
        unit="Hz (simulation time)", default=50.0, low=0.0, low_open=True),
    Key("command_timeout", "number", "Lockstep: how long the world waits for a tick's "
        "commands before the `missing_command` policy applies; realtime: how long a live "
        "agent may send nothing before it is marked lost.", unit="s (wall)", default=2.0,
        low=0.0, low_open=True),
    Key("startup_timeout", "number", "How long the world waits for every agent to come up.",
        unit="s (wall)", default=30.0, low=0.0, low_open=True),
    Key("missing_command", "choice", "What a live agent with no fresh command gets: its "
        "last command (`hold`) or none (`zero`). A dead agent's body always stays put.",
        default="hold", choices=MISSING_POLICIES),
    Key("max_age", "number", "Realtime: neighbour data older than this counts as missing "
        "(the agent sends no command and counts it); absent: no limit.",
        unit="s (simulation)", low=0.0, low_open=True),
    Key("max_speed", "number", "The world saturates every command at this norm (counted); "
        "absent: no limit.", unit="units/s", low=0.0, low_open=True),
)
"""The ``[run]`` table."""

FAULT = _table(
    Key("agent", "integer", "The agent it happens to.", default=REQUIRED,
        also="a known agent id"),
    Key("kind", "choice", "What happens.", default=REQUIRED,
        also="one of the fault kinds (below)"),
    Key("at", "number", "When it starts.", unit="s (simulation)", default=REQUIRED, low=0.0),
    Key("until", "number", "When it ends; absent: at the end of the run.",
        unit="s (simulation)", also="later than `at`; two faults of one kind on one agent "
        "must not overlap"),
)
"""The keys every ``[[faults]]`` entry has; each kind adds its own (:data:`FAULT_KINDS`)."""

SCALE_MAX = 1e3
"""``scale``: the largest new gain a_i (finite but absurd values are refused)."""
ROTATION_MAX = 100.0
"""``rotation``: the largest misalignment (radians, or the rotation vector's norm)."""
VALUE_MAX = 1e6
"""``bias`` and ``rogue``: the largest magnitude of each component (units or units/s)."""
NOISE_STD_MAX = 1e3
"""``noise``: the largest standard deviation."""
DELAY_MAX_S = 30.0
"""``delay``: the longest delay (simulation s; an agent keeps 30 s of states)."""
RESTART_MAX_S = 1e6
"""``crash``: the longest ``restart_after`` (simulation s)."""
DELAY_TARGETS = ("measurements", "commands")
ROGUE_MODES = ("constant", "random", "malformed")
BODY_LIMITS = {"max_speed": "unicycle", "max_turn_rate": "unicycle",
               "max_accel": "velocity_tracking"}
"""``saturation``: the limits that can be switched on, and the body model each is for."""
BODY_PARAM_MAX = 1e6
"""``saturation`` and ``gain``: the largest value (as the scenario's body limits)."""

_SEED = Key("seed", "integer", "The fault's random stream (with the agent id).", default=0,
            low=0)

FAULT_KINDS: dict[str, dict[str, Key]] = {
    "scale": _table(Key("value", "number", "The new a_i.", default=REQUIRED, low=0.0,
                        low_open=True, high=SCALE_MAX)),
    "rotation": _table(Key("value", "rotation", "The new misalignment R_i.", unit="rad",
                           default=REQUIRED, high=ROTATION_MAX, also="dim 2 or 3")),
    "bias": _table(Key("value", "vector", "Added to every measurement.", unit="units",
                       default=REQUIRED, high=VALUE_MAX)),
    "noise": _table(Key("std", "number", "Standard deviation of the Gaussian noise added to "
                        "every measurement.", unit="units", default=REQUIRED, low=0.0,
                        low_open=True, high=NOISE_STD_MAX), _SEED),
    "dropout": _table(Key("neighbour", "integer", "The neighbour the agent stops seeing "
                          "(one way: a directed sensing graph).", default=REQUIRED,
                          also="a neighbour of the agent")),
    "delay": _table(Key("value", "number", "How late the agent's measurements (or commands) "
                        "are.", unit="s (simulation)", default=REQUIRED, low=0.0,
                        high=DELAY_MAX_S),
                    Key("target", "choice", "What is delayed.", default="measurements",
                        choices=DELAY_TARGETS)),
    "loss": _table(Key("probability", "number", "Probability that each outgoing command is "
                       "dropped.", default=REQUIRED, low=0.0, high=1.0), _SEED),
    "freeze": {},
    "crash": _table(Key("restart_after", "number", "The process is killed (an agent hosted "
                        "with others stops alone) and restarted this long after; absent: it "
                        "stays down.", unit="s (simulation)", low=0.0, low_open=True,
                        high=RESTART_MAX_S, also="a crash has no `until`")),
    "rogue": _table(Key("mode", "choice", "`constant`: sends `value` as its command; "
                        "`random`: seeded normal commands, each component scaled by "
                        "`value` (absent: 1); `malformed`: garbage bytes.", default="constant",
                        choices=ROGUE_MODES),
                    Key("value", "vector", "The command (`constant`: required) or the random "
                        "commands' scale (`random`).", unit="units/s", high=VALUE_MAX),
                    _SEED),
    "heading_bias": _table(Key("value", "number", "A unicycle's new heading bias b: its "
                               "heading estimate is θ + b.", unit="rad", default=REQUIRED,
                               low=-ROTATION_MAX, high=ROTATION_MAX)),
    "saturation": _table(Key("limit", "choice", "The body limit switched on (`max_speed` and "
                             "`max_turn_rate`: unicycles; `max_accel`: velocity tracking).",
                             default=REQUIRED, choices=tuple(BODY_LIMITS)),
                         Key("value", "number", "The limit's value (units/s, rad/s or "
                             "units/s²).", default=REQUIRED, low=0.0, low_open=True,
                             high=BODY_PARAM_MAX)),
    "gain": _table(Key("value", "number", "A velocity-tracking body's new inner-loop gain.",
                       unit="1/s", default=REQUIRED, low=0.0, low_open=True,
                       high=BODY_PARAM_MAX)),
}
"""Each fault kind's own keys, beyond :data:`FAULT`'s (the kinds' effects are in
:data:`driftswarm.schema.fault_kinds.FAULT_KINDS`)."""

BODY_MODELS = ("integrator", "unicycle", "velocity_tracking")
SENSING_FRAMES = ("world", "body")

BODIES = _table(
    Key("model", "choice", "`integrator`: ṗ = u; `unicycle` (2D): drives forward and turns, "
        "its formation point `offset` ahead of the axle; `velocity_tracking`: ṗ = v, "
        "v̇ = gain (u − v).", default="integrator", choices=BODY_MODELS),
    Key("sensing", "choice", "The frame a unicycle's sensor works in: `world` (the heading "
        "bias enters the actuation only) or `body` (it also rotates what it senses).",
        default="world", choices=SENSING_FRAMES),
    Key("offset", "number", "unicycle: how far ahead of the axle the formation point is.",
        unit="units", default=0.5, low=0.0, low_open=True, high=BODY_PARAM_MAX),
    Key("max_speed", "number", "unicycle: the |v| limit; absent: none.", unit="units/s",
        low=0.0, low_open=True, high=BODY_PARAM_MAX),
    Key("max_turn_rate", "number", "unicycle: the |ω| limit; absent: none.", unit="rad/s",
        low=0.0, low_open=True, high=BODY_PARAM_MAX),
    Key("gain", "number", "velocity_tracking: the inner loop's gain (required for that "
        "model).", unit="1/s", low=0.0, low_open=True, high=BODY_PARAM_MAX),
    Key("max_accel", "number", "velocity_tracking: the |v̇| limit; absent: none.",
        unit="units/s²", low=0.0, low_open=True, high=BODY_PARAM_MAX),
    Key("heading", "number", "unicycle: the initial heading θ(0).", unit="rad", default=0.0,
        low=-ROTATION_MAX, high=ROTATION_MAX),
    Key("heading_bias", "number", "unicycle: the heading estimate's bias b (the agent "
        "estimates θ + b).", unit="rad", default=0.0, low=-ROTATION_MAX, high=ROTATION_MAX),
)
"""``[bodies]``: every agent's body (an agent's ``body`` overrides it key by key)."""

SECTIONS: dict[str, dict[str, Key]] = {
    "": TOP, "agents": AGENT, "agents.sensor": SENSOR, "edges": EDGE, "maneuver": MANEUVER,
    "run": RUN, "faults": FAULT, "bodies": BODIES,
}
"""Every table of a scenario file by its dotted name (``""``: the top level)."""


def names(table: dict[str, Key]) -> tuple[str, ...]:
    """A table's key names, in order."""
    return tuple(table)
