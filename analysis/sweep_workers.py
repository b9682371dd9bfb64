"""Worker processes for robustness sweeps: units of draws evaluated in parallel.

The draws are evaluated in units (:func:`unit_size`, fixed by the model alone), in the
calling process until the units left would take :data:`PARALLEL_MIN_SECONDS` there and
a core was left idle meanwhile (:data:`IDLE_MIN_CORES`), then by worker processes, each
with single-threaded BLAS, each with a pipe of its own. The draws are made in the calling
process from the seed and the units' results are put back in order, so the same seed
gives the same results whatever the number of workers.

With a Dask distributed scheduler (:class:`DaskPool`, ``driftswarm sweep --scheduler
ADDRESS``, the ``dask`` extra) the same units go to the cluster's workers instead, the
model sent to each worker once; the draws are still made here and the results put back in
order, so the same seed gives the same results as a local sweep.
"""


from __future__ import annotations

import contextlib
import ctypes
import itertools
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from types import FrameType
from typing import Any

from driftswarm.theory.robustness import (
    BatchModel,
    DrawResults,
    Draws,
)

BATCH = 2000
"""Most draws in one unit of work (bounded memory: B·(n·m)² floats)."""

UNIT_ENTRIES = 2_500_000
"""A unit of work holds at most this many matrix entries over its draws (B·(n·r)², r rows
per agent): 250 draws of a 100-agent tree in complex form, so that a few hundred ms of
work go to a worker at a time (and the progress bar moves that often), 2,000 (the cap,
:data:`BATCH`) of the paper's tree."""

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")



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


def _dask_evaluate(bm: BatchModel, job: tuple[int, Draws]) -> tuple[int, DrawResults, float]:
    """Evaluate one unit on a Dask worker: its index, its results and the CPU seconds it
    took (the worker's thread)."""
    k, draws = job
    c0 = time.thread_time()
    res = bm.evaluate(draws)
    return k, res, time.thread_time() - c0


class SchedulerError(Exception):
    """The Dask scheduler cannot be used: the message says why (and what to do)."""


class DaskMissing(SchedulerError):
    """``dask[distributed]`` is not installed; the message says how to get it."""


class DaskPool:
    """The workers of a Dask distributed cluster, evaluating units of draws of one model
    (the interface of :class:`SweepPool`).

    The model is scattered to every worker once; at most ``2 × threads`` units are in
    flight at a time, each submitted as its predecessor returns (bounded memory here).

    Parameters
    ----------
    bm : BatchModel
    address : str
        The scheduler's address, e.g. ``tcp://10.0.0.5:8786``.
    timeout : float
        Seconds to wait for the scheduler and for a first worker.

    Raises
    ------
    DaskMissing
        Without ``distributed``.
    SchedulerError
        The scheduler cannot be reached, or has no worker, within ``timeout``.
    """

    def __init__(self, bm: BatchModel, address: str, timeout: float = 30.0) -> None:
        try:
            from distributed import Client
        except ImportError as exc:
            raise DaskMissing("--scheduler needs dask distributed: pip install "
                              "'dask[distributed]' (or pip install 'driftswarm[dask]')") from exc
        try:
            self.client = Client(address, timeout=timeout, set_as_default=False)
        except (OSError, TimeoutError) as exc:
            raise SchedulerError(f"--scheduler {address}: cannot reach the scheduler "
                                 f"({exc})") from None
        try:
            self.client.wait_for_workers(1, timeout=timeout)
            threads = self.client.nthreads()
            self.workers = max(1, sum(threads.values()))
            self._model = self.client.scatter(bm, broadcast=True, hash=False)
        except BaseException as exc:
            self.client.close()
            if isinstance(exc, TimeoutError):
                raise SchedulerError(f"--scheduler {address}: no worker joined within "
                                     f"{timeout:g} s") from None
            raise
        self._futures: list[Any] = []

    def evaluate(self, units: list[Draws]) -> Iterator[tuple[int, DrawResults, float]]:
        """``(k, results, cpu seconds)`` of each unit ``units[k]``, as they finish."""
        from distributed import as_completed

        jobs = iter(enumerate(units))
        self._futures = [self.client.submit(_dask_evaluate, self._model, job, pure=False)
                         for job in itertools.islice(jobs, 2 * self.workers)]
        if not self._futures:
            return
        ac = as_completed(self._futures, loop=self.client.loop)
        for fut in ac:
            out: tuple[int, DrawResults, float] = fut.result()
            job = next(jobs, None)
            if job is not None:
                nxt = self.client.submit(_dask_evaluate, self._model, job, pure=False)
                self._futures.append(nxt)
                ac.add(nxt)
            yield out
        self._futures = []

    def close(self) -> None:
        """Disconnect from the scheduler (the cluster keeps running)."""
        self.client.close()

    def terminate(self) -> None:
        """Cancel the units still in flight and disconnect."""
        with contextlib.suppress(Exception):
            if self._futures:
                self.client.cancel(self._futures)
        self.client.close()


