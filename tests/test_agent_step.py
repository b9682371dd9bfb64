"""The agent's control step without a bus: its no-fault path sends exactly the bytes the
general (fault-aware) path sends, in both modes, for every agent of every scenario."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from agents.node import AgentConfig, AgentNode, _model
from analysis.local import local_laws
from schema.scenario import FaultSpec, load_scenario
from schema.wire import Command, State, decode

SCENARIOS = sorted((Path(__file__).resolve().parents[1] / "scenarios").glob("*.toml"))


class Capture:
    """Stands in for the zenoh publisher."""

    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


def commands(node: AgentNode, states: list[State], ages: list[float]) -> list[bytes]:
    cap = Capture()
    node._pub = cap
    for st, age in zip(states, ages, strict=True):
        node._step(st, age)
    return cap.sent


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_no_fault_path_equals_the_general_path(path: Path, mode: str) -> None:
    scen = load_scenario(path)
    laws = local_laws(_model(scen), scen.ids)
    rng = np.random.default_rng(7)
    states = [State("r", k, 0.01 * k, tuple(scen.ids), rng.normal(size=(scen.n, scen.dim)))
              for k in range(6)]
    ages = [0.002 * k for k in range(6)]
    for law in laws:
        cfg = AgentConfig(scenario=scen, agent_ids=(law.agent,), run_id="r", mode=mode)
        plain = AgentNode(law, cfg, None, threading.Event())
        plain.faults.faults = []  # the fast path
        general = AgentNode(law, cfg, None, threading.Event())
        # a fault far in the future: never active, but it forces the general path
        general.faults.faults = [FaultSpec(agent=law.agent, kind="freeze", at=1e9)]
        fast, slow = commands(plain, states, ages), commands(general, states, ages)
        assert len(fast) == len(states) and fast == slow, (path.stem, law.agent)
        cmd = decode(fast[-1], "r", Command, dim=scen.dim, ids=tuple(scen.ids))
        assert cmd.agent == law.agent and cmd.tick == 5 and cmd.age == ages[-1]


@pytest.mark.parametrize("dropout", [False, True])
def test_measurement_delay_uses_what_the_agent_saw_then(dropout: bool) -> None:
    """A 0.02 s measurement delay (two ticks) answers tick k from tick k-2's positions
    (the agent keeps only its own and its neighbours' rows), also with a neighbour
    dropped; before enough history exists it sends nothing and counts no-data."""
    scen = load_scenario(next(p for p in SCENARIOS if p.stem == "paper_tree9"))
    laws = local_laws(_model(scen), scen.ids)
    law = max(laws, key=lambda lw: len(lw.neighbours))  # an agent with several neighbours
    rng = np.random.default_rng(3)
    states = [State("r", k, 0.01 * k, tuple(scen.ids), rng.normal(size=(scen.n, scen.dim)))
              for k in range(8)]
    cfg = AgentConfig(scenario=scen, agent_ids=(law.agent,), run_id="r")
    delayed = AgentNode(law, cfg, None, threading.Event())
    faults = [FaultSpec(agent=law.agent, kind="delay", at=0.0, value=np.array(0.02))]
    if dropout:
        gone = scen.ids[law.neighbours[0]]
        faults.append(FaultSpec(agent=law.agent, kind="dropout", at=0.0, neighbour=gone))
    delayed.faults.faults = faults
    cap = Capture()
    delayed._pub = cap
    for st in states:
        delayed._on_state(Sample(st))
    assert delayed.counts["no-data"] == 2 and len(cap.sent) == len(states) - 2
    ref = AgentNode(law, cfg, None, threading.Event())
    ref.faults.faults = faults[1:]  # the same law, without the delay
    for k, payload in zip(range(2, len(states)), cap.sent, strict=True):
        got = decode(payload, "r", Command, dim=scen.dim, ids=tuple(scen.ids))
        want = commands(ref, [states[k - 2]], [0.0])[0]
        np.testing.assert_array_equal(
            got.u, decode(want, "r", Command, dim=scen.dim, ids=tuple(scen.ids)).u)
        assert got.tick == k


class Sample:
    """Stands in for a zenoh sample carrying an encoded state."""

    def __init__(self, st: State) -> None:
        from schema.wire import encode

        data = encode(st)
        self.key_expr = "driftswarm/r/world/state"
        self.payload = type("P", (), {"to_bytes": lambda _self: data})()
