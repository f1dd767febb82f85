"""Real LIGGGHTS 3.8 (Debian libliggghts3) coupled by ``fix parscale`` to a real server.

The bed (tests/data/liggghts_bed.in): 300 spheres, r = 0.5 mm, rho = 2500 kg/m^3,
c_p = 800 J/(kg K), settled for 5000 steps (dt = 1e-5 s) on an adiabatic floor in a
periodic 8 x 8 mm box; atoms above z = 2.2 mm (149 of them) at 600 K, the rest at 300 K.
LIGGGHTS' thermalConductivity 100 W/(m K) sets the contact conductance (about 0.01 W/K
per contact, up to ~0.03 W/K per particle, so m c_p / G >= ~0.035 s); the server scene
uses the same rho and c_p (energies agree with LIGGGHTS' m c_p) and its own particle
conductivity, chosen per test. Each test's script adds the fix line and its own runs.

Every LIGGGHTS run is a ``parscale liggghts`` subprocess (via
``python -m parscale.client.liggghts_cli``, the same command before it is registered in
``parscale.server.cli``): LIGGGHTS exits the whole process on an error. The fix's shim is
built once per source into a per-session cache (``PARSCALE_NATIVE_CACHE``).
"""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from parscale.client import Client
from parscale.client.liggghts import last_error

from tests.support.server import ServerProcess

pytestmark = [pytest.mark.liggghts, pytest.mark.integration]

DATA = Path(__file__).parent / "data"
BED = DATA / "liggghts_bed.in"
CLI = [sys.executable, "-m", "parscale.client.liggghts_cli", "liggghts"]
STEPS = 2000
TUTORIALS = Path("/usr/share/doc/liggghts/examples/LIGGGHTS/Tutorials_public")
#: mpirun as root in a container needs these; harmless otherwise
MPI_ENV = {"OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1"}

#: The server scene: LIGGGHTS' particle density and heat capacity, no fluid (h = 0).
SCENE = """
[grid]
nodes = {nodes}
[material]
density = {density}
heat_capacity = {heat_capacity}
conductivity = {conductivity}
[boundary]
T_fluid = 300.0
h_fluid = 0.0
[solver]
integrator = "exact"
"""


def _library_loads() -> tuple[bool, str]:
    # in a subprocess: keep LIGGGHTS' MPI out of the pytest process
    proc = subprocess.run(
        [
            sys.executable,
            "-c",
            "import ctypes; ctypes.CDLL('libliggghts.so.3', mode=ctypes.RTLD_GLOBAL)",
        ],
        capture_output=True,
        text=True,
    )
    return proc.returncode == 0, proc.stderr.strip().splitlines()[-1:] or [""]


_OK, _WHY = _library_loads()
needs_liggghts = pytest.mark.skipif(
    not _OK,
    reason=f"libliggghts.so.3 cannot be loaded ({_WHY[0]}); install it with "
    "'apt-get install --no-install-recommends liggghts libliggghts3' (CI does)",
)


def start_server(
    path: Path,
    conductivity: float,
    nodes: int = 12,
    density: float = 2500.0,
    heat_capacity: float = 800.0,
) -> ServerProcess:
    path.mkdir(parents=True, exist_ok=True)
    scene = SCENE.format(
        conductivity=conductivity, nodes=nodes, density=density, heat_capacity=heat_capacity
    )
    return ServerProcess(path, scene_toml=scene)


def cli(in_file, out, *options, server=None, ranks=1):
    argv = [*CLI, str(in_file), "--out", str(out), *map(str, options)]
    if server is not None:
        argv += ["--server", server.address]
    if ranks > 1:
        argv = ["mpirun", "--oversubscribe", "-np", str(ranks), *argv]
    return argv


def run_all(*argvs, timeout=300, cwd=None):
    """Run CLI processes concurrently (in ``cwd``: where the scripts' relative dump paths
    point); return their CompletedProcess-like results."""
    env = {**os.environ, **MPI_ENV}
    procs = [
        subprocess.Popen(
            a, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=cwd
        )
        for a in argvs
    ]
    results = []
    for p, a in zip(procs, argvs, strict=True):
        out, err = p.communicate(timeout=timeout)
        results.append(subprocess.CompletedProcess(a, p.returncode, out, err))
    return results


def check_ok(proc):
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"


@pytest.fixture(scope="session", autouse=True)
def native_cache(tmp_path_factory):
    """One shim build per session, in a cache of its own."""
    old = os.environ.get("PARSCALE_NATIVE_CACHE")
    os.environ["PARSCALE_NATIVE_CACHE"] = str(tmp_path_factory.mktemp("native"))
    yield
    if old is None:
        os.environ.pop("PARSCALE_NATIVE_CACHE")
    else:
        os.environ["PARSCALE_NATIVE_CACHE"] = old


def bed(tmp_path, body, couple_every=10, name="bed.in", before=""):
    """The test bed (settled, hot top layer) + ``before`` + the fix line + ``body``."""
    path = tmp_path / name
    path.write_text(
        f"include {BED}\n{before}fix ps all parscale couple_every {couple_every}\n{body}\n"
    )
    return path


@pytest.fixture
def servers(tmp_path):
    started = []

    def start(conductivity, name="srv", **material):
        srv = start_server(tmp_path / name, conductivity, **material)
        started.append(srv)
        return srv

    yield start
    for srv in started:
        srv.stop()


