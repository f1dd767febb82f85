"""The one table of per-particle field names, units and shapes.

Server, client, stand-alone runs and the protocol documentation all take their
names from here. Every field is float64 on the wire. ``shape`` is a rule:
``"n"`` is one value per particle, ``"n,M"`` one value per particle and node;
in scenes with species, ``"n,G"`` has one column per gas species, ``"n,S"`` one
per solid species and ``"n,K"`` one per species (gas first, then solid, in the
order the server's ``hello`` reply lists them), ``"n,M,K"`` one value per
particle, node and species. A per-gas-species input may also be sent with shape
(n,) when the scene has one gas species. Heat flows are rates in W, molar flows
in kmol/s, both positive into the particle; gas concentrations are per m^3 of
pore gas, solid ones per m^3 of particle.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Field:
    """One per-particle quantity.

    Attributes
    ----------
    name : str
        Name on the wire and in results files.
    unit : str
        SI unit.
    shape : str
        ``"n"`` (per particle), ``"n,M"`` (per particle and radial node), or a
        per-species rule ``"n,G"``, ``"n,S"``, ``"n,K"``, ``"n,M,K"``.
    doc : str
        One-line meaning.
    liggghts : str
        The matching LIGGGHTS / original ParScale per-atom name, or ``""``.
    role : str
        What the server does with the field beyond its name, or ``""``: ``"heat_flow"``
        is a heat flow (W, + into the particle) that every heat model adds to its
        surface flow (see :data:`HEAT_FLOWS`).
    surfaces : tuple of str
        Boundary fields: the surface kinds of heat scenes that hold the field (``flux``,
        ``dirichlet``); empty for fields that act once or belong to species.
    default : float
        Boundary fields held by a surface kind: the value a scene starts from unless it
        sets one (``[boundary]``).
    minimum, maximum : float or None
        Physical bounds of an input, in ``unit`` (None: none); a value outside is
        refused with the field and the ids. Inputs only (outputs leave them None).
    exclusive_minimum : bool
        Whether ``minimum`` itself is excluded (temperatures: > 0 K).

    """

    name: str
    unit: str
    shape: str
    doc: str
    liggghts: str = ""
    role: str = ""
    surfaces: tuple[str, ...] = ()
    default: float = 0.0
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False

    def bounds_text(self) -> str:
        """The bounds as text, e.g. ``"0 < T_fluid <= 1e+04 K"`` ("" without bounds)."""
        lower = (
            ""
            if self.minimum is None
            else f"{self.minimum:g} {'<' if self.exclusive_minimum else '<='} "
        )
        upper = "" if self.maximum is None else f" <= {self.maximum:g}"
        return f"{lower}{self.name}{upper} {self.unit}" if lower or upper else ""


def _table(*fields: Field) -> dict[str, Field]:
    table = {f.name: f for f in fields}
    if len(table) != len(fields):
        raise RuntimeError("duplicate field name in protocol table")
    return table


#: Radii a particle may have, m: 1 nm to 1 km (a ``radius`` outside is refused).
RADIUS_RANGE = (1e-9, 1e3)
#: Temperatures any input may have, K: above 0, at most 1e4 (above every boiling point).
T_MAX = 1e4
#: Bounds shared by several inputs (keyword arguments of :class:`Field`).
_KELVIN = {"minimum": 0.0, "maximum": T_MAX, "exclusive_minimum": True}
_HEAT_FLOW = {"minimum": -1e12, "maximum": 1e12}  # W
_CONCENTRATION = {"minimum": 0.0, "maximum": 1e5}  # kmol/m^3

#: Boundary data a DEM client pushes each coupling step. A value, once sent,
#: holds until it is sent again (``T_reset`` acts once).
BOUNDARY_FIELDS: dict[str, Field] = _table(
    Field(
        "T_fluid",
        "K",
        "n",
        "ambient fluid temperature for convection",
        "heatFluid",
        surfaces=("flux",),
        default=300.0,
        **_KELVIN,
    ),
    Field(
        "h_fluid",
        "W/(m^2 K)",
        "n",
        "convective heat-transfer coefficient",
        "heatTransCoeff",
        surfaces=("flux",),
        minimum=0.0,
        maximum=1e8,
    ),
    Field(
        "Q_contact",
        "W",
        "n",
        "contact-conduction heat flow, + into the particle",
        "heatFlux",
        role="heat_flow",
        surfaces=("flux",),
        **_HEAT_FLOW,
    ),
    Field(
        "Q_imposed",
        "W",
        "n",
        "extra imposed (Neumann) heat flow, + into the particle",
        role="heat_flow",
        surfaces=("flux",),
        **_HEAT_FLOW,
    ),
    Field(
        "T_wall",
        "K",
        "n",
        "imposed surface temperature (Dirichlet scenes only)",
        surfaces=("dirichlet",),
        default=300.0,
        **_KELVIN,
    ),
    Field(
        "T_radiation",
        "K",
        "n",
        "radiation temperature of the surroundings",
        surfaces=("flux",),
        default=300.0,
        **_KELVIN,
    ),
    Field(
        "q_source",
        "W/m^3",
        "n",
        "uniform volumetric heat source in the particle",
        surfaces=("flux", "dirichlet"),
        minimum=-1e15,
        maximum=1e15,
    ),
    Field(
        "T_reset",
        "K",
        "n",
        "set every node to this value before the step (acts once)",
        "heatReset",
        **_KELVIN,
    ),
    Field(
        "radius",
        "m",
        "n",
        f"set the particle radius ({RADIUS_RANGE[0]:g} .. "
        f"{RADIUS_RANGE[1]:g} m) now (acts once): "
        "profiles are remapped conservatively, material beyond a smaller radius leaves, a "
        "larger one adds surface material",
        "radius",
        minimum=RADIUS_RANGE[0],
        maximum=RADIUS_RANGE[1],
    ),
    Field(
        "c_fluid",
        "kmol/m^3",
        "n,G",
        "ambient concentration of each gas species",
        "<species>Fluid",
        **_CONCENTRATION,
    ),
    Field(
        "k_mass",
        "m/s",
        "n,G",
        "film mass-transfer coefficient of each gas species",
        "<species>TransCoeff",
        minimum=0.0,
        maximum=1e6,
    ),
    Field(
        "N_imposed",
        "kmol/s",
        "n,G",
        "imposed molar flow of each gas species, + into the particle",
        "<species>Flux",
        minimum=-1e6,
        maximum=1e6,
    ),
    Field(
        "c_wall",
        "kmol/m^3",
        "n,G",
        'held surface concentration (gas species declared surface = "dirichlet")',
        **_CONCENTRATION,
    ),
)

#: Initial values ``add`` takes (arrays of the request, not held boundary data).
INITIAL_FIELDS: dict[str, Field] = _table(
    Field("T_initial", "K", "n", "uniform initial temperature, or a profile (n,M)", **_KELVIN),
    Field(
        "c_initial",
        "kmol/m^3",
        "n,K",
        "initial concentrations, or profiles (n,M,K)",
        **_CONCENTRATION,
    ),
)

#: The boundary heat flows (W, + into the particle), in table order: the fields with
#: ``role="heat_flow"``. Every heat model adds their sum to its surface flow.
HEAT_FLOWS: tuple[str, ...] = tuple(
    f.name for f in BOUNDARY_FIELDS.values() if f.role == "heat_flow"
)

#: Shape rules of the per-species fields and the scene size they count.
SPECIES_SHAPES = {
    "n,G": "gas species",
    "n,S": "solid species",
    "n,K": "species",
    "n,M,K": "nodes x species",
}

#: Per-particle results a client may request.
OUTPUT_FIELDS: dict[str, Field] = _table(
    Field("T_surface", "K", "n", "surface-node temperature", "Temp"),
    Field("T_centre", "K", "n", "centre-node temperature", "TempMin"),
    Field("T_mean", "K", "n", "volume-average temperature", "heatAv"),
    Field("Q_surface", "W", "n", "mean heat flow into the particle over the last step", "heatFlux"),
    Field("energy", "J", "n", "stored thermal energy, sum of rho c_p V_i T_i"),
    Field("time", "s", "n", "the particle's own time"),
    Field("radius", "m", "n", "particle radius", "radius"),
    Field("T_profile", "K", "n,M", "temperature at every radial node, centre first"),
    Field(
        "E_resize",
        "J",
        "n",
        "energy added (+) or removed (-) by radius changes since the particle's previous step",
    ),
    Field(
        "N_resize",
        "kmol",
        "n,K",
        "moles of each species added (+) or removed (-) by radius "
        "changes since the particle's previous step",
    ),
    Field(
        "N_surface",
        "kmol/s",
        "n,G",
        "mean molar flow of each gas species into the particle over the last step",
    ),
    Field("Q_reaction", "W", "n", "mean heat released by reactions over the last step"),
    Field("conversion", "1", "n,S", "conversion 1 - mean c / c_initial of each solid species"),
    Field("c_mean", "kmol/m^3", "n,K", "volume-average concentration of each species"),
    Field("c_surface", "kmol/m^3", "n,K", "surface-node concentration of each species"),
    Field("c_profile", "kmol/m^3", "n,M,K", "concentration of every species at every node"),
)
