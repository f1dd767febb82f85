"""Small injected stores of the service: the client table and the reply cache."""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass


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
        self._cache: dict[bytes, OrderedDict[int, tuple[bytes, list]]] = {}
        self.hits = 0

    def get(self, identity: bytes, req: int, digest: bytes = b"") -> list | None:
        """The frames replied to ``(identity, req)``, or None.

        ``digest`` identifies the request (a hash of its header): a different request
        that reuses the id, from a restarted client say, is not a retry and gets None.
        """
        entry = self._cache.get(identity, {}).get(req)
        if entry is None or entry[0] != digest:
            return None
        self.hits += 1
        return entry[1]

    def put(self, identity: bytes, req: int, frames: list, digest: bytes = b"") -> None:
        """Remember the reply frames of ``(identity, req)`` for the request ``digest``."""
        entries = self._cache.setdefault(identity, OrderedDict())
        entries[req] = (digest, frames)
        entries.move_to_end(req)
        while len(entries) > self.per_client:
            entries.popitem(last=False)

    def forget(self, identity: bytes) -> None:
        """Drop everything cached for a client that is gone."""
        self._cache.pop(identity, None)
