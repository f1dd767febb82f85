"""Stand-alone runs through the real command line."""

import subprocess
import sys

import numpy as np
import pytest
from parscale.protocol.errors import ParscaleError
from parscale.server.case import BoundaryTable, Case, example_path

from tests.support.analytic import robin_sphere

pytestmark = pytest.mark.integration

CLI = [sys.executable, "-m", "parscale.server.cli"]


def test_help_explains_commands():
    out = subprocess.run([*CLI, "--help"], capture_output=True, text=True, check=True).stdout
    assert "run" in out and "examples" in out
    out = subprocess.run([*CLI, "run", "--help"], capture_output=True, text=True, check=True).stdout
    assert "results.npz" in out and "--example" in out


def test_run_example_writes_results(tmp_path):
    out_dir = tmp_path / "res"
    proc = subprocess.run(
        [*CLI, "run", "--example", "cooled_sphere", "--out", str(out_dir), "--no-plot"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    assert "100.0%" in proc.stderr  # progress reached the end
    assert "integrator: auto, used: exact" in proc.stdout
    r = np.load(out_dir / "results.npz")
    n_t, M = 5, 12  # the example writes out the default grid of a heat scene: spectral 12
    assert r["times"].tolist() == [0.0, 2.0, 5.0, 8.0, 10.0]
    assert r["T"].shape == (n_t, 1, M) and r["xi"].shape == (M,)
    for k in ("T_mean", "T_surface", "T_centre", "Q_surface"):
        assert r[k].shape == (n_t, 1)
    ref = robin_sphere(
        r["xi"], r["times"][1:], radius=5e-3, diffusivity=1 / 3e5, biot=0.5, T0=800.0, T_env=300.0
    )
    assert np.abs(r["T"][1:, 0] - ref).max() < 5e-3  # 1e-5 of the 500 K span
    np.testing.assert_allclose(r["T_surface"], r["T"][:, :, -1])
    assert (out_dir / "summary.txt").read_text().startswith("parscale stand-alone run")


def test_examples_all_run(tmp_path):
    for name in ("three_phase", "heated_bed"):
        proc = subprocess.run(
            [*CLI, "run", "--example", name, "--out", str(tmp_path / name), "--quiet"],
            capture_output=True,
            text=True,
        )
        assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "heated_bed" / "plot.png").stat().st_size > 1000


def test_reaction_example_reproduces_wen(tmp_path):
    """The built-in Wen example: conversion against Wen's pseudo-steady table (2e-3)."""
    out = tmp_path / "wen"
    proc = subprocess.run(
        [*CLI, "run", "--example", "wen_reaction", "--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    res = np.load(out / "results.npz")
    assert list(res["species"]) == ["A", "S"] and res["c"].shape == (13, 1, 18, 2)
    wen = [0.12825, 0.25647, 0.38469, 0.51291, 0.64111, 0.76933, 0.89482, 0.96980, 0.99762]
    assert np.abs(res["conversion"][1:10, 0, 0] - wen).max() < 2e-3
    assert "X_S" in (out / "summary.txt").read_text()
    assert (out / "plot.png").stat().st_size > 1000


def test_bad_case_gives_named_error_and_exit_code(tmp_path):
    case = tmp_path / "bad.toml"
    case.write_text(example_path("cooled_sphere").read_text().replace("h_fluid", "h_fluidd"))
    proc = subprocess.run(
        [*CLI, "run", str(case), "--out", str(tmp_path / "o")], capture_output=True, text=True
    )
    assert proc.returncode == 2
    assert "boundary.h_fluidd" in proc.stderr and "h_fluid" in proc.stderr
    proc = subprocess.run([*CLI, "run", "--example", "nope"], capture_output=True, text=True)
    assert proc.returncode == 2 and "cooled_sphere" in proc.stderr


def base_case(**time):
    return {
        "scene": {
            "grid": {"nodes": 6},
            "material": {"density": 1.0, "heat_capacity": 1.0, "conductivity": 1.0},
        },
        "particles": {"count": 2, "radius": 1e-3, "T_initial": [300.0, 310.0]},
        "time": {"end": 1.0, "dt": 0.1, **time},
    }


def test_output_times_off_the_grid_are_accepted():
    c = Case.from_dict(base_case(output=[0.25]))  # refused before issue #25
    assert c.times.tolist() == [0.0, 0.25, 1.0] and c.output_steps.tolist() == [0, 2, 10]
    c = Case.from_dict(base_case(output_every=0.5))
    assert c.output_steps.tolist() == [0, 5, 10]


def test_boundary_tables_are_evaluated_mid_step():
    data = base_case()
    data["boundary"] = {
        "T_fluid": {"t": [0.0, 1.0], "value": [300.0, 400.0]},
        "h_fluid": [1.0, 2.0],
    }
    c = Case.from_dict(data)
    assert isinstance(c.boundary["T_fluid"], BoundaryTable)
    assert c.boundary_at(0.2)["T_fluid"] == pytest.approx(325.0)
    assert c.boundary_at(5.0)["T_fluid"] == 400.0  # held beyond the table
    np.testing.assert_array_equal(c.boundary_at(0.0)["h_fluid"], [1.0, 2.0])
    data["boundary"] = {"h_fluid": [1.0]}
    with pytest.raises(ParscaleError) as info:
        Case.from_dict(data)
    assert info.value.field == "boundary.h_fluid" and "2 values" in info.value.message
