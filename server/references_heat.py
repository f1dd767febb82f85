r"""Exact series solutions for transient conduction in a homogeneous sphere.

Independent analytical reference solutions, used by the verification tests of
``parscale`` and by ``parscale verify`` (which is why they ship with the package).
This module deliberately depends only on :mod:`numpy` and :mod:`scipy` (never on
the rest of ``parscale``: no model, grid or integrator) so that it can serve as an
independent oracle; ``tests/test_verify.py`` checks its imports, and
``tests/test_analytic.py`` checks it against closed forms and limits.

All solutions are for the constant-property heat equation in a sphere of
radius :math:`R`,

.. math::

    \frac{\partial T}{\partial t}
    = \frac{a}{r^2} \frac{\partial}{\partial r}
      \left( r^2 \frac{\partial T}{\partial r} \right),
    \qquad 0 \le r < R,

with uniform initial temperature :math:`T_0`, written in terms of the reduced
radius :math:`\xi = r/R` and the Fourier number :math:`Fo = a t / R^2`.

Shape convention (all public profile functions)
-----------------------------------------------
``xi`` of shape ``(m,)`` and a scalar ``t`` give shape ``(m,)``; ``t`` of shape
``(k,)`` gives shape ``(k, m)``.  Mean (volume-average) functions return a
scalar for scalar ``t`` and shape ``(k,)`` otherwise.

References
----------
.. [1] J. Crank, *The Mathematics of Diffusion*, 2nd ed., Oxford, 1975,
   eqs. (6.18), (6.39), (6.40).
.. [2] H. S. Carslaw and J. C. Jaeger, *Conduction of Heat in Solids*, 2nd ed.,
   Oxford, 1959, §9.3 and §9.4.

Reference values (computed with this module, ``n_terms=200``)
-------------------------------------------------------------
Repository "3-phase" case: R = 5e-3 m, λ = 5.1 W/(m K), ρ = 801.1 kg/m³,
c = 241.1 J/(kg K), h = 100 W/(m² K) (Bi = 0.0980392, a = 2.64050e-5 m²/s,
Fo = 1.05620 at t = 1 s), T0 = 800 K, T_env = 400 K, t = 1 s:

==========  ================  =================  ============
ξ           exact series [K]  original code [K]  code − exact
==========  ================  =================  ============
0 (centre)  703.57817         703.578            −1.7e-4 K
0.5         699.94311         699.943            −1.1e-4 K
1 (surf.)   689.19441         689.194            −4.1e-4 K
mean        694.91222         --                 --
==========  ================  =================  ============

i.e. the original code agrees with the exact series to the 3 decimals it
reported (differences are pure rounding, < 5e-4 K).  An independent
Richardson-extrapolated method-of-lines solution gives the same values to
~1e-8 K.

Cooled-sphere case: R = 5e-3 m, λ = 1 W/(m K), ρ = 1000 kg/m³, c = 300 J/(kg K),
h = 100 W/(m² K) (Bi = 0.5, a = 3.333e-6 m²/s), T0 = 800 K, T_env = 300 K:

=====  ===========  ===========  ===========
t [s]  ξ = 0 [K]    ξ = 0.5 [K]  ξ = 1 [K]
=====  ===========  ===========  ===========
2      697.813201   675.914831   614.053017
5      531.260091   518.390050   482.341664
8      434.307267   426.832796   405.897215
10     393.490028   388.287119   373.714058
=====  ===========  ===========  ===========

"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import brentq

__all__ = [
    "dirichlet_eigenvalues",
    "dirichlet_sphere",
    "dirichlet_sphere_mean",
    "flux_eigenvalues",
    "flux_sphere",
    "flux_sphere_mean",
    "robin_eigenvalues",
    "robin_sphere",
    "robin_sphere_mean",
]

# Below this argument the cancellation-prone combination ``sin x - x cos x``
# is evaluated from its Taylor series instead of directly.
_SERIES_SWITCH = 0.5


# ---------------------------------------------------------------------------
# Small numerically careful helpers
# ---------------------------------------------------------------------------
def _sin_minus_xcos(x: ArrayLike) -> NDArray[np.float64]:
    """Evaluate ``sin(x) - x cos(x)`` without cancellation near ``x = 0``.

    Parameters
    ----------
    x : array_like
        Argument (dimensionless).

    Returns
    -------
    ndarray
        ``sin(x) - x*cos(x)``; uses the series
        ``sum_{k>=1} (-1)^(k+1) 2k x^(2k+1) / (2k+1)!`` for ``|x| < 0.5``.

    """
    x = np.asarray(x, dtype=float)
    shape = x.shape
    x = x.reshape(-1)
    out = np.sin(x) - x * np.cos(x)
    small = np.abs(x) < _SERIES_SWITCH
    if np.any(small):
        xs = x[small]
        acc = np.zeros_like(xs)
        for k in range(1, 10):
            acc += (-1) ** (k + 1) * 2 * k * xs ** (2 * k + 1) / math.factorial(2 * k + 1)
        out[small] = acc
    return out.reshape(shape)


def _x_minus_sin(y: ArrayLike) -> NDArray[np.float64]:
    """Evaluate ``y - sin(y)`` without cancellation near ``y = 0``.

    Parameters
    ----------
    y : array_like
        Argument (dimensionless).

    Returns
    -------
    ndarray
        ``y - sin(y)``.

    """
    y = np.asarray(y, dtype=float)
    shape = y.shape
    y = y.reshape(-1)
    out = y - np.sin(y)
    small = np.abs(y) < 2 * _SERIES_SWITCH
    if np.any(small):
        ys = y[small]
        acc = np.zeros_like(ys)
        for k in range(1, 10):
            acc += (-1) ** (k + 1) * ys ** (2 * k + 1) / math.factorial(2 * k + 1)
        out[small] = acc
    return out.reshape(shape)


def _sinc(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """Return ``sin(x)/x`` with the limit 1 at ``x = 0`` (unnormalised sinc)."""
    return np.sinc(x / np.pi)


def _prepare(xi: ArrayLike, t: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64], bool]:
    """Validate and reshape inputs; return ``(xi_1d, t_1d, t_was_scalar)``."""
    xi_arr = np.atleast_1d(np.asarray(xi, dtype=float))
    if xi_arr.ndim != 1:
        raise ValueError("xi must be a scalar or a 1-D array")
    if np.any(xi_arr < 0.0) or np.any(xi_arr > 1.0):
        raise ValueError("xi = r/R must lie in [0, 1]")
    t_arr = np.asarray(t, dtype=float)
    scalar_t = t_arr.ndim == 0
    t_arr = np.atleast_1d(t_arr)
    if t_arr.ndim != 1:
        raise ValueError("t must be a scalar or a 1-D array")
    if np.any(t_arr < 0.0):
        raise ValueError("t must be non-negative")
    return xi_arr, t_arr, scalar_t


def _check_positive(**kwargs: float) -> None:
    for name, value in kwargs.items():
        if not (np.isfinite(value) and value > 0.0):
            raise ValueError(f"{name} must be a positive finite number, got {value!r}")


def _series_profile(
    xi: NDArray[np.float64],
    fo: NDArray[np.float64],
    beta: NDArray[np.float64],
    coef: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Evaluate ``sum_n coef_n exp(-beta_n^2 Fo) sin(beta_n xi)/(beta_n xi)``.

    Returns shape ``(len(fo), len(xi))``.
    """
    decay = np.exp(-np.outer(fo, beta**2))  # (k, n)
    shape = _sinc(np.outer(beta, xi))  # (n, m)
    return (decay * coef) @ shape


