"""The stiff-stability stress matrix: reactive scenes from dimensionless knobs, the cells, a driver.

Shared by ``tests/test_stiff.py`` and ``bench/bench_stiff.py``; depends on numpy and parscale only.

**Scene family** (:func:`scene_mapping`). A porous sphere holding a solid fuel ``S``
(``c_S0`` = 10 kmol/m^3) and one gas species ``A``, one Arrhenius reaction, heat
(optional). Two modes:

* ``thiele=None``, *decomposition*: ``S -> A``, rate ``q = k(T) c_S``; the product gas ``A``
  diffuses out (``c_fluid = 0``).
* ``thiele`` given, *gas-solid*: ``A + S -> (products not tracked)``, ``q = k(T) c_A c_S``,
  with ``A`` supplied from the fluid (``c_fluid``, film coefficient from ``sherwood``).

Every physical time is proportional to ``t_heat``. The knobs, at the reference radius
``R_REF`` = 1 mm and the reference temperature ``T_HOT`` (the gas after the jump):

=========  ==================================================================================
t_heat     thermal time constant, ``rho c_p R^2 / (3 lambda) (1/Bi + 1/5)`` s (lumped heat-up
           for small Bi, conduction for large Bi).
biot       ``h R / lambda``.
speed      Damkoehler number ``k1(T_HOT) t_heat``, ``k1`` = the rate constant of the solid,
           ``k`` (decomposition) or ``k c_fluid`` (gas-solid), 1/s.
thiele     ``R sqrt(k(T_HOT) c_S0 / D_eff)`` (gas-solid mode). In decomposition mode the
           product's ``D_eff = R^2 / t_heat``.
T_act      activation temperature ``E / R_gas``, K.
dT_ad      adiabatic rise ``(-dH) c_S0 / (rho c_p)``, K: the heat of burning all of the
           solid. In gas-solid mode the gas comes from the fluid (1 mol per mol of solid), so
           in both modes the solid's ``c_S0`` bounds the heat released.
sherwood   ``k_mass R / D_eff`` of the gas.
=========  ==================================================================================

``heat=False`` gives an isothermal scene (no ``[material]``): temperatures change only
by ``T_reset``.

**Cells** (:data:`CELLS`). Each cell has a scene, 3 particles whose radii (0.8, 1, 1.25 mm) and
initial temperatures differ so that they ignite at different times, a coupling step, a
boundary schedule and an end time. Every schedule starts in cold gas (``T_COLD`` = 300 K) and
jumps ``T_fluid`` by +1000 K to ``T_HOT`` after a few steps. The quench cell also jumps back
by -1000 K after some particles have ignited. Isothermal cells jump the particle temperature by
1000 K with ``T_reset``. ``slow=True`` cells are marked ``slow`` in the tests.

**Ignition time** (:func:`ignition_times`): the first time ``T_centre`` exceeds
``cell.T_ignition`` (default ``T_HOT + dT_ad / 4``, a temperature that only self-heating can
reach), linearly interpolated between the coupling outputs ``(t_k, T_centre(t_k))``. The initial
state is the sample at ``t = 0``. The time is the particle's own ``time`` output. NaN if it never
crosses. Interpolation between coupling outputs is coarse when ``dt`` is large, so a run is
always compared with its reference at the *same* coupling ``dt`` and schedule. Both then sample
the same trajectory, and the difference measures the integration error only.

**Reference** (:func:`reference`): the same cell run with ``cvode`` at ``rtol = 1e-10``
(``atol`` scaled with it, see :func:`solver_table`). It is the *other* integrator for
``rosenbrock`` runs. For ``cvode`` runs it is the same integrator at tight tolerance (a
rosenbrock reference at 1e-10 would cost ~30x its run at 1e-4, RODAS4's steps growing as
rtol^-1/4). ``test_reference_agrees_with_the_other_integrator`` checks the reference independently:
``rosenbrock`` converges to it as its rtol goes from 1e-4 to 1e-6 (one particle of one cell).

**Tolerance on ignition time** (:func:`ignition_tolerance`): ``min(1 ms, 1 % of the reference
ignition time)``. This is the issue's 1 ms, tightened for cells that ignite within 0.1 s, where
1 ms would be a loose check.

**Run tolerance** (``Cell.rtol``): ``RTOL_RUN`` = 1e-4, except ``ignite_dt1e-1`` (1e-5).
Its ignitions at 7-10 s make 1 ms a relative 1e-4, which cvode at rtol 1e-4 misses by a few %
(1.03 ms measured), within what that tolerance promises.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
from parscale.server.integrators.cvode import FIRST_STEP_REACH
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

R_GAS = 8314.4621  # J/(kmol K), as parscale's kinetics
RHO, CP = 1000.0, 1000.0  # kg/m^3, J/(kg K)
RHO_CP = RHO * CP
R_REF = 1e-3  # m, radius at which the knobs hold
C_SOLID = 10.0  # kmol/m^3 of particle
POROSITY, TORTUOSITY = 0.4, 2.0
T_COLD = 300.0  # K, gas before the jump and initial particle temperature scale
JUMP = 1000.0  # K, the boundary jump
T_HOT = T_COLD + JUMP  # K, gas after the jump: the knobs' reference temperature
#: Solver tolerances of the runs under test, and of the reference.
RTOL_RUN = 1e-4
RTOL_REFERENCE = 1e-10
#: Integrators the suite drives, and the one that computes references.
METHODS = ("rosenbrock", "cvode")
REFERENCE_METHOD = "cvode"
#: Ignition-time tolerance: the issue's 1 ms, and at most this fraction of the ignition time.
IGNITION_TOL_ABS = 1e-3
IGNITION_TOL_REL = 1e-2
#: Cells without ignition: agreement with the reference over the whole run.
STATE_TOL_T = 3.0  # K, T_centre (0.3 % of the jump)
STATE_TOL_X = 2e-3  # conversion of the solid
#: Every output the driver requests at every coupling step (those the scene has).
OUTPUTS = (
    "T_surface",
    "T_centre",
    "T_mean",
    "Q_surface",
    "energy",
    "time",
    "radius",
    "T_profile",
    "N_surface",
    "Q_reaction",
    "conversion",
    "c_mean",
    "c_surface",
    "c_profile",
)
#: Radii (times R_REF) and initial temperatures of the three particles of a cell.
RADII = (0.8, 1.0, 1.25)
T_SPREAD = (300.0, 350.0, 400.0)


# ------------------------------------------------------------------------------------------
# scenes
# ------------------------------------------------------------------------------------------


def solver_table(rtol: float, integrator: str = "rosenbrock", max_steps: int = 10000) -> dict:
    """``[solver]`` table: ``atol`` = 10 K x rtol, ``atol_concentration`` = 1e-4 kmol/m^3 x rtol.

    At ``RTOL_RUN`` = 1e-4 that is 1e-3 K and 1e-8 kmol/m^3, at 1e-10 it is 1e-9 K and 1e-14.
    """
    return {
        "integrator": integrator,
        "rtol": rtol,
        "atol": 10.0 * rtol,
        "atol_concentration": 1e-4 * rtol,
        "max_steps": max_steps,
    }


def scene_mapping(
    *,
    biot: float = 1.0,
    thiele: float | None = None,
    T_act: float = 15000.0,
    dT_ad: float = 1000.0,
    speed: float = 1.0,
    t_heat: float = 0.1,
    sherwood: float = 10.0,
    c_fluid: float = 1.0,
    nodes: int = 10,
    heat: bool = True,
    rtol: float = RTOL_RUN,
    integrator: str = "rosenbrock",
    max_steps: int = 10000,
) -> dict:
    """Scene mapping (as from TOML) for the knobs of the module docstring."""
    R = R_REF
    k1 = speed / t_heat  # 1/s, solid's rate constant at T_HOT
    if thiele is None:
        k_ref, d_eff, c_gas = k1, R * R / t_heat, 0.0
        stoichiometry, orders = {"S": -1.0, "A": 1.0}, {"S": 1.0}
    else:
        k_ref = k1 / c_fluid
        d_eff = R * R * k_ref * C_SOLID / (thiele * thiele)
        c_gas = c_fluid
        stoichiometry, orders = {"S": -1.0, "A": -1.0}, {"S": 1.0, "A": 1.0}
    mapping = {
        "grid": {"nodes": nodes},
        "pores": {"porosity": POROSITY, "tortuosity": TORTUOSITY},
        "species": {
            "A": {
                "phase": "gas",
                "diffusivity": d_eff * TORTUOSITY / POROSITY,
                "initial": c_gas,
                "c_fluid": c_gas,
                "k_mass": sherwood * d_eff / R,
            },
            "S": {"phase": "solid", "initial": C_SOLID},
        },
        "reactions": [
            {
                "stoichiometry": stoichiometry,
                "orders": orders,
                "A": k_ref * math.exp(T_act / T_HOT),
                "E": T_act * R_GAS,
                "enthalpy": -dT_ad * RHO_CP / C_SOLID,
            }
        ],
        "solver": solver_table(rtol, integrator, max_steps),
    }
    if heat:
        lam = RHO_CP * R * R * (1.0 / biot + 0.2) / (3.0 * t_heat)
        mapping["material"] = {"density": RHO, "heat_capacity": CP, "conductivity": lam}
        mapping["boundary"] = {"T_fluid": T_COLD, "h_fluid": biot * lam / R}
    return mapping


def numbers(mapping: dict, radius: float = R_REF, T: float = T_HOT) -> dict[str, float]:
    """Biot, Thiele and Damkoehler (per t_heat) of a scene mapping, recomputed from its values."""
    sp = mapping["species"]
    rxn = mapping["reactions"][0]
    d_eff = POROSITY * sp["A"]["diffusivity"] / TORTUOSITY
    k = rxn["A"] * math.exp(-rxn["E"] / (R_GAS * T))
    out = {"D_eff": d_eff, "k": k}
    if "A" in rxn["orders"]:
        out["thiele"] = radius * math.sqrt(k * sp["S"]["initial"] / d_eff)
    if "material" in mapping:
        out["biot"] = mapping["boundary"]["h_fluid"] * radius / mapping["material"]["conductivity"]
        out["dT_ad"] = -rxn["enthalpy"] * sp["S"]["initial"] / RHO_CP
    return out


# ------------------------------------------------------------------------------------------
# cells
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One cell of the matrix.

    ``schedule`` maps a coupling-step index to the boundary fields sent with that
    ``advance`` (held afterwards). ``ignites`` is what the reference must show per particle
    (a guard that the cell still tests what it says).
    """

    name: str
    scene: dict
    dt: float
    steps: int
    schedule: dict[int, dict]
    ignites: tuple[bool, ...]
    note: str
    radius: tuple[float, ...] = tuple(r * R_REF for r in RADII)
    T0: tuple[float, ...] = T_SPREAD
    T_ignition: float | None = T_HOT + 250.0
    slow: bool = False
    rtol: float = RTOL_RUN
    knobs: dict = field(default_factory=dict)

    @property
    def t_end(self) -> float:
        """End time, s."""
        return self.dt * self.steps

    @property
    def heat(self) -> bool:
        """Whether the scene has a heat equation."""
        return "material" in self.scene

    @property
    def n(self) -> int:
        """Particles in the cell."""
        return len(self.radius)


