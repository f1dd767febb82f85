"""The reactive porous particle (:mod:`.porous`) on the spectral radial grid.

The same equations, discretised by the nodal Galerkin scheme of
:class:`~parscale.server.grid.SpectralGrid` (``grid.scheme = "spectral"``), as the heat
model of :mod:`.heat_spectral`: every variable is a polynomial of degree M - 1 in
``s = (r/R)^2`` through its node values, the node volumes (quadrature weights) are the
mass matrix, and conduction and diffusion of variable ``v`` take out of node ``i``::

    R sum_q D_qi a_q k_qv (D X_v)_q

(``D`` the differentiation matrix in s, ``a`` the grid's ``flux_weight``, ``X`` the
potentials as in :mod:`.porous`: T, c_g per m^3 of pore gas, c_s, c_l), where ``k_qv`` is
the conductivity or effective diffusivity at node q: ``lambda(T_q) + kappa_q`` for heat
(``kappa`` lagged per step, ``lambda(T)`` not), ``D_eff(T_0, eps_g,0)`` for a gas species,
at the temperatures and gas porosities of the step's start (the lags of the finite
volumes, at the nodes instead of the faces). Reactions, evaporation and sources act at
the nodes with the node volumes; the surface film, radiation and imposed flows act on the
surface node; a held (Dirichlet) variable's surface node takes what keeps it in balance.
The columns of ``D^T`` sum to zero (``D 1 = 0``), so the transport terms cancel in every
sum over the nodes and the energy and mole balances of :mod:`.porous` hold to round-off
for any coefficients.

One particle's Jacobian is no longer block tridiagonal: the V x V blocks of the reactions
on the node diagonal, and each variable coupled to itself at every other node through its
transport matrix ``R D^T diag(a k_v) D``. :meth:`SpectralPorousParticle.jacobian` returns
them as ``(diag, None, coupling, quadratures)``; the integrators factor the whole
(M V) x (M V) matrix per particle (:class:`~parscale.server.integrators.dense.DenseBlocks`)
and CVODE's band covers the particle.

A high-order polynomial does not follow a steep reaction front: where the finite volumes
win (measured in docs/verification.md), a scene should keep ``grid.scheme = "fv"``.
"""

from __future__ import annotations

import numpy as np
from parscale.server.grid import SpectralGrid
from parscale.server.models.porous import PorousParticle
from parscale.server.models.porous_batch import PorousBatch, QuadratureGradient

#: How far below zero, relative to the species' largest node value, a concentration of
#: the polynomial may go (see :meth:`SpectralPorousParticle.valid_rows`).
UNDERSHOOT = 0.2


def porous_particle(grid, chemistry, material, heat_surface="flux", c_floor=1e-9):
    """The porous model of the grid's scheme: :class:`PorousParticle` or the spectral one."""
    cls = SpectralPorousParticle if isinstance(grid, SpectralGrid) else PorousParticle
    return cls(grid, chemistry, material, heat_surface, c_floor)


