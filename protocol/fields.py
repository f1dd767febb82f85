"""The one table of per-particle field names, units and shapes.

Server, client, stand-alone runs and the protocol documentation all take their
names from here. Every field is float64 on the wire. ``shape`` is a rule:
``"n"`` is one value per particle, ``"n,M"`` one value per particle and node.
Heat flows are rates in W, positive into the particle.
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
        ``"n"`` (per particle) or ``"n,M"`` (per particle and radial node).
    doc : str
        One-line meaning.
    liggghts : str
        The matching LIGGGHTS / original ParScale per-atom name, or ``""``.

    """

    name: str
    unit: str
    shape: str
    doc: str
    liggghts: str = ""


def _table(*fields: Field) -> dict[str, Field]:
    table = {f.name: f for f in fields}
    if len(table) != len(fields):
        raise RuntimeError("duplicate field name in protocol table")
    return table


#: Boundary data a DEM client pushes each coupling step. A value, once sent,
#: holds until it is sent again (``T_reset`` acts once).
BOUNDARY_FIELDS: dict[str, Field] = _table(
    Field("T_fluid", "K", "n", "ambient fluid temperature for convection", "heatFluid"),
    Field("h_fluid", "W/(m^2 K)", "n", "convective heat-transfer coefficient", "heatTransCoeff"),
    Field("Q_contact", "W", "n", "contact-conduction heat flow, + into the particle", "heatFlux"),
    Field("Q_imposed", "W", "n", "extra imposed (Neumann) heat flow, + into the particle"),
    Field("T_wall", "K", "n", "imposed surface temperature (Dirichlet scenes only)"),
    Field("T_radiation", "K", "n", "radiation temperature of the surroundings"),
    Field("q_source", "W/m^3", "n", "uniform volumetric heat source in the particle"),
    Field("T_reset", "K", "n", "set every node to this value before the step (acts once)",
          "heatReset"),
)

#: Per-particle results a client may request.
OUTPUT_FIELDS: dict[str, Field] = _table(
    Field("T_surface", "K", "n", "surface-node temperature", "Temp"),
    Field("T_centre", "K", "n", "centre-node temperature", "TempMin"),
    Field("T_mean", "K", "n", "volume-average temperature", "heatAv"),
    Field("Q_surface", "W", "n", "mean heat flow into the particle over the last step",
          "heatFlux"),
    Field("energy", "J", "n", "stored thermal energy, sum of rho c_p V_i T_i"),
    Field("time", "s", "n", "the particle's own time"),
    Field("radius", "m", "n", "particle radius", "radius"),
    Field("T_profile", "K", "n,M", "temperature at every radial node, centre first"),
)
