"""The reduced shrinking-core model: film, ash-layer diffusion and reaction in series.

A cheap alternative to the resolved :mod:`~parscale.server.models.porous` model for
a particle of constant radius ``R`` whose solid B is consumed by a gas A (Levenspiel,
*Chemical Reaction Engineering*, 3rd ed., ch. 25, the shrinking-core model)::

    A(gas) + b B(solid) -> products          first order in A at the core surface

Pseudo-steady state: the gas in the ash layer adjusts instantly to the unreacted
core of radius ``r_c``. The molar flow of A into the particle (kmol/s) is::

    N_A = 4 pi R^2 c_Ag / (1/k_m + R (R - r_c) / (r_c D_e) + R^2 / (r_c^2 k_s))

with ``k_m`` the film coefficient (m/s), ``D_e`` the ash-layer effective diffusivity
(m^2/s), ``k_s`` the surface rate constant (m/s, Arrhenius in the particle
temperature) and ``c_Ag`` the ambient concentration (kmol/m^3). The solid follows
``dN_B/dt = -b N_A`` with ``N_B = rho_B (4/3) pi r_c^3``, and ``X = 1 - (r_c/R)^3``.

The resistances add in series, so with constant data the time from ``X = 0`` to ``X``
is the sum of the three single-resistance times (Levenspiel ch. 25: film, ash and
reaction control, and their combination)::

    t(X) = tau_film X + tau_ash (1 - 3 (1-X)^(2/3) + 2 (1-X)) + tau_rxn (1 - (1-X)^(1/3))
    tau_film = rho_B R / (3 b k_m c_Ag)
    tau_ash  = rho_B R^2 / (6 b D_e c_Ag)
    tau_rxn  = rho_B R / (b k_s c_Ag)

A coupling step with boundary data and temperature held is therefore exact in time:
``t(X_new) = t(X_old) + dt``. In the core fraction ``u = r_c / R`` this is a cubic in
the decrease ``d = u_old - u_new`` (:func:`core_decrease`), solved to round-off by a
safeguarded Newton iteration, capped at ``u = 0`` (full conversion). The state is
``u`` itself (not ``X``), which keeps ``1 - X = u^3`` accurate to the end.

(Integrate ``dt = -rho_B r_c^2 S(r_c) / (b R^2 c_Ag) dr_c`` from ``R`` to ``r_c``, ``S`` the
sum of the three resistances: each term gives one ``tau``.)

Matching the resolved model: for a gas first order and a solid zero order (the Wen
case) at a large Thiele modulus ``phi = R sqrt(k_A / D_e)`` (``k_A`` the volumetric
rate constant of A), the resolved particle follows film + ash control (``k_s`` very
large), *not* ``k_s = sqrt(k_A D_e)``: the solid converted ahead of the front offsets
the reaction zone's resistance. It lags by ``rho_B / (2 b k_A c_Ag) = 3 tau_ash / phi^2``
(see tests/test_shrinking_core.py).

A particle whose product does not stay (an ash-free burning char, ``size =
"shrinking"``: Levenspiel's shrinking spherical particle) has no ash layer: the
whole particle is the core, ``r = R`` shrinks, and with film and reaction in series
``dR/dt = -b c_Ag / (rho_B (1/k_m + 1/k_s))``: constant for held data, so the step is
exact again, ``R(t + dt) = R - b c_Ag dt / (rho_B (1/k_m + 1/k_s))``. The state is then
``u = R / R_0`` (``X = 1 - u^3``) and the particle's radius changes with it; it stops
at ``u = SHRINK_FLOOR`` (or the smallest radius a particle may have), where it is
burnt out for every practical purpose and should be removed by the DEM.

Units: lengths m, concentrations kmol/m^3, molar flows kmol/s (+ into the
particle), heat W (+ released in the particle), enthalpy J per kmol of A.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from parscale.protocol.fields import RADIUS_RANGE
from parscale.server.config import Table, config_error
from parscale.server.models.kinetics import arrhenius

#: Per-gas-species boundary fields the model reads (names as in the resolved model).
SHRINKING_CORE_BOUNDARY = ("c_fluid", "k_mass")
#: Newton iterations allowed before a particle is reported unconverged (bisection bound: 64).
MAX_ITERATIONS = 100
#: ``R / R_0`` at which a shrinking particle stops (X = 1 - 1e-9), and the smallest radius, m.
SHRINK_FLOOR, RADIUS_FLOOR = 1e-3, RADIUS_RANGE[0]
#: What ``size`` may be: the particle keeps its size (an ash layer grows), or shrinks.
SIZES = ("unchanging", "shrinking")
_EPS = np.finfo(float).eps


@dataclass(frozen=True)
class ShrinkingCoreStep:
    """What :meth:`ShrinkingCore.step` returns for a batch of n particles.

    Attributes
    ----------
    core : ndarray, shape (n,)
        Core fraction ``r_c / R`` after the step.
    consumed : ndarray, shape (n,)
        kmol of gas A consumed over the step (exact; ``b`` times that of B).
    N_surface : ndarray, shape (n, G)
        Mean molar flow of each gas species over the step, kmol/s, + into the
        particle (A: ``consumed / dt``; products: ``-nu_p consumed / dt``).
    Q_reaction : ndarray, shape (n,)
        Mean reaction heat over the step, W, + released (``-dH consumed / dt``).
    ok : ndarray of bool, shape (n,)
        False where the iteration did not converge (never seen; kept as data).
    iterations : int
        Newton iterations of the slowest particle.

    """

    core: np.ndarray
    consumed: np.ndarray
    N_surface: np.ndarray
    Q_reaction: np.ndarray
    ok: np.ndarray
    iterations: int


def time_scales(radius, k_mass, D_e, k_s) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scaled single-resistance times ``a = tau b c_Ag / rho_B``, each in s.

    ``a_film = R / (3 k_m)``, ``a_ash = R^2 / (6 D_e)``, ``a_rxn = R / k_s``; inf where
    the coefficient is 0 (that resistance blocks the flow).
    """
    R = np.asarray(radius, float)
    with np.errstate(divide="ignore"):
        return (
            R / (3.0 * np.asarray(k_mass, float)),
            R * R / (6.0 * np.asarray(D_e, float)),
            R / np.asarray(k_s, float),
        )


