"""Species of a porous particle and how gas species move through its pores.

Gas species live in the pore gas (concentration per m^3 of pore gas) and diffuse
with the effective diffusivity (original ParScale, paper Eq. 3)::

    D_eff = eps / (1/D_K + tau/D)     with Knudsen   D_K = (2/3) r_pore sqrt(8 R T / (pi M))
    D_eff = eps D / tau               without (no pore radius given)

Solid species (per m^3 of particle) do not move. Each gas species has its own
surface boundary: ``flux`` (film mass transfer ``k_mass 4 pi R^2 (c_fluid - c_s)``
plus an imposed molar flow ``N_imposed``, kmol/s, + into the particle) or
``dirichlet`` (surface concentration held at ``c_wall``).

Scene tables read here: ``[pores]`` and ``[species.<name>]``; see :func:`read_chemistry`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from parscale.server.config import Table, config_error
from parscale.server.models.kinetics import GAS_CONSTANT, ReactionNetwork, read_reactions

PHASES = ("gas", "solid")
SPECIES_SURFACE_KINDS = ("flux", "dirichlet")
#: Per-gas-species boundary fields and their defaults (kmol/m^3, m/s, kmol/s, kmol/m^3).
SPECIES_BOUNDARY_DEFAULTS = {"c_fluid": 0.0, "k_mass": 0.0, "N_imposed": 0.0, "c_wall": 0.0}


@dataclass(frozen=True)
class Species:
    """One species.

    Attributes
    ----------
    name, phase : str
    initial : float
        Initial concentration, kmol/m^3 (of pore gas for gas species).
    diffusivity : float
        Molecular diffusivity D, m^2/s (gas only).
    molar_mass : float
        kg/kmol (gas only; needed for Knudsen diffusion).
    enthalpy : float
        Formation enthalpy, J/kmol (reaction enthalpies default to sum nu_i H_i).
    surface : str
        ``"flux"`` or ``"dirichlet"`` (gas only).
    defaults : dict of str to float
        Default boundary values (gas only; see :data:`SPECIES_BOUNDARY_DEFAULTS`).

    """

    name: str
    phase: str
    initial: float
    diffusivity: float = 0.0
    molar_mass: float = 0.0
    enthalpy: float = 0.0
    surface: str = "flux"
    defaults: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class Pores:
    """Pore structure: porosity eps, tortuosity tau, optional pore radius (m) for Knudsen."""

    porosity: float
    tortuosity: float = 1.0
    pore_radius: float | None = None


@dataclass(frozen=True)
class Chemistry:
    """What a reactive scene adds to heat: species, pores and the reaction network.

    ``species`` are ordered gas first, then solid; this order is the column order of
    every per-species array on the wire and in results.
    """

    species: tuple[Species, ...]
    pores: Pores
    network: ReactionNetwork

    @property
    def gas(self) -> tuple[Species, ...]:
        """Gas species, in column order."""
        return tuple(s for s in self.species if s.phase == "gas")

    @property
    def solid(self) -> tuple[Species, ...]:
        """Solid species, in column order."""
        return tuple(s for s in self.species if s.phase == "solid")

    @property
    def names(self) -> tuple[str, ...]:
        """All species names in column order."""
        return tuple(s.name for s in self.species)

    def boundary_defaults(self, field: str) -> np.ndarray:
        """Default values of a per-gas-species boundary field, shape (G,)."""
        return np.array([dict(s.defaults)[field] for s in self.gas])

    def effective_diffusivity(self, T: np.ndarray) -> np.ndarray:
        """D_eff of every gas species at temperatures ``T`` (any shape), m^2/s, shape (..., G)."""
        eps, tau, r_pore = self.pores.porosity, self.pores.tortuosity, self.pores.pore_radius
        out = np.empty((*np.shape(T), len(self.gas)))
        for g, s in enumerate(self.gas):
            if r_pore is None:
                out[..., g] = eps * s.diffusivity / tau
            else:
                knudsen = (2.0 / 3.0) * r_pore * np.sqrt(
                    8.0 * GAS_CONSTANT * np.asarray(T) / (np.pi * s.molar_mass))
                out[..., g] = eps / (1.0 / knudsen + tau / s.diffusivity)
        return out


def read_chemistry(root: Table) -> Chemistry | None:
    """Read ``[pores]``, ``[species.*]`` and ``[[reactions]]``; None if no species are declared."""
    if not root.has("species"):
        for name in ("pores", "reactions"):
            if root.has(name):
                raise config_error(root.key(name), "needs [species.<name>] tables")
        return None
    table = root.table("species")
    declared = []
    for name in table.names():
        declared.append(_read_species(table.table(name), name))
    table.done()
    if not declared:
        raise config_error(table.key(""), "declare at least one [species.<name>] table")
    species = tuple([s for s in declared if s.phase == "gas"] +
                    [s for s in declared if s.phase == "solid"])
    has_gas = any(s.phase == "gas" for s in species)
    pores = None
    if root.has("pores") or has_gas:
        pt = root.table("pores")
        pores = Pores(porosity=pt.number("porosity", minimum=0.0, exclusive=True, maximum=1.0),
                      tortuosity=pt.number("tortuosity", 1.0, minimum=1.0),
                      pore_radius=pt.number("pore_radius", minimum=0.0, exclusive=True)
                      if pt.has("pore_radius") else None)
        pt.done()
        if pores.pore_radius is not None:
            for s in species:
                if s.phase == "gas" and s.molar_mass <= 0:
                    raise config_error(f"species.{s.name}.molar_mass", "required (> 0) for "
                                       "Knudsen diffusion, since pores.pore_radius is given")
    else:
        pores = Pores(porosity=1.0)
    names = [s.name for s in species]
    reactions = read_reactions(root.raw("reactions", []), names,
                               {s.name for s in species if s.phase == "solid"},
                               {s.name: s.initial for s in species},
                               {s.name: s.enthalpy for s in species}, root.key("reactions"))
    return Chemistry(species, pores, ReactionNetwork(reactions, len(species)))


def _read_species(t: Table, name: str) -> Species:
    phase = t.choice("phase", PHASES)
    initial = t.number("initial", 0.0, minimum=0.0)
    enthalpy = t.number("enthalpy", 0.0)
    if phase == "solid":
        for key in ("diffusivity", "molar_mass", "surface", *SPECIES_BOUNDARY_DEFAULTS):
            if t.has(key):
                raise config_error(t.key(key), "solid species do not move: no transport or "
                                   "surface boundary")
        t.done()
        return Species(name, phase, initial, enthalpy=enthalpy)
    diffusivity = t.number("diffusivity", minimum=0.0, exclusive=True)
    molar_mass = t.number("molar_mass", 0.0, minimum=0.0)
    surface = t.choice("surface", SPECIES_SURFACE_KINDS, "flux")
    defaults = {}
    for key, value in SPECIES_BOUNDARY_DEFAULTS.items():
        lower = None if key == "N_imposed" else 0.0
        defaults[key] = t.number(key, value, minimum=lower)
    t.done()
    return Species(name, phase, initial, diffusivity, molar_mass, enthalpy, surface,
                   tuple(defaults.items()))
