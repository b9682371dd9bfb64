"""What an export says about itself: the clock its times are on and the run it came from
(:func:`clock_epoch`, :func:`provenance`), shared by the Foxglove and ROS 2 exports."""

from __future__ import annotations

import json
import math

from driftswarm.runtime.run_data import RunData


def clock_epoch(run: RunData) -> tuple[int, str]:
    """The epoch of an export's clock: every message time is ``epoch + t`` (ns), ``t`` the
    simulation time. The epoch is the wall clock of the run's tick 0 (``meta.json``
    ``loop_started``, s since 1970-01-01 UTC), else the run's start (``started``), else 0;
    returns it in ns with its basis."""
    for key, what in (("loop_started", "tick 0"), ("started", "start")):
        v = run.meta.get(key)
        if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0:
            return round(v * 1e9), f"meta.json {key}: wall clock of the run's {what}"
    return 0, "the run recorded no start time: simulation time since 0"


def stamp_ns(epoch_ns: int, t: float) -> int:
    """The export time of simulation time ``t`` (s): ``epoch_ns + round(t · 1e9)``, ns."""
    return epoch_ns + round(float(t) * 1e9)


def provenance(run: RunData, epoch_ns: int, epoch_basis: str) -> dict[str, str]:
    """What a file needs to say what it is, as text: the run id, the scenario's TOML, the
    prediction's JSON (``driftswarm predict --json``) and where it came from
    (:attr:`RunData.prediction_source`), and the clock's epoch."""
    scen_path = run.path / "scenario.toml"
    return {
        "driftswarm.run_id": str(run.meta.get("run_id", run.path.name)),
        "driftswarm.scenario_toml": scen_path.read_text() if scen_path.is_file() else "",
        "driftswarm.prediction_json": json.dumps(run.prediction.to_json()),
        "driftswarm.prediction_source": run.prediction_source,
        "driftswarm.clock": (f"stamp = epoch + simulation time; epoch {epoch_ns} ns since "
                             f"1970-01-01T00:00:00Z ({epoch_basis})"),
        "driftswarm.epoch_ns": str(epoch_ns),
    }
