"""Skipping what a scene does not need: a mixed scene, resolved vs auto with an accuracy target.

Half the particles are small (Bi = 1e-3 at h = 100), half large (Bi = 0.5). Driven like a
DEM client (T_fluid changing per particle and step, dt = 1 ms, M = 20): the fully resolved run
(exact propagator for everyone) against ``auto`` with ``solver.accuracy`` = 0.1 K, which lumps
the particles whose predicted error fits. Reports cost per particle-step (min / median / max of
repeats, wall and CPU), the ratio to the resolved run measured in the same run, and the max
difference of T_surface / T_centre / T_mean against the resolved run.

    python bench/bench_skip.py [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from _common import (  # noqa: E402
    Clock,
    format_time,
    machine_info,
    markdown_table,
    summary,
    time_repeats,
)
from parscale.server.scene import Scene  # noqa: E402
from parscale.server.system import ParticleSystem  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
TARGET_RATIO = 0.6
ACCURACY = 0.1


def make(n: int, accuracy: float | None, integrator: str) -> ParticleSystem:
    solver = {"integrator": integrator, **({"accuracy": accuracy} if accuracy else {})}
    scene = Scene.from_dict({"grid": {"nodes": 20},
                             "material": {"density": 1000.0, "heat_capacity": 300.0,
                                          "conductivity": 1.0},
                             "boundary": {"h_fluid": 100.0}, "solver": solver})
    system = ParticleSystem(scene)
    radius = np.where(np.arange(n) % 2 == 0, 1e-5, 5e-3)      # Bi 1e-3 and 0.5
    system.add(np.arange(n), radius, 600.0)
    return system


def drive(systems, n, steps, seed=0):
    """Advance all systems with the same data; return per-system wall/cpu and max deviations."""
    rng = np.random.default_rng(seed)
    ids = np.arange(n)
    data = [{"T_fluid": 600.0 + 5.0 * np.sin(0.01 * k) + rng.normal(0, 0.5, n)}
            for k in range(steps)]
    outs = {}
    for name, system in systems.items():
        def run(system=system):
            for bc in data:
                system.advance(ids, 1e-3, bc, outputs=("T_surface", "T_centre", "T_mean"))
        wall, cpu = time_repeats(run, 1)
        outs[name] = (wall[0], cpu[0], system.outputs(ids, ("T_surface", "T_centre", "T_mean")),
                      dict(system.method_counts))
    return outs


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="N = 1e3, fewer steps")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "skip")
    args = parser.parse_args(argv)
    clock = Clock()
    n, steps, repeats = (1000, 100, 3) if args.quick else (10000, 200, 5)
    walls = {"resolved": [], "auto": []}
    cpus = {"resolved": [], "auto": []}
    dev = 0.0
    methods = {}
    for r in range(repeats):
        systems = {"resolved": make(n, None, "exact"), "auto": make(n, ACCURACY, "auto")}
        for s in systems.values():                  # warm-up: build propagators
            s.advance(np.arange(n), 1e-3, {"T_fluid": 600.0})
        out = drive(systems, n, steps, seed=r)
        for name in walls:
            walls[name].append(out[name][0] / (n * steps))
            cpus[name].append(out[name][1] / (n * steps))
        dev = max(dev, max(np.abs(out["auto"][2][k] - out["resolved"][2][k]).max()
                           for k in out["auto"][2]))
        methods = out["auto"][3]
        clock.log(f"repeat {r + 1}/{repeats}: resolved {format_time(walls['resolved'][-1])}, "
                  f"auto {format_time(walls['auto'][-1])} per particle-step")
    ratio = [a / b for a, b in zip(walls["auto"], walls["resolved"], strict=True)]
    cpu_ratio = [a / b for a, b in zip(cpus["auto"], cpus["resolved"], strict=True)]
    med = summary(ratio)["median"]
    verdict = "PASS" if med <= TARGET_RATIO and dev <= ACCURACY else "FAIL"
    rows = [[name, *(format_time(summary(walls[name])[k]) for k in ("min", "median", "max")),
             format_time(summary(cpus[name])["median"])] for name in walls]
    report = "\n\n".join([
        "# Skipping: mixed scene, resolved vs auto with an accuracy target",
        f"N = {n} (half Bi = 1e-3, half Bi = 0.5), M = 20, dt = 1 ms, {steps} steps x "
        f"{repeats} repeats; solver.accuracy = {ACCURACY} K.",
        markdown_table(["run", "min", "median", "max", "CPU median"], rows),
        f"auto / resolved: median {med:.3f} (wall), {summary(cpu_ratio)['median']:.3f} (CPU); "
        f"target <= {TARGET_RATIO}. Max deviation from the resolved run: {dev:.3g} K "
        f"(target {ACCURACY} K). Methods used by auto: {methods}. **{verdict}**",
        "Machine: " + json.dumps(machine_info(("numpy", "scipy"), ROOT)),
    ])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.md").write_text(report + "\n")
    (args.out / "results.json").write_text(json.dumps(
        {"walls": walls, "cpus": cpus, "ratio": ratio, "max_deviation_K": dev,
         "methods": methods, "verdict": verdict}, indent=1))
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
