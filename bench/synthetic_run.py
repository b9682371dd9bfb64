"""A lockstep recording at scale without running the swarm: the bytes a real run writes.

:func:`synth_run` writes a run directory (``scenario.toml``, ``meta.json``,
``prediction.json``, ``run.mcap``) of a hosted lockstep run: ``n`` agents of
:func:`~driftswarm.schema.formations.write_grid_tree` (``local``) in ``processes`` hosting
processes. It runs the same code a real run does, in one process and without the bus:

- each hosting process's commands come from its own
  :class:`~driftswarm.agents.core.HostController` (the product a ``Host`` evaluates for
  the newest state) and travel as the ``Batch`` it publishes (``host/<h>/cmd``: ids, the
  state's tick and time on every row, age 0, its batch counter);
- the world's side is its :class:`~driftswarm.world.core.Inbox` (each batch decoded with
  ``decode_batch`` as the world decodes it) and :class:`~driftswarm.world.core.TickPolicy`
  (forward Euler, the missing-command policy, saturation);
- the recording goes through :class:`~driftswarm.runtime.recorder.Recorder`, in the
  world's order: the ``joined`` summary event and the ``start`` control, then per tick
  the state blocks ``world/state/<b>`` (the world's own encoding, ``final`` on the last),
  then that tick's batches, and the ``stop`` control at the end.

What differs from a real run: ``log_time`` is a synthetic wall clock (a tick every
``tick_wall_s``, each batch a millisecond after its tick's states) where a real one
has the world's clock; batches are recorded in host order where a real run records them
in arrival order; there are no malformed samples and no info replies in ``meta.json``
(``processes`` lists the hosting processes by index only). The state, the commands and
so the positions are those of a fault-free run of the same scenario: beside real runs
(``driftswarm run --mode lockstep --agents-per-process K``) of 2,000 agents in 8
processes for 100 ticks and of 10,000 agents in 16 processes for 50 ticks,
:func:`check_against` found the same samples per kind and key, of the same sizes, and
every state block and batch byte for byte the same.

Run: ``python -m bench.synthetic_run OUT_DIR [--n 10000] [--processes 16] [--ticks 6000]``, or
``python -m bench.synthetic_run OUT_DIR --check REAL_RUN`` to compare with a real run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from driftswarm.agents.core import HostController
from driftswarm.runtime.recorder import Recorder
from driftswarm.runtime.run_data import Samples
from driftswarm.schema.codec import decode_batch, encode
from driftswarm.schema.formations import write_grid_tree
from driftswarm.schema.keys import Keys, host_blocks
from driftswarm.schema.messages import VERSION, Batch, Control, Event, State
from driftswarm.schema.scenario import load_scenario
from driftswarm.theory.local import local_laws
from driftswarm.theory.model import build_model
from driftswarm.theory.predict import predict
from driftswarm.world.core import Inbox, TickPolicy
from driftswarm.world.dynamics import INTEGRATORS

QUEUE_MAX = 256
"""Samples the recorder may hold queued before the generator waits for it."""


def synth_run(run_dir: Path, n: int = 10_000, processes: int = 16, ticks: int = 6_000,
              seed: int = 0, tick_wall_s: float = 0.04, run_id: str = "synth") -> Path:
    """Write a hosted lockstep run of ``ticks`` ticks (module docstring) to ``run_dir``.

    Parameters
    ----------
    run_dir : Path
        Created; must not hold a run already.
    n : int
        Agents (scenario ids 1 … n, ``write_grid_tree(local=True)``, dt = 0.01 s).
    processes : int
        Hosting processes; each hosts ``ceil(n / processes)`` agents (the last fewer).
    ticks : int
        Ticks simulated; the recording holds ``ticks + 1`` states (``ticks · 0.01`` s).
    seed : int
        The scenario's sensor seed.
    tick_wall_s : float
        Synthetic wall time per tick (s) of ``log_time``.
    run_id : str

    Returns
    -------
    Path
        ``run_dir``.
    """
    run_dir.mkdir(parents=True)
    write_grid_tree(run_dir / "scenario.toml", n, seed=seed, duration=ticks * 0.01, local=True)
    scen = load_scenario(run_dir / "scenario.toml")
    model = build_model(scen)
    (run_dir / "prediction.json").write_text(json.dumps(predict(scen, model).to_json()))
    per = -(-n // processes)
    ids = tuple(scen.ids)
    m, dt = scen.dim, scen.run.dt
    blocks = host_blocks(ids, per)
    index_of = {a: i for i, a in enumerate(ids)}
    laws = local_laws(model, list(ids))
    hosts = [HostController([laws[index_of[a]] for a in b], run_id, index_of,
                            list(scen.faults), scen.run.max_age) for b in blocks]
    owned = [np.array(b, dtype=np.int64) for b in blocks]
    starts = np.cumsum([0, *[len(b) for b in blocks]])
    keys = Keys(run_id)
    inbox = Inbox(ids, m)
    for a in ids:
        inbox.liveliness(a, True)
    policy = TickPolicy(ids, m, scen.run.missing_command == "hold", scen.run.max_speed,
                        INTEGRATORS["euler"])
    wall0 = time.time()
    meta: dict[str, Any] = {
        "run_id": run_id, "scenario": scen.name, "seed": scen.run.seed, "mode": "lockstep",
        "speed": 1.0, "dt": dt, "duration": ticks * dt,
        "missing_command_policy": scen.run.missing_command,
        "command_timeout": scen.run.command_timeout, "max_speed": scen.run.max_speed,
        "integrator": "euler", "started": wall0, "exit_reason": "completed",
        "ids": list(ids), "dim": m, "wire_version": VERSION, "agents_per_process": per,
        "state_blocks": True, "blocks": [list(b) for b in blocks],
        "processes": {f"host/{h}": {} for h in range(len(blocks))},
        "synthetic": "bench.synthetic_run.synth_run"}
    rec = Recorder(run_dir / "run.mcap")

    def write(key: str, payload: bytes, wall: float) -> None:
        while len(rec._queue) > QUEUE_MAX:  # the writer thread is behind: let it drain
            time.sleep(0.002)
        rec.write(key, payload, int(wall * 1e9))

    rec.write(keys.world_events, encode(Event(run_id, "world", "joined", 0.0,
                                              f"{n:,} agents joined",
                                              {"count": n, "wall": wall0})), int(wall0 * 1e9))
    rec.write(keys.world_control, encode(Control(run_id, "start", 0.0, "", 1)), int(wall0 * 1e9))
    p = scen.initial_positions()
    zeros = np.zeros(per)
    for k in range(ticks + 1):
        t = k * dt
        wall = wall0 + k * tick_wall_s
        inbox.begin_tick(k)
        for b, ids_b in enumerate(blocks):
            write(keys.world_state_block(b),
                  encode(State(run_id, k, t, ids_b, p[starts[b]:starts[b + 1]], k == ticks)),
                  wall)
        if k == ticks:
            break
        st = State(run_id, k, t, ids, p)
        for h, ctl in enumerate(hosts):
            ctl.observe(st)
            out = ctl.step(st)
            c = len(out.rows)
            payload = encode(Batch(run_id, h, t, ctl.ids[out.rows], np.full(c, k, np.int64),
                                   np.full(c, t), out.u, zeros[:c], k + 1))
            write(keys.host_cmd(h), payload, wall + 1e-3)
            batch, _dropped = decode_batch(payload, run_id, dim=m, owned=owned[h], dt=dt)
            inbox.batch(batch)
        p = policy.advance(p, inbox._snap(inbox.answered.copy()), dt)
    rec.write(keys.world_control, encode(Control(run_id, "stop", ticks * dt, "completed", 2)),
              int(wall * 1e9))
    meta.update(ended=wall, final_time=ticks * dt, loop_started=wall0,
                loop_wall_s=ticks * tick_wall_s, missing_commands=policy.missing,
                saturated_commands=policy.saturated, dead_agent_ticks=policy.dead_ticks,
                events=[], faults=[], recording_error=None, malformed={"total": 0})
    rec.close(meta)
    (run_dir / "meta.json").write_text(json.dumps(meta))
    return run_dir


def check_against(real: Path, out: Path) -> dict[str, Any]:
    """Write the synthetic twin of a real hosted lockstep run of ``write_grid_tree(local=True)``
    (same agents, processes, ticks and run id) to ``out`` and compare the two recordings.

    Returns
    -------
    dict
        ``kinds``: samples per kind of key (``world/state/<b>``, ``host/<b>/cmd``, …),
        real and synthetic; ``sizes``: (min, max) payload bytes per kind, real and
        synthetic; ``identical`` / ``different``: state-block and batch payloads, key by
        key in order, that are byte for byte the same / not; ``keys_only_real``,
        ``keys_only_synthetic``.
    """
    meta = json.loads((real / "meta.json").read_text())
    scen = load_scenario(real / "scenario.toml")
    per = int(meta["agents_per_process"])
    ticks = round(float(meta["final_time"]) / scen.run.dt)
    synth_run(out, scen.n, -(-scen.n // per), ticks, run_id=meta["run_id"])

    def kind(key: str) -> str:
        parts = key.split("/")[2:]
        return "/".join("<b>" if part.isdigit() else part for part in parts)

    def by_key(d: Path) -> dict[str, list[bytes]]:
        got: dict[str, list[bytes]] = {}
        for key, data, _t, _origin in Samples(d / "run.mcap").records():
            got.setdefault(key, []).append(data)
        return got

    a, b = by_key(real), by_key(out)
    report: dict[str, Any] = {"kinds": {}, "sizes": {}, "identical": 0, "different": 0}
    for name, got in (("real", a), ("synthetic", b)):
        kinds: dict[str, int] = {}
        sizes: dict[str, tuple[int, int]] = {}
        for key, payloads in got.items():
            k = kind(key)
            kinds[k] = kinds.get(k, 0) + len(payloads)
            lo, hi = sizes.get(k, (1 << 62, 0))
            sizes[k] = (min(lo, *map(len, payloads)), max(hi, *map(len, payloads)))
        report["kinds"][name], report["sizes"][name] = kinds, sizes
    for key, payloads in a.items():
        if kind(key) in ("world/state/<b>", "host/<b>/cmd"):
            for x, y in zip(payloads, b.get(key, []), strict=False):
                report["identical" if x == y else "different"] += 1
    report["keys_only_real"] = sorted(set(a) - set(b))
    report["keys_only_synthetic"] = sorted(set(b) - set(a))
    return report


def main() -> None:
    """``python -m bench.synthetic_run OUT_DIR``: write one synthetic run directory (with
    ``--check REAL_RUN``, the twin of a real run, compared with it)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path, help="the run directory to create")
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--processes", type=int, default=16)
    ap.add_argument("--ticks", type=int, default=6_000)
    ap.add_argument("--check", type=Path, metavar="REAL_RUN",
                    help="a real hosted lockstep run of write_grid_tree(local=True): write its "
                         "twin and compare the recordings (--n, --processes, --ticks unused)")
    args = ap.parse_args()
    if args.check is not None:
        print(json.dumps(check_against(args.check, args.out), indent=1))
        return
    t0 = time.perf_counter()
    synth_run(args.out, args.n, args.processes, args.ticks)
    size = (args.out / "run.mcap").stat().st_size
    print(f"{args.out}: {args.ticks} ticks of {args.n:,} agents in {args.processes} "
          f"processes, run.mcap {size / 1e6:.1f} MB, written in "
          f"{time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
