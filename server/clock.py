"""Particle time bookkeeping: the one place that says what a time is and when two match.

Every particle carries its own time, a float64 in s (``ParticleStore.time``), and a
``step`` request carries the time ``t`` its client believes the particles are at.
Exactly-once stepping rests on three rules, all relative to the step ``dt`` and never
to the magnitude of ``t``:

- **match**: a particle's time ``own`` matches ``t`` when ``|own - t| <= MATCH * dt``.
  A step already applied moved ``own`` by ``dt``, far outside that, so a repeated
  step (same ``t``) is refused at any magnitude of ``t``; a client that computes its
  times as ``k dt`` instead of summing ``dt`` stays within it for billions of steps.
- **resolution**: ``dt`` must be at least ``RESOLUTION * |own|`` (about 4096 units in
  the last place of the particle's time): then ``own + dt`` moves the time by ``dt``
  to a relative error below 1/4096 and the match rule above is decidable. A ``dt``
  that the time cannot resolve (``1e-6`` at ``t = 1e300``) is refused instead of
  leaving the time where it was.
- **floor**: ``dt >= DT_MIN`` (and finite). Start times lie within ``TIME_RANGE``.

Pure functions over numpy arrays; they raise
:class:`~parscale.protocol.errors.ParscaleError` naming the field and the ids, and
change nothing.
"""

from __future__ import annotations

import math

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server import passes
from parscale.server.validation import per_particle

#: Smallest coupling step accepted, s (the smallest particles, 1 nm, diffuse in ~1e-13 s).
DT_MIN = 1e-18
#: A particle's time matches a client's ``t`` within this fraction of ``dt``.
MATCH = 1e-3
#: ``dt`` must be at least this fraction of the particles' ``|time|`` (2**-40: 4096 ulp).
RESOLUTION = 2.0**-40
#: Start times (``add``'s ``time``) accepted, s: about +-31,700 years.
TIME_RANGE = (-1e12, 1e12)


def checked_dt(dt: object) -> float:
    """``dt`` as a float if it is a finite number >= :data:`DT_MIN`, else INVALID_VALUE."""
    if (
        isinstance(dt, bool)
        or not isinstance(dt, int | float | np.floating)
        or not math.isfinite(dt)
        or not dt >= DT_MIN
    ):
        raise ParscaleError(
            ErrorCode.INVALID_VALUE, f"expected a finite dt >= {DT_MIN:g} s, got {dt!r}", "dt"
        )
    return float(dt)


def check_start_times(time: np.ndarray, ids: np.ndarray) -> None:
    """Refuse start times outside :data:`TIME_RANGE` (field ``time``)."""
    lo, hi = TIME_RANGE
    bad = ~((time >= lo) & (time <= hi))
    if bad.any():
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected {lo:g} s <= time <= {hi:g} s, got {time[bad][:3].tolist()}",
            "time",
            ids[bad],
        )


def check_step(own: np.ndarray, t: object, dt: float, ids: np.ndarray) -> None:
    """Refuse a step of ``dt`` from ``t`` for particles at times ``own`` (in ids' order).

    Raises
    ------
    ParscaleError
        INVALID_VALUE (field ``dt``) when ``dt`` is below the resolution of a
        particle's time; TIME_MISMATCH (field ``t``) when ``t`` is given and a
        particle's time differs from it by more than ``MATCH * dt``; SHAPE_MISMATCH
        or INVALID_VALUE (field ``t``) for a ``t`` that is not one finite number or one
        per id.

    """
    if not ids.size:
        return
    lo, hi = float(own.min()), float(own.max())
    if dt < RESOLUTION * max(abs(lo), abs(hi)):
        bad = dt < RESOLUTION * np.abs(own)
        raise ParscaleError(
            ErrorCode.INVALID_VALUE,
            f"expected dt >= {RESOLUTION:.3g} |time| "
            f"(the resolution of the particle time {own[bad][0]!r} s), got "
            f"{dt!r}",
            "dt",
            ids[bad],
        )
    if t is None:
        return
    tol = MATCH * dt
    if (
        isinstance(t, float | int)
        and not isinstance(t, bool)
        and math.isfinite(t)
        and hi - t <= tol
        and t - lo <= tol
    ):  # one t for all: the range settles it
        return
    t = per_particle("t", t, ids.size, ids)
    bad = ~(np.abs(own - t) <= tol)
    if bad.any():
        raise ParscaleError(
            ErrorCode.TIME_MISMATCH,
            f"client time {t[bad][0]!r} s differs "
            f"from the particle time {own[bad][0]!r} s by more than "
            f"{MATCH:g} dt = {tol:.3g} s",
            "t",
            ids[bad],
        )


def advance(time: np.ndarray, done: slice | np.ndarray, dt: float) -> None:
    """Move the times of the rows ``done`` (a slice or row indices) on by ``dt``, in place.

    A block of rows (a slice) in one compiled pass, on the pool's threads when long.
    """
    if isinstance(done, slice):
        passes.add(time[done], dt)
    else:
        time[done] += dt
