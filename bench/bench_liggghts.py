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
  12 nodes, the exact integrator, the bed's rho and c_p); the fix's default ``overlap
  yes`` (each exchange collected in the next DEM step);
* **... blocking**: the same with ``overlap no`` (each exchange waited for at once);
* **every step, no server**: the same at N = 1 with ``--lumped`` (the fix, its callback
  and its arrays, no round trip): what the fix's machinery costs by itself.

Each repeat runs them one after another (the baseline in the same repeat as the coupled
ones: the machine is shared, its load changes). Verdicts, from the issue (#22): coupling
every 10 steps adds <= 10 % to the DEM's loop time; coupling every step adds <= one DEM
step's cost per exchange (the loop time at most doubles); medians over the repeats.

CPU seconds, because wall time on a machine shared with other work measures its load:
over the timed run, the CPU time of the LIGGGHTS process (all its threads: the fix
records it from its setup to its post_run) and of the server (``/proc/PID/schedstat``,
sampled every 5 ms and interpolated at the run's start and end); the baseline's from the
same script run through ``libliggghts.so.3`` (what the binary runs) in a Python process
timing its last ``run`` with ``time.process_time``. Reported per DEM step and, as "CPU"
verdicts with the same limits, the coupled runs' CPU (LIGGGHTS process plus server) over
the baseline's: what the coupling costs where no core is free for the server.

Where the time of an exchange goes: the fix's record of each exchange's wall time
(``history_seconds``: sending plus collecting, ``history_wait``: the part spent waiting for
the reply), the server's solve time (``stats``).

    python -m bench.bench_liggghts [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import time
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


def write_script(path: Path, steps: int, couple_every: int | None, overlap: bool = True) -> Path:
    fix = (
        ""
        if couple_every is None
        else f"fix ps all parscale couple_every {couple_every}"
        + ("" if overlap else " overlap no")
        + "\n"
    )
    path.write_text(BED.format(side=SIDE, half=SIDE // 2, fix=fix, steps=steps))
    return path


def loop_time(log: Path, steps: int) -> float:
    """LIGGGHTS' "Loop time" of the script's last run (of ``steps`` steps), s."""
    found = LOOP.findall(log.read_text())
    if not found or int(found[-1][1]) != steps:
        raise RuntimeError(f"no 'Loop time ... for {steps} steps' in {log}")
    return float(found[-1][0])


class CpuSampler:
    """CPU seconds a process has used, sampled every ``interval`` s in a thread
    (``/proc/PID/schedstat``: ns on the CPU), against ``time.monotonic()``."""

    def __init__(self, pid: int, interval: float = 0.005) -> None:
        self.path = Path(f"/proc/{pid}/schedstat")
        self.times: list[float] = []
        self.cpu: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(interval,), daemon=True)
        self._thread.start()

    def _run(self, interval: float) -> None:
        while not self._stop.is_set():
            try:
                cpu = int(self.path.read_text().split()[0]) * 1e-9
            except (OSError, ValueError, IndexError):
                return
            self.times.append(time.monotonic())
            self.cpu.append(cpu)
            self._stop.wait(interval)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def between(self, start: float, end: float) -> float:
        """CPU seconds used between two ``time.monotonic()`` instants (interpolated)."""
        return float(np.interp(end, self.times, self.cpu) - np.interp(start, self.times, self.cpu))


LIBRARY_RUN = """
import json, sys, time
from parscale.client.liggghts import Liggghts
lmp = Liggghts(sys.argv[1] + ".screen", sys.argv[1] + ".log")
lmp.file(sys.argv[2])
cpu, wall = time.process_time(), time.perf_counter()
lmp.command("run " + sys.argv[3])
print(json.dumps({"cpu": time.process_time() - cpu, "wall": time.perf_counter() - wall}))
lmp.close()
"""


def run_uncoupled(work: Path, steps: int) -> dict:
    """The baseline: the ``liggghts`` binary's loop time (s); the CPU seconds of the same
    loop through the library (and its wall time, ``library_loop``)."""
    script = write_script(work / "base.in", steps, None)
    log = work / "base.log"
    subprocess.run(
        ["liggghts", "-in", str(script), "-log", str(log), "-screen", "none"],
        cwd=work,
        check=True,
        capture_output=True,
    )
    text = script.read_text()
    setup = work / "base-setup.in"
    setup.write_text(text[: text.rindex("run ")])
    proc = subprocess.run(
        [sys.executable, "-c", LIBRARY_RUN, str(work / "base-lib"), str(setup), str(steps)],
        cwd=work,
        check=True,
        capture_output=True,
        text=True,
    )
    lib = json.loads(proc.stdout.strip().splitlines()[-1])
    return {
        "loop": loop_time(log, steps),
        "library_loop": lib["wall"],
        "cpu": lib["cpu"],
        "server_cpu": 0.0,
    }


def run_coupled(
    work: Path, steps: int, couple_every: int, lumped: bool = False, overlap: bool = True
) -> dict:
    """One coupled run against a fresh server: loop time, the fix's exchange times, the
    server's solve time, CPU seconds of the LIGGGHTS process (with its launcher) and of
    the server. ``lumped``: no server (``--lumped``: the fix and its callback run,
    LIGGGHTS' own update integrates), the cost of the fix's machinery alone."""
    from parscale.client import Client

    from tests.support.server import ServerProcess

    tag = f"n{couple_every}" + ("-lumped" if lumped else "") + ("" if overlap else "-blocking")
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
    sampler = None if server is None else CpuSampler(server.proc.pid)
    try:
        script = write_script(work / f"{tag}.in", steps, couple_every, overlap)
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
        if sampler is not None:
            sampler.stop()
        if server is not None:
            server.stop()
    r = np.load(out / "results.npz")
    start, end = float(r["last_run_start"]), float(r["last_run_end"])
    last = r["history_step"] > r["history_step"][0]
    exchanges = r["history_seconds"][last][-(steps // couple_every) :]
    wait = r["history_wait"][last][-(steps // couple_every) :]
    return {
        "loop": loop_time(out / "log.liggghts", steps),
        "cpu": float(r["last_run_cpu"]),
        "server_cpu": 0.0 if sampler is None else sampler.between(start, end),
        "exchanges": int(exchanges.size),
        "exchange_seconds": float(exchanges.sum()),
        "wait_seconds": float(wait.sum()),
        "overlapped": int(r["history_overlapped"][last][-(steps // couple_every) :].sum()),
        "solve_seconds": float(stats["solve_time"]),
        "server_transport_seconds": float(stats["transport_time"]),
        "particles": int(r["ids"].size),
    }


def verdicts(results: dict) -> list[dict]:
    out = []
    for key, target, what in (
        ("every_10", TARGET_EVERY_10, "coupling every 10 steps"),
        ("every_step", TARGET_EVERY_STEP, "coupling every step"),
    ):
        for measure, value, baseline in (
            (
                "added loop time / uncoupled",
                results[key]["median_overhead"],
                "liggghts binary, same script without the fix line, same repeat",
            ),
            (
                "added CPU (LIGGGHTS process + server) / uncoupled CPU",
                results[key]["median_cpu_overhead"],
                "CPU seconds per loop step of the liggghts binary, same repeat",
            ),
        ):
            out.append(
                make_verdict(
                    f"{what}: {measure}",
                    value,
                    target,
                    "<=",
                    particles=results["particles"],
                    ranks=1,
                    overlap="yes (default)",
                    baseline=baseline,
                )
            )
    return out


CONFIGS = {  # name: (couple_every, lumped, overlap)
    "every_10": (10, False, True),
    "every_step": (1, False, True),
    "every_10_blocking": (10, False, False),
    "every_step_blocking": (1, False, False),
    "every_step_no_server": (1, True, True),
}


def load() -> float:
    """The 1-minute load average."""
    return os.getloadavg()[0]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="fewer steps and repeats")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "liggghts")
    parser.add_argument(
        "--repeats", type=int, default=None,
        help="repeats of every configuration (default 5, quick 1): the verdicts take the "
        "median of the per-repeat ratios, so more repeats settle a noisy machine",
    )  # fmt: skip
    args = parser.parse_args(argv)
    limit_threads()
    if shutil.which("liggghts") is None:
        print("bench_liggghts: the 'liggghts' binary is missing (apt-get install liggghts)")
        return 2
    args.out = args.out.resolve()  # (LIGGGHTS runs in a work folder: paths must not be relative)
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.out / "work"
    work.mkdir(exist_ok=True)
    steps, repeats = (100, 1) if args.quick else (300, 5)
    repeats = args.repeats or repeats
    clock = Clock()
    rows = {"uncoupled": [], **{key: [] for key in CONFIGS}}
    loads = []
    for rep in range(repeats):
        loads.append(load())
        for key in rows:
            row = (
                run_uncoupled(work, steps)
                if key == "uncoupled"
                else run_coupled(work, steps, *CONFIGS[key])
            )
            for what in ("cpu", "server_cpu"):
                row[f"{what}_per_step"] = row[what] / steps
            rows[key].append(row)
        loads.append(load())
        clock.log(
            f"repeat {rep + 1}/{repeats}: uncoupled {rows['uncoupled'][-1]['loop']:.3f} s, "
            f"every 10 {rows['every_10'][-1]['loop']:.3f} s, every step "
            f"{rows['every_step'][-1]['loop']:.3f} s ({steps} steps), load {loads[-1]:.1f}"
        )
    base = rows["uncoupled"]
    base_cpu = [b["cpu_per_step"] for b in base]
    results = {
        "machine": machine_info(["numpy", "pyzmq"]),
        "steps": steps,
        "repeats": repeats,
        "load_average_1min": loads,
        "particles": rows["every_10"][0]["particles"],
        "uncoupled": base,
        "uncoupled_loop": summary([b["loop"] for b in base]),
        "dem_step_seconds": summary([b["loop"] for b in base], 1.0 / steps),
        "dem_step_cpu_seconds": summary(base_cpu),
    }
    for key in CONFIGS:
        runs = rows[key]
        overhead = [(r["loop"] - b["loop"]) / b["loop"] for r, b in zip(runs, base, strict=True)]
        cpu_overhead = [
            (r["cpu_per_step"] + r["server_cpu_per_step"] - c) / c
            for r, c in zip(runs, base_cpu, strict=True)
        ]
        n = runs[0]["exchanges"]
        results[key] = {
            "runs": runs,
            "overhead": overhead,
            "median_overhead": summary(overhead)["median"],
            "cpu_overhead": cpu_overhead,
            "median_cpu_overhead": summary(cpu_overhead)["median"],
            "cpu_per_step_seconds": summary([r["cpu_per_step"] for r in runs]),
            "server_cpu_per_step_seconds": summary([r["server_cpu_per_step"] for r in runs]),
            "per_exchange_seconds": summary([r["exchange_seconds"] / n for r in runs]),
            "wait_per_exchange_seconds": summary([r["wait_seconds"] / n for r in runs]),
            "solve_per_exchange_seconds": summary([r["solve_seconds"] / n for r in runs]),
            "outside_exchange_per_step_seconds": summary(
                [
                    (r["loop"] - b["loop"] - r["exchange_seconds"]) / steps
                    for r, b in zip(runs, base, strict=True)
                ]
            ),
        }

    def spread(values, scale=1.0, fmt="{:+.3f}"):
        s = summary(values, scale)
        return f"{fmt.format(s['median'])} ({fmt.format(s['min'])} .. {fmt.format(s['max'])})"

    table = markdown_table(
        [
            "run",
            "loop time, s",
            "added / uncoupled (min .. max)",
            "added CPU / uncoupled CPU (min .. max)",
            "CPU per step, ms: LIGGGHTS + server",
            "per exchange, ms (waiting)",
            "server solve per exchange, ms",
        ],
        [
            [
                "uncoupled",
                f"{results['uncoupled_loop']['median']:.3f}",
                "",
                "",
                f"{1e3 * results['dem_step_cpu_seconds']['median']:.2f} + 0",
                "",
                "",
            ]
        ]
        + [
            [
                key.replace("_", " "),
                f"{summary([r['loop'] for r in results[key]['runs']])['median']:.3f}",
                spread(results[key]["overhead"]),
                spread(results[key]["cpu_overhead"]),
                f"{1e3 * results[key]['cpu_per_step_seconds']['median']:.2f} + "
                f"{1e3 * results[key]['server_cpu_per_step_seconds']['median']:.2f}",
                f"{1e3 * results[key]['per_exchange_seconds']['median']:.2f} "
                f"({1e3 * results[key]['wait_per_exchange_seconds']['median']:.2f})",
                f"{1e3 * results[key]['solve_per_exchange_seconds']['median']:.2f}",
            ]
            for key in CONFIGS
        ],
    )
    found = verdicts(results)
    lines = [
        f"# fix parscale: cost against uncoupled LIGGGHTS ({results['particles']} atoms, "
        f"1 rank, {steps} steps, {repeats} repeats)",
        "",
        f"One DEM step uncoupled: {1e3 * results['dem_step_seconds']['median']:.2f} ms wall, "
        f"{1e3 * results['dem_step_cpu_seconds']['median']:.2f} ms CPU (medians).",
        "",
        table,
        "",
        *(
            f"- {v['target']}: {v['value']:+.3f} (limit {v['limit']}) "
            f"**{'PASS' if v['pass'] else 'FAIL'}**"
            for v in found
        ),
        "",
        f"Machine: {results['machine'].get('cpu')}, {os.cpu_count()} cores; 1-minute load "
        f"average {min(loads):.1f} .. {max(loads):.1f} during the runs (above 1: other work "
        "competed for the cores, and the wall-time ratios measure it too).",
    ]
    report = "\n".join(lines)
    (args.out / "report.md").write_text(report + "\n")
    write_results(args.out / "results.json", results, found)
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
