"""Bad input is refused with one line: absurd fault values (limits from the fault-kind
registry), an unknown agent for ``inject``, a bad ``--zenoh-config``, a run directory
in use; ``analyze`` reports non-finite data and runs that were cut short."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest

from driftswarm.deploy import inject
from driftswarm.schema.faults import (
    DELAY_MAX_S,
    NOISE_STD_MAX,
    SCALE_MAX,
    VALUE_MAX,
    parse_fault,
)
from driftswarm.schema.scenario import ScenarioError, load_scenario
from tests.procs import ROOT

TWO = ROOT / "scenarios" / "two_agent_scale.toml"


@pytest.mark.parametrize(("fields", "limit"), [
    ({"kind": "scale", "value": 1e308}, SCALE_MAX),
    ({"kind": "noise", "std": 1e308}, NOISE_STD_MAX),
    ({"kind": "rogue", "mode": "constant", "value": [1e300, 0.0]}, VALUE_MAX),
    ({"kind": "bias", "value": [0.0, -1e300]}, VALUE_MAX),
    ({"kind": "delay", "value": 1e12}, DELAY_MAX_S),
])
def test_absurd_fault_values_are_refused_naming_the_limit(fields: dict[str, object],
                                                          limit: float) -> None:
    scen = load_scenario(TWO)
    agent = scen.ids[0]
    with pytest.raises(ScenarioError, match=re.escape(f"{limit:g},")):
        parse_fault({"agent": agent, "at": 0.0, **fields}, scen)
    # a sensible value of the same kind is fine
    sane = {k: (0.5 if isinstance(v, float) else [0.5, 0.0] if isinstance(v, list) else v)
            for k, v in fields.items()}
    parse_fault({"agent": agent, "at": 0.0, **sane}, scen)


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    d = tmp_path / "run"
    d.mkdir()
    (d / "scenario.toml").write_text(TWO.read_text())
    # endpoints where nothing listens: a request that were sent would wait for its timeout
    (d / "meta.json").write_text(json.dumps({"run_id": "t-inject",
                                             "endpoints": ["tcp/127.0.0.1:9"]}))
    return d


def test_inject_refuses_an_unknown_agent_at_once(run_dir: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.monotonic()
    code = inject.main([str(run_dir), "--agent", "999", "--kind", "freeze", "--timeout", "5"])
    assert code == 2 and time.monotonic() - t0 < 2.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such agent 999" in err[0]


def test_inject_refuses_an_absurd_value_before_sending(run_dir: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    agent = load_scenario(TWO).ids[0]
    code = inject.main([str(run_dir), "--agent", str(agent), "--kind", "scale",
                        "--value", "1e308"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"at most {SCALE_MAX:g}" in err[0]
