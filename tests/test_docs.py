"""The README and the documentation site, checked against the code.

The README stays short, its links resolve, its test command is exactly what CI runs,
and its Python example runs against a real run. The scenario reference is generated
from the schema's key table, and that table is what the reader enforces: every key it
documents is accepted, every bound it states is the reader's. The site builds with
``mkdocs build --strict`` and the quickstart notebook executes (both ``slow``).
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from driftswarm.schema import fields
from driftswarm.schema.fault_kinds import FAULT_KINDS, parse_fault
from driftswarm.schema.scenario import parse_scenario
from driftswarm.schema.validate import ScenarioError
from tests.procs import ROOT

README = (ROOT / "README.md").read_text()

BASE = """
name = "docs"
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


def _blocks(text: str, lang: str) -> list[str]:
    """The fenced code blocks of one language, in order."""
    return re.findall(rf"^```{lang}\n(.*?)^```", text, flags=re.S | re.M)


def _section(text: str, title: str) -> str:
    """A ``## title`` section of a Markdown text, up to the next ``## ``."""
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else len(text)]


def _hooks() -> ModuleType:
    """``docs/hooks.py``, the mkdocs hook that generates the scenario reference."""
    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_readme_is_short() -> None:
    assert len(README.splitlines()) <= 200


def test_readme_links_resolve() -> None:
    targets = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", README)
    local = [t for t in targets if "://" not in t]
    assert local, "the README links into the docs"
    missing = [t for t in local if not (ROOT / t).exists()]
    assert not missing, f"README links to missing files: {missing}"


def test_ci_runs_exactly_the_readme_test_command() -> None:
    (command,) = [line for line in _blocks(_section(README, "Tests"), "sh")[0].splitlines()
                  if line and not line.startswith("#")]
    ci = [line for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line and not line.startswith(("#", "set ", "cd ", "command -v"))]
    assert ci == [command], f".ci/run runs {ci}, the README says {command!r}"
    # and the "Two commands" section gives the same one
    two = _blocks(_section(README, "Two commands"), "sh")
    assert any(command in block for block in two)
    assert 'pytest -m "not multiprocess and not slow"' in README


def test_the_demo_steps_are_the_demo_command() -> None:
    """Each step of the demo's table is a step of the one demo command, in its order."""
    demo = _blocks(_section(README, "Two commands"), "sh")[0].replace("\\\n", " ")
    steps = re.findall(r"^\| `(\.venv/bin/driftswarm [^`]+)` \|", _section(README, "The demo, step by step"),
                       flags=re.M)
    assert len(steps) == 4
    chained = [part.strip() for part in demo.split("&&")]
    assert [p for p in chained if p.startswith(".venv/bin/driftswarm")] == steps


def test_scenario_reference_documents_every_key_of_every_table() -> None:
    text = _hooks().reference()
    for section, keys in fields.SECTIONS.items():
        prefix = {"": "", "agents.sensor": "agents[i].sensor"}.get(section, section)
        for name, key in keys.items():
            dotted = f"{prefix}.{name}" if prefix else name
            row = next((r for r in text.splitlines() if r.startswith(f"| `{dotted}` |")), None)
            assert row is not None, f"{dotted} is not in the reference"
            assert key.limits() in row and key.unit in row
    for kind in FAULT_KINDS:
        assert f"### `{kind}`" in text


def _run_table(key: str, value: Any) -> str:
    return BASE + f"[run]\n{key} = {value!r}\n".replace("'", '"')


def test_every_documented_run_key_is_accepted_with_its_default() -> None:
    for name, key in fields.RUN.items():
        value = key.default if key.default is not None else 1.0
        scen = parse_scenario(_run_table(name, value))
        assert getattr(scen.run, name) == value


def test_an_undocumented_key_is_refused() -> None:
    with pytest.raises(ScenarioError, match="unknown key 'speed'"):
        parse_scenario(_run_table("speed", 1.0))


@pytest.mark.parametrize("name", [n for n, k in fields.RUN.items() if k.low is not None])
def test_the_reader_enforces_each_documented_lower_bound(name: str) -> None:
    key = fields.RUN[name]
    assert key.low is not None
    below = key.low if key.low_open else key.low - 1
    with pytest.raises(ScenarioError, match=re.escape(f"run.{name}")):
        parse_scenario(_run_table(name, int(below) if key.type == "integer" else float(below)))
    if not key.low_open:  # the bound itself is allowed
        parse_scenario(_run_table(name, int(key.low) if key.type == "integer" else key.low))


