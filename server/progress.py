"""A small progress bar for long runs (stderr; plain lines when not a terminal)."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """Report progress of ``total`` units of work.

    Parameters
    ----------
    total : int
        Units of work (e.g. coupling steps).
    label : str
        Prefix of every line.
    stream : file, optional
        Where to write (default ``sys.stderr``); ``None`` disables output.
    interval : float
        Minimum seconds between updates on a terminal.

    """

    def __init__(
        self,
        total: int,
        label: str = "",
        stream: TextIO | None = sys.stderr,
        interval: float = 0.25,
    ) -> None:
        self.total = max(int(total), 1)
        self.label = label
        self.stream = stream
        self.interval = interval
        self.start = time.perf_counter()
        self._last = -1.0
        self._last_decile = -1
        self._tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, done: int, extra: str = "") -> None:
        """Record that ``done`` units are finished."""
        if self.stream is None:
            return
        now = time.perf_counter()
        frac = min(done / self.total, 1.0)
        if self._tty:
            if now - self._last < self.interval and done < self.total:
                return
            self._last = now
            end = "\n" if done >= self.total else ""
            self.stream.write("\r" + self._line(frac, now, extra) + end)
        else:
            decile = int(frac * 10)
            if decile == self._last_decile:
                return
            self._last_decile = decile
            self.stream.write(self._line(frac, now, extra) + "\n")
        self.stream.flush()

    def _line(self, frac: float, now: float, extra: str) -> str:
        elapsed = now - self.start
        eta = elapsed * (1 - frac) / frac if frac > 0 else float("nan")
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        return (
            f"{self.label} [{bar}] {100 * frac:5.1f}%  {elapsed:6.1f} s elapsed, "
            f"ETA {eta:6.1f} s {extra}"
        )
