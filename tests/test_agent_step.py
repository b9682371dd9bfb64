"""The agent's controller without a bus: its no-fault path gives exactly the commands the
general (fault-aware) path gives, in both modes, for every agent of every scenario; and
a measurement delay acts on what the agent saw then."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from driftswarm.agents.core import AgentController
from driftswarm.schema.codec import encode
from driftswarm.schema.fault_kinds import FaultSpec
from driftswarm.schema.messages import Command, State
from driftswarm.schema.scenario import Scenario, load_scenario
from driftswarm.theory.local import LocalLaw, local_laws
from driftswarm.theory.model import build_model
from tests.procs import ROOT

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


def controller(scen: Scenario, law: LocalLaw, faults: list[FaultSpec],
               max_age: float | None = None) -> AgentController:
    return AgentController(law, "r", {a: i for i, a in enumerate(scen.ids)}, faults, max_age)


def outputs(ctl: AgentController, states: list[State], ages: list[float]) -> list[bytes]:
    """What the node would publish: each state observed, then stepped."""
    out = []
    for st, age in zip(states, ages, strict=True):
        ctl.observe(st)
        cmd = ctl.step(st, age)
        if cmd is not None:
            assert isinstance(cmd, Command)
            out.append(encode(cmd))
    return out


def random_states(scen: Scenario, count: int, seed: int) -> list[State]:
    rng = np.random.default_rng(seed)
    # headings (for the unicycle scenarios) are drawn after each state's positions
    return [State("r", k, 0.01 * k, tuple(scen.ids), rng.normal(size=(scen.n, scen.dim)),
                  headings=rng.normal(size=scen.n) if scen.has_bodies else None)
            for k in range(count)]


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
@pytest.mark.parametrize("max_age", [None, 1.0])
def test_no_fault_path_equals_the_general_path(path: Path, max_age: float | None) -> None:
    scen = load_scenario(path)
    laws = local_laws(build_model(scen), scen.ids)
    states = random_states(scen, 6, 7)
    ages = [0.002 * k for k in range(6)]
    for law in laws:
        plain = controller(scen, law, [], max_age)  # the fast path
        # a fault far in the future: never active, but it forces the general path
        general = controller(scen, law, [FaultSpec(agent=law.agent, kind="freeze", at=1e9)],
                             max_age)
        fast, slow = outputs(plain, states, ages), outputs(general, states, ages)
        assert len(fast) == len(states) and fast == slow, (path.stem, law.agent)
        assert plain.seq == general.seq == len(states)


def test_stale_data_sends_nothing_and_is_counted() -> None:
    scen = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    law = local_laws(build_model(scen), scen.ids)[0]
    ctl = controller(scen, law, [], max_age=0.01)
    (st,) = random_states(scen, 1, 1)
    assert ctl.step(st, 0.02) is None and ctl.skipped == "stale" and ctl.counts["stale"] == 1
    assert isinstance(ctl.step(st, 0.005), Command) and ctl.skipped == ""


@pytest.mark.parametrize("dropout", [False, True])
def test_measurement_delay_uses_what_the_agent_saw_then(dropout: bool) -> None:
    """A 0.02 s measurement delay (two ticks) answers tick k from tick k-2's positions
    (the agent keeps only its own and its neighbours' rows), also with a neighbour
    dropped; before enough history exists it sends nothing and counts no-data."""
    scen = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    laws = local_laws(build_model(scen), scen.ids)
    law = max(laws, key=lambda lw: len(lw.neighbours))  # an agent with several neighbours
    states = random_states(scen, 8, 3)
    faults = [FaultSpec(agent=law.agent, kind="delay", at=0.0, value=np.array(0.02))]
    if dropout:
        gone = scen.ids[law.neighbours[0]]
        faults.append(FaultSpec(agent=law.agent, kind="dropout", at=0.0, neighbour=gone))
    delayed = controller(scen, law, faults)
    sent = []
    for st in states:
        delayed.observe(st)
        sent.append(delayed.step(st, 0.0))
    assert delayed.counts["no-data"] == 2 and sent[:2] == [None, None]
    for k in range(2, len(states)):
        got = sent[k]
        assert isinstance(got, Command) and got.tick == k
        ref = controller(scen, law, faults[1:])  # the same law, without the delay
        want = ref.step(states[k - 2], 0.0)
        assert isinstance(want, Command)
        np.testing.assert_array_equal(got.u, want.u)
