"""The whole benchmark suite in one command, and one index report.

Runs every benchmark script of :data:`SUITE` in its own process (one after another: the
machine has two cores and each script measures cost per core), each writing its own
report, plots and raw numbers under ``OUT/<name>/``, then writes ``OUT/report.md`` and
``OUT/verdicts.json``: the machine, how long each script took, whether it finished, and
every verdict (target, value, limit, sense, pass) read from the scripts' ``results.json``,
with links.

The contract: a script of the suite writes ``OUT/<name>/results.json`` with a non-empty
``verdicts`` list of ``{"target", "value", "limit", "sense", "pass"}``
(``bench._common.make_verdict``). The exit status is non-zero if a script exited non-zero,
wrote no results.json, wrote no verdicts or a malformed one, or any verdict failed. A
*probe* (:data:`PROBES`) measures a design decision rather than parscale: it is listed
here, not run by the suite and not required to write verdicts.

    python -m bench.run_all [--quick] [--out DIR] [--only NAME ...] [--collect]

``--quick`` passes ``--quick`` to every script (the whole suite then takes a few
minutes; the full suite about half an hour on a quiet 2-core machine). ``--collect`` runs
nothing and judges the results already in ``OUT`` (say of scripts run one by one).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from bench._common import ROOT, machine_info, module_command, verdict_line

HERE = Path(__file__).resolve().parent

#: name -> (script, what it measures); the run order.
SUITE = {
    "heat": (
        "bench_heat.py",
        "heat scene: cost per particle-step against N and against "
        "accuracy for every integrator, the original's pattern as baseline",
    ),
    "nonlinear": (
        "bench_nonlinear.py",
        "nonlinear heat scene (lambda(T), c_p(T)): ros2 "
        "against batch CVODE, cost per particle-step against error",
    ),
    "schemes": (
        "bench_schemes.py",
        "radial schemes: finite volumes against spectral, max nodal error against cost "
        "per particle-step on the cooled sphere, Dirichlet, flux and lambda(T), Wen's "
        "reaction on each scheme's operator, and Wen's transient front at equal cost",
    ),
    "polydisperse": (
        "bench_polydisperse.py",
        "radial schemes on a bed of particles of every size (no shared propagator "
        "class): first and later steps' cost and the error against Crank's series",
    ),
    "skip": (
        "bench_skip.py",
        "skipping: a mixed scene, auto with an accuracy target against the fully resolved run",
    ),
    "stiff": (
        "bench_stiff.py",
        "reactive stiff scenes: ignition at different times, failures, "
        "rosenbrock against batch CVODE",
    ),
    "models": (
        "bench_models.py",
        "reactive particle models: shrinking core against the "
        "resolved porous model, run time against error",
    ),
    "server": (
        "bench_server.py",
        "round trip of one step through the server, split into transport and solve",
    ),
    "load": ("bench_load.py", "many clients against one server: throughput, exactly-once"),
    "shards": (
        "bench_shards.py",
        "a sharded server (mpirun -np 2): reactive throughput against one server, the cost "
        "of moving a particle between shards and of the directory, a 256-shard model",
    ),
    "compiled": (
        "bench_compiled.py",
        "the compiled exact heat path: whole advance against the numpy path it replaced, "
        "two threads against one, error against Crank's series, cold and warm start-up",
    ),
    "liggghts": (
        "bench_liggghts.py",
        "fix parscale in LIGGGHTS (1e4 atoms, one rank): coupling every 10 steps and every "
        "step against the same script uncoupled, and where an exchange's time goes",
    ),
}

#: name -> (script, what it measures): not run by the suite, no verdicts required.
PROBES = {
    "probe_compiled": (
        "probe_compiled.py",
        "what a compiled kernel would buy the exact heat step "
        "and the block Thomas solve (a design decision, not a parscale target)",
    ),
}

#: The keys every verdict carries.
VERDICT_KEYS = ("target", "value", "limit", "sense", "pass")


def verdicts(results: Path) -> tuple[list[dict], str | None]:
    """The verdicts of a script's results.json and what breaks the contract, if anything."""
    if not results.is_file():
        return [], "no results.json"
    try:
        found = json.loads(results.read_text(encoding="utf-8")).get("verdicts")
    except (OSError, ValueError, AttributeError) as exc:
        return [], f"unreadable results.json: {exc}"
    if not isinstance(found, list) or not found:
        return [], "no verdicts in results.json"
    bad = [
        i
        for i, v in enumerate(found)
        if not isinstance(v, dict) or any(k not in v for k in VERDICT_KEYS)
    ]
    if bad:
        return [], f"verdicts {bad} lack one of {', '.join(VERDICT_KEYS)}"
    return list(found), None


