"""The exact heat step in the propagator's modal coordinates: the compiled kernels.

A particle's state is ``z`` with ``T = V z`` (``V`` the basis of its propagator class,
see :class:`~parscale.server.integrators.exact.ModalClasses`). One step of a class is
diagonal up to two low-rank terms::

    z'_k = c_k z_k + [(mu_k - c_k) z_k + a_k (r . z) + d_k z_h + g_k u_s + e_k q_source]

(``c_k`` 1 for slow modes, ``mu_k >= 1/2``: in increments, so that a mode that hardly
changes, such as an isolated particle's uniform one, does not drift by a rounding per
step; 0 for fast ones, whose new value is no difference of large terms),
(``r . z`` the energy correction of the node propagator, ``z_h`` the held surface node of
a Dirichlet scene, 0 otherwise), with the reply rows on the way: the mean surface heat flow
over the step ``w_q . z + (p, s) . (u_s, q_source)`` (W), the new mean temperature
``m . z'`` and the new surface and centre nodes ``V[M - 1] . z'`` and ``V[0] . z'`` (K), and
the validity check (every node finite and > 0 K: proven from ``m . z' -+ b . |z'|``, and
node by node where that bound cannot prove it). One pass over each particle's row; the loop
over particles runs on the threads numba is given (:mod:`parscale.server.threads`), each
particle computed alone, so the results do not depend on the thread count.

Compiled with numba, cached on disk (``NUMBA_CACHE_DIR``); ``NUMBA_DISABLE_JIT=1`` runs
this same source in Python (slowly) for debugging. The sums over modes may be reassociated
(vectorised) but not the special values: NaN and inf stay visible to the checks.
"""

from __future__ import annotations

import numba
import numpy as np

#: Rows of a class's coefficient block (shape (c, len(ROWS), M)).
ROWS = ("keep", "decay", "a", "d", "g_s", "g_q", "r", "w_q", "mean", "bound")
KEEP, DECAY, A, D, G_S, G_Q, R, W_Q, MEAN, BOUND = range(len(ROWS))
#: Floating-point freedoms the kernels take: sums may be reassociated and fused (so that
#: they vectorise over modes); no assumption about NaN, inf or signed zeros.
FASTMATH = {"reassoc", "contract"}

#: The bound proves the nodes positive only with this margin above its round-off.
MARGIN = 1e-12
#: ... and finite only below this (K).
HUGE = 1e300

#: The bound proves the nodes positive only with this margin above its round-off.
MARGIN = 1e-12
#: ... and finite only below this (K).
HUGE = 1e300

jit = numba.njit(cache=True, fastmath=FASTMATH, nogil=True)
parallel_jit = numba.njit(cache=True, fastmath=FASTMATH, nogil=True, parallel=True)


@jit
def node_value(basis: np.ndarray, i: int, z: np.ndarray) -> float:
    """Node ``i`` of the state ``z`` (M,) in ``basis`` (M, M): ``basis[i] . z`` (K)."""
    acc = 0.0
    for k in range(z.shape[0]):
        acc += basis[i, k] * z[k]
    return acc


@parallel_jit
def apply_basis(
    bases: np.ndarray, labels: np.ndarray, src: np.ndarray, dst: np.ndarray, keep: np.ndarray
) -> None:
    """``dst[j] = bases[labels[j]] @ src[j]`` for the rows ``j`` where ``keep[j]``.

    Node temperatures from modal states (``bases``: the classes' ``V``) or back
    (their ``V^-1``); ``src`` and ``dst`` (n, M) in any layout, ``labels`` (n,) int.
    """
    n, m = src.shape
    for j in numba.prange(n):
        if keep[j]:
            basis = bases[labels[j]]
            row = src[j]
            for i in range(m):
                dst[j, i] = node_value(basis, i, row)


