"""What ``driftswarm run`` says at the end of a run: the speed it held and its warnings.

Read from the run's ``meta.json`` (the world writes it), so the launcher and a later
reader say the same. ``driftswarm run --strict`` exits 1 when the summary lists a
warning.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

SPEED_HELD = 0.98
"""A realtime run held its speed if it reached at least this fraction of the speed asked
(the world's own warning uses the same bound)."""


@dataclass(frozen=True)
class RunSummary:
    """The end of a run, in words.

    Attributes
    ----------
    speed : str
        The speed held: simulation seconds per wall second, and in realtime mode the
        speed asked and the ticks that were late.
    warnings : tuple of str
        What went wrong without stopping the run: a realtime speed missed, commands
        missing in lockstep, agents that went silent in realtime, malformed messages, a
        recording error, a run that did not complete.
    """

    speed: str
    warnings: tuple[str, ...]


def summarize_run(meta: dict[str, Any]) -> RunSummary:
    """The :class:`RunSummary` of a run's metadata (``meta.json`` as a dict)."""
    warnings = []
    wall, sim = meta.get("loop_wall_s"), meta.get("final_time")
    if not wall or sim is None:
        speed = "speed held: unknown (the run did not reach its loop)"
    elif meta.get("mode") == "realtime":
        rt = meta.get("realtime", {})
        achieved = float(rt.get("achieved_speed", sim / wall))
        asked = float(rt.get("speed", meta.get("speed", 1.0)))
        speed = (f"speed held: {achieved:.3g}x of the {asked:g}x asked "
                 f"({sim:g} s of simulation in {wall:.3g} s; {rt.get('late_ticks', 0)} ticks "
                 "late)")
        if achieved < SPEED_HELD * asked:
            warnings.append(f"realtime speed missed: {achieved:.3g}x of the {asked:g}x asked")
    else:
        speed = (f"speed held: {sim / wall:.3g}x (lockstep: {sim:g} s of simulation in "
                 f"{wall:.3g} s, as fast as every agent answered)")
    if meta.get("exit_reason") not in (None, "completed"):
        warnings.append(f"the run did not complete: {meta['exit_reason']}")
    if meta.get("missing_commands") and meta.get("mode") != "realtime":
        # lockstep: an agent did not answer a tick within command_timeout (in realtime a
        # tick without a fresh command is the normal case at the start: not a warning)
        warnings.append(f"{meta['missing_commands']} missing commands (policy "
                        f"'{meta.get('missing_command_policy', '?')}')")
    events = meta.get("events")
    events = events if isinstance(events, list) else []
    lost = sorted({e.get("agent") for e in events
                   if isinstance(e, dict) and e.get("kind") == "lost"}, key=str)
    if lost:
        warnings.append(f"agents went silent during the run (no command for "
                        f"{meta.get('command_timeout', '?')} s): {', '.join(map(str, lost))}")
    malformed = (meta.get("malformed") or {}).get("total", 0)
    if malformed:
        warnings.append(f"{malformed} malformed messages dropped")
    if meta.get("recording_error"):
        warnings.append(f"recording error: {meta['recording_error']}")
    return RunSummary(speed, tuple(warnings))


def summarize_run_dir(run_dir: Path) -> RunSummary | None:
    """:func:`summarize_run` of ``run_dir/meta.json``; None if it cannot be read."""
    try:
        meta = json.loads((run_dir / "meta.json").read_text())
    except (OSError, ValueError):
        return None
    return summarize_run(meta) if isinstance(meta, dict) else None
