"""What a compiled kernel would buy the exact heat step: the evidence behind #6's 20 ns target.

    python -m bench.probe_compiled [--quick] [--particles N] [--out DIR]
                                   (default DIR: bench/out/probe_compiled)

parscale's exact step is a chunked (M + 2) x (M + 2) numpy product per particle
(``ExactIntegrator``); at M = 20 that is 968 flops, whose cost at this core's BLAS rate is
already above the issue's 20 ns per particle-step. The same step in the propagator's
eigenbasis is diagonal: ``z' = mu z + g u_s + k q`` and four output rows, about 240 flops,
but numpy can only do it in separate passes over the state. A compiled loop does it in one.
This probe measured what adding numba would buy before it became a dependency (issue #21;
parscale's compiled path is measured by ``bench/bench_compiled.py``); it runs its numba
rows only where ``import numba`` works.

In one run, at N particles (default 1e5), M = 20, the paper's cooled sphere (R = 5 mm,
rho c = 3e5 J/(m^3 K), lambda = 1 W/(m K), h = 100 W/(m^2 K), Bi = 0.5) and dt = 1 ms, the
propagator built by ``ExactIntegrator.build``, inputs new every step, cost per particle-step
of: the numpy product (the baseline, what parscale runs), the modal step in numpy passes,
the modal step fused in numba (particle-major state, all outputs in the same pass), and a
copy of the state (the memory traffic floor). Min / median / max over repeats, each a
ratio to the baseline's median of the same run. Before timing, the modal steps are
checked against the product over 200 steps (the largest relative difference of the node
temperatures, and of the four outputs relative to their largest size); a probe whose modal
step disagrees beyond 1e-10 fails. Writes DIR/report.md and DIR/results.json.

The kernels here measure the step alone: parscale's ``advance`` adds the boundary input,
the validity checks and the outputs' assembly (about 25 ns at N = 1e5 in ``bench_heat``),
which a compiled path would fuse into the same pass.

A second section does the same for the reactive step's block Thomas solve (N / 10
particles, M = 20, V = 3): parscale's ``BlockThomas.solve`` against the sweeps fused in
numba, on the same factorisation, checked to agree before timing.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from parscale.server.integrators.exact import CHUNK, ExactIntegrator
from parscale.server.scene import Scene
from parscale.server.system import ParticleSystem

from bench._common import Clock, format_time, limit_threads, machine_info, markdown_table

HERE = Path(__file__).resolve().parent

try:
    import numba
except ImportError:  # the numpy rows still run
    numba = None

#: The paper's cooled sphere (Table 1), as bench_heat builds it.
RADIUS, H, DT, NODES = 5e-3, 100.0, 1e-3, 20
SCENE = {
    "grid": {"nodes": NODES, "scheme": "fv"},
    "material": {"density": 1000.0, "heat_capacity": 300.0, "conductivity": 1.0},
    "boundary": {"kind": "flux", "T_fluid": 300.0, "h_fluid": H},
    "solver": {"integrator": "exact"},
}
#: The modal steps must agree with the product to this (relative, nodes and outputs).
AGREEMENT = 1e-10
#: The issue's target for the exact heat step at N = 1e5, s per particle-step.
TARGET = 20e-9


def propagator() -> tuple[np.ndarray, object]:
    """The node-major step matrix (M + 2, M + 2) of the scene's class (R, h, dt), the model."""
    system = ParticleSystem(Scene.from_dict(SCENE), "exact")
    integrator = system.integrator
    if not isinstance(integrator, ExactIntegrator):  # pragma: no cover - scene above
        raise TypeError("expected the exact integrator")
    P = integrator.build(np.array([RADIUS]), np.array([H]), DT)[0].T
    return np.ascontiguousarray(P), system.model


