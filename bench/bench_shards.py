"""A sharded server: throughput at K = 2 against K = 1, the cost of moving particles, a model.

    python -m bench.bench_shards [--quick] [--out DIR]      (default DIR: bench/out/shards)

Three measurements, each against a baseline of the same run:

* **throughput**: a solve-bound reactive scene (the built-in ``wen_reaction`` example:
  porous particle, gas A consuming solid S, rosenbrock, M = 18) with N = 2e4 particles
  (``--quick``: 4e3), held by two DEM clients of N/2 each that step together (``step_start``
  on both, then both results), against ``parscale serve`` (K = 1) and ``mpirun -np 2
  parscale serve`` (K = 2, each DEM rank on its own shard). Blocks of steps alternate
  between the two servers; the throughput is particle-steps per second of wall time,
  and the verdict is the ratio K = 2 / K = 1 (target >= 1.7 on an idle 2-core machine;
  the DEM clients run in this process and need some CPU too).
* **moving particles**: a heat scene (exact) at K = 2, a batch of n particles stepped
  alternately by a client of shard 0 and one of shard 1, so every step moves all n
  particles with their state, against the same client stepping a batch that stays. The
  difference per particle is the cost of a move (us/particle, at the largest n); at n = 1
  it is the latency of a claim (its messages to the home shard and the holder).
* **directory look-up**: ``OwnerDirectory.claim`` of 1e4 ids in a directory of 1e6, in
  this process (ns per id).

From these, a model of a 1e7-particle reactive run coupled to 256 DEM ranks: time per
coupling step against the number of shards K (see docs/cluster.md for its assumptions).
Writes DIR/report.md and DIR/results.json.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from parscale.client import Client
from parscale.client.shards import connect_shard
from parscale.server.shards import OwnerDirectory

from bench._common import (
    Clock,
    limit_threads,
    machine_info,
    make_verdict,
    markdown_table,
    thread_counts,
    write_results,
)
from tests.support.mpi import ShardedServer, mpi_available
from tests.support.server import ServerProcess

HERE = Path(__file__).resolve().parent
#: mode -> (particles of the reactive scene, timed coupling steps per block, blocks)
SIZES = {"quick": (4000, 2, 2), "full": (20000, 3, 3)}
#: batch sizes of the move measurement
MOVE_SIZES = (1, 100, 1000, 10000)
MOVE_STEPS = 15
HEAT_SCENE = """
[grid]
scheme = "fv"
nodes = 12
[material]
density = 2500.0
heat_capacity = 800.0
conductivity = 2.0
[boundary]
T_fluid = 300.0
h_fluid = 150.0
[solver]
integrator = "exact"
"""
DT = 1e-2  # s, the reactive scene's coupling step
#: the model's run: particles, DEM ranks, fraction of particles changing DEM rank per step
MODEL_PARTICLES, MODEL_DEM_RANKS, MODEL_MIGRATING = 10_000_000, 256, 0.01
MODEL_SHARDS = (16, 32, 64, 128, 256)


def _clients(address: str, sharded: bool, n: int) -> list[Client]:
    make = (
        (lambda r: connect_shard(address, r, timeout=600))
        if sharded
        else (lambda r: Client(address, timeout=600))
    )
    clients = [make(r) for r in range(2)]
    for r, c in enumerate(clients):
        ids = np.arange(r * (n // 2), (r + 1) * (n // 2))
        c.add(ids, 5e-4, 300.0)
    return clients


def _coupling_steps(clients: list[Client], n: int, t: float, steps: int) -> tuple[float, float]:
    """``steps`` coupling steps of both clients at once; returns (wall s, new t)."""
    ids = [np.arange(r * (n // 2), (r + 1) * (n // 2)) for r in range(2)]
    start = time.perf_counter()
    for _ in range(steps):
        pending = [
            c.step_start(t, DT, i, outputs=["T_surface"]) for c, i in zip(clients, ids, strict=True)
        ]
        for p in pending:
            p.result()
        t += DT
    return time.perf_counter() - start, t


def _cpu_seconds(pids: list[int]) -> list[float]:
    """User + system CPU time (s) of each process, from /proc (Linux)."""
    import os

    tick = os.sysconf("SC_CLK_TCK")
    out = []
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        out.append((int(fields[11]) + int(fields[12])) / tick)
    return out


def _server_pids(server: ServerProcess) -> list[int]:
    """The serving processes: the server itself, or the ranks mpirun started."""
    pid = server.proc.pid
    children = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        children += [int(c) for c in text]
    ranks = [c for c in children if "parscale.server.cli" in Path(f"/proc/{c}/cmdline").read_text()]
    return sorted(ranks) if ranks else [pid]


def _shard_counters(client: Client) -> list[tuple[float, int]]:
    """(solve_time s, particle_steps) of every shard (one entry for a single server)."""
    stats = client.stats()
    return [(s["solve_time"], s["particle_steps"]) for s in stats.get("shards", [stats])]


def state_bytes(scene_args: list[str] | None = None, scene_toml: str | None = None) -> int:
    """Bytes of one particle's state as it moves between shards (``take_particles``)."""
    from parscale.server import shards as sh
    from parscale.server.case import Case, example_path
    from parscale.server.scene import Scene
    from parscale.server.system import ParticleSystem

    scene = (
        Scene.from_dict(__import__("tomllib").loads(scene_toml))
        if scene_toml
        else Case.from_file(example_path("wen_reaction")).scene
    )
    system = ParticleSystem(scene)
    system.add(np.arange(10), 5e-4, 300.0)
    state = sh.take_particles(system, np.arange(10))
    return sum(a.nbytes for a in sh.state_arrays(state).values()) // 10


