"""The particles a server holds and the operations on them, free of any transport.

:class:`ParticleSystem` ties a :class:`~parscale.server.scene.Scene`, the
:class:`~parscale.server.store.ParticleStore`, the heat model and the chosen
integrator together. Every operation validates all of its input before it
changes anything; errors name the field, the ids and what was expected.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from parscale.protocol.errors import ErrorCode, ParscaleError
from parscale.protocol.fields import OUTPUT_FIELDS
from parscale.server.integrators import INTEGRATORS, StepReport
from parscale.server.models.heat import HeatConduction, cube
from parscale.server.scene import NON_NEGATIVE, TEMPERATURES, Scene
from parscale.server.store import ParticleStore, as_id_array

DEFAULT_OUTPUTS = ("T_surface", "T_centre", "T_mean", "Q_surface")


@dataclass
class AdvanceResult:
    """Outcome of :meth:`ParticleSystem.advance` for the ids given, in their order.

    Attributes
    ----------
    ids : ndarray of int64, shape (k,)
    ok : ndarray of bool, shape (k,)
        False where the integrator failed; those particles kept their start state and time.
    outputs : dict of str to ndarray
        Requested outputs (see :data:`parscale.protocol.fields.OUTPUT_FIELDS`).
    report : StepReport
        Integrator report (method, counters, wall time).

    """

    ids: np.ndarray
    ok: np.ndarray
    outputs: dict[str, np.ndarray]
    report: StepReport
    failed_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))


@dataclass
class SystemState:
    """Everything needed to continue a :class:`ParticleSystem` bit for bit (arrays in row order).

    Attributes
    ----------
    ids : ndarray of int64, shape (n,)
    radius : ndarray, shape (n,)
        m.
    time : ndarray, shape (n,)
        Each particle's own time, s.
    T : ndarray, shape (n, M)
        Node temperatures, K, centre first.
    Q_surface : ndarray, shape (n,)
        Mean heat flow into each particle over its last step, W.
    boundary : dict of str to ndarray, shape (n,)
        Held boundary values, one entry per boundary field of the scene.
    integrator : str
        Integrator name in use.
    integrator_state : dict of str to ndarray
        What the integrator remembers between steps and bases its choices on:
        ``exact_cache`` (c, 3) = (dt s, radius m, h W/(m^2 K)) of the cached propagator
        classes, least recently used first; ``auto_last_keys`` (k, 2) = (radius, h) of
        the classes ``auto`` saw in its last step. Missing when the integrator has none.
    counters : dict
        ``steps``, ``particle_steps``, ``methods`` (dict) and ``integrator_totals`` (dict).

    """

    ids: np.ndarray
    radius: np.ndarray
    time: np.ndarray
    T: np.ndarray
    Q_surface: np.ndarray
    boundary: dict[str, np.ndarray]
    integrator: str
    integrator_state: dict[str, np.ndarray] = field(default_factory=dict)
    counters: dict[str, Any] = field(default_factory=dict)


def row_block(rows: np.ndarray) -> slice | np.ndarray:
    """``slice(a, b)`` when ``rows`` is the ascending block ``a, a+1, ..., b-1``, else ``rows``.

    A DEM rank sends its particles in the order it added them, so its rows are one
    block and the store can be read and written through views instead of gathers.
    """
    if rows.size and rows[-1] - rows[0] + 1 == rows.size and (
            rows.size == 1 or bool((np.diff(rows) == 1).all())):
        return slice(int(rows[0]), int(rows[-1]) + 1)
    return rows


def per_particle(name: str, value, k: int, ids: np.ndarray | None = None) -> np.ndarray:
    """Return ``value`` as a finite float64 array of shape (k,) (scalars broadcast)."""
    arr = np.asarray(value, dtype=float) if not isinstance(value, np.ndarray) else value
    if arr.ndim == 0:
        arr = np.full(k, float(arr))
    if arr.shape != (k,):
        raise ParscaleError(ErrorCode.SHAPE_MISMATCH,
                            f"expected shape ({k},) (one value per id), got {arr.shape}", name)
    if arr.dtype.kind not in "fiu":
        raise ParscaleError(ErrorCode.SHAPE_MISMATCH, f"expected real numbers, got {arr.dtype}",
                            name)
    arr = arr.astype(float, copy=False)
    bad = ~np.isfinite(arr)
    if bad.any():
        raise ParscaleError(ErrorCode.INVALID_VALUE, "expected finite values, got NaN or inf",
                            name, ids[bad] if ids is not None else None)
    return arr


def check_positive(name: str, arr: np.ndarray, ids: np.ndarray, strict: bool) -> None:
    """Raise INVALID_VALUE naming the ids where ``arr`` is negative (or zero if ``strict``)."""
    bad = arr <= 0 if strict else arr < 0
    if bad.any():
        relation = "> 0" if strict else ">= 0"
        raise ParscaleError(ErrorCode.INVALID_VALUE,
                            f"expected {relation}, got {arr[bad][:5].tolist()}", name, ids[bad])


class ParticleSystem:
    """All particles of one scene.

    Parameters
    ----------
    scene : Scene
        Validated scene.
    integrator : str, optional
        Overrides ``scene.solver.integrator``.

    """

    def __init__(self, scene: Scene, integrator: str | None = None) -> None:
        self.scene = scene
        self.model = HeatConduction(scene.grid, scene.material, scene.boundary.kind)
        name = integrator or scene.solver.integrator
        if name not in INTEGRATORS:
            raise ParscaleError(ErrorCode.CONFIG, f"unknown integrator {name!r}; known: "
                                f"{', '.join(INTEGRATORS)}", "solver.integrator")
        self.integrator = INTEGRATORS[name](self.model, scene.solver)
        self.store = ParticleStore(scene.grid.nodes, scene.boundary.defaults)
        self.steps = 0
        self.particle_steps = 0
        self.method_counts: dict[str, int] = {}

    @property
    def n(self) -> int:
        """Number of particles held."""
        return self.store.n

    # -- membership ----------------------------------------------------------
    def add(self, ids, radius, T_initial, time=0.0) -> None:
        """Add particles.

        Parameters
        ----------
        ids : array_like of int, shape (k,)
            New, unique global ids.
        radius : float or array_like, shape (k,)
            Radii in m (> 0).
        T_initial : float, array_like of shape (k,) or (k, M)
            Uniform initial temperature per particle, or a full profile, in K (> 0).
        time : float or array_like, shape (k,)
            Each particle's start time in s.

        """
        ids = as_id_array(ids)
        k = ids.size
        radius = per_particle("radius", radius, k, ids)
        check_positive("radius", radius, ids, strict=True)
        time = per_particle("time", time, k, ids)
        T = np.asarray(T_initial, dtype=float)
        m = self.scene.grid.nodes
        if T.ndim == 2:
            if T.shape != (k, m):
                raise ParscaleError(ErrorCode.SHAPE_MISMATCH,
                                    f"expected shape ({k}, {m}) for a profile, got {T.shape}",
                                    "T_initial")
            flat = T
        else:
            flat = per_particle("T_initial", T, k, ids)[:, None]
        bad = ~(np.isfinite(flat) & (flat > 0)).all(axis=1)
        if bad.any():
            raise ParscaleError(ErrorCode.INVALID_VALUE, "expected finite temperatures > 0 K",
                                "T_initial", ids[bad])
        self.store.add(ids, radius, np.broadcast_to(flat, (k, m)), time)

    def remove(self, ids) -> None:
        """Remove particles by id (all must exist)."""
        self.store.remove(as_id_array(ids))

    # -- boundary data ---------------------------------------------------------
    def _validated_boundary(self, ids: np.ndarray,
                            boundary: Mapping[str, object]) -> dict[str, np.ndarray]:
        accepted = self.scene.boundary.fields
        values = {}
        for name, value in boundary.items():
            if name not in accepted:
                raise ParscaleError(ErrorCode.UNKNOWN_FIELD,
                                    f"not a boundary field of this {self.scene.boundary.kind!r} "
                                    f"scene; accepted: {', '.join(accepted)}", name)
            arr = per_particle(name, value, ids.size, ids)
            if name in TEMPERATURES:
                check_positive(name, arr, ids, strict=True)
            elif name in NON_NEGATIVE:
                check_positive(name, arr, ids, strict=False)
            values[name] = arr
        return values

    def set_boundary(self, ids, **boundary) -> None:
        """Set held boundary values of the given particles (``T_reset`` resets now)."""
        ids = as_id_array(ids)
        rows = self.store.rows(ids)
        values = self._validated_boundary(ids, boundary)
        self._apply_boundary(rows, values)

    def _apply_boundary(self, rows: np.ndarray, values: Mapping[str, np.ndarray]) -> None:
        for name, arr in values.items():
            if name == "T_reset":
                self.store.T[rows] = arr[:, None]
            else:
                self.store.boundary(name)[rows] = arr

    def check_time(self, ids: np.ndarray, rows: np.ndarray, t) -> None:
        """Refuse the request if the client's time ``t`` differs from the particles' times."""
        t = per_particle("t", t, ids.size, ids)
        own = self.store.time[rows]
        bad = np.abs(own - t) > 1e-9 * np.maximum(1.0, np.abs(own))
        if bad.any():
            raise ParscaleError(ErrorCode.TIME_MISMATCH,
                                f"client time {t[bad][0]!r} s differs from the particle time "
                                f"{own[bad][0]!r} s", "t", ids[bad])

    # -- stepping ----------------------------------------------------------------
    def advance(self, ids, dt: float, boundary: Mapping[str, object] | None = None, *,
                t=None, outputs: Iterable[str] = DEFAULT_OUTPUTS) -> AdvanceResult:
        """Advance the given particles by one coupling step ``dt``.

        Parameters
        ----------
        ids : array_like of int, shape (k,)
            Particles to step (unique, all held).
        dt : float
            Coupling step in s (> 0).
        boundary : mapping of str to float or ndarray of shape (k,), optional
            New boundary values (:data:`~parscale.protocol.fields.BOUNDARY_FIELDS`); fields
            not given keep their held values.
        t : float or ndarray of shape (k,), optional
            The time the caller believes the particles are at; a mismatch is refused.
        outputs : iterable of str
            Names from :data:`~parscale.protocol.fields.OUTPUT_FIELDS` to return.

        """
        ids = as_id_array(ids)
        rows = self.store.rows(ids)
        if isinstance(dt, bool) or not isinstance(dt, int | float | np.floating) or \
                not np.isfinite(dt) or dt <= 0:
            raise ParscaleError(ErrorCode.INVALID_VALUE, f"expected a finite dt > 0 s, got {dt!r}",
                                "dt")
        dt = float(dt)
        outputs = self._check_outputs(outputs)
        values = self._validated_boundary(ids, boundary or {})
        if t is not None:
            self.check_time(ids, rows, t)
        # everything is valid: from here on, state changes
        self._apply_boundary(rows, values)
        store = self.store
        sel = row_block(rows)             # a slice for a contiguous block: views, no gather
        view = isinstance(sel, slice)
        T = store.T[sel]
        radius = store.radius[sel]
        bc = {name: store.boundary(name)[sel] for name in store.boundary_names}
        surface_start = T[:, -1].copy()
        jump = 0.0
        if self.model.dirichlet:
            jump = self.model.capacity_unit[-1] * cube(radius) * (bc["T_wall"] - surface_start)
            T[:, -1] = bc["T_wall"]
        report = self.integrator.advance(T, radius, bc, dt)   # writes only successful rows
        ok = report.ok
        all_ok = bool(ok.all())
        if not all_ok:
            T[~ok, -1] = surface_start[~ok]
        q_mean = report.Q_mean + jump / dt
        if not view:
            store.T[rows] = T
        done = sel if all_ok else rows[ok]
        store.Q_surface[done] = q_mean if all_ok else q_mean[ok]
        store.time[done] += dt
        self.steps += 1
        self.particle_steps += int(ok.sum())
        for method, count in report.methods.items():
            self.method_counts[method] = self.method_counts.get(method, 0) + count
        return AdvanceResult(ids, ok, self.outputs(ids, outputs, rows=rows, sel=sel), report,
                             ids[~ok])

    # -- outputs -----------------------------------------------------------------
    @staticmethod
    def _check_outputs(names: Iterable[str]) -> tuple[str, ...]:
        names = tuple(names)
        for name in names:
            if name not in OUTPUT_FIELDS:
                raise ParscaleError(ErrorCode.UNKNOWN_FIELD,
                                    f"unknown output; known: {', '.join(OUTPUT_FIELDS)}", name)
        return names

    def outputs(self, ids, names: Iterable[str] = DEFAULT_OUTPUTS, *,
                rows: np.ndarray | None = None,
                sel: slice | np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Current per-particle outputs for ``ids`` (see ``OUTPUT_FIELDS``), in the order of ids."""
        names = self._check_outputs(names)
        if rows is None:
            ids = as_id_array(ids)
            rows = self.store.rows(ids)
        s = self.store
        if sel is None:
            sel = row_block(rows)
        view = isinstance(sel, slice)
        # a contiguous block: read the store through views (copies only what leaves)
        take = (lambda a: a[sel].copy()) if view else (lambda a: a[rows])
        T = s.T[sel] if view else None

        def profile() -> np.ndarray:
            return T if T is not None else s.T[rows]

        getters = {
            "T_surface": lambda: take(s.T[:, -1]),
            "T_centre": lambda: take(s.T[:, 0]),
            "T_mean": lambda: self.model.mean_temperature(profile()),
            "Q_surface": lambda: take(s.Q_surface),
            "energy": lambda: self.model.energy(profile(), s.radius[sel]),
            "time": lambda: take(s.time),
            "radius": lambda: take(s.radius),
            "T_profile": lambda: take(s.T),
        }
        return {name: np.ascontiguousarray(getters[name]()) for name in names}

    def stats(self) -> dict:
        """Counts and integrator totals."""
        return {
            "particles": self.n,
            "steps": self.steps,
            "particle_steps": self.particle_steps,
            "integrator": self.integrator.name,
            "methods": dict(self.method_counts),
            "counters": dict(self.integrator.totals),
        }

    # -- checkpoint support --------------------------------------------------------
    def export_state(self) -> SystemState:
        """Copy of the whole state, in store row order (see :class:`SystemState`)."""
        s = self.store
        return SystemState(
            ids=s.ids.copy(), radius=s.radius.copy(), time=s.time.copy(), T=s.T.copy(),
            Q_surface=s.Q_surface.copy(),
            boundary={name: s.boundary(name).copy() for name in s.boundary_names},
            integrator=self.integrator.name,
            integrator_state=self.integrator.export_memory(),
            counters={"steps": self.steps, "particle_steps": self.particle_steps,
                      "methods": dict(self.method_counts),
                      "integrator_totals": dict(self.integrator.totals)})

    @classmethod
    def from_state(cls, scene: Scene, state: SystemState,
                   integrator: str | None = None) -> ParticleSystem:
        """A new system holding ``state``, validated as strictly as ``add`` and ``set``.

        Rows keep their order, so a restored system steps bit for bit like the one
        that was saved. ``integrator`` overrides ``state.integrator``; the integrator's
        remembered classes are restored only when the name is unchanged.

        Raises
        ------
        ParscaleError
            Naming the field that is wrong (shape, NaN, T <= 0, duplicate id, ...).

        """
        system = cls(scene, integrator or state.integrator)
        names = system.store.boundary_names
        if set(state.boundary) != set(names):
            raise ParscaleError(ErrorCode.CONFIG, f"expected the boundary fields of a "
                                f"{scene.boundary.kind!r} scene ({', '.join(names)}), got "
                                f"{', '.join(state.boundary) or 'none'}", "boundary")
        ids = as_id_array(state.ids)
        T = np.asarray(state.T, dtype=float)
        if T.ndim != 2:
            raise ParscaleError(ErrorCode.SHAPE_MISMATCH,
                                f"expected shape ({ids.size}, {scene.grid.nodes}), got {T.shape}",
                                "T")
        system.add(ids, state.radius, T, state.time)
        values = system._validated_boundary(ids, state.boundary)
        q = per_particle("Q_surface", state.Q_surface, ids.size, ids)
        rows = np.arange(ids.size)
        system._apply_boundary(rows, values)
        system.store.Q_surface[:] = q
        c = state.counters
        system.steps = int(c.get("steps", 0))
        system.particle_steps = int(c.get("particle_steps", 0))
        system.method_counts = {str(k): int(v) for k, v in c.get("methods", {}).items()}
        system.integrator.totals = {str(k): int(v)
                                    for k, v in c.get("integrator_totals", {}).items()}
        if system.integrator.name == state.integrator:
            system.integrator.import_memory(state.integrator_state)
        return system

