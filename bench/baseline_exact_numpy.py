"""FROZEN COPY, for bench/bench_compiled.py only: the numpy exact propagator of c8fea3b.

The node-major exact step as parscale ran it before the compiled modal path (issue #21),
kept so that the benchmark measures its baseline in the same run. Not imported by the
package; not maintained. The original module docstring follows.

Exact propagator for linear, constant-property scenes.

With boundary data held constant over a coupling step, the semi-discrete system
``C dT/dt = -K T + f`` is integrated exactly in time through the eigen-
decomposition of the symmetric matrix ``C^{-1/2} K C^{-1/2}``::

    T(dt)   = Phi T(0) + Gamma f            Phi = exp(-C^{-1} K dt)
    mean(T) = Psi T(0) + Xi f               (mean over the step, for Q_mean)

The matrices depend only on (radius, h, dt), so they are built once per class
and cached; a step is then one matrix product per class, node-major (one column
per particle, as the store holds T): ``P^T [T; u]``, whose extra rows also give
the mean temperature of the new state (an output a DEM client asks for every
step), so the new state need not be read again for it.
Dirichlet scenes solve the interior nodes with the held surface node as input.
"""

from __future__ import annotations

import math
import time
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from parscale.server.integrators.base import (
    BatchIntegrator,
    Diagnostic,
    StepContext,
    StepReport,
    StepResult,
)
from parscale.server.integrators.common import check_class_keys, group_rows, phi_functions
from parscale.server.models.heat import Boundary, HeatConduction, cube
from parscale.server.solver import SolverSpec

#: Columns the propagator computes besides the new state: the mean surface heat flow over
#: the step (W), the mean temperature of the new state (an output a DEM client asks for
#: every step).
SIDE_COLUMNS = ("Q_mean", "T_mean")
#: A step of the whole store goes from its state into a second buffer (no copy of the
#: start state, one product for state and side rows) while the rows it reads and writes
#: in both take at most this many bytes; beyond, they stream from memory and the chunked
#: product in place wins (the crossing: ``bench/bench_heat.py``'s scaling rows).
SWAP_MAX_BYTES = 16 * 2**20
#: Particles per product: a chunk's work array stays in the core's cache.
CHUNK = 2048
#: The reply-first step (:meth:`ExactIntegrator.advance_buffers` with ``defer``) is taken
#: for batches of at most this many propagator classes (one check per class).
OUTPUTS_FIRST_CLASSES = 16
#: Output rows the reply-first step computes first, in this order: the new surface and
#: centre node, the mean surface heat flow over the step, the new mean temperature.
FIRST_OUTPUTS = ("T_surface", "T_centre", "Q_mean", "T_mean")
#: The bound proves nothing for start nodes below this (K): products of subnormal
#: temperatures round to 0 K, below any relative margin.
PROVEN_T_MIN = 1e-100


