"""The ZeroMQ shell around :class:`~parscale.server.handler.RequestHandler`.

One ROUTER socket, bound to a loopback TCP address by default (``ipc://`` works
too). Clients are DEALER sockets sending ``[header, frames...]``; the ROUTER adds
the routing id in front. Robustness settings: a maximum message size, ZMTP
heartbeats, ``ROUTER_MANDATORY`` (a reply to a vanished client is dropped and
logged, not queued), ``ROUTER_HANDOVER`` (a client reconnecting under its stable
routing id takes it over), non-blocking sends (a client that stops reading loses
replies instead of stalling everyone), a non-zero linger, the application-level
last-seen table, and optional CURVE (:mod:`parscale.server.security`). Failure
semantics: protocol/README.md §9.
"""

from __future__ import annotations

import logging
import signal
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import zmq
from parscale.protocol.messages import DEFAULT_ENDPOINT
from parscale.server.handler import RequestHandler
from parscale.server.security import CurveServerKeys, enable_curve_server

log = logging.getLogger("parscale.server")


@dataclass(frozen=True)
class ServiceOptions:
    """Transport settings (times in s, sizes in bytes)."""

    bind: str = DEFAULT_ENDPOINT
    max_message_bytes: int = 1 << 30
    heartbeat_interval: float = 2.0
    heartbeat_timeout: float = 10.0
    client_timeout: float = 300.0
    linger: float = 1.0
    poll_interval: float = 0.2
    spin: float = 0.0  # s of busy-polling after each message (0: block at once)
    curve_secret_key: Path | None = None  # server's NAME.key_secret: CURVE on (security.py)
    curve_allowed: Path | None = None  # directory of allowed client public keys (*.key)
    send_hwm: int = 256  # replies queued per client before the next is dropped
    recv_hwm: int = 256  # requests queued per client before ZeroMQ stops reading it
    send_queue_bytes: int = 64 << 20  # large-reply bytes queued per client, ditto


