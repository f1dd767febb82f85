"""The compiled exact heat path (issue #21): whole advance against the numpy path it replaced.

    python -m bench.bench_compiled [--quick] [--out DIR]   (default DIR: bench/out/compiled)

The paper's cooled sphere (R = 5 mm, rho c = 3e5 J/(m^3 K), lambda = 1 W/(m K),
h = 100 W/(m^2 K), Bi = 0.5, T0 = 800 K), M = 20 nodes, coupling step dt = 1 ms, stepped
like a DEM client: ``ParticleSystem.advance(ids, dt, boundary={T_fluid, h_fluid,
Q_contact})`` with T_fluid new every step and per particle (300 + 50 sin(phase + 2 pi k /
16) K), default outputs (surface, centre, mean temperature, heat flow). In one run,
interleaved repeats of:

* the compiled modal path (parscale's exact integrator) on one thread, N = 1e5;
* the baseline: the numpy exact integrator of the commit before this work, frozen in
  ``bench/baseline_exact_numpy.py``, in the same system (node temperatures in the store,
  the chunked product in place and its checks: the old path at this N);
* N = 1e6 on one thread and on two (the speed-up; on a shared machine it measures the
  neighbours too);
* where the compiled path's time goes: the kernel (``modal_kernels.modal_step``) timed
  inside the same advances, the rest of ``advance`` (validation, boundary copies, the
  surface input, the store's bookkeeping, the reply) beside it;
* the error column: both paths on the cooled sphere with T_fluid = 300 K for 1 s
  (1000 steps), the max node error against Crank's series (eq. 6.39, 200 terms), and
  the largest difference between the two paths after the timing loops;
* the machine's floor: one compiled pass that reads and writes the whole (M, N) state
  once, at N = 1e5 on one thread and N = 1e6 on one and two (what a step costs at least,
  and what a second thread gains when memory is the limit);
* start-up: ``compile_kernels`` in a fresh process on an empty ``NUMBA_CACHE_DIR``
  (cold: compiles) and again on the filled one (warm: loads), with the import.

Costs are per particle-step; min and median over repeats of CPU time (process time: the
steadier number on a machine shared with other jobs) and of wall time. Writes
DIR/report.md and DIR/results.json (with verdicts).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from parscale.server import references_heat as analytic
from parscale.server.threads import pool_size, set_threads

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
from bench.baseline_exact_numpy import ExactIntegrator as BaselineExact
from tests.support.scenes import make_system

HERE = Path(__file__).resolve().parent
RADIUS, RHO_C, LAMBDA, H, T0, T_FLUID = 5e-3, 3e5, 1.0, 100.0, 800.0, 300.0
NODES, DT = 20, 1e-3
#: The issue's targets: whole advance at N = 1e5 on one core (s per particle-step), and
#: the speed-up of two threads over one at N = 1e6.
TARGET_COST, TARGET_SPEEDUP = 15e-9, 1.7
#: What the 15 ns leave beside a ~10 ns kernel for the rest of advance (s per particle-step).
TARGET_REST = 5e-9
#: The compiled path's error against Crank's series may exceed the baseline's by this (K).
ERROR_SLACK = 1e-9
#: A server must answer hello within this of starting, with a warm cache (s).
WARM_START = 3.0


#: The path of a heat scene that names no grid: the compiled exact path on the default grid.
DEFAULT_GRID = "compiled, default grid (spectral 12)"


def system(n: int, path: str):
    """N cooled spheres on the compiled path (``"compiled"``), the baseline, or the default grid.

    ``"compiled"`` and ``"baseline"`` run the issue's grid (FV, M = :data:`NODES`);
    :data:`DEFAULT_GRID` the grid a heat scene gets unless it names one.
    """
    if path == DEFAULT_GRID:
        return make_system(
            12, n, radius=RADIUS, T0=T0, integrator="exact", h_fluid=H, T_fluid=T_FLUID,
            scheme="spectral",
        )  # fmt: skip
    s = make_system(NODES, n, radius=RADIUS, T0=T0, integrator="exact", h_fluid=H, T_fluid=T_FLUID)
    if path == "baseline":
        s.integrator = BaselineExact(s.model, s.scene.solver)
    return s


def boundaries(n: int, count: int = 16) -> list[dict[str, np.ndarray]]:
    """``count`` boundary sets: T_fluid per particle and new every step."""
    phase = np.random.default_rng(1).uniform(0.0, 2 * np.pi, n)
    h, q = np.full(n, H), np.zeros(n)
    return [
        {"T_fluid": T_FLUID + 50.0 * np.sin(phase + 2 * np.pi * k / count), "h_fluid": h,
         "Q_contact": q}
        for k in range(count)
    ]  # fmt: skip


def timed(s, data, steps: int, counter: list[int]) -> tuple[float, float]:
    """(CPU, wall) seconds per particle-step of ``steps`` advances."""
    ids = np.arange(s.n)
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(steps):
        s.advance(ids, DT, data[counter[0] % len(data)])
        counter[0] += 1
    return (time.process_time() - cpu) / (steps * s.n), (time.perf_counter() - wall) / (steps * s.n)


def compare(runs: dict, steps: int, repeats: int, clock: Clock) -> dict:
    """Interleaved repeats of ``runs`` (name -> (system, data, threads)); per-name samples."""
    samples = {name: {"cpu": [], "wall": []} for name in runs}
    counters = {name: [0] for name in runs}
    for name, (s, data, threads) in runs.items():  # warm up: classes, buffers, kernels
        set_threads(threads)
        timed(s, data, 3, counters[name])
    for r in range(repeats):
        for name, (s, data, threads) in runs.items():
            set_threads(threads)
            cpu, wall = timed(s, data, steps, counters[name])
            samples[name]["cpu"].append(cpu)
            samples[name]["wall"].append(wall)
        clock.log(
            f"repeat {r + 1}/{repeats}: "
            + ", ".join(f"{k} {format_time(v['cpu'][-1])}" for k, v in samples.items())
        )
    return samples


def rest_parts(s) -> list[tuple[object, str, str]]:
    """``(owner, attribute, part)`` of what ``advance`` calls outside the kernel.

    Only the attributes that exist are timed (the exact path's helpers may move).
    """
    from parscale.server import clock
    from parscale.server.integrators import exact

    parts = [
        (s.store, "lookup", "ids: look-up"),
        (s, "_validated_boundary", "boundary: validation"),
        (s, "check_time", "times: check"),
        (s, "_apply_boundary", "boundary: copies into the store"),
        (s.model, "surface_input", "surface input u_s"),
        (exact.kernels, "class_summary", "class summary"),
        (exact, "cube", "energy: cube(radius)"),
        (s.store, "modal_changed", "store: modal_changed"),
        (s.integrator, "report_in_place", "report"),
        (clock, "advance", "times: advance"),
        (s, "_outputs", "outputs"),
    ]
    return [(owner, name, label) for owner, name, label in parts if hasattr(owner, name)]


def breakdown(s, data, steps: int, repeats: int, counter: list[int]) -> dict[str, float]:
    """Min CPU s per particle-step of whole advances, the kernel inside them and the rest.

    The rest is split too (``rest: ...``, from the repeat with the least rest): each part
    of :func:`rest_parts` timed by a wrapper in the same advances, and what is left
    (``rest: other``: the Python between them, dictionaries, small numpy calls, the
    wrappers' own cost).
    """
    from parscale.server.integrators import exact

    kernel = exact.kernels.modal_step
    inside = [0.0]
    spent: dict[str, float] = {}

    def timed_kernel(*args):
        start = time.process_time()
        kernel(*args)
        inside[0] += time.process_time() - start

    def wrapped(function, label):
        def call(*args, **kwargs):
            start = time.process_time()
            try:
                return function(*args, **kwargs)
            finally:
                spent[label] += time.process_time() - start

        return call

    parts = rest_parts(s)
    saved = [(owner, name, vars(owner).get(name)) for owner, name, _ in parts]  # None: a method
    best = (np.inf, np.inf, np.inf, {})
    exact.kernels.modal_step = timed_kernel
    for owner, name, label in parts:
        setattr(owner, name, wrapped(getattr(owner, name), label))
    try:
        for _ in range(repeats):
            inside[0] = 0.0
            spent.update(dict.fromkeys((label for _, _, label in parts), 0.0))
            cpu, _ = timed(s, data, steps, counter)
            k = inside[0] / (steps * s.n)
            if cpu - k < best[0] - best[1] or not np.isfinite(best[0]):
                best = (cpu, k, cpu - k, {p: v / (steps * s.n) for p, v in spent.items()})
    finally:
        exact.kernels.modal_step = kernel
        for owner, name, function in saved:
            if function is None:
                delattr(owner, name)  # the class's method again
            else:
                setattr(owner, name, function)
    cpu, k, rest, split = best
    out = {"advance": cpu, "kernel": k, "rest": rest}
    out.update({f"rest: {label}": value for label, value in split.items()})
    out["rest: other"] = rest - sum(split.values())
    return out


def state_pass():
    """A compiled pass that reads and writes a mode-major state once, as the step does.

    ``z = a z + b`` over tiles of :data:`~parscale.server.integrators.modal_kernels.LANES`
    particles, mode by mode, blocks of 256 particles on numba's threads: the machine's
    floor for a step that touches every value of the state once in the step's order
    (memory, not arithmetic). Unsigned indices, as in the step, so that it vectorises.
    """
    import numba
    from parscale.server.integrators.modal_kernels import LANES

    @numba.njit(parallel=True, cache=False, boundscheck=False)
    def scaled(zT, a, b):  # pragma: no cover - compiled
        m, n = np.uint64(zT.shape[0]), zT.shape[1]
        for block in numba.prange((n + 255) // 256):
            for t in range(256 // LANES):
                tile = block * 256 + t * LANES
                if tile < n:
                    c = np.uint64(tile)
                    lanes = np.uint64(min(LANES, n - tile))
                    for k in range(m):
                        row = zT[k]
                        for lane in range(lanes):
                            row[c + lane] = a * row[c + lane] + b

    return scaled


def floor(n: int, threads: int, steps: int, repeats: int) -> dict[str, list[float]]:
    """CPU and wall seconds per particle of :func:`state_pass` on an (M, n) state."""
    scaled = state_pass()
    zT = np.full((NODES, n), 500.0)
    set_threads(threads)
    scaled(zT, 1.0, 0.0)
    out = {"cpu": [], "wall": []}
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        for _ in range(steps):
            scaled(zT, 1.0, 1e-9)
        out["cpu"].append((time.process_time() - cpu) / (steps * n))
        out["wall"].append((time.perf_counter() - wall) / (steps * n))
    return out


def crank_error(path: str, n: int = 64, steps: int = 1000) -> float:
    """Max node error (K) against Crank's series after ``steps`` steps at T_fluid = 300 K."""
    s = system(n, path)
    ids = np.arange(n)
    data = {"T_fluid": np.full(n, T_FLUID), "h_fluid": np.full(n, H), "Q_contact": np.zeros(n)}
    for _ in range(steps):
        s.advance(ids, DT, data)
    t = steps * DT
    reference = analytic.robin_sphere(
        s.scene.grid.xi, t, radius=RADIUS, diffusivity=LAMBDA / RHO_C, biot=H * RADIUS / LAMBDA,
        T0=T0, T_env=T_FLUID,
    )  # fmt: skip
    return float(np.abs(s.outputs(ids, ["T_profile"])["T_profile"] - reference).max())


START = """
import time
t0 = time.perf_counter()
from parscale.server.integrators.modal_kernels import compile_kernels
imported = time.perf_counter() - t0
print(imported, compile_kernels())
"""


def start_up() -> dict:
    """Import and compile_kernels seconds in fresh processes: empty cache, then filled."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}
        for label in ("cold", "warm"):
            done = subprocess.run(
                [sys.executable, "-c", START], capture_output=True, text=True, env=env,
                cwd=ROOT, timeout=600, check=True,
            )  # fmt: skip
            imported, compiled = map(float, done.stdout.split())
            out[label] = {"import": imported, "compile_kernels": compiled}
    return out


def row(name: str, s: dict, base: float) -> list[str]:
    cpu, wall = s["cpu"], s["wall"]
    return [
        name,
        format_time(min(cpu)),
        format_time(statistics.median(cpu)),
        format_time(min(wall)),
        f"{min(cpu) / base:.2f}",
    ]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="N = 1e4 and 1e5, fewer repeats")
    parser.add_argument("--out", type=Path, default=HERE / "out" / "compiled")
    args = parser.parse_args(argv)
    limit_threads()
    clock = Clock()
    n, n_big = (10_000, 100_000) if args.quick else (100_000, 1_000_000)
    steps, repeats = (10, 4) if args.quick else (10, 8)
    two = min(2, pool_size())
    clock.log(f"N = {n}: compiled against the numpy baseline, one thread")
    data = boundaries(n)
    runs = {path: (system(n, path), data, 1) for path in ("compiled", "baseline", DEFAULT_GRID)}
    pair = compare(runs, steps, repeats, clock)
    clock.log("where the compiled path's time goes")
    parts = breakdown(runs["compiled"][0], data, steps, repeats, [0])
    del runs
    clock.log(f"N = {n_big}: one thread and {two}")
    big_data = boundaries(n_big)
    big_system = system(n_big, "compiled")
    threads = compare(
        {"1 thread": (big_system, big_data, 1), f"{two} threads": (big_system, big_data, two)},
        max(steps // 5, 2), max(repeats // 2, 3), clock,
    )  # fmt: skip
    del big_system, big_data
    clock.log("the machine's floor: one pass over the state, read and written")
    floors = {
        f"N = {n}, 1 thread": floor(n, 1, steps, repeats),
        f"N = {n_big}, 1 thread": floor(n_big, 1, max(steps // 5, 2), repeats),
        f"N = {n_big}, {two} threads": floor(n_big, two, max(steps // 5, 2), repeats),
    }
    floor_speedup = min(floors[f"N = {n_big}, 1 thread"]["wall"]) / min(
        floors[f"N = {n_big}, {two} threads"]["wall"]
    )
    floor_cost = min(floors[f"N = {n}, 1 thread"]["cpu"])
    set_threads(1)
    # the two paths after the same steps (the timing loops stepped both alike)
    clock.log("errors against Crank's series")
    errors = {path: crank_error(path) for path in ("compiled", "baseline", DEFAULT_GRID)}
    agreement = {}
    for path in ("compiled", "baseline"):
        s = system(2000, path)
        d = boundaries(2000)
        for k in range(200):
            s.advance(np.arange(2000), DT, d[k % 16])
        agreement[path] = s.outputs(np.arange(2000), ["T_profile"])["T_profile"]
    difference = float(np.abs(agreement["compiled"] - agreement["baseline"]).max())
    clock.log("start-up: cold and warm numba cache")
    startup = start_up()
    cost = min(pair["compiled"]["cpu"])
    base = min(pair["baseline"]["cpu"])
    speedup = min(threads["1 thread"]["wall"]) / min(threads[f"{two} threads"]["wall"])
    verdicts = [
        make_verdict(
            f"exact heat, whole advance, N = {n}, inputs new every step, one core",
            cost, TARGET_COST, "<=", unit="s per particle-step",
        ),
        make_verdict(
            "compiled / numpy baseline (same run, min CPU time)", cost / base, 1.0, "<=",
        ),
        make_verdict(
            f"rest of the advance outside the kernel, N = {n} (min CPU, the kernel timed "
            "inside the same advances)", parts["rest"], TARGET_REST, "<=",
            unit="s per particle-step",
        ),
        make_verdict(
            f"N = {n_big}, {two} threads against one (wall)", speedup, TARGET_SPEEDUP, ">=",
        ),
        make_verdict(
            "max node error against Crank's series, compiled - baseline",
            errors["compiled"] - errors["baseline"], ERROR_SLACK, "<=", unit="K",
        ),
        make_verdict(
            "warm start: import + load the kernels", startup["warm"]["import"]
            + startup["warm"]["compile_kernels"], WARM_START, "<=", unit="s",
        ),
    ]  # fmt: skip
    info = machine_info(["numpy", "scipy", "numba", "llvmlite"], ROOT)
    info["load_average"] = os.getloadavg()
    headers = ["path", "min CPU", "median CPU", "min wall", "ratio"]
    lines = [
        "# The compiled exact heat path against the numpy path it replaced",
        "",
        f"Cooled sphere, M = {NODES}, dt = {DT:g} s, T_fluid new every step and per particle, "
        "whole `ParticleSystem.advance`, per particle-step; ratio: min CPU time to the "
        f"baseline's (same run, {repeats} interleaved repeats of {steps} steps).",
        "",
        f"## N = {n}, one thread",
        "",
        markdown_table(headers, [row(k, v, base) for k, v in pair.items()], "lrrrr"),
        "",
        f"The issue's rows are on FV, M = {NODES}; *{DEFAULT_GRID}* is what a heat scene "
        "gets when it names no grid (its error against Crank's series is in the Error "
        "table: run time against error).",
        "",
        "Where the compiled path's time goes (min CPU over repeats, the kernel timed "
        "inside the same advances):",
        "",
        markdown_table(
            ["part", "per particle-step"],
            [[k, format_time(v)] for k, v in parts.items()],
            "lr",
        ),
        "",
        f"## N = {n_big}: threads",
        "",
        markdown_table(
            headers,
            [row(k, v, min(threads["1 thread"]["cpu"])) for k, v in threads.items()],
            "lrrrr",
        ),
        "",
        f"Speed-up of {two} threads over one (min wall): {speedup:.2f}.",
        "",
        "## The machine's floor",
        "",
        "One compiled pass that reads and writes every value of an (M, N) state once "
        "(`z = a z + b`, in the step's order: tiles of 64 particles mode by mode, blocks "
        "of 256 particles on numba's threads, vectorised): what any step that touches the "
        "whole state costs at least on this machine, and what a second thread gains when "
        "memory, not arithmetic, is the limit.",
        "",
        markdown_table(
            ["pass", "min CPU", "median CPU", "min wall"],
            [
                [
                    k,
                    format_time(min(v["cpu"])),
                    format_time(statistics.median(v["cpu"])),
                    format_time(min(v["wall"])),
                ]
                for k, v in floors.items()
            ],  # fmt: skip
            "lrrr",
        ),
        "",
        f"Speed-up of {two} threads over one for this pass (min wall): {floor_speedup:.2f}; "
        f"the whole advance at N = {n} costs {cost / floor_cost:.1f}x the pass (min CPU).",
        "",
        "## Error",
        "",
        markdown_table(
            ["path", "max node error vs Crank's series at t = 1 s (K)"],
            [[k, f"{v:.3e}"] for k, v in errors.items()],
            "lr",
        ),
        "",
        f"Largest difference of the two paths' profiles after 200 steps of jumping T_fluid "
        f"(N = 2000): {difference:.2e} K.",
        "",
        "## Start-up (fresh processes)",
        "",
        markdown_table(
            ["numba cache", "import (s)", "compile_kernels (s)"],
            [[k, f"{v['import']:.2f}", f"{v['compile_kernels']:.2f}"] for k, v in startup.items()],
            "lrr",
        ),
        "",
        "## Verdicts",
        "",
        *[
            f"- **{'PASS' if v['pass'] else 'FAIL'}** {v['target']}: {v['value']:.4g} "
            f"{v['sense']} {v['limit']:.4g} {v.get('unit', '')}"
            for v in verdicts
        ],
        "",
        f"Machine: {json.dumps(info)}",
        "",
    ]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.md").write_text("\n".join(lines), encoding="utf-8")
    write_results(
        args.out / "results.json",
        {
            "config": {"N": n, "N_threads": n_big, "M": NODES, "dt": DT, "steps": steps,
                       "repeats": repeats, "threads": two},
            "times": pair,
            "parts": parts,
            "threads": threads,
            "floor": floors,
            "floor_speedup": floor_speedup,
            "errors": errors,
            "difference": difference,
            "startup": startup,
            "machine": info,
        },
        verdicts,
    )  # fmt: skip
    print("\n".join(lines))
    clock.log(f"done; report in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
