"""The mock DEM as a real client of a real server: energy balance, migration, lumped limit.

Every coupled test runs ``parscale serve`` in a subprocess (tests.support.server.ServerProcess /
SceneServer) and talks to it over loopback ZeroMQ through parscale.client.Client.
"""

import argparse

import numpy as np
import pytest
from parscale.client import Client
from parscale.client.coupling import Coupling
from parscale.client.mock_dem import Box, ContactLaw, MockDEM
from parscale.client.mock_dem_cli import add_parser, run

from tests.support.server import SceneServer

pytestmark = pytest.mark.integration

# -- the DEM alone ---------------------------------------------------------------------


def two_spheres(d, r1=1e-3, r2=0.6e-3, area="overlap"):
    dem = MockDEM(
        Box((0.02, 0.02, 0.02)), dt=1e-6, density=2500.0, contact=ContactLaw(area=area), frozen=True
    )
    dem.insert(
        [[0.01, 0.01, 0.01], [0.01 + d, 0.01, 0.01]],
        [r1, r2],
        T=[900.0, 300.0],
        conductivity=[2.0, 0.5],
    )
    return dem


def test_contact_law_is_the_liggghts_one():
    r1, r2, delta = 1e-3, 0.6e-3, 4e-6
    d = r1 + r2 - delta
    dem = two_spheres(d)
    c = dem.contacts()
    assert c.count == 1 and c.overlap[0] == pytest.approx(delta, rel=1e-9)
    # LIGGGHTS-PUBLIC fix_heat_gran_conduction.cpp, contact_area overlap
    area = -np.pi / 4 * (d - r1 - r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2) / d**2
    a2_circle = r1**2 - ((d**2 + r1**2 - r2**2) / (2 * d)) ** 2  # intersection circle
    assert c.area[0] == pytest.approx(area, rel=1e-12)
    assert c.area[0] == pytest.approx(np.pi * a2_circle, rel=1e-9)
    r_eff = r1 * r2 / (r1 + r2)
    assert c.area[0] == pytest.approx(2 * np.pi * r_eff * delta, rel=1e-2)  # small overlap
    q = (300.0 - 900.0) * 4 * 2.0 * 0.5 / 2.5 * np.sqrt(area)
    np.testing.assert_allclose(dem.contact_heat(), [q, -q], rtol=1e-12)
    hertz = two_spheres(d, area="hertz").contacts()
    assert hertz.area[0] == pytest.approx(np.pi * r_eff * delta, rel=1e-12)
    assert two_spheres(r1 + r2 + 1e-7).contacts().count == 0


def test_contact_flows_cancel_and_momentum_is_kept(rng):
    L = 12e-3
    dem = MockDEM(Box((L, L, L)), dt=5e-6, density=2500.0, seed=3)
    dem.fill(
        120,
        [0.8e-3, 1e-3],
        speed=0.3,
        velocity=(0.5, 0, 0),
        T=rng.uniform(300, 900, 120),
        conductivity=rng.uniform(0.5, 5, 120),
    )
    p0 = (dem.mass[:, None] * dem.v).sum(axis=0)
    worst, contacts = 0.0, 0
    for _ in range(400):
        dem.step()
        q = dem.Q_contact
        contacts += dem.contacts().count
        if np.abs(q).sum():
            worst = max(worst, abs(q.sum()) / np.abs(q).sum())
    assert contacts > 400 and worst < 1e-14
    p1 = (dem.mass[:, None] * dem.v).sum(axis=0)
    np.testing.assert_allclose(p1, p0, atol=1e-13 * np.abs(dem.mass[:, None] * dem.v).sum())


