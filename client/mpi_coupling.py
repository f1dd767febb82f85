"""The mock DEM under ``mpirun -np P``: P processes, each one DEM rank with its own client.

:class:`MPICoupling` is :class:`~parscale.client.coupling.Coupling` for one process of P.
Every process runs the same mock DEM (same seed: the mechanics are replicated, cheap) and
owns the particles of its rank (its x-slab by default) at each coupling step: it adds,
steps and removes only those, through its own connection (to its own shard of a sharded
server, ``parscale.client.shards``), and the processes then exchange what the DEM needs
from the others (surface temperatures and the per-particle outputs) with ``MPI_Allgatherv``.
The energy books are summed over the processes with ``MPI_Allreduce`` at each record.

The coupling is step for step the one of a single process with P connections, so its
results are that run's, bit for bit, except the books' sums (summed per process first).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from parscale.client.client import Client
from parscale.client.coupling import Coupling, ParticleBatch, slab_ranks
from parscale.client.mock_dem import MockDEM

#: Books summed over the processes (``migrations`` is the same on every process).
SUMMED = (
    "energy_added",
    "energy_removed",
    "heat_convective",
    "heat_contact",
    "heat_contact_abs",
    "heat_reaction",
)


class MPICoupling(Coupling):
    """Couple this process's DEM rank (``comm``'s rank) to a server.

    Parameters
    ----------
    dem : MockDEM
        This process's copy of the (replicated) DEM.
    client : Client
        This rank's connection.
    couple_every : int
        DEM steps per coupling step.
    comm : mpi4py.MPI.Intracomm
        The DEM's communicator: one process per rank.
    rank_of : callable, optional
        Positions (m, shape (n, 3)) -> rank of each particle (default: x-slabs).

    """

    def __init__(
        self,
        dem: MockDEM,
        client: Client,
        couple_every: int,
        comm,
        *,
        rank_of: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.comm = comm
        self.rank, self.size = comm.Get_rank(), comm.Get_size()
        super().__init__(
            dem,
            [client] * self.size,
            couple_every,
            rank_of=rank_of or slab_ranks(self.size, dem.box.size[0]),
        )
        self.client = client

    # -- exchanging rows between the processes ------------------------------------------
    def _allgather(self, table: np.ndarray) -> np.ndarray:
        """Every process's rows of ``table`` (k, c) float64, in rank order."""
        from mpi4py import MPI

        table = np.ascontiguousarray(table, dtype=np.float64)
        counts = np.zeros(self.size, np.int64)
        self.comm.Allgather(np.array([table.size], np.int64), counts)
        out = np.empty(int(counts.sum()))
        displs = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.comm.Allgatherv(table.ravel(), [out, counts, displs, MPI.DOUBLE])
        return out.reshape(-1, table.shape[1])

    def _columns(self) -> list[tuple[str, int]]:
        """The per-particle DEM arrays a step updates and their column counts."""
        return [
            ("T", 1),
            ("T_mean", 1),
            ("T_centre", 1),
            ("energy", 1),
            *((name, len(cols)) for name, cols in self.species.items()),
        ]

    # -- a coupling step ---------------------------------------------------------------
    def couple(self) -> None:
        """One coupling step: this rank advances its particles, then all share the results."""
        d = self.dem
        t_c = d.time
        ranks = self.rank_of(d.x) if d.n else np.zeros(0, np.int64)
        old = d.array("rank")
        self._totals["migrations"] += int(((old >= 0) & (old != ranks)).sum())
        old[:] = ranks
        t_server = d.array("t_server")
        own = np.flatnonzero(ranks == self.rank)
        started = []
        for t_s in np.unique(t_server[own]):
            rows = own[t_server[own] == t_s]
            if t_c - t_s > 0:
                started.append((rows, t_s, self._start(
                    self.client, d.ids[rows], t_s, t_c - t_s, d.heat[rows], d.T_fluid[rows],
                    d.h_fluid[rows],
                )))  # fmt: skip
        columns = self._columns()
        parts = []
        for rows, t_s, step in started:
            out = self._finish(step)
            values = [out["T_surface" if name == "T" else name] for name, _ in columns]
            parts.append(
                np.column_stack(
                    [rows, np.full(rows.size, t_s), *(v.reshape(rows.size, -1) for v in values)]
                )
            )
        width = 2 + sum(c for _, c in columns)
        shared = self._allgather(np.vstack(parts) if parts else np.zeros((0, width)))
        rows, t_s = shared[:, 0].astype(np.int64), shared[:, 1]
        at = 2
        for name, cols in columns:
            block = shared[:, at : at + cols]
            d.array(name)[rows] = block[:, 0] if cols == 1 and name in ("T", *_SCALARS) else block
            at += cols
        d.heat[rows] = 0.0
        t_server[rows] = t_c
        d.array("stepped")[rows] += t_c - t_s
        self._since_coupling = 0
        self._record()

    # -- membership ----------------------------------------------------------------------
    def _on_insert(self, batch: ParticleBatch) -> None:
        ranks = self.rank_of(batch.data["x"])
        sel = np.flatnonzero(ranks == self.rank)
        width = 1 + sum(len(cols) for cols in self.species.values())
        mine = np.zeros((sel.size, width))
        mine[:, 0] = sel
        if sel.size:
            ids = batch.ids[sel]
            self.client.add(ids, batch.data["radius"][sel], batch.data["T"][sel], time=batch.time)
            got = self.client.get(ids, ["energy", *self.species])
            self._totals["energy_added"] += float(got["energy"].sum())
            at = 1
            for name, cols in self.species.items():
                mine[:, at : at + len(cols)] = got[name].reshape(sel.size, -1)
                at += len(cols)
        shared = self._allgather(mine)
        index = shared[:, 0].astype(np.int64)
        initial = {}
        at = 1
        for name, cols in self.species.items():
            values = np.full((batch.ids.size, len(cols)), np.nan)
            values[index] = shared[:, at : at + len(cols)]
            initial[name] = values
            at += len(cols)
        self._record_inserted(batch, ranks, initial)

    def _on_remove(self, batch: ParticleBatch) -> None:
        data = batch.data
        t_server = np.where(np.isnan(data["t_server"]), data["t_insert"], data["t_server"])
        ranks = self.rank_of(data["x"])
        own = np.flatnonzero(ranks == self.rank)
        stepped = data["stepped"].copy()
        server_time = t_server.copy()
        for t_s in np.unique(t_server[own]):
            rows = own[t_server[own] == t_s]
            ids = batch.ids[rows]
            dt = batch.time - t_s
            if dt > 0:
                out = self._advance(
                    self.client, ids, t_s, dt, data["heat"][rows], data["T_fluid"][rows],
                    data["h_fluid"][rows],
                )  # fmt: skip
                stepped[rows] += dt
                server_time[rows] = t_s + dt
            else:
                out = self.client.get(ids, ["energy"])
            self._totals["energy_removed"] += float(out["energy"].sum())
            self.client.remove(ids)
        shared = self._allgather(np.column_stack([own, stepped[own], server_time[own]]))
        index = shared[:, 0].astype(np.int64)
        stepped[index], server_time[index] = shared[:, 1], shared[:, 2]
        self.removed.append(
            {
                "ids": batch.ids,
                "time": batch.time,
                "server_time": server_time,
                "t_insert": data["t_insert"],
                "stepped": stepped,
            }
        )

    # -- records -------------------------------------------------------------------------
    def _record(self) -> None:
        from mpi4py import MPI

        partial = np.array([self._totals[k] for k in SUMMED])
        total = np.zeros_like(partial)
        self.comm.Allreduce(partial, total, op=MPI.SUM)
        self._totals.update(zip(SUMMED, total.tolist(), strict=True))
        try:
            super()._record()
        finally:
            self._totals.update(zip(SUMMED, partial.tolist(), strict=True))

    def _unstepped_energy(self, mask: np.ndarray) -> float:
        from mpi4py import MPI

        d = self.dem
        sel = mask & (d.array("rank") == self.rank)
        mine = float(self.client.get(d.ids[sel], ["energy"])["energy"].sum()) if sel.any() else 0.0
        total = np.zeros(1)
        self.comm.Allreduce(np.array([mine]), total, op=MPI.SUM)
        return float(total[0])


#: DEM arrays of one value per particle among the exchanged columns.
_SCALARS = ("T_mean", "T_centre", "energy")
