"""Independent reference for the drying of a wet-core sphere: a sharp receding front.

Depends only on :mod:`numpy` and :mod:`scipy`, never on ``parscale``. SI units,
concentrations in kmol/m^3. The liquid fills the pores of the core ``r < r_f(t)``
(``c_Lp`` kmol of liquid per m^3 of particle) and evaporates at the front only,
where the vapour is saturated (``c*``); the dry shell ``r_f < r < R`` holds vapour
in its gas porosity ``eps`` and the ambient keeps ``c(R) = 0``::

    eps dc/dt = D_eff r^-2 d/dr(r^2 dc/dr)          r_f < r < R
    c(r_f) = c*,  c(R) = 0,  c(r, 0) = 0
    (c_Lp - eps c*) (-dr_f/dt) = -D_eff dc/dr |_(r_f)    (liquid lost = vapour into the
                                                          shell + vapour left in the pores)

Solved on the front-fixed coordinate ``xi = (r - r_f)/(R - r_f)`` (Landau transform)
by second-order finite differences and scipy's Radau until ``r_f`` reaches
``end_fraction * r_c``; the short rest is added from the quasi-steady law. With
``eps = 0`` (no vapour storage) the front obeys the quasi-steady law exactly, whose
drying time is :func:`quasi_steady_time`.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

__all__ = ["quasi_steady_profile", "quasi_steady_time", "sharp_front_drying"]


def quasi_steady_time(
    R: float, r_c: float, c_Lp: float, c_sat: float, D_eff: float, r_f: float = 0.0
) -> float:
    """Pure-diffusion quasi-steady time (s) for the front to recede from ``r_c`` to ``r_f``.

    ``t = c_Lp / (D_eff c*) [r^2/2 - r^3/(3R)]_(r_f)^(r_c)``: the liquid of the shell
    between the two radii, removed by the steady flow ``4 pi D_eff c* / (1/r - 1/R)``.
    """

    def g(r):
        return r * r / 2.0 - r**3 / (3.0 * R)

    return c_Lp / (D_eff * c_sat) * (g(r_c) - g(r_f))


def quasi_steady_profile(r: np.ndarray, r_f: float, R: float, c_sat: float) -> np.ndarray:
    """Quasi-steady vapour concentration ``c* (1/r - 1/R) / (1/r_f - 1/R)`` in the dry shell."""
    return c_sat * (1.0 / r - 1.0 / R) / (1.0 / r_f - 1.0 / R)


def sharp_front_drying(
    R: float,
    r_c: float,
    c_Lp: float,
    c_sat: float,
    D_eff: float,
    eps: float,
    cells: int = 100,
    end_fraction: float = 1e-3,
    complete: bool = True,
    rtol: float = 1e-10,
) -> float:
    """Drying time (s) of the sharp-front problem of the module docstring.

    ``eps`` is the gas porosity of the dry shell (vapour storage); ``cells`` the
    number of intervals in ``xi``. With ``complete`` false, the time at which the
    front reaches ``end_fraction * r_c`` (the liquid ``end_fraction^3`` of its start).
    Measured: 3.772529 s for the original's case (end_fraction 1e-3 and 3e-4, 100 and
    200 cells agree to 1e-6 s). The unknown is ``u = r c`` (``eps u_t = D_eff u_rr``),
    so that the quasi-steady profile, linear in ``r``, has no truncation error.
    """
    xi = np.linspace(0.0, 1.0, cells + 1)
    h = xi[1]
    inner = xi[1:-1]
    net = c_Lp - eps * c_sat

    def rhs(t, y):
        r_f, u = y[0], y[1:]
        L = R - r_f
        full = np.concatenate(([r_f * c_sat], u, [0.0]))
        du0 = (-3.0 * full[0] + 4.0 * full[1] - full[2]) / (2.0 * h) / L  # du/dr at r_f
        drf = D_eff * (du0 - c_sat) / (r_f * net)  # dc/dr = (du/dr - c)/r; < 0
        u_xx = (full[2:] - 2.0 * u + full[:-2]) / (h * h)
        u_x = (full[2:] - full[:-2]) / (2.0 * h)
        return np.concatenate(([drf], D_eff * u_xx / (eps * L * L) + u_x * drf * (1.0 - inner) / L))

    n = cells
    sparsity = np.zeros((n, n), bool)
    sparsity[:, 0] = sparsity[0, :3] = True
    idx = np.arange(1, n)
    for k in (-1, 0, 1):
        ok = (idx + k >= 1) & (idx + k < n)
        sparsity[idx[ok], idx[ok] + k] = True
    sparsity[1:, 1:3] = True  # through dr_f/dt

    def reached(t, y):
        return y[0] - end_fraction * r_c

    reached.terminal = True
    y0 = np.concatenate(([r_c], np.zeros(cells - 1)))
    t_guess = 2.0 * quasi_steady_time(R, r_c, c_Lp, c_sat, D_eff)
    sol = solve_ivp(
        rhs,
        (0.0, t_guess),
        y0,
        method="Radau",
        rtol=rtol,
        atol=1e-14 * c_sat * R,
        events=reached,
        jac_sparsity=sparsity,
    )
    if sol.status != 1:
        raise RuntimeError(f"the front did not reach {end_fraction} r_c: {sol.message}")
    rest = quasi_steady_time(R, end_fraction * r_c, net, c_sat, D_eff) if complete else 0.0
    return float(sol.t_events[0][0] + rest)
