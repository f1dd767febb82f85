"""A scene: what kind of particles a server run holds, read from TOML and validated once.

Example::

    [grid]                    # optional: the defaults follow the kind of scene
    scheme = "spectral"       # "fv": vertex-centred finite volumes; "spectral": nodal
                              # Galerkin in (r/R)^2, at most 64 nodes. Default: "spectral"
                              # for linear heat scenes (constant properties, no
                              # radiation), "fv" for the others (DEFAULT_GRID below).
                              # Spectral wins for smooth profiles (heat, steady
                              # reactions); a moving reaction front (a solid used up, Wen's
                              # case) converges at second order only, and FV wins there at
                              # equal cost for moderate Thiele moduli (docs/verification.md).
                              # Scenes with a liquid phase (drying) need "fv"
    nodes = 12                # radial nodes, centre to surface; default 12 spectral, 20 fv

    [material]                # or [material.phases.<name>] tables
    density = 1000.0          # kg/m^3
    heat_capacity = 300.0     # J/(kg K), or a law of T as for the conductivity
    conductivity = 1.0        # W/(m K), or a law of T: { polynomial = [a0, a1, ...] }
                              # or { T = [...], value = [...] } (piecewise linear)
    emissivity = 0.0          # > 0 switches radiation on
    reference_temperature = 298.15  # K, only with species heat capacities: where the
                              # species, reaction and latent enthalpies apply

    [boundary]
    kind = "flux"             # "flux": convection + contact + imposed + radiation
                              # "dirichlet": imposed surface temperature T_wall
    T_fluid = 300.0           # defaults for the boundary fields, held until sent
    h_fluid = 100.0

    [solver]
    integrator = "auto"       # auto | exact | cvode | lumped | ros2 | rosenbrock (species)
    accuracy = 0.1            # K, optional: auto skips and lumps particles within it
    rtol = 1e-6
    atol = 1e-6               # K
    atol_concentration = 1e-10   # kmol/m^3 (scenes with species)
    accuracy_concentration = 1e-4  # kmol/m^3, scenes with species, optional (with accuracy
                              # if the scene has a heat equation): auto skips particles in
                              # equilibrium within both

A porous particle with species and reactions adds (``[material]`` optional: without it
the scene is isothermal; see :mod:`~parscale.server.models.species`,
:mod:`~parscale.server.models.kinetics` and, for properties that follow temperature
and composition, :mod:`~parscale.server.models.porous`)::

    [pores]
    porosity = 0.5
    tortuosity = 1.0
    pore_radius = 5e-8        # m, optional: Knudsen diffusion (needs molar_mass)

    [species.A]
    phase = "gas"             # gas | solid
    diffusivity = 2e-4        # m^2/s (molecular)
    molar_mass = 28.0         # kg/kmol
    initial = 0.0             # kmol/m^3 of pore gas
    surface = "flux"          # flux (film + imposed flow) | dirichlet (c_wall)
    c_fluid = 2.12e-3         # defaults for the per-species boundary fields
    k_mass = 10.0             # m/s
    diffusivity_exponent = 1.75   # optional: D (T / diffusivity_T_ref)^1.75, lagged per step
    diffusivity_T_ref = 300.0     # K

    [species.S]
    phase = "solid"
    initial = 14.1            # kmol/m^3 of particle
    core_radius = 1.0         # r/R inside which `initial` applies (any species)
    heat_capacity = 1.2e4     # J/(kmol K), optional (solid, liquid): rho c_p += c cp
    conductivity = 0.3        # W/(m K), optional: this solid's share of lambda at `initial`
                              # (a liquid's: its own lambda, times its volume fraction)

    [species.W]               # a liquid in the pores (drying): it fills part of them,
    phase = "liquid"          # eps_g = eps - c_W M_W / rho_W
    molar_mass = 18.0         # kg/kmol
    density = 998.0           # kg/m^3, the liquid's own
    initial = 20.0            # kmol/m^3 of particle

    [[evaporation]]           # W -> its vapour (a gas species), mole for mole
    liquid = "W"
    vapour = "H2O"
    antoine = [8.07131, 1730.63, -39.724]   # p* = 133.32 10^(A - B/(C + T)) Pa, T in K
    k = 1e5                   # 1/s: rate k (c*(T) - c_vapour) while liquid is left
    latent_heat = 4.07e7      # J/kmol

    [[reactions]]
    name = "r1"
    stoichiometry = { A = -0.5, S = -1.0 }
    orders = { A = 1.0, S = 0.0 }   # default: -nu of each reactant
    A = 2000.0                # k = A T^beta exp(-E / (R T))
    beta = 0.0
    E = 0.0                   # J/kmol
    enthalpy = 0.0            # J/kmol of reaction (default: sum nu_i H_i of the species)
    c_minimum = 1e-3          # kmol/m^3: orders < 1 ramp linearly to 0 below it
    grain_model = "none"      # none | volumetric | grainClassical | randomPore | powerLaw
    reversible = false        # true: reverse_A, reverse_beta, reverse_E, reverse_orders

Instead of resolved species, a scene may declare the reduced shrinking-core model
(film + ash-layer diffusion + surface reaction in series, exact in time; see
:mod:`~parscale.server.models.shrinking_core`), with or without ``[material]``
(with it, the reaction heat heats the particle)::

    [shrinking_core]
    gas = "O2"                # the reacting gas A (its boundary fields: c_fluid, k_mass)
    solid = "C"               # the solid B it consumes
    size = "unchanging"       # an ash layer grows; "shrinking": no ash, the radius follows
                              # the core (no D_e), and the server owns the radius
    b = 1.0                   # kmol B per kmol A
    rho_B = 20.0              # kmol/m^3 of B in the unreacted core
    D_e = 3e-6                # m^2/s, ash layer (size = "unchanging" only)
    k_s = 0.3                 # m/s, or A, beta, E (Arrhenius in the particle temperature)
    enthalpy = -3.9e8         # J per kmol A
    products = { CO2 = 1.0 }  # gas released per kmol A
    c_fluid = 0.01            # defaults of A's boundary fields
    k_mass = 0.5
"""

