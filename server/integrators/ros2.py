"""``ros2``: the L-stable two-stage Rosenbrock method ROS2 for (nonlinear) heat scenes.

ROS2 (J. G. Verwer, E. J. Spee, J. G. Blom, W. Hundsdorfer, "A second-order
Rosenbrock method applied to photochemical dispersion problems", SIAM J. Sci.
Comput. 20(4), 1456-1480, 1999, Eq. 2.3), for the autonomous ``y' = f(y)``
(boundary data are constant over a coupling step), ``W = I - gamma h J``::

    W U_1 = h f(y_n),   W U_2 = h f(y_n + U_1) - 2 U_1,   gamma = 1 + 1/sqrt(2)
    y_{n+1} = y_n + 3/2 U_1 + 1/2 U_2,   embedded y_n + U_1: estimate (U_1 + U_2) / 2

(their ``k_i = U_i / h``). Checked here: for ``y' = lambda y`` it gives
``R(z) = (1 + (1 - 2 gamma) z + (gamma^2 - 2 gamma + 1/2) z^2) / (1 - gamma z)^2``, whose
``z^2`` coefficient vanishes for this gamma (L-stable, ``R(inf) = 0``); the Taylor
expansion of a step is ``y + h f + h^2 f' f / 2 + O(h^3)`` for *any* matrix in place
of ``J`` (order 2 as a W-method). One factorisation of the tridiagonal ``W`` per step
serves both stages: a Thomas sweep over the M nodes, vectorised over the particles
(the nodes x particles layout makes every node's row contiguous; at N = 1e4 it is
~10x faster than LAPACK ``dgttrf``/``dgttrs`` on the whole batch as one system).

State: the node temperatures, or with a heat-capacity law the node enthalpy
densities ``rho H(T_i)`` (J/m^3) as CVODE uses, so that the stored energy is a linear
invariant. The heat that entered through the surface is a quadrature component
of the same method with its exact Jacobian row (the column sums of ``J`` weighted by
the node capacities), so the stored energy changes by exactly the reported heat
plus the source, to round-off. The stage temperature ``T(y_n + U_1)`` is its
second-order Taylor expansion about ``T_n`` (error O(h^3) in the stage, O(h^4) in the
step; the energy identity holds for any stage temperature); the new temperatures
are solved from ``rho H(T) = y_{n+1}`` by Newton to ~1e-14 relative.

Exact analytic Jacobian (:func:`heat_jacobian`): conduction with ``lambda(T)``
including the ``d lambda / dT`` terms, the heat-capacity law's ``dT/dy``, Robin
``h A``, radiation ``4 eps sigma A T_s^3``, the held Dirichlet surface node (row 0).

Step control per particle, as in :mod:`~parscale.server.integrators.rosenbrock`:
every particle starts the coupling step with one step of ``dt``; one whose RMS
error (against ``rtol |y_n| + atol``) exceeds 1 takes substeps of its own while the
others are done; a step with a non-finite value or T <= 0 is rejected and retried
4x smaller; a particle whose step falls below ``MIN_STEP_FRACTION dt`` (or that
needs more than ``max_steps``) fails alone.
"""

from __future__ import annotations

import math

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepResult
from parscale.server.models.heat import Boundary, HeatConduction
from parscale.server.models.material import STEFAN_BOLTZMANN, PropertyLaw

GAMMA = 1.0 + 1.0 / np.sqrt(2.0)
#: Step-size change limits per step, the safety factor, and 1 / (estimate's order + 1).
GROW, SHRINK, SAFETY, EXPONENT = 5.0, 0.2, 0.9, 0.5
#: A particle fails when its step falls below this fraction of the coupling step.
MIN_STEP_FRACTION = 1e-10
#: Newton on ``rho H(T) = y`` stops when its remaining error is below this relative size.
NEWTON_TOLERANCE = 1e-14
#: Particles per block: the batch is stepped in blocks of this size, whose working set
#: (~20 arrays of M x CHUNK) stays in the cache.
CHUNK = 4096


