"""The compiled ROS2 coupling step of the finite-volume heat model, particles in lanes.

:func:`ros2_step` advances every particle of a batch over one coupling step with the
method of :mod:`~parscale.server.integrators.ros2` (its docstring has the scheme, the
energy quadrature, the stage temperature, the predicted first step and the step
control): per particle its tridiagonal Jacobian, the Thomas factorisation of ``W``, both
stages, the enthalpy inversion, the error test and the next step size.

The particles go through the compiled loop :data:`LANES` at a time, side by side: every
vector of the method is a ``(M, LANES)`` slab of one scratch array, nodes first, and each
operation runs over the lanes innermost. A Thomas sweep is a chain of dependent
operations along the nodes (a division per node in the factorisation); one particle at a
time, its latency is the cost, lanes side by side fill it (and the innermost loop over
the lanes is SIMD). Each lane takes the steps its own error asks for: a lane whose
particle has finished takes the next particle of its chunk (:data:`CHUNK` particles, one
scratch); a lane's arithmetic reads nothing of the other lanes and is the same elementwise
IEEE operations for every lane (no ``fastmath``), so the results do not depend on the
lane, the neighbours, the chunk or the thread count. The chunks run on numba's threads
(:mod:`parscale.server.threads`).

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
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
from parscale.server.models.heat import flux_surface_flow, flux_surface_slope
from parscale.server.models.material import (
    poly_lanes,
    table_integral,
    table_slope,
    table_value,
)
from parscale.server.threads import run_parallel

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
#: Particles side by side in the compiled loop (the innermost, SIMD loop).
LANES = 32
#: Particles per chunk of the parallel loop (one chunk's scratch is allocated once).
CHUNK = 256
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
#: Slabs (M, LANES) of the scratch: the state's temperatures and, with a table heat
#: capacity, the state; laws, flows, ``h f``, ``W`` and its factors, the stages.
(R_X, R_Y, R_LAM, R_DLAM, R_D1, R_NE, R_DT, R_S, R_F, R_WD, R_WL, R_WU, R_INV, R_MULT, R_HF,
 R_U1, R_U2, R_T2, R_TN, R_IW, R_P, R_Q1, R_Q2) = range(23)  # fmt: skip
N_ROWS = 23
#: Rows (LANES,) of the lanes' scalars: the particle's operands, then the step's.
(S_INV_R2, S_SRC, S_CS, S_QC, S_HA, S_RAD, S_QS, S_H, S_HS, S_T, S_Z, S_HNEXT, S_Q1, S_GRAD,
 S_NORM, S_DZ, S_PRED, S_RATIO, S_ACC, S_VALID, S_SHORT, S_FIRST, S_STEPS, S_RATE, S_POWER,
 S_HORNER) = range(26)  # fmt: skip
N_SCALARS = 26
#: The particle operands' rows in order (``ros2_step``'s ``particle``).
PARTICLE_ROWS = (S_INV_R2, S_SRC, S_CS, S_QC, S_HA, S_RAD, S_QS)

jit = numba.njit(cache=True, error_model="numpy", nogil=True, boundscheck=False)


@jit
def _at(i, row, k):  # pragma: no cover - compiled
    """Where node ``i`` of the slab ``row``, lane ``k``, is in the scratch ``w``.

    The scratch is flat, nodes x slabs x lanes: two slabs' entries are a compile-time
    distance apart, and the index is unsigned (no negative-index test), which lets the
    compiler vectorise the loops over the lanes.
    """
    return np.uint64((i * N_ROWS + row) * LANES + k)


@jit
def _scratch(m, lanes):  # pragma: no cover - compiled
    """A zero scratch for ``m`` nodes, ``lanes`` (<= :data:`LANES`) of its lanes in use.

    Laid out for :data:`LANES` (:func:`_at`), the lanes in use after the last entry.
    """
    w = np.zeros(m * N_ROWS * LANES + 1)
    w[w.size - 1] = lanes
    return w


@jit
def _shape(w):  # pragma: no cover - compiled
    """``(nodes, lanes in use)`` of a scratch from :func:`_scratch`."""
    return (w.size - 1) // (N_ROWS * LANES), int(w[w.size - 1])


@jit
def _lane(row, k):  # pragma: no cover - compiled
    """Where lane ``k`` of the row ``row`` is in the lanes' scalars ``s`` (as :func:`_at`)."""
    return np.uint64(row * LANES + k)


