"""Conservative remap of per-volume fields when a particle's radius changes.

The grid is fixed in r/R, so a new radius moves every cell boundary. Each new cell
takes the volume-weighted average of the old cells it overlaps (cells as the
vertex-centred finite-volume shells of :mod:`~parscale.server.grid`):

* shrinking: what lies beyond the new radius leaves the particle and is returned
  as ``removed``;
* growing: the new outer shell is filled with the old surface value (material
  deposited at the surface state) and its content is returned as ``added``.

So for every field ``sum_i V_i^new f_i^new = sum_j V_j^old f_j^old - removed + added``
holds to round-off, a uniform profile stays exactly uniform, and an unchanged
radius changes nothing.
"""

from __future__ import annotations

import numpy as np
from parscale.server.grid import SphericalGrid


def cell_edges(grid: SphericalGrid) -> np.ndarray:
    """Cell boundaries in r/R, shape (M + 1,) (:meth:`SphericalGrid.cell_edges`).

    Finite volumes: 0, the face midpoints, 1; the spectral grid: the shells that hold its
    node volumes.
    """
    return grid.cell_edges()


def remap(
    values: np.ndarray, R_old: np.ndarray, R_new: np.ndarray, grid: SphericalGrid
) -> tuple[np.ndarray, np.ndarray]:
    """Remap per-volume ``values`` (n, M, K) from radii ``R_old`` to ``R_new`` (both (n,), m).

    Returns
    -------
    new : ndarray, shape (n, M, K)
        Remapped per-volume values.
    change : ndarray, shape (n, K)
        Content added (> 0, growth) or removed (< 0, shrinkage) by the remap, in the
        values' unit times m^3.

    """
    e = cell_edges(grid)
    old = np.multiply.outer(R_old, e)  # (n, M+1) physical edges
    new = np.multiply.outer(R_new, e)
    lo = np.maximum(new[:, :-1, None], old[:, None, :-1])  # (n, M_new, M_old)
    hi = np.minimum(new[:, 1:, None], old[:, None, 1:])
    overlap = (4.0 * np.pi / 3.0) * np.clip(hi * hi * hi - lo * lo * lo, 0.0, None)
    content = np.einsum("nij,njk->nik", overlap, values)  # from the old cells
    # growth: the part of each new cell beyond the old radius takes the surface value
    beyond_lo = np.maximum(new[:, :-1], R_old[:, None])
    beyond = (4.0 * np.pi / 3.0) * np.clip(new[:, 1:] ** 3 - beyond_lo**3, 0.0, None)
    added = beyond[..., None] * values[:, -1:, :]
    content += added
    volume_new = (4.0 * np.pi / 3.0) * np.diff(new**3, axis=1)
    result = content / volume_new[..., None]
    # shrinkage: the part of each old cell beyond the new radius leaves
    cut_lo = np.maximum(old[:, :-1], R_new[:, None])
    cut = (4.0 * np.pi / 3.0) * np.clip(old[:, 1:] ** 3 - cut_lo**3, 0.0, None)
    change = added.sum(axis=1) - np.einsum("nj,njk->nk", cut, values)
    same = R_new == R_old
    result[same] = values[same]
    change[same] = 0.0
    return result, change
