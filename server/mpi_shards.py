"""``mpirun -np K parscale serve``: one logical server of K shards.

Every MPI rank is a shard: it holds a share of the particles in its own
:class:`~parscale.server.system.ParticleSystem`, binds its own ZeroMQ endpoint
(:func:`~parscale.server.shards.shard_endpoint`) and serves the clients that connect
there exactly like a single server. :class:`ShardHandler` adds what makes the K shards
one server (docs/cluster.md):

* ``hello`` returns the map of all shards' endpoints (``shards``);
* a ``step``, ``set`` or ``remove`` naming particles another shard holds first brings
  them here with their state (:meth:`~parscale.server.mpi_link.ShardLink.gather_here`),
  then runs as on a single server: a step is applied once, per-particle time refuses a
  second one; a ``get`` is answered by each holder and moves nothing;
* ``add`` enters new ids in the directory (DUPLICATE_ID across all shards);
* ``stats`` and ``ping`` answer for the whole job; ``checkpoint`` writes every shard's
  part and a manifest (:mod:`~parscale.server.shard_checkpoint`); ``shutdown`` stops
  every shard;
* after every ``--rebalance-every`` step requests of rank 0, shards that worked more hand
  particles to those that worked less (:func:`~parscale.server.shards.balance_plan`);
  the shard that lent them forwards their steps to the new holder.

A rank that dies ends the job (MPI's model): restart it from the last checkpoint.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np
import zmq
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.messages import Op, Request
from parscale.server import shard_checkpoint as sc
from parscale.server import shards as sh
from parscale.server.checkpoint import CheckpointInfo, read_checkpoint, write_checkpoint
from parscale.server.clients import ClientRecord
from parscale.server.handler import Handled, RequestHandler
from parscale.server.mpi_link import ShardLink
from parscale.server.service import Service, ServiceOptions
from parscale.server.store import check_unique
from parscale.server.system import ParticleSystem

log = logging.getLogger("parscale.server")

#: Longest endpoint string exchanged between the ranks at start, bytes.
ENDPOINT_BYTES = 256


class ShardHandler(RequestHandler):
    """A :class:`RequestHandler` that is one shard of a sharded server.

    Parameters
    ----------
    system : ParticleSystem
        This shard's particles.
    link : ShardLink
        Its MPI side.
    rebalance_every : int
        Rank 0 balances the load after every this many of its step requests (0: never).
    **kwargs
        As for :class:`RequestHandler`.

    """

    def __init__(
        self, system: ParticleSystem, link: ShardLink, rebalance_every: int = 0, **kwargs: Any
    ) -> None:
        super().__init__(system, **kwargs)
        self.link = link
        self.endpoints: list[str] = []
        self.rebalance_every = int(rebalance_every)
        self.rebalances = 0
        self._steps_since_balance = 0
        #: clients whose requests another shard serves: routing id -> that shard's rank
        self.forward: dict[bytes, int] = {}
        #: integration time (s) of each client's requests served here since the last
        #: balance, keyed "ORIGIN:ROUTING_ID_HEX"
        self.client_work: dict[str, float] = {}
        #: the operations on particles, served here
        self._local_ops = {
            Op.ADD: self._shard_add,
            Op.REMOVE: self._with_particles(self._shard_remove),
            Op.STEP: self._with_particles(self._step),
            Op.GET: self._shard_get,
            Op.SET: self._with_particles(self._set),
        }
        d = self._dispatch
        for op in self._local_ops:
            d[op] = self._routed(op)
        d[Op.HELLO] = self._shard_hello
        d[Op.CHECKPOINT] = self._shard_checkpoint
        d[Op.STATS] = self._shard_stats
        d[Op.PING] = self._shard_ping
        d[Op.SHUTDOWN] = self._shard_shutdown
        link.gather_handlers.update(
            stats=lambda p: self._local_stats(),
            ping=lambda p: {"rank": link.rank, "time": time.time(), "particles": system.n},
            write_part=self._write_part,
            work=lambda p: dict(self.client_work),
            retarget=self._retarget,
        )
        link.job_handlers.update(checkpoint=self._job_checkpoint, rebalance=self._job_rebalance)
        link.call_handler = self._serve_handed_over

    # -- load balance: requests served on another shard -----------------------------------
    def _routed(self, op: Op):
        """Serve ``op`` here, or on the shard this client's requests were handed to."""
        local = self._local_ops[op]

        def serve(request: Request, record: ClientRecord) -> Handled:
            target = self.forward.get(record.identity)
            if target is None:
                return self._timed(local, request, record, self.link.rank)
            answer, arrays = self.link.call(
                target,
                {
                    "op": op.value,
                    "params": request.params,
                    "client": record.identity.hex(),
                    "origin": self.link.rank,
                },
                request.arrays,
            )
            if "error" in answer:
                e = answer["error"]
                raise ParscaleError(ErrorCode(e["code"]), e["message"], e["field"], e["ids"])
            return answer["params"], arrays

        return serve

    def _timed(self, serve, request: Request, record: ClientRecord, origin: int) -> Handled:
        """``serve`` the request, adding its work (:func:`work_done`) to the client's."""
        before = _work_counters(self.system)
        try:
            return serve(request, record)
        finally:
            key = f"{origin}:{record.identity.hex()}"
            done = work_done(before, _work_counters(self.system))
            self.client_work[key] = self.client_work.get(key, 0.0) + done

    def _serve_handed_over(self, params: dict, arrays: dict) -> tuple[dict, dict]:
        """A request another shard handed over (its client's requests are served here)."""
        if params["op"] == "read":  # outputs of particles held here (see _shard_get)
            ids = arrays["ids"]
            if not self.system.store.contains(ids).all():
                return {"missing": True}, {}
            return {}, self.system.outputs(ids, params["fields"])
        op = Op(params["op"])
        record = ClientRecord(bytes.fromhex(params["client"]), name=f"via {params['origin']}")
        try:
            out, arrays = self._timed(
                self._local_ops[op],
                Request(op, 0, params["params"], arrays),
                record,
                params["origin"],
            )
        except ParscaleError as err:
            return {"error": _error_map(err)}, {}
        self.requests[op.value] = self.requests.get(op.value, 0) + 1
        return {"params": out}, arrays

    def _retarget(self, params: dict) -> dict:
        """Apply the moves of a balance that concern this shard's clients; restart the count."""
        for key, target in params["moves"]:
            origin, identity = key.split(":")
            if int(origin) == self.link.rank:
                if target == self.link.rank:
                    self.forward.pop(bytes.fromhex(identity), None)
                else:
                    self.forward[bytes.fromhex(identity)] = target
        self.client_work = {}
        self.rebalances += 1
        return {}

    # -- requests on particles ----------------------------------------------------------
    def _with_particles(self, serve):
        """``serve`` after every particle of the request's ``ids`` is on this shard."""

        def wrapped(request: Request, record: ClientRecord) -> Handled:
            ids = request.arrays["ids"]
            check_unique(ids)
            self.link.begin(ids)
            try:
                unknown = self.link.gather_here(ids)
                if unknown.size:
                    raise ParscaleError(
                        ErrorCode.UNKNOWN_ID, "no particle with these ids", "ids", unknown
                    )
                return serve(request, record)
            finally:
                self.link.end()

        return wrapped

    def _shard_hello(self, request: Request, record: ClientRecord) -> Handled:
        params, arrays = self._hello(request, record)
        params["shards"] = {
            "rank": self.link.rank,
            "size": self.link.size,
            "endpoints": list(self.endpoints),
        }
        return params, arrays

    def _shard_add(self, request: Request, record: ClientRecord) -> Handled:
        ids = request.arrays["ids"]
        check_unique(ids)
        self.link.begin(ids)
        try:
            duplicates = self.link.register(ids)
            if duplicates.size:
                raise ParscaleError(
                    ErrorCode.DUPLICATE_ID,
                    "particles with these ids already exist",
                    "ids",
                    duplicates,
                )
            try:
                return self._add(request, record)
            except BaseException:
                self.link.unregister(ids)
                raise
        finally:
            self.link.end()

    def _shard_get(self, request: Request, record: ClientRecord) -> Handled:
        """``get`` without moving particles: each holder answers for its own.

        Reading moves nothing, so a client that reads every particle (output, monitoring)
        does not pull them all to its shard. The particles held here stay here meanwhile;
        one that moves between the look-up and the read is looked up again.
        """
        ids = request.arrays["ids"]
        check_unique(ids)
        fields = request.params["fields"]
        held = self.system.store.contains(ids)
        if held.all():
            return self._get(request, record)
        self.link.begin(ids[held])
        try:
            parts = [(np.flatnonzero(held), self.system.outputs(ids[held], fields))]
            todo = np.flatnonzero(~held)
            for attempt in range(20):  # a particle on its way is read where it arrives
                owners = self.link.locate(ids[todo])
                if (owners < 0).any():
                    raise ParscaleError(
                        ErrorCode.UNKNOWN_ID,
                        "no particle with these ids",
                        "ids",
                        ids[todo][owners < 0],
                    )
                moved = []
                for owner in np.unique(owners):
                    at = todo[owners == owner]
                    answer, out = self.link.call(
                        int(owner), {"op": "read", "fields": fields}, {"ids": ids[at]}
                    )
                    if "missing" in answer:
                        moved.append(at)
                        continue
                    parts.append((at, out))
                if not moved:
                    break
                todo = np.concatenate(moved)
                pause = time.perf_counter() + 1e-3 * (attempt + 1)
                self.link.wait(lambda pause=pause: time.perf_counter() > pause)
            else:
                raise ParscaleError(ErrorCode.INTERNAL, "particles kept moving while read", "ids")
        finally:
            self.link.end()
        return {}, _assemble(ids.size, parts, fields)

    def _shard_remove(self, request: Request, record: ClientRecord) -> Handled:
        out = self._remove(request, record)
        self.link.unregister(request.arrays["ids"])
        return out

    def after_reply(self) -> None:
        """As for one server; then rank 0 counts its steps towards the next balance."""
        super().after_reply()
        if self.rebalance_every and self.link.rank == 0:
            steps = self.requests.get("step", 0)
            if steps - self._steps_since_balance >= self.rebalance_every:
                self._steps_since_balance = steps
                try:
                    self.link.job("rebalance")
                except ParscaleError as err:
                    log.error("rebalance failed: %s", err)

    # -- the whole job ---------------------------------------------------------------------
    def _local_stats(self) -> dict:
        params, _ = self._stats(None, None)
        params["shard"] = {**self.link.summary(), "rebalances": self.rebalances}
        return params

    def _shard_stats(self, request: Request, record: ClientRecord) -> Handled:
        stats = sh.merge_stats(self.link.gather("stats"))
        stats["shard_count"] = self.link.size
        return stats, {}

    def _shard_ping(self, request: Request, record: ClientRecord) -> Handled:
        answers = self.link.gather("ping")
        return {
            "time": time.time(),
            "shards": self.link.size,
            "ranks": [a["rank"] for a in answers],
            "particles": [a["particles"] for a in answers],
        }, {}

    def _shard_shutdown(self, request: Request, record: ClientRecord) -> Handled:
        log.info("shutdown requested by client %s: stopping every shard", record.identity.hex())
        self.link.stop_all()
        return {}, {}

    def _shard_checkpoint(self, request: Request, record: ClientRecord) -> Handled:
        self.checkpointer.target(request.params.get("name"))  # refuse a bad name here
        info = self.link.job("checkpoint", {"name": request.params.get("name")})
        log.info("job checkpoint written on request of %s: %s", record.identity.hex(), info)
        return info, {}

    def _write_part(self, params: dict) -> dict:
        """Write this shard's part of the job checkpoint ``params["name"]``."""
        try:
            target = self.checkpointer.target(params.get("name"))
            path = sc.part_path(target, self.link.rank, self.link.size)
            info = write_checkpoint(path, self.system)
        except ParscaleError as err:
            return {"error": err.message, "field": err.field}
        self.checkpointer.written += 1
        return {
            "path": str(info.path),
            "particles": info.particles,
            "bytes": info.bytes,
            "seconds": info.seconds,
        }

    def _job_checkpoint(self, params: dict) -> dict:
        """Rank 0, every shard frozen: all parts, then the manifest."""
        target = self.checkpointer.target(params.get("name"))
        parts = self.link.gather("write_part", params)
        failed = [p for p in parts if "error" in p]
        if failed:
            raise ParscaleError(ErrorCode.INVALID_VALUE, failed[0]["error"], failed[0]["field"])
        info = sc.write_manifest(target, [_info(p) for p in parts])
        return {
            "path": str(info.path),
            "particles": info.particles,
            "bytes": info.bytes,
            "seconds": info.seconds,
        }

    def _job_rebalance(self, params: dict) -> dict:
        """Rank 0, every shard frozen: each shard's work per client, then the moves."""
        work = self.link.gather("work")
        plan = sh.client_plan(work)
        self.link.gather("retarget", {"moves": [[m.client, m.target] for m in plan]})
        loads = [round(sum(w.values()), 6) for w in work]
        log.info(
            "rebalance: work per shard %s (particle-steps x (1 + RHS)); %d clients moved %s",
            loads,
            len(plan),
            plan,
        )
        return {"moves": len(plan)}

    def final_checkpoint(self) -> bool:
        """Collective at stop: every shard writes its part, rank 0 the manifest."""
        if self.checkpointer.path is None:
            return True
        part = self._write_part({})
        mine = np.array(
            [0.0, 0.0, 0.0, 0.0]
            if "error" in part
            else [1.0, part["particles"], part["bytes"], part["seconds"]]
        )
        everyone = np.zeros((self.link.size, 4))
        self.link.comm.Allgather(mine, everyone)
        if not everyone[:, 0].all():
            log.error("final checkpoint: a shard could not write its part: %s", part)
            return False
        if self.link.rank == 0:
            parts = [
                CheckpointInfo(
                    sc.part_path(self.checkpointer.path, r, self.link.size),
                    int(row[1]),
                    int(row[2]),
                    float(row[3]),
                )
                for r, row in enumerate(everyone)
            ]
            info = sc.write_manifest(self.checkpointer.path, parts)
            log.info("final job checkpoint written: %s", info.path)
        return True


