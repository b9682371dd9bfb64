"""Benchmark of the distributed runtime on this machine.

- lockstep: ticks/s, per-tick latency p50/p99 (world publishes tick k → every command
  for tick k received) for n = 9, 25, 50, 100 agent processes, beside the Zenoh
  loopback round trip measured in the same run and the Zenoh floor of a tick: the same
  fan-out/fan-in to n echo processes that do no work (:func:`bench.pong.fan_out`);
  startup time (launch → all agents' tokens seen by the world);
- realtime: the command rate each agent actually held and the p99 data age, n = 9, 50;
- the resident memory (VmRSS) of one agent process;
- at scale (:func:`scale_table`): a 10,000-agent 2D tree in lockstep, 16 agent
  processes (625 agents each, one batch per process per tick): ticks/s, all up after
  launch, the world's CPU per tick, peak memory of the world and of one agent process,
  the bytes of state each hosting process receives per tick and the bytes the world
  writes per tick; then ``analyze`` of that recording (wall time, peak memory);
- ``analyze`` of a 60 s recording of the same swarm (:func:`analyze_table`, the
  recording written by :mod:`bench.synthetic_run`): wall and CPU time, peak memory.

Run: ``python -m bench.runtime [--sizes 9 25 50 100] [--ticks 500] [--pairs 1] [--scale-n 10000]
[--analyze-ticks 6000] [--tables scale analyze ...]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.pong import cpu_seconds, fan_out, pipe_ping_pong, round_trip
from driftswarm.runtime.stats import summarize
from driftswarm.schema.formations import write_grid_tree

ROOT = Path(__file__).resolve().parents[1]


def vm_rss_kib(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def launch(scen: Path, out: Path, mode: str, speed: float = 1.0,
           sample_rss: bool = False, per_process: int = 1, insecure: bool = False
           ) -> tuple[dict, Path, int | None]:
    """Run ``driftswarm run`` on ``scen``; return its meta.json (plus the start-up time
    and, in lockstep, ``cpu_per_tick_s``: CPU seconds per tick of the world and of the
    mean agent process, sampled from /proc while the loop runs; with ``sample_rss``,
    ``world_rss_kib``: the world's peak sampled VmRSS), the run directory and the peak
    resident memory (KiB) of agent 1's process if asked."""
    run_id = f"bench-{mode}-{os.getpid()}-{time.monotonic_ns() % 10**9}"
    rss: list[int] = []
    world_rss: list[int] = []
    first: dict[str, tuple[float, float]] = {}
    last: dict[str, tuple[float, float]] = {}
    launched = time.time()
    proc = subprocess.Popen([sys.executable, "-m", "driftswarm", "run", str(scen), "--mode", mode,
                             "--speed", str(speed), "--out", str(out), "--run-id", run_id,
                             "--no-progress", "--agents-per-process", str(per_process),
                             *(["--insecure"] if insecure else [])],
                            cwd=ROOT, stderr=subprocess.DEVNULL)
    run_dir = out / run_id

    def sampler() -> None:  # a benchmark's observer: polling is fine here
        while proc.poll() is None:
            try:
                meta = json.loads((run_dir / "meta.json").read_text())
                if sample_rss:
                    first_agent = meta["processes"].get("agent/1") \
                        or meta["processes"]["host/0"]
                    val = vm_rss_kib(first_agent["pid"])
                    if val:
                        rss.append(val)
                    val = vm_rss_kib(meta["processes"]["world"]["pid"])
                    if val:
                        world_rss.append(val)
                if "startup_s" in meta and meta.get("exit_reason") == "running":
                    for name, info in meta["processes"].items():
                        c = cpu_seconds(info["pid"])
                        if c is not None:
                            first.setdefault(name, (time.monotonic(), c))
                            last[name] = (time.monotonic(), c)
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.1)

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    proc.wait(timeout=900)
    th.join()
    if proc.returncode != 0:
        raise RuntimeError(f"run failed with {proc.returncode}")
    meta = json.loads((run_dir / "meta.json").read_text())
    meta["all_up_after_launch_s"] = meta.get("all_up_wall", meta["started"] + meta["startup_s"]) \
        - launched
    meta["first_tick_after_launch_s"] = meta["loop_started"] - launched
    if world_rss:
        meta["world_rss_kib"] = max(world_rss)
    lat = meta.get("tick_latency_s")
    if mode == "lockstep" and lat:
        tps = lat["count"] / meta["loop_wall_s"]
        per_tick = {name: (last[name][1] - first[name][1]) / ((last[name][0] - first[name][0])
                                                             * tps)
                    for name in first if last[name][0] - first[name][0] > 0.5}
        agents = [v for k, v in per_tick.items() if k.startswith(("agent/", "host/"))]
        if "world" in per_tick and agents:
            meta["cpu_per_tick_s"] = {"world": per_tick["world"],
                                      "agent_mean": float(np.mean(agents))}
    return meta, run_dir, max(rss) if rss else None


