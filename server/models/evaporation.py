"""Evaporation of a pore liquid into the pore gas (drying), and condensation back.

A liquid species ``L`` (concentration ``c_L`` per m^3 of particle, does not move)
turns into a gas species ``V`` at the rate, per m^3 of particle (original
ParScale's phase-change model, with its bugs fixed)::

    r = k (c*(T) - c_V) g(c_L)              kmol/(m^3 s)
    c*(T) = p*(T) / (R T),  p*(T) = 133.32 * 10^(A - B / (C + T))   Pa, T in K (Antoine)
    dc*/dT = c* (B ln(10) / (C + T)^2 - 1/T)

``c_V`` is the vapour concentration in the pore gas (kmol per m^3 of gas), ``k`` a
rate constant in 1/s, ``R = 8314.4621 J/(kmol K)``. ``g`` is the ``c_minimum`` ramp
of :mod:`~parscale.server.models.kinetics` for an order-0 reactant: 1 above
``c_minimum``, ``c_L / c_minimum`` below it and 0 for ``c_L <= 0``, so evaporation
stops smoothly where the liquid is gone and a node without liquid does not condense
vapour (no nucleation; continued below zero, the ramp would make ``c_L = 0`` unstable
in a supersaturated gas). The liquid loses exactly the
moles the vapour gains (both per m^3 of particle; the original lost liquid at
``1/eps_g`` times the vapour gained), and the heat ``-dH_v r`` W/m^3 is released,
``dH_v`` the latent heat in J/kmol (default: the vapour's minus the liquid's
formation enthalpy). Pure diffusion: no Stefan flow, no cap at the total pressure.

Scene syntax (an array of tables, one per process)::

    [[evaporation]]
    liquid = "water_l"            # a phase = "liquid" species
    vapour = "water"              # the gas species it becomes
    antoine = [8.07131, 1730.63, -39.724]   # A, B, C (mmHg and K)
    k = 1e3                       # 1/s
    latent_heat = 4.07e7          # J/kmol (optional)
    c_minimum = 1e-6              # kmol/m^3 of particle (optional)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from parscale.server.config import Table, check_number, config_error
from parscale.server.models.kinetics import GAS_CONSTANT, order_term

#: Pa per mmHg in the Antoine law (the original's constant).
MMHG = 133.32
LN10 = math.log(10.0)


@dataclass(frozen=True)
class Evaporation:
    """One liquid -> vapour process, resolved to species indices (see module docstring).

    Attributes
    ----------
    name : str
    liquid, vapour : int
        Species indices (columns of ``C``) of the liquid and of its vapour.
    antoine : tuple of float
        A, B (K), C (K) with p* in mmHg.
    k : float
        Rate constant, 1/s.
    latent_heat : float
        dH_v, J/kmol (> 0 takes heat).
    c_minimum : float
        kmol/m^3 of particle: below it the rate ramps linearly to zero with c_L.

    """

    name: str
    liquid: int
    vapour: int
    antoine: tuple[float, float, float]
    k: float
    latent_heat: float
    c_minimum: float = 1e-6


def saturation_concentration(
    T: np.ndarray, A: float, B: float, C: float
) -> tuple[np.ndarray, np.ndarray]:
    """Saturation concentration ``c* = p*/(R T)`` (kmol/m^3) and ``dc*/dT`` (kmol/(m^3 K))."""
    T = np.asarray(T, dtype=float)
    arg = 1.0 / (C + T)
    c = (MMHG / GAS_CONSTANT) * np.power(10.0, A - B * arg) / T
    return c, c * (B * LN10 * arg * arg - 1.0 / T)


class EvaporationSet:
    """All evaporation processes of a scene, evaluated on the batch.

    Parameters
    ----------
    processes : sequence of Evaporation
    n_species : int
        K, the number of species (columns of ``C``).

    Attributes
    ----------
    nu : ndarray, shape (K, n_e)
        -1 for the liquid, +1 for the vapour of each process (per m^3 of particle).
    heat : ndarray, shape (n_e,)
        Heat released per kmol evaporated, ``-dH_v``, J/kmol.

    """

    def __init__(self, processes=(), n_species: int = 0) -> None:
        self.processes = tuple(processes)
        self.n_species = n_species
        self.nu = np.zeros((n_species, len(self.processes)))
        for j, p in enumerate(self.processes):
            self.nu[p.liquid, j] = -1.0
            self.nu[p.vapour, j] = 1.0
        self.heat = np.array([-p.latent_heat for p in self.processes])

    def __len__(self) -> int:
        """Number of processes."""
        return len(self.processes)

    def rates(self, T: np.ndarray, C: np.ndarray, derivatives: bool = False):
        """Rates ``r`` (n, M, n_e) in kmol/(m^3 s), optionally with derivatives.

        ``T`` (n, M) in K; ``C`` (n, M, K): gas per m^3 of pore gas, liquid per m^3
        of particle. Returns ``r`` alone, or ``(r, dr_dT, dr_dC)`` with shapes
        (n, M, n_e) and (n, M, n_e, K) when ``derivatives`` is true.
        """
        n_e = len(self.processes)
        q = np.empty((*T.shape, n_e))
        dT = np.empty((*T.shape, n_e)) if derivatives else None
        dC = np.zeros((*T.shape, n_e, self.n_species)) if derivatives else None
        for j, p in enumerate(self.processes):
            c_sat, dc_sat = saturation_concentration(T, *p.antoine)
            drive = c_sat - C[..., p.vapour]
            c_liquid = C[..., p.liquid]
            g, dg = order_term(np.maximum(c_liquid, 0.0), 0.0, p.c_minimum)
            dg = np.where(c_liquid > 0.0, dg, 0.0)
            q[..., j] = p.k * drive * g
            if derivatives:
                dT[..., j] = p.k * dc_sat * g
                dC[..., j, p.vapour] = -p.k * g
                dC[..., j, p.liquid] = p.k * drive * dg
        return (q, dT, dC) if derivatives else q


def read_evaporation(
    items, phases: dict[str, str], enthalpies: dict[str, float], key: str
) -> list[Evaporation]:
    """Read ``[[evaporation]]`` tables against the declared species (name -> phase)."""
    if not isinstance(items, list):
        raise config_error(
            key, f"expected an array of tables [[{key}]], got {type(items).__name__}"
        )
    index = {name: i for i, name in enumerate(phases)}
    out = []
    seen: set[str] = set()
    for n, item in enumerate(items):
        t = Table(item, f"{key}[{n}]")
        name = t.raw("name", f"e{n}")
        if not isinstance(name, str):
            raise config_error(t.key("name"), f"expected a string, got {name!r}")
        liquid = _species_name(t, "liquid", phases, "liquid")
        vapour = _species_name(t, "vapour", phases, "gas")
        if liquid in seen:
            raise config_error(
                t.key("liquid"),
                f"liquid {liquid!r} already evaporates in an earlier [[evaporation]] table",
            )
        seen.add(liquid)
        raw = t.raw("antoine")
        if not isinstance(raw, list) or len(raw) != 3:
            raise config_error(
                t.key("antoine"),
                f"expected [A, B, C] (p* = 133.32 * 10^(A - B/(C + T)) Pa), got {raw!r}",
            )
        antoine = tuple(check_number(t.key(f"antoine[{i}]"), v) for i, v in enumerate(raw))
        k = t.number("k", minimum=0.0)
        latent = t.number("latent_heat", enthalpies[vapour] - enthalpies[liquid])
        c_minimum = t.number("c_minimum", 1e-6, minimum=0.0, exclusive=True)
        t.done()
        out.append(Evaporation(name, index[liquid], index[vapour], antoine, k, latent, c_minimum))
    return out


def _species_name(t: Table, field: str, phases: dict[str, str], phase: str) -> str:
    name = t.raw(field)
    if name not in phases:
        raise config_error(t.key(field), f"unknown species {name!r}; declared: {', '.join(phases)}")
    if phases[name] != phase:
        of_phase = [s for s, p in phases.items() if p == phase]
        raise config_error(
            t.key(field),
            f"expected a {phase} species, got {name!r} "
            f"({phases[name]}); {phase} species: {', '.join(of_phase) or 'none'}",
        )
    return name
