"""The world process: owns the truth, integrates ``ṗ_i = u_i``, records, ends the run.

Lockstep (deterministic): publish tick k, wait for every live agent's command for tick
k (at most ``run.command_timeout`` wall seconds), apply the missing-command policy
to whoever did not answer, step once. Realtime: step at a fixed rate against the wall
clock × ``speed`` with the newest command of each agent; nobody waits for anybody.

Readiness comes from Zenoh liveliness tokens, never from sleeping: the world starts
when every agent's token is up, and learns of deaths from the token's DELETE.

The world publishes its states, control messages and events only to other sessions
(``allowed_destination=REMOTE``) and records each as it publishes it. So any sample
that *arrives* on the world's own keys came from someone else: it is recorded on a
channel marked ``{"origin": "foreign"}`` and counted in meta.json's ``malformed``
(reason ``foreign`` when it decodes, else the decode's reason). A sample on a key
outside the run's layout (unknown key, unknown agent) is counted per key and reason
and recorded on a channel marked ``{"origin": "outside-layout"}`` with its payload cut
to a few bytes (:mod:`driftswarm.runtime.recorder`).

The world is split by subject: :mod:`~driftswarm.world.ingest` (the callbacks: every
sample checked against the key it came on, replays, budgets), :mod:`~driftswarm.world.crashes`
(restarts follow what the world saw), :mod:`~driftswarm.world.budget` (per-identity
budgets), :mod:`~driftswarm.world.handshake` (the processes' infos),
:mod:`~driftswarm.world.metadata` (``meta.json``) and :mod:`~driftswarm.world.core` (the
inbox and one tick's policy); this module runs the loop.

Exit codes: 0 the run completed and was recorded; 2 bad usage or a run directory in use;
3 the agents (or the viewer) did not come up; 4 stopped by a signal; 5 the recording
stopped early (a full disk, say): the run still went on to its end, the recorder said
why, and meta.json holds ``recording_error`` (or, when not even meta.json can be
written, one line on stderr says so).

The run directory is locked (:func:`~driftswarm.runtime.run_dir.lock_run_dir`) for
as long as the world runs: a second world on the same directory refuses to start.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.runtime.proc import RateLimitedLog, identity, say, setup_logging, versions
from driftswarm.runtime.recorder import Recorder
from driftswarm.runtime.run_dir import RunDirBusy, lock_run_dir
from driftswarm.runtime.stats import summarize
from driftswarm.schema.codec import encode
from driftswarm.schema.fault_kinds import Rule
from driftswarm.schema.keys import Keys, host_blocks
from driftswarm.schema.messages import VERSION, Control, Event, Info, State, WireError
from driftswarm.schema.scenario import Scenario
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.world.budget import BUDGETS
from driftswarm.world.core import Inbox, Silence, Snapshot, TickPolicy, id_ranges, missing_report
from driftswarm.world.crashes import CrashLedger
from driftswarm.world.dynamics import INTEGRATORS, BodyDynamics
from driftswarm.world.handshake import check_reply, query_infos
from driftswarm.world.ingest import Ingest
from driftswarm.world.metadata import MetaFile, write_private

FloatArray = NDArray[np.float64]

EXIT_OK, EXIT_USAGE, EXIT_STARTUP, EXIT_SIGNAL, EXIT_RECORDING = 0, 2, 3, 4, 5
JOIN_EVENTS_MAX = 100
"""Up to this many agents, each join before the start is an event of its own; beyond,
one ``joined`` event says how many joined (later joins and every leave stay per agent)."""


@dataclass(frozen=True)
class WorldConfig:
    """What the world needs to run.

    Attributes
    ----------
    scenario : Scenario
    run_id : str
    out_dir : Path
        Run directory (created).
    mode : str
        ``lockstep`` or ``realtime``.
    speed : float
        Realtime: simulation seconds per wall second.
    duration : float or None
        Overrides ``run.duration``.
    max_speed : float or None
        Command saturation (counted).
    integrator : str
        Key of :data:`driftswarm.world.dynamics.INTEGRATORS`.
    progress : bool or None
        Progress bar on stderr; None: only when stderr is a terminal.
    expect_viewer : bool
        Also wait (startup only) for a live viewer's liveliness token, so the view
        holds the whole run. The physics never waits for the viewer after that.
    agents_per_process : int
        How the agents are hosted (:func:`~driftswarm.schema.keys.host_blocks`): hosting
        process h may send batches on ``host/<h>/cmd`` for the agents of block h only.
    argv : list of str
        The command line, for the metadata.
    """

    scenario: Scenario
    run_id: str
    out_dir: Path
    mode: str = "lockstep"
    speed: float = 1.0
    duration: float | None = None
    max_speed: float | None = None
    integrator: str = "euler"
    progress: bool | None = None
    expect_viewer: bool = False
    endpoints: tuple[str, ...] = ()
    argv: list[str] = field(default_factory=list)
    agents_per_process: int = 1


class World:
    """The world on a given session (it does not own the process).

    Its callbacks (:class:`~driftswarm.world.ingest.Ingest`) record every sample,
    validate it and hand commands and liveliness to the
    :class:`~driftswarm.world.core.Inbox`; its loop runs the
    :class:`~driftswarm.world.core.TickPolicy` once per tick and publishes the state.
    """

    def __init__(self, cfg: WorldConfig, session: Any, stop: threading.Event) -> None:
        self.cfg, self.scen, self.session, self.stop = cfg, cfg.scenario, session, stop
        self.keys = Keys(cfg.run_id)
        self.ids = tuple(self.scen.ids)
        self.m, self.n = self.scen.dim, self.scen.n
        self.log = setup_logging(f"world[{cfg.run_id}]")
        self.rlog = RateLimitedLog(self.log)
        self.inbox = Inbox(self.ids, self.m, lockstep=cfg.mode == "lockstep")
        self.crashes = CrashLedger()
        self.silence = Silence()
        self.blocks = host_blocks(self.ids, cfg.agents_per_process)
        self.state_blocks = self.blocks if cfg.agents_per_process > 1 else None
        """With several agents per process, the state is published per block."""
        starts = [0, *np.cumsum([len(b) for b in self.blocks]).tolist()]
        self._block_rows = [slice(a, b) for a, b in itertools.pairwise(starts)]
        self.bodies = BodyDynamics([a.body for a in self.scen.agents], self.m,
                                   self.scen.faults, self.scen._index) \
            if self.scen.has_bodies else None
        self.policy = TickPolicy(self.ids, self.m, self.scen.run.missing_command == "hold",
                                 self.max_speed, self.bodies or INTEGRATORS[cfg.integrator],
                                 raw_rows=None if self.bodies is None else self.bodies.raw_rows)
        self.t = 0.0
        self.late_ticks = 0
        self.tick_wall: list[float] = []
        self.processes: dict[str, Any] = {}
        self.metafile = MetaFile(cfg.out_dir)
        self.closing = False
        self._control_seq = 0
        self.ended = False  # the final state is out: membership changes are the shutdown
        self._session_lock = threading.Lock()
        self.t_created = time.monotonic()
        self._lock_fd = lock_run_dir(cfg.out_dir)  # before anything in it is opened
        try:
            self.recorder = Recorder(cfg.out_dir / "run.mcap")
        except BaseException:
            os.close(self._lock_fd)
            raise
        self.ingest = Ingest(self.scen, self.keys, self.blocks, self.inbox, self.crashes,
                             self.recorder, self.log, self.event, self.duration,
                             JOIN_EVENTS_MAX)
        self.ingest.state_blocks = self.state_blocks
        self.ingest.bodies = self.bodies
        self.drops = self.ingest.drops
        self.events = self.ingest.events

    @property
    def meta(self) -> dict[str, Any]:
        return self.metafile.meta

    @property
    def duration(self) -> float:
        """The run's duration (s): the option, else the scenario's."""
        return float(self.cfg.duration or self.scen.run.duration)

    @property
    def max_speed(self) -> float | None:
        """The command saturation in force (the option, else the scenario's)."""
        return self.cfg.max_speed if self.cfg.max_speed is not None else self.scen.run.max_speed

    def _drop(self, key: str, src: str, exc: WireError) -> None:
        self.ingest._drop(key, src, exc)

    def _on_info_query(self, query: Any) -> None:
        info = Info(self.keys.run, "world", None, t=self.t, version=versions()["driftswarm"],
                    **identity())
        query.reply(self.keys.world_info, encode(info))

    # --- helpers ---------------------------------------------------------------------
    def event(self, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        """Publish (and so record) an event; none once the run has ended.

        With the final state (or the ``stop`` control) the agents exit and their tokens
        go: those leaves are the shutdown, not the run's, and whether one reaches the
        world before its subscribers close is a race, so none is recorded.
        """
        ev = Event(self.keys.run, "world", kind, self.t, text, data or {})
        with self._session_lock:
            if self.closing or self.ended:
                return
            self.events.append({"t": self.t, "kind": kind, "text": text, **(data or {})})
            self._publish(self.keys.world_events, encode(ev))

    def _next_control(self) -> int:
        """The next control message's ``seq`` (1, 2, ...: an agent takes each once)."""
        self._control_seq += 1
        return self._control_seq

    def _publish(self, key: str, payload: bytes) -> None:
        """Record, then put to the other sessions only (never back to this one)."""
        import zenoh

        self.recorder.write(key, payload)
        self.session.put(key, payload, allowed_destination=zenoh.Locality.REMOTE)

    def _announce_faults(self, t_prev: float, t: float) -> None:
        """Publish the scheduled faults that start or end in (t_prev, t], and the
        restarts that are due (:mod:`driftswarm.world.crashes`: only of agents the world
        has seen go down after a crash that was scheduled)."""
        for f in self.scen.faults:
            if t_prev < f.at <= t:
                self.event("fault", f"{f.describe()} starts", {**f.to_dict(), "phase": "start"})
                if f.info.rule is Rule.DOWN:
                    if f.restart_after is None:
                        self.event("fault", f"agent {f.agent} stays down (pinned, u = 0)",
                                   {"agent": f.agent, "phase": "pinned"})
                    else:
                        self.crashes.expect(f.agent, f.at, f.restart_after)
            if f.until is not None and t_prev < f.until <= t:
                self.event("fault", f"{f.describe()} ends", {**f.to_dict(), "phase": "end"})
        due = self.crashes.due(t)
        for agent, crash, fault_at in due:
            self.event("restart", f"agent {agent} to be restarted",
                       {"agent": agent, "crash": crash, "fault_at": fault_at})
        if due and self.cfg.mode == "lockstep":
            self._await_restarts([agent for agent, _, _ in due])

    def _await_restarts(self, agents: list[int]) -> None:
        """Lockstep: the restarted agents rejoin at the tick their restart is due, so a
        run with restarts is as deterministic as one without. The world holds the tick
        (its state is not yet out) until each is up again, at most the scenario's
        ``startup_timeout``; one that is not up by then stays down, and the run goes on."""
        timeout = self.scen.run.startup_timeout
        down = self.inbox.await_rejoin(agents, self.stop, timeout)
        if down and not self.stop.is_set():
            self.log.warning("restart: agent(s) %s not up again within %g s; the run goes "
                             "on without them", id_ranges(self.ids, np.isin(self.ids, down)),
                             timeout)

    def _write_meta(self, **extra: Any) -> bool:
        """Write meta.json (:class:`~driftswarm.world.metadata.MetaFile`); True if written."""
        return self.metafile.write({"total": self.drops.total,
                                    "by_key": self.drops.as_list()}, **extra)

    def _query_infos(self) -> None:
        """Every process's pid, host, version and counters (:mod:`driftswarm.world.handshake`)."""
        query_infos(self._ask, self.keys, self.ids, self.blocks, self.inbox.alive,
                    self.processes, self._drop, self.log)

    def _ask(self, selector: str) -> list[tuple[str, Info]]:
        """The decoded replies to one info query (bad ones dropped and counted)."""
        import zenoh

        out = []
        try:
            replies = self.session.get(selector, target=zenoh.QueryTarget.ALL,
                                       consolidation=zenoh.ConsolidationMode.NONE,
                                       timeout=5.0)
            for reply in replies:
                if reply.ok is None:
                    continue
                key = str(reply.ok.key_expr)
                try:
                    out.append((key, check_reply(key, reply.ok.payload.to_bytes(),
                                                 self.keys.run)))
                except WireError as exc:
                    self._drop(key, "?", exc)
        except Exception as exc:  # a query failure is reported, never fatal
            self.log.warning("info query %s failed: %s", selector, exc)
        return out

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        self.ingest.on_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _on_viewer(self, sample: Any) -> None:
        import zenoh

        self.inbox.viewer(sample.kind == zenoh.SampleKind.PUT)

    # --- main ------------------------------------------------------------------------
    def run(self) -> int:
        """Run to completion; returns the exit code."""
        import zenoh

        keys, s = self.keys, self.session
        self._begin_meta()
        subs = [
            s.declare_subscriber(keys.everything, self.ingest.on_any),
            s.liveliness().declare_subscriber(keys.all_agent_alive, self._on_alive,
                                              history=True),
            s.liveliness().declare_subscriber(keys.all_host_alive, self._on_alive,
                                              history=True),
            s.liveliness().declare_subscriber(keys.viewer_alive, self._on_viewer,
                                              history=True),
            s.declare_queryable(keys.world_info, self._on_info_query),
        ]
        # the world records its own states as it publishes them, so they are not looped
        # back to its own subscriber (that cost a decode and a callback per tick)
        pub_state = [s.declare_publisher(keys.world_state, express=True,
                                         allowed_destination=zenoh.Locality.REMOTE)] \
            if self.state_blocks is None else \
            [s.declare_publisher(keys.world_state_block(b), express=True,
                                 allowed_destination=zenoh.Locality.REMOTE,
                                 congestion_control=zenoh.CongestionControl.BLOCK)
             for b in range(len(self.state_blocks))]
        # BLOCK for the blocks: a tick's blocks leave in a burst, and zenoh's default
        # (DROP) lost some under load, which cost the process that needed it a whole
        # bounded wait
        token = s.liveliness().declare_token(keys.world_alive)
        code, reason = EXIT_OK, "completed"
        try:
            code, reason = self._start_and_loop(pub_state)
        finally:
            with self._session_lock:
                self.closing = True  # callbacks stop using the session from here on
            self._publish(keys.world_control, encode(Control(keys.run, "stop", self.t, reason,
                                                             self._next_control())))
            token.undeclare()
            for sub in subs:
                sub.undeclare()
            try:
                self._end_meta(reason)
            finally:
                os.close(self._lock_fd)
        if code == EXIT_OK and self.recorder.error is not None:
            print(f"driftswarm world: error: the recording stopped early: "
                  f"{self.recorder.error}; the run went on to its end ({reason}) unrecorded "
                  f"(meta.json: recording_error)", file=sys.stderr)
            code = EXIT_RECORDING
        return code

    def _begin_meta(self) -> None:
        """Write the scenario as it runs, the prediction and the first metadata."""
        cfg, scen, keys = self.cfg, self.scen, self.keys
        write_private(cfg.out_dir / "scenario.toml", scen.source)
        model = build_model(scen)
        write_private(cfg.out_dir / "prediction.json",
                      json.dumps(predict(scen, model).to_json()))
        self.meta.update({
            "run_id": keys.run, "scenario": scen.name, "scenario_path": scen.path,
            "seed": scen.run.seed, "mode": cfg.mode, "speed": cfg.speed,
            "dt": scen.run.dt, "duration": cfg.duration or scen.run.duration,
            "missing_command_policy": scen.run.missing_command,
            "command_timeout": scen.run.command_timeout,
            "max_speed": self.max_speed,
            "integrator": cfg.integrator, "versions": versions(), "argv": cfg.argv,
            "processes": self.processes, "started": time.time(), "ended": None,
            "exit_reason": "running", "ids": list(self.ids), "dim": self.m,
            "endpoints": list(cfg.endpoints),
            "wire_version": VERSION, "agents_per_process": cfg.agents_per_process,
            "state_blocks": self.state_blocks is not None,
            "blocks": [list(b) for b in self.blocks],
            "budgets": {k: dataclasses.asdict(v) for k, v in BUDGETS.items()},
        })
        self.processes["world"] = identity()
        self._write_meta()

    def _start_and_loop(self, pub_state: Any) -> tuple[int, str]:
        """Wait for every agent (and the viewer), then run the loop: (exit code, reason)."""
        scen, keys = self.scen, self.keys
        timeout = scen.run.startup_timeout
        n = self.n

        def progress(count: int) -> None:
            say(f"driftswarm world: agents up {count:,}/{n:,}")

        up = self.inbox.await_startup(self.stop, timeout, self.cfg.expect_viewer, progress)
        upset = set(up)
        missing = [a for a in self.ids if a not in upset]
        if self.stop.is_set():
            return EXIT_SIGNAL, "signal before start"
        if missing:
            reason = f"agents not up within {timeout:g} s"
            text = missing_report(self.ids, upset, self.blocks)
            self.log.error("%s: %s", reason, text)
            print(f"driftswarm world: error: {text}, {timeout:g} s after the world started "
                  f"waiting; the run did not start", file=sys.stderr)
            self.meta["missing_agents"] = missing
            return EXIT_STARTUP, reason
        if not self.inbox.ready(self.cfg.expect_viewer):
            print(f"driftswarm world: error: the viewer did not come up within "
                  f"{timeout:g} s; the run did not start", file=sys.stderr)
            return EXIT_STARTUP, "viewer not up"
        self.meta["startup_s"] = time.monotonic() - self.t_created
        self.meta["all_up_wall"] = time.time()
        self.ingest.started = True
        if self.n > JOIN_EVENTS_MAX:
            self.event("joined", f"{self.n:,} agents joined", {"count": self.n,
                                                               "wall": time.time()})
        self._query_infos()
        self.meta["loop_started"] = time.time()  # wall clock of tick 0
        self._write_meta()
        self._publish(keys.world_control, encode(Control(keys.run, "start", 0.0, "",
                                                         self._next_control())))
        t_loop = time.monotonic()
        reason = self._loop(pub_state)
        self.meta["loop_wall_s"] = time.monotonic() - t_loop
        if self.cfg.mode == "realtime" and self.meta["loop_wall_s"] > 0:
            self._note_realtime()
        if self.stop.is_set():
            return EXIT_SIGNAL, reason
        self._query_infos()  # the agents' own drop and fault counters, at the end
        return (EXIT_SIGNAL if self.stop.is_set() else EXIT_OK), reason

    def _note_realtime(self) -> None:
        """A world that cannot keep the rate runs as fast as it can: say so."""
        speed = self.cfg.speed
        self.meta["realtime"] = {"speed": speed, "late_ticks": self.late_ticks,
                                 "achieved_speed": self.t / self.meta["loop_wall_s"]}
        if self.meta["realtime"]["achieved_speed"] < 0.98 * speed:
            self.log.warning("realtime: %d ticks late; achieved speed %.3g (asked %g)",
                             self.late_ticks, self.meta["realtime"]["achieved_speed"], speed)

    def _end_meta(self, reason: str) -> None:
        """The final metadata, and the recording closed with it."""
        if self.tick_wall:
            self.meta["tick_latency_s"] = summarize(self.tick_wall)
        p = self.policy
        self.meta.update(ended=time.time(), exit_reason=reason, final_time=self.t,
                         missing_commands=p.missing, saturated_commands=p.saturated,
                         dead_agent_ticks=p.dead_ticks, events=self.events,
                         faults=[f.to_dict() for f in self.scen.faults],
                         recording_error=self.recorder.error)
        if self.bodies is not None:
            self.meta["body_limited"] = self.bodies.saturated
        self._write_meta()
        self.recorder.close(self.meta)
        if self.recorder.error is not None and self.meta["recording_error"] is None:
            self._write_meta(recording_error=self.recorder.error)  # failed at the end

    def _loop(self, pub_state: Any) -> str:
        """Publish tick k, gather its commands, step; until the end or a signal."""
        cfg, scen = self.cfg, self.scen
        dt = scen.run.dt
        n_ticks = round((cfg.duration or scen.run.duration) / dt)
        p = scen.initial_positions()
        bar = _progress(cfg.progress, n_ticks)
        wall0 = time.monotonic()
        try:
            for k in range(n_ticks + 1):
                self.t = k * dt
                self.inbox.begin_tick(k)
                self._announce_faults((k - 1) * dt, self.t)
                t_pub = time.perf_counter()
                self.ended = k == n_ticks
                self._publish_state(pub_state, k, p, self.ended)
                if self.ended:
                    return "completed"
                if cfg.mode == "lockstep":
                    self.recorder.drain()  # while the agents compute (Recorder.drain)
                snap = self._gather(k, t_pub)
                if self.stop.is_set():
                    return "signal"
                p = self.policy.advance(p, snap, dt)
                if bar is not None and (k % 20 == 0):
                    bar.update(k - bar.n)
                    bar.set_postfix_str(f"t = {self.t:.2f} s, agents alive "
                                        f"{self.inbox.n_alive}/{self.n}", refresh=False)
                if cfg.mode != "lockstep" and self._pace(wall0 + (k + 1) * dt / cfg.speed):
                    return "signal"
        finally:
            if bar is not None:
                bar.close()
        return "completed"

    def _publish_state(self, pubs: list[Any], k: int, p: FloatArray, final: bool) -> None:
        """Tick k's positions: one state, or one per state block (each recorded on its key),
        with the bodies' headings and inner-loop velocities when there are any."""
        bd = self.bodies
        heads, vel = (None, None) if bd is None else (bd.headings(), bd.velocities())
        if self.state_blocks is None:
            payload = encode(State(self.keys.run, k, self.t, self.ids, p, final, heads, vel))
            self.recorder.write(self.keys.world_state, payload)
            pubs[0].put(payload)
            return
        for b, (ids, rows) in enumerate(zip(self.state_blocks, self._block_rows, strict=True)):
            payload = encode(State(self.keys.run, k, self.t, ids, p[rows], final,
                                   None if heads is None else heads[rows],
                                   None if vel is None else vel[rows]))
            self.recorder.write(self.keys.world_state_block(b), payload)
            pubs[b].put(payload)

    def _gather(self, k: int, t_pub: float) -> Snapshot:
        """Tick k's commands: lockstep waits (bounded) for every live agent's answer;
        realtime takes the newest of each."""
        run = self.scen.run
        if self.cfg.mode != "lockstep":
            snap = self.inbox.snapshot(run.command_timeout)
            lost, found = self.silence.update(snap)
            for aid in lost:
                self.event("lost", f"agent {aid}: no command for {run.command_timeout:g} s; "
                           f"policy '{run.missing_command}'", {"agent": aid})
            for aid in found:
                self.event("found", f"agent {aid} heard from again", {"agent": aid})
            return snap
        snap = self.inbox.await_tick(self.stop, run.command_timeout)
        self.tick_wall.append(time.perf_counter() - t_pub)
        if not snap.complete:
            late = ~snap.fresh
            self.rlog.warning("slow", f"tick {k}: no command from {int(late.sum()):,} "
                              f"agents ({id_ranges(self.ids, late)}) within "
                              f"{run.command_timeout:g} s; policy '{run.missing_command}'")
        return snap

    def _pace(self, target: float) -> bool:
        """Realtime: wait for the wall clock to reach ``target``; True if stopped."""
        left = target - time.monotonic()
        if left < 0:
            self.late_ticks += 1  # behind the wall clock: no wait this tick
            return False
        return self.stop.wait(left)


def _progress(enabled: bool | None, n_ticks: int) -> Any:
    """A tqdm bar over ticks when wanted (default: stderr is a terminal): simulation time
    and agents alive, ETA and ticks/s."""
    if enabled is None:
        enabled = sys.stderr.isatty()
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=n_ticks, unit="tick", dynamic_ncols=True, file=sys.stderr,
                desc="sim", bar_format="{desc} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                "ticks [{elapsed}<{remaining}, {rate_fmt}]{postfix}")


def run(cfg: WorldConfig, session: Any, stop: threading.Event) -> int:
    """Run the world on an open session until the run ends or ``stop`` is set.

    A run directory in use by another world: one line on stderr and exit 2.
    """
    try:
        world = World(cfg, session, stop)
    except RunDirBusy as exc:
        print(f"driftswarm world: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return world.run()
