"""The ``.rrd`` holds the error norms as values beside their log10 plot series, read back
with the rerun SDK (as ``docs/viewing.md`` says) and held against ``load_run``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import driftswarm
from tests.test_ros2bag import unicycle_run


def read_scalars(path: Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """``(sim_time s, value)`` of a ``Scalars`` entity of a ``.rrd``, in time order, read
    with the rerun SDK's chunk reader (the recipe in docs/viewing.md)."""
    from rerun import chunk

    times: list[float] = []
    values: list[float] = []
    for c in chunk.RrdReader(str(path)).stream().to_chunks():
        if str(c.entity_path) != entity:
            continue
        rb = c.to_record_batch()
        if "Scalars:scalars" not in rb.schema.names or "sim_time" not in rb.schema.names:
            continue
        t = rb.column("sim_time").cast("int64").to_pylist()  # a duration, ns
        for ti, v in zip(t, rb.column("Scalars:scalars").to_pylist(), strict=True):
            if v is not None:
                times.append(ti / 1e9)
                values.append(v[0])
    order = np.argsort(times, kind="stable")
    return np.array(times)[order], np.array(values)[order]


def test_rrd_error_norms_are_the_values_load_run_gives(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """``driftswarm view RUN --rrd FILE --every 0``'s replay, in process (the command
    line's own path is tested in test_viz)."""
    from driftswarm.viz.rerun_sink import SinkSpec
    from driftswarm.viz.view import replay

    monkeypatch.setenv("CI", "1")  # no analytics
    monkeypatch.delenv("RERUN", raising=False)  # RERUN=off would turn the sink off
    run_dir = unicycle_run(tmp_path)
    rrd = tmp_path / "replay.rrd"
    view = replay(run_dir, SinkSpec("rrd", str(rrd)), every=0.0)
    assert view.logged == 4
    run = driftswarm.load_run(run_dir)
    pred = run.prediction
    tails, heads = run.scenario.edge_arrays()
    # independently of the code under test: numpy on the recorded positions
    z = run.positions[:, tails] - run.positions[:, heads]
    shape = np.sqrt(((z - pred.relative_positions[None]) ** 2).sum(axis=(1, 2)))
    pdot = np.diff(run.positions, axis=0) / np.diff(run.t)[:, None, None]
    vel = np.sqrt(((pdot - pred.velocity) ** 2).sum(axis=(1, 2)))

    t, got = read_scalars(rrd, "/error_norms/shape")
    np.testing.assert_allclose(t, run.t, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got, shape, rtol=1e-12, atol=0)
    t, got = read_scalars(rrd, "/error_norms/velocity")
    np.testing.assert_allclose(t, run.t[1:], rtol=0, atol=1e-9)
    np.testing.assert_allclose(got, vel, rtol=1e-12, atol=0)
    # the plot's series beside them: their base-10 logarithm (these norms are above the floor)
    _, logs = read_scalars(rrd, "/errors/shape")
    np.testing.assert_allclose(logs, np.log10(shape), rtol=0, atol=1e-12)
