"""Method of manufactured solutions for heat conduction with lambda(T) and c_p(T).

Manufactured solution on a sphere of radius R, with xi = r / R::

    T(r, t) = T0 + dT w(t) cos(k xi),        w(t) = sin(pi t / (2 t_end))

It is even in r (so smooth at the centre, dT/dr = 0 at r = 0); the profile starts
uniform at T0 = 600 K and ends, after one diffusion time t_end = R^2 rho c_p(T0) /
lambda(T0), between 360 K (surface) and 900 K (centre). The properties are quadratic
laws read through the scene (``{ polynomial = [...] }``), lambda from 1.6 to 4.7 W/(m K)
and c_p from 714 to 1282 J/(kg K) over that range.

The source that makes T an exact solution of
``rho c_p(T) dT/dt = (1/r^2) d/dr(r^2 lambda(T) dT/dr) + S`` follows by the product
rule, ``(1/r^2) d/dr(r^2 lambda T_r) = lambda(T) (T_rr + 2 T_r / r) + lambda'(T) T_r^2``::

    T_t              = dT w'(t) cos(k xi)
    T_r              = -dT w k sin(k xi) / R
    T_rr + 2 T_r / r = -dT w k^2 [cos(k xi) + 2 sin(k xi) / (k xi)] / R^2
    S = rho c_p(T) T_t + lambda(T) dT w k^2 [cos(k xi) + 2 sin(k xi)/(k xi)] / R^2
        - lambda'(T) (dT w k / R)^2 sin^2(k xi)

(``sin(k xi)/(k xi)`` is ``np.sinc(k xi / pi)``, 1 at the centre). A self-check
compares S with finite differences of T alone, and the exact integral energy balance.

The model has only a uniform source per particle, so the tests integrate its
semi-discrete system themselves: the state CVODE integrates (node enthalpy densities
rho H(T_i), :meth:`HeatConduction.cvode_rhs`) plus, per node, the average of S over
the node's control volume (the shell between its faces), by 4-point Gauss-Legendre
quadrature in r of ``S 4 pi r^2`` (error O(dxi^8), far below the scheme's O(dxi^2)).
Two surfaces whose data match T exactly:

* ``flux``: convection with h = 2000 W/(m^2 K) and
  ``T_fluid(t) = T_s + lambda(T_s) T_r(R, t) / h``;
* ``dirichlet``: ``T_wall(t) = T(R, t)``; the held surface node is not integrated.
"""

from functools import cache

import numpy as np
import pytest
from parscale.server.models.heat import HeatConduction
from parscale.server.scene import Scene
from scipy.integrate import solve_ivp

R, RHO = 5e-3, 1000.0  # m, kg/m^3
LAMBDA = (0.5, 2e-3, 3e-6)  # lambda(T) = sum c_j T^j, W/(m K)
CP = (400.0, 0.8, 2e-4)  # c_p(T), J/(kg K)
T0, DT, K = 600.0, 300.0, 2.5  # K, K, 1
H_FLUID = 2000.0  # W/(m^2 K)
#: diffusion time R^2 / alpha(T0), s (8.6 s)
T_END = R**2 * RHO * np.polyval(CP[::-1], T0) / np.polyval(LAMBDA[::-1], T0)
LADDER = (10, 20, 40, 80)
#: the temperature range of the manufactured solution, K (for relative errors)
RANGE = DT * (1.0 - np.cos(K))
RTOL = 1e-10  # solve_ivp; its time error is ~4e-8 K here


def build_scene(nodes: int, kind: str) -> Scene:
    boundary = (
        {"kind": "dirichlet", "T_wall": T0}
        if kind == "dirichlet"
        else {"kind": "flux", "T_fluid": T0, "h_fluid": H_FLUID}
    )
    return Scene.from_dict(
        {
            "grid": {"nodes": nodes, "scheme": "fv"},
            "material": {
                "density": RHO,
                "heat_capacity": {"polynomial": list(CP)},
                "conductivity": {"polynomial": list(LAMBDA)},
            },
            "boundary": boundary,
            "solver": {"integrator": "cvode"},
        }
    )


_DLAMBDA = np.polynomial.polynomial.polyder(LAMBDA)


# The property laws from their formula (the scene's polynomial coefficients), not from the
# code's law objects: a wrong law in the code then makes the source wrong for it.
def conductivity(T):
    """lambda(T) = sum_j LAMBDA[j] T^j, W/(m K)."""
    return np.polynomial.polynomial.polyval(T, LAMBDA)


def heat_capacity(T):
    """c_p(T) = sum_j CP[j] T^j, J/(kg K)."""
    return np.polynomial.polynomial.polyval(T, CP)


def enthalpy(T):
    """H(T) = int_0^T c_p, J/kg (the antiderivative of the polynomial)."""
    return np.polynomial.polynomial.polyval(T, np.polynomial.polynomial.polyint(CP))


def conductivity_slope(T):
    """lambda'(T), W/(m K^2)."""
    return np.polynomial.polynomial.polyval(T, _DLAMBDA)


# -- the manufactured solution ------------------------------------------------------
def w(t):
    return np.sin(0.5 * np.pi * t / T_END)


