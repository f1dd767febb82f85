"""Real LIGGGHTS 3.8 (Debian libliggghts3) as a DEM client of a real ``parscale serve``.

The bed (tests/data/liggghts_bed.in): 300 spheres, r = 0.5 mm, rho = 2500 kg/m^3,
c_p = 800 J/(kg K), settled for 5000 steps (dt = 1e-5 s) on an adiabatic floor in a
periodic 8 x 8 mm box; atoms above z = 2.2 mm (149 of them) at 600 K, the rest at 300 K.
LIGGGHTS' thermalConductivity 100 W/(m K) sets the contact conductance (about 0.01 W/K
per contact, up to ~0.03 W/K per particle, so m c_p / G >= ~0.035 s); the server scene
uses the same rho and c_p (energies agree with LIGGGHTS' m c_p) and its own particle
conductivity, chosen per test. The coupled run of 2000 steps (0.02 s) moves up to ~105 K.

Every LIGGGHTS run is a ``parscale liggghts`` subprocess (via
``python -m parscale.client.liggghts_cli``, the same command before it is registered in
``parscale.server.cli``): LIGGGHTS exits the whole process on an error.
"""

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


def cli(in_file, out, *options, server=None):
    argv = [*CLI, str(in_file), "--out", str(out), *map(str, options)]
    if server is not None:
        argv += ["--server", server.address]
    return argv