def _jump(at: int, down: int | None = None) -> dict[int, dict]:
    """T_fluid cold from step 0, +1000 K at step ``at``, -1000 K at step ``down``."""
    schedule = {0: {"T_fluid": T_COLD}, at: {"T_fluid": T_HOT}}
    if down is not None:
        schedule[down] = {"T_fluid": T_COLD}
    return schedule


def _cell(
    name,
    *,
    dt,
    steps,
    note,
    ignites=(True, True, True),
    jump=5,
    down=None,
    T0=T_SPREAD,
    slow=False,
    rtol=RTOL_RUN,
    **knobs,
) -> Cell:
    """A heated cell: the knobs go to :func:`scene_mapping`, the rest to :class:`Cell`."""
    return Cell(
        name,
        scene_mapping(rtol=rtol, **knobs),
        dt,
        steps,
        _jump(jump, down),
        tuple(ignites),
        note,
        T0=tuple(T0),
        T_ignition=T_HOT + 0.25 * knobs.get("dT_ad", 1000.0),
        slow=slow,
        rtol=rtol,
        knobs=knobs,
    )


CELLS: tuple[Cell, ...] = (
    # -- default subset: one of each axis (quench: ignition, +1000 K and -1000 K) --------------
    _cell(
        "ignite_dt1e-5",
        dt=1e-5,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        speed=1e3,
        T0=(850.0, 900.0, 950.0),
        note="coupling step 1e-5 s: preheated particles (850-950 K), Da 1e3, ignite in 0.2-1 ms",
    ),
    _cell(
        "ignite_dt1e-1_one_step",
        dt=1e-1,
        steps=12,
        t_heat=0.25,
        biot=1.0,
        speed=1.0,
        jump=1,
        note="dt = 0.1 s, t_heat 0.25 s: ignition and burn-out take less than a coupling step",
    ),
    _cell(
        "thiele_1e3",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        thiele=1e3,
        speed=1.0,
        sherwood=1e3,
        ignites=(False, False, False),
        note="gas-solid, Thiele 1e3: reaction only near the surface, gas depleted inside",
    ),
    _cell(
        "quench",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        speed=1.0,
        down=100,
        ignites=(True, True, False),
        note="+1000 K at step 5, -1000 K at step 100: after the first ignition, while the "
        "second runs away; the third does not ignite",
    ),
    # -- slow: the rest of the matrix ----------------------------------------------------------
    _cell(
        "ignite_dt1e-3",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        speed=1.0,
        slow=True,
        note="Bi 1, Da 1, t_heat 50 ms: heat-up by the +1000 K gas, then ignition (the "
        "quench cell without the quench)",
    ),
    _cell(
        "ignite_dt1e-1",
        dt=1e-1,
        steps=120,
        t_heat=4.0,
        biot=1.0,
        speed=1.0,
        slow=True,
        rtol=1e-5,
        note="dt = 0.1 s resolving ignitions at 7-10 s: 1 ms is 1e-4 relative, so "
        "this cell asks rtol 1e-5 (at 1e-4 cvode misses by a few %)",
    ),
    _cell(
        "ignite_dt1e-2",
        dt=1e-2,
        steps=80,
        t_heat=0.2,
        biot=1.0,
        speed=1.0,
        slow=True,
        note="dt = 0.01 s, t_heat 0.2 s",
    ),
    _cell(
        "biot_1e-3",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1e-3,
        speed=1.0,
        slow=True,
        note="Bi 1e-3: lumped, uniform particle",
    ),
    _cell(
        "biot_1e3",
        dt=1e-3,
        steps=200,
        t_heat=0.05,
        biot=1e3,
        speed=1.0,
        slow=True,
        note="Bi 1e3: surface at T_fluid at once; the surface layer ignites first and the "
        "front runs inwards",
    ),
    _cell(
        "thiele_1e-3",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        thiele=1e-3,
        speed=1.0,
        slow=True,
        note="gas-solid, Thiele 1e-3: D_eff huge, gas diffusion extremely stiff",
    ),
    _cell(
        "thiele_1",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        thiele=1.0,
        speed=1.0,
        sherwood=1e3,
        slow=True,
        note="gas-solid, Thiele 1: ignition with gas depletion",
    ),
    _cell(
        "fast_reaction",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        speed=1e3,
        slow=True,
        note="Da 1e3: ignites during the heat-up, well below T_fluid",
    ),
    _cell(
        "slow_reaction",
        dt=1e-3,
        steps=150,
        t_heat=0.05,
        biot=1.0,
        speed=1e-3,
        slow=True,
        ignites=(False, False, False),
        note="Da 1e-3: no ignition, a little conversion; compared as states",
    ),
)


