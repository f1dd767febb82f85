"""Verification of the analytical reference solutions in ``tests/analytic.py``.

The series solutions are checked against an *independent* numerical solution:
a method-of-lines finite-difference discretisation of the heat equation in the
variable ``w = xi * theta`` (which turns the spherical Laplacian into
``w_xixi``), integrated with ``scipy.integrate.solve_ivp(method="BDF")`` at
tight tolerances on two grids (N and 2N intervals) and Richardson-extrapolated
(the spatial scheme is second order).  The extrapolated numerical solution
agrees with the series to ~1e-9 of the temperature scale.

Only numpy/scipy are used here; nothing from ``parscale`` is imported.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.integrate import solve_ivp

from tests.support import analytic as an

# ---------------------------------------------------------------------------
# Independent numerical reference: method of lines on w = xi * theta
# ---------------------------------------------------------------------------


def _mol_once(kind: str, n: int, fo: tuple[float, ...], biot: float) -> np.ndarray:
    """Dimensionless profile theta(Fo, xi_j) on the nodes xi_j = j/n, j = 0..n.

    kind = "robin":     theta = (T - T_env)/(T0 - T_env), theta(0) = 1,
                        -theta_xi = Bi theta at xi = 1.
    kind = "dirichlet": theta = (T - Ts)/(T0 - Ts), theta(0) = 1, theta(1) = 0.
    kind = "flux":      theta = (T - T0)/(F R / lambda), theta(0) = 0,
                        theta_xi = 1 at xi = 1.
    """
    d = 1.0 / n
    xi = d * np.arange(1, n + 1)
    m = n - 1 if kind == "dirichlet" else n  # unknowns w_1..w_m (w_0 = 0)
    lap = sp.diags([np.ones(m - 1), -2.0 * np.ones(m), np.ones(m - 1)], [-1, 0, 1], format="lil")
    rhs = np.zeros(m)
    if kind == "robin":
        # ghost node: w_{n+1} = w_{n-1} + 2 d w_xi,  w_xi(1) = (1 - Bi) w_n
        lap[m - 1, m - 2] = 2.0
        lap[m - 1, m - 1] = -2.0 + 2.0 * d * (1.0 - biot)
    elif kind == "flux":
        # theta_xi(1) = 1  ->  w_xi(1) = w_n + 1
        lap[m - 1, m - 2] = 2.0
        lap[m - 1, m - 1] = -2.0 + 2.0 * d
        rhs[m - 1] = 2.0 * d
    jac = (lap / d**2).tocsc()
    rhs /= d**2
    w0 = xi[:m] * (0.0 if kind == "flux" else 1.0)
    fo_arr = np.asarray(fo)
    sol = solve_ivp(
        lambda _t, w: jac @ w + rhs,
        (0.0, float(fo_arr[-1])),
        w0,
        method="BDF",
        t_eval=fo_arr,
        jac=jac,
        rtol=1e-10,
        atol=1e-13,
    )
    assert sol.success, sol.message
    w = sol.y.T
    if kind == "dirichlet":
        w = np.hstack([w, np.zeros((fo_arr.size, 1))])
    theta = np.empty((fo_arr.size, n + 1))
    theta[:, 1:] = w / xi
    theta[:, 0] = w[:, 0] / d  # theta(0) = w_xi(0), central difference with w odd
    return theta


@lru_cache(maxsize=32)
def mol_theta(
    kind: str, fo: tuple[float, ...], biot: float = 0.0, n: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Richardson-extrapolated MOL solution: (xi nodes, theta of shape (k, n+1))."""
    coarse = _mol_once(kind, n, fo, biot)
    fine = _mol_once(kind, 2 * n, fo, biot)[:, ::2]
    return np.linspace(0.0, 1.0, n + 1), (4.0 * fine - coarse) / 3.0


# Cooled-sphere case from the brief -------------------------------------------------
R_C, LAM_C, RHO_C, CP_C, H_C = 5e-3, 1.0, 1000.0, 300.0, 100.0
A_C = LAM_C / (RHO_C * CP_C)
BI_C = H_C * R_C / LAM_C  # 0.5
T0_C, TENV_C = 800.0, 300.0
T_C = np.array([2.0, 5.0, 8.0, 10.0])

