"""The surface heat law is written once (models/heat.py) and every heat integrator uses it.

``SurfaceTerms`` is checked against the law written out independently here, in both
surface kinds, with and without radiation; ``surface_flow`` and the node-major model
against it. Then a made-up heat-flow field, declared as the field table declares one
(``role="heat_flow"``) plus its default, must reach every heat integrator: each changes
the stored energy by exactly ``Q_test dt``.
"""

import numpy as np
import pytest
from parscale.protocol import fields
from parscale.server.models import heat
from parscale.server.models.heat import HeatConduction
from parscale.server.models.material import STEFAN_BOLTZMANN
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.scenes import make_scene

#: Round-off of a sum of a few terms of size ``scale``.
ROUND_OFF = 1e-13


def random_data(model: HeatConduction, n: int, rng) -> tuple:
    m = model.n_nodes
    radius = rng.uniform(1e-4, 5e-3, n)
    T = rng.uniform(300.0, 1200.0, (n, m))
    bc = {
        "T_fluid": rng.uniform(250.0, 1500.0, n),
        "h_fluid": rng.uniform(0.0, 500.0, n),
        "Q_contact": rng.normal(0.0, 0.05, n),
        "Q_imposed": rng.normal(0.0, 0.05, n),
        "T_radiation": rng.uniform(250.0, 1500.0, n),
        "q_source": rng.uniform(0.0, 1e6, n),
        "T_wall": T[:, -1],
    }
    return radius, T, bc


def written_out(model: HeatConduction, T, radius, bc) -> tuple[np.ndarray, np.ndarray]:
    """The surface flow (W) and the size of its largest term, from the module docstring."""
    Ts = T[:, -1]
    if model.dirichlet:
        lam = model.material.conductivity
        if model.conductivity_law is not None:
            lam = 0.5 * (model.conductivity_law(T[:, -2]) + model.conductivity_law(Ts))
        g = lam * radius * model.grid.face_area[-1] / np.atleast_1d(model.grid.dxi)[-1]
        source = radius**3 * model.grid.volume[-1] * bc["q_source"]
        return g * (Ts - T[:, -2]) - source, np.abs(g * Ts) + np.abs(source)
    area = 4.0 * np.pi * radius**2
    q = area * bc["h_fluid"] * (bc["T_fluid"] - Ts) + bc["Q_contact"] + bc["Q_imposed"]
    scale = (
        area * bc["h_fluid"] * np.maximum(bc["T_fluid"], Ts)
        + np.abs(bc["Q_contact"])
        + np.abs(bc["Q_imposed"])
    )
    if model.radiates:
        es = model.material.emissivity * STEFAN_BOLTZMANN * area
        q += es * (bc["T_radiation"] ** 4 - Ts**4)
        scale += es * np.maximum(bc["T_radiation"], Ts) ** 4
    return q, scale


SURFACES = [
    ("flux", 0.0, False),
    ("flux", 0.8, False),
    ("dirichlet", 0.0, False),
    ("flux", 0.8, True),
    ("dirichlet", 0.0, True),
]


@pytest.mark.parametrize(("kind", "emissivity", "law"), SURFACES)
def test_surface_terms_are_the_surface_law(kind, emissivity, law, rng):
    data = {
        "grid": {"nodes": 9, "scheme": "fv"},
        "material": {
            "density": 1000.0,
            "heat_capacity": 300.0,
            "conductivity": 1.3,
            "emissivity": emissivity,
        },
        "boundary": {"kind": kind},
        "solver": {"integrator": "cvode"},
    }
    if law:
        data["material"]["conductivity"] = {"polynomial": [1.0, 1e-3]}
    model = ParticleSystem(Scene.from_dict(data)).model
    assert model.radiates == (emissivity > 0 and kind == "flux")
    radius, T, bc = random_data(model, 200, rng)
    expected, scale = written_out(model, T, radius, bc)
    terms = model.surface_terms(radius, bc)
    assert (terms.rad is not None) == model.radiates
    if kind == "flux":
        np.testing.assert_allclose(terms.hA, 4 * np.pi * radius**2 * bc["h_fluid"], rtol=ROUND_OFF)
        got = terms.flow(T[:, -1])
        # the slope is the derivative of the flow
        d = 1e-3
        slope = (terms.flow(T[:, -1] + d) - terms.flow(T[:, -1] - d)) / (2 * d)
        np.testing.assert_allclose(
            terms.slope(T[:, -1]), slope, rtol=1e-6, atol=1e-9 * np.abs(terms.hA).max()
        )
    else:
        assert terms.hA is None and terms.rad is None
        lam_f = model.material.conductivity
        if model.conductivity_law is not None:
            lam = model.conductivity_law(T[:, -2:])
            lam_f = 0.5 * (lam[:, 0] + lam[:, 1])
        got = terms.q_const + terms.face * lam_f * (T[:, -1] - T[:, -2])
    assert np.all(np.abs(got - expected) <= ROUND_OFF * scale)
    assert np.all(np.abs(model.surface_flow(T, radius, bc) - expected) <= ROUND_OFF * scale)
    # the node-major model (ros2's) evaluates the same law
    nm = model.node_major()
    m, n = T.T.shape
    w = {
        "dT": np.empty((m - 1, n)),
        "S": np.empty((m - 1, n)),
        "F": np.empty((m - 1, n)),
        "lam": np.empty((m, n)),
    }
    Tt = T.T.copy()
    q = nm.surface_flow(Tt, nm.flows(Tt, w), nm.prepare(radius, bc))
    assert np.all(np.abs(q - expected) <= ROUND_OFF * scale)
    # the exact propagator's input: q_const of a flux scene without radiation
    if kind == "flux" and not model.radiates:
        out = np.empty_like(radius)
        u = model.surface_input(radius, bc, out=out)
        assert u is out
        np.testing.assert_allclose(u, terms.q_const, rtol=ROUND_OFF)


