"""The transport-free parts of a sharded server (server/shards.py, server/shard_checkpoint.py).

The MPI side runs in tests/test_mpi_shards.py under mpirun.
"""

import json

import numpy as np
import pytest
from parscale.client.shards import is_local, pick_shard
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server import shard_checkpoint as sc
from parscale.server import shards as sh
from parscale.server.checkpoint import write_checkpoint
from parscale.server.system import ParticleSystem

from tests.support.scenes import make_scene


def test_endpoint_rule():
    assert sh.shard_endpoint("tcp://127.0.0.1:5557", 0) == "tcp://127.0.0.1:5557"
    assert sh.shard_endpoint("tcp://127.0.0.1:5557", 3) == "tcp://127.0.0.1:5560"
    assert sh.shard_endpoint("tcp://[::1]:6000", 2) == "tcp://[::1]:6002"
    assert sh.shard_endpoint("tcp://127.0.0.1:*", 5) == "tcp://127.0.0.1:*"
    assert sh.shard_endpoint("ipc:///tmp/ps", 4) == "ipc:///tmp/ps.4"
    for bad, rank in (("inproc://x", 0), ("tcp://127.0.0.1:65535", 1), ("tcp://h", 0)):
        with pytest.raises(ParscaleError) as err:
            sh.shard_endpoint(bad, rank)
        assert err.value.code is ErrorCode.CONFIG and err.value.field == "--bind"


def test_world_size_comes_from_the_launcher_environment():
    assert sh.mpi_world_size({}) == 1
    assert sh.mpi_world_size({"OMPI_COMM_WORLD_SIZE": "4"}) == 4
    assert sh.mpi_world_size({"PMI_SIZE": "16"}) == 16
    assert sh.mpi_world_size({"OMPI_COMM_WORLD_SIZE": "x"}) == 1
    assert sh.mpi_world_size({"SLURM_STEP_NUM_TASKS": "8"}) == 8


def test_directory_claims_registers_and_drops():
    d = sh.OwnerDirectory()
    assert d.register(np.array([8, 2, 5]), 1).size == 0
    assert d.register(np.array([9, 2]), 0).tolist() == [2]  # all or nothing
    assert d.lookup(np.array([2, 5, 8, 9, 7])).tolist() == [1, 1, 1, -1, -1]
    assert d.claim(np.array([5, 7]), 3).tolist() == [1, -1]
    assert d.lookup(np.array([5])).tolist() == [3]
    assert d.counts(4).tolist() == [0, 2, 0, 1]
    d.drop(np.array([2, 7]))
    assert len(d) == 2 and d.lookup(np.array([2, 8])).tolist() == [-1, 1]
    assert sh.home_of(np.array([0, 5, 7]), 4).tolist() == [0, 1, 3]


def _system(n=40, ids=None, kind="flux", integrator="exact"):
    boundary = {"T_fluid": 300.0, "h_fluid": 120.0} if kind == "flux" else {"T_wall": 300.0}
    scene = make_scene(8, integrator=integrator, kind=kind, **boundary)
    system = ParticleSystem(scene)
    rng = np.random.default_rng(2)
    ids = np.arange(n) if ids is None else ids
    system.add(ids, rng.choice([6e-4, 8e-4], ids.size), rng.uniform(400, 900, ids.size))
    return system


@pytest.mark.parametrize(
    "kind,integrator", [("flux", "exact"), ("dirichlet", "exact"), ("flux", "auto")]
)
def test_moved_particles_step_exactly_as_if_they_had_stayed(kind, integrator):
    """Moved in the exact propagator's modal state (two radius classes, the target building
    them alone), with particles added to the target before them: every later step and
    read is bit for bit the stayed particles'."""
    stay, source, target = (
        _system(kind=kind),
        _system(kind=kind),
        _system(3, np.array([100, 101, 102]), kind),
    )
    rng = np.random.default_rng(4)
    ids = np.arange(40)
    moving = np.array([3, 17, 29, 30, 31, 8])
    field = "Q_contact" if kind == "flux" else "T_wall"
    for k in range(6):
        q = rng.normal(0, 0.05, 40) if kind == "flux" else rng.uniform(300.0, 900.0, 40)
        if k == 3:  # move mid-run, with held boundary values and time
            sh.put_particles(target, sh.take_particles(source, moving))
        keep = ~np.isin(ids, moving) if k >= 3 else np.ones(40, bool)
        stay.advance(ids[keep], 1e-3, {field: q[keep]}, t=k * 1e-3)
        if k >= 3:  # the same batches as the moved run
            stay.advance(ids[~keep], 1e-3, {field: q[~keep]}, t=k * 1e-3)
        source.advance(ids[keep], 1e-3, {field: q[keep]}, t=k * 1e-3)
        if k >= 3:
            target.advance(ids[~keep], 1e-3, {field: q[~keep]}, t=k * 1e-3)
        if k == 4:  # the target's own particles, stepped and added after the move
            target.advance(np.array([100, 101, 102]), 1e-3, t=0.0)
            target.add(np.array([103]), 7e-4, 500.0)
    assert target.store.modal_owner is not None  # stepped in the exact path's modal state
    fields = ["T_profile", "time", "Q_surface", "radius"]
    want = stay.outputs(moving, fields)
    got = target.outputs(moving, fields)
    for name in fields:
        assert np.array_equal(got[name], want[name]), name
    assert source.n == 34 and target.n == 10
    again = sh.state_from_arrays(sh.state_arrays(target.export_state()), integrator)
    with pytest.raises(ParscaleError) as err:  # already there: nothing added
        sh.put_particles(target, again)
    assert err.value.code is ErrorCode.DUPLICATE_ID and target.n == 10


