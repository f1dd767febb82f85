"""``parscale verify``: its references are independent, its table says pass and fail."""

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest
from parscale.server import references_heat, references_porous, verify
from parscale.server.cli import main
from parscale.server.references_porous import WEN_TABLE, effectiveness_factor
from parscale.server.verify import CaseResult, Check

ALLOWED = ("numpy", "scipy", "math", "functools", "__future__")


@pytest.mark.parametrize("module", [references_heat, references_porous])
def test_references_import_numpy_and_scipy_only(module):
    """The oracle must not be the code under test: no parscale model, grid or integrator."""
    tree = ast.parse(Path(module.__file__).read_text())
    names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
    names += [n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
    assert names and all(name.split(".")[0] in ALLOWED for name in names), names


def test_wen_table_stage_one_is_the_effectiveness_factor_rate():
    """Before the surface solid runs out (3.373 s) the solid is consumed at the uniform
    pseudo-steady rate k eta c_fluid: the table and the closed form check each other."""
    R, D_e, k, k_m, c_f, cS0 = 5e-4, 1e-4, 2000.0, 10.0, 2.12e-3, 14.1
    eta = effectiveness_factor(R * math.sqrt(0.5 * k / D_e), k_m * R / D_e)  # A: -0.5 per S
    t, X = WEN_TABLE
    stage1 = t < 3.373
    # measured: within 2.2e-4 relative at 0.5 s (the table's 5 digits), 4e-6 at 2.5-3 s
    np.testing.assert_allclose(X[stage1], k * eta * c_f * t[stage1] / cS0, rtol=3e-4)
    assert X[~stage1].max() < 1.0 and np.all(X[~stage1] < k * eta * c_f * t[~stage1] / cS0)


def test_quick_verify_passes_and_writes_its_report(tmp_path, capsys):
    assert main(["verify", "--quick", "--quiet", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "all checks passed" in out and "FAIL" not in out
    report = json.loads((tmp_path / "verification.json").read_text())
    assert report["passed"] and [c["name"] for c in report["cases"]] == [
        "cooled_sphere",
        "wen_reaction",
        "energy_balance",
        "coupled_mock_dem",
    ]
    for case in report["cases"]:
        assert case["checks"] and all(c["error"] <= c["tolerance"] for c in case["checks"])
        assert (tmp_path / case["figure"]).stat().st_size > 10_000  # matplotlib: [test]
        assert case["caption"]
    md = (tmp_path / "verification.md").read_text()
    assert md.count("| pass |") == sum(len(c["checks"]) for c in report["cases"])


def test_a_failed_check_fails_the_command(tmp_path, monkeypatch, capsys):
    def failing(out, quick, progress):
        return CaseResult(
            "bad",
            "bad case",
            [
                Check("x", 2.0, 1.0, "K", "tests/x.py::y"),
                Check("nan", math.nan, 1.0, "K", "tests/x.py::y"),
            ],
        )

    monkeypatch.setattr("parscale.server.verify_cases.CASES", {"bad": failing})
    assert main(["verify", "--quick", "--quiet", "--out", str(tmp_path)]) == 1
    captured = capsys.readouterr()
    assert "2 check(s) FAILED" in captured.err
    assert (tmp_path / "verification.md").read_text().count("**FAIL**") == 2
    assert not json.loads((tmp_path / "verification.json").read_text())["passed"]


def test_unknown_case_is_refused_naming_the_known_ones(tmp_path):
    with pytest.raises(ValueError, match="known: .*cooled_sphere"):
        verify.run_verification(tmp_path, cases=["cooled_spere"], progress=None)
