"""The heat model (:mod:`~parscale.server.models.heat`) in the nodes x particles layout.

The same finite-volume heat equation as :class:`~parscale.server.models.heat.HeatConduction`,
with its property laws and its surface terms (:class:`~parscale.server.models.heat.SurfaceTerms`),
written for arrays of shape (M, n) (nodes first: every node's row over the particles is
contiguous) and evaluated into caller-owned work buffers, for the one-step methods that
step many particles at once (:mod:`~parscale.server.integrators.ros2`). Built by
:meth:`HeatConduction.node_major`.

State ``y``: the node temperatures, or with a heat-capacity law the node enthalpy
densities ``rho H(T_i)`` (J/m^3) as CVODE uses, so that the stored energy is a linear
invariant. With ``F'_i = (lambda_i + lambda_{i+1}) (T_{i+1} - T_i)`` (``T_{i+1} - T_i``
with a constant conductivity, whose ``2 lambda`` is folded into the coefficients)::

    dy_i/dt = (alpha_i F'_i - beta_i F'_{i-1}) / R^2 + q_source / c0 + [i = M-1] cs Q_in

Exact analytic Jacobian (:meth:`NodeMajorHeat.jacobian`): conduction with ``lambda(T)``
including the ``d lambda / dT`` terms, the heat-capacity law's ``dT/dy``, Robin ``h A``,
radiation ``4 eps sigma A T_s^3``, the held Dirichlet surface node. New temperatures are
solved from ``rho H(T) = y`` (:meth:`NodeMajorHeat.inverse`) to ``NEWTON_TOLERANCE``.

The work buffers ``w`` are a dict of arrays (M, n) or (M - 1, n) by name (see
``Ros2Integrator._buffers``): ``lam c d1 ne q2 tmp tmp2 Tn yn sd1`` and ``dT S F Wd Wl
Wu ftmp``; the methods below say which they fill.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from parscale.server.models.heat import Boundary, SurfaceTerms
from parscale.server.models.material import PropertyLaw

if TYPE_CHECKING:
    from parscale.server.models.heat import HeatConduction

#: Newton on ``rho H(T) = y`` stops when its remaining error is below this relative size.
NEWTON_TOLERANCE = 1e-14


class Law:
    """A property law evaluated into buffers (polynomials by Horner, tables by the law)."""

    def __init__(self, law: PropertyLaw, scale: float = 1.0) -> None:
        self.law = law
        self.scale = scale
        self.poly = law.kind == "polynomial"
        if self.poly:
            c = np.asarray(law.coefficients, float)
            self.value_c = scale * c
            self.slope_c = (
                scale * np.polynomial.polynomial.polyder(c) if c.size > 1 else np.zeros(1)
            )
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


class NodeMajorBatch:
    """Per-particle constants of one coupling step, arrays of shape (n,).

    ``surface`` is the heat model's surface law (:meth:`HeatConduction.surface_terms`);
    ``q_scale`` (Dirichlet) half the outer face's conductance per unit conductivity, m.
    """

    def __init__(self, model: HeatConduction, radius: np.ndarray, bc: Boundary, c0: float):
        self.radius = radius
        self.inv_r2 = 1.0 / (radius * radius)
        q_src = bc["q_source"]
        self.source = (q_src / c0) if np.any(q_src != 0.0) else None  # y units per s
        self.surface = model.surface_terms(radius, bc)
        if model.dirichlet:
            if self.surface.face is not None:  # (finite volumes)
                # Q_in = R k_{M-2} F'_{M-2} - R^3 v_{M-1} q_source
                self.q_scale = 0.5 * self.surface.face
        else:
            #: from the surface flow (W) to the surface node's dy/dt
            self.cs = 1.0 / (c0 * model.grid.volume[-1] * (radius * radius * radius))

    def take(self, rows: np.ndarray) -> NodeMajorBatch:
        """The constants of ``rows``."""
        out = object.__new__(NodeMajorBatch)
        for key, value in self.__dict__.items():
            out.__dict__[key] = (
                value[rows] if isinstance(value, np.ndarray | SurfaceTerms) else value
            )
        return out


def _absmax(x: np.ndarray) -> float:
    """``max |x|`` ignoring NaNs (NaN only if all are), without a temporary."""
    return float(max(-np.fmin.reduce(x, axis=None), np.fmax.reduce(x, axis=None)))


class NodeMajorHeat:
    """:class:`HeatConduction` in the nodes x particles layout (see the module docstring).

    Parameters
    ----------
    model : HeatConduction
        The heat model whose grid, material laws and surface terms this evaluates.

    """

    def __init__(self, model: HeatConduction) -> None:
        self._init_laws(model)
        mat = model.material
        k = 0.5 * model.face_unit  # (M-1,): face_area / (2 dxi)
        v = model.grid.volume
        # Phi_i = alpha_i F'_i - beta_i F'_{i-1}, F'_i = (lambda_i + lambda_{i+1})(T_{i+1} - T_i)
        # (times 1/R^2: dy/dt of the conduction); a constant lambda is folded in
        self.lam2 = 1.0 if self.lam_law is not None else 2.0 * mat.conductivity
        self.alpha = (self.lam2 * k / (v[:-1] * self.c0))[:, None]
        beta = self.lam2 * k / (v[1:] * self.c0)
        if model.dirichlet:
            beta[-1] = 0.0  # the held node does not change
        self.beta = beta[:, None]
        self.neg_beta = -self.beta

    def _init_laws(self, model: HeatConduction) -> None:
        """The model, its property laws as :class:`Law` and the state's scale ``c0``."""
        self.model = model
        self.dirichlet = model.dirichlet
        mat = model.material
        self.cp_law = None if model.capacity_law is None else Law(model.capacity_law, mat.density)
        #: rho c_p / 2 (its slope is q_2; the factor 1/2 is exact in the coefficients)
        self.cp_half = (
            None if model.capacity_law is None else Law(model.capacity_law, 0.5 * mat.density)
        )
        # y = rho H(T) (J/m^3) with a heat-capacity law, else T: c0 converts W/m^3 to dy/dt
        self.c0 = 1.0 if self.cp_law is not None else mat.volumetric_heat_capacity
        self.lam_law = None if model.conductivity_law is None else Law(model.conductivity_law)
        #: d lambda / dT when it is a constant (a linear law), else None
        self.lam_slope = None
        if self.lam_law is not None and self.lam_law.poly and self.lam_law.slope_c.size == 1:
            self.lam_slope = float(self.lam_law.slope_c[0])
        # the heat-capacity law's Taylor coefficients (see inverse): polynomials only
        self.taylor = None
        if self.cp_law is not None and self.cp_law.poly:
            c = self.cp_law.value_c  # rho c_p
            derivs, d = [], c
            for j in range(c.size):  # q_{j+1} = rho c_p^(j) / (j+1)!
                derivs.append(d / math.factorial(j + 1))
                d = np.polynomial.polynomial.polyder(d) if d.size > 1 else np.zeros(1)
            self.taylor = derivs  # coefficient polynomials of q_1..q_K
        self.cp_bound = None if self.cp_law is None else self.cp_law.curvature_bound()

    # -- the model in the nodes x particles layout -------------------------------------------
    def flows(self, T: np.ndarray, w: dict) -> np.ndarray:
        """``F'_i = (lambda_i + lambda_{i+1}) (T_{i+1} - T_i)`` (M-1, n); fills dT, S.

        With a constant conductivity, ``F' = T_{i+1} - T_i`` (``2 lambda`` is in alpha, beta).
        """
        dT = np.subtract(T[1:], T[:-1], out=w["dT"])
        if self.lam_law is None:
            return dT
        lam = self.lam_law.value(T, w["lam"])
        S = np.add(lam[1:], lam[:-1], out=w["S"])
        return np.multiply(S, dT, out=w["F"])

    def surface_flow(self, T: np.ndarray, F: np.ndarray, batch: NodeMajorBatch) -> np.ndarray:
        """Heat flow into each particle through its surface, W, (n,)."""
        if self.dirichlet:
            return batch.q_scale * self.lam2 * F[-1] + batch.surface.q_const
        return batch.surface.flow(T[-1])

    def h_rhs(self, T, F, batch, h, hs, w, out) -> tuple[np.ndarray, np.ndarray]:
        """``h f`` into ``out`` (M, n) and the surface flow (W, (n,)); ``hs = h / R^2``."""
        np.multiply(F, self.alpha, out=out[:-1])
        out[-1] = 0.0
        tmp = np.multiply(F, self.beta, out=w["ftmp"])
        out[1:] -= tmp
        out *= hs
        if batch.source is not None:
            add = h * batch.source
            if self.dirichlet:
                out[:-1] += add
            else:
                out += add
        q = self.surface_flow(T, F, batch)
        if not self.dirichlet:
            out[-1] += h * batch.cs * q
        return out, q

    def rhs(self, T: np.ndarray, batch: NodeMajorBatch, w: dict) -> tuple[np.ndarray, np.ndarray]:
        """``dy/dt`` (M, n) and the surface flow (W, (n,)) at temperatures ``T`` (M, n)."""
        F = self.flows(T, w)
        one = np.ones(T.shape[1])
        f, q = self.h_rhs(T, F, batch, one, batch.inv_r2, w, np.empty_like(T))
        return f, q

    def to_state(self, T: np.ndarray) -> np.ndarray:
        """The integrated state ``y`` of temperatures ``T``: T, or rho H(T) with a law."""
        return T.copy() if self.cp_law is None else self.cp_law.integral(T, np.empty_like(T))

    def prepare(self, radius: np.ndarray, bc: Boundary) -> NodeMajorBatch:
        """Per-particle constants of one coupling step (for :meth:`rhs`, :meth:`jacobian`)."""
        return NodeMajorBatch(self.model, radius, bc, self.c0)

    @property
    def table(self) -> bool:
        """Whether the state ``rho H(T)`` is kept beside T (a table heat-capacity law)."""
        return self.cp_law is not None and self.taylor is None

    def jacobian(
        self, T: np.ndarray, batch: NodeMajorBatch, w: dict
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tridiagonal ``J = df/dy`` at temperatures ``T`` (M, n), 1/s, and ``dQ/dy``.

        Returns diag (M, n), lower (M-1, n) (``lower[i - 1]`` couples row i to node
        i - 1), upper (M-1, n) (``upper[i]``: row i to node i + 1) and the surface flow's
        gradient (M, n), W per unit of y (nonzero at the outer one or two nodes).
        """
        col = batch.inv_r2
        d1 = np.ones_like(T)
        if self.cp_law is not None:
            d1 = np.divide(1.0, self.cp_law.value(T, w["c"]), out=w["d1"])
            col = np.multiply(d1, col, out=w["sd1"])
        self.flows(T, w)
        Wd, Wl, Wu, grad, node = self.assemble(T, batch, w, col, identity=False)
        G = np.zeros_like(T)
        G[node] = grad * d1[node]
        if self.dirichlet:  # Q_in also follows the held node (which never moves)
            lam = (
                self.lam_law.value(T[-2:], np.empty((2, T.shape[1])))
                if self.lam_law is not None
                else np.full((2, T.shape[1]), 0.5)
            )
            slope = (
                self.lam_law.slope(T[-2:], np.empty((2, T.shape[1])))
                if self.lam_law is not None
                else np.zeros((2, T.shape[1]))
            )
            b = lam[0] + lam[1] + slope[1] * (T[-1] - T[-2])
            G[-1] = batch.q_scale * self.lam2 * b * d1[-1]
        return Wd.copy(), Wl.copy(), Wu.copy(), G

    def assemble(
        self, T: np.ndarray, batch: NodeMajorBatch, w: dict, col: np.ndarray, identity: bool
    ):
        """``[I +] (R^2 J) diag(col)``: tridiagonal, in ``w["Wd"]``, ``w["Wl"]``, ``w["Wu"]``.

        ``col`` (M, n) or (n,) scales the columns: ``-gamma h / R^2 dT/dy`` gives the step's
        ``W``, ``dT/dy / R^2`` the Jacobian. Needs :meth:`flows` of ``T`` first. Also
        returns the surface flow's gradient ``dQ/dT_node`` (W/K) and ``node``.
        """
        model = self.model
        dT = w["dT"]
        if self.lam_law is not None:
            S = w["S"]
            if self.lam_slope is not None:  # a = s dT - S, b = s dT + S
                t = np.multiply(dT, self.lam_slope, out=w["ftmp"])
                a = np.subtract(t, S, out=w["Wl"])
                b = np.add(t, S, out=w["Wu"])
            else:
                dlam = self.lam_law.slope(T, w["tmp"])
                a = np.multiply(dlam[:-1], dT, out=w["Wl"])  # dF'_i/dT_i
                a -= S
                b = np.multiply(dlam[1:], dT, out=w["Wu"])  # dF'_i/dT_{i+1}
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
            grad = batch.surface.slope(T[-1])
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

    def column_scale(self, T: np.ndarray, scale: np.ndarray, w: dict) -> np.ndarray:
        """``scale dT/dy`` (M, n), or ``scale`` itself without a heat-capacity law.

        Evaluates the heat-capacity law at ``T``: ``w["c"]`` (rho c_p), ``w["d1"]``
        (dT/dy), ``w["q2"]``, ``w["ne"]`` (for :meth:`stage_temperature`) and the Taylor
        coefficients of :meth:`inverse`.
        """
        cp = self.cp_law
        if cp is None:
            return scale
        c = cp.value(T, w["c"])  # rho c_p = q_1
        d1 = np.divide(1.0, c, out=w["d1"])  # dT/dy
        q2 = self.cp_half.slope(T, w["q2"])  # q_2 = rho c_p' / 2
        ne = np.multiply(q2, d1, out=w["ne"])
        ne *= d1  # T(y + u) = T + u d1 (1 - ne u)
        col = np.multiply(d1, scale, out=w["sd1"])
        if self.taylor is not None:
            self._taylor_coefficients(T, c, q2, w)
        return col

    def stage_temperature(
        self, T: np.ndarray, U: np.ndarray, w: dict, out: np.ndarray
    ) -> np.ndarray:
        """``T(y + U)`` into ``out``: exact without a law, else its second-order expansion.

        Needs :meth:`column_scale` at ``T`` first; uses ``w["tmp"]``.
        """
        if self.cp_law is None:
            return np.add(T, U, out=out)
        u = np.multiply(w["ne"], U, out=w["tmp"])
        np.subtract(1.0, u, out=u)
        u *= U
        u *= w["d1"]
        return np.add(T, u, out=out)

    def new_temperature(
        self, T: np.ndarray, y: np.ndarray | None, dy: np.ndarray, w: dict
    ) -> np.ndarray:
        """The temperatures (a buffer of ``w``) of the state ``y + dy`` (``T`` at ``y``)."""
        if self.cp_law is None:
            return np.add(T, dy, out=w["Tn"])
        T_new = self.inverse(T, y, dy, w)
        if self.dirichlet:
            T_new[-1] = T[-1]
        return T_new

    # -- from the state back to temperatures ----------------------------------------------
    # -- from the state back to temperatures ----------------------------------------------
    def inverse(self, T: np.ndarray, y: np.ndarray | None, dy: np.ndarray, w: dict) -> np.ndarray:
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
            rate = (
                sum(k * qmax * dmax ** (k - 1) for k, qmax in enumerate(w["q_max"], 1) if k > 1)
                / w["q1_min"]
            )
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
        np.multiply(d, q[-1], out=r)  # P(d) by Horner, q[-1] a constant
        for qk in q[-2:0:-1]:
            r += qk
            r *= d
        r += q[0]
        r *= d
        r -= dy
        r *= d1
        d -= r

    def _inverse_columns(self, T: np.ndarray, dy: np.ndarray, w: dict) -> np.ndarray:
        """:meth:`inverse` with the convergence test per entry (NaN columns if not met)."""
        q, d1 = w["taylor_q"], w["d1"]
        d = self._guess(dy, w, np.empty_like(T))
        r = np.empty_like(T)
        converged = np.zeros(T.shape[1], bool)
        for _ in range(30):
            rate = (
                sum(k * np.abs(qk) * np.abs(d) ** (k - 1) for k, qk in enumerate(q, 1) if k > 1)
                / q[0]
            )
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

    def _taylor_coefficients(self, T: np.ndarray, c: np.ndarray, q2: np.ndarray, w: dict) -> None:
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
                q.append(Law._horner(p, T, w.setdefault(f"q{j + 1}", np.empty_like(T))))
        if not isinstance(q[-1], float):  # the top coefficient is a constant
            q.append(0.0)
        w["taylor_q"] = q
        w["q_max"] = [_absmax(qk) if not isinstance(qk, float) else abs(qk) for qk in q]
        w["q1_min"] = float(np.fmin.reduce(c, axis=None))
        w["T_min"] = float(np.fmin.reduce(T, axis=None))
