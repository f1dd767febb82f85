"""Shared-memory segments: the arrays of a client and a server on one machine, without frames.

A segment is one file in a shared-memory directory (``/dev/shm``), mapped by both
peers and split into a *request area* (the client writes its request's arrays,
the server reads them) and a *reply area* (the server writes, the client reads).
The messages still travel over ZeroMQ, but an array in an area is declared in the
header as ``[name, dtype, shape, offset]`` and sent as no frame at all: for large
arrays the ZeroMQ copies and wake-ups of big frames are what a round trip costs.

The client creates the file (:meth:`Segment.create`), the server maps it on an
``attach`` request (:meth:`Segment.open`, which checks the name, owner, type and
size, allocates every page and removes the name): the memory lives as long as either
mapping, and nothing is left behind if a peer dies after that. Only
one request is in flight per client, so the areas are never written by both at
once; the receiver copies what it reads out of an area before using it.
This module knows nothing of sockets or messages (the codec lays arrays out).
"""

from __future__ import annotations

import contextlib
import mmap
import os
import re
import secrets
import stat
from pathlib import Path

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError

__all__ = ["ALIGN", "SEGMENT_DIR", "FileArea", "FileSegment", "Segment", "segment_name_ok"]

#: Where segments live: a RAM-backed directory on Linux; None where there is none.
SEGMENT_DIR: Path | None = Path("/dev/shm") if Path("/dev/shm").is_dir() else None
#: Every array in an area starts at a multiple of this many bytes.
ALIGN = 64
#: File names the server accepts: nothing but a client's random segment.
NAME_PATTERN = re.compile(r"parscale-[0-9a-f]{32}\Z")


def segment_name_ok(path: str) -> bool:
    """Whether ``path`` names a segment file directly in :data:`SEGMENT_DIR`."""
    if SEGMENT_DIR is None or not isinstance(path, str) or "\0" in path:
        return False
    p = Path(path)
    return p.is_absolute() and p.parent == SEGMENT_DIR and NAME_PATTERN.match(p.name) is not None


