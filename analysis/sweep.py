"""``driftswarm sweep SCENARIO``: how robust a formation is to sensors drawn at random.

Each draw replaces every agent's sensor (scale uniform in ``[1 − S, 1 + S]``, misalignment
uniform in ``[−R, R]`` radians, about a random axis in 3D) and the theory engine says,
for all draws at once (:mod:`driftswarm.theory.robustness`), whether the formation is stable,
how fast it drifts and how far its shape is distorted (and, with a maneuver, its
κ_critical). The summary gives ``P(unstable)`` with its 95 % Wilson interval and the
p05/p50/p95 of the drift speed and shape error over the stable draws. ``--map`` does the
same over a grid of (S, R) and draws the two heat maps; ``--check K`` runs K of the
draws as real distributed lockstep runs and puts the measured drift beside the
predicted one.

The draws are evaluated in units (:func:`unit_size`, fixed by the model alone), in this
process until the units left would take :data:`PARALLEL_MIN_SECONDS` here and a core
was left idle meanwhile (:data:`IDLE_MIN_CORES`), then by ``--workers`` processes
(default: the cores this process may run on), each with single-threaded BLAS; the draws
are made in this process from the seed, and the units' results are put back in order,
so the same seed gives the same results whatever the number of workers (``--workers 1``
evaluates them all in this process).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import multiprocessing
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.schema.scenario import Scenario, ScenarioError, load_scenario, scenario_to_toml
from driftswarm.schema.scenario import with_sensors as scenario_with_sensors
from driftswarm.theory.model import build_model, check_scenario
from driftswarm.theory.robustness import (
    KAPPA_CRITICAL_BASIS,
    BatchModel,
    DrawResults,
    Draws,
    draw_sensors,
    quantiles,
    wilson_interval,
)

BATCH = 2000
"""Most draws in one unit of work (bounded memory: B·(n·m)² floats)."""

UNIT_ENTRIES = 2_500_000
"""A unit of work holds at most this many matrix entries over its draws (B·(n·r)², r rows
per agent): 250 draws of a 100-agent tree in complex form, so that a few hundred ms of
work go to a worker at a time (and the progress bar moves that often), 2,000 (the cap,
:data:`BATCH`) of the paper's tree."""

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class SweepSummary:
    """The statistics of one set of draws (``driftswarm sweep --json``).

    Attributes
    ----------
    draws : int
    scale_spread, rotation_spread : float
        S and R (R in radians).
    seed : int
    unstable : int
        Draws with a non-zero eigenvalue of ``Re λ ≤ 0``.
    speed, shape_error : dict or None
        p05/p50/p95 over the stable draws (units / s; units).
    kappa : float or None
        The scenario's κ (with a maneuver).
    kappa_exceeds_critical : float or None
        Fraction of draws whose κ_critical is below the scenario's |κ|.
    kappa_critical : dict or None
        p05/p50/p95 of κ_critical over the draws where it is finite.
    draws_per_s : float
        Wall-clock throughput of the evaluation.
    workers : int
        Processes that evaluated the draws (1: this one; workers are started only where
        the work is long enough to gain from them, :data:`PARALLEL_MIN_SECONDS`).
    draws_per_cpu_s : float
        Draws per CPU second of the evaluation: the workers' CPU time in their units plus
        this process's over the evaluation (dispatch, progress; all of it with one
        worker).
    check : list of dict
        ``--check``: per distributed run, the predicted and the measured drift.
    """

    draws: int
    scale_spread: float
    rotation_spread: float
    seed: int
    unstable: int
    speed: dict[str, float] | None
    shape_error: dict[str, float] | None
    kappa: float | None
    kappa_exceeds_critical: float | None
    kappa_critical: dict[str, float] | None
    draws_per_s: float
    workers: int = 1
    draws_per_cpu_s: float = math.nan
    check: list[dict[str, Any]] = field(default_factory=list)

    @property
    def p_unstable(self) -> float:
        """Fraction of unstable draws."""
        return self.unstable / self.draws if self.draws else 0.0

    def to_json(self) -> dict[str, Any]:
        """The JSON of ``driftswarm sweep --json`` (``draws_per_s`` last)."""
        out: dict[str, Any] = {
            "draws": self.draws, "scale_spread": self.scale_spread,
            "rotation_spread": self.rotation_spread, "seed": self.seed,
            "p_unstable": self.p_unstable,
            "p_unstable_ci": list(wilson_interval(self.unstable, self.draws)),
            "speed": self.speed, "shape_error": self.shape_error,
        }
        if self.kappa is not None:
            out.update(kappa=self.kappa, kappa_exceeds_critical=self.kappa_exceeds_critical,
                       kappa_critical=self.kappa_critical,
                       kappa_critical_basis=KAPPA_CRITICAL_BASIS)
        if self.check:
            out["check"] = self.check
        out["workers"] = self.workers
        out["draws_per_cpu_s"] = self.draws_per_cpu_s
        out["draws_per_s"] = self.draws_per_s
        return out