def _isothermal(name, *, dt, steps, thiele, note, slow=False, **knobs) -> Cell:
    """An isothermal gas-solid cell: T_reset jumps the particles from 300 K to 1300 K."""
    mapping = scene_mapping(thiele=thiele, heat=False, **knobs)
    schedule = {5: {"T_reset": T_HOT}}
    return Cell(
        name,
        mapping,
        dt,
        steps,
        schedule,
        (False, False, False),
        note,
        T0=(T_COLD,) * 3,
        T_ignition=None,
        slow=slow,
        knobs={"thiele": thiele, "heat": False, **knobs},
    )


CELLS = CELLS + (
    _isothermal(
        "isothermal_thiele_1e3",
        dt=1e-3,
        steps=100,
        t_heat=0.05,
        thiele=1e3,
        speed=1e3,
        sherwood=1e3,
        note="isothermal, T_reset +1000 K: rate x 3e16 at once, Thiele 1e3, very fast reaction",
    ),
    _isothermal(
        "isothermal_thiele_1e-3",
        dt=1e-2,
        steps=100,
        t_heat=0.3,
        thiele=1e-3,
        speed=1e-2,
        slow=True,
        note="isothermal, T_reset +1000 K, Thiele 1e-3, very slow reaction",
    ),
)

CELL_NAMES = tuple(c.name for c in CELLS)