class SpectralPorousParticle(PorousParticle):
    """:class:`~parscale.server.models.porous.PorousParticle` on a :class:`SpectralGrid`.

    Same parameters; ``batch.conductance`` holds ``R k`` per node and variable (n, M, V):
    W/K for heat (W/(m K) times m), m^3/s for gas, 0 for the species that do not move.
    """

    def __init__(self, grid: SpectralGrid, *args, **kwargs) -> None:
        super().__init__(grid, *args, **kwargs)
        #: the differentiation matrix in s and its transpose, (M, M)
        self._D = np.ascontiguousarray(grid.derivative)
        self._DT = np.ascontiguousarray(grid.derivative.T)
        #: the conduction form's weights at the nodes, (M, 1)
        self._a = grid.flux_weight[:, None]
        #: d/ds and its transpose on a particle's flattened state (M V,): one GEMM per
        #: batch instead of one small product per particle
        eye = np.eye(self.n_vars)
        self._D_flat = np.ascontiguousarray(np.kron(grid.derivative, eye).T)
        self._DT_flat = np.ascontiguousarray(np.kron(grid.derivative.T, eye).T)

    def valid_rows(self, Y: np.ndarray) -> np.ndarray:
        """Rows that are finite, with T > 0 and no concentration far below zero.

        A polynomial through a steep profile dips below zero between the steep part and
        the rest (an approximation error that shrinks with the nodes, not with the time
        step): a concentration may go down to ``-c_floor - UNDERSHOOT c_max``, ``c_max``
        the species' largest node value in the particle. The outputs clip at 0 as on the
        finite volumes.
        """
        Y = Y.reshape(Y.shape[0], self.n_nodes, self.n_vars)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(Y).all(axis=(1, 2))
            if self.heat:
                ok &= (Y[..., 0] > 0.0).all(axis=1)
            if self.n_species:
                C = Y[..., self.species]
                floor = -self.c_floor - UNDERSHOOT * np.maximum(C.max(axis=1), 0.0)
                ok &= (C >= floor[:, None, :]).all(axis=(1, 2))
        return ok

    @property
    def cvode_band(self) -> tuple[int, int]:
        """Every value of a particle couples to every other: the band is the particle."""
        width = self.width
        return width + self.n_quad - 1, width - 1

    def _conductance(
        self, radius: np.ndarray, T_start: np.ndarray, eps_gas: np.ndarray | None, thermal: dict
    ) -> np.ndarray:
        """``R k`` per node and variable (n, M, V); the conductivity law's factor in rhs."""
        n, m, v = radius.size, self.n_nodes, self.n_vars
        coef = np.zeros((n, m, v))
        R = radius[:, None]
        if self.heat:
            kappa = thermal.get("kappa")
            if self.conductivity_law is not None:
                coef[..., 0] = R  # times the node conductivity in rhs
            elif kappa is not None:
                coef[..., 0] = R * (self.material.conductivity + kappa)
                thermal.pop("kappa")
            else:
                coef[..., 0] = R * self.material.conductivity
        if self.n_gas:
            coef[..., self.gas] = R[..., None] * self.chemistry.effective_diffusivity(
                T_start, eps_gas
            )
        return coef

    def _coefficients(self, T: np.ndarray, batch: PorousBatch) -> np.ndarray:
        """``R k`` at the nodes now (n, M, V): the batch's, times lambda(T) + kappa for heat."""
        if self.conductivity_law is None:
            return batch.conductance
        coef = batch.conductance.copy()
        coef[..., 0] *= self._node_conductivity(T, batch)
        return coef

    def _add_transport(
        self, net: np.ndarray, X: np.ndarray, T: np.ndarray, batch: PorousBatch
    ) -> None:
        """Subtract ``R D^T (a k D X)`` of every variable from ``net`` (n, M, V)."""
        n = X.shape[0]
        G = (X.reshape(n, -1) @ self._D_flat).reshape(X.shape)  # (n, M, V): d/ds at the nodes
        G *= self._coefficients(T, batch)
        G *= self._a
        net -= (G.reshape(n, -1) @ self._DT_flat).reshape(X.shape)

    def _transport_matrices(self, T: np.ndarray, batch: PorousBatch):
        """``d (outflow_i) / d X_j`` per variable, (n, V, M, M), W/K or m^3/s.

        ``R D^T diag(a k_v) D``; with lambda(T) the heat's also carries
        ``R D_ji a_j lambda'(T_j) (D T)_j``.
        """
        w = self._coefficients(T, batch) * self._a  # (n, M, V)
        K = np.matmul(self._DT, w.transpose(0, 2, 1)[..., None] * self._D)  # (n, V, M, M)
        if self.conductivity_law is not None:
            slope = self.conductivity_law.derivative(T)  # (n, M)
            dT = np.matmul(T, self._DT)  # (D T)_j, (n, M)
            K[:, 0] += (
                self._DT * (batch.conductance[..., 0] * self._a[:, 0] * slope * dT)[:, None, :]
            )
        return K

    def jacobian(self, Y: np.ndarray, batch: PorousBatch, transport_diagonal: bool = False):
        """The Jacobian of :meth:`rhs` by its structure, and the quadratures' gradient.

        With ``transport_diagonal``, a fifth value: the transport's share of ``diag``'s
        diagonals, (n, M, V) (what the node blocks hold beyond the local terms).

        Returns
        -------
        diag : ndarray, shape (n, M, V, V)
            d f_i / d Y_i (reactions, the transport's own node, the surface terms).
        lower : None
            (no tridiagonal structure: the dense factorisation applies)
        coupling : ndarray, shape (n, V, M, M)
            d f_{i,v} / d Y_{j,v} for j != i (0 for j = i), the transport.
        quad : QuadratureGradient
            d quadrature rate / d Y; its boundary part spans every node (a held surface
            node's inflow is what its row conducts from all of them).

        """
        n, m, v = Y.shape
        T, X, diag, rxn_heat = self._local_jacobian(Y, batch)
        K = self._transport_matrices(T, batch)
        idx = np.arange(m)
        on_diag = diag.reshape(n, m, v * v)[:, :, :: v + 1]  # a view of the block diagonals
        own = np.negative(K[:, :, idx, idx].transpose(0, 2, 1))  # (n, M, V)
        on_diag += own
        coupling = np.negative(K, out=K)
        coupling[:, :, idx, idx] = 0.0
        quad = np.zeros((n, m, v, self.n_quad))
        d_surf = batch.surface_coeff.copy()
        if batch.radiation is not None:
            Ts = X[:, -1, 0]
            d_surf[:, 0] -= 4.0 * batch.radiation * Ts * Ts * Ts
        if self.any_held:
            for var in np.flatnonzero(self.held):
                # inflow = -(net of the surface node without boundary): its gradient
                col = 0 if self.heat and var == 0 else 2 + (var - int(self.heat))
                quad[:, -1, :, col] = -diag[:, -1, var, :]
                quad[:, :-1, var, col] = -coupling[:, var, -1, :-1]
        if self.heat and not self.held[0]:
            quad[:, -1, 0, 0] = d_surf[:, 0]
        for g in range(self.n_gas):
            var = self.gas.start + g
            if not self.held[var]:
                quad[:, -1, var, 2 + g] = d_surf[:, var]
        on_diag[:, -1] += d_surf
        if self.any_held:
            diag[:, -1, self.held, :] = 0.0
            coupling[:, self.held, -1, :] = 0.0
            own[:, -1, self.held] = 0.0
        diag *= batch.inv_capacity[..., None]
        coupling *= batch.inv_capacity.transpose(0, 2, 1)[..., None]
        own *= batch.inv_capacity
        sc = self._column_scale(T, batch)
        if sc is not None:  # d/dY = d/dX dX/dY: scale the columns
            diag *= sc[:, :, None, :]
            coupling *= sc.transpose(0, 2, 1)[:, :, None, :]
            rxn_heat *= sc
            quad *= sc[..., None]
            own *= sc
        out = (diag, None, coupling, QuadratureGradient(rxn_heat, quad))
        return (*out, own) if transport_diagonal else out