def _work_counters(system: ParticleSystem) -> tuple[int, int]:
    """Particle-steps so far, and right-hand-side evaluations of the integrator so far."""
    rhs = sum(v for k, v in system.integrator.totals.items() if k.split(".")[-1] == "rhs")
    return system.particle_steps, rhs


def work_done(before: tuple[int, int], after: tuple[int, int]) -> float:
    """Work between two :func:`_work_counters`: particle-steps x (1 + RHS evaluations).

    From the step reports' counters, so the same run always balances the same way: an
    exact step costs one unit per particle, a CVODE or Rosenbrock batch one per particle
    and right-hand side it evaluated (stiff, igniting particles need many).
    """
    return float((after[0] - before[0]) * (1 + after[1] - before[1]))


def _assemble(n: int, parts: list[tuple[np.ndarray, dict]], fields: list[str]) -> dict:
    """Outputs for ``n`` ids from pieces ``(positions, outputs)``, in the request's order."""
    out = {}
    for name in fields:
        first = next(values[name] for _, values in parts if name in values)
        whole = np.empty((n, *first.shape[1:]), first.dtype)
        for at, values in parts:
            whole[at] = values[name]
        out[name] = whole
    return out


def _error_map(err: ParscaleError) -> dict:
    """A ParscaleError as a map for a shard message (at most 100 ids)."""
    return {
        "code": int(err.code),
        "message": err.message,
        "field": err.field,
        "ids": [int(i) for i in np.asarray(err.ids).ravel()[:100]],
    }