def cell(name: str) -> Cell:
    """The cell called ``name``."""
    for c in CELLS:
        if c.name == name:
            return c
    raise KeyError(f"no cell {name!r}; cells: {', '.join(CELL_NAMES)}")


# ------------------------------------------------------------------------------------------
# driver
# ------------------------------------------------------------------------------------------


@dataclass
class Run:
    """What one run of a cell did.

    ``time``, ``T_centre`` and ``conversion`` (of the solid) are over (coupling step + 1,
    particle); row 0 is the initial state. ``ok[k, p]`` is ``res.ok`` of step k, ``finite[k, p]``
    False where any output of that particle was not finite at that step. ``min_T`` and ``min_c``
    are minima over every ``T_profile`` and ``c_profile`` that left the server. ``min_c_state`` is
    the minimum of the concentrations the server holds (outputs are clipped at 0; the state may
    dip to ``-c_floor``). ``error`` holds the text of an exception; the run stops there.
    ``wall``/``cpu`` are the time spent in ``advance`` calls, s.
    """

    cell: Cell
    method: str
    rtol: float
    time: np.ndarray
    T_centre: np.ndarray
    conversion: np.ndarray
    ok: np.ndarray
    finite: np.ndarray
    min_T: np.ndarray
    min_c: np.ndarray
    min_c_state: np.ndarray
    failed: list[tuple[int, list[int], list[str]]] = field(default_factory=list)
    counters: dict[str, int] = field(default_factory=dict)
    wall: float = 0.0
    cpu: float = 0.0
    error: str | None = None

    @property
    def particle_steps(self) -> int:
        """Coupling particle-steps requested (particles x coupling steps)."""
        return self.cell.n * self.cell.steps

    def ignition(self) -> np.ndarray:
        """Ignition time per particle (s, NaN: none); see :func:`ignition_times`."""
        if self.cell.T_ignition is None:
            return np.full(self.cell.n, np.nan)
        return ignition_times(self.time, self.T_centre, self.cell.T_ignition)


