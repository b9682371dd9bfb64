"""``driftswarm export RUN --to csv|parquet|npz|foxglove|ros2bag``: a recorded run as plain
tables, as an MCAP with Foxglove's schemas (:mod:`driftswarm.analysis.foxglove`) or as a
ROS 2 bag (:mod:`driftswarm.analysis.ros2bag`).

Two long-format tables (:meth:`driftswarm.runtime.run_data.RunData.states_table` and
:meth:`~driftswarm.runtime.run_data.RunData.events_table`):

- ``states``: one row per (state, agent): ``time`` (simulation s), ``tick``, ``agent``
  (id), ``x``, ``y``[, ``z``] (units), ``ux``, ``uy``[, ``uz``] (the command in effect,
  units/s, empty/NaN before the agent's first command; a unicycle's command is its
  inputs ``(v, ω)``), ``age`` (simulation s), and with bodies (:mod:`driftswarm.schema.bodies`)
  ``heading`` (rad, when some body is a unicycle; ``x``, ``y`` are then its offset point)
  and ``vx``, ``vy``[, ``vz``] (the inner loop's velocity, when some body tracks velocity);
- ``events``: one row per event: ``time``, ``source``, ``kind``, ``agent`` (-1: none),
  ``text``.

``csv`` writes ``states.csv`` and ``events.csv``; ``parquet`` writes ``states.parquet``
and ``events.parquet`` (needs pyarrow, the ``data`` extra), the states table a piece of
:data:`CHUNK_ROWS` rows at a time (one Parquet row group each); ``npz`` writes one
``run.npz`` with the arrays on the states' time base (``times`` (T,), ``ids`` (n,),
``positions`` (T, n, m), ``u`` (T, n, m), ``ages`` (T, n), with bodies ``headings``
(T, n), ``axles`` (T, n, 2) and ``body_velocities`` (T, n, m)) and the events' columns as
``events_<column>``.

Each file says what it is (:func:`~driftswarm.analysis.provenance.provenance`: the run
id, the scenario's TOML, the prediction's JSON it was compared with, where that came from,
the clock's epoch): in the Parquet files' schema metadata and as 0-d string arrays of
``run.npz`` (keys ``driftswarm.scenario_toml``, ``driftswarm.prediction_json``, ...);
CSV has no place for it, so ``scenario.toml`` and ``prediction.json`` are written beside
the tables (unless they go into the run directory itself, which has them).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.runtime.run_data import RunData

FORMATS = ("csv", "parquet", "npz", "foxglove", "ros2bag")
CHUNK_ROWS = 1 << 18
"""Rows of the states table written at a time (whole states each)."""

Table = dict[str, NDArray[Any]]


class ExportError(Exception):
    """A format's library is missing; the message says how to get it."""


def write_csv(tables: Iterable[Table], path: Path) -> None:
    """Write columns as CSV with a header, piece by piece (each piece a table with the
    same columns); floats as ``repr`` (round-trip exact), NaN as an empty field."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        header = False
        for table in tables:
            names = list(table)
            if not header:
                w.writerow(names)
                header = True
            cols = [table[n].tolist() for n in names]
            w.writerows(["" if isinstance(v, float) and math.isnan(v) else
                         repr(v) if isinstance(v, float) else v for v in row]
                        for row in zip(*cols, strict=True))


def write_parquet(tables: Iterable[Table], path: Path,
                  metadata: dict[str, str] | None = None) -> None:
    """Write columns as one Parquet file (pyarrow), one row group per piece, with
    ``metadata`` as the schema's key-value metadata."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:
        raise ExportError("--to parquet needs pyarrow: pip install pyarrow "
                          "(or pip install 'driftswarm[data]')") from exc
    writer = None
    try:
        for table in tables:
            t = pa.table({k: pa.array(v) for k, v in table.items()})
            if metadata:
                t = t.replace_schema_metadata(metadata)
            if writer is None:
                writer = pq.ParquetWriter(str(path), t.schema)
            writer.write_table(t)
    finally:
        if writer is not None:
            writer.close()


def write_npz(run: RunData, path: Path, metadata: dict[str, str] | None = None) -> None:
    """The arrays on the states' time base, the events' columns and each ``metadata``
    text as a 0-d string array, in one ``.npz``."""
    arrays: dict[str, Any] = {"times": run.times, "ticks": run.ticks,
                              "ids": np.array(run.ids, dtype=np.int64),
                              "positions": run.positions, "u": run.u, "ages": run.ages}
    if run.headings is not None:
        arrays.update(headings=run.headings, axles=run.axles)
    if run.body_velocities is not None:
        arrays["body_velocities"] = run.body_velocities
    arrays.update({f"events_{k}": v for k, v in run.events_table().items()})
    arrays.update({k: np.array(v) for k, v in (metadata or {}).items()})
    np.savez_compressed(path, **arrays)


def export(run: RunData, fmt: str, out: Path, every: int = 1) -> list[Path]:
    """Write ``run`` in format ``fmt`` (one of ``FORMATS``) under ``out``; the files.
    ``every``: with ``foxglove``, every ``every``-th state (and the last)."""
    out.mkdir(parents=True, exist_ok=True)
    if fmt == "foxglove":
        from driftswarm.analysis.foxglove import FoxgloveMissing, write_foxglove

        path = out / "foxglove.mcap"
        try:
            write_foxglove(run, path, every)
        except FoxgloveMissing as exc:
            raise ExportError(str(exc)) from None
        return [path]
    if fmt == "ros2bag":
        from driftswarm.analysis.ros2bag import RosbagsMissing, write_ros2bag

        path = out / "ros2bag"
        _clear_bag(path)
        try:
            write_ros2bag(run, path)
        except RosbagsMissing as exc:
            raise ExportError(str(exc)) from None
        return [path]
    from driftswarm.analysis.provenance import clock_epoch, provenance

    info = provenance(run, *clock_epoch(run))
    if fmt == "npz":
        path = out / "run.npz"
        write_npz(run, path, info)
        return [path]
    paths = [out / f"states.{fmt}", out / f"events.{fmt}"]
    # the states in pieces: a 10,000-agent run has tens of millions of rows
    if fmt == "parquet":
        write_parquet(run.states_tables(CHUNK_ROWS), paths[0], info)
        write_parquet([run.events_table()], paths[1], info)
        return paths
    write_csv(run.states_tables(CHUNK_ROWS), paths[0])
    write_csv([run.events_table()], paths[1])
    if out.resolve() != run.path.resolve():  # CSV has no metadata: the run's own files beside
        (out / "scenario.toml").write_text(info["driftswarm.scenario_toml"])
        (out / "prediction.json").write_text(info["driftswarm.prediction_json"])
        paths += [out / "scenario.toml", out / "prediction.json"]
    return paths


def _clear_bag(path: Path) -> None:
    """Remove an earlier export's bag folder (only a folder holding nothing but a bag's
    ``metadata.yaml`` and ``.mcap``), so that an export overwrites as the others do."""
    if not path.exists():
        return
    names = {p.name for p in path.iterdir()} if path.is_dir() else None
    if names is None or not names <= {"metadata.yaml", f"{path.name}.mcap"}:
        raise ExportError(f"{path}: exists and is not a bag this export wrote; "
                          "move it or give another --out")
    for name in names:
        (path / name).unlink()
    path.rmdir()
