"""Factorisation of a batch of scalar tridiagonal systems in the nodes x particles layout.

The scalar counterpart of :mod:`~parscale.server.integrators.block_tridiagonal`
(one unknown per node), with the same interface: :func:`factor` returns an object
whose ``solve(r, out)`` solves every particle's system at once. Arrays have shape
(M, n), nodes first, so that every node's row over the particles is contiguous. Two
factorisations, chosen by :func:`factor` with the threshold both modules share
(:data:`THOMAS_MIN_PARTICLES`):

* :class:`LapackTridiagonal` — the whole batch as one tridiagonal system (the entries
  between particles are zero), LAPACK ``dgttrf``/``dgttrs``: no Python loop, the
  faster for a few particles.
* :class:`ThomasTridiagonal` — the Thomas algorithm, a Python loop over the M nodes
  vectorised over the particles, without pivoting: ``I - gamma h J`` tends to I as h
  shrinks, so a particle with a vanishing pivot (non-finite result) is cured by the
  step rejection; it keeps the particles apart. The faster for many particles.

``bench/bench_nonlinear.py`` (N = 10 and 1e3) measures the two through ``ros2``.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg.lapack import dgttrf, dgttrs

#: From this many particles on, :func:`factor` here and in the block module use the
#: Thomas sweep: below it LAPACK's single call wins, above it the sweep's per-node numpy
#: calls are paid over enough particles. One rule for both (the crossover at M = 20 lies
#: near it for the scalar and the 2 x 2 to 4 x 4 block systems; see
#: docs/notes-moved-from-docstrings.md, measured through ``bench/bench_nonlinear.py``).
THOMAS_MIN_PARTICLES = 256


def factor(
    diag: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    work: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> LapackTridiagonal | ThomasTridiagonal:
    """Factor the tridiagonal matrices with the faster method for the batch size.

    Parameters
    ----------
    diag : ndarray, shape (M, n)
        Diagonals.
    lower, upper : ndarray, shape (M - 1, n)
        ``lower[i - 1]`` couples row i to node i - 1, ``upper[i]`` row i to node i + 1.
        The three arrays are kept (not copied) until the factorisation is done with.
    work : tuple of ndarray, optional
        Scratch for the Thomas sweep: inverse pivots (M, n), multipliers (M - 1, n) and
        one row (n,); allocated if not given.

    """
    if diag.shape[1] < THOMAS_MIN_PARTICLES:
        lu = LapackTridiagonal.of(diag, lower, upper, work)
        if lu is not None:
            return lu
    return ThomasTridiagonal(diag, lower, upper, work)


class ThomasTridiagonal:
    """Thomas factorisation: inverse pivots and multipliers (see :func:`factor`)."""

    def __init__(
        self,
        diag: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        work: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    ) -> None:
        if work is None:
            work = (np.empty_like(diag), np.empty_like(lower), np.empty(diag.shape[1]))
        inv, mult, piv = work
        self.upper, self.inv, self.mult, self.tmp = upper, inv, mult, piv
        np.divide(1.0, diag[0], out=inv[0])
        for i in range(1, diag.shape[0]):
            mi = np.multiply(lower[i - 1], inv[i - 1], out=mult[i - 1])
            np.multiply(mi, upper[i - 1], out=piv)  # the matrix is kept
            np.subtract(diag[i], piv, out=piv)
            np.divide(1.0, piv, out=inv[i])

    def solve(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Solve for the right-hand sides ``r`` (M, n) into ``out`` (default: in place)."""
        out = r if out is None else out
        inv, mult, tmp, upper = self.inv, self.mult, self.tmp, self.upper
        m = r.shape[0]
        if out is not r:
            out[0] = r[0]
        for i in range(1, m):
            np.multiply(mult[i - 1], out[i - 1], out=tmp)
            np.subtract(r[i], tmp, out=out[i])
        out[-1] *= inv[-1]
        for i in range(m - 2, -1, -1):
            np.multiply(upper[i], out[i + 1], out=tmp)
            out[i] -= tmp
            out[i] *= inv[i]
        return out


class LapackTridiagonal:
    """``dgttrf`` of the whole batch as one tridiagonal system, particle after particle.

    A non-finite value in one particle could reach its neighbours through the zero
    entries between them (0 * inf); then that solve and all later ones use the Thomas
    sweep, which keeps the particles apart.
    """

    def __init__(self, factors: tuple, matrix: tuple, work) -> None:
        self._factors, self._matrix, self._work = factors, matrix, work
        self._thomas: ThomasTridiagonal | None = None

    @classmethod
    def of(
        cls, diag: np.ndarray, lower: np.ndarray, upper: np.ndarray, work=None
    ) -> LapackTridiagonal | None:
        """The factorisation, or None if LAPACK finds an exactly singular pivot."""
        m, n = diag.shape
        d = diag.T.copy()
        dl = np.zeros((n, m))
        dl[:, :-1] = lower.T
        du = np.zeros((n, m))
        du[:, :-1] = upper.T
        dl, d, du, du2, ipiv, info = dgttrf(
            dl.reshape(-1)[:-1], d.reshape(-1), du.reshape(-1)[:-1], 1, 1, 1
        )
        if info != 0:
            return None
        return cls((dl, d, du, du2, ipiv), (diag, lower, upper), work)

    def solve(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Solve for the right-hand sides ``r`` (M, n) into ``out`` (default: in place)."""
        out = r if out is None else out
        if self._thomas is not None:
            return self._thomas.solve(r, out)
        m, n = r.shape
        x, _ = dgttrs(*self._factors, r.T.copy().reshape(-1, 1), overwrite_b=1)
        if not np.isfinite(x).all():
            self._thomas = ThomasTridiagonal(*self._matrix, self._work)
            return self._thomas.solve(r, out)
        out[...] = x.reshape(n, m).T
        return out
