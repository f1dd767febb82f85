"""The cases of ``parscale verify`` (see :mod:`parscale.server.verify`).

Each case runs parscale on a scene, compares with an independent reference under the
tolerance its test asserts (named in every :class:`Check`), and draws one figure with
units. The references import numpy and scipy only, never the models.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import TextIO

import numpy as np
from parscale.server.progress import Progress
from parscale.server.references_heat import robin_sphere, robin_sphere_mean
from parscale.server.references_porous import WEN_TABLE
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from parscale.server.verify import CaseFn, CaseResult, Check

#: The paper's cooled sphere (Table 1, Figure 2): R m, rho kg/m^3, c J/(kg K), lam W/(m K),
#: h W/(m^2 K), T0 and T_env K; Bi = h R / lam = 0.5.
COOLED = dict(radius=5e-3, rho=1000.0, c=300.0, lam=1.0, h=100.0, T0=800.0, T_env=300.0)
COOLED_TIMES = (2.0, 5.0, 8.0, 10.0)


def heat_scene(
    nodes: int,
    integrator: str,
    *,
    rho: float = 1000.0,
    c: float = 300.0,
    lam: float = 1.0,
    rtol: float = 1e-6,
    scheme: str = "fv",
) -> Scene:
    """A constant-property heat scene with a convective (flux) surface on ``scheme``.

    Finite volumes by default: the cases show their second-order convergence.
    """
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": scheme},
            "material": {"density": rho, "heat_capacity": c, "conductivity": lam},
            "boundary": {"kind": "flux"},
            "solver": {"integrator": integrator, "rtol": rtol, "atol": rtol},
        }
    )


def _figure(ncols: int):
    """``(fig, axes)`` of a row of ``ncols`` plots, or ``None`` without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, axes = plt.subplots(1, ncols, figsize=(5 * ncols, 3.8), squeeze=False)
    return fig, axes[0]


def _save(fig, path: Path) -> str:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


# -- the cooled sphere against Crank's series ----------------------------------------------------
def _cooled_run(nodes: int, dt: float) -> tuple[np.ndarray, dict[float, np.ndarray], float]:
    c = COOLED
    system = ParticleSystem(heat_scene(nodes, "exact", rho=c["rho"], c=c["c"], lam=c["lam"]))
    system.add([0], c["radius"], c["T0"])
    bc = {"T_fluid": c["T_env"], "h_fluid": c["h"]}
    profiles, step = {}, 0
    for target in COOLED_TIMES:
        while step < round(target / dt):
            system.advance([0], dt, bc)
            step += 1
        profiles[target] = system.outputs([0], ["T_profile"])["T_profile"][0].copy()
    mean = float(system.outputs([0], ["T_mean"])["T_mean"][0])
    return np.asarray(system.scene.grid.xi), profiles, mean


def _crank(xi: np.ndarray, t: float) -> np.ndarray:
    c = COOLED
    return robin_sphere(
        xi,
        t,
        radius=c["radius"],
        diffusivity=c["lam"] / (c["rho"] * c["c"]),
        biot=c["h"] * c["radius"] / c["lam"],
        T0=c["T0"],
        T_env=c["T_env"],
    )


