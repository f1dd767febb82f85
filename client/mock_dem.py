"""A small soft-sphere DEM with contact heat conduction, for coupling tests and demos.

Pure numpy/scipy, no sockets: :class:`MockDEM` moves spheres and computes the heat
they exchange through their contacts; :mod:`parscale.client.coupling` connects it
to a parscale server the way the LIGGGHTS driver connects LIGGGHTS.

Mechanics
    Spheres in an axis-aligned box ``[0, L)``, periodic along the chosen axes and
    closed by flat walls along the others (a bed on a floor: walls along z plus
    gravity). Linear spring-dashpot normal contacts, frictionless, force
    ``f_n = max(k delta - gamma v_n, 0)`` with ``gamma`` from the restitution
    coefficient ``e`` and the pair's effective mass; velocity-Verlet time stepping;
    contact candidates from :class:`scipy.spatial.cKDTree` (periodic ``boxsize``
    along periodic axes) with a Verlet skin. Everything is vectorised over
    particles and contacts.

Contact conduction (LIGGGHTS ``fix heat/gran/conduction``, ``contact_area overlap``,
``src/fix_heat_gran_conduction.cpp`` of LIGGGHTS-PUBLIC)::

    q_ij = (T_j - T_i) * 4 k_i k_j / (k_i + k_j) * sqrt(A_ij)        W, into particle i
    A_ij = pi a^2,   a^2 = -(d-R_i-R_j)(d+R_i-R_j)(d-R_i+R_j)(d+R_i+R_j) / (4 d^2)

``a`` is the radius of the circle in which the two sphere surfaces intersect, at
centre distance ``d`` (LIGGGHTS writes ``A`` directly as ``-pi/4 (...)/r^2``). For a
small overlap ``delta = R_i + R_j - d`` this is ``a^2 = 2 R_eff delta + O(delta^2)``
with ``R_eff = R_i R_j / (R_i + R_j)``. ``ContactLaw(area="hertz")`` uses the Hertz
contact radius ``a^2 = R_eff delta`` instead (half the area). ``Q_contact_i =
sum_j q_ij`` is antisymmetric: the flows of all particles sum to zero to round-off.
Walls are adiabatic. ``T`` is the temperature that drives conduction (LIGGGHTS
``Temp``); in a coupled run the client writes the server's surface temperature
into it. ``heat`` accumulates ``Q_contact dt`` (J) until reset, like LIGGGHTS
``fix ave/atom`` of ``heatFlux``.

Per-particle convection data ``T_fluid`` (K) and ``h_fluid`` (W/(m^2 K)) are carried
for the coupling; the DEM itself has no thermal mass. Particles are inserted and
removed during the run (scheduled by time, or removed on leaving a region); ids
are global and never reused. Every change is reported as a :class:`ParticleBatch`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike
from scipy.spatial import cKDTree

#: Contact-area laws: LIGGGHTS' sphere-intersection circle, or the Hertz contact radius.
AREA_LAWS = ("overlap", "hertz")
#: Per-particle arrays every particle has: name -> (trailing shape, dtype).
BUILTIN = {
    "id": ((), np.int64),
    "x": ((3,), float),
    "v": ((3,), float),
    "force": ((3,), float),
    "radius": ((), float),
    "mass": ((), float),
    "conductivity": ((), float),
    "T": ((), float),
    "T_fluid": ((), float),
    "h_fluid": ((), float),
    "Q_contact": ((), float),
    "heat": ((), float),
    "t_insert": ((), float),
}


@dataclass(frozen=True)
class Box:
    """The simulation box ``[0, size)``.

    Parameters
    ----------
    size : sequence of 3 float
        Edge lengths in m.
    periodic : sequence of 3 bool
        Periodic axes; the others are closed by flat walls at 0 and ``size``.

    """

    size: tuple[float, float, float]
    periodic: tuple[bool, bool, bool] = (True, True, True)

    def __post_init__(self) -> None:
        size = tuple(float(s) for s in self.size)
        if len(size) != 3 or not all(np.isfinite(s) and s > 0 for s in size):
            raise ValueError(f"box size must be 3 finite lengths > 0 m, got {self.size}")
        if len(self.periodic) != 3:
            raise ValueError(f"periodic must have 3 entries, got {self.periodic}")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "periodic", tuple(bool(p) for p in self.periodic))
        object.__setattr__(
            self,
            "_axes",
            (np.flatnonzero(self.periodic), np.flatnonzero(~np.asarray(self.periodic))),
        )

    @property
    def lengths(self) -> np.ndarray:
        """Edge lengths in m, shape (3,)."""
        return np.array(self.size)

    @property
    def periodic_axes(self) -> np.ndarray:
        """Indices of the periodic axes."""
        return self._axes[0]

    @property
    def wall_axes(self) -> np.ndarray:
        """Indices of the axes closed by walls."""
        return self._axes[1]

    @property
    def tree_boxsize(self) -> np.ndarray:
        """``boxsize`` for cKDTree: the length on periodic axes, 0 (not periodic) elsewhere."""
        return np.where(self.periodic, self.lengths, 0.0)

    @property
    def volume(self) -> float:
        """Box volume in m^3."""
        return float(np.prod(self.size))

    def wrap(self, x: np.ndarray) -> np.ndarray:
        """Positions (m, shape (n, 3)) mapped into ``[0, L)`` along periodic axes (a copy)."""
        w = np.array(x, float)
        per = self.periodic_axes
        if per.size == 3:
            L = self.lengths
            np.mod(w, L, out=w)
            w[w >= L] -= np.broadcast_to(L, w.shape)[w >= L]  # mod can round up to L
        else:
            L = self.lengths[per]
            sub = np.mod(w[:, per], L)
            w[:, per] = np.where(sub >= L, sub - L, sub)
        return w

    def minimum_image(self, d: np.ndarray) -> np.ndarray:
        """Separation vectors (m, shape (c, 3)) reduced to the nearest periodic image."""
        per = self.periodic_axes
        if per.size == 3:
            L = self.lengths
            return d - L * np.round(d / L)
        out = np.array(d, float)
        L = self.lengths[per]
        out[:, per] -= L * np.round(out[:, per] / L)
        return out


@dataclass(frozen=True)
class ContactLaw:
    """Normal contact mechanics and the contact-area law of conduction.

    Parameters
    ----------
    stiffness : float
        Linear normal spring constant k, N/m.
    restitution : float
        Normal coefficient of restitution e in (0, 1].
    area : str
        ``"overlap"`` (LIGGGHTS: sphere-intersection circle) or ``"hertz"``
        (``a^2 = R_eff delta``).

    """

    stiffness: float = 2000.0
    restitution: float = 0.7
    area: str = "overlap"

    def __post_init__(self) -> None:
        if not (np.isfinite(self.stiffness) and self.stiffness > 0):
            raise ValueError(f"stiffness must be > 0 N/m, got {self.stiffness}")
        if not 0.0 < self.restitution <= 1.0:
            raise ValueError(f"restitution must be in (0, 1], got {self.restitution}")
        if self.area not in AREA_LAWS:
            raise ValueError(f"area must be one of {AREA_LAWS}, got {self.area!r}")

    @property
    def damping_ratio(self) -> float:
        """Dimensionless damping ratio zeta of the spring-dashpot that gives ``restitution``."""
        ln_e = np.log(self.restitution)
        return float(-ln_e / np.sqrt(np.pi**2 + ln_e**2))


@dataclass(frozen=True)
class Contacts:
    """Particle-particle contacts at one instant (arrays of shape (c,) unless noted).

    Attributes
    ----------
    i, j : ndarray of int
        Rows of the two particles, ``i < j``.
    distance : ndarray
        Centre distance d (minimum image), m.
    overlap : ndarray
        ``R_i + R_j - d > 0``, m.
    normal : ndarray, shape (c, 3)
        Unit vector from i to j.
    area : ndarray
        Contact area ``A_ij = pi a^2`` of the conduction law, m^2.
    conductance : ndarray
        ``4 k_i k_j / (k_i + k_j) sqrt(A_ij)``, W/K.

    """

    i: np.ndarray
    j: np.ndarray
    distance: np.ndarray
    overlap: np.ndarray
    normal: np.ndarray
    area: np.ndarray
    conductance: np.ndarray

    @property
    def count(self) -> int:
        """Number of contacts."""
        return int(self.i.size)


@dataclass(frozen=True)
class ParticleBatch:
    """Particles inserted or removed together.

    Attributes
    ----------
    kind : str
        ``"insert"`` or ``"remove"``.
    time : float
        s: insertion time (the particles take part in the DEM step starting then) or
        removal time (they took part in every step before it).
    ids : ndarray of int64, shape (k,)
        Global ids.
    data : dict of str to ndarray
        Every per-particle array of these particles at that moment (``x``, ``radius``,
        ``T``, ``heat``, registered extras, ...), rows in the order of ``ids``.

    """

    kind: str
    time: float
    ids: np.ndarray
    data: dict[str, np.ndarray] = field(repr=False)


@dataclass(frozen=True)
class _Insertion:
    time: float
    count: int
    radius: float | Sequence[float]
    region: tuple[np.ndarray, np.ndarray] | None
    values: dict


@dataclass(frozen=True)
class _Removal:
    time: float
    ids: np.ndarray | None
    count: int


class MockDEM:
    """Soft spheres in a box with contact conduction.

    Parameters
    ----------
    box : Box
        Domain and periodicity.
    dt : float
        DEM time step, s (see :meth:`collision_time`: about 1/20 of it is safe).
    density : float
        Particle density for the masses, kg/m^3.
    contact : ContactLaw
        Normal contact mechanics and conduction area law.
    gravity : sequence of 3 float
        Acceleration, m/s^2.
    frozen : bool
        Keep positions fixed (no mechanics): contacts are found once per change of the
        particle set; the heat flows still follow ``T``.
    keep : tuple of two sequences of 3 float, optional
        Region ``[lo, hi)`` (m); a particle whose centre leaves it is removed.
    skin : float, optional
        Verlet skin of the contact candidate list, m (default 0.3 of the first
        inserted mean radius).
    seed : int, optional
        Seed of the random generator used for placement and random removals.
    time : float
        Start time, s.
    first_id : int
        Global id of the first particle inserted; ids then count up and are never reused.

    Notes
    -----
    Per-particle arrays (``ids``, ``x``, ``v``, ``radius``, ``T``, ...) are replaced
    whenever particles are inserted or removed: index them afresh after each step.

    """

    def __init__(
        self,
        box: Box,
        dt: float,
        *,
        density: float,
        contact: ContactLaw | None = None,
        gravity: Sequence[float] = (0.0, 0.0, 0.0),
        frozen: bool = False,
        keep: tuple[Sequence[float], Sequence[float]] | None = None,
        skin: float | None = None,
        seed: int | None = None,
        time: float = 0.0,
        first_id: int = 0,
    ) -> None:
        if not (np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be > 0 s, got {dt}")
        if not (np.isfinite(density) and density > 0):
            raise ValueError(f"density must be > 0 kg/m^3, got {density}")
        self.box = box
        self.dt = float(dt)
        self.density = float(density)
        self.contact = contact or ContactLaw()
        self.gravity = np.asarray(gravity, float).reshape(3)
        self.frozen = bool(frozen)
        self.keep = (
            None if keep is None else (np.asarray(keep[0], float), np.asarray(keep[1], float))
        )
        self.skin = skin
        self.rng = np.random.default_rng(seed)
        self.t_start = float(time)
        self.n_steps = 0
        self.first_id = int(first_id)
        self.next_id = self.first_id
        self.shortfall = 0  # scheduled insertions that found no room
        self._data = {k: np.zeros((0, *shape), dtype) for k, (shape, dtype) in BUILTIN.items()}
        self._defaults: dict[str, float] = {}
        self._events: list[ParticleBatch] = []
        self._insertions: list[_Insertion] = []
        self._removals: list[_Removal] = []
        self._pairs: np.ndarray | None = None  # candidate pairs (p, 2)
        self._moved = np.zeros((0, 3))  # displacement since the list was built
        self._frozen_contacts: Contacts | None = None
        self._force_stale = True

    # -- per-particle arrays ---------------------------------------------------
    @property
    def time(self) -> float:
        """Current time, s."""
        return self.t_start + self.n_steps * self.dt

    @property
    def n(self) -> int:
        """Particles present."""
        return int(self._data["id"].size)

    def array(self, name: str) -> np.ndarray:
        """The per-particle array ``name`` (built-in or registered), first axis over particles."""
        return self._data[name]

    ids = property(lambda self: self._data["id"], doc="Global ids, shape (n,).")
    x = property(lambda self: self._data["x"], doc="Positions in [0, L), m, shape (n, 3).")
    v = property(lambda self: self._data["v"], doc="Velocities, m/s, shape (n, 3).")
    radius = property(lambda self: self._data["radius"], doc="Radii, m, shape (n,).")
    mass = property(lambda self: self._data["mass"], doc="Masses, kg, shape (n,).")
    T = property(
        lambda self: self._data["T"],
        doc="Temperature driving contact conduction (LIGGGHTS Temp), K, shape (n,).",
    )
    T_fluid = property(lambda self: self._data["T_fluid"], doc="Fluid temperature, K, (n,).")
    h_fluid = property(
        lambda self: self._data["h_fluid"], doc="Heat-transfer coefficient, W/(m^2 K), shape (n,)."
    )
    conductivity = property(
        lambda self: self._data["conductivity"],
        doc="Thermal conductivity of each particle, W/(m K), (n,).",
    )
    Q_contact = property(
        lambda self: self._data["Q_contact"],
        doc="Contact heat flow of the last step, W, + into the particle, (n,).",
    )
    heat = property(
        lambda self: self._data["heat"],
        doc="Contact heat accumulated since the last reset, J, shape (n,).",
    )

    def register(
        self, name: str, default: float = 0.0, dtype: type = float, shape: tuple[int, ...] = ()
    ) -> None:
        """Add a per-particle array (like LIGGGHTS ``fix property/atom``) set to ``default``.

        ``shape`` is the trailing shape of each particle's value: ``(k,)`` for ``k``
        components (e.g. one per species), ``()`` for a scalar.
        """
        if name in self._data:
            raise ValueError(f"per-particle array {name!r} exists already")
        self._data[name] = np.full((self.n, *shape), default, dtype)
        self._defaults[name] = default

    def rows(self, ids: ArrayLike) -> np.ndarray:
        """Rows of the given ids (all must be present)."""
        ids = np.asarray(ids, np.int64)
        order = np.argsort(self.ids)
        pos = np.searchsorted(self.ids, ids, sorter=order)
        pos = np.minimum(pos, max(self.n - 1, 0))
        rows = order[pos] if self.n else np.zeros(0, np.int64)
        if rows.size != ids.size or (ids.size and not np.array_equal(self.ids[rows], ids)):
            raise KeyError(f"ids not present: {np.setdiff1d(ids, self.ids)[:10].tolist()}")
        return rows

    # -- insertion and removal ---------------------------------------------------
    def insert(
        self,
        x: ArrayLike,
        radius: ArrayLike,
        *,
        v: ArrayLike = 0.0,
        T: ArrayLike = 300.0,
        conductivity: ArrayLike = 1.0,
        T_fluid: ArrayLike = 300.0,
        h_fluid: ArrayLike = 0.0,
        **extra: ArrayLike,
    ) -> np.ndarray:
        """Insert particles now; returns their new global ids.

        Parameters
        ----------
        x : array_like, shape (k, 3)
            Centres, m (wrapped into the box along periodic axes).
        radius : float or array_like, shape (k,)
            Radii, m.
        v : float or array_like, shape (k, 3)
            Velocities, m/s.
        T, conductivity, T_fluid, h_fluid : float or array_like, shape (k,)
            Initial temperature (K), conductivity (W/(m K)), fluid temperature (K) and
            heat-transfer coefficient (W/(m^2 K)).
        **extra : float or array_like, shape (k,)
            Values of registered arrays (others get their default).

        """
        x = (
            np.asarray(x, float).reshape(-1, 3)
            if np.size(x) == 0
            else np.atleast_2d(np.asarray(x, float))
        )
        k = x.shape[0]
        if x.shape != (k, 3) or not np.isfinite(x).all():
            raise ValueError(f"x must be finite with shape (k, 3), got {x.shape}")
        r = np.broadcast_to(np.asarray(radius, float), (k,)).copy()
        if not (np.isfinite(r) & (r > 0)).all():
            raise ValueError("radius must be finite and > 0 m")
        if self.skin is None:
            self.skin = 0.3 * float(r.mean()) if k else None
        new = {
            "id": np.arange(self.next_id, self.next_id + k, dtype=np.int64),
            "x": self.box.wrap(x),
            "v": np.broadcast_to(np.asarray(v, float), (k, 3)),
            "force": np.zeros((k, 3)),
            "radius": r,
            "mass": self.density * 4.0 / 3.0 * np.pi * r**3,
            "T": T,
            "conductivity": conductivity,
            "T_fluid": T_fluid,
            "h_fluid": h_fluid,
            "Q_contact": 0.0,
            "heat": 0.0,
            "t_insert": self.time,
        }
        unknown = set(extra) - set(self._defaults)
        if unknown:
            raise ValueError(f"unknown per-particle arrays {sorted(unknown)}; register them first")
        for name, default in self._defaults.items():
            new[name] = extra.get(name, default)
        for name, value in new.items():
            arr = self._data[name]
            block = np.broadcast_to(np.asarray(value, arr.dtype), (k, *arr.shape[1:]))
            self._data[name] = np.concatenate([arr, block])
        self.next_id += k
        self._moved = np.concatenate([self._moved, np.zeros((k, 3))])
        self._changed()
        rows = np.arange(self.n - k, self.n)
        if k:
            self._events.append(
                ParticleBatch("insert", self.time, self.ids[rows].copy(), self._snapshot(rows))
            )
        return self.ids[rows].copy()

    def remove(self, ids: ArrayLike) -> ParticleBatch:
        """Remove particles now; returns what they were (their arrays at removal)."""
        rows = self.rows(ids)
        batch = ParticleBatch("remove", self.time, self.ids[rows].copy(), self._snapshot(rows))
        if rows.size == 0:
            return batch
        keep = np.ones(self.n, bool)
        keep[rows] = False
        for name in self._data:
            self._data[name] = self._data[name][keep]
        self._moved = self._moved[keep]
        self._changed()
        self._events.append(batch)
        return batch

    def fill(
        self,
        count: int,
        radius: float | Sequence[float],
        *,
        region: tuple[Sequence[float], Sequence[float]] | None = None,
        velocity: Sequence[float] = (0.0, 0.0, 0.0),
        speed: float = 0.0,
        strict: bool = True,
        **values: ArrayLike,
    ) -> np.ndarray:
        """Insert ``count`` particles at random free places of ``region`` (default: the box).

        ``radius`` is one value or a discrete distribution: values (m) drawn with equal
        probability, like LIGGGHTS ``particledistribution/discrete``. Candidate places
        are the sites of a randomly shifted, jittered lattice of spacing 2.04 R_max, then
        random points; those touching a present particle or an earlier candidate are
        dropped. Velocities are ``velocity`` plus normal noise of standard deviation
        ``speed`` (m/s) per component. With ``strict`` a lack of room raises
        ``ValueError``; otherwise as many as fit are inserted and :attr:`shortfall`
        counts the rest. ``values`` go to :meth:`insert`.
        """
        choices = np.atleast_1d(np.asarray(radius, float))
        r_max = float(choices.max())
        sites = self._free_sites(r_max, region, count)
        if sites.shape[0] < count:
            if strict:
                raise ValueError(
                    f"room for {sites.shape[0]} particles of radius {r_max} m in "
                    f"the region, {count} requested: enlarge the box"
                )
            self.shortfall += count - sites.shape[0]
        k = min(count, sites.shape[0])
        chosen = sites[self.rng.choice(sites.shape[0], k, replace=False)]
        r = choices[self.rng.integers(0, choices.size, k)]
        v = np.asarray(velocity, float) + speed * self.rng.standard_normal((k, 3))
        return self.insert(chosen, r, v=v, **values)

    def schedule_insert(
        self,
        time: float,
        count: int,
        radius: float | Sequence[float],
        *,
        region: tuple[Sequence[float], Sequence[float]] | None = None,
        **values: object,
    ) -> None:
        """Insert ``count`` particles (see :meth:`fill`) at the first DEM step from ``time`` (s).

        Particles that do not fit are counted in :attr:`shortfall`.
        """
        reg = (
            None if region is None else (np.asarray(region[0], float), np.asarray(region[1], float))
        )
        self._insertions.append(_Insertion(float(time), int(count), radius, reg, dict(values)))

    def schedule_remove(self, time: float, ids: ArrayLike | None = None, count: int = 0) -> None:
        """Remove ``ids`` (those still present) or ``count`` random particles at ``time`` (s).

        They are removed at the end of the DEM step that reaches ``time``.
        """
        self._removals.append(
            _Removal(float(time), None if ids is None else np.asarray(ids, np.int64), int(count))
        )

    def pop_events(self) -> list[ParticleBatch]:
        """Insertions and removals since the last call, in the order they happened."""
        events, self._events = self._events, []
        return events

    # -- stepping ------------------------------------------------------------------
    def collision_time(self) -> float:
        """Duration of a head-on contact of the two lightest particles (undamped), s."""
        if self.n == 0:
            return float("inf")
        m_eff = 0.5 * float(self.mass.min())
        return float(np.pi * np.sqrt(m_eff / self.contact.stiffness))

    def step(self) -> list[ParticleBatch]:
        """Advance one DEM step ``dt``; returns the insertions and removals it made.

        Order: due insertions (at the step's start time), velocity-Verlet move, contact
        forces and heat flows at the new positions (``Q_contact``, added to ``heat``
        times ``dt``), then due removals (at the step's end time).
        """
        half = 0.5 * self.dt
        due = [s for s in self._insertions if s.time <= self.time + half]
        for s in due:
            self._insertions.remove(s)
            self.fill(s.count, s.radius, region=s.region, strict=False, **s.values)
        if self.frozen:
            contacts = self.contacts()
        else:
            if self._force_stale:
                self._data["force"] = self._forces(self.contacts())
            v, x = self._data["v"], self._data["x"]
            v += (half / self.mass)[:, None] * self._data["force"]
            step = self.dt * v
            self._data["x"] = self.box.wrap(x + step)
            self._moved += step
            contacts = self.contacts()
            self._data["force"] = self._forces(contacts)
            self._data["v"] += (half / self.mass)[:, None] * self._data["force"]
        self._data["Q_contact"] = self.contact_heat(contacts)
        self._data["heat"] += self.dt * self._data["Q_contact"]
        self.n_steps += 1
        self._remove_due()
        return self.pop_events()

    def _remove_due(self) -> None:
        if self.keep is not None and self.n:
            x = self.x
            out = ((x < self.keep[0]) | (x >= self.keep[1])).any(axis=1)
            if out.any():
                self.remove(self.ids[out])
        due = [s for s in self._removals if s.time <= self.time + 0.5 * self.dt]
        for s in due:
            self._removals.remove(s)
            if s.ids is not None:
                ids = s.ids[np.isin(s.ids, self.ids)]
            else:
                ids = self.rng.choice(self.ids, min(s.count, self.n), replace=False)
            if ids.size:
                self.remove(ids)

    # -- contacts, forces, heat ------------------------------------------------------
    def contacts(self) -> Contacts:
        """Particle-particle contacts at the current positions."""
        if self.frozen and self._frozen_contacts is not None:
            return self._frozen_contacts
        pairs = self._candidates()
        i, j = pairs[:, 0], pairs[:, 1]
        x, r = self.x, self.radius
        d = self.box.minimum_image(x[j] - x[i])
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        overlap = r[i] + r[j] - dist
        touch = overlap > 0
        i, j, d, dist, overlap = i[touch], j[touch], d[touch], dist[touch], overlap[touch]
        area = np.pi * self._contact_radius_sq(r[i], r[j], dist, overlap)
        ki, kj = self.conductivity[i], self.conductivity[j]
        ksum = ki + kj
        hc = np.divide(4.0 * ki * kj, ksum, out=np.zeros_like(ksum), where=ksum > 0)
        contacts = Contacts(i, j, dist, overlap, d / dist[:, None], area, hc * np.sqrt(area))
        if self.frozen:
            self._frozen_contacts = contacts
        return contacts

    def _contact_radius_sq(
        self, ri: np.ndarray, rj: np.ndarray, d: np.ndarray, overlap: np.ndarray
    ) -> np.ndarray:
        """Squared contact radius a^2 (m^2) of the conduction area law."""
        if self.contact.area == "hertz":
            return ri * rj / (ri + rj) * overlap
        a2 = -(d - ri - rj) * (d + ri - rj) * (d - ri + rj) * (d + ri + rj) / (4.0 * d * d)
        r_min = np.minimum(ri, rj)
        inside = d <= np.abs(ri - rj)  # one sphere inside the other
        return np.where(inside, r_min**2, np.clip(a2, 0.0, r_min**2))

    def contact_heat(self, contacts: Contacts | None = None) -> np.ndarray:
        """Contact heat flow into each particle, ``sum_j q_ij``, W, shape (n,)."""
        c = self.contacts() if contacts is None else contacts
        T = self.T
        q = (T[c.j] - T[c.i]) * c.conductance  # into i, out of j
        out = np.zeros(self.n)
        out += np.bincount(c.i, q, self.n)
        out -= np.bincount(c.j, q, self.n)
        return out

    def _forces(self, c: Contacts) -> np.ndarray:
        """Contact, wall and gravity forces, N, shape (n, 3)."""
        n, k = self.n, self.contact.stiffness
        zeta = self.contact.damping_ratio
        m, v, x, r = self.mass, self.v, self.x, self.radius
        m_eff = m[c.i] * m[c.j] / (m[c.i] + m[c.j])
        v_n = np.einsum("ij,ij->i", v[c.j] - v[c.i], c.normal)  # < 0 approaching
        f_n = np.maximum(k * c.overlap - 2.0 * zeta * np.sqrt(m_eff * k) * v_n, 0.0)
        w = (f_n[:, None] * c.normal).ravel()  # on j, minus on i
        xyz = np.arange(3)
        f = np.zeros(3 * n)
        f += np.bincount((3 * c.j[:, None] + xyz).ravel(), w, 3 * n)
        f -= np.bincount((3 * c.i[:, None] + xyz).ravel(), w, 3 * n)
        f = f.reshape(n, 3)
        walls = self.box.wall_axes
        if walls.size:  # floor and ceiling
            gamma_w = (2.0 * zeta * np.sqrt(m * k))[:, None]
            xw, vw = x[:, walls], v[:, walls]
            lo = np.maximum(r[:, None] - xw, 0.0)
            hi = np.maximum(xw + r[:, None] - self.box.lengths[walls], 0.0)
            f[:, walls] += np.where(lo > 0, np.maximum(k * lo - gamma_w * vw, 0.0), 0.0)
            f[:, walls] -= np.where(hi > 0, np.maximum(k * hi + gamma_w * vw, 0.0), 0.0)
        f += m[:, None] * self.gravity
        self._force_stale = False
        return f

    def _candidates(self) -> np.ndarray:
        """Pairs closer than 2 R_max + skin when the list was built (rebuilt when stale)."""
        skin = self.skin or 0.0
        if self._pairs is not None and (
            self.frozen or self.n == 0 or np.abs(self._moved).max() * np.sqrt(3) < 0.5 * skin
        ):
            return self._pairs
        if self.n < 2:
            self._pairs = np.zeros((0, 2), np.intp)
        else:
            tree = cKDTree(self.x, boxsize=self.box.tree_boxsize)
            self._pairs = tree.query_pairs(
                2.0 * float(self.radius.max()) + skin, output_type="ndarray"
            )
        self._moved[:] = 0.0
        return self._pairs

    def _changed(self) -> None:
        self._pairs = None
        self._frozen_contacts = None
        self._force_stale = True

    def _snapshot(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        return {name: arr[rows].copy() for name, arr in self._data.items()}

    def _free_sites(
        self, r_max: float, region: tuple[Sequence[float], Sequence[float]] | None, count: int
    ) -> np.ndarray:
        """Places (m, shape (s, 3)) where spheres of radius r_max fit without touching."""
        L = self.box.lengths
        lo, hi = (
            (np.zeros(3), L)
            if region is None
            else (np.asarray(region[0], float), np.asarray(region[1], float))
        )
        spacing = 2.04 * r_max
        jitter = 0.5 * (spacing - 2.0 * r_max)
        full = np.asarray(self.box.periodic) & (lo <= 0) & (hi >= L)  # periodic lattice
        axes = []
        for a in range(3):
            if full[a]:
                m = int(L[a] // spacing)
                axes.append((np.arange(m) + self.rng.uniform()) * (L[a] / max(m, 1)))
            else:
                span = hi[a] - lo[a] - 2.0 * (r_max + jitter)
                m = int(span // spacing) + 1 if span >= 0 else 0
                axes.append(lo[a] + r_max + jitter + np.arange(m) * spacing)
        lattice = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        lattice += self.rng.uniform(-jitter, jitter, lattice.shape)
        inner_lo = np.where(full, 0.0, lo + r_max)
        inner_hi = np.where(full, L, hi - r_max)
        extra = self.rng.uniform(inner_lo, np.maximum(inner_hi, inner_lo), (20 * count, 3))
        sites = self.box.wrap(np.concatenate([lattice, extra]))
        if sites.shape[0] and self.n:
            tree = cKDTree(self.x, boxsize=self.box.tree_boxsize)
            near = tree.query_ball_point(
                sites, r_max + float(self.radius.max()), return_length=True
            )
            sites = sites[np.asarray(near) == 0]
        if sites.shape[0] > 1:  # candidates touching an earlier one are dropped
            pairs = cKDTree(sites, boxsize=self.box.tree_boxsize).query_pairs(
                2.0 * r_max, output_type="ndarray"
            )
            keep = np.ones(sites.shape[0], bool)
            keep[pairs.max(axis=1)] = False
            sites = sites[keep]
        return sites
