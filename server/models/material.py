"""Material properties of a particle: constant, or a porous mixture of phases.

A porous particle is given as phases (solid, liquid, gas, ...) with volume
fractions summing to one. Like the original ParScale, conductivity and density
are volume-fraction averages of the phase values. The volumetric heat capacity
is the energy-consistent sum ``sum(eps_i rho_i c_i)``; the reported mixture heat
capacity is that divided by the mixture density (mass-weighted). The original
averaged ``c`` by volume fraction instead; the two agree when all phases share
one heat capacity.
"""

from __future__ import annotations

from dataclasses import dataclass

from parscale.server.config import Table, config_error

STEFAN_BOLTZMANN = 5.670374419e-8  # W/(m^2 K^4)


@dataclass(frozen=True)
class Phase:
    """One phase of a porous particle (SI units)."""

    name: str
    fraction: float
    density: float
    heat_capacity: float
    conductivity: float


@dataclass(frozen=True)
class Material:
    """Effective constant properties of the particle material.

    Attributes
    ----------
    density : float
        kg/m^3.
    heat_capacity : float
        J/(kg K).
    conductivity : float
        W/(m K).
    emissivity : float
        Surface emissivity in [0, 1]; 0 switches radiation off.
    phases : tuple of Phase
        The phases the values were averaged from (empty for a plain solid).

    """

    density: float
    heat_capacity: float
    conductivity: float
    emissivity: float = 0.0
    phases: tuple[Phase, ...] = ()

    @property
    def volumetric_heat_capacity(self) -> float:
        """Rho c_p in J/(m^3 K)."""
        return self.density * self.heat_capacity

    @property
    def diffusivity(self) -> float:
        """Thermal diffusivity lambda / (rho c_p) in m^2/s."""
        return self.conductivity / self.volumetric_heat_capacity

    @property
    def radiates(self) -> bool:
        """Whether the surface exchanges radiation."""
        return self.emissivity > 0.0

    @classmethod
    def from_table(cls, table: Table) -> Material:
        """Read ``[material]``: either the three constants or ``[material.phases.*]``."""
        emissivity = table.number("emissivity", 0.0, minimum=0.0, maximum=1.0)
        if table.has("phases"):
            for name in ("density", "heat_capacity", "conductivity"):
                if table.has(name):
                    raise config_error(table.key(name),
                                       "give either constant properties or phases, not both")
            material = cls._mixture(table.table("phases"), emissivity)
        else:
            material = cls(
                density=table.number("density", minimum=0.0, exclusive=True),
                heat_capacity=table.number("heat_capacity", minimum=0.0, exclusive=True),
                conductivity=table.number("conductivity", minimum=0.0, exclusive=True),
                emissivity=emissivity,
            )
        table.done()
        return material

    @classmethod
    def _mixture(cls, phases_table: Table, emissivity: float) -> Material:
        phases = []
        for name in phases_table.names():
            t = phases_table.table(name)
            phases.append(Phase(
                name=name,
                fraction=t.number("fraction", minimum=0.0, maximum=1.0),
                density=t.number("density", minimum=0.0),
                heat_capacity=t.number("heat_capacity", minimum=0.0),
                conductivity=t.number("conductivity", minimum=0.0),
            ))
            t.done()
        phases_table.done()
        if not phases:
            raise config_error(phases_table.key(""), "at least one phase is required")
        total = sum(p.fraction for p in phases)
        if abs(total - 1.0) > 1e-9:
            raise config_error(phases_table.key("fraction"),
                               f"phase fractions must sum to 1, got {total:.12g}")
        density = sum(p.fraction * p.density for p in phases)
        rho_c = sum(p.fraction * p.density * p.heat_capacity for p in phases)
        conductivity = sum(p.fraction * p.conductivity for p in phases)
        if density <= 0 or rho_c <= 0 or conductivity <= 0:
            raise config_error(phases_table.key(""),
                               "the averaged density, heat capacity and conductivity must be > 0")
        return cls(density=density, heat_capacity=rho_c / density, conductivity=conductivity,
                   emissivity=emissivity, phases=tuple(phases))
