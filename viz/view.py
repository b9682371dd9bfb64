"""The swarm view: live from the bus, or replayed from a recording, into rerun.

:class:`SwarmView` turns the run's messages (states, commands, events) into what the
viewer shows, through :mod:`driftswarm.viz.rerun_sink` (the only rerun importer). Live,
it is its own Zenoh subscriber in its own process: the callback only appends to a
bounded queue (oldest dropped), so a slow or closed viewer never slows the swarm.
Replay feeds the same class from ``run.mcap``, so both give the same entities. A
malformed message is dropped and counted (:attr:`SwarmView.dropped`, by reason), and so is
a state not newer than the last one shown (``replay``).
"""

from __future__ import annotations

import collections
import itertools
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.runtime.proc import say
from driftswarm.runtime.world_loss import WorldLoss
from driftswarm.schema.assembly import StateAssembler
from driftswarm.schema.codec import decode, decode_batch
from driftswarm.schema.keys import KeyRouter, Keys
from driftswarm.schema.messages import Batch, Command, Control, Event, State, WireError
from driftswarm.schema.scenario import Scenario, load_scenario
from driftswarm.theory.fit import shape_error, velocity_error

if TYPE_CHECKING:
    from driftswarm.theory.predict import Prediction

WORLD_UP = "<world up>"
"""The live view's queue marker for the world's token appearing (not a key of the bus)."""
WORLD_DOWN = "<world down>"
"""The live view's queue marker for the world's token going away."""
WORLD_LOSS_TIMEOUT = 30.0
"""Seconds a live viewer waits for a world that disappeared before its final state (as an
agent's ``--world-loss-timeout``): a world that replaces a lost one is followed; one that
ended unseen (its stop lost behind a cut link, say) does not keep the viewer forever."""
DEFAULT_EVERY = 0.05
"""Simulation seconds between logged steps (downsampling)."""
QUEUE_MAX = 20_000
"""Samples the live view holds for its logging thread; beyond, new samples are dropped and
counted (``overload``), except the world's controls and token markers (the run's end)."""

SERIES_MAX = 64
"""Above this many agents the command-norm and data-age plots show the swarm's minimum,
median and maximum (:data:`SUMMARY_SERIES`) instead of one series per agent: ten
thousand lines are no plot, and cost the viewer memory per logged step."""
SUMMARY_SERIES = ("min", "median", "max")


def series_values(x: NDArray[np.float64], summarize: bool) -> NDArray[np.float64]:
    """What a per-agent plot logs for the values ``x`` (shape (n,)): each agent's, or
    with ``summarize`` their minimum, median and maximum (shape (3,))."""
    if not summarize:
        return x
    return np.array([x.min(), np.median(x), x.max()]) if len(x) else np.full(3, np.nan)


