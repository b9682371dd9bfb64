"""How long a run's world has been gone: one rule for every process that follows a world
(an agent with ``--on-world-loss wait``, the live viewer).

A loss counts from the world's token's latest disappearance, and its return ends it. A
world that goes, comes back and goes again is given the whole timeout again from its
second loss. Pure: times (monotonic seconds) are passed in.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class WorldLoss:
    """The world's liveliness token, as it went and came.

    Attributes
    ----------
    timeout : float
        Seconds a loss may last before the world counts as gone for good.
    since : float or None
        Monotonic time of the loss that is going on (None: the world is there, or was
        never lost).
    """

    timeout: float
    since: float | None = None

    def lost(self, now: float) -> float:
        """The token went away at ``now``; returns the loss's start, which names it for
        :meth:`goes_on`."""
        self.since = now
        return now

    def back(self) -> None:
        """The token appeared (the same world, or one that replaces it)."""
        self.since = None

    def goes_on(self, since: float) -> bool:
        """The loss that started at ``since`` has not ended (no return, no newer loss)."""
        return self.since == since

    def gone(self, now: float) -> bool:
        """A loss has lasted ``timeout`` seconds at ``now``."""
        return self.since is not None and now - self.since > self.timeout
