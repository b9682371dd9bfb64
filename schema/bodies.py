"""Bodies: what each agent's command drives (the scenario's ``[bodies]`` and ``body`` keys).

Every agent has a body; the default is the ideal integrator ``ṗ = u`` of the paper.
``[bodies]`` sets every agent's body, an agent's own ``body = {...}`` overrides it key
by key (a different ``model`` there starts from that model's defaults plus whichever
``[bodies]`` keys apply to it)::

    [bodies]
    model = "unicycle"        # "integrator" (default) | "unicycle" | "velocity_tracking"
    offset = 0.5              # unicycle: the controlled point is this far ahead (> 0)
    max_speed = 2.0           # unicycle: |v| limit (optional, > 0)
    max_turn_rate = 3.0       # unicycle: |ω| limit, rad/s (optional, > 0)
    gain = 4.0                # velocity_tracking: v' = gain (u - v), 1/s (> 0, required)
    max_accel = 5.0           # velocity_tracking: |v'| limit (optional, > 0)
    sensing = "world"         # "world" | "body": the frame a unicycle's sensor works in

    [[agents]]
    body = { heading = 0.3, heading_bias = 0.05 }   # unicycle: θ(0), estimate θ + b (rad)

- **unicycle** (2D only): state ``(x, y, θ)``, inputs ``(v, ω)``. The agent's formation
  point is its offset point ``q = (x, y) + offset (cos θ, sin θ)``, which is what is
  sensed, recorded and called its position; ``initial`` and ``reference`` are offset
  points. The agent maps its law's ``u`` to ``(v, ω)`` with its heading estimate ``θ + b``.
- **velocity_tracking** (any dimension): ``ṗ = v``, ``v̇ = gain (u - v)``, ``v(0) = 0``.
- ``sensing = "body"`` (scenario-wide): a unicycle measures in its body frame and turns
  the reading into the world frame with its heading estimate, so a heading bias also
  rotates what it senses. Integrator and velocity-tracking bodies have no heading: the
  key changes nothing for them.

Limits: ``offset`` and ``gain`` in (0, :data:`PARAM_MAX`], limits in (0, :data:`PARAM_MAX`],
``heading`` and ``heading_bias`` of magnitude at most :data:`ANGLE_MAX` rad.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from driftswarm.schema import fields
from driftswarm.schema.validate import Reader

MODELS = fields.BODY_MODELS
SENSING_FRAMES = fields.SENSING_FRAMES
MODEL_KEYS: dict[str, tuple[str, ...]] = {
    "integrator": (),
    "unicycle": ("offset", "max_speed", "max_turn_rate", "heading", "heading_bias"),
    "velocity_tracking": ("gain", "max_accel"),
}
"""The keys each model takes besides ``model``."""
BODIES_KEYS = fields.names(fields.BODIES)
BODY_KEYS = tuple(k for k in BODIES_KEYS if k != "sensing")
DEFAULT_OFFSET = float(fields.BODIES["offset"].default)
"""A unicycle's offset (units) when none is given."""
PARAM_MAX = fields.BODY_PARAM_MAX
"""The largest offset, gain or limit accepted (finite but absurd values are refused)."""
ANGLE_MAX = fields.ROTATION_MAX
"""The largest |heading| or |heading_bias| (radians)."""


@dataclass(frozen=True)
class BodySpec:
    """One agent's body.

    Attributes
    ----------
    model : str
        One of :data:`MODELS`.
    offset : float
        Unicycle: distance of the controlled point ahead of the axle (units).
    max_speed, max_turn_rate : float or None
        Unicycle: ``|v|`` (units / s) and ``|ω|`` (rad / s) limits; None: none.
    gain : float
        Velocity tracking: the inner loop's gain (1 / s).
    max_accel : float or None
        Velocity tracking: ``|v̇|`` limit (units / s²); None: none.
    heading : float
        Unicycle: initial heading θ(0) (rad).
    heading_bias : float
        Unicycle: the agent's heading estimate is ``θ + heading_bias`` (rad).
    """

    model: str = "integrator"
    offset: float = DEFAULT_OFFSET
    max_speed: float | None = None
    max_turn_rate: float | None = None
    gain: float = 0.0
    max_accel: float | None = None
    heading: float = 0.0
    heading_bias: float = 0.0

    @property
    def limited(self) -> bool:
        """Some limit (speed, turn rate, acceleration) is set."""
        return any(x is not None for x in (self.max_speed, self.max_turn_rate,
                                           self.max_accel))

    def to_dict(self) -> dict[str, Any]:
        """The body as a ``body = {...}`` table (inverse of :func:`read_bodies`)."""
        out: dict[str, Any] = {"model": self.model}
        for key in MODEL_KEYS[self.model]:
            val = getattr(self, key)
            if val is not None:
                out[key] = val
        return out