# ---------------------------------------------------------------------------
@needs_liggghts
def test_contact_heat_flows_hot_to_cold_and_energy_is_conserved(tmp_path, servers):
    """h = 0: heat moves only by contact; lambda = 1 W/(m K) gives Bi ~ 5 inside. The
    script's own dump writes the fix's per-atom Tsurf/Tmean/Tcentre."""
    srv = servers(1.0)
    out = tmp_path / "out"
    script = bed(
        tmp_path,
        f"dump d all custom 1000 {tmp_path}/dump.txt id f_Tsurf f_Tmean f_Tcentre f_Temp[0]\n"
        f"run {STEPS}",
    )
    (proc,) = run_all(cli(script, out, server=srv))
    check_ok(proc)
    assert "coupled to parscale" in proc.stdout
    r = np.load(out / "results.npz")
    assert r["history_added"].sum() == 300 and r["history_removed"].sum() == 0
    hot = r["Temp0"] > 450.0
    assert 100 < hot.sum() < 200 and set(np.unique(r["Temp0"])) == {300.0, 600.0}
    # heat flows from the hot layer to the cold one (observed 600 -> 586.4, 300 -> 313.4 K)
    assert r["T_mean"][hot].mean() < 595.0 and r["T_mean"][~hot].mean() > 305.0
    assert r["T_mean"].max() <= 600.0 + 1e-9 and r["T_mean"].min() >= 300.0 - 1e-9
    # Bi ~ 5: the hot layer is cooled from its surface, the cold one heated through it
    for layer, sign in ((hot, 1.0), (~hot, -1.0)):
        centre, mean, surface = (r[k][layer].mean() for k in ("T_centre", "T_mean", "Temp"))
        assert sign * (centre - mean) > 1.0 and sign * (mean - surface) > 1.0
    # contact flows cancel pairwise and the exact propagator conserves each particle's
    # energy given its Q dt: observed max |E - E0| / E0 = 1.8e-15 over 200 exchanges
    energy = r["history_energy"]
    assert energy.size == 1 + STEPS // 10 and (np.diff(r["history_step"][1:]) == 10).all()
    assert np.abs(energy - energy[0]).max() <= 1e-12 * energy[0]
    np.testing.assert_array_equal(r["Temp"], r["T_surface"])  # Temp holds the surface
    with Client(srv.address) as c:  # the server holds what LIGGGHTS was given back
        got = c.get(r["ids"], ["T_surface", "T_mean", "T_centre", "time"])
        assert c.stats()["particles"] == 300
    np.testing.assert_array_equal(got["T_surface"], r["Temp"])
    np.testing.assert_allclose(got["T_mean"], r["T_mean"], rtol=1e-15, atol=0)
    np.testing.assert_array_equal(got["T_centre"], r["T_centre"])
    np.testing.assert_allclose(got["time"], STEPS * 1e-5, rtol=1e-12)
    # the dump at the last step holds the same numbers (written after the exchange)
    text = (tmp_path / "dump.txt").read_text()
    assert text.count("ITEM: TIMESTEP") == 3  # steps 5000 (set-up), 6000, 7000
    rows = np.array([line.split() for line in text.split("ITEM: ATOMS")[-1].splitlines()[1:]])
    rows = rows.astype(float)[np.argsort(rows[:, 0].astype(int))]
    np.testing.assert_array_equal(rows[:, 0], r["ids"])
    for col, key in ((1, "T_surface"), (2, "T_mean"), (3, "T_centre"), (4, "Temp")):
        np.testing.assert_allclose(rows[:, col], r[key], rtol=1e-5)  # dump: 6 digits


def _mpi_bed(tmp_path):
    """A bed read from a data file (identical on any rank count) that translates
    rigidly in x (floor shearing with it) while heat flows: atoms cross rank borders."""
    text = BED.read_text()
    (tmp_path / "settle.in").write_text(text.split("region hot")[0] + "write_data bed.data\n")
    subprocess.run(
        ["liggghts", "-in", "settle.in", "-screen", "settle.screen", "-log", "none"],
        cwd=tmp_path,
        check=True,
        capture_output=True,
    )
    setup = text[text.index("neighbor") : text.index("fix pts1")].replace(
        "zplane 0.0", "zplane 0.0 shear x 0.05"
    )
    script = tmp_path / "mpi.in"
    script.write_text(
        text.split("region domain")[0].replace("boundary p p f", "boundary p p f\nprocessors * * 1")
        + f"read_data {tmp_path}/bed.data\n"
        + setup
        + "fix integr all nve/sphere\n"
        + "fix ps all parscale couple_every 10\n"
        + "run 0\n"  # 'set' needs a run after the property/atom fixes
        + "region hot block INF INF INF INF 0.0022 INF units box\n"
        + "set region hot property/atom Temp 600.\n"  # between runs: resets on the server
        + "velocity all set 0.05 0. 0. sum no units box\n"
        + "run 1000\n"
    )
    return script


@needs_liggghts
@pytest.mark.slow
def test_two_and_four_mpi_ranks_equal_one_rank(tmp_path, servers):
    """mpirun -np 2 and 4: each rank couples its own atoms; ~40 of them migrate between
    ranks (the bed moves 0.5 mm in x across the rank borders). Energy closes to round-off
    (observed 1e-15) and every result equals the 1-rank run: positions to 3e-15 m (the
    force sums' order differs per rank), temperatures to 8e-9 K -- the contact conductance
    goes with sqrt(overlap), so a 3e-15 m position round-off moves it by ~1e-9 relative."""
    script = _mpi_bed(tmp_path)
    results = {}
    for ranks in (1, 2, 4):
        srv = servers(1.0, f"s{ranks}")
        (proc,) = run_all(cli(script, tmp_path / f"o{ranks}", server=srv, ranks=ranks))
        check_ok(proc)
        results[ranks] = r = np.load(tmp_path / f"o{ranks}" / "results.npz")
        assert r["nprocs"] == ranks and np.bincount(r["owner"]).size == ranks
        assert r["history_reset"].sum() == 149  # the script's 'set ... Temp 600.'
        energy = r["history_energy"][2:]  # after the reset
        assert np.abs(energy - energy[0]).max() <= 1e-12 * energy[0]
        with Client(srv.address) as c:
            assert c.stats()["particles"] == 300
            np.testing.assert_array_equal(c.get(r["ids"], ["T_surface"])["T_surface"], r["Temp"])
    one = results[1]
    assert np.abs(one["T_mean"] - one["Temp0"]).max() > 30.0  # heat did move
    for ranks in (2, 4):
        r = results[ranks]
        assert r["history_arrived"].sum() > 20  # atoms did change ranks
        np.testing.assert_array_equal(r["ids"], one["ids"])
        np.testing.assert_allclose(r["x"], one["x"], rtol=0, atol=1e-13)
        for key in ("Temp", "T_mean", "T_centre"):
            np.testing.assert_allclose(r[key], one[key], rtol=0, atol=1e-7)
        np.testing.assert_allclose(r["history_energy"], one["history_energy"], rtol=1e-13)