# -- the laws -----------------------------------------------------------------------------------
@jit
def law_rows(kind, c, Tp, v, w, x, value_row, slope_row):  # pragma: no cover - compiled
    """A property law (a polynomial ``c`` or a table ``(Tp, v)``) at ``w[x]``, into ``w``.

    The values go into the slab ``value_row``, the slopes into ``slope_row`` (if >= 0).
    """
    m, lanes = _shape(w)
    if kind == POLYNOMIAL:
        step = N_ROWS * LANES  # from one node to the next
        poly_lanes(c, False, w, _at(0, x, 0), w, _at(0, value_row, 0), lanes, m, step)
        if slope_row >= 0:
            poly_lanes(c, True, w, _at(0, x, 0), w, _at(0, slope_row, 0), lanes, m, step)
    else:
        for i in range(m):
            for k in range(lanes):
                w[_at(i, value_row, k)] = table_value(Tp, v, w[_at(i, x, k)])
        if slope_row >= 0:
            for i in range(m):
                for k in range(lanes):
                    w[_at(i, slope_row, k)] = table_slope(Tp, v, w[_at(i, x, k)])


# -- the model, every lane ------------------------------------------------------------------------
@jit
def _flows(w, x, lam_kind, lam_c, lam_Tp, lam_v, slopes):  # pragma: no cover - compiled
    """``F`` into ``w[R_F]`` at the temperatures ``w[x]``.

    Also ``dT``, ``S``, ``lambda`` and, with ``slopes``, its slope.
    """
    m, lanes = _shape(w)
    if lam_kind != NO_LAW:
        law_rows(lam_kind, lam_c, lam_Tp, lam_v, w, x, R_LAM, R_DLAM if slopes else -1)
        for i in range(m - 1):
            for k in range(lanes):
                d = w[_at(i + 1, x, k)] - w[_at(i, x, k)]
                s = w[_at(i, R_LAM, k)] + w[_at(i + 1, R_LAM, k)]
                w[_at(i, R_DT, k)] = d
                w[_at(i, R_S, k)] = s
                w[_at(i, R_F, k)] = s * d
    else:
        for i in range(m - 1):
            for k in range(lanes):
                d = w[_at(i + 1, x, k)] - w[_at(i, x, k)]
                w[_at(i, R_DT, k)] = d
                w[_at(i, R_F, k)] = d


@jit
def _h_rhs(w, s, x, o, q_row, alpha, beta, lam2, dirichlet):  # pragma: no cover - compiled
    """``h f`` into ``w[o]`` from the flows ``w[R_F]`` of ``w[x]``.

    The surface flow goes into ``s[q_row]``; the step is ``s[S_H]``, ``h / R^2``
    ``s[S_HS]``.
    """
    m, lanes = _shape(w)
    for k in range(lanes):
        w[_at(0, o, k)] = (alpha[0] * w[_at(0, R_F, k)]) * s[_lane(S_HS, k)]
    for i in range(1, m - 1):
        for k in range(lanes):
            w[_at(i, o, k)] = (
                alpha[i] * w[_at(i, R_F, k)] - beta[i - 1] * w[_at(i - 1, R_F, k)]
            ) * s[_lane(S_HS, k)]
    for k in range(lanes):
        w[_at(m - 1, o, k)] = (-beta[m - 2] * w[_at(m - 2, R_F, k)]) * s[_lane(S_HS, k)]
    for i in range(m - 1 if dirichlet else m):
        for k in range(lanes):
            w[_at(i, o, k)] += s[_lane(S_H, k)] * s[_lane(S_SRC, k)]
    if dirichlet:
        for k in range(lanes):
            s[_lane(q_row, k)] = (
                s[_lane(S_QS, k)] * lam2 * w[_at(m - 2, R_F, k)] + s[_lane(S_QC, k)]
            )
    else:
        for k in range(lanes):
            q = flux_surface_flow(
                s[_lane(S_QC, k)], s[_lane(S_HA, k)], s[_lane(S_RAD, k)], w[_at(m - 1, x, k)]
            )
            s[_lane(q_row, k)] = q
            w[_at(m - 1, o, k)] += s[_lane(S_H, k)] * s[_lane(S_CS, k)] * q


@jit
def _thomas_factor(w):  # pragma: no cover - compiled
    """Inverse pivots and multipliers of the tridiagonal ``W`` in ``w`` (no pivoting)."""
    m, lanes = _shape(w)
    for k in range(lanes):
        w[_at(0, R_INV, k)] = 1.0 / w[_at(0, R_WD, k)]
    for i in range(1, m):
        for k in range(lanes):
            mi = w[_at(i - 1, R_WL, k)] * w[_at(i - 1, R_INV, k)]
            w[_at(i - 1, R_MULT, k)] = mi
            w[_at(i, R_INV, k)] = 1.0 / (w[_at(i, R_WD, k)] - mi * w[_at(i - 1, R_WU, k)])


