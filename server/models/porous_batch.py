"""What the porous-particle model computes once per coupling step (see :mod:`.porous`).

:class:`StepStart` is what the step's constants depend on besides the boundary data;
:class:`PorousBatch` holds those constants for a batch of particles;
:class:`QuadratureGradient` is the gradient of the quadrature rates the Jacobian returns.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class StepStart:
    """What the constants of a coupling step depend on in a scene with a liquid phase.

    ``T`` (n, M) K, the temperatures, and ``C`` (n, M, K), the state concentrations
    (gas as amounts per m^3 of particle), at the start of the step.
    """

    T: np.ndarray
    C: np.ndarray


@dataclass
class PorousBatch:
    """Constants of one batch for one coupling step (see :meth:`PorousParticle.prepare`)."""

    radius: np.ndarray
    T_fixed: np.ndarray | None  # (n, M) K, isothermal scenes
    # (n, M-1, V) per-face conductance, W/K or m^3/s; spectral grid: (n, M, V), R times
    # the node conductivity or diffusivity, W/(m K) m or m^3/s
    conductance: np.ndarray
    inv_capacity: np.ndarray  # (n, M, V)
    volume: np.ndarray  # (n, M) node volumes, m^3
    surface_in: np.ndarray  # (n, V) constant part of the surface flow
    surface_coeff: np.ndarray  # (n, V) linear coefficient of the surface flow (<= 0)
    radiation: np.ndarray | None  # (n,) emissivity sigma A, W/K^4
    held: np.ndarray  # (n, V) values of held (Dirichlet) surface variables
    source: np.ndarray | None  # (n, M) volumetric heat source per node, W
    scale: np.ndarray | None = None  # (n, M, V) state -> potential (1/eps_g for wet gas)
    # scenes whose heat variable is an energy density (see PorousParticle.stores_energy):
    heat_offset: np.ndarray | None = None  # (n, M) beta_0 = sum_k c_k cp_k, J/(m^3 K)
    T_guess: np.ndarray | None = None  # (n, M) K, Newton's start (c_p(T)): T_0
    kirchhoff: np.ndarray | None = None  # (n, M) T_0 - T_ref, K (species heat capacities)
    kappa: np.ndarray | None = None  # (n, M) composition part of lambda, W/(m K)

    def take(self, rows: np.ndarray) -> PorousBatch:
        """The constants of a subset of the batch's particles."""
        return PorousBatch(
            **{
                f.name: None if (a := getattr(self, f.name)) is None else a[rows]
                for f in fields(self)
            }
        )


@dataclass
class QuadratureGradient:
    """The quadrature rates' gradient ``d q / d Y`` (n, M, V, n_quad), stored by its structure.

    The boundary flows (columns 0 and 2..) depend on the outermost nodes only (the two
    outermost of the finite volumes; every node on the spectral grid, whose surface node
    conducts to all), the reaction heat (column 1) on every node: ``rxn`` (n, M, V) is
    column 1, ``surface`` (n, k, V, n_quad) the other columns at the last k nodes (its
    column 1 is 0). The directional derivative then costs O(n (M V + k V q)), not
    O(n M V q), and the dense array is never built in a step.
    """

    rxn: np.ndarray
    surface: np.ndarray

    def directional(self, k: np.ndarray) -> np.ndarray:
        """``sum_{m, v} G[n, m, v, q] k[n, m, v]``: the quadratures' change along ``k``, (n, q)."""
        out = np.einsum("nmv,nmvq->nq", k[:, -self.surface.shape[1] :], self.surface)
        out[:, 1] += np.einsum("nmv,nmv->n", k, self.rxn)
        return out

    def dense(self) -> np.ndarray:
        """The whole gradient, (n, M, V, n_quad)."""
        n, m, v = self.rxn.shape
        G = np.zeros((n, m, v, self.surface.shape[-1]))
        G[:, -self.surface.shape[1] :] = self.surface
        G[..., 1] = self.rxn
        return G
