"""``results.h5``: a run streamed to HDF5 (h5py) as it goes, in bounded memory.

Layout (every dataset has a ``unit`` attribute)::

    /times (n_t,) s          /ids (n_p,)          /xi (M,) r/R
    /T_mean, /T_surface, /T_centre, /Q_surface (n_t, n_p) [, /conversion (n_t, n_p, S),
        /N_surface (n_t, n_p, G), /Q_reaction (n_t, n_p), /c_mean, /c_surface (n_t, n_p, K),
        /evaporated (n_t, n_p, L)]
    /profiles/T (n_tp, n_pp, M) K [, /profiles/c (n_tp, n_pp, M, K) kmol/m^3]
    /profiles/ids (n_pp,)    /profiles/times (n_tp,) s
    /species (K,)            root attribute ``complete``: 1 once the run has finished

One output time is one chunk row (gzip level 4 with the byte shuffle), written and
flushed when it is computed: memory does not grow with the number of outputs, and a
run stopped early leaves a readable file holding what it wrote (``complete`` = 0).
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
from parscale.server.output import OutputLayout, unit

#: largest chunk along the particle axis (elements; float64: 512 kB per chunk row)
CHUNK_PARTICLES = 65536
COMPRESSION = {"compression": "gzip", "compression_opts": 4, "shuffle": True}
PREVIEW = 6


class Hdf5Writer:
    """Stream one output time at a time into ``path`` (see the module docstring)."""

    def __init__(self, path: Path, layout: OutputLayout) -> None:
        self.path = path
        self.layout = layout
        self.file = h5py.File(path, "w", libver=("v110", "latest"))
        f = self.file
        f.attrs["complete"] = 0
        f.attrs["layout"] = "parscale results 1"
        for name, data in (("times", layout.times), ("ids", layout.ids), ("xi", layout.xi)):
            f.create_dataset(name, data=data).attrs["unit"] = unit(name)
        if layout.species is not None:
            f.create_dataset("species", data=np.array(layout.species, dtype="S"))
        n_t, n_p = layout.times.size, layout.ids.size
        self._values = {k: self._dataset(f, k, (n_t, n_p, *s)) for k, s in layout.values.items()}
        g = f.create_group("profiles")
        g.create_dataset("ids", data=layout.ids[layout.profile_rows])
        g.create_dataset("times", data=layout.times[layout.profile_outputs]).attrs["unit"] = "s"
        n_tp, n_pp = layout.profile_outputs.size, layout.profile_rows.size
        self._profiles = {
            k: self._dataset(g, k, (n_tp, n_pp, *s), unit(k)) for k, s in layout.profiles.items()
        }
        self._k = 0
        self._preview = {k: [] for k in layout.values}
        self._preview_profiles = {k: [] for k in layout.profiles}

    @staticmethod
    def _dataset(group, name: str, shape: tuple[int, ...], unit_: str | None = None):
        chunk = (1, max(1, min(shape[1], CHUNK_PARTICLES)), *shape[2:])
        chunked = all(shape[1:])  # (none for no particles or no columns: no solids, say)
        ds = group.create_dataset(
            name,
            shape=shape,
            dtype="f8",
            chunks=chunk if chunked else None,
            **(COMPRESSION if chunked else {}),
        )
        ds.attrs["unit"] = unit_ or unit(name)
        return ds

    def write(
        self, j: int, values: dict[str, np.ndarray], profiles: dict[str, np.ndarray] | None
    ) -> None:
        """Write output ``j`` to the file now (and keep a few particles for the preview)."""
        for k, v in values.items():
            self._values[k][j] = v
            self._preview[k].append(np.array(v[:PREVIEW]))
        if profiles is not None:
            for k, v in profiles.items():
                self._profiles[k][self._k] = v
                self._preview_profiles[k].append(np.array(v[:PREVIEW]))
            self._k += 1
        self.file.flush()

    def close(self) -> dict[str, np.ndarray]:
        """Mark the file complete and close it; return the first 6 particles' results."""
        self.file.attrs["complete"] = 1
        self.file.close()
        lay = self.layout
        rows = lay.profile_rows[:PREVIEW]
        preview = {
            "times": lay.times,
            "ids": lay.ids[:PREVIEW],
            "xi": lay.xi,
            "profile_ids": lay.ids[rows],
            "profile_times": lay.times[lay.profile_outputs],
            **{k: np.array(v) for k, v in self._preview.items()},
            **{k: np.array(v) for k, v in self._preview_profiles.items()},
        }
        if lay.species is not None:
            preview["species"] = lay.species
        return preview
