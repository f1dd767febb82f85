"""Server round trip: what one DEM coupling step costs through a real ``parscale serve``.

    python -m bench.bench_server [--quick] [--out DIR] [--dem-step-ms D]
                                                      (default DIR: bench/out/server, D: 3)

A DEM client calls ``Client.step`` once per coupling step: three boundary arrays in
(``T_fluid``, ``h_fluid``, ``Q_contact``), three outputs back (``T_surface``, ``T_mean``,
``Q_surface``). For N = 1e3, 1e4, 1e5 particles this script starts real ``parscale serve``
processes (tcp on a free loopback port, and ipc) with the cooled-sphere scene (rho = 1000
kg/m^3, c = 300 J/(kg K), lambda = 1 W/(m K), h = 100 W/(m^2 K), T_fluid = 300 K, M = 20
nodes, integrator auto) and times the round trip against two baselines of the same run,
interleaved block by block so that machine noise hits all of them alike:

* ``in-process advance``: ``ParticleSystem.advance`` alone (the solve: no codec, no sockets);
* ``in-process handler``: ``encode_request`` -> ``RequestHandler.handle`` -> ``decode_reply``,
  everything a round trip does except the sockets.

The round trip is split with the server's counters (``stats``: ``solve_time``,
``handle_time`` - ``solve_time`` = decode/validate/encode, ``socket_time``), the client's
codec time (handler lane), and the client's socket calls timed by a proxy around the
client's ZeroMQ socket (send, the wait in poll, receive); the wait minus the server's
handle and socket time is the ZeroMQ transit and wake-ups. Process CPU time is recorded
too, to expose busy-waiting threads.

The ``tcp shm`` lane is a third server on tcp whose client shares a memory segment with it
(``Client(shared_memory=True)``, protocol/README.md 2.5): the arrays travel through
``/dev/shm`` and the messages are headers alone, what a DEM rank on the server's machine
gets by default. Its coupled lanes run with ``step`` and with ``step_start``.

A ``raw pyzmq echo`` lane (bare DEALER/ROUTER, the server busy as long as parscale's solve)
shows what ZeroMQ from Python costs without any of parscale's code. The whole measurement runs
twice, each in a fresh child process: with parscale's default of one BLAS thread (the rule of
``server/cli.py``), and with a threaded BLAS (all cores), servers and in-process lanes alike.

The lanes above step back to back. The ``coupled`` lanes (tcp, ipc: the same servers and
particles, in the same blocks) step like a DEM client coupling every step: ``Client.step``,
then D ms of DEM work busy-waited on ``time.perf_counter`` (computing, not sleeping), and
again. They record each ``Client.step`` call and what coupling adds per coupled step, loop
wall time / steps - D, next to the back-to-back round trip: a server that replies as soon as
the outputs are known and finishes its state update during the DEM's step adds less than its
back-to-back round trip, which back-to-back steps cannot show. The busy client holds one
core and the server needs the other, so on a 2-core machine shared with other jobs these
numbers are noisy.

Writes DIR/report.md, DIR/results.json and DIR/server_roundtrip.png. The targets (issue):
the whole round trip under 1 ms at 1e4 particles, where a LIGGGHTS DEM step costs ~3 ms, so
that coupling every step adds well under half of that (< 1 ms per coupled step); issue #21:
the shared-memory round trip at 1e4 particles, back to back, <= 0.5 ms.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np
import zmq
from parscale.client import Client
from parscale.protocol.codec import decode_reply, encode_request
from parscale.protocol.messages import Op, Request
from parscale.server.handler import RequestHandler
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from bench._common import (
    BLAS_THREADS,
    ROOT,
    Clock,
    limit_threads,
    load_average,
    machine_info,
    make_verdict,
    markdown_table,
    module_command,
    thread_counts,
    write_results,
)
from tests.support.server import ServerProcess

HERE = Path(__file__).resolve().parent

SCENE_TOML = """\
# cooled sphere (ParScale paper, Table 1), on the paper's finite-volume grid
[grid]
scheme = "fv"
nodes = 20
[material]
density = 1000.0
heat_capacity = 300.0
conductivity = 1.0
[boundary]
kind = "flux"
T_fluid = 300.0
h_fluid = 100.0
[solver]
integrator = "auto"
"""
RADIUS = 5e-3  # m
T0 = 800.0  # K
DT = 1e-3  # s, coupling step
H = 100.0  # W/(m^2 K), the same for every particle (one propagator class)
OUTPUTS = ("T_surface", "T_mean", "Q_surface")
TARGET_N, TARGET_MS, DEM_STEP_MS = 10_000, 1.0, 3.0
#: Issue #21's target for the shared-memory round trip at TARGET_N, back to back (ms).
TARGET_SHM_MS = 0.5
#: timed steps per lane and N (split into interleaved blocks), blocks
PLANS = {
    "full": ({1_000: 1600, 10_000: 320, 100_000: 32}, 8),
    "quick": ({1_000: 180, 10_000: 48, 100_000: 6}, 3),
}
WARMUP = 3
PING_REPEATS = {"full": 500, "quick": 100}
ADVANCE, HANDLER, TCP, IPC = "in-process advance", "in-process handler", "tcp", "ipc"
SHM = "tcp shm"  # tcp, the arrays through a shared-memory segment (protocol README 2.5)
ECHO = "raw pyzmq echo"
COUPLED = "coupled"
OVERLAPPED = "step_start"
LANES = (ADVANCE, HANDLER, TCP, IPC, SHM, ECHO)
SOCKETS = "server socket calls + zmq transit + wake-ups"
PARTS = (
    "solve",
    "server decode/validate/encode",
    "client encode+decode",
    "client socket calls",
    SOCKETS,
    "client other",
)
CLK_TCK = os.sysconf("SC_CLK_TCK")


def scene() -> Scene:
    return Scene.from_dict(tomllib.loads(SCENE_TOML))


def ms_summary(values) -> dict[str, float]:
    """min/median/p90/max/mean of seconds, in ms (``_common.summary`` has no p90)."""
    a = np.asarray(values, float) * 1e3
    return {
        "min": float(a.min()),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
        "mean": float(a.mean()),
    }


def load() -> str:
    avg = load_average()
    return " ".join(f"{x:.2f}" for x in avg) if avg else "unknown"


# -- machine and noise -----------------------------------------------------------------
def machine() -> dict:
    """``_common.machine_info`` plus what a transport benchmark needs (libzmq, BLAS)."""
    info = machine_info(("numpy", "pyzmq", "msgpack", "parscale"), repo=HERE.parent)
    blas = np.__config__.CONFIG.get("Build Dependencies", {}).get("blas", {})
    info["versions"] = {
        **info["versions"],
        "libzmq": zmq.zmq_version(),
        "blas": f"{blas.get('name', '?')} {blas.get('version', '')}",
    }
    info["kernel"] = platform.release()
    return info


def noise_sample(k: int = 7) -> list[float]:
    """Times (s) of a fixed Python + numpy workload: their spread is the machine's noise."""
    x = np.random.default_rng(0).random(20_000)
    out = []
    for _ in range(k):
        t = time.perf_counter()
        sum(i * i for i in range(20_000))
        np.sort(x)
        out.append(time.perf_counter() - t)
    return out


