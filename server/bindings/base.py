"""The contract between the particle store and one model family.

A binding owns everything that differs between model families: which physical model
and integrator a scene gets, the per-particle arrays the store keeps for them, the
boundary defaults, how a step gathers its state from the store and scatters the
result back, how a radius change remaps the state, the outputs it can compute and the
checks of a restored state. :class:`~parscale.server.system.ParticleSystem` has one
step path and asks its binding; nothing else branches on the model family.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import ClassVar

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.integrators import BatchIntegrator, StepReport, resolve
from parscale.server.models.state import StateArray, sized
from parscale.server.scene import Scene
from parscale.server.store import ParticleStore

#: The arrays every model family keeps.
COMMON_ARRAYS = {
    "E_resize": StateArray(
        (),
        0.0,
        "J",
        "energy added (+) or removed (-) by radius changes since the particle's previous step",
        per_step=True,
    ),
}
#: Arrays of the families with reactions (the porous model and the shrinking core).
REACTION_ARRAYS = {
    "Q_reaction": StateArray(
        (),
        0.0,
        "W",
        "mean reaction heat over the last step",
        scenes="scenes with species or a shrinking core",
    ),
    "N_surface": StateArray(
        ("G",),
        0.0,
        "kmol/s",
        "mean molar inflow of each gas species over the last step",
        scenes="scenes with species or a shrinking core",
    ),
}

#: An output getter: ``(store, rows, sel) -> array`` in the order of ``rows``.
Getter = Callable[[ParticleStore, np.ndarray, "slice | np.ndarray"], np.ndarray]


def take(array: np.ndarray, rows: np.ndarray, sel: slice | np.ndarray) -> np.ndarray:
    """``array``'s values of the rows: a copy through the view for a block of rows."""
    return array[sel].copy() if isinstance(sel, slice) else array[rows]


class ModelBinding(ABC):
    """One model family in a :class:`ParticleSystem`.

    Parameters
    ----------
    scene : Scene
        Validated scene of this family.
    integrator : str
        Name from ``solver.integrator`` (``auto`` resolves per family).

    """

    #: the family's name, as :attr:`Scene.model_name` says it
    name: ClassVar[str]
    #: outputs of :data:`~parscale.protocol.fields.OUTPUT_FIELDS` this family lacks
    missing_outputs: ClassVar[tuple[str, ...]] = ()
    #: the family's own per-particle arrays (shapes with the scene's sizes as letters)
    ARRAYS: ClassVar[dict[str, StateArray]] = {}

    def __init__(self, scene: Scene, integrator: str) -> None:
        self.scene = scene
        self.integrator: BatchIntegrator = self.make_integrator(resolve(integrator, scene))

    #: the physical model the integrator steps
    model = None

    def use(self, integrator: BatchIntegrator) -> None:
        """Step with ``integrator`` from now on (same model; its ledger must match)."""
        self.integrator = integrator

    @abstractmethod
    def make_integrator(self, cls: type[BatchIntegrator]) -> BatchIntegrator:
        """The integrator instance (``cls`` resolved from the scene) on this family's model."""

    # -- what the store keeps ---------------------------------------------------------
    def state_arrays(self) -> dict[str, StateArray]:
        """Every per-particle array beyond T, radius, time, Q_surface and the boundary."""
        return {**COMMON_ARRAYS, **self.model_arrays(), **self.integrator.ledger_arrays()}

    def model_arrays(self) -> dict[str, StateArray]:
        """The family's own arrays (:attr:`ARRAYS`) with this scene's sizes."""
        return sized(self.ARRAYS, self.sizes())

    def sizes(self) -> dict[str, int]:
        """The scene's sizes the letters of array shapes stand for."""
        scene = self.scene
        return {"M": scene.grid.nodes, "G": len(scene.gas_names)}

    def boundary_defaults(self) -> dict[str, float | np.ndarray]:
        """Default of every held boundary field."""
        return dict(self.scene.boundary.defaults)

    # -- membership and data -------------------------------------------------------------
    def initial_arrays(self, ids: np.ndarray, c_initial) -> dict[str, np.ndarray]:
        """Validated initial values of the model's arrays for new particles ``ids``."""
        if c_initial is not None:
            raise ParscaleError(
                ErrorCode.UNKNOWN_FIELD, "this scene declares no species", "c_initial"
            )
        return {}

    def check_boundary(
        self, name: str, values: np.ndarray, ids: np.ndarray, store: ParticleStore
    ) -> None:
        """Refuse boundary values this family cannot take (beyond the field's own checks)."""
        return None

    def apply_radius(self, store: ParticleStore, rows: np.ndarray, R_new: np.ndarray) -> None:
        """A radius a client sent (checked): :meth:`resize`."""
        self.resize(store, rows, R_new)

    @abstractmethod
    def resize(self, store: ParticleStore, rows: np.ndarray, R_new: np.ndarray) -> None:
        """New radii for ``rows``, the state remapped; E_resize (and N_resize) updated."""

    # -- the step ------------------------------------------------------------------------
    @abstractmethod
    def advance(
        self,
        store: ParticleStore,
        rows: np.ndarray,
        sel: slice | np.ndarray,
        dt: float,
        defer: bool,
        pending: list[Callable[[], None]],
    ) -> StepReport:
        """Step the particles of ``rows`` (``sel``: the same as a slice when a block).

        Writes the new state, the per-step outputs and each successful particle's time
        into the store. ``defer``: the integrator may leave the new state to callables
        it appends to ``pending`` (the system runs them before anything reads it).
        """

    # -- outputs ---------------------------------------------------------------------------
    @abstractmethod
    def output_getters(self) -> dict[str, Getter]:
        """Getters of the outputs this family computes beyond the common ones."""

    def energy(self, store: ParticleStore, sel: slice | np.ndarray) -> np.ndarray:
        """Stored energy of the rows, J."""
        raise NotImplementedError(f"a {self.name} scene stores no energy")

    # -- checkpoints -----------------------------------------------------------------------
    def check_restored(self, store: ParticleStore) -> None:
        """Raise ParscaleError naming the array of a restored state that is not valid."""
        return None

    def summary(self) -> dict:
        """What the ``hello`` reply says of the scene's model."""
        return {"model": self.name}

    def describe(self) -> list[str]:
        """Lines that describe the family's model in a run summary (none for heat)."""
        return []