@needs_liggghts
@pytest.mark.slow
def test_tiny_biot_matches_liggghts_lumped_update(tmp_path, servers):
    """lambda = 1e5 W/(m K): flat profiles (Bi <= ~5e-5), so the coupled bed must follow
    LIGGGHTS' own update (the same script with --lumped); the DEM trajectories are
    identical. At couple_every 1 only Bi separates them (~Bi/5 x 105 K = 1e-3 K); at N > 1
    the coupling lag (Temp held for N steps), first order in N - 1 (observed before the
    fix existed: 0.140 K at N = 10, 0.295 K at N = 20)."""
    lumped = bed(tmp_path, f"run {STEPS}", name="lumped.in")
    procs = [cli(lumped, tmp_path / "lumped", "--lumped")]
    for n in (1, 10, 20):
        procs.append(
            cli(
                bed(tmp_path, f"run {STEPS}", n, f"n{n}.in"),
                tmp_path / f"n{n}",
                server=servers(1e5, f"s{n}"),
            )
        )
    for proc in run_all(*procs):
        check_ok(proc)
    ref = np.load(tmp_path / "lumped" / "results.npz")
    assert 50.0 < np.abs(ref["Temp"] - ref["Temp0"]).max() < 150.0
    err = {}
    for n in (1, 10, 20):
        r = np.load(tmp_path / f"n{n}" / "results.npz")
        np.testing.assert_array_equal(r["x"], ref["x"])  # same DEM trajectories
        err[n] = max(np.abs(r[k] - ref["Temp"]).max() for k in ("T_mean", "Temp"))
    assert err[1] < 5e-3
    assert err[10] < 0.5 and err[10] > 20 * err[1]  # the lag, not Bi, dominates at N = 10
    assert err[20] / err[10] == pytest.approx(19 / 9, rel=0.1)  # first order in N - 1


@needs_liggghts
def test_a_coupled_run_writes_a_series_paraview_reads(tmp_path, servers):
    """--vtk-every: the atoms' positions and temperatures as a .vtu/.pvd series that VTK's
    own XML reader opens; the last frame holds what the run's results hold."""
    from tests.test_vtk import read_series

    srv = servers(1.0)
    out = tmp_path / "out"
    (proc,) = run_all(cli(bed(tmp_path, "run 50"), out, "--vtk-every", 2, server=srv))
    check_ok(proc)
    frames = read_series(out / "paraview" / "particles.pvd")
    assert len(frames) == 3  # after exchanges 1, 3, 5
    r = np.load(out / "results.npz")
    t, points, data, cells = frames[-1]
    assert cells == r["ids"].size and points.shape == (r["ids"].size, 3)
    assert t == pytest.approx(50 * 1e-5)
    assert set(data) == {"id", "radius", "T_surface", "T_mean", "T_centre"}
    assert (data["T_mean"] >= 300.0 - 1e-9).all() and (data["T_mean"] <= 600.0 + 1e-9).all()


@needs_liggghts
def test_liggghts_dying_is_reported_with_its_error(tmp_path, servers):
    srv = servers(1.0)
    bad = tmp_path / "bad.in"  # an unknown command: LIGGGHTS exits while reading it
    bad.write_text("atom_style granular\nbogus_command 1 2\n")
    # mid-run: the floor goes, the bed falls out of the box, 'lost error' fires
    falls = bed(tmp_path, f"unfix floor\nthermo_modify lost error\nrun {STEPS}", name="f.in")
    p1, p2 = run_all(cli(bad, tmp_path / "o1", server=srv), cli(falls, tmp_path / "o2", server=srv))
    for proc, message in (
        (p1, "ERROR: Unknown command: bogus_command 1 2"),
        (p2, "ERROR: Lost atoms"),
    ):
        assert proc.returncode == 1, proc.stderr
        assert "LIGGGHTS (worker pid" in proc.stderr and "exited with code 1" in proc.stderr
        assert message in proc.stderr
    assert not (tmp_path / "o2" / "results.npz").exists()
    assert srv.alive()
    with Client(srv.address) as c:  # the falling bed died mid-run, at a thermo step
        held = c.stats()["particles"]  # atoms that fell out before were removed
    assert 0 < held < 300


@needs_liggghts
def test_inserted_and_lost_particles_follow_on_the_server(tmp_path, servers):
    """Bed falls out through the open bottom (lost silently) while new atoms pour in."""
    srv = servers(1.0)
    flow = bed(
        tmp_path,
        "unfix floor\nthermo_modify lost ignore norm no\n"
        "region top block 0. 0.008 0. 0.008 0.009 0.0115 units box\n"
        "fix ins2 all insert/rate/region seed 86028157 distributiontemplate pdd1 "
        "nparticles 200 particlerate 20000 insert_every 300 overlapcheck yes "
        f"vel constant 0. 0. -0.5 region top\nrun {STEPS}",
    )
    (proc,) = run_all(cli(flow, tmp_path / "o", server=srv))
    check_ok(proc)
    r = np.load(tmp_path / "o" / "results.npz")
    added, removed = r["history_added"][1:].sum(), r["history_removed"].sum()
    assert added > 50 and removed > 50 and r["ids"].size == 300 + added - removed
    np.testing.assert_array_equal(
        np.cumsum(r["history_added"][1:] - r["history_removed"][1:]), r["history_n"][1:] - 300
    )
    new = r["ids"] > 300
    assert new.any() and (r["T_mean"][new] >= 300.0 - 1e-9).all()
    assert (r["Temp0"][new] == 300.0).all() and (r["t0"][new] > 0.0).all()
    assert (r["t0"][~new] == 0.0).all()
    with Client(srv.address) as c:
        assert c.stats()["particles"] == r["ids"].size  # exactly LIGGGHTS' atoms
        got = c.get(r["ids"], ["time", "T_surface", "radius"])
    np.testing.assert_allclose(got["time"], STEPS * 1e-5, rtol=1e-12)
    np.testing.assert_array_equal(got["T_surface"], r["Temp"])
    np.testing.assert_array_equal(got["radius"], r["radius"])


