"""Declarations of the per-particle arrays a model or an integrator keeps in the store."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class StateArray:
    """One per-particle array of the particle store, saved in checkpoints.

    Attributes
    ----------
    shape : tuple of int or str
        Shape per particle: ``()`` one value, ``("G",)`` one per gas species, ...; a
        letter names a size of the scene (``M`` nodes, ``K`` species, ``G`` gas
        species, ``V`` variables per node) until :meth:`sized` puts it in.
    initial : float
        Value of a new particle (and of a restored one whose checkpoint lacks it).
    unit : str
        SI unit (``"1"`` for dimensionless).
    doc : str
        One-line meaning; the checkpoint documentation is generated from it.
    per_step : bool
        Changes since the particle's previous step: reset to ``initial`` as each step
        begins.
    scenes : str
        Which scenes keep it, for the checkpoint documentation (``""``: all).

    """

    shape: tuple[int | str, ...]
    initial: float
    unit: str
    doc: str
    per_step: bool = False
    scenes: str = ""

    def sized(self, sizes: Mapping[str, int]) -> StateArray:
        """The array with the scene's sizes for the letters of its shape."""
        return replace(self, shape=tuple(sizes[d] if isinstance(d, str) else d for d in self.shape))


def sized(arrays: Mapping[str, StateArray], sizes: Mapping[str, int]) -> dict[str, StateArray]:
    """:meth:`StateArray.sized` of every array."""
    return {name: a.sized(sizes) for name, a in arrays.items()}
