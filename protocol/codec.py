"""Bytes in, bytes out: both directions of every message, free of any transport.

A message is a list of frames. Frame 0 is a msgpack map, the header; then one
raw frame per array, in the order the header's ``"arrays"`` lists them, each
little-endian and C-contiguous. Decoding checks the framing completely before
it looks at any content or builds any array:

1. the header frame is at most :data:`MAX_HEADER_BYTES` and unpacks (with bounded
   msgpack limits) to a map with the declared keys and types;
2. every ``[name, dtype, shape]`` triple is well formed, names are unique, the
   dtype is in :data:`WIRE_DTYPES`, the shape has at most :data:`MAX_NDIM`
   non-negative ints (an empty one's non-zero ones multiplying to at most
   :data:`MAX_ELEMENTS`, else TOO_LARGE);
3. the declared total bytes (Python ints, no overflow) are within ``max_bytes``;
4. the frame count is ``1 + len(arrays)`` and every frame length equals
   ``prod(shape) * itemsize``;

and only then wraps each frame with :func:`numpy.frombuffer` (zero-copy,
read-only). Every failure is a :class:`~parscale.protocol.errors.ParscaleError`;
nothing else escapes, whatever the bytes.

Peers on one machine may share a memory area (:mod:`parscale.protocol.segment`): an
array declared ``[name, dtype, shape, offset]`` lies in the area at that byte offset
and has no frame. The encoder puts arrays there when given an area they fit in; the
decoder checks the offset (aligned, inside the area) and copies the array out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import msgpack
import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.messages import (
    PROTOCOL_VERSION,
    Op,
    Reply,
    Request,
    as_op,
    error_reply,
)
from parscale.protocol.segment import ALIGN, span_of

__all__ = [
    "DEFAULT_MAX_BYTES",
    "MAX_ELEMENTS",
    "MAX_ERROR_IDS",
    "MAX_HEADER_BYTES",
    "MAX_NDIM",
    "WIRE_DTYPES",
    "ZERO_COPY_BYTES",
    "decode_reply",
    "decode_request",
    "encode_reply",
    "encode_request",
    "error_reply",
    "peek_header",
]

#: The dtypes an array may travel as (numpy ``dtype.str``) and their meaning.
WIRE_DTYPES: dict[str, str] = {
    "<f8": "float64, IEEE 754 binary64, little-endian",
    "<f4": "float32, IEEE 754 binary32, little-endian",
    "<i8": "int64, two's complement, little-endian",
    "<i4": "int32, two's complement, little-endian",
    "|u1": "uint8",
    "|b1": "bool, one byte, 0 or 1",
}
#: Default limit on the declared bytes of all arrays of one message.
DEFAULT_MAX_BYTES = 1 << 30
#: Limit on the header frame.
MAX_HEADER_BYTES = 1 << 20
#: Most dimensions an array may have.
MAX_NDIM = 3
#: Arrays of at least this many bytes are framed as a memoryview (zero-copy).
ZERO_COPY_BYTES = 64 * 1024
#: An error reply carries at most this many ids (the message says how many were cut).
MAX_ERROR_IDS = 65536
#: Largest product of an array's non-zero dimensions (numpy refuses larger shapes even
#: when another dimension is 0).
MAX_ELEMENTS = 1 << 40
#: Deepest nesting of lists and maps allowed in ``params``.
MAX_DEPTH = 8

_UNPACK_LIMITS = {
    "max_str_len": MAX_HEADER_BYTES,
    "max_bin_len": 0,  # no binary data in the header: arrays travel as frames
    "max_ext_len": 0,  # no extension types
    "max_array_len": MAX_ERROR_IDS + 16,
    "max_map_len": 4096,
}
_REQUEST_KEYS = frozenset({"v", "op", "req", "params", "arrays"})
_REPLY_KEYS = _REQUEST_KEYS | {"ok", "error"}
_ERROR_KEYS = frozenset({"code", "name", "message", "field", "ids"})
_INT64 = (-(1 << 63), (1 << 64) - 1)  # what msgpack can carry


def _malformed(message: str, field: str | None = None) -> ParscaleError:
    return ParscaleError(ErrorCode.MALFORMED, message, field)


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _type_name(value: object) -> str:
    return "nil" if value is None else type(value).__name__


# ---------------------------------------------------------------------------
# Encoding
# ---------------------------------------------------------------------------


class _Unusual(Exception):
    """Raised by the fast paths below: let the full check decide (and word any error)."""


def _plain_fast(value: Any, depth: int) -> Any:
    """:func:`_plain` of plain values (str keys, lists, dicts, in-range ints), or _Unusual."""
    kind = type(value)
    if kind is str or kind is float or kind is bool or value is None:
        return value
    if kind is int:
        if not _INT64[0] <= value <= _INT64[1]:
            raise _Unusual
        return value
    if depth >= MAX_DEPTH:
        raise _Unusual
    if kind is list:
        return [_plain_fast(v, depth + 1) for v in value]
    if kind is dict:
        out = {}
        for k, v in value.items():
            if type(k) is not str:
                raise _Unusual
            out[k] = _plain_fast(v, depth + 1)
        return out
    raise _Unusual


def _plain(value: Any, path: str, depth: int = 0) -> Any:
    """Return ``value`` as msgpack-ready Python objects (numpy scalars unwrapped)."""
    if depth == 0:
        try:
            return _plain_fast(value, 0)
        except _Unusual:
            pass  # numpy scalars, tuples, other mappings, or an error: the full walk
        except RecursionError:  # pragma: no cover - bounded by MAX_DEPTH
            pass
    return _plain_walk(value, path, depth)


def _plain_walk(value: Any, path: str, depth: int = 0) -> Any:
    if depth > MAX_DEPTH:
        raise ParscaleError(ErrorCode.INVALID_VALUE, f"nested deeper than {MAX_DEPTH}", path)
    if isinstance(value, np.generic) and not isinstance(value, np.void):
        value = value.item()
    if value is None or isinstance(value, bool | str | float):
        return value
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"expected an integer in [-2**63, 2**64), got {value}",
                path,
            )
        return value
    if isinstance(value, list | tuple):
        return [_plain_walk(v, f"{path}[{i}]", depth + 1) for i, v in enumerate(value)]
    if isinstance(value, Mapping):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise ParscaleError(
                    ErrorCode.INVALID_VALUE,
                    f"expected str keys, got {_type_name(k)} {k!r}",
                    path or "params",
                )
            out[k] = _plain_walk(v, f"{path}.{k}" if path else k, depth + 1)
        return out
    raise ParscaleError(
        ErrorCode.INVALID_VALUE,
        f"expected nil, bool, int, float, str, list or map, got {_type_name(value)}",
        path,
    )


def _wire_array(name: object, value: Any) -> np.ndarray:
    """Return ``value`` as a little-endian, C-contiguous array of a wire dtype."""
    if (
        type(value) is np.ndarray
        and type(name) is str
        and name
        and value.dtype.str in WIRE_DTYPES  # (little-endian or no byte order)
        and value.ndim <= MAX_NDIM
        and value.flags.c_contiguous
    ):
        return value  # what the checks and the conversion below would give
    if not isinstance(name, str) or not name:
        raise _malformed(f"expected a non-empty str array name, got {name!r}", "arrays")
    try:
        arr = np.asarray(value)
        target = arr.dtype.newbyteorder("<")
    except (TypeError, ValueError) as exc:
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH, f"expected an array, got {exc}", name
        ) from None
    if target.str not in WIRE_DTYPES:
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH,
            f"expected a dtype in {', '.join(WIRE_DTYPES)}, got {arr.dtype.str} ({arr.dtype})",
            name,
        )
    if arr.ndim > MAX_NDIM:
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH,
            f"expected at most {MAX_NDIM} dimensions, got shape {arr.shape}",
            name,
        )
    return arr.astype(target, order="C", copy=False)


def _frame(arr: np.ndarray) -> bytes | memoryview:
    flat = arr.reshape(-1).view(np.uint8)
    return memoryview(flat) if flat.nbytes >= ZERO_COPY_BYTES else flat.tobytes()


def _read_area(area: Any, offset: int, size: int, name: str) -> np.ndarray:
    """A copy of ``size`` bytes at ``offset`` of a shared area (a memoryview or a file area)."""
    if isinstance(area, memoryview):
        return np.frombuffer(area, np.uint8, size, offset).copy()
    return area.read(offset, size, name)  # FileArea: ParscaleError if the file shrank


def _read_all(area: Any, pieces: list[tuple[int, int, str]]) -> list[np.ndarray]:
    """:func:`_read_area` of each ``(offset, size, name)``.

    An encoder's layout is read with one copy (one system call from a file area) into
    one private buffer, and the arrays are views of it.
    """
    if len(pieces) < 2:
        return [_read_area(area, *piece) for piece in pieces]
    if not isinstance(area, memoryview):
        return area.read_many(pieces)  # a file area
    span = span_of(pieces)
    if span is None:
        return [_read_area(area, *piece) for piece in pieces]
    start, size = span
    buffer = np.frombuffer(area, np.uint8, size, start).copy()
    return [buffer[o - start : o - start + n] for o, n, _ in pieces]


def _write_area(area: Any, offset: int, data: np.ndarray) -> None:
    """Write the bytes ``data`` at ``offset`` of a shared area (a memoryview or a file area)."""
    if isinstance(area, memoryview):
        np.frombuffer(area, np.uint8, data.nbytes, offset)[:] = data
    else:
        area.write(offset, data)


def _lay_out(wire: dict[str, np.ndarray], area: memoryview | None) -> list[int] | None:
    """Offsets of the arrays packed into ``area`` (aligned), or None if they do not fit."""
    if area is None or not wire:
        return None
    offsets, end = [], 0
    for a in wire.values():
        start = -(-end // ALIGN) * ALIGN
        offsets.append(start)
        end = start + a.nbytes
    return offsets if end <= area.nbytes else None


def _encode(
    header: dict[str, Any],
    params: Mapping[str, Any],
    arrays: Mapping[str, Any],
    area: memoryview | None = None,
) -> list[bytes | memoryview]:
    if not isinstance(params, Mapping):
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected a map of parameters, got {_type_name(params)}",
            "params",
        )
    if not isinstance(arrays, Mapping):
        raise _malformed(f"expected a map of arrays, got {_type_name(arrays)}", "arrays")
    wire = {name: _wire_array(name, value) for name, value in arrays.items()}
    header["params"] = _plain(dict(params), "")
    header["arrays"] = [[name, a.dtype.str, list(a.shape)] for name, a in wire.items()]
    offsets = _lay_out(wire, area)
    if offsets is not None:
        pieces = [
            (offset, a.reshape(-1).view(np.uint8))
            for a, offset in zip(wire.values(), offsets, strict=True)
            if a.nbytes
        ]
        if len(pieces) > 1 and hasattr(area, "write_many"):  # a file area: one system call
            area.write_many(pieces)
        else:
            for offset, data in pieces:
                _write_area(area, offset, data)
        for spec, offset in zip(header["arrays"], offsets, strict=True):
            spec.append(offset)
    try:
        packed = msgpack.packb(header, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:  # pragma: no cover - _plain guards
        raise ParscaleError(ErrorCode.INVALID_VALUE, f"header does not pack: {exc}") from None
    if len(packed) > MAX_HEADER_BYTES:
        raise ParscaleError(
            ErrorCode.TOO_LARGE,
            f"expected a header of at most {MAX_HEADER_BYTES} bytes, got {len(packed)}",
            "header",
        )
    if offsets is not None:
        return [packed]
    return [packed, *(_frame(a) for a in wire.values())]


def _check_req(req: object, minimum: int) -> int:
    if not _is_int(req) or not minimum <= req <= _INT64[1]:
        raise _malformed(f"expected an int >= {minimum}, got {_type_name(req)} {req!r}", "req")
    return req


def _check_v(v: object) -> int:
    if not _is_int(v) or not _INT64[0] <= v <= _INT64[1]:
        raise _malformed(f"expected an int protocol version, got {_type_name(v)} {v!r}", "v")
    return v


def encode_request(request: Request, area: memoryview | None = None) -> list[bytes | memoryview]:
    """Encode a request into frames.

    Arrays are converted to little-endian, C-contiguous form if needed (else
    used as they are); those of at least :data:`ZERO_COPY_BYTES` are framed as a
    memoryview of that memory, so they must not be modified until sent.

    Parameters
    ----------
    request : Request
        The request. Its content is not checked against the op table (see
        :func:`~parscale.protocol.messages.validate_request`), only its encodability.
    area : memoryview, optional
        A shared-memory area (a segment's request area): if all arrays fit, they are
        copied into it, each at an offset that is a multiple of
        :data:`~parscale.protocol.segment.ALIGN`, and the message is the header alone.

    Returns
    -------
    list of bytes or memoryview
        ``[header, array frames...]``, ready for a multipart send.

    Raises
    ------
    ParscaleError
        MALFORMED (bad op, req or array name), SHAPE_MISMATCH (dtype outside
        :data:`WIRE_DTYPES`, too many dimensions), INVALID_VALUE (unencodable
        parameter) or TOO_LARGE (header).

    """
    header = {
        "v": _check_v(request.v),
        "op": as_op(request.op).value,
        "req": _check_req(request.req, 0),
    }
    return _encode(header, request.params, request.arrays, area)


def encode_reply(reply: Reply, area: memoryview | None = None) -> list[bytes | memoryview]:
    """Encode a reply into frames (see :func:`encode_request` for arrays and ``area``).

    An error carrying more than :data:`MAX_ERROR_IDS` ids is cut to the first
    ones, and its message says how many there were.

    Parameters
    ----------
    reply : Reply
        The reply; ``error`` must be set exactly when ``ok`` is false.
    area : memoryview, optional
        A segment's reply area, as for :func:`encode_request`.

    Returns
    -------
    list of bytes or memoryview
        ``[header, array frames...]``.

    """
    op = reply.op.value if isinstance(reply.op, Op) else reply.op
    if not isinstance(op, str):
        raise _malformed(f"expected an operation name, got {_type_name(op)}", "op")
    if not isinstance(reply.ok, bool):
        raise _malformed(f"expected a bool, got {_type_name(reply.ok)}", "ok")
    header: dict[str, Any] = {
        "v": _check_v(reply.v),
        "op": op,
        "req": _check_req(reply.req, 0 if reply.ok else -1),
        "ok": reply.ok,
    }
    if reply.ok != (reply.error is None):
        raise _malformed(
            "expected an error exactly when ok is false, got "
            f"ok={reply.ok} and error={reply.error!r}",
            "error",
        )
    if reply.error is not None:
        error = reply.error.to_dict()
        if len(error["ids"]) > MAX_ERROR_IDS:
            error["message"] += f" (ids cut to the first {MAX_ERROR_IDS} of {len(error['ids'])})"
            error["ids"] = error["ids"][:MAX_ERROR_IDS]
        header["error"] = error
    return _encode(header, reply.params, reply.arrays, area)


# ---------------------------------------------------------------------------
# Decoding
# ---------------------------------------------------------------------------


def _buffer(frame: object, index: int) -> memoryview:
    """Return a frame as a flat byte view (bytes, bytearray, memoryview, zmq.Frame...)."""
    if isinstance(frame, str):
        raise _malformed(f"expected frame {index} to be bytes-like, got str")
    try:
        view = memoryview(frame)  # type: ignore[arg-type]
        return view if view.ndim == 1 and view.format == "B" else view.cast("B")
    except (TypeError, ValueError) as exc:
        raise _malformed(
            f"expected frame {index} to be bytes-like, got {_type_name(frame)} ({exc})"
        ) from None


def _frames(frames: object) -> list[object]:
    if isinstance(frames, bytes | bytearray | memoryview | str) or not isinstance(frames, Sequence):
        raise _malformed(f"expected a list of frames, got {_type_name(frames)}")
    if not frames:
        raise _malformed("expected at least a header frame, got 0 frames")
    return list(frames)


def _unpack_header(frame: object) -> dict[str, Any]:
    view = _buffer(frame, 0)
    if view.nbytes > MAX_HEADER_BYTES:
        raise ParscaleError(
            ErrorCode.TOO_LARGE,
            f"expected a header of at most {MAX_HEADER_BYTES} bytes, got {view.nbytes}",
            "header",
        )
    try:
        header = msgpack.unpackb(
            view, raw=False, strict_map_key=True, use_list=True, **_UNPACK_LIMITS
        )
    except Exception as exc:  # noqa: BLE001 - any failure on garbage is MALFORMED
        raise _malformed(
            f"expected a msgpack header, got undecodable bytes ({type(exc).__name__}: {exc})",
            "header",
        ) from None
    if not isinstance(header, dict):
        raise _malformed(
            f"expected the header to be a msgpack map, got {_type_name(header)}", "header"
        )
    return header


def _plain_ok(value: Any, depth: int) -> bool:
    """Whether :func:`_check_plain` passes ``value``, without building paths."""
    kind = type(value)
    if kind is str or kind is float or kind is bool or kind is int or value is None:
        return True
    if depth >= MAX_DEPTH:
        return False
    if kind is list:
        return all(_plain_ok(v, depth + 1) for v in value)
    if kind is dict:
        return all(type(k) is str and _plain_ok(v, depth + 1) for k, v in value.items())
    return False


def _check_plain(value: Any, path: str, depth: int = 0) -> None:
    """Refuse what msgpack can carry but a parameter may not (bin, non-str keys, deep nesting)."""
    if depth == 0 and _plain_ok(value, 0):
        return
    _check_plain_walk(value, path, depth)


def _check_plain_walk(value: Any, path: str, depth: int = 0) -> None:
    if depth > MAX_DEPTH:
        raise _malformed(f"expected nesting of at most {MAX_DEPTH}, got deeper", path)
    if isinstance(value, list):
        for i, v in enumerate(value):
            _check_plain_walk(v, f"{path}[{i}]", depth + 1)
    elif isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise _malformed(f"expected str keys, got {_type_name(k)}", path or "params")
            _check_plain_walk(v, f"{path}.{k}" if path else k, depth + 1)
    elif not (value is None or isinstance(value, bool | int | float | str)):
        raise _malformed(
            f"expected nil, bool, int, float, str, list or map, got {_type_name(value)}",
            path or "params",
        )


Spec = tuple[str, np.dtype, tuple[int, ...], int | None]


#: The numpy dtype of each wire dtype string.
_DTYPES = {code: np.dtype(code) for code in WIRE_DTYPES}


def _array_specs_fast(declared: object) -> list[Spec] | None:
    """:func:`_array_specs` of well-formed declarations (None: let the full check decide)."""
    if type(declared) is not list:
        return None
    specs: list[Spec] = []
    seen: set[str] = set()
    for entry in declared:
        if type(entry) is not list or not 3 <= len(entry) <= 4:
            return None
        name, dtype, shape = entry[0], entry[1], entry[2]
        if type(name) is not str or not name or name in seen or type(shape) is not list:
            return None
        seen.add(name)
        np_dtype = _DTYPES.get(dtype) if type(dtype) is str else None
        if np_dtype is None or len(shape) > MAX_NDIM:
            return None
        for size in shape:
            if type(size) is not int or size < 0:
                return None
        if 0 in shape and math.prod(max(size, 1) for size in shape) > MAX_ELEMENTS:
            return None
        offset = entry[3] if len(entry) == 4 else None
        if offset is not None and (type(offset) is not int or offset < 0 or offset % ALIGN):
            return None
        specs.append((name, np_dtype, tuple(shape), offset))
    return specs


def _array_specs(declared: object) -> list[Spec]:
    """``(name, dtype, shape, offset)`` per declared array; offset None for a frame."""
    fast = _array_specs_fast(declared)
    if fast is not None:
        return fast
    if not isinstance(declared, list):
        raise _malformed(
            f"expected a list of [name, dtype, shape], got {_type_name(declared)}", "arrays"
        )
    specs: list[Spec] = []
    seen: set[str] = set()
    for i, entry in enumerate(declared):
        if not isinstance(entry, list) or len(entry) not in (3, 4):
            raise _malformed(
                f"expected arrays[{i}] to be [name, dtype, shape] or [name, "
                f"dtype, shape, offset], got {entry!r}",
                "arrays",
            )
        name, dtype, shape = entry[:3]
        if not isinstance(name, str) or not name:
            raise _malformed(
                f"expected arrays[{i}] to have a non-empty str name, got {name!r}", "arrays"
            )
        if name in seen:
            raise _malformed(f"expected unique array names, got {name!r} twice", name)
        seen.add(name)
        if not isinstance(dtype, str) or dtype not in WIRE_DTYPES:
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH,
                f"expected a dtype in {', '.join(WIRE_DTYPES)}, got {dtype!r}",
                name,
            )
        if (
            not isinstance(shape, list)
            or len(shape) > MAX_NDIM
            or not all(_is_int(s) and s >= 0 for s in shape)
        ):
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH,
                f"expected a shape of at most {MAX_NDIM} non-negative ints, got {shape!r}",
                name,
            )
        if 0 in shape and math.prod(max(s, 1) for s in shape) > MAX_ELEMENTS:
            # (0 bytes pass the byte limit below, but numpy refuses such a shape)
            raise ParscaleError(
                ErrorCode.TOO_LARGE,
                f"expected a shape whose non-zero dimensions multiply to at "
                f"most {MAX_ELEMENTS}, got {shape!r}",
                name,
            )
        offset = entry[3] if len(entry) == 4 else None
        if offset is not None and not (_is_int(offset) and offset >= 0 and offset % ALIGN == 0):
            raise _malformed(
                f"expected a shared-memory offset that is a non-negative "
                f"multiple of {ALIGN}, got {offset!r}",
                name,
            )
        specs.append((name, np.dtype(dtype), tuple(shape), offset))
    return specs


def _arrays(
    specs: list[Spec], frames: list[object], max_bytes: int, area: memoryview | None
) -> dict[str, np.ndarray]:
    """Check sizes, frame count, frame lengths and area bounds, then wrap or copy each array.

    A frame is wrapped (zero-copy); an array in the shared area is copied out, so
    that what the peer writes there later changes nothing.
    """
    sizes = [math.prod(shape) * dtype.itemsize for _, dtype, shape, _ in specs]  # Python ints
    if sum(sizes) > max_bytes:
        largest = specs[sizes.index(max(sizes))][0]
        raise ParscaleError(
            ErrorCode.TOO_LARGE,
            f"expected at most {max_bytes} bytes of arrays, got {sum(sizes)} "
            f"declared (largest: {largest!r})",
            largest,
        )
    framed = [s for s in specs if s[3] is None]
    if len(frames) != 1 + len(framed):
        raise _malformed(
            f"expected {1 + len(framed)} frames (the header and one per declared "
            f"array not in shared memory), got {len(frames)}",
            "arrays",
        )
    views = iter([_buffer(f, i) for i, f in enumerate(frames[1:], start=1)])
    placed = []
    for (name, dtype, shape, offset), size in zip(specs, sizes, strict=True):
        if offset is None:
            view = next(views)
            if view.nbytes != size:
                raise ParscaleError(
                    ErrorCode.SHAPE_MISMATCH,
                    f"expected {size} bytes (shape {list(shape)} of "
                    f"{dtype.str}, {dtype.itemsize} bytes each), got "
                    f"{view.nbytes}",
                    name,
                )
        elif area is None:
            raise _malformed(
                "expected a frame: no shared-memory segment is attached "
                "(attach one first, or declare [name, dtype, shape])",
                name,
            )
        elif offset + size > area.nbytes:
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH,
                f"expected bytes [{offset}, {offset + size}) inside the "
                f"shared area of {area.nbytes} bytes",
                name,
            )
        else:
            view = None
        placed.append(view)
    shared = [
        (offset, size, name)
        for (name, _, _, offset), size, view in zip(specs, sizes, placed, strict=True)
        if view is None
    ]
    read = iter(_read_all(area, shared))
    out = {}
    for (name, dtype, shape, _), view in zip(specs, placed, strict=True):
        if view is None:
            arr = next(read).view(dtype).reshape(shape)
        else:
            arr = np.frombuffer(view, dtype=dtype).reshape(shape)
        arr.flags.writeable = False
        out[name] = arr
    return out


def _envelope(header: dict[str, Any], reply: bool) -> ParscaleError | None:
    """Check the header keys and the types of op, req (and ok, error); return the error."""
    keys = _REPLY_KEYS if reply else _REQUEST_KEYS
    for key in header:
        if key not in keys:
            raise _malformed(
                f"unknown header key; expected: {', '.join(sorted(keys))}",
                key if isinstance(key, str) else repr(key),
            )
    for key in ("op", "req", "ok") if reply else ("op", "req"):
        if key not in header:
            raise _malformed(f"expected header key {key!r}, got none", key)
    if not isinstance(header["op"], str):
        raise _malformed(f"expected a str, got {_type_name(header['op'])}", "op")
    if not reply:
        _check_req(header["req"], 0)
        return None
    ok = header["ok"]
    if not isinstance(ok, bool):
        raise _malformed(f"expected a bool, got {_type_name(ok)}", "ok")
    _check_req(header["req"], 0 if ok else -1)
    if ok:
        if "error" in header:
            raise _malformed("expected no error in a reply with ok = true, got one", "error")
        return None
    return _error(header.get("error"))


def _decode(
    frames: object, max_bytes: int, reply: bool, area: memoryview | None = None
) -> Request | Reply:
    frame_list = _frames(frames)
    header = _unpack_header(frame_list[0])
    if "v" not in header:
        raise _malformed("expected a protocol version, got none", "v")
    v = _check_v(header["v"])
    try:
        error = _envelope(header, reply)
        params = header.get("params", {})
        if not isinstance(params, dict):
            raise _malformed(f"expected a map, got {_type_name(params)}", "params")
        _check_plain(params, "")
        specs = _array_specs(header.get("arrays", []))
        arrays = _arrays(specs, frame_list, max_bytes, area)
        # framing has passed: now the content
        if reply:
            return Reply(header["op"], header["req"], header["ok"], params, arrays, error, v)
        return Request(as_op(header["op"]), header["req"], params, arrays, v)
    except ParscaleError as exc:
        if v == PROTOCOL_VERSION:
            raise
        raise ParscaleError(
            ErrorCode.VERSION_MISMATCH,
            f"expected protocol version {PROTOCOL_VERSION}, got {v}, and the "
            f"message does not decode as version {PROTOCOL_VERSION}: {exc}",
            "v",
        ) from None


def decode_request(
    frames: Sequence[object], max_bytes: int = DEFAULT_MAX_BYTES, area: memoryview | None = None
) -> Request:
    """Decode a request, checking all framing before any content.

    Parameters
    ----------
    frames : sequence of bytes-like
        ``[header, array frames...]`` (bytes, bytearray, memoryview, zmq.Frame, ...).
    max_bytes : int
        Limit on the declared bytes of all arrays together.
    area : memoryview, optional
        The sender's shared-memory area (a segment's request area), for arrays declared
        with an offset; without one such arrays are MALFORMED.

    Returns
    -------
    Request
        With ``v`` as sent: the caller checks it with
        :func:`~parscale.protocol.messages.check_version`. Arrays are read-only
        views of the frames (copies of what lay in ``area``).

    Raises
    ------
    ParscaleError
        MALFORMED, TOO_LARGE, SHAPE_MISMATCH or (after the framing) UNKNOWN_OPERATION,
        naming the field; VERSION_MISMATCH if the header says another version and the
        rest does not decode as this one. Never any other exception.

    """
    return _decode(frames, max_bytes, reply=False, area=area)  # type: ignore[return-value]


def decode_reply(
    frames: Sequence[object], max_bytes: int = DEFAULT_MAX_BYTES, area: memoryview | None = None
) -> Reply:
    """Decode a reply, checking all framing before any content.

    Parameters
    ----------
    frames : sequence of bytes-like
        ``[header, array frames...]``.
    max_bytes : int
        Limit on the declared bytes of all arrays together.
    area : memoryview, optional
        The segment's reply area, for arrays declared with an offset.

    Returns
    -------
    Reply
        ``op`` is an :class:`~parscale.protocol.messages.Op` when known, else the
        str sent; ``error`` is rebuilt with
        :meth:`~parscale.protocol.errors.ParscaleError.from_dict`.

    Raises
    ------
    ParscaleError
        As :func:`decode_request`. A well-formed error reply is returned, not raised
        (see :meth:`~parscale.protocol.messages.Reply.raise_for_error`).

    """
    return _decode(frames, max_bytes, reply=True, area=area)  # type: ignore[return-value]


def _error(error: object) -> ParscaleError:
    if not isinstance(error, dict):
        raise _malformed(
            f"expected an error map in a reply with ok = false, got {_type_name(error)}", "error"
        )
    missing = _ERROR_KEYS - set(error)
    if missing:
        raise _malformed(
            f"expected error keys {', '.join(sorted(_ERROR_KEYS))}, missing "
            f"{', '.join(sorted(missing))}",
            "error",
        )
    checks = {
        "code": _is_int(error["code"]),
        "name": isinstance(error["name"], str),
        "message": isinstance(error["message"], str),
        "field": error["field"] is None or isinstance(error["field"], str),
        "ids": isinstance(error["ids"], list) and all(_is_int(i) for i in error["ids"]),
    }
    for key, ok in checks.items():
        if not ok:
            raise _malformed(
                f"expected a well-typed error.{key}, got {error[key]!r}", f"error.{key}"
            )
    return ParscaleError.from_dict(error)


def peek_header(frames: object) -> tuple[str, int]:
    """Best-effort ``(op, req)`` of a message that failed to decode, for the error reply.

    Never raises: returns ``""`` for an unreadable op and ``-1`` for an unreadable
    request id.
    """
    try:
        header = _unpack_header(_frames(frames)[0])
    except ParscaleError:
        return "", -1
    op = header.get("op")
    req = header.get("req")
    return (
        op if isinstance(op, str) else "",
        req if _is_int(req) and 0 <= req <= _INT64[1] else -1,
    )