@needs_liggghts
def test_overlapped_exchanges_give_the_blocking_results_bit_for_bit(tmp_path, servers):
    """'overlap yes' collects each exchange in the next DEM step (the server solves while
    LIGGGHTS computes it), or at once where output is due: the bed that falls out and is
    refilled (insertion, loss, re-neighbouring) ends exactly as with 'overlap no'."""
    flow = (
        "unfix floor\nthermo_modify lost ignore norm no\nthermo 25\n"
        "region top block 0. 0.008 0. 0.008 0.009 0.0115 units box\n"
        "fix ins2 all insert/rate/region seed 86028157 distributiontemplate pdd1 "
        "nparticles 200 particlerate 20000 insert_every 300 overlapcheck yes "
        "vel constant 0. 0. -0.5 region top\nrun 1500"
    )
    results = {}
    for overlap in ("yes", "no"):
        srv = servers(1.0, f"s-{overlap}")
        script = bed(tmp_path, flow, f"5 overlap {overlap}", name=f"{overlap}.in")
        (proc,) = run_all(cli(script, tmp_path / overlap, server=srv))
        check_ok(proc)
        results[overlap] = np.load(tmp_path / overlap / "results.npz")
    yes, no = results["yes"], results["no"]
    assert no["history_overlapped"].sum() == 0
    # 300 exchanges: those at a thermo step (every 25: 60) collected at once, the rest later
    assert yes["history_overlapped"].sum() == 300 - 60
    assert yes["history_added"][1:].sum() > 50 and yes["history_removed"].sum() > 50
    for key in ("ids", "x", "Temp", "T_surface", "T_mean", "T_centre", "Temp0", "t0"):
        np.testing.assert_array_equal(yes[key], no[key], err_msg=key)
    for key in ("step", "n", "added", "removed", "energy", "T_avg"):
        np.testing.assert_array_equal(yes[f"history_{key}"], no[f"history_{key}"], err_msg=key)


@needs_liggghts
def test_heat_source_reaches_the_server_as_q_imposed(tmp_path, servers):
    """heatSource +0.5 W (hot layer) / -0.25 W (cold), set between runs of a label/jump
    loop of 'run 100' (the script's own loop): the server's energy changes by exactly
    sum(heatSource) t, and the particles warm like LIGGGHTS' own update says."""
    loop = (
        "group hotg region hot\ngroup coldg subtract all hotg\n"
        "variable a loop 10\nlabel again\n"
        "set group hotg property/atom heatSource 0.5\n"
        "set group coldg property/atom heatSource -0.25\n"
        "run 100 post no\nnext a\njump SELF again\n"
    )
    srv = servers(1e5)
    script = bed(tmp_path, loop)
    coupled, lumped = run_all(
        cli(script, tmp_path / "c", server=srv), cli(script, tmp_path / "l", "--lumped")
    )
    check_ok(coupled)
    check_ok(lumped)
    assert "heatSource passed on as Q_imposed" in coupled.stdout
    assert "runs             10 " in coupled.stdout
    r, ref = np.load(tmp_path / "c" / "results.npz"), np.load(tmp_path / "l" / "results.npz")
    q = r["Q_imposed"]
    assert set(np.unique(q)) == {-0.25, 0.5}
    # contact flows cancel pairwise, the floor is adiabatic: only the sources change the
    # energy (observed relative error 2e-12 of the 0.3675 J gained)
    energy = r["history_energy"]
    gained = q.sum() * 1000 * 1e-5
    assert energy[-1] - energy[0] == pytest.approx(gained, rel=1e-8)
    hot = q > 0  # per layer as LIGGGHTS' lumped update (Bi ~ 5e-5, the coupling lag)
    for layer in (hot, ~hot):
        d = (r["T_mean"] - r["Temp0"])[layer].mean()
        d_ref = (ref["Temp"] - ref["Temp0"])[layer].mean()
        assert abs(d_ref) > 1.0 and d == pytest.approx(d_ref, rel=0.02)
    mc = 2500.0 * 4.0 / 3.0 * np.pi * 0.0005**3 * 800.0 * r["ids"].size
    assert r["T_mean"].mean() - r["Temp0"].mean() == pytest.approx(gained / mc, rel=1e-6)


@needs_liggghts
def test_material_mismatch_is_refused_unless_allowed(tmp_path, servers):
    """The server scene's heat capacity 300 against LIGGGHTS' 800 J/(kg K), density 2400
    against 2500 kg/m^3: refused naming both values, or run with a warning."""
    srv = servers(1.0, heat_capacity=300.0, density=2400.0)
    script = bed(tmp_path, "run 20")
    (refused,) = run_all(cli(script, tmp_path / "a", "--var", "settle", 200, server=srv))
    assert refused.returncode == 2, refused.stderr
    err = refused.stderr
    assert "heat capacity: LIGGGHTS 800 J/(kg K)" in err and "server scene 300 J/(kg K)" in err
    assert "relative difference +1.67" in err and "property/global thermalCapacity" in err
    assert "density: LIGGGHTS 2500 kg/m^3" in err and "server scene 2400 kg/m^3" in err
    assert "--allow-material-mismatch" in err
    with Client(srv.address) as c:
        assert c.stats()["particles"] == 0  # refused before anything was handed over
    (allowed,) = run_all(
        cli(script, tmp_path / "b", "--var", "settle", 200, "--allow-material-mismatch", server=srv)
    )
    check_ok(allowed)
    assert "warning: LIGGGHTS' material differs" in allowed.stderr