@pytest.mark.parametrize("parts,shards", [(4, 2), (2, 4), (3, 3), (1, 5), (5, 2)])
def test_restore_share_deals_every_row_once(parts, shards):
    rows = {p: np.zeros(10, int) for p in range(parts)}
    for rank in range(shards):
        for part, piece, pieces in sh.restore_share(parts, shards, rank):
            lo, hi = 10 * piece // pieces, 10 * (piece + 1) // pieces
            rows[part][lo:hi] += 1
    assert all((r == 1).all() for r in rows.values())


def test_client_plan_moves_whole_clients_only_where_it_helps():
    # shard 0 serves two clients (3 + 1 units), shard 1 one (1 unit): one moves over
    plan = sh.client_plan([{"0:a": 3.0, "0:b": 1.0}, {"1:c": 1.0}])
    assert [(m.client, m.source, m.target) for m in plan] == [("0:b", 0, 1)]
    # one client per shard and an idle one: moving the big client helps no one
    assert sh.client_plan([{"0:a": 2.0}, {"1:b": 1.0}, {"2:c": 1.0}, {}]) == []
    assert sh.client_plan([{}, {}]) == []
    # two heavy clients on one shard, two idle shards: both spread out
    plan = sh.client_plan([{"0:a": 5.0, "0:b": 5.0, "0:c": 5.0}, {}, {}])
    assert sorted(m.target for m in plan) == [1, 2]


def test_merge_stats_adds_counters_and_keeps_each_shard():
    a = {"particles": 3, "steps": 2, "solve_time": 0.5, "methods": {"exact": 6}, "clients": [1]}
    b = {"particles": 4, "steps": 1, "solve_time": 0.25, "methods": {"exact": 2, "cvode": 1}}
    m = sh.merge_stats([a, b])
    assert m["particles"] == 7 and m["steps"] == 3 and m["solve_time"] == 0.75
    assert m["methods"] == {"exact": 8, "cvode": 1} and m["clients"] == [1]
    assert m["shards"] == [a, b]


def test_job_checkpoint_parts_restore_at_another_shard_count(tmp_path):
    parts = []
    for rank, ids in enumerate((np.arange(0, 12), np.arange(12, 20), np.arange(20, 33))):
        system = _system(ids=ids)
        path = sc.part_path(tmp_path / "job.npz", rank, 3)
        parts.append(write_checkpoint(path, system))
    info = sc.write_manifest(tmp_path / "job.npz", parts)
    assert info.path == tmp_path / "job.shards.json" and info.particles == 33
    from parscale.server.mpi_shards import restore_shard

    held = [restore_shard(tmp_path / "job.npz", r, 2, None) for r in range(2)]
    got = np.sort(np.concatenate([s.store.ids for s in held]))
    assert np.array_equal(got, np.arange(33))
    # a part overwritten after the manifest was written is refused, naming it
    write_checkpoint(parts[1].path, _system(ids=np.arange(12, 21)))
    with pytest.raises(ParscaleError) as err:
        restore_shard(info.path, 1, 2, None)
    assert err.value.code is ErrorCode.CONFIG and "part-0001-of-0003" in err.value.message
    manifest = json.loads(info.path.read_text())
    manifest["format"] = "something else"
    info.path.write_text(json.dumps(manifest))
    with pytest.raises(ParscaleError, match="not a sharded checkpoint manifest"):
        sc.read_manifest(info.path)


def test_a_dem_rank_picks_a_shard_on_its_node_first():
    shards = ["tcp://10.0.0.1:5557", "tcp://10.0.0.2:5558", "tcp://10.0.0.2:5559"]
    here = {"10.0.0.2", "node2"}
    assert [pick_shard(shards, r, here) for r in range(3)] == [shards[1], shards[2], shards[1]]
    assert [pick_shard(shards, r, set()) for r in range(4)] == [*shards, shards[0]]
    assert is_local("ipc:///tmp/x") and is_local("tcp://127.0.0.1:1", set())
    assert not is_local("tcp://10.0.0.9:1", set())
