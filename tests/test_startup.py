"""Start-up with numba: a warm cache answers ``hello`` within 3 s, and compiles nothing.

``parscale compile`` fills numba's cache (an empty one; or, where
``PARSCALE_COMPILED_CACHE`` names a copy of what ``parscale compile`` alone wrote into an
empty cache, as CI keeps one, that copy: the same files without compiling them again); a
server started after it answers ``hello``
within 3 s of its process starting (the kernels are not compiled at import at all) and
its first exact step loads them instead of compiling them.
"""

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from parscale.client import Client

from tests.support.server import ServerProcess

pytestmark = [pytest.mark.slow, pytest.mark.integration]


def test_a_warm_cache_answers_hello_within_3_s_and_its_first_step_compiles_nothing(
    tmp_path, monkeypatch
):
    cache = tmp_path / "numba-cache"
    compiled = os.environ.get("PARSCALE_COMPILED_CACHE")
    if compiled and Path(compiled).is_dir():  # what parscale compile alone wrote (CI)
        shutil.copytree(compiled, cache)
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(cache))
    done = subprocess.run(
        [sys.executable, "-m", "parscale.server.cli", "compile"],
        capture_output=True,
        text=True,
        timeout=300,
        env=os.environ,
    )
    assert done.returncode == 0, done.stderr
    assert any(cache.rglob("*.nbi")), "parscale compile wrote no cache index"
    before = {p: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()}
    start = time.monotonic()
    server = ServerProcess(tmp_path, nodes=20, integrator="exact")
    try:
        with Client(server.address) as client:  # the client's hello
            hello = time.monotonic() - start
            ids = np.arange(1000)
            client.add(ids, 5e-3, 800.0)
            first = time.monotonic()
            out = client.step(0.0, 1e-3, ids, T_fluid=np.full(ids.size, 300.0))
            first = time.monotonic() - first
        assert (out["T_surface"] < 800.0).all()
    finally:
        server.stop()
    assert hello <= 3.0, f"hello after {hello:.2f} s"
    after = {p: p.stat().st_mtime_ns for p in cache.rglob("*") if p.is_file()}
    assert after == before, "the first step compiled (the cache changed)"
    assert first < 3.0, f"first step {first:.2f} s"
