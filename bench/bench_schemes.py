"""Work-precision of the radial schemes: finite volumes (``fv``) against ``spectral``.

Each scheme at a ladder of node counts on the heat cases of the verification pages,
stepped through ``ParticleSystem.advance`` as a DEM client does:

* ``cooled``: the paper's cooled sphere (R = 5 mm, rho c = 3e5 J/(m3 K), lambda = 1
  W/(m K), h = 100 W/(m2 K): Bi = 0.5, T0 = 800 K, T_fluid = 300 K), exact path,
  dt = 0.01 s, error over every step from 0.5 s to 10 s against Crank's series;
* ``dirichlet``: the surface held at 300 K, exact path, from Fo = 0.02 to 0.5 (dt = Fo
  0.01), against Crank's series;
* ``flux``: a constant heat flow -2 W into the surface, exact path, from Fo = 0.02 to
  0.5, against Carslaw-Jaeger's series;
* ``lambda(T)``: the cooled sphere with lambda = 0.7 + 1e-3 T W/(m K), ``ros2`` at rtol
  1e-8, dt = 0.01 s, error over every step from 0.5 s to 5 s against the spectral
  scheme at 24 nodes by CVODE at rtol 1e-11 (itself checked against the FV scheme at
  M = 161 and 321 extrapolated, reported).

Error: the max nodal error in units of the temperature span (500 K). Cost: wall and
CPU time per particle-step (min / median / max over repeats) at N = 1e4 particles
(1e3 with ``--quick``; the ros2 runs at 1e3 and 300) of the same scene, all in the
same run, every particle from the profile at the start of the error window. Wen's reaction (steady
first-order reaction, Thiele 1.58, 3.16, 30, surface concentration held): the
effectiveness factor and the profile error of each scheme's operator against the
sinh solution. Wen's transient case (``wen front``: the original's Wen scene, Sh = 50,
the rate constant scaled to Thiele 1.58, 3.16 and 30, 4.5 s at dt = 0.01 s by
rosenbrock at rtol 1e-8): the max error of the conversion over every step against FV at
M = 160 and 320 (rosenbrock, rtol 1e-10) Richardson-extrapolated, and the CPU time per
particle-step of N_wen particles over windows of 10 steps from where the reference's
conversion first reaches 0.1, 0.3, 0.5, 0.7 and 0.9 (the front at several depths); which
scheme wins at equal cost follows. Verdicts: the spectral cooled sphere at 16 nodes (the
most nodes up to 16 within 1e-5 of the span) costs no more CPU time per particle-step
than FV M = 20 exact; the transient Wen references are converged (their own error a
tenth of the smallest they judge) and both schemes converge towards them.

Run ``python -m bench.bench_schemes [--quick] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
from pathlib import Path

import numpy as np
from parscale.server.grid import make_grid
from parscale.server.models.heat_spectral import heat_conduction
from parscale.server.references_heat import dirichlet_sphere, flux_sphere, robin_sphere
from parscale.server.scene import DEFAULT_GRID, Scene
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

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

R, RHO, CP, LAM, H, T0, T_ENV = 5e-3, 1000.0, 300.0, 1.0, 100.0, 800.0, 300.0
A = LAM / (RHO * CP)
TAU = R * R / A  # 75 s
SPAN = T0 - T_ENV
LAW = {"polynomial": [0.7, 1e-3]}
NODES = {"fv": (10, 20, 40, 80, 160), "spectral": (6, 8, 10, 12, 16)}
THIELE = (1.58, 3.16, 30.0)
#: particles of the exact-path cost runs, and of the ros2 ones (lambda(T): 1e3 particles
#: take ~0.5 s per coupling step at rtol 1e-8)
FULL = dict(
    n=10_000, n_ros2=1_000, repeats=5, steps=20, n_wen=200, wen_repeats=3, wen_reference=(160, 320)
)
QUICK = dict(
    n=1_000, n_ros2=300, repeats=3, steps=10, n_wen=50, wen_repeats=1, wen_reference=(80, 160)
)
#: Wen's transient case: node ladders, the coupling step and end (s), the cost windows
#: (each WEN_COST_STEPS steps from where the reference conversion first reaches a level)
WEN_NODES = {"fv": (10, 20, 40, 80), "spectral": (6, 8, 12, 16, 24)}
WEN_DT, WEN_END, WEN_COST_STEPS = 0.01, 4.5, 10
WEN_COST_LEVELS = (0.1, 0.3, 0.5, 0.7, 0.9)
#: the pre-exponential factor of Wen's scene (Thiele 1.58); Thiele scales with sqrt(A)
WEN_A, WEN_THIELE = 2000.0, 1.58
TARGET_SPAN = 1e-5


def scene(scheme: str, nodes: int, case: str, integrator: str, rtol: float = 1e-6) -> Scene:
    boundary = {
        "cooled": {"kind": "flux", "T_fluid": T_ENV, "h_fluid": H},
        "lambda(T)": {"kind": "flux", "T_fluid": T_ENV, "h_fluid": H},
        "dirichlet": {"kind": "dirichlet", "T_wall": T_ENV},
        "flux": {"kind": "flux", "h_fluid": 0.0, "Q_imposed": -2.0},
    }[case]
    lam = LAW if case == "lambda(T)" else LAM
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": scheme},
            "material": {"density": RHO, "heat_capacity": CP, "conductivity": lam},
            "boundary": boundary,
            "solver": {"integrator": integrator, "rtol": rtol, "atol": rtol},
        }
    )


#: case -> (integrator, rtol, dt s, error from s, to s)
RUNS = {
    "cooled": ("exact", 1e-6, 0.01, 0.5, 10.0),
    "dirichlet": ("exact", 1e-6, 0.01 * TAU, 0.02 * TAU, 0.5 * TAU),
    "flux": ("exact", 1e-6, 0.01 * TAU, 0.02 * TAU, 0.5 * TAU),
    "lambda(T)": ("ros2", 1e-8, 0.01, 0.5, 5.0),
}


def series(case: str, xi: np.ndarray, t: float) -> np.ndarray:
    if case == "cooled":
        return robin_sphere(xi, t, radius=R, diffusivity=A, biot=H * R / LAM, T0=T0, T_env=T_ENV)
    if case == "dirichlet":
        return dirichlet_sphere(xi, t, radius=R, diffusivity=A, T0=T0, T_surface=T_ENV)
    return flux_sphere(xi, t, radius=R, conductivity=LAM, diffusivity=A, Q=-2.0, T0=T0)


def interpolate(grid, values: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """The spectral polynomial in s = xi^2 through the node values, at ``xi``."""
    s_nodes, s = grid.s, xi * xi
    out = np.empty_like(s)
    b = np.array([1.0 / np.prod(s_nodes[j] - np.delete(s_nodes, j)) for j in range(s_nodes.size)])
    for k, sk in enumerate(s):
        d = sk - s_nodes
        hit = np.flatnonzero(d == 0.0)
        if hit.size:
            out[k] = values[hit[0]]
        else:
            out[k] = (b / d) @ values / (b / d).sum()
    return out


def trajectory(scheme: str, nodes: int, case: str, integrator: str, rtol: float, dt, t_end):
    """Node temperatures at every step (list of (t, T)) of one particle."""
    system = ParticleSystem(scene(scheme, nodes, case, integrator, rtol))
    system.add(np.arange(1), R, T0)
    out = []
    for k in range(1, int(round(t_end / dt)) + 1):
        assert system.advance(np.arange(1), dt).ok.all()
        out.append((k * dt, system.store.T[0].copy()))
    return system.scene.grid, out


def lambda_reference(clock: Clock) -> tuple[object, list, dict]:
    """The lambda(T) reference (spectral, 24 nodes, CVODE rtol 1e-11) and its check
    against FV at M = 161 and 321 Richardson-extrapolated at t = 1, 3, 5 s."""
    _, _, dt, _, t_end = RUNS["lambda(T)"]
    grid, ref = trajectory("spectral", 24, "lambda(T)", "cvode", 1e-11, dt, t_end)
    check = {}
    fv = {m: trajectory("fv", m, "lambda(T)", "cvode", 1e-11, dt, t_end)[1] for m in (161, 321)}
    xi = np.linspace(0.0, 1.0, 161)
    worst = 0.0
    for t_check in (1.0, 3.0, 5.0):
        k = int(round(t_check / dt)) - 1
        extrapolated = (4.0 * fv[321][k][1][::2] - fv[161][k][1]) / 3.0
        worst = max(worst, np.abs(interpolate(grid, ref[k][1], xi) - extrapolated).max())
    check["max |spectral 24 - FV Richardson 161/321| (K)"] = worst
    clock.log(f"lambda(T) reference: spectral 24 against FV 161/321 extrapolated: {worst:.2e} K")
    return grid, ref, check


def errors(clock: Clock) -> tuple[dict, dict]:
    """Max nodal error (span units) per (case, scheme, nodes), and the profile at the
    start of the error window (where the cost runs start)."""
    out, start = {}, {}
    ref_grid, ref, check = lambda_reference(clock)
    for case, (integrator, rtol, dt, t_from, t_end) in RUNS.items():
        for scheme, ladder in NODES.items():
            for nodes in ladder:
                grid, traj = trajectory(scheme, nodes, case, integrator, rtol, dt, t_end)
                worst, low, high = 0.0, T0, T0
                for k, (t, T) in enumerate(traj):
                    exact = (
                        interpolate(ref_grid, ref[k][1], grid.xi)
                        if case == "lambda(T)"
                        else series(case, grid.xi, t)
                    )
                    low, high = min(low, exact.min()), max(high, exact.max())
                    if t >= t_from - 1e-9 * dt:
                        worst = max(worst, np.abs(T - exact).max())
                        start.setdefault((case, scheme, nodes), T)
                span = SPAN if case in ("cooled", "dirichlet", "lambda(T)") else high - low
                out[(case, scheme, nodes)] = worst / span
                clock.log(f"{case:10s} {scheme:8s} M = {nodes:3d}: error {worst / span:.2e} span")
    return out, check, start


def costs(cfg: dict, start: dict, clock: Clock) -> dict:
    """Wall and CPU time per particle-step at N particles, per (case, scheme, nodes),
    every particle from the profile at the start of the error window."""
    out = {}
    steps = cfg["steps"]
    for case, (integrator, rtol, dt, _, _) in RUNS.items():
        n = cfg["n"] if integrator == "exact" else cfg["n_ros2"]
        ids = np.arange(n)
        for scheme, ladder in NODES.items():
            for nodes in ladder:
                system = ParticleSystem(scene(scheme, nodes, case, integrator, rtol))
                system.add(ids, R, T0)
                system.store.T[:] = start[(case, scheme, nodes)]
                k = max(1, steps // (10 if integrator == "ros2" else 1))
                for _ in range(2):
                    system.advance(ids, dt)

                def run(system=system, k=k, dt=dt, ids=ids) -> None:
                    for _ in range(k):
                        system.advance(ids, dt)

                gc.disable()
                try:
                    wall, cpu = time_repeats(run, cfg["repeats"])
                finally:
                    gc.enable()
                out[(case, scheme, nodes)] = {
                    "wall": summary(wall, 1.0 / (n * k)),
                    "cpu": summary(cpu, 1.0 / (n * k)),
                }
                clock.log(
                    f"{case:10s} {scheme:8s} M = {nodes:3d}: "
                    f"{format_time(out[(case, scheme, nodes)]['wall']['median'])} per particle-step"
                )
    return out


def wen(clock: Clock) -> list[dict]:
    """Steady first-order reaction, surface value held: each scheme's operator against
    c / c_s = sinh(phi xi) / (xi sinh phi) and eta = 3 (phi coth phi - 1) / phi^2."""
    rows = []
    material = Scene.from_dict(
        {
            "grid": {"nodes": 3},
            "material": {"density": 1.0, "heat_capacity": 1.0, "conductivity": 1.0},
            "boundary": {"kind": "dirichlet"},
        }
    ).material
    for phi in THIELE:
        eta = 3.0 * (phi / np.tanh(phi) - 1.0) / phi**2
        for scheme, ladder in (("fv", (10, 20, 40, 80, 160)), ("spectral", (6, 8, 12, 16, 24))):
            for nodes in ladder:
                grid = make_grid(nodes, scheme)
                model = heat_conduction(grid, material, "dirichlet")
                Amat, _ = model.linear_system(np.array([1.0]), np.array([0.0]))
                Amat = Amat[0]
                m = nodes - 1
                lhs = Amat[:m, :m] - phi**2 * np.eye(m)
                c = np.ones(nodes)
                c[:m] = np.linalg.solve(lhs, -Amat[:m, m])
                xi = grid.xi
                with np.errstate(invalid="ignore", divide="ignore"):
                    exact = np.where(xi > 0, np.sinh(phi * xi) / (xi * np.sinh(phi)), 0.0)
                exact[0] = phi / np.sinh(phi)
                eta_h = float(grid.volume @ c / grid.total_volume)  # held node: c_s
                rows.append(
                    {
                        "thiele": phi,
                        "scheme": scheme,
                        "nodes": nodes,
                        "eta_error": abs(eta_h - eta) / eta,
                        "profile_error": float(np.abs(c - exact).max()),
                    }
                )
        clock.log(f"Wen, Thiele {phi}: done")
    return rows


def wen_scene(scheme: str, nodes: int, thiele: float, rtol: float) -> Scene:
    """Wen's isothermal scene (verify_cases.WEN) at ``thiele``, rosenbrock at ``rtol``
    (and the scene's atol_concentration, 1e-8 kmol/m^3, down to rtol 1e-8; 1e-12 below)."""
    from parscale.server.verify_cases import WEN

    reaction = {**WEN["reactions"][0], "A": WEN_A * (thiele / WEN_THIELE) ** 2}
    solver = {
        **WEN["solver"],
        "integrator": "rosenbrock",
        "rtol": rtol,
        "atol_concentration": WEN["solver"]["atol_concentration"] if rtol >= 1e-8 else 1e-12,
    }
    return Scene.from_dict(
        {
            **WEN,
            "grid": {"nodes": nodes, "scheme": scheme},
            "reactions": [reaction],
            "solver": solver,
        }
    )


def wen_trajectory(scheme: str, nodes: int, thiele: float, rtol: float):
    """Conversion after every step (n_steps,) of one particle and its state before every
    step (concentrations, step hint); None where a step failed."""
    system = ParticleSystem(wen_scene(scheme, nodes, thiele, rtol))
    system.add(np.arange(1), 5e-4, 300.0)
    X, states = [], []
    for _ in range(int(round(WEN_END / WEN_DT))):
        states.append((system.store.extra("C")[0].copy(), system.store.extra("step_hint")[0]))
        res = system.advance(np.arange(1), WEN_DT, outputs=["conversion"])
        if not res.ok.all():
            return None, None
        X.append(res.outputs["conversion"][0, 0])
    return np.array(X), states


def wen_front(cfg: dict, clock: Clock) -> tuple[list[dict], dict]:
    """Wen's transient case at each Thiele modulus: error of the conversion against the
    extrapolated FV reference and cost per particle-step, per scheme and node count."""
    rows, checks = [], {}
    coarse, fine = cfg["wen_reference"]
    n = cfg["n_wen"]
    ids = np.arange(n)
    for phi in THIELE:
        ref = {m: wen_trajectory("fv", m, phi, 1e-10)[0] for m in (coarse, fine)}
        exact = (4.0 * ref[fine] - ref[coarse]) / 3.0
        checks[phi] = float(np.abs(ref[fine] - exact).max())
        clock.log(f"wen front, Thiele {phi}: FV {fine} - extrapolated {checks[phi]:.2e}")
        # the cost windows: the front at several depths (the reference's conversion levels)
        windows = [int(np.argmax(exact >= level)) for level in WEN_COST_LEVELS]
        for scheme, ladder in WEN_NODES.items():
            for nodes in ladder:
                X, states = wen_trajectory(scheme, nodes, phi, 1e-8)
                row = {"thiele": phi, "scheme": scheme, "nodes": nodes}
                if X is None:
                    rows.append({**row, "error": float("nan"), "cpu": float("nan")})
                    clock.log(f"wen front, Thiele {phi}, {scheme} M = {nodes}: failed")
                    continue
                system = ParticleSystem(wen_scene(scheme, nodes, phi, 1e-8))
                system.add(ids, 5e-4, 300.0)

                def run(system=system, states=states, windows=windows) -> None:
                    for k in windows:
                        system.store.extra("C")[:] = states[k][0]
                        system.store.extra("step_hint")[:] = states[k][1]
                        for _ in range(WEN_COST_STEPS):
                            system.advance(ids, WEN_DT)

                gc.disable()
                try:
                    wall, cpu = time_repeats(run, cfg["wen_repeats"])
                finally:
                    gc.enable()
                per = 1.0 / (n * WEN_COST_STEPS * len(windows))
                rows.append(
                    {
                        **row,
                        "error": float(np.abs(X - exact).max()),
                        "cpu": summary(cpu, per)["median"],
                        "wall": summary(wall, per)["median"],
                    }
                )
                clock.log(
                    f"wen front, Thiele {phi}, {scheme} M = {nodes}: error "
                    f"{rows[-1]['error']:.2e}, {format_time(rows[-1]['cpu'])} CPU per "
                    "particle-step"
                )
    return rows, checks


def wen_winners(rows: list[dict]) -> dict[float, dict]:
    """Per Thiele modulus: the best error each scheme reaches within the cost of FV at
    M = 40, and which scheme that favours (equal cost: the cheaper scheme may use more
    nodes)."""
    out = {}
    for phi in THIELE:
        mine = [r for r in rows if r["thiele"] == phi and np.isfinite(r["error"])]
        budget = next(r["cpu"] for r in mine if r["scheme"] == "fv" and r["nodes"] == 40)
        best = {}
        for scheme in WEN_NODES:
            within = [r for r in mine if r["scheme"] == scheme and r["cpu"] <= budget]
            best[scheme] = min(within, key=lambda r: r["error"]) if within else None
        fv, sp = best["fv"], best["spectral"]
        winner = "fv" if sp is None or fv["error"] <= sp["error"] else "spectral"
        out[phi] = {
            "budget_cpu": budget,
            "fv": None if fv is None else {k: fv[k] for k in ("nodes", "error", "cpu")},
            "spectral": None if sp is None else {k: sp[k] for k in ("nodes", "error", "cpu")},
            "winner": winner,
        }
    return out


def plot_wen(rows: list[dict], path: Path, n: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig, axes = plt.subplots(1, len(THIELE), figsize=(13, 4.2), sharey=True)
    for ax, phi in zip(axes, THIELE, strict=True):
        for scheme, colour in (("fv", "C1"), ("spectral", "C0")):
            mine = [
                r
                for r in rows
                if r["thiele"] == phi and r["scheme"] == scheme and np.isfinite(r["error"])
            ]
            x = [r["cpu"] for r in mine]
            y = [max(r["error"], 1e-12) for r in mine]
            ax.plot(x, y, marker="o", color=colour, label=scheme)
            for r, xi, yi in zip(mine, x, y, strict=True):
                ax.annotate(
                    f"M={r['nodes']}",
                    (xi, yi),
                    textcoords="offset points",
                    xytext=(4, 4),
                    fontsize=7,
                )
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: format_time(v)))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(f"Wen transient, Thiele {phi:g}", fontsize=10)
        ax.set_xlabel(f"CPU time per particle-step (median), N = {n:g}")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("max error of the conversion")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot(err: dict, cost: dict, path: Path, cfg: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, NullFormatter

    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5), sharey=True)
    for ax, case in zip(axes.ravel(), RUNS, strict=True):
        for scheme, colour in (("fv", "C1"), ("spectral", "C0")):
            x = [cost[(case, scheme, m)]["wall"]["median"] for m in NODES[scheme]]
            y = [max(err[(case, scheme, m)], 1e-14) for m in NODES[scheme]]
            ax.plot(x, y, marker="o", color=colour, label=scheme)
            for xi, yi, m in zip(x, y, NODES[scheme], strict=True):
                ax.annotate(
                    f"M={m}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7
                )
        ax.axhline(TARGET_SPAN, color="grey", ls=":", label="1e-5 of the span")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: format_time(v)))
        ax.xaxis.set_minor_formatter(NullFormatter())
        integrator = RUNS[case][0]
        n = cfg["n"] if integrator == "exact" else cfg["n_ros2"]
        ax.set_title(f"{case} ({integrator})", fontsize=10)
        ax.set_xlabel(f"wall time per particle-step (median), N = {n:g}")
        ax.set_ylabel("max nodal error / span")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def verdicts(err: dict, cost: dict, n: int) -> tuple[list[dict], int | None]:
    """The spectral cooled sphere at the most nodes (<= 16) within 1e-5 of the span,
    against FV M = 20 exact in the same run (CPU time per particle-step, median)."""
    fv20 = cost[("cooled", "fv", 20)]["cpu"]["median"]
    good = [m for m in NODES["spectral"] if m <= 16 and err[("cooled", "spectral", m)] <= 1e-5]
    chosen = max(good, default=None)  # the most accurate: the dearest in principle
    ratio = (
        float("nan")
        if chosen is None
        else cost[("cooled", "spectral", chosen)]["cpu"]["median"] / fv20
    )
    error = float("nan") if chosen is None else err[("cooled", "spectral", chosen)]
    out = [
        make_verdict(
            "cooled sphere, spectral <= 16 nodes: max nodal error from 0.5 s / span",
            error,
            TARGET_SPAN,
            nodes=chosen,
        ),
        make_verdict(
            "cooled sphere: spectral (that node count) / FV M = 20 exact, CPU time per "
            "particle-step (median; wall time on a shared machine is noisier)",
            ratio,
            1.0,
            n=n,
            nodes=chosen,
        ),
    ]
    scheme, nodes = DEFAULT_GRID["linear heat"]
    out += [
        make_verdict(
            f"cooled sphere, a linear heat scene's default grid ({scheme} {nodes} nodes): max "
            "nodal error from 0.5 s / span",
            err[("cooled", scheme, nodes)],
            TARGET_SPAN,
        ),
        make_verdict(
            f"cooled sphere: the default grid ({scheme} {nodes}) / FV M = 20 exact, CPU "
            "time per particle-step (median)",
            cost[("cooled", scheme, nodes)]["cpu"]["median"] / fv20,
            1.0,
            n=n,
        ),
    ]
    if n < FULL["n"]:
        out[1]["note"] = out[-1]["note"] = f"measured at N = {n:g} (--quick)"
    for case in ("dirichlet", "flux", "lambda(T)"):
        best = min(err[(case, "spectral", m)] for m in NODES["spectral"])
        out.append(make_verdict(f"{case}: spectral, best error / span", best, TARGET_SPAN))
    return out, chosen


