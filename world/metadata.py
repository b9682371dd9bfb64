"""``meta.json``: what the world writes about a run, atomically and not world-readable.

The file is written at the start (scenario, seed, versions, mode, layout), when every
agent is up, and at the end (exit reason, counters, events, malformed-message counts).
It and the run's other files are created with mode 0600 in a 0700 run directory.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Any


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` with mode 0600 (replacing what was there)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_CLOEXEC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            fd = -1
            f.write(text)
    finally:
        if fd >= 0:
            os.close(fd)


class MetaFile:
    """``meta.json`` of one run directory.

    Parameters
    ----------
    out_dir : Path
        The run directory.
    """

    ESSENTIALS = ("run_id", "scenario", "mode", "started", "ended", "exit_reason",
                  "final_time", "recording_error")

    def __init__(self, out_dir: Path) -> None:
        self.out_dir = out_dir
        self.meta: dict[str, Any] = {}

    def write(self, malformed: dict[str, Any], **extra: Any) -> bool:
        """Write the metadata (and ``extra``, merged in) through a temporary file; True if
        written.

        On a full disk (or any OSError) the file is rewritten in place instead, which
        frees its old blocks first: the whole metadata, else its essentials (run id,
        exit reason, recording error, end) with ``meta_error`` saying what was lost.
        If even that fails, one line on stderr says why; never a traceback.
        """
        self.meta.update(extra)
        self.meta["malformed"] = malformed
        final, tmp = self.out_dir / "meta.json", self.out_dir / "meta.json.tmp"
        try:
            write_private(tmp, json.dumps(self.meta, indent=2))
            tmp.replace(final)
            return True
        except OSError as exc:
            first = exc
            tmp.unlink(missing_ok=True)
        why = first.strerror or str(first)
        essentials = {k: self.meta.get(k) for k in self.ESSENTIALS}
        essentials["meta_error"] = f"the full metadata could not be written: {why}"
        for doc in (self.meta, essentials):
            try:
                write_private(final, json.dumps(doc))
                return True
            except OSError:
                continue
        print(f"driftswarm world: error: cannot write {final}: {why} (exit reason "
              f"{self.meta.get('exit_reason')!r}, recording error "
              f"{self.meta.get('recording_error')!r})", file=sys.stderr)
        return False