# ---------------------------------------------------------------------------
# Convective (Robin / third-kind) boundary
# ---------------------------------------------------------------------------
@lru_cache(maxsize=64)
def _robin_roots_cached(biot: float, n: int) -> tuple[float, ...]:
    # Pole-free characteristic function divided by beta:
    #   h(beta) = g(beta)/beta = cos(beta) - (1 - Bi) sin(beta)/beta
    #           = Bi * sinc(beta) - (sin(beta) - beta cos(beta)) / beta,
    # with h(0) = Bi > 0, which removes the trivial root beta = 0 of
    # g(beta) = beta cos(beta) - (1 - Bi) sin(beta).  For every Bi > 0 the
    # n-th positive root lies strictly inside ((n - 1) pi, n pi): on each such
    # interval beta cot(beta) decreases monotonically from +inf (from 1 for
    # n = 1) to -inf, and h changes sign between the end points.
    def h(beta: float) -> float:
        s1 = float(_sin_minus_xcos(beta))
        return biot * math.sin(beta) / beta - s1 / beta if beta != 0.0 else biot

    roots = []
    for k in range(1, n + 1):
        lo, hi = (k - 1) * math.pi, k * math.pi
        root = brentq(h, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200)
        roots.append(root)
    return tuple(roots)


def robin_eigenvalues(biot: float, n: int) -> NDArray[np.float64]:
    """First ``n`` positive roots of ``beta cot(beta) = 1 - Bi``.

    Parameters
    ----------
    biot : float
        Biot number ``Bi = h R / lambda`` (dimensionless), ``Bi > 0``.
        ``np.inf`` gives the Dirichlet limit ``beta_n = n pi``.
    n : int
        Number of roots.

    Returns
    -------
    ndarray of shape (n,)
        Roots ``beta_1 < beta_2 < ...`` (dimensionless), with
        ``(n - 1) pi < beta_n < n pi``.

    Notes
    -----
    Roots are bracketed on ``[(n - 1) pi, n pi]`` and polished with
    :func:`scipy.optimize.brentq` applied to the pole-free function
    ``(beta cos(beta) - (1 - Bi) sin(beta)) / beta``, whose value at
    ``beta = 0`` is ``Bi`` (so the trivial root ``beta = 0`` is excluded).
    For ``Bi = 1`` the roots are exactly ``(n - 1/2) pi``.

    """
    if n < 1:
        raise ValueError("n must be >= 1")
    if np.isposinf(biot):
        return np.pi * np.arange(1, n + 1, dtype=float)
    if not (np.isfinite(biot) and biot > 0.0):
        raise ValueError(f"biot must be > 0, got {biot!r}")
    return np.array(_robin_roots_cached(float(biot), int(n)))


