"""``results.npz``: the whole record in memory, written once at the end (small runs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from parscale.server.output import OutputLayout


class NpzWriter:
    """Collect every output time in memory; :meth:`close` writes ``results.npz``.

    The arrays are those of ``docs/getting-started.md``: ``times``, ``ids``, ``xi``,
    each per-particle value as (n_t, n_p, ...), the profiles ``T`` (and ``c``) as
    (n_tp, n_pp, M, ...); with a profile subset or interval, ``profile_ids`` and
    ``profile_times`` say which.
    """

    def __init__(self, path: Path, layout: OutputLayout) -> None:
        self.path = path
        self.layout = layout
        n_t, n_p = layout.times.size, layout.ids.size
        n_tp, n_pp = layout.profile_outputs.size, layout.profile_rows.size
        self._values = {k: np.empty((n_t, n_p, *s)) for k, s in layout.values.items()}
        self._profiles = {k: np.empty((n_tp, n_pp, *s)) for k, s in layout.profiles.items()}
        self._k = 0

    def write(
        self, j: int, values: dict[str, np.ndarray], profiles: dict[str, np.ndarray] | None
    ) -> None:
        """Keep output ``j``."""
        for k, v in values.items():
            self._values[k][j] = v
        if profiles is not None:
            for k, v in profiles.items():
                self._profiles[k][self._k] = v
            self._k += 1

    def close(self) -> dict[str, np.ndarray]:
        """Write ``results.npz``; return everything in it."""
        lay = self.layout
        results = {
            "times": lay.times,
            "ids": lay.ids,
            "xi": lay.xi,
            **self._profiles,
            **self._values,
        }
        whole = lay.profile_rows.size == lay.ids.size and lay.profile_outputs.size == lay.times.size
        if not whole:
            results["profile_ids"] = lay.ids[lay.profile_rows]
            results["profile_times"] = lay.times[lay.profile_outputs]
        if lay.species is not None:
            results["species"] = lay.species
        np.savez(self.path, **results)
        return results
