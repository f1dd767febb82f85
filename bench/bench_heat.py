"""Benchmark of the heat scene: cost per particle-step against N, and against accuracy.

The paper's cooled sphere (R = 5 mm, rho = 1000, c = 300, lambda = 1, h = 100, Bi = 0.5,
T0 = 800 K, T_fluid = 300 K), M = 20 nodes, coupling step dt = 1 ms, driven like a DEM
client: ``ParticleSystem.advance(ids, dt, boundary={...})`` every step with the boundary
arrays passed every step. Measured here:

* scaling: seconds per particle-step (wall time of the advance loop / (N * steps)), with
  repeats, for the integrators ``exact``, ``cvode``, ``auto`` and N = 1 ... 1e6 (cvode to
  1e4, auto to 1e5);
* a run with boundary data that change every step and per particle (T_fluid);
* the baseline: the original ParScale's pattern from Python -- one CVODE per particle,
  re-initialised every coupling step, a serial loop over particles, parscale's
  ``HeatConduction.rhs`` for one particle;
* accuracy and work-precision: max node error against Crank's series at t = 1 s for
  M = 10, 20, 40 (CVODE and baseline at rtol 1e-4, 1e-6, 1e-8).

Run ``python -m bench.bench_heat [--quick] [--out DIR]``; see ``bench/README.md``.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from parscale.server.models.heat import HeatConduction
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from sksundae.cvode import CVODE

from bench._common import (
    ALLOCATOR,
    BLAS_THREADS,
    ROOT,
    Clock,
    format_time,
    limit_threads,
    machine_info,
    make_verdict,
    markdown_table,
    module_command,
    summary,
    time_repeats,
    write_results,
)
from tests.support import analytic

HERE = ROOT / "bench"

# -- the case (paper, Table 1) ------------------------------------------------------------
RADIUS, DENSITY, HEAT_CAPACITY, CONDUCTIVITY, H_FLUID = 5e-3, 1000.0, 300.0, 1.0, 100.0
T0, T_FLUID = 800.0, 300.0
DT = 1e-3  # coupling step, s
NODES = 20  # M
DIFFUSIVITY = CONDUCTIVITY / (DENSITY * HEAT_CAPACITY)
BIOT = H_FLUID * RADIUS / CONDUCTIVITY  # 0.5
METHODS = ("exact", "cvode", "auto")
BASELINE = "baseline"

# -- what to run -----------------------------------------------------------------------------
# target: seconds per timed loop (its step count follows from a warm-up step); t_end: end of
# the accuracy runs; n_acc: particles in them (baseline: n_acc_baseline -- it is a serial loop,
# its cost per particle-step does not depend on N).
FULL = dict(
    ns=(1, 10, 100, 1_000, 10_000, 100_000, 1_000_000),
    max_n={"cvode": 10_000, "auto": 100_000},
    baseline_ns=(1, 10, 100),
    repeats=5,
    target=0.4,
    t_end=1.0,
    n_acc=10,
    n_acc_baseline=10,
    wp_nodes=(10, 20, 40),
    wp_rtols=(1e-4, 1e-6, 1e-8),
    n_change=10_000,
    full_repeats=3,
)
QUICK = dict(
    ns=(1, 10, 100, 1_000, 10_000),
    max_n={"cvode": 10_000},
    baseline_ns=(1, 10, 100),
    repeats=3,
    target=0.05,
    t_end=0.2,
    n_acc=10,
    n_acc_baseline=1,
    wp_nodes=(10, 20, 40),
    wp_rtols=(1e-4, 1e-6, 1e-8),
    n_change=10_000,
    full_repeats=1,
)
N_TARGET = 10_000
#: N of the allocator probe (the #6 target's N): the temporaries there are 0.8 MB or more.
N_ALLOCATOR = 100_000
TARGETS = {"exact": 100e-9, "cvode": 1e-6}  # s per particle-step at N = 1e4 (the issue)
#: (method, N, s per particle-step, issue, measurement): every target row of the report.
#: "full run" is the original's own measurement (N = 1e4, 1011 coupling steps from t = 0,
#: the workload behind the quoted 7-11 us); "loop" is the scaling loop right after the start.
TARGET_ROWS = [
    ("exact", N_TARGET, 100e-9, "#2", "full run"),
    ("cvode", N_TARGET, 1e-6, "#2", "full run"),
    ("exact", N_TARGET, 100e-9, "#2", "loop"),
    ("cvode", N_TARGET, 1e-6, "#2", "loop"),
    ("exact", 100_000, 20e-9, "#6", "loop"),
]
#: Coupling steps of the full run: the original measured 10,000 particles over 1011 steps.
FULL_RUN_STEPS = 1011
#: The full run samples the profile (untimed) this many times to give its max error.
FULL_RUN_SAMPLES = 10
#: The original C++ ParScale, measured once on this machine kind: not in this run. Source:
#: bench/REFERENCE.md (copied from reference/parscale-original.md, with its provenance).
ORIGINAL_CPP = {
    "nodes": 25,
    "cost": (7e-6, 11e-6),
    "max_error": 0.039,
    "ladder": [(10, 4e-6, 0.31), (25, 9e-6, 0.039), (40, 10.5e-6, 0.024)],
}


def crank(xi: np.ndarray, t: float) -> np.ndarray:
    """Crank's series for the cooled sphere at nodes ``xi`` and time ``t``, K."""
    return analytic.robin_sphere(
        xi, t, radius=RADIUS, diffusivity=DIFFUSIVITY, biot=BIOT, T0=T0, T_env=T_FLUID
    )


def make_scene(nodes: int, integrator: str, rtol: float = 1e-6, atol: float = 1e-6) -> Scene:
    """The cooled-sphere scene through the same path as a TOML file."""
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": "fv"},  # the original's grid
            "material": {
                "density": DENSITY,
                "heat_capacity": HEAT_CAPACITY,
                "conductivity": CONDUCTIVITY,
            },
            "boundary": {"kind": "flux", "T_fluid": T_FLUID, "h_fluid": H_FLUID},
            "solver": {"integrator": integrator, "rtol": rtol, "atol": atol},
        }
    )


