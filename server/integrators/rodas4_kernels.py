"""The compiled RODAS4 coupling step of the finite-volume porous model, particles in lanes.

:func:`rodas4_step` advances every particle of a batch over one coupling step with the
method of :mod:`~parscale.server.integrators.rosenbrock` (its docstring has the scheme,
the quadratures and the step control): per particle and step its block-tridiagonal
Jacobian, the block Thomas factorisation of ``I - gamma h J``, the six stages, the error
test, the rejection rules (a non-finite value, T <= 0, a concentration below
``-c_floor``, a vanishing pivot) and the next step size.

The particles go through the compiled loop :data:`LANES` at a time, side by side, as in
:mod:`~parscale.server.integrators.ros2_kernels`: every vector of the method is an array
with the lanes last, each lane takes the steps its own error asks for, and a lane whose
particle has finished takes the next particle of its chunk (:data:`CHUNK` particles, one
scratch). A lane's arithmetic reads nothing of the other lanes and is the same
elementwise IEEE operations for every lane (no ``fastmath``), so the results do not
depend on the lane, the neighbours, the chunk or the thread count. The chunks run on
numba's threads (:mod:`parscale.server.threads`).

The model is :class:`~parscale.server.models.porous.PorousParticle` on the
finite-volume grid, in the scenes :func:`unsupported` accepts (heat with constant
properties and a flux surface, gas and solid species, no liquid, Arrhenius reactions of
orders >= 1 without grain model); its per-step constants are the model's own
:meth:`~parscale.server.models.porous.PorousParticle.prepare`, its rate laws the
kinetics' (:func:`~parscale.server.models.kinetics.arrhenius_factor`,
:func:`~parscale.server.models.kinetics.order_power`, compiled into this loop with
``register_jitable``). Per node ``i`` and variable ``v`` (``X = Y``: T, c_g, c_s)::

    f_iv = (sum_r S_rv q_r(T_i, c_i) V_i + G_iv (X_{i+1,v} - X_iv) - G_{i-1,v} (X_iv -
            X_{i-1,v}) + [v = T] source_i + [i = M-1] surf_v) / (V_i cap_v)

``surf`` the surface law (``s_in + s_co X - [v = T] rad T^4``). Other scenes take the
numpy path of :mod:`~parscale.server.integrators.rosenbrock`.

Compiled when first called (or by :func:`compile_kernels`), cached on disk
(``NUMBA_CACHE_DIR``); ``NUMBA_DISABLE_JIT=1`` runs this same source in Python (slowly).
"""

from __future__ import annotations

import math
import time

import numba
import numpy as np
from parscale.server.integrators.block_tridiagonal import PIVOT_TOLERANCE
from parscale.server.models.kinetics import arrhenius_factor, arrhenius_slope, order_power
from parscale.server.threads import run_parallel

#: RODAS4: gamma, a_ij (stages 2-5) and C_ij (stages 2-6), from Hairer & Wanner's rodas.f.
GAMMA = 0.25
A_COEF = {
    2: (1.544000000000000,),
    3: (0.9466785280815826, 0.2557011698983284),
    4: (3.314825187068521, 2.896124015972201, 0.9986419139977817),
    5: (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950),
}
C_COEF = {
    2: (-5.668800000000000,),
    3: (-2.430093356833875, -0.2063599157091915),
    4: (-0.1073529058151375, -9.594562251023355, -20.47028614809616),
    5: (7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160),
    6: (
        8.083246795921522,
        -7.981132988064893,
        -31.52159432874371,
        16.31930543123136,
        -6.058818238834054,
    ),
}
#: Step-size change limits per step, the safety factor, and 1 / (estimate's order + 1).
GROW, SHRINK, SAFETY, EXPONENT = 6.0, 0.2, 0.9, 0.25
#: A particle fails when its step falls below this fraction of the coupling step.
MIN_STEP_FRACTION = 1e-12
#: The step after a step that was not valid (non-finite, unphysical or singular).
INVALID_SHRINK = 0.25
#: Particles side by side in the compiled loop (the innermost loop).
LANES = 32
#: Particles per chunk of the parallel loop (one chunk's scratch is allocated once).
CHUNK = 512
#: Calls of fewer particles than this run on the calling thread alone.
PARALLEL_MIN = 256
#: Columns of ``stats`` (n, 2): steps attempted, steps rejected.
STATS = ("steps", "rejected")
#: Columns of ``fail`` (n, 3) for a failed particle: time reached (s), last step size (s),
#: steps taken.
FAIL = ("t", "h", "steps")