@dataclass(frozen=True)
class Propagator:
    """One class's step, node-major: ``[T(dt); Q_mean; T_mean] = full @ [T(0); u_s; q_source]``.

    ``full`` is the transpose of :meth:`ExactIntegrator.build`'s matrix, shape (M + 2, M + 2);
    ``state`` and ``side`` are its first M and last 2 rows, ``outputs`` its rows
    :data:`FIRST_OUTPUTS`. The scalars bound the new nodes from ranges of the inputs
    (:meth:`proves_valid`): ``keep_min`` and ``mix_max`` are the smallest row sum of the
    state block's positive entries and the largest of its negative ones' magnitudes
    (round-off: the exact block is non-negative), ``gain_min`` and ``gain_max`` (2,) the
    smallest and largest node response to a unit ``u_s`` (K/W) and ``q_source``
    (K m^3/W), ``magnitude`` the largest absolute row sum of ``full``.
    """

    full: np.ndarray
    state: np.ndarray
    side: np.ndarray
    outputs: np.ndarray
    keep_min: float
    mix_max: float
    gain_min: tuple[float, float]
    gain_max: tuple[float, float]
    magnitude: float

    @classmethod
    def from_matrix(cls, P_t: np.ndarray) -> Propagator:
        """Parts and bounds of the node-major step matrix ``P_t`` (M + 2, M + 2)."""
        m = P_t.shape[0] - 2
        block, gains = P_t[:m, :m], P_t[:m, m:]
        return cls(
            np.ascontiguousarray(P_t),
            np.ascontiguousarray(P_t[:m]),
            np.ascontiguousarray(P_t[m:]),
            np.ascontiguousarray(P_t[[m - 1, 0, m, m + 1]]),
            float(np.maximum(block, 0.0).sum(axis=1).min()),
            float(np.maximum(-block, 0.0).sum(axis=1).max()),
            tuple(gains.min(axis=0).tolist()),
            tuple(gains.max(axis=0).tolist()),
            float(np.abs(P_t).sum(axis=1).max()),
        )

    def proves_valid(
        self, T_low: float, T_high: float, u_low: Sequence[float], u_high: Sequence[float]
    ) -> bool:
        """Whether all particles of these ranges step to finite nodes > 0 K and side outputs.

        Ranges: the start nodes in [T_low, T_high] K, the inputs in [u_low, u_high]
        (``u_s`` W, ``q_source`` W/m^3). Each new node is ``sum_k P_jk T_k + g_j . u``:
        at least ``keep_min T_low - mix_max T_high`` plus the least of ``g . u`` over the
        input box (bilinear: attained at a corner of gains and inputs), at most
        ``magnitude`` times the largest input in size. Positive with a margin far above the
        products' round-off (``1e-12`` of that size); nothing below :data:`PROVEN_T_MIN`.
        """
        if not T_low > PROVEN_T_MIN:
            return False
        size = max(T_high, *map(abs, u_low), *map(abs, u_high))
        bound = self.magnitude * size
        if not bound < 1e300:  # (in Python floats: scalar numpy calls cost far more)
            return False
        low = self.keep_min * T_low - self.mix_max * T_high
        for lo, hi, g_lo, g_hi in zip(u_low, u_high, self.gain_min, self.gain_max, strict=True):
            low += min(lo * g_lo, lo * g_hi, hi * g_lo, hi * g_hi)
        return low > 1e-12 * bound


def conserve(
    state: np.ndarray,
    q_mean: np.ndarray,
    q_size: np.ndarray,
    capacity: np.ndarray,
    volume: np.ndarray,
    dt: float,
    free: int,
) -> None:
    """Make each propagator's energy balance exact, in place.

    For every input ``j`` of a class (a start node, ``u_s`` or ``q_source``) the energy
    of the new state, ``sum_i C_i state[j, i]``, must equal the energy it started with
    (``C_j`` for a node, 0 for an input) plus what enters over the step,
    ``dt (q_mean[j] + [j = q_source] V)``. The eigendecomposition leaves a residual
    of round-off; it is shared between the two sides in proportion to the squares of
    the sizes of their terms (round-off is proportional to them: the least-squares
    split; ``q_mean`` is a difference of terms of size ``q_size``): a
    stiff particle (``lambda dt / (rho c R^2)`` large) over a short step puts it into
    the new state, as one uniform temperature shift of the ``free`` (not held) nodes
    per input; a step much longer than the particle's time scale into ``q_mean``.

    Parameters
    ----------
    state : ndarray, shape (k, M + 2, M)
        The new nodes per input, updated in place.
    q_mean : ndarray, shape (k, M + 2)
        The mean surface heat flow per input, W per unit input, updated in place.
    q_size : ndarray, shape (k, M + 2)
        The sum of the magnitudes of the terms ``q_mean`` was computed from.
    capacity : ndarray, shape (k, M)
        Node capacities, J/K.
    volume : ndarray, shape (k,)
        Particle volumes, m^3.
    dt : float
        Step, s.
    free : int
        Nodes that move (M, or M - 1 with a held surface node).

    """
    m = capacity.shape[1]
    target = dt * q_mean
    target[:, :m] += capacity
    target[:, m + 1] += dt * volume
    residual = target - np.einsum("kji,ki->kj", state, capacity)
    a = np.einsum("kji,ki->kj", np.abs(state), capacity) ** 2
    b = (dt * q_size) ** 2
    to_state = np.divide(a, a + b, out=np.ones_like(a), where=a + b > 0.0)
    state[:, :, :free] += (to_state * residual / capacity[:, :free].sum(axis=1)[:, None])[
        :, :, None
    ]
    q_mean -= (1.0 - to_state) * residual / dt


