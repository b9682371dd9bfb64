"""The math modules import no bus, serializer or viewer."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MATH = [
    "analysis.graph", "analysis.sensors", "analysis.maneuver", "analysis.system",
    "analysis.steady", "analysis.stability", "analysis.predict", "analysis.model",
    "analysis.fit", "analysis.local", "schema.scenario",
    "agents.control", "world.dynamics",
]
FORBIDDEN = ("zenoh", "msgpack", "rerun", "mcap")


def test_math_modules_import_no_bus_serializer_or_viewer() -> None:
    code = (
        "import importlib, sys\n"
        f"for mod in {MATH!r}: importlib.import_module(mod)\n"
        f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r})\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    assert out.stdout.strip() == "", f"math modules pulled in: {out.stdout}"


def test_agent_process_does_not_load_scipy() -> None:
    """Agents start by the hundred on two cores: their import path stays light."""
    code = (
        "import sys\n"
        "from agents.node import _model\n"
        "from agents.control import local_laws\n"
        "from schema.scenario import load_scenario\n"
        "scen = load_scenario('scenarios/square_maneuver.toml')\n"
        "laws = local_laws(_model(scen), scen.ids)\n"
        "assert len(laws) == 4\n"
        "print(','.join(m for m in sys.modules if m.split('.')[0] == 'scipy'))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    assert out.stdout.strip() == ""
