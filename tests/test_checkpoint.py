"""Checkpoint and restart: format round trip, bit-identical continuation, atomic writes,
refusal of bad files, and real server processes stopped by SIGTERM or killed with SIGKILL.

Bit identity is checked with ``np.array_equal`` (no tolerance): a restored server must
continue exactly as one that never stopped.
"""

from __future__ import annotations

import dataclasses
import errno
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from parscale.client import Client
from parscale.protocol.codec import decode_reply, encode_request
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import OUTPUT_FIELDS
from parscale.protocol.messages import PROTOCOL_VERSION, Op, Request
from parscale.server import checkpoint as ckpt
from parscale.server.bindings import HeatBinding
from parscale.server.checkpoint import (
    ARRAYS,
    FORMAT_VERSION,
    HEADER_KEYS,
    Checkpointer,
    read_checkpoint,
    restore_system,
    write_checkpoint,
)
from parscale.server.cli import main
from parscale.server.handler import RequestHandler
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from tests.support.scenes import make_scene
from tests.support.server import SCENE_TOML, ServerProcess

DOC = Path(__file__).resolve().parent.parent / "server" / "CHECKPOINT.md"
OUTPUTS = [f for f in OUTPUT_FIELDS if f not in HeatBinding.missing_outputs]  # a heat scene
DT = 1e-3


# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def boundary_at(kind: str, k: int, n: int) -> dict[str, np.ndarray]:
    """Boundary values of coupling step ``k``: a deterministic function of (k, particle)."""
    rng = np.random.default_rng(1000 + k)
    if kind == "dirichlet":
        return {"T_wall": rng.uniform(300.0, 900.0, n), "q_source": rng.uniform(0.0, 1e5, n)}
    bc = {"T_fluid": rng.uniform(300.0, 900.0, n), "Q_contact": rng.normal(0.0, 0.01, n)}
    if k % 3 == 0:  # h changes now and then, between two values: propagator classes recur
        bc["h_fluid"] = np.where(np.arange(n) % 2, 50.0, 200.0)
    return bc


def populate(system: ParticleSystem, n: int = 60) -> np.ndarray:
    """Add particles of continuous radii, remove some (rows move), add more later in time."""
    rng = np.random.default_rng(5)
    system.add(np.arange(n), rng.uniform(5e-4, 3e-3, n), rng.uniform(400.0, 800.0, n))
    system.remove(np.arange(0, n, 7))
    ids = system.store.ids.copy()
    return ids


def drive(system: ParticleSystem, ids: np.ndarray, k0: int, k1: int, kind: str) -> list:
    """Steps k0..k1-1; every fourth step only half of the particles (times then differ)."""
    record = []
    half = ids[::2]
    for k in range(k0, k1):
        step_ids = half if k % 4 == 1 else ids
        bc = boundary_at(kind, k, step_ids.size)
        result = system.advance(step_ids, DT, bc, outputs=OUTPUTS)
        record.append((dict(result.report.methods), result.outputs))
    record.append(({}, system.outputs(ids, OUTPUTS)))
    return record


def assert_same_run(a: list, b: list) -> None:
    assert len(a) == len(b)
    for k, ((methods_a, out_a), (methods_b, out_b)) in enumerate(zip(a, b, strict=True)):
        assert methods_a == methods_b, f"step {k}: {methods_a} != {methods_b}"
        for name in out_a:
            assert np.array_equal(out_a[name], out_b[name]), f"step {k}: {name} differs"


def same_scene(a: Scene, b: Scene) -> bool:
    """Scenes compare field by field (the grid holds arrays, so == on Scene raises)."""
    return (a.grid.nodes, a.material, a.boundary, a.solver) == (
        b.grid.nodes,
        b.material,
        b.boundary,
        b.solver,
    )


def rewrite(path: Path, drop=(), allow_pickle=False, **replace) -> None:
    """Rewrite a checkpoint with some members replaced or dropped (for the refusal tests)."""
    with np.load(path, allow_pickle=False) as f:
        members = {k: f[k] for k in f.files}
    for k in drop:
        members.pop(k)
    members.update(replace)
    with open(path, "wb") as out:
        np.savez(out, allow_pickle=allow_pickle, **members)


