"""The radial schemes on a polydisperse bed: every particle its own radius.

The scheme benchmark (``bench_schemes``) steps particles of one size, where the exact
path serves them all from one cached propagator class. In a DEM bed with a continuous
size distribution every particle is its own class; beyond the exact path's class cache
``auto`` takes ``ros2`` and batch CVODE, whose cost per node depends on the scheme (the
spectral grid's blocks are dense). This script measures that case:

N particles (2e4; 4e3 with ``--quick``) with radii uniform in [0.5, 3] mm, the paper's
material (rho c = 3e5 J/(m3 K), lambda = 1 W/(m K)), from 700 K in a 350 K gas at
h = 100 W/(m2 K) (Bi 0.05-0.3), ``auto`` at the default rtol, dt = 1 ms, STEPS coupling
steps through ``ParticleSystem.advance`` as a DEM client does. Per scheme and node count:
the wall and CPU time of the first step (the stiff start: ros2) and the median of the
later ones, and the max nodal error at the end against Crank's series for a sample of
particles, in units of the temperature span (350 K). Baseline: FV at 20 nodes in the
same run. Verdict: the linear heat scene's default grid (``DEFAULT_GRID["linear heat"]``)
is at least ten times more accurate than the baseline; its cost ratios are reported beside.

Run ``python -m bench.bench_polydisperse [--quick] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from parscale.server.references_heat import robin_sphere
from parscale.server.scene import DEFAULT_GRID, Scene
from parscale.server.system import ParticleSystem

from bench._common import (
    ROOT,
    Clock,
    format_time,
    limit_threads,
    machine_info,
    make_verdict,
    markdown_table,
    write_results,
)

RHO_C, LAM, H = 3e5, 1.0, 100.0
T0, T_GAS, DT = 700.0, 350.0, 1e-3
GRIDS = (("fv", 20), ("fv", 40), ("spectral", 8), ("spectral", 12))
FULL = {"n": 20_000, "steps": 8, "sample": 64}
QUICK = {"n": 4_000, "steps": 5, "sample": 32}


def run(scheme: str, nodes: int, cfg: dict, radius: np.ndarray, clock: Clock) -> dict:
    """Step the bed on one grid; costs per particle-step and the sample's error."""
    scene = Scene.from_dict(
        {
            "grid": {"scheme": scheme, "nodes": nodes},
            "material": {"density": RHO_C / 300.0, "heat_capacity": 300.0, "conductivity": LAM},
            "boundary": {"kind": "flux", "T_fluid": T_GAS, "h_fluid": H},
        }
    )
    system = ParticleSystem(scene)
    ids = np.arange(radius.size)
    system.add(ids, radius, T0)
    wall, cpu, methods = [], [], []
    for _ in range(cfg["steps"]):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = system.advance(ids, DT)
        wall.append((time.perf_counter() - start) / ids.size)
        cpu.append((time.process_time() - start_cpu) / ids.size)
        methods.append(dict(result.report.methods))
        assert result.ok.all()
    t_end = cfg["steps"] * DT
    sample = np.linspace(0, ids.size - 1, cfg["sample"]).astype(int)
    xi = scene.grid.xi
    error = 0.0
    for i in sample:  # the reference, per particle (not a hot path)
        r = float(radius[i])
        exact = robin_sphere(
            xi, t_end, radius=r, diffusivity=LAM / RHO_C, biot=H * r / LAM, T0=T0, T_env=T_GAS
        )
        error = max(error, float(np.abs(system.store.T[i] - exact).max()))
    row = {
        "scheme": scheme,
        "nodes": nodes,
        "first": {"wall": wall[0], "cpu": cpu[0]},
        "later": {"wall": float(np.median(wall[1:])), "cpu": float(np.median(cpu[1:]))},
        "error": error / (T0 - T_GAS),
        "methods": methods,
    }
    clock.log(
        f"{scheme} {nodes}: first step {format_time(cpu[0])}, later "
        f"{format_time(row['later']['cpu'])} CPU per particle-step, error/span {row['error']:.2e}"
    )
    return row


