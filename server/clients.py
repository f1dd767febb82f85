"""Small injected stores of the service: the client table, the reply cache, the segments."""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.segment import SEGMENT_DIR, FileSegment, Segment


@dataclass
class ClientRecord:
    """What the server knows about one connected client (a ZeroMQ routing id)."""

    identity: bytes
    name: str = ""
    first_seen: float = 0.0
    last_seen: float = 0.0
    requests: int = 0
    errors: int = 0
    key: str = ""  # the CURVE public key (Z85) that first used this routing id


class ClientTable:
    """Last-seen table per client; clients silent past ``timeout`` s are dropped.

    Parameters
    ----------
    timeout : float
        Seconds without a message after which a client counts as gone.
    clock : callable
        Monotonic clock (injectable for tests).
    max_clients : int
        Most clients (routing ids) held at once; a message from one more is refused
        (:meth:`seen`) until a held one is dropped.

    """

    def __init__(
        self, timeout: float = 60.0, clock=time.monotonic, max_clients: int = 1024
    ) -> None:
        self.timeout = float(timeout)
        self.clock = clock
        self.max_clients = int(max_clients)
        self.refused = 0
        self._clients: dict[bytes, ClientRecord] = {}

    def seen(self, identity: bytes, key: str = "") -> ClientRecord:
        """Record a message from ``identity`` (CURVE ``key``, if any) and return its record.

        Raises
        ------
        ParscaleError
            TOO_LARGE (field ``clients``) when ``identity`` is new and ``max_clients``
            are held; INVALID_VALUE (field ``identity``) when the routing
            id belongs to another CURVE key. Nothing is recorded then.

        """
        now = self.clock()
        rec = self._clients.get(identity)
        if rec is None:
            if len(self._clients) >= self.max_clients:
                self.expire()
            if len(self._clients) >= self.max_clients:
                self.refused += 1
                raise ParscaleError(
                    ErrorCode.TOO_LARGE,
                    f"expected at most "
                    f"{self.max_clients} clients at once (--max-clients), "
                    "all held; retry once one has gone",
                    "clients",
                )
            rec = self._clients[identity] = ClientRecord(identity, first_seen=now, key=key)
        elif rec.key != key:
            self.refused += 1
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                "this routing id belongs to another "
                "CURVE key: expected the key that first used it; choose "
                "another routing id",
                "identity",
            )
        rec.last_seen = now
        rec.requests += 1
        return rec

    def expire(self) -> list[ClientRecord]:
        """Drop and return the clients not seen within the timeout."""
        now = self.clock()
        gone = [r for r in self._clients.values() if now - r.last_seen > self.timeout]
        for r in gone:
            del self._clients[r.identity]
        return gone

    def __len__(self) -> int:
        return len(self._clients)

    def summary(self) -> list[dict]:
        """One map per client for ``stats``."""
        now = self.clock()
        return [
            {
                "identity": r.identity.hex(),
                "name": r.name,
                "requests": r.requests,
                "errors": r.errors,
                "idle_s": round(now - r.last_seen, 3),
            }
            for r in self._clients.values()
        ]