def header_of(path: Path) -> dict:
    import json

    with np.load(path, allow_pickle=False) as f:
        return json.loads(f["header"].tobytes())


def encode_header(header: dict) -> np.ndarray:
    import json

    return np.frombuffer(json.dumps(header).encode(), np.uint8)


@pytest.fixture
def saved(tmp_path) -> tuple[Path, ParticleSystem]:
    system = ParticleSystem(make_scene(8, h_fluid=100.0))
    ids = populate(system, 12)
    drive(system, ids, 0, 4, "flux")
    path = tmp_path / "run.npz"
    write_checkpoint(path, system)
    return path, system


# ---------------------------------------------------------------------------
# format and bit-identical continuation (in-process)
# ---------------------------------------------------------------------------


def test_scene_keeps_its_source_mapping_apart_from_comparison():
    data = {
        "grid": {"nodes": 6},
        "material": {"density": 1.0, "heat_capacity": 2.0, "conductivity": 3.0},
    }
    scene = Scene.from_dict(data)
    data["grid"]["nodes"] = 99  # the caller's dict is not aliased
    assert scene.source == {"grid": {"nodes": 6}, "material": data["material"]}
    again = Scene.from_dict(scene.source)
    assert same_scene(again, scene) and again.source == scene.source
    assert "source=" not in repr(scene)
    fields = {f.name: f for f in dataclasses.fields(Scene)}
    assert not fields["source"].compare and not fields["source"].hash


def test_round_trip_keeps_every_field(saved):
    path, system = saved
    got = read_checkpoint(path)
    state = system.export_state()
    assert same_scene(got.scene, system.scene) and got.scene.source == system.scene.source
    for name in ("ids", "radius", "time", "T", "Q_surface"):
        assert np.array_equal(getattr(got.state, name), getattr(state, name)), name
        assert getattr(got.state, name).dtype == getattr(state, name).dtype
    assert list(got.state.boundary) == list(state.boundary)
    for name, value in state.boundary.items():
        assert np.array_equal(got.state.boundary[name], value), name
    h = got.header
    assert set(h) == set(HEADER_KEYS)
    assert (
        h["format_version"],
        h["protocol_version"],
        h["integrator"],
        h["particles"],
        h["nodes"],
    ) == (FORMAT_VERSION, PROTOCOL_VERSION, "auto", 10, 8)
    assert h["counters"]["steps"] == 4 and h["counters"]["methods"]
    restored = restore_system(path)
    assert restored.stats() == system.stats()
    assert np.array_equal(restored.store.ids, system.store.ids)  # row order kept
    assert len(restored.integrator.exact._cache) == len(system.integrator.exact._cache)


SCENES = {
    "auto, continuous radii": dict(integrator="auto", h_fluid=100.0),
    "exact, dirichlet": dict(integrator="exact", kind="dirichlet"),
    "cvode, radiation": dict(integrator="auto", emissivity=0.6, h_fluid=20.0),
    "ros2, radiation, laws": dict(
        integrator="ros2",
        emissivity=0.6,
        h_fluid=20.0,
        c={"polynomial": [600.0, 0.5, 2e-4]},
        lam={"polynomial": [0.7, 1e-3]},
    ),
}


@pytest.mark.parametrize("name", SCENES)
def test_restored_system_continues_bit_for_bit(tmp_path, name):
    kw = SCENES[name]
    kind = kw.get("kind", "flux")
    a = ParticleSystem(make_scene(10, **kw))
    ids = populate(a)
    drive(a, ids, 0, 7, kind)
    write_checkpoint(tmp_path / "a.npz", a)
    run_a = drive(a, ids, 7, 15, kind)
    b = restore_system(tmp_path / "a.npz")
    run_b = drive(b, ids, 7, 15, kind)
    assert_same_run(run_a, run_b)
    assert np.array_equal(a.store.T, b.store.T) and a.stats() == b.stats()


