"""The exact heat step in the propagator's modal coordinates: the compiled kernels.

A particle's state is ``z`` with ``T = V z`` (``V`` the basis of its propagator class,
see :class:`~parscale.server.integrators.exact.ModalClasses`). One step of a class is
diagonal but for a Dirichlet scene's held surface node ``z_h`` (the last coordinate)::

    z'_k = c_k z_k + [(mu_k - c_k) z_k + a_k (r . z) + d_k z_h + g_k u_s + e_k q_source]

(``r . z`` the energy correction, a uniform shift ``a`` of the nodes that closes each
step's energy balance as :func:`~parscale.server.integrators.exact.conserve` closes the
node propagator's; the held node's row the identity, ``z'_h = z_h``; ``c_k`` 1 for slow
modes, ``mu_k >= 1/2``: in increments, so that a mode that hardly changes, such as an
isolated particle's uniform one, does not drift by a rounding per step; 0 for fast ones,
whose new value is no difference of large terms). In the same pass, the
reply rows, each a row of the node propagator on the start state and inputs: the mean
surface heat flow over the step (W), the new surface and centre nodes (K); the new mean
temperature ``m . z'`` (K); and the validity check: every node finite and > 0 K, proven
from ``m . z' -+ b . |z'|`` and, where that bound cannot prove it, node by node.

One pass over each particle's row (``z`` particle-major, shape (n, M)); particles of one
class in a row of the batch share their coefficient rows; the loop over blocks of
:data:`BLOCK` particles runs on numba's threads (:mod:`parscale.server.threads`); the
node-by-node check, rarely needed, runs after each block's hot loop, so that the hot loop
stays free of it (and vectorised). Each
particle is computed alone by the same instructions, so the results do not depend on the
thread count or on the other particles.

Compiled with numba when first called (each kernel for one signature; :func:`compile_kernels`
does it ahead), cached on disk (``NUMBA_CACHE_DIR``; a warm cache loads in about a second);
``NUMBA_DISABLE_JIT=1`` runs this same source in Python (slowly) for debugging. The sums
over modes may be reordered
and fused (``reassoc``, ``contract``, ``nsz``: so that they vectorise); NaN and inf are
kept (no ``nnan``, ``ninf``), so the checks see them.
"""

from __future__ import annotations

import functools
import time

import numba
import numpy as np

#: Rows of a class's coefficient block (shape (c, len(ROWS), M)): the step, then the
#: mean surface heat flow, new surface and centre node per unit of each start mode, then
#: the new mean per unit of each new mode and the bound's weights.
ROWS = (
    "keep", "decay", "a", "d", "g_s", "g_q", "r", "w_q", "w_surface", "w_centre", "mean",
    "bound",
)  # fmt: skip
KEEP, DECAY, A, D, G_S, G_Q, R, W_Q, W_SURFACE, W_CENTRE, MEAN, BOUND = range(len(ROWS))
#: Columns of a class's input block (shape (c, 6)): the mean surface heat flow, the new
#: surface and the new centre node per unit ``u_s`` and ``q_source``.
INPUTS = ("q_s", "q_q", "surface_s", "surface_q", "centre_s", "centre_q")
#: Particles per block of the parallel loop.
BLOCK = 256
#: Calls of fewer particles than this run on one thread (see :func:`parallel_jit`).
PARALLEL_MIN = 4096
#: The bound proves the nodes positive only with this margin above its round-off.
MARGIN = 1e-12
#: ... and finite only below this (K).
HUGE = 1e300
#: What the compiled sums may do (see the module doc).
FASTMATH = {"reassoc", "contract", "nsz"}

jit = numba.njit(cache=True, fastmath=FASTMATH, nogil=True)


def parallel_jit(signature: str, size: int):
    """A kernel compiled for ``signature`` only, when first called.

    One version whatever layouts it is given, compiled (or loaded from the cache) when it
    is first called or :func:`compile_kernels` runs, not at import: a server answers
    ``hello`` before anything is compiled. A call whose argument ``size`` has fewer than
    :data:`PARALLEL_MIN` rows runs on the calling thread alone (waking numba's other threads
    costs more than they save; the results are the same for any thread count).
    """

    def wrap(func):
        compiled = []

        @functools.wraps(func)
        def kernel(*args):
            if not compiled:
                compiled.append(
                    numba.njit(signature, cache=True, fastmath=FASTMATH, nogil=True, parallel=True)(
                        func
                    )
                )
            if args[size].shape[0] >= PARALLEL_MIN:
                return compiled[0](*args)
            threads = numba.get_num_threads()
            numba.set_num_threads(1)
            try:
                return compiled[0](*args)
            finally:
                numba.set_num_threads(threads)

        KERNELS.append(kernel)
        return kernel

    return wrap


#: The kernels of :func:`parallel_jit`, for :func:`compile_kernels`.
KERNELS: list = []


