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
~10x faster than LAPACK ``dgttrf``/``dgttrs`` on the whole batch as one system), or
below :data:`LAPACK_MAX` particles LAPACK (14x faster at N = 10, where the sweep's
~40 numpy calls per solve dominate).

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
every particle starts the coupling step with one step of ``dt``, whose error is
first predicted from its first stage (exact for affine ``f``, one more solve): a
particle whose prediction exceeds 1 takes ``dt / k`` instead, from the same first
stage, without a rejected attempt. No memory between calls (rows move), so a
restored run continues bit for bit. One whose RMS error (against ``rtol |T_n| +
atol``) exceeds 1 takes substeps of its own while the others are done; a step
with a non-finite value or T <= 0 is rejected and retried 4x smaller; a particle
whose step falls below ``MIN_STEP_FRACTION dt`` (or that needs more than
``max_steps``) fails alone.
"""

from __future__ import annotations

import math

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepResult
from parscale.server.models.heat import Boundary, HeatConduction
from parscale.server.models.material import PropertyLaw
from scipy.linalg.lapack import dgttrf, dgttrs

GAMMA = 1.0 + 1.0 / np.sqrt(2.0)
#: Step-size change limits per step, the safety factor, and 1 / (estimate's order + 1).
GROW, SHRINK, SAFETY, EXPONENT = 5.0, 0.2, 0.9, 0.5
#: The error estimate's factor for affine f (see ``Ros2Integrator._predict``), and the
#: predicted error norm above which a particle does not attempt the full coupling step.
PREDICT_FACTOR, PREDICT_LIMIT = (1.0 - 2.0 * GAMMA) / (2.0 * GAMMA), 1.0
#: The first step of a late particle is at least dt / MAX_SPLIT.
MAX_SPLIT = 100.0
#: Below this, the prediction without the solve (W^-1 damps: larger as a rule) is taken.
PROXY_LIMIT = 0.5
#: A particle fails when its step falls below this fraction of the coupling step.
MIN_STEP_FRACTION = 1e-10
#: Newton on ``rho H(T) = y`` stops when its remaining error is below this relative size.
NEWTON_TOLERANCE = 1e-14
#: Up to this many particles per block, W is factorised by LAPACK (``dgttrf``/``dgttrs``
#: on the block as one tridiagonal system), above by the vectorised Thomas sweep:
#: measured crossover ~350 at M = 20 (factor + 2 solves: LAPACK 14x faster at N = 10, 2x
#: slower at 1e3; whole ros2 at rtol 1e-6, CPU per particle-step, LAPACK / Thomas:
#: N = 100 19.8 / 27.9 us, 320 11.1 / 11.4 us, 500 9.6 / 8.4 us).
LAPACK_MAX = 320
#: Particles per block: the batch is stepped in blocks of this size (one block up to
#: 1.5 CHUNK) whose working set stays in the cache. Measured at N = 1e4 (CPU per
#: particle-step): 1024, 2048, 4096, 8192 cost 5.8, 5.2, 5.2, 5.3 us at rtol 1e-6 and
#: 2048, 4096, 1e4 2.07, 2.17, 2.53 us at rtol 1e-4.
CHUNK = 2048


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
        terms = model.surface_terms(radius, bc)
        self.q_const = terms.q_const
        if model.dirichlet:
            # Q_in = R k_{M-2} F'_{M-2} - R^3 v_{M-1} q_source
            self.q_scale = 0.5 * terms.face
        else:
            self.hA, self.rad = terms.hA, terms.rad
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
        #: rho c_p / 2 (its slope is q_2; the factor 1/2 is exact in the coefficients)
        self.cp_half = None if model.capacity_law is None else _Law(model.capacity_law,
                                                                    0.5 * mat.density)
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
        self._work: dict[str, tuple] = {}

    # -- buffers -------------------------------------------------------------------------
    def _buffers(self, n: int, pool: str = "full") -> dict[str, np.ndarray]:
        """Work arrays (M or M - 1, n), contiguous, over the start of a pool's buffers.

        The pools (``"full"``: a chunk, ``"sub"``: subsets of it) never alias and are kept
        between calls, so that steps do not touch freshly mapped memory.
        """
        cap, flat, work = self._work.get(pool, (0, None, None))
        if cap < n:
            m = self.m
            names = ("lam", "c", "d1", "ne", "q2", "U1", "U2", "T2", "Wd", "inv", "tmp",
                     "tmp2", "Tn", "yn", "y", "Tt", "sd1", "hf", "Tb", "iw")
            face = ("dT", "S", "F", "Wl", "Wu", "mult", "ftmp")
            flat = {name: (m, np.empty(m * n)) for name in names}
            flat.update({name: (m - 1, np.empty((m - 1) * n)) for name in face})
            cap, work = n, None
        if work is None or work["Tt"].shape[1] != n:
            work = {name: buf[:rows * n].reshape(rows, n) for name, (rows, buf) in flat.items()}
        self._work[pool] = (cap, flat, work)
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
    def _factor(self, Wd: np.ndarray, Wl: np.ndarray, Wu: np.ndarray, w: dict) -> None:
        """Factorise the tridiagonal W (M, n): LAPACK below :data:`LAPACK_MAX` particles."""
        w["lu"] = None
        if Wd.shape[1] <= LAPACK_MAX:
            self._lapack_factor(Wd, Wl, Wu, w)
        if w["lu"] is None:
            self._thomas_factor(Wd, Wl, Wu, w)

    def _solve(self, r: np.ndarray, Wu: np.ndarray, w: dict, out: np.ndarray | None = None
               ) -> np.ndarray:
        """Solve ``W x = r`` (r: (M, n)) into ``out`` (default: in place) with :meth:`_factor`."""
        out = r if out is None else out
        if w["lu"] is not None:
            return self._lapack_solve(r, w, out)
        return self._thomas_solve(r, Wu, w, out)

    @staticmethod
    def _lapack_factor(Wd: np.ndarray, Wl: np.ndarray, Wu: np.ndarray, w: dict) -> None:
        """``dgttrf`` of the whole batch as one tridiagonal system, particle after particle.

        The entries between particles are zero. Leaves ``w["lu"]`` None if LAPACK finds
        an exactly singular pivot (Thomas then); keeps W for :meth:`_lapack_solve`.
        """
        m, n = Wd.shape
        d = Wd.T.copy()
        dl = np.zeros((n, m))
        dl[:, :-1] = Wl.T
        du = np.zeros((n, m))
        du[:, :-1] = Wu.T
        dl, d, du, du2, ipiv, info = dgttrf(dl.reshape(-1)[:-1], d.reshape(-1),
                                            du.reshape(-1)[:-1], 1, 1, 1)
        if info == 0:
            w["lu"] = (dl, d, du, du2, ipiv, Wd, Wl, Wu)

    def _lapack_solve(self, r: np.ndarray, w: dict, out: np.ndarray) -> np.ndarray:
        """``dgttrs`` with :meth:`_lapack_factor`'s factors.

        A non-finite value in one particle could reach its neighbours through the zero
        entries between them (0 * inf); then this and later solves of the step use the
        Thomas sweep, which keeps particles apart.
        """
        dl, d, du, du2, ipiv, Wd, Wl, Wu = w["lu"]
        m, n = r.shape
        x, _ = dgttrs(dl, d, du, du2, ipiv, r.T.copy().reshape(-1, 1), overwrite_b=1)
        if not np.isfinite(x).all():
            w["lu"] = None
            self._thomas_factor(Wd, Wl, Wu, w)
            return self._thomas_solve(r, Wu, w, out)
        out[...] = x.reshape(n, m).T
        return out

    @staticmethod
    def _thomas_factor(Wd: np.ndarray, Wl: np.ndarray, Wu: np.ndarray, w: dict) -> None:
        """Thomas factorisation of the tridiagonal W: inverse pivots and multipliers.

        No pivoting: ``W = I - gamma h J`` tends to I as h shrinks, so a particle with a
        vanishing pivot (non-finite result) is cured by the step rejection.
        """
        inv, mult, piv = w["inv"], w["mult"], w["tmp2"][0]
        np.divide(1.0, Wd[0], out=inv[0])
        for i in range(1, Wd.shape[0]):
            mi = np.multiply(Wl[i - 1], inv[i - 1], out=mult[i - 1])
            np.multiply(mi, Wu[i - 1], out=piv)                  # W itself is kept
            np.subtract(Wd[i], piv, out=piv)
            np.divide(1.0, piv, out=inv[i])

    @staticmethod
    def _thomas_solve(r: np.ndarray, Wu: np.ndarray, w: dict, out: np.ndarray) -> np.ndarray:
        """Solve ``W x = r`` into ``out`` (may be ``r``) with :meth:`_thomas_factor`'s."""
        inv, mult, tmp = w["inv"], w["mult"], w["tmp2"][0]
        m = r.shape[0]
        if out is not r:
            out[0] = r[0]
        for i in range(1, m):
            np.multiply(mult[i - 1], out[i - 1], out=tmp)
            np.subtract(r[i], tmp, out=out[i])
        out[-1] *= inv[-1]
        for i in range(m - 2, -1, -1):
            np.multiply(Wu[i], out[i + 1], out=tmp)
            out[i] -= tmp
            out[i] *= inv[i]
        return out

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
    def _stage1(self, T: np.ndarray, batch: _Batch, h: np.ndarray, w: dict, counters: dict):
        """First stage of a step of size ``h`` (n,) from temperatures ``T`` (M, n).

        Factorises ``W`` (kept in ``w["Wd"]``, ``w["Wl"]``, ``w["Wu"]``), solves ``U_1``
        (in ``w["U1"]``) from ``h f(y_n)`` (kept in ``w["hf"]``; for :meth:`_predict`,
        :meth:`_shorten`). Also evaluates the heat-capacity law at
        ``T`` (``w["d1"]``, ``w["ne"]``, the Taylor coefficients). Returns the surface
        heat of the stage ``z_1`` (J, (n,)), ``dQ/dy`` at the surface node (W per unit
        of y, (n,)), that node's index and the surface flow at ``T`` (W, (n,)).
        """
        hs = h * batch.inv_r2
        cp = self.cp_law
        F = self._flows(T, w)
        scale = -GAMMA * hs
        if cp is not None:
            c = cp.value(T, w["c"])                              # rho c_p = q_1
            d1 = np.divide(1.0, c, out=w["d1"])                  # dT/dy
            q2 = self.cp_half.slope(T, w["q2"])                  # q_2 = rho c_p' / 2
            ne = np.multiply(q2, d1, out=w["ne"])
            ne *= d1                                             # T(y + u) = T + u d1 (1 - ne u)
            col = np.multiply(d1, scale, out=w["sd1"])
            if self.taylor is not None:
                self._taylor_coefficients(T, c, q2, w)
        else:
            col = scale
        U1 = w["U1"]
        hf, q1 = self._h_rhs(T, F, batch, h, hs, w, w["hf"])
        Wd, Wl, Wu, grad, node = self._assemble(T, batch, w, col, identity=True)
        if cp is not None:
            grad = grad * d1[node]                               # dQ/dy
        self._factor(Wd, Wl, Wu, w)
        self._solve(hf, Wu, w, out=U1)
        z1 = h * q1 + GAMMA * h * grad * U1[node]
        counters["rhs"] += h.size
        counters["jac"] += h.size
        if np.ndim(grad) == 0:
            grad = np.full(h.shape, grad)
        return z1, grad, node, q1

    def _predict(self, T: np.ndarray, w: dict) -> np.ndarray:
        """Predicted error norm (n,) of the step whose first stage :meth:`_stage1` left in ``w``.

        For an affine ``f`` the estimate is exactly ``(1 - 2 gamma) / (2 gamma)
        W^-1 (U_1 - h f(y_n))`` (``h J = (I - W) / gamma``), one more solve instead of
        the second stage; for the nonlinear scenes it differs by the stage's curvature
        terms. Uses ``w["U2"]``.
        """
        P = np.subtract(w["U1"], w["hf"], out=w["U2"])
        iw = self._weights(T, w)
        # without W^-1 (which damps, so this is larger as a rule): if even that is small,
        # no particle is late and the solve is skipped
        proxy = self._norm(np.multiply(P, iw, out=w["tmp"]), 1.0)
        proxy *= abs(PREDICT_FACTOR)
        if np.fmax.reduce(proxy) <= PROXY_LIMIT:
            w["predicted"] = proxy
            return proxy
        self._solve(P, w["Wu"], w)
        predicted = self._norm(P, iw)
        predicted *= abs(PREDICT_FACTOR)
        w["predicted"] = predicted
        return predicted

    def _weights(self, T: np.ndarray, w: dict) -> np.ndarray:
        """``dT/dy / (rtol T + atol)`` (M, n, 1/state units) into ``w["iw"]``.

        It turns a state error into its weighted size; needs :meth:`_stage1` at ``T``
        first (which leaves ``dT/dy``).
        """
        iw = np.multiply(T, self.solver.rtol, out=w["iw"])         # T > 0: |T| = T
        iw += self.solver.atol
        return np.divide(w["d1"] if self.cp_law is not None else 1.0, iw, out=iw)

    def _norm(self, err: np.ndarray, iw: np.ndarray | float) -> np.ndarray:
        """RMS over the nodes of ``err iw`` (n,), ``err`` a state error (M, n), overwritten."""
        if not isinstance(iw, float):
            err *= iw
        return np.sqrt(np.einsum("ij,ij->j", err, err) / err.shape[0])

    def _shorten(self, late: np.ndarray, dt: float, q1: np.ndarray, grad: np.ndarray,
                 node: int, run: _Run, w: dict, counters: dict) -> np.ndarray:
        """Redo :meth:`_stage1` with ``h = dt / k`` for the ``late`` columns (n,) bool.

        ``k`` is the fewest equal substeps with a predicted error norm within
        ``SAFETY^2 PREDICT_LIMIT`` (the norm goes as ``h^2``; at most :data:`MAX_SPLIT`),
        ``w["predicted"]`` the prediction. Everything but the factorisation carries over
        (kept by :meth:`_stage1`): ``W(h) = I + h / dt (W(dt) - I)``, ``h f`` is
        proportional to ``h``. The other columns get back exactly the same factorisation
        and ``U_1``.
        Sets ``run.h``; returns the stage's surface heat ``z_1`` (J, (n,)).
        """
        predicted = w["predicted"]
        k = np.ceil(np.sqrt(predicted[late] / PREDICT_LIMIT) / SAFETY)
        ratio = np.ones_like(predicted)
        ratio[late] = 1.0 / np.minimum(k, MAX_SPLIT)
        counters["predicted"] += int(late.sum())
        counters["jac"] += int(late.sum())
        Wd, Wl, Wu, U1 = w["Wd"], w["Wl"], w["Wu"], w["U1"]
        new = np.subtract(Wd, 1.0, out=w["tmp"])
        new *= ratio
        new += 1.0
        np.copyto(Wd, new, where=late)
        Wl *= ratio
        Wu *= ratio
        np.multiply(w["hf"], ratio, out=U1)
        self._factor(Wd, Wl, Wu, w)
        self._solve(U1, Wu, w)
        h = run.h
        h *= ratio
        return h * q1 + GAMMA * h * grad * U1[node]

    def _stage2(self, T: np.ndarray, y: np.ndarray | None, batch: _Batch, h: np.ndarray,
                z1: np.ndarray, grad: np.ndarray, node: int, w: dict, counters: dict):
        """Second stage and the step's result, after :meth:`_stage1` (state in ``w``).

        ``y`` is the state ``rho H(T)`` for a table heat-capacity law (else unused).
        Returns the new temperatures (a buffer of ``w``), the state change (M, n), the
        surface heat of the step (J, (n,)) and the error estimate (M, n, state units).
        """
        hs = h * batch.inv_r2
        gh = GAMMA * h
        cp = self.cp_law
        U1 = w["U1"]
        T2 = w["T2"]
        if cp is None:
            np.add(T, U1, out=T2)
        else:
            d1 = w["d1"]
            u = np.multiply(w["ne"], U1, out=w["tmp"])
            np.subtract(1.0, u, out=u)
            u *= U1
            u *= d1
            np.add(T, u, out=T2)
        F2 = self._flows(T2, w)
        U2 = w["U2"]
        hf2, q2_ = self._h_rhs(T2, F2, batch, h, hs, w, U2)
        hf2 -= U1
        hf2 -= U1
        self._solve(hf2, w["Wu"], w)
        z2 = h * q2_ - 2.0 * z1 + gh * grad * U2[node]
        dz = 1.5 * z1 + 0.5 * z2
        # error (U1 + U2) / 2 (in U2) and the change 3/2 U1 + 1/2 U2 = U1 + error (in U1)
        err = U2
        err += U1
        err *= 0.5
        dy = U1
        dy += err
        counters["rhs"] += h.size
        if cp is None:
            return np.add(T, dy, out=w["Tn"]), dy, dz, err
        T_new = self._inverse(T, y, dy, w)
        if self.model.dirichlet:
            T_new[-1] = T[-1]
        return T_new, dy, dz, err

    def _ros2(self, T: np.ndarray, y: np.ndarray | None, batch: _Batch, h: np.ndarray,
              w: dict, counters: dict):
        """One step of size ``h`` (n,) from ``T`` (M, n): :meth:`_stage1`, :meth:`_stage2`."""
        z1, grad, node, _ = self._stage1(T, batch, h, w, counters)
        return self._stage2(T, y, batch, h, z1, grad, node, w, counters)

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
        counters = {"steps": 0, "rejected": 0, "predicted": 0, "rhs": 0, "jac": 0, "iterations": 0}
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
        """Advance one chunk (T: (n, M)) by ``dt``; returns (T_new.T, Q_mean, ok).

        The first attempt (``h = dt`` for all) is predicted from its first stage
        (:meth:`_predict`): a particle whose predicted error norm exceeds
        :data:`PREDICT_LIMIT` does not finish it but starts with ``dt / k``, ``k`` the
        fewest equal substeps the prediction allows (counter ``predicted``), from the
        same first-stage work (:meth:`_rescaled`).
        """
        n = T.shape[0]
        w_full = self._buffers(n)
        Tt = w_full["Tt"]
        np.copyto(Tt, T.T)                                    # (M, n)
        table = self.cp_law is not None and self.taylor is None
        y = self.cp_law.integral(Tt, w_full["y"]) if table else None
        run = _Run(n, dt, Tt, y)
        # the first attempt, h = dt for all
        h = run.h
        with np.errstate(all="ignore"):
            z1, grad, node, q1 = self._stage1(Tt, batch, h, w_full, counters)
            late = self._predict(Tt, w_full) > PREDICT_LIMIT     # NaN: tried (and rejected)
            if late.any():
                z1 = self._shorten(late, dt, q1, grad, node, run, w_full, counters)
            T_new, dy, dz, err = self._stage2(Tt, y, batch, h, z1, grad, node, w_full,
                                              counters)
            norm = self._norm(err, w_full["iw"])
        valid = self.model.valid_rows(T_new.T) & np.isfinite(norm) & np.isfinite(dz)
        if not late.any() and valid.all() and (norm <= 1.0).all():
            counters["steps"] += n
            counters["iterations"] += 1
            return T_new.T, dz / dt, np.ones(n, bool)       # the common case: one step
        active = self._settle(run, run.rows, h.copy(), h.copy(), T_new, dy, dz, valid, norm,
                              counters, messages, offset)
        # the particles that need more steps, each with its own step size
        while active.size:
            w = self._buffers(active.size, "sub")
            Tb = np.take(Tt, active, axis=1, out=w["Tb"])
            yb = y[:, active] if table else None
            h_prev = run.h[active]
            hb = np.minimum(h_prev, dt - run.t[active])
            with np.errstate(all="ignore"):
                T_new, dy, dz, err = self._ros2(Tb, yb, batch.take(active), hb, w, counters)
                norm = self._norm(err, self._weights(Tb, w))
            valid = self.model.valid_rows(T_new.T) & np.isfinite(norm) & np.isfinite(dz)
            active = self._settle(run, active, hb, h_prev, T_new, dy, dz, valid, norm,
                                  counters, messages, offset)
        return Tt.T, run.z / dt, ~run.failed

    def _settle(self, run: _Run, idx: np.ndarray, hb: np.ndarray, h_prev: np.ndarray,
                T_new: np.ndarray, dy: np.ndarray, dz: np.ndarray, valid: np.ndarray,
                norm: np.ndarray, counters: dict, messages: list, offset: int) -> np.ndarray:
        """Accept or reject the steps ``hb`` of the rows ``idx``; the rows still going on.

        ``h_prev`` is the step size the rows had before ``hb`` was clipped to the end.
        """
        dt = run.dt
        accept = valid & (norm <= 1.0)
        every = accept.all()
        counters["steps"] += hb.size
        counters["iterations"] += 1
        counters["rejected"] += 0 if every else int(hb.size - np.count_nonzero(accept))
        with np.errstate(divide="ignore", invalid="ignore"):
            grow = np.maximum(norm, 1e-10)
            grow **= -EXPONENT
            grow *= SAFETY
            np.minimum(grow, GROW, out=grow)
            np.maximum(grow, SHRINK, out=grow)
        if not valid.all():
            grow[~valid] = 0.25
        h_next = np.multiply(hb, grow, out=grow)
        grown = accept & (hb < h_prev)           # clipped to the end: keep the longer step
        if grown.any():
            h_next[grown] = np.maximum(h_next[grown], h_prev[grown])
        at = slice(None) if idx is run.rows else idx   # every row: views, not gathers
        if every:
            run.Tt[:, at] = T_new
            if run.y is not None:
                run.y[:, at] += dy
            run.z[at] += dz
            run.t[at] += hb
        elif accept.any():
            acc = idx[accept]
            run.Tt[:, acc] = T_new[:, accept]
            if run.y is not None:
                run.y[:, acc] += dy[:, accept]
            run.z[acc] += dz[accept]
            run.t[acc] += hb[accept]
        run.h[at] = h_next
        steps = run.steps[at]
        steps += 1
        run.steps[at] = steps
        done = dt - run.t[at] <= 1e-12 * dt
        run.t[idx[done]] = dt
        stuck = ~done & ((h_next < MIN_STEP_FRACTION * dt) | (steps >= self.solver.max_steps))
        if stuck.any():
            for r in idx[stuck][:10]:
                messages.append(f"row {int(r) + offset}: ros2 found no acceptable step at "
                                f"t = {run.t[r]:.6g} s of {dt:.6g} s (step {run.h[r]:.3g} s "
                                f"after {int(run.steps[r])} steps)")
            run.failed[idx[stuck]] = True
            return idx[~done & ~stuck]
        return idx[~done]


class _Run:
    """Per-particle progress of one chunk through a coupling step (arrays of shape (n,))."""

    def __init__(self, n: int, dt: float, Tt: np.ndarray, y: np.ndarray | None) -> None:
        self.dt, self.Tt, self.y = dt, Tt, y
        self.rows = np.arange(n)
        self.z = np.zeros(n)                     # surface heat so far, J
        self.t = np.zeros(n)                     # time reached, s
        self.h = np.full(n, dt)                  # next step size, s
        self.steps = np.zeros(n, np.int64)
        self.failed = np.zeros(n, bool)