class Segment:
    """One mapped segment file: a request area and a reply area (bytes).

    Attributes
    ----------
    path : str
        The file's path (removed from the directory once both peers hold it).
    request_bytes, reply_bytes : int
        Sizes of the two areas; the file holds the request area first.

    """

    def __init__(self, mapping: mmap.mmap, path: str, request_bytes: int, reply_bytes: int) -> None:
        self._mapping: mmap.mmap | None = mapping
        self.path = path
        self.request_bytes = request_bytes
        self.reply_bytes = reply_bytes
        view = self._view = memoryview(mapping)
        self.request_area = view[:request_bytes]
        self.reply_area = view[request_bytes : request_bytes + reply_bytes]

    @property
    def bytes(self) -> int:
        """Size of the whole segment."""
        return self.request_bytes + self.reply_bytes

    @classmethod
    def create(cls, request_bytes: int, reply_bytes: int) -> Segment:
        """A new segment file of the two sizes in :data:`SEGMENT_DIR`, mapped (client side).

        Raises
        ------
        OSError
            No shared-memory directory, or it cannot hold the file.

        """
        if SEGMENT_DIR is None:
            raise OSError("no shared-memory directory (/dev/shm) on this machine")
        path = str(SEGMENT_DIR / f"parscale-{secrets.token_hex(16)}")
        size = request_bytes + reply_bytes
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o600)
        try:
            os.ftruncate(fd, size)
            os.posix_fallocate(fd, 0, size)  # the pages exist now: no SIGBUS when tmpfs is full
            mapping = mmap.mmap(fd, size)
        except BaseException:
            os.close(fd)
            os.unlink(path)
            raise
        os.close(fd)
        return cls(mapping, path, request_bytes, reply_bytes)

    @classmethod
    def open(
        cls, path: object, request_bytes: object, reply_bytes: object, max_bytes: int
    ) -> Segment:
        """Map a client's segment file, checking everything first (see :meth:`open_file`).

        A mapping faults (SIGBUS) if the client later shrinks the file: the server uses
        :meth:`open_file` instead; this is for peers that trust each other (tests).

        Raises
        ------
        ParscaleError
            As :meth:`open_file`.

        """
        fd, path, size = _open_checked(path, request_bytes, reply_bytes, max_bytes)
        try:
            try:
                mapping = mmap.mmap(fd, size)
            except OSError as exc:
                raise ParscaleError(
                    ErrorCode.INVALID_VALUE,
                    f"cannot map the segment {path!r} ({exc.strerror})",
                    "path",
                ) from None
        finally:
            os.close(fd)
        segment = cls(mapping, path, request_bytes, reply_bytes)
        segment.unlink()  # mapped by both now: no name left if the client dies
        return segment

    @staticmethod
    def open_file(
        path: object, request_bytes: object, reply_bytes: object, max_bytes: int
    ) -> FileSegment:
        """Open a client's segment file for the server, checking everything first.

        The server keeps the descriptor and reads and writes the areas through it
        (:class:`FileArea`), never mapping the file: nothing the client does to the
        file can crash the server.

        Parameters
        ----------
        path : str
            Absolute path of a ``parscale-<32 hex digits>`` file in :data:`SEGMENT_DIR`.
        request_bytes, reply_bytes : int
            The areas' sizes; the file must be exactly their sum, each in
            [:data:`ALIGN`, ``max_bytes``].
        max_bytes : int
            Largest area accepted (the server's message limit).

        Raises
        ------
        ParscaleError
            INVALID_VALUE naming ``path`` (no such directory, wrong name, missing file,
            not a regular file, another owner, wrong size) or the size field.

        """
        fd, path, _ = _open_checked(path, request_bytes, reply_bytes, max_bytes)
        segment = FileSegment(fd, path, request_bytes, reply_bytes)
        segment.unlink()  # held by both now: no name left if the client dies
        return segment

    def unlink(self) -> None:
        """Remove the file's name; the mappings keep the memory (idempotent)."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def close(self) -> None:
        """Unmap (idempotent; never raises). Arrays read out of the areas are copies.

        While a view of an area is still alive somewhere (a numpy array on it, say), the
        memory is unmapped only once that view is gone.
        """
        for view in (self.request_area, self.reply_area, self._view):
            with contextlib.suppress(BufferError):
                view.release()
        if self._mapping is not None:
            with contextlib.suppress(BufferError):
                self._mapping.close()
            self._mapping = None


def _open_checked(
    path: object, request_bytes: object, reply_bytes: object, max_bytes: int
) -> tuple[int, str, int]:
    """Open and check a client's segment file: (descriptor, path, size); every page allocated."""
    for name, value in (("request_bytes", request_bytes), ("reply_bytes", reply_bytes)):
        if not isinstance(value, int) or isinstance(value, bool) or not ALIGN <= value <= max_bytes:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"expected an int in [{ALIGN}, {max_bytes}] bytes, got {value!r}",
                name,
            )
    if SEGMENT_DIR is None:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            "this server has no shared-memory directory (/dev/shm): send arrays as frames",
            "path",
        )
    if not segment_name_ok(path):
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected a path {SEGMENT_DIR}/parscale-<32 hex digits>, got {path!r}",
            "path",
        )
    try:
        fd = os.open(path, os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC)
    except OSError as exc:
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"cannot open the segment {path!r} "
            f"({exc.strerror}); is the client on another machine or "
            "in another container? Send arrays as frames",
            "path",
        ) from None
    try:
        info = os.fstat(fd)
        size = request_bytes + reply_bytes
        problem = (
            "not a regular file"
            if not stat.S_ISREG(info.st_mode)
            else f"owned by uid {info.st_uid}, not this server's {os.geteuid()}"
            if info.st_uid != os.geteuid()
            else f"{info.st_size} bytes, not request_bytes + reply_bytes = {size}"
            if info.st_size != size
            else None
        )
        if problem is not None:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE, f"the segment {path!r} is {problem}", "path"
            )
        try:  # every page allocated now: a full /dev/shm is refused here, not later
            os.posix_fallocate(fd, 0, size)
        except OSError as exc:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"cannot allocate the segment {path!r} ({exc.strerror})",
                "path",
            ) from None
    except BaseException:
        os.close(fd)
        raise
    return fd, path, size


class FileArea:
    """One area of a segment file, read and written through the file descriptor.

    The server never maps a client's file: a client that truncates it (or punches
    holes, or unmaps its own mapping) would otherwise make the server's next access
    a SIGBUS. ``pread``/``pwrite`` cannot fault: a read past the file's end comes back
    short and is refused (INVALID_VALUE), a write past it grows the file again. The
    copy they make replaces the copy the decoder made out of a mapping.

    Attributes
    ----------
    nbytes : int
        Size of the area.

    """

    def __init__(self, owner: FileSegment, start: int, nbytes: int) -> None:
        self._owner = owner
        self._start = start
        self.nbytes = nbytes

    def read(self, offset: int, size: int, name: str = "path") -> np.ndarray:
        """A private copy (uint8, writable) of ``size`` bytes at ``offset``."""
        out = np.empty(size, np.uint8)
        got = self._owner.io(os.preadv, [out], self._start + offset, name) if size else 0
        if got != size:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"expected {size} bytes at offset "
                f"{offset} of the shared segment, read {got}: the client "
                "shrank or replaced its segment file (attach a new one, or "
                "send frames)",
                name,
            )
        return out

    def read_many(self, pieces: list[tuple[int, int, str]]) -> list[np.ndarray]:
        """:meth:`read` of each ``(offset, size, name)``, with one system call if they can.

        Pieces in ascending order with small gaps (an encoder's aligned layout) are read
        in one call into one private buffer and returned as views of it; anything else,
        and a short read (whose error names its array), piece by piece.
        """
        span = span_of(pieces)
        if span is not None:
            start, size = span
            buffer = np.empty(size, np.uint8)
            if self._owner.io(os.preadv, [buffer], self._start + start, pieces[0][2]) == size:
                return [buffer[o - start : o - start + n] for o, n, _ in pieces]
        return [self.read(offset, size, name) for offset, size, name in pieces]

    def write_many(self, pieces: list[tuple[int, np.ndarray]]) -> None:
        """:meth:`write` of each ``(offset, data)``, with one system call if they can.

        As :meth:`read_many`: gaps between the pieces are written with zeros (bytes no
        reader looks at); a short write is finished piece by piece.
        """
        buffers = _gathered(self._start, pieces)
        if buffers is not None:
            start, vector, total = buffers
            if self._owner.io(os.pwritev, vector, start, "path") == total:
                return
        for offset, data in pieces:
            self.write(offset, data)

    def write(self, offset: int, data: np.ndarray) -> None:
        """Write the bytes of ``data`` (uint8, contiguous) at ``offset``."""
        done = 0
        while done < data.nbytes:  # a short write (a full /dev/shm): an error, no fault
            n = self._owner.io(os.pwritev, [data[done:]], self._start + offset + done, "path")
            if n <= 0:
                raise ParscaleError(
                    ErrorCode.INVALID_VALUE,
                    "the shared segment cannot be written (no space)",
                    "path",
                )
            done += n