#: Stage rows (0-based stage s = 1..5): ``a_sj`` (s <= 4) and ``gamma C_sj``.
STAGE_A = np.zeros((6, 6))
STAGE_C = np.zeros((6, 6))
for _i, _row in A_COEF.items():
    STAGE_A[_i - 1, : len(_row)] = _row
for _i, _row in C_COEF.items():
    STAGE_C[_i - 1, : len(_row)] = [GAMMA * c for c in _row]
#: z_{n+1} - z_n = sum(a_5j Uz_j) + Uz_5 + Uz_6, as weights of Uz_1..Uz_6.
A_COEF_5_Z = np.array([*A_COEF[5], 1.0, 1.0])

jit = numba.njit(cache=True, error_model="numpy", nogil=True, boundscheck=False)


# -- the model, every lane ------------------------------------------------------------------------
@jit
def _rates(
    Y, i, lanes, fwd, rev, orders_f, orders_r, q, dq, kr, g, derivatives
):  # pragma: no cover
    """Net rates ``q[r, k]`` at node ``i`` of ``Y`` (M, V, L), every lane ``k``.

    With ``derivatives`` also ``dq[r, w, k]``: by T (``w = 0``) and by each species
    (``w >= 1``). ``kr`` (L,) and ``g`` (2, L) are scratch.
    """
    n_r, n_k = orders_f.shape
    for r in range(n_r):
        for k in range(lanes):
            q[r, k] = 0.0
        if derivatives:
            for w in range(n_k + 1):
                for k in range(lanes):
                    dq[r, w, k] = 0.0
        for direction in range(2):
            law = fwd if direction == 0 else rev
            orders = orders_f if direction == 0 else orders_r
            A, beta, E = law[r, 0], law[r, 1], law[r, 2]
            if direction == 1 and A == 0.0:
                continue
            sign = 1.0 if direction == 0 else -1.0
            for k in range(lanes):  # the rate constant, then times the order terms
                T = Y[i, 0, k]
                c = A if E == 0.0 else arrhenius_factor(T, E) * A
                if beta != 0.0:
                    c = c * T**beta
                kr[k] = c
                g[0, k] = c
                g[1, k] = arrhenius_slope(c, T, beta, E) if (beta != 0.0 or E != 0.0) else 0.0
            for j in range(n_k):
                o = orders[r, j]
                if o > 0.0:
                    for k in range(lanes):
                        gj, _ = order_power(Y[i, 1 + j, k], o)
                        g[0, k] *= gj
                        g[1, k] *= gj
            for k in range(lanes):
                q[r, k] += sign * g[0, k]
            if not derivatives:
                continue
            for k in range(lanes):
                dq[r, 0, k] += sign * g[1, k]
            for a in range(n_k):
                if orders[r, a] <= 0.0:
                    continue
                for k in range(lanes):
                    _, dg = order_power(Y[i, 1 + a, k], orders[r, a])
                    g[0, k] = kr[k] * dg
                for b in range(n_k):
                    if b != a and orders[r, b] > 0.0:
                        for k in range(lanes):
                            gb, _ = order_power(Y[i, 1 + b, k], orders[r, b])
                            g[0, k] *= gb
                for k in range(lanes):
                    dq[r, 1 + a, k] += sign * g[0, k]