class SwarmView:
    """Derives the view of a run from its messages.

    Parameters
    ----------
    scen : Scenario
    run_id : str
        The run whose keys :meth:`dispatch` routes.
    sink : driftswarm.viz.rerun_sink.RerunSink
    every : float
        Log a step at most every ``every`` simulation seconds (and always the final one).
    prediction : Prediction, optional
        What the shape and drift are drawn against (default: computed from ``scen``; a
        replay passes the run's own, :func:`~driftswarm.runtime.run_data.recorded_prediction`).
    """

    def __init__(self, scen: Scenario, run_id: str, sink: Any, every: float = DEFAULT_EVERY,
                 prediction: Prediction | None = None) -> None:
        self.scen, self.sink, self.every = scen, sink, every
        self.ids = tuple(scen.ids)
        self.router = KeyRouter(Keys(run_id), self.ids)
        if prediction is None:
            from driftswarm.theory.predict import predict  # scipy: not on a CLI's error path

            prediction = predict(scen)
        pred = prediction
        self.z_tilde, self.v_tilde = pred.relative_positions, pred.velocity
        self.p_tilde, self.offset = pred.shape, pred.asymptote_offset
        self.stable = pred.stable
        ref = scen.reference()
        self.ref_c = ref - ref.mean(axis=0)
        self.tails, self.heads = scen.edge_arrays()
        self.index = {a: i for i, a in enumerate(scen.ids)}
        self._assembler = StateAssembler(run_id, scen.ids, scen.dim)
        self._id_array = np.array(scen.ids, dtype=np.int64)
        self._perm = np.argsort(self._id_array, kind="stable")
        self._sorted_ids = self._id_array[self._perm]
        self.u = np.zeros((scen.n, scen.dim))
        self.offsets = np.array([a.body.offset if a.body.model == "unicycle" else 0.0
                                 for a in scen.agents]) if scen.has_bodies else None
        self.age = np.zeros(scen.n)
        self.prev: State | None = None
        self.last_logged = -np.inf
        self.logged = 0
        self.dropped: Counter[str] = Counter()
        """Messages dropped, by reason (a decode's, or ``replay``)."""
        self.summarize = scen.n > SERIES_MAX
        sink.static(list(SUMMARY_SERIES) if self.summarize else [str(i) for i in scen.ids])
        sink.event(0.0, f"scenario {scen.name}: predicted drift {self.v_tilde.round(6).tolist()}"
                   f", {'stable' if self.stable else 'UNSTABLE'}")

    def world_up(self) -> None:
        """The world's liveliness token appeared: a world that replaces a lost one numbers
        its ticks (and its simulation time) from the start, so its states are not
        replays of the lost one's. Only the world's identity can declare that token."""
        self.prev = None
        self.last_logged = -np.inf

    def on_state(self, st: State) -> None:
        """Show a state; one not newer than the last shown is a replay: dropped, counted."""
        if self.prev is not None and st.tick <= self.prev.tick:
            self.dropped["replay"] += 1
            return
        prev, self.prev = self.prev, st
        if st.t - self.last_logged < self.every - 1e-12 and not st.final:
            return
        self.last_logged = st.t
        p = st.positions
        c = p.mean(axis=0)
        predicted = self.p_tilde + self.v_tilde * st.t + self.offset if self.stable else None
        self.sink.swarm(st.t, p, self.u, self.ref_c + c, predicted)
        if st.headings is not None and self.offsets is not None:
            self.sink.headings(st.t, p, self.u, st.headings, self.offsets)
        shape_err = float(shape_error(p[None], self.tails, self.heads, self.z_tilde)[0])
        vel_err = None
        if prev is not None and st.t > prev.t:
            vel_err = float(velocity_error(np.array([prev.t, st.t]),
                                           np.stack([prev.positions, p]), self.v_tilde)[0])
        self.sink.errors(st.t, shape_err, vel_err)
        self.sink.commands(st.t, series_values(np.linalg.norm(self.u, axis=1), self.summarize),
                           series_values(self.age, self.summarize))
        self.logged += 1

    def on_command(self, cmd: Command) -> None:
        i = self.index.get(cmd.agent)
        if i is not None:
            self.u[i] = cmd.u
            self.age[i] = cmd.age

    def on_batch(self, b: Batch) -> None:
        """A hosting process's commands (schema version 2): every row at once."""
        known = np.isin(b.ids, self._id_array)
        rows = self._perm[np.searchsorted(self._sorted_ids, b.ids[known])]
        self.u[rows] = b.u[known]
        self.age[rows] = b.ages[known]

    def on_event(self, ev: Event) -> None:
        level = "WARN" if ev.kind in ("left", "warning", "fault") else "INFO"
        self.sink.event(ev.t, f"[{ev.source}] {ev.text}", level)

    def dispatch(self, key: str, payload: bytes) -> None:
        """Route one raw sample of the run (malformed ones are dropped and counted)."""
        scen, run = self.scen, self.router.keys.run
        kind = self.router.route(key).kind
        try:
            if kind == "state":
                self.on_state(decode(payload, run, State, dim=scen.dim, ids=self.ids))
            elif kind == "cmd":
                self.on_command(decode(payload, run, Command, dim=scen.dim, ids=self.ids))
            elif kind == "state-block":  # any block of the run: placed by its ids
                whole = self._assembler.add(decode(payload, run, State, dim=scen.dim))
                if whole is not None:
                    self.on_state(whole)
            elif kind == "batch":
                self.on_batch(decode_batch(payload, run, dim=scen.dim)[0])
            elif kind == "world-events":
                ev = decode(payload, run, Event)
                if ev.source == "world":  # what the world's key may carry
                    self.on_event(ev)
        except WireError as exc:
            self.dropped[exc.reason] += 1


def _make_sink(spec: Any, scen: Scenario, recording_id: str,
               stop: threading.Event | None) -> Any:
    from driftswarm.viz.rerun_sink import RerunSink

    tails, heads = scen.edge_arrays()
    return RerunSink(spec, recording_id, scen.dim, scen.ids, tails, heads, stop=stop)


def replay(run_dir: Path, spec: Any, every: float = DEFAULT_EVERY,
           stop: threading.Event | None = None) -> SwarmView:
    """Replay a recorded run into a sink; returns the view (for its counters).

    The sink is flushed and disconnected; a web sink's server still serves what it
    received (``view.sink.url``) until ``view.sink.stop_serving()``. Once ``stop`` is
    set, the replay ends early (what was logged stays logged).

    Raises
    ------
    Stopped
        ``stop`` was set before the sink existed (before or while its server started).
    """
    import json

    from driftswarm.runtime.run_data import Samples, recorded_prediction
    from driftswarm.viz.rerun_sink import Stopped

    scen = load_scenario(run_dir / "scenario.toml")
    meta = json.loads((run_dir / "meta.json").read_text())
    keys = Keys(meta["run_id"])
    prediction = recorded_prediction(run_dir, scen)[0]  # before a server: it can fail
    if stop is not None and stop.is_set():
        raise Stopped
    sink = _make_sink(spec, scen, meta["run_id"], stop)
    try:
        view = SwarmView(scen, keys.run, sink, every, prediction)
        for key, payload, _t, origin in Samples(run_dir / "run.mcap").records():
            if stop is not None and stop.is_set():
                break
            if not origin:  # up to a truncated end; foreign or dropped samples are not the run
                view.dispatch(key, payload)
        sink.close()
    except BaseException:
        sink.stop_serving()
        raise
    return view


