"""One logical server over K shards: the parts that need neither MPI nor sockets.

A sharded server (``mpirun -np K parscale serve``, :mod:`parscale.server.mpi_shards`) is K
processes ("shards"), each holding a share of the particles in its own
:class:`~parscale.server.system.ParticleSystem` and serving its own ZeroMQ endpoint.
This module holds what they agree on, free of transport:

* :func:`shard_endpoint`, the rule that turns ``--bind`` into each rank's endpoint;
* :class:`OwnerDirectory`, the table of which shard holds each particle: the entry of
  id ``i`` lives on its *home* shard ``i % K`` (:func:`home_of`), so a look-up is one
  message to a known rank, and the home serialises competing claims of the same id;
* :func:`take_particles` / :func:`put_particles`, the whole per-particle state of some
  particles out of one system and into another (what migrates between shards);
* :func:`merge_states` and :func:`restore_share`, how the parts of a checkpoint
  written by K shards are dealt out to K' shards;
* :func:`client_plan`, which clients' requests a busy shard hands to an idle one, from
  the measured work of each;
* :func:`merge_stats`, ``stats`` of the whole job from the shards' own.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.mpi_env import WORLD_SIZE_VARIABLES, mpi_world_size  # noqa: F401
from parscale.server.records import SystemState
from parscale.server.store import as_id_array
from parscale.server.system import ParticleSystem

_TCP = re.compile(r"tcp://(?P<host>\[[^\]]+\]|[^:/]+):(?P<port>\d+|\*)\Z")


def shard_endpoint(bind: str, rank: int) -> str:
    """The endpoint shard ``rank`` binds for the job's ``--bind``.

    ``tcp://HOST:PORT`` -> ``tcp://HOST:(PORT + rank)`` (``PORT = *``: every shard an
    ephemeral port of its own); ``ipc://PATH`` -> ``ipc://PATH.RANK``. The shards'
    actual endpoints are collected after binding and returned by ``hello``.

    Raises
    ------
    ParscaleError
        CONFIG, field ``--bind``, for another transport or a port beyond 65535.

    """
    if bind.startswith("ipc://"):
        return f"{bind}.{rank}"
    match = _TCP.match(bind)
    if match is None:
        raise ParscaleError(
            ErrorCode.CONFIG,
            f"a sharded server binds tcp://HOST:PORT or ipc://PATH, got {bind!r}",
            "--bind",
        )
    if match["port"] == "*":
        return bind
    port = int(match["port"]) + rank
    if port > 65535:
        raise ParscaleError(
            ErrorCode.CONFIG,
            f"shard {rank} would bind port {port} (PORT + rank) beyond 65535; choose a lower PORT",
            "--bind",
        )
    return f"tcp://{match['host']}:{port}"


def home_of(ids: np.ndarray, shards: int) -> np.ndarray:
    """Home shard of each id: the one that keeps its directory entry (``id mod K``)."""
    return np.mod(ids, shards)


class OwnerDirectory:
    """Which shard holds each particle whose home is this shard.

    Sorted arrays of ids and owners: every operation is a vectorised search, no
    Python loop over particles. Owner ``-1`` in a look-up means "no such particle".
    """

    def __init__(self) -> None:
        self.ids = np.zeros(0, np.int64)
        self.owner = np.zeros(0, np.int64)

    def __len__(self) -> int:
        return int(self.ids.size)

    def _find(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        pos = np.searchsorted(self.ids, ids)
        found = np.zeros(ids.size, bool)
        inside = pos < self.ids.size
        found[inside] = self.ids[pos[inside]] == ids[inside]
        return pos, found

    def lookup(self, ids: np.ndarray) -> np.ndarray:
        """Owner rank of each id (-1: not registered)."""
        ids = as_id_array(ids)
        pos, found = self._find(ids)
        out = np.full(ids.size, -1, np.int64)
        out[found] = self.owner[pos[found]]
        return out

    def claim(self, ids: np.ndarray, owner: int) -> np.ndarray:
        """Make ``owner`` the holder of the registered ``ids``; returns the previous owners.

        Ids not registered are left alone (previous owner -1).
        """
        ids = as_id_array(ids)
        pos, found = self._find(ids)
        before = np.full(ids.size, -1, np.int64)
        before[found] = self.owner[pos[found]]
        self.owner[pos[found]] = owner
        return before

    def register(self, ids: np.ndarray, owner: int) -> np.ndarray:
        """Register new ids held by ``owner``; returns the ids already present.

        All or nothing: if any id is present, none is registered.
        """
        ids = as_id_array(ids)
        _, found = self._find(ids)
        if found.any():
            return ids[found]
        merged = np.concatenate([self.ids, ids])
        order = np.argsort(merged, kind="stable")
        self.ids = merged[order]
        self.owner = np.concatenate([self.owner, np.full(ids.size, owner, np.int64)])[order]
        return ids[:0]

    def drop(self, ids: np.ndarray) -> None:
        """Forget the given ids (those not registered are ignored)."""
        ids = as_id_array(ids)
        pos, found = self._find(ids)
        keep = np.ones(self.ids.size, bool)
        keep[pos[found]] = False
        self.ids, self.owner = self.ids[keep], self.owner[keep]

    def counts(self, shards: int) -> np.ndarray:
        """Particles registered per owner rank, shape (shards,)."""
        return np.bincount(self.owner, minlength=shards)


# -- moving particles between systems ---------------------------------------------------


def take_particles(system: ParticleSystem, ids: np.ndarray) -> SystemState:
    """Remove ``ids`` from ``system`` and return their whole state (in the order of ids).

    Everything a particle carries moves: radius, own time, nodes, held boundary values,
    last ``Q_surface``, every per-particle array of the scene (concentrations, the
    integrator's per-particle hints and ledgers) and its modal state (the exact
    propagator's ``z`` and class key, ``modal``), so that it steps on bit for bit. The
    integrator's memory of classes is the system's own and stays (it steers speed, not
    results: a class built alone is bit-equal to the same class built in a batch).
    """
    system.finish_step()
    ids = as_id_array(ids)
    store = system.store
    rows = store.rows(ids)
    modal = store.take_modal(rows)  # (first: the nodes below are then current)
    state = SystemState(
        ids=ids.copy(),
        radius=store.radius[rows],
        time=store.time[rows],
        T=store.T[rows],
        Q_surface=store.Q_surface[rows],
        boundary={name: store.boundary(name)[rows] for name in store.boundary_names},
        integrator=system.integrator.name,
        extras={name: store.extra(name)[rows] for name in store.extra_names},
        modal=modal,
    )
    store.remove(ids)
    return state


def put_particles(system: ParticleSystem, state: SystemState) -> None:
    """Add the particles of ``state`` (from :func:`take_particles` of the same scene).

    Raises
    ------
    ParscaleError
        DUPLICATE_ID (nothing added) if ``system`` holds one of the ids already.

    """
    ids = as_id_array(state.ids)
    if ids.size == 0:
        return
    system.add(ids, state.radius, np.asarray(state.T), state.time)
    store = system.store
    rows = store.rows(ids)
    store.Q_surface[rows] = state.Q_surface
    for name, values in state.boundary.items():
        store.boundary(name)[rows] = values
    for name, values in state.extras.items():
        store.extra(name)[rows] = values
    if state.modal:
        store.put_modal(rows, **state.modal)


def state_arrays(state: SystemState) -> dict[str, np.ndarray]:
    """The per-particle arrays of ``state`` by flat name (``boundary.X``, ``state.X``, ...).

    ``modal.X`` for the modal state of moved particles.
    """
    return {
        "ids": state.ids,
        "radius": state.radius,
        "time": state.time,
        "T": state.T,
        "Q_surface": state.Q_surface,
        **{f"boundary.{k}": v for k, v in state.boundary.items()},
        **{f"state.{k}": v for k, v in state.extras.items()},
        **{f"modal.{k}": v for k, v in state.modal.items()},
    }


def state_from_arrays(arrays: Mapping[str, np.ndarray], integrator: str) -> SystemState:
    """Inverse of :func:`state_arrays`."""
    return SystemState(
        ids=arrays["ids"],
        radius=arrays["radius"],
        time=arrays["time"],
        T=arrays["T"],
        Q_surface=arrays["Q_surface"],
        boundary={k[9:]: v for k, v in arrays.items() if k.startswith("boundary.")},
        integrator=integrator,
        extras={k[6:]: v for k, v in arrays.items() if k.startswith("state.")},
        modal={k[6:]: v for k, v in arrays.items() if k.startswith("modal.")},
    )


# -- checkpoints of the whole job ---------------------------------------------------------


def restore_share(parts: int, shards: int, rank: int) -> list[tuple[int, int, int]]:
    """Which rows of which checkpoint parts shard ``rank`` of ``shards`` restores.

    Returns ``(part, piece, pieces)`` triples: the ``piece``-th of ``pieces`` equal
    blocks of part ``part``'s rows. With at least as many parts as shards, shard ``r``
    takes the whole parts ``r, r + K, ...``; with fewer, the shards ``j, j + P, ...``
    split part ``j`` into blocks. Every row goes to exactly one shard.
    """
    if parts >= shards:
        return [(p, 0, 1) for p in range(rank, parts, shards)]
    part = rank % parts
    sharing = list(range(part, shards, parts))
    return [(part, sharing.index(rank), len(sharing))]


def slice_state(state: SystemState, piece: int, pieces: int) -> SystemState:
    """The ``piece``-th of ``pieces`` contiguous row blocks of ``state``."""
    n = state.ids.size
    lo, hi = n * piece // pieces, n * (piece + 1) // pieces
    arrays = {k: v[lo:hi] for k, v in state_arrays(state).items()}
    out = state_from_arrays(arrays, state.integrator)
    out.integrator_state = dict(state.integrator_state)
    out.counters = dict(state.counters) if piece == 0 else {}
    return out


def merge_states(states: Sequence[SystemState]) -> SystemState:
    """One state holding the particles of all ``states`` (in order), counters summed.

    The integrator memory is that of the first state (it steers speed only).
    """
    first = states[0]
    arrays = {k: np.concatenate([state_arrays(s)[k] for s in states]) for k in state_arrays(first)}
    out = state_from_arrays(arrays, first.integrator)
    out.integrator_state = dict(first.integrator_state)
    out.counters = merge_counters([s.counters for s in states])
    return out


def merge_counters(counters: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Sum ``steps``, ``particle_steps`` and the ``methods`` / ``integrator_totals`` maps."""
    out: dict[str, Any] = {"steps": 0, "particle_steps": 0, "methods": {}, "integrator_totals": {}}
    for c in counters:
        out["steps"] += int(c.get("steps", 0))
        out["particle_steps"] += int(c.get("particle_steps", 0))
        for key in ("methods", "integrator_totals"):
            for name, value in c.get(key, {}).items():
                out[key][name] = out[key].get(name, 0) + int(value)
    return out


# -- load balance -------------------------------------------------------------------------


@dataclass(frozen=True)
class Move:
    """A client's requests go from shard ``source`` to shard ``target``.

    ``client`` is ``"ORIGIN:ROUTING_ID_HEX"``, ``work`` what its requests cost (s).
    """

    client: str
    source: int
    target: int
    work: float


def client_plan(work: Sequence[Mapping[str, float]], tolerance: float = 0.1) -> list[Move]:
    """Which clients' requests to serve elsewhere so that the shards' work evens out.

    Parameters
    ----------
    work : sequence of mapping of str to float
        Per shard (in rank order): the integration time (s) each client's requests
        cost there since the last balance, keyed ``"ORIGIN:ROUTING_ID_HEX"`` (ORIGIN: the
        shard the client is connected to).
    tolerance : float
        A move must lower the larger load of the two shards by at least this fraction.

    Greedy: the most loaded shard hands the least loaded one the client whose work is
    closest to half their difference, while that lowers the larger of the two loads by
    ``tolerance`` or more.
    Whole clients move, never part of a request: a request is one batch, and results
    depend on the batch (a CVODE batch is one ODE system), so a moved client's results
    stay bit for bit those of one server.
    """
    load = np.array([float(sum(w.values())) for w in work])
    pool = [dict(w) for w in work]
    mean = float(load.mean()) if load.size else 0.0
    moves: list[Move] = []
    if mean <= 0.0:
        return moves
    for _ in range(sum(len(w) for w in pool)):
        s, t = int(np.argmax(load)), int(np.argmin(load))
        gap = load[s] - load[t]
        best = min(
            ((abs(gap / 2 - w), key, w) for key, w in pool[s].items() if w > 0.0),
            default=None,
        )
        if best is None:
            break
        _, key, w = best
        if max(load[s] - w, load[t] + w) > (1.0 - tolerance) * load[s]:
            break
        moves.append(Move(key, s, t, w))
        pool[t][key] = pool[s].pop(key)
        load[s] -= w
        load[t] += w
    return moves


# -- stats of the whole job ---------------------------------------------------------------

#: Counters of ``stats`` that add up over shards.
_SUMMED = (
    "particles",
    "steps",
    "particle_steps",
    "solve_time",
    "handle_time",
    "socket_time",
    "transport_time",
    "deferred_steps",
    "deferred_time",
    "cache_hits",
)
#: Maps of counters that add up key by key.
_SUMMED_MAPS = ("methods", "counters", "requests", "errors")


def merge_stats(per_shard: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``stats`` of the job: the first shard's reply, its counters summed over all shards.

    ``clients`` lists every shard's clients; ``shards`` holds each shard's own reply
    (with its rank) for the counters that do not add up.
    """
    out = dict(per_shard[0])
    for key in _SUMMED:
        if key in out:
            out[key] = type(out[key])(sum(s.get(key, 0) for s in per_shard))
    for key in _SUMMED_MAPS:
        merged: dict[str, Any] = {}
        for s in per_shard:
            for name, value in s.get(key, {}).items():
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    merged[name] = merged.get(name, 0) + value
        out[key] = merged
    out["clients"] = [c for s in per_shard for c in s.get("clients", [])]
    out["shards"] = list(per_shard)
    out.pop("accuracy", None)  # bounds of shards do not add up; each shard's is in shards
    return out