def test_auto_would_choose_differently_without_its_memory(tmp_path):
    """The nondeterminism the integrator arrays fix: auto's choice depends on its cache."""
    a = ParticleSystem(make_scene(10, h_fluid=100.0))
    ids = populate(a)
    drive(a, ids, 0, 7, "flux")
    write_checkpoint(tmp_path / "a.npz", a)
    stored = read_checkpoint(tmp_path / "a.npz")
    assert set(stored.state.integrator_state) == {"exact_cache", "auto_last_keys", "auto_choice"}
    forgetful = ParticleSystem.from_state(
        stored.scene, stored.state.__class__(**{**stored.state.__dict__, "integrator_state": {}})
    )
    run_a, run_f = drive(a, ids, 7, 9, "flux"), drive(forgetful, ids, 7, 9, "flux")
    assert run_a[0][0] == {"exact": ids.size} and run_f[0][0] == {"ros2": ids.size}
    assert not np.array_equal(run_a[-1][1]["T_profile"], run_f[-1][1]["T_profile"])


def test_propagators_do_not_depend_on_the_batch_they_are_built_in():
    """Why rebuilding the cache at restore is exact: one class built alone == in a batch."""
    exact = ParticleSystem(make_scene(12, integrator="exact")).integrator
    rng = np.random.default_rng(2)
    radius, h = rng.uniform(5e-4, 3e-3, 40), rng.uniform(0.0, 500.0, 40)
    batch = exact.build(radius, h, DT)
    for i in range(0, 40, 3):
        assert np.array_equal(exact.build(radius[i : i + 1], h[i : i + 1], DT)[0], batch[i])
        assert np.array_equal(exact.build(radius[i : i + 4], h[i : i + 4], DT)[0], batch[i])


def test_integrator_override_on_restore(saved):
    path, system = saved
    restored = restore_system(path, "cvode")
    assert restored.integrator.name == "cvode"
    assert np.array_equal(restored.store.T, system.store.T)


# ---------------------------------------------------------------------------
# atomic writes: a failed write never replaces a good checkpoint
# ---------------------------------------------------------------------------


def _half_write_then_fail(f, *args, **kwargs):
    f.write(b"PK\x03\x04 half a checkpoint")
    raise OSError(errno.ENOSPC, "No space left on device")


@pytest.mark.parametrize("failure", ["savez", "fsync", "replace"])
def test_failed_write_keeps_the_previous_checkpoint(saved, monkeypatch, failure):
    path, system = saved
    good = path.read_bytes()
    system.advance(system.store.ids, DT)
    if failure == "savez":
        monkeypatch.setattr(ckpt.np, "savez", _half_write_then_fail)
    else:

        def broken(*args, **kwargs):
            raise OSError(errno.EIO, "Input/output error")

        monkeypatch.setattr(ckpt.os, failure, broken)
    with pytest.raises(ParscaleError) as info:
        write_checkpoint(path, system)
    monkeypatch.undo()
    err = info.value
    assert err.code == ErrorCode.INVALID_VALUE and err.field == "path"
    assert str(path) in err.message and "unchanged" in err.message
    assert path.read_bytes() == good
    assert sorted(p.name for p in path.parent.iterdir()) == ["run.npz"]  # no temp left
    read_checkpoint(path)


def test_write_leaves_a_normal_file_and_handles_an_empty_system(tmp_path):
    path = tmp_path / "empty.npz"
    info = write_checkpoint(path, ParticleSystem(make_scene(5)))
    assert info.particles == 0 and info.bytes == path.stat().st_size
    umask = os.umask(0o022)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600
    restored = restore_system(path)
    assert restored.n == 0 and restored.store.T.shape == (0, 5)


# ---------------------------------------------------------------------------
# refusal of bad files: CONFIG naming the file and what is wrong
# ---------------------------------------------------------------------------


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _flip_a_bit_of_T(path):
    data = bytearray(path.read_bytes())
    at = data.index(b"T.npy") + 200  # inside the T member's data
    data[at] ^= 0x10
    path.write_bytes(bytes(data))


def _edit_header(**changes):
    def edit(path):
        header = {**header_of(path), **changes}
        rewrite(path, header=encode_header({k: v for k, v in header.items() if v is not None}))

    return edit


