"""Helpers shared by the benchmarks: timing with repeats, machine facts, markdown tables.

Nothing here knows about parscale's physics. The benchmarks are modules of the ``bench``
package, run from the repository root as ``python -m bench.<name>`` (``bench.run_all``
runs them all), so that they import this module and ``tests.support`` normally. Each calls
:func:`limit_threads` once at the start of its run. Importing this module keeps freed
memory in the process, as the ``parscale`` command does (:mod:`parscale.server.allocator`;
``PARSCALE_RETAIN_MEMORY=0`` measures glibc's defaults), and :func:`machine_info` reports
which.
"""

from __future__ import annotations

import datetime as _dt
import importlib.metadata
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from parscale.server.allocator import retain_freed_memory
from threadpoolctl import threadpool_info, threadpool_limits

#: The repository root: the working directory of the benchmarks' child processes.
ROOT = Path(__file__).resolve().parent.parent
#: Environment variable with the BLAS / OpenMP thread count of a run (as ``parscale serve``
#: reads it; servers started by a benchmark inherit it). Unset: one thread.
BLAS_THREADS = "PARSCALE_BLAS_THREADS"
#: What this process's allocator does with freed memory (set once, here).
ALLOCATOR = (
    "freed memory kept for reuse (parscale.server.allocator)"
    if retain_freed_memory()
    else "C library defaults"
)


def limit_threads() -> dict[str, int]:
    """Limit the BLAS / OpenMP thread pools to ``$PARSCALE_BLAS_THREADS`` (default 1).

    One thread unless the caller says otherwise: the cost per core is the number that
    matters, and a threaded BLAS on a shared 2-core machine measures the neighbours' load.
    Called once at the start of a run (threadpoolctl changes the loaded libraries' pools, so
    it need not come before numpy's import); returns :func:`thread_counts`.
    """
    threadpool_limits(int(os.environ.get(BLAS_THREADS, "1")))
    return thread_counts()


def thread_counts() -> dict[str, int]:
    """Threads of each loaded BLAS / OpenMP library, by its threadpoolctl API name."""
    return {
        f"{lib['internal_api']} ({Path(lib['filepath']).name})": lib["num_threads"]
        for lib in threadpool_info()
    }


def module_command(module: str, *args: str) -> list[str]:
    """``python -m module args...``; run it with ``cwd=ROOT``."""
    return [sys.executable, "-m", module, *args]


#: How a verdict compares its value with its limit.
_SENSES = {"<": float.__lt__, "<=": float.__le__, ">": float.__gt__, ">=": float.__ge__}


def make_verdict(
    target: str, value: float, limit: float, sense: str = "<=", **extra: object
) -> dict[str, object]:
    """One machine-readable verdict: ``{"target", "value", "limit", "sense", "pass", ...}``.

    ``pass`` is ``value <sense> limit``; a value that is not finite (not measured) fails.
    ``extra`` adds context (units, N, how a baseline was obtained). :func:`write_results`
    puts the list into ``results.json``, which ``bench.run_all`` collects.
    """
    value, limit = float(value), float(limit)
    ok = value == value and abs(value) != float("inf") and _SENSES[sense](value, limit)
    return {
        "target": target,
        "value": value,
        "limit": limit,
        "sense": sense,
        "pass": bool(ok),
        **extra,
    }


def write_results(
    path: Path,
    results: dict,
    verdicts: list[dict[str, object]],
    default: Callable[[object], object] | None = None,
) -> None:
    """Write ``results`` with its ``verdicts`` (a list of :func:`make_verdict`) as JSON."""
    results["verdicts"] = verdicts
    path.write_text(json.dumps(results, indent=1, default=default), encoding="utf-8")


def verdict_line(v: dict[str, object]) -> str:
    """A verdict as one markdown line: '**PASS** target: value <= limit'."""
    return (
        f"**{'PASS' if v['pass'] else 'FAIL'}** {v['target']}: {v['value']:.4g} "
        f"{v['sense']} {v['limit']:.4g}" + (f" {v['unit']}" if v.get("unit") else "")
    )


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
    return {
        "min": min(values),
        "median": statistics.median(values),
        "max": max(values),
        "n": len(values),
    }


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
        rev = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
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
        "usable_cores": len(os.sched_getaffinity(0))
        if hasattr(os, "sched_getaffinity")
        else os.cpu_count(),
        "platform": platform.platform(),
        "python": sys.version.split()[0],
        "versions": {name: package_version(name) for name in packages},
        "threads": thread_counts(),
        "allocator": ALLOCATOR,
        "load_average": load_average(),
    }
    if repo is not None:
        info["git"] = git_revision(repo)
    return info


def markdown_table(
    headers: Sequence[str], rows: Iterable[Sequence[object]], align: str | None = None
) -> str:
    """A GitHub markdown table; ``align`` has one of 'l', 'r', 'c' per column (default 'r')."""
    align = align or "l" + "r" * (len(headers) - 1)
    marks = {"l": ":---", "r": "---:", "c": ":---:"}
    lines = [
        "| " + " | ".join(map(str, headers)) + " |",
        "| " + " | ".join(marks[a] for a in align) + " |",
    ]
    lines += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
    return "\n".join(lines)