def test_restitution_and_settled_bed():
    dem = MockDEM(
        Box((0.02, 0.02, 0.02)),
        dt=4e-6,
        density=2500.0,
        contact=ContactLaw(stiffness=2000.0, restitution=0.5),
    )
    dem.insert([[0.009, 0.01, 0.01], [0.011, 0.01, 0.01]], 0.9e-3, v=[[0.1, 0, 0], [-0.1, 0, 0]])
    for _ in range(400):
        dem.step()
    e = (dem.v[1, 0] - dem.v[0, 0]) / 0.2
    assert 0.5 <= e < 0.56  # linear spring-dashpot; the no-tension cut adds a little
    L = 8.2e-3  # a bed falls onto the floor and comes to rest
    bed = MockDEM(
        Box((L, L, 3 * L), (True, True, False)),
        dt=1.5e-5,
        density=2500.0,
        contact=ContactLaw(restitution=0.2),
        gravity=(0, 0, -9.81),
        seed=1,
    )
    bed.fill(32, 1e-3, region=((0, 0, 0), (L, L, 0.6 * L)))
    z0 = bed.x[:, 2].mean()
    for _ in range(1500):
        bed.step()
    assert bed.x[:, 2].min() > 0.95e-3 and bed.x[:, 2].mean() < z0
    kinetic = 0.5 * (bed.mass[:, None] * bed.v**2).sum()
    released = (bed.mass * 9.81 * (z0 - bed.x[:, 2])).sum()
    assert kinetic < 0.25 * released  # the dashpots dissipated it
    assert bed.contacts().count >= 10  # a bed, not a gas


def test_insertion_and_removal_keep_ids_global():
    L = 10e-3
    dem = MockDEM(
        Box((L, L, L)), dt=1e-5, density=2500.0, keep=((0, 0, 0), (0.9 * L, L, L)), seed=5
    )
    dem.fill(30, 1e-3, region=((0, 0, 0), (0.9 * L, L, L)), velocity=(1.0, 0, 0))
    dem.schedule_insert(dem.time + 10 * dem.dt, 5, 1e-3)
    dem.schedule_remove(dem.time + 20 * dem.dt, ids=[0, 1])
    assert [e.kind for e in dem.pop_events()] == ["insert"]
    seen, events = set(dem.ids.tolist()), []
    for _ in range(100):
        events += dem.step()
    inserted = np.concatenate([e.ids for e in events if e.kind == "insert"])
    removed = np.concatenate([e.ids for e in events if e.kind == "remove"])
    assert inserted.size == 5 and not seen & set(inserted.tolist())
    assert {0, 1} <= set(removed.tolist()) and removed.size > 2  # and some left the region
    assert np.array_equal(np.sort(dem.ids), np.setdiff1d(np.arange(35), removed))
    assert (dem.x[:, 0] < 0.9 * L).all()


# -- coupled to a real server ---------------------------------------------------------


def moving_box(n=80, L=10.5e-3, drift=0.3, seed=7, **kw):
    """A dense periodic granular gas, radii 0.8/1.0 mm, hot and cold particles."""
    rng = np.random.default_rng(seed)
    dem = MockDEM(Box((L, L, L)), dt=5e-6, density=2500.0, seed=seed, **kw)
    dem.fill(
        n,
        [0.8e-3, 1e-3],
        velocity=(drift, 0, 0),
        speed=0.3,
        T=rng.choice([350.0, 900.0], n),
        conductivity=1.0,
        T_fluid=300.0,
        h_fluid=rng.choice([10.0, 40.0], n),
    )
    return dem


