"""Validation of per-particle input arrays, shared by the system's operations.

Every check raises :class:`~parscale.protocol.errors.ParscaleError` naming the field,
the ids at fault and what was expected; none changes anything.
"""

from __future__ import annotations

import sys

import numba
import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import BOUNDARY_FIELDS, INITIAL_FIELDS, RADIUS_RANGE
from parscale.server.passes import chunk_rows, chunks, light, light_jit

#: Per-species boundary fields that may not be negative (N_imposed may).
NON_NEGATIVE_SPECIES = ("c_fluid", "k_mass", "c_wall")
#: Arrays of at least this many values are checked in one compiled pass (the call costs
#: less than one numpy reduction at any size; fewer values: nothing to check).
FUSED_MIN = 1
LARGEST = sys.float_info.max


@light_jit
def _count_within(values, lo, hi, open_lo):  # pragma: no cover - compiled
    """How many values lie in ``(lo, hi]`` (``open_lo``) or ``[lo, hi]``: one pass.

    NaN fails every comparison; with finite ``lo`` and ``hi`` so do infinities. Counted
    rather than and-ed, so that the loop vectorises (unsigned indices: see the modal
    kernels' docstring).
    """
    rows = values.shape[0]
    count = 0
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        part = 0
        if open_lo:
            for i in range(a, b):
                x = values[i]
                part += 1 if (x > lo and x <= hi) else 0
        else:
            for i in range(a, b):
                x = values[i]
                part += 1 if (x >= lo and x <= hi) else 0
        count += part
    return count


def _all_within(values: np.ndarray, lo: float, hi: float, open_lo: bool) -> bool:
    """Whether every value lies in ``(lo, hi]`` (``open_lo``) or ``[lo, hi]``."""
    n = values.shape[0]
    return light(_count_within, n, values, lo, hi, open_lo) == n


@light_jit
def _count_fitting(own, dt, resolution, t, tol):  # pragma: no cover - compiled
    """How many particle times fit a step of ``dt`` from ``t`` (see :func:`times_fit`)."""
    rows = own.shape[0]
    count = 0
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        part = 0
        if t != t:
            for i in range(a, b):
                x = own[i]
                part += 1 if dt >= resolution * abs(x) else 0
        else:
            for i in range(a, b):
                x = own[i]
                part += 1 if (dt >= resolution * abs(x) and x - t <= tol and t - x <= tol) else 0
        count += part
    return count


def times_fit(own: np.ndarray, dt: float, resolution: float, t: float, tol: float) -> bool:
    """Whether every particle time fits a step of ``dt`` from ``t``, in one pass.

    Each time ``x`` of ``own`` must have ``dt >= resolution |x|`` and, unless ``t`` is NaN
    (no time given), ``x - t <= tol`` and ``t - x <= tol``: the tests
    :func:`parscale.server.clock.check_step` makes of the range, element by element
    (rounding is monotonic, so the two agree exactly).
    """
    n = own.shape[0]
    return light(_count_fitting, n, own, dt, resolution, t, tol) == n


@light_jit
def _reset_bits(values, initial):  # pragma: no cover - compiled
    rows = values.shape[0]
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        for i in range(a, b):
            if values[i] != initial:
                values[i] = initial


def reset(values: np.ndarray, initial: float) -> None:
    """Set the flat float64 array ``values`` to ``initial`` in place, bit for bit.

    Only entries whose bits differ are written: after a step without radius changes,
    none (one read pass and no writes, where a fill writes every entry).
    """
    bits = values.view(np.int64)
    light(_reset_bits, bits.shape[0], bits, np.float64(initial).view(np.int64))


def row_block(rows: np.ndarray) -> slice | np.ndarray:
    """``slice(a, b)`` when ``rows`` is the ascending block ``a, a+1, ..., b-1``, else ``rows``.

    A DEM rank sends its particles in the order it added them, so its rows are one
    block and the store can be read and written through views instead of gathers.
    """
    if (
        rows.size
        and rows[-1] - rows[0] + 1 == rows.size
        and (rows.size == 1 or bool((rows[1:] - rows[:-1] == 1).all()))
    ):
        return slice(int(rows[0]), int(rows[-1]) + 1)
    return rows


def permuted_block(rows: np.ndarray) -> slice | None:
    """``slice(a, b)`` if the distinct ``rows`` are ``a .. b-1`` in any order, else None."""
    if rows.size < 2:
        return None
    lo, hi = int(rows.min()), int(rows.max())
    return slice(lo, hi + 1) if hi - lo + 1 == rows.size else None


def per_particle(name: str, value, k: int, ids: np.ndarray | None = None) -> np.ndarray:
    """Return ``value`` as a finite float64 array of shape (k,) (scalars broadcast)."""
    arr = np.asarray(value, dtype=float) if not isinstance(value, np.ndarray) else value
    if arr.ndim == 0:
        arr = np.full(k, float(arr))
    if arr.shape != (k,):
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH,
            f"expected shape ({k},) (one value per id), got {arr.shape}",
            name,
        )
    if arr.dtype.kind not in "fiu":
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH, f"expected real numbers, got {arr.dtype}", name
        )
    arr = arr.astype(float, copy=False)
    # two reductions in the common case, no temporaries: NaN propagates into the minimum
    if arr.size and not (-np.inf < np.minimum.reduce(arr) and np.maximum.reduce(arr) < np.inf):
        bad = ~np.isfinite(arr)
        if bad.any():
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                "expected finite values, got NaN or inf",
                name,
                ids[bad] if ids is not None else None,
            )
    return arr


