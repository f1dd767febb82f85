"""parscale wire protocol: field names, error codes and (de)serialisation.

Pure: depends on the standard library, numpy and msgpack only, so a DEM client
can import it without the server's numerics.
"""

from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS, OUTPUT_FIELDS, Field

__all__ = ["BOUNDARY_FIELDS", "OUTPUT_FIELDS", "ErrorCode", "Field", "ParscaleError"]