def _robin_coefficients(beta: NDArray[np.float64]) -> NDArray[np.float64]:
    """``C_n = 4 (sin b - b cos b) / (2 b - sin 2b)`` (cancellation-free)."""
    return 4.0 * _sin_minus_xcos(beta) / _x_minus_sin(2.0 * beta)


def robin_sphere(
    xi: ArrayLike,
    t: ArrayLike,
    *,
    radius: float,
    diffusivity: float,
    biot: float,
    T0: float,
    T_env: float,
    n_terms: int = 200,
) -> NDArray[np.float64]:
    r"""Temperature in a sphere cooled/heated by convection (Crank eq. 6.39).

    Sphere initially at uniform ``T0``; for ``t > 0`` the surface exchanges
    heat with surroundings at ``T_env`` through
    ``-lambda dT/dr = h (T - T_env)`` at ``r = R``.

    .. math::

        \frac{T - T_{env}}{T_0 - T_{env}} = \sum_{n \ge 1} C_n
        e^{-\beta_n^2 Fo} \frac{\sin(\beta_n \xi)}{\beta_n \xi},
        \qquad C_n = \frac{4 (\sin\beta_n - \beta_n\cos\beta_n)}
                           {2\beta_n - \sin 2\beta_n},

    with ``beta_n`` the positive roots of ``beta cot(beta) = 1 - Bi``.

    Parameters
    ----------
    xi : array_like, shape (m,)
        Reduced radius ``r / R`` in ``[0, 1]`` (dimensionless).
    t : float or array_like, shape (k,)
        Time since the start of the exposure [s], ``t >= 0``.
    radius : float
        Sphere radius ``R`` [m].
    diffusivity : float
        Thermal diffusivity ``a = lambda / (rho c)`` [m^2/s].
    biot : float
        Biot number ``Bi = h R / lambda`` [-], ``Bi >= 0``; ``Bi = 0`` is an
        insulated sphere (``T = T0``), ``np.inf`` the Dirichlet limit.
    T0 : float
        Uniform initial temperature [K].
    T_env : float
        Ambient (fluid) temperature [K].
    n_terms : int, optional
        Number of series terms (default 200).

    Returns
    -------
    ndarray
        Temperature [K], shape ``(m,)`` for scalar ``t`` else ``(k, m)``.

    Notes
    -----
    At ``t = 0`` the series converges only slowly (like an alternating
    ``1/n`` series); for ``Fo > 1e-3`` 200 terms are converged to machine
    precision.

    """
    _check_positive(radius=radius, diffusivity=diffusivity)
    xi_arr, t_arr, scalar_t = _prepare(xi, t)
    if biot < 0.0 or np.isnan(biot):
        raise ValueError(f"biot must be >= 0, got {biot!r}")
    if biot == 0.0:
        out = np.full((t_arr.size, xi_arr.size), float(T0))
    else:
        if np.isposinf(biot):
            out = dirichlet_sphere(
                xi_arr,
                t_arr,
                radius=radius,
                diffusivity=diffusivity,
                T0=T0,
                T_surface=T_env,
                n_terms=n_terms,
            )
        else:
            beta = robin_eigenvalues(biot, n_terms)
            coef = _robin_coefficients(beta)
            fo = diffusivity * t_arr / radius**2
            out = T_env + (T0 - T_env) * _series_profile(xi_arr, fo, beta, coef)
    return out[0] if scalar_t else out


