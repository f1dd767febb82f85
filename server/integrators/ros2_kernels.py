"""The compiled ROS2 coupling step of the finite-volume heat model, one particle at a time.

:func:`ros2_step` advances every particle of a batch over one coupling step with the
method of :mod:`~parscale.server.integrators.ros2` (its docstring has the scheme, the
energy quadrature, the stage temperature, the predicted first step and the step
control): for each particle its tridiagonal Jacobian, the Thomas factorisation of ``W``,
both stages, the enthalpy inversion, the error test and the next step size, in one loop
over the particles. The loop runs in blocks of :data:`BLOCK` particles on numba's threads
(:mod:`parscale.server.threads`); each particle is computed alone by the same
instructions, so the results do not depend on the thread count or on the other
particles.

The property laws and the flux surface law are the models' own
(:mod:`~parscale.server.models.material`, :mod:`~parscale.server.models.heat`), compiled
into this loop (``register_jitable``). The model in this layout, per particle (nodes
``i``, faces ``i`` between nodes ``i`` and ``i + 1``, ``F_i = (lambda_i + lambda_{i+1})
(T_{i+1} - T_i)``, or ``T_{i+1} - T_i`` with a constant conductivity, whose ``2 lambda``
is folded into ``alpha`` and ``beta``)::

    dy_i/dt = (alpha_i F_i - beta_{i-1} F_{i-1}) / R^2 + source + [i = M-1] cs Q_in

as :class:`~parscale.server.models.heat_nodemajor.NodeMajorHeat` (which the tests use as
the model's reference form). State: ``T``, or ``y = rho H(T)`` with a heat-capacity law.

Compiled when first called (or by :func:`compile_kernels`), cached on disk
(``NUMBA_CACHE_DIR``); ``NUMBA_DISABLE_JIT=1`` runs this same source in Python (slowly).
The sums may be reordered and fused (``reassoc``, ``contract``, ``nsz``); NaN and inf are
kept, so the validity tests see them.
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
from parscale.server.models.heat import flux_surface_flow, flux_surface_slope
from parscale.server.models.material import (
    poly_slope,
    poly_value,
    table_integral,
    table_slope,
    table_value,
)

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)
#: Step-size change limits per step, the safety factor, and 1 / (estimate's order + 1).
GROW, SHRINK, SAFETY, EXPONENT = 5.0, 0.2, 0.9, 0.5
#: The error estimate's factor for affine f (the first stage predicts the step's error).
PREDICT_FACTOR = (1.0 - 2.0 * GAMMA) / (2.0 * GAMMA)
#: The first step of a late particle is at least dt / MAX_SPLIT.
MAX_SPLIT = 100.0
#: Below this, the prediction without the solve (W^-1 damps: larger as a rule) is taken.
PROXY_LIMIT = 0.5
#: A particle fails when its step falls below this fraction of the coupling step.
MIN_STEP_FRACTION = 1e-10
#: Newton on ``rho H(T) = y`` stops when its remaining error is below this relative size.
NEWTON_TOLERANCE = 1e-14
#: Particles per block of the parallel loop (one block's scratch is allocated once).
BLOCK = 64
#: Calls of fewer particles than this run on the calling thread alone.
PARALLEL_MIN = 512
#: Kinds of a property law in the kernel's arguments.
NO_LAW, POLYNOMIAL, TABLE = 0, 1, 2
#: Columns of ``stats`` (n, 5): steps, rejected steps, first steps shortened by the
#: prediction, right-hand sides and Jacobians evaluated.
STATS = ("steps", "rejected", "predicted", "rhs", "jac")
#: Columns of ``fail`` (n, 3) for a failed particle: time reached (s), last step size (s),
#: steps taken.
FAIL = ("t", "h", "steps")
#: Rows of a particle's scratch (each M long).
(R_LAM, R_DLAM, R_D1, R_NE, R_DT, R_S, R_F, R_WD, R_WL, R_WU, R_INV, R_MULT, R_HF, R_U1, R_U2, R_T2,
 R_TN, R_IW, R_Y, R_P, R_Q1, R_Q2) = range(22)  # fmt: skip
N_ROWS = 22
#: What the compiled arithmetic may do.
FASTMATH = {"reassoc", "contract", "nsz"}

jit = numba.njit(cache=True, fastmath=FASTMATH, error_model="numpy", nogil=True)
#: The same, inlined into the caller in numba's IR (a call that passes arrays costs
#: their reference counts: atomic operations in the innermost loops).
inline = numba.njit(cache=True, fastmath=FASTMATH, error_model="numpy", nogil=True, inline="always")


# -- the laws -----------------------------------------------------------------------------------
@jit
def law_rows(kind, c, Tp, v, X, r, w, value_row, slope_row):  # pragma: no cover - compiled
    """A property law (a polynomial ``c`` or a table ``(Tp, v)``) at ``X[r]``, into ``w``.

    The values go into the row ``value_row``, the slopes into ``slope_row`` (if >= 0).
    One branch per kind around the loop over the nodes (a branch inside it costs more
    than the law).
    """
    m = X.shape[1]
    if kind == POLYNOMIAL:
        for i in range(m):
            w[value_row, i] = poly_value(c, X[r, i])
        if slope_row >= 0:
            for i in range(m):
                w[slope_row, i] = poly_slope(c, X[r, i])
    else:
        for i in range(m):
            w[value_row, i] = table_value(Tp, v, X[r, i])
        if slope_row >= 0:
            for i in range(m):
                w[slope_row, i] = table_slope(Tp, v, X[r, i])


# -- the model, one particle ----------------------------------------------------------------------
# The particle's vectors are rows of one scratch ``w`` (and its temperatures a row ``r`` of
# ``X``), indexed in place: views would cost a reference count each.
@jit
def _flows(X, r, w, lam_kind, lam_c, lam_Tp, lam_v, slopes):  # pragma: no cover - compiled
    """``F`` into ``w[R_F]`` at the temperatures ``X[r]``.

    Also ``dT``, ``S``, ``lambda`` and, with ``slopes``, its slope.
    """
    m = X.shape[1]
    if lam_kind != NO_LAW:
        law_rows(lam_kind, lam_c, lam_Tp, lam_v, X, r, w, R_LAM, R_DLAM if slopes else -1)
    for i in range(m - 1):
        d = X[r, i + 1] - X[r, i]
        w[R_DT, i] = d
        if lam_kind != NO_LAW:
            s = w[R_LAM, i] + w[R_LAM, i + 1]
            w[R_S, i] = s
            w[R_F, i] = s * d
        else:
            w[R_F, i] = d


@jit
def _h_rhs(  # pragma: no cover - compiled
    X, r, w, o, h, hs, src, cs, qc, hA, rad, qs, alpha, beta, lam2, dirichlet
):
    """``h f`` into ``w[o]`` from the flows ``w[R_F]`` of ``X[r]``; returns the surface flow."""
    m = X.shape[1]
    for i in range(m):
        acc = 0.0
        if i < m - 1:
            acc += alpha[i] * w[R_F, i]
        if i > 0:
            acc -= beta[i - 1] * w[R_F, i - 1]
        w[o, i] = acc * hs
    if src != 0.0:
        add = h * src
        for i in range(m - 1 if dirichlet else m):
            w[o, i] += add
    if dirichlet:
        return qs * lam2 * w[R_F, m - 2] + qc
    q = flux_surface_flow(qc, hA, rad, X[r, m - 1])
    w[o, m - 1] += h * cs * q
    return q


@jit
def _thomas_factor(w):  # pragma: no cover - compiled
    """Inverse pivots and multipliers of the tridiagonal ``W`` in ``w`` (no pivoting)."""
    m = w.shape[1]
    w[R_INV, 0] = 1.0 / w[R_WD, 0]
    for i in range(1, m):
        mi = w[R_WL, i - 1] * w[R_INV, i - 1]
        w[R_MULT, i - 1] = mi
        w[R_INV, i] = 1.0 / (w[R_WD, i] - mi * w[R_WU, i - 1])


@jit
def _thomas_solve(w, x):  # pragma: no cover - compiled
    """Solve ``W u = b`` in place in the row ``x`` of ``w`` (which holds ``b``)."""
    m = w.shape[1]
    for i in range(1, m):
        w[x, i] -= w[R_MULT, i - 1] * w[x, i - 1]
    w[x, m - 1] *= w[R_INV, m - 1]
    for i in range(m - 2, -1, -1):
        w[x, i] = (w[x, i] - w[R_WU, i] * w[x, i + 1]) * w[R_INV, i]


@jit
def _rms(w, x):  # pragma: no cover - compiled
    """RMS over the nodes of the row ``x`` of ``w`` times the weights ``w[R_IW]``."""
    acc = 0.0
    m = w.shape[1]
    for i in range(m):
        e = w[x, i] * w[R_IW, i]
        acc += e * e
    return math.sqrt(acc / m)


@jit
def _stage1(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    X, r, w, h, inv_r2, src, cs, qc, hA, rad, qs, alpha, beta, lam2, dirichlet,
    lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp, cp_v, rtol, atol,
):  # fmt: skip
    """Laws, weights, ``h f`` (``w[R_HF]``), ``W`` factorised, ``U_1`` (``w[R_U1]``) at ``X[r]``.

    Returns the surface flow at ``X[r]`` (W) and ``dQ/dy`` at the surface node (or, with a
    held surface, the node below it).
    """
    m = X.shape[1]
    if cp_kind != NO_LAW:  # dT/dy = 1 / (rho c_p), ne = (rho c_p' / 2) (dT/dy)^2
        law_rows(cp_kind, cp_c, cp_Tp, cp_v, X, r, w, R_Q1, R_Q2)
        for i in range(m):  # q_1 = rho c_p, q_2 = rho c_p' / 2 (Taylor coefficients)
            inv_c = 1.0 / w[R_Q1, i]
            q2 = 0.5 * w[R_Q2, i]
            w[R_Q2, i] = q2
            w[R_D1, i] = inv_c
            w[R_NE, i] = q2 * inv_c * inv_c
    else:
        for i in range(m):
            w[R_D1, i] = 1.0
    for i in range(m):
        w[R_IW, i] = w[R_D1, i] / (rtol * X[r, i] + atol)  # T > 0: |T| = T
    _flows(X, r, w, lam_kind, lam_c, lam_Tp, lam_v, True)
    hs = h * inv_r2
    q1 = _h_rhs(X, r, w, R_HF, h, hs, src, cs, qc, hA, rad, qs, alpha, beta, lam2, dirichlet)
    # W = I - gamma h J: [I +] (R^2 J) diag(-gamma h / R^2 dT/dy)
    a_last = -1.0
    for i in range(m):
        w[R_WD, i] = 0.0
    for i in range(m - 1):
        if lam_kind != NO_LAW:
            a = w[R_DLAM, i] * w[R_DT, i] - w[R_S, i]  # dF_i/dT_i
            b = w[R_DLAM, i + 1] * w[R_DT, i] + w[R_S, i]  # dF_i/dT_{i+1}
        else:
            a = -1.0
            b = 1.0
        w[R_WD, i] += alpha[i] * a
        w[R_WD, i + 1] -= beta[i] * b
        w[R_WU, i] = alpha[i] * b
        w[R_WL, i] = -beta[i] * a
        a_last = a
    if dirichlet:
        grad = qs * lam2 * a_last
        node = m - 2
    else:
        grad = flux_surface_slope(hA, rad, X[r, m - 1])
        node = m - 1
        w[R_WD, m - 1] += cs * grad / inv_r2
    scale = -GAMMA * hs
    for i in range(m):
        w[R_WD, i] = 1.0 + w[R_WD, i] * (scale * w[R_D1, i])
    for i in range(m - 1):
        w[R_WU, i] *= scale * w[R_D1, i + 1]
        w[R_WL, i] *= scale * w[R_D1, i]
    grad *= w[R_D1, node]  # dQ/dy
    _thomas_factor(w)
    for i in range(m):
        w[R_U1, i] = w[R_HF, i]
    _thomas_solve(w, R_U1)
    return q1, grad


@jit
def _inverse(  # pragma: no cover - compiled
    X, r, w, cp_kind, cp_taylor, cp_Tp, cp_v, cp_pts, cp_bound, tq
):
    """New temperatures into ``w[R_TN]`` from ``rho H(T_new) = rho H(X[r]) + w[R_U1]``.

    Returns whether every node converged. Polynomial ``c_p``: ``rho H(T + d) - rho H(T) =
    sum_k q_k d^k`` exactly (``q_1``, ``q_2`` from the first stage, the higher ones the
    rows of ``cp_taylor`` at ``T``), ``d`` from the inverse's second-order expansion,
    chord steps until the remaining error is below ``NEWTON_TOLERANCE T``. A table:
    Newton on ``rho H(T_new) = y + dy`` (``w[R_Y]`` the state) until ``10 bound step^2``
    is.
    """
    m = X.shape[1]
    k_max = cp_taylor.shape[0]
    if cp_kind == POLYNOMIAL:
        for i in range(m):
            Ti = X[r, i]
            u = w[R_U1, i]
            d1 = w[R_D1, i]
            d = u * d1 * (1.0 - w[R_NE, i] * u)
            tq[0] = w[R_Q1, i]
            if k_max > 1:
                tq[1] = w[R_Q2, i]
            for k in range(2, k_max):
                tq[k] = poly_value(cp_taylor[k], Ti)
            converged = False
            for _ in range(30):
                rate = 0.0
                ad = abs(d)
                power = 1.0
                for k in range(1, k_max):
                    power *= ad
                    rate += (k + 1) * abs(tq[k]) * power
                rate *= d1
                if not rate < 0.5:
                    break
                acc = tq[k_max - 1]
                for k in range(k_max - 2, -1, -1):
                    acc = acc * d + tq[k]
                step = (acc * d - u) * d1
                d -= step
                if abs(step) * rate <= (1.0 - rate) * NEWTON_TOLERANCE * Ti:
                    converged = True
                    break
            if not converged:
                return False
            w[R_TN, i] = Ti + d
        return True
    for i in range(m):
        Ti = X[r, i]
        u = w[R_U1, i]
        target = w[R_Y, i] + u
        x = Ti + u * w[R_D1, i] * (1.0 - w[R_NE, i] * u)
        converged = False
        for _ in range(30):
            step = (table_integral(cp_Tp, cp_v, cp_pts, x) - target) / table_value(cp_Tp, cp_v, x)
            x -= step
            if 10.0 * cp_bound * step * step <= NEWTON_TOLERANCE * abs(x):
                converged = True
                break
        if not converged:
            return False
        w[R_TN, i] = x
    return True


@jit
def _attempt(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    X, r, w, taylor, h, first, predict_limit, inv_r2, src, cs, qc, hA, rad, qs, alpha, beta,
    lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp, cp_v, cp_pts,
    cp_bound, cp_taylor, rtol, atol,
):  # fmt: skip
    """One ROS2 step of ``h`` from ``X[r]`` (the first of a coupling step: predicted).

    Returns ``(h, valid, norm, dz, shortened, predicted)``: the step taken (shorter than
    ``h`` if the prediction shortened it), whether its new temperatures (``w[R_TN]``) are
    finite and > 0 K, its error norm (the error in ``w[R_U2]``), the surface heat of the
    step (J; the state change in ``w[R_U1]``), whether it was shortened and the
    predicted error norm (a first step; else 0).
    """
    m = X.shape[1]
    q1, grad = _stage1(
        X, r, w, h, inv_r2, src, cs, qc, hA, rad, qs, alpha, beta, lam2, dirichlet,
        lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp, cp_v, rtol, atol,
    )  # fmt: skip
    node = m - 2 if dirichlet else m - 1
    shortened = False
    predicted = 0.0
    if first:
        # the error of a step of h predicted from its first stage: exactly
        # (1 - 2 gamma) / (2 gamma) W^-1 (U_1 - h f) for an affine f
        for i in range(m):
            w[R_P, i] = w[R_U1, i] - w[R_HF, i]
        predicted = _rms(w, R_P) * abs(PREDICT_FACTOR)
        if not predicted <= PROXY_LIMIT:  # without W^-1 (which damps) not small: solve
            _thomas_solve(w, R_P)
            predicted = _rms(w, R_P) * abs(PREDICT_FACTOR)
        if predicted > predict_limit:  # start with dt / k instead, from the same stage
            k = math.ceil(math.sqrt(predicted / predict_limit) / SAFETY)
            ratio = 1.0 / min(k, MAX_SPLIT)
            for i in range(m):
                w[R_WD, i] = 1.0 + ratio * (w[R_WD, i] - 1.0)
                w[R_U1, i] = ratio * w[R_HF, i]
            for i in range(m - 1):
                w[R_WL, i] *= ratio
                w[R_WU, i] *= ratio
            _thomas_factor(w)
            _thomas_solve(w, R_U1)
            h *= ratio
            shortened = True
    gh = GAMMA * h
    z1 = h * q1 + gh * grad * w[R_U1, node]
    # the stage temperature T(y + U_1): exact without a law, else second order
    for i in range(m):
        u = w[R_U1, i]
        Ti = X[r, i]
        w[R_T2, i] = Ti + u if cp_kind == NO_LAW else Ti + u * w[R_D1, i] * (1.0 - w[R_NE, i] * u)
    _flows(w, R_T2, w, lam_kind, lam_c, lam_Tp, lam_v, False)
    q2 = _h_rhs(
        w, R_T2, w, R_U2, h, h * inv_r2, src, cs, qc, hA, rad, qs, alpha, beta, lam2, dirichlet
    )
    for i in range(m):
        w[R_U2, i] -= 2.0 * w[R_U1, i]
    _thomas_solve(w, R_U2)
    z2 = h * q2 - 2.0 * z1 + gh * grad * w[R_U2, node]
    dz = 1.5 * z1 + 0.5 * z2
    # error (U1 + U2) / 2 (in U2) and the change 3/2 U1 + 1/2 U2 = U1 + error (in U1)
    for i in range(m):
        e = 0.5 * (w[R_U1, i] + w[R_U2, i])
        w[R_U2, i] = e
        w[R_U1, i] += e
    norm = _rms(w, R_U2)
    valid = True
    if cp_kind == NO_LAW:
        for i in range(m):
            w[R_TN, i] = X[r, i] + w[R_U1, i]
    else:
        valid = _inverse(X, r, w, cp_kind, cp_taylor, cp_Tp, cp_v, cp_pts, cp_bound, taylor)
        if dirichlet:
            w[R_TN, m - 1] = X[r, m - 1]
    for i in range(m):
        if not (w[R_TN, i] > 0.0 and w[R_TN, i] < np.inf):
            valid = False
    if not (norm < np.inf and abs(dz) < np.inf):
        valid = False
    return h, valid, norm, dz, shortened, predicted


@jit
def _particle(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    X, r, w, taylor, dt, predict_limit, max_steps, inv_r2, src, cs, qc, hA, rad, qs,
    alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp,
    cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol, stats, fail,
):  # fmt: skip
    """One particle's coupling step, ``X[r]`` (M,) in place; returns (ok, surface heat in J).

    Adds to ``stats[r]`` (:data:`STATS`); writes ``fail[r]`` (:data:`FAIL`) if it fails.
    """
    m = X.shape[1]
    if cp_kind == TABLE:
        for i in range(m):
            w[R_Y, i] = table_integral(cp_Tp, cp_v, cp_pts, X[r, i])
    t = 0.0
    h = dt
    z = 0.0
    steps = 0
    first = True
    while True:
        h_prev = h
        hb = min(h, dt - t) if not first else dt
        hb, valid, norm, dz, shortened, _ = _attempt(
            X, r, w, taylor, hb, first, predict_limit, inv_r2, src, cs, qc, hA, rad, qs,
            alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c,
            cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol,
        )  # fmt: skip
        stats[r, 3] += 2
        stats[r, 4] += 2 if shortened else 1
        if shortened:
            stats[r, 2] += 1
        if first:
            h_prev = hb
            first = False
        accept = valid and norm <= 1.0
        steps += 1
        if not accept:
            stats[r, 1] += 1
        if valid:
            grow = SAFETY * max(norm, 1e-10) ** -EXPONENT
            grow = max(min(grow, GROW), SHRINK)
        else:
            grow = 0.25
        h = hb * grow
        if accept:
            if hb < h_prev:  # clipped to the end: keep the longer step
                h = max(h, h_prev)
            for i in range(m):
                X[r, i] = w[R_TN, i]
            if cp_kind == TABLE:
                for i in range(m):
                    w[R_Y, i] += w[R_U1, i]
            z += dz
            t += hb
        if dt - t <= 1e-12 * dt:
            stats[r, 0] += steps
            return True, z
        if h < MIN_STEP_FRACTION * dt or steps >= max_steps:
            stats[r, 0] += steps
            fail[r, 0], fail[r, 1], fail[r, 2] = t, h, steps
            return False, z


@jit
def _block(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    j0, j1, T, out, inv_r2, src, cs, qc, hA, rad, qs, alpha, beta, lam2, dirichlet,
    lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol,
    atol, max_steps, dt, predict_limit, Q, ok, stats, fail,
):  # fmt: skip
    """:func:`ros2_step` of the particles ``j0..j1`` with one scratch."""
    m = T.shape[1]
    w = np.empty((N_ROWS, m))
    taylor = np.empty(max(cp_taylor.shape[0], 1))
    for j in range(j0, j1):
        for i in range(m):
            out[j, i] = T[j, i]
        good, z = _particle(
            out, j, w, taylor, dt, predict_limit, max_steps, inv_r2[j], src[j], cs[j], qc[j],
            hA[j], rad[j], qs[j], alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v,
            cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol, stats, fail,
        )  # fmt: skip
        ok[j] = good
        if good:
            Q[j] = z / dt
        else:  # the start state back
            Q[j] = 0.0
            for i in range(m):
                out[j, i] = T[j, i]


@numba.njit(cache=True, fastmath=FASTMATH, error_model="numpy", nogil=True, parallel=True)
def _ros2_parallel(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    T, out, inv_r2, src, cs, qc, hA, rad, qs, alpha, beta, lam2, dirichlet,
    lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol,
    atol, max_steps, dt, predict_limit, Q, ok, stats, fail,
):  # fmt: skip
    n = T.shape[0]
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        j0 = block * BLOCK
        _block(
            j0, min(j0 + BLOCK, n), T, out, inv_r2, src, cs, qc, hA, rad, qs, alpha, beta,
            lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp, cp_v, cp_pts,
            cp_bound, cp_taylor, rtol, atol, max_steps, dt, predict_limit, Q, ok, stats, fail,
        )  # fmt: skip


def ros2_step(
    T: np.ndarray,
    out: np.ndarray,
    particle: tuple,
    model: tuple,
    control: tuple,
    Q: np.ndarray,
    ok: np.ndarray,
    stats: np.ndarray,
    fail: np.ndarray,
) -> None:
    """One ROS2 coupling step of every particle of ``T`` into ``out``.

    Parameters
    ----------
    T : ndarray, shape (n, M)
        Start temperatures (K), C order; not changed.
    out : ndarray, shape (n, M)
        Written: the new temperatures, a failed particle's start temperatures.
    particle : tuple of ndarray, shape (n,)
        ``(1/R^2, source, cs, q_const, hA, rad, q_scale)``: 1/m^2, the source in state
        units per s, from the surface flow (W) to the surface node's ``dy/dt``, the
        surface law's terms (:class:`~parscale.server.models.heat.SurfaceTerms`; ``rad``
        0 without radiation) and a held surface's ``q_scale`` (m).
    model : tuple
        ``(alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c,
        cp_Tp, cp_v, cp_points, cp_bound, cp_taylor)``: the conduction coefficients (M - 1,), the
        folded conductivity factor, the surface kind and the two laws (kind
        :data:`NO_LAW`, :data:`POLYNOMIAL` or :data:`TABLE`; polynomial coefficients or
        table points; the heat capacity's scaled by the density), the table integral at
        its points and Newton's bound ``max |c_p'| / (2 min c_p)``, and a polynomial
        heat capacity's Taylor coefficients ``(rho c_p)^(k) / (k + 1)!`` as polynomials
        (rows, (K, K)).
    control : tuple
        ``(rtol, atol, max_steps, dt, predict_limit)``.
    Q : ndarray, shape (n,)
        Written: the mean surface heat flow over the step (W); 0 where not ``ok``.
    ok : ndarray of bool, shape (n,)
        Written: whether the particle finished the step.
    stats : ndarray of int64, shape (n, len(STATS))
        Added to: :data:`STATS` per particle.
    fail : ndarray, shape (n, len(FAIL))
        Written where not ``ok``: :data:`FAIL`.

    """
    args = (T, out, *particle, *model, *control, Q, ok, stats, fail)
    if T.shape[0] >= PARALLEL_MIN:
        _ros2_parallel(*args)
        return
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        _ros2_parallel(*args)
    finally:
        numba.set_num_threads(threads)


def compile_kernels() -> float:
    """Compile (or load from the cache) and run :func:`ros2_step` once; seconds taken.

    For the laws' kinds a scene can give (none, polynomial, table) in one signature:
    after this, a first step compiles nothing.
    """
    start = time.perf_counter()
    m, n = 4, 2
    T = np.full((n, m), 500.0)
    ones = np.ones(n)
    coef = np.array([1.0, 1e-3])
    Tp, v = np.array([300.0, 900.0]), np.array([1.0, 2.0])
    for kind in (NO_LAW, POLYNOMIAL, TABLE):
        model = (np.ones(m - 1), np.ones(m - 1), 1.0, False, kind, coef, Tp, v, kind, coef, Tp,
                 v, Tp * v, 1.0, np.zeros((2, 2)))  # fmt: skip
        ros2_step(T, np.empty_like(T), (ones,) * 7, model, (1e-6, 1e-6, 100, 1e-3, 1.0),
                  np.empty(n), np.empty(n, bool), np.zeros((n, len(STATS)), np.int64),
                  np.empty((n, len(FAIL))))  # fmt: skip
    return time.perf_counter() - start
