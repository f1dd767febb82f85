"""parscale clients: the library a DEM code calls (the mock DEM and LIGGGHTS driver follow)."""

from parscale.client.client import Client, ClientTimeout, PendingStep
from parscale.protocol.errors import ErrorCode, ParscaleError

__all__ = ["Client", "ClientTimeout", "ErrorCode", "ParscaleError", "PendingStep"]
