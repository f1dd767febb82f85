"""Verification of the heat model against analytical solutions (issue: foundation).

Errors are stated against the scheme's bound: the vertex-centred finite volumes are
second order in space, and the exact propagator is exact in time, so node errors
scale like (M - 1)^-2.
"""

import numpy as np
import pytest

from tests.support.analytic import dirichlet_sphere, flux_sphere, robin_sphere, robin_sphere_mean
from tests.support.constants import STEFAN_BOLTZMANN
from tests.support.scenes import COOLED, make_system

TIMES = (2.0, 5.0, 8.0, 10.0)


def run_cooled(nodes, integrator, dt=1e-3, times=TIMES, **kw):
    """Cooled sphere; return {t: profile} at the requested times."""
    c = COOLED
    system = make_system(
        nodes,
        radius=c["radius"],
        T0=c["T0"],
        integrator=integrator,
        rho=c["rho"],
        c=c["c"],
        lam=c["lam"],
        **kw,
    )
    ids = np.arange(1)
    bc = {"T_fluid": np.array([c["T_env"]]), "h_fluid": np.array([c["h"]])}
    out, step = {}, 0
    for target in times:
        while step < round(target / dt):
            system.advance(ids, dt, bc)
            step += 1
        out[target] = system.store.T[0].copy()
    return system, out


def crank(xi, t):
    c = COOLED
    return robin_sphere(
        xi,
        t,
        radius=c["radius"],
        diffusivity=c["lam"] / (c["rho"] * c["c"]),
        biot=c["h"] * c["radius"] / c["lam"],
        T0=c["T0"],
        T_env=c["T_env"],
    )


@pytest.mark.slow
def test_cooled_sphere_second_order_exact_propagator():
    errors = {}
    for nodes in (20, 40):
        system, profiles = run_cooled(nodes, "exact")
        xi = system.scene.grid.xi
        errors[nodes] = max(np.abs(profiles[t] - crank(xi, t)).max() for t in TIMES)
    order = np.log(errors[20] / errors[40]) / np.log(39 / 19)
    # second-order bound: C / (M-1)^2 with C = 20 K (measured 0.053 K at M = 20 -> C = 19 K)
    assert errors[20] < 20.0 / 19**2
    assert errors[40] < 20.0 / 39**2
    assert order >= 1.8, f"observed order {order:.2f}, errors {errors}"


def test_cooled_sphere_table1_values_at_M20():
    """Paper Table 1 profiles at t = 2, 5, 8, 10 s (exact propagator, M = 20)."""
    system, profiles = run_cooled(20, "exact", dt=1e-2)
    xi = system.scene.grid.xi
    for t in TIMES:
        err = np.abs(profiles[t] - crank(xi, t))
        assert err.max() < 0.06, (t, err.max())  # 2.3e-4 of the 500 K span
    # the mean follows the exact mean series to the same order
    mean = system.outputs([0], ["T_mean"])["T_mean"][0]
    c = COOLED
    exact_mean = robin_sphere_mean(
        10.0,
        radius=c["radius"],
        T0=c["T0"],
        T_env=c["T_env"],
        diffusivity=c["lam"] / (c["rho"] * c["c"]),
        biot=0.5,
    )
    assert abs(mean - exact_mean) < 0.03


def test_exact_propagator_is_exact_in_time():
    """Splitting one interval into many coupling steps changes nothing (constant data)."""
    _, one = run_cooled(20, "exact", dt=2.0, times=(2.0,))
    _, many = run_cooled(20, "exact", dt=1e-3, times=(2.0,))
    np.testing.assert_allclose(one[2.0], many[2.0], rtol=0, atol=1e-9)


def test_cvode_agrees_with_exact_within_tolerance():
    """Both integrate the same semi-discrete system: they differ by CVODE's local error only."""
    _, ex = run_cooled(20, "exact", dt=1e-2, times=(0.5,))
    diff = {}
    for rtol in (1e-6, 1e-9):
        _, cv = run_cooled(20, "cvode", dt=1e-2, times=(0.5,), rtol=rtol, atol=rtol)
        diff[rtol] = np.abs(ex[0.5] - cv[0.5]).max()
        # 50 coupling steps, each within ~2 rtol |T|
        assert diff[rtol] < 2 * 50 * rtol * 800.0, (rtol, diff[rtol])
    # tighter is better (measured 22x: with constant data CVODE continues from its
    # history after the first step and is far inside the looser tolerance already)
    assert diff[1e-9] < diff[1e-6] / 10


def test_constant_surface_temperature():
    """Dirichlet surface (Crank 6.18) at second order."""
    errors = {}
    for nodes in (20, 40):
        system = make_system(nodes, T0=800.0, kind="dirichlet", integrator="exact", T_wall=300.0)
        for _ in range(100):
            system.advance([0], 0.05)
        ref = dirichlet_sphere(
            system.scene.grid.xi, 5.0, radius=5e-3, diffusivity=1 / 3e5, T0=800.0, T_surface=300.0
        )
        errors[nodes] = np.abs(system.store.T[0] - ref).max()
    order = np.log(errors[20] / errors[40]) / np.log(39 / 19)
    assert errors[20] < 20.0 / 19**2
    assert order >= 1.8, (order, errors)


