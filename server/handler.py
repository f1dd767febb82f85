"""Bytes in, bytes out: the request handler at the core of the service, free of sockets.

:class:`RequestHandler` decodes a message, answers a retried request id from the
reply cache, dispatches through one table with an explicit reply for anything
unknown, and encodes the reply. Every failure becomes a structured error reply;
nothing a client sends can raise out of :meth:`RequestHandler.handle`.
"""

from __future__ import annotations

import hashlib
import logging
import time
from collections.abc import Callable, Sequence

import numpy as np
from parscale.protocol.codec import decode_request, encode_reply, peek_header
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.messages import (
    PROTOCOL_VERSION,
    SERVER_NAME,
    Op,
    Reply,
    Request,
    check_version,
    error_reply,
    validate_request,
)
from parscale.server.checkpoint import Checkpointer
from parscale.server.clients import ClientRecord, ClientTable, ReplyCache, SegmentTable
from parscale.server.system import ParticleSystem

log = logging.getLogger("parscale.server")

Handled = tuple[dict, dict[str, np.ndarray]]


class RequestHandler:
    """Serve decoded requests against one :class:`ParticleSystem`.

    Parameters
    ----------
    system : ParticleSystem
        The particles.
    clients : ClientTable
        Last-seen table.
    cache : ReplyCache
        Replies by (client, request id).
    max_bytes : int
        Largest total array payload accepted in one message.
    checkpointer : Checkpointer, optional
        Where and when checkpoints are written (default: only where a ``checkpoint``
        request says).
    segments : SegmentTable, optional
        The clients' shared-memory segments (default: accepted where /dev/shm exists).
    max_particles : int
        Most particles held; an ``add`` beyond is refused (TOO_LARGE, field ``ids``).

    """

    def __init__(
        self,
        system: ParticleSystem,
        clients: ClientTable | None = None,
        cache: ReplyCache | None = None,
        max_bytes: int = 1 << 30,
        checkpointer: Checkpointer | None = None,
        segments: SegmentTable | None = None,
        max_particles: int = 10_000_000,
    ) -> None:
        self.system = system
        self.max_particles = int(max_particles)
        #: transport limits the service adds (high-water marks), reported by ``stats``
        self.transport_limits: dict[str, int] = {}
        self.checkpointer = checkpointer if checkpointer is not None else Checkpointer()
        self.clients = clients if clients is not None else ClientTable()
        self.cache = cache if cache is not None else ReplyCache()
        self.max_bytes = int(max_bytes)
        self.segments = segments if segments is not None else SegmentTable(True, max_bytes)
        self.stop_requested = False
        self.requests: dict[str, int] = {}
        self.errors: dict[str, int] = {}
        self.solve_time = 0.0  # s integrating
        self.finish_time = 0.0  # s of it finishing deferred steps after their replies
        self.deferred_steps = 0  # steps whose new state was computed after the reply
        self.handle_time = 0.0  # s in handle(): decode + validate + solve + encode
        self.socket_time = 0.0  # CPU s in socket send/receive (the service adds it)
        self._dispatch: dict[Op, Callable[[Request, ClientRecord], Handled]] = {
            Op.HELLO: self._hello,
            Op.ADD: self._add,
            Op.REMOVE: self._remove,
            Op.STEP: self._step,
            Op.GET: self._get,
            Op.SET: self._set,
            Op.CHECKPOINT: self._checkpoint,
            Op.STATS: self._stats,
            Op.PING: self._ping,
            Op.SHUTDOWN: self._shutdown,
            Op.ATTACH: self._attach,
            Op.DETACH: self._detach,
        }

    def handle(self, identity: bytes, frames: Sequence[bytes], key: str = "") -> list:
        """Answer one message from client ``identity``; returns the reply frames.

        ``key`` is the client's CURVE public key (Z85; "" without CURVE): a routing id
        belongs to the key that first used it, and another key is refused before
        anything else (it never sees the owner's cached replies). With a segment
        attached, the client's arrays may lie in its request area and an ok reply's
        arrays go into its reply area when they fit (else as frames).
        """
        start = time.perf_counter()
        try:
            record = self.clients.seen(identity, key)
        except ParscaleError as err:  # too many clients, or another key's routing id
            op, req = peek_header(frames)
            log.warning("client %s (key %s): refused: %s", identity.hex(), key or "-", err)
            return self._refuse(ClientRecord(identity, key=key), op, req, err, start)
        segment = self.segments.get(identity)
        try:
            request = decode_request(
                frames, self.max_bytes, None if segment is None else segment.request_area
            )
        except ParscaleError as err:
            op, req = peek_header(frames)
            return self._refuse(record, op, req, err, start)
        except Exception as exc:  # a bug in the codec: report it, keep serving
            log.exception("internal error while decoding a message")
            op, req = peek_header(frames)
            return self._refuse(record, op, req, _internal(exc), start)
        # a retry repeats the header (op, req, params, array specs) byte for byte
        digest = hashlib.blake2b(bytes(frames[0]), digest_size=16).digest()
        cached = self.cache.get(identity, request.req, digest)
        if cached is not None:  # as frames: the reply area may hold a later reply by now
            log.info(
                "client %s: request %d retried, answered from cache", identity.hex(), request.req
            )
            return encode_reply(cached)
        try:
            check_version(request.v)
            validate_request(request)
            params, arrays = self._dispatch[request.op](request, record)
            reply = Reply(request.op, request.req, True, params, arrays)
        except ParscaleError as err:
            reply = self._error(record, request.op.value, err, request.req)
        except Exception as exc:  # a bug: report it, keep serving
            log.exception("internal error while serving %s", request.op.value)
            reply = self._error(record, request.op.value, _internal(exc), request.req)
        # the reply area only for a request that came through the request area (a client
        # that dropped its segment sends frames); attach and detach change the segment
        segment = self.segments.get(identity)
        shared = segment is not None and reply.ok and bool(request.arrays) and len(frames) == 1
        try:
            out = encode_reply(reply, segment.reply_area if shared else None)
        except ParscaleError as err:  # the client's segment cannot take it: frames instead
            log.warning(
                "client %s: reply area unusable (%s); replying in frames", identity.hex(), err
            )
            out = encode_reply(reply)
        except Exception as exc:  # a bug: report it, keep serving
            log.exception("internal error while encoding the reply to %s", request.op.value)
            reply = self._error(record, request.op.value, _internal(exc), request.req)
            out = encode_reply(reply)
        self.cache.put(identity, request.req, reply, digest)
        self.requests[request.op.value] = self.requests.get(request.op.value, 0) + 1
        self.handle_time += time.perf_counter() - start
        return out

    def _refuse(
        self, record: ClientRecord, op: str, req: int, err: ParscaleError, start: float
    ) -> list:
        reply = self._error(record, op, err, req)
        self.handle_time += time.perf_counter() - start
        return encode_reply(reply)

    def _error(self, record: ClientRecord, op: str, err: ParscaleError, req: int) -> Reply:
        record.errors += 1
        self.errors[err.code.name] = self.errors.get(err.code.name, 0) + 1
        log.warning("client %s: %s refused: %s", record.identity.hex(), op or "?", err)
        return error_reply(op, req, err)

    def forget(self, identity: bytes) -> None:
        """Drop cached replies and the segment of a client that is gone."""
        self.cache.forget(identity)
        self.segments.detach(identity)

    # -- checkpoints outside requests -----------------------------------------------
    def after_reply(self) -> None:
        """Work due once a reply has been sent: the rest of a deferred step, then checkpoints.

        The deferred step's new state is computed while the client works on its own step;
        the periodic checkpoint follows (``--checkpoint-every``).

        A failed write is logged and counted (``stats``), never raised: the server keeps
        serving, and the previous checkpoint file is unchanged.
        """
        try:
            finished = self.system.finish_step()
        except Exception:  # a bug: the reply is out; log it, keep serving
            log.exception("internal error while finishing a step after its reply")
            self.errors["INTERNAL"] = self.errors.get("INTERNAL", 0) + 1
            return
        self.solve_time += finished
        self.finish_time += finished
        if self.checkpointer.due:
            self._write_checkpoint("periodic")

    def final_checkpoint(self) -> bool:
        """Write the server's checkpoint file, if it has one, as the service stops.

        Returns False if the write failed (logged), True otherwise.
        """
        if self.checkpointer.path is None:
            return True
        return self._write_checkpoint("final")

    def _write_checkpoint(self, reason: str) -> bool:
        try:
            info = self.checkpointer.write(self.system)
        except ParscaleError as err:
            log.error("%s checkpoint failed: %s", reason, err)
            return False
        log.info(
            "%s checkpoint written: %s (%d particles, %d bytes, %.3f s, after %d steps)",
            reason,
            info.path,
            info.particles,
            info.bytes,
            info.seconds,
            self.system.steps,
        )
        return True

    # -- operations -------------------------------------------------------------
    def scene_summary(self) -> dict:
        """What a client needs to know about the scene."""
        system = self.system
        scene = system.scene
        m = scene.material
        summary = {
            "nodes": scene.grid.nodes,
            "scheme": scene.grid.scheme,
            "node_positions": scene.grid.xi.tolist(),
            "surface": scene.boundary.kind,
            "boundary_fields": list(system.boundary_fields),
            "boundary_defaults": {k: v.tolist() for k, v in system.store.boundary_defaults.items()},
            "outputs": list(system.output_names),
            "integrator": system.integrator.name,
            "material": None
            if m is None
            else {
                "density": m.density,
                "heat_capacity": m.heat_capacity,
                "conductivity": m.conductivity,
                "emissivity": m.emissivity,
                **{
                    f"{name}_law": law.describe()
                    for name, law in (
                        ("conductivity", m.conductivity_law),
                        ("heat_capacity", m.heat_capacity_law),
                    )
                    if law is not None
                },
            },
        }
        summary.update(system.binding.summary())
        return summary

    def _hello(self, request: Request, record: ClientRecord) -> Handled:
        check_version(request.params["protocol"], "protocol")
        record.name = str(request.params.get("client", ""))
        self.segments.detach(record.identity)  # a new client under an old routing id
        log.info("client %s (%s) connected", record.identity.hex(), record.name or "unnamed")
        return {
            "server": SERVER_NAME,
            "protocol": PROTOCOL_VERSION,
            "scene": self.scene_summary(),
            "shared_memory": self.segments.enabled,
        }, {}

    def _attach(self, request: Request, record: ClientRecord) -> Handled:
        p = request.params
        segment = self.segments.attach(
            record.identity, p["path"], p["request_bytes"], p["reply_bytes"]
        )
        log.info(
            "client %s (%s) shares memory: %s, %d + %d bytes",
            record.identity.hex(),
            record.name or "unnamed",
            segment.path,
            segment.request_bytes,
            segment.reply_bytes,
        )
        return {"request_bytes": segment.request_bytes, "reply_bytes": segment.reply_bytes}, {}

    def _detach(self, request: Request, record: ClientRecord) -> Handled:
        self.segments.detach(record.identity)
        return {}, {}

    def _add(self, request: Request, record: ClientRecord) -> Handled:
        a = request.arrays
        if self.system.n + a["ids"].size > self.max_particles:
            raise ParscaleError(
                ErrorCode.TOO_LARGE,
                f"expected at most {self.max_particles} "
                f"particles held (--max-particles), have {self.system.n}, got "
                f"{a['ids'].size} more",
                "ids",
            )
        self.system.add(
            a["ids"],
            a["radius"],
            a["T_initial"],
            request.params.get("time", 0.0),
            a.get("c_initial"),
        )
        return {"n": int(a["ids"].size)}, {}

    def _remove(self, request: Request, record: ClientRecord) -> Handled:
        self.system.remove(request.arrays["ids"])
        return {"n": int(request.arrays["ids"].size)}, {}

    def _step(self, request: Request, record: ClientRecord) -> Handled:
        arrays = dict(request.arrays)
        ids = arrays.pop("ids")
        p = request.params
        start = time.perf_counter()
        # the reply goes out before the rest of the step (after_reply, or the next request)
        result = self.system.advance(
            ids, p["dt"], arrays, t=p["t"], outputs=p["outputs"], defer=True
        )
        elapsed = time.perf_counter() - start
        self.solve_time += elapsed
        self.deferred_steps += result.deferred
        params = {
            "methods": dict(result.report.methods),
            "solve_time": elapsed,
            "failed": int(result.failed_ids.size),
        }
        if result.report.messages:
            params["messages"] = result.report.messages[:10]
        self.checkpointer.step_done(int(ids.size) - int(result.failed_ids.size))
        return params, {**result.outputs, "failed_ids": result.failed_ids}

    def _get(self, request: Request, record: ClientRecord) -> Handled:
        return {}, self.system.outputs(request.arrays["ids"], request.params["fields"])

    def _set(self, request: Request, record: ClientRecord) -> Handled:
        arrays = dict(request.arrays)
        ids = arrays.pop("ids")
        self.system.set_boundary(ids, **arrays)
        return {"n": int(ids.size)}, {}

    def _checkpoint(self, request: Request, record: ClientRecord) -> Handled:
        info = self.checkpointer.write(self.system, request.params.get("name"))
        log.info(
            "checkpoint written on request of client %s: %s (%d particles, %d bytes, %.3f s)",
            record.identity.hex(),
            info.path,
            info.particles,
            info.bytes,
            info.seconds,
        )
        return {
            "path": str(info.path),
            "particles": info.particles,
            "bytes": info.bytes,
            "seconds": info.seconds,
        }, {}

    def _stats(self, request: Request, record: ClientRecord) -> Handled:
        s = self.system.stats()
        return {
            "particles": s["particles"],
            "steps": s["steps"],
            "methods": s["methods"],
            "particle_steps": s["particle_steps"],
            "integrator": s["integrator"],
            "counters": s["counters"],
            "requests": dict(self.requests),
            "errors": dict(self.errors),
            "solve_time": self.solve_time,
            "handle_time": self.handle_time,
            "socket_time": self.socket_time,
            "transport_time": max(self.handle_time - self.solve_time + self.finish_time, 0.0)
            + self.socket_time,
            "deferred_steps": self.deferred_steps,
            "deferred_time": self.finish_time,
            "cache_hits": self.cache.hits,
            "clients": self.clients.summary(),
            "reply_cache": self.cache.summary(),
            "limits": self.limits(),
            "shared_memory": self.segments.summary(),
            "checkpoint": self.checkpointer.summary(),
            **({"accuracy": s["accuracy"]} if "accuracy" in s else {}),
        }, {}

    def limits(self) -> dict[str, int]:
        """The configured bounds on what clients can make the server hold (for ``stats``)."""
        return {
            "max_message_bytes": self.max_bytes,
            "max_particles": self.max_particles,
            "max_clients": self.clients.max_clients,
            "reply_cache_bytes": self.cache.max_bytes,
            "replies_per_client": self.cache.per_client,
            "shared_memory_bytes": self.segments.max_total_bytes,
            **self.transport_limits,
        }

    def _ping(self, request: Request, record: ClientRecord) -> Handled:
        return {"time": time.time()}, {}

    def _shutdown(self, request: Request, record: ClientRecord) -> Handled:
        log.info("shutdown requested by client %s", record.identity.hex())
        self.stop_requested = True
        return {}, {}


def _internal(exc: Exception) -> ParscaleError:
    """The INTERNAL error reporting a bug (an exception no check foresaw)."""
    return ParscaleError(ErrorCode.INTERNAL, f"{type(exc).__name__}: {exc}")