def cooled_sphere(out: Path, quick: bool, progress: TextIO | None) -> CaseResult:
    """The paper's cooled sphere (Bi = 0.5) against Crank's series (eq. 6.39)."""
    c = COOLED
    res = CaseResult("cooled_sphere", "cooled sphere (Figure 2)")
    xi, prof, mean = _cooled_run(20, 1e-2)
    err = max(np.abs(prof[t] - _crank(xi, t)).max() for t in COOLED_TIMES)
    test = "tests/test_heat_verification.py::test_cooled_sphere_table1_values_at_M20"
    res.checks.append(Check("node temperatures, M = 20, t = 2, 5, 8, 10 s", err, 0.06, "K", test))
    exact_mean = robin_sphere_mean(
        10.0,
        radius=c["radius"],
        T0=c["T0"],
        T_env=c["T_env"],
        diffusivity=c["lam"] / (c["rho"] * c["c"]),
        biot=0.5,
    )
    res.checks.append(
        Check("mean temperature at t = 10 s, M = 20", abs(mean - exact_mean), 0.03, "K", test)
    )
    if not quick:
        test = "tests/test_heat_verification.py::test_cooled_sphere_second_order_exact_propagator"
        errors = {}
        for nodes in (20, 40):
            x, p, _ = _cooled_run(nodes, 1e-3)
            errors[nodes] = max(np.abs(p[t] - _crank(x, t)).max() for t in COOLED_TIMES)
        order = np.log(errors[20] / errors[40]) / np.log(39 / 19)
        res.checks += [
            Check("node temperatures, M = 20, dt = 1 ms", errors[20], 20 / 19**2, "K", test),
            Check("node temperatures, M = 40, dt = 1 ms", errors[40], 20 / 39**2, "K", test),
            Check("order in space, 2 - observed (>= 1.8 asserted)", 2.0 - order, 0.2, "-", test),
        ]
    made = _figure(2)
    if made:
        fig, (ax, ax_e) = made
        fine = np.linspace(0.0, 1.0, 101)
        for t in COOLED_TIMES:
            (line,) = ax.plot(fine, _crank(fine, t), lw=1, label=f"t = {t:g} s")
            ax.plot(xi, prof[t], "o", ms=3, color=line.get_color())
            ax_e.plot(xi, prof[t] - _crank(xi, t), "o-", ms=3, color=line.get_color())
        ax.set(xlabel="r / R (-)", ylabel="T (K)", title="nodes (o) and Crank's series (-)")
        ax.legend(fontsize=8)
        ax_e.axhline(0.06, color="k", ls=":", lw=0.8)
        ax_e.axhline(-0.06, color="k", ls=":", lw=0.8)
        ax_e.set(
            xlabel="r / R (-)",
            ylabel="T - T_series (K)",
            title="error at the nodes (tolerance dotted)",
        )
        res.figure = _save(fig, out / "cooled_sphere.png")
        res.caption = (
            "The paper's cooled sphere: R = 5 mm, Bi = 0.5, 800 K into a 300 K fluid, "
            "exact propagator, M = 20 nodes, dt = 10 ms. Left: node temperatures (K) "
            "against Crank's series over r/R at t = 2, 5, 8 and 10 s; right: their "
            "difference (K) and the 0.06 K tolerance."
        )
    return res


# -- Wen's heterogeneous reaction ------------------------------------------------------------------
#: The original's isothermal gas-solid case (Wen 1968); as in examples/wen_reaction.toml.
WEN = {
    "grid": {"nodes": 18},
    "pores": {"porosity": 0.5, "tortuosity": 1.0},
    "species": {
        "A": {"phase": "gas", "diffusivity": 2e-4, "c_fluid": 2.12e-3, "k_mass": 10.0},
        "S": {"phase": "solid", "initial": 14.1},
    },
    "reactions": [
        {
            "stoichiometry": {"A": -0.5, "S": -1.0},
            "orders": {"A": 1.0, "S": 0.0},
            "A": 2000.0,
            "c_minimum": 1e-3,
        }
    ],
    "solver": {"integrator": "rosenbrock", "rtol": 1e-5, "atol_concentration": 1e-8},
}


def _wen_run(nodes: int, integrator: str, progress: TextIO | None):
    data = {**WEN, "grid": {"nodes": nodes}, "solver": {**WEN["solver"], "integrator": integrator}}
    system = ParticleSystem(Scene.from_dict(data))
    system.add([7], 5e-4, 300.0)
    bar = Progress(450, f"  wen {integrator} M = {nodes}", progress)
    X, profiles = [], []
    for k in range(1, 451):
        res = system.advance([7], 1e-2, outputs=["conversion", "c_profile"] if k % 50 == 0 else ())
        if not res.ok.all():
            return np.full(9, np.nan), np.asarray(system.scene.grid.xi), []
        if k % 50 == 0:
            X.append(res.outputs["conversion"][0, 0])
            profiles.append(res.outputs["c_profile"][0].copy())
        bar.update(k)
    return np.array(X), np.asarray(system.scene.grid.xi), profiles


