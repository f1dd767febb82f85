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
whose new value is no difference of large terms). The reply rows are each a row on the
start state and inputs, summed in one pass over the start state: the mean surface heat
flow over the step (W), the new surface and centre nodes (K), the new mean temperature
``m . z'`` (K; the step's rows folded into one, :data:`W_MEAN`); and the validity check:
every node finite and > 0 K, proven from ``m . z' - s`` with ``s`` a bound of
``max_i |T'_i - m . z'|`` from the start state (:data:`W_SPREAD`, ``|z'_k|`` bounded by
its terms' magnitudes) and, where that bound cannot prove it, node by node. The new
state is then written in a second pass over the tile, which is in cache by then; only
the particles the bound does not prove keep a copy of their start state.

The particles are columns of a mode-major state ``zT`` (M, capacity): a mode's values of
consecutive particles are contiguous. Particles of one class in a row of the batch share
their coefficient rows and go through the compiled loop :data:`LANES` at a time, side by
side, every loop over the lanes innermost (SIMD; a coefficient is read once per mode for
all lanes); the loop over blocks of :data:`BLOCK` particles runs on numba's threads
(:mod:`parscale.server.threads`); the node-by-node check, rarely needed, runs after each
tile's loops, so that they stay free of it. Each lane takes the same operations in the
same order (the sums over modes run mode by mode; sums and products may be fused,
``contract``, and nothing reordered), so a particle's results do not depend on its lane,
its neighbours, the batch or the thread count. Every index in the lane loops is unsigned
(a signed one carries a negative-index branch that keeps LLVM from vectorising the loops
around it).

Compiled with numba when first called (each kernel for one signature; :func:`compile_kernels`
does it ahead), cached on disk (``NUMBA_CACHE_DIR``; a warm cache loads in about a second);
``NUMBA_DISABLE_JIT=1`` runs this same source in Python (slowly) for debugging. The sums
over a row's modes in :func:`apply_basis` may be reordered and fused (``reassoc``,
``contract``, ``nsz``: so that they vectorise); NaN and inf are kept everywhere (no
``nnan``, ``ninf``), so the checks see them.
"""

from __future__ import annotations

import functools
import time

import numba
import numpy as np
from parscale.server.passes import chunk_rows, chunks, compile_parallel, light, light_jit
from parscale.server.threads import run_parallel

#: Rows of a class's coefficient block (shape (c, len(ROWS), M)): the step, then the
#: mean surface heat flow, new surface, centre and mean node per unit of each start mode,
#: and the spread bound's weight of each start mode's magnitude.
ROWS = (
    "keep", "decay", "a", "d", "g_s", "g_q", "r", "w_q", "w_surface", "w_centre", "w_mean",
    "w_spread",
)  # fmt: skip
KEEP, DECAY, A, D, G_S, G_Q, R, W_Q, W_SURFACE, W_CENTRE, W_MEAN, W_SPREAD = range(len(ROWS))
#: Columns of a class's input block (shape (c, len(INPUTS))): the mean surface heat flow,
#: the new surface, centre and mean node per unit ``u_s`` and ``q_source``, the spread
#: bound's weights of ``|u_s|``, ``|q_source|`` and of the energy correction's magnitude.
INPUTS = (
    "q_s", "q_q", "surface_s", "surface_q", "centre_s", "centre_q", "mean_s", "mean_q",
    "spread_s", "spread_q", "spread_corr",
)  # fmt: skip
#: Particles per block of the parallel loop.
BLOCK = 256
#: Particles of one class side by side in the compiled loop (its innermost, SIMD loop).
LANES = 64
#: Calls of fewer particles than this run on one thread (see :func:`parallel_jit`).
PARALLEL_MIN = 4096
#: The bound proves the nodes positive only with this margin above its round-off.
MARGIN = 1e-12
#: ... and finite only below this (K).
HUGE = 1e300
#: What the compiled sums may do (see the module doc).
FASTMATH = {"reassoc", "contract", "nsz"}

#: What the step's compiled loops may do: fuse, never reorder (see the module doc).
LANE_FASTMATH = {"contract"}

jit = numba.njit(cache=True, fastmath=FASTMATH, nogil=True)
lane_jit = numba.njit(cache=True, fastmath=LANE_FASTMATH, nogil=True, boundscheck=False)
#: ... and the step's pieces, compiled into it (a call per mode and tile costs more than
#: the loop it makes).
lane_piece = numba.njit(
    cache=True, fastmath=LANE_FASTMATH, nogil=True, boundscheck=False, inline="always"
)


def parallel_jit(signature: str, size: int, fastmath=FASTMATH):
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
                    numba.njit(signature, cache=True, fastmath=fastmath, nogil=True, parallel=True)(
                        func
                    )
                )
            return run_parallel(compiled[0], args[size].shape[0], PARALLEL_MIN, *args)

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


#: Validity of a new state, as the hot loop decides it (:func:`_step_lanes`).
INVALID, VALID, UNPROVEN = 0, 1, 2
#: Rows (each :data:`LANES` wide) of a tile's scalars: the energy correction, the mean
#: surface heat flow, the new surface, centre and mean node, the bound's spread, the
#: surface input, the source, the held surface coordinate and (a held surface) the
#: last coordinate's start value.
CORR, FLOW, SURFACE, CENTRE, NEW_MEAN, SPREAD, U_S, Q_SOURCE, Z_HELD, Z_START = range(10)
N_SCALARS = 10


@lane_piece
def _lane(row, lane):  # pragma: no cover - compiled
    """Where ``lane`` of the scalar row ``row`` is in a tile's scalars.

    Unsigned, and a compile-time distance between rows: the compiler proves the rows
    apart and vectorises the loops over the lanes.
    """
    return np.uint64(row * LANES) + lane


@lane_jit
def _column_valid(basis, zT, col):  # pragma: no cover - compiled
    """Whether every node of the modal state ``zT[:, col]`` is finite and > 0 K."""
    z = zT[:, col]
    for i in range(z.shape[0]):
        node = node_value(basis, i, z)
        if not (node > 0.0 and node < np.inf):
            return False
    return True


@lane_piece
def _start_rows(zT, c, n, k, cf, s):  # pragma: no cover - compiled
    """Mode ``k`` of the start state into the start rows' sums (and the spread's)."""
    row = zT[k]
    r, wq, ws, wc = cf[R, k], cf[W_Q, k], cf[W_SURFACE, k], cf[W_CENTRE, k]
    wm, wb = cf[W_MEAN, k], cf[W_SPREAD, k]
    for lane in range(n):
        x = row[c + lane]
        s[_lane(CORR, lane)] += r * x
        s[_lane(FLOW, lane)] += wq * x
        s[_lane(SURFACE, lane)] += ws * x
        s[_lane(CENTRE, lane)] += wc * x
        s[_lane(NEW_MEAN, lane)] += wm * x
        s[_lane(SPREAD, lane)] += wb * abs(x)


@lane_piece
def _start_rows4(zT, c, n, k, cf, s):  # pragma: no cover - compiled
    """:func:`_start_rows` of modes ``k .. k + 3`` in one pass over the lanes.

    (Each sum is read and written once per four modes: the pass is bound by those
    accesses more than by the arithmetic.)
    """
    one = np.uint64(1)
    k1, k2, k3 = k + one, k + np.uint64(2), k + np.uint64(3)
    x0s, x1s, x2s, x3s = zT[k], zT[k1], zT[k2], zT[k3]
    cr, cq, cs, cc, cm, cb = cf[R], cf[W_Q], cf[W_SURFACE], cf[W_CENTRE], cf[W_MEAN], cf[W_SPREAD]
    a0, a1, a2, a3 = cr[k], cr[k1], cr[k2], cr[k3]
    b0, b1, b2, b3 = cq[k], cq[k1], cq[k2], cq[k3]
    e0, e1, e2, e3 = cs[k], cs[k1], cs[k2], cs[k3]
    f0, f1, f2, f3 = cc[k], cc[k1], cc[k2], cc[k3]
    g0, g1, g2, g3 = cm[k], cm[k1], cm[k2], cm[k3]
    h0, h1, h2, h3 = cb[k], cb[k1], cb[k2], cb[k3]
    for lane in range(n):
        x0, x1, x2, x3 = x0s[c + lane], x1s[c + lane], x2s[c + lane], x3s[c + lane]
        s[_lane(CORR, lane)] += ((a0 * x0 + a1 * x1) + a2 * x2) + a3 * x3
        s[_lane(FLOW, lane)] += ((b0 * x0 + b1 * x1) + b2 * x2) + b3 * x3
        s[_lane(SURFACE, lane)] += ((e0 * x0 + e1 * x1) + e2 * x2) + e3 * x3
        s[_lane(CENTRE, lane)] += ((f0 * x0 + f1 * x1) + f2 * x2) + f3 * x3
        s[_lane(NEW_MEAN, lane)] += ((g0 * x0 + g1 * x1) + g2 * x2) + g3 * x3
        s[_lane(SPREAD, lane)] += ((h0 * abs(x0) + h1 * abs(x1)) + h2 * abs(x2)) + h3 * abs(x3)


@lane_piece
def _new_rows(zT, c, n, k, cf, drives, has_source, s):  # pragma: no cover - compiled
    """Mode ``k`` of the new state, written over the start state."""
    row = zT[k]
    keep, decay, a, gs = cf[KEEP, k], cf[DECAY, k], cf[A, k], cf[G_S, k]
    if drives or has_source:
        d = cf[D, k] if drives else 0.0
        gq = cf[G_Q, k] if has_source else 0.0
        for lane in range(n):
            x = row[c + lane]
            row[c + lane] = keep * x + (
                decay * x
                + a * s[_lane(CORR, lane)]
                + gs * s[_lane(U_S, lane)]
                + d * s[_lane(Z_HELD, lane)]
                + gq * s[_lane(Q_SOURCE, lane)]
            )
    else:  # (no held node, no source: the common scene)
        for lane in range(n):
            x = row[c + lane]
            change = decay * x + a * s[_lane(CORR, lane)]
            row[c + lane] = keep * x + (change + gs * s[_lane(U_S, lane)])


@lane_jit
def _step_lanes(  # noqa: PLR0913 - the kernel's operands  # pragma: no cover - compiled
    zT, col, lanes, j, cf, cu, u_s, q_source, held, has_held, drives, has_source,
    radius, capacity, saved, s, out, status,
):  # fmt: skip
    """:func:`modal_step` of ``lanes`` particles side by side, all of one class.

    The particles are columns ``col .. col + lanes - 1`` of ``zT`` and entries ``j ..``
    of the inputs and outputs; their validity goes to ``status`` (:data:`VALID`,
    :data:`INVALID` or :data:`UNPROVEN`: the bound proves nothing, checked node by node
    after the tile), the start states of those not :data:`VALID` to ``saved``
    (M, :data:`LANES`, flat; with a held surface its start value in ``s``). Every loop
    over the lanes is innermost: each lane takes the same operations in the same order,
    whichever lane or tile its particle is in. Returns how many are not :data:`VALID`.
    """
    m = np.uint64(zT.shape[0])
    one = np.uint64(1)
    c = np.uint64(col)
    ju = np.uint64(j)
    n = np.uint64(lanes)
    c0, c1, c2, c3, c4, c5 = cu[0], cu[1], cu[2], cu[3], cu[4], cu[5]
    c6, c7, c8, c9, spread_corr = cu[6], cu[7], cu[8], cu[9], cu[10]
    for lane in range(n):
        us, qs = u_s[ju + lane], q_source[ju + lane]
        s[_lane(U_S, lane)] = us
        s[_lane(Q_SOURCE, lane)] = qs
        s[_lane(CORR, lane)] = 0.0
        s[_lane(FLOW, lane)] = c0 * us + c1 * qs
        s[_lane(SURFACE, lane)] = c2 * us + c3 * qs
        s[_lane(CENTRE, lane)] = c4 * us + c5 * qs
        s[_lane(NEW_MEAN, lane)] = c6 * us + c7 * qs
        s[_lane(SPREAD, lane)] = c8 * abs(us) + c9 * abs(qs)
    last = zT[m - one]
    if has_held:  # (Dirichlet) the surface node jumps to the held value: z_h
        for lane in range(n):
            s[_lane(Z_START, lane)] = last[c + lane]
            last[c + lane] = held[ju + lane]
    k = np.uint64(0)
    four = np.uint64(4)
    while k + four <= m:  # what the start state gives: 4 modes a pass
        _start_rows4(zT, c, n, k, cf, s)
        k += four
    while k < m:
        _start_rows(zT, c, n, k, cf, s)
        k += one
    not_valid = 0
    flows, surfaces, centres, means, energies = out[0], out[1], out[2], out[3], out[4]
    for lane in range(n):
        s[_lane(Z_HELD, lane)] = last[c + lane]
        i = ju + lane
        flow, surface = s[_lane(FLOW, lane)], s[_lane(SURFACE, lane)]
        centre, mean = s[_lane(CENTRE, lane)], s[_lane(NEW_MEAN, lane)]
        spread = s[_lane(SPREAD, lane)] + spread_corr * abs(s[_lane(CORR, lane)])
        flows[i], surfaces[i], centres[i], means[i] = flow, surface, centre, mean
        r = radius[i]
        energies[i] = r * r * r * capacity * mean  # (cube(R) C mean: the order of numpy's)
        finite = (abs(flow) < np.inf) & (surface > 0.0) & (centre > 0.0)
        finite &= (surface < np.inf) & (centre < np.inf)
        # the bound proves every node finite and > 0 K
        proven = (mean - spread > MARGIN * (mean + spread)) & (mean + spread < HUGE)
        verdict = np.uint8(finite) * (np.uint8(UNPROVEN) - np.uint8(proven))  # (no branches)
        status[lane] = verdict
        not_valid += verdict != np.uint8(VALID)
    if not_valid:  # (rare) the start states of the particles the step may not keep
        stride = np.uint64(LANES)
        for lane in range(n):
            if status[lane] != VALID:
                for k in range(m):
                    saved[k * stride + lane] = zT[k, c + lane]
    for k in range(m):  # the step
        _new_rows(zT, c, n, k, cf, drives, has_source, s)
    return not_valid


@parallel_jit(
    "void(f8[:, ::1], i8, i8[::1], f8[::1], f8[::1], f8[::1], b1, b1, b1, f8[::1], f8,"
    " f8[:, :, ::1], f8[:, ::1], f8[:, :, ::1], f8[:, ::1], b1[::1])",
    size=2,
    fastmath=LANE_FASTMATH,
)
def modal_step(
    zT: np.ndarray,
    start: int,
    labels: np.ndarray,
    u_s: np.ndarray,
    q_source: np.ndarray,
    held: np.ndarray,
    has_held: bool,
    drives: bool,
    has_source: bool,
    radius: np.ndarray,
    capacity: float,
    coef: np.ndarray,
    coef_u: np.ndarray,
    bases: np.ndarray,
    out: np.ndarray,
    ok: np.ndarray,
) -> None:
    """One exact step of ``n`` particles' modal states, in place; reply rows and validity.

    Parameters
    ----------
    zT : ndarray, shape (M, capacity)
        Modal states, mode-major (C order: a mode's values of consecutive particles are
        contiguous); the particles are columns ``start .. start + n - 1``, updated in
        place where the step is valid.
    start : int
        The first particle's column.
    labels : ndarray of int, shape (n,)
        Each particle's class (index into ``coef``, ``coef_u`` and ``bases``).
    u_s, q_source : ndarray, shape (n,)
        Surface input (W) and volumetric source (W/m^3), held over the step.
    held : ndarray, shape (n,)
        The surface node a Dirichlet scene holds (K): it replaces the last coordinate as
        the step begins, if ``has_held`` (else that coordinate is the held value already).
    drives : bool
        Whether the last coordinate drives the others (a Dirichlet scene: row ``d``).
    has_source : bool
        Whether any ``q_source`` is nonzero (else its terms are left out).
    radius : ndarray, shape (n,)
        Particle radii (m), for the energy.
    capacity : float
        The heat capacity per unit ``R^3`` (J/(K m^3)) of a particle whose rho c is the
        same at every node: its energy is ``R^3 capacity T_mean`` (NaN: none).
    coef : ndarray, shape (c, len(ROWS), M)
        Each class's rows :data:`ROWS`.
    coef_u : ndarray, shape (c, len(INPUTS))
        Each class's columns :data:`INPUTS`.
    bases : ndarray, shape (c, M, M)
        Each class's ``V`` (node temperatures ``T = V z``).
    out : ndarray, shape (5, n)
        Written: the mean surface heat flow over the step (W), the new surface, centre and
        mean temperature (K) and the energy (J); where not ``ok``: 0 W and NaN.
    ok : ndarray of bool, shape (n,)
        Written: whether the particle stepped to finite nodes > 0 K and a finite heat
        flow; the others keep their state.

    """
    m = zT.shape[0]
    n = labels.shape[0]
    width, one = np.uint64(LANES), np.uint64(1)
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        j0 = np.uint64(block) * np.uint64(BLOCK)  # (unsigned: see the module doc)
        j1 = min(j0 + np.uint64(BLOCK), np.uint64(n))
        saved = np.empty(m * LANES)  # (one tile's, reused)
        s = np.empty(N_SCALARS * LANES)
        status = np.empty(LANES, np.uint8)
        a = j0
        while a < j1:  # runs of one class, LANES at a time
            c = labels[a]
            b = min(a + width, j1)
            for x in range(a + one, b):
                if labels[x] != c:
                    b = x
                    break
            not_valid = _step_lanes(
                zT, start + a, b - a, a, coef[c], coef_u[c], u_s, q_source, held,
                has_held, drives, has_source, radius, capacity, saved, s, out, status,
            )  # fmt: skip
            for j in range(a, b):
                ok[j] = True
            if not_valid:  # the rest of the check, and failed particles' states
                for lane in range(b - a):
                    j = a + lane
                    verdict = status[lane]
                    if verdict == UNPROVEN:
                        verdict = VALID if _column_valid(bases[c], zT, start + j) else INVALID
                    ok[j] = verdict == VALID
                    if verdict == INVALID:
                        for k in range(m):
                            zT[k, start + j] = saved[k * LANES + lane]
                        if has_held:
                            zT[m - 1, start + j] = s[Z_START * LANES + lane]
                        out[0, j], out[1, j], out[2, j] = 0.0, np.nan, np.nan
                        out[3, j], out[4, j] = np.nan, np.nan
            a = b


@light_jit
def _class_counts(key_radius, key_h, radius, h, inside):  # pragma: no cover - compiled
    """Rows outside the modal state, rows inside off their class, rows off row 0's key."""
    rows = radius.shape[0]
    r0, h0 = radius[0], h[0]
    outside = 0
    off_class = 0
    off_first = 0
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        out_part, class_part, first_part = 0, 0, 0
        for j in range(a, b):  # (without branches: it vectorises)
            r, hj, held = radius[j], h[j], inside[j]
            first_part += 1 if (r != r0) | (hj != h0) else 0
            out_part += 0 if held else 1
            class_part += 1 if held & ((key_radius[j] != r) | (key_h[j] != hj)) else 0
        outside += out_part
        off_class += class_part
        off_first += first_part
    return outside, off_class, off_first