def dw(t):
    return 0.5 * np.pi / T_END * np.cos(0.5 * np.pi * t / T_END)


def exact(xi, t):
    """T(r = R xi, t), K."""
    return T0 + DT * w(t) * np.cos(K * xi)


def gradient(xi, t):
    """dT/dr, K/m."""
    return -DT * w(t) * K * np.sin(K * xi) / R


def source(xi, t):
    """The manufactured source S(r = R xi, t), W/m^3 (formula in the module docstring)."""
    T = exact(xi, t)
    laplacian = -DT * w(t) * K**2 * (np.cos(K * xi) + 2.0 * np.sinc(K * xi / np.pi)) / R**2
    return (
        RHO * heat_capacity(T) * DT * dw(t) * np.cos(K * xi)
        - conductivity(T) * laplacian
        - conductivity_slope(T) * gradient(xi, t) ** 2
    )


def surface_heat_flow(t):
    """Exact heat flow into the sphere, 4 pi R^2 lambda(T_s) T_r(R), W."""
    return 4.0 * np.pi * R**2 * conductivity(exact(1.0, t)) * gradient(1.0, t)


def fluid_temperature(t):
    """T_fluid with h (T_fluid - T_s) = lambda(T_s) T_r(R): convection carries the exact flux."""
    return exact(1.0, t) + conductivity(exact(1.0, t)) * gradient(1.0, t) / H_FLUID


def shell_quadrature(grid, points=4):
    """Gauss-Legendre nodes r (m) and weights (m^3, include 4 pi r^2) per control volume.

    Returns two arrays of shape (M, points); ``weights.sum(1)`` is the shell volume.
    """
    x, wq = np.polynomial.legendre.leggauss(points)
    edges = R * np.concatenate(([0.0], 0.5 * (grid.xi[:-1] + grid.xi[1:]), [1.0]))
    lo, hi = edges[:-1, None], edges[1:, None]
    r = 0.5 * (hi + lo) + 0.5 * (hi - lo) * x
    return r, 0.5 * (hi - lo) * wq * 4.0 * np.pi * r**2


def residual_by_differences(xi, t, e):
    """``rho c_p(T) T_t - (1/r^2) d/dr(r^2 lambda(T) T_r)`` (W/m^3) by central differences of
    :func:`exact` alone, nested for the conduction term; steps ``e`` in xi, ``e t_end`` in t."""

    def flux(x):  # r^2 lambda(T) dT/dr, with dT/dr by differences
        dTdr = (exact(x + e, t) - exact(x - e, t)) / (2 * e * R)
        return (R * x) ** 2 * conductivity(exact(x, t)) * dTdr

    conduction = (flux(xi + e) - flux(xi - e)) / (2 * e * R) / (R * xi) ** 2
    tau = e * T_END
    return (
        RHO * heat_capacity(exact(xi, t)) * (exact(xi, t + tau) - exact(xi, t - tau)) / (2 * tau)
        - conduction
    )


def test_source_against_finite_differences_of_the_exact_solution():
    """S from central differences of T alone (steps 1e-3 and 2e-3, Richardson-extrapolated
    to O(e^4); measured 1.8e-9 of max |S|) agrees with the formula to 1e-7 of max |S|; the
    formula is continuous at r = 0; and the exact integral balance
    d/dt int rho H(T) dV = Q_surface + int S dV holds to 1e-12.
    """
    xi = np.linspace(0.05, 1.0, 40)
    t = np.linspace(0.1, 0.95, 7)[:, None] * T_END
    by_differences = (
        4.0 * residual_by_differences(xi, t, 1e-3) - residual_by_differences(xi, t, 2e-3)
    ) / 3.0
    S = source(xi, t)
    scale = np.abs(S).max()
    assert np.abs(by_differences - S).max() <= 1e-7 * scale
    # the lambda'(T) T_r^2 term matters: dropping it would fail the check above
    assert np.abs(conductivity_slope(exact(xi, t)) * gradient(xi, t) ** 2).max() > 0.1 * scale
    assert source(0.0, t) == pytest.approx(source(1e-6, t), rel=1e-9)
    # integral form: stored energy rho H(T) over the sphere against the heat put in
    x, wx = np.polynomial.legendre.leggauss(40)
    r, wr = 0.5 * R * (x + 1.0), 0.5 * R * wx * 4.0 * np.pi * (0.5 * R * (x + 1.0)) ** 2
    tq, wt = 0.5 * T_END * (x + 1.0), 0.5 * T_END * wx
    stored = RHO * (enthalpy(exact(r / R, T_END)) - enthalpy(exact(r / R, 0.0))) @ wr
    supplied = (surface_heat_flow(tq) + source(r[None, :] / R, tq[:, None]) @ wr) @ wt
    assert supplied == pytest.approx(stored, rel=1e-12)


