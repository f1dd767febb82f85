"""``parscale mock-dem``: run the Python mock DEM against a running parscale server.

:func:`add_parser` registers the subcommand on an argparse subparsers object and
:func:`run` executes it; the ``parscale`` command wires both in.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from parscale.client.client import Client, ClientTimeout
from parscale.client.coupling import COLUMNS, Coupling, History, coupling_outputs
from parscale.client.mock_dem import AREA_LAWS, Box, ContactLaw, MockDEM
from parscale.client.shards import connect_shard
from parscale.client.vtk_series import INSTALL_IO, VtkSeries, meshio_available
from parscale.protocol.messages import DEFAULT_ENDPOINT
from parscale.server.mpi_env import mpi_world_size

DESCRIPTION = """\
Run the Python mock DEM as a real client of a parscale server: soft spheres in a
periodic box (or, with --bed, a bed on a floor under gravity), contact heat
conduction with the LIGGGHTS heat/gran/conduction law, convective cooling by a
fluid at --T-fluid with coefficient --h. Every --couple-every DEM steps each of
--ranks connections (x-slabs, like DEM MPI ranks; particles change rank as they
move) sends its particles' mean contact heat flow, T_fluid and h_fluid, and the
returned surface temperature drives the next contacts. Against a scene with species
and a heat equation ([material]) the steps also return each particle's conversion and
mean concentrations, and the reaction heat enters the energy balance; an isothermal
scene is refused.

Writes DIR/mock_dem.npz (one row per coupling step: time, particles, stored energy,
cumulative added/removed energy, convective, contact and reaction heat,
mean/surface/centre temperature averages, migrations), with matplotlib
DIR/mock_dem.png, with --vtk-every a ParaView series DIR/paraview/particles.pvd,
and prints the energy balance: stored change = convective + contact (+ reaction) heat.

example:
  parscale serve --example cooled_sphere &
  parscale mock-dem --particles 500 --steps 4000 --couple-every 20 --ranks 3 \\
      --insert 50@0.005 --remove 50@0.012 --out run1
"""


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register the ``mock-dem`` subcommand on ``subparsers``; returns its parser."""
    p = subparsers.add_parser(
        "mock-dem",
        help="run the Python mock DEM against a parscale server",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--server",
        default=DEFAULT_ENDPOINT,
        metavar="ADDR",
        help=f"server endpoint (default {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--particles",
        type=int,
        default=300,
        metavar="N",
        help="particles at the start (default 300)",
    )
    p.add_argument("--steps", type=int, default=2000, metavar="S", help="DEM steps (default 2000)")
    p.add_argument(
        "--couple-every",
        type=int,
        default=10,
        metavar="K",
        help="DEM steps per coupling step (default 10)",
    )
    p.add_argument(
        "--ranks",
        type=int,
        default=1,
        metavar="R",
        help="client connections, one per x-slab (default 1); with a sharded server, "
        "rank r talks to the shard on this machine r %% L, else r %% K (docs/cluster.md)",
    )
    p.add_argument(
        "--dt",
        type=float,
        metavar="DT",
        help="DEM time step in s (default: 1/20 of the collision time)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=Path("mock_dem_out"),
        metavar="DIR",
        help="output directory (default ./mock_dem_out)",
    )
    p.add_argument(
        "--T-fluid",
        type=float,
        default=300.0,
        metavar="K",
        help="fluid temperature in K (default 300)",
    )
    p.add_argument(
        "--h",
        type=float,
        default=100.0,
        metavar="W/m2K",
        help="heat-transfer coefficient in W/(m^2 K) (default 100)",
    )
    p.add_argument(
        "--T-initial",
        type=float,
        nargs="+",
        default=[400.0, 900.0],
        metavar="K",
        help="initial temperature in K, or a range LO HI drawn uniformly (default 400 900)",
    )
    p.add_argument(
        "--radius",
        type=float,
        nargs="+",
        default=[0.9e-3, 1.0e-3, 1.1e-3],
        metavar="M",
        help="radii in m, drawn with equal probability (a discrete "
        "distribution, as in LIGGGHTS; default 0.9e-3 1e-3 1.1e-3)",
    )
    p.add_argument(
        "--fraction",
        type=float,
        default=0.3,
        metavar="PHI",
        help="solid volume fraction that sets the box size (default 0.3)",
    )
    p.add_argument(
        "--bed",
        action="store_true",
        help="walls along z and gravity -9.81 m/s^2 along z (x, y periodic)",
    )
    p.add_argument(
        "--drift",
        type=float,
        default=0.2,
        metavar="U",
        help="mean x velocity in m/s: makes particles cross the rank slabs "
        "(default 0.2; ignored with --bed)",
    )
    p.add_argument(
        "--speed",
        type=float,
        default=0.1,
        metavar="V",
        help="random velocity per component in m/s (default 0.1)",
    )
    p.add_argument(
        "--stiffness",
        type=float,
        default=2000.0,
        metavar="N/m",
        help="normal contact stiffness (default 2000)",
    )
    p.add_argument(
        "--restitution",
        type=float,
        default=0.7,
        metavar="E",
        help="normal restitution coefficient (default 0.7)",
    )
    p.add_argument(
        "--contact-area",
        choices=AREA_LAWS,
        default="overlap",
        help="conduction area law: 'overlap' = LIGGGHTS sphere intersection "
        "(default), 'hertz' = a^2 = R_eff delta",
    )
    p.add_argument(
        "--conductivity",
        type=float,
        metavar="W/mK",
        help="particle conductivity for contacts (default: the server scene's)",
    )
    p.add_argument(
        "--density",
        type=float,
        metavar="KG/M3",
        help="particle density for the masses (default: the server scene's)",
    )
    p.add_argument(
        "--insert",
        action="append",
        default=[],
        metavar="N@T",
        help="insert N particles at time T s (repeatable)",
    )
    p.add_argument(
        "--remove",
        action="append",
        default=[],
        metavar="N@T",
        help="remove N random particles at time T s (repeatable)",
    )
    p.add_argument(
        "--first-id",
        type=int,
        default=0,
        metavar="ID",
        help="global id of the first particle (default 0); use a fresh range when "
        "the server already holds particles",
    )
    p.add_argument("--seed", type=int, default=1, help="random seed (default 1)")
    p.add_argument(
        "--timeout",
        type=float,
        default=30.0,
        metavar="S",
        help="seconds to wait for each server reply (default 30)",
    )
    p.add_argument(
        "--vtk-every",
        type=int,
        default=0,
        metavar="K",
        help="write the particles (position, radius, surface, mean and centre "
        "temperature, rank; in scenes with species conversion_SOLID and "
        "c_SPECIES) for ParaView every K coupling steps: "
        "DIR/paraview/particles.pvd indexing particles_NNNNN.vtu (default 0: off; "
        "needs parscale[io])",
    )
    p.add_argument("--no-plot", action="store_true", help="do not write mock_dem.png")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)
    return p


