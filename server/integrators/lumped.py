"""Lumped model with the Bi/5 correction: one temperature per particle.

For a quasi-steady parabolic profile the surface sits ``F_in R / (5 lambda)`` away
from the volume mean, ``F_in`` being the heat flux into the surface. With
convection that gives (Bi = h R / lambda)::

    F_in = [h (T_fluid - T_mean) + (Q_contact + Q_imposed) / A] / (1 + Bi / 5)
    C dT_mean/dt = A F_in + q_source V

a linear ODE integrated exactly over the coupling step. The node profile is the
parabola ``T_mean + F_in R / (2 lambda) (xi^2 - <xi^2>)``, with ``<xi^2>`` the
finite-volume mean, so the stored energy is exactly ``C T_mean``. The error against
the resolved profile is of order Bi^2 of the temperature difference (uncorrected:
about 0.14 Bi); :func:`predicted_error` is the bound ``auto`` uses.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepResult
from parscale.server.integrators.common import phi_functions
from parscale.server.models.heat import Boundary, HeatConduction, cube
from parscale.server.scene import SolverSpec

#: Error of the corrected model against the resolved profile: right after a jump in the
#: convective drive the parabola is already there while the resolved profile has not
#: formed yet (Fo < 0.2), so the centre is off by up to 3/10 Bi dT_drive and the
#: surface by 0.12 Bi dT_drive (measured, M = 20); the mean stays within ~0.02 Bi^2 dT.
#: After a jump in an imposed flow F: up to 0.53 F R / lambda. The bound uses 0.35, 0.6.
CONVECTIVE_ERROR = 0.35
FLUX_ERROR = 0.6


def biot(model: HeatConduction, radius: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Biot number h R / lambda per particle."""
    return h * radius / model.material.conductivity


def predicted_error(model: HeatConduction, T: np.ndarray, radius: np.ndarray,
                    bc: Boundary) -> np.ndarray:
    """Bound on the lumped model's error in surface, centre and mean temperature, K, (n,).

    ``0.35 Bi |T_fluid - T_mean| + 0.6 (|Q_contact + Q_imposed| / A + |q| R / 3) R / lambda``,
    what a jump of the boundary data to its current values can cost before the
    quasi-steady profile forms (see the constants above), plus the spread
    ``|T_surface - T_centre|`` of the current profile, which lumping would replace.
    """
    lam = model.material.conductivity
    area = model.grid.surface_area * radius**2
    flux = np.abs(bc["Q_contact"] + bc["Q_imposed"]) / area + np.abs(bc["q_source"]) * radius / 3
    return (CONVECTIVE_ERROR * biot(model, radius, bc["h_fluid"])
            * np.abs(bc["T_fluid"] - model.mean_temperature(T))
            + FLUX_ERROR * flux * radius / lam + np.abs(T[:, -1] - T[:, 0]))


class LumpedIntegrator(BatchIntegrator):
    """One exact exponential per particle; the profile is the quasi-steady parabola."""

    name = "lumped"

    def __init__(self, model: HeatConduction, solver: SolverSpec) -> None:
        if model.dirichlet or model.radiates:
            raise ValueError("the lumped model needs a linear flux scene")
        super().__init__(model, solver)
        g = model.grid
        self._xi2_mean = float(g.volume @ g.xi**2 / g.total_volume)

    def _step(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float) -> StepResult:
        model = self.model
        lam = model.material.conductivity
        rho_c = model.material.volumetric_heat_capacity
        R = radius
        area = model.grid.surface_area * R**2
        C = rho_c * model.grid.total_volume * cube(R)
        corr = 1.0 / (1.0 + biot(model, R, bc["h_fluid"]) / 5.0)
        q_extra = bc["Q_contact"] + bc["Q_imposed"]
        k = bc["h_fluid"] * area * corr / C                            # 1/s
        b = (bc["h_fluid"] * area * bc["T_fluid"] + q_extra) * corr / C + bc["q_source"] / rho_c
        T0 = model.mean_temperature(T)
        e, p1, _ = phi_functions(-k * dt)
        T1 = e * T0 + dt * p1 * b                                       # exact for constant b
        flux_in = (bc["h_fluid"] * (bc["T_fluid"] - T1) + q_extra / area) * corr
        shape = model.grid.xi**2 - self._xi2_mean
        T_new = T1[:, None] + (flux_in * R / (2.0 * lam))[:, None] * shape
        # mean surface flow over the step from the model's own energy balance
        q_mean = C * (T1 - T0) / dt - bc["q_source"] * model.volume(R)
        return StepResult(T_new, q_mean, np.ones(T.shape[0], bool))
