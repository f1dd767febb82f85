"""LIGGGHTS 3.8 through ctypes: one instance, its per-atom arrays, what coupling refuses.

:class:`Liggghts` wraps one LIGGGHTS instance of ``libliggghts.so.3`` (the Debian package
``libliggghts3``): run an input file or a command, and see per-atom arrays as numpy views
on LIGGGHTS' own memory (no copies, no Python loop over atoms). The coupling itself runs
inside LIGGGHTS' time loop, from the ``fix parscale`` line of the user's input script
(:mod:`parscale.client.liggghts_fix`, :mod:`parscale.client.liggghts_native`).

LIGGGHTS calls ``exit(1)`` on the whole process on any ``ERROR`` (no exception reaches
Python), so run this in a process of its own and let the parent read the screen file
(:func:`last_error`); ``parscale liggghts`` does exactly that
(:mod:`parscale.client.liggghts_cli`).

Facts this module relies on (checked on LIGGGHTS-PUBLIC 3.8.0, Debian 12):

* ``lammps_extract_fix(lmp, FIX_ID, 1, 1, 0, 0)`` is the per-atom ``double*`` of a fix
  ``property/atom`` (the *fix ID*, not the property name); ``NULL`` when no such per-atom
  fix exists. Pointers move when atoms are inserted or lost, so every view is re-made at
  every use.
* ``-screen none`` segfaults once ``fix insert/pack`` sets up: the screen goes to a file.
* ``lammps_open_no_mpi`` initialises MPI itself and uses ``MPI_COMM_WORLD``: under
  ``mpirun`` the ranks form one LIGGGHTS, each owning the atoms of its sub-domain.
"""

from __future__ import annotations

import ctypes
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: The shared library of the Debian package ``libliggghts3``.
LIBRARY = "libliggghts.so.3"

#: LIGGGHTS' per-atom heat source (W, + into the particle), made by ``fix heat/gran``;
#: passed to the server as ``Q_imposed``.
HEAT_SOURCE = "heatSource"
#: Heat terms LIGGGHTS adds into ``heatFlux`` that the driver cannot pass on as what they
#: are, by per-atom fix ID (= property name): their presence is refused.
REFUSED_PER_ATOM = {
    "convectiveHeatFlux": "CFDEM's convective heat from the fluid (fix couple/cfd/convection)",
    "radiativeHeatFlux": "CFDEM's radiative heat (fix couple/cfd/radiation)",
}
#: Fix styles whose heat LIGGGHTS adds into ``heatFlux`` (or into its own temperature
#: update), refused when the input defines them.
REFUSED_STYLES = {
    "couple/cfd/convection": "CFDEM's convective heat from the fluid",
    "couple/cfd/convectiveImpl": "CFDEM's implicit convective heat from the fluid",
    "couple/cfd/speciesConvection": "CFDEM's convective species/heat transfer",
    "couple/cfd/radiation": "CFDEM's radiative heat",
}
#: What to do instead, per refused term.
_INSTEAD = {
    "convect": "let the server compute the fluid heat from its own surface temperature: "
    "put each atom's fluid temperature and heat-transfer coefficient into the per-atom fixes "
    "heatFluid and heatTransCoeff ('fix heatFluid all property/atom heatFluid scalar yes no "
    "no T', same for heatTransCoeff), which the driver passes on as T_fluid and h_fluid",
    "radiat": "use the server scene's emissivity and the T_radiation boundary field instead",
}
#: Relative difference of density / heat capacity above which LIGGGHTS and the server
#: scene count as different materials.
MATERIAL_RTOL = 1e-6

_c_double_p = ctypes.POINTER(ctypes.c_double)
_c_int_p = ctypes.POINTER(ctypes.c_int)
_c_int64_p = ctypes.POINTER(ctypes.c_int64)
_libraries: dict[str, ctypes.CDLL] = {}


class LiggghtsError(RuntimeError):
    """LIGGGHTS cannot be used as asked (library missing, input lacks a needed fix, ...).

    Errors *inside* LIGGGHTS never arrive here: LIGGGHTS ends the process with exit code 1
    and writes ``ERROR: ...`` to its screen file (see :func:`last_error`).
    """


