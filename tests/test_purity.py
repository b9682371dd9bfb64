"""An agent process's start-up stays light (the theory package's own purity is checked,
walked whole, in test_layout)."""

import subprocess
import sys

from tests.procs import ROOT


def test_agent_start_up_path_stays_light() -> None:
    """Agents start by the hundred on two cores: what an agent process loads before it
    joins the bus (the command line, arguments, config, its own law) pulls in no scipy,
    no world or recorder, no viewer or plotting, and no package metadata scan."""
    heavy = ("scipy", "mcap", "rerun", "matplotlib", "tqdm", "importlib.metadata",
             "driftswarm.world", "driftswarm.viz", "driftswarm.analysis",
             "driftswarm.runtime.recorder", "driftswarm.runtime.run_data")
    code = (
        "import sys\n"
        "import driftswarm.cli.main as cli\n"
        "from driftswarm.agents.node import AgentConfig, Host\n"
        "from driftswarm.runtime.roles import add_role_args, run_id_of\n"
        "from driftswarm.schema.scenario import load_scenario\n"
        "from driftswarm.theory.local import laws_for\n"
        "cli.entry_point('agent')\n"
        "scen = load_scenario('scenarios/square_maneuver.toml')\n"
        "laws = laws_for(scen, [1])\n"
        "cfg = AgentConfig(scenario=scen, agent_ids=(1,), laws=tuple(laws), run_id='r')\n"
        "host = Host(cfg, laws, None, None)\n"
        "assert len(laws) == 1 and host.ctl.ctls[0].law is laws[0]\n"
        f"heavy = {heavy!r}\n"
        "print(','.join(sorted(m for m in sys.modules\n"
        "                      if any(m == h or m.startswith(h + '.') for h in heavy))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, cwd=ROOT, check=True)
    assert out.stdout.strip() == "", f"the agent's start-up pulled in: {out.stdout}"