class ReplyCache:
    """The last replies sent to each client, by request id, so a retry is not applied twice.

    Parameters
    ----------
    per_client : int
        Replies kept per client (the oldest are dropped first).
    max_bytes : int
        Bound on the array bytes of all replies kept, over all clients (the oldest are
        dropped first; a reply larger than this is not kept). A retry of a dropped
        reply is served again, never applied twice: a step's particles have moved on
        (TIME_MISMATCH), an add's ids exist (DUPLICATE_ID), a remove's are gone.

    """

    #: Bytes counted per reply besides its arrays (header, params, bookkeeping).
    OVERHEAD = 512

    def __init__(self, per_client: int = 8, max_bytes: int = 64 << 20) -> None:
        self.per_client = int(per_client)
        self.max_bytes = int(max_bytes)
        self._cache: dict[bytes, OrderedDict[int, tuple[bytes, object, int]]] = {}
        self._order: OrderedDict[tuple[bytes, int], int] = OrderedDict()  # oldest first
        self.bytes = 0
        self.hits = 0
        self.evicted = 0

    def get(self, identity: bytes, req: int, digest: bytes = b"") -> object | None:
        """The reply sent to ``(identity, req)``, or None.

        ``digest`` identifies the request (a hash of its header): a different request
        that reuses the id, from a restarted client say, is not a retry and gets None.
        """
        entry = self._cache.get(identity, {}).get(req)
        if entry is None or entry[0] != digest:
            return None
        self.hits += 1
        return entry[1]

    def put(self, identity: bytes, req: int, reply: object, digest: bytes = b"") -> None:
        """Remember the reply to ``(identity, req)`` for the request ``digest``."""
        self._drop(identity, req)
        size = self.OVERHEAD + sum(
            int(getattr(a, "nbytes", 0)) for a in (getattr(reply, "arrays", None) or {}).values()
        )
        if size > self.max_bytes:
            self.evicted += 1
            return
        entries = self._cache.setdefault(identity, OrderedDict())
        entries[req] = (digest, reply, size)
        self._order[(identity, req)] = size
        self.bytes += size
        while len(entries) > self.per_client:
            self._drop(identity, next(iter(entries)))
            self.evicted += 1
        while self.bytes > self.max_bytes:
            old_identity, old_req = next(iter(self._order))
            self._drop(old_identity, old_req)
            self.evicted += 1

    def _drop(self, identity: bytes, req: int) -> None:
        entries = self._cache.get(identity)
        if entries is None or req not in entries:
            return
        self.bytes -= entries.pop(req)[2]
        del self._order[(identity, req)]
        if not entries:
            del self._cache[identity]

    def forget(self, identity: bytes) -> None:
        """Drop everything cached for a client that is gone."""
        for req in list(self._cache.get(identity, ())):
            self._drop(identity, req)

    def summary(self) -> dict:
        """For ``stats``: replies and bytes kept, the bound, replies dropped, hits."""
        return {
            "replies": len(self._order),
            "bytes": self.bytes,
            "max_bytes": self.max_bytes,
            "evicted": self.evicted,
            "hits": self.hits,
        }


class SegmentTable:
    """The shared-memory segment each client attached (``attach``), by routing id.

    Parameters
    ----------
    enabled : bool
        Whether ``attach`` is accepted (``parscale serve --no-shared-memory``: no).
    max_bytes : int
        Largest area of a segment (the server's message limit).
    max_total_bytes : int
        Bound on the bytes of all segments held at once (they are memory the server
        keeps alive); an ``attach`` beyond it is refused.

    """

    def __init__(
        self, enabled: bool = True, max_bytes: int = 1 << 30, max_total_bytes: int = 4 << 30
    ) -> None:
        self.enabled = bool(enabled) and SEGMENT_DIR is not None
        self.max_bytes = int(max_bytes)
        self.max_total_bytes = int(max_total_bytes)
        self._segments: dict[bytes, FileSegment] = {}

    def get(self, identity: bytes) -> FileSegment | None:
        """The client's segment, or None."""
        return self._segments.get(identity)

    def attach(
        self, identity: bytes, path: object, request_bytes: object, reply_bytes: object
    ) -> FileSegment:
        """Map a client's segment (replacing its previous one); raises ParscaleError."""
        if not self.enabled:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                "this server does not share memory "
                "(--no-shared-memory, or no /dev/shm): send arrays as "
                "frames",
                "path",
            )
        held = sum(s.bytes for i, s in self._segments.items() if i != identity)
        if (
            isinstance(request_bytes, int)
            and isinstance(reply_bytes, int)
            and held + request_bytes + reply_bytes > self.max_total_bytes
        ):
            raise ParscaleError(
                ErrorCode.TOO_LARGE,
                f"expected segments of at most "
                f"{self.max_total_bytes} bytes in all (--shared-memory-mb), "
                f"{held} held; got {request_bytes} + {reply_bytes}: send "
                "arrays as frames",
                "request_bytes",
            )
        segment = Segment.open_file(path, request_bytes, reply_bytes, self.max_bytes)
        self.detach(identity)
        self._segments[identity] = segment
        return segment

    def detach(self, identity: bytes) -> bool:
        """Unmap the client's segment; whether it had one."""
        segment = self._segments.pop(identity, None)
        if segment is not None:
            segment.close()
        return segment is not None

    def close(self) -> None:
        """Unmap every segment."""
        for identity in list(self._segments):
            self.detach(identity)

    def summary(self) -> dict:
        """For ``stats``: whether enabled, segments mapped and their bytes."""
        return {
            "enabled": self.enabled,
            "segments": len(self._segments),
            "bytes": sum(s.bytes for s in self._segments.values()),
        }