@jit
def _rhs(Y, lanes, model, P, F, gq, q, dq, kr, g):  # pragma: no cover - compiled
    """``f(Y)`` into ``F`` (M, V, L) and the quadrature rates into ``gq`` (NQ, L).

    ``P`` the lanes' particle constants (see :func:`_load`).
    """
    S, heat, fwd, rev, orders_f, orders_r = model
    cond, inv_cap, vol, s_in, s_co, rad, src = P
    m, v = Y.shape[0], Y.shape[1]
    n_r = S.shape[0]
    n_gas = gq.shape[0] - 2
    for k in range(lanes):
        gq[1, k] = 0.0
    for i in range(m):
        _rates(Y, i, lanes, fwd, rev, orders_f, orders_r, q, dq, kr, g, False)
        for k in range(lanes):
            F[i, 0, k] = src[i, k]
        for w in range(1, v):
            for k in range(lanes):
                F[i, w, k] = 0.0
        for r in range(n_r):
            for k in range(lanes):
                q[r, k] *= vol[i, k]
            for w in range(v):
                s_rw = S[r, w]
                for k in range(lanes):
                    F[i, w, k] += q[r, k] * s_rw
            h_r = heat[r]
            for k in range(lanes):
                gq[1, k] += q[r, k] * h_r
    for i in range(m - 1):
        for w in range(v):
            for k in range(lanes):
                flow = (Y[i + 1, w, k] - Y[i, w, k]) * cond[i, w, k]
                F[i, w, k] += flow
                F[i + 1, w, k] -= flow
    for k in range(lanes):
        Ts = Y[m - 1, 0, k]
        T2 = Ts * Ts
        surf = s_in[0, k] + s_co[0, k] * Ts - rad[k] * (T2 * T2)
        gq[0, k] = surf
        F[m - 1, 0, k] += surf
    for w in range(1, v):
        for k in range(lanes):
            surf = s_in[w, k] + s_co[w, k] * Y[m - 1, w, k]
            F[m - 1, w, k] += surf
            if w <= n_gas:
                gq[1 + w, k] = surf
    for i in range(m):
        for w in range(v):
            for k in range(lanes):
                F[i, w, k] *= inv_cap[i, w, k]


@jit
def _jacobian(Y, lanes, model, P, D, lo, up, rxn, dsurf, q, dq, kr, g):  # pragma: no cover
    """The Jacobian of :func:`_rhs` at ``Y``, every lane.

    Blocks ``D`` (M, V, V, L), couplings ``lo``, ``up`` (M, V, L), the reaction heat's
    gradient ``rxn`` (M, V, L) and the surface flows' ``dsurf`` (V, L).
    """
    S, heat, fwd, rev, orders_f, orders_r = model
    cond, inv_cap, vol, s_in, s_co, rad, src = P
    m, v = Y.shape[0], Y.shape[1]
    n_r = S.shape[0]
    for i in range(m):
        _rates(Y, i, lanes, fwd, rev, orders_f, orders_r, q, dq, kr, g, True)
        for a in range(v):
            for b in range(v):
                for k in range(lanes):
                    D[i, a, b, k] = 0.0
            for k in range(lanes):
                rxn[i, a, k] = 0.0
        for r in range(n_r):
            h_r = heat[r]
            for b in range(v):
                for k in range(lanes):
                    dq[r, b, k] *= vol[i, k]
                    rxn[i, b, k] += h_r * dq[r, b, k]
                for a in range(v):
                    s_ra = S[r, a]
                    if s_ra != 0.0:
                        for k in range(lanes):
                            D[i, a, b, k] += s_ra * dq[r, b, k]
    for w in range(v):
        for k in range(lanes):
            lo[0, w, k] = 0.0
            up[m - 1, w, k] = 0.0
    for i in range(m - 1):
        for w in range(v):
            for k in range(lanes):
                c = cond[i, w, k]
                up[i, w, k] = c
                lo[i + 1, w, k] = c
                D[i, w, w, k] -= c
                D[i + 1, w, w, k] -= c
    for k in range(lanes):
        Ts = Y[m - 1, 0, k]
        d = s_co[0, k] - 4.0 * rad[k] * (Ts * Ts * Ts)
        dsurf[0, k] = d
        D[m - 1, 0, 0, k] += d
    for w in range(1, v):
        for k in range(lanes):
            dsurf[w, k] = s_co[w, k]
            D[m - 1, w, w, k] += s_co[w, k]
    for i in range(m):
        for a in range(v):
            for k in range(lanes):
                c = inv_cap[i, a, k]
                lo[i, a, k] *= c
                up[i, a, k] *= c
            for b in range(v):
                for k in range(lanes):
                    D[i, a, b, k] *= inv_cap[i, a, k]


