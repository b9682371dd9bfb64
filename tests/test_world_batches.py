"""The world's own checks on batches, without a bus: a hosting process's batch fills
its rows of the inbox at once; rows of agents another process hosts, a batch published
under another host's key, and a host that does not exist are dropped and counted, so a
flood of well-formed batches claiming another process's agents changes nothing."""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from driftswarm.schema.codec import encode
from driftswarm.schema.formations import write_grid_tree
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import Batch, State
from driftswarm.schema.scenario import load_scenario
from driftswarm.world.node import World, WorldConfig


class FakeSample:
    def __init__(self, key: str, payload: bytes) -> None:
        self.key_expr = key
        self.payload = self
        self._bytes = payload

    def to_bytes(self) -> bytes:
        return self._bytes

    def __len__(self) -> int:  # zenoh's ZBytes has a length
        return len(self._bytes)


@pytest.fixture
def world(tmp_path: Path) -> Any:
    path = tmp_path / "s.toml"
    write_grid_tree(path, 12, duration=1.0)
    cfg = WorldConfig(scenario=load_scenario(path), run_id="r", out_dir=tmp_path / "run",
                      agents_per_process=4)  # hosts 0, 1, 2: agents 1-4, 5-8, 9-12
    w = World(cfg, session=None, stop=threading.Event())
    yield w
    w.recorder.close()
    os.close(w._lock_fd)


def batch(host: int, ids: list[int], tick: int = 0, value: float = 1.0) -> bytes:
    k = len(ids)
    return encode(Batch("r", host, 0.01 * tick, np.array(ids), np.full(k, tick),
                        np.full(k, 0.01 * tick), np.full((k, 2), value), np.zeros(k)))


def dropped(w: World) -> dict[tuple[str, str, str], int]:
    return dict(w.drops.counts)


def test_a_flood_claiming_another_processs_agents_is_rejected(world: World) -> None:
    keys = Keys("r")
    for a in world.ids:
        world.inbox.liveliness(a, True)
    world.inbox.begin_tick(0)
    for _ in range(200):  # host 0 floods with host 1's agents (well-formed batches)
        world.ingest.on_any(FakeSample(keys.host_cmd(0), batch(0, [5, 6, 7, 8], value=9.0)))
    assert not world.inbox.has.any()
    assert dropped(world) == {(keys.host_cmd(0), "host/0", "not-owned"): 800}
    # a mixed batch: its own rows are taken, the foreign one is dropped and counted
    world.ingest.on_any(FakeSample(keys.host_cmd(0), batch(0, [1, 2, 5], value=2.0)))
    assert world.inbox.has.tolist() == [True, True] + [False] * 10
    np.testing.assert_array_equal(world.inbox.u[:2], 2.0)
    assert dropped(world)[(keys.host_cmd(0), "host/0", "not-owned")] == 801
    # a batch saying it is host 0's, under host 1's key; a host that does not exist
    world.ingest.on_any(FakeSample(keys.host_cmd(1), batch(0, [5])))
    world.ingest.on_any(FakeSample(keys.host_cmd(7), batch(7, [5])))
    assert not world.inbox.has[4:].any()
    got = dropped(world)
    assert got[(keys.host_cmd(1), "host/1", "source")] == 1
    assert got[(keys.host_cmd(7), "host/7", "unknown-host")] == 1
    # host 1's own batch answers its agents' tick
    world.ingest.on_any(FakeSample(keys.host_cmd(1), batch(1, [5, 6, 7, 8], value=3.0)))
    assert world.inbox.answered.tolist() == [True, True] + [False, False] + [True] * 4 \
        + [False] * 4
    np.testing.assert_array_equal(world.inbox.u[4:8], 3.0)


def test_a_batch_with_bad_rows_loses_only_those(world: World) -> None:
    keys = Keys("r")
    good = Batch("r", 2, 0.0, np.array([9, 10, 11, 12]), np.zeros(4, dtype=np.int64),
                 np.zeros(4), np.array([[1.0, 1.0], [np.nan, 0.0], [2.0, 2.0], [3.0, 3.0]]),
                 np.zeros(4))
    world.inbox.begin_tick(0)  # the tick the rows answer (no other tick's rows count)
    world.ingest.on_any(FakeSample(keys.host_cmd(2), encode(good)))
    assert world.inbox.has.tolist() == [False] * 8 + [True, False, True, True]
    assert dropped(world) == {(keys.host_cmd(2), "host/2", "non-finite"): 1}
    world.ingest.on_any(FakeSample(keys.host_cmd(2), encode(good)[:-3]))  # cut short: malformed
    assert dropped(world)[(keys.host_cmd(2), "host/2", "msgpack")] == 1


def test_a_state_block_from_another_session_is_foreign(world: World) -> None:
    keys = Keys("r")
    blk = State("r", 0, 0.0, (5, 6, 7, 8), np.zeros((4, 2)))
    world.ingest.on_any(FakeSample(keys.world_state_block(1), encode(blk)))
    world.ingest.on_any(FakeSample(keys.world_state_block(0), encode(blk)))  # not block 0's ids
    world.ingest.on_any(FakeSample(keys.world_state_block(9), encode(blk)))
    got = dropped(world)
    assert got[(keys.world_state_block(1), "world?", "foreign")] == 1
    assert got[(keys.world_state_block(0), "world?", "unknown-agent")] == 1
    assert got[(keys.world_state_block(9), "world?", "unknown-key")] == 1
