"""``results.npz`` and ``summary.txt`` of a coupled LIGGGHTS run, over all MPI ranks.

Every rank writes its own atoms and history (``results.rankR.npz``); rank 0 then merges
them into ``results.npz``: per-atom arrays in id order, history rows summed over ranks
(every rank has the same rows: the exchanges are collective).
"""

from __future__ import annotations

import ctypes
from pathlib import Path
from typing import Any

import numpy as np

#: Per-atom arrays of a rank's results (the rest is history or scalars).
PER_ATOM = ("ids", "radius", "x", "Temp", "T_surface", "T_mean", "T_centre", "Q_imposed")
#: History columns summed over ranks (the others are taken from rank 0).
SUMMED = ("n", "added", "removed", "arrived", "reset", "energy")


def rank_file(path: Path, rank: int) -> Path:
    """The file rank ``rank`` writes its part of ``path`` to."""
    return path.with_name(f"{path.stem}.rank{rank}{path.suffix}")


def merge(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One rank-independent result from every rank's :meth:`FixCoupling.results`.

    Parameters
    ----------
    parts : list of dict
        One per rank, in rank order.

    Returns
    -------
    dict of str to ndarray
        Per-atom arrays concatenated and sorted by id (with ``Temp0``, ``t0`` and
        ``rank``, the rank that owned each atom at the end); ``history_*`` columns of
        :data:`SUMMED` summed over ranks, ``history_T_avg`` weighted by atoms,
        ``history_seconds`` and ``history_wait`` the slowest rank's; scalars from rank 0.

    """
    ids = np.concatenate([p["ids"] for p in parts])
    order = np.argsort(ids, kind="stable")
    out = {
        key: np.concatenate([p[key] for p in parts])[order] for key in (*PER_ATOM, "Temp0", "t0")
    }
    out["owner"] = np.concatenate([np.full(p["ids"].size, int(p["rank"])) for p in parts])[order]
    first = parts[0]
    for key, value in first.items():
        if key.startswith("history_"):
            column = key.removeprefix("history_")
            stack = np.stack([np.asarray(p[key], np.float64) for p in parts])
            if column in SUMMED:
                out[key] = stack.sum(axis=0)
            elif column == "T_avg":
                n = np.stack([p["history_n"] for p in parts]).astype(np.float64)
                with np.errstate(invalid="ignore"):
                    out[key] = np.nansum(stack * n, axis=0) / n.sum(axis=0)
            elif column in ("seconds", "wait"):
                out[key] = stack.max(axis=0)
            else:
                out[key] = value
        elif key not in out and np.ndim(value) == 0:
            out[key] = value
    return out


def gather(coupling: Any, path: Path) -> dict[str, np.ndarray] | None:
    """Write this rank's results; on rank 0 merge every rank's into ``path``.

    Returns
    -------
    dict or None
        The merged results on rank 0, None on the others.

    """
    mine = coupling.results()
    if coupling.nprocs == 1:
        merged = merge([mine])
        np.savez(path, **merged)
        return merged
    np.savez(rank_file(path, coupling.rank), **mine)
    barrier = np.zeros(1)
    coupling.shim.parscale_allreduce_sum(
        coupling.lmp._handle, barrier.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 1
    )
    if coupling.rank != 0:
        return None
    parts = []
    for rank in range(coupling.nprocs):
        with np.load(rank_file(path, rank)) as data:
            parts.append(dict(data))
    merged = merge(parts)
    np.savez(path, **merged)
    return merged


def summary(coupling: Any, r: dict[str, np.ndarray]) -> str:
    """A few lines on what was run and what it cost, from the merged results ``r``."""
    n, energy, seconds = r["history_n"], r["history_energy"], r["history_seconds"]
    lines = [
        f"mode             {'coupled to parscale' if coupling.coupled else 'LIGGGHTS lumped'}"
        + (f" ({coupling.nprocs} MPI ranks)" if coupling.nprocs > 1 else ""),
        f"runs             {coupling.runs} (fix parscale couple_every {coupling.couple_every}), "
        f"{n.size} exchanges, t = {float(r['time']):.6g} s",
        f"particles        {int(n[0]) if n.size else 0} at first, {r['ids'].size} at end, "
        f"{int(r['history_added'].sum())} added, {int(r['history_removed'].sum())} removed, "
        f"{int(r['history_reset'].sum())} reset by the script",
    ]
    if coupling.coupled and energy.size:
        lines.append(f"server energy    {energy[0]:.10g} J -> {energy[-1]:.10g} J")
    lines.append(
        f"wall time        exchanges {seconds.sum():.3f} s "
        f"({1e3 * seconds.mean() if seconds.size else 0.0:.4f} ms each)"
    )
    if coupling.coupled:
        k = coupling.per_type("thermalConductivity", np.unique(coupling.lmp.types()))
        lam = (coupling.client.scene.get("material") or {}).get("conductivity")
        lines.append(
            "conductivity     LIGGGHTS thermalConductivity "
            + (", ".join(f"type {t}: {v:.6g}" for t, v in k.items()) or "unknown")
            + f" W/(m K) sets the contact conductance; the server's {lam} W/(m K) "
            "conducts inside the particles"
        )
        if coupling.heat_source:
            lines.append("heat source      heatSource passed on as Q_imposed")
        if coupling.fluid:
            lines.append(
                "fluid            heatTransCoeff / heatFluid passed on as h_fluid / T_fluid"
            )  # noqa: E501
    lines.extend(f"warning          {w}" for w in coupling.warnings)
    return "\n".join(lines) + "\n"