TABLES = ("scale", "scale-realtime", "analyze", "lockstep", "hosted", "realtime", "paper",
          "security")


def main() -> None:
    """Print every table (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[9, 25, 50, 100])
    ap.add_argument("--realtime-sizes", type=int, nargs="+", default=[9, 50])
    ap.add_argument("--ticks", type=int, default=1000)
    ap.add_argument("--pairs", type=int, default=1,
                    help="lockstep: runs (each beside its own floors) per size")
    ap.add_argument("--scale-n", type=int, default=10_000,
                    help="agents of the scale rows (0: skip them)")
    ap.add_argument("--scale-processes", type=int, default=16)
    ap.add_argument("--scale-ticks", type=int, default=300)
    ap.add_argument("--analyze-ticks", type=int, default=6000,
                    help="ticks of the recording the analyze row reads (6000: 60 s)")
    ap.add_argument("--tables", nargs="+", default=list(TABLES), choices=TABLES,
                    help="which tables to run (default: all)")
    args = ap.parse_args()
    if args.pairs < 1:
        ap.error("--pairs must be >= 1")
    want = set(args.tables)
    rtt = round_trip()
    print(f"# driftswarm runtime bench on {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}; {time.strftime('%Y-%m-%d')}")
    print(f"# rerun: python -m bench.runtime --sizes {' '.join(map(str, args.sizes))} "
          f"--ticks {args.ticks} --pairs {args.pairs} --scale-n {args.scale_n} --scale-processes "
          f"{args.scale_processes} --scale-ticks {args.scale_ticks} "
          f"--analyze-ticks {args.analyze_ticks} --tables {' '.join(args.tables)}")
    print(f"# zenoh loopback round trip (2 processes, router <-> client): p50 {rtt['p50'] * 1e3:.3f} ms, "
          f"p99 {rtt['p99'] * 1e3:.3f} ms\n")
    print(f"# waking a process (pipe ping-pong between 2 processes): "
          f"{pipe_ping_pong(True) * 1e6:.1f} us on one core, "
          f"{pipe_ping_pong(False) * 1e6:.1f} us across two cores\n")
    with tempfile.TemporaryDirectory() as d:
        if "scale" in want and args.scale_n:
            scale_table(Path(d), args.scale_n, args.scale_processes, args.scale_ticks)
        if "scale-realtime" in want and args.scale_n:
            scale_realtime(Path(d), args.scale_n, args.scale_processes)
        if "analyze" in want and args.scale_n and args.analyze_ticks:
            analyze_table(Path(d), args.scale_n, args.scale_processes, args.analyze_ticks)
        rss_kib = lockstep_table(Path(d), args.sizes, args.ticks, rtt, args.pairs) \
            if "lockstep" in want else None
        if "hosted" in want:
            hosted_table(Path(d), args.ticks)
        if "realtime" in want:
            realtime_table(Path(d), args.realtime_sizes)
        if "paper" in want:
            paper_realtime(Path(d))
        if "security" in want:
            security_table(Path(d), args.ticks)
    if rss_kib:
        print(f"resident memory of one agent process (VmRSS, peak sampled): "
              f"{rss_kib / 1024:.1f} MiB")


def lockstep_table(d: Path, sizes: list[int], ticks: int, rtt: dict[str, float],
                   pairs: int = 1) -> int | None:
    """Lockstep, one process per agent, beside the echo floor, ``pairs`` times per size
    (a run, then its floors: one row each); then, pair by pair, the run's tick p50 over
    the floor's with the agent's work, and its ticks/s over that floor's rounds/s, with
    their medians, and the run's CPU per tick (the world and every agent process) over
    that floor's (the pinger and every echo process). Returns an agent's RSS (KiB)."""
    print("| lockstep n | all up / first tick after launch, s | ticks/s | tick p50 ms "
          "| tick p99 ms | p50 / RTT | floor p50 ms (n echo processes) | floor / RTT "
          "| CPU us per tick: world, agent (mean); pinger, echo process "
          "| echo + the agent's work: p50 ms, CPU us per tick: pinger, echo (that work "
          "alone, hot) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rss_kib = None
    ratios: dict[int, list[tuple[float, float, float]]] = {}
    for n in [n for n in sizes for _ in range(pairs)]:
        scen = d / f"s{n}.toml"
        write_grid_tree(scen, n, duration=ticks * 0.01)
        meta, _, rss = launch(scen, d, "lockstep", sample_rss=rss_kib is None)
        rss_kib = rss_kib or rss
        lat = meta["tick_latency_s"]
        tps = lat["count"] / meta["loop_wall_s"]
        floor = fan_out(n, count=1000)
        worked = fan_out(n, count=1000, scenario=str(scen))
        hot = _hot_work_s(scen)
        cpu = meta.get("cpu_per_tick_s")
        cpu_txt = (f"{cpu['world'] * 1e6:.0f}, {cpu['agent_mean'] * 1e6:.0f}; "
                   if cpu else "n/a, n/a; ")
        print(f"| {n} | {meta['all_up_after_launch_s']:.2f} / "
              f"{meta['first_tick_after_launch_s']:.2f} | {tps:.0f} | {lat['p50'] * 1e3:.2f} | "
              f"{lat['p99'] * 1e3:.2f} | {lat['p50'] / rtt['p50']:.1f} | "
              f"{floor['p50'] * 1e3:.2f}"
              + (f" ({floor['timeouts']} rounds timed out)" if floor["timeouts"] else "")
              + f" | {floor['p50'] / rtt['p50']:.1f} | "
              f"{cpu_txt}{floor['pinger_cpu'] * 1e6:.0f}, {floor['echo_cpu'] * 1e6:.0f} | "
              f"{worked['p50'] * 1e3:.2f}, {worked['pinger_cpu'] * 1e6:.0f}, "
              f"{worked['echo_cpu'] * 1e6:.0f} ({hot * 1e6:.0f}) |", flush=True)
        run_cpu = cpu["world"] + n * cpu["agent_mean"] if cpu else float("nan")
        ratios.setdefault(n, []).append((lat["p50"] / worked["p50"], tps / worked["rate"],
                                         run_cpu / (worked["pinger_cpu"]
                                                    + n * worked["echo_cpu"])))
    print("\n# the run over its floor (echo + the agent's work), pair by pair: tick p50 / "
          "floor p50; ticks/s / floor rounds/s; CPU per tick, run / floor")
    for n, rs in ratios.items():
        p50s, rates, cpus = zip(*rs, strict=True)
        print(f"# n = {n}: p50 {', '.join(f'{r:.2f}' for r in p50s)} (median "
              f"{np.median(p50s):.2f}); ticks/s {', '.join(f'{r:.2f}' for r in rates)} "
              f"(median {np.median(rates):.2f}); CPU {', '.join(f'{r:.2f}' for r in cpus)} "
              f"(median {np.median(cpus):.2f})")
    return rss_kib


def _hot_work_s(scen: Path, count: int = 2000) -> float:
    """Seconds one agent's work of a tick (:func:`bench.pong.agent_work`) takes in a
    loop in this process: its cost with warm caches, nothing else running."""
    from bench.pong import agent_work

    work = agent_work(str(scen), 1)
    for _ in range(count // 10):
        work()
    t0 = time.perf_counter()
    for _ in range(count):
        work()
    return (time.perf_counter() - t0) / count


def hosted_table(d: Path, ticks: int) -> None:
    """Lockstep with several agents hosted per process."""
    print("\n| lockstep n, agents per process | processes | all up / first tick after "
          "launch, s | ticks/s | tick p50 ms |")
    print("|---|---|---|---|---|")
    for n, k in ((100, 10),):
        scen = d / f"g{n}.toml"
        write_grid_tree(scen, n, duration=ticks * 0.01)
        meta, _, _ = launch(scen, d, "lockstep", per_process=k)
        lat = meta["tick_latency_s"]
        print(f"| {n}, {k} | {n // k + 1} | {meta['all_up_after_launch_s']:.2f} / "
              f"{meta['first_tick_after_launch_s']:.2f} | "
              f"{lat['count'] / meta['loop_wall_s']:.0f} | {lat['p50'] * 1e3:.2f} |",
              flush=True)


def scale_table(d: Path, n: int, processes: int, ticks: int) -> None:
    """Lockstep at scale: n agents of a 2D tree (the grid's comb spanning tree, row
    order) in ``processes`` agent processes, then ``analyze`` of its recording in a
    process of its own (wall time, peak memory). Bytes of state received per process per
    tick are each hosting process's own count (in its info reply at the end)."""
    from driftswarm.runtime.run_data import Samples
    from driftswarm.schema.keys import Keys

    k = -(-n // processes)
    scen = d / f"scale{n}.toml"
    write_grid_tree(scen, n, duration=ticks * 0.01, local=True)
    meta, run_dir, agent_rss = launch(scen, d, "lockstep", sample_rss=True, per_process=k)
    lat = meta["tick_latency_s"]
    tps = lat["count"] / meta["loop_wall_s"]
    hosts = [p for name, p in meta["processes"].items() if name.startswith("host/")]
    per_host = [h["state_bytes_per_tick"] for h in hosts if h.get("state_bytes_per_tick")]
    blocks = [len(h["state_blocks"]) for h in hosts if h.get("state_blocks")]
    whole = sum(len(data) for key, data, _ in Samples(run_dir / "run.mcap")
                if key.startswith(Keys(meta["run_id"]).world_state)) / (lat["count"] + 1)
    mcap = (run_dir / "run.mcap").stat().st_size
    cpu = meta.get("cpu_per_tick_s") or {}
    print("| lockstep n | agent processes | all up / first tick after launch, s | ticks/s "
          "| tick p50 / p99 ms | CPU us per tick: world, agent process (mean) "
          "| peak RSS MiB: world, one agent process | state bytes each host receives "
          "per tick | run.mcap bytes written per tick |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| {n:,} | {-(-n // k)} ({k} agents each) | {meta['all_up_after_launch_s']:.1f} / "
          f"{meta['first_tick_after_launch_s']:.1f} | {tps:.1f} | {lat['p50'] * 1e3:.1f} / "
          f"{lat['p99'] * 1e3:.1f} | {cpu.get('world', float('nan')) * 1e6:.0f}, "
          f"{cpu.get('agent_mean', float('nan')) * 1e6:.0f} | "
          f"{meta.get('world_rss_kib', 0) / 1024:.0f}, {(agent_rss or 0) / 1024:.0f} | "
          f"{np.mean(per_host):,.0f} (mean over {len(per_host)} processes, "
          f"{np.mean(blocks):.1f} of {-(-n // k)} blocks each; the whole state: {whole:,.0f}) | "
          f"{mcap / (lat['count'] + 1):,.0f} |", flush=True)
    cost = analyze_cost(run_dir)
    print(f"\nanalyze of that run ({ticks * 0.01:g} s simulated, {n:,} agents, "
          f"{mcap / 1e6:.1f} MB run.mcap): {cost['wall_s']:.1f} s, peak RSS "
          f"{cost['peak_mib']:.0f} MiB\n", flush=True)


def analyze_cost(run_dir: Path) -> dict[str, float]:
    """``analyze(load_run(run_dir))`` in a Python process of its own: ``wall_s`` (from
    the process's start to its end, as seen from here), ``cpu_s`` (its user + system
    time) and ``peak_mib`` (its peak resident memory, ``ru_maxrss``)."""
    code = ("import sys, resource; "
            "from driftswarm.analysis.analyze import analyze; "
            "from driftswarm.runtime.run_data import load_run; "
            "analyze(load_run(sys.argv[1])); "
            "r = resource.getrusage(resource.RUSAGE_SELF); "
            "print(r.ru_utime + r.ru_stime, r.ru_maxrss)")
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", code, str(run_dir)], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout.split()
    return {"wall_s": time.perf_counter() - t0, "cpu_s": float(out[-2]),
            "peak_mib": int(out[-1]) / 1024}


def analyze_table(d: Path, n: int, processes: int, ticks: int) -> None:
    """``analyze`` of a long hosted lockstep recording: ``ticks`` ticks of n agents in
    ``processes`` hosting processes, written by :func:`bench.synthetic_run.synth_run` (the
    bytes a real run of that length records, without running the swarm), then analysed
    in a process of its own (:func:`analyze_cost`)."""
    from bench.synthetic_run import synth_run

    t0 = time.perf_counter()
    run_dir = synth_run(d / f"synth{n}-{ticks}", n, processes, ticks)
    written = time.perf_counter() - t0
    mcap = (run_dir / "run.mcap").stat().st_size
    cost = analyze_cost(run_dir)
    print("| analyze of a hosted lockstep run | run.mcap | wall s | CPU s | peak RSS MiB |")
    print("|---|---|---|---|---|")
    print(f"| {ticks * 0.01:g} s simulated ({ticks:,} ticks), {n:,} agents in {processes} "
          f"processes | {mcap / 1e6:,.0f} MB (written in {written:.0f} s by "
          f"bench.synthetic_run) | {cost['wall_s']:.1f} | {cost['cpu_s']:.1f} | "
          f"{cost['peak_mib']:,.0f} |")
    print(f"\n# rerun this row: python -m bench.runtime --tables analyze --scale-n {n} "
          f"--scale-processes {processes} --analyze-ticks {ticks}\n", flush=True)


def scale_realtime(d: Path, n: int, processes: int, duration: float = 20.0) -> None:
    """Realtime at scale: the swarm of :func:`scale_table` with agents at 10 Hz and the
    world at 20 Hz (dt = 0.05 s), ``duration`` simulated seconds at speed 1: the rate each
    agent held (its recorded commands over their wall span) and the p99 age of the data
    its commands were computed from."""
    from driftswarm.runtime.run_data import load_run

    k = -(-n // processes)
    scen = d / f"scale-rt{n}.toml"
    write_grid_tree(scen, n, duration=duration, rate=10.0, local=True, dt=0.05)
    meta, run_dir, agent_rss = launch(scen, d, "realtime", sample_rss=True, per_process=k)
    run = load_run(run_dir)
    rates = np.array([(len(log.wall) - 1) / (log.wall[-1] - log.wall[0])
                      for log in run.commands.values() if len(log.wall) > 1])
    age99 = float(np.percentile(np.concatenate([log.age for log in run.commands.values()]),
                                99))
    rt = meta.get("realtime") or {}
    print("\n| realtime n | agent processes | all up after launch, s | agents sending "
          "| held Hz (target 10): min / median | p99 data age ms | world: achieved speed, "
          "late ticks | peak RSS MiB: world, one agent process |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {n:,} | {-(-n // k)} ({k} agents each) | {meta['all_up_after_launch_s']:.1f} | "
          f"{len(rates):,} of {n:,} | {rates.min():.2f} / {np.median(rates):.2f} | "
          f"{age99 * 1e3:.0f} | {rt.get('achieved_speed', float('nan')):.3f}, "
          f"{rt.get('late_ticks', 'n/a')} of {round(duration / 0.05)} | "
          f"{meta.get('world_rss_kib', 0) / 1024:.0f}, {(agent_rss or 0) / 1024:.0f} |",
          flush=True)


def realtime_table(d: Path, sizes: list[int]) -> None:
    """Realtime at 50 Hz: the rate each agent held and the p99 age of its data."""
    from driftswarm.runtime.run_data import load_run

    print("\n| realtime n | speed | target Hz (sim) | held Hz (sim), min / median | "
          "p99 data age ms (sim) |")
    print("|---|---|---|---|---|")
    for n in sizes:
        scen = d / f"r{n}.toml"
        write_grid_tree(scen, n, duration=10.0)
        _, run_dir, _ = launch(scen, d, "realtime", speed=1.0)
        run = load_run(run_dir)
        rates = []
        ages = []
        for log in run.commands.values():
            span = log.wall[-1] - log.wall[0]
            rates.append((len(log.wall) - 1) / span)
            ages.append(log.age)
        age99 = summarize(np.concatenate(ages))["p99"]
        print(f"| {n} | 1 | 50 | {min(rates):.1f} / {summarize(rates)['p50']:.1f} | "
              f"{age99 * 1e3:.1f} |", flush=True)


def paper_realtime(d: Path) -> None:
    """The paper scenario in realtime at --speed 5: its drift error against the target."""
    from driftswarm.analysis.analyze import analyze
    from driftswarm.runtime.run_data import load_run

    _, run_dir, _ = launch(ROOT / "scenarios" / "paper_tree9.toml", d, "realtime", speed=5.0)
    res = analyze(load_run(run_dir))
    print(f"\npaper scenario, realtime --speed 5, 100 s simulated: drift error "
          f"{res.measured.velocity_error:.2e} (target < 2e-2), shape error "
          f"{res.measured.shape_error_relative:.2e} relative")


def security_table(d: Path, ticks: int, pairs: int = 5) -> None:
    """What the default security costs: lockstep n = 9 runs with credentials and the
    router's ACL (``driftswarm run``) and without (``--insecure``), alternating, pair by
    pair, so both see the same load."""
    scen = d / "sec9.toml"
    write_grid_tree(scen, 9, duration=ticks * 0.01)
    print("| lockstep n = 9, pair | secure: tick p50 ms, ticks/s | insecure: tick p50 ms, "
          "ticks/s | p50 secure / insecure |")
    print("|---|---|---|---|")
    ratios = []
    for k in range(pairs):
        row = []
        for insecure in (False, True) if k % 2 == 0 else (True, False):
            meta, _, _ = launch(scen, d, "lockstep", insecure=insecure)
            lat = meta["tick_latency_s"]
            row.append((insecure, lat["p50"], lat["count"] / meta["loop_wall_s"]))
        sec = next(r for r in row if not r[0])
        ins = next(r for r in row if r[0])
        ratios.append(sec[1] / ins[1])
        print(f"| {k + 1} | {sec[1] * 1e3:.3f}, {sec[2]:.0f} | {ins[1] * 1e3:.3f}, "
              f"{ins[2]:.0f} | {ratios[-1]:.2f} |")
    print(f"\nmedian p50 ratio secure / insecure over {pairs} pairs: "
          f"{float(np.median(ratios)):.2f}\n")


if __name__ == "__main__":
    main()