def _range(values: list[float], name: str) -> float | tuple[float, float]:
    if len(values) not in (1, 2):
        raise SystemExit(f"parscale mock-dem: --{name} takes one value or a range LO HI")
    return values[0] if len(values) == 1 else (min(values), max(values))


def _events(specs: list[str], name: str) -> list[tuple[int, float]]:
    out = []
    for spec in specs:
        try:
            count, at = spec.split("@")
            out.append((int(count), float(at)))
        except ValueError:
            raise SystemExit(
                f"parscale mock-dem: --{name} expects N@T (e.g. 20@0.01), got {spec!r}"
            ) from None
    return out


def build_dem(args: argparse.Namespace, material: dict) -> MockDEM:
    """The DEM described by the command line (material from the server scene)."""
    radius = [r for r in args.radius]
    if min(radius) <= 0:
        raise SystemExit("parscale mock-dem: --radius values must be > 0 m")
    r_hi = max(radius)
    r_mean = float(np.mean(np.asarray(radius) ** 3)) ** (1.0 / 3.0)
    side = (args.particles * 4.0 / 3.0 * np.pi * r_mean**3 / args.fraction) ** (1.0 / 3.0)
    side = max(side, 4.1 * r_hi)
    box = (
        Box((side, side, 2.0 * side), (True, True, False)) if args.bed else Box((side, side, side))
    )
    dem = MockDEM(
        box,
        dt=1.0,
        density=args.density or material["density"],
        contact=ContactLaw(args.stiffness, args.restitution, args.contact_area),
        gravity=(0.0, 0.0, -9.81) if args.bed else (0.0, 0.0, 0.0),
        seed=args.seed,
        first_id=args.first_id,
    )
    T0 = _range(args.T_initial, "T-initial")
    values = {
        "conductivity": args.conductivity or material["conductivity"],
        "T_fluid": args.T_fluid,
        "h_fluid": args.h,
    }
    T = dem.rng.uniform(T0[0], T0[1], args.particles) if np.ndim(T0) else T0
    region = ((0, 0, 0), (side, side, side)) if args.bed else None
    dem.fill(
        args.particles,
        radius,
        region=region,
        speed=args.speed,
        velocity=(0.0 if args.bed else args.drift, 0.0, 0.0),
        T=T,
        **values,
    )
    dem.dt = args.dt or dem.collision_time() / 20.0
    if dem.dt > dem.collision_time() / 5.0:
        raise SystemExit(
            f"parscale mock-dem: --dt {dem.dt:g} s is more than 1/5 of the "
            f"collision time {dem.collision_time():.3g} s: the contacts would "
            "not be resolved"
        )
    t_insert = float(np.mean(T0)) if np.ndim(T0) else T0
    top = ((0, 0, side), (side, side, 2 * side)) if args.bed else None
    for count, at in _events(args.insert, "insert"):
        dem.schedule_insert(at, count, radius, region=top, T=t_insert, **values)
    for count, at in _events(args.remove, "remove"):
        dem.schedule_remove(at, count=count)
    return dem


