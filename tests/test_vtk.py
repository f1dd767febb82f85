"""ParaView series of the DEM drivers, opened by VTK's own XML reader (the one ParaView uses).

Needs the ``io`` extra (meshio) to write and the ``vtk`` extra to read: CI installs
``.[test,io,vtk]``.
"""

import argparse
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from parscale.client import Client
from parscale.client.coupling import OUTPUTS, coupling_outputs
from parscale.client.mock_dem_cli import add_parser, run
from parscale.client.vtk_series import VtkSeries
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridReader

from tests.support.server import ServerProcess

#: Porous particles burning carbon, with a heat equation: the reaction heats them.
SPECIES_SCENE = """
[grid]
nodes = 6
[material]
density = 1200.0
heat_capacity = 1000.0
conductivity = 0.8
[boundary]
T_fluid = 900.0
h_fluid = 60.0
[pores]
porosity = 0.4
tortuosity = 2.0
[species.O2]
phase = "gas"
diffusivity = 2e-5
c_fluid = 0.01
k_mass = 0.1
initial = 0.01
[species.CO2]
phase = "gas"
diffusivity = 1.6e-5
[species.C]
phase = "solid"
initial = 20.0
[[reactions]]
name = "burn"
stoichiometry = { O2 = -1.0, C = -1.0, CO2 = 1.0 }
orders = { O2 = 1.0 }
A = 1e4
enthalpy = -3.9e8
[solver]
integrator = "rosenbrock"
rtol = 1e-5
atol = 1e-4
atol_concentration = 1e-9
"""


def read_series(pvd):
    """(time, points, point data) of every frame the .pvd names, read by VTK."""
    frames = []
    for ds in ET.parse(pvd).getroot().iter("DataSet"):
        reader = vtkXMLUnstructuredGridReader()
        reader.SetFileName(str(pvd.parent / ds.get("file")))
        reader.Update()
        grid = reader.GetOutput()
        pd = grid.GetPointData()
        data = {
            pd.GetArrayName(i): vtk_to_numpy(pd.GetArray(i)) for i in range(pd.GetNumberOfArrays())
        }
        frames.append(
            (
                float(ds.get("timestep")),
                vtk_to_numpy(grid.GetPoints().GetData()),
                data,
                grid.GetNumberOfCells(),
            )
        )
    return frames


def test_frames_and_index_round_trip_through_the_vtk_reader(tmp_path, rng):
    series = VtkSeries(tmp_path / "pv")
    written = []
    for k, n in enumerate((5, 8, 3)):  # particles come and go
        x = rng.uniform(0, 1e-2, (n, 3))
        fields = {
            "id": np.arange(n) + 10 * k,
            "radius": rng.uniform(1e-4, 1e-3, n),
            "T_mean": rng.uniform(300, 900, n),
            "conversion": rng.uniform(0, 1, (n, 2)),
        }
        series.write(0.5 * k, x, fields)
        written.append((x, fields))
    frames = read_series(series.index)
    assert [f[0] for f in frames] == [0.0, 0.5, 1.0]
    for (x, fields), (_, points, data, cells) in zip(written, frames, strict=True):
        np.testing.assert_array_equal(points, x)
        assert cells == x.shape[0]  # one vertex cell per particle
        for key, value in fields.items():
            np.testing.assert_array_equal(data[key], value)
    assert not list(series.directory.glob("*.tmp"))


def test_a_field_of_the_wrong_length_is_refused_naming_it(tmp_path):
    with pytest.raises(ValueError, match="field 'radius': expected 4 rows"):
        VtkSeries(tmp_path).write(0.0, np.zeros((4, 3)), {"radius": np.ones(3)})


def mock_dem_args(address, out, *extra):
    """``parscale mock-dem`` against ``address``: 40 particles (+5 at 1e-4 s), 20 couplings
    on 2 ranks, a frame every 5."""
    parser = argparse.ArgumentParser(prog="parscale")
    add_parser(parser.add_subparsers(dest="command"))
    return parser.parse_args(
        [
            "mock-dem",
            "--server",
            address,
            "--particles",
            "40",
            "--steps",
            "200",
            "--couple-every",
            "10",
            "--ranks",
            "2",
            "--insert",
            "5@1e-4",
            "--out",
            str(out),
            "--quiet",
            "--fraction",
            "0.15",
            "--no-plot",
            "--vtk-every",
            "5",
            *extra,
        ]
    )