def constant_boundary(n: int) -> dict[str, np.ndarray]:
    """What a DEM client sends every step (LIGGGHTS heatFluid, heatTransCoeff, heatFlux)."""
    return {
        "T_fluid": np.full(n, T_FLUID),
        "h_fluid": np.full(n, H_FLUID),
        "Q_contact": np.zeros(n),
    }


def changing_boundaries(n: int, count: int = 16) -> list[dict[str, np.ndarray]]:
    """``count`` boundary sets whose T_fluid differs per particle and from step to step."""
    phase = np.random.default_rng(1).uniform(0.0, 2 * np.pi, n)
    h, q = np.full(n, H_FLUID), np.zeros(n)
    return [
        {
            "T_fluid": T_FLUID + 50.0 * np.sin(phase + 2 * np.pi * k / count),
            "h_fluid": h,
            "Q_contact": q,
        }
        for k in range(count)
    ]


# -- drivers: the system under test, and the baseline ------------------------------------------
class SystemDriver:
    """A ParticleSystem with N identical particles, stepped like a DEM client does."""

    def __init__(self, method: str, n: int, nodes: int = NODES, rtol: float = 1e-6) -> None:
        self.method = method
        self.system = ParticleSystem(make_scene(nodes, method, rtol))
        self.ids = np.arange(n, dtype=np.int64)
        self.system.add(self.ids, RADIUS, T0)
        self.xi = self.system.scene.grid.xi

    def stepper(self, boundaries: list[dict[str, np.ndarray]]) -> Callable[[int], object]:
        """``step(k)``: one coupling step with boundary set ``k % len(boundaries)``."""
        advance, ids, count = self.system.advance, self.ids, len(boundaries)
        if count == 1:
            boundary = boundaries[0]
            return lambda k: advance(ids, DT, boundary=boundary)
        return lambda k: advance(ids, DT, boundary=boundaries[k % count])

    def state(self) -> tuple[np.ndarray, float]:
        """Node temperatures (N, M) and the particles' time."""
        out = self.system.outputs(self.ids, ("T_profile", "time"))
        return out["T_profile"], float(out["time"].max())

    def particle_steps(self) -> int:
        return self.system.stats()["particle_steps"]

    def info(self) -> dict[str, object]:
        stats = self.system.stats()
        return {"methods": stats["methods"], "counters": stats["counters"]}


class OriginalPattern:
    """The original ParScale's pattern, from Python: the thing the batch methods replace.

    One CVODE (scikit-sundae, BDF, band solver with the tridiagonal bandwidth) per particle,
    re-initialised at every coupling step (BDF restarts at order 1), a serial Python loop
    over the particles, and parscale's ``HeatConduction.rhs`` for one particle. The state is
    the M node temperatures (no surface-flow quadrature, like the original).
    """

    def __init__(
        self,
        n: int,
        nodes: int = NODES,
        rtol: float = 1e-6,
        atol: float = 1e-6,
        linsolver: str = "band",
    ) -> None:
        scene = make_scene(nodes, "cvode", rtol, atol)
        self.model = HeatConduction(scene.grid, scene.material, scene.boundary.kind)
        self.xi = scene.grid.xi
        self.T = np.full((n, nodes), T0)
        self.time = 0.0
        self.steps = 0
        self.bc = [
            {name: np.array([value]) for name, value in scene.boundary.defaults.items()}
            for _ in range(n)
        ]
        options = (
            {"linsolver": "band", "lband": 1, "uband": 1}
            if linsolver == "band"
            else {"linsolver": linsolver}
        )
        self.solvers = [
            CVODE(
                self._rhs_of(p), method="BDF", rtol=rtol, atol=atol, max_num_steps=10000, **options
            )
            for p in range(n)
        ]

    def _rhs_of(self, p: int) -> Callable:
        model, m = self.model, self.model.n_nodes
        radius, bc, scratch = np.array([RADIUS]), self.bc[p], np.empty((1, m))

        def rhs(t: float, y: np.ndarray, yp: np.ndarray) -> None:
            dT, _ = model.rhs(y.reshape(1, m), radius, bc, out=scratch)
            yp[:] = dT[0]

        return rhs

    def advance(self, dt: float, boundary: dict[str, np.ndarray]) -> None:
        """One coupling step of every particle, one after the other."""
        for p, solver in enumerate(self.solvers):
            bc = self.bc[p]
            for name, values in boundary.items():
                bc[name][0] = values[p]
            solver.init_step(0.0, self.T[p])
            result = solver.step(dt, tstop=dt)
            if not result.success:
                raise RuntimeError(f"baseline CVODE failed for particle {p}: {result.message}")
            self.T[p] = result.y
        self.time += dt
        self.steps += 1

    def stepper(self, boundaries: list[dict[str, np.ndarray]]) -> Callable[[int], object]:
        count = len(boundaries)
        return lambda k: self.advance(DT, boundaries[k % count])

    def state(self) -> tuple[np.ndarray, float]:
        return self.T, self.time

    def particle_steps(self) -> int:
        return self.steps * self.T.shape[0]

    def info(self) -> dict[str, object]:
        return {"methods": {BASELINE: self.particle_steps()}, "counters": {}}


def make_driver(method: str, n: int, nodes: int = NODES, rtol: float = 1e-6):
    if method == BASELINE:
        return OriginalPattern(n, nodes, rtol)
    return SystemDriver(method, n, nodes, rtol)


