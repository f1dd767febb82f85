"""Skipping what a scene does not need: a mixed scene, resolved vs auto with an accuracy target.

Three scenes, each with half the particles small and half large, interleaved by id, driven
like a DEM client (T_fluid changing per particle and step, dt = 1 ms, M = 20):

* ``linear``: convection only, Bi = 1e-3 and 0.5 at h = 100 held; resolved = the exact
  propagator for everyone. ``auto`` takes it too: the exact step of a cached class costs
  less than the look for cheap particles alone, so the ratio is ~1 by design;
* ``linear, h per step``: the same with h per particle new every step (10 % spread, as a
  Nusselt correlation of each particle's slip velocity gives): there is no exact path
  (every step would need new propagator classes), so resolved = what ``auto`` does without
  an accuracy target (ros2, and batch CVODE for the small particles);
* ``radiating``: 1000 K particles in 1000 K gas, walls at 900 K (emissivity 0.8), Bi about
  2e-3 and 0.4 with radiation; resolved = what ``auto`` does without an accuracy target
  (a nonlinear scene: ros2 and batch CVODE).

Each against ``auto`` with ``solver.accuracy`` = 0.1 K, which skips and lumps the particles
whose error ledger allows. A fourth, ``reactive``: the stiff suite's target scene
(decomposition S -> A, T_act 15000 K, dT_ad 1000 K, Bi 1, rtol 1e-4, 160 steps), half of the
particles heating up and igniting at different times as in ``bench_stiff``'s target, half
burnt out at their gas temperature (equilibrium); resolved = rosenbrock (what ``auto`` does
there without targets), against ``auto`` with ``solver.accuracy`` = 0.1 K and
``solver.accuracy_concentration`` = 1e-4 kmol/m^3, which skips particles in equilibrium.
Reports cost per particle-step (min / median / max of repeats,
wall and CPU), the ratio to the resolved run measured in the same run, and the max
difference of T_surface / T_centre / T_mean against the resolved run.

    python -m bench.bench_skip [--quick] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from bench._common import (
    Clock,
    format_time,
    limit_threads,
    machine_info,
    make_verdict,
    markdown_table,
    summary,
    time_repeats,
    write_results,
)
from tests.support import stiff_cases as sc

ROOT = Path(__file__).resolve().parent.parent

TARGET_RATIO = 0.6
ACCURACY = 0.1
#: The reactive scene's concentration target, kmol/m^3 (the solid starts at 10).
ACCURACY_CONCENTRATION = 1e-4

#: scene name -> (material, boundary, (small, large) radius m, initial K, T_fluid mean K,
#: relative spread of h per particle and step; 0: held)
SCENES = {
    "linear": (
        {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
        {"h_fluid": 100.0},
        (1e-5, 5e-3),
        600.0,
        600.0,
        0.0,
    ),
    "linear, h per step": (
        {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
        {"h_fluid": 100.0},
        (1e-5, 5e-3),
        600.0,
        600.0,
        0.1,
    ),
    "radiating": (
        {"density": 2000.0, "heat_capacity": 800.0, "conductivity": 2.0, "emissivity": 0.8},
        {"h_fluid": 50.0, "T_radiation": 900.0},
        (2e-5, 5e-3),
        1000.0,
        1000.0,
        0.0,
    ),
}


def make(scene: str, n: int, accuracy: float | None) -> ParticleSystem:
    material, boundary, (small, large), T0, _, _ = SCENES[scene]
    solver = {"integrator": "auto", **({"accuracy": accuracy} if accuracy else {})}
    system = ParticleSystem(
        Scene.from_dict(
            {"grid": {"nodes": 20}, "material": material, "boundary": boundary, "solver": solver}
        )
    )
    system.add(np.arange(n), np.where(np.arange(n) % 2 == 0, small, large), T0)
    return system


def drive(systems, n, steps, T_fluid, h_fluid, h_spread=0.0, seed=0):
    """Advance all systems with the same data; per system: wall, cpu, every step's outputs
    and the method counts.

    ``h_spread``: h per particle new every step, ``h_fluid (1 + h_spread N(0, 1))`` (0: the
    scene's h held).
    """
    rng = np.random.default_rng(seed)
    ids = np.arange(n)
    data = [
        {"T_fluid": T_fluid + 5.0 * np.sin(0.01 * k) + rng.normal(0, 0.5, n)} for k in range(steps)
    ]
    if h_spread:
        for bc in data:
            bc["h_fluid"] = h_fluid * np.clip(1.0 + h_spread * rng.normal(size=n), 0.5, 1.5)
    outs = {}
    for name, system in systems.items():
        got = []

        def run(system=system, got=got):
            for bc in data:
                got.append(
                    system.advance(
                        ids, 1e-3, bc, outputs=("T_surface", "T_centre", "T_mean")
                    ).outputs
                )

        wall, cpu = time_repeats(run, 1)
        outs[name] = (wall[0], cpu[0], got, dict(system.method_counts))
    return outs


def ratios(walls: dict, cpus: dict) -> dict:
    """Per repeat auto / resolved, wall and CPU, and the wall ratios' median."""
    ratio = [a / b for a, b in zip(walls["auto"], walls["resolved"], strict=True)]
    cpu_ratio = [a / b for a, b in zip(cpus["auto"], cpus["resolved"], strict=True)]
    return {
        "walls": walls,
        "cpus": cpus,
        "ratio": ratio,
        "cpu_ratio": cpu_ratio,
        "median_ratio": summary(ratio)["median"],
    }


def log_repeat(clock: Clock, what: str, r: int, repeats: int, walls: dict) -> None:
    """One progress line: the repeat's cost per particle-step, resolved and auto."""
    clock.log(
        f"{what} repeat {r + 1}/{repeats}: resolved {format_time(walls['resolved'][-1])}"
        f", auto {format_time(walls['auto'][-1])} per particle-step"
    )


def measure(scene: str, n: int, steps: int, repeats: int, clock: Clock) -> dict:
    """Repeats of the resolved and the auto run of one scene, with the same data."""
    walls = {"resolved": [], "auto": []}
    cpus = {"resolved": [], "auto": []}
    dev = 0.0
    methods = {}
    for r in range(repeats):
        systems = {"resolved": make(scene, n, None), "auto": make(scene, n, ACCURACY)}
        for s in systems.values():  # warm-up: propagators, row order
            s.advance(np.arange(n), 1e-3, {"T_fluid": SCENES[scene][4]})
        _, boundary, _, _, T_fluid, h_spread = SCENES[scene]
        out = drive(systems, n, steps, T_fluid, boundary["h_fluid"], h_spread, seed=r)
        for name in walls:
            walls[name].append(out[name][0] / (n * steps))
            cpus[name].append(out[name][1] / (n * steps))
        for a, b in zip(out["auto"][2], out["resolved"][2], strict=True):  # every step
            dev = max(dev, max(float(np.abs(a[k] - b[k]).max()) for k in a))
        methods = {"resolved": out["resolved"][3], "auto": out["auto"][3]}
        log_repeat(clock, scene, r, repeats, walls)
    result = ratios(walls, cpus)
    med = result["median_ratio"]
    return {
        **result,
        "max_deviation_K": dev,
        "methods": methods,
        "steps": steps,
        "repeats": repeats,
        "verdict": "PASS" if med <= TARGET_RATIO and dev <= ACCURACY else "FAIL",
    }


def make_reactive(n: int, skip: bool, igniting: float = 0.5) -> tuple[ParticleSystem, np.ndarray]:
    """The reactive mixed scene: the first ``igniting`` of the particles heat up and ignite,
    the others sit burnt out at their gas temperature."""
    data = sc.scene_mapping(**sc.TARGET_SCENE, rtol=sc.RTOL_RUN, integrator="auto")
    if skip:
        data["solver"].update(accuracy=ACCURACY, accuracy_concentration=ACCURACY_CONCENTRATION)
    T0, T_fluid = sc.target_data(n)
    half = int(round(igniting * n))
    T0[half:] = T_fluid[half:]
    system = ParticleSystem(Scene.from_dict(data))
    if half:
        system.add(np.arange(half), sc.R_REF, T0[:half])
    system.add(np.arange(half, n), sc.R_REF, T0[half:], c_initial=np.zeros((n - half, 2)))
    return system, T_fluid


def measure_reactive(n: int, steps: int, repeats: int, clock: Clock, igniting: float = 0.5) -> dict:
    """Repeats of the resolved and the skipping run of the reactive mixed scene."""
    walls = {"resolved": [], "auto": []}
    cpus = {"resolved": [], "auto": []}
    dev_T = dev_c = 0.0
    methods = {}
    ids = np.arange(n)
    outputs = ("T_centre", "conversion")
    for r in range(repeats):
        systems = {
            "resolved": make_reactive(n, False, igniting),
            "auto": make_reactive(n, True, igniting),
        }
        trace = {}
        for name, (system, T_fluid) in systems.items():
            bc = {"T_fluid": T_fluid}
            got = []

            def run(system=system, bc=bc, got=got):
                for _ in range(steps):
                    got.append(system.advance(ids, sc.TARGET_DT, bc, outputs=outputs).outputs)

            wall, cpu = time_repeats(run, 1)
            walls[name].append(wall[0] / (n * steps))
            cpus[name].append(cpu[0] / (n * steps))
            trace[name] = got
            methods[name] = dict(system.method_counts)
        for a, b in zip(trace["auto"], trace["resolved"], strict=True):
            dev_T = max(dev_T, float(np.abs(a["T_centre"] - b["T_centre"]).max()))
            dev_c = max(dev_c, float(np.abs(a["conversion"] - b["conversion"]).max()))
        log_repeat(clock, f"reactive ({igniting:.0%} igniting)", r, repeats, walls)
    result = ratios(walls, cpus)
    within = dev_T <= ACCURACY and dev_c * sc.C_SOLID <= ACCURACY_CONCENTRATION
    return {
        **result,
        "max_deviation_K": dev_T,
        "max_deviation_conversion": dev_c,
        "methods": methods,
        "steps": steps,
        "repeats": repeats,
        "igniting": igniting,
        "within": within,
    }


def skip_verdicts(results: dict) -> list[dict]:
    """Machine-readable verdicts: each heat scene's cost ratio and deviation, each reactive
    run's deviations (the issue sets no cost target for reactive scenes)."""
    out = []
    for name, res in results.items():
        if name.startswith("reactive"):
            out += [
                make_verdict(
                    f"{name}: max |T_centre - resolved| over every step",
                    res["max_deviation_K"],
                    ACCURACY,
                    unit="K",
                ),
                make_verdict(
                    f"{name}: max |conversion - resolved| c_solid over every step",
                    res["max_deviation_conversion"] * sc.C_SOLID,
                    ACCURACY_CONCENTRATION,
                    unit="kmol/m^3",
                ),
            ]
        elif isinstance(res, dict) and "median_ratio" in res:
            out += [
                make_verdict(
                    f"{name}: auto / resolved wall time (median)", res["median_ratio"], TARGET_RATIO
                ),
                make_verdict(
                    f"{name}: max deviation from resolved over every step",
                    res["max_deviation_K"],
                    ACCURACY,
                    unit="K",
                ),
            ]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="N = 1e3, fewer steps")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "skip")
    args = parser.parse_args(argv)
    limit_threads()
    clock = Clock()
    n = 1000 if args.quick else 10000
    plan = {
        "linear": (100, 3) if args.quick else (200, 5),
        "linear, h per step": (20, 2) if args.quick else (40, 3),
        "radiating": (30, 2) if args.quick else (60, 3),
    }
    results = {scene: measure(scene, n, *plan[scene], clock) for scene in SCENES}
    reactive = {
        share: measure_reactive(
            n, 60 if args.quick else sc.TARGET_STEPS, 2 if args.quick else 3, clock, share
        )
        for share in (0.5, 0.0)
    }
    sections = [
        "# Skipping: mixed scenes, resolved vs auto with an accuracy target",
        f"N = {n}, half small and half large particles interleaved by id, M = 20, "
        f"dt = 1 ms; solver.accuracy = {ACCURACY} K; T_fluid = mean + 5 sin(0.01 k) "
        "+ N(0, 0.5) K per particle and step.",
    ]
    for scene, res in results.items():
        material, boundary, (small, large), T0, _, h_spread = SCENES[scene]
        rows = [
            [
                name,
                *(format_time(summary(res["walls"][name])[k]) for k in ("min", "median", "max")),
                format_time(summary(res["cpus"][name])["median"]),
            ]
            for name in res["walls"]
        ]
        sections += [
            f"## {scene}",
            f"Material {material}, boundary {boundary}"
            + (f" (h x (1 + {h_spread:g} N(0, 1)) per particle and step)" if h_spread else "")
            + f", radii {small:g} / {large:g} m, T0 = {T0:g} K; {res['steps']} steps x "
            f"{res['repeats']} repeats.",
            markdown_table(["run", "min", "median", "max", "CPU median"], rows),
            f"{scene}: auto / resolved median {res['median_ratio']:.3f} (wall), "
            f"{summary(res['cpu_ratio'])['median']:.3f} (CPU); target <= {TARGET_RATIO}. "
            f"Max deviation from the resolved run over every step: "
            f"{res['max_deviation_K']:.3g} K (target "
            f"{ACCURACY} K). Methods: resolved {res['methods']['resolved']}, auto "
            f"{res['methods']['auto']}. **{res['verdict']}**"
            + (
                " (the exact path is cheaper than any lumping: auto takes it for everyone)"
                if res["methods"]["auto"].keys() == {"exact"}
                else ""
            ),
        ]
    for share, res in reactive.items():
        rows = [
            [
                name,
                *(format_time(summary(res["walls"][name])[k]) for k in ("min", "median", "max")),
                format_time(summary(res["cpus"][name])["median"]),
            ]
            for name in res["walls"]
        ]
        what = (
            f"{share:.0%} of the particles igniting over the run, the others burnt out "
            "at their gas temperature"
            if share
            else "every particle burnt out at its "
            "gas temperature (what skipping one costs against resolving it)"
        )
        sections += [
            f"## reactive, {share:.0%} igniting",
            f"The stiff suite's target scene (Bi 1, Da 1, rtol {sc.RTOL_RUN:g}), {what}; auto "
            f"with solver.accuracy = {ACCURACY} K and accuracy_concentration = "
            f"{ACCURACY_CONCENTRATION:g} kmol/m^3 against rosenbrock for all; {res['steps']} "
            f"steps x {res['repeats']} repeats.",
            markdown_table(["run", "min", "median", "max", "CPU median"], rows),
            f"reactive, {share:.0%} igniting: auto / resolved median {res['median_ratio']:.3f} "
            f"(wall), {summary(res['cpu_ratio'])['median']:.3f} (CPU); the issue sets no "
            "target for reactive scenes (its 0.6 is the heat scene's). Max deviation from the "
            f"resolved run over every step: T_centre {res['max_deviation_K']:.3g} K (target "
            f"{ACCURACY} K), conversion {res['max_deviation_conversion']:.3g} (target "
            f"{ACCURACY_CONCENTRATION / sc.C_SOLID:g}): "
            f"**{'within' if res['within'] else 'NOT within'} the targets**. Methods: "
            f"resolved {res['methods']['resolved']}, auto {res['methods']['auto']}.",
        ]
    results.update({f"reactive {share:.0%} igniting": res for share, res in reactive.items()})
    sections.append(
        "Machine: " + json.dumps(machine_info(("numpy", "scipy", "scikit-sundae"), ROOT))
    )
    report = "\n\n".join(sections)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "report.md").write_text(report + "\n")
    write_results(args.out / "results.json", results, skip_verdicts(results))
    print(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
