"""Stiff-stability stress suite: every cell of the matrix, pass/fail and cost per method.

The matrix, the scenes, the ignition-time definition and the reference are those of
``tests/stiff_cases.py`` (shared with ``tests/test_stiff.py``): strongly exothermic Arrhenius
ignition (activation temperature 15000 K, adiabatic rise 1000 K), three particles per cell
igniting at different times, fast and slow reactions, Biot and Thiele numbers from 1e-3 to
1e3, coupling steps from 1e-5 to 1e-1 s, gas temperature jumps of +-1000 K.

For every cell and method (``rosenbrock``, ``cvode``), at the cell's rtol (1e-4; 1e-5 for the
cell that ignites at ~10 s; ``--rtol`` overrides):

* **pass/fail** with the test's criteria: no exception, all outputs finite, T > 0 and c >= 0 in
  the outputs, every particle ok, the same particles ignite as in the reference, and
  |t_ign - t_ign_ref| <= min(1 ms, 1 % t_ign_ref). Particles that do not ignite must instead
  agree in state (max |dT_centre| <= 3 K, |d conversion| <= 2e-3). The reference is cvode at
  rtol 1e-10, same coupling dt and boundary schedule. The table also shows min T and min c of
  the outputs, and min c of the held state (outputs are clipped at 0, the state may dip to
  -c_floor).
* **cost per particle-step**: time spent in ``advance`` calls / (particles x coupling steps),
  min / median / max over the repeats (wall), CPU median. The ratio rosenbrock / cvode is taken
  per repeat and reported as a median; the two methods alternate within each repeat.
* **one igniting particle in a quiet batch** (per-particle step control): N particles, one of
  which ignites and burns out during one coupling step of 20 ms while the others cool slowly.
  Work by counters: rosenbrock's particle-steps (``report.counters['steps']``) against cvode's
  batch steps x N. The batch steps are counted by driving the server's own CVODE instance in
  one-step mode; the states are checked to agree with ``advance``. Wall time of the ``advance``
  call, min / median / max over the repeats.

* **target: N particles igniting at different times** (issue #21's <= 3 us per
  particle-step with zero failures; the first issue's <= 10 us): the scene of
  ``stiff_cases.TARGET_SCENE`` (Bi 1, Da 1, M = 20, dt 1 ms, 160 steps), N = 1e3 and 1e4
  particles whose initial and gas temperatures are spread so that they ignite over steps
  59-135, every step one ``advance`` with per-particle ``T_fluid``. Cost per particle-step
  (wall min / median / max, CPU), failed particle-steps, ignitions, and
  ignition-time errors on 32 particles against cvode at rtol 1e-10; a verdict per method.
  Beside ``rosenbrock`` (the compiled RODAS4 loop) and ``cvode`` runs ``numpy``: the numpy
  RODAS4 of the commit before the compiled loop (``bench/baseline_rodas4_numpy.py``), the
  same-run baseline of the ratio rosenbrock / numpy (per repeat, median).
  The largest N runs twice more per method in a child process with glibc's allocator
  defaults (``PARSCALE_RETAIN_MEMORY=0``; this process keeps freed memory, as the ``parscale``
  command does): the first run in a fresh process, the second in its steady state; cost and
  page faults against the repeats', measured in the same run (``--no-allocator-probe`` skips
  it).

Outputs in ``--out`` (default ``bench/out/stiff``): ``report.md`` (machine, tables),
``results.json`` (raw numbers), ``stiff_ignition.png`` (T_centre(t) of the igniting particles
vs the reference for one cell; ignition-time errors of every cell against the tolerance).

    python -m bench.bench_stiff            # all cells, 3 repeats, N up to 512   (~8 min)
    python -m bench.bench_stiff --quick    # default-test cells, 2 repeats, N up to 32 (~2 min)
    python -m bench.bench_stiff --only target --target 10000   # the target alone
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from parscale.server.integrators import rodas4_kernels

from bench._common import (
    ALLOCATOR,
    ROOT,
    Clock,
    format_time,
    limit_threads,
    machine_info,
    make_verdict,
    markdown_table,
    module_command,
    summary,
    write_results,
)
from bench.baseline_rodas4_numpy import NumpyRosenbrock
from tests.support import stiff_cases as sc

PLOT_CELL = "quench"


# -- the matrix ---------------------------------------------------------------------------------


def verdict(run: sc.Run, ref: sc.Run) -> dict:
    """Pass/fail of one run with the test's criteria, and the numbers behind it."""
    d = sc.compare(run, ref)
    ignites = ~np.isnan(d["t_ign_ref"])
    same = bool(np.array_equal(~np.isnan(d["t_ign"]), ignites))
    d_lit = d["d_ign"][ignites]
    quiet = ~ignites
    dT = float(np.max(d["dT"][quiet])) if quiet.any() and run.cell.heat else float("nan")
    dX = float(np.max(d["dX"][quiet])) if quiet.any() else float("nan")
    checks = {
        "no exception": run.error is None,
        "finite": bool(run.finite.all()),
        "T > 0": bool((run.min_T > 0).all()),
        "c >= 0": bool((run.min_c >= 0).all()),
        "all ok": bool(run.ok.all()),
        "ignition pattern": same,
        "ignition time": bool((d_lit <= d["tol_ign"][ignites]).all()) if same else False,
        "state": bool(
            (np.nan_to_num(dT) <= sc.STATE_TOL_T) and (np.nan_to_num(dX) <= sc.STATE_TOL_X)
        ),
    }
    return {
        "pass": all(checks.values()),
        "failed_checks": [k for k, v in checks.items() if not v],
        "ignited": int((~np.isnan(d["t_ign"])).sum()),
        "ignited_ref": int(ignites.sum()),
        "t_ign": d["t_ign"].tolist(),
        "t_ign_ref": d["t_ign_ref"].tolist(),
        "max_d_ign": float(d_lit.max()) if d_lit.size else float("nan"),
        "tol_ign": float(d["tol_ign"][ignites].min()) if ignites.any() else float("nan"),
        "max_dT_quiet": dT,
        "max_dX_quiet": dX,
        "failed_particle_steps": int((~run.ok).sum()),
        "error": run.error,
        "failures": [(k, ids, msgs[:2]) for k, ids, msgs in run.failed[:5]],
        "min_T": float(run.min_T.min()),
        "min_c": float(run.min_c.min()),
        "min_c_state": float(run.min_c_state.min()),
    }


