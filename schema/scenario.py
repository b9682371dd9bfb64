"""Scenario files (TOML): loading and strict validation.

A scenario describes a formation once: agents with reference positions and sensors,
an edge list with weights, an optional maneuver and the run settings. Validation is
strict: every problem raises :class:`ScenarioError` naming the file, the field and the
fix, and the command line turns it into one line and exit code 2.

This module is pure (tomllib and numpy) and imports nothing else of the project. Checks
that need the mathematics (can the maneuver be designed for this formation?) are made by
:func:`driftswarm.theory.model.check_scenario`, with the same kind of error.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema import fields
from driftswarm.schema.bodies import INTEGRATOR, SENSING_FRAMES, BodySpec, read_bodies
from driftswarm.schema.fault_kinds import FaultSpec, check_overlaps, read_fault
from driftswarm.schema.fields import names
from driftswarm.schema.validate import Reader, ScenarioError

FloatArray = NDArray[np.float64]

TOP_KEYS = names(fields.TOP)
AGENT_KEYS = names(fields.AGENT)
SENSOR_KEYS = names(fields.SENSOR)
EDGE_KEYS = names(fields.EDGE)
MANEUVER_KEYS = names(fields.MANEUVER)
RUN_KEYS = names(fields.RUN)
MISSING_POLICIES = fields.MISSING_POLICIES


@dataclass(frozen=True)
class AgentSpec:
    """One agent of a scenario.

    Attributes
    ----------
    id : int
        The scenario id (edges refer to it).
    reference : ndarray, shape (m,)
        ``p*_i``.
    scale : float
        Sensor scale ``a_i > 0``.
    rotation : ndarray
        Misalignment: shape () in 1D/2D (radians), (3,) rotation vector in 3D.
    initial : ndarray, shape (m,) or None
    rate : float or None
        Control rate override (Hz) for realtime mode.
    body : BodySpec
        The agent's body (:mod:`driftswarm.schema.bodies`; an ideal integrator unless
        ``[bodies]`` or its own ``body`` says otherwise).
    """

    id: int
    reference: FloatArray
    scale: float
    rotation: FloatArray
    initial: FloatArray | None
    rate: float | None
    body: BodySpec = INTEGRATOR


@dataclass(frozen=True)
class EdgeSpec:
    """An edge ``(tail, head)`` by agent id, with weight ω > 0."""

    tail: int
    head: int
    weight: float


@dataclass(frozen=True)
class ManeuverSpec:
    """Desired velocity v* (shape (m,)) and optional gain κ."""

    velocity: FloatArray
    kappa: float | None


@dataclass(frozen=True)
class RunSpec:
    """Runtime settings: the ``[run]`` table (defaults, units and limits in
    :data:`driftswarm.schema.fields.RUN`).

    Attributes
    ----------
    dt : float
        Integration step (s of simulation time).
    duration : float
        Simulated time (s).
    seed : int
    initial_spread : float
        Std. dev. of the seeded random offset added to ``p*`` when no ``initial`` is given.
    agent_rate : float
        Default control rate (Hz) of agents in realtime mode.
    command_timeout : float
        Lockstep: wall seconds the world waits for a tick's commands before applying the
        ``missing_command`` policy.
    startup_timeout : float
        Wall seconds for all agents to come up.
    missing_command : str
        ``"hold"`` (last command) or ``"zero"``, for a live agent with no fresh command.
        A dead agent (liveliness token gone) always gets zero: its body stays put.
    max_age : float or None
        Realtime: neighbour data older than this (simulation s) counts as missing; the
        agent then sends no command and counts it.
    max_speed : float or None
        Commands are saturated at this norm by the world (counted).
    """

    dt: float = fields.RUN["dt"].default
    duration: float = fields.RUN["duration"].default
    seed: int = fields.RUN["seed"].default
    initial_spread: float = fields.RUN["initial_spread"].default
    agent_rate: float = fields.RUN["agent_rate"].default
    command_timeout: float = fields.RUN["command_timeout"].default
    startup_timeout: float = fields.RUN["startup_timeout"].default
    missing_command: str = fields.RUN["missing_command"].default
    max_age: float | None = fields.RUN["max_age"].default
    max_speed: float | None = fields.RUN["max_speed"].default


@dataclass(frozen=True)
class Scenario:
    """A validated scenario.

    Attributes
    ----------
    name : str
    dim : int
        m.
    agents : tuple of AgentSpec
        In file order; index i of every stacked vector is ``agents[i]``.
    edges : tuple of EdgeSpec
        In file order.
    maneuver : ManeuverSpec or None
    run : RunSpec
    faults : tuple of FaultSpec
        Scheduled faults, in file order.
    path : str
        Where it was read from.
    source : str
        The TOML text as read.
    sensing : str
        ``"world"`` (default) or ``"body"``: the frame a unicycle's sensor works in
        (:mod:`driftswarm.schema.bodies`).
    """

    name: str
    dim: int
    agents: tuple[AgentSpec, ...]
    edges: tuple[EdgeSpec, ...]
    maneuver: ManeuverSpec | None
    run: RunSpec
    faults: tuple[FaultSpec, ...] = ()
    path: str = ""
    source: str = ""
    description: str = ""
    sensing: str = "world"
    _index: dict[int, int] = field(default_factory=dict, repr=False, compare=False)

    @property
    def n(self) -> int:
        """Number of agents."""
        return len(self.agents)

    @property
    def ids(self) -> list[int]:
        """Agent ids in file order."""
        return [a.id for a in self.agents]

    @property
    def has_bodies(self) -> bool:
        """Some agent's body is not an ideal integrator."""
        return any(a.body.model != "integrator" for a in self.agents)

    def index_of(self, agent_id: int) -> int:
        """Position of an agent id in file order (KeyError if unknown)."""
        return self._index[agent_id]

    def reference(self) -> FloatArray:
        """``p*`` as an (n, m) array."""
        return np.array([a.reference for a in self.agents], dtype=np.float64).reshape(self.n, self.dim)

    def edge_arrays(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """Tail and head indices of every edge, in file order: two arrays of shape (|E|,)."""
        pairs = np.array(self.edge_indices(), dtype=np.int64).reshape(-1, 2)
        return pairs[:, 0].copy(), pairs[:, 1].copy()

    def edge_indices(self) -> list[tuple[int, int]]:
        """Edges as ``(tail_index, head_index)`` pairs in file order."""
        return [(self._index[e.tail], self._index[e.head]) for e in self.edges]

    def initial_positions(self) -> FloatArray:
        """``p(0)``, shape (n, m): ``initial`` where given, else ``p*`` plus a seeded offset."""
        rng = np.random.default_rng(self.run.seed)
        offsets = rng.normal(0.0, self.run.initial_spread, size=(self.n, self.dim))
        out = self.reference() + offsets
        for i, a in enumerate(self.agents):
            if a.initial is not None:
                out[i] = a.initial
        return out


def with_sensors(scen: Scenario, scales: NDArray[np.float64],
                 rotations: NDArray[np.float64]) -> Scenario:
    """The scenario with every agent's sensor replaced.

    Parameters
    ----------
    scales : ndarray, shape (n,)
        ``a_i > 0``.
    rotations : ndarray
        Shape (n,) of angles (radians) in 1D/2D, (n, 3) rotation vectors in 3D.
    """
    agents = tuple(replace(a, scale=float(sc), rotation=np.array(r, dtype=np.float64))
                   for a, sc, r in zip(scen.agents, scales, rotations, strict=True))
    return replace(scen, agents=agents, source="", path="")


def with_body_parameters(scen: Scenario, gain: float | None,
                         heading_biases: NDArray[np.float64]) -> Scenario:
    """The scenario with every velocity-tracking body's inner-loop gain set to ``gain``
    (1/s; None: kept) and every unicycle's heading bias to its entry of
    ``heading_biases`` (rad, shape (n,)); other bodies are unchanged."""
    agents = []
    for a, b in zip(scen.agents, heading_biases, strict=True):
        body = a.body
        if body.model == "velocity_tracking" and gain is not None:
            body = replace(body, gain=float(gain))
        elif body.model == "unicycle":
            body = replace(body, heading_bias=float(b))
        agents.append(replace(a, body=body))
    return replace(scen, agents=tuple(agents), source="", path="")


def scenario_to_toml(scen: Scenario) -> str:
    """A scenario as TOML text that :func:`parse_scenario` reads back to the same
    scenario (floats written exactly)."""
    import rtoml

    doc: dict[str, Any] = {"name": scen.name, "dim": scen.dim}
    if scen.description:
        doc["description"] = scen.description
    agents = []
    for a in scen.agents:
        rot = a.rotation.tolist() if scen.dim == 3 else float(a.rotation)
        entry: dict[str, Any] = {"id": a.id, "reference": a.reference.tolist(),
                                 "sensor": {"scale": a.scale, "rotation": rot}}
        if a.initial is not None:
            entry["initial"] = a.initial.tolist()
        if a.rate is not None:
            entry["rate"] = a.rate
        if a.body != INTEGRATOR:
            entry["body"] = a.body.to_dict()
        agents.append(entry)
    doc["agents"] = agents
    doc["edges"] = [{"tail": e.tail, "head": e.head, "weight": e.weight} for e in scen.edges]
    if scen.maneuver is not None:
        doc["maneuver"] = {"velocity": scen.maneuver.velocity.tolist()}
        if scen.maneuver.kappa is not None:
            doc["maneuver"]["kappa"] = scen.maneuver.kappa
    doc["run"] = {k: v for k, v in vars(scen.run).items() if v is not None}
    if scen.faults:
        doc["faults"] = [f.to_dict() for f in scen.faults]
    if scen.sensing != SENSING_FRAMES[0]:
        doc["bodies"] = {"sensing": scen.sensing}
    return str(rtoml.dumps(doc))


MAX_SCENARIO_BYTES = 256 * 1024 * 1024
"""Largest scenario file read (256 MiB, about 1.5 million agents with their edges and
sensors); checked before parsing, so that a wrong file is refused without reading it."""


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file (at most :data:`MAX_SCENARIO_BYTES`).

    Raises
    ------
    ScenarioError
        On any problem, including a missing, unreadable or too large file and TOML
        syntax errors.
    """
    p = str(path)
    too_big = ScenarioError(p, "(file)", f"larger than {MAX_SCENARIO_BYTES // 2**20} MiB, the "
                            "limit of a scenario file: is this the right file?")
    try:
        with Path(path).open("rb") as fh:
            if Path(path).is_file() and Path(path).stat().st_size > MAX_SCENARIO_BYTES:
                raise too_big
            raw = fh.read(MAX_SCENARIO_BYTES + 1)  # bounded: a pipe or a growing file too
    except OSError as exc:
        raise ScenarioError(p, "(file)", f"cannot read: {exc.strerror or exc}") from exc
    if len(raw) > MAX_SCENARIO_BYTES:
        raise too_big
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ScenarioError(p, "(file)", f"not UTF-8 text (byte {exc.start}): a scenario is "
                            "a TOML file") from exc
    return parse_scenario(text, p)


def override_run(scen: Scenario, **values: Any) -> Scenario:
    """``scen`` with ``[run]`` settings given on the command line (None: not given),
    checked by the same rules as the file's ``[run]`` table.

    Parameters
    ----------
    scen : Scenario
    **values
        ``[run]`` keys (``duration=5.0``, ``max_speed=...``).

    Raises
    ------
    ScenarioError
        Naming the command-line option, the field and the rule, e.g.
        ``--duration -5: run.duration: must be > 0, got -5.0``.
    """
    given = {k: v for k, v in values.items() if v is not None}
    if not given:
        return scen
    raw = {k: v for k, v in vars(scen.run).items() if v is not None}
    raw.update(given)
    options = " ".join(f"--{k.replace('_', '-')} {v!r}" for k, v in given.items())
    return replace(scen, run=_read_run(Reader(options), raw))


def parse_scenario(text: str, path: str = "<string>") -> Scenario:
    """Validate scenario TOML text (see :func:`load_scenario`).

    Sections are checked in this order, each stopping at its first problem: the top-level
    keys, ``name``/``description``/``dim``, ``[[agents]]``, ``[[edges]]`` (and that they
    connect every agent), ``[maneuver]``, ``[run]``, ``[bodies]`` and each agent's
    ``body``, ``[[faults]]``.
    """
    rd = Reader(path)
    doc = _parse_toml(text, path)
    name, description, dim = _read_header(rd, doc)
    fast = _agents_fast(doc["agents"], dim)
    agents, index = fast if fast is not None else _read_agents(rd, doc["agents"], dim)
    edges = _edges_fast(doc["edges"], index)
    if edges is None:
        edges = _read_edges(rd, doc["edges"], index)
    _check_connected(rd, len(agents), [(index[e.tail], index[e.head]) for e in edges],
                     [a.id for a in agents])
    maneuver = _read_maneuver(rd, doc["maneuver"], dim) if "maneuver" in doc else None
    run = _read_run(rd, doc.get("run", {}))
    sensing = "world"
    if "bodies" in doc or any(type(ra) is dict and "body" in ra for ra in doc["agents"]):
        bodies, sensing = read_bodies(rd, doc.get("bodies", {}), doc["agents"], dim)
        agents = [replace(a, body=b) if b is not a.body else a
                  for a, b in zip(agents, bodies, strict=True)]
    scen = Scenario(name=name, dim=dim, agents=tuple(agents), edges=tuple(edges),
                    maneuver=maneuver, run=run, path=path, source=text,
                    description=description, sensing=sensing, _index=index)
    return replace(scen, faults=_read_faults(rd, doc.get("faults", []), scen))


def _read_header(rd: Reader, doc: dict[str, Any]) -> tuple[str, str, int]:
    """The top-level keys, then ``name``, ``description`` and ``dim``."""
    rd.table(doc, "", TOP_KEYS)
    for req in ("name", "dim", "agents", "edges"):
        if req not in doc:
            raise rd.fail(req, "is required")
    name = doc["name"]
    if not isinstance(name, str) or not name.strip():
        raise rd.fail("name", "must be a non-empty string")
    description = doc.get("description", "")
    if not isinstance(description, str):
        raise rd.fail("description", "must be a string")
    dim = int(rd.read(fields.TOP["dim"], doc["dim"], "dim"))
    return name, description, dim


_NUMBER = (int, float)  # ``type(x) in _NUMBER``: a bool is neither


def _agents_fast(raw_agents: Any, dim: int) -> tuple[list[AgentSpec], dict[int, int]] | None:
    """``[[agents]]`` as :func:`_read_agents` reads them, checked in bulk, or None.

    The fast path of a well-formed file (a 10⁵-agent scenario in a tenth of the time):
    the same checks (allowed keys, integer ids ≥ 0 without duplicates, ``dim`` finite
    numbers per vector, a finite scale > 0, a finite rotation angle, 0 in 1D, a finite
    rate > 0), done on whole lists. Any entry that is not plainly valid, and every 3D
    scenario (rotation vectors), returns None: :func:`_read_agents` then reads the file
    agent by agent and names the first bad field. References (and initial positions)
    are rows of one array.
    """
    if type(raw_agents) is not list or len(raw_agents) < 2 or dim not in (1, 2):
        return None
    allowed, sensor_keys = frozenset(AGENT_KEYS), frozenset(SENSOR_KEYS)
    min_id = fields.AGENT["id"].low or 0
    ids: list[int] = []
    refs: list[Any] = []
    scales: list[Any] = []
    rots: list[Any] = []
    extra: dict[int, tuple[Any, Any]] = {}
    for i, ra in enumerate(raw_agents):
        if type(ra) is not dict or not allowed.issuperset(ra):
            return None
        aid, ref, sensor = ra.get("id"), ra.get("reference"), ra.get("sensor", {})
        if type(aid) is not int or aid < min_id or type(ref) is not list or len(ref) != dim:
            return None
        if type(sensor) is not dict or not sensor_keys.issuperset(sensor):
            return None
        scale = sensor.get("scale", fields.SENSOR["scale"].default)
        rot = sensor.get("rotation", fields.SENSOR["rotation"].default)
        if type(scale) not in _NUMBER or type(rot) not in _NUMBER:
            return None
        if "initial" in ra or "rate" in ra:
            ini, rate = ra.get("initial"), ra.get("rate")
            if ini is not None and (type(ini) is not list or len(ini) != dim):
                return None
            if rate is not None and type(rate) not in _NUMBER:
                return None
            extra[i] = (ini, rate)
        ids.append(aid)
        refs.append(ref)
        scales.append(scale)
        rots.append(rot)
    vectors = refs + [ini for ini, _ in extra.values() if ini is not None]
    if len(set(ids)) != len(ids) or not all(
            type(v) in _NUMBER for vec in vectors for v in vec):
        return None
    rates = [rate for _, rate in extra.values() if rate is not None]
    try:
        ref_arr = np.array(refs, dtype=np.float64).reshape(len(ids), dim)
        nums = np.array([*scales, *rots, *rates], dtype=np.float64)
        inis = {i: np.array(ini, dtype=np.float64) for i, (ini, _) in extra.items()
                if ini is not None}
    except OverflowError:  # an integer beyond float range: the slow path says which
        return None
    n = len(ids)
    sc, rt, ra_ = nums[:n], nums[n:2 * n], nums[2 * n:]
    if not (np.isfinite(ref_arr).all() and np.isfinite(nums).all()
            and fields.SENSOR["scale"].admits(sc) and fields.AGENT["rate"].admits(ra_)
            and all(np.isfinite(v).all() for v in inis.values())):
        return None
    if dim == 1 and np.any(rt != 0.0):
        return None
    agents = [AgentSpec(aid, ref_arr[i], float(sc[i]), np.array(rt[i]), inis.get(i),
                        None if i not in extra or extra[i][1] is None
                        else float(extra[i][1]))
              for i, aid in enumerate(ids)]
    return agents, {aid: i for i, aid in enumerate(ids)}


def _edges_fast(raw_edges: Any, index: dict[int, int]) -> list[EdgeSpec] | None:
    """``[[edges]]`` as :func:`_read_edges` reads them, checked in bulk, or None (then
    :func:`_read_edges` names the first bad field): known integer ends, no self-loop,
    no duplicate either way, a finite weight > 0."""
    if type(raw_edges) is not list or not raw_edges:
        return None
    allowed = frozenset(EDGE_KEYS)
    seen: set[tuple[int, int]] = set()
    ends: list[tuple[int, int]] = []
    weights: list[Any] = []
    for re_ in raw_edges:
        if type(re_) is not dict or not allowed.issuperset(re_):
            return None
        t, h, w = re_.get("tail"), re_.get("head"), re_.get("weight", fields.EDGE["weight"].default)
        if type(t) is not int or type(h) is not int or t == h or type(w) not in _NUMBER:
            return None
        if t not in index or h not in index:
            return None
        key = (t, h) if t < h else (h, t)
        if key in seen:
            return None
        seen.add(key)
        ends.append((t, h))
        weights.append(w)
    try:
        warr = np.array(weights, dtype=np.float64)
    except OverflowError:
        return None
    if not fields.EDGE["weight"].admits(warr):
        return None
    return [EdgeSpec(t, h, float(w)) for (t, h), w in zip(ends, warr, strict=True)]


def _read_agents(rd: Reader, raw_agents: Any, dim: int) -> tuple[list[AgentSpec], dict[int, int]]:
    """``[[agents]]`` in file order, and each id's position in it."""
    if not isinstance(raw_agents, list) or len(raw_agents) < 2:
        raise rd.fail("agents", "needs at least 2 [[agents]] entries")
    agents: list[AgentSpec] = []
    index: dict[int, int] = {}
    for i, ra in enumerate(raw_agents):
        agent = _read_agent(rd, ra, f"agents[{i}]", dim, index)
        index[agent.id] = i
        agents.append(agent)
    return agents, index


def _read_agent(rd: Reader, ra: Any, f: str, dim: int, index: dict[int, int]) -> AgentSpec:
    """One ``[[agents]]`` entry; ``index`` holds the ids read before it."""
    rd.table(ra, f, AGENT_KEYS)
    if "id" not in ra:
        raise rd.fail(f"{f}.id", "is required")
    aid = int(rd.read(fields.AGENT["id"], ra["id"], f"{f}.id"))
    if aid in index:
        raise rd.fail(f"{f}.id", f"duplicate id {aid} (also agents[{index[aid]}])")
    if "reference" not in ra:
        raise rd.fail(f"{f}.reference", f"is required: a list of {dim} numbers")
    ref = rd.vector(ra["reference"], f"{f}.reference", dim)
    sensor = rd.table(ra.get("sensor", {}), f"{f}.sensor", SENSOR_KEYS)
    scale_key = fields.SENSOR["scale"]
    scale = rd.read(scale_key, sensor.get("scale", scale_key.default), f"{f}.sensor.scale")
    rot = _read_rotation(rd, sensor.get("rotation", fields.SENSOR["rotation"].default),
                         f"{f}.sensor.rotation", dim)
    initial = rd.vector(ra["initial"], f"{f}.initial", dim) if "initial" in ra else None
    rate = rd.read(fields.AGENT["rate"], ra["rate"], f"{f}.rate") if "rate" in ra else None
    return AgentSpec(aid, ref, scale, rot, initial, rate)


def _read_rotation(rd: Reader, rot_raw: Any, fld: str, dim: int) -> FloatArray:
    """A sensor's misalignment: a rotation vector in 3D, one angle in 2D, 0 otherwise."""
    if dim == 3 and isinstance(rot_raw, list):
        return rd.vector(rot_raw, fld, 3)
    if dim == 3:
        val = rd.number(rot_raw, fld)
        if val != 0.0:
            raise rd.fail(fld, "in 3D give a rotation vector [rx, ry, rz] in radians")
        return np.zeros(3)
    if isinstance(rot_raw, list):
        raise rd.fail(fld, f"in {dim}D the rotation is one angle in radians, not a list")
    rot = np.array(rd.number(rot_raw, fld))
    if dim == 1 and float(rot) != 0.0:
        raise rd.fail(fld, "in 1D the only rotation is 0")
    if dim > 3 and float(rot) != 0.0:
        raise rd.fail(fld, f"rotations are supported in 2D and 3D only; use 0 in {dim}D")
    return rot


def _read_edges(rd: Reader, raw_edges: Any, index: dict[int, int]) -> list[EdgeSpec]:
    """``[[edges]]`` in file order: known ends, no self-loop, no duplicate (either way)."""
    if not isinstance(raw_edges, list) or not raw_edges:
        raise rd.fail("edges", "needs at least one [[edges]] entry")
    edges: list[EdgeSpec] = []
    seen: dict[frozenset[int], int] = {}
    for k, re_ in enumerate(raw_edges):
        f = f"edges[{k}]"
        rd.table(re_, f, EDGE_KEYS)
        ends = []
        for end in ("tail", "head"):
            if end not in re_:
                raise rd.fail(f"{f}.{end}", "is required: an agent id")
            v = rd.integer(re_[end], f"{f}.{end}")
            if v not in index:
                raise rd.fail(f"{f}.{end}", f"names unknown agent id {v}")
            ends.append(v)
        if ends[0] == ends[1]:
            raise rd.fail(f, f"self-loop on agent {ends[0]}: tail and head must differ")
        key = frozenset(ends)
        if key in seen:
            raise rd.fail(f, f"duplicate edge {ends[0]}-{ends[1]} (also edges[{seen[key]}])")
        seen[key] = k
        weight = fields.EDGE["weight"]
        w = rd.read(weight, re_.get("weight", weight.default), f"{f}.weight")
        edges.append(EdgeSpec(ends[0], ends[1], w))
    return edges


def _read_maneuver(rd: Reader, raw: Any, dim: int) -> ManeuverSpec:
    """``[maneuver]``: a velocity of ``dim`` numbers and an optional non-zero κ."""
    rm = rd.table(raw, "maneuver", MANEUVER_KEYS)
    if "velocity" not in rm:
        raise rd.fail("maneuver.velocity", f"is required: a list of {dim} numbers")
    vel = rd.vector(rm["velocity"], "maneuver.velocity", dim)
    kappa = rd.number(rm["kappa"], "maneuver.kappa") if "kappa" in rm else None
    if kappa is not None and kappa == 0.0:
        raise rd.fail("maneuver.kappa", "must be non-zero (it scales the motion parameters)")
    return ManeuverSpec(vel, kappa)


def _read_run(rd: Reader, raw: Any) -> RunSpec:
    """``[run]``, every setting read as :data:`driftswarm.schema.fields.RUN` says (its
    default when absent)."""
    rr = rd.table(raw, "run", RUN_KEYS)
    values: dict[str, Any] = {name: None if name not in rr and key.default is None
              else rd.read(key, rr.get(name, key.default), f"run.{name}")
              for name, key in fields.RUN.items()}
    run = RunSpec(**values)
    if run.dt > run.duration:
        raise rd.fail("run.dt", f"must not exceed run.duration ({run.duration})")
    return run


def _read_faults(rd: Reader, raw_faults: Any, scen: Scenario) -> tuple[FaultSpec, ...]:
    """``[[faults]]`` in file order, checked against the scenario and for overlaps."""
    if not isinstance(raw_faults, list):
        raise rd.fail("faults", "must be an array of tables: write [[faults]] entries")
    faults = tuple(read_fault(rd, rf, scen, f"faults[{k}]") for k, rf in enumerate(raw_faults))
    check_overlaps(rd, faults)
    return faults


def _parse_toml(text: str, path: str) -> dict[str, Any]:
    """Parse TOML with rtoml (Rust, ~5x faster on 100k-agent files), else tomllib."""
    loads: Any = tomllib.loads
    try:
        import rtoml

        loads = rtoml.loads
    except ImportError:  # pragma: no cover - rtoml is a declared dependency
        pass
    try:
        return dict(loads(text))
    except (tomllib.TOMLDecodeError, ValueError) as exc:
        msg = " ".join(str(exc).split())
        raise ScenarioError(path, "(syntax)", f"not valid TOML: {msg}") from exc


def _check_connected(rd: Reader, n: int, edges: list[tuple[int, int]], ids: list[int]) -> None:
    """Every agent is joined to the first one (union-find over edge index pairs)."""
    parent = list(range(n))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for t, h in edges:
        parent[find(t)] = find(h)
    roots = {find(i) for i in range(n)}
    if len(roots) > 1:
        lonely = [ids[i] for i in range(n) if find(i) != find(0)]
        raise rd.fail("edges", f"the graph is disconnected: agents {lonely[:10]} are not "
                               f"connected to agent {ids[0]}; add edges to join them")

