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


def dense_matrix(diag: np.ndarray, coupling: np.ndarray) -> np.ndarray:
    """One particle's whole matrix from its structure, (n, M V, M V).

    ``J[(i, v), (j, w)] = diag[i, v, w] [i = j] + coupling[v, i, j] [v = w]`` for the node
    blocks ``diag`` (n, M, V, V) and the per-variable couplings ``coupling`` (n, V, M, M)
    (0 on their diagonals), in the node-interleaved order of the state.
    """
    n, m, v, _ = diag.shape
    J = np.zeros((n, m, v, m, v))
    vi = np.arange(v)
    J[:, :, vi, :, vi] = coupling.transpose(1, 0, 2, 3)  # (V, n, M, M)
    mi = np.arange(m)
    J[:, mi, :, mi, :] += diag.transpose(1, 0, 2, 3)  # (M, n, V, V)
    return J.reshape(n, m * v, m * v)


class DenseBlocks:
    """``I - s J`` of the spectral porous model, inverted whole per particle.

    The counterpart of :class:`~parscale.server.integrators.block_tridiagonal.BandedLU`
    (same ``ok`` and ``solve``) for the Jacobian of
    :meth:`~parscale.server.models.porous_spectral.SpectralPorousParticle.jacobian`:
    node blocks ``diag`` (n, M, V, V) and per-variable couplings ``coupling`` (n, V, M, M),
    ``scale`` (n,) the ``s`` per particle. The (M V) x (M V) matrices are inverted by
    LAPACK (:class:`DenseInverse`); a particle whose matrix or right-hand side is not
    finite, or is singular, is reported in ``ok`` and solved as the identity, so it never
    touches the others.
    """

    def __init__(self, diag: np.ndarray, coupling: np.ndarray, scale: np.ndarray) -> None:
        n, m, v, _ = diag.shape
        self.shape = (n, m, v)
        finite = (
            np.isfinite(diag).all(axis=(1, 2, 3))
            & np.isfinite(coupling).all(axis=(1, 2, 3))
            & np.isfinite(scale)
        )
        W = dense_matrix(diag, coupling)
        W *= np.where(finite, -scale, 0.0)[:, None, None]
        if not finite.all():
            W[~finite] = 0.0
        W.reshape(n, -1)[:, :: m * v + 1] += 1.0
        self.inv = DenseInverse(W).inv
        self.ok = finite & np.isfinite(self.inv).all(axis=(1, 2))
        if not self.ok.all():
            self.inv[~self.ok] = np.eye(m * v)

    def solve(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Solve ``(I - s J) x = r`` for ``r`` (n, M, V); returns x (into ``out`` if given)."""
        n = r.shape[0]
        flat = r.reshape(n, -1)
        finite = np.isfinite(flat).all(axis=1)
        if not finite.all():
            self.ok &= finite
            flat = np.where(finite[:, None], flat, 0.0)
        x = np.matmul(self.inv, flat[:, :, None])[:, :, 0].reshape(self.shape)
        if out is None:
            return x
        out[...] = x
        return out