@needs_liggghts
def test_heat_the_coupling_cannot_pass_on_is_refused(tmp_path, servers):
    """CFDEM's convective heat (per-atom convectiveHeatFlux, added into heatFlux) would
    reach the server as contact heat: refused, naming it and the way to do it instead."""
    srv = servers(1.0)
    cfd = bed(
        tmp_path,
        "fix cvf all property/atom convectiveHeatFlux scalar yes no no 0.\nrun 10",
    )
    (proc,) = run_all(cli(cfd, tmp_path / "o", "--var", "settle", 200, server=srv))
    assert proc.returncode == 2, proc.stderr
    assert "CFDEM's convective heat from the fluid" in proc.stderr
    assert "fix cvf (property/atom convectiveHeatFlux)" in proc.stderr
    assert "heatFluid and heatTransCoeff" in proc.stderr


@needs_liggghts
def test_a_server_holding_particles_is_refused_before_liggghts_runs(tmp_path, servers):
    srv = servers(1.0)
    with Client(srv.address) as c:
        c.add([1, 2], 0.0005, [300.0, 300.0])
    (proc,) = run_all(cli(bed(tmp_path, "run 10"), tmp_path / "o", server=srv))
    assert proc.returncode == 2, proc.stderr
    assert "already holds 2 particles" in proc.stderr and "DUPLICATE_ID" in proc.stderr
    assert not (tmp_path / "o" / "liggghts.screen").exists()  # LIGGGHTS never started


@needs_liggghts
def test_an_input_without_the_fix_line_is_refused(tmp_path, servers):
    """The issue's first complaint: a run that couples nothing must not exit 0."""
    srv = servers(1.0)
    plain = tmp_path / "plain.in"
    plain.write_text(f"include {BED}\nrun 10\n")
    (proc,) = run_all(cli(plain, tmp_path / "o", "--var", "settle", 200, server=srv))
    assert proc.returncode == 2, proc.stderr
    assert "has no 'fix ID all parscale couple_every N' line" in proc.stderr
    assert "nothing was coupled" in proc.stderr
    bad = bed(tmp_path, "run 10", name="bad.in").read_text().replace("couple_every 10", "every 10")
    (tmp_path / "bad.in").write_text(bad)
    (proc,) = run_all(cli(tmp_path / "bad.in", tmp_path / "o2", server=srv))
    assert proc.returncode == 1 and "unknown keyword 'every'" in proc.stderr


def _restart_script(tmp_path, restart_file, steps):
    """Read ``restart_file`` and define again what the restart file does not hold (the
    bed's fixes, pair style, newton, the fix line with the same ID and style), then run
    with the atoms held in place."""
    text = BED.read_text()
    script = tmp_path / "resume.in"
    script.write_text(
        text[: text.index("atom_style")]  # the -var defaults
        + "atom_modify map array sort 0 0\n"
        + f"read_restart {restart_file}\n"
        + "newton off\ncommunicate single vel yes\n"
        + text[text.index("neighbor") : text.index("fix pts1")]
        + "fix ps all parscale couple_every 10\n"  # no nve/sphere: the bed stays put
        + f"thermo 1000\nrun {steps}\n"
    )
    return script


@needs_liggghts
def test_restart_file_and_checkpoint_resume_the_coupled_run(tmp_path):
    """Run A: 400 steps straight. Run B: 200 steps + 'write_restart' (the fix has the
    server write its checkpoint with it), then a new LIGGGHTS reads the restart file and
    runs 200 more against a server restored from the checkpoint ('parscale serve
    --restore'). B ends where A does to round-off: the restart file's atoms and clock
    match the server's particles and times, none is added twice. The settled bed is held
    in place (no nve/sphere after the settling): LIGGGHTS' own restart of a moving bed
    is not exact (observed: positions 4e-7 m apart after 200 steps; parscale does not
    touch the forces, so that is LIGGGHTS' own), which would move the contact
    conductances. The same restart against a
    server restored from A's last checkpoint (t = 4 ms, not 2 ms) or against a fresh
    server, or with the fix under another ID, is refused before a step is made."""
    half = 200
    scene = SCENE.format(conductivity=1.0, nodes=12, density=2500.0, heat_capacity=800.0)
    srv_a, srv_b = (
        ServerProcess(d, scene_toml=scene, extra=["--checkpoint", str(d / f"{d.name}.npz")])
        for d in (tmp_path / "a", tmp_path / "b")
        if d.mkdir() is None
    )
    restart = tmp_path / "bed.restart"
    started = [srv_a, srv_b]
    try:
        run_a, run_b1 = run_all(
            cli(
                bed(tmp_path, f"unfix integr\nrun {2 * half}", name="a.in"),
                tmp_path / "oa",
                server=srv_a,
            ),
            cli(
                bed(tmp_path, f"unfix integr\nrun {half}\nwrite_restart {restart}", name="b.in"),
                tmp_path / "ob1",
                server=srv_b,
            ),
        )
        check_ok(run_a)
        check_ok(run_b1)
        assert "server checkpoint" in run_b1.stdout and "(300 particles)" in run_b1.stdout
        srv_a.stop()
        srv_b.stop()
        resume = _restart_script(tmp_path, restart, half)
        restored = {}
        for name, ckpt in (("b2", tmp_path / "b" / "b.npz"), ("late", tmp_path / "a" / "a.npz")):
            (tmp_path / name).mkdir()
            restored[name] = ServerProcess(tmp_path / name, args=["--restore", str(ckpt)])
            started.append(restored[name])
        (tmp_path / "fresh").mkdir()
        fresh = ServerProcess(tmp_path / "fresh", scene_toml=scene)
        started.append(fresh)
        renamed = tmp_path / "renamed.in"  # another fix ID: the clock is not found
        renamed.write_text(resume.read_text().replace("fix ps all", "fix other all"))
        run_b2, late, empty, other = run_all(
            cli(resume, tmp_path / "ob2", server=restored["b2"]),
            cli(resume, tmp_path / "olate", server=restored["late"]),
            cli(resume, tmp_path / "oempty", server=fresh),
            cli(renamed, tmp_path / "oother", server=fresh),
        )
        check_ok(run_b2)
        for proc, message in (
            (late, "the server's checkpoint is at another time than LIGGGHTS' restart file"),
            (empty, "restart file marks 300 atoms as held by the server, but the server holds 0"),
            (other, "found no coupling clock of its own in it: define the fix with the same ID"),
        ):
            assert proc.returncode == 2, proc.stderr
            assert message in proc.stderr
        assert "particles at t = 0.004 s, the restart file's coupling clock t = 0.002 s" in (
            late.stderr
        )
        with Client(fresh.address) as c:
            assert c.stats()["particles"] == 0  # nothing was added
        with Client(restored["b2"].address) as c:
            got = c.get(np.arange(1, 301), ["time", "T_surface"])
    finally:
        for srv in started:
            srv.stop()
    a, b1, b2 = (np.load(tmp_path / o / "results.npz") for o in ("oa", "ob1", "ob2"))
    assert b2["history_added"].sum() == 0 and b2["history_reset"].sum() == 0
    assert b1["history_added"].sum() == 300
    assert float(b2["time"]) == pytest.approx(2 * half * 1e-5, rel=1e-12)
    np.testing.assert_allclose(got["time"], 2 * half * 1e-5, rtol=1e-12)
    np.testing.assert_array_equal(got["T_surface"], b2["Temp"])
    np.testing.assert_array_equal(b2["ids"], a["ids"])
    assert np.abs(a["T_mean"] - a["Temp0"]).max() > 5.0  # heat did move
    np.testing.assert_array_equal(b2["x"], a["x"])  # (binary in the restart file)
    for key in ("Temp", "T_mean", "T_centre"):
        np.testing.assert_allclose(b2[key], a[key], rtol=1e-13, atol=0)
    # A's exchanges after step 200 are B2's (B2's first row: its set-up at t = 2 ms)
    second = a["history_t"] > half * 1e-5 + 1e-12
    np.testing.assert_allclose(b2["history_t"][1:], a["history_t"][second], rtol=1e-12)
    np.testing.assert_allclose(b2["history_energy"][1:], a["history_energy"][second], rtol=1e-13)


