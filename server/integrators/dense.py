"""Factorisation of a batch of small dense systems, one per particle.

The dense counterpart of :mod:`~parscale.server.integrators.tridiagonal` for the spectral
grid (every node couples to every other), with the same ``solve(r, out)`` interface and
the nodes x particles layout of the right-hand sides (M, n). The matrices (n, M, M) are
inverted once by LAPACK's batched ``getrf``/``getri`` (numpy's ``inv``); each solve is then
one batched matrix-vector product. A singular matrix gives NaN for its particle only (the
step rejection cures it, as for a vanishing pivot of the Thomas sweep).
"""

from __future__ import annotations

import numpy as np


class DenseInverse:
    """Inverses of the matrices ``W`` (n, M, M); :meth:`solve` applies them."""

    def __init__(self, W: np.ndarray) -> None:
        try:
            self.inv = np.linalg.inv(W)
        except np.linalg.LinAlgError:  # a singular particle: the others still solve
            self.inv = np.empty_like(W)
            for p in range(W.shape[0]):
                try:
                    self.inv[p] = np.linalg.inv(W[p])
                except np.linalg.LinAlgError:
                    self.inv[p] = np.nan

    def solve(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Solve for the right-hand sides ``r`` (M, n) into ``out`` (default: in place)."""
        x = np.matmul(self.inv, r.T[:, :, None])[:, :, 0]
        out = r if out is None else out
        out[...] = x.T
        return out