def run(args: argparse.Namespace) -> int:
    """Run ``parscale mock-dem``; returns the exit code (1: no server answered)."""
    if args.particles < 1 or args.steps < 1 or args.couple_every < 1 or args.ranks < 1:
        raise SystemExit(
            "parscale mock-dem: --particles, --steps, --couple-every and --ranks must be >= 1"
        )
    if mpi_world_size() > 1:  # under mpirun: this process is one DEM rank of P
        return _run_mpi(args)
    clients: list[Client] = []
    try:
        for r in range(args.ranks):  # a sharded server: each rank talks to its own shard
            clients.append(
                connect_shard(args.server, r, timeout=args.timeout, name=f"mock-dem-rank{r}")
            )
        try:
            coupling_outputs(clients[0].scene)
        except ValueError as exc:
            raise SystemExit(f"parscale mock-dem: {exc}") from None
        dem = build_dem(args, clients[0].scene["material"])
        coupling = Coupling(dem, clients, args.couple_every)
        frames = paraview_frames(args)
        history = coupling.run(
            args.steps, progress=None if args.quiet else sys.stderr, after_coupling=frames
        )
    except ClientTimeout as exc:
        print(f"parscale mock-dem: {exc}", file=sys.stderr)
        return 1
    finally:
        for c in clients:
            c.close()
    _write_outputs(args, coupling, history, frames)
    return 0


def _run_mpi(args: argparse.Namespace) -> int:
    """``mpirun -np P parscale mock-dem``: this process is DEM rank ``r`` of P.

    Every process runs the same DEM and couples its own slab's particles through its own
    connection (to its shard of a sharded server); rank 0 writes the outputs.
    """
    from mpi4py import MPI
    from parscale.client.mpi_coupling import MPICoupling

    comm = MPI.COMM_WORLD
    rank = comm.Get_rank()
    if args.ranks != 1 and args.ranks != comm.Get_size():
        raise SystemExit("parscale mock-dem: under mpirun the ranks are the MPI processes")
    client = None
    try:
        client = connect_shard(args.server, rank, timeout=args.timeout, name=f"mock-dem-mpi{rank}")
        dem = build_dem(args, client.scene["material"])
        coupling = MPICoupling(dem, client, args.couple_every, comm)
        frames = paraview_frames(args) if rank == 0 else None
        history = coupling.run(
            args.steps,
            progress=None if args.quiet or rank else sys.stderr,
            after_coupling=frames,
        )
    except ClientTimeout as exc:
        print(f"parscale mock-dem (rank {rank}): {exc}", file=sys.stderr)
        comm.Abort(1)
        return 1
    finally:
        if client is not None:
            client.close()
    if rank == 0:
        _write_outputs(args, coupling, history, frames)
    return 0


def _write_outputs(args, coupling: Coupling, history: History, frames) -> None:
    """mock_dem.npz, the summary, the plot and the ParaView series' index."""
    dem = coupling.dem
    args.out.mkdir(parents=True, exist_ok=True)
    npz = args.out / "mock_dem.npz"
    np.savez(
        npz,
        **history.arrays(),
        units=np.array([f"{k}:{u}" for k, u in COLUMNS.items()]),
        final_ids=dem.ids,
        final_T_surface=dem.T,
        final_T_mean=dem.array("T_mean"),
    )
    print(summary(coupling, args))
    if not args.no_plot:
        png = plot_history(history, args.out / "mock_dem.png")
        print(f"plot: {png}" if png else "plot: skipped (pip install 'parscale[plot]')")
    if args.vtk_every > 0:
        print(
            f"paraview: {frames.series.index} ({len(frames.series.frames)} frames)"
            if frames
            else f"paraview: skipped ({INSTALL_IO})"
        )
    print(f"results: {npz}")


class _Frames:
    """Write every ``every``-th coupling step's particles to a :class:`VtkSeries`."""

    def __init__(self, series: VtkSeries, every: int) -> None:
        self.series, self.every, self._k = series, every, 0

    def __call__(self, coupling: Coupling) -> None:
        if self._k % self.every == 0:
            d = coupling.dem
            self.series.write(d.time, d.x, particle_fields(d, coupling.species))
        self._k += 1


#: Frame array name prefix of each species output: ``conversion_<solid>``, ``c_<species>``.
SPECIES_PREFIX = {"conversion": "conversion_", "c_mean": "c_"}


