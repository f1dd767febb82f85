"""Vertex-centred finite-volume grid on a sphere, in units of the radius.

Nodes sit at ``xi_i = i / (M - 1)`` (node 0 at the centre, node ``M - 1`` on the
surface). Node ``i`` owns the shell between the neighbouring face midpoints,
clipped to ``[0, 1]``, so shell volumes add up exactly to the sphere and the
surface temperature is a node. Dimensional values follow by scaling:
volume ``R**3 * volume``, face area ``R**2 * face_area``, spacing ``R * dxi``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SphericalGrid:
    """Geometry of the dimensionless radial grid.

    Parameters
    ----------
    nodes : int
        Number of radial nodes M (>= 2).

    Attributes
    ----------
    xi : ndarray, shape (M,)
        Node positions r/R.
    volume : ndarray, shape (M,)
        Shell volumes divided by R**3; they sum to 4 pi / 3.
    face_area : ndarray, shape (M - 1,)
        Area of the face between node i and i + 1, divided by R**2.
    dxi : float
        Node spacing 1 / (M - 1).

    """

    nodes: int
    xi: np.ndarray = field(init=False, repr=False)
    volume: np.ndarray = field(init=False, repr=False)
    face_area: np.ndarray = field(init=False, repr=False)
    dxi: float = field(init=False)

    def __post_init__(self) -> None:
        m = int(self.nodes)
        if m < 2:
            raise ValueError(f"a radial grid needs at least 2 nodes, got {self.nodes}")
        xi = np.linspace(0.0, 1.0, m)
        dxi = 1.0 / (m - 1)
        faces = 0.5 * (xi[:-1] + xi[1:])
        edges = np.concatenate(([0.0], faces, [1.0]))
        volume = (4.0 * np.pi / 3.0) * np.diff(edges**3)
        for name, value in (("xi", xi), ("volume", volume), ("face_area", 4.0 * np.pi * faces**2)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "dxi", dxi)

    @property
    def surface_area(self) -> float:
        """Surface area divided by R**2 (4 pi)."""
        return 4.0 * np.pi

    def volume_average(self, values: np.ndarray) -> np.ndarray:
        """Volume average over the nodes (axis 1) of ``values`` (n, M, ...), shape (n, ...)."""
        return (
            np.tensordot(values, self.volume / self.total_volume, axes=([1], [0]))
            if values.ndim == 2
            else np.einsum("m,nm...->n...", self.volume / self.total_volume, values)
        )

    @property
    def total_volume(self) -> float:
        """Sphere volume divided by R**3 (4 pi / 3)."""
        return 4.0 * np.pi / 3.0