def run_matrix(cells, repeats, rtol, clock) -> dict:
    """Reference once, then ``repeats`` x (rosenbrock, cvode) per cell."""
    out = {}
    for c in cells:
        ref = sc.reference(c.name)
        clock.log(f"{c.name}: reference {ref.wall:.2f} s, ignition {np.round(ref.ignition(), 6)}")
        entry = {
            "reference": {
                "wall": ref.wall,
                "counters": ref.counters,
                "error": ref.error,
                "ok": bool(ref.ok.all()),
                "t_ign": ref.ignition().tolist(),
            },
            "methods": {},
            "runs": {},
        }
        walls = {m: [] for m in sc.METHODS}
        cpus = {m: [] for m in sc.METHODS}
        for r in range(repeats):
            for method in sc.METHODS:
                gc.collect()
                gc.disable()
                try:
                    run = sc.simulate(c, method, rtol)
                finally:
                    gc.enable()
                walls[method].append(run.wall / run.particle_steps)
                cpus[method].append(run.cpu / run.particle_steps)
                if r == 0:
                    entry["methods"][method] = {
                        **verdict(run, ref),
                        "rtol": run.rtol,
                        "counters": run.counters,
                        "internal_steps_per_particle_step": run.counters.get("steps", float("nan"))
                        / run.particle_steps,
                    }
                    entry["runs"][method] = run
        for method in sc.METHODS:
            entry["methods"][method]["wall"] = walls[method]
            entry["methods"][method]["cpu"] = cpus[method]
        entry["ratio"] = [a / b for a, b in zip(walls["rosenbrock"], walls["cvode"], strict=True)]
        entry["reference_run"] = ref
        m = entry["methods"]
        clock.log(
            f"{c.name}: "
            + ", ".join(
                f"{k} {'PASS' if v['pass'] else 'FAIL'} {format_time(summary(v['wall'])['median'])}"
                f"/particle-step"
                for k, v in m.items()
            )
        )
        out[c.name] = entry
    return out


# -- one igniting particle in a quiet batch -------------------------------------------------------


