"""A reactive porous particle: heat, gas species in the pores, solids, liquids, reactions.

Per unit particle volume, on the vertex-centred finite-volume grid of
:mod:`~parscale.server.grid` (ParScale paper Eqs. 1-4, solved as one system)::

    rho c_p dT/dt  = div(lambda grad T)    + sum_r (-dH_r) q_r + q_source     (heat, optional)
    eps dc_g/dt    = div(D_eff,g grad c_g) + sum_r nu_gr q_r                  (gas species)
    dc_s/dt        =                         sum_r nu_sr q_r                  (solid species)

and, in scenes with a liquid phase (:mod:`~parscale.server.models.evaporation`;
``e`` the evaporation processes, rates ``r_e``, latent heats ``dH_e``)::

    rho c_p dT/dt   = ... + sum_e (-dH_e) r_e
    d(eps_g c_g)/dt = div(D_eff,g(eps_g) grad c_g) + sum_r nu_gr q_r + sum_e nu_ge r_e
    dc_l/dt         =                                sum_r nu_lr q_r + sum_e nu_le r_e
    eps_g = eps - sum_l c_l M_l / rho_l            (floored, see species.GAS_POROSITY_FLOOR)

with the surface boundaries of :mod:`~parscale.server.models.heat` (convection +
contact + imposed + radiation, or Dirichlet) and of
:mod:`~parscale.server.models.species`. A scene without ``[material]`` is
isothermal: each particle keeps its temperature profile (``T_reset`` changes it).

State layout: ``Y`` of shape (n, M, V), node-interleaved, ``V = [heat] + G + S + L``
variables per node (``T`` first if present, then gas, solid and liquid concentrations),
so that the Jacobian of one particle is block tridiagonal with V x V blocks and
the flattened system is banded with bandwidth V. Quadratures (the time integrals
reported as mean rates): ``[Q_in (W), Q_reaction (W), N_in per gas species (kmol/s)]``;
``Q_reaction`` includes the latent heat of evaporation.

With a liquid phase the gas porosity changes as the liquid leaves, so the state of
a gas species is its amount per m^3 of particle, ``a_g = eps_g c_g`` (kmol/m^3),
which keeps every mole balance linear in the state; ``c_g = a_g / eps_g`` is
formed with ``eps_g`` taken at the start of each coupling step, in the face
diffusivities, the surface film, the reactions and the evaporation drive alike
(a lag, like that of the Knudsen diffusivities, that keeps the off-diagonal
Jacobian blocks diagonal; moles still balance to round-off). It matters only at the
drying front, where a node's porosity changes within a few coupling steps;
tests/test_drying.py bounds its effect on the original's drying case. The face gas
porosity is the larger of its two nodes' (a receding front lies inside the wetter
node's shell, so the face is on its dry side; the mean would halve the conductance
at the front). Nodes the liquid fills completely
keep the floor porosity, ``GAS_POROSITY_FLOOR eps``, holding saturated vapour
(about 1e-3 of a dry node's) and passing almost none. Scenes with a liquid phase
store gas species as these amounts; what crosses the system's boundary
(``c_initial``, ``c_profile``, ``c_surface``, ``c_mean``) is per m^3 of pore gas, as
in every other scene (:meth:`PorousParticle.pore_gas_concentration` converts).
Without a liquid the gas state is ``c_g`` itself.

Interior face flows cancel in the sums, so energy changes exactly by
``Q_in + Q_reaction + q_source V`` and the moles of any combination ``w`` of
species with ``w . nu_r = 0`` for every reaction change exactly by ``w . N_in``.
Face diffusivities with Knudsen diffusion, or with a molecular diffusivity
``D (T / T_ref)^n`` (``diffusivity_exponent``), are taken at the temperatures at the
start of each coupling step (a lag in that weak dependence only).

Properties that follow temperature and composition (all optional; without them the
scheme above is unchanged bit for bit). With species heat capacities ``cp_k``
(J/(kmol K), solid and liquid species) and conductivities (``a_k``, W/(m K) per
kmol/m^3; see :mod:`~parscale.server.models.species`) a node has::

    rho c_p = rho c(T) + beta,   beta  = sum_k c_k cp_k
    lambda  = lambda(T) + kappa, kappa = sum_k c_k a_k

``c(T)`` and ``lambda(T)`` the material's values or laws. As in the heat model each
node's ``lambda`` is evaluated at its temperature and a face takes the mean of its two
nodes'; the Jacobian carries ``d lambda/dT`` (it couples T only to the neighbouring
T). The stored energy per m^3 of particle is ``e = rho H(T) + beta (T - T_ref)``,
``H = int_0^T c dT``, with ``T_ref = material.reference_temperature`` (298.15 K by
default) where the species' formation enthalpies and the reaction and latent heats
``dH_r`` apply. With a c_p(T) law or species heat capacities the heat variable of the
state is not T but, over a coupling step from temperatures ``T_0`` and offsets
``beta_0``, the energy density ``u`` (:attr:`PorousParticle.stores_energy`)::

    u = rho H(T) + beta_0 T
    du/dt = div(lambda grad T) + sum_r (-dH_r(T_0)) q_r + q_source
    dH_r(T_0) = dH_r + dcp_r (T_0 - T_ref),   dcp_r = sum_k nu_kr cp_k   (Kirchhoff)

and at the end of the step T follows from the stored energy with the new composition,
``e = u + (beta - beta_0) T_0 - beta T_ref`` (:meth:`PorousParticle.end_temperature`).
``sum V e`` then changes exactly by ``Q_in + Q_reaction + q_source V``, ``Q_reaction``
the reaction heats at ``T_ref``: a linear invariant of the (u, c) state that both
integrators keep to round-off. Within the step T depends on its own node's ``u``
only, so the off-diagonal Jacobian blocks stay diagonal (``dT/du = 1 / (rho c(T) +
beta_0)`` scales the columns, as ``1/eps_g`` does for a wet gas), and ``u > 0`` exactly
when ``T > 0``. The lags: within a step the heat capacity keeps the composition, and
the Kirchhoff correction the temperature, of the step's start; the end-of-step
conversion restores the energy, so only the timing errs, by ``O(d beta dT)`` per step
(second order in the step in the adiabatic case of tests/test_porous_properties.py);
``kappa`` is likewise taken at the start of each step. For a c_p(T) law, Newton
starts from ``T_0`` at every evaluation, which keeps the right-hand side a function of
the state alone (a guess carried between calls let CVODE's difference-quotient
Jacobian lose energy at 1e-9). The system stores and reports temperatures:
:meth:`PorousParticle.pack` forms ``u``, :meth:`PorousParticle.end_temperature`
recovers T.
"""

