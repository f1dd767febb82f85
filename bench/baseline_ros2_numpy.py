"""The baseline of bench/bench_nonlinear.py: the numpy ros2 integrator of b51bdad.

That implementation (nodes x particles, numpy, Thomas/LAPACK tridiagonal solves) lives on
unchanged as :class:`parscale.server.integrators.ros2_dense.DenseRos2`, the spectral grid's
``ros2`` (whose dense ``W`` has no compiled kernel yet); on the finite-volume grid it takes
the tridiagonal solves it took before the compiled per-particle loop (issue #21). The
benchmark runs it there as its same-run baseline. Should ``ros2_dense`` change, freeze a
copy of it at b51bdad here first.
"""

from parscale.server.integrators.ros2_dense import DenseRos2 as Ros2Integrator

__all__ = ["Ros2Integrator"]