def run_batches(sizes, repeats, clock) -> list[dict]:
    rows = []
    for n in sizes:
        row = {"N": n, "wall": {m: [] for m in sc.METHODS}}
        for r in range(repeats):
            for method in sc.METHODS:
                system, ids = sc.quiet_batch(n, method)
                if method == "cvode" and r == 0:
                    steps, probe_state = sc.cvode_batch_steps(system, ids, sc.BATCH_DT)
                gc.collect()
                gc.disable()
                start = time.perf_counter()
                try:
                    res = system.advance(ids, sc.BATCH_DT, outputs=("T_centre",))
                finally:
                    row["wall"][method].append(time.perf_counter() - start)
                    gc.enable()
                if r:
                    continue
                if not res.ok.all():
                    row.setdefault("failures", {})[method] = res.report.messages[:3]
                if method == "rosenbrock":
                    alone, _ = sc.quiet_batch(n, method, quiet=False)
                    one = alone.advance(np.array([0]), sc.BATCH_DT).report.counters["steps"]
                    c = res.report.counters
                    row["rosenbrock"] = {
                        "particle_steps": c["steps"],
                        "igniting": one,
                        "quiet_per_particle": (c["steps"] - one) / max(n - 1, 1),
                        "iterations": c["iterations"],
                        "rhs": c["rhs"],
                        "rejected": c["rejected"],
                    }
                else:
                    state = sc.held_state(system, ids)
                    row["cvode"] = {
                        "batch_steps": steps,
                        "particle_steps": steps * n,
                        "rhs_batch": res.report.counters["rhs"],
                        "probe_matches": bool(
                            np.allclose(probe_state, state, rtol=1e-12, atol=1e-12)
                        ),
                    }
                row.setdefault("T_centre", {})[method] = float(res.outputs["T_centre"][0])
        row["work_ratio"] = row["rosenbrock"]["particle_steps"] / row["cvode"]["particle_steps"]
        row["wall_ratio"] = [
            a / b for a, b in zip(row["wall"]["rosenbrock"], row["wall"]["cvode"], strict=True)
        ]
        clock.log(
            f"batch N = {n}: particle-steps rosenbrock {row['rosenbrock']['particle_steps']}"
            f", cvode {row['cvode']['batch_steps']} x {n}; wall rosenbrock "
            f"{format_time(statistics.median(row['wall']['rosenbrock']))}, cvode "
            f"{format_time(statistics.median(row['wall']['cvode']))}"
        )
        rows.append(row)
    return rows


# -- the target: N particles igniting at different times ----------------------------------

#: Issue #21's target, per particle-step at the largest N (wall, median over the repeats);
#: the first issue's was 10 us.
TARGET_US = 3.0
#: The target's methods: the scene's integrators and the numpy RODAS4 baseline (same run).
TARGET_METHODS = (*sc.METHODS, "numpy")


def timed_target(n: int, method: str):
    """One target run with the garbage collector off; the run and its minor page faults.

    ``method`` ``numpy`` is ``rosenbrock`` on the numpy baseline (:class:`NumpyRosenbrock`).
    """
    gc.collect()
    gc.disable()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    try:
        if method == "numpy":
            run = sc.simulate_target(n, "rosenbrock", integrator=NumpyRosenbrock)
        else:
            run = sc.simulate_target(n, method)
    finally:
        gc.enable()
    return run, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


def probe_target(spec: str) -> None:
    """Child process of :func:`allocator_probe`: two target runs, their numbers as JSON.

    The first run meets a fresh process (glibc's mmap threshold still adapts to the
    step's sizes); the second is the steady state of a long-running server, as the
    parent's repeats are.
    """
    n, method = spec.split(":")
    runs = []
    for _ in range(2):
        run, faults = timed_target(int(n), method)
        runs.append(
            {
                "wall": run.wall / run.particle_steps,
                "cpu": run.cpu / run.particle_steps,
                "failed": run.failed,
                "faults": faults / run.particle_steps,
            }
        )
    print(json.dumps({"allocator": ALLOCATOR, "runs": runs}))


def allocator_probe(row: dict, clock) -> None:
    """The target at ``row``'s N twice per method in a child with glibc's allocator defaults."""
    probe = row["allocator_probe"] = {}
    for method in row["methods"]:
        proc = subprocess.run(
            module_command("bench.bench_stiff", "--probe-target", f"{row['N']}:{method}"),
            cwd=ROOT,
            capture_output=True,
            text=True,
            env={**os.environ, "PARSCALE_RETAIN_MEMORY": "0"},
            check=False,
        )
        if proc.returncode != 0:
            clock.log(f"allocator probe of {method} failed: {proc.stderr.strip()[-300:]}")
            continue
        probe[method] = json.loads(proc.stdout.splitlines()[-1])
        kept = statistics.median(row["methods"][method]["wall"])
        first, second = (r["wall"] for r in probe[method]["runs"])
        clock.log(
            f"target N = {row['N']} {method} with glibc's defaults (child): "
            f"{format_time(first)} first run, {format_time(second)} second; freed "
            f"memory kept (median above): {kept / second:.2f}x the second"
        )


