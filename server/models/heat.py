"""Transient heat conduction in a sphere (ParScale paper, Eq. 1), batched over particles.

    rho c_p dT/dt = div(lambda grad T) + q_source

discretised with vertex-centred conservative finite volumes on
:class:`~parscale.server.grid.SphericalGrid`. For node ``i`` with capacity
``C_i = rho c_p R^3 v_i`` and face conductance ``G_f = lambda R a_f / dxi``::

    C_i dT_i/dt = G_{i} (T_{i+1} - T_i) - G_{i-1} (T_i - T_{i-1}) + R^3 v_i q_source
                  + [i = M-1] Q_in

Interior face flows cancel in the sum, so the stored energy changes exactly by
``Q_in + q_source V``. The surface flow ``Q_in`` (W, + into the particle) is

* ``flux`` scenes: ``h 4 pi R^2 (T_fluid - T_s) + sum of the heat flows
  + emissivity sigma 4 pi R^2 (T_radiation^4 - T_s^4)``, the heat flows being the
  boundary fields the protocol table marks ``role="heat_flow"``
  (:data:`~parscale.protocol.fields.HEAT_FLOWS`: ``Q_contact``, ``Q_imposed``). All
  terms add, unlike the original, which dropped the contact flow in convective mode;
* ``dirichlet`` scenes: the surface node is held at ``T_wall`` and ``Q_in`` is what
  it conducts into the interior less the source released in its own half cell,
  ``G_{M-2} (T_s - T_{M-2}) - R^3 v_{M-1} q_source``.

Every integrator takes this law from :class:`SurfaceTerms` (:meth:`HeatConduction.surface_terms`,
or :func:`surface_terms` for the porous model); the nodes x particles form of the model is
:mod:`~parscale.server.models.heat_nodemajor`.

Arrays: ``T`` has shape (n, M) in K, centre first; per-particle data shape (n,).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numba
import numpy as np
from numba.extending import register_jitable
from parscale.protocol.fields import HEAT_FLOWS
from parscale.server.grid import SphericalGrid, node_sum
from parscale.server.models.material import STEFAN_BOLTZMANN, Material
from parscale.server.passes import chunk_rows, chunks, light, light_jit

Boundary = Mapping[str, np.ndarray]


@register_jitable
def cube(x: np.ndarray) -> np.ndarray:
    """``x**3`` by multiplication (numpy's pow for exponent 3 is far slower)."""
    return x * x * x


#: Batches of at least this many particles get the flux input in one compiled pass
#: (cheaper than numpy's four passes at any size).
FUSED_MIN = 1


@light_jit
def _flux_pass(radius, area, h, T_fluid, flow_0, flow_1, out):  # pragma: no cover - compiled
    rows = radius.shape[0]
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        for j in range(a, b):
            out[j] = radius[j] * area * radius[j] * h[j] * T_fluid[j] + flow_0[j] + flow_1[j]


def _flux_input(radius, area, h, T_fluid, flow_0, flow_1, out) -> None:
    """``out = radius area radius h T_fluid + flow_0 + flow_1`` (W) in one pass.

    The operations and their order are those of the numpy form (left to right, no fused
    multiply-add): the result is bit for bit the same.
    """
    light(_flux_pass, radius.shape[0], radius, area, h, T_fluid, flow_0, flow_1, out)


def _plain_column(a, shape: tuple[int, ...]) -> bool:
    """Whether ``a`` is a C-contiguous float64 array of ``shape`` (the fused kernels' input)."""
    return (
        isinstance(a, np.ndarray)
        and a.shape == shape
        and a.dtype == np.float64
        and a.flags.c_contiguous
    )


def valid_temperatures(T: np.ndarray) -> np.ndarray:
    """Rows of ``T`` (shape (n, M)) that are finite and > 0 K everywhere.

    Two whole-array reductions decide the common all-valid case; rows are checked
    one by one (vectorised) only when something is wrong.
    """
    with np.errstate(invalid="ignore", over="ignore"):
        if T.size and T.min() > 0.0 and np.isfinite(T.sum()):
            return np.ones(T.shape[0], bool)
        return (
            (T.min(axis=1) > 0.0) & np.isfinite(T.sum(axis=1))
            if T.size
            else np.ones(T.shape[0], bool)
        )


@register_jitable
def fourth(x: np.ndarray) -> np.ndarray:
    """``x**4`` by multiplication."""
    x2 = x * x
    return x2 * x2


@register_jitable
def flux_surface_flow(q_const, hA, rad, T_s):
    """``Q_in = q_const - hA T_s - rad T_s^4`` (W) of a flux surface; ``rad`` None: none.

    The surface law of :class:`SurfaceTerms`, written once: arrays here, scalars in the
    compiled kernels (``register_jitable``; they pass ``rad`` 0 without radiation).
    """
    q = q_const - hA * T_s
    if rad is not None:
        q = q - rad * fourth(T_s)
    return q


@register_jitable
def flux_surface_slope(hA, rad, T_s):
    """``dQ_in / dT_s = -hA - 4 rad T_s^3`` (W/K) of :func:`flux_surface_flow`."""
    if rad is None:
        return -hA
    return -hA - 4.0 * rad * cube(T_s)


def heat_flow(bc: Boundary) -> np.ndarray:
    """Sum of the boundary heat flows (:data:`HEAT_FLOWS`), W, shape (n,), + inward."""
    total = np.array(bc[HEAT_FLOWS[0]], dtype=float)
    for name in HEAT_FLOWS[1:]:
        total += bc[name]
    return total


def has_heat_flow(bc: Boundary) -> bool:
    """Whether any particle has a nonzero boundary heat flow."""
    return any(bc[name].any() for name in HEAT_FLOWS)


def no_heat_flow(bc: Boundary) -> np.ndarray:
    """Particles (bool, shape (n,)) whose every boundary heat flow is zero."""
    quiet = bc[HEAT_FLOWS[0]] == 0.0
    for name in HEAT_FLOWS[1:]:
        quiet &= bc[name] == 0.0
    return quiet


@dataclass(frozen=True)
class SurfaceTerms:
    """The surface heat law of one coupling step, per particle (arrays of shape (n,)).

    ``flux`` scenes: ``Q_in = q_const - hA T_s - rad T_s^4`` (W, + into the particle)
    at the surface temperature ``T_s``; ``dirichlet`` scenes (``hA`` and ``rad`` None):
    ``Q_in = q_const + face lambda_f (T_s - T_{M-2})``, ``lambda_f`` the conductivity of
    the outer face (the mean of its two nodes' values).

    Attributes
    ----------
    q_const : ndarray
        W. Flux: ``hA T_fluid + sum(bc[f] for f in HEAT_FLOWS) + rad T_radiation^4``;
        Dirichlet: ``-R^3 v_{M-1} q_source``, the source the held node's half cell
        releases.
    hA : ndarray or None
        Convective conductance ``h 4 pi R^2``, W/K.
    rad : ndarray or None
        ``emissivity sigma 4 pi R^2``, W/K^4; None without radiation.
    face : ndarray or None
        Dirichlet: the outer face's conductance per unit conductivity ``R a_{M-2} /
        dxi``, m.

    """

    q_const: np.ndarray
    hA: np.ndarray | None
    rad: np.ndarray | None = None
    face: np.ndarray | None = None

    def flow(self, T_s: np.ndarray) -> np.ndarray:
        """``Q_in`` (W) of a flux scene at surface temperatures ``T_s`` (K)."""
        return flux_surface_flow(self.q_const, self.hA, self.rad, T_s)

    def __getitem__(self, rows) -> SurfaceTerms:
        """The terms of some particles."""
        return SurfaceTerms(
            *(None if v is None else v[rows] for v in (self.q_const, self.hA, self.rad, self.face))
        )

    def slope(self, T_s: np.ndarray) -> np.ndarray:
        """``dQ_in / dT_s`` (W/K) of a flux scene."""
        return flux_surface_slope(self.hA, self.rad, T_s)


def surface_terms(
    hA: np.ndarray, bc: Boundary, rad: np.ndarray | None = None, out: np.ndarray | None = None
) -> SurfaceTerms:
    """:class:`SurfaceTerms` of a flux surface from ``hA`` (W/K) and ``rad`` (W/K^4).

    ``q_const`` is written into ``out`` if given, without temporaries when ``rad`` is
    None (the exact propagator's input at every step). ``out`` may be ``hA`` itself;
    then only ``q_const`` of the result is meaningful (:meth:`HeatConduction.surface_input`).
    """
    q = np.multiply(hA, bc["T_fluid"], out=out)
    for name in HEAT_FLOWS:
        q += bc[name]
    if rad is not None:
        q += rad * fourth(bc["T_radiation"])
    return SurfaceTerms(q, hA, rad)


@dataclass
class HeatBatch:
    """Constants of the right-hand side for one batch and coupling step (see ``prepare``).

    Attributes
    ----------
    radius : ndarray, shape (n,)
        m.
    bc : mapping of str to ndarray, shape (n,)
        Boundary values.
    conductance : ndarray, shape (n, M - 1)
        Face conductances, W/K.
    inv_capacity : ndarray, shape (n, M)
        Inverse node capacities, K/J.
    source : ndarray, shape (n, M), or None
        Volumetric source per node, W (None when there is none).
    flow : ndarray, shape (n, M - 1)
        Scratch for face flows.

    """

    radius: np.ndarray
    bc: Boundary
    conductance: np.ndarray
    inv_capacity: np.ndarray
    source: np.ndarray | None
    flow: np.ndarray
    face_geometry: np.ndarray | None = None  # (n, M-1) R a_f / dxi, m: variable conductivity
    T_guess: np.ndarray | None = None  # last temperatures, for the enthalpy inversion
    surface: SurfaceTerms | None = None  # the surface law of the step


class HeatConduction:
    """Batched heat-conduction model for one scene's grid, material and surface kind.

    Parameters
    ----------
    grid : SphericalGrid
        Radial grid.
    material : Material
        Constant material properties.
    surface : str
        ``"flux"`` or ``"dirichlet"``.

    """

    def __init__(self, grid: SphericalGrid, material: Material, surface: str) -> None:
        self.grid = grid
        self.material = material
        self.surface = surface
        self.dirichlet = surface == "dirichlet"
        self.radiates = material.radiates and not self.dirichlet
        rho_c = material.volumetric_heat_capacity
        #: capacity per R^3, J/(K m^3), shape (M,)
        self.capacity_unit = rho_c * grid.volume
        #: face area over node spacing per R, shape (M - 1,)
        self.face_unit = grid.face_area / grid.dxi
        #: conductance per R, W/(K m), shape (M - 1,) (at the reference temperature for a law)
        self.conductance_unit = material.conductivity * self.face_unit
        #: lambda(T), or None for a constant conductivity
        self.conductivity_law = material.conductivity_law
        #: c_p(T), or None for a constant heat capacity; with a law CVODE integrates the
        #: node enthalpies rho H(T) (J/m^3), so that energy is a linear invariant
        self.capacity_law = material.heat_capacity_law

    @property
    def n_nodes(self) -> int:
        """Radial nodes M."""
        return self.grid.nodes

    @property
    def is_linear(self) -> bool:
        """Whether the semi-discrete system is linear (no radiation, constant lambda)."""
        return not self.radiates and self.conductivity_law is None and self.capacity_law is None

    def face_conductance(self, T: np.ndarray, geometry: np.ndarray) -> np.ndarray:
        """Face conductances (n, M - 1) in W/K for a temperature-dependent conductivity.

        ``lambda`` at each face is the mean of its two nodes' values.
        """
        lam = self.conductivity_law(T)
        return 0.5 * (lam[:, 1:] + lam[:, :-1]) * geometry

    # -- the interface the integrators' base and CVODE use ----------------------
    #: species carried per node (heat conduction: none)
    n_species = 0
    #: quadratures CVODE carries per particle: the heat that entered, J
    n_quad = 1
    #: lower and upper bandwidth of one particle's [T_0 .. T_{M-1}, E_in]
    cvode_band = (2, 1)

    @property
    def width(self) -> int:
        """State values per particle (M)."""
        return self.grid.nodes

    @staticmethod
    def valid_rows(T: np.ndarray) -> np.ndarray:
        """Rows that are finite and > 0 K everywhere."""
        return valid_temperatures(T)

    def instant_rates(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary
    ) -> tuple[np.ndarray, None]:
        """Heat flow into each particle now (W) and no further rates."""
        return (self.surface_flow(T, radius, bc) if T.shape[0] else np.zeros(0)), None

    def absolute_tolerance(self, solver) -> float:
        """CVODE's absolute tolerance on the state: K, or J/m^3 for enthalpies."""
        if self.capacity_law is not None:
            return solver.atol * self.material.volumetric_heat_capacity
        return solver.atol

    def to_cvode(self, T: np.ndarray) -> np.ndarray:
        """CVODE's state from temperatures: T, or rho H(T) with a heat-capacity law."""
        if self.capacity_law is None:
            return T
        return self.material.density * self.capacity_law.integral(T)

    def from_cvode(self, Y: np.ndarray, T_guess: np.ndarray) -> np.ndarray:
        """Temperatures from CVODE's state (Newton from ``T_guess`` for enthalpies)."""
        if self.capacity_law is None:
            return Y
        return self.capacity_law.inverse_integral(Y / self.material.density, T_guess)

    def cvode_prepare(self, T: np.ndarray, radius: np.ndarray, bc: Boundary) -> HeatBatch:
        """Per-batch constants for :meth:`cvode_rhs`."""
        batch = self.prepare(radius, bc)
        batch.T_guess = T.copy()
        return batch

    def cvode_rhs(
        self, Y: np.ndarray, batch: HeatBatch, out: np.ndarray, out_quad: np.ndarray
    ) -> None:
        """Write the state's derivative into ``out`` and the heat flow (W) into ``out_quad``."""
        T = Y
        if self.capacity_law is not None:
            T = batch.T_guess = self.from_cvode(Y, batch.T_guess)
        _, q_in = self.rhs_batch(T, batch, out)
        out_quad[:, 0] = q_in

    # -- geometry scaled to each particle -------------------------------------
    def capacity(self, radius: np.ndarray) -> np.ndarray:
        """Node heat capacities ``C_i`` in J/K, shape (n, M)."""
        return np.multiply.outer(cube(radius), self.capacity_unit)

    def conductance(self, radius: np.ndarray) -> np.ndarray:
        """Face conductances ``G_f`` in W/K, shape (n, M - 1)."""
        return np.multiply.outer(radius, self.conductance_unit)

    def energy(self, T: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Stored energy ``sum_i rho V_i H(T_i)`` in J, shape (n,) (``H = c_p T`` if constant)."""
        if self.capacity_law is not None:
            H = self.capacity_law.integral(T)
            return cube(radius) * node_sum(H, self.material.density * self.grid.volume)
        return cube(radius) * node_sum(T, self.capacity_unit)

    def surface_energy_jump(
        self, radius: np.ndarray, T_old: np.ndarray, T_new: np.ndarray
    ) -> np.ndarray:
        """Energy (J) that setting the surface node from ``T_old`` to ``T_new`` adds."""
        if self.capacity_law is not None:
            dH = self.capacity_law.integral(T_new) - self.capacity_law.integral(T_old)
            return self.material.density * self.grid.volume[-1] * cube(radius) * dH
        return self.capacity_unit[-1] * cube(radius) * (T_new - T_old)

    def volume(self, radius: np.ndarray) -> np.ndarray:
        """Particle volume in m^3, shape (n,)."""
        return self.grid.total_volume * cube(radius)

    # -- right-hand side -------------------------------------------------------
    #: the per-step constants depend on the boundary data only (see CvodeIntegrator)
    constants_follow_state = False

    def surface_terms(
        self, radius: np.ndarray, bc: Boundary, out: np.ndarray | None = None
    ) -> SurfaceTerms:
        """The surface heat law for radii ``radius`` (m) and boundary data ``bc``.

        ``out`` (shape (n,)) receives ``q_const`` if given.
        """
        if self.dirichlet:  # what the held node conducts inward, less the source it absorbs
            q = np.multiply(cube(radius), -self.grid.volume[-1], out=out)
            q *= bc["q_source"]
            return SurfaceTerms(q, None, None, radius * self.face_unit[-1])
        area = np.multiply(radius, self.grid.surface_area, out=out)
        area *= radius
        rad = area * (self.material.emissivity * STEFAN_BOLTZMANN) if self.radiates else None
        hA = area * bc["h_fluid"] if out is None else np.multiply(area, bc["h_fluid"])
        return surface_terms(hA, bc, rad, out=out)

    def surface_flow(self, T: np.ndarray, radius: np.ndarray, bc: Boundary) -> np.ndarray:
        """Instantaneous heat flow into the particle through its surface, W, shape (n,)."""
        return self._surface_flow(T, self.surface_terms(radius, bc))

    def _surface_flow(self, T: np.ndarray, terms: SurfaceTerms) -> np.ndarray:
        """:meth:`surface_flow` with the step's :class:`SurfaceTerms`."""
        if not self.dirichlet:
            return terms.flow(T[:, -1])
        if self.conductivity_law is not None:
            lam = self.conductivity_law(T[:, -2:])
            g = terms.face * (0.5 * (lam[:, 0] + lam[:, 1]))
        else:
            g = terms.face * self.material.conductivity
        return g * (T[:, -1] - T[:, -2]) + terms.q_const

    def prepare(self, radius: np.ndarray, bc: Boundary) -> HeatBatch:
        """Per-batch constants of the right-hand side, computed once per coupling step."""
        r3 = cube(radius)
        source = None
        if np.any(bc["q_source"] != 0.0):
            source = np.multiply.outer(r3 * bc["q_source"], self.grid.volume)
            if self.dirichlet:
                source[:, -1] = 0.0
        geometry = (
            np.multiply.outer(radius, self.face_unit) if self.conductivity_law is not None else None
        )
        inv_capacity = (
            1.0 / np.multiply.outer(r3, self.grid.volume)  # -> d(rho H)/dt
            if self.capacity_law is not None
            else 1.0 / self.capacity(radius)
        )
        return HeatBatch(
            radius=radius,
            bc=bc,
            conductance=self.conductance(radius),
            inv_capacity=inv_capacity,
            source=source,
            flow=np.empty((radius.size, self.n_nodes - 1)),
            face_geometry=geometry,
            surface=self.surface_terms(radius, bc),
        )

    def rhs(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, out: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Time derivative ``dT/dt`` (K/s, shape (n, M)) and the surface flow ``Q_in`` (W, (n,))."""
        return self.rhs_batch(T, self.prepare(radius, bc), np.empty_like(T) if out is None else out)

    def rhs_batch(
        self, T: np.ndarray, batch: HeatBatch, out: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`rhs` with the constants of :meth:`prepare`; ``out`` may be a strided view."""
        flow = np.subtract(T[:, 1:], T[:, :-1], out=batch.flow)
        if batch.face_geometry is not None:
            flow *= self.face_conductance(T, batch.face_geometry)
        else:
            flow *= batch.conductance  # W from node i+1 into node i
        out[:, :-1] = flow
        out[:, -1] = 0.0
        out[:, 1:] -= flow
        if batch.source is not None:
            out += batch.source
        q_in = self._surface_flow(T, batch.surface)
        if self.dirichlet:
            out[:, -1] = 0.0  # the held surface node does not change
        else:
            out[:, -1] += q_in
        out *= batch.inv_capacity
        return out, q_in

    # -- linear form for the exact propagator ---------------------------------
    def linear_system(self, radius: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Matrices of ``dT/dt = A T + B u`` with inputs ``u = [u_s, q_source]``.

        ``u_s = h 4 pi R^2 T_fluid + sum of the heat flows`` (W; :class:`SurfaceTerms`'s
        ``q_const`` without radiation) for flux scenes and 0 for Dirichlet scenes (the
        held surface node carries ``T_wall``).

        Parameters
        ----------
        radius, h : ndarray, shape (k,)
            Radius (m) and heat-transfer coefficient (W/(m^2 K)) of each class.

        Returns
        -------
        A : ndarray, shape (k, M, M), 1/s
        B : ndarray, shape (k, M, 2), K/J and K m^3/J

        """
        if not self.is_linear:
            raise ValueError(
                "radiation or a temperature-dependent conductivity makes the "
                "heat equation nonlinear: no linear system"
            )
        k, m = radius.size, self.n_nodes
        g = self.conductance(radius)  # (k, M-1)
        lap = np.zeros((k, m, m))
        i = np.arange(m - 1)
        lap[:, i, i] += g
        lap[:, i + 1, i + 1] += g
        lap[:, i, i + 1] -= g
        lap[:, i + 1, i] -= g
        inv_c = 1.0 / self.capacity(radius)  # (k, M)
        B = np.zeros((k, m, 2))
        B[:, :, 1] = 1.0 / self.material.volumetric_heat_capacity
        if self.dirichlet:
            lap[:, -1, :] = 0.0
            B[:, -1, 1] = 0.0
        else:
            lap[:, -1, -1] += self.grid.surface_area * radius**2 * h
            B[:, -1, 0] = inv_c[:, -1]
        A = -lap * inv_c[:, :, None]
        return A, B

    def surface_input(
        self, radius: np.ndarray, bc: Boundary, out: np.ndarray | None = None
    ) -> np.ndarray:
        """The input ``u_s`` of :meth:`linear_system` in W, shape (n,) (into ``out`` if given)."""
        if self.dirichlet:
            if out is None:
                return np.zeros_like(radius)
            out[...] = 0.0
            return out
        columns = (radius, bc["h_fluid"], bc["T_fluid"], *(bc[name] for name in HEAT_FLOWS))
        fused = (
            len(columns) == 5
            and radius.shape[0] >= FUSED_MIN
            and all(_plain_column(c, radius.shape) for c in columns)
        )
        if fused and (out is None or _plain_column(out, radius.shape)):
            out = np.empty(radius.shape[0]) if out is None else out
            _flux_input(radius, self.grid.surface_area, *columns[1:], out)
            return out
        return self._numpy_surface_input(radius, bc, out)

    def _numpy_surface_input(
        self, radius: np.ndarray, bc: Boundary, out: np.ndarray | None
    ) -> np.ndarray:
        """:meth:`surface_input` of a flux surface with numpy (in place: no temporaries)."""
        u = np.multiply(radius, self.grid.surface_area, out=out)
        u *= radius
        u *= bc["h_fluid"]  # hA
        return surface_terms(u, bc, out=u).q_const  # no radiation: linear

    def node_major(self):
        """The same model in the nodes x particles layout (:mod:`.heat_nodemajor`)."""
        from parscale.server.models.heat_nodemajor import NodeMajorHeat  # imports this module

        return NodeMajorHeat(self)

    # -- outputs --------------------------------------------------------------
    def mean_temperature(self, T: np.ndarray) -> np.ndarray:
        """Volume-average temperature in K, shape (n,)."""
        return self.grid.volume_average(T)