def robin_sphere_mean(
    t: ArrayLike,
    *,
    radius: float,
    diffusivity: float,
    biot: float,
    T0: float,
    T_env: float,
    n_terms: int = 200,
) -> NDArray[np.float64] | float:
    r"""Volume-averaged temperature of the convectively cooled sphere.

    .. math::

        \frac{\bar T - T_{env}}{T_0 - T_{env}} = \sum_{n \ge 1} C_n
        e^{-\beta_n^2 Fo}\,
        \frac{3 (\sin\beta_n - \beta_n\cos\beta_n)}{\beta_n^3}
        = \sum_{n \ge 1} \frac{6 Bi^2 e^{-\beta_n^2 Fo}}
                              {\beta_n^2 (\beta_n^2 + Bi^2 - Bi)}.

    Parameters
    ----------
    t : float or array_like, shape (k,)
        Time [s], ``t >= 0``.
    radius : float
        Sphere radius ``R`` [m].
    diffusivity : float
        Thermal diffusivity ``a`` [m^2/s].
    biot : float
        Biot number ``Bi = h R / lambda`` [-], ``Bi >= 0``.
    T0 : float
        Uniform initial temperature [K].
    T_env : float
        Ambient temperature [K].
    n_terms : int, optional
        Number of series terms (default 200).

    Returns
    -------
    float or ndarray
        Mean temperature ``(3/R^3) int_0^R T r^2 dr`` [K]; a float for scalar
        ``t``, otherwise shape ``(k,)``.

    """
    _check_positive(radius=radius, diffusivity=diffusivity)
    _, t_arr, scalar_t = _prepare(0.0, t)
    if biot < 0.0 or np.isnan(biot):
        raise ValueError(f"biot must be >= 0, got {biot!r}")
    if biot == 0.0:
        out = np.full(t_arr.size, float(T0))
    else:
        if np.isposinf(biot):
            return dirichlet_sphere_mean(
                t,
                radius=radius,
                diffusivity=diffusivity,
                T0=T0,
                T_surface=T_env,
                n_terms=n_terms,
            )
        beta = robin_eigenvalues(biot, n_terms)
        weight = _robin_coefficients(beta) * 3.0 * _sin_minus_xcos(beta) / beta**3
        fo = diffusivity * t_arr / radius**2
        out = T_env + (T0 - T_env) * (np.exp(-np.outer(fo, beta**2)) @ weight)
    return float(out[0]) if scalar_t else out


# ---------------------------------------------------------------------------
# Prescribed surface temperature (Dirichlet / first-kind) boundary
# ---------------------------------------------------------------------------
def dirichlet_eigenvalues(n: int) -> NDArray[np.float64]:
    """Eigenvalues ``n pi`` of the sphere with prescribed surface temperature.

    Parameters
    ----------
    n : int
        Number of eigenvalues.

    Returns
    -------
    ndarray of shape (n,)
        ``pi, 2 pi, ..., n pi`` (dimensionless).

    """
    return np.pi * np.arange(1, n + 1, dtype=float)


