"""Run time against error for the two reactive particle models: resolved and shrinking core.

The Wen-like gas-solid particle of ``tests/test_shrinking_core.py`` (R = 0.5 mm, D_e =
1e-4 m^2/s, k_m = 10 m/s, c_Ag = 2.12e-3 kmol/m^3, rho_B = 14.1 kmol/m^3, b = 2; gas A first
order, solid zero order with the c_minimum ramp), coupling step dt = 10 ms to t = 1.5 s (full
conversion at ~1.45 s), driven like a DEM client: ``ParticleSystem.advance(ids, dt,
boundary)`` with the boundary arrays passed every step. Measured here:

* work-precision at Thiele modulus phi = 30 and 100: the resolved porous model (``rosenbrock``)
  at M = 10, 20, 40, 80 nodes and rtol 1e-4, 1e-6, and the shrinking-core scene with film +
  ash control (k_s = 1e30 m/s), against the resolved model at M = 160, rtol 1e-8. Errors:
  relative error of the time to X = 0.5 and 0.9 (PCHIP through the coupling outputs) and the
  max |X - X_ref| over the coupling times. Cost: CPU time per particle-step of a batch of 150
  particles, one at each stage of the run (the resolved ones start from the profiles of the
  accuracy run, the shrinking-core ones are staggered exactly);
* scaling: cost per particle-step against N = 1 .. 1e5 for the shrinking-core scene
  (isothermal, and with a heat equation on M = 20 nodes) and the resolved model (M = 20,
  phi = 30, up to N = 1e4: one step at 1e5 takes ~80 s; changing and constant data), and
  the ratio resolved / shrinking core at each N.

Outputs in ``--out`` (default ``bench/out/models``): ``report.md``, ``results.json``,
``models_work_precision.png``, ``models_scaling.png``.

    python -m bench.bench_models            # ~4 min on a 2-core machine
    python -m bench.bench_models --quick    # M up to 20 (reference M = 40), N up to 1e4 (< 1 min)
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import sys
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np
from parscale.server.models.shrinking_core import conversion_time, time_scales
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from scipy.interpolate import PchipInterpolator

from bench._common import (
    Clock,
    format_time,
    limit_threads,
    machine_info,
    make_verdict,
    markdown_table,
    summary,
    time_repeats,
    verdict_line,
    write_results,
)

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

# -- the case (tests/test_shrinking_core.py) --------------------------------------------------
# R m, D_e m^2/s, k_m m/s, c_Ag kmol/m^3, rho_B kmol/m^3, b kmol S per kmol A
R, DE, KM, CA, RHO, B = 5e-4, 1e-4, 10.0, 2.12e-3, 14.1, 2.0
K_S_LARGE = 1e30  # m/s: no surface-reaction resistance (film + ash control)
TAU_ASH = RHO * R**2 / (6 * B * DE * CA)  # 1.386 s
DT, STEPS = 1e-2, 150  # coupling step s, steps of the accuracy runs (t_end 1.5 s)
TARGETS = (0.5, 0.9)  # conversions whose times are compared
T_PARTICLE = 300.0  # K (isothermal scenes)
#: heat scene of the shrinking core: material, gas, reaction enthalpy (J per kmol of A)
HEAT = {
    "material": {"density": 1500.0, "heat_capacity": 1000.0, "conductivity": 0.5},
    "boundary": {"T_fluid": 900.0, "h_fluid": 100.0},
}
ENTHALPY = -1e6
SCALING_SCENE = {"phi": 30.0, "nodes": 20, "rtol": 1e-6}  # resolved scene of the scaling
#: Verdict limits. The grid is second order in space (docs/models.md): the max |X - X_ref|
#: over the run must fall at order >= 1.5 from the ladder's coarsest M to its finest (half
#: an order below 2 for the kinks in X(t) where a node's solid runs out). The shrinking
#: core's difference from the resolved model falls like 1/phi^2 (the test's claim): order
#: >= 1.5 from phi = 30 to 100. The rtols must agree to the looser one at every coupling
#: time (the time error is far below the grid's). PCHIP's t(X) must err by < 1e-6 s, ten
#: times below the smallest time error measured (~1e-5 s). The shrinking core must be at
#: least an order of magnitude cheaper than the resolved model it replaces.
MIN_GRID_ORDER, MIN_PHI_ORDER, MAX_INTERPOLATION_S, MIN_SPEEDUP = 1.5, 1.5, 1e-6, 10.0

FULL = dict(
    phis=(30.0, 100.0),
    nodes=(10, 20, 40, 80),
    rtols=(1e-4, 1e-6),
    ref_nodes=160,
    ref_rtol=1e-8,
    ns=(1, 10, 100, 1_000, 10_000, 100_000),
    resolved_max_n=10_000,
    repeats=5,
    target=0.3,
    max_steps=10,
    cover=75,
)
QUICK = dict(
    phis=(30.0, 100.0),
    nodes=(10, 20),
    rtols=(1e-4, 1e-6),
    ref_nodes=40,
    ref_rtol=1e-8,
    ns=(1, 10, 100, 1_000, 10_000),
    resolved_max_n=1_000,
    repeats=3,
    target=0.05,
    max_steps=10,
    cover=30,
)
BATCH = STEPS  # particles of the work-precision cost batch: one per stage
REBUILD_LIMIT = 1.0  # s: cheaper builds start every repeat from a fresh system
SLOW_STEP = 1.0  # s: points whose loop takes longer get at most 3 repeats


# -- scenes ------------------------------------------------------------------------------------


def resolved_scene(phi: float, nodes: int, rtol: float) -> Scene:
    """The resolved Wen-like particle at Thiele modulus ``phi = R sqrt(k_A / D_e)``."""
    k_A = phi**2 * DE / R**2
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes},
            "pores": {"porosity": 0.5, "tortuosity": 1.0},
            "species": {
                "A": {"phase": "gas", "diffusivity": 2 * DE, "c_fluid": CA, "k_mass": KM},
                "S": {"phase": "solid", "initial": RHO},
            },
            "reactions": [
                {
                    "stoichiometry": {"A": -1 / B, "S": -1.0},
                    "orders": {"A": 1.0, "S": 0.0},
                    "A": B * k_A,
                    "c_minimum": 1e-3,
                }
            ],
            "solver": {"integrator": "rosenbrock", "rtol": rtol, "atol_concentration": 1e-10},
        }
    )


def core_scene(heat: bool) -> Scene:
    """The shrinking-core particle with film + ash control, isothermal or with heat."""
    core = {
        "gas": "A",
        "solid": "S",
        "b": B,
        "rho_B": RHO,
        "D_e": DE,
        "k_s": K_S_LARGE,
        "c_fluid": CA,
        "k_mass": KM,
        "enthalpy": ENTHALPY,
    }
    return Scene.from_dict(
        {"grid": {"nodes": 20}, "shrinking_core": core, **(HEAT if heat else {})}
    )


def boundaries(n: int, heat: bool, vary: bool, seed: int = 0, count: int = 4) -> list[dict]:
    """Boundary dicts passed in turn, arrays of shape (n, 1) per gas species and (n,).

    ``vary``: c_fluid (+-1 %) and T_fluid (+-5 K) differ per particle and step, as a DEM
    rank's would; otherwise every array holds the scene's value.
    """
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count if vary else 1):
        noise = rng.uniform(-1.0, 1.0, n) if vary else np.zeros(n)
        bc = {"c_fluid": (CA * (1.0 + 0.01 * noise))[:, None], "k_mass": np.full((n, 1), KM)}
        if heat:
            bc.update(T_fluid=900.0 + 5.0 * noise, h_fluid=np.full(n, 100.0))
        out.append(bc)
    return out


# -- accuracy runs -------------------------------------------------------------------------------


def accuracy_run(system: ParticleSystem, profiles: bool) -> dict:
    """One particle from X = 0 for ``STEPS`` coupling steps; X at every coupling time."""
    ids = np.array([0])
    system.add(ids, R, T_PARTICLE)
    bc = boundaries(1, False, False)[0]
    outs = ["conversion", "c_profile"] if profiles else ["conversion"]
    X = [float(system.outputs(ids, ["conversion"])["conversion"][0, 0])]
    snaps = [system.outputs(ids, ["c_profile"])["c_profile"][0]] if profiles else []
    counters, failed, messages = Counter(), 0, []
    start, start_cpu = time.perf_counter(), time.process_time()
    for _ in range(STEPS):
        res = system.advance(ids, DT, bc, outputs=outs)
        counters.update(res.report.counters)
        if not res.ok.all():
            failed += 1
            messages += res.report.messages[:1]
        X.append(float(res.outputs["conversion"][0, 0]))
        if profiles:
            snaps.append(res.outputs["c_profile"][0])
    wall, cpu = time.perf_counter() - start, time.process_time() - start_cpu
    return {
        "X": np.array(X),
        "snapshots": np.array(snaps[:-1]) if profiles else None,
        "wall": wall / STEPS,
        "cpu": cpu / STEPS,
        "counters": dict(counters),
        "failed": failed,
        "messages": messages[:3],
    }


def conversion_times(X: np.ndarray) -> np.ndarray:
    """Times (s) at which X reaches ``TARGETS``: PCHIP of t(X) through the coupling outputs."""
    t = np.arange(X.size) * DT
    keep = X > np.maximum.accumulate(np.concatenate([[-np.inf], X[:-1]]))  # strictly rising
    return PchipInterpolator(X[keep], t[keep])(TARGETS)


def errors(X: np.ndarray, ref: np.ndarray) -> dict:
    """Relative errors of the times to ``TARGETS`` and max |X - X_ref| over the coupling times."""
    t, t_ref = conversion_times(X), conversion_times(ref)
    out = {f"t{x:g}": float(abs(a - b) / b) for x, a, b in zip(TARGETS, t, t_ref, strict=True)}
    out["max_dX"] = float(np.abs(X - ref).max())
    return out


def levenspiel_X(t: np.ndarray) -> np.ndarray:
    """Film + ash-control conversion at times ``t`` (s), by bisection of Levenspiel's t(X)."""
    a = [x * RHO / (B * CA) for x in time_scales(R, KM, DE, K_S_LARGE)]
    lo, hi = np.zeros_like(t), np.ones_like(t)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = conversion_time(mid, *a) < t
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    return 0.5 * (lo + hi)


