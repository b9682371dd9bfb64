"""Bad input is refused with one line: absurd fault values (limits from the fault-kind
registry), an unknown agent for ``inject``, a bad ``--zenoh-config``, a run directory
in use; ``analyze`` reports non-finite data and runs that were cut short."""

from __future__ import annotations

import json
import os
import re
import time
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from driftswarm.cli.analysis import analyze as analyze_main
from driftswarm.deploy import inject
from driftswarm.deploy.launch_plan import free_port
from driftswarm.runtime.bus import ATTEMPT_S, PROGRESS_S
from driftswarm.runtime.recorder import Recorder
from driftswarm.runtime.run_dir import RunDirBusy, lock_run_dir, run_dir_locked
from driftswarm.schema.codec import encode
from driftswarm.schema.fault_kinds import (
    DELAY_MAX_S,
    NOISE_STD_MAX,
    SCALE_MAX,
    VALUE_MAX,
    parse_fault,
)
from driftswarm.schema.keys import Keys
from driftswarm.schema.messages import State
from driftswarm.schema.scenario import ScenarioError, load_scenario
from tests.procs import ROOT, run_cli

TWO = ROOT / "scenarios" / "two_agent_scale.toml"


@pytest.mark.parametrize(("fields", "limit"), [
    ({"kind": "scale", "value": 1e308}, SCALE_MAX),
    ({"kind": "noise", "std": 1e308}, NOISE_STD_MAX),
    ({"kind": "rogue", "mode": "constant", "value": [1e300, 0.0]}, VALUE_MAX),
    ({"kind": "bias", "value": [0.0, -1e300]}, VALUE_MAX),
    ({"kind": "delay", "value": 1e12}, DELAY_MAX_S),
])
def test_absurd_fault_values_are_refused_naming_the_limit(fields: dict[str, object],
                                                          limit: float) -> None:
    scen = load_scenario(TWO)
    agent = scen.ids[0]
    with pytest.raises(ScenarioError, match=re.escape(f"{limit:g},")):
        parse_fault({"agent": agent, "at": 0.0, **fields}, scen)
    # a sensible value of the same kind is fine
    sane = {k: (0.5 if isinstance(v, float) else [0.5, 0.0] if isinstance(v, list) else v)
            for k, v in fields.items()}
    parse_fault({"agent": agent, "at": 0.0, **sane}, scen)


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    d = tmp_path / "run"
    d.mkdir()
    (d / "scenario.toml").write_text(TWO.read_text())
    # endpoints where nothing listens: a request that were sent would wait for its timeout
    (d / "meta.json").write_text(json.dumps({"run_id": "t-inject",
                                             "endpoints": ["tcp/127.0.0.1:9"]}))
    return d