def dirichlet_sphere(
    xi: ArrayLike,
    t: ArrayLike,
    *,
    radius: float,
    diffusivity: float,
    T0: float,
    T_surface: float,
    n_terms: int = 200,
) -> NDArray[np.float64]:
    r"""Temperature in a sphere whose surface is suddenly held at ``T_surface``.

    Crank eq. (6.18):

    .. math::

        \frac{T - T_s}{T_0 - T_s} = 2 \sum_{n \ge 1} (-1)^{n+1}
        \frac{\sin(n\pi\xi)}{n\pi\xi} e^{-n^2\pi^2 Fo}.

    Parameters
    ----------
    xi : array_like, shape (m,)
        Reduced radius ``r / R`` in ``[0, 1]`` (dimensionless).
    t : float or array_like, shape (k,)
        Time [s], ``t >= 0``.
    radius : float
        Sphere radius ``R`` [m].
    diffusivity : float
        Thermal diffusivity ``a`` [m^2/s].
    T0 : float
        Uniform initial temperature [K].
    T_surface : float
        Imposed surface temperature for ``t > 0`` [K].
    n_terms : int, optional
        Number of series terms (default 200).

    Returns
    -------
    ndarray
        Temperature [K], shape ``(m,)`` for scalar ``t`` else ``(k, m)``.
        At ``xi = 1`` the series gives exactly ``T_surface`` for every ``t``
        (including ``t = 0``, where the solution is discontinuous).

    Notes
    -----
    At ``t = 0`` and ``xi = 0`` the series is ``2 sum (-1)^(n+1)``, which does
    not converge (partial sums alternate between 2 and 0); avoid evaluating
    exactly there.  For ``Fo > 1e-3`` 200 terms are converged to machine
    precision.

    """
    _check_positive(radius=radius, diffusivity=diffusivity)
    xi_arr, t_arr, scalar_t = _prepare(xi, t)
    beta = dirichlet_eigenvalues(n_terms)
    coef = 2.0 * (-1.0) ** np.arange(2, n_terms + 2)  # 2 (-1)^(n+1)
    fo = diffusivity * t_arr / radius**2
    out = T_surface + (T0 - T_surface) * _series_profile(xi_arr, fo, beta, coef)
    # sin(n pi) is not exactly zero in floating point; pin the surface value.
    out[:, xi_arr == 1.0] = T_surface
    return out[0] if scalar_t else out


def dirichlet_sphere_mean(
    t: ArrayLike,
    *,
    radius: float,
    diffusivity: float,
    T0: float,
    T_surface: float,
    n_terms: int = 200,
) -> NDArray[np.float64] | float:
    r"""Volume-averaged temperature of the sphere with prescribed surface temperature.

    .. math::

        \frac{\bar T - T_s}{T_0 - T_s} = \frac{6}{\pi^2}
        \sum_{n \ge 1} \frac{e^{-n^2\pi^2 Fo}}{n^2}.

    Parameters
    ----------
    t : float or array_like, shape (k,)
        Time [s], ``t >= 0``.
    radius : float
        Sphere radius ``R`` [m].
    diffusivity : float
        Thermal diffusivity ``a`` [m^2/s].
    T0 : float
        Uniform initial temperature [K].
    T_surface : float
        Imposed surface temperature [K].
    n_terms : int, optional
        Number of series terms (default 200).

    Returns
    -------
    float or ndarray
        Mean temperature [K]; float for scalar ``t``, else shape ``(k,)``.

    """
    _check_positive(radius=radius, diffusivity=diffusivity)
    _, t_arr, scalar_t = _prepare(0.0, t)
    n = np.arange(1, n_terms + 1, dtype=float)
    fo = diffusivity * t_arr / radius**2
    factor = (6.0 / np.pi**2) * (np.exp(-np.outer(fo, (n * np.pi) ** 2)) @ (1.0 / n**2))
    out = T_surface + (T0 - T_surface) * factor
    return float(out[0]) if scalar_t else out


# ---------------------------------------------------------------------------
# Prescribed constant surface heat flow (Neumann / second-kind) boundary
# ---------------------------------------------------------------------------
@lru_cache(maxsize=8)
def _flux_roots_cached(n: int) -> tuple[float, ...]:
    # Roots of tan(alpha) = alpha, via the pole-free g = sin(a) - a cos(a).
    # The k-th positive root lies in (k pi, k pi + pi/2) where g changes sign
    # (g(k pi) = -k pi (-1)^k, g(k pi + pi/2) = (-1)^k).
    def g(alpha: float) -> float:
        return math.sin(alpha) - alpha * math.cos(alpha)

    roots = []
    for k in range(1, n + 1):
        lo, hi = k * math.pi, k * math.pi + 0.5 * math.pi
        roots.append(brentq(g, lo, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps, maxiter=200))
    return tuple(roots)


def flux_eigenvalues(n: int) -> NDArray[np.float64]:
    """First ``n`` positive roots of ``tan(alpha) = alpha``.

    Parameters
    ----------
    n : int
        Number of roots.

    Returns
    -------
    ndarray of shape (n,)
        Roots (dimensionless), ``alpha_1 = 4.4934...``,
        ``n pi < alpha_n < (n + 1/2) pi``.

    """
    if n < 1:
        raise ValueError("n must be >= 1")
    return np.array(_flux_roots_cached(int(n)))