def live(scen: Scenario, run_id: str, spec: Any, session: Any, stop: threading.Event,
         every: float = DEFAULT_EVERY, world_loss_timeout: float = WORLD_LOSS_TIMEOUT) -> int:
    """Follow a running swarm until the world stops the run, or its world is gone for
    ``world_loss_timeout`` s (before its final state: said in one line), or ``stop`` is set.

    A web sink keeps serving after the run ended, until ``stop`` is set (SIGINT or
    SIGTERM); every other sink is closed when the run ends. ``stop`` set while a web
    sink's server starts is :class:`~driftswarm.viz.rerun_sink.Stopped`.
    """
    keys = Keys(run_id)
    if spec.kind == "web":
        say("driftswarm viz: starting the web viewer ...")
    sink = _make_sink(spec, scen, run_id, stop)
    if getattr(sink, "url", None):
        print(f"driftswarm viz: web viewer at {sink.url}", file=sys.stderr, flush=True)
    try:
        view = _follow(scen, keys, sink, session, stop, every, world_loss_timeout)
        if view.dropped:
            print(f"driftswarm viz: dropped {view.dropped.total():,} messages "
                  f"({', '.join(f'{r} {c:,}' for r, c in sorted(view.dropped.items()))})",
                  file=sys.stderr, flush=True)
        if getattr(sink, "server", None) is not None and not stop.is_set():
            sink.flush()
            print(f"driftswarm viz: the run ended; the web viewer keeps serving at {sink.url} "
                  "until Ctrl-C", file=sys.stderr, flush=True)
            stop.wait()
    finally:
        sink.stop_serving()
    return 0


def _follow(scen: Scenario, keys: Keys, sink: Any, session: Any, stop: threading.Event,
            every: float, world_loss_timeout: float = WORLD_LOSS_TIMEOUT) -> SwarmView:
    """Log the run's messages into ``sink`` until the world stops the run, its token is
    gone after the final state or for ``world_loss_timeout`` s, or ``stop``; returns the
    view (for its counters). Samples beyond ``QUEUE_MAX`` waiting are dropped and counted
    in ``view.dropped["overload"]``; the world's controls and token markers never are (a
    lost one would hide the run's end, or a replacement world)."""
    view = SwarmView(scen, keys.run, sink, every)
    queue: collections.deque[tuple[str, bytes]] = collections.deque()
    overload = itertools.count()  # next() is atomic: callbacks may run on several threads
    ready = threading.Event()
    done = threading.Event()

    def on_sample(sample: Any) -> None:
        key = str(sample.key_expr)
        if len(queue) >= QUEUE_MAX and key != keys.world_control:
            next(overload)
            return
        queue.append((key, sample.payload.to_bytes()))
        ready.set()

    def on_world(sample: Any) -> None:  # in order with the samples: through the queue
        import zenoh

        queue.append((WORLD_UP if sample.kind == zenoh.SampleKind.PUT else WORLD_DOWN, b""))
        ready.set()

    def consume() -> None:
        loss = WorldLoss(world_loss_timeout)
        while True:
            ready.wait(0.2)
            ready.clear()
            while queue:
                key, payload = queue.popleft()
                if key == WORLD_UP:
                    view.world_up()
                    loss.back()
                    continue
                if key == WORLD_DOWN:
                    if view.prev is not None and view.prev.final:  # the run's own end
                        done.set()
                    loss.lost(time.monotonic())
                    continue
                view.dispatch(key, payload)
                if key == keys.world_control:
                    try:
                        if decode(payload, keys.run, Control).action == "stop":
                            done.set()
                    except WireError:
                        pass
            if not done.is_set() and loss.gone(time.monotonic()):
                print(f"driftswarm viz: warning: the world disappeared and did not return "
                      f"within {world_loss_timeout:g} s; ending", file=sys.stderr, flush=True)
                done.set()
            if done.is_set() or stop.is_set():
                return

    sub = session.declare_subscriber(keys.everything, on_sample)
    world_sub = session.liveliness().declare_subscriber(keys.world_alive, on_world,
                                                        history=True)
    token = session.liveliness().declare_token(keys.viewer_alive)
    worker = threading.Thread(target=consume, name="viz", daemon=True)
    worker.start()
    try:
        while worker.is_alive() and not stop.wait(0.2):
            pass
        done.set()
        worker.join(timeout=5.0)
    finally:
        token.undeclare()
        world_sub.undeclare()
        sub.undeclare()
        sink.close()
    dropped = next(overload)  # the count so far (every subscription is undeclared)
    if dropped:
        view.dropped["overload"] += dropped
    return view
