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
from parscale.server.integrators.lumped import LumpedIntegrator, predicted_error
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
        self.lumped = (LumpedIntegrator(model, solver) if solver.accuracy is not None
                       and model.is_linear and not model.dirichlet else None)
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
        they steer the next choice. (The CVODE part saves nothing, but starts cold next.)
        """
        memory = self.exact.export_memory() if self.exact is not None else {}
        memory.update(self.cvode.export_memory())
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

    def advance(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float,
                **context) -> StepReport:
        """Advance with the chosen method(s); ``report.methods`` counts particles per method.

        ``auto`` runs plain heat scenes only (with species the system uses ``rosenbrock``),
        so there is no ``context`` to pass on.

        With ``solver.accuracy`` set: particles in equilibrium (every node within the
        accuracy of ``T_fluid``, no imposed or contact flow, no source) are not integrated
        ("skipped": state unchanged, no heat flow); particles whose predicted lumped error
        (:func:`~parscale.server.integrators.lumped.predicted_error`) fits take the lumped
        model; the rest the resolved method.
        """
        n = T.shape[0]
        if self.lumped is not None and n:
            skip = self.equilibrium(T, bc)
            lump = ~skip & (predicted_error(self.model, T, radius, bc) <= self.solver.accuracy)
            if skip.any() or lump.any():
                return self._partition(skip, lump, T, radius, bc, dt)
        chosen = self.choose(radius, bc, dt) if n else self.cvode
        return self._run(chosen, T, radius, bc, dt)

    def equilibrium(self, T: np.ndarray, bc: Boundary) -> np.ndarray:
        """Particles with nothing to integrate at the accuracy target, shape (n,) bool."""
        quiet = (bc["Q_contact"] == 0.0) & (bc["Q_imposed"] == 0.0) & (bc["q_source"] == 0.0)
        if not quiet.any():
            return quiet
        spread = np.abs(T - bc["T_fluid"][:, None]).max(axis=1)
        return quiet & (spread <= self.solver.accuracy)

    def _run(self, method: BatchIntegrator, T, radius, bc, dt) -> StepReport:
        report = method.advance(T, radius, bc, dt)
        for key, value in report.counters.items():
            self.totals[f"{method.name}.{key}"] = self.totals.get(f"{method.name}.{key}", 0) + value
        return report

    def _partition(self, skip: np.ndarray, lump: np.ndarray, T, radius, bc, dt) -> StepReport:
        """Skipped, lumped and resolved particles as sub-batches, one report."""
        n = T.shape[0]
        ok = np.ones(n, bool)
        q = np.zeros(n)                           # skipped: no heat flow, state unchanged
        methods: dict[str, int] = {"skipped": int(skip.sum())} if skip.any() else {}
        counters: dict[str, int] = {}
        messages: list[str] = []
        wall = 0.0
        for mask, lumped in ((lump, True), (~(skip | lump), False)):
            if not mask.any():
                continue
            sub_T = T[mask]
            sub_bc = {k: v[mask] for k, v in bc.items()}
            method = self.lumped if lumped else self.choose(radius[mask], sub_bc, dt)
            report = self._run(method, sub_T, radius[mask], sub_bc, dt)
            T[mask] = sub_T
            ok[mask], q[mask] = report.ok, report.Q_mean
            for name, count in report.methods.items():
                methods[name] = methods.get(name, 0) + count
            counters.update({f"{report.method}.{k}": v for k, v in report.counters.items()})
            messages += report.messages
            wall += report.wall_time
        return StepReport("auto", ok, q, methods, counters, wall, messages)

    def _step(self, T, radius, bc, dt) -> StepResult:  # pragma: no cover - advance overrides
        raise NotImplementedError
