"""The Python side of ``fix parscale``: coupling from inside LIGGGHTS' own time loop.

The user's input script holds one extra line, ``fix ID all parscale couple_every N``
(ParScale's ``fix ID all couple/pascal couple_every N`` is read the same way). The fix
(``native/fix_parscale.cpp``) sums, per atom and in C++, the contact heat ``heatFlux dt``,
the source ``heatSource dt`` and the fluid terms ``heatTransCoeff dt`` and
``heatTransCoeff heatFluid dt`` over each coupling interval, in per-atom properties that
migrate with the atoms between MPI ranks, and calls :class:`FixCoupling` back

* at the start of every ``run`` of the script (``SETUP``): atoms the server does not hold
  yet are added, atoms whose ``Temp`` the script has changed since the last exchange
  (``set ... property/atom Temp``) get their whole profile reset to it (``T_reset``);
* every ``N`` steps, and at the end of a run that stops between two (``COUPLE``): the
  held atoms' step by the interval, with its mean heat flows, is sent to the server;
* when the fix collects it (``COLLECT``): ``Temp`` and ``Tsurf`` take the server's
  ``T_surface`` (what drives the next contacts), ``Tmean`` and ``Tcentre`` its ``T_mean``
  and ``T_centre`` (also ``heatAv`` / ``TempMin``, ParScale's names, where the script
  defines them). With ``overlap yes`` (the default) that is in the next DEM step, just
  before anything reads a temperature (``native/fix_parscale.cpp`` says when), so the
  server integrates while LIGGGHTS computes that step's forces; the values are the same.

* when LIGGGHTS writes a restart file (``CHECKPOINT``): the server writes its checkpoint
  (rank 0 asks; the restart file gets the fix's coupling clock and its per-atom
  properties). A script that reads that restart file and defines the fix again (same ID
  and style) resumes against a server restored from that checkpoint (``parscale serve
  --restore``): the atoms the restart file marks as held are checked against the server's
  particles (ids and times) at the first run instead of being added again.

Every MPI rank couples its own atoms as a client of its own. An atom that moves to another
rank keeps its server state (the server keys particles by id); one that disappears from
every rank (lost, deleted) is removed from the server. Atoms inserted during an interval
are added at its end with LIGGGHTS' ``Temp``; the heat they exchanged before is not given
to them (insertion is normally into free space, where it is zero).
"""

from __future__ import annotations

import ctypes
import math
import os
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from parscale.client import liggghts_native
from parscale.client.liggghts import (
    _INSTEAD,
    MATERIAL_RTOL,
    REFUSED_PER_ATOM,
    REFUSED_STYLES,
    Liggghts,
    LiggghtsError,
)

#: Per-atom outputs of the fix (fix ID = property name), dumpable as ``f_Tsurf`` etc.
OUTPUT_FIXES = {"Tsurf": "T_surface", "Tmean": "T_mean", "Tcentre": "T_centre"}
#: ParScale's names for the mean and centre temperature, filled where the script defines them.
PARSCALE_FIXES = {"heatAv": "T_mean", "TempMin": "T_centre"}
#: The fix's interval sums, by property name (see the module docstring).
SUMS = ("parscale_Qcontact", "parscale_Qsource", "parscale_h", "parscale_hTfluid")
HELD = "parscale_held"
#: Exit codes of a worker that stops inside the time loop (as parscale liggghts's).
EXIT_PARSCALE, EXIT_BUG = 2, 3