@pytest.mark.parametrize("kind", [k for k, keys in fields.FAULT_KINDS.items()
                                  if any(key.high is not None for key in keys.values())])
def test_the_reader_enforces_each_documented_fault_limit(kind: str) -> None:
    body = {"heading_bias": 'model = "unicycle"', "saturation": 'model = "unicycle"',
            "gain": 'model = "velocity_tracking"\ngain = 2.0'}.get(kind)
    scen = parse_scenario(BASE + (f"[bodies]\n{body}\n" if body else ""))
    for name, key in fields.FAULT_KINDS[kind].items():
        if key.high is None:
            continue
        extra: dict[str, Any] = {"mode": "constant"} if kind == "rogue" else \
            {"limit": "max_speed"} if kind == "saturation" else {}

        def value(x: float, key: fields.Key = key) -> Any:
            return [x, 0.0] if key.type == "vector" else x

        ok = {"agent": 1, "kind": kind, "at": 0.0, **extra, name: value(key.high)}
        assert parse_fault(ok, scen) is not None
        with pytest.raises(ScenarioError, match=re.escape(f"{key.high:g}")):
            parse_fault({**ok, name: value(np.nextafter(key.high, np.inf))}, scen)


def test_the_scenario_page_is_generated_at_build() -> None:
    page = (ROOT / "docs" / "scenario-format.md").read_text()
    hooks = _hooks()
    assert hooks.MARKER in page and "| `run.dt` |" not in page  # written by the hook only
    out = hooks.on_page_markdown(page, None, None, None)
    assert hooks.MARKER not in out and "| `run.dt` |" in out


@pytest.mark.multiprocess
@pytest.mark.timeout(240)
def test_readme_python_example_runs_against_a_real_run(tmp_path: Path, paper_run: Path) -> None:
    """The README's Python block, executed where the session's run of the paper scenario
    is ``runs/latest``; its measured drift is the predicted one (the lockstep run is the
    forward-Euler of the same system, whose settled drift is ṽ)."""
    (code,) = _blocks(README, "python")
    (tmp_path / "scenarios").symlink_to(ROOT / "scenarios")
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "latest").symlink_to(paper_run)
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "stable: True" in out.stdout
    err = float(re.search(r"relative error (\S+)", out.stdout).group(1))  # type: ignore[union-attr]
    assert err < 1e-4, out.stdout


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_docs_build_strictly(tmp_path: Path) -> None:
    """``mkdocs build --strict``: every page, link, anchor and API reference resolves
    (the docs extra is part of the test extra: no skip when it is missing)."""
    res = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                          str(tmp_path / "site")], cwd=ROOT, capture_output=True, text=True,
                         timeout=280, env=dict(os.environ, NO_MKDOCS_2_WARNING="1"))
    assert res.returncode == 0, res.stdout + res.stderr
    scen = (tmp_path / "site" / "scenario-format" / "index.html").read_text()
    assert "run.startup_timeout" in scen and "restart_after" in scen
    api = (tmp_path / "site" / "api" / "index.html").read_text()
    for name in ("load_scenario", "predict", "load_run", "Prediction", "RunData", "Scenario"):
        assert f"driftswarm.{name}" in api, name


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_quickstart_notebook_executes(tmp_path: Path) -> None:
    import nbformat
    from jupyter_client.manager import KernelManager
    from nbclient import NotebookClient

    import driftswarm

    nb = nbformat.read(ROOT / "docs" / "quickstart.ipynb", as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), \
        "the notebook is stored without outputs"
    # the kernel talks over Unix sockets in tmp_path, not TCP ports
    km = KernelManager(kernel_name="python3", transport="ipc", ip=str(tmp_path / "kernel"))
    NotebookClient(nb, km=km, timeout=120,
                   resources={"metadata": {"path": str(ROOT / "docs")}}).execute()
    text = "\n".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                     for o in c.outputs)
    assert not [o for c in nb.cells if c.cell_type == "code" for o in c.outputs
                if o.output_type == "error"]
    pred = driftswarm.predict(driftswarm.load_scenario(ROOT / "scenarios" / "paper_tree9.toml"))
    assert "stable: True (full spectrum)" in text
    assert f"speed {round(pred.speed, 6)}" in text