CORRUPTIONS = {
    "missing": (lambda p: p.unlink(), "not found"),
    "empty": (lambda p: p.write_bytes(b""), "not a .npz archive"),
    "text": (lambda p: p.write_text("[grid]\nnodes = 8\n"), "not a .npz archive"),
    "truncated": (_truncate, "truncated or corrupt"),
    "bit flip": (_flip_a_bit_of_T, "CRC"),
    "no header": (lambda p: rewrite(p, drop=["header"]), "no 'header' array"),
    "header not json": (
        lambda p: rewrite(p, header=np.frombuffer(b"{oops", np.uint8)),
        "not valid UTF-8 JSON",
    ),
    "other format": (_edit_header(format="something"), "not a parscale checkpoint"),
    "newer version": (
        _edit_header(format_version=FORMAT_VERSION + 1),
        "written by a newer parscale",
    ),
    "header key missing": (_edit_header(nodes=None), "header key 'nodes' is missing"),
    "unknown header key": (_edit_header(colour="red"), "unknown header key 'colour'"),
    "bad counters": (_edit_header(counters={"steps": "many"}), "'counters'"),
    "array missing": (lambda p: rewrite(p, drop=["Q_surface"]), "'Q_surface' is missing"),
    "unknown array": (lambda p: rewrite(p, extra=np.zeros(3)), "unknown array 'extra'"),
    "wrong dtype": (
        lambda p: rewrite(p, T=np.ones((10, 8), np.float32) * 300),
        "array 'T': expected dtype <f8, got <f4",
    ),
    "wrong shape": (
        lambda p: rewrite(p, T=np.full((10, 9), 300.0)),
        "expected shape (10, 8), got (10, 9)",
    ),
    "pickled objects": (
        lambda p: rewrite(p, allow_pickle=True, ids=np.array([object()] * 10, dtype=object)),
        "array 'ids' cannot be read",
    ),
    "invalid scene": (_edit_header(scene={"grid": {"nodes": 2}}), "stored scene is invalid"),
    "nan temperature": (
        lambda p: rewrite(p, T=np.full((10, 8), np.nan)),
        "stored state is invalid: array 'T': [INVALID_VALUE] expected finite",
    ),
    "duplicate ids": (lambda p: rewrite(p, ids=np.zeros(10, np.int64)), "DUPLICATE_ID"),
    "negative h": (lambda p: rewrite(p, **{"boundary.h_fluid": np.full(10, -1.0)}), "h_fluid"),
}


@pytest.mark.parametrize("case", CORRUPTIONS)
def test_bad_checkpoint_is_refused_naming_the_file(saved, case):
    path, _ = saved
    corrupt, reason = CORRUPTIONS[case]
    corrupt(path)
    with pytest.raises(ParscaleError) as info:
        restore_system(path)
    err = info.value
    assert err.code == ErrorCode.CONFIG and err.field == str(path), err
    assert reason in str(err), str(err)


# ---------------------------------------------------------------------------
# the handler: checkpoint operation, periodic trigger (bytes in, bytes out)
# ---------------------------------------------------------------------------


def call(handler: RequestHandler, op: Op, req: int, params=None, arrays=None):
    frames = encode_request(Request(op, req, params or {}, arrays or {}))
    reply = decode_reply(handler.handle(b"dem", frames))
    handler.after_reply()
    return reply


def test_checkpoint_operation_and_periodic_trigger(tmp_path):
    system = ParticleSystem(make_scene(6, h_fluid=50.0))
    system.add(np.arange(4), 1e-3, 500.0)
    own = tmp_path / "own.npz"
    handler = RequestHandler(system, checkpointer=Checkpointer(own, every=3))
    ids = {"ids": np.arange(4)}
    for k in range(5):
        reply = call(handler, Op.STEP, k + 1, {"t": k * DT, "dt": DT, "outputs": []}, ids)
        assert reply.ok
        assert own.exists() == (k >= 2)
    np.testing.assert_array_equal(read_checkpoint(own).state.time, 3 * DT)  # after step 3
    other = tmp_path / "other.npz"
    reply = call(handler, Op.CHECKPOINT, 10, {"name": other.name})
    assert reply.ok and reply.params["path"] == str(other) and reply.params["particles"] == 4
    assert reply.params["bytes"] == other.stat().st_size and reply.params["seconds"] >= 0
    np.testing.assert_array_equal(read_checkpoint(other).state.time, 5 * DT)
    call(handler, Op.STEP, 11, {"t": 5 * DT, "dt": DT, "outputs": []}, ids)  # 3rd since own
    np.testing.assert_array_equal(read_checkpoint(own).state.time, 6 * DT)
    reply = call(handler, Op.CHECKPOINT, 12)  # default path
    assert reply.ok and reply.params["path"] == str(own)
    stats = call(handler, Op.STATS, 13).params["checkpoint"]
    assert (stats["written"], stats["failed"], stats["steps_since"]) == (4, 0, 0)


