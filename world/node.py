"""The world process: owns the truth, integrates ``ṗ_i = u_i``, records, ends the run.

Lockstep (deterministic): publish tick k, wait for every live agent's command for tick
k (at most ``run.command_timeout`` wall seconds), apply the missing-command policy
to whoever did not answer, step once. Realtime: step at a fixed rate against the wall
clock × ``speed`` with the newest command of each agent; nobody waits for anybody.

Readiness comes from Zenoh liveliness tokens, never from sleeping: the world starts
when every agent's token is up, and learns of deaths from the token's DELETE.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from driftswarm.runtime.proc import RateLimitedLog, identity, setup_logging, versions
from driftswarm.runtime.recording import Recorder
from driftswarm.schema.faults import FAULT_KINDS, Rule
from driftswarm.schema.scenario import Scenario
from driftswarm.schema.wire import (
    Command,
    Control,
    DropCounter,
    Event,
    Info,
    Keys,
    State,
    WireError,
    decode,
    encode,
)
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.world.dynamics import INTEGRATORS, saturate

FloatArray = NDArray[np.float64]

EXIT_OK, EXIT_STARTUP, EXIT_SIGNAL = 0, 3, 4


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


class World:
    """World logic on a given session (it does not own the process)."""

    def __init__(self, cfg: WorldConfig, session: Any, stop: threading.Event) -> None:
        self.cfg = cfg
        self.scen = cfg.scenario
        self.session = session
        self.stop = stop
        self.keys = Keys(cfg.run_id)
        self.cmd_head = self.keys.prefix + "/agent/"
        self.cmd_keys = {self.keys.agent_cmd(a): a for a in cfg.scenario.ids}
        self.log = setup_logging(f"world[{cfg.run_id}]")
        self.rlog = RateLimitedLog(self.log)
        self.ids = tuple(self.scen.ids)
        self.m = self.scen.dim
        self.n = self.scen.n
        self.drops = DropCounter()
        self.cond = threading.Condition()
        self.alive: set[int] = set()
        self.viewer_up = False
        self.ever_alive: set[int] = set()
        self.latest: dict[int, Command] = {}
        self.stalled: set[int] = set()
        self.live_restarts: list[tuple[float, int]] = []
        self.received_at: dict[int, float] = {}
        self.answered: set[int] = set()
        self.current_tick = -1
        self.t = 0.0
        self.missing = 0
        self.dead_ticks = 0
        self.saturated = 0
        self.late_ticks = 0
        self.processes: dict[str, Any] = {}
        self.tick_wall: list[float] = []
        self.closing = False
        self._session_lock = threading.Lock()
        self.t_created = time.monotonic()
        self.events: list[dict[str, Any]] = []
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
        self.recorder = Recorder(cfg.out_dir / "run.mcap")
        self.meta: dict[str, Any] = {}

    # --- callbacks (zenoh threads) ----------------------------------------------------
    def _on_any(self, sample: Any) -> None:
        """Every sample of the run: record it, validate it, take commands from cmd keys.

        Nothing that fails validation is used; it is counted per key, source and reason.
        """
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        self.recorder.write(key, payload)
        agent = self.cmd_keys.get(key)
        if agent is not None:  # the hot path: one command per agent per tick
            self._on_cmd(key, agent, payload)
            return
        k = self.keys
        if key.startswith(self.cmd_head):
            rest = key[len(self.cmd_head):].split("/")
            src = rest[0]
            if not src.isdigit() or int(src) not in self.ids:
                self._drop(key, src, WireError("unknown-agent", f"no agent {src!r}"))
            elif len(rest) == 2 and rest[1] == "cmd":
                self._on_cmd(key, int(src), payload)
            elif len(rest) == 2 and rest[1] == "events":
                self._on_agent_event(key, src, payload)
            else:
                self._drop(key, src, WireError("unknown-key", key))
        elif key == k.world_state:
            self._check(key, "world?", payload, State)
        elif key == k.world_control:
            self._check(key, "world?", payload, Control)
        elif key == k.world_events:
            self._check(key, "world?", payload, Event)
        else:
            self._drop(key, "?", WireError("unknown-key", key))

    def _on_agent_event(self, key: str, src: str, payload: bytes) -> None:
        """Agents announce live faults; a live crash with restart_after is scheduled here."""
        try:
            ev = decode(payload, self.keys.run, Event)
        except WireError as exc:
            self._drop(key, src, exc)
            return
        d = ev.data
        if ev.kind == "fault":
            self.events.append({"t": ev.t, "kind": "fault", "text": ev.text, **d})
            kind = FAULT_KINDS.get(str(d.get("kind")))
            if kind is not None and kind.rule is Rule.DOWN \
                    and isinstance(d.get("restart_after"), int | float):
                with self.cond:
                    self.live_restarts.append((float(d.get("at", ev.t)) + d["restart_after"],
                                               int(src)))

    def _check(self, key: str, src: str, payload: bytes, cls: Any) -> None:
        try:
            decode(payload, self.keys.run, cls, dim=self.m, ids=self.ids)
        except WireError as exc:
            self._drop(key, src, exc)

    def _on_cmd(self, key: str, src: int, payload: bytes) -> None:
        try:
            cmd = decode(payload, self.keys.run, Command, dim=self.m, ids=self.ids)
            if cmd.agent != src:
                raise WireError("source", f"agent {cmd.agent} published under {src}")
        except WireError as exc:
            self._drop(key, str(src), exc)
            return
        with self.cond:
            self.latest[cmd.agent] = cmd
            self.received_at[cmd.agent] = time.monotonic()
            if cmd.tick == self.current_tick:
                self.answered.add(cmd.agent)
                self.stalled.discard(cmd.agent)
                if self._all_answered():
                    self.cond.notify_all()

    def _all_answered(self) -> bool:
        """Every live, non-stalled agent answered the current tick."""
        if len(self.answered) + len(self.stalled) < len(self.alive):
            return False  # cheap necessary condition, checked on every command
        return (self.alive - self.stalled) <= self.answered

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        agent = self.keys.agent_of(str(sample.key_expr))
        if agent is None or agent not in self.ids:
            return
        with self.cond:
            if sample.kind == zenoh.SampleKind.PUT:
                kind = "rejoined" if agent in self.ever_alive else "joined"
                self.alive.add(agent)
                self.ever_alive.add(agent)
                self.stalled.discard(agent)
            else:
                self.alive.discard(agent)
                kind = "left"
            self.cond.notify_all()
        self.event(kind, f"agent {agent} {kind}", {"agent": agent, "wall": time.time()})

    def _on_viewer(self, sample: Any) -> None:
        import zenoh

        with self.cond:
            self.viewer_up = sample.kind == zenoh.SampleKind.PUT
            self.cond.notify_all()

    def _ready(self) -> bool:
        return len(self.alive) >= self.n and (self.viewer_up or not self.cfg.expect_viewer)

    def _drop(self, key: str, src: str, exc: WireError) -> None:
        self.drops.add(key, src, exc.reason)
        self.rlog.warning(f"drop:{key}:{exc.reason}", f"dropped message on {key}: {exc}")

    def _on_info_query(self, query: Any) -> None:
        info = Info(self.keys.run, "world", None, t=self.t, version=versions()["driftswarm"],
                    **identity())
        query.reply(self.keys.world_info, encode(info))

    # --- helpers ---------------------------------------------------------------------
    def event(self, kind: str, text: str, data: dict[str, Any] | None = None) -> None:
        """Publish (and so record) an event."""
        ev = Event(self.keys.run, "world", kind, self.t, text, data or {})
        self.events.append({"t": self.t, "kind": kind, "text": text, **(data or {})})
        with self._session_lock:
            if not self.closing:
                self.session.put(self.keys.world_events, encode(ev))

    def _announce_faults(self, t_prev: float, t: float) -> None:
        """Publish the scheduled faults that start or end in (t_prev, t], and restarts."""
        if not self.scen.faults and not self.live_restarts:
            return
        for f in self.scen.faults:
            if t_prev < f.at <= t:
                self.event("fault", f"{f.describe()} starts", {**f.to_dict(), "phase": "start"})
                if f.info.rule is Rule.DOWN and f.restart_after is None:
                    self.event("fault", f"agent {f.agent} stays down (pinned, u = 0)",
                               {"agent": f.agent, "phase": "pinned"})
            if f.until is not None and t_prev < f.until <= t:
                self.event("fault", f"{f.describe()} ends", {**f.to_dict(), "phase": "end"})
            if f.info.rule is Rule.DOWN and f.restart_after is not None \
                    and t_prev < f.at + f.restart_after <= t:
                self.event("restart", f"agent {f.agent} to be restarted",
                           {"agent": f.agent, "fault_at": f.at})
        with self.cond:
            due = [(tr, a) for tr, a in self.live_restarts if tr <= t]
            self.live_restarts = [(tr, a) for tr, a in self.live_restarts if tr > t]
        for _tr, agent in due:
            self.event("restart", f"agent {agent} to be restarted", {"agent": agent})

    def _write_meta(self, **extra: Any) -> None:
        self.meta.update(extra)
        self.meta["malformed"] = {"total": self.drops.total, "by_key": self.drops.as_list()}
        tmp = self.cfg.out_dir / "meta.json.tmp"
        tmp.write_text(json.dumps(self.meta, indent=2))
        tmp.replace(self.cfg.out_dir / "meta.json")

    def _query_infos(self) -> None:
        """Ask every agent for its pid, host, version and counters, in ONE query (the
        agents answer in parallel; a hundred one-by-one queries cost seconds)."""
        import zenoh

        try:
            replies = self.session.get(f"{self.keys.prefix}/agent/*/info",
                                       target=zenoh.QueryTarget.ALL,
                                       consolidation=zenoh.ConsolidationMode.NONE,
                                       timeout=5.0)
            for reply in replies:
                if reply.ok is None:
                    continue
                key = str(reply.ok.key_expr)
                src = self.keys.agent_of(key)
                try:
                    info = decode(reply.ok.payload.to_bytes(), self.keys.run, Info)
                    if src not in self.ids or info.agent != src:
                        raise WireError("source", f"info of agent {info.agent} under {key}")
                except WireError as exc:
                    self._drop(key, str(src), exc)
                    continue
                self.processes[f"agent/{src}"] = {"pid": info.pid, "host": info.host,
                                                  "version": info.version, **info.extra}
        except Exception as exc:  # a query failure is reported, never fatal
            self.log.warning("info query to the agents failed: %s", exc)
        missing = sorted(a for a in self.alive if f"agent/{a}" not in self.processes)
        if missing:
            self.log.warning("no info from agents %s", missing)

    # --- main ------------------------------------------------------------------------
    def run(self) -> int:
        """Run to completion; returns the exit code."""
        import zenoh

        cfg, scen, keys = self.cfg, self.scen, self.keys
        (cfg.out_dir / "scenario.toml").write_text(scen.source)
        model = build_model(scen)
        (cfg.out_dir / "prediction.json").write_text(json.dumps(predict(scen, model)))
        self.meta = {
            "run_id": keys.run, "scenario": scen.name, "scenario_path": scen.path,
            "seed": scen.run.seed, "mode": cfg.mode, "speed": cfg.speed,
            "dt": scen.run.dt, "duration": cfg.duration or scen.run.duration,
            "missing_command_policy": scen.run.missing_command,
            "command_timeout": scen.run.command_timeout,
            "max_speed": cfg.max_speed if cfg.max_speed is not None else scen.run.max_speed,
            "integrator": cfg.integrator, "versions": versions(), "argv": cfg.argv,
            "processes": self.processes, "started": time.time(), "ended": None,
            "exit_reason": "running", "ids": list(self.ids), "dim": self.m,
            "endpoints": list(cfg.endpoints),
        }
        self.processes["world"] = identity()
        self._write_meta()
        s = self.session
        subs = [
            s.declare_subscriber(keys.everything, self._on_any),
            s.liveliness().declare_subscriber(keys.all_agent_alive, self._on_alive, history=True),
            s.liveliness().declare_subscriber(keys.viewer_alive, self._on_viewer, history=True),
            s.declare_queryable(keys.world_info, self._on_info_query),
        ]
        # the world records its own states as it publishes them, so they are not looped
        # back to its own subscriber (that cost a decode and a callback per tick)
        pub_state = s.declare_publisher(keys.world_state, express=True,
                                        allowed_destination=zenoh.Locality.REMOTE)
        token = s.liveliness().declare_token(keys.world_alive)
        code, reason = EXIT_OK, "completed"
        try:
            deadline = time.monotonic() + scen.run.startup_timeout
            with self.cond:
                while not self.stop.is_set() and not self._ready():
                    left = deadline - time.monotonic()
                    if left <= 0:
                        break
                    self.cond.wait(min(left, 0.2))
                missing = sorted(set(self.ids) - self.alive)
            if self.stop.is_set():
                code, reason = EXIT_SIGNAL, "signal before start"
            elif not missing and not self._ready():
                code, reason = EXIT_STARTUP, "viewer not up"
                print(f"driftswarm world: error: the viewer did not come up within "
                      f"{scen.run.startup_timeout:g} s; the run did not start", file=sys.stderr)
            elif missing:
                code, reason = EXIT_STARTUP, f"agents not up within {scen.run.startup_timeout:g} s"
                self.log.error("%s: %s", reason, ", ".join(map(str, missing)))
                print(f"driftswarm world: error: agents {missing} did not come up within "
                      f"{scen.run.startup_timeout:g} s; the run did not start", file=sys.stderr)
                self.meta["missing_agents"] = missing
            else:
                self.meta["startup_s"] = time.monotonic() - self.t_created
                self._query_infos()
                self.meta["loop_started"] = time.time()  # wall clock of tick 0
                self._write_meta()
                s.put(keys.world_control, encode(Control(keys.run, "start", 0.0)))
                t_loop = time.monotonic()
                reason = self._loop(pub_state)
                self.meta["loop_wall_s"] = time.monotonic() - t_loop
                if cfg.mode == "realtime" and self.meta["loop_wall_s"] > 0:
                    # a world that cannot keep the rate runs as fast as it can: say so
                    self.meta["realtime"] = {
                        "speed": cfg.speed, "late_ticks": self.late_ticks,
                        "achieved_speed": self.t / self.meta["loop_wall_s"]}
                    if self.meta["realtime"]["achieved_speed"] < 0.98 * cfg.speed:
                        self.log.warning("realtime: %d ticks late; achieved speed %.3g "
                                         "(asked %g)", self.late_ticks,
                                         self.meta["realtime"]["achieved_speed"], cfg.speed)
                if not self.stop.is_set():
                    self._query_infos()  # the agents' own drop and fault counters, at the end
                if self.stop.is_set():
                    code = EXIT_SIGNAL
        finally:
            with self._session_lock:
                self.closing = True  # callbacks stop using the session from here on
            s.put(keys.world_control, encode(Control(keys.run, "stop", self.t, reason)))
            token.undeclare()
            for sub in subs:
                sub.undeclare()
            if self.tick_wall:
                tw = np.array(self.tick_wall)
                self.meta["tick_latency_s"] = {
                    "p50": float(np.median(tw)), "p99": float(np.quantile(tw, 0.99)),
                    "mean": float(tw.mean()), "max": float(tw.max()), "count": len(tw)}
            self.meta.update(ended=time.time(), exit_reason=reason, final_time=self.t,
                             missing_commands=self.missing, saturated_commands=self.saturated,
                             dead_agent_ticks=self.dead_ticks, events=self.events,
                             faults=[f.to_dict() for f in scen.faults],
                             recording_error=self.recorder.error)
            self._write_meta()
            self.recorder.close(self.meta)
            if self.recorder.error is not None and self.meta["recording_error"] is None:
                self._write_meta(recording_error=self.recorder.error)  # failed at the end
        return code

    def _loop(self, pub_state: Any) -> str:
        cfg, scen = self.cfg, self.scen
        dt = scen.run.dt
        duration = cfg.duration or scen.run.duration
        n_ticks = round(duration / dt)
        step = INTEGRATORS[cfg.integrator]
        max_speed = cfg.max_speed if cfg.max_speed is not None else scen.run.max_speed
        p = scen.initial_positions()
        hold = scen.run.missing_command == "hold"
        lockstep = cfg.mode == "lockstep"
        u_last = np.zeros((self.n, self.m))
        index = {aid: i for i, aid in enumerate(self.ids)}
        bar = _progress(cfg.progress, n_ticks)
        period = dt / cfg.speed
        wall0 = time.monotonic()
        try:
            for k in range(n_ticks + 1):
                self.t = k * dt
                final = k == n_ticks
                with self.cond:
                    self.current_tick = k
                    self.answered = set()
                self._announce_faults((k - 1) * dt, self.t)
                t_pub = time.perf_counter()
                payload = encode(State(self.keys.run, k, self.t, self.ids, p, final))
                self.recorder.write(self.keys.world_state, payload)
                pub_state.put(payload)
                if final:
                    return "completed"
                if lockstep:
                    with self.cond:
                        ok = self.cond.wait_for(
                            lambda: self.stop.is_set() or self._all_answered(),
                            timeout=scen.run.command_timeout)
                        fresh = set(self.answered)
                        latest = dict(self.latest)
                        alive = set(self.alive)
                        if not ok:
                            # not waited for again until they answer a tick
                            self.stalled |= alive - fresh
                    self.tick_wall.append(time.perf_counter() - t_pub)
                    if not ok:
                        self.rlog.warning("slow", f"tick {k}: no command from "
                                          f"{sorted(set(self.ids) - fresh)} within "
                                          f"{scen.run.command_timeout:g} s; policy "
                                          f"'{scen.run.missing_command}'")
                else:
                    now = time.monotonic()
                    with self.cond:
                        latest = dict(self.latest)
                        alive = set(self.alive)
                        fresh = {a for a, w in self.received_at.items()
                                 if now - w <= scen.run.command_timeout}
                if self.stop.is_set():
                    return "signal"
                u = u_last.copy() if hold else np.zeros((self.n, self.m))
                for aid in self.ids:
                    cmd = latest.get(aid)
                    if aid not in alive:
                        u[index[aid]] = 0.0  # a dead agent's body stays where it is
                        self.dead_ticks += 1
                    elif aid in fresh and cmd is not None:
                        u[index[aid]] = cmd.u
                    else:
                        self.missing += 1
                u, nsat = saturate(u, max_speed)
                self.saturated += nsat
                u_last = u
                p = step(p, u, dt)
                if bar is not None and (k % 20 == 0):
                    bar.update(k - bar.n)
                    bar.set_postfix_str(f"t = {self.t:.2f} s, agents alive "
                                        f"{len(self.alive)}/{self.n}", refresh=False)
                if not lockstep:
                    target = wall0 + (k + 1) * period
                    left = target - time.monotonic()
                    if left < 0:
                        self.late_ticks += 1  # behind the wall clock: no wait this tick
                    elif self.stop.wait(left):
                        return "signal"
        finally:
            if bar is not None:
                bar.close()
        return "completed"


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
    """Run the world on an open session until the run ends or ``stop`` is set."""
    return World(cfg, session, stop).run()