def wen_verdicts(rows: list[dict], checks: dict) -> list[dict]:
    """The transient references are converged (their own error, |FV fine - extrapolated|,
    at most a tenth of the smallest error they judge), and each scheme's error falls with
    nodes (the finest at most a fifth of the coarsest; a failed run counts as no bound)."""
    out = []
    for phi in THIELE:
        smallest = min(r["error"] for r in rows if r["thiele"] == phi)
        out.append(
            make_verdict(
                f"wen front, Thiele {phi:g}: reference's own error / smallest error judged",
                checks[phi] / smallest,
                0.1,
            )
        )
        for scheme, ladder in WEN_NODES.items():
            err = {
                r["nodes"]: r["error"] for r in rows if r["thiele"] == phi and r["scheme"] == scheme
            }
            out.append(
                make_verdict(
                    f"wen front, Thiele {phi:g}, {scheme}: error at M = {ladder[-1]} / at "
                    f"M = {ladder[0]}",
                    err[ladder[-1]] / err[ladder[0]],
                    0.2,
                )
            )
    return out


def report(data: dict, err: dict, cost: dict, wen_rows: list, check: dict, path: Path) -> str:
    n = data["config"]["n"]
    front = data["wen_front"]
    front_table = [
        [
            f"{r['thiele']:g}",
            r["scheme"],
            r["nodes"],
            f"{r['error']:.2e}" if np.isfinite(r["error"]) else "failed",
            format_time(r["cpu"]) if np.isfinite(r["cpu"]) else "-",
        ]
        for r in front["rows"]
    ]
    winners = []
    for phi, w in front["winners"].items():
        parts = [
            f"{scheme} {w[scheme]['error']:.2e} (M = {w[scheme]['nodes']})"
            if w[scheme]
            else f"{scheme}: none"
            for scheme in ("fv", "spectral")
        ]
        winners.append(
            f"- Thiele {float(phi):g}: within FV M = 40's CPU time "
            f"({format_time(w['budget_cpu'])}): {', '.join(parts)}: **{w['winner']}** wins"
        )
    rows = []
    for case in RUNS:
        for scheme, ladder in NODES.items():
            for m in ladder:
                c = cost[(case, scheme, m)]
                rows.append(
                    [
                        case,
                        scheme,
                        m,
                        f"{err[(case, scheme, m)]:.2e}",
                        format_time(c["wall"]["min"]),
                        format_time(c["wall"]["median"]),
                        format_time(c["wall"]["max"]),
                        format_time(c["cpu"]["median"]),
                    ]
                )
    wen_table = [
        [
            f"{r['thiele']:g}",
            r["scheme"],
            r["nodes"],
            f"{r['eta_error']:.2e}",
            f"{r['profile_error']:.2e}",
        ]
        for r in wen_rows
    ]
    info = data["machine"]
    lines = [
        "# Radial schemes: work-precision (fv against spectral)",
        "",
        "`" + " ".join(["python -m bench.bench_schemes", *data["argv"]]) + "`",
        "",
        f"Machine: {info['cpu']}, load {info['load_average']} at start, "
        f"{data['load_average_end']} at end; commit {info.get('git', 'unknown')}; run time "
        f"{data['wall_s']:.0f} s. Cost at N = {n:g} particles (ros2: "
        f"{data['config']['n_ros2']:g}), "
        f"{data['config']['repeats']} repeats.",
        "",
        "## Verdicts",
        "",
        *[
            f"- **{'PASS' if v['pass'] else 'FAIL'}** {v['target']}: {v['value']:.3g} "
            f"{v['sense']} {v['limit']:g}"
            for v in data["verdicts"]
        ],
        "",
        "## Error and cost",
        "",
        markdown_table(
            ["case", "scheme", "M", "error / span", "wall min", "wall median", "wall max", "CPU"],
            rows,
        ),
        "",
        "lambda(T) reference check: " + ", ".join(f"{k} = {v:.2e}" for k, v in check.items()),
        "",
        "![work-precision](schemes_work_precision.png)",
        "",
        "## Wen's reaction (steady, first order, surface value held)",
        "",
        "Relative error of the effectiveness factor and max nodal error of c / c_s:",
        "",
        markdown_table(["Thiele", "scheme", "M", "eta error", "profile error"], wen_table),
        "",
        "## Wen's reaction (transient: the moving front)",
        "",
        f"Max error of the conversion over 4.5 s (every 0.01 s step, rosenbrock rtol 1e-8) "
        f"against FV M = {front['reference'][0]} and {front['reference'][1]} "
        f"Richardson-extrapolated (rtol 1e-10); CPU time per particle-step at N = "
        f"{data['config']['n_wen']:g}, {WEN_COST_STEPS} steps from each state where the "
        f"reference's conversion first reaches {', '.join(f'{x:g}' for x in WEN_COST_LEVELS)} "
        "(the front at several depths). Reference check, "
        "|FV fine - extrapolated|: "
        + ", ".join(f"Thiele {float(k):g}: {v:.1e}" for k, v in front["checks"].items()),
        "",
        markdown_table(["Thiele", "scheme", "M", "conversion error", "CPU"], front_table),
        "",
        "![wen front](wen_front_work_precision.png)",
        "",
        "At equal cost:",
        "",
        *winners,
        "",
    ]
    text = "\n".join(lines)
    path.write_text(text)
    # the same without the title and the figure, headings as bold lines: docs/verification.md
    # includes it (docs/figures/schemes/summary.md, copied with the figure from a full run)
    body = [
        f"**{line[3:]}**" if line.startswith("## ") else line
        for line in lines[2:]
        if not line.startswith("![")
    ]
    summary_text = "\n".join(body)
    (path.parent / "summary.md").write_text(summary_text.lstrip("\n"))
    return text