class Modal:
    """The step in the eigenbasis of its state block, from the node-major matrix ``P``.

    The basis is the one ``ExactIntegrator.build`` diagonalises in: ``T = V z`` with
    ``V = C^{-1/2} Q``, ``Q`` the orthonormal eigenvectors of ``C^{-1/2} K C^{-1/2}``
    (``model``: capacities C, conduction matrix K). A step is ``z' = mu z + G u`` with
    ``u = [u_s, q_source]``; the output rows (new T_surface, new T_centre, Q_mean over the
    step, new T_mean) are ``Wz z + Wu u`` on the start state.
    """

    def __init__(self, P: np.ndarray, model) -> None:
        m = P.shape[0] - 2
        radius = np.array([RADIUS])
        A, _ = model.linear_system(radius, np.array([H]))
        C = model.capacity(radius)[0]
        s = 1.0 / np.sqrt(C)
        lam, Q = np.linalg.eigh(s[:, None] * (-A[0] * C[:, None]) * s[None, :])
        self.mu = np.exp(-np.clip(lam, 0.0, None) * DT)
        self.V = s[:, None] * Q
        self.Vinv = Q.T / s[None, :]
        self.G = self.Vinv @ P[:m, m:]  # (M, 2)
        rows = P[[m - 1, 0, m, m + 1]]  # (4, M + 2)
        self.Wz = rows[:, :m] @ self.V  # (4, M)
        self.Wu = rows[:, m:]  # (4, 2)


def dense_step(P: np.ndarray, x: np.ndarray, y: np.ndarray) -> None:
    """parscale's exact step: ``y = P x`` in chunks, x and y node-major (M + 2, n)."""
    n = x.shape[1]
    for a in range(0, n, CHUNK):
        np.matmul(P, x[:, a : a + CHUNK], out=y[:, a : a + CHUNK])


def numpy_modal_step(
    mod: Modal, z: np.ndarray, u: np.ndarray, out: np.ndarray, work: np.ndarray
) -> None:
    """The modal step in numpy passes, node-major z (M, n), in chunks; outputs (4, n)."""
    n = z.shape[1]
    for a in range(0, n, CHUNK):
        s = slice(a, min(a + CHUNK, n))
        zc, uc, w = z[:, s], u[:, s], work[:, : s.stop - s.start]
        np.matmul(mod.Wz, zc, out=out[:, s])
        out[:, s] += mod.Wu @ uc
        zc *= mod.mu[:, None]
        np.matmul(mod.G, uc, out=w)
        zc += w


def fused_kernel():
    """The numba kernel (particle-major z (n, M); u (n, 2); outputs (n, 4)), or None."""
    if numba is None:
        return None

    @numba.njit(fastmath=True, cache=False)
    def fused(z, u, mu, gu, gq, w0, w1, w2, w3, wu, out):  # pragma: no cover - compiled
        n, m = z.shape
        for j in range(n):
            us, qs = u[j, 0], u[j, 1]
            a0 = wu[0, 0] * us + wu[0, 1] * qs
            a1 = wu[1, 0] * us + wu[1, 1] * qs
            a2 = wu[2, 0] * us + wu[2, 1] * qs
            a3 = wu[3, 0] * us + wu[3, 1] * qs
            for k in range(m):
                zk = z[j, k]
                a0 += w0[k] * zk
                a1 += w1[k] * zk
                a2 += w2[k] * zk
                a3 += w3[k] * zk
                z[j, k] = mu[k] * zk + gu[k] * us + gq[k] * qs
            out[j, 0] = a0
            out[j, 1] = a1
            out[j, 2] = a2
            out[j, 3] = a3

    def step(z, u, mu, G, Wz, Wu, out):
        """Contiguous coefficient vectors for the compiled loop (it vectorises over k)."""
        c = np.ascontiguousarray
        fused(z, u, mu, c(G[:, 0]), c(G[:, 1]), c(Wz[0]), c(Wz[1]), c(Wz[2]), c(Wz[3]), Wu, out)

    return step


def dense_kernel():
    """The dense step compiled (particle-major x, y (n, M + 2)), or None: the gain of
    compiling alone, without the modal basis."""
    if numba is None:
        return None

    @numba.njit(fastmath=True, cache=False)
    def step(P, x, y):  # pragma: no cover - compiled
        n, w = x.shape
        for j in range(n):
            for i in range(w):
                acc = 0.0
                for k in range(w):
                    acc += P[i, k] * x[j, k]
                y[j, i] = acc

    return step


def inputs(rng: np.random.Generator, n: int) -> np.ndarray:
    """One step's inputs (2, n): u_s = h A T_fluid (W) for T_fluid in 290-310 K, and a
    source of +-1e5 W/m^3 (+-0.33 K/s), so that both input columns are exercised."""
    area = 4.0 * np.pi * RADIUS**2
    return np.stack([H * area * rng.uniform(290.0, 310.0, n), rng.uniform(-1e5, 1e5, n)])