# Repository "3-phase" case -----------------------------------------------------
R_3, LAM_3, RHO_3, CP_3, H_3 = 5e-3, 5.1, 801.1, 241.1, 100.0
A_3 = LAM_3 / (RHO_3 * CP_3)
BI_3 = H_3 * R_3 / LAM_3
T0_3, TENV_3 = 800.0, 400.0

GL_X, GL_W = np.polynomial.legendre.leggauss(64)
GL_X, GL_W = 0.5 * (GL_X + 1.0), 0.5 * GL_W  # Gauss-Legendre on [0, 1]


def volume_mean(profile: np.ndarray) -> np.ndarray:
    """3 int_0^1 xi^2 T dxi for profiles evaluated at GL_X (last axis)."""
    return profile @ (3.0 * GL_X**2 * GL_W)


# ---------------------------------------------------------------------------
# Eigenvalues
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("biot", [1e-8, 1e-3, 0.1, 0.5, 0.999, 1.0, 1.001, 2.0, 10.0, 1e4])
def test_robin_eigenvalues_roots_and_brackets(biot):
    beta = an.robin_eigenvalues(biot, 200)
    n = np.arange(1, 201)
    assert np.all(beta > (n - 1) * np.pi) and np.all(beta < n * np.pi)
    assert np.all(np.diff(beta) > 0)
    # residual of the pole-free form g = beta cos(beta) - (1 - Bi) sin(beta)
    g = beta * np.cos(beta) - (1.0 - biot) * np.sin(beta)
    scale = beta + abs(1.0 - biot)
    assert np.max(np.abs(g) / scale) < 1e-12


def test_robin_eigenvalues_special_values():
    np.testing.assert_allclose(
        an.robin_eigenvalues(1.0, 50), (np.arange(1, 51) - 0.5) * np.pi, rtol=1e-14
    )
    # Bi -> 0: beta_1^2 = 3 Bi (1 - Bi/5 + ...), higher roots -> roots of tan x = x
    bi = 1e-6
    beta = an.robin_eigenvalues(bi, 4)
    np.testing.assert_allclose(beta[0] ** 2, 3 * bi * (1 - bi / 5), rtol=1e-9)
    np.testing.assert_allclose(beta[1:], an.flux_eigenvalues(3), rtol=1e-5)
    # Bi -> inf: beta_n -> n pi (beta_n ~ n pi (1 - 1/Bi))
    np.testing.assert_allclose(an.robin_eigenvalues(1e8, 5), np.pi * np.arange(1, 6), rtol=1e-7)
    # tabulated first root for Bi = 0.5 (beta cot beta = 0.5)
    np.testing.assert_allclose(an.robin_eigenvalues(0.5, 1)[0], 1.1655611852072114, rtol=1e-13)


def test_flux_eigenvalues():
    alpha = an.flux_eigenvalues(200)
    np.testing.assert_allclose(
        alpha[:3], [4.493409457909064, 7.725251836937707, 10.904121659428899], rtol=1e-13
    )
    assert np.max(np.abs(np.sin(alpha) - alpha * np.cos(alpha)) / alpha) < 1e-12


# ---------------------------------------------------------------------------
# Shapes and trivial limits
# ---------------------------------------------------------------------------


def test_shapes():
    xi = np.linspace(0, 1, 7)
    kw = dict(radius=R_C, diffusivity=A_C, biot=BI_C, T0=T0_C, T_env=TENV_C)
    assert an.robin_sphere(xi, 2.0, **kw).shape == (7,)
    assert an.robin_sphere(xi, T_C, **kw).shape == (4, 7)
    assert an.robin_sphere(0.3, T_C, **kw).shape == (4, 1)
    assert isinstance(an.robin_sphere_mean(2.0, **kw), float)
    assert an.robin_sphere_mean(T_C, **kw).shape == (4,)
    kd = dict(radius=R_C, diffusivity=A_C, T0=T0_C, T_surface=TENV_C)
    assert an.dirichlet_sphere(xi, T_C, **kd).shape == (4, 7)
    assert an.dirichlet_sphere_mean(T_C, **kd).shape == (4,)
    kf = dict(radius=R_C, conductivity=LAM_C, diffusivity=A_C, Q=0.1, T0=T0_C)
    assert an.flux_sphere(xi, 2.0, **kf).shape == (7,)
    assert an.flux_sphere(xi, T_C, **kf).shape == (4, 7)
    assert an.flux_sphere_mean(T_C, **kf).shape == (4,)
    with pytest.raises(ValueError):
        an.robin_sphere([1.5], 1.0, **kw)
    with pytest.raises(ValueError):
        an.robin_sphere([0.5], -1.0, **kw)


