import numpy as np
import pytest
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.grid import SphericalGrid
from parscale.server.scene import Scene

from tests.support.scenes import make_scene

BASE = {
    "grid": {"nodes": 10},
    "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
}


def scene_error(data) -> ParscaleError:
    with pytest.raises(ParscaleError) as info:
        Scene.from_dict(data)
    assert info.value.code == ErrorCode.CONFIG
    return info.value


def test_grid_geometry_is_exact():
    g = SphericalGrid(7)
    assert g.xi[0] == 0 and g.xi[-1] == 1
    assert g.volume.sum() == pytest.approx(4 / 3 * np.pi, rel=1e-15)
    assert g.face_area == pytest.approx(4 * np.pi * ((g.xi[:-1] + g.xi[1:]) / 2) ** 2)


def test_unknown_key_suggests_close_match():
    err = scene_error({**BASE, "material": {**BASE["material"], "conductivty": 2.0}})
    assert err.field == "material.conductivty"
    assert "conductivity" in err.message


def test_missing_key_names_full_path():
    err = scene_error({"grid": {"nodes": 10}, "material": {"density": 1.0, "heat_capacity": 1.0}})
    assert err.field == "material.conductivity"
    assert "missing" in err.message


@pytest.mark.parametrize(
    "patch, field",
    [
        ({"grid": {"nodes": 1}}, "grid.nodes"),
        ({"grid": {"nodes": 10.5}}, "grid.nodes"),
        (
            {"material": {"density": -1.0, "heat_capacity": 1.0, "conductivity": 1.0}},
            "material.density",
        ),
        ({"boundary": {"kind": "robin"}}, "boundary.kind"),
        ({"boundary": {"h_fluid": -3.0}}, "boundary.h_fluid"),
        ({"boundary": {"kind": "dirichlet", "h_fluid": 3.0}}, "boundary.h_fluid"),
        ({"solver": {"integrator": "rk4"}}, "solver.integrator"),
        ({"topping": 1}, "topping"),
    ],
)
def test_bad_values_name_their_key(patch, field):
    assert scene_error({**BASE, **patch}).field == field


def test_exact_refused_for_radiation():
    err = scene_error(
        {
            **BASE,
            "material": {**BASE["material"], "emissivity": 0.5},
            "solver": {"integrator": "exact"},
        }
    )
    assert err.field == "solver.integrator"


def test_porous_phases_are_volume_averaged():
    phases = {
        "solid": {"fraction": 0.8, "density": 2000.0, "heat_capacity": 800.0, "conductivity": 2.0},
        "gas": {"fraction": 0.2, "density": 1.0, "heat_capacity": 1000.0, "conductivity": 0.05},
    }
    scene = Scene.from_dict({"grid": {"nodes": 5}, "material": {"phases": phases}})
    m = scene.material
    assert m.conductivity == pytest.approx(0.8 * 2.0 + 0.2 * 0.05)
    assert m.density == pytest.approx(1600.2)
    assert m.volumetric_heat_capacity == pytest.approx(0.8 * 2000 * 800 + 0.2 * 1000)
    bad = {**phases, "gas": {**phases["gas"], "fraction": 0.3}}
    err = scene_error({"grid": {"nodes": 5}, "material": {"phases": bad}})
    assert "sum to 1" in err.message


def test_defaults_and_linearity():
    s = make_scene()
    assert s.boundary.kind == "flux" and s.is_linear
    assert set(s.boundary.fields) >= {"T_fluid", "h_fluid", "Q_contact", "T_reset"}
    assert not make_scene(emissivity=0.3).is_linear
    assert make_scene(kind="dirichlet").boundary.fields == (
        "T_wall",
        "q_source",
        "T_reset",
        "radius",
    )
