"""``auto``: the cheapest integrator that meets the scene, chosen per step and reported.

Linear scenes use the exact propagator unless a step needs so many propagator
classes (radius, h) that are not cached yet that building them would cost more
than CVODE (h set per particle and changing every step, say); then, and for
nonlinear scenes, batch CVODE. Cached classes are reused in later steps, so a few
new classes per step are always worth building.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepReport, StepResult
from parscale.server.integrators.common import check_class_keys
from parscale.server.integrators.cvode import CvodeIntegrator
from parscale.server.integrators.exact import ExactIntegrator
from parscale.server.models.heat import Boundary, HeatConduction
from parscale.server.scene import SolverSpec

#: Building one propagator class costs about as much as this many particle-steps of CVODE.
CLASS_BUILD_COST = 64.0
#: New classes per step that are always built (they are cached for the next steps).
FREE_CLASSES = 16


class AutoIntegrator(BatchIntegrator):
    """Picks ``exact`` or ``cvode`` for each batch and says which in the report."""

    name = "auto"

    def __init__(self, model: HeatConduction, solver: SolverSpec) -> None:
        super().__init__(model, solver)
        self.exact = ExactIntegrator(model, solver) if model.is_linear else None
        self.cvode = CvodeIntegrator(model, solver)
        self._last_keys: np.ndarray | None = None

    def choose(self, radius: np.ndarray, bc: Boundary, dt: float) -> BatchIntegrator:
        """The integrator this batch will use.

        Many uncached classes go to CVODE, unless they are the same classes as in the
        previous step (continuous radii with steady h, say): those recur, so building
        them once pays for itself in the following steps.
        """
        if self.exact is None:
            return self.cvode
        keys, new = self.exact.classes_needed(radius, bc, dt)
        recurring = (self._last_keys is not None and keys.shape == self._last_keys.shape
                     and np.array_equal(keys, self._last_keys)
                     and keys.shape[0] <= self.exact.cache_size)
        self._last_keys = keys
        if new > max(FREE_CLASSES, radius.size / CLASS_BUILD_COST) and not recurring:
            return self.cvode
        return self.exact

    def export_memory(self) -> dict[str, np.ndarray]:
        """The exact part's cache and ``auto_last_keys`` (k, 2).

        ``auto_last_keys`` are the (radius, h) classes of the last step; with the cache
        they steer the next choice.
        """
        memory = self.exact.export_memory() if self.exact is not None else {}
        if self._last_keys is not None:
            memory["auto_last_keys"] = np.array(self._last_keys, dtype=float).reshape(-1, 2)
        return memory

    def import_memory(self, memory: dict[str, np.ndarray]) -> None:
        """Restore :meth:`export_memory`."""
        last = memory.get("auto_last_keys")
        if last is not None:
            last = check_class_keys("auto_last_keys", last, 2).copy()
        if self.exact is not None:
            self.exact.import_memory(memory)
        self._last_keys = last

    def advance(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float) -> StepReport:
        """Advance with the chosen method; ``report.method`` names it."""
        chosen = self.choose(radius, bc, dt) if T.shape[0] else self.cvode
        report = chosen.advance(T, radius, bc, dt)
        for key, value in report.counters.items():
            self.totals[f"{chosen.name}.{key}"] = self.totals.get(f"{chosen.name}.{key}", 0) + value
        return report

    def _step(self, T, radius, bc, dt) -> StepResult:  # pragma: no cover - advance overrides
        raise NotImplementedError
