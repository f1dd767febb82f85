"""The solver settings a scene declares: integrator choice, tolerances, accuracy targets."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SolverSpec:
    """Integrator choice and tolerances (rtol relative, atol in K)."""

    integrator: str = "auto"
    rtol: float = 1e-6
    atol: float = 1e-6
    max_steps: int = 10000
    accuracy: float | None = None  # K: ``auto`` skips and lumps particles within it
    atol_concentration: float = 1e-10  # kmol/m^3, reactive scenes
    #: kmol/m^3, scenes with species: ``auto`` skips particles in equilibrium within it
    #: (and within ``accuracy`` in K, which a scene with a heat equation then needs too)
    accuracy_concentration: float | None = None
