"""docker/Dockerfile.liggghts and its entry point, docker/liggghts-tutorial.sh.

CI has no Docker engine: the Dockerfile is checked statically (its base, its packages
against .ci/run's, the sources it copies), and the entry point runs here, outside a
container, against the LIGGGHTS installed on the machine (as the image has it).
"""

import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.test_liggghts import MPI_ENV, TUTORIALS, needs_liggghts

ROOT = Path(__file__).resolve().parent.parent
DOCKERFILE = (ROOT / "docker" / "Dockerfile.liggghts").read_text()
SCRIPT = ROOT / "docker" / "liggghts-tutorial.sh"


def apt_packages(text: str) -> set[str]:
    """The packages of the ``apt-get install`` in ``text`` (line continuations joined)."""
    line = re.search(r"apt-get install ([^\n&;]*)", text.replace("\\\n", " ")).group(1)
    return {w for w in line.split() if not w.startswith("-") and not w.startswith("$")}


def test_the_image_is_debian_bookworm_with_ci_s_liggghts_packages():
    assert re.search(r"^FROM debian:bookworm", DOCKERFILE, re.MULTILINE)
    ci = apt_packages((ROOT / ".ci" / "run").read_text())
    assert {"liggghts", "libliggghts-dev", "liggghts-doc", "g++"} <= ci
    assert ci <= apt_packages(DOCKERFILE)
    assert "--no-install-recommends" in DOCKERFILE  # else ~440 MB of paraview


def test_the_image_copies_what_exists_and_runs_the_tutorial_script():
    for src in re.findall(r"^COPY\s+(.+?)\s+\S+$", DOCKERFILE, re.MULTILINE):
        for part in src.split():
            assert (ROOT / part).exists(), part
    assert 'ENTRYPOINT ["liggghts-tutorial.sh"]' in DOCKERFILE
    assert "COPY docker/liggghts-tutorial.sh /usr/local/bin/liggghts-tutorial.sh" in DOCKERFILE
    assert os.access(SCRIPT, os.X_OK)


@needs_liggghts
@pytest.mark.liggghts
@pytest.mark.integration
def test_the_entry_point_runs_the_coupled_tutorial(tmp_path):
    if not (TUTORIALS / "ParScale" / "heatTransferBed_paScal").is_dir():
        pytest.skip("liggghts-doc is not installed")
    with socket.socket() as s:  # a free port for the script's server
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {
        **os.environ,
        **MPI_ENV,
        "PARSCALE_PORT": str(port),
        "PARSCALE_NATIVE_CACHE": str(tmp_path / "native"),  # not the user's cache
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
    }
    out = tmp_path / "bed"
    proc = subprocess.run(
        ["sh", str(SCRIPT), "20", str(out)], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (
        "coupled to parscale" in proc.stdout and "21 (fix parscale couple_every 1)" in proc.stdout
    )
    r = np.load(out / "coupled" / "results.npz")
    assert r["ids"].size == 800 and float(r["time"]) == pytest.approx(2e-3, rel=1e-12)
    assert (r["T_mean"] < 800.0).all() and (r["T_mean"] > 799.0).all()  # cooled a little
