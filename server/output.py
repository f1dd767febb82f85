"""What a stand-alone run writes, and the writer that writes it.

A run's output has two parts: per-particle values (``T_mean``, ``T_surface``, ...) for
every particle at every output time, and radial profiles (``T``, ``c``) for a chosen
subset of particles at every ``profile_every``-th output time. :class:`OutputLayout`
describes both; a writer (``output_npz``: all in memory, one ``results.npz`` at the
end; ``output_hdf5``: streamed to ``results.h5`` as the run goes, memory bounded)
receives one output time at a time. Writers know nothing of the numerics.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from parscale.protocol.fields import OUTPUT_FIELDS
from parscale.server.config import config_error

#: result name -> output field it comes from (profiles are stored under short names).
SOURCE = {"T": "T_profile", "c": "c_profile"}
#: results the runner derives from output fields (not on the wire) -> unit:
#: ``evaporated`` (n_t, n_p, L), 1 - mean amount / initial amount of each liquid species
#: (``PorousParticle.depleted``), computed from ``c_mean``.
DERIVED = {"evaporated": "1"}
#: the formats of ``[output] format`` / ``--format``.
FORMATS = ("auto", "npz", "hdf5")
#: ``auto`` picks ``hdf5`` once an in-memory record would exceed this, bytes.
AUTO_NPZ_LIMIT = 256 * 2**20
INSTALL_IO = "pip install 'parscale[io]'"


def unit(name: str) -> str:
    """SI unit of a result array (from the protocol's output table)."""
    if name in ("times",):
        return "s"
    if name in ("xi", "ids", "profile_ids", "profile_times", "species"):
        return "1"
    if name in DERIVED:
        return DERIVED[name]
    return OUTPUT_FIELDS[SOURCE.get(name, name)].unit


@dataclass(frozen=True)
class OutputLayout:
    """Shapes of everything a run writes.

    Attributes
    ----------
    times : ndarray, shape (n_t,)
        Output times, s.
    ids : ndarray, shape (n_p,)
        Particle ids.
    xi : ndarray, shape (M,)
        Node positions r/R.
    values : dict of str to tuple
        Per-particle result name -> trailing shape (each written as (n_t, n_p, *shape)).
    profiles : dict of str to tuple
        Profile name (``T``, ``c``) -> trailing shape ((n_tp, n_pp, *shape)).
    profile_rows : ndarray, shape (n_pp,)
        Rows of ``ids`` whose profiles are written.
    profile_outputs : ndarray, shape (n_tp,)
        Indices into ``times`` at which profiles are written.
    species : ndarray or None
        Species names, for scenes with species.

    """

    times: np.ndarray
    ids: np.ndarray
    xi: np.ndarray
    values: dict[str, tuple[int, ...]]
    profiles: dict[str, tuple[int, ...]]
    profile_rows: np.ndarray
    profile_outputs: np.ndarray
    species: np.ndarray | None = None

    def nbytes(self) -> int:
        """Bytes of the whole record held in memory (float64)."""
        n_t, n_p = self.times.size, self.ids.size
        n_tp, n_pp = self.profile_outputs.size, self.profile_rows.size
        per_value = sum(int(np.prod(s)) for s in self.values.values()) * n_t * n_p
        per_profile = sum(int(np.prod(s)) for s in self.profiles.values()) * n_tp * n_pp
        return 8 * (per_value + per_profile)


class Writer(Protocol):
    """A run's output sink: one call per output time, then :meth:`close`."""

    path: Path

    def write(
        self, j: int, values: dict[str, np.ndarray], profiles: dict[str, np.ndarray] | None
    ) -> None:
        """Output ``j``: per-particle ``values`` and, at profile outputs, ``profiles``."""

    def close(self) -> dict[str, np.ndarray]:
        """Finish the file; return a preview (all of it for npz, up to 6 particles for hdf5)."""


def choose_format(fmt: str, layout: OutputLayout) -> str:
    """``auto`` -> ``npz`` for runs whose record fits in 256 MiB, else ``hdf5``."""
    if fmt != "auto":
        return fmt
    return "npz" if layout.nbytes() <= AUTO_NPZ_LIMIT else "hdf5"


def open_writer(fmt: str, out_dir: Path, layout: OutputLayout) -> Writer:
    """The writer of ``fmt`` (``npz`` or ``hdf5``) into ``out_dir``."""
    if fmt == "npz":
        from parscale.server.output_npz import NpzWriter

        return NpzWriter(out_dir / "results.npz", layout)
    try:
        from parscale.server.output_hdf5 import Hdf5Writer
    except ImportError:
        raise config_error(
            "output.format",
            f'HDF5 output needs h5py: {INSTALL_IO} (or format "npz" if '
            f"the run's record, {layout.nbytes() / 2**20:.0f} MiB, fits in memory)",
        ) from None
    return Hdf5Writer(out_dir / "results.h5", layout)