def test_robin_biot_zero_and_infinity():
    xi = np.linspace(0, 1, 11)
    kw = dict(radius=R_C, diffusivity=A_C, T0=T0_C, T_env=TENV_C)
    np.testing.assert_array_equal(an.robin_sphere(xi, T_C, biot=0.0, **kw), T0_C)
    inf = an.robin_sphere(xi, T_C, biot=np.inf, **kw)
    dir_ = an.dirichlet_sphere(xi, T_C, radius=R_C, diffusivity=A_C, T0=T0_C, T_surface=TENV_C)
    np.testing.assert_array_equal(inf, dir_)
    np.testing.assert_array_equal(inf[:, -1], TENV_C)
    big = an.robin_sphere(xi, T_C, biot=1e7, **kw)
    np.testing.assert_allclose(
        big,
        an.dirichlet_sphere(xi, T_C, radius=R_C, diffusivity=A_C, T0=T0_C, T_surface=TENV_C),
        atol=1e-3,
    )


def test_initial_condition():
    """At t = 0 the (slowly converging) series reproduce the uniform T0."""
    xi = np.linspace(0.1, 0.9, 9)
    kw = dict(radius=R_C, diffusivity=A_C, T0=T0_C, n_terms=4000)
    rob = an.robin_sphere(xi, 0.0, biot=BI_C, T_env=TENV_C, **kw)
    np.testing.assert_allclose(rob, T0_C, atol=0.05)  # 1e-4 of the 500 K span
    # the Robin solution is continuous at t = 0, the surface is also T0
    assert abs(an.robin_sphere([1.0], 0.0, biot=BI_C, T_env=TENV_C, **kw)[0] - T0_C) < 0.05
    dirc = an.dirichlet_sphere(xi, 0.0, T_surface=TENV_C, **kw)
    np.testing.assert_allclose(dirc, T0_C, atol=0.5)
    kf = dict(radius=R_C, conductivity=LAM_C, diffusivity=A_C, Q=0.5, T0=T0_C, n_terms=4000)
    scale = 0.5 / (4 * np.pi * R_C**2) * R_C / LAM_C  # F R / lambda
    flx = an.flux_sphere(np.linspace(0, 1, 11), 0.0, **kf)
    np.testing.assert_allclose(flx, T0_C, atol=2e-4 * scale)
    # means at t = 0 (Dirichlet tail ~ 6/(pi^2 N) of the span: 0.076 K for N = 4000)
    assert an.robin_sphere_mean(
        0.0, radius=R_C, diffusivity=A_C, biot=BI_C, T0=T0_C, T_env=TENV_C, n_terms=4000
    ) == pytest.approx(T0_C, abs=1e-6)
    assert an.dirichlet_sphere_mean(
        0.0, radius=R_C, diffusivity=A_C, T0=T0_C, T_surface=TENV_C, n_terms=4000
    ) == pytest.approx(T0_C, abs=0.1)


def test_series_truncation_converged():
    xi = np.linspace(0, 1, 21)
    t = np.array([1e-3, 0.01, 0.1, 1.0, 10.0]) * R_C**2 / A_C  # Fo from 1e-3
    kw = dict(radius=R_C, diffusivity=A_C, T0=T0_C)
    a = an.robin_sphere(xi, t, biot=BI_C, T_env=TENV_C, **kw)
    b = an.robin_sphere(xi, t, biot=BI_C, T_env=TENV_C, n_terms=800, **kw)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
    a = an.dirichlet_sphere(xi, t, T_surface=TENV_C, **kw)
    b = an.dirichlet_sphere(xi, t, T_surface=TENV_C, n_terms=800, **kw)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)


# ---------------------------------------------------------------------------
# Comparison with the independent numerical solution
# ---------------------------------------------------------------------------

FO_GRID = (0.01, 0.03, 0.1, 0.3, 1.0)


@pytest.mark.parametrize("biot", [0.05, 0.5, 1.0, 5.0, 50.0])
def test_robin_matches_numerical(biot):
    xi, theta = mol_theta("robin", FO_GRID, biot)
    t = np.array(FO_GRID) * R_C**2 / A_C
    exact = an.robin_sphere(xi, t, radius=R_C, diffusivity=A_C, biot=biot, T0=T0_C, T_env=TENV_C)
    numeric = TENV_C + (T0_C - TENV_C) * theta
    err = np.max(np.abs(exact - numeric))
    assert err < 1e-3, err  # 1e-3 K on a 500 K span (observed ~1e-6 K)


