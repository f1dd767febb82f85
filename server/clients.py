"""Small injected stores of the service: the client table, the reply cache, the segments."""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.segment import SEGMENT_DIR, Segment


@dataclass
class ClientRecord:
    """What the server knows about one connected client (a ZeroMQ routing id)."""

    identity: bytes
    name: str = ""
    first_seen: float = 0.0
    last_seen: float = 0.0
    requests: int = 0
    errors: int = 0


class ClientTable:
    """Last-seen table per client; clients silent past ``timeout`` s are dropped.

    Parameters
    ----------
    timeout : float
        Seconds without a message after which a client counts as gone.
    clock : callable
        Monotonic clock (injectable for tests).

    """

    def __init__(self, timeout: float = 60.0, clock=time.monotonic) -> None:
        self.timeout = float(timeout)
        self.clock = clock
        self._clients: dict[bytes, ClientRecord] = {}

    def seen(self, identity: bytes) -> ClientRecord:
        """Record a message from ``identity`` and return its record."""
        now = self.clock()
        rec = self._clients.get(identity)
        if rec is None:
            rec = self._clients[identity] = ClientRecord(identity, first_seen=now)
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
        return [{"identity": r.identity.hex(), "name": r.name, "requests": r.requests,
                 "errors": r.errors, "idle_s": round(now - r.last_seen, 3)}
                for r in self._clients.values()]


class ReplyCache:
    """The last replies sent to each client, by request id, so a retry is not applied twice.

    Parameters
    ----------
    per_client : int
        Replies kept per client (the oldest are dropped first).

    """

    def __init__(self, per_client: int = 8) -> None:
        self.per_client = int(per_client)
        self._cache: dict[bytes, OrderedDict[int, tuple[bytes, object]]] = {}
        self.hits = 0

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
        entries = self._cache.setdefault(identity, OrderedDict())
        entries[req] = (digest, reply)
        entries.move_to_end(req)
        while len(entries) > self.per_client:
            entries.popitem(last=False)

    def forget(self, identity: bytes) -> None:
        """Drop everything cached for a client that is gone."""
        self._cache.pop(identity, None)


class SegmentTable:
    """The shared-memory segment each client attached (``attach``), by routing id.

    Parameters
    ----------
    enabled : bool
        Whether ``attach`` is accepted (``parscale serve --no-shared-memory``: no).
    max_bytes : int
        Largest area of a segment (the server's message limit).

    """

    def __init__(self, enabled: bool = True, max_bytes: int = 1 << 30) -> None:
        self.enabled = bool(enabled) and SEGMENT_DIR is not None
        self.max_bytes = int(max_bytes)
        self._segments: dict[bytes, Segment] = {}

    def get(self, identity: bytes) -> Segment | None:
        """The client's segment, or None."""
        return self._segments.get(identity)

    def attach(self, identity: bytes, path: object, request_bytes: object,
               reply_bytes: object) -> Segment:
        """Map a client's segment (replacing its previous one); raises ParscaleError."""
        if not self.enabled:
            raise ParscaleError(ErrorCode.INVALID_VALUE, "this server does not share memory "
                                "(--no-shared-memory, or no /dev/shm): send arrays as "
                                "frames", "path")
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
        return {"enabled": self.enabled, "segments": len(self._segments),
                "bytes": sum(s.bytes for s in self._segments.values())}