def test_energy_balance_closes_with_insertion_and_removal(server):
    """Stored-energy change (server 'energy') = integrated convective + contact heat."""
    L = 10.5e-3
    dem = moving_box(L=L, keep=((0, 0, 0), (0.95 * L, L, L)))
    dt = dem.dt
    dem.schedule_insert(
        23.2 * dt, 6, 0.8e-3, T=500.0, conductivity=1.0, T_fluid=300.0, h_fluid=100.0
    )  # mid coupling interval
    dem.schedule_remove(311.6 * dt, count=7)  # mid coupling interval too
    with Client(server.address) as c:
        coupling = Coupling(dem, [c], couple_every=7)
        history = coupling.run(600)
        ids = dem.ids
        final = c.get(ids, ["energy", "time"])
        assert c.stats()["particles"] == dem.n
    h = history.arrays()
    removed = np.concatenate([r["ids"] for r in coupling.removed])
    assert dem.next_id > 80 and removed.size > 7  # inserted; removed on time and by region
    # the stored energy asked from the server now, independently of the records
    stored = final["energy"].sum()
    assert stored == pytest.approx(h["energy"][-1], rel=1e-14)
    np.testing.assert_allclose(final["time"], dem.time, rtol=1e-13)
    dE = stored - h["energy_added"][-1] + h["energy_removed"][-1]
    heat = h["heat_convective"][-1] + h["heat_contact"][-1]
    # README: 1.4e-11 measured (with insertion, removal and migration); asserted 1e-10
    assert abs(dE - heat) <= 1e-10 * abs(dE), (dE, heat, abs(dE - heat) / abs(dE))
    # contact parts sum to zero; they are not negligible, so the check has teeth
    assert abs(h["heat_contact"][-1]) <= 1e-12 * h["heat_contact_abs"][-1]
    assert h["heat_contact_abs"][-1] > 0.05 * abs(h["heat_convective"][-1])
    b = history.balance()
    print(
        f"closure {b['relative']:.1e} of dE = {dE:.4e} J; contact sum "
        f"{b['contact_relative']:.1e} of the contact flows "
        f"({h['heat_contact_abs'][-1] / abs(h['heat_convective'][-1]):.2f} of convection)"
    )
    assert b["relative"] <= 1e-9 and b["contact_relative"] <= 1e-12
    # the balance closes at every coupling step, not only at the end
    change = h["energy"] - h["energy_added"] + h["energy_removed"]
    residual = change - h["heat_convective"] - h["heat_contact"]
    assert np.abs(residual).max() <= 1e-9 * np.abs(change).max()


class RecordingClient(Client):
    """A Client that logs which ids it stepped, from which time, by how much."""

    def __init__(self, *args, log, rank, **kw):
        super().__init__(*args, **kw)
        self.log, self.rank = log, rank

    def step(self, t, dt, ids, **kw):
        self.log.append((self.rank, float(t), float(dt), np.array(ids)))
        return super().step(t, dt, ids, **kw)

    def step_start(self, t, dt, ids, **kw):  # what the coupling driver calls
        self.log.append((self.rank, float(t), float(dt), np.array(ids)))
        return super().step_start(t, dt, ids, **kw)


def test_migrating_particles_are_never_lost_or_stepped_twice(server):
    """3 ranks (x-slabs), drift across them, insertion and removal mid-interval."""
    dem = moving_box(drift=1.5)
    dt = dem.dt
    dem.schedule_insert(101.3 * dt, 6, 0.8e-3, T=500.0, T_fluid=300.0, h_fluid=100.0)
    dem.schedule_remove(402.7 * dt, count=9)
    log = []
    clients = [RecordingClient(server.address, log=log, rank=r, name=f"rank{r}") for r in range(3)]
    try:
        coupling = Coupling(dem, clients, couple_every=10)
        coupling.run(1203)  # the last coupling is shorter
        got = clients[0].get(dem.ids, ["time"])["time"]
        held = clients[1].stats()["particles"]
    finally:
        for c in clients:
            c.close()
    t_end = dem.time
    t_insert = dem.array("t_insert")
    assert np.unique(t_insert).size == 2  # initial and one insertion time
    # the server's own clock of every particle, and the time each was integrated over
    np.testing.assert_allclose(got, t_end, rtol=1e-12)
    np.testing.assert_allclose(dem.array("stepped"), t_end - t_insert, rtol=1e-10)
    assert held == dem.n
    # from the log of requests: per id, total dt sent, and the ranks that sent it
    all_ids = np.concatenate([e[3] for e in log])
    all_dt = np.concatenate([np.full(e[3].size, e[2]) for e in log])
    all_rank = np.concatenate([np.full(e[3].size, e[0]) for e in log])
    total = np.bincount(all_ids, all_dt, dem.next_id)
    np.testing.assert_allclose(total[dem.ids], t_end - t_insert, rtol=1e-10)
    for r in coupling.removed:
        np.testing.assert_allclose(r["server_time"], r["time"], rtol=1e-12)
        np.testing.assert_allclose(total[r["ids"]], r["time"] - r["t_insert"], rtol=1e-10)
    # within one request time an id is sent once, by one rank
    for t in np.unique([e[1] for e in log]):
        sent = np.concatenate([e[3] for e in log if e[1] == t])
        assert np.unique(sent).size == sent.size
    ranks_per_id = np.array([np.unique(all_rank[all_ids == i]).size for i in dem.ids])
    assert (ranks_per_id == 3).mean() > 0.5 and coupling.history.last()["migrations"] > 100


