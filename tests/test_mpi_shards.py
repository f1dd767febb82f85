"""A sharded server (``mpirun -np K parscale serve``) against one server, bit for bit.

The same mock-DEM run (P = 3 DEM ranks whose x-slabs slide along the box, so particles
change rank every few coupling steps; insertions and removals) is coupled once to a
single ``parscale serve`` and once to K = 2 and K = 4 shards, each DEM rank talking to
its own shard (``rank % K``). Every coupling output, the energy books and the final
profiles must be identical to the last bit: the state that moves between shards is the
whole state (with the exact propagator's modal state), and a step is applied once. A
checkpoint taken at K = 4 and restored at K = 2 continues bit for bit as one server that
took the same checkpoint and went on (a checkpoint holds node temperatures: every
particle is projected into its modal state again at its next exact step, in the server
that wrote it as in the one restored from it, so a checkpoint changes a run at round-off,
1e-11 K, against a run that took none).

The energy books (``history.energy*``, sums over all particles) are compared to 4 ulp
instead of bit for bit: a sum over particles is added up per shard first. Each
particle's ``energy`` is bit-identical (the model sums its nodes in a fixed order,
:func:`parscale.server.grid.node_sum`), and so is the state.
"""

import subprocess
import sys

import numpy as np
import pytest
from parscale.client import Client, ErrorCode, ParscaleError
from parscale.client.coupling import Coupling
from parscale.client.mock_dem import Box, ContactLaw, MockDEM
from parscale.client.shards import connect_shard

from tests.support.mpi import ShardedServer, mpirun, needs_mpi
from tests.support.server import ServerProcess

pytestmark = [pytest.mark.integration, pytest.mark.mpi, pytest.mark.slow, needs_mpi]

SCENE = """
[grid]
nodes = 10
[material]
density = 2500.0
heat_capacity = 800.0
conductivity = 2.0
[boundary]
T_fluid = 300.0
h_fluid = 150.0
[solver]
integrator = "exact"
"""
DEM_RANKS = 3
COUPLE_EVERY = 5
FIRST, SECOND = 100, 100  # DEM steps before and after the checkpoint
REBALANCE = ["--rebalance-every", "10"]
SLIDE = 1 / 9  # slab shift per coupling step, box lengths: a new rank every 3 couplings


def make_dem() -> MockDEM:
    L = 8e-3
    dem = MockDEM(Box((L, L, L)), dt=1.0, density=2500.0, contact=ContactLaw(), seed=11)
    rng = np.random.default_rng(5)
    dem.fill(
        60,
        [0.7e-3, 0.8e-3],
        speed=0.2,
        velocity=(0.3, 0.0, 0.0),
        T=rng.uniform(350.0, 900.0, 60),
        conductivity=2.0,
        T_fluid=300.0,
        h_fluid=150.0,
    )
    dem.dt = dem.collision_time() / 20.0
    values = dict(conductivity=2.0, T_fluid=320.0, h_fluid=150.0, T=700.0)
    dem.schedule_insert(30 * dem.dt, 6, 0.7e-3, **values)
    dem.schedule_insert(140 * dem.dt, 5, 0.7e-3, **values)
    dem.schedule_remove(60 * dem.dt, count=4)
    dem.schedule_remove(170 * dem.dt, count=3)
    return dem


#: Where the DEM ranks' x-slabs end, box lengths: rank 0 has half the particles.
SLAB_ENDS = np.array([0.5, 0.75])


