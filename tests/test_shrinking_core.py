"""The reduced shrinking-core model: Levenspiel's relations, exact stepping, mole balance,
table reading, and agreement with the resolved porous model at large Thiele modulus."""

import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.config import Table
from parscale.server.models.shrinking_core import (
    ShrinkingCore,
    conversion_time,
    core_decrease,
    read_shrinking_core,
)
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from scipy.integrate import solve_ivp
from scipy.interpolate import PchipInterpolator

EPS = np.finfo(float).eps
#: Wen-like particle (the resolved model's verification case): R m, D_e m^2/s, k_m m/s,
#: c_Ag kmol/m^3, rho_B kmol/m^3, b (kmol S per kmol A).
R, DE, KM, CA, RHO, B = 5e-4, 1e-4, 10.0, 2.12e-3, 14.1, 2.0


def scaled_time(u, a_film, a_ash, a_rxn):
    """Levenspiel's time from u = 1 to u (scaled by b c / rho_B), written in u = r_c / R."""
    return a_film * (1 - u**3) + a_ash * (1 - 3 * u**2 + 2 * u**3) + a_rxn * (1 - u)


def wen_like(**kw):
    return ShrinkingCore("A", b=B, rho_B=RHO, D_e=DE, A=kw.pop("k_s", 0.05), **kw)


def bc_of(n, c=CA, km=KM):
    """Boundary data of n particles, one gas species: (n, 1) arrays."""
    return {"c_fluid": np.full((n, 1), c), "k_mass": np.full((n, 1), km)}


# -- the Levenspiel relations, regime by regime ---------------------------------------------
REGIMES = {
    "film": (2.0, 0.0, 0.0),
    "ash": (0.0, 3.0, 0.0),
    "reaction": (0.0, 0.0, 1.5),
    "combined": (0.4, 1.1, 0.7),
    "ash+reaction": (0.0, 2.0, 0.05),
}


@pytest.mark.parametrize("regime", REGIMES)
def test_one_step_lands_on_levenspiel_to_round_off(regime):
    """From u = 1, one exact step of length t must land where Levenspiel's t(X) = t,
    including the full-conversion time tau_film + tau_ash + tau_rxn, and stop there."""
    a = REGIMES[regime]
    total = sum(a)
    t = total * np.concatenate([np.linspace(0.0, 1.0, 41), [1.0 - 1e-9, 1.5]])
    d, ok, iters = core_decrease(np.ones_like(t), t, *a)
    assert ok.all() and iters <= 8  # measured: 1 (reaction) to 6
    u = 1.0 - d
    assert (u >= 0).all()
    err = np.abs(scaled_time(u, *a) - np.minimum(t, total))
    assert err.max() <= 4 * EPS * total, err.max() / (EPS * total)  # measured <= 1.3 eps
    assert (u[t >= total] == 0.0).all()  # capped at full conversion
    # closed-form inverses where they exist: X = t/tau (film), u = 1 - t/tau (reaction)
    X = 1.0 - u**3
    tt = np.minimum(t, total) / total
    if regime == "film":
        np.testing.assert_allclose(X, tt, rtol=0, atol=4 * EPS)
    if regime == "reaction":
        np.testing.assert_allclose(u, 1.0 - tt, rtol=0, atol=4 * EPS)


def test_conversion_time_matches_the_u_form_and_levenspiel_limits():
    X = np.linspace(0.0, 1.0, 11)
    u = np.cbrt(1 - X)
    a = REGIMES["combined"]
    np.testing.assert_allclose(conversion_time(X, *a), scaled_time(u, *a), rtol=1e-14, atol=1e-15)
    # full conversion: t = tau_film + tau_ash + tau_rxn with Levenspiel's taus
    m = wen_like(k_s=0.05)
    taus = m.levenspiel_times(np.array([R]), bc_of(1), np.array([300.0]))
    assert taus[0][0] == pytest.approx(RHO * R / (3 * B * KM * CA), rel=1e-15)
    assert taus[1][0] == pytest.approx(RHO * R**2 / (6 * B * DE * CA), rel=1e-15)
    assert taus[2][0] == pytest.approx(RHO * R / (B * 0.05 * CA), rel=1e-15)
    t_full = m.time_to_conversion(np.array([1.0]), np.array([R]), bc_of(1), np.array([300.0]))
    assert t_full[0] == pytest.approx(sum(t[0] for t in taus), rel=1e-15)


