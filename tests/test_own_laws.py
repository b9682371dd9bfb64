"""An agent process builds only its own agents' laws: the same numbers, bit for bit, as
the laws taken from the whole formation's model."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from driftswarm.schema.formations import to_toml, tree, with_mismatched_sensors
from driftswarm.schema.scenario import ManeuverSpec, Scenario, load_scenario, parse_scenario
from driftswarm.theory.local import LocalLaw, laws_for, local_laws
from driftswarm.theory.model import build_model
from tests.procs import ROOT

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


def same(a: LocalLaw, b: LocalLaw) -> None:
    assert (a.agent, a.index, a.neighbours) == (b.agent, b.index, b.neighbours)
    for name in ("zstar", "weights", "kappa_mu", "rotation", "sensor"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.shape == y.shape and np.array_equal(x, y), name
    assert a.scale == b.scale


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_own_laws_equal_the_model_laws_on_every_shipped_scenario(path: Path) -> None:
    scen = load_scenario(path)
    whole = local_laws(build_model(scen), scen.ids)
    for law in whole:
        (own,) = laws_for(scen, [law.agent])
        same(own, law)


def test_own_laws_with_a_maneuver_and_any_subset() -> None:
    f = with_mismatched_sensors(tree(30, seed=3), seed=3, rotation_spread=0.3)
    scen: Scenario = replace(parse_scenario(to_toml(f)),
                             maneuver=ManeuverSpec(np.array([1.0, -0.5]), 0.3))
    whole = local_laws(build_model(scen), scen.ids)
    pick = [scen.ids[i] for i in (29, 0, 17, 5)]
    for own, aid in zip(laws_for(scen, pick), pick, strict=True):
        same(own, whole[scen.index_of(aid)])