def lazy_jit(signature: str):
    """A serial kernel compiled for ``signature`` (any layouts) when first called."""

    def wrap(func):
        compiled = []

        @functools.wraps(func)
        def kernel(*args):
            if not compiled:
                compiled.append(numba.njit(signature, cache=True, nogil=True)(func))
            return compiled[0](*args)

        KERNELS.append(kernel)
        return kernel

    return wrap


@jit
def node_value(basis, i, z):  # pragma: no cover - compiled
    """Node ``i`` of the modal state ``z`` (M,) in ``basis`` (M, M): ``basis[i] . z`` (K)."""
    acc = 0.0
    for k in range(z.shape[0]):
        acc += basis[i, k] * z[k]
    return acc


@parallel_jit("void(f8[:, :, ::1], i8[::1], f8[:, :], f8[:, :], b1[::1])", size=2)
def apply_basis(
    bases: np.ndarray, labels: np.ndarray, src: np.ndarray, dst: np.ndarray, keep: np.ndarray
) -> None:
    """``dst[j] = bases[labels[j]] @ src[j]`` for the particles ``j`` where ``keep[j]``.

    Node temperatures from modal states (``bases``: the classes' ``V``) or back (their
    ``V^-1``); ``src`` and ``dst`` (n, M) in any layout; ``labels`` and ``keep`` (n,).
    """
    n, m = src.shape
    for j in numba.prange(n):
        if keep[j]:
            basis = bases[labels[j]]
            row = src[j]
            for i in range(m):
                dst[j, i] = node_value(basis, i, row)


#: Validity of a new state, as the hot loop decides it (:func:`_step_rows`).
INVALID, VALID, UNPROVEN = 0, 1, 2


@jit
def _nodes_valid(basis, new):  # pragma: no cover - compiled
    """Whether every node of the modal state ``new`` (M,) is finite and > 0 K."""
    for i in range(new.shape[0]):
        node = node_value(basis, i, new)
        if not (node > 0.0 and node < np.inf):
            return False
    return True


@jit
def _step_rows(  # noqa: PLR0913 - the kernel's operands  # pragma: no cover - compiled
    z, a, b, cf, cu, u_s, q_source, held, has_held, drives, start, out, status
):
    """:func:`modal_step` of the particles ``a..b``, all of the class of ``cf``, ``cu``.

    Each particle's start row is kept in ``start`` (row ``j - a``); ``status[j - a]`` says
    whether the new state is valid, not, or not proven by the bound (checked node by node
    after this loop: the node loop here would keep the compiler from vectorising it).
    """
    m = z.shape[1]
    last = m - 1
    for j in range(a, b):
        i = j - a
        for k in range(m):
            start[i, k] = z[j, k]
        if has_held:  # (Dirichlet) the surface node jumps to the held value: z_h
            z[j, last] = held[j]
        zh = z[j, last]
        us, qs = u_s[j], q_source[j]
        corr = 0.0  # the energy correction of the start state
        flow = 0.0
        surface = 0.0
        centre = 0.0
        for k in range(m):  # what the start state gives (read only: it vectorises)
            x = z[j, k]
            corr += cf[R, k] * x
            flow += cf[W_Q, k] * x
            surface += cf[W_SURFACE, k] * x
            centre += cf[W_CENTRE, k] * x
        flow += cu[0] * us + cu[1] * qs
        surface += cu[2] * us + cu[3] * qs
        centre += cu[4] * us + cu[5] * qs
        mean = 0.0
        spread = 0.0
        if drives:  # (one loop over every mode: no remainder iterations)
            for k in range(m):
                x = z[j, k]
                v = cf[KEEP, k] * x + (
                    cf[DECAY, k] * x
                    + cf[A, k] * corr
                    + cf[D, k] * zh
                    + cf[G_S, k] * us
                    + cf[G_Q, k] * qs
                )
                z[j, k] = v
                mean += cf[MEAN, k] * v
                spread += cf[BOUND, k] * abs(v)
        else:  # (no held surface node: nothing driven)
            for k in range(m):
                x = z[j, k]
                v = cf[KEEP, k] * x + (
                    cf[DECAY, k] * x + cf[A, k] * corr + cf[G_S, k] * us + cf[G_Q, k] * qs
                )
                z[j, k] = v
                mean += cf[MEAN, k] * v
                spread += cf[BOUND, k] * abs(v)
        out[0, j], out[1, j], out[2, j], out[3, j] = flow, surface, centre, mean
        if not (
            np.isfinite(flow)
            and surface > 0.0
            and centre > 0.0
            and surface < np.inf
            and centre < np.inf
        ):
            status[j - a] = INVALID
        elif mean - spread > MARGIN * (mean + spread) and mean + spread < HUGE:
            status[j - a] = VALID  # the bound proves every node finite and > 0 K
        else:
            status[j - a] = UNPROVEN