def make_system(
    c: Cell, method: str, rtol: float | None = None, max_steps: int | None = None
) -> ParticleSystem:
    """A system for cell ``c`` with its particles added (ids 0..n-1).

    ``rtol`` defaults to the cell's; ``max_steps`` to the scene's (10000), or 100000 for a
    run tighter than 1e-6.
    """
    rtol = c.rtol if rtol is None else rtol
    if max_steps is None:
        max_steps = c.scene["solver"]["max_steps"] if rtol >= 1e-6 else 100000
    mapping = dict(c.scene)
    mapping["solver"] = solver_table(rtol, method, max_steps)
    system = ParticleSystem(Scene.from_dict(mapping), method)
    system.add(np.arange(c.n), np.asarray(c.radius), np.asarray(c.T0))
    return system


def simulate(c: Cell, method: str, rtol: float | None = None) -> Run:
    """Run cell ``c`` with ``method`` (at the cell's rtol unless given); never raises for a
    numerical failure: exceptions are recorded in ``Run.error``."""
    rtol = c.rtol if rtol is None else rtol
    system = make_system(c, method, rtol)
    ids = np.arange(c.n)
    outputs = tuple(o for o in OUTPUTS if o in system.output_names)
    steps = c.steps
    t = np.full((steps + 1, c.n), np.nan)
    Tc = np.full((steps + 1, c.n), np.nan)
    X = np.full((steps + 1, c.n), np.nan)
    start = system.outputs(ids, ("time", "T_centre", "conversion"))
    t[0], Tc[0], X[0] = start["time"], start["T_centre"], start["conversion"][:, 0]
    inf = np.full(c.n, np.inf)
    run = Run(
        c,
        method,
        rtol,
        t,
        Tc,
        X,
        np.ones((steps, c.n), bool),
        np.ones((steps, c.n), bool),
        inf.copy(),
        inf.copy(),
        inf.copy(),
    )
    concentrations = system.store.extra("C")  # the held state, (n, M, K)
    for k in range(steps):
        begin, begin_cpu = time.perf_counter(), time.process_time()
        try:
            res = system.advance(ids, c.dt, c.schedule.get(k, {}), outputs=outputs)
        except Exception as exc:  # noqa: BLE001 - a crash is a finding, recorded per run
            run.error = f"step {k}: {type(exc).__name__}: {exc}"
            break
        finally:
            run.wall += time.perf_counter() - begin
            run.cpu += time.process_time() - begin_cpu
        out = res.outputs
        run.ok[k] = res.ok
        if not res.ok.all():
            run.failed.append((k, res.failed_ids.tolist(), list(res.report.messages)))
        for name in outputs:
            a = np.asarray(out[name], dtype=float).reshape(c.n, -1)
            run.finite[k] &= np.isfinite(a).all(axis=1)
        with np.errstate(invalid="ignore"):
            run.min_T[:] = np.fmin(run.min_T, np.asarray(out["T_profile"]).min(axis=1))
            run.min_c[:] = np.fmin(run.min_c, np.asarray(out["c_profile"]).min(axis=(1, 2)))
            run.min_c_state[:] = np.fmin(run.min_c_state, concentrations.min(axis=(1, 2)))
        t[k + 1], Tc[k + 1], X[k + 1] = out["time"], out["T_centre"], out["conversion"][:, 0]
        for key, value in res.report.counters.items():
            run.counters[key] = run.counters.get(key, 0) + int(value)
    return run