def wen_reaction(out: Path, quick: bool, progress: TextIO | None) -> CaseResult:
    """Wen's gas-solid reaction: conversion against Wen's pseudo-steady table."""
    res = CaseResult("wen_reaction", "Wen's reaction (Figures 3-4)")
    times, wen_x = WEN_TABLE
    X, xi, profiles = _wen_run(18, "rosenbrock", progress)
    res.checks.append(
        Check(
            "conversion, rosenbrock, M = 18, t = 0.5 .. 4.5 s",
            float(np.abs(X - wen_x).max()),
            6e-4,
            "-",
            "tests/test_porous.py::test_wen_conversion_at_18_nodes_rosenbrock",
        )
    )
    if not quick:
        test = "tests/test_porous.py::test_wen_conversion_converges_with_nodes_cvode"
        e18 = float(np.abs(_wen_run(18, "cvode", progress)[0] - wen_x).max())
        e36 = float(np.abs(_wen_run(36, "cvode", progress)[0] - wen_x).max())
        res.checks += [
            Check("conversion, cvode, M = 18", e18, 2e-3, "-", test),
            Check("conversion, cvode, M = 36, relative to M = 18", e36 / e18, 0.5, "-", test),
        ]
    made = _figure(2)
    if made and profiles:
        fig, (ax, ax_c) = made
        ax.plot(times, wen_x, "ks", ms=5, mfc="none", label="Wen (pseudo-steady)")
        ax.plot(times, X, "o-", ms=3, label="parscale, M = 18")
        ax.set(xlabel="t (s)", ylabel="solid conversion X (-)", title="conversion of S")
        ax.legend(fontsize=8)
        colours = [matplotlib_colour(j / len(profiles)) for j in range(len(profiles))]
        for j, (t, c) in enumerate(zip(times, profiles, strict=True)):
            ax_c.plot(xi, c[:, 1], color=colours[j], lw=1, label=f"{t:g} s")
        ax_c.set(
            xlabel="r / R (-)",
            ylabel="c_S (kmol/m^3 of particle)",
            title="solid S: the reaction front",
        )
        ax_c.legend(fontsize=6, ncol=2)
        res.figure = _save(fig, out / "wen_reaction.png")
        res.caption = (
            "Wen's heterogeneous reaction A + 2 S (Thiele modulus 1.58, Sherwood "
            "number 50), R = 0.5 mm, rosenbrock, M = 18, dt = 10 ms. Left: solid "
            "conversion X (-) over t (s) against Wen's pseudo-steady values; right: "
            "solid concentration c_S (kmol/m^3) over r/R at t = 0.5 .. 4.5 s: "
            "uniform-rate stage 1, then the front moving inwards."
        )
    return res


def matplotlib_colour(x: float):
    """A viridis colour for ``x`` in [0, 1]."""
    import matplotlib

    return matplotlib.colormaps["viridis"](0.9 * x)


# -- energy balance with boundary data changing every step ----------------------------------------
def _balance(integrator: str, rng: np.random.Generator, steps: int = 200, n: int = 8):
    radius = rng.uniform(5e-4, 5e-3, n)
    system = ParticleSystem(heat_scene(16, integrator))
    ids = np.arange(n)
    system.add(ids, radius, rng.uniform(300, 900, n))
    E0 = system.outputs(ids, ["energy"])["energy"]
    integrated, residual = np.zeros(n), []
    V = 4 / 3 * np.pi * radius**3
    for _ in range(steps):
        bc = {
            "T_fluid": rng.uniform(250, 1200, n),
            "h_fluid": rng.uniform(0, 500, n),
            "Q_contact": rng.normal(0, 0.05, n),
            "Q_imposed": rng.normal(0, 0.02, n),
            "q_source": rng.uniform(0, 1e5, n),
        }
        r = system.advance(ids, 1e-3, bc, outputs=["Q_surface", "energy"])
        integrated += (r.outputs["Q_surface"] + bc["q_source"] * V) * 1e-3
        residual.append(
            np.abs(r.outputs["energy"] - E0 - integrated).max()
            / max(np.abs(integrated).max(), 1e-300)
        )
    return np.array(residual)


def energy_balance(out: Path, quick: bool, progress: TextIO | None) -> CaseResult:
    """Stored-energy change against the integrated surface flows and source, every step."""
    res = CaseResult("energy_balance", "energy balance")
    test = "tests/test_energy_balance.py::test_energy_balance_changing_data"
    curves = {}
    for integrator in ("exact", "cvode") if quick else ("exact", "cvode", "ros2", "auto"):
        curves[integrator] = _balance(integrator, np.random.default_rng(24))
        res.checks.append(
            Check(
                f"stored change - integrated flows, relative, {integrator}",
                float(curves[integrator][-1]),
                1e-10,
                "-",
                test,
            )
        )
    made = _figure(1)
    if made:
        fig, (ax,) = made
        for name, curve in curves.items():
            ax.semilogy(np.arange(1, curve.size + 1), np.maximum(curve, 1e-17), label=name)
        ax.axhline(1e-10, color="k", ls=":", lw=0.8, label="tolerance")
        ax.set(
            xlabel="coupling step (dt = 1 ms)",
            ylabel="relative residual (-)",
            title="energy balance, data changing every step",
        )
        ax.legend(fontsize=8)
        res.figure = _save(fig, out / "energy_balance.png")
        res.caption = (
            "Energy balance of 8 particles (R = 0.5 .. 5 mm, M = 16) under random "
            "fluid temperature, heat-transfer coefficient, contact and imposed "
            "flows and volumetric source, new every 1 ms step: the stored-energy "
            "change minus the time integral of Q_surface and the source (J), "
            "relative to the largest integral, per step (-), with the 1e-10 "
            "tolerance."
        )
    return res