def run_all(*argvs, timeout=120):
    """Run CLI processes concurrently; return their CompletedProcess-like results."""
    procs = [
        subprocess.Popen(a, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for a in argvs
    ]
    results = []
    for p, a in zip(procs, argvs, strict=True):
        out, err = p.communicate(timeout=timeout)
        results.append(subprocess.CompletedProcess(a, p.returncode, out, err))
    return results


def check_ok(proc):
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"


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
    """h = 0: heat moves only by contact; lambda = 1 W/(m K) gives Bi ~ 5 inside."""
    srv = servers(1.0)
    out = tmp_path / "out"
    (proc,) = run_all(cli(BED, out, "--couple-every", 10, "--steps", STEPS, server=srv))
    check_ok(proc)
    assert "coupled to parscale" in proc.stdout
    r = np.load(out / "results.npz")
    np.testing.assert_array_equal(r["ids"], r["ids0"])  # nothing inserted or lost
    hot = r["Temp0"] > 450.0
    assert 100 < hot.sum() < 200 and set(np.unique(r["Temp0"])) == {300.0, 600.0}
    # heat flows from the hot layer to the cold one (observed 600 -> 586.4, 300 -> 313.4 K)
    assert r["T_mean"][hot].mean() < 595.0 and r["T_mean"][~hot].mean() > 305.0
    assert r["T_mean"].max() <= 600.0 + 1e-9 and r["T_mean"].min() >= 300.0 - 1e-9
    # inside the particles (Bi ~ 5): the hot layer is cooled from its surface, the cold one
    # heated through it, so the surface leads and the centre lags
    for layer, sign in ((hot, 1.0), (~hot, -1.0)):
        centre, mean, surface = (r[k][layer].mean() for k in ("T_centre", "T_mean", "Temp"))
        assert sign * (centre - mean) > 1.0 and sign * (mean - surface) > 1.0
    # energy: contact flows are antisymmetric pairwise (sum/abs-sum observed 4e-15), and the
    # exact propagator conserves each particle's energy given its Q dt to round-off, so the
    # server's total stays constant to round-off: observed max |E - E0| / E0 = 4e-14 over
    # 200 coupling steps of a 141 J bed; the 1e-12 bound leaves a factor 25.
    q = r["Q_contact"]
    assert abs(q.sum()) <= 1e-12 * np.abs(q).sum()
    energy = r["history_energy"]
    assert energy.size == STEPS // 10 + 1
    assert np.abs(energy - energy[0]).max() <= 1e-12 * energy[0]
    # the server holds exactly what LIGGGHTS was given back, at the coupling end time
    with Client(srv.address) as c:
        got = c.get(r["ids"], ["T_surface", "T_mean", "T_centre", "time", "energy"])
        assert c.stats()["particles"] == r["ids"].size
    np.testing.assert_array_equal(got["T_surface"], r["Temp"])
    # the exact propagator computes the step's T_mean in its matrix product (a different
    # summation order than the volume average of the stored profile): equal to round-off
    np.testing.assert_allclose(got["T_mean"], r["T_mean"], rtol=1e-15, atol=0)
    np.testing.assert_array_equal(got["T_centre"], r["T_centre"])
    np.testing.assert_allclose(got["time"], STEPS * 1e-5, rtol=1e-12)
    assert got["energy"].sum() == pytest.approx(energy[-1], rel=1e-14)


@needs_liggghts
def test_a_coupled_run_writes_a_series_paraview_reads(tmp_path, servers):
    """--vtk-every: the atoms' positions and temperatures as a .vtu/.pvd series that VTK's
    own XML reader opens; the last frame holds what the run's results hold."""
    from tests.test_vtk import read_series

    srv = servers(1.0)
    out = tmp_path / "out"
    (proc,) = run_all(
        cli(BED, out, "--couple-every", 10, "--steps", 50, "--vtk-every", 2, server=srv)
    )
    check_ok(proc)
    frames = read_series(out / "paraview" / "particles.pvd")
    assert len(frames) == 3  # after couplings 1, 3, 5
    r = np.load(out / "results.npz")
    t, points, data, cells = frames[-1]
    assert cells == r["ids"].size and points.shape == (r["ids"].size, 3)
    assert t == pytest.approx(50 * 1e-5)  # after the 5th coupling
    assert set(data) == {"id", "radius", "T_surface", "T_mean", "T_centre"}
    assert (data["T_mean"] >= 300.0 - 1e-9).all() and (data["T_mean"] <= 600.0 + 1e-9).all()


@needs_liggghts
@pytest.mark.slow
def test_tiny_biot_matches_liggghts_lumped_update(tmp_path, servers):
    """lambda = 1e5 W/(m K): flat profiles, so coupling must reproduce LIGGGHTS' own update.

    The server's conductivity is unrelated to LIGGGHTS' thermalConductivity (100, which
    sets the contact conductance G <= ~0.03 W/K per particle): Bi = G / (4 pi R lambda)
    <= ~5e-5. Two effects separate the runs (the DEM trajectories are identical: positions
    agree exactly):

    * Bi: contacts see the surface temperature, which sits Q R/(5 lambda 4 pi R^2) off
      the mean, i.e. an effective conductance lower by a relative Bi/5; over a run moving
      up to ~105 K that is ~1e-3 K. Observed at N = 1: 7e-4 K, and 100x less at
      lambda = 1e7 (checked by hand), so it is the Bi effect and not round-off.
    * the coupling lag: Temp is frozen for N DEM steps while LIGGGHTS' lumped update
      (explicit Euler per step) moves it every step, an O((N - 1) dt / (2 tau)) relative
      error with tau = m c_p / G >= ~0.035 s: ~1.3e-3 x 105 K = 0.14 K at N = 10. Observed
      0.140 K at N = 10 and 0.295 K at N = 20: linear in N - 1 (ratio 2.11 = 19/9).
    """
    lumped, out1, out10, out20 = (tmp_path / d for d in ("lumped", "n1", "n10", "n20"))
    s1, s10, s20 = servers(1e5, "s1"), servers(1e5, "s10"), servers(1e5, "s20")
    procs = run_all(
        cli(BED, lumped, "--lumped", "--couple-every", 10, "--steps", STEPS),
        cli(BED, out1, "--couple-every", 1, "--steps", STEPS, server=s1),
        cli(BED, out10, "--couple-every", 10, "--steps", STEPS, server=s10),
        cli(BED, out20, "--couple-every", 20, "--steps", STEPS, server=s20),
    )
    for proc in procs:
        check_ok(proc)
    ref = np.load(lumped / "results.npz")
    moved = np.abs(ref["Temp"] - ref["Temp0"]).max()
    assert 50.0 < moved < 150.0  # the reference run did move heat
    err = {}
    for n, out in ((1, out1), (10, out10), (20, out20)):
        r = np.load(out / "results.npz")
        np.testing.assert_array_equal(r["ids"], ref["ids"])
        np.testing.assert_array_equal(r["x"], ref["x"])  # same DEM trajectories
        # the lumped Temp is an energy-equivalent mean temperature: compare both
        err[n] = max(np.abs(r["T_mean"] - ref["Temp"]).max(), np.abs(r["Temp"] - ref["Temp"]).max())
    assert err[1] < 5e-3  # ~Bi/5 x 105 K = 1e-3 K
    assert err[10] < 0.5  # ~(N-1) dt/(2 tau) x 105 K = 0.14 K
    assert err[10] > 20 * err[1]  # the lag, not Bi, dominates at N = 10
    assert err[20] / err[10] == pytest.approx(19 / 9, rel=0.1)  # first order in N - 1


@needs_liggghts
def test_liggghts_dying_is_reported_with_its_error(tmp_path, servers):
    srv = servers(1.0)
    # (1) an unknown command: LIGGGHTS exits while reading the input
    bad = tmp_path / "bad.in"
    bad.write_text("atom_style granular\nbogus_command 1 2\n")
    # (2) mid-run: the floor goes, the bed falls out of the box, 'lost error' fires at a
    #     chunk end after the particles are on the server
    falls = tmp_path / "falls.in"
    falls.write_text(f"include {BED}\nunfix floor\nthermo_modify lost error\n")
    p1, p2 = run_all(
        cli(bad, tmp_path / "o1", "--couple-every", 10, server=srv),
        cli(falls, tmp_path / "o2", "--couple-every", 10, "--steps", STEPS, server=srv),
    )
    for proc, message in (
        (p1, "ERROR: Unknown command: bogus_command 1 2"),
        (p2, "ERROR: Lost atoms"),
    ):
        assert proc.returncode == 1, proc.stderr
        assert "LIGGGHTS (worker pid" in proc.stderr and "exited with code 1" in proc.stderr
        assert message in proc.stderr
    assert not (tmp_path / "o2" / "results.npz").exists()
    assert srv.alive()
    with Client(srv.address) as c:  # the falling bed died mid-run
        assert c.stats()["particles"] == 300
        t = c.get(np.arange(1, 301), ["time"])["time"]
    assert 0.0 < t.min() == t.max() < STEPS * 1e-5


@needs_liggghts
def test_inserted_and_lost_particles_follow_on_the_server(tmp_path, servers):
    """Bed falls out through the open bottom (lost silently) while new atoms pour in."""
    srv = servers(1.0)
    flow = tmp_path / "flow.in"
    flow.write_text(
        f"include {BED}\nunfix floor\nthermo_modify lost ignore norm no\n"
        "region top block 0. 0.008 0. 0.008 0.009 0.0115 units box\n"
        "fix ins2 all insert/rate/region seed 86028157 distributiontemplate pdd1 "
        "nparticles 200 particlerate 20000 insert_every 300 overlapcheck yes "
        "vel constant 0. 0. -0.5 region top\n"
    )
    (proc,) = run_all(cli(flow, tmp_path / "o", "--couple-every", 10, "--steps", STEPS, server=srv))
    check_ok(proc)
    r = np.load(tmp_path / "o" / "results.npz")
    added, removed = r["history_added"][1:].sum(), r["history_removed"].sum()
    assert added > 50 and removed > 50 and r["ids"].size == 300 + added - removed
    np.testing.assert_array_equal(
        np.cumsum(r["history_added"][1:] - r["history_removed"][1:]), r["history_n"][1:] - 300
    )
    new = ~np.isin(r["ids"], r["ids0"])
    assert new.any() and (r["T_mean"][new] >= 300.0 - 1e-9).all()
    # Temp0/t0 follow ids: the start state for the first atoms, the insertion for the rest
    assert (r["Temp0"][new] == 300.0).all() and (r["t0"][new] > 0.0).all()
    old = np.flatnonzero(~new)
    at = np.searchsorted(r["ids0"], r["ids"][old])  # ids0 ascending (created in order)
    np.testing.assert_array_equal(r["Temp0"][old], r["Temp_ids0"][at])
    assert (r["t0"][old] == 0.0).all()
    with Client(srv.address) as c:
        assert c.stats()["particles"] == r["ids"].size  # exactly LIGGGHTS' atoms
        got = c.get(r["ids"], ["time", "T_surface", "radius"])
    np.testing.assert_allclose(got["time"], STEPS * 1e-5, rtol=1e-12)
    np.testing.assert_array_equal(got["T_surface"], r["Temp"])
    np.testing.assert_array_equal(got["radius"], r["radius"])


HEAT_TRANSFER_2 = Path(
    "/usr/share/doc/liggghts/examples/LIGGGHTS/Tutorials_public/heatTransfer_2/in.heatGran"
)


@needs_liggghts
def test_heat_source_reaches_the_server_as_q_imposed(tmp_path, servers):
    """heatSource +0.5 W (hot layer) / -0.25 W (cold): the server's energy changes by
    exactly sum(heatSource) t, and the particles warm like LIGGGHTS' own update says."""
    src = tmp_path / "src.in"
    src.write_text(
        f"include {BED}\nregion cold block INF INF INF INF INF 0.0022 units box\n"
        "set region hot property/atom heatSource 0.5\n"
        "set region cold property/atom heatSource -0.25\n"
    )
    srv = servers(1e5)
    steps = 1000
    coupled, lumped = run_all(
        cli(src, tmp_path / "c", "--couple-every", 10, "--steps", steps, server=srv),
        cli(src, tmp_path / "l", "--lumped", "--couple-every", 10, "--steps", steps),
    )
    check_ok(coupled)
    check_ok(lumped)
    assert "heatSource passed on as Q_imposed" in coupled.stdout
    r, ref = np.load(tmp_path / "c" / "results.npz"), np.load(tmp_path / "l" / "results.npz")
    q = r["Q_imposed"]
    assert set(np.unique(q)) == {-0.25, 0.5}
    # contact flows cancel pairwise, the floor is adiabatic: only the sources change the
    # energy; observed relative error 2.3e-12 of the 0.3675 J gained (round-off of a 141 J bed)
    energy = r["history_energy"]
    gained = q.sum() * steps * 1e-5
    assert energy[-1] - energy[0] == pytest.approx(gained, rel=1e-8)
    # per layer, as LIGGGHTS' lumped update (Bi ~ 5e-5; the coupling lag): observed
    # +6.814 / -4.550 K coupled, +6.807 / -4.543 K in LIGGGHTS alone
    hot = q > 0
    for layer in (hot, ~hot):
        d, d_ref = (
            x["T_mean"][layer] - x["Temp0"][layer] for x in (r, {**ref, "T_mean": ref["Temp"]})
        )
        assert d.mean() == pytest.approx(d_ref.mean(), rel=0.02)
    # the bed's mean temperature rises by the sources' heat over its m c_p (1.17 K)
    mc = 2500.0 * 4.0 / 3.0 * np.pi * 0.0005**3 * 800.0 * r["ids"].size
    rise = r["T_mean"].mean() - r["Temp0"].mean()
    assert rise == pytest.approx(gained / mc, rel=1e-6) and rise > 0.1


@needs_liggghts
@pytest.mark.skipif(not HEAT_TRANSFER_2.is_file(), reason="liggghts-doc is not installed")
def test_tutorial_heat_transfer_2_heat_sources_are_coupled(tmp_path, servers):
    """LIGGGHTS' public tutorial heatTransfer_2 (890 steel-like spheres, rho 8000, c_p 10,
    heatSource +-1.5 W in two side regions), its last 'run 50000 upto' replaced by 4000
    coupled steps (0.1 s): LIGGGHTS alone moves the sources' particles by +6.89 / -6.91 K,
    the coupled run must too (it moved them 0.00 K when heatSource was dropped). Observed
    +6.867 / -6.885 K coupled (0.4 % less: the contacts see the warmer surface), and the
    server's energy changed by sum(heatSource) t = -0.6 J to a relative 2e-10."""
    text = HEAT_TRANSFER_2.read_text().splitlines()
    kept = [ln for ln in text if not ln.startswith("dump") and not ln.startswith("run\t\t50000")]
    assert len(kept) == len(text) - 2  # the tutorial still has the lines this replaces
    ht2 = tmp_path / "ht2.in"
    ht2.write_text("\n".join(kept) + "\n")
    srv = servers(5.0, density=8000.0, heat_capacity=10.0)
    coupled, lumped = run_all(
        cli(ht2, tmp_path / "c", "--couple-every", 10, "--steps", 4000, server=srv),
        cli(ht2, tmp_path / "l", "--lumped", "--couple-every", 10, "--steps", 4000),
    )
    check_ok(coupled)
    check_ok(lumped)
    r, ref = np.load(tmp_path / "c" / "results.npz"), np.load(tmp_path / "l" / "results.npz")
    np.testing.assert_array_equal(r["ids"], ref["ids"])
    for sign in (1.5, -1.5):
        m = r["Q_imposed"] == sign
        assert m.sum() > 100
        d = (r["T_mean"][m] - r["Temp0"][m]).mean()
        d_ref = (ref["Temp"][m] - ref["Temp0"][m]).mean()
        assert abs(d_ref) > 6.5 and d == pytest.approx(d_ref, rel=0.02)
    energy = r["history_energy"]
    assert energy[-1] - energy[0] == pytest.approx(r["Q_imposed"].sum() * 0.1, rel=1e-6)


@needs_liggghts
def test_material_mismatch_is_refused_unless_allowed(tmp_path, servers):
    """The server scene's heat capacity 300 against LIGGGHTS' 800 J/(kg K), density 2400
    against 2500 kg/m^3: refused naming both values, or run with a warning."""
    srv = servers(1.0, heat_capacity=300.0, density=2400.0)
    short = ["--var", "settle", 200, "--couple-every", 10, "--steps", 20]
    (refused,) = run_all(cli(BED, tmp_path / "a", *short, server=srv))
    assert refused.returncode == 2, refused.stderr
    err = refused.stderr
    assert "heat capacity: LIGGGHTS 800 J/(kg K)" in err and "server scene 300 J/(kg K)" in err
    assert "relative difference +1.67" in err and "fix ftca property/global thermalCapacity" in err
    assert "density: LIGGGHTS 2500 kg/m^3" in err and "server scene 2400 kg/m^3" in err
    assert "--allow-material-mismatch" in err
    with Client(srv.address) as c:
        assert c.stats()["particles"] == 0  # refused before anything was handed over
    (allowed,) = run_all(cli(BED, tmp_path / "b", *short, "--allow-material-mismatch", server=srv))
    check_ok(allowed)
    assert "warning: LIGGGHTS' material differs" in allowed.stderr


@needs_liggghts
def test_heat_the_coupling_cannot_pass_on_is_refused(tmp_path, servers):
    """CFDEM's convective heat (per-atom convectiveHeatFlux, added into heatFlux) would
    reach the server as contact heat: refused, naming it and the way to do it instead."""
    srv = servers(1.0)
    cfd = tmp_path / "cfd.in"
    cfd.write_text(
        f"include {BED}\nfix cvf all property/atom convectiveHeatFlux scalar yes no no 0.\n"
    )
    (proc,) = run_all(
        cli(cfd, tmp_path / "o", "--var", "settle", 200, "--couple-every", 10, server=srv)
    )
    assert proc.returncode == 2, proc.stderr
    assert "CFDEM's convective heat from the fluid" in proc.stderr
    assert "fix cvf (property/atom convectiveHeatFlux)" in proc.stderr
    assert "heatFluid and heatTransCoeff" in proc.stderr


@needs_liggghts
def test_a_server_holding_particles_is_refused_before_liggghts_runs(tmp_path, servers):
    srv = servers(1.0)
    with Client(srv.address) as c:
        c.add([1, 2], 0.0005, [300.0, 300.0])
    (proc,) = run_all(cli(BED, tmp_path / "o", "--couple-every", 10, server=srv))
    assert proc.returncode == 2, proc.stderr
    assert "already holds 2 particles" in proc.stderr and "DUPLICATE_ID" in proc.stderr
    assert not (tmp_path / "o" / "liggghts.screen").exists()  # LIGGGHTS never started


@needs_liggghts
def test_coupling_steps_write_one_short_thermo_block_each(tmp_path, servers):
    """Per coupling step the screen grows by one 'Step Atoms' block and the 'Loop time'
    line (~160 bytes; before: ~200 on the screen plus ~227 in the log), the log by 0."""
    srv1, srv2 = servers(1.0, "s1"), servers(1.0, "s2")
    short = ["--var", "settle", 200, "--couple-every", 10]
    runs = run_all(
        cli(BED, tmp_path / "a", *short, "--steps", 100, server=srv1),
        cli(BED, tmp_path / "b", *short, "--steps", 1100, server=srv2),
    )
    for proc in runs:
        check_ok(proc)

    def size(run, name):
        return (tmp_path / run / name).stat().st_size

    # the screen is written in 4 KB blocks: compare with +-4 KB over 100 couplings
    per_step = (size("b", "liggghts.screen") - size("a", "liggghts.screen")) / 100
    assert 120 < per_step < 200
    assert abs(size("b", "log.liggghts") - size("a", "log.liggghts")) < 100
    with Client(srv2.address) as c:  # a lost-atoms setting of the input still holds
        assert c.stats()["particles"] == 300


# -- no LIGGGHTS needed --------------------------------------------------------------
def test_options_are_checked_before_anything_starts(tmp_path):
    proc = subprocess.run(
        [*CLI, str(BED), "--couple-every", "10", "--steps", "15", "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2 and "multiple of --couple-every (10)" in proc.stderr
    proc = subprocess.run(
        [*CLI, str(tmp_path / "nope.in"), "--couple-every", "1"], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "not found" in proc.stderr
    assert not (tmp_path / "o").exists()


def test_unreachable_server_fails_before_liggghts_starts(tmp_path):
    proc = subprocess.run(
        [
            *CLI,
            str(BED),
            "--couple-every",
            "10",
            "--out",
            str(tmp_path),
            "--server",
            "tcp://127.0.0.1:1",
            "--timeout",
            "0.5",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and "no reply to 'hello'" in proc.stderr
    assert not (tmp_path / "liggghts.screen").exists()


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
    assert "--couple-every" in proc.stdout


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