def run_script(name: str, out: Path, quick: bool) -> int:
    """Run the suite's script ``name`` into ``out`` in a child process; its exit status."""
    cmd = module_command(f"bench.{Path(SUITE[name][0]).stem}", "--out", str(out))
    if quick:
        cmd.append("--quick")
    print(f"{name}: {' '.join(cmd[1:])}", flush=True)
    return subprocess.call(cmd, cwd=ROOT)


def write_index(out: Path, rows: list[tuple], command: str, total: float) -> int:
    """``report.md`` and ``verdicts.json`` of ``rows``; the exit status (0: all pass).

    A row is ``(name, what, exit status or None if not run, seconds, verdicts, problem)``.
    """
    lines = [
        "# parscale benchmark suite",
        "",
        f"`{command}`, {total:.0f} s in all.",
        "",
        "## Machine",
        "",
    ]
    lines += [f"- {k}: {v}" for k, v in machine_info().items()]
    lines += [
        "",
        "## Scripts",
        "",
        "| script | measures | exit | seconds | verdicts | report |",
        "| :--- | :--- | ---: | ---: | ---: | :--- |",
    ]
    for name, what, rc, seconds, found, problem in rows:
        count = problem or f"{sum(bool(v['pass']) for v in found)}/{len(found)} pass"
        lines.append(
            f"| {name} | {what} | {'-' if rc is None else rc} | "
            f"{'-' if seconds is None else f'{seconds:.0f}'} | {count} | "
            f"[{name}/report.md]({name}/report.md) |"
        )
    lines += [
        "",
        "Probes (not run by the suite, no verdicts required): "
        + "; ".join(
            f"`{name}`: `python -m bench.{Path(script).stem}`, {what}"
            for name, (script, what) in PROBES.items()
        )
        + ".",
        "",
        "## Verdicts against the targets",
        "",
    ]
    for name, _, rc, _, found, problem in rows:
        lines += [f"### {name}", ""]
        if rc:
            lines.append(f"- the script failed (exit {rc}): see its output above")
        if problem:
            lines.append(f"- {problem}")
        lines += [f"- {verdict_line(v)}" for v in found]
        lines.append("")
    (out / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    collected = [{"script": row[0], **v} for row in rows for v in row[4]]
    (out / "verdicts.json").write_text(json.dumps(collected, indent=1), encoding="utf-8")
    failed = [f"{v['script']}: {v['target']}" for v in collected if not v["pass"]]
    broken = [row[0] for row in rows if row[2] or row[5]]
    print(
        f"report: {out / 'report.md'}; {len(collected) - len(failed)} of {len(collected)} "
        "verdicts pass"
        + (f"; broken: {', '.join(broken)}" if broken else "")
        + "".join(f"\n  FAIL {f}" for f in failed)
    )
    return 0 if not failed and not broken else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    parser.add_argument("--quick", action="store_true", help="pass --quick to every script")
    parser.add_argument(
        "--out",
        type=Path,
        default=HERE / "out",
        metavar="DIR",
        help="output folder (default bench/out)",
    )
    parser.add_argument(
        "--only",
        nargs="+",
        choices=list(SUITE),
        metavar="NAME",
        help=f"run only these ({', '.join(SUITE)})",
    )
    parser.add_argument(
        "--collect", action="store_true", help="run nothing: judge the results already in DIR"
    )
    args = parser.parse_args(argv)
    names = args.only or list(SUITE)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    start = time.perf_counter()
    for i, name in enumerate(names, 1):
        out = args.out / name
        rc = seconds = None
        if not args.collect:
            (out / "results.json").unlink(missing_ok=True)  # no stale verdicts if it crashes
            print(f"[{i}/{len(names)}] ", end="")
            t0 = time.perf_counter()
            rc = run_script(name, out, args.quick)
            seconds = time.perf_counter() - t0
            print(f"[{i}/{len(names)}] {name}: exit {rc} after {seconds:.0f} s", flush=True)
        rows.append((name, SUITE[name][1], rc, seconds, *verdicts(out / "results.json")))
    command = "python -m bench.run_all" + "".join(
        f" {flag}" for flag, on in (("--quick", args.quick), ("--collect", args.collect)) if on
    )
    return write_index(args.out, rows, command, time.perf_counter() - start)


if __name__ == "__main__":
    sys.exit(main())
