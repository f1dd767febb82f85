"""The whole benchmark suite in one command, and one index report.

Runs every benchmark script of this folder in its own process (one after another: the
machine has two cores and each script measures cost per core), each writing its own
report, plots and raw numbers under ``OUT/<name>/``, then writes ``OUT/report.md``:
the machine, how long each script took, whether it finished, and every verdict line
(PASS / FAIL against the issue targets) copied from the scripts' own reports, with links.

    python -m bench.run_all [--quick] [--out DIR] [--only NAME ...]

``--quick`` passes ``--quick`` to every script (the whole suite then takes a few
minutes; the full suite about half an hour on a quiet 2-core machine).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from bench._common import ROOT, machine_info, module_command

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


def verdicts(report: Path) -> list[str]:
    """Lines of a script's report that state a verdict (PASS / FAIL)."""
    if not report.is_file():
        return []
    lines = report.read_text(encoding="utf-8").splitlines()
    return [line.strip() for line in lines if "PASS" in line or "FAIL" in line]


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
        (out / "report.md").unlink(missing_ok=True)     # no stale verdicts if it crashes
        print(f"[{i}/{len(names)}] {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.perf_counter()
        rc = subprocess.call(cmd, cwd=ROOT)
        seconds = time.perf_counter() - t0
        print(f"[{i}/{len(names)}] {name}: exit {rc} after {seconds:.0f} s", flush=True)
        rows.append((name, what, rc, seconds, verdicts(out / "report.md")))
    total = time.perf_counter() - start
    lines = ["# parscale benchmark suite", "",
             f"`python -m bench.run_all{' --quick' if args.quick else ''}`, "
             f"{total:.0f} s in all.", "", "## Machine", ""]
    lines += [f"- {k}: {v}" for k, v in machine_info().items()]
    lines += ["", "## Scripts", "", "| script | measures | exit | seconds | report |",
              "| :--- | :--- | ---: | ---: | :--- |"]
    for name, what, rc, seconds, _ in rows:
        lines.append(f"| {name} | {what} | {rc} | {seconds:.0f} | [{name}/report.md]"
                     f"({name}/report.md) |")
    lines += ["", "## Verdicts against the targets", ""]
    for name, _, rc, _, found in rows:
        lines.append(f"### {name}")
        lines.append("")
        lines += [f"- {v}" for v in found] or [
            "- (no PASS/FAIL lines: see the report)" if rc == 0 else f"- the script failed "
            f"(exit {rc}): see its output above"]
        lines.append("")
    (args.out / "report.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    print(f"report: {args.out / 'report.md'}")
    return 0 if all(rc == 0 for _, _, rc, _, _ in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
