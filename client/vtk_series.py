"""ParaView output of the DEM drivers: particle fields as a VTK time series.

Every frame is one VTK XML unstructured grid of vertex cells (``NAME_00042.vtu``,
written by meshio: base64 binary, zlib-compressed), and ``NAME.pvd`` indexes the
frames with their times; ParaView opens the ``.pvd`` as one time series. The index
is rewritten after every frame (to a temporary file, then renamed), so a run that
stops early leaves a series ParaView reads. Needs ``pip install 'parscale[io]'``.
"""

from __future__ import annotations

import os
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

INSTALL_IO = "pip install 'parscale[io]'"


def meshio_available() -> bool:
    """Whether meshio can be imported (the ``io`` extra)."""
    try:
        import meshio  # noqa: F401
    except ImportError:
        return False
    return True


class VtkSeries:
    """Write particle frames and their ``.pvd`` index into ``directory``.

    Parameters
    ----------
    directory : Path
        Where the frames and the index go (created).
    name : str
        Base name: ``NAME.pvd`` and ``NAME_%05d.vtu``.

    Raises
    ------
    ImportError
        Without meshio, with the install line in the message.

    """

    def __init__(self, directory: Path, name: str = "particles") -> None:
        try:
            import meshio
        except ImportError:
            raise ImportError(f"ParaView output needs meshio: {INSTALL_IO}") from None
        self._meshio = meshio
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.frames: list[tuple[float, str]] = []

    @property
    def index(self) -> Path:
        """The ``.pvd`` file ParaView opens."""
        return self.directory / f"{self.name}.pvd"

    def write(self, time: float, positions: np.ndarray, fields: dict[str, np.ndarray]) -> Path:
        """Write one frame.

        Parameters
        ----------
        time : float
            Simulation time of the frame, s.
        positions : ndarray, shape (n, 3)
            Particle centres, m.
        fields : dict of str to ndarray
            Point data, each shape (n,) or (n, k): e.g. ``id``, ``radius`` (m),
            ``T_surface``, ``T_mean``, ``T_centre`` (K), ``conversion_C`` (-), ``c_O2``
            (kmol/m^3): a 3-column field shows in ParaView as a vector.

        Returns
        -------
        Path
            The frame written.

        """
        x = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
        n = x.shape[0]
        data = {}
        for key, value in fields.items():
            a = np.asarray(value)
            if a.shape[:1] != (n,):
                raise ValueError(
                    f"field {key!r}: expected {n} rows (one per particle), got shape {a.shape}"
                )
            data[key] = np.ascontiguousarray(
                a, dtype=np.int64 if a.dtype.kind in "iu" else np.float64
            )
        frame = f"{self.name}_{len(self.frames):05d}.vtu"
        self._meshio.write_points_cells(
            self.directory / frame,
            x,
            [("vertex", np.arange(n).reshape(-1, 1))],
            point_data=data,
            binary=True,
        )
        self.frames.append((float(time), frame))
        self._write_index()
        return self.directory / frame

    def _write_index(self) -> None:
        rows = "\n".join(
            f'    <DataSet timestep="{t!r}" part="0" file={quoteattr(f)}/>' for t, f in self.frames
        )
        text = (
            '<?xml version="1.0"?>\n<VTKFile type="Collection" version="0.1">\n'
            f"  <Collection>\n{rows}\n  </Collection>\n</VTKFile>\n"
        )
        tmp = self.index.with_suffix(".pvd.tmp")
        tmp.write_text(text)
        os.replace(tmp, self.index)