# -- the block Thomas factorisation of I - s J, every lane ----------------------------------------
@jit
def _invert(W, inv, lanes, ok, piv):  # pragma: no cover - compiled
    """``inv = W^-1`` per lane (V, V, L) by Gauss-Jordan without pivoting (``W`` overwritten).

    A pivot at most ``PIVOT_TOLERANCE`` times the block's largest entry clears ``ok[k]``.
    ``piv`` (2, L) is scratch.
    """
    v = W.shape[0]
    for k in range(lanes):
        piv[1, k] = 0.0
    for a in range(v):
        for b in range(v):
            for k in range(lanes):
                piv[1, k] = max(piv[1, k], abs(W[a, b, k]))
                inv[a, b, k] = 1.0 if a == b else 0.0
    for k in range(lanes):
        ok[k] &= piv[1, k] > 0.0
    for p in range(v):
        for k in range(lanes):
            d = W[p, p, k]
            small = abs(d) <= PIVOT_TOLERANCE * piv[1, k]
            ok[k] &= not small
            piv[0, k] = 1.0 / (1.0 if small else d)
        for b in range(v):
            for k in range(lanes):
                W[p, b, k] *= piv[0, k]
                inv[p, b, k] *= piv[0, k]
        for a in range(v):
            if a == p:
                continue
            for b in range(v):
                if b == p:
                    continue
                for k in range(lanes):
                    W[a, b, k] -= W[a, p, k] * W[p, b, k]
            for b in range(v):
                for k in range(lanes):
                    inv[a, b, k] -= W[a, p, k] * inv[p, b, k]
            for k in range(lanes):
                W[a, p, k] = 0.0


@jit
def _factor(D, lo, up, gh, lanes, inv, E, al, W, ok, piv):  # pragma: no cover - compiled
    """Block Thomas of ``I - gh J`` (blocks ``D``, couplings ``lo``/``up``) per lane.

    ``inv`` (M, V, V, L) the inverse Schur complements, ``E`` (M, V, V, L) ``inv_i diag(b_i)``,
    ``al`` (M, V, L) the lower couplings of ``I - gh J``; ``W`` (V, V, L) scratch.
    """
    m, v = D.shape[0], D.shape[1]
    for k in range(lanes):
        ok[k] = True
    for i in range(m):
        for a in range(v):
            for b in range(v):
                one = 1.0 if a == b else 0.0
                for k in range(lanes):
                    W[a, b, k] = one - gh[k] * D[i, a, b, k]
            for k in range(lanes):
                al[i, a, k] = -gh[k] * lo[i, a, k]
        if i:  # W_i = A_i - diag(a_i) E_{i-1}
            for a in range(v):
                for b in range(v):
                    for k in range(lanes):
                        W[a, b, k] -= al[i, a, k] * E[i - 1, a, b, k]
        _invert(W, inv[i], lanes, ok, piv)
        if i < m - 1:  # E_i = inv_i diag(b_i), b_i = -gh up_i
            for a in range(v):
                for b in range(v):
                    for k in range(lanes):
                        E[i, a, b, k] = inv[i, a, b, k] * (-gh[k] * up[i, b, k])


@jit
def _solve(inv, E, al, x, lanes, w):  # pragma: no cover - compiled
    """Solve ``(I - gh J) u = x`` in place in ``x`` (M, V, L); ``w`` (V, L) scratch."""
    m, v = x.shape[0], x.shape[1]
    for i in range(m):
        for a in range(v):
            if i:
                for k in range(lanes):
                    w[a, k] = x[i, a, k] - al[i, a, k] * x[i - 1, a, k]
            else:
                for k in range(lanes):
                    w[a, k] = x[i, a, k]
        for a in range(v):
            for k in range(lanes):
                x[i, a, k] = inv[i, a, 0, k] * w[0, k]
            for b in range(1, v):
                for k in range(lanes):
                    x[i, a, k] += inv[i, a, b, k] * w[b, k]
    for i in range(m - 2, -1, -1):
        for a in range(v):
            for b in range(v):
                for k in range(lanes):
                    x[i, a, k] -= E[i, a, b, k] * x[i + 1, b, k]


