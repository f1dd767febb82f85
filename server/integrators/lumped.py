"""Lumped model with the Bi/5 correction: one temperature per particle.

For a quasi-steady parabolic profile the surface sits ``F_in R / (5 lambda)`` away
from the volume mean, ``F_in`` being the heat flux into the surface. With
convection that gives (Bi = h R / lambda)::

    F_in = [h (T_fluid - T_mean) + Q_flows / A] / (1 + Bi / 5)
    C dT_mean/dt = A F_in + q_source V

(``Q_flows`` the sum of the boundary heat flows, :data:`~parscale.protocol.fields.HEAT_FLOWS`;
the surface law comes from :class:`~parscale.server.models.heat.SurfaceTerms`),
a linear ODE integrated exactly over the coupling step. With radiation the flux gains
``emissivity sigma (T_radiation^4 - T_s^4)`` at ``T_s = T_mean + F_in R / (5 lambda)``
(solved by Newton) and the step is exponential Euler, second order, with an
a-posteriori estimate of its time error (:func:`radiating_step`). The node profile is the
parabola ``T_mean + F_in R / (2 lambda) (xi^2 - <xi^2>)``, with ``<xi^2>`` the
finite-volume mean, so the stored energy is exactly ``C T_mean``. The error against
the resolved profile is of order Bi^2 of the temperature difference (uncorrected:
about 0.14 Bi); :func:`drive_error` is the bound ``auto`` uses.

Chosen by name, outside the regime ``auto`` would lump in, the integrator reports what
that costs: each step's largest bound (``drive_error``, plus the radiating step's time
error) in its report's counters as :data:`PREDICTED_ERROR` (mK, rounded up), the
largest of all steps under the same name in its totals (``stats``'s ``counters``: a
maximum, not a sum), and it logs one warning the first time the bound exceeds
``solver.accuracy`` (:data:`DEFAULT_ACCURACY` where the scene sets none).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepContext, StepResult
from parscale.server.integrators.common import phi_functions
from parscale.server.models.heat import (
    Boundary,
    HeatConduction,
    SurfaceTerms,
    fourth,
    has_heat_flow,
    heat_flow,
    surface_terms,
)
from parscale.server.models.material import STEFAN_BOLTZMANN
from parscale.server.solver import SolverSpec

#: Error of the corrected model against the resolved profile: right after a jump in the
#: convective drive the parabola is already there while the resolved profile has not
#: formed yet (Fo < 0.2), so the centre is off by up to 3/10 Bi dT_drive and the
#: surface by 0.12 Bi dT_drive (measured, M = 20); the mean stays within ~0.02 Bi^2 dT.
#: After a jump in an imposed flow F: up to 0.53 F R / lambda. The bound uses 0.35, 0.6.
CONVECTIVE_ERROR = 0.35
FLUX_ERROR = 0.6
#: Counter of the predicted error bound, mK: a step's largest in its report, the largest
#: of all steps in the integrator's totals.
PREDICTED_ERROR = "predicted_error_mK"
#: K: the bound above which a forced ``lumped`` warns where the scene sets no accuracy.
DEFAULT_ACCURACY = 1.0

LOG = logging.getLogger(__name__)


def biot(model: HeatConduction, radius: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Biot number h R / lambda per particle."""
    return h * radius / model.material.conductivity


