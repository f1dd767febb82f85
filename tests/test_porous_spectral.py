"""The porous species model on the spectral grid (``grid.scheme = "spectral"``).

Verified here: the steady first-order reaction with a film against the sinh solution's
effectiveness factor, converging spectrally (error against nodes); Wen's transient
reaction against Wen's table; the energy and mole balances to round-off with the
integrators' dense blocks (flux and held surfaces); the refusal of a liquid phase; rosenbrock and
CVODE against a tight reference; the dense factorisation and the skip's growth bound on
their own. The transient fronts at Thiele 1.58 / 3.16 / 30 against converged finite
volumes, with costs, are bench/bench_schemes.py's (docs/verification.md).
"""

from __future__ import annotations

import numpy as np
import pytest
from parscale.server.integrators.dense import DenseBlocks, dense_matrix
from parscale.server.integrators.equilibrium import own_rows_dense
from parscale.server.references_porous import WEN_TABLE
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem
from parscale.server.verify_cases import WEN

from tests.test_porous import RICH, drive_rich, run_rich, run_wen, steady_effectiveness

WEN_TIMES, WEN_X = WEN_TABLE


# -- verification ------------------------------------------------------------------------
@pytest.mark.parametrize("thiele", [3.0, 10.0, 30.0])
def test_effectiveness_factor_converges_spectrally(thiele):
    """Sh = 20, CVODE at rtol 1e-10 to the steady state. Measured relative errors at
    M = 4, 6, 8, 10, 12: Thiele 3: 1.8e-6, 5.6e-13, then round-off; Thiele 10: 8.5e-3,
    9.7e-6, 1.3e-9, 3.9e-14; Thiele 30: 1.4e-1, 1.2e-2, 3.6e-4, 4.2e-6, 2.0e-8 (the
    finite volumes at M = 40: 4.7e-4 at Thiele 3 and 5.1e-3 at Thiele 10, second order)."""
    nodes = (4, 6, 8, 10, 12)
    errors = []
    for m in nodes:
        eta, exact = steady_effectiveness(thiele, m, scheme="spectral")
        errors.append(abs(eta - exact) / exact)
    errors = np.array(errors)
    resolved = errors > 1e-11  # above the steady state's tolerance floor
    assert resolved[0], errors
    # every two nodes more gain at least 10x, and more the more nodes (spectral: an
    # algebraic order p would gain ((M + 2) / M)^p, less and less)
    gains = errors[:-1][resolved[:-1]] / np.maximum(errors[1:][resolved[:-1]], 1e-16)
    assert (gains >= 10.0).all() and (np.diff(gains) > 0).all(), errors
    assert errors[-1] <= {3.0: 1e-11, 10.0: 1e-11, 30.0: 1e-7}[thiele], errors


def test_effectiveness_factor_by_rosenbrock_on_the_dense_blocks():
    """The same steady state by rosenbrock (dense (M V) x (M V) solves): Thiele 10, M = 10."""
    eta, exact = steady_effectiveness(10.0, 10, scheme="spectral", integrator="rosenbrock")
    assert abs(eta - exact) <= 1e-12 * exact  # measured 3.3e-14


def test_wen_conversion_on_the_spectral_grid_converges_at_second_order():
    """Wen's moving-front case (Thiele 1.58, Sh 50) against Wen's table (itself within 5e-5
    of converged finite volumes). The solid's rate switches off where it is used up, so
    the gas's sink jumps at the front and the polynomial converges algebraically, not
    spectrally: measured 1.28e-3 and 3.0e-4 at M = 8 and 16 (order 2.1; the finite
    volumes: 4.4e-4 at M = 18, cheaper per node: bench/bench_schemes.py)."""
    e8 = np.abs(run_wen(8, "rosenbrock", scheme="spectral") - WEN_X).max()
    e16 = np.abs(run_wen(16, "rosenbrock", scheme="spectral") - WEN_X).max()
    assert e16 < 4e-4 and np.log2(e8 / e16) > 1.6, (e8, e16)


