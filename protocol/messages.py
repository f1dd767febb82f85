"""Operations, message types and the one table of what each request carries.

A :class:`Request` or :class:`Reply` is the decoded, transport-free form of a
message (see :mod:`parscale.protocol.codec` for the bytes). :data:`OPS` declares,
for every :class:`Op`, the parameters and arrays of its request (name, type,
required or optional, unit) and what its reply carries; :func:`validate_request`
checks a request against it. Cross-array lengths, particle ids and physics are
the server's business, not this module's.

The protocol is versioned on its own (:data:`PROTOCOL_VERSION`), independently
of the package release.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS, OUTPUT_FIELDS, Field

#: Wire protocol version. Bump on any incompatible change of header, framing or op table.
PROTOCOL_VERSION = 1
#: What a server answers as ``"server"`` in the ``hello`` reply.
SERVER_NAME = "parscale"
#: Default endpoint the server binds (ROUTER) and clients connect to (DEALER).
DEFAULT_ENDPOINT = "tcp://127.0.0.1:5557"


class Op(str, Enum):  # noqa: UP042 - the wire value is the str; StrEnum changes str() only
    """Operations (explicit wire values: never rename)."""

    HELLO = "hello"
    ADD = "add"
    REMOVE = "remove"
    STEP = "step"
    GET = "get"
    SET = "set"
    CHECKPOINT = "checkpoint"
    STATS = "stats"
    PING = "ping"
    SHUTDOWN = "shutdown"
    ATTACH = "attach"
    DETACH = "detach"


def as_op(op: Op | str) -> Op:
    """Return ``op`` as an :class:`Op`, raising UNKNOWN_OPERATION for other names."""
    try:
        return Op(op)
    except ValueError:
        known = [o.value for o in Op]
        raise ParscaleError(
            ErrorCode.UNKNOWN_OPERATION,
            f"expected one of {', '.join(known)}, got {op!r}{_suggest(str(op), known)}",
            "op",
        ) from None


# ---------------------------------------------------------------------------
# Message types
# ---------------------------------------------------------------------------


@dataclass
class Request:
    """A decoded request.

    Attributes
    ----------
    op : Op
        The operation (a known name given as ``str`` is converted).
    req : int
        Request id (>= 0) chosen by the client and echoed in the reply; a retry reuses it.
    params : dict of str to scalar, list or map
        Operation parameters (see :data:`OPS`).
    arrays : dict of str to ndarray
        Named arrays, in wire order. Decoded arrays are read-only views of the frames.
    v : int
        Protocol version the message was written in (:data:`PROTOCOL_VERSION` when encoding).

    """

    op: Op
    req: int
    params: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    v: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        self.op = as_op(self.op)


@dataclass
class Reply:
    """A decoded reply.

    Attributes
    ----------
    op : Op or str
        The operation answered; a ``str`` when it is not a known :class:`Op` (the reply
        to an unknown operation echoes its name, ``""`` if none could be read).
    req : int
        The request id answered; ``-1`` only in an error reply to a request whose id
        could not be read.
    ok : bool
        False when the request was refused; ``error`` then says why.
    params : dict of str to scalar, list or map
        Reply parameters (see :data:`OPS`). Clients ignore keys they do not know.
    arrays : dict of str to ndarray
        Named arrays, in wire order (read-only views when decoded).
    error : ParscaleError or None
        The error when ``ok`` is false, else None.
    v : int
        Protocol version.

    """

    op: Op | str
    req: int
    ok: bool = True
    params: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    error: ParscaleError | None = None
    v: int = PROTOCOL_VERSION

    def __post_init__(self) -> None:
        if (
            isinstance(self.op, str)
            and not isinstance(self.op, Op)
            and self.op in Op._value2member_map_
        ):
            self.op = Op(self.op)

    def raise_for_error(self) -> Reply:
        """Raise :attr:`error` if the reply is not ok; return the reply otherwise."""
        if not self.ok:
            raise (
                self.error
                if self.error is not None
                else ParscaleError(ErrorCode.INTERNAL, "reply has ok = false but no error")
            )
        return self


def error_reply(op: Op | str, req: int, error: ParscaleError) -> Reply:
    """Return the reply refusing request ``req`` of ``op`` with ``error``.

    Parameters
    ----------
    op : Op or str
        The operation as the request named it (``""`` if unreadable).
    req : int
        The request id (``-1`` if unreadable).
    error : ParscaleError
        Why the request was refused.

    """
    return Reply(op=op, req=req, ok=False, error=error)


def check_version(version: object, field: str = "v") -> None:
    """Raise VERSION_MISMATCH unless ``version`` is :data:`PROTOCOL_VERSION`.

    Parameters
    ----------
    version : int
        The version a peer speaks (header ``"v"`` or the ``hello`` parameter ``protocol``).
    field : str
        Name reported in the error.

    """
    if isinstance(version, bool) or not isinstance(version, int) or version != PROTOCOL_VERSION:
        raise ParscaleError(
            ErrorCode.VERSION_MISMATCH,
            f"expected protocol version {PROTOCOL_VERSION}, got {version!r}",
            field,
        )


# ---------------------------------------------------------------------------
# The declarative op table
# ---------------------------------------------------------------------------


class Kind(str, Enum):  # noqa: UP042 - as Op
    """Type of an operation parameter, as it travels in the msgpack header."""

    INT = "int"
    FLOAT = "float"
    BOOL = "bool"
    STR = "str"
    STR_LIST = "list[str]"
    MAP = "map"


def _type_name(value: object) -> str:
    return "nil" if value is None else type(value).__name__


#: Whether a value is of a :class:`Kind` (a bool is not a number).
_KIND_CHECKS = {
    Kind.INT: lambda value: isinstance(value, int) and not isinstance(value, bool),
    Kind.FLOAT: lambda value: isinstance(value, int | float) and not isinstance(value, bool),
    Kind.BOOL: lambda value: isinstance(value, bool),
    Kind.STR: lambda value: isinstance(value, str),
    Kind.STR_LIST: lambda value: (
        isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)
    ),
    Kind.MAP: lambda value: isinstance(value, Mapping),
}


@dataclass(frozen=True)
class Param:
    """One scalar parameter of a request or reply (under ``"params"`` in the header).

    Attributes
    ----------
    name : str
        Key in ``params``.
    kind : Kind
        Wire type. ``float`` accepts msgpack ints too and must be finite; ``int``
        refuses booleans.
    required : bool
        Whether the key must be present.
    unit : str
        SI unit, ``""`` if none.
    doc : str
        One-line meaning.
    choices : tuple of str, optional
        For ``list[str]``: the allowed, non-repeated items.

    """

    name: str
    kind: Kind
    required: bool = True
    unit: str = ""
    doc: str = ""
    choices: tuple[str, ...] | None = None

    def check(self, value: Any) -> None:
        """Raise INVALID_VALUE / UNKNOWN_FIELD naming this parameter if ``value`` is not valid."""
        if not _KIND_CHECKS[self.kind](value):
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"expected {self.kind.value}, got {_type_name(value)} {value!r}",
                self.name,
            )
        if self.kind is Kind.FLOAT and not math.isfinite(value):
            raise ParscaleError(
                ErrorCode.INVALID_VALUE, f"expected a finite number, got {value!r}", self.name
            )
        if self.choices is not None:
            for item in value:
                if item not in self.choices:
                    raise ParscaleError(
                        ErrorCode.UNKNOWN_FIELD,
                        f"expected names from {', '.join(self.choices)}, "
                        f"got {item!r}{_suggest(item, self.choices)}",
                        self.name,
                    )
            if len(set(value)) != len(value):
                repeated = sorted({v for v in value if list(value).count(v) > 1})
                raise ParscaleError(
                    ErrorCode.INVALID_VALUE,
                    f"expected each name once, got {', '.join(repeated)} repeated",
                    self.name,
                )


@dataclass(frozen=True)
class Array:
    """One array of a request or reply (declared in ``"arrays"``, sent as a raw frame).

    Attributes
    ----------
    name : str
        Array name.
    dtype : str
        Wire dtype (numpy ``dtype.str``), e.g. ``"<f8"``.
    ndims : tuple of int
        Allowed numbers of dimensions.
    shape : str
        Shape rule for documentation, ``"(n,)"`` or ``"(n,) or (n,M)"``.
    required : bool
        Whether the array must be present.
    unit : str
        SI unit, ``""`` if none.
    doc : str
        One-line meaning.

    """

    name: str
    dtype: str
    ndims: tuple[int, ...]
    shape: str
    required: bool = True
    unit: str = ""
    doc: str = ""

    def check(self, value: Any) -> None:
        """Raise SHAPE_MISMATCH naming this array if ``value`` has the wrong dtype or ndim."""
        if not isinstance(value, np.ndarray):
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH, f"expected an ndarray, got {_type_name(value)}", self.name
            )
        if value.dtype.str != self.dtype:
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH,
                f"expected dtype {self.dtype} ({np.dtype(self.dtype)}), got "
                f"{value.dtype.str} ({value.dtype})",
                self.name,
            )
        if value.ndim not in self.ndims:
            raise ParscaleError(
                ErrorCode.SHAPE_MISMATCH,
                f"expected shape {self.shape}, got {value.shape}",
                self.name,
            )


def field_array(f: Field, required: bool = False) -> Array:
    """Return the wire :class:`Array` of a per-particle field (float64; shape by its rule)."""
    shape = {
        "n": ((1,), "(n,)"),
        "n,M": ((2,), "(n,M)"),
        "n,G": ((1, 2), "(n,G) or (n,)"),
        "n,S": ((2,), "(n,S)"),
        "n,K": ((2,), "(n,K)"),
        "n,M,K": ((3,), "(n,M,K)"),
    }[f.shape]
    return Array(f.name, "<f8", shape[0], shape[1], required, f.unit, f.doc)


IDS = Array("ids", "<i8", (1,), "(n,)", doc="global particle ids, unique within the message")
FAILED_IDS = Array(
    "failed_ids",
    "<i8",
    (1,),
    "(k,)",
    doc="ids whose step failed; they kept their start state and time",
)
N_REPLY = Param("n", Kind.INT, doc="number of particles affected")
_BOUNDARY_ARRAYS = tuple(field_array(f) for f in BOUNDARY_FIELDS.values())
_OUTPUT_ARRAYS = tuple(field_array(f) for f in OUTPUT_FIELDS.values())
_OUTPUT_NAMES = tuple(OUTPUT_FIELDS)


@dataclass(frozen=True)
class OpSpec:
    """What one operation's request and reply carry.

    Attributes
    ----------
    op : Op
        The operation.
    doc : str
        What it does.
    params, arrays : tuple
        Request parameters and arrays; anything else is refused (UNKNOWN_FIELD).
    reply_params, reply_arrays : tuple
        What an ok reply carries. Output arrays come in the order requested, each in
        the order of the request's ``ids``. A reply may carry further parameters,
        which clients ignore.

    """

    op: Op
    doc: str
    params: tuple[Param, ...] = ()
    arrays: tuple[Array, ...] = ()
    reply_params: tuple[Param, ...] = ()
    reply_arrays: tuple[Array, ...] = ()

    def __post_init__(self) -> None:
        for group in (self.params, self.arrays, self.reply_params, self.reply_arrays):
            names = [item.name for item in group]
            if len(set(names)) != len(names):
                raise RuntimeError(f"duplicate name in the op table entry of {self.op.value}")


def _ops(*specs: OpSpec) -> dict[Op, OpSpec]:
    table = {s.op: s for s in specs}
    if set(table) != set(Op) or len(table) != len(specs):
        raise RuntimeError("the op table must hold exactly one entry per Op")
    return table


#: The op table: one entry per :class:`Op`.
OPS: dict[Op, OpSpec] = _ops(
    OpSpec(
        Op.HELLO,
        "Check the protocol version and learn the scene; send first.",
        params=(
            Param("protocol", Kind.INT, doc="protocol version the client speaks"),
            Param("client", Kind.STR, False, doc="free-form client name, for logs"),
        ),
        reply_params=(
            Param("server", Kind.STR, doc='always "parscale"'),
            Param("protocol", Kind.INT, doc="protocol version the server speaks"),
            Param("scene", Kind.MAP, doc="the scene the server runs"),
            Param(
                "shared_memory", Kind.BOOL, False, doc="whether the server accepts `attach` (2.5)"
            ),
            Param(
                "shards",
                Kind.MAP,
                False,
                doc="a sharded server (`mpirun -np K parscale serve`): this shard's `rank`, "
                "the `size` K and every shard's `endpoints`, in rank order",
            ),
        ),
    ),
    OpSpec(
        Op.ADD,
        "Add new particles.",
        params=(
            Param("time", Kind.FLOAT, False, "s", "start time of every new particle (default 0)"),
        ),
        arrays=(
            IDS,
            Array("radius", "<f8", (1,), "(n,)", unit="m", doc="radius, 1e-9 .. 1e3"),
            Array(
                "T_initial",
                "<f8",
                (1, 2),
                "(n,) or (n,M)",
                unit="K",
                doc="uniform initial temperature, or a full profile (centre first)",
            ),
            Array(
                "c_initial",
                "<f8",
                (2, 3),
                "(n,K) or (n,M,K)",
                False,
                "kmol/m^3",
                doc="scenes with species: uniform initial concentrations, or full "
                "profiles (default: the scene's initial values)",
            ),
        ),
        reply_params=(N_REPLY,),
    ),
    OpSpec(
        Op.REMOVE,
        "Remove particles (all ids must be held).",
        arrays=(IDS,),
        reply_params=(N_REPLY,),
    ),
    OpSpec(
        Op.STEP,
        "Push boundary values, advance by dt from t, return the requested outputs.",
        params=(
            Param("t", Kind.FLOAT, unit="s", doc="time the client believes its particles are at"),
            Param("dt", Kind.FLOAT, unit="s", doc="coupling step, > 0"),
            Param("outputs", Kind.STR_LIST, doc="output fields to return", choices=_OUTPUT_NAMES),
        ),
        arrays=(IDS, *_BOUNDARY_ARRAYS),
        reply_params=(
            Param("methods", Kind.MAP, doc="particles advanced per method"),
            Param(
                "solve_time",
                Kind.FLOAT,
                unit="s",
                doc="server wall time spent integrating before the reply "
                "(see 6. Semantics: the reply is the finished step)",
            ),
        ),
        reply_arrays=(*_OUTPUT_ARRAYS, FAILED_IDS),
    ),
    OpSpec(
        Op.GET,
        "Return output fields of held particles without stepping.",
        params=(
            Param("fields", Kind.STR_LIST, doc="output fields to return", choices=_OUTPUT_NAMES),
        ),
        arrays=(IDS,),
        reply_arrays=_OUTPUT_ARRAYS,
    ),
    OpSpec(
        Op.SET,
        "Set held boundary values now (T_reset resets the profile at once).",
        arrays=(IDS, *_BOUNDARY_ARRAYS),
        reply_params=(N_REPLY,),
    ),
    OpSpec(
        Op.CHECKPOINT,
        "Write the whole particle state to a checkpoint file now, atomically.",
        params=(
            Param(
                "name",
                Kind.STR,
                False,
                doc="a plain file name (*.npz, no '/', no '..') in the directory "
                "of the server's --checkpoint file; default: that file",
            ),
        ),
        reply_params=(
            Param("path", Kind.STR, doc="absolute path of the file written"),
            Param("particles", Kind.INT, doc="particles written"),
            Param("bytes", Kind.INT, doc="size of the file in bytes"),
            Param("seconds", Kind.FLOAT, unit="s", doc="server wall time spent writing"),
        ),
    ),
    OpSpec(
        Op.STATS,
        "Counters: particles held, steps, integrator work.",
        reply_params=(
            Param("particles", Kind.INT, doc="particles held"),
            Param("steps", Kind.INT, doc="step requests served"),
            Param("methods", Kind.MAP, doc="particle steps per method"),
            Param(
                "accuracy",
                Kind.MAP,
                False,
                doc="with `solver.accuracy` under `auto`: `target` (K), "
                "`bound_max` and `bound_mean` (K, the error bound of the "
                "particles' skipping and lumping so far), `cheap` (particles "
                "skipped or lumped in their last step); in a scene with "
                "species and `solver.accuracy_concentration`: `target` (K, "
                "with a heat equation), `target_concentration` (kmol/m^3), "
                "`used_max` and `used_mean` (the fraction of the targets the "
                "particles' skipping has used: a bound on the local errors "
                "it left, each run of skipped steps' when it ended), "
                "`skipping` (particles skipped in their last step)",
            ),
        ),
    ),
    OpSpec(Op.PING, "Liveness check; changes nothing."),
    OpSpec(Op.SHUTDOWN, "Ask the server to stop after replying."),
    OpSpec(
        Op.ATTACH,
        "Share a memory segment with the server (same machine, same user): "
        "arrays declared with an offset then travel through it (2.5).",
        params=(
            Param(
                "path",
                Kind.STR,
                doc="the segment file, /dev/shm/parscale-<32 hex digits>, created by the client",
            ),
            Param(
                "request_bytes",
                Kind.INT,
                unit="B",
                doc="size of the request area (the file's first bytes)",
            ),
            Param(
                "reply_bytes",
                Kind.INT,
                unit="B",
                doc="size of the reply area (the rest of the file)",
            ),
        ),
        reply_params=(
            Param("request_bytes", Kind.INT, unit="B", doc="as requested"),
            Param("reply_bytes", Kind.INT, unit="B", doc="as requested"),
        ),
    ),
    OpSpec(Op.DETACH, "Stop sharing memory: the server unmaps this client's segment."),
)


def _suggest(name: str, known: Any) -> str:
    close = difflib.get_close_matches(name, list(known), n=3)
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""


def _check_names(
    op: Op, what: str, given: Mapping[str, Any], declared: tuple[Param, ...] | tuple[Array, ...]
) -> None:
    known = [d.name for d in declared]
    for name in given:
        if name not in known:
            expected = ", ".join(known) if known else "none"
            raise ParscaleError(
                ErrorCode.UNKNOWN_FIELD,
                f"unknown {what} of {op.value!r}{_suggest(name, known)}; expected: {expected}",
                name,
            )
    for d in declared:
        if d.required and d.name not in given:
            raise ParscaleError(
                ErrorCode.MISSING_FIELD,
                f"{op.value!r} requires {what} {d.name!r}, got none",
                d.name,
            )


def validate_request(request: Request) -> OpSpec:
    """Check a request's parameters and arrays against :data:`OPS`.

    Checks names (unknown, then missing), parameter types and array dtypes and
    ndim. Does not check lengths across arrays, ids or physical ranges.

    Parameters
    ----------
    request : Request
        The decoded request.

    Returns
    -------
    OpSpec
        The op's table entry.

    Raises
    ------
    ParscaleError
        UNKNOWN_OPERATION, UNKNOWN_FIELD, MISSING_FIELD, INVALID_VALUE or
        SHAPE_MISMATCH, naming the field.

    """
    spec = OPS[as_op(request.op)]
    _check_names(spec.op, "parameter", request.params, spec.params)
    for p in spec.params:
        if p.name in request.params:
            p.check(request.params[p.name])
    _check_names(spec.op, "array", request.arrays, spec.arrays)
    for a in spec.arrays:
        if a.name in request.arrays:
            a.check(request.arrays[a.name])
    return spec
