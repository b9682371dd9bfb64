"""driftswarm: displacement-consensus formation control, one OS process per agent over
Zenoh, checked against closed-form theory.

Every module is imported as ``driftswarm.<package>.<module>``. The packages, from the
ground floor up (each imports only from the floors below it):

1. ``schema``: the scenario model and the wire (the only module that knows bus bytes);
2. ``theory``: pure numpy/scipy math, one agent's local law included;
3. ``runtime``: the bus, process lifecycle, and the recording format (writer, reader);
4. ``agents``, ``world``: a pure core each, and a thin Zenoh node around it;
5. ``analysis`` (analyzer, report) and ``viz`` (the only importer of rerun);
6. ``deploy``: the launcher, routers, deployment bundles, inject;
7. ``cli``: the ``driftswarm`` command.

Each package is a top-level folder of the repository, installed under this one name
(this file is the folder ``api/``).

The public API is exported here, loaded on first use so that ``import driftswarm.<x>``
stays as light as ``x`` itself (an agent process must not pay for scipy):

- :func:`load_scenario` reads and validates a scenario file;
- :func:`predict` is what the theory says about it (a :class:`Prediction`);
- :func:`load_run` reads a recorded run directory back.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

if __name__ != "driftswarm":  # the folder imported by its own name
    raise ImportError(f"import driftswarm, not {__name__}: the folder api/ is the package "
                      "driftswarm itself (pip install -e .)")

if TYPE_CHECKING:
    from driftswarm.runtime.run_data import RunData, RunTables, load_run
    from driftswarm.schema.scenario import Scenario, ScenarioError
    from driftswarm.theory.predict import Prediction, predict

__all__ = ["Prediction", "RunData", "RunTables", "Scenario", "ScenarioError", "load_run",
           "load_scenario", "predict"]

_EXPORTS = {
    "Scenario": "driftswarm.schema.scenario",
    "ScenarioError": "driftswarm.schema.scenario",
    "predict": "driftswarm.theory.predict",
    "Prediction": "driftswarm.theory.predict",
    "load_run": "driftswarm.runtime.run_data",
    "RunData": "driftswarm.runtime.run_data",
    "RunTables": "driftswarm.runtime.run_data",
}


def load_scenario(path: str | Path) -> Scenario:
    """Read, validate and check a scenario file (TOML).

    The file's own rules (:func:`driftswarm.schema.scenario.load_scenario`) and those that
    need the mathematics (:func:`driftswarm.theory.model.check_scenario`).

    Raises
    ------
    ScenarioError
        Naming the file, the field and the fix.
    """
    from driftswarm.schema.scenario import load_scenario as read
    from driftswarm.theory.model import check_scenario

    return check_scenario(read(path))


def __getattr__(name: str) -> Any:
    """Load a public name from its module on first use (PEP 562)."""
    if name in _SUBPACKAGES:
        return importlib.import_module(f"driftswarm.{name}")
    if name == "__version__":
        from driftswarm.runtime.proc import package_version

        return package_version()
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'driftswarm' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    """The public names only (``dir(driftswarm)`` in a notebook), and the subpackages."""
    return sorted([*__all__, *_SUBPACKAGES])


_SUBPACKAGES = ("schema", "theory", "runtime", "agents", "world", "analysis", "viz", "deploy",
                "cli")