def test_dirichlet_matches_numerical():
    xi, theta = mol_theta("dirichlet", FO_GRID)
    t = np.array(FO_GRID) * R_C**2 / A_C
    exact = an.dirichlet_sphere(xi, t, radius=R_C, diffusivity=A_C, T0=T0_C, T_surface=TENV_C)
    numeric = TENV_C + (T0_C - TENV_C) * theta
    err = np.max(np.abs(exact - numeric))
    assert err < 1e-3, err


def test_flux_matches_numerical():
    q = 0.5  # W into a 5 mm sphere
    scale = q / (4 * np.pi * R_C**2) * R_C / LAM_C  # F R / lambda [K]
    xi, theta = mol_theta("flux", FO_GRID)
    t = np.array(FO_GRID) * R_C**2 / A_C
    exact = an.flux_sphere(xi, t, radius=R_C, conductivity=LAM_C, diffusivity=A_C, Q=q, T0=T0_C)
    numeric = T0_C + scale * theta
    err = np.max(np.abs(exact - numeric))
    assert err < 1e-6 * scale * 3 * FO_GRID[-1] + 1e-9, err


def test_cooled_sphere_values_match_numerical():
    xi, theta = mol_theta("robin", tuple(A_C * T_C / R_C**2), BI_C)
    numeric = TENV_C + (T0_C - TENV_C) * theta[:, [0, 100, 200]]
    exact = an.robin_sphere(
        [0.0, 0.5, 1.0], T_C, radius=R_C, diffusivity=A_C, biot=BI_C, T0=T0_C, T_env=TENV_C
    )
    print("\ncooled sphere (xi = 0, 0.5, 1):")
    for ti, row_e, row_n in zip(T_C, exact, numeric, strict=True):
        print(f"  t = {ti:4.1f} s  series {row_e}  numeric {row_n}")
    np.testing.assert_allclose(exact, numeric, rtol=0, atol=1e-3)
    expected = np.array(
        [
            [697.8132009, 675.9148309, 614.0530174],
            [531.2600908, 518.3900502, 482.3416639],
            [434.3072665, 426.8327962, 405.8972152],
            [393.4900277, 388.2871191, 373.7140576],
        ]
    )
    np.testing.assert_allclose(exact, expected, rtol=0, atol=1e-6)


def test_three_phase_case():
    """Repository case; the original code reported 703.578, 699.943, 689.194 K."""
    exact = an.robin_sphere(
        [0.0, 0.5, 1.0], 1.0, radius=R_3, diffusivity=A_3, biot=BI_3, T0=T0_3, T_env=TENV_3
    )
    xi, theta = mol_theta("robin", (A_3 * 1.0 / R_3**2,), BI_3)
    numeric = TENV_3 + (T0_3 - TENV_3) * theta[0, [0, 100, 200]]
    print(f"\n3-phase case at t = 1 s: series {exact}, numeric {numeric}")
    np.testing.assert_allclose(exact, numeric, rtol=0, atol=1e-3)
    np.testing.assert_allclose(exact, [703.578, 699.943, 689.194], rtol=0, atol=1e-3)
    mean = an.robin_sphere_mean(1.0, radius=R_3, diffusivity=A_3, biot=BI_3, T0=T0_3, T_env=TENV_3)
    assert mean == pytest.approx(694.9122187, abs=1e-6)


# ---------------------------------------------------------------------------
# Mean temperatures, energy balances and limits
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("biot", [0.01, 0.5, 1.0, 5.0])
def test_robin_mean_equals_volume_integral(biot):
    t = np.array([0.005, 0.05, 0.2, 1.0]) * R_C**2 / A_C
    kw = dict(radius=R_C, diffusivity=A_C, biot=biot, T0=T0_C, T_env=TENV_C)
    quad = volume_mean(an.robin_sphere(GL_X, t, **kw))
    np.testing.assert_allclose(an.robin_sphere_mean(t, **kw), quad, rtol=0, atol=1e-9)