@jit
def _thomas_solve(w, x):  # pragma: no cover - compiled
    """Solve ``W u = b`` in place in the slab ``x`` of ``w`` (which holds ``b``)."""
    m, lanes = _shape(w)
    for i in range(1, m):
        for k in range(lanes):
            w[_at(i, x, k)] -= w[_at(i - 1, R_MULT, k)] * w[_at(i - 1, x, k)]
    for k in range(lanes):
        w[_at(m - 1, x, k)] *= w[_at(m - 1, R_INV, k)]
    for i in range(m - 2, -1, -1):
        for k in range(lanes):
            w[_at(i, x, k)] = (w[_at(i, x, k)] - w[_at(i, R_WU, k)] * w[_at(i + 1, x, k)]) * w[
                _at(i, R_INV, k)
            ]


@jit
def _rms(w, x, s, o):  # pragma: no cover - compiled
    """RMS over the nodes of the slab ``x`` times the weights ``w[R_IW]``, into ``s[o]``."""
    m, lanes = _shape(w)
    for k in range(lanes):
        s[_lane(o, k)] = 0.0
    for i in range(m):
        for k in range(lanes):
            e = w[_at(i, x, k)] * w[_at(i, R_IW, k)]
            s[_lane(o, k)] += e * e
    for k in range(lanes):
        s[_lane(o, k)] = math.sqrt(s[_lane(o, k)] / m)


@jit
def _stage1(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    w, s, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp,
    cp_v, rtol, atol,
):  # fmt: skip
    """Laws, weights, ``h f`` (``w[R_HF]``), ``W`` factorised, ``U_1`` (``w[R_U1]``).

    At the lanes' temperatures ``w[R_X]``, for their steps ``s[S_H]``; the surface flow
    into ``s[S_Q1]``, ``dQ/dy`` at the surface node (or, with a held surface, the node
    below it) into ``s[S_GRAD]``.
    """
    m, lanes = _shape(w)
    if cp_kind != NO_LAW:  # dT/dy = 1 / (rho c_p), ne = (rho c_p' / 2) (dT/dy)^2
        law_rows(cp_kind, cp_c, cp_Tp, cp_v, w, R_X, R_Q1, R_Q2)
        for i in range(m):  # q_1 = rho c_p, q_2 = rho c_p' / 2 (Taylor coefficients)
            for k in range(lanes):
                inv_c = 1.0 / w[_at(i, R_Q1, k)]
                q2 = 0.5 * w[_at(i, R_Q2, k)]
                w[_at(i, R_Q2, k)] = q2
                w[_at(i, R_D1, k)] = inv_c
                w[_at(i, R_NE, k)] = q2 * inv_c * inv_c
    else:
        for i in range(m):
            for k in range(lanes):
                w[_at(i, R_D1, k)] = 1.0
    for i in range(m):
        for k in range(lanes):  # T > 0: |T| = T
            w[_at(i, R_IW, k)] = w[_at(i, R_D1, k)] / (rtol * w[_at(i, R_X, k)] + atol)
    _flows(w, R_X, lam_kind, lam_c, lam_Tp, lam_v, True)
    for k in range(lanes):
        s[_lane(S_HS, k)] = s[_lane(S_H, k)] * s[_lane(S_INV_R2, k)]
    _h_rhs(w, s, R_X, R_HF, S_Q1, alpha, beta, lam2, dirichlet)
    # W = I - gamma h J: [I +] (R^2 J) diag(-gamma h / R^2 dT/dy)
    for k in range(lanes):
        w[_at(0, R_WD, k)] = 0.0
    if lam_kind != NO_LAW:
        for i in range(m - 1):
            for k in range(lanes):
                a = w[_at(i, R_DLAM, k)] * w[_at(i, R_DT, k)] - w[_at(i, R_S, k)]  # dF_i/dT_i
                b = (
                    w[_at(i + 1, R_DLAM, k)] * w[_at(i, R_DT, k)] + w[_at(i, R_S, k)]
                )  # dF_i/dT_{i+1}
                w[_at(i, R_WD, k)] += alpha[i] * a
                w[_at(i + 1, R_WD, k)] = -(beta[i] * b)
                w[_at(i, R_WU, k)] = alpha[i] * b
                w[_at(i, R_WL, k)] = -beta[i] * a
    else:
        for i in range(m - 1):
            for k in range(lanes):
                w[_at(i, R_WD, k)] += alpha[i] * -1.0
                w[_at(i + 1, R_WD, k)] = -(beta[i] * 1.0)
                w[_at(i, R_WU, k)] = alpha[i] * 1.0
                w[_at(i, R_WL, k)] = -beta[i] * -1.0
    node = m - 2 if dirichlet else m - 1
    for k in range(lanes):
        if dirichlet:
            a_last = -1.0
            if lam_kind != NO_LAW:
                a_last = w[_at(m - 2, R_DLAM, k)] * w[_at(m - 2, R_DT, k)] - w[_at(m - 2, R_S, k)]
            grad = s[_lane(S_QS, k)] * lam2 * a_last
        else:
            grad = flux_surface_slope(s[_lane(S_HA, k)], s[_lane(S_RAD, k)], w[_at(m - 1, R_X, k)])
            w[_at(m - 1, R_WD, k)] += s[_lane(S_CS, k)] * grad / s[_lane(S_INV_R2, k)]
        s[_lane(S_GRAD, k)] = grad * w[_at(node, R_D1, k)]  # dQ/dy
    for i in range(m):
        for k in range(lanes):
            w[_at(i, R_WD, k)] = 1.0 + w[_at(i, R_WD, k)] * (
                (-GAMMA * s[_lane(S_HS, k)]) * w[_at(i, R_D1, k)]
            )
    for i in range(m - 1):
        for k in range(lanes):
            scale = -GAMMA * s[_lane(S_HS, k)]
            w[_at(i, R_WU, k)] *= scale * w[_at(i + 1, R_D1, k)]
            w[_at(i, R_WL, k)] *= scale * w[_at(i, R_D1, k)]
    _thomas_factor(w)
    for i in range(m):
        for k in range(lanes):
            w[_at(i, R_U1, k)] = w[_at(i, R_HF, k)]
    _thomas_solve(w, R_U1)