def mixed_batch(n, rng):
    """A model with an Arrhenius k_s and n particles with assorted data."""
    m = ShrinkingCore(
        "O2",
        b=1.5,
        rho_B=20.0,
        D_e=3e-6,
        A=40.0,
        beta=0.5,
        E=6e7,
        enthalpy=-2e8,
        products=(("CO2", 0.8), ("CO", 0.4)),
    )
    radius = rng.uniform(2e-4, 3e-3, n)
    T = rng.uniform(700.0, 1100.0, n)
    bc = {
        "c_fluid": np.tile(rng.uniform(2e-3, 1e-2, (n, 1)), (1, 3)),
        "k_mass": np.tile(rng.uniform(0.02, 2.0, (n, 1)), (1, 3)),
    }
    return m, radius, T, bc


def test_many_small_steps_equal_one_big_step(rng):
    n = 50
    m, radius, T, bc = mixed_batch(n, rng)
    t_full = m.time_to_conversion(np.ones(n), radius, bc, T)
    horizon = 0.7 * np.median(t_full)  # some particles finish, some not
    dts = rng.uniform(0.5, 1.5, 1000)
    dts *= horizon / dts.sum()
    u = np.ones(n)
    consumed = np.zeros(n)
    for dt in dts:
        step = m.step(u, radius, bc, T, dt)
        assert step.ok.all()
        u = step.core
        consumed += step.consumed
    big = m.step(np.ones(n), radius, bc, T, dts.sum())
    assert 0 < (t_full < dts.sum()).sum() < n
    # 1000 compositions of an exact step: only roundings accumulate (measured: 7 eps in u,
    # 20 eps relative in the moles consumed; at most 6 Newton iterations, 3.4 on average)
    assert np.abs(u - big.core).max() <= 100 * EPS, np.abs(u - big.core).max() / EPS
    np.testing.assert_allclose(consumed, big.consumed, rtol=200 * EPS)


def test_step_agrees_with_an_independent_ode_integration(rng):
    """dX/dt = b N_A(X) / N_B0 from the resistance formula, by scipy's Radau at rtol 1e-12
    (not through the closed form), up to X = 0.44 ... 0.998. The exact step agrees to the
    ODE solver's tolerance (measured: 2e-13 relative)."""
    n = 6
    m, radius, T, bc = mixed_batch(n, rng)
    ks = m.surface_rate(T)
    km, c = bc["k_mass"][:, 0], bc["c_fluid"][:, 0]
    N_B0 = m.rho_B * 4 / 3 * np.pi * radius**3

    def rhs(t, X):
        rc = radius * np.cbrt(np.clip(1 - X, 0, 1))
        with np.errstate(divide="ignore"):
            resist = 1 / km + radius * (radius - rc) / (rc * m.D_e) + radius**2 / (rc**2 * ks)
        return m.b * 4 * np.pi * radius**2 * c / resist / N_B0

    t_full = m.time_to_conversion(np.ones(n), radius, bc, T)
    times = np.linspace(0, 0.95, 20)[1:] * t_full.min()
    sol = solve_ivp(
        rhs, (0, times[-1]), np.zeros(n), method="Radau", t_eval=times, rtol=1e-12, atol=1e-14
    )
    assert sol.success
    u, t_prev = np.ones(n), 0.0
    for k, t in enumerate(times):
        u = m.step(u, radius, bc, T, t - t_prev).core
        t_prev = t
        np.testing.assert_allclose(m.conversion(u)[:, 0], sol.y[:, k], rtol=1e-10, atol=1e-14)