# -- one step of every lane ------------------------------------------------------------------------
@jit
def _attempt(Yn, hb, lanes, model, P, work, tol, out):  # pragma: no cover - compiled
    """One RODAS4 step of ``hb`` (L,) from ``Yn`` (M, V, L) in every lane.

    Writes ``work``'s new state ``Yw`` and quadrature increments ``dz`` (NQ, L), and per lane
    into ``out``: the error norm (row 0) and whether the step is valid (row 1).
    """
    (D, lo, up, rxn, dsurf, inv, E, al, W, U, Uz, Ys, F, gq, wv, q, dq, okf, gh, dz, kr, g, piv,
     ghx) = work  # fmt: skip
    rtol, atol, c_floor = tol
    m, v = Yn.shape[0], Yn.shape[1]
    nq = gq.shape[0]
    for k in range(lanes):
        gh[k] = GAMMA * hb[k]
    _jacobian(Yn, lanes, model, P, D, lo, up, rxn, dsurf, q, dq, kr, g)
    _factor(D, lo, up, gh, lanes, inv, E, al, W, okf, piv)
    n_gas = nq - 2
    # the stage sums run over every node, variable and lane as one flat loop (idle lanes too)
    size = m * v * LANES
    Yn_f, Ys_f, F_f, U_f, gh_f = (
        Yn.reshape(size), Ys.reshape(size), F.reshape(size), U.reshape(6, size), ghx.reshape(size),
    )  # fmt: skip
    for i in range(m):
        for a in range(v):
            for k in range(LANES):
                ghx[i, a, k] = gh[k]
    for s in range(6):
        if s == 0:
            for x in range(size):
                Ys_f[x] = Yn_f[x]
        elif s <= 4:
            for x in range(size):
                Ys_f[x] = Yn_f[x]
            for j in range(s):
                c = STAGE_A[s, j]
                for x in range(size):
                    Ys_f[x] += c * U_f[j, x]
        else:  # Y_6 = Y_5 + U_5
            for x in range(size):
                Ys_f[x] += U_f[4, x]
        _rhs(Ys, lanes, model, P, F, gq, q, dq, kr, g)
        Us = U[s]
        Us_f = U_f[s]
        for x in range(size):
            Us_f[x] = F_f[x] * gh_f[x]
        for j in range(s):
            c = STAGE_C[s, j]
            for x in range(size):
                Us_f[x] += c * U_f[j, x]
        _solve(inv, E, al, Us, lanes, wv)
        for c in range(nq):
            for k in range(lanes):
                acc = gq[c, k] * gh[k]
                for j in range(s):
                    acc += STAGE_C[s, j] * Uz[j, c, k]
                Uz[s, c, k] = acc
        # the quadratures' change along U_s: gh dz/dY U_s
        for k in range(lanes):
            g[0, k] = 0.0
        for i in range(m):
            for a in range(v):
                for k in range(lanes):
                    g[0, k] += Us[i, a, k] * rxn[i, a, k]
        for k in range(lanes):
            Uz[s, 1, k] += gh[k] * g[0, k]
            Uz[s, 0, k] += gh[k] * (Us[m - 1, 0, k] * dsurf[0, k])
            for gas in range(n_gas):
                Uz[s, 2 + gas, k] += gh[k] * (Us[m - 1, 1 + gas, k] * dsurf[1 + gas, k])
    for c in range(nq):
        for k in range(lanes):
            acc = 0.0
            for j in range(6):
                acc += A_COEF_5_Z[j] * Uz[j, c, k]
            dz[c, k] = acc
    # y_{n+1} = Y_6 + U_6, error estimate U_6; RMS error against atol + rtol max(|y_n|, |y_n+1|)
    for k in range(lanes):
        out[0, k] = 0.0
        out[1, k] = 1.0 if okf[k] else 0.0
    for i in range(m):
        for a in range(v):
            for k in range(lanes):
                err = U[5, i, a, k]
                y_new = Ys[i, a, k] + err
                Ys[i, a, k] = y_new
                e = err / (atol[i, a] + rtol * max(abs(Yn[i, a, k]), abs(y_new)))
                out[0, k] += e * e
                if a == 0:
                    good = (y_new > 0.0) & (y_new < np.inf)
                else:
                    good = (y_new >= -c_floor) & (y_new < np.inf)
                if not good:
                    out[1, k] = 0.0
    for k in range(lanes):
        norm = math.sqrt(out[0, k] / (m * v))
        out[0, k] = norm
        if not norm < np.inf:
            out[1, k] = 0.0


@jit
def _load(Yn, lp, k, j, Y, particle):  # pragma: no cover - compiled
    """Particle ``j`` of ``Y`` and of the operands ``particle`` into lane ``k``."""
    cond, inv_cap, vol, s_in, s_co, rad, src = particle
    cl, icl, vl, sil, scl, rl, srl = lp
    m, v = Y.shape[1], Y.shape[2]
    for i in range(m):
        for a in range(v):
            Yn[i, a, k] = Y[j, i, a]
            icl[i, a, k] = inv_cap[j, i, a]
        vl[i, k] = vol[j, i]
        srl[i, k] = src[j, i]
    for i in range(m - 1):
        for a in range(v):
            cl[i, a, k] = cond[j, i, a]
    for a in range(v):
        sil[a, k] = s_in[j, a]
        scl[a, k] = s_co[j, a]
    rl[k] = rad[j]


