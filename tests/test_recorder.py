"""The run recorder: order, what is on disk before close, close twice, a failing disk;
foreign states never replace the world's, junk keys are kept truncated."""

from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np
import pytest

from driftswarm.runtime.recorder import (
    DRAIN_S,
    FLUSH_S,
    ORIGIN_FOREIGN,
    ORIGIN_OUTSIDE,
    OUTSIDE_BYTES,
    Recorder,
)
from driftswarm.runtime.run_data import Samples, load_run
from driftswarm.schema.codec import encode
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import State
from driftswarm.schema.scenario import load_scenario
from tests.procs import ROOT, wait_for


def on_disk(path: Path, tmp: Path) -> list[tuple[str, bytes]]:
    """What a reader finds now, as if the writer had been killed (read from a copy)."""
    snap = tmp / "snap.mcap"
    shutil.copy(path, snap)
    return [(k, d) for k, d, _ in Samples(snap)]


def test_order_kept_and_flushed_without_further_writes_then_closed_twice(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    rec = Recorder(path)

    def writer(i: int) -> None:
        for k in range(500):
            rec.write(f"k/{i}", f"{i}:{k}".encode())

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    # nothing else is written: the writer thread still flushes everything, within a bound
    wait_for(lambda: len(on_disk(path, tmp_path)) == 2000, 10 * (FLUSH_S + DRAIN_S) + 5,
             "the queued samples to reach the file")
    rec.close({"exit_reason": "completed"})
    rec.close({"exit_reason": "again"})  # a second close is a no-op
    rec.write("late", b"x")  # after close: ignored
    got = [(k, d) for k, d, _ in Samples(path)]
    assert len(got) == 2000 and rec.error is None
    for i in range(4):
        assert [int(d.split(b":")[1]) for k, d in got if k == f"k/{i}"] == list(range(500))
    assert not rec._thread.is_alive()


def test_a_failing_disk_stops_recording_once_with_a_message(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = Recorder(tmp_path / "run.mcap")

    def broken(*_args: object, **_kw: object) -> None:
        raise OSError(28, "No space left on device")

    rec._writer.add_message = broken  # type: ignore[method-assign]
    rec.write("k", b"x")
    wait_for(lambda: rec.error is not None, 10, "the recorder to notice the failure")
    rec.write("k", b"y")  # ignored from now on: the queue does not grow
    assert len(rec._queue) == 0
    rec.close({"exit_reason": "completed"})  # never raises
    assert "No space left on device" in (rec.error or "")
    err = capsys.readouterr().err
    assert err.count("recording to") == 1 and "stopped" in err


def test_chunks_are_compressed_and_a_cut_file_still_reads(tmp_path: Path) -> None:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    path = tmp_path / "run.mcap"
    rec = Recorder(path)
    payload = bytes(range(64)) * 4  # a state-sized, repetitive sample
    for k in range(4000):
        rec.write(f"driftswarm/r/agent/{k % 9}/cmd", payload)
    rec.close({"exit_reason": "completed"})
    with open(path, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records
                  if isinstance(r, Chunk)]
    assert len(chunks) > 1 and {c.compression for c in chunks} == {"zstd"}
    raw = sum(c.uncompressed_size for c in chunks)
    assert path.stat().st_size < raw / 4  # compressed on disk
    assert [d for _, d, _ in Samples(path)] == [payload] * 4000
    cut = tmp_path / "cut.mcap"  # what a killed writer leaves: no summary, a partial chunk
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    samples = Samples(cut)
    got = [d for _, d, _ in samples]
    assert samples.truncated and 0 < len(got) < 4000 and set(got) == {payload}


def _recorded_run(tmp_path: Path, forged: bool, junk: int = 0) -> tuple[Path, np.ndarray]:
    """A run directory written through the recorder as the world writes it: its own
    states (no origin), and, with ``forged``, a forged state on every tick, half of them
    before the world's own, recorded as foreign; ``junk`` 1 MiB samples on junk keys."""
    scen_path = ROOT / "scenarios" / "two_agent_scale.toml"
    scen = load_scenario(scen_path)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "scenario.toml").write_text(scen_path.read_text())
    (run_dir / "meta.json").write_text(json.dumps({"run_id": "t-rec"}))
    keys = Keys("t-rec")
    rec = Recorder(run_dir / "run.mcap")
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(20, scen.n, scen.dim))
    ids = tuple(scen.ids)
    for k in range(20):
        own = encode(State("t-rec", k, k * scen.run.dt, ids, truth[k], k == 19))
        fake = encode(State("t-rec", k, k * scen.run.dt, ids, truth[k] + 100.0))
        if forged and k % 2 == 0:
            rec.write(keys.world_state, fake, origin=ORIGIN_FOREIGN)
        rec.write(keys.world_state, own)
        if forged and k % 2 == 1:
            rec.write(keys.world_state, fake, origin=ORIGIN_FOREIGN)
    for j in range(junk):
        rec.write(f"{keys.prefix}/junk/{j}", bytes(1 << 20), origin=ORIGIN_OUTSIDE)
    rec.close({"exit_reason": "completed"})
    return run_dir, truth


def test_forged_states_never_replace_the_worlds_own(tmp_path: Path) -> None:
    run_dir, truth = _recorded_run(tmp_path, forged=True)
    run = load_run(run_dir)
    assert run.positions.shape == truth.shape
    np.testing.assert_array_equal(run.positions, truth)
    assert run.undecodable.total == 20
    assert {r["reason"] for r in run.undecodable.as_list()} == {"foreign"}
    # the forged samples are in the file, on a channel marked foreign
    # a replay iterates the run's own samples only: the world's states, in order
    own = list(Samples(run_dir / "run.mcap"))
    assert len(own) == 20 and all(k == "driftswarm/t-rec/world/state" for k, _d, _t in own)
    origins = {(k, o) for k, _d, _t, o in Samples(run_dir / "run.mcap").records()}
    assert origins == {("driftswarm/t-rec/world/state", ""),
                       ("driftswarm/t-rec/world/state", ORIGIN_FOREIGN)}


def test_junk_keys_are_recorded_truncated(tmp_path: Path) -> None:
    run_dir, truth = _recorded_run(tmp_path, forged=False, junk=150)
    mcap = run_dir / "run.mcap"
    assert mcap.stat().st_size < 200_000  # 150 MiB of junk payloads sent
    junk = [d for k, d, _t, o in Samples(mcap).records() if o == ORIGIN_OUTSIDE]
    assert len(junk) == 150 and all(len(d) == OUTSIDE_BYTES for d in junk)
    np.testing.assert_array_equal(load_run(run_dir).positions, truth)