def test_heat_flows_come_from_the_field_table():
    assert fields.HEAT_FLOWS == ("Q_contact", "Q_imposed")
    assert all(fields.BOUNDARY_FIELDS[f].role == "heat_flow" for f in fields.HEAT_FLOWS)
    assert all(
        f.unit == "W" and f.shape == "n"
        for f in fields.BOUNDARY_FIELDS.values()
        if f.role == "heat_flow"
    )


# -- a new heat flow reaches every integrator -------------------------------------------------
@pytest.fixture
def q_test(monkeypatch):
    """A made-up boundary heat flow ``Q_test``: one field-table line (its default 0 W)."""
    field = fields.Field(
        "Q_test",
        "W",
        "n",
        "a made-up heat flow, + into the particle",
        role="heat_flow",
        surfaces=("flux",),
    )
    monkeypatch.setitem(fields.BOUNDARY_FIELDS, field.name, field)  # the one table line
    flows = tuple(f.name for f in fields.BOUNDARY_FIELDS.values() if f.role == "heat_flow")
    for module in (fields, heat):  # (derived from the table as the modules load)
        monkeypatch.setattr(module, "HEAT_FLOWS", flows)
    return field.name


POROUS = {
    "grid": {"nodes": 8, "scheme": "fv"},
    "material": {"density": 1200.0, "heat_capacity": 1000.0, "conductivity": 0.8},
    "boundary": {"T_fluid": 700.0, "h_fluid": 0.0},
    "pores": {"porosity": 0.4, "tortuosity": 2.0},
    "species": {
        "A": {"phase": "gas", "diffusivity": 2e-5, "c_fluid": 0.01, "k_mass": 0.0, "initial": 0.01},
        "S": {"phase": "solid", "initial": 10.0},
    },
    "reactions": [{"stoichiometry": {"A": -1.0, "S": -1.0}, "A": 1e-12}],
}

#: (name, scene): each heat integrator, and auto's paths (exact; lump and skip with an
#: accuracy target), with no heat input but Q_test (h = 0, no radiation, no source).
CASES = [
    ("exact", lambda: make_scene(8, integrator="exact", h_fluid=0.0, T_fluid=700.0)),
    ("cvode", lambda: make_scene(8, integrator="cvode", h_fluid=0.0, T_fluid=700.0)),
    ("ros2", lambda: make_scene(8, integrator="ros2", h_fluid=0.0, T_fluid=700.0)),
    ("lumped", lambda: make_scene(8, integrator="lumped", h_fluid=0.0, T_fluid=700.0)),
    ("auto", lambda: make_scene(8, integrator="auto", h_fluid=0.0, T_fluid=700.0)),
    (
        "auto-accuracy",
        lambda: Scene.from_dict(
            {
                "grid": {"nodes": 8, "scheme": "fv"},
                "boundary": {"h_fluid": 0.0, "T_fluid": 700.0},
                "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
                "solver": {"accuracy": 0.5},
            }
        ),
    ),
    (
        "porous-rosenbrock",
        lambda: Scene.from_dict({**POROUS, "solver": {"integrator": "rosenbrock", "rtol": 1e-6}}),
    ),
    (
        "porous-cvode",
        lambda: Scene.from_dict({**POROUS, "solver": {"integrator": "cvode", "rtol": 1e-6}}),
    ),
]


@pytest.mark.parametrize(("name", "make"), CASES, ids=[c[0] for c in CASES])
def test_a_new_heat_flow_reaches_every_integrator(q_test, name, make):
    system = ParticleSystem(make())
    n, dt = 6, 1e-2
    ids = np.arange(n)
    system.add(ids, np.linspace(2e-4, 2e-3, n), 700.0)  # at rest: T = T_fluid
    E0 = system.outputs(ids, ["energy"])["energy"]
    q = np.linspace(-1e-3, 2e-3, n)
    total = np.zeros(n)
    for k in range(5):
        res = system.advance(ids, dt, {q_test: q * (1 + 0.3 * k)}, outputs=["Q_surface"])
        assert res.ok.all(), res.report.messages
        total += q * (1 + 0.3 * k) * dt
        np.testing.assert_allclose(
            res.outputs["Q_surface"], q * (1 + 0.3 * k), rtol=1e-10, atol=1e-10 * np.abs(q).max()
        )
    dE = system.outputs(ids, ["energy"])["energy"] - E0
    assert np.abs(dE - total).max() <= 1e-10 * np.abs(total).max(), (
        name,
        res.report.methods,
        np.abs(dE - total).max() / np.abs(total).max(),
    )