def keep_failed(
    out_T: np.ndarray,
    out_side: np.ndarray,
    start: np.ndarray,
    ok: np.ndarray,
    cols: slice | np.ndarray,
) -> None:
    """Give the columns of a product that failed their start state back, clear them in ``ok``.

    ``out_T`` (M, k) is the new state and ``out_side`` (2, k) the side rows, node-major,
    of the particles ``cols`` of the batch; ``start`` (M, k) their start state. A
    particle fails if a node or a side output is not finite, or a node is not > 0 K.
    Decided in the common case by the smallest and the largest node (reduced along the
    contiguous rows first, twice as fast; NaN fails ``> 0``) and the side rows' sums.
    (``T_mean`` is its own row of the propagator, not the nodes' mean: a node can
    overflow while it stays finite.) T can reach 0 K from round-off only: the
    propagator is entrywise non-negative, but a particle added at 1e-300 K underflows.
    Call it under ``np.errstate(invalid="ignore", over="ignore")``: the sums may overflow.
    """
    if not (
        np.minimum.reduce(np.minimum.reduce(out_T, axis=1)) > 0.0
        and np.maximum.reduce(np.maximum.reduce(out_T, axis=1)) < np.inf
        and np.isfinite(np.add.reduce(out_side, axis=1)).all()
    ):
        bad = ~(
            (out_T.min(axis=0) > 0.0)
            & np.isfinite(out_T).all(axis=0)
            & np.isfinite(out_side).all(axis=0)
        )
        out_T[:, bad] = start[:, bad]
        ok[cols] &= ~bad


def failure_messages(ok: np.ndarray) -> list[Diagnostic]:
    """Diagnostics for the first ten particles whose exact step was not physical."""
    return [
        Diagnostic(
            int(r),
            "exact's new state is not physical (a node not finite or "
            "<= 0 K, or a non-finite heat flow or mean); start state kept",
        )
        for r in np.flatnonzero(~ok)[:10]
    ]