def conversion_time(X, a_film, a_ash, a_rxn) -> np.ndarray:
    """Scaled Levenspiel time ``t(X) b c_Ag / rho_B`` from ``X = 0`` (s), any broadcast shape."""
    u = np.cbrt(1.0 - np.asarray(X, float))
    return a_film * (1.0 - u**3) + a_ash * (1.0 - 3.0 * u * u + 2.0 * u**3) + a_rxn * (1.0 - u)


def _increment(d, u, a_film, a_ash, a_rxn):
    """Scaled time to go from core fraction ``u`` to ``u - d`` and its derivative in ``d``.

    ``h(d) = a_film (u^3 - w^3) + a_ash (3 (u^2 - w^2) - 2 (u^3 - w^3)) + a_rxn d``,
    ``w = u - d``, written with the factor ``d`` taken out so that small steps keep
    full relative precision; ``h'(d) = 3 a_film w^2 + 6 a_ash w (1 - w) + a_rxn``.
    """
    w = u - d
    cubes = d * (3.0 * u * u - 3.0 * u * d + d * d)  # u^3 - w^3
    ash = d * (6.0 * u * (1.0 - u) - 3.0 * d * (1.0 - 2.0 * u) - 2.0 * d * d)
    h = a_film * cubes + a_ash * ash + a_rxn * d
    dh = 3.0 * a_film * w * w + 6.0 * a_ash * w * ((1.0 - u) + d) + a_rxn
    return h, dh


