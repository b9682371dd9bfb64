"""Whole states from the world's state blocks (the blocks: :mod:`driftswarm.schema.keys`)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.messages import State, WireError

FloatArray = NDArray[np.float64]


ROWS_REMEMBERED = 4096
"""Distinct blocks whose rows a :class:`StateAssembler` remembers (then it starts over)."""


class StateAssembler:
    """Whole states from the world's state blocks (pure).

    Parameters
    ----------
    run : str
    ids : sequence of int, length n
        The scenario's ids in order.
    m : int
    needed : ndarray of int, optional
        The scenario indices that must be filled before a state is complete (default:
        all); rows outside it are NaN in the states returned.
    keep : int
        Incomplete ticks kept at most (the oldest is dropped first); a completed tick
        drops every older incomplete one, and a block of a tick no newer than the last
        completed one is refused (a replay, or too late to matter).
    """

    def __init__(self, run: str, ids: Iterable[int], m: int,
                 needed: NDArray[np.intp] | None = None, keep: int = 4) -> None:
        self.run, self.ids, self.m = run, tuple(ids), m
        n = len(self.ids)
        arr = np.array(self.ids, dtype=np.int64)
        self._perm = np.argsort(arr, kind="stable")
        self._sorted = arr[self._perm]
        self.needed = np.zeros(n, dtype=bool)
        self.needed[np.arange(n) if needed is None else np.asarray(needed, dtype=np.intp)] = True
        self._n_needed = int(self.needed.sum())
        self.keep = keep
        self._pending: dict[int, _Pending] = {}
        self.done = -1
        """The newest tick put together (-1: none yet)."""
        self._rows: dict[tuple[int, ...], NDArray[np.intp] | slice] = {}

    def add(self, st: State) -> State | None:
        """Add one block (a :class:`State` with some of the ids); returns the whole state
        of its tick once every needed row is in, else None.

        Raises
        ------
        WireError
            ``unknown-agent``: the block names an id outside the scenario;
            ``time-mismatch``: it disagrees with its tick's other blocks on ``t``;
            ``replay``: its tick is not newer than the last one put together.
        """
        if st.tick <= self.done:
            raise WireError("replay", f"block of tick {st.tick}, tick {self.done} is done")
        rows = self._rows.get(st.ids)
        if rows is None:
            rows = self._rows_of(st.ids)
        entry = self._pending.get(st.tick)
        if entry is None:
            if len(self._pending) >= self.keep:
                del self._pending[min(self._pending)]
            entry = _Pending(np.full((len(self.ids), self.m), np.nan),
                             np.zeros(len(self.ids), bool), st.t, st.final)
            if st.headings is not None:
                entry.headings = np.full(len(self.ids), np.nan)
            if st.velocities is not None:
                entry.velocities = np.full((len(self.ids), self.m), np.nan)
            self._pending[st.tick] = entry
        if st.t != entry.t:
            raise WireError("time-mismatch",
                            f"block of tick {st.tick} at t={st.t!r}, not {entry.t!r}")
        entry.pos[rows] = st.positions
        if entry.headings is not None and st.headings is not None:
            entry.headings[rows] = st.headings
        if entry.velocities is not None and st.velocities is not None:
            entry.velocities[rows] = st.velocities
        fresh = ~entry.got[rows]
        entry.filled += int(np.count_nonzero(fresh & self.needed[rows]))
        entry.got[rows] = True
        if entry.filled < self._n_needed:
            return None
        for k in [k for k in self._pending if k <= st.tick]:
            del self._pending[k]
        self.done = st.tick
        return State(self.run, st.tick, entry.t, self.ids, entry.pos, entry.final or st.final,
                     entry.headings, entry.velocities)

    def _rows_of(self, block: tuple[int, ...]) -> NDArray[np.intp] | slice:
        """The scenario indices of a block's ids (remembered: blocks recur every tick)."""
        ids = np.array(block, dtype=np.int64)
        at = np.searchsorted(self._sorted, ids)
        at = np.minimum(at, len(self._sorted) - 1)
        if len(ids) and not np.array_equal(self._sorted[at], ids):
            raise WireError("unknown-agent", "a state block names ids outside the scenario")
        if len(self._rows) >= ROWS_REMEMBERED:
            self._rows.clear()
        idx: NDArray[np.intp] = self._perm[at]
        rows: NDArray[np.intp] | slice = idx
        if len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
            rows = slice(int(idx[0]), int(idx[0]) + len(idx))  # a run of the scenario
        self._rows[block] = rows
        return rows


@dataclass
class _Pending:
    """An incomplete tick of :class:`StateAssembler`: its positions so far, which rows
    are in, its time and ``final`` flag (of its first block), and how many needed rows
    are in."""

    pos: FloatArray
    got: NDArray[np.bool_]
    t: float
    final: bool
    filled: int = 0
    headings: FloatArray | None = None
    velocities: FloatArray | None = None

