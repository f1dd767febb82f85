"""Model families plugged into the particle system, one binding each (see :mod:`.base`)."""

from parscale.server.bindings.base import ModelBinding
from parscale.server.bindings.heat import HeatBinding
from parscale.server.bindings.porous import PorousBinding
from parscale.server.bindings.shrinking_core import ShrinkingCoreBinding

#: ``Scene.model_name`` -> binding class.
MODELS: dict[str, type[ModelBinding]] = {
    cls.name: cls for cls in (HeatBinding, PorousBinding, ShrinkingCoreBinding)}

__all__ = ["MODELS", "HeatBinding", "ModelBinding", "PorousBinding", "ShrinkingCoreBinding"]