def load_library(name: str = LIBRARY) -> ctypes.CDLL:
    """Load the LIGGGHTS shared library once per process and declare its C API.

    Parameters
    ----------
    name : str
        Library file name or path (default ``libliggghts.so.3``).

    Returns
    -------
    ctypes.CDLL
        The library, loaded with ``RTLD_GLOBAL`` (its MPI stub needs it).

    Raises
    ------
    LiggghtsError
        If the library cannot be loaded.

    """
    if name in _libraries:
        return _libraries[name]
    try:
        lib = ctypes.CDLL(name, mode=ctypes.RTLD_GLOBAL)
    except OSError as exc:
        raise LiggghtsError(
            f"cannot load {name}: {exc} (Debian: apt-get install "
            "--no-install-recommends liggghts libliggghts3)"
        ) from None
    vp, cp = ctypes.c_void_p, ctypes.c_char_p
    lib.lammps_open_no_mpi.argtypes = [ctypes.c_int, ctypes.POINTER(cp), ctypes.POINTER(vp)]
    lib.lammps_open_no_mpi.restype = None
    lib.lammps_close.argtypes = [vp]
    lib.lammps_close.restype = None
    lib.lammps_file.argtypes = [vp, cp]
    lib.lammps_file.restype = None
    lib.lammps_command.argtypes = [vp, cp]
    lib.lammps_command.restype = cp
    for fn in (lib.lammps_extract_global, lib.lammps_extract_atom):
        fn.argtypes = [vp, cp]
        fn.restype = vp
    lib.lammps_extract_fix.argtypes = [
        vp,
        cp,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_int,
        ctypes.c_int,
    ]
    lib.lammps_extract_fix.restype = vp
    lib.lammps_free.argtypes = [vp]
    lib.lammps_free.restype = None
    _libraries[name] = lib
    return lib


def library_available(name: str = LIBRARY) -> tuple[bool, str]:
    """Whether the LIGGGHTS library can be loaded here, and if not, why.

    Parameters
    ----------
    name : str
        Library file name or path.

    Returns
    -------
    ok : bool
        True when :func:`load_library` succeeds.
    reason : str
        Empty, or the loader's message.

    """
    try:
        load_library(name)
    except LiggghtsError as exc:
        return False, str(exc)
    return True, ""


def last_error(screen: str | Path, context: int = 4) -> str | None:
    """The last ``ERROR`` message LIGGGHTS wrote to its screen file, or None.

    Parameters
    ----------
    screen : str or Path
        The screen file (``-screen FILE``).
    context : int
        Non-empty lines after the ``ERROR`` line kept with it (some messages continue).

    Returns
    -------
    str or None
        The message (``"ERROR: Lost atoms: original 300 current 290 (...)"``), or None when
        the file is missing or holds no error.

    """
    try:
        lines = Path(screen).read_text(errors="replace").splitlines()
    except OSError:
        return None
    starts = [i for i, line in enumerate(lines) if line.lstrip().startswith("ERROR")]
    if not starts:
        return None
    tail = [line.rstrip() for line in lines[starts[-1] : starts[-1] + 1 + context]]
    keep = [tail[0]]
    for line in tail[1:]:
        if not line.strip():
            break
        keep.append(line)
    return "\n".join(keep)