def rejudge(path: Path) -> int:
    """Recompute the verdicts of the measurements in ``path`` (a results.json of this
    script) and rewrite it, its report, summary and figures beside it."""
    data = json.loads(path.read_text())
    key = ("case", "scheme", "nodes")
    err = {tuple(r[k] for k in key): r["error"] for r in data["errors"]}
    cost = {
        tuple(r[k] for k in key): {k: v for k, v in r.items() if k not in key}
        for r in data["costs"]
    }
    front = data["wen_front"]
    verdict_list, _ = verdicts(err, cost, data["config"]["n"])
    checks = {float(k): v for k, v in front["checks"].items()}  # JSON keys are strings
    verdict_list += wen_verdicts(front["rows"], checks)
    data["verdicts"] = verdict_list
    data["verdicts_rejudged"] = machine_info(("numpy",), ROOT)["date"]
    out = path.parent
    plot(err, cost, out / "schemes_work_precision.png", data["config"])
    plot_wen(front["rows"], out / "wen_front_work_precision.png", data["config"]["n_wen"])
    write_results(path, data, verdict_list, default=float)
    print(report(data, err, cost, data["wen"], data["reference_check"], out / "report.md"))
    return 0 if all(v["pass"] for v in verdict_list) else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 1e3, fewer repeats")
    parser.add_argument(
        "--out",
        type=Path,
        default=ROOT / "bench" / "out" / "schemes",
        help="output folder (default bench/out/schemes)",
    )
    parser.add_argument(
        "--verdicts-from",
        type=Path,
        metavar="RESULTS",
        help="judge the measurements of an earlier results.json again (new verdicts, "
        "same numbers) and rewrite it with its report and figures; measures nothing",
    )
    args = parser.parse_args(argv)
    if args.verdicts_from is not None:
        return rejudge(args.verdicts_from)
    limit_threads()
    cfg = dict(QUICK if args.quick else FULL)
    clock = Clock()
    args.out.mkdir(parents=True, exist_ok=True)
    info = machine_info(("numpy", "scipy", "parscale"), ROOT)
    clock.log(f"{info['cpu']}, load {info['load_average']} -> {args.out}")
    err, check, start = errors(clock)
    cost = costs(cfg, start, clock)
    wen_rows = wen(clock)
    front_rows, front_checks = wen_front(cfg, clock)
    winners = wen_winners(front_rows)
    verdict_list, chosen = verdicts(err, cost, cfg["n"])
    verdict_list += wen_verdicts(front_rows, front_checks)
    data = {
        "argv": list(argv if argv is not None else sys.argv[1:]),
        "config": cfg,
        "machine": info,
        "errors": [
            {"case": c, "scheme": s, "nodes": m, "error": e} for (c, s, m), e in err.items()
        ],
        "costs": [{"case": c, "scheme": s, "nodes": m, **v} for (c, s, m), v in cost.items()],
        "wen": wen_rows,
        "wen_front": {
            "rows": front_rows,
            "checks": front_checks,
            "winners": winners,
            "reference": list(cfg["wen_reference"]),
        },
        "reference_check": check,
        "chosen_spectral_nodes": chosen,
        "load_average_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
        "wall_s": clock(),
    }
    data["verdicts"] = verdict_list
    plot(err, cost, args.out / "schemes_work_precision.png", cfg)
    plot_wen(front_rows, args.out / "wen_front_work_precision.png", cfg["n_wen"])
    write_results(args.out / "results.json", data, verdict_list, default=float)
    text = report(data, err, cost, wen_rows, check, args.out / "report.md")
    print()
    print(text)
    return 0 if all(v["pass"] for v in verdict_list) else 1


if __name__ == "__main__":
    raise SystemExit(main())