def allocator_text(row: dict) -> list[str]:
    """The probe's table: the repeats (freed memory kept) against the child's defaults."""
    probe = row["allocator_probe"]
    if not probe:
        return []
    lines = []
    for method, child in probe.items():
        v = row["methods"][method]
        kept = statistics.median(v["wall"])
        first, second = child["runs"]
        lines.append(
            [
                method,
                format_time(kept),
                format_time(first["wall"]),
                format_time(second["wall"]),
                f"{kept / second['wall']:.2f}",
                f"{statistics.median(v['faults']):.3f} / {first['faults']:.3f} / "
                f"{second['faults']:.3f}",
            ]
        )
    child_says = next(iter(probe.values()))["allocator"]
    return [
        f"Allocator, same run: N = {row['N']} twice more per method in a child process with "
        f"glibc's allocator defaults (`PARSCALE_RETAIN_MEMORY=0`; the child says: "
        f"{child_says}). The repeats above ran with: {ALLOCATOR}, each after earlier runs "
        "in the same process, as in a long-running server; so does the child's second run, "
        "while its first meets a fresh process (glibc's mmap threshold still adapting). "
        "Wall per particle-step; one run each on the child's side.",
        markdown_table(
            [
                "method",
                "freed memory kept (median)",
                "defaults, first run",
                "defaults, second run",
                "kept / defaults second run",
                "minor page faults per particle-step (kept / first / second)",
            ],
            lines,
            "lrrrrr",
        ),
    ]


def run_target(sizes, repeats, clock) -> list[dict]:
    """Per N: a reference on a 32-particle subset, then ``repeats`` x :data:`TARGET_METHODS`.

    The compiled RODAS4 loop is compiled (or loaded from numba's cache) first, as
    ``parscale serve`` does before it answers.
    """
    clock.log(f"rodas4 kernels compiled or loaded in {rodas4_kernels.compile_kernels():.1f} s")
    rows = []
    for n in sizes:
        subset = sc.target_subset(n)
        ref = sc.simulate_target(n, sc.REFERENCE_METHOD, sc.RTOL_REFERENCE, subset=subset)
        tol = sc.ignition_tolerance(ref.t_ign)
        row = {
            "N": n,
            "subset": subset.size,
            "reference": {
                "wall": ref.wall,
                "failed": ref.failed,
                "ignited": int(np.isfinite(ref.t_ign).sum()),
                "t_ign_min": float(np.nanmin(ref.t_ign)),
                "t_ign_max": float(np.nanmax(ref.t_ign)),
            },
            "methods": {},
        }
        for r in range(repeats):
            for method in TARGET_METHODS:
                run, faults = timed_target(n, method)
                v = row["methods"].setdefault(
                    method, {"wall": [], "cpu": [], "failed": [], "faults": []}
                )
                v["wall"].append(run.wall / run.particle_steps)
                v["cpu"].append(run.cpu / run.particle_steps)
                v["failed"].append(run.failed)
                v["faults"].append(faults / run.particle_steps)
                if r:
                    continue
                d = np.abs(run.t_ign[subset] - ref.t_ign)
                d[np.isnan(run.t_ign[subset]) != np.isnan(ref.t_ign)] = np.inf
                lit = np.isfinite(ref.t_ign)
                v.update(
                    ignited=int(np.isfinite(run.t_ign).sum()),
                    t_ign_min=float(np.nanmin(run.t_ign)),
                    t_ign_max=float(np.nanmax(run.t_ign)),
                    max_d_ign=float(np.max(d[lit])) if lit.any() else float("nan"),
                    ign_ok=bool(
                        (d[lit] <= tol[lit]).all() and np.isnan(run.t_ign[subset][~lit]).all()
                    ),
                    tol_ign=float(tol[lit].min()) if lit.any() else float("nan"),
                    counters=run.counters,
                    messages=run.messages[:3],
                    internal_steps_per_particle_step=run.counters.get("steps", float("nan"))
                    / run.particle_steps,
                )
        for v in row["methods"].values():
            v["pass"] = bool(
                statistics.median(v["wall"]) * 1e6 <= TARGET_US
                and max(v["failed"]) == 0
                and v["ign_ok"]
                and v["ignited"] == n
            )
        walls = {m: v["wall"] for m, v in row["methods"].items()}
        row["ratio"] = [a / b for a, b in zip(walls["rosenbrock"], walls["cvode"], strict=True)]
        row["ratio_numpy"] = [
            a / b for a, b in zip(walls["rosenbrock"], walls["numpy"], strict=True)
        ]
        clock.log(
            f"target N = {n}: "
            + ", ".join(
                f"{m} {format_time(statistics.median(v['wall']))}/particle-step, "
                f"{max(v['failed'])} failed, max dt_ign {v['max_d_ign'] * 1e3:.3g} ms"
                for m, v in row["methods"].items()
            )
        )
        rows.append(row)
    return rows


