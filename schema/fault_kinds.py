"""Fault kinds: one registry, and the validated :class:`FaultSpec`.

Each entry of :data:`FAULT_KINDS` says everything about one kind in one place: its
parameters and how they are validated, what it does to the agent's control law
(:class:`LawEffect`), what the agent process does while it is on
(:class:`AgentEffect`), and how a segment with it is predicted (:class:`Rule`). The
theory engine, the agent and the world act on those effects, never on kind names, so a
new kind whose effects exist already is one new entry here.

A fault is scheduled in a scenario's ``[[faults]]`` or injected live; both are validated
by :func:`parse_fault` with the same rules. Finite but absurd values are refused, with
the limit in the message: ``scale`` value ≤ :data:`SCALE_MAX`, ``rotation`` magnitude ≤
:data:`ROTATION_MAX` rad, ``bias`` and ``rogue`` components within ±:data:`VALUE_MAX`,
``noise`` std ≤ :data:`NOISE_STD_MAX`, ``delay`` ≤ :data:`DELAY_MAX_S` s, ``crash``
restart_after ≤ :data:`RESTART_MAX_S` s, ``heading_bias`` magnitude ≤ :data:`ROTATION_MAX`
rad, ``saturation`` and ``gain`` values in (0, :data:`BODY_PARAM_MAX`].

Body faults (:mod:`driftswarm.schema.bodies`): ``heading_bias`` sets a unicycle's heading
bias b while it is on (the agent's estimate is θ + value; a law effect); ``saturation``
switches one of its body's limits on (``limit = "max_speed"``, ``"max_turn_rate"`` or
``"max_accel"``, at ``value``) and ``gain`` steps a velocity-tracking body's inner-loop
gain to ``value``: both act in the world (:class:`BodyEffect`), on scheduled faults.
"""

from __future__ import annotations

import difflib
import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.validate import Reader, ScenarioError

FloatArray = NDArray[np.float64]

FAULT_COMMON = ("agent", "kind", "at", "until")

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


class _Edge(Protocol):
    @property
    def tail(self) -> int: ...
    @property
    def head(self) -> int: ...


class Scenario(Protocol):
    """What fault validation needs of a scenario (:class:`driftswarm.schema.scenario.Scenario`
    has it): its dimension, agent ids and edges."""

    @property
    def dim(self) -> int: ...
    @property
    def ids(self) -> list[int]: ...
    @property
    def edges(self) -> tuple[_Edge, ...]: ...


class LawEffect(enum.Enum):
    """What a fault changes in the agent's control law while it is on."""

    NONE = "none"
    SCALE = "scale"            # a_i := value
    ROTATION = "rotation"      # R_i := R(value)
    BIAS = "bias"              # every measurement + value
    DROP_LINK = "drop-link"    # the agent stops seeing one neighbour (directed graph)
    HEADING_BIAS = "heading-bias"  # a unicycle's heading estimate is θ + value


class BodyEffect(enum.Enum):
    """What a fault changes in the world's body while it is on."""

    NONE = "none"
    LIMIT = "limit"            # a body limit (speed, turn rate, acceleration) := value
    GAIN = "gain"              # the inner loop's gain := value


class AgentEffect(enum.Enum):
    """What the agent process does differently while a fault is on."""

    NONE = "none"
    NOISE = "noise"            # seeded Gaussian noise on every measurement
    DELAY = "delay"            # acts on old measurements, or sends its commands late
    LOSS = "loss"              # drops each outgoing command with a probability
    SILENT = "silent"          # sends nothing (freeze)
    ROGUE = "rogue"            # sends a command of its own choosing, or garbage
    CRASH = "crash"            # the process is killed (and restarted after a while)


class Rule(enum.Enum):
    """How the theory predicts a segment during which a fault is on."""

    LAW = "law"                # the faulted law's linear system
    UNCHANGED = "unchanged"    # zero-mean noise, delays and losses leave ṽ and p̃ as they were
    SILENT = "silent"          # u = 0 under the 'zero' policy (a pinned body); 'hold': none
    ROGUE = "rogue"            # constant: a leader at that command; random: none;
                               # malformed: as SILENT
    DOWN = "down"              # acts through the interval the agent is dead


Parse = Callable[[Reader, dict[str, Any], Scenario, str, int], dict[str, Any]]
"""``parse(rd, raw, scen, fld, agent) -> fields``: the kind's own fields, validated."""


