"""Batched integrators, one method per file, registered in one table.

Each class declares the model families it serves (``models``), whether a user may
choose it (``selectable``) and why it refuses a scene (``refuses``); :func:`resolve`
is the one place that turns a scene's ``solver.integrator`` into a class.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.integrators.auto import ACCURACY_LEDGER, HeatAuto
from parscale.server.integrators.base import BatchIntegrator, StepContext, StepReport
from parscale.server.integrators.cvode import CvodeIntegrator
from parscale.server.integrators.equilibrium import SKIP_LEDGER, PorousAuto
from parscale.server.integrators.exact import ExactIntegrator
from parscale.server.integrators.lumped import LumpedIntegrator
from parscale.server.integrators.ros2 import Ros2Integrator
from parscale.server.integrators.rosenbrock import RosenbrockIntegrator
from parscale.server.integrators.shrinking_core import ShrinkingCoreIntegrator

if TYPE_CHECKING:
    from parscale.server.scene import Scene

#: Integrator name -> class, for every method but ``auto`` (see :data:`AUTO`).
INTEGRATORS: dict[str, type[BatchIntegrator]] = {
    cls.name: cls
    for cls in (
        ExactIntegrator,
        CvodeIntegrator,
        LumpedIntegrator,
        Ros2Integrator,
        RosenbrockIntegrator,
        ShrinkingCoreIntegrator,
    )
}

#: What ``auto`` is in each stepped model family (a function of the scene).
AUTO: dict[str, Callable[[Scene], type[BatchIntegrator]]] = {
    "heat": lambda scene: HeatAuto,
    "porous": lambda scene: (
        PorousAuto if scene.solver.accuracy_concentration is not None else RosenbrockIntegrator
    ),
    "shrinking_core": lambda scene: ShrinkingCoreIntegrator,
}

#: Every per-particle ledger array an integrator may keep (a checkpoint written with
#: another integrator may hold them).
LEDGER_NAMES = (*ACCURACY_LEDGER, *SKIP_LEDGER)

#: Names a user may give in ``solver.integrator``.
SELECTABLE = ("auto", *(name for name, cls in INTEGRATORS.items() if cls.selectable))


def stepped_model(scene: Scene) -> str:
    """The model family the scene's integrator steps.

    ``porous`` with species, ``shrinking_core`` for an isothermal shrinking core (its
    exact step), else ``heat`` (a shrinking core with a heat equation adds a source to
    it).
    """
    if scene.chemistry is not None:
        return "porous"
    return "shrinking_core" if scene.core is not None and scene.material is None else "heat"


def refusal(name: str, scene: Scene) -> str | None:
    """Why ``name`` cannot step ``scene`` (saying what to use instead), or None."""
    model = stepped_model(scene)
    if model == "shrinking_core" and name in ("auto", "exact", "shrinking_core"):
        return None  # the core's step is exact in time
    if name == "auto":
        return None
    cls = INTEGRATORS.get(name)
    if cls is None or not cls.selectable:
        return f"unknown integrator {name!r}; known: {', '.join(SELECTABLE)}"
    if model not in cls.models:
        fits = [n for n in SELECTABLE if n == "auto" or model in INTEGRATORS[n].models]
        what = {
            "heat": "plain heat conduction",
            "porous": "a scene with species",
            "shrinking_core": "an isothermal shrinking-core scene",
        }[model]
        return f"{name!r} cannot run {what}; use {', '.join(repr(n) for n in fits)}"
    return cls.refuses(scene)


def resolve(name: str, scene: Scene) -> type[BatchIntegrator]:
    """The class that steps ``scene`` for ``solver.integrator = name``.

    Raises
    ------
    ParscaleError
        CONFIG on ``solver.integrator``, saying why and what to use instead.

    """
    reason = refusal(name, scene)
    if reason is not None:
        raise ParscaleError(ErrorCode.CONFIG, reason, "solver.integrator")
    model = stepped_model(scene)
    return AUTO[model](scene) if name == "auto" or model == "shrinking_core" else INTEGRATORS[name]


__all__ = [
    "AUTO",
    "INTEGRATORS",
    "LEDGER_NAMES",
    "SELECTABLE",
    "BatchIntegrator",
    "CvodeIntegrator",
    "ExactIntegrator",
    "HeatAuto",
    "LumpedIntegrator",
    "PorousAuto",
    "Ros2Integrator",
    "RosenbrockIntegrator",
    "ShrinkingCoreIntegrator",
    "StepContext",
    "StepReport",
    "refusal",
    "resolve",
    "stepped_model",
]