def agreement(P: np.ndarray, mod: Modal, kernel, n: int = 500, steps: int = 200) -> dict:
    """Largest relative differences of the modal steps from the product over ``steps``."""
    rng = np.random.default_rng(1)
    m = NODES
    x = np.empty((m + 2, n))
    x[:m] = rng.uniform(300.0, 800.0, (m, n))  # rough profiles: every mode excited
    y = np.empty_like(x)
    z = mod.Vinv @ x[:m]
    zp = np.ascontiguousarray(z.T)
    out, outp, work = np.empty((4, n)), np.empty((n, 4)), np.empty((m, CHUNK))
    worst = {"numpy modal": 0.0, "numba modal": 0.0 if kernel else None}
    for _ in range(steps):
        x[m:] = inputs(rng, n)
        reference = P[[m - 1, 0, m, m + 1]] @ x
        dense_step(P, x, y)
        numpy_modal_step(mod, z, x[m:], out, work)
        scale = np.abs(reference).max(axis=1, keepdims=True)  # Q_mean may cross 0
        err = max((np.abs(out - reference) / scale).max(), np.abs(mod.V @ z / y[:m] - 1).max())
        worst["numpy modal"] = max(worst["numpy modal"], float(err))
        if kernel is not None:
            kernel(zp, np.ascontiguousarray(x[m:].T), mod.mu, mod.G, mod.Wz, mod.Wu, outp)
            err = max(
                (np.abs(outp.T - reference) / scale).max(), np.abs(mod.V @ zp.T / y[:m] - 1).max()
            )
            worst["numba modal"] = max(worst["numba modal"], float(err))
        x, y = y, x
    return worst


def timed(run, steps: int, repeats: int, n: int) -> list[float]:
    """Seconds per particle-step of ``steps`` calls of ``run``, ``repeats`` times."""
    out = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            run()
        out.append((time.perf_counter() - start) / (steps * n))
    return out


def thomas_kernel():
    """The block Thomas solve of V = 3 blocks fused in numba (particles last), or None."""
    if numba is None:
        return None

    @numba.njit(fastmath=True, cache=False)
    def solve(inv, a, E, rt, z):  # pragma: no cover - compiled
        m, v, _, n = inv.shape
        for i in range(m):
            for j in range(n):
                if i:
                    w0 = rt[i, 0, j] - a[i, 0, j] * z[i - 1, 0, j]
                    w1 = rt[i, 1, j] - a[i, 1, j] * z[i - 1, 1, j]
                    w2 = rt[i, 2, j] - a[i, 2, j] * z[i - 1, 2, j]
                else:
                    w0, w1, w2 = rt[0, 0, j], rt[0, 1, j], rt[0, 2, j]
                z[i, 0, j] = inv[i, 0, 0, j] * w0 + inv[i, 0, 1, j] * w1 + inv[i, 0, 2, j] * w2
                z[i, 1, j] = inv[i, 1, 0, j] * w0 + inv[i, 1, 1, j] * w1 + inv[i, 1, 2, j] * w2
                z[i, 2, j] = inv[i, 2, 0, j] * w0 + inv[i, 2, 1, j] * w1 + inv[i, 2, 2, j] * w2
        for i in range(m - 2, -1, -1):
            for j in range(n):
                x0, x1, x2 = z[i + 1, 0, j], z[i + 1, 1, j], z[i + 1, 2, j]
                z[i, 0, j] -= E[i, 0, 0, j] * x0 + E[i, 0, 1, j] * x1 + E[i, 0, 2, j] * x2
                z[i, 1, j] -= E[i, 1, 0, j] * x0 + E[i, 1, 1, j] * x1 + E[i, 1, 2, j] * x2
                z[i, 2, j] -= E[i, 2, 0, j] * x0 + E[i, 2, 1, j] * x1 + E[i, 2, 2, j] * x2

    return solve