class _Law:
    """A property law evaluated into buffers (polynomials by Horner, tables by the law)."""

    def __init__(self, law: PropertyLaw, scale: float = 1.0) -> None:
        self.law = law
        self.scale = scale
        self.poly = law.kind == "polynomial"
        if self.poly:
            c = np.asarray(law.coefficients, float)
            self.value_c = scale * c
            self.slope_c = scale * np.polynomial.polynomial.polyder(c) if c.size > 1 \
                else np.zeros(1)
            self.integral_c = scale * np.polynomial.polynomial.polyint(c)

    @staticmethod
    def _horner(c: np.ndarray, T: np.ndarray, out: np.ndarray) -> np.ndarray:
        if c.size == 1:
            out[...] = c[0]
            return out
        np.multiply(T, c[-1], out=out)
        out += c[-2]
        for ck in c[-3::-1]:
            out *= T
            out += ck
        return out

    def value(self, T, out):
        """``scale law(T)`` into ``out``."""
        if self.poly:
            return self._horner(self.value_c, T, out)
        np.multiply(self.law(T), self.scale, out=out)
        return out

    def slope(self, T, out):
        """``scale law'(T)`` into ``out``."""
        if self.poly:
            return self._horner(self.slope_c, T, out)
        np.multiply(self.law.derivative(T), self.scale, out=out)
        return out

    def integral(self, T, out):
        """``scale int_0^T law`` into ``out``."""
        if self.poly:
            return self._horner(self.integral_c, T, out)
        np.multiply(self.law.integral(T), self.scale, out=out)
        return out

    def curvature_bound(self) -> float | None:
        """``max |law'| / (2 min law)`` over a table's range (None for a polynomial)."""
        if self.poly:
            return None
        v, Tp = self.law.values, self.law.T
        slopes = np.abs(np.diff(v) / np.diff(Tp)) if Tp.size > 1 else np.zeros(1)
        return float(slopes.max() / (2.0 * v.min()))


class _Batch:
    """Per-particle constants of one coupling step, arrays of shape (n,)."""

    def __init__(self, model: HeatConduction, radius: np.ndarray, bc: Boundary, c0: float):
        grid = model.grid
        self.radius = radius
        self.inv_r2 = 1.0 / (radius * radius)
        r3 = radius * radius * radius
        q_src = bc["q_source"]
        self.source = (q_src / c0) if np.any(q_src != 0.0) else None    # y units per s
        if model.dirichlet:
            # Q_in = R k_{M-2} F'_{M-2} - R^3 v_{M-1} q_source
            self.q_scale = radius * model_face_half(model)[-1]
            self.q_const = -r3 * grid.volume[-1] * q_src
        else:
            area = grid.surface_area * radius * radius
            self.hA = area * bc["h_fluid"]
            self.q_const = self.hA * bc["T_fluid"] + bc["Q_contact"] + bc["Q_imposed"]
            self.rad = None
            if model.radiates:
                self.rad = model.material.emissivity * STEFAN_BOLTZMANN * area
                T_r2 = bc["T_radiation"] * bc["T_radiation"]
                self.q_const = self.q_const + self.rad * T_r2 * T_r2
            #: from the surface flow (W) to the surface node's dy/dt
            self.cs = 1.0 / (c0 * grid.volume[-1] * r3)

    def take(self, rows: np.ndarray) -> _Batch:
        """The constants of ``rows``."""
        out = object.__new__(_Batch)
        for key, value in self.__dict__.items():
            out.__dict__[key] = value[rows] if isinstance(value, np.ndarray) else value
        return out


def _absmax(x: np.ndarray) -> float:
    """``max |x|`` ignoring NaNs (NaN only if all are), without a temporary."""
    return float(max(-np.fmin.reduce(x, axis=None), np.fmax.reduce(x, axis=None)))


def model_face_half(model: HeatConduction) -> np.ndarray:
    """``face_area / (2 dxi)`` per face (M - 1,): conductance / (R (lambda_i + lambda_{i+1}))."""
    return 0.5 * model.face_unit