SCHEDULER_TIMEOUT = 30.0
"""Seconds ``--scheduler`` waits for the scheduler, and for a first worker to join it."""


class DaskWorkers:
    """A :class:`Workers` whose pool is a Dask cluster (:class:`DaskPool`), used from the
    first unit on."""

    def __init__(self, bm: BatchModel, address: str, timeout: float | None = None) -> None:
        self.pool: DaskPool | None = DaskPool(
            bm, address, SCHEDULER_TIMEOUT if timeout is None else timeout)

    @property
    def used(self) -> int:
        """The cluster's worker threads."""
        return 1 if self.pool is None else self.pool.workers

    def start(self) -> DaskPool | None:
        return self.pool

    def note(self, seconds: float, idle: float | None = None) -> None:
        """Unused: every unit goes to the cluster."""

    def noted_elsewhere(self, units: int) -> None:
        """Unused: every unit goes to the cluster."""


PARALLEL_MIN_SECONDS = 1.0
"""Workers are started once the units still to do would take this long in this process
(each as long as the last one done here; in a map the cells differ): below it, starting
the workers costs more wall clock than they save (docs: benchmarks)."""

IDLE_MIN_CORES = 0.5
"""Workers are started only if the cores this process may use were idle for at least this
many cores' worth of time while the last unit ran here (``/proc/stat``; not checked where
it cannot be read): a worker on a core that other work keeps busy adds no throughput
(docs: benchmarks)."""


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


AnyWorkers = Workers | DaskWorkers
"""The workers a sweep's units go to: processes here, or a Dask cluster."""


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
                  wait_idle: bool = True, scheduler: str | None = None
                  ) -> Iterator[AnyWorkers | None]:
    """:class:`Workers` for a sweep of ``units`` units, or None when ``min(workers, units)``
    is 1 (everything in this process); with ``scheduler`` (a Dask scheduler's address)
    :class:`DaskWorkers` on that cluster, whatever ``workers``.

    Whatever started, the workers are terminated if anything interrupts the sweep: an
    exception, Ctrl-C (the workers ignore SIGINT; this process gets KeyboardInterrupt)
    or SIGTERM (turned into ``SystemExit(143)`` meanwhile, when this is the main
    thread); on Linux they get SIGTERM if this process dies without a word
    (``PR_SET_PDEATHSIG``). Otherwise they are let finish and waited for.
    """
    if scheduler is None and min(workers, units) <= 1:
        yield None
        return
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, _raise_exit) if main else None
    w: AnyWorkers
    try:
        w = Workers(bm, workers, units, eager, wait_idle) if scheduler is None \
            else DaskWorkers(bm, scheduler)
    except BaseException:
        if main:
            signal.signal(signal.SIGTERM, old)
        raise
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