def unit_size(bm: BatchModel) -> int:
    """Draws per unit of work for this model (:data:`UNIT_ENTRIES`, at most :data:`BATCH`):
    it depends on the model only, never on the number of workers."""
    size = bm.n * bm.b
    return max(1, min(BATCH, UNIT_ENTRIES // (size * size)))


def default_workers() -> int:
    """The cores this process may run on (``os.sched_getaffinity``, else ``os.cpu_count``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


_WORKER_MODEL: BatchModel | None = None


def _worker_start(bm: BatchModel, parent: int) -> None:
    """Initializer of a worker process: keep the model, leave Ctrl-C to the parent (which
    terminates the pool), and die with the parent even if it is killed outright (Linux)."""
    global _WORKER_MODEL
    _WORKER_MODEL = bm
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)  # PDEATHSIG
    if os.getppid() != parent:  # the parent died before the prctl
        os._exit(1)


def _worker_evaluate(job: tuple[int, Draws]) -> tuple[int, DrawResults, float]:
    """Evaluate one unit in a worker: its index, its results and the CPU seconds it took."""
    assert _WORKER_MODEL is not None, "worker not initialised"
    k, draws = job
    c0 = time.process_time()
    res = _WORKER_MODEL.evaluate(draws)
    return k, res, time.process_time() - c0


@contextlib.contextmanager
def _single_threaded_blas() -> Iterator[None]:
    """The BLAS thread variables set to 1 while worker processes start (they read them
    when numpy loads), whatever this process runs with."""
    saved = {v: os.environ.get(v) for v in BLAS_THREAD_VARS}
    os.environ.update(dict.fromkeys(BLAS_THREAD_VARS, "1"))
    try:
        yield
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM held back while worker processes start (main thread only): a
    start interrupted half-way would leave a process that this one cannot stop yet, which
    then reads half its bootstrap and dies with a traceback. A signal that came meanwhile
    is raised again at the end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    came: list[int] = []
    sigs = (signal.SIGINT, signal.SIGTERM)
    old = {sig: signal.signal(sig, lambda signum, _frame: came.append(signum)) for sig in sigs}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        if came:
            signal.raise_signal(came[0])


def _worker_main(conn: Any, bm: BatchModel, parent: int) -> None:
    """A worker process: evaluate the units that come down ``conn`` until ``None`` or the
    end of the pipe."""
    _worker_start(bm, parent)
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        conn.send(_worker_evaluate(job))


class SweepPool:
    """Worker processes (``spawn``, single-threaded BLAS) that evaluate units of draws of
    one model; :class:`Workers` starts them and :func:`sweep_workers` ends them.

    Each worker has a pipe of its own (a unit goes down it, its results come back), so
    no lock is shared between processes: stopping the workers, even by SIGKILL in the
    middle of a unit, can leave nothing held that this process would then wait for
    (``multiprocessing.Pool.terminate`` waits for a lock that an idle worker holds while
    it waits for a task, and a Ctrl-C under load once hung there).

    Parameters
    ----------
    bm : BatchModel
    workers : int
        Processes, >= 2.
    """

    def __init__(self, bm: BatchModel, workers: int) -> None:
        self.workers = workers
        ctx = multiprocessing.get_context("spawn")
        self._procs: list[Any] = []
        self._conns: list[Any] = []
        try:
            with _single_threaded_blas(), _signals_deferred():
                for _ in range(workers):
                    here, there = ctx.Pipe()
                    proc = ctx.Process(target=_worker_main, args=(there, bm, os.getpid()),
                                       daemon=True)
                    self._procs.append(proc)
                    self._conns.append(here)
                    proc.start()
                    there.close()
        except BaseException:
            self.terminate()
            raise

    def evaluate(self, units: list[Draws]) -> Iterator[tuple[int, DrawResults, float]]:
        """``(k, results, cpu seconds)`` of each unit ``units[k]``, as they finish (each
        worker is given the next unit as soon as it returns one)."""
        from multiprocessing.connection import wait

        jobs = iter(enumerate(units))
        busy: list[Any] = []
        for conn in self._conns:
            job = next(jobs, None)
            if job is None:
                break
            conn.send(job)
            busy.append(conn)
        while busy:
            ready: list[Any] = wait(busy)
            for conn in ready:
                try:
                    out: tuple[int, DrawResults, float] = conn.recv()
                except (EOFError, OSError):
                    raise RuntimeError("a sweep worker process ended before its unit "
                                       "was done") from None
                busy.remove(conn)
                job = next(jobs, None)
                if job is not None:
                    conn.send(job)
                    busy.append(conn)
                yield out

    def close(self) -> None:
        """Let the workers finish and wait for them."""
        for conn in self._conns:
            with contextlib.suppress(OSError):
                conn.send(None)
        for proc in self._procs:
            proc.join()
        for conn in self._conns:
            conn.close()

    def terminate(self) -> None:
        """Stop the workers now (SIGKILL: they hold nothing of this process's) and wait
        for them."""
        for proc in self._procs:
            if proc.pid is not None and proc.exitcode is None:
                proc.kill()
        for proc in self._procs:
            if proc.pid is not None:
                proc.join(timeout=10.0)
        for conn in self._conns:
            conn.close()


PARALLEL_MIN_SECONDS = 1.0
"""Workers are started once the units still to do would take this long in this process
(each as long as the last one done here; in a map the cells differ): starting two takes
about 0.3 to 0.5 s of
wall clock on a 2-core machine, so below this one process is as fast (measured: 20,000
draws of the paper's tree, 0.1 to 0.2 s in one process, took 0.4 s with 2 workers)."""

IDLE_MIN_CORES = 0.5
"""Workers are started only if the cores this process may use were idle for at least this
many cores' worth of time while the last unit ran here (``/proc/stat``; not checked where
it cannot be read): a worker on a core that other work keeps busy adds no throughput.
Measured on a 2-core machine whose other work used about one core (45 alternating runs
of 2,000 draws of a 100-agent tree at R = 1.7): 2 workers gave a median 480 draws/s of
wall clock against 540 in one process (the two together got the one core left, and each
draw took more CPU); with the second core free they gave 1,013 to 1,410 against 815 to
860."""


class Workers:
    """Up to ``workers`` processes for the units of one sweep, started only when the work
    left is worth it (:data:`PARALLEL_MIN_SECONDS`) and, with ``wait_idle``, a core is
    free for them (:data:`IDLE_MIN_CORES`); at once with ``eager``.

    Parameters
    ----------
    bm : BatchModel
    workers : int
        At most this many processes (>= 2).
    units : int
        Units in the whole sweep (all cells of a map).
    eager : bool
        Start the processes at the first unit.
    wait_idle : bool
        Start them only while a core is idle (the default worker count); False when the
        count was asked for (``--workers N``).
    """

    def __init__(self, bm: BatchModel, workers: int, units: int, eager: bool = False,
                 wait_idle: bool = True) -> None:
        self.bm, self.count, self.left, self.eager = bm, min(workers, units), units, eager
        self.wait_idle = wait_idle
        self.pool: SweepPool | None = None
        self._last: float | None = None
        self._idle: float | None = None

    @property
    def used(self) -> int:
        """Processes that evaluated draws so far (1: only this one)."""
        return 1 if self.pool is None else self.pool.workers

    def start(self) -> SweepPool | None:
        """The pool, if started or worth starting now."""
        if self.pool is None and self.count >= 2 and self.left >= 2 and (
                self.eager or (self._last is not None
                               and self._last * self.left >= PARALLEL_MIN_SECONDS
                               and (not self.wait_idle or self._idle is None
                                    or self._idle >= IDLE_MIN_CORES))):
            self.pool = SweepPool(self.bm, self.count)
        return self.pool

    def note(self, seconds: float, idle: float | None = None) -> None:
        """One unit done in this process in ``seconds`` of wall clock, while the cores this
        process may use were ``idle`` cores' worth idle (None: unknown)."""
        self._last = seconds
        self._idle = idle
        self.left -= 1

    def noted_elsewhere(self, units: int) -> None:
        """``units`` units done by the pool."""
        self.left -= units


def cpu_idle_times() -> tuple[float, float, int] | None:
    """Idle and total time (``/proc/stat`` ticks) summed over the cores this process may
    use, and their number; None where ``/proc/stat`` cannot be read (not Linux)."""
    try:
        cores = os.sched_getaffinity(0)
        with open("/proc/stat") as fh:
            lines = fh.readlines()
    except (OSError, AttributeError):
        return None
    idle = total = 0.0
    for line in lines:
        name, _, rest = line.partition(" ")
        if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cores:
            ticks = [float(v) for v in rest.split()[:8]]  # user nice system idle iowait ...
            idle += ticks[3] + ticks[4]
            total += sum(ticks)
    return (idle, total, len(cores)) if total > 0 else None


def idle_cores(before: tuple[float, float, int] | None,
               after: tuple[float, float, int] | None) -> float | None:
    """Cores' worth of idle time between two :func:`cpu_idle_times` (None if unknown)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return after[2] * (after[0] - before[0]) / (after[1] - before[1])


def _raise_exit(signum: int, _frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)


@contextlib.contextmanager
def sweep_workers(bm: BatchModel, workers: int, units: int, eager: bool = False,
                  wait_idle: bool = True) -> Iterator[Workers | None]:
    """:class:`Workers` for a sweep of ``units`` units, or None when ``min(workers, units)``
    is 1 (everything in this process).

    Whatever started, the workers are terminated if anything interrupts the sweep: an
    exception, Ctrl-C (the workers ignore SIGINT; this process gets KeyboardInterrupt)
    or SIGTERM (turned into ``SystemExit(143)`` meanwhile, when this is the main
    thread); on Linux they get SIGTERM if this process dies without a word
    (``PR_SET_PDEATHSIG``). Otherwise they are let finish and waited for.
    """
    if min(workers, units) <= 1:
        yield None
        return
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _raise_exit) if main else None
    w = Workers(bm, workers, units, eager, wait_idle)
    try:
        yield w
    except BaseException:
        if w.pool is not None:
            w.pool.terminate()
            w.pool = None
        raise
    finally:
        if w.pool is not None:
            w.pool.close()
        if main:
            signal.signal(signal.SIGTERM, old)


def make_draws(n: int, m: int, count: int, scale_spread: float, rotation_spread: float,
               seed: int) -> Draws:
    """The ``count`` draws of a seed (all made here, in one stream: the same seed gives
    the same draws whatever the workers)."""
    return draw_sensors(n, m, count, scale_spread, rotation_spread, np.random.default_rng(seed))


def evaluate_draws(bm: BatchModel, draws: Draws, workers: Workers | None = None,
                   progress: Any = None, unit: int | None = None
                   ) -> tuple[DrawResults, float, float]:
    """Evaluate draws unit by unit (:func:`unit_size`), here or by ``workers``.

    Units are evaluated in this process until ``workers`` starts its pool
    (:meth:`Workers.start`); the pool takes all the units after that.

    Parameters
    ----------
    bm : BatchModel
    draws : Draws
        B draws.
    workers : Workers, optional
        Of the same model (None: this process only).
    progress : tqdm-like, optional
        ``update(k)`` as each unit is done.
    unit : int, optional
        Draws per unit (default :func:`unit_size`).

    Returns
    -------
    results : DrawResults
        Of shape (B,) each, in the order of ``draws`` (the units' results put back in
        order: identical whatever the workers).
    wall : float
        Seconds of wall clock.
    cpu : float
        CPU seconds: the workers' in their units plus this process's.
    """
    step = unit_size(bm) if unit is None else max(1, unit)
    units = [draws[lo:lo + step] for lo in range(0, len(draws), step)]
    parts: list[DrawResults | None] = [None] * len(units)
    t0, c0 = time.perf_counter(), time.process_time()
    worker_cpu = 0.0
    k = 0
    pool = None if workers is None else workers.start()
    while k < len(units) and pool is None:
        t1, s1 = time.perf_counter(), cpu_idle_times()
        parts[k] = bm.evaluate(units[k])
        if progress is not None:
            progress.update(len(units[k]))
        k += 1
        if workers is not None:
            workers.note(time.perf_counter() - t1, idle_cores(s1, cpu_idle_times()))
            pool = workers.start()
    if pool is not None and k < len(units):
        assert workers is not None
        for j, res, cpu in pool.evaluate(units[k:]):
            parts[k + j] = res
            worker_cpu += cpu
            workers.noted_elsewhere(1)
            if progress is not None:
                progress.update(len(units[k + j]))
    wall = time.perf_counter() - t0
    cpu_total = time.process_time() - c0 + worker_cpu
    done = [p for p in parts if p is not None]
    assert len(done) == len(units)
    kc = None if done[0].kappa_critical is None else np.concatenate(
        [p.kappa_critical for p in done if p.kappa_critical is not None])
    basis = None if done[0].basis is None else np.concatenate(
        [p.basis for p in done if p.basis is not None])
    res = DrawResults(np.concatenate([p.stable for p in done]),
                      np.concatenate([p.speed for p in done]),
                      np.concatenate([p.shape_error for p in done]),
                      np.concatenate([p.velocity for p in done]), kc, basis)
    return res, wall, cpu_total


def run_draws(bm: BatchModel, n: int, m: int, count: int, scale_spread: float,
              rotation_spread: float, seed: int, progress: Any = None,
              workers: Workers | None = None) -> tuple[Draws, DrawResults, float, float]:
    """Draw and evaluate ``count`` sensor sets (:func:`make_draws`,
    :func:`evaluate_draws`); returns the draws, the results, and the wall and CPU seconds
    the evaluation took."""
    draws = make_draws(n, m, count, scale_spread, rotation_spread, seed)
    res, wall, cpu = evaluate_draws(bm, draws, workers, progress)
    return draws, res, wall, cpu


def summarize_draws(scen: Scenario, res: DrawResults, scale_spread: float,
                    rotation_spread: float, seed: int, wall: float, cpu: float = math.nan,
                    workers: int = 1) -> SweepSummary:
    """The statistics of a set of evaluated draws (``wall`` and ``cpu`` seconds of the
    evaluation by ``workers`` processes)."""
    ok = res.stable
    kappa = kexc = kcq = None
    if res.kappa_critical is not None and scen.maneuver is not None:
        kappa = scen.maneuver.kappa if scen.maneuver.kappa is not None else 1.0
        kexc = float(np.mean(res.kappa_critical < abs(kappa)))
        finite = res.kappa_critical[np.isfinite(res.kappa_critical)]
        kcq = quantiles(finite)
    return SweepSummary(
        draws=len(ok), scale_spread=scale_spread, rotation_spread=rotation_spread,
        seed=seed, unstable=int((~ok).sum()), speed=quantiles(res.speed[ok]),
        shape_error=quantiles(res.shape_error[ok]), kappa=kappa,
        kappa_exceeds_critical=kexc, kappa_critical=kcq,
        draws_per_s=len(ok) / wall if wall > 0 else math.inf, workers=workers,
        draws_per_cpu_s=len(ok) / cpu if cpu > 0 else math.nan)


def check_runs(scen: Scenario, draws: Draws, res: DrawResults, count: int,
               timeout: float = 600.0) -> list[dict[str, Any]]:
    """Run the first ``count`` draws as distributed lockstep runs (``driftswarm run``, one
    process per agent) and measure their drift (``analyze``)."""
    from driftswarm.analysis.analyze import analyze
    from driftswarm.runtime.recording import load_run

    out = []
    with tempfile.TemporaryDirectory(prefix="driftswarm-check-") as tmp:
        for b in range(min(count, len(draws))):
            path = Path(tmp) / f"draw{b}.toml"
            path.write_text(scenario_to_toml(scenario_with_sensors(
                scen, draws.scales[b], draws.params[b])))
            run_id = f"sweep-check-{b}-{int(time.time() * 1e3) % 10**9}"
            proc = subprocess.run(
                [sys.executable, "-m", "driftswarm", "run", str(path), "--out", tmp,
                 "--run-id", run_id, "--no-progress"], capture_output=True, text=True,
                timeout=timeout)
            row: dict[str, Any] = {"draw": b, "stable": bool(res.stable[b]),
                                   "predicted_velocity": res.velocity[b].tolist(),
                                   "exit_code": proc.returncode}
            if proc.returncode == 0:
                a = analyze(load_run(Path(tmp) / run_id))
                row.update(measured_velocity=a.measured.velocity.tolist(),
                           velocity_error=a.measured.velocity_error,
                           velocity_error_kind=a.measured.velocity_error_kind,
                           settled=a.measured.settled)
            out.append(row)
    return out


def parse_map(text: str) -> tuple[list[float], list[float]]:
    """``"S1,S2,... x R1,R2,..."`` → (scale spreads, rotation spreads).

    Raises
    ------
    ValueError
        With what is wrong.
    """
    parts = text.lower().split("x")
    if len(parts) != 2:
        raise ValueError("write the grid as S1,S2,... x R1,R2,...")
    try:
        ss = [float(v) for v in parts[0].split(",") if v.strip()]
        rs = [float(v) for v in parts[1].split(",") if v.strip()]
    except ValueError as exc:
        raise ValueError(f"not a number in the grid: {exc}") from None
    if not ss or not rs:
        raise ValueError("the grid needs at least one S and one R")
    _check_spreads(ss, rs)
    return ss, rs


def _check_spreads(ss: list[float], rs: list[float]) -> None:
    for s in ss:
        if not (math.isfinite(s) and 0.0 <= s < 1.0):
            raise ValueError(f"scale spread {s:g} must be within [0, 1)")
    for r in rs:
        if not (math.isfinite(r) and r >= 0.0):
            raise ValueError(f"rotation spread {r:g} must be >= 0 (radians)")


def sweep_map(scen: Scenario, bm: BatchModel, ss: list[float], rs: list[float], count: int,
              seed: int, progress: Any = None, workers: Workers | None = None
              ) -> list[SweepSummary]:
    """One summary per grid cell, row-major over S then R (cell k uses seed + k)."""
    out = []
    for i, s in enumerate(ss):
        for j, r in enumerate(rs):
            k = i * len(rs) + j
            _, res, wall, cpu = run_draws(bm, scen.n, scen.dim, count, s, r, seed + k,
                                          progress, workers)
            used = 1 if workers is None else workers.used
            out.append(summarize_draws(scen, res, s, r, seed + k, wall, cpu, used))
    return out


def map_figure(scen: Scenario, ss: list[float], rs: list[float], cells: list[SweepSummary],
               path: Path) -> None:
    """``sweep.png``: P(unstable) and the median drift speed over the (S, R) grid, with
    the certificate's line R = π/2 (below it, κ = 0: every draw is stable)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = np.array([c.p_unstable for c in cells]).reshape(len(ss), len(rs))
    v = np.array([np.nan if c.speed is None else c.speed["p50"] for c in cells]).reshape(
        len(ss), len(rs))
    fig, axes = plt.subplots(1, 2, figsize=(12.0, 4.8), dpi=100)
    panels = ((p, "P(unstable)", "magma", (0.0, 1.0)),
              (v, "median drift speed |ṽ| (units/s), stable draws", "viridis", (None, None)))
    for ax, (data, title, cmap, (vmin, vmax)) in zip(axes, panels, strict=True):
        mesh = ax.pcolormesh(_edges(rs), _edges(ss), data, cmap=cmap, vmin=vmin, vmax=vmax)
        fig.colorbar(mesh, ax=ax)
        for i, s in enumerate(ss):
            for j, r in enumerate(rs):
                if np.isfinite(data[i, j]):
                    shade = mesh.cmap(mesh.norm(data[i, j]))
                    dark = 0.299 * shade[0] + 0.587 * shade[1] + 0.114 * shade[2] < 0.5
                    ax.text(r, s, f"{data[i, j]:.2g}", ha="center", va="center", fontsize=7,
                            color="white" if dark else "black")
        if scen.maneuver is None and rs[0] <= math.pi / 2 <= rs[-1]:
            ax.axvline(math.pi / 2, color="cyan", ls="--", lw=1.2,
                       label="certificate: all angles < 90° left of this line")
            ax.legend(loc="upper left", fontsize=7)
        ax.set_xlabel("rotation spread R (rad)")
        ax.set_ylabel("scale spread S")
        ax.set_title(title, fontsize=10)
    fig.suptitle(f"{scen.name}: {cells[0].draws} random sensor draws per cell")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _edges(v: list[float]) -> NDArray[np.float64]:
    """Cell edges around grid values (midpoints; half a step beyond the ends)."""
    x = np.asarray(v, dtype=np.float64)
    if len(x) == 1:
        half = 0.5 * (abs(x[0]) or 1.0)
        return np.array([x[0] - half, x[0] + half])
    mid = 0.5 * (x[1:] + x[:-1])
    return np.concatenate([[x[0] - (mid[0] - x[0])], mid, [x[-1] + (x[-1] - mid[-1])]])


def text_summary(scen: Scenario, s: SweepSummary) -> str:
    """A readable summary of one sweep."""
    lo, hi = wilson_interval(s.unstable, s.draws)

    def q(d: dict[str, float] | None, unit: str) -> str:
        return "n/a" if d is None else (f"p05 {d['p05']:.4g}  p50 {d['p50']:.4g}  "
                                        f"p95 {d['p95']:.4g} {unit}")

    lines = [f"scenario      {scen.name}  (n = {scen.n}, dim = {scen.dim})",
             f"draws         {s.draws}  (S = {s.scale_spread:g}, R = {s.rotation_spread:g} rad, "
             f"seed {s.seed}; {s.draws_per_s:,.0f} draws/s, {s.draws_per_cpu_s:,.0f} per CPU "
             f"second, {s.workers} worker{'s' if s.workers != 1 else ''})",
             f"P(unstable)   {s.p_unstable:.4f}  (95 % Wilson interval {lo:.4f} .. {hi:.4f})",
             f"drift speed   {q(s.speed, 'units/s')}  (stable draws)",
             f"shape error   {q(s.shape_error, 'units')}  (max over edges of |z~ - z*|)"]
    if s.kappa is not None:
        lines.append(f"kappa         {s.kappa:g} exceeds kappa_critical in "
                     f"{s.kappa_exceeds_critical:.4f} of the draws")
    for row in s.check:
        meas = row.get("measured_velocity")
        lines.append(f"check draw {row['draw']}: predicted {np.round(row['predicted_velocity'], 6)}"
                     f", measured {'n/a' if meas is None else np.round(meas, 6)}"
                     + (f" (error {row['velocity_error']:.2e})" if meas is not None else ""))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The options of ``driftswarm sweep``."""
    ap = argparse.ArgumentParser(prog="driftswarm sweep", description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="scenario TOML file")
    ap.add_argument("--draws", type=int, default=1000, help="draws (per grid cell with --map)")
    ap.add_argument("--scale-spread", type=float, default=0.1, metavar="S",
                    help="a_i uniform in [1-S, 1+S] (default 0.1)")
    ap.add_argument("--rotation-spread", type=float, default=0.2, metavar="R",
                    help="r_i uniform in [-R, R] radians (default 0.2)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--out", help="directory for sweep.json (and sweep.png with --map)")
    ap.add_argument("--map", metavar="S1,S2,... x R1,R2,...",
                    help="sweep a grid of (S, R) and draw the heat maps")
    ap.add_argument("--check", type=int, default=0, metavar="K",
                    help="run K draws as real distributed lockstep runs")
    ap.add_argument("--workers", type=int, default=None, metavar="N",
                    help="at most N processes evaluate the draws, each with single-threaded "
                    "BLAS, started once the work left would take over "
                    f"{PARALLEL_MIN_SECONDS:g} s in one (default: the cores available, "
                    "started only while a core is idle; 1: all in this process); the "
                    "results do not depend on it")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                    help="progress bar (default: when stderr is a terminal)")
    return ap


def main(argv: list[str]) -> int:
    """``driftswarm sweep SCENARIO --draws N [...]``."""
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.draws < 1:
        ap.error("--draws must be >= 1")
    if args.check < 0:
        ap.error("--check must be >= 0")
    if args.workers is not None and args.workers < 1:
        ap.error("--workers must be >= 1")
    workers = default_workers() if args.workers is None else args.workers
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C is KeyboardInterrupt even when this process was started with SIGINT
        # ignored (a background job of a shell script, nohup ... &: Python then keeps the
        # ignore, and the sweep could not be interrupted), as every role's entry point does
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        grid = parse_map(args.map) if args.map else None
        _check_spreads([args.scale_spread], [args.rotation_spread])
    except ValueError as exc:
        ap.error(str(exc))
    scen = check_scenario(load_scenario(args.scenario))
    try:
        bm = BatchModel(build_model(scen))
    except ValueError as exc:
        raise ScenarioError(scen.path, "agents", f"too large for a sweep: {exc}") from None
    cells = len(grid[0]) * len(grid[1]) if grid else 1
    total = args.draws * cells
    units = cells * math.ceil(args.draws / unit_size(bm))
    bar = _progress(args.progress, total)
    try:
        with sweep_workers(bm, workers, units, wait_idle=args.workers is None) as procs:
            if grid is not None:
                maps = sweep_map(scen, bm, grid[0], grid[1], args.draws, args.seed, bar, procs)
            else:
                draws, res, wall, cpu = run_draws(bm, scen.n, scen.dim, args.draws,
                                                  args.scale_spread, args.rotation_spread,
                                                  args.seed, bar, procs)
            used = 1 if procs is None else procs.used
    finally:
        if bar is not None:
            bar.close()
    if grid is not None:
        doc: dict[str, Any] = {"scenario": scen.name, "grid": [c.to_json() for c in maps],
                               "scale_spreads": grid[0], "rotation_spreads": grid[1]}
        out = Path(args.out or ".")
        out.mkdir(parents=True, exist_ok=True)
        (out / "sweep.json").write_text(json.dumps(doc, indent=1))
        map_figure(scen, grid[0], grid[1], maps, out / "sweep.png")
        print(json.dumps(doc) if args.json else "\n\n".join(text_summary(scen, c)
                                                             for c in maps))
        print(f"driftswarm sweep: wrote {out / 'sweep.json'} and {out / 'sweep.png'}",
              file=sys.stderr)
        return 0
    summ = summarize_draws(scen, res, args.scale_spread, args.rotation_spread, args.seed, wall,
                           cpu, used)
    if args.check:
        summ = SweepSummary(**{**vars(summ), "check": check_runs(scen, draws, res, args.check)})
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "sweep.json").write_text(json.dumps(summ.to_json(), indent=1))
    print(json.dumps(summ.to_json()) if args.json else text_summary(scen, summ))
    return 0


def _progress(enabled: bool | None, total: int) -> Any:
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="draw", file=sys.stderr, dynamic_ncols=True, desc="sweep")
