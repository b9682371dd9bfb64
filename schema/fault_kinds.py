"""Fault kinds: one registry, and the validated :class:`FaultSpec`.

Each entry of :data:`FAULT_KINDS` says everything about one kind in one place: its
parameters and how they are validated, what it does to the agent's control law
(:class:`LawEffect`), what the agent process does while it is on
(:class:`AgentEffect`), and how a segment with it is predicted (:class:`Rule`). The
theory engine, the agent and the world act on those effects, never on kind names, so a
new kind whose effects exist already is one new entry here.

A fault is scheduled in a scenario's ``[[faults]]`` or injected live; both are validated
by :func:`parse_fault` with the same rules. Finite but absurd values are refused, with
the limit in the message. Each kind's keys, with their units, defaults and limits, are
data in :data:`driftswarm.schema.fields.FAULT_KINDS`, which the parsers here read.

Body faults (:mod:`driftswarm.schema.bodies`): ``heading_bias`` sets a unicycle's heading
bias b while it is on (the agent's estimate is θ + value; a law effect); ``saturation``
switches one of its body's limits on (``limit = "max_speed"``, ``"max_turn_rate"`` or
``"max_accel"``, at ``value``) and ``gain`` steps a velocity-tracking body's inner-loop
gain to ``value``: both act in the world (:class:`BodyEffect`). A live one reaches the
world as every live fault does, in the agent's announcement of it.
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

from driftswarm.schema import fields
from driftswarm.schema.fields import (
    DELAY_MAX_S,
    DELAY_TARGETS,
    NOISE_STD_MAX,
    RESTART_MAX_S,
    ROGUE_MODES,
    ROTATION_MAX,
    SCALE_MAX,
    VALUE_MAX,
)
from driftswarm.schema.validate import Reader, ScenarioError

FloatArray = NDArray[np.float64]

FAULT_COMMON = fields.names(fields.FAULT)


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
    BODY = "body"              # acts on the world's body: a gain enters the augmented
                               # system, a limit has no linear prediction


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


def _key(raw: dict[str, Any], name: str) -> fields.Key:
    """The table's entry for one key of this fault's kind."""
    return fields.FAULT_KINDS[raw["kind"]][name]


def _read(rd: Reader, raw: dict[str, Any], f: str, name: str, length: int = 0) -> Any:
    """One key of this fault's kind, read as the table says (required or defaulted)."""
    key = _key(raw, name)
    obj = _need(rd, raw, f, name) if key.required else raw.get(name, key.default)
    return rd.read(key, obj, f"{f}.{name}", length)