INTEGRATOR = BodySpec()
"""The default body: ``ṗ = u``."""


def _value(rd: Reader, key: str, raw: Any, fld: str) -> float:
    """One body parameter, validated against its bounds."""
    if key in ("heading", "heading_bias"):
        val = rd.number(raw, fld)
        if not abs(val) <= ANGLE_MAX:
            raise rd.fail(fld, f"must be within ±{ANGLE_MAX:g} rad, got {val:g}")
        return val
    val = rd.number(raw, fld, positive=True)
    if not val <= PARAM_MAX:
        raise rd.fail(fld, f"must be at most {PARAM_MAX:g}, got {val:g}")
    return val


def _model(rd: Reader, raw: Any, fld: str, dim: int) -> str:
    if not isinstance(raw, str) or raw not in MODELS:
        raise rd.fail(fld, f"unknown body model {raw!r}: use one of {', '.join(MODELS)}")
    if raw == "unicycle" and dim != 2:
        raise rd.fail(fld, f"a unicycle moves in the plane: it needs dim = 2 (dim is {dim}); "
                           "use velocity_tracking or integrator")
    return raw


def _check_keys(rd: Reader, table: dict[str, Any], model: str, fld: str) -> None:
    for key in table:
        if key in ("model", "sensing") or key in MODEL_KEYS[model]:
            continue
        owner = [m for m, ks in MODEL_KEYS.items() if key in ks]
        raise rd.fail(f"{fld}.{key}", f"applies to {owner[0]} bodies only, not {model}: "
                                      "remove it or change the model")


def _build(rd: Reader, model: str, params: dict[str, tuple[Any, str]]) -> BodySpec:
    """A body of ``model`` from its parameters (value, field name)."""
    vals = {k: _value(rd, k, raw, fld) for k, (raw, fld) in params.items()
            if k in MODEL_KEYS[model]}
    if model == "velocity_tracking" and "gain" not in vals:
        where = params.get("model", (None, "bodies.model"))[1].rsplit(".", 1)[0]
        raise rd.fail(f"{where}.gain", "is required for a velocity_tracking body: the inner "
                                       "loop's gain in 1/s (> 0)")
    return BodySpec(model=model, **vals)


def read_bodies(rd: Reader, raw_bodies: Any, raw_agents: list[Any],
                dim: int) -> tuple[list[BodySpec], str]:
    """Every agent's body from ``[bodies]`` and each ``[[agents]]`` entry's ``body``.

    Parameters
    ----------
    rd : Reader
    raw_bodies : Any
        The parsed ``[bodies]`` table (``{}`` when absent).
    raw_agents : list
        The parsed ``[[agents]]`` entries (already validated but for ``body``).
    dim : int

    Returns
    -------
    bodies : list of BodySpec
        One per agent, file order (agents without a body of their own share one object).
    sensing : str
        One of :data:`SENSING_FRAMES`.

    Raises
    ------
    ScenarioError
        At the first bad key or value.
    """
    tb = rd.table(raw_bodies, "bodies", BODIES_KEYS)
    sensing = tb.get("sensing", "world")
    if not isinstance(sensing, str) or sensing not in SENSING_FRAMES:
        raise rd.fail("bodies.sensing", f"must be one of {', '.join(SENSING_FRAMES)}, got "
                                        f"{sensing!r}")
    model = _model(rd, tb.get("model", "integrator"), "bodies.model", dim)
    _check_keys(rd, tb, model, "bodies")
    defaults = {k: (v, f"bodies.{k}") for k, v in tb.items() if k != "sensing"}
    default = _build(rd, model, defaults)
    out: list[BodySpec] = []
    for i, ra in enumerate(raw_agents):
        own = ra.get("body") if isinstance(ra, dict) else None
        if own is None:
            out.append(default)
            continue
        fld = f"agents[{i}].body"
        rd.table(own, fld, BODY_KEYS)
        amodel = _model(rd, own.get("model", model), f"{fld}.model", dim) \
            if "model" in own else model
        _check_keys(rd, own, amodel, fld)
        params = {k: v for k, v in defaults.items() if k in MODEL_KEYS[amodel]}
        params.update({k: (v, f"{fld}.{k}") for k, v in own.items()})
        params.setdefault("model", (amodel, f"{fld}.model"))
        out.append(_build(rd, amodel, params))
    return out, sensing