class Service:
    """Serve one handler on one ROUTER socket until stopped.

    Parameters
    ----------
    handler : RequestHandler
        The transport-free core.
    options : ServiceOptions
        Endpoint and limits.
    context : zmq.Context, optional
        Shared context (a new one by default).

    """

    def __init__(
        self,
        handler: RequestHandler,
        options: ServiceOptions = ServiceOptions(),
        context: zmq.Context | None = None,
    ) -> None:
        self.handler = handler
        self.options = options
        o = options
        curve = (
            CurveServerKeys.load(o.curve_secret_key, o.curve_allowed)
            if o.curve_secret_key is not None or o.curve_allowed is not None
            else None
        )
        self._own_context = context is None
        self.context = context or zmq.Context()
        self.socket = self.context.socket(zmq.ROUTER)
        self._auth = enable_curve_server(self.context, self.socket, curve) if curve else None
        self.socket.setsockopt(zmq.MAXMSGSIZE, int(o.max_message_bytes) + (1 << 20))
        # per-peer queues, in messages: a client that stops reading holds at most
        # send_hwm replies here (then they are dropped, see _serve_one), one that floods
        # at most recv_hwm requests (then ZeroMQ stops reading its connection)
        self.socket.setsockopt(zmq.SNDHWM, int(o.send_hwm))
        self.socket.setsockopt(zmq.RCVHWM, int(o.recv_hwm))
        handler.transport_limits.update(
            send_hwm=int(o.send_hwm),
            recv_hwm=int(o.recv_hwm),
            send_queue_bytes=int(o.send_queue_bytes),
        )
        # the zero-copy frames of replies ZeroMQ still holds, per client: (tracker, bytes)
        self._queued: dict[bytes, deque[tuple[zmq.MessageTracker, int]]] = {}
        self.socket.setsockopt(zmq.ROUTER_MANDATORY, 1)
        # a client reconnecting with its stable routing id takes it over at once; without
        # this, the new connection is ignored while the server still holds the old one.
        # Under CURVE another key could take a live client's routing id that way: there a
        # held routing id is never handed over (a reconnect waits for the heartbeat to drop
        # the old connection), and the handler refuses a routing id used by another key
        self.socket.setsockopt(zmq.ROUTER_HANDOVER, 0 if curve else 1)
        self._curve = curve is not None
        self.socket.setsockopt(zmq.LINGER, int(o.linger * 1000))
        self.socket.setsockopt(zmq.HEARTBEAT_IVL, int(o.heartbeat_interval * 1000))
        self.socket.setsockopt(zmq.HEARTBEAT_TIMEOUT, int(o.heartbeat_timeout * 1000))
        self.socket.setsockopt(zmq.HEARTBEAT_TTL, int(o.heartbeat_timeout * 1000))
        self.socket.bind(o.bind)
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self._stop = False
        log.info("parscale server listening on %s", self.endpoint)

    def stop(self) -> None:
        """Ask the loop to finish after the current message (safe from a signal handler)."""
        self._stop = True

    def install_signal_handlers(self) -> None:
        """Stop cleanly on SIGTERM and SIGINT (call from the main thread)."""

        def handler(signum, frame):
            log.info("signal %d received, stopping", signum)
            self.stop()

        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)

    def serve_forever(self) -> None:
        """Receive, handle and reply until :meth:`stop` or a ``shutdown`` request.

        With ``options.spin`` > 0 the loop busy-polls the socket for that long after each
        message before it blocks: a client coupling every few ms then never meets a server
        whose core went idle (on a virtual machine a wake-up can cost a millisecond), at the
        price of a core kept busy. For a server with a core of its own.
        """
        poller = zmq.Poller()
        poller.register(self.socket, zmq.POLLIN)
        timeout_ms = int(self.options.poll_interval * 1000)
        next_expire = time.monotonic() + self.options.poll_interval
        spin, spin_until = self.options.spin, 0.0
        try:
            while not self._stop and not self.handler.stop_requested:
                if spin and time.monotonic() < spin_until:
                    ready = self.socket.poll(0, zmq.POLLIN)  # spinning: no sleep
                else:
                    ready = poller.poll(timeout_ms)
                if ready:
                    self._serve_one()
                    spin_until = time.monotonic() + spin
                if time.monotonic() >= next_expire:  # also while other clients keep it busy
                    self._expire()
                    next_expire = time.monotonic() + self.options.poll_interval
        finally:
            self.close()

    def _serve_one(self) -> None:
        # socket_time counts this thread's CPU in the socket calls: by the wall clock, a send
        # can include a preemption after ZeroMQ already has the message
        t0 = time.thread_time()
        try:
            message = self.socket.recv_multipart(copy=False, flags=zmq.NOBLOCK)
        except zmq.Again:
            return
        t1 = time.thread_time()
        identity = message[0].bytes
        frames = [f.buffer for f in message[1:]]
        try:  # under CURVE, the authenticator's user id is the client's public key (Z85)
            key = message[-1].get("User-Id") if self._curve else ""
        except zmq.ZMQError:
            key = ""
        try:
            reply = (
                self.handler.handle(identity, frames, key)
                if self._curve
                else self.handler.handle(identity, frames)
            )
        except Exception:  # handle() never raises by design; if it does, keep serving
            log.exception(
                "internal error while handling a message of client %s: no reply", identity.hex()
            )
            return
        t2 = time.thread_time()
        large = sum(f.nbytes for f in reply if isinstance(f, memoryview))  # zero-copy
        try:  # never block on one client: a full queue means it stopped reading
            if large and self._queued_bytes(identity) + large > self.options.send_queue_bytes:
                raise zmq.Again
            tracker = self.socket.send_multipart(
                [identity, *reply], copy=False, flags=zmq.NOBLOCK, track=bool(large)
            )
            if large:
                self._queued.setdefault(identity, deque()).append((tracker, large))
        except zmq.Again:
            log.warning(
                "client %s not reading its replies (send queue full): reply dropped; "
                "a retry is answered from the cache",
                identity.hex(),
            )
        except zmq.ZMQError as exc:  # EHOSTUNREACH: the client vanished before the reply
            log.warning("client %s gone before its reply: %s", identity.hex(), exc)
            self.handler.forget(identity)
        self.handler.socket_time += (t1 - t0) + (time.thread_time() - t2)
        self.handler.after_reply()  # a periodic checkpoint, once the client has its reply

    def _queued_bytes(self, identity: bytes) -> int:
        """Bytes of large replies to ``identity`` that ZeroMQ has not written out yet."""
        queue = self._queued.get(identity)
        if not queue:
            return 0
        while queue and queue[0][0].done:
            queue.popleft()
        if not queue:
            del self._queued[identity]
            return 0
        return sum(n for tracker, n in queue if not tracker.done)

    def _expire(self) -> None:
        for record in self.handler.clients.expire():
            log.info(
                "client %s (%s) silent for %.0f s: dropped",
                record.identity.hex(),
                record.name or "unnamed",
                self.options.client_timeout,
            )
            self.handler.forget(record.identity)

    def close(self) -> None:
        """Close the socket (and the context if this service made it)."""
        if not self.socket.closed:
            self.socket.close()
            log.info("parscale server stopped")
        self.handler.segments.close()
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._own_context:
            self.context.term()
