"""Heterogeneous reaction networks: Arrhenius rates, reaction orders, grain models.

A network of any size over the scene's species (gas first, then solid). Reaction
``r`` proceeds at the rate (kmol per m^3 of particle per s)::

    q_r = f_r(X) * ( k_r(T)  prod_j g(c_j; n_rj)  -  k'_r(T) prod_j g(c_j; n'_rj) )
    k(T) = A T^beta exp(-E / (R T))              E in J/kmol, R = 8314.4621 J/(kmol K)

and species ``i`` is produced at ``sum_r nu_ir q_r``; the heat released is
``sum_r (-dH_r) q_r`` W/m^3. The reverse term is present only for reversible
reactions. Gas concentrations are per m^3 of pore gas, solid ones per m^3 of
particle (the original ParScale's convention).

``g(c; n)`` is ``c^n``, with the original's ``cMinimum`` ramp generalised: for
orders below one (whose ``c^n`` does not vanish, or has an infinite slope, at
``c = 0``) ``g`` is continued linearly to zero below ``c_minimum``, so a zero-order
reactant stops being consumed as it runs out and the rate stays differentiable.
For orders >= 1, ``g(c) = max(c, 0)^n`` (``c`` itself for order 1).

Grain models ``f(X)`` of the conversion ``X = 1 - c_s / c_s0`` of one solid:
``none`` 1, ``volumetric`` 1 - X, ``grainClassical`` (1 - X)^(2/3),
``randomPore`` (1 - X) sqrt(1 - psi0 ln(1 - X)), ``powerLaw`` (1 - X)^alpha.

Arrays: ``T`` (n, M) in K, ``C`` (n, M, K) in kmol/m^3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba.extending import register_jitable
from parscale.server.config import Table, config_error

GAS_CONSTANT = 8314.4621  # J/(kmol K)
GRAIN_MODELS = ("none", "volumetric", "grainClassical", "randomPore", "powerLaw")
#: Smallest 1 - X at which the slope of a grain model with an infinite slope at X = 1 is taken.
_GRAIN_FLOOR = 1e-9


@dataclass(frozen=True)
class Reaction:
    """One reaction, already resolved to species indices (see module docstring).

    Attributes
    ----------
    name : str
    nu : ndarray, shape (K,)
        Stoichiometric coefficients (< 0 consumed, > 0 produced).
    orders : ndarray, shape (K,)
        Forward reaction orders.
    A, beta, E : float
        Forward Arrhenius parameters (units of A follow the orders; E in J/kmol).
    reverse : tuple (A, beta, E, orders) or None
        Reverse Arrhenius parameters and orders, for reversible reactions.
    enthalpy : float
        Reaction enthalpy dH_r, J per kmol of reaction (< 0 exothermic).
    c_minimum : float
        kmol/m^3: below it, reactants of order < 1 ramp linearly to zero.
    grain : str
        One of :data:`GRAIN_MODELS`.
    grain_solid : int
        Species index whose conversion drives the grain model (-1 for ``none``).
    grain_c0 : float
        Reference (initial) concentration of that solid, kmol/m^3.
    grain_parameter : float
        psi0 (randomPore) or alpha (powerLaw).

    """

    name: str
    nu: np.ndarray
    orders: np.ndarray
    A: float
    beta: float
    E: float
    reverse: tuple[float, float, float, np.ndarray] | None
    enthalpy: float
    c_minimum: float
    grain: str = "none"
    grain_solid: int = -1
    grain_c0: float = 1.0
    grain_parameter: float = 0.0


# -- the laws, written once: numpy on arrays here, scalars in the compiled RODAS4 loop -----
# (``register_jitable``, as :mod:`~parscale.server.models.material` does; see
# :mod:`~parscale.server.integrators.rodas4_kernels`).
@register_jitable
def arrhenius_factor(T, E):
    """``exp(-E / (R T))`` for ``E != 0`` (the exponent as ``1 / (T (R / -E))``)."""
    return np.exp(1.0 / (T * (GAS_CONSTANT / -E)))


@register_jitable
def arrhenius_slope(k, T, beta, E):
    """``dk/dT = k (beta / T + E / (R T^2))`` of a rate constant ``k = A T^beta exp(-E/(R T))``."""
    return k * (beta / T + E / (GAS_CONSTANT * T * T))


@register_jitable
def order_power(c, order):
    """``g(c; order)`` and ``dg/dc`` for orders >= 1: ``c`` for order 1, else ``max(c, 0)^n``."""
    if order == 1.0:
        return c, 1.0
    cp = np.maximum(c, 0.0)
    if order == 2.0:
        return cp * cp, 2.0 * cp
    return cp**order, order * cp ** (order - 1.0)


def arrhenius(
    T: np.ndarray, A: float, beta: float, E: float, derivative: bool = True
) -> tuple[np.ndarray, np.ndarray | None]:
    """Rate constant ``A T^beta exp(-E/(R T))`` and its derivative ``dk/dT`` (None unless asked)."""
    k = np.full_like(T, A) if E == 0.0 else arrhenius_factor(T, E) * A
    if beta != 0.0:
        k = k * T**beta
    if not derivative:
        return k, None
    dk = arrhenius_slope(k, T, beta, E) if (beta or E) else np.zeros_like(T)
    return k, dk


def order_term(c: np.ndarray, order: float, c_minimum: float) -> tuple[np.ndarray, np.ndarray]:
    """``g(c; order)`` and ``dg/dc`` (see module docstring)."""
    if order == 1.0:
        return c, np.ones_like(c)
    if order < 1.0:
        lo = c < c_minimum
        cc = np.where(lo, c_minimum, c)
        g = cc**order if order != 0.0 else np.ones_like(c)
        dg = order * g / cc
        slope = c_minimum ** (order - 1.0)
        return np.where(lo, slope * c, g), np.where(lo, slope, dg)
    return order_power(c, order)


def grain_factor(u: np.ndarray, model: str, parameter: float) -> tuple[np.ndarray, np.ndarray]:
    """Grain model ``f`` as a function of ``u = 1 - X = c_s/c_s0`` and ``df/du``."""
    u = np.clip(u, 0.0, None)
    if model == "none":
        return np.ones_like(u), np.zeros_like(u)
    if model == "volumetric":
        return u, np.ones_like(u)
    us = np.maximum(u, _GRAIN_FLOOR)
    if model == "grainClassical":
        f = np.cbrt(u * u)
        return f, (2.0 / 3.0) * f / us
    if model == "powerLaw":
        f = u**parameter
        return f, parameter * us ** (parameter - 1.0)
    # randomPore: u sqrt(1 - psi0 ln u)
    s = np.sqrt(1.0 - parameter * np.log(us))
    f = np.where(u > 0, u * s, 0.0)
    return f, s - parameter / (2.0 * s)


class ReactionNetwork:
    """All reactions of a scene, evaluated on the batch.

    Parameters
    ----------
    reactions : sequence of Reaction
    n_species : int
        K, the number of species (columns of ``C``).

    """

    def __init__(self, reactions, n_species: int) -> None:
        self.reactions = tuple(reactions)
        self.n_species = n_species
        #: stoichiometric matrix, shape (K, n_reactions)
        self.nu = (
            np.stack([r.nu for r in self.reactions], axis=1)
            if self.reactions
            else np.zeros((n_species, 0))
        )
        #: reaction enthalpies dH_r, J/kmol, shape (n_reactions,)
        self.enthalpy = np.array([r.enthalpy for r in self.reactions])
        self.exothermic_heat = -self.enthalpy

    @property
    def n_reactions(self) -> int:
        """Number of reactions."""
        return len(self.reactions)

    def rates(self, T: np.ndarray, C: np.ndarray, derivatives: bool = False):
        """Reaction rates ``q`` (n, M, n_r) in kmol/(m^3 s), optionally with derivatives.

        Returns ``q`` alone, or ``(q, dq_dT, dq_dC)`` with shapes (n, M, n_r) and
        (n, M, n_r, K) when ``derivatives`` is true.
        """
        shape = T.shape
        n_r = self.n_reactions
        q = np.zeros((*shape, n_r))
        dT = np.zeros((*shape, n_r)) if derivatives else None
        dC = np.zeros((*shape, n_r, self.n_species)) if derivatives else None
        for j, r in enumerate(self.reactions):
            fwd = _mass_action(
                T,
                C,
                r.A,
                r.beta,
                r.E,
                r.orders,
                (r.nu < 0) | (r.orders > 0),
                r.c_minimum,
                derivatives,
            )
            if r.reverse is not None:
                A, beta, E, orders = r.reverse
                rev = _mass_action(
                    T, C, A, beta, E, orders, (r.nu > 0) | (orders > 0), r.c_minimum, derivatives
                )
                net = [a - b for a, b in zip(fwd, rev, strict=True)]
            else:
                net = list(fwd)
            if r.grain != "none":
                f, df = grain_factor(C[..., r.grain_solid] / r.grain_c0, r.grain, r.grain_parameter)
                if derivatives:
                    net[1] = net[1] * f
                    net[2] = net[2] * f[..., None]
                    net[2][..., r.grain_solid] += net[0] * df / r.grain_c0
                net[0] = net[0] * f
            q[..., j] = net[0]
            if derivatives:
                dT[..., j] = net[1]
                dC[..., j, :] = net[2]
        return (q, dT, dC) if derivatives else q


def _mass_action(T, C, A, beta, E, orders, involved, c_minimum, derivatives):
    """``k(T) prod_j g(c_j)`` over the ``involved`` species, and its derivatives if asked.

    Involved are the reactants and any species given an order: a zero-order reactant
    still ramps out below ``c_minimum``.
    """
    k, dk = arrhenius(T, A, beta, E, derivatives)
    active = np.flatnonzero(involved)
    terms = [order_term(C[..., i], float(orders[i]), c_minimum) for i in active]
    prod = np.multiply(k, terms[0][0]) if terms else k.copy()
    for g, _ in terms[1:]:
        prod *= g
    if not derivatives:
        return (prod,)
    dprod_dT = np.multiply(dk, terms[0][0]) if terms else dk.copy()
    for g, _ in terms[1:]:
        dprod_dT *= g
    dC = np.zeros((*T.shape, C.shape[-1]))
    for a, i in enumerate(active):
        d = k * terms[a][1]
        for b, (g, _) in enumerate(terms):
            if b != a:
                d = d * g
        dC[..., i] = d
    return prod, dprod_dT, dC


def read_reactions(
    items,
    species: list[str],
    solid: set[str],
    initial: dict[str, float],
    enthalpies: dict[str, float],
    key: str,
) -> list[Reaction]:
    """Read ``[[reactions]]`` tables against the declared species names."""
    if not isinstance(items, list):
        raise config_error(
            key, f"expected an array of tables [[{key}]], got {type(items).__name__}"
        )
    index = {name: i for i, name in enumerate(species)}
    out = []
    for n, item in enumerate(items):
        t = Table(item, f"{key}[{n}]")
        name = t.raw("name", f"r{n}")
        if not isinstance(name, str):
            raise config_error(t.key("name"), f"expected a string, got {name!r}")
        nu = _species_vector(t, "stoichiometry", index, required=True)
        if not np.any(nu):
            raise config_error(t.key("stoichiometry"), "expected at least one non-zero coefficient")
        default_orders = np.where(nu < 0, -nu, 0.0)
        orders = _species_vector(t, "orders", index, default=default_orders)
        if (orders < 0).any():
            raise config_error(t.key("orders"), "reaction orders must be >= 0")
        A = t.number("A", minimum=0.0)
        beta = t.number("beta", 0.0)
        E = t.number("E", 0.0, minimum=0.0)
        reverse = None
        if t.raw("reversible", False):
            rev_orders = _species_vector(
                t, "reverse_orders", index, default=np.where(nu > 0, nu, 0.0)
            )
            reverse = (
                t.number("reverse_A", minimum=0.0),
                t.number("reverse_beta", 0.0),
                t.number("reverse_E", 0.0, minimum=0.0),
                rev_orders,
            )
        if t.has("enthalpy"):
            dH = t.number("enthalpy")
        else:
            dH = float(sum(nu[index[s]] * h for s, h in enthalpies.items()))
        c_minimum = t.number("c_minimum", 1e-6, minimum=0.0, exclusive=True)
        grain = t.choice("grain_model", GRAIN_MODELS, "none")
        grain_solid, c0, parameter = -1, 1.0, 0.0
        if grain != "none":
            solid_name = t.raw("grain_solid", None)
            if solid_name is None:
                consumed = [s for s in species if s in solid and nu[index[s]] < 0]
                if len(consumed) != 1:
                    raise config_error(
                        t.key("grain_solid"),
                        "required: name the solid whose conversion drives "
                        f"the grain model (consumed solids: {consumed})",
                    )
                solid_name = consumed[0]
            if solid_name not in solid:
                raise config_error(
                    t.key("grain_solid"),
                    f"expected a solid species, got {solid_name!r}; solids: "
                    f"{', '.join(sorted(solid))}",
                )
            grain_solid, c0 = index[solid_name], initial[solid_name]
            if c0 <= 0:
                raise config_error(
                    t.key("grain_solid"),
                    f"solid {solid_name!r} needs an "
                    "initial concentration > 0 for its conversion to be defined",
                )
            if grain == "randomPore":
                parameter = t.number("psi0", minimum=0.0)
            elif grain == "powerLaw":
                parameter = t.number("alpha", minimum=0.0, exclusive=True)
        t.done()
        out.append(
            Reaction(
                name,
                nu,
                orders,
                A,
                beta,
                E,
                reverse,
                dH,
                c_minimum,
                grain,
                grain_solid,
                c0,
                parameter,
            )
        )
    return out


def _species_vector(
    t: Table,
    name: str,
    index: dict[str, int],
    *,
    required: bool = False,
    default: np.ndarray | None = None,
) -> np.ndarray:
    raw = t.raw(name, ... if required else None)
    if raw is None:
        return default
    sub = Table(raw, t.key(name))
    vec = np.zeros(len(index))
    for species in sub.names():
        if species not in index:
            sub.has(species)
            raise config_error(sub.key(species), f"unknown species; declared: {', '.join(index)}")
        vec[index[species]] = sub.number(species)
    sub.done()
    return vec