# -- the tutorials of liggghts-doc, as their users have them -------------------------
def _tutorial(tmp_path, folder, after, line):
    """The tutorial's input in a copy of its folder, ``line`` added after ``after``."""
    src = TUTORIALS / folder
    if not src.is_dir():
        pytest.skip(f"liggghts-doc is not installed ({src} missing)")
    dst = tmp_path / Path(folder).name
    shutil.copytree(src, dst)
    (dst / "post").mkdir(exist_ok=True)
    name = next(p for p in dst.glob("in.*") if p.name != "in.pascal")
    text = name.read_text()
    assert text.count(after) == 1, f"the tutorial no longer has {after!r}"
    name.write_text(text.replace(after, after + "\n" + line))
    return name


HEAT_FIX = "fix             heattransfer all heat/gran initial_temperature 300."


@needs_liggghts
@pytest.mark.slow
def test_tutorial_heat_transfer_1_matches_liggghts_at_small_biot(tmp_path, servers):
    """heatTransfer_1 (in.heatGran) with the one added line, couple_every 1, and the
    documented scene (its rho 8000 kg/m^3 and c_p 10 J/(kg K), lambda = 1e5 W/(m K), so
    Bi ~ 1e-6): the coupled run must reproduce LIGGGHTS' own lumped update (the same
    script with --lumped) to 2e-4 of the temperature moved (the half bed set to 800 K
    between runs, against 300 K)."""
    script = _tutorial(tmp_path, "heatTransfer_1", HEAT_FIX, "fix ps all parscale couple_every 1")
    srv = servers(1e5, density=8000.0, heat_capacity=10.0)
    coupled, lumped = run_all(
        cli(script, tmp_path / "c", server=srv),
        cli(script, tmp_path / "l", "--lumped"),
        timeout=1800,
        cwd=script.parent,
    )
    check_ok(coupled)
    check_ok(lumped)
    r, ref = np.load(tmp_path / "c" / "results.npz"), np.load(tmp_path / "l" / "results.npz")
    np.testing.assert_array_equal(r["ids"], ref["ids"])
    np.testing.assert_array_equal(r["x"], ref["x"])  # the fix does not touch the DEM
    assert r["history_reset"].sum() > 300  # the script's 'set region halfbed ... Temp 800.'
    moved = np.abs(ref["Temp"] - ref["Temp0"]).max()
    assert moved > 50.0
    err = max(np.abs(r[k] - ref["Temp"]).max() for k in ("T_mean", "Temp"))
    assert err <= 2e-4 * moved
    after = r["history_step"] > r["history_step"][np.flatnonzero(r["history_reset"])[-1]]
    energy = r["history_energy"][after]
    assert np.abs(energy - energy[0]).max() <= 1e-10 * energy[0]