# -- measurements --------------------------------------------------------------------------------
def timed_loop(
    driver,
    n: int,
    boundaries,
    target: float,
    repeats: int,
    min_steps: int = 3,
    max_steps: int = 20_000,
) -> dict[str, object]:
    """Seconds per particle-step of the advance loop: warm up, size the loop, repeat it."""
    step = driver.stepper(boundaries)
    counter = itertools.count()
    step(next(counter))  # first step: propagators, buffers, solver set-up
    start = time.perf_counter()
    step(next(counter))
    estimate = time.perf_counter() - start
    steps = int(min(max(np.ceil(target / max(estimate, 1e-9)), min_steps), max_steps))
    before = driver.particle_steps()

    def run() -> None:
        for _ in range(steps):
            step(next(counter))

    gc.collect()
    gc.disable()
    try:
        wall, cpu = time_repeats(run, repeats)
    finally:
        gc.enable()
    done = driver.particle_steps() - before
    T, _ = driver.state()
    return {
        "n": n,
        "steps": steps,
        "repeats": repeats,
        "wall_s": wall,
        "cpu_s": cpu,
        "per_particle_step": summary(wall, 1.0 / (n * steps)),
        "cpu_per_particle_step": summary(cpu, 1.0 / (n * steps)),
        "all_advanced": bool(done == n * steps * repeats and np.isfinite(T).all()),
        **driver.info(),
    }


def accuracy_run(method: str, nodes: int, rtol: float, n: int, t_end: float) -> dict:
    """Advance to ``t_end`` with constant boundary arrays; error and cost of the whole run."""
    driver = make_driver(method, n, nodes, rtol)
    step = driver.stepper([constant_boundary(n)])
    steps = int(round(t_end / DT))
    gc.collect()
    gc.disable()
    try:
        start, start_cpu = time.perf_counter(), time.process_time()
        for k in range(steps):
            step(k)
        wall = time.perf_counter() - start
        cpu = time.process_time() - start_cpu
    finally:
        gc.enable()
    T, t = driver.state()
    reference = crank(driver.xi, t)
    return {
        "method": method,
        "nodes": nodes,
        "rtol": rtol if method in ("cvode", BASELINE) else None,
        "n": n,
        "steps": steps,
        "t": t,
        "wall_s": wall,
        "per_particle_step": wall / (n * steps),
        "cpu_per_particle_step": cpu / (n * steps),
        "max_error": float(np.abs(T - reference).max()),
        "centre_error": float(np.abs(T[:, 0] - reference[0]).max()),
        "surface_error": float(np.abs(T[:, -1] - reference[-1]).max()),
        "profile": T[0].tolist(),
        "methods": driver.info()["methods"],
    }


def full_run(method: str, n: int) -> dict:
    """The original's measurement: N particles from t = 0 over FULL_RUN_STEPS coupling steps.

    Timed as one loop (the profile is sampled FULL_RUN_SAMPLES times for the max error over
    the run, outside the timed parts); returns wall and CPU per particle-step and the errors
    against Crank's series.
    """
    driver = make_driver(method, n)
    step = driver.stepper([constant_boundary(n)])
    marks = np.linspace(0, FULL_RUN_STEPS, FULL_RUN_SAMPLES + 1).round().astype(int)
    wall = cpu = 0.0
    max_error = 0.0
    gc.collect()
    gc.disable()
    try:
        for a, b in zip(marks[:-1], marks[1:], strict=True):
            start, start_cpu = time.perf_counter(), time.process_time()
            for k in range(a, b):
                step(k)
            wall += time.perf_counter() - start
            cpu += time.process_time() - start_cpu
            T, t = driver.state()
            max_error = max(max_error, float(np.abs(T - crank(driver.xi, t)).max()))
    finally:
        gc.enable()
    T, t = driver.state()
    return {
        "method": method,
        "n": n,
        "steps": FULL_RUN_STEPS,
        "t": t,
        "wall_s": wall,
        "cpu_s": cpu,
        "per_particle_step": wall / (n * FULL_RUN_STEPS),
        "cpu_per_particle_step": cpu / (n * FULL_RUN_STEPS),
        "end_error": float(np.abs(T - crank(driver.xi, t)).max()),
        "max_error": max_error,
        **driver.info(),
    }


def run_full(cfg: dict, clock: Clock) -> list[dict]:
    """:func:`full_run` of every method at N_TARGET, ``full_repeats`` times each."""
    rows = []
    for method in METHODS:
        runs = [full_run(method, N_TARGET) for _ in range(cfg["full_repeats"])]
        row = {
            **runs[-1],
            "per_particle_step": summary([r["per_particle_step"] for r in runs]),
            "cpu_per_particle_step": summary([r["cpu_per_particle_step"] for r in runs]),
            "repeats": len(runs),
        }
        rows.append(row)
        s, c = row["per_particle_step"], row["cpu_per_particle_step"]
        clock.log(
            f"full run {method:8s} N={N_TARGET} x {FULL_RUN_STEPS} steps: median "
            f"{format_time(s['median'])} [{format_time(s['min'])} .. "
            f"{format_time(s['max'])}] per particle-step, CPU {format_time(c['median'])}; "
            f"max error {row['max_error']:.3e} K over the run (ran "
            f"{', '.join(row['methods'])})"
        )
    return rows


def probe(spec: str) -> None:
    """``METHOD:N:TARGET:REPEATS``: print one scaling measurement as JSON (child process)."""
    method, n, target, repeats = spec.split(":")
    n = int(n)
    result = timed_loop(
        make_driver(method, n), n, [constant_boundary(n)], float(target), int(repeats)
    )
    print(
        json.dumps(
            {
                "threads": os.environ.get(BLAS_THREADS, "1"),
                "allocator": ALLOCATOR,
                "per_particle_step": result["per_particle_step"],
                "cpu_per_particle_step": result["cpu_per_particle_step"],
            }
        )
    )


def child_probe(clock: Clock, n: int, cfg: dict, env: dict[str, str], what: str) -> dict | None:
    """The exact path's scaling loop at N = n in a child process with ``env`` changed."""
    out = subprocess.run(
        module_command(
            "bench.bench_heat", "--probe", f"exact:{n}:{cfg['target']}:{cfg['repeats']}"
        ),
        cwd=ROOT,
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=False,
    )
    if out.returncode != 0:
        clock.log(f"{what} probe failed: {out.stderr.strip()[-300:]}")
        return None
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["n"] = n
    clock.log(
        f"exact N={n} with {what}: median "
        f"{format_time(result['per_particle_step']['median'])} per particle-step (CPU "
        f"{format_time(result['cpu_per_particle_step']['median'])})"
    )
    return result


