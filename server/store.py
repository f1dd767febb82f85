"""Particle store: struct-of-arrays state keyed by global particle id.

All per-particle data live in contiguous arrays with spare capacity; row ``k``
of every array belongs to the same particle. Insertion appends; removal moves
the last rows into the holes, so rows stay dense. Every particle carries its
own time. The id -> row map is a sorted index rebuilt lazily after a change,
so look-ups are vectorised (no Python loop over particles); the rows of the
last large look-up are remembered. Row order is internal: the system may
permute rows (:meth:`ParticleStore.permute`) to keep particles stepped together
adjacent.

The state of a particle may instead live in an integrator's modal coordinates (the
exact propagator's, :meth:`ParticleStore.enter_modal`), row by row: a row in the modal
state holds ``z`` and the key of the class whose basis it is expressed in; its node
temperatures are computed when :attr:`ParticleStore.T` is read, read-only. Whoever
writes node temperatures asks for :meth:`ParticleStore.T_for_update` of those rows,
which leave the modal state (the others keep it). Adding, removing and permuting rows
and moving particles to another store (:meth:`ParticleStore.take_modal`,
:meth:`ParticleStore.put_modal`) keep every other row's modal state as it is, so a
particle's results depend only on what happened to it, not on its neighbours in the
store: a particle moved between shards steps bit for bit as if it had stayed.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numba
import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.server.passes import chunk_rows, chunks, light, light_jit
from parscale.server.validation import row_block


@light_jit
def _count_differing(a, b):  # pragma: no cover - compiled
    """How many entries of the int64 arrays ``a`` and ``b`` (same length) differ."""
    rows = a.shape[0]
    differ = 0
    for chunk in numba.prange(chunks(rows)):
        lo, hi = chunk_rows(chunk, rows)
        part = 0
        for i in range(lo, hi):
            part += 1 if a[i] != b[i] else 0
        differ += part
    return differ


@light_jit
def _mark_stepped(changed, surfaces, centres, surface, centre):  # pragma: no cover - compiled
    """``changed[:] = True``, ``surfaces[:] = surface``, ``centres[:] = centre``."""
    rows = changed.shape[0]
    for chunk in numba.prange(chunks(rows)):
        a, b = chunk_rows(chunk, rows)
        for i in range(a, b):
            changed[i] = True
            surfaces[i] = surface[i]
            centres[i] = centre[i]


def _equal_ids(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether the int64 arrays ``a`` and ``b`` (same length) are equal: one pass."""
    return light(_count_differing, a.shape[0], a, b) == 0


def as_id_array(ids, field: str = "ids") -> np.ndarray:
    """Return ``ids`` as a 1-D int64 array, refusing non-integers (duplicates: see rows)."""
    arr = np.asarray(ids)
    if arr.ndim != 1:
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH, f"expected a 1-D array of ids, got shape {arr.shape}", field
        )
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        raise ParscaleError(
            ErrorCode.SHAPE_MISMATCH, f"expected integer ids, got dtype {arr.dtype}", field
        )
    return arr.astype(np.int64, copy=False)


def check_unique(ids: np.ndarray, field: str = "ids") -> None:
    """Raise DUPLICATE_ID naming every id that occurs more than once."""
    if ids.size > 1:
        s = np.sort(ids)
        dup = s[1:][s[1:] == s[:-1]]
        if dup.size:
            raise ParscaleError(ErrorCode.DUPLICATE_ID, "ids must be unique", field, np.unique(dup))


#: Look-ups of at least this many ids are remembered until the next change of the rows.
LOOKUP_CACHE_MIN = 64
#: Row capacities that are multiples of this are padded by ``CAPACITY_PAD`` rows: the
#: node-major state's column stride would be a multiple of 2 or 4 KiB, so the rows of a
#: propagator product would share cache sets and the product slows down (the exact step's
#: scaling rows in ``bench/bench_heat.py``). Doubling from 64, as a store filled by many
#: small adds does, hits them all.
ALIASING_ROWS = 256
CAPACITY_PAD = 64


def padded_capacity(rows: int) -> int:
    """``rows``, or ``rows + CAPACITY_PAD`` if it is a multiple of ``ALIASING_ROWS``."""
    return rows + CAPACITY_PAD if rows % ALIASING_ROWS == 0 else rows