@dataclass
class History:
    """One row per exchange of this rank (every rank has the same rows).

    Attributes
    ----------
    t : list of float
        Coupling time in s after the exchange (0 when the fix was defined).
    step : list of int
        LIGGGHTS' time step number.
    n : list of int
        Atoms this rank owns.
    added, removed, arrived, reset : list of int
        Atoms this rank added to the server, removed from it (gone from every rank), found
        migrated in from another rank, and reset to a ``Temp`` the script set.
    energy : list of float
        Server-side stored energy of this rank's atoms in J (NaN when not coupled).
    T_avg : list of float
        Mean ``Temp`` of this rank's atoms, K.
    seconds : list of float
        Wall time the exchange held LIGGGHTS up, s: sending plus collecting (arrays, server
        round trip; with overlap the server's solve runs during the DEM step in between).
    wait : list of float
        Part of ``seconds`` spent waiting for the server's reply at the collection, s.
    overlapped : list of int
        1 where the exchange was collected in a later DEM step than it was sent in (the
        server's solve overlapped LIGGGHTS' work), 0 where at once.

    """

    t: list = field(default_factory=list)
    step: list = field(default_factory=list)
    n: list = field(default_factory=list)
    added: list = field(default_factory=list)
    removed: list = field(default_factory=list)
    arrived: list = field(default_factory=list)
    reset: list = field(default_factory=list)
    energy: list = field(default_factory=list)
    T_avg: list = field(default_factory=list)
    seconds: list = field(default_factory=list)
    wait: list = field(default_factory=list)
    overlapped: list = field(default_factory=list)

    def arrays(self) -> dict[str, np.ndarray]:
        """The history as numpy arrays, keys prefixed ``history_``."""
        return {f"history_{k}": np.asarray(v) for k, v in vars(self).items()}


@dataclass
class _Sent:
    """An exchange sent by :meth:`FixCoupling.couple`, until :meth:`FixCoupling.collect`."""

    ids: np.ndarray  # this rank's atoms at the sending, in LIGGGHTS' order
    new: np.ndarray  # mask: not held by the server yet (added at the collection)
    which: np.ndarray | slice  # the held ones (a slice when all are)
    removed: int
    arrived: int
    elapsed: float  # s of the interval
    step: int  # LIGGGHTS' time step it ends at
    pending: Any  # parscale.client.PendingStep, or None (nothing to step)
    seconds: float  # wall time of the sending, s