def _scale(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    return {"value": np.array(_read(rd, raw, f, "value"))}


def _rotation(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
              agent: int) -> dict[str, Any]:
    """An angle (2D) or rotation vector (3D) of magnitude at most the key's ``high``."""
    val = _need(rd, raw, f, "value")
    high = _key(raw, "value").high
    if scen.dim == 3:
        vec = rd.vector(val, f"{f}.value", 3)
        rd.at_most(float(np.linalg.norm(vec)), f"{f}.value (its norm)", high)
        return {"value": vec}
    if scen.dim != 2:
        raise rd.fail(f"{f}.kind", f"rotation faults need dim 2 or 3 (dim is {scen.dim})")
    if isinstance(val, list):
        raise rd.fail(f"{f}.value", "in 2D the rotation is one angle in radians")
    angle = rd.number(val, f"{f}.value")
    rd.at_most(abs(angle), f"{f}.value (its magnitude)", high)
    return {"value": np.array(angle)}


def _bias(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    return {"value": _read(rd, raw, f, "value", scen.dim)}


def _noise(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    return {"std": _read(rd, raw, f, "std")}


def _dropout(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
             agent: int) -> dict[str, Any]:
    nb = _read(rd, raw, f, "neighbour")
    nbrs = {e.head if e.tail == agent else e.tail for e in scen.edges
            if agent in (e.tail, e.head)}
    if nb not in nbrs:
        raise rd.fail(f"{f}.neighbour", f"agent {agent} has no neighbour {nb} "
                                        f"(its neighbours: {sorted(nbrs)})")
    return {"neighbour": nb}


def _delay(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    return {"value": np.array(_read(rd, raw, f, "value")), "target": _read(rd, raw, f, "target")}


def _loss(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    return {"probability": _read(rd, raw, f, "probability")}


BODY_LIMITS = fields.BODY_LIMITS
"""``saturation``: the limits that can be switched on, and the body model each is for."""


def _body_model(scen: Scenario, agent: int) -> str | None:
    """The agent's body model, when the scenario says (a full scenario does)."""
    agents = getattr(scen, "agents", None)
    if agents is None:
        return None
    return str(agents[scen.ids.index(agent)].body.model)


def _require_body(rd: Reader, scen: Scenario, agent: int, needed: str, fld: str,
                  what: str) -> None:
    """Refuse a body fault on an agent whose body is not ``needed`` (when the scenario
    says which it is): ``what`` names the fault (or its limit), ``fld`` the field."""
    model = _body_model(scen, agent)
    if model is not None and model != needed:
        raise rd.fail(fld, f"{what} needs a {needed} body (agent {agent}'s is {model})")


def _heading_bias(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
                  agent: int) -> dict[str, Any]:
    """``value``: the new heading bias b (rad) of a unicycle."""
    _require_body(rd, scen, agent, "unicycle", f"{f}.kind", "a heading_bias fault")
    return {"value": np.array(_read(rd, raw, f, "value"))}


def _saturation(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
                agent: int) -> dict[str, Any]:
    """``limit`` (one of :data:`BODY_LIMITS`, for the agent's body) and its ``value`` > 0."""
    limit = _read(rd, raw, f, "limit")
    _require_body(rd, scen, agent, BODY_LIMITS[limit], f"{f}.limit", f"the {limit} limit")
    return {"limit": limit, "value": np.array(_read(rd, raw, f, "value"))}


def _gain(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``value``: the new inner-loop gain (1/s) of a velocity-tracking body, > 0."""
    _require_body(rd, scen, agent, "velocity_tracking", f"{f}.kind", "a gain fault")
    return {"value": np.array(_read(rd, raw, f, "value"))}


def _nothing(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str,
             agent: int) -> dict[str, Any]:
    return {}


def _crash(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    if "until" in raw:
        raise rd.fail(f"{f}.until", "a crash has no 'until': use restart_after (s) instead")
    if "restart_after" not in raw:
        return {}
    return {"restart_after": _read(rd, raw, f, "restart_after")}


def _rogue(rd: Reader, raw: dict[str, Any], scen: Scenario, f: str, agent: int) -> dict[str, Any]:
    """``mode``, and ``value`` (the command, required when constant, or its scale)."""
    mode = _read(rd, raw, f, "mode")
    out: dict[str, Any] = {"mode": mode}
    if mode == "constant":
        _need(rd, raw, f, "value")
    if "value" in raw:
        out["value"] = _read(rd, raw, f, "value", scen.dim)
    return out


def _kind(name: str, parse: Parse, describe: Callable[[FaultSpec], str],
          **effects: Any) -> FaultKind:
    """A registry entry whose own keys are those of the table."""
    return FaultKind(name, fields.names(fields.FAULT_KINDS[name]), parse, describe, **effects)


FAULT_KINDS: dict[str, FaultKind] = {k.name: k for k in (
    _kind("scale", _scale, lambda f: f"value={f.value_text()}", law=LawEffect.SCALE),
    _kind("rotation", _rotation, lambda f: f"value={f.value_text()}", law=LawEffect.ROTATION),
    _kind("bias", _bias, lambda f: f"value={f.value_text()}", law=LawEffect.BIAS),
    _kind("noise", _noise, lambda f: f"std={f.std:g}", agent=AgentEffect.NOISE,
          rule=Rule.UNCHANGED),
    _kind("dropout", _dropout, lambda f: f"neighbour={f.neighbour}", law=LawEffect.DROP_LINK),
    _kind("delay", _delay, lambda f: f"{f.value_text()} s on {f.target}",
          agent=AgentEffect.DELAY, rule=Rule.UNCHANGED),
    _kind("loss", _loss, lambda f: f"p={f.probability:g}", agent=AgentEffect.LOSS,
          rule=Rule.UNCHANGED),
    _kind("freeze", _nothing, lambda f: "", agent=AgentEffect.SILENT, rule=Rule.SILENT),
    _kind("crash", _crash, lambda f: f"restart_after={f.restart_after}",
          agent=AgentEffect.CRASH, rule=Rule.DOWN),
    _kind("rogue", _rogue, lambda f: f"mode={f.mode}", agent=AgentEffect.ROGUE,
          rule=Rule.ROGUE),
    _kind("heading_bias", _heading_bias, lambda f: f"value={f.value_text()}",
          law=LawEffect.HEADING_BIAS),
    _kind("saturation", _saturation, lambda f: f"{f.limit}={f.value_text()}",
          body=BodyEffect.LIMIT, rule=Rule.BODY),
    _kind("gain", _gain, lambda f: f"value={f.value_text()}", body=BodyEffect.GAIN,
          rule=Rule.BODY),
)}
"""Every fault kind, by name."""


def live_loosening(fault: FaultSpec, scen: Scenario) -> str | None:
    """Why a *live* ``saturation`` or ``gain`` fault is refused, or None.

    A body's limits and inner-loop gain are the world's physics: an injection (which
    reaches the world only as the agent's own announcement) may tighten them, never
    loosen them. A ``saturation`` value must not exceed the scenario's limit of that
    body (any finite value tightens a body without one); a ``gain`` must not exceed the
    scenario's gain. Scheduled faults (the scenario's own ``[[faults]]``) are not held
    to this. The agent refuses such an injection in its acknowledgement, and the world
    drops such an announcement (both by this rule).
    """
    if fault.kind not in ("saturation", "gain") or fault.value is None:
        return None
    agents = getattr(scen, "agents", None)
    if agents is None:
        return None
    body = agents[scen.ids.index(fault.agent)].body
    value = float(fault.value)
    name = fault.limit if fault.kind == "saturation" else "gain"
    base = getattr(body, name)
    if base is not None and value > float(base):
        return (f"a live {fault.kind} may only tighten agent {fault.agent}'s body: {name} "
                f"{value:g} > the scenario's {float(base):g}")
    return None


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
    """
    return read_fault(Reader(source), raw, scen, fld)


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
    agent = int(rd.read(fields.FAULT["agent"], raw["agent"], f"{f}.agent"))
    if agent not in scen.ids:
        raise rd.fail(f"{f}.agent", f"names unknown agent id {agent}")
    if "at" not in raw:
        raise rd.fail(f"{f}.at", "is required: the simulation time (s) the fault starts")
    at = float(rd.read(fields.FAULT["at"], raw["at"], f"{f}.at"))
    until = rd.read(fields.FAULT["until"], raw["until"], f"{f}.until") if "until" in raw else None
    if until is not None and until <= at:
        raise rd.fail(f"{f}.until", f"must be later than at ({at:g}), got {until:g}")
    params = info.parse(rd, raw, scen, f, agent)
    if "seed" in raw:
        params["seed"] = int(_read(rd, raw, f, "seed"))
    return FaultSpec(agent=agent, kind=kind, at=at, until=until, **params)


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


__all__ = ["DELAY_MAX_S", "DELAY_TARGETS", "FAULT_KINDS", "NOISE_STD_MAX", "RESTART_MAX_S",
           "ROGUE_MODES", "ROTATION_MAX", "SCALE_MAX", "VALUE_MAX", "AgentEffect", "BodyEffect", "FaultKind",
           "FaultSpec", "LawEffect", "Rule", "ScenarioError", "parse_fault"]