def target_table(rows) -> str:
    out = []
    for r in rows:
        for method, v in r["methods"].items():
            w, cpu = summary(v["wall"]), summary(v["cpu"])
            out.append(
                [
                    r["N"],
                    method,
                    *(format_time(w[k]) for k in ("min", "median", "max")),
                    format_time(cpu["median"]),
                    _g(v["internal_steps_per_particle_step"], "{:.2f}"),
                    max(v["failed"]),
                    f"{v['ignited']}/{r['N']}",
                    f"{v['t_ign_min'] * 1e3:.1f}-{v['t_ign_max'] * 1e3:.1f}",
                    _g(v["max_d_ign"] * 1e3),
                    _g(v["tol_ign"] * 1e3),
                    f"{statistics.median(r['ratio']):.2f}" if method == "rosenbrock" else "",
                    f"{statistics.median(r['ratio_numpy']):.2f}" if method == "rosenbrock" else "",
                    "PASS" if v["pass"] else "FAIL",
                ]
            )
    return markdown_table(
        [
            "N",
            "method",
            "wall min",
            "median",
            "max",
            "CPU median",
            "internal steps / particle-step",
            "failed particle-steps",
            "ignited",
            "t_ign ms",
            "max abs dt_ign ms (subset)",
            "tol ms",
            "rosenbrock / cvode (median)",
            "rosenbrock / numpy (median)",
            f"<= {TARGET_US:g} us, 0 failed, t_ign",
        ],
        out,
        "rlrrrrrrrrrrrrl",
    )


def target_text(rows, repeats) -> list[str]:
    """The target section of the report: scene, table, verdict line."""
    big = rows[-1]
    lo, hi = sc.TARGET_T0
    flo, fhi = sc.TARGET_T_FLUID
    ref = big["reference"]
    verdict = ", ".join(
        f"{m} {'PASS' if v['pass'] else 'FAIL'} "
        f"({statistics.median(v['wall']) * 1e6:.1f} us, {max(v['failed'])} "
        f"failed, max dt_ign {v['max_d_ign'] * 1e3:.2g} ms)"
        for m, v in big["methods"].items()
    )
    k = sc.TARGET_SCENE
    return [
        "## Target: N particles igniting at different times",
        f"The issue's target: <= {TARGET_US:g} us per particle-step (wall, median over "
        f"{repeats} repeats, one core, one thread of the compiled loop) at the largest N "
        "with zero failed particle-steps and "
        "ignition times within the suite's tolerance. Scene: decomposition S -> A (exothermic, "
        f"first order, T_act 15000 K, dT_ad 1000 K), Bi {k['biot']:g}, Da {k['speed']:g}, "
        f"t_heat {k['t_heat'] * 1e3:g} ms, R = 1 mm, M = {k['nodes']} nodes, rtol "
        f"{sc.RTOL_RUN:g}; {sc.TARGET_STEPS} coupling steps of {sc.TARGET_DT * 1e3:g} ms, "
        "every one an `advance` of all N particles with per-particle `T_fluid` and outputs "
        f"{', '.join(sc.TARGET_OUTPUTS)}. Spread: the particle of rank k in [0, 1] (ranks "
        f"shuffled over the ids) starts at {lo:g} + {hi - lo:g} k K in gas at {flo:g} + "
        f"{fhi - flo:g} k K, so ignitions (T_centre > 1550 K) run from "
        f"{ref['t_ign_min'] * 1e3:.0f} to {ref['t_ign_max'] * 1e3:.0f} ms (steps "
        f"{ref['t_ign_min'] / sc.TARGET_DT:.0f}-{ref['t_ign_max'] / sc.TARGET_DT:.0f}). "
        f"Reference: {sc.REFERENCE_METHOD} at rtol {sc.RTOL_REFERENCE:g} on {big['subset']} "
        "particles spread evenly over the ignition order (the same trajectories as in the "
        "batch: particles do not interact); tolerance min(1 ms, 1 % t_ign_ref). *ignited*: "
        "particles of the whole batch whose T_centre crossed the threshold.",
        "*numpy*: `rosenbrock` on the numpy RODAS4 of the commit before the compiled loop "
        "(`bench/baseline_rodas4_numpy.py`), the same-run baseline; the ratio rosenbrock / "
        "numpy is taken per repeat (the methods alternate within each repeat). "
        f"Machine load (1-minute average) at the end: {os.getloadavg()[0]:.2f}.",
        target_table(rows),
        f"**Target verdict at N = {big['N']}: {verdict}; rosenbrock / numpy "
        f"{statistics.median(big['ratio_numpy']):.2f} (median, same run).**",
    ] + (allocator_text(big) if "allocator_probe" in big else [])


# -- report ---------------------------------------------------------------------------------------


def _g(x, fmt="{:.3g}"):
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else fmt.format(x)