def core_decrease(u, target, a_film, a_ash, a_rxn) -> tuple[np.ndarray, np.ndarray, int]:
    """Solve ``h(d) = target`` for the core-fraction decrease ``d`` in ``[0, u]``, batched.

    ``h`` (see :func:`_increment`) is non-decreasing on ``[0, u]``; where ``h(u) <=
    target`` the core is used up within the step and ``d = u``. Newton steps that leave
    the bracket, or do not halve the residual's bound, are replaced by bisection
    (Numerical Recipes' ``rtsafe``), so each iteration at least halves the bracket.

    Returns
    -------
    d : ndarray, shape (n,)
    ok : ndarray of bool, shape (n,)
        Converged within :data:`MAX_ITERATIONS`.
    iterations : int

    """
    u = np.asarray(u, float)
    d = np.zeros_like(u)
    ok = np.ones(u.shape, bool)
    h_full, _ = _increment(u, u, a_film, a_ash, a_rxn)
    done = h_full <= target
    d[done] = u[done]
    live = np.flatnonzero(~done & (target > 0.0))
    if live.size == 0:
        return d, ok, 0
    u_, s = u[live], target[live]
    af, aa, ar = (np.broadcast_to(a, u.shape)[live] for a in (a_film, a_ash, a_rxn))
    lo, hi = np.zeros_like(u_), u_.copy()
    x = _first_guess(u_, s, h_full[live] - s, af, aa, ar)
    step_old = hi - lo
    active = np.arange(live.size)
    iterations = 0
    while active.size and iterations < MAX_ITERATIONS:
        iterations += 1
        xa, la, ha = x[active], lo[active], hi[active]
        f, df = _increment(xa, u_[active], af[active], aa[active], ar[active])
        f -= s[active]
        la = np.where(f < 0.0, xa, la)
        ha = np.where(f > 0.0, xa, ha)
        with np.errstate(divide="ignore", invalid="ignore"):
            correction = f / df
        newton = xa - correction
        inside = (newton >= la) & (newton <= ha)
        # a residual or a Newton correction at round-off ends the iteration (the residual
        # is noise there, so the halving test below must not send it back to bisection)
        converged = (np.abs(f) <= 4.0 * _EPS * s[active]) | (
            inside & (np.abs(correction) <= 4.0 * _EPS * xa)
        )
        bisect = ~inside | (np.abs(2.0 * f) > np.abs(step_old[active] * df))
        x_new = np.where(
            converged, np.where(inside, newton, xa), np.where(bisect, 0.5 * (la + ha), newton)
        )
        step = np.abs(x_new - xa)
        converged |= ha - la <= 4.0 * _EPS * ha
        x[active] = x_new
        lo[active], hi[active], step_old[active] = la, ha, step
        active = active[~converged]
    ok[live[active]] = False
    d[live] = x
    return d, ok, iterations


def _first_guess(u, s, left, a_film, a_ash, a_rxn) -> np.ndarray:
    """Starting decrease ``d`` for :func:`core_decrease`.

    ``left`` is the scaled time still left after the step (> 0).
    Near the start (``left >= s``) the root of the quadratic Taylor model
    ``h'(0) d + max(h''(0)/2, 0) d^2 = s`` (exact at ``u = 1`` under ash control, where
    ``h'(0) = 0``). Near the end, where ``h`` may flatten (film or ash control), from the
    remaining core ``w = u - d``: every term of ``t(w -> 0) = a_rxn w + a_ash w^2 (3 - 2w)
    + a_film w^3`` is >= 0, so ``w <= min(left/a_rxn, sqrt(left/a_ash),
    cbrt(left/a_film))``, within a factor 3 of the root.
    """
    A1 = 3.0 * a_film * u * u + 6.0 * a_ash * u * (1.0 - u) + a_rxn
    A2 = np.maximum(-3.0 * a_ash * (1.0 - 2.0 * u) - 3.0 * a_film * u, 0.0)
    start = 2.0 * s / (A1 + np.sqrt(A1 * A1 + 4.0 * A2 * s))
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.fmin(np.fmin(left / a_rxn, np.sqrt(left / a_ash)), np.cbrt(left / a_film))
    end = u - np.fmin(w, u)
    return np.clip(np.where(left < s, end, start), 0.0, u)