def checked_field(name: str, value, ids: np.ndarray) -> np.ndarray:
    """:func:`per_particle` and :func:`check_bounds` of a per-particle field, fused.

    A float64 array of one value per id is checked in one compiled pass (finite, within
    the field table's bounds) and returned as it is; anything else, and any array that
    fails, goes through the two checks, which raise their own errors (same messages).
    """
    k = ids.size
    if (
        isinstance(value, np.ndarray)
        and value.dtype == np.float64
        and value.shape == (k,)
        and k >= FUSED_MIN
    ):
        field = BOUNDARY_FIELDS.get(name) or INITIAL_FIELDS.get(name)
        # (finite bounds: infinities fail them)
        lo = -LARGEST if field is None or field.minimum is None else float(field.minimum)
        hi = LARGEST if field is None or field.maximum is None else float(field.maximum)
        open_lo = field is not None and field.minimum is not None and field.exclusive_minimum
        if _all_within(value, max(lo, -LARGEST), min(hi, LARGEST), open_lo):
            return value
    arr = per_particle(name, value, k, ids)
    check_bounds(name, arr, ids)
    return arr


def check_radius(arr: np.ndarray, ids: np.ndarray) -> None:
    """Raise INVALID_VALUE naming the ids whose radius lies outside ``RADIUS_RANGE``.

    (Volumes ~ R^3 then stay far from under- and overflow, and the remap between any
    two radii stays exact to round-off.)
    """
    lo, hi = RADIUS_RANGE
    bad = ~((arr >= lo) & (arr <= hi))
    if bad.any():
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected {lo:g} m <= radius <= {hi:g} m, got {arr[bad][:3].tolist()}",
            "radius",
            ids[bad],
        )


def check_positive(name: str, arr: np.ndarray, ids: np.ndarray, strict: bool) -> None:
    """Raise INVALID_VALUE naming the ids where ``arr`` is negative (or zero if ``strict``).

    One reduction in the common case (``arr`` finite: see :func:`per_particle`).
    """
    if not arr.size:
        return
    lowest = np.minimum.reduce(arr)
    if lowest > 0 or (lowest == 0 and not strict):
        return
    bad = arr <= 0 if strict else arr < 0
    if bad.any():
        relation = "> 0" if strict else ">= 0"
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected {relation}, got {arr[bad][:5].tolist()}",
            name,
            ids[bad],
        )


def per_gas_species(name: str, value, ids: np.ndarray, gas_names: tuple[str, ...]) -> np.ndarray:
    """A per-gas-species boundary array as shape (k, G) (G = ``len(gas_names)``), validated.

    A scalar broadcasts; (k,) is accepted for a single gas species.
    """
    k, g = ids.size, len(gas_names)
    arr = np.asarray(value, dtype=float) if not isinstance(value, np.ndarray) else value
    if arr.ndim == 0:
        arr = np.full((k, g), float(arr))
    elif arr.shape == (k,) and g == 1:
        arr = arr[:, None]
    if arr.shape != (k, g) or arr.dtype.kind not in "fiu":
        gas = ", ".join(gas_names)
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH,
            f"expected real numbers of shape "
            f"({k}, {g}) (one column per gas species: {gas}), got "
            f"{arr.shape} {arr.dtype}",
            name,
        )
    arr = arr.astype(float, copy=False)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ParscaleError(
            ErrorCode.INVALID_VALUE, "expected finite values, got NaN or inf", name, ids[bad]
        )
    if name in NON_NEGATIVE_SPECIES:
        bad = (arr < 0).any(axis=1)
        if bad.any():
            raise ParscaleError(
                ErrorCode.INVALID_VALUE,
                f"expected >= 0, got {arr[bad][:3].tolist()}",
                name,
                ids[bad],
            )
    return arr


def check_bounds(name: str, arr: np.ndarray, ids: np.ndarray) -> None:
    """Raise INVALID_VALUE naming the ids where ``arr`` leaves the field's physical bounds.

    The bounds are the field table's (``minimum``, ``maximum``, ``exclusive_minimum``
    of :data:`~parscale.protocol.fields.BOUNDARY_FIELDS` or ``INITIAL_FIELDS``); one
    row per id (``arr`` of shape (k,) or (k, ...)). Two reductions when all are within.
    """
    field = BOUNDARY_FIELDS.get(name) or INITIAL_FIELDS.get(name)
    if field is None or not arr.size:
        return
    lo, hi = field.minimum, field.maximum
    low, high = np.minimum.reduce(arr, axis=None), np.maximum.reduce(arr, axis=None)
    if (lo is None or low > lo or (low == lo and not field.exclusive_minimum)) and (
        hi is None or high <= hi
    ):
        return
    flat = arr.reshape(arr.shape[0], -1)
    bad = np.zeros(flat.shape[0], bool)
    if lo is not None:
        bad |= ((flat <= lo) if field.exclusive_minimum else (flat < lo)).any(axis=1)
    if hi is not None:
        bad |= (flat > hi).any(axis=1)
    bad |= ~np.isfinite(flat).all(axis=1)
    if bad.any():
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected finite values, {field.bounds_text()}, got {flat[bad][:3, :4].tolist()}",
            name,
            ids[bad],
        )