def blas_threads_probe(clock: Clock, n: int, cfg: dict) -> dict | None:
    """The exact path at N = n with the BLAS allowed all cores, in a child process."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    if not cores or cores < 2:
        return None
    return child_probe(clock, n, cfg, {BLAS_THREADS: str(cores)}, f"{cores} BLAS threads")


def allocator_probe(clock: Clock, cfg: dict) -> dict | None:
    """The exact path at N = 1e5 (quick: the largest N) with glibc's allocator defaults."""
    n = N_ALLOCATOR if N_ALLOCATOR in cfg["ns"] else max(cfg["ns"])
    return child_probe(clock, n, cfg, {"PARSCALE_RETAIN_MEMORY": "0"}, "glibc's allocator defaults")


# -- the benchmark --------------------------------------------------------------------------------
def run_scaling(cfg: dict, clock: Clock) -> list[dict]:
    rows = []
    plan = [(m, n) for m in METHODS for n in cfg["ns"] if n <= cfg["max_n"].get(m, n)]
    plan += [(BASELINE, n) for n in cfg["baseline_ns"]]
    for method, n in plan:
        driver = make_driver(method, n)
        result = timed_loop(driver, n, [constant_boundary(n)], cfg["target"], cfg["repeats"])
        result["method"] = method
        rows.append(result)
        s, c = result["per_particle_step"], result["cpu_per_particle_step"]
        clock.log(
            f"scaling {method:8s} N={n:<6d} median {format_time(s['median']):>9s} "
            f"[{format_time(s['min'])} .. {format_time(s['max'])}] per particle-step, "
            f"CPU {format_time(c['median'])} ({result['repeats']} x {result['steps']} "
            f"steps; ran {', '.join(result['methods'])})"
        )
        del driver
    skipped = [
        f"{m} N>{cfg['max_n'][m]}"
        for m in METHODS
        if m in cfg["max_n"] and max(cfg["ns"]) > cfg["max_n"][m]
    ]
    if skipped:
        clock.log(f"skipped: {', '.join(skipped)} (too slow for the time budget)")
    return rows


def run_changing(cfg: dict, clock: Clock) -> list[dict]:
    rows = []
    n = cfg["n_change"]
    boundaries = changing_boundaries(n)
    for method in METHODS:
        driver = make_driver(method, n)
        result = timed_loop(driver, n, boundaries, cfg["target"], cfg["repeats"])
        result["method"] = method
        rows.append(result)
        s, c = result["per_particle_step"], result["cpu_per_particle_step"]
        clock.log(
            f"changing {method:8s} N={n:<6d} median {format_time(s['median']):>9s} "
            f"[{format_time(s['min'])} .. {format_time(s['max'])}] per particle-step, "
            f"CPU {format_time(c['median'])}"
        )
    return rows


def run_work_precision(cfg: dict, clock: Clock) -> list[dict]:
    rows = []
    plan = []
    for nodes in cfg["wp_nodes"]:
        plan += [("exact", nodes, 1e-6), ("auto", nodes, 1e-6)]
        plan += [(m, nodes, r) for m in ("cvode", BASELINE) for r in cfg["wp_rtols"]]
    exact_profile = {}
    for method, nodes, rtol in plan:
        n = cfg["n_acc_baseline"] if method == BASELINE else cfg["n_acc"]
        result = accuracy_run(method, nodes, rtol, n, cfg["t_end"])
        if method == "exact":
            exact_profile[nodes] = np.asarray(result["profile"])
        # time-integration error: against the exact-in-time solution of the same grid
        result["time_error"] = float(
            np.abs(np.asarray(result["profile"]) - exact_profile[nodes]).max()
        )
        rows.append(result)
        label = method + (f" rtol={rtol:.0e}" if result["rtol"] else "")
        clock.log(
            f"accuracy {label:20s} M={nodes:<3d} t={result['t']:.3f} s: max error "
            f"{result['max_error']:.3e} K (time error {result['time_error']:.1e} K), "
            f"{format_time(result['per_particle_step'])} per particle-step "
            f"(N={n}, CPU {format_time(result['cpu_per_particle_step'])})"
        )
    return rows


def median_of(
    rows: list[dict], method: str, n: int, key: str = "per_particle_step"
) -> float | None:
    """Median cost per particle-step of ``method`` at ``n`` (wall, or ``key`` = CPU)."""
    for row in rows:
        if row["method"] == method and row["n"] == n:
            return row[key]["median"]
    return None


def ratios(scaling: list[dict]) -> list[dict]:
    """Baseline / method per N; beyond the baseline's largest N its cost per particle-step
    (a serial loop: linear in N) is carried over from that N (marked ``extrapolated``)."""
    base = {
        r["n"]: (r["per_particle_step"]["median"], r["cpu_per_particle_step"]["median"])
        for r in scaling
        if r["method"] == BASELINE
    }
    largest = max(base)
    out = []
    for row in scaling:
        if row["method"] == BASELINE:
            continue
        n = row["n"]
        if n not in base and n != N_TARGET:
            continue
        b, b_cpu = base.get(n, base[largest])
        cost, cpu = row["per_particle_step"]["median"], row["cpu_per_particle_step"]["median"]
        how = (
            f"measured at N = {n:g} in this run"
            if n in base
            else f"measured at N = {largest:g} in this run and carried over to N = {n:g} "
            "(extrapolated: a serial loop costs the same per particle-step at any N)"
        )
        out.append(
            {
                "method": row["method"],
                "n": n,
                "baseline": b,
                "baseline_cpu": b_cpu,
                "method_cost": cost,
                "method_cpu": cpu,
                "ratio": b / cost,
                "cpu_ratio": b_cpu / cpu,
                "extrapolated": n not in base,
                "baseline_obtained": how,
            }
        )
    return out