def thomas_section(n: int, repeats: int, clock: Clock) -> dict:
    """The reactive step's block solve (~27 % of the target scene's run): numpy and numba.

    ``BlockThomas.solve`` (parscale's, with its two transposes) against the fused loop on
    the same factorisation of ``I - s J`` for n particles, M = 20 nodes, V = 3 variables
    (the target scene's heat, gas and solid), random diagonally dominant blocks.
    """
    from parscale.server.integrators.block_tridiagonal import BlockThomas

    rng = np.random.default_rng(3)
    m, v = NODES, 3
    diag = 0.1 * rng.normal(size=(n, m, v, v))
    diag[..., range(v), range(v)] -= 3.0
    lu = BlockThomas(
        diag, rng.uniform(0.0, 1.0, (n, m, v)), rng.uniform(0.0, 1.0, (n, m, v)), np.full(n, 0.2)
    )
    r = rng.normal(size=(n, m, v))
    out = np.empty_like(r)
    reference = lu.solve(r)
    runs = {"numpy BlockThomas.solve": lambda: lu.solve(r, out=out)}
    result = {"N": n, "times": {}, "agreement": None}
    kernel = thomas_kernel()
    if kernel is not None:
        rt = np.ascontiguousarray(r.transpose(1, 2, 0))
        z = np.empty_like(rt)
        kernel(lu.inv, lu.a, lu.E, rt, z)
        result["agreement"] = float(
            np.abs(z.transpose(2, 0, 1) - reference).max() / np.abs(reference).max()
        )
        if not result["agreement"] <= AGREEMENT:
            raise AssertionError(f"the fused solve disagrees: {result['agreement']:.1e}")
        runs["numba, fused"] = lambda: kernel(lu.inv, lu.a, lu.E, rt, z)

        def with_transposes():
            rt[...] = r.transpose(1, 2, 0)
            kernel(lu.inv, lu.a, lu.E, rt, z)
            out[...] = z.transpose(2, 0, 1)

        runs["numba, fused, with the solver's two transposes"] = with_transposes
    times = result["times"] = {name: [] for name in runs}
    for _ in range(repeats):
        for name, run in runs.items():
            times[name] += timed(run, 10, 1, n)
    clock.log(
        "block solve: "
        + ", ".join(f"{k} {format_time(statistics.median(t))}" for k, t in times.items())
    )
    return result


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 2)[2],
    )
    parser.add_argument("--quick", action="store_true", help="N = 1e4, fewer repeats")
    parser.add_argument("--particles", type=int, help="N (default 1e5; quick 1e4)")
    parser.add_argument("--out", type=Path, default=HERE / "out" / "probe_compiled")
    args = parser.parse_args(argv)
    limit_threads()
    n = args.particles or (10_000 if args.quick else 100_000)
    steps, repeats = (20, 3) if args.quick else (50, 7)
    clock = Clock()
    P, model = propagator()
    mod = Modal(P, model)
    kernel = fused_kernel()
    worst = agreement(P, mod, kernel)
    clock.log(
        "modal steps against the product over 200 steps, largest relative difference: "
        + ", ".join(f"{k} {v:.1e}" for k, v in worst.items() if v is not None)
    )
    bad = [k for k, v in worst.items() if v is not None and not v <= AGREEMENT]
    if bad:
        print(f"FAIL: {', '.join(bad)} disagree with the product beyond {AGREEMENT:g}")
        return 1
    rng = np.random.default_rng(2)
    m = NODES
    x = np.empty((m + 2, n))
    x[:m] = rng.uniform(300.0, 800.0, (1, n))
    x[m:] = inputs(rng, n)
    y = np.empty_like(x)
    z = mod.Vinv @ x[:m]
    zp = np.ascontiguousarray(z.T)
    up = np.ascontiguousarray(x[m:].T)
    out, outp, work = np.empty((4, n)), np.empty((n, 4)), np.empty((m, CHUNK))
    runs = {
        "numpy product (parscale's exact step)": lambda: dense_step(P, x, y),
        "numpy modal, separate passes": lambda: numpy_modal_step(mod, z, x[m:], out, work),
    }
    if kernel is not None:
        kernel(zp, up, mod.mu, mod.G, mod.Wz, mod.Wu, outp)  # compile
        runs["numba modal, one fused pass"] = lambda: kernel(
            zp, up, mod.mu, mod.G, mod.Wz, mod.Wu, outp
        )
        dense = dense_kernel()
        xp, yp = np.ascontiguousarray(x.T), np.empty((n, m + 2))
        dense(P, xp, yp)  # compile
        expect = P @ x
        if not (np.abs(yp.T - expect) <= 1e-13 * np.abs(expect).max(axis=1, keepdims=True)).all():
            raise AssertionError("the compiled dense product disagrees with numpy's")
        runs["numba dense product, particle by particle"] = lambda: dense(P, xp, yp)
    runs["copy of the state (memory floor)"] = lambda: np.copyto(y, x)
    times = {name: [] for name in runs}
    for r in range(repeats):  # interleaved: every repeat runs every variant
        for name, run in runs.items():
            times[name] += timed(run, steps, 1, n)
        clock.log(
            f"repeat {r + 1}/{repeats}: "
            + ", ".join(
                f"{name.split(',')[0].split(' (')[0]} {format_time(times[name][-1])}"
                for name in runs
            )
        )
    solve = thomas_section(n // 10, repeats, clock)
    solve_base = statistics.median(solve["times"]["numpy BlockThomas.solve"])
    base = statistics.median(times["numpy product (parscale's exact step)"])
    rows = []
    for name, t in times.items():
        rows.append(
            [
                name,
                format_time(min(t)),
                format_time(statistics.median(t)),
                format_time(max(t)),
                f"{statistics.median(t) / base:.2f}",
            ]
        )
    args.out.mkdir(parents=True, exist_ok=True)
    info = machine_info(["numpy", "scipy", "numba"], HERE.parent)
    lines = [
        "# What a compiled kernel would buy the exact heat step",
        "",
        f"N = {n}, M = {m}, the paper's cooled sphere (Bi 0.5), dt = {DT:g} s, inputs new "
        f"every step; {steps} steps per repeat, {repeats} repeats interleaved. Cost per "
        "particle-step of the step alone (no boundary input, checks or output assembly); "
        "ratio: median to the numpy product's median, same run. The issue's target, "
        f"{format_time(TARGET)} at N = 1e5, is for the whole exact step, these kernels "
        "included. The modal rows keep the state in the eigenbasis: node temperatures (a "
        "profile output, a per-node check) cost a product V z when asked for; validity "
        "would come from bounds on the inputs' ranges, as parscale's reply-first step proves "
        "it (`Propagator.proves_valid`).",
        "",
        markdown_table(["step", "min", "median", "max", "ratio"], rows, "lrrrr"),
        "",
        "Agreement with the product over 200 steps (largest relative difference of the nodes, "
        "and of the four outputs relative to their largest size): "
        + ", ".join(f"{k} {v:.1e}" for k, v in worst.items() if v is not None)
        + ".",
        "",
        (
            "numba: not installed, its row is missing (`pip install numba`)."
            if kernel is None
            else f"numba {numba.__version__}, `fastmath=True` (sums reassociated)."
        ),
        "",
        "## The reactive step's block solve",
        "",
        f"The block Thomas solve of `I - s J` (N = {solve['N']}, M = {m}, V = 3: the reactive "
        "target scene's heat, gas and solid; a quarter of its run, six solves per RODAS4 step): "
        "parscale's `BlockThomas.solve` (it copies the right-hand side into a particles-last "
        "layout and the solution back) against the same sweeps fused in numba, on data already "
        "particles-last (as a compiled solver would keep them) and with the same two copies; "
        "per particle and solve; ratio to numpy's median.",
        "",
        markdown_table(
            ["solve", "min", "median", "max", "ratio"],
            [
                [
                    k,
                    format_time(min(t)),
                    format_time(statistics.median(t)),
                    format_time(max(t)),
                    f"{statistics.median(t) / solve_base:.2f}",
                ]
                for k, t in solve["times"].items()
            ],
            "lrrrr",
        ),
        "",
        "Agreement (largest difference relative to the largest entry): "
        + ("-" if solve["agreement"] is None else f"{solve['agreement']:.1e}")
        + ".",
        "",
        f"Machine: {json.dumps(info)}",
        "",
    ]
    (args.out / "report.md").write_text("\n".join(lines), encoding="utf-8")
    (args.out / "results.json").write_text(
        json.dumps(
            {
                "N": n,
                "M": m,
                "steps": steps,
                "times": times,
                "agreement": worst,
                "solve": solve,
                "machine": info,
            },
            indent=1,
        ),
        encoding="utf-8",
    )
    print("\n".join(lines))
    clock.log(f"done; report in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
