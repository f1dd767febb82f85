"""Model families plugged into the particle system, one binding each (see :mod:`.base`)."""

from parscale.server.bindings.base import COMMON_ARRAYS, ModelBinding
from parscale.server.bindings.heat import HeatBinding
from parscale.server.bindings.porous import PorousBinding
from parscale.server.bindings.shrinking_core import ShrinkingCoreBinding
from parscale.server.integrators.auto import ACCURACY_LEDGER
from parscale.server.integrators.equilibrium import SKIP_LEDGER
from parscale.server.models.state import StateArray

#: ``Scene.model_name`` -> binding class.
MODELS: dict[str, type[ModelBinding]] = {
    cls.name: cls for cls in (HeatBinding, PorousBinding, ShrinkingCoreBinding)
}

#: Every per-particle array a family or an integrator declares (the checkpoint table and
#: server/CHECKPOINT.md are generated from it).
STATE_DECLARATIONS: dict[str, StateArray] = {
    **COMMON_ARRAYS,
    **{k: v for cls in MODELS.values() for k, v in cls.ARRAYS.items()},
    **ACCURACY_LEDGER,
    **SKIP_LEDGER,
}

__all__ = [
    "MODELS",
    "STATE_DECLARATIONS",
    "HeatBinding",
    "ModelBinding",
    "PorousBinding",
    "ShrinkingCoreBinding",
]