def test_robin_mean_energy_balance():
    """rho c V dTbar/dt = -h A (T_s - T_env)  <=>  dthetabar/dFo = -3 Bi theta_s."""
    kw = dict(radius=R_C, diffusivity=A_C, biot=BI_C, T0=T0_C, T_env=TENV_C)
    t = np.array([1.0, 3.0, 7.0])
    dt = 1e-4
    dmean = (an.robin_sphere_mean(t + dt, **kw) - an.robin_sphere_mean(t - dt, **kw)) / (2 * dt)
    t_s = an.robin_sphere([1.0], t, **kw)[:, 0]
    flux = -H_C * 4 * np.pi * R_C**2 * (t_s - TENV_C)
    np.testing.assert_allclose(RHO_C * CP_C * 4 / 3 * np.pi * R_C**3 * dmean, flux, rtol=1e-7)


def test_dirichlet_mean_equals_volume_integral():
    t = np.array([0.005, 0.05, 0.2, 1.0]) * R_C**2 / A_C
    kw = dict(radius=R_C, diffusivity=A_C, T0=T0_C, T_surface=TENV_C)
    quad = volume_mean(an.dirichlet_sphere(GL_X, t, **kw))
    np.testing.assert_allclose(an.dirichlet_sphere_mean(t, **kw), quad, rtol=0, atol=1e-9)


@pytest.mark.parametrize("biot", [1e-4, 1e-3, 1e-2])
def test_robin_lumped_limit(biot):
    fo = np.array([0.1, 1.0, 10.0, 100.0])
    mean = an.robin_sphere_mean(fo, radius=1.0, diffusivity=1.0, biot=biot, T0=1.0, T_env=0.0)
    lumped = np.exp(-3 * biot * fo)
    # relative deviation is O(Bi) (beta_1^2 = 3 Bi (1 - Bi/5 + ...)): shrinks with Bi
    np.testing.assert_allclose(mean, lumped, rtol=biot * (1 + 3 * biot * fo.max()) * 0.5)
    # and the profile becomes uniform, spread ~ Bi/2
    prof = an.robin_sphere(
        [0.0, 1.0], fo, radius=1.0, diffusivity=1.0, biot=biot, T0=1.0, T_env=0.0
    )
    assert np.all(np.abs(prof[:, 0] - prof[:, 1]) <= 0.51 * biot * prof[:, 0])


def test_flux_mean_and_large_time_parabola():
    q = 0.5
    kf = dict(radius=R_C, conductivity=LAM_C, diffusivity=A_C, Q=q, T0=T0_C)
    t = np.array([0.001, 0.01, 0.1, 0.5, 2.0]) * R_C**2 / A_C
    # volume mean of the profile is exactly Q t / (rho c V)
    quad = volume_mean(an.flux_sphere(GL_X, t, **kf))
    expected = T0_C + q * t / (RHO_C * CP_C * 4 / 3 * np.pi * R_C**3)
    np.testing.assert_allclose(quad, expected, rtol=0, atol=1e-9)
    np.testing.assert_allclose(an.flux_sphere_mean(t, **kf), expected, rtol=1e-14)
    # surface heat flux lambda dT/dr = F for all t > 0 (one-sided FD at xi = 1)
    h = 1e-5
    xs = 1.0 - h * np.arange(3)
    prof = an.flux_sphere(xs, t[1:], n_terms=2000, **kf)
    grad = (3 * prof[:, 0] - 4 * prof[:, 1] + prof[:, 2]) / (2 * h * R_C)
    np.testing.assert_allclose(LAM_C * grad, q / (4 * np.pi * R_C**2), rtol=1e-5)
    # large time: parabolic profile T - T0 = F R / lambda (3 Fo + xi^2/2 - 3/10)
    xi = np.linspace(0, 1, 11)
    fo = 2.0
    scale = q / (4 * np.pi * R_C**2) * R_C / LAM_C
    prof = an.flux_sphere(xi, fo * R_C**2 / A_C, **kf)
    np.testing.assert_allclose(prof, T0_C + scale * (3 * fo + xi**2 / 2 - 0.3), rtol=0, atol=1e-10)


def test_linearity_and_symmetry():
    """Heating and cooling are mirror images; the solution is affine in (T0, T_env)."""
    xi = np.linspace(0, 1, 5)
    kw = dict(radius=R_C, diffusivity=A_C, biot=BI_C)
    cool = an.robin_sphere(xi, T_C, T0=800.0, T_env=300.0, **kw)
    heat = an.robin_sphere(xi, T_C, T0=300.0, T_env=800.0, **kw)
    np.testing.assert_allclose(cool + heat, 1100.0, rtol=1e-14)
