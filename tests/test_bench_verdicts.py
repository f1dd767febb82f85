"""bench/run_all.py's verdict collection: what makes the suite's exit status non-zero.

No benchmark runs here: ``--collect`` judges results.json files written by the test, and
the run path has its child process replaced by a function that writes one.
"""

import json

import pytest

from bench import run_all
from bench._common import make_verdict


def write(out, name, verdicts=None, *, drop=None):
    """A fake ``OUT/<name>/results.json``; ``verdicts=None`` writes no list at all."""
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    data = {"config": {}} if verdicts is None else {"config": {}, "verdicts": verdicts}
    if drop:
        for v in data["verdicts"]:
            v.pop(drop)
    (folder / "results.json").write_text(json.dumps(data), encoding="utf-8")


PASSING = [
    make_verdict("cost per particle-step", 0.5, 1.0, unit="s"),
    make_verdict("speed-up against the same-run baseline", 30.0, 10.0, ">="),
]


def collect(out, *names):
    return run_all.main(["--collect", "--out", str(out), "--only", *names])


def test_all_verdicts_passing_gives_exit_0_and_collects_every_verdict(tmp_path):
    write(tmp_path, "heat", PASSING)
    write(tmp_path, "models", PASSING[:1])
    assert collect(tmp_path, "heat", "models") == 0
    collected = json.loads((tmp_path / "verdicts.json").read_text())
    assert [v["script"] for v in collected] == ["heat", "heat", "models"]
    assert "2/2 pass" in (tmp_path / "report.md").read_text()


def test_one_failing_verdict_gives_a_non_zero_exit(tmp_path):
    write(tmp_path, "heat", PASSING)
    write(tmp_path, "models", [*PASSING, make_verdict("accuracy", 2e-3, 1e-3)])
    assert collect(tmp_path, "heat", "models") == 1
    assert "**FAIL** accuracy" in (tmp_path / "report.md").read_text()


def test_a_value_not_measured_fails_its_verdict(tmp_path):
    write(tmp_path, "heat", [make_verdict("cost", float("nan"), 1.0)])
    assert collect(tmp_path, "heat") == 1


@pytest.mark.parametrize("case", ["no list", "empty list", "no results.json", "no pass key"])
def test_a_script_without_verdicts_gives_a_non_zero_exit(tmp_path, case):
    write(tmp_path, "heat", PASSING)
    if case == "no list":
        write(tmp_path, "models")
    elif case == "empty list":
        write(tmp_path, "models", [])
    elif case == "no pass key":
        write(tmp_path, "models", [dict(v) for v in PASSING], drop="pass")
    assert collect(tmp_path, "heat", "models") == 1
    assert "models" in (tmp_path / "report.md").read_text()


def test_a_script_exiting_non_zero_fails_the_suite_and_stale_results_are_not_read(
    tmp_path, monkeypatch
):
    write(tmp_path, "heat", PASSING)  # left by an earlier run
    calls = []

    def crash(name, out, quick):
        calls.append((name, quick))
        return 3  # writes nothing

    monkeypatch.setattr(run_all, "run_script", crash)
    assert run_all.main(["--out", str(tmp_path), "--only", "heat", "--quick"]) == 1
    assert calls == [("heat", True)]
    assert not (tmp_path / "heat" / "results.json").exists()


def test_scripts_that_write_passing_verdicts_give_exit_0(tmp_path, monkeypatch):
    monkeypatch.setattr(
        run_all, "run_script", lambda name, out, quick: write(out.parent, name, PASSING) or 0
    )
    assert run_all.main(["--out", str(tmp_path), "--only", "skip", "stiff"]) == 0


def test_every_suite_script_exists_and_probes_are_not_in_the_suite():
    for script, _ in [*run_all.SUITE.values(), *run_all.PROBES.values()]:
        assert (run_all.HERE / script).is_file(), script
    assert not {s for s, _ in run_all.PROBES.values()} & {s for s, _ in run_all.SUITE.values()}
    listed = {s for s, _ in [*run_all.SUITE.values(), *run_all.PROBES.values()]}
    on_disk = {p.name for p in run_all.HERE.glob("*.py") if p.name.startswith(("bench_", "probe_"))}
    assert on_disk == listed  # a new script is either in the suite or a probe
