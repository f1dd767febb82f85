"""Drive a :class:`~parscale.client.mock_dem.MockDEM` against a parscale server.

The coupling is the one the LIGGGHTS driver does, step for step:

* every ``couple_every`` DEM steps, each DEM "rank" (one :class:`~parscale.client.Client`
  connection per rank; a particle belongs to the rank of its x-slab at that moment)
  sends the ids it owns with ``Q_contact`` averaged over the DEM steps since the
  particle's last server step (W), ``T_fluid`` (K) and ``h_fluid`` (W/(m^2 K)), and
  advances them from the particles' time ``t`` to the DEM time;
* the returned ``T_surface`` is written into the DEM's ``T``: the temperature that
  drives the next contacts (LIGGGHTS ``Temp``); ``T_mean`` and ``T_centre`` are kept too;
* in a scene with species (its ``outputs`` offer them) the steps also return
  ``conversion`` (one column per solid species), ``c_mean`` (one per species) and
  ``Q_reaction``; the DEM keeps the last ``conversion`` and ``c_mean`` of each particle
  (inserted ones: their initial values, asked from the server with their energy). A
  heat-only scene is asked for nothing more;
* inserted particles are added with their insertion time (``add(..., time=t_insert)``)
  and their first server step is correspondingly shorter; a removed particle is first
  stepped to its removal time with the contact heat it got since its last server step,
  then removed, so that no contact heat is lost and the energy balance closes;
* migration needs nothing: the server keys particles by global id, a particle is
  simply sent by its new rank.

Bookkeeping (all in J, cumulative from the start): energy brought in by added
particles (their stored energy at insertion, from the server), taken away by removed
ones (at removal), convective heat ``sum (Q_surface - Q_contact) dt``, contact heat
``sum Q_contact dt`` and (scenes with species) reaction heat ``sum Q_reaction dt``
(reactions and evaporation; zero in heat scenes). Then ``E_stored = added - removed +
convective + contact + reaction`` closes to round-off, and ``contact`` is zero to
round-off. The stored energy is the server's ``energy``: an isothermal scene (no
``[material]``) has none, and :func:`coupling_outputs` refuses it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np
from parscale.client.client import Client
from parscale.client.mock_dem import MockDEM, ParticleBatch
from parscale.server.progress import Progress

#: Outputs requested with every coupling step (all of a heat scene's coupling).
OUTPUTS = ("T_surface", "T_mean", "T_centre", "Q_surface", "energy")
#: Per-particle species outputs kept in the DEM -> the scene summary's list naming their
#: columns: ``conversion`` (n, S) per solid species, ``c_mean`` (n, K) per species, kmol/m^3.
SPECIES_OUTPUTS = {"conversion": "solid_species", "c_mean": "species"}
#: Columns of :class:`History`, with units.
COLUMNS = {
    "time": "s",
    "particles": "",
    "energy": "J",
    "energy_added": "J",
    "energy_removed": "J",
    "heat_convective": "J",
    "heat_contact": "J",
    "heat_contact_abs": "J",
    "heat_reaction": "J",
    "T_mean": "K",
    "T_surface": "K",
    "T_centre": "K",
    "migrations": "",
}


def coupling_outputs(scene: dict) -> tuple[str, ...]:
    """The outputs every coupling step requests from a server with this scene summary.

    :data:`OUTPUTS`, plus, where the scene offers them, the :data:`SPECIES_OUTPUTS` whose
    column names it lists and ``Q_reaction`` (for the energy balance): a heat scene
    offers neither, so its coupling requests :data:`OUTPUTS` only. An empty summary
    (a server that sends none) gets :data:`OUTPUTS`.

    Parameters
    ----------
    scene : dict
        The server's scene summary (:attr:`Client.scene <parscale.client.Client.scene>`).

    Raises
    ------
    ValueError
        If the scene lacks an output of :data:`OUTPUTS` (an isothermal scene has no
        ``energy``): the message names what is missing.

    """
    offered = scene.get("outputs")
    if offered is None:
        return OUTPUTS
    missing = [name for name in OUTPUTS if name not in offered]
    if missing:
        what = (
            "is isothermal (no [material]): it"
            if missing == ["energy"]
            else f"(model {scene.get('model', '?')!r})"
        )
        raise ValueError(
            f"the server's scene {what} offers no "
            f"{', '.join(map(repr, missing))} output, and the mock DEM couples "
            "contact heat and balances the stored energy: serve a scene with a "
            "heat equation (a [material] table)"
        )
    extra = [
        name for name, names in SPECIES_OUTPUTS.items() if name in offered and scene.get(names)
    ]
    if "Q_reaction" in offered:  # scenes with species only
        extra.append("Q_reaction")
    return OUTPUTS + tuple(extra)


def slab_ranks(n_ranks: int, length: float) -> Callable[[np.ndarray], np.ndarray]:
    """Rank of each particle by x-slab: ``floor(x / length * n_ranks)``, clipped.

    Parameters
    ----------
    n_ranks : int
        Number of DEM ranks (slabs of equal width along x).
    length : float
        Box length along x, m.

    """

    def rank_of(x: np.ndarray) -> np.ndarray:
        r = np.floor(x[:, 0] * (n_ranks / length)).astype(np.int64)
        return np.clip(r, 0, n_ranks - 1)

    return rank_of


@dataclass
class History:
    """One row per coupling step (and one at the start); see :data:`COLUMNS` for units.

    ``energy`` is the total stored energy of the particles present (server output
    ``energy``); ``T_*`` are averages over the particles present; ``heat_*``,
    ``energy_added``/``energy_removed`` and ``migrations`` are cumulative.
    """

    rows: list[tuple] = field(default_factory=list)

    def append(self, **values: float) -> None:
        """Add one row (every column of :data:`COLUMNS`)."""
        self.rows.append(tuple(float(values[k]) for k in COLUMNS))

    def arrays(self) -> dict[str, np.ndarray]:
        """Columns as arrays, shape (rows,)."""
        data = np.array(self.rows, float).reshape(-1, len(COLUMNS))
        return {k: data[:, c] for c, k in enumerate(COLUMNS)}

    def last(self) -> dict[str, float]:
        """The last row as a mapping column -> value."""
        return dict(zip(COLUMNS, self.rows[-1], strict=True))

    def balance(self) -> dict[str, float]:
        """Energy balance at the last row, J, and its closure.

        Returns
        -------
        dict
            ``stored_change`` (stored energy less what added/removed particles brought
            and took), ``convective``, ``contact``, ``reaction`` (0 in heat scenes),
            ``residual`` (stored_change minus the three heats), ``relative``
            (|residual| / |stored_change|) and ``contact_relative`` (|contact| / sum of
            |contact flows|).

        """
        last = self.last()
        change = last["energy"] - last["energy_added"] + last["energy_removed"]
        heat = last["heat_convective"] + last["heat_contact"] + last["heat_reaction"]
        residual = change - heat
        return {
            "stored_change": change,
            "convective": last["heat_convective"],
            "contact": last["heat_contact"],
            "reaction": last["heat_reaction"],
            "residual": residual,
            "relative": abs(residual) / max(abs(change), 1e-300),
            "contact_relative": abs(last["heat_contact"]) / max(last["heat_contact_abs"], 1e-300),
        }


class Coupling:
    """Couple a MockDEM to one server through one or more client connections (ranks).

    Parameters
    ----------
    dem : MockDEM
        The DEM; its present particles are added to the server by :meth:`start`.
    clients : sequence of Client
        One connection per DEM rank.
    couple_every : int
        DEM steps per coupling step.
    rank_of : callable, optional
        Positions (m, shape (n, 3)) -> rank of each particle (default: x-slabs).

    Attributes
    ----------
    outputs : tuple of str
        What every step requests (:func:`coupling_outputs` of the first client's scene).
    species : dict of str to list of str
        The :data:`SPECIES_OUTPUTS` requested -> their column names (solid species for
        ``conversion``, species for ``c_mean``); each is a DEM array of shape
        (n, columns). Empty in a heat scene.
    history : History
        The records.
    removed : list of dict
        Per removal: ``ids``, ``time`` (s), ``server_time`` (the particles' time on the
        server when removed, s), ``t_insert`` (s) and ``stepped`` (s integrated).
    timing : dict of str to float
        Wall time (s) in the DEM, in client round trips, and solving on the server.

    """

    def __init__(
        self,
        dem: MockDEM,
        clients: Sequence[Client],
        couple_every: int,
        *,
        rank_of: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        if couple_every < 1:
            raise ValueError(f"couple_every must be >= 1, got {couple_every}")
        if not clients:
            raise ValueError("at least one client connection is needed")
        self.dem = dem
        self.clients = list(clients)
        self.couple_every = int(couple_every)
        self.rank_of = rank_of or slab_ranks(len(self.clients), dem.box.size[0])
        scene = self.clients[0].scene or {}
        self.outputs = coupling_outputs(scene)
        self.species = {
            name: [str(s) for s in scene[names]]
            for name, names in SPECIES_OUTPUTS.items()
            if name in self.outputs
        }
        for name, default, dtype in (
            ("T_mean", np.nan, float),
            ("T_centre", np.nan, float),
            ("energy", np.nan, float),
            ("t_server", np.nan, float),
            ("stepped", 0.0, float),
            ("rank", -1, np.int64),
        ):
            dem.register(name, default, dtype)
        for name, columns in self.species.items():
            dem.register(name, np.nan, float, shape=(len(columns),))
        self.history = History()
        self.removed: list[dict[str, np.ndarray | float]] = []
        self.timing = {"dem": 0.0, "client": 0.0, "server_solve": 0.0}
        self._totals = dict.fromkeys(
            (
                "energy_added",
                "energy_removed",
                "heat_convective",
                "heat_contact",
                "heat_contact_abs",
                "heat_reaction",
                "migrations",
            ),
            0.0,
        )
        self._since_coupling = 0
        self._started = False

    # -- driving -------------------------------------------------------------------
    def start(self) -> None:
        """Add the DEM's present particles to the server and record the first row."""
        if self._started:
            raise RuntimeError("the coupling has already started")
        self._started = True
        self.dem.pop_events()  # the present particles are added below, once
        d = self.dem
        if d.n:
            self._on_insert(
                ParticleBatch(
                    "insert",
                    d.time,
                    d.ids.copy(),
                    {k: d.array(k).copy() for k in ("x", "radius", "T", "t_insert")},
                )
            )
        self._record()

    def run(
        self,
        n_steps: int,
        progress: TextIO | None = None,
        after_coupling: Callable[[Coupling], None] | None = None,
    ) -> History:
        """Run ``n_steps`` DEM steps, coupling every ``couple_every`` and at the end.

        Parameters
        ----------
        n_steps : int
            DEM steps.
        progress : file, optional
            Where the progress bar goes (``None``: no bar).
        after_coupling : callable, optional
            Called with this coupling after every coupling step (and once at the start),
            e.g. to write output frames.

        """
        if not self._started:
            self.start()
            if after_coupling is not None:
                after_coupling(self)
        bar = Progress(-(-n_steps // self.couple_every), "mock-dem", progress)
        done = 0
        for k in range(n_steps):
            self.step()
            if k == n_steps - 1 and self._since_coupling:
                self.couple()  # the remainder: a shorter last coupling step
            if self._since_coupling == 0:
                if after_coupling is not None:
                    after_coupling(self)
                done += 1
                bar.update(done, f"T_mean {self.history.last()['T_mean']:.1f} K")
        return self.history

    def step(self) -> None:
        """One DEM step; tells the server about insertions and removals; couples when due."""
        start = time.perf_counter()
        events = self.dem.step()
        self.timing["dem"] += time.perf_counter() - start
        for batch in events:
            (self._on_insert if batch.kind == "insert" else self._on_remove)(batch)
        self._since_coupling += 1
        if self._since_coupling == self.couple_every:
            self.couple()

    def couple(self) -> None:
        """One coupling step: every rank advances its particles to the DEM time."""
        d = self.dem
        t_c = d.time
        ranks = self.rank_of(d.x) if d.n else np.zeros(0, np.int64)
        old = d.array("rank")
        self._totals["migrations"] += int(((old >= 0) & (old != ranks)).sum())
        old[:] = ranks
        t_server = d.array("t_server")
        started = []  # every rank sends first (as MPI ranks would, at once) ...
        for r, client in enumerate(self.clients):
            own = np.flatnonzero(ranks == r)
            for t_s in np.unique(t_server[own]):
                rows = own[t_server[own] == t_s]
                if t_c - t_s <= 0:
                    continue
                started.append(
                    (
                        rows,
                        t_s,
                        self._start(
                            client,
                            d.ids[rows],
                            t_s,
                            t_c - t_s,
                            d.heat[rows],
                            d.T_fluid[rows],
                            d.h_fluid[rows],
                        ),
                    )
                )
        for rows, t_s, step in started:  # ... then takes its outputs
            out = self._finish(step)
            d.T[rows] = out["T_surface"]
            for name in ("T_mean", "T_centre", "energy", *self.species):
                d.array(name)[rows] = out[name]
            d.heat[rows] = 0.0
            t_server[rows] = t_c
            d.array("stepped")[rows] += t_c - t_s
        self._since_coupling = 0
        self._record()

    # -- membership ----------------------------------------------------------------
    def _on_insert(self, batch: ParticleBatch) -> None:
        ranks = self.rank_of(batch.data["x"])
        energy = 0.0
        initial = {
            name: np.full((batch.ids.size, len(cols)), np.nan)
            for name, cols in self.species.items()
        }
        for r, client in enumerate(self.clients):
            sel = ranks == r
            if not sel.any():
                continue
            ids = batch.ids[sel]
            start = time.perf_counter()
            client.add(ids, batch.data["radius"][sel], batch.data["T"][sel], time=batch.time)
            got = client.get(ids, ["energy", *self.species])
            self.timing["client"] += time.perf_counter() - start
            energy += float(got["energy"].sum())
            for name, values in initial.items():
                values[sel] = got[name]
        self._totals["energy_added"] += energy
        self._record_inserted(batch, ranks, initial)

    def _record_inserted(
        self, batch: ParticleBatch, ranks: np.ndarray, initial: dict[str, np.ndarray]
    ) -> None:
        """Server time, rank and initial outputs of the inserted particles still in the DEM."""
        present = np.isin(batch.ids, self.dem.ids)
        if present.any():
            rows = self.dem.rows(batch.ids[present])
            self.dem.array("t_server")[rows] = batch.time
            self.dem.array("rank")[rows] = ranks[present]
            for name, values in initial.items():
                self.dem.array(name)[rows] = values[present]

    def _on_remove(self, batch: ParticleBatch) -> None:
        data = batch.data
        t_server = np.where(np.isnan(data["t_server"]), data["t_insert"], data["t_server"])
        ranks = self.rank_of(data["x"])
        stepped = data["stepped"].copy()
        server_time = t_server.copy()
        energy = 0.0
        for r, client in enumerate(self.clients):
            own = np.flatnonzero(ranks == r)
            for t_s in np.unique(t_server[own]):
                rows = own[t_server[own] == t_s]
                ids = batch.ids[rows]
                dt = batch.time - t_s
                if dt > 0:
                    out = self._advance(
                        client,
                        ids,
                        t_s,
                        dt,
                        data["heat"][rows],
                        data["T_fluid"][rows],
                        data["h_fluid"][rows],
                    )
                    stepped[rows] += dt
                    server_time[rows] = t_s + dt
                else:
                    out = client.get(ids, ["energy"])
                energy += float(out["energy"].sum())
                start = time.perf_counter()
                client.remove(ids)
                self.timing["client"] += time.perf_counter() - start
        self._totals["energy_removed"] += energy
        self.removed.append(
            {
                "ids": batch.ids,
                "time": batch.time,
                "server_time": server_time,
                "t_insert": data["t_insert"],
                "stepped": stepped,
            }
        )

    # -- one server step -------------------------------------------------------------
    def _advance(
        self,
        client: Client,
        ids: np.ndarray,
        t: float,
        dt: float,
        heat: np.ndarray,
        T_fluid: np.ndarray,
        h_fluid: np.ndarray,
    ) -> dict[str, np.ndarray]:
        """Step ``ids`` on the server from ``t`` by ``dt`` with the mean contact flow."""
        return self._finish(self._start(client, ids, t, dt, heat, T_fluid, h_fluid))

    def _start(
        self,
        client: Client,
        ids: np.ndarray,
        t: float,
        dt: float,
        heat: np.ndarray,
        T_fluid: np.ndarray,
        h_fluid: np.ndarray,
    ) -> tuple:
        """Send the step of :meth:`_advance`; :meth:`_finish` takes its outputs."""
        q_contact = heat / dt
        start = time.perf_counter()
        pending = client.step_start(
            t, dt, ids, outputs=self.outputs, T_fluid=T_fluid, h_fluid=h_fluid, Q_contact=q_contact
        )
        self.timing["client"] += time.perf_counter() - start
        return pending, t, dt, q_contact

    def _finish(self, step: tuple) -> dict[str, np.ndarray]:
        """The outputs of a step :meth:`_start` sent; its heat goes into the totals."""
        pending, t, dt, q_contact = step
        start = time.perf_counter()
        out = pending.result()
        self.timing["client"] += time.perf_counter() - start
        self.timing["server_solve"] += float(pending.info.get("solve_time", 0.0))
        if out["failed_ids"].size:
            raise RuntimeError(
                f"the server failed to integrate particles "
                f"{out['failed_ids'][:10].tolist()} from t = {t} s"
            )
        tot = self._totals
        tot["heat_convective"] += float(((out["Q_surface"] - q_contact) * dt).sum())
        tot["heat_contact"] += float((q_contact * dt).sum())
        tot["heat_contact_abs"] += float(np.abs(q_contact * dt).sum())
        if "Q_reaction" in out:
            tot["heat_reaction"] += float((out["Q_reaction"] * dt).sum())
        return out

    def _record(self) -> None:
        d = self.dem
        known = ~np.isnan(d.array("energy"))
        mean = (lambda a: float(a.mean())) if d.n else (lambda a: float("nan"))
        # particles not yet stepped hold their initial uniform temperature T
        T_mean = np.where(np.isnan(d.array("T_mean")), d.T, d.array("T_mean"))
        T_centre = np.where(np.isnan(d.array("T_centre")), d.T, d.array("T_centre"))
        energy = float(d.array("energy")[known].sum()) + self._unstepped_energy(~known)
        self.history.append(
            time=d.time,
            particles=d.n,
            energy=energy,
            T_mean=mean(T_mean),
            T_surface=mean(d.T),
            T_centre=mean(T_centre),
            **self._totals,
        )

    def _unstepped_energy(self, mask: np.ndarray) -> float:
        """Stored energy of particles never stepped yet (asked from the server), J."""
        if not mask.any():
            return 0.0
        d = self.dem
        ids, ranks = d.ids[mask], d.array("rank")[mask]
        total = 0.0
        for r, client in enumerate(self.clients):
            sel = ranks == r
            if sel.any():
                total += float(client.get(ids[sel], ["energy"])["energy"].sum())
        return total