def matrix_table(cells) -> str:
    rows = []
    for c in cells:
        k = c.knobs
        nums = sc.numbers(c.scene)
        schedule = "; ".join(
            f"step {i}: " + ", ".join(f"{n} {v:g}" for n, v in b.items())
            for i, b in sorted(c.schedule.items())
        )
        rows.append(
            [
                c.name,
                _g(c.dt),
                c.steps,
                _g(c.t_end),
                _g(nums.get("biot")),
                _g(nums.get("thiele")),
                _g(k.get("speed", 1.0)),
                _g(k.get("T_act", 15000.0)),
                _g(nums.get("dT_ad")),
                ", ".join(f"{t:g}" for t in c.T0),
                schedule,
                "slow" if c.slow else "default",
                c.note,
            ]
        )
    return markdown_table(
        [
            "cell",
            "dt s",
            "steps",
            "t_end s",
            "Bi",
            "Thiele",
            "Da",
            "T_act K",
            "dT_ad K",
            "T0 K",
            "schedule",
            "test",
            "what it stresses",
        ],
        rows,
        "lrrrrrrrrllll",
    )


def pass_table(results) -> str:
    rows = []
    for name, e in results.items():
        for method, v in e["methods"].items():
            rows.append(
                [
                    name,
                    method,
                    _g(v["rtol"]),
                    f"{v['ignited']}/{v['ignited_ref']}",
                    _g(v["max_d_ign"] * 1e3),
                    _g(v["tol_ign"] * 1e3),
                    _g(v["max_dT_quiet"]),
                    _g(v["max_dX_quiet"]),
                    v["failed_particle_steps"],
                    "yes" if v["error"] else "no",
                    _g(v["min_T"], "{:.1f}"),
                    _g(v["min_c"]),
                    _g(v["min_c_state"]),
                    "PASS" if v["pass"] else "**FAIL** " + ", ".join(v["failed_checks"]),
                ]
            )
    return markdown_table(
        [
            "cell",
            "method",
            "rtol",
            "ignited run/ref",
            "max abs dt_ign ms",
            "tol ms",
            "max dT quiet K",
            "max dX quiet",
            "failed particle-steps",
            "crash",
            "min T K",
            "min c out",
            "min c state",
            "verdict",
        ],
        rows,
        "llrrrrrrrrrrrl",
    )


def cost_table(results) -> str:
    rows = []
    for name, e in results.items():
        for method, v in e["methods"].items():
            w, cpu = summary(v["wall"]), summary(v["cpu"])
            rows.append(
                [
                    name,
                    method,
                    *(format_time(w[k]) for k in ("min", "median", "max")),
                    format_time(cpu["median"]),
                    _g(v["internal_steps_per_particle_step"], "{:.1f}"),
                    f"{statistics.median(e['ratio']):.2f}" if method == "rosenbrock" else "",
                ]
            )
    return markdown_table(
        [
            "cell",
            "method",
            "min",
            "median",
            "max",
            "CPU median",
            "internal steps / particle-step",
            "rosenbrock / cvode (median)",
        ],
        rows,
        "llrrrrrr",
    )


def batch_table(rows) -> str:
    out = []
    for r in rows:
        ros, cv = r["rosenbrock"], r["cvode"]
        wr, wc = summary(r["wall"]["rosenbrock"]), summary(r["wall"]["cvode"])
        out.append(
            [
                r["N"],
                ros["particle_steps"],
                ros["igniting"],
                f"{ros['quiet_per_particle']:.1f}",
                ros["iterations"],
                cv["batch_steps"],
                cv["particle_steps"],
                f"{r['work_ratio']:.3f}",
                " / ".join(format_time(wr[k]) for k in ("min", "median", "max")),
                " / ".join(format_time(wc[k]) for k in ("min", "median", "max")),
                f"{statistics.median(r['wall_ratio']):.2f}",
                "yes" if cv["probe_matches"] else "NO",
            ]
        )
    return markdown_table(
        [
            "N",
            "rosenbrock particle-steps",
            "of which igniting",
            "per quiet particle",
            "rosenbrock iterations",
            "cvode batch steps",
            "cvode particle-steps (x N)",
            "work rosenbrock / cvode",
            "wall rosenbrock min/med/max",
            "wall cvode min/med/max",
            "wall ratio (median)",
            "probe = advance",
        ],
        out,
    )