@needs_liggghts
@pytest.mark.slow
def test_tutorial_heat_transfer_2_heat_sources_balance(tmp_path, servers):
    """heatTransfer_2 with the one added line (couple_every 10): heatSource +-1.5 W in two
    side regions, set by the script between its runs. The server's energy changes by
    sum(heatSource) t exactly, and the sources' particles move like LIGGGHTS alone."""
    script = _tutorial(tmp_path, "heatTransfer_2", HEAT_FIX, "fix ps all parscale couple_every 10")
    srv = servers(5.0, density=8000.0, heat_capacity=10.0)
    coupled, lumped = run_all(
        cli(script, tmp_path / "c", server=srv),
        cli(script, tmp_path / "l", "--lumped"),
        timeout=1800,
        cwd=script.parent,
    )
    check_ok(coupled)
    check_ok(lumped)
    r, ref = np.load(tmp_path / "c" / "results.npz"), np.load(tmp_path / "l" / "results.npz")
    np.testing.assert_array_equal(r["ids"], ref["ids"])
    step, energy = r["history_step"], r["history_energy"]
    on = step >= 30000  # the sources are set after 'run 30000 upto' (the settling)
    t_on = (step[-1] - step[on][0]) * 2.5e-5
    assert energy[-1] - energy[on][0] == pytest.approx(r["Q_imposed"].sum() * t_on, rel=1e-8)
    for sign in (1.5, -1.5):
        m = r["Q_imposed"] == sign
        assert m.sum() > 50
        d = (r["T_mean"] - r["Temp0"])[m].mean()
        d_ref = (ref["Temp"] - ref["Temp0"])[m].mean()
        assert abs(d_ref) > 5.0 and d == pytest.approx(d_ref, rel=0.02)


PASCAL = "ParScale/heatTransferBed_paScal"
#: Debian's LIGGGHTS-PUBLIC 3.8 knows only 'constant' radii ("invalid radius random style"
#: for the tutorial's 'gaussian', a LIGGGHTS-PRO style): the two templates at their means
PUBLIC_RADII = {
    "radius gaussian number 0.008 2.5e-3": "radius constant 0.008",
    "radius gaussian number 0.002 0.1e-3": "radius constant 0.002",
}


def pascal_scene(folder: Path, nodes: int | None = None) -> str:
    """The parscale scene of a ParScale case folder's ``pascal/`` settings (see
    docs/liggghts.md): nGridPoints -> [grid] nodes on finite volumes (ParScale's grid),
    the solid's constant density, heat capacity and thermal conductivity -> [material];
    the heat-transfer coefficient's model value -> [boundary] h_fluid (the default only:
    the coupling passes LIGGGHTS' per-atom heatTransCoeff / heatFluid every exchange)."""
    import json

    def const(name):
        text = (folder / "pascal" / "settings" / f"model_{name}.json").read_text()
        return float(json.loads(text)["properties"]["const_value"])

    words = (folder / "pascal" / "in.pascal").read_text().split()
    grid = int(words[words.index("nGridPoints") + 1])
    return (
        f'[grid]\nscheme = "fv"\nnodes = {nodes or grid}\n[material]\n'
        f"density = {const('heatDensity_solid')}\n"
        f"heat_capacity = {const('heatCapacity_solid')}\n"
        f"conductivity = {const('heatThermalConductivity_solid')}\n"
        f"[boundary]\nT_fluid = 350.0\nh_fluid = {const('heatTransferCoeff')}\n"
        '[solver]\nintegrator = "exact"\n'
    )


def _pascal_tutorial(tmp_path, loops):
    """heatTransferBed_paScal in a copy of its folder, its own 'couple/pascal' line, its
    'variable a loop 8000' (not overridable by -var: a loop variable) cut to ``loops``."""
    src = TUTORIALS / PASCAL
    if not src.is_dir():
        pytest.skip(f"liggghts-doc is not installed ({src} missing)")
    dst = tmp_path / src.name
    shutil.copytree(src, dst)
    (dst / "post").mkdir(exist_ok=True)
    script = dst / "in.liggghts"
    text = script.read_text()
    assert "fix         coupling_pascal all couple/pascal reneighbor_at_least_every 1 " in text
    for old, new in {**PUBLIC_RADII, "variable a loop 8000": f"variable a loop {loops}"}.items():
        assert text.count(old) == 1, f"the tutorial no longer has {old!r}"
        text = text.replace(old, new)
    script.write_text(text)
    return script


