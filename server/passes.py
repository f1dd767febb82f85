"""Light compiled passes over per-particle arrays, on the pool's threads when long.

A light pass costs about a nanosecond a row (a check, a copy, a sum of one array); a
server step makes a dozen of them around the integrator's kernel, so on several cores
they run in parallel too, or they would bound the speed-up. Each kernel loops over
chunks of :data:`CHUNK` rows in ``numba.prange``, each chunk alone (elementwise writes,
integer counts), so the results are the same for any thread count; every index inside a
chunk is unsigned (a signed one keeps LLVM from vectorising, see
:mod:`~parscale.server.integrators.modal_kernels`). Call a kernel through :func:`light`
so that short arrays stay on the calling thread.
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np
from parscale.server.threads import run_parallel

#: Rows per chunk of a light pass.
CHUNK = 1 << 13
#: A light pass of fewer rows runs on the calling thread alone (waking the pool's other
#: threads costs about what a thread saves on this many rows).
PARALLEL_MIN = 1 << 15


def light_jit(func: Callable[..., object]) -> Callable[..., object]:
    """Compile ``func``, a light pass over chunks (``numba.prange``), cached on disk."""
    return numba.njit(cache=True, nogil=True, parallel=True)(func)


def light(kernel: Callable[..., object], rows: int, *args) -> object:
    """``kernel(*args)``, a :func:`light_jit` pass over ``rows`` rows (see the module doc)."""
    return run_parallel(kernel, rows, PARALLEL_MIN, *args)


@light_jit
def _copy(dst, src):  # pragma: no cover - compiled
    n = np.uint64(src.shape[0])
    size = np.uint64(CHUNK)
    for chunk in numba.prange((src.shape[0] + CHUNK - 1) // CHUNK):
        a = np.uint64(chunk) * size
        for i in range(a, min(a + size, n)):
            dst[i] = src[i]


def copy(dst: np.ndarray, src: np.ndarray) -> None:
    """``dst[...] = src``: compiled for two float64 1-D arrays of one length, else numpy's."""
    if dst.ndim == 1 and dst.shape == np.shape(src) and dst.dtype == src.dtype == np.float64:
        light(_copy, src.shape[0], dst, src)
    else:
        dst[...] = src


@light_jit
def _add(values, amount):  # pragma: no cover - compiled
    n = np.uint64(values.shape[0])
    size = np.uint64(CHUNK)
    for chunk in numba.prange((values.shape[0] + CHUNK - 1) // CHUNK):
        a = np.uint64(chunk) * size
        for i in range(a, min(a + size, n)):
            values[i] += amount


def add(values: np.ndarray, amount: float) -> None:
    """``values += amount`` in place (1-D), bit for bit numpy's."""
    light(_add, values.shape[0], values, amount)


def compile_passes() -> None:
    """Compile (or load) the generic passes for the arrays a step gives them."""
    x = np.ones(2)
    frozen = x.copy()
    frozen.flags.writeable = False
    for src in (x, frozen):
        copy(np.empty(2), src)
    add(x, 1.0)