@dataclass(frozen=True)
class ShrinkingCore:
    """Batched shrinking-core particles of one scene.

    Per-particle state: the core fraction ``u = r_c / R`` (1 = unreacted, 0 = fully
    converted). Per-particle inputs: radius (m), temperature (K) for ``k_s``, and the
    boundary fields :data:`SHRINKING_CORE_BOUNDARY` of shape (n, G), of which only the
    reactant's column (0) is read.

    Attributes
    ----------
    gas : str
        Name of the reacting gas species A (gas column 0).
    b : float
        kmol of solid B consumed per kmol of A.
    rho_B : float
        Molar density of B in the unreacted core, kmol/m^3.
    D_e : float
        Effective diffusivity of A in the ash layer, m^2/s.
    A, beta, E : float
        ``k_s(T) = A T^beta exp(-E / (R T))`` in m/s (E in J/kmol; a constant
        ``k_s`` is ``A`` with ``beta = E = 0``).
    enthalpy : float
        Reaction enthalpy per kmol of A, J/kmol (< 0 exothermic).
    products : tuple of (str, float)
        Gas products and kmol released per kmol of A (gas columns 1, 2, ...).
    solid : str
        Name of the solid B (names the conversion column).
    defaults : tuple of (str, tuple of float)
        Default boundary values per field, one per gas species.
    shrinking : bool
        True for a shrinking particle (no ash layer; ``D_e`` unused, the radius
        follows ``u``), False for a shrinking core in a particle of unchanging size.

    """

    gas: str
    b: float
    rho_B: float
    D_e: float
    A: float
    beta: float = 0.0
    E: float = 0.0
    enthalpy: float = 0.0
    products: tuple[tuple[str, float], ...] = ()
    solid: str = "B"
    defaults: tuple[tuple[str, tuple[float, ...]], ...] = ()
    shrinking: bool = False

    # -- what the model declares ------------------------------------------------
    @property
    def gas_names(self) -> tuple[str, ...]:
        """Gas species in column order: the reactant, then the products."""
        return (self.gas, *(name for name, _ in self.products))

    @property
    def nu_gas(self) -> np.ndarray:
        """Molar flow into the particle per kmol of A consumed, per gas column, shape (G,)."""
        return np.array([1.0, *(-nu for _, nu in self.products)])

    #: boundary fields read, each (n, G) per gas species (only column 0, A, is used)
    boundary_fields = SHRINKING_CORE_BOUNDARY
    #: outputs: conversion (n, 1), N_surface (n, G) kmol/s, Q_reaction (n,) W
    outputs = ("conversion", "N_surface", "Q_reaction")

    @staticmethod
    def state_extras() -> dict[str, tuple[tuple[int, ...], float]]:
        """Per-particle state to store: name -> (shape per particle, initial value).

        Only ``core_fraction``, ``r_c / R`` (dimensionless, 1 = unreacted).
        """
        return {"core_fraction": ((), 1.0)}

    def boundary_defaults(self, field: str) -> np.ndarray:
        """Default values of a per-gas-species boundary field, shape (G,)."""
        return np.array(dict(self.defaults).get(field, (0.0,) * len(self.gas_names)))

    # -- physics -------------------------------------------------------------------
    def surface_rate(self, T) -> np.ndarray:
        """``k_s`` at the particle temperatures ``T`` (K), m/s, shape of ``T``."""
        k, _ = arrhenius(np.asarray(T, float), self.A, self.beta, self.E, derivative=False)
        return k

    def levenspiel_times(self, radius, bc: Mapping[str, np.ndarray], T):
        """``tau_film, tau_ash, tau_rxn`` (s) for constant data, each shape (n,)."""
        c = self._column(bc, "c_fluid")
        a = time_scales(radius, self._column(bc, "k_mass"), self.D_e, self.surface_rate(T))
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = self.rho_B / (self.b * c)
            return tuple(x * scale for x in a)

    def time_to_conversion(self, X, radius, bc: Mapping[str, np.ndarray], T) -> np.ndarray:
        """Levenspiel time (s) from ``X = 0`` to ``X`` (n,) with constant data."""
        return conversion_time(X, *self.levenspiel_times(radius, bc, T))

    def molar_flow(self, core, radius, bc: Mapping[str, np.ndarray], T) -> np.ndarray:
        """Instantaneous ``N_A`` (kmol/s, + into the particle), shape (n,).

        ``N_A = 4 pi R^2 c u^2 / (u^2/k_m + R u (1-u)/D_e + 1/k_s)`` (0 at ``u = 0``).
        """
        u = np.asarray(core, float)
        R = np.asarray(radius, float)
        c, km = self._column(bc, "c_fluid"), self._column(bc, "k_mass")
        ks = self.surface_rate(T)
        blocked = (km <= 0.0) | (ks <= 0.0) | (u <= 0.0)
        km_, ks_ = np.where(blocked, 1.0, km), np.where(blocked, 1.0, ks)
        if self.shrinking:  # R is the current radius, the whole particle reacts
            blocked |= u <= self._floor(_initial_radius(u, R))
            return np.where(blocked, 0.0, 4.0 * np.pi * R * R * c / (1.0 / km_ + 1.0 / ks_))
        resist = u * u / km_ + R * u * (1.0 - u) / self.D_e + 1.0 / ks_
        return np.where(blocked, 0.0, 4.0 * np.pi * R * R * c * u * u / resist)

    @staticmethod
    def _floor(R0: np.ndarray) -> np.ndarray:
        """Smallest ``u`` a shrinking particle of initial radius ``R0`` (m) reaches."""
        return np.maximum(SHRINK_FLOOR, RADIUS_FLOOR / R0)

    @staticmethod
    def _floor_radius(R0: np.ndarray) -> np.ndarray:
        """Smallest radius (m) a shrinking particle of initial radius ``R0`` reaches."""
        return np.maximum(SHRINK_FLOOR * R0, RADIUS_FLOOR)

    def step(self, core, radius, bc: Mapping[str, np.ndarray], T, dt: float) -> ShrinkingCoreStep:
        """Advance the core fractions (n,) exactly over ``dt`` (s) with data held.

        Parameters
        ----------
        core : ndarray, shape (n,)
            ``r_c / R`` at the start, in [0, 1]; not modified.
        radius : ndarray, shape (n,)
            m.
        bc : mapping
            ``c_fluid`` (kmol/m^3) and ``k_mass`` (m/s), shape (n, G) (or (n,) for the
            reactant alone).
        T : ndarray, shape (n,)
            Particle temperature, K (for ``k_s``).
        dt : float
            s, >= 0.

        """
        u = np.asarray(core, float)
        n = u.shape[0] if u.ndim == 1 else -1
        R = np.asarray(radius, float)
        if u.ndim != 1 or R.shape != (n,):
            raise ValueError(f"core and radius must have shape (n,), got {u.shape}, {R.shape}")
        if not np.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        c, km = self._column(bc, "c_fluid", n), self._column(bc, "k_mass", n)
        ks = np.broadcast_to(self.surface_rate(T), (n,))
        flows = (c > 0.0) & (km > 0.0) & (ks > 0.0) & (u > 0.0)
        if self.shrinking:
            return self._shrink(u, R, c, km, ks, flows, dt, bc, T)
        a = time_scales(R, np.where(flows, km, 1.0), self.D_e, np.where(flows, ks, 1.0))
        target = np.where(flows, self.b * c * dt / self.rho_B, 0.0)
        d, ok, iterations = core_decrease(u, target, *a)
        consumed = (
            (self.rho_B / self.b)
            * (4.0 * np.pi / 3.0)
            * R**3
            * d
            * (3.0 * u * u - 3.0 * u * d + d * d)
        )
        rate = consumed / dt if dt > 0 else self.molar_flow(u, R, bc, T)
        return ShrinkingCoreStep(
            u - d, consumed, rate[:, None] * self.nu_gas, -self.enthalpy * rate, ok, iterations
        )

    def _shrink(self, u, R, c, km, ks, flows, dt, bc, T) -> ShrinkingCoreStep:
        """The exact step of a shrinking particle: its radius falls linearly in time."""
        R0 = _initial_radius(u, R)
        km_, ks_ = np.where(flows, km, 1.0), np.where(flows, ks, 1.0)
        speed = np.where(flows, self.b * c / (self.rho_B * (1.0 / km_ + 1.0 / ks_)), 0.0)
        R_new = np.maximum(R - speed * dt, np.minimum(R, self._floor_radius(R0)))
        consumed = (
            (self.rho_B / self.b)
            * (4.0 * np.pi / 3.0)
            * (R - R_new)
            * (R * R + R * R_new + R_new * R_new)
        )
        rate = consumed / dt if dt > 0 else self.molar_flow(u, R, bc, T)
        return ShrinkingCoreStep(
            R_new / R0,
            consumed,
            rate[:, None] * self.nu_gas,
            -self.enthalpy * rate,
            np.ones(u.shape, bool),
            0,
        )

    def radius_after(self, core_before, core_after, radius) -> np.ndarray:
        """The particle radius (m) after a step from ``core_before`` to ``core_after``.

        Unchanged for a shrinking core; ``R u_after / u_before`` for a shrinking particle.
        """
        if not self.shrinking:
            return np.asarray(radius, float)
        R_new = radius * (np.asarray(core_after) / np.asarray(core_before))
        return np.maximum(R_new, np.minimum(radius, RADIUS_FLOOR))  # round-off at the floor

    # -- state checks and outputs -----------------------------------------------------
    @staticmethod
    def conversion(core) -> np.ndarray:
        """Conversion ``X = 1 - u^3`` of the solid, shape (n, 1)."""
        u = np.asarray(core, float)
        return (1.0 - u**3)[:, None]

    def amount(self, core, radius) -> np.ndarray:
        """Amount of unreacted B in each particle, kmol, shape (n,) (``radius``: current)."""
        r = np.asarray(radius) if self.shrinking else np.asarray(radius) * np.asarray(core)
        return self.rho_B * (4.0 * np.pi / 3.0) * r**3

    def valid_rows(self, core) -> np.ndarray:
        """Rows whose core fraction is finite and within [0, 1]; ``core`` (n,) or (n, 1).

        A shrinking particle's must be > 0 (it is its radius over the initial one).
        """
        u = np.asarray(core, float)
        u = u.reshape(u.shape[0], -1) if u.ndim else u
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(u) & ((u > 0.0) if self.shrinking else (u >= 0.0)) & (u <= 1.0)
        return ok.all(axis=1) if ok.ndim == 2 else ok

    def instant_rates(
        self, core, radius, bc: Mapping[str, np.ndarray], *, T_particle
    ) -> tuple[np.ndarray, np.ndarray]:
        """Rates now, in the integrators' layout.

        Zero surface heat flow (n,), and ``[Q_reaction (W), N_surface per gas
        (kmol/s)]`` (n, 1 + G).
        """
        u = np.asarray(core, float).reshape(-1)
        rate = self.molar_flow(u, radius, bc, T_particle) if u.size else np.zeros(0)
        return np.zeros(u.size), np.column_stack(
            [-self.enthalpy * rate, rate[:, None] * self.nu_gas]
        )

    def _column(self, bc: Mapping[str, np.ndarray], name: str, n: int | None = None):
        """The reactant's column of a boundary field given as (n, G) or (n,)."""
        if name not in bc:
            raise KeyError(
                f"boundary field {name!r} missing; the shrinking-core model reads "
                f"{', '.join(SHRINKING_CORE_BOUNDARY)}"
            )
        arr = np.asarray(bc[name], float)
        col = arr[:, 0] if arr.ndim == 2 else arr
        if n is not None and col.shape != (n,):
            raise ValueError(
                f"boundary field {name!r}: expected shape ({n}, G) or ({n},), got {arr.shape}"
            )
        return col


