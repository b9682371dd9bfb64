"""The wire schema: round trips and every rejection reason."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftswarm.schema.assembly import StateAssembler
from driftswarm.schema.codec import DropCounter, decode, decode_any, decode_batch, encode
from driftswarm.schema.keys import KeyRouter, Keys, blocks_of_rows, host_blocks
from driftswarm.schema.messages import Batch, Command, Control, Event, Info, Inject, State, WireError

RUN = "r1"
IDS = (1, 2, 3)


def state() -> State:
    return State(RUN, 7, 0.07, IDS, np.arange(6, dtype=float).reshape(3, 2))


def test_round_trips_are_exact() -> None:
    s = decode(encode(state()), RUN, State, dim=2, ids=IDS)
    assert s.tick == 7 and s.t == 0.07 and s.ids == IDS
    np.testing.assert_array_equal(s.positions, state().positions)
    u = np.array([0.1 + 1e-17, -1 / 3])
    c = decode(encode(Command(RUN, 2, 7, 0.07, u, 0.5, 9)), RUN, Command, dim=2, ids=IDS)
    assert c.u.tolist() == u.tolist() and c.agent == 2 and c.seq == 9
    c2 = decode(encode(Control(RUN, "stop", 1.0, "done", 2)), RUN, Control)
    assert c2.reason == "done" and c2.seq == 2
    j = Inject(RUN, 0.0, {"kind": "crash"})
    assert decode(encode(j), RUN, Inject).nonce == j.nonce
    assert Inject(RUN, 0.0, {}).nonce != j.nonce  # drawn afresh (63 random bits)
    i = decode(encode(Info(RUN, "agent", 3, 42, "h", "0.1")), RUN, Info)
    assert i.pid == 42 and i.agent == 3
    e = decode(encode(Event(RUN, "world", "left", 2.0, "x", {"agent": 1})), RUN, Event)
    assert e.data == {"agent": 1}


def raw(**over: object) -> bytes:
    d = {"v": 1, "type": "cmd", "run": RUN, "t": 0.0, "agent": 1, "tick": 0,
         "u": np.zeros(2).tobytes(), "age": 0.0, "seq": 0}
    d.update(over)
    return bytes(msgpack.packb({k: v for k, v in d.items() if v is not ...}, use_bin_type=True))


@pytest.mark.parametrize(("payload", "reason"), [
    (b"\xc1\xc1\xc1", "msgpack"),
    (b"", "msgpack"),
    (msgpack.packb([1, 2, 3]), "schema"),
    (raw(v=4), "version"),
    (raw(v=True), "version"),
    (raw(type="bogus"), "type"),
    (raw(type="state"), "type"),
    (raw(run="other"), "run"),
    (raw(t=math.nan), "non-finite"),
    (raw(t=math.inf), "non-finite"),
    (raw(u=np.array([np.nan, 0.0]).tobytes()), "non-finite"),
    (raw(u=np.zeros(3).tobytes()), "shape"),
    (raw(u=[0.0, 0.0]), "schema"),
    (raw(agent=99), "unknown-agent"),
    (raw(agent=True), "schema"),
    (raw(tick=...), "schema"),
    (raw(tick="0"), "schema"),
])
def test_rejections(payload: bytes, reason: str) -> None:
    with pytest.raises(WireError) as info:
        decode(payload, RUN, Command, dim=2, ids=IDS)
    assert info.value.reason == reason


def test_state_with_wrong_ids_or_dim() -> None:
    with pytest.raises(WireError, match="unknown-agent"):
        decode(encode(state()), RUN, State, dim=2, ids=(1, 2, 4))
    with pytest.raises(WireError, match="shape"):
        decode(encode(state()), RUN, State, dim=3, ids=IDS)


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_arbitrary_bytes_never_escape_as_other_errors(data: bytes) -> None:
    with contextlib.suppress(WireError):  # only WireError may come out
        decode_any(data, RUN, dim=2, ids=IDS)


def test_keys_layout_and_agent_of() -> None:
    k = Keys("abc")
    assert k.agent_cmd(3) == "driftswarm/abc/agent/3/cmd"
    assert k.agent_of(k.agent_cmd(3)) == 3 and k.agent_of(k.world_state) is None
    assert k.world_state.startswith(k.prefix + "/world/")
    with pytest.raises(ValueError):
        Keys("bad/run")


def test_drop_counter() -> None:
    c = DropCounter()
    c.add("k", "s", "msgpack")
    c.add("k", "s", "msgpack")
    assert c.total == 2 and c.as_list()[0]["count"] == 2


# --- version 2: batches ------------------------------------------------------------

def batch(ids: list[int], u: np.ndarray, ticks: list[int] | None = None,
          ts: list[float] | None = None, host: int = 0) -> Batch:
    k = len(ids)
    ticks = ticks if ticks is not None else [7] * k
    return Batch(RUN, host, 0.07, np.array(ids), np.array(ticks),
                 np.array(ts if ts is not None else [0.01 * x for x in ticks]),
                 np.asarray(u, dtype=float), np.zeros(k), 3)


@pytest.mark.parametrize(("msg", "field", "change", "reason"), [
    (Control(RUN, "start", 0.0, "", 1), "v", 2, "version"),  # a control without seq's form
    (Control(RUN, "start", 0.0, "", 1), "seq", ..., "schema"),
    (Control(RUN, "start", 0.0, "", 1), "seq", -1, "schema"),
    (Control(RUN, "start", 0.0, "", 1), "seq", 1.0, "schema"),
    (Inject(RUN, 0.0, {"kind": "crash"}), "v", 1, "version"),
    (Inject(RUN, 0.0, {"kind": "crash"}), "nonce", ..., "schema"),
    (Inject(RUN, 0.0, {"kind": "crash"}), "nonce", "x", "schema"),
])
def test_controls_and_injects_need_what_makes_a_replay_detectable(
        msg: Control | Inject, field: str, change: object, reason: str) -> None:
    d = msgpack.unpackb(encode(msg))
    assert d["v"] == 3
    d[field] = change
    with pytest.raises(WireError) as info:
        decode(msgpack.packb({k: v for k, v in d.items() if v is not ...}), RUN, type(msg))
    assert info.value.reason == reason


def test_batch_round_trip_is_exact_and_v1_bytes_are_unchanged() -> None:
    u = np.array([[0.1 + 1e-17, -1 / 3], [2.0, 3.0], [-0.0, 5e-324]])
    out, dropped = decode_batch(encode(batch([1, 2, 3], u)), RUN, dim=2,
                                owned=np.array(IDS), dt=0.01)
    assert not dropped and out.host == 0 and out.seq == 3 and len(out) == 3
    assert out.ids.tolist() == [1, 2, 3] and out.ticks.tolist() == [7, 7, 7]
    assert out.u.tobytes() == u.tobytes()  # bit for bit
    # the version-1 types still say v = 1: their bytes are what version-1 code wrote
    assert msgpack.unpackb(encode(state()))["v"] == 1
    assert msgpack.unpackb(encode(batch([1], np.zeros((1, 2)))))["v"] == 2
    assert decode_any(encode(batch([1], np.zeros((1, 2)))), RUN).ids.tolist() == [1]  # type: ignore[union-attr]


def test_batch_with_bad_rows_drops_exactly_those_and_counts_them() -> None:
    u = np.zeros((8, 2))
    u[1, 0] = np.nan                 # row 1: non-finite
    u[3, 1] = np.inf                 # row 3: non-finite
    ids = [1, 2, 3, 9, 2, 3, 1, 1]   # row 3 also not owned (counted once, non-finite)
    ticks = [7, 7, -1, 7, 7, 7, 7, 7]  # row 2: negative tick
    ts = [0.01 * t for t in ticks]
    ts[6] = 0.5                      # row 6: time is not tick * dt; row 7: 1 again
    out, dropped = decode_batch(encode(batch(ids, u, ticks, ts)), RUN, dim=2,
                                owned=np.array(IDS), dt=0.01)
    assert dropped == {"non-finite": 2, "tick": 1, "time-mismatch": 1, "duplicate": 1}
    assert out.ids.tolist() == [1, 2, 3]  # rows 0, 4 (first good 2), 5 (first good 3)
    assert np.isfinite(out.u).all()
    out, dropped = decode_batch(encode(batch([1, 5, 6, 2], np.ones((4, 2)))), RUN, dim=2,
                                owned=np.array(IDS))
    assert dropped == {"not-owned": 2} and out.ids.tolist() == [1, 2]


@pytest.mark.parametrize(("change", "reason"), [
    ({"ticks": np.zeros(2, dtype="<i8").tobytes()}, "shape"),
    ({"u": np.zeros(5).tobytes()}, "shape"),
    ({"ids": b"\x00" * 7}, "shape"),
    ({"m": 3}, "shape"),
    ({"v": 1}, "version"),
    ({"host": -1}, "schema"),
    ({"ts": [0.0, 0.0, 0.0]}, "schema"),
])
def test_a_malformed_batch_is_refused_whole(change: dict[str, object], reason: str) -> None:
    d = msgpack.unpackb(encode(batch([1, 2, 3], np.zeros((3, 2)))))
    d.update(change)
    with pytest.raises(WireError) as info:
        decode_batch(msgpack.packb(d, use_bin_type=True), RUN, dim=2, owned=np.array(IDS))
    assert info.value.reason == reason


def test_host_blocks_and_key() -> None:
    assert host_blocks([4, 7, 9, 11, 12], 2) == [(4, 7), (9, 11), (12,)]
    assert host_blocks([4, 7], 1) == [(4,), (7,)]
    k = Keys("abc")
    assert k.host_cmd(3) == "driftswarm/abc/host/3/cmd"
    r = KeyRouter(k, [1, 2])
    assert r.route(k.host_cmd(3)) == ("batch", 3, "host/3")
    assert r.route("driftswarm/abc/host/x/cmd").kind == "unknown"


def test_state_blocks_are_put_back_together() -> None:
    ids = (10, 20, 30, 40, 50)
    asm = StateAssembler(RUN, ids, 2, needed=np.array([1, 2, 3]))  # rows of 20, 30, 40
    blk = [State(RUN, 4, 0.04, (10, 20), np.array([[1.0, 1.0], [2.0, 2.0]])),
           State(RUN, 4, 0.04, (30, 40), np.array([[3.0, 3.0], [4.0, 4.0]])),
           State(RUN, 4, 0.04, (50,), np.array([[5.0, 5.0]]))]
    assert asm.add(blk[0]) is None  # 30 and 40 still missing
    old = State(RUN, 3, 0.03, (30, 40), np.zeros((2, 2)))
    assert asm.add(old) is None     # an older tick, incomplete, is forgotten below
    whole = asm.add(blk[1])
    assert whole is not None and whole.tick == 4 and whole.ids == ids
    np.testing.assert_array_equal(whole.positions[:4], [[1, 1], [2, 2], [3, 3], [4, 4]])
    assert np.isnan(whole.positions[4]).all()  # nobody here senses 50
    with pytest.raises(WireError, match="replay"):  # tick 4 is done: nothing older is taken
        asm.add(State(RUN, 3, 0.03, (10, 20), np.zeros((2, 2))))
    with pytest.raises(WireError, match="replay"):  # nor tick 4 again
        asm.add(blk[1])
    with pytest.raises(WireError, match="unknown-agent"):
        asm.add(State(RUN, 5, 0.05, (20, 99), np.zeros((2, 2))))
    asm.add(State(RUN, 6, 0.06, (20,), np.zeros((1, 2))))
    with pytest.raises(WireError, match="time-mismatch"):
        asm.add(State(RUN, 6, 0.07, (30, 40), np.zeros((2, 2))))
    assert blocks_of_rows(np.array([0, 3, 4, 9]), 4) == [0, 1, 2]
    k = Keys("abc")
    assert KeyRouter(k, ids).route(k.world_state_block(3)) == ("state-block", 3, "world?")
    assert KeyRouter(k, ids).route(k.world_state + "/x").kind == "unknown"
