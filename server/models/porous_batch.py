"""What the porous-particle model computes once per coupling step (see :mod:`.porous`).

:class:`StepStart` is what the step's constants depend on besides the boundary data;
:class:`PorousBatch` holds those constants for a batch of particles.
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
    T_fixed: np.ndarray | None      # (n, M) K, isothermal scenes
    conductance: np.ndarray         # (n, M-1, V) per-face conductance, W/K or m^3/s
    inv_capacity: np.ndarray        # (n, M, V)
    volume: np.ndarray              # (n, M) node volumes, m^3
    surface_in: np.ndarray          # (n, V) constant part of the surface flow
    surface_coeff: np.ndarray       # (n, V) linear coefficient of the surface flow (<= 0)
    radiation: np.ndarray | None    # (n,) emissivity sigma A, W/K^4
    held: np.ndarray                # (n, V) values of held (Dirichlet) surface variables
    source: np.ndarray | None       # (n, M) volumetric heat source per node, W
    scale: np.ndarray | None = None  # (n, M, V) state -> potential (1/eps_g for wet gas)
    # scenes whose heat variable is an energy density (see PorousParticle.stores_energy):
    heat_offset: np.ndarray | None = None   # (n, M) beta_0 = sum_k c_k cp_k, J/(m^3 K)
    T_guess: np.ndarray | None = None       # (n, M) K, Newton's start (c_p(T)): T_0
    kirchhoff: np.ndarray | None = None     # (n, M) T_0 - T_ref, K (species heat capacities)
    kappa: np.ndarray | None = None         # (n, M) composition part of lambda, W/(m K)

    def take(self, rows: np.ndarray) -> PorousBatch:
        """The constants of a subset of the batch's particles."""
        return PorousBatch(**{f.name: None if (a := getattr(self, f.name)) is None else a[rows]
                              for f in fields(self)})