@jit
def _move_lane(src, dst, Yn, lp, zl, t, hl, steps, lane_particle):  # pragma: no cover
    """Lane ``src``'s particle, state and step into lane ``dst`` (``src`` then idle)."""
    for x in (Yn, lp[0], lp[1]):
        for i in range(x.shape[0]):
            for a in range(x.shape[1]):
                x[i, a, dst] = x[i, a, src]
    for x in (lp[2], lp[3], lp[4], lp[6], zl):
        for i in range(x.shape[0]):
            x[i, dst] = x[i, src]
    lp[5][dst] = lp[5][src]
    t[dst], hl[dst], steps[dst] = t[src], hl[src], steps[src]
    lane_particle[dst] = lane_particle[src]
    lane_particle[src] = -1


@jit
def _chunk(
    j0, j1, Y, out, z, h, particle, model, tol, max_steps, dt, ok, stats, fail
):  # pragma: no cover
    """:func:`rodas4_step` of the particles ``j0..j1`` with one scratch, in lanes."""
    S = model[0]
    m, v = Y.shape[1], Y.shape[2]
    nq = z.shape[1]
    n_r = S.shape[0]
    L = LANES
    lanes = min(L, j1 - j0)  # a small batch does not compute idle lanes
    lp = (
        np.zeros((max(m - 1, 1), v, L)), np.ones((m, v, L)), np.zeros((m, L)), np.zeros((v, L)),
        np.zeros((v, L)), np.zeros(L), np.zeros((m, L)),
    )  # fmt: skip
    work = (
        np.zeros((m, v, v, L)), np.zeros((m, v, L)), np.zeros((m, v, L)), np.zeros((m, v, L)),
        np.zeros((v, L)), np.zeros((m, v, v, L)), np.zeros((m, v, v, L)), np.zeros((m, v, L)),
        np.zeros((v, v, L)), np.zeros((6, m, v, L)), np.zeros((6, nq, L)), np.zeros((m, v, L)),
        np.zeros((m, v, L)), np.zeros((nq, L)), np.zeros((v, L)), np.zeros((max(n_r, 1), L)),
        np.zeros((max(n_r, 1), v, L)), np.ones(L, np.bool_), np.zeros(L), np.zeros((nq, L)),
        np.zeros(L), np.zeros((2, L)), np.zeros((2, L)), np.zeros((m, v, L)),
    )  # fmt: skip
    Yw, dz = work[11], work[19]
    Yn = np.zeros((m, v, L))
    zl = np.zeros((nq, L))
    t = np.zeros(L)
    hl = np.zeros(L)
    hb = np.zeros(L)
    steps = np.zeros(L, np.int64)
    res = np.zeros((2, L))
    lane_particle = np.full(L, -1)
    for k in range(lanes):
        _load(Yn, lp, k, j0 + k, Y, particle)
        hl[k] = h[j0 + k]
        lane_particle[k] = j0 + k
    following = j0 + lanes
    busy = lanes
    while busy > 0:
        for k in range(lanes):
            hb[k] = min(hl[k], dt - t[k])
        _attempt(Yn, hb, lanes, model, lp, work, tol, res)
        for k in range(lanes):
            j = lane_particle[k]
            if j < 0:
                continue
            norm = res[0, k]
            valid = res[1, k] != 0.0
            accept = valid and norm <= 1.0
            steps[k] += 1
            if not accept:
                stats[j, 1] += 1
            if valid:
                grow = max(min(SAFETY * max(norm, 1e-10) ** -EXPONENT, GROW), SHRINK)
            else:
                grow = INVALID_SHRINK
            h_next = hb[k] * grow
            if accept:
                if hb[k] < hl[k]:  # clipped to the end: keep the longer step
                    h_next = max(h_next, hl[k])
                for i in range(m):
                    for a in range(v):
                        Yn[i, a, k] = Yw[i, a, k]
                for c in range(nq):
                    zl[c, k] += dz[c, k]
                t[k] += hb[k]
            hl[k] = h_next
            done = dt - t[k] <= 1e-12 * dt
            failed = not done and (h_next < MIN_STEP_FRACTION * dt or steps[k] >= max_steps)
            if not (done or failed):
                continue
            stats[j, 0] += steps[k]
            ok[j] = done
            if done:
                h[j] = h_next
                for c in range(nq):
                    z[j, c] = zl[c, k]
                for i in range(m):
                    for a in range(v):
                        out[j, i, a] = Yn[i, a, k]
            else:  # the start state back
                fail[j, 0], fail[j, 1], fail[j, 2] = t[k], h_next, steps[k]
                for c in range(nq):
                    z[j, c] = 0.0
                for i in range(m):
                    for a in range(v):
                        out[j, i, a] = Y[j, i, a]
            t[k] = 0.0
            steps[k] = 0
            for c in range(nq):
                zl[c, k] = 0.0
            if following < j1:
                _load(Yn, lp, k, following, Y, particle)
                hl[k] = h[following]
                lane_particle[k] = following
                following += 1
            else:
                lane_particle[k] = -1
                busy -= 1
        if following >= j1:  # no particle left to load: the busy lanes move to the front
            k = 0
            while k < lanes:
                if lane_particle[k] >= 0:
                    k += 1
                    continue
                last = lanes - 1
                if last > k:
                    _move_lane(last, k, Yn, lp, zl, t, hl, steps, lane_particle)
                lanes -= 1