@jit
def _tq(j, i, k, m):  # pragma: no cover - compiled
    """Where the Taylor coefficient ``q_j`` of node ``i``, lane ``k`` is in ``tq``."""
    return np.uint64((j * m + i) * LANES + k)


@jit
def _inverse_polynomial(w, s, tq, cp_taylor):  # pragma: no cover - compiled
    """New temperatures ``w[R_TN]`` from ``rho H(T_new) = rho H(T) + U_1``, polynomial ``c_p``.

    ``rho H(T + d) - rho H(T) = sum_j q_j d^j`` exactly (``q_1``, ``q_2`` from the first
    stage, the higher ones the rows of ``cp_taylor`` at ``T``, into ``tq``); ``d`` from
    the inverse's second-order expansion, then chord steps until the remaining error is
    below ``NEWTON_TOLERANCE T``, each node its own (a converged node keeps its value
    while others iterate). ``s[S_VALID]`` becomes 0 in a lane with a node whose chord
    iteration does not contract or does not converge in 30 steps.
    """
    m, lanes = _shape(w)
    k_max = cp_taylor.shape[0]
    for i in range(m):
        for k in range(lanes):
            tq[_tq(0, i, k, m)] = w[_at(i, R_Q1, k)]
            if k_max > 1:
                tq[_tq(1, i, k, m)] = w[_at(i, R_Q2, k)]
    for j in range(2, k_max):
        row = cp_taylor[j]
        for i in range(m):
            poly_lanes(row, False, w, _at(i, R_X, 0), tq, _tq(j, i, 0, m), lanes, 1, 0)
    for i in range(m):  # d in R_T2, the node's state in R_P: 0 iterating, 1 done, -1 failed
        for k in range(lanes):
            u = w[_at(i, R_U1, k)]
            w[_at(i, R_T2, k)] = u * w[_at(i, R_D1, k)] * (1.0 - w[_at(i, R_NE, k)] * u)
            w[_at(i, R_P, k)] = 0.0
    for _ in range(30):
        iterating = False
        for i in range(m):
            for k in range(lanes):
                s[_lane(S_RATE, k)] = 0.0
                s[_lane(S_POWER, k)] = 1.0
                s[_lane(S_HORNER, k)] = tq[_tq(k_max - 1, i, k, m)]
            for j in range(1, k_max):
                for k in range(lanes):
                    power = s[_lane(S_POWER, k)] * abs(w[_at(i, R_T2, k)])
                    s[_lane(S_POWER, k)] = power
                    s[_lane(S_RATE, k)] += (j + 1) * abs(tq[_tq(j, i, k, m)]) * power
            for j in range(k_max - 2, -1, -1):
                for k in range(lanes):
                    acc = s[_lane(S_HORNER, k)] * w[_at(i, R_T2, k)] + tq[_tq(j, i, k, m)]
                    s[_lane(S_HORNER, k)] = acc
            for k in range(lanes):
                state = w[_at(i, R_P, k)]
                d = w[_at(i, R_T2, k)]
                d1 = w[_at(i, R_D1, k)]
                rate = s[_lane(S_RATE, k)] * d1
                step = (s[_lane(S_HORNER, k)] * d - w[_at(i, R_U1, k)]) * d1
                # bitwise, not short-circuit logic: no branches in the loop over the lanes
                contracts = rate < 0.5
                done = abs(step) * rate <= (1.0 - rate) * NEWTON_TOLERANCE * w[_at(i, R_X, k)]
                moving = (state == 0.0) & contracts
                w[_at(i, R_T2, k)] = d - step if moving else d
                new_state = 1.0 if done else 0.0
                new_state = new_state if contracts else -1.0
                w[_at(i, R_P, k)] = new_state if state == 0.0 else state
                iterating |= moving & (not done)
        if not iterating:
            break
    for i in range(m):
        for k in range(lanes):
            w[_at(i, R_TN, k)] = w[_at(i, R_X, k)] + w[_at(i, R_T2, k)]
            if w[_at(i, R_P, k)] != 1.0:
                s[_lane(S_VALID, k)] = 0.0