from __future__ import annotations

import copy
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from parscale.protocol.fields import BOUNDARY_FIELDS
from parscale.server.config import Table, config_error
from parscale.server.grid import SCHEMES, SpectralGrid, SphericalGrid, make_grid
from parscale.server.integrators import SELECTABLE, refusal
from parscale.server.models.material import Material
from parscale.server.models.shrinking_core import (
    SHRINKING_CORE_BOUNDARY,
    ShrinkingCore,
    read_shrinking_core,
)
from parscale.server.models.species import (
    SPECIES_BOUNDARY_DEFAULTS,
    Chemistry,
    read_chemistry,
)
from parscale.server.solver import SolverSpec

#: Most nodes of a spectral grid (its matrices are dense per particle).
SPECTRAL_MAX_NODES = 64
#: The radial scheme and node count a scene gets when ``[grid]`` leaves them out, by kind
#: of scene, from the work-precision benchmark (bench/bench_schemes.py,
#: docs/verification.md). Linear heat (the exact path): the spectral scheme reaches 1e-5 of
#: the temperature span at 10-12 nodes for Bi 0.01-100 at less cost than FV at 20 nodes.
#: Nonlinear heat (a law of T, radiation: ros2 and CVODE): far more accurate spectral
#: too, but at several times FV's cost per particle-step on its dense blocks, so FV.
#: Reaction and drying fronts converge at second order on either scheme, where FV costs
#: less, and a liquid needs FV.
DEFAULT_GRID = {
    "linear heat": ("spectral", 12),
    "nonlinear heat": ("fv", 20),
    "porous": ("fv", 20),
    "shrinking_core": ("fv", 20),
}
#: Nodes when a scene names a scheme other than its model's default and no node count.
DEFAULT_NODES = {"fv": 20, "spectral": 12}
SURFACE_KINDS = ("flux", "dirichlet")  # "isothermal" is set, never read


