"""The command line's manners: closed pipes, --version, checked overrides, --strict,
plain help that describes every option, one log format, bounded scenario files, and
what a directory that is not a run gets."""

from __future__ import annotations

import argparse
import importlib.metadata
import logging
import os
import re
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from driftswarm.cli.main import COMMANDS, entry_point, usage
from driftswarm.runtime.run_summary import summarize_run
from driftswarm.schema.scenario import (
    MAX_SCENARIO_BYTES,
    ScenarioError,
    load_scenario,
    override_run,
    parse_scenario,
)
from tests.procs import ROOT, fresh_run_id, run_cli

DRIFTSWARM = str(Path(sys.executable).parent / "driftswarm")
SQUARE = str(ROOT / "scenarios" / "square_maneuver.toml")


def cli(*args: str, timeout: float = 60, **kw: Any) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, CI="1")
    return subprocess.run([DRIFTSWARM, *args], capture_output=True, text=True,
                          timeout=timeout, env=env, **kw)


def main_of(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """``driftswarm ARGS`` in this process: (exit code, stdout, stderr)."""
    from driftswarm.cli.main import main

    try:
        code = main(list(args))
    except SystemExit as exc:
        code = int(exc.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err


# --- pipes and --version ------------------------------------------------------------------

@pytest.mark.parametrize("argv", [["--help"],
                                  pytest.param(["new", "tree", "3000"], marks=pytest.mark.slow)])
def test_a_reader_that_leaves_early_gets_no_traceback(argv: list[str]) -> None:
    """``driftswarm ... | head -1``: the first line, then a quiet end (no BrokenPipeError);
    ``new tree 3000`` writes ~400 kB, far beyond a pipe's buffer, so the write fails."""
    res = subprocess.run(["sh", "-c", 'set -e; "$0" "$@" | head -1', DRIFTSWARM, *argv],
                         capture_output=True, text=True, timeout=60, env=dict(os.environ, CI="1"))
    assert res.returncode == 0  # head's
    assert len(res.stdout.splitlines()) == 1 and res.stdout.strip()
    assert "Traceback" not in res.stderr and "BrokenPipe" not in res.stderr, res.stderr


@pytest.mark.parametrize("argv", [["new", "path", "3"],
                                  *(pytest.param(a, marks=pytest.mark.slow)
                                    for a in (["--help"], ["predict", SQUARE], ["run", "--help"]))])
def test_a_closed_pipe_exits_141_quietly(argv: list[str]) -> None:
    """stdout a pipe whose reader has already gone: every write fails (EPIPE); the
    command ends with 141 (128 + SIGPIPE) and says nothing."""
    r, w = os.pipe()
    os.close(r)
    try:
        res = subprocess.run([DRIFTSWARM, *argv], stdout=w, stderr=subprocess.PIPE, text=True,
                             timeout=60, env=dict(os.environ, CI="1"))
    finally:
        os.close(w)
    # argparse drops a help text that fails to write whole (it catches the OSError
    # itself), so that case may end 0; never with a traceback or a word on stderr
    assert res.returncode == 141 or (argv[-1] == "--help" and res.returncode == 0)
    assert res.stderr == "", res.stderr


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = main_of(capsys, "--version")
    assert code == 0
    assert out.strip() == f"driftswarm {importlib.metadata.version('driftswarm')}"


# --- overrides: the TOML's rules ----------------------------------------------------------

@pytest.mark.parametrize("argv", [["run", SQUARE, "--duration", "-5"],
                                  ["run", SQUARE, "--duration", "nan"],
                                  ["world", "--scenario", SQUARE, "--duration", "0"],
                                  ["world", "--scenario", SQUARE, "--max-speed", "-1"]])
def test_a_bad_override_exits_2_with_one_line(argv: list[str],
                                              capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = main_of(capsys, *argv)
    assert code == 2
    assert err.count("\n") == 1 and "Traceback" not in err, err
    option = argv[-2]
    assert option in err and f"run.{option[2:].replace('-', '_')}" in err


def test_an_override_is_refused_by_the_same_rule_as_the_file() -> None:
    base = load_scenario(SQUARE)
    with pytest.raises(ScenarioError) as from_cli:
        override_run(base, duration=-5.0)
    import tomllib

    import rtoml

    doc = tomllib.loads(base.source)
    doc.setdefault("run", {})["duration"] = -5.0
    with pytest.raises(ScenarioError) as from_file:
        parse_scenario(rtoml.dumps(doc), "f.toml")
    assert from_cli.value.field == from_file.value.field == "run.duration"
    assert from_cli.value.message == from_file.value.message
    assert from_cli.value.path == "--duration -5.0"
    # cross-field rules too: dt must not exceed the duration
    with pytest.raises(ScenarioError, match=r"run\.dt"):
        override_run(base, duration=base.run.dt / 2)
    assert override_run(base, duration=3.0).run.duration == 3.0
    assert override_run(base) is base


# --- the end-of-run summary and --strict ----------------------------------------------------

def test_summary_states_the_speed_and_lists_warnings() -> None:
    rt = {"mode": "realtime", "loop_wall_s": 4.0, "final_time": 2.0, "exit_reason": "completed",
          "realtime": {"speed": 5.0, "achieved_speed": 0.5, "late_ticks": 190},
          "missing_commands": 0}
    s = summarize_run(rt)
    assert s.speed.startswith("speed held: 0.5x of the 5x asked")
    assert s.warnings == ("realtime speed missed: 0.5x of the 5x asked",)
    held = summarize_run({**rt, "realtime": {"speed": 0.5, "achieved_speed": 0.499},
                          "missing_commands": 7})  # realtime: the first ticks have none
    assert held.warnings == ()
    silent = summarize_run({**rt, "realtime": {"speed": 0.5, "achieved_speed": 0.5},
                            "command_timeout": 2.0,
                            "events": [{"kind": "lost", "agent": 3}, {"kind": "found",
                                                                      "agent": 3}]})
    assert silent.warnings == ("agents went silent during the run (no command for 2.0 s): 3",)
    lock = summarize_run({"mode": "lockstep", "loop_wall_s": 2.0, "final_time": 5.0,
                          "exit_reason": "completed", "missing_commands": 3,
                          "missing_command_policy": "hold", "malformed": {"total": 2}})
    assert lock.speed.startswith("speed held: 2.5x (lockstep")
    assert lock.warnings == ("3 missing commands (policy 'hold')", "2 malformed messages dropped")


@pytest.mark.multiprocess
def test_strict_realtime_run_that_missed_its_speed_exits_1(tmp_path: Path) -> None:
    """Asking a 4-agent realtime run for 10,000x (the world cannot step that fast): the
    summary says the speed held and the warning; --strict makes it exit 1."""
    rid = fresh_run_id("strict")
    res = run_cli(["run", SQUARE, "--run-id", rid, "--out", str(tmp_path), "--duration", "1",
                   "--mode", "realtime", "--speed", "10000", "--no-progress", "--strict"],
                  rid, timeout=180)
    assert res.returncode == 1, res.stderr[-2000:]
    assert re.search(r"speed held: [0-9.e+-]+x of the 10000x asked", res.stderr), res.stderr
    assert "warning: realtime speed missed" in res.stderr
    assert "--strict: exit 1" in res.stderr


# --- help ----------------------------------------------------------------------------------

def _parser_of(name: str, monkeypatch: pytest.MonkeyPatch) -> argparse.ArgumentParser:
    """The parser a command builds (its parse_args is stopped before it runs)."""
    seen: list[argparse.ArgumentParser] = []

    def capture(self: argparse.ArgumentParser, *a: Any, **k: Any) -> Any:
        seen.append(self)
        raise SystemExit(0)

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", capture)
    with pytest.raises(SystemExit):
        entry_point(name)(["x"])
    return seen[0]


MARKUP = re.compile(r"``|:(func|mod|class|meth|data|attr):`")


@pytest.mark.parametrize("name", list(COMMANDS))
def test_help_is_plain_text_and_describes_every_option(name: str,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    ap = _parser_of(name, monkeypatch)
    text = ap.format_help()
    assert not MARKUP.search(text), text
    undescribed = [a.option_strings or a.dest for a in ap._actions if not a.help]
    assert undescribed == [], f"{name}: options without help: {undescribed}"
    assert (ap.description or "").rstrip().endswith((".", ")")) or len(ap.description or "") < 80


def test_help_shows_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    text = " ".join(_parser_of("run", monkeypatch).format_help().split())
    assert "(default: lockstep)" in text
    assert "wall second (default: 1.0)" in text  # --speed


def test_top_level_help_lists_every_command_and_foxglove() -> None:
    text = usage()
    for name in COMMANDS:
        assert f"  {name} " in text
    assert "foxglove" in text and "--version" in text and "-q" in text


def test_export_description_is_whole(monkeypatch: pytest.MonkeyPatch) -> None:
    desc = _parser_of("export", monkeypatch).description or ""
    assert desc.endswith(".") and "foxglove" in desc and "parquet" in desc


# --- logging --------------------------------------------------------------------------------

def test_one_log_format_and_quiet(monkeypatch: pytest.MonkeyPatch,
                                  capsys: pytest.CaptureFixture[str]) -> None:
    from driftswarm.runtime import proc

    fmt = proc._Formatter()
    rec = logging.LogRecord("world[r]", logging.WARNING, "", 0, "late %d", (3,), None)
    assert fmt.format(rec) == "driftswarm world[r]: warning: late 3"
    rec = logging.LogRecord("agent[2]", logging.INFO, "", 0, "up", (), None)
    assert fmt.format(rec) == "driftswarm agent[2]: up"
    monkeypatch.setenv(proc.LOG_LEVEL_ENV, "WARNING")
    assert proc.log_level() == logging.WARNING
    proc.say("driftswarm export: writing ...")  # a progress line: left out under -q
    assert capsys.readouterr().err == ""
    monkeypatch.setenv(proc.LOG_LEVEL_ENV, "DEBUG")
    assert proc.log_level() == logging.DEBUG
    proc.say("driftswarm export: writing ...")
    assert capsys.readouterr().err == "driftswarm export: writing ...\n"


def test_quiet_flag_reaches_the_processes_a_command_starts() -> None:
    code = "import os; print(os.environ.get('DRIFTSWARM_LOG_LEVEL'))"
    from driftswarm.cli.main import _global_options

    saved = os.environ.pop("DRIFTSWARM_LOG_LEVEL", None)
    try:
        rest, done = _global_options(["-q", "run", "x"])
        assert rest == ["run", "x"] and done is None
        child = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                               timeout=30)
        assert child.stdout.strip() == "WARNING"
    finally:
        os.environ.pop("DRIFTSWARM_LOG_LEVEL", None)
        if saved is not None:
            os.environ["DRIFTSWARM_LOG_LEVEL"] = saved


@pytest.mark.multiprocess
def test_a_quiet_run_says_only_its_summary(tmp_path: Path) -> None:
    """``driftswarm -q run``: no start, progress or end lines from the launcher, the world
    or the agents; the speed summary (the run's result) stays."""
    rid = fresh_run_id("quiet")
    res = run_cli(["-q", "run", str(ROOT / "scenarios" / "two_agent_scale.toml"), "--run-id",
                   rid, "--out", str(tmp_path), "--duration", "2"], rid, 120)
    assert res.returncode == 0, res.stderr
    lines = [x for x in res.stderr.splitlines() if x.strip()]
    assert not [x for x in lines if "ended (exit" in x or "recording to" in x
                or "agents up" in x], lines
    assert any(x.startswith("driftswarm run: ") for x in lines), lines
    loud = run_cli(["run", str(ROOT / "scenarios" / "two_agent_scale.toml"), "--run-id",
                    rid + "-v", "--out", str(tmp_path), "--duration", "2"], rid + "-v", 120)
    assert "recording to" in loud.stderr and "ended (exit 0)" in loud.stderr


# --- scenario files: size bound --------------------------------------------------------------

def test_a_huge_scenario_file_is_refused_before_it_is_read(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    big = tmp_path / "big.toml"
    with big.open("wb") as fh:
        fh.truncate(1 << 30)  # 1 GiB, sparse: no disk used
    tracemalloc.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(ScenarioError, match="larger than 256 MiB") as err:
            load_scenario(big)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.monotonic() - t0 < 5.0
    assert peak < 16 * 2**20, peak  # nothing like the file was read
    assert err.value.path == str(big) and MAX_SCENARIO_BYTES == 256 * 2**20
    code, _, err = main_of(capsys, "predict", str(big))
    assert code == 2 and err.count("\n") == 1 and "larger than 256 MiB" in err


def test_a_binary_scenario_file_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"name = \"x\"\n\xff\xfe\n")
    with pytest.raises(ScenarioError, match="not UTF-8"):
        load_scenario(bad)


# --- not a run directory -----------------------------------------------------------------------

@pytest.mark.parametrize("command", ["analyze", "report", "export", "view"])
def test_a_directory_that_is_not_a_run(command: str, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "scenario.toml").write_text("not a run")
    extra = {"export": ["--to", "csv"], "view": ["--rrd", str(tmp_path / "x.rrd")]}
    code, _, err = main_of(capsys, command, str(tmp_path), *extra.get(command, []))
    assert code == 2
    assert err.count("\n") == 1, err
    assert "not a run directory (no meta.json / run.mcap)" in err


# --- driftswarm new ----------------------------------------------------------------------------

NEW_CASES = [
    ["tree", "9"],
    ["tree", "12", "--attach", "comb", "--sensors", "--maneuver", "1,0", "--kappa", "0.1"],
    ["grid", "3", "4", "--sensors", "--seed", "3"],
    ["path", "5", "--maneuver", "0,0.5", "--duration", "20"],
    ["cycle", "6", "--sensors", "--fault", 'agent=2 kind="scale" at=5 value=0.9'],
    ["graph", "8", "4", "--sensors", "--fault", 'agent=1 kind="crash" at=3', "--dt", "0.02"],
]


@pytest.mark.parametrize("argv", NEW_CASES, ids=lambda a: "-".join(a[:2]))
def test_new_writes_a_scenario_that_loads_and_predicts(argv: list[str], tmp_path: Path) -> None:
    import driftswarm
    from driftswarm.cli.new import main

    out = tmp_path / "s.toml"
    assert main([*argv, "-o", str(out)]) == 0
    scen = driftswarm.load_scenario(out)
    pred = driftswarm.predict(scen)
    sizes = [int(a) for a in argv[1:3] if a.isdigit()]
    n = sizes[0] * sizes[1] if argv[0] == "grid" else sizes[0]
    assert scen.n == n and pred.n == n
    edges = {"tree": n - 1, "path": n - 1, "cycle": n,
             "grid": 2 * n - sizes[0] - sizes[-1]}.get(argv[0], n - 1 + (sizes[-1]))
    assert len(scen.edges) == edges
    assert (scen.maneuver is not None) == ("--maneuver" in argv)
    assert len(scen.faults) == argv.count("--fault")
    if "--sensors" in argv:
        scales = np.array([a.scale for a in scen.agents])
        assert np.all(np.abs(scales - 1.0) <= 0.05) and np.ptp(scales) > 0


def test_new_refuses_what_the_scenario_would(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    code, _, err = main_of(capsys, "new", "path", "3", "--fault", 'agent=9 kind="crash" at=1')
    assert code == 2 and err.count("\n") == 1, err
    assert "faults[0].agent" in err
    code, _, err = main_of(capsys, "new", "grid", "3")
    assert code == 2 and "ROWS COLS" in err
    out = tmp_path / "s.toml"
    out.write_text("keep")
    code, _, err = main_of(capsys, "new", "tree", "3", "-o", str(out))
    assert code == 2 and out.read_text() == "keep"
