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

    def __init__(self, lmp: Liggghts, client: Any | None, couple_every: int) -> None:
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
        """Add the coupling fixes, restart the clock, hand the particles to the server.

        Raises
        ------
        LiggghtsError
            If the input defines no atoms or no ``fix heat/gran/conduction``.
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
        if self.coupled:
            self._check_material(radius)
            self.client.add(ids, radius, temp, time=0.0)
        energy = math.nan
        if self.coupled:
            energy = float(self.client.get(ids, ["energy"])["energy"].sum())
        self._ids = ids
        self._record(ids.size, ids.size, 0, energy, temp, 0.0, 0.0)

    def _check_material(self, radius: np.ndarray) -> None:
        density = self.client.scene.get("material", {}).get("density")
        if density is None or radius.size == 0:
            return
        rho = self.lmp.atom_vector("rmass") / (4.0 / 3.0 * np.pi * radius**3)
        worst = float(np.max(np.abs(rho / density - 1.0)))
        if worst > 1e-6:
            self.warnings.append(
                f"LIGGGHTS particle density {rho.min():.6g}..{rho.max():.6g} "
                f"kg/m^3 differs from the server scene's {density:.6g}: "
                "stored energies and temperatures will not match "
                "LIGGGHTS' m c_p"
            )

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
                self.client.add(ids[new], lmp.atom_vector("radius")[new], temp[new], time=self.time)
        else:
            # LIGGGHTS integrated Temp itself: the mean and centre are Temp (lumped)
            lmp.fix_vector("heatAv")[:] = temp
            lmp.fix_vector("TempMin")[:] = temp
        if n_new:
            lmp.fix_vector("heatAv")[new] = temp[new]
            lmp.fix_vector("TempMin")[new] = temp[new]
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
            (last N-step mean ``heatFlux``, W); ``ids0``, ``radius0``, ``Temp0`` at the
            start of the coupling; ``history_*`` (see :class:`History`); scalars ``dt``,
            ``couple_every``, ``coupled``.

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
        out.update({f"{k}0": v for k, v in self.initial.items()})
        out.update(self.history.arrays())
        out.update(
            dt=np.float64(self.dt), couple_every=np.int64(self.N), coupled=np.bool_(self.coupled)
        )
        return out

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
        lines.extend(f"warning          {w}" for w in self.warnings)
        return "\n".join(lines) + "\n"
