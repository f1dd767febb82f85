"""Species of a porous particle and how gas species move through its pores.

Gas species live in the pore gas (concentration per m^3 of pore gas) and diffuse
with the effective diffusivity (original ParScale, paper Eq. 3)::

    D_eff = eps_g / (1/D_K + tau/D)   with Knudsen   D_K = (2/3) r_pore sqrt(8 R T / (pi M))
    D_eff = eps_g D / tau             without (no pore radius given)

Solid species (per m^3 of particle) do not move. Liquid species (per m^3 of
particle, with their own molar mass and density) do not move either, but fill
part of the pores: the gas porosity is ``eps_g = eps - sum_L c_L M_L / rho_L``,
floored at :data:`GAS_POROSITY_FLOOR` ``* eps`` for pores the liquid fills
completely, and enters gas storage and ``D_eff``. Liquids evaporate through
``[[evaporation]]`` processes (:mod:`~parscale.server.models.evaporation`).

Each gas species has its own surface boundary: ``flux`` (film mass transfer
``k_mass 4 pi R^2 (c_fluid - c_s)`` plus an imposed molar flow ``N_imposed``,
kmol/s, + into the particle) or ``dirichlet`` (surface concentration held at
``c_wall``).

Any species may start in a core only: ``core_radius = 0.5`` puts ``initial`` inside
r/R < 0.5 and nothing outside, each node getting the share of its shell inside.

Properties that follow the composition (optional; used by
:mod:`~parscale.server.models.porous` in scenes with ``[material]``):

* ``diffusivity_exponent = n`` with ``diffusivity_T_ref`` (gas): the molecular
  diffusivity is ``D (T / T_ref)^n``, taken at the face temperatures at the start
  of each coupling step (like the Knudsen diffusivity);
* ``heat_capacity`` (solid, liquid; J/(kmol K)): adds ``c cp`` to the node's
  volumetric heat capacity;
* ``conductivity`` (solid, liquid; W/(m K)): adds to the node's conductivity, a
  liquid's weighted by its volume fraction ``c M / rho`` (the original's
  eps-weighted average), a solid's scaled by its content relative to ``initial``
  (``conductivity`` is its share at ``initial``).

Gas species carry neither: their heat capacity per m^3 of particle is ~1e-3 of a
solid's, and counting it would need the enthalpy they carry by diffusion.

Scene tables read here: ``[pores]``, ``[species.<name>]`` and ``[[evaporation]]``;
see :func:`read_chemistry`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from parscale.server.config import Table, config_error
from parscale.server.models.evaporation import EvaporationSet, read_evaporation
from parscale.server.models.kinetics import GAS_CONSTANT, ReactionNetwork, read_reactions

PHASES = ("gas", "solid", "liquid")
#: Smallest gas porosity, as a fraction of the porosity, of pores a liquid fills.
GAS_POROSITY_FLOOR = 1e-3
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
        Initial concentration, kmol/m^3 (of pore gas for gas species, of particle
        for solid and liquid ones).
    diffusivity : float
        Molecular diffusivity D, m^2/s (gas only).
    molar_mass : float
        kg/kmol (gas: needed for Knudsen diffusion; liquid: for its volume).
    enthalpy : float
        Formation enthalpy, J/kmol (reaction enthalpies default to sum nu_i H_i).
    surface : str
        ``"flux"`` or ``"dirichlet"`` (gas only).
    defaults : dict of str to float
        Default boundary values (gas only; see :data:`SPECIES_BOUNDARY_DEFAULTS`).
    density : float
        The liquid's own density, kg/m^3 (liquid only).
    core_radius : float
        r/R inside which ``initial`` applies (1: everywhere).
    diffusivity_exponent, diffusivity_T_ref : float
        ``D(T) = diffusivity (T / diffusivity_T_ref)^diffusivity_exponent`` (gas;
        exponent 0: constant).
    heat_capacity : float
        J/(kmol K), the species' contribution to the heat capacity (solid, liquid).
    conductivity : float
        W/(m K), its phase's conductivity (liquid) or its share at ``initial`` (solid).

    """

    name: str
    phase: str
    initial: float
    diffusivity: float = 0.0
    molar_mass: float = 0.0
    enthalpy: float = 0.0
    surface: str = "flux"
    defaults: tuple[tuple[str, float], ...] = ()
    density: float = 0.0
    core_radius: float = 1.0
    diffusivity_exponent: float = 0.0
    diffusivity_T_ref: float = 1.0
    heat_capacity: float = 0.0
    conductivity: float = 0.0

    @property
    def conductivity_coefficient(self) -> float:
        """W/(m K) per kmol/m^3: the node conductivity's slope in this species' concentration."""
        if self.conductivity == 0.0:
            return 0.0
        if self.phase == "liquid":
            return self.conductivity * self.molar_volume
        return self.conductivity / self.initial

    @property
    def molar_volume(self) -> float:
        """Volume one kmol takes in the pores, m^3/kmol (liquid; 0 for other phases)."""
        return self.molar_mass / self.density if self.phase == "liquid" else 0.0


