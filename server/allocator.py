"""Keep freed memory in the process for the next coupling step (glibc's malloc).

A step allocates its temporaries afresh: numpy arrays of N x M values, megabytes each at
N = 1e4. With glibc's defaults, blocks above 128 kB (the threshold then adapts upwards,
and the heap's free top goes back to the kernel beyond twice that) are mapped for each
allocation and unmapped when freed, so the next step faults every page in again and the
kernel zeroes it. Keeping freed memory removes those faults; the gain is largest in a
fresh process and where a step's sizes keep glibc's adaptive threshold faulting
(``bench/bench_stiff.py`` and ``bench/bench_heat.py`` measure it against glibc's defaults
in a child process, same run). The heap stays at its peak size, which the next step
reuses.

:func:`retain_freed_memory` is process-wide: the ``parscale`` command calls it before it
runs anything (``PARSCALE_RETAIN_MEMORY=0`` keeps glibc's defaults), the benchmarks
too; a program that embeds :class:`~parscale.server.system.ParticleSystem` can call it
once at its start.
"""

from __future__ import annotations

import ctypes
import os

#: ``mallopt`` parameters (glibc's malloc.h).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
#: Blocks up to this size come from the heap: glibc's largest mmap threshold (64-bit).
MMAP_THRESHOLD = 32 * 2**20
#: Free memory at the heap's top kept before any goes back to the kernel.
TRIM_THRESHOLD = 2**30
#: The environment variable that, set to ``0``, leaves glibc's defaults.
ENVIRONMENT = "PARSCALE_RETAIN_MEMORY"


def retain_freed_memory() -> bool:
    """Serve blocks up to 32 MiB from the heap and keep up to 1 GiB of freed heap.

    Returns whether the setting took effect (False without glibc, e.g. on macOS or
    musl, or when ``PARSCALE_RETAIN_MEMORY=0``). Calling it again changes nothing.
    """
    if os.environ.get(ENVIRONMENT, "1").strip() == "0":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the process's own C library
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(
        mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)
    )