# -- outputs ---------------------------------------------------------------------------------------
def plot_scaling(scaling: list[dict], changing: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    fig, ax = plt.subplots(figsize=(10.5, 5.4))
    colours = {"exact": "C0", "cvode": "C1", "auto": "C2", BASELINE: "C3"}
    labels = {
        "exact": "exact (batch)",
        "cvode": "cvode (batch CVODE, band)",
        "auto": "auto (batch)",
        BASELINE: "baseline: one CVODE per particle, Python",
    }
    for method in (*METHODS, BASELINE):
        rows = sorted((r for r in scaling if r["method"] == method), key=lambda r: r["n"])
        if not rows:
            continue
        n = np.array([r["n"] for r in rows])
        med = np.array([r["per_particle_step"]["median"] for r in rows])
        lo = med - np.array([r["per_particle_step"]["min"] for r in rows])
        hi = np.array([r["per_particle_step"]["max"] for r in rows]) - med
        ax.errorbar(
            n,
            med,
            yerr=[lo, hi],
            marker="o",
            ms=5,
            capsize=3,
            color=colours[method],
            label=labels[method],
        )
        cpu = [r["cpu_per_particle_step"]["median"] for r in rows]
        ax.plot(n, cpu, ls="--", lw=0.8, marker="x", ms=4, color=colours[method])
    for row in changing:
        ax.plot(
            row["n"],
            row["per_particle_step"]["median"],
            marker="D",
            ms=8,
            mfc="none",
            color=colours[row["method"]],
            ls="none",
        )
    ax.plot(
        [], [], ls="--", lw=0.8, marker="x", ms=4, color="k", label="CPU time (median), same loops"
    )
    ax.plot(
        [],
        [],
        marker="D",
        mfc="none",
        color="k",
        ls="none",
        label="T_fluid changing every step and per particle (wall)",
    )
    lo_c, hi_c = ORIGINAL_CPP["cost"]
    ax.axhspan(
        lo_c,
        hi_c,
        color="0.6",
        alpha=0.35,
        label="original C++ ParScale, 25 nodes (quoted, not measured)",
    )
    ax.axhline(TARGETS["exact"], color="C0", ls=":", lw=1.2, label="target exact <= 100 ns")
    ax.axhline(TARGETS["cvode"], color="C1", ls=":", lw=1.2, label="target batch CVODE <= 1 us")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: format_time(v)))
    ax.set_xlabel("particles per advance call, N")
    ax.set_ylabel("wall time per particle-step (median, bars: min..max)")
    ax.set_title(f"Cooled sphere, M = {NODES}, dt = 1 ms: cost per particle-step")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def plot_work_precision(rows: list[dict], cfg: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    t_end = cfg["t_end"]

    fig, (ax, ax_t) = plt.subplots(1, 2, figsize=(12.5, 6.8))
    series: dict[tuple[str, float | None], list[dict]] = {}
    for row in rows:
        series.setdefault((row["method"], row["rtol"]), []).append(row)
    base_colour = {"exact": "C0", "auto": "C2"}
    shades = {"cvode": plt.cm.Oranges, BASELINE: plt.cm.Purples}
    rtols = sorted({r["rtol"] for r in rows if r["rtol"]}, reverse=True)
    markers = {10: "o", 20: "s", 40: "^"}
    for (method, rtol), items in series.items():
        items = sorted(items, key=lambda r: r["nodes"])
        if method in shades:
            colour = shades[method](0.45 + 0.5 * rtols.index(rtol) / max(len(rtols) - 1, 1))
            label = f"{'cvode' if method == 'cvode' else 'baseline'} rtol={rtol:.0e}"
        else:
            colour, label = base_colour[method], method
        x = [r["per_particle_step"] for r in items]
        for target, key in ((ax, "max_error"), (ax_t, "time_error")):
            if key == "time_error" and all(r[key] == 0.0 for r in items):
                continue  # exact in time: nothing to plot on a log axis
            y = [r[key] for r in items]
            target.plot(x, y, "-", color=colour, lw=1, label=label)
            for xi, yi, r in zip(x, y, items, strict=True):
                target.plot(xi, yi, markers.get(r["nodes"], "o"), color=colour, ms=6)
    if t_end == 1.0:
        lad = ORIGINAL_CPP["ladder"]
        ax.plot(
            [c for _, c, _ in lad],
            [e for _, _, e in lad],
            "x--",
            color="0.4",
            label="original C++, M = 10/25/40\n(quoted: CPU time, max over the 1 s run)",
        )
    for mnodes, mark in markers.items():
        ax.plot([], [], mark, color="k", ls="none", label=f"M = {mnodes}")
    for target in (ax, ax_t):
        target.set_xscale("log")
        target.set_yscale("log")
        target.xaxis.set_major_formatter(FuncFormatter(lambda v, _: format_time(v)))
        target.xaxis.set_minor_formatter(NullFormatter())
        target.set_xlabel(
            f"wall time per particle-step of the whole run (N = {cfg['n_acc']}; "
            f"baseline N = {cfg['n_acc_baseline']})"
        )
        target.grid(True, which="both", alpha=0.3)
    ax.set_ylabel(f"max |T - Crank series| over nodes at t = {t_end:g} s, K")
    ax.set_title("error against the analytic solution\n(space + time)")
    ax_t.set_ylabel(f"max |T - exact propagator, same M| at t = {t_end:g} s, K")
    ax_t.set_title("time-integration error alone\n(none for exact, and for auto when it ran exact)")
    for target in (ax, ax_t):
        target.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def ns(seconds: float | None) -> str:
    return "-" if seconds is None else format_time(seconds)


def _section_machine(data: dict) -> list[str]:
    cfg, info = data["config"], data["machine"]
    return [
        "# Heat scene benchmark",
        "",
        "`" + " ".join(["python -m bench.bench_heat", *data["argv"]]) + "`",
        "",
        "The paper's cooled sphere (R = 5 mm, rho = 1000 kg/m3, c = 300 J/(kg K), "
        "lambda = 1 W/(m K), h = 100 W/(m2 K), Bi = 0.5, T0 = 800 K, T_fluid = 300 K), "
        f"M = {NODES} nodes, coupling dt = 1 ms, driven like a DEM client: "
        "`ParticleSystem.advance(ids, dt, boundary={T_fluid, h_fluid, Q_contact})` every step, "
        "arrays passed every step, the default outputs returned. Cost per particle-step = "
        "time of the advance loop / (N x steps); each configuration is warmed up (2 steps), "
        f"then the loop is timed {cfg['repeats']} times with the garbage collector off. "
        "**wall** is what the brief asks for (and what a DEM client waits for); **CPU** is "
        "the process CPU time of the same loops, the steadier number on a shared machine.",
        "",
        "## Machine",
        "",
        markdown_table(
            ["", ""],
            [
                ["date", info["date"]],
                ["CPU", info["cpu"]],
                ["cores", f"{info['logical_cores']} logical, {info['usable_cores']} usable"],
                ["platform", info["platform"]],
                ["python", info["python"]],
                *[[k, v] for k, v in info["versions"].items()],
                ["parscale commit", info.get("git", "unknown")],
                ["BLAS threads", ", ".join(f"{k}={v}" for k, v in info["threads"].items())],
                ["allocator", info["allocator"]],
                ["load average (1/5/15 min) at start", _load(info["load_average"])],
                ["load average at end", _load(data["load_average_end"])],
                ["run time", f"{data['wall_s']:.0f} s wall, {data['cpu_s']:.0f} s CPU"],
            ],
            align="ll",
        ),
        "",
        "The machine is shared with other jobs: a load average above the core count, or CPU "
        "time well below wall time, means the neighbours took CPU and wall times are "
        "inflated. Targets are judged on the median.",
        "",
    ]


def _load(load) -> str:
    return "-" if not load else " / ".join(f"{v:.2f}" for v in load)


def heat_verdicts(data: dict) -> list[dict]:
    """The issue targets as machine-readable verdicts (rows not measured in this run, such
    as N = 1e5 in a quick run, are left out and named in the report's table)."""
    out = []
    for method, n, limit, issue, measurement in TARGET_ROWS:
        source = data["full"] if measurement == "full run" else data["scaling"]
        for key, what in (("per_particle_step", "wall"), ("cpu_per_particle_step", "CPU")):
            value = median_of(source, method, n, key)
            if value is not None:
                out.append(
                    make_verdict(
                        f"{method}, N = {n:g}, {measurement}: {what} time per "
                        f"particle-step (issue {issue})",
                        value,
                        limit,
                        unit="s",
                    )
                )
    return out


def _section_targets(scaling: list[dict], full: list[dict]) -> list[str]:
    rows = []
    for method, n, limit, issue, measurement in TARGET_ROWS:
        source = full if measurement == "full run" else scaling
        wall = median_of(source, method, n)
        cpu = median_of(source, method, n, "cpu_per_particle_step")
        verdict = "not measured" if wall is None else "PASS" if wall <= limit else "FAIL"
        cpu_verdict = "-" if cpu is None else "PASS" if cpu <= limit else "FAIL"
        rows.append(
            [
                method,
                f"{n:g}",
                issue,
                measurement,
                f"<= {format_time(limit)}",
                ns(wall),
                "-" if wall is None else f"{wall / limit:.3g}x",
                verdict,
                ns(cpu),
                cpu_verdict,
            ]
        )
    return [
        "## Targets (from the issues)",
        "",
        f"**full run**: the original's own measurement, N = {N_TARGET:g} particles over "
        f"{FULL_RUN_STEPS} coupling steps from t = 0 (the workload behind its quoted 7-11 "
        "us), timed as one loop; the #2 targets are judged on it. **loop**: the scaling "
        "loop below, a few steps right after the start, where CVODE still takes an "
        "internal step at most coupling steps (later it steps past several coupling times "
        "and interpolates back).",
        "",
        markdown_table(
            [
                "method",
                "N",
                "issue",
                "measured on",
                "target",
                "wall (median)",
                "wall / target",
                "verdict",
                "CPU (median)",
                "on CPU time",
            ],
            rows,
        ),
        "",
    ]


def _section_full(data: dict) -> list[str]:
    rows = []
    for r in data["full"]:
        s, c = r["per_particle_step"], r["cpu_per_particle_step"]
        rows.append(
            [
                r["method"],
                ns(s["min"]),
                ns(s["median"]),
                ns(s["max"]),
                ns(c["median"]),
                f"{r['max_error']:.3e}",
                f"{r['end_error']:.3e}",
                r["repeats"],
                ", ".join(f"{k} {v}" for k, v in r["methods"].items()),
            ]
        )
    lo_c, hi_c = ORIGINAL_CPP["cost"]
    return [
        "## Full run: the original's measurement",
        "",
        f"N = {N_TARGET:g}, {FULL_RUN_STEPS} coupling steps from t = 0 with constant "
        f"boundary arrays; cost per particle-step = time of the whole loop / (N x "
        f"{FULL_RUN_STEPS}); max error = max over nodes and {FULL_RUN_SAMPLES} sample "
        "times (sampling not timed) of |T - Crank series|. The original C++ (quoted): "
        f"{format_time(lo_c)} - {format_time(hi_c)} CPU per particle-step, max error "
        f"{ORIGINAL_CPP['max_error']} K at {ORIGINAL_CPP['nodes']} nodes.",
        "",
        markdown_table(
            [
                "method",
                "min",
                "median",
                "max",
                "CPU",
                "max error over the run, K",
                "error at the end, K",
                "repeats",
                "particle-steps by method",
            ],
            rows,
        ),
        "",
    ]


def _section_scaling(scaling: list[dict]) -> list[str]:
    methods = [*METHODS, BASELINE]
    pivot = []
    for n in sorted({r["n"] for r in scaling}):
        cells = []
        for m in methods:
            wall = median_of(scaling, m, n)
            cpu = median_of(scaling, m, n, "cpu_per_particle_step")
            cells.append("-" if wall is None else f"{ns(wall)} ({ns(cpu)})")
        pivot.append([f"{n:g}", *cells])
    long_rows = []
    for r in scaling:
        s, c = r["per_particle_step"], r["cpu_per_particle_step"]
        ran = ", ".join(f"{k} {v}" for k, v in r["methods"].items())
        long_rows.append(
            [
                r["method"],
                f"{r['n']:g}",
                ns(s["min"]),
                ns(s["median"]),
                ns(s["max"]),
                ns(c["median"]),
                f"{r['repeats']} x {r['steps']}",
                ran,
                "yes" if r["all_advanced"] else "NO",
            ]
        )
    return [
        "## Cost per particle-step against N",
        "",
        "Median wall time (median CPU time in parentheses):",
        "",
        markdown_table(["N", *methods], pivot),
        "",
        "Long form (wall min / median / max, CPU median, loop size, particle-steps each "
        "method did -- `auto` reports its choice):",
        "",
        markdown_table(
            [
                "method",
                "N",
                "min",
                "median",
                "max",
                "CPU",
                "repeats x steps",
                "particle-steps by method",
                "all ok",
            ],
            long_rows,
            align="llrrrrrll",
        ),
        "",
    ]


def _section_ratios(data: dict) -> list[str]:
    scaling = data["scaling"]
    lo_c, hi_c = ORIGINAL_CPP["cost"]
    rows = [
        [
            r["method"],
            f"{r['n']:g}" + (" (baseline extrapolated)" if r["extrapolated"] else ""),
            ns(r["baseline"]),
            ns(r["method_cost"]),
            f"{r['ratio']:.3g}",
            f"{r['cpu_ratio']:.3g}",
        ]
        for r in data["ratios"]
    ]
    cpp_rows = []
    for method in METHODS:
        cost = median_of(scaling, method, N_TARGET)
        cpu = median_of(scaling, method, N_TARGET, "cpu_per_particle_step")
        if cost:
            cpp_rows.append(
                [
                    method,
                    ns(cost),
                    f"{lo_c / cost:.3g} - {hi_c / cost:.3g}",
                    ns(cpu),
                    f"{lo_c / cpu:.3g} - {hi_c / cpu:.3g}",
                ]
            )
    return [
        "## Baseline / method",
        "",
        "Baseline = the original ParScale's pattern from Python: one scikit-sundae CVODE per "
        "particle (BDF, band solver with the tridiagonal bandwidth, rtol = atol = 1e-6 like "
        "the scene), re-initialised every coupling step, a serial loop over particles, "
        "parscale's `HeatConduction.rhs` for one particle. A serial loop costs the same per "
        f"particle-step at any N, so at N = {N_TARGET:g} the baseline's cost is carried over "
        "from its largest measured N (marked *).",
        "",
        markdown_table(
            [
                "method",
                "N",
                "baseline (wall)",
                "method (wall)",
                "baseline / method (wall)",
                "(CPU)",
            ],
            rows,
        ),
        "",
        "Context, quoted from bench/REFERENCE.md (not measured in this run): the original "
        f"C++ ParScale costs {format_time(lo_c)} - {format_time(hi_c)} CPU per particle-step "
        f"at {ORIGINAL_CPP['nodes']} nodes (linear in the particle count), max error "
        f"{ORIGINAL_CPP['max_error']} K over 1 s.",
        "",
        markdown_table(
            [
                f"method, N = {N_TARGET:g}",
                "wall",
                "C++ (quoted) / wall",
                "CPU",
                "C++ (quoted) / CPU",
            ],
            cpp_rows,
        ),
        "",
    ]


def _section_changing(data: dict) -> list[str]:
    rows = []
    for r in data["changing"]:
        s, c = r["per_particle_step"], r["cpu_per_particle_step"]
        const = median_of(data["scaling"], r["method"], r["n"])
        const_cpu = median_of(data["scaling"], r["method"], r["n"], "cpu_per_particle_step")
        rows.append(
            [
                r["method"],
                ns(s["min"]),
                ns(s["median"]),
                ns(s["max"]),
                ns(c["median"]),
                ns(const),
                "-" if not const else f"{s['median'] / const:.2f}",
                "-" if not const_cpu else f"{c['median'] / const_cpu:.2f}",
                ", ".join(r["methods"]),
            ]
        )
    return [
        "## Boundary data changing every step",
        "",
        f"N = {data['config']['n_change']:g}; T_fluid = 300 + 50 sin(phase_p + 2 pi k / 16) "
        "K differs per particle and from step to step (h_fluid constant, so the exact "
        "propagator classes do not change).",
        "",
        markdown_table(
            [
                "method",
                "min",
                "median",
                "max",
                "CPU",
                "constant data (median)",
                "changing / constant (wall)",
                "(CPU)",
                "ran",
            ],
            rows,
        ),
        "",
    ]


def _section_accuracy(data: dict) -> list[str]:
    cfg, wp = data["config"], data["work_precision"]
    t_end = cfg["t_end"]

    def label(r: dict) -> str:
        return r["method"] + (f" rtol={r['rtol']:.0e}" if r["rtol"] else "")

    acc_rows = [
        [
            label(r),
            f"{r['max_error']:.3e}",
            f"{r['centre_error']:.2e}",
            f"{r['surface_error']:.2e}",
            f"{r['time_error']:.1e}",
        ]
        for r in wp
        if r["nodes"] == NODES and r["rtol"] in (None, 1e-6)
    ]
    wp_rows = [
        [
            r["method"],
            f"{r['rtol']:.0e}" if r["rtol"] else "-",
            r["nodes"],
            r["n"],
            f"{r['max_error']:.3e}",
            f"{r['time_error']:.1e}",
            ns(r["per_particle_step"]),
            ns(r["cpu_per_particle_step"]),
            ", ".join(r["methods"]),
        ]
        for r in wp
    ]
    return [
        f"## Accuracy at t = {t_end:g} s, M = {NODES}",
        "",
        f"Max over nodes of |T - Crank series| after {int(round(t_end / DT))} coupling "
        "steps with constant boundary arrays; the error does not depend on N. 'time "
        "error' is the max difference from the exact-in-time propagator on the same grid: "
        "what the time integration adds to the space error.",
        "",
        markdown_table(
            ["method", "max error, K", "centre, K", "surface, K", "time error, K"], acc_rows
        ),
        "",
        f"Original C++ (quoted): max {ORIGINAL_CPP['max_error']} K at 25 nodes, max over the "
        "1 s run (its own finite-difference grid).",
        "",
        "## Work-precision",
        "",
        "Error at the end time against the cost per particle-step of the same run (small "
        "N: the cost of the batch methods here includes their per-call overhead).",
        "",
        markdown_table(
            [
                "method",
                "rtol",
                "M",
                "N",
                "max error, K",
                "time error, K",
                "wall / particle-step",
                "CPU / particle-step",
                "ran",
            ],
            wp_rows,
        ),
        "",
    ]


def write_report(path: Path, data: dict) -> str:
    lines = [
        *_section_machine(data),
        *_section_targets(data["scaling"], data["full"]),
        *_section_full(data),
        *_section_scaling(data["scaling"]),
        *_section_ratios(data),
        *_section_changing(data),
        *_section_accuracy(data),
    ]
    if data.get("blas_probe"):
        p, c = data["blas_probe"]["per_particle_step"], data["blas_probe"]["cpu_per_particle_step"]
        one = median_of(data["scaling"], "exact", N_TARGET)
        lines += [
            "## BLAS threads",
            "",
            f"exact at N = {N_TARGET:g} with PARSCALE_BLAS_THREADS = "
            f"{data['blas_probe']['threads']} (child process, same loop): wall median "
            f"{ns(p['median'])} [{ns(p['min'])} .. {ns(p['max'])}], CPU {ns(c['median'])} "
            f"per particle-step, against {ns(one)} wall with the setting above.",
            "",
        ]
    if data.get("allocator_probe"):
        probe_ = data["allocator_probe"]
        p, n = probe_["per_particle_step"], probe_["n"]
        kept = median_of(data["scaling"], "exact", n) or float("nan")
        lines += [
            "## Allocator",
            "",
            f"exact at N = {n:g} in a child process with `PARSCALE_RETAIN_MEMORY=0` "
            f"({probe_['allocator']}; same loop): wall median {ns(p['median'])} "
            f"[{ns(p['min'])} .. {ns(p['max'])}] per particle-step, against {ns(kept)} "
            f"in the scaling loop above ({data['machine']['allocator']}): "
            f"{kept / p['median']:.2f}x.",
            "",
        ]
    lines += [
        "## Figures",
        "",
        "![scaling](heat_scaling.png)",
        "",
        "![work-precision](heat_work_precision.png)",
        "",
    ]
    text = "\n".join(lines)
    path.write_text(text)
    return text


def jsonable(value):
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="N up to 1e4, shorter loops and accuracy to t = 0.25 s (~1 min)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "bench" / "out" / "heat",
        help="output folder (default bench/out/heat)",
    )
    parser.add_argument(
        "--no-blas-probe",
        action="store_true",
        help="skip the child-process run of exact with threaded BLAS",
    )
    parser.add_argument(
        "--no-allocator-probe",
        action="store_true",
        help="skip the child-process run of exact with glibc's allocator defaults",
    )
    parser.add_argument("--probe", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    limit_threads()
    if args.probe:
        probe(args.probe)
        return 0
    cfg = dict(QUICK if args.quick else FULL)
    clock = Clock()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    info = machine_info(("numpy", "scipy", "scikit-sundae", "matplotlib", "parscale"), ROOT)
    clock.log(
        f"{info['cpu']}, {info['usable_cores']} cores, load {info['load_average']}, "
        f"parscale {info.get('git')}; {'quick' if args.quick else 'full'} run -> {out}"
    )

    full = run_full(cfg, clock)
    scaling = run_scaling(cfg, clock)
    changing = run_changing(cfg, clock)
    work_precision = run_work_precision(cfg, clock)
    blas = None if args.no_blas_probe else blas_threads_probe(clock, N_TARGET, cfg)
    allocator = None if args.no_allocator_probe else allocator_probe(clock, cfg)
    data = {
        "argv": list(argv if argv is not None else sys.argv[1:]),
        "config": cfg,
        "machine": info,
        "full": full,
        "scaling": scaling,
        "changing": changing,
        "ratios": ratios(scaling),
        "work_precision": work_precision,
        "blas_probe": blas,
        "allocator_probe": allocator,
        "targets": {
            m: {
                "limit": v,
                "full_run_median": median_of(full, m, N_TARGET),
                "loop_median": median_of(scaling, m, N_TARGET),
            }
            for m, v in TARGETS.items()
        },
        "original_cpp_quoted": ORIGINAL_CPP,
        "load_average_end": None,
        "wall_s": None,
        "cpu_s": None,
    }
    plot_scaling(scaling, changing, out / "heat_scaling.png")
    plot_work_precision(work_precision, cfg, out / "heat_work_precision.png")
    data["load_average_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    data["wall_s"] = clock()
    data["cpu_s"] = time.process_time()
    write_results(out / "results.json", jsonable(data), heat_verdicts(data))
    text = write_report(out / "report.md", data)
    print()
    print(text)
    clock.log(
        f"wrote {out / 'report.md'}, {out / 'results.json'}, heat_scaling.png, "
        "heat_work_precision.png"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