def delay_relation(phi: float, ref: np.ndarray) -> dict:
    """Errors of film + ash control delayed by 3 tau_ash / phi^2 (an analytic relation)."""
    delay = 3.0 * TAU_ASH / phi**2
    t = np.arange(STEPS + 1) * DT
    X = levenspiel_X(np.maximum(t - delay, 0.0))
    a = [x * RHO / (B * CA) for x in time_scales(R, KM, DE, K_S_LARGE)]
    exact = conversion_time(np.array(TARGETS), *a) + delay
    t_ref = conversion_times(ref)
    out = {f"t{x:g}": float(abs(e - r) / r) for x, e, r in zip(TARGETS, exact, t_ref, strict=True)}
    out["max_dX"] = float(np.abs(X - ref).max())
    out["delay"] = delay
    return out


# -- cost ----------------------------------------------------------------------------------------

#: One advance call's system, ids and boundary dicts (used in turn).
Group = tuple[ParticleSystem, np.ndarray, list[dict]]
Builder = Callable[[int], tuple[list[Group], float]]


def stages(n: int, cover: int) -> np.ndarray:
    """Stages (0 .. 1 of the run) of ``groups * n`` particles, shape (groups, n).

    Evenly spread, ``(j + 1/2) / total``; with fewer than ``cover`` particles per call there
    are several calls (groups), each spread over the run, together covering ``cover`` stages.
    A single particle's cost depends on its stage (a step in which a node's solid runs out
    takes ~25 RODAS4 steps, one in between ~1), so one call of 1 particle would measure one
    arbitrary stage.
    """
    g = -(-cover // n)
    return ((np.arange(g * n) + 0.5) / (g * n)).reshape(n, g).T


def warm(groups: list[Group]) -> float:
    """One untimed coupling step of every group (builds buffers, sets step hints); wall s."""
    start = time.perf_counter()
    for system, ids, bcs in groups:
        system.advance(ids, DT, bcs[0], outputs=["conversion"])
    return time.perf_counter() - start


def resolved_builder(
    phi: float, nodes: int, rtol: float, snapshots: np.ndarray, vary: bool, cover: int
) -> Builder:
    """Resolved particles started from the accuracy run's profiles at their stages."""

    def build(n: int):
        groups = []
        for k, stage in enumerate(stages(n, cover)):
            system = ParticleSystem(resolved_scene(phi, nodes, rtol))
            ids = np.arange(n)
            pick = (stage * len(snapshots)).astype(int)
            system.add(ids, R, T_PARTICLE, c_initial=snapshots[pick])
            groups.append((system, ids, boundaries(n, False, vary, seed=k)))
        return groups, warm(groups)

    return build


def core_builder(heat: bool, vary: bool, cover: int) -> Builder:
    """Shrinking-core particles staggered to their stages.

    All three Levenspiel times scale with 1 / c_Ag, so one exact step of ``STEPS * DT`` with
    ``c_fluid = s c_Ag`` puts a particle where a particle at c_Ag is at stage ``s``.
    """

    def build(n: int):
        groups = []
        for k, stage in enumerate(stages(n, cover)):
            system = ParticleSystem(core_scene(heat))
            ids = np.arange(n)
            system.add(ids, R, HEAT["boundary"]["T_fluid"] if heat else T_PARTICLE)
            stagger = boundaries(n, heat, False)[0]
            stagger["c_fluid"] = stagger["c_fluid"] * stage[:, None]
            system.advance(ids, STEPS * DT, stagger, outputs=["conversion"])
            groups.append((system, ids, boundaries(n, heat, vary, seed=k)))
        return groups, warm(groups)

    return build


def measure(build: Builder, n: int, repeats: int, target: float, max_steps: int) -> dict:
    """Cost per particle-step of loops of ``advance`` calls, min/median/max over repeats.

    The loop length follows from the warm-up step (about ``target`` s per loop, 1 to
    ``max_steps`` steps). Each repeat starts from fresh systems when building them took
    less than ``REBUILD_LIMIT``; otherwise the repeats continue the same systems.
    """
    start = time.perf_counter()
    groups, step_time = build(n)
    rebuild = time.perf_counter() - start < REBUILD_LIMIT
    steps = max(1, min(max_steps, math.ceil(target / max(step_time, 1e-9))))
    if step_time * steps > SLOW_STEP:
        repeats = min(repeats, 3)
    walls, cpus, counters, methods = [], [], Counter(), Counter()
    turn = [1]  # boundary set of the next step (warm-up: set 0)

    def loop():
        for _ in range(steps):
            for system, ids, bcs in groups:
                res = system.advance(ids, DT, bcs[turn[0] % len(bcs)], outputs=["conversion"])
                counters.update(res.report.counters)
                methods.update(res.report.methods)
            turn[0] += 1

    work = n * len(groups) * steps
    for r in range(repeats):
        if r and rebuild:
            groups, _ = build(n)
            turn[0] = 1
        gc.collect()
        gc.disable()
        try:
            wall, cpu = time_repeats(loop, 1)
        finally:
            gc.enable()
        walls.append(wall[0] / work)
        cpus.append(cpu[0] / work)
    return {
        "n": n,
        "calls": len(groups),
        "steps": steps,
        "repeats": repeats,
        "fresh_each_repeat": rebuild,
        "wall": walls,
        "cpu": cpus,
        "methods": dict(methods),
        "internal_steps": counters["steps"] / (work * repeats) if "steps" in counters else None,
    }


# -- the two parts -------------------------------------------------------------------------------


def work_precision(cfg: dict, clock: Clock, snapshots: dict) -> dict:
    """Accuracy runs, references and batch costs for every phi, M and rtol.

    ``snapshots`` receives the profiles of each resolved run, keyed (phi, M, rtol).
    """
    out = {}
    for phi in cfg["phis"]:
        ref = accuracy_run(
            ParticleSystem(resolved_scene(phi, cfg["ref_nodes"], cfg["ref_rtol"])), profiles=False
        )
        clock.log(
            f"phi {phi:g}: reference M = {cfg['ref_nodes']}, rtol {cfg['ref_rtol']:g}: "
            f"t(X) = {np.round(conversion_times(ref['X']), 5)} s"
        )
        rows = []
        for nodes in cfg["nodes"]:
            for rtol in cfg["rtols"]:
                run = accuracy_run(ParticleSystem(resolved_scene(phi, nodes, rtol)), True)
                snapshots[phi, nodes, rtol] = run["snapshots"]
                cost = measure(
                    resolved_builder(phi, nodes, rtol, run["snapshots"], False, BATCH),
                    BATCH,
                    cfg["repeats"],
                    cfg["target"],
                    cfg["max_steps"],
                )
                rows.append(
                    {
                        "model": "resolved",
                        "nodes": nodes,
                        "rtol": rtol,
                        **errors(run["X"], ref["X"]),
                        "cost": cost,
                        "X": run["X"],
                        **{k: run[k] for k in ("cpu", "wall", "counters", "failed", "messages")},
                    }
                )
                clock.log(
                    f"phi {phi:g}: resolved M = {nodes}, rtol {rtol:g}: t0.9 error "
                    f"{rows[-1]['t0.9']:.2e}, max dX {rows[-1]['max_dX']:.2e}, "
                    f"{format_time(summary(cost['cpu'])['median'])} CPU/particle-step"
                )
        core = accuracy_run(ParticleSystem(core_scene(False)), profiles=False)
        cost = measure(
            core_builder(False, False, BATCH),
            BATCH,
            cfg["repeats"],
            cfg["target"],
            cfg["max_steps"],
        )
        rows.append(
            {
                "model": "shrinking_core",
                "nodes": None,
                "rtol": None,
                **errors(core["X"], ref["X"]),
                "cost": cost,
                "X": core["X"],
                **{k: core[k] for k in ("cpu", "wall", "counters", "failed", "messages")},
            }
        )
        a = [x * RHO / (B * CA) for x in time_scales(R, KM, DE, K_S_LARGE)]
        interpolation = np.abs(
            conversion_times(core["X"]) - conversion_time(np.array(TARGETS), *a)
        ).max()
        out[phi] = {
            "reference": {
                "nodes": cfg["ref_nodes"],
                "rtol": cfg["ref_rtol"],
                "t": conversion_times(ref["X"]).tolist(),
                "X": ref["X"],
                "cpu": ref["cpu"],
                "counters": ref["counters"],
                "failed": ref["failed"],
            },
            "rows": rows,
            "delay_relation": delay_relation(phi, ref["X"]),
            "interpolation_error_s": float(interpolation),
        }
        clock.log(
            f"phi {phi:g}: shrinking core: t0.9 error {rows[-1]['t0.9']:.2e}, "
            f"{format_time(summary(cost['cpu'])['median'])} CPU/particle-step"
        )
    return out


SCALING_SCENES = (
    "shrinking core, isothermal",
    "shrinking core + heat (M = 20)",
    "resolved, M = 20",
    "resolved, M = 20, constant data",
)


def scaling(cfg: dict, snapshots: np.ndarray, clock: Clock) -> list[dict]:
    """Cost per particle-step against N; boundary data changing except where named."""
    resolved = (SCALING_SCENE["phi"], SCALING_SCENE["nodes"], SCALING_SCENE["rtol"], snapshots)
    cover = cfg["cover"]
    builders = dict(
        zip(
            SCALING_SCENES,
            (
                core_builder(False, True, cover),
                core_builder(True, True, cover),
                resolved_builder(*resolved, True, cover),
                resolved_builder(*resolved, False, cover),
            ),
            strict=True,
        )
    )
    rows = []
    for n in cfg["ns"]:
        for name, build in builders.items():
            if name.startswith("resolved") and n > cfg["resolved_max_n"]:
                continue
            row = {
                "scene": name,
                **measure(build, n, cfg["repeats"], cfg["target"], cfg["max_steps"]),
            }
            rows.append(row)
            clock.log(
                f"N = {n:>6}: {name}: {format_time(summary(row['cpu'])['median'])} "
                f"CPU/particle-step ({row['calls']} calls x {row['steps']} steps x "
                f"{row['repeats']})"
            )
    return rows


# -- report --------------------------------------------------------------------------------------


def _t(samples: list[float]) -> str:
    s = summary(samples)
    return " / ".join(format_time(s[k]) for k in ("min", "median", "max"))


def _label(row: dict) -> str:
    if row["model"] == "shrinking_core":
        return "shrinking core (film + ash)"
    return f"resolved M = {row['nodes']}, rtol {row['rtol']:.0e}"


def wp_table(entry: dict) -> str:
    core = next(r for r in entry["rows"] if r["model"] == "shrinking_core")
    core_cpu = summary(core["cost"]["cpu"])["median"]
    lines = []
    for r in entry["rows"]:
        internal = r["counters"].get("steps", 0) / STEPS
        med = summary(r["cost"]["cpu"])["median"]
        lines.append(
            [
                _label(r),
                *(f"{r[k]:.2e}" for k in ("t0.5", "t0.9", "max_dX")),
                _t(r["cost"]["cpu"]),
                format_time(summary(r["cost"]["wall"])["median"]),
                f"{med / core_cpu:.3g}",
                format_time(r["cpu"]),
                f"{internal:.1f}" if internal else "-",
                r["failed"],
            ]
        )
    d = entry["delay_relation"]
    lines.append(
        [
            "film + ash + start-up delay 3 tau_ash/phi^2 (analytic, not a scene)",
            *(f"{d[k]:.2e}" for k in ("t0.5", "t0.9", "max_dX")),
            "-",
            "-",
            "-",
            "-",
            "-",
            "-",
        ]
    )
    return markdown_table(
        [
            "model",
            "rel. error t(X=0.5)",
            "rel. error t(X=0.9)",
            "max abs dX",
            f"CPU / particle-step, N = {BATCH} (min / median / max)",
            "wall median",
            "cost / shrinking core",
            "CPU, N = 1 (accuracy run)",
            "internal steps / coupling step",
            "failed steps",
        ],
        lines,
    )


def scaling_table(rows: list[dict]) -> str:
    lines = []
    for r in rows:
        internal = "-" if r["internal_steps"] is None else f"{r['internal_steps']:.1f}"
        lines.append(
            [
                r["scene"],
                r["n"],
                _t(r["cpu"]),
                _t(r["wall"]),
                f"{r['calls']} x {r['steps']} x {r['repeats']}"
                + ("" if r["fresh_each_repeat"] else " *"),
                internal,
                ", ".join(f"{k} {v}" for k, v in r["methods"].items()),
            ]
        )
    return markdown_table(
        [
            "scene",
            "N",
            "CPU / particle-step (min / median / max)",
            "wall (min / median / max)",
            "calls x steps x repeats",
            "RODAS4 steps / particle-step",
            "particle-steps by method",
        ],
        lines,
        "lrrrrrl",
    )


RATIOS = {
    "resolved / shrinking core": ("resolved, M = 20", "shrinking core, isothermal"),
    "resolved / shrinking core + heat": ("resolved, M = 20", "shrinking core + heat (M = 20)"),
    "resolved, constant data / shrinking core": (
        "resolved, M = 20, constant data",
        "shrinking core, isothermal",
    ),
}


def ratios(rows: list[dict]) -> list[dict]:
    """Median CPU per particle-step of a resolved scene over a shrinking-core one, per N."""
    med = {(r["scene"], r["n"]): summary(r["cpu"])["median"] for r in rows}
    out = []
    for n in sorted({r["n"] for r in rows}):
        if ("resolved, M = 20", n) in med:
            out.append({"n": n, **{k: med[a, n] / med[b, n] for k, (a, b) in RATIOS.items()}})
    return out


def plot_work_precision(wp: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = (
        ("t0.5", "relative error of t(X = 0.5)"),
        ("t0.9", "relative error of t(X = 0.9)"),
        ("max_dX", "max |X - X_ref| over the run"),
    )
    fig, axes = plt.subplots(len(wp), 3, figsize=(16, 5 * len(wp)), squeeze=False)
    for axrow, (phi, entry) in zip(axes, wp.items(), strict=True):
        res = [r for r in entry["rows"] if r["model"] == "resolved"]
        core = next(r for r in entry["rows"] if r["model"] == "shrinking_core")
        for ax, (key, label) in zip(axrow, metrics, strict=True):
            for i, rtol in enumerate(sorted({r["rtol"] for r in res}, reverse=True)):
                items = sorted((r for r in res if r["rtol"] == rtol), key=lambda r: r["nodes"])
                x = [summary(r["cost"]["cpu"])["median"] for r in items]
                y = [max(r[key], 1e-16) for r in items]
                ax.loglog(x, y, "os"[i % 2] + "-", color=f"C{i}", label=f"resolved, rtol {rtol:g}")
                for xi, yi, r in zip(x, y, items, strict=True):
                    ax.annotate(
                        f"M={r['nodes']}",
                        (xi, yi),
                        textcoords="offset points",
                        xytext=(4, 4 - 12 * i),
                        fontsize=7,
                        color=f"C{i}",
                    )
            xc = summary(core["cost"]["cpu"])["median"]
            ax.loglog(xc, core[key], "*", ms=14, color="C3", label="shrinking core (film + ash)")
            ax.loglog(
                xc,
                entry["delay_relation"][key],
                "*",
                ms=14,
                mfc="none",
                color="C3",
                label="+ start-up delay 3 tau_ash/phi^2 (analytic)",
            )
            ax.set(
                xlabel=f"CPU time per particle-step, batch of {BATCH} [s]",
                ylabel=label,
                title=f"phi = {phi:g}: {label}",
            )
            ax.grid(True, which="both", alpha=0.3)
        axrow[0].legend(fontsize=8)
    fig.suptitle(
        f"Wen-like particle, dt = {DT * 1e3:g} ms; reference: resolved M = "
        f"{entry['reference']['nodes']}, rtol {entry['reference']['rtol']:g}"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_scaling(rows: list[dict], rat: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, rx) = plt.subplots(1, 2, figsize=(14, 5.4))
    for i, scene in enumerate(dict.fromkeys(r["scene"] for r in rows)):
        items = [r for r in rows if r["scene"] == scene]
        n = np.array([r["n"] for r in items])
        s = [summary(r["cpu"]) for r in items]
        med = np.array([x["median"] for x in s])
        err = [med - [x["min"] for x in s], np.array([x["max"] for x in s]) - med]
        ax.errorbar(n, med, yerr=err, marker="o", capsize=3, color=f"C{i}", label=f"{scene} (CPU)")
        ax.plot(n, [summary(r["wall"])["median"] for r in items], "x--", lw=0.8, color=f"C{i}")
    ax.plot([], [], "kx--", lw=0.8, label="wall median, same loops")
    ax.set(
        xscale="log",
        yscale="log",
        xlabel="particles per advance call, N",
        ylabel="time per particle-step (median, bars min..max)",
        title="cost per particle-step, dt = 10 ms, boundary arrays every step",
    )
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    n = [r["n"] for r in rat]
    for key, marker in zip(RATIOS, "os^", strict=True):
        rx.loglog(n, [r[key] for r in rat], marker + "-", label=key)
    rx.set(
        xlabel="particles per advance call, N",
        ylabel="CPU ratio (medians)",
        title="resolved (M = 20, rtol 1e-6) over shrinking core",
    )
    rx.grid(True, which="both", alpha=0.3)
    rx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _wp_sentence(phi: float, entry: dict) -> str:
    res = [r for r in entry["rows"] if r["model"] == "resolved"]
    core = next(r for r in entry["rows"] if r["model"] == "shrinking_core")
    core_cpu = summary(core["cost"]["cpu"])["median"]
    d = entry["delay_relation"]
    text = (
        f"**phi = {phi:g}.** The shrinking core (film + ash control) misses the reference "
        f"by {core['t0.5']:.2g} / {core['t0.9']:.2g} (relative error of t at X = 0.5 / "
        f"0.9) and by {core['max_dX']:.2g} in X; shifted by the start-up delay 3 "
        f"tau_ash/phi^2 = {d['delay'] * 1e3:.3g} ms it would miss by {d['t0.5']:.2g} / "
        f"{d['t0.9']:.2g} and {d['max_dX']:.2g}. "
    )
    keys = ("t0.5", "t0.9", "max_dX")
    better = [r for r in res if all(r[k] < core[k] for k in keys)]
    if better:
        best = min(better, key=lambda r: summary(r["cost"]["cpu"])["median"])
        text += (
            f"The cheapest resolved run more accurate in all three is M = {best['nodes']}, "
            f"rtol {best['rtol']:g} ({', '.join(f'{best[k]:.2g}' for k in keys)}), at "
            f"{summary(best['cost']['cpu'])['median'] / core_cpu:.3g} x the shrinking "
            "core's cost per particle-step. "
        )
    else:
        text += "No resolved run of the ladder is more accurate in all three. "
    return text


def interpretation(wp: dict, rat: list[dict], rows: list[dict]) -> list[str]:
    """Sentences with the numbers of this run."""
    out = [_wp_sentence(phi, entry) for phi, entry in wp.items()]
    pairs = [
        (a, b)
        for e in wp.values()
        for a in e["rows"]
        for b in e["rows"]
        if a["model"] == b["model"] == "resolved"
        and a["nodes"] == b["nodes"]
        and a["rtol"] < b["rtol"]
    ]
    if pairs:
        dX = max(np.abs(a["X"] - b["X"]).max() for a, b in pairs)
        cost = [
            summary(a["cost"]["cpu"])["median"] / summary(b["cost"]["cpu"])["median"]
            for a, b in pairs
        ]
        out.append(
            f"**Tolerance.** The rtols of the ladder differ by at most {dX:.2g} in X at "
            "any coupling time and M: the time-integration error is far below the "
            "grid's, so the tighter rtol only costs (tighter / looser: "
            f"{min(cost):.2f} .. {max(cost):.2f} x). With constant data the gas is in "
            "quasi-steady state between the steps in which a node's solid runs out, and "
            "the solid falls linearly in time, which RODAS4 integrates almost exactly: "
            "one RODAS4 step for such a coupling step, ~25 for one with a node running "
            "out (M = 20)."
        )
    if rat:
        med = {(r["scene"], r["n"]): r for r in rows}
        big = rat[-1]["n"]
        steps = {s: med[s, big]["internal_steps"] for s in SCALING_SCENES[2:]}
        out.append(
            "**Scaling.** Resolved / shrinking core per particle-step (CPU medians, "
            "changing data): "
            + ", ".join(f"{r['resolved / shrinking core']:.3g} at N = {r['n']:g}" for r in rat)
            + f". Changing boundary data (c_fluid +-1 % per step) cost the resolved "
            f"model {steps[SCALING_SCENES[2]]:.1f} RODAS4 steps per particle-step at "
            f"N = {big:g} against {steps[SCALING_SCENES[3]]:.1f} with constant data: "
            "each jump restarts the fast transient of the pore gas (reaction time "
            "1/k_A ~ 3 us at phi = 30 against dt = 10 ms). At small N both models pay "
            "mostly the fixed cost of an `advance` call."
        )
    return out


def write_report(args, cfg: dict, wp: dict, rows: list[dict], clock: Clock) -> str:
    rat = ratios(rows)
    plot_work_precision(wp, args.out / "models_work_precision.png")
    plot_scaling(rows, rat, args.out / "models_scaling.png")
    sections = [
        "# Run time against error: resolved porous model vs shrinking core",
        f"Wen-like particle of `tests/test_shrinking_core.py`: R = {R * 1e3:g} mm, D_e = "
        f"{DE:g} m^2/s, k_m = {KM:g} m/s, c_Ag = {CA:g} kmol/m^3, rho_B = {RHO:g} kmol/m^3, b = "
        f"{B:g}; gas A first order, solid zero order with the c_minimum ramp (1e-3 kmol/m^3). "
        f"Coupling step {DT * 1e3:g} ms, {STEPS} steps (t = {STEPS * DT:g} s, full conversion "
        "at ~1.45 s), `ParticleSystem.advance(ids, dt, boundary)` with c_fluid and k_mass "
        "arrays (n, 1) passed every step. Resolved: `rosenbrock` (RODAS4), isothermal. "
        "Shrinking core: film + ash control, k_s = 1e30 m/s. "
        f"{'**Quick mode.** ' if args.quick else ''}Run time {clock():.0f} s.",
        "## Work-precision",
        f"**Reference**: the resolved model at M = {cfg['ref_nodes']}, rtol {cfg['ref_rtol']:g} "
        "(same dt and the same PCHIP of t(X) through the coupling outputs). Not the "
        "shrinking-core + start-up-delay relation: that is an asymptotic result whose own "
        "error (3-13 % of the delay in the test, ~1e-3 relative at phi = 30) is as large as "
        "the resolved errors to be measured; it is shown as a row against the reference "
        "instead. The reference's own error is about the M = "
        f"{cfg['ref_nodes'] // 2} row's error / 3 if the grid converges at second order.",
        "**Cost**: CPU time per particle-step of a batch of "
        f"{BATCH} particles, one at each coupling step of the run (resolved: started from the "
        "accuracy run's concentration profiles, warmed up one step; shrinking core: staggered "
        "by one exact step), min / median / max over the repeats. *CPU, N = 1* is the "
        "accuracy run's own cost, mostly the fixed cost of an `advance` call. *internal "
        "steps*: RODAS4 steps (accepted + rejected) per coupling step of the accuracy run.",
    ]
    for phi, entry in wp.items():
        sections += [
            f"### phi = {phi:g}",
            wp_table(entry),
            f"Reference t(X = 0.5, 0.9) = "
            f"{', '.join(f'{t:.5f}' for t in entry['reference']['t'])} s; "
            f"interpolation error of t(X) from the coupling outputs (shrinking-core run "
            f"against Levenspiel's closed form): {entry['interpolation_error_s']:.1e} s.",
        ]
    sections += [
        "![work-precision](models_work_precision.png)",
        "## Scaling",
        "Cost per particle-step against N; boundary data change per particle and step "
        "(4 pre-built sets in turn: c_fluid +-1 %, T_fluid +-5 K), and for the resolved model "
        "also constant. Particles spread evenly over the run as above; below "
        f"{cfg['cover']} particles per call, several calls (each spread over the run) cover "
        f"{cfg['cover']} stages together, since one particle's cost depends ~20-fold on its "
        f"stage. Resolved: M = {SCALING_SCENE['nodes']}, phi = "
        f"{SCALING_SCENE['phi']:g}, rtol {SCALING_SCENE['rtol']:g} (the scene default), up to "
        f"N = {cfg['resolved_max_n']:g}. Shrinking core + heat: the heat equation on M = 20 "
        "nodes (`auto`: exact propagator) with the reaction heat as a source. Loops of 1 to "
        f"{cfg['max_steps']} steps (~{cfg['target']:g} s); each repeat starts from a fresh "
        f"system unless building one took > {REBUILD_LIMIT:g} s (*); loops over "
        f"{SLOW_STEP:g} s get at most 3 repeats.",
        scaling_table(rows),
        "CPU medians; the shrinking-core rows are those with changing data (exact in time, "
        "the data do not change its cost).",
        markdown_table(["N", *RATIOS], [[r["n"], *(f"{r[k]:.3g}" for k in RATIOS)] for r in rat]),
        "![scaling](models_scaling.png)",
        "## Interpretation",
        *interpretation(wp, rat, rows),
        "## Machine",
        "```json\n"
        + json.dumps(machine_info(("numpy", "scipy", "matplotlib"), ROOT), indent=1)
        + "\n```",
    ]
    found = models_verdicts(wp, rat)
    sections[2:2] = [
        "## Verdicts",
        "Every accuracy verdict is against the reference of this "
        "run, every speed verdict a ratio of two scenes measured in this run.",
        "\n".join(f"- {verdict_line(v)}" for v in found),
    ]
    report = "\n\n".join(sections) + "\n"
    (args.out / "report.md").write_text(report)
    write_results(
        args.out / "results.json",
        {
            "config": cfg,
            "quick": args.quick,
            "mode": "quick" if args.quick else "full",
            "work_precision": {str(k): v for k, v in wp.items()},
            "scaling": rows,
            "ratios": rat,
        },
        found,
        default=lambda o: o.tolist() if isinstance(o, np.ndarray) else float(o),
    )
    return report


def _order(coarse: float, fine: float, ratio: float) -> float:
    """Observed order of an error falling from ``coarse`` to ``fine`` over a ``ratio``."""
    return math.log(coarse / fine) / math.log(ratio) if coarse > 0 and fine > 0 else math.nan


def models_verdicts(wp: dict, rat: list[dict]) -> list[dict]:
    """Machine-readable verdicts: accuracy against this run's reference (failed steps, grid
    order, rtol agreement at every coupling time, the t(X) interpolation, the 1/phi^2 law)
    and the same-run ratio resolved / shrinking core at every N."""
    out = []
    for phi, entry in wp.items():
        res = [r for r in entry["rows"] if r["model"] == "resolved"]
        failed = sum(r["failed"] for r in entry["rows"]) + entry["reference"]["failed"]
        out.append(
            make_verdict(
                f"phi = {phi:g}: failed coupling steps, every accuracy run and the reference",
                failed,
                0,
            )
        )
        lo, hi = min(r["nodes"] for r in res), max(r["nodes"] for r in res)
        for rtol in sorted({r["rtol"] for r in res}):
            e = {r["nodes"]: r["max_dX"] for r in res if r["rtol"] == rtol}
            out.append(
                make_verdict(
                    f"phi = {phi:g}, rtol {rtol:g}: observed grid order of max |X - X_ref| over "
                    f"every coupling step, M = {lo} -> {hi}",
                    _order(e[lo], e[hi], hi / lo),
                    MIN_GRID_ORDER,
                    ">=",
                    reference=f"resolved M = {entry['reference']['nodes']}, "
                    f"rtol {entry['reference']['rtol']:g}, same run",
                )
            )
        loose = max(r["rtol"] for r in res)
        dX = max(
            float(np.abs(a["X"] - b["X"]).max())
            for a in res
            for b in res
            if a["nodes"] == b["nodes"] and a["rtol"] != b["rtol"]
        )
        out.append(
            make_verdict(
                f"phi = {phi:g}: max |X(rtol a) - X(rtol b)| over every coupling step and M",
                dX,
                loose,
            )
        )
        out.append(
            make_verdict(
                f"phi = {phi:g}: error of t(X) interpolated from the coupling "
                "outputs (shrinking core against Levenspiel's closed form)",
                entry["interpolation_error_s"],
                MAX_INTERPOLATION_S,
                unit="s",
            )
        )
    phis = sorted(wp)
    if len(phis) > 1:
        core = [next(r for r in wp[p]["rows"] if r["model"] == "shrinking_core") for p in phis]
        out.append(
            make_verdict(
                f"shrinking core against the resolved reference: observed order in phi of max "
                f"|X - X_ref|, phi = {phis[0]:g} -> {phis[-1]:g}",
                _order(core[0]["max_dX"], core[-1]["max_dX"], phis[-1] / phis[0]),
                MIN_PHI_ORDER,
                ">=",
            )
        )
    for r in rat:
        for key in ("resolved / shrinking core", "resolved / shrinking core + heat"):
            out.append(
                make_verdict(
                    f"{key}, CPU per particle-step (medians, changing data), N = {r['n']:g}",
                    r[key],
                    MIN_SPEEDUP,
                    ">=",
                    baseline="both measured in this run",
                )
            )
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="M = 10, 20 (reference M = 40), N up to 1e4 (resolved 1e3), 3 repeats, short loops",
    )
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats (5, quick 3)")
    parser.add_argument(
        "--resolved-max-n",
        type=int,
        default=None,
        help="largest N of the resolved model in the scaling (1e4, quick 1e3)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "bench" / "out" / "models",
        help="output folder (default bench/out/models)",
    )
    args = parser.parse_args(argv)
    limit_threads()
    cfg = dict(QUICK if args.quick else FULL)
    cfg["repeats"] = args.repeats or cfg["repeats"]
    cfg["resolved_max_n"] = args.resolved_max_n or cfg["resolved_max_n"]
    clock = Clock()
    profiles: dict = {}
    wp = work_precision(cfg, clock, profiles)
    key = tuple(SCALING_SCENE.values())
    if key not in profiles:
        profiles[key] = accuracy_run(ParticleSystem(resolved_scene(*key)), True)["snapshots"]
    rows = scaling(cfg, profiles[key], clock)
    args.out.mkdir(parents=True, exist_ok=True)
    report = write_report(args, cfg, wp, rows, clock)
    print(report)
    clock.log(f"done; report in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