@functools.cache
def reference(name: str) -> Run:
    """The reference run of cell ``name`` (``REFERENCE_METHOD`` at ``RTOL_REFERENCE``), cached."""
    return simulate(cell(name), REFERENCE_METHOD, RTOL_REFERENCE)


def ignition_times(t: np.ndarray, T_centre: np.ndarray, threshold: float) -> np.ndarray:
    """First time each column of ``T_centre`` exceeds ``threshold``, linearly interpolated.

    ``t`` and ``T_centre`` are (samples, particles), the samples in time order (the
    particle's own times). NaN where a column never exceeds the threshold, and its first
    time where it starts above it.
    """
    out = np.full(T_centre.shape[1], np.nan)
    for p in range(T_centre.shape[1]):
        above = np.flatnonzero(T_centre[:, p] > threshold)
        if not above.size:
            continue
        i = above[0]
        if i == 0:
            out[p] = t[0, p]
            continue
        T_a, T_b = T_centre[i - 1, p], T_centre[i, p]
        out[p] = t[i - 1, p] + (threshold - T_a) / (T_b - T_a) * (t[i, p] - t[i - 1, p])
    return out


def ignition_tolerance(t_ref) -> np.ndarray:
    """Allowed |t_ign - t_ign_ref| per particle: min(1 ms, 1 % of t_ign_ref), s."""
    return np.minimum(IGNITION_TOL_ABS, IGNITION_TOL_REL * np.asarray(t_ref, dtype=float))


def compare(run: Run, ref: Run) -> dict[str, np.ndarray]:
    """Differences of ``run`` from ``ref`` (same cell), per particle.

    ``t_ign``, ``t_ign_ref`` (s, NaN: no ignition); ``d_ign`` = |t_ign - t_ign_ref| (NaN where
    neither ignites, inf where only one does); ``tol_ign`` (s); ``dT`` = max |T_centre - ref|
    over the run (K) and ``dX`` = max |conversion - ref|; these two are checked only for
    particles that do not ignite (around an ignition a shift in time is a large difference
    in state).
    """
    a, b = run.ignition(), ref.ignition()
    d = np.abs(a - b)
    d[np.isnan(a) != np.isnan(b)] = np.inf
    rows = min(len(run.time), len(ref.time))
    with np.errstate(invalid="ignore"):
        dT = np.nanmax(np.abs(run.T_centre[:rows] - ref.T_centre[:rows]), axis=0)
        dX = np.nanmax(np.abs(run.conversion[:rows] - ref.conversion[:rows]), axis=0)
    return {
        "t_ign": a,
        "t_ign_ref": b,
        "d_ign": d,
        "tol_ign": ignition_tolerance(b),
        "dT": dT,
        "dX": dX,
    }