@dataclass
class LumpedConstants:
    """Per-particle constants of the lumped step for radii R, coefficients h and a step dt.

    Arrays of shape (n,): ``area`` 4 pi R^2 (m^2), ``hA`` h A (W/K), ``corr`` 1/(1 + Bi/5),
    ``capacity`` rho c V (J/K), ``decay`` exp(-k dt) and ``gain`` dt phi1(-k dt) (s) with
    ``k = h A corr / C``, ``volume`` (m^3), and the factors of :func:`drive_error`:
    ``drive_factor`` 0.35 Bi (1) and ``resistance`` R / lambda (K m^2/W).
    """

    area: np.ndarray
    hA: np.ndarray
    corr: np.ndarray
    capacity: np.ndarray
    decay: np.ndarray
    gain: np.ndarray
    volume: np.ndarray
    drive_factor: np.ndarray
    resistance: np.ndarray

    @classmethod
    def build(
        cls, model: HeatConduction, radius: np.ndarray, h: np.ndarray, dt: float
    ) -> LumpedConstants:
        """The constants for radii ``radius`` (m), ``h`` (W/(m^2 K)) and ``dt`` (s)."""
        lam = model.material.conductivity
        R = radius
        area = model.grid.surface_area * R * R
        bi = biot(model, R, h)
        corr = 1.0 / (1.0 + bi / 5.0)
        volume = model.volume(R)
        capacity = model.material.volumetric_heat_capacity * volume
        hA = h * area
        e, p1, _ = phi_functions(-hA * corr / capacity * dt)
        return cls(area, hA, corr, capacity, e, dt * p1, volume, CONVECTIVE_ERROR * bi, R / lam)

    def take(self, rows: slice | np.ndarray) -> LumpedConstants:
        """The constants of some rows."""
        return LumpedConstants(*(getattr(self, f.name)[rows] for f in fields(self)))


def has_flows(bc: Boundary) -> bool:
    """Whether any particle has a boundary heat flow or a volumetric source."""
    return bool(has_heat_flow(bc) or bc["q_source"].any())


def drive_error(
    radius: np.ndarray, bc: Boundary, T_mean: np.ndarray, c: LumpedConstants, emissive: float = 0.0
) -> np.ndarray:
    """Bound on the lumped model's error from its drive, K, shape (n,).

    ``0.35 Bi |T_fluid - T_mean| + 0.6 (|Q_flows| / A + |q| R / 3) R / lambda``:
    what a jump of the boundary data to their current values can cost before the
    quasi-steady profile forms (see the constants above). Radiation
    (``emissive`` = emissivity sigma, W/(m^2 K^4)) drives like convection:
    ``+ 0.35 emissive |T_radiation^4 - T_mean^4| R / lambda``.
    """
    error = np.abs(bc["T_fluid"] - T_mean)
    error *= c.drive_factor
    if emissive:
        T2 = T_mean * T_mean
        error += (
            (CONVECTIVE_ERROR * emissive)
            * c.resistance
            * np.abs(fourth(bc["T_radiation"]) - T2 * T2)
        )
    if has_flows(bc):
        flux = np.abs(heat_flow(bc)) / c.area + np.abs(bc["q_source"]) * radius / 3
        error += FLUX_ERROR * c.resistance * flux
    return error