@dataclass(frozen=True)
class Pores:
    """Pore structure: porosity eps, tortuosity tau, optional pore radius (m) for Knudsen."""

    porosity: float
    tortuosity: float = 1.0
    pore_radius: float | None = None


@dataclass(frozen=True)
class Chemistry:
    """What a reactive scene adds to heat: species, pores, reactions and evaporation.

    ``species`` are ordered gas first, then solid, then liquid; this order is the
    column order of every per-species array on the wire and in results.
    """

    species: tuple[Species, ...]
    pores: Pores
    network: ReactionNetwork
    evaporation: EvaporationSet = field(default_factory=EvaporationSet)

    @property
    def liquid(self) -> tuple[Species, ...]:
        """Liquid species, in column order."""
        return tuple(s for s in self.species if s.phase == "liquid")

    @property
    def molar_volumes(self) -> np.ndarray:
        """Pore volume per kmol of each species, m^3/kmol (non-zero for liquids), (K,)."""
        return np.array([s.molar_volume for s in self.species])

    def gas_porosity(self, C: np.ndarray) -> np.ndarray:
        """Gas porosity ``max(eps - sum_L c_L M_L / rho_L, floor)`` of ``C`` (..., K), (...)."""
        eps = self.pores.porosity
        liquid = C @ self.molar_volumes if self.liquid else np.zeros(C.shape[:-1])
        return np.maximum(eps - liquid, GAS_POROSITY_FLOOR * eps)

    @property
    def heat_capacities(self) -> np.ndarray:
        """Heat capacity per kmol of each species' state concentration, J/(kmol K), (K,)."""
        return np.array([s.heat_capacity for s in self.species])

    @property
    def conductivity_coefficients(self) -> np.ndarray:
        """Conductivity per kmol/m^3 of each species, W/(m K) / (kmol/m^3), (K,)."""
        return np.array([s.conductivity_coefficient for s in self.species])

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

    def effective_diffusivity(
        self, T: np.ndarray, porosity: np.ndarray | None = None
    ) -> np.ndarray:
        """D_eff of every gas species, m^2/s, shape (..., G).

        At temperatures ``T`` (any shape, K) and gas porosities ``porosity`` (same
        shape; default the porosity of the dry pores).
        """
        tau, r_pore = self.pores.tortuosity, self.pores.pore_radius
        eps = self.pores.porosity if porosity is None else np.asarray(porosity)
        out = np.empty((*np.shape(T), len(self.gas)))
        for g, s in enumerate(self.gas):
            D = s.diffusivity
            if s.diffusivity_exponent != 0.0:
                D = D * (np.asarray(T) / s.diffusivity_T_ref) ** s.diffusivity_exponent
            if r_pore is None:
                out[..., g] = eps * D / tau
            else:
                knudsen = (
                    (2.0 / 3.0)
                    * r_pore
                    * np.sqrt(8.0 * GAS_CONSTANT * np.asarray(T) / (np.pi * s.molar_mass))
                )
                out[..., g] = eps / (1.0 / knudsen + tau / D)
        return out