def held_defaults(kind: str) -> dict[str, float]:
    """The boundary fields a heat scene of surface ``kind`` holds, with their defaults.

    From the field table's ``surfaces`` and ``default`` columns, in table order.
    """
    return {f.name: f.default for f in BOUNDARY_FIELDS.values() if kind in f.surfaces}


#: Fields that may not be negative.
NON_NEGATIVE = frozenset({"h_fluid"})
#: Temperatures: must be > 0 K.
TEMPERATURES = frozenset({"T_fluid", "T_wall", "T_radiation", "T_reset"})
#: Fields that act once when sent and are not held.
ONCE = frozenset({"T_reset", "radius"})


@dataclass(frozen=True)
class BoundarySpec:
    """Surface boundary of every particle in the scene.

    Attributes
    ----------
    kind : str
        ``"flux"`` or ``"dirichlet"``.
    defaults : mapping of str to float
        Default value of each boundary field this kind accepts.

    """

    kind: str
    defaults: MappingProxyType

    @property
    def fields(self) -> tuple[str, ...]:
        """Boundary fields this scene accepts (``T_reset`` and ``radius`` always: they act once)."""
        return (*self.defaults, "T_reset", "radius")


@dataclass(frozen=True)
class Scene:
    """Validated scene.

    ``source`` is the mapping the scene was built from (a deep copy, as parsed from
    TOML); checkpoints write it back, so a restored server rebuilds the scene with
    :meth:`from_dict`. It takes no part in comparison.
    """

    grid: SphericalGrid | SpectralGrid
    material: Material | None
    boundary: BoundarySpec
    solver: SolverSpec = field(default_factory=SolverSpec)
    source: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)
    chemistry: Chemistry | None = None
    core: ShrinkingCore | None = None

    @property
    def is_linear(self) -> bool:
        """Whether the heat equation is linear and carries no resolved chemistry.

        Constant properties, no radiation; a shrinking core only adds a source to it.
        """
        return self.chemistry is None and _linear_heat(self.material, self.boundary)

    @property
    def gas_names(self) -> tuple[str, ...]:
        """Gas species, in the column order of the per-gas-species fields."""
        if self.chemistry is not None:
            return tuple(s.name for s in self.chemistry.gas)
        return self.core.gas_names if self.core is not None else ()

    @property
    def solid_names(self) -> tuple[str, ...]:
        """Solid species, in the column order of ``conversion``."""
        if self.chemistry is not None:
            return tuple(s.name for s in self.chemistry.solid)
        return (self.core.solid,) if self.core is not None else ()

    @property
    def liquid_names(self) -> tuple[str, ...]:
        """Liquid species (after gas and solid in the per-species columns)."""
        return tuple(s.name for s in self.chemistry.liquid) if self.chemistry else ()

    @property
    def model_name(self) -> str:
        """``heat``, ``porous`` (resolved species) or ``shrinking_core``."""
        return (
            "porous"
            if self.chemistry is not None
            else "shrinking_core"
            if self.core is not None
            else "heat"
        )

    @property
    def reactive(self) -> bool:
        """Whether the scene declares species (and so uses the porous-particle model)."""
        return self.chemistry is not None

    @property
    def boundary_fields(self) -> tuple[str, ...]:
        """Every boundary field the scene accepts (heat fields, T_reset, gas-species fields)."""
        if self.core is not None:
            return (*self.boundary.fields, *SHRINKING_CORE_BOUNDARY)
        gas = self.chemistry is not None and bool(self.chemistry.gas)
        return (*self.boundary.fields, *(SPECIES_BOUNDARY_DEFAULTS if gas else ()))

    @property
    def isothermal(self) -> bool:
        """Whether the scene has no heat equation (species or a core, no ``[material]``)."""
        return self.material is None

    @classmethod
    def from_dict(cls, data: dict[str, Any], path: str = "") -> Scene:
        """Build a scene from a parsed TOML mapping; ``path`` prefixes error keys."""
        root = Table(data, path)
        grid_t = root.table("grid", {})
        chemistry = read_chemistry(root)
        core = None
        if root.has("shrinking_core"):
            if chemistry is not None:
                raise config_error(
                    root.key("shrinking_core"),
                    "a scene has either resolved "
                    "species ([species], [[reactions]]) or a shrinking core, "
                    "not both",
                )
            core = read_shrinking_core(root.table("shrinking_core"))
        if (chemistry is not None or core is not None) and not root.has("material"):
            material = None  # isothermal: no heat equation
            boundary = _read_isothermal_boundary(root)
        else:
            material = Material.from_table(root.table("material"))
            boundary = _read_boundary(root.table("boundary", {}))
        default_scheme, default_nodes = DEFAULT_GRID[
            _grid_kind(chemistry, core, material, boundary)
        ]
        scheme = grid_t.choice("scheme", SCHEMES, default_scheme)
        nodes = grid_t.integer(
            "nodes",
            default_nodes if scheme == default_scheme else DEFAULT_NODES[scheme],
            minimum=3,
            maximum=512,
        )
        if scheme == "spectral" and nodes > SPECTRAL_MAX_NODES:
            raise config_error(
                grid_t.key("nodes"),
                f"grid.scheme = 'spectral' takes at most {SPECTRAL_MAX_NODES} nodes (dense "
                f"matrices; it converges long before), got {nodes}",
            )
        grid_t.done()
        if scheme == "spectral" and chemistry is not None and chemistry.liquid:
            raise config_error(
                grid_t.key("scheme"),
                "grid.scheme = 'spectral' does not serve scenes with a liquid phase: the "
                "drying front's gas porosity jumps by 1e3 across one node, which a "
                "polynomial does not follow (docs/models.md); use grid.scheme = 'fv'",
            )
        solver_t = root.table("solver", {})
        solver = SolverSpec(
            integrator=solver_t.choice("integrator", SELECTABLE, "auto"),
            rtol=solver_t.number("rtol", 1e-6, minimum=1e-14, maximum=1e-1),
            atol=solver_t.number("atol", 1e-6, minimum=0.0, exclusive=True),
            max_steps=solver_t.integer("max_steps", 10000, minimum=10),
            accuracy=solver_t.number("accuracy", None, minimum=0.0, exclusive=True)
            if solver_t.has("accuracy")
            else None,
            atol_concentration=solver_t.number(
                "atol_concentration", 1e-10, minimum=0.0, exclusive=True
            ),
            accuracy_concentration=solver_t.number(
                "accuracy_concentration", None, minimum=0.0, exclusive=True
            )
            if solver_t.has("accuracy_concentration")
            else None,
        )
        solver_t.done()
        root.done()
        scene = cls(
            make_grid(nodes, scheme),
            material,
            boundary,
            solver,
            copy.deepcopy(data),
            chemistry,
            core,
        )
        _check_integrator(scene, root.key("solver.integrator"))
        return scene

    @classmethod
    def from_file(cls, path: str | Path) -> Scene:
        """Read and validate a scene TOML file."""
        with open(path, "rb") as f:
            try:
                data = tomllib.load(f)
            except tomllib.TOMLDecodeError as exc:
                raise config_error(str(path), f"not valid TOML: {exc}") from None
        return cls.from_dict(data)