@numba.njit(cache=True, error_model="numpy", nogil=True, boundscheck=False, parallel=True)
def _rodas4_parallel(
    Y, out, z, h, particle, model, tol, max_steps, dt, ok, stats, fail
):  # pragma: no cover
    n = Y.shape[0]
    for chunk in numba.prange((n + CHUNK - 1) // CHUNK):
        j0 = chunk * CHUNK
        _chunk(
            j0, min(j0 + CHUNK, n), Y, out, z, h, particle, model, tol, max_steps, dt, ok,
            stats, fail,
        )  # fmt: skip


def rodas4_step(
    Y: np.ndarray,
    out: np.ndarray,
    z: np.ndarray,
    h: np.ndarray,
    particle: tuple,
    model: tuple,
    control: tuple,
    ok: np.ndarray,
    stats: np.ndarray,
    fail: np.ndarray,
) -> None:
    """One RODAS4 coupling step of every particle of ``Y`` into ``out``.

    Parameters
    ----------
    Y : ndarray, shape (n, M, V)
        Start states (T in K, then concentrations in kmol/m^3), C order; not changed.
    out : ndarray, shape (n, M, V)
        Written: the new states, a failed particle's start state.
    z : ndarray, shape (n, NQ)
        Written: the quadratures' increments over the step (J, J, kmol per gas species:
        surface heat, reaction heat, moles in); 0 where not ``ok``.
    h : ndarray, shape (n,)
        The first step to try (s, <= dt); written where ``ok``: the next step size.
    particle : tuple of ndarray
        ``(conductance (n, M-1, V), inv_capacity (n, M, V), volume (n, M), surface_in (n, V),
        surface_coeff (n, V), radiation (n,), source (n, M))`` as
        :class:`~parscale.server.models.porous_batch.PorousBatch` holds them (radiation and
        source 0 where the scene has none), C order.
    model : tuple
        :func:`model_operands`: ``(S (R, V), heat (R,), forward (R, 3), reverse (R, 3),
        forward orders (R, K), reverse orders (R, K))``; the laws' rows ``(A, beta, E)``
        (reverse ``A`` 0: irreversible), orders 0 for species not involved.
    control : tuple
        ``(rtol, atol (M, V), c_floor, max_steps, dt)``.
    ok : ndarray of bool, shape (n,)
        Written: whether the particle finished the step.
    stats : ndarray of int64, shape (n, len(STATS))
        Added to: :data:`STATS` per particle.
    fail : ndarray, shape (n, len(FAIL))
        Written where not ``ok``: :data:`FAIL`.

    """
    rtol, atol, c_floor, max_steps, dt = control
    args = (Y, out, z, h, particle, model, (rtol, atol, c_floor), max_steps, dt, ok, stats, fail)
    run_parallel(_rodas4_parallel, Y.shape[0], PARALLEL_MIN, *args)


def unsupported(model) -> str | None:
    """Why the compiled step does not take ``model``'s scene (None: it does).

    It takes :class:`~parscale.server.models.porous.PorousParticle` on the finite-volume grid
    with heat (constant conductivity and heat capacity, flux surface with or without
    radiation, heat source), gas and solid species (no liquid, no evaporation, no held
    surface values, no species heat capacities or conductivities) and reactions with
    Arrhenius laws and orders >= 1 (reversible or not), grain model ``none``.
    """
    from parscale.server.models.porous import PorousParticle

    if type(model) is not PorousParticle:
        return f"the {type(model).__name__} model (only the finite-volume porous particle)"
    checks = (
        (not model.heat, "an isothermal scene"),
        (model.heat and model.surface != "flux", "a held (Dirichlet) surface temperature"),
        (model.any_held, "held surface values"),
        (model.wet or len(model.evaporation) > 0, "a liquid phase"),
        (model.stores_energy, "an energy state (c_p(T) or species heat capacities)"),
        (model.conductivity_law is not None, "a conductivity law"),
        (model.conductivity_follows_composition, "species conductivities"),
    )
    for bad, why in checks:
        if bad:
            return why
    for r in model.network.reactions:
        if r.grain != "none":
            return f"reaction {r.name!r}: grain model {r.grain!r}"
        orders = [(r.orders, (r.nu < 0) | (r.orders > 0))]
        if r.reverse is not None:
            orders.append((r.reverse[3], (r.nu > 0) | (r.reverse[3] > 0)))
        for o, involved in orders:
            if (o[involved] < 1.0).any():
                return f"reaction {r.name!r}: an order below 1"
    return None


def model_operands(model) -> tuple:
    """The scene's reaction network as :func:`rodas4_step` takes it (see there)."""
    reactions = model.network.reactions
    n_r, n_k = len(reactions), model.n_species
    fwd, rev = np.zeros((n_r, 3)), np.zeros((n_r, 3))
    orders_f, orders_r = np.zeros((n_r, n_k)), np.zeros((n_r, n_k))
    for j, r in enumerate(reactions):
        fwd[j] = r.A, r.beta, r.E
        orders_f[j] = np.where((r.nu < 0) | (r.orders > 0), r.orders, 0.0)
        if r.reverse is not None:
            A, beta, E, o = r.reverse
            rev[j] = A, beta, E
            orders_r[j] = np.where((r.nu > 0) | (o > 0), o, 0.0)
    S = np.ascontiguousarray(model._source_matrix, float)
    heat = np.ascontiguousarray(model._heat_of_reaction, float)
    return S, heat, fwd, rev, orders_f, orders_r


def particle_operands(batch, n: int) -> tuple:
    """The per-particle operands of :func:`rodas4_step` from a ``PorousBatch`` of ``n``."""

    def array(x, shape):
        return np.zeros(shape) if x is None else np.ascontiguousarray(x, float)

    return (
        array(batch.conductance, None),
        array(batch.inv_capacity, None),
        array(batch.volume, None),
        array(batch.surface_in, None),
        array(batch.surface_coeff, None),
        array(batch.radiation, (n,)),
        array(batch.source, batch.volume.shape),
    )


def compile_kernels() -> float:
    """Compile (or load from the cache) and run :func:`rodas4_step` once; seconds taken."""
    start = time.perf_counter()
    n, m, v = 2, 4, 3
    Y = np.empty((n, m, v))
    Y[..., 0], Y[..., 1], Y[..., 2] = 500.0, 0.0, 1.0
    particle = (
        np.full((n, m - 1, v), 1e-6), np.ones((n, m, v)), np.ones((n, m)), np.zeros((n, v)),
        np.full((n, v), -1e-3), np.zeros(n), np.zeros((n, m)),
    )  # fmt: skip
    model = (
        np.array([[1.0, 1.0, -1.0]]), np.ones(1), np.array([[1.0, 0.0, 1e4]]), np.zeros((1, 3)),
        np.array([[0.0, 1.0]]), np.zeros((1, 2)),
    )  # fmt: skip
    rodas4_step(
        Y, np.empty_like(Y), np.empty((n, 3)), np.full(n, 1e-3), particle, model,
        (1e-4, np.full((m, v), 1e-6), 1e-9, 100, 1e-3), np.empty(n, bool),
        np.zeros((n, len(STATS)), np.int64), np.empty((n, len(FAIL))),
    )  # fmt: skip
    return time.perf_counter() - start
