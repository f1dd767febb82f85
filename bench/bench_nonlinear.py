"""Benchmark of a nonlinear heat scene: ``ros2`` against batch CVODE, cost and error.

The paper's cooled sphere (R = 5 mm, rho = 1000 kg/m3, h = 100 W/(m2 K), T0 = 800 K) with
temperature laws lambda(T) = 1 + 1e-3 (T - 300) W/(m K) and c_p(T) = 200 + 0.25 T + 1e-4 T^2
J/(kg K) (284 at 300 K, 464 at 800 K), M = 20 nodes, coupling step dt = 1 ms, T_fluid =
300 + 50 sin(phase_p + 2 pi k / 16) K differing per particle and from step to step, driven
like a DEM client (``ParticleSystem.advance(ids, dt, boundary=...)`` every step). All runs
start from the same profile (0.1 s into the cooling, by CVODE at rtol 1e-10) and do the
same steps with the same data. Measured:

* cost per particle-step (wall and CPU, min / median / max over repeats) at N = 1e4
  (1e3 with ``--quick``) and N = 10, for ``ros2`` and ``cvode`` at rtol 1e-4, 1e-6
  (the scene default) and 1e-8 (atol = rtol K);
* max node error at the end against CVODE at rtol 1e-10 on a subset of the particles
  with the same data;
* ros2's internal steps per particle-step, the fraction of them rejected, and how often
  its first step was shortened by the prediction (``predicted``);
* the verdicts against the issue's targets at N = 1e4, one thread: ros2 <= 300 ns per
  particle-step at rtol 1e-4 and <= 1 us at 1e-6, and its ratio to the numpy ros2 of the
  commit before the compiled loop (``bench/baseline_ros2_numpy.py``) in the same run.

Run ``python -m bench.bench_nonlinear [--quick] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import gc
import os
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
from bench.baseline_ros2_numpy import Ros2Integrator as BaselineRos2

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

RADIUS, DENSITY, H_FLUID, T0, T_FLUID = 5e-3, 1000.0, 100.0, 800.0, 300.0
CONDUCTIVITY = {"polynomial": [0.7, 1e-3]}  # 1 + 1e-3 (T - 300) W/(m K)
HEAT_CAPACITY = {"polynomial": [200.0, 0.25, 1e-4]}  # J/(kg K)
DT, NODES, T_START = 1e-3, 20, 0.1
TARGET, N_TARGET, DEFAULT_RTOL = 300e-9, 10_000, 1e-6
#: The issue's targets per particle-step at N = 1e4, one thread: rtol -> s.
TARGETS = {1e-4: 300e-9, 1e-6: 1e-6}
RTOLS = (1e-4, 1e-6, 1e-8)
FULL = dict(n=10_000, n_small=10, repeats=5, steps=10, n_ref=16)
QUICK = dict(n=1_000, n_small=10, repeats=3, steps=5, n_ref=8)


def make_scene(rtol: float) -> Scene:
    return Scene.from_dict(
        {
            "grid": {"nodes": NODES},
            "material": {
                "density": DENSITY,
                "heat_capacity": HEAT_CAPACITY,
                "conductivity": CONDUCTIVITY,
            },
            "boundary": {"kind": "flux", "T_fluid": T_FLUID, "h_fluid": H_FLUID},
            # scene files cannot name ros2 yet: the method is given to ParticleSystem
            "solver": {"integrator": "cvode", "rtol": rtol, "atol": rtol},
        }
    )


def start_profile() -> np.ndarray:
    """The profile 0.1 s into the cooling (T_fluid 300 K), CVODE at rtol 1e-10."""
    system = ParticleSystem(make_scene(1e-10), integrator="cvode")
    system.add([0], RADIUS, T0)
    for _ in range(int(round(T_START / DT))):
        system.advance([0], DT)
    return system.outputs([0], ["T_profile"])["T_profile"][0]


def boundaries(n: int, count: int = 16) -> list[dict[str, np.ndarray]]:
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


def run(
    method: str, rtol: float, n: int, profile: np.ndarray, cfg: dict, timed: bool = True
) -> dict:
    """Warm-up (2 steps) then ``repeats`` timed loops of ``steps`` steps; the end state."""
    system = ParticleSystem(make_scene(rtol), integrator="ros2" if method == "numpy" else method)
    if method == "numpy":  # the numpy ros2 of the commit before the compiled loop
        system.integrator = BaselineRos2(system.model, system.scene.solver)
    ids = np.arange(n)
    system.add(ids, RADIUS, np.tile(profile, (n, 1)))
    data = boundaries(n)
    k = [0]

    def step() -> None:
        res = system.advance(ids, DT, boundary=data[k[0] % len(data)])
        k[0] += 1
        if not res.ok.all():
            raise RuntimeError(f"{method} failed: {res.report.messages[:3]}")

    def loop() -> None:
        for _ in range(cfg["steps"]):
            step()

    step()
    step()
    gc.collect()
    gc.disable()
    try:
        wall, cpu = time_repeats(loop, cfg["repeats"] if timed else 1)
    finally:
        gc.enable()
    work = n * cfg["steps"]
    T = system.outputs(ids, ["T_profile"])["T_profile"]
    return {
        "method": method,
        "rtol": rtol,
        "n": n,
        "steps_total": k[0],
        "wall_s": wall,
        "cpu_s": cpu,
        "per_particle_step": summary(wall, 1.0 / work),
        "cpu_per_particle_step": summary(cpu, 1.0 / work),
        "T": T,
        "counters": dict(system.integrator.totals),
    }


def reference(rows: np.ndarray, n: int, steps: int, profile: np.ndarray) -> np.ndarray:
    """CVODE at rtol 1e-10 on the particles ``rows`` of an N-particle run, same data."""
    system = ParticleSystem(make_scene(1e-10), integrator="cvode")
    ids = np.arange(rows.size)
    system.add(ids, RADIUS, np.tile(profile, (rows.size, 1)))
    data = boundaries(n)
    for k in range(steps):
        system.advance(ids, DT, boundary={f: v[rows] for f, v in data[k % len(data)].items()})
    return system.outputs(ids, ["T_profile"])["T_profile"]


def measure(cfg: dict, clock: Clock) -> dict:
    profile = start_profile()
    clock.log(
        f"start profile at t = {T_START} s: centre {profile[0]:.2f} K, surface {profile[-1]:.2f} K"
    )
    rows = []
    refs: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for n in (cfg["n"], cfg["n_small"]):
        sub = np.unique(np.linspace(0, n - 1, min(cfg["n_ref"], n)).astype(int))
        steps_total = 2 + cfg["repeats"] * cfg["steps"]
        refs[n] = (sub, reference(sub, n, steps_total, profile))
        clock.log(f"reference N={n}: CVODE rtol 1e-10 on {sub.size} particles, {steps_total} steps")
        plan = (
            [(m, r) for m in ("ros2", "numpy", "cvode") for r in RTOLS]
            if n == cfg["n"]
            else [("ros2", DEFAULT_RTOL), ("cvode", DEFAULT_RTOL)]
        )
        for method, rtol in plan:
            row = run(method, rtol, n, profile, cfg)
            sub, ref = refs[n]
            assert row["steps_total"] == steps_total
            row["max_error"] = float(np.abs(row.pop("T")[sub] - ref).max())
            rows.append(row)
            s, c = row["per_particle_step"], row["cpu_per_particle_step"]
            clock.log(
                f"{method:5s} rtol={rtol:.0e} N={n:<6d} median {format_time(s['median'])}"
                f" [{format_time(s['min'])} .. {format_time(s['max'])}] per particle-"
                f"step, CPU {format_time(c['median'])}; max error {row['max_error']:.2e}"
                f" K; {row['counters']}"
            )
    return {"rows": rows, "profile": profile.tolist()}


def find(rows, method, rtol, n):
    for r in rows:
        if r["method"] == method and r["rtol"] == rtol and r["n"] == n:
            return r
    return None


def nonlinear_verdicts(rows: list[dict], n: int) -> list[dict]:
    """ros2's cost at its default tolerance against the target (machine-readable); a run
    at another N than the target's fails, as the report says."""
    verdicts = []
    for rtol, target in TARGETS.items():
        ros2, base = find(rows, "ros2", rtol, n), find(rows, "numpy", rtol, n)
        v = make_verdict(
            f"ros2 (compiled, one thread) at rtol {rtol:g}, N = {n:g}: wall time per "
            "particle-step (median)",
            ros2["per_particle_step"]["median"],
            target,
            unit="s",
            n=n,
        )
        if n != N_TARGET:
            v.update({"pass": False, "note": f"measured at N = {n:g}, not {N_TARGET:g}"})
        verdicts.append(v)
        verdicts.append(
            make_verdict(
                f"ros2 compiled / numpy baseline at rtol {rtol:g} (same run, median wall)",
                ros2["per_particle_step"]["median"] / base["per_particle_step"]["median"],
                1.0,
                "<=",
            )
        )
        verdicts.append(
            make_verdict(
                f"ros2 max error at rtol {rtol:g}, compiled - numpy baseline",
                ros2["max_error"] - base["max_error"],
                10.0 * rtol * T0,
                "<=",
                unit="K",
            )
        )
    return verdicts