def particle_fields(
    dem: MockDEM, species: dict[str, list[str]] | None = None
) -> dict[str, np.ndarray]:
    """The per-particle fields of a frame (particles not yet stepped: their uniform T).

    ``species`` (:attr:`Coupling.species`) adds one scalar array per column of each
    species output the DEM keeps: ``conversion_<solid>`` (-) and ``c_<species>``
    (kmol/m^3), named by species. Scalars, not one (n, K) array: meshio writes no VTK
    component names, and ParaView would show a 3-component array as a vector.
    """
    T = dem.T
    fields = {
        "id": dem.ids,
        "radius": dem.radius,
        "velocity": dem.v,
        "T_surface": T,
        "T_mean": np.where(np.isnan(dem.array("T_mean")), T, dem.array("T_mean")),
        "T_centre": np.where(np.isnan(dem.array("T_centre")), T, dem.array("T_centre")),
        "rank": dem.array("rank"),
    }
    for name, columns in (species or {}).items():
        values = dem.array(name)
        for j, column in enumerate(columns):
            fields[SPECIES_PREFIX[name] + column] = values[:, j]
    return fields


def paraview_frames(args: argparse.Namespace) -> _Frames | None:
    """The frame writer of ``--vtk-every``, or ``None`` (off, or meshio missing)."""
    if args.vtk_every <= 0 or not meshio_available():
        return None
    return _Frames(VtkSeries(args.out / "paraview"), args.vtk_every)


def summary(coupling: Coupling, args: argparse.Namespace) -> str:
    """A few lines: run size, temperatures, energy balance closure, wall times."""
    h = coupling.history.arrays()
    b = coupling.history.balance()
    dem = coupling.dem
    inserted = dem.next_id - dem.first_id - args.particles
    removed = sum(r["ids"].size for r in coupling.removed)
    t = coupling.timing
    no_room = f" ({dem.shortfall} found no room)" if dem.shortfall else ""
    reaction = f" + reaction {b['reaction']:.6e} J" if "Q_reaction" in coupling.outputs else ""
    species = []
    if "conversion" in coupling.species and dem.n:
        mean = np.nanmean(dem.array("conversion"), axis=0)
        species.append(
            "  mean conversion: "
            + ", ".join(
                f"{s} {x:.4g}" for s, x in zip(coupling.species["conversion"], mean, strict=True)
            )
        )
    shared = sum(bool(getattr(c, "shares_memory", False)) for c in coupling.clients)
    return "\n".join(
        [
            f"mock-dem: {args.particles} particles (+{inserted} inserted{no_room}, "
            f"-{removed} removed, {dem.n} at the end), {dem.n_steps} DEM steps of {dem.dt:.3g} s, "
            f"{h['time'].size - 1} coupling steps, {len(coupling.clients)} rank(s), "
            f"{int(h['migrations'][-1])} rank changes",
            f"  t = {h['time'][-1]:.4g} s: T_mean {h['T_mean'][0]:.2f} -> {h['T_mean'][-1]:.2f} K, "
            f"T_surface {h['T_surface'][-1]:.2f} K, T_centre {h['T_centre'][-1]:.2f} K",
            f"  energy balance: stored change {b['stored_change']:.6e} J = convective "
            f"{b['convective']:.6e} J + contact {b['contact']:.3e} J{reaction}; residual "
            f"{b['residual']:.2e} J ({b['relative']:.1e} relative), contact sum "
            f"{b['contact_relative']:.1e} of the contact flows",
            *species,
            f"  wall time: DEM {t['dem']:.2f} s, client round trips {t['client']:.2f} s "
            f"(server solving before its replies {t['server_solve']:.2f} s); arrays through "
            f"shared memory: {shared} of {len(coupling.clients)} rank(s)",
        ]
    )


def plot_history(history: History, path: Path) -> Path | None:
    """Mean/surface/centre temperature and the energy terms over time; None without matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    h = history.arrays()
    fig, (ax_t, ax_e) = plt.subplots(1, 2, figsize=(10, 4))
    for name, style in (("T_mean", "-"), ("T_surface", ":"), ("T_centre", "--")):
        ax_t.plot(h["time"], h[name], style, label=name)
    ax_t.set(xlabel="t (s)", ylabel="T (K)", title="particle averages")
    ax_t.legend()
    change = h["energy"] - h["energy_added"] + h["energy_removed"]
    ax_e.plot(h["time"], change, label="stored change")
    ax_e.plot(
        h["time"],
        h["heat_convective"] + h["heat_contact"] + h["heat_reaction"],
        "--",
        label="convective + contact (+ reaction) heat",
    )
    ax_e.plot(h["time"], h["heat_contact"], ":", label="contact heat (sums to 0)")
    ax_e.set(xlabel="t (s)", ylabel="J", title="energy balance")
    ax_e.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
