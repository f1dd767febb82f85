"""The process keeps freed memory for the next step: page faults counted, not time."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.integration

#: Allocates, touches and frees two 4 MB arrays 50 times after a warm-up; prints whether
#: the setting took effect and the minor page faults of the loop. numpy's request for huge
#: pages (arrays of 4 MiB and more) is off, so that a page faulted in is 4 kB whatever the
#: kernel's transparent-huge-page setting.
PROBE = """
import resource, sys
import numpy as np
np._core.multiarray._set_madvise_hugepage(False)
from parscale.server.allocator import retain_freed_memory
took = retain_freed_memory() if sys.argv[1] == "1" else False
keep = [np.ones(1)]
def step():
    a = np.ones(512 * 1024)          # 4 MB, touched
    b = np.ones(512 * 1024)
    keep.append(np.ones(16))         # something small outlives them, as results do
    return float(a[-1] + b[-1])
step(); step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    step()
print(int(took), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def probe(retain: bool, **env: str) -> tuple[bool, int]:
    inherited = {k: v for k, v in os.environ.items() if k != "PARSCALE_RETAIN_MEMORY"}
    out = subprocess.run(
        [sys.executable, "-c", PROBE, "1" if retain else "0"],
        capture_output=True,
        text=True,
        check=True,
        env={**inherited, **env},
    ).stdout.split()
    return out[0] == "1", int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_freed_blocks_are_reused_without_faulting_their_pages_in_again():
    took, faults = probe(True)
    _, faults_default = probe(False)
    assert took
    pages = 50 * 2 * (4 * 2**20 // 4096)  # what faulting each block in afresh costs
    assert faults_default > pages / 4, faults_default  # the default gives them back
    assert faults < pages / 20 and 20 * faults < faults_default, (faults, faults_default)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_the_environment_variable_keeps_the_defaults():
    took, _ = probe(True, PARSCALE_RETAIN_MEMORY="0")
    assert not took
