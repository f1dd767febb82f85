"""Complete species results: ``c_mean``, ``c_surface`` and the fraction evaporated.

Issue #25, item 2. Scenes with species write ``c_mean`` and ``c_surface`` (n_t, n_p, K),
and scenes with a liquid ``evaporated`` (n_t, n_p, L): 1 - mean amount / initial amount
of each liquid (``conversion`` keeps its solid columns, which clients name).
"""

import tomllib

import h5py
import numpy as np
import pytest
from parscale.server.case import Case, example_path, run_case
from parscale.server.system import ParticleSystem

#: the drying tests' mole balance: liquid + vapour + what left balance to this, relative
BALANCE_TOL = 1e-12
#: outputs clip the small negative concentrations the integrator leaves behind the front
#: (valid down to -100 atol_concentration): what that can hide of the liquid, relative
#: (1e-5 kmol/m^3 over the particle against the 15.1 kmol/m^3 core of 1/8 the volume)
CLIPPED_TOL = 1e-5 / (15.128283 / 8)


def drying_case(**time) -> Case:
    data = tomllib.loads(example_path("drying").read_text())
    data["time"].update(time)
    return Case.from_dict(data, base=example_path("drying").parent)


@pytest.fixture(scope="module")
def drying(tmp_path_factory):
    """The built-in drying case with an output every coupling step (all the flows)."""
    out = tmp_path_factory.mktemp("drying")
    case = drying_case(output_every=1e-2)
    return case, run_case(case, out / "npz", fmt="npz"), out


def test_fraction_evaporated_closes_the_mole_balance_of_the_state():
    """X_evap N_L0 = -int N_surface dt + (vapour held now - at the start), to 1e-12 N_L0.

    ``depleted`` of the state's mean against the drying tests' balance: the outflow is
    the mean surface flow of every step, the vapour the state's amount.
    """
    case = drying_case()
    system = ParticleSystem(case.scene)
    system.add(case.ids, case.radius, case.T_initial)
    model = system.model

    def state():
        return system.store.extra("C")

    n0 = model.amounts(state(), system.store.radius)[0]
    left, worst = 0.0, 0.0
    for _ in range(400):
        res = system.advance(case.ids, case.dt, outputs=["N_surface"])
        left -= res.outputs["N_surface"][0, 0] * case.dt
        n = model.amounts(state(), system.store.radius)[0]
        X = model.depleted(model.mean_concentration(state()), "liquid")[0, 0]
        worst = max(worst, abs(X * n0[1] - (left + n[0] - n0[0])))
    print(f"\nstate: mole balance residual {worst / n0[1]:.2e} of the liquid, X = {X:.9f}")
    assert worst < BALANCE_TOL * n0[1]


def test_fraction_evaporated_written_is_the_vapour_that_left_or_is_held(drying):
    """The same balance from results.npz alone, to what clipping negatives can hide.

    Independent of ``c_mean``: the outflow is the mean surface flow of every step, the
    vapour held sums eps_g c over the nodes of the written profiles.
    """
    case, res, _ = drying
    assert list(res["species"]) == ["EtOH", "EtOH_l"]
    assert res["evaporated"].shape == (401, 1, 1) and res["conversion"].shape == (401, 1, 0)
    model = case.scene.chemistry
    R = case.radius[0]
    volume = 4 / 3 * np.pi * R**3 * case.scene.grid.volume / case.scene.grid.total_volume
    c = res["c"][:, 0]  # (n_t, M, K): pore-gas vapour, liquid per m^3 of particle
    held = (model.gas_porosity(c) * c[..., 0]) @ volume
    liquid0 = c[0, :, 1] @ volume
    dt = np.diff(res["times"])
    left = np.r_[0.0, np.cumsum(-res["N_surface"][1:, 0, 0] * dt)]
    residual = res["evaporated"][:, 0, 0] * liquid0 - (left + held - held[0])
    print(f"\nresults: mole balance residual {np.abs(residual).max() / liquid0:.2e} of the liquid")
    assert np.abs(residual).max() < CLIPPED_TOL * liquid0
    assert res["evaporated"][-1, 0, 0] == pytest.approx(1.0, abs=1e-9)  # dry at 4 s
    assert np.all(np.diff(res["evaporated"][:, 0, 0]) >= 0.0)


def test_c_mean_is_the_volume_average_of_the_profile(drying):
    case, res, out = drying
    grid = case.scene.grid
    assert res["c_mean"].shape == res["c_surface"].shape == (401, 1, 2)
    np.testing.assert_allclose(res["c_mean"][:, 0], grid.volume_average(res["c"][:, 0]), rtol=1e-13)
    np.testing.assert_array_equal(res["c_surface"], res["c"][:, :, -1])
    assert "evap_EtOH_l" in (out / "npz" / "summary.txt").read_text()


def test_hdf5_writes_the_same_species_results(drying, tmp_path):
    case, res, _ = drying
    case = drying_case(output_every=0.5)
    npz = run_case(case, tmp_path / "npz", fmt="npz")
    run_case(case, tmp_path / "h5", fmt="hdf5")
    np.testing.assert_array_equal(npz["c_mean"], res["c_mean"][::50])
    with h5py.File(tmp_path / "h5" / "results.h5", "r") as f:
        for name, unit in (("c_mean", "kmol/m^3"), ("c_surface", "kmol/m^3"), ("evaporated", "1")):
            assert f[name].attrs["unit"] == unit
            np.testing.assert_array_equal(f[name][:], npz[name])


def test_reactive_and_heat_scenes(tmp_path):
    """Wen's reaction: c_mean of both species, no liquid; a heat scene: no species results."""
    wen = Case.from_file(example_path("wen_reaction"))
    res = run_case(wen, tmp_path / "wen", fmt="npz")
    assert res["c_mean"].shape == (res["times"].size, 1, 2) and "evaporated" not in res
    heat = run_case(Case.from_file(example_path("heated_bed")), tmp_path / "heat", fmt="npz")
    assert not {"c_mean", "c_surface", "evaporated"} & set(heat)