def _initial_radius(u: np.ndarray, R: np.ndarray) -> np.ndarray:
    """A shrinking particle's initial radius ``R / u`` (m; ``R`` where ``u`` is 0)."""
    return R / np.where(u > 0, u, 1.0)


def read_shrinking_core(t: Table) -> ShrinkingCore:
    """Read a ``[shrinking_core]`` table (see the module docstring for the symbols).

    Keys: ``gas`` (name of A, required), ``solid`` (name of B, default ``"B"``),
    ``size`` (``"unchanging"``, default, or ``"shrinking"``), ``b`` (default 1),
    ``rho_B`` (kmol/m^3, required), ``D_e`` (m^2/s, required unless shrinking), either
    ``k_s`` (m/s) or ``A`` (m/s) with optional ``beta`` and ``E`` (J/kmol),
    ``enthalpy`` (J per kmol of A, default 0), ``products`` (table gas name -> kmol
    per kmol of A), and defaults ``c_fluid`` (kmol/m^3) and ``k_mass`` (m/s) for A.
    """
    gas = _name(t, "gas", ...)
    solid = _name(t, "solid", "B")
    shrinking = t.choice("size", SIZES, "unchanging") == "shrinking"
    b = t.number("b", 1.0, minimum=0.0, exclusive=True)
    rho_B = t.number("rho_B", minimum=0.0, exclusive=True)
    if shrinking and t.has("D_e"):
        raise config_error(
            t.key("D_e"), 'a shrinking particle (size = "shrinking") has no ash layer: remove D_e'
        )
    D_e = np.inf if shrinking else t.number("D_e", minimum=0.0, exclusive=True)
    has_ks, has_A = t.has("k_s"), t.has("A")
    if has_ks == has_A:
        raise config_error(
            t.key("k_s"),
            "give either k_s (m/s) or the Arrhenius A (with "
            "optional beta, E)" + (", not both" if has_ks else ""),
        )
    if has_ks:
        for key in ("beta", "E"):
            if t.has(key):
                raise config_error(t.key(key), "only with the Arrhenius A, not with k_s")
        A, beta, E = t.number("k_s", minimum=0.0, exclusive=True), 0.0, 0.0
    else:
        A = t.number("A", minimum=0.0, exclusive=True)
        beta, E = t.number("beta", 0.0), t.number("E", 0.0, minimum=0.0)
    enthalpy = t.number("enthalpy", 0.0)
    products = []
    if t.has("products"):
        pt = t.table("products")
        for name in pt.names():
            if name in (gas, solid):
                pt.has(name)
                raise config_error(pt.key(name), f"a product cannot be the reactant {name!r}")
            products.append((name, pt.number(name, minimum=0.0, exclusive=True)))
        pt.done()
    g = 1 + len(products)
    defaults = tuple(
        (key, (t.number(key, 0.0, minimum=0.0),) + (0.0,) * (g - 1))
        for key in SHRINKING_CORE_BOUNDARY
    )
    t.done()
    return ShrinkingCore(
        gas, b, rho_B, D_e, A, beta, E, enthalpy, tuple(products), solid, defaults, shrinking
    )


def _name(t: Table, key: str, default) -> str:
    value = t.raw(key, default)
    if not isinstance(value, str) or not value:
        raise config_error(t.key(key), f"expected a species name (string), got {value!r}")
    return value