@parallel_jit(
    "void(f8[:, ::1], i8[::1], f8[::1], f8[::1], f8[::1], b1, b1, f8[:, :, ::1], f8[:, ::1],"
    " f8[:, :, ::1], f8[:, ::1], b1[::1])",
    size=0,
)
def modal_step(
    z: np.ndarray,
    labels: np.ndarray,
    u_s: np.ndarray,
    q_source: np.ndarray,
    held: np.ndarray,
    has_held: bool,
    drives: bool,
    coef: np.ndarray,
    coef_u: np.ndarray,
    bases: np.ndarray,
    out: np.ndarray,
    ok: np.ndarray,
) -> None:
    """One exact step of every particle of ``z``, in place; their reply rows and validity.

    Parameters
    ----------
    z : ndarray, shape (n, M)
        Modal states, particle-major (C order), updated in place where the step is valid.
    labels : ndarray of int, shape (n,)
        Each particle's class (index into ``coef``, ``coef_u`` and ``bases``).
    u_s, q_source : ndarray, shape (n,)
        Surface input (W) and volumetric source (W/m^3), held over the step.
    held : ndarray, shape (n,)
        The surface node a Dirichlet scene holds (K): it replaces the last coordinate as
        the step begins, if ``has_held`` (else that coordinate is the held value already).
    drives : bool
        Whether the last coordinate drives the others (a Dirichlet scene: row ``d``).
    coef : ndarray, shape (c, len(ROWS), M)
        Each class's rows :data:`ROWS`.
    coef_u : ndarray, shape (c, len(INPUTS))
        Each class's columns :data:`INPUTS`.
    bases : ndarray, shape (c, M, M)
        Each class's ``V`` (node temperatures ``T = V z``).
    out : ndarray, shape (4, n)
        Written: the mean surface heat flow over the step (W), the new surface, centre and
        mean temperature (K); where not ``ok``: 0 W and NaN.
    ok : ndarray of bool, shape (n,)
        Written: whether the particle stepped to finite nodes > 0 K and a finite heat
        flow; the others keep their state.

    """
    n, m = z.shape
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        j0 = block * BLOCK
        j1 = min(j0 + BLOCK, n)
        start = np.empty((j1 - j0, m))
        status = np.empty(j1 - j0, np.uint8)
        a = j0
        while a < j1:  # runs of one class
            c = labels[a]
            b = a + 1
            while b < j1 and labels[b] == c:
                b += 1
            _step_rows(
                z, a, b, coef[c], coef_u[c], u_s, q_source, held, has_held, drives,
                start[a - j0 :], out, status[a - j0 :],
            )  # fmt: skip
            a = b
        for j in range(j0, j1):  # the rest of the check, and failed particles' states
            verdict = status[j - j0]
            if verdict == UNPROVEN:
                verdict = VALID if _nodes_valid(bases[labels[j]], z[j]) else INVALID
            ok[j] = verdict == VALID
            if verdict == INVALID:
                for k in range(m):
                    z[j, k] = start[j - j0, k]
                out[0, j], out[1, j], out[2, j], out[3, j] = 0.0, np.nan, np.nan, np.nan


@lazy_jit("UniTuple(b1, 3)(f8[::1], f8[::1], f8[::1], f8[::1], b1[::1])")
def class_summary(key_radius, key_h, radius, h, inside):  # pragma: no cover - compiled
    """One pass over a batch's class columns: what :meth:`ExactIntegrator.modal_step` asks.

    Returns whether every row is ``inside`` the modal state, whether the rows inside are
    all in the class of their (``radius``, ``h``) (their keys ``key_radius``, ``key_h``),
    and whether ``radius`` and ``h`` are each one value (a single class); all (n,).
    """
    n = radius.shape[0]
    all_inside = True
    same = True
    uniform = True
    r0, h0 = radius[0], h[0]
    for j in range(n):  # (without branches: it vectorises)
        r, hj, held = radius[j], h[j], inside[j]
        uniform &= (r == r0) & (hj == h0)
        all_inside &= held
        same &= (not held) | ((key_radius[j] == r) & (key_h[j] == hj))
    return all_inside, same, uniform


def compile_kernels() -> float:
    """Compile every kernel (or load it from the cache) and run it once; seconds taken.

    For a fresh install (a Docker image's build, a CI job that fills ``NUMBA_CACHE_DIR``):
    after this, a first step compiles nothing.
    """
    start = time.perf_counter()
    m, n = 3, 2
    z = np.ones((n, m))
    labels = np.zeros(n, np.int64)
    ones = np.ones(n)
    coef = np.zeros((1, len(ROWS), m))
    bases = np.eye(m)[None].copy()
    ok = np.ones(n, bool)
    modal_step(z, labels, ones, ones, ones, False, False, coef, np.zeros((1, 6)), bases,
               np.empty((4, n)), ok)  # fmt: skip
    apply_basis(bases, labels, z, np.empty((n, m), order="F"), ok)
    class_summary(ones, ones, ones, ones, ok)
    return time.perf_counter() - start
