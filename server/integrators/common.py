"""Helpers shared by the integrator method files."""

from __future__ import annotations

import re

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.validation import row_block


def phi_functions(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``exp(x)``, ``phi1(x) = (e^x - 1)/x`` and ``phi2(x) = (e^x - 1 - x)/x^2``.

    Accurate for all ``x <= 0`` including ``x -> 0`` (Taylor series below 1e-3).
    """
    x = np.asarray(x, float)
    small = np.abs(x) < 1e-3
    xs = np.where(small, 1.0, x)
    em1 = np.expm1(xs)
    x2 = x * x
    x3 = x2 * x           # not x**3: numpy's pow for exponent 3 is ~100x slower
    phi1 = np.where(small, 1.0 + x / 2 + x2 / 6 + x3 / 24, em1 / xs)
    phi2 = np.where(small, 0.5 + x / 6 + x2 / 24 + x3 / 120, (em1 - xs) / (xs * xs))
    return np.exp(x), phi1, phi2


def group_rows(*columns: np.ndarray) -> tuple[np.ndarray, list[slice | np.ndarray]]:
    """Group the rows whose values in all ``columns`` (1-D, length n) are exactly equal.

    Returns the unique key rows (shape (c, k)) and, per key, the rows holding it: a
    slice when they are a block (:func:`~parscale.server.validation.row_block`). The
    all-equal case costs two reductions per column and no sort.
    """
    n = columns[0].shape[0]
    if n == 0:
        return np.empty((0, len(columns))), []
    if all(np.minimum.reduce(c) == np.maximum.reduce(c) for c in columns):
        return np.array([[c[0] for c in columns]]), [slice(0, n)]
    keys = np.stack(columns, axis=1)
    unique, inverse = np.unique(keys, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    order = np.argsort(inverse, kind="stable")
    bounds = np.searchsorted(inverse[order], np.arange(unique.shape[0] + 1))
    return unique, [row_block(order[bounds[i]:bounds[i + 1]]) for i in range(unique.shape[0])]


def check_class_keys(name: str, keys: np.ndarray, width: int) -> np.ndarray:
    """Validate restored class keys; raise CONFIG naming ``name`` if they are bad.

    Expected: shape (c, width), finite, every column but the last > 0, the last (h) >= 0.
    """
    keys = np.asarray(keys, dtype=float)
    if keys.ndim != 2 or keys.shape[1] != width or not np.isfinite(keys).all() or \
            (keys[:, :-1] <= 0).any() or (keys[:, -1] < 0).any():
        raise ParscaleError(ErrorCode.CONFIG, f"expected finite class keys of shape (c, {width})"
                            " with dt, radius > 0 and h >= 0", name)
    return keys


#: A diagnostic's row number, as every integrator begins it.
_ROW = re.compile(r"^row (\d+):")


def advance_rows(method, rows: np.ndarray, T: np.ndarray, radius: np.ndarray, bc,
                 dt: float, context: dict):
    """``method.advance`` on the rows ``rows`` (int, (k,)) of a batch, written back in place.

    The rows of the state ``T`` and of a ``step_hint`` in ``context`` are gathered,
    advanced and written back (failed rows: their start state, as ``advance`` leaves
    them). Returns the sub-batch's report, its messages numbered by the batch's rows.
    """
    sub_T = T[rows]
    sub = {k: None if v is None else v[rows] for k, v in context.items()}
    report = method.advance(sub_T, radius[rows], {k: v[rows] for k, v in bc.items()}, dt,
                            **sub)
    T[rows] = sub_T
    if sub.get("step_hint") is not None:
        context["step_hint"][rows] = sub["step_hint"]
    report.messages = [_ROW.sub(lambda hit: f"row {int(rows[int(hit.group(1))])}:", m)
                       for m in report.messages]
    return report


def overlay_rows(rows: np.ndarray, sub, ok: np.ndarray, Q: np.ndarray,
                 extra: np.ndarray | None, methods: dict[str, int]) -> None:
    """Write the report ``sub`` of the sub-batch ``rows`` into a batch's arrays, in place.

    ``ok``, ``Q`` (mean surface heat flow) and ``extra`` (further rates, or None) get the
    sub-batch's values at ``rows``; its particles per method are added to ``methods``.
    """
    ok[rows] = sub.ok
    Q[rows] = sub.Q_mean
    if extra is not None:
        extra[rows] = sub.extra
    for name, count in sub.methods.items():
        methods[name] = methods.get(name, 0) + count


def prefixed(name: str, counters: dict[str, int]) -> dict[str, int]:
    """A sub-integrator's counters under its name: ``{"name.key": value}``."""
    return {f"{name}.{k}": v for k, v in counters.items()}


def message_row(message: str) -> int | None:
    """The batch row a diagnostic names (``row N: ...``), or None."""
    hit = _ROW.match(message)
    return None if hit is None else int(hit.group(1))
