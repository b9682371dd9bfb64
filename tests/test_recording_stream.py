"""The streaming reader: ``read_mcap`` gives what the mcap library gives, on whole and cut
files; ``load_run`` gives the positions, commands and command summaries a recording
was written from (worked out here from the values written, not by the reader), with
whole states or state blocks, version-1 commands or batches, foreign samples and bad
rows; the command summaries match ``summarize`` per agent; the estimators that work a
block of times at a time give the numbers of the one-go formulas."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader

from driftswarm.analysis.analyze import analyze, command_stats
from driftswarm.runtime.recorder import ORIGIN_FOREIGN, Recorder
from driftswarm.runtime.run_data import LazyCommands, Samples, load_run
from driftswarm.runtime.stats import summarize, summarize_by
from driftswarm.schema.codec import encode
from driftswarm.schema.formations import write_grid_tree
from driftswarm.schema.keys import Keys, host_blocks
from driftswarm.schema.messages import Batch, Command, State
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory import fit

RID = "t-stream"
DT = 0.01


def write_run(d: Path, n: int, ticks: int, per_process: int | None, blocks: bool,
              seed: int = 0) -> dict[str, object]:
    """A run directory of ``write_grid_tree(n)`` with made-up positions and commands (random,
    so that nothing lines up by chance), recorded as the world records: whole states or
    (``blocks``) state blocks, version-1 commands (``per_process`` None) or batches.

    On top: a second state for every 7th tick (the first one stands), a foreign state
    for every 5th tick, and a batch row with a non-finite command every 9th tick (it is
    dropped). Returns what a reader must find: positions (T, n, m), and per agent id
    its commands as (tick, t, u, age, wall) lists in arrival order.
    """
    rng = np.random.default_rng(seed)
    d.mkdir()
    write_grid_tree(d / "scenario.toml", n, duration=ticks * DT)
    scen = load_scenario(d / "scenario.toml")
    ids = list(scen.ids)
    k = per_process or 1
    meta = {"run_id": RID, "mode": "lockstep", "agents_per_process": k, "exit_reason": "completed"}
    (d / "meta.json").write_text(json.dumps(meta))
    keys = Keys(RID)
    parts = host_blocks(ids, k)
    starts = np.cumsum([0, *[len(b) for b in parts]])
    rec = Recorder(d / "run.mcap")
    pos = rng.normal(size=(ticks + 1, n, 2))
    truth: dict[int, list[tuple[int, float, np.ndarray, float, float]]] = {a: [] for a in ids}
    wall = 1.7e9
    for tick in range(ticks + 1):
        t = tick * DT
        wall += 0.01
        if tick % 5 == 0:
            rec.write(keys.world_state, encode(State(RID, tick, t, tuple(ids), pos[tick] + 9)),
                      int(wall * 1e9), origin=ORIGIN_FOREIGN)
        copies = 2 if tick % 7 == 0 else 1
        for c in range(copies):
            p = pos[tick] if c == 0 else pos[tick] + 1.0
            if blocks:
                for b, blk in enumerate(parts):
                    rec.write(keys.world_state_block(b),
                              encode(State(RID, tick, t, blk, p[starts[b]:starts[b + 1]],
                                           tick == ticks)), int(wall * 1e9))
            else:
                rec.write(keys.world_state, encode(State(RID, tick, t, tuple(ids), p,
                                                         tick == ticks)), int(wall * 1e9))
        if tick == ticks:
            break
        u = rng.normal(size=(n, 2)) * 10.0 ** rng.integers(-3, 3, size=(n, 1))
        ages = rng.exponential(0.02, size=n) * (rng.random(n) < 0.5)
        arrive = wall + 0.001 * rng.random()
        if per_process is None:
            for i in rng.permutation(n):  # arrival order is not scenario order
                a = ids[i]
                rec.write(keys.agent_cmd(a), encode(Command(RID, a, tick, t, u[i], ages[i], tick)),
                          int(arrive * 1e9))
                truth[a].append((tick, t, u[i], ages[i], int(arrive * 1e9) / 1e9))
        else:
            for h in rng.permutation(len(parts)):
                sl = slice(starts[h], starts[h + 1])
                bu = u[sl].copy()
                bad = tick % 9 == 0
                if bad:
                    bu[0, 1] = np.nan
                c = len(parts[h])
                rec.write(keys.host_cmd(int(h)), encode(Batch(
                    RID, int(h), t, np.array(parts[h]), np.full(c, tick), np.full(c, t), bu,
                    ages[sl], tick)), int(arrive * 1e9))
                for r, a in enumerate(parts[h]):
                    if not (bad and r == 0):
                        truth[a].append((tick, t, u[sl][r], ages[sl][r], int(arrive * 1e9) / 1e9))
    rec.close({"exit_reason": "completed"})
    return {"positions": pos, "commands": truth, "ids": ids}


def library_records(path: Path) -> tuple[list[tuple[str, bytes, float, str]], bool]:
    """What the mcap library reads of a file, as ``Samples.records`` gives it."""
    out = []
    with open(path, "rb") as f:
        try:
            for _s, ch, msg in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append((ch.topic, msg.data, msg.log_time / 1e9, ch.metadata.get("origin", "")))
        except Exception:
            return out, True
    return out, False


@pytest.mark.parametrize(("per_process", "blocks"), [(None, False), (4, True), (4, False)])
def test_load_run_gives_what_was_written(tmp_path: Path, per_process: int | None,
                                         blocks: bool) -> None:
    truth = write_run(tmp_path / "run", 12, 30, per_process, blocks)
    run = load_run(tmp_path / "run")
    assert isinstance(run.commands, LazyCommands) and not run.commands.loaded
    np.testing.assert_array_equal(run.positions, truth["positions"])
    np.testing.assert_array_equal(run.ticks, np.arange(31))
    np.testing.assert_array_equal(run.t, np.arange(31) * DT)
    assert not run.truncated
    expected = truth["commands"]
    assert isinstance(expected, dict)
    stats = command_stats(run)
    for a, rows in expected.items():
        u = np.array([r[2] for r in rows])
        walls = [r[4] for r in rows]
        assert stats[str(a)] == {
            "count": len(rows),
            "norm": summarize(np.sqrt((u ** 2).sum(axis=1))),
            "age": summarize([r[3] for r in rows]),
            "wall_rate_hz": (len(rows) - 1) / (walls[-1] - walls[0])}
    assert not run.commands.loaded  # analyze needs no command log
    res = analyze(run)
    assert res.commands == stats and not run.commands.loaded
    assert set(run.commands) == set(expected)
    for a, rows in expected.items():
        log = run.commands[a]
        np.testing.assert_array_equal(log.tick, [r[0] for r in rows])
        np.testing.assert_array_equal(log.t, [r[1] for r in rows])
        np.testing.assert_array_equal(log.u, np.array([r[2] for r in rows]))
        np.testing.assert_array_equal(log.age, [r[3] for r in rows])
        np.testing.assert_array_equal(log.wall, [r[4] for r in rows])
    assert run.commands.loaded
    # the summary gathered while reading is what the command logs give
    assert command_stats(replace(run, command_summary=None)) == stats
    foreign = sum(r["count"] for r in run.undecodable.as_list() if r["reason"] == "foreign")
    assert foreign == 7
    dropped = sum(r["count"] for r in run.undecodable.as_list() if r["reason"] == "non-finite")
    assert dropped == (0 if per_process is None else 4 * 3)  # ticks 0, 9, 18, 27; 3 hosts


def test_read_mcap_reads_what_the_mcap_library_reads_whole_and_cut(tmp_path: Path) -> None:
    write_run(tmp_path / "run", 12, 30, 4, True)
    path = tmp_path / "run" / "run.mcap"
    whole = path.read_bytes()
    ours = list(Samples(path).records())
    theirs, cut = library_records(path)
    assert ours == theirs and not cut and len(ours) > 100
    rng = np.random.default_rng(3)
    cuts = sorted({0, 5, 8, 9, 20, 100, len(whole) - 1, len(whole) - 30,
                   *rng.integers(0, len(whole), 40).tolist()})
    for k in cuts:
        part = tmp_path / "cut.mcap"
        part.write_bytes(whole[:k])
        samples = Samples(part)
        got = list(samples.records())
        want, want_cut = library_records(part)
        assert got == want and samples.truncated == want_cut, k


def test_a_cut_recording_loads_its_complete_chunks(tmp_path: Path) -> None:
    truth = write_run(tmp_path / "run", 12, 200, 4, True)
    src = tmp_path / "run"
    whole = (src / "run.mcap").read_bytes()
    for frac in (0.3, 0.6, 0.9):
        d = tmp_path / f"cut{frac}"
        shutil.copytree(src, d)
        (d / "run.mcap").write_bytes(whole[: int(len(whole) * frac)])
        run = load_run(d)
        assert run.truncated and 0 < len(run.t) < 201
        np.testing.assert_array_equal(run.positions, truth["positions"][: len(run.t)])
        # the file grows on (a world still recording): the commands read later are
        # those of the samples load_run read, so they agree with its summary
        (d / "run.mcap").write_bytes(whole)
        stats = command_stats(run)
        assert command_stats(replace(run, command_summary=None)) == stats
        assert sum(s["count"] for s in stats.values()) == sum(len(c.tick) for c in
                                                             run.commands.values())


def test_summarize_by_is_summarize_of_each_group(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    g = rng.integers(0, 40, 20_000)
    g[g == 7] = 8  # an empty group
    cols = [rng.normal(size=len(g)) * 10.0 ** rng.integers(-200, 200, len(g)),
            rng.integers(0, 3, len(g)).astype(float),  # ties
            np.where(rng.random(len(g)) < 0.001, np.inf, rng.exponential(size=len(g)))]
    for piece in (1, 100, 1 << 23):
        out = summarize_by(g, 41, *cols, piece_rows=piece)
        for c, col in enumerate(cols):
            assert out[c] == [summarize(col[g == i]) for i in range(41)]
    assert summarize_by(np.zeros(0, int), 2, np.zeros(0)) == [[{"count": 0}, {"count": 0}]]


def test_blockwise_estimators_equal_the_one_go_formulas(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(6)
    p = rng.normal(size=(57, 30, 2)) * 10.0 ** rng.integers(-5, 5, size=(57, 1, 1))
    t = np.cumsum(rng.uniform(0.005, 0.02, 57))
    tails, heads = rng.integers(0, 30, 40), rng.integers(0, 30, 40)
    zt, vt = rng.normal(size=(40, 2)), rng.normal(size=2)
    z = p[:, tails] - p[:, heads]
    shape = np.linalg.norm((z - zt[None]).reshape(57, -1), axis=1)
    pdot = np.diff(p, axis=0) / np.diff(t)[:, None, None]
    vel = np.linalg.norm((pdot - vt).reshape(56, -1), axis=1)
    for block in (1, 8 * 2 * 40 * 5, 1 << 26):  # one time per block, five, all
        monkeypatch.setattr(fit, "BLOCK_BYTES", block)
        np.testing.assert_array_equal(fit.edge_vectors(p, tails, heads), z)
        np.testing.assert_array_equal(fit.mean_edge_vectors(p, tails, heads), z.mean(axis=0))
        np.testing.assert_array_equal(fit.shape_error(p, tails, heads, zt), shape)
        np.testing.assert_array_equal(fit.velocity_error(t, p, vt), vel)


def test_the_synthetic_recording_reads_as_a_hosted_lockstep_run(tmp_path: Path) -> None:
    from bench.synthetic_run import synth_run

    run = load_run(synth_run(tmp_path / "synth", n=40, processes=4, ticks=20))
    assert run.meta["agents_per_process"] == 10 and not run.truncated
    assert len(run.t) == 21 and run.messages == 21 * 4 + 20 * 4 + 3
    assert {s.count for s in (run.command_summary or {}).values()} == {20}
    assert len(run.command_summary or {}) == 40
    # lockstep Euler of the commands recorded: p(k+1) = p(k) + dt u(k)
    np.testing.assert_allclose(run.positions[1:], run.positions[:-1] + DT * run.u[:-1],
                               rtol=0, atol=1e-12)
    assert [e.kind for e in run.events] == ["joined"]


def test_a_record_claiming_more_than_the_file_is_a_cut_not_an_allocation(tmp_path: Path) -> None:
    import struct

    write_run(tmp_path / "run", 4, 5, None, False)
    whole = (tmp_path / "run" / "run.mcap").read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(whole[:8] + struct.pack("<BQ", 0x06, 1 << 44) + whole[17:])
    samples = Samples(bad)
    assert list(samples.records()) == [] and samples.truncated
