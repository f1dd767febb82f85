"""Error codes and the one exception type that maps onto a wire error."""

from __future__ import annotations

from collections.abc import Iterable
from enum import IntEnum

import numpy as np


class ErrorCode(IntEnum):
    """Error codes carried on the wire (explicit values: never renumber)."""

    INVALID_VALUE = 1  #: NaN/inf, negative radius or coefficient, out-of-range value
    UNKNOWN_ID = 2  #: a particle id the server does not hold
    DUPLICATE_ID = 3  #: an id given twice, or added while already present
    SHAPE_MISMATCH = 4  #: array of the wrong length, shape or dtype
    TIME_MISMATCH = 5  #: client's time differs from the particle's time
    UNKNOWN_FIELD = 6  #: a field or key nobody declared
    MISSING_FIELD = 7  #: a required field or key is absent
    MALFORMED = 8  #: undecodable header, bad framing, garbage bytes
    VERSION_MISMATCH = 9  #: protocol versions differ
    UNKNOWN_OPERATION = 10  #: operation name not in the table
    SOLVER_FAILURE = 11  #: the integrator failed on these particles
    TOO_LARGE = 12  #: message or declared array beyond the configured limit
    CONFIG = 13  #: invalid scene or case configuration
    INTERNAL = 99  #: a bug in parscale; the message says what failed


class ParscaleError(Exception):
    """An error with a code, the offending field and particle ids.

    Parameters
    ----------
    code : ErrorCode
        What kind of error.
    message : str
        Human-readable text saying what was expected and what was got.
    field : str, optional
        The field, key or argument at fault.
    ids : iterable of int, optional
        Global particle ids concerned (at most the first 20 are kept in the text).

    """

    def __init__(
        self,
        code: ErrorCode,
        message: str,
        field: str | None = None,
        ids: Iterable[int] | np.ndarray | None = None,
    ) -> None:
        self.code = ErrorCode(code)
        self.message = message
        self.field = field
        self.ids: list[int] = [] if ids is None else [int(i) for i in np.asarray(ids).ravel()]
        super().__init__(self._text())

    def _text(self) -> str:
        parts = [f"[{self.code.name}]"]
        if self.field:
            parts.append(f"{self.field}:")
        parts.append(self.message)
        if self.ids:
            shown = ", ".join(str(i) for i in self.ids[:20])
            more = f" (+{len(self.ids) - 20} more)" if len(self.ids) > 20 else ""
            parts.append(f"(ids {shown}{more})")
        return " ".join(parts)

    def to_dict(self) -> dict:
        """Return the wire form ``{"code", "name", "message", "field", "ids"}``."""
        return {
            "code": int(self.code),
            "name": self.code.name,
            "message": self.message,
            "field": self.field,
            "ids": self.ids,
        }

    @classmethod
    def from_dict(cls, d: dict) -> ParscaleError:
        """Rebuild an error from its wire form (unknown codes become INTERNAL)."""
        try:
            code = ErrorCode(int(d.get("code", ErrorCode.INTERNAL)))
        except ValueError:
            code = ErrorCode.INTERNAL
        return cls(code, str(d.get("message", "")), d.get("field"), d.get("ids") or None)
