"""Material properties of a particle: constant, or a porous mixture of phases.

The conductivity and the heat capacity may also be laws of temperature
(:class:`PropertyLaw`: a polynomial or a piecewise-linear table, with exact
integral, derivative and Newton inverse); the heat and porous models evaluate them
per node and take each face's conductivity as the mean of its two nodes'. A porous
particle's node energy ``rho H(T) + offset T`` and its inverse are
:meth:`Material.enthalpy_density` and :meth:`Material.solve_energy_density`.

A porous particle is given as phases (solid, liquid, gas, ...) with volume
fractions summing to one. Like the original ParScale, conductivity and density
are volume-fraction averages of the phase values. The volumetric heat capacity
is the energy-consistent sum ``sum(eps_i rho_i c_i)``; the reported mixture heat
capacity is that divided by the mixture density (mass-weighted). The original
averaged ``c`` by volume fraction instead; the two agree when all phases share
one heat capacity.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numba
import numpy as np
from numba.extending import register_jitable
from parscale.server.config import Table, check_number, config_error

STEFAN_BOLTZMANN = 5.670374419e-8  # W/(m^2 K^4)


#: Temperature at which a property law's representative value is reported, K.
REFERENCE_TEMPERATURE = 300.0
#: Default temperature of a porous particle's species enthalpies, K (see
#: ``Material.reference_temperature``).
ENTHALPY_REFERENCE_TEMPERATURE = 298.15


def newton_inverse(
    law: PropertyLaw, y: np.ndarray, T: np.ndarray, iterations: int, scale: float = 1.0, offset=0.0
) -> np.ndarray:
    """``T`` with ``scale integral(T) + offset T = y``, by Newton from ``T`` (updated).

    ``law`` > 0 and ``offset`` >= 0 make the left side increasing. Entries that have
    not converged to 1e-13 relative after ``iterations`` are NaN, so that the state is
    refused as not physical rather than returned silently wrong.
    """
    converged = np.zeros(np.shape(T), bool)
    for _ in range(iterations):
        step = (scale * law.integral(T) + offset * T - y) / (scale * law(T) + offset)
        T = T - step
        converged = np.abs(step) <= 1e-13 * np.abs(T)
        if np.all(converged):
            return T
    return np.where(converged, T, np.nan)


# -- the laws, written once: plain Python on arrays, compiled in the numba kernels ----------
# ``register_jitable``: Python callers run this source unchanged (on arrays or scalars);
# compiled kernels (:mod:`~parscale.server.integrators.ros2_kernels`) inline the same
# source for scalars. Polynomials: ``c[k]`` the coefficient of ``T^k``; tables: points
# ``Tp`` (increasing), ``values`` and :func:`table_points` (the integral at the points).
@register_jitable
def poly_value(c: np.ndarray, T):
    """``sum_k c[k] T^k`` by Horner (a scalar for a constant polynomial)."""
    acc = c[-1]
    for k in range(c.size - 2, -1, -1):
        acc = acc * T + c[k]
    return acc


@register_jitable
def poly_slope(c: np.ndarray, T):
    """``sum_k k c[k] T^(k-1)`` by Horner (a scalar for a linear polynomial)."""
    acc = (c.size - 1) * c[-1] if c.size > 1 else 0.0
    for k in range(c.size - 2, 0, -1):
        acc = acc * T + k * c[k]
    return acc


@register_jitable
def poly_lanes(  # noqa: PLR0913 - the values' layout
    c: np.ndarray, slope: bool, x: np.ndarray, x0: int, out: np.ndarray, o0: int, n: int,
    rows: int = 1, stride: int = 0,
):  # fmt: skip
    """:func:`poly_value` (``slope``: :func:`poly_slope`) of runs of values, in place.

    ``x[x0 : x0 + n]`` into ``out[o0 : o0 + n]``, and the ``rows - 1`` runs of ``n``
    values ``stride`` further on each into ``out`` as far on.

    The same Horner operations, value by value (bit for bit the same results), with the
    loop over a run innermost: the compiled kernels' form (SIMD over the lanes of
    :mod:`~parscale.server.integrators.ros2_kernels`). ``out`` may be ``x`` at other
    offsets.
    """
    size = c.size
    for r in range(rows):
        xr, orow = x0 + r * stride, o0 + r * stride
        top = size - 1
        if slope:
            if size < 2:
                for k in range(n):
                    out[np.uint64(orow + k)] = 0.0
                continue
            first = (size - 1) * c[top]
            for k in range(n):
                out[np.uint64(orow + k)] = first
            top -= 1
            low = 1
        else:
            for k in range(n):
                out[np.uint64(orow + k)] = c[top]
            top -= 1
            low = 0
        for j in range(top, low - 1, -1):
            cj = j * c[j] if slope else c[j]
            for k in range(n):
                out[np.uint64(orow + k)] = out[np.uint64(orow + k)] * x[np.uint64(xr + k)] + cj


@register_jitable
def poly_integral(c: np.ndarray, T):
    """``sum_k c[k] T^(k+1) / (k+1)``, ``int_0^T`` of :func:`poly_value`, by Horner."""
    acc = 0.0
    for k in range(c.size - 1, 0, -1):
        acc = (acc + c[k] / (k + 1)) * T
    return (acc + c[0]) * T


@register_jitable
def table_segment(Tp: np.ndarray, T: float) -> int:
    """How many table points are <= ``T``, less one (``searchsorted(.., "right") - 1``).

    NaN counts as above every point, as in numpy's sort order.
    """
    if not T == T:
        return Tp.size - 1
    lo, hi = 0, Tp.size
    while lo < hi:
        mid = (lo + hi) // 2
        if Tp[mid] <= T:
            lo = mid + 1
        else:
            hi = mid
    return lo - 1


@register_jitable
def table_value(Tp: np.ndarray, v: np.ndarray, T: float) -> float:
    """Linear interpolation in ``(Tp, v)``, constant beyond the ends (``np.interp``)."""
    n = Tp.size
    if n == 1:
        return v[0]
    if not T == T:
        return T
    if T <= Tp[0]:
        return v[0]
    if T >= Tp[n - 1]:
        return v[n - 1]
    j = table_segment(Tp, T)
    slope = (v[j + 1] - v[j]) / (Tp[j + 1] - Tp[j])
    return slope * (T - Tp[j]) + v[j]


@register_jitable
def table_slope(Tp: np.ndarray, v: np.ndarray, T: float) -> float:
    """The slope of ``T``'s segment (the one above a table point); 0 beyond the ends."""
    n = Tp.size
    if n < 2 or T < Tp[0] or T >= Tp[n - 1]:
        return 0.0
    j = min(max(table_segment(Tp, T), 0), n - 2)
    return (v[j + 1] - v[j]) / (Tp[j + 1] - Tp[j])