# ------------------------------------------------------------------------------------------
# one igniting particle in a quiet batch
# ------------------------------------------------------------------------------------------

#: The batch of the step-control measurement: the scene of ``ignite_dt1e-3``, one coupling
#: step of BATCH_DT. Particle 0 starts at 1250 K in 1300 K gas and ignites and burns out
#: during the step. The others sit at 300-320 K in 300 K gas and cool slowly.
BATCH_DT = 0.02
BATCH_SCENE = dict(biot=1.0, speed=1.0, t_heat=0.05)


def quiet_batch(
    n: int,
    method: str,
    *,
    igniting: bool = True,
    quiet: bool = True,
    rtol: float = RTOL_RUN,
    max_steps: int = 10000,
) -> tuple[ParticleSystem, np.ndarray]:
    """A system holding the one-igniting batch of ``n`` particles (ids 0..n-1, id 0 ignites).

    ``igniting=False`` leaves particle 0 out, ``quiet=False`` the others, so that each part can
    be run alone with exactly the same particles.
    """
    mapping = scene_mapping(**BATCH_SCENE, rtol=rtol, integrator=method, max_steps=max_steps)
    system = ParticleSystem(Scene.from_dict(mapping), method)
    ids = np.arange(n)
    T0 = np.linspace(300.0, 320.0, n)
    T_fluid = np.full(n, T_COLD)
    T0[0], T_fluid[0] = T_HOT - 50.0, T_HOT
    keep = np.ones(n, bool)
    keep[0] = igniting
    keep[1:] = quiet
    ids = ids[keep]
    system.add(ids, R_REF, T0[keep])
    system.set_boundary(ids, T_fluid=T_fluid[keep])
    return system, ids


def cvode_batch_steps(system: ParticleSystem, ids: np.ndarray, dt: float) -> tuple[int, np.ndarray]:
    """Internal steps the server's CVODE takes for one coupling step ``dt`` of ``ids``.

    scikit-sundae reports rhs and Jacobian counts but not steps, so this drives the
    server's own CVODE instance for that batch size (same tolerances, band solver,
    right-hand side and fresh start as ``advance``) in one-step mode from the held state,
    counts the steps, and returns them with the final state ``(k, M V)``. The held state
    is not changed; an ``advance`` afterwards takes the same steps (the caller can check
    the states agree).
    Uses server internals (``integrator._context``, the store), so it is a measurement
    helper, not an API.
    """
    integrator, model, store = system.integrator, system.model, system.store
    rows = store.rows(np.asarray(ids))
    n, width = rows.size, model.width
    Y = model.pack(store.T[rows], store.extra("C")[rows]).reshape(n, -1)
    bc = {name: store.boundary(name)[rows] for name in store.boundary_names}
    context = integrator._context(n, width + model.n_quad)
    context.batch = model.cvode_prepare(Y, store.radius[rows], bc)
    y0 = np.zeros((n, width + model.n_quad))
    y0[:, :width] = Y
    context.solver.init_step(0.0, y0.ravel())
    steps, t = 0, 0.0
    try:
        # a fresh start steps past dt and interpolates back (as CvodeIntegrator does): its
        # first internal step aims FIRST_STEP_REACH coupling steps ahead
        far = dt + FIRST_STEP_REACH * dt
        while t < dt:
            res = context.solver.step(far if steps == 0 else dt, method="onestep")
            if not res.success:
                raise RuntimeError(f"CVODE failed after {steps} steps: {res.message}")
            steps, t = steps + 1, float(res.t)
        res = context.solver.step(dt)  # interpolated back to dt, no further step
    finally:
        context.batch = None
    return steps, np.asarray(res.y).reshape(n, -1)[:, :width]


def held_state(system: ParticleSystem, ids: np.ndarray) -> np.ndarray:
    """The held state ``(k, M V)`` of ``ids`` (node-interleaved, as the integrators see it)."""
    store = system.store
    rows = store.rows(np.asarray(ids))
    return system.model.pack(store.T[rows], store.extra("C")[rows]).reshape(rows.size, -1)


# ------------------------------------------------------------------------------------------
# the target: many particles igniting at different times
# ------------------------------------------------------------------------------------------

