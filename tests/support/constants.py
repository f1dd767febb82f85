"""Physical constants pinned by their published values, independent of parscale's code.

The tests compare the code against these; they never import the code's own constants (a
wrong constant in the code then cancels out of every check that uses it).
"""

import math

#: SI defining constants (exact since the 2019 redefinition; CODATA 2018).
BOLTZMANN = 1.380649e-23  # J/K
PLANCK = 6.62607015e-34  # J s
SPEED_OF_LIGHT = 299_792_458.0  # m/s

#: Stefan-Boltzmann constant, W/(m^2 K^4): 2 pi^5 k^4 / (15 h^3 c^2) = 5.670374419e-8
#: (CODATA 2018, exact to the digits quoted).
STEFAN_BOLTZMANN = 2.0 * math.pi**5 * BOLTZMANN**4 / (15.0 * PLANCK**3 * SPEED_OF_LIGHT**2)
#: The value CODATA 2018 quotes, to check the formula above.
STEFAN_BOLTZMANN_CODATA = 5.670374419e-8

#: Gas constant, J/(kmol K): CODATA 2010's 8.3144621 J/(mol K), the value the original
#: ParScale uses (DESIGN.md section 3 keeps it for compatible results). CODATA 2018's exact
#: N_A k = 8314.462618 J/(kmol K) differs by 6.2e-8 relative.
GAS_CONSTANT = 8314.4621
