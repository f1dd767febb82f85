"""The whole benchmark suite in one command, and one index report.

Runs every benchmark script of this folder in its own process (one after another: the
machine has two cores and each script measures cost per core), each writing its own
report, plots and raw numbers under ``OUT/<name>/``, then writes ``OUT/report.md`` and
``OUT/verdicts.json``: the machine, how long each script took, whether it finished, and
every verdict (target, value, limit, pass) read from the scripts' ``results.json``, with
links. The exit status is non-zero if a script failed, wrote no results.json, or any
verdict failed.

    python -m bench.run_all [--quick] [--out DIR] [--only NAME ...]

``--quick`` passes ``--quick`` to every script (the whole suite then takes a few
minutes; the full suite about half an hour on a quiet 2-core machine).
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
    "heat": ("bench_heat.py", "heat scene: cost per particle-step against N and against "
             "accuracy for every integrator, the original's pattern as baseline"),
    "nonlinear": ("bench_nonlinear.py", "nonlinear heat scene (lambda(T), c_p(T)): ros2 "
                  "against batch CVODE, cost per particle-step against error"),
    "skip": ("bench_skip.py", "skipping: a mixed scene, auto with an accuracy target against "
             "the fully resolved run"),
    "stiff": ("bench_stiff.py", "reactive stiff scenes: ignition at different times, failures, "
              "rosenbrock against batch CVODE"),
    "models": ("bench_models.py", "reactive particle models: shrinking core against the "
               "resolved porous model, run time against error"),
    "server": ("bench_server.py", "round trip of one step through the server, split into "
               "transport and solve"),
    "load": ("bench_load.py", "many clients against one server: throughput, exactly-once"),
}


def verdicts(results: Path) -> list[dict] | None:
    """The ``verdicts`` list of a script's results.json (None: no file or no list)."""
    if not results.is_file():
        return None
    found = json.loads(results.read_text(encoding="utf-8")).get("verdicts")
    return None if found is None else list(found)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog=__doc__.split("\n\n", 1)[1])
    parser.add_argument("--quick", action="store_true", help="pass --quick to every script")
    parser.add_argument("--out", type=Path, default=HERE / "out", metavar="DIR",
                        help="output folder (default bench/out)")
    parser.add_argument("--only", nargs="+", choices=list(SUITE), metavar="NAME",
                        help=f"run only these ({', '.join(SUITE)})")
    args = parser.parse_args(argv)
    names = args.only or list(SUITE)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    start = time.perf_counter()
    for i, name in enumerate(names, 1):
        script, what = SUITE[name]
        out = args.out / name
        cmd = module_command(f"bench.{Path(script).stem}", "--out", str(out))
        if args.quick:
            cmd.append("--quick")
        (out / "results.json").unlink(missing_ok=True)  # no stale verdicts if it crashes
        print(f"[{i}/{len(names)}] {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, cwd=ROOT)
        seconds = time.perf_counter() - t0
        print(f"[{i}/{len(names)}] {name}: exit {rc} after {seconds:.0f} s", flush=True)
        rows.append((name, what, rc, seconds, verdicts(out / "results.json")))
    total = time.perf_counter() - start
    lines = ["# parscale benchmark suite", "",
             f"`python -m bench.run_all{' --quick' if args.quick else ''}`, "
             f"{total:.0f} s in all.", "", "## Machine", ""]
    lines += [f"- {k}: {v}" for k, v in machine_info().items()]
    lines += ["", "## Scripts", "", "| script | measures | exit | seconds | verdicts | "
              "report |", "| :--- | :--- | ---: | ---: | ---: | :--- |"]
    for name, what, rc, seconds, found in rows:
        count = "-" if found is None else f"{sum(v['pass'] for v in found)}/{len(found)} pass"
        lines.append(f"| {name} | {what} | {rc} | {seconds:.0f} | {count} | "
                     f"[{name}/report.md]({name}/report.md) |")
    lines += ["", "## Verdicts against the targets", ""]
    for name, _, rc, _, found in rows:
        lines += [f"### {name}", ""]
        if rc != 0:
            lines.append(f"- the script failed (exit {rc}): see its output above")
        if found is None:
            lines.append("- no verdicts in results.json")
        lines += [f"- {verdict_line(v)}" for v in found or []]
        lines.append("")
    (args.out / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    collected = [{"script": name, **v} for name, _, _, _, found in rows for v in found or []]
    (args.out / "verdicts.json").write_text(json.dumps(collected, indent=1), encoding="utf-8")
    failed = [v for v in collected if not v["pass"]]
    broken = [name for name, _, rc, _, found in rows if rc != 0 or found is None]
    print(f"report: {args.out / 'report.md'}; {len(collected) - len(failed)} of "
          f"{len(collected)} verdicts pass" + (f"; failed: {', '.join(broken)}" if broken
                                               else ""))
    return 0 if not failed and not broken else 1


if __name__ == "__main__":
    sys.exit(main())
