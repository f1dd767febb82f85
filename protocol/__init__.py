"""parscale wire protocol: field names, error codes, operations and (de)serialisation.

Pure: depends on the standard library, numpy and msgpack only (no transport), so a
DEM client can import it without the server's numerics. The protocol is described
for implementers in other languages in ``protocol/README.md``.
"""

from parscale.protocol.codec import (
    DEFAULT_MAX_BYTES,
    MAX_HEADER_BYTES,
    WIRE_DTYPES,
    decode_reply,
    decode_request,
    encode_reply,
    encode_request,
    peek_header,
)
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS, OUTPUT_FIELDS, Field
from parscale.protocol.messages import (
    DEFAULT_ENDPOINT,
    OPS,
    PROTOCOL_VERSION,
    SERVER_NAME,
    Op,
    OpSpec,
    Reply,
    Request,
    check_version,
    error_reply,
    validate_request,
)

__all__ = [
    "BOUNDARY_FIELDS",
    "DEFAULT_ENDPOINT",
    "DEFAULT_MAX_BYTES",
    "MAX_HEADER_BYTES",
    "OPS",
    "OUTPUT_FIELDS",
    "PROTOCOL_VERSION",
    "SERVER_NAME",
    "WIRE_DTYPES",
    "ErrorCode",
    "Field",
    "Op",
    "OpSpec",
    "ParscaleError",
    "Reply",
    "Request",
    "check_version",
    "decode_reply",
    "decode_request",
    "encode_reply",
    "encode_request",
    "error_reply",
    "peek_header",
    "validate_request",
]