LUMPED_SCENE = """
[grid]
nodes = 12
[material]
density = {rho}
heat_capacity = {c}
conductivity = {lam}
[boundary]
T_fluid = 300.0
[solver]
integrator = "exact"
"""


def lattice_bed(R, overlap, n_side, seed):
    """A frozen periodic simple-cubic lattice, spacing 2R - overlap, jittered by overlap/5."""
    rng = np.random.default_rng(seed)
    spacing = 2 * R - overlap
    L = n_side * spacing
    g = (np.arange(n_side) + 0.5) * spacing
    x = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    x += rng.uniform(-0.2, 0.2, x.shape) * overlap
    return x, L


def reference_conductances(x, R, L, lam):
    """Contact conductances of every pair, W/K, computed here from the LIGGGHTS law."""
    d = x[None, :, :] - x[:, None, :]
    d -= L * np.round(d / L)
    dist = np.sqrt((d**2).sum(-1))
    np.fill_diagonal(dist, np.inf)
    a2 = np.where(dist < 2 * R, R**2 - (dist / 2) ** 2, 0.0)  # equal spheres
    return 4 * lam * lam / (2 * lam) * np.sqrt(np.pi * a2)


def test_small_biot_limit_matches_an_independent_lumped_model(tmp_path):
    """Bi ~ 1e-3: the coupled run equals one ODE per particle on the same contact network.

    Lumped reference, integrated here: C dT/dt = h A (T_f - T) + sum_j G_ij (T_j - T),
    with the contact flows held over each coupling step (what the coupling does:
    contact heat is explicit in the coupling step) and the convection exact per step.
    Its error against the resolved particle is the Biot error, ~0.14 Bi of dT: the
    tolerance is 0.2 Bi dT (measured 0.045 Bi dT). With the Bi/5 correction
    (quasi-steady profile: T_s = T + Q R / (5 lam A)) what is left is O(Bi^2): the
    tolerance is Bi^2 dT (measured ~0.3 Bi^2 dT), which shows the difference is the
    intra-particle gradient and nothing else.
    """
    R, rho, c, lam, h, T_f = 1e-3, 1000.0, 100.0, 20.0, 10.0, 300.0
    srv = SceneServer(tmp_path, LUMPED_SCENE.format(rho=rho, c=c, lam=lam))
    try:
        x, L = lattice_bed(R, overlap=1e-10, n_side=4, seed=2)
        n = x.shape[0]
        T0 = np.random.default_rng(4).uniform(400.0, 900.0, n)
        dem = MockDEM(Box((L, L, L)), dt=2.5e-3, density=rho, frozen=True)
        dem.insert(x, R, T=T0, conductivity=lam, T_fluid=T_f, h_fluid=h)
        G = reference_conductances(dem.x, R, L, lam)
        with Client(srv.address) as client:
            assert client.scene["material"]["conductivity"] == lam
            coupling = Coupling(dem, [client], couple_every=8)
            coupling.start()
            T_server, times = [], []
            for _ in range(150):  # 3 s, coupling dt 0.02 s
                for _ in range(coupling.couple_every):
                    coupling.step()
                T_server.append(dem.array("T_mean").copy())
                times.append(dem.time)
    finally:
        srv.stop()
    C = rho * c * 4 / 3 * np.pi * R**3
    hA = h * 4 * np.pi * R**2
    bi = (hA + G.sum(axis=1)) * R / (lam * 4 * np.pi * R**2)  # surface conductance Biot
    assert 5e-4 < bi.min() and bi.max() < 2e-3 and (G > 0).sum() == 6 * n

    def lumped(corrected):
        # corrected: quasi-steady profile, T_s = T + beta Q_surface with beta = R/(5 lam A)
        # (the Bi/5 correction); contacts are driven by T_s, convection by h/(1 + Bi_h/5)
        beta = R / (5 * lam * 4 * np.pi * R**2) if corrected else 0.0
        hA_eff = hA / (1 + beta * hA)
        T, T_s, out = T0.copy(), T0.copy(), []
        for _ in times:
            q = G @ T_s - G.sum(axis=1) * T_s  # held over the step
            T_inf = T_f - beta * q + q / hA_eff
            T = T_inf + (T - T_inf) * np.exp(-hA_eff * 0.02 / C)
            T_s = (T + beta * hA * T_f + beta * q) / (1 + beta * hA)
            out.append(T.copy())
        return np.array(out)

    T_server = np.array(T_server)
    dT = np.abs(T0 - T_f).max()
    err = np.abs(T_server - lumped(False)).max()
    err_corrected = np.abs(T_server - lumped(True)).max()
    no_contacts = np.abs(lumped(False) - _without_contacts(T0, T_f, hA, C, times)).max()
    tol = 0.2 * bi.max() * dT
    print(
        f"Bi {bi.min():.2e}..{bi.max():.2e}, dT {dT:.0f} K: lumped error {err:.4f} K "
        f"= {err / (bi.max() * dT):.3f} Bi dT (tolerance {tol:.4f} K), Bi/5-corrected "
        f"{err_corrected:.2e} K, contacts change T by {no_contacts:.1f} K"
    )
    assert err <= tol, (err, tol, err / (bi.max() * dT))
    assert err_corrected <= bi.max() ** 2 * dT, (err_corrected, err)  # O(Bi^2) left
    assert no_contacts > 100 * tol  # the contact network matters