@jit
def _inverse_table(w, k, cp_Tp, cp_v, cp_pts, cp_bound):  # pragma: no cover - compiled
    """Lane ``k``'s new temperatures ``w[R_TN]`` from ``rho H(T_new) = y + U_1``, table ``c_p``.

    Newton (``w[R_Y]`` the state) until ``10 bound step^2`` is below
    ``NEWTON_TOLERANCE T``. Returns whether every node converged.
    """
    m, lanes = _shape(w)
    for i in range(m):
        Ti = w[_at(i, R_X, k)]
        u = w[_at(i, R_U1, k)]
        target = w[_at(i, R_Y, k)] + u
        x = Ti + u * w[_at(i, R_D1, k)] * (1.0 - w[_at(i, R_NE, k)] * u)
        converged = False
        for _ in range(30):
            step = (table_integral(cp_Tp, cp_v, cp_pts, x) - target) / table_value(cp_Tp, cp_v, x)
            x -= step
            if 10.0 * cp_bound * step * step <= NEWTON_TOLERANCE * abs(x):
                converged = True
                break
        if not converged:
            return False
        w[_at(i, R_TN, k)] = x
    return True


@jit
def _attempt(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    w, s, taylor, predict_limit, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v,
    cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol,
):  # fmt: skip
    """One ROS2 step of ``s[S_H]`` from ``w[R_X]`` in every lane.

    Predicted where ``s[S_FIRST]`` (a lane's first step of the coupling step).
    Writes per lane ``s[S_H]`` (the step taken: shorter where the prediction shortened
    it), ``s[S_VALID]`` (its new temperatures ``w[R_TN]`` finite and > 0 K),
    ``s[S_NORM]`` (its error norm; the error in ``w[R_U2]``), ``s[S_DZ]`` (the surface
    heat of the step, J; the state change in ``w[R_U1]``), ``s[S_SHORT]`` (shortened) and
    ``s[S_PRED]`` (the predicted error norm of a first step; else 0).
    """
    m, lanes = _shape(w)
    _stage1(
        w, s, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c,
        cp_Tp, cp_v, rtol, atol,
    )  # fmt: skip
    node = m - 2 if dirichlet else m - 1
    any_first = False
    for k in range(lanes):
        s[_lane(S_SHORT, k)] = 0.0
        s[_lane(S_PRED, k)] = 0.0
        any_first = any_first or s[_lane(S_FIRST, k)] != 0.0
    if any_first:
        # the error of a step of h predicted from its first stage: exactly
        # (1 - 2 gamma) / (2 gamma) W^-1 (U_1 - h f) for an affine f
        for i in range(m):
            for k in range(lanes):
                w[_at(i, R_P, k)] = w[_at(i, R_U1, k)] - w[_at(i, R_HF, k)]
        _rms(w, R_P, s, S_PRED)
        solve = False
        for k in range(lanes):
            s[_lane(S_PRED, k)] *= abs(PREDICT_FACTOR)
            # without W^-1 (which damps) not small: solve
            solve = solve or (
                s[_lane(S_FIRST, k)] != 0.0 and not s[_lane(S_PRED, k)] <= PROXY_LIMIT
            )
        if solve:
            _thomas_solve(w, R_P)
            _rms(w, R_P, s, S_RATIO)
            for k in range(lanes):
                if not s[_lane(S_PRED, k)] <= PROXY_LIMIT:
                    s[_lane(S_PRED, k)] = s[_lane(S_RATIO, k)] * abs(PREDICT_FACTOR)
        shorten = False
        for k in range(lanes):
            s[_lane(S_RATIO, k)] = 1.0
            if s[_lane(S_FIRST, k)] == 0.0:
                s[_lane(S_PRED, k)] = 0.0
            elif s[_lane(S_PRED, k)] > predict_limit:  # start with dt / k instead, same stage
                split = math.ceil(math.sqrt(s[_lane(S_PRED, k)] / predict_limit) / SAFETY)
                s[_lane(S_RATIO, k)] = 1.0 / min(split, MAX_SPLIT)
                s[_lane(S_SHORT, k)] = 1.0
                shorten = True
        if shorten:
            for i in range(m):
                for k in range(lanes):
                    r = s[_lane(S_RATIO, k)]
                    short = s[_lane(S_SHORT, k)] != 0.0
                    w[_at(i, R_WD, k)] = (
                        1.0 + r * (w[_at(i, R_WD, k)] - 1.0) if short else w[_at(i, R_WD, k)]
                    )
                    w[_at(i, R_P, k)] = r * w[_at(i, R_HF, k)]
            for i in range(m - 1):
                for k in range(lanes):
                    r = s[_lane(S_RATIO, k)]
                    short = s[_lane(S_SHORT, k)] != 0.0
                    w[_at(i, R_WL, k)] = w[_at(i, R_WL, k)] * r if short else w[_at(i, R_WL, k)]
                    w[_at(i, R_WU, k)] = w[_at(i, R_WU, k)] * r if short else w[_at(i, R_WU, k)]
            _thomas_factor(w)  # unchanged lanes: the same factors again
            _thomas_solve(w, R_P)
            for i in range(m):
                for k in range(lanes):
                    short = s[_lane(S_SHORT, k)] != 0.0
                    w[_at(i, R_U1, k)] = w[_at(i, R_P, k)] if short else w[_at(i, R_U1, k)]
            for k in range(lanes):
                if s[_lane(S_SHORT, k)] != 0.0:
                    s[_lane(S_H, k)] *= s[_lane(S_RATIO, k)]
                    s[_lane(S_HS, k)] = s[_lane(S_H, k)] * s[_lane(S_INV_R2, k)]
    for k in range(lanes):  # z1 into S_DZ
        s[_lane(S_DZ, k)] = (
            s[_lane(S_H, k)] * s[_lane(S_Q1, k)]
            + GAMMA * s[_lane(S_H, k)] * s[_lane(S_GRAD, k)] * w[_at(node, R_U1, k)]
        )
    # the stage temperature T(y + U_1): exact without a law, else second order
    if cp_kind == NO_LAW:
        for i in range(m):
            for k in range(lanes):
                w[_at(i, R_T2, k)] = w[_at(i, R_X, k)] + w[_at(i, R_U1, k)]
    else:
        for i in range(m):
            for k in range(lanes):
                u = w[_at(i, R_U1, k)]
                w[_at(i, R_T2, k)] = w[_at(i, R_X, k)] + u * w[_at(i, R_D1, k)] * (
                    1.0 - w[_at(i, R_NE, k)] * u
                )
    _flows(w, R_T2, lam_kind, lam_c, lam_Tp, lam_v, False)
    _h_rhs(w, s, R_T2, R_U2, S_NORM, alpha, beta, lam2, dirichlet)  # q2 into S_NORM
    for i in range(m):
        for k in range(lanes):
            w[_at(i, R_U2, k)] -= 2.0 * w[_at(i, R_U1, k)]
    _thomas_solve(w, R_U2)
    for k in range(lanes):
        h = s[_lane(S_H, k)]
        z1 = s[_lane(S_DZ, k)]
        z2 = (
            h * s[_lane(S_NORM, k)]
            - 2.0 * z1
            + GAMMA * h * s[_lane(S_GRAD, k)] * w[_at(node, R_U2, k)]
        )
        s[_lane(S_DZ, k)] = 1.5 * z1 + 0.5 * z2
    # error (U1 + U2) / 2 (in U2) and the change 3/2 U1 + 1/2 U2 = U1 + error (in U1)
    for i in range(m):
        for k in range(lanes):
            e = 0.5 * (w[_at(i, R_U1, k)] + w[_at(i, R_U2, k)])
            w[_at(i, R_U2, k)] = e
            w[_at(i, R_U1, k)] += e
    _rms(w, R_U2, s, S_NORM)
    for k in range(lanes):
        s[_lane(S_VALID, k)] = 1.0
    if cp_kind == NO_LAW:
        for i in range(m):
            for k in range(lanes):
                w[_at(i, R_TN, k)] = w[_at(i, R_X, k)] + w[_at(i, R_U1, k)]
    else:
        if cp_kind == POLYNOMIAL:
            _inverse_polynomial(w, s, taylor, cp_taylor)
        else:
            for k in range(lanes):
                if not _inverse_table(w, k, cp_Tp, cp_v, cp_pts, cp_bound):
                    s[_lane(S_VALID, k)] = 0.0
        if dirichlet:
            for k in range(lanes):
                w[_at(m - 1, R_TN, k)] = w[_at(m - 1, R_X, k)]
    for i in range(m):  # finite and > 0 K (bitwise logic: no branches over the lanes)
        for k in range(lanes):
            T_new = w[_at(i, R_TN, k)]
            good = (s[_lane(S_VALID, k)] != 0.0) & (T_new > 0.0) & (T_new < np.inf)
            s[_lane(S_VALID, k)] = 1.0 if good else 0.0
    for k in range(lanes):
        good = (s[_lane(S_NORM, k)] < np.inf) & (abs(s[_lane(S_DZ, k)]) < np.inf)
        s[_lane(S_VALID, k)] = s[_lane(S_VALID, k)] if good else 0.0