from __future__ import annotations

import math

import numpy as np
from parscale.server.grid import SphericalGrid
from parscale.server.models.heat import cube, fourth, surface_terms
from parscale.server.models.material import (
    ENTHALPY_REFERENCE_TEMPERATURE,
    STEFAN_BOLTZMANN,
    Material,
)
from parscale.server.models.porous_batch import PorousBatch, QuadratureGradient, StepStart
from parscale.server.models.species import Chemistry


class PorousParticle:
    """Batched reactive porous-particle model for one scene.

    Parameters
    ----------
    grid : SphericalGrid
    chemistry : Chemistry
    material : Material or None
        Thermal properties; None makes the scene isothermal.
    heat_surface : str
        ``"flux"`` or ``"dirichlet"`` for the heat equation.
    c_floor : float
        Concentrations below ``-c_floor`` (kmol/m^3) make a state invalid.

    """

    def __init__(
        self,
        grid: SphericalGrid,
        chemistry: Chemistry,
        material: Material | None,
        heat_surface: str = "flux",
        c_floor: float = 1e-9,
    ) -> None:
        self.grid = grid
        self.chemistry = chemistry
        self.network = chemistry.network
        self.material = material
        self.heat = material is not None
        self.surface = heat_surface
        self.c_floor = c_floor
        h = int(self.heat)
        self.evaporation = chemistry.evaporation
        self.n_gas = len(chemistry.gas)
        self.n_species = len(chemistry.species)
        self.n_vars = h + self.n_species
        self.gas = slice(h, h + self.n_gas)
        self.species = slice(h, self.n_vars)
        #: whether the scene has a liquid phase (gas state: amount per m^3 of particle)
        self.wet = bool(chemistry.liquid)
        self.radiates = bool(self.heat and heat_surface == "flux" and material.radiates)
        is_gas = np.array([s.phase == "gas" for s in chemistry.species], bool)
        #: per species, moles per m^3 of particle of one unit of state concentration
        self.amount_weight = np.where(is_gas & (not self.wet), chemistry.pores.porosity, 1.0)
        zeros = np.zeros(self.n_species)
        #: per species, heat capacity (J/(kmol K)) and conductivity slope (W/(m K) per
        #: kmol/m^3) of one unit of state concentration (solid and liquid species only)
        self.species_heat_capacity = chemistry.heat_capacities if self.heat else zeros
        self.species_conductivity = chemistry.conductivity_coefficients if self.heat else zeros
        self.capacity_follows_composition = bool(np.any(self.species_heat_capacity != 0))
        self.conductivity_follows_composition = bool(np.any(self.species_conductivity != 0))
        #: lambda(T), or None for a constant conductivity
        self.conductivity_law = material.conductivity_law if self.heat else None
        #: whether the heat variable of the state is the energy density u (J/m^3), not T
        self.stores_energy = self.heat and (
            material.heat_capacity_law is not None or self.capacity_follows_composition
        )
        #: what the step's constants need of its start besides T (see StepStart)
        self.needs_composition = (
            self.wet or self.capacity_follows_composition or self.conductivity_follows_composition
        )
        #: whether :meth:`prepare` reads the start state, not only the boundary data
        #: (composition, or temperatures for Knudsen and D(T) diffusivities)
        self.constants_follow_state = (
            self.needs_composition
            or self.stores_energy
            or chemistry.pores.pore_radius is not None
            or any(s.diffusivity_exponent != 0.0 for s in chemistry.gas)
        )
        #: K, where reaction and latent enthalpies apply (species heat capacities)
        self.reference_temperature = (
            ENTHALPY_REFERENCE_TEMPERATURE
            if not self.heat or material.reference_temperature is None
            else material.reference_temperature
        )
        cap = np.ones(self.n_vars)
        cap[self.gas] = 1.0 if self.wet else chemistry.pores.porosity
        if self.heat and not self.stores_energy:
            cap[0] = material.volumetric_heat_capacity
        #: capacity per unit volume of each variable (rho c_p; eps, or 1 with a liquid; 1)
        self.capacity_unit = cap
        held = np.zeros(self.n_vars, bool)
        held[0] = self.heat and heat_surface == "dirichlet"
        held[self.gas] = [s.surface == "dirichlet" for s in chemistry.gas]
        #: which variables are held at the surface (Dirichlet)
        self.held = held
        self.any_held = bool(held.any())
        self.n_quad = 2 + self.n_gas
        #: initial state concentrations, (K,), or (M, K) with cores or a liquid phase
        self.c0 = self._initial_state()
        self._phase = {
            phase: np.array([s.phase == phase for s in chemistry.species])
            for phase in ("solid", "liquid")
        }
        self._c_reference = (
            self.c0 if self.c0.ndim == 1 else self.grid.volume_average(self.c0[None])[0]
        )
        # heat and species sources from reaction and evaporation rates: (n_r + n_e, V)
        nu = self.network.nu.T
        heats = self.network.exothermic_heat.copy()
        if len(self.evaporation):
            nu = np.concatenate((nu, self.evaporation.nu.T))
            heats = np.concatenate((heats, self.evaporation.heat))
        src = np.zeros((nu.shape[0], self.n_vars))
        src[:, self.species] = nu
        self._heat_of_reaction = heats
        if self.heat:
            src[:, 0] = self._heat_of_reaction
        self._source_matrix = src
        #: change of the heat capacity per unit of each reaction and evaporation, J/(kmol K)
        self._capacity_change = nu @ self.species_heat_capacity

    def _initial_state(self) -> np.ndarray:
        """Initial state concentrations from the species' ``initial`` and ``core_radius``.

        Each node gets the share of its shell inside the core; gas species of a wet
        scene are stored as amounts, ``eps_g c``.
        """
        species = self.chemistry.species
        c0 = np.array([s.initial for s in species])
        core = np.array([s.core_radius for s in species])
        if (core == 1.0).all() and not self.wet:
            return c0
        edges = self.grid.cell_edges()
        lo, hi = edges[:-1, None], edges[1:, None]  # (M, 1)
        inside = np.clip(np.minimum(hi, core) ** 3 - lo**3, 0.0, None) / (hi**3 - lo**3)
        profile = c0 * inside  # (M, K)
        return self.state_from_pore_gas(profile)

    # -- sizes ---------------------------------------------------------------
    @property
    def n_nodes(self) -> int:
        """Radial nodes M."""
        return self.grid.nodes

    @property
    def width(self) -> int:
        """State values per particle, M V."""
        return self.grid.nodes * self.n_vars

    @property
    def cvode_band(self) -> tuple[int, int]:
        """Lower and upper bandwidth of one particle's state + quadratures."""
        return self.n_vars + self.n_quad - 1, self.n_vars

    is_linear = False

    # -- state ----------------------------------------------------------------
    def pack(self, T: np.ndarray, C: np.ndarray) -> np.ndarray:
        """State ``Y`` (n, M, V) from temperatures (n, M) and concentrations (n, M, K)."""
        Y = np.empty((T.shape[0], self.n_nodes, self.n_vars))
        if self.stores_energy:
            Y[..., 0] = self.material.enthalpy_density(T) + self._capacity_offset(C) * T
        elif self.heat:
            Y[..., 0] = T
        Y[..., self.species] = C
        return Y

    def temperature(self, Y: np.ndarray, batch: PorousBatch) -> np.ndarray:
        """Node temperatures (n, M) in K (from the energy density if the state holds it)."""
        if not self.heat:
            return batch.T_fixed
        if not self.stores_energy:
            return Y[..., 0]
        # Newton (c_p(T)) starts from the step's start temperatures every time, so that
        # the right-hand side is a function of the state alone: with a guess carried from
        # call to call, CVODE's difference-quotient Jacobian lost energy at 1e-9
        return self.material.solve_energy_density(Y[..., 0], batch.heat_offset, batch.T_guess)

    def _potentials(self, Y: np.ndarray, T: np.ndarray, batch: PorousBatch) -> np.ndarray:
        """What drives the flows, (n, M, V): T, c_g (pore gas), c_s, c_l."""
        if not self.stores_energy:
            return Y if batch.scale is None else Y * batch.scale
        X = Y * batch.scale if batch.scale is not None else Y.copy()
        X[..., 0] = T
        return X

    def _capacity_offset(self, C: np.ndarray) -> np.ndarray:
        """``beta = sum_k c_k cp_k`` (J/(m^3 K)) of state concentrations (..., K), (...)."""
        if not self.capacity_follows_composition:
            return np.zeros(C.shape[:-1])
        return C @ self.species_heat_capacity

    def _node_conductivity(self, T: np.ndarray, batch: PorousBatch) -> np.ndarray:
        """``lambda(T) + kappa`` per node (n, M), W/(m K), for a conductivity law."""
        lam = self.conductivity_law(T)
        return lam if batch.kappa is None else lam + batch.kappa

    # -- per step constants ---------------------------------------------------
    def prepare(self, radius: np.ndarray, bc, start: np.ndarray | StepStart) -> PorousBatch:
        """Constants of the right-hand side for a batch, computed once per coupling step.

        ``bc`` maps boundary field names to arrays ((n,) for heat fields, (n, G) for
        species fields); ``start`` is what :meth:`start_temperature` returns: the
        temperatures (n, M) at the start of the step, or, in a scene with a liquid
        phase, a :class:`StepStart` that adds the concentrations.
        """
        T_start = start.T if isinstance(start, StepStart) else start
        if self.needs_composition and not isinstance(start, StepStart):
            raise TypeError(
                "this scene's step constants depend on the composition: prepare "
                "needs a StepStart (see start_temperature), got an array"
            )
        n, v = radius.size, self.n_vars
        g = self.grid
        area = g.surface_area * radius * radius
        scale = eps_gas = None
        if self.wet:
            eps_gas = self.chemistry.gas_porosity(start.C)  # (n, M)
            scale = self._gas_scale(eps_gas)
        thermal = {}
        if self.heat:
            thermal = self._thermal_constants(T_start, start)
        cond = self._conductance(radius, T_start, eps_gas, thermal)
        volume = np.multiply.outer(cube(radius), g.volume)  # (n, M)
        inv_cap = 1.0 / (volume[..., None] * self.capacity_unit)
        s_in = np.zeros((n, v))
        s_co = np.zeros((n, v))
        radiation = None
        source = None
        if self.heat:
            if self.surface == "flux":
                if self.radiates:
                    radiation = self.material.emissivity * STEFAN_BOLTZMANN * area
                terms = surface_terms(area * bc["h_fluid"], bc, radiation)
                s_in[:, 0] = terms.q_const
                s_co[:, 0] = -terms.hA
            if np.any(bc["q_source"] != 0.0):
                source = volume * bc["q_source"][:, None]
        if self.n_gas:
            km = area[:, None] * bc["k_mass"]
            s_in[:, self.gas] = km * bc["c_fluid"] + bc["N_imposed"]
            s_co[:, self.gas] = -km
        offset = thermal.get("heat_offset")
        held = self._held_values(
            bc,
            n,
            None if scale is None else scale[:, -1],
            None if offset is None else offset[:, -1],
        )
        s_in[:, self.held] = 0.0
        s_co[:, self.held] = 0.0
        return PorousBatch(
            radius,
            None if self.heat else T_start,
            cond,
            inv_cap,
            volume,
            s_in,
            s_co,
            radiation,
            held,
            source,
            scale,
            **thermal,
        )

    def _conductance(
        self, radius: np.ndarray, T_start: np.ndarray, eps_gas: np.ndarray | None, thermal: dict
    ) -> np.ndarray:
        """Face conductances (n, M-1, V): W/K for heat, m^3/s for gas, 0 for the rest.

        ``eps_gas`` (n, M) the start's gas porosities in a scene with a liquid phase;
        ``thermal`` the :meth:`_thermal_constants`, whose ``kappa`` is folded in here (and
        removed) for a constant conductivity. With a conductivity law the heat column is
        the geometry alone, times the face conductivity in :meth:`rhs`.
        """
        n, m, v = radius.size, self.n_nodes, self.n_vars
        g = self.grid
        face = np.multiply.outer(radius, g.face_area / g.dxi)  # (n, M-1)
        cond = np.zeros((n, m - 1, v))
        if self.heat:
            kappa = thermal.get("kappa")
            if self.conductivity_law is not None:
                cond[..., 0] = face  # times the face conductivity in rhs
            elif kappa is not None:
                cond[..., 0] = face * (
                    self.material.conductivity + 0.5 * (kappa[:, 1:] + kappa[:, :-1])
                )
                thermal.pop("kappa")
            else:
                cond[..., 0] = face * self.material.conductivity
        if self.n_gas:
            T_face = 0.5 * (T_start[:, 1:] + T_start[:, :-1])
            eps_face = None if eps_gas is None else np.maximum(eps_gas[:, 1:], eps_gas[:, :-1])
            cond[..., self.gas] = face[..., None] * self.chemistry.effective_diffusivity(
                T_face, eps_face
            )
        return cond

    def _thermal_constants(self, T_start: np.ndarray, start) -> dict[str, np.ndarray]:
        """The heat equation's step constants that follow the composition and c_p(T).

        ``heat_offset`` (beta_0) and ``T_guess`` for an energy state, ``kirchhoff``
        (T_0 - T_ref) with species heat capacities, ``kappa`` (the composition part
        of every node's conductivity) with species conductivities; all taken at the
        start of the step (see the module docstring).
        """
        out = {}
        C = start.C if isinstance(start, StepStart) else None
        if self.stores_energy:
            out["heat_offset"] = (
                self._capacity_offset(C) if C is not None else np.zeros_like(T_start)
            )
            if self.material.heat_capacity_law is not None:
                out["T_guess"] = np.array(T_start, float, copy=True)
        if self.capacity_follows_composition:
            out["kirchhoff"] = T_start - self.reference_temperature
        if self.conductivity_follows_composition:
            out["kappa"] = C @ self.species_conductivity
        return out

    def _held_values(
        self, bc, n: int, scale: np.ndarray | None = None, offset: np.ndarray | None = None
    ) -> np.ndarray:
        """Values of the held (Dirichlet) surface state variables, (n, V); 0 where not held.

        ``scale`` (n, V) converts state to potential at the surface node (wet scenes:
        the held gas state is the amount ``eps_g c_wall``); ``offset`` (n,) is beta_0
        of the surface node for an energy state (held ``u = rho H(T_wall) + beta_0 T_wall``).
        """
        held = np.zeros((n, self.n_vars))
        if self.held[0] and self.heat:
            T_wall = bc["T_wall"]
            held[:, 0] = (
                T_wall
                if not self.stores_energy
                else self.material.enthalpy_density(T_wall)
                + (0.0 if offset is None else offset) * T_wall
            )
        if self.n_gas:
            held[:, self.gas] = bc["c_wall"]
        if scale is not None:
            held /= scale
        held[:, ~self.held] = 0.0
        return held

    def impose_held(self, Y: np.ndarray, radius: np.ndarray, bc) -> np.ndarray:
        """Set held surface values; return what that added, per quadrature (n, n_quad)."""
        n = Y.shape[0]
        jump = np.zeros((n, self.n_quad))
        if not self.any_held:
            return jump
        scale = None
        if self.wet:
            scale = self._gas_scale(self.chemistry.gas_porosity(Y[:, -1, self.species]))
        offset = self._capacity_offset(Y[:, -1, self.species]) if self.stores_energy else None
        held = self._held_values(bc, n, scale, offset)
        s = Y[:, -1, :]
        surface_capacity = np.multiply.outer(
            cube(radius) * self.grid.volume[-1], self.capacity_unit
        )  # (n, V)
        delta = (held - s) * surface_capacity
        delta[:, ~self.held] = 0.0
        jump[:, 0] = delta[:, 0] if self.heat else 0.0
        jump[:, 2:] = delta[:, self.gas]
        s[:, self.held] = held[:, self.held]
        return jump

    # -- right-hand side -------------------------------------------------------
    def rhs(self, Y: np.ndarray, batch: PorousBatch) -> tuple[np.ndarray, np.ndarray]:
        """``dY/dt`` (n, M, V) and the quadrature rates (n, n_quad)."""
        T = self.temperature(Y, batch)
        X = self._potentials(Y, T, batch)
        C = X[..., self.species]
        q = self._rates(T, C)  # (n, M, n_r + n_e)
        n, m, v = Y.shape
        vol = batch.volume
        q *= vol[..., None]  # kmol/s per node
        net = source_terms(q, self._source_matrix)
        if batch.kirchhoff is not None:  # reaction heats at T_0: dH + dcp (T_0 - T_ref)
            net[..., 0] -= batch.kirchhoff * source_terms(q, self._capacity_change[:, None])[..., 0]
        self._add_transport(net, X, T, batch)
        quad = np.empty((n, self.n_quad))
        quad[:, 1] = source_terms(q, self._heat_of_reaction[:, None])[..., 0].sum(axis=1)
        if batch.source is not None:
            net[..., 0] += batch.source
        surf = batch.surface_in + batch.surface_coeff * X[:, -1, :]
        if batch.radiation is not None:
            surf[:, 0] -= batch.radiation * fourth(X[:, -1, 0])
        if self.any_held:  # a held node's inflow is what keeps it in balance
            surf[:, self.held] = -net[:, -1, self.held]
        net[:, -1, :] += surf
        quad[:, 0] = surf[:, 0] if self.heat else 0.0
        quad[:, 2:] = surf[:, self.gas]
        if self.any_held:
            net[:, -1, self.held] = 0.0
        net *= batch.inv_capacity
        return net, quad

    def _add_transport(
        self, net: np.ndarray, X: np.ndarray, T: np.ndarray, batch: PorousBatch
    ) -> None:
        """Add the conduction and diffusion inflows of every node (n, M, V) to ``net``."""
        flow = np.subtract(X[:, 1:, :], X[:, :-1, :])
        flow *= batch.conductance
        if self.conductivity_law is not None:  # lambda of a face: mean of its nodes'
            lam = self._node_conductivity(T, batch)
            flow[..., 0] *= 0.5 * (lam[:, 1:] + lam[:, :-1])
        net[:, :-1, :] += flow
        net[:, 1:, :] -= flow

    def _rates(self, T: np.ndarray, C: np.ndarray, derivatives: bool = False):
        """Reaction then evaporation rates per m^3 of particle (see ``ReactionNetwork.rates``)."""
        q = self.network.rates(T, C, derivatives)
        if not len(self.evaporation):
            return q
        e = self.evaporation.rates(T, C, derivatives)
        if not derivatives:
            return np.concatenate((q, e), axis=-1)
        return tuple(np.concatenate((a, b), axis=2) for a, b in zip(q, e, strict=True))

    def jacobian(self, Y: np.ndarray, batch: PorousBatch):
        """Block-tridiagonal Jacobian of :meth:`rhs` and the quadratures' gradient.

        With a liquid phase everything is first taken with respect to the potentials
        ``X = scale Y`` (T, c_g, c_s, c_l), then the columns are scaled (``scale``
        is constant over the step).

        Returns
        -------
        diag : ndarray, shape (n, M, V, V)
            d f_i / d Y_i.
        lower, upper : ndarray, shape (n, M, V)
            d f_{i,v} / d Y_{i-1,v} and d f_{i,v} / d Y_{i+1,v} (diagonal couplings).
        quad : QuadratureGradient
            d quadrature rate / d Y, (n, M, V, n_quad) by its structure.

        """
        n, m, v = Y.shape
        T, X, diag, rxn_heat = self._local_jacobian(Y, batch)
        G = batch.conductance
        if self.conductivity_law is not None:
            lam = self._node_conductivity(T, batch)
            G = G.copy()
            G[..., 0] *= 0.5 * (lam[:, 1:] + lam[:, :-1])
        lower = np.empty((n, m, v))
        upper = np.empty((n, m, v))
        upper[:, :-1, :] = G
        upper[:, -1, :] = 0.0
        lower[:, 1:, :] = G
        lower[:, 0, :] = 0.0
        on_diag = diag.reshape(n, m, v * v)[:, :, :: v + 1]  # a view of the block diagonals
        on_diag[:, :-1] -= G
        on_diag[:, 1:] -= G
        if self.conductivity_law is not None:  # d lambda / dT of both nodes of each face
            slope = self.conductivity_law.derivative(T)
            a = 0.5 * batch.conductance[..., 0] * (T[:, 1:] - T[:, :-1])  # (n, M-1)
            on_diag[:, :-1, 0] += a * slope[:, :-1]
            upper[:, :-1, 0] += a * slope[:, 1:]
            lower[:, 1:, 0] -= a * slope[:, :-1]
            on_diag[:, 1:, 0] -= a * slope[:, 1:]
        quad = np.zeros((n, 2, v, self.n_quad))  # the last two nodes' boundary columns
        d_surf = batch.surface_coeff.copy()
        if batch.radiation is not None:
            Ts = X[:, -1, 0]
            d_surf[:, 0] -= 4.0 * batch.radiation * Ts * Ts * Ts
        if self.any_held:
            for var in np.flatnonzero(self.held):
                # inflow = -(net of the surface node without boundary): its gradient
                col = 0 if self.heat and var == 0 else 2 + (var - int(self.heat))
                quad[:, -1, :, col] = -diag[:, -1, var, :]
                quad[:, -2, var, col] = -lower[:, -1, var]
        if self.heat and not self.held[0]:
            quad[:, -1, 0, 0] = d_surf[:, 0]
        for g in range(self.n_gas):
            var = self.gas.start + g
            if not self.held[var]:
                quad[:, -1, var, 2 + g] = d_surf[:, var]
        on_diag[:, -1] += d_surf
        if self.any_held:
            diag[:, -1, self.held, :] = 0.0
            lower[:, -1, self.held] = 0.0
        diag *= batch.inv_capacity[..., None]
        lower *= batch.inv_capacity
        upper *= batch.inv_capacity
        sc = self._column_scale(T, batch)
        if sc is not None:  # d/dY = d/dX dX/dY: scale the columns
            diag *= sc[:, :, None, :]
            lower[:, 1:] *= sc[:, :-1]
            upper[:, :-1] *= sc[:, 1:]
            rxn_heat *= sc
            quad *= sc[:, -2:, :, None]
        return diag, lower, upper, QuadratureGradient(rxn_heat, quad)

    def _local_jacobian(self, Y: np.ndarray, batch: PorousBatch):
        """What happens at each node: ``T``, ``X`` and the reaction blocks of the Jacobian.

        Returns ``(T, X, diag, rxn_heat)``: temperatures (n, M), potentials (n, M, V),
        ``d source_i / d X_i`` (n, M, V, V, per node, not yet divided by the capacities)
        and the reaction heat's gradient ``d Q_reaction / d X`` (n, M, V).
        """
        n, m, v = Y.shape
        T = self.temperature(Y, batch)
        X = self._potentials(Y, T, batch)
        C = X[..., self.species]
        _, dq_dT, dq_dC = self._rates(T, C, derivatives=True)
        vol = batch.volume
        dq = np.zeros((n, m, self._source_matrix.shape[0], v))  # dq/dX
        dq[..., self.species] = dq_dC
        if self.heat:
            dq[..., 0] = dq_dT
        dq *= vol[..., None, None]
        # d source_v / d Y_w = sum_r S_rv dq_r/dY_w: a short loop over reactions of
        # products (einsum and stacked matmul are slow for these small blocks)
        # (the first reaction writes the arrays: no zero fill, no temporary of the blocks' size)
        diag = np.zeros((n, m, v, v)) if not len(self._source_matrix) else np.empty((n, m, v, v))
        work = np.empty_like(diag) if len(self._source_matrix) > 1 else None
        rxn_heat = np.zeros((n, m, v))
        first_heat = True
        for r, (S_r, heat_r) in enumerate(
            zip(self._source_matrix, self._heat_of_reaction, strict=True)
        ):
            dq_r = dq[:, :, r, :]
            outer_product(S_r, dq_r, diag if r == 0 else work)
            if r:
                diag += work
            if heat_r:
                if first_heat:
                    np.multiply(heat_r, dq_r, out=rxn_heat)
                    first_heat = False
                else:
                    rxn_heat += heat_r * dq_r
        if batch.kirchhoff is not None:
            diag[:, :, 0, :] -= batch.kirchhoff[..., None] * np.einsum(
                "nmrv,r->nmv", dq, self._capacity_change
            )
        return T, X, diag, rxn_heat

    def _column_scale(self, T: np.ndarray, batch: PorousBatch) -> np.ndarray | None:
        """``dX/dY`` per node and variable (n, M, V), or None for the identity.

        Each potential depends on its own state value only: ``1/eps_g`` for a wet gas
        (constant over the step), ``dT/du = 1 / (rho c_p(T) + beta_0)`` for an energy state.
        """
        if not self.stores_energy:
            return batch.scale
        sc = np.ones(T.shape + (self.n_vars,)) if batch.scale is None else batch.scale.copy()
        sc[..., 0] = 1.0 / (self.material.volumetric_heat_capacity_at(T) + batch.heat_offset)
        return sc

    def potential_scale(self, Y: np.ndarray, batch: PorousBatch) -> np.ndarray | None:
        """``dX/dY`` (n, M, V) of the state ``Y`` (n, M, V), or None for the identity.

        The potentials ``X`` are what the outputs report: T in K, gas per m^3 of pore gas,
        solids and liquids per m^3 of particle; a change ``dY`` of the state moves them by
        ``scale dY``.
        """
        return self._column_scale(self.temperature(Y, batch), batch)

    # -- the interface the integrators use ---------------------------------------
    def start_temperature(
        self, Y: np.ndarray, T_fixed: np.ndarray | None
    ) -> np.ndarray | StepStart:
        """What :meth:`prepare` needs of the state at the start of a step.

        The temperatures (n, M), from the state or the held ones; in a scene with a
        liquid phase a :class:`StepStart` with the concentrations as well.
        """
        Y3 = Y.reshape(Y.shape[0], self.n_nodes, self.n_vars)
        T = Y3[..., 0] if self.heat else T_fixed
        if self.stores_energy:
            T = self.material.solve_energy_density(
                Y3[..., 0], self._capacity_offset(Y3[..., self.species])
            )
        return StepStart(T, Y3[..., self.species].copy()) if self.needs_composition else T

    def end_temperature(self, Y: np.ndarray, start: np.ndarray | StepStart | None) -> np.ndarray:
        """Node temperatures (n, M) of the state ``Y`` (n, M, V) at the end of a step.

        ``start`` is what :meth:`start_temperature` returned for the step's start (None
        unless :attr:`stores_energy`). For an energy state, the stored energy density
        ``u + (beta - beta_0) T_0 - beta T_ref`` is turned into T with the new
        composition (see the module docstring); otherwise T is the state's own.
        """
        if not self.stores_energy:
            return Y[..., 0]
        T0 = start.T if isinstance(start, StepStart) else start
        beta = self._capacity_offset(Y[..., self.species])
        y = Y[..., 0]
        if self.capacity_follows_composition:
            y = y + (beta - self._capacity_offset(start.C)) * T0
        return self.material.solve_energy_density(y, beta, T0)

    def energy_density(self, T: np.ndarray, C: np.ndarray) -> np.ndarray:
        """Stored energy per m^3 of particle, ``rho H(T) + beta (T - T_ref)``, J/m^3, (n, M)."""
        e = self.material.enthalpy_density(T)
        if self.capacity_follows_composition:
            e = e + self._capacity_offset(C) * (T - self.reference_temperature)
        return e

    def temperature_from_energy(
        self, e: np.ndarray, C: np.ndarray, T_guess: np.ndarray | None = None
    ) -> np.ndarray:
        """T (n, M) with :meth:`energy_density` ``(T, C) = e`` (Newton from ``T_guess``)."""
        beta = self._capacity_offset(C)
        return self.material.solve_energy_density(
            e + beta * self.reference_temperature, beta, T_guess
        )

    @staticmethod
    def to_cvode(Y: np.ndarray) -> np.ndarray:
        """CVODE's state is the model state itself."""
        return Y

    @staticmethod
    def from_cvode(Y: np.ndarray, start: np.ndarray) -> np.ndarray:
        """The model state from CVODE's (the same)."""
        return Y

    def absolute_tolerance(self, solver) -> np.ndarray:
        """Absolute tolerance per state value (K for T, kmol/m^3 for c), shape (M V,)."""
        atol = np.full(self.n_vars, solver.atol_concentration)
        if self.stores_energy:  # J/m^3: atol in K times a representative capacity
            atol[0] = solver.atol * (
                self.material.volumetric_heat_capacity + self._capacity_offset(self._c_reference)
            )
        elif self.heat:
            atol[0] = solver.atol
        return np.tile(atol, self.n_nodes)

    def instant_rates(
        self, Y: np.ndarray, radius: np.ndarray, bc, *, T_fixed=None, step_hint=None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Surface heat flow (W) and the further quadrature rates now, (n,), (n, n_quad - 1)."""
        n = Y.shape[0]
        if n == 0:
            return np.zeros(0), np.zeros((0, self.n_quad - 1))
        Y3 = Y.reshape(n, self.n_nodes, self.n_vars)
        batch = self.prepare(radius, bc, self.start_temperature(Y, T_fixed))
        _, quad = self.rhs(Y3, batch)
        return quad[:, 0], quad[:, 1:]

    def cvode_prepare(
        self, Y: np.ndarray, radius: np.ndarray, bc, *, T_fixed=None, step_hint=None
    ) -> PorousBatch:
        """Per-batch constants for :meth:`cvode_rhs`."""
        return self.prepare(radius, bc, self.start_temperature(Y, T_fixed))

    def cvode_rhs(
        self, Y: np.ndarray, batch: PorousBatch, out: np.ndarray, out_quad: np.ndarray
    ) -> None:
        """Write the flattened ``dY/dt`` into ``out`` and the quadrature rates into ``out_quad``."""
        n = Y.shape[0]
        f, quad = self.rhs(Y.reshape(n, self.n_nodes, self.n_vars), batch)
        out[...] = f.reshape(n, -1)
        out_quad[...] = quad

    # -- checks and outputs -----------------------------------------------------
    def valid_rows(self, Y: np.ndarray) -> np.ndarray:
        """Rows that are finite, with T > 0 and every concentration >= -c_floor."""
        Y = Y.reshape(Y.shape[0], self.n_nodes, self.n_vars)
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(Y).all(axis=(1, 2))
            if self.heat:
                ok &= (Y[..., 0] > 0.0).all(axis=1)
            if self.n_species:
                ok &= (Y[..., self.species] >= -self.c_floor).all(axis=(1, 2))
        return ok

    def amounts(self, C: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Moles of each species in each particle, kmol, shape (n, K)."""
        vol = np.multiply.outer(cube(radius), self.grid.volume)
        return np.einsum("nm,nmk->nk", vol, C) * self.amount_weight

    def mean_concentration(self, C: np.ndarray) -> np.ndarray:
        """Volume average of each concentration in ``C`` (n, M, K), (n, K), kmol/m^3.

        The system passes pore-gas concentrations for gas species (see
        :meth:`pore_gas_concentration`).
        """
        return self.grid.volume_average(C)

    def pore_gas_concentration(self, C: np.ndarray) -> np.ndarray:
        """State concentrations (n, M, K) with gas species per m^3 of pore gas, kmol/m^3.

        The identity without a liquid phase; with one, gas amounts divided by the
        (floored) gas porosity of each node.
        """
        if not self.wet:
            return C
        out = C.copy()
        out[..., : self.n_gas] /= self.chemistry.gas_porosity(C)[..., None]
        return out

    def state_from_pore_gas(self, C: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`pore_gas_concentration`, for ``C`` (..., K).

        Gas amounts ``eps_g c`` in wet scenes; the identity otherwise.
        """
        if not self.wet:
            return C
        out = C.copy()
        out[..., : self.n_gas] *= self.chemistry.gas_porosity(C)[..., None]
        return out

    def _gas_scale(self, eps_gas: np.ndarray) -> np.ndarray:
        """State -> potential factors (..., V) for gas porosities (...): 1/eps_g for gas."""
        scale = np.ones((*eps_gas.shape, self.n_vars))
        scale[..., self.gas] = 1.0 / eps_gas[..., None]
        return scale

    def gas_porosity(self, C: np.ndarray) -> np.ndarray:
        """Gas porosity of every node, (n, M), from state concentrations (n, M, K)."""
        return self.chemistry.gas_porosity(C)

    def energy(self, T: np.ndarray, radius: np.ndarray, C: np.ndarray | None = None) -> np.ndarray:
        """Stored thermal energy in J, shape (n,) (heat scenes).

        ``sum_i rho c_p V_i T_i``; with an energy state ``sum_i V_i`` :meth:`energy_density`,
        which needs the state concentrations ``C`` (n, M, K) if species carry heat capacities.
        """
        if self.stores_energy:
            if C is None and self.capacity_follows_composition:
                raise TypeError("the stored energy follows the composition: pass C")
            return cube(radius) * (self.energy_density(T, C) @ self.grid.volume)
        return cube(radius) * (T @ (self.capacity_unit[0] * self.grid.volume))

    def conversion(self, C: np.ndarray) -> np.ndarray:
        """Conversion ``1 - mean c / c_0`` of each solid species, shape (n, S) (0 if c_0 = 0)."""
        return self.depleted(self.mean_concentration(C), "solid")

    def depleted(self, c_mean: np.ndarray, phase: str = "solid") -> np.ndarray:
        """``1 - c_mean / c_0`` of each species of ``phase``, from volume averages (n, K).

        ``solid``: the conversion, shape (n, S); ``liquid``: the fraction evaporated
        (1 - mean amount / initial amount), shape (n, L), columns in the order of
        ``scene.liquid_names``. 0 where the initial mean ``c_0`` is 0. Liquid and solid
        concentrations are per m^3 of particle, so ``c_mean`` may come from the state or
        from the ``c_mean`` output alike.
        """
        mask = self._phase[phase]
        mean = c_mean[:, mask]
        c0 = self._c_reference[mask]
        return np.where(c0 > 0, 1.0 - mean / np.where(c0 > 0, c0, 1.0), 0.0)


def source_terms(q: np.ndarray, S: np.ndarray) -> np.ndarray:
    """``q @ S``: the sources per node and variable (n, M, V) of the rates ``q`` (n, M, R).

    ``S`` (R, V) holds each rate's source of each variable. One rate (the common case) is
    a strided product per variable, 4-5x faster than the GEMM, whose inner dimension of
    1 takes numpy's slow path; several rates are one GEMM.
    """
    if S.shape[0] != 1:
        return (q.reshape(math.prod(q.shape[:-1]), S.shape[0]) @ S).reshape(
            *q.shape[:-1], S.shape[1]
        )
    out = np.empty((*q.shape[:-1], S.shape[1]))
    for v, s in enumerate(S[0].tolist()):
        np.multiply(q[..., 0], s, out=out[..., v])
    return out


def outer_product(s: np.ndarray, g: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``out[..., v, w] = s[v] g[..., w]`` for ``s`` (V,), ``g`` (..., V), ``out`` (..., V, V).

    One strided product per entry: a broadcast with the blocks' short last axis runs
    numpy's inner loop V times per node, 2-3x slower.
    """
    for v, s_v in enumerate(s.tolist()):
        for w in range(g.shape[-1]):
            np.multiply(g[..., w], s_v, out=out[..., v, w])
    return out
