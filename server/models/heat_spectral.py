"""Transient heat conduction in a sphere (ParScale paper, Eq. 1) on the spectral grid.

    rho c_p dT/dt = div(lambda grad T) + q_source

discretised by the nodal Galerkin scheme of :class:`~parscale.server.grid.SpectralGrid`
(``grid.scheme = "spectral"``): polynomials of degree M - 1 in ``s = (r/R)^2`` on
Gauss-Lobatto nodes, the quadrature weights as a diagonal mass matrix. For node ``i``
with capacity ``C_i = rho c_p R^3 v_i``::

    C_i dT_i/dt = -R sum_q D_qi a_q lambda(T_q) (D T)_q + R^3 v_i q_source + [i = M-1] Q_in

(``D`` the differentiation matrix in s, ``a`` the grid's ``flux_weight``; with a constant
conductivity the conduction term is ``-R lambda (K T)_i``, ``K`` the grid's symmetric
``stiffness``). The columns of ``D^T`` sum to zero, so the conduction terms cancel in the
sum and the stored energy ``sum_i C_i T_i`` changes exactly by ``Q_in + q_source V``, for
any ``lambda(T)``. The surface flow ``Q_in`` is the finite-volume model's
(:class:`~parscale.server.models.heat.SurfaceTerms`: film, radiation, imposed and contact
heat flows act on the surface node); with a held surface node it is what that node's row
conducts, ``R sum_q D_{q,M-1} a_q lambda_q (D T)_q - R^3 v_{M-1} q_source``.

:class:`SpectralHeatConduction` has the interface of
:class:`~parscale.server.models.heat.HeatConduction` (CVODE, the exact propagator, the
lumped model and ``auto`` use it as they are; CVODE's band covers the whole particle);
:class:`SpectralNodeMajorHeat` is its nodes x particles form for ``ros2``, with a dense
Jacobian where the finite volumes have a tridiagonal one.
"""

from __future__ import annotations

import numpy as np
from parscale.server.grid import SpectralGrid
from parscale.server.models.heat import (
    Boundary,
    HeatBatch,
    HeatConduction,
    SurfaceTerms,
    cube,
)
from parscale.server.models.heat_nodemajor import NodeMajorBatch, NodeMajorHeat
from parscale.server.models.material import Material


def heat_conduction(grid, material: Material, surface: str) -> HeatConduction:
    """The heat model of the grid's scheme: finite volumes or :class:`SpectralHeatConduction`."""
    if isinstance(grid, SpectralGrid):
        return SpectralHeatConduction(grid, material, surface)
    return HeatConduction(grid, material, surface)