class ExactIntegrator(BatchIntegrator):
    """Exact-in-time modal propagator, cached per (radius, h, dt) class.

    Parameters
    ----------
    model : HeatConduction
        A linear model (no radiation).
    solver : SolverSpec
        Unused tolerances (the method is exact in time).
    cache_size : int
        Classes kept in the LRU cache.

    """

    name = "exact"
    models = frozenset({"heat"})
    #: Spare state columns :meth:`advance_buffers` needs: the inputs of a step in the
    #: state, its side outputs in the next one.
    spare_nodes = len(SIDE_COLUMNS)

    def __init__(self, model: HeatConduction, solver: SolverSpec, cache_size: int = 4096) -> None:
        if not model.is_linear:
            raise ValueError("the exact propagator needs a linear scene (no radiation)")
        super().__init__(model, solver)
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[tuple[float, float, float], Propagator] = OrderedDict()
        self._buffers = [np.empty((0, 0)), np.empty((0, 0)), np.empty((0, 0))]
        self._grouped: tuple | None = None  # the last multi-class grouping
        self._last_groups: list = []  # the groups of the last batch, and its size
        self._last_size = 0

    def class_keys(self, radius: np.ndarray, bc: Boundary) -> tuple[np.ndarray, np.ndarray]:
        """Class key columns per particle: radius and h (0 for Dirichlet scenes)."""
        h = np.zeros_like(radius) if self.model.dirichlet else bc["h_fluid"]
        return radius, h

    def classes_needed(self, radius: np.ndarray, bc: Boundary, dt: float) -> tuple[np.ndarray, int]:
        """Class keys the batch needs (shape (c, 2)) and how many are not cached yet."""
        keys, _ = self._grouping(*self.class_keys(radius, bc))
        missing = sum((float(dt), float(r), float(h)) not in self._cache for r, h in keys)
        return keys, missing

    def _grouping(self, *columns: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """:func:`group_rows`, remembered while the columns keep their values.

        Several classes need a sort; radii and h rarely change between coupling steps, so
        the last multi-class grouping is kept and reused after an O(n) comparison (also
        across single-class batches in between, as ``auto``'s sub-batches are).
        """
        last = self._grouped
        if last is not None and all(
            np.array_equal(a, b) for a, b in zip(last[0], columns, strict=True)
        ):
            self._last_groups, self._last_size = last[2], columns[0].shape[0]
            return last[1], last[2]
        keys, groups = group_rows(*columns)
        if len(groups) > 1:
            self._grouped = ([c.copy() for c in columns], keys, groups)
        self._last_groups, self._last_size = groups, columns[0].shape[0]
        return keys, groups

    def row_labels(self) -> np.ndarray | None:
        """The propagator class of each row of the last batch (None: a single class)."""
        groups = self._last_groups
        if len(groups) < 2:
            return None
        labels = np.empty(self._last_size, np.int64)
        for c, rows in enumerate(groups):
            labels[rows] = c
        return labels

    @classmethod
    def refuses(cls, scene) -> str | None:
        """Constant properties and no radiation: a linear scene."""
        if not scene.material.constant:
            return (
                "'exact' needs constant properties, but the material has a law of "
                "temperature; use 'cvode' or 'auto'"
            )
        if scene.boundary.kind == "flux" and scene.material.radiates:
            return (
                "'exact' needs a linear scene, but material.emissivity > 0 makes the "
                "radiation boundary nonlinear; use 'cvode' or 'auto'"
            )
        return None

    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        m = self.model.n_nodes
        keys, groups = self._grouping(*self.class_keys(radius, bc))
        P, built = self._propagators(keys, dt)
        n = T.shape[0]
        u = self._scratch(2, n)  # the inputs u_s (W) and q_source (W/m^3)
        self.model.surface_input(radius, bc, out=u[0])
        u[1] = bc["q_source"]
        side = self._scratch(len(SIDE_COLUMNS), n, 1)
        # the store keeps T node-major, so T.T is a matrix with contiguous rows: write into it
        in_place = T.strides[0] == T.itemsize
        T_new = T.T if in_place else np.empty((m, n))
        ok = np.ones(n, bool)
        with np.errstate(invalid="ignore", over="ignore"):  # inf and NaN are found, not warned
            for c, rows in enumerate(groups):
                if isinstance(rows, slice):  # a block of rows: views, no gather
                    for a in range(rows.start, rows.stop, CHUNK):
                        self._product(
                            P[c], T.T, u, T_new, side, ok, slice(a, min(a + CHUNK, rows.stop))
                        )
                else:
                    self._product(P[c], T.T, u, T_new, side, ok, rows)
        return StepResult(
            T if in_place else T_new.T,
            side[0].copy(),
            ok,
            {"classes": len(groups), "classes_built": built},
            [] if ok.all() else failure_messages(ok),
            checked=True,
            known={"T_mean": side[1].copy()},
        )

    def swaps(self, n: int) -> bool:
        """Whether a whole store of ``n`` particles is best stepped by :meth:`advance_buffers`."""
        return 2 * n * (self.model.n_nodes + self.spare_nodes) * 8 <= SWAP_MAX_BYTES

    def advance_buffers(
        self,
        state: np.ndarray,
        next_state: np.ndarray,
        radius: np.ndarray,
        bc: Boundary,
        dt: float,
        defer: bool = False,
        ctx: StepContext | None = None,
    ) -> StepReport:
        """:meth:`advance` from ``state`` into ``next_state`` (see ``ParticleStore.state_buffers``).

        Both have shape (n, M + 2), node-major; the first M columns of ``state`` (the
        node temperatures, K) are left unchanged, the first M of ``next_state`` receive
        the new state of every row (failed rows: their start state). The spare columns
        are scratch: the step's inputs in ``state``, its side outputs in
        ``next_state``, so that each chunk is one product read straight from the store.

        With ``defer``, outputs first: when the ranges of the start nodes and of the
        inputs prove that every particle steps to a valid state
        (:meth:`Propagator.proves_valid`, for up to :data:`OUTPUTS_FIRST_CLASSES` classes,
        each a block of rows), only the rows :data:`FIRST_OUTPUTS` are computed
        (``known`` holds ``T_surface``, ``T_centre`` and ``T_mean``), and the new state's
        product is the report's ``finish``, left to the caller, who must run it before
        anything reads ``next_state`` or writes ``state`` (a server replies in between;
        ``finish`` allocates nothing). The new state's surface and centre nodes are the
        reported ones, bit for bit; the results agree with the undeferred step's to
        round-off (the output rows are a product of their own). Otherwise the whole
        product is computed and checked particle by particle, as :meth:`advance` does:
        the fastest whole step.
        """
        start = time.perf_counter()
        m = self.model.n_nodes
        n = state.shape[0]
        if (
            state.shape != (n, m + self.spare_nodes)
            or next_state.shape != state.shape
            or state.strides[0] != state.itemsize
            or next_state.strides[0] != state.itemsize
        ):
            raise ValueError(
                f"expected two node-major buffers of shape (n, M + {self.spare_nodes})"
            )
        if n == 0 or dt == 0.0 or not np.isfinite(dt) or dt < 0:
            next_state[:, :m] = state[:, :m]
            return self.advance(next_state[:, :m], radius, bc, dt)
        keys, groups = self._grouping(*self.class_keys(radius, bc))
        P, built = self._propagators(keys, dt)
        x, y = state.T, next_state.T
        self.model.surface_input(radius, bc, out=x[m])
        x[m + 1] = bc["q_source"]
        counters = {"classes": len(groups), "classes_built": built}
        first = (
            self._outputs_first(P, groups, x, m)
            if defer
            and len(groups) <= OUTPUTS_FIRST_CLASSES
            and all(isinstance(r, slice) for r in groups)
            else None
        )
        if first is not None:

            def finish() -> None:
                for c, rows in enumerate(groups):
                    for a in range(rows.start, rows.stop, CHUNK):
                        cols = slice(a, min(a + CHUNK, rows.stop))
                        np.matmul(P[c].state, x[:, cols], out=y[:m, cols])
                y[m - 1] = first[0]  # the nodes the caller was given
                y[0] = first[1]

            result = StepResult(
                next_state[:, :m],
                first[2],
                np.ones(n, bool),
                {**counters, "outputs_first": 1},
                checked=True,
                known={"T_surface": first[0], "T_centre": first[1], "T_mean": first[3]},
            )
            report = self.report_in_place(result, start)
            report.finish = finish
            return report
        ok = np.ones(n, bool)
        with np.errstate(invalid="ignore", over="ignore"):
            for c, rows in enumerate(groups):
                if isinstance(rows, slice):
                    for a in range(rows.start, rows.stop, CHUNK):
                        cols = slice(a, min(a + CHUNK, rows.stop))
                        out = y[:, cols]
                        np.matmul(P[c].full, x[:, cols], out=out)
                        keep_failed(out[:m], out[m:], x[:m, cols], ok, cols)
                else:
                    start_x = x[:, rows]
                    out = P[c].full @ start_x
                    keep_failed(out[:m], out[m:], start_x[:m], ok, rows)
                    y[:, rows] = out
        result = StepResult(
            next_state[:, :m],
            y[m].copy(),
            ok,
            counters,
            [] if ok.all() else failure_messages(ok),
            checked=True,
            known={"T_mean": y[m + 1].copy()},
        )
        return self.report_in_place(result, start)

    @staticmethod
    def _outputs_first(
        P: list[Propagator], groups: list[slice], x: np.ndarray, m: int
    ) -> np.ndarray | None:
        """The rows :data:`FIRST_OUTPUTS` of the step (4, n), if the ranges prove it valid.

        ``x`` is the node-major state with its two input rows (M + 2, n). Chunk by chunk,
        the ranges of its rows (reduced along the contiguous rows) and then, from the
        cache, the output rows: one pass over the state. None when a class's ranges of
        start nodes and inputs do not prove all its new states valid
        (:meth:`Propagator.proves_valid`; a non-finite range proves nothing).
        """
        first = np.empty((len(FIRST_OUTPUTS), x.shape[1]))
        for prop, rows in zip(P, groups, strict=True):  # a class's own ranges decide it
            T_low, T_high = math.inf, -math.inf
            u_low, u_high = [math.inf, math.inf], [-math.inf, -math.inf]
            for a in range(rows.start, rows.stop, CHUNK):
                cols = slice(a, min(a + CHUNK, rows.stop))
                block = x[:, cols]
                low = np.minimum.reduce(block, axis=1).tolist()
                high = np.maximum.reduce(block, axis=1).tolist()
                if not math.isfinite(sum(low) + sum(high)):  # (overflow too: not proven)
                    return None
                T_low, T_high = min(T_low, *low[:m]), max(T_high, *high[:m])
                u_low = [min(u, v) for u, v in zip(u_low, low[m:], strict=True)]
                u_high = [max(u, v) for u, v in zip(u_high, high[m:], strict=True)]
                np.matmul(prop.outputs, block, out=first[:, cols])
            if not (T_low > 0.0 and prop.proves_valid(T_low, T_high, u_low, u_high)):
                return None
        return first

    def _product(
        self,
        P: Propagator,
        T: np.ndarray,
        u: np.ndarray,
        T_new: np.ndarray,
        side: np.ndarray,
        ok: np.ndarray,
        cols: slice | np.ndarray,
    ) -> None:
        """``T_new[:, cols], side[:, cols] = P^T [T; u][:, cols]`` (all node-major).

        ``[T; u]`` is copied into a work array first (the product may write over ``T``);
        failed particles keep their start state (:func:`keep_failed`).
        """
        m = T.shape[0]
        block = isinstance(cols, slice)
        x = (
            self._scratch(m + 2, cols.stop - cols.start, 2)
            if block
            else np.empty((m + 2, cols.size))
        )
        x[:m] = T[:, cols]
        x[m:] = u[:, cols]
        if block:
            out_T, out_side = T_new[:, cols], side[:, cols]
            np.matmul(P.state, x, out=out_T)
            np.matmul(P.side, x, out=out_side)
        else:
            out = P.full @ x
            out_T, out_side = out[:m], out[m:]
        keep_failed(out_T, out_side, x[:m], ok, cols)
        if not block:
            T_new[:, cols] = out_T
            side[:, cols] = out_side

    def export_memory(self) -> dict[str, np.ndarray]:
        """``exact_cache``: (c, 3) keys (dt s, radius m, h W/(m^2 K)), least recent first."""
        return {"exact_cache": np.array(list(self._cache), dtype=float).reshape(-1, 3)}

    def import_memory(self, memory: dict[str, np.ndarray]) -> None:
        """Rebuild the cached classes (one batched build per dt) in their LRU order.

        A class built alone is bit-equal to the same class built in a batch, so the
        restored propagators are the saved ones.
        """
        if memory.get("exact_cache") is None:
            return
        keys = check_class_keys("exact_cache", memory["exact_cache"], 3)[-self.cache_size :]
        for dt in dict.fromkeys(keys[:, 0].tolist()):
            self._propagators(keys[keys[:, 0] == dt, 1:], dt)
        for key in keys.tolist():
            self._cache.move_to_end(tuple(key))

    def _scratch(self, height: int, n: int, which: int = 0) -> np.ndarray:
        """Reused node-major work arrays (no fresh pages every step), shape (height, n).

        Valid until the next step.
        """
        buf = self._buffers[which]
        if buf.shape[1] < n or buf.shape[0] != height:
            buf = self._buffers[which] = np.empty((height, max(n, 2 * buf.shape[1])))
        return buf[:, :n]

    def _propagators(self, keys: np.ndarray, dt: float) -> tuple[list[Propagator], int]:
        if keys.shape[0] == 1:  # one cached class: the common case, in short
            key = (float(dt), float(keys[0, 0]), float(keys[0, 1]))
            entry = self._cache.get(key)
            if entry is not None:
                self._cache.move_to_end(key)
                return [entry], 0
        wanted = [(float(dt), float(r), float(h)) for r, h in keys]
        missing = [i for i, k in enumerate(wanted) if k not in self._cache]
        if missing:
            built = self.build(keys[missing, 0], keys[missing, 1], dt)
            for j, i in enumerate(missing):  # node-major: P^T and its parts
                self._cache[wanted[i]] = Propagator.from_matrix(built[j].T)
        out = []
        for k in wanted:
            self._cache.move_to_end(k)
            out.append(self._cache[k])
        while len(self._cache) > max(self.cache_size, len(wanted)):
            self._cache.popitem(last=False)
        return out, len(missing)

    def build(self, radius: np.ndarray, h: np.ndarray, dt: float) -> np.ndarray:
        """Propagator matrices for classes (radius, h) and step ``dt``.

        Returns
        -------
        P : ndarray, shape (k, M + 2, M + 2)
            Right-multiplies the row ``[T(0), u_s (W), q_source (W/m^3)]`` to give
            ``T(dt)``, the mean surface heat flow over the step (W) and ``T_mean`` at ``dt``
            (see :data:`SIDE_COLUMNS`); the step uses its transpose.

        """
        model = self.model
        m = model.n_nodes
        k = radius.size
        A, _ = model.linear_system(radius, h)
        C = model.capacity(radius)
        K = -A * C[:, :, None]  # symmetric conduction (+ Robin) matrix
        mi = m - 1 if model.dirichlet else m
        s = 1.0 / np.sqrt(C[:, :mi])  # C^{-1/2}
        lam, Q = np.linalg.eigh(s[:, :, None] * K[:, :mi, :mi] * s[:, None, :])
        _, p1, p2 = phi_functions(-np.clip(lam, 0.0, None) * dt)
        e = np.exp(-np.clip(lam, 0.0, None) * dt)
        left = s[:, :, None] * Q  # C^{-1/2} Q
        Qt = np.swapaxes(Q, 1, 2)
        state_right = Qt / s[:, None, :]  # Q^T C^{1/2}
        force_right = Qt * s[:, None, :]  # Q^T C^{-1/2}
        Phi = (left * e[:, None, :]) @ state_right
        Psi = (left * p1[:, None, :]) @ state_right
        Gam = (left * (dt * p1)[:, None, :]) @ force_right
        Xi = (left * (dt * p2)[:, None, :]) @ force_right
        # forcing vectors (W per unit input) of the solved nodes
        F = np.zeros((k, mi, 2))
        F[:, :, 1] = np.multiply.outer(cube(radius), model.grid.volume[:mi])
        if not model.dirichlet:
            F[:, -1, 0] = 1.0
        full_T = np.zeros((k, m + 2, m))  # rows: T(dt) nodes, mean T_s, mean T_{M-2}
        full_U = np.zeros((k, m + 2, 2))
        full_T[:, :mi, :mi] = Phi
        full_U[:, :mi] = Gam @ F
        mean_T = np.zeros((k, m, m))
        mean_U = np.zeros((k, m, 2))
        mean_T[:, :mi, :mi] = Psi
        mean_U[:, :mi] = Xi @ F
        if model.dirichlet:  # held surface node drives the interior
            f_s = -K[:, :mi, m - 1]
            full_T[:, :mi, m - 1] = (Gam @ f_s[:, :, None])[:, :, 0]
            full_T[:, m - 1, m - 1] = 1.0
            mean_T[:, :mi, m - 1] = (Xi @ f_s[:, :, None])[:, :, 0]
            mean_T[:, m - 1, m - 1] = 1.0
        full_T[:, m:] = mean_T[:, [m - 1, m - 2]]
        full_U[:, m:] = mean_U[:, [m - 1, m - 2]]
        P = np.swapaxes(np.concatenate([full_T, full_U], axis=2), 1, 2)  # (k, M+2, M+2)
        state, mean_s, mean_in = P[:, :, :m], P[:, :, m], P[:, :, m + 1]
        if model.dirichlet:  # what the held node conducts inward, less the source it absorbs
            g = (radius * model.conductance_unit[-1])[:, None]
            q_mean = g * (mean_s - mean_in)
            q_size = g * (np.abs(mean_s) + np.abs(mean_in))
            q_mean[:, m + 1] -= cube(radius) * model.grid.volume[-1]
            q_size[:, m + 1] += cube(radius) * model.grid.volume[-1]
        else:  # u_s - h A T_s
            q_mean = -(model.grid.surface_area * radius**2 * h)[:, None] * mean_s
            q_size = np.abs(q_mean)
            q_mean[:, m] += 1.0
            q_size[:, m] += 1.0
        conserve(state, q_mean, q_size, C, cube(radius) * model.grid.total_volume, dt, mi)
        weights = model.grid.volume / model.grid.total_volume
        outputs = np.stack([q_mean, state @ weights], axis=2)
        return np.ascontiguousarray(np.concatenate([state, outputs], axis=2))
