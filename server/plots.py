"""Plots of stand-alone results (matplotlib is optional: ``pip install parscale[plot]``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_results(results: dict[str, np.ndarray], path: str | Path) -> Path | None:
    """Write the temperatures over time and the final profiles to ``path``.

    Scenes with species add the solid conversion over time; isothermal ones show the
    concentration profiles (the reaction front) instead of the temperatures. Returns
    the path, or ``None`` when matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    reactive = "conversion" in results and results["conversion"].shape[-1] > 0
    fig, axes = plt.subplots(1, 3 if reactive else 2, figsize=(15 if reactive else 10, 4))
    ax_t, ax_r = axes[0], axes[1]
    t = results["times"]
    if reactive and np.ptp(results["T"]) == 0.0:  # isothermal: show the fronts instead
        _concentration_fronts(results, ax_t, ax_r)
    else:
        _temperatures(results, ax_t, ax_r)
    if reactive:
        solid = [str(s) for s in results["species"]][-results["conversion"].shape[-1] :]
        for p in range(min(results["ids"].size, 6)):
            for k, name in enumerate(solid):
                axes[2].plot(
                    t, results["conversion"][:, p, k], label=f"id {int(results['ids'][p])} {name}"
                )
        axes[2].set(xlabel="t (s)", ylabel="conversion X", title="solid conversion")
        axes[2].legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _temperatures(results, ax_t, ax_r) -> None:
    t = results["times"]
    for p in range(min(results["ids"].size, 6)):
        pid = int(results["ids"][p])
        (line,) = ax_t.plot(t, results["T_mean"][:, p], label=f"id {pid} mean")
        ax_t.plot(t, results["T_centre"][:, p], "--", color=line.get_color(), lw=0.8)
        ax_t.plot(t, results["T_surface"][:, p], ":", color=line.get_color(), lw=0.8)
        ax_r.plot(results["xi"], results["T"][-1, p], "o-", ms=3, color=line.get_color())
    ax_t.set(xlabel="t (s)", ylabel="T (K)", title="mean (solid), centre (--), surface (:)")
    ax_t.legend(fontsize=7)
    ax_r.set(xlabel="r / R", ylabel="T (K)", title=f"profiles at t = {t[-1]:g} s")


def _concentration_fronts(results, ax_gas, ax_solid) -> None:
    """Profiles of the first gas and the first solid species of particle 0 at each output."""
    names = [str(s) for s in results["species"]]
    n_solid = results["conversion"].shape[-1]
    colours = matplotlib_colours(results["times"].size)
    for j, t in enumerate(results["times"]):
        c = results["c"][j, 0]
        if len(names) > n_solid:
            ax_gas.plot(results["xi"], c[:, 0], color=colours[j], lw=1, label=f"{t:g} s")
        ax_solid.plot(results["xi"], c[:, len(names) - n_solid], color=colours[j], lw=1)
    ax_gas.set(
        xlabel="r / R",
        ylabel="c (kmol/m^3)",
        title=f"gas {names[0]} in the pores, particle {int(results['ids'][0])}",
    )
    ax_gas.legend(fontsize=6, ncol=2)
    ax_solid.set(
        xlabel="r / R",
        ylabel="c (kmol/m^3)",
        title=f"solid {names[len(names) - n_solid]}: the reaction front",
    )


def matplotlib_colours(n: int) -> list:
    """``n`` colours from dark to light (viridis)."""
    import matplotlib

    return [matplotlib.colormaps["viridis"](x) for x in np.linspace(0.0, 0.9, max(n, 1))]
