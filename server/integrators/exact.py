"""Exact propagator for linear, constant-property scenes, stepped in modal coordinates.

With boundary data held constant over a coupling step, the semi-discrete system
``C dT/dt = -K T + f`` is integrated exactly in time through the eigen-
decomposition of the symmetric matrix ``C^{-1/2} K C^{-1/2}`` (any operator of that
form: capacities ``C`` and a symmetric ``K`` from the model's ``linear_system``)::

    T(dt)   = Phi T(0) + Gamma f            Phi = exp(-C^{-1} K dt)
    mean(T) = Psi T(0) + Xi f               (mean over the step, for Q_mean)

The matrices depend only on (radius, h, dt), so they are built once per class and
cached, and their energy balance is closed after building (:func:`conserve`). In the
basis of the eigenvectors, ``T = V z`` with ``V = C^{-1/2} Q``, the step is diagonal up
to two low-rank terms (the energy correction; a Dirichlet scene's held surface node), so
a particle's state is kept there: the particle store holds ``z`` and the class it is
expressed in, and node temperatures are computed when something reads them
(:meth:`ParticleStore.T <parscale.server.store.ParticleStore.T>`). One compiled pass per
particle (:mod:`.modal_kernels`) applies the step and its inputs and computes the reply
rows (surface, centre and mean temperature, mean heat flow) and the validity check.
Dirichlet scenes solve the interior nodes with the held surface node as input.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from parscale.server.integrators import modal_kernels as kernels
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

#: Columns the node-space propagator computes besides the new state: the mean surface
#: heat flow over the step (W), the mean temperature of the new state (K).
SIDE_COLUMNS = ("Q_mean", "T_mean")
#: Outputs a modal step computes for the new state (``StepReport.known``).
KNOWN_OUTPUTS = ("T_surface", "T_centre", "T_mean")


@dataclass(frozen=True)
class ModalClasses:
    """The modal step of some propagator classes, stacked for the kernel (c classes).

    ``coef`` (c, len(ROWS), M) the rows :data:`~.modal_kernels.ROWS`, ``coef_u``
    (c, len(INPUTS)) the columns :data:`~.modal_kernels.INPUTS`, ``V`` and ``V_inv``
    (c, M, M) the bases (``T = V z``, ``z = V_inv T``).
    """

    coef: np.ndarray
    coef_u: np.ndarray
    V: np.ndarray
    V_inv: np.ndarray

    @classmethod
    def stack(cls, parts: list[ModalClasses]) -> ModalClasses:
        """One object of several (each of one or more classes), in their order."""
        if len(parts) == 1:
            return parts[0]
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in cls._fields()))

    @staticmethod
    def _fields() -> tuple[str, ...]:
        return ("coef", "coef_u", "V", "V_inv")

    def take(self, i: int) -> ModalClasses:
        """Class ``i`` alone (arrays of leading size 1, contiguous)."""
        return ModalClasses(
            *(np.ascontiguousarray(getattr(self, f)[i : i + 1]) for f in self._fields())
        )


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


def failure_messages(ok: np.ndarray) -> list[Diagnostic]:
    """Diagnostics for the first ten particles whose exact step was not physical."""
    return [
        Diagnostic(
            int(r),
            "exact's new state is not physical (a node not finite or "
            "<= 0 K, or a non-finite heat flow); start state kept",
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
        Classes kept in the LRU caches (propagators, and bases).

    """

    name = "exact"
    models = frozenset({"heat"})

    def __init__(self, model: HeatConduction, solver: SolverSpec, cache_size: int = 4096) -> None:
        if not model.is_linear:
            raise ValueError("the exact propagator needs a linear scene (no radiation)")
        super().__init__(model, solver)
        #: rho c times the node volumes per R^3, summed (J/(K m^3)), where rho c is the same
        #: at every node (None for layered particles): the energy is that times the mean
        rho_c = model.capacity_unit / model.grid.volume
        self._capacity_unit_total = (
            float(np.sum(model.capacity_unit))
            if np.allclose(rho_c, rho_c[0], rtol=1e-12, atol=0.0)
            else None
        )
        self.cache_size = int(cache_size)
        self._cache: OrderedDict[tuple[float, float, float], ModalClasses] = OrderedDict()
        self._bases: OrderedDict[tuple[float, float], tuple] = OrderedDict()  # (r, h): V, V^-1
        self._grouped: tuple | None = None  # the last multi-class grouping
        self._uniform: tuple | None = None  # the last single-class one
        self._last_groups: list = []  # the groups of the last batch, and its size
        self._last_size = 0
        self._stacked: tuple | None = None  # the last batch's classes, stacked
        self._zeros = np.zeros(0, np.int64)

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
            self._grouped = ([c.copy() for c in columns], keys, groups, labels_of(groups))
        self._last_groups, self._last_size = groups, columns[0].shape[0]
        return keys, groups

    def _one_class(self, radius: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, list]:
        """:meth:`_grouping` of a batch known to be one class (the same objects as last time)."""
        n, key = radius.shape[0], (float(radius[0]), float(h[0]))
        last = self._uniform
        if last is None or last[0] != n or last[1] != key:
            last = self._uniform = (n, key, np.array([key]), [slice(0, n)])
        self._last_groups, self._last_size = last[3], n
        return last[2], last[3]

    def _labels(self, groups: list, n: int) -> np.ndarray:
        """Each row's class (index into the batch's classes), shape (n,)."""
        if len(groups) == 1:
            if self._zeros.size < n:
                self._zeros = np.zeros(max(n, 2 * self._zeros.size), np.int64)
            return self._zeros[:n]
        last = self._grouped
        if last is not None and last[2] is groups:
            return last[3]
        return labels_of(groups)

    def rows_independent(self) -> bool:
        """Always: every particle is stepped alone (the compiled step's lanes)."""
        return True

    def row_labels(self) -> np.ndarray | None:
        """The propagator class of each row of the last batch (None: a single class)."""
        groups = self._last_groups
        if len(groups) < 2:
            return None
        return labels_of(groups)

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

    # -- the step ------------------------------------------------------------------------
    def _classes(
        self, radius: np.ndarray, bc: Boundary, dt: float, uniform: bool = False
    ) -> tuple[ModalClasses, np.ndarray, int, int]:
        """The batch's classes stacked, each row's label, the class count and how many built.

        ``uniform``: the caller knows the batch is one class.
        """
        columns = self.class_keys(radius, bc)
        keys, groups = self._one_class(*columns) if uniform else self._grouping(*columns)
        stacked = self._stacked
        if stacked is not None and stacked[0] == dt and stacked[1] is groups:
            classes, built = stacked[2], 0
            for key in stacked[3]:
                self._cache.move_to_end(key)
        else:
            parts, built, wanted = self._propagators(keys, dt)
            classes = ModalClasses.stack(parts)
            self._stacked = (dt, groups, classes, wanted)
        return classes, self._labels(groups, radius.shape[0]), len(groups), built

    def _run(
        self,
        zT: np.ndarray,
        start: int,
        labels: np.ndarray,
        classes: ModalClasses,
        radius: np.ndarray,
        bc: Boundary,
        held: np.ndarray | None,
    ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
        """The compiled step of the modal states ``zT[:, start:start + n]`` (M, ...), in place.

        ``zT`` mode-major (C order). Returns Q_mean, the known outputs and ok.
        """
        n = labels.shape[0]
        u_s = self.model.surface_input(radius, bc)
        q_source = np.ascontiguousarray(bc["q_source"], dtype=float)
        out = np.empty((5, n))
        ok = np.empty(n, bool)
        capacity = self._capacity_unit_total
        kernels.modal_step(
            zT,
            start,
            labels,
            u_s,
            q_source,
            u_s if held is None else np.ascontiguousarray(held, dtype=float),
            held is not None,
            self.model.dirichlet,
            bool(q_source.any()),
            np.ascontiguousarray(radius, dtype=float),
            np.nan if capacity is None else capacity,
            classes.coef,
            classes.coef_u,
            classes.V,
            out,
            ok,
        )
        known = dict(zip(KNOWN_OUTPUTS, out[1:4], strict=True))
        if capacity is not None:  # (one rho c: every node's)
            known["energy"] = out[4]
        return out[0], known, ok

    def _step(
        self, T: np.ndarray, radius: np.ndarray, bc: Boundary, dt: float, ctx: StepContext
    ) -> StepResult:
        """The step of node temperatures ``T`` (n, M): into modal coordinates and back."""
        classes, labels, count, built = self._classes(radius, bc, dt)
        n, m = T.shape
        zT = np.empty((m, n))  # (mode-major, as the kernel takes it)
        kernels.apply_basis(classes.V_inv, labels, T, zT.T, np.ones(n, bool))
        q_mean, known, ok = self._run(zT, 0, labels, classes, radius, bc, None)
        kernels.apply_basis(classes.V, labels, zT.T, T, ok)  # failed rows keep their start
        return StepResult(
            T,
            q_mean,
            ok,
            {"classes": count, "classes_built": built},
            [] if ok.all() else failure_messages(ok),
            checked=True,
            known={"T_mean": known["T_mean"]},
        )

    def modal_step(
        self, store, sel: slice | np.ndarray, dt: float, ctx: StepContext | None = None
    ) -> StepReport:
        """The step of the store's rows ``sel`` in its modal state (see the module doc).

        Rows not in the modal state yet (new, or written as node temperatures since) are
        projected from their node temperatures first, each alone; rows whose radius or h
        changed since they were projected are moved into their new class's basis. A
        Dirichlet scene's surface node jumps to ``T_wall`` as the step begins (its energy
        is in ``Q_mean``). Failed rows keep their state. ``known`` holds the new surface,
        centre and mean temperatures. Not for ``dt = 0`` or an empty batch.
        """
        start = time.perf_counter()
        if store.modal_owner is not self:
            store.enter_modal(self, self.to_nodes)
        z_all, key_all, inside_all = store.modal_state()
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in store.boundary_names}
        r_key, h_key = self.class_keys(radius, bc)
        z, key = z_all[sel], key_all[sel]
        inside = inside_all[sel]
        c = np.ascontiguousarray  # (views of a block of rows are already: key is F order)
        all_inside, same, uniform = kernels.class_summary(
            c(key[:, 0]), c(key[:, 1]), c(radius), c(h_key), c(inside)
        )
        if not all_inside:  # into the modal state, each row from its own nodes
            fresh = np.flatnonzero(~inside)
            rows = np.arange(sel.start, sel.stop)[fresh] if isinstance(sel, slice) else sel[fresh]
            z[fresh] = self._project(
                store.nodes_of(rows), np.stack([r_key[fresh], h_key[fresh]], axis=1)
            )
            key[fresh, 0], key[fresh, 1] = r_key[fresh], h_key[fresh]
            inside_all[rows] = True
        if not same:
            moved = np.flatnonzero((key[:, 0] != r_key) | (key[:, 1] != h_key))
            self._rebase(z, key, moved, r_key[moved], h_key[moved])  # into their new bases
        classes, labels, count, built = self._classes(radius, bc, dt, uniform)
        held = None
        if self.model.dirichlet:
            held = bc["T_wall"]
            jump = self.model.surface_energy_jump(radius, z[:, -1], held)
        if isinstance(sel, slice):  # a block of the store's columns: stepped where it is
            zT, first = store.modal_columns(), sel.start
        else:  # gathered: stepped in a copy, then back into the store
            zT, first = np.ascontiguousarray(z.T), 0
        q_mean, known, ok = self._run(zT, first, labels, classes, radius, bc, held)
        if held is not None:
            q_mean += np.where(ok, jump / dt, 0.0)
        if not isinstance(sel, slice):
            z_all[sel], key_all[sel] = zT.T, key
        # constant properties, one rho c: the kernel's energy is the heat capacity times the
        # mean (J), with no node temperatures computed from the modal state (as reading them
        # would)
        surface, centre = known["T_surface"], known["T_centre"]
        if ok.all():
            store.modal_changed(sel, surface, centre)
        else:  # failed rows kept their state: their nodes too
            rows = np.arange(sel.start, sel.stop) if isinstance(sel, slice) else sel
            store.modal_changed(rows[ok], surface[ok], centre[ok])
        result = StepResult(
            z,
            q_mean,
            ok,
            {"classes": count, "classes_built": built},
            [] if ok.all() else failure_messages(ok),
            checked=True,
            known=known,
        )
        return self.report_in_place(result, start)

    def _project(self, T: np.ndarray, key: np.ndarray) -> np.ndarray:
        """Modal states (k, M) of the node temperatures ``T`` (k, M) in classes ``key`` (k, 2)."""
        V, V_inv, labels = self._bases_of(key)
        z = np.empty((T.shape[0], T.shape[1]))
        kernels.apply_basis(V_inv, labels, T, z, np.ones(T.shape[0], bool))
        return z

    def _rebase(
        self,
        z: np.ndarray,
        key: np.ndarray,
        rows: np.ndarray,
        radius: np.ndarray,
        h: np.ndarray,
    ) -> None:
        """Move the states of ``rows`` of ``z`` into the bases of (radius, h)."""
        T = np.empty((rows.size, z.shape[1]))
        self.to_nodes(z[rows], key[rows], T, np.ones(rows.size, bool))
        new_key = np.stack([radius, h], axis=1)
        z[rows], key[rows] = self._project(T, new_key), new_key

    def to_nodes(self, z: np.ndarray, key: np.ndarray, T: np.ndarray, rows: np.ndarray) -> None:
        """Node temperatures ``T`` (n, M, any layout) of modal states ``z`` in classes ``key``.

        Only the rows where ``rows`` (n,) is set are written (and only their keys read).
        """
        if rows.all():
            V, _, labels = self._bases_of(key)
        else:
            chosen = np.flatnonzero(rows)
            if chosen.size == 0:
                return
            V, _, chosen_labels = self._bases_of(key[chosen])
            labels = np.zeros(key.shape[0], np.int64)
            labels[chosen] = chosen_labels
        kernels.apply_basis(V, labels, z, T, rows)

    def _bases_of(self, key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The bases (V, V^-1) of the classes in ``key`` (n, 2) and each row's label."""
        keys, groups = group_rows(key[:, 0], key[:, 1])
        V, V_inv = self.bases(keys[:, 0], keys[:, 1])
        return V, V_inv, labels_of(groups) if len(groups) > 1 else np.zeros(key.shape[0], int)

    # -- memory --------------------------------------------------------------------------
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

    def _propagators(
        self, keys: np.ndarray, dt: float
    ) -> tuple[list[ModalClasses], int, list[tuple[float, float, float]]]:
        """The classes of ``keys`` (c, 2) for ``dt``, from the cache or built (one batch)."""
        wanted = [(float(dt), float(r), float(h)) for r, h in keys]
        missing = [i for i, k in enumerate(wanted) if k not in self._cache]
        if missing:
            built = self.build_modal(keys[missing, 0], keys[missing, 1], dt)
            for j, i in enumerate(missing):
                self._cache[wanted[i]] = built.take(j)
        out = []
        for k in wanted:
            self._cache.move_to_end(k)
            out.append(self._cache[k])
        while len(self._cache) > max(self.cache_size, len(wanted)):
            self._cache.popitem(last=False)
        return out, len(missing), wanted

    # -- building ------------------------------------------------------------------------
    def bases(self, radius: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The modal bases of classes (radius, h): ``V`` and ``V^-1``, each (k, M, M).

        ``V = C^{-1/2} Q`` on the solved nodes (``Q`` the orthonormal eigenvectors of
        ``C^{-1/2} K C^{-1/2}``, eigenvalues ascending) and the identity on a held
        surface node; built alone or in a batch, bit for bit the same, so they are kept
        per class (the last :attr:`cache_size`) and built only where missing.
        """
        wanted = list(zip(radius.tolist(), h.tolist(), strict=True))
        missing = [i for i, key in enumerate(wanted) if key not in self._bases]
        if missing:
            V, V_inv = self._eigen(radius[missing], h[missing])[3:]
            for j, i in enumerate(missing):
                self._bases[wanted[i]] = (V[j], V_inv[j])
        for key in wanted:
            self._bases.move_to_end(key)
        while len(self._bases) > max(self.cache_size, len(wanted)):
            self._bases.popitem(last=False)
        return (
            np.stack([self._bases[key][0] for key in wanted]),
            np.stack([self._bases[key][1] for key in wanted]),
        )

    def _eigen(self, radius: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, ...]:
        """``K``, ``C``, the eigenvalues (k, mi), and the bases ``V``, ``V^-1`` (k, M, M)."""
        model = self.model
        m = model.n_nodes
        A, _ = model.linear_system(radius, h)
        C = model.capacity(radius)
        K = -A * C[:, :, None]  # symmetric conduction (+ Robin) matrix
        mi = m - 1 if model.dirichlet else m
        s = 1.0 / np.sqrt(C[:, :mi])  # C^{-1/2}
        lam, Q = np.linalg.eigh(s[:, :, None] * K[:, :mi, :mi] * s[:, None, :])
        V = np.zeros((radius.size, m, m))
        V_inv = np.zeros_like(V)
        V[:, :mi, :mi] = s[:, :, None] * Q  # C^{-1/2} Q
        V_inv[:, :mi, :mi] = np.swapaxes(Q, 1, 2) / s[:, None, :]  # Q^T C^{1/2}
        if model.dirichlet:
            V[:, m - 1, m - 1] = V_inv[:, m - 1, m - 1] = 1.0
        return K, C, lam, V, V_inv

    def build(self, radius: np.ndarray, h: np.ndarray, dt: float) -> np.ndarray:
        """Node-space propagator matrices for classes (radius, h) and step ``dt``.

        Returns
        -------
        P : ndarray, shape (k, M + 2, M + 2)
            Right-multiplies the row ``[T(0), u_s (W), q_source (W/m^3)]`` to give
            ``T(dt)``, the mean surface heat flow over the step (W) and ``T_mean`` at ``dt``
            (see :data:`SIDE_COLUMNS`).

        """
        return self._build(radius, h, dt)[0]

    def build_modal(self, radius: np.ndarray, h: np.ndarray, dt: float) -> ModalClasses:
        """The modal steps of classes (radius, h) for ``dt`` (see :class:`ModalClasses`).

        The same step as :meth:`build`'s matrices, in the bases of :meth:`bases`:
        ``V z'`` equals ``P^T [V z; u]``'s nodes to round-off.
        """
        return self._build(radius, h, dt)[1]

    def _build(self, radius: np.ndarray, h: np.ndarray, dt: float) -> tuple:
        model = self.model
        m = model.n_nodes
        k = radius.size
        K, C, lam, V, V_inv = self._eigen(radius, h)
        mi = m - 1 if model.dirichlet else m
        _, p1, p2 = phi_functions(-np.clip(lam, 0.0, None) * dt)
        e = np.exp(-np.clip(lam, 0.0, None) * dt)
        left, state_right = V[:, :mi, :mi], V_inv[:, :mi, :mi]  # C^{-1/2} Q, Q^T C^{1/2}
        force_right = np.swapaxes(left, 1, 2)  # Q^T C^{-1/2}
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
        drive = np.zeros((k, m))  # what the held node drives, per unit of it (K/K)
        if model.dirichlet:  # held surface node drives the interior
            f_s = -K[:, :mi, m - 1]
            drive[:, :mi] = (Gam @ f_s[:, :, None])[:, :, 0]
            full_T[:, :mi, m - 1] = drive[:, :mi]
            full_T[:, m - 1, m - 1] = 1.0
            mean_T[:, :mi, m - 1] = (Xi @ f_s[:, :, None])[:, :, 0]
            mean_T[:, m - 1, m - 1] = 1.0
        full_T[:, m:] = mean_T[:, [m - 1, m - 2]]
        full_U[:, m:] = mean_U[:, [m - 1, m - 2]]
        P = np.swapaxes(np.concatenate([full_T, full_U], axis=2), 1, 2)  # (k, M+2, M+2)
        state, mean_s, mean_in = P[:, :, :m], P[:, :, m], P[:, :, m + 1]
        if model.dirichlet and model.grid.scheme != "fv":  # the held node's whole row
            row = model.surface_row(radius)  # (k, M), W/K
            mean_all = np.concatenate([mean_T, mean_U], axis=2)  # (k, node, input)
            q_mean = np.einsum("ki,kij->kj", row, mean_all)
            q_size = np.einsum("ki,kij->kj", np.abs(row), np.abs(mean_all))
            q_mean[:, m + 1] -= cube(radius) * model.grid.volume[-1]
            q_size[:, m + 1] += cube(radius) * model.grid.volume[-1]
        elif model.dirichlet:  # what the held node conducts inward, less the source it absorbs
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
        volume = cube(radius) * model.grid.total_volume
        conserve(state, q_mean, q_size, C, volume, dt, mi)
        weights = model.grid.volume / model.grid.total_volume
        outputs = np.stack([q_mean, state @ weights], axis=2)
        P = np.ascontiguousarray(np.concatenate([state, outputs], axis=2))
        decay = np.expm1(-np.clip(lam, 0.0, None) * dt)
        modal = self._modal_parts(
            P, q_mean, q_size, decay, drive, (V, V_inv), C, volume, dt, mi, weights
        )
        return P, modal

    @staticmethod
    def _modal_parts(
        P: np.ndarray,
        q_mean: np.ndarray,
        q_size: np.ndarray,
        decay_dt: np.ndarray,
        drive: np.ndarray,
        bases: tuple[np.ndarray, np.ndarray],
        C: np.ndarray,
        volume: np.ndarray,
        dt: float,
        mi: int,
        weights: np.ndarray,
    ) -> ModalClasses:
        """The rows :data:`~.modal_kernels.ROWS` of the node propagator ``P`` (conserved).

        The modal step's own energy balance is closed as :func:`conserve` closes the
        node propagator's (the same split between the new state and ``Q_mean``), with
        the energy of a modal state ``w . z``, ``w = C V``: its correction of the state
        is the rank-one term ``a (r . z)`` (``a`` a uniform shift of the free nodes) and,
        for the inputs, a part of their gains. The new surface and centre nodes are
        ``P``'s, of the start state.
        """
        V, V_inv = bases
        k, m = V.shape[0], V.shape[1]
        coef = np.zeros((k, len(kernels.ROWS), m))
        keep = coef[:, kernels.KEEP]  # slow modes step in increments (see the kernel)
        keep[:, :mi] = decay_dt >= -0.5
        keep[:, mi:] = 1.0  # a held node stays
        decay = coef[:, kernels.DECAY]  # mu - keep
        decay[:, :mi] = np.where(keep[:, :mi] > 0.0, decay_dt, 1.0 + decay_dt)
        free = np.zeros(m)
        free[:mi] = 1.0
        shift = coef[:, kernels.A]
        shift[...] = V_inv @ free  # a uniform shift of the free nodes, K per K
        d = coef[:, kernels.D]
        d[...] = (V_inv @ drive[:, :, None])[:, :, 0]
        gains = V_inv @ np.swapaxes(P[:, m:, :m], 1, 2)  # (k, M, 2): per unit input
        w = (C[:, None, :] @ V)[:, 0]  # J/K per unit of each mode
        held_energy = (w * d).sum(axis=1)  # of the interior the held node drives
        capacity = C[:, :mi].sum(axis=1)

        def split(target, change, new_size, q_terms):
            """What of each residual goes into the state (K per unit input) and Q_mean (W)."""
            residual = target - change
            a, b = new_size**2, (dt * q_terms) ** 2
            to_state = np.divide(a, a + b, out=np.ones_like(a), where=a + b > 0.0)
            return to_state * residual / capacity[:, None], (1.0 - to_state) * residual / dt

        flow = (q_mean[:, None, :m] @ V)[:, 0]  # W per unit of each mode
        change = w * (decay + keep - 1.0)  # of the energy, J per unit of each mode
        change[:, m - 1] += held_energy
        new_size = np.abs(w * (decay + keep))
        new_size[:, m - 1] += (np.abs(w) * np.abs(d)).sum(axis=1)
        r, q_fix = split(dt * flow, change, new_size, (q_size[:, None, :m] @ np.abs(V))[:, 0])
        coef[:, kernels.R] = r
        coef[:, kernels.W_Q] = flow - q_fix
        target = dt * q_mean[:, m:]
        target[:, 1] += dt * volume
        to_gain, q_fix = split(
            target,
            (w[:, None, :] @ gains)[:, 0],
            (np.abs(w)[:, None, :] @ np.abs(gains))[:, 0],
            q_size[:, m:],
        )
        gains += shift[:, :, None] * to_gain[:, None, :]
        coef[:, kernels.G_S], coef[:, kernels.G_Q] = gains[:, :, 0], gains[:, :, 1]
        coef_u = np.zeros((k, len(kernels.INPUTS)))
        coef_u[:, :2] = q_mean[:, m:] - q_fix  # W per unit input
        for row, col, node in ((kernels.W_SURFACE, 2, m - 1), (kernels.W_CENTRE, 4, 0)):
            coef[:, row] = (P[:, None, :m, node] @ V)[:, 0]  # per unit of a start mode
            coef_u[:, col : col + 2] = P[:, m:, node]
        # the new mean m . z' and a bound of the nodes' spread about it, of the start
        # state: z'_k = (c_k + decay_k) z_k + a_k (r . z) + d_k z_h + g_k . (u_s, q)
        mean = weights @ V  # (k, M): the mean temperature of a modal state
        bound = np.abs(V - mean[:, None, :]).max(axis=1)  # max_i |T_i - m . z| per |z_k|
        stays = keep + decay
        w_mean = mean * stays + (mean * shift).sum(axis=1)[:, None] * r
        w_mean[:, m - 1] += (mean * d).sum(axis=1)
        w_spread = bound * np.abs(stays)
        w_spread[:, m - 1] += (bound * np.abs(d)).sum(axis=1)
        coef[:, kernels.W_MEAN], coef[:, kernels.W_SPREAD] = w_mean, w_spread
        coef_u[:, 6] = (mean * gains[:, :, 0]).sum(axis=1)
        coef_u[:, 7] = (mean * gains[:, :, 1]).sum(axis=1)
        coef_u[:, 8] = (bound * np.abs(gains[:, :, 0])).sum(axis=1)
        coef_u[:, 9] = (bound * np.abs(gains[:, :, 1])).sum(axis=1)
        coef_u[:, 10] = (bound * np.abs(shift)).sum(axis=1)  # per |r . z|
        return ModalClasses(
            np.ascontiguousarray(coef),
            np.ascontiguousarray(coef_u),
            np.ascontiguousarray(V),
            np.ascontiguousarray(V_inv),
        )


def labels_of(groups: list) -> np.ndarray:
    """Each row's group index, shape (n,), from :func:`group_rows`' groups."""
    n = sum(g.stop - g.start if isinstance(g, slice) else g.size for g in groups)
    labels = np.empty(n, np.int64)
    for c, rows in enumerate(groups):
        labels[rows] = c
    return labels