@jit
def _load(w, s, k, j, T, particle, cp_kind, cp_Tp, cp_v, cp_pts, dt):  # pragma: no cover
    """Particle ``j`` of ``T`` and ``particle`` (rows :data:`PARTICLE_ROWS`) into lane ``k``."""
    m, lanes = _shape(w)
    for i in range(m):
        w[_at(i, R_X, k)] = T[j, i]
    for p in range(len(PARTICLE_ROWS)):
        s[_lane(PARTICLE_ROWS[p], k)] = particle[p, j]
    if cp_kind == TABLE:
        for i in range(m):
            w[_at(i, R_Y, k)] = table_integral(cp_Tp, cp_v, cp_pts, T[j, i])
    s[_lane(S_T, k)] = 0.0
    s[_lane(S_Z, k)] = 0.0
    s[_lane(S_HNEXT, k)] = dt
    s[_lane(S_FIRST, k)] = 1.0
    s[_lane(S_STEPS, k)] = 0.0


@jit
def _chunk(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    j0, j1, T, out, particle, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v,
    cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol, max_steps, dt,
    predict_limit, Q, ok, stats, fail,
):  # fmt: skip
    """:func:`ros2_step` of the particles ``j0..j1`` with one scratch, in lanes.

    :data:`LANES` particles side by side; a lane whose particle is done takes the next.
    """
    m = T.shape[1]
    lanes = min(LANES, j1 - j0)  # a small batch does not compute idle lanes
    w = _scratch(m, lanes)
    s = np.zeros(N_SCALARS * LANES)
    taylor = np.empty(max(cp_taylor.shape[0], 2) * m * LANES)  # q_j at every node
    lane_particle = np.full(LANES, -1)
    for k in range(lanes):
        _load(w, s, k, j0 + k, T, particle, cp_kind, cp_Tp, cp_v, cp_pts, dt)
        lane_particle[k] = j0 + k
    following = j0 + lanes
    busy = lanes
    while busy > 0:
        for k in range(lanes):
            if s[_lane(S_FIRST, k)] != 0.0:
                s[_lane(S_H, k)] = dt
            else:
                s[_lane(S_H, k)] = min(s[_lane(S_HNEXT, k)], dt - s[_lane(S_T, k)])
        _attempt(
            w, s, taylor, predict_limit, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp,
            lam_v, cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol,
        )  # fmt: skip
        for k in range(lanes):
            j = lane_particle[k]
            if j < 0:  # idle: no prediction either
                s[_lane(S_FIRST, k)] = 0.0
                continue
            hb = s[_lane(S_H, k)]
            h_prev = hb if s[_lane(S_FIRST, k)] != 0.0 else s[_lane(S_HNEXT, k)]
            s[_lane(S_FIRST, k)] = 0.0
            shortened = s[_lane(S_SHORT, k)] != 0.0
            valid = s[_lane(S_VALID, k)] != 0.0
            norm = s[_lane(S_NORM, k)]
            stats[j, 3] += 2
            stats[j, 4] += 2 if shortened else 1
            if shortened:
                stats[j, 2] += 1
            accept = valid and norm <= 1.0
            s[_lane(S_STEPS, k)] += 1.0
            if not accept:
                stats[j, 1] += 1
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
                    w[_at(i, R_X, k)] = w[_at(i, R_TN, k)]
                if cp_kind == TABLE:
                    for i in range(m):
                        w[_at(i, R_Y, k)] += w[_at(i, R_U1, k)]
                s[_lane(S_Z, k)] += s[_lane(S_DZ, k)]
                s[_lane(S_T, k)] += hb
            s[_lane(S_HNEXT, k)] = h
            t = s[_lane(S_T, k)]
            steps = int(s[_lane(S_STEPS, k)])
            done = dt - t <= 1e-12 * dt
            failed = not done and (h < MIN_STEP_FRACTION * dt or steps >= max_steps)
            if not (done or failed):
                continue
            stats[j, 0] += steps
            ok[j] = done
            if done:
                Q[j] = s[_lane(S_Z, k)] / dt
                for i in range(m):
                    out[j, i] = w[_at(i, R_X, k)]
            else:  # the start state back
                fail[j, 0], fail[j, 1], fail[j, 2] = t, h, steps
                Q[j] = 0.0
                for i in range(m):
                    out[j, i] = T[j, i]
            if following < j1:
                _load(w, s, k, following, T, particle, cp_kind, cp_Tp, cp_v, cp_pts, dt)
                lane_particle[k] = following
                following += 1
            else:
                lane_particle[k] = -1
                busy -= 1


