"""Helpers shared by the benchmarks: timing with repeats, machine facts, markdown tables.

Nothing here knows about parscale's physics; a benchmark script imports it as a sibling
module (``bench/`` is put on ``sys.path`` by running the script from there). Importing it
keeps freed memory in the process, as the ``parscale`` command does
(:mod:`parscale.server.allocator`; ``PARSCALE_RETAIN_MEMORY=0`` measures glibc's
defaults), and :func:`machine_info` reports which.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from parscale.server.allocator import retain_freed_memory

#: Environment variables that set the thread count of the BLAS / OpenMP libraries.
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
#: What this process's allocator does with freed memory (set once, here).
ALLOCATOR = ("freed memory kept for reuse (parscale.server.allocator)" if retain_freed_memory()
             else "C library defaults")


class Clock:
    """Seconds since the benchmark started, for progress lines."""

    def __init__(self) -> None:
        self.start = time.perf_counter()

    def __call__(self) -> float:
        return time.perf_counter() - self.start

    def log(self, message: str) -> None:
        """Print one progress line, prefixed with the elapsed time, and flush."""
        print(f"[{self():7.1f} s] {message}", flush=True)


def time_repeats(run: Callable[[], object], repeats: int) -> tuple[list[float], list[float]]:
    """Wall and CPU time in s of each of ``repeats`` calls of ``run``.

    CPU time is the process's (all threads); on a machine shared with other jobs it is
    the steadier of the two, while wall time is what a caller waits for.
    """
    wall, cpu = [], []
    for _ in range(int(repeats)):
        start, start_cpu = time.perf_counter(), time.process_time()
        run()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return wall, cpu


def summary(samples: Sequence[float], scale: float = 1.0) -> dict[str, float]:
    """Min, median and max of ``samples`` times ``scale`` (e.g. 1 / work units)."""
    values = [s * scale for s in samples]
    return {"min": min(values), "median": statistics.median(values), "max": max(values),
            "n": len(values)}


def format_time(seconds: float) -> str:
    """A duration with a unit that keeps 3 significant digits: '83.4 ns', '1.52 us'."""
    if seconds != seconds:  # NaN
        return "-"
    for unit, factor in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6), ("ns", 1e-9)):
        if abs(seconds) >= factor or unit == "ns":
            value = seconds / factor
            return f"{value:.3g} {unit}" if value < 100 else f"{value:.0f} {unit}"
    raise AssertionError("unreachable")


def cpu_model() -> str:
    """CPU model name from /proc/cpuinfo (platform's guess elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def package_version(name: str) -> str:
    """Installed version of distribution ``name``, or 'not installed'."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def git_revision(repo: Path) -> str:
    """Commit of ``repo`` ('+dirty' if the work tree has changes), or 'unknown'."""
    try:
        rev = subprocess.run(["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(repo), "status", "--porcelain",
                                "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def load_average() -> tuple[float, float, float] | None:
    """1, 5 and 15 minute load averages, or None where the OS does not tell."""
    try:
        return os.getloadavg()
    except OSError:
        return None


def machine_info(packages: Iterable[str] = (), repo: Path | None = None) -> dict[str, object]:
    """Facts about the machine and software a benchmark ran on."""
    info: dict[str, object] = {
        "date": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
        "cpu": cpu_model(),
        "logical_cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "versions": {name: package_version(name) for name in packages},
        "threads": {name: os.environ.get(name, "(unset)") for name in THREAD_VARIABLES},
        "allocator": ALLOCATOR,
        "load_average": load_average(),
    }
    if repo is not None:
        info["git"] = git_revision(repo)
    return info


def markdown_table(headers: Sequence[str], rows: Iterable[Sequence[object]],
                   align: str | None = None) -> str:
    """A GitHub markdown table; ``align`` has one of 'l', 'r', 'c' per column (default 'r')."""
    align = align or "l" + "r" * (len(headers) - 1)
    marks = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = ["| " + " | ".join(map(str, headers)) + " |",
             "| " + " | ".join(marks[a] for a in align) + " |"]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
    return "\n".join(lines)
