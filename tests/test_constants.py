"""The code's physical constants against their published values (tests.support.constants).

Every test that needs a constant takes it from tests.support.constants; this module checks
that the code's copies agree, so a changed constant fails here and in the physics tests.
"""

import pytest
from parscale.server.models.kinetics import GAS_CONSTANT
from parscale.server.models.material import STEFAN_BOLTZMANN

from tests.support import constants


def test_stefan_boltzmann_from_the_defining_constants_is_codata_2018():
    assert constants.STEFAN_BOLTZMANN == pytest.approx(constants.STEFAN_BOLTZMANN_CODATA, rel=1e-9)


def test_the_code_uses_the_published_stefan_boltzmann_constant():
    assert STEFAN_BOLTZMANN == pytest.approx(constants.STEFAN_BOLTZMANN, rel=1e-9)


def test_the_code_uses_the_gas_constant_of_the_original():
    assert GAS_CONSTANT == constants.GAS_CONSTANT
    # N_A k (exact since 2019) is 6.2e-8 away
    assert GAS_CONSTANT == pytest.approx(1000 * 1.380649e-23 * 6.02214076e23, rel=1e-7)