def test_checkpoint_operation_refusals(tmp_path):
    system = ParticleSystem(make_scene(6))
    handler = RequestHandler(system)
    reply = call(handler, Op.CHECKPOINT, 1)  # no --checkpoint: no file at all
    assert reply.error.code == ErrorCode.INVALID_VALUE and reply.error.field == "name"
    handler = RequestHandler(system, checkpointer=Checkpointer(tmp_path / "own.npz"))
    reply = call(handler, Op.CHECKPOINT, 2, {"name": 7})
    assert reply.error.code == ErrorCode.INVALID_VALUE and "expected str" in reply.error.message
    for req, bad in enumerate(
        ["", "a\0b.npz", "no/such.npz", "../up.npz", "x.txt", str(tmp_path / "abs.npz")], start=4
    ):
        reply = call(handler, Op.CHECKPOINT, req, {"name": bad})
        assert reply.error.code == ErrorCode.INVALID_VALUE and reply.error.field == "name"
        assert "expected a plain file name" in reply.error.message
    reply = call(handler, Op.CHECKPOINT, 20, {"path": str(tmp_path / "x.npz")})
    assert reply.error.code == ErrorCode.UNKNOWN_FIELD and reply.error.field == "path"
    assert list(tmp_path.iterdir()) == []


def test_periodic_write_failure_is_logged_and_serving_goes_on(tmp_path, monkeypatch, caplog):
    system = ParticleSystem(make_scene(6))
    system.add([1], 1e-3, 500.0)
    handler = RequestHandler(system, checkpointer=Checkpointer(tmp_path / "c.npz", every=1))
    monkeypatch.setattr(ckpt.np, "savez", _half_write_then_fail)
    reply = call(
        handler, Op.STEP, 1, {"t": 0.0, "dt": DT, "outputs": ["time"]}, {"ids": np.array([1])}
    )
    assert reply.ok and "periodic checkpoint failed" in caplog.text
    assert handler.checkpointer.failed == 1 and not (tmp_path / "c.npz").exists()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.integration
def test_checkpointer_refuses_bad_settings(tmp_path):
    for kwargs, field in [
        ({"every": 5}, "--checkpoint-every"),
        ({"path": tmp_path, "every": 0}, "--checkpoint"),
        ({"path": tmp_path / "x" / "c.npz"}, "--checkpoint"),
        ({"path": tmp_path / "c.npz", "every": -1}, "--checkpoint-every"),
    ]:
        with pytest.raises(ParscaleError) as info:
            Checkpointer(**kwargs)
        assert info.value.code == ErrorCode.CONFIG and info.value.field == field


# ---------------------------------------------------------------------------
# real server processes
# ---------------------------------------------------------------------------


def Serve(tmp_path: Path, *args: str, name: str = "server") -> ServerProcess:  # noqa: N802
    """``parscale serve ARGS`` on a free loopback port (ARGS replace the scene options)."""
    return ServerProcess(tmp_path, args=list(args), name=name)


def write_scene(tmp_path: Path) -> Path:
    scene = tmp_path / "scene.toml"
    scene.write_text(SCENE_TOML.format(nodes=10, integrator="auto"))
    return scene


def client_steps(client: Client, ids: np.ndarray, radius, k0: int, k1: int) -> list:
    record = []
    for k in range(k0, k1):
        out = client.step(k * DT, DT, ids, outputs=OUTPUTS, **boundary_at("flux", k, ids.size))
        record.append((client.last_step_info["methods"], out))
    record.append(({}, client.get(ids, OUTPUTS)))
    return record


