"""Strict reading of TOML tables: every key is declared, typed and checked once.

Unknown keys are errors that suggest the closest declared key; missing keys name
their full dotted path. Used by the scene and the stand-alone case readers.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from typing import Any

from parscale.protocol.errors import ErrorCode, ParscaleError


def config_error(path: str, message: str) -> ParscaleError:
    """Return a configuration error for the dotted key ``path``."""
    return ParscaleError(ErrorCode.CONFIG, message, field=path)


class Table:
    """A TOML table being read; call :meth:`done` to reject leftover keys.

    Parameters
    ----------
    data : dict
        The parsed table.
    path : str
        Dotted path of the table, used in error messages ("" for the root).

    """

    def __init__(self, data: Any, path: str = "") -> None:
        if not isinstance(data, dict):
            raise config_error(path or "<root>", f"expected a table, got {type(data).__name__}")
        self._data = data
        self._path = path
        self._read: set[str] = set()
        self._declared: set[str] = set()

    def key(self, name: str) -> str:
        """Dotted path of ``name`` in this table."""
        return f"{self._path}.{name}" if self._path else name

    def has(self, name: str) -> bool:
        """Whether ``name`` is present (declares it as a known key)."""
        self._declared.add(name)
        return name in self._data

    def raw(self, name: str, default: Any = ..., declared: bool = True) -> Any:
        """Return the value of ``name`` unchecked; ``default`` ``...`` means required."""
        self._declared.add(name)
        if name not in self._data:
            if default is ...:
                raise config_error(self.key(name), "required key is missing")
            return default
        self._read.add(name)
        return self._data[name]

    def number(
        self,
        name: str,
        default: Any = ...,
        *,
        minimum: float | None = None,
        exclusive: bool = False,
        maximum: float | None = None,
    ) -> float:
        """Return a finite float, checked against ``minimum`` (``exclusive``: >) and ``maximum``."""
        value = self.raw(name, default)
        return check_number(
            self.key(name), value, minimum=minimum, exclusive=exclusive, maximum=maximum
        )

    def integer(
        self,
        name: str,
        default: Any = ...,
        *,
        minimum: int | None = None,
        maximum: int | None = None,
    ) -> int:
        """Return an int within ``[minimum, maximum]``."""
        value = self.raw(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise config_error(self.key(name), f"expected an integer, got {value!r}")
        if minimum is not None and value < minimum:
            raise config_error(self.key(name), f"expected >= {minimum}, got {value}")
        if maximum is not None and value > maximum:
            raise config_error(self.key(name), f"expected <= {maximum}, got {value}")
        return value

    def choice(self, name: str, options: Iterable[str], default: Any = ...) -> str:
        """Return a string that must be one of ``options``."""
        options = tuple(options)
        value = self.raw(name, default)
        if value not in options:
            raise config_error(
                self.key(name), f"expected one of {', '.join(map(repr, options))}, got {value!r}"
            )
        return value

    def table(self, name: str, default: Any = ...) -> Table:
        """Return the sub-table ``name`` (``default`` ``{}`` makes it optional)."""
        return Table(self.raw(name, default), self.key(name))

    def names(self) -> list[str]:
        """All keys present in the table."""
        return list(self._data)

    def done(self) -> None:
        """Raise for any key that was present but never declared."""
        for name in self._data:
            if name not in self._declared:
                close = difflib.get_close_matches(name, sorted(self._declared), n=3)
                hint = (
                    f"; did you mean {' or '.join(map(repr, close))}?"
                    if close
                    else (
                        f"; known keys: {', '.join(sorted(self._declared))}"
                        if self._declared
                        else ""
                    )
                )
                raise config_error(self.key(name), f"unknown key{hint}")


def check_number(
    path: str,
    value: Any,
    *,
    minimum: float | None = None,
    exclusive: bool = False,
    maximum: float | None = None,
) -> float:
    """Check that ``value`` is a finite real number within bounds and return it as float."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise config_error(path, f"expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise config_error(path, f"expected a finite number, got {value}")
    if minimum is not None and (value <= minimum if exclusive else value < minimum):
        raise config_error(path, f"expected {'>' if exclusive else '>='} {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise config_error(path, f"expected <= {maximum}, got {value}")
    return value
