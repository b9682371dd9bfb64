"""Per-identity budgets of what the world accepts: a size cap per sample and a token
bucket of samples and bytes per second (pure; no bus).

Every sample the world takes from another process (a command, a batch, an event) is
charged to the identity whose key it arrived on (``agent/<id>`` or ``host/<h>``). A
sample larger than its kind's cap is dropped (``oversize``); one that finds its
identity's bucket empty is dropped (``budget``). Either way what the recording keeps of
it is cut to a few bytes, and only the first :data:`DROPS_RECORDED` drops of an identity
are recorded at all (the rest are only counted), so neither ``run.mcap`` nor
``meta.json`` nor the world's memory grows with an attacker's bytes.

The budgets (:data:`BUDGETS`) sit well above what a genuine process sends: an agent sends
one command per tick it answers and a live-fault event per acknowledged injection.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

DROPS_RECORDED = 256
"""Dropped samples of one identity recorded (cut) before drops are only counted."""
EVENTS_KEPT = 256
"""Accepted events of one agent kept in ``meta.json``'s ``events`` (the rest: ``budget``)."""


@dataclass(frozen=True)
class Budget:
    """The budget of one kind of sample, per identity.

    Attributes
    ----------
    max_bytes : int
        Largest sample accepted (bytes); a batch's cap grows with its rows
        (:meth:`cap`).
    per_s : float
        Samples per wall second, sustained.
    burst : float
        Samples accepted at once (the bucket's depth).
    bytes_per_s : float
        Bytes per wall second, sustained (the byte bucket holds ``bytes_per_s`` bytes,
        one second's worth).
    row_bytes : int
        Extra bytes allowed per row of a batch (0 for single messages).
    """

    max_bytes: int
    per_s: float
    burst: float
    bytes_per_s: float
    row_bytes: int = 0

    def cap(self, rows: int = 1) -> int:
        """The size cap of a sample with ``rows`` rows (bytes)."""
        return self.max_bytes + self.row_bytes * rows


BUDGETS: dict[str, Budget] = {
    # a command is ~100 bytes; lockstep answers one per tick, a fast small run some
    # thousands of ticks per second
    "cmd": Budget(max_bytes=1024, per_s=20_000.0, burst=20_000.0, bytes_per_s=8 << 20),
    # a batch: a header and 8 bytes per row per column (ids, ticks, ts, ages, m u's)
    "batch": Budget(max_bytes=1024, per_s=20_000.0, burst=20_000.0, bytes_per_s=64 << 20,
                    row_bytes=8 * 16),
    # an event is a live fault (a few hundred bytes) per acknowledged injection
    "event": Budget(max_bytes=4096, per_s=20.0, burst=100.0, bytes_per_s=64 << 10),
}
"""Budget of each kind of sample the world takes from agents and hosting processes."""


class Buckets:
    """Token buckets per (identity, kind): samples and bytes (thread-safe).

    Parameters
    ----------
    budgets : dict of str to Budget
        Per kind.
    clock : callable, optional
        Monotonic wall seconds (tests pass their own).
    """

    def __init__(self, budgets: dict[str, Budget] | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        self.budgets = dict(BUDGETS if budgets is None else budgets)
        self._clock = time.monotonic if clock is None else clock
        self._state: dict[tuple[str, str], list[float]] = {}
        """(identity, kind) → [samples left, bytes left, wall s of the last charge]."""
        self._lock = threading.Lock()

    def charge(self, identity: str, kind: str, nbytes: int, rows: int = 1) -> str | None:
        """Charge one sample of ``nbytes`` bytes; None if within budget, else the drop
        reason (``oversize`` or ``budget``)."""
        b = self.budgets[kind]
        if nbytes > b.cap(rows):
            return "oversize"
        now = float(self._clock())
        with self._lock:
            st = self._state.get((identity, kind))
            if st is None:
                st = self._state[identity, kind] = [b.burst, b.bytes_per_s, now]
            dt = now - st[2]
            if dt < 0.0:
                dt = 0.0
            n = st[0] + dt * b.per_s
            if n > b.burst:
                n = b.burst
            nb = st[1] + dt * b.bytes_per_s
            if nb > b.bytes_per_s:
                nb = b.bytes_per_s
            st[2] = now
            if n < 1.0 or nb < nbytes:
                st[0], st[1] = n, nb
                return "budget"
            st[0], st[1] = n - 1.0, nb - nbytes
        return None