def sliding_slabs(dem: MockDEM):
    """Rank of each particle by x-slabs moving along x: every particle changes rank."""
    L = dem.box.size[0]

    def rank_of(x):
        shifted = np.mod(x[:, 0] / L + SLIDE * (dem.n_steps // COUPLE_EVERY), 1.0)
        return np.searchsorted(SLAB_ENDS, shifted, side="right").astype(np.int64)

    return rank_of


#: Results compared to a few ulp (see the module docstring), not bit for bit.
ENERGY = ("history.energy", "history.energy_added", "history.energy_removed")


class RecordingCoupling(Coupling):
    """A coupling that keeps every step reply's outputs, in the order received."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.replies: list[dict] = []

    def _finish(self, step):
        out = super()._finish(step)
        self.replies.append({k: v.copy() for k, v in out.items()})
        return out


def start(dem, clients) -> RecordingCoupling:
    coupling = RecordingCoupling(dem, clients, COUPLE_EVERY, rank_of=sliding_slabs(dem))
    coupling.start()
    return coupling


def snapshot(coupling: RecordingCoupling, client: Client) -> dict:
    d = coupling.dem
    out = client.get(d.ids, ["T_profile", "time", "radius", "Q_surface", "energy"])
    replies = {
        f"reply{i}.{k}": v for i, reply in enumerate(coupling.replies) for k, v in reply.items()
    }
    return {
        **{f"history.{k}": v for k, v in coupling.history.arrays().items()},
        **replies,
        "ids": d.ids.copy(),
        "T_dem": d.T.copy(),
        **out,
    }


def assert_identical(got: dict, want: dict) -> None:
    assert got.keys() == want.keys()
    for key in want:
        assert got[key].shape == want[key].shape, key
    differ = {
        key: float(np.max(np.abs(got[key] - want[key])))
        for key in want
        if not key.endswith(ENERGY) and not np.array_equal(got[key], want[key])
    }
    assert not differ, f"not bit-identical (max |difference|): {differ}"
    for key in want:
        if key.endswith(ENERGY):
            np.testing.assert_array_max_ulp(got[key], want[key], maxulp=4)


def single_server_run(tmp, checkpoint: bool) -> tuple[dict, dict]:
    """The run on one server: after FIRST DEM steps (a checkpoint then if ``checkpoint``)
    and at the end."""
    extra = ["--checkpoint", str(tmp / "single.npz")] if checkpoint else []
    server = ServerProcess(tmp, scene_toml=SCENE, log_level="INFO", extra=extra)
    try:
        clients = [Client(server.address, name=f"rank{r}") for r in range(DEM_RANKS)]
        coupling = start(make_dem(), clients)
        coupling.run(FIRST)
        middle = snapshot(coupling, clients[0])
        if checkpoint:
            clients[0].checkpoint()
        coupling.run(SECOND)
        end = snapshot(coupling, clients[0])
        for c in clients:
            c.close()
    finally:
        server.stop()
    assert end["history.migrations"][-1] > 6 * len(end["ids"])  # ranks change often
    inserted = int(end["ids"].max()) + 1 - 60
    assert inserted >= 8 and len(end["ids"]) == 60 + inserted - 7  # 4 + 3 removed
    return middle, end


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The run on one server: after FIRST DEM steps and at the end."""
    return single_server_run(tmp_path_factory.mktemp("single"), checkpoint=False)


@pytest.fixture(scope="module")
def checkpointed(tmp_path_factory, reference):
    """The run on one server that took a checkpoint after FIRST DEM steps."""
    run = single_server_run(tmp_path_factory.mktemp("single_checkpoint"), checkpoint=True)
    assert_identical(run[0], reference[0])  # the same run up to the checkpoint
    # after it, the same to round-off: the particles were projected again
    np.testing.assert_allclose(run[1]["T_profile"], reference[1]["T_profile"], rtol=0, atol=1e-9)
    return run


def shard_clients(server: ShardedServer) -> list[Client]:
    return [connect_shard(server.endpoints[0], r, name=f"rank{r}") for r in range(DEM_RANKS)]


@pytest.mark.parametrize("shards", [2, 4])
def test_sharded_run_is_bit_identical_to_one_server(tmp_path, reference, shards):
    server = ShardedServer(tmp_path, shards, scene_toml=SCENE, extra=REBALANCE)
    try:
        clients = shard_clients(server)
        assert [c.address for c in clients] == [
            server.endpoints[r % shards] for r in range(DEM_RANKS)
        ]
        coupling = start(make_dem(), clients)
        coupling.run(FIRST + SECOND)
        assert_identical(snapshot(coupling, clients[0]), reference[1])
        stats = clients[1].stats()
        links = [s["shard"] for s in stats["shards"]]
        assert stats["particles"] == len(coupling.dem.ids)
        assert stats["shard_count"] == shards
        assert sum(s["moved_in"] for s in links) > len(coupling.dem.ids)  # particles moved
        assert sum(s["directory_entries"] for s in links) == len(coupling.dem.ids)
        assert sum(s["rebalances"] for s in links) >= shards  # every shard took part
        if shards == 2:  # rank 0 serves DEM ranks 0 and 2, 3/4 of the work: it hands one over
            assert "1 clients moved" in server.log()
        ping = clients[2].ping()
        assert ping["ranks"] == list(range(shards))
        assert sum(ping["particles"]) == len(coupling.dem.ids)
        for c in clients:
            c.close()
    finally:
        code = server.shutdown()
    assert code == 0, server.log()
    log = server.log()
    assert "[rank 1/" in log and "INTERNAL" not in log


def test_checkpoint_at_four_shards_restored_at_two(tmp_path, checkpointed):
    ckpt = tmp_path / "job.npz"
    server = ShardedServer(
        tmp_path, 4, scene_toml=SCENE, extra=["--checkpoint", str(ckpt)], name="four"
    )
    try:
        clients = shard_clients(server)
        coupling = start(make_dem(), clients)
        coupling.run(FIRST)
        assert_identical(snapshot(coupling, clients[0]), checkpointed[0])
        info = clients[1].checkpoint()
        assert info["path"] == str(tmp_path / "job.shards.json")
        assert info["particles"] == len(coupling.dem.ids)
        for c in clients:
            c.close()
    finally:
        assert server.shutdown() == 0
    parts = sorted(p.name for p in tmp_path.glob("job.part-*.npz"))
    assert parts == [f"job.part-{r:04d}-of-0004.npz" for r in range(4)]
    restored = ShardedServer(
        tmp_path, 2, args=["--restore", str(tmp_path / "job.shards.json")], name="two"
    )
    try:
        clients = shard_clients(restored)
        assert sum(clients[0].ping()["particles"]) == len(coupling.dem.ids)
        coupling.clients = clients
        coupling.run(SECOND)
        assert_identical(snapshot(coupling, clients[0]), checkpointed[1])
        for c in clients:
            c.close()
    finally:
        assert restored.shutdown() == 0


def test_two_shards_stepping_the_same_particles_at_once_one_wins(tmp_path):
    """Each shard holds half of the particles the other's request needs: no one waits forever.

    As on one server, one request is applied and the other is refused with TIME_MISMATCH.
    """
    server = ShardedServer(tmp_path, 2, scene_toml=SCENE)
    try:
        a, b = (Client(e, timeout=20) for e in server.endpoints)
        a.add(np.arange(0, 40), 7e-4, 600.0)
        b.add(np.arange(40, 80), 7e-4, 600.0)
        both, dt = np.arange(80), 1e-3
        for k in range(25):
            pending = [a.step_start(k * dt, dt, both), b.step_start(k * dt, dt, both[::-1])]
            won = []
            for p in pending:
                try:
                    p.result()
                    won.append(True)
                except ParscaleError as err:
                    assert err.code is ErrorCode.TIME_MISMATCH
                    won.append(False)
            assert sum(won) == 1
            times = np.concatenate(
                [a.get(both[:40], ["time"])["time"], b.get(both[40:], ["time"])["time"]]
            )
            assert np.allclose(times, (k + 1) * dt, rtol=0, atol=1e-12)  # and split them again
        yielded = [s["shard"]["yielded"] for s in a.stats()["shards"]]
        assert yielded[0] == 0 and yielded[1] > 0  # they met, and the lower rank went first
        a.close()
        b.close()
    finally:
        assert server.shutdown() == 0


MOCK_DEM = [
    "--particles", "60", "--steps", "200", "--couple-every", "5", "--drift", "3", "--speed", "1",
    "--fraction", "0.15", "--insert", "6@2e-4", "--remove", "4@5e-4", "--no-plot", "--quiet",
]  # fmt: skip


def test_mock_dem_under_mpirun_matches_one_process(tmp_path):
    """``mpirun -np 3 parscale mock-dem`` (3 DEM processes) against 2 shards, bit for bit
    the run of one mock-DEM process with 3 connections to one server."""
    single = ServerProcess(tmp_path, scene_toml=SCENE, log_level="INFO", name="single")
    try:
        subprocess.run(
            [sys.executable, "-m", "parscale.server.cli", "mock-dem", "--server",
             single.address, "--ranks", "3", "--out", str(tmp_path / "one"), *MOCK_DEM],
            check=True, capture_output=True, timeout=120,
        )  # fmt: skip
    finally:
        single.stop()
    server = ShardedServer(tmp_path, 2, scene_toml=SCENE, name="sharded")
    try:
        done = subprocess.run(
            [*mpirun(3), sys.executable, "-m", "parscale.server.cli", "mock-dem", "--server",
             server.endpoints[0], "--out", str(tmp_path / "mpi"), *MOCK_DEM],
            capture_output=True, text=True, timeout=180,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        stats = Client(server.endpoints[1]).stats()
    finally:
        assert server.shutdown() == 0
    assert "3 rank(s)" in done.stdout and done.stdout.count("mock-dem:") == 1  # rank 0 writes
    names = [{c["name"] for c in shard["clients"]} for shard in stats["shards"]]
    assert {"mock-dem-mpi0", "mock-dem-mpi2"} <= names[0] and "mock-dem-mpi1" in names[1]
    one, mpi = (
        np.load(tmp_path / "one" / "mock_dem.npz"),
        np.load(tmp_path / "mpi" / "mock_dem.npz"),
    )
    assert mpi["migrations"][-1] > 30 and mpi["particles"][-1] != 60  # ranks change, in and out
    for key in one.files:
        if key in ("energy", "energy_added", "energy_removed", "heat_convective", "heat_contact",
                   "heat_contact_abs", "heat_reaction"):  # fmt: skip
            np.testing.assert_allclose(mpi[key], one[key], rtol=1e-12, atol=1e-18, err_msg=key)
        else:  # summed per process first: the books agree to round-off; the rest bit for bit
            assert np.array_equal(mpi[key], one[key]), key


def test_reading_particles_of_other_shards_moves_nothing(tmp_path):
    """``get`` is answered by each holder: a client reading everything pulls nothing to its
    shard, and two shards reading each other's particles at once both get their answer."""
    server = ShardedServer(tmp_path, 3, scene_toml=SCENE)
    try:
        clients = [Client(e, timeout=20) for e in server.endpoints]
        for r, c in enumerate(clients):
            c.add(np.arange(20 * r, 20 * r + 20), 7e-4, 400.0 + 100 * r)
            c.step(0.0, 1e-3, np.arange(20 * r, 20 * r + 20))
        every = np.arange(60)[::-1]
        own = [c.get(np.arange(20 * r, 20 * r + 20), ["T_profile"]) for r, c in enumerate(clients)]
        pending = [c.step_start(1e-3, 1e-3, np.arange(20 * r, 20 * r + 20)) for r, c in
                   enumerate(clients)]  # fmt: skip
        for p in pending:
            p.result()
        for _ in range(10):  # every shard reads every particle, all at once
            got = _get_at_once(clients, every, ["time", "T_profile"])
            for g in got:
                assert np.array_equal(g["time"], np.full(60, 2e-3))
                assert np.array_equal(g["T_profile"], got[0]["T_profile"])
        assert clients[0].ping()["particles"] == [20, 20, 20]  # nothing moved
        assert not np.array_equal(own[0]["T_profile"], got[0]["T_profile"][-20:])  # stepped
        for c in clients:
            c.close()
    finally:
        assert server.shutdown() == 0


def _get_at_once(clients, ids, fields):
    """``get`` on every client at once, one thread each (each shard reads from the others
    while they read from it)."""
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(len(clients)) as pool:
        return list(pool.map(lambda c: c.get(ids, fields), clients))
