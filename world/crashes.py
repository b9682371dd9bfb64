"""Which crashed agents the world announces for a restart: facts only (pure; no bus).

A restart is announced (a world ``restart`` event, which the launcher and every
deployment's restarter obey) only when all of these hold:

- a crash fault was scheduled for the agent: by the scenario, or live by the agent
  itself (its own live-fault event, on its own key, naming itself, validated against
  the scenario as an acknowledged injection is), with ``restart_after``;
- its ``at + restart_after`` simulation time has come;
- the world has seen the agent go down (its liveliness token gone) after the crash was
  scheduled, and it is still down.

Each scheduled crash is announced at most once; a new claim for an agent replaces the
one pending, so claims cannot pile up restarts. An event, however often it is sent,
never restarts an agent that is alive. The announcement carries ``crash``, the number
of times the world has seen that agent go down, so a restarter acts once per crash.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass


@dataclass(frozen=True)
class Pending:
    """A scheduled crash waiting for its restart.

    Attributes
    ----------
    due : float
        Simulation time of the restart (s): the crash's ``at + restart_after``.
    fault_at : float
        Simulation time of the crash (s).
    downs : int
        How often the agent had gone down when the crash was scheduled.
    """

    due: float
    fault_at: float
    downs: int


class CrashLedger:
    """Scheduled crashes and the agents' downs (thread-safe: callbacks and the loop)."""

    def __init__(self) -> None:
        self._pending: dict[int, Pending] = {}
        self._downs: dict[int, int] = {}
        self._down_now: set[int] = set()
        self._lock = threading.Lock()

    def expect(self, agent: int, fault_at: float, restart_after: float) -> None:
        """A crash of ``agent`` at ``fault_at`` with a restart ``restart_after`` s later."""
        with self._lock:
            self._pending[agent] = Pending(fault_at + restart_after, fault_at,
                                           self._downs.get(agent, 0))

    def liveliness(self, agent: int, up: bool) -> None:
        """The world saw ``agent``'s token appear (``up``) or go."""
        with self._lock:
            if up:
                self._down_now.discard(agent)
            elif agent not in self._down_now:
                self._down_now.add(agent)
                self._downs[agent] = self._downs.get(agent, 0) + 1

    def downs(self, agent: int) -> int:
        """How often the world has seen ``agent`` go down."""
        with self._lock:
            return self._downs.get(agent, 0)

    @property
    def pending(self) -> dict[int, Pending]:
        with self._lock:
            return dict(self._pending)

    def due(self, t: float) -> list[tuple[int, int, float]]:
        """The restarts to announce at simulation time ``t``: (agent, crash number, the
        crash's ``at``), each once (removed)."""
        out = []
        with self._lock:
            for agent, p in sorted(self._pending.items()):
                downs = self._downs.get(agent, 0)
                if p.due <= t and downs > p.downs and agent in self._down_now:
                    out.append((agent, downs, p.fault_at))
            for agent, _, _ in out:
                del self._pending[agent]
        return out