def worker(n: int, steps: int) -> None:
    """``--worker``: step n reactive particles in this process; print the timed wall s."""
    from parscale.server.case import Case, example_path
    from parscale.server.system import ParticleSystem

    system = ParticleSystem(Case.from_file(example_path("wen_reaction")).scene)
    ids = np.arange(n)
    system.add(ids, 5e-4, 300.0)
    t = 0.0
    for _ in range(2):  # as the servers: the first steps start the reaction
        system.advance(ids, DT, {}, t=t)
        t += DT
    start = time.perf_counter()
    for _ in range(steps):
        system.advance(ids, DT, {}, t=t)
        t += DT
    print(time.perf_counter() - start, flush=True)


def machine_parallelism(n: int, steps: int, clock: Clock) -> dict:
    """What two cores give this run: one solve alone against two at once (no parscale I/O).

    The same work as a shard's (n particles of the reactive scene), in plain processes; the
    ratio 2 x alone / together is the most any two shards can gain on this machine now.
    """
    import subprocess

    from bench._common import ROOT, module_command

    def run(copies: int) -> float:
        cmd = module_command("bench.bench_shards", "--worker", str(n), str(steps))
        procs = [
            subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
            for _ in range(copies)
        ]
        return max(float(p.communicate()[0].split()[-1]) for p in procs)

    alone, together = run(1), run(2)
    clock.log(f"machine: one solve {alone:.3f} s alone, two at once {together:.3f} s")
    return {"alone_s": alone, "together_s": together, "speedup": 2 * alone / together}


def throughput(n: int, steps: int, blocks: int, tmp: Path, clock: Clock) -> dict:
    """Particle-steps per second at K = 1 and K = 2, blocks interleaved."""
    clock.log(f"throughput: N = {n}, starting K = 1 and K = 2 servers")
    one = ServerProcess(tmp, args=["--example", "wen_reaction"], name="k1", log_level="INFO")
    two = ShardedServer(tmp, 2, args=["--example", "wen_reaction"], name="k2")
    try:
        lanes = {
            "K=1": (one, _clients(one.address, False, n)),
            "K=2": (two, _clients(two.endpoints[0], True, n)),
        }
        t = {k: 0.0 for k in lanes}
        for k, (_, clients) in lanes.items():  # warm-up: the first steps start the reaction
            _, t[k] = _coupling_steps(clients, n, t[k], 2)
            clock.log(f"  {k}: warmed up")
        before = {k: _shard_counters(clients[0]) for k, (_, clients) in lanes.items()}
        pids = {k: _server_pids(server) for k, (server, _) in lanes.items()}
        cpu_before = {k: _cpu_seconds(p) for k, p in pids.items()}
        walls: dict[str, list[float]] = {k: [] for k in lanes}
        for b in range(blocks):
            for k, (_, clients) in lanes.items():
                wall, t[k] = _coupling_steps(clients, n, t[k], steps)
                walls[k].append(wall / steps)
                clock.log(f"  block {b}: {k} {wall / steps:.3f} s per coupling step")
        solve = {}  # per shard: s of integration per particle-step in the timed blocks
        cpu = {}  # per serving process: CPU s per particle-step it served
        for k, (_, clients) in lanes.items():
            after = _shard_counters(clients[0])
            used = [a - b for a, b in zip(_cpu_seconds(pids[k]), cpu_before[k], strict=True)]
            served = [a[1] - b[1] for a, b in zip(after, before[k], strict=True)]
            cpu[k] = [u / max(n_, 1) for u, n_ in zip(used, served, strict=True)]
            solve[k] = [
                (a[0] - b[0]) / max(a[1] - b[1], 1) for a, b in zip(after, before[k], strict=True)
            ]
            for c in clients:
                c.close()
    finally:
        one.stop()
        two.shutdown()
    rate = {k: n / statistics.median(w) for k, w in walls.items()}
    return {
        "particles": n,
        "steps_per_block": steps,
        "blocks": blocks,
        "wall_per_step_s": walls,
        "particle_steps_per_s": rate,
        "solve_per_particle_step_s": solve,
        "cpu_per_particle_step_s": cpu,
        "speedup": rate["K=2"] / rate["K=1"],
    }