# -- balances --------------------------------------------------------------------------------
@pytest.mark.parametrize("dirichlet", [False, True])
def test_energy_and_element_balances_to_round_off(dirichlet):
    """RICH (two gases, a solid, a reversible reaction and a grain model, radiation), data
    jumping every step, rosenbrock on the dense blocks; with held surface T and CO2, whose
    node's inflow is its whole conduction row."""
    dE, heat, dn, moles = drive_rich("rosenbrock", dirichlet=dirichlet, scheme="spectral")
    assert np.abs(dE - heat).max() <= 1e-10 * np.abs(heat).max()
    w = np.array([1.0, 1.0, 0.0])  # oxygen atoms / 2: w . nu_r = 0 for both reactions
    assert np.abs(dn @ w - moles @ w[:2]).max() <= 1e-10 * np.abs(moles @ w[:2]).max()


@pytest.mark.slow
def test_balances_with_cvode_within_its_tolerance():
    """CVODE over the whole particle's band: balances to its tolerance (rtol 1e-4 here),
    as on the finite volumes."""
    dE, heat, dn, moles = drive_rich("cvode", scheme="spectral")
    assert np.abs(dE - heat).max() <= 1e-3 * np.abs(heat).max()
    w = np.array([1.0, 1.0, 0.0])
    assert np.abs(dn @ w - moles @ w[:2]).max() <= 1e-3 * np.abs(moles @ w[:2]).max()


def test_a_scene_with_a_liquid_refuses_the_spectral_scheme():
    """A drying front's gas porosity jumps by 1e3 across one node: with it at the nodes the
    polynomial choked the vapour (the original's drying time 17x too long at M = 8, 7.9x
    at 12, no acceptable step at 16), so such scenes name grid.scheme and 'fv'."""
    from parscale.protocol.errors import ParscaleError

    from tests.test_drying import DRYING

    with pytest.raises(ParscaleError) as info:
        Scene.from_dict({**DRYING, "grid": {"nodes": 12, "scheme": "spectral"}})
    assert info.value.field == "grid.scheme" and "fv" in str(info.value)


def test_rosenbrock_and_cvode_agree_with_a_tight_reference():
    ref = run_rich("cvode", 1e-10, scheme="spectral")
    for integ in ("rosenbrock", "cvode"):
        out = run_rich(integ, 1e-5, scheme="spectral")
        assert np.abs(out["T_profile"] - ref["T_profile"]).max() < 10 * 1e-5 * 900, integ
        dc = np.abs(out["c_profile"] - ref["c_profile"]).max()
        assert dc < 10 * 1e-5 * np.abs(ref["c_profile"]).max(), integ


# -- the linear algebra ------------------------------------------------------------------------
def test_dense_blocks_solve_and_isolate_a_bad_particle(rng):
    n, m, v = 5, 6, 3
    diag = rng.normal(size=(n, m, v, v))
    coupling = rng.normal(size=(n, v, m, m))
    coupling[:, :, np.arange(m), np.arange(m)] = 0.0
    s = rng.uniform(0.01, 0.1, n)
    diag[3, 2, 1, 1] = np.nan  # a poisoned particle
    lu = DenseBlocks(diag, coupling, s)
    assert lu.ok.tolist() == [True, True, True, False, True]
    r = rng.normal(size=(n, m, v))
    x = lu.solve(r.copy())
    J = dense_matrix(diag, coupling)
    for p in (0, 1, 2, 4):
        W = np.eye(m * v) - s[p] * J[p]
        np.testing.assert_allclose(W @ x[p].ravel(), r[p].ravel(), atol=1e-12)
        # dense_matrix's layout, entry by entry
        assert J[p, 2 * v + 1, 4 * v + 1] == coupling[p, 1, 2, 4]
        assert J[p, 2 * v + 1, 2 * v + 0] == diag[p, 2, 1, 0]
    assert np.isfinite(x).all()
    r[1, 0, 0] = np.inf  # a bad right-hand side fails its particle only
    lu.solve(r)
    assert lu.ok.tolist() == [True, False, True, False, True]