@needs_liggghts
def test_pascal_tutorial_radii_need_liggghts_pro(tmp_path):
    """Why the test changes the tutorial's radii: plain LIGGGHTS 3.8 refuses them."""
    src = TUTORIALS / PASCAL
    if not src.is_dir():
        pytest.skip(f"liggghts-doc is not installed ({src} missing)")
    proc = subprocess.run(
        ["liggghts", "-in", str(src / "in.liggghts"), "-log", "none"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        errors="replace",  # LIGGGHTS prints freed memory after this message
    )
    assert proc.returncode != 0 and "invalid radius random style" in proc.stdout


@needs_liggghts
@pytest.mark.slow
def test_tutorial_heat_transfer_bed_pascal_matches_crank(tmp_path):
    """ParScale's heatTransferBed_paScal with its own 'couple/pascal ... couple_every 1'
    line and the scene of its pascal/ JSON files (10 nodes, rho 1000 kg/m^3, c_p 3920
    J/(kg K), lambda 2 W/(m K)), cut to 300 loops of 'run 10' (0.03 s; the tutorial:
    8000). Its thermalConductivity is 0: no contact heat, every particle is an isolated
    sphere at LIGGGHTS' initial 800 K in a fluid at h = 800 W/(m^2 K) (its heatTransCoeff)
    and 400 K, or 500 K in x > 0.1 m (its heatFluid, re-set by region every 10 steps).
    LIGGGHTS has no lumped reference for that (heat/gran ignores heatTransCoeff), so the
    reference is Crank's series for a convectively heated sphere (eq. 6.39, Bi = 0.8 and
    3.2 for r = 2 and 8 mm) per particle. The particles fall freely for 0.03 s (x is
    fixed); the same run at 40 nodes shows the grid error and its order. LIGGGHTS'
    thermalCapacity 10 differs from the JSON's 3920 (refused without
    --allow-material-mismatch); it enters nothing here (no contact conductance, LIGGGHTS'
    own update off). Observed (0.03 s): surface 3.7 / 0.15 K off at 10 / 40 nodes for
    r = 2 mm (order 2.3), 16 / 4.3 K for r = 8 mm (pre-asymptotic: a 0.12 mm skin);
    mean within 1.4 % / 0.11 % (2 mm) and 3.0 % / 1.3 % (8 mm) of the change."""
    from parscale.server.references_heat import robin_sphere, robin_sphere_mean

    script = _pascal_tutorial(tmp_path, loops=300)
    runs = {}
    for nodes in (10, 40):
        path = tmp_path / f"s{nodes}"
        path.mkdir()
        srv = ServerProcess(path, scene_toml=pascal_scene(script.parent, nodes))
        runs[nodes] = (srv, tmp_path / f"o{nodes}")
    try:
        procs = run_all(
            *(cli(script, out, "--allow-material-mismatch", server=s) for s, out in runs.values()),
            timeout=1800,
            cwd=script.parent,
        )
    finally:
        for srv, _ in runs.values():
            srv.stop()
    for proc in procs:
        check_ok(proc)
        assert "heat capacity: LIGGGHTS 10 J/(kg K)" in proc.stderr
        assert "heatTransCoeff / heatFluid passed on as h_fluid / T_fluid" in proc.stdout
    diffusivity = 2.0 / (1000.0 * 3920.0)
    err = {}
    for nodes, (_, out) in runs.items():
        r = np.load(out / "results.npz")
        assert r["ids"].size == 800 and r["couple_every"] == 1
        assert set(np.unique(r["Temp0"])) == {800.0}
        t, x = float(r["time"]), r["x"][:, 0]
        assert t == pytest.approx(300 * 10 * 1e-5, rel=1e-12)
        assert np.abs(x - 0.1).min() > 1e-5  # no particle on the region's border
        for radius in (0.002, 0.008):
            for t_fluid, side in ((500.0, x > 0.1), (400.0, x < 0.1)):
                group = (r["radius"] == radius) & side
                assert group.sum() > 100
                kw = dict(radius=radius, diffusivity=diffusivity, biot=800.0 * radius / 2.0)
                kw.update(T0=800.0, T_env=t_fluid, n_terms=4000)  # Fo >= 2e-4: converged
                surface, centre = robin_sphere([1.0, 0.0], t, **kw)
                mean = robin_sphere_mean(t, **kw)
                # isolated particles: every one of the group has the same history
                assert np.ptp(r["T_mean"][group]) < 1e-9
                np.testing.assert_allclose(r["T_centre"][group], centre, atol=1e-3)
                err[nodes, radius, t_fluid] = (
                    np.abs(r["Temp"][group] - surface).max(),
                    np.abs(r["T_mean"][group] - mean).max() / (800.0 - mean),
                )
    for radius in (0.002, 0.008):
        for t_fluid in (400.0, 500.0):
            (s10, m10), (s40, m40) = err[10, radius, t_fluid], err[40, radius, t_fluid]
            assert m10 < 0.04 and m40 < 0.02 and m40 < m10 / 2.0  # mean: share of change
            assert s40 < s10 / 2.0
            if radius == 0.002:  # resolved: second order in the node spacing
                assert s40 < 0.3 and np.log(s10 / s40) / np.log(4.0) > 1.9


# -- no LIGGGHTS needed --------------------------------------------------------------
def test_old_options_say_where_the_coupling_went(tmp_path):
    proc = subprocess.run(
        [*CLI, str(BED), "--couple-every", "10", "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "fix ps all parscale couple_every N" in proc.stderr
    proc = subprocess.run([*CLI, str(tmp_path / "nope.in")], capture_output=True, text=True)
    assert proc.returncode == 2 and "not found" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_unreachable_server_fails_before_liggghts_starts(tmp_path):
    argv = [*CLI, str(BED), "--out", str(tmp_path), "--server", "tcp://127.0.0.1:1"]
    proc = subprocess.run([*argv, "--timeout", "0.5"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "no reply to 'hello'" in proc.stderr or "cannot build fix parscale" in proc.stderr
    assert not (tmp_path / "liggghts.screen").exists()


def test_a_missing_compiler_names_the_packages(tmp_path):
    """Without mpicxx the shim cannot be built: the error names the Debian packages."""
    env = {**os.environ, "PATH": str(tmp_path), "PARSCALE_NATIVE_CACHE": str(tmp_path / "c")}
    proc = subprocess.run(
        [sys.executable, "-c", "from parscale.client.liggghts_native import build; build()"],
        capture_output=True,
        text=True,
        env=env,
    )
    assert proc.returncode != 0
    assert "mpicxx not found" in proc.stderr and "libliggghts-dev libopenmpi-dev" in proc.stderr


def test_last_error_reads_the_screen_file(tmp_path):
    screen = tmp_path / "screen"
    assert last_error(screen) is None
    screen.write_text(
        "LIGGGHTS (Version 3.8.0)\nERROR: first (a.cpp:1)\nStep\n"
        "ERROR: Unable to calculate region volume. Possible sources:\n"
        "  - a region without bounds\n\nLoop time\n"
    )
    assert last_error(screen) == (
        "ERROR: Unable to calculate region volume. Possible sources:\n  - a region without bounds"
    )
    screen.write_text("all fine\n")
    assert last_error(screen) is None


def test_registered_in_the_parscale_command():
    proc = subprocess.run(
        [sys.executable, "-m", "parscale.server.cli", "liggghts", "--help"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr  # registered: no "invalid choice"
    assert "fix ps all parscale couple_every N" in proc.stdout


def test_a_crash_without_error_line_is_reported_with_the_signal(tmp_path, capsys):
    from parscale.client.liggghts_cli import EXIT_LIGGGHTS, EXIT_PARSCALE, _report

    screen = tmp_path / "liggghts.screen"
    screen.write_text("Setting up run ...\ninsertion: proc 0 at 10 %\n")
    assert _report(-11, screen, 4242) == EXIT_LIGGGHTS
    err = capsys.readouterr().err
    assert "killed by signal SIGSEGV" in err and "insertion: proc 0 at 10 %" in err
    # a worker that reported a parscale-side error itself keeps its code and is not repeated
    assert _report(EXIT_PARSCALE, screen, 4242) == EXIT_PARSCALE
    assert capsys.readouterr().err == ""
