"""Crank's and Carslaw & Jaeger's series for the sphere: one copy, in the package.

They live in :mod:`parscale.server.references_heat` because ``parscale verify`` uses
them on a user's install; that module imports numpy and scipy only (never the models),
so it stays an independent oracle for the tests.
"""

from parscale.server.references_heat import *  # noqa: F403
from parscale.server.references_heat import __all__  # noqa: F401
