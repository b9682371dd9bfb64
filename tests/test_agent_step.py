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