def lumped_step(
    T_mean: np.ndarray, bc: Boundary, c: LumpedConstants, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One exact step of the corrected lumped model from the mean temperatures ``T_mean`` (K).

    Returns the new mean temperature (K), the surface flux at the end of the step
    (W/m^2, into the particle) that shapes the profile, and the mean surface heat flow
    over the step (W), each of shape (n,). ``c`` holds the constants for ``dt``.
    """
    terms = surface_terms(c.hA, bc)
    drive = terms.q_const * c.corr  # W
    source = bc["q_source"] * c.volume  # W
    rate = (drive + source) / c.capacity  # K/s at T = 0
    T1 = c.decay * T_mean
    T1 += c.gain * rate  # exact for constant data
    flux_in = terms.flow(T1)
    flux_in *= c.corr / c.area
    # mean surface flow over the step from the model's own energy balance
    q_mean = (T1 - T_mean) * (c.capacity / dt)
    q_mean -= source
    return T1, flux_in, q_mean


#: Newton iterations for the surface temperature of a radiating lumped particle.
SURFACE_NEWTON = 6


def surface_state(
    T_mean: np.ndarray, terms: SurfaceTerms, c: LumpedConstants, beta: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Surface temperature, flux into the surface and its effective h of a radiating particle.

    Solves ``T_s = T_mean + beta F(T_s)`` with ``beta = R / (5 lambda)`` and the surface
    law ``F = terms.flow(T_s) / A`` (``h (T_fluid - T_s) + emissive (T_radiation^4 - T_s^4)
    + Q_flows / A``) by Newton (the residual is increasing and convex in ``T_s``, so the iterates
    converge monotonically after the first). Returns ``T_s`` (K), ``F`` (W/m^2) and
    ``h + 4 emissive T_s^3`` (W/(m^2 K)), shape (n,).
    """
    inv_area = 1.0 / c.area
    Ts = T_mean.copy()
    for _ in range(SURFACE_NEWTON):
        F = terms.flow(Ts) * inv_area
        slope = 1.0 - beta * inv_area * terms.slope(Ts)
        Ts = np.maximum(Ts - (Ts - T_mean - beta * F) / slope, 1e-3)
    return Ts, terms.flow(Ts) * inv_area, -inv_area * terms.slope(Ts)


def radiating_step(
    T_mean: np.ndarray,
    bc: Boundary,
    c: LumpedConstants,
    dt: float,
    emissive: float,
    beta: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One exponential-Euler step of the corrected lumped model with radiation.

    ``C dT/dt = A F(T_s(T)) + q V`` linearised at the start, ``T_1 = T_0 + dt phi1(J dt)
    f(T_0)``: exact for the linear part, second order in dt for the T^4. Returns
    :func:`lumped_step`'s three arrays and an estimate of the step's time error, K:
    ``dt |f(T_1) - f(T_0) - J (T_1 - T_0)| / 2``.
    """
    source = bc["q_source"] * c.volume  # W
    terms = surface_terms(c.hA, bc, emissive * c.area)
    _, F0, h0 = surface_state(T_mean, terms, c, beta)
    rate = (c.area * F0 + source) / c.capacity  # K/s
    jac = -(c.area / c.capacity) * h0 / (1.0 + beta * h0)  # 1/s
    _, p1, _ = phi_functions(jac * dt)
    T1 = T_mean + dt * p1 * rate
    _, F1, _ = surface_state(T1, terms, c, beta)
    rate1 = (c.area * F1 + source) / c.capacity
    time_error = 0.5 * dt * np.abs(rate1 - rate - jac * (T1 - T_mean))
    q_mean = (T1 - T_mean) * (c.capacity / dt)
    q_mean -= source
    return T1, F1, q_mean, time_error


class LumpedIntegrator(BatchIntegrator):
    """One exact exponential per particle; the profile is the quasi-steady parabola."""

    name = "lumped"
    models = frozenset({"heat"})

    @classmethod
    def refuses(cls, scene) -> str | None:
        """A flux scene with constant properties."""
        if not scene.material.constant:
            return (
                "'lumped' needs constant properties, but the material has a law of "
                "temperature; use 'cvode' or 'auto'"
            )
        if scene.boundary.kind != "flux":
            return (
                "'lumped' needs a flux scene (no Dirichlet surface); use 'auto' with "
                "solver.accuracy instead"
            )
        return None

    def __init__(self, model: HeatConduction, solver: SolverSpec) -> None:
        if model.dirichlet or model.conductivity_law is not None or model.capacity_law is not None:
            raise ValueError("the lumped model needs a flux scene with constant properties")
        super().__init__(model, solver)
        #: emissivity sigma, W/(m^2 K^4) (0: no radiation, the step is exact)
        self.emissive = model.material.emissivity * STEFAN_BOLTZMANN if model.radiates else 0.0
        g = model.grid
        #: node shape of the parabola, xi^2 - <xi^2>, shape (M,)
        self.shape = g.xi**2 - float(g.volume @ g.xi**2 / g.total_volume)
        self._basis = np.stack([np.ones_like(self.shape), self.shape])
        self._constants: tuple | None = None
        #: K: the predicted error above which a run is warned (once)
        self.error_limit = DEFAULT_ACCURACY if solver.accuracy is None else solver.accuracy
        self._warned = False

    def constants(self, radius: np.ndarray, h: np.ndarray, dt: float) -> LumpedConstants:
        """:class:`LumpedConstants`, kept while radii, h and dt stay the same."""
        last = self._constants
        if (
            last is not None
            and last[2] == dt
            and np.array_equal(last[0], radius)
            and np.array_equal(last[1], h)
        ):
            return last[3]
        c = LumpedConstants.build(self.model, radius, h, dt)
        self._constants = (radius.copy(), h.copy(), dt, c)
        return c

    def step(
        self, T_mean: np.ndarray, radius: np.ndarray, bc: Boundary, c: LumpedConstants, dt: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
        """:func:`lumped_step`, or :func:`radiating_step` with radiation.

        Returns the new mean (K), the end-of-step surface flux (W/m^2), the mean surface
        heat flow (W) and the time-error estimate (K; None for the exact linear step).
        """
        if not self.emissive:
            return (*lumped_step(T_mean, bc, c, dt), None)
        beta = radius * (0.2 / self.model.material.conductivity)
        return radiating_step(T_mean, bc, c, dt, self.emissive, beta)

    def amplitude(self, flux_in: np.ndarray, radius: np.ndarray) -> np.ndarray:
        """Parabola amplitude ``F_in R / (2 lambda)`` in K for the surface flux ``F_in``."""
        return flux_in * radius * (0.5 / self.model.material.conductivity)

    def profile(
        self, T_mean: np.ndarray, amplitude: np.ndarray, out: np.ndarray | None = None
    ) -> np.ndarray:
        """Node temperatures (n, M) of the parabola with mean ``T_mean`` and ``amplitude``, K.

        One product ``[T_mean, amplitude] @ [1, shape]`` (BLAS writes the rows far faster
        than a broadcast does).
        """
        coefficients = np.stack([T_mean, amplitude], axis=1)
        return np.matmul(coefficients, self._basis, out=out)

    def valid(self, T_mean: np.ndarray, amplitude: np.ndarray) -> np.ndarray:
        """Finite and > 0 K everywhere: a parabola in xi^2 is extreme at the centre or surface."""
        with np.errstate(invalid="ignore"):
            ends = np.minimum(amplitude * self.shape[0], amplitude * self.shape[-1])
            return np.isfinite(T_mean) & np.isfinite(amplitude) & (T_mean + ends > 0.0)

    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        c = self.constants(radius, bc["h_fluid"], dt)
        T_mean = self.model.mean_temperature(T)
        T1, flux_in, q_mean, time_error = self.step(T_mean, radius, bc, c, dt)
        amplitude = self.amplitude(flux_in, radius)
        bound = drive_error(radius, bc, T_mean, c, self.emissive)
        if time_error is not None:
            bound += time_error
        return StepResult(
            self.profile(T1, amplitude),
            q_mean,
            self.valid(T1, amplitude),
            counters=self._predicted(bound, c),
            checked=True,
            known={"T_mean": T1},
            counted=True,
        )

    def _predicted(self, bound: np.ndarray, c: LumpedConstants) -> dict[str, int]:
        """The step's counter of its largest bound ``bound`` (K, (n,)); keeps the maximum.

        Warns once, naming the bound, the limit and the largest Biot number, when the
        bound first exceeds :attr:`error_limit`.
        """
        worst = float(bound.max()) if bound.size else 0.0
        mK = math.ceil(worst * 1e3) if math.isfinite(worst) else 2**62
        self.totals[PREDICTED_ERROR] = max(self.totals.get(PREDICTED_ERROR, 0), mK)
        if worst > self.error_limit and not self._warned:
            self._warned = True
            LOG.warning(
                "integrator 'lumped' is outside its regime: predicted error %.3g K "
                "exceeds %g K (%s; Bi up to %.3g); use 'auto' (with solver.accuracy) to "
                "resolve the particles that need it",
                worst,
                self.error_limit,
                "solver.accuracy" if self.solver.accuracy is not None else "the default limit",
                float(c.drive_factor.max()) / CONVECTIVE_ERROR,
            )
        return {PREDICTED_ERROR: mK}