@pytest.mark.integration
def test_mock_dem_writes_a_series_paraview_reads(server, tmp_path, capsys):
    out = tmp_path / "out"
    args = mock_dem_args(server.address, out)
    assert run(args) == 0
    assert "paraview: " in capsys.readouterr().out
    frames = read_series(out / "paraview" / "particles.pvd")
    assert len(frames) == 5  # couplings 0, 5, 10, 15, 20 of 20
    final = np.load(out / "mock_dem.npz")
    t, points, data, _ = frames[-1]
    assert t == pytest.approx(final["time"][-1])
    assert data["id"].tolist() == final["final_ids"].tolist()
    np.testing.assert_array_equal(data["T_surface"], final["final_T_surface"])
    np.testing.assert_array_equal(data["T_mean"], final["final_T_mean"])
    assert set(data) >= {"radius", "T_centre", "velocity", "rank"} and points.shape[1] == 3
    assert frames[0][2]["id"].size == 40 and data["id"].size == 45
    # a heat scene: the heat coupling's requests only, and no species arrays
    with Client(server.address) as c:
        assert coupling_outputs(c.scene) == OUTPUTS
    assert not [k for k in data if k.startswith(("conversion", "c_"))]


@pytest.fixture
def species_server(tmp_path):
    proc = ServerProcess(tmp_path, scene_toml=SPECIES_SCENE, log_level="INFO")
    yield proc
    proc.stop()


@pytest.mark.integration
def test_mock_dem_frames_carry_conversion_and_species_of_the_server(
    species_server, tmp_path, capsys
):
    out = tmp_path / "out"
    assert run(mock_dem_args(species_server.address, out)) == 0
    text = capsys.readouterr().out
    assert "+ reaction" in text and "mean conversion: C " in text
    frames = read_series(out / "paraview" / "particles.pvd")
    assert len(frames) == 5
    names = {"conversion_C", "c_O2", "c_CO2", "c_C"}  # one scalar array per species
    for _, _, data, _ in frames:
        assert names <= set(data) and not {"conversion", "c_mean"} & set(data)
        assert all(data[k].ndim == 1 and np.isfinite(data[k]).all() for k in names)
    first = frames[0][2]  # not stepped yet: the server's initial values
    np.testing.assert_array_equal(first["conversion_C"], 0.0)
    np.testing.assert_array_equal(first["c_C"], 20.0)
    np.testing.assert_array_equal(first["c_O2"], 0.01)
    t, _, data, _ = frames[-1]
    ids = data["id"]
    assert ids.size == 45
    with Client(species_server.address) as c:
        final = c.get(ids, ["conversion", "c_mean", "time"])
        species = c.scene["species"]
    np.testing.assert_allclose(final["time"], t, rtol=1e-13)
    assert species == ["O2", "CO2", "C"]
    np.testing.assert_array_equal(data["conversion_C"], final["conversion"][:, 0])
    for k, name in enumerate(species):
        np.testing.assert_array_equal(data[f"c_{name}"], final["c_mean"][:, k])
    assert (data["conversion_C"] > 1e-4).all()  # the reaction did run
    assert np.ptp(data["conversion_C"]) > 0  # and differs between particles
    # the reaction heat closes the energy balance (it is most of the stored change)
    h = np.load(out / "mock_dem.npz")
    change = h["energy"] - h["energy_added"] + h["energy_removed"]
    heat = h["heat_convective"] + h["heat_contact"] + h["heat_reaction"]
    assert h["heat_reaction"][-1] > 0.5 * abs(change[-1])
    assert np.abs(change - heat).max() <= 1e-10 * np.abs(change).max()


@pytest.mark.integration
def test_mock_dem_refuses_an_isothermal_scene_naming_what_is_missing(tmp_path):
    proc = ServerProcess(tmp_path, args=["--example", "wen_reaction"], log_level="INFO")
    try:
        with pytest.raises(SystemExit, match=r"isothermal \(no \[material\]\).*'energy'"):
            run(mock_dem_args(proc.address, tmp_path / "out"))
    finally:
        proc.stop()
    assert not (tmp_path / "out").exists()