def test_inject_refuses_an_unknown_agent_at_once(run_dir: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    t0 = time.monotonic()
    code = inject.main([str(run_dir), "--agent", "999", "--kind", "freeze", "--timeout", "5"])
    assert code == 2 and time.monotonic() - t0 < 2.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no such agent 999" in err[0]


def test_inject_into_an_ended_run_is_refused_at_once(run_dir: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    os.close(lock_run_dir(run_dir))  # a world held it and is gone
    t0 = time.monotonic()
    code = inject.main([str(run_dir), "--agent", "1", "--kind", "freeze", "--timeout", "5"])
    assert code == 2 and time.monotonic() - t0 < 2.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "has ended" in err[0] and "t-inject" in err[0]


@pytest.mark.slow
def test_inject_with_credentials_a_router_refuses_stops_waiting(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A router that is up and refuses the session ends inject's wait after one attempt
    (:data:`~driftswarm.runtime.bus.ATTEMPT_S`, 10 s), not after the whole
    --connect-timeout (60 s here)."""
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    users = tmp_path / "users.txt"
    users.write_text("tool:right\n")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([ep]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/auth/usrpwd", json.dumps(
        {"user": "router", "password": "r", "dictionary_file": str(users)}))
    wrong = tmp_path / "tool.json5"
    wrong.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [ep]},
                                 "scouting": {"multicast": {"enabled": False}},
                                 "transport": {"auth": {"usrpwd": {"user": "tool",
                                                                   "password": "wrong"}}}}))
    with zenoh.open(conf):
        t0 = time.monotonic()
        with pytest.raises(SystemExit) as ended:
            inject.main(["--run-id", "t-refused", "--agent", "1", "--kind", "freeze",
                         "--zenoh-config", str(wrong), "--connect-timeout", "60"])
        took = time.monotonic() - t0
    assert ended.value.code == 3 and took < ATTEMPT_S + 5.0, took
    *waiting, err = capsys.readouterr().err.strip().splitlines()
    # an attempt lasts as long as a router waits for a handshake (ATTEMPT_S), and says so
    assert len(waiting) <= ATTEMPT_S / PROGRESS_S, waiting
    assert all("waiting for the zenoh network" in ln for ln in waiting), waiting
    assert f"the router at {ep} is up but did not admit" in err and str(wrong) in err, err


def test_inject_refuses_an_absurd_value_before_sending(run_dir: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    agent = load_scenario(TWO).ids[0]
    code = inject.main([str(run_dir), "--agent", str(agent), "--kind", "scale",
                        "--value", "1e308"])
    assert code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"at most {SCALE_MAX:g}" in err[0]


def _huge_run(d: Path, meta: dict[str, object]) -> Path:
    """A recorded run whose positions blow up to ~1e300 and one state that is garbage."""
    scen = load_scenario(TWO)
    d.mkdir()
    (d / "scenario.toml").write_text(TWO.read_text())
    (d / "meta.json").write_text(json.dumps({"run_id": "t-nf", **meta}))
    rec = Recorder(d / "run.mcap")
    key = Keys("t-nf").world_state
    for k in range(40):
        p = np.full((scen.n, scen.dim), float(k))
        if k > 20:
            p = np.full((scen.n, scen.dim), 1e300 * (k + 1) ** 3 * (-1) ** k)
        payload = b"\x90" if k == 30 else encode(State("t-nf", k, k * scen.run.dt,
                                                        tuple(scen.ids), p, k == 39))
        rec.write(key, payload)
    rec.close({})
    return d


def test_analyze_reports_non_finite_data_and_a_cut_short_run(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = _huge_run(tmp_path / "huge", {"exit_reason": "running", "ended": None})
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warnings either
        assert analyze_main([str(d), "--json"]) == 0
        out = capsys.readouterr().out

        def no_constants(name: str) -> None:
            raise AssertionError(f"not strict JSON: {name}")

        js = json.loads(out, parse_constant=no_constants)
        assert js["cut_short"] is True
        assert "velocity_error" in js["nonfinite"] and js["velocity_error"] is None
        assert any(x.startswith("states-dropped:") for x in js["nonfinite"])
        assert analyze_main([str(d)]) == 0
    text = capsys.readouterr().out
    assert "cut short" in text and "non-finite data" in text


def test_a_completed_run_is_not_cut_short() -> None:
    from driftswarm.analysis.analyze import cut_short

    assert cut_short({}) and cut_short({"exit_reason": "running", "ended": None})
    assert not cut_short({"exit_reason": "completed", "ended": 1.0})
    assert not cut_short({"exit_reason": "signal", "ended": 1.0})


def test_a_locked_run_directory_is_refused(tmp_path: Path, run_id: str) -> None:
    out = tmp_path / "runs"
    fd = lock_run_dir(out / run_id)  # as a running world holds it
    try:
        with pytest.raises(RunDirBusy):
            lock_run_dir(out / run_id)
        assert run_dir_locked(out / run_id)
        for args in (["run", str(TWO), "--run-id", run_id, "--out", str(out)],
                     ["world", "--scenario", str(TWO), "--run-id", run_id,
                      "--out", str(out / run_id), "--listen", "tcp/127.0.0.1:9"]):
            res = run_cli(args, run_id, timeout=60)
            assert res.returncode == 2, res.stderr
            lines = res.stderr.strip().splitlines()
            assert len(lines) == 1 and "in use by a running world" in lines[0], lines
        assert not (out / run_id / "run.mcap").exists()
    finally:
        os.close(fd)
    assert not run_dir_locked(out / run_id)


@pytest.mark.parametrize("text", [None, "{mode: 12, ", "{nonsense_key: 1}"])
def test_a_bad_zenoh_config_is_one_line_before_anything_starts(
        tmp_path: Path, run_id: str, text: str | None) -> None:
    conf = tmp_path / "z.json5"
    if text is not None:
        conf.write_text(text)
    for args in (["run", str(TWO), "--run-id", run_id, "--out", str(tmp_path),
                  "--zenoh-config", str(conf)],
                 ["agent", "--scenario", str(TWO), "--id", "1", "--run-id", run_id,
                  "--zenoh-config", str(conf)]):
        res = run_cli(args, run_id, timeout=60)
        assert res.returncode == 2, res.stderr
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and "--zenoh-config" in lines[0], lines
        assert "Traceback" not in res.stderr
    assert not (tmp_path / run_id).exists()


@pytest.mark.multiprocess
def test_connect_to_nothing_waits_bounded_and_says_so(tmp_path: Path, run_id: str) -> None:
    port = free_port()  # nothing listens there
    t0 = time.monotonic()
    res = run_cli(["run", str(TWO), "--run-id", run_id, "--out", str(tmp_path),
                   "--connect", f"tcp/127.0.0.1:{port}", "--connect-timeout", "6",
                   "--insecure"], run_id,
                  timeout=60)
    assert time.monotonic() - t0 < 30
    assert res.returncode == 3, res.stderr
    lines = res.stderr.strip().splitlines()
    assert any("waiting for the zenoh network" in ln for ln in lines), lines
    assert "cannot join the zenoh network" in lines[-1] and "within 6 s" in lines[-1]
    assert "Traceback" not in res.stderr and "analyze" not in res.stderr
    assert not (tmp_path / run_id).exists()


def test_a_run_directory_another_launcher_writes_credentials_to_is_refused(
        tmp_path: Path, run_id: str) -> None:
    """The launcher that wrote a run directory's credentials holds it for the whole run:
    a second ``driftswarm run`` with the same --run-id and --out refuses, before it
    replaces credentials the first run's processes read."""
    import fcntl

    from driftswarm.deploy.launch import LAUNCH_LOCK

    run_dir = tmp_path / run_id
    (run_dir / "secrets").mkdir(parents=True)
    (run_dir / "secrets" / "tool.json5").write_text("{}")
    fd = os.open(run_dir / LAUNCH_LOCK, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a running launcher holds it
        res = run_cli(["run", str(TWO), "--run-id", run_id, "--out", str(tmp_path)], run_id,
                      timeout=60)
    finally:
        os.close(fd)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "in use by another driftswarm run" in lines[0], lines
    assert (run_dir / "secrets" / "tool.json5").read_text() == "{}"  # left as it was
    assert not (run_dir / "run.mcap").exists()


def test_inject_finds_a_run_by_its_id_under_runs(run_dir: Path, tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "runs").mkdir()
    run_dir.rename(tmp_path / "runs" / "t-inject")
    monkeypatch.chdir(tmp_path)
    code = inject.main(["t-inject", "--agent", "999", "--kind", "freeze"])
    assert code == 2 and "no such agent 999 in run runs/t-inject" in capsys.readouterr().err


@pytest.fixture
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A 600 KiB tmpfs (root only): room for the run's small files, not its recording."""
    import subprocess

    mnt = tmp_path / "disk"
    mnt.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(mnt)],
                         capture_output=True, text=True, timeout=10)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True, timeout=10)


@pytest.mark.multiprocess
def test_a_full_disk_ends_the_run_cleanly_with_recording_error(tiny_disk: Path,
                                                              run_id: str) -> None:
    """The recording fills the disk: the recorder says so, the run goes on to its end,
    the world exits 5 without a traceback, and meta.json is final (not ``running``) with
    ``recording_error``; analyze still reads what was recorded and says it is cut."""
    res = run_cli(["run", str(ROOT / "scenarios" / "paper_tree9.toml"), "--duration", "30",
                   "--run-id", run_id, "--out", str(tiny_disk), "--agents-per-process", "9"],
                  run_id, timeout=180)
    assert res.returncode == 5, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    assert "No space left on device" in res.stderr
    meta = json.loads((tiny_disk / run_id / "meta.json").read_text())
    assert meta["exit_reason"] == "completed" and meta["final_time"] == pytest.approx(30.0)
    assert "No space left on device" in meta["recording_error"]
    out = run_cli(["analyze", str(tiny_disk / run_id)], run_id, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "TRUNCATED" in out.stdout