@parallel_jit
def modal_step(
    z: np.ndarray,
    labels: np.ndarray,
    u_s: np.ndarray,
    q_source: np.ndarray,
    held: np.ndarray,
    has_held: bool,
    coef: np.ndarray,
    coef_u: np.ndarray,
    bases: np.ndarray,
    scratch: np.ndarray,
    q_mean: np.ndarray,
    T_surface: np.ndarray,
    T_centre: np.ndarray,
    T_mean: np.ndarray,
    ok: np.ndarray,
) -> None:
    """One exact step of every row of ``z`` (n, M), in place; reply rows and validity.

    Parameters
    ----------
    z : ndarray, shape (n, M)
        Modal states (C order), updated in place where the step is valid.
    labels : ndarray of int, shape (n,)
        Each row's class (index into ``coef``, ``coef_u`` and ``bases``).
    u_s, q_source : ndarray, shape (n,)
        Surface input (W) and volumetric source (W/m^3), held over the step.
    held : ndarray, shape (n,)
        The surface node a Dirichlet scene holds (K; read if ``has_held``).
    coef : ndarray, shape (c, len(ROWS), M)
        Each class's rows :data:`ROWS`.
    coef_u : ndarray, shape (c, 2)
        The mean surface heat flow per unit ``u_s`` (1) and ``q_source`` (m^3).
    bases : ndarray, shape (c, M, M)
        Each class's ``V`` (node temperatures ``T = V z``).
    scratch : ndarray, shape (threads, M)
        A row per thread of numba's pool for the new state before it is checked.
    q_mean, T_surface, T_centre, T_mean : ndarray, shape (n,)
        Written: mean surface heat flow over the step (W), new surface, centre and mean
        temperature (K); meaningful where ``ok``.
    ok : ndarray of bool, shape (n,)
        Written: whether the row stepped to finite nodes > 0 K and a finite heat flow;
        the other rows keep their state.

    """
    n, m = z.shape
    last = m - 1
    for j in numba.prange(n):
        c = labels[j]
        cf = coef[c]
        row = z[j]
        zh = held[j] if has_held else row[last]
        us, qs = u_s[j], q_source[j]
        # the start state's energy correction and mean heat flow (the held node replaced)
        corr = cf[R, last] * zh
        flow = coef_u[c, 0] * us + coef_u[c, 1] * qs + cf[W_Q, last] * zh
        for k in range(last):
            corr += cf[R, k] * row[k]
            flow += cf[W_Q, k] * row[k]
        new = scratch[numba.get_thread_id()]
        mean = 0.0
        spread = 0.0
        for k in range(last):
            v = cf[KEEP, k] * row[k] + (
                cf[DECAY, k] * row[k]
                + cf[A, k] * corr
                + cf[D, k] * zh
                + cf[G_S, k] * us
                + cf[G_Q, k] * qs
            )
            new[k] = v
            mean += cf[MEAN, k] * v
            spread += cf[BOUND, k] * abs(v)
        v = cf[KEEP, last] * zh + (
            cf[DECAY, last] * zh + cf[A, last] * corr + cf[G_S, last] * us + cf[G_Q, last] * qs
        )
        new[last] = v
        mean += cf[MEAN, last] * v
        spread += cf[BOUND, last] * abs(v)
        basis = bases[c]
        surface = node_value(basis, last, new)
        centre = node_value(basis, 0, new)
        valid = np.isfinite(flow) and surface > 0.0 and centre > 0.0
        if valid and not (mean - spread > MARGIN * (mean + spread) and mean + spread < HUGE):
            for i in range(1, last):  # the bound proves nothing: every node
                t = node_value(basis, i, new)
                if not (t > 0.0 and t < np.inf):
                    valid = False
                    break
            valid = valid and surface < np.inf and centre < np.inf
        ok[j] = valid
        if valid:
            for k in range(m):
                row[k] = new[k]
            q_mean[j] = flow
            T_surface[j] = surface
            T_centre[j] = centre
            T_mean[j] = mean
        else:
            q_mean[j] = 0.0
            T_surface[j] = np.nan
            T_centre[j] = np.nan
            T_mean[j] = np.nan