@register_jitable
def table_points(Tp: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``int_0^Tp[i]`` of the table (``v[0] T`` below the first point, then trapezoids)."""
    out = np.empty(Tp.size)
    out[0] = v[0] * Tp[0]
    acc = 0.0
    for i in range(1, Tp.size):
        acc += 0.5 * (v[i] + v[i - 1]) * (Tp[i] - Tp[i - 1])
        out[i] = v[0] * Tp[0] + acc
    return out


@register_jitable
def table_integral(Tp: np.ndarray, v: np.ndarray, points: np.ndarray, T: float) -> float:
    """``int_0^T`` of :func:`table_value`; ``points`` from :func:`table_points`."""
    n = Tp.size
    if T < Tp[0]:
        return v[0] * T
    j = min(max(table_segment(Tp, T), 0), n - 1)
    dT = T - Tp[j]
    slope = 0.0
    if T > Tp[0] and j < n - 1:
        slope = (v[j + 1] - v[j]) / (Tp[j + 1] - Tp[j])
    return points[j] + v[j] * dT + 0.5 * slope * dT * dT


#: What :func:`_table_map` evaluates.
VALUE, SLOPE, INTEGRAL = 0, 1, 2


@numba.njit(cache=True)
def _table_loop(what, Tp, v, T, out):  # pragma: no cover - compiled
    points = table_points(Tp, v)
    for i in range(T.size):
        if what == VALUE:
            out[i] = table_value(Tp, v, T[i])
        elif what == SLOPE:
            out[i] = table_slope(Tp, v, T[i])
        else:
            out[i] = table_integral(Tp, v, points, T[i])


def _table_map(what: int, Tp: np.ndarray, v: np.ndarray, T) -> np.ndarray:
    """A table law's value, slope or integral at temperatures ``T`` (any shape)."""
    T = np.asarray(T, float)
    flat = np.ascontiguousarray(T).reshape(-1)
    out = np.empty(flat.size)
    _table_loop(what, np.ascontiguousarray(Tp, float), np.ascontiguousarray(v, float), flat, out)
    return out.reshape(T.shape)


def _full(value, T) -> np.ndarray:
    """``value`` in the shape of ``T`` (a constant law's scalar broadcast)."""
    return np.full(np.shape(T), value) if np.ndim(value) == 0 else value


@dataclass(frozen=True)
class PropertyLaw:
    """A property as a function of temperature: a polynomial or a piecewise-linear table.

    ``kind = "polynomial"``: ``value(T) = sum_k coefficients[k] T^k``;
    ``kind = "table"``: linear interpolation in ``(T, values)``, constant beyond the ends.
    """

    kind: str
    T: np.ndarray = field(default_factory=lambda: np.zeros(0))
    values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    coefficients: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __call__(self, T: np.ndarray) -> np.ndarray:
        """The property at temperatures ``T`` (any shape)."""
        if self.kind == "table":
            return _table_map(VALUE, self.T, self.values, T)
        return _full(poly_value(self.coefficients, T), T)

    def integral(self, T: np.ndarray) -> np.ndarray:
        """``int_0^T value dT'`` (the specific enthalpy for a heat capacity), any shape."""
        T = np.asarray(T, float)
        if self.kind == "polynomial":
            return _full(poly_integral(self.coefficients, T), T)
        return _table_map(INTEGRAL, self.T, self.values, T)

    def derivative(self, T: np.ndarray) -> np.ndarray:
        """``d value / dT`` at temperatures ``T`` (any shape); a table's is its segment's slope.

        Tables are constant beyond their ends (slope 0); at a table point the slope is
        that of the segment above it.
        """
        T = np.asarray(T, float)
        if self.kind == "polynomial":
            return _full(poly_slope(self.coefficients, T), T)
        return _table_map(SLOPE, self.T, self.values, T)

    def inverse_integral(self, H: np.ndarray, T_guess: np.ndarray) -> np.ndarray:
        """``T`` with ``integral(T) = H`` (the law must be > 0), by Newton from ``T_guess``.

        Entries not converged after 30 iterations are NaN (see :func:`newton_inverse`).
        """
        return newton_inverse(self, H, np.array(T_guess, float, copy=True), 30)

    def describe(self) -> dict:
        """The law as the scene wrote it (for ``hello`` and summaries)."""
        if self.kind == "table":
            return {"T": self.T.tolist(), "value": self.values.tolist()}
        return {"polynomial": self.coefficients.tolist()}

    @classmethod
    def read(cls, value, key: str, minimum: float = 0.0) -> PropertyLaw:
        """Read ``{ T = [...], value = [...] }`` or ``{ polynomial = [a0, a1, ...] }``.

        The law must stay > ``minimum`` where it is used: tables are checked at their
        points; polynomials on 1-5000 K.
        """
        t = Table(value, key)
        if t.has("polynomial") == t.has("T"):
            raise config_error(
                key, "give either { polynomial = [a0, a1, ...] } or { T = [...], value = [...] }"
            )
        if t.has("polynomial"):
            raw = t.raw("polynomial")
            if not isinstance(raw, list) or not raw:
                raise config_error(t.key("polynomial"), "expected a non-empty list of numbers")
            coef = np.array([check_number(f"{key}.polynomial[{i}]", v) for i, v in enumerate(raw)])
            t.done()
            law = cls("polynomial", coefficients=coef)
            probe = law(np.linspace(1.0, 5000.0, 5000))
            if (probe <= minimum).any():
                raise config_error(
                    key, f"the polynomial must stay > {minimum:g} for 1 K <= T <= 5000 K"
                )
            return law
        Ts, vals = t.raw("T"), t.raw("value")
        if not isinstance(Ts, list) or not isinstance(vals, list) or len(Ts) != len(vals) or not Ts:
            raise config_error(key, "a table needs equally long, non-empty 'T' and 'value' lists")
        T = np.array(
            [
                check_number(f"{key}.T[{i}]", v, minimum=0.0, exclusive=True)
                for i, v in enumerate(Ts)
            ]
        )
        v = np.array(
            [
                check_number(f"{key}.value[{i}]", x, minimum=minimum, exclusive=True)
                for i, x in enumerate(vals)
            ]
        )
        t.done()
        if np.any(np.diff(T) <= 0):
            raise config_error(t.key("T"), "temperatures must increase strictly")
        return cls("table", T=T, values=v)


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
    conductivity_law, heat_capacity_law : PropertyLaw or None
        Temperature-dependent conductivity or heat capacity (then ``conductivity`` or
        ``heat_capacity`` is its value at :data:`REFERENCE_TEMPERATURE`); None for a
        constant.
    reference_temperature : float or None
        K: where the formation, reaction and latent enthalpies of a porous particle's
        species apply when species carry heat capacities (see
        :mod:`~parscale.server.models.porous`); None when not given
        (:data:`ENTHALPY_REFERENCE_TEMPERATURE`).

    """

    density: float
    heat_capacity: float
    conductivity: float
    emissivity: float = 0.0
    phases: tuple[Phase, ...] = ()
    conductivity_law: PropertyLaw | None = None
    heat_capacity_law: PropertyLaw | None = None
    reference_temperature: float | None = None

    @property
    def constant(self) -> bool:
        """Whether every property is a constant."""
        return self.conductivity_law is None and self.heat_capacity_law is None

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

    # -- energy densities (a porous particle's node energy; see models.porous) ----------
    def enthalpy_density(self, T: np.ndarray) -> np.ndarray:
        """``rho H(T)`` in J/m^3 (``H = int_0^T c_p``; ``rho c_p T`` if constant), any shape."""
        if self.heat_capacity_law is None:
            return self.volumetric_heat_capacity * T
        return self.density * self.heat_capacity_law.integral(T)

    def volumetric_heat_capacity_at(self, T: np.ndarray) -> np.ndarray:
        """``rho c_p(T)`` in J/(m^3 K), the shape of ``T``."""
        if self.heat_capacity_law is None:
            return np.full(np.shape(T), self.volumetric_heat_capacity)
        return self.density * self.heat_capacity_law(T)

    def solve_energy_density(
        self, y: np.ndarray, offset: np.ndarray, T_guess: np.ndarray | None = None
    ) -> np.ndarray:
        """``T`` with ``rho H(T) + offset T = y`` (J/m^3; ``offset`` >= 0 in J/(m^3 K)).

        Exact for a constant heat capacity; Newton from ``T_guess`` (default: the
        solution for the heat capacity at :data:`REFERENCE_TEMPERATURE`) for a law.
        Entries not converged after 50 iterations are NaN (the state is then refused).
        """
        if self.heat_capacity_law is None:
            return y / (self.volumetric_heat_capacity + offset)
        T = (
            y / (self.volumetric_heat_capacity + offset)
            if T_guess is None
            else np.array(T_guess, float, copy=True)
        )
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            return newton_inverse(self.heat_capacity_law, y, T, 50, self.density, offset)

    @classmethod
    def from_table(cls, table: Table) -> Material:
        """Read ``[material]``: either the three constants or ``[material.phases.*]``."""
        emissivity = table.number("emissivity", 0.0, minimum=0.0, maximum=1.0)
        reference = (
            table.number("reference_temperature", minimum=0.0, exclusive=True)
            if table.has("reference_temperature")
            else None
        )
        if table.has("phases"):
            for name in ("density", "heat_capacity", "conductivity"):
                if table.has(name):
                    raise config_error(
                        table.key(name), "give either constant properties or phases, not both"
                    )
            material = cls._mixture(table.table("phases"), emissivity)
        else:
            laws, values = {}, {}
            for name in ("conductivity", "heat_capacity"):
                raw = table.raw(name)
                if isinstance(raw, dict):
                    laws[name] = PropertyLaw.read(raw, table.key(name))
                    values[name] = float(laws[name](REFERENCE_TEMPERATURE))
                else:
                    values[name] = table.number(name, minimum=0.0, exclusive=True)
            material = cls(
                density=table.number("density", minimum=0.0, exclusive=True),
                heat_capacity=values["heat_capacity"],
                conductivity=values["conductivity"],
                emissivity=emissivity,
                conductivity_law=laws.get("conductivity"),
                heat_capacity_law=laws.get("heat_capacity"),
            )
        table.done()
        if reference is not None:
            material = replace(material, reference_temperature=reference)
        return material

    @classmethod
    def _mixture(cls, phases_table: Table, emissivity: float) -> Material:
        phases = []
        for name in phases_table.names():
            t = phases_table.table(name)
            phases.append(
                Phase(
                    name=name,
                    fraction=t.number("fraction", minimum=0.0, maximum=1.0),
                    density=t.number("density", minimum=0.0),
                    heat_capacity=t.number("heat_capacity", minimum=0.0),
                    conductivity=t.number("conductivity", minimum=0.0),
                )
            )
            t.done()
        phases_table.done()
        if not phases:
            raise config_error(phases_table.key(""), "at least one phase is required")
        total = sum(p.fraction for p in phases)
        if abs(total - 1.0) > 1e-9:
            raise config_error(
                phases_table.key("fraction"), f"phase fractions must sum to 1, got {total:.12g}"
            )
        density = sum(p.fraction * p.density for p in phases)
        rho_c = sum(p.fraction * p.density * p.heat_capacity for p in phases)
        conductivity = sum(p.fraction * p.conductivity for p in phases)
        if density <= 0 or rho_c <= 0 or conductivity <= 0:
            raise config_error(
                phases_table.key(""),
                "the averaged density, heat capacity and conductivity must be > 0",
            )
        return cls(
            density=density,
            heat_capacity=rho_c / density,
            conductivity=conductivity,
            emissivity=emissivity,
            phases=tuple(phases),
        )