def verdicts(rows: list[dict]) -> list[dict]:
    """The default heat grid's accuracy against FV at 20 nodes, with the cost ratios."""
    by = {(r["scheme"], r["nodes"]): r for r in rows}
    base, default = by[("fv", 20)], by[DEFAULT_GRID["linear heat"]]
    scheme, nodes = DEFAULT_GRID["linear heat"]
    return [
        make_verdict(
            f"polydisperse bed: the linear heat default grid ({scheme} {nodes}) error / "
            "FV M = 20 error",
            default["error"] / base["error"],
            0.1,
            first_step_cpu_ratio=default["first"]["cpu"] / base["first"]["cpu"],
            later_steps_cpu_ratio=default["later"]["cpu"] / base["later"]["cpu"],
        )
    ]


def report(data: dict, path: Path) -> str:
    info = data["machine"]
    base = next(r for r in data["rows"] if (r["scheme"], r["nodes"]) == ("fv", 20))
    table = [
        [
            r["scheme"],
            r["nodes"],
            f"{r['error']:.2e}",
            format_time(r["first"]["cpu"]),
            f"{r['first']['cpu'] / base['first']['cpu']:.2f}",
            format_time(r["later"]["cpu"]),
            f"{r['later']['cpu'] / base['later']['cpu']:.2f}",
            ", ".join(sorted({m for step in r["methods"] for m in step})),
        ]
        for r in data["rows"]
    ]
    lines = [
        "# Radial schemes on a polydisperse bed",
        "",
        "`" + " ".join(["python -m bench.bench_polydisperse", *data["argv"]]) + "`",
        "",
        f"Machine: {info['cpu']}, load {info['load_average']} at start, "
        f"{data['load_average_end']} at end; commit {info.get('git', 'unknown')}. "
        f"N = {data['config']['n']:g} particles, {data['config']['steps']} steps of 1 ms.",
        "",
        "## Verdicts",
        "",
        *[
            f"- **{'PASS' if v['pass'] else 'FAIL'}** {v['target']}: {v['value']:.3g} "
            f"{v['sense']} {v['limit']:g} (CPU first step x{v['first_step_cpu_ratio']:.2f}, "
            f"later steps x{v['later_steps_cpu_ratio']:.2f} of FV M = 20)"
            for v in data["verdicts"]
        ],
        "",
        markdown_table(
            [
                "scheme",
                "M",
                "error / span",
                "first step CPU",
                "/ FV 20",
                "later steps CPU",
                "/ FV 20",
                "methods",
            ],
            table,
        ),
        "",
    ]
    text = "\n".join(lines)
    path.write_text(text)
    # without the title, headings as bold lines: docs/verification.md includes it
    # (docs/figures/polydisperse/summary.md, copied from a full run)
    body = [f"**{line[3:]}**" if line.startswith("## ") else line for line in lines[2:]]
    (path.parent / "summary.md").write_text("\n".join(body).lstrip("\n"))
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 4e3, fewer steps")
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "bench" / "out" / "polydisperse",
        help="output folder (default bench/out/polydisperse)",
    )
    args = parser.parse_args(argv)
    limit_threads()
    cfg = dict(QUICK if args.quick else FULL)
    clock = Clock()
    args.out.mkdir(parents=True, exist_ok=True)
    info = machine_info(("numpy", "scipy", "parscale"), ROOT)
    clock.log(f"{info['cpu']}, load {info['load_average']} -> {args.out}")
    radius = np.random.default_rng(7).uniform(5e-4, 3e-3, cfg["n"])
    rows = [run(scheme, nodes, cfg, radius, clock) for scheme, nodes in GRIDS]
    verdict_list = verdicts(rows)
    data = {
        "argv": list(argv if argv is not None else sys.argv[1:]),
        "config": cfg,
        "machine": info,
        "rows": rows,
        "load_average_end": os.getloadavg(),
        "wall_s": clock(),
    }
    write_results(args.out / "results.json", data, verdict_list)
    print(report(data, args.out / "report.md"))
    return 0 if all(v["pass"] for v in verdict_list) else 1


if __name__ == "__main__":
    raise SystemExit(main())
