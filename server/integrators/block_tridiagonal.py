"""Factorisation of ``I - s J`` for a batch of particles (block tridiagonal J).

One particle's Jacobian on the node-interleaved layout is block tridiagonal:
V x V blocks on the diagonal (local reactions couple all variables of a node) and
diagonal blocks off it (transport couples a variable only to itself in the
neighbouring nodes). Two factorisations, same interface, chosen by :func:`factor`:

* :class:`BandedLU` — the whole batch as one banded matrix (``kl = ku = V``),
  LAPACK ``dgbtrf``/``dgbtrs`` with partial pivoting: no Python loop at all, the
  fastest for a few particles. Particles stay decoupled under pivoting: a row of the
  next particle has no entry in a column of this one, so it is never chosen as a
  pivot unless the column is zero — a singular particle, whose own rows then turn
  non-finite.
* :class:`BlockThomas` — the block Thomas algorithm, a Python loop over the M
  nodes vectorised over the particles (on the last, contiguous axis), diagonal
  blocks inverted by Gauss-Jordan without pivoting: ``I - s J`` tends to the
  identity as the step ``s`` shrinks, so a particle whose pivot vanishes (reported
  in ``ok``) is cured by a smaller step. LAPACK's unblocked band code pays a few
  BLAS calls per row, so this is the faster one for many particles.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators import tridiagonal
from parscale.server.integrators.dense import DenseBlocks
from scipy.linalg import lapack

#: Pivots smaller than this (relative to the block's largest entry) count as singular.
PIVOT_TOLERANCE = 1e-12


#: From this many particles on, :func:`factor` uses the block Thomas algorithm (the rule
#: of the scalar solver, :mod:`~parscale.server.integrators.tridiagonal`).
THOMAS_MIN_PARTICLES = tridiagonal.THOMAS_MIN_PARTICLES


def factor(
    diag: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    scale: np.ndarray,
    layouts: dict | None = None,
    workspace: Workspace | None = None,
) -> BandedLU | BlockThomas | DenseBlocks:
    """Factor ``I - s J`` with the faster method for the batch size (see module docstring).

    ``layouts`` is a cache of band index arrays the caller keeps between calls;
    ``workspace`` one of scratch arrays (the factorisation is valid until the next
    call with the same workspace). ``lower = None`` marks the spectral grid's Jacobian
    (``upper`` then holds its per-variable couplings, (n, V, M, M)): factored whole per
    particle by :class:`~parscale.server.integrators.dense.DenseBlocks`.
    """
    if lower is None:
        return DenseBlocks(diag, upper, scale)
    if diag.shape[0] >= THOMAS_MIN_PARTICLES:
        return BlockThomas(diag, lower, upper, scale, workspace)
    return BandedLU(diag, lower, upper, scale, layouts)


class Workspace:
    """Scratch arrays kept between calls, by name, reused while they are big enough.

    A fresh array of a few MB costs its page faults on first touch, as much as several
    passes over it; a batch loop that reuses its arrays pays them once. An array from
    :meth:`get` is valid until the next :meth:`get` of the same name.
    """

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """An uninitialised float array of ``shape`` (C order) under ``name``."""
        size = int(np.prod(shape))
        a = self._arrays.get(name)
        if a is None or a.size < size:
            a = self._arrays[name] = np.empty(size)
        return a[:size].reshape(shape)


class BandedLU:
    """LU factorisation of ``I - s J`` for a batch of particles, one banded LAPACK matrix.

    Parameters
    ----------
    diag : ndarray, shape (n, M, V, V)
        Diagonal blocks of ``J``.
    lower, upper : ndarray, shape (n, M, V)
        Couplings of row ``i`` to node ``i - 1`` and ``i + 1`` (entries 0 and M-1 unused).
    scale : ndarray, shape (n,)
        ``s`` per particle (gamma h for a Rosenbrock method), s.

    Attributes
    ----------
    ok : ndarray of bool, shape (n,)
        False for particles whose matrix is singular.

    """

    def __init__(
        self,
        diag: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        scale: np.ndarray,
        layouts: dict | None = None,
    ) -> None:
        n, m, v, _ = diag.shape
        self.shape = (n, m, v)
        self.kl = self.ku = v
        size = n * m * v
        rows = 2 * self.kl + self.ku + 1
        ab = np.zeros((rows, size))
        d_idx, l_idx, u_idx = band_indices(n, m, v, layouts)
        # the batch is one banded matrix: a particle's NaN or zero pivot would reach its
        # neighbours through zero couplings (0 * NaN), so such particles are factored as
        # the identity and reported not ok
        finite = (
            np.isfinite(diag).all(axis=(1, 2, 3))
            & np.isfinite(scale)
            & np.isfinite(lower).all(axis=(1, 2))
            & np.isfinite(upper).all(axis=(1, 2))
        )
        s = np.where(finite, -scale, 0.0)
        if not finite.all():
            diag, lower, upper = (
                np.where(finite.reshape(-1, *(1,) * (a.ndim - 1)), a, 0.0)
                for a in (diag, lower, upper)
            )
        flat = ab.reshape(-1)
        flat[d_idx] = (diag * s[:, None, None, None]).ravel()
        flat[l_idx] = (lower[:, 1:, :] * s[:, None, None]).ravel()
        flat[u_idx] = (upper[:, :-1, :] * s[:, None, None]).ravel()
        ab[self.kl + self.ku] += 1.0  # the identity on the main diagonal
        self.lu, self.piv, info = lapack.dgbtrf(ab, self.kl, self.ku, overwrite_ab=True)
        if info < 0:  # pragma: no cover - argument error, a bug here
            raise RuntimeError(f"dgbtrf: illegal argument {-info}")
        diag_u = self.lu[self.kl + self.ku].reshape(n, m * v)
        self.ok = (diag_u != 0.0).all(axis=1) & finite
        if not self.ok.all():  # no division by a zero pivot in the solves
            diag_u[diag_u == 0.0] = 1.0

    def solve(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Solve ``(I - s J) x = r`` for ``r`` of shape (n, M, V); returns x, same shape.

        ``out`` (n, M, V), if given, receives x.
        """
        finite = np.isfinite(r).all(axis=(1, 2))
        if not (finite.all() and self.ok.all()):  # keep bad rows out of the others' solve
            self.ok &= finite
            r = np.where(self.ok[:, None, None], r, 0.0)
        x, info = lapack.dgbtrs(self.lu, self.kl, self.ku, r.reshape(-1), self.piv)
        if info < 0:  # pragma: no cover
            raise RuntimeError(f"dgbtrs: illegal argument {-info}")
        x = x.reshape(self.shape)
        if not self.ok.all():
            self.ok &= np.isfinite(x).all(axis=(1, 2))
        if out is None:
            return x
        out[...] = x
        return out


