"""ParaView series of the DEM drivers, opened by VTK's own XML reader (the one ParaView uses).

Needs the ``io`` extra (meshio) to write and the ``vtk`` extra to read: CI installs
``.[test,io,vtk]``.
"""

import argparse
import xml.etree.ElementTree as ET

import numpy as np
import pytest
from parscale.client.mock_dem_cli import add_parser, run
from parscale.client.vtk_series import VtkSeries
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkIOXML import vtkXMLUnstructuredGridReader


def read_series(pvd):
    """(time, points, point data) of every frame the .pvd names, read by VTK."""
    frames = []
    for ds in ET.parse(pvd).getroot().iter("DataSet"):
        reader = vtkXMLUnstructuredGridReader()
        reader.SetFileName(str(pvd.parent / ds.get("file")))
        reader.Update()
        grid = reader.GetOutput()
        pd = grid.GetPointData()
        data = {pd.GetArrayName(i): vtk_to_numpy(pd.GetArray(i))
                for i in range(pd.GetNumberOfArrays())}
        frames.append((float(ds.get("timestep")), vtk_to_numpy(grid.GetPoints().GetData()),
                       data, grid.GetNumberOfCells()))
    return frames


def test_frames_and_index_round_trip_through_the_vtk_reader(tmp_path, rng):
    series = VtkSeries(tmp_path / "pv")
    written = []
    for k, n in enumerate((5, 8, 3)):                  # particles come and go
        x = rng.uniform(0, 1e-2, (n, 3))
        fields = {"id": np.arange(n) + 10 * k, "radius": rng.uniform(1e-4, 1e-3, n),
                  "T_mean": rng.uniform(300, 900, n), "conversion": rng.uniform(0, 1, (n, 2))}
        series.write(0.5 * k, x, fields)
        written.append((x, fields))
    frames = read_series(series.index)
    assert [f[0] for f in frames] == [0.0, 0.5, 1.0]
    for (x, fields), (_, points, data, cells) in zip(written, frames, strict=True):
        np.testing.assert_array_equal(points, x)
        assert cells == x.shape[0]                     # one vertex cell per particle
        for key, value in fields.items():
            np.testing.assert_array_equal(data[key], value)
    assert not list(series.directory.glob("*.tmp"))


def test_a_field_of_the_wrong_length_is_refused_naming_it(tmp_path):
    with pytest.raises(ValueError, match="field 'radius': expected 4 rows"):
        VtkSeries(tmp_path).write(0.0, np.zeros((4, 3)), {"radius": np.ones(3)})


@pytest.mark.integration
def test_mock_dem_writes_a_series_paraview_reads(server, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="parscale")
    add_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "out"
    args = parser.parse_args(["mock-dem", "--server", server.address, "--particles", "40",
                              "--steps", "200", "--couple-every", "10", "--ranks", "2",
                              "--insert", "5@1e-4", "--out", str(out), "--quiet",
                              "--fraction", "0.15", "--no-plot", "--vtk-every", "5"])
    assert run(args) == 0
    assert "paraview: " in capsys.readouterr().out
    frames = read_series(out / "paraview" / "particles.pvd")
    assert len(frames) == 5                            # couplings 0, 5, 10, 15, 20 of 20
    final = np.load(out / "mock_dem.npz")
    t, points, data, _ = frames[-1]
    assert t == pytest.approx(final["time"][-1])
    assert data["id"].tolist() == final["final_ids"].tolist()
    np.testing.assert_array_equal(data["T_surface"], final["final_T_surface"])
    np.testing.assert_array_equal(data["T_mean"], final["final_T_mean"])
    assert set(data) >= {"radius", "T_centre", "velocity", "rank"} and points.shape[1] == 3
    assert frames[0][2]["id"].size == 40 and data["id"].size == 45