def read_chemistry(root: Table) -> Chemistry | None:
    """Read ``[pores]``, ``[species.*]``, ``[[reactions]]`` and ``[[evaporation]]``.

    Returns None if no species are declared.
    """
    if not root.has("species"):
        for name in ("pores", "reactions", "evaporation"):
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
    species = tuple(s for phase in PHASES for s in declared if s.phase == phase)
    pores = None
    if root.has("pores") or any(s.phase != "solid" for s in species):
        pt = root.table("pores")
        pores = Pores(
            porosity=pt.number("porosity", minimum=0.0, exclusive=True, maximum=1.0),
            tortuosity=pt.number("tortuosity", 1.0, minimum=1.0),
            pore_radius=pt.number("pore_radius", minimum=0.0, exclusive=True)
            if pt.has("pore_radius")
            else None,
        )
        pt.done()
        if pores.pore_radius is not None:
            for s in species:
                if s.phase == "gas" and s.molar_mass <= 0:
                    raise config_error(
                        f"species.{s.name}.molar_mass",
                        "required (> 0) for Knudsen diffusion, since pores.pore_radius is given",
                    )
    else:
        pores = Pores(porosity=1.0)
    filled = sum(s.initial * s.molar_volume for s in species)
    if filled > pores.porosity:
        raise config_error(
            table.key([s.name for s in species if s.phase == "liquid"][-1]),
            f"the liquids' initial volume fraction {filled:.6g} exceeds "
            f"pores.porosity = {pores.porosity:g}",
        )
    names = [s.name for s in species]
    reactions = read_reactions(
        root.raw("reactions", []),
        names,
        {s.name for s in species if s.phase == "solid"},
        {s.name: s.initial for s in species},
        {s.name: s.enthalpy for s in species},
        root.key("reactions"),
    )
    evaporation = read_evaporation(
        root.raw("evaporation", []),
        {s.name: s.phase for s in species},
        {s.name: s.enthalpy for s in species},
        root.key("evaporation"),
    )
    return Chemistry(
        species,
        pores,
        ReactionNetwork(reactions, len(species)),
        EvaporationSet(evaporation, len(species)),
    )


def _read_species(t: Table, name: str) -> Species:
    phase = t.choice("phase", PHASES)
    initial = t.number("initial", 0.0, minimum=0.0)
    enthalpy = t.number("enthalpy", 0.0)
    core = t.number("core_radius", 1.0, minimum=0.0, exclusive=True, maximum=1.0)
    if phase != "gas":
        fixed = (
            "diffusivity",
            "diffusivity_exponent",
            "diffusivity_T_ref",
            "surface",
            *SPECIES_BOUNDARY_DEFAULTS,
        )
        for key in ("molar_mass", *fixed) if phase == "solid" else fixed:
            if t.has(key):
                raise config_error(
                    t.key(key), f"{phase} species do not move: no transport or surface boundary"
                )
        thermal = {
            "heat_capacity": t.number("heat_capacity", 0.0, minimum=0.0),
            "conductivity": t.number("conductivity", 0.0, minimum=0.0),
        }
        if phase == "solid" and thermal["conductivity"] > 0.0 and initial == 0.0:
            raise config_error(
                t.key("conductivity"),
                "a solid's conductivity is its share at "
                "`initial`, which is 0 here; give initial > 0",
            )
    else:
        for key in ("heat_capacity", "conductivity"):
            if t.has(key):
                raise config_error(
                    t.key(key),
                    "gas species carry no heat capacity or "
                    "conductivity of their own (the material's include the "
                    "pore gas); give them to solid or liquid species",
                )
    if phase == "solid":
        t.done()
        return Species(name, phase, initial, enthalpy=enthalpy, core_radius=core, **thermal)
    if phase == "liquid":
        molar_mass = t.number("molar_mass", minimum=0.0, exclusive=True)
        density = t.number("density", minimum=0.0, exclusive=True)
        t.done()
        return Species(
            name,
            phase,
            initial,
            molar_mass=molar_mass,
            enthalpy=enthalpy,
            density=density,
            core_radius=core,
            **thermal,
        )
    diffusivity = t.number("diffusivity", minimum=0.0, exclusive=True)
    molar_mass = t.number("molar_mass", 0.0, minimum=0.0)
    surface = t.choice("surface", SPECIES_SURFACE_KINDS, "flux")
    exponent, T_ref = 0.0, 1.0
    if t.has("diffusivity_exponent"):
        exponent = t.number("diffusivity_exponent", minimum=-5.0, maximum=5.0)
        T_ref = t.number("diffusivity_T_ref", minimum=0.0, exclusive=True)
    elif t.has("diffusivity_T_ref"):
        raise config_error(
            t.key("diffusivity_T_ref"),
            "only with diffusivity_exponent "
            "(D(T) = diffusivity (T / diffusivity_T_ref)^diffusivity_exponent)",
        )
    defaults = {}
    for key, value in SPECIES_BOUNDARY_DEFAULTS.items():
        lower = None if key == "N_imposed" else 0.0
        defaults[key] = t.number(key, value, minimum=lower)
    t.done()
    return Species(
        name,
        phase,
        initial,
        diffusivity,
        molar_mass,
        enthalpy,
        surface,
        tuple(defaults.items()),
        core_radius=core,
        diffusivity_exponent=exponent,
        diffusivity_T_ref=T_ref,
    )