@dataclass(frozen=True)
class FaultKind:
    """One fault kind.

    Attributes
    ----------
    name : str
        As written in ``kind = "..."``.
    fields : tuple of str
        Its own parameters (beyond ``agent``, ``kind``, ``at``, ``until``).
    parse : callable
        Validates those parameters (:data:`Parse`).
    describe : callable
        ``describe(fault) -> str``: the parameters in a few words.
    law, agent, rule
        Its effects: on the law, on the agent process, on the prediction.
    """

    name: str
    fields: tuple[str, ...]
    parse: Parse
    describe: Callable[[FaultSpec], str]
    law: LawEffect = LawEffect.NONE
    agent: AgentEffect = AgentEffect.NONE
    rule: Rule = Rule.LAW
    body: BodyEffect = BodyEffect.NONE


@dataclass(frozen=True)
class FaultSpec:
    """One fault on one agent (scheduled in ``[[faults]]`` or injected live).

    Attributes
    ----------
    agent : int
        Scenario id.
    kind : str
        A key of :data:`FAULT_KINDS`.
    at : float
        Simulation time it starts (s).
    until : float or None
        When it ends (s); None: until the end of the run.
    value : ndarray or None
        ``scale``: new a_i (shape ()); ``rotation``: new misalignment (radians in 2D,
        rotation vector in 3D); ``bias``: offset (m,); ``delay``: seconds (shape ());
        ``rogue`` constant: the command (m,); ``rogue`` random: its scale (m,).
    std : float
        ``noise``: standard deviation of the Gaussian added to each measurement.
    seed : int
        ``noise``, ``loss``, ``rogue``: random stream seed (with the agent id).
    neighbour : int or None
        ``dropout``: the neighbour id the agent stops seeing.
    target : str
        ``delay``: ``measurements`` or ``commands``.
    probability : float
        ``loss``: probability that each outgoing command is dropped.
    restart_after : float or None
        ``crash``: simulation seconds until the agent is restarted; None: it stays down.
    mode : str
        ``rogue``: ``constant``, ``random`` or ``malformed``.
    limit : str
        ``saturation``: which body limit is switched on (``max_speed``,
        ``max_turn_rate`` or ``max_accel``), to ``value``.
    """

    agent: int
    kind: str
    at: float
    until: float | None = None
    value: FloatArray | None = None
    std: float = 0.0
    seed: int = 0
    neighbour: int | None = None
    target: str = "measurements"
    probability: float = 0.0
    restart_after: float | None = None
    mode: str = "constant"
    limit: str = ""

    @property
    def info(self) -> FaultKind:
        """This fault's entry in :data:`FAULT_KINDS`."""
        return FAULT_KINDS[self.kind]

    def active(self, t: float) -> bool:
        """Whether the fault is on at simulation time t."""
        return self.at <= t and (self.until is None or t < self.until)

    def describe(self) -> str:
        """A short human-readable line."""
        extra = self.info.describe(self)
        span = f"t={self.at:g}" + (f"..{self.until:g}" if self.until is not None else "")
        return f"agent {self.agent}: {self.kind} {extra} ({span})".replace("  ", " ")

    def value_text(self) -> str:
        """``value`` rounded to 6 decimals, as a list (``none`` when absent)."""
        return "none" if self.value is None else str(np.round(self.value, 6).tolist())

    def to_dict(self) -> dict[str, Any]:
        """JSON/msgpack-ready form (inverse of :func:`parse_fault`)."""
        d: dict[str, Any] = {"agent": self.agent, "kind": self.kind, "at": self.at}
        if self.until is not None:
            d["until"] = self.until
        for key in self.info.fields:
            val = getattr(self, key)
            if val is None:
                continue
            d[key] = val.tolist() if isinstance(val, np.ndarray) else val
        return d


def _need(rd: Reader, raw: dict[str, Any], fld: str, key: str) -> Any:
    if key not in raw:
        raise rd.fail(f"{fld}.{key}", f"is required for a {raw['kind']} fault")
    return raw[key]


def _at_most(rd: Reader, val: float, fld: str, limit: float) -> float:
    """``val`` (a magnitude), or a ScenarioError naming the limit."""
    if not val <= limit:
        raise rd.fail(fld, f"must be at most {limit:g}, got {val:g}")
    return val


def _each_at_most(rd: Reader, vec: FloatArray, fld: str, limit: float) -> FloatArray:
    """``vec`` when every component's magnitude is at most ``limit``."""
    for i, x in enumerate(vec):
        if not abs(x) <= limit:
            raise rd.fail(f"{fld}[{i}]", f"must be within ±{limit:g}, got {x:g}")
    return vec