def test_growth_bound_of_the_dense_structure_bounds_every_eigenvalue(rng):
    """The weighted max-norm log norm with per-variable couplings bounds the real parts of
    the eigenvalues, and with the scene's transport it is what the skip uses."""
    n, m, v = 10, 6, 3
    diag = rng.normal(size=(n, m, v, v))
    coupling = rng.normal(size=(n, v, m, m))
    coupling[:, :, np.arange(m), np.arange(m)] = 0.0
    w = rng.uniform(0.1, 10.0, (n, m, v))
    size = np.abs(diag)
    idx = np.arange(v)
    cross = (size * (w[..., :, None] / w[..., None, :])).sum(axis=-1) - size[..., idx, idx]
    mu = (own_rows_dense(diag, coupling, w) + cross).max(axis=(1, 2))
    J = dense_matrix(diag, coupling)
    for p in range(n):
        assert np.linalg.eigvals(J[p]).real.max() <= mu[p] + 1e-12
        W = np.diag(w[p].ravel())
        A = W @ J[p] @ np.linalg.inv(W)
        row = np.diag(A) + np.abs(A).sum(axis=1) - np.abs(np.diag(A))
        assert mu[p] == pytest.approx(row.max(), rel=1e-12)


def test_volume_weighted_growth_bounds_the_eigenvalues_and_sees_no_growth_in_transport(rng):
    """The skip's spectral bound: a log norm (>= every eigenvalue's real part) in a norm
    kappa away from the weighted max norm; the Galerkin transport alone adds nothing."""
    from parscale.server.grid import SpectralGrid
    from parscale.server.integrators.equilibrium import norm_equivalence, volume_weighted_growth

    grid = SpectralGrid(8)
    n, m, v = 6, grid.nodes, 2
    diag = rng.normal(size=(n, m, v, v))
    coupling = rng.normal(size=(n, v, m, m))
    coupling[:, :, np.arange(m), np.arange(m)] = 0.0
    w = rng.uniform(0.1, 10.0, (n, m, v))
    mu = volume_weighted_growth(diag, coupling, w, grid.volume)
    J = dense_matrix(diag, coupling)
    for p in range(n):
        assert np.linalg.eigvals(J[p]).real.max() <= mu[p] + 1e-10
    # transport only: -V^-1 K per variable, uniform weights -> at most 0 (round-off)
    K = grid.stiffness / grid.volume[:, None]
    T = np.zeros((1, v, m, m))
    T[0] = -K * np.array([1.0, 3.0])[:, None, None]
    own = np.zeros((1, m, v, v))
    own[0][:, np.arange(v), np.arange(v)] = np.diagonal(T[0], axis1=1, axis2=2).T
    T[0][:, np.arange(m), np.arange(m)] = 0.0
    flat_w = np.ones((1, m, v)) * np.array([1.0, 5.0])
    mu_t = volume_weighted_growth(own, T, flat_w, grid.volume)[0]
    assert mu_t <= 1e-9 * np.abs(K).max()
    # the max-norm bound of the same transport is far from 0
    assert (own_rows_dense(own, T, flat_w) > 1.0).any()
    # kappa: ||x||_inf,w <= kappa ||x||_V,w / sqrt(sum V n_vars) and the reverse
    kappa = norm_equivalence(grid.volume, v)
    for _ in range(20):
        x = rng.normal(size=(m, v))
        inf = np.abs(flat_w[0] * x).max()
        two = np.sqrt((grid.volume[:, None] * (flat_w[0] * x) ** 2).sum())
        assert inf <= two / np.sqrt(grid.volume.min()) + 1e-12
        assert two <= np.sqrt(v * grid.volume.sum()) * inf + 1e-12
    assert kappa == pytest.approx(np.sqrt(v * grid.volume.sum() / grid.volume.min()))


def test_scene_accepts_the_spectral_scheme_for_species_and_wen_runs_through_a_system():
    scene = Scene.from_dict({**WEN, "grid": {"nodes": 8, "scheme": "spectral"}})
    system = ParticleSystem(scene)
    system.add([1, 2], [5e-4, 1e-3], 300.0)
    res = system.advance([1, 2], 0.05, outputs=["c_profile", "conversion", "c_mean"])
    assert res.ok.all()
    assert (res.outputs["c_profile"] >= 0.0).all()  # clipped for clients, as on FV
    assert (res.outputs["conversion"] > 0.0).all()
    assert RICH["grid"]["nodes"] == 10  # the shared scene is not edited in place