def machine_busy() -> tuple[float, float]:
    """CPU seconds used by all processes of the machine, and stolen by the hypervisor."""
    user, nice, system, _idle, _iowait, irq, softirq, steal = map(
        int, Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]
    )
    return (user + nice + system + irq + softirq) / CLK_TCK, steal / CLK_TCK


def process_cpu(pid: int) -> float:
    """CPU seconds (user + system, all threads) used so far by process ``pid``."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


# -- server process ----------------------------------------------------------------------
class BenchServer(ServerProcess):
    """A real ``parscale serve`` subprocess (tests.support's), logging at INFO to ``log_path``
    in its own session (Ctrl-C reaches only the bench), stopped with the ``shutdown`` op."""

    def __init__(self, scene_path: Path, bind: str, log_path: Path) -> None:
        super().__init__(
            log_path.parent,
            bind=bind,
            args=["--scene", str(scene_path)],
            name=log_path.stem,
            log_level="INFO",
            new_session=True,
            startup_timeout=30.0,
        )

    def stop(self, sig=None) -> int:
        if sig is None and self.proc.poll() is None:
            try:
                with Client(self.address, timeout=10.0, name="bench shutdown") as c:
                    c.shutdown()
                self.proc.wait(10)
                self.stopped_by = "shutdown op"
            except Exception:  # noqa: BLE001 - fall back to a signal, then kill
                pass
        return super().stop(sig)


class TimedSocket:
    """Wraps the client's ZeroMQ socket and adds up the time spent in send, poll and recv."""

    def __init__(self, socket: zmq.Socket) -> None:
        self._socket = socket
        self.totals = {"send": 0.0, "poll": 0.0, "recv": 0.0}

    def _timed(self, key: str, fn, *args, **kwargs):
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            self.totals[key] += time.perf_counter() - start

    def send_multipart(self, *args, **kwargs):
        return self._timed("send", self._socket.send_multipart, *args, **kwargs)

    def poll(self, *args, **kwargs):
        return self._timed("poll", self._socket.poll, *args, **kwargs)

    def recv_multipart(self, *args, **kwargs):
        return self._timed("recv", self._socket.recv_multipart, *args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._socket, name)


# -- lanes: one way each of doing a coupling step ----------------------------------------
class Lane:
    """Steps N particles again and again; records round trip, solve and counters."""

    name = ""

    def setup(self, ids: np.ndarray, boundary: dict[str, np.ndarray]) -> None:
        self.ids, self.boundary, self.t = ids, boundary, 0.0
        self.rtt: list[float] = []
        self.solve: list[float] = []
        self.warm: list[float] = []  # solve times of the warm-up steps
        self.totals: dict[str, float] = {}

    def one(self) -> tuple[float, float]:
        raise NotImplementedError

    def counters(self, start: bool) -> dict[str, float]:
        return {"bench_cpu": time.process_time()}

    def block(self, steps: int, record: bool = True) -> None:
        before = self.counters(start=True)
        wall = time.perf_counter()
        for _ in range(steps):
            rtt, solve = self.one()
            self.t += DT
            if record:
                self.rtt.append(rtt)
                self.solve.append(solve)
            else:
                self.warm.append(solve)
        wall = time.perf_counter() - wall
        after = self.counters(start=False)
        if record:
            for k, v in {"wall": wall, **{k: after[k] - before[k] for k in after}}.items():
                self.totals[k] = self.totals.get(k, 0.0) + v


class AdvanceLane(Lane):
    name = ADVANCE

    def setup(self, ids, boundary) -> None:
        super().setup(ids, boundary)
        self.system = ParticleSystem(scene())
        self.system.add(ids, RADIUS, T0)

    def one(self) -> tuple[float, float]:
        start = time.perf_counter()
        self.system.advance(self.ids, DT, self.boundary, t=self.t, outputs=OUTPUTS)
        elapsed = time.perf_counter() - start
        return elapsed, elapsed


class HandlerLane(Lane):
    """The client's and the server's code, bytes in and bytes out, without sockets."""

    name = HANDLER
    identity = b"bench"

    def setup(self, ids, boundary) -> None:
        super().setup(ids, boundary)
        self.handler = RequestHandler(ParticleSystem(scene()))
        self.req = 0
        self.call(
            Op.ADD,
            {"time": 0.0},
            {"ids": ids, "radius": np.full(ids.size, RADIUS), "T_initial": np.full(ids.size, T0)},
        )

    def call(self, op: Op, params: dict, arrays: dict):
        self.req += 1
        t0 = time.perf_counter()
        frames = encode_request(Request(op, self.req, params, arrays))
        t1 = time.perf_counter()
        out = self.handler.handle(self.identity, frames)
        t2 = time.perf_counter()
        reply = decode_reply(out).raise_for_error()
        t3 = time.perf_counter()
        self.last = (frames, out, t1 - t0, t3 - t2)
        return reply

    def one(self) -> tuple[float, float]:
        start = time.perf_counter()
        reply = self.call(
            Op.STEP,
            {"t": self.t, "dt": DT, "outputs": list(OUTPUTS)},
            {"ids": self.ids, **self.boundary},
        )
        elapsed = time.perf_counter() - start
        _, _, enc, dec = self.last
        self.totals["encode"] = self.totals.get("encode", 0.0) + enc
        self.totals["decode"] = self.totals.get("decode", 0.0) + dec
        return elapsed, reply.params["solve_time"]

    def counters(self, start: bool) -> dict[str, float]:
        h = self.handler
        return {**super().counters(start), "solve_time": h.solve_time, "handle_time": h.handle_time}


class ServerLane(Lane):
    def __init__(self, name: str, server: ServerProcess, shared_memory: bool = False) -> None:
        self.name, self.server = name, server
        self.client = Client(
            server.address, timeout=120.0, name=f"bench {name}", shared_memory=shared_memory
        )
        self.sock = self.client.socket = TimedSocket(self.client.socket)
        self.held: np.ndarray | None = None

    def setup(self, ids, boundary) -> None:
        super().setup(ids, boundary)
        if self.held is not None:
            self.client.remove(self.held)
        self.client.add(ids, RADIUS, T0, time=0.0)
        self.held = ids

    def one(self) -> tuple[float, float]:
        start = time.perf_counter()
        self.client.step(self.t, DT, self.ids, outputs=OUTPUTS, **self.boundary)
        elapsed = time.perf_counter() - start
        return elapsed, self.client.last_step_info["solve_time"]

    def counters(self, start: bool) -> dict[str, float]:
        # the proxy's totals are read so as to leave out the stats requests themselves
        sock = dict(self.sock.totals) if not start else None
        s = self.client.stats()
        out = {
            **super().counters(start),
            **{k: s[k] for k in ("solve_time", "handle_time", "socket_time")},
            "deferred_time": s.get("deferred_time", 0.0),  # servers that defer steps
            "server_cpu": process_cpu(self.server.proc.pid),
        }
        return {**out, **(sock or self.sock.totals)}

    def ping(self, k: int) -> dict[str, float]:
        times = []
        for _ in range(k):
            start = time.perf_counter()
            self.client.ping()
            times.append(time.perf_counter() - start)
        return ms_summary(times)


class CoupledLane:
    """A DEM client coupling every step: ``Client.step``, then ``dem`` s of busy-waited DEM
    work, again and again. Steps the particles (and the time) of a ``ServerLane``.

    ``overlap``: ``Client.step_start``, the DEM work, then ``PendingStep.result()`` (a DEM
    doing what does not need the outputs while the server integrates); the call time is
    then the client's time in the two calls.
    """

    def __init__(self, base: ServerLane, dem: float, overlap: bool = False) -> None:
        self.base, self.dem, self.overlap = base, dem, overlap
        self.name = f"{base.name} {COUPLED}" + (f" {OVERLAPPED}" if overlap else "")

    def setup(self, ids, boundary) -> None:  # after base.setup, which adds the particles
        self.call: list[float] = []  # each Client.step call, s
        self.solve: list[float] = []  # its reply's solve_time
        self.loops: list[tuple[int, float, float]] = []  # (steps, wall, mean call) per loop
        self.totals = {"wall": 0.0, "bench_cpu": 0.0, "server_cpu": 0.0, "dem_cpu": 0.0}

    def busy(self, until: float) -> None:
        while time.perf_counter() < until:  # computing, like a DEM: no sleep
            pass

    def server(self) -> dict[str, float]:
        s = self.base.client.stats()
        return {k: s.get(k, np.nan) for k in ("solve_time", "handle_time", "deferred_time")}

    def block(self, steps: int, record: bool = True) -> None:
        b, pid = self.base, self.base.server.proc.pid
        before = self.server()
        self.busy(time.perf_counter() + self.dem)  # the DEM step before the first coupled one
        calls, solves, dem_cpu = [], [], 0.0
        cpu0, server0 = time.process_time(), process_cpu(pid)
        wall = time.perf_counter()
        for _ in range(steps):
            start = time.perf_counter()
            if self.overlap:
                pending = b.client.step_start(b.t, DT, b.ids, outputs=OUTPUTS, **b.boundary)
                sent = time.perf_counter()
                cpu = time.thread_time()
                self.busy(sent + self.dem)  # the DEM's work while the server integrates
                dem_cpu += time.thread_time() - cpu
                worked = time.perf_counter()
                pending.result()
                stop = time.perf_counter()
                calls.append((sent - start) + (stop - worked))
            else:
                b.client.step(b.t, DT, b.ids, outputs=OUTPUTS, **b.boundary)
                stop = time.perf_counter()
                calls.append(stop - start)
            b.t += DT
            solves.append(b.client.last_step_info.get("solve_time", np.nan))
            if not self.overlap:
                cpu = time.thread_time()  # the core time the DEM work actually got
                self.busy(stop + self.dem)
                dem_cpu += time.thread_time() - cpu
        wall = time.perf_counter() - wall
        if record:  # the last step's deferred part is done by the stats reply
            for k, v in self.server().items():
                self.totals[k] = self.totals.get(k, 0.0) + v - before[k]
            self.call += calls
            self.solve += solves
            self.loops.append((steps, wall, float(np.mean(calls))))
            for k, v in (
                ("wall", wall),
                ("bench_cpu", time.process_time() - cpu0),
                ("server_cpu", process_cpu(pid) - server0),
                ("dem_cpu", dem_cpu),
            ):
                self.totals[k] += v

    def result(self, back_to_back: dict) -> dict:
        """Per loop: mean call and added time = wall / steps - dem; summaries over loops."""
        added = [wall / k - self.dem for k, wall, _ in self.loops]
        out = {
            "dem_step_ms": 1e3 * self.dem,
            "loops": len(self.loops),
            "steps_per_loop": self.loops[0][0],
            "added_ms": ms_summary(added),
            "call_loop_mean_ms": ms_summary([c for *_, c in self.loops]),
            "call_ms": ms_summary(self.call),
            "solve_ms": ms_summary(self.solve),
            "server_mean_ms": {
                k: 1e3 * self.totals[k] / len(self.call)
                for k in ("solve_time", "handle_time", "deferred_time")
            },
            "back_to_back_rtt_ms": {k: back_to_back["rtt_ms"][k] for k in ("median", "mean")},
            "cpu": {
                f"{k}_over_wall": self.totals[k] / self.totals["wall"]
                for k in ("bench_cpu", "server_cpu")
            },
        }
        dem_time = self.dem * sum(k for k, *_ in self.loops)
        out["cpu"]["dem_cpu_over_dem"] = self.totals["dem_cpu"] / dem_time if dem_time else np.nan
        out["added_ms"]["values"] = [1e3 * a for a in added]
        out["ratio_to_back_to_back"] = out["added_ms"]["median"] / back_to_back["rtt_ms"]["mean"]
        return out


class EchoLane(Lane):
    """The transport floor: a bare pyzmq DEALER against a bare ROUTER (``--echo-server``)
    that busy-waits as long as the parscale server's solve, then replies with frames of the
    sizes a parscale reply has. No codec, no validation, no parscale."""

    name = ECHO

    def __init__(self, log_path: Path) -> None:
        self._log = open(log_path, "w")  # closed in stop()
        self.proc = subprocess.Popen(
            module_command("bench.bench_server", "--echo-server"),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
            start_new_session=True,
        )
        address = self.proc.stdout.readline().strip()
        if not address:
            raise RuntimeError(f"echo server did not start:\n{log_path.read_text()}")
        self.context = zmq.Context()
        self.sock = self.context.socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(address)
        self.busy = 0.0

    def setup(self, ids, boundary) -> None:
        super().setup(ids, boundary)
        self.frames = [memoryview(a.view(np.uint8)) for a in (ids, *boundary.values())]

    def one(self) -> tuple[float, float]:
        header = struct.pack("<qd", self.ids.size, self.busy).ljust(160, b"\0")
        start = time.perf_counter()
        self.sock.send_multipart([header, *self.frames], copy=False)
        self.sock.recv_multipart(copy=False)
        return time.perf_counter() - start, self.busy

    def stop(self) -> None:
        with contextlib.suppress(zmq.ZMQError):
            self.sock.send_multipart([struct.pack("<qd", -1, 0.0)])
        self.sock.close()
        self.context.term()
        try:
            self.proc.wait(5)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            self.proc.wait()
        self._log.close()


def echo_server() -> None:
    """``--echo-server``: a bare ROUTER answering like a parscale server, without parscale."""
    context = zmq.Context()
    sock = context.socket(zmq.ROUTER)
    sock.bind("tcp://127.0.0.1:*")
    print(sock.getsockopt_string(zmq.LAST_ENDPOINT), flush=True)
    replies: dict[int, list] = {}
    while True:
        identity, header, *_ = sock.recv_multipart(copy=False)
        n, busy = struct.unpack("<qd", header.bytes[:16])
        if n < 0:
            break
        end = time.perf_counter() + busy
        while time.perf_counter() < end:
            pass
        if n not in replies:  # header, the 3 outputs, failed_ids (empty)
            replies = {n: [b"\0" * 157, *(np.zeros(n).view(np.uint8) for _ in OUTPUTS), b""]}
        sock.send_multipart([identity, *replies[n]], copy=False)
    sock.close()
    context.term()


# -- measurement (child process) -----------------------------------------------------------
def parts_of(lane: Lane, codec: dict[str, float]) -> dict[str, float]:
    """Mean seconds per step in each of PARTS."""
    k = len(lane.rtt)
    e = {key: v / k for key, v in lane.totals.items()}
    rtt = float(np.mean(lane.rtt))
    p = dict.fromkeys(PARTS, 0.0)
    if lane.name == ADVANCE:
        p["solve"] = rtt
        return p
    if lane.name == ECHO:  # its "solve" is the echo server's busy-wait
        busy = float(np.mean(lane.solve))
        p["solve"], p[SOCKETS] = busy, rtt - busy
        return p
    # a server that defers the rest of a step past its reply counts that part (deferred_time)
    # in solve_time but not in handle_time: back to back, the next request waits for it
    deferred = e.get("deferred_time", 0.0)
    p["solve"] = e["solve_time"]
    p["server decode/validate/encode"] = e["handle_time"] - e["solve_time"] + deferred
    p["client encode+decode"] = codec["encode"] + codec["decode"]
    if lane.name == HANDLER:
        p["client other"] = rtt - e["handle_time"] - p["client encode+decode"]
        return p
    # the client's wait less the server's handling: the server's own send/receive calls
    # (socket_time) are inside it, but not all of them on the critical path (see report)
    p[SOCKETS] = e["poll"] - e["handle_time"] - deferred
    p["client socket calls"] = e["send"] + e["recv"]
    p["client other"] = rtt - e["send"] - e["poll"] - e["recv"] - p["client encode+decode"]
    return p


def measure_n(
    n: int, steps: int, blocks: int, lanes: dict[str, Lane], coupled: dict[str, CoupledLane]
) -> dict:
    rng = np.random.default_rng(n)
    ids = np.arange(1, n + 1, dtype=np.int64) * 7  # sparse global ids, store order
    boundary = {
        "T_fluid": 300.0 + 5.0 * rng.standard_normal(n),
        "h_fluid": np.full(n, H),
        "Q_contact": 1e-3 * rng.standard_normal(n),
    }
    for lane in (*lanes.values(), *coupled.values()):  # coupled after their servers'
        lane.setup(ids, boundary)
        lane.block(WARMUP, record=False)
    echo = lanes.get(ECHO)
    if isinstance(echo, EchoLane):  # its server is kept as busy as parscale's
        echo.busy = float(np.median(lanes[TCP].warm))
    order = [*lanes.values(), *coupled.values()]
    per_block = max(1, steps // blocks)
    for b in range(blocks):  # interleaved, order rotated
        for lane in order[b % len(order) :] + order[: b % len(order)]:
            gc.collect()
            lane.block(per_block)
            if isinstance(echo, EchoLane) and lane.name == TCP:
                echo.busy = float(np.median(lane.solve))
    handler: HandlerLane = lanes[HANDLER]  # type: ignore[assignment]
    frames, out, *_ = handler.last
    codec = {k: handler.totals[k] / len(handler.rtt) for k in ("encode", "decode")}
    row = {
        "n": n,
        "steps": per_block * blocks,
        "blocks": blocks,
        "methods": lanes[TCP].client.last_step_info["methods"]  # type: ignore[attr-defined]
        if TCP in lanes
        else {},
        "bytes": {
            "request_header": len(frames[0]),
            "request": sum(memoryview(f).nbytes for f in frames),
            "reply_header": len(out[0]),
            "reply": sum(memoryview(f).nbytes for f in out),
        },
        "client_codec_ms": {k: v * 1e3 for k, v in codec.items()},
        "lanes": {},
        "coupled": {},
    }
    base = float(np.median(lanes[ADVANCE].rtt))
    for name, lane in lanes.items():
        rtt, solve = np.asarray(lane.rtt), np.asarray(lane.solve)
        tot, k = lane.totals, len(lane.rtt)
        cpu = {
            "bench_cpu_per_step_ms": 1e3 * tot["bench_cpu"] / k,
            "bench_cpu_over_wall": tot["bench_cpu"] / tot["wall"],
        }
        if "server_cpu" in tot:
            cpu.update(
                server_cpu_per_step_ms=1e3 * tot["server_cpu"] / k,
                server_cpu_over_wall=tot["server_cpu"] / tot["wall"],
                server_socket_time_ms=1e3 * tot["socket_time"] / k,
                client_wait_ms=1e3 * tot["poll"] / k,
            )
        row["lanes"][name] = {
            "rtt_ms": ms_summary(rtt),
            "solve_ms": ms_summary(solve),
            "transport_ms": ms_summary(rtt - solve),
            "ratio_to_in_process": float(np.median(rtt)) / base,
            "parts_mean_ms": {p: v * 1e3 for p, v in parts_of(lane, codec).items()},
            "cpu": cpu,
        }
    for name, lane in coupled.items():
        row["coupled"][name] = lane.result(row["lanes"][lane.base.name])
    return row


def measure_all(mode: str, out_dir: Path, dem: float) -> dict:
    """Everything for one thread environment; runs in a child process."""
    plan, blocks = PLANS[mode]
    clock = Clock()
    blas = os.environ.get(BLAS_THREADS, "1")
    threads = {BLAS_THREADS: blas, **thread_counts()}
    res: dict = {"threads": threads, "load_start": load(), "sizes": []}
    tag = f"blas-{blas}"
    noise = noise_sample()
    servers: dict[str, BenchServer] = {}
    with tempfile.TemporaryDirectory(prefix="psb") as tmp, contextlib.ExitStack() as stack:
        scene_path = Path(tmp) / "scene.toml"
        scene_path.write_text(SCENE_TOML)
        for name, bind in (
            (TCP, "tcp://127.0.0.1:*"),
            (IPC, f"ipc://{tmp}/parscale.sock"),
            (SHM, "tcp://127.0.0.1:*"),
        ):
            servers[name] = BenchServer(scene_path, bind, out_dir / f"server-{name}-{tag}.log")
            stack.callback(servers[name].stop)
        lanes: dict[str, Lane] = {ADVANCE: AdvanceLane(), HANDLER: HandlerLane()}
        for name, server in servers.items():
            lanes[name] = lane = ServerLane(name, server, shared_memory=name == SHM)
            stack.callback(lane.client.close)  # closes before its server stops
        lanes[ECHO] = echo = EchoLane(out_dir / f"echo-{tag}.log")
        stack.callback(echo.stop)
        coupled = {
            c.name: c
            for c in (
                *(CoupledLane(lanes[name], dem) for name in servers),
                CoupledLane(lanes[TCP], dem, overlap=True),
                CoupledLane(lanes[SHM], dem, overlap=True),
            )
        }
        res["ping_ms"] = {name: lanes[name].ping(PING_REPEATS[mode]) for name in servers}
        ours = [os.getpid(), *(s.proc.pid for s in servers.values())]
        (busy0, steal0), ours0 = machine_busy(), sum(map(process_cpu, ours))
        wall0 = time.perf_counter()
        for n, steps in plan.items():
            clock.log(f"{BLAS_THREADS} {blas}: N = {n}, {steps} steps per lane")
            row = measure_n(n, steps, blocks, lanes, coupled)
            res["sizes"].append(row)
            for name, e in row["lanes"].items():
                print(
                    f"    {name:20s} median {e['rtt_ms']['median']:8.3f} ms   solve "
                    f"{e['solve_ms']['median']:8.3f} ms   ratio "
                    f"{e['ratio_to_in_process']:5.2f}",
                    flush=True,
                )
            for name, e in row["coupled"].items():
                print(
                    f"    {name:20s} adds   {e['added_ms']['median']:8.3f} ms   call  "
                    f"{e['call_loop_mean_ms']['median']:8.3f} ms   ratio "
                    f"{e['ratio_to_back_to_back']:5.2f} (to back-to-back)",
                    flush=True,
                )
            noise += noise_sample()
        busy, steal = machine_busy()
        wall = time.perf_counter() - wall0
        res["background_cores"] = (busy - busy0 - sum(map(process_cpu, ours)) + ours0) / wall
        res["steal_cores"] = (steal - steal0) / wall
    res["stopped_by"] = {
        k: f"{s.stopped_by or 'already stopped'}, exit {s.proc.returncode}"
        for k, s in servers.items()
    }
    res["noise_ms"] = {"k": len(noise), **ms_summary(noise)}
    res["load_end"] = load()
    res["elapsed_s"] = clock()
    return res


def run_child(mode: str, out_dir: Path, threads: str | None, dem_ms: float) -> dict:
    env = dict(os.environ)
    if threads is not None:
        env[BLAS_THREADS] = threads
    with tempfile.NamedTemporaryFile(suffix=".json") as tmp:
        proc = subprocess.Popen(
            module_command(
                "bench.bench_server",
                "--out",
                str(out_dir),
                *(["--quick"] if mode == "quick" else []),
                "--dem-step-ms",
                repr(dem_ms),
                "--child",
                tmp.name,
            ),
            cwd=ROOT,
            env=env,
        )
        try:
            code = proc.wait()
        except KeyboardInterrupt:  # let the child stop its servers ('shutdown' op)
            proc.send_signal(signal.SIGINT)  # it has it already after a Ctrl-C: harmless
            proc.wait(60)
            raise
        if code:
            raise RuntimeError(f"measurement child failed with exit code {code}")
        return json.loads(Path(tmp.name).read_text())


# -- output ---------------------------------------------------------------------------------
def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    configs = results["configs"]
    ncols = len(next(iter(configs.values()))["sizes"])
    fig, axes = plt.subplots(
        len(configs), ncols, figsize=(4.4 * ncols, 3.9 * len(configs)), squeeze=False
    )
    for r, (label, cfg) in enumerate(configs.items()):
        for ax, row in zip(axes[r], cfg["sizes"], strict=True):
            x = np.arange(len(LANES))
            solve = np.array([row["lanes"][ln]["solve_ms"]["median"] for ln in LANES])
            transport = np.array(
                [max(row["lanes"][ln]["transport_ms"]["median"], 0.0) for ln in LANES]
            )
            med = [row["lanes"][ln]["rtt_ms"]["median"] for ln in LANES]
            p90 = [row["lanes"][ln]["rtt_ms"]["p90"] for ln in LANES]
            ax.bar(x, solve, 0.6, color="tab:blue", label="solve (median)")
            ax.bar(
                x,
                transport,
                0.6,
                bottom=solve,
                color="tab:red",
                label="transport = round trip − solve (median)",
            )
            ax.scatter(x, med, marker="D", color="k", zorder=3, label="round trip median")
            ax.scatter(x, p90, marker="_", s=300, color="k", zorder=3, label="round trip p90")
            for xi, v in zip(x, med, strict=True):
                ax.annotate(
                    f"{v:.3g}", (xi, v), textcoords="offset points", xytext=(9, 2), fontsize=7
                )
            bottom = solve + transport
            top = max(max(p90), bottom.max())
            if row["n"] == TARGET_N:
                ax.axhline(TARGET_MS, color="tab:purple", ls="--", label="target 1 ms")
                ax.axhline(TARGET_SHM_MS, color="tab:pink", ls="--", label="shm target 0.5 ms")
                ax.axhline(DEM_STEP_MS, color="tab:brown", ls=":", label="LIGGGHTS step 3 ms")
                top = max(top, DEM_STEP_MS)
            ax.set_ylim(0, 1.12 * top)
            ax.set_xticks(
                x,
                [
                    "advance\nin-process",
                    "handler\nin-process",
                    "tcp",
                    "ipc",
                    "tcp\nshm",
                    "raw pyzmq\necho (tcp)",
                ],
                fontsize=8,
            )
            ax.set_title(f"N = {row['n']:.0e}, {label}", fontsize=9)
            ax.set_ylabel("ms per coupling step", fontsize=8)
    handles, labels = axes[0][min(1, ncols - 1)].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="lower center",
        bbox_to_anchor=(0.5, 0.025),
        ncol=6,
        fontsize=8,
        frameon=False,
    )
    fig.text(
        0.5,
        0.005,
        "the split of the transport (server codec, client codec, sockets, ZeroMQ) is in report.md",
        ha="center",
        fontsize=7,
        color="0.4",
    )
    m = results["machine"]
    fig.suptitle(
        f"parscale step round trip, M = 20, 3 arrays in / 3 out: solve vs transport "
        f"({m['cpu']}, {m['logical_cores']} cores, {results['mode']}, "
        f"git {m.get('git', '?')})",
        fontsize=10,
    )
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def verdict(label: str, cfg: dict) -> tuple[bool, list[str]]:
    row = next(r for r in cfg["sizes"] if r["n"] == TARGET_N)
    tcp = row["lanes"][TCP]
    med = tcp["rtt_ms"]["median"]
    shm = row["lanes"][SHM]["rtt_ms"]
    ok = med < TARGET_MS  # each transport judged on its own figure
    ok_shm = shm["median"] < TARGET_MS
    p = tcp["parts_mean_ms"]
    total = tcp["rtt_ms"]["mean"]
    solve = row["lanes"][ADVANCE]["rtt_ms"]["median"]
    transport = tcp["transport_ms"]["median"]
    return ok, [
        f"**{'PASS' if ok else 'FAIL'}** ({label}): median tcp round trip at N = {TARGET_N} is "
        f"{med:.3f} ms (min {tcp['rtt_ms']['min']:.3f}, p90 {tcp['rtt_ms']['p90']:.3f}; ipc "
        f"median {row['lanes'][IPC]['rtt_ms']['median']:.3f}) against the {TARGET_MS} ms "
        f"target; {tcp['ratio_to_in_process']:.2f}x the in-process solve. "
        f"**{'PASS' if ok_shm else 'FAIL'}** through shared "
        f"memory (`{SHM}`, a client on the server's machine): the median is "
        f"{shm['median']:.3f} ms (min {shm['min']:.3f}, p90 {shm['p90']:.3f}), "
        f"{shm['median'] / med:.2f}x the frames'. "
        f"**{'PASS' if shm['median'] <= TARGET_SHM_MS else 'FAIL'}** against issue #21's "
        f"{TARGET_SHM_MS} ms for the shared-memory round trip.",
        f"Mean tcp round trip {total:.3f} ms = "
        + " + ".join(f"{k} {v:.3f} ({100 * v / total:.0f} %)" for k, v in p.items())
        + ".",
        f"The solve alone (in-process advance, median) takes {solve:.3f} ms and the transport "
        f"(round trip − server solve_time, median) {transport:.3f} ms"
        + (
            f"; even with no transport at all the solve misses the {TARGET_MS} ms budget"
            if solve >= TARGET_MS
            else ""
        )
        + ("; even with a free solve the transport misses it" if transport >= TARGET_MS else "")
        + ". "
        f"A bare pyzmq DEALER/ROUTER echo of frames of the same sizes, its server busy for "
        f"{row['lanes'][ECHO]['parts_mean_ms']['solve']:.3f} ms like parscale's, takes "
        f"{row['lanes'][ECHO]['transport_ms']['median']:.3f} ms beyond its busy time (median): "
        "what ZeroMQ from Python costs here without any of parscale's code.",
    ]


def coupled_verdict(label: str, cfg: dict) -> tuple[bool, list[str]]:
    row = next(r for r in cfg["sizes"] if r["n"] == TARGET_N)
    tcp, ipc = row["coupled"][f"{TCP} {COUPLED}"], row["coupled"][f"{IPC} {COUPLED}"]
    shm = row["coupled"][f"{SHM} {COUPLED}"]["added_ms"]
    added, b2b = tcp["added_ms"], tcp["back_to_back_rtt_ms"]
    ok = added["median"] < TARGET_MS  # each transport judged on its own figure
    ok_shm = shm["median"] < TARGET_MS
    return ok, [
        f"**{'PASS' if ok else 'FAIL'}** ({label}, tcp): coupling adds < {TARGET_MS:g} ms per "
        f"coupled step at N = 1e4 (with a {tcp['dem_step_ms']:g} ms DEM step): tcp adds "
        f"{added['median']:.3f} ms (median of {tcp['loops']} loops of {tcp['steps_per_loop']} "
        f"steps; min {added['min']:.3f}, max {added['max']:.3f}; ipc median "
        f"{ipc['added_ms']['median']:.3f}), {tcp['ratio_to_back_to_back']:.2f}x the "
        f"back-to-back tcp round trip of the same run (mean {b2b['mean']:.3f}, median "
        f"{b2b['median']:.3f} ms); the `Client.step` call itself takes "
        f"{tcp['call_loop_mean_ms']['median']:.3f} ms (loop means, median); the DEM work had "
        f"a core for {tcp['cpu']['dem_cpu_over_dem']:.2f} of its D, the server's CPU over the "
        f"loops' wall time is {tcp['cpu']['server_cpu_over_wall']:.2f}. "
        f"**{'PASS' if ok_shm else 'FAIL'}** through shared memory "
        f"(`{SHM} {COUPLED}`): coupling adds {shm['median']:.3f} ms (min {shm['min']:.3f}, max "
        f"{shm['max']:.3f}).",
        overlap_line(label, row, TCP),
        overlap_line(label, row, SHM),
    ]


def machine_verdicts(results: dict) -> list[dict]:
    """The verdicts of every configuration, one per transport and target (results.json)."""
    out = []
    for label, cfg in results["configs"].items():
        row = next(r for r in cfg["sizes"] if r["n"] == TARGET_N)
        for lane in (TCP, SHM):
            out.append(
                make_verdict(
                    f"median round trip, {lane}, N = {TARGET_N} ({label})",
                    row["lanes"][lane]["rtt_ms"]["median"],
                    TARGET_MS,
                    "<",
                    unit="ms",
                )
            )
        out.append(
            make_verdict(
                f"median round trip, {SHM}, N = {TARGET_N} ({label}): issue #21",
                row["lanes"][SHM]["rtt_ms"]["median"],
                TARGET_SHM_MS,
                "<=",
                unit="ms",
            )
        )
        for lane in (TCP, SHM):
            for kind in (COUPLED, f"{COUPLED} {OVERLAPPED}"):
                out.append(
                    make_verdict(
                        f"coupling adds per step, {lane} {kind}, N = {TARGET_N} ({label})",
                        row["coupled"][f"{lane} {kind}"]["added_ms"]["median"],
                        TARGET_MS,
                        "<",
                        unit="ms",
                    )
                )
    return out


def overlap_line(label: str, row: dict, lane: str) -> str:
    """The verdict of the coupled loop with ``Client.step_start`` (work overlapped)."""
    e = row["coupled"][f"{lane} {COUPLED} {OVERLAPPED}"]
    added = e["added_ms"]
    ok = added["median"] < TARGET_MS
    return (
        f"**{'PASS' if ok else 'FAIL'}** ({label}, `{lane}` with `Client.step_start`: "
        f"the DEM's {e['dem_step_ms']:g} ms of work between sending and fetching): coupling "
        f"adds {added['median']:.3f} ms per coupled step at N = 1e4 (min {added['min']:.3f}, "
        f"max {added['max']:.3f}; the client's time in its two calls "
        f"{e['call_loop_mean_ms']['median']:.3f} ms), against < {TARGET_MS:g} ms."
    )


def _f(x: float) -> str:
    return f"{x:.3f}"


def report(results: dict, path: Path) -> list[str]:
    m = results["machine"]
    facts = [
        (k, " ".join(f"{x:.2f}" for x in v) if isinstance(v, list | tuple) else v)
        for k, v in m.items()
        if not isinstance(v, dict)
    ]
    facts += [(k, v) for k, v in m["versions"].items()]
    for label, cfg in results["configs"].items():
        nz = cfg["noise_ms"]
        facts += [
            (
                f"{label}: thread variables",
                ", ".join(f"{k}={v}" for k, v in cfg["threads"].items()),
            ),
            (f"{label}: load average start / end", f"{cfg['load_start']} / {cfg['load_end']}"),
            (
                f"{label}: CPU used by other processes / stolen by the hypervisor",
                f"{cfg['background_cores']:.2f} / {cfg['steal_cores']:.2f} of "
                f"{m['logical_cores']} cores",
            ),
            (
                f"{label}: noise, fixed workload ms (min / median / max of {nz['k']})",
                f"{nz['min']:.2f} / {nz['median']:.2f} / {nz['max']:.2f} "
                f"(max/min {nz['max'] / nz['min']:.1f})",
            ),
        ]
    verdict_lines: list[str] = []
    for label, cfg in results["configs"].items():
        verdict_lines += [*verdict(label, cfg)[1], *coupled_verdict(label, cfg)[1], ""]
    out = [
        f"# Server round trip ({results['mode']})",
        "",
        f"`python -m bench.bench_server{' --quick' if results['mode'] == 'quick' else ''}`, "
        f"{results['elapsed_s']:.0f} s in all.",
        "",
        markdown_table(["machine", ""], facts, "ll"),
        "",
        "## Verdict (target: whole round trip < 1 ms at N = 1e4)",
        "",
        *verdict_lines,
        "## Method",
        "",
        "Cooled-sphere scene, M = 20, integrator auto (methods of the tcp server's last "
        "step: "
        + "; ".join(
            f"N = {row['n']:.0e}: {row['methods']}"
            for row in next(iter(results["configs"].values()))["sizes"]
        )
        + f"), dt = {DT} s. Per step 3 arrays in (T_fluid, h_fluid = {H} constant, "
        "Q_contact), 3 out (T_surface, T_mean, Q_surface). The lanes run interleaved in "
        "blocks (order rotated) in one process per configuration; each configuration is a "
        "fresh child process with its own two servers. *transport* = round trip − the "
        "step's server `solve_time`; *ratio* = median / median in-process advance. Parts "
        "are means per step: the server's are deltas of its `stats` over the timed steps "
        "(solve_time; handle_time − solve_time); client encode+decode is `encode_request` "
        "+ `decode_reply` timed in the handler lane; client socket calls (send + recv) and "
        "the wait (poll) are timed by a proxy around `Client.socket`; *" + SOCKETS + "* = "
        "client wait − server handle_time, what the round trip spends in ZeroMQ and the "
        "kernel at both ends; *client other* = round trip − everything timed on the client "
        "side. The server's own `socket_time` (its recv + send calls) is listed apart: it "
        "is not all on the critical path — its send call can return after the client "
        "already holds the reply (the server thread is preempted once ZeroMQ has the "
        "message), so subtracting it from the wait can go negative. CPU/wall: process CPU "
        "(all threads) over the lane's wall time; > 1 means more than one busy thread "
        "(BLAS workers), < 1 that the process waited (for its peer, or for a CPU on a "
        "loaded machine).",
        "",
        f"*Coupled loop* (lanes *tcp/ipc {COUPLED}*: the same servers and particles, in the "
        "same interleaved blocks): per block one loop of `Client.step`, then "
        f"D = {results['dem_step_ms']:g} ms of busy-waiting on `time.perf_counter` (a DEM "
        "computing, not sleeping), after one untimed D. *step call* = the loop's mean "
        "`Client.step` time (send to reply decoded); *added* = loop wall time / steps − D, "
        "what coupling every step adds to the DEM's step; both min / median / max over the "
        "loops. A server that replies as soon as the outputs are known and finishes its "
        "state update during the DEM's step makes *added* smaller than the back-to-back "
        "round trip; *added / back-to-back* = median added / mean back-to-back round trip "
        "of the same server (both are means over steps); *server after reply* = the "
        "server's `deferred_time` per step (`stats` deltas over the loops: the part of its "
        "steps it finished after replying; nan if it does not report it). The busy client "
        "holds one core "
        "and the server needs the other: *DEM CPU / D* = the bench thread's CPU time during "
        "the busy-waits / their wall time; below 1 the DEM was preempted (a real DEM step "
        "would then have lasted longer, which *added* does not show). *server CPU/wall* is "
        "over the loops' wall time. On 2 cores shared with other jobs these numbers are "
        "noisy.",
        "",
    ]
    for label, cfg in results["configs"].items():
        rows = [
            (
                f"{row['n']:.0e}",
                name,
                row["steps"],
                *(_f(e["rtt_ms"][k]) for k in ("min", "median", "p90", "max")),
                _f(e["solve_ms"]["median"]),
                _f(e["transport_ms"]["median"]),
                _f(e["transport_ms"]["p90"]),
                f"{e['ratio_to_in_process']:.2f}",
            )
            for row in cfg["sizes"]
            for name, e in row["lanes"].items()
        ]
        parts = []
        for row in cfg["sizes"]:
            for name, e in row["lanes"].items():
                c, remote = e["cpu"], "server_cpu_over_wall" in e["cpu"]
                parts.append(
                    (
                        f"{row['n']:.0e}",
                        name,
                        *(_f(e["parts_mean_ms"][k]) for k in PARTS),
                        _f(e["rtt_ms"]["mean"]),
                        _f(c["server_socket_time_ms"]) if remote else "",
                        f"{c['bench_cpu_over_wall']:.2f}",
                        f"{c['server_cpu_over_wall']:.2f}" if remote else "",
                    )
                )
        out += [
            f"## {label}",
            "",
            "### Round trip per step (ms)",
            "",
            markdown_table(
                [
                    "N",
                    "lane",
                    "steps",
                    "min",
                    "median",
                    "p90",
                    "max",
                    "solve median",
                    "transport median",
                    "transport p90",
                    "ratio",
                ],
                rows,
                "ll" + "r" * 9,
            ),
            "",
            "### Where the time goes (means per step, ms)",
            "",
            markdown_table(
                [
                    "N",
                    "lane",
                    *PARTS,
                    "mean round trip",
                    "server socket_time",
                    "bench CPU/wall",
                    "server CPU/wall",
                ],
                parts,
                "ll" + "r" * (len(PARTS) + 4),
            ),
            "",
            f"### Coupled loop: `Client.step`, then a {results['dem_step_ms']:g} ms DEM "
            "step (ms per coupled step)",
            "",
            markdown_table(
                [
                    "N",
                    "lane",
                    "loops x steps",
                    "step call min",
                    "call median",
                    "call max",
                    "added min",
                    "added median",
                    "added max",
                    "back-to-back mean",
                    "back-to-back median",
                    "added / back-to-back",
                    "server after reply",
                    "DEM CPU / D",
                    "server CPU/wall",
                ],
                [
                    (
                        f"{row['n']:.0e}",
                        name,
                        f"{e['loops']} x {e['steps_per_loop']}",
                        *(_f(e["call_loop_mean_ms"][k]) for k in ("min", "median", "max")),
                        *(_f(e["added_ms"][k]) for k in ("min", "median", "max")),
                        *(_f(e["back_to_back_rtt_ms"][k]) for k in ("mean", "median")),
                        f"{e['ratio_to_back_to_back']:.2f}",
                        _f(e["server_mean_ms"]["deferred_time"]),
                        f"{e['cpu']['dem_cpu_over_dem']:.2f}",
                        f"{e['cpu']['server_cpu_over_wall']:.2f}",
                    )
                    for row in cfg["sizes"]
                    for name, e in row["coupled"].items()
                ],
                "lll" + "r" * 12,
            ),
            "",
            "`ping` round trip (no arrays), ms: "
            + "; ".join(
                f"{k} min {_f(v['min'])} / median {_f(v['median'])} / p90 {_f(v['p90'])} / "
                f"max {_f(v['max'])}"
                for k, v in cfg["ping_ms"].items()
            )
            + ".",
            "",
            "Servers stopped by: "
            + "; ".join(f"{k}: {v}" for k, v in cfg["stopped_by"].items())
            + ".",
            "",
        ]
    first = next(iter(results["configs"].values()))
    out += [
        "## Bytes per step message (payload: header + array frames)",
        "",
        markdown_table(
            [
                "N",
                "request bytes (header)",
                "reply bytes (header)",
                "client encode ms",
                "client decode ms",
            ],
            [
                (
                    f"{row['n']:.0e}",
                    f"{row['bytes']['request']:,} ({row['bytes']['request_header']})",
                    f"{row['bytes']['reply']:,} ({row['bytes']['reply_header']})",
                    f"{row['client_codec_ms']['encode']:.4f}",
                    f"{row['client_codec_ms']['decode']:.4f}",
                )
                for row in first["sizes"]
            ],
        ),
        "",
        "![solve vs transport](server_roundtrip.png)",
        "",
    ]
    path.write_text("\n".join(out))
    return verdict_lines


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps (under a minute)")
    parser.add_argument(
        "--out",
        type=Path,
        default=HERE / "out" / "server",
        metavar="DIR",
        help="output directory (default bench/out/server)",
    )
    parser.add_argument(
        "--dem-step-ms",
        type=float,
        default=DEM_STEP_MS,
        metavar="D",
        help="DEM work (busy-wait) between two steps of the coupled loop, ms "
        f"(default {DEM_STEP_MS:g})",
    )
    parser.add_argument("--child", metavar="JSON", help=argparse.SUPPRESS)
    parser.add_argument("--echo-server", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    limit_threads()
    if args.echo_server:
        echo_server()
        return 0
    if args.dem_step_ms < 0:
        parser.error("--dem-step-ms must be >= 0")
    signal.signal(signal.SIGTERM, _interrupt)  # 'kill' cleans up like Ctrl-C does
    mode = "quick" if args.quick else "full"
    args.out.mkdir(parents=True, exist_ok=True)
    if args.child:
        Path(args.child).write_text(json.dumps(measure_all(mode, args.out, args.dem_step_ms / 1e3)))
        return 0
    clock = Clock()
    cores = str(os.cpu_count())
    configs: dict[str, str | None] = {"parscale default": None}  # the values: in the report
    if os.environ.get(BLAS_THREADS, "1") != cores:
        configs[f"threaded BLAS ({cores})"] = cores
    results = {
        "mode": mode,
        "machine": machine(),
        "scene_toml": SCENE_TOML,
        "dem_step_ms": args.dem_step_ms,
        "configs": {
            label: run_child(mode, args.out, threads, args.dem_step_ms)
            for label, threads in configs.items()
        },
    }
    results["elapsed_s"] = clock()
    results["pass"] = {label: verdict(label, cfg)[0] for label, cfg in results["configs"].items()}
    results["pass_coupled"] = {
        label: coupled_verdict(label, cfg)[0] for label, cfg in results["configs"].items()
    }
    write_results(args.out / "results.json", results, machine_verdicts(results))
    plot(results, args.out / "server_roundtrip.png")
    print("\n".join(report(results, args.out / "report.md")))
    print(
        f"wrote {args.out}/report.md, results.json, server_roundtrip.png "
        f"({results['elapsed_s']:.0f} s)"
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("bench_server: interrupted (servers stopped)", file=sys.stderr)
        sys.exit(130)
