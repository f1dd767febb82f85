"""Stand-alone runs: a case = scene + particles + time control + boundary values.

Example (``parscale run CASE.toml --out DIR``)::

    scene = "scene.toml"            # or an inline [scene] table
    [particles]
    count = 4                       # or ids = [...]
    radius = 5e-3                   # m, scalar or one per particle
    T_initial = 800.0               # K, scalar or one per particle
    [time]
    end = 10.0                      # s (any time: the last step is shortened to end there)
    dt = 1e-3                       # coupling step, s
    output = [2.0, 5.0, 8.0, 10.0]  # or output_every = 0.5 (t = 0 is always written)
    [boundary]                      # constants (scalar or per particle), or tables
    T_fluid = 300.0
    h_fluid = { t = [0.0, 5.0], value = [100.0, 50.0] }   # piecewise linear in time
    c_fluid = [0.01, 0.0]           # scenes with species: one value per gas species
    [output]                        # optional
    format = "hdf5"                 # "npz", "hdf5" (streamed) or "auto" (the default)
    profiles = [0, 3]               # ids whose radial profiles are written (default: all)
    profile_every = 10              # profiles at every 10th output time (default 1)

The run steps on the grid ``k dt``; an output time (or ``end``) between two grid
points splits that step, as a DEM client does, so that the state is written at
exactly the requested time (:meth:`Case.schedule`). A time within
:data:`TIME_MERGE` ``max(t, dt)`` of a grid point or of an earlier output time is
merged into it, which keeps every step far above the clock's floor (:mod:`clock`).
Boundary tables are evaluated at the middle of each step and held
constant over it (second order for ramps), exactly as a DEM client drives the
server. Per-gas-species fields (``c_fluid``, ``k_mass``, ``N_imposed``, ``c_wall``)
are constants: one number for all species or a list with one per gas species.
Results go to ``DIR/results.npz`` (all in memory, written at the end) or, streamed
as the run goes in bounded memory, ``DIR/results.h5`` (``parscale[io]``); ``auto``
picks HDF5 once the record would exceed 256 MiB. Then ``DIR/summary.txt``.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from parscale.server import clock
from parscale.server.config import Table, check_number, config_error
from parscale.server.integrators.lumped import PREDICTED_ERROR
from parscale.server.models.species import SPECIES_BOUNDARY_DEFAULTS
from parscale.server.output import (
    FORMATS,
    SOURCE,
    OutputLayout,
    choose_format,
    open_writer,
)
from parscale.server.progress import Progress
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

EXAMPLES_DIR = Path(__file__).parent / "examples"
#: Output times (and ``end``) within this fraction of ``max(t, dt)`` (and at least the
#: clock's ``DT_MIN``) of a grid point ``k dt`` or of an earlier output time are that
#: time: 1e-9 is far above the clock's resolution (2**-40 |t|), so every step is valid.
TIME_MERGE = 1e-9


@dataclass(frozen=True)
class BoundaryTable:
    """Piecewise-linear boundary value in time (held constant beyond the ends)."""

    t: np.ndarray
    value: np.ndarray

    def __call__(self, t: float) -> float:
        """Value at time ``t``."""
        return float(np.interp(t, self.t, self.value))


@dataclass(frozen=True)
class OutputSpec:
    """What a run writes: ``format``, the profile ids (``None``: all) and interval."""

    format: str = "auto"
    profile_ids: np.ndarray | None = None
    profile_every: int = 1


@dataclass(frozen=True)
class Case:
    """A validated stand-alone case."""

    scene: Scene
    ids: np.ndarray
    radius: np.ndarray
    T_initial: np.ndarray
    end: float
    dt: float
    #: grid step ``k`` at or before each output time (0 first, the one of ``end`` last)
    output_steps: np.ndarray
    boundary: dict[str, np.ndarray | BoundaryTable]
    output: OutputSpec = OutputSpec()
    #: the output times, s (None: ``output_steps * dt``, all on the grid)
    output_times: np.ndarray | None = None

    @property
    def times(self) -> np.ndarray:
        """Output times, s, shape (n_t,): 0 first, ``end`` last."""
        if self.output_times is None:
            return self.output_steps * self.dt
        return self.output_times

    @property
    def n_steps(self) -> int:
        """Number of whole coupling steps ``dt`` (before any shortened last one)."""
        return int(self.output_steps[-1])

    def schedule(self) -> list[tuple[float, float, bool]]:
        """The steps of the run: (start time, length, output due at its end), s.

        Whole steps ``dt`` from ``k dt``; an output time between two grid points
        splits its step in two (the step to it, then the rest of the step), and an
        ``end`` off the grid ends the run with a step shorter than ``dt``. On the
        grid, the steps are exactly those of a run without such times.
        """
        dt, times, grid = self.dt, self.times, self.output_steps
        on_grid = times == grid * dt
        steps: list[tuple[float, float, bool]] = []
        j = 1
        for k in range(self.n_steps + 1):
            start = k * dt
            while j < times.size and grid[j] == k and not on_grid[j]:
                steps.append((start, float(times[j] - start), True))
                start = float(times[j])
                j += 1
            if k == self.n_steps:
                return steps
            due = bool(j < times.size and grid[j] == k + 1 and on_grid[j])
            steps.append((start, dt if start == k * dt else (k + 1) * dt - start, due))
            j += due
        return steps

    @classmethod
    def from_file(cls, path: str | Path) -> Case:
        """Read and validate a case TOML file (a relative ``scene`` path is relative to it)."""
        path = Path(path)
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except FileNotFoundError:
            raise config_error(str(path), "case file not found") from None
        except tomllib.TOMLDecodeError as exc:
            raise config_error(str(path), f"not valid TOML: {exc}") from None
        return cls.from_dict(data, base=path.parent)

    @classmethod
    def from_dict(cls, data: dict[str, Any], base: Path = Path(".")) -> Case:
        """Build a case from a parsed mapping."""
        root = Table(data)
        scene_value = root.raw("scene")
        if isinstance(scene_value, str):
            scene = Scene.from_file(base / scene_value)
        else:
            scene = Scene.from_dict(scene_value, "scene")
        ids, radius, T0 = _read_particles(root.table("particles"))
        end, dt, output_steps, times = _read_time(root.table("time"))
        boundary = _read_boundary(root.table("boundary", {}), scene, ids.size)
        output = _read_output(root.table("output", {}), ids)
        root.done()
        return cls(scene, ids, radius, T0, end, dt, output_steps, boundary, output, times)

    def boundary_at(self, t: float, dt: float | None = None) -> dict[str, np.ndarray | float]:
        """Boundary values for the step of ``dt`` (default the case's) from ``t``.

        Tables are evaluated at the step middle.
        """
        mid = t + 0.5 * (self.dt if dt is None else dt)
        return {
            k: (v(mid) if isinstance(v, BoundaryTable) else v) for k, v in self.boundary.items()
        }


def _per_particle(table: Table, name: str, n: int, *, minimum: float) -> np.ndarray:
    value = table.raw(name)
    key = table.key(name)
    if isinstance(value, list):
        if len(value) != n:
            raise config_error(key, f"expected {n} values (one per particle), got {len(value)}")
        return np.array(
            [
                check_number(f"{key}[{i}]", v, minimum=minimum, exclusive=True)
                for i, v in enumerate(value)
            ]
        )
    return np.full(n, check_number(key, value, minimum=minimum, exclusive=True))


def _read_particles(t: Table) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if t.has("ids") == t.has("count"):
        raise config_error(t.key("count"), "give exactly one of 'count' or 'ids'")
    if t.has("count"):
        ids = np.arange(t.integer("count", minimum=1), dtype=np.int64)
    else:
        raw = t.raw("ids")
        if (
            not isinstance(raw, list)
            or not raw
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in raw)
        ):
            raise config_error(t.key("ids"), "expected a non-empty list of integers")
        ids = np.array(raw, dtype=np.int64)
        if np.unique(ids).size != ids.size:
            raise config_error(t.key("ids"), "ids must be unique")
    radius = _per_particle(t, "radius", ids.size, minimum=0.0)
    T0 = _per_particle(t, "T_initial", ids.size, minimum=0.0)
    t.done()
    return ids, radius, T0


def _read_time(t: Table) -> tuple[float, float, np.ndarray, np.ndarray]:
    """``end``, ``dt``, and each output time's grid step and time (see :meth:`Case.schedule`)."""
    end = t.number("end", minimum=0.0, exclusive=True)
    dt = t.number("dt", minimum=0.0, exclusive=True)
    if t.has("output") and t.has("output_every"):
        raise config_error(t.key("output"), "give either 'output' or 'output_every', not both")
    if t.has("output"):
        raw = t.raw("output")
        if not isinstance(raw, list):
            raise config_error(t.key("output"), "expected a list of times in s")
        times = [
            check_number(f"{t.key('output')}[{i}]", v, minimum=0.0, maximum=end)
            for i, v in enumerate(raw)
        ]
    else:
        every = t.number("output_every", end, minimum=0.0, exclusive=True)
        times = list(np.arange(1, int(np.floor(end / every * (1 + 1e-12))) + 1) * every)
    t.done()
    last = _on_grid(end, dt)
    if last[1] == 0.0:
        raise config_error(
            t.key("end"),
            f"expected more than {_merge_distance(end, dt):.3g} s "
            f"({TIME_MERGE:g} dt: the shortest step the run takes), got {end}",
        )
    kept = [(0, 0.0)]
    for step, time_ in sorted((_on_grid(x, dt) for x in times), key=lambda p: p[1]):
        # merged into the previous time, or into end
        if time_ - kept[-1][1] > _merge_distance(time_, dt) and (
            last[1] - time_ > _merge_distance(last[1], dt)
        ):
            kept.append((step, time_))
    kept.append(last)
    steps, out = zip(*kept, strict=True)
    return end, dt, np.array(steps, dtype=np.int64), np.array(out)


def _merge_distance(time_: float, dt: float) -> float:
    """Times closer than this to ``time_`` are merged into it, s (see :data:`TIME_MERGE`)."""
    return max(TIME_MERGE * max(time_, dt), clock.DT_MIN)


def _on_grid(time_: float, dt: float) -> tuple[int, float]:
    """The grid step at or before ``time_`` and the time: ``k dt`` if that close to it."""
    k = round(time_ / dt)
    if abs(k * dt - time_) <= _merge_distance(time_, dt):
        return k, k * dt
    k = int(np.floor(time_ / dt))
    return k, float(time_)


def _read_output(t: Table, ids: np.ndarray) -> OutputSpec:
    fmt = t.raw("format") if t.has("format") else "auto"
    if fmt not in FORMATS:
        raise config_error(t.key("format"), f"expected one of {', '.join(FORMATS)}, got {fmt!r}")
    profile_ids = None
    if t.has("profiles"):
        raw = t.raw("profiles")
        if not isinstance(raw, list) or not all(
            isinstance(i, int) and not isinstance(i, bool) for i in raw
        ):
            raise config_error(t.key("profiles"), "expected a list of particle ids")
        missing = sorted(set(raw) - set(ids.tolist()))
        if missing:
            raise config_error(
                t.key("profiles"), f"ids {missing[:10]} are not particles of this case"
            )
        profile_ids = np.unique(np.array(raw, dtype=np.int64))
    every = t.integer("profile_every", 1, minimum=1)
    t.done()
    return OutputSpec(fmt, profile_ids, every)


def _read_boundary(t: Table, scene: Scene, n: int) -> dict[str, np.ndarray | BoundaryTable]:
    accepted = scene.boundary_fields
    out: dict[str, np.ndarray | BoundaryTable] = {}
    for name in t.names():
        key = t.key(name)
        if name not in accepted or name == "T_reset":
            allowed = ", ".join(f for f in accepted if f != "T_reset")
            raise config_error(
                key,
                f"not a boundary field of this {scene.boundary.kind!r} scene; accepted: {allowed}",
            )
        value = t.raw(name)
        if name in SPECIES_BOUNDARY_DEFAULTS:
            gas = list(scene.gas_names)
            values = value if isinstance(value, list) else [value] * len(gas)
            if len(values) != len(gas):
                raise config_error(
                    key,
                    f"expected one number or {len(gas)} (one per gas "
                    f"species: {', '.join(gas)}), got {len(values)}",
                )
            row = [check_number(f"{key}[{i}]", v) for i, v in enumerate(values)]
            out[name] = np.tile(row, (n, 1))
        elif isinstance(value, dict):
            tab = Table(value, key)
            times = np.array([check_number(f"{key}.t", v) for v in tab.raw("t")])
            values = np.array([check_number(f"{key}.value", v) for v in tab.raw("value")])
            tab.done()
            if times.size == 0 or times.size != values.size or np.any(np.diff(times) <= 0):
                raise config_error(
                    key,
                    "a table needs equally long 't' and 'value' lists with strictly increasing 't'",
                )
            out[name] = BoundaryTable(times, values)
        elif isinstance(value, list):
            if len(value) != n:
                raise config_error(key, f"expected {n} values (one per particle), got {len(value)}")
            out[name] = np.array([check_number(f"{key}[{i}]", v) for i, v in enumerate(value)])
        else:
            out[name] = np.full(n, check_number(key, value))
    t.done()
    return out


def run_case(
    case: Case,
    out_dir: str | Path,
    *,
    integrator: str | None = None,
    progress: TextIO | None = None,
    fmt: str | None = None,
) -> dict[str, np.ndarray]:
    """Run a case, write its results and ``summary.txt`` to ``out_dir``.

    Parameters
    ----------
    case : Case
        The validated case.
    out_dir : str or Path
        Output directory (created).
    integrator : str, optional
        Overrides the scene's ``solver.integrator``.
    progress : file, optional
        Where the progress bar goes (``None``: none).
    fmt : str, optional
        ``npz``, ``hdf5`` or ``auto``; overrides the case's ``[output] format``.

    Returns
    -------
    dict
        For ``npz``, everything in ``results.npz``: ``times`` (n_t,), ``ids`` (n_p,),
        ``xi`` (M,), ``T`` (n_t, n_p, M) and ``T_mean``, ``T_surface``, ``T_centre``,
        ``Q_surface`` (n_t, n_p); K, W, s. Scenes with species add ``species`` (K,)
        names, ``c`` (n_t, n_p, M, K) kmol/m^3, ``conversion`` (n_t, n_p, S),
        ``N_surface`` (n_t, n_p, G) kmol/s, ``Q_reaction`` (n_t, n_p) W, ``c_mean`` and
        ``c_surface`` (n_t, n_p, K) kmol/m^3, and with liquids ``evaporated``
        (n_t, n_p, L), the fraction of each liquid evaporated. With a
        profile subset or interval ``T`` and ``c`` hold those (``profile_ids``,
        ``profile_times``). For ``hdf5`` (``results.h5``), the same for the first six
        particles only.

    """
    system = ParticleSystem(case.scene, integrator)
    system.add(case.ids, case.radius, case.T_initial)
    layout = _layout(case, system)
    names = tuple(
        k
        for k in (
            "T_mean",
            "T_surface",
            "T_centre",
            "Q_surface",
            "conversion",
            "N_surface",
            "Q_reaction",
            "c_mean",
            "c_surface",
        )
        if k in layout.values
    )
    evaporated = "evaporated" in layout.values  # derived from c_mean
    profile_names = tuple(SOURCE[k] for k in layout.profiles)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    writer = open_writer(choose_format(fmt or case.output.format, layout), out, layout)
    profile_at = set(layout.profile_outputs.tolist())
    prof_ids = case.ids[layout.profile_rows]
    means = {
        k: np.empty(case.times.size) for k in ("T_mean", "T_surface", "T_centre", "Q_surface", "X")
    }

    def save(j: int, values: dict[str, np.ndarray]) -> None:
        profiles = None
        if j in profile_at:
            got = system.outputs(prof_ids, profile_names)
            profiles = {k: got[SOURCE[k]] for k in layout.profiles}
        written = {k: values[k] for k in names}
        if evaporated:
            written["evaporated"] = system.model.depleted(values["c_mean"], "liquid")
        writer.write(j, written, profiles)
        for k in ("T_mean", "T_surface", "T_centre", "Q_surface"):
            means[k][j] = values[k].mean()
        X = _summary_fraction(case.scene)[0]
        means["X"][j] = written[X][:, 0].mean() if X else np.nan

    try:
        save(0, system.outputs(case.ids, names))
        schedule = case.schedule()
        bar = Progress(len(schedule), "parscale run", progress)
        failures = 0
        j = 1
        for step, (start, dt, due) in enumerate(schedule):
            result = system.advance(
                case.ids, dt, case.boundary_at(start, dt), outputs=names if due else ()
            )
            failures += int((~result.ok).sum())
            if due:
                save(j, result.outputs)
                j += 1
            bar.update(step + 1, f"t = {start + dt:.4g} s")
    finally:
        results = writer.close()
    (out / "summary.txt").write_text(
        summary(case, system, layout.times, means, failures, writer.path)
    )
    return results


def _layout(case: Case, system: ParticleSystem) -> OutputLayout:
    """Shapes of the values and profiles of ``case``: what the scene's family outputs."""
    scene = case.scene
    M = scene.grid.nodes
    values: dict[str, tuple[int, ...]] = dict.fromkeys(
        ("T_mean", "T_surface", "T_centre", "Q_surface"), ()
    )
    profiles: dict[str, tuple[int, ...]] = {"T": (M,)}
    names = system.output_names
    listed = system.binding.summary().get("species")
    species = None if listed is None else np.array(listed)
    if "c_profile" in names:
        profiles["c"] = (M, len(listed))
    if "conversion" in names:
        values.update(
            conversion=(len(scene.solid_names),), N_surface=(len(scene.gas_names),), Q_reaction=()
        )
    if "c_mean" in names:
        values.update(c_mean=(len(listed),), c_surface=(len(listed),))
        if scene.liquid_names:
            values["evaporated"] = (len(scene.liquid_names),)
    spec = case.output
    rows = (
        np.arange(case.ids.size)
        if spec.profile_ids is None
        else np.flatnonzero(np.isin(case.ids, spec.profile_ids))
    )
    n_t = case.times.size
    outputs = np.unique(np.r_[np.arange(0, n_t, spec.profile_every), n_t - 1])
    return OutputLayout(
        case.times,
        case.ids,
        np.asarray(scene.grid.xi),
        values,
        profiles,
        rows,
        outputs,
        species,
    )


def summary(
    case: Case,
    system: ParticleSystem,
    times: np.ndarray,
    means: dict[str, np.ndarray],
    failures: int,
    path: Path | None = None,
) -> str:
    """Short human-readable account of a finished run."""
    s = system.stats()
    m = case.scene.material
    fraction, heading = _summary_fraction(case.scene)
    what = {"conversion": ", conversion of the first solid", "evaporated": ", fraction evaporated"}
    lines = [
        "parscale stand-alone run",
        f"particles: {case.ids.size}, nodes: {case.scene.grid.nodes}, "
        f"surface: {case.scene.boundary.kind}",
        "material: none (isothermal)"
        if m is None
        else f"material: rho = {m.density:g} kg/m^3, c_p = {m.heat_capacity:g} J/(kg K), "
        f"lambda = {m.conductivity:g} W/(m K), emissivity = {m.emissivity:g}",
        *system.binding.describe(),
        _time_line(case),
        f"integrator: {s['integrator']}, used: "
        + ", ".join(f"{k} ({v} particle-steps)" for k, v in s["methods"].items()),
        f"failed particle-steps: {failures}",
        *_predicted_error_line(system, s),
        *([f"results: {path}"] if path is not None else []),
        "",
        f"{'t (s)':>10} {'T_centre':>12} {'T_mean':>12} {'T_surface':>12} {'Q_surface':>12}"
        + (f" {heading:>12}" if fraction else "")
        + f"   (particle-averaged; K, W{what.get(fraction, '')})",
    ]
    rows = (
        range(times.size)
        if times.size <= 60
        else np.unique(np.linspace(0, times.size - 1, 21).round().astype(int))
    )
    for j in rows:
        row = (
            f"{times[j]:10.4g} {means['T_centre'][j]:12.4f} {means['T_mean'][j]:12.4f} "
            f"{means['T_surface'][j]:12.4f} {means['Q_surface'][j]:12.5g}"
        )
        if fraction:
            row += f" {means['X'][j]:12.5f}"
        lines.append(row)
    return "\n".join(lines) + "\n"


def _predicted_error_line(system: ParticleSystem, stats: dict) -> list[str]:
    """The largest predicted error of an integrator that reports one (forced ``lumped``)."""
    mK = stats["counters"].get(PREDICTED_ERROR)
    if mK is None:
        return []
    limit = system.integrator.error_limit
    return [
        f"predicted error ({stats['integrator']}): up to {mK / 1e3:.4g} K, "
        + ("above" if mK > 1e3 * limit else "within")
        + f" the {limit:g} K limit"
    ]


def _summary_fraction(scene: Scene) -> tuple[str | None, str]:
    """The result the summary's last column shows (None: none) and its heading.

    The conversion of the first solid, else the fraction evaporated of the first liquid.
    """
    if scene.solid_names:
        return "conversion", f"X_{scene.solid_names[0]}"
    if scene.liquid_names:
        return "evaporated", f"evap_{scene.liquid_names[0]}"
    return None, ""


def _time_line(case: Case) -> str:
    """``time: 0 .. end s in N steps of dt s`` (and how many were shortened)."""
    steps = case.schedule()
    short = sum(dt != case.dt for _, dt, _ in steps)
    return f"time: 0 .. {case.end:g} s in {len(steps)} steps of {case.dt:g} s" + (
        f" ({short} of them shorter, to hit the output times and end)" if short else ""
    )


def example_path(name: str) -> Path:
    """Path of a built-in example case; raises naming the known examples."""
    path = EXAMPLES_DIR / f"{name}.toml"
    if not path.is_file():
        known = ", ".join(sorted(p.stem for p in EXAMPLES_DIR.glob("*.toml")))
        raise config_error("--example", f"unknown example {name!r}; known: {known}")
    return path
