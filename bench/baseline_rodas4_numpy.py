"""The baseline of bench/bench_stiff.py's target: the numpy RODAS4 integrator of 27bb79f.

That implementation (numpy over the batch, the block Thomas or banded LAPACK solves of
:mod:`~parscale.server.integrators.block_tridiagonal`) lives on unchanged as the numpy
path of :class:`~parscale.server.integrators.rosenbrock.RosenbrockIntegrator`
(``_numpy_step``), which takes the scenes the compiled loop does not (issue #21). The
benchmark runs it on the compiled loop's scenes too, as its same-run baseline. Should that
path change, freeze a copy of it at 27bb79f here first.
"""

from parscale.server.integrators.rosenbrock import RosenbrockIntegrator


class NumpyRosenbrock(RosenbrockIntegrator):
    """:class:`RosenbrockIntegrator` on its numpy path for every scene."""

    def __init__(self, model, solver) -> None:
        super().__init__(model, solver)
        self.numpy_reason = "the numpy baseline"
        self._model_operands = None


__all__ = ["NumpyRosenbrock"]