@numba.njit(cache=True, error_model="numpy", nogil=True, boundscheck=False, parallel=True)
def _ros2_parallel(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    T, out, particle, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind,
    cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol, max_steps, dt, predict_limit,
    Q, ok, stats, fail,
):  # fmt: skip
    n = T.shape[0]
    for chunk in numba.prange((n + CHUNK - 1) // CHUNK):
        j0 = chunk * CHUNK
        _chunk(
            j0, min(j0 + CHUNK, n), T, out, particle, alpha, beta, lam2, dirichlet, lam_kind,
            lam_c, lam_Tp, lam_v, cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor,
            rtol, atol, max_steps, dt, predict_limit, Q, ok, stats, fail,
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
    args = (T, out, np.vstack(particle), *model, *control, Q, ok, stats, fail)
    run_parallel(_ros2_parallel, T.shape[0], PARALLEL_MIN, *args)


@jit
def _first_attempts(  # noqa: PLR0913 - the model's operands  # pragma: no cover - compiled
    T, particle, h, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp, lam_v, cp_kind, cp_c,
    cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol, predict_limit, result,
):  # fmt: skip
    n, m = T.shape
    lanes = min(LANES, n)
    w = _scratch(m, lanes)
    s = np.zeros(N_SCALARS * LANES)
    taylor = np.empty(max(cp_taylor.shape[0], 2) * m * LANES)  # q_j at every node
    for j0 in range(0, n, LANES):
        for k in range(lanes):  # past the end: copies of the last particle
            _load(w, s, k, min(j0 + k, n - 1), T, particle, cp_kind, cp_Tp, cp_v, cp_pts, h)
            s[_lane(S_H, k)] = h
        _attempt(
            w, s, taylor, predict_limit, alpha, beta, lam2, dirichlet, lam_kind, lam_c, lam_Tp,
            lam_v, cp_kind, cp_c, cp_Tp, cp_v, cp_pts, cp_bound, cp_taylor, rtol, atol,
        )  # fmt: skip
        for k in range(min(LANES, n - j0)):
            for c, row in enumerate((S_H, S_VALID, S_NORM, S_SHORT, S_PRED)):
                result[j0 + k, c] = s[_lane(row, k)]


def first_attempts(
    T: np.ndarray, particle: tuple, model: tuple, control: tuple, h: float
) -> np.ndarray:
    """The first attempted step of ``h`` of every particle (for checks), (n, 5).

    Columns: the step taken (s; shorter if the prediction shortened it), whether it is
    valid, its error norm, whether it was shortened and its predicted error norm.
    ``T``, ``particle``, ``model`` and ``control`` as :func:`ros2_step` takes them.
    """
    rtol, atol, _, _, predict_limit = control
    result = np.empty((T.shape[0], 5))
    _first_attempts(
        T, np.vstack(particle), h, *model, rtol, atol, predict_limit, result
    )  # fmt: skip
    return result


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