def _check_integrator(scene: Scene, key: str) -> None:
    """Refuse solver settings that cannot run the scene, saying what to use instead.

    What each integrator refuses is its own (:func:`parscale.server.integrators.refusal`);
    here are the rules of the scene's other keys.
    """
    solver, material = scene.solver, scene.material
    if solver.accuracy_concentration is not None and not scene.reactive:
        raise config_error(
            "solver.accuracy_concentration",
            "is for porous scenes with "
            "[species] tables; use solver.accuracy (K) in heat conduction",
        )
    reason = refusal(solver.integrator, scene)
    if reason is not None:
        raise config_error(key, reason)
    if scene.core is not None and material is None:
        return
    if (
        material is not None
        and material.reference_temperature is not None
        and not (scene.reactive and any(s.heat_capacity for s in scene.chemistry.species))
    ):
        raise config_error(
            "material.reference_temperature",
            "sets where species enthalpies "
            "apply when species carry heat capacities; this scene has none, "
            "remove it",
        )
    if not scene.reactive:
        return
    if material is None:
        for s in scene.chemistry.species:
            for name in ("heat_capacity", "conductivity"):
                if getattr(s, name):
                    raise config_error(
                        f"species.{s.name}.{name}",
                        "an isothermal scene (no [material]) has no heat equation; remove it",
                    )
    skipping = solver.accuracy is not None or solver.accuracy_concentration is not None
    if skipping and solver.integrator != "auto":
        raise config_error(
            key,
            "skipping particles in equilibrium (solver.accuracy, "
            "solver.accuracy_concentration) is done by 'auto'",
        )
    if material is None and solver.accuracy is not None:
        raise config_error(
            "solver.accuracy",
            "an isothermal scene (no [material]) has no "
            "temperatures to skip within; set solver.accuracy_concentration "
            "(kmol/m^3) alone",
        )
    if solver.accuracy is not None and solver.accuracy_concentration is None:
        raise config_error(
            "solver.accuracy_concentration",
            "a scene with species skips "
            "particles within solver.accuracy (K) and this (kmol/m^3); set "
            "both",
        )
    if (
        material is not None
        and solver.accuracy_concentration is not None
        and solver.accuracy is None
    ):
        raise config_error(
            "solver.accuracy",
            "a scene with species and a heat equation "
            "skips particles within this (K) and "
            "solver.accuracy_concentration; set both",
        )


