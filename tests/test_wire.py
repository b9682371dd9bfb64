"""The wire schema: round trips and every rejection reason."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from driftswarm.schema.wire import (
    Command,
    Control,
    DropCounter,
    Event,
    Info,
    Keys,
    State,
    WireError,
    decode,
    decode_any,
    encode,
)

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
    assert decode(encode(Control(RUN, "stop", 1.0, "done")), RUN, Control).reason == "done"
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
    (raw(v=2), "version"),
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
