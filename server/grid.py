"""Radial grids on a sphere, in units of the radius: finite volumes and a spectral scheme.

:class:`SphericalGrid` is the vertex-centred finite-volume grid (``grid.scheme = "fv"``),
:class:`SpectralGrid` the nodal spectral one (``"spectral"``); both have node 0 at the
centre, node M - 1 on the surface, and node volumes that sum to the sphere.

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
    scheme = "fv"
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

    def cell_edges(self) -> np.ndarray:
        """Cell boundaries in r/R, shape (M + 1,): 0, the face midpoints, 1."""
        xi = self.xi
        return np.concatenate(([0.0], 0.5 * (xi[:-1] + xi[1:]), [1.0]))


def _lobatto_sqrt_weight(m: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Lobatto nodes and weights on [0, 1] for the weight ``s**0.5``, both ends nodes.

    On ``x = 2 s - 1`` the weight is ``(1 + x)**0.5 / 2**0.5``: the interior nodes are the
    zeros of the Jacobi polynomial ``P_{m-2}^{(1, 3/2)}`` and their weights the Gauss-Jacobi
    ones divided by ``1 - x**2`` (exact for ``(1 - x**2) g``); the two end weights follow
    from the rule's exactness for 1 and x. Exact for polynomials of degree ``2 m - 3``.
    """
    from scipy.special import roots_jacobi

    if m > 2:
        x_in, w_in = roots_jacobi(m - 2, 1.0, 1.5)
        w_in = w_in / ((1.0 - x_in) * (1.0 + x_in))
    else:
        x_in, w_in = np.zeros(0), np.zeros(0)
    # moments of (1 + x)^(1/2) on [-1, 1]: int 1 and int x
    m0 = (2.0 / 3.0) * 2.0**1.5
    m1 = (2.0 / 5.0) * 2.0**2.5 - m0
    r0, r1 = m0 - w_in.sum(), m1 - w_in @ x_in
    w_left, w_right = 0.5 * (r0 - r1), 0.5 * (r0 + r1)  # w_l + w_r = r0, w_r - w_l = r1
    x = np.concatenate(([-1.0], x_in, [1.0]))
    w = np.concatenate(([w_left], w_in, [w_right]))
    return 0.5 * (1.0 + x), w / 2.0**1.5


def _differentiation_matrix(s: np.ndarray) -> np.ndarray:
    """``D[i, j] = l_j'(s_i)`` of the Lagrange basis on the nodes ``s`` (barycentric form).

    The weights are formed in logarithms (no underflow at many nodes); the diagonal is
    minus the row's off-diagonal sum, so ``D @ 1 = 0`` to round-off.
    """
    diff = s[:, None] - s[None, :]
    np.fill_diagonal(diff, 1.0)
    log_b = -np.log(np.abs(diff)).sum(axis=1)
    sign = np.prod(np.sign(diff), axis=1)
    ratio = sign[None, :] * sign[:, None] * np.exp(log_b[None, :] - log_b[:, None])  # b_j / b_i
    D = ratio / diff
    np.fill_diagonal(D, 0.0)
    np.fill_diagonal(D, -D.sum(axis=1))
    return D


@dataclass(frozen=True)
class SpectralGrid:
    """Nodal spectral (Galerkin) discretisation of a sphere in ``s = (r/R)**2``.

    A radially symmetric temperature is an even function of r, so it is expanded in
    polynomials of degree M - 1 in ``s`` (degree 2 M - 2 in r) through the Lagrange basis
    on the Gauss-Lobatto nodes of the weight ``s**0.5`` (the volume element
    ``4 pi r^2 dr = 2 pi s^0.5 ds``): node 0 is the centre, node M - 1 the surface, as on
    :class:`SphericalGrid`. The quadrature weights are the node volumes (a diagonal
    mass matrix, summing to ``4 pi / 3``); the conduction matrix per unit conductivity and
    radius, ``K = D^T diag(flux_weight) D``, is the Galerkin form
    ``int 4 pi r^2 dl_i/dr dl_j/dr dr`` (R = 1), integrated exactly by the same rule. Its
    rows and columns sum to zero (``D @ 1 = 0``), so the stored energy changes only by what
    crosses the surface.

    Parameters
    ----------
    nodes : int
        Number of nodes M (>= 3).

    Attributes
    ----------
    xi : ndarray, shape (M,)
        Node positions r/R.
    s : ndarray, shape (M,)
        ``xi**2``.
    volume : ndarray, shape (M,)
        Node volumes (quadrature weights) divided by R**3; they sum to 4 pi / 3.
    derivative : ndarray, shape (M, M)
        ``d/ds`` of nodal values at the nodes.
    flux_weight : ndarray, shape (M,)
        ``8 pi w_q s_q``: weights of the conduction form at the nodes (w_q the weights of
        ``s**0.5``), so that the heat flow out of node i is ``R sum_q D_qi a_q lambda_q
        (D T)_q``, W.
    stiffness : ndarray, shape (M, M)
        ``D^T diag(flux_weight) D``, symmetric, per unit conductivity and radius.

    """

    nodes: int
    scheme = "spectral"
    xi: np.ndarray = field(init=False, repr=False)
    s: np.ndarray = field(init=False, repr=False)
    volume: np.ndarray = field(init=False, repr=False)
    derivative: np.ndarray = field(init=False, repr=False)
    flux_weight: np.ndarray = field(init=False, repr=False)
    stiffness: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        m = int(self.nodes)
        if m < 3:
            raise ValueError(f"a spectral radial grid needs at least 3 nodes, got {self.nodes}")
        s, w = _lobatto_sqrt_weight(m)
        s[0], s[-1] = 0.0, 1.0
        D = _differentiation_matrix(s)
        a = 8.0 * np.pi * w * s
        K = D.T @ (a[:, None] * D)
        K = 0.5 * (K + K.T)
        np.fill_diagonal(K, 0.0)
        np.fill_diagonal(K, -K.sum(axis=1))  # rows (and, symmetric, columns) sum to zero
        volume = 2.0 * np.pi * w
        volume *= self.total_volume / volume.sum()  # (to round-off already)
        values = {
            "xi": np.sqrt(s),
            "s": s,
            "volume": volume,
            "derivative": D,
            "flux_weight": a,
            "stiffness": K,
        }
        for name, value in values.items():
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    surface_area = SphericalGrid.surface_area
    total_volume = SphericalGrid.total_volume
    volume_average = SphericalGrid.volume_average

    def cell_edges(self) -> np.ndarray:
        """Shell boundaries in r/R (M + 1,) whose shells hold the node volumes (for remaps)."""
        cumulative = np.concatenate(([0.0], np.cumsum(self.volume)))
        edges = np.cbrt(cumulative / self.total_volume)
        edges[-1] = 1.0
        return edges


#: The radial schemes a scene may choose (``grid.scheme``).
SCHEMES = {"fv": SphericalGrid, "spectral": SpectralGrid}


def make_grid(nodes: int, scheme: str = "fv") -> SphericalGrid | SpectralGrid:
    """The grid of ``scheme`` (a key of :data:`SCHEMES`) with ``nodes`` nodes."""
    return SCHEMES[scheme](nodes)
