"""How many threads the compiled loops over particles use (numba's pool).

Every compiled kernel computes each particle alone, so results do not depend on the
count; ``parscale serve`` and ``parscale run`` take it as ``--threads``.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import numba


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity), at least 1."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except AttributeError:  # pragma: no cover - platforms without affinity
        return max(os.cpu_count() or 1, 1)


def pool_size() -> int:
    """Threads numba's pool has (``NUMBA_NUM_THREADS``): the most :func:`set_threads` takes."""
    return int(numba.config.NUMBA_NUM_THREADS)


def set_threads(count: int | None = None) -> int:
    """Use ``count`` threads (None: :func:`available_cores`, capped by the pool); returns it.

    Raises
    ------
    ValueError
        If ``count`` is not between 1 and :func:`pool_size`.

    """
    if count is None:
        count = min(available_cores(), pool_size())
    count = int(count)
    if not 1 <= count <= pool_size():
        raise ValueError(
            f"--threads must be between 1 and {pool_size()} (numba's pool, NUMBA_NUM_THREADS), "
            f"got {count}"
        )
    numba.set_num_threads(count)
    return count


def thread_count() -> int:
    """Threads the compiled loops use now."""
    return int(numba.get_num_threads())


def run_parallel(kernel: Callable[..., object], rows: int, minimum: int, *args) -> object:
    """``kernel(*args)`` on the pool's threads, or on the calling thread below ``minimum``.

    A call of fewer than ``minimum`` rows runs on the calling thread alone (waking the
    others costs more than they save). The results are the same either way: every
    compiled kernel computes each particle alone.
    """
    if rows >= minimum:
        return kernel(*args)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        return kernel(*args)
    finally:
        numba.set_num_threads(threads)