class FixCoupling:
    """Serve the ``fix parscale`` of one LIGGGHTS instance (one MPI rank).

    Parameters
    ----------
    lmp : Liggghts
        The instance, before its input script runs (the fix style is registered now).
    client : parscale.client.Client or None
        Connected client of this rank; ``None`` keeps LIGGGHTS' own lumped temperature
        update (a reference run of the same script: the fix only copies ``Temp`` into
        ``Tsurf``, ``Tmean`` and ``Tcentre``).
    allow_material_mismatch : bool
        Warn instead of refusing when LIGGGHTS' density or heat capacity differs from the
        server scene's.
    after_coupling : callable, optional
        ``after_coupling(self)`` after every exchange (a ParaView frame writer, say).
    restoring : int
        Particles the server held before LIGGGHTS started (a server restored from a
        checkpoint, for an input that reads a LIGGGHTS restart file); checked against
        the restart file's atoms at the first run.

    """

    OUTPUTS = ("T_surface", "T_mean", "T_centre", "energy")

    def __init__(
        self,
        lmp: Liggghts,
        client: Any | None,
        allow_material_mismatch: bool = False,
        after_coupling: Callable[[FixCoupling], None] | None = None,
        restoring: int = 0,
    ) -> None:
        self.lmp = lmp
        self.client = client
        self.allow_material_mismatch = bool(allow_material_mismatch)
        self.after_coupling = after_coupling
        self.restoring = int(restoring)
        self.checkpoints: list[dict[str, Any]] = []
        self.shim = liggghts_native.load()
        handle = lmp._handle
        self._callback_ref = liggghts_native.CALLBACK(self._callback)
        self.shim.parscale_register(handle, self._callback_ref, None, int(client is None))
        self.rank = int(self.shim.parscale_rank(handle))
        self.nprocs = int(self.shim.parscale_nprocs(handle))
        self.time = 0.0
        self.runs = 0
        self.history = History()
        self.warnings: list[str] = []
        self.heat_source = False
        self.fluid = False
        self.couple_every = 0
        self._held = np.empty(0, np.int64)
        self._entered: list[tuple[np.ndarray, np.ndarray, float]] = []
        self._resets = 0
        self._sent: _Sent | None = None  # the exchange COUPLE sent, until COLLECT

    @property
    def coupled(self) -> bool:
        """Whether a server integrates the temperatures (else LIGGGHTS' lumped update)."""
        return self.client is not None

    # -- the callback ------------------------------------------------------------------
    def _callback(self, _ctx: Any, event: int, elapsed: float) -> int:
        try:
            if event == liggghts_native.SETUP:
                self.setup()
            elif event == liggghts_native.COLLECT:
                self.collect()
            elif event == liggghts_native.CHECKPOINT:
                self.checkpoint()
            else:
                self.couple(elapsed)
            return 0
        except Exception as exc:  # LIGGGHTS cannot take an exception: report and end
            from parscale.client import ClientTimeout, ParscaleError

            known = isinstance(exc, (LiggghtsError, ParscaleError, ClientTimeout, ValueError))
            text = f"parscale liggghts: error: {exc}"
            if not known:
                text = traceback.format_exc() + text
            self._fail(text, EXIT_PARSCALE if known else EXIT_BUG)
        return 1  # not reached

    def _fail(self, text: str, code: int) -> None:
        """Report on stderr and end this rank (Open MPI then ends the others)."""
        rank = f" (rank {self.rank} of {self.nprocs})" if self.nprocs > 1 else ""
        print(text + rank, file=sys.stderr, flush=True)
        sys.stdout.flush()
        os._exit(code)

    # -- events ------------------------------------------------------------------------
    def setup(self) -> None:
        """At the start of every run: check the fixes, take in new atoms, apply resets."""
        self.runs += 1
        self.couple_every = int(self.shim.parscale_couple_every(self.lmp._handle))
        restored = ctypes.c_int(0)
        self.time = float(self.shim.parscale_time(self.lmp._handle, ctypes.byref(restored)))
        if self.coupled:
            self._check_fixes()
        if self.runs == 1 and self.coupled:
            self._check_restore(bool(restored.value))
        t0 = time.perf_counter()
        ids, new, removed, arrived = self._reconcile()
        reset = self._apply_resets(~new) if self.coupled else 0
        self._add(ids, new)
        if self.runs == 1 or new.any() or removed or reset:
            energy = self._energy(ids)
            self._record(
                ids, int(new.sum()), removed, arrived, reset, energy, time.perf_counter() - t0
            )

    def checkpoint(self) -> None:
        """LIGGGHTS writes a restart file: rank 0 has the server write its checkpoint."""
        if not self.coupled or self.rank != 0:
            return
        from parscale.client import ParscaleError

        step = self.lmp.ntimestep
        try:
            reply = self.client.checkpoint()
        except ParscaleError as exc:  # the restart file is still written (a DEM restart)
            text = (
                f"LIGGGHTS wrote a restart file at step {step}, but the server wrote no "
                f"checkpoint with it ({exc}); the coupled run cannot resume from that "
                "restart file. Start the server with --checkpoint FILE"
            )
            self.warnings.append(text)
            print(f"parscale liggghts: warning: {text}", file=sys.stderr, flush=True)
            return
        self.checkpoints.append({"step": step, "time": self.time, **reply})
        print(
            f"parscale liggghts: step {step}, t = {self.time:.9g} s: server checkpoint "
            f"{reply['path']} ({reply['particles']} particles) with LIGGGHTS' restart file",
            flush=True,
        )

    def _check_restore(self, restored: bool) -> None:
        """Check the first run after ``read_restart`` against the restored server.

        The server must hold exactly the atoms the restart file marks as held, at the
        restart file's coupling time. Called on every rank at the first run (it sums the
        held atoms over the ranks); returns at once for a fresh start.
        """
        from parscale.protocol.errors import ErrorCode, ParscaleError

        lmp = self.lmp
        ids = lmp.ids().astype(np.int64)
        held = ids[lmp.fix_vector(HELD) != 0.0]
        counts = np.array([held.size], np.float64)
        if self.nprocs > 1:
            self.shim.parscale_allreduce_sum(
                lmp._handle, counts.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 1
            )
        total = int(counts[0])
        if not (total or restored or self.restoring):
            return  # a fresh start (every rank takes this branch alike)
        server = int(self.client.stats().get("particles", 0))
        fix = "the fix's clock and per-atom properties from a LIGGGHTS restart file"
        if not restored and total:
            raise LiggghtsError(
                f"LIGGGHTS' restart file marks {total} atoms as held by a server, but the "
                "fix found no coupling clock of its own in it: define the fix with the same "
                "ID and style as the run that wrote the restart file"
            )
        if not restored or total == 0:
            raise LiggghtsError(
                f"the server already holds {server} particles (an earlier run's?), and the "
                f"input did not resume a coupled run ({fix} were not found: read_restart "
                "of a file written by a coupled run, then the same 'fix ID all parscale' "
                "line, same ID and style). LIGGGHTS numbers its atoms from 1, so handing "
                "them over would fail with DUPLICATE_ID. Restart the server (parscale "
                "serve) or point --server at a fresh one"
            )
        if server != total:
            raise LiggghtsError(
                f"LIGGGHTS' restart file marks {total} atoms as held by the server, but the "
                f"server holds {server} particles: start it with 'parscale serve --restore' "
                "from the checkpoint written with that restart file"
            )
        if held.size:
            try:
                times = self.client.get(held, ["time"])["time"]
            except ParscaleError as exc:
                raise LiggghtsError(
                    "LIGGGHTS' restart file and the server's checkpoint hold different "
                    f"particles: {exc}"
                ) from exc
            off = np.abs(times - self.time) > 1e-12 * max(abs(self.time), 1e-300)
            if off.any():
                raise ParscaleError(
                    ErrorCode.INVALID_VALUE,
                    f"the server's checkpoint is at another time than LIGGGHTS' restart "
                    f"file: particles at t = {times[off][0]:.12g} s, the restart file's "
                    f"coupling clock t = {self.time:.12g} s ({int(off.sum())} particles of "
                    "this rank); restore the checkpoint written with this restart file",
                    "time",
                    held[off],
                )
        self._held = held
        self.restoring = 0

    def couple(self, elapsed: float) -> None:
        """Send the held atoms' step by ``elapsed`` s, with the interval's mean heat flows.

        The reply is taken by :meth:`collect` (the fix calls it in the next DEM step, or at
        once); atoms are neither added nor removed by LIGGGHTS in between.
        """
        t0 = time.perf_counter()
        ids, new, removed, arrived = self._reconcile()
        old = ~new
        # every atom held (the usual case): slices, no boolean gathers and scatters
        which = slice(None) if not new.any() else old
        pending = None
        if self.coupled and old.any():
            pending = self.client.step_start(
                self.time,
                elapsed,
                ids[which],
                outputs=self.OUTPUTS,
                **self._boundary(which, elapsed),
            )
        self._sent = _Sent(
            ids,
            new,
            which,
            removed,
            arrived,
            elapsed,
            self.lmp.ntimestep,
            pending,
            time.perf_counter() - t0,
        )

    def collect(self) -> None:
        """Write the server's answer to the exchange :meth:`couple` sent into the atoms."""
        sent, self._sent = self._sent, None
        if sent is None:
            raise LiggghtsError("fix parscale collected an exchange that was never sent (a bug)")
        t0 = time.perf_counter()
        lmp = self.lmp
        ids, new, which = sent.ids, sent.new, sent.which
        if not np.array_equal(lmp.ids(), ids):
            raise LiggghtsError(
                "the atoms changed between sending an exchange and collecting it (a bug of "
                "fix parscale: run with 'overlap no' and report it)"
            )
        energy = math.nan
        wait = 0.0
        if sent.pending is not None:
            t_wait = time.perf_counter()
            out = sent.pending.result()
            wait = time.perf_counter() - t_wait
            if out["failed_ids"].size:
                from parscale.protocol.errors import ErrorCode, ParscaleError

                raise ParscaleError(
                    ErrorCode.SOLVER_FAILURE,
                    f"the server failed to step {out['failed_ids'].size} particles at "
                    f"t = {self.time:.6g} s",
                    "step",
                    out["failed_ids"],
                )
            lmp.fix_vector("Temp")[which] = out["T_surface"]
            self._write_outputs(which, out)
            energy = float(out["energy"].sum())
        elif not self.coupled:
            temp = lmp.fix_vector("Temp")
            self._write_outputs(slice(None), {k: temp for k in OUTPUT_FIXES.values()})
        self.time += sent.elapsed
        self._add(ids, new)
        if self.coupled and new.any():
            energy = (0.0 if math.isnan(energy) else energy) + float(
                self.client.get(ids[new], ["energy"])["energy"].sum()
            )
        elif self.coupled and sent.pending is None:
            energy = 0.0
        self._record(
            ids,
            int(new.sum()),
            sent.removed,
            sent.arrived,
            0,
            energy,
            sent.seconds + time.perf_counter() - t0,
            wait,
            sent.step,
        )
        if self.after_coupling is not None:
            self.after_coupling(self)

    # -- pieces ------------------------------------------------------------------------
    def _boundary(self, old: np.ndarray | slice, elapsed: float) -> dict[str, np.ndarray]:
        """The interval means the server is stepped with, for the atoms ``old`` (mask/slice)."""
        lmp = self.lmp
        sums = {name: lmp.fix_vector(name)[old] for name in SUMS}
        boundary = {"Q_contact": sums["parscale_Qcontact"] / elapsed}
        source = sums["parscale_Qsource"]
        if self.heat_source:
            boundary["Q_imposed"] = source / elapsed
        elif np.any(source != 0.0):
            raise LiggghtsError(
                "the input sets a per-atom heatSource, which the coupling passes on as "
                "Q_imposed, but the server's scene does not accept Q_imposed; use a 'flux' "
                "scene"
            )
        if self.fluid:
            h_dt = sums["parscale_h"]
            tf_dt = lmp.fix_vector("parscale_Tfluid")[old]
            boundary["h_fluid"] = h_dt / elapsed
            # the h-weighted mean fluid temperature: the interval's convective heat exactly
            # for a surface temperature held over it; the plain mean where h = 0
            with np.errstate(divide="ignore", invalid="ignore"):
                boundary["T_fluid"] = np.where(
                    h_dt > 0.0, sums["parscale_hTfluid"] / h_dt, tf_dt / elapsed
                )
        return boundary

    def _write_outputs(self, which: Any, out: dict[str, np.ndarray]) -> None:
        """Write ``out["T_surface"]`` etc. (aligned with ``which``) into the output fixes."""
        lmp = self.lmp
        for fix_id, name in {**OUTPUT_FIXES, **PARSCALE_FIXES}.items():
            if fix_id in OUTPUT_FIXES or lmp.has_fix(fix_id):
                lmp.fix_vector(fix_id)[which] = out[name]

    def _reconcile(self) -> tuple[np.ndarray, np.ndarray, int, int]:
        """The atoms of this rank now: ids, which are new to the server; remove the vanished.

        Returns ids (int64), the mask of atoms the server does not hold, how many atoms were
        removed from the server by this rank and how many arrived from other ranks.
        """
        lmp = self.lmp
        ids = lmp.ids().astype(np.int64)
        held = lmp.fix_vector(HELD) != 0.0
        if ids.size == self._held.size and np.array_equal(ids, self._held):
            # the same atoms in the same order as at the last exchange (no insertion, loss,
            # migration or sort since): O(n), where the set operations sort (~0.4 ms at 1e4)
            arrived = np.zeros(ids.size, bool)
            gone = self._held[:0]
        else:
            arrived = held & ~np.isin(ids, self._held)
            gone = self._held[~np.isin(self._held, ids)]
        if self.nprocs > 1:
            counts = np.array([gone.size, arrived.sum()], np.float64)
            self.shim.parscale_allreduce_sum(
                lmp._handle, counts.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 2
            )
            if counts[0] > 0:  # a rank lost atoms: moved to another rank, or gone
                gone = gone[~np.isin(gone, self._allgather(ids[arrived]))]
        if gone.size and self.coupled:
            self.client.remove(gone)
        return ids, ~held, int(gone.size), int(arrived.sum())

    def _allgather(self, ids: np.ndarray) -> np.ndarray:
        local = np.ascontiguousarray(ids, np.int32)
        out = ctypes.POINTER(ctypes.c_int)()
        n = self.shim.parscale_allgather_ids(
            self.lmp._handle,
            local.ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
            local.size,
            ctypes.byref(out),
        )
        try:
            return np.ctypeslib.as_array(out, (n,)).astype(np.int64) if n else np.empty(0, int)
        finally:
            self.shim.parscale_free(out)

    def _apply_resets(self, held: np.ndarray) -> int:
        """Reset the profiles of held atoms whose ``Temp`` the script changed."""
        lmp = self.lmp
        temp, surface = lmp.fix_vector("Temp"), lmp.fix_vector("Tsurf")
        changed = held & (temp != surface)
        if not changed.any():
            return 0
        ids = lmp.ids().astype(np.int64)[changed]
        self.client.set(ids, T_reset=temp[changed])
        value = temp[changed]
        self._write_outputs(changed, {"T_surface": value, "T_mean": value, "T_centre": value})
        self._entered.append((ids, value.copy(), self.time))
        self._resets += int(changed.sum())
        return int(changed.sum())

    def _add(self, ids: np.ndarray, new: np.ndarray) -> None:
        if not new.any():
            self._held = ids
            return
        lmp = self.lmp
        temp = lmp.fix_vector("Temp")
        if self.coupled:
            self._check_material(new)
            self.client.add(ids[new], lmp.atom_vector("radius")[new], temp[new], time=self.time)
        value = temp[new].copy()
        self._write_outputs(new, {"T_surface": value, "T_mean": value, "T_centre": value})
        lmp.fix_vector(HELD)[new] = 1.0
        self._entered.append((ids[new], value, self.time))
        self._held = ids

    def _energy(self, ids: np.ndarray) -> float:
        if not self.coupled:
            return math.nan
        return float(self.client.get(ids, ["energy"])["energy"].sum()) if ids.size else 0.0

    def _record(
        self,
        ids: np.ndarray,
        added: int,
        removed: int,
        arrived: int,
        reset: int,
        energy: float,
        seconds: float,
        wait: float = 0.0,
        step: int | None = None,
    ) -> None:
        """Append a row to :attr:`history` (``step``: the exchange's; default now)."""
        h, temp = self.history, self.lmp.fix_vector("Temp")
        h.t.append(self.time)
        now = self.lmp.ntimestep
        h.step.append(now if step is None else step)
        h.overlapped.append(int(step is not None and step != now))
        h.n.append(int(ids.size))
        h.added.append(added)
        h.removed.append(removed)
        h.arrived.append(arrived)
        h.reset.append(reset)
        h.energy.append(energy)
        h.T_avg.append(float(temp.mean()) if temp.size else math.nan)
        h.seconds.append(seconds)
        h.wait.append(wait)

    # -- checks ------------------------------------------------------------------------
    def fixes(self) -> list[list[str]]:
        """The fixes defined now: ``[ID, style, property name (property/atom only)]``."""
        text = self.shim.parscale_fixes(self.lmp._handle).decode()
        return [line.split() for line in text.splitlines() if line.strip()]

    def _check_fixes(self) -> None:
        """Refuse what the coupling cannot pass on; plan heatSource and the fluid terms."""
        fixes = self.fixes()
        found = []
        for words in fixes:
            if words[1] in REFUSED_STYLES:
                found.append((f"fix {words[0]} ({words[1]})", REFUSED_STYLES[words[1]]))
            elif len(words) > 2 and words[2] in REFUSED_PER_ATOM:
                found.append(
                    (f"fix {words[0]} (property/atom {words[2]})", REFUSED_PER_ATOM[words[2]])
                )
        if found:
            where, what = found[0]
            instead = next(v for k, v in _INSTEAD.items() if k in what)
            raise LiggghtsError(
                f"the input has {what}: {where}. LIGGGHTS adds it into heatFlux, which the "
                "coupling passes to the server as contact heat (Q_contact), so it would be "
                f"misread there; {instead}, and remove it from the input"
                + (f" (also found: {', '.join(w for w, _ in found[1:])})" if found[1:] else "")
            )
        scene = self.client.scene
        accepted = set(scene.get("boundary_fields", ()))
        properties = {words[2] for words in fixes if len(words) > 2}
        fluid = {"heatTransCoeff", "heatFluid"} & properties
        if len(fluid) == 1:
            (have,) = fluid
            raise LiggghtsError(
                f"the input defines the per-atom {have} but not "
                f"{({'heatTransCoeff', 'heatFluid'} - fluid).pop()}: the convective heat "
                "needs both (fix heatFluid all property/atom heatFluid scalar yes no no T, "
                "fix heatTransCoeff all property/atom heatTransCoeff scalar yes no no h)"
            )
        self.fluid = bool(fluid)
        needed = {"Q_contact"} | ({"T_fluid", "h_fluid"} if self.fluid else set())
        missing = needed - accepted
        if missing:
            from parscale.protocol.errors import ErrorCode, ParscaleError

            raise ParscaleError(
                ErrorCode.CONFIG,
                f"the server's {scene.get('surface')!r} scene does not accept "
                f"{', '.join(sorted(missing))}; LIGGGHTS coupling needs a 'flux' scene",
                "boundary",
            )
        self.heat_source = "Q_imposed" in accepted

    def per_type(self, prop: str, types: np.ndarray) -> dict[int, float]:
        """A ``property/global PROP peratomtype`` value per atom type (NaN: none)."""
        return {
            int(t): float(self.shim.parscale_peratomtype(self.lmp._handle, prop.encode(), int(t)))
            for t in types
        }

    def _check_material(self, which: np.ndarray) -> None:
        """Compare density and heat capacity of the atoms ``which`` with the server scene."""
        material = self.client.scene.get("material") or {}
        lmp = self.lmp
        radius = lmp.atom_vector("radius")[which]
        problems = []
        density = material.get("density")
        if density is not None and radius.size:
            rho = lmp.atom_vector("rmass")[which] / (4.0 / 3.0 * np.pi * radius**3)
            worst = float(rho[np.argmax(np.abs(rho - density))])
            if abs(worst / density - 1.0) > MATERIAL_RTOL:
                problems.append(
                    f"density: LIGGGHTS {worst:.6g} kg/m^3 (atoms' rmass / volume, range "
                    f"{rho.min():.6g}..{rho.max():.6g}), server scene {density:.6g} kg/m^3, "
                    f"relative difference {worst / density - 1.0:+.3g}"
                )
        cp = material.get("heat_capacity")
        if cp is not None and radius.size:
            types = np.unique(lmp.types()[which])
            for t, value in self.per_type("thermalCapacity", types).items():
                if not math.isnan(value) and abs(value / cp - 1.0) > MATERIAL_RTOL:
                    problems.append(
                        f"heat capacity: LIGGGHTS {value:.6g} J/(kg K) (atom type {t}, "
                        f"property/global thermalCapacity), server scene {cp:.6g} J/(kg K), "
                        f"relative difference {value / cp - 1.0:+.3g}"
                    )
        if not problems:
            return
        text = (
            "LIGGGHTS' material differs from the server scene's [material]: "
            + "; ".join(problems)
            + ". The server integrates the temperatures with its own rho c_p, so the same "
            "heat changes them by a different amount than LIGGGHTS' m c_p says"
        )
        if not self.allow_material_mismatch:
            raise LiggghtsError(
                text + ". Make them equal, or pass --allow-material-mismatch to run anyway"
            )
        text += " (allowed by --allow-material-mismatch)"
        if text not in self.warnings:
            self.warnings.append(text)
            print(f"parscale liggghts: warning: {text}", file=sys.stderr, flush=True)

    # -- results -----------------------------------------------------------------------
    def results(self) -> dict[str, np.ndarray]:
        """The atoms of this rank at the end, and its history.

        Returns
        -------
        dict of str to ndarray
            ``ids``, ``radius`` (m), ``x`` (n, 3) (m), ``Temp``, ``T_surface``,
            ``T_mean``, ``T_centre`` (K), ``Q_imposed`` (``heatSource``, W), ``Temp0`` /
            ``t0``: the temperature each atom was last handed to the server with (added or
            reset) and when; ``history_*`` (:class:`History`); scalars ``time``,
            ``couple_every``, ``coupled``, ``rank``, ``nprocs``; for the script's last run
            ``last_run_cpu`` (CPU s of this process, all threads) and ``last_run_start`` /
            ``last_run_end`` (``time.monotonic()`` s).

        """
        lmp = self.lmp
        ids = lmp.ids().astype(np.int64)
        out = {
            "ids": ids,
            "radius": lmp.atom_vector("radius").copy(),
            "x": lmp.positions().copy(),
            "Temp": lmp.fix_vector("Temp").copy(),
            "T_surface": lmp.fix_vector("Tsurf").copy(),
            "T_mean": lmp.fix_vector("Tmean").copy(),
            "T_centre": lmp.fix_vector("Tcentre").copy(),
            "Q_imposed": lmp.fix_vector("heatSource").copy()
            if lmp.has_fix("heatSource")
            else np.zeros(ids.size),
        }
        out["Temp0"], out["t0"] = self._entry_of(ids)
        last = (ctypes.c_double * 3)()
        self.shim.parscale_last_run(lmp._handle, last)
        out["last_run_cpu"], out["last_run_start"], out["last_run_end"] = map(np.float64, last)
        out.update(self.history.arrays())
        out.update(
            time=np.float64(self.time),
            couple_every=np.int64(self.couple_every),
            coupled=np.bool_(self.coupled),
            rank=np.int64(self.rank),
            nprocs=np.int64(self.nprocs),
        )
        return out

    def _entry_of(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Temp and time each of ``ids`` was last handed to the server with (NaN: never)."""
        if not self._entered or not ids.size:
            return np.full(ids.size, np.nan), np.full(ids.size, np.nan)
        all_ids = np.concatenate([e[0] for e in self._entered])
        temps = np.concatenate([e[1] for e in self._entered])
        times = np.concatenate([np.full(e[0].size, e[2]) for e in self._entered])
        last = all_ids.size - 1 - np.unique(all_ids[::-1], return_index=True)[1]
        keys = all_ids[last]
        pos = np.clip(np.searchsorted(keys, ids), 0, keys.size - 1)
        hit = keys[pos] == ids
        return np.where(hit, temps[last][pos], np.nan), np.where(hit, times[last][pos], np.nan)