@pytest.mark.integration
def test_restored_server_is_bit_identical_and_sigterm_writes_a_checkpoint(tmp_path):
    scene = write_scene(tmp_path)
    rng = np.random.default_rng(9)
    ids, radius = np.arange(50), rng.uniform(5e-4, 3e-3, 50)
    mid, final = tmp_path / "mid.npz", tmp_path / "final.npz"
    a = Serve(tmp_path, "--scene", str(scene), "--checkpoint", str(final), name="a")
    try:
        with Client(a.address) as c:
            c.add(ids, radius, 700.0)
            client_steps(c, ids, radius, 0, 6)
            reply = c.checkpoint(mid.name)
            assert reply["path"] == str(mid) and reply["particles"] == 50
            run_a = client_steps(c, ids, radius, 6, 14)
    finally:
        assert a.stop(signal.SIGTERM) == 0
    assert "final checkpoint written" in a.log()
    np.testing.assert_array_equal(read_checkpoint(final).state.T, run_a[-1][1]["T_profile"])
    b = Serve(tmp_path, "--restore", str(mid), name="b")
    try:
        with Client(b.address) as c:
            assert c.get(ids, ["time"])["time"].tolist() == [6 * DT] * 50
            run_b = client_steps(c, ids, radius, 6, 14)
            assert c.stats()["steps"] == 14
    finally:
        b.stop()
    assert_same_run(run_a, run_b)
    assert {"exact"} <= {m for methods, _ in run_a for m in methods}


KILL_CLIENT = """
import sys, numpy as np
from tests.test_checkpoint import DT, boundary_at
from parscale.client import Client
c = Client(sys.argv[1], timeout=5)
ids = np.arange(40)
c.add(ids, np.linspace(5e-4, 3e-3, 40), 700.0)
k = 0
while True:
    c.step(k * DT, DT, ids, outputs=["T_mean"], **boundary_at("flux", k, ids.size))
    k += 1
    print(k, flush=True)
"""


