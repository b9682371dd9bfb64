"""A run directory and its lock: one world at a time writes a run directory.

A run directory holds ``scenario.toml`` (as it ran), ``meta.json`` (run id, seed,
versions, mode, processes, start/end, exit reason, malformed-message counts),
``prediction.json`` and ``run.mcap`` (:mod:`driftswarm.runtime.recorder` writes it,
:mod:`driftswarm.runtime.run_data` reads it back).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

LOCK_NAME = ".lock"
"""The lock file of a run directory (held by its world for the whole run)."""


class RunDirBusy(Exception):
    """The run directory is locked by a running world."""


def lock_run_dir(run_dir: Path) -> int:
    """Create ``run_dir`` (mode 0700) and take its exclusive lock (``fcntl.flock`` on
    ``.lock``).

    Returns
    -------
    int
        The file descriptor that holds the lock (closing it releases the lock; the lock
        also ends with the process).

    Raises
    ------
    RunDirBusy
        Another process holds the lock: a world is recording there now.
    """
    run_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(run_dir, 0o700)  # its recording and metadata are for its owner
    fd = os.open(run_dir / LOCK_NAME, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        raise RunDirBusy(f"{run_dir} is in use by a running world (its {LOCK_NAME} is "
                         "locked); choose another --run-id or --out") from None
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())
    return fd


def run_dir_locked(run_dir: Path) -> bool:
    """Whether a running world holds ``run_dir``'s lock (False if there is no lock file)."""
    try:
        fd = os.open(run_dir / LOCK_NAME, os.O_RDWR | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False
