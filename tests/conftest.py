import numpy as np
import pytest

from tests.support.server import ServerProcess


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def server(tmp_path):
    proc = ServerProcess(tmp_path)
    yield proc
    proc.stop()