def test_mole_and_energy_balance_with_changing_boundary_data(rng):
    """Boundary data (c_Ag, k_m) and temperature change every step, some particles get no
    gas (c = 0 or k_m = 0) and some finish mid-step: the B consumed equals b times the
    integral of the reported N_A to round-off; products and heat follow N_A."""
    n = 40
    m, radius, T, bc = mixed_batch(n, rng)
    u = np.ones(n)
    N0 = m.amount(u, radius)
    integral = np.zeros((n, 3))
    heat = np.zeros(n)
    t_full = m.time_to_conversion(np.ones(n), radius, bc, T)
    for _ in range(60):
        dt = rng.uniform(0.5, 1.5) * np.median(t_full) / 40
        c = rng.uniform(0.0, 2e-2, n) * (rng.uniform(size=n) > 0.1)
        km = rng.uniform(0.0, 3.0, n) * (rng.uniform(size=n) > 0.1)
        step_bc = {
            "c_fluid": np.column_stack([c, rng.uniform(0, 1e-2, (n, 2))]),
            "k_mass": np.column_stack([km, np.zeros((n, 2))]),
        }
        step = m.step(u, radius, step_bc, rng.uniform(700, 1100, n), dt)
        blocked = (c == 0) | (km == 0)
        assert (step.core[blocked] == u[blocked]).all()
        u = step.core
        integral += step.N_surface * dt
        heat += step.Q_reaction * dt
    assert (u == 0).sum() > 3 and (u > 0).sum() > 3
    consumed_B = N0 - m.amount(u, radius)
    err = np.abs(consumed_B - m.b * integral[:, 0]) / N0
    assert err.max() <= 20 * EPS, err.max() / EPS  # measured: 5 eps
    # products and heat are fixed multiples of N_A in every step (sums of 60 roundings)
    np.testing.assert_allclose(integral[:, 1:], -integral[:, :1] * [0.8, 0.4], rtol=60 * EPS)
    np.testing.assert_allclose(heat, 2e8 * integral[:, 0], rtol=60 * EPS)


def test_mean_flow_tends_to_the_instantaneous_flow(rng):
    n = 8
    m, radius, T, bc = mixed_batch(n, rng)
    u = rng.uniform(0.05, 1.0, n)
    flow = m.molar_flow(u, radius, bc, T)
    # the mean over dt differs from the start value by O(dt / t_full): 1e-10 here
    dt = 1e-10 * m.time_to_conversion(np.ones(n), radius, bc, T).min()
    np.testing.assert_allclose(m.step(u, radius, bc, T, dt).N_surface[:, 0], flow, rtol=1e-8)
    np.testing.assert_array_equal(m.step(u, radius, bc, T, 0.0).N_surface[:, 0], flow)
    assert m.molar_flow(np.zeros(1), radius[:1], bc_of(1), T[:1])[0] == 0.0
    # the flow matches the resistance formula with r_c = u R
    rc, ks = u * radius, m.surface_rate(T)
    expect = (
        4
        * np.pi
        * radius**2
        * bc["c_fluid"][:, 0]
        / (
            1 / bc["k_mass"][:, 0]
            + radius * (radius - rc) / (rc * m.D_e)
            + radius**2 / (rc**2 * ks)
        )
    )
    np.testing.assert_allclose(flow, expect, rtol=1e-13)


def test_corner_cases_and_misuse():
    m = wen_like()
    empty = m.step(np.zeros(0), np.zeros(0), bc_of(0), np.zeros(0), 1.0)
    assert empty.core.shape == (0,) and empty.N_surface.shape == (0, 1)
    done = m.step(np.zeros(2), np.full(2, R), bc_of(2), 300.0, 1.0)
    assert (done.core == 0).all() and (done.consumed == 0).all()
    assert m.conversion(np.array([1.0, 0.5, 0.0]))[:, 0].tolist() == [0.0, 0.875, 1.0]
    assert m.valid_rows(np.array([1.0, 0.0, -1e-3, np.nan, 1.2])).tolist() == [
        True,
        True,
        False,
        False,
        False,
    ]
    assert m.state_extras() == {"core_fraction": ((), 1.0)}
    with pytest.raises(ValueError, match="dt"):
        m.step(np.ones(2), np.full(2, R), bc_of(2), 300.0, -1.0)
    with pytest.raises(ValueError, match="shape"):
        m.step(np.ones(2), np.full(3, R), bc_of(2), 300.0, 1.0)
    with pytest.raises(ValueError, match="c_fluid"):
        m.step(np.ones(2), np.full(2, R), bc_of(3), 300.0, 1.0)
    with pytest.raises(KeyError, match="k_mass"):
        m.step(np.ones(2), np.full(2, R), {"c_fluid": np.ones((2, 1))}, 300.0, 1.0)


