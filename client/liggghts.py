"""LIGGGHTS 3.8 as a DEM client of the parscale server, driven through ctypes.

Two layers:

* :class:`Liggghts` wraps one LIGGGHTS instance of ``libliggghts.so.3`` (the Debian
  package ``libliggghts3``): run an input file or a command, and see per-atom arrays as
  numpy views on LIGGGHTS' own memory (no copies, no Python loop over atoms).
* :class:`LiggghtsCoupling` couples that instance to a parscale server every ``N`` DEM
  steps: it pushes the N-step mean contact heat flow (``heatFlux``), the fluid temperature
  (``heatFluid``) and heat-transfer coefficient (``heatTransCoeff``) of every owned atom,
  and writes the server's surface, mean and centre temperatures back into ``Temp``,
  ``heatAv`` and ``TempMin``. ``Temp`` drives LIGGGHTS' contact conduction in the next
  chunk, so it holds the *surface* temperature, and LIGGGHTS' own lumped temperature
  update is switched off.

LIGGGHTS calls ``exit(1)`` on the whole process on any ``ERROR`` (no exception reaches
Python), so run this in a process of its own and let the parent read the screen file
(:func:`last_error`); ``parscale liggghts`` does exactly that
(:mod:`parscale.client.liggghts_cli`).

Facts this module relies on (checked on LIGGGHTS-PUBLIC 3.8.0, Debian 12):

* ``lammps_extract_fix(lmp, FIX_ID, 1, 1, 0, 0)`` is the per-atom ``double*`` of a fix
  ``property/atom`` or ``ave/atom`` (the *fix ID*, not the property name); ``NULL`` when no
  such per-atom fix exists. Pointers move when atoms are inserted or lost, so every view is
  re-made after every run.
* ``-screen none`` segfaults once ``fix insert/pack`` sets up: the screen goes to a file.
* ``fix ave/atom 1 N N f_heatFlux`` gives the exact N-step mean of the contact heat flow
  when it is defined *after* ``reset_timestep 0`` (defined before it, it keeps its next
  output step from the old clock and stays 0) and followed by ``run 0 post no``.
"""

from __future__ import annotations

import ctypes
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

#: The shared library of the Debian package ``libliggghts3``.
LIBRARY = "libliggghts.so.3"

#: ID of the transport-equation fix that ``fix heat/gran/conduction`` creates (whatever
#: the heat fix's own ID is).
STE_FIX = "ste_heattransfer"
#: ID of the averaging fix the coupling defines: the N-step mean of ``heatFlux``.
QAVG_FIX = "parscale_qavg"
#: Per-atom fixes the coupling needs, by fix ID (= ParScale's property names), with the
#: direction they travel. An input may define them itself (with these IDs, e.g. to set
#: ``heatTransCoeff`` per region); otherwise the driver creates them.
COUPLING_FIXES = {
    "heatFluid": "to server: T_fluid (K)",
    "heatTransCoeff": "to server: h_fluid (W/(m^2 K))",
    "heatAv": "from server: T_mean (K)",
    "TempMin": "from server: T_centre (K)",
}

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

    def executed(self) -> list[list[str]] | None:
        """Every command run so far, as words, read back from the log file.

        LIGGGHTS echoes each command it runs into the log (the default ``echo log``), after
        variable substitution, with includes and loops expanded. The log is flushed first
        (``log FILE append``). Comments are stripped.

        Returns
        -------
        list of list of str, or None
            ``[["fix", "ftca", "all", "property/global", "thermalCapacity", ...], ...]``;
            None without a log file (``log none``: nothing can be read back).

        """
        if self.log is None:
            return None
        self.command(f"log {self.log} append")
        try:
            text = self.log.read_text(errors="replace")
        except OSError:
            return None
        lines = (line.split("#", 1)[0].split() for line in text.splitlines())
        return [words for words in lines if words]

    def executed_fixes(self) -> dict[str, list[str]] | None:
        """The fixes defined so far (``unfix`` removes them), by ID: the words after the ID.

        Returns
        -------
        dict of str to list of str, or None
            ``{"ftca": ["all", "property/global", "thermalCapacity", "peratomtype",
            "800."]}``; None without a log file (see :meth:`executed`).

        """
        commands = self.executed()
        if commands is None:
            return None
        fixes: dict[str, list[str]] = {}
        for words in commands:
            if len(words) >= 3 and words[0] == "fix":
                fixes[words[1]] = words[2:]
            elif len(words) >= 2 and words[0] == "unfix":
                fixes.pop(words[1], None)
        return fixes

    def fix_global_vector(self, fix_id: str, index: int) -> float:
        """Element ``index`` (0-based) of a fix's global vector (``property/global``).

        An index past the vector's end is a LIGGGHTS ``ERROR`` (the process ends): callers
        pass only indices they know exist (atom type - 1 of an existing atom).
        """
        ptr = self.lib.lammps_extract_fix(self._handle, fix_id.encode(), 0, 1, index, 0)
        if not ptr:
            raise LiggghtsError(f"fix {fix_id!r} has no global vector")
        value = float(ctypes.cast(ptr, _c_double_p)[0])
        self.lib.lammps_free(ptr)
        return value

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