class SpectralHeatConduction(HeatConduction):
    """Batched heat conduction on a :class:`~parscale.server.grid.SpectralGrid`.

    Parameters
    ----------
    grid : SpectralGrid
        The spectral radial grid.
    material : Material
        Material properties (constant, or laws of temperature).
    surface : str
        ``"flux"`` or ``"dirichlet"``.

    """

    def __init__(self, grid: SpectralGrid, material: Material, surface: str) -> None:
        self.grid = grid
        self.material = material
        self.surface = surface
        self.dirichlet = surface == "dirichlet"
        self.radiates = material.radiates and not self.dirichlet
        #: capacity per R^3, J/(K m^3), shape (M,)
        self.capacity_unit = material.volumetric_heat_capacity * grid.volume
        #: conduction matrix per R at the reference conductivity, W/(K m), shape (M, M)
        self.stiffness_unit = material.conductivity * grid.stiffness
        self.conductivity_law = material.conductivity_law
        self.capacity_law = material.heat_capacity_law

    @property
    def cvode_band(self) -> tuple[int, int]:
        """Every node couples to every other: the band is the whole particle (M, M)."""
        return self.grid.nodes, self.grid.nodes

    def conduction(self, T: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Heat flow out of each node by conduction, W, shape (n, M): ``R K(T) T``."""
        if self.conductivity_law is None:
            flow = T @ self.stiffness_unit  # symmetric
        else:
            g = self.grid
            flow = T @ g.derivative.T  # (D T)_q per row
            flow *= self.conductivity_law(T)
            flow *= g.flux_weight
            flow = flow @ g.derivative
        flow *= radius[:, None]
        return flow

    def surface_row(self, radius: np.ndarray) -> np.ndarray:
        """Constant conductivity: the held node's conduction row, W/K, shape (n, M).

        ``Q_in = surface_row . T - R^3 v_{M-1} q_source`` with a held surface node.
        """
        return np.multiply.outer(radius, self.stiffness_unit[-1])

    def surface_terms(
        self, radius: np.ndarray, bc: Boundary, out: np.ndarray | None = None
    ) -> SurfaceTerms:
        """The surface heat law (see :meth:`HeatConduction.surface_terms`); ``face`` is None."""
        if self.dirichlet:
            q = np.multiply(cube(radius), -self.grid.volume[-1], out=out)
            q *= bc["q_source"]
            return SurfaceTerms(q, None, None, None)
        return super().surface_terms(radius, bc, out=out)

    def surface_flow(self, T: np.ndarray, radius: np.ndarray, bc: Boundary) -> np.ndarray:
        """Instantaneous heat flow into the particle through its surface, W, shape (n,)."""
        terms = self.surface_terms(radius, bc)
        if not self.dirichlet:
            return terms.flow(T[:, -1])
        return self.conduction(T, radius)[:, -1] + terms.q_const

    def prepare(self, radius: np.ndarray, bc: Boundary) -> HeatBatch:
        """Per-batch constants of the right-hand side, computed once per coupling step."""
        r3 = cube(radius)
        source = None
        if np.any(bc["q_source"] != 0.0):
            source = np.multiply.outer(r3 * bc["q_source"], self.grid.volume)
            if self.dirichlet:
                source[:, -1] = 0.0
        inv_capacity = (
            1.0 / np.multiply.outer(r3, self.grid.volume)  # -> d(rho H)/dt
            if self.capacity_law is not None
            else 1.0 / self.capacity(radius)
        )
        return HeatBatch(
            radius=radius,
            bc=bc,
            conductance=None,
            inv_capacity=inv_capacity,
            source=source,
            flow=None,
            surface=self.surface_terms(radius, bc),
        )

    def rhs_batch(
        self, T: np.ndarray, batch: HeatBatch, out: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``dy/dt`` (n, M) into ``out`` and the surface flow ``Q_in`` (W, (n,))."""
        flow = self.conduction(T, batch.radius)
        np.negative(flow, out=out)
        if batch.source is not None:
            out += batch.source
        if self.dirichlet:
            q_in = flow[:, -1] + batch.surface.q_const
            out[:, -1] = 0.0  # the held surface node does not change
        else:
            q_in = batch.surface.flow(T[:, -1])
            out[:, -1] += q_in
        out *= batch.inv_capacity
        return out, q_in

    def linear_system(self, radius: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Matrices of ``dT/dt = A T + B u`` (see :meth:`HeatConduction.linear_system`)."""
        if not self.is_linear:
            raise ValueError(
                "radiation or a temperature-dependent conductivity makes the "
                "heat equation nonlinear: no linear system"
            )
        m = self.n_nodes
        lap = np.multiply.outer(radius, self.stiffness_unit)  # (k, M, M), W/K
        inv_c = 1.0 / self.capacity(radius)
        B = np.zeros((radius.size, m, 2))
        B[:, :, 1] = 1.0 / self.material.volumetric_heat_capacity
        if self.dirichlet:
            lap[:, -1, :] = 0.0
            B[:, -1, 1] = 0.0
        else:
            lap[:, -1, -1] += self.grid.surface_area * radius**2 * h
            B[:, -1, 0] = inv_c[:, -1]
        return -lap * inv_c[:, :, None], B

    def face_conductance(self, T: np.ndarray, geometry: np.ndarray) -> np.ndarray:
        """Not defined on the spectral grid (no faces)."""
        raise TypeError("the spectral grid has no faces: use conduction()")

    def node_major(self) -> SpectralNodeMajorHeat:
        """The same model in the nodes x particles layout, for ``ros2``."""
        return SpectralNodeMajorHeat(self)


class SpectralNodeMajorHeat(NodeMajorHeat):
    """:class:`SpectralHeatConduction` in the nodes x particles layout (arrays (M, n)).

    The interface of :class:`~parscale.server.models.heat_nodemajor.NodeMajorHeat` that
    ``ros2`` uses; :meth:`assemble` returns a dense ``W`` of shape (n, M, M) (and None for
    the off-diagonals), the heat-capacity law's state handling is inherited. The
    "flows" are the conduction fluxes at the nodes, ``a_q lambda(T_q) (D T)_q`` (the
    temperatures themselves with a constant conductivity, folded into one matrix).
    """

    #: ``assemble`` returns a dense W (n, M, M)
    dense = True

    def __init__(self, model: SpectralHeatConduction) -> None:
        self._init_laws(model)
        g = model.grid
        m = g.nodes
        self.D = np.ascontiguousarray(g.derivative)
        self.a = g.flux_weight[:, None]
        #: -(1 / c0) V^-1 D^T: conduction fluxes at the nodes -> R^2 dy/dt
        self.spread = -(g.derivative.T / g.volume[:, None]) / self.c0
        #: the surface node's column of D: its conduction flow is R D_last . F
        self.d_last = np.ascontiguousarray(g.derivative[:, -1])
        if self.lam_law is None:
            #: R^2 dy/dt per K of the nodes (constant conductivity), (M, M)
            self.L = -(model.stiffness_unit / g.volume[:, None]) / self.c0
            self.q_row = np.ascontiguousarray(model.stiffness_unit[-1])  # W/(K m)
        if model.dirichlet:  # the held node does not change
            self.spread[-1] = 0.0
            if self.lam_law is None:
                self.L[-1] = 0.0
        self.identity = np.eye(m)

    @staticmethod
    def _buffer(w: dict, name: str, shape: tuple[int, ...]) -> np.ndarray:
        """A work array of ``w`` by name, (re)allocated to ``shape``."""
        buf = w.get(name)
        if buf is None or buf.shape != shape:
            buf = w[name] = np.empty(shape)
        return buf

    def flows(self, T: np.ndarray, w: dict) -> np.ndarray:
        """Conduction fluxes at the nodes ``a lambda(T) D T`` (M, n); ``T`` itself if constant.

        Fills ``w["lam"]`` and ``w["G"]`` (``D T``) with a law.
        """
        if self.lam_law is None:
            return T
        G = np.matmul(self.D, T, out=self._buffer(w, "G", T.shape))
        lam = self.lam_law.value(T, w["lam"])
        F = np.multiply(G, lam, out=self._buffer(w, "Fs", T.shape))
        F *= self.a
        return F

    def surface_flow(self, T: np.ndarray, F: np.ndarray, batch: NodeMajorBatch) -> np.ndarray:
        """Heat flow into each particle through its surface, W, (n,)."""
        if self.dirichlet:
            row = self.q_row if self.lam_law is None else self.d_last
            return batch.radius * (row @ F) + batch.surface.q_const
        return batch.surface.flow(T[-1])

    def h_rhs(self, T, F, batch, h, hs, w, out) -> tuple[np.ndarray, np.ndarray]:
        """``h f`` into ``out`` (M, n) and the surface flow (W, (n,)); ``hs = h / R^2``."""
        np.matmul(self.L if self.lam_law is None else self.spread, F, out=out)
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

    def _conduction_jacobian(self, T: np.ndarray, w: dict) -> tuple[np.ndarray, np.ndarray | None]:
        """``R^2 d(dy/dt)/dT`` of the conduction (n, M, M) and ``d(D^T F)_{M-1}/dT`` (n, M).

        Needs :meth:`flows` of ``T`` first. With ``lambda(T)``:
        ``dF/dT = diag(a lambda) D + diag(a lambda' D T)``.
        """
        n = T.shape[1]
        if self.lam_law is None:
            return np.broadcast_to(self.L, (n, *self.L.shape)), None
        lam, G = w["lam"], w["G"]
        dlam = self.lam_law.slope(T, w["tmp"])
        inner = (lam * self.a).T[:, :, None] * self.D[None]  # (n, M, M)
        diag = np.einsum("pii->pi", inner)
        diag += (dlam * G * self.a).T
        return np.matmul(self.spread, inner), np.einsum("q,pqj->pj", self.d_last, inner)

    def assemble(
        self, T: np.ndarray, batch: NodeMajorBatch, w: dict, col: np.ndarray, identity: bool
    ):
        """``[I +] (R^2 J) diag(col)``, dense, shape (n, M, M), in ``w["W"]``.

        ``col`` (M, n) or (n,) scales the columns (see ``NodeMajorHeat.assemble``). Needs
        :meth:`flows` of ``T`` first. Returns ``(W, None, None, grad, node)``: the surface
        flow's gradient ``dQ/dT`` (W/K) at ``node`` — the surface node (n,) for a flux
        scene, every node (M, n) with ``node = slice(None)`` for a held surface.
        """
        m, n = T.shape
        J, row = self._conduction_jacobian(T, w)
        W = self._buffer(w, "W", (n, m, m))
        scale = col.T[:, None, :] if col.ndim == 2 else col[:, None, None]
        np.multiply(J, scale, out=W)
        if self.dirichlet:
            node = slice(None)
            if row is None:
                grad = np.multiply.outer(self.q_row, batch.radius)
            else:
                grad = (row * batch.radius[:, None]).T
        else:
            node = m - 1
            grad = batch.surface.slope(T[-1])
            last = col[-1] if col.ndim == 2 else col
            W[:, -1, -1] += batch.cs * grad / batch.inv_r2 * last
        if identity:
            W += self.identity
        return W, None, None, grad, node

    def jacobian(self, T: np.ndarray, batch: NodeMajorBatch, w: dict):
        """Dense ``J = df/dy`` (n, M, M), 1/s, and ``dQ/dy`` (M, n), W per unit of y."""
        col = batch.inv_r2
        d1 = np.ones_like(T)
        if self.cp_law is not None:
            d1 = np.divide(1.0, self.cp_law.value(T, w["c"]), out=w["d1"])
            col = d1 * col
        self.flows(T, w)
        W, _, _, grad, node = self.assemble(T, batch, w, col, identity=False)
        G = np.zeros_like(T)
        G[node] = grad * d1[node]
        return W.copy(), G
