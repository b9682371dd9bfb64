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


def test_agent_start_up_path_stays_light() -> None:
    """Agents start by the hundred on two cores: what an agent process loads before it
    joins the bus (arguments, config, its own law) pulls in no scipy, no world or
    recorder, no viewer or plotting, and no package metadata scan."""
    heavy = ("scipy", "world", "mcap", "rerun", "matplotlib", "tqdm", "importlib.metadata")
    code = (
        "import argparse, sys\n"
        "from agents.node import _model, add_agent_args, agent_config\n"
        "from analysis.local import local_laws\n"
        "from schema.scenario import load_scenario\n"
        "ap = argparse.ArgumentParser()\n"
        "add_agent_args(ap)\n"
        "args = ap.parse_args(['--scenario', 'scenarios/square_maneuver.toml', '--id', '1'])\n"
        "cfg = agent_config(args, load_scenario(args.scenario))\n"
        "laws = local_laws(_model(cfg.scenario), cfg.scenario.ids)\n"
        "assert len(laws) == 4\n"
        f"heavy = {heavy!r}\n"
        "print(','.join(sorted(m for m in sys.modules\n"
        "                      if m.split('.')[0] in heavy or m in heavy)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    assert out.stdout.strip() == "", f"the agent's start-up pulled in: {out.stdout}"
