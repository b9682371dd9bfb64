"""A process hosting many agents computes them as one, without a bus: the one sparse
product equals every agent's own law, a fault on one hosted agent changes that agent's
commands only, a crash stops that agent only, and a measurement delay still acts on
what the faulted agent saw then."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from driftswarm.agents.core import AgentController, HostController, Schedule
from driftswarm.schema.fault_kinds import FaultSpec
from driftswarm.schema.formations import write_grid_tree
from driftswarm.schema.messages import Command, State
from driftswarm.schema.scenario import Scenario, load_scenario
from driftswarm.theory.local import local_laws
from driftswarm.theory.model import build_model
from tests.procs import ROOT

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


def states(scen: Scenario, count: int, seed: int) -> list[State]:
    rng = np.random.default_rng(seed)
    return [State("r", k, 0.01 * k, tuple(scen.ids), rng.normal(size=(scen.n, scen.dim)))
            for k in range(count)]


def host_of(scen: Scenario, ids: list[int], faults: list[FaultSpec]) -> HostController:
    laws = local_laws(build_model(scen), scen.ids)
    return HostController([laws[scen.index_of(a)] for a in ids], "r",
                          {a: i for i, a in enumerate(scen.ids)}, faults)


def run_host(host: HostController, sts: list[State]) -> list[dict[int, np.ndarray]]:
    out = []
    for st in sts:
        host.observe(st)
        step = host.step(st)
        out.append(dict(zip(host.ids[step.rows].tolist(), step.u, strict=True)))
    return out


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_one_product_equals_each_agents_own_law(path: Path) -> None:
    scen = load_scenario(path)
    laws = local_laws(build_model(scen), scen.ids)
    sts = states(scen, 3, 1)
    got = run_host(host_of(scen, list(scen.ids), list(scen.faults)), sts)
    for law in laws:  # each agent on its own, through its own controller (independent)
        ctl = AgentController(law, "r", {a: i for i, a in enumerate(scen.ids)},
                              [f for f in scen.faults if f.agent == law.agent])
        for k, st in enumerate(sts):
            ctl.observe(st)
            cmd = ctl.step(st, 0.0)
            if isinstance(cmd, Command):
                np.testing.assert_allclose(got[k][law.agent], cmd.u, rtol=1e-13, atol=1e-13)
            else:
                assert law.agent not in got[k]


@pytest.fixture(scope="module")
def tree625(tmp_path_factory: pytest.TempPathFactory) -> Scenario:
    path = tmp_path_factory.mktemp("t") / "t.toml"
    write_grid_tree(path, 625, duration=1.0)
    return load_scenario(path)


@pytest.mark.parametrize("kind", ["scale", "bias", "dropout", "noise", "delay", "freeze",
                                  "rogue", "crash"])
def test_a_fault_on_one_of_625_hosted_agents_changes_only_its_commands(
        tree625: Scenario, kind: str) -> None:
    scen, target = tree625, 312
    law = local_laws(build_model(scen), scen.ids)[scen.index_of(target)]
    extra = {"scale": {"value": 1.5}, "bias": {"value": [0.3, -0.2]},
             "dropout": {"neighbour": scen.ids[law.neighbours[0]]}, "noise": {"std": 0.1},
             "delay": {"value": 0.02}, "freeze": {}, "rogue": {"value": [1.0, 2.0]},
             "crash": {}}[kind]
    extra = {k: np.asarray(v, dtype=float) if k == "value" else v for k, v in extra.items()}
    fault = FaultSpec(agent=target, kind=kind, at=0.03, **extra)  # type: ignore[arg-type]
    sts = states(scen, 8, 2)
    clean = run_host(host_of(scen, list(scen.ids), []), sts)
    faulted_host = host_of(scen, list(scen.ids), [fault])
    faulted = run_host(faulted_host, sts)
    for k in range(len(sts)):
        others = set(scen.ids) - {target}
        assert others <= set(faulted[k])  # every other agent still sends
        for a in others:  # and exactly what it sends without the fault
            np.testing.assert_array_equal(faulted[k][a], clean[k][a])
        if k < 3:  # before the fault, the target too (through its own controller, the
            # same law in another order of the sums: equal to rounding)
            np.testing.assert_allclose(faulted[k][target], clean[k][target],
                                       rtol=0, atol=1e-12)
    after = [faulted[k].get(target) for k in range(3, len(sts))]
    if kind in ("freeze", "crash"):
        assert all(u is None for u in after)
    elif kind == "rogue":
        assert all(np.array_equal(u, [1.0, 2.0]) for u in after)  # type: ignore[arg-type]
    else:
        assert any(u is None or not np.allclose(u, clean[k + 3][target])
                   for k, u in enumerate(after)), kind
    if kind == "crash":
        assert faulted_host.crashed.tolist().count(True) == 1
        assert faulted_host.ids[faulted_host.crashed].tolist() == [target]


def test_on_a_local_2d_tree_each_process_needs_its_neighbouring_blocks_only(
        tmp_path: Path) -> None:
    """The comb spanning tree of a 50 x 50 grid in row order, 250 agents (5 rows) per
    process: what a process's agents sense lies in its own block and the two beside it,
    so the state it receives does not grow with the swarm."""
    from driftswarm.schema.keys import blocks_of_rows, host_blocks

    path = tmp_path / "local.toml"
    write_grid_tree(path, 2500, duration=1.0, local=True)
    scen = load_scenario(path)
    for h, block in enumerate(host_blocks(scen.ids, 250)):
        needed = blocks_of_rows(host_of(scen, list(block), []).rows, 250)
        assert h in needed and set(needed) <= {h - 1, h, h + 1}, (h, needed)


def test_a_live_fault_moves_one_hosted_agent_off_the_shared_product(tree625: Scenario) -> None:
    sts = states(tree625, 4, 3)
    host, clean = host_of(tree625, list(tree625.ids), []), host_of(tree625, list(tree625.ids), [])
    a, b = run_host(host, sts[:2]), run_host(clean, sts[:2])
    assert all(np.array_equal(a[k][i], b[k][i]) for k in range(2) for i in a[k])
    host.ctls[100].add(FaultSpec(agent=tree625.ids[100], kind="freeze", at=0.0))
    after, ref = run_host(host, sts[2:]), run_host(clean, sts[2:])
    for k in range(2):
        assert tree625.ids[100] not in after[k]
        assert set(after[k]) == set(ref[k]) - {tree625.ids[100]}
        assert all(np.array_equal(after[k][i], ref[k][i]) for i in after[k])


def test_only_the_due_agents_compute_and_a_faulted_one_is_not_stepped_out_of_turn(
        tree625: Scenario) -> None:
    """Realtime hosting: ``step(st, age, due)`` returns the due agents' commands (each
    its own law's, from an agent controller of its own) and leaves the others untouched:
    a noisy agent that is not due draws no noise, so its later commands are the ones it
    computes when stepped on its own schedule alone."""
    scen = tree625
    noisy = scen.ids[7]
    fault = FaultSpec(agent=noisy, kind="noise", at=0.0, std=0.1, seed=5)
    sts = states(scen, 6, 4)
    host = host_of(scen, list(scen.ids), [fault])
    index_of = {a: i for i, a in enumerate(scen.ids)}
    laws = local_laws(build_model(scen), scen.ids)
    alone = AgentController(laws[7], "r", index_of, [fault])  # stepped at ticks 0, 3 only
    rng = np.random.default_rng(9)
    for k, st in enumerate(sts):
        host.observe(st)
        alone.observe(st)
        due = rng.random(len(scen.ids)) < 0.3
        due[7] = k in (0, 3)
        step = host.step(st, 0.002, due)
        got = dict(zip(host.ids[step.rows].tolist(), step.u, strict=True))
        assert set(got) == {scen.ids[i] for i in np.flatnonzero(due)}
        for i in np.flatnonzero(due)[:20]:
            if i == 7:
                continue
            ref = AgentController(laws[i], "r", index_of, []).step(st, 0.002)
            assert isinstance(ref, Command)
            np.testing.assert_allclose(got[scen.ids[i]], ref.u, rtol=1e-13, atol=1e-13)
        if due[7]:
            cmd = alone.step(st, 0.002)
            assert isinstance(cmd, Command)
            np.testing.assert_array_equal(got[noisy], cmd.u)


def serve(sched: Schedule, until: float, stall: tuple[float, float] | None = None
          ) -> list[list[float]]:
    """Run a schedule against a simulated clock: the times each agent computed."""
    out: list[list[float]] = [[] for _ in sched.period]
    now = 0.0
    while now < until:
        for i in np.flatnonzero(sched.due(now)):
            out[i].append(now)
        now = sched.wake()
        if stall is not None and stall[0] <= now < stall[1]:
            now = stall[1]  # the process was not scheduled for a while
    return out


def test_one_thread_serves_every_hosted_agent_at_its_own_rate() -> None:
    period = np.array([0.1, 0.05, 0.1, 0.02, 0.1 / 3])
    times = serve(Schedule(period, 0.0), 10.0)
    res = period.min() / 10.0
    for p, ts in zip(period, times, strict=True):
        assert abs(len(ts) - 10.0 / p) <= 1  # its own rate over 10 s
        gaps = np.diff(ts)
        assert gaps.min() >= p - res - 1e-9 and gaps.max() <= p + res + 1e-9
    starts = [ts[0] for ts in times]
    assert len(set(starts)) == len(starts)  # phases spread over the period
    # a one-second stall: each agent computes once when the process runs again (no
    # burst of the missed steps), then keeps its rate
    stalled = serve(Schedule(period, 0.0), 4.0, stall=(1.0, 2.0))
    for p, ts in zip(period, stalled, strict=True):
        t = np.asarray(ts)
        assert ((t > 1.0) & (t < 2.0)).sum() == 0
        assert ((t >= 2.0) & (t < 2.0 + p - res)).sum() == 1
        assert abs(((t >= 2.0 + p) & (t < 4.0)).sum() - (2.0 - p) / p) <= 1.5
    # a crashed agent is no longer served
    sched = Schedule(period, 0.0)
    sched.active[1] = False
    assert not any(sched.due(t)[1] for t in np.arange(0.0, 1.0, 0.001))
