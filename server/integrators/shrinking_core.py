"""``shrinking_core``: the exact-in-time step of the shrinking-core model.

The state of a particle is its core fraction ``u = r_c / R`` (shape (n, 1)); with
the boundary data and the temperature held over the coupling step, the model
solves the Levenspiel time relation for the new ``u`` to round-off (see
:mod:`~parscale.server.models.shrinking_core`). The further quadratures are laid
out as the porous model's: ``[Q_reaction (W), N_surface per gas species (kmol/s)]``,
means over the step. The step is not chosen by the user: a shrinking-core scene
implies it.
"""

from __future__ import annotations

import numpy as np
from parscale.server.integrators.base import BatchIntegrator, StepContext, StepResult


class ShrinkingCoreIntegrator(BatchIntegrator):
    """Batched exact step of :class:`~parscale.server.models.shrinking_core.ShrinkingCore`."""

    name = "shrinking_core"
    models = frozenset({"shrinking_core"})
    selectable = False

    def _step(
        self, U: np.ndarray, radius: np.ndarray, bc, dt: float, ctx: StepContext
    ) -> StepResult:
        """``U`` (n, 1) core fractions; ``ctx.T_particle`` (n,) K sets the surface rate."""
        res = self.model.step(U[:, 0], radius, bc, ctx.T_particle, dt)
        extra = np.column_stack([res.Q_reaction, res.N_surface])
        return StepResult(
            res.core[:, None],
            np.zeros(U.shape[0]),
            res.ok,
            {"iterations": res.iterations},
            extra=extra,
        )
