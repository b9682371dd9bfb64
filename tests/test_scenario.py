"""Every scenario validation rule: exit code 2 and one line naming file, field and fix."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

import driftswarm
from driftswarm.cli.main import main
from driftswarm.schema.scenario import ScenarioError, load_scenario
from tests.procs import ROOT

SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))

BASE = """name = "t"
dim = 2
[[agents]]
id = 1
reference = [0.0, 0.0]
[[agents]]
id = 2
reference = [1.0, 0.0]
[[edges]]
tail = 1
head = 2
"""

CASES = [
    # (description, toml, field fragment, message fragment)
    ("unknown top key", 'nmae = "x"\n' + BASE, "nmae", "did you mean 'name'"),
    ("unknown agent key", BASE.replace("id = 2\n", "id = 2\nrefrence = [0.0, 1.0]\n"),
     "agents[1].refrence", "did you mean 'reference'"),
    ("unknown sensor key", BASE.replace("id = 2\n", "id = 2\nsensor = { scael = 1.0 }\n"),
     "agents[1].sensor.scael", "did you mean 'scale'"),
    ("unknown edge key", BASE + "wieght = 1.0\n", "edges[0].wieght", "did you mean 'weight'"),
    ("unknown run key", BASE + "[run]\ndt = 0.1\nduraton = 5.0\n", "run.duraton",
     "did you mean 'duration'"),
    ("duplicate id", BASE.replace("id = 2", "id = 1"), "agents[1].id", "duplicate id 1"),
    ("unknown agent in edge", BASE.replace("head = 2", "head = 7"), "edges[0].head",
     "unknown agent id 7"),
    ("self loop", BASE.replace("head = 2", "head = 1"), "edges[0]", "self-loop"),
    ("duplicate edge", BASE + "[[edges]]\ntail = 2\nhead = 1\n", "edges[1]", "duplicate edge"),
    ("disconnected", BASE + "[[agents]]\nid = 3\nreference = [5.0, 5.0]\n", "edges",
     "disconnected"),
    ("wrong vector length", BASE.replace("reference = [1.0, 0.0]", "reference = [1.0]"),
     "agents[1].reference", "must have 2 numbers"),
    ("nan", BASE.replace("reference = [1.0, 0.0]", "reference = [nan, 0.0]"),
     "agents[1].reference[0]", "finite"),
    ("inf", BASE.replace("reference = [1.0, 0.0]", "reference = [1.0, inf]"),
     "agents[1].reference[1]", "finite"),
    ("scale zero", BASE.replace("id = 2\n", "id = 2\nsensor = { scale = 0.0 }\n"),
     "agents[1].sensor.scale", "> 0"),
    ("scale negative", BASE.replace("id = 2\n", "id = 2\nsensor = { scale = -1.0 }\n"),
     "agents[1].sensor.scale", "> 0"),
    ("weight zero", BASE + "weight = 0.0\n", "edges[0].weight", "> 0"),
    ("weight negative", BASE + "weight = -2\n", "edges[0].weight", "> 0"),
    ("maneuver undesignable",
     BASE.replace("reference = [1.0, 0.0]", "reference = [0.0, 0.0]")
     + "[maneuver]\nvelocity = [1.0, 0.0]\n", "maneuver.velocity", "cannot be designed"),
    ("maneuver kappa zero", BASE + "[maneuver]\nvelocity = [1.0, 0.0]\nkappa = 0.0\n",
     "maneuver.kappa", "non-zero"),
    ("maneuver wrong length", BASE + "[maneuver]\nvelocity = [1.0]\n", "maneuver.velocity",
     "must have 2 numbers"),
    ("2D rotation as list", BASE.replace("id = 2\n", "id = 2\nsensor = { rotation = [0.1] }\n"),
     "agents[1].sensor.rotation", "one angle"),
    ("3D rotation wrong length",
     BASE.replace("dim = 2", "dim = 3").replace("[0.0, 0.0]", "[0.0, 0.0, 0.0]")
     .replace("[1.0, 0.0]", "[1.0, 0.0, 0.0]")
     .replace("id = 2\n", "id = 2\nsensor = { rotation = [0.1, 0.2] }\n"),
     "agents[1].sensor.rotation", "must have 3 numbers"),
    ("dt not positive", BASE + "[run]\ndt = 0.0\n", "run.dt", "> 0"),
    ("duration not a number", BASE + '[run]\nduration = "long"\n', "run.duration", "number"),
    ("bad policy", BASE + '[run]\nmissing_command = "guess"\n', "run.missing_command",
     "hold, zero"),
    ("missing name", BASE.replace('name = "t"\n', ""), "name", "required"),
    ("one agent", 'name = "t"\ndim = 2\n[[agents]]\nid = 1\nreference = [0.0, 0.0]\n'
     "[[edges]]\ntail = 1\nhead = 1\n", "agents", "at least 2"),
    ("bad toml", BASE + "[[edges\n", "(syntax)", "not valid TOML"),
    ("id not int", BASE.replace("id = 2", 'id = "two"'), "agents[1].id", "integer"),
    ("initial wrong length", BASE.replace("id = 2\n", "id = 2\ninitial = [1.0, 2.0, 3.0]\n"),
     "agents[1].initial", "must have 2 numbers"),
    # what the bulk reading of a well-formed file must not let through either
    ("id a boolean", BASE.replace("id = 2", "id = true"), "agents[1].id", "integer"),
    ("negative id", BASE.replace("id = 2", "id = -2"), "agents[1].id", ">= 0"),
    ("reference a boolean", BASE.replace("reference = [1.0, 0.0]", "reference = [true, 0.0]"),
     "agents[1].reference[0]", "must be a number"),
    ("reference a string", BASE.replace("reference = [1.0, 0.0]", 'reference = ["1", 0.0]'),
     "agents[1].reference[0]", "must be a number"),
    ("scale a boolean", BASE.replace("id = 2\n", "id = 2\nsensor = { scale = true }\n"),
     "agents[1].sensor.scale", "must be a number"),
    ("rotation nan", BASE.replace("id = 2\n", "id = 2\nsensor = { rotation = nan }\n"),
     "agents[1].sensor.rotation", "finite"),
    ("rate zero", BASE.replace("id = 2\n", "id = 2\nrate = 0.0\n"), "agents[1].rate", "> 0"),
    ("initial inf", BASE.replace("id = 2\n", "id = 2\ninitial = [inf, 0.0]\n"),
     "agents[1].initial[0]", "finite"),
    ("1D rotation", BASE.replace("dim = 2", "dim = 1").replace("[0.0, 0.0]", "[0.0]")
     .replace("[1.0, 0.0]", "[1.0]").replace("id = 2\n", "id = 2\nsensor = { rotation = 0.1 }\n"),
     "agents[1].sensor.rotation", "in 1D the only rotation is 0"),
    ("weight a boolean", BASE + "weight = true\n", "edges[0].weight", "must be a number"),
    ("edge end a float", BASE.replace("head = 2", "head = 2.0"), "edges[0].head", "integer"),
]


@pytest.mark.parametrize(("desc", "text", "fld", "msg"), CASES, ids=[c[0] for c in CASES])
def test_rule(scenario_file: Callable[..., Path], capsys: pytest.CaptureFixture[str], desc: str,
              text: str, fld: str, msg: str) -> None:
    path = scenario_file(text, "bad.toml")
    with pytest.raises(ScenarioError) as info:
        driftswarm.load_scenario(path)  # the file's rules and the theory's checks
    assert info.value.field == fld, desc
    assert msg in info.value.message, desc
    assert main(["predict", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert str(path) in err[0] and fld in err[0] and msg in err[0]


def _agents_and_edges_by_the_slow_path(text: str, path: str) -> tuple[list, list]:
    from driftswarm.schema.scenario import _parse_toml, _read_agents, _read_edges
    from driftswarm.schema.validate import Reader

    doc = _parse_toml(text, path)
    agents, index = _read_agents(Reader(path), doc["agents"], doc["dim"])
    return agents, _read_edges(Reader(path), doc["edges"], index)


def _generated(tmp_path: Path) -> list[Path]:
    """Large files of the benches, and one with initial positions, rates and weights."""
    import numpy as np

    from driftswarm.schema.formations import write_grid_tree

    out = [tmp_path / "grid.toml"]
    write_grid_tree(out[0], 500)
    rng = np.random.default_rng(3)
    lines = ['name = "mixed"', "dim = 2"]
    for i in range(60):
        lines += ["[[agents]]", f"id = {3 * i + 7}", f"reference = [{i}, {rng.normal():.17g}]"]
        if i % 3 == 0:
            lines.append(f"initial = [{rng.normal():.17g}, {i}]")
        if i % 4 == 0:
            lines.append(f"rate = {20 + i}")
        if i % 5:
            lines.append(f"sensor = {{ scale = {rng.uniform(0.5, 2):.17g}, rotation = {i % 3} }}")
    for i in range(1, 60):
        lines += ["[[edges]]", f"tail = {3 * int(rng.integers(0, i)) + 7}", f"head = {3 * i + 7}"]
        if i % 2:
            lines.append(f"weight = {rng.uniform(0.1, 3):.17g}")
    out.append(tmp_path / "mixed.toml")
    out[1].write_text("\n".join(lines) + "\n")
    return out


def test_well_formed_files_read_in_bulk_as_agent_by_agent(tmp_path: Path) -> None:
    """The bulk reading of a well-formed file gives exactly what reading it agent by agent
    and edge by edge gives (every shipped scenario and generated ones)."""
    import numpy as np

    from driftswarm.schema.scenario import _agents_fast, _parse_toml

    for path in [*SCENARIOS, *_generated(tmp_path)]:
        scen = load_scenario(path)
        doc = _parse_toml(path.read_text(), str(path))
        assert (_agents_fast(doc["agents"], scen.dim) is None) == (scen.dim == 3), path
        agents, edges = _agents_and_edges_by_the_slow_path(path.read_text(), str(path))
        assert list(scen.edges) == edges, path
        assert len(scen.agents) == len(agents), path
        for got, want in zip(scen.agents, agents, strict=True):
            assert (got.id, got.scale, got.rate) == (want.id, want.scale, want.rate), path
            for name in ("reference", "rotation", "initial"):
                g, w = getattr(got, name), getattr(want, name)
                assert (g is None) == (w is None), (path, name)
                if g is not None:
                    assert g.dtype == w.dtype and g.shape == w.shape, (path, name)
                    np.testing.assert_array_equal(g, w)


def test_missing_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["predict", str(tmp_path / "nope.toml")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_bad_scenario_no_traceback_in_a_real_process(scenario_file: Callable[..., Path]) -> None:
    path = scenario_file(BASE.replace("id = 2\n", "id = 2\nsensor = { scale = -1.0 }\n"), "bad.toml")
    proc = subprocess.run([sys.executable, "-m", "driftswarm", "predict", str(path)],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1


@pytest.mark.parametrize("path", SCENARIOS, ids=[p.stem for p in SCENARIOS])
def test_shipped_scenarios_validate(path: Path) -> None:
    scen = load_scenario(path)
    assert scen.n >= 2 and len(scen.edges) >= 1


def test_shipped_set_covers_the_issue() -> None:
    scens = {p.stem: load_scenario(p) for p in SCENARIOS}
    from driftswarm.theory.predict import build_model

    models = {k: build_model(s) for k, s in scens.items()}
    assert scens["paper_tree9"].n == 9 and models["paper_tree9"].graph.is_tree()
    assert scens["square_maneuver"].maneuver is not None
    assert scens["two_agent_scale"].n == 2
    assert any(not m.graph.is_tree() for m in models.values())
    assert any(s.dim == 3 for s in scens.values())


def test_initial_positions_are_seeded() -> None:
    scen = load_scenario(ROOT / "scenarios" / "paper_tree9.toml")
    a, b = scen.initial_positions(), scen.initial_positions()
    assert (a == b).all() and a.shape == (9, 2)


FAULT_CASES = [
    ("unknown kind", 'kind = "scael"\nagent = 1\nat = 1.0\nvalue = 1.1', "faults[0].kind",
     "did you mean 'scale'"),
    ("missing kind", "agent = 1\nat = 1.0", "faults[0].kind", "is required"),
    ("unknown agent", 'kind = "scale"\nagent = 9\nat = 1.0\nvalue = 1.1', "faults[0].agent",
     "unknown agent id 9"),
    ("missing at", 'kind = "scale"\nagent = 1\nvalue = 1.1', "faults[0].at", "is required"),
    ("negative at", 'kind = "scale"\nagent = 1\nat = -1.0\nvalue = 1.1', "faults[0].at", ">= 0"),
    ("until before at", 'kind = "scale"\nagent = 1\nat = 5.0\nuntil = 2.0\nvalue = 1.1',
     "faults[0].until", "later than at"),
    ("scale missing value", 'kind = "scale"\nagent = 1\nat = 1.0', "faults[0].value",
     "required for a scale fault"),
    ("scale not positive", 'kind = "scale"\nagent = 1\nat = 1.0\nvalue = 0.0', "faults[0].value",
     "> 0"),
    ("field of another kind", 'kind = "scale"\nagent = 1\nat = 1.0\nvalue = 1.1\nstd = 0.1',
     "faults[0].std", "unknown key"),
    ("bias wrong length", 'kind = "bias"\nagent = 1\nat = 1.0\nvalue = [1.0]', "faults[0].value",
     "must have 2 numbers"),
    ("noise nan", 'kind = "noise"\nagent = 1\nat = 1.0\nstd = nan', "faults[0].std", "finite"),
    ("dropout not a neighbour", 'kind = "dropout"\nagent = 1\nat = 1.0\nneighbour = 1',
     "faults[0].neighbour", "no neighbour 1"),
    ("delay bad target", 'kind = "delay"\nagent = 1\nat = 1.0\nvalue = 0.1\ntarget = "x"',
     "faults[0].target", "measurements, commands"),
    ("loss probability", 'kind = "loss"\nagent = 1\nat = 1.0\nprobability = 1.5',
     "faults[0].probability", "at most 1"),
    ("crash with until", 'kind = "crash"\nagent = 1\nat = 1.0\nuntil = 3.0', "faults[0].until",
     "restart_after"),
    ("rogue bad mode", 'kind = "rogue"\nagent = 1\nat = 1.0\nmode = "evil"', "faults[0].mode",
     "constant, random, malformed"),
    ("rogue constant needs value", 'kind = "rogue"\nagent = 1\nat = 1.0', "faults[0].value",
     "required"),
]


@pytest.mark.parametrize(("desc", "body", "fld", "msg"), FAULT_CASES,
                         ids=[c[0] for c in FAULT_CASES])
def test_fault_rule(scenario_file: Callable[..., Path], capsys: pytest.CaptureFixture[str],
                    desc: str, body: str, fld: str, msg: str) -> None:
    path = scenario_file(BASE + "\n[[faults]]\n" + body + "\n", "bad.toml")
    assert main(["predict", str(path)]) == 2, desc
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and fld in err[0] and msg in err[0], err


def test_overlapping_faults_rejected(scenario_file: Callable[..., Path]) -> None:
    path = scenario_file(BASE + '[[faults]]\nkind = "scale"\nagent = 1\nat = 1.0\nvalue = 1.1\n'
                         '[[faults]]\nkind = "scale"\nagent = 1\nat = 2.0\nvalue = 1.2\n',
                         "bad.toml")
    with pytest.raises(ScenarioError, match="overlaps faults"):
        load_scenario(path)


def test_valid_faults_round_trip(scenario_file: Callable[..., Path]) -> None:
    from driftswarm.schema.fault_kinds import parse_fault

    path = scenario_file(BASE + '[[faults]]\nkind = "bias"\nagent = 2\nat = 1.0\nuntil = 4.0\n'
                         'value = [0.5, -0.5]\n[[faults]]\nkind = "crash"\nagent = 1\nat = 3.0\n'
                         'restart_after = 2.0\n', "ok.toml")
    scen = load_scenario(path)
    assert [f.kind for f in scen.faults] == ["bias", "crash"]
    for f in scen.faults:
        again = parse_fault(f.to_dict(), scen)
        assert again.to_dict() == f.to_dict()
    assert scen.faults[0].active(2.0) and not scen.faults[0].active(4.0)


def test_fault_kind_of_the_wrong_type_is_one_line(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(BASE + '[[faults]]\nagent = 1\nkind = []\nat = 1.0\n')
    assert main(["predict", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "faults[0].kind" in err[0] and "unknown fault kind" in err[0]


@pytest.mark.parametrize("rid", ["../x", "a/b", "x" * 65])
def test_run_refuses_a_run_id_that_is_not_a_name(rid: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["run", str(SCENARIOS[0]), "--run-id", rid])
    assert info.value.code == 2
    assert "run id" in capsys.readouterr().err