def _without_contacts(T0, T_f, hA, C, times):
    t = np.asarray(times)[:, None]
    return T_f + (T0 - T_f) * np.exp(-hA * t / C)


# -- the command line -------------------------------------------------------------------


def test_cli_writes_results_and_reports_the_balance(server, tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="parscale")
    add_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "out"
    args = parser.parse_args(
        [
            "mock-dem",
            "--server",
            server.address,
            "--particles",
            "60",
            "--steps",
            "300",
            "--couple-every",
            "10",
            "--ranks",
            "2",
            "--insert",
            "5@1e-4",
            "--remove",
            "5@5e-4",
            "--out",
            str(out),
            "--quiet",
            "--fraction",
            "0.15",
        ]
    )
    assert run(args) == 0
    text = capsys.readouterr().out
    assert "energy balance" in text and "relative" in text
    assert "arrays through shared memory: 0 of 2 rank(s)" in text  # 60 particles: frames
    data = np.load(out / "mock_dem.npz")
    assert data["time"].size == 31 and (out / "mock_dem.png").stat().st_size > 1000
    change = data["energy"] - data["energy_added"] + data["energy_removed"]
    heat = data["heat_convective"] + data["heat_contact"]
    assert abs(change[-1] - heat[-1]) <= 1e-9 * abs(change[-1])


def test_cli_help_explains(capsys):
    parser = argparse.ArgumentParser(prog="parscale")
    add_parser(parser.add_subparsers(dest="command"))
    with pytest.raises(SystemExit):
        parser.parse_args(["mock-dem", "--help"])
    text = capsys.readouterr().out
    for word in ("--couple-every", "--ranks", "--T-fluid", "mock_dem.npz", "energy balance"):
        assert word in text