def _info(p: dict) -> CheckpointInfo:
    from pathlib import Path

    return CheckpointInfo(Path(p["path"]), p["particles"], p["bytes"], p["seconds"])


class ShardService(Service):
    """The ZeroMQ loop of one shard: its own clients, and the other shards' messages."""

    #: s the socket is polled before MPI is looked at again (MPI messages wait this long)
    mpi_poll = 1e-3

    def serve_forever(self) -> None:
        """Serve clients and shard messages until this or any shard stops."""
        link: ShardLink = self.handler.link
        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        timeout_ms = max(round(self.mpi_poll * 1000), 1)  # whole ms (zmq_poll)
        next_expire = time.monotonic() + self.options.poll_interval
        try:
            while not self._stop and not link.stop_requested:
                if link.frozen:  # rank 0 runs a job: MPI messages only
                    if not link.poll():
                        time.sleep(link.idle_sleep)
                    continue
                if poller.poll(timeout_ms):
                    self._serve_one()
                link.poll()
                if time.monotonic() >= next_expire:
                    self._expire()
                    next_expire = time.monotonic() + self.options.poll_interval
        finally:
            link.stop_all()
            link.finish()
            self.close()


# -- start ------------------------------------------------------------------------------


def restore_shard(path, rank: int, shards: int, integrator: str | None) -> ParticleSystem:
    """A shard's share of the job checkpoint (or single checkpoint) ``path``."""
    manifest = sc.read_manifest(path)
    share = sh.restore_share(len(manifest.parts), shards, rank)
    states, scene = [], None
    for part, piece, pieces in share:
        ckpt = read_checkpoint(sc.check_part(manifest, part))
        scene = ckpt.scene
        states.append(sh.slice_state(ckpt.state, piece, pieces))
    if scene is None:
        raise ParscaleError(ErrorCode.CONFIG, f"{manifest.path}: no parts", "--restore")
    return ParticleSystem.from_state(scene, sh.merge_states(states), integrator)