# -- a coupled mock-DEM run over real sockets -----------------------------------------------------
class _LocalServer:
    """A parscale server on a free loopback port, served by a thread of this process."""

    def __init__(self, scene: Scene) -> None:
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._serve, args=(scene,), daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self.address is None:
            raise RuntimeError(f"the verification server did not start: {self._error!r}")

    address: str | None = None
    _error: BaseException | None = None
    _service = None

    def _serve(self, scene: Scene) -> None:
        from parscale.server.handler import RequestHandler
        from parscale.server.service import Service, ServiceOptions

        try:
            self._service = Service(
                RequestHandler(ParticleSystem(scene)),
                ServiceOptions(bind="tcp://127.0.0.1:*", poll_interval=0.05),
            )
            self.address = self._service.endpoint
        except BaseException as exc:  # reported by __init__
            self._error = exc
            return
        finally:
            self._ready.set()
        self._service.serve_forever()

    def stop(self) -> None:
        """Stop serving and wait for the thread."""
        if self._service is not None:
            self._service.stop()
        self._thread.join(10)


def coupled_mock_dem(out: Path, quick: bool, progress: TextIO | None) -> CaseResult:
    """The mock DEM coupled over sockets: energy closes with insertion and removal."""
    from parscale.client import Client
    from parscale.client.coupling import Coupling
    from parscale.client.mock_dem import Box, MockDEM

    res = CaseResult("coupled_mock_dem", "coupled mock DEM")
    L, n = 10.5e-3, 80
    rng = np.random.default_rng(7)
    dem = MockDEM(
        Box((L, L, L)), dt=5e-6, density=2500.0, seed=7, keep=((0, 0, 0), (0.95 * L, L, L))
    )
    dem.fill(
        n,
        [0.8e-3, 1e-3],
        velocity=(0.3, 0, 0),
        speed=0.3,
        T=rng.choice([350.0, 900.0], n),
        conductivity=1.0,
        T_fluid=300.0,
        h_fluid=rng.choice([10.0, 40.0], n),
    )
    dem.schedule_insert(
        23.2 * dem.dt, 6, 0.8e-3, T=500.0, conductivity=1.0, T_fluid=300.0, h_fluid=100.0
    )
    dem.schedule_remove(311.6 * dem.dt, count=7)
    server = _LocalServer(heat_scene(12, "auto"))
    try:
        clients = [Client(server.address, timeout=30, name=f"verify-rank{r}") for r in range(2)]
        try:
            coupling = Coupling(dem, clients, couple_every=7)
            history = coupling.run(600, progress=progress)
        finally:
            for c in clients:
                c.close()
    finally:
        server.stop()
    b = history.balance()
    test = "tests/test_mock_dem.py::test_energy_balance_closes_with_insertion_and_removal"
    res.checks += [
        Check(
            "stored change - (convective + contact heat), relative", b["relative"], 1e-10, "-", test
        ),
        Check(
            "sum of contact heat / sum of its magnitudes", b["contact_relative"], 1e-12, "-", test
        ),
    ]
    made = _figure(2)
    if made:
        fig, (ax_t, ax_e) = made
        h = history.arrays()
        for name, style in (("T_mean", "-"), ("T_surface", ":"), ("T_centre", "--")):
            ax_t.plot(h["time"] * 1e3, h[name], style, label=name)
        ax_t.set(xlabel="t (ms)", ylabel="T (K)", title="particle averages")
        ax_t.legend(fontsize=8)
        change = h["energy"] - h["energy_added"] + h["energy_removed"]
        ax_e.plot(h["time"] * 1e3, change * 1e3, label="stored change")
        ax_e.plot(
            h["time"] * 1e3,
            (h["heat_convective"] + h["heat_contact"]) * 1e3,
            "--",
            label="convective + contact heat",
        )
        ax_e.set(xlabel="t (ms)", ylabel="energy (mJ)", title="energy balance")
        ax_e.legend(fontsize=8)
        res.figure = _save(fig, out / "coupled_mock_dem.png")
        res.caption = (
            "The mock DEM (80 particles of 0.8 and 1 mm at 350 or 900 K in a "
            "periodic 10.5 mm box, drifting across two ranks, 6 inserted and 7 "
            "removed mid-interval) coupled every 7 DEM steps to a parscale server "
            "over loopback TCP. Left: mean, surface and centre temperature (K) over "
            "t (ms); right: stored-energy change and the heat that came in (mJ)."
        )
    return res


#: name -> case, in the order they run and are reported.
CASES: dict[str, CaseFn] = {
    "cooled_sphere": cooled_sphere,
    "wen_reaction": wen_reaction,
    "energy_balance": energy_balance,
    "coupled_mock_dem": coupled_mock_dem,
}
