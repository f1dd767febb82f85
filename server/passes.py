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

import types
from collections.abc import Callable

import numba
import numpy as np

#: Rows per chunk of a light pass.
CHUNK = 1 << 13
#: A light pass of fewer rows runs serially on the calling thread (waking the pool's
#: other threads costs about what a thread saves on this many rows).
PARALLEL_MIN = 1 << 15


@numba.njit(inline="always")
def chunks(rows):  # pragma: no cover - compiled
    """How many :data:`CHUNK`-row chunks ``rows`` rows make (the ``prange`` of a pass)."""
    return (rows + CHUNK - 1) // CHUNK


@numba.njit(inline="always")
def chunk_rows(chunk, rows):  # pragma: no cover - compiled
    """The rows ``a .. b - 1`` of chunk ``chunk`` of ``rows``, as unsigned ``(a, b)``."""
    a = np.uint64(chunk) * np.uint64(CHUNK)
    return a, min(a + np.uint64(CHUNK), np.uint64(rows))


class LightPass:
    """A light pass compiled twice from its one source: serially and on the pool's threads.

    ``serial`` (``prange`` runs as ``range``: a call costs under a microsecond) takes
    short arrays, ``parallel`` long ones (see :func:`light`); both cached on disk, apart
    (each under its own name: numba's cache does not tell compilations of one function
    apart by their options, and would load one for the other).
    """

    def __init__(self, func: Callable[..., object]) -> None:
        self.serial = numba.njit(cache=True, nogil=True)(_named(func, "serial"))
        self.parallel = numba.njit(cache=True, nogil=True, parallel=True)(_named(func, "parallel"))
        self.__doc__, self.__name__ = func.__doc__, func.__name__
        PASSES.append(self)

    def __call__(self, *args):
        """The serial pass (a direct call: short arrays, compile-ahead warm-ups)."""
        return self.serial(*args)

    def compile_parallel(self) -> None:
        """Compile (or load) the parallel pass for every signature the serial one has."""
        for signature in self.serial.signatures:
            self.parallel.compile(signature)


def _named(func: Callable[..., object], kind: str) -> Callable[..., object]:
    """``func`` again (the same code), under the qualified name ``<name>_<kind>``."""
    twin = types.FunctionType(
        func.__code__, func.__globals__, func.__name__, func.__defaults__, func.__closure__
    )
    twin.__qualname__ = f"{func.__qualname__}_{kind}"
    return twin


#: Every :class:`LightPass`, for :func:`compile_parallel`.
PASSES: list[LightPass] = []


def light_jit(func: Callable[..., object]) -> LightPass:
    """``func``, a light pass over chunks in ``numba.prange``, as a :class:`LightPass`."""
    return LightPass(func)


def light(kernel: LightPass, rows: int, *args) -> object:
    """``kernel`` over ``rows`` rows: serially below :data:`PARALLEL_MIN`, else in parallel."""
    return kernel.serial(*args) if rows < PARALLEL_MIN else kernel.parallel(*args)


def compile_parallel() -> None:
    """The parallel twin of every light pass, for the signatures compiled so far.

    Called last by the compile-ahead functions, after their warm-up calls compiled the
    serial passes: a first long step then compiles nothing.
    """
    for kernel in PASSES:
        kernel.compile_parallel()


@light_jit
def _copy(dst, src):  # pragma: no cover - compiled
    rows = src.shape[0]
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        for i in range(a, b):
            dst[i] = src[i]


def copy(dst: np.ndarray, src: np.ndarray) -> None:
    """``dst[...] = src``: compiled for two float64 1-D arrays of one length, else numpy's."""
    if dst.ndim == 1 and dst.shape == np.shape(src) and dst.dtype == src.dtype == np.float64:
        light(_copy, src.shape[0], dst, src)
    else:
        dst[...] = src


@light_jit
def _add(values, amount):  # pragma: no cover - compiled
    rows = values.shape[0]
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        for i in range(a, b):
            values[i] += amount


def add(values: np.ndarray, amount: float) -> None:
    """``values += amount`` in place (1-D), bit for bit numpy's."""
    light(_add, values.shape[0], values, amount)
