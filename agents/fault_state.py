"""What faults do to one agent (pure: no bus, no I/O).

:class:`AgentFaults` holds an agent's scheduled and injected faults and answers, for a
simulation time t, how its law, measurements and commands are changed. It acts on each
kind's effects (:class:`~driftswarm.schema.fault_kinds.AgentEffect` and, for the law,
:func:`~driftswarm.theory.local.faulted_law`), never on kind names. The controller
(:mod:`driftswarm.agents.core`) asks and obeys; the world and the theory never see this
object.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.fault_kinds import AgentEffect, FaultSpec
from driftswarm.theory.local import LocalLaw, faulted_law

FloatArray = NDArray[np.float64]


@dataclass
class Rogue:
    """A rogue command: ``mode`` constant/random/malformed, with its value."""

    mode: str
    u: FloatArray | None


@dataclass
class AgentFaults:
    """The faults of one agent.

    Parameters
    ----------
    base : LocalLaw
        The law without faults (its sensor is the agent's nominal one).
    index_of : dict of int to int
        Scenario id → index (for dropout neighbours).
    faults : list of FaultSpec
    """

    base: LocalLaw
    index_of: dict[int, int]
    faults: list[FaultSpec] = field(default_factory=list)
    _rngs: dict[int, np.random.Generator] = field(default_factory=dict)
    _first_t: float | None = None

    def add(self, fault: FaultSpec) -> None:
        """Add a fault (scheduled or live)."""
        self.faults.append(fault)

    def _active(self, t: float, effect: AgentEffect) -> list[FaultSpec]:
        return [f for f in self.faults if f.info.agent is effect and f.active(t)]

    def _rng(self, f: FaultSpec) -> np.random.Generator:
        key = id(f)
        if key not in self._rngs:
            self._rngs[key] = np.random.default_rng([f.seed, self.base.agent, len(self._rngs)])
        return self._rngs[key]

    def observe(self, t: float) -> None:
        """Note the first simulation time this agent saw (a restarted agent must not
        replay a crash that is already in the past)."""
        if self._first_t is None:
            self._first_t = t

    def law(self, t: float) -> LocalLaw:
        """The law in force at t: sensor (scale, rotation), bias and dropped links."""
        return faulted_law(self.base, [f for f in self.faults if f.active(t)], self.index_of)

    def noisy(self, t: float, measured: FloatArray) -> FloatArray:
        """Measurements plus the seeded Gaussian noise of active noise faults."""
        out = measured
        for f in self._active(t, AgentEffect.NOISE):
            out = out + self._rng(f).normal(0.0, f.std, size=measured.shape)
        return out

    def delay(self, t: float, target: str) -> float:
        """Active delay (simulation s) on ``measurements`` or ``commands``."""
        ds = [float(f.value) for f in self._active(t, AgentEffect.DELAY)
              if f.target == target and f.value is not None]
        return max(ds) if ds else 0.0

    def lose(self, t: float) -> bool:
        """Whether this outgoing command is lost (seeded)."""
        return any(self._rng(f).random() < f.probability
                   for f in self._active(t, AgentEffect.LOSS))

    def silent(self, t: float) -> bool:
        """Whether the agent sends nothing at t (a freeze)."""
        return bool(self._active(t, AgentEffect.SILENT))

    def rogue(self, t: float, m: int) -> Rogue | None:
        """The rogue command in force at t, if any."""
        act = self._active(t, AgentEffect.ROGUE)
        if not act:
            return None
        f = act[-1]
        if f.mode == "constant":
            return Rogue("constant", f.value)
        if f.mode == "random":
            scale = f.value if f.value is not None else np.ones(m)
            return Rogue("random", self._rng(f).normal(0.0, 1.0, m) * scale)
        return Rogue("malformed", None)

    def garbage(self, t: float) -> bytes:
        """Malformed bytes for a rogue ``malformed`` agent (seeded)."""
        f = self._active(t, AgentEffect.ROGUE)[-1]
        n = int(self._rng(f).integers(1, 64))
        return bytes(self._rng(f).integers(0, 256, n, dtype=np.uint8))

    def crash_due(self, t: float) -> bool:
        """Whether a crash fault starts at or before t and this agent lived before it."""
        first = self._first_t if self._first_t is not None else t
        return any(f.at <= t and first < f.at for f in self.faults
                   if f.info.agent is AgentEffect.CRASH)