def _all_endpoints(comm, endpoint: str) -> list[str]:
    raw = endpoint.encode()
    if len(raw) > ENDPOINT_BYTES:
        raise ParscaleError(ErrorCode.CONFIG, f"endpoint {endpoint!r} is too long", "--bind")
    mine = np.zeros(ENDPOINT_BYTES, np.uint8)
    mine[: len(raw)] = np.frombuffer(raw, np.uint8)
    everyone = np.zeros((comm.Get_size(), ENDPOINT_BYTES), np.uint8)
    comm.Allgather(mine, everyone)
    return [bytes(row).rstrip(b"\0").decode() for row in everyone]


def serve_sharded(args, options: ServiceOptions, handler_kwargs: dict, new_system) -> int:
    """Run this rank's shard of ``parscale serve`` under mpirun; returns the exit code.

    ``new_system()`` builds the scene's empty system (no ``--restore``). Any error
    before serving aborts the whole job (``MPI_Abort``): no rank serves alone.
    """
    from mpi4py import MPI

    comm = MPI.COMM_WORLD
    rank, size = comm.Get_rank(), comm.Get_size()
    logging.basicConfig(
        level=args.log_level,
        stream=sys.stderr,
        format=f"%(asctime)s %(levelname)s %(name)s[rank {rank}/{size}]: %(message)s",
        force=True,
    )
    try:
        if args.checkpoint_every:
            raise ParscaleError(
                ErrorCode.CONFIG,
                "periodic checkpoints are not available with several shards; send "
                "'checkpoint' requests (or rely on the one written at stop)",
                "--checkpoint-every",
            )
        if args.restore:
            system = restore_shard(args.restore, rank, size, args.integrator)
            log.info("restored %d particles from %s", system.n, args.restore)
        else:
            system = new_system()
        link = ShardLink(comm, system)
        link.register_initial()
        handler = ShardHandler(
            system, link, rebalance_every=getattr(args, "rebalance_every", 0), **handler_kwargs
        )
        service = ShardService(
            handler, replace(options, bind=sh.shard_endpoint(options.bind, rank))
        )
        service.mpi_poll = getattr(args, "mpi_poll_ms", 1.0) / 1000.0
        handler.endpoints = _all_endpoints(comm, service.endpoint)
    except ParscaleError as exc:
        print(f"parscale: error (rank {rank}): {exc}", file=sys.stderr)
        comm.Abort(2)
        return 2
    if rank == 0:
        log.info("sharded server of %d shards: %s", size, " ".join(handler.endpoints))
    service.install_signal_handlers()
    service.serve_forever()
    return 0 if handler.final_checkpoint() else 1
