"""Closed-form and tabulated references for a reacting porous sphere.

Used by ``parscale verify`` and by the verification tests (``tests/support/
reference_porous.py`` re-exports them beside its transient reference solver).
Depends only on :mod:`numpy` (never on the rest of ``parscale``), so it stays an
independent oracle. SI units, concentrations in kmol/m^3.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["WEN_TABLE", "effectiveness_factor", "steady_profile"]

#: Wen's pseudo-steady solid conversion X at t = 0.5, 1.0, ..., 4.5 s.
WEN_TABLE = (
    np.arange(1, 10) * 0.5,
    np.array([0.12825, 0.25647, 0.38469, 0.51291, 0.64111, 0.76933, 0.89482, 0.96980, 0.99762]),
)


# --------------------------------------------------------------------------------------
# Steady isothermal first-order reaction: closed form
# --------------------------------------------------------------------------------------


def _phi_coth_m1(phi: np.ndarray) -> np.ndarray:
    """Return phi coth(phi) - 1, with its Taylor series for small phi (no cancellation)."""
    p2 = phi * phi
    series = p2 / 3.0 * (1.0 - p2 / 15.0 * (1.0 - p2 * 2.0 / 21.0 * (1.0 - p2 * 3.0 / 20.0)))
    safe = np.where(phi < 0.05, 1.0, phi)
    return np.where(phi < 0.05, series, safe / np.tanh(safe) - 1.0)


def effectiveness_factor(thiele, sherwood=math.inf):
    """Effectiveness factor of a first-order isothermal reaction in a sphere with film.

    Steady state of ``D_e r^-2 (r^2 c')' = k_eff c`` with ``c'(0) = 0`` and
    ``D_e c'(R) = k_m (c_fluid - c(R))``; ``thiele = R sqrt(k_eff / D_e)`` (-),
    ``sherwood = k_m R / D_e`` (-, ``inf`` = no film).  ``eta`` is the mean consumption
    divided by ``k_eff c_fluid`` (whole particle at the fluid concentration)::

        eta_0 = 3 (phi coth(phi) - 1) / phi^2             (no film)
        1/eta = 1/eta_0 + phi^2 / (3 Sh)                  (film resistance in series)

    Derivation: ``c/c_fluid = B sinh(phi xi)/xi`` (see :func:`steady_profile`) and
    ``eta = 3 u'(1) / phi^2`` (volume integral of the ODE) with ``u'(1) = Sh (1 - u(1))``.
    Broadcasts over ``thiele`` and ``sherwood``; ``thiele = 0`` gives 1.
    """
    phi = np.asarray(thiele, dtype=float)
    sh = np.asarray(sherwood, dtype=float)
    p2 = phi * phi
    small = phi < 0.05
    eta0 = np.where(
        small,
        1.0 - p2 / 15.0 * (1.0 - p2 * 2.0 / 21.0),
        3.0 * _phi_coth_m1(phi) / np.where(small, 1.0, p2),
    )
    eta = 1.0 / (1.0 / eta0 + p2 / (3.0 * sh))
    return float(eta) if eta.ndim == 0 else eta


def steady_profile(xi, thiele, sherwood=math.inf):
    """Steady concentration ratio ``c(r) / c_fluid`` at ``xi = r / R`` (see above).

    ``u(xi) = sinh(phi xi) / (xi sinh(phi)) / (1 + (phi coth(phi) - 1) / Sh)``, i.e.
    ``u = B sinh(phi xi)/xi`` with ``B = Sh / (phi cosh(phi) + (Sh - 1) sinh(phi))``;
    ``u(0) = phi / sinh(phi)`` times the same film factor.  Overflow-free for large
    ``phi``; requires ``thiele > 0``.
    """
    xi = np.asarray(xi, dtype=float)
    phi = float(thiele)
    x = np.where(xi > 0.0, xi, 1.0)
    ratio = np.where(xi > 0.0, -np.expm1(-2.0 * phi * x) / x, 2.0 * phi)  # 2 e^-phi x sinh/x
    shape = np.exp(phi * (xi - 1.0)) * ratio / -np.expm1(-2.0 * phi)
    return shape / (1.0 + float(_phi_coth_m1(np.asarray(phi))) / float(sherwood))