# -- reading the scene table ------------------------------------------------------------------
GOOD = {
    "gas": "O2",
    "solid": "C",
    "b": 1.0,
    "rho_B": 20.0,
    "D_e": 3e-6,
    "A": 40.0,
    "E": 6e7,
    "enthalpy": -3.9e8,
    "products": {"CO2": 1.0},
    "c_fluid": 0.01,
    "k_mass": 0.5,
}


def test_reads_a_table():
    m = read_shrinking_core(Table(GOOD, "shrinking_core"))
    assert m.gas_names == ("O2", "CO2") and m.nu_gas.tolist() == [1.0, -1.0]
    assert (m.A, m.beta, m.E, m.solid) == (40.0, 0.0, 6e7, "C")
    assert m.boundary_defaults("c_fluid").tolist() == [0.01, 0.0]
    assert m.boundary_defaults("k_mass").tolist() == [0.5, 0.0]
    m2 = read_shrinking_core(Table({"gas": "A", "rho_B": 14.1, "D_e": 1e-4, "k_s": 0.3}, "s"))
    assert (m2.A, m2.E, m2.b, m2.products) == (0.3, 0.0, 1.0, ())
    assert m2.surface_rate(np.array([300.0, 900.0])).tolist() == [0.3, 0.3]


@pytest.mark.parametrize(
    "edit, key, words",
    [
        (lambda d: d.update(D_eff=1.0), "shrinking_core.D_eff", "did you mean 'D_e'"),
        (lambda d: d.pop("rho_B"), "shrinking_core.rho_B", "missing"),
        (lambda d: d.pop("gas"), "shrinking_core.gas", "missing"),
        (lambda d: d.update(gas=3), "shrinking_core.gas", "species name"),
        (lambda d: d.update(k_s=1.0), "shrinking_core.k_s", "not both"),
        (lambda d: d.pop("A"), "shrinking_core.k_s", "either"),
        (
            lambda d: (d.pop("A"), d.pop("E"), d.update(k_s=1.0, beta=1.0)),
            "shrinking_core.beta",
            "Arrhenius",
        ),
        (lambda d: d.update(D_e=0.0), "shrinking_core.D_e", "> 0"),
        (lambda d: d.update(b=float("nan")), "shrinking_core.b", "finite"),
        (lambda d: d.update(c_fluid=-1.0), "shrinking_core.c_fluid", ">= 0"),
        (lambda d: d.update(products={"O2": 1.0}), "shrinking_core.products.O2", "reactant"),
        (lambda d: d.update(products={"CO2": 0.0}), "shrinking_core.products.CO2", "> 0"),
    ],
)
def test_bad_tables_name_the_key(edit, key, words):
    data = {**GOOD, "products": dict(GOOD["products"])}
    edit(data)
    with pytest.raises(ParscaleError) as err:
        read_shrinking_core(Table(data, "shrinking_core"))
    assert err.value.code == ErrorCode.CONFIG and err.value.field == key
    assert words in str(err.value)


# -- against the resolved porous model where a sharp front forms --------------------------------
TAU_ASH = RHO * R**2 / (6 * B * DE * CA)  # 1.386 s
TARGETS = np.array([0.5, 0.9, 0.99])