@pytest.mark.slow
@pytest.mark.integration
def test_sigkill_loses_only_the_steps_since_the_last_checkpoint(tmp_path):
    scene, path, every = write_scene(tmp_path), tmp_path / "run.npz", 7
    a = Serve(
        tmp_path,
        "--scene",
        str(scene),
        "--checkpoint",
        str(path),
        "--checkpoint-every",
        str(every),
        name="a",
    )
    dem = subprocess.Popen(
        [sys.executable, "-c", KILL_CLIENT, a.address],  # cwd: the root
        cwd=Path(__file__).resolve().parent.parent,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 20
        while a.log().count("periodic checkpoint written") < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        a.proc.send_signal(signal.SIGKILL)  # mid-run: the DEM is stepping
        a.proc.wait(10)
    finally:
        dem.kill()
        replied = [int(line) for line in dem.communicate(timeout=10)[0].split()]
        a.stop()
    saved = read_checkpoint(path)
    k_saved = round(saved.state.time[0] / DT)
    assert k_saved >= 3 * every and k_saved % every == 0
    # at most K steps lost (-1: the DEM may die between a reply and printing it)
    assert -1 <= replied[-1] - k_saved <= every

    reference = ParticleSystem(Scene.from_file(scene))  # the run that never stopped
    ids = np.arange(40)
    reference.add(ids, np.linspace(5e-4, 3e-3, 40), 700.0)
    for k in range(k_saved):
        reference.advance(ids, DT, boundary_at("flux", k, ids.size))
        if (k + 1) % every == 0:  # a checkpoint: the run goes on from the nodes it saved
            reference.export_state()
    b = Serve(tmp_path, "--restore", str(path), name="b")
    try:
        with Client(b.address) as c:
            times = c.get(ids, ["time", "T_profile"])
            assert np.array_equal(times["time"], saved.state.time)  # the client can tell
            assert np.array_equal(times["T_profile"], reference.store.T)
            k0 = round(times["time"][0] / DT)
            for k in range(k0, k0 + 5):  # ... and resume
                out = c.step(
                    k * DT, DT, ids, outputs=["T_profile"], **boundary_at("flux", k, ids.size)
                )
                ref = reference.advance(
                    ids, DT, boundary_at("flux", k, ids.size), outputs=["T_profile"]
                )
                assert np.array_equal(out["T_profile"], ref.outputs["T_profile"])
    finally:
        b.stop()


def serve_fails(tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "parscale.server.cli",
            "serve",
            "--bind",
            "tcp://127.0.0.1:*",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=tmp_path,
    )


def test_cli_refuses_bad_restores_before_starting(saved, tmp_path):
    path, _ = saved
    _truncate(path)
    proc = serve_fails(tmp_path, "--restore", str(path))
    assert proc.returncode == 2
    assert f"{path}: truncated or corrupt .npz archive" in proc.stderr
    assert "listening" not in proc.stderr


def test_cli_refuses_conflicting_options(tmp_path, capsys):
    scene = write_scene(tmp_path)
    with pytest.raises(SystemExit) as info:
        main(["serve", "--restore", "run.npz", "--scene", str(scene)])
    assert info.value.code == 2
    assert re.search(
        r"argument --(restore|scene): not allowed with argument --(scene|restore)",
        capsys.readouterr().err,
    )
    assert main(["serve", "--scene", str(scene), "--checkpoint-every", "5"]) == 2
    assert "--checkpoint FILE" in capsys.readouterr().err
    assert (
        main(["serve", "--scene", str(scene), "--checkpoint", str(tmp_path / "no" / "run.npz")])
        == 2
    )
    assert "does not exist" in capsys.readouterr().err


def test_generated_doc_tables_match_the_code():
    text = DOC.read_text(encoding="utf-8")
    for name, block in generated_blocks().items():
        pattern = rf"<!-- BEGIN GENERATED {name} -->\n(.*?)\n<!-- END GENERATED {name} -->"
        found = re.search(pattern, text, re.S)
        assert found and found.group(1) == block, (
            f"server/CHECKPOINT.md block {name!r} is out of date; replace it with:\n\n{block}"
        )


def generated_blocks() -> dict[str, str]:
    header = [
        "| key | meaning |",
        "|---|---|",
        *(f"| `{k}` | {v} |" for k, v in HEADER_KEYS.items()),
    ]
    arrays = ["| array | dtype | shape | unit | required | meaning |", "|---|---|---|---|---|---|"]
    for name, a in ARRAYS.items():
        dtype = a.dtype.replace("|", "\\|")
        arrays.append(
            f"| `{name}` | `{dtype}` | {a.shape} | {a.unit} | "
            f"{'yes' if a.required else 'no'} | {a.doc} |"
        )
    return {"header": "\n".join(header), "arrays": "\n".join(arrays)}


if __name__ == "__main__":  # print the generated blocks of server/CHECKPOINT.md
    for block_name, block in generated_blocks().items():
        print(
            f"<!-- BEGIN GENERATED {block_name} -->\n{block}\n<!-- END GENERATED {block_name} -->\n"
        )


def test_the_accuracy_ledger_of_auto_is_saved_and_the_run_continues_bit_for_bit(tmp_path):
    """auto with solver.accuracy keeps a per-particle ledger of the error its skipping and
    lumping spent (and sorts its rows into blocks): both survive a checkpoint, so the
    restored run makes the same choices; without the ledger it would not."""
    scene = Scene.from_dict(
        {
            "grid": {"nodes": 12},  # radiating: auto looks
            "boundary": {"h_fluid": 100.0, "T_radiation": 600.0},
            "material": {
                "density": 1000.0,
                "heat_capacity": 300.0,
                "conductivity": 1.0,
                "emissivity": 0.5,
            },
            "solver": {"accuracy": 0.1},
        }
    )
    n = 600
    rng = np.random.default_rng(8)
    data = [{"T_fluid": 600.0 + 3.0 * np.sin(0.3 * k) + rng.normal(0.0, 0.3, n)} for k in range(30)]

    def run(system, k0, k1):
        return [system.advance(np.arange(n), DT, data[k], outputs=OUTPUTS) for k in range(k0, k1)]

    a = ParticleSystem(scene)
    a.add(np.arange(n), np.where(np.arange(n) % 2 == 0, 1e-5, 5e-3), 600.0)
    run(a, 0, 15)
    assert (a.store.extra("accuracy_spent") > 0).any()
    write_checkpoint(tmp_path / "a.npz", a)
    assert {"accuracy_spent", "episode_error"} <= set(
        read_checkpoint(tmp_path / "a.npz").state.extras
    )
    b = restore_system(tmp_path / "a.npz")
    for ra, rb in zip(run(a, 15, 30), run(b, 15, 30), strict=True):
        assert ra.report.methods == rb.report.methods
        for name in OUTPUTS:
            assert np.array_equal(ra.outputs[name], rb.outputs[name]), name
    cvode = restore_system(tmp_path / "a.npz", integrator="cvode")  # no ledger there
    assert "accuracy_spent" not in cvode.store.extra_names