def plot(results, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, dx, bx) = plt.subplots(1, 3, figsize=(18, 5))
    name = PLOT_CELL if PLOT_CELL in results else next(iter(results))
    e = results[name]
    ref = e["reference_run"]
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for p in range(ref.cell.n):
        col = colours[p % len(colours)]
        ax.plot(
            ref.time[:, p] * 1e3,
            ref.T_centre[:, p],
            "-",
            color=col,
            lw=2.5,
            alpha=0.4,
            label=f"reference, {ref.cell.radius[p] * 1e3:g} mm / {ref.cell.T0[p]:g} K",
        )
        for method, style in (("rosenbrock", "--"), ("cvode", ":")):
            run = e["runs"][method]
            ax.plot(
                run.time[:, p] * 1e3,
                run.T_centre[:, p],
                style,
                color=col,
                lw=1.2,
                label=method if p == 0 else None,
            )
            rows = min(len(run.time), len(ref.time))
            dx.plot(
                ref.time[:rows, p] * 1e3,
                run.T_centre[:rows, p] - ref.T_centre[:rows, p],
                style,
                color=col,
                lw=1.2,
                label=f"{method}, particle {p}",
            )
    if ref.cell.T_ignition:
        ax.axhline(ref.cell.T_ignition, color="k", lw=0.8, ls="-.", label="ignition threshold")
    rtol = e["runs"]["rosenbrock"].rtol
    ax.set(
        xlabel="t [ms]",
        ylabel="T_centre [K]",
        title=f"{name}: T_centre at rtol {rtol:g} vs reference (cvode 1e-10)",
    )
    ax.legend(fontsize=7)
    dx.set(
        xlabel="t [ms]",
        ylabel="T_centre - reference [K]",
        title="difference at the coupling outputs (large where T jumps: a time shift)",
    )
    dx.legend(fontsize=7)
    labels, x, labelled = [], 0, set()
    for cname, ce in results.items():
        for m, (method, v) in enumerate(ce["methods"].items()):
            ref_t = np.asarray(v["t_ign_ref"], dtype=float)
            d = np.abs(np.asarray(v["t_ign"], dtype=float) - ref_t)
            lit = ~np.isnan(ref_t)
            if lit.any():
                bx.semilogy(
                    np.full(lit.sum(), x + 0.3 * m),
                    np.maximum(d[lit], 1e-12),
                    "o" if m == 0 else "s",
                    color=colours[m],
                    label=None if method in labelled else method,
                )
                labelled.add(method)
                bx.semilogy(
                    [x - 0.3, x + 0.6], [sc.ignition_tolerance(ref_t[lit]).min()] * 2, "k-", lw=1
                )
        labels.append(cname)
        x += 1
    bx.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
    bx.set(ylabel="|t_ign - t_ign_ref| [s]", title="ignition-time error (bars: tolerance)")
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="only the cells of the default test subset, 2 repeats, N up to 32",
    )
    parser.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repeats per cell and method (default 3, quick 2)",
    )
    parser.add_argument(
        "--cells",
        nargs="+",
        metavar="NAME",
        choices=sc.CELL_NAMES,
        help=f"run only these cells ({', '.join(sc.CELL_NAMES)})",
    )
    parser.add_argument(
        "--rtol",
        type=float,
        default=None,
        help="rtol of every run instead of each cell's own (reference stays at 1e-10)",
    )
    parser.add_argument(
        "--batch",
        type=int,
        nargs="+",
        metavar="N",
        default=None,
        help="batch sizes of the one-igniting-particle measurement "
        "(default 1 8 32 128 512, quick 1 8 32)",
    )
    parser.add_argument(
        "--target",
        type=int,
        nargs="+",
        metavar="N",
        default=None,
        help="particle counts of the target measurement (default 1000 10000, quick 1000)",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        choices=("matrix", "batch", "target"),
        default=("matrix", "batch", "target"),
        help="run only these sections (default all)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "bench" / "out" / "stiff",
        help="output folder (default bench/out/stiff)",
    )
    parser.add_argument(
        "--no-allocator-probe",
        action="store_true",
        help="skip the target's run with glibc's allocator defaults",
    )
    parser.add_argument("--probe-target", metavar="N:METHOD", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    limit_threads()
    from parscale.server.threads import set_threads

    set_threads(1)  # the targets are one core's (the compiled loops' threads too)
    if args.probe_target:
        probe_target(args.probe_target)
        return 0
    clock = Clock()
    repeats = args.repeats or (2 if args.quick else 3)
    sizes = args.batch or ([1, 8, 32] if args.quick else [1, 8, 32, 128, 512])
    cells = (
        [sc.cell(n) for n in args.cells]
        if args.cells
        else [c for c in sc.CELLS if not (args.quick and c.slow)]
    )
    targets = args.target or ([1000] if args.quick else [1000, 10000])
    results = run_matrix(cells, repeats, args.rtol, clock) if "matrix" in args.only else {}
    batches = run_batches(sizes, repeats, clock) if "batch" in args.only else []
    target = run_target(targets, repeats, clock) if "target" in args.only else []
    if target and not args.no_allocator_probe:
        allocator_probe(target[-1], clock)
    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "stiff_ignition.png"
    parts = ["# Stiff-stability stress suite"]
    if results:
        parts += matrix_text(results, cells, repeats, args.rtol, png)
    if batches:
        parts += batch_text(batches, repeats)
    if target:
        parts += target_text(target, repeats)
    parts.append("Machine: " + json.dumps(machine_info(("numpy", "scipy", "scikit-sundae"), ROOT)))
    report = "\n\n".join(parts)
    (args.out / "report.md").write_text(report + "\n")
    for e in results.values():
        e.pop("runs")
        e.pop("reference_run")
    write_results(
        args.out / "results.json",
        {
            "cells": results,
            "batches": batches,
            "target": target,
            "repeats": repeats,
            "rtol": args.rtol,
        },
        stiff_verdicts(results, target),
        default=float,
    )
    print(report)
    clock.log(f"done; report in {args.out}")
    return 0


def stiff_verdicts(cells: dict, target: list[dict]) -> list[dict]:
    """Machine-readable verdicts: every matrix cell's checks per method (value: how many
    failed), and the target rows' cost (wall median against TARGET_US; their pass also
    needs no failures, every ignition within its tolerance and all particles ignited)."""
    out = []
    for cell, e in cells.items():
        for method, v in e["methods"].items():
            out.append(
                make_verdict(
                    f"{cell}, {method}: checks failed ({', '.join(v['failed_checks']) or 'none'})",
                    len(v["failed_checks"]),
                    0,
                )
            )
    for row in target:
        out.append(
            make_verdict(
                f"target scene N = {row['N']:g}: rosenbrock (compiled) / numpy RODAS4 "
                "baseline, wall per particle-step, same run (median of the repeats' ratios)",
                statistics.median(row["ratio_numpy"]),
                1.0,
                baseline="bench/baseline_rodas4_numpy.py, measured in the same run",
            )
        )
        for method, v in row["methods"].items():
            if method == "numpy":  # the baseline: its ratio above
                continue
            wall_us = statistics.median(v["wall"]) * 1e6
            out.append(
                {
                    **make_verdict(
                        f"target scene N = {row['N']:g}, {method}: wall per "
                        "particle-step, no failures, ignition times",
                        wall_us,
                        TARGET_US,
                        unit="us",
                    ),
                    "pass": bool(v["pass"]),
                }
            )
    return out


def matrix_text(results, cells, repeats, rtol, png) -> list[str]:
    """The matrix sections of the report (and the plot)."""
    plot(results, png)
    passed = sum(v["pass"] for e in results.values() for v in e["methods"].values())
    total = sum(len(e["methods"]) for e in results.values())
    ratios = [statistics.median(e["ratio"]) for e in results.values()]
    return [
        f"{len(cells)} cells x {len(sc.METHODS)} methods, 3 particles each, {repeats} timed "
        f"repeats; run rtol {rtol or 'per cell (1e-4; ignite_dt1e-1 1e-5)'}, reference "
        f"{sc.REFERENCE_METHOD} at rtol {sc.RTOL_REFERENCE:g} (same coupling dt and schedule). "
        "Ignition time: first time T_centre exceeds T_fluid,max + dT_ad/4 = 1550 K, linearly "
        "interpolated between coupling outputs; tolerance min(1 ms, 1 % t_ign_ref). "
        "Matrix and definitions: `tests/stiff_cases.py`.",
        f"**{passed}/{total} cell-method runs pass.**",
        "## Matrix",
        matrix_table(cells),
        "## Pass / fail",
        pass_table(results),
        "## Cost per particle-step",
        "Time in `advance` calls / (particles x coupling steps): wall min / median / max over "
        "the repeats, CPU median. *internal steps / particle-step*: rosenbrock's "
        "`counters['steps']` per coupling particle-step. Ratio rosenbrock / cvode per repeat, "
        f"median; across cells {min(ratios):.2f} .. {max(ratios):.2f} "
        f"(median {statistics.median(ratios):.2f}).",
        cost_table(results),
        f"![T_centre and ignition-time errors]({png.name})",
    ]


def batch_text(batches, repeats) -> list[str]:
    """The one-igniting-particle section of the report."""
    big = batches[-1]
    return [
        "## One igniting particle in a quiet batch",
        f"One coupling step of {sc.BATCH_DT * 1e3:g} ms. Particle 0 starts at 1250 K in "
        "1300 K gas and ignites and burns out during the step; the other N-1 are at "
        "300-320 K in 300 K gas. Work: rosenbrock's particle-steps (`counters['steps']`; "
        "*of which igniting* = the same particle run alone) against cvode's batch steps "
        "(counted in one-step mode on the server's CVODE instance) x N. Wall: the `advance` "
        f"call, over {repeats} repeats.",
        batch_table(batches),
        f"At N = {big['N']} rosenbrock does {big['work_ratio']:.3f} of cvode's particle-step "
        f"work, in {statistics.median(big['wall_ratio']):.2f} x its wall time. Each quiet "
        f"particle takes {big['rosenbrock']['quiet_per_particle']:.1f} steps with rosenbrock, "
        f"{big['cvode']['batch_steps']} with cvode (the batch moves at the igniting "
        "particle's pace).",
    ]


if __name__ == "__main__":
    sys.exit(main())