class BlockThomas:
    """Block Thomas factorisation of ``I - s J`` (same parameters as :class:`BandedLU`).

    Works on preallocated arrays with the particles on the last axis, so that every
    operation of the loops over nodes is one contiguous pass without temporaries.
    """

    def __init__(
        self,
        diag: np.ndarray,
        lower: np.ndarray,
        upper: np.ndarray,
        scale: np.ndarray,
        workspace: Workspace | None = None,
    ) -> None:
        n, m, v, _ = diag.shape
        s = -scale
        ws = self._ws = workspace or Workspace()
        # particles last: (M, V, V, n) and (M, V, n)
        A = ws.get("thomas.A", (m, v, v, n))
        np.multiply(diag.transpose(1, 2, 3, 0), s, out=A)
        idx = np.arange(v)
        A[:, idx, idx, :] += 1.0
        self.a = ws.get("thomas.a", (m, v, n))
        np.multiply(lower.transpose(1, 2, 0), s, out=self.a)
        self.b = ws.get("thomas.b", (m, v, n))
        np.multiply(upper.transpose(1, 2, 0), s, out=self.b)
        self.inv = ws.get("thomas.inv", (m, v, v, n))
        #: E_i = W_i^{-1} diag(b_i), the back substitution's matrices (i < M - 1)
        self.E = ws.get("thomas.E", (m - 1, v, v, n))
        ok = np.ones(n, bool)
        W = ws.get("thomas.W", (v, v, n))
        work = ws.get("thomas.work", (v, v, n))
        for i in range(m):
            if i:  # Schur complement: W_i = A_i - diag(a_i) W_{i-1}^{-1} diag(b_{i-1})
                np.multiply(self.inv[i - 1], self.b[i - 1][None, :, :], out=self.E[i - 1])
                np.multiply(self.a[i][:, None, :], self.E[i - 1], out=W)
                np.subtract(A[i], W, out=W)
            else:
                W[...] = A[0]
            ok &= _invert(W, self.inv[i], work)
        self.ok = ok
        self.n, self.m, self.v = n, m, v

    def solve(self, r: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Solve ``(I - s J) x = r`` for ``r`` of shape (n, M, V); returns x, same shape.

        ``out`` (n, M, V), if given, receives x.
        """
        m = self.m
        ws = self._ws
        rt = ws.get("thomas.r", (m, self.v, self.n))  # (M, V, n), a copy: scratch below
        rt[...] = r.transpose(1, 2, 0)
        z = ws.get("thomas.z", (m, self.v, self.n))
        w = ws.get("thomas.w", (self.v, self.n))
        inv, a, E = self.inv, self.a, self.E
        _matvec(inv[0], rt[0], z[0])
        for i in range(1, m):
            np.multiply(a[i], z[i - 1], out=w)
            np.subtract(rt[i], w, out=w)
            _matvec(inv[i], w, z[i])
        for i in range(m - 2, -1, -1):
            _matvec(E[i], z[i + 1], rt[i])
            z[i] -= rt[i]
        if out is None:
            return np.ascontiguousarray(z.transpose(2, 0, 1))
        out[...] = z.transpose(2, 0, 1)
        return out


def _matvec(A: np.ndarray, x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``A x`` into ``out`` for A of shape (V, V, n) and x of shape (V, n)."""
    return np.einsum("vwn,wn->vn", A, x, out=out)


def _invert(W: np.ndarray, inv: np.ndarray, work: np.ndarray) -> np.ndarray:
    """The inverses of the blocks W (V, V, n) into ``inv``; which ones are regular, (n,).

    ``W`` is overwritten, ``work`` (V, V, n) is scratch. V = 2 and 3 by the adjugate
    (:func:`_adjugate`, ~9x faster), larger blocks by :func:`_gauss_jordan`.
    """
    v = W.shape[0]
    if v == 1:
        ok = np.abs(W[0, 0]) > 0
        with np.errstate(divide="ignore"):
            np.divide(1.0, np.where(ok, W, 1.0), out=inv)
        return ok
    if v <= 3:
        return _adjugate(W, inv, work)
    return _gauss_jordan(W, inv, work)


def _gauss_jordan(W: np.ndarray, inv: np.ndarray, work: np.ndarray) -> np.ndarray:
    """:func:`_invert` by Gauss-Jordan without pivoting, any V.

    Each elimination updates all rows at once (row k with factor 0, which leaves it
    unchanged); a pivot at most ``PIVOT_TOLERANCE`` times the block's largest entry makes
    the block singular.
    """
    v = W.shape[0]
    inv[...] = 0.0
    idx = np.arange(v)
    inv[idx, idx, :] = 1.0
    scale = np.abs(W).max(axis=(0, 1))
    ok = scale > 0
    f = np.empty((v, 1, W.shape[2]))
    for k in range(v):
        p = W[k, k].copy()
        small = np.abs(p) <= PIVOT_TOLERANCE * scale
        ok &= ~small
        p[small] = 1.0
        r = 1.0 / p
        W[k] *= r
        inv[k] *= r
        f[:, 0] = W[:, k]
        f[k] = 0.0
        np.multiply(f, W[k][None], out=work)
        W -= work
        np.multiply(f, inv[k][None], out=work)
        inv -= work
    return ok


#: Blocks whose determinant, scaled to entries of at most 1, is smaller than this go from
#: the adjugate (not backward stable) to Gauss-Jordan: ~200x smaller residuals on such
#: blocks; the Schur complements of a Rosenbrock matrix are far from it (near I).
ADJUGATE_MIN_DETERMINANT = 1e-3


def _adjugate(W: np.ndarray, inv: np.ndarray, work: np.ndarray) -> np.ndarray:
    """:func:`_invert` for V = 2 or 3: the adjugate over the determinant, one pass per entry.

    Each block is first divided by its largest entry in size (no overflow in the
    products). Blocks with a scaled determinant under :data:`ADJUGATE_MIN_DETERMINANT`
    (or not finite) are inverted again by :func:`_gauss_jordan`, which decides whether
    they are singular.
    """
    scale = np.abs(W).max(axis=(0, 1))
    ok = scale > 0
    scale[~ok] = 1.0
    W /= scale
    tmp, det = work[0, 0], work[0, 1]
    if W.shape[0] == 2:
        inv[0, 0], inv[1, 1] = W[1, 1], W[0, 0]
        np.negative(W[0, 1], out=inv[0, 1])
        np.negative(W[1, 0], out=inv[1, 0])
        np.multiply(W[0, 0], W[1, 1], out=det)
        det -= np.multiply(W[0, 1], W[1, 0], out=tmp)
    else:
        for r in range(3):  # inv[r, c] = cofactor of W[c, r]
            r1, r2 = (r + 1) % 3, (r + 2) % 3
            for c in range(3):
                c1, c2 = (c + 1) % 3, (c + 2) % 3
                np.multiply(W[c1, r1], W[c2, r2], out=inv[r, c])
                inv[r, c] -= np.multiply(W[c1, r2], W[c2, r1], out=tmp)
        np.multiply(W[0, 0], inv[0, 0], out=det)
        det += np.multiply(W[0, 1], inv[1, 0], out=tmp)
        det += np.multiply(W[0, 2], inv[2, 0], out=tmp)
    with np.errstate(invalid="ignore"):
        weak = ~(np.abs(det) >= ADJUGATE_MIN_DETERMINANT)
    det[weak] = 1.0
    det *= scale
    inv /= det
    if weak.any():
        rows = np.flatnonzero(weak)
        sub_inv = np.empty(W.shape[:2] + (rows.size,))
        ok[rows] &= _gauss_jordan(W[..., rows], sub_inv, np.empty_like(sub_inv))
        inv[..., rows] = sub_inv / scale[rows]
    return ok


def band_indices(n: int, m: int, v: int, cache: dict | None = None) -> tuple[np.ndarray, ...]:
    """Flat indices into the band storage ``ab`` (2V+V+1 rows x N) of the three block kinds.

    LAPACK stores ``A[i, j]`` at ``ab[kl + ku + i - j, j]``, here ``kl = ku = V``.
    Pure functions of the sizes, kept in ``cache`` (the caller's) per (n, M, V).
    """
    key = (n, m, v)
    hit = cache.get(key) if cache is not None else None
    if hit is not None:
        return hit
    size = n * m * v
    off = 2 * v
    base = (np.arange(n)[:, None] * m + np.arange(m)[None, :]) * v  # (n, M)
    a = np.arange(v)
    r = base[:, :, None, None] + a[None, None, :, None]  # row
    c = base[:, :, None, None] + a[None, None, None, :]  # column
    d_idx = ((off + r - c) * size + c).ravel()
    rl = (base[:, 1:, None] + a).ravel()  # rows of nodes 1..
    l_idx = (off + v) * size + (rl - v)
    ru = (base[:, :-1, None] + a).ravel()
    u_idx = (off - v) * size + (ru + v)
    if cache is not None:
        if len(cache) > 16:
            cache.pop(next(iter(cache)))
        cache[key] = (d_idx, l_idx, u_idx)
    return d_idx, l_idx, u_idx