def resolved_times(phi, nodes=40, dt=1e-2):
    """Times to X = 0.5, 0.9, 0.99 of the resolved Wen-like particle (gas A first order,
    solid zero order with the c_minimum ramp) at Thiele modulus phi = R sqrt(k_A / D_e),
    k_A = 0.5 k the volumetric rate constant of A."""
    k_A = phi**2 * DE / R**2
    data = {
        "grid": {"nodes": nodes},
        "pores": {"porosity": 0.5, "tortuosity": 1.0},
        "species": {
            "A": {"phase": "gas", "diffusivity": 2 * DE, "c_fluid": CA, "k_mass": KM},
            "S": {"phase": "solid", "initial": RHO},
        },
        "reactions": [
            {
                "stoichiometry": {"A": -1 / B, "S": -1.0},
                "orders": {"A": 1.0, "S": 0.0},
                "A": B * k_A,
                "c_minimum": 1e-3,
            }
        ],
        "solver": {"integrator": "rosenbrock", "rtol": 1e-5, "atol_concentration": 1e-10},
    }
    s = ParticleSystem(Scene.from_dict(data))
    s.add([0], R, 300.0)
    t, X = [0.0], [0.0]
    while X[-1] < 0.992:
        res = s.advance([0], dt, outputs=["conversion"])
        assert res.ok.all(), res.report.messages
        t.append(t[-1] + dt)
        X.append(res.outputs["conversion"][0, 0])
    return PchipInterpolator(X, t)(TARGETS)


def shrinking_core_times(k_s):
    m = wen_like(k_s=k_s)
    return np.array(
        [
            m.time_to_conversion(np.array([x]), np.array([R]), bc_of(1), np.array([300.0]))[0]
            for x in TARGETS
        ]
    )


def front_delay(phi):
    """The start-up delay of the resolved model behind film + ash control (see below)."""
    return 3 * TAU_ASH / phi**2


def test_resolved_model_at_thiele_30_is_film_plus_ash_control_plus_a_start_up_delay():
    """With a zero-order solid and a thin zone (lambda = R / phi) the resolved model
    follows film + ash control (k_s -> inf) delayed by rho_B / (2 b k_A c_Ag) =
    3 tau_ash / phi^2: in planar pseudo-steady theory the zone's diffusion resistance
    lambda / D_e is cancelled exactly by the solid already converted ahead of the front
    (rho_B lambda per unit area), and the delay is what the first layer lambda costs
    before the front forms. Measured at phi = 30, M = 40: delay / (3 tau_ash / phi^2) =
    1.030, 1.095, 1.126 at X = 0.5, 0.9, 0.99. The naive thin-zone rate
    k_s = sqrt(k_A D_e) instead over-predicts the times by 28 %, 17 %, 17 %."""
    phi = 30.0
    resolved = resolved_times(phi)
    ash = shrinking_core_times(1e30)
    ratio = (resolved - ash) / front_delay(phi)
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio  # measured 3.0, 9.5, 12.6 %
    assert np.all(np.abs(resolved - ash - front_delay(phi)) < 1.5e-3 * resolved)
    naive = shrinking_core_times(phi * DE / R)
    assert np.all(np.abs(naive - resolved) > 10 * np.abs(resolved - ash - front_delay(phi)))


@pytest.mark.slow
def test_difference_from_film_plus_ash_control_shrinks_like_one_over_thiele_squared():
    """phi = 10, 30, 100 (M = 40; at phi = 100 the zone is thinner than a cell, yet the
    discrete front keeps the balance). Measured relative time differences against film +
    ash control at X = 0.5 / 0.9 / 0.99: 0.248 / 0.0579 / 0.0423 (phi 10),
    0.0264 / 0.00619 / 0.00408 (30), 0.00271 / 0.00058 / 0.00024 (100): observed order
    2.04 / 2.04 / 2.10 (10 -> 30) and 1.89 / 1.95 / 2.4 (30 -> 100, grid-limited at
    X = 0.99). Against k_s = sqrt(k_A D_e) the differences are -0.36, -0.22, -0.085 at
    X = 0.5 (order ~1, 30 -> 100: 0.8)."""
    phis = np.array([10.0, 30.0, 100.0])
    ash = shrinking_core_times(1e30)
    rel = np.array([(resolved_times(p) - ash) / ash for p in phis])
    assert (rel > 0).all()  # the resolved particle lags
    order = np.log(rel[:-1] / rel[1:]) / np.log(phis[1:] / phis[:-1])[:, None]
    assert np.all((order[:, :2] > 1.8) & (order[:, :2] < 2.3)), order
    assert rel[-1].max() < 3e-3
    # the delay 3 tau_ash / phi^2 accounts for the difference to within 12 % (phi >= 30)
    delay = rel * ash / np.array([front_delay(p) for p in phis])[:, None]
    assert np.all(np.abs(delay[1:, :2] - 1) < 0.2), delay
