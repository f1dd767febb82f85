"""Cost of ``fix parscale``: a LIGGGHTS run coupled every 10 steps and every step, against
the same run uncoupled.

The bed: a simple cubic lattice of 22^3 = 10648 spheres (r = 0.5 mm, rho = 2500 kg/m^3,
c_p = 800 J/(kg K), spacing 0.99 mm: six contacts each, 1 % overlap) in a periodic box
with no gravity, so the Hertz forces balance and the bed stays put while heat flows from
its hot upper half (600 K) to the cold one (300 K) through the contacts (LIGGGHTS'
thermalConductivity 100 W/(m K)). One LIGGGHTS rank, dt = 1e-5 s, ``run STEPS`` after the
set-up, timed by LIGGGHTS' own "Loop time" of that run (the set-up, where the fix hands
the atoms to the server, is outside it):

* **uncoupled**: the script without the fix line, run by Debian's ``liggghts`` binary
  (LIGGGHTS' own lumped update every step): the baseline;
* **every 10** / **every step**: the same script with ``fix ps all parscale couple_every
  N``, run by ``parscale liggghts`` against a ``parscale serve`` on the same machine (scene:
  12 nodes, the exact integrator, the bed's rho and c_p);
* **every step, no server**: the same at N = 1 with ``--lumped`` (the fix, its callback
  and its arrays, no round trip): what the fix's machinery costs by itself.

Each repeat runs the three one after another (the baseline in the same run as the coupled
ones: the machine is shared, its load changes). Verdicts, from the issue (#22): coupling
every 10 steps adds <= 10 % to the DEM's loop time; coupling every step adds <= one DEM
step's cost per exchange (the loop time at most doubles). Where the time of an exchange
goes: the fix's own record of each exchange's wall time (arrays + round trips, in
``results.npz``), the server's solve time (``stats``), and the rest of the loop time over
the baseline (the per-step accumulation, the callback's entry from C++).

    python -m bench.bench_liggghts [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from bench._common import (
    ROOT,
    Clock,
    limit_threads,
    machine_info,
    make_verdict,
    markdown_table,
    summary,
    write_results,
)

#: Targets of issue #22, as fractions of the uncoupled loop time.
TARGET_EVERY_10 = 0.10
TARGET_EVERY_STEP = 1.0
SIDE = 22  # lattice sites per direction
ENV = {"OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1"}

BED = """atom_style granular
atom_modify map array sort 0 0
communicate single vel yes
units si
boundary p p p
newton off
lattice sc 0.00099
region domain block 0 {side} 0 {side} 0 {side} units lattice
create_box 1 domain
create_atoms 1 box
set group all diameter 0.001 density 2500.
neighbor 0.0002 bin
neigh_modify delay 0
fix m1 all property/global youngsModulus peratomtype 5.e6
fix m2 all property/global poissonsRatio peratomtype 0.45
fix m3 all property/global coefficientRestitution peratomtypepair 1 0.5
fix m4 all property/global coefficientFriction peratomtypepair 1 0.5
fix ftco all property/global thermalConductivity peratomtype 100.
fix ftca all property/global thermalCapacity peratomtype 800.
pair_style gran model hertz tangential history
pair_coeff * *
timestep 1e-5
fix heattransfer all heat/gran/conduction initial_temperature 300.
fix integr all nve/sphere
{fix}thermo 1000
run 0
region hot block INF INF INF INF {half} INF units lattice
set region hot property/atom Temp 600.
run {steps}
"""

SCENE = """[grid]
nodes = 12
[material]
density = 2500.0
heat_capacity = 800.0
conductivity = 1.0
[boundary]
T_fluid = 300.0
h_fluid = 0.0
[solver]
integrator = "exact"
"""

LOOP = re.compile(r"Loop time of ([0-9.eE+-]+) on \d+ procs for (\d+) steps")


def write_script(path: Path, steps: int, couple_every: int | None) -> Path:
    fix = "" if couple_every is None else f"fix ps all parscale couple_every {couple_every}\n"
    path.write_text(BED.format(side=SIDE, half=SIDE // 2, fix=fix, steps=steps))
    return path


def loop_time(log: Path, steps: int) -> float:
    """LIGGGHTS' "Loop time" of the script's last run (of ``steps`` steps), s."""
    found = LOOP.findall(log.read_text())
    if not found or int(found[-1][1]) != steps:
        raise RuntimeError(f"no 'Loop time ... for {steps} steps' in {log}")
    return float(found[-1][0])


def run_uncoupled(work: Path, steps: int) -> float:
    script = write_script(work / "base.in", steps, None)
    log = work / "base.log"
    subprocess.run(
        ["liggghts", "-in", str(script), "-log", str(log), "-screen", "none"],
        cwd=work,
        check=True,
        capture_output=True,
    )
    return loop_time(log, steps)


def run_coupled(work: Path, steps: int, couple_every: int, lumped: bool = False) -> dict:
    """One coupled run against a fresh server: loop time, the fix's exchange times, the
    server's solve time. ``lumped``: no server (``--lumped``: the fix and its callback
    run, LIGGGHTS' own update integrates), the cost of the fix's machinery alone."""
    from parscale.client import Client

    from tests.support.server import ServerProcess

    tag = f"n{couple_every}" + ("-lumped" if lumped else "")
    srv_dir = work / f"srv-{tag}"
    if srv_dir.exists():
        shutil.rmtree(srv_dir)
    srv_dir.mkdir()
    server = (
        None
        if lumped
        else ServerProcess(srv_dir, scene_toml=SCENE, log_level="INFO", new_session=True)
    )
    stats = {"solve_time": 0.0, "transport_time": 0.0}
    try:
        script = write_script(work / f"{tag}.in", steps, couple_every)
        out = work / f"out-{tag}"
        where = ["--lumped"] if lumped else ["--server", server.address]
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "parscale.client.liggghts_cli",
                "liggghts",
                str(script),
                *where,
                "--out",
                str(out),
            ],
            cwd=work,
            capture_output=True,
            text=True,
            env={**os.environ, **ENV},
        )
        if proc.returncode != 0:
            raise RuntimeError(f"parscale liggghts failed:\n{proc.stdout}\n{proc.stderr}")
        if server is not None:
            with Client(server.address) as c:
                stats = c.stats()
    finally:
        if server is not None:
            server.stop()
    r = np.load(out / "results.npz")
    exchanges = r["history_seconds"][r["history_step"] > r["history_step"][0]]
    exchanges = exchanges[-(steps // couple_every) :]
    return {
        "loop": loop_time(out / "log.liggghts", steps),
        "exchanges": int(exchanges.size),
        "exchange_seconds": float(exchanges.sum()),
        "solve_seconds": float(stats["solve_time"]),
        "server_transport_seconds": float(stats["transport_time"]),
        "particles": int(r["ids"].size),
    }


def verdicts(results: dict) -> list[dict]:
    out = []
    for key, target, what in (
        ("every_10", TARGET_EVERY_10, "coupling every 10 steps: added loop time / uncoupled"),
        ("every_step", TARGET_EVERY_STEP, "coupling every step: added loop time / uncoupled"),
    ):
        out.append(
            make_verdict(
                what,
                results[key]["median_overhead"],
                target,
                "<=",
                particles=results["particles"],
                ranks=1,
                baseline="liggghts binary, same script without the fix line, same run",
            )
        )
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "liggghts")
    args = parser.parse_args(argv)
    limit_threads()
    if shutil.which("liggghts") is None:
        print("bench_liggghts: the 'liggghts' binary is missing (apt-get install liggghts)")
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.out / "work"
    work.mkdir(exist_ok=True)
    steps, repeats = (100, 1) if args.quick else (300, 3)
    clock = Clock()
    rows = {"uncoupled": [], "every_10": [], "every_step": [], "every_step_no_server": []}
    for rep in range(repeats):
        rows["uncoupled"].append(run_uncoupled(work, steps))
        rows["every_10"].append(run_coupled(work, steps, 10))
        rows["every_step"].append(run_coupled(work, steps, 1))
        rows["every_step_no_server"].append(run_coupled(work, steps, 1, lumped=True))
        clock.log(
            f"repeat {rep + 1}/{repeats}: uncoupled {rows['uncoupled'][-1]:.3f} s, every 10 "
            f"{rows['every_10'][-1]['loop']:.3f} s, every step "
            f"{rows['every_step'][-1]['loop']:.3f} s ({steps} steps)"
        )
    base = rows["uncoupled"]
    results = {
        "machine": machine_info(["numpy", "pyzmq"]),
        "steps": steps,
        "repeats": repeats,
        "particles": rows["every_10"][0]["particles"],
        "uncoupled_loop": summary(base),
        "dem_step_seconds": summary(base, 1.0 / steps),
    }
    for key in ("every_10", "every_step", "every_step_no_server"):
        runs = rows[key]
        overhead = [(r["loop"] - b) / b for r, b in zip(runs, base, strict=True)]
        n = runs[0]["exchanges"]
        results[key] = {
            "runs": runs,
            "overhead": overhead,
            "median_overhead": summary(overhead)["median"],
            "per_exchange_seconds": summary([r["exchange_seconds"] / n for r in runs]),
            "solve_per_exchange_seconds": summary([r["solve_seconds"] / n for r in runs]),
            "outside_exchange_per_step_seconds": summary(
                [
                    (r["loop"] - b - r["exchange_seconds"]) / steps
                    for r, b in zip(runs, base, strict=True)
                ]
            ),
        }
    table = markdown_table(
        [
            "run",
            "loop time, s (median)",
            "added / uncoupled",
            "per exchange, ms",
            "server solve per exchange, ms",
            "outside exchanges per step, ms",
        ],
        [["uncoupled", f"{results['uncoupled_loop']['median']:.3f}", "", "", "", ""]]
        + [
            [
                key.replace("_", " "),
                f"{summary([r['loop'] for r in results[key]['runs']])['median']:.3f}",
                f"{results[key]['median_overhead']:+.3f}",
                f"{1e3 * results[key]['per_exchange_seconds']['median']:.2f}",
                f"{1e3 * results[key]['solve_per_exchange_seconds']['median']:.2f}",
                f"{1e3 * results[key]['outside_exchange_per_step_seconds']['median']:.3f}",
            ]
            for key in ("every_10", "every_step", "every_step_no_server")
        ],
    )
    found = verdicts(results)
    lines = [
        f"# fix parscale: cost against uncoupled LIGGGHTS ({results['particles']} atoms, "
        f"1 rank, {steps} steps, {repeats} repeats)",
        "",
        f"One DEM step uncoupled: {1e3 * results['dem_step_seconds']['median']:.2f} ms (median).",
        "",
        table,
        "",
        *(
            f"- {v['target']}: {v['value']:+.3f} (limit {v['limit']}) "
            f"**{'PASS' if v['pass'] else 'FAIL'}**"
            for v in found
        ),
        "",
        f"Machine: {results['machine'].get('cpu')}, load average at the end "
        f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores.",
    ]
    report = "\n".join(lines)
    (args.out / "report.md").write_text(report + "\n")
    write_results(args.out / "results.json", results, found)
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
