"""Verification of the porous-particle reference solutions in ``tests/reference_porous.py``.

* The closed-form effectiveness factor / steady profile are checked against an independent
  ``scipy.integrate.solve_bvp`` solution of the singular BVP (to ~1e-9).
* The transient cell-centred FV + BDF solver is checked against the closed form at steady
  state, against solve_bvp for a second-order reaction, for exact discrete conservation of
  A and energy, for spatial convergence (two resolutions; numbers quoted below) on Wen's
  isothermal case and on the exothermic ignition case, and against Wen's table.

Only numpy/scipy are used here; nothing from ``parscale`` is imported.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import simpson, solve_bvp

from tests.support import reference_porous as rp

GL_X, GL_W = np.polynomial.legendre.leggauss(80)
GL_X, GL_W = 0.5 * (GL_X + 1.0), 0.5 * GL_W  # Gauss-Legendre on [0, 1]


def richardson(coarse, fine):
    """Second-order Richardson extrapolation from n and 2n cells."""
    return (4.0 * np.asarray(fine) - np.asarray(coarse)) / 3.0


def d_eff(p):
    return p["eps"] * p["D"] / p["tau"]


# ---------------------------------------------------------------------------
# Effectiveness factor: closed form vs solve_bvp
# ---------------------------------------------------------------------------


def bvp_steady(phi, sh, rate=lambda u: u):
    """u'' + 2u'/xi = phi^2 rate(u), u'(0) = 0, u'(1) = Sh (1 - u(1)); m = 3 int xi^2 rate.

    Written as y' = S y / xi + f for solve_bvp's singular-term support.
    """
    S = np.diag([0.0, -2.0, 0.0])

    def f(x, y):
        return np.vstack([y[1], phi**2 * rate(y[0]), 3.0 * x**2 * rate(y[0])])

    def bc(ya, yb):
        surf = yb[0] - 1.0 if math.isinf(sh) else yb[1] - sh * (1.0 - yb[0])
        return np.array([ya[1], ya[2], surf])

    x = np.linspace(0.0, 1.0, 201)
    y = np.vstack([np.ones_like(x), np.zeros_like(x), np.zeros_like(x)])
    sol = solve_bvp(f, bc, x, y, S=S, tol=1e-10, bc_tol=1e-12, max_nodes=200_000)
    assert sol.success, sol.message
    return sol


@pytest.mark.parametrize("sh", [5.0, 50.0, math.inf])
@pytest.mark.parametrize("phi", [0.1, 1.0, 3.0, 10.0])
def test_effectiveness_factor_matches_bvp(phi, sh):
    sol = bvp_steady(phi, sh)
    eta_num = sol.sol(1.0)[2]
    assert rp.effectiveness_factor(phi, sh) == pytest.approx(eta_num, rel=1e-8, abs=0)
    xi = np.linspace(0.0, 1.0, 41)
    np.testing.assert_allclose(
        rp.steady_profile(xi, phi, sh), sol.sol(xi)[0], rtol=1e-8, atol=1e-10
    )
    # closed-form profile is consistent with the closed-form eta (volume mean)
    mean = rp.steady_profile(GL_X, phi, sh) @ (3.0 * GL_X**2 * GL_W)
    assert mean == pytest.approx(rp.effectiveness_factor(phi, sh), rel=1e-12)


def test_effectiveness_factor_limits_and_broadcasting():
    assert rp.effectiveness_factor(0.0) == 1.0
    phi = np.array([1e-4, 0.0499999, 0.0500001, 1e3])
    eta = rp.effectiveness_factor(phi)
    # no-film limits: 1 - phi^2/15 for small phi, 3/phi (1 - 1/phi) for large phi
    assert eta[0] == pytest.approx(1.0 - 1e-8 / 15.0, rel=1e-15)
    assert eta[1] == pytest.approx(eta[2], rel=1e-6)  # series / closed-form switch
    assert eta[3] == pytest.approx(3e-3 * (1.0 - 1e-3), rel=1e-12)
    # film in series: 1/eta = 1/eta0 + phi^2/(3 Sh); Sh -> 0 gives 3 Sh / phi^2
    grid = rp.effectiveness_factor(np.array([[1.0], [3.0]]), np.array([5.0, math.inf]))
    assert grid.shape == (2, 2)
    assert 1.0 / grid[1, 0] == pytest.approx(1.0 / grid[1, 1] + 9.0 / 15.0, rel=1e-14)
    assert rp.effectiveness_factor(3.0, 1e-9) == pytest.approx(3e-9 / 9.0, rel=1e-8)
    # large phi: profile is overflow-free and satisfies the film condition
    u = rp.steady_profile(np.array([0.0, 0.999, 1.0]), 2000.0, 10.0)
    assert np.all(np.isfinite(u)) and u[0] == 0.0
    assert u[2] == pytest.approx(10.0 / (2000.0 / np.tanh(2000.0) - 1.0 + 10.0), rel=1e-12)


# ---------------------------------------------------------------------------
# Transient solver: steady states and conservation
# ---------------------------------------------------------------------------

#: Isothermal first-order test particle: phi = 1.5811, Sh = 50 (Wen's numbers, no depletion).
STEADY = dict(rp.WEN_CASE, cS0=1e9, c_minimum=0.0)


def test_transient_reaches_closed_form_steady_state():
    p = STEADY
    phi = p["R"] * math.sqrt(-p["nu_A"] * p["A"] / d_eff(p))
    sh = p["k_m"] * p["R"] / d_eff(p)
    eta = rp.effectiveness_factor(phi, sh)
    vol = 4.0 / 3.0 * math.pi * p["R"] ** 3
    runs = [rp.solve_reactive_sphere(p, [0.05], nodes=n) for n in (100, 200)]
    c_mean = [r["c_mean"][0] / p["c_fluid"] for r in runs]
    flow = [r["molar_flow"][0] / (vol * -p["nu_A"] * p["A"] * p["c_fluid"]) for r in runs]
    # observed: c_mean/c_f - eta = -2.27e-5 (100 cells), -5.68e-6 (200 cells), Richardson
    # -2.6e-10 (and -1.6e-11 from 200/400 cells); the molar flow gives the same numbers
    assert abs(c_mean[1] - eta) < 6e-6
    assert abs(richardson(*c_mean) - eta) < 1e-9
    assert abs(richardson(*flow) - eta) < 1e-9


def test_transient_second_order_reaction_matches_bvp():
    p = dict(STEADY, nA=2.0, A=2000.0 / STEADY["c_fluid"])  # k c_f = 2000 1/s
    phi = p["R"] * math.sqrt(-p["nu_A"] * p["A"] * p["c_fluid"] / d_eff(p))
    sh = p["k_m"] * p["R"] / d_eff(p)
    eta = bvp_steady(phi, sh, rate=lambda u: u * u).sol(1.0)[2]  # mean rate / rate(c_f)
    vol = 4.0 / 3.0 * math.pi * p["R"] ** 3
    scale = vol * -p["nu_A"] * p["A"] * p["c_fluid"] ** 2
    flows = [
        rp.solve_reactive_sphere(p, [0.05], nodes=n)["molar_flow"][0] / scale for n in (100, 200)
    ]
    assert abs(flows[1] - eta) < 1e-5  # observed 3e-6
    assert abs(richardson(*flows) - eta) < 1e-8


def test_transient_conserves_species_and_energy():
    # Flows integrated (Simpson) from 0.1 s, past the initial filling spike, to 0.6/1.3 s;
    # observed relative residuals: A 4.2e-8 / 6.6e-10, energy 2.9e-11 / 1.6e-11.
    p = rp.IGNITION_CASE
    t = np.linspace(0.1, 1.3, 2401)
    out = rp.solve_reactive_sphere(p, t, nodes=100, rtol=1e-10)
    vol = 4.0 / 3.0 * math.pi * p["R"] ** 3
    extent = vol * p["cS0"] * out["X"] / -p["nu_S"]  # kmol of reaction
    stored = vol * p["eps"] * out["c_mean"] - p["nu_A"] * extent
    sensible = p["rho_cp"] * vol * out["T_mean"] + p["dH"] * extent
    for i in (1000, 2400):
        taken_up = simpson(out["molar_flow"][: i + 1], x=t[: i + 1])
        assert taken_up == pytest.approx(stored[i] - stored[0], rel=1e-7)
        heat_in = simpson(out["heat_flow"][: i + 1], x=t[: i + 1])
        assert heat_in == pytest.approx(sensible[i] - sensible[0], rel=1e-7)


# ---------------------------------------------------------------------------
# Wen's isothermal case
# ---------------------------------------------------------------------------

WEN_T, WEN_X = rp.WEN_TABLE


def wen_slope():
    """Pseudo-steady dX/dt before depletion: eta k c_f |nu_S| / cS0 = 0.25644441 1/s."""
    p = rp.WEN_CASE
    phi = p["R"] * math.sqrt(-p["nu_A"] * p["A"] / d_eff(p))
    sh = p["k_m"] * p["R"] / d_eff(p)
    return rp.effectiveness_factor(phi, sh) * p["A"] * p["c_fluid"] * -p["nu_S"] / p["cS0"]


def test_wen_pseudo_steady_phase_converged():
    # Before the surface solid is depleted (t < ~3.3 s); 0.4 s + 0.5 s of CPU.
    t = WEN_T[:6]
    x200, x400 = (rp.solve_reactive_sphere(rp.WEN_CASE, t, nodes=n)["X"] for n in (200, 400))
    # observed |X400 - X200| <= 3.9e-6 (at 3 s); Richardson-extrapolated X minus Wen's
    # table: -4.6e-5 (0.5 s), -4.3e-5, -4.1e-5, -3.9e-5, -1.7e-5, -1.5e-5 (3 s)
    assert np.max(np.abs(x400 - x200)) < 5e-6
    x = richardson(x200, x400)
    assert np.max(np.abs(x - WEN_X[:6])) < 6e-5
    # slope = analytic pseudo-steady rate (observed relative difference 2e-11); the offset,
    # -1.78e-5, is the 6.9e-5 s gas-filling lag of the transient start
    slope = (x[5] - x[1]) / (t[5] - t[1])
    assert slope == pytest.approx(wen_slope(), rel=1e-9)
    assert -3e-5 < x[1] - wen_slope() * t[1] < 0.0


def test_wen_full_table_coarse():
    # 40 cells over the whole table (incl. depletion): max |X - Wen| = 1.43e-4 (observed).
    x = rp.solve_reactive_sphere(rp.WEN_CASE, WEN_T, nodes=40)["X"]
    assert np.max(np.abs(x - WEN_X)) < 2e-4


@pytest.mark.slow
def test_wen_full_table_converged():
    # ~50 s.  Depletion front: every cell crossing c_minimum restarts the BDF steps.
    x200, x400 = (rp.solve_reactive_sphere(rp.WEN_CASE, WEN_T, nodes=n)["X"] for n in (200, 400))
    # observed: |X400 - X200| <= 3.9e-6; X400 - Wen = -4.6e-5, -4.4e-5, -4.2e-5, -4.0e-5,
    # -1.8e-5, -1.6e-5, -1.8e-5, -1.1e-5, -4.4e-6 (0.5 ... 4.5 s).  X400 = 0.12820417,
    # 0.25642616, 0.38464816, 0.51287015, 0.64109214, 0.76931413, 0.89480184, 0.96978869,
    # 0.99761563.
    assert np.max(np.abs(x400 - x200)) < 5e-6
    assert np.max(np.abs(x400 - WEN_X)) < 6e-5


# ---------------------------------------------------------------------------
# Exothermic ignition case
# ---------------------------------------------------------------------------

IGN_T = np.linspace(0.125, 1.375, 11)


def test_ignition_case_transient_converged():
    a, b = (
        rp.solve_reactive_sphere(rp.IGNITION_CASE, IGN_T, nodes=n, rtol=1e-10) for n in (400, 800)
    )
    # observed max |800 cells - 400 cells| over 0.125 ... 1.375 s (all at 1.375 s except
    # c_mean): T_centre 9.1e-4 K, T_surface 4.5e-2 K (of 436.8 K), T_mean 1.7e-2 K,
    # X 1.8e-5 (of 0.0328), c_mean 1.1e-7 kmol/m^3, heat_flow 2.8e-5 W (of 0.291 W),
    # molar_flow 6.6e-12 kmol/s (of 5.18e-9); second order, so the 800-cell error is ~1/3 of
    # these.  Limits: ~1.5x the observed differences.
    limits = dict(
        T_centre=1.5e-3,
        T_surface=0.07,
        T_mean=0.03,
        X=3e-5,
        c_mean=2e-7,
        heat_flow=4.5e-5,
        molar_flow=1e-11,
    )
    for key, lim in limits.items():
        assert np.max(np.abs(a[key] - b[key])) < lim, key
    assert np.all(np.diff(b["T_centre"]) > 0) and b["T_surface"][-1] > 430.0


def test_ignition_time_converged():
    t400, t800 = (
        rp.ignition_time(rp.IGNITION_CASE, rp.IGNITION_THRESHOLD, nodes=n) for n in (400, 800)
    )
    # observed: 1.3795379712 (400), 1.3795284174 (800), 1.3795260276 (1600) s; second
    # order (ratio 4.0), Richardson 400/800 and 800/1600 agree to 2e-9 s
    assert abs(t400 - t800) < 1.5e-5
    assert richardson(t400, t800) == pytest.approx(rp.IGNITION_TIME, abs=1e-6)
    with pytest.raises(ValueError):
        rp.ignition_time(rp.IGNITION_CASE, rp.IGNITION_THRESHOLD, t_end=1.0, nodes=50)


@pytest.mark.slow
def test_ignition_time_fine():
    t800, t1600 = (
        rp.ignition_time(rp.IGNITION_CASE, rp.IGNITION_THRESHOLD, nodes=n) for n in (800, 1600)
    )
    assert abs(t1600 - rp.IGNITION_TIME) < 2e-6
    assert richardson(t800, t1600) == pytest.approx(rp.IGNITION_TIME, abs=1e-7)