def class_summary(key_radius, key_h, radius, h, inside) -> tuple[bool, bool, bool]:
    """One pass over a batch's class columns: what :meth:`ExactIntegrator.modal_step` asks.

    Returns whether every row is ``inside`` the modal state, whether the rows inside are
    all in the class of their (``radius``, ``h``) (their keys ``key_radius``, ``key_h``),
    and whether ``radius`` and ``h`` are each one value (a single class); all (n,).
    """
    outside, off_class, off_first = light(
        _class_counts, radius.shape[0], key_radius, key_h, radius, h, inside
    )
    return outside == 0, off_class == 0, off_first == 0


def compile_kernels() -> float:
    """Compile every kernel (or load it from the cache) and run it once; seconds taken.

    For a fresh install (a Docker image's build, a CI job that fills ``NUMBA_CACHE_DIR``):
    after this, a first step compiles nothing.
    """
    start = time.perf_counter()
    m, n = 3, 2
    z = np.ones((n, m), order="F")
    labels = np.zeros(n, np.int64)
    ones = np.ones(n)
    coef = np.zeros((1, len(ROWS), m))
    bases = np.eye(m)[None].copy()
    ok = np.ones(n, bool)
    modal_step(z.T, 0, labels, ones, ones, ones, False, False, False, ones, 1.0, coef,
               np.zeros((1, len(INPUTS))), bases, np.empty((5, n)), ok)  # fmt: skip
    apply_basis(bases, labels, z, np.empty((n, m), order="F"), ok)
    class_summary(ones, ones, ones, ones, ok)
    compile_parallel()
    return time.perf_counter() - start