def moves(tmp: Path, clock: Clock) -> dict:
    """Step time of a batch that moves between the two shards every step, and of one that stays."""
    clock.log("moving particles: K = 2, heat scene")
    server = ShardedServer(tmp, 2, scene_toml=HEAT_SCENE, name="moves")
    rows = []
    try:
        a, b = (connect_shard(server.endpoints[0], r, timeout=120) for r in range(2))
        first = 0
        for n in MOVE_SIZES:
            moving = np.arange(first, first + n)
            staying = np.arange(first + n, first + 2 * n)
            first += 2 * n
            a.add(np.concatenate([moving, staying]), 1e-3, 800.0)
            t_move, t_stay, t = [], [], 0.0
            for k in range(MOVE_STEPS):
                client = (b, a)[k % 2]  # moving: shard 1, shard 0, shard 1, ...
                start = time.perf_counter()
                client.step(t, 1e-3, moving, outputs=["T_surface"])
                t_move.append(time.perf_counter() - start)
                start = time.perf_counter()
                a.step(t, 1e-3, staying, outputs=["T_surface"])
                t_stay.append(time.perf_counter() - start)
                t += 1e-3
            move, stay = statistics.median(t_move[1:]), statistics.median(t_stay[1:])
            rows.append({"n": n, "move_step_s": move, "stay_step_s": stay})
            clock.log(f"  n = {n}: moving {move * 1e3:.3f} ms, staying {stay * 1e3:.3f} ms")
        a.close()
        b.close()
    finally:
        server.shutdown()
    big = rows[-1]
    return {
        "rows": rows,
        "us_per_particle": (big["move_step_s"] - big["stay_step_s"]) / big["n"] * 1e6,
        "claim_latency_s": rows[0]["move_step_s"] - rows[0]["stay_step_s"],
    }


def directory_lookup(entries: int = 1_000_000, batch: int = 10_000, repeats: int = 20) -> dict:
    """ns per id of ``OwnerDirectory.claim`` and ``lookup`` in a directory of ``entries``."""
    d = OwnerDirectory()
    d.register(np.arange(entries, dtype=np.int64) * 7, 0)
    rng = np.random.default_rng(1)
    claim, lookup = [], []
    for _ in range(repeats):
        ids = rng.choice(entries, batch, replace=False).astype(np.int64) * 7
        start = time.perf_counter()
        d.claim(ids, 1)
        claim.append(time.perf_counter() - start)
        start = time.perf_counter()
        d.lookup(ids)
        lookup.append(time.perf_counter() - start)
    return {
        "entries": entries,
        "batch": batch,
        "claim_ns_per_id": statistics.median(claim) / batch * 1e9,
        "lookup_ns_per_id": statistics.median(lookup) / batch * 1e9,
    }