# ---------------------------------------------------------------------------
# the coupling driver
# ---------------------------------------------------------------------------
@dataclass
class History:
    """One row per coupling step (plus the start).

    Attributes
    ----------
    t : list of float
        Coupling time in s (0 at the start of the coupling).
    n : list of int
        Particles after the step.
    added, removed : list of int
        Particles added to / removed from the server in that step.
    energy : list of float
        Server-side stored energy of the stepped particles in J (NaN when not coupled).
    T_avg : list of float
        Mean of ``Temp`` over the owned atoms in K.
    dem_seconds, exchange_seconds : list of float
        Wall time of the DEM chunk, and of reading/writing the arrays plus the server round
        trips (remove, step, add).

    """

    t: list = field(default_factory=list)
    n: list = field(default_factory=list)
    added: list = field(default_factory=list)
    removed: list = field(default_factory=list)
    energy: list = field(default_factory=list)
    T_avg: list = field(default_factory=list)
    dem_seconds: list = field(default_factory=list)
    exchange_seconds: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The history as numpy arrays, keys prefixed ``history_``."""
        return {f"history_{k}": np.asarray(v) for k, v in vars(self).items()}


def check_fresh_server(client: Any) -> None:
    """Refuse a server that already holds particles, before LIGGGHTS runs its input.

    LIGGGHTS numbers its atoms from 1 in every run, so a second run against the same
    server would fail with DUPLICATE_ID at the first ``add`` -- after the whole input (a
    settling of thousands of steps) has run.

    Raises
    ------
    LiggghtsError
        If ``client.stats()["particles"]`` is not 0.

    """
    held = int(client.stats().get("particles", 0))
    if held:
        raise LiggghtsError(
            f"the server already holds {held} particles (an earlier run's?); LIGGGHTS "
            "numbers its atoms from 1, so handing them over would fail with DUPLICATE_ID "
            "after the whole input has run. Restart the server (parscale serve) or point "
            "--server at a fresh one"
        )


class LiggghtsCoupling:
    """Couple a LIGGGHTS instance (input already run) to a parscale server.

    Parameters
    ----------
    lmp : Liggghts
        The instance, after the user's input file has set up atoms and
        ``fix heat/gran/conduction``.
    client : parscale.client.Client or None
        Connected client; ``None`` runs LIGGGHTS' own lumped temperature update instead
        (the reference run: same chunks, same fixes, no server).
    couple_every : int
        DEM steps per coupling step, ``N``.

    Notes
    -----
    Per coupling step: ``run N pre no post no``; re-extract every view; particles whose id
    vanished are removed from the server, the others are stepped from ``t`` to
    ``t + N dt`` with ``Q_contact`` = N-step mean ``heatFlux``, ``T_fluid`` = ``heatFluid``,
    ``h_fluid`` = ``heatTransCoeff``, and their ``Temp``/``heatAv``/``TempMin`` are set to
    the server's ``T_surface``/``T_mean``/``T_centre``; atoms with new ids are added with
    their radius and LIGGGHTS' ``Temp`` at time ``t + N dt``. The heat such an atom
    exchanged during the chunk it was inserted in is not given to it (its partners' share
    is given to them); insertion normally happens in free space, where that is zero.

    The server holds the truth about temperatures from the moment the particles are
    added: the initial profiles are uniform at LIGGGHTS' ``Temp`` after the input file.

    """

    OUTPUTS = ("T_surface", "T_mean", "T_centre", "energy")

    def __init__(
        self,
        lmp: Liggghts,
        client: Any | None,
        couple_every: int,
        allow_material_mismatch: bool = False,
    ) -> None:
        if couple_every < 1:
            raise ValueError(f"couple_every must be >= 1, got {couple_every}")
        self.lmp = lmp
        self.client = client
        self.N = int(couple_every)
        self.history = History()
        self.chunks = 0
        self.dt = math.nan
        self._ids = np.empty(0, np.int64)
        self.initial: dict[str, np.ndarray] = {}
        self.warnings: list[str] = []
        self.allow_material_mismatch = bool(allow_material_mismatch)
        #: whether heatSource is pushed as Q_imposed (set up by :meth:`setup`)
        self.heat_source = False
        #: LIGGGHTS' fixes by ID as read back from its log (None: no log)
        self.fixes: dict[str, list[str]] | None = None
        # every particle's start: id, Temp and time it was handed to the server
        self._entered: list[tuple[np.ndarray, np.ndarray, float]] = []

    @property
    def coupled(self) -> bool:
        """Whether a server integrates the temperatures (else LIGGGHTS' lumped update)."""
        return self.client is not None

    @property
    def coupling_dt(self) -> float:
        """Coupling step ``N dt`` in s."""
        return self.N * self.dt

    @property
    def time(self) -> float:
        """Coupling time in s: ``chunks * N * dt`` since :meth:`setup`."""
        return self.chunks * self.coupling_dt

    # -- setup -------------------------------------------------------------------
    def setup(self) -> None:
        """Check the input, add the coupling fixes, restart the clock, hand over the particles.

        Raises
        ------
        LiggghtsError
            If the input defines no atoms or no ``fix heat/gran/conduction``, a heat term
            the coupling cannot pass on (:data:`REFUSED_PER_ATOM`, :data:`REFUSED_STYLES`),
            or a density or heat capacity that differs from the server scene's (unless
            ``allow_material_mismatch``).
        parscale.protocol.errors.ParscaleError
            If the server's scene cannot take contact heat flows, or refuses the particles.

        """
        lmp = self.lmp
        if lmp.nlocal == 0:
            raise LiggghtsError(
                "the input file left no atoms; insert them before coupling "
                "(atoms inserted later are picked up, but the fix checks "
                "below need some)"
            )
        if not lmp.has_fix("Temp") or not lmp.has_fix("heatFlux"):
            raise LiggghtsError(
                "the input defines no per-atom Temp/heatFlux: add "
                "'fix heattransfer all heat/gran/conduction "
                "initial_temperature T0' (with thermalConductivity and "
                "thermalCapacity)"
            )
        self.fixes = lmp.executed_fixes()
        if self.fixes is None:
            self.warnings.append(
                "LIGGGHTS writes no log: the input's fix styles and its thermalCapacity "
                "cannot be read back, so neither is checked"
            )
        defaults = {"heatFluid": 300.0, "heatTransCoeff": 0.0, "heatAv": 0.0, "TempMin": 0.0}
        if self.coupled:
            scene = self.client.scene
            accepted = set(scene.get("boundary_fields", ()))
            missing = {"Q_contact", "T_fluid", "h_fluid"} - accepted
            if missing:
                from parscale.protocol.errors import ErrorCode, ParscaleError

                raise ParscaleError(
                    ErrorCode.CONFIG,
                    f"the server's {scene.get('surface')!r} scene does not "
                    f"accept {', '.join(sorted(missing))}; LIGGGHTS coupling "
                    "needs a 'flux' scene",
                    "boundary",
                )
            self._check_heat_terms(accepted)
            bd = scene.get("boundary_defaults", {})
            defaults["heatFluid"] = float(bd.get("T_fluid", 300.0))
            defaults["heatTransCoeff"] = float(bd.get("h_fluid", 0.0))
            lmp.command(f"fix_modify {STE_FIX} integrate stop")
        for fix_id in COUPLING_FIXES:
            if not lmp.has_fix(fix_id):
                lmp.command(
                    f"fix {fix_id} all property/atom {fix_id} scalar yes no no {defaults[fix_id]!r}"
                )
        # the averaging fix must come after reset_timestep (it keeps its next output step)
        lmp.commands(
            [
                "reset_timestep 0",
                f"fix {QAVG_FIX} all ave/atom 1 {self.N} {self.N} f_heatFlux",
                *self._quiet_commands(),
                "run 0 post no",
            ]
        )
        self.dt = lmp.dt
        ids = lmp.ids().astype(np.int64)
        radius = lmp.atom_vector("radius").copy()
        temp = lmp.fix_vector("Temp")
        lmp.fix_vector("heatAv")[:] = temp
        lmp.fix_vector("TempMin")[:] = temp
        self.initial = {"ids": ids, "radius": radius, "Temp": temp.copy()}
        self._entered.append((ids, temp.copy(), 0.0))
        if self.coupled:
            self._check_material(slice(None))
            self.client.add(ids, radius, temp, time=0.0)
        energy = math.nan
        if self.coupled:
            energy = float(self.client.get(ids, ["energy"])["energy"].sum())
        self._ids = ids
        self._record(ids.size, ids.size, 0, energy, temp, 0.0, 0.0)
        if self.fixes is not None:
            lmp.command("log none")  # the chunks' thermo lines go to the screen only

    def _check_heat_terms(self, accepted: set[str]) -> None:
        """Refuse every heat term of the input the coupling cannot pass on; plan heatSource."""
        lmp = self.lmp
        found = [
            (f"per-atom fix {fix_id!r}", what)
            for fix_id, what in REFUSED_PER_ATOM.items()
            if lmp.has_fix(fix_id)
        ]
        for fix_id, words in (self.fixes or {}).items():
            style = words[1] if len(words) > 1 else ""
            if style in REFUSED_STYLES:
                found.append((f"fix {fix_id} ({style})", REFUSED_STYLES[style]))
            elif style == "property/atom" and len(words) > 2 and fix_id != words[2]:
                if words[2] in REFUSED_PER_ATOM:  # found by property name, whatever the ID
                    found.append(
                        (f"fix {fix_id} (property/atom {words[2]})", REFUSED_PER_ATOM[words[2]])
                    )
        if found:
            where, what = found[0]
            instead = next(v for k, v in _INSTEAD.items() if k in what)
            raise LiggghtsError(
                f"the input has {what}: {where}. LIGGGHTS adds it into heatFlux, which the "
                "driver passes to the server as contact heat (Q_contact), so it would be "
                f"misread there; {instead}, and remove it from the input"
                + (f" (also found: {', '.join(w for w, _ in found[1:])})" if found[1:] else "")
            )
        self.heat_source = lmp.has_fix(HEAT_SOURCE)
        if self.heat_source and "Q_imposed" not in accepted:
            if np.any(lmp.fix_vector(HEAT_SOURCE) != 0.0):
                raise LiggghtsError(
                    "the input sets a per-atom heatSource, which the driver passes on as "
                    "Q_imposed, but the server's scene does not accept Q_imposed; use a "
                    "'flux' scene"
                )
            self.heat_source = False

    def _quiet_commands(self) -> list[str]:
        """Commands that shrink LIGGGHTS' per-chunk screen output to one thermo column pair.

        Every ``run`` prints a thermo header, its first and last thermo line and a ``Loop
        time`` line. The driver narrows the thermo line to ``step atoms``; ``thermo_style``
        resets ``thermo_modify``, so the input's ``lost`` setting is replayed.
        """
        commands = self.lmp.executed()
        if commands is None:
            return []
        lost = None
        for words in commands:
            if words[0] == "thermo_style":
                lost = None
            elif words[0] == "thermo_modify" and "lost" in words[:-1]:
                lost = words[words.index("lost") + 1]
        return ["thermo_style custom step atoms"] + ([f"thermo_modify lost {lost}"] if lost else [])

    def _capacity_fixes(self, prop: str) -> list[str]:
        return [
            fix_id
            for fix_id, words in (self.fixes or {}).items()
            if len(words) >= 3 and words[1] == "property/global" and words[2] == prop
        ]

    def liggghts_per_type(self, prop: str, types: np.ndarray) -> dict[int, float]:
        """A ``property/global PROP peratomtype`` value per atom type (``thermalCapacity``).

        Empty when the input's fixes cannot be read back or define no such property.
        """
        ids = self._capacity_fixes(prop)
        if not ids:
            return {}
        return {int(t): self.lmp.fix_global_vector(ids[-1], int(t) - 1) for t in types}

    def _check_material(self, which: slice | np.ndarray) -> None:
        """Compare density and heat capacity of the atoms ``which`` with the server scene."""
        material = self.client.scene.get("material") or {}
        lmp = self.lmp
        radius = lmp.atom_vector("radius")[which]
        if radius.size == 0:
            return
        problems = []
        density = material.get("density")
        if density is not None:
            rho = lmp.atom_vector("rmass")[which] / (4.0 / 3.0 * np.pi * radius**3)
            worst = float(rho[np.argmax(np.abs(rho - density))])
            if abs(worst / density - 1.0) > MATERIAL_RTOL:
                problems.append(
                    f"density: LIGGGHTS {worst:.6g} kg/m^3 (atoms' rmass / volume, range "
                    f"{rho.min():.6g}..{rho.max():.6g}), server scene {density:.6g} kg/m^3, "
                    f"relative difference {worst / density - 1.0:+.3g}"
                )
        cp = material.get("heat_capacity")
        if cp is not None and not self._capacity_fixes("thermalCapacity"):
            note = (
                "no 'property/global thermalCapacity' found in LIGGGHTS' log (echo or log "
                "off in the input?): the heat capacity is not compared with the scene's"
            )
            if note not in self.warnings:
                self.warnings.append(note)
        elif cp is not None:
            types = np.unique(lmp.types()[which])
            for t, value in self.liggghts_per_type("thermalCapacity", types).items():
                if abs(value / cp - 1.0) > MATERIAL_RTOL:
                    fix_id = self._capacity_fixes("thermalCapacity")[-1]
                    problems.append(
                        f"heat capacity: LIGGGHTS {value:.6g} J/(kg K) (atom type {t}, fix "
                        f"{fix_id} property/global thermalCapacity), server scene "
                        f"{cp:.6g} J/(kg K), relative difference {value / cp - 1.0:+.3g}"
                    )
        if not problems:
            return
        text = (
            "LIGGGHTS' material differs from the server scene's [material]: "
            + "; ".join(problems)
            + ". The server integrates the temperatures with its own rho c_p, so the same "
            "heat would change them by a different amount than LIGGGHTS' m c_p says"
        )
        if not self.allow_material_mismatch:
            raise LiggghtsError(
                text + ". Make them equal, or pass --allow-material-mismatch to run anyway"
            )
        if text not in self.warnings:
            self.warnings.append(text + " (allowed by --allow-material-mismatch)")

    # -- stepping ----------------------------------------------------------------
    def advance(self) -> None:
        """Run one chunk of ``N`` DEM steps and exchange with the server."""
        lmp = self.lmp
        t_start = self.time
        t0 = time.perf_counter()
        lmp.command(f"run {self.N} pre no post no")
        t1 = time.perf_counter()
        if lmp.dt != self.dt:
            raise LiggghtsError(
                f"the DEM time step changed from {self.dt} to {lmp.dt} s; "
                "the coupling needs a constant one"
            )
        self.chunks += 1
        ids = lmp.ids().astype(np.int64)
        temp = lmp.fix_vector("Temp")
        if ids.size == self._ids.size and np.array_equal(ids, self._ids):
            old, new, lost = slice(None), None, self._ids[:0]
        else:
            old = np.isin(ids, self._ids, assume_unique=True)
            new = ~old
            lost = self._ids[~np.isin(self._ids, ids, assume_unique=True)]
            if new.all():
                old = None
        n_new = 0 if new is None else int(new.sum())
        energy = math.nan
        if self.coupled:
            if lost.size:
                self.client.remove(lost)
            if old is not None:
                q = lmp.fix_vector(QAVG_FIX)
                out = self.client.step(
                    t_start,
                    self.coupling_dt,
                    ids[old],
                    outputs=self.OUTPUTS,
                    Q_contact=q[old],
                    T_fluid=lmp.fix_vector("heatFluid")[old],
                    h_fluid=lmp.fix_vector("heatTransCoeff")[old],
                    **({"Q_imposed": lmp.fix_vector(HEAT_SOURCE)[old]} if self.heat_source else {}),
                )
                if out["failed_ids"].size:
                    from parscale.protocol.errors import ErrorCode, ParscaleError

                    raise ParscaleError(
                        ErrorCode.SOLVER_FAILURE,
                        f"the server failed to step {out['failed_ids'].size} "
                        f"particles at t = {self.time:.6g} s",
                        "step",
                        out["failed_ids"],
                    )
                temp[old] = out["T_surface"]
                lmp.fix_vector("heatAv")[old] = out["T_mean"]
                lmp.fix_vector("TempMin")[old] = out["T_centre"]
                energy = float(out["energy"].sum())
            if n_new:
                self._check_material(new)
                self.client.add(ids[new], lmp.atom_vector("radius")[new], temp[new], time=self.time)
        else:
            # LIGGGHTS integrated Temp itself: the mean and centre are Temp (lumped)
            lmp.fix_vector("heatAv")[:] = temp
            lmp.fix_vector("TempMin")[:] = temp
        if n_new:
            lmp.fix_vector("heatAv")[new] = temp[new]
            lmp.fix_vector("TempMin")[new] = temp[new]
            self._entered.append((ids[new], temp[new].copy(), self.time))
        self._ids = ids
        self._record(
            ids.size, n_new, int(lost.size), energy, temp, t1 - t0, time.perf_counter() - t1
        )

    def _record(
        self,
        n: int,
        added: int,
        removed: int,
        energy: float,
        temp: np.ndarray,
        dem: float,
        exchange: float,
    ) -> None:
        h = self.history
        h.t.append(self.time)
        h.n.append(n)
        h.added.append(added)
        h.removed.append(removed)
        h.energy.append(energy)
        h.T_avg.append(float(temp.mean()) if temp.size else math.nan)
        h.dem_seconds.append(dem)
        h.exchange_seconds.append(exchange)

    def run(
        self, steps: int, after_coupling: Callable[[LiggghtsCoupling], None] | None = None
    ) -> None:
        """Run ``steps`` DEM steps (a multiple of ``N``) as ``steps / N`` coupling steps.

        ``after_coupling(self)``, if given, runs after every coupling step (a ParaView
        frame writer, say).
        """
        if steps % self.N:
            raise ValueError(f"steps ({steps}) must be a multiple of couple_every ({self.N})")
        for _ in range(steps // self.N):
            self.advance()
            if after_coupling is not None:
                after_coupling(self)

    def particle_fields(self) -> dict[str, np.ndarray]:
        """The atoms' fields of a ParaView frame: id, radius (m), temperatures (K)."""
        lmp = self.lmp
        return {
            "id": lmp.ids().astype(np.int64),
            "radius": lmp.atom_vector("radius").copy(),
            "T_surface": lmp.fix_vector("Temp").copy(),
            "T_mean": lmp.fix_vector("heatAv").copy(),
            "T_centre": lmp.fix_vector("TempMin").copy(),
        }

    # -- results -----------------------------------------------------------------
    def results(self) -> dict[str, np.ndarray]:
        """Final per-atom state, the state at the start, and the history.

        Returns
        -------
        dict of str to ndarray
            ``ids``, ``radius``, ``x`` (nlocal, 3), ``Temp`` (surface temperature when
            coupled), ``T_mean`` (``heatAv``), ``T_centre`` (``TempMin``), ``Q_contact``
            (last N-step mean ``heatFlux``, W), ``Q_imposed`` (``heatSource``, W);
            ``Temp0`` and ``t0`` in the order of ``ids``: the temperature each atom was
            handed to the server with and when (0 for the atoms at the start, the insertion
            chunk's end for inserted ones); ``ids0``, ``radius0`` and ``Temp_ids0``: the
            atoms at the start, in their order then; ``history_*`` (see :class:`History`);
            scalars ``dt``, ``couple_every``, ``coupled``.

        """
        lmp = self.lmp
        out = {
            "ids": lmp.ids().astype(np.int64),
            "radius": lmp.atom_vector("radius").copy(),
            "x": lmp.positions().copy(),
            "Temp": lmp.fix_vector("Temp").copy(),
            "T_mean": lmp.fix_vector("heatAv").copy(),
            "T_centre": lmp.fix_vector("TempMin").copy(),
            "Q_contact": lmp.fix_vector(QAVG_FIX).copy(),
        }
        out["Q_imposed"] = (
            lmp.fix_vector(HEAT_SOURCE).copy()
            if lmp.has_fix(HEAT_SOURCE)
            else np.zeros(out["ids"].size)
        )
        out["Temp0"], out["t0"] = self._entry_of(out["ids"])
        out.update(ids0=self.initial["ids"], radius0=self.initial["radius"])
        out["Temp_ids0"] = self.initial["Temp"]
        out.update(self.history.arrays())
        out.update(
            dt=np.float64(self.dt), couple_every=np.int64(self.N), coupled=np.bool_(self.coupled)
        )
        return out

    def _entry_of(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Temp and time each of ``ids`` was handed to the server with (NaN: never)."""
        all_ids = np.concatenate([e[0] for e in self._entered])
        temps = np.concatenate([e[1] for e in self._entered])
        times = np.concatenate([np.full(e[0].size, e[2]) for e in self._entered])
        order = np.argsort(all_ids, kind="stable")
        pos = np.clip(np.searchsorted(all_ids[order], ids), 0, max(all_ids.size - 1, 0))
        hit = all_ids[order][pos] == ids if all_ids.size else np.zeros(ids.size, bool)
        rows = order[pos]
        return np.where(hit, temps[rows], np.nan), np.where(hit, times[rows], np.nan)

    def summary(self) -> str:
        """A few lines on what was run and what it cost."""
        h = self.history
        dem = float(np.sum(h.dem_seconds))
        exch = float(np.sum(h.exchange_seconds))
        steps = self.chunks * self.N
        lines = [
            f"mode             {'coupled to parscale' if self.coupled else 'LIGGGHTS lumped'}",
            f"DEM steps        {steps} (dt = {self.dt:.6g} s, couple every {self.N}, "
            f"{self.chunks} coupling steps, t = {self.time:.6g} s)",
            f"particles        {h.n[0]} at start, {h.n[-1]} at end, "
            f"{sum(h.added[1:])} added, {sum(h.removed)} removed",
            f"mean Temp        {h.T_avg[0]:.6g} K -> {h.T_avg[-1]:.6g} K",
        ]
        if self.coupled:
            lines.append(f"server energy    {h.energy[0]:.10g} J -> {h.energy[-1]:.10g} J")
        per_step = 1e3 / max(steps, 1)
        lines.append(
            f"wall time        DEM {dem:.3f} s ({dem * per_step:.4f} ms/step), "
            f"exchange {exch:.3f} s ({exch * 1e3 / max(self.chunks, 1):.4f} ms per "
            "coupling step)"
        )
        if self.coupled:
            k = self.liggghts_per_type("thermalConductivity", np.unique(self.lmp.types()))
            lam = (self.client.scene.get("material") or {}).get("conductivity")
            lines.append(
                "conductivity     LIGGGHTS thermalConductivity "
                + (", ".join(f"type {t}: {v:.6g}" for t, v in k.items()) or "unknown")
                + f" W/(m K) sets the contact conductance; the server's {lam} W/(m K) "
                "conducts inside the particles"
            )
            if self.heat_source:
                lines.append("heat source      heatSource passed on as Q_imposed")
        lines.extend(f"warning          {w}" for w in self.warnings)
        return "\n".join(lines) + "\n"