def verdict(rows: list[dict], n: int) -> str:
    """The issue's targets (:data:`TARGETS`) in words, with the same-run numpy baseline."""
    lines = []
    for rtol, target in TARGETS.items():
        ros2, base = find(rows, "ros2", rtol, n), find(rows, "numpy", rtol, n)
        cvode = find(rows, "cvode", rtol, n)
        cost, cpu = ros2["per_particle_step"]["median"], ros2["cpu_per_particle_step"]["median"]
        word = "PASS" if cost <= target and n == N_TARGET else "FAIL"
        note = "" if n == N_TARGET else f" (measured at N = {n:g}, not the target's 1e4)"
        lines.append(
            f"- **{word}** at rtol = atol = {rtol:g}: ros2 costs {format_time(cost)} per "
            f"particle-step (median wall; CPU {format_time(cpu)}) at N = {n:g}{note} "
            f"against the <= {format_time(target)} target; the numpy "
            f"baseline of the same run {format_time(base['per_particle_step']['median'])} "
            f"(ratio {cost / base['per_particle_step']['median']:.2f}); max error "
            f"{ros2['max_error']:.2e} K (numpy {base['max_error']:.2e} K) against CVODE rtol "
            f"1e-10; batch CVODE {format_time(cvode['per_particle_step']['median'])}, max error "
            f"{cvode['max_error']:.2e} K."
        )
    return "\n".join(lines)