class ParticleStore:
    """Dense per-particle arrays.

    Parameters
    ----------
    n_nodes : int
        Radial nodes per particle (M).
    boundary_defaults : mapping of str to float or ndarray
        Boundary fields held per particle and the value a new particle starts with
        (an array of shape (G,) for per-species fields: one column per gas species).
    capacity : int
        Initial number of rows allocated.
    extras : mapping of str to (shape, default)
        Further per-particle arrays a scene needs (concentrations, reaction rates,
        step sizes, ...): the shape of one particle's entry and its initial value.
    """

    def __init__(
        self,
        n_nodes: int,
        boundary_defaults: Mapping[str, float | np.ndarray],
        capacity: int = 64,
        extras: Mapping[str, tuple[tuple[int, ...], float]] | None = None,
    ) -> None:
        self.n_nodes = int(n_nodes)
        self.boundary_defaults = {k: np.asarray(v, float) for k, v in boundary_defaults.items()}
        self.extra_defaults = {k: float(d) for k, (_, d) in (extras or {}).items()}
        #: shape of one particle's entry and default of each extra array
        self.extra_specs = {k: (tuple(shape), float(d)) for k, (shape, d) in (extras or {}).items()}
        self.n = 0
        self.version = 0  # bumped on every add/remove (row layout change)
        cap = padded_capacity(max(int(capacity), 1))
        self._ids = np.empty(cap, np.int64)
        self._radius = np.empty(cap)
        self._time = np.empty(cap)
        self._T = np.empty((cap, self.n_nodes), order="F")  # node-major (see ``T``)
        # the modal state (see enter_modal): rows of z and of the class key they are in
        self._z: np.ndarray | None = None
        self._z_key: np.ndarray | None = None
        self._z_inside: np.ndarray | None = None  # rows whose state is z (not their nodes)
        self._z_changed: np.ndarray | None = None  # rows stepped since their nodes were read
        self._z_edges: np.ndarray | None = None  # their surface and centre nodes as reported
        self._modal_owner: object | None = None
        self._to_nodes: Callable[..., None] | None = None
        self._nodes_stale = False
        self._held_modal = False  # some row may be in the modal state
        self._q_surface = np.zeros(cap)
        self._boundary = {k: np.empty((cap, *v.shape)) for k, v in self.boundary_defaults.items()}
        self._extras = {k: np.empty((cap, *shape)) for k, (shape, _) in (extras or {}).items()}
        self._sorted_ids: np.ndarray | None = None
        self._sorted_rows: np.ndarray | None = None
        self._last_lookup: tuple[np.ndarray, np.ndarray] | None = None
        self._arange: np.ndarray | None = None  # arange(n) (see _all_rows)

    # -- views ---------------------------------------------------------------
    @property
    def ids(self) -> np.ndarray:
        """Global ids, shape (n,)."""
        return self._ids[: self.n]

    @property
    def radius(self) -> np.ndarray:
        """Radii in m, shape (n,)."""
        return self._radius[: self.n]

    @property
    def time(self) -> np.ndarray:
        """Each particle's own time in s, shape (n,)."""
        return self._time[: self.n]

    @property
    def T(self) -> np.ndarray:
        """Node temperatures in K, shape (n, M), centre first (read-only in a modal state).

        Held node-major (Fortran order: each node's values of all particles are
        contiguous), so the surface and centre columns are contiguous. Rows in the modal
        state (:meth:`enter_modal`) are computed from it when first read after a step, and
        the view is read-only while any row is: write through :meth:`T_for_update`.
        """
        if self._nodes_stale:
            self._materialise()
        view = self._T[: self.n, : self.n_nodes]
        if self._held_modal:
            view.flags.writeable = False
        return view

    def T_for_update(self, rows: slice | np.ndarray | None = None) -> np.ndarray:
        """:attr:`T`, writable: ``rows`` (None: all) leave the modal state (write only those).

        The other rows keep their modal state, and with it their bits.
        """
        if rows is None:
            self.leave_modal()
        else:
            if self._nodes_stale:
                self._materialise()
            if self._z_inside is not None:
                self._z_inside[: self.n][rows] = False
        return self._T[: self.n, : self.n_nodes]

    def nodes_of(self, rows: slice | np.ndarray) -> np.ndarray:
        """The stored node temperatures of ``rows`` not in the modal state (K, (k, M)).

        No row is computed from its modal state: for the rows an integrator is about to
        project (:meth:`modal_state`'s ``inside`` unset), whose nodes are their state.
        """
        return self._T[: self.n, : self.n_nodes][rows]

    # -- the modal state -------------------------------------------------------------
    @property
    def modal_owner(self) -> object | None:
        """The integrator whose modal coordinates hold rows' states (None: none does)."""
        return self._modal_owner

    def enter_modal(self, owner: object, to_nodes: Callable[..., None]) -> None:
        """Let ``owner`` hold rows' states in its modal coordinates from now on.

        Rows enter one by one: the owner projects those of :meth:`modal_state`'s
        ``inside`` unset and sets it. ``to_nodes(z, key, T, rows)`` writes the node
        temperatures ``T`` (n, M) of the modal states ``z`` (n, M) in classes ``key``
        (n, 2) where ``rows`` (n,) is set, only those of rows that changed (the keys of
        the other rows may be anything). Rows that came in the modal state from another
        store (:meth:`put_modal`) keep it: every owner of a scene has the same bases.
        Another owner's modal state is left first (:meth:`leave_modal`).
        """
        if self._modal_owner is owner:
            return
        if self._modal_owner is not None:
            self.leave_modal()
        self._allocate_modal()
        self._modal_owner, self._to_nodes = owner, to_nodes
        self._held_modal = True

    def _allocate_modal(self) -> None:
        if self._z is not None:
            return
        cap = self._T.shape[0]
        self._z = np.empty((cap, self.n_nodes), order="F")  # mode-major (modal_columns)
        self._z_key = np.zeros((cap, 2), order="F")  # (columns contiguous)
        self._z_inside = np.zeros(cap, bool)
        self._z_changed = np.zeros(cap, bool)
        self._z_edges = np.empty((cap, 2), order="F")

    def modal_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The modal state (n, M), class keys (n, 2) and ``inside`` (n,) rows, as views.

        ``z`` and ``key`` are a row's state where ``inside`` is set; the owner sets it when
        it projects a row's node temperatures (:meth:`nodes_of`).
        """
        if self._modal_owner is None:
            raise ValueError("the store holds node temperatures, not a modal state")
        n = self.n
        return self._z[:n], self._z_key[:n], self._z_inside[:n]

    def modal_columns(self) -> np.ndarray:
        """The modal state mode-major, (M, capacity), C order (the same memory).

        Row ``i`` is :meth:`modal_state`'s column ``i``; columns past ``n`` are unused.
        """
        if self._modal_owner is None:
            raise ValueError("the store holds node temperatures, not a modal state")
        return self._z.T

    def modal_changed(
        self, rows: slice | np.ndarray, surface: np.ndarray, centre: np.ndarray
    ) -> None:
        """The modal states of ``rows`` were stepped: their nodes are computed when next read.

        ``surface`` and ``centre`` (K, per row) are the surface and centre nodes the step
        reported; the nodes read are these, bit for bit (the others from the modal state).
        """
        if self._modal_owner is None:
            raise ValueError("the store holds node temperatures, not a modal state")
        n = self.n
        if isinstance(rows, slice):  # (one block: one compiled pass)
            changed = self._z_changed[:n][rows]
            surfaces, centres = self._z_edges[:n, 0][rows], self._z_edges[:n, 1][rows]  # (F)
            light(_mark_stepped, changed.shape[0], changed, surfaces, centres, surface, centre)
        else:
            self._z_changed[:n][rows] = True
            self._z_edges[:n, 0][rows] = surface
            self._z_edges[:n, 1][rows] = centre
        self._nodes_stale = True

    def leave_modal(self) -> None:
        """Hold node temperatures again in every row (computed from the modal state)."""
        if self._nodes_stale:
            self._materialise()
        if self._z_inside is not None:
            self._z_inside[:] = False
        self._modal_owner = self._to_nodes = None
        self._held_modal = False

    def take_modal(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """The modal state of ``rows`` to move them to another store (:meth:`put_modal`).

        ``z`` (k, M), ``key`` (k, 2) and ``inside`` (k,) copies; empty if no row of the
        store is in a modal state. Their node temperatures are current after this.
        """
        if not self._held_modal:
            return {}
        if self._nodes_stale:
            self._materialise()
        n = self.n
        return {
            "z": self._z[:n][rows],
            "key": self._z_key[:n][rows],
            "inside": self._z_inside[:n][rows],
        }

    def put_modal(
        self, rows: np.ndarray, z: np.ndarray, key: np.ndarray, inside: np.ndarray
    ) -> None:
        """Give ``rows`` the modal state of :meth:`take_modal` (their nodes set already)."""
        inside = np.asarray(inside, bool)
        if not inside.any():
            return
        self._allocate_modal()
        n = self.n
        self._z[:n][rows] = z
        self._z_key[:n][rows] = key
        self._z_inside[:n][rows] = inside
        self._z_changed[:n][rows] = False
        self._held_modal = True

    def _materialise(self) -> None:
        n, changed = self.n, self._z_changed[: self.n]
        T = self._T[:n, : self.n_nodes]
        self._to_nodes(self._z[:n], self._z_key[:n], T, changed)
        rows = np.flatnonzero(changed)
        T[rows, -1], T[rows, 0] = self._z_edges[rows, 0], self._z_edges[rows, 1]
        changed[:] = False
        self._nodes_stale = False

    @property
    def Q_surface(self) -> np.ndarray:
        """Mean heat flow into each particle over its last step, W, shape (n,)."""
        return self._q_surface[: self.n]

    def boundary(self, name: str) -> np.ndarray:
        """Held boundary values of field ``name``, shape (n,)."""
        return self._boundary[name][: self.n]

    def extra(self, name: str) -> np.ndarray:
        """Per-particle array ``name`` declared in ``extras``, shape (n, ...)."""
        return self._extras[name][: self.n]

    @property
    def extra_names(self) -> tuple[str, ...]:
        """Names of the extra per-particle arrays."""
        return tuple(self._extras)

    @property
    def boundary_names(self) -> tuple[str, ...]:
        """Boundary fields the store holds."""
        return tuple(self._boundary)

    # -- id lookup -----------------------------------------------------------
    def rows(self, ids: np.ndarray, field: str = "ids") -> np.ndarray:
        """Rows of the given ids; raises UNKNOWN_ID or DUPLICATE_ID naming the offenders.

        The common case of a DEM client sending all ids in store order is O(n) with
        no sort; any other order costs one sorted look-up.
        """
        return self.lookup(ids, field)[0]

    def lookup(self, ids: np.ndarray, field: str = "ids") -> tuple[np.ndarray, slice | np.ndarray]:
        """:meth:`rows` and :func:`~parscale.server.validation.row_block` of them.

        All ids in store order (a DEM client's common case) are the block of all rows
        without looking at the rows again.
        """
        ids = np.asarray(ids, np.int64)
        n = self.n
        if ids.size == n and n and _equal_ids(ids, self.ids):
            return self._all_rows(), slice(0, n)
        rows = self._rows_of(ids, field)
        return rows, row_block(rows)

    def _all_rows(self) -> np.ndarray:
        """``arange(n)``, read-only, kept until the rows change."""
        rows = self._arange
        if rows is None or rows.size != self.n:
            rows = self._arange = np.arange(self.n)
            rows.flags.writeable = False
        return rows

    def _rows_of(self, ids: np.ndarray, field: str) -> np.ndarray:
        last = self._last_lookup
        if last is not None and last[0].shape == ids.shape and np.array_equal(last[0], ids):
            return last[1].copy()
        check_unique(ids, field)
        if self._sorted_ids is None:
            order = np.argsort(self.ids, kind="stable")
            self._sorted_ids, self._sorted_rows = self.ids[order], order
        pos = np.searchsorted(self._sorted_ids, ids)
        pos_c = np.minimum(pos, max(self.n - 1, 0))
        found = (
            (pos < self.n) & (self._sorted_ids[pos_c] == ids)
            if self.n
            else np.zeros(ids.size, bool)
        )
        if not found.all():
            raise ParscaleError(
                ErrorCode.UNKNOWN_ID, "no particle with these ids", field, ids[~found]
            )
        rows = self._sorted_rows[pos_c]
        if ids.size >= LOOKUP_CACHE_MIN:  # a DEM rank sends the same ids step after step
            self._last_lookup = (ids.copy(), rows.copy())
        return rows

    def contains(self, ids: np.ndarray) -> np.ndarray:
        """Boolean mask: which of ``ids`` are held."""
        ids = np.asarray(ids, np.int64)
        if self.n == 0:
            return np.zeros(ids.size, bool)
        s = np.sort(self.ids)
        pos = np.minimum(np.searchsorted(s, ids), self.n - 1)
        return s[pos] == ids

    # -- changes -------------------------------------------------------------
    def add(
        self, ids: np.ndarray, radius: np.ndarray, T: np.ndarray, time: np.ndarray
    ) -> np.ndarray:
        """Append particles (inputs already validated); return their rows.

        The new rows hold node temperatures (not in the modal state); the other rows are
        untouched.
        """
        k = ids.size
        check_unique(ids)
        present = self.contains(ids)
        if present.any():
            raise ParscaleError(
                ErrorCode.DUPLICATE_ID,
                "particles with these ids already exist",
                "ids",
                ids[present],
            )
        self._reserve(self.n + k)
        rows = np.arange(self.n, self.n + k)
        if self._z is not None:
            self._z_inside[rows] = self._z_changed[rows] = False
        self._ids[rows] = ids
        self._radius[rows] = radius
        self._time[rows] = time
        self._T[rows, : self.n_nodes] = T
        self._q_surface[rows] = 0.0
        for name, arr in self._boundary.items():
            arr[rows] = self.boundary_defaults[name]
        for name, arr in self._extras.items():
            arr[rows] = self.extra_defaults[name]
        self.n += k
        self._changed()
        return rows

    def remove(self, ids: np.ndarray) -> None:
        """Remove particles by id; the last rows move into the holes."""
        rows = np.sort(self.rows(ids))
        k = rows.size
        if k == 0:
            return
        new_n = self.n - k
        holes = rows[rows < new_n]
        tail = np.ones(k, bool)
        tail[rows[rows >= new_n] - new_n] = False
        movers = np.arange(new_n, self.n)[tail]
        for arr in self._arrays():
            arr[holes] = arr[movers]
        self.n = new_n
        self._changed()

    def permute(self, start: int, order: np.ndarray) -> None:
        """Reorder the rows ``start .. start + len(order) - 1`` by ``order``.

        Row ``start + i`` gets the particle of row ``start + order[i]`` (``order`` is a
        permutation of ``0 .. len(order) - 1``); ids follow their rows.
        """
        block = slice(start, start + order.size)
        for arr in self._arrays():
            arr[block] = arr[block][order]
        self._changed()

    def _arrays(self) -> list[np.ndarray]:
        modal = (
            [self._z, self._z_key, self._z_inside, self._z_changed, self._z_edges]
            if self._z is not None
            else []
        )
        return [
            self._ids,
            self._radius,
            self._time,
            self._T,
            *modal,
            self._q_surface,
            *self._boundary.values(),
            *self._extras.values(),
        ]

    def _reserve(self, n: int) -> None:
        cap = self._ids.shape[0]
        if n <= cap:
            return
        new_cap = padded_capacity(max(n, 2 * cap))

        def grow(a: np.ndarray, order: str = "C") -> np.ndarray:
            b = np.empty((new_cap, *a.shape[1:]), a.dtype, order=order)
            b[: self.n] = a[: self.n]
            return b

        self._ids, self._radius, self._time = grow(self._ids), grow(self._radius), grow(self._time)
        self._T, self._q_surface = grow(self._T, "F"), grow(self._q_surface)
        if self._z is not None:
            self._z, self._z_key = grow(self._z, "F"), grow(self._z_key, "F")
            self._z_inside, self._z_changed = grow(self._z_inside), grow(self._z_changed)
            self._z_edges = grow(self._z_edges, "F")
        self._boundary = {k: grow(v) for k, v in self._boundary.items()}
        self._extras = {k: grow(v) for k, v in self._extras.items()}

    def _changed(self) -> None:
        self.version += 1
        self._sorted_ids = self._sorted_rows = self._last_lookup = None
