"""Declarations of the per-particle arrays a model or an integrator keeps in the store."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class StateArray:
    """One per-particle array of the particle store, saved in checkpoints.

    Attributes
    ----------
    shape : tuple of int
        Shape per particle: ``()`` one value, ``(G,)`` one per gas species, ...
    initial : float
        Value of a new particle (and of a restored one whose checkpoint lacks it).
    unit : str
        SI unit (``"1"`` for dimensionless).
    doc : str
        One-line meaning; the checkpoint documentation is generated from it.
    per_step : bool
        Changes since the particle's previous step: reset to ``initial`` as each step
        begins.

    """

    shape: tuple[int, ...]
    initial: float
    unit: str
    doc: str
    per_step: bool = False
