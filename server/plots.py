"""Plots of stand-alone results (matplotlib is optional: ``pip install parscale[plot]``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_results(results: dict[str, np.ndarray], path: str | Path) -> Path | None:
    """Write centre / mean / surface temperature over time and the final profiles to ``path``.

    Returns the path, or ``None`` when matplotlib is not installed.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4))
    t = results["times"]
    for p in range(min(results["ids"].size, 6)):
        pid = int(results["ids"][p])
        line, = ax_t.plot(t, results["T_mean"][:, p], label=f"id {pid} mean")
        ax_t.plot(t, results["T_centre"][:, p], "--", color=line.get_color(), lw=0.8)
        ax_t.plot(t, results["T_surface"][:, p], ":", color=line.get_color(), lw=0.8)
        ax_r.plot(results["xi"], results["T"][-1, p], "o-", ms=3, color=line.get_color())
    ax_t.set(xlabel="t (s)", ylabel="T (K)", title="mean (solid), centre (--), surface (:)")
    ax_t.legend(fontsize=7)
    ax_r.set(xlabel="r / R", ylabel="T (K)", title=f"profiles at t = {t[-1]:g} s")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