def model(solve: float, move_us: float, latency: float, lookup_ns: float) -> list[dict]:
    """Time per coupling step of the 1e7-particle, 256-DEM-rank run against K (docs/cluster.md).

    Per shard and step: its N/K particles' solve, the moves of the fraction that changed DEM
    rank (each a claim: one look-up at the home, the state once over MPI), and one claim
    latency per DEM rank it serves whose batch held a newcomer. The shards work in
    parallel; the slowest is the step.
    """
    rows = []
    for k in MODEL_SHARDS:
        per_shard = MODEL_PARTICLES / k
        solve_s = per_shard * solve
        moved = per_shard * MODEL_MIGRATING
        move_s = moved * (move_us * 1e-6 + lookup_ns * 1e-9)
        clients = MODEL_DEM_RANKS / k
        latency_s = clients * latency
        rows.append(
            {
                "shards": k,
                "particles_per_shard": per_shard,
                "solve_s": solve_s,
                "move_s": move_s,
                "latency_s": latency_s,
                "step_s": solve_s + move_s + latency_s,
            }
        )
    return rows


def report(res: dict, path: Path) -> list[dict]:
    tp, mv, dr = res["throughput"], res["moves"], res["directory"]
    verdicts = [
        make_verdict(
            f"throughput of a reactive scene (N = {tp['particles']}) at K = 2 / K = 1",
            tp["speedup"],
            1.7,
            ">=",
            unit="x",
        ),
        make_verdict(
            "K = 2 / K = 1 throughput over what two plain processes gain on this machine now",
            tp["speedup"] / res["machine_parallelism"]["speedup"],
            0.85,
            ">=",
            machine_speedup=res["machine_parallelism"]["speedup"],
        ),
        make_verdict(
            "cost of moving one particle between shards (heat, M = 12)",
            mv["us_per_particle"],
            20.0,
            "<=",
            unit="us/particle",
        ),
        make_verdict(
            "directory claim per id (1e6 entries) / cost of moving a particle",
            dr["claim_ns_per_id"] * 1e-3 / mv["us_per_particle"],
            0.5,
            "<=",
            claim_ns_per_id=dr["claim_ns_per_id"],
        ),
        make_verdict(
            "model: parallel efficiency of 1e7 reactive particles on 256 shards",
            res["model"][-1]["solve_s"] / res["model"][-1]["step_s"],
            0.8,
            ">=",
            step_s=res["model"][-1]["step_s"],
        ),
    ]
    lines = [
        "# Sharded server",
        "",
        f"Mode {res['mode']}; machine: {res['machine'].get('cpu', '?')}, "
        f"{res['machine'].get('usable_cores')} cores; load average at start "
        f"{res['load_start']}, at end {res['load_end']}.",
        "",
        "## Verdicts",
        "",
        *[
            f"- **{'PASS' if v['pass'] else 'FAIL'}** {v['target']}: {v['value']:.4g} "
            f"{v['sense']} {v['limit']:g} {v.get('unit', '')}"
            for v in verdicts
        ],
        "",
        "## Throughput (wall s per coupling step, each block)",
        "",
        markdown_table(
            [
                "lane",
                "blocks",
                "particle-steps/s",
                "solve us per particle-step, each shard",
                "CPU us per particle-step, each process",
            ],
            [
                [
                    k,
                    " ".join(f"{w:.3f}" for w in tp["wall_per_step_s"][k]),
                    f"{tp['particle_steps_per_s'][k]:.0f}",
                    " ".join(f"{x * 1e6:.1f}" for x in tp["solve_per_particle_step_s"][k]),
                    " ".join(f"{x * 1e6:.1f}" for x in tp["cpu_per_particle_step_s"][k]),
                ]
                for k in tp["wall_per_step_s"]
            ],
        ),
        "",
        "A shard whose solve (wall) time per particle-step exceeds its CPU time did not "
        "have a core to itself (the machine's other jobs: see the load above).",
        "",
        f"Two plain processes doing one shard's work each (no server): "
        f"{res['machine_parallelism']['speedup']:.2f}x over one alone (before: "
        f"{res['machine_parallelism']['before']['speedup']:.2f}, after: "
        f"{res['machine_parallelism']['after']['speedup']:.2f}): the most two shards could "
        "gain on this machine during the run.",
        "",
        "## Moving particles between two shards",
        "",
        f"State per particle: {res['state_bytes']['heat']} bytes (heat, M = 12), "
        f"{res['state_bytes']['reactive']} bytes (the reactive scene; the model scales the "
        "cost per particle by this ratio).",
        "",
        markdown_table(
            ["n", "step, moving (ms)", "step, staying (ms)", "difference per particle (us)"],
            [
                [
                    r["n"],
                    f"{r['move_step_s'] * 1e3:.3f}",
                    f"{r['stay_step_s'] * 1e3:.3f}",
                    f"{(r['move_step_s'] - r['stay_step_s']) / r['n'] * 1e6:.2f}",
                ]
                for r in mv["rows"]
            ],
        ),
        "",
        f"Directory of {dr['entries']:.0e} entries: claim {dr['claim_ns_per_id']:.0f} ns/id, "
        f"look-up {dr['lookup_ns_per_id']:.0f} ns/id (batches of {dr['batch']}).",
        "",
        "## Model: 1e7 reactive particles, 256 DEM ranks, 1 % of particles change DEM rank "
        "per coupling step",
        "",
        markdown_table(
            ["K", "particles/shard", "solve (s)", "moves (s)", "claim latency (s)", "step (s)"],
            [
                [
                    r["shards"],
                    f"{r['particles_per_shard']:.0f}",
                    f"{r['solve_s']:.3g}",
                    f"{r['move_s']:.3g}",
                    f"{r['latency_s']:.3g}",
                    f"{r['step_s']:.3g}",
                ]
                for r in res["model"]
            ],
        ),
        "",
    ]
    path.write_text("\n".join(lines), encoding="utf-8")
    return verdicts


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages."""
    import os

    return [round(x, 2) for x in os.getloadavg()]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 4e3, fewer steps")
    parser.add_argument("--worker", nargs=2, type=int, help=argparse.SUPPRESS)
    parser.add_argument(
        "--out",
        type=Path,
        default=HERE / "out" / "shards",
        metavar="DIR",
        help="output directory (default bench/out/shards)",
    )
    args = parser.parse_args(argv)
    if args.worker:
        limit_threads()
        worker(*args.worker)
        return 0
    if not mpi_available():
        print("bench_shards: needs mpirun and mpi4py (pip install 'parscale[mpi]')")
        return 1
    limit_threads()
    mode = "quick" if args.quick else "full"
    n, steps, blocks = SIZES[mode]
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = args.out / "run"
    tmp.mkdir(exist_ok=True)
    clock = Clock()
    info = machine_info(["numpy", "pyzmq", "mpi4py"])
    info["threads"] = thread_counts()
    res = {"mode": mode, "machine": info, "load_start": load_average()}
    before = machine_parallelism(n // 2, steps * blocks, clock)
    res["throughput"] = throughput(n, steps, blocks, tmp, clock)
    after = machine_parallelism(n // 2, steps * blocks, clock)
    res["machine_parallelism"] = {
        "before": before,
        "after": after,
        "speedup": statistics.median([before["speedup"], after["speedup"]]),
    }
    res["moves"] = moves(tmp, clock)
    res["directory"] = directory_lookup()
    heat_bytes, reactive_bytes = state_bytes(scene_toml=HEAT_SCENE), state_bytes()
    res["state_bytes"] = {"heat": heat_bytes, "reactive": reactive_bytes}
    res["model"] = model(
        res["throughput"]["solve_per_particle_step_s"]["K=1"][0],
        res["moves"]["us_per_particle"] * reactive_bytes / heat_bytes,
        res["moves"]["claim_latency_s"],
        res["directory"]["claim_ns_per_id"],
    )
    res["model_assumptions"] = {
        "particles": MODEL_PARTICLES,
        "dem_ranks": MODEL_DEM_RANKS,
        "migrating_per_step": MODEL_MIGRATING,
        "solve": "K = 1's solve time per particle-step of the reactive scene, one core per shard",
        "move": "the heat scene's measured cost per particle moved, scaled by the state bytes",
    }
    res["elapsed_s"] = clock()
    res["load_end"] = load_average()
    verdicts = report(res, args.out / "report.md")
    write_results(args.out / "results.json", res, verdicts)
    for v in verdicts:
        print(f"{'PASS' if v['pass'] else 'FAIL'} {v['target']}: {v['value']:.4g}")
    print(f"wrote {args.out}/report.md, results.json ({clock():.0f} s)")
    return 0 if all(v["pass"] for v in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