class Ros2Integrator(BatchIntegrator):
    """Batched ROS2 with per-particle adaptive steps for heat scenes."""

    name = "ros2"

    def __init__(self, model: HeatConduction, solver) -> None:
        if not isinstance(model, HeatConduction):
            raise TypeError("ros2 integrates the heat-conduction model only")
        super().__init__(model, solver)
        self.m = model.n_nodes
        mat = model.material
        self.cp_law = None if model.capacity_law is None else _Law(model.capacity_law,
                                                                   mat.density)
        # y = rho H(T) (J/m^3) with a heat-capacity law, else T: c0 converts W/m^3 to dy/dt
        self.c0 = 1.0 if self.cp_law is not None else mat.volumetric_heat_capacity
        self.lam_law = None if model.conductivity_law is None else _Law(model.conductivity_law)
        #: d lambda / dT when it is a constant (a linear law), else None
        self.lam_slope = None
        if self.lam_law is not None and self.lam_law.poly and self.lam_law.slope_c.size == 1:
            self.lam_slope = float(self.lam_law.slope_c[0])
        k = model_face_half(model)                      # (M-1,)
        v = model.grid.volume
        # Phi_i = alpha_i F'_i - beta_i F'_{i-1}, F'_i = (lambda_i + lambda_{i+1})(T_{i+1} - T_i)
        # (times 1/R^2: dy/dt of the conduction); a constant lambda is folded in
        self.lam2 = 1.0 if self.lam_law is not None else 2.0 * mat.conductivity
        self.alpha = (self.lam2 * k / (v[:-1] * self.c0))[:, None]
        beta = self.lam2 * k / (v[1:] * self.c0)
        if model.dirichlet:
            beta[-1] = 0.0                              # the held node does not change
        self.beta = beta[:, None]
        self.neg_beta = -self.beta
        # the heat-capacity law's Taylor coefficients (see _inverse): polynomials only
        self.taylor = None
        if self.cp_law is not None and self.cp_law.poly:
            c = self.cp_law.value_c                     # rho c_p
            derivs, d = [], c
            for j in range(c.size):                     # q_{j+1} = rho c_p^(j) / (j+1)!
                derivs.append(d / math.factorial(j + 1))
                d = np.polynomial.polynomial.polyder(d) if d.size > 1 else np.zeros(1)
            self.taylor = derivs                        # coefficient polynomials of q_1..q_K
        self.cp_bound = None if self.cp_law is None else self.cp_law.curvature_bound()
        self._work: dict[int, dict[str, np.ndarray]] = {}

    # -- buffers -------------------------------------------------------------------------
    def _buffers(self, n: int) -> dict[str, np.ndarray]:
        work = self._work.get(n)
        if work is None:
            m = self.m
            full = ("lam", "c", "d1", "ne", "q2", "U1", "U2", "T2", "Wd", "inv", "tmp",
                    "tmp2", "Tn", "yn", "y", "Tt", "sd1")
            face = ("dT", "S", "F", "Wl", "Wu", "mult", "ftmp")
            work = {name: np.empty((m, n)) for name in full}
            work.update({name: np.empty((m - 1, n)) for name in face})
            while len(self._work) >= 4:
                self._work.pop(next(iter(self._work)))
            self._work[n] = work
        return work

    # -- the model in the nodes x particles layout -------------------------------------------
    def _flows(self, T: np.ndarray, w: dict) -> np.ndarray:
        """``F'_i = (lambda_i + lambda_{i+1}) (T_{i+1} - T_i)`` (M-1, n); fills dT, S.

        With a constant conductivity, ``F' = T_{i+1} - T_i`` (``2 lambda`` is in alpha, beta).
        """
        dT = np.subtract(T[1:], T[:-1], out=w["dT"])
        if self.lam_law is None:
            return dT
        lam = self.lam_law.value(T, w["lam"])
        S = np.add(lam[1:], lam[:-1], out=w["S"])
        return np.multiply(S, dT, out=w["F"])

    def _surface_flow(self, T: np.ndarray, F: np.ndarray, batch: _Batch) -> np.ndarray:
        """Heat flow into each particle through its surface, W, (n,)."""
        if self.model.dirichlet:
            return batch.q_scale * self.lam2 * F[-1] + batch.q_const
        Ts = T[-1]
        q = batch.q_const - batch.hA * Ts
        if batch.rad is not None:
            T2 = Ts * Ts
            q -= batch.rad * T2 * T2
        return q

    def _h_rhs(self, T, F, batch, h, hs, w, out) -> tuple[np.ndarray, np.ndarray]:
        """``h f`` into ``out`` (M, n) and the surface flow (W, (n,)); ``hs = h / R^2``."""
        np.multiply(F, self.alpha, out=out[:-1])
        out[-1] = 0.0
        tmp = np.multiply(F, self.beta, out=w["ftmp"])
        out[1:] -= tmp
        out *= hs
        if batch.source is not None:
            add = h * batch.source
            if self.model.dirichlet:
                out[:-1] += add
            else:
                out += add
        q = self._surface_flow(T, F, batch)
        if not self.model.dirichlet:
            out[-1] += h * batch.cs * q
        return out, q

    def rhs(self, T: np.ndarray, batch: _Batch) -> tuple[np.ndarray, np.ndarray]:
        """``dy/dt`` (M, n) and the surface flow (W, (n,)) at temperatures ``T`` (M, n)."""
        w = self._buffers(T.shape[1])
        F = self._flows(T, w)
        one = np.ones(T.shape[1])
        f, q = self._h_rhs(T, F, batch, one, batch.inv_r2, w, np.empty_like(T))
        return f, q

    def to_state(self, T: np.ndarray) -> np.ndarray:
        """The integrated state ``y`` of temperatures ``T``: T, or rho H(T) with a law."""
        return T.copy() if self.cp_law is None else self.cp_law.integral(T, np.empty_like(T))

    def prepare(self, radius: np.ndarray, bc: Boundary) -> _Batch:
        """Per-particle constants of one coupling step (for :meth:`rhs`, :meth:`jacobian`)."""
        return _Batch(self.model, radius, bc, self.c0)

    def jacobian(self, T: np.ndarray, batch: _Batch
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tridiagonal ``J = df/dy`` at temperatures ``T`` (M, n), 1/s, and ``dQ/dy``.

        Returns diag (M, n), lower (M-1, n) (``lower[i - 1]`` couples row i to node
        i - 1), upper (M-1, n) (``upper[i]``: row i to node i + 1) and the surface flow's
        gradient (M, n), W per unit of y (nonzero at the outer one or two nodes).
        """
        w = self._buffers(T.shape[1])
        col = batch.inv_r2
        d1 = np.ones_like(T)
        if self.cp_law is not None:
            d1 = np.divide(1.0, self.cp_law.value(T, w["c"]), out=w["d1"])
            col = np.multiply(d1, col, out=w["sd1"])
        self._flows(T, w)
        Wd, Wl, Wu, grad, node = self._assemble(T, batch, w, col, identity=False)
        G = np.zeros_like(T)
        G[node] = grad * d1[node]
        if self.model.dirichlet:         # Q_in also follows the held node (which never moves)
            lam = self.lam_law.value(T[-2:], np.empty((2, T.shape[1]))) \
                if self.lam_law is not None else np.full((2, T.shape[1]), 0.5)
            slope = self.lam_law.slope(T[-2:], np.empty((2, T.shape[1]))) \
                if self.lam_law is not None else np.zeros((2, T.shape[1]))
            b = lam[0] + lam[1] + slope[1] * (T[-1] - T[-2])
            G[-1] = batch.q_scale * self.lam2 * b * d1[-1]
        return Wd.copy(), Wl.copy(), Wu.copy(), G

    def _assemble(self, T: np.ndarray, batch: _Batch, w: dict, col: np.ndarray,
                  identity: bool):
        """``[I +] (R^2 J) diag(col)``: tridiagonal, in ``w["Wd"]``, ``w["Wl"]``, ``w["Wu"]``.

        ``col`` (M, n) or (n,) scales the columns: ``-gamma h / R^2 dT/dy`` gives the step's
        ``W``, ``dT/dy / R^2`` the Jacobian. Needs :meth:`_flows` of ``T`` first. Also
        returns the surface flow's gradient ``dQ/dT_node`` (W/K) and ``node``.
        """
        model = self.model
        dT = w["dT"]
        if self.lam_law is not None:
            S = w["S"]
            if self.lam_slope is not None:              # a = s dT - S, b = s dT + S
                t = np.multiply(dT, self.lam_slope, out=w["ftmp"])
                a = np.subtract(t, S, out=w["Wl"])
                b = np.add(t, S, out=w["Wu"])
            else:
                dlam = self.lam_law.slope(T, w["tmp"])
                a = np.multiply(dlam[:-1], dT, out=w["Wl"])  # dF'_i/dT_i
                a -= S
                b = np.multiply(dlam[1:], dT, out=w["Wu"])   # dF'_i/dT_{i+1}
                b += S
            a_last = a[-1].copy()
        else:
            a = np.broadcast_to(-1.0, dT.shape)
            b = np.broadcast_to(1.0, dT.shape)
            a_last = -1.0
        Wd = w["Wd"]
        np.multiply(a, self.alpha, out=Wd[:-1])
        Wd[-1] = 0.0
        tmp = np.multiply(b, self.beta, out=w["ftmp"])
        Wd[1:] -= tmp
        Wu = np.multiply(b, self.alpha, out=w["Wu"])
        Wl = np.multiply(a, self.neg_beta, out=w["Wl"])
        if model.dirichlet:
            grad = batch.q_scale * self.lam2 * a_last
            node = model.n_nodes - 2
        else:
            Ts = T[-1]
            grad = -batch.hA
            if batch.rad is not None:
                grad = grad - 4.0 * batch.rad * Ts * Ts * Ts
            node = model.n_nodes - 1
            Wd[-1] += batch.cs * grad / batch.inv_r2
        if col.ndim == 1:
            Wd *= col
            Wu *= col
            Wl *= col
        else:
            Wd *= col
            Wu *= col[1:]
            Wl *= col[:-1]
        if identity:
            Wd += 1.0
        return Wd, Wl, Wu, grad, node

    # -- linear algebra ------------------------------------------------------------------------
    @staticmethod
    def _factor(Wd: np.ndarray, Wl: np.ndarray, Wu: np.ndarray, w: dict) -> None:
        """Thomas factorisation of the tridiagonal W: inverse pivots and multipliers.

        No pivoting: ``W = I - gamma h J`` tends to I as h shrinks, so a particle with a
        vanishing pivot (non-finite result) is cured by the step rejection.
        """
        inv, mult = w["inv"], w["mult"]
        np.divide(1.0, Wd[0], out=inv[0])
        for i in range(1, Wd.shape[0]):
            mi = np.multiply(Wl[i - 1], inv[i - 1], out=mult[i - 1])
            piv = np.multiply(mi, Wu[i - 1], out=Wd[i - 1])      # Wd[i-1] is no longer needed
            np.subtract(Wd[i], piv, out=piv)
            np.divide(1.0, piv, out=inv[i])

    @staticmethod
    def _solve(r: np.ndarray, Wu: np.ndarray, w: dict) -> np.ndarray:
        """Solve ``W x = r`` in place (r: (M, n)) with the factorisation of :meth:`_factor`."""
        inv, mult, tmp = w["inv"], w["mult"], w["tmp2"][0]
        m = r.shape[0]
        for i in range(1, m):
            np.multiply(mult[i - 1], r[i - 1], out=tmp)
            r[i] -= tmp
        r[-1] *= inv[-1]
        for i in range(m - 2, -1, -1):
            np.multiply(Wu[i], r[i + 1], out=tmp)
            r[i] -= tmp
            r[i] *= inv[i]
        return r

    # -- from the state back to temperatures ----------------------------------------------
    def _inverse(self, T: np.ndarray, y: np.ndarray | None, dy: np.ndarray, w: dict
                 ) -> np.ndarray:
        """``T_new`` with ``rho H(T_new) = rho H(T) + dy`` (M, n), NaN where not converged.

        Polynomial ``c_p``: ``rho H(T + d) - rho H(T) = sum_k q_k d^k`` exactly (``q_k`` the
        Taylor coefficients at ``T``, in ``w``); ``d`` from the inverse's second-order
        expansion, then chord steps ``d -= (P(d) - dy) / q_1`` until the remaining error
        (``|step| r / (1 - r)``, ``r`` a bound of ``|P'(d) / q_1 - 1|``) is below
        ``NEWTON_TOLERANCE min T``: one step in the common case, tested with batch-wide
        maxima; if that test fails (a far-off or non-finite particle), column by column.
        A table: Newton on ``rho H(T_new) = y + dy``.
        """
        d = self._guess(dy, w, w["Tn"])
        if self.taylor is None:
            d += T
            return self._newton(np.add(y, dy, out=w["yn"]), d, w)
        q, d1, r = w["taylor_q"], w["d1"], w["tmp"]
        tol = NEWTON_TOLERANCE * w["T_min"]
        for _ in range(30):
            dmax = _absmax(d)
            rate = sum(k * qmax * dmax ** (k - 1) for k, qmax in enumerate(w["q_max"], 1)
                       if k > 1) / w["q1_min"]
            if not rate < 0.5:
                break
            self._chord(d, dy, q, d1, r)
            step = _absmax(r)
            if step * rate / (1.0 - rate) <= tol:
                return np.add(T, d, out=d)
        return self._inverse_columns(T, dy, w)

    def _guess(self, dy: np.ndarray, w: dict, out: np.ndarray) -> np.ndarray:
        """``d = dy d1 (1 - q2 d1^2 dy)``: the inverse's second-order Taylor expansion."""
        d = np.multiply(w["ne"], dy, out=out)
        np.subtract(1.0, d, out=d)
        d *= dy
        d *= w["d1"]
        return d

    @staticmethod
    def _chord(d: np.ndarray, dy: np.ndarray, q: list, d1: np.ndarray, r: np.ndarray) -> None:
        """One chord step ``d -= (P(d) - dy) d1`` (``r`` gets the step)."""
        np.multiply(d, q[-1], out=r)                 # P(d) by Horner, q[-1] a constant
        for qk in q[-2:0:-1]:
            r += qk
            r *= d
        r += q[0]
        r *= d
        r -= dy
        r *= d1
        d -= r

    def _inverse_columns(self, T: np.ndarray, dy: np.ndarray, w: dict) -> np.ndarray:
        """:meth:`_inverse` with the convergence test per entry (NaN columns if not met)."""
        q, d1 = w["taylor_q"], w["d1"]
        d = self._guess(dy, w, np.empty_like(T))
        r = np.empty_like(T)
        converged = np.zeros(T.shape[1], bool)
        for _ in range(30):
            rate = sum(k * np.abs(qk) * np.abs(d) ** (k - 1) for k, qk in enumerate(q, 1)
                       if k > 1) / q[0]
            self._chord(d, dy, q, d1, r)
            good = (rate < 0.5) & (np.abs(r) * rate <= (1.0 - rate) * NEWTON_TOLERANCE * T)
            converged = good.all(axis=0)
            if converged.all():
                break
        d += T
        d[:, ~converged] = np.nan
        return d

    def _newton(self, y: np.ndarray, T: np.ndarray, w: dict) -> np.ndarray:
        """``T`` with ``rho H(T) = y`` by Newton from ``T`` (a table law; NaN if not converged).

        Stops when ``10 bound max|step|^2 <= NEWTON_TOLERANCE min T``: Newton's error after
        a step ``s`` is at most ``max|c_p'| / (2 min c_p) s^2`` (``bound``).
        """
        law = self.cp_law
        r, c = w["tmp"], w["tmp2"]
        bound = self.cp_bound
        for _ in range(30):
            law.integral(T, r)
            r -= y
            law.value(T, c)
            r /= c
            T -= r
            big = _absmax(r)
            if 10.0 * bound * big * big <= NEWTON_TOLERANCE * np.fmin.reduce(T, axis=None):
                return T
        converged = (10.0 * bound * r * r <= NEWTON_TOLERANCE * np.abs(T)).all(axis=0)
        T[:, ~converged] = np.nan
        return T

    # -- one ROS2 step -----------------------------------------------------------------------------
    def _ros2(self, T: np.ndarray, y: np.ndarray | None, batch: _Batch, h: np.ndarray,
              w: dict, counters: dict):
        """One step of size ``h`` (n,) from temperatures ``T`` (M, n).

        ``y`` is the state ``rho H(T)`` for a table heat-capacity law (else unused).
        Returns the new temperatures (a buffer of ``w``), the state change (M, n), the
        surface heat of the step (J, (n,)) and the error estimate measured against
        ``rtol |T| + atol`` (M, n).
        """
        hs = h * batch.inv_r2
        gh = GAMMA * h
        cp = self.cp_law
        F = self._flows(T, w)
        scale = -GAMMA * hs
        if cp is not None:
            c = cp.value(T, w["c"])                              # rho c_p = q_1
            d1 = np.divide(1.0, c, out=w["d1"])                  # dT/dy
            q2 = cp.slope(T, w["q2"])
            q2 *= 0.5                                            # q_2 = rho c_p' / 2
            ne = np.multiply(q2, d1, out=w["ne"])
            ne *= d1                                             # T(y + u) = T + u d1 (1 - ne u)
            col = np.multiply(d1, scale, out=w["sd1"])
            if self.taylor is not None:
                self._taylor_coefficients(T, c, q2, w)
        else:
            col = scale
        U1 = w["U1"]
        hf, q1 = self._h_rhs(T, F, batch, h, hs, w, U1)
        Wd, Wl, Wu, grad, node = self._assemble(T, batch, w, col, identity=True)
        if cp is not None:
            grad = grad * d1[node]                               # dQ/dy
        self._factor(Wd, Wl, Wu, w)
        self._solve(hf, Wu, w)                                   # U1 in place
        z1 = h * q1 + gh * grad * U1[node]
        # stage 2 at y + U1
        T2 = w["T2"]
        if cp is None:
            np.add(T, U1, out=T2)
        else:
            u = np.multiply(ne, U1, out=w["tmp"])
            np.subtract(1.0, u, out=u)
            u *= U1
            u *= d1
            np.add(T, u, out=T2)
        F2 = self._flows(T2, w)
        U2 = w["U2"]
        hf2, q2_ = self._h_rhs(T2, F2, batch, h, hs, w, U2)
        hf2 -= U1
        hf2 -= U1
        self._solve(hf2, Wu, w)
        z2 = h * q2_ - 2.0 * z1 + gh * grad * U2[node]
        dz = 1.5 * z1 + 0.5 * z2
        # error (U1 + U2) / 2 (in U2) and the change 3/2 U1 + 1/2 U2 = U1 + error (in U1)
        err = U2
        err += U1
        err *= 0.5
        dy = U1
        dy += err
        counters["rhs"] += 2 * h.size
        counters["jac"] += h.size
        if cp is None:
            return np.add(T, dy, out=w["Tn"]), dy, dz, err
        T_new = self._inverse(T, y, dy, w)
        if self.model.dirichlet:
            T_new[-1] = T[-1]
        np.multiply(err, d1, out=err)                            # in K
        return T_new, dy, dz, err

    def _taylor_coefficients(self, T: np.ndarray, c: np.ndarray, q2: np.ndarray, w: dict
                             ) -> None:
        """``q_k`` of ``rho H(T + d) - rho H(T)`` (q_1 = c, q_2 = q2, higher ones evaluated)."""
        polys = self.taylor
        q = [c]
        if len(polys) > 1:
            q.append(q2 if polys[1].size > 1 else float(polys[1][0]))
        for j in range(2, len(polys)):
            p = polys[j]
            if p.size == 1:
                q.append(float(p[0]))
            else:
                q.append(_Law._horner(p, T, w.setdefault(f"q{j + 1}", np.empty_like(T))))
        if not isinstance(q[-1], float):     # the top coefficient is a constant
            q.append(0.0)
        w["taylor_q"] = q
        w["q_max"] = [_absmax(qk) if not isinstance(qk, float) else abs(qk) for qk in q]
        w["q1_min"] = float(np.fmin.reduce(c, axis=None))
        w["T_min"] = float(np.fmin.reduce(T, axis=None))

    # -- the coupling step -----------------------------------------------------------------------
    def _step(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float,
              **context) -> StepResult:
        n = T.shape[0]
        Q = np.empty(n)
        ok = np.empty(n, bool)
        counters = {"steps": 0, "rejected": 0, "rhs": 0, "jac": 0, "iterations": 0}
        messages: list[str] = []
        out = np.empty_like(T)
        batch = _Batch(self.model, radius, bc, self.c0)
        # chunks that keep the working set in the cache (a loop over a few blocks)
        size = n if n <= CHUNK + CHUNK // 2 else CHUNK
        for start in range(0, n, size):
            rows = slice(start, min(start + size, n))
            sub = batch if size == n else batch.take(rows)
            out[rows], Q[rows], ok[rows] = self._advance(T[rows], sub, dt, counters,
                                                        messages, start)
        return StepResult(out, Q, ok, counters, messages, checked=True)

    def _advance(self, T: np.ndarray, batch: _Batch, dt: float, counters: dict,
                 messages: list, offset: int):
        """Advance one chunk (T: (n, M)) by ``dt``; returns (T_new.T, Q_mean, ok)."""
        model = self.model
        n = T.shape[0]
        rtol, atol = self.solver.rtol, self.solver.atol
        w_full = self._buffers(n)
        Tt = w_full["Tt"]
        np.copyto(Tt, T.T)                                    # (M, n)
        table = self.cp_law is not None and self.taylor is None
        y = self.cp_law.integral(Tt, w_full["y"]) if table else None
        z = np.zeros(n)
        t = np.zeros(n)
        h = np.full(n, dt)
        steps = np.zeros(n, np.int64)
        failed = np.zeros(n, bool)
        active = np.arange(n)
        while active.size:
            full = active.size == n
            if full:
                Tb, yb, sub, w = Tt, y, batch, w_full
                h_prev = h
                hb = np.minimum(h, dt - t)
            else:
                w = self._buffers(active.size)
                Tb = Tt[:, active]
                yb = y[:, active] if table else None
                sub = batch.take(active)
                h_prev = h[active]
                hb = np.minimum(h_prev, dt - t[active])
            clipped = hb < h_prev
            with np.errstate(all="ignore"):
                T_new, dy, dz, err = self._ros2(Tb, yb, sub, hb, w, counters)
                weight = np.multiply(Tb, rtol, out=w["tmp"])    # T > 0: |T| = T
                weight += atol
                err /= weight
                err *= err
                norm = np.sqrt(err.mean(axis=0))
                valid = model.valid_rows(T_new.T) & np.isfinite(norm) & np.isfinite(dz)
            accept = valid & (norm <= 1.0)
            counters["steps"] += hb.size
            counters["iterations"] += 1
            if full and accept.all() and np.all(hb >= dt - t):
                z += dz                 # the common case: one step for the whole chunk
                return T_new.T, z / dt, np.ones(n, bool)
            counters["rejected"] += int(hb.size - accept.sum())
            with np.errstate(divide="ignore", invalid="ignore"):
                grow = np.where(valid, np.clip(SAFETY * np.maximum(norm, 1e-10) ** -EXPONENT,
                                               SHRINK, GROW), 0.25)
            h_next = hb * grow
            h_next = np.where(accept & clipped, np.maximum(h_next, h_prev), h_next)
            idx = active
            acc = idx[accept]
            if acc.size:
                Tt[:, acc] = T_new[:, accept]
                if table:
                    y[:, acc] += dy[:, accept]
                z[acc] += dz[accept]
                t[acc] += hb[accept]
            h[idx] = h_next
            steps[idx] += 1
            done = dt - t[idx] <= 1e-12 * dt
            t[idx[done]] = dt
            stuck = ~done & ((h_next < MIN_STEP_FRACTION * dt)
                             | (steps[idx] >= self.solver.max_steps))
            for r in idx[stuck][:10]:
                messages.append(f"row {int(r) + offset}: ros2 found no acceptable step at "
                                f"t = {t[r]:.6g} s of {dt:.6g} s (step {h[r]:.3g} s after "
                                f"{int(steps[r])} steps)")
            failed[idx[stuck]] = True
            active = idx[~done & ~stuck]
        return Tt.T, z / dt, ~failed
