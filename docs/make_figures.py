"""Draw the figures the docs and the README show; run after a change to the model.

``python docs/make_figures.py`` writes ``docs/figures/cooled_sphere.png``: the paper's
verification case (a sphere at 800 K cooled by a fluid at 300 K, Bi = 0.5; ParScale
paper, Table 1), parscale's node temperatures at t = 2, 5, 8, 10 s against Crank's
series solution. It needs matplotlib (``pip install ".[plot]"``). The PNG is committed,
so building the docs never runs a simulation.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

HERE = Path(__file__).resolve().parent
TIMES = (2.0, 5.0, 8.0, 10.0)


def crank(
    xi: np.ndarray,
    t: float,
    *,
    Bi: float,
    a: float,
    R: float,
    T0: float,
    T_inf: float,
    terms: int = 200,
) -> np.ndarray:
    """Crank's series for a convectively cooled sphere at radii ``xi = r/R``, K."""
    beta = np.array(
        [
            brentq(lambda b: b / np.tan(b) - 1.0 + Bi, (n - 1) * np.pi + 1e-9, n * np.pi - 1e-9)
            for n in range(1, terms + 1)
        ]
    )
    C = 4.0 * (np.sin(beta) - beta * np.cos(beta)) / (2.0 * beta - np.sin(2.0 * beta))
    x = np.maximum(np.asarray(xi, float), 1e-12)[:, None]
    terms_ = C * np.exp(-(beta**2) * a * t / R**2) * np.sin(beta * x) / (beta * x)
    return T_inf + (T0 - T_inf) * terms_.sum(axis=1)


def cooled_sphere(out: Path) -> None:
    """Run the example scene and plot it against the series."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from parscale.server.case import EXAMPLES_DIR, Case
    from parscale.server.system import ParticleSystem

    case = Case.from_file(EXAMPLES_DIR / "cooled_sphere.toml")
    system = ParticleSystem(case.scene)
    system.add(case.ids, case.radius, case.T_initial)
    xi = np.asarray(case.scene.grid.xi)
    R, T0 = float(case.radius[0]), float(case.T_initial[0])
    h, T_inf = float(case.boundary["h_fluid"][0]), float(case.boundary["T_fluid"][0])
    mat = case.scene.material
    Bi, a = h * R / mat.conductivity, mat.conductivity / (mat.density * mat.heat_capacity)
    profiles, t = {}, 0.0
    for step in range(1, case.n_steps + 1):
        system.advance(case.ids, case.dt, case.boundary_at(t))
        t = step * case.dt
        for when in TIMES:
            if abs(t - when) < 0.5 * case.dt:
                profiles[when] = system.outputs(case.ids, ["T_profile"])["T_profile"][0]
    fig, ax = plt.subplots(figsize=(6.0, 3.6), dpi=110)
    fine = np.linspace(0.0, 1.0, 200)
    for n, when in enumerate(TIMES):
        colour = f"C{n}"
        ax.plot(
            fine,
            crank(fine, when, Bi=Bi, a=a, R=R, T0=T0, T_inf=T_inf),
            color=colour,
            lw=1.2,
            label=f"t = {when:g} s",
        )
        ax.plot(xi, profiles[when], "o", color=colour, ms=3.5, mfc="none")
    ax.set_xlabel("r / R")
    ax.set_ylabel("T (K)")
    ax.set_title("Cooled sphere, Bi = 0.5: parscale (circles), Crank's series (lines)", fontsize=9)
    ax.legend(fontsize=8, frameon=False)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    err = max(
        np.max(np.abs(profiles[w] - crank(xi, w, Bi=Bi, a=a, R=R, T0=T0, T_inf=T_inf)))
        for w in TIMES
    )
    print(f"wrote {out} (largest node difference to the series: {err:.3g} K)")


def main(argv: list[str] | None = None) -> int:
    """Write every figure."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=HERE / "figures", metavar="DIR")
    args = parser.parse_args(argv)
    cooled_sphere(args.out / "cooled_sphere.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