def flux_sphere(
    xi: ArrayLike,
    t: ArrayLike,
    *,
    radius: float,
    conductivity: float,
    diffusivity: float,
    Q: float,
    T0: float,
    n_terms: int = 200,
) -> NDArray[np.float64]:
    r"""Temperature in a sphere receiving a constant total heat flow ``Q``.

    Sphere initially at uniform ``T0``; for ``t > 0`` the surface flux density
    ``F = Q / (4 pi R^2)`` enters the particle, ``lambda dT/dr = F`` at
    ``r = R`` (Carslaw & Jaeger §9.3):

    .. math::

        T - T_0 = \frac{F R}{\lambda} \left[ 3 Fo + \frac{\xi^2}{2}
        - \frac{3}{10} - \frac{2}{\xi} \sum_{n \ge 1}
        \frac{\sin(\alpha_n \xi)}{\alpha_n^2 \sin\alpha_n}
        e^{-\alpha_n^2 Fo} \right],

    with ``alpha_n`` the positive roots of ``tan(alpha) = alpha``.  The
    series term is evaluated as
    ``2 sinc(alpha_n xi) / (alpha_n sin(alpha_n))`` so that ``xi = 0`` is
    regular.

    Parameters
    ----------
    xi : array_like, shape (m,)
        Reduced radius ``r / R`` in ``[0, 1]`` (dimensionless).
    t : float or array_like, shape (k,)
        Time [s], ``t >= 0``.
    radius : float
        Sphere radius ``R`` [m].
    conductivity : float
        Thermal conductivity ``lambda`` [W/(m K)].
    diffusivity : float
        Thermal diffusivity ``a = lambda / (rho c)`` [m^2/s].
    Q : float
        Total heat flow through the surface [W], positive into the particle.
    T0 : float
        Uniform initial temperature [K].
    n_terms : int, optional
        Number of series terms (default 200).

    Returns
    -------
    ndarray
        Temperature [K], shape ``(m,)`` for scalar ``t`` else ``(k, m)``.

    Notes
    -----
    The volume average is exactly ``T0 + Q t / (rho c V)`` because each
    eigenfunction ``sin(alpha_n xi)/xi`` has zero volume mean and
    ``int_0^1 3 xi^2 (xi^2/2 - 3/10) d xi = 0``.  For ``Fo >~ 0.2`` the profile
    is the parabola ``3 Fo + xi^2/2 - 3/10`` to within ``exp(-alpha_1^2 Fo)``.

    """
    _check_positive(radius=radius, diffusivity=diffusivity, conductivity=conductivity)
    xi_arr, t_arr, scalar_t = _prepare(xi, t)
    alpha = flux_eigenvalues(n_terms)
    coef = 2.0 / (alpha * np.sin(alpha))
    fo = diffusivity * t_arr / radius**2
    series = _series_profile(xi_arr, fo, alpha, coef)  # (k, m)
    bracket = 3.0 * fo[:, None] + 0.5 * xi_arr[None, :] ** 2 - 0.3 - series
    flux = Q / (4.0 * np.pi * radius**2)
    out = T0 + flux * radius / conductivity * bracket
    return out[0] if scalar_t else out


def flux_sphere_mean(
    t: ArrayLike,
    *,
    radius: float,
    conductivity: float,
    diffusivity: float,
    Q: float,
    T0: float,
) -> NDArray[np.float64] | float:
    """Volume-averaged temperature of the sphere heated by constant ``Q``.

    Parameters
    ----------
    t : float or array_like, shape (k,)
        Time [s], ``t >= 0``.
    radius : float
        Sphere radius ``R`` [m].
    conductivity : float
        Thermal conductivity ``lambda`` [W/(m K)].
    diffusivity : float
        Thermal diffusivity ``a`` [m^2/s].
    Q : float
        Total heat flow into the particle [W].
    T0 : float
        Uniform initial temperature [K].

    Returns
    -------
    float or ndarray
        ``T0 + Q t / (rho c V) = T0 + 3 (F R / lambda) Fo`` [K], with
        ``rho c = lambda / a`` and ``V = 4/3 pi R^3``.

    """
    _check_positive(radius=radius, diffusivity=diffusivity, conductivity=conductivity)
    _, t_arr, scalar_t = _prepare(0.0, t)
    rho_c = conductivity / diffusivity
    volume = 4.0 / 3.0 * np.pi * radius**3
    out = T0 + Q * t_arr / (rho_c * volume)
    return float(out[0]) if scalar_t else out
