"""The compiled loops over particles give the same results for any thread count.

Each particle is computed alone (``modal_kernels``), so one thread and every thread of
numba's pool must agree bit for bit: in process through the system, and through
``parscale run --threads``.
"""

import subprocess
import sys

import numpy as np
import pytest
from parscale.server.integrators.modal_kernels import PARALLEL_MIN
from parscale.server.threads import available_cores, pool_size, set_threads, thread_count

from tests.support.scenes import make_system

pytestmark = pytest.mark.skipif(pool_size() < 2, reason="numba's pool has one thread here")


def drive(threads: int, kind: str) -> list[dict]:
    """Five steps of PARALLEL_MIN + 3 particles in six classes, ids shuffled, one failing."""
    before = thread_count()
    set_threads(threads)
    try:
        n = PARALLEL_MIN + 3  # the parallel loop, in blocks of 256
        rng = np.random.default_rng(8)
        radius = rng.choice([1e-3, 2e-3, 5e-3], n)
        system = make_system(20, n, radius=radius, T0=600.0, kind=kind, integrator="exact")
        out = []
        for k in range(5):
            ids = rng.permutation(n)
            bc = (
                {
                    "T_fluid": rng.uniform(300.0, 900.0, n),
                    "h_fluid": np.where(ids % 2 == 0, 50.0, 80.0),
                    "Q_contact": np.where(ids == 11, -1e9, rng.normal(0.0, 0.01, n)),
                }
                if kind == "flux"
                else {"T_wall": rng.uniform(300.0, 900.0, n)}
            )
            res = system.advance(ids, 1e-3, bc)
            out.append({**res.outputs, "failed": res.failed_ids})
            if k % 2:
                out.append(system.outputs(np.arange(n), ["T_profile", "energy"]))
        return out
    finally:
        set_threads(before)


@pytest.mark.parametrize("kind", ["flux", "dirichlet"])
def test_one_thread_and_all_agree_bit_for_bit(kind):
    one, every = drive(1, kind), drive(pool_size(), kind)
    for a, b in zip(one, every, strict=True):
        assert a.keys() == b.keys()
        for name in a:
            np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    if kind == "flux":
        np.testing.assert_array_equal(one[0]["failed"], [11])


def test_set_threads_defaults_to_the_cores_and_refuses_what_the_pool_lacks():
    before = thread_count()
    try:
        assert set_threads() == min(available_cores(), pool_size()) == thread_count()
        with pytest.raises(ValueError, match="between 1 and"):
            set_threads(pool_size() + 1)
        with pytest.raises(ValueError, match="between 1 and"):
            set_threads(0)
    finally:
        set_threads(before)


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "parscale.server.cli", "run", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.integration
def test_parscale_run_threads_gives_the_same_results(tmp_path):
    """The heated bed (six particles of three sizes) on one thread and on two."""
    results = []
    for threads in (1, 2):
        out = tmp_path / f"t{threads}"
        done = run_cli(
            "--example", "heated_bed", "--integrator", "exact", "--threads", str(threads),
            "--out", str(out), "--no-plot", "--quiet", "--format", "npz",
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        results.append(np.load(out / "results.npz"))
    for name in results[0].files:
        np.testing.assert_array_equal(results[0][name], results[1][name], err_msg=name)
    refused = run_cli("--example", "heated_bed", "--threads", str(pool_size() + 1), "--quiet")
    assert refused.returncode == 2 and "threads" in refused.stderr
    assert "between 1 and" in refused.stderr