def _read_isothermal_boundary(root: Table) -> BoundarySpec:
    """An isothermal scene has no heat boundary; only ``T_reset`` sets temperatures."""
    if root.has("boundary"):
        raise config_error(
            root.key("boundary"),
            "an isothermal scene (species or a shrinking "
            "core, no [material]) has no heat boundary; per-species boundaries "
            "go in [species.<name>] or [shrinking_core]",
        )
    return BoundarySpec(kind="isothermal", defaults=MappingProxyType({}))


def _read_boundary(table: Table) -> BoundarySpec:
    kind = table.choice("kind", SURFACE_KINDS, "flux")
    defaults = held_defaults(kind)
    for name in defaults:
        lower = 0.0 if name in NON_NEGATIVE else None
        exclusive = name in TEMPERATURES
        if name in TEMPERATURES:
            lower = 0.0
        defaults[name] = table.number(name, defaults[name], minimum=lower, exclusive=exclusive)
    for name in table.names():
        if name in BOUNDARY_FIELDS and name not in defaults and name != "kind":
            raise config_error(
                table.key(name),
                f"not a boundary field of a {kind!r} scene; accepted: {', '.join(defaults)}",
            )
    table.done()
    return BoundarySpec(kind=kind, defaults=MappingProxyType(defaults))


def _grid_kind(chemistry, core, material: Material | None, boundary) -> str:
    """The key of :data:`DEFAULT_GRID` for a scene being read."""
    if chemistry is not None:
        return "porous"
    if core is not None:
        return "shrinking_core"
    return "linear heat" if _linear_heat(material, boundary) else "nonlinear heat"


def _linear_heat(material: Material | None, boundary) -> bool:
    """Whether a heat equation is linear: constant properties, no radiation.

    A held (Dirichlet) surface radiates nothing.
    """
    return (
        material is not None
        and material.constant
        and not (boundary.kind == "flux" and material.radiates)
    )
