"""Load: many DEM client processes stepping their particles against one ``parscale serve``.

    python -m bench.bench_load [--quick] [--clients 16] [--particles 10000] [--steps 1000]
                               [--out DIR]                    (default DIR: bench/out/load)

Each client is its own process (multiprocessing, spawn) with its own ``Client``: it adds
``--particles`` particles with global ids disjoint from every other client's, waits until
all clients have added theirs, then calls ``Client.step`` ``--steps`` times (dt = 1 ms) with
three boundary arrays (``T_fluid`` changing per particle and step, ``h_fluid`` = 100
W/(m^2 K), ``Q_contact`` changing per particle and step) and three outputs back
(``T_surface``, ``T_mean``, ``Q_surface``), recording a timestamp before and after every
request. One server holds all particles: the cooled-sphere scene of ``bench_server.py``
(rho = 1000 kg/m^3, c = 300 J/(kg K), lambda = 1 W/(m K), h = 100 W/(m^2 K), M = 20, integrator
auto).

Exactly once: at the end every particle's own ``time`` (``get``) must be steps * dt (to 1e-9
relative), the server's ``particle_steps`` clients * particles * steps and its step count
clients * steps. Writes DIR/report.md (machine, versions, load, noise, throughput, latency
percentiles per client and pooled), DIR/results.json (every number, with each request's
timestamps) and DIR/load_latency.png. The server is stopped with the ``shutdown`` op at
the end, also on errors, Ctrl-C or SIGTERM.

--quick: 4 clients x 2,000 particles x 100 steps.
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing as mp
import os
import queue
import signal
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np
from parscale.client import Client

from bench._common import (
    Clock,
    format_time,
    limit_threads,
    make_verdict,
    markdown_table,
    thread_counts,
    write_results,
)
from bench.bench_server import (
    DT,
    OUTPUTS,
    RADIUS,
    SCENE_TOML,
    T0,
    BenchServer,
    H,
    load,
    machine,
    machine_busy,
    noise_sample,
    process_cpu,
)

HERE = Path(__file__).resolve().parent

SIZES = {"full": (16, 10_000, 1000), "quick": (4, 2_000, 100)}
PERCENTILES = (50, 90, 99)
REL_TOL = 1e-9  # exactly-once check on each particle's time
CLIENT_TIMEOUT = 120.0  # s per reply before the client resends (same req: answered from cache)
CLIENT_RETRIES = 2
START_TIMEOUT = 300.0  # s for all clients to connect and add their particles


def busy_steal() -> tuple[float, float]:
    """``bench_server.machine_busy`` as (busy, stolen) CPU s (older versions: busy alone)."""
    b = machine_busy()
    return (float(b[0]), float(b[1])) if isinstance(b, tuple) else (float(b), float("nan"))


def now() -> float:
    """CLOCK_MONOTONIC in s: one clock for every process of the machine."""
    return time.clock_gettime(time.CLOCK_MONOTONIC)


# -- one client process -----------------------------------------------------------------
def client_main(k: int, address: str, n: int, steps: int, go, results) -> None:
    """Client ``k``: add ``n`` particles, wait for ``go``, step ``steps`` times, report."""
    limit_threads()  # a spawned process: one BLAS thread, like the server's
    try:
        rng = np.random.default_rng(1000 + k)
        ids = k * n + np.arange(n, dtype=np.int64)  # disjoint global id blocks
        base_T = 300.0 + 20.0 * rng.random(n)  # K, per particle
        base_Q = 1e-3 * rng.standard_normal(n)  # W, per particle
        phase = 2 * np.pi * rng.random(n)
        h_fluid = np.full(n, H)
        with Client(
            address, timeout=CLIENT_TIMEOUT, retries=CLIENT_RETRIES, name=f"bench_load client {k}"
        ) as client:
            client.add(ids, RADIUS, T0, time=0.0)
            results.put(("ready", k, {"pid": os.getpid()}))
            if not go.wait(START_TIMEOUT):
                raise RuntimeError("no start signal")
            t_start, t_end, solve = np.empty(steps), np.empty(steps), np.empty(steps)
            failed, methods = 0, {}
            cpu0 = time.process_time()
            t = 0.0
            for i in range(steps):
                # what a DEM rank computes every step: new fluid temperatures and contact heat
                T_fluid = base_T + 5.0 * np.sin(phase + 0.05 * i)
                Q_contact = base_Q * np.cos(phase + 0.07 * i)
                t_start[i] = now()
                out = client.step(
                    t,
                    DT,
                    ids,
                    outputs=OUTPUTS,
                    T_fluid=T_fluid,
                    h_fluid=h_fluid,
                    Q_contact=Q_contact,
                )
                t_end[i] = now()
                info = client.last_step_info
                solve[i] = info["solve_time"]
                for m, c in info["methods"].items():
                    methods[m] = methods.get(m, 0) + c
                failed += out["failed_ids"].size
                if out["T_surface"].shape != (n,):
                    raise RuntimeError(f"step {i}: T_surface of shape {out['T_surface'].shape}")
                t += DT
            cpu = time.process_time() - cpu0
            finite = all(bool(np.isfinite(out[f]).all()) for f in OUTPUTS)
        results.put(
            (
                "done",
                k,
                {
                    "t_start": t_start,
                    "t_end": t_end,
                    "solve": solve,
                    "failed": failed,
                    "methods": methods,
                    "cpu_s": cpu,
                    "outputs_finite": finite,
                    "T_mean_final": float(out["T_mean"].mean()),
                    "T_surface_final": float(out["T_surface"].mean()),
                },
            )
        )
    except BaseException as exc:  # report it (also Ctrl-C); the parent cleans up
        results.put(("error", k, f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))


# -- the run ------------------------------------------------------------------------------
def wait_for(
    results, kind: str, procs: list, server: BenchServer, expected: int, timeout: float | None
) -> dict:
    """Collect ``expected`` ``kind`` messages from the clients; raise on an error, a dead
    client or a dead server."""
    got: dict[int, dict] = {}
    deadline = None if timeout is None else time.monotonic() + timeout
    while len(got) < expected:
        try:
            what, k, payload = results.get(timeout=1.0)
        except queue.Empty:
            dead = [p for p in procs if p.exitcode not in (None, 0)]
            if server.proc.poll() is not None:
                raise RuntimeError(
                    f"the server exited (code {server.proc.returncode}) before "
                    f"all clients sent '{kind}'; see {server.log_path}"
                ) from None
            if dead:
                raise RuntimeError(
                    f"client process {dead[0].name} died (exit "
                    f"{dead[0].exitcode}) before sending '{kind}'"
                ) from None
            if deadline is not None and time.monotonic() > deadline:
                raise RuntimeError(
                    f"only {len(got)} of {expected} clients sent '{kind}' within {timeout:.0f} s"
                ) from None
            continue
        if what == "error":
            raise RuntimeError(f"client {k} failed:\n{payload}")
        if what != kind:
            raise RuntimeError(f"client {k}: expected '{kind}', got '{what}'")
        got[k] = payload
    return got


def run(clients: int, n: int, steps: int, out_dir: Path, clock: Clock) -> dict:
    res: dict = {
        "clients": clients,
        "particles_per_client": n,
        "steps": steps,
        "dt": DT,
        "load_start": load(),
        "noise": noise_sample(),
    }
    ctx = mp.get_context("spawn")
    procs: list = []
    with tempfile.TemporaryDirectory(prefix="psload") as tmp, contextlib.ExitStack() as stack:
        scene_path = Path(tmp) / "scene.toml"
        scene_path.write_text(SCENE_TOML)
        server = BenchServer(scene_path, "tcp://127.0.0.1:*", out_dir / "server.log")
        stack.callback(server.stop)  # last out: after the clients are gone

        def cleanup() -> None:  # only our own client processes
            for p in procs:  # still running only after an error
                if p.exitcode is None:
                    p.terminate()
            for p in procs:
                p.join(5)
                if p.exitcode is None:
                    p.kill()
                    p.join()

        stack.callback(cleanup)
        clock.log(
            f"server {server.address} (pid {server.proc.pid}); starting {clients} client "
            f"processes x {n} particles"
        )
        go, results = ctx.Event(), ctx.Queue()
        for k in range(clients):
            p = ctx.Process(
                target=client_main,
                name=f"client-{k}",
                daemon=True,
                args=(k, server.address, n, steps, go, results),
            )
            p.start()
            procs.append(p)
        ready = wait_for(results, "ready", procs, server, clients, START_TIMEOUT)
        with Client(server.address, timeout=60.0, name="bench_load monitor") as mon:
            before = mon.stats()
            clock.log(
                f"all {clients} clients added their particles (server holds "
                f"{before['particles']}); stepping {steps} steps each"
            )
            server_cpu0, (busy0, steal0), main_cpu0 = (
                process_cpu(server.proc.pid),
                busy_steal(),
                process_cpu(os.getpid()),
            )
            wall0 = now()
            go.set()
            done = wait_for(results, "done", procs, server, clients, None)
            wall1 = now()
            server_cpu1, (busy1, steal1), main_cpu1 = (
                process_cpu(server.proc.pid),
                busy_steal(),
                process_cpu(os.getpid()),
            )
            after = mon.stats()
            clock.log(f"all clients done in {wall1 - wall0:.1f} s; checking every particle's time")
            all_ids = np.arange(clients * n, dtype=np.int64)
            times = mon.get(all_ids, ["time"])["time"]
            final = mon.stats()
        for p in procs:
            p.join(30)
        stack.close()  # clients joined, then server.stop()
        res["stopped_by"] = (
            f"{server.stopped_by or 'already stopped'}, exit {server.proc.returncode}"
        )
    res["noise"] += noise_sample()
    res["load_end"] = load()
    clients_cpu = sum(d["cpu_s"] for d in done.values())
    window = wall1 - wall0
    res["wall_s"] = window
    res["cpu"] = {
        "server_s": server_cpu1 - server_cpu0,
        "clients_s": clients_cpu,
        "main_s": main_cpu1 - main_cpu0,
        "background_cores": (
            busy1 - busy0 - (server_cpu1 - server_cpu0) - clients_cpu - (main_cpu1 - main_cpu0)
        )
        / window,
        "steal_cores": (steal1 - steal0) / window,
    }
    res["client_pids"] = {k: v["pid"] for k, v in ready.items()}
    res["server"] = {"before": before, "after": after, "final": final}
    res["per_client"] = {k: done[k] for k in sorted(done)}
    res["wall0"] = wall0
    res["time_check"] = check_times(times, steps)
    return res


def check_times(times: np.ndarray, steps: int) -> dict:
    expected = steps * DT
    rel = np.abs(times - expected) / expected
    return {
        "n": int(times.size),
        "expected_s": expected,
        "min_s": float(times.min()),
        "max_s": float(times.max()),
        "max_rel_dev": float(rel.max()),
        "bad": int((rel > REL_TOL).sum()),
    }


# -- analysis -----------------------------------------------------------------------------
def lat_summary(seconds: np.ndarray) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {
        "n": int(ms.size),
        "mean": float(ms.mean()),
        "min": float(ms.min()),
        **{f"p{q}": float(np.percentile(ms, q)) for q in PERCENTILES},
        "max": float(ms.max()),
    }


def analyse(res: dict) -> dict:
    c, n, steps = res["clients"], res["particles_per_client"], res["steps"]
    pc = res["per_client"]
    lat = {k: d["t_end"] - d["t_start"] for k, d in pc.items()}
    pooled = np.concatenate(list(lat.values()))
    first = min(d["t_start"][0] for d in pc.values())
    last = max(d["t_end"][-1] for d in pc.values())
    # the stretch in which every client was still stepping
    all_in, all_out = (
        max(d["t_start"][0] for d in pc.values()),
        min(d["t_end"][-1] for d in pc.values()),
    )
    in_overlap = sum(
        int(((d["t_end"] >= all_in) & (d["t_end"] <= all_out)).sum()) for d in pc.values()
    )
    b, a, f = res["server"]["before"], res["server"]["after"], res["server"]["final"]
    span = last - first
    requests = c * steps
    server = {k: a[k] - b[k] for k in ("solve_time", "handle_time", "socket_time")}
    think = np.concatenate([d["t_start"][1:] - d["t_end"][:-1] for d in pc.values()])
    checks = {
        "every particle's time == steps * dt": res["time_check"]["bad"] == 0
        and res["time_check"]["n"] == c * n,
        "server particle_steps == clients * particles * steps": f["particle_steps"]
        == c * n * steps,
        "server step requests == clients * steps": a["steps"] - b["steps"] == requests
        and f["steps"] == requests,
        "server holds clients * particles": f["particles"] == c * n,
        "no failed particle-steps": all(d["failed"] == 0 for d in pc.values()),
        "no refused requests": not f["errors"],
        "all outputs finite": all(d["outputs_finite"] for d in pc.values()),
    }
    return {
        "latency_ms": {
            "pooled": lat_summary(pooled),
            "per_client": {k: lat_summary(v) for k, v in lat.items()},
            "first_step": {k: float(v[0] * 1e3) for k, v in lat.items()},
        },
        "solve_ms": lat_summary(np.concatenate([d["solve"] for d in pc.values()])),
        "wait_ms": lat_summary(pooled - np.concatenate([d["solve"] for d in pc.values()])),
        "think_ms": lat_summary(think) if think.size else None,
        "throughput": {
            "span_s": span,
            "particle_steps_per_s": c * n * steps / span,
            "step_requests_per_s": requests / span,
            "coupling_steps_per_s": steps / span,
            "all_active_s": all_out - all_in,
            "all_active_particle_steps_per_s": in_overlap * n / (all_out - all_in)
            if all_out > all_in
            else float("nan"),
            "per_client_steps_per_s": {
                k: steps / (d["t_end"][-1] - d["t_start"][0]) for k, d in pc.items()
            },
            "finish_spread_s": last - all_out,
            "start_spread_s": all_in - first,
        },
        "server_per_request_ms": {
            **{k: 1e3 * v / requests for k, v in server.items()},
            "busy_fraction": (server["handle_time"] + server["socket_time"]) / span,
        },
        "methods": f["methods"],
        "cache_hits": f["cache_hits"],
        "checks": checks,
        "exactly_once": all(checks.values()),
    }


# -- output -------------------------------------------------------------------------------
def plot(res: dict, ana: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    plain = FuncFormatter(lambda v, _pos: f"{v:g}")
    pc = res["per_client"]
    lat = {k: (d["t_end"] - d["t_start"]) * 1e3 for k, d in pc.items()}
    pooled = np.concatenate(list(lat.values()))
    p = ana["latency_ms"]["pooled"]
    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    lo, hi = max(pooled.min() * 0.9, 1e-3), pooled.max() * 1.1
    bins = np.geomspace(lo, hi, 80)
    ax = axes[0]
    ax.hist(pooled, bins=bins, color="tab:blue", alpha=0.8)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("round trip of one Client.step (ms)")
    ax.set_ylabel("requests")
    ax.set_title(f"histogram, all {pooled.size} requests", fontsize=10)
    colors = {"p50": "tab:green", "p90": "tab:orange", "p99": "tab:red", "max": "k"}
    for key, col in colors.items():
        ax.axvline(p[key], color=col, ls="--", lw=1, label=f"{key} {p[key]:.3g} ms")
    ax.legend(fontsize=8)

    ax = axes[1]
    cmap = plt.get_cmap("viridis")
    for i, v in enumerate(lat.values()):
        s = np.sort(v)
        ax.plot(
            s,
            np.arange(1, s.size + 1) / s.size,
            lw=0.8,
            alpha=0.7,
            color=cmap(i / max(len(lat) - 1, 1)),
            label="per client" if i == 0 else None,
        )
    s = np.sort(pooled)
    ax.plot(s, np.arange(1, s.size + 1) / s.size, color="k", lw=2, label="pooled")
    for q in (0.5, 0.9, 0.99):
        ax.axhline(q, color="0.6", lw=0.6, ls=":")
    ax.set_xscale("log")
    ax.set_xlim(lo, hi)
    ax.set_xlabel("round trip (ms)")
    ax.set_ylabel("fraction of requests ≤ x")
    ax.set_title("CDF (dotted: 0.5, 0.9, 0.99)", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")

    ax = axes[2]
    for i, (k, d) in enumerate(pc.items()):
        ax.scatter(
            d["t_end"] - res["wall0"],
            lat[k],
            s=3 if lat[k].size > 500 else 8,
            alpha=0.6,
            lw=0,
            color=cmap(i / max(len(lat) - 1, 1)),
        )
    ax.set_yscale("log")
    ax.set_xlabel("time since start of stepping (s)")
    ax.set_ylabel("round trip (ms)")
    ax.set_title("each request over the run (colour = client)", fontsize=10)
    m = res["machine"]
    t = ana["throughput"]
    fig.suptitle(
        f"parscale load: {res['clients']} client processes x "
        f"{res['particles_per_client']:,} particles x {res['steps']} steps, one server; "
        f"{t['particle_steps_per_s']:.3g} particle-steps/s "
        f"({m['cpu']}, {m['logical_cores']} cores, load {res['load_start']}, "
        f"git {m.get('git', '?')})",
        fontsize=10,
    )
    for ax, axis in ((axes[0], "x"), (axes[0], "y"), (axes[1], "x"), (axes[2], "y")):
        target = ax.xaxis if axis == "x" else ax.yaxis
        target.set_major_locator(LogLocator(10, subs=(1.0, 2.0, 5.0)))
        target.set_major_formatter(plain)
        target.set_minor_formatter(NullFormatter())
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _f(x: float) -> str:
    return f"{x:.3f}" if x < 100 else f"{x:.1f}"


def report(res: dict, ana: dict, path: Path) -> list[str]:
    m = res["machine"]
    c, n, steps = res["clients"], res["particles_per_client"], res["steps"]
    noise = np.asarray(res["noise"]) * 1e3
    facts = [
        (k, " ".join(f"{x:.2f}" for x in v) if isinstance(v, list | tuple) else v)
        for k, v in m.items()
        if not isinstance(v, dict)
    ]
    facts += list(m["versions"].items())
    facts += [
        (
            "thread variables (bench, clients, server)",
            ", ".join(f"{k}={v}" for k, v in m["threads"].items()),
        ),
        ("load average start / end", f"{res['load_start']} / {res['load_end']}"),
        (
            "CPU used by other processes / stolen by the hypervisor while stepping",
            f"{res['cpu']['background_cores']:.2f} / {res['cpu']['steal_cores']:.2f} of "
            f"{m['logical_cores']} cores",
        ),
        (
            f"noise, fixed workload ms (min / median / max of {noise.size})",
            f"{noise.min():.2f} / {np.median(noise):.2f} / {noise.max():.2f} "
            f"(max/min {noise.max() / noise.min():.1f})",
        ),
    ]
    t, lat = ana["throughput"], ana["latency_ms"]
    p = lat["pooled"]
    tc = res["time_check"]
    f = res["server"]["final"]
    sp = ana["server_per_request_ms"]
    verdict = [
        f"**Exactly once: {'PASS' if ana['exactly_once'] else 'FAIL'}.** "
        f'`get ["time"]` of all {tc["n"]:,} ids: min {tc["min_s"]!r} s, max {tc["max_s"]!r} s '
        f"against {steps} x dt = {tc['expected_s']!r} s (max relative deviation "
        f"{tc['max_rel_dev']:.2e}, tolerance {REL_TOL:g}; {tc['bad']} off); server "
        f"particle_steps = {f['particle_steps']:,} (expected {c * n * steps:,}), step requests "
        f"= {f['steps']:,} (expected {c * steps:,}), reply-cache hits (retries) "
        f"{ana['cache_hits']}, refused requests {f['errors'] or 0}.",
        "",
        markdown_table(
            ["check", ""], [(k, "PASS" if v else "FAIL") for k, v in ana["checks"].items()], "ll"
        ),
        "",
        f"**Throughput:** {t['particle_steps_per_s']:,.0f} particle-steps/s, "
        f"{t['step_requests_per_s']:,.1f} step requests/s, {t['coupling_steps_per_s']:.2f} "
        f"coupling steps/s of the whole system (all {c} clients stepped once), over "
        f"{t['span_s']:.1f} s from the first request to the last reply.",
        f"**Latency** (round trip of one `Client.step`, all {p['n']:,} requests pooled): "
        f"p50 {_f(p['p50'])} ms, p90 {_f(p['p90'])} ms, p99 {_f(p['p99'])} ms, "
        f"max {_f(p['max'])} ms (mean {_f(p['mean'])}).",
    ]
    tp_rows = [
        ("particle-steps / s (first request to last reply)", f"{t['particle_steps_per_s']:,.0f}"),
        ("step requests / s", f"{t['step_requests_per_s']:,.1f}"),
        (f"coupling steps / s (all {c} clients once)", f"{t['coupling_steps_per_s']:.2f}"),
        (
            "particle-steps / s while all clients were stepping",
            f"{t['all_active_particle_steps_per_s']:,.0f}",
        ),
        (
            "steps / s per client (min / median / max)",
            " / ".join(
                f"{x:.2f}"
                for x in np.percentile(list(t["per_client_steps_per_s"].values()), (0, 50, 100))
            ),
        ),
        (
            "time per particle-step, wall (1 / throughput)",
            format_time(1 / t["particle_steps_per_s"]),
        ),
        ("stepping span / all-active span", f"{t['span_s']:.1f} s / {t['all_active_s']:.1f} s"),
        (
            "start spread / finish spread (first..last client)",
            f"{t['start_spread_s']:.3f} s / {t['finish_spread_s']:.2f} s",
        ),
        (
            "server per request: solve / handle (decode+solve+encode) / socket calls",
            f"{_f(sp['solve_time'])} / {_f(sp['handle_time'])} / {_f(sp['socket_time'])} ms",
        ),
        ("server busy (handle + socket time over the span)", f"{sp['busy_fraction']:.0%}"),
        (
            "CPU over the span: server / all clients / bench main",
            f"{res['cpu']['server_s']:.1f} s / {res['cpu']['clients_s']:.1f} s / "
            f"{res['cpu']['main_s']:.1f} s  (of {m['logical_cores']} x {t['span_s']:.1f} s)",
        ),
        ("particle-steps by method", ", ".join(f"{k} {v:,}" for k, v in ana["methods"].items())),
    ]
    keys = ("mean", "min", *(f"p{q}" for q in PERCENTILES), "max")
    lat_rows = [
        (
            f"client {k}",
            f"{s['n']}",
            *(_f(s[q]) for q in keys),
            _f(lat["first_step"][k]),
            f"{t['per_client_steps_per_s'][k]:.2f}",
        )
        for k, s in lat["per_client"].items()
    ]
    lat_rows.append(("**pooled**", f"{p['n']}", *(f"**{_f(p[q])}**" for q in keys), "", ""))
    parts = [
        ("round trip", p),
        ("server solve_time of the request", ana["solve_ms"]),
        ("round trip − solve (queueing + transport + codec)", ana["wait_ms"]),
    ]
    if ana["think_ms"]:
        parts.append(("client gap between its requests (builds arrays)", ana["think_ms"]))
    parts = [(name, *(_f(s[q]) for q in keys)) for name, s in parts]
    cmd = "python -m bench.bench_load" + {"quick": " --quick", "full": ""}.get(
        res["mode"], f" --clients {c} --particles {n} --steps {steps}"
    )
    out = [
        f"# Load: {c} clients x {n:,} particles x {steps} steps, one server ({res['mode']})",
        "",
        f"`{cmd}`, {res['elapsed_s']:.0f} s in all ({t['span_s']:.0f} s stepping).",
        "",
        markdown_table(["machine", ""], facts, "ll"),
        "",
        "## Result",
        "",
        *verdict,
        "",
        "## Throughput",
        "",
        markdown_table(["quantity", "value"], tp_rows, "lr"),
        "",
        "## Latency per client (ms; round trip of one Client.step)",
        "",
        markdown_table(
            ["client", "requests", *keys, "first step", "steps/s"],
            lat_rows,
            "l" + "r" * (len(keys) + 3),
        ),
        "",
        "## Where a request's time goes (ms, pooled)",
        "",
        markdown_table(["part", *keys], parts, "l" + "r" * len(keys)),
        "",
        "## Method",
        "",
        f"One `parscale serve` (tcp, free loopback port, log `server.log`) with the "
        f"cooled-sphere scene of `bench_server.py` (M = 20, integrator auto). {c} client "
        f"processes (multiprocessing, spawn), each with its own `Client` (timeout "
        f"{CLIENT_TIMEOUT:g} s, {CLIENT_RETRIES} retries with the same request id), add "
        f"{n:,} particles each (ids k*{n}..k*{n}+{n - 1}, R = {RADIUS} m, T0 = {T0} K) and "
        f"wait until all have; then all start together and each runs {steps} `Client.step` "
        f"calls (dt = {DT} s) pushing T_fluid (300..320 K per particle, ±5 K changing each "
        f"step), h_fluid = {H} W/(m2 K) and Q_contact (~1 mW per particle, changing each "
        f"step) as arrays, and asking for T_surface, T_mean, Q_surface. Each client "
        "builds its arrays between requests like a DEM rank does and records "
        "CLOCK_MONOTONIC before and after every call (one clock for all processes); a "
        "request's latency is that difference (client encode, the wait for the server and "
        "its queue, client decode). Percentiles are numpy's linear-interpolation ones; "
        "pooled = all requests of all clients. Throughput is total particle-steps over the "
        "span from the first request of any client to the last reply; the all-active "
        "figure counts only replies while every client was still stepping (no start-up or "
        "tail). The server is single-threaded: requests of different clients queue at its "
        "ROUTER socket, so a request's round trip minus its own solve is mostly waiting for "
        "other clients' requests. CPU of other processes = the machine's busy time "
        "(/proc/stat, without steal) minus the server's, the clients' and the bench's own, "
        "over the span; stolen = the hypervisor's steal time over the span. "
        f"Server stopped by: {res['stopped_by']}.",
        "",
        "![latency](load_latency.png)",
        "",
    ]
    path.write_text("\n".join(out))
    return verdict


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick",
        action="store_true",
        help="4 clients x 2,000 particles x 100 steps (under a minute)",
    )
    parser.add_argument("--clients", type=int, help="client processes (default 16)")
    parser.add_argument("--particles", type=int, help="particles per client (default 10000)")
    parser.add_argument("--steps", type=int, help="coupling steps per client (default 1000)")
    parser.add_argument(
        "--out",
        type=Path,
        default=HERE / "out" / "load",
        metavar="DIR",
        help="output directory (default bench/out/load)",
    )
    args = parser.parse_args(argv)
    limit_threads()
    mode = "quick" if args.quick else "full"
    dc, dn, ds = SIZES[mode]
    c, n, steps = (args.clients or dc, args.particles or dn, args.steps or ds)
    if min(c, n, steps) < 1:
        parser.error("--clients, --particles and --steps must be >= 1")
    if (c, n, steps) != SIZES[mode]:
        mode = "custom"
    signal.signal(signal.SIGTERM, _interrupt)  # 'kill' cleans up like Ctrl-C does
    args.out.mkdir(parents=True, exist_ok=True)
    clock = Clock()
    info = machine()
    info["threads"] = thread_counts()
    res = run(c, n, steps, args.out, clock)
    res.update(mode=mode, machine=info, scene_toml=SCENE_TOML, elapsed_s=clock())
    ana = analyse(res)
    plot(res, ana, args.out / "load_latency.png")
    verdict = report(res, ana, args.out / "report.md")
    results = {
        **res,
        "analysis": ana,
        "per_client": {
            k: {**d, "t_start": d["t_start"] - res["wall0"], "t_end": d["t_end"] - res["wall0"]}
            for k, d in res["per_client"].items()
        },
        "notes": "per_client t_start / t_end: s since the start signal (CLOCK_MONOTONIC);"
        " solve: the server's solve_time of that request, s",
    }
    write_results(
        args.out / "results.json",
        _jsonable(results),
        [
            make_verdict(f"exactly once: {k}", float(bool(v)), 1.0, ">=")
            for k, v in ana["checks"].items()
        ],
    )
    print("\n".join(line for line in verdict if not line.startswith("|")))
    print(f"wrote {args.out}/report.md, results.json, load_latency.png ({clock():.0f} s)")
    return 0 if ana["exactly_once"] else 1


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:
        print("bench_load: interrupted (server stopped)", file=sys.stderr)
        sys.exit(130)