def plot(rows: list[dict], n: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    fig, ax = plt.subplots(figsize=(8.5, 5.5))
    for method, colour in (("ros2", "C0"), ("cvode", "C1")):
        items = sorted(
            (r for r in rows if r["method"] == method and r["n"] == n), key=lambda r: -r["rtol"]
        )
        x = [r["per_particle_step"]["median"] for r in items]
        lo = [r["per_particle_step"]["median"] - r["per_particle_step"]["min"] for r in items]
        hi = [r["per_particle_step"]["max"] - r["per_particle_step"]["median"] for r in items]
        y = [max(r["max_error"], 1e-14) for r in items]
        ax.errorbar(x, y, xerr=[lo, hi], marker="o", color=colour, capsize=3, label=method)
        for xi, yi, r in zip(x, y, items, strict=True):
            ax.annotate(
                f"rtol {r['rtol']:.0e}",
                (xi, yi),
                textcoords="offset points",
                xytext=(5, 5),
                fontsize=8,
                color=colour,
            )
    ax.axvline(TARGET, color="C0", ls=":", label="target ros2 <= 300 ns")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: format_time(v)))
    ax.set_xlabel(f"wall time per particle-step (median; bars min..max), N = {n:g}")
    ax.set_ylabel("max |T - CVODE rtol 1e-10| at the end, K")
    ax.set_title(f"Nonlinear cooled sphere (lambda(T), c_p(T)), M = {NODES}, dt = 1 ms")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def report(data: dict, path: Path) -> str:
    cfg, info, rows = data["config"], data["machine"], data["rows"]
    n = cfg["n"]
    table = []
    for r in rows:
        s, c = r["per_particle_step"], r["cpu_per_particle_step"]
        cv = find(rows, "cvode", r["rtol"], r["n"])
        steps = r["counters"].get("steps")
        rejected, predicted = r["counters"].get("rejected"), r["counters"].get("predicted")
        table.append(
            [
                r["method"],
                f"{r['rtol']:.0e}",
                f"{r['n']:g}",
                format_time(s["min"]),
                format_time(s["median"]),
                format_time(s["max"]),
                format_time(c["median"]),
                f"{r['max_error']:.2e}",
                f"{s['median'] / cv['per_particle_step']['median']:.3f}" if cv else "-",
                "-" if steps is None else f"{steps / (r['n'] * r['steps_total']):.2f}",
                "-" if rejected is None or not steps else f"{rejected / steps:.3f}",
                "-" if predicted is None else f"{predicted / (r['n'] * r['steps_total']):.3f}",
            ]
        )
    lines = [
        "# Nonlinear heat scene benchmark: ros2 against batch CVODE",
        "",
        "`" + " ".join(["python -m bench.bench_nonlinear", *data["argv"]]) + "`",
        "",
        "Cooled sphere R = 5 mm, rho = 1000 kg/m3, lambda(T) = 1 + 1e-3 (T - 300) W/(m K), "
        "c_p(T) = 200 + 0.25 T + 1e-4 T^2 J/(kg K), h = 100 W/(m2 K), M = 20, dt = 1 ms, "
        "T_fluid = 300 + 50 sin(phase_p + 2 pi k / 16) K per particle and step; every run "
        f"starts from the profile at t = {T_START} s (CVODE rtol 1e-10), is warmed up 2 steps "
        f"and then timed {cfg['repeats']} x {cfg['steps']} steps (garbage collector off); "
        "atol = rtol (K). Error: max over nodes of the end state against CVODE at rtol 1e-10 "
        f"on {cfg['n_ref']} of the particles with the same data.",
        "",
        "## Verdict (issue targets: ros2 <= 300 ns at rtol 1e-4, <= 1 us at 1e-6, N = 1e4)",
        "",
        verdict(rows, n),
        "",
        "## Machine",
        "",
        markdown_table(
            ["", ""],
            [
                ["date", info["date"]],
                ["CPU", info["cpu"]],
                ["cores", f"{info['logical_cores']} logical, {info['usable_cores']} usable"],
                ["python", info["python"]],
                *[[k, v] for k, v in info["versions"].items()],
                ["parscale commit", info.get("git", "unknown")],
                ["BLAS threads", ", ".join(f"{k}={v}" for k, v in info["threads"].items())],
                ["allocator", info["allocator"]],
                ["load average at start", str(info["load_average"])],
                ["load average at end", str(data["load_average_end"])],
                ["run time", f"{data['wall_s']:.0f} s"],
            ],
            align="ll",
        ),
        "",
        "## Cost and error",
        "",
        markdown_table(
            [
                "method",
                "rtol",
                "N",
                "wall min",
                "wall median",
                "wall max",
                "CPU median",
                "max error, K",
                "wall / cvode (same rtol, N)",
                "internal steps per particle-step",
                "rejected / steps",
                "first step shortened by the prediction, per particle-step",
            ],
            table,
        ),
        "",
        "![work-precision](nonlinear_work_precision.png)",
        "",
    ]
    text = "\n".join(lines)
    path.write_text(text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 1e3, fewer repeats")
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "bench" / "out" / "nonlinear",
        help="output folder (default bench/out/nonlinear)",
    )
    args = parser.parse_args(argv)
    limit_threads()
    from parscale.server.threads import set_threads

    set_threads(1)  # the targets are one core's
    cfg = dict(QUICK if args.quick else FULL)
    clock = Clock()
    args.out.mkdir(parents=True, exist_ok=True)
    info = machine_info(("numpy", "scipy", "scikit-sundae", "parscale"), ROOT)
    clock.log(
        f"{info['cpu']}, load {info['load_average']}; "
        f"{'quick' if args.quick else 'full'} run -> {args.out}"
    )
    data = {
        "argv": list(argv if argv is not None else sys.argv[1:]),
        "config": cfg,
        "machine": info,
        **measure(cfg, clock),
    }
    data["load_average_end"] = os.getloadavg() if hasattr(os, "getloadavg") else None
    data["wall_s"] = clock()
    plot(data["rows"], cfg["n"], args.out / "nonlinear_work_precision.png")
    write_results(
        args.out / "results.json", data, nonlinear_verdicts(data["rows"], cfg["n"]), default=float
    )
    text = report(data, args.out / "report.md")
    print()
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