def _scale(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``value`` in (0, :data:`SCALE_MAX`]."""
    val = rd.number(_need(rd, raw, f, "value"), f"{f}.value", positive=True)
    return {"value": np.array(_at_most(rd, val, f"{f}.value", SCALE_MAX))}


def _rotation(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
              agent: int) -> dict[str, Any]:
    """An angle (2D) or rotation vector (3D) of magnitude at most :data:`ROTATION_MAX`."""
    val = _need(rd, raw, f, "value")
    if scen.dim == 3:
        vec = rd.vector(val, f"{f}.value", 3)
        _at_most(rd, float(np.linalg.norm(vec)), f"{f}.value (its norm)", ROTATION_MAX)
        return {"value": vec}
    if scen.dim != 2:
        raise rd.fail(f"{f}.kind", f"rotation faults need dim 2 or 3 (dim is {scen.dim})")
    if isinstance(val, list):
        raise rd.fail(f"{f}.value", "in 2D the rotation is one angle in radians")
    angle = rd.number(val, f"{f}.value")
    _at_most(rd, abs(angle), f"{f}.value (its magnitude)", ROTATION_MAX)
    return {"value": np.array(angle)}


def _bias(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``value``: dim components within ±:data:`VALUE_MAX`."""
    return {"value": _each_at_most(rd, rd.vector(_need(rd, raw, f, "value"), f"{f}.value",
                                                 scen.dim), f"{f}.value", VALUE_MAX)}


def _noise(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``std`` in (0, :data:`NOISE_STD_MAX`]."""
    std = rd.number(_need(rd, raw, f, "std"), f"{f}.std", positive=True)
    return {"std": _at_most(rd, std, f"{f}.std", NOISE_STD_MAX)}


def _dropout(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
             agent: int) -> dict[str, Any]:
    nb = rd.integer(_need(rd, raw, f, "neighbour"), f"{f}.neighbour")
    nbrs = {e.head if e.tail == agent else e.tail for e in scen.edges
            if agent in (e.tail, e.head)}
    if nb not in nbrs:
        raise rd.fail(f"{f}.neighbour", f"agent {agent} has no neighbour {nb} "
                                        f"(its neighbours: {sorted(nbrs)})")
    return {"neighbour": nb}


def _delay(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``value`` in [0, :data:`DELAY_MAX_S`] seconds, on ``target``."""
    value = np.array(_at_most(rd, rd.number(_need(rd, raw, f, "value"), f"{f}.value",
                                            nonneg=True), f"{f}.value", DELAY_MAX_S))
    target = raw.get("target", "measurements")
    if target not in DELAY_TARGETS:
        raise rd.fail(f"{f}.target", f"must be one of {', '.join(DELAY_TARGETS)}")
    return {"value": value, "target": target}


def _loss(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    p = rd.number(_need(rd, raw, f, "probability"), f"{f}.probability")
    if not 0.0 <= p <= 1.0:
        raise rd.fail(f"{f}.probability", f"must be within [0, 1], got {p:g}")
    return {"probability": p}


BODY_LIMITS = {"max_speed": "unicycle", "max_turn_rate": "unicycle",
               "max_accel": "velocity_tracking"}
"""``saturation``: the limits that can be switched on, and the body model each is for."""
BODY_PARAM_MAX = 1e6
"""``saturation`` and ``gain``: the largest value (as the scenario's body limits)."""


def _body_model(scen: Scenario, agent: int) -> str | None:
    """The agent's body model, when the scenario says (a full scenario does)."""
    agents = getattr(scen, "agents", None)
    if agents is None:
        return None
    return str(agents[scen.ids.index(agent)].body.model)


def _heading_bias(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
                  agent: int) -> dict[str, Any]:
    """``value``: the new heading bias b (rad) of a unicycle, magnitude ≤ ROTATION_MAX."""
    model = _body_model(scen, agent)
    if model is not None and model != "unicycle":
        raise rd.fail(f"{f}.kind", f"a heading_bias fault needs a unicycle body (agent "
                                   f"{agent}'s is {model})")
    val = rd.number(_need(rd, raw, f, "value"), f"{f}.value")
    _at_most(rd, abs(val), f"{f}.value (its magnitude)", ROTATION_MAX)
    return {"value": np.array(val)}


def _saturation(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
                agent: int) -> dict[str, Any]:
    """``limit`` (one of :data:`BODY_LIMITS`, for the agent's body) and its ``value`` > 0."""
    limit = _need(rd, raw, f, "limit")
    if limit not in BODY_LIMITS:
        raise rd.fail(f"{f}.limit", f"must be one of {', '.join(BODY_LIMITS)}, got {limit!r}")
    model = _body_model(scen, agent)
    if model is not None and model != BODY_LIMITS[limit]:
        raise rd.fail(f"{f}.limit", f"{limit} is a limit of {BODY_LIMITS[limit]} bodies; "
                                    f"agent {agent}'s body is {model}")
    val = rd.number(_need(rd, raw, f, "value"), f"{f}.value", positive=True)
    return {"limit": limit, "value": np.array(_at_most(rd, val, f"{f}.value", BODY_PARAM_MAX))}


def _gain(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``value``: the new inner-loop gain (1/s) of a velocity-tracking body, > 0."""
    model = _body_model(scen, agent)
    if model is not None and model != "velocity_tracking":
        raise rd.fail(f"{f}.kind", f"a gain fault needs a velocity_tracking body (agent "
                                   f"{agent}'s is {model})")
    val = rd.number(_need(rd, raw, f, "value"), f"{f}.value", positive=True)
    return {"value": np.array(_at_most(rd, val, f"{f}.value", BODY_PARAM_MAX))}


def _nothing(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
             agent: int) -> dict[str, Any]:
    return {}


def _crash(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    if "until" in raw:
        raise rd.fail(f"{f}.until", "a crash has no 'until': use restart_after (s) instead")
    if "restart_after" not in raw:
        return {}
    return {"restart_after": _at_most(rd, rd.number(raw["restart_after"], f"{f}.restart_after",
                                                    positive=True), f"{f}.restart_after",
                                      RESTART_MAX_S)}


def _rogue(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``mode``, and ``value`` (the command or its scale) within ±:data:`VALUE_MAX`."""
    mode = raw.get("mode", "constant")
    if mode not in ROGUE_MODES:
        raise rd.fail(f"{f}.mode", f"must be one of {', '.join(ROGUE_MODES)}")
    out: dict[str, Any] = {"mode": mode}
    if mode == "constant":
        out["value"] = rd.vector(_need(rd, raw, f, "value"), f"{f}.value", scen.dim)
    elif "value" in raw:
        out["value"] = rd.vector(raw["value"], f"{f}.value", scen.dim)
    if "value" in out:
        _each_at_most(rd, out["value"], f"{f}.value", VALUE_MAX)
    return out


FAULT_KINDS: dict[str, FaultKind] = {k.name: k for k in (
    FaultKind("scale", ("value",), _scale, lambda f: f"value={f.value_text()}",
              law=LawEffect.SCALE),
    FaultKind("rotation", ("value",), _rotation, lambda f: f"value={f.value_text()}",
              law=LawEffect.ROTATION),
    FaultKind("bias", ("value",), _bias, lambda f: f"value={f.value_text()}",
              law=LawEffect.BIAS),
    FaultKind("noise", ("std", "seed"), _noise, lambda f: f"std={f.std:g}",
              agent=AgentEffect.NOISE, rule=Rule.UNCHANGED),
    FaultKind("dropout", ("neighbour",), _dropout, lambda f: f"neighbour={f.neighbour}",
              law=LawEffect.DROP_LINK),
    FaultKind("delay", ("value", "target"), _delay,
              lambda f: f"{f.value_text()} s on {f.target}", agent=AgentEffect.DELAY,
              rule=Rule.UNCHANGED),
    FaultKind("loss", ("probability", "seed"), _loss, lambda f: f"p={f.probability:g}",
              agent=AgentEffect.LOSS, rule=Rule.UNCHANGED),
    FaultKind("freeze", (), _nothing, lambda f: "", agent=AgentEffect.SILENT,
              rule=Rule.SILENT),
    FaultKind("crash", ("restart_after",), _crash,
              lambda f: f"restart_after={f.restart_after}", agent=AgentEffect.CRASH,
              rule=Rule.DOWN),
    FaultKind("rogue", ("mode", "value", "seed"), _rogue, lambda f: f"mode={f.mode}",
              agent=AgentEffect.ROGUE, rule=Rule.ROGUE),
    FaultKind("heading_bias", ("value",), _heading_bias, lambda f: f"value={f.value_text()}",
              law=LawEffect.HEADING_BIAS),
    FaultKind("saturation", ("limit", "value"), _saturation,
              lambda f: f"{f.limit}={f.value_text()}", body=BodyEffect.LIMIT,
              rule=Rule.UNCHANGED),
    FaultKind("gain", ("value",), _gain, lambda f: f"value={f.value_text()}",
              body=BodyEffect.GAIN, rule=Rule.UNCHANGED),
)}
"""Every fault kind, by name."""


def parse_fault(raw: dict[str, Any], scen: Scenario, source: str = "<inject>",
                fld: str = "fault") -> FaultSpec:
    """Validate one fault (a ``[[faults]]`` table or a live injection) against a scenario.

    Parameters
    ----------
    raw : dict
        The table's fields.
    scen : Scenario
        Its agents, edges and dimension.
    source, fld : str
        File (or ``inject``) and dotted field name for error messages.

    Raises
    ------
    ScenarioError
        Also for a live injection (``source == "inject"``) of a kind that acts on the
        world's bodies (``saturation``, ``gain``): the world applies scheduled ones only.
    """
    fault = read_fault(Reader(source), raw, scen, fld)
    if source == "inject" and fault.info.body is not BodyEffect.NONE:
        raise ScenarioError(source, f"{fld}.kind", f"a {fault.kind} fault acts on the world's "
                                                   "bodies: schedule it in the scenario's "
                                                   "[[faults]] (a live injection reaches only "
                                                   "the agent)")
    return fault


def read_fault(rd: Reader, raw: Any, scen: Scenario, f: str) -> FaultSpec:
    """:func:`parse_fault` with a reader of its own (scenario files share theirs)."""
    if not isinstance(raw, dict):
        raise rd.fail(f, "must be a table")
    kind = raw.get("kind")
    if kind is None:
        raise rd.fail(f"{f}.kind", f"is required: one of {', '.join(FAULT_KINDS)}")
    if not isinstance(kind, str) or kind not in FAULT_KINDS:
        close = difflib.get_close_matches(str(kind), tuple(FAULT_KINDS), n=1, cutoff=0.6)
        hint = f"did you mean '{close[0]}'?" if close else f"use one of {', '.join(FAULT_KINDS)}"
        raise rd.fail(f"{f}.kind", f"unknown fault kind {kind!r}: {hint}")
    info = FAULT_KINDS[kind]
    rd.table(raw, f, FAULT_COMMON + info.fields)
    if "agent" not in raw:
        raise rd.fail(f"{f}.agent", "is required: an agent id")
    agent = rd.integer(raw["agent"], f"{f}.agent")
    if agent not in scen.ids:
        raise rd.fail(f"{f}.agent", f"names unknown agent id {agent}")
    if "at" not in raw:
        raise rd.fail(f"{f}.at", "is required: the simulation time (s) the fault starts")
    at = rd.number(raw["at"], f"{f}.at", nonneg=True)
    until = rd.number(raw["until"], f"{f}.until") if "until" in raw else None
    if until is not None and until <= at:
        raise rd.fail(f"{f}.until", f"must be later than at ({at:g}), got {until:g}")
    fields = info.parse(rd, raw, scen, f, agent)
    if "seed" in raw:
        fields["seed"] = rd.integer(raw["seed"], f"{f}.seed", minimum=0)
    return FaultSpec(agent=agent, kind=kind, at=at, until=until, **fields)


def check_overlaps(rd: Reader, faults: tuple[FaultSpec, ...]) -> None:
    """Two faults of the same kind on the same agent (and, for dropouts, the same
    neighbour) must not be on at the same time.

    Raises
    ------
    ScenarioError
        Naming the later of the two.
    """
    seen: dict[tuple[int, str], list[tuple[int, FaultSpec]]] = {}
    for k, flt in enumerate(faults):
        for j, other in seen.get((flt.agent, flt.kind), []):
            end_o = other.until if other.until is not None else math.inf
            end_f = flt.until if flt.until is not None else math.inf
            if flt.info.law is LawEffect.DROP_LINK and flt.neighbour != other.neighbour:
                continue
            if flt.at < end_o and other.at < end_f:
                raise rd.fail(f"faults[{k}]", f"overlaps faults[{j}] (same agent, same kind); "
                                              "end one before the other starts")
        seen.setdefault((flt.agent, flt.kind), []).append((k, flt))


__all__ = ["FAULT_KINDS", "AgentEffect", "BodyEffect", "FaultKind", "FaultSpec", "LawEffect", "Rule",
           "ScenarioError", "parse_fault"]
