"""The messages between the shards of one sharded server, over MPI.

:class:`ShardLink` is the only place that talks MPI (mpi4py). Every message is one
byte buffer sent with a non-blocking ``Isend`` on one tag: a little-endian ``uint32``
length, a msgpack map ``{"k": kind, "p": params, "a": [[name, dtype, shape], ...]}``
and the raw bytes of the arrays in that order (no pickle). A shard reads messages
whenever it waits, in its service loop and while it waits for other shards inside a
request, so no shard ever blocks another.

Moving particles (:meth:`ShardLink.gather_here`): the shard that must step ids it does
not hold sends a ``claim`` to each id's home shard (``id % K``,
:class:`~parscale.server.shards.OwnerDirectory`). The home makes the claimer the owner
at once (competing claims are served in the order they arrive there), tells the
claimer how many shards will send (``route``) and tells each previous holder to ``send``
the ids to the claimer, which then holds them with their whole state. A holder defers a
``send`` of ids its own current request uses until that request is done: a request is
applied on one shard, with every particle in one place, exactly once.

Job-wide operations (checkpoints, load balance) are run by rank 0, one at a time: it
``freeze`` every shard (each answers once it is between requests, and then serves
MPI messages only), does the work, and ``thaw`` them. While all shards are frozen no
particle is on its way between two of them.
"""

from __future__ import annotations

import itertools
import logging
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server import shards as sh
from parscale.server.system import ParticleSystem

log = logging.getLogger("parscale.server")

#: MPI tag of every shard message.
TAG = 23
_LENGTH = struct.Struct("<I")


