"""Stand-alone runs streamed to HDF5: layout, equality with results.npz, bounded memory.

Needs the ``io`` extra (h5py): CI installs ``.[test,io]``.
"""

import json
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
from parscale.protocol.errors import ParscaleError
from parscale.server.case import Case, example_path, run_case

CASE = """
[scene.grid]
nodes = {nodes}
[scene.material]
density = 1000.0
heat_capacity = 300.0
conductivity = 1.0
[scene.boundary]
T_fluid = 300.0
h_fluid = 100.0
[scene.solver]
integrator = "exact"
[particles]
count = {count}
radius = 5e-3
T_initial = 800.0
[time]
end = {end}
dt = 1e-2
output_every = 1e-2
[boundary]
h_fluid = {{ t = [0.0, 1.0], value = [50.0, 150.0] }}
[output]
{output}
"""


def write_case(tmp_path, *, count=7, nodes=12, end=0.5, output="", name="case.toml"):
    path = tmp_path / name
    path.write_text(CASE.format(count=count, nodes=nodes, end=end, output=output))
    return path


def test_hdf5_layout_units_and_values_equal_the_npz_run(tmp_path):
    path = write_case(tmp_path, output="profiles = [1, 4, 6]\nprofile_every = 10")
    case = Case.from_file(path)
    npz = run_case(case, tmp_path / "npz", fmt="npz")
    preview = run_case(case, tmp_path / "h5", fmt="hdf5")
    assert not (tmp_path / "h5" / "results.npz").exists()
    with h5py.File(tmp_path / "h5" / "results.h5", "r") as f:
        assert f.attrs["complete"] == 1
        n_t = 51
        assert f["times"].shape == (n_t,) and f["times"].attrs["unit"] == "s"
        for k in ("T_mean", "T_surface", "T_centre", "Q_surface"):
            assert f[k].shape == (n_t, 7) and f[k].chunks[0] == 1
            assert f[k].compression == "gzip" and f[k].shuffle
            np.testing.assert_array_equal(f[k][:], npz[k])  # the same numbers, bit for bit
        assert f["Q_surface"].attrs["unit"] == "W" and f["T_mean"].attrs["unit"] == "K"
        assert f["profiles/ids"][:].tolist() == [1, 4, 6]
        np.testing.assert_array_equal(f["profiles/times"][:], npz["times"][::10])
        assert f["profiles/T"].shape == (6, 3, 12) and f["profiles/T"].attrs["unit"] == "K"
        np.testing.assert_array_equal(f["profiles/T"][:], npz["T"])
    assert npz["T"].shape == (6, 3, 12) and npz["profile_ids"].tolist() == [1, 4, 6]
    # the preview (what the plot and the caller get) is the first particles' results
    np.testing.assert_array_equal(preview["T_mean"], npz["T_mean"][:, :6])
    assert "results.h5" in (tmp_path / "h5" / "summary.txt").read_text()


def test_reactive_case_streams_concentrations_and_species(tmp_path):
    case = Case.from_file(example_path("wen_reaction"))
    case = Case(
        case.scene,
        case.ids,
        case.radius,
        case.T_initial,
        1.0,
        case.dt,
        np.array([0, 50, 100]),
        case.boundary,
        case.output,
    )
    npz = run_case(case, tmp_path / "npz", fmt="npz")
    run_case(case, tmp_path / "h5", fmt="hdf5")
    with h5py.File(tmp_path / "h5" / "results.h5", "r") as f:
        assert [s.decode() for s in f["species"][:]] == ["A", "S"]
        assert f["profiles/c"].shape == (3, 1, 18, 2)
        assert f["profiles/c"].attrs["unit"] == "kmol/m^3"
        np.testing.assert_array_equal(f["profiles/c"][:], npz["c"])
        np.testing.assert_array_equal(f["conversion"][:], npz["conversion"])


def test_output_table_is_validated_naming_the_key(tmp_path):
    for output, key in (
        ('format = "csv"', "output.format"),
        ("profiles = [99]", "output.profiles"),
        ("profile_every = 0", "output.profile_every"),
        ("profils = [1]", "output.profils"),
    ):
        with pytest.raises(ParscaleError) as err:
            Case.from_file(write_case(tmp_path, output=output))
        assert err.value.field == key, (output, err.value)


def test_auto_keeps_npz_for_small_runs(tmp_path):
    run_case(Case.from_file(write_case(tmp_path)), tmp_path / "out")
    assert (tmp_path / "out" / "results.npz").exists()


PEAK = """
import json, resource, sys
from parscale.server.allocator import retain_freed_memory
from parscale.server.case import Case, run_case
retain_freed_memory()
run_case(Case.from_file(sys.argv[1]), sys.argv[2])
print(json.dumps(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))   # kB
"""


@pytest.mark.slow
def test_peak_memory_of_a_streamed_run_does_not_grow_with_the_outputs(tmp_path):
    """5 000 particles, 500 against 1 500 outputs: an in-memory record of the 1 000 more
    outputs would take 1000 x 5000 x 4 x 8 B = 153 MiB; the streamed run's peak grows by
    less than 8 MiB. HDF5's chunk and metadata caches fill over the first few hundred
    outputs (from 122 to 144 MiB here, then flat), hence not fewer; for 1e5 particles and
    1000 outputs see docs/outputs.md."""
    n, peaks = 5_000, {}
    for k in (500, 1500):
        output = f'format = "hdf5"\nprofiles = [{", ".join(map(str, range(0, n, 50)))}]'
        path = write_case(
            tmp_path, count=n, nodes=20, end=k * 1e-2, output=output, name=f"c{k}.toml"
        )
        proc = subprocess.run(
            [sys.executable, "-c", textwrap.dedent(PEAK), str(path), str(tmp_path / f"o{k}")],
            capture_output=True,
            text=True,
            check=True,
        )
        peaks[k] = json.loads(proc.stdout.splitlines()[-1]) / 1024  # MiB
        with h5py.File(tmp_path / f"o{k}" / "results.h5", "r") as f:
            assert f["T_mean"].shape == (k + 1, n) and f["profiles/T"].shape == (k + 1, 100, 20)
    grown = peaks[1500] - peaks[500]
    in_memory = 1000 * n * 4 * 8 / 2**20
    print(f"peak RSS {peaks} MiB; grown {grown:.1f} MiB (in memory: {in_memory:.0f} MiB)")
    assert grown < 8.0, peaks
