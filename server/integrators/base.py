"""Base class of the batched integrators: bookkeeping, corner cases, result checks.

A method file subclasses :class:`BatchIntegrator` and implements only
:meth:`BatchIntegrator._step`. The base handles empty batches and ``dt = 0``,
validates every result (finite, T > 0) before it can leave the server, keeps
failed particles at their start state, and times the call.

Numerical failure is data (the ``ok`` mask of :class:`StepReport`); only misuse
raises.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np
from parscale.server.models.heat import Boundary, HeatConduction
from parscale.server.scene import SolverSpec


@dataclass
class StepReport:
    """What one coupling step of a batch did.

    Attributes
    ----------
    method : str
        Integrator name (``auto`` reports the method each particle got in ``methods``).
    ok : ndarray of bool, shape (n,)
        Particles that advanced; the others kept their start state.
    Q_mean : ndarray, shape (n,)
        Mean heat flow into each particle over the step, W.
    methods : ndarray of str, shape (n,)
        Method used per particle.
    counters : dict of str to int
        Work counters (rhs evaluations, steps, classes built, ...).
    wall_time : float
        Seconds spent in the call.
    messages : list of str
        Diagnostics for failed particles.

    """

    method: str
    ok: np.ndarray
    Q_mean: np.ndarray
    methods: np.ndarray
    counters: dict[str, int] = field(default_factory=dict)
    wall_time: float = 0.0
    messages: list[str] = field(default_factory=list)


@dataclass
class StepResult:
    """What :meth:`BatchIntegrator._step` returns (arrays over the batch)."""

    T: np.ndarray
    Q_mean: np.ndarray
    ok: np.ndarray
    counters: dict[str, int] = field(default_factory=dict)
    messages: list[str] = field(default_factory=list)


class BatchIntegrator(ABC):
    """Advances a batch of particles by one coupling step with boundary data held constant.

    Parameters
    ----------
    model : HeatConduction
        The physics.
    solver : SolverSpec
        Tolerances and limits.

    """

    name: str = "base"

    def __init__(self, model: HeatConduction, solver: SolverSpec) -> None:
        self.model = model
        self.solver = solver
        self.totals: dict[str, int] = {}

    def advance(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float) -> StepReport:
        """Advance ``T`` (shape (n, M), updated in place for particles that succeed) by ``dt``.

        Parameters
        ----------
        T : ndarray, shape (n, M)
            Node temperatures in K.
        radius : ndarray, shape (n,)
            Radii in m.
        bc : mapping of str to ndarray, shape (n,)
            Boundary values of the scene's surface kind.
        dt : float
            Step in s (>= 0).

        """
        if not np.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt}")
        start = time.perf_counter()
        n = T.shape[0]
        if n == 0 or dt == 0.0:
            q = self.model.surface_flow(T, radius, bc) if n else np.zeros(0)
            return StepReport(self.name, np.ones(n, bool), q, np.full(n, self.name),
                              wall_time=time.perf_counter() - start)
        result = self._step(T, radius, bc, dt)
        ok = result.ok & np.isfinite(result.T).all(axis=1) & (result.T > 0.0).all(axis=1)
        ok &= np.isfinite(result.Q_mean)
        if ok.all():
            T[...] = result.T
        else:
            T[ok] = result.T[ok]
        q = np.where(ok, result.Q_mean, 0.0)
        for key, value in result.counters.items():
            self.totals[key] = self.totals.get(key, 0) + int(value)
        return StepReport(self.name, ok, q, self._methods(n), result.counters,
                          time.perf_counter() - start, result.messages)

    def _methods(self, n: int) -> np.ndarray:
        return np.full(n, self.name)

    @abstractmethod
    def _step(self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float) -> StepResult:
        """Return the state after ``dt``; must not modify ``T``."""