@cache
def solve(nodes: int, kind: str) -> dict:
    """Integrate the model's semi-discrete system plus the manufactured source to T_END.

    The state is [rho H(T_i) of the integrated nodes, E_in, E_source]: the node enthalpy
    densities (J/m^3) CVODE integrates, the heat that entered through the surface
    (``cvode_rhs``'s quadrature, J) and the manufactured source's heat (J).

    Returns the max node error (K) over four times and the energy balance terms (J).
    """
    scene = build_scene(nodes, kind)
    model = HeatConduction(scene.grid, scene.material, scene.boundary.kind)
    m = nodes - 1 if model.dirichlet else nodes  # integrated nodes
    radius = np.array([R])
    bc = (
        {"T_wall": np.array([T0]), "q_source": np.zeros(1)}
        if model.dirichlet
        else {
            "T_fluid": np.array([T0]),
            "h_fluid": np.array([H_FLUID]),
            "Q_contact": np.zeros(1),
            "Q_imposed": np.zeros(1),
            "T_radiation": np.array([T0]),
            "q_source": np.zeros(1),
        }
    )
    T_start = np.full((1, nodes), T0)
    batch = model.cvode_prepare(T_start, radius, bc)
    r_q, w_q = shell_quadrature(scene.grid)
    assert w_q.sum(axis=1) == pytest.approx(R**3 * scene.grid.volume, rel=1e-13)
    Y, out, out_quad = model.to_cvode(T_start), np.empty((1, nodes)), np.empty((1, 1))

    def f(t, y):
        Y[0, :m] = y[:m]
        if model.dirichlet:
            bc["T_wall"][0] = exact(1.0, t)
            Y[0, -1] = model.to_cvode(bc["T_wall"])[0]
        else:  # the batch holds a step's constant surface law: renew it for this t
            bc["T_fluid"][0] = fluid_temperature(t)
            batch.surface = model.surface_terms(radius, bc)
        model.cvode_rhs(Y, batch, out, out_quad)
        heat = (w_q * source(r_q / R, t)).sum(axis=1)  # W per control volume
        heat[m:] = 0.0  # the held node's own
        return np.concatenate(
            (out[0, :m] + heat[:m] * batch.inv_capacity[0, :m], [out_quad[0, 0], heat.sum()])
        )

    sparsity = np.zeros((m + 2, m + 2))
    i = np.arange(m)
    sparsity[i, i] = 1.0
    sparsity[i[1:], i[:-1]] = sparsity[i[:-1], i[1:]] = 1.0
    sparsity[m, m - 1] = 1.0  # Q_in sees the last integrated node
    times = T_END * np.array([0.25, 0.5, 0.75, 1.0])
    y0 = np.concatenate((Y[0, :m], [0.0, 0.0]))
    sol = solve_ivp(
        f,
        (0.0, T_END),
        y0,
        method="BDF",
        t_eval=times,
        rtol=RTOL,
        atol=np.concatenate((np.full(m, 1e-12 * y0[0]), [1e-12, 1e-12])),
        jac_sparsity=sparsity,
    )
    assert sol.success, sol.message
    error = 0.0
    for j, t in enumerate(times):
        Y[0, :m] = sol.y[:m, j]
        Y[0, m:] = model.to_cvode(exact(1.0, t))  # the held node (Dirichlet) only
        T = model.from_cvode(Y, np.full((1, nodes), T0))
        error = max(error, np.abs(T[0] - exact(scene.grid.xi, t)).max())
    jump = (
        model.surface_energy_jump(radius, np.array([T0]), T[:, -1])[0] if model.dirichlet else 0.0
    )
    return {
        "error": error,
        "dE": (model.energy(T, radius) - model.energy(T_start, radius))[0],
        "E_in": sol.y[m, -1],
        "E_source": sol.y[m + 1, -1],
        "jump": jump,
    }


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_second_order_with_temperature_dependent_properties(kind):
    """Max node error over t_end / 4, ..., t_end on M = 10, 20, 40, 80 (measured; largest
    at the centre at t_end, both surfaces alike):

    * flux: 0.987, 0.221, 0.0523, 0.0128 K (2.4e-5 of the 540 K range at M = 80);
      orders 2.16, 2.08, 2.04;
    * dirichlet: 0.989, 0.221, 0.0524, 0.0128 K; orders 2.16, 2.08, 2.04.

    The bound on the finest grid is 0.02 K (3.7e-5 of the range). solve_ivp's own
    error is 4e-8 K there (rtol 1e-10 against 1e-12), so the ladder sees space only.
    """
    errors = np.array([solve(m, kind)["error"] for m in LADDER])
    orders = np.log2(errors[:-1] / errors[1:])
    assert (orders >= 1.8).all(), (errors, orders)
    assert errors[-1] < 3.7e-5 * RANGE, errors  # 0.02 K


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_energy_balance_closes_with_the_manufactured_source(kind):
    """Change of the model's stored energy = integrated surface flow + source heat
    (+ the held surface node's own jump for Dirichlet) to 1e-10 of the heat moved
    (measured <= 5e-16 on every grid: energy is a linear invariant of the enthalpy state)."""
    for m in LADDER:
        s = solve(m, kind)
        supplied = s["E_in"] + s["E_source"] + s["jump"]
        scale = max(abs(s["E_in"]), abs(s["E_source"]), abs(s["dE"]))
        assert abs(s["dE"] - supplied) <= 1e-10 * scale, (m, s)