def pack(kind: str, params: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytearray:
    """One message as bytes (see the module docstring)."""
    arrays = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    header = msgpack.packb(
        {"k": kind, "p": params, "a": [[k, v.dtype.str, list(v.shape)] for k, v in arrays.items()]}
    )
    out = bytearray(_LENGTH.pack(len(header)))
    out += header
    for v in arrays.values():
        out += v.tobytes()
    return out


def unpack(buf: bytearray) -> tuple[str, dict[str, Any], dict[str, np.ndarray]]:
    """Inverse of :func:`pack`; the arrays are views of ``buf``."""
    (length,) = _LENGTH.unpack_from(buf, 0)
    header = msgpack.unpackb(bytes(buf[4 : 4 + length]))
    offset = 4 + length
    arrays = {}
    for name, dtype, shape in header["a"]:
        dt = np.dtype(dtype)
        count = int(np.prod(shape, dtype=np.int64))
        arrays[name] = np.frombuffer(buf, dt, count, offset).reshape(shape)
        offset += count * dt.itemsize
    return header["k"], header["p"], arrays


@dataclass
class _Wait:
    """What one operation of this shard waits for from the others."""

    routes: int = 0  # claim: homes that answered
    expect: int = 0  # claim: holders that will send states
    arrived: int = 0  # claim: states received
    unknown: list[np.ndarray] = field(default_factory=list)
    replies: dict[int, Any] = field(default_factory=dict)  # rank -> payload


class ShardLink:
    """One shard's side of the job: its MPI messages, its part of the directory.

    Parameters
    ----------
    comm : mpi4py.MPI.Intracomm
        The job's communicator (one rank per shard).
    system : ParticleSystem
        This shard's particles.
    idle_sleep : float
        s slept between two looks at MPI while waiting for another shard.

    """

    def __init__(self, comm, system: ParticleSystem, idle_sleep: float = 5e-5) -> None:
        from mpi4py import MPI

        self._mpi = MPI
        self.comm = comm
        self.rank = comm.Get_rank()
        self.size = comm.Get_size()
        self.system = system
        self.idle_sleep = idle_sleep
        self.directory = sh.OwnerDirectory()
        #: ids of the requests in progress: a ``send`` of any of them waits until it is done
        self.locked = np.zeros(0, np.int64)
        self._locks: list[np.ndarray] = []
        self.frozen = False
        self.stop_requested = False
        self._busy = 0  # nesting depth of operations in progress
        self._gathering = 0  # > 0 while a request waits for its particles
        self._deferred_sends: list[tuple[int, dict, dict]] = []
        self._deferred_freeze: list[int] = []  # coordinators waiting for this shard
        self._jobs: list[tuple[int, dict, dict]] = []  # rank 0: job requests queued
        self._calls: list[tuple[int, dict, dict]] = []  # requests of other shards, queued
        self._outgoing: list[tuple[Any, bytearray]] = []
        self._waits: dict[int, _Wait] = {}
        self._ops = itertools.count(1)
        self._status = MPI.Status()
        #: job work by kind: name -> callable(params) -> dict (set by the handler)
        self.job_handlers: dict[str, Callable[[dict], dict]] = {}
        #: what this shard answers to a ``gather`` of each kind (set by the handler)
        self.gather_handlers: dict[str, Callable[[dict], dict]] = {}
        #: requests another shard hands over (:meth:`call`): (params, arrays) -> (params,
        #: arrays); run between this shard's own requests, never while frozen
        self.call_handler: Callable[[dict, dict], tuple[dict, dict]] | None = None
        #: counters for ``stats``: particles received / sent, messages, wait time (s)
        self.counters = {
            "claims": 0,
            "yielded": 0,
            "moved_in": 0,
            "moved_out": 0,
            "messages_sent": 0,
            "messages_received": 0,
            "wait_time": 0.0,
        }
        self._dispatch: dict[str, Callable[[int, dict, dict], None]] = {
            "claim": self._on_claim,
            "route": self._on_route,
            "send": self._on_send,
            "state": self._on_state,
            "register": self._on_register,
            "registered": self._on_reply,
            "unregister": self._on_unregister,
            "unregistered": self._on_reply,
            "gather": self._on_gather,
            "gathered": self._on_reply,
            "job": self._on_job,
            "jobdone": self._on_reply,
            "freeze": self._on_freeze,
            "frozen": self._on_reply,
            "thaw": self._on_thaw,
            "stop": self._on_stop,
            "locate": self._on_locate,
            "located": self._on_reply,
            "call": self._on_call,
            "answer": self._on_answer,
        }

    # -- plumbing -----------------------------------------------------------------------
    def post(
        self, dest: int, kind: str, params: dict | None = None, arrays: dict | None = None
    ) -> None:
        """Send one message to shard ``dest`` (to this shard: handled at once)."""
        params, arrays = params or {}, arrays or {}
        if dest == self.rank:
            self._handle(self.rank, kind, params, arrays)
            return
        buf = pack(kind, params, arrays)
        request = self.comm.Isend([buf, self._mpi.BYTE], dest, TAG)
        self._outgoing.append((request, buf))
        self.counters["messages_sent"] += 1

    def poll(self) -> int:
        """Handle every message that has arrived; returns how many."""
        done = 0
        comm, status = self.comm, self._status
        while comm.Iprobe(self._mpi.ANY_SOURCE, TAG, status):
            source, n = status.Get_source(), status.Get_count(self._mpi.BYTE)
            buf = bytearray(n)
            comm.Recv([buf, self._mpi.BYTE], source, TAG)
            self.counters["messages_received"] += 1
            kind, params, arrays = unpack(buf)
            self._handle(source, kind, params, arrays)
            done += 1
        if self._outgoing:
            self._outgoing = [(r, b) for r, b in self._outgoing if not r.Test()]
        if not self._busy:
            self._idle_work()
        elif self._calls:
            self._serve_calls()
        return done

    def _handle(self, source: int, kind: str, params: dict, arrays: dict) -> None:
        self._dispatch[kind](source, params, arrays)

    def wait(self, done: Callable[[], bool]) -> None:
        """Serve MPI messages until ``done()``."""
        start = time.perf_counter()
        while not done():
            if not self.poll():
                time.sleep(self.idle_sleep)
        self.counters["wait_time"] += time.perf_counter() - start

    def _new_wait(self) -> tuple[int, _Wait]:
        op = next(self._ops)
        w = self._waits[op] = _Wait()
        return op, w

    # -- requests in progress -------------------------------------------------------------
    def begin(self, ids: np.ndarray | None = None) -> None:
        """A request starts: a ``send`` of ``ids`` waits until :meth:`end`."""
        self._busy += 1
        self._locks.append(np.zeros(0, np.int64) if ids is None else np.asarray(ids, np.int64))
        self.locked = np.concatenate(self._locks)

    def end(self) -> None:
        """The request is done: deferred sends go out, a waiting coordinator is answered."""
        self._busy -= 1
        self._locks.pop()
        self.locked = np.concatenate(self._locks) if self._locks else np.zeros(0, np.int64)
        if not self._busy:
            self._idle_work()

    def _idle_work(self) -> None:
        if self._deferred_sends:
            pending, self._deferred_sends = self._deferred_sends, []
            for source, params, arrays in pending:
                self._on_send(source, params, arrays)
        while self._deferred_freeze:
            self._freeze_for(self._deferred_freeze.pop(0))
        self._serve_calls()
        if self._jobs and self.rank == 0 and not self.frozen and not self._busy:
            self._run_job(*self._jobs.pop(0))

    # -- particles: claim, route, send, state ---------------------------------------------
    def gather_here(self, ids: np.ndarray) -> np.ndarray:
        """Bring every particle of ``ids`` to this shard; returns the ids nobody holds.

        Two requests on different shards that each hold particles the other needs would
        wait for each other; the one on the lower rank wins: a shard gathering particles
        hands its own over to a lower rank that asks (:meth:`_on_send`) and claims them
        again afterwards. The lower rank's request is then applied first (the other one,
        from the same ``t``, is refused with TIME_MISMATCH, as on one server).
        """
        ids = np.asarray(ids, np.int64)
        unknown: list[np.ndarray] = []
        while True:
            missing = ids[~self.system.store.contains(ids)] if ids.size else ids
            if unknown:
                missing = missing[~np.isin(missing, np.concatenate(unknown))]
            if missing.size == 0:
                return np.concatenate(unknown) if unknown else missing
            self.counters["claims"] += 1
            op, w = self._new_wait()
            homes = sh.home_of(missing, self.size)
            targets = np.unique(homes)
            self._gathering += 1
            try:
                for home in targets:
                    self.post(int(home), "claim", {"op": op}, {"ids": missing[homes == home]})
                self.wait(lambda w=w, n=targets.size: w.routes == n and w.arrived == w.expect)
            finally:
                self._gathering -= 1
                del self._waits[op]
            unknown += w.unknown

    def _on_claim(self, source: int, params: dict, arrays: dict) -> None:
        ids = arrays["ids"]
        before = self.directory.claim(ids, source)
        holders = np.unique(before[(before >= 0) & (before != source)])
        for holder in holders:
            self.post(
                int(holder),
                "send",
                {"op": params["op"], "to": source},
                {"ids": ids[before == holder]},
            )
        self.post(
            source,
            "route",
            {"op": params["op"], "expect": int(holders.size)},
            {"unknown": ids[before < 0]},
        )

    def _on_route(self, source: int, params: dict, arrays: dict) -> None:
        w = self._waits[params["op"]]
        w.routes += 1
        w.expect += params["expect"]
        if arrays["unknown"].size:
            w.unknown.append(np.array(arrays["unknown"]))

    def _on_send(self, source: int, params: dict, arrays: dict) -> None:
        ids = arrays["ids"]
        held = self.system.store.contains(ids)
        in_use = bool(self.locked.size) and bool(np.isin(ids, self.locked).any())
        if in_use and self._gathering and params["to"] < self.rank:
            in_use = False  # a lower rank needs them: it goes first (see gather_here)
            self.counters["yielded"] += 1
        if in_use or (not held.all() and self._busy):
            # in use by the request in progress, or on their way here: after the request
            self._deferred_sends.append((source, params, {"ids": np.array(ids)}))
            return
        # between requests nothing is on its way here: ids not held were removed
        state = sh.take_particles(self.system, ids[held])
        self.counters["moved_out"] += int(held.sum())
        self.post(
            params["to"],
            "state",
            {"op": params["op"], "integrator": state.integrator},
            {**sh.state_arrays(state), "gone": ids[~held]},
        )

    def _on_state(self, source: int, params: dict, arrays: dict) -> None:
        arrays = dict(arrays)
        gone = arrays.pop("gone")
        state = sh.state_from_arrays(arrays, params["integrator"])
        sh.put_particles(self.system, state)
        self.counters["moved_in"] += int(state.ids.size)
        w = self._waits.get(params["op"])
        if w is not None:
            w.arrived += 1
            if gone.size:
                w.unknown.append(np.array(gone))
        if self._deferred_sends and self._gathering:  # a lower rank may wait for these
            pending, self._deferred_sends = self._deferred_sends, []
            for args in pending:
                self._on_send(*args)

    # -- where particles are, without moving them ------------------------------------------
    def locate(self, ids: np.ndarray) -> np.ndarray:
        """The shard holding each id now (-1: nobody), from the ids' homes."""
        ids = np.asarray(ids, np.int64)
        owners = np.full(ids.size, -1, np.int64)
        if ids.size == 0:
            return owners
        op, w = self._new_wait()
        homes = sh.home_of(ids, self.size)
        targets = [int(h) for h in np.unique(homes)]
        for home in targets:
            self.post(home, "locate", {"op": op}, {"ids": ids[homes == home]})
        self.wait(lambda: len(w.replies) == len(targets))
        del self._waits[op]
        for home in targets:
            owners[homes == home] = w.replies[home]
        return owners

    def _on_locate(self, source: int, params: dict, arrays: dict) -> None:
        owners = self.directory.lookup(arrays["ids"])
        self.post(source, "located", {"op": params["op"], "rank": self.rank}, {"payload": owners})

    # -- requests handed to another shard ----------------------------------------------
    def call(self, dest: int, params: dict, arrays: dict) -> tuple[dict, dict]:
        """Have shard ``dest`` serve a request (:attr:`call_handler`); returns its answer."""
        op, w = self._new_wait()
        self.post(dest, "call", {"op": op, "request": params}, arrays)
        self.wait(lambda: bool(w.replies))
        del self._waits[op]
        return w.replies[dest]

    def _on_call(self, source: int, params: dict, arrays: dict) -> None:
        arrays = {k: np.array(v) for k, v in arrays.items()}
        if params["request"].get("op") == "read":  # reads change nothing: answered at once
            self._serve_call(source, params, arrays)
            return
        self._calls.append((source, params, arrays))
        self._serve_calls()

    def _serve_calls(self) -> None:
        """Serve handed-over requests while this shard holds no particles for one of its own.

        Also while it waits for another shard's answer to a request it handed over: two
        shards that hand each other requests at the same time then do not wait forever.
        """
        while self._calls and not self.frozen and not self.locked.size and not self._gathering:
            self._serve_call(*self._calls.pop(0))

    def _serve_call(self, source: int, params: dict, arrays: dict) -> None:
        answer, out = self.call_handler(params["request"], arrays)
        self.post(source, "answer", {"op": params["op"], "answer": answer}, out)
        self.system.finish_step()  # the rest of a deferred step, once the answer is out

    def _on_answer(self, source: int, params: dict, arrays: dict) -> None:
        self._waits[params["op"]].replies[source] = (params["answer"], dict(arrays))

    # -- membership: register, unregister --------------------------------------------------
    def register(self, ids: np.ndarray) -> np.ndarray:
        """Enter new ids as held here, all or none; returns those that exist already."""
        op, w = self._new_wait()
        homes = sh.home_of(ids, self.size)
        targets = [int(h) for h in np.unique(homes)]
        for home in targets:
            self.post(home, "register", {"op": op}, {"ids": ids[homes == home]})
        self.wait(lambda: len(w.replies) == len(targets))
        del self._waits[op]
        duplicates = [d for d in w.replies.values() if d.size]
        if duplicates:  # undo the homes that registered
            self.unregister(ids[np.isin(homes, [h for h, d in w.replies.items() if not d.size])])
            return np.concatenate(duplicates)
        return ids[:0]

    def unregister(self, ids: np.ndarray) -> None:
        """Remove ids from the directory (their homes answer before this returns)."""
        if ids.size == 0:
            return
        op, w = self._new_wait()
        homes = sh.home_of(ids, self.size)
        targets = [int(h) for h in np.unique(homes)]
        for home in targets:
            self.post(home, "unregister", {"op": op}, {"ids": ids[homes == home]})
        self.wait(lambda: len(w.replies) == len(targets))
        del self._waits[op]

    def _on_register(self, source: int, params: dict, arrays: dict) -> None:
        dup = self.directory.register(arrays["ids"], source)
        self.post(source, "registered", {"op": params["op"], "rank": self.rank}, {"payload": dup})

    def _on_unregister(self, source: int, params: dict, arrays: dict) -> None:
        self.directory.drop(arrays["ids"])
        self.post(
            source,
            "unregistered",
            {"op": params["op"], "rank": self.rank},
            {"payload": arrays["ids"][:0]},
        )

    def _on_reply(self, source: int, params: dict, arrays: dict) -> None:
        w = self._waits[params["op"]]
        w.replies[params["rank"]] = (
            arrays["payload"] if "payload" in arrays else params.get("payload")
        )

    def register_initial(self) -> None:
        """Collective, at start: enter every particle this shard holds in the directory."""
        ids = self.system.store.ids.copy()
        homes = sh.home_of(ids, self.size)
        order = np.argsort(homes, kind="stable")
        counts = np.bincount(homes, minlength=self.size).astype(np.int64)
        incoming = np.zeros(self.size, np.int64)
        self.comm.Alltoall(counts, incoming)
        got = np.zeros(int(incoming.sum()), np.int64)
        send_off = np.concatenate([[0], np.cumsum(counts)[:-1]])
        recv_off = np.concatenate([[0], np.cumsum(incoming)[:-1]])
        self.comm.Alltoallv(
            [ids[order], counts, send_off, self._mpi.INT64_T],
            [got, incoming, recv_off, self._mpi.INT64_T],
        )
        for r in range(self.size):
            part = got[recv_off[r] : recv_off[r] + incoming[r]]
            dup = self.directory.register(part, r)
            if dup.size:
                raise ParscaleError(
                    ErrorCode.CONFIG,
                    "the restored parts hold these ids more than once",
                    "--restore",
                    dup,
                )

    # -- the whole job: gather, jobs, freeze, stop -----------------------------------------
    def gather(self, what: str, params: dict | None = None) -> list[dict]:
        """Every shard's answer to ``what`` (:attr:`gather_handlers`), in rank order."""
        params = params or {}
        op, w = self._new_wait()
        for r in range(self.size):
            self.post(r, "gather", {"op": op, "what": what, "params": params})
        self.wait(lambda: len(w.replies) == self.size)
        del self._waits[op]
        return [w.replies[r] for r in range(self.size)]

    def _on_gather(self, source: int, params: dict, arrays: dict) -> None:
        payload = self.gather_handlers[params["what"]](params["params"])
        self.post(source, "gathered", {"op": params["op"], "rank": self.rank, "payload": payload})

    def job(self, kind: str, params: dict | None = None) -> dict:
        """Have rank 0 run job ``kind`` with every shard frozen; returns its result.

        Raises the job's ParscaleError, if any.
        """
        op, w = self._new_wait()
        self.post(0, "job", {"op": op, "kind": kind, "params": params or {}})
        self.wait(lambda: bool(w.replies))
        del self._waits[op]
        result = w.replies[0]
        if "error" in result:
            e = result["error"]
            raise ParscaleError(ErrorCode(e["code"]), e["message"], e["field"], e["ids"])
        return result["result"]

    def _on_job(self, source: int, params: dict, arrays: dict) -> None:
        if source == self.rank:  # rank 0's own request: it is the coordinator
            self._run_job(source, params, arrays)
            return
        self._jobs.append((source, params, arrays))
        if not self._busy and not self.frozen:
            self._idle_work()

    def _run_job(self, source: int, params: dict, arrays: dict) -> None:
        self.begin()
        try:
            self.freeze_all()
            try:
                reply = {"result": self.job_handlers[params["kind"]](params["params"])}
            except ParscaleError as err:
                reply = {
                    "error": {
                        "code": int(err.code),
                        "message": err.message,
                        "field": err.field,
                        "ids": [int(i) for i in np.asarray(err.ids)[:100]],
                    }
                }
            finally:
                self.thaw_all()
        finally:
            self.end()
        self.post(source, "jobdone", {"op": params["op"], "rank": 0, "payload": reply})

    def freeze_all(self) -> None:
        """Rank 0: wait until every other shard is frozen between requests."""
        op, w = self._new_wait()
        for r in range(1, self.size):
            self.post(r, "freeze", {"op": op})
        self.wait(lambda: len(w.replies) == self.size - 1)
        del self._waits[op]

    def thaw_all(self) -> None:
        """Rank 0: let every shard serve its clients again."""
        for r in range(1, self.size):
            self.post(r, "thaw")

    def _on_freeze(self, source: int, params: dict, arrays: dict) -> None:
        if self.locked.size:  # a request holds particles: answer when it is done
            self._deferred_freeze.append(params["op"])
        else:
            self._freeze_for(params["op"])

    def _freeze_for(self, op: int) -> None:
        self.frozen = True
        self.post(0, "frozen", {"op": op, "rank": self.rank})

    def _on_thaw(self, source: int, params: dict, arrays: dict) -> None:
        self.frozen = False

    def stop_all(self) -> None:
        """Ask every shard (this one too) to stop after its current request."""
        for r in range(self.size):
            self.post(r, "stop")

    def _on_stop(self, source: int, params: dict, arrays: dict) -> None:
        self.stop_requested = True

    def finish(self) -> None:
        """Collective, at stop: serve the others until every shard has stopped."""
        barrier = self.comm.Ibarrier()
        while not barrier.Test():
            if not self.poll():
                time.sleep(self.idle_sleep)
        while self._outgoing:
            self.poll()

    def summary(self) -> dict[str, Any]:
        """The link counters for ``stats``."""
        return {
            "rank": self.rank,
            "size": self.size,
            "directory_entries": len(self.directory),
            **self.counters,
        }