class Liggghts:
    """One LIGGGHTS instance in this process (LIGGGHTS allows one per process).

    Parameters
    ----------
    screen : str or Path
        Screen output file (never ``none``: that segfaults once insertion sets up).
    log : str or Path, optional
        Log file; ``None`` for no log.
    args : sequence of str
        Further command-line arguments, e.g. ``["-var", "k", "100"]``.
    library : str
        Shared library to load.

    Notes
    -----
    Views returned by :meth:`ids`, :meth:`atom_vector` and :meth:`fix_vector` alias
    LIGGGHTS' memory and are valid only until the next ``run`` (atoms inserted or lost
    move the arrays); they have length ``nlocal`` (the owned atoms; ghosts follow them in
    memory and are not shown).

    """

    def __init__(
        self,
        screen: str | Path,
        log: str | Path | None = None,
        args: Sequence[str] = (),
        library: str = LIBRARY,
    ) -> None:
        self.lib = load_library(library)
        self.screen = Path(screen)
        self.log = None if log is None else Path(log)
        argv = [
            "liggghts",
            "-screen",
            str(screen),
            "-log",
            "none" if log is None else str(log),
            *args,
        ]
        c_argv = (ctypes.c_char_p * len(argv))(*(a.encode() for a in argv))
        self._handle = ctypes.c_void_p()
        self.lib.lammps_open_no_mpi(len(argv), c_argv, ctypes.byref(self._handle))
        if not self._handle.value:
            raise LiggghtsError("lammps_open_no_mpi returned no instance")

    # -- running -----------------------------------------------------------------
    def file(self, path: str | Path) -> None:
        """Run an input file (an ``ERROR`` in it ends the process)."""
        self.lib.lammps_file(self._handle, str(path).encode())

    def command(self, line: str) -> None:
        """Run one input command (an ``ERROR`` ends the process)."""
        self.lib.lammps_command(self._handle, line.encode())

    def commands(self, lines: Iterable[str]) -> None:
        """Run several input commands in order."""
        for line in lines:
            self.command(line)

    def close(self) -> None:
        """Destroy the instance (flushes and closes screen and log)."""
        if self._handle.value:
            self.lib.lammps_close(self._handle)
            self._handle = ctypes.c_void_p()

    def types(self) -> np.ndarray:
        """Atom types of the owned atoms (int32 view)."""
        ptr = self.lib.lammps_extract_atom(self._handle, b"type")
        return self._view(ptr, ctypes.c_int, "atom type")

    # -- globals -----------------------------------------------------------------
    def _global(self, name: str, ctype: Any) -> Any:
        ptr = self.lib.lammps_extract_global(self._handle, name.encode())
        if not ptr:
            raise LiggghtsError(f"lammps_extract_global({name!r}) returned NULL")
        return ctypes.cast(ptr, ctypes.POINTER(ctype))[0]

    @property
    def nlocal(self) -> int:
        """Number of atoms this process owns."""
        return int(self._global("nlocal", ctypes.c_int))

    @property
    def ntimestep(self) -> int:
        """Current time step number."""
        return int(self._global("ntimestep", ctypes.c_int64))

    @property
    def dt(self) -> float:
        """DEM time step in s."""
        return float(self._global("dt", ctypes.c_double))

    # -- per-atom views ----------------------------------------------------------
    def _view(self, ptr: int | None, ctype: Any, what: str, width: int = 0) -> np.ndarray:
        n = self.nlocal
        shape = (n, width) if width else (n,)
        if n == 0:
            return np.empty(shape, np.int32 if ctype is ctypes.c_int else np.float64)
        if not ptr:
            raise LiggghtsError(f"{what} is not available (NULL pointer)")
        return np.ctypeslib.as_array(ctypes.cast(ptr, ctypes.POINTER(ctype)), shape)

    def ids(self) -> np.ndarray:
        """Atom ids of the owned atoms (int32 view)."""
        ptr = self.lib.lammps_extract_atom(self._handle, b"id")
        return self._view(ptr, ctypes.c_int, "atom id")

    def atom_vector(self, name: str) -> np.ndarray:
        """A per-atom double vector of the atom style (``radius``, ``rmass``) as a view."""
        ptr = self.lib.lammps_extract_atom(self._handle, name.encode())
        return self._view(ptr, ctypes.c_double, f"atom vector {name!r}")

    def positions(self) -> np.ndarray:
        """Positions of the owned atoms, shape (nlocal, 3), as a view (m)."""
        ptr = self.lib.lammps_extract_atom(self._handle, b"x")
        if not ptr or self.nlocal == 0:
            return self._view(None, ctypes.c_double, "x", 3)
        rows = ctypes.cast(ptr, ctypes.POINTER(_c_double_p))  # double**; rows contiguous
        return self._view(ctypes.cast(rows[0], ctypes.c_void_p).value, ctypes.c_double, "x", 3)

    def _fix_ptr(self, fix_id: str) -> int | None:
        return self.lib.lammps_extract_fix(self._handle, fix_id.encode(), 1, 1, 0, 0)

    def has_fix(self, fix_id: str) -> bool:
        """Whether a per-atom vector fix with this ID exists (only meaningful with atoms)."""
        return bool(self._fix_ptr(fix_id))

    def fix_vector(self, fix_id: str) -> np.ndarray:
        """The per-atom vector of fix ``fix_id`` (``property/atom``, ``ave/atom``) as a view.

        Parameters
        ----------
        fix_id : str
            The fix ID (not the property name).

        Returns
        -------
        ndarray of float64, shape (nlocal,)
            Writes go straight into LIGGGHTS and reach the ghost atoms at the next step.

        Raises
        ------
        LiggghtsError
            If no per-atom vector fix of that ID exists.

        """
        return self._view(self._fix_ptr(fix_id), ctypes.c_double, f"per-atom fix {fix_id!r}")


def reads_restart(in_file: Path) -> bool:
    """Whether the input script (not its ``include`` files) has a ``read_restart`` line."""
    text = Path(in_file).read_text(errors="replace")
    return re.search(r"^\s*read_restart\s", text, re.MULTILINE) is not None


def check_fresh_server(client: Any, restart: bool = False) -> int:
    """Refuse a server that already holds particles, before LIGGGHTS runs its input.

    LIGGGHTS numbers its atoms from 1 in every run, so a second run against the same
    server would fail with DUPLICATE_ID at the first ``add`` -- after the whole input (a
    settling of thousands of steps) has run. An input that reads a LIGGGHTS restart file
    (``restart``) may resume a coupled run against a server restored from its checkpoint;
    ``fix parscale`` checks the restored atoms at its first run.

    Returns
    -------
    int
        The particles the server holds (0 unless ``restart``).

    Raises
    ------
    LiggghtsError
        If ``client.stats()["particles"]`` is not 0 and ``restart`` is false.

    """
    held = int(client.stats().get("particles", 0))
    if held and not restart:
        raise LiggghtsError(
            f"the server already holds {held} particles (an earlier run's?); LIGGGHTS "
            "numbers its atoms from 1, so handing them over would fail with DUPLICATE_ID "
            "after the whole input has run. Restart the server (parscale serve) or point "
            "--server at a fresh one (to resume a coupled run: read_restart in the input, "
            "against a server started with --restore)"
        )
    return held