#: The target scene: the family's decomposition scene (``S -> A``, exothermic, first order)
#: at Bi 1, Da 1, t_heat 50 ms, M = 20 nodes, coupling step 1 ms for TARGET_STEPS steps.
TARGET_SCENE = dict(biot=1.0, speed=1.0, t_heat=0.05, nodes=20)
TARGET_DT = 1e-3
TARGET_STEPS = 160
#: The spread: particle of rank ``k`` in [0, 1] starts at ``T0 = 300 + 600 k`` K in gas at
#: ``T_fluid = 1200 + 100 k`` K; the ranks are shuffled over the ids (fixed seed). Ignition
#: (T_centre > 1550 K) from ~59 ms (k = 1) to ~135 ms (k = 0), i.e. over steps 59-135.
TARGET_T0 = (300.0, 900.0)
TARGET_T_FLUID = (1200.0, 1300.0)
TARGET_OUTPUTS = ("time", "T_centre", "Q_surface")


def target_data(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Initial temperatures and fluid temperatures (K, (n,) each) of the target's ``n`` ids."""
    rank = np.random.default_rng(20).permutation(n) / max(n - 1, 1)
    T0 = TARGET_T0[0] + (TARGET_T0[1] - TARGET_T0[0]) * rank
    T_fluid = TARGET_T_FLUID[0] + (TARGET_T_FLUID[1] - TARGET_T_FLUID[0]) * rank
    return T0, T_fluid


@dataclass
class TargetRun:
    """One run of the target scene: ignition times (s, NaN: none) per particle, failed
    particle-steps, and the time spent in ``advance`` calls (s)."""

    method: str
    rtol: float
    ids: np.ndarray
    t_ign: np.ndarray
    failed: int
    wall: float
    cpu: float
    counters: dict[str, int]
    messages: list[str]

    @property
    def particle_steps(self) -> int:
        """Coupling particle-steps requested."""
        return self.ids.size * TARGET_STEPS


def simulate_target(
    n: int,
    method: str,
    rtol: float = RTOL_RUN,
    subset: np.ndarray | None = None,
    steps: int = TARGET_STEPS,
    integrator: type | None = None,
) -> TargetRun:
    """Run ``subset`` (default all) of the target's ``n`` particles with ``method``.

    Every step sends each particle's ``T_fluid`` with ``advance``, as a DEM coupling would.
    Particles do not interact, so a subset follows the same trajectories as in the full batch.
    ``integrator``, if given, is the class that replaces ``method``'s (a baseline).
    """
    T0, T_fluid = target_data(n)
    ids = np.arange(n) if subset is None else np.asarray(subset)
    max_steps = 10000 if rtol >= 1e-6 else 100000
    mapping = scene_mapping(**TARGET_SCENE, rtol=rtol, integrator=method, max_steps=max_steps)
    system = ParticleSystem(Scene.from_dict(mapping), method)
    if integrator is not None:
        system.integrator = integrator(system.model, system.scene.solver)
    system.add(ids, R_REF, T0[ids])
    boundary = {"T_fluid": T_fluid[ids]}
    t = np.empty((steps + 1, ids.size))
    Tc = np.empty((steps + 1, ids.size))
    start = system.outputs(ids, ("time", "T_centre"))
    t[0], Tc[0] = start["time"], start["T_centre"]
    wall = cpu = 0.0
    failed, counters, messages = 0, {}, []
    for k in range(steps):
        begin, begin_cpu = time.perf_counter(), time.process_time()
        res = system.advance(ids, TARGET_DT, boundary, outputs=TARGET_OUTPUTS)
        wall += time.perf_counter() - begin
        cpu += time.process_time() - begin_cpu
        failed += int((~res.ok).sum())
        messages += res.report.messages[: max(0, 5 - len(messages))]
        t[k + 1], Tc[k + 1] = res.outputs["time"], res.outputs["T_centre"]
        for key, value in res.report.counters.items():
            counters[key] = counters.get(key, 0) + int(value)
    threshold = T_HOT + 0.25 * 1000.0
    return TargetRun(
        method, rtol, ids, ignition_times(t, Tc, threshold), failed, wall, cpu, counters, messages
    )


def target_subset(n: int, k: int = 32) -> np.ndarray:
    """``k`` ids of the target's ``n`` spread evenly over the ignition order (ranks)."""
    order = np.argsort(target_data(n)[0])
    return np.sort(order[np.linspace(0, n - 1, min(k, n)).round().astype(int)])