#: :meth:`FileArea.read_many` and ``write_many`` take pieces in one call up to this many
#: buffers (IOV_MAX is 1024 on Linux), and gaps up to this many bytes between them.
MAX_VECTOR, MAX_GAP = 512, 4 * ALIGN
_ZEROS = np.zeros(MAX_GAP, np.uint8)  # what the gaps are written with
_ZEROS.flags.writeable = False


def span_of(pieces: list[tuple[int, int, str]]) -> tuple[int, int] | None:
    """``(start, bytes)`` covering ``pieces`` (``(offset, size, name)``), or None.

    None if they are not ascending with gaps of at most :data:`MAX_GAP` bytes.
    """
    if not pieces:
        return None
    end = start = pieces[0][0]
    for offset, size, _ in pieces:
        if not 0 <= offset - end <= MAX_GAP:
            return None
        end = offset + size
    return start, end - start


def _gathered(
    base: int, pieces: list[tuple[int, np.ndarray]]
) -> tuple[int, list[np.ndarray], int] | None:
    """One vectored call over ``pieces``: ``(file position, buffers, total bytes)``, or None.

    ``pieces`` are ``(offset in the area, uint8 buffer)``; None if they are not ascending
    with gaps of at most :data:`MAX_GAP` bytes (written as zeros).
    """
    if not pieces or 2 * len(pieces) > MAX_VECTOR:
        return None
    vector: list[np.ndarray] = []
    end = pieces[0][0]
    for offset, data in pieces:
        gap = offset - end
        if not 0 <= gap <= MAX_GAP:
            return None
        if gap:
            vector.append(_ZEROS[:gap])
        if data.nbytes:
            vector.append(data)
        end = offset + data.nbytes
    return base + pieces[0][0], vector, end - pieces[0][0]


class FileSegment:
    """A client's segment as the server holds it: an open descriptor, never a mapping.

    Same attributes as :class:`Segment` (``path``, ``request_bytes``, ``reply_bytes``,
    ``request_area``, ``reply_area``); the areas are :class:`FileArea` objects. Made by
    :meth:`Segment.open_file`.
    """

    def __init__(self, fd: int, path: str, request_bytes: int, reply_bytes: int) -> None:
        self._fd: int | None = fd
        self.path = path
        self.request_bytes = request_bytes
        self.reply_bytes = reply_bytes
        self.request_area = FileArea(self, 0, request_bytes)
        self.reply_area = FileArea(self, request_bytes, reply_bytes)

    @property
    def bytes(self) -> int:
        """Size of the whole segment."""
        return self.request_bytes + self.reply_bytes

    def io(self, call, buffers: list, position: int, name: str) -> int:
        """``call(fd, buffers, position)`` (preadv or pwritev) on the open descriptor.

        Raises INVALID_VALUE once closed (never a descriptor number reused for another
        file) or when the call fails.
        """
        if self._fd is None:
            raise ParscaleError(ErrorCode.INVALID_VALUE, "the shared segment is detached", name)
        try:
            return call(self._fd, buffers, position)
        except OSError as exc:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"the shared segment cannot be accessed ({exc.strerror})",
                name,
            ) from None

    def unlink(self) -> None:
        """Remove the file's name; the descriptor keeps the memory (idempotent)."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def close(self) -> None:
        """Close the descriptor (idempotent; never raises)."""
        fd, self._fd = self._fd, None
        if fd is not None:
            with contextlib.suppress(OSError):
                os.close(fd)