@pytest.mark.parametrize("integrator", ["exact", "cvode"])
def test_constant_imposed_flux_mean_is_exact(integrator):
    """A conservative scheme gives the mean temperature T0 + Q t / (rho c V) to round-off."""
    Q = 2.5  # W into the particle
    system = make_system(
        20,
        n=3,
        radius=np.array([1e-3, 5e-3, 2e-2]),
        T0=300.0,
        integrator=integrator,
        rtol=1e-9,
        atol=1e-9,
    )
    for _ in range(200):
        system.advance(np.arange(3), 0.01, {"Q_imposed": Q})
    R = np.array([1e-3, 5e-3, 2e-2])
    expected = 300.0 + Q * 2.0 / (1000.0 * 300.0 * 4 / 3 * np.pi * R**3)
    mean = system.outputs(np.arange(3), ["T_mean"])["T_mean"]
    np.testing.assert_allclose(mean, expected, rtol=1e-12 if integrator == "exact" else 1e-10)
    # and the profile follows Carslaw & Jaeger at second order: error <= C (F R / lambda) / (M-1)^2
    # (measured C = 0.17)
    prof = flux_sphere(
        system.scene.grid.xi, 2.0, radius=5e-3, conductivity=1.0, diffusivity=1 / 3e5, Q=Q, T0=300.0
    )
    scale = Q / (4 * np.pi * 5e-3**2) * 5e-3 / 1.0
    assert np.abs(system.store.T[1] - prof).max() < 0.25 * scale / 19**2


def test_steady_source_profile_is_reproduced_to_round_off():
    """Uniform source q with convection: T = T_f + qR/(3h) + q(R^2 - r^2)/(6 lambda).

    The quadratic steady profile satisfies the finite-volume equations exactly, so
    one long exact step lands on it to round-off.
    """
    q, h, R, lam, Tf = 2e6, 80.0, 4e-3, 1.3, 350.0
    system = make_system(12, radius=R, T0=400.0, lam=lam, integrator="exact")
    system.advance([0], 1e5, {"q_source": q, "h_fluid": h, "T_fluid": Tf})
    r = system.scene.grid.xi * R
    exact = Tf + q * R / (3 * h) + q * (R**2 - r**2) / (6 * lam)
    np.testing.assert_allclose(system.store.T[0], exact, rtol=1e-12)
    Q = system.outputs([0], ["Q_surface"])["Q_surface"][0]
    # at steady state the surface loses what the source makes (mean over a huge step: ~exact)
    assert Q == pytest.approx(-q * 4 / 3 * np.pi * R**3, rel=1e-3)


def test_three_phase_repository_case():
    """The original's 3-phase case: t = 1 s values 703.578 / 699.943 / 689.194 K."""
    from parscale.server.case import Case, example_path

    case = Case.from_file(example_path("three_phase"))
    m = case.scene.material
    assert (m.conductivity, m.density, m.heat_capacity) == pytest.approx((5.1, 801.1, 241.1))
    reference = np.array([703.578, 699.943, 689.194])  # original, N = 25 (exact: .57817, .94311,
    exact = np.array([703.57817, 699.94311, 689.19441])  # .19441 K from the Crank series)
    errs = {}
    for nodes in (25, 49):
        system = make_system(
            nodes,
            radius=5e-3,
            T0=800.0,
            rho=m.density,
            c=m.heat_capacity,
            lam=m.conductivity,
            integrator="exact",
        )
        for _ in range(10):
            system.advance([0], 0.1, {"T_fluid": 400.0, "h_fluid": 100.0})
        T = system.store.T[0]
        got = np.array([T[0], T[(nodes - 1) // 2], T[-1]])
        errs[nodes] = np.abs(got - exact).max()
        if nodes == 25:
            assert np.abs(got - reference).max() < 0.01
    assert errs[49] < errs[25] / 3.5  # second order: (48/24)^2 = 4


@pytest.mark.parametrize("integrator, tol", [("cvode", 1e-9), ("ros2", 1e-6)])
def test_radiation_lumped_limit(integrator, tol):
    """Radiation only, tiny Biot number: the mean follows the lumped T^4 law.

    dT/dt = -k (T^4 - Tr^4) with k = 3 eps sigma / (rho c R); its exact inverse is
    t(T) = [ln((T+Tr)/(T-Tr)) + 2 atan(T/Tr)] / (4 k Tr^3) + const.
    """
    R, rho, c, eps, Tr, T0 = 1e-3, 2000.0, 500.0, 0.8, 300.0, 1000.0
    system = make_system(
        10,
        radius=R,
        T0=T0,
        rho=rho,
        c=c,
        lam=200.0,
        emissivity=eps,
        integrator=integrator,
        rtol=tol,
        atol=tol,
    )
    for _ in range(100):
        report = system.advance([0], 0.1, {"T_radiation": Tr}).report
    assert report.method == integrator
    k = 3 * eps * STEFAN_BOLTZMANN / (rho * c * R)

    def t_of(T):
        return (np.log((T + Tr) / (T - Tr)) + 2 * np.arctan(T / Tr)) / (4 * k * Tr**3)

    T_mean = system.outputs([0], ["T_mean"])["T_mean"][0]
    # measured -7.2e-5 (cvode) and -7.6e-5 (ros2) relative in time
    assert t_of(T_mean) - t_of(T0) == pytest.approx(10.0, rel=2e-4)
