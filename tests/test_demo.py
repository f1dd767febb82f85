"""The README's first command: a complete coupled run through the real CLI."""

import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.integration


def test_demo_runs_server_and_mock_dem_end_to_end(tmp_path):
    out = tmp_path / "demo"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "parscale.server.cli",
            "demo",
            "--out",
            str(out),
            "--",
            "--steps",
            "400",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "energy balance" in proc.stdout
    assert (out / "mock_dem.png").stat().st_size > 1000
    log = (out / "server.log").read_text()
    assert "listening on tcp://127.0.0.1:" in log and "parscale server stopped" in log
    with np.load(out / "mock_dem.npz") as r:
        assert len(r.files) > 3
